r"""Batched gripper collision checks of grasps and their approach paths, against a scene or a belief.

Gripper geometry (`msmem_jax.robot.gripper_points`): fixed surface samples of the 2F-85 boxes and capsules of
`msmem_jax.robot.GripperSpec` — both fingers (pad + link), the palm, the wrist capsule and the
forearm proxy (a capsule from the wrist end towards world −y, which keeps its world orientation). The
point count is static; finger points move with the opening (``x = ±w/2`` in the grasp frame).

The path checked per grasp is the robot's way in (`msmem_jax.robot.grasp_keyframes`, reversed):
fingers open at ``w_open = min(w + open_margin, max_width)``,

1. **at the grasp**: the gripper at the grasp pose;
2. **approach**: backed off along −a by ``approach_distance`` (the pre-grasp pose), then straight out
   towards −y until every gripper point is ``front_clearance`` in front of the shelf
   (``y < interior_lower.y − front_clearance``, the simulator's entry point).

Two targets share this path and the shelf-board test:

* `belief_grasp_collisions` (here, agent side) — a `Belief` on its `GridSpec`: a voxel is an obstacle when
  E[occupancy] > ``occupancy_threshold`` (or, with ``unknown_is_occupied``, when its uncertainty
  2/(α+β) > ``unknown_uncertainty``), optionally dilated by ``margin``. The back-off along −a is
  sampled at ``approach_samples`` poses; the straight exit along −y is exact on the grid (a prefix
  count of obstacles along each y column). The shelf boards (`ShelfSpec.boxes`, axis-aligned) are tested
  analytically; points outside the grid are free space. **The fingers may close on their target**
  (``exempt_gap``): a voxel whose *centre* lies in the open gripper's gap at the grasp pose — between the
  inner finger faces (|x| < w_open/2 in the grasp frame) and in front of the palm (z > the palm's top) — is
  what the pads close on, not an obstacle, on the way in and at the grasp. A gripper point is sampled on the
  pad's inner face, so its voxel is usually one the object shares with the gap (at 1 cm, a surface voxel of
  the grasped object holds the pad point whenever the finger clearance w_open − w is below a voxel); without
  the exemption every grasp collides with its own target. Voxels whose centre lies in the fingers, the
  palm or beside the gap still block, and the boards are tested exactly, so neighbours and the shelf are
  still obstacles. With a ``margin`` the gap shrinks by it on every side.
* `msmem_jax.sim.grasp_collisions.scene_grasp_collisions` (simulator side) — a scene's true polytopes,
  exactly along the path.

``on_approach`` covers the path strictly before the grasp pose; an obstacle penetrated at the grasp pose
is, in practice, also penetrated just before it, so ``at_grasp`` implies ``on_approach``. Accuracy: an
obstacle is found when it overlaps the gripper by more than about the point spacing (penetrations
shallower than that between sample points can be missed; use ``margin`` to be conservative).
Pure and jittable (the configs are static); batched over grasps with `jax.lax.map` chunks.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax._validate import check_shape, instance_or_default, is_concrete
from msmem_jax.belief import Belief, expected_occupancy, occupancy_uncertainty
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.robot.gripper import GripperPoints, GripperSpec, gripper_points
from msmem_jax.robot.motion import SkillConfig, grasp_keyframes
from msmem_jax.robot.workspace import ShelfSpec
from msmem_jax import _linalg as L

__all__ = ["CollisionConfig", "GraspCollisions", "approach_path", "belief_grasp_collisions", "check_grasp_args",
           "chunked_map", "clip_boxes", "collision_points", "combine_flags", "gripper_world_points", "obstacle_grid",
           "resolve_specs"]

#: Directions with |u·n| below this are treated as parallel to a plane.
PARALLEL_EPS = 1e-9


# ---------------------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class CollisionConfig:
  """How grasps and approach paths are checked (hashable; a static argument).

  Attributes:
    point_spacing: surface sample spacing (metres) on the palm, wrist and forearm.
    finger_point_spacing: surface sample spacing on the finger pads and links.
    approach_distance: back-off along −a from the grasp to the pre-grasp pose (the simulator's
      ``SkillConfig.pregrasp_distance``).
    open_margin: the fingers are open at ``min(w + open_margin, max_width)`` at the grasp and on the way
      in (``SkillConfig.open_margin``).
    front_clearance: the exit ends with every gripper point this far in front of the shelf
      (``SkillConfig.front_clearance``).
    approach_samples: belief check: poses along the back-off (grasp and pre-grasp pose included, ≥ 2).
    margin: obstacles are inflated by this much (metres): polytope half-spaces are moved outwards, board
      boxes grown, belief obstacles dilated by ``ceil(margin / voxel_size)`` voxels.
    occupancy_threshold: belief voxels with E[occupancy] above this are obstacles.
    exempt_gap: belief check: voxels whose centre lies in the open gripper's gap at the grasp pose (between
      the fingers, in front of the palm) are not obstacles — the fingers close on them (module docstring).
    gap_tolerance: the gap reaches this far (metres) into the fingers' inner faces: a target whose face is
      slanted within the friction cone has voxel centres a little beyond w_open/2 at the pad edges.
    tolerance: penetrations shallower than this (metres) do not count — touching is allowed, as in the
      antipodal sampler: the scene check inflates the obstacles by ``margin − tolerance``, the belief check
      shrinks each voxel by it on every side (a gripper point within it of a voxel's faces does not hit).
    unknown_is_occupied: belief voxels whose uncertainty exceeds ``unknown_uncertainty`` are obstacles.
    unknown_uncertainty: threshold on 2/(α+β) (1 at the Beta(1, 1) prior) above which a voxel is unknown.
    check_shelf: test the shelf boards.
    include_forearm: sample the forearm proxy.
    cluster_size: gripper points per culling cluster (`gripper_points`).
    pairs_per_grasp: scene check: budget of (point cluster, object) pairs tested exactly, per grasp on
      average over a chunk — the pairs whose swept bounding boxes overlap; ``None`` tests every point
      against every object. Exact either way: a chunk with more overlapping pairs is tested densely.
    chunk_size: grasps per `jax.lax.map` step (bounds memory).
  """

  point_spacing: float = 0.01
  finger_point_spacing: float = 0.005
  approach_distance: float = 0.08
  open_margin: float = 0.01
  front_clearance: float = 0.02
  approach_samples: int = 17
  margin: float = 0.0
  occupancy_threshold: float = 0.5
  exempt_gap: bool = True
  gap_tolerance: float = 0.002
  tolerance: float = 0.0
  unknown_is_occupied: bool = False
  unknown_uncertainty: float = 0.9
  check_shelf: bool = True
  include_forearm: bool = True
  cluster_size: int = 32
  pairs_per_grasp: int | None = 192
  chunk_size: int = 64

  def __post_init__(self):
    for name in ("point_spacing", "finger_point_spacing"):
      if not float(getattr(self, name)) > 0:
        raise ValueError(f"CollisionConfig.{name} must be positive, got {getattr(self, name)!r}")
    for name in ("approach_distance", "open_margin", "front_clearance", "margin", "gap_tolerance", "tolerance"):
      if not float(getattr(self, name)) >= 0:
        raise ValueError(f"CollisionConfig.{name} must be ≥ 0, got {getattr(self, name)!r}")
    if not _is_int(self.approach_samples) or int(self.approach_samples) < 2:
      raise ValueError(f"CollisionConfig.approach_samples must be an integer ≥ 2, got {self.approach_samples!r}")
    if not 0.0 <= float(self.occupancy_threshold) < 1.0:
      raise ValueError(f"CollisionConfig.occupancy_threshold must lie in [0, 1), got {self.occupancy_threshold!r}")
    if not 0.0 <= float(self.unknown_uncertainty) < 1.0:
      raise ValueError(f"CollisionConfig.unknown_uncertainty must lie in [0, 1), got {self.unknown_uncertainty!r}")
    if not _is_int(self.cluster_size) or int(self.cluster_size) < 1:
      raise ValueError(f"CollisionConfig.cluster_size must be a positive integer, got {self.cluster_size!r}")
    if self.pairs_per_grasp is not None and (not _is_int(self.pairs_per_grasp) or int(self.pairs_per_grasp) < 1):
      raise ValueError(f"CollisionConfig.pairs_per_grasp must be a positive integer or None, got {self.pairs_per_grasp!r}")
    if not _is_int(self.chunk_size) or int(self.chunk_size) < 1:
      raise ValueError(f"CollisionConfig.chunk_size must be a positive integer, got {self.chunk_size!r}")

  @property
  def scene_margin(self) -> float:
    """How far the scene check inflates the true obstacles: ``margin − tolerance`` (may be negative)."""
    return float(self.margin) - float(self.tolerance)

  @property
  def path_skill(self) -> SkillConfig:
    """The `SkillConfig` whose grasp path (`robot.grasp_keyframes`) this config checks."""
    return SkillConfig(pregrasp_distance=self.approach_distance, open_margin=self.open_margin,
                       front_clearance=self.front_clearance)

  @classmethod
  def from_skill(cls, skill: SkillConfig, **kwargs) -> "CollisionConfig":
    """The config whose path matches ``skill``'s grasp entry (pre-grasp distance, opening, clearance)."""
    if not isinstance(skill, SkillConfig):
      raise ValueError(f"skill must be a SkillConfig, got {type(skill).__name__}")
    base = dict(approach_distance=skill.pregrasp_distance, open_margin=skill.open_margin,
                front_clearance=skill.front_clearance)
    base.update(kwargs)
    return cls(**base)


def _is_int(v) -> bool:
  return not isinstance(v, (bool, np.bool_)) and isinstance(v, (int, np.integer, float)) and float(v).is_integer()


@struct.dataclass
class GraspCollisions:
  """Collision flags of G grasps.

  Attributes:
    at_grasp: ``(G,)`` the gripper (fingers open) collides at the grasp pose.
    on_approach: ``(G,)`` it collides on the path in, before the grasp pose.
    free: ``(G,)`` neither.
    shelf_hit: ``(G,)`` a shelf board is among the obstacles hit (at the grasp or on the approach).
  """

  at_grasp: jax.Array
  on_approach: jax.Array
  free: jax.Array
  shelf_hit: jax.Array


# ------------------------------------------------------------------------------------ geometry
def gripper_world_points(gp: GripperPoints, pos, rot, width):
  """World positions ``(Q, 3)`` of the samples for one pose (``pos (3,)``, ``rot (3, 3)``, ``width``)."""
  hand = jnp.asarray(gp.hand) + (0.5 * width * jnp.asarray(gp.finger))[:, None] * jnp.array([1.0, 0.0, 0.0])
  pts = pos + L.matmul(hand, rot.T)
  if len(gp.forearm):
    wrist = pos + L.matmul(rot, jnp.asarray(gp.wrist_end))
    pts = jnp.concatenate([pts, wrist + jnp.asarray(gp.forearm)])
  return pts


# ------------------------------------------------------------------------------- segment tests
def clip_boxes(lo, hi, x0, u1, len1, u2, len2, margin):
  """Points vs axis-aligned boxes ``[lo, hi]`` ``(B, 3)`` (the shelf boards), grown by ``margin``.

  Returns three ``(Q,)`` masks: the point ``x0 (Q, 3)`` lies in a box; the segment ``x0 + [0, len1]·u1``
  hits one; the segment ``(x0 + len1·u1) + [0, len2]·u2`` hits one (slab test).
  """
  lo = lo - margin
  hi = hi + margin
  x = x0[None]  # (1, Q, 3)
  inside = jnp.all((x >= lo[:, None]) & (x <= hi[:, None]), -1)  # (B, Q)

  def seg(o, u, length):
    inv = 1.0 / jnp.where(jnp.abs(u) < PARALLEL_EPS, PARALLEL_EPS, u)  # (3,)
    t1 = (lo[:, None] - o) * inv
    t2 = (hi[:, None] - o) * inv
    tin = jnp.max(jnp.minimum(t1, t2), -1)
    tout = jnp.min(jnp.maximum(t1, t2), -1)
    return (tin <= tout) & (tin <= length) & (tout > 0) & (length > 0)

  hit1 = seg(x, u1, len1)
  hit2 = seg(x + len1 * u1, u2, len2)
  return jnp.any(inside, 0), jnp.any(hit1, 0), jnp.any(hit2, 0)


# ------------------------------------------------------------------------------------- paths
def approach_path(gp: GripperPoints, pos, rot, width, spec: GripperSpec, shelf: ShelfSpec, cfg: CollisionConfig):
  """Points at the grasp, the two approach directions and lengths, for one grasp (`robot.grasp_keyframes`,
  with the path fields of ``cfg``)."""
  k = grasp_keyframes(pos, rot, width, shelf, spec, cfg.path_skill, xp=jnp, forearm=cfg.include_forearm)
  x0 = gripper_world_points(gp, pos, rot, k.w_open)
  len1 = jnp.asarray(cfg.approach_distance, x0.dtype)
  len2 = k.pre[1] - k.entry[1]
  return x0, -rot[:, 2], len1, jnp.array([0.0, -1.0, 0.0], x0.dtype), len2


def check_grasp_args(pos, rot, width) -> int:
  check_shape("pos", pos, (None, 3))
  g = np.shape(pos)[0]
  check_shape("rot", rot, (g, 3, 3))
  check_shape("width", width, (g,))
  for name, v in (("pos", pos), ("rot", rot), ("width", width)):
    if is_concrete(v) and not np.all(np.isfinite(np.asarray(v, np.float64))):
      raise ValueError(f"{name} must be finite")
  return g


def resolve_specs(spec, shelf, config):
  return (instance_or_default("spec", spec, GripperSpec), instance_or_default("shelf", shelf, ShelfSpec),
          instance_or_default("config", config, CollisionConfig))


def chunked_map(fn, xs, chunk: int):
  """Apply ``fn`` (on a chunk of grasps) over the leading axis of the pytree ``xs`` in padded chunks."""
  g = jax.tree.leaves(xs)[0].shape[0]
  c = min(chunk, g)
  n = -(-g // c)
  pad = n * c - g

  def prep(x):
    if pad:
      x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)])
    return x.reshape((n, c) + x.shape[1:])

  out = jax.lax.map(fn, jax.tree.map(prep, xs))
  return jax.tree.map(lambda y: y.reshape((n * c,) + y.shape[2:])[:g], out)


