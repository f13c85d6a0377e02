"""The agent's grasp geometry belief (`planner.agent`, ``AgentConfig.grasp_geometry``): kept by its own rules from
the same reports as Φ_t, and the belief UGS plans on; checked against the rules and `ugs_step` called directly."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax import configs
from msmem_jax.belief import ObservationParams, uniform_prior
from msmem_jax.geometry import GridSpec, Intrinsics, ViewPool
from msmem_jax.planner import agent as A
from msmem_jax.grasp.swept import grasp_swept_volume
from msmem_jax.planner.mmas import GRASP, PUSH
from msmem_jax.planner.predictors import GeometricPredictor, GeometricPredictorConfig
from msmem_jax.planner.ugs import empty_grip, ugs_step
from msmem_jax.push.swept import push_swept_volumes
from msmem_jax.testing.synthetic import random_box_world, render_depth

GRID = GridSpec.preset("tiny")
STRIDE = 8
POOL = ViewPool.default(stride=40)
POOLS = A.Pools(POOL, ViewPool.create(POOL.poses, Intrinsics.mem(), 40))
#: Φ_t's σ_o (weak evidence) and the grasp geometry's rules (strong evidence): two different beliefs of one scene.
MAIN = GeometricPredictor(GeometricPredictorConfig(observation=ObservationParams(2.0, 1.0, 10.0)))
RULES = GeometricPredictor(GeometricPredictorConfig(observation=ObservationParams(10.0, 4.0, 40.0)))
UPDATE = jax.jit(A.update, static_argnames=("config", "observe", "manipulate"))


def _cfg(geometry, grasp_grid=None, policy="grasp-only"):
  return A.AgentConfig(policy=A.POLICIES[policy], grid=GRID, obs_stride=STRIDE, grasp_capacity=4, n_classes=6,
                       predictor=MAIN, grasp_geometry=geometry, grasp_grid=grasp_grid)


def _obs(world, view, success=False):
  pose = POOL.poses[view]
  depth, labels = render_depth(world, Intrinsics.mem(), pose, stride=STRIDE)
  return A.Observation(jnp.asarray(depth, jnp.float32), jnp.asarray(labels, jnp.int32), pose, jnp.asarray(success))


def _close(a, b):
  jax.tree.map(lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-6), a, b)


def _mapped(seed=0, views=(245, 240), grasp_grid=None, policy="grasp-only"):
  world = random_box_world(seed, n_objects=5, n_classes=6)
  cfg = _cfg(RULES, grasp_grid, policy)
  state = A.init_state(cfg, POOL.num_views)
  for v in views:
    state = UPDATE(state, A.view_action(v, cfg), _obs(world, v), A.AgentParams(), cfg)
  return world, cfg, state


def test_off_by_default_and_refuses_a_learned_rule_set():
  state = A.init_state(_cfg(None), POOL.num_views)
  assert state.geometry is None
  with pytest.raises(ValueError, match="GeometricPredictor"):
    _cfg("geometric")


def test_views_build_the_geometry_with_its_own_rules_beside_the_belief():
  world, cfg, state = _mapped()
  main, geo = uniform_prior(GRID, 6), uniform_prior(GRID, 6)
  for v in (245, 240):
    o = _obs(world, v)
    main = MAIN.observe(None, main, o.depth, o.labels, cfg.intrinsics, o.pose, GRID, stride=STRIDE)
    geo = RULES.observe(None, geo, o.depth, o.labels, cfg.intrinsics, o.pose, GRID, stride=STRIDE)
  _close(state.belief, main)
  _close(state.geometry, geo)
  assert not np.allclose(np.asarray(state.belief.occupancy), np.asarray(state.geometry.occupancy))


def test_ugs_plans_on_the_geometry():
  _, cfg, state = _mapped()
  key = jax.random.key(3)
  _, got = jax.jit(A.propose, static_argnames=("config",))(state, key, A.AgentParams(), cfg, POOLS)
  ugs = jax.jit(lambda buf, b, k, failed, c: ugs_step(buf, b, POOLS.fpp, GRID, k, c.ugs, c.shelf, c.gripper,
                                                      skill=c.skill, failed=failed)[1], static_argnums=4)
  want = ugs(state.buffer, state.geometry, jax.random.split(key)[1], state.failed, cfg)  # jitted, as propose is
  _close(got.grasps, want)
  plain = _cfg(None)
  shared = state.replace(geometry=None)
  _, got = jax.jit(A.propose, static_argnames=("config",))(shared, key, A.AgentParams(), plain, POOLS)
  want = ugs(state.buffer, state.belief, jax.random.split(key)[1], state.failed, plain)
  _close(got.grasps, want)


@pytest.mark.parametrize("success", [True, False])
def test_a_grasp_updates_the_geometry_by_its_rules(success):
  world, cfg, state = _mapped()
  swept = jnp.zeros(GRID.shape, bool).at[18:22, 2:8, 0:6].set(True)
  rot = jnp.eye(3, dtype=jnp.float32)
  grasp = A.view_action(0, cfg).replace(skill=jnp.asarray(GRASP, jnp.int32), view=jnp.asarray(3, jnp.int32),
                                        swept=swept, center_xy=jnp.array([0.0, 0.1]),
                                        grasp_pos=jnp.array([0.0, 0.1, 0.08]), grasp_rot=rot,
                                        grasp_width=jnp.float32(0.06))
  after = UPDATE(state, grasp, _obs(world, 3, success), A.AgentParams(), cfg)
  if success:
    want = RULES.grasp(None, state.geometry, grasp.center_xy, swept, GRID)
  else:
    want = empty_grip(state.geometry, GRID, grasp.grasp_pos, rot, grasp.grasp_width, cfg.ugs.empty_grip_evidence,
                      cfg.gripper, cfg.skill)
  _close(after.geometry, want)
  assert not np.allclose(np.asarray(after.geometry.occupancy), np.asarray(state.geometry.occupancy))


def test_with_predictor_keeps_it_with_the_learned_sigma_o_only():
  from msmem_jax.eval import predictors as P

  small = configs.get("small").episode
  cfg, _, rec = P.with_predictor(small, "geometric")
  assert rec is None and cfg.grasp_geometry is None
  if P.shipped_checkpoint(small.grid) is None:
    pytest.skip("no sigma_o ships for the small grid")
  cfg, _, rec = P.with_predictor(small, "learned")
  assert cfg.grasp_geometry is small.predictor and rec["grasp_geometry"] is True
  assert cfg.agent("grasp-only", 15).grasp_geometry is small.predictor
  cfg, _, rec = P.with_predictor(small, "learned", grasp_geometry=False)
  assert cfg.grasp_geometry is None and rec["grasp_geometry"] is False
  again, _, _ = P.with_predictor(dataclasses.replace(small, predictor=cfg.predictor, grasp_geometry=small.predictor),
                                 "learned")
  assert again.grasp_geometry is small.predictor  # the rules survive a second call


# ------------------------------------------------------------------ a grasp belief on a grid of its own
FINE = GridSpec.preset("small")  # beside the 2 cm belief, as the tiny preset has it


def _fine_mapped(policy="grasp-only"):
  return _mapped(seed=1, grasp_grid=FINE, policy=policy)


def test_a_grasp_grid_of_its_own_needs_the_geometric_rules():
  with pytest.raises(ValueError, match="grasp_geometry"):
    A.AgentConfig(grid=GRID, grasp_grid=FINE)
  with pytest.raises(ValueError, match="GridSpec"):
    A.AgentConfig(grid=GRID, grasp_geometry=RULES, grasp_grid=0.01)
  assert A.AgentConfig(grid=GRID, grasp_grid=GRID).geometry_grid == GRID  # the same grid needs nothing


def test_views_build_the_geometry_on_the_grasp_grid():
  world, cfg, state = _fine_mapped()
  assert state.belief.occupancy.shape[:3] == GRID.shape and state.geometry.occupancy.shape[:3] == FINE.shape
  main, geo = uniform_prior(GRID, 6), uniform_prior(FINE, 6)
  for v in (245, 240):
    o = _obs(world, v)
    main = MAIN.observe(None, main, o.depth, o.labels, cfg.intrinsics, o.pose, GRID, stride=STRIDE)
    geo = RULES.observe(None, geo, o.depth, o.labels, cfg.intrinsics, o.pose, FINE, stride=STRIDE)
  _close(state.belief, main)
  _close(state.geometry, geo)


def test_ugs_plans_on_the_grasp_grid_and_its_swept_volumes_are_on_the_belief_grid():
  _, cfg, state = _fine_mapped()
  key = jax.random.key(5)
  _, got = jax.jit(A.propose, static_argnames=("config",))(state, key, A.AgentParams(), cfg, POOLS)
  ugs = jax.jit(lambda buf, b, k, failed, c: ugs_step(buf, b, POOLS.fpp, FINE, k, c.ugs, c.shelf, c.gripper,
                                                      skill=c.skill, failed=failed, swept_grid=GRID)[1],
                static_argnums=4)
  want = ugs(state.buffer, state.geometry, jax.random.split(key)[1], state.failed, cfg)
  _close(got.grasps, want)
  assert got.grasps.swept.shape[1:] == GRID.shape
  # (a ground-truth belief whose grasps are executable checks the volumes themselves: test_planner_ugs)


@pytest.mark.parametrize("skill", ["push", "grasp"])
def test_an_executed_manipulation_updates_the_geometry_with_its_swept_volume_on_the_grasp_grid(skill):
  world, cfg, state = _fine_mapped(policy="ms-mem")
  rot = jnp.eye(3, dtype=jnp.float32)
  start, end, height = jnp.array([0.0, -0.1]), jnp.array([0.0, 0.05]), jnp.float32(0.05)
  pos, width = jnp.array([0.0, 0.1, 0.08]), jnp.float32(0.06)
  coarse = jnp.zeros(GRID.shape, bool).at[18:22, 2:8, 0:6].set(True)  # Φ_t's swept volume, on the 2 cm grid
  act = A.view_action(0, cfg).replace(skill=jnp.asarray(GRASP if skill == "grasp" else PUSH, jnp.int32),
                                      view=jnp.asarray(3, jnp.int32), swept=coarse, center_xy=pos[:2],
                                      grasp_pos=pos, grasp_rot=rot, grasp_width=width, push_start_xy=start,
                                      push_end_xy=end, push_height=height)
  after = UPDATE(state, act, _obs(world, 3, True), A.AgentParams(), cfg)
  if skill == "grasp":
    fine = grasp_swept_volume(FINE, pos[None], rot[None], width[None], shelf=cfg.shelf, spec=cfg.gripper,
                              skill=cfg.skill)[0]
    want = RULES.grasp(None, state.geometry, pos[:2], fine, FINE)
    main = MAIN.grasp(None, state.belief, pos[:2], coarse, GRID)
  else:
    fine = push_swept_volumes(FINE, start[None], end[None], height[None], cfg.shelf, cfg.gripper, cfg.skill)[0]
    want = RULES.push(None, state.geometry, start, end, fine, FINE)
    main = MAIN.push(None, state.belief, start, end, coarse, GRID)
  assert fine.any()
  _close(after.geometry, want)
  _close(after.belief, main)  # Φ_t keeps the swept volume it was given


def test_with_predictor_keeps_the_tiny_presets_grasp_grid():
  from msmem_jax.eval import predictors as P

  tiny = configs.get("tiny").episode
  assert tiny.grasp_grid is not None and tiny.grasp_grid.voxel_size < tiny.grid.voxel_size
  cfg, _, rec = P.with_predictor(tiny, "geometric")
  assert rec is None and cfg.grasp_geometry is tiny.grasp_geometry and cfg.grasp_grid == tiny.grasp_grid
  assert cfg.agent("grasp-only", 15).geometry_grid == tiny.grasp_grid
  with pytest.raises(ValueError, match="grasp_grid"):
    P.with_predictor(tiny, "geometric", grasp_geometry=False)
