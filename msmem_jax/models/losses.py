r"""Evidential losses for training the learned belief updates (the CNABUs σ_o / σ_p / σ_g), as MEM trains them.

MEM's observation CNABU has two heads (``mem_reference.md`` §2.4, Sensoy et al. 2018 "evidential deep learning"):
per-voxel Beta occupancy evidence and per-cell Dirichlet semantic evidence. Each head is trained with the
**expected cross-entropy** of the targets under the predicted Dirichlet (Beta = 2 classes),

.. math:: \mathrm{CE}(\alpha, y) = \mathbb{E}_{p \sim \mathrm{Dir}(\alpha)}\Big[-\sum_c y_c \ln p_c\Big]
          = \sum_c y_c\,(\psi(S) - \psi(\alpha_c)), \qquad S = \sum_c \alpha_c,

plus an annealed **KL to the uniform Dirichlet** of the evidence that does not support the target,

.. math:: \mathrm{KL}\big(\mathrm{Dir}(\tilde\alpha)\,\|\,\mathrm{Dir}(\mathbf 1)\big), \qquad
          \tilde\alpha = y + (1 - y)\,\alpha

(for a one-hot y the true class's concentration is replaced by 1), weighted by
``k = annealing(step) = min(k_max · step / ramp_steps, k_max)`` (MEM: k_max = 1 over 1000 steps). The loss of a
head is the mean over its evaluated cells of CE + k·KL; `cnabu_loss` adds the two heads.

Conventions (those of `msmem_jax.belief`): Beta evidence is ``(alpha, beta)`` with α = occupied, β = free (a
stacked array has ``[..., 0] = α``, ``[..., 1] = β``); Dirichlet classes lie on the last axis; targets are
probabilities (one-hot or soft; a Beta target y is the probability of *occupied*) or, for the Dirichlet losses,
integer class ids. Leading axes (batch, grid) are arbitrary.

Decisions:

* **Evidence must be positive** (α > 0), not ≥ 1: every formula here is defined for any positive
  concentration, and the networks' ReLU + 1 + ε activation (≥ 1 + ε) is their business, not the loss's. Zero or
  negative evidence (e.g. raw evidence e = α − 1 passed where α is expected) is refused.
* **Masks** (bool, or numbers in {0, 1}, broadcastable to the cell shape) select the evaluated cells. The mean is
  over the selected cells; none selected gives 0 (not NaN). Unselected cells enter neither the value nor the
  gradient: their evidence and targets are replaced by safe placeholders before anything is computed (the
  "double where"), so even a non-finite value computed there could not leak into the gradient.
* **Targets are checked on the evaluated cells only** (all cells without a mask): cells outside the mask may hold
  placeholders, such as MEM's "unobserved" label 15 beyond the 15 classes. Evidence is checked everywhere (it is
  a network output; a NaN anywhere is a bug).
* **Validation** raises ValueError naming the argument: shapes always (they are static, also under ``jax.jit``),
  values (finiteness, ranges) only for concrete inputs — traced inputs skip them.
* **Precision**: CE uses ``digamma`` directly: ψ(S) − ψ(α_c) carries a float32 absolute error of ~1e-6 (a relative
  one of ~1e-6 / CE, which matters only for evidence ≳ 1e4 on the true class, far beyond MEM's clip at 50). The
  KL's value is `msmem_jax.evidential.dirichlet_kl` (float32-stable at any evidence); its derivative is the closed
  form (α̃_k − 1)ψ₁(α̃_k) − (S̃ − C)ψ₁(S̃) (a ``jax.custom_jvp``): differentiating the stable formula itself
  needs ~20x the backward-pass memory (see ``_kl_to_flat``).

All functions are pure and ``jax.jit``/``jax.vmap``/``jax.grad``-able (no Python control flow on traced values);
callers jit (the project's rule: none of them is jitted here; an eager call dispatches op by op, and its first
call compiles each op, several seconds on CPU).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import digamma, polygamma

from msmem_jax import evidential
from msmem_jax._validate import is_concrete

__all__ = [
    "annealing",
    "beta_evidential_loss",
    "beta_expected_ce",
    "beta_kl_to_uniform",
    "cnabu_loss",
    "dirichlet_expected_ce",
    "evidential_loss",
    "kl_to_uniform",
]

#: Tolerance on Σ_c y_c = 1 for (soft) Dirichlet targets.
_SUM_TOL = 1e-3

# --------------------------------------------------------------------------- #
# host-side validation (shapes always; values only for concrete inputs)
# --------------------------------------------------------------------------- #
_TRACED = object()  # a mask whose values are unknown (traced): target value checks are skipped


def _array(x):
  """JAX arrays and tracers as they are, anything else (lists, numbers) as a numpy array."""
  return x if isinstance(x, (jax.Array, jax.core.Tracer)) else np.asarray(x)


def _check_evidence(name: str, x, min_rank: int = 0) -> None:
  shape = np.shape(x)
  if len(shape) < min_rank:
    raise ValueError(f"{name} must have rank >= {min_rank}, got shape {shape}")
  if not is_concrete(x):
    return
  v = np.asarray(x, np.float64)
  if not np.all(np.isfinite(v)):
    raise ValueError(f"{name} must be finite (got NaN or inf entries)")
  if v.size and not np.all(v > 0):
    raise ValueError(f"{name} must be positive evidence (> 0), got min {v.min():.6g}")


def _check_same_shape(name: str, x, other: str, shape) -> None:
  if tuple(np.shape(x)) != tuple(shape):
    raise ValueError(f"{name} must have the shape of {other} {tuple(shape)}, got {tuple(np.shape(x))}")


def _check_scalar(name: str, value, lower: float, strict: bool = False) -> None:
  if np.ndim(value) != 0:
    raise ValueError(f"{name} must be a scalar, got shape {np.shape(value)}")
  if is_concrete(value):
    v = float(value)
    if not (np.isfinite(v) and (v > lower if strict else v >= lower)):
      raise ValueError(f"{name} must be a finite number {'>' if strict else '>='} {lower:g}, got {value!r}")


def _check_mask(name: str, mask, cells):
  """The evaluated cells for the target checks: None (all), a bool numpy array of shape ``cells``, or _TRACED."""
  if mask is None:
    return None
  shape = tuple(np.shape(mask))
  try:
    ok = np.broadcast_shapes(shape, tuple(cells)) == tuple(cells)
  except ValueError:
    ok = False
  if not ok:
    raise ValueError(f"{name} must be broadcastable to the cell shape {tuple(cells)}, got {shape}")
  if not is_concrete(mask):
    return _TRACED
  v = np.asarray(mask)
  if v.dtype != np.bool_ and not np.all((v == 0) | (v == 1)):
    raise ValueError(f"{name} must be bool or hold only 0 and 1 (it selects cells, it does not weight them)")
  return np.broadcast_to(v != 0, tuple(cells))


def _selected(values: np.ndarray, selection):
  """``values`` (cell-shaped leading axes) on the evaluated cells, or None when they are unknown."""
  if selection is None:
    return values
  if selection is _TRACED:
    return None
  return values[selection]


def _check_probabilities(name: str, y, selection, classes_last: bool) -> None:
  """Targets in [0, 1] (summing to 1 over the last axis when ``classes_last``) on the evaluated cells."""
  if not is_concrete(y):
    return
  v = _selected(np.asarray(y, np.float64), selection)
  if v is None or not v.size:
    return
  if not np.all(np.isfinite(v)):
    raise ValueError(f"{name} must be finite (got NaN or inf entries)")
  if not np.all((v >= 0) & (v <= 1)):
    raise ValueError(f"{name} must be probabilities in [0, 1], got range [{v.min():.6g}, {v.max():.6g}]")
  if classes_last:
    err = np.abs(v.sum(axis=-1) - 1.0).max()
    if err > _SUM_TOL:
      raise ValueError(f"{name} must sum to 1 over the class axis (one-hot or soft), max |Σy − 1| = {err:.3g}")


def _check_dirichlet(alpha, y, mask, names=("alpha", "y", "mask")):
  """Validates a Dirichlet head's inputs; returns (whether ``y`` holds class ids, the mask for the computation)."""
  a_name, y_name, m_name = names
  _check_evidence(a_name, alpha, min_rank=1)
  shape = tuple(np.shape(alpha))
  cells, k = shape[:-1], shape[-1]
  selection = _check_mask(m_name, mask, cells)
  y_shape = tuple(np.shape(y))
  if y_shape == shape:
    _check_probabilities(y_name, y, selection, classes_last=True)
    return False, _core_mask(mask, selection)
  if y_shape == cells:
    if not np.issubdtype(y.dtype, np.integer):
      raise ValueError(f"{y_name} of shape {cells} must hold integer class ids, got dtype {y.dtype}")
    if is_concrete(y):
      v = _selected(np.asarray(y), selection)
      if v is not None and v.size and not np.all((v >= 0) & (v < k)):
        raise ValueError(f"{y_name} class ids must lie in [0, {k}) on the evaluated cells, got range "
                         f"[{v.min()}, {v.max()}]")
    return True, _core_mask(mask, selection)
  raise ValueError(f"{y_name} must be class ids of shape {cells} or one-hot / soft targets of shape {shape} "
                   f"({a_name} is {shape}), got {y_shape}")


