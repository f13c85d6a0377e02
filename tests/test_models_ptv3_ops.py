"""PTv3's geometric operators (`msmem_jax.models.ptv3_ops`) against independent references: Morton codes against a
string interleave of the bits, Hilbert codes by the curve's defining properties on full cubes, serialisation
round trips, the submanifold sparse convolution against a dense `lax.conv` on the same voxels, and serialised
patch attention against a per-patch numpy softmax loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax.models import ptv3_ops as O


def _cube(depth):
  s = 1 << depth
  return np.stack(np.meshgrid(np.arange(s), np.arange(s), np.arange(s), indexing="ij"), -1).reshape(-1, 3)


def test_morton_matches_a_string_interleave():
  rng = np.random.default_rng(0)
  depth = 10
  g = rng.integers(0, 1 << depth, (500, 3))
  got = np.asarray(O.morton_code(g, depth))
  for (x, y, z), c in zip(g, got):
    bits = [format(v, f"0{depth}b") for v in (x, y, z)]
    want = int("".join(bits[0][i] + bits[1][i] + bits[2][i] for i in range(depth)), 2)
    assert c == want


@pytest.mark.parametrize("curve", ["z", "hilbert"])
@pytest.mark.parametrize("depth", [1, 2, 3, 4])
def test_curves_are_bijections_with_the_parent_property(curve, depth):
  """On a full 2^d cube both codes are a permutation of 0 … 8^d − 1, and code >> 3 is the parent cell's code;
  the Hilbert curve moves between face neighbours at every step (the z-order curve does not)."""
  g = _cube(depth)
  fn = O.morton_code if curve == "z" else O.hilbert_code
  code = np.asarray(fn(g, depth))
  assert sorted(code.tolist()) == list(range(8 ** depth))
  if depth > 1:
    np.testing.assert_array_equal(code >> 3, np.asarray(fn(g >> 1, depth - 1)))
  path = g[np.argsort(code)]
  steps = np.abs(np.diff(path, axis=0)).sum(1)
  if curve == "hilbert":
    assert np.all(steps == 1)
  else:
    assert steps.max() > 1


def test_serialize_orders_and_inverses():
  rng = np.random.default_rng(1)
  g = rng.integers(0, 64, (300, 3))
  valid = rng.random(300) < 0.8
  codes, order, inverse = (np.asarray(x) for x in O.serialize(g, valid, 6))
  assert codes.shape == order.shape == inverse.shape == (4, 300)
  for o in range(4):
    np.testing.assert_array_equal(order[o][inverse[o]], np.arange(300))  # a permutation and its inverse
    assert np.all(np.diff(codes[o][order[o]]) >= 0)
    assert np.all(valid[order[o][:valid.sum()]]) and not np.any(valid[order[o][valid.sum():]])
  # the transposed orders are the plain ones with x and y swapped
  sw = g[:, [1, 0, 2]]
  np.testing.assert_array_equal(codes[1][valid], np.asarray(O.morton_code(sw, 6))[valid])
  np.testing.assert_array_equal(codes[3][valid], np.asarray(O.hilbert_code(sw, 6))[valid])
  with pytest.raises(ValueError, match="order"):
    O.serialize(g, valid, 6, orders=("spiral",))
  with pytest.raises(ValueError, match="depth"):
    O.morton_code(g, 11)


@pytest.mark.parametrize("kernel", [3, 5])
def test_sparse_conv_matches_a_dense_conv_on_the_active_voxels(kernel):
  rng = np.random.default_rng(2)
  depth, s, c_in, c_out = 4, 16, 3, 5
  cells = rng.choice(s ** 3, 180, replace=False)
  g = np.stack(np.unravel_index(cells, (s, s, s)), -1).astype(np.int32)
  valid = rng.random(len(g)) < 0.9
  feat = rng.normal(size=(len(g), c_in)).astype(np.float32)
  w = rng.normal(size=(kernel ** 3, c_in, c_out)).astype(np.float32)
  bias = rng.normal(size=(c_out,)).astype(np.float32)
  table = O.neighbour_table(g, valid, depth, kernel)
  got = np.asarray(jax.jit(O.sparse_conv)(jnp.asarray(feat), table, jnp.asarray(w), jnp.asarray(bias)))
  # dense reference: the valid points' features on a zero grid, a 'SAME' correlation, read at the active voxels
  dense = np.zeros((1, s, s, s, c_in), np.float32)
  dense[0, g[valid, 0], g[valid, 1], g[valid, 2]] = feat[valid]
  kern = w.reshape(kernel, kernel, kernel, c_in, c_out)  # offsets in C order = the kernel's spatial layout
  out = jax.lax.conv_general_dilated(jnp.asarray(dense), jnp.asarray(kern), (1, 1, 1), "SAME",
                                     dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
  want = np.asarray(out)[0, g[:, 0], g[:, 1], g[:, 2]] + bias
  np.testing.assert_allclose(got[valid], want[valid], rtol=2e-5, atol=2e-5)
  np.testing.assert_allclose(got[~valid], np.broadcast_to(bias, got[~valid].shape), atol=1e-6)
  tab = np.asarray(table)
  assert np.all(tab[~valid] == len(g)) and np.all(tab[valid, kernel ** 3 // 2] == np.flatnonzero(valid))


def test_patch_attention_matches_a_per_patch_loop():
  rng = np.random.default_rng(3)
  n, h, d, size = 45, 2, 4, 8
  g = rng.integers(0, 32, (n, 3))
  valid = rng.random(n) < 0.85
  _, order, _ = O.serialize(g, valid, 5, orders=("hilbert",))
  order = np.asarray(order[0])
  q, k, v = (rng.normal(size=(n, h, d)).astype(np.float32) for _ in range(3))
  got = np.asarray(jax.jit(O.patch_attention, static_argnames="patch_size")(q, k, v, order, valid, patch_size=size))
  want = np.zeros_like(q)
  seq = order[valid[order]]  # the valid points in serialised order
  for start in range(0, n, size):
    members = [i for i in order[start:start + size] if valid[i]]
    for i in members:
      logits = np.stack([q[i, hh] @ k[members, hh].T for hh in range(h)]) / np.sqrt(d)  # (h, m)
      p = np.exp(logits - logits.max(-1, keepdims=True))
      p /= p.sum(-1, keepdims=True)
      want[i] = np.einsum("hm,mhd->hd", p, v[members])
  assert len(seq) == valid.sum()
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  assert np.all(got[~valid] == 0)


def test_grid_pool_matches_a_dictionary_grouping():
  rng = np.random.default_rng(4)
  n, depth = 400, 5
  g = rng.integers(0, 1 << depth, (n, 3)).astype(np.int32)
  valid = rng.random(n) < 0.9
  feat = rng.normal(size=(n, 6)).astype(np.float32)
  pool = O.grid_pool(g, valid, depth)
  groups = {}
  for i in np.flatnonzero(valid):
    groups.setdefault(tuple(g[i] >> 1), []).append(i)
  m = len(groups)
  pv, pc, cl = (np.asarray(x) for x in (pool.valid, pool.grid_coord, pool.cluster))
  assert pv.sum() == m and np.all(pv[:m]) and not bool(pool.overflow)
  rows = {tuple(pc[r]): r for r in range(m)}
  assert set(rows) == set(groups)
  mx, mean = np.asarray(O.pool_features(feat, pool, "max")), np.asarray(O.pool_features(feat, pool, "mean"))
  for cell, members in groups.items():
    r = rows[cell]
    assert np.all(cl[members] == r)
    np.testing.assert_allclose(mx[r], feat[members].max(0), rtol=1e-6)
    np.testing.assert_allclose(mean[r], feat[members].mean(0), rtol=1e-5, atol=1e-6)
  assert np.all(cl[~valid] == n) and np.all(mx[m:] == 0)
  # a capacity below the parent count drops the last parents and says so
  small = O.grid_pool(g, valid, depth, capacity=m - 3)
  assert bool(small.overflow) and int(np.asarray(small.valid).sum()) == m - 3
  assert np.sum(np.asarray(small.cluster) < m - 3) == sum(len(v) for c, v in groups.items() if rows[c] < m - 3)
