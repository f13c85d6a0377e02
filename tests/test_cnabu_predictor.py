"""The three CNABUs as one planner predictor (`models.cnabu.CNABUPredictor`, `eval.predictors` σ_p / σ_g resolution).

References: each method against the network it wraps called directly (`ActionCNABU.push` / ``grasp``,
`LearnedPredictor.observe`); the batched σ_p / σ_g of `planner.predictors.predict_pushes` / ``predict_grasps``
(the path inside `decide`) against a Python loop over the candidates; a skill without a network against the
geometric rule; the loaded checkpoint against the saved module.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from msmem_jax.belief import Belief
from msmem_jax.eval import predictors as P
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.models import action, cnabu
from msmem_jax.planner.predictors import GeometricPredictor, predict_grasps, predict_pushes

GRID = GridSpec.preset("tiny")
C = 15
WIDTHS = (8, 16)


def _belief(key):
  nx, ny, nz = GRID.shape
  k1, k2 = jax.random.split(key)
  return Belief(1.0 + 20.0 * jax.random.uniform(k1, (nx, ny, nz, 2)), 1.0 + 10.0 * jax.random.uniform(k2, (nx, ny, C)))


@pytest.fixture(scope="module")
def nets():
  obs = cnabu.ObservationCNABU(cnabu.CNABUConfig.for_grid(GRID, widths=WIDTHS, n_classes=C), rngs=nnx.Rngs(0))
  push = action.ActionCNABU(action.ActionCNABUConfig.preset("tiny", "push", GRID, widths=WIDTHS), rngs=nnx.Rngs(1))
  grasp = action.ActionCNABU(action.ActionCNABUConfig.preset("tiny", "grasp", GRID, widths=WIDTHS), rngs=nnx.Rngs(2))
  return obs, push, grasp


def _swept(key, k=None):
  shape = GRID.shape if k is None else (k,) + GRID.shape
  return jax.random.uniform(key, shape) < 0.05


def test_methods_are_the_networks(nets):
  obs, push, grasp = nets
  pred, params = cnabu.cnabu_predictor(cnabu.learned_predictor(obs), push, grasp)
  assert set(params) == {"observe", "push", "grasp"} and hash(pred) == hash(pred)
  b = _belief(jax.random.key(0))
  sw = _swept(jax.random.key(1))
  s, e = jnp.array([0.1, 0.4]), jnp.array([0.15, 0.5])
  got = jax.jit(lambda p: pred.push(p, b, s, e, sw, GRID))(params)
  want = jax.jit(lambda: push.push(b, s, e, sw, GRID))()
  np.testing.assert_allclose(got.occupancy, want.occupancy, rtol=1e-5)
  np.testing.assert_allclose(got.semantic, want.semantic, rtol=1e-5)
  got = jax.jit(lambda p: pred.grasp(p, b, s, sw, GRID))(params)
  want = jax.jit(lambda: grasp.grasp(b, s, sw, GRID))()
  np.testing.assert_allclose(got.occupancy, want.occupancy, rtol=1e-5)
  # the prediction is the network's, not the geometric rule's
  geo = GeometricPredictor().grasp(None, b, s, sw, GRID)
  assert not np.allclose(got.occupancy, geo.occupancy)
  with pytest.raises(ValueError, match="dict with 'observe'"):
    pred.push(params["push"], b, s, e, sw, GRID)


def test_a_skill_without_a_network_is_the_geometric_rule(nets):
  obs, push, _ = nets
  geometric = GeometricPredictor()
  pred, params = cnabu.cnabu_predictor(cnabu.learned_predictor(obs, geometric), push, None)
  assert params["grasp"] is None and pred.grasp_graphdef is None
  b = _belief(jax.random.key(2))
  sw = _swept(jax.random.key(3))
  c = jnp.array([0.2, 0.45])
  got = pred.grasp(params, b, c, sw, GRID)
  want = geometric.grasp(None, b, c, sw, GRID)
  np.testing.assert_array_equal(got.occupancy, want.occupancy)
  with pytest.raises(ValueError, match="ActionCNABU of skill 'grasp'"):
    cnabu.cnabu_predictor(cnabu.learned_predictor(obs), push, push)
  with pytest.raises(ValueError, match="LearnedPredictor"):
    cnabu.cnabu_predictor((geometric, None), push)


def test_batched_candidates_equal_a_loop(nets):
  """`predict_pushes` / `predict_grasps` (decide's vmapped σ) against one call per candidate."""
  obs, push, grasp = nets
  pred, params = cnabu.cnabu_predictor(cnabu.learned_predictor(obs), push, grasp)
  b = _belief(jax.random.key(4))
  k = 3
  starts = jax.random.uniform(jax.random.key(5), (k, 2)) * jnp.array([0.6, 0.3]) + jnp.array(GRID.origin[:2])
  ends = starts + jnp.array([0.0, 0.1])
  sw = _swept(jax.random.key(6), k)
  batched = jax.jit(lambda p: predict_pushes(pred, b, starts, ends, sw, GRID, p))(params)
  one = jax.jit(lambda p, s, e, w: pred.push(p, b, s, e, w, GRID))
  for i in range(k):
    want = one(params, starts[i], ends[i], sw[i])
    np.testing.assert_allclose(batched.occupancy[i], want.occupancy, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(batched.semantic[i], want.semantic, rtol=1e-4, atol=1e-4)
  batched = jax.jit(lambda p: predict_grasps(pred, b, starts, sw, GRID, p))(params)
  one = jax.jit(lambda p, c, w: pred.grasp(p, b, c, w, GRID))
  for i in range(k):
    np.testing.assert_allclose(batched.occupancy[i], one(params, starts[i], sw[i]).occupancy, rtol=1e-4, atol=1e-4)


def test_observe_is_sigma_o(nets):
  obs, push, grasp = nets
  learned = cnabu.learned_predictor(obs)
  pred, params = cnabu.cnabu_predictor(learned, push, grasp)
  assert pred.observation == learned[0]
  from msmem_jax.geometry.camera import Intrinsics  # pylint: disable=import-outside-toplevel

  intr = Intrinsics.mem()
  pose = np.eye(4, dtype=np.float32)
  pose[:3, 3] = [0.0, -0.3, 1.0]
  depth = jnp.full((480, 640), 0.6, jnp.float32)
  labels = jnp.ones((480, 640), jnp.int32)
  b = _belief(jax.random.key(7))
  got = jax.jit(lambda p: pred.observe(p, b, depth, labels, intr, pose, GRID, stride=16))(params)
  want = jax.jit(lambda p: learned[0].observe(p, b, depth, labels, intr, pose, GRID, stride=16))(learned[1])
  np.testing.assert_allclose(got.occupancy, want.occupancy, rtol=1e-5)


def test_shipped_updates_lookup(tmp_path, monkeypatch):
  assert P.shipped_update("push", GridSpec.preset("tiny")) is None  # none ships for the tiny grid
  with pytest.raises(ValueError, match="skill"):
    P.shipped_updates("poke")
  with pytest.raises(P.CheckpointMissing, match="no checkpoint at"):
    P.load_action_update("push", str(tmp_path / "none"), GRID)
  monkeypatch.setattr(cnabu, "DEFAULT_CHECKPOINT", str(tmp_path / "sigma_o_x"))
  with pytest.raises(P.CheckpointMissing, match="no sigma_p checkpoint ships for this grid"):
    P.load_action_update("push", None, GRID)


def test_learned_on_the_small_grid_takes_the_shipped_sigma_p_and_sigma_g():
  """The shipped σ_g (``sigma_g_small``, an action CNABU) and σ_p (``sigma_p_small``, the object-level model of
  `models.object_push`) join the shipped σ_o; the composed predictor's push is the object model's."""
  from msmem_jax import configs  # pylint: disable=import-outside-toplevel
  from msmem_jax.models import object_push  # pylint: disable=import-outside-toplevel

  ep = configs.get("small").episode
  assert P.shipped_update("grasp", ep.grid) is not None and P.shipped_update("push", ep.grid) is not None
  config, params, record = P.with_predictor(ep, "learned")
  pred = config.predictor
  assert isinstance(pred, cnabu.CNABUPredictor) and pred.grasp_graphdef is not None and pred.push_graphdef is not None
  assert record["grasp"]["source"] == record["push"]["source"] == "default" and len(record["push"]["sha256"]) == 64
  assert pred.geometric == ep.predictor
  net = object_push.load_object_push(P.shipped_update("push", ep.grid))
  rng = np.random.default_rng(0)
  nx, ny, nz = ep.grid.shape
  occ = np.ones((nx, ny, nz, 2), np.float32)
  occ[20:30, 10:18, :6, 0] = 20.0  # a box, known, in an otherwise unknown shelf
  sem = np.ones((nx, ny, 15), np.float32)
  sem[20:30, 10:18, 3] = 20.0
  belief = Belief(jnp.asarray(occ), jnp.asarray(sem))
  start = np.asarray(ep.grid.origin[:2]) + np.array([0.255, 0.05])
  end = start + np.array([0.0, 0.1 + 0.01 * rng.uniform()])
  swept = jnp.zeros(ep.grid.shape, bool)
  got = jax.jit(lambda p, b: pred.push(p, b, start, end, swept, ep.grid))(params, belief)
  want = net.push(belief, start, end, swept, ep.grid)
  np.testing.assert_allclose(np.asarray(got.occupancy), np.asarray(want.occupancy), rtol=1e-5, atol=1e-5)
  alone, _, _ = P.with_predictor(ep, "learned", updates=False)
  assert isinstance(alone.predictor, cnabu.LearnedPredictor)
  with pytest.raises(ValueError, match="another grid|trained for the grid"):
    P.load_action_update("grasp", P.shipped_update("grasp", ep.grid), GRID)


def test_geometric_update_evaluation_takes_the_rule_beside_a_learned_predictor():
  """`msmem evaluate predictors --predictor geometric` builds its beliefs with the learned σ_o, whose configuration
  then holds the learned predictor: the geometric σ_p / σ_g under test is the rule it keeps beside it."""
  from msmem_jax import configs  # pylint: disable=import-outside-toplevel
  from msmem_jax.eval.updates import resolve_update_predictor  # pylint: disable=import-outside-toplevel

  ep = configs.get("small").episode
  config, _, _ = P.with_predictor(ep, "learned")
  for skill in ("push", "grasp"):
    name, pred, params, record = resolve_update_predictor(skill, "geometric", None, config)
    assert name == "geometric" and pred == ep.predictor and params is None and record is None
    name, pred, _, record = resolve_update_predictor(skill, "geometric", None, ep)
    assert pred == ep.predictor
