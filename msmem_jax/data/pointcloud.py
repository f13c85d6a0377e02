"""Point clouds and contact labels of the FE-vMF data (`msmem_jax.data.grasp_data`).

* `voxel_downsample` / `merged_point_cloud` — back-project depth views, merge, crop to a `GridSpec`,
  keep one measured point per voxel and subsample/pad to a fixed size with a mask.
* `contact_labels` — per-point q†, a†, b†, w† from the nearest ground-truth contact (MS-MEM App. B).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from msmem_jax.geometry.grid import GridSpec

__all__ = ["contact_labels", "merged_point_cloud", "voxel_downsample"]


def voxel_downsample(points: np.ndarray, grid: GridSpec, rng: np.random.Generator) -> np.ndarray:
  """Indices of one random point per occupied voxel of ``grid`` among ``points`` inside its box.

  Points outside the grid's box are dropped. The result is in random order.
  """
  points = np.asarray(points, np.float64)
  if len(points) == 0:
    return np.zeros((0,), np.int64)
  rel = (points - grid.lower) / grid.voxel_size
  ijk = np.floor(rel).astype(np.int64)
  shape = np.asarray(grid.shape)
  # points exactly on the grid's upper faces (e.g. a board face) belong to the last voxel
  on_hi = (ijk == shape) & (np.abs(rel - shape) < 1e-6)
  ijk = np.where(on_hi, shape - 1, ijk)
  inside = np.all((ijk >= 0) & (ijk < shape), axis=1)
  idx = np.flatnonzero(inside)
  perm = idx[rng.permutation(len(idx))]
  flat = (ijk[perm, 0] * shape[1] + ijk[perm, 1]) * shape[2] + ijk[perm, 2]
  _, first = np.unique(flat, return_index=True)
  return perm[np.sort(first)]


def merged_point_cloud(depth, classes, origins, directions, factors, grid: GridSpec, num_points: int,
                       rng: np.random.Generator):
  """Back-project views, merge, crop to ``grid``, voxel-downsample and pad to ``num_points``.

  Args:
    depth: ``(V, R)`` optical depth (NaN: no return); classes: ``(V, R)`` class ids.
    origins: ``(V, 3)`` camera centres; directions: ``(V, R, 3)`` unit rays; factors: ``(V, R)``
      depth factors (ray length = depth / factor).
    grid: crop box and downsampling voxels.
    num_points: output size ``N``.
    rng: randomness of the voxel representative and the subsample.

  Returns:
    ``(points (N, 3) float32, mask (N,) bool, point_class (N,) int16, raw (P, 3), raw_class (P,))`` — the
    padded cloud and all back-projected returns inside the grid (before downsampling).
  """
  depth = np.asarray(depth, np.float64)
  ok = np.isfinite(depth)
  t = np.where(ok, depth / np.asarray(factors, np.float64), 0.0)
  pts = np.asarray(origins, np.float64)[:, None, :] + t[..., None] * np.asarray(directions, np.float64)
  pts, cls = pts[ok].astype(np.float32).astype(np.float64), np.asarray(classes)[ok]  # voxels of the stored values
  keep = voxel_downsample(pts, grid, rng)
  if len(keep) > num_points:
    keep = keep[np.sort(rng.choice(len(keep), num_points, replace=False))]
  n = len(keep)
  out = np.zeros((num_points, 3), np.float32)
  mask = np.zeros((num_points,), bool)
  pcls = np.full((num_points,), -1, np.int16)
  out[:n], mask[:n], pcls[:n] = pts[keep], True, cls[keep]
  lo, hi = grid.lower - 1e-6, grid.upper + 1e-6
  inside = np.all((pts >= lo) & (pts <= hi), axis=1)
  return out, mask, pcls, pts[inside], cls[inside]


# ------------------------------------------------------------------------------------- labels
def contact_labels(points, mask, contact1, contact2, baseline, approach, width, gt_mask, radius: float):
  """Per-point q†, a†, b†, w† from the nearest GT contact (both fingers of every GT grasp).

  Args:
    points: ``(N, 3)``; mask: ``(N,)`` real points.
    contact1, contact2, baseline, approach: ``(M, 3)``; width: ``(M,)``; gt_mask: ``(M,)`` real grasps.
    radius: a point is positive when its nearest contact lies within this distance (metres).

  Returns:
    dict with ``q (N,) bool``, ``approach``, ``baseline (N, 3)``, ``width (N,)``, ``contact_index (N,)``
    (``2·grasp + finger``, −1 where none) and ``contact_distance (N,)`` (inf where none). Contact
    ``2g`` is ``contact1[g]`` with baseline ``b``, ``2g + 1`` is ``contact2[g]`` with ``−b``.
  """
  points = np.asarray(points, np.float64)
  n = len(points)
  c = np.stack([contact1, contact2], axis=1).reshape(-1, 3).astype(np.float64)  # (2M, 3)
  b = np.stack([baseline, -np.asarray(baseline)], axis=1).reshape(-1, 3)
  a = np.repeat(np.asarray(approach), 2, axis=0)
  w = np.repeat(np.asarray(width), 2)
  cvalid = np.repeat(np.asarray(gt_mask, bool), 2)
  idx = np.full(n, -1, np.int64)
  dist = np.full(n, np.inf)
  real = np.flatnonzero(mask)
  live = np.flatnonzero(cvalid)
  if len(live) and len(real):
    d, j = cKDTree(c[live]).query(points[real], k=1)
    idx[real], dist[real] = live[j], d
  q = dist <= radius
  sel = np.where(q, idx, 0)
  out = dict(q=q, approach=np.where(q[:, None], a[sel], 0.0).astype(np.float32),
             baseline=np.where(q[:, None], b[sel], 0.0).astype(np.float32),
             width=np.where(q, w[sel], 0.0).astype(np.float32), contact_index=idx.astype(np.int32),
             contact_distance=dist.astype(np.float32))
  return out
