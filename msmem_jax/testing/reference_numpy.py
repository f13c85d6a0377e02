"""Independent numpy references (float64) for tests and benchmarks.

Nothing here shares code with the JAX implementations it checks:

* `brute_force_traversal` finds a ray's voxels by sorting *all* plane crossings and classifying each
  segment by its midpoint (no DDA stepping).
* `brute_force_view_gain` is the occlusion-aware IG evaluated on those segments, ray by ray.
* `mem_style_view_gains` is MEM's algorithm (fixed 2 mm depth samples, consecutive-duplicate removal,
  opacity thresholds, exclusive cumulative product), vectorised over the rays of a view, as the speed
  reference for the benchmarks.
"""

from __future__ import annotations

import numpy as np


def slab_interval(origin, direction, lower, upper, t_min=0.0, t_max=np.inf):
  origin = np.asarray(origin, np.float64)
  direction = np.asarray(direction, np.float64)
  with np.errstate(divide="ignore", invalid="ignore"):
    ta = (np.asarray(lower) - origin) / direction
    tb = (np.asarray(upper) - origin) / direction
  ta = np.where(direction == 0, np.where((origin >= lower) & (origin <= upper), -np.inf, np.inf), ta)
  tb = np.where(direction == 0, np.where((origin >= lower) & (origin <= upper), np.inf, -np.inf), tb)
  t0 = max(np.max(np.minimum(ta, tb)), t_min)
  t1 = min(np.min(np.maximum(ta, tb)), t_max)
  return t0, t1


def brute_force_traversal(origin, direction, lower, voxel_size, shape, t_min=0.0, t_max=np.inf):
  """Voxels (in order) and their ``[t_in, t_out]`` for one ray, by sorting all plane crossings.

  Returns:
    ``(index (n, 3) int, t_in (n,), t_out (n,))``.
  """
  origin = np.asarray(origin, np.float64)
  direction = np.asarray(direction, np.float64)
  lower = np.asarray(lower, np.float64)
  shape = np.asarray(shape)
  upper = lower + voxel_size * shape
  t0, t1 = slab_interval(origin, direction, lower, upper, t_min, t_max)
  if not t0 < t1:
    return np.zeros((0, 3), int), np.zeros(0), np.zeros(0)
  ts = [np.array([t0, t1])]
  for a in range(3):
    if direction[a] == 0:
      continue
    planes = lower[a] + voxel_size * np.arange(shape[a] + 1)
    t = (planes - origin[a]) / direction[a]
    ts.append(t[(t > t0) & (t < t1)])
  t = np.unique(np.concatenate(ts))
  mids = 0.5 * (t[:-1] + t[1:])
  pts = origin + mids[:, None] * direction
  idx = np.floor((pts - lower) / voxel_size).astype(int)
  idx = np.clip(idx, 0, shape - 1)
  return idx, t[:-1], t[1:]


def threshold_probs(p, opaque=0.95, transparent=0.05, clip=0.0):
  """MEM's thresholds; MEM also clips to [1e-7, 1 − 1e-7] (``clip``), the library does not."""
  p = np.asarray(p, np.float64)
  p = np.where(p >= opaque, 1.0, np.where(p <= transparent, 0.0, p))
  return np.clip(p, clip, 1 - clip)


def bernoulli_entropy(p):
  """Bernoulli entropy in nats with 0·ln 0 = 0."""
  p = np.asarray(p, np.float64)
  with np.errstate(divide="ignore", invalid="ignore"):
    h = -(p * np.log(p) + (1 - p) * np.log1p(-p))
  return np.where((p <= 0) | (p >= 1), 0.0, h)


def brute_force_view_gain(prob, origins, directions, lower, voxel_size, t_min, t_max,
                          opaque=0.95, transparent=0.05, clip=0.0, entropy=None):
  """Σ_rays Σ_voxels H(p̃)·T over `brute_force_traversal` (unscaled), ray by ray.

  ``entropy`` optionally replaces the per-voxel entropy source (e.g. a zeroed frustum).
  """
  p = threshold_probs(prob, opaque, transparent, clip)
  h = bernoulli_entropy(p) if entropy is None else np.asarray(entropy, np.float64)
  shape = prob.shape
  t_min = np.broadcast_to(t_min, (len(origins),))
  t_max = np.broadcast_to(t_max, (len(origins),))
  total = 0.0
  for o, d, a, b in zip(origins, directions, t_min, t_max):
    idx, _, _ = brute_force_traversal(o, d, lower, voxel_size, shape, a, b)
    if len(idx) == 0:
      continue
    pv = p[idx[:, 0], idx[:, 1], idx[:, 2]]
    hv = h[idx[:, 0], idx[:, 1], idx[:, 2]]
    trans = np.concatenate([[1.0], np.cumprod(1 - pv)[:-1]])
    total += float(np.sum(hv * trans))
  return total


def mem_style_view_gains(prob, origins, directions, depth_factor, lower, voxel_size, near=0.12, far=0.962,
                         step=0.002, opaque=0.95, transparent=0.05, clip=1e-7, dtype=np.float32):
  """MEM's IG per view (unscaled): fixed depth samples, duplicate removal, thresholds, cumprod.

  Vectorised over the rays of each view; views in a Python loop, as MEM does. Samples sit at optical
  depths ``near, near + step, …, far``; a sample that falls in the same voxel as the previous one, or
  outside the grid, contributes nothing and does not attenuate.

  Args:
    prob: ``(nx, ny, nz)`` occupancy probabilities.
    origins, directions: ``(V, R, 3)`` with unit directions; depth_factor ``(V, R)``.

  Returns:
    ``(V,)`` gains.
  """
  prob = np.asarray(prob)
  shape = np.asarray(prob.shape)
  p = threshold_probs(prob, opaque, transparent, clip).astype(dtype)
  h = bernoulli_entropy(p).astype(dtype)
  # index 0 of the padded tables is a "nothing" voxel (p = 0, H = 0)
  p_tab = np.concatenate([[0.0], p.ravel()]).astype(dtype)
  h_tab = np.concatenate([[0.0], h.ravel()]).astype(dtype)
  depths = np.arange(near, far + 0.5 * step, step, dtype=dtype)
  lower = np.asarray(lower, dtype)
  out = np.zeros(len(origins))
  for v in range(len(origins)):
    o = origins[v].astype(dtype)
    d = (directions[v] / depth_factor[v][:, None]).astype(dtype)  # optical-depth parametrisation
    pts = o[:, None, :] + depths[None, :, None] * d[:, None, :]  # (R, S, 3)
    ijk = np.floor((pts - lower) / dtype(voxel_size)).astype(np.int32)
    inside = np.all((ijk >= 0) & (ijk < shape), axis=-1)
    flat = (ijk[..., 0] * shape[1] + ijk[..., 1]) * shape[2] + ijk[..., 2] + 1
    flat = np.where(inside, flat, 0)
    dup = np.zeros_like(inside)
    dup[:, 1:] = flat[:, 1:] == flat[:, :-1]
    flat = np.where(dup, 0, flat)
    pv = p_tab[flat]
    hv = h_tab[flat]
    trans = np.cumprod(1 - pv, axis=1)
    trans = np.concatenate([np.ones_like(trans[:, :1]), trans[:, :-1]], axis=1)
    out[v] = float(np.sum(hv * trans, dtype=np.float64))
  return out
