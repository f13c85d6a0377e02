"""Ray traversal through a voxel grid (Amanatides–Woo DDA), in static shapes.

Each ray is first clipped to the grid's box (slab test) and then visits every voxel it passes, once and
in order, until it leaves the grid, reaches its far limit, or (for the fused marchers) the caller says
it is done. Two forms:

* `traverse` — one ray → the padded list of visited voxels ``(max_steps, ...)`` with a validity mask.
  Pure and single-ray; `jax.vmap` it over rays, views or grids.
* `march` — a fused loop over a flat batch of rays that calls a user ``step_fn`` on each visited voxel
  (gather, accumulate, scatter…) without materialising the voxel lists. Information gain, rendering of
  beliefs and the geometric observation update are built on it. It exits early once no ray is alive.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from msmem_jax.geometry.grid import GridSpec

_BIG = 1e30


class Traversal(NamedTuple):
  """Voxels visited by one ray, padded to ``max_steps``.

  Attributes:
    index: ``(M, 3)`` int32 voxel indices (entries past the end repeat the last voxel).
    t_in, t_out: ``(M,)`` ray lengths at which the ray enters / leaves each voxel.
    valid: ``(M,)`` bool, True for real entries.
  """

  index: jax.Array
  t_in: jax.Array
  t_out: jax.Array
  valid: jax.Array


class Segment(NamedTuple):
  """What `march` hands to ``step_fn`` for the current voxel of every ray (all ``(R,)``)."""

  i: jax.Array  # int32 voxel index per axis (clamped into the grid)
  j: jax.Array
  k: jax.Array
  flat: jax.Array  # int32 row-major flat index
  t_in: jax.Array  # ray length entering the voxel
  t_out: jax.Array  # ray length leaving it (clipped to the ray's far limit)
  inside: jax.Array  # bool: the ray really is in this voxel (False once it has left the grid)

  @property
  def index(self):
    """``(R, 3)`` int32 voxel index."""
    return jnp.stack([self.i, self.j, self.k], axis=-1)


def max_ray_voxels(grid: GridSpec) -> int:
  """An upper bound on the voxels one ray can visit in ``grid`` (nx + ny + nz)."""
  return int(sum(grid.shape))


def clip_to_grid(origins, directions, grid: GridSpec, t_min=0.0, t_max=_BIG):
  """Slab test: the ray-length interval ``[t_enter, t_exit]`` of each ray inside the grid's box.

  Args:
    origins, directions: ``(..., 3)``; directions need not be unit (lengths are in their units).
    grid: the `GridSpec`.
    t_min, t_max: scalar or ``(...)`` limits on the ray length.

  Returns:
    ``(t_enter, t_exit)`` of shape ``(...)``; a ray misses the grid where ``t_enter >= t_exit``.
  """
  return slab_axes(_axes(origins), _axes(directions), grid, t_min, t_max)


def _axes(x):
  return tuple(x[..., a] for a in range(3))


def slab_axes(o, d, grid: GridSpec, t_min, t_max):
  """`clip_to_grid` on per-axis tuples ``(x, y, z)`` of arrays (elementwise only, kernel-friendly)."""
  t_near = jnp.asarray(t_min, jnp.float32)
  t_far = jnp.asarray(t_max, jnp.float32)
  for a in range(3):
    flat_d = jnp.abs(d[a]) < 1e-20
    inv = 1.0 / jnp.where(flat_d, jnp.where(d[a] < 0, -1e-20, 1e-20), d[a])
    ta = (float(grid.lower[a]) - o[a]) * inv
    tb = (float(grid.upper[a]) - o[a]) * inv
    t_near = jnp.maximum(t_near, jnp.minimum(ta, tb))
    t_far = jnp.minimum(t_far, jnp.maximum(ta, tb))
  return t_near, t_far


class _DDA(NamedTuple):
  """Per-ray DDA state, structure-of-arrays (every field ``(R,)``) so all updates stay elementwise."""

  i: jax.Array  # int32 voxel index per axis
  j: jax.Array
  k: jax.Array
  tx: jax.Array  # ray length of the next boundary crossing per axis
  ty: jax.Array
  tz: jax.Array
  t: jax.Array  # ray length at the entry of the current voxel


def _dda_init(origins, directions, t_enter, grid: GridSpec):
  """Initial state at ray length ``t_enter`` plus the per-axis (step, t_delta) constants."""
  return dda_init_axes(_axes(origins), _axes(directions), t_enter, grid)


def dda_init_axes(origins, directions, t_enter, grid: GridSpec):
  """`_dda_init` on per-axis tuples ``(x, y, z)`` of arrays (elementwise only, kernel-friendly)."""
  vs = grid.voxel_size
  t0 = jnp.maximum(t_enter, 0.0)
  idx, t_next, steps, deltas = [], [], [], []
  for a in range(3):
    o, d = origins[a], directions[a]
    lo, n = float(grid.lower[a]), grid.shape[a]
    flat_d = jnp.abs(d) < 1e-20
    inv = 1.0 / jnp.where(flat_d, 1e-20, d)
    step = jnp.where(d >= 0, 1, -1).astype(jnp.int32)
    cell = jnp.clip(jnp.floor((o + t0 * d - lo) / vs).astype(jnp.int32), 0, n - 1)
    boundary = lo + (cell + (step > 0)).astype(jnp.float32) * vs
    idx.append(cell)
    t_next.append(jnp.where(flat_d, _BIG, (boundary - o) * inv))
    steps.append(step)
    deltas.append(jnp.where(flat_d, _BIG, vs * jnp.abs(inv)))
  return _DDA(*idx, *t_next, t0), tuple(steps), tuple(deltas)


def dda_advance(s: _DDA, step, t_delta) -> _DDA:
  """One DDA step: into the next voxel across the nearest boundary (the state of `dda_init_axes`)."""
  ax0 = (s.tx <= s.ty) & (s.tx <= s.tz)
  ax1 = ~ax0 & (s.ty <= s.tz)
  ax2 = ~ax0 & ~ax1
  t_new = jnp.maximum(s.t, jnp.minimum(jnp.minimum(s.tx, s.ty), s.tz))
  return _DDA(jnp.where(ax0, s.i + step[0], s.i), jnp.where(ax1, s.j + step[1], s.j),
              jnp.where(ax2, s.k + step[2], s.k), jnp.where(ax0, s.tx + t_delta[0], s.tx),
              jnp.where(ax1, s.ty + t_delta[1], s.ty), jnp.where(ax2, s.tz + t_delta[2], s.tz), t_new)


def dda_segment(s: _DDA, t_exit, grid: GridSpec) -> Segment:
  """The `Segment` (voxel, entry and exit distances, inside flag) of the DDA state's current voxel."""
  nx, ny, nz = grid.shape
  in_grid = (s.i >= 0) & (s.i < nx) & (s.j >= 0) & (s.j < ny) & (s.k >= 0) & (s.k < nz)
  inside = in_grid & (s.t < t_exit)
  i, j, k = jnp.clip(s.i, 0, nx - 1), jnp.clip(s.j, 0, ny - 1), jnp.clip(s.k, 0, nz - 1)
  flat = (i * ny + j) * nz + k
  t_out = jnp.minimum(jnp.minimum(jnp.minimum(s.tx, s.ty), s.tz), t_exit)
  return Segment(i, j, k, flat, s.t, t_out, inside)


