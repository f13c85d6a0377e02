"""The push and grasp CNABUs σ_p, σ_g (`msmem_jax.models.action`) and their training (`msmem_jax.train.action`,
``msmem train push|grasp``).

Against independent references: σ_o's own outputs (the initialisation from σ_o), the evidence mixing, the cell maps,
the loss terms and the metrics against numpy / scipy computations written from their formulas; the planner methods
under ``jit`` + ``vmap`` against a loop; the loss falls on one batch; a run's checkpoint loads as the trained module;
a stopped run resumes to the parameters of an uninterrupted one; a corrupt checkpoint is an error; the command line's
help and refusals. The data are synthetic (`FakeActions`: a box pushed along x or lifted out) on the tiny grid with a
tiny σ_o; the real dataset (`msmem_jax.data.action_data`) is not read here.
"""

import dataclasses
import functools
import json
import os
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx
from scipy.special import digamma, gammaln

import cli_probe  # tests/: msmem in a fresh interpreter, with the heavy modules it loaded

from msmem_jax import cli
from msmem_jax.belief import Belief
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.models import action as M
from msmem_jax.models.cnabu import CNABUConfig, ObservationCNABU
from msmem_jax.models.seam import nnx_predictor
from msmem_jax.planner.predictors import predict_grasps, predict_pushes
from msmem_jax.train import action as T
from msmem_jax.train import checkpoint as ckpt

GRID = GridSpec.preset("tiny")  # 40 × 20 × 13, 2 cm
C = 4
OBS = CNABUConfig.preset("tiny", grid=GRID, n_classes=C, widths=(8, 16))


