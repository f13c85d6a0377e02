"""Choosing σ_o (msmem_jax.eval.predictors), exporting weights for shipping (msmem_jax.train.export), and the
checkpoint that ships with the package."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest
from flax import nnx

from msmem_jax import cli, configs
from msmem_jax.eval import predictors as P
from msmem_jax.eval.episodes import EPISODE_PREDICTOR, run_episodes
from msmem_jax.models import cnabu
from msmem_jax.train import checkpoint as ckpt
from msmem_jax.train import export
from msmem_jax.train.observation import model_config


@pytest.fixture(scope="module")
def tiny():
  return configs.get("tiny")


def _train_like_checkpoint(folder, grid, intrinsics, stride, step=7, seed=3):
  """A checkpoint as `loop.fit` writes it: params, an optimiser-like state and a counter."""
  spec = cnabu.CNABUConfig.preset("tiny", grid=grid)
  module = cnabu.ObservationCNABU(spec, rngs=nnx.Rngs(seed))
  params = nnx.state(module, nnx.Param)
  opt = jax.tree.map(lambda x: np.full(x.shape, 0.5, np.float32), params)
  state = {"params": params, "opt_state": {"mu": opt}, "step": np.int64(step)}
  path = ckpt.save(os.path.join(folder, "checkpoints"), step, state, model_config(spec, grid, intrinsics, stride))
  with open(os.path.join(folder, "config.json"), "w") as f:
    json.dump(dict(commands=[dict(command="msmem train observation --data D --out R", time="t")],
                   data=dict(scenes=4, seed=1000, train_scenes=3, val_scenes=1, views_per_scene=4), parameters=1), f)
  with open(os.path.join(folder, "metrics.jsonl"), "w") as f:
    for s in (1, step):
      f.write(json.dumps(dict(step=s, loss=1.0 / s, train_occupied_iou=0.1 * s, samples_per_s=2.0 * s,
                              wall_time_s=10.0 * s)) + "\n")
  return params, path


def test_export_writes_the_weights_alone_and_they_load_bit_exactly(tmp_path, tiny):
  ep = tiny.episode
  params, source = _train_like_checkpoint(str(tmp_path / "run"), ep.grid, ep.intrinsics, ep.obs_stride)
  out = tmp_path / "ship"
  written = export.export_checkpoint(str(tmp_path / "run"), str(out))
  manifest = ckpt.read_manifest(written)
  assert manifest["step"] == 7
  assert all(e["path"].startswith("['params']") for e in manifest["leaves"])  # no optimiser state, no counter
  assert ckpt.load_config(written) == ckpt.load_config(source)
  pred, loaded = cnabu.LearnedPredictor.load(str(out))
  for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(loaded)):
    assert np.asarray(a).dtype == np.asarray(b).dtype and np.array_equal(np.asarray(a), np.asarray(b))
  rec = json.loads((out / export.TRAINING_JSON).read_text())
  assert rec["step"] == 7 and rec["wall_time_s"] == 70.0 and rec["samples_per_s"] == 14.0  # rows after the first
  assert rec["commands"][0]["command"].startswith("msmem train observation")
  assert "msmem train observation --data D --out R" in (out / export.TRAINING_MD).read_text()
  # a second export replaces the first: one step folder
  export.export_checkpoint(str(tmp_path / "run"), str(out))
  assert sorted(n for n in os.listdir(out) if n.startswith("step_")) == ["step_00000007"]


def test_export_refusals(tmp_path, tiny):
  ep = tiny.episode
  with pytest.raises(FileNotFoundError, match="no checkpoint"):
    export.export_checkpoint(str(tmp_path / "empty"), str(tmp_path / "o"))
  _train_like_checkpoint(str(tmp_path / "run"), ep.grid, ep.intrinsics, ep.obs_stride)
  with pytest.raises(ValueError, match="over the limit"):
    export.export_checkpoint(str(tmp_path / "run"), str(tmp_path / "o2"), max_bytes=1000)
  assert not [n for n in os.listdir(tmp_path / "o2") if n.startswith("step_")]
  ckpt.save(str(tmp_path / "other" / "checkpoints"), 1, {"params": {"w": np.zeros(2, np.float32)}}, {"model": "MLP"})
  with pytest.raises(ValueError, match="not a checkpoint of a network"):
    export.export_checkpoint(str(tmp_path / "other"), str(tmp_path / "o3"))


def test_shipped_checkpoint_is_found_by_its_grid(tmp_path, monkeypatch, tiny):
  small = configs.get("small")
  ep = tiny.episode
  root = tmp_path / "checkpoints"
  monkeypatch.setattr(cnabu, "DEFAULT_CHECKPOINT", str(root / "sigma_o_small"))
  assert P.shipped_checkpoints() == [] and P.default_predictor(ep.grid) == "geometric"
  with pytest.raises(P.CheckpointMissing, match="msmem train observation"):
    P.resolve_predictor("learned", None, ep)
  _train_like_checkpoint(str(tmp_path / "run"), ep.grid, ep.intrinsics, ep.obs_stride)
  export.export_checkpoint(str(tmp_path / "run"), str(root / "sigma_o_tiny"))
  assert P.shipped_checkpoint(ep.grid) == str(root / "sigma_o_tiny")
  assert P.default_predictor(ep.grid) == "learned"
  assert P.shipped_checkpoint(small.grid) is None and P.default_predictor(small.grid) == "geometric"
  config, params, record = P.with_predictor(ep, "learned")
  assert isinstance(config.predictor, cnabu.LearnedPredictor) and config.predictor.geometric == ep.predictor
  assert record["source"] == "default" and record["predictor"] == "learned" and len(record["params_sha256"]) == 64
  assert config.grid == ep.grid and params is not None


def test_a_checkpoint_of_another_grid_is_refused(tmp_path, tiny):
  ep = tiny.episode
  _train_like_checkpoint(str(tmp_path / "run"), ep.grid, ep.intrinsics, ep.obs_stride)
  with pytest.raises(ValueError, match=r"trained for the grid shape \(40, 20, 13\)"):
    P.resolve_predictor("learned", str(tmp_path / "run"), configs.get("small").episode)
  name, pred, params, record = P.resolve_predictor("learned", str(tmp_path / "run"), ep)
  assert name == "learned" and record["source"] == "checkpoint"
  assert P.resolve_predictor("geometric", None, ep) == ("geometric", ep.predictor, None, None)
  with pytest.raises(ValueError, match="learned predictor only"):
    P.resolve_predictor("geometric", str(tmp_path / "run"), ep)
  with pytest.raises(ValueError, match="predictor must be"):
    P.resolve_predictor("sonar", None, ep)


def test_learned_episode_without_weights_is_refused(tmp_path, tiny):
  ep = tiny.episode
  _train_like_checkpoint(str(tmp_path / "run"), ep.grid, ep.intrinsics, ep.obs_stride)
  config, params, _ = P.with_predictor(ep, "learned", str(tmp_path / "run"))
  with pytest.raises(ValueError, match="predictor_params"):
    run_episodes([0], tiny.scene, "ms-mem", 1, config)


def test_msmem_run_refuses_a_checkpoint_for_the_geometric_predictor_and_a_missing_one(tmp_path, capsys):
  with pytest.raises(SystemExit):
    cli.main(["run", "--predictor", "geometric", "--checkpoint", str(tmp_path), "--out", ""])
  assert "--checkpoint applies to --predictor learned only" in capsys.readouterr().err
  assert cli.main(["run", "--preset", "tiny", "--checkpoint", str(tmp_path / "none"), "--out", "", "--cache", ""]) == 2
  assert "no checkpoint at" in capsys.readouterr().err


def test_geometric_default_predictor_is_the_episode_one():
  assert configs.get("small").episode.predictor == EPISODE_PREDICTOR


def test_the_shipped_checkpoint_is_the_small_grid_default_and_loads():
  small = configs.get("small")
  path = P.shipped_checkpoint(small.grid)
  assert path == cnabu.DEFAULT_CHECKPOINT and P.default_predictor(small.grid) == "learned"
  size = sum(os.path.getsize(os.path.join(r, n)) for r, _, names in os.walk(path) for n in names)
  assert size <= export.MAX_BYTES
  notes = open(os.path.join(path, export.TRAINING_MD)).read()
  assert "msmem train observation" in notes and "Wall time" in notes
  pred, params = cnabu.LearnedPredictor.load()
  assert pred.module(params).config.nz == small.grid.shape[2]
  # one view of the empty shelf (depth from a plane) gives a finite belief: Dirichlet evidence above 1, positive
  # Beta evidence with α + β above 2 (the network's floor; the calibration keeps the total)
  from msmem_jax.belief import uniform_prior
  ep = small.episode
  pose = ep.pools().views.poses[ep.initial_view]
  h, w = ep.intrinsics.height // ep.obs_stride, ep.intrinsics.width // ep.obs_stride
  depth, labels = np.full((h, w), 0.6, np.float32), np.zeros((h, w), np.int32)
  out = jax.jit(lambda p, b: pred.observe(p, b, depth, labels, ep.intrinsics, pose, ep.grid, ep.obs_stride))(
      params, uniform_prior(ep.grid, 15))
  occ, sem = np.asarray(out.occupancy), np.asarray(out.semantic)
  assert np.all(np.isfinite(occ)) and np.all(np.isfinite(sem))
  assert occ.min() > 0 and occ.sum(-1).min() > 2.0 and sem.min() > 1.0
  assert pred.occupancy_temperature == json.load(open(os.path.join(path, export.TRAINING_JSON)))["calibration"][
      "temperature"]


# ------------------------------------------------------------------------------------------- calibration
def test_calibrate_occupancy_by_hand_and_its_inverse():
  occ = np.array([[3.0, 1.0], [1.0, 1.0], [1.5, 6.0], [40.0, 1.001]], np.float32)
  out = np.asarray(cnabu.calibrate_occupancy(occ, 0.5))
  # p = 3/4 → logit ln 3 → ×2 → q = 9/10; S = 4 → (3.6, 0.4); p = ½ stays; the side of ½ never changes
  np.testing.assert_allclose(out[0], [3.6, 0.4], rtol=1e-6)
  np.testing.assert_allclose(out[1], [1.0, 1.0], rtol=1e-6)
  np.testing.assert_allclose(out.sum(-1), occ.sum(-1), rtol=1e-6)
  assert np.all((out[:, 0] > out[:, 1]) == (occ[:, 0] > occ[:, 1]))
  q = out[2, 0] / out[2].sum()
  assert abs(q - 1 / (1 + (6.0 / 1.5)**2)) < 1e-6  # (β/α)^(1/T)
  back = np.asarray(cnabu.calibrate_occupancy(out, 2.0))
  np.testing.assert_allclose(back, occ, rtol=2e-4)
  np.testing.assert_allclose(np.asarray(cnabu.calibrate_occupancy(occ, 1.0)), occ, rtol=1e-6)


def test_occupancy_ece_equals_the_evaluation_metric():
  from msmem_jax.eval.metrics import beta_ece
  from msmem_jax.train.calibration import occupancy_ece

  rng = np.random.default_rng(5)
  for _ in range(3):
    a = rng.gamma(2.0, 3.0, (9, 7, 5)).astype(np.float32) + 0.2
    b = rng.gamma(2.0, 3.0, (9, 7, 5)).astype(np.float32) + 0.2
    truth = rng.random((9, 7, 5)) < a / (a + b)
    assert abs(occupancy_ece(a, b, truth) - float(beta_ece(a, b, truth))) < 1e-5


def _views(ep, n):
  pool = ep.pools().views.poses
  h, w = ep.intrinsics.height // ep.obs_stride, ep.intrinsics.width // ep.obs_stride
  ys = np.linspace(0.45, 0.75, w, dtype=np.float32)
  depth = np.stack([np.broadcast_to(ys[None] + 0.05 * k, (h, w)) for k in range(n)]).astype(np.float32)
  labels = np.stack([(np.arange(w)[None] // 7 % 3 * np.ones((h, 1), int)) for _ in range(n)]).astype(np.int32)
  return depth, labels, np.asarray(pool, np.float32)[[ep.initial_view, 10, 200][:n]]


def test_temperature_fit_matches_a_loop_over_the_predictor(tiny):
  from msmem_jax.belief import uniform_prior
  from msmem_jax.train.calibration import fit_occupancy_temperature, occupancy_ece

  ep = tiny.episode
  spec = cnabu.CNABUConfig.preset("tiny", grid=ep.grid)
  pred, params = cnabu.learned_predictor(cnabu.ObservationCNABU(spec, rngs=nnx.Rngs(4)))
  examples = []
  for k in range(2):
    depth, labels, poses = _views(ep, 3)
    truth = np.zeros(ep.grid.shape, bool)
    truth[..., :2 + k] = True
    examples.append(dict(depth=depth, labels=labels, poses=poses, occupancy=truth))
  temps = (0.5, 1.0, 1.5)
  fit = fit_occupancy_temperature(pred, params, examples, ep.grid, ep.intrinsics, ep.obs_stride, temps)
  want = []
  for t in temps:
    p_t = dataclasses.replace(pred, occupancy_temperature=t)
    step = jax.jit(lambda b, d, l, P, p_t=p_t: p_t.observe(params, b, d, l, ep.intrinsics, P, ep.grid, ep.obs_stride))
    eces = []
    for e in examples:
      b = uniform_prior(ep.grid, spec.n_classes)
      for v in range(3):
        b = step(b, e["depth"][v], e["labels"][v], e["poses"][v])
      eces.append(occupancy_ece(b.occupancy[..., 0], b.occupancy[..., 1], e["occupancy"]))
    want.append(np.mean(eces))
  np.testing.assert_allclose([r["ece"] for r in fit["table"]], want, rtol=1e-4, atol=1e-6)
  assert fit["temperature"] == temps[int(np.argmin(want))] and fit["uncalibrated_ece"] == pytest.approx(want[1])
  assert fit["scenes"] == 2
  with pytest.raises(ValueError, match="temperatures"):
    fit_occupancy_temperature(pred, params, examples, ep.grid, ep.intrinsics, ep.obs_stride, (0.0,))


def test_exported_calibration_is_applied_by_the_loader(tmp_path, tiny):
  ep = tiny.episode
  _train_like_checkpoint(str(tmp_path / "run"), ep.grid, ep.intrinsics, ep.obs_stride)
  cal = dict(temperature=0.7, ece=0.01, uncalibrated_ece=0.05, table=[], scenes=3)
  written = export.export_checkpoint(str(tmp_path / "run"), str(tmp_path / "ship"), calibration=cal)
  assert ckpt.load_config(written)["calibration"] == {"occupancy_temperature": 0.7}
  pred, _ = cnabu.LearnedPredictor.load(str(tmp_path / "ship"))
  assert pred.occupancy_temperature == 0.7
  assert "occupancy temperature T = 0.7" in (tmp_path / "ship" / export.TRAINING_MD).read_text()
  raw, _ = cnabu.LearnedPredictor.load(str(tmp_path / "run"))
  assert raw.occupancy_temperature == 1.0
  bad = dict(ckpt.load_config(written), calibration={"occupancy_temperature": -1})
  ckpt.save(str(tmp_path / "bad"), 1, {"params": nnx.state(raw.module(_), nnx.Param)}, bad)
  with pytest.raises(ValueError, match="occupancy_temperature"):
    cnabu.LearnedPredictor.load(str(tmp_path / "bad"))


# ------------------------------------------------------------------------------------------- grasp proposers
def _fevmf_checkpoint(folder, grid):
  from msmem_jax.models import fevmf  # pylint: disable=import-outside-toplevel
  from msmem_jax.models.ptv3 import PTv3Config  # pylint: disable=import-outside-toplevel

  net = fevmf.FEVMFConfig(backbone=PTv3Config(enc_depths=(1, 1), enc_channels=(8, 16), enc_heads=(1, 2),
                                              dec_depths=(1,), dec_channels=(8,), dec_heads=(1,), patch_size=32),
                          head_hidden=16)
  params = nnx.split(fevmf.FEVMF(net, rngs=nnx.Rngs(0)), nnx.Param)[1]
  return ckpt.save(str(folder), 1, {"params": params}, fevmf.model_config(net, grid))


def test_proposer_choices_and_refusals(tmp_path, tiny, monkeypatch):
  from msmem_jax.models import fevmf  # pylint: disable=import-outside-toplevel

  config, params, record = P.with_proposer(tiny.episode, "geometric")
  assert config.proposer is None and params is None and record is None
  with pytest.raises(ValueError, match="FE-vMF proposer only"):
    P.with_proposer(tiny.episode, "geometric", str(tmp_path))
  with pytest.raises(P.CheckpointMissing, match="msmem train fevmf"):
    P.with_proposer(tiny.episode, "fevmf", str(tmp_path / "none"))
  with pytest.raises(ValueError, match="one of"):
    P.with_proposer(tiny.episode, "antipodal")
  small = configs.get("small").episode
  path = _fevmf_checkpoint(tmp_path / "run" / "checkpoints", small.grid)
  # tiny plans its grasps on a 1 cm grasp belief: a network of the small grid is the one it can use
  coarse = dataclasses.replace(tiny.episode, grasp_grid=None, grasp_geometry=None)  # grasps planned at 2 cm
  with pytest.raises(ValueError, match="trained on the grid"):
    P.with_proposer(coarse, "fevmf", path)
  assert tiny.episode.grasp_planning_grid == small.grid and coarse.grasp_planning_grid == tiny.grid
  config, _, _ = P.with_proposer(tiny.episode, "fevmf", path)
  assert config.proposer.grid == small.grid
  config, params, record = P.with_proposer(small, "fevmf", str(tmp_path / "run"))
  assert isinstance(config.proposer, fevmf.FEVMFProposer) and config.proposer.grid == small.grid
  assert config.proposer.config.capacity == small.ugs.proposer.capacity  # as many hypotheses as the geometric one
  assert record["proposer"] == "fevmf" and record["source"] == "checkpoint" and record["sha256"]
  assert record["params_sha256"] == P.params_sha256(params)
  # the default: FE-vMF where a checkpoint ships for the grid
  monkeypatch.setattr(fevmf, "DEFAULT_CHECKPOINT", str(tmp_path / "shipped" / "fevmf_small"))
  assert P.default_proposer(small.grid) == "geometric"
  _fevmf_checkpoint(tmp_path / "shipped" / "fevmf_small", small.grid)
  assert P.default_proposer(small.grid) == "fevmf" and P.default_proposer(tiny.grid) == "geometric"
  assert P.resolve_proposer("fevmf", None, small)[3]["source"] == "default"
  with pytest.raises(P.CheckpointMissing, match="no FE-vMF checkpoint ships for this grid"):
    P.resolve_proposer("fevmf", None, coarse)


def test_the_shipped_fevmf_is_the_small_grid_default_and_loads():
  from msmem_jax.models import fevmf  # pylint: disable=import-outside-toplevel

  small = configs.get("small")
  path = P.shipped_proposer(small.grid)
  assert path == fevmf.DEFAULT_CHECKPOINT and P.default_proposer(small.grid) == "fevmf"
  assert P.default_proposer(configs.get("tiny").grid) == "geometric"
  size = sum(os.path.getsize(os.path.join(r, n)) for r, _, names in os.walk(path) for n in names)
  assert size <= export.MAX_BYTES
  notes = open(os.path.join(path, export.TRAINING_MD)).read()
  assert "msmem train fevmf" in notes and "msmem generate grasps" in notes and "Platt scaling" in notes
  prop, _ = fevmf.load_fevmf()
  cal = json.load(open(os.path.join(path, export.TRAINING_JSON)))["calibration"]
  assert prop.config.affordance_temperature == pytest.approx(cal["affordance_temperature"])
  assert prop.grid == small.grid


@pytest.fixture(scope="module")
def shipped_fevmf_on_box_worlds():
  """The shipped FE-vMF's hypotheses on beliefs of synthetic box shelves (3 views each, the small episode's
  geometric σ_o, UGS's surface rule): ``[(BoxWorld, GraspBuffer)]``."""
  from msmem_jax.belief import integrate_observation, uniform_prior  # pylint: disable=import-outside-toplevel
  from msmem_jax.grasp.fpp import frontier_point_projection  # pylint: disable=import-outside-toplevel
  from msmem_jax.models.fevmf import load_fevmf  # pylint: disable=import-outside-toplevel
  from msmem_jax.testing.synthetic import random_box_world, render_depth  # pylint: disable=import-outside-toplevel

  ep = configs.get("small").episode
  pools = ep.pools()
  prop, params = load_fevmf()
  propose = jax.jit(prop, static_argnums=2)
  out = []
  for seed in range(4):
    world = random_box_world(seed, n_objects=4, n_classes=15)
    belief = uniform_prior(ep.grid, 15)
    for view in (245, 100, 200):
      pose = pools.views.poses[view]
      depth, labels = render_depth(world, ep.intrinsics, pose, stride=ep.obs_stride)
      belief = integrate_observation(belief, depth, labels, ep.intrinsics, pose, ep.grid, ep.predictor.config.observation,
                                     stride=ep.obs_stride)
    surf = frontier_point_projection(belief, pools.fpp, ep.grid, jax.random.key(0), n_points=ep.ugs.fpp_points,
                                     threshold=ep.ugs.fpp_threshold, shelf=ep.shelf)
    out.append((world, propose(params, belief, ep.grid, surf, jax.random.key(0))))
  return out