def _check_beta(alpha, beta, y, mask, names=("alpha", "beta", "y", "mask")):
  """Validates a Beta head's inputs; returns the mask for the computation."""
  a_name, b_name, y_name, m_name = names
  _check_evidence(a_name, alpha)
  _check_evidence(b_name, beta)
  shape = np.shape(alpha)
  _check_same_shape(b_name, beta, a_name, shape)
  _check_same_shape(y_name, y, a_name, shape)
  selection = _check_mask(m_name, mask, shape)
  _check_probabilities(y_name, y, selection, classes_last=False)
  return _core_mask(mask, selection)


def _core_mask(mask, selection):
  """A concrete mask goes to the computation as the host's bool cell array; a traced one as it is."""
  return mask if selection is _TRACED else selection


# --------------------------------------------------------------------------- #
# the computation (pure, traceable)
# --------------------------------------------------------------------------- #
def _float(x, like=None):
  """``x`` as a floating array (at least float32; ``like``'s dtype when given)."""
  x = jnp.asarray(x)
  dtype = like.dtype if like is not None else jnp.result_type(x.dtype, jnp.float32)
  if not jnp.issubdtype(dtype, jnp.floating):
    dtype = jnp.result_type(float)
  return x.astype(dtype)


def _dirichlet_arrays(alpha, y, mask, ids: bool):
  """Float evidence (..., C), float targets (..., C) and a bool cell mask (or None)."""
  alpha = _float(alpha)
  y = jax.nn.one_hot(y, alpha.shape[-1], dtype=alpha.dtype) if ids else _float(y, like=alpha)
  if mask is not None:
    mask = jnp.broadcast_to(jnp.asarray(mask) != 0, alpha.shape[:-1])
  return alpha, y, mask