# ----------------------------------------------------------------------------------------------------- helpers
def _example(i: int, skill: str, grid: GridSpec = GRID) -> dict:
  """A synthetic action: a box pushed along +x by a few cells (push) or lifted out (grasp), seen in part."""
  rng = np.random.default_rng(100 + i)
  nx, ny, nz = grid.shape
  x0, y0, h, w = int(rng.integers(4, 22)), int(rng.integers(3, 12)), int(rng.integers(3, 8)), 4
  before = np.zeros((nx, ny, nz), bool)
  before[x0:x0 + w, y0:y0 + w, :h] = True
  cls_before = np.where(before.any(-1), 1 + i % (C - 1), 0).astype(np.int16)
  swept = np.zeros((nx, ny, nz), bool)
  centre = lambda a, b: (np.array([a, b]) + 0.5) * grid.voxel_size + np.asarray(grid.origin[:2])  # noqa: E731
  start = end = center = np.zeros(2)
  if skill == "push":
    shift = int(rng.integers(2, 6))
    after = np.roll(before, shift, axis=0)
    cls_after = np.roll(cls_before, shift, axis=0)
    swept[x0 - 2:x0 + shift, y0 + 1:y0 + 3, :3] = True
    start, end = centre(x0 - 2, y0 + 2), centre(x0 - 2 + shift, y0 + 2)
  else:
    after = np.zeros_like(before)
    cls_after = np.zeros_like(cls_before)
    swept[x0 - 1:x0 + w + 1, y0 + 1:y0 + 3, 1:h] = True
    center = centre(x0 + 2, y0 + 2)
  changed = (before != after).any(-1) | (cls_before != cls_after)
  seen = rng.uniform(size=(nx, ny)) < 0.7
  occ = np.stack([1 + 9 * (before & seen[..., None]), 1 + 9 * (~before & seen[..., None])], -1).astype(np.float32)
  sem = (1 + 9 * (np.eye(C)[cls_before] * seen[..., None])).astype(np.float32)
  return dict(occupancy=occ, semantic=sem, swept=swept, start_xy=np.asarray(start, np.float32),
              end_xy=np.asarray(end, np.float32), center_xy=np.asarray(center, np.float32), gt_occupancy_before=before,
              gt_occupancy_after=after, gt_class_before=cls_before, gt_class_after=cls_after, changed=changed,
              success=np.bool_(i % 3 != 2), scene_index=np.int64(i // 2))


class FakeActions:
  """An action dataset with `msmem_jax.data.action_data.ActionDataset`'s interface: ``config``, ``len`` and
  ``example(i, keys)`` (two actions per scene)."""

  def __init__(self, skill: str = "push", n: int = 8, grid: GridSpec = GRID):
    self.config = {"data": {"skill": skill, "grid": grid.to_dict()}}
    self.seed = 7
    self._examples = [_example(i, skill, grid) for i in range(n)]
    self.reads = 0

  def __len__(self):
    return len(self._examples)

  def example(self, i, keys=None):
    self.reads += 1
    e = self._examples[int(i)]
    return {k: e[k] for k in (keys if keys is not None else e)}


def _perturb(module: nnx.Module, seed: int, scale: float = 0.1) -> nnx.Module:
  """Noise on every weight (biases and norm scales included), so that nothing is left at its initial value."""
  state = nnx.state(module, nnx.Param)
  leaves, tree = jax.tree.flatten(state)
  keys = jax.random.split(jax.random.key(seed), len(leaves))
  nnx.update(module, jax.tree.unflatten(tree,
                                        [x + scale * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)]))
  return module


@functools.partial(jax.jit, static_argnums=0)
def _run_sigma_o(graphdef, state, occ, sem):
  m = nnx.merge(graphdef, state)
  b, nx, ny, nz = occ.shape[:4]
  zeros = jnp.zeros((b, nx, ny, nz), bool)
  unseen = jnp.broadcast_to(jax.nn.one_hot(C, C + 1), (b, nx, ny, C + 1))
  return m(occ, zeros, zeros, sem, unseen)


def _apply(module, *args):
  """``module(*args)``, jitted (eager NNX calls compile op by op)."""
  graphdef, state = nnx.split(module)
  return _apply_jit(graphdef, state, *args)


@functools.partial(jax.jit, static_argnums=0)
def _apply_jit(graphdef, state, *args):
  return nnx.merge(graphdef, state)(*args)


def _random_belief(key, b=2, grid=GRID):
  k1, k2, k3 = jax.random.split(key, 3)
  nx, ny, nz = grid.shape
  occ = 0.5 + 40.0 * jax.random.uniform(k1, (b, nx, ny, nz, 2))  # some evidence below 1, some above the clip
  sem = 0.5 + 30.0 * jax.random.uniform(k2, (b, nx, ny, C))
  swept = jax.random.uniform(k3, (b, nx, ny, nz)) < 0.1
  return occ, sem, swept


def _maps(b=2):
  rng = np.random.default_rng(0)
  start = np.zeros((b,) + GRID.shape[:2], np.float32)
  end = np.zeros_like(start)
  for k in range(b):
    start[k, rng.integers(GRID.shape[0]), rng.integers(GRID.shape[1])] = 1
    end[k, rng.integers(GRID.shape[0]), rng.integers(GRID.shape[1])] = 1
  return jnp.asarray(start), jnp.asarray(end)


@pytest.fixture(scope="module")
def sigma_o():
  return _perturb(ObservationCNABU(OBS, rngs=nnx.Rngs(3)), 11)


@pytest.fixture(scope="module")
def sigma_o_dir(sigma_o, tmp_path_factory):
  """``sigma_o`` saved as a σ_o checkpoint (what ``msmem train observation`` writes, weights only)."""
  out = str(tmp_path_factory.mktemp("sigma_o") / "checkpoints")
  ckpt.save(out, 5, {"params": nnx.state(sigma_o, nnx.Param)}, dict(model="ObservationCNABU", cnabu=OBS.to_dict()))
  return out


def _tiny_train(**kw):
  base = dict(total_steps=4, warmup_steps=1, eval_every=2, eval_batches=1, log_every=1, checkpoint_every=2,
              batch_size=2, progress=False)
  base.update(kw)
  return T.ActionTrainConfig.preset("cpu", **base)


# ------------------------------------------------------------------------------------------------------ config
def test_config_round_trips_through_json_and_refuses_bad_values():
  for cfg in (M.ActionCNABUConfig("push", OBS), M.ActionCNABUConfig.preset("tiny", "grasp", n_classes=6, focus=3.0),
              M.ActionCNABUConfig.preset("paper", "push", widths=(8, 16), initial_change=0.2)):
    back = M.ActionCNABUConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and hash(back) == hash(cfg)
  paper = M.ActionCNABUConfig.preset("paper", "push")
  assert paper.observation.semantic_head == "shared" and paper.observation.widths == (64, 128, 256, 512)
  assert paper.nz == GridSpec.preset("paper").shape[2]
  cfg = M.ActionCNABUConfig("push", OBS)
  assert cfg.in_features == OBS.in_features + OBS.nz + 2 and cfg.out_features == 2 * OBS.nz + C + 2
  assert M.ActionCNABUConfig("grasp", OBS).in_features == OBS.in_features + OBS.nz
  with pytest.raises(ValueError, match="skill"):
    M.ActionCNABUConfig("poke", OBS)
  with pytest.raises(ValueError, match="semantic_head"):
    M.ActionCNABUConfig("push", dataclasses.replace(OBS, semantic_head="unet"))
  with pytest.raises(ValueError, match="focus"):
    M.ActionCNABUConfig("push", OBS, focus=0.0)
  with pytest.raises(ValueError, match="initial_change"):
    M.ActionCNABUConfig("push", OBS, initial_change=0.5)
  with pytest.raises(ValueError, match="unknown field"):
    M.ActionCNABUConfig.from_dict({"skill": "push", "observation": OBS.to_dict(), "motion": 1})
  with pytest.raises(ValueError, match="'observation' is required"):
    M.ActionCNABUConfig.from_dict({"skill": "push"})
  with pytest.raises(ValueError, match="unknown ActionCNABUConfig / CNABUConfig"):
    M.ActionCNABUConfig.preset("tiny", "push", depth=3)
  with pytest.raises(ValueError, match="unknown action-CNABU training preset"):
    T.ActionTrainConfig.preset("gpu")


def test_change_bias_gives_the_initial_change_probability():
  for act in ("softplus", "relu"):
    for d0 in (0.01, 0.05, 0.3):
      cfg = M.ActionCNABUConfig("push", dataclasses.replace(OBS, evidence_activation=act), initial_change=d0)
      b_c, b_u = cfg.change_bias()
      g = (lambda x: np.log1p(np.exp(x))) if act == "softplus" else (lambda x: max(x, 0.0))
      e_c, e_u = g(b_c) + 1 + OBS.epsilon, g(b_u) + 1 + OBS.epsilon
      assert e_c / (e_c + e_u) == pytest.approx(d0, rel=1e-9)


# ---------------------------------------------------------------------------------------------- the network
@pytest.mark.parametrize("skill,skip", [("push", False), ("grasp", False), ("push", True)])
def test_init_from_observation_reproduces_sigma_o_on_an_empty_view(skill, skip):
  obs = dataclasses.replace(OBS, input_skip=skip)
  sigma = _perturb(ObservationCNABU(obs, rngs=nnx.Rngs(3)), 12)
  before = jax.tree.map(np.asarray, nnx.state(sigma, nnx.Param))
  cfg = M.ActionCNABUConfig(skill, obs)
  act = M.init_from_observation(cfg, sigma, nnx.Rngs(0))
  occ, sem, swept = _random_belief(jax.random.key(1))
  maps = _maps() if skill == "push" else ()
  out = _apply(act, occ, sem, swept, *maps)
  ref_occ, ref_sem = _run_sigma_o(*nnx.split(sigma), occ, sem)
  np.testing.assert_allclose(np.asarray(out.net_occupancy), np.asarray(ref_occ), rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(out.net_semantic), np.asarray(ref_sem), rtol=1e-5, atol=1e-5)
  d = np.asarray(M.change_probability(out.change))
  assert np.abs(d - cfg.initial_change).max() < 0.5 * cfg.initial_change and d.std() > 0  # near d_0, not constant
  for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(nnx.state(sigma, nnx.Param))):
    np.testing.assert_array_equal(a, np.asarray(b))  # sigma_o is left alone
  # the action's channels are wired in: with weights on them, the swept volume (and a push's cells) matter
  _perturb(act, 13)
  out1 = _apply(act, occ, sem, swept, *maps)
  out2 = _apply(act, occ, sem, ~swept, *maps)
  assert not np.allclose(np.asarray(out1.net_occupancy), np.asarray(out2.net_occupancy))
  if skill == "push":
    out3 = _apply(act, occ, sem, swept, maps[1], maps[0])
    assert not np.allclose(np.asarray(out1.change), np.asarray(out3.change))
  with pytest.raises(ValueError, match="sigma_o's CNABUConfig"):
    M.init_from_observation(M.ActionCNABUConfig(skill, dataclasses.replace(obs, epsilon=0.01)), sigma, nnx.Rngs(0))


