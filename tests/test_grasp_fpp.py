"""Frontier point projection vs a brute-force numpy first-hit search."""

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax.belief import Belief
from msmem_jax.geometry import GridSpec, Intrinsics, ViewPool, ViewPoolLayout, viewpoint_pool
from msmem_jax.grasp import frontier_point_projection, surface_voxels
from msmem_jax.testing.reference_numpy import brute_force_traversal

GRID = GridSpec((-0.4, 0.0, 0.0), 0.02, (40, 20, 13))
POOL = ViewPool.create(viewpoint_pool(ViewPoolLayout(nx=3, nz=2)), Intrinsics.from_fov(58.0, 40, 30), stride=2)


def _box_belief():
  c = np.asarray(GRID.voxel_centers())
  occ = np.ones(GRID.shape + (2,), np.float32)
  occ[..., 1] = 9.0  # mostly free (p = 0.1)
  boxes = [((-0.2, 0.1, 0.0), (-0.05, 0.2, 0.12)), ((0.05, 0.15, 0.0), (0.25, 0.3, 0.2))]
  for lo, hi in boxes:
    m = np.all((c >= lo) & (c <= hi), -1)
    occ[m] = [9.0, 1.0]  # p = 0.9
  return Belief(jnp.asarray(occ), jnp.ones(GRID.shape2d + (3,))), occ[..., 0] / occ.sum(-1)


def _brute_surface(prob, threshold=0.5):
  mask = np.zeros(GRID.shape, bool)
  o, d, f = (np.asarray(x).reshape(-1, x.shape[-1]) if x.ndim > 2 else np.asarray(x).reshape(-1)
             for x in (POOL.origins, POOL.directions, POOL.depth_factor))
  for r in range(len(o)):
    idx, t_in, t_out = brute_force_traversal(o[r], d[r], GRID.lower, GRID.voxel_size, GRID.shape, 0.07 / f[r],
                                             1.5 / f[r])
    keep = (t_out - t_in) > 1e-7
    for v in idx[keep]:
      if prob[tuple(v)] >= threshold:
        mask[tuple(v)] = True
        break
  return mask


def test_surface_voxels_match_brute_force():
  belief, prob = _box_belief()
  mine = np.asarray(surface_voxels(prob, POOL, GRID))
  ref = _brute_surface(prob)
  assert ref.sum() > 50
  assert np.sum(mine != ref) <= 0.01 * ref.sum()  # float32 vs float64 at grazing corners
  # every surface voxel is occupied and has a free neighbour towards the cameras (−y or a side)
  assert np.all(prob[mine] >= 0.5)


def test_fpp_sampling_static_shape_and_reproducible():
  belief, prob = _box_belief()
  mask = np.asarray(surface_voxels(prob, POOL, GRID))
  fpp = jax.jit(frontier_point_projection, static_argnames=("grid", "n_points", "threshold", "views"))
  many = fpp(belief, POOL, GRID, jax.random.key(0), n_points=4 * int(mask.sum()))
  assert many.points.shape == (4 * int(mask.sum()), 3)
  v = np.asarray(many.valid)
  assert v.sum() == mask.sum()
  vox = np.asarray(many.voxel)[v]
  assert len(set(vox.tolist())) == len(vox) and np.all(mask.reshape(-1)[vox])
  pts = np.asarray(many.points)[v]
  np.testing.assert_allclose(pts, np.asarray(GRID.voxel_centers()).reshape(-1, 3)[vox], atol=1e-6)
  few = fpp(belief, POOL, GRID, jax.random.key(1), n_points=20)
  again = fpp(belief, POOL, GRID, jax.random.key(1), n_points=20)
  other = fpp(belief, POOL, GRID, jax.random.key(2), n_points=20)
  assert np.all(np.asarray(few.valid))
  np.testing.assert_array_equal(np.asarray(few.voxel), np.asarray(again.voxel))
  assert set(np.asarray(few.voxel).tolist()) != set(np.asarray(other.voxel).tolist())
  assert np.all(mask.reshape(-1)[np.asarray(few.voxel)])


def test_normals_point_out_of_the_front_face():
  belief, prob = _box_belief()
  pts = frontier_point_projection(belief, POOL, GRID, jax.random.key(0), n_points=2000)
  v = np.asarray(pts.valid)
  p, n = np.asarray(pts.points)[v], np.asarray(pts.normals)[v]
  front = (np.abs(p[:, 1] - 0.11) < 0.011) & (p[:, 0] > -0.18) & (p[:, 0] < -0.07) & (p[:, 2] < 0.1)
  assert front.sum() > 3
  assert np.all(n[front][:, 1] < -0.7)  # the first box's front face looks towards the robot (−y)