def traverse(origin, direction, grid: GridSpec, max_steps: int | None = None, t_min=0.0, t_max=_BIG) -> Traversal:
  """The voxels one ray visits, in order, each once.

  Args:
    origin, direction: ``(3,)``; lengths are measured in units of ``direction``.
    grid: the `GridSpec`.
    max_steps: static length of the output (default `max_ray_voxels`, enough for any ray).
    t_min, t_max: limits on the ray length.

  Returns:
    A `Traversal` of length ``max_steps``.
  """
  if jnp.shape(origin) != (3,) or jnp.shape(direction) != (3,):
    raise ValueError(f"origin and direction must have shape (3,), got {jnp.shape(origin)} and {jnp.shape(direction)}")
  max_steps = max_ray_voxels(grid) if max_steps is None else int(max_steps)
  o = jnp.asarray(origin, jnp.float32)[None]
  d = jnp.asarray(direction, jnp.float32)[None]
  t_enter, t_exit = clip_to_grid(o, d, grid, t_min, t_max)
  s0, step, t_delta = _dda_init(o, d, t_enter, grid)

  def body(s, _):
    seg = dda_segment(s, t_exit, grid)
    return dda_advance(s, step, t_delta), (seg.index[0], seg.t_in[0], seg.t_out[0], seg.inside[0])

  _, (idx, t_in, t_out, valid) = jax.lax.scan(body, s0, None, length=max_steps)
  return Traversal(idx, t_in, t_out, valid)


