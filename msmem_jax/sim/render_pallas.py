"""A fused GPU kernel (Pallas / Triton) for nearest convex-polytope hits of coherent ray tiles.

`msmem_jax.sim.render`'s XLA methods test every ray against every polytope (``"dense"``) or run a
vmapped while loop whose trip count is set by the worst tile of a chunk (``"culled"``). This kernel gives
each tile of ``T`` rays (an image patch, ``T`` a power of two) one Triton program that keeps the rays'
state in registers and walks the tile's polytopes nearest-first:

1. outside the kernel, every tile's polytopes are sorted by a lower bound on any of its rays' hit
   distance — the Euclidean distance from the tile's origin(s) to the polytope's (padded) bounding box;
2. in the kernel, polytope ``k`` (in that order) is skipped when no ray of the tile enters its bounding box
   before the ray's current best hit (or its far limit), and the walk ends as soon as the next bound lies
   beyond every ray's best hit;
3. a polytope that is not skipped gets the same half-space test as the XLA methods, over only its own
   planes (a box tests 6, not the library's padded maximum).

Every skip is exact (a polytope is inside its padded box, a ray enters a box no nearer than its distance),
and exact ties go to the lower polytope index, so the hits equal ``"dense"``'s up to float rounding of
the compiled arithmetic. ``interpret=True`` runs the kernel in the Pallas interpreter on any backend
(slowly) for testing; `render.CastConfig(method="pallas")` does that automatically off the GPU.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from msmem_jax.sim.raymath import AABB_PAD, box_entry, clip_by_plane, interval_hit, safe_inverse

__all__ = ["plane_counts", "tile_order", "nearest_hits"]



def plane_counts(planes) -> jax.Array:
  """Planes each polytope really needs: ``(M, P, 4)`` → ``(M,)`` int32.

  Padding repeats a real plane, so every plane after index ``c − 1`` equals one already tested, where ``c``
  is one past the last plane that differs from its predecessor.
  """
  p = planes.shape[-2]
  diff = jnp.any(planes[:, 1:] != planes[:, :-1], axis=-1)  # (M, P-1)
  last = jnp.max(jnp.where(diff, jnp.arange(1, p, dtype=jnp.int32)[None], 0), axis=1)
  return (last + 1).astype(jnp.int32)


def tile_order(lower, upper, valid, origins):
  """Nearest-first polytope order of each tile and the matching lower bounds on hit distance.

  Args:
    lower, upper: ``(M, 3)`` bounding boxes (padded here by `raymath.AABB_PAD`).
    valid: ``(M,)`` bool.
    origins: ``(n, 3)`` one origin per tile, or ``(n, T, 3)`` per ray (the bound is then the minimum over
      the tile's rays).

  Returns:
    ``(order (n, M) int32, bound (n, M) float32)``: polytope indices sorted by ``bound``, the distance
    from the tile's origin(s) to the box (slightly shrunk against rounding; ``inf`` for invalid ones,
    which come last).
  """
  lo = lower - AABB_PAD
  hi = upper + AABB_PAD
  o = origins if origins.ndim == 3 else origins[:, None, :]  # (n, t, 3)
  gap = jnp.maximum(jnp.maximum(lo[None, None] - o[:, :, None], o[:, :, None] - hi[None, None]), 0.0)
  dist = jnp.min(jnp.sqrt(jnp.sum(gap * gap, axis=-1)), axis=1)  # (n, M)
  dist = jnp.maximum(dist * (1.0 - 1e-6) - 1e-6, 0.0)
  dist = jnp.where(valid[None], dist, jnp.inf).astype(jnp.float32)
  order = jnp.argsort(dist, axis=1).astype(jnp.int32)
  return order, jnp.take_along_axis(dist, order, axis=1)


def _kernel(*refs, m: int, p: int, block: int, per_ray_origin: bool, tiles_per_origin: int):
  if per_ray_origin:
    ox, oy, oz, dx, dy, dz, tmax_ref, order_ref, bound_ref, planes_ref, box_ref, count_ref, t_ref, i_ref = refs
  else:
    orig_ref, dx, dy, dz, tmax_ref, order_ref, bound_ref, planes_ref, box_ref, count_ref, t_ref, i_ref = refs
  from jax.experimental import pallas as pl  # pylint: disable=import-outside-toplevel

  tile = pl.program_id(0)
  group = tile // tiles_per_origin if tiles_per_origin > 1 else tile  # the row of the origin / order tables
  lane0 = jnp.zeros((block,), jnp.int32)

  def bcast(ref, index):  # every lane loads the same element (one broadcast transaction)
    return ref[lane0 + index]

  if per_ray_origin:
    o = (ox[...], oy[...], oz[...])
  else:
    o = tuple(bcast(orig_ref, group * 3 + a) for a in range(3))
  u = (dx[...], dy[...], dz[...])
  tmax = tmax_ref[...]
  inf = jnp.full((block,), jnp.inf, jnp.float32)
  inv = [safe_inverse(ua) for ua in u]
  base = group * m

  def walk_cond(c):
    k, best_t, _ = c
    bound = bcast(bound_ref, base + jnp.minimum(k, m - 1))
    lim = jnp.minimum(best_t, tmax)
    go = (lim >= bound) & (bound < jnp.inf)
    return (k < m) & (jnp.max(go.astype(jnp.int32)) > 0)

  def walk_body(c):
    k, best_t, best_i = c
    idx = bcast(order_ref, base + k)
    entry = box_entry([bcast(box_ref, idx * 6 + a) - AABB_PAD for a in range(3)],  # the pad of tile_order
                      [bcast(box_ref, idx * 6 + 3 + a) + AABB_PAD for a in range(3)], o, inv)
    need = (entry <= jnp.minimum(best_t, tmax)) & (entry < jnp.inf)
    go = jnp.max(need.astype(jnp.int32))
    count = jnp.max(bcast(count_ref, idx))
    row = idx * (p * 4)

    def plane_body(j, io):
      t_in, t_out = io
      n0, n1, n2, d = (bcast(planes_ref, row + j * 4 + a) for a in range(4))
      return clip_by_plane(t_in, t_out, (n0, n1, n2), d, o, u)

    def test_cond(s):
      return s[0] > 0

    def test_body(s):  # runs once when some ray of the tile needs this polytope (lax.cond-free)
      go_, bt, bi = s
      t = interval_hit(*jax.lax.fori_loop(0, count, plane_body, (-inf, inf)))
      better = (t < bt) | ((t == bt) & (idx < bi))
      # a computed 0, not a literal: Triton's while lowering cannot yield constants
      return jnp.minimum(go_, 0), jnp.where(better, t, bt), jnp.where(better, idx, bi)

    _, best_t, best_i = jax.lax.while_loop(test_cond, test_body, (go, best_t, best_i))
    return k + 1, best_t, best_i

  init = (jnp.int32(0), inf, jnp.full((block,), m, jnp.int32))
  _, best_t, best_i = jax.lax.while_loop(walk_cond, walk_body, init)
  t_ref[...] = best_t
  i_ref[...] = best_i


def nearest_hits(planes, lower, upper, valid, origins, dirs, t_max, num_warps: int | None = None,
                 interpret: bool = False):
  """Nearest polytope hit of every ray of ``n`` tiles of ``T`` rays, one Triton program per tile.

  Args:
    planes: ``(M, P, 4)`` half-spaces; lower, upper: ``(M, 3)`` bounding boxes; valid: ``(M,)`` bool.
    origins: ``(n, 3)`` (one per tile), ``(g, 3)`` with ``g`` dividing ``n`` (one per run of ``n / g``
      consecutive tiles — a camera centre shared by a view's tiles: the nearest-first order is then
      computed once per origin, not per tile) or ``(n, T, 3)``; dirs: ``(n, T, 3)`` unit; t_max: ``(n, T)``.
    num_warps: Triton warps per program (default: one per 32 rays of a tile, 1 to 4).
    interpret: run in the Pallas interpreter (any backend).

  Returns:
    ``(t (n, T) float32, index (n, T) int32)``: the nearest hit distance (``inf`` if none was found
    within ``t_max``; a value beyond ``t_max`` may be returned and must be treated as a miss) and the
    polytope index (``M`` where nothing was hit).
  """
  from jax.experimental import pallas as pl  # pylint: disable=import-outside-toplevel

  n, t_rays = dirs.shape[:2]
  m, p = planes.shape[0], planes.shape[1]
  block = 1 << max(int(t_rays - 1).bit_length(), 0)
  f32 = jnp.float32
  planes = planes.astype(f32)
  lower, upper = lower.astype(f32), upper.astype(f32)
  per_ray = origins.ndim == 3
  groups = n if per_ray else origins.shape[0]
  if groups <= 0 or n % groups:
    raise ValueError(f"origins must be (n, 3), (g, 3) with g dividing n = {n}, or (n, T, 3); got {origins.shape}")
  order, bound = tile_order(lower, upper, valid, origins.astype(f32))

  def cols(x):  # (n, T) -> (n·block,), tiles padded with copies of their last ray
    x = x.astype(f32)
    if block != t_rays:
      x = jnp.concatenate([x, jnp.broadcast_to(x[:, -1:], (n, block - t_rays))], axis=1)
    return x.reshape(-1)

  ray_in = [cols(dirs[..., a]) for a in range(3)]
  head = [cols(origins[..., a]) for a in range(3)] if per_ray else [origins.astype(f32).reshape(-1)]
  tmax = cols(t_max)
  box = jnp.concatenate([lower, upper], axis=1).reshape(-1)
  counts = plane_counts(planes)
  ray_spec = pl.BlockSpec((block,), lambda i: (i,))

  def full(x):
    return pl.BlockSpec(x.shape, lambda i: (0,))

  tables = [order.reshape(-1), bound.reshape(-1), planes.reshape(-1), box, counts]
  in_specs = ([ray_spec] * 3 if per_ray else [full(head[0])]) + [ray_spec] * 4 + [full(x) for x in tables]
  params = None
  if not interpret:
    from jax.experimental.pallas import triton as plgpu  # pylint: disable=import-outside-toplevel

    warps = max(1, min(4, block // 32)) if num_warps is None else int(num_warps)
    params = plgpu.CompilerParams(num_warps=warps, num_stages=1)
  kernel = functools.partial(_kernel, m=m, p=p, block=block, per_ray_origin=per_ray, tiles_per_origin=n // groups)
  t, idx = pl.pallas_call(
      kernel,
      out_shape=(jax.ShapeDtypeStruct((n * block,), f32), jax.ShapeDtypeStruct((n * block,), jnp.int32)),
      grid=(n,),
      in_specs=in_specs,
      out_specs=(ray_spec, ray_spec),
      interpret=interpret,
      compiler_params=params,
  )(*head, *ray_in, tmax, *tables)
  return t.reshape(n, block)[:, :t_rays], idx.reshape(n, block)[:, :t_rays]