def _beta_arrays(alpha, beta, y, mask):
  """The Beta case as the stacked 2-class Dirichlet: [..., 0] = α (occupied) with target y, [..., 1] = β."""
  alpha = _float(alpha)
  y = _float(y, like=alpha)
  ab = jnp.stack([alpha, _float(beta, like=alpha)], axis=-1)
  return _dirichlet_arrays(ab, jnp.stack([y, 1.0 - y], axis=-1), mask, ids=False)


def _expected_ce(alpha, y):
  s = jnp.sum(alpha, axis=-1, keepdims=True)
  return jnp.sum(y * (digamma(s) - digamma(alpha)), axis=-1)


@jax.custom_jvp
def _kl_to_flat(alpha):
  r"""KL(Dir(α) ‖ Dir(1)) over the last axis: the value from `evidential.dirichlet_kl`, the derivative in closed form.

  .. math:: \partial_{\alpha_k} KL = (\alpha_k - 1)\,\psi_1(\alpha_k) - (S - K)\,\psi_1(S)

  (ψ_1 the trigamma function). Differentiating the float32-stable value instead (its series, divided differences
  and branch guards) gives the same gradient but a backward pass with ~20x the temporary memory and ~6x the run
  time, and ~10x the compile time (measured on CPU, 5e5 Beta cells: 523 vs 28 MB, 1.66 vs 0.25 s); over a
  120 x 200 x 102 voxel map that is gigabytes per scene. The closed form's float32 error is ≲ 4e-7 absolute
  (measured against float64 for evidence 1.0001 ... 1e6).
  """
  return evidential.dirichlet_kl(alpha, jnp.ones_like(alpha))