@pytest.mark.parametrize("skill", ["push", "grasp"])
def test_geometric_input_is_the_rule_and_starts_without_influence(skill):
  """`geometric_inputs` against the `GeometricPredictor` called directly (its expected occupancy, and a numpy loop
  over the cells it changed); with the input on, the σ_o-initialised network is σ_o on an empty view, the loss
  computes the rule inside the step, and the rule's channels matter once they have weights."""
  from msmem_jax.planner.predictors import GeometricPredictor  # pylint: disable=import-outside-toplevel

  ex = _example(1, skill)
  b = Belief(jnp.asarray(ex["occupancy"]), jnp.asarray(ex["semantic"]))
  kw = dict(start_xy=ex["start_xy"], end_xy=ex["end_xy"]) if skill == "push" else dict(center_xy=ex["center_xy"])
  p, changed = M.geometric_inputs(skill, b.occupancy, b.semantic, ex["swept"], GRID, **kw)
  rule = GeometricPredictor()
  ref = (rule.push(None, b, ex["start_xy"], ex["end_xy"], ex["swept"], GRID) if skill == "push" else
         rule.grasp(None, b, ex["center_xy"], ex["swept"], GRID))
  ro, rs = np.asarray(ref.occupancy, np.float64), np.asarray(ref.semantic, np.float64)
  np.testing.assert_allclose(np.asarray(p), ro[..., 0] / ro.sum(-1), rtol=1e-6)
  want = np.zeros(GRID.shape[:2], bool)
  for i in range(GRID.shape[0]):
    for j in range(GRID.shape[1]):
      want[i, j] = not (np.allclose(ro[i, j], ex["occupancy"][i, j], rtol=0, atol=1e-6) and
                        np.allclose(rs[i, j], ex["semantic"][i, j], rtol=0, atol=1e-6))
  np.testing.assert_array_equal(np.asarray(changed, bool), want)
  assert want.any()  # the synthetic action changes something
  sigma = _perturb(ObservationCNABU(OBS, rngs=nnx.Rngs(3)), 12)
  cfg = M.ActionCNABUConfig(skill, OBS, geometric_input=True)
  assert cfg.in_features == M.ActionCNABUConfig(skill, OBS).in_features + GRID.shape[2] + 1
  act = M.init_from_observation(cfg, sigma, nnx.Rngs(0))
  maps = tuple(M.cell_map(ex[k], GRID)[None] for k in ("start_xy", "end_xy")) if skill == "push" else (None, None)
  geo = (p[None], changed[None])
  out = _apply(act, b.occupancy[None], b.semantic[None], jnp.asarray(ex["swept"])[None], *maps, geo)
  ref_occ, ref_sem = _run_sigma_o(*nnx.split(sigma), b.occupancy[None], b.semantic[None])
  np.testing.assert_allclose(np.asarray(out.net_occupancy), np.asarray(ref_occ), rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="geometric"):
    act(b.occupancy, b.semantic, ex["swept"], *(None if m is None else m[0] for m in maps))
  batch = {k: jnp.asarray(v) for k, v in T.ActionBatches(FakeActions(skill, n=4), skill, [0, 1], 2,
                                                         shuffle=False)(0, 0).items()}
  loss, metrics = T.ActionLoss(GRID, skill, mirror=0.0)(act, batch, 0, jax.random.key(0))
  assert np.isfinite(float(loss)) and 0 <= float(metrics["changed_iou"]) <= 1
  _perturb(act, 13)
  flipped = (1.0 - p[None], 1.0 - changed[None])
  out1 = _apply(act, b.occupancy[None], b.semantic[None], jnp.asarray(ex["swept"])[None], *maps, geo)
  out2 = _apply(act, b.occupancy[None], b.semantic[None], jnp.asarray(ex["swept"])[None], *maps, flipped)
  assert not np.allclose(np.asarray(out1.change), np.asarray(out2.change))


def test_mixing_matches_numpy():
  rng = np.random.default_rng(5)
  shape = (2, 3, 4)
  p_occ, n_occ = (rng.uniform(0.2, 30, shape + (5, 2)) for _ in range(2))
  p_sem, n_sem = (rng.uniform(0.2, 30, shape + (C,)) for _ in range(2))
  change = rng.uniform(1, 20, shape + (2,))
  d = change[..., 0] / change.sum(-1)
  occ, sem = M.mix_evidence(p_occ, p_sem, n_occ, n_sem, change)
  for got, prior, net in ((occ, p_occ, n_occ), (sem, p_sem, n_sem)):
    extra = (slice(None),) * 3 + (None,) * (prior.ndim - 3)
    np.testing.assert_allclose(np.asarray(got), (1 - d)[extra] * prior + d[extra] * net, rtol=1e-5)
  # the change gate: columns with d <= threshold keep the prior exactly, the others mix as before
  t = float(np.median(d))
  occ_g, sem_g = M.mix_evidence(p_occ, p_sem, n_occ, n_sem, change, t)
  for i in np.ndindex(shape):
    if d[i] <= t:
      np.testing.assert_array_equal(np.asarray(occ_g[i]), np.asarray(p_occ[i], np.float32))
      np.testing.assert_array_equal(np.asarray(sem_g[i]), np.asarray(p_sem[i], np.float32))
    else:
      np.testing.assert_allclose(np.asarray(occ_g[i]), np.asarray(occ[i]), rtol=1e-6)
  # the module's own output is this mix of its input and its raw outputs: soft (gate=False, training) and gated
  # a gate inside the range of this perturbed head's d, so that both sides of it occur
  act = _perturb(M.ActionCNABU(M.ActionCNABUConfig("grasp", OBS, change_threshold=0.1), rngs=nnx.Rngs(2)), 3)
  b_occ, b_sem, swept = _random_belief(jax.random.key(4), b=1)
  graphdef, state = nnx.split(act)
  out = jax.jit(lambda st: nnx.merge(graphdef, st)(b_occ[0], b_sem[0], swept[0], gate=False))(state)  # soft
  gated = _apply(act, b_occ[0], b_sem[0], swept[0])  # no batch axis
  assert out.occupancy.shape == GRID.shape + (2,) and out.change.shape == GRID.shape[:2] + (2,)
  e = np.asarray(out.change, np.float64)
  d = e[..., 0] / e.sum(-1)
  assert 0.01 < d.min() and d.max() < 0.99  # a perturbed head: both ends of the mix in play
  keep = d <= act.config.change_threshold
  assert keep.any() and (~keep).any()
  np.testing.assert_array_equal(np.asarray(gated.occupancy)[keep], np.asarray(b_occ[0])[keep])
  np.testing.assert_allclose(np.asarray(gated.occupancy)[~keep], np.asarray(out.occupancy)[~keep], rtol=1e-5)
  np.testing.assert_allclose(np.asarray(out.occupancy), (1 - d)[..., None, None] * np.asarray(b_occ[0]) +
                             d[..., None, None] * np.asarray(out.net_occupancy), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(out.semantic),
                             (1 - d)[..., None] * np.asarray(b_sem[0]) + d[..., None] * np.asarray(out.net_semantic),
                             rtol=1e-5)


def test_cell_map_is_the_one_hot_of_the_floor_cell():
  rng = np.random.default_rng(6)
  lo, hi = np.asarray(GRID.lower[:2]), np.asarray(GRID.upper[:2])
  xy = lo + rng.uniform(-0.1, 1.1, (50, 2)) * (hi - lo)  # some off the grid
  maps = np.asarray(M.cell_map(xy, GRID))
  assert maps.shape == (50,) + GRID.shape[:2]
  ij = np.floor((xy - lo) / GRID.voxel_size).astype(int)
  inside = ((ij >= 0) & (ij < np.asarray(GRID.shape[:2]))).all(-1)
  assert inside.any() and not inside.all()
  for k in range(50):
    want = np.zeros(GRID.shape[:2])
    if inside[k]:
      want[tuple(ij[k])] = 1
    np.testing.assert_array_equal(maps[k], want)


