"""Belief predictors σ_o, σ_p, σ_g (Eq. 3): the `Predictor` protocol and its **geometric** implementation.

The learned CNABUs (observation, push and grasp U-Nets) are one implementation of this protocol; the
`GeometricPredictor` here is another, rule-based one, named for what it is:

* σ_o — the geometric ray-casting update (`msmem_jax.belief.integrate_observation`).
* σ_p — a push moves the contacted object: its top-down footprint (the connected component of occupied
  columns first touched along the push segment) and the occupied voxels above it shift by the push
  displacement (end point − contact point), so the object ends where the tool stops.
* σ_g — a grasp removes the contacted object (the component under the grasp centre).

For both, the voxels the tool sweeps become free; the object's old voxels become free (the object left
them); the voxels it occluded — those behind it along +y (away from the cameras), up to the next occupied
voxel — return to the prior; its old top-down cells become background (its voxels are now known free, so
the floor is what a camera would see there; ``vacated="background"``, the cell's total evidence moves to
class 0) or return to the prior Dirichlet (``vacated="prior"``), and (push) its new cells take its Dirichlet. Only the contacted object is moved: chain pushes of neighbours are not modelled. Instead (``disturb``), every
other object the tool sweeps through — or, for a push, the moved object lands on — loses its certainty: its
columns' voxels and cells return to the prior (it will be somewhere else, nobody knows where). With
``DOIGParams(certain_in="before")`` those cells count in the collateral-disturbance term of Eq. 7.
All functions are pure and single-candidate; batch with `jax.vmap` (see `predict_pushes`, `predict_grasps`).

**Static part, traced params.** A predictor is a hashable object (a static argument of the jitted planner)
whose methods take its parameters first: ``predictor.push(params, belief, start_xy, end_xy, swept, grid)``.
``params`` is any pytree and is traced, so a learned predictor's weights are arguments of the compiled
program, not constants in it, and one compilation serves every checkpoint (`msmem_jax.models.seam`:
`nnx_predictor` splits a Flax NNX module into such a pair). The `GeometricPredictor` has no parameters: its
``params`` is an empty pytree (``None``, the default everywhere, or ``()``); its config stays static, since
it fixes loop counts and sample sizes.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import jax
import jax.numpy as jnp

from msmem_jax.belief import Belief, ObservationParams, expected_occupancy, flood_fill, integrate_observation
from msmem_jax.geometry.camera import Intrinsics
from msmem_jax.geometry.grid import GridSpec


class Predictor(Protocol):
  """σ_o, σ_p, σ_g: pure functions of traced ``params`` and a belief to a predicted belief (Eq. 3).

  The object is the static part (hashable: a static argument of a jitted `mmas.decide`); ``params`` (any pytree,
  e.g. an `nnx.State`; empty for the `GeometricPredictor`) is traced.
  """

  def observe(self, params, belief: Belief, depth, labels, intrinsics: Intrinsics, pose, grid: GridSpec) -> Belief:
    """σ_o: the belief after an observation."""

  def push(self, params, belief: Belief, start_xy, end_xy, swept, grid: GridSpec) -> Belief:
    """σ_p: the belief after a push from ``start_xy`` to ``end_xy`` whose tool sweeps ``swept``."""

  def grasp(self, params, belief: Belief, center_xy, swept, grid: GridSpec) -> Belief:
    """σ_g: the belief after grasping (and removing) the object at ``center_xy``, sweeping ``swept``."""


def _no_params(params, who: str):
  """Raise unless ``params`` is an empty pytree (weights handed to a predictor that has none are a mistake)."""
  if jax.tree.leaves(params):
    raise ValueError(f"{who} has no parameters; got a params pytree with {len(jax.tree.leaves(params))} leaves "
                     f"(pass None, or use the predictor those weights belong to)")


@dataclasses.dataclass(frozen=True)
class GeometricPredictorConfig:
  """Parameters of the rule-based predictors.

  Attributes:
    occupied: a voxel whose expected occupancy exceeds this is an object voxel (the prior, 0.5, is not).
    free_evidence: β given to voxels that become known free (α is left at the prior).
    prior_evidence: the Beta/Dirichlet prior that reset voxels and cells return to.
    max_object_size: metres; bounds the footprint flood fill (its iterations = size / voxel).
    segment_samples: points sampled along a push segment to find the first contact.
    disturb: other objects hit by the swept volume (or under a pushed object's new footprint) return to
      the prior (module docstring).
    vacated: what the object's old top-down cells become: ``"background"`` (class 0 with the cell's total
      evidence) or ``"prior"`` (the prior Dirichlet).
    observation: parameters of σ_o.
  """

  occupied: float = 0.5
  free_evidence: float = 10.0
  prior_evidence: float = 1.0
  max_object_size: float = 0.25
  segment_samples: int = 64
  disturb: bool = True
  vacated: str = "background"
  observation: ObservationParams = ObservationParams()

  def __post_init__(self):
    if not (0.0 < self.occupied < 1.0):
      raise ValueError(f"occupied must be in (0, 1), got {self.occupied}")
    if self.free_evidence <= 0 or self.prior_evidence <= 0:
      raise ValueError("free_evidence and prior_evidence must be positive")
    if self.vacated not in ("background", "prior"):
      raise ValueError(f"vacated must be 'background' or 'prior', got {self.vacated!r}")
    if self.max_object_size <= 0 or self.segment_samples < 2:
      raise ValueError("max_object_size must be positive and segment_samples ≥ 2")


def footprint(belief: Belief, config: GeometricPredictorConfig = GeometricPredictorConfig()):
  """``(nx, ny)`` bool: columns holding at least one object voxel."""
  return jnp.any(expected_occupancy(belief) > config.occupied, axis=-1)


def _one_cell(i, j, ok, grid: GridSpec):
  return jnp.zeros(grid.shape2d, bool).at[i, j].set(ok)


def _shift2d(x, di, dj, fill):
  """``x`` shifted by (di, dj) cells along the first two axes, filling uncovered cells with ``fill``."""
  nx, ny = x.shape[:2]
  rolled = jnp.roll(x, (di, dj), axis=(0, 1))
  ii = jnp.arange(nx)[:, None] - di
  jj = jnp.arange(ny)[None, :] - dj
  inside = (ii >= 0) & (ii < nx) & (jj >= 0) & (jj < ny)
  inside = inside.reshape(inside.shape + (1,) * (x.ndim - 2))
  return jnp.where(inside, rolled, fill)


def _disturb(belief: Belief, comp, seeds, foot, iterations: int, cfg: GeometricPredictorConfig):
  """Objects (footprint components other than ``comp``) containing a cell of ``seeds`` return to the prior."""
  if not cfg.disturb:
    return belief
  others = foot & ~comp
  hit = flood_fill(seeds & others, others, iterations)
  occ3 = expected_occupancy(belief) > cfg.occupied
  occupancy = jnp.where((hit[..., None] & occ3)[..., None], cfg.prior_evidence, belief.occupancy)
  semantic = jnp.where(hit[..., None], cfg.prior_evidence, belief.semantic)
  return Belief(occupancy, semantic)


def vacate(belief: Belief, comp, swept, cfg: GeometricPredictorConfig):
  """``(belief, obj)``: the belief after the object(s) on the cells ``comp`` ``(nx, ny)`` left them — their object
  voxels (``obj``, ``(nx, ny, nz)``: ``E > occupied`` on ``comp``) and the ``swept`` voxels become free, the voxels
  they occluded along +y (up to the next occupied voxel) return to the prior, and their cells are vacated
  (``cfg.vacated``)."""
  prob = expected_occupancy(belief)
  occ3 = prob > cfg.occupied
  obj = comp[..., None] & occ3
  behind = jnp.cumsum(obj, axis=1) > 0  # at or behind the object along +y, per (x, z)
  blocked = jnp.cumsum(occ3 & ~obj & behind, axis=1) > 0  # past the next other surface
  shadow = behind & ~obj & ~blocked & ~occ3
  prior = jnp.full(belief.occupancy.shape, cfg.prior_evidence, jnp.float32)
  free = prior.at[..., 1].set(cfg.free_evidence)
  occupancy = jnp.where(shadow[..., None], prior, belief.occupancy)
  occupancy = jnp.where((obj | swept)[..., None], free, occupancy)
  if cfg.vacated == "prior":
    vacated = jnp.full(belief.semantic.shape, cfg.prior_evidence, belief.semantic.dtype)
  else:
    k = belief.semantic.shape[-1]
    total = jnp.sum(belief.semantic, -1, keepdims=True)
    extra = jnp.maximum(total - k * cfg.prior_evidence, 0.0)
    vacated = cfg.prior_evidence + extra * (jnp.arange(k) == 0)
  semantic = jnp.where(comp[..., None], vacated, belief.semantic)
  return Belief(occupancy, semantic), obj


@dataclasses.dataclass(frozen=True)
class GeometricPredictor:
  """Rule-based σ_o / σ_p / σ_g (see the module docstring). Hashable: pass it as a static argument.

  Its methods take the `Predictor` protocol's leading ``params``, which must be an empty pytree (``None``):
  the rules have no weights, and their config is static.
  """

  config: GeometricPredictorConfig = GeometricPredictorConfig()

  def observe(self, params, belief: Belief, depth, labels, intrinsics: Intrinsics, pose, grid: GridSpec,
              stride: int = 1) -> Belief:
    _no_params(params, "GeometricPredictor")
    return integrate_observation(belief, depth, labels, intrinsics, pose, grid, self.config.observation, stride)

  def _iterations(self, grid: GridSpec) -> int:
    return max(1, int(round(self.config.max_object_size / grid.voxel_size)))

  def push(self, params, belief: Belief, start_xy, end_xy, swept, grid: GridSpec) -> Belief:
    _no_params(params, "GeometricPredictor")
    cfg = self.config
    start = jnp.asarray(start_xy, jnp.float32)
    end = jnp.asarray(end_xy, jnp.float32)
    foot = footprint(belief, cfg)
    s = jnp.linspace(0.0, 1.0, cfg.segment_samples)
    pts = start[None] + s[:, None] * (end - start)[None]
    i, j, ok = grid.cell_of(pts)
    touch = ok & foot[i, j]
    first = jnp.argmax(touch)
    hit = jnp.any(touch)
    comp = flood_fill(_one_cell(i[first], j[first], hit, grid), foot, self._iterations(grid))
    contact = pts[first]
    shift = jnp.where(hit, jnp.round((end - contact) / grid.voxel_size), 0.0).astype(jnp.int32)
    swept = jnp.asarray(swept, bool)
    moved_comp = _shift2d(comp, shift[0], shift[1], False)
    hit_cells = jnp.any(swept & (expected_occupancy(belief) > cfg.occupied), -1) | moved_comp
    belief = _disturb(belief, comp, hit_cells, foot, self._iterations(grid), cfg)
    removed, obj = vacate(belief, comp, swept, cfg)
    moved_obj = _shift2d(obj, shift[0], shift[1], False)
    moved_occ = _shift2d(belief.occupancy, shift[0], shift[1], cfg.prior_evidence)
    moved_sem = _shift2d(belief.semantic, shift[0], shift[1], cfg.prior_evidence)
    occupancy = jnp.where(moved_obj[..., None], moved_occ, removed.occupancy)
    semantic = jnp.where(moved_comp[..., None], moved_sem, removed.semantic)
    return Belief(occupancy, semantic)

  def grasp(self, params, belief: Belief, center_xy, swept, grid: GridSpec) -> Belief:
    _no_params(params, "GeometricPredictor")
    cfg = self.config
    i, j, ok = grid.cell_of(jnp.asarray(center_xy, jnp.float32))
    foot = footprint(belief, cfg)
    seed = _one_cell(i, j, ok, grid)
    # the grasp centre lies between the fingers, usually on the object; else take what the fingers touch
    seed = jnp.where(jnp.any(seed & foot), seed, jnp.any(jnp.asarray(swept, bool), -1) & foot)
    comp = flood_fill(seed, foot, self._iterations(grid))
    swept = jnp.asarray(swept, bool)
    hit_cells = jnp.any(swept & (expected_occupancy(belief) > cfg.occupied), -1)
    belief = _disturb(belief, comp, hit_cells, foot, self._iterations(grid), cfg)
    removed, _ = vacate(belief, comp, swept, cfg)
    return removed


def predict_pushes(predictor: Predictor, belief: Belief, start_xy, end_xy, swept, grid: GridSpec,
                   params=None) -> Belief:
  """σ_p for a batch of K pushes: ``start_xy``/``end_xy`` ``(K, 2)``, ``swept`` ``(K, nx, ny, nz)`` → stacked Belief.

  ``params``: the predictor's parameters (shared by the batch; None for the `GeometricPredictor`).
  """
  return jax.vmap(lambda a, b, s: predictor.push(params, belief, a, b, s, grid))(start_xy, end_xy, swept)


def predict_grasps(predictor: Predictor, belief: Belief, center_xy, swept, grid: GridSpec, params=None) -> Belief:
  """σ_g for a batch of K grasps: ``center_xy`` ``(K, 2)``, ``swept`` ``(K, nx, ny, nz)`` → stacked Belief.

  ``params``: the predictor's parameters (shared by the batch; None for the `GeometricPredictor`).
  """
  return jax.vmap(lambda c, s: predictor.grasp(params, belief, c, s, grid))(center_xy, swept)
