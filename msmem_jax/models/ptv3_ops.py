r"""The geometric operators of Point Transformer V3 (Wu et al., CVPR 2024) with static shapes, in JAX.

FE-vMF's backbone (issue 16) is a PTv3 over the belief's surface points. Its network layers need four
operators on a padded point set (``N`` points, a ``valid`` mask, integer grid coordinates ``(N, 3)``), all pure,
jittable and vmappable over a batch:

* **Serialisation** (`morton_code`, `hilbert_code`, `serialize`). A space-filling-curve code per point; sorting
  by it puts nearby points next to each other. PTv3 uses four orders: z-order (Morton: bit i of x, y, z goes
  to code bits 3i + 2, 3i + 1, 3i), the Hilbert curve (Skilling's 2004 transpose algorithm: undo the excess
  work, Gray-encode, interleave with axis 0 the most significant), and both with x and y swapped
  ("-trans"). For both curves ``code >> 3`` is the code of the parent cell ``grid >> 1`` one level up, so a
  sequence sorted by a fine code is grouped by parent cell (pooling uses that). Codes are int32, so the depth
  (bits per axis) is at most 10; invalid points get `INVALID_CODE` and sort last.
* **Submanifold sparse convolution** (`neighbour_table`, `sparse_conv`). PTv3's xCPE and stem: a 3-D
  convolution evaluated only at the active voxels, over active neighbours only. The neighbour table is built
  once per resolution by hashing voxels to linear keys, sorting them and looking every kernel offset up with
  `jnp.searchsorted` (a miss, or an invalid point, points at a zero row). The convolution is a gather
  ``(N, K³, C)`` and one contraction with the kernel ``(K³, C, C')``.
* **Grid pooling** (`grid_pool`, `pool_features`). PTv3's SerializedPooling with stride 2: points whose cells
  share a parent cell (``grid >> 1``) become one point of the coarser level, with the features' segment max
  (or mean) and the mean coordinate; ``cluster`` maps every point to its parent, which unpooling gathers
  back. The coarse level has a static ``capacity`` (default ``N``: always enough); parents past it are
  dropped and reported by ``overflow``.
* **Serialised patch attention** (`patch_attention`). Points in one serialisation order are cut into patches
  of ``patch_size`` consecutive points; attention runs inside each patch (`jax.nn.dot_product_attention`
  with a mask: padding slots and invalid points are never attended to), and the output returns to the
  input order.

Each is checked against an independent reference in ``tests/test_models_ptv3_ops.py``: Morton against a
string interleave, Hilbert by its defining properties on a full cube (a bijection whose consecutive cells are
face neighbours, and the parent property), the sparse convolution against a dense ``lax.conv`` on the same
voxels, and the attention against a per-patch numpy loop.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["INVALID_CODE", "MAX_DEPTH", "ORDERS", "GridPool", "grid_pool", "hilbert_code", "morton_code",
           "neighbour_offsets", "neighbour_table", "patch_attention", "pool_features", "serialize", "sparse_conv"]

#: Bits per axis that fit an int32 code (3 · 10 = 30 bits).
MAX_DEPTH = 10
#: The code of an invalid point: larger than every real code, so invalid points sort last.
INVALID_CODE = np.iinfo(np.int32).max
#: PTv3's four serialisation orders.
ORDERS = ("z", "z-trans", "hilbert", "hilbert-trans")


def _check_depth(depth: int) -> int:
  depth = int(depth)
  if not 1 <= depth <= MAX_DEPTH:
    raise ValueError(f"depth must lie in [1, {MAX_DEPTH}] (int32 codes), got {depth}")
  return depth


def morton_code(grid_coord, depth: int):
  """Z-order codes ``(N,)`` int32 of non-negative grid coordinates ``(N, 3)`` < 2^depth (x the most significant
  bit of every triplet)."""
  depth = _check_depth(depth)
  g = jnp.asarray(grid_coord, jnp.int32)
  code = jnp.zeros(g.shape[:-1], jnp.int32)
  for i in range(depth):
    for axis, shift in ((0, 2), (1, 1), (2, 0)):
      code = code | (((g[..., axis] >> i) & 1) << (3 * i + shift))
  return code


def hilbert_code(grid_coord, depth: int):
  """Hilbert-curve codes ``(N,)`` int32 of non-negative grid coordinates ``(N, 3)`` < 2^depth.

  Skilling's "axes to transpose" (J. Skilling, Programming the Hilbert curve, AIP Conf. Proc. 707, 2004):
  from the top bit down, where axis i's bit is set the low bits of axis 0 are inverted, else the low bits of
  axes 0 and i are exchanged; then the Gray encoding; the transposed bits are interleaved with axis 0 the most
  significant.
  """
  depth = _check_depth(depth)
  g = jnp.asarray(grid_coord, jnp.int32)
  x = [g[..., 0], g[..., 1], g[..., 2]]
  q = 1 << (depth - 1)
  while q > 1:
    p = q - 1
    for i in range(3):
      bit = (x[i] & q) != 0
      if i == 0:
        x[0] = jnp.where(bit, x[0] ^ p, x[0])
      else:
        t = (x[0] ^ x[i]) & p
        x[0] = jnp.where(bit, x[0] ^ p, x[0] ^ t)
        x[i] = jnp.where(bit, x[i], x[i] ^ t)
    q >>= 1
  for i in (1, 2):  # Gray encode
    x[i] = x[i] ^ x[i - 1]
  t = jnp.zeros_like(x[0])
  q = 1 << (depth - 1)
  while q > 1:
    t = jnp.where((x[2] & q) != 0, t ^ (q - 1), t)
    q >>= 1
  x = [v ^ t for v in x]
  code = jnp.zeros_like(x[0])
  for j in range(depth - 1, -1, -1):
    for i in range(3):
      code = (code << 1) | ((x[i] >> j) & 1)
  return code


def _code(grid_coord, depth: int, order: str):
  g = jnp.asarray(grid_coord, jnp.int32)
  if order.endswith("-trans"):
    g = g[..., jnp.array([1, 0, 2])]
  curve = order.removesuffix("-trans")
  if curve == "z":
    return morton_code(g, depth)
  if curve == "hilbert":
    return hilbert_code(g, depth)
  raise ValueError(f"unknown serialisation order {order!r}; choose from {ORDERS}")


def serialize(grid_coord, valid, depth: int, orders=ORDERS):
  """Codes, sorting orders and their inverses for each serialisation order.

  Args:
    grid_coord: ``(N, 3)`` non-negative integer grid coordinates, each below ``2**depth``.
    valid: ``(N,)`` bool; invalid points get `INVALID_CODE` and come last in every order.
    depth: bits per axis (≤ `MAX_DEPTH`).
    orders: names from `ORDERS` (static).

  Returns:
    ``(codes, order, inverse)``, each ``(len(orders), N)`` int32: ``order[o]`` lists the point indices in
    serialised order (ties broken by index), ``inverse[o][i]`` is point i's position in it.
  """
  for o in orders:
    if o not in ORDERS:
      raise ValueError(f"unknown serialisation order {o!r}; choose from {ORDERS}")
  valid = jnp.asarray(valid, bool)
  codes = jnp.stack([jnp.where(valid, _code(grid_coord, depth, o), INVALID_CODE) for o in orders])
  order = jnp.argsort(codes, axis=-1, stable=True).astype(jnp.int32)
  n = codes.shape[-1]
  inverse = jnp.zeros_like(order).at[jnp.arange(len(orders))[:, None], order].set(jnp.arange(n, dtype=jnp.int32))
  return codes, order, inverse


# ------------------------------------------------------------------------------------- sparse conv
def neighbour_offsets(kernel: int) -> np.ndarray:
  """``(kernel³, 3)`` int32 offsets of a cubic kernel (odd size), in C order: the last axis varies fastest."""
  if kernel < 1 or kernel % 2 == 0:
    raise ValueError(f"kernel must be a positive odd size, got {kernel}")
  r = kernel // 2
  return np.array(list(itertools.product(range(-r, r + 1), repeat=3)), np.int32)


def neighbour_table(grid_coord, valid, depth: int, kernel: int = 3):
  """For every point and kernel offset, the index of the active point at ``grid_coord + offset``.

  Args:
    grid_coord: ``(N, 3)`` non-negative integer grid coordinates below ``2**depth``; one point per voxel (two
      valid points on one voxel: the lookup finds one of them).
    valid: ``(N,)`` bool.
    depth: bits per axis (≤ `MAX_DEPTH`).
    kernel: odd kernel size (PTv3: 3 for xCPE, 5 for the stem).

  Returns:
    ``(N, kernel³)`` int32: a neighbour's index, or ``N`` (the zero row `sparse_conv` appends) where that voxel
    holds no valid point or the point itself is invalid. Offsets in `neighbour_offsets` order.
  """
  depth = _check_depth(depth)
  side = 1 << depth
  g = jnp.asarray(grid_coord, jnp.int32)
  valid = jnp.asarray(valid, bool)
  n = g.shape[0]

  def key(c):
    return (c[..., 0] * side + c[..., 1]) * side + c[..., 2]

  keys = jnp.where(valid, key(g), INVALID_CODE)
  perm = jnp.argsort(keys, stable=True).astype(jnp.int32)
  sorted_keys = keys[perm]
  off = jnp.asarray(neighbour_offsets(kernel))
  nb = g[:, None, :] + off[None]  # (N, K³, 3)
  inside = jnp.all((nb >= 0) & (nb < side), -1)
  want = jnp.where(inside, key(nb), INVALID_CODE)
  pos = jnp.clip(jnp.searchsorted(sorted_keys, want), 0, n - 1)
  hit = inside & (sorted_keys[pos] == want) & valid[:, None]
  return jnp.where(hit, perm[pos], n).astype(jnp.int32)


def sparse_conv(features, table, weight, bias=None):
  """Submanifold convolution: ``out[i] = Σ_k weight[k]ᵀ features[table[i, k]] (+ bias)``.

  Args:
    features: ``(N, C)``.
    table: ``(N, K³)`` from `neighbour_table` (index ``N`` = no neighbour: contributes zero).
    weight: ``(K³, C, C')`` in `neighbour_offsets` order; bias: optional ``(C',)``.

  Returns:
    ``(N, C')``. Rows of invalid points hold only the bias; callers mask them.
  """
  f = jnp.concatenate([features, jnp.zeros((1,) + features.shape[1:], features.dtype)])
  out = jnp.einsum("nkc,kcd->nd", f[table], weight)
  return out if bias is None else out + bias


# ------------------------------------------------------------------------------------- pooling
class GridPool(NamedTuple):
  """One stride-2 pooling of a padded point set (`grid_pool`).

  Attributes:
    grid_coord: ``(M, 3)`` int32 parent cells (``grid >> 1``), in increasing order of their linear key.
    valid: ``(M,)`` bool: the parent holds at least one valid point.
    cluster: ``(N,)`` int32: each point's parent row (``M`` for invalid points and dropped parents).
    overflow: ``()`` bool: more parents than ``M``; the last ones (by key) were dropped.
  """

  grid_coord: jax.Array
  valid: jax.Array
  cluster: jax.Array
  overflow: jax.Array


def grid_pool(grid_coord, valid, depth: int, capacity: int | None = None) -> GridPool:
  """Group the valid points by parent cell ``grid >> 1`` (module docstring); ``capacity`` = M (default N)."""
  depth = _check_depth(depth)
  g = jnp.asarray(grid_coord, jnp.int32)
  valid = jnp.asarray(valid, bool)
  n = g.shape[0]
  m = n if capacity is None else int(capacity)
  if m < 1:
    raise ValueError(f"capacity must be positive, got {capacity}")
  side = 1 << depth
  parent = g >> 1
  key = jnp.where(valid, (parent[:, 0] * side + parent[:, 1]) * side + parent[:, 2], INVALID_CODE)
  perm = jnp.argsort(key, stable=True)
  sk = key[perm]
  new = jnp.concatenate([jnp.ones((1,), bool), sk[1:] != sk[:-1]]) & (sk != INVALID_CODE)
  seg = jnp.cumsum(new) - 1  # parent row of each sorted point
  count = jnp.sum(new)
  keep = (sk != INVALID_CODE) & (seg < m)
  cluster = jnp.full((n,), m, jnp.int32).at[perm].set(jnp.where(keep, seg, m).astype(jnp.int32))
  rows = jnp.where(new & keep, seg, m)
  coarse = jnp.zeros((m + 1, 3), jnp.int32).at[rows].set(parent[perm])[:m]
  return GridPool(coarse, jnp.arange(m) < count, cluster, count > m)


def pool_features(features, pool: GridPool, reduce: str = "max"):
  """``(M, C)`` per parent: the ``"max"`` or ``"mean"`` of its points' features (zero rows for empty parents)."""
  m = pool.valid.shape[0]
  if reduce == "max":
    out = jax.ops.segment_max(features, pool.cluster, num_segments=m + 1)[:m]
  elif reduce == "mean":
    total = jax.ops.segment_sum(features, pool.cluster, num_segments=m + 1)[:m]
    count = jax.ops.segment_sum(jnp.ones(features.shape[:1], features.dtype), pool.cluster, num_segments=m + 1)[:m]
    out = total / jnp.maximum(count, 1.0)[:, None]
  else:
    raise ValueError(f"reduce must be 'max' or 'mean', got {reduce!r}")
  return jnp.where(pool.valid[:, None], out, 0.0)


# ------------------------------------------------------------------------------------- attention
def patch_attention(q, k, v, order, valid, patch_size: int):
  """Attention inside patches of ``patch_size`` consecutive points of one serialisation order.

  Args:
    q, k, v: ``(N, H, D)`` queries, keys and values of the points (input order).
    order: ``(N,)`` the serialised order (`serialize`: valid points first).
    valid: ``(N,)`` bool; invalid points are never attended to and their outputs are zero.
    patch_size: points per patch (static); the sequence is padded to a multiple of it with masked slots.

  Returns:
    ``(N, H, D)`` in the input order.
  """
  n, h, d = q.shape
  size = int(patch_size)
  if size < 1:
    raise ValueError(f"patch_size must be positive, got {patch_size}")
  n_pad = -(-n // size) * size
  idx = jnp.concatenate([order, jnp.zeros((n_pad - n,), order.dtype)])
  real = jnp.concatenate([jnp.asarray(valid, bool)[order], jnp.zeros((n_pad - n,), bool)])

  def patches(x):
    return x[idx].reshape(n_pad // size, size, h, d)

  mask = real.reshape(-1, size)
  mask = mask[:, None, :, None] & mask[:, None, None, :]  # (P, 1, K, K): query and key both real
  out = jax.nn.dot_product_attention(patches(q), patches(k), patches(v), mask=mask)
  out = jnp.where(real.reshape(-1, size)[..., None, None], out, 0.0).reshape(n_pad, h, d)
  back = jnp.zeros((n, h, d), out.dtype).at[idx[:n]].set(out[:n])
  return back
