"""IG memory (`info_gain` "IG memory", `DecideParams.ig_memory`): which voxels a view's rays reach, VPP and DOIG
with a ``looked`` mask against brute-force numpy, and the agent keeping the mask."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax.belief import Belief, ObservationParams, expected_occupancy, integrate_observation, uniform_prior
from msmem_jax.geometry import GridSpec, Intrinsics, ViewPool, ViewPoolLayout, viewpoint_pool
from msmem_jax.geometry.camera import camera_rays
from msmem_jax.info_gain import IGParams, doig, observed_voxels, unlook_changed, view_frustum_mask, vpp
from msmem_jax.planner import agent as A
from msmem_jax.planner.mmas import PUSH, DecideParams
from msmem_jax.planner.predictors import GeometricPredictor, GeometricPredictorConfig
from msmem_jax.testing.reference_numpy import bernoulli_entropy, brute_force_view_gain, threshold_probs
from msmem_jax.testing.synthetic import random_box_world, render_depth

GRID = GridSpec((-0.4, 0.0, 0.0), 0.02, (40, 20, 13))
K = Intrinsics.from_fov(58.0, 40, 30)
POOL = ViewPool.create(viewpoint_pool(ViewPoolLayout(nx=4, nz=3)), K, stride=2)
EXACT = IGParams(transmission_eps=0.0, reference_rays=None, reference_voxel=None)


def _ref_gain(prob, v, entropy):
  o, d, f = (np.asarray(x, np.float64) for x in (POOL.origins[v], POOL.directions[v], POOL.depth_factor[v]))
  return EXACT.scale * brute_force_view_gain(prob, o, d, GRID.lower, GRID.voxel_size, EXACT.near / f, EXACT.far / f,
                                             EXACT.opaque, EXACT.transparent, entropy=entropy)


def _observed(seed, views):
  world = random_box_world(seed, n_objects=6, n_classes=5)
  b = uniform_prior(GRID, 5)
  for v in views:
    depth, labels = render_depth(world, K, POOL.poses[v], 1)
    b = integrate_observation(b, depth, labels, K, POOL.poses[v], GRID, stride=1)
  return world, b


def _voxels_of(points):
  idx = np.floor((points - np.asarray(GRID.lower)) / GRID.voxel_size).astype(int)
  ok = np.all((idx >= 0) & (idx < np.asarray(GRID.shape)), axis=-1)
  out = np.zeros(GRID.shape, bool)
  out[tuple(idx[ok].T)] = True
  return out


@pytest.mark.parametrize("seed, view", [(0, 5), (3, 20)])
def test_observed_voxels_are_where_the_rays_went(seed, view):
  """Brute force: points sampled densely along every returning pixel ray, from the observation's near range to
  the return, fall in voxels the mask holds; nothing well behind the returns is held (rays without a return
  observe nothing with the default `ObservationParams`)."""
  world = random_box_world(seed, n_objects=6, n_classes=5)
  pose = POOL.poses[view]
  depth, _ = render_depth(world, K, pose, 1)
  got = np.asarray(observed_voxels(jnp.asarray(depth), K, pose, GRID, 1))
  o, d, f = (np.asarray(x, np.float64) for x in camera_rays(K, pose, 1))
  t_hit = np.asarray(depth, np.float64).reshape(-1) / f
  params = ObservationParams()
  assert params.no_return_range is None
  step = GRID.voxel_size / 8
  inner, reach = [], []
  for i in np.flatnonzero(np.isfinite(t_hit)):
    ts = np.arange(params.near / f[i], t_hit[i] + 2.0 * GRID.voxel_size, step)
    inner.append(o[i] + ts[ts < t_hit[i] - 1.5 * GRID.voxel_size, None] * d[i])
    reach.append(o[i] + ts[:, None] * d[i])
  inner = _voxels_of(np.concatenate(inner))
  reach = _voxels_of(np.concatenate(reach))
  assert inner.sum() > 500 and got.sum() > 500
  assert (got & inner).sum() >= 0.97 * inner.sum()  # voxels the rays cross are looked at
  assert (got & ~reach).sum() <= 0.01 * got.sum()  # and nothing beyond a return
  # equal to what the geometric σ_o's evidence says it observed, on any prior
  prior = uniform_prior(GRID, 5)
  fused = integrate_observation(prior, jnp.asarray(depth), jnp.full(depth.shape, -1, jnp.int32), K, pose, GRID, params)
  changed = np.any(np.asarray(fused.occupancy) != np.asarray(prior.occupancy), -1)
  np.testing.assert_array_equal(got, changed)


def test_vpp_with_looked_matches_brute_force_and_none_is_mem():
  _, b = _observed(1, (0, 20))
  prob = np.asarray(expected_occupancy(b))
  h = bernoulli_entropy(threshold_probs(prob))
  rng = np.random.default_rng(0)
  looked = rng.uniform(size=GRID.shape) < 0.4
  run = jax.jit(vpp, static_argnames=("grid", "params", "top_k", "mode"))
  res = run(b, POOL, GRID, EXACT, top_k=2, looked=jnp.asarray(looked))
  ent = np.where(looked, 0.0, h)
  first = [_ref_gain(prob, v, ent) for v in range(POOL.num_views)]
  np.testing.assert_allclose(np.asarray(res.first), first, rtol=1e-4, atol=1e-6)
  for i, v in enumerate(np.asarray(res.candidates)):
    ent2 = np.where(np.asarray(view_frustum_mask(POOL, v, GRID, EXACT)), 0.0, ent)
    ref = [_ref_gain(prob, w, ent2) for w in range(POOL.num_views)]
    assert float(res.second[i]) == pytest.approx(max(ref), rel=1e-4)
  mem = run(b, POOL, GRID, EXACT, top_k=2)
  np.testing.assert_allclose(np.asarray(mem.first), [_ref_gain(prob, v, h) for v in range(POOL.num_views)], rtol=1e-4)
  assert float(res.value) < float(mem.value)  # looking costs the views what was already seen
  everything = run(b, POOL, GRID, EXACT, top_k=2, looked=jnp.ones(GRID.shape, bool))
  assert float(everything.value) == 0.0 and float(np.max(np.asarray(everything.first))) == 0.0
  with pytest.raises(ValueError, match="looked"):
    vpp(b, POOL, GRID, EXACT, looked=jnp.zeros((3, 3, 3), bool))


def test_doig_with_looked_counts_what_the_action_changed_or_nothing_looked_at():
  world, before = _observed(2, (0, 20))
  depth, _ = render_depth(world, K, POOL.poses[0], 1)
  looked = np.asarray(observed_voxels(jnp.asarray(depth), K, POOL.poses[0], GRID, 1))
  # a hand-made manipulation: a block of voxels becomes free, the rest stays
  occ = np.array(before.occupancy)
  occ[15:25, 2:8, 0:6] = (1.0, 30.0)
  after = Belief(jnp.asarray(occ), before.semantic)
  p0, p1 = np.asarray(expected_occupancy(before)), np.asarray(expected_occupancy(after))
  moved = np.abs(p1 - p0) > 0.1
  assert moved.sum() > 50 and (looked & moved).sum() > 0
  np.testing.assert_array_equal(np.asarray(unlook_changed(jnp.asarray(looked), before, after, 0.1)), looked & ~moved)
  s = doig(before, after, POOL, GRID, EXACT, looked=jnp.asarray(looked), change=0.1)
  ent = np.where(looked & ~moved, 0.0, bernoulli_entropy(threshold_probs(p1)))
  ref = [_ref_gain(p1, v, ent) for v in range(POOL.num_views)]
  assert float(s.view_gain) == pytest.approx(max(ref), rel=1e-4) and int(s.best_view) == int(np.argmax(ref))
  plain = doig(before, after, POOL, GRID, EXACT)
  assert float(plain.view_gain) == pytest.approx(max(_ref_gain(p1, v, bernoulli_entropy(threshold_probs(p1)))
                                                     for v in range(POOL.num_views)), rel=1e-4)
  assert float(s.doig) == pytest.approx(float(s.oig) - float(s.cdc), rel=1e-6)


# ------------------------------------------------------------------------------------------- the agent
AGRID = GridSpec.preset("tiny")
STRIDE = 8
APOOL = ViewPool.default(stride=40)
POOLS = A.Pools(APOOL, ViewPool.create(APOOL.poses, Intrinsics.mem(), 40))


def _cfg(memory: bool):
  return A.AgentConfig(grid=AGRID, obs_stride=STRIDE, grasp_capacity=4, n_classes=6,
                       decide=DecideParams(ig_memory=memory),
                       predictor=GeometricPredictor(GeometricPredictorConfig(observation=ObservationParams(10.0, 4.0,
                                                                                                           40.0))))


def _obs(world, cfg, view):
  pose = APOOL.poses[view]
  depth, labels = render_depth(world, cfg.intrinsics, pose, stride=STRIDE)
  return A.Observation(jnp.asarray(depth, jnp.float32), jnp.asarray(labels, jnp.int32), pose, jnp.asarray(False))


def test_agent_keeps_what_its_views_looked_at_and_a_push_clears_what_it_changed():
  world = random_box_world(0, n_objects=5, n_classes=6)
  update = jax.jit(A.update, static_argnames=("config", "observe", "manipulate"))
  cfg, off = _cfg(True), _cfg(False)
  state, plain = A.init_state(cfg, APOOL.num_views), A.init_state(off, APOOL.num_views)
  assert not np.asarray(state.looked).any()
  want = np.zeros(AGRID.shape, bool)
  for v in (245, 240):
    o = _obs(world, cfg, v)
    want |= np.asarray(observed_voxels(o.depth, cfg.intrinsics, o.pose, AGRID, STRIDE))
    state = update(state, A.view_action(v, cfg), o, A.AgentParams(), cfg)
    plain = update(plain, A.view_action(v, off), o, A.AgentParams(), off)
  np.testing.assert_array_equal(np.asarray(state.looked), want)
  assert want.sum() > 100 and not np.asarray(plain.looked).any()  # without the memory nothing is kept
  swept = jnp.zeros(AGRID.shape, bool).at[18:22, 2:8, 0:6].set(True)
  push = A.view_action(0, cfg).replace(skill=jnp.asarray(PUSH, jnp.int32), view=jnp.asarray(3, jnp.int32),
                                       swept=swept, push_start_xy=jnp.array([0.0, 0.05]),
                                       push_end_xy=jnp.array([0.0, 0.15]), push_height=jnp.float32(0.06))
  after = update(state, push, _obs(world, cfg, 3), A.AgentParams(), cfg)
  moved = np.abs(np.asarray(expected_occupancy(after.belief)) - np.asarray(expected_occupancy(state.belief))) > 0.1
  assert (moved & want).sum() > 0
  np.testing.assert_array_equal(np.asarray(after.looked), want & ~moved)


def test_decide_needs_looked_with_the_memory():
  from msmem_jax.planner.mmas import decide

  cfg = _cfg(True)
  state, cands = A.propose(A.init_state(cfg, APOOL.num_views), jax.random.key(0), A.AgentParams(), cfg, POOLS)
  with pytest.raises(ValueError, match="ig_memory"):
    decide(state.belief, cands, APOOL, AGRID, cfg.predictor, cfg.decide_params, looked=None)
  with pytest.raises(ValueError, match="memory_change"):
    dataclasses.replace(DecideParams(), memory_change=1.5)