@_kl_to_flat.defjvp
def _kl_to_flat_jvp(primals, tangents):
  (alpha,), (d_alpha,) = primals, tangents
  k = alpha.shape[-1]
  s = jnp.sum(alpha, axis=-1, keepdims=True)
  grad = (alpha - 1.0) * polygamma(1, alpha) - (s - k) * polygamma(1, s)
  return _kl_to_flat(alpha), jnp.sum(grad * d_alpha, axis=-1)


def _kl_uniform(alpha, y):
  return _kl_to_flat(y + (1.0 - y) * alpha)


def _masked_mean(values, mask):
  """Mean over the selected cells; 0 when none is selected (or there are no cells)."""
  if mask is None:
    return jnp.sum(values) / max(values.size, 1)
  total = jnp.sum(jnp.where(mask, values, 0.0))
  return total / jnp.maximum(jnp.sum(mask), 1).astype(values.dtype)


def _loss_terms(alpha, y, mask, k):
  """(CE + k·KL, CE, KL) as masked means; unselected cells are replaced by placeholders before computing."""
  if mask is not None:
    alpha = jnp.where(mask[..., None], alpha, 1.0)
    y = jnp.where(mask[..., None], y, 1.0 / alpha.shape[-1])
  ce = _masked_mean(_expected_ce(alpha, y), mask)
  kl = _masked_mean(_kl_uniform(alpha, y), mask)
  return ce + k.astype(ce.dtype) * kl, ce, kl


def _annealing(step, k_max, ramp_steps):
  step = _float(step)
  return _float(k_max, like=step) * jnp.clip(step / _float(ramp_steps, like=step), 0.0, 1.0)


def _dirichlet_loss(alpha, y, mask, k, ids: bool):
  return _loss_terms(*_dirichlet_arrays(alpha, y, mask, ids), k)[0]


def _beta_loss(alpha, beta, y, mask, k):
  return _loss_terms(*_beta_arrays(alpha, beta, y, mask), k)[0]


def _cnabu_loss(occ_evidence, sem_evidence, occ_target, sem_target, occ_mask, sem_mask, k, semantic_weight,
                sem_ids: bool):
  ab, y2, om = _beta_arrays(occ_evidence[..., 0], occ_evidence[..., 1], occ_target, occ_mask)
  sem, sy, sm = _dirichlet_arrays(sem_evidence, sem_target, sem_mask, sem_ids)
  occ_loss, occ_ce, occ_kl = _loss_terms(ab, y2, om, k)
  sem_loss, sem_ce, sem_kl = _loss_terms(sem, sy, sm, k)
  total = occ_loss + _float(semantic_weight, like=occ_loss) * sem_loss
  count = lambda m, cells: jnp.asarray(math.prod(cells), jnp.int32) if m is None else jnp.sum(m, dtype=jnp.int32)
  metrics = dict(loss=total, occupancy_loss=occ_loss, semantic_loss=sem_loss, occupancy_ce=occ_ce, occupancy_kl=occ_kl,
                 semantic_ce=sem_ce, semantic_kl=sem_kl, kl_weight=k.astype(total.dtype),
                 occupancy_cells=count(om, ab.shape[:-1]), semantic_cells=count(sm, sem.shape[:-1]))
  return total, metrics