def march(
    origins,
    directions,
    grid: GridSpec,
    step_fn: Callable[[Any, Segment], Any],
    state: Any,
    *,
    t_min=0.0,
    t_max=_BIG,
    alive_fn: Callable[[Any], jax.Array] | None = None,
    max_steps: int | None = None,
    unroll: int = 4,
    early_exit: bool = True,
):
  """Walk a flat batch of rays through the grid, calling ``step_fn`` on each visited voxel.

  Args:
    origins, directions: ``(R, 3)`` (directions should be unit so lengths are metres).
    grid: the `GridSpec`.
    step_fn: ``(state, Segment) -> state``; must ignore rays with ``segment.inside == False``.
    state: the initial user state (any pytree; per-ray arrays and/or whole grids).
    t_min, t_max: scalar or ``(R,)`` limits on the ray length.
    alive_fn: ``state -> (R,) bool``; a ray stops once it is False (e.g. transmission ≈ 0).
    max_steps: bound on voxels per ray (default `max_ray_voxels`).
    unroll: voxel steps per loop iteration (fewer, larger fused kernels).
    early_exit: stop as soon as no ray is inside and alive (a ``while_loop``); with False the loop
      always runs ``max_steps`` (a fixed-trip loop, which some accelerators schedule better).

  Returns:
    The final user state.
  """
  max_steps = max_ray_voxels(grid) if max_steps is None else int(max_steps)
  unroll = max(1, int(unroll))
  n_iter = -(-max_steps // unroll)
  t_enter, t_exit = clip_to_grid(origins, directions, grid, t_min, t_max)
  s0, step, t_delta = _dda_init(origins, directions, t_enter, grid)

  def one_step(s, user):
    seg = dda_segment(s, t_exit, grid)
    if alive_fn is not None:
      seg = seg._replace(inside=seg.inside & alive_fn(user))
    return dda_advance(s, step, t_delta), step_fn(user, seg)

  def body(carry):
    i, s, user = carry
    for _ in range(unroll):
      s, user = one_step(s, user)
    return i + 1, s, user

  if not early_exit:
    _, _, user = jax.lax.fori_loop(0, n_iter, lambda i, c: body(c), (0, s0, state))
    return user

  def cond(carry):
    i, s, user = carry
    alive = dda_segment(s, t_exit, grid).inside
    if alive_fn is not None:
      alive = alive & alive_fn(user)
    return (i < n_iter) & jnp.any(alive)

  _, _, user = jax.lax.while_loop(cond, body, (jnp.int32(0), s0, state))
  return user


class _Lanes(NamedTuple):
  ray: jax.Array  # (L,) int32 ray id held by each lane (≥ R: none)
  dda: _DDA
  step: tuple  # 3 × (L,) int32
  t_delta: tuple  # 3 × (L,)
  t_exit: jax.Array  # (L,)
  user: Any


def march_wavefront(
    origins,
    directions,
    grid: GridSpec,
    step_fn: Callable[[Any, Segment], Any],
    init_fn: Callable[[jax.Array], Any],
    flush_fn: Callable[[Any], jax.Array],
    out_shape: tuple[int, ...] = (),
    *,
    t_min=0.0,
    t_max=_BIG,
    alive_fn: Callable[[Any], jax.Array] | None = None,
    lanes: int = 32768,
    unroll: int = 4,
    max_steps: int | None = None,
):
  """Like `march` for per-ray reductions, but with a fixed pool of lanes that are refilled with new rays.

  A dense `march` steps every ray until the longest one is done; when ray lengths vary (rays stop at
  the first opaque voxel) most of that work is masked out. Here ``lanes`` rays are in flight at a
  time; every ``unroll`` steps the lanes whose ray has finished write their result (``flush_fn``) and
  take the next rays from the queue, so the work is close to the total number of voxels visited.

  Args:
    origins, directions: ``(R, 3)``.
    grid: the `GridSpec`.
    step_fn: ``(lane_state, Segment) -> lane_state`` on ``(L,)`` lanes.
    init_fn: ``ray_ids (L,) -> lane_state``: the state of freshly loaded rays.
    flush_fn: ``lane_state -> (L, *out_shape)`` result of a finished ray.
    out_shape: trailing shape of a ray's result.
    t_min, t_max: scalar or ``(R,)`` ray-length limits.
    alive_fn: ``lane_state -> (L,) bool``; a ray finishes once it is False (or it leaves the grid).
    lanes: rays in flight (static).
    unroll: steps between refills.
    max_steps: bound on voxels per ray (default `max_ray_voxels`).

  Returns:
    ``(R, *out_shape)`` results in ray order.
  """
  r = origins.shape[0]
  n_lanes = int(min(lanes, r))
  unroll = max(1, int(unroll))
  max_steps = max_ray_voxels(grid) if max_steps is None else int(max_steps)
  t_min = jnp.broadcast_to(jnp.asarray(t_min, jnp.float32), (r,))
  t_max = jnp.broadcast_to(jnp.asarray(t_max, jnp.float32), (r,))
  t_enter_all, t_exit_all = clip_to_grid(origins, directions, grid, t_min, t_max)

  def load(ids):
    valid = ids < r
    safe = jnp.where(valid, ids, 0)
    o, d = origins[safe], directions[safe]
    t_exit = jnp.where(valid, t_exit_all[safe], -_BIG)
    dda, step, t_delta = _dda_init(o, d, t_enter_all[safe], grid)
    return dda, step, t_delta, t_exit, init_fn(safe)

  def alive(l: _Lanes):
    a = dda_segment(l.dda, l.t_exit, grid).inside
    return a if alive_fn is None else a & alive_fn(l.user)

  ids0 = jnp.arange(n_lanes, dtype=jnp.int32)
  lanes0 = _Lanes(ids0, *load(ids0))
  out0 = jnp.zeros((r,) + tuple(out_shape), jnp.float32)
  # every ray needs at most max_steps steps; the queue drains in at most this many refills
  max_iter = (-(-r // n_lanes) + 1) * (-(-max_steps // unroll) + 1)

  def body(carry):
    it, nxt, l, out = carry
    dda, user = l.dda, l.user
    for _ in range(unroll):
      seg = dda_segment(dda, l.t_exit, grid)
      if alive_fn is not None:
        seg = seg._replace(inside=seg.inside & alive_fn(user))
      user = step_fn(user, seg)
      dda = dda_advance(dda, l.step, l.t_delta)
    l = l._replace(dda=dda, user=user)
    done = ~alive(l)
    held = l.ray < r
    out = out.at[jnp.where(done & held, l.ray, r)].add(flush_fn(l.user), mode="drop")
    rank = jnp.cumsum(done.astype(jnp.int32)) - 1
    new_ids = jnp.where(done, nxt + rank, l.ray)
    fresh = _Lanes(new_ids, *load(new_ids))
    l = jax.tree.map(lambda a, b: jnp.where(_bcast(done, a), a, b), fresh, l)
    return it + 1, nxt + jnp.sum(done.astype(jnp.int32)), l, out

  def cond(carry):
    it, _, l, _ = carry
    return (it < max_iter) & jnp.any(l.ray < r)

  _, _, _, out = jax.lax.while_loop(cond, body, (jnp.int32(0), jnp.int32(n_lanes), lanes0, out0))
  return out


def _bcast(mask, x):
  return mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))
