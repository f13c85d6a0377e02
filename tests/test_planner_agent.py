"""The pure agent step (`planner.agent`), simulator-free: a synthetic box world supplies the images.

`update` is checked against the predictor's own σ_o / σ_p / σ_g called directly (a failed grasp empties the
region the fingers closed through, `ugs.empty_grip`; a push always moves it, a manipulation clears the visited views and sets the follow-up view);
`choose` honours a pending follow-up view; `agent_step` under one `jax.jit` equals the three stages called
one by one.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax.geometry import GridSpec, Intrinsics, ViewPool
from msmem_jax.planner import agent as A
from msmem_jax.planner.mmas import GRASP, PUSH, VIEW
from msmem_jax.planner.predictors import GeometricPredictor, GeometricPredictorConfig
from msmem_jax.belief import ObservationParams
from msmem_jax.grasp.proposer import ProposerConfig
from msmem_jax.planner.ugs import UGSConfig, closing_region, empty_grip
from msmem_jax.push.ups import UPSConfig
from msmem_jax.testing.synthetic import random_box_world, render_depth

GRID = GridSpec.preset("tiny")
STRIDE = 8
POOL = ViewPool.default(stride=40)
POOLS = A.Pools(POOL, ViewPool.create(POOL.poses, Intrinsics.mem(), 40))
CFG = A.AgentConfig(
    grid=GRID, obs_stride=STRIDE, grasp_capacity=4, n_classes=6,
    ups=UPSConfig(n_poi=2, samples_per_poi=2),
    ugs=UGSConfig(fpp_points=256, proposer=ProposerConfig(capacity=8, num_contacts=32, num_partners=128)),
    predictor=GeometricPredictor(GeometricPredictorConfig(observation=ObservationParams(10.0, 4.0, 40.0))))
PARAMS = A.AgentParams()
update = jax.jit(A.update, static_argnames=("config", "observe", "manipulate"))


def observation(world, view: int, success=False):
  pose = POOL.poses[view]
  depth, labels = render_depth(world, CFG.intrinsics, pose, stride=STRIDE)
  return A.Observation(jnp.asarray(depth, jnp.float32), jnp.asarray(labels, jnp.int32), pose, jnp.asarray(success))


@pytest.fixture(scope="module")
def seen():
  """An agent that has observed a synthetic shelf from three views."""
  world = random_box_world(0, n_objects=5, n_classes=6)
  state = A.init_state(CFG, POOL.num_views)
  for v in (245, 240, 250):
    state = update(state, A.view_action(v, CFG), observation(world, v), PARAMS, CFG)
  return world, state


def manipulation(skill: int, follow_up: int):
  a = A.view_action(0, CFG)
  swept = jnp.zeros(GRID.shape, bool).at[18:22, 2:8, 0:6].set(True)
  return a.replace(skill=jnp.asarray(skill, jnp.int32), view=jnp.asarray(follow_up, jnp.int32), swept=swept,
                   push_start_xy=jnp.array([0.0, 0.05]), push_end_xy=jnp.array([0.0, 0.15]),
                   push_height=jnp.float32(0.06), center_xy=jnp.array([0.0, 0.12]),
                   # from the open front (a = +y), closing along x (b), rot = [b, a × b, a]
                   grasp_pos=jnp.array([0.004, 0.123, 0.061]), grasp_width=jnp.float32(0.047),  # off voxel-centre ties
                   grasp_rot=jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]))


def test_view_update_is_sigma_o_and_marks_the_view(seen):
  world, state = seen
  assert state.visited[245] and state.visited[240] and state.visited[250] and int(state.visited.sum()) == 3
  obs = observation(world, 100)
  got = update(state, A.view_action(100, CFG), obs, PARAMS, CFG)
  want = CFG.predictor.observe(None, state.belief, obs.depth, obs.labels, CFG.intrinsics, obs.pose, GRID,
                               stride=STRIDE)
  for x, y in zip(jax.tree.leaves(got.belief), jax.tree.leaves(want)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6)
  assert got.visited[100] and int(got.forced_view) == -1


@pytest.mark.parametrize("skill, success", [(PUSH, False), (PUSH, True), (GRASP, True), (GRASP, False)])
def test_manipulation_update(seen, skill, success):
  world, state = seen
  a = manipulation(skill, follow_up=77)
  got = update(state, a, observation(world, 0, success), PARAMS, CFG)
  if skill == PUSH:  # σ_p whatever the outcome
    want = CFG.predictor.push(None, state.belief, a.push_start_xy, a.push_end_xy, a.swept, GRID)
  elif success:
    want = CFG.predictor.grasp(None, state.belief, a.center_xy, a.swept, GRID)
  else:  # the robot felt an empty gripper: the fingers closed through the region between the pads
    want = empty_grip(state.belief, GRID, a.grasp_pos, a.grasp_rot, a.grasp_width, CFG.ugs.empty_grip_evidence,
                      CFG.gripper, CFG.skill)
    assert np.asarray(closing_region(GRID, a.grasp_pos, a.grasp_rot, a.grasp_width, CFG.gripper, CFG.skill)).any()
  for x, y in zip(jax.tree.leaves(got.belief), jax.tree.leaves(want)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6)
  changed = not all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in
                    zip(jax.tree.leaves(got.belief), jax.tree.leaves(state.belief)))
  assert changed
  assert not got.visited.any() and int(got.forced_view) == 77
  # only a failed grasp is remembered (UGS does not offer it again), with its centre and closing direction
  failed = skill == GRASP and not success
  assert int(got.failed.count) == int(state.failed.count) + failed
  if failed:
    slot = int(state.failed.count) % got.failed.valid.shape[0]
    np.testing.assert_allclose(np.asarray(got.failed.pos[slot]), np.asarray(a.grasp_pos))
    np.testing.assert_allclose(np.asarray(got.failed.baseline[slot]), np.asarray(a.grasp_rot)[:, 0])


def test_pending_follow_up_view_is_taken_and_keeps_the_buffer(seen):
  world, state = seen
  key = jax.random.key(3)
  s1, cands = jax.jit(A.propose, static_argnames=("config",))(state, key, PARAMS, CFG, POOLS)
  free, _ = jax.jit(A.choose, static_argnames=("config",))(s1, cands, True, PARAMS, CFG, POOLS)
  pending = state.replace(forced_view=jnp.asarray(42, jnp.int32))
  s2, cands2 = jax.jit(A.propose, static_argnames=("config",))(pending, key, PARAMS, CFG, POOLS)
  forced, _ = jax.jit(A.choose, static_argnames=("config",))(s2, cands2, True, PARAMS, CFG, POOLS)
  assert int(forced.skill) == VIEW and int(forced.view) == 42 and bool(forced.forced)
  assert not bool(free.forced) and int(free.view) != -1
  for x, y in zip(jax.tree.leaves(s2.buffer), jax.tree.leaves(state.buffer)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  after = update(s2, forced, observation(world, 42), PARAMS, CFG)
  assert int(after.forced_view) == -1 and after.visited[42]


def test_agent_step_under_one_jit_equals_the_stages(seen):
  world, state = seen
  key, action, obs = jax.random.key(5), A.view_action(120, CFG), observation(world, 120)
  step = jax.jit(A.agent_step, static_argnames=("config",))
  s_a, act_a, d_a = step(state, obs, action, key, True, PARAMS, CFG, POOLS)
  s = update(state, action, obs, PARAMS, CFG)
  s, cands = jax.jit(A.propose, static_argnames=("config",))(s, key, PARAMS, CFG, POOLS)
  act_b, d_b = jax.jit(A.choose, static_argnames=("config",))(s, cands, True, PARAMS, CFG, POOLS)
  assert int(act_a.skill) == int(act_b.skill) and int(act_a.index) == int(act_b.index)
  np.testing.assert_allclose(float(d_a.value), float(d_b.value), rtol=1e-5)
  for x, y in zip(jax.tree.leaves(s_a.belief), jax.tree.leaves(s.belief)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5)


def test_bad_config_raises():
  with pytest.raises(ValueError, match="push_sampler"):
    A.AgentConfig(push_sampler="spiral")
  with pytest.raises(ValueError, match="policy"):
    A.AgentConfig(policy="ms-mem")
  assert dataclasses.replace(CFG, policy=A.POLICIES["push-only"]).decide_params.allow_grasp is False
