"""Belief pytree, expectations and the geometric observation update vs a brute-force numpy update."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from msmem_jax.belief import (Belief, ObservationParams, certain_changed_cells, check_labels, estimated_class,
                              expected_occupancy, expected_semantics, integrate_observation, integrate_rays,
                              occupancy_uncertainty, semantic_uncertainty, uniform_prior)
from msmem_jax.geometry import GridSpec, Intrinsics, camera_rays, look_at
from msmem_jax.testing.reference_numpy import brute_force_traversal
from msmem_jax.testing.synthetic import random_box_world, render_depth

GRID = GridSpec((-0.4, 0.0, 0.0), 0.02, (40, 20, 13))
K = Intrinsics.from_fov(58.0, 64, 48)
POSE = np.asarray(look_at([0.05, -0.25, 0.15], [0.0, 0.25, 0.1]))


def test_uniform_prior_and_expectations():
  b = uniform_prior(GRID, 6)
  assert b.occupancy.shape == GRID.shape + (2,) and b.semantic.shape == GRID.shape2d + (6,)
  np.testing.assert_allclose(np.asarray(expected_occupancy(b)), 0.5)
  np.testing.assert_allclose(np.asarray(occupancy_uncertainty(b)), 1.0)
  np.testing.assert_allclose(np.asarray(semantic_uncertainty(b)), 1.0)
  rng = np.random.default_rng(0)
  occ = rng.uniform(0.5, 20, GRID.shape + (2,)).astype(np.float32)
  sem = rng.uniform(0.5, 20, GRID.shape2d + (6,)).astype(np.float32)
  b = Belief(jnp.asarray(occ), jnp.asarray(sem))
  np.testing.assert_allclose(np.asarray(expected_occupancy(b)), scipy.stats.beta.mean(occ[..., 0], occ[..., 1]),
                             rtol=1e-5)
  np.testing.assert_allclose(np.asarray(occupancy_uncertainty(b)), 2 / occ.sum(-1), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(expected_semantics(b)), sem / sem.sum(-1, keepdims=True), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(semantic_uncertainty(b)), 6 / sem.sum(-1), rtol=1e-5)
  np.testing.assert_array_equal(np.asarray(estimated_class(b)), sem.argmax(-1))
  with pytest.raises(ValueError, match="n_classes"):
    uniform_prior(GRID, 1)


def test_belief_validate_names_bad_fields():
  with pytest.raises(ValueError, match="belief.occupancy"):
    Belief(jnp.ones((4, 4, 4)), jnp.ones((4, 4, 3))).validate()
  with pytest.raises(ValueError, match="belief.semantic"):
    Belief(jnp.ones((4, 4, 4, 2)), jnp.ones((4, 5, 3))).validate()
  with pytest.raises(ValueError, match="grid.shape"):
    uniform_prior(GRID, 3).validate(GridSpec((0, 0, 0), 0.02, (4, 4, 4)))
  with pytest.raises(ValueError, match="positive"):
    Belief(jnp.zeros((4, 4, 4, 2)), jnp.ones((4, 4, 3))).validate()


def test_belief_validate_rejects_non_finite_evidence():
  good = uniform_prior(GRID, 4)
  assert good.validate(GRID) is good
  occ = np.array(good.occupancy)
  occ[3, 4, 5, 0] = np.nan
  with pytest.raises(ValueError, match=r"belief\.occupancy must be finite, got 1 of"):
    Belief(jnp.asarray(occ), good.semantic).validate(GRID)
  with pytest.raises(ValueError, match=r"before\.occupancy must be finite"):
    Belief(jnp.asarray(occ), good.semantic).validate(GRID, name="before")
  sem = np.array(good.semantic)
  sem[0, 0, 1] = np.inf
  with pytest.raises(ValueError, match=r"belief\.semantic must be finite"):
    Belief(good.occupancy, sem).validate()
  sem[0, 0, 1] = -2.0
  with pytest.raises(ValueError, match=r"belief\.semantic must be positive.*min -2"):
    Belief(good.occupancy, sem).validate()
  # the observation update validates its belief: a NaN voxel no longer passes through
  with pytest.raises(ValueError, match=r"belief\.occupancy"):
    integrate_observation(Belief(jnp.asarray(occ), good.semantic), *_rendered(4), K, POSE, GRID, stride=4)
  # inside jit the values are tracers: only shapes are checked, and the function still traces
  total = jax.jit(lambda o, s: jnp.sum(Belief(o, s).validate(GRID).occupancy))(jnp.asarray(occ), good.semantic)
  assert np.isnan(float(total))


def _reference_update(belief, depth, labels, intr, pose, grid, params, stride):
  """Brute-force numpy version of the documented rule, ray by ray."""
  occ = np.array(belief.occupancy, np.float64)
  sem = np.array(belief.semantic, np.float64)
  o, d, f = (np.asarray(x, np.float64) for x in camera_rays(intr, pose, stride))
  depth = np.asarray(depth, np.float64).ravel()
  labels = np.asarray(labels).ravel()
  hit = np.zeros(grid.shape, bool)
  free = np.zeros(grid.shape, bool)
  top = {}
  n_cls = sem.shape[-1]
  for r in range(len(o)):
    z = depth[r]
    if not (np.isfinite(z) and params.near <= z <= params.far):
      continue
    length = z / f[r]
    idx, _, t_out = brute_force_traversal(o[r], d[r], grid.lower, grid.voxel_size, grid.shape)
    nudge = 0.01 * grid.voxel_size  # documented: the voxel just behind the surface holds the return
    for v, te in zip(idx, t_out):
      if te <= length - params.free_margin + 0.5 * nudge:
        free[tuple(v)] = True
    p = o[r] + (length + nudge) * d[r]
    v = np.floor((p - grid.lower) / grid.voxel_size).astype(int)
    if np.all(v >= 0) and np.all(v < grid.shape):
      hit[tuple(v)] = True
    if np.all(v[:2] >= 0) and np.all(v[:2] < grid.shape[:2]) and 0 <= labels[r] < n_cls:
      key = (int(labels[r] > 0), min(max(v[2], 0), grid.shape[2] - 1), labels[r])
      cell = (v[0], v[1])
      top[cell] = max(top.get(cell, (-1, -1, -1)), key)
  free &= ~hit
  occ[..., 0] += params.w_occupied * hit
  occ[..., 1] += params.w_free * free
  for cell, (_, _, lab) in top.items():
    sem[cell + (lab,)] += params.w_semantic
  return occ, sem


@pytest.mark.parametrize("stride,margin", [(1, 0.0), (2, 0.015)])
def test_integrate_observation_matches_brute_force(stride, margin):
  world = random_box_world(3, n_objects=6, n_classes=5)
  depth, labels = render_depth(world, K, POSE, stride)
  depth = np.array(depth)
  depth[::7, ::5] = np.nan  # dropped returns
  depth[1, :3] = 0.0
  params = ObservationParams(w_occupied=2.0, w_free=0.5, w_semantic=3.0, free_margin=margin)
  prior = uniform_prior(GRID, 5)
  post = jax.jit(integrate_observation, static_argnames=("intrinsics", "grid", "params", "stride"))(
      prior, depth, labels, K, POSE, GRID, params, stride)
  occ_ref, sem_ref = _reference_update(prior, depth, labels, K, POSE, GRID, params, stride)
  occ, sem = np.asarray(post.occupancy), np.asarray(post.semantic)
  # the float32 DDA and the float64 reference may disagree on voxels grazed within ~1e-6 m of a corner
  assert np.mean(occ != occ_ref) < 2e-4
  assert np.array_equal(sem, sem_ref)
  assert (occ[..., 0] > 1).sum() > 100 and (occ[..., 1] > 1).sum() > 1000  # the test exercises both


def test_full_resolution_image_is_strided():
  world = random_box_world(5, n_objects=4)
  full_d, full_l = render_depth(world, K, POSE, 1)
  sub_d, sub_l = render_depth(world, K, POSE, 4)
  prior = uniform_prior(GRID, 6)
  a = integrate_observation(prior, full_d, full_l, K, POSE, GRID, stride=4)
  b = integrate_observation(prior, sub_d, sub_l, K, POSE, GRID, stride=4)
  np.testing.assert_array_equal(np.asarray(a.occupancy), np.asarray(b.occupancy))
  with pytest.raises(ValueError, match="depth"):
    integrate_observation(prior, full_d[:-1], full_l[:-1], K, POSE, GRID, stride=4)
  with pytest.raises(ValueError, match="labels"):
    integrate_observation(prior, sub_d, full_l, K, POSE, GRID, stride=4)
  bad = POSE.copy()
  bad[1, 1] = np.nan
  with pytest.raises(ValueError, match="pose"):
    integrate_observation(prior, sub_d, sub_l, K, bad, GRID, stride=4)


def _rendered(stride, seed=5):
  depth, labels = render_depth(random_box_world(seed, n_objects=4, n_classes=5), K, POSE, stride)
  return np.asarray(depth), np.asarray(labels)


def test_label_shape_error_reports_the_shape_passed():
  full_d, full_l = _rendered(1)
  sub_d, sub_l = _rendered(4)
  prior = uniform_prior(GRID, 5)
  # full-resolution depth with labels one row short: the message gives the caller's shapes, not strided ones
  with pytest.raises(ValueError, match=r"labels must have the shape of depth \(48, 64\), got \(47, 64\)"):
    integrate_observation(prior, full_d, full_l[:-1], K, POSE, GRID, stride=4)
  with pytest.raises(ValueError, match=r"labels must have the shape of depth \(48, 64\), got \(12, 16\)"):
    integrate_observation(prior, full_d, sub_l, K, POSE, GRID, stride=4)
  with pytest.raises(ValueError, match=r"labels must have the shape of depth \(12, 16\), got \(48, 64\)"):
    integrate_observation(prior, sub_d, full_l, K, POSE, GRID, stride=4)
  with pytest.raises(ValueError, match=r"depth must have shape \(48, 64\) .*, got \(47, 64\)"):
    integrate_observation(prior, full_d[:-1], full_l[:-1], K, POSE, GRID, stride=4)


def test_labels_outside_the_class_range_or_of_float_dtype_raise():
  depth, labels = _rendered(2)
  prior = uniform_prior(GRID, 5)
  assert labels.min() == -1 and labels.max() < 5  # no-return pixels carry the renderers' −1
  ok = integrate_observation(prior, depth, labels, K, POSE, GRID, stride=2)
  assert float(jnp.sum(ok.semantic - prior.semantic)) > 20 and float(jnp.sum(ok.occupancy - prior.occupancy)) > 100
  hit = np.argwhere(np.isfinite(depth) & (labels >= 0))[0]
  for bad_id in (99, -3, 5):  # 5 == n_classes is one past the last class
    bad = labels.copy()
    bad[tuple(hit)] = bad_id
    with pytest.raises(ValueError, match=r"labels must hold class ids in \[-1, 5\).*1 of \d+ entries outside"):
      integrate_observation(prior, depth, bad, K, POSE, GRID, stride=2)
    with pytest.raises(ValueError, match="labels"):
      check_labels(bad, prior.n_classes)
  # a bad id on a pixel that striding skips is still the caller's error
  full_d, full_l = _rendered(1)
  full_l = full_l.copy()
  full_l[0, 0] = 42
  with pytest.raises(ValueError, match="labels must hold class ids"):
    integrate_observation(prior, full_d, full_l, K, POSE, GRID, stride=4)
  for dtype in (np.float32, bool):
    with pytest.raises(ValueError, match="labels must have an integer dtype"):
      integrate_observation(prior, depth, labels.astype(dtype), K, POSE, GRID, stride=2)
  # under jit: the dtype check (static) still runs, the id range (a value) is for the caller to check outside
  fuse = jax.jit(integrate_observation, static_argnames=("intrinsics", "grid", "params", "stride"))
  traced = fuse(prior, depth, labels, K, POSE, GRID, stride=2)
  np.testing.assert_array_equal(np.asarray(traced.semantic), np.asarray(ok.semantic))
  np.testing.assert_array_equal(np.asarray(traced.occupancy), np.asarray(ok.occupancy))
  with pytest.raises(ValueError, match="labels must have an integer dtype"):
    fuse(prior, depth, labels.astype(np.float32), K, POSE, GRID, stride=2)
  check_labels(labels, prior.n_classes)  # valid: no error


def test_integrate_rays_checks_its_ray_arrays():
  o, d, _ = camera_rays(K, POSE, 8)
  r = o.shape[0]
  length = jnp.full((r,), 0.3)
  labels = jnp.full((r,), 2, jnp.int32)
  prior = uniform_prior(GRID, 4)
  post = integrate_rays(prior, o, d, length, labels, GRID)
  assert float(jnp.sum(post.semantic[..., 2] - prior.semantic[..., 2])) > 0
  no_label = integrate_rays(prior, o, d, length, jnp.full((r,), -1, jnp.int32), GRID)
  np.testing.assert_array_equal(np.asarray(no_label.semantic), np.asarray(prior.semantic))
  np.testing.assert_array_equal(np.asarray(no_label.occupancy), np.asarray(post.occupancy))
  with pytest.raises(ValueError, match="labels must have shape"):
    integrate_rays(prior, o, d, length, labels[:, None], GRID)  # would broadcast to (R, R)
  with pytest.raises(ValueError, match="ray_lengths"):
    integrate_rays(prior, o, d, length[:-1], labels, GRID)
  with pytest.raises(ValueError, match="directions"):
    integrate_rays(prior, o, d[:, :2], length, labels, GRID)
  with pytest.raises(ValueError, match=r"labels must hold class ids in \[-1, 4\)"):
    integrate_rays(prior, o, d, length, labels.at[0].set(4), GRID)
  with pytest.raises(ValueError, match="labels must have an integer dtype"):
    integrate_rays(prior, o, d, length, labels.astype(jnp.float32), GRID)
  traced = jax.jit(integrate_rays, static_argnames=("grid", "params"))(prior, o, d, length, labels, GRID)
  np.testing.assert_array_equal(np.asarray(traced.semantic), np.asarray(post.semantic))


def test_no_return_rays():
  prior = uniform_prior(GRID, 3)
  rows, cols = K.ray_grid_shape(4)
  nan_depth = np.full((rows, cols), np.nan, np.float32)
  labels = np.zeros((rows, cols), np.int32)
  ignored = integrate_observation(prior, nan_depth, labels, K, POSE, GRID, stride=4)
  np.testing.assert_array_equal(np.asarray(ignored.occupancy), np.asarray(prior.occupancy))
  np.testing.assert_array_equal(np.asarray(ignored.semantic), np.asarray(prior.semantic))
  free = integrate_observation(prior, nan_depth, labels, K, POSE, GRID, ObservationParams(no_return_range=1.0), 4)
  occ = np.asarray(free.occupancy)
  assert np.all(occ[..., 0] == 1.0) and (occ[..., 1] > 1).sum() > 500


def test_certain_changed_cells_hand_computed():
  sem0 = np.ones((2, 2, 3), np.float32)
  sem0[0, 0] = [20, 1, 1]  # certain background
  sem0[0, 1] = [1, 20, 1]  # certain class 1
  sem0[1, 0] = [1.2, 1, 1]  # uncertain background
  sem0[1, 1] = [20, 1, 1]
  sem1 = sem0.copy()
  sem1[0, 0] = [1, 1, 20]  # certain -> certain, class changed
  sem1[0, 1] = [1, 1.3, 1.2]  # class kept, became uncertain
  sem1[1, 0] = [1, 1, 30]  # uncertain -> certain, class changed
  sem1[1, 1] = [1, 1.1, 1.0]  # certain -> uncertain, class changed
  occ = jnp.ones((2, 2, 1, 2))
  b0, b1 = Belief(occ, jnp.asarray(sem0)), Belief(occ, jnp.asarray(sem1))
  after = np.asarray(certain_changed_cells(b0, b1, tau_u=0.5))
  np.testing.assert_array_equal(after, [[True, False], [True, False]])
  before = np.asarray(certain_changed_cells(b0, b1, tau_u=0.5, certain_in="before"))
  np.testing.assert_array_equal(before, [[True, False], [False, True]])
  both = np.asarray(certain_changed_cells(b0, b1, tau_u=0.5, certain_in="both"))
  np.testing.assert_array_equal(both, [[True, False], [False, False]])
  with pytest.raises(ValueError, match="certain_in"):
    certain_changed_cells(b0, b1, certain_in="later")