def test_push_and_grasp_under_jit_and_vmap_equal_a_loop(sigma_o):
  k = 3
  occ, sem, swept = _random_belief(jax.random.key(7), b=k)
  belief = Belief(occ[0], sem[0])
  rng = np.random.default_rng(8)
  lo, ext = np.asarray(GRID.lower[:2]), np.asarray(GRID.extent[:2])
  starts, ends = (jnp.asarray(lo + rng.uniform(0.1, 0.9, (k, 2)) * ext, jnp.float32) for _ in range(2))
  for skill in ("push", "grasp"):
    # a low gate: some columns keep the prior, the others mix (the gate's own test: test_mixing_matches_numpy)
    act = _perturb(M.init_from_observation(M.ActionCNABUConfig(skill, OBS, change_threshold=0.05), sigma_o,
                                           nnx.Rngs(0)), 21)
    pred, params = nnx_predictor(act)
    if skill == "push":
      batched = jax.jit(predict_pushes, static_argnames=("predictor", "grid"))(pred, belief, starts, ends, swept, GRID,
                                                                               params)
      one = jax.jit(lambda p, s, e, w: pred.push(p, belief, s, e, w, GRID))
      loop = [one(params, starts[i], ends[i], swept[i]) for i in range(k)]
    else:
      batched = jax.jit(predict_grasps, static_argnames=("predictor", "grid"))(pred, belief, starts, swept, GRID,
                                                                               params)
      one = jax.jit(lambda p, c, w: pred.grasp(p, belief, c, w, GRID))
      loop = [one(params, starts[i], swept[i]) for i in range(k)]
      other = one(params, ends[0], swept[0])  # σ_g has no motion parameters: the centre does not matter
      np.testing.assert_array_equal(np.asarray(other.occupancy), np.asarray(loop[0].occupancy))
    assert batched.occupancy.shape == (k,) + GRID.shape + (2,)
    for i in range(k):
      np.testing.assert_allclose(np.asarray(batched.occupancy[i]), np.asarray(loop[i].occupancy), rtol=1e-5)
      np.testing.assert_allclose(np.asarray(batched.semantic[i]), np.asarray(loop[i].semantic), rtol=1e-5)
    assert not np.allclose(np.asarray(loop[0].occupancy), np.asarray(loop[1].occupancy))
    # the same as the module called with the cell maps
    maps = (M.cell_map(starts[0], GRID), M.cell_map(ends[0], GRID)) if skill == "push" else ()
    direct = _apply(act, occ[0], sem[0], swept[0], *maps)
    np.testing.assert_allclose(np.asarray(loop[0].occupancy), np.asarray(direct.occupancy), rtol=1e-5)
  with pytest.raises(ValueError, match="σ for 'grasp'"):
    act.push(belief, starts[0], ends[0], swept[0], GRID)
  with pytest.raises(ValueError, match="nz = 13"):
    small = GridSpec.preset("small")
    act.grasp(Belief(jnp.ones(small.shape + (2,)), jnp.ones(small.shape[:2] + (C,))), starts[0],
              jnp.zeros(small.shape, bool), small)
  with pytest.raises(ValueError, match="no motion parameters"):
    act(occ, sem, swept, *_maps(k))
  push = M.ActionCNABU(M.ActionCNABUConfig("push", OBS), rngs=nnx.Rngs(0))
  with pytest.raises(ValueError, match="needs start_cell_map"):
    push(occ, sem, swept)


# ------------------------------------------------------------------------------------------------------- loss
def _beta_kl(a, b):
  """KL(Beta(a, b) ‖ Beta(1, 1)) in float64."""
  s = a + b
  return gammaln(s) - gammaln(a) - gammaln(b) + (a - 1) * (digamma(a) - digamma(s)) + (b - 1) * (digamma(b) -
                                                                                                 digamma(s))


def _dir_kl(alpha):
  s = alpha.sum(-1)
  k = alpha.shape[-1]
  return gammaln(s) - gammaln(k) - gammaln(alpha).sum(-1) + ((alpha - 1) *
                                                             (digamma(alpha) - digamma(s)[..., None])).sum(-1)


def _beta_terms(a, b, y, k):
  ce = y * (digamma(a + b) - digamma(a)) + (1 - y) * (digamma(a + b) - digamma(b))
  at, bt = y + (1 - y) * a, (1 - y) + y * b  # the true class's evidence removed
  return ce + k * _beta_kl(at, bt)


def test_loss_terms_against_numpy():
  rng = np.random.default_rng(9)
  b, nx, ny, nz = 2, 3, 4, 5
  out = M.ActionOutput(occupancy=rng.uniform(0.5, 20,
                                             (b, nx, ny, nz, 2)), semantic=rng.uniform(0.5, 20, (b, nx, ny, C)),
                       change=rng.uniform(1, 10, (b, nx, ny, 2)), net_occupancy=None, net_semantic=None)
  maps = dict(occupancy=rng.uniform(0.5, 20, (b, nx, ny, nz, 2)), semantic=rng.uniform(0.5, 20, (b, nx, ny, C)),
              gt_occupancy_after=rng.uniform(size=(b, nx, ny, nz)) < 0.4,
              gt_class_after=rng.integers(0, C, (b, nx, ny)), changed=rng.uniform(size=(b, nx, ny)) < 0.3)
  out = M.ActionOutput(*(None if x is None else jnp.asarray(x, jnp.float32) for x in out))
  maps = {k: jnp.asarray(v) for k, v in maps.items()}
  loss_fn = T.ActionLoss(GRID, "push", consistency_weight=0.01, kl_max=0.8, kl_ramp_steps=10)
  focus = 4.0
  got = jax.jit(lambda o, m, s: loss_fn.terms(o, m, s, focus))(out, maps, 5)
  k = 0.8 * 5 / 10
  o = {n: np.asarray(v, np.float64) for n, v in out._asdict().items() if v is not None}
  m = {n: np.asarray(v) for n, v in maps.items()}
  ch = m["changed"].astype(float)
  w = 1 + (focus - 1) * ch
  occ_l = _beta_terms(o["occupancy"][..., 0], o["occupancy"][..., 1], m["gt_occupancy_after"].astype(float), k)
  want_occ = (w[..., None] * occ_l).sum() / (nz * w.sum())
  y = np.eye(C)[m["gt_class_after"]]
  alpha = o["semantic"]
  ce = (y * (digamma(alpha.sum(-1))[..., None] - digamma(alpha))).sum(-1)
  sem_l = ce + k * _dir_kl(y + (1 - y) * alpha)
  want_sem = (w * sem_l).sum() / w.sum()
  want_diff = _beta_terms(o["change"][..., 0], o["change"][..., 1], ch, k).mean()
  gap = (np.abs(o["occupancy"] - m["occupancy"]).sum((-2, -1)) + np.abs(o["semantic"] - m["semantic"]).sum(-1))
  want_cons = ((1 - ch) * gap).sum() / ((2 * nz + C) * (1 - ch).sum())
  for name, want in (("occupancy_loss", want_occ), ("semantic_loss", want_sem), ("change_loss", want_diff),
                     ("consistency", want_cons), ("kl_weight", k)):
    assert float(got[name]) == pytest.approx(want, rel=2e-5), name
  assert float(got["loss"]) == pytest.approx(want_occ + want_sem + want_diff + 0.01 * want_cons, rel=2e-5)


