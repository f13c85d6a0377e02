"""Swept volumes of pushes: gripper + forearm proxy along the path `sim.skills.execute_push` drives.

The push skill (`msmem_jax.sim.skills.execute_push`) moves the closed gripper, pointing into the shelf
(+y) with a fixed yaw, along a piecewise-linear path of grasp-frame origins (`msmem_jax.robot.push_waypoints`,
which the simulator executes):

* ``push_approach="above"``: in at transit height (tool below the ceiling), down onto the start, the push,
  up, out towards −y;
* ``push_approach="front"``: in at push height along the start's y line, the push, and the same path back.

The simulator rasterises the gripper's boxes and capsules (`robot.rasterize_gripper`, conservative:
voxel centres within half a voxel diagonal of the geometry) at path samples spaced ≤ ``½ min(voxel, 8 mm)``
apart. This module reproduces that volume in two ways:

* `push_swept_volume_reference` — host numpy: the same samples, then `robot.rasterize_gripper` itself;
* `push_swept_volume` / `push_swept_volumes` — JAX, jit/vmap-able, ``(K, nx, ny, nz)`` bool. With the
  fixed push orientation every gripper primitive is an axis-aligned box (a capsule is a box with zero
  extent across its axis and a larger radius), and each path segment is either horizontal or vertical, so
  the union over a segment's discrete samples separates into per-axis terms: for each voxel column the
  minimum over the samples of the squared distance is found exactly (it is convex in the sample parameter,
  so the best sample brackets the continuous minimiser, which has a closed form). Cost per candidate ≈
  (segments × primitives) broadcast compares over the grid in one fused reduction — no loop over samples.

The JAX volume equals the host/simulator one up to float32 rounding at voxel-centre ties (and the
simulator's recorded finger opening, ≈ 10⁻⁵ m off closed); the tests check this against `execute_push`.
Paths, gripper primitives and the sampling step all come from `msmem_jax.robot`, as the simulator's do.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax._validate import check_shape, instance_or_default
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.robot.gripper import GripperSpec, gripper_primitives, rasterize_gripper
from msmem_jax.robot.motion import MAX_SAMPLE_SPACING, SkillConfig, push_rotation, push_waypoints
from msmem_jax.robot.workspace import ShelfSpec


def _resolve(gripper, config):
  return instance_or_default("gripper", gripper, GripperSpec), instance_or_default("config", config, SkillConfig)


def push_path_samples(start_xy, end_xy, height, voxel_size: float, shelf: ShelfSpec = ShelfSpec(),
                      gripper: GripperSpec | None = None, config: SkillConfig | None = None) -> np.ndarray:
  """The path samples ``(S, 3)`` (grasp-frame origins) the simulator rasterises (host, float64).

  Each segment of `robot.push_waypoints` is cut into ``max(1, ceil(length / step))`` equal parts with
  ``step = ½ min(voxel_size, MAX_SAMPLE_SPACING)``; zero-length segments add nothing.
  """
  gripper, config = _resolve(gripper, config)
  wp = push_waypoints(np.asarray(start_xy, np.float64), np.asarray(end_xy, np.float64), np.float64(height), shelf,
                      gripper, config)
  step = 0.5 * min(float(voxel_size), MAX_SAMPLE_SPACING)
  out = [wp[0]]
  for a, b in zip(wp[:-1], wp[1:]):
    dist = float(np.linalg.norm(b - a))
    if dist <= 0.0:
      continue
    n = max(1, int(math.ceil(dist / step)))
    u = np.arange(1, n + 1) / n
    out.extend(a + u[:, None] * (b - a))
  return np.asarray(out)


def push_swept_volume_reference(grid: GridSpec, start_xy, end_xy, height, shelf: ShelfSpec = ShelfSpec(),
                                gripper: GripperSpec | None = None,
                                config: SkillConfig | None = None) -> np.ndarray:
  """Host reference: ``grid.shape`` bool swept volume via `robot.rasterize_gripper` (closed gripper)."""
  gripper, config = _resolve(gripper, config)
  pos = push_path_samples(start_xy, end_xy, height, grid.voxel_size, shelf, gripper, config)
  rot = np.repeat(push_rotation()[None], len(pos), 0)
  return rasterize_gripper(grid, pos, rot, np.zeros(len(pos)), gripper)


# ----------------------------------------------------------------------------------------- JAX
@dataclasses.dataclass(frozen=True)
class _Primitives:
  """Axis-aligned primitives relative to the grasp origin: ``offset (P, 3)``, ``half (P, 3)``, ``r2 (P,)``."""

  offset: np.ndarray
  half: np.ndarray
  r2: np.ndarray


def _primitives(gripper: GripperSpec, voxel_size: float) -> _Primitives:
  rot = push_rotation()
  if not np.allclose(np.abs(rot).sum(0), 1.0) or not np.allclose(np.abs(rot).sum(1), 1.0):
    raise ValueError("the push rotation must be axis-aligned for the separable swept volume")
  grow = 0.5 * math.sqrt(3.0) * voxel_size  # `rasterize_gripper(conservative=True)`
  centres, _, hs, capsules = gripper_primitives(gripper, np.zeros(3), rot, 0.0)
  offs = list(centres)
  halves = [np.abs(rot) @ h for h in hs]
  r2 = [grow * grow + 1e-15] * len(centres)
  for p0, p1, r in capsules:  # a capsule is a box of zero extent across its axis and a larger radius
    offs.append(0.5 * (p0 + p1))
    halves.append(0.5 * np.abs(p1 - p0))
    r2.append((r + grow) ** 2)
  for h in halves[-len(capsules):]:
    if np.count_nonzero(h > 1e-12) > 1:
      raise ValueError("gripper capsules must be axis-aligned in the push orientation")
  return _Primitives(np.asarray(offs, np.float32), np.asarray(halves, np.float32), np.asarray(r2, np.float32))


def _sq_excess(delta, d, h, u):
  """``max(|δ − u d| − h, 0)²``."""
  e = jnp.maximum(jnp.abs(delta - u * d) - h, 0.0)
  return e * e


def _discrete_min(deltas, ds, hs, n):
  """``min_{k=0..n} Σ_i max(|δ_i − (k/n) d_i| − h_i, 0)²`` for broadcastable ``δ_i`` (exact, no loop over k).

  The sum is convex in u = k/n; its continuous minimiser is the root of the piecewise-linear derivative
  (breakpoints at the ends of each axis's zero interval), and the discrete minimum sits at one of the two
  grid points around it.
  """
  lo, hi, w = [], [], []
  for delta, d, h in zip(deltas, ds, hs):
    moving = jnp.abs(d) > 0
    safe = jnp.where(moving, d, 1.0)
    a, b = (delta - h) / safe, (delta + h) / safe
    lo.append(jnp.where(moving, jnp.minimum(a, b), 0.0))
    hi.append(jnp.where(moving, jnp.maximum(a, b), 0.0))
    w.append(jnp.where(moving, d * d, 0.0))

  def slope(u):
    return sum(wi * (jnp.maximum(u - ri, 0.0) - jnp.maximum(li - u, 0.0)) for li, ri, wi in zip(lo, hi, w))

  bps = jnp.broadcast_arrays(*lo, *hi)
  b = jnp.stack(bps, 0)
  g = jnp.stack([slope(x) for x in bps], 0)
  # with a moving axis, min(lo) has slope ≤ 0 and max(hi) slope ≥ 0, so both brackets exist
  b_lo = jnp.max(jnp.where(g <= 0, b, -jnp.inf), 0)
  b_hi = jnp.min(jnp.where(g >= 0, b, jnp.inf), 0)
  b_lo = jnp.where(jnp.isfinite(b_lo), b_lo, 0.0)
  b_hi = jnp.where(jnp.isfinite(b_hi), b_hi, 0.0)
  g_lo, g_hi = slope(b_lo), slope(b_hi)
  den = jnp.where(g_hi - g_lo > 0, g_hi - g_lo, 1.0)
  interp = b_lo - g_lo * (b_hi - b_lo) / den
  u_star = jnp.where(g_lo == 0, b_lo, jnp.where(g_hi == 0, b_hi, interp))
  u_star = jnp.clip(u_star, 0.0, 1.0)
  k0 = jnp.floor(u_star * n)
  k1 = jnp.minimum(k0 + 1.0, n)

  def f(k):
    u = k / n
    return sum(_sq_excess(delta, d, h, u) for delta, d, h in zip(deltas, ds, hs))

  return jnp.minimum(f(k0), f(k1))


def push_swept_volume(grid: GridSpec, start_xy, end_xy, height, shelf: ShelfSpec = ShelfSpec(),
                      gripper: GripperSpec | None = None, config: SkillConfig | None = None):
  """``grid.shape`` bool swept volume of one push (JAX; jit with ``grid``/``shelf``/``gripper``/``config`` static).

  Args:
    grid: the voxel grid.
    start_xy, end_xy: ``(2,)`` fingertip-centre x, y of the push (metres).
    height: fingertip-centre z (scalar).
    shelf, gripper, config: as for `sim.skills.execute_push` (its world's shelf and gripper, its config).

  Returns:
    The voxels the closed gripper and forearm proxy touch along the whole path (conservatively, as
    `sim.skills.rasterize_gripper`), ``(nx, ny, nz)`` bool.
  """
  gripper, config = _resolve(gripper, config)
  check_shape("start_xy", start_xy, (2,))
  check_shape("end_xy", end_xy, (2,))
  check_shape("height", height, ())
  start_xy = jnp.asarray(start_xy, jnp.float32)
  end_xy = jnp.asarray(end_xy, jnp.float32)
  height = jnp.asarray(height, jnp.float32)
  prims = _primitives(gripper, grid.voxel_size)
  wp = push_waypoints(start_xy, end_xy, height, shelf, gripper, config, xp=jnp)
  step = 0.5 * min(grid.voxel_size, MAX_SAMPLE_SPACING)
  axes = [jnp.asarray(grid.origin[a] + (np.arange(n) + 0.5) * grid.voxel_size, jnp.float32)
          for a, n in enumerate(grid.shape)]
  # all (segment, primitive) pairs at once; every push segment is horizontal or vertical, so the minimum
  # over its samples of Σ_axes excess² splits into an (x, y) part and a z part, one of them constant
  n_seg, n_prim = wp.shape[0] - 1, len(prims.r2)
  a = jnp.repeat(wp[:-1], n_prim, axis=0) + jnp.tile(jnp.asarray(prims.offset), (n_seg, 1))
  d = jnp.repeat(wp[1:] - wp[:-1], n_prim, axis=0)
  n = jnp.maximum(1.0, jnp.ceil(jnp.linalg.norm(d, axis=-1) / step))
  h = jnp.tile(jnp.asarray(prims.half), (n_seg, 1))
  r2 = jnp.tile(jnp.asarray(prims.r2), n_seg)

  mxy = jax.vmap(lambda a_, d_, n_, h_: _discrete_min([axes[0][:, None] - a_[0], axes[1][None, :] - a_[1]],
                                                      [d_[0], d_[1]], [h_[0], h_[1]], n_))(a, d, n, h)
  mz = jax.vmap(lambda a_, d_, n_, h_: _discrete_min([axes[2] - a_[2]], [d_[2]], [h_[2]], n_))(a, d, n, h)
  # one fused reduction over all (segment, primitive) pairs
  out = jnp.any(mxy[:, :, :, None] + mz[:, None, None, :] <= r2[:, None, None, None], axis=0)
  return out


def push_swept_volumes(grid: GridSpec, start_xy, end_xy, height, shelf: ShelfSpec = ShelfSpec(),
                       gripper: GripperSpec | None = None, config: SkillConfig | None = None):
  """Batched `push_swept_volume`: ``start_xy``/``end_xy`` ``(K, 2)``, ``height`` ``(K,)`` or scalar →
  ``(K, nx, ny, nz)`` bool. Accepts a `PushCandidates` via ``push_swept_volumes_for``."""
  check_shape("start_xy", start_xy, (None, 2))
  k = np.shape(start_xy)[0]
  check_shape("end_xy", end_xy, (k, 2))
  h = jnp.broadcast_to(jnp.asarray(height, jnp.float32), (k,))
  fn = lambda s, e, z: push_swept_volume(grid, s, e, z, shelf, gripper, config)
  return jax.vmap(fn)(jnp.asarray(start_xy, jnp.float32), jnp.asarray(end_xy, jnp.float32), h)


def push_swept_volumes_for(candidates, grid: GridSpec, shelf: ShelfSpec = ShelfSpec(),
                           gripper: GripperSpec | None = None, config: SkillConfig | None = None):
  """``(K, nx, ny, nz)`` swept volumes of a `PushCandidates` (padding slots are all False)."""
  vol = push_swept_volumes(grid, candidates.start_xy, candidates.end_xy, candidates.height, shelf, gripper, config)
  return vol & candidates.valid[:, None, None, None]
