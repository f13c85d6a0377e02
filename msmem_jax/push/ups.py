"""Uncertainty-informed push sampling (UPS) with visibility corridors, after arXiv 2506.02286 (MS-MEM §III-D).

All work is 2-D on the belief's top-down maps, restricted to the shelf interior (`maps.shelf_roi`), in static
shapes (one jit per grid/config; no Python loops over cells or rays). For one belief (mem_reference.md §5.2):

1. **Uncertainty field** u = semantic Dirichlet uncertainty K/S per cell, zeroed below
   ``uncertainty_floor`` (u = 0 cells are *certain*).
2. **Instances**: cells whose estimated class is not background and whose confidence (max Dirichlet mean)
   is ≥ ``min_confidence``, split into 4-connected components (per class by default; `maps.instance_labels`
   — MEM uses a distance-transform watershed instead).
3. **Points of interest**: multi-source shortest paths from all certain cells, entering a cell costs its
   u (`maps.multi_source_costs`; if no cell is certain the front row is the source); the ≤ ``n_poi``
   uncertain cells of largest accumulated cost at least ``poi_spacing`` apart — the centres of the
   largest, deepest uncertain regions.
4. **Visibility corridor** per POI: a ray from each front-row cell centre to the POI centre, sampled every
   ``ray_step`` cells; adjacent rays with the same ordered instance sequence merge into a corridor, scored
   by `corridors.group_corridors` with ``view_weights``. The POI's score is its best corridor's; POIs are
   ranked by it (lower first). The **occluder** is the first instance on the best corridor from its front end. A best
   corridor that crosses no object means the POI is visible from the front: it gets no push (as in MEM),
   unless ``occluded_corridors_only`` restricts the choice to corridors that cross ≥ 1 object.
5. **Push direction**: ``n_push_rays`` rays of ``push_ray_length`` from the occluder's centroid over the
   angles ``push_angles`` (measured from −y, the direction towards the robot: 60°–300° never points within
   60° of the robot), clipped to the shelf, grouped into corridors of at most ``push_max_width`` rays
   (the occluder's own cells ignored) and scored with ``push_weights`` (length weight −10: long free
   corridors win). The best corridor gives the angle range [θ_first, θ_last].
6. **Contacts and pushes**: per POI ``samples_per_poi`` pushes; each draws θ ~ U[θ_first, θ_last] and a
   length L ~ U(``push_length``). Contact rule (exact in static shapes, replaces MEM's contour arc): march
   from the occluder's centroid along −d(θ) in ``ray_step`` steps; the contact point is the first sample
   past the occluder's outermost cell on that ray (within one step of its boundary, on the side opposite to
   the push), so every push goes through the centroid. The start is the contact moved back
   ``start_offset`` along −d (MEM shifts towards the robot instead), the end is start + L·d, and L is
   clipped so the end stays inside the shelf interior less ``wall_margin``; pushes shorter than
   ``min_push_length`` after clipping, starts outside the interior (a start up to ``start_offset`` in front
   of the opening is allowed), starts or contacts on another object's cells and contact rays that miss the
   occluder are invalid. Tool height: ``shelf.interior_lower[2] + tool_height``.

Ties (equal corridor scores, common in free space) go to the first corridor in fan order: the lowest
push angle, i.e. towards +x and the front (θ = 60°) first when the free space is symmetric.
POIs that produce pushes are ranked before those that do not.

Output: a `PushCandidates` of capacity ``n_poi · samples_per_poi``, grouped by POI rank, deterministic given
the PRNG key. `ups_analysis` returns the intermediate maps and choices (`UPSInfo`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax.belief import Belief, estimated_class
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.push import maps
from msmem_jax.push.candidates import PushCandidates
from msmem_jax.push.corridors import CorridorWeights, cast_ray_features, exit_distance, group_corridors
from msmem_jax.robot.workspace import ShelfSpec


@dataclasses.dataclass(frozen=True)
class UPSConfig:
  """Thresholds and weights of the uncertainty-informed push sampler (hashable: a static jit argument).

  Attributes:
    uncertainty_floor: semantic uncertainty K/S below which a cell counts as certain (u = 0). 2506.02286: 0.1.
    min_confidence: minimum max-Dirichlet-mean for a cell to belong to an object instance (MEM: 0.2).
    instances_by_class: 4-connected components split by estimated class (False: one binary object mask).
    n_poi: number of points of interest (4).
    poi_spacing: minimum distance between POIs (metres; 20 cells at 5 mm = 0.10).
    ray_step: spacing of ray samples (cells).
    max_ray_objects: stored length of a ray's instance sequence (longer sequences compare truncated; the
      object count stays exact).
    length_norm: metres that divide mean ray lengths in the scores (MEM: 200 cells at 5 mm = 1.0).
    view_weights, view_max_width: visibility-corridor score and width cap (None: no cap; MEM's 200 is
      wider than any shelf row).
    occluded_corridors_only: choose a POI's best corridor among those crossing ≥ 1 object.
    push_angles: (min, max) push-direction angles in degrees from −y (towards the robot) — (60, 300).
    n_push_rays: rays in the push fan (144).
    push_ray_length: metres (0.20).
    push_weights, push_max_width: push-corridor score (length weight −10) and width cap (15 rays).
    samples_per_poi: pushes drawn per POI (MEM pipeline: 5).
    push_length: (min, max) metres of U[min, max] (0.05, 0.25).
    min_push_length: metres; shorter pushes (after clipping at the walls) are invalid.
    start_offset: metres the start is moved back from the contact point (0.02).
    tool_height: fingertip height above the shelf floor (metres; MEM ≈ 0.06).
    wall_margin: metres kept between push ends / starts and the side, back walls (and the front edge for ends).
    max_iterations: cap on the shortest-path / component rounds (None: until convergence).
  """

  uncertainty_floor: float = 0.1
  min_confidence: float = 0.2
  instances_by_class: bool = True
  n_poi: int = 4
  poi_spacing: float = 0.10
  ray_step: float = 0.5
  max_ray_objects: int = 8
  length_norm: float = 1.0
  view_weights: CorridorWeights = CorridorWeights(5.0, 5.0, 2.0, 5.0)
  view_max_width: int | None = None
  occluded_corridors_only: bool = False
  push_angles: tuple[float, float] = (60.0, 300.0)
  n_push_rays: int = 144
  push_ray_length: float = 0.20
  push_weights: CorridorWeights = CorridorWeights(5.0, -10.0, 2.0, 5.0)
  push_max_width: int | None = 15
  samples_per_poi: int = 5
  push_length: tuple[float, float] = (0.05, 0.25)
  min_push_length: float = 0.02
  start_offset: float = 0.02
  tool_height: float = 0.06
  wall_margin: float = 0.0
  max_iterations: int | None = None

  def __post_init__(self):
    def pos_int(name):
      v = getattr(self, name)
      if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"UPSConfig.{name} must be a positive integer, got {v!r}")

    for name in ("n_poi", "max_ray_objects", "n_push_rays", "samples_per_poi"):
      pos_int(name)
    for name in ("view_max_width", "push_max_width", "max_iterations"):
      if getattr(self, name) is not None:
        pos_int(name)
    for name in ("uncertainty_floor", "poi_spacing", "min_push_length", "start_offset", "tool_height",
                 "wall_margin"):
      v = getattr(self, name)
      if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
        raise ValueError(f"UPSConfig.{name} must be a finite number ≥ 0, got {v!r}")
    for name in ("ray_step", "length_norm", "push_ray_length"):
      v = getattr(self, name)
      if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
        raise ValueError(f"UPSConfig.{name} must be a positive number, got {v!r}")
    if not (0.0 <= self.min_confidence <= 1.0):
      raise ValueError(f"UPSConfig.min_confidence must lie in [0, 1], got {self.min_confidence!r}")
    a0, a1 = self.push_angles
    if not (0.0 <= a0 <= a1 <= 360.0):
      raise ValueError(f"UPSConfig.push_angles must satisfy 0 ≤ min ≤ max ≤ 360 degrees, "
                       f"got {self.push_angles!r}")
    l0, l1 = self.push_length
    if not (0.0 < l0 <= l1):
      raise ValueError(f"UPSConfig.push_length must satisfy 0 < min ≤ max metres, got {self.push_length!r}")
    for name in ("view_weights", "push_weights"):
      if not isinstance(getattr(self, name), CorridorWeights):
        raise ValueError(f"UPSConfig.{name} must be a CorridorWeights, got {getattr(self, name)!r}")

  @property
  def capacity(self) -> int:
    """Static number of candidate slots, ``n_poi · samples_per_poi``."""
    return self.n_poi * self.samples_per_poi


@struct.dataclass
class UPSInfo:
  """Intermediate results of UPS for one belief (POI arrays in rank order, best first).

  Attributes:
    uncertainty: ``(nx, ny)`` floored semantic uncertainty (0 outside the shelf interior).
    instances: ``(nx, ny)`` int32 instance ids (0 = none).
    cost: ``(nx, ny)`` accumulated shortest-path cost (inf where unreachable / outside).
    poi_cell: ``(n_poi, 2)`` int32 cell index of each POI; poi_xy ``(n_poi, 2)`` world x, y.
    poi_valid: ``(n_poi,)`` bool (a POI exists).
    poi_score: ``(n_poi,)`` best visibility-corridor score (inf for invalid POIs).
    view_objects: ``(n_poi,)`` objects crossed by the best visibility corridor.
    view_width: ``(n_poi,)`` its width (rays).
    occluder: ``(n_poi,)`` int32 instance to push (0 = none).
    centroid_xy: ``(n_poi, 2)`` world centroid of the occluder.
    push_angle_range: ``(n_poi, 2)`` [θ_first, θ_last] (radians from −y) of the best push corridor.
    push_score: ``(n_poi,)`` best push-corridor score.
    active: ``(n_poi,)`` bool: valid POI with an occluder (it produces candidates).
  """

  uncertainty: jax.Array
  instances: jax.Array
  cost: jax.Array
  poi_cell: jax.Array
  poi_xy: jax.Array
  poi_valid: jax.Array
  poi_score: jax.Array
  view_objects: jax.Array
  view_width: jax.Array
  occluder: jax.Array
  centroid_xy: jax.Array
  push_angle_range: jax.Array
  push_score: jax.Array
  active: jax.Array


def direction_from_angle(theta):
  """Unit (x, y) direction at angle θ (radians) from −y (towards the robot): θ = π points into the shelf."""
  return jnp.stack([jnp.sin(theta), -jnp.cos(theta)], axis=-1)


def _check(belief: Belief, grid: GridSpec):
  if not isinstance(grid, GridSpec):
    raise ValueError(f"grid must be a GridSpec, got {type(grid).__name__}")
  belief.validate(grid)


def ups_analysis(belief: Belief, grid: GridSpec, config: UPSConfig = UPSConfig(),
                 shelf: ShelfSpec = ShelfSpec()) -> UPSInfo:
  """Steps 1–5 of UPS (maps, POIs, visibility corridors, occluders, push corridors); see the module doc."""
  _check(belief, grid)
  cfg = config
  nx, ny = grid.shape2d
  vs = grid.voxel_size
  bounds = maps.shelf_roi(grid, shelf)
  i0, i1, j0, j1 = bounds
  roi = jnp.asarray(maps.roi_mask(grid, shelf))

  u = jnp.where(roi, maps.uncertainty_field(belief, cfg.uncertainty_floor), 0.0)
  cls = estimated_class(belief)
  obj = roi & (cls != 0) & (maps.semantic_confidence(belief) >= cfg.min_confidence)
  inst, _ = maps.instance_labels(obj, cls if cfg.instances_by_class else None, cfg.max_iterations)
  occ2 = maps.occupancy_2d(belief)

  certain = roi & (u <= 0.0)
  front = np.zeros((nx, ny), bool)
  front[i0:i1, j0] = True
  sources = jnp.where(jnp.any(certain), certain, jnp.asarray(front))
  cost = maps.multi_source_costs(u, sources, roi, cfg.max_iterations)
  eligible = roi & (u > 0) & jnp.isfinite(cost) & (cost > 0)
  poi_cell, poi_valid, _ = maps.points_of_interest(cost, eligible, cfg.n_poi, cfg.poi_spacing / vs)

  # visibility corridors: rays from each front-row cell centre to the POI centre
  n_front = i1 - i0
  tgt = jnp.stack([jnp.arange(i0, i1, dtype=jnp.float32) + 0.5, jnp.full((n_front,), j0 + 0.5, jnp.float32)], -1)
  diag = math.hypot(i1 - i0, j1 - j0)
  n_view = int(math.ceil(diag / cfg.ray_step)) + 2
  n_push = int(math.ceil(cfg.push_ray_length / vs / cfg.ray_step)) + 1
  theta = jnp.deg2rad(jnp.linspace(cfg.push_angles[0], cfg.push_angles[1], cfg.n_push_rays))
  fan = direction_from_angle(theta)
  ii, jj = jnp.meshgrid(jnp.arange(nx, dtype=jnp.float32) + 0.5, jnp.arange(ny, dtype=jnp.float32) + 0.5,
                        indexing="ij")

  def per_poi(cell, ok):
    p = cell.astype(jnp.float32) + 0.5
    vec = p[None, :] - tgt
    length = jnp.linalg.norm(vec, axis=-1)
    dirs = vec / jnp.maximum(length, 1e-6)[:, None]
    rays = cast_ray_features(inst, occ2, tgt, dirs, length, n_view, cfg.ray_step, bounds, 0,
                             cfg.max_ray_objects)
    cor = group_corridors(rays, cfg.view_weights, cfg.length_norm / vs, cfg.view_max_width)
    score = cor.score
    if cfg.occluded_corridors_only:
      score = jnp.where(cor.n_objects > 0, score, jnp.inf)
    b = jnp.argmin(score)
    occluder = jnp.where(jnp.isfinite(score[b]) & (cor.n_objects[b] > 0), cor.objects[b, 0], 0)
    sel = inst == occluder
    cnt = jnp.maximum(jnp.sum(sel), 1)
    centroid = jnp.stack([jnp.sum(jnp.where(sel, ii, 0.0)), jnp.sum(jnp.where(sel, jj, 0.0))]) / cnt
    # push fan from the centroid, clipped to the shelf interior
    org = jnp.broadcast_to(centroid, fan.shape)
    plen = jnp.minimum(cfg.push_ray_length / vs, exit_distance(org, fan, bounds))
    prays = cast_ray_features(inst, occ2, org, fan, plen, n_push, cfg.ray_step, bounds, occluder,
                              cfg.max_ray_objects)
    pcor = group_corridors(prays, cfg.push_weights, cfg.length_norm / vs, cfg.push_max_width)
    pb = pcor.best()
    rng = jnp.stack([theta[pcor.first_ray[pb]], theta[pcor.last_ray[pb]]])
    active = ok & (occluder > 0) & jnp.isfinite(pcor.score[pb])
    return (jnp.where(ok, score[b], jnp.inf), cor.n_objects[b], cor.width[b], occluder, centroid, rng,
            pcor.score[pb], active)

  score, vobj, vwid, occluder, centroid, rng, pscore, active = jax.vmap(per_poi)(poi_cell, poi_valid)
  # rank: POIs with an occluder first, then by score (stable)
  key = jnp.where(active, score, jnp.inf)
  order = jnp.lexsort((key, ~active))
  take = lambda x: jnp.take(x, order, axis=0)
  origin = jnp.asarray(grid.origin[:2], jnp.float32)
  poi_cell = take(poi_cell)
  return UPSInfo(uncertainty=u, instances=inst, cost=cost, poi_cell=poi_cell,
                 poi_xy=origin + (poi_cell.astype(jnp.float32) + 0.5) * vs, poi_valid=take(poi_valid),
                 poi_score=take(score), view_objects=take(vobj), view_width=take(vwid), occluder=take(occluder),
                 centroid_xy=origin + take(centroid) * vs, push_angle_range=take(rng), push_score=take(pscore),
                 active=take(active))


def _slab(start, d, lo, hi):
  """``[t_in, t_out]`` of t ≥ 0 with ``start + t·d`` inside the box ``[lo, hi]`` (empty: t_in > t_out)."""
  moving = jnp.abs(d) > 1e-9
  safe = jnp.where(moving, d, 1.0)
  a, b = (lo - start) / safe, (hi - start) / safe
  inside = (start >= lo) & (start <= hi)
  t_min = jnp.where(moving, jnp.minimum(a, b), jnp.where(inside, -jnp.inf, jnp.inf))
  t_max = jnp.where(moving, jnp.maximum(a, b), jnp.where(inside, jnp.inf, -jnp.inf))
  return jnp.maximum(jnp.max(t_min, axis=-1), 0.0), jnp.min(t_max, axis=-1)


def _instance_at(inst, xy, origin, vs):
  """Instance id under world points ``xy (..., 2)`` (0 outside the map)."""
  nx, ny = inst.shape
  c = jnp.floor((xy - origin) / vs).astype(jnp.int32)
  ok = (c[..., 0] >= 0) & (c[..., 0] < nx) & (c[..., 1] >= 0) & (c[..., 1] < ny)
  return jnp.where(ok, inst[jnp.clip(c[..., 0], 0, nx - 1), jnp.clip(c[..., 1], 0, ny - 1)], 0)


def ups_pushes(belief: Belief, grid: GridSpec, key, config: UPSConfig = UPSConfig(),
               shelf: ShelfSpec = ShelfSpec(), return_info: bool = False):
  """Uncertainty-informed push candidates (2506.02286) for one belief.

  Args:
    belief: the `Belief` on ``grid``.
    grid: its `GridSpec` (static under jit).
    key: PRNG key (the output is deterministic given it).
    config: `UPSConfig` (static).
    shelf: the shelf compartment (static).
    return_info: also return the `UPSInfo` (static).

  Returns:
    `PushCandidates` of capacity ``config.capacity`` (slot ``r · samples_per_poi + s`` is sample s of the
    POI of rank r), and the `UPSInfo` if ``return_info``.
  """
  cfg = config
  info = ups_analysis(belief, grid, cfg, shelf)
  vs = grid.voxel_size
  origin = jnp.asarray(grid.origin[:2], jnp.float32)
  lo_i = jnp.asarray(shelf.interior_lower[:2], jnp.float32)
  hi_i = jnp.asarray(shelf.interior_upper[:2], jnp.float32)
  m = cfg.wall_margin
  end_lo, end_hi = lo_i + m, hi_i - m
  start_lo = jnp.stack([lo_i[0] + m, lo_i[1] - cfg.start_offset])
  start_hi = hi_i - m
  n_contact = int(math.ceil(cfg.push_ray_length / vs / cfg.ray_step)) + 1
  ts = jnp.arange(n_contact, dtype=jnp.float32) * cfg.ray_step
  nx, ny = grid.shape2d
  inst = info.instances
  s = cfg.samples_per_poi
  keys = jax.random.split(key, cfg.n_poi)

  def per_poi(k, occluder, centroid_xy, rng, active, rank, score):
    k_theta, k_len = jax.random.split(k)
    v = jax.random.uniform(k_theta, (s,))
    theta = rng[0] + v * (rng[1] - rng[0])
    d = direction_from_angle(theta)  # (s, 2)
    c = (centroid_xy - origin) / vs  # cell coordinates
    pts = c[None, None, :] - ts[None, :, None] * d[:, None, :]  # (s, T, 2)
    cell = jnp.floor(pts).astype(jnp.int32)
    ing = (cell[..., 0] >= 0) & (cell[..., 0] < nx) & (cell[..., 1] >= 0) & (cell[..., 1] < ny)
    hit = ing & (inst[jnp.clip(cell[..., 0], 0, nx - 1), jnp.clip(cell[..., 1], 0, ny - 1)] == occluder)
    k_out = jnp.max(jnp.where(hit, jnp.arange(n_contact)[None, :], -1), axis=1)
    contact = origin + (c[None, :] - ((k_out + 1).astype(jnp.float32) * cfg.ray_step)[:, None] * d) * vs
    start = contact - cfg.start_offset * d
    length = jax.random.uniform(k_len, (s,), minval=cfg.push_length[0], maxval=cfg.push_length[1])
    start_ok = jnp.all((start >= start_lo) & (start <= start_hi), axis=-1)
    # the end must lie inside the interior (less the margin); a start in front of the opening enters it first
    t_in, t_out = _slab(start, d, end_lo, end_hi)
    length = jnp.clip(length, t_in, t_out)
    length = jnp.where(t_in <= t_out, length, 0.0)
    clear = (_instance_at(inst, contact, origin, vs) == 0) & (_instance_at(inst, start, origin, vs) == 0)
    valid = active & (k_out >= 0) & start_ok & clear & (length >= cfg.min_push_length)
    end = start + length[:, None] * d
    return (start, end, valid, contact, jnp.full((s,), rank, jnp.int32), jnp.full((s,), occluder, jnp.int32),
            jnp.full((s,), score, jnp.float32))

  out = jax.vmap(per_poi)(keys, info.occluder, info.centroid_xy, info.push_angle_range, info.active,
                          jnp.arange(cfg.n_poi), info.poi_score)
  start, end, valid, contact, poi, occ, score = (x.reshape((cfg.capacity,) + x.shape[2:]) for x in out)
  height = jnp.full((cfg.capacity,), shelf.interior_lower[2] + cfg.tool_height, jnp.float32)
  cands = PushCandidates(start_xy=start, end_xy=end, height=height, valid=valid, contact_xy=contact, poi=poi,
                         occluder=occ, score=jnp.where(valid, score, 0.0)).masked()
  return (cands, info) if return_info else cands