def combine_flags(at_obj, app_obj, at_b, app_b) -> GraspCollisions:
  at = at_obj | at_b
  app = app_obj | app_b
  return GraspCollisions(at, app, ~(at | app), at_b | app_b)


def collision_points(cfg: CollisionConfig, spec: GripperSpec) -> GripperPoints:
  """The gripper surface samples ``cfg`` checks (`robot.gripper_points` at its spacings)."""
  return gripper_points(spec, cfg.point_spacing, cfg.finger_point_spacing, cfg.include_forearm, cfg.cluster_size)



# ----------------------------------------------------------------------------------- belief
def obstacle_grid(belief: Belief, grid: GridSpec, config: CollisionConfig | None = None):
  """``grid.shape`` bool obstacles of a belief under ``config`` (threshold, unknown rule, dilation)."""
  cfg = CollisionConfig() if config is None else config
  occ = expected_occupancy(belief) > cfg.occupancy_threshold
  if cfg.unknown_is_occupied:
    occ = occ | (occupancy_uncertainty(belief) > cfg.unknown_uncertainty)
  r = int(math.ceil(cfg.margin / grid.voxel_size - 1e-9)) if cfg.margin > 0 else 0
  if r > 0:
    occ = jax.lax.reduce_window(occ, False, jax.lax.bitwise_or, (2 * r + 1,) * 3, (1, 1, 1), "SAME")
  return occ