# --------------------------------------------------------------------------- #
# public API
# --------------------------------------------------------------------------- #
def dirichlet_expected_ce(alpha, y):
  r"""Expected cross-entropy of targets ``y`` under Dir(α), per cell: :math:`\sum_c y_c(\psi(S) - \psi(\alpha_c))`.

  This is :math:`\mathbb{E}_{p\sim\mathrm{Dir}(\alpha)}[-\sum_c y_c \ln p_c]` (Sensoy et al. 2018, Eq. 4).

  Args:
    alpha: positive concentrations, shape (..., C).
    y: one-hot or soft targets (..., C) (in [0, 1], summing to 1), or integer class ids (...) in [0, C).

  Returns:
    The expected cross-entropy in nats, shape (...).

  Raises:
    ValueError: bad shapes; for concrete inputs also non-finite or non-positive ``alpha``, targets that are not
      probabilities, or class ids out of range.
  """
  alpha, y = _array(alpha), _array(y)
  alpha, y, _ = _dirichlet_arrays(alpha, y, None, ids=_check_dirichlet(alpha, y, None)[0])
  return _expected_ce(alpha, y)


def beta_expected_ce(alpha, beta, y):
  r"""Expected binary cross-entropy under Beta(α, β): :math:`y(\psi(S) - \psi(\alpha)) + (1-y)(\psi(S) - \psi(\beta))`.

  The 2-class case of `dirichlet_expected_ce` with :math:`S = \alpha + \beta`.

  Args:
    alpha: positive occupied evidence, any shape.
    beta: positive free evidence, the shape of ``alpha``.
    y: the probability that the cell is occupied (a {0, 1} label or soft), the shape of ``alpha``.

  Returns:
    The expected cross-entropy in nats, the shape of ``alpha``.

  Raises:
    ValueError: shape mismatch; for concrete inputs also non-finite or non-positive evidence, or y outside [0, 1].
  """
  alpha, beta, y = _array(alpha), _array(beta), _array(y)
  _check_beta(alpha, beta, y, None)
  return _expected_ce(*_beta_arrays(alpha, beta, y, None)[:2])


def kl_to_uniform(alpha, y):
  r"""KL(Dir(α̃) ‖ Dir(1)) with :math:`\tilde\alpha = y + (1 - y)\alpha`: the evidence of the true class removed.

  For a one-hot y the true class's concentration becomes 1, so the term penalises only evidence for the wrong
  classes (0 when all of them are 1, whatever the true class's evidence). Uses
  `msmem_jax.evidential.dirichlet_kl` (float32-stable, clamped at 0). A Beta is the 2-class case: pass
  ``alpha = stack([α, β], -1)``, ``y = stack([y, 1 - y], -1)``, or use `beta_kl_to_uniform`.

  Args:
    alpha: positive concentrations, shape (..., C).
    y: one-hot or soft targets (..., C), or integer class ids (...) in [0, C).

  Returns:
    The KL in nats (≥ 0), shape (...).

  Raises:
    ValueError: as `dirichlet_expected_ce`.
  """
  alpha, y = _array(alpha), _array(y)
  alpha, y, _ = _dirichlet_arrays(alpha, y, None, ids=_check_dirichlet(alpha, y, None)[0])
  return _kl_uniform(alpha, y)


