r"""Post-hoc calibration of a trained σ_o: one occupancy temperature fitted on held-out training scenes.

A σ_o trained with the evidential loss and its KL-to-uniform term tends to be *under*-confident: its expected
occupancy ``p = α / (α + β)`` sits nearer ½ than the frequency with which such voxels are occupied. Temperature
scaling (Guo et al. 2017) fixes that with one scalar: `models.cnabu.calibrate_occupancy` maps ``p`` to
``σ(logit(p) / T)``. `fit_occupancy_temperature` picks ``T`` from a grid: the ``T`` with the lowest mean 10-bin
ECE of the validation sequences' final beliefs, and the whole table is returned. The planner applies the
calibration after every view and shows the network the stored belief mapped back with ``1 / T``
(`LearnedPredictor.observe_calibrated`), the exact inverse; the network's own sequence of beliefs therefore does
not depend on ``T``, and the calibrated final belief is ``calibrate_occupancy(raw final belief, T)``. So each
sequence runs through the network once, and every candidate tempers its final belief (the tests check this
against the predictor's own calibrated loop). The scenes must be held out of training. Use the training
run's validation split, whose seeds are ≥ 1000 (never the evaluation seeds).

`occupancy_ece` is the ECE that is fitted: it is `eval.metrics.beta_ece`'s definition, written in numpy here
(``msmem_jax.train`` does not import the evaluation side). The tests check that the two agree.
"""

from __future__ import annotations

import dataclasses
from typing import Iterable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax.belief import uniform_prior
from msmem_jax.geometry.camera import Intrinsics
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.models.cnabu import LearnedPredictor, calibrate_occupancy

__all__ = ["TEMPERATURES", "fit_occupancy_temperature", "occupancy_ece"]

#: The default grid of candidate temperatures (1 = no calibration).
TEMPERATURES = tuple(round(t, 2) for t in np.arange(0.40, 1.001, 0.05))


def occupancy_ece(alpha, beta, truth, n_bins: int = 10) -> float:
  """10-bin ECE of a Beta occupancy belief over every voxel: confidence ``max(p, 1 − p)``, prediction ``p > ½``
  against the boolean ``truth``; bin ``b`` holds confidences in ``(b/n, (b + 1)/n]`` (bin 0 also 0)."""
  a = np.asarray(alpha, np.float64).ravel()
  b = np.asarray(beta, np.float64).ravel()
  p = a / (a + b)
  conf = np.clip(np.maximum(p, 1 - p), 0.0, 1.0)
  right = (p > 0.5) == np.asarray(truth, bool).ravel()
  idx = np.clip(np.ceil(conf * n_bins).astype(np.int64) - 1, 0, n_bins - 1)
  count = np.bincount(idx, minlength=n_bins).astype(np.float64)
  conf_sum = np.bincount(idx, weights=conf, minlength=n_bins)
  right_sum = np.bincount(idx, weights=right.astype(np.float64), minlength=n_bins)
  return float(np.sum(np.abs(conf_sum - right_sum)) / max(1.0, np.sum(count)))


def fit_occupancy_temperature(predictor: LearnedPredictor, params, examples: Iterable[Mapping[str, np.ndarray]],
                              grid: GridSpec, intrinsics: Intrinsics, stride: int,
                              temperatures: Sequence[float] = TEMPERATURES, n_bins: int = 10,
                              progress: bool = False) -> dict:
  """The temperature of the lowest mean validation ECE (module docstring).

  Args:
    predictor, params: the trained σ_o (its own ``occupancy_temperature`` is ignored).
    examples: held-out map-data examples, each with ``depth`` (V, H, W), ``labels``, ``poses`` (V, 4, 4) and
      ``occupancy`` (nx, ny, nz) (`msmem_jax.data.map_data` layout; the images already at ``stride``).
    grid, intrinsics, stride: the data's grid, camera and image stride.
    temperatures: the candidates (positive).
    n_bins: ECE bins.
    progress: a tqdm bar over the examples.

  Returns:
    ``{"temperature": T, "ece": its mean ECE, "uncalibrated_ece": the mean ECE at T = 1 (None if 1 is not a
    candidate), "table": [{"temperature", "ece"}...], "scenes": n}``.

  Raises:
    ValueError: no example, or a non-positive temperature.
  """
  temps = [float(t) for t in temperatures]
  if not temps or any(not np.isfinite(t) or t <= 0 for t in temps):
    raise ValueError(f"temperatures must be positive numbers, got {temperatures!r}")
  raw = dataclasses.replace(predictor, occupancy_temperature=1.0)
  n_classes = raw.module(params).config.n_classes

  @jax.jit
  def sequence(params, depth, labels, poses, temps):
    def step(belief, xs):
      d, l, p = xs
      return raw.observe(params, belief, d, l, intrinsics, p, grid, stride), None

    final, _ = jax.lax.scan(step, uniform_prior(grid, n_classes), (depth, labels, poses))
    return jax.vmap(lambda t: calibrate_occupancy(final.occupancy, t))(temps)

  items = list(examples)
  if not items:
    raise ValueError("fit_occupancy_temperature needs at least one example")
  n = len(items)
  if progress:
    from tqdm.auto import tqdm  # pylint: disable=import-outside-toplevel

    items = tqdm(items, desc="calibration", unit="scene")
  eces = np.zeros((len(temps),))
  for e in items:
    occ = np.asarray(sequence(params, jnp.asarray(e["depth"], jnp.float32), jnp.asarray(e["labels"]),
                              jnp.asarray(e["poses"], jnp.float32), jnp.asarray(temps, jnp.float32)))
    for k in range(len(temps)):
      eces[k] += occupancy_ece(occ[k, ..., 0], occ[k, ..., 1], e["occupancy"], n_bins)
  eces /= n
  best = int(np.argmin(eces))
  one = [k for k, t in enumerate(temps) if t == 1.0]
  return dict(temperature=temps[best], ece=float(eces[best]), uncalibrated_ece=float(eces[one[0]]) if one else None,
              table=[dict(temperature=t, ece=float(v)) for t, v in zip(temps, eces)], scenes=n)