def test_metrics_against_numpy():
  rng = np.random.default_rng(10)
  b, nx, ny, nz = 2, 6, 5, 4
  prior = rng.uniform(0.5, 10, (b, nx, ny, nz, 2))
  pred = rng.uniform(0.5, 10, (b, nx, ny, nz, 2))
  sem, prior_sem = rng.uniform(1, 10, (b, nx, ny, C)), rng.uniform(1, 10, (b, nx, ny, C))
  change = rng.uniform(1, 10, (b, nx, ny, 2))
  gt_b, gt_a = rng.uniform(size=(2, b, nx, ny, nz)) < 0.4
  cls = rng.integers(0, C, (b, nx, ny))
  changed = rng.uniform(size=(b, nx, ny)) < 0.4
  out = M.ActionOutput(jnp.asarray(pred), jnp.asarray(sem), jnp.asarray(change), None, None)
  maps = dict(occupancy=jnp.asarray(prior), semantic=jnp.asarray(prior_sem), gt_occupancy_before=jnp.asarray(gt_b),
              gt_occupancy_after=jnp.asarray(gt_a), gt_class_after=jnp.asarray(cls), changed=jnp.asarray(changed))
  got = T.ActionLoss.metrics(out, maps)
  p_before, p_after = prior[..., 0] > prior[..., 1], pred[..., 0] > pred[..., 1]
  said, true = p_after ^ p_before, gt_a ^ gt_b
  right = sem.argmax(-1) == cls
  d = change[..., 0] / change.sum(-1)
  want = dict(changed_iou=(said & true).sum() / (said | true).sum(), occupancy_accuracy=(p_after == gt_a).mean(),
              semantic_accuracy=right.mean(), object_accuracy=right[cls > 0].mean(),
              keep_occupancy_accuracy=(p_before == gt_a).mean(),
              keep_semantic_accuracy=(prior_sem.argmax(-1) == cls).mean(),
              change_cell_iou=((d > 0.5) & changed).sum() / ((d > 0.5) | changed).sum(),
              change_on_changed=d[changed].mean(), change_on_unchanged=d[~changed].mean())
  assert set(got) == set(want)
  for name, v in want.items():
    assert float(got[name]) == pytest.approx(v, rel=1e-5), name
  # nothing changed and nothing predicted to: a perfect score, not 0 / 0
  same = dict(maps, gt_occupancy_before=maps["gt_occupancy_after"], occupancy=out.occupancy)
  assert float(T.ActionLoss.metrics(out, same)["changed_iou"]) == 1.0


def test_voxel_change_mixes_the_occupancy_per_voxel_and_is_trained_per_voxel(sigma_o):
  """``voxel_change``: the occupancy mixes per voxel with the voxels' own gated d, the Dirichlet with the column's;
  the module starts as σ_o with every voxel near d_0; the voxel term of the loss and its metric against numpy."""
  rng = np.random.default_rng(21)
  shape, nz = (2, 3, 4), 5
  p_occ, n_occ = (rng.uniform(0.2, 30, shape + (nz, 2)) for _ in range(2))
  p_sem, n_sem = (rng.uniform(0.2, 30, shape + (C,)) for _ in range(2))
  change, voxel = rng.uniform(1, 20, shape + (2,)), rng.uniform(1, 20, shape + (nz, 2))
  d, dv = change[..., 0] / change.sum(-1), voxel[..., 0] / voxel.sum(-1)
  t = 0.45
  dv_g, d_g = np.where(dv > t, dv, 0.0), np.where(d > t, d, 0.0)
  occ, sem = M.mix_evidence(p_occ, p_sem, n_occ, n_sem, change, t, voxel_change=voxel)
  np.testing.assert_allclose(np.asarray(occ), (1 - dv_g)[..., None] * p_occ + dv_g[..., None] * n_occ, rtol=1e-5)
  np.testing.assert_allclose(np.asarray(sem), (1 - d_g)[..., None] * p_sem + d_g[..., None] * n_sem, rtol=1e-5)
  assert ((dv <= t) & (d > t)[..., None]).any() and ((dv > t) & (d <= t)[..., None]).any()  # the gates disagree

  cfg = M.ActionCNABUConfig("push", OBS, voxel_change=True)
  assert cfg.out_features == 2 * OBS.nz + C + 2 + 2 * OBS.nz
  assert M.ActionCNABUConfig.from_dict(cfg.to_dict()) == cfg
  old = cfg.to_dict()
  del old["voxel_change"]  # a checkpoint written before the field existed
  assert M.ActionCNABUConfig.from_dict(old).voxel_change is False
  act = M.init_from_observation(cfg, sigma_o, nnx.Rngs(0))
  occ_in, sem_in, swept = _random_belief(jax.random.key(1))
  out = _apply(act, occ_in, sem_in, swept, *_maps())
  ref_occ, _ = _run_sigma_o(*nnx.split(sigma_o), occ_in, sem_in)
  np.testing.assert_allclose(np.asarray(out.net_occupancy), np.asarray(ref_occ), rtol=1e-5, atol=1e-5)
  assert out.voxel_change.shape == occ_in.shape
  v = np.asarray(M.change_probability(out.voxel_change))
  assert np.abs(v - cfg.initial_change).max() < cfg.initial_change and v.std() > 0  # near d_0, not constant
  assert np.asarray(out.occupancy).tolist() == np.asarray(occ_in, np.float32).tolist()  # all gated: the prior
  single = _apply(act, occ_in[0], sem_in[0], swept[0], *(m[0] for m in _maps()))
  np.testing.assert_allclose(np.asarray(single.voxel_change), np.asarray(out.voxel_change[0]), rtol=1e-5)

  b, nx, ny = 2, 3, 4
  gt_b, gt_a = rng.uniform(size=(2, b, nx, ny, nz)) < 0.4
  maps = dict(occupancy=rng.uniform(0.5, 20, (b, nx, ny, nz, 2)), semantic=rng.uniform(0.5, 20, (b, nx, ny, C)),
              gt_occupancy_before=gt_b, gt_occupancy_after=gt_a, gt_class_after=rng.integers(0, C, (b, nx, ny)),
              changed=rng.uniform(size=(b, nx, ny)) < 0.3)
  o = M.ActionOutput(*(jnp.asarray(x, jnp.float32) for x in (
      rng.uniform(0.5, 20, (b, nx, ny, nz, 2)), rng.uniform(0.5, 20, (b, nx, ny, C)), rng.uniform(1, 10, (b, nx, ny, 2)),
      rng.uniform(0.5, 20, (b, nx, ny, nz, 2)), rng.uniform(0.5, 20, (b, nx, ny, C)),
      rng.uniform(1, 10, (b, nx, ny, nz, 2)))))
  maps = {k: jnp.asarray(x) for k, x in maps.items()}
  loss_fn = T.ActionLoss(GRID, "push", consistency_weight=0.01, kl_max=0.8, kl_ramp_steps=10)
  got = loss_fn.terms(o, maps, 5, 2.0)
  without = loss_fn.terms(o._replace(voxel_change=None), maps, 5, 2.0)
  vc = np.asarray(o.voxel_change, np.float64)
  true = gt_a ^ gt_b
  want = _beta_terms(vc[..., 0], vc[..., 1], true.astype(float), 0.8 * 5 / 10).mean()
  assert float(got["voxel_change_loss"]) == pytest.approx(want, rel=2e-5)
  assert "voxel_change_loss" not in without
  assert float(got["loss"]) == pytest.approx(float(without["loss"]) + want, rel=2e-5)
  # voxel_focus f_v: the flipped voxels weigh f_v in a weighted mean (numpy)
  terms = _beta_terms(vc[..., 0], vc[..., 1], true.astype(float), 0.8 * 5 / 10)
  w = np.where(true, 4.0, 1.0)
  focused = T.ActionLoss(GRID, "push", consistency_weight=0.01, kl_max=0.8, kl_ramp_steps=10, voxel_focus=4.0)
  assert float(focused.terms(o, maps, 5, 2.0)["voxel_change_loss"]) == pytest.approx((w * terms).sum() / w.sum(),
                                                                                     rel=2e-5)
  cfg = T.ActionTrainConfig.preset("cpu", voxel_change=True, voxel_focus=4.0)
  assert T.ActionLoss.from_config(cfg, GRID, "push").voxel_focus == 4.0
  with pytest.raises(ValueError, match="voxel_focus"):
    T.ActionTrainConfig.preset("cpu", voxel_focus=0.0)
  said = vc[..., 0] / vc.sum(-1) > 0.5
  metric = T.ActionLoss.metrics(o, maps)["voxel_change_iou"]
  assert float(metric) == pytest.approx((said & true).sum() / (said | true).sum(), rel=1e-6)


