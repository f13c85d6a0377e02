"""Frontier point projection (FPP, MS-MEM Eq. 12): the belief's front surface as a fixed-size point cloud.

Rays from the viewpoints are cast through E[Φ^O]; the first voxel with expected occupancy ≥ ``threshold``
along each ray is a front-surface voxel (what a camera on that side would see of the believed scene) —
**if it has been observed**: a voxel whose occupancy uncertainty 2/(α+β) is at least ``max_uncertainty``
(1 at the Beta(1, 1) prior, whose E = 0.5 would otherwise pass a 0.5 threshold) stops the ray but is not
surface, because Eq. 12 projects the belief's *observed* frontier, not the prior. With a ``shelf``, voxels
touching one of its boards (the floor, walls and ceiling that the depth returns of the boards mark
occupied inside the grid) are not surface either: they are not graspable contacts.
The distinct surface voxels are subsampled uniformly at random to a static ``n_points`` (padded, with a
validity mask) so the point network compiles once. Normals come from the occupancy gradient (central
differences), pointing from occupied towards free space.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax.belief import Belief, expected_occupancy, occupancy_uncertainty
from msmem_jax.geometry.camera import ViewPool
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.geometry.raycast import Segment, march


@struct.dataclass
class SurfacePoints:
  """A padded point cloud. ``points``/``normals`` ``(N, 3)``, ``voxel`` ``(N,)`` flat index, ``valid`` ``(N,)``."""

  points: jax.Array
  normals: jax.Array
  voxel: jax.Array
  valid: jax.Array


class _FirstHit(struct.PyTreeNode):
  flat: jax.Array
  found: jax.Array


def board_voxels(grid: GridSpec, shelf) -> np.ndarray:
  """``grid.shape`` bool (numpy): voxels whose cube touches or overlaps a board of ``shelf`` (`ShelfSpec.boxes`)."""
  lo, hi = (np.asarray(v, np.float64) for v in shelf.boxes())
  c = grid.voxel_centers_numpy()[..., None, :]  # (nx, ny, nz, 1, 3)
  h = 0.5 * grid.voxel_size + 1e-6
  return np.any(np.all((c + h >= lo) & (c - h <= hi), -1), -1)


def surface_voxels(occ_prob, pool: ViewPool, grid: GridSpec, threshold: float = 0.5, views=None,
                   near: float = 0.07, far: float = 1.5, observed=None):
  """``(nx, ny, nz)`` bool: voxels that are the first with p ≥ ``threshold`` along some ray of ``pool``.

  ``views`` optionally restricts to a subset of view indices (static sequence). ``observed`` (optional
  ``grid.shape`` bool): only those count as surface; the others still stop their rays.
  """
  p = jnp.asarray(occ_prob, jnp.float32).reshape(-1)
  if views is not None:
    pool = pool.subset(views)
  o = pool.origins.reshape(-1, 3)
  d = pool.directions.reshape(-1, 3)
  f = pool.depth_factor.reshape(-1)
  r = o.shape[0]

  def step(s: _FirstHit, seg: Segment):
    hit = seg.inside & ~s.found & (jnp.take(p, seg.flat) >= threshold)
    return _FirstHit(jnp.where(hit, seg.flat, s.flat), s.found | hit)

  out = march(o, d, grid, step, _FirstHit(jnp.zeros((r,), jnp.int32), jnp.zeros((r,), bool)), t_min=near / f,
              t_max=far / f, alive_fn=lambda s: ~s.found)
  n = grid.num_voxels
  found = out.found
  if observed is not None:
    found = found & jnp.take(jnp.asarray(observed, bool).reshape(-1), out.flat)
  mask = jnp.zeros((n,), bool).at[jnp.where(found, out.flat, n)].set(True, mode="drop")
  return mask.reshape(grid.shape)


def occupancy_normals(occ_prob, grid: GridSpec):
  """Unit normals ``(nx, ny, nz, 3)`` = −∇p / ‖∇p‖ (zero where the gradient vanishes)."""
  p = jnp.asarray(occ_prob, jnp.float32)
  g = jnp.stack(jnp.gradient(p), axis=-1) / grid.voxel_size
  norm = jnp.linalg.norm(g, axis=-1, keepdims=True)
  return jnp.where(norm > 1e-6, -g / jnp.maximum(norm, 1e-6), 0.0)


def frontier_point_projection(belief: Belief, pool: ViewPool, grid: GridSpec, key, n_points: int = 10_000,
                              threshold: float = 0.5, views=None, near: float = 0.07,
                              far: float = 1.5, max_uncertainty: float | None = 0.9, shelf=None) -> SurfacePoints:
  """FPP (Eq. 12): up to ``n_points`` front-surface points of E[Φ^O] as seen from ``pool``'s views.

  Args:
    belief: the `Belief`.
    pool: viewpoints whose rays define "the front" (e.g. the 300-view pool at a coarse stride).
    grid: the belief's grid.
    key: PRNG key for the subsampling.
    n_points: static output size (MS-MEM: 1e4).
    threshold: expected occupancy that counts as surface.
    views: optional subset of view indices.
    near, far: optical-depth range of the rays.
    max_uncertainty: voxels with 2/(α+β) ≥ this are unobserved and never surface (None: every voxel counts, the prior too).
    shelf: optional `ShelfSpec` (static): voxels touching its boards are never surface.

  Returns:
    `SurfacePoints` at voxel centres, uniformly subsampled when there are more surface voxels than
    ``n_points`` and padded (``valid == False``) when there are fewer.
  """
  if max_uncertainty is not None and not 0.0 < float(max_uncertainty) <= 1.0:
    raise ValueError(f"max_uncertainty must lie in (0, 1] or be None, got {max_uncertainty!r}")
  prob = expected_occupancy(belief)
  observed = None if max_uncertainty is None else occupancy_uncertainty(belief) < max_uncertainty
  if shelf is not None:
    boards = ~jnp.asarray(board_voxels(grid, shelf))
    observed = boards if observed is None else observed & boards
  mask = surface_voxels(prob, pool, grid, threshold, views, near, far, observed).reshape(-1)
  n = grid.num_voxels
  k = min(int(n_points), n)
  prio = jnp.where(mask, jax.random.uniform(key, (n,), minval=0.5, maxval=1.0), 0.0)
  top, idx = jax.lax.top_k(prio, k)
  valid = top > 0
  nx, ny, nz = grid.shape
  ijk = jnp.stack([idx // (ny * nz), (idx // nz) % ny, idx % nz], axis=-1)
  pts = grid.index_to_world(ijk)
  normals = occupancy_normals(prob, grid).reshape(-1, 3)[idx]
  if k < n_points:  # a tiny grid: pad to the requested static size
    pad = n_points - k
    pts, normals = (jnp.concatenate([x, jnp.zeros((pad, 3), x.dtype)]) for x in (pts, normals))
    idx = jnp.concatenate([idx, jnp.zeros((pad,), idx.dtype)])
    valid = jnp.concatenate([valid, jnp.zeros((pad,), bool)])
  return SurfacePoints(jnp.where(valid[:, None], pts, 0.0), normals, idx.astype(jnp.int32), valid)
