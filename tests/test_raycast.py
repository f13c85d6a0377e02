"""DDA traversal against a brute-force numpy traversal (all plane crossings, sorted)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from msmem_jax.geometry import GridSpec, clip_to_grid, march, max_ray_voxels, traverse
from msmem_jax.geometry.raycast import march_wavefront
from msmem_jax.testing.reference_numpy import brute_force_traversal, slab_interval

GRIDS = [GridSpec((-0.1, 0.0, 0.05), 0.01, (12, 9, 7)), GridSpec((0.3, -0.2, 0.0), 0.037, (3, 11, 5))]


def _random_rays(rng, grid, n, inside_frac=0.2):
  tgt = rng.uniform(grid.lower, grid.upper, (n, 3))
  centre = 0.5 * (grid.lower + grid.upper)
  span = np.max(grid.extent)
  org = centre + rng.uniform(-1.5, 1.5, (n, 3)) * span
  k = int(n * inside_frac)
  org[:k] = rng.uniform(grid.lower, grid.upper, (k, 3))  # rays starting inside the grid
  d = tgt - org
  d[:k] = rng.normal(size=(k, 3))
  # a few axis-aligned and planar rays
  m = n // 10
  d[k:k + m] = np.eye(3)[rng.integers(0, 3, m)] * rng.choice([-1.0, 1.0], (m, 1))
  org[k:k + m] = tgt[k:k + m] - 0.5 * span * d[k:k + m]
  d[k + m:k + 2 * m, 2] = 0.0
  org[k + m:k + 2 * m, 2] = tgt[k + m:k + 2 * m, 2]
  return org, d / np.linalg.norm(d, axis=1, keepdims=True)


def _significant(idx, t_in, t_out, tol):
  keep = (t_out - t_in) > tol
  return idx[keep], t_in[keep], t_out[keep]


@pytest.mark.parametrize("grid", GRIDS, ids=["cubic", "odd"])
def test_traverse_matches_brute_force(grid):
  rng = np.random.default_rng(1)
  org, d = _random_rays(rng, grid, 600)
  t_lo = rng.uniform(0.0, 0.3, 600)
  t_hi = t_lo + rng.uniform(0.05, 2.0, 600)
  t_lo[:300], t_hi[:300] = 0.0, 1e30
  tr = jax.jit(jax.vmap(lambda o, dd, a, b: traverse(o, dd, grid, t_min=a, t_max=b)))(
      jnp.asarray(org, jnp.float32), jnp.asarray(d, jnp.float32), jnp.asarray(t_lo, jnp.float32),
      jnp.asarray(t_hi, jnp.float32))
  tol = 1e-5 * grid.voxel_size
  n_vox = 0
  for r in range(len(org)):
    ref = _significant(*brute_force_traversal(org[r], d[r], grid.lower, grid.voxel_size, grid.shape, t_lo[r], t_hi[r]),
                       tol)
    v = np.asarray(tr.valid[r])
    mine = _significant(np.asarray(tr.index[r])[v], np.asarray(tr.t_in[r])[v], np.asarray(tr.t_out[r])[v], tol)
    np.testing.assert_array_equal(mine[0], ref[0], err_msg=f"ray {r}")
    np.testing.assert_allclose(mine[1], ref[1], atol=2e-5)
    np.testing.assert_allclose(mine[2], ref[2], atol=2e-5)
    n_vox += len(ref[0])
  assert n_vox > 2000  # the rays really cross the grid


def test_traverse_visits_each_voxel_once_face_adjacent():
  grid = GRIDS[0]
  rng = np.random.default_rng(2)
  org, d = _random_rays(rng, grid, 300)
  tr = jax.vmap(lambda o, dd: traverse(o, dd, grid))(jnp.asarray(org, jnp.float32), jnp.asarray(d, jnp.float32))
  for r in range(300):
    idx = np.asarray(tr.index[r])[np.asarray(tr.valid[r])]
    assert len({tuple(x) for x in idx}) == len(idx)
    if len(idx) > 1:
      steps = np.abs(np.diff(idx, axis=0)).sum(1)
      assert np.all(steps == 1)
    valid = np.asarray(tr.valid[r])
    assert not np.any(valid[np.argmin(valid):]) or valid.all()  # valid entries form a prefix


def test_max_ray_voxels_is_enough():
  grid = GridSpec((0, 0, 0), 1.0, (5, 6, 7))
  assert max_ray_voxels(grid) == 18
  # the main diagonal through a cube-ish grid visits at most nx + ny + nz − 2 voxels
  d = np.array([5.0, 6.0, 7.0]) + 1e-3
  d /= np.linalg.norm(d)
  tr = traverse(jnp.array([-1e-4, -2e-4, -3e-4]), jnp.asarray(d), grid)
  assert int(tr.valid.sum()) <= 16


def test_clip_to_grid_matches_slab_reference():
  grid = GRIDS[1]
  rng = np.random.default_rng(3)
  org, d = _random_rays(rng, grid, 200)
  t0, t1 = (np.asarray(x) for x in clip_to_grid(jnp.asarray(org, jnp.float32), jnp.asarray(d, jnp.float32), grid))
  for r in range(200):
    a, b = slab_interval(org[r], d[r], grid.lower, grid.upper)
    if a < b - 1e-4:
      assert t0[r] == pytest.approx(a, abs=1e-4) and t1[r] == pytest.approx(b, abs=1e-4)
    elif a > b + 1e-4:
      assert t0[r] > t1[r] - 1e-5


class _Count(struct.PyTreeNode):
  n: jax.Array
  length: jax.Array


def test_march_and_wavefront_agree_with_traverse():
  grid = GRIDS[0]
  rng = np.random.default_rng(4)
  org, d = (jnp.asarray(x, jnp.float32) for x in _random_rays(rng, grid, 500))

  def step(s, seg):
    return _Count(s.n + seg.inside, s.length + jnp.where(seg.inside, seg.t_out - seg.t_in, 0.0))

  ref = jax.vmap(lambda o, dd: traverse(o, dd, grid))(org, d)
  ref_n = np.asarray(ref.valid.sum(1))
  ref_len = np.asarray(jnp.where(ref.valid, ref.t_out - ref.t_in, 0).sum(1))
  dense = march(org, d, grid, step, _Count(jnp.zeros(500, jnp.int32), jnp.zeros(500)), unroll=3)
  np.testing.assert_array_equal(np.asarray(dense.n), ref_n)
  np.testing.assert_allclose(np.asarray(dense.length), ref_len, atol=1e-5)
  fixed = march(org, d, grid, step, _Count(jnp.zeros(500, jnp.int32), jnp.zeros(500)), early_exit=False)
  np.testing.assert_array_equal(np.asarray(fixed.n), ref_n)
  wave = march_wavefront(org, d, grid, step, init_fn=lambda ids: _Count(jnp.zeros(ids.shape, jnp.int32),
                                                                        jnp.zeros(ids.shape)),
                         flush_fn=lambda s: jnp.stack([s.n.astype(jnp.float32), s.length], -1), out_shape=(2,),
                         lanes=64, unroll=3)
  np.testing.assert_array_equal(np.asarray(wave[:, 0]), ref_n)
  np.testing.assert_allclose(np.asarray(wave[:, 1]), ref_len, atol=1e-5)


def test_traverse_rejects_bad_rank():
  with pytest.raises(ValueError, match="origin"):
    traverse(jnp.zeros((2, 3)), jnp.ones(3), GRIDS[0])