def test_mirror_average_is_the_mean_of_the_two_runs_and_mirror_equivariant(sigma_o):
  """``mirror_average``: the predictor's belief is the gated mix (numpy) of the mean raw evidence of the run on the
  inputs and the mirrored-back run on their x-mirror; it commutes with the mirror, where one run need not."""
  cfg = M.ActionCNABUConfig("push", OBS, voxel_change=True, change_threshold=0.3, mirror_average=True)
  assert M.ActionCNABUConfig.from_dict(cfg.to_dict()) == cfg
  act = _perturb(M.init_from_observation(cfg, sigma_o, nnx.Rngs(0)), 5, scale=0.3)
  graphdef, state = nnx.split(act)
  occ_b, sem_b, swept_b = _random_belief(jax.random.key(4), b=1)
  occ, sem, swept = occ_b[0], sem_b[0], swept_b[0]
  start_xy, end_xy = jnp.asarray([0.10, 0.05]), jnp.asarray([0.18, 0.06])
  maps = (M.cell_map(start_xy, GRID), M.cell_map(end_xy, GRID))

  @jax.jit
  def both(state, occ, sem, swept, start, end):
    m = nnx.merge(graphdef, state)
    one = m(occ, sem, swept, start, end, gate=False)
    other = m(*(jnp.flip(x, 0) for x in (occ, sem, swept, start, end)), gate=False)
    avg = M.mirrored_average(m, occ, sem, swept, (start, end))
    return one, other, avg

  one, other, (got_occ, got_sem) = both(state, occ, sem, swept, *maps)
  f = lambda x: np.flip(np.asarray(x, np.float64), 0)  # noqa: E731
  mean = [(np.asarray(a, np.float64) + f(b)) / 2 for a, b in zip(
      (one.net_occupancy, one.net_semantic, one.change, one.voxel_change),
      (other.net_occupancy, other.net_semantic, other.change, other.voxel_change))]
  d = mean[2][..., 0] / mean[2].sum(-1)
  dv = mean[3][..., 0] / mean[3].sum(-1)
  d, dv = np.where(d > 0.3, d, 0.0), np.where(dv > 0.3, dv, 0.0)
  assert 0 < (dv > 0).mean() < 1  # the gate keeps some voxels and mixes others: the check is not trivial
  want_occ = (1 - dv)[..., None] * np.asarray(occ) + dv[..., None] * mean[0]
  want_sem = (1 - d)[..., None] * np.asarray(sem) + d[..., None] * mean[1]
  np.testing.assert_allclose(np.asarray(got_occ), want_occ, rtol=2e-4, atol=2e-4)
  np.testing.assert_allclose(np.asarray(got_sem), want_sem, rtol=2e-4, atol=2e-4)

  _, _, (flip_occ, _) = both(state, *(jnp.flip(x, 0) for x in (occ, sem, swept, *maps)))
  np.testing.assert_allclose(np.asarray(flip_occ), f(got_occ), rtol=2e-4, atol=2e-4)  # equivariant
  assert np.abs(np.asarray(one.net_occupancy) - f(other.net_occupancy)).max() > 1e-3  # one run alone is not

  pushed = jax.jit(lambda st, b: nnx.merge(graphdef, st).push(b, start_xy, end_xy, swept, GRID))(state, Belief(occ, sem))
  np.testing.assert_allclose(np.asarray(pushed.occupancy), np.asarray(got_occ), rtol=1e-5, atol=1e-5)


def test_mirror_flips_every_map_together():
  ds = FakeActions("push", n=2)
  batch = T.ActionBatches(ds, "push", [0, 1], 2, shuffle=False)(0, 0)
  loss = T.ActionLoss(GRID, "push", mirror=1.0)
  maps = loss.maps(batch)
  flipped = loss.augment(maps, jax.random.key(0), jnp.asarray(True))
  kept = loss.augment(maps, jax.random.key(0), jnp.asarray(False))
  assert set(flipped) == set(T._MAPS)  # pylint: disable=protected-access
  for key, v in maps.items():
    np.testing.assert_array_equal(np.asarray(flipped[key]), np.flip(np.asarray(v), axis=1))
    np.testing.assert_array_equal(np.asarray(kept[key]), np.asarray(v))
  # the mirrored cell map is that of the mirrored point (x → 2·centre − x)
  cx = GRID.origin[0] + 0.5 * GRID.extent[0]
  mirrored = np.asarray(batch["start_xy"]) * np.array([-1, 1]) + np.array([2 * cx, 0])
  np.testing.assert_array_equal(np.asarray(flipped["start_map"]), np.asarray(M.cell_map(mirrored, GRID)))
  none = T.ActionLoss(GRID, "push", mirror=0.0).augment(maps, jax.random.key(0), jnp.asarray(True))
  np.testing.assert_array_equal(np.asarray(none["occupancy"]), np.asarray(maps["occupancy"]))


