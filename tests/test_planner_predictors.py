"""Geometric belief predictors: hand-built beliefs with known outcomes; flood fill vs scipy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage

from msmem_jax.belief import Belief, expected_occupancy, estimated_class
from msmem_jax.geometry import GridSpec
from msmem_jax.planner import GeometricPredictor, GeometricPredictorConfig, flood_fill, predict_grasps, predict_pushes

GRID = GridSpec((0.0, 0.0, 0.0), 0.01, (30, 24, 10))
K = 4
OBJ = (slice(10, 14), slice(6, 10), slice(0, 6))  # cells x 10..13, y 6..9, z 0..5 (class 2)
BACK = (slice(2, 28), slice(20, 22), slice(0, 8))  # a wall of class 3 at the back


def _belief():
  occ = np.zeros(GRID.shape + (2,), np.float32)
  occ[...] = [1.0, 20.0]  # known free
  occ[:, 10:20] = [1.0, 1.0]  # unknown band between the object and the back wall
  occ[OBJ] = [20.0, 1.0]
  occ[BACK] = [20.0, 1.0]
  sem = np.ones(GRID.shape2d + (K,), np.float32)
  sem[..., 0] = 20.0
  sem[OBJ[:2]] = [1, 1, 20, 1]
  sem[BACK[:2]] = [1, 1, 1, 20]
  return Belief(jnp.asarray(occ), jnp.asarray(sem))


def test_flood_fill_matches_scipy_label():
  rng = np.random.default_rng(0)
  mask = rng.uniform(size=(40, 30)) < 0.55
  labels, _ = scipy.ndimage.label(mask)  # 4-connectivity by default
  for seed_cell in map(tuple, np.argwhere(mask)[::97]):
    seed = np.zeros_like(mask)
    seed[seed_cell] = True
    comp = np.asarray(flood_fill(jnp.asarray(seed), jnp.asarray(mask), 40 * 30))
    np.testing.assert_array_equal(comp, labels == labels[seed_cell])


def test_grasp_removes_the_object_and_resets_its_shadow():
  b = _belief()
  swept = np.zeros(GRID.shape, bool)
  swept[11:13, 0:8, 2:4] = True  # fingers/forearm corridor from the front
  post = GeometricPredictor().grasp(None, b, (0.12, 0.08), jnp.asarray(swept), GRID)
  p = np.asarray(expected_occupancy(post))
  assert np.all(p[OBJ] < 0.1)  # the object is gone
  assert np.all(p[swept] < 0.1)
  assert np.all(p[BACK] > 0.9)  # the back wall is untouched
  # what the object occluded (behind it along +y, before the wall) is back at the prior
  np.testing.assert_allclose(np.asarray(post.occupancy)[10:14, 10:20, 0:6], 1.0)
  # cells of the object become background with the cell's total evidence (23 = 20 + 3 × 1); the others keep
  # their class; with vacated="prior" they return to the prior Dirichlet
  np.testing.assert_allclose(np.asarray(post.semantic)[OBJ[:2]], np.broadcast_to([20.0, 1, 1, 1], (4, 4, K)))
  prior = GeometricPredictor(GeometricPredictorConfig(vacated="prior")).grasp(None, b, (0.12, 0.08),
                                                                              jnp.asarray(swept), GRID)
  np.testing.assert_allclose(np.asarray(prior.semantic)[OBJ[:2]], 1.0)
  np.testing.assert_array_equal(np.asarray(prior.occupancy), np.asarray(post.occupancy))
  cls = np.asarray(estimated_class(post))
  assert np.all(cls[BACK[:2]] == 3) and cls[0, 0] == 0
  # nothing else changed
  changed = np.any(np.asarray(post.occupancy) != np.asarray(b.occupancy), -1)
  allowed = np.zeros(GRID.shape, bool)
  allowed[OBJ] = True
  allowed[swept] = True
  allowed[10:14, 10:20, 0:6] = True
  assert not np.any(changed & ~allowed)


def test_push_moves_the_object_by_end_minus_contact():
  b = _belief()
  swept = np.zeros(GRID.shape, bool)
  swept[11:13, 0:12, 2:4] = True
  start, end = (0.12, 0.02), (0.12, 0.10)  # into the shelf; first contact at the object's front, y = 0.06
  post = GeometricPredictor().push(None, b, start, end, jnp.asarray(swept), GRID)
  p = np.asarray(expected_occupancy(post))
  # contact cell centre y = 0.065 (row 6) -> shift round((0.10 - 0.0650)/0.01) = 4 rows (sampling may hit 6.0x)
  new = (slice(10, 14), slice(10, 14), slice(0, 6))
  assert np.all(p[new] > 0.9)
  np.testing.assert_allclose(np.asarray(post.occupancy)[new], 20.0 * (np.asarray(b.occupancy)[OBJ] == 20.0)
                             + 1.0 * (np.asarray(b.occupancy)[OBJ] == 1.0))
  assert np.all(p[10:14, 6:10, 0:6] < 0.1)  # the old place is free
  cls = np.asarray(estimated_class(post))
  assert np.all(cls[10:14, 10:14] == 2)
  np.testing.assert_allclose(np.asarray(post.semantic)[10:14, 6:10], np.broadcast_to([20.0, 1, 1, 1], (4, 4, K)))
  assert np.all(p[BACK] > 0.9)


def test_push_touching_nothing_only_frees_the_swept_voxels():
  b = _belief()
  swept = np.zeros(GRID.shape, bool)
  swept[25:27, 0:8, 2:4] = True
  post = GeometricPredictor().push(None, b, (0.255, 0.01), (0.255, 0.07), jnp.asarray(swept), GRID)
  changed = np.any(np.asarray(post.occupancy) != np.asarray(b.occupancy), -1)
  assert not np.any(changed & ~swept)
  np.testing.assert_array_equal(np.asarray(post.semantic), np.asarray(b.semantic))


def test_batched_predictions_equal_single_ones():
  b = _belief()
  sw = np.zeros((2,) + GRID.shape, bool)
  sw[0, 11:13, 0:12, 2:4] = True
  sw[1, 25:27, 0:8, 2:4] = True
  pred = GeometricPredictor()
  starts = jnp.array([[0.12, 0.02], [0.255, 0.01]])
  ends = jnp.array([[0.12, 0.10], [0.255, 0.07]])
  batch = jax.jit(predict_pushes, static_argnames=("predictor", "grid"))(pred, b, starts, ends, jnp.asarray(sw), GRID)
  for k in range(2):
    single = pred.push(None, b, starts[k], ends[k], jnp.asarray(sw[k]), GRID)
    np.testing.assert_array_equal(np.asarray(batch.occupancy[k]), np.asarray(single.occupancy))
  g = predict_grasps(pred, b, jnp.array([[0.12, 0.08], [0.255, 0.05]]), jnp.asarray(sw), GRID)
  assert g.occupancy.shape == (2,) + GRID.shape + (2,)


def test_objects_the_tool_sweeps_through_lose_their_certainty():
  b = _belief()
  swept = np.zeros(GRID.shape, bool)
  swept[11:13, 0:22, 2:4] = True  # a corridor through the object and on into the back wall
  post = GeometricPredictor().grasp(None, b, (0.12, 0.08), jnp.asarray(swept), GRID)
  occ = np.asarray(post.occupancy)
  # the wall's voxels off the corridor return to the prior, those on it become free; its cells are unknown
  wall = np.zeros(GRID.shape, bool)
  wall[BACK] = True
  np.testing.assert_allclose(occ[wall & ~swept], 1.0)
  assert np.all(np.asarray(expected_occupancy(post))[wall & swept] < 0.1)
  np.testing.assert_allclose(np.asarray(post.semantic)[BACK[:2]], 1.0)
  # the CDC term of Eq. 7 (certainty of the belief before) counts the wall's and the object's cells
  from msmem_jax.belief import certain_changed_cells

  changed = np.asarray(certain_changed_cells(b, post, 0.5, "before"))
  assert changed[BACK[:2]].all() and changed[OBJ[:2]].all()
  assert changed.sum() == 26 * 2 + 4 * 4
  # without `disturb` the wall keeps its evidence
  keep = GeometricPredictor(GeometricPredictorConfig(disturb=False)).grasp(None, b, (0.12, 0.08), jnp.asarray(swept),
                                                                           GRID)
  np.testing.assert_array_equal(np.asarray(keep.semantic)[BACK[:2]], np.asarray(b.semantic)[BACK[:2]])


def test_a_push_onto_another_object_disturbs_it():
  b = _belief()
  swept = np.zeros(GRID.shape, bool)
  swept[11:13, 0:12, 2:4] = True
  # pushed 12 rows deep: the object's new footprint (rows 18..21) overlaps the back wall (rows 20, 21)
  post = GeometricPredictor().push(None, b, (0.12, 0.02), (0.12, 0.18), jnp.asarray(swept), GRID)
  sem = np.asarray(post.semantic)
  np.testing.assert_allclose(sem[2:10, 20:22], 1.0)  # the wall left of the object is unknown now
  assert np.all(np.asarray(estimated_class(post))[10:14, 18:22] == 2)  # the object's new cells


def test_geometric_predictor_takes_empty_params_only():
  b = _belief()
  sw = jnp.zeros(GRID.shape, bool)
  pred = GeometricPredictor()
  a = pred.grasp(None, b, (0.12, 0.08), sw, GRID)
  empty = pred.grasp((), b, (0.12, 0.08), sw, GRID)  # any empty pytree is "no parameters"
  np.testing.assert_array_equal(np.asarray(empty.occupancy), np.asarray(a.occupancy))
  with pytest.raises(ValueError, match="no parameters"):
    pred.grasp({"w": jnp.ones(3)}, b, (0.12, 0.08), sw, GRID)
  with pytest.raises(ValueError, match="no parameters"):
    predict_pushes(pred, b, jnp.zeros((1, 2)), jnp.ones((1, 2)), sw[None], GRID, params=[jnp.ones(1)])
