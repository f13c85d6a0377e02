r"""Exact collision checks of grasps and their approach paths against a scene's true geometry (simulator side).

The agent-side check against a belief is `msmem_jax.grasp.collision.belief_grasp_collisions`; this one uses
what only a simulator knows — the scene's object polytopes (`render.scene_polytopes`) — and shares that
module's path (`approach_path`, the robot's grasp keyframes) and shelf-board test. The approach is tested
**exactly** for the sampled gripper points: each point sweeps the two straight segments and each segment is
clipped against each polytope's half-spaces (Cyrus–Beck / slab test), so no intermediate poses are
sampled. Because the path starts outside the shelf, surface samples suffice: an obstacle can only end up
inside the gripper by crossing its surface on the way in. Objects are culled per grasp by bounding boxes:
points are grouped in small clusters and only (cluster, object) pairs whose swept bounding boxes overlap are
tested (a budget of ``pairs_per_grasp`` on average per chunk; a chunk with more falls back to testing every
point against every object, so the result is the same).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax.grasp.collision import (PARALLEL_EPS, CollisionConfig, GraspCollisions, approach_path, check_grasp_args,
                                       chunked_map, clip_boxes, collision_points, combine_flags, resolve_specs)
from msmem_jax.robot.gripper import GripperSpec
from msmem_jax.robot.workspace import ShelfSpec
from msmem_jax.sim.render import Polytopes, check_scene, resolve_library, scene_polytopes
from msmem_jax.sim.types import ObjectLibrary, Scene

__all__ = ["scene_grasp_collisions"]


def _safe_inv(nu):
  """1/nu with |nu| clamped to ≥ eps (a parallel plane is treated as entering: see `_clip_polytopes`)."""
  nu = jnp.where(jnp.abs(nu) < PARALLEL_EPS, -PARALLEL_EPS, nu)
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


# jit kept: the GT data job calls this eagerly per check batch (CPU, 128 grasps: 0.17 s jitted vs 8.0 s eager)
@functools.partial(jax.jit, static_argnames=("library", "shelf", "spec", "config"))
def _scene_impl(scene, pos, rot, width, library, shelf, spec, config):
  cfg = config
  gp = collision_points(cfg, spec)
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
    at_s, s1, s2 = clip_boxes(lo_b, hi_b, x0, u1, len1, u2, len2, cfg.scene_margin)
    return jnp.any(at_s), jnp.any(s1 | s2)

  def dense(p, r, w):
    x0, u1, len1, u2, len2 = approach_path(gp, p, r, w, spec, shelf, cfg)
    at_o, h1, h2 = _clip_polytopes(polys.planes, polys.valid, x0[None], u1, len1, u2, len2, cfg.scene_margin)
    return (jnp.any(at_o), jnp.any(h1 | h2)) + shelf_flags(x0, u1, len1, u2, len2)

  def boxes(p, r, w):
    """Path, shelf flags and the (cluster, object) pairs whose swept bounding boxes overlap."""
    x0, u1, len1, u2, len2 = approach_path(gp, p, r, w, spec, shelf, cfg)
    xc = x0[clusters]  # (nc, S, 3)
    lo0, hi0 = xc.min(1) - cfg.scene_margin, xc.max(1) + cfg.scene_margin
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
    at_p, h1, h2 = _clip_polytopes(polys.planes[mi], ok, xc[gi, ci], u1[gi], len1[gi], u2[gi], len2[gi], cfg.scene_margin)
    seg = lambda v: jax.ops.segment_max(jnp.any(v, 1).astype(jnp.int32), gi, num_segments=c) > 0  # noqa: E731
    culled = (seg(at_p), seg(h1 | h2), at_s, app_s)
    return jax.lax.cond(count > cap, lambda: jax.vmap(dense)(p, r, w), lambda: culled)

  at_o, app_o, at_s, app_s = chunked_map(chunk, (pos, rot, width), cfg.chunk_size)
  return combine_flags(at_o, app_o, at_s, app_s)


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
  check_grasp_args(pos, rot, width)
  spec, shelf, config = resolve_specs(spec, shelf, config)
  library = resolve_library(library)
  if np.shape(pos)[0] == 0:
    z = jnp.zeros((0,), bool)
    return GraspCollisions(z, z, z, z)
  return _scene_impl(scene, pos, rot, width, library, shelf, spec, config)
