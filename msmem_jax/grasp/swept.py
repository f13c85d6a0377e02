r"""Swept volume of an executed grasp on a voxel grid, in JAX, batched over grasps (grasp-CNABU input).

The trajectory is the robot's grasp path (`msmem_jax.robot.grasp_keyframes`, which
`msmem_jax.sim.skills.execute_grasp` executes):

1. **open** at the entry pose E (in front of the shelf, every gripper point ``front_clearance`` before its
   front): fingers 0 → ``w_open = min(w + open_margin, max_width)``;
2. **entry** E → pre-grasp pose (``pregrasp_distance`` back along −a), straight along +y;
3. **approach** pre-grasp → grasp pose along +a;
4. **close** w_open → ``final_width`` (default: the grasp width w, where the fingers meet the object);
5. **lift** by ``lift_height`` along +z;
6. **retract** along −y to ``y = interior_lower.y − retract_distance``.

Every stage moves rigid primitives — the finger pads and links, the palm (boxes), the wrist and the
forearm proxy (capsules; the forearm keeps its world orientation, from the wrist end towards −y) — along
one straight translation, so the swept set of each primitive in each stage is computed exactly: a box
swept along a segment by minimising the (convex, piecewise-quadratic) squared distance along the
segment in closed form, a capsule swept along a segment as the distance to a parallelogram. A voxel is
marked when its centre lies within ``g`` of a swept primitive, with ``g = (√3/2)·voxel_size`` when
``conservative`` (every voxel the gripper may touch — `robot.rasterize_gripper`'s rule, which the
simulator applies at sampled poses) or ``g = 0`` (centre inside). Each test runs on a static window of
voxels around its sweep (`jax.lax.dynamic_slice`), so the cost does not grow with the grid's size.

Limitation: the simulator rasterises the *measured* finger opening. When nothing stops the fingers, they
close to 0 — pass ``final_width=0`` for that — and during a real grasp they stop a little inside the
nominal width (soft contacts); the agreement is measured in ``tests/test_grasp_swept.py``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax._validate import check_shape, instance_or_default, is_concrete
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.robot.gripper import GripperSpec
from msmem_jax.robot.motion import GraspKeyframes, SkillConfig, grasp_keyframes
from msmem_jax.robot.workspace import ShelfSpec
from msmem_jax import _linalg as L

__all__ = ["GraspKeyframes", "grasp_keyframes_batch", "grasp_swept_volume"]


def _resolve(shelf, spec, skill):
  return (instance_or_default("shelf", shelf, ShelfSpec), instance_or_default("spec", spec, GripperSpec),
          instance_or_default("skill", skill, SkillConfig))


def _keyframes(pos, rot, width, final_width, shelf: ShelfSpec, spec: GripperSpec, skill: SkillConfig):
  return grasp_keyframes(pos, rot, width, shelf, spec, skill, final_width=final_width, xp=jnp)


def grasp_keyframes_batch(pos, rot, width, final_width=None, shelf: ShelfSpec | None = None,
                          spec: GripperSpec | None = None, skill: SkillConfig | None = None) -> GraspKeyframes:
  """`robot.grasp_keyframes` of grasps ``pos (G, 3)``, ``rot (G, 3, 3)``, ``width (G,)`` (JAX, vmapped).

  ``final_width`` (default ``width``) is the opening from the closure on.
  """
  shelf, spec, skill = _resolve(shelf, spec, skill)
  width = jnp.asarray(width, jnp.float32)
  fw = width if final_width is None else jnp.broadcast_to(jnp.asarray(final_width, jnp.float32), width.shape)
  f = lambda p, r, w, v: _keyframes(p, r, w, v, shelf, spec, skill)  # noqa: E731
  return jax.vmap(f)(jnp.asarray(pos, jnp.float32), jnp.asarray(rot, jnp.float32), width, fw)


# ------------------------------------------------------------------------------- swept tests
def _box_sweep_dist2(x, c, rb, h, delta):
  """Squared distance from points to a box (centre c, axes = columns of rb, halves h) swept along
  ``c → c + delta``. ``x`` is a triple of broadcastable coordinate arrays (structure of arrays).

  In the box frame the point moves as y(t) = y0 − t v (t ∈ [0, 1]); f(t) = ‖max(|y| − h, 0)‖² is convex
  and C¹ with a piecewise-linear, non-decreasing derivative whose kinks lie where |y_i| = h_i. Its
  minimum is at t = 0, t = 1, or the zero of f' between the two candidates (kinks and ends) that
  bracket it, found by linear interpolation (exact, since f' is linear there).
  """
  rel = [x[k] - c[k] for k in range(3)]
  y0 = [rel[0] * rb[0, i] + rel[1] * rb[1, i] + rel[2] * rb[2, i] for i in range(3)]
  v = L.matmul(rb.T, delta)
  tiny = 1e-12
  moving = jnp.abs(v) > tiny
  vs = jnp.where(moving, v, tiny)
  cands = [jnp.zeros(()), jnp.ones(())]
  for i in range(3):
    for sgn in (-1.0, 1.0):
      cands.append(jnp.where(moving[i], jnp.clip((y0[i] + sgn * h[i]) / vs[i], 0.0, 1.0), 0.0))

  def fprime_f(t):
    fp, f = 0.0, 0.0
    for i in range(3):
      d = y0[i] - t * v[i]
      e = jnp.maximum(jnp.abs(d) - h[i], 0.0)
      fp = fp - 2.0 * v[i] * jnp.sign(d) * e
      f = f + e * e
    return fp, f

  t_lo = fp_lo = t_hi = fp_hi = f_min = None
  for t in cands:
    fp, f = fprime_f(t)
    neg, pos = fp <= 0, fp >= 0
    if t_lo is None:
      t_lo, fp_lo = jnp.where(neg, t, -1.0), jnp.where(neg, fp, -jnp.inf)
      t_hi, fp_hi = jnp.where(pos, t, 2.0), jnp.where(pos, fp, jnp.inf)
      f_min = f
    else:
      t_lo, fp_lo = jnp.maximum(t_lo, jnp.where(neg, t, -1.0)), jnp.maximum(fp_lo, jnp.where(neg, fp, -jnp.inf))
      t_hi, fp_hi = jnp.minimum(t_hi, jnp.where(pos, t, 2.0)), jnp.minimum(fp_hi, jnp.where(pos, fp, jnp.inf))
      f_min = jnp.minimum(f_min, f)
  both = (t_lo >= 0) & (t_hi <= 1)
  den = jnp.where(both, fp_hi - fp_lo, 1.0)
  ok = both & (den > 0)
  frac = jnp.where(ok, -jnp.where(ok, fp_lo, 0.0) / jnp.where(ok, den, 1.0), 0.0)
  ts = jnp.clip(jnp.where(both, t_lo + frac * (t_hi - t_lo), 0.0), 0.0, 1.0)
  _, f_s = fprime_f(ts)
  return jnp.minimum(f_s, f_min)


def _seg_dist2(w, d):
  """Squared distance of points at offsets ``w`` (triple) from a segment [0, d]."""
  dd = jnp.maximum(L.matmul(d, d), 1e-18)
  t = jnp.clip((w[0] * d[0] + w[1] * d[1] + w[2] * d[2]) / dd, 0.0, 1.0)
  return sum((w[k] - t * d[k]) ** 2 for k in range(3))


def _capsule_sweep_dist2(x, p0, p1, delta):
  """Squared distance from points (triple of arrays) to the parallelogram swept by ``p0 → p1`` along delta."""
  e1, e2 = p1 - p0, delta
  w = [x[k] - p0[k] for k in range(3)]
  g11, g12, g22 = L.matmul(e1, e1), L.matmul(e1, e2), L.matmul(e2, e2)
  det = g11 * g22 - g12 * g12
  ok = det > 1e-9 * jnp.maximum(g11 * g22, 1e-30)
  b1 = w[0] * e1[0] + w[1] * e1[1] + w[2] * e1[2]
  b2 = w[0] * e2[0] + w[1] * e2[1] + w[2] * e2[2]
  sdet = jnp.where(ok, det, 1.0)
  s = (g22 * b1 - g12 * b2) / sdet
  t = (g11 * b2 - g12 * b1) / sdet
  inside = ok & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
  d_in = sum((w[k] - s * e1[k] - t * e2[k]) ** 2 for k in range(3))
  shift = lambda v: [w[k] - v[k] for k in range(3)]  # noqa: E731
  edges = jnp.minimum(jnp.minimum(_seg_dist2(w, e1), _seg_dist2(shift(e2), e1)),
                      jnp.minimum(_seg_dist2(w, e2), _seg_dist2(shift(e1), e2)))
  return jnp.where(inside, d_in, edges)


# ------------------------------------------------------------------------------------ volume
def _window(n: int, size: float, vs: float) -> int:
  return int(min(n, math.ceil(size / vs - 1e-9) + 1))


def _swept_impl(pos, rot, width, final_width, grid, shelf, spec, skill, conservative):
  vs = grid.voxel_size
  g = 0.5 * math.sqrt(3.0) * vs if conservative else 0.0
  g2 = g * g
  shape = np.array(grid.shape)
  origin = jnp.asarray(grid.origin, jnp.float32)
  ext = np.array([grid.extent[0], grid.extent[1], grid.extent[2]])

  # primitives: (kind, static half-size bound of its AABB around its anchor, geometry in the grasp frame)
  finger = []
  for sign in (-1.0, 1.0):
    for _, c, h in spec.finger_boxes():
      finger.append((sign, np.array([sign * c[0], c[1], c[2]]), np.asarray(h, np.float64)))
  palm = spec.palm_box()
  wp0, wp1, wr = spec.wrist_capsule()
  fl, fr = spec.forearm_length, spec.forearm_radius

  def box_bound(h):
    return np.full(3, float(np.linalg.norm(h)))

  wrist_bound = np.full(3, 0.5 * float(np.linalg.norm(wp1 - wp0)) + wr)
  fore_bound = np.array([fr, 0.5 * fl + fr, fr])
  open_move = np.full(3, 0.5 * spec.max_width)
  moves = {"open": open_move, "close": open_move, "entry": np.array([0.0, ext[1], 0.0]),
           "approach": np.full(3, skill.pregrasp_distance), "lift": np.array([0.0, 0.0, skill.lift_height]),
           "retract": np.array([0.0, ext[1], 0.0])}

  def paint(vol, anchor, delta, bound, stage, test):
    size = 2 * bound + 2 * g + moves[stage]
    win = tuple(_window(int(shape[i]), float(size[i]), vs) for i in range(3))
    lo = jnp.minimum(anchor, anchor + delta) - jnp.asarray(bound + g, jnp.float32)
    start = jnp.ceil((lo - origin) / vs - 0.5).astype(jnp.int32)
    start = jnp.clip(start, 0, jnp.asarray(shape - np.array(win), jnp.int32))
    axes = [origin[i] + (start[i] + jnp.arange(win[i]) + 0.5) * vs for i in range(3)]
    x = (axes[0][:, None, None], axes[1][None, :, None], axes[2][None, None, :])
    mask = jnp.broadcast_to(test(x) <= g2 + 1e-12, win)
    cur = jax.lax.dynamic_slice(vol, (start[0], start[1], start[2]), win)
    return jax.lax.dynamic_update_slice(vol, cur | mask, (start[0], start[1], start[2]))

  def one(p, r, w, wf):
    k = _keyframes(p, r, w, wf, shelf, spec, skill)
    b = r[:, 0]
    vol = jnp.zeros(grid.shape, bool)

    def fingers(vol, at, w0, w1, stage):
      for sign, c, h in finger:
        centre = at + L.matmul(r, jnp.asarray(c, jnp.float32)) + (0.5 * sign * w0) * b
        delta = (0.5 * sign * (w1 - w0)) * b
        vol = paint(vol, centre, delta, box_bound(h), stage,
                    lambda x, centre=centre, delta=delta, h=h: _box_sweep_dist2(x, centre, r, jnp.asarray(h), delta))
      return vol

    def all_parts(vol, start, delta, width, stage):
      for sign, c, h in finger:
        centre = start + L.matmul(r, jnp.asarray(c, jnp.float32)) + (0.5 * sign * width) * b
        vol = paint(vol, centre, delta, box_bound(h), stage,
                    lambda x, centre=centre, h=h: _box_sweep_dist2(x, centre, r, jnp.asarray(h), delta))
      pc = start + L.matmul(r, jnp.asarray(palm[0], jnp.float32))
      vol = paint(vol, pc, delta, box_bound(palm[1]), stage,
                  lambda x: _box_sweep_dist2(x, pc, r, jnp.asarray(palm[1], jnp.float32), delta))
      q0 = start + L.matmul(r, jnp.asarray(wp0, jnp.float32))
      q1 = start + L.matmul(r, jnp.asarray(wp1, jnp.float32))
      vol = paint(vol, 0.5 * (q0 + q1), delta, wrist_bound, stage, lambda x: _capsule_test(x, q0, q1, delta, wr, g))
      f1 = q1 - jnp.array([0.0, fl, 0.0], jnp.float32)  # the forearm runs from the wrist end towards −y
      vol = paint(vol, 0.5 * (q1 + f1), delta, fore_bound, stage, lambda x: _capsule_test(x, q1, f1, delta, fr, g))
      return vol

    vol = fingers(vol, k.entry, 0.0, k.w_open, "open")
    vol = all_parts(vol, k.entry, k.pre - k.entry, k.w_open, "entry")
    vol = all_parts(vol, k.pre, k.grasp - k.pre, k.w_open, "approach")
    vol = fingers(vol, k.grasp, k.w_open, k.w_final, "close")
    vol = all_parts(vol, k.grasp, k.lifted - k.grasp, k.w_final, "lift")
    vol = all_parts(vol, k.lifted, k.retracted - k.lifted, k.w_final, "retract")
    return vol

  return jax.lax.map(lambda a: one(*a), (pos, rot, width, final_width))


def _capsule_test(x, p0, p1, delta, radius, g):
  """A value ≤ g² exactly where x lies within g of the swept capsule (distance to the axis sweep ≤ r + g)."""
  d = jnp.sqrt(jnp.maximum(_capsule_sweep_dist2(x, p0, p1, delta), 0.0))
  excess = jnp.maximum(d - radius, 0.0)
  return excess * excess if g > 0 else jnp.where(d <= radius, 0.0, 1.0)


def grasp_swept_volume(grid: GridSpec, pos, rot, width, final_width=None, shelf: ShelfSpec | None = None,
                       spec: GripperSpec | None = None, skill: SkillConfig | None = None,
                       conservative: bool = True):
  """Voxels swept by the gripper and forearm while executing grasps (open, entry, approach, close, lift,
  retract — the simulator's path).

  Args:
    grid: the voxel grid.
    pos: ``(G, 3)`` grasp-frame origins; rot: ``(G, 3, 3)`` rotations [b, a × b, a]; width: ``(G,)``.
    final_width: ``(G,)`` or scalar opening from the closure on (default ``width``; 0 for a closure on
      nothing).
    shelf, spec, skill: the `ShelfSpec`, `GripperSpec` and `SkillConfig` the simulator runs with.
    conservative: mark voxels within half a voxel diagonal of the gripper (as the simulator's swept
      volume does); False: voxel centres inside it.

  Returns:
    ``(G, nx, ny, nz)`` bool.

  Raises:
    ValueError: wrong shapes or types, non-finite values.
  """
  if not isinstance(grid, GridSpec):
    raise ValueError(f"grid must be a GridSpec, got {type(grid).__name__}")
  shelf, spec, skill = _resolve(shelf, spec, skill)
  check_shape("pos", pos, (None, 3))
  n = np.shape(pos)[0]
  check_shape("rot", rot, (n, 3, 3))
  check_shape("width", width, (n,))
  if final_width is not None and np.shape(final_width) not in ((), (n,)):
    raise ValueError(f"final_width must be a scalar or shape ({n},), got {np.shape(final_width)}")
  for name, v in (("pos", pos), ("rot", rot), ("width", width), ("final_width", final_width)):
    if v is not None and is_concrete(v) and not np.all(np.isfinite(np.asarray(v, np.float64))):
      raise ValueError(f"{name} must be finite")
  width = jnp.asarray(width, jnp.float32)
  fw = width if final_width is None else jnp.broadcast_to(jnp.asarray(final_width, jnp.float32), (n,))
  if n == 0:
    return jnp.zeros((0,) + grid.shape, bool)
  return _swept_impl(jnp.asarray(pos, jnp.float32), jnp.asarray(rot, jnp.float32), width, fw, grid, shelf, spec,
                     skill, bool(conservative))
