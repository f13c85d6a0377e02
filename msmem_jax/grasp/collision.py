r"""Batched gripper collision checks of grasps and their approach paths, against a scene or a belief.

Gripper geometry (`gripper_points`): fixed surface samples of the 2F-85 boxes and capsules of
`msmem_jax.sim.mjcf.GripperSpec` — both fingers (pad + link), the palm, the wrist capsule and the
forearm proxy (a capsule from the wrist end towards world −y, which keeps its world orientation). The
point count is static; finger points move with the opening (``x = ±w/2`` in the grasp frame).

The path checked per grasp is the simulator's way in (`msmem_jax.sim.skills.execute_grasp`, reversed):
fingers open at ``w_open = min(w + open_margin, max_width)``,

1. **at the grasp**: the gripper at the grasp pose;
2. **approach**: backed off along −a by ``approach_distance`` (the pre-grasp pose), then straight out
   towards −y until every gripper point is ``front_clearance`` in front of the shelf
   (``y < interior_lower.y − front_clearance``, the simulator's entry point).

Two targets:

* `scene_grasp_collisions` — the true geometry: the scene's object polytopes (`render.scene_polytopes`)
  and the shelf boards (`ShelfSpec.boxes`, axis-aligned, tested analytically). The approach is tested
  **exactly** for the sampled points: each point sweeps the two straight segments and each segment is
  clipped against each polytope's half-spaces (Cyrus–Beck / slab test), so no intermediate poses are
  sampled. Because the path starts outside the shelf, surface samples suffice: an obstacle can only end
  up inside the gripper by crossing its surface on the way in. Objects are culled per grasp by
  bounding boxes: points are grouped in small clusters and only (cluster, object) pairs whose swept
  bounding boxes overlap are tested (a budget of ``pairs_per_grasp`` on average per chunk; a chunk with
  more falls back to testing every point against every object, so the result is the same).
* `belief_grasp_collisions` — a `Belief` on its `GridSpec`: a voxel is an obstacle when
  E[occupancy] > ``occupancy_threshold`` (or, with ``unknown_is_occupied``, when its uncertainty
  2/(α+β) > ``unknown_uncertainty``), optionally dilated by ``margin``. The back-off along −a is
  sampled at ``approach_samples`` poses; the straight exit along −y is exact on the grid (a prefix
  count of obstacles along each y column). The shelf boards are tested analytically as for the scene;
  points outside the grid are free space.

``on_approach`` covers the path strictly before the grasp pose; an obstacle penetrated at the grasp pose
is, in practice, also penetrated just before it, so ``at_grasp`` implies ``on_approach``. Accuracy: an
obstacle is found when it overlaps the gripper by more than about the point spacing (penetrations
shallower than that between sample points can be missed; use ``margin`` to be conservative).
Pure and jittable (the configs are static); batched over grasps with `jax.lax.map` chunks.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax._validate import check_shape, instance_or_default, is_concrete
from msmem_jax.belief import Belief, expected_occupancy, occupancy_uncertainty
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.sim.mjcf import GripperSpec
from msmem_jax.sim.render import Polytopes, _resolve_library, check_scene, scene_polytopes
from msmem_jax.sim.skills import SkillConfig
from msmem_jax.sim.types import ObjectLibrary, Scene, ShelfSpec
from msmem_jax import _linalg as L

__all__ = ["CollisionConfig", "GraspCollisions", "GripperPoints", "belief_grasp_collisions", "gripper_points",
           "gripper_world_points", "obstacle_grid", "scene_grasp_collisions"]

#: Directions with |u·n| below this are treated as parallel to a plane.
_PARALLEL_EPS = 1e-9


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
    for name in ("approach_distance", "open_margin", "front_clearance", "margin"):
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
@dataclasses.dataclass(frozen=True, eq=False)
class GripperPoints:
  """Static surface samples of the gripper (numpy, float32).

  Attributes:
    hand: ``(Qh, 3)`` grasp-frame points of fingers, palm and wrist, fingers at opening 0.
    finger: ``(Qh,)`` −1 (left finger), +1 (right finger) or 0: a point sits at ``hand + finger·(w/2)·x``.
    forearm: ``(Qf, 3)`` forearm points as world-frame offsets from the wrist end.
    part: ``(Qh + Qf,)`` int part id (0 pads, 1 links, 2 palm, 3 wrist, 4 forearm).
    corners: ``(C, 3)`` grasp-frame box corners (for the path's extent), with ``corner_finger (C,)``
      signs; ``wrist_end (3,)``; ``forearm_radius``; ``forearm_length``; ``wrist_axis (2, 3)`` and
      ``wrist_radius`` (the wrist capsule).
    clusters: ``(nc, S)`` indices into the ``hand + forearm`` points: compact groups of one part (and one
      finger), padded by repeating a member, for bounding-box culling.
  """

  hand: np.ndarray
  finger: np.ndarray
  forearm: np.ndarray
  part: np.ndarray
  corners: np.ndarray
  corner_finger: np.ndarray
  wrist_end: np.ndarray
  forearm_radius: float
  forearm_length: float
  clusters: np.ndarray
  wrist_axis: np.ndarray
  wrist_radius: float

  @property
  def count(self) -> int:
    return len(self.hand) + len(self.forearm)


def _grid_1d(half: float, spacing: float) -> np.ndarray:
  n = max(2, int(math.ceil(2.0 * half / spacing - 1e-9)) + 1)
  return np.linspace(-half, half, n)


def _box_surface(half: np.ndarray, spacing: float) -> np.ndarray:
  """Points on the six faces of a centred box (edges included), spacing ≤ ``spacing``."""
  axes = [_grid_1d(h, spacing) for h in half]
  pts = []
  for k in range(3):
    i, j = [a for a in range(3) if a != k]
    u, v = np.meshgrid(axes[i], axes[j], indexing="ij")
    for s in (-1.0, 1.0):
      p = np.zeros(u.shape + (3,))
      p[..., i], p[..., j], p[..., k] = u, v, s * half[k]
      pts.append(p.reshape(-1, 3))
  return np.unique(np.round(np.concatenate(pts), 9), axis=0)


def _perp_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  t = np.array([1.0, 0, 0]) if abs(u[0]) < 0.9 else np.array([0, 1.0, 0])
  e1 = np.cross(u, t)
  e1 /= np.linalg.norm(e1)
  return e1, np.cross(u, e1)


def _capsule_surface(p0: np.ndarray, p1: np.ndarray, r: float, spacing: float) -> np.ndarray:
  """Points on a capsule's surface (cylinder rings and hemispherical caps), spacing ≤ ``spacing``."""
  d = p1 - p0
  length = float(np.linalg.norm(d))
  u = d / length if length > 1e-12 else np.array([0.0, 0.0, 1.0])
  e1, e2 = _perp_basis(u)
  nc = max(6, int(math.ceil(2 * math.pi * r / spacing)))
  ang = 2 * math.pi * np.arange(nc) / nc
  ring = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2  # (nc, 3)
  na = max(2, int(math.ceil(length / spacing)) + 1)
  ts = np.linspace(0.0, 1.0, na)
  pts = [(p0 + t * d + r * ring) for t in ts]
  nl = max(1, int(math.ceil(0.5 * math.pi * r / spacing)))
  for end, sgn in ((p0, -1.0), (p1, 1.0)):
    for th in (np.arange(1, nl + 1) / nl) * 0.5 * math.pi:
      rr = r * math.cos(th)
      n = max(1, int(math.ceil(2 * math.pi * rr / spacing)))
      a = 2 * math.pi * np.arange(n) / n
      circ = np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2
      pts.append(end + sgn * r * math.sin(th) * u + rr * circ)
  return np.concatenate(pts)


def _kd_clusters(points: np.ndarray, groups: np.ndarray, size: int) -> np.ndarray:
  """Split each group of points at the median of its longest axis until ≤ ``size`` points; pad."""
  out = []

  def split(idx):
    if len(idx) <= size:
      out.append(np.concatenate([idx, np.repeat(idx[:1], size - len(idx))]))
      return
    p = points[idx]
    ax = int(np.argmax(p.max(0) - p.min(0)))
    order = idx[np.argsort(p[:, ax], kind="stable")]
    h = len(order) // 2
    split(order[:h])
    split(order[h:])

  for gid in np.unique(groups):
    split(np.nonzero(groups == gid)[0])
  return np.stack(out).astype(np.int32)


@functools.lru_cache(maxsize=32)
def gripper_points(spec: GripperSpec | None = None, point_spacing: float = 0.01, finger_point_spacing: float = 0.005,
                   include_forearm: bool = True, cluster_size: int = 32) -> GripperPoints:
  """Surface samples of the gripper (cached per arguments).

  Args:
    spec: the gripper (default `GripperSpec()`).
    point_spacing: spacing on palm, wrist and forearm (metres).
    finger_point_spacing: spacing on pads and links.
    include_forearm: sample the forearm proxy (else ``forearm`` is empty).
    cluster_size: points per culling cluster.
  """
  spec = instance_or_default("spec", spec, GripperSpec)
  if not (point_spacing > 0 and finger_point_spacing > 0):
    raise ValueError(f"point spacings must be positive, got {point_spacing!r}, {finger_point_spacing!r}")
  hand, finger, part = [], [], []
  signs8 = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T
  corners, corner_finger = [], []
  for sign in (-1.0, 1.0):
    for pid, (_, c, h) in enumerate(spec.finger_boxes()):
      centre = np.array([sign * c[0], c[1], c[2]])
      pts = _box_surface(h, finger_point_spacing) + centre
      hand.append(pts)
      finger.append(np.full(len(pts), sign))
      part.append(np.full(len(pts), pid))
      corners.append(centre + signs8 * h)
      corner_finger.append(np.full(8, sign))
  zb, zt = spec.palm_z
  palm_c, palm_h = np.array([0.0, 0.0, 0.5 * (zb + zt)]), 0.5 * np.array(spec.palm_size)
  pts = _box_surface(palm_h, point_spacing) + palm_c
  hand.append(pts)
  finger.append(np.zeros(len(pts)))
  part.append(np.full(len(pts), 2))
  corners.append(palm_c + signs8 * palm_h)
  corner_finger.append(np.zeros(8))
  p0, p1, r = spec.wrist_capsule()
  pts = _capsule_surface(p0, p1, r, point_spacing)
  hand.append(pts)
  finger.append(np.zeros(len(pts)))
  part.append(np.full(len(pts), 3))
  if include_forearm:
    fore = _capsule_surface(np.zeros(3), np.array([0.0, -spec.forearm_length, 0.0]), spec.forearm_radius,
                            point_spacing)
  else:
    fore = np.zeros((0, 3))
  part.append(np.full(len(fore), 4))
  hand_a, finger_a, part_a = np.concatenate(hand), np.concatenate(finger), np.concatenate(part)
  allp = np.concatenate([hand_a + 0.5 * spec.max_width * finger_a[:, None] * np.array([1.0, 0, 0]), fore])
  groups = part_a * 3 + np.concatenate([finger_a, np.zeros(len(fore))]).astype(int) + 1
  clusters = _kd_clusters(allp, groups, int(cluster_size))
  f32 = lambda x: np.ascontiguousarray(x, np.float32)  # noqa: E731
  return GripperPoints(f32(hand_a), f32(finger_a), f32(fore), part_a.astype(np.int32), f32(np.concatenate(corners)),
                       f32(np.concatenate(corner_finger)), np.array([0.0, 0.0, spec.wrist_end], np.float32),
                       float(spec.forearm_radius) if include_forearm else 0.0,
                       float(spec.forearm_length) if include_forearm else 0.0, clusters,
                       np.stack([p0, p1]).astype(np.float32), float(r))


def gripper_world_points(gp: GripperPoints, pos, rot, width):
  """World positions ``(Q, 3)`` of the samples for one pose (``pos (3,)``, ``rot (3, 3)``, ``width``)."""
  hand = jnp.asarray(gp.hand) + (0.5 * width * jnp.asarray(gp.finger))[:, None] * jnp.array([1.0, 0.0, 0.0])
  pts = pos + L.matmul(hand, rot.T)
  if len(gp.forearm):
    wrist = pos + L.matmul(rot, jnp.asarray(gp.wrist_end))
    pts = jnp.concatenate([pts, wrist + jnp.asarray(gp.forearm)])
  return pts


def _max_y_extent(gp: GripperPoints, rot, width):
  """Largest world-y offset of the gripper (boxes, wrist and forearm) from the grasp origin (exact: box
  corners, capsule axis ends + radius)."""
  c = jnp.asarray(gp.corners) + (0.5 * width * jnp.asarray(gp.corner_finger))[:, None] * jnp.array([1.0, 0.0, 0.0])
  ey = jnp.maximum(jnp.max(L.matmul(c, rot[1])), jnp.max(L.matmul(jnp.asarray(gp.wrist_axis), rot[1])) + gp.wrist_radius)
  if gp.forearm_length > 0:
    ey = jnp.maximum(ey, L.matmul(rot[1], jnp.asarray(gp.wrist_end)) + gp.forearm_radius)
  return ey


# ------------------------------------------------------------------------------- segment tests
def _safe_inv(nu):
  """1/nu with |nu| clamped to ≥ eps (a parallel plane is treated as entering: see `_clip_polytopes`)."""
  nu = jnp.where(jnp.abs(nu) < _PARALLEL_EPS, -_PARALLEL_EPS, nu)
  return 1.0 / nu, nu < 0


def _clip_polytopes(planes, valid, x0, u1, len1, u2, len2, margin):
  """Points vs polytopes: inside at x0; segment x0 + [0, len1]·u1 hits; segment (x0 + len1·u1) +
  [0, len2]·u2 hits.

  Args:
    planes: ``(K, P, 4)`` half-spaces; valid: ``(K,)``.
    x0: ``(K, S, 3)`` points tested against their own polytope, or ``(1, S, 3)`` against every one.
    u1, u2: ``(3,)`` or per-polytope ``(K, 3)`` directions; len1, len2: scalars or ``(K,)`` lengths.

  Returns:
    Three ``(K, S)`` bool masks.

  A plane parallel to a direction is treated as an entering plane with a huge negative 1/(n·u): a point
  on its inner side gets t ≤ 0 (no constraint), one outside gets t ≫ len (empty interval).
  """
  n = planes[..., :3]
  d = planes[..., 3] + margin
  k = planes.shape[0]
  u1 = jnp.broadcast_to(u1, (k, 3))
  u2 = jnp.broadcast_to(u2, (k, 3))
  len1 = jnp.broadcast_to(len1, (k,))[:, None]
  len2 = jnp.broadcast_to(len2, (k,))[:, None]
  nu1 = jnp.einsum("kpi,ki->kp", n, u1)  # (K, P)
  nu2 = jnp.einsum("kpi,ki->kp", n, u2)
  inv1, ent1 = _safe_inv(nu1)
  inv2, ent2 = _safe_inv(nu2)
  shape = (planes.shape[0], x0.shape[1])
  tin1 = tin2 = jnp.full(shape, -jnp.inf, x0.dtype)
  tout1 = tout2 = jnp.full(shape, jnp.inf, x0.dtype)
  inside = jnp.ones(shape, bool)
  x, y, z = x0[..., 0], x0[..., 1], x0[..., 2]
  for p in range(planes.shape[1]):
    col = lambda a: a[:, p:p + 1]  # noqa: E731
    s = col(d) - (n[:, p, 0:1] * x + n[:, p, 1:2] * y + n[:, p, 2:3] * z)  # (K, S)
    inside = inside & (s >= 0)
    t1 = s * col(inv1)
    e1 = col(ent1)
    tin1 = jnp.maximum(tin1, jnp.where(e1, t1, -jnp.inf))
    tout1 = jnp.minimum(tout1, jnp.where(e1, jnp.inf, t1))
    t2 = (s - len1 * col(nu1)) * col(inv2)
    e2 = col(ent2)
    tin2 = jnp.maximum(tin2, jnp.where(e2, t2, -jnp.inf))
    tout2 = jnp.minimum(tout2, jnp.where(e2, jnp.inf, t2))
  v = valid[:, None]
  hit1 = v & (tin1 <= tout1) & (tin1 <= len1) & (tout1 > 0)
  hit2 = v & (tin2 <= tout2) & (tin2 <= len2) & (tout2 >= 0) & (len2 > 0)
  return inside & v, hit1, hit2


def _clip_boxes(lo, hi, x0, u1, len1, u2, len2, margin):
  """As `_clip_polytopes` for axis-aligned boxes ``[lo, hi]`` ``(B, 3)`` (the shelf boards)."""
  lo = lo - margin
  hi = hi + margin
  x = x0[None]  # (1, Q, 3)
  inside = jnp.all((x >= lo[:, None]) & (x <= hi[:, None]), -1)  # (B, Q)

  def seg(o, u, length):
    inv = 1.0 / jnp.where(jnp.abs(u) < _PARALLEL_EPS, _PARALLEL_EPS, u)  # (3,)
    t1 = (lo[:, None] - o) * inv
    t2 = (hi[:, None] - o) * inv
    tin = jnp.max(jnp.minimum(t1, t2), -1)
    tout = jnp.min(jnp.maximum(t1, t2), -1)
    return (tin <= tout) & (tin <= length) & (tout > 0) & (length > 0)

  hit1 = seg(x, u1, len1)
  hit2 = seg(x + len1 * u1, u2, len2)
  return jnp.any(inside, 0), jnp.any(hit1, 0), jnp.any(hit2, 0)


# ------------------------------------------------------------------------------------- paths
def _path(gp: GripperPoints, pos, rot, width, spec: GripperSpec, shelf: ShelfSpec, cfg: CollisionConfig):
  """Points at the grasp, the two approach directions and lengths, for one grasp."""
  w_open = jnp.clip(width + cfg.open_margin, 0.0, spec.max_width)
  x0 = gripper_world_points(gp, pos, rot, w_open)
  a = rot[:, 2]
  len1 = jnp.asarray(cfg.approach_distance, x0.dtype)
  pre_y = pos[1] - len1 * a[1]
  y_entry = shelf.interior_lower[1] - cfg.front_clearance - _max_y_extent(gp, rot, w_open)
  len2 = jnp.maximum(pre_y - y_entry, 0.0)
  return x0, -a, len1, jnp.array([0.0, -1.0, 0.0], x0.dtype), len2


def _check_grasp_args(pos, rot, width) -> int:
  check_shape("pos", pos, (None, 3))
  g = np.shape(pos)[0]
  check_shape("rot", rot, (g, 3, 3))
  check_shape("width", width, (g,))
  for name, v in (("pos", pos), ("rot", rot), ("width", width)):
    if is_concrete(v) and not np.all(np.isfinite(np.asarray(v, np.float64))):
      raise ValueError(f"{name} must be finite")
  return g


def _resolve(spec, shelf, config):
  return (instance_or_default("spec", spec, GripperSpec), instance_or_default("shelf", shelf, ShelfSpec),
          instance_or_default("config", config, CollisionConfig))


def _chunked(fn, xs, chunk: int):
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


def _combine(at_obj, app_obj, at_b, app_b) -> GraspCollisions:
  at = at_obj | at_b
  app = app_obj | app_b
  return GraspCollisions(at, app, ~(at | app), at_b | app_b)


# ------------------------------------------------------------------------------------ scene
def _points_of(cfg: CollisionConfig, spec: GripperSpec) -> GripperPoints:
  return gripper_points(spec, cfg.point_spacing, cfg.finger_point_spacing, cfg.include_forearm, cfg.cluster_size)


@functools.partial(jax.jit, static_argnames=("library", "shelf", "spec", "config"))
def _scene_impl(scene, pos, rot, width, library, shelf, spec, config):
  cfg = config
  gp = _points_of(cfg, spec)
  clusters = jnp.asarray(gp.clusters)
  nc = gp.clusters.shape[0]
  polys: Polytopes = scene_polytopes(scene, library, shelf, include_shelf=False)
  m = polys.count
  lo_b, hi_b = (jnp.asarray(v, jnp.float32) for v in shelf.boxes())
  pos = jnp.asarray(pos, jnp.float32)
  rot = jnp.asarray(rot, jnp.float32)
  width = jnp.asarray(width, jnp.float32)

  def shelf_flags(x0, u1, len1, u2, len2):
    if not cfg.check_shelf:
      return jnp.zeros((), bool), jnp.zeros((), bool)
    at_s, s1, s2 = _clip_boxes(lo_b, hi_b, x0, u1, len1, u2, len2, cfg.margin)
    return jnp.any(at_s), jnp.any(s1 | s2)

  def dense(p, r, w):
    x0, u1, len1, u2, len2 = _path(gp, p, r, w, spec, shelf, cfg)
    at_o, h1, h2 = _clip_polytopes(polys.planes, polys.valid, x0[None], u1, len1, u2, len2, cfg.margin)
    return (jnp.any(at_o), jnp.any(h1 | h2)) + shelf_flags(x0, u1, len1, u2, len2)

  def boxes(p, r, w):
    """Path, shelf flags and the (cluster, object) pairs whose swept bounding boxes overlap."""
    x0, u1, len1, u2, len2 = _path(gp, p, r, w, spec, shelf, cfg)
    xc = x0[clusters]  # (nc, S, 3)
    lo0, hi0 = xc.min(1) - cfg.margin, xc.max(1) + cfg.margin
    d1, d2 = len1 * u1, len2 * u2
    lo1, hi1 = jnp.minimum(lo0, lo0 + d1), jnp.maximum(hi0, hi0 + d1)
    lo2, hi2 = lo0 + d1 + jnp.minimum(d2, 0.0), hi0 + d1 + jnp.maximum(d2, 0.0)
    meets = lambda lo, hi: jnp.all((lo[:, None] <= polys.upper[None]) & (hi[:, None] >= polys.lower[None]), -1)  # noqa: E731
    ov = polys.valid[None] & (meets(lo1, hi1) | meets(lo2, hi2))  # (nc, m)
    return xc, (u1, len1, u2, len2), ov, shelf_flags(x0, u1, len1, u2, len2)

  def chunk(args):
    p, r, w = args
    c = p.shape[0]
    if cfg.pairs_per_grasp is None:
      return jax.vmap(dense)(p, r, w)
    cap = min(int(cfg.pairs_per_grasp) * c, c * nc * m)
    xc, (u1, len1, u2, len2), ov, (at_s, app_s) = jax.vmap(boxes)(p, r, w)
    count = jnp.sum(ov)
    (flat,) = jnp.nonzero(ov.reshape(-1), size=cap, fill_value=0)
    ok = jnp.arange(cap) < count
    gi, ci, mi = flat // (nc * m), (flat // m) % nc, flat % m
    at_p, h1, h2 = _clip_polytopes(polys.planes[mi], ok, xc[gi, ci], u1[gi], len1[gi], u2[gi], len2[gi], cfg.margin)
    seg = lambda v: jax.ops.segment_max(jnp.any(v, 1).astype(jnp.int32), gi, num_segments=c) > 0  # noqa: E731
    culled = (seg(at_p), seg(h1 | h2), at_s, app_s)
    return jax.lax.cond(count > cap, lambda: jax.vmap(dense)(p, r, w), lambda: culled)

  at_o, app_o, at_s, app_s = _chunked(chunk, (pos, rot, width), cfg.chunk_size)
  return _combine(at_o, app_o, at_s, app_s)


def scene_grasp_collisions(scene: Scene, pos, rot, width, library: ObjectLibrary | None = None,
                           shelf: ShelfSpec | None = None, spec: GripperSpec | None = None,
                           config: CollisionConfig | None = None) -> GraspCollisions:
  """Collisions of G grasps and their approach paths with a scene's true geometry.

  Args:
    scene: a single `Scene` (its valid objects are obstacles).
    pos: ``(G, 3)`` grasp-frame origins (between the finger pads; see `representation.contact_to_pose`).
    rot: ``(G, 3, 3)`` rotations [b, a × b, a].
    width: ``(G,)`` grasp widths; the fingers are checked open at ``min(w + open_margin, max_width)``.
    library: the scene's `ObjectLibrary` (default `default_library()`).
    shelf: the `ShelfSpec` (default ``ShelfSpec()``): boards and the open front the path exits through.
    spec: the `GripperSpec` (default ``GripperSpec()``).
    config: `CollisionConfig`.

  Returns:
    `GraspCollisions` with ``(G,)`` fields.

  Raises:
    ValueError: wrong shapes or types, non-finite values.
  """
  check_scene(scene)
  _check_grasp_args(pos, rot, width)
  spec, shelf, config = _resolve(spec, shelf, config)
  library = _resolve_library(library)
  if np.shape(pos)[0] == 0:
    z = jnp.zeros((0,), bool)
    return GraspCollisions(z, z, z, z)
  return _scene_impl(scene, pos, rot, width, library, shelf, spec, config)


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


@functools.partial(jax.jit, static_argnames=("grid", "shelf", "spec", "config"))
def _belief_impl(belief, pos, rot, width, grid, shelf, spec, config):
  cfg = config
  gp = _points_of(cfg, spec)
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

  def lookup(x):  # (..., 3) → bool
    ijk = jnp.floor((x - origin) / vs).astype(jnp.int32)
    ok = jnp.all((ijk >= 0) & (ijk < jnp.array(grid.shape)), -1)
    idx = (ijk[..., 0] * ny + ijk[..., 1]) * nz + ijk[..., 2]
    return ok & jnp.take(flat, jnp.where(ok, idx, 0))

  def one(p, r, w):
    x0, u1, len1, u2, len2 = _path(gp, p, r, w, spec, shelf, cfg)
    xs = x0[None] + (fr * len1)[:, None, None] * u1  # (S, Q, 3)
    occ_s = lookup(xs)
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
      at_s, s1, s2 = _clip_boxes(lo_b, hi_b, x0, u1, len1, u2, len2, cfg.margin)
      at_s, app_s = jnp.any(at_s), jnp.any(s1 | s2)
    else:
      at_s = app_s = jnp.zeros((), bool)
    return at_o, app_o, at_s, app_s

  at_o, app_o, at_s, app_s = _chunked(lambda a: jax.vmap(one)(*a), (pos, rot, width), cfg.chunk_size)
  return _combine(at_o, app_o, at_s, app_s)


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
  _check_grasp_args(pos, rot, width)
  spec, shelf, config = _resolve(spec, shelf, config)
  if np.shape(pos)[0] == 0:
    z = jnp.zeros((0,), bool)
    return GraspCollisions(z, z, z, z)
  return _belief_impl(belief, pos, rot, width, grid, shelf, spec, config)