def test_loss_falls_when_overfitting_one_batch():
  ds = FakeActions("push", n=2)
  batch = {k: jnp.asarray(v) for k, v in T.ActionBatches(ds, "push", [0, 1], 2, shuffle=False)(0, 0).items()}
  sigma = ObservationCNABU(OBS, rngs=nnx.Rngs(3))
  act = M.init_from_observation(M.ActionCNABUConfig("push", OBS, initial_change=0.2), sigma, nnx.Rngs(0))
  loss_fn = T.ActionLoss(GRID, "push", mirror=0.0, kl_ramp_steps=10)
  graphdef, params = nnx.split(act, nnx.Param)
  tx = optax.adam(1e-2)
  opt = tx.init(params)

  @jax.jit
  def step(params, opt):
    (loss, m), g = jax.value_and_grad(lambda p: loss_fn(nnx.merge(graphdef, p), batch, 10, jax.random.key(0)),
                                      has_aux=True)(params)
    up, opt = tx.update(g, opt, params)
    return optax.apply_updates(params, up), opt, loss, m

  rows = []
  for _ in range(100):
    params, opt, loss, m = step(params, opt)
    rows.append({k: float(v) for k, v in m.items()})
  losses = [r["loss"] for r in rows]
  assert np.isfinite(losses).all()
  assert losses[-1] < 0.8 * losses[0], losses
  for k in ("occupancy_loss", "semantic_loss", "change_loss"):
    assert rows[-1][k] < rows[0][k], k
  first, last = rows[0], rows[-1]
  assert abs(first["change_on_changed"] - first["change_on_unchanged"]) < 0.02
  assert last["change_on_changed"] > last["change_on_unchanged"] + 0.1  # d is learnt where the box moved


# ---------------------------------------------------------------------------------------------------- data
def test_examples_split_by_scene_and_grasps_keep_the_successes():
  ds = FakeActions("grasp", n=12)
  train, val, counts = T.select_examples(ds, "grasp", 0.34)
  success = np.array([bool(ds.example(i)["success"]) for i in range(12)])
  scene = np.arange(12) // 2
  assert success[train].all() and success[val].all()
  assert sorted(np.concatenate([train, val]).tolist()) == np.flatnonzero(success).tolist()
  assert not set(scene[train]) & set(scene[val])
  assert set(scene[val]) == {4, 5}  # the last round(0.34 · 6) = 2 scenes
  assert counts == dict(examples=12, used_examples=8, train_examples=int(len(train)), val_examples=int(len(val)),
                        scenes=6, train_scenes=4, val_scenes=2)
  train, val, counts = T.select_examples(FakeActions("push", n=12), "push", 0.34)
  assert counts["used_examples"] == 12 and sorted(val.tolist()) == [8, 9, 10, 11]
  train_all, _, _ = T.select_examples(ds, "grasp", 0.0, success_only=False)
  assert len(train_all) == 12
  spec = T.data_spec(ds)
  assert spec == dict(skill="grasp", grid=GRID, n_classes=C)


def test_preloaded_batches_equal_the_read_ones():
  ds = FakeActions("push", n=6)
  read = T.ActionBatches(ds, "push", [5, 1, 2, 4], 2, seed=3)
  n = ds.reads
  held = T.ActionBatches(ds, "push", [5, 1, 2, 4], 2, seed=3, preload=True)
  assert ds.reads == n + 4
  for epoch in range(2):
    for i in range(2):
      a, b = read(epoch, i), held(epoch, i)
      assert set(a) == set(b) and a["index"].tolist() == b["index"].tolist()
      for k in a:
        assert a[k].dtype == b[k].dtype
        np.testing.assert_array_equal(a[k], b[k])
  assert ds.reads == n + 4 + 8  # the preloaded source read nothing more
  assert read(0, 0)["gt_class_after"].dtype == np.int32 and read(0, 0)["swept"].dtype == bool


# ---------------------------------------------------------------------------------------------------- training
@pytest.fixture(scope="module")
def runs(sigma_o_dir, tmp_path_factory):
  """A 4-step run, and the same run stopped after 2 steps and resumed (read from the dataset, not preloaded)."""
  root = tmp_path_factory.mktemp("action_runs")
  ds = FakeActions("push", n=8)
  cfg = _tiny_train()
  whole = T.train_action(ds, str(root / "whole"), "push", cfg, init=sigma_o_dir, val_fraction=0.25, preload=True)
  part = str(root / "part")
  T.train_action(ds, part, "push", cfg, init=sigma_o_dir, val_fraction=0.25, steps=2, preload=False)
  with pytest.raises(ValueError, match="already holds a run"):
    T.train_action(ds, part, "push", cfg, init=sigma_o_dir, val_fraction=0.25)
  resumed = T.train_action(ds, part, "push", cfg, init=sigma_o_dir, val_fraction=0.25, resume=True, preload=False)
  return dict(ds=ds, cfg=cfg, whole=whole, resumed=resumed, part=part, root=root, init=sigma_o_dir)


def test_run_folder_and_record(runs, sigma_o_dir):
  out = runs["part"]
  for name in ("config.json", "metrics.jsonl", "curves.png"):
    assert os.path.isfile(os.path.join(out, name)), name
  assert ckpt.steps(os.path.join(out, "checkpoints")) == [2, 4]
  record = json.load(open(os.path.join(out, "config.json"), encoding="utf-8"))
  assert record["model"] == M.model_config(M.ActionCNABUConfig("push", OBS), GRID)
  assert record["data"]["scenes"] == 4 and record["data"]["val_scenes"] == 1 and record["data"]["val_examples"] == 2
  assert record["init"]["checkpoint"] == os.path.abspath(sigma_o_dir) and record["init"]["cnabu"] == OBS.to_dict()
  assert [c["resume"] for c in record["commands"]] == [False, True]
  # a config object, not a preset name: the record says how to call the Python API
  assert record["command"].startswith("python: msmem_jax.train.action.train_action(")
  assert f"init={os.path.abspath(sigma_o_dir)!r}" in record["command"]
  rows = [r for r in runs["resumed"].rows if r.get("val_loss") is not None]
  assert rows and {"val_changed_iou", "val_occupancy_accuracy", "val_semantic_accuracy"} <= set(rows[-1])
  assert 0.0 <= rows[-1]["val_changed_iou"] <= 1.0
  summary = T.run_summary(runs["resumed"], 2)
  assert summary["step"] == 4 and "val_changed_iou" in summary


def test_resume_reaches_the_uninterrupted_parameters(runs):
  a, b = runs["whole"].state.params, runs["resumed"].state.params
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  with pytest.raises(ValueError, match="another"):
    T.train_action(runs["ds"], runs["part"], "push", runs["cfg"], init=runs["init"], val_fraction=0.25, resume=True,
                   seed=3)


def test_checkpoint_loads_as_the_trained_module(runs):
  graphdef = nnx.split(M.ActionCNABU(M.ActionCNABUConfig("push", OBS), rngs=nnx.Rngs(0)), nnx.Param)[0]
  trained = nnx.merge(graphdef, runs["resumed"].state.params)
  loaded = M.load_action_cnabu(runs["part"])
  assert loaded.config == trained.config
  occ, sem, swept = _random_belief(jax.random.key(3))
  want, got = _apply(trained, occ, sem, swept, *_maps()), _apply(loaded, occ, sem, swept, *_maps())
  for x, y in zip(want, got):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  step2 = M.load_action_cnabu(ckpt.checkpoint_path(os.path.join(runs["part"], "checkpoints"), 2))
  assert not np.array_equal(np.asarray(step2.trunk.head.kernel[...]), np.asarray(loaded.trunk.head.kernel[...]))