def beta_kl_to_uniform(alpha, beta, y):
  r"""KL(Beta(α̃, β̃) ‖ Beta(1, 1)), :math:`\tilde\alpha = y + (1-y)\alpha`, :math:`\tilde\beta = (1-y) + y\beta`.

  The 2-class case of `kl_to_uniform`.

  Args:
    alpha: positive occupied evidence, any shape.
    beta: positive free evidence, the shape of ``alpha``.
    y: the probability of occupied, the shape of ``alpha``.

  Returns:
    The KL in nats (≥ 0), the shape of ``alpha``.

  Raises:
    ValueError: as `beta_expected_ce`.
  """
  alpha, beta, y = _array(alpha), _array(beta), _array(y)
  _check_beta(alpha, beta, y, None)
  return _kl_uniform(*_beta_arrays(alpha, beta, y, None)[:2])


def annealing(step, k_max=1.0, ramp_steps=1000):
  """The KL weight of MEM's "variable" schedule: ``k = min(k_max · step / ramp_steps, k_max)``.

  Args:
    step: the optimiser step (≥ 0), a Python number or a (traced) scalar array.
    k_max: the final weight (≥ 0).
    ramp_steps: steps of the linear ramp (> 0).

  Returns:
    k, a float scalar: 0 at step 0, k_max/2 at ramp_steps/2, k_max from ramp_steps on (a traced negative step
    gives 0).

  Raises:
    ValueError: for concrete inputs, a negative or non-finite step, a negative k_max, or a non-positive ramp_steps.
  """
  _check_scalar("step", step, 0.0)
  _check_scalar("k_max", k_max, 0.0)
  _check_scalar("ramp_steps", ramp_steps, 0.0, strict=True)
  return _annealing(step, k_max, ramp_steps)


def evidential_loss(alpha, y, step, mask=None, k_max=1.0, ramp_steps=1000):
  """EDL loss of a Dirichlet head: the mean over the (masked) cells of expected CE + k·KL-to-uniform.

  Args:
    alpha: positive concentrations, shape (..., C).
    y: one-hot or soft targets (..., C), or integer class ids (...) in [0, C).
    step: the optimiser step; the KL weight is ``annealing(step, k_max, ramp_steps)``.
    mask: optional evaluated cells, bool (or {0, 1}) broadcastable to (...); none selected gives 0.
    k_max: final KL weight.
    ramp_steps: length of the KL ramp.

  Returns:
    The scalar loss.

  Raises:
    ValueError: as `dirichlet_expected_ce` and `annealing`, and a mask that does not fit the cells or is not 0/1.
  """
  k = annealing(step, k_max, ramp_steps)
  alpha, y = _array(alpha), _array(y)
  ids, mask = _check_dirichlet(alpha, y, None if mask is None else _array(mask))
  return _dirichlet_loss(alpha, y, mask, k, ids=ids)


def beta_evidential_loss(alpha, beta, y, step, mask=None, k_max=1.0, ramp_steps=1000):
  """EDL loss of a Beta (occupancy) head: the mean over the (masked) cells of expected CE + k·KL-to-uniform.

  Args:
    alpha: positive occupied evidence, any shape.
    beta: positive free evidence, the shape of ``alpha``.
    y: the probability of occupied ({0, 1} or soft), the shape of ``alpha``.
    step: the optimiser step; the KL weight is ``annealing(step, k_max, ramp_steps)``.
    mask: optional evaluated cells, bool (or {0, 1}) broadcastable to ``alpha``'s shape; none selected gives 0.
    k_max: final KL weight.
    ramp_steps: length of the KL ramp.

  Returns:
    The scalar loss.

  Raises:
    ValueError: as `beta_expected_ce` and `annealing`, and a mask that does not fit the cells or is not 0/1.
  """
  k = annealing(step, k_max, ramp_steps)
  alpha, beta, y = _array(alpha), _array(beta), _array(y)
  mask = _check_beta(alpha, beta, y, None if mask is None else _array(mask))
  return _beta_loss(alpha, beta, y, mask, k)