def belief_grasp_collisions_unchecked(belief, pos, rot, width, grid, shelf, spec, config):
  """`belief_grasp_collisions` without its host-side argument checks, for callers inside traced code."""
  cfg = config
  gp = collision_points(cfg, spec)
  occ = obstacle_grid(belief, grid, cfg)
  nx, ny, nz = grid.shape
  flat = occ.reshape(-1)
  cum = jnp.concatenate([jnp.zeros((nx, 1, nz), jnp.int32), jnp.cumsum(occ.astype(jnp.int32), axis=1)], axis=1)
  cum = cum.reshape(-1)  # (nx, ny + 1, nz) row-major
  origin = jnp.asarray(grid.origin, jnp.float32)
  vs = grid.voxel_size
  lo_b, hi_b = (jnp.asarray(v, jnp.float32) for v in shelf.boxes())
  fr = jnp.linspace(0.0, 1.0, cfg.approach_samples)
  pos = jnp.asarray(pos, jnp.float32)
  rot = jnp.asarray(rot, jnp.float32)
  width = jnp.asarray(width, jnp.float32)

  palm_top = spec.palm_z[1]

  def lookup(x, p, r, w_open):  # (..., 3) → bool: an obstacle voxel (not in the gap of the grasp at p, r)
    u = (x - origin) / vs
    ijk = jnp.floor(u).astype(jnp.int32)
    ok = jnp.all((ijk >= 0) & (ijk < jnp.array(grid.shape)), -1)
    idx = (ijk[..., 0] * ny + ijk[..., 1]) * nz + ijk[..., 2]
    hit = ok & jnp.take(flat, jnp.where(ok, idx, 0))
    if cfg.tolerance > 0:  # voxels shrunk by the tolerance: shallower penetrations do not count
      f = u - ijk.astype(jnp.float32)
      e = min(float(cfg.tolerance) / vs, 0.5)
      hit = hit & jnp.all((f > e) & (f < 1.0 - e), -1)
    if cfg.exempt_gap:
      local = L.matmul(origin + (ijk.astype(jnp.float32) + 0.5) * vs - p, r)  # voxel centres, grasp frame
      hit = hit & ~((jnp.abs(local[..., 0]) < 0.5 * w_open + cfg.gap_tolerance - cfg.margin) &
                    (local[..., 2] > palm_top + cfg.margin))
    return hit

  def one(p, r, w):
    x0, u1, len1, u2, len2 = approach_path(gp, p, r, w, spec, shelf, cfg)
    xs = x0[None] + (fr * len1)[:, None, None] * u1  # (S, Q, 3)
    occ_s = lookup(xs, p, r, jnp.clip(w + cfg.open_margin, 0.0, spec.max_width))
    at_o = jnp.any(occ_s[0])
    app_o = jnp.any(occ_s[1:])
    x1 = xs[-1]
    ijk = jnp.floor((x1 - origin) / vs).astype(jnp.int32)
    j_hi = jnp.clip(ijk[:, 1], -1, ny - 1)
    j_lo = jnp.clip(jnp.floor((x1[:, 1] - len2 - origin[1]) / vs).astype(jnp.int32), 0, ny)
    ok = (ijk[:, 0] >= 0) & (ijk[:, 0] < nx) & (ijk[:, 2] >= 0) & (ijk[:, 2] < nz) & (j_hi >= j_lo) & (len2 > 0)
    base = ijk[:, 0] * (ny + 1) * nz + ijk[:, 2]
    c_hi = jnp.take(cum, jnp.where(ok, base + (j_hi + 1) * nz, 0))
    c_lo = jnp.take(cum, jnp.where(ok, base + j_lo * nz, 0))
    app_o = app_o | jnp.any(ok & (c_hi > c_lo))
    if cfg.check_shelf:
      at_s, s1, s2 = clip_boxes(lo_b, hi_b, x0, u1, len1, u2, len2, cfg.margin)
      at_s, app_s = jnp.any(at_s), jnp.any(s1 | s2)
    else:
      at_s = app_s = jnp.zeros((), bool)
    return at_o, app_o, at_s, app_s

  at_o, app_o, at_s, app_s = chunked_map(lambda a: jax.vmap(one)(*a), (pos, rot, width), cfg.chunk_size)
  return combine_flags(at_o, app_o, at_s, app_s)