def test_export_ships_the_weights_alone(runs, tmp_path):
  """`msmem train export` of a σ_p run: the weights and the model's config, which `load_action_cnabu` and
  `eval.predictors.load_action_update` read as the trained module."""
  from msmem_jax.eval import predictors as P  # pylint: disable=import-outside-toplevel
  from msmem_jax.train import export  # pylint: disable=import-outside-toplevel

  out = str(tmp_path / "sigma_p_tiny")
  written = export.export_checkpoint(runs["part"], out)
  assert ckpt.read_manifest(written)["step"] == 4
  text = open(os.path.join(out, export.TRAINING_MD), encoding="utf-8").read()
  assert "msmem generate actions --skill push" in text
  loaded = M.load_action_cnabu(out)
  trained = M.load_action_cnabu(runs["part"])
  occ, sem, swept = _random_belief(jax.random.key(5))
  for x, y in zip(_apply(trained, occ, sem, swept, *_maps()), _apply(loaded, occ, sem, swept, *_maps())):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  pred, params, record = P.load_action_update("push", out, GRID)
  assert record["skill"] == "push" and len(record["sha256"]) == 64
  with pytest.raises(ValueError, match="push CNABU, not a grasp"):
    P.load_action_update("grasp", out, GRID)


def test_a_corrupt_checkpoint_is_an_error(runs, tmp_path):
  import shutil  # pylint: disable=import-outside-toplevel

  step = str(tmp_path / "step")
  shutil.copytree(ckpt.checkpoint_path(os.path.join(runs["part"], "checkpoints"), 4), step)
  victim = max((os.path.join(r, n) for r, _, names in os.walk(os.path.join(step, "state")) for n in names),
               key=os.path.getsize)
  with open(victim, "r+b") as f:
    f.seek(os.path.getsize(victim) // 2)
    f.write(b"\x00garbage\x00")
  with pytest.raises(ValueError):
    M.load_action_cnabu(step)
  with open(os.path.join(step, ckpt.CONFIG_NAME), "w", encoding="utf-8") as f:
    json.dump({"model": "ObservationCNABU"}, f)
  with pytest.raises(ValueError, match="not an ActionCNABU checkpoint"):
    M.load_action_cnabu(step)
  with pytest.raises(FileNotFoundError, match="msmem train push"):
    M.load_action_cnabu(None)
  with pytest.raises(FileNotFoundError):
    M.load_action_cnabu(str(tmp_path / "none"))


def test_data_that_do_not_fit_are_refused(sigma_o, tmp_path):
  cfg = _tiny_train()
  with pytest.raises(ValueError, match="holds grasp examples"):
    T.train_action(FakeActions("grasp"), str(tmp_path / "a"), "push", cfg, init=sigma_o)
  with pytest.raises(ValueError, match="built for nz = 26 and 15 classes"):
    T.train_action(FakeActions("push"), str(tmp_path / "b"), "push", cfg, init=None)  # the shipped small σ_o
  with pytest.raises(ValueError, match="not an action dataset"):
    T.train_action(types.SimpleNamespace(config={"data": {}}), str(tmp_path / "c"), "push", cfg, init=sigma_o)
  with pytest.raises(ValueError, match="open_dataset"):
    T.train_action(str(tmp_path), str(tmp_path / "d"), "push", cfg, init=sigma_o)
  with pytest.raises(ValueError, match="skill"):
    T.train_action(FakeActions("push"), str(tmp_path / "e"), "poke", cfg, init=sigma_o)


# ----------------------------------------------------------------------------------------------------- CLI
def test_cli_help_and_refusals_before_jax_loads(tmp_path):
  for skill in ("push", "grasp"):
    proc, last = cli_probe.probe(["train", skill, "--help"])
    assert last == "PROBE 0 []", proc.stderr
    text = " ".join(proc.stdout.split())
    assert "--data DIR" in text and "--init DIR" in text and "--resume" in text and "(default: cpu)" in text
  proc, last = cli_probe.probe(["train", "push", "--out", str(tmp_path / "o")])
  assert last == "PROBE 2 []" and "--data and --out are required" in proc.stderr
  proc, last = cli_probe.probe(["train", "grasp", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "o")])
  assert last == "PROBE 2 []"
  assert proc.stderr.strip().splitlines() == [
      f"msmem train grasp: error: no dataset at --data {tmp_path / 'none'} (no manifest.json); make one with msmem "
      f"generate actions --skill grasp"
  ]
  proc, last = cli_probe.probe(
      ["train", "push", "--data",
       str(tmp_path), "--out",
       str(tmp_path / "o"), "--init",
       str(tmp_path / "nothing")])
  assert last == "PROBE 2 []" and "--init" in proc.stderr and "no such sigma_o checkpoint" in proc.stderr
  (tmp_path / "manifest.json").write_text("{}")
  held = tmp_path / "held"
  held.mkdir()
  (held / "config.json").write_text("{}")
  proc, last = cli_probe.probe(["train", "push", "--data", str(tmp_path), "--out", str(held)])
  assert last == "PROBE 2 []" and "already holds a run" in proc.stderr and "--resume" in proc.stderr
  proc, last = cli_probe.probe(["train", "push", "--data", str(tmp_path), "--out", str(held), "--steps", "0"])
  assert last == "PROBE 2 []" and "--steps must be positive" in proc.stderr
  proc, last = cli_probe.probe(["train", "push", "--data", str(tmp_path), "--out", str(held), "--voxel-focus", "0"])
  assert last == "PROBE 2 []" and "--voxel-focus must be > 0, got 0.0" in proc.stderr


def test_cli_trains_and_resumes(sigma_o_dir, tmp_path, capsys, monkeypatch):
  data = tmp_path / "data"
  data.mkdir()
  (data / "manifest.json").write_text("{}")
  opened = []

  def open_fake(root):
    opened.append(root)
    return FakeActions("push", n=8)

  monkeypatch.setitem(sys.modules, "msmem_jax.data.action_data", types.SimpleNamespace(ActionDataset=open_fake))
  spec = T.ACTION_TRAIN_PRESETS["cpu"]
  monkeypatch.setitem(
      T.ACTION_TRAIN_PRESETS, "cpu",
      dict(
          spec, train=dict(spec["train"], total_steps=4, warmup_steps=1, batch_size=2, eval_every=2, eval_batches=1,
                           log_every=2, checkpoint_every=2)))
  out = str(tmp_path / "run")
  argv = [
      "train", "push", "--data",
      str(data), "--out", out, "--init", sigma_o_dir, "--no-progress", "--cache", "", "--val-fraction", "0.25"
  ]
  assert cli.main(argv + ["--steps", "2"]) == 0
  assert cli.main(argv) == 2 and "already holds a run" in capsys.readouterr().err
  assert cli.main(argv + ["--resume"]) == 0
  summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert (summary["start_step"], summary["step"]) == (2, 4) and "val_changed_iou" in summary
  assert opened == [os.path.abspath(str(data))] * 2
  record = json.load(open(os.path.join(out, "config.json"), encoding="utf-8"))
  assert [c["resume"] for c in record["commands"]] == [False, True]
  assert record["command"].startswith("msmem train push --data")
  assert isinstance(M.load_action_cnabu(out), M.ActionCNABU)