@pytest.mark.parametrize("index", range(4))
def test_the_shipped_fevmf_closes_across_the_boxes_it_sees(shipped_fevmf_on_box_worlds, index):
  """Against the boxes' known geometry (not the simulator's scenes it was trained on): every confident hypothesis
  closes across one object box, along a face normal, opening at least as wide as the box and at most 2.5 cm more."""
  world, buf = shipped_fevmf_on_box_worlds[index]
  valid = np.asarray(buf.valid)
  assert valid.any()
  lo, hi, label = np.asarray(world.lower), np.asarray(world.upper), np.asarray(world.label)
  contact, b, w = np.asarray(buf.contact)[valid], np.asarray(buf.mu_b)[valid], np.asarray(buf.width)[valid]
  centre = contact + 0.5 * w[:, None] * b
  for c, d, width in zip(centre, b, w):
    inside = [i for i in range(len(lo)) if label[i] > 0 and np.all(c > lo[i] - 0.01) and np.all(c < hi[i] + 0.01)]
    assert len(inside) == 1, (c, inside)
    axis = int(np.argmax(np.abs(d[:2])))
    assert abs(d[axis]) > np.cos(np.radians(20))
    extent = (hi[inside[0]] - lo[inside[0]])[axis]
    assert extent - 0.005 <= width <= extent + 0.025