def cnabu_loss(occ_evidence, sem_evidence, occ_target, sem_target, step, occ_mask=None, sem_mask=None,
               semantic_weight=1.0, k_max=1.0, ramp_steps=1000):
  """MEM's σ_o training loss: occupancy EDL loss + ``semantic_weight`` × semantic EDL loss.

  Args:
    occ_evidence: Beta evidence (..., nx, ny, nz, 2), ``[..., 0] = α`` (occupied), ``[..., 1] = β`` (free).
    sem_evidence: Dirichlet concentrations (..., nx, ny, C), the same leading (..., nx, ny).
    occ_target: occupancy ground truth (..., nx, ny, nz) in {0, 1} (bool, int or float; soft values in [0, 1]
      are accepted too).
    sem_target: semantic ground truth, integer class ids (..., nx, ny) or one-hot / soft (..., nx, ny, C).
    step: the optimiser step (KL annealing).
    occ_mask: optional evaluated voxels, broadcastable to (..., nx, ny, nz) (e.g. the shelf interior).
    sem_mask: optional evaluated cells, broadcastable to (..., nx, ny).
    semantic_weight: weight of the semantic head (MEM: 1).
    k_max: final KL weight (MEM: 1).
    ramp_steps: length of the KL ramp (MEM: 1000).

  Returns:
    ``(total, metrics)``: the scalar loss and a dict of scalars — ``loss``, ``occupancy_loss``,
    ``semantic_loss`` (each CE + k·KL), ``occupancy_ce``, ``occupancy_kl``, ``semantic_ce``, ``semantic_kl``
    (masked means), ``kl_weight`` (k), ``occupancy_cells`` and ``semantic_cells`` (how many were evaluated).

  Raises:
    ValueError: shapes that do not fit each other, and (concrete inputs) the value errors of the head losses, a
      negative or non-finite ``semantic_weight``.
  """
  occ_evidence, sem_evidence = _array(occ_evidence), _array(sem_evidence)
  occ_target, sem_target = _array(occ_target), _array(sem_target)
  occ_mask = None if occ_mask is None else _array(occ_mask)
  sem_mask = None if sem_mask is None else _array(sem_mask)
  occ_shape, sem_shape = tuple(occ_evidence.shape), tuple(sem_evidence.shape)
  if len(occ_shape) < 4 or occ_shape[-1] != 2:
    raise ValueError(f"occ_evidence must have shape (..., nx, ny, nz, 2), got {occ_shape}")
  if len(sem_shape) < 3:
    raise ValueError(f"sem_evidence must have shape (..., nx, ny, C), got {sem_shape}")
  if occ_shape[:-2] != sem_shape[:-1]:
    raise ValueError(f"sem_evidence's leading (..., nx, ny) {sem_shape[:-1]} must match occ_evidence's "
                     f"{occ_shape[:-2]} (occ_evidence {occ_shape}, sem_evidence {sem_shape})")
  _check_same_shape("occ_target", occ_target, "occ_evidence[..., 0]", occ_shape[:-1])
  _check_scalar("semantic_weight", semantic_weight, 0.0)
  k = annealing(step, k_max, ramp_steps)
  occ_view = np.asarray(occ_evidence) if is_concrete(occ_evidence) else occ_evidence  # host-side slices
  occ_mask = _check_beta(occ_view[..., 0], occ_view[..., 1], occ_target, occ_mask,
                         names=("occ_evidence[..., 0]", "occ_evidence[..., 1]", "occ_target", "occ_mask"))
  sem_ids, sem_mask = _check_dirichlet(sem_evidence, sem_target, sem_mask,
                                       names=("sem_evidence", "sem_target", "sem_mask"))
  return _cnabu_loss(occ_evidence, sem_evidence, occ_target, sem_target, occ_mask, sem_mask, k, semantic_weight,
                     sem_ids=sem_ids)
