"""A fused GPU kernel (Pallas / Triton) for transmittance-weighted sums along rays.

The XLA marchers in `raycast` keep every ray's DDA state in device memory between loop iterations and
step all rays until the longest one is done. This kernel keeps a block of rays in registers, runs the
same DDA (`raycast.dda_init_axes`, `dda_advance`, `dda_segment` — one implementation of the traversal) in a
loop that ends as soon as *its* block is done, and gathers the per-voxel table from L2. It computes

    out[r] = Σ_k T_{r,k} · h[v_{r,k}],   T_{r,k} = Π_{j<k} q[v_{r,j}]

over the voxels v visited by ray r between ``t_min`` and ``t_max``, stopping once T < ``eps`` — the
unscaled information gain when h = H(p̃) and q = 1 − p̃. ``interpret=True`` runs it on any backend
(slowly) for testing.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from msmem_jax.geometry import raycast
from msmem_jax.geometry.grid import GridSpec


def _kernel(ox, oy, oz, dx, dy, dz, tmin, tmax, h_ref, q_ref, out_ref, *, grid: GridSpec, eps: float,
            max_steps: int, unroll: int):
  ray_o = (ox[...], oy[...], oz[...])
  ray_d = (dx[...], dy[...], dz[...])
  t_enter, t_exit = raycast.slab_axes(ray_o, ray_d, grid, tmin[...], tmax[...])
  s, step, delta = raycast.dda_init_axes(ray_o, ray_d, t_enter, grid)
  n_iter = -(-max_steps // unroll)

  def alive(s, trans):
    seg = raycast.dda_segment(s, t_exit, grid)
    return seg.inside & (trans > eps)

  def cond(c):
    it, s, trans, _ = c
    return (it < n_iter) & (jnp.max(alive(s, trans).astype(jnp.int32)) > 0)

  def body(c):
    it, s, trans, gain = c
    for _ in range(unroll):
      seg = raycast.dda_segment(s, t_exit, grid)
      act = seg.inside & (trans > eps)
      flat = jnp.where(act, seg.flat, 0)
      h = h_ref[flat]
      q = q_ref[flat]
      gain = gain + jnp.where(act, trans * h, 0.0)
      trans = jnp.where(act, trans * q, trans)
      s = raycast.dda_advance(s, step, delta)
    return it + 1, s, trans, gain

  b = t_enter.shape[0]
  init = (jnp.int32(0), s, jnp.ones((b,), jnp.float32), jnp.zeros((b,), jnp.float32))
  _, _, _, gain = jax.lax.while_loop(cond, body, init)
  out_ref[...] = gain


def ray_sums(h, q, origins, directions, t_min, t_max, grid: GridSpec, eps: float = 1e-4, block: int = 128,
             unroll: int = 4, num_warps: int = 4, interpret: bool = False, max_steps: int | None = None):
  """``out[r] = Σ_k T_k h_k`` along each ray (see module docstring), as one fused kernel.

  Args:
    h, q: ``(N,)`` per-voxel emission and transmittance tables (flat, row-major over ``grid``).
    origins, directions: ``(R, 3)``; t_min, t_max: ``(R,)`` ray-length limits.
    grid: the `GridSpec`.
    eps: rays stop once their transmittance is below ``eps``.
    block: rays per kernel instance (a power of two).
    unroll: DDA steps between termination checks.
    num_warps: Triton warps per block.
    interpret: run the kernel in the Pallas interpreter (any backend).
    max_steps: bound on voxels per ray (default `raycast.max_ray_voxels`).

  Returns:
    ``(R,)`` float32.
  """
  from jax.experimental import pallas as pl

  if block & (block - 1):
    raise ValueError(f"block must be a power of two, got {block}")
  r = origins.shape[0]
  n_blocks = -(-r // block)
  pad = n_blocks * block - r

  def prep(x):
    x = jnp.asarray(x, jnp.float32)
    return jnp.pad(x, (0, pad)) if pad else x

  cols = [prep(origins[:, a]) for a in range(3)] + [prep(directions[:, a]) for a in range(3)]
  # padded rays get an empty interval so they never enter the grid
  lo = jnp.pad(jnp.broadcast_to(jnp.asarray(t_min, jnp.float32), (r,)), (0, pad), constant_values=1.0)
  hi = jnp.pad(jnp.broadcast_to(jnp.asarray(t_max, jnp.float32), (r,)), (0, pad), constant_values=0.0)
  n = grid.num_voxels
  ray_spec = pl.BlockSpec((block,), lambda i: (i,))
  table_spec = pl.BlockSpec((n,), lambda i: (0,))
  kernel = functools.partial(_kernel, grid=grid, eps=float(eps), unroll=int(unroll),
                             max_steps=raycast.max_ray_voxels(grid) if max_steps is None else int(max_steps))
  params = None
  if not interpret:
    from jax.experimental.pallas import triton as plgpu

    params = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
  out = pl.pallas_call(
      kernel,
      out_shape=jax.ShapeDtypeStruct((n_blocks * block,), jnp.float32),
      grid=(n_blocks,),
      in_specs=[ray_spec] * 8 + [table_spec, table_spec],
      out_specs=ray_spec,
      interpret=interpret,
      compiler_params=params,
  )(*cols, lo, hi, jnp.asarray(h, jnp.float32).reshape(-1), jnp.asarray(q, jnp.float32).reshape(-1))
  return out[:r]