def belief_grasp_collisions(belief: Belief, grid: GridSpec, pos, rot, width, shelf: ShelfSpec | None = None,
                            spec: GripperSpec | None = None, config: CollisionConfig | None = None) -> GraspCollisions:
  """Collisions of G grasps and their approach paths with a belief's obstacles (and the shelf boards).

  Args:
    belief: the `Belief` (its occupancy grid lives on ``grid``).
    grid: the belief's `GridSpec`.
    pos, rot, width: ``(G, 3)``, ``(G, 3, 3)``, ``(G,)`` as in `scene_grasp_collisions`.
    shelf: the `ShelfSpec` (boards, open front).
    spec: the `GripperSpec`.
    config: `CollisionConfig` (threshold, unknown rule, approach samples, margin, …).

  Returns:
    `GraspCollisions` with ``(G,)`` fields.
  """
  if not isinstance(belief, Belief):
    raise ValueError(f"belief must be a Belief, got {type(belief).__name__}")
  if not isinstance(grid, GridSpec):
    raise ValueError(f"grid must be a GridSpec, got {type(grid).__name__}")
  belief.validate(grid)
  check_grasp_args(pos, rot, width)
  spec, shelf, config = resolve_specs(spec, shelf, config)
  if np.shape(pos)[0] == 0:
    z = jnp.zeros((0,), bool)
    return GraspCollisions(z, z, z, z)
  return belief_grasp_collisions_unchecked(belief, pos, rot, width, grid, shelf, spec, config)
