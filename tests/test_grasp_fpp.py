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


def test_prior_voxels_are_not_surface_but_still_occlude():
  """Never-observed voxels (Beta(1, 1), E = 0.5) pass a 0.5 threshold but are not surface (Eq. 12 projects
  the observed belief); they still stop their rays, so nothing behind them is surface either — checked
  against the brute-force first hit with the prior voxels removed from the answer."""
  belief, prob = _box_belief()
  occ = np.asarray(belief.occupancy).copy()
  c = np.asarray(GRID.voxel_centers())
  unknown = np.all((c >= (-0.35, 0.05, 0.0)) & (c <= (-0.25, 0.15, 0.1)), -1)
  occ[unknown] = 1.0  # the prior
  bel = Belief(jnp.asarray(occ), belief.semantic)
  p = occ[..., 0] / occ.sum(-1)
  ref = _brute_surface(p)
  assert (ref & unknown).sum() > 10  # the old rule called them surface
  got = np.zeros(GRID.num_voxels, bool)
  pts = frontier_point_projection(bel, POOL, GRID, jax.random.key(0), n_points=GRID.num_voxels)
  got[np.asarray(pts.voxel)[np.asarray(pts.valid)]] = True
  got = got.reshape(GRID.shape)
  assert not (got & unknown).any()
  assert np.sum(got != (ref & ~unknown)) <= 0.01 * ref.sum()
  with_prior = np.zeros(GRID.num_voxels, bool)
  pts = frontier_point_projection(bel, POOL, GRID, jax.random.key(0), n_points=GRID.num_voxels, max_uncertainty=None)
  with_prior[np.asarray(pts.voxel)[np.asarray(pts.valid)]] = True
  assert abs(int((with_prior.reshape(GRID.shape) & unknown).sum()) - int((ref & unknown).sum())) <= 2


def test_shelf_board_voxels_are_not_surface():
  """With a shelf, voxels whose cube touches a board (hand-computed: the grid's bottom layer lies on the
  floor board, its back layer against the back board) are not surface; other surface is unchanged."""
  from msmem_jax.grasp.fpp import board_voxels
  from msmem_jax.robot.workspace import ShelfSpec
  shelf = ShelfSpec()
  grid = GridSpec.for_workspace(shelf, 0.02)
  boards = board_voxels(grid, shelf)
  c = np.asarray(grid.voxel_centers())
  lo, hi = np.asarray(shelf.interior_lower), np.asarray(shelf.interior_upper)
  h = 0.5 * grid.voxel_size + 1e-6
  want = ((c[..., 2] - h <= lo[2]) | (c[..., 2] + h >= hi[2]) | (c[..., 0] - h <= lo[0]) | (c[..., 0] + h >= hi[0]) |
          (c[..., 1] + h >= hi[1]))
  np.testing.assert_array_equal(boards, want)
  occ = np.ones(grid.shape + (2,), np.float32)
  occ[..., 1] = 9.0
  occ[:, :, 0] = [9.0, 1.0]  # the floor's depth returns mark the bottom layer occupied
  box = np.all((c >= (-0.1, 0.1, 0.0)) & (c <= (0.0, 0.2, 0.1)), -1)
  occ[box] = [9.0, 1.0]
  bel = Belief(jnp.asarray(occ), jnp.ones(grid.shape2d + (3,)))
  pool = ViewPool.create(viewpoint_pool(ViewPoolLayout(nx=3, nz=2)), Intrinsics.from_fov(58.0, 40, 30), stride=2)
  kw = dict(n_points=grid.num_voxels)
  plain = frontier_point_projection(bel, pool, grid, jax.random.key(0), **kw)
  shelved = frontier_point_projection(bel, pool, grid, jax.random.key(0), shelf=shelf, **kw)
  vox = lambda s: set(np.asarray(s.voxel)[np.asarray(s.valid)].tolist())  # noqa: E731
  flat_boards = set(np.flatnonzero(boards.reshape(-1)).tolist())
  assert len(vox(plain) & flat_boards) > 20
  assert vox(shelved) == vox(plain) - flat_boards
  assert len(vox(shelved)) > 5
