"""FE-vMF's inputs, proposer and training (`msmem_jax.models.fevmf`, `msmem_jax.train.grasp`, ``msmem train fevmf``).

Against independent references: the input features and grid coordinates against a numpy computation, the
proposer's non-maximum suppression against a brute-force loop, the augmentation against scipy's rotations; the
data job's belief features against the belief fused again from its views; the loss falls on one batch; a run's
checkpoint loads (`load_fevmf`, `export`) as a proposer equal to the trained module; a stopped run resumes to the
parameters of an uninterrupted one; a corrupt checkpoint is an error; the command line's help and refusals.
"""

import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx
from scipy.spatial.transform import Rotation

import cli_probe  # tests/: msmem in a fresh interpreter, with the heavy modules it loaded

from msmem_jax import cli
from msmem_jax.belief import Belief, integrate_observation, uniform_prior
from msmem_jax.data import grasp_data as gd
from msmem_jax.data.shards import ShardedDataset
from msmem_jax.geometry.camera import ViewPool
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.grasp.fpp import SurfacePoints, board_voxels
from msmem_jax.models import fevmf as F
from msmem_jax.models.ptv3 import PTv3Config
from msmem_jax.robot.workspace import ShelfSpec
from msmem_jax.sim.render import CastConfig, render_views
from msmem_jax.train import checkpoint as ckpt
from msmem_jax.train import export
from msmem_jax.train import grasp as T

#: A backbone small enough for seconds-scale tests (2 stages).
TINY_NET = F.FEVMFConfig(backbone=PTv3Config(enc_depths=(1, 1), enc_channels=(8, 16), enc_heads=(1, 2), dec_depths=(1,),
                                             dec_channels=(8,), dec_heads=(1,), patch_size=32), head_hidden=16)
GRID = GridSpec.preset("small")


def _tiny_train(**kw):
  base = dict(total_steps=8, warmup_steps=1, eval_every=4, eval_batches=1, log_every=2, checkpoint_every=2,
              batch_size=2, progress=False)
  base.update(kw)
  return T.FEVMFTrainConfig.preset("cpu", **base)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
  """4 scenes of FPP surface points with their belief features (the tiny data preset, UGS's surface rule)."""
  out = str(tmp_path_factory.mktemp("grasps") / "fpp")
  cfg = gd.GraspDataConfig.tiny(source="fpp", fpp_stride=40, num_points=256, num_scenes=4, shard_size=2)
  gd.generate_grasp_data(out, cfg, seed=1000, progress=False)
  return out


@pytest.fixture(scope="module")
def arrays(data_dir):
  ds = ShardedDataset(data_dir)
  return ds.load(), ds.config


@pytest.fixture(autouse=True)
def _small_network(monkeypatch):
  """Every run in this file trains the tiny backbone (the cpu preset's is 0.3 M parameters)."""
  monkeypatch.setattr(T.FEVMFTrainConfig, "network", lambda self: TINY_NET)


# ------------------------------------------------------------------------------------------------------ inputs
def test_fevmf_config_round_trips_through_json():
  for cfg in (F.FEVMFConfig(), TINY_NET, F.FEVMFConfig(backbone=PTv3Config.paper(), kappa_max=50.0)):
    assert F.FEVMFConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
  with pytest.raises(ValueError, match="unknown field"):
    F.FEVMFConfig.from_dict({"heads": 3})
  with pytest.raises(ValueError, match="backbone.*unknown field"):
    F.FEVMFConfig.from_dict({"backbone": {"widths": [1]}})


def test_point_features_against_numpy():
  rng = np.random.default_rng(3)
  pts = GRID.lower + rng.uniform(-0.02, 1.02, (40, 3)) * GRID.extent  # some just outside the grid
  normals = rng.normal(size=(40, 3))
  occ, unc = rng.uniform(size=40), rng.uniform(size=40)
  valid = rng.uniform(size=40) < 0.8
  coord, feats = F.point_features(pts, normals, occ, unc, valid, GRID)
  want_ijk = np.clip(np.floor((pts - GRID.lower) / GRID.voxel_size), 0, np.array(GRID.shape) - 1)
  want = np.concatenate([2 * (pts - GRID.lower) / GRID.extent - 1, normals, occ[:, None], unc[:, None]], 1)
  np.testing.assert_array_equal(np.asarray(coord)[valid], want_ijk[valid])
  np.testing.assert_allclose(np.asarray(feats)[valid], want[valid], rtol=1e-5, atol=1e-6)
  assert not np.asarray(feats)[~valid].any() and not np.asarray(coord)[~valid].any()
  assert feats.shape[-1] == F.N_FEATURES


def test_surface_inputs_read_the_belief_at_each_voxel():
  rng = np.random.default_rng(4)
  occ = rng.uniform(1.0, 20.0, GRID.shape + (2,)).astype(np.float32)
  belief = Belief(jnp.asarray(occ), uniform_prior(GRID, 3).semantic)
  flat = rng.choice(GRID.num_voxels, 30, replace=False)
  ijk = np.stack(np.unravel_index(flat, GRID.shape), -1)
  surf = SurfacePoints(jnp.asarray(GRID.lower + (ijk + 0.5) * GRID.voxel_size, jnp.float32),
                       jnp.asarray(rng.normal(size=(30, 3)), jnp.float32), jnp.asarray(flat, jnp.int32),
                       jnp.ones(30, bool))
  coord, feats, valid = F.surface_inputs(belief, GRID, surf)
  a, b = occ[..., 0][tuple(ijk.T)], occ[..., 1][tuple(ijk.T)]
  np.testing.assert_array_equal(np.asarray(coord), ijk)
  np.testing.assert_allclose(np.asarray(feats)[:, 6], a / (a + b), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(feats)[:, 7], 2 / (a + b), rtol=1e-5)
  assert np.asarray(valid).all()


# ---------------------------------------------------------------------------------------------------- proposer
def _greedy_nms(score, pts, valid, k, r):
  score = np.where(valid, score, -np.inf)
  chosen = []
  alive = np.isfinite(score)
  for _ in range(k):
    if not alive.any():
      break
    j = int(np.argmax(np.where(alive, score, -np.inf)))
    chosen.append(j)
    alive &= np.linalg.norm(pts - pts[j], axis=1) > r
  return chosen


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_select_points_matches_a_brute_force_greedy_suppression(seed):
  rng = np.random.default_rng(seed)
  pts = rng.uniform(0, 0.1, (60, 3)).astype(np.float32)
  score = rng.uniform(size=60).astype(np.float32)
  valid = rng.uniform(size=60) < 0.7
  idx, ok = F.select_points(score, pts, valid, 12, 0.03)
  want = _greedy_nms(score, pts, valid, 12, 0.03)
  assert np.asarray(idx)[np.asarray(ok)].tolist() == want
  assert int(np.sum(ok)) == len(want)


def _surface(n=200, seed=0):
  rng = np.random.default_rng(seed)
  flat = np.sort(rng.choice(GRID.num_voxels, n, replace=False))
  ijk = np.stack(np.unravel_index(flat, GRID.shape), -1)
  pts = GRID.lower + (ijk + 0.5) * GRID.voxel_size
  return SurfacePoints(jnp.asarray(pts, jnp.float32), jnp.asarray(rng.normal(size=(n, 3)), jnp.float32),
                       jnp.asarray(flat, jnp.int32), jnp.asarray(rng.uniform(size=n) < 0.9))


def test_proposer_turns_the_best_points_into_contact_grasps():
  module = F.FEVMF(TINY_NET, rngs=nnx.Rngs(1))
  cfg = F.FEVMFProposerConfig(capacity=8, min_affordance=0.0, contact_offset=0.004)
  prop, params = F.fevmf_proposer(module, cfg, GRID)
  belief, surf = uniform_prior(GRID, 3), _surface()
  buf = prop(params, belief, GRID, surf, jax.random.key(0))
  d = prop.distributions(params, belief, GRID, surf)
  mass = np.asarray((d.alpha - 1) / (d.alpha + d.beta))
  want = _greedy_nms(mass, np.asarray(surf.points), np.asarray(surf.valid), 8, 1.5 * GRID.voxel_size)
  assert int(np.sum(buf.valid)) == len(want) == 8
  pts = np.asarray(surf.points)[want]
  np.testing.assert_allclose(np.asarray(buf.contact), pts - 0.004 * np.asarray(d.mu_b)[want], atol=1e-6)
  for name in ("width", "kappa_b", "alpha", "beta"):
    np.testing.assert_allclose(np.asarray(getattr(buf, name)), np.asarray(getattr(d, name))[want], rtol=1e-6)
  # the weights are traced: other weights reuse the compiled program
  traces = []

  def call(p, b, s):
    traces.append(1)
    return prop(p, b, GRID, s, jax.random.key(0))

  jitted = jax.jit(call)
  jitted(params, belief, surf)
  other = nnx.split(F.FEVMF(TINY_NET, rngs=nnx.Rngs(2)))[1]
  out = jitted(other, belief, surf)
  assert len(traces) == 1 and not np.allclose(np.asarray(out.width), np.asarray(buf.width))
  with pytest.raises(ValueError, match="trained on the grid"):
    prop(params, uniform_prior(GridSpec.preset("tiny"), 3), GridSpec.preset("tiny"), surf, jax.random.key(0))


def test_min_affordance_leaves_low_confidence_points_out():
  module = F.FEVMF(TINY_NET, rngs=nnx.Rngs(1))
  prop, params = F.fevmf_proposer(module, F.FEVMFProposerConfig(capacity=16, min_affordance=0.999), GRID)
  buf = prop(params, uniform_prior(GRID, 3), GRID, _surface(), jax.random.key(0))
  assert not np.asarray(buf.valid).any()  # an untrained head is never that sure


# -------------------------------------------------------------------------------------------------------- data
def test_fpp_data_features_are_those_of_the_belief_fused_again(arrays):
  """Re-fuse one scene's views with the job's rules, take the belief at the stored points: the stored features."""
  data, record = arrays
  cfg = gd.GraspDataConfig.tiny(source="fpp", fpp_stride=40, num_points=256, num_scenes=4, shard_size=2)
  j = 1
  scene = jax.tree.map(lambda x: jnp.asarray(x[j]), dict(class_id=data["scene_class_id"], pos=data["scene_pos"],
                                                         quat=data["scene_quat"], valid=data["scene_valid"]))
  res = gd.build_resources(1000, cfg)
  from msmem_jax.sim.types import Scene  # pylint: disable=import-outside-toplevel

  sc = Scene(**scene)
  views = data["view_ids"][j][data["view_ids"][j] >= 0]
  pool = ViewPool.default(stride=cfg.view_stride)
  sub = pool.replace(poses=pool.poses[views], origins=pool.origins[views], directions=pool.directions[views],
                     depth_factor=pool.depth_factor[views])
  depth, cls = render_views(sc, sub, res.library, res.shelf, cfg.far, True, CastConfig())
  grid = GridSpec.preset(cfg.grid)
  bel = uniform_prior(grid, res.library.n_classes)
  for v in range(len(views)):
    bel = integrate_observation(bel, depth[v], cls[v], pool.intrinsics, pool.poses[views[v]], grid,
                                cfg.fpp_observation, stride=cfg.view_stride)
  mask = data["point_mask"][j]
  pts = data["points"][j][mask]
  a, b = (np.asarray(grid.values_at(bel.occupancy[..., i], jnp.asarray(pts), 0.0)) for i in (0, 1))
  np.testing.assert_allclose(data["point_occ"][j][mask], a / (a + b), rtol=1e-5)
  np.testing.assert_allclose(data["point_uncertainty"][j][mask], 2 / (a + b), rtol=1e-5)
  assert (data["point_occ"][j][mask] >= cfg.fpp_threshold).all()
  assert np.allclose(np.linalg.norm(data["point_normal"][j][mask], axis=1), 1.0, atol=1e-4)
  ijk = np.floor((pts - grid.lower) / grid.voxel_size).astype(int)
  assert not board_voxels(grid, ShelfSpec())[tuple(ijk.T)].any()  # UGS's rule: boards are not surface
  assert T.dataset_grid(record) == grid


def test_data_without_features_is_refused(tmp_path):
  data = {k: np.zeros((3, 8, 3) if k in ("points", "approach", "baseline") else (3, 8)) for k in T.EXAMPLE_KEYS}
  data["scene_index"] = np.arange(3)
  del data["point_occ"]
  with pytest.raises(ValueError, match="preset small"):
    T.train_fevmf((data, {"data": {"grid": "small"}}), str(tmp_path / "run"), _tiny_train())


# ------------------------------------------------------------------------------------------------ augmentation
@pytest.mark.parametrize("seed", [0, 1])
def test_augmentation_is_the_rigid_motion_scipy_gives(seed):
  rng = np.random.default_rng(seed)
  batch = {k: jnp.asarray(rng.normal(size=(3, 10, 3)), jnp.float32) for k in ("points", "point_normal", "approach",
                                                                              "baseline")}
  batch["q"] = jnp.ones((3, 10), bool)
  key = jax.random.key(seed)
  out = T.augment(batch, key, GRID, 20.0, 0.5, 0.0)
  centre = GRID.lower + 0.5 * GRID.extent
  for i in range(3):
    # recover the motion from the normals, check it is a rotation about z (possibly mirrored in x) within ±20°
    m, *_ = np.linalg.lstsq(np.asarray(batch["point_normal"][i]), np.asarray(out["point_normal"][i]), rcond=None)
    r = m.T
    flip = np.sign(np.linalg.det(r))
    rot = r @ np.diag([flip, 1, 1])
    angle = Rotation.from_matrix(rot).as_rotvec()
    assert abs(angle[0]) < 1e-4 and abs(angle[1]) < 1e-4 and abs(np.degrees(angle[2])) <= 20.0 + 1e-3
    for k in ("approach", "baseline"):
      np.testing.assert_allclose(np.asarray(out[k][i]), np.asarray(batch[k][i]) @ r.T, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out["points"][i]), centre + (np.asarray(batch["points"][i]) - centre) @ r.T,
                               atol=1e-5)
  assert out["q"] is batch["q"]
  same = T.augment(batch, key, GRID, 0.0, 0.0, 0.0)
  for k in ("points", "point_normal", "approach", "baseline"):
    np.testing.assert_allclose(np.asarray(same[k]), np.asarray(batch[k]), atol=1e-6)


# ---------------------------------------------------------------------------------------------------- training
def test_loss_falls_when_overfitting_one_batch(arrays):
  data, _ = arrays
  batch = {k: jnp.asarray(data[k][:2]) for k in T.EXAMPLE_KEYS}
  loss_fn = T.FEVMFLoss(GRID, _tiny_train())
  model = F.FEVMF(TINY_NET, rngs=nnx.Rngs(0))
  graphdef, params = nnx.split(model, nnx.Param)
  tx = optax.adam(3e-3)
  opt = tx.init(params)

  @jax.jit
  def step(params, opt):
    (loss, _), g = jax.value_and_grad(lambda p: loss_fn(nnx.merge(graphdef, p), batch, 0, jax.random.key(0)),
                                      has_aux=True)(params)
    up, opt = tx.update(g, opt, params)
    return optax.apply_updates(params, up), opt, loss

  losses = []
  for _ in range(25):
    params, opt, loss = step(params, opt)
    losses.append(float(loss))
  assert np.isfinite(losses).all()
  assert losses[-1] < 0.7 * losses[0]


def test_run_checkpoint_loads_and_exports_as_the_trained_proposer(arrays, data_dir, tmp_path):
  out = str(tmp_path / "run")
  result = T.train_fevmf(data_dir, out, _tiny_train(), open_dataset=ShardedDataset, val_fraction=0.25, steps=4)
  assert ckpt.steps(os.path.join(out, "checkpoints")) == [2, 4]
  record = json.load(open(os.path.join(out, "config.json"), encoding="utf-8"))
  assert record["data"]["train_scenes"] == 3 and record["data"]["val_scenes"] == 1
  assert record["model"]["model"] == F.CHECKPOINT_MODEL and record["model"]["grid"] == GRID.to_dict()
  rows = [r for r in result.rows if r.get("val_loss") is not None]
  assert rows and {"val_recall", "val_cos_baseline", "val_width_error"} <= set(rows[-1])
  graphdef = nnx.split(F.FEVMF(TINY_NET, rngs=nnx.Rngs(0)), nnx.Param)[0]
  trained = nnx.merge(graphdef, result.state.params)
  surf, belief = _surface(seed=5), uniform_prior(GRID, 3)
  want = F.fevmf_proposer(trained, grid=GRID)
  exported = export.export_checkpoint(out, str(tmp_path / "export"))
  assert os.path.isfile(os.path.join(tmp_path, "export", export.TRAINING_MD))
  assert "msmem generate grasps" in open(os.path.join(tmp_path, "export", export.TRAINING_MD)).read()
  for path in (out, exported):
    prop, params = F.load_fevmf(path)
    assert prop.grid == GRID
    got = prop.distributions(params, belief, GRID, surf)
    ref = want[0].distributions(want[1], belief, GRID, surf)
    np.testing.assert_allclose(np.asarray(got.alpha), np.asarray(ref.alpha), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(got.mu_b), np.asarray(ref.mu_b), rtol=1e-6, atol=1e-7)


def test_resume_reaches_the_uninterrupted_parameters(data_dir, tmp_path):
  cfg = _tiny_train(total_steps=4)
  whole = T.train_fevmf(data_dir, str(tmp_path / "whole"), cfg, open_dataset=ShardedDataset, val_fraction=0.25)
  part = str(tmp_path / "part")
  T.train_fevmf(data_dir, part, cfg, open_dataset=ShardedDataset, val_fraction=0.25, steps=2)
  with pytest.raises(ValueError, match="already holds a run"):
    T.train_fevmf(data_dir, part, cfg, open_dataset=ShardedDataset, val_fraction=0.25)
  resumed = T.train_fevmf(data_dir, part, cfg, open_dataset=ShardedDataset, val_fraction=0.25, resume=True)
  for a, b in zip(jax.tree.leaves(whole.state.params), jax.tree.leaves(resumed.state.params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  with pytest.raises(ValueError, match="another"):
    T.train_fevmf(data_dir, part, cfg, open_dataset=ShardedDataset, val_fraction=0.25, resume=True, seed=3)


def test_a_corrupt_checkpoint_is_an_error(data_dir, tmp_path):
  out = str(tmp_path / "run")
  T.train_fevmf(data_dir, out, _tiny_train(), open_dataset=ShardedDataset, val_fraction=0.25, steps=2)
  step = ckpt.checkpoint_path(os.path.join(out, "checkpoints"), 2)
  victim = max((os.path.join(r, n) for r, _, names in os.walk(os.path.join(step, "state")) for n in names),
               key=os.path.getsize)
  with open(victim, "r+b") as f:
    f.seek(os.path.getsize(victim) // 2)
    f.write(b"\x00garbage\x00")
  with pytest.raises(ValueError):
    F.load_fevmf(out)
  with open(os.path.join(step, ckpt.CONFIG_NAME), "w", encoding="utf-8") as f:
    json.dump({"model": "ObservationCNABU"}, f)
  with pytest.raises(ValueError, match="not an FEVMF checkpoint"):
    F.load_fevmf(step)


def test_load_without_a_checkpoint_says_how_to_train_one(tmp_path, monkeypatch):
  monkeypatch.setattr(F, "DEFAULT_CHECKPOINT", str(tmp_path / "none"))
  with pytest.raises(FileNotFoundError, match="msmem train fevmf"):
    F.load_fevmf()


# ----------------------------------------------------------------------------------------------------- CLI
def test_cli_help_and_refusals_before_jax_loads(data_dir, tmp_path):
  proc, last = cli_probe.probe(["train", "fevmf", "--help"])
  assert last == "PROBE 0 []", proc.stderr
  text = " ".join(proc.stdout.split())
  assert "--data DIR" in text and "--resume" in text and "(default: cpu)" in text
  proc, last = cli_probe.probe(["train", "fevmf", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "o")])
  assert last == "PROBE 2 []"
  assert proc.stderr.strip().splitlines() == [
      f"msmem train fevmf: error: no dataset at --data {tmp_path / 'none'} (no manifest.json); make one with msmem "
      f"generate grasps --preset small"
  ]
  held = tmp_path / "held"
  held.mkdir()
  (held / "metrics.jsonl").write_text("")
  proc, last = cli_probe.probe(["train", "fevmf", "--data", data_dir, "--out", str(held)])
  assert last == "PROBE 2 []" and "already holds a run" in proc.stderr and "--resume" in proc.stderr


def test_cli_trains_and_resumes(data_dir, tmp_path, capsys, monkeypatch):
  monkeypatch.setitem(T.FEVMF_TRAIN_PRESETS, "cpu", dict(T.FEVMF_TRAIN_PRESETS["cpu"], train=dict(
      T.FEVMF_TRAIN_PRESETS["cpu"]["train"], total_steps=4, warmup_steps=1, batch_size=2, eval_every=2,
      eval_batches=1, log_every=2, checkpoint_every=2)))
  out = str(tmp_path / "run")
  argv = ["train", "fevmf", "--data", data_dir, "--out", out, "--no-progress", "--cache", "", "--val-fraction", "0.25"]
  assert cli.main(argv + ["--steps", "2"]) == 0
  assert cli.main(argv) == 2 and "already holds a run" in capsys.readouterr().err
  assert cli.main(argv + ["--resume"]) == 0
  summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert (summary["start_step"], summary["step"]) == (2, 4) and "val_recall" in summary
  record = json.load(open(os.path.join(out, "config.json"), encoding="utf-8"))
  assert [c["resume"] for c in record["commands"]] == [False, True]
  shutil.rmtree(out)


# ------------------------------------------------------------------------------------------------- calibration
def test_calibrate_affordance_keeps_the_evidence_and_maps_the_mean():
  rng = np.random.default_rng(7)
  a, b = rng.uniform(1, 10, 50), rng.uniform(1, 10, 50)
  a2, b2 = F.calibrate_affordance(a, b, 0.7, -1.2)
  np.testing.assert_allclose(np.asarray(a2 + b2), a + b, rtol=1e-5)
  logit = np.log(a / b)
  np.testing.assert_allclose(np.asarray(a2 / (a2 + b2)), 1 / (1 + np.exp(-(logit + 1.2) / 0.7)), rtol=1e-5)
  a1, b1 = F.calibrate_affordance(a, b, 1.0, 0.0)
  np.testing.assert_allclose(np.asarray(a1), a, rtol=1e-5)


def test_affordance_fit_is_the_maximum_likelihood_logistic_regression():
  from scipy.optimize import minimize  # pylint: disable=import-outside-toplevel

  from msmem_jax.eval.grasps import fit_affordance_calibration  # pylint: disable=import-outside-toplevel

  rng = np.random.default_rng(11)
  q = rng.uniform(0.05, 0.6, 300)
  x = np.log(q / (1 - q))
  y = rng.uniform(size=300) < 1 / (1 + np.exp(-(2.0 * x + 1.5)))  # true slope 2, intercept 1.5
  fit = fit_affordance_calibration(q, y, l2=0.0)

  def nll(w):
    z = w[0] * x + w[1]
    return np.sum(np.logaddexp(0, z) - y * z)

  ref = minimize(nll, np.zeros(2), method="BFGS").x
  np.testing.assert_allclose([1 / fit["affordance_temperature"], -fit["affordance_bias"] / fit["affordance_temperature"]],
                             ref, rtol=1e-4, atol=1e-4)
  assert fit["ece_after"] <= fit["ece_before"] + 1e-9
  with pytest.raises(ValueError, match="both outcomes"):
    fit_affordance_calibration(q, np.ones(300, bool))
  with pytest.raises(ValueError, match="does not rank"):
    fit_affordance_calibration(q, ~(x > np.median(x)))  # successes where E[q] is low


def test_a_checkpoint_calibration_is_applied_by_load_fevmf(data_dir, tmp_path):
  out = str(tmp_path / "run")
  T.train_fevmf(data_dir, out, _tiny_train(), open_dataset=ShardedDataset, val_fraction=0.25, steps=2)
  cal = dict(affordance_temperature=0.5, affordance_bias=-2.0, grasps=10, successful=4, ece_before=0.3,
             ece_after=0.1, seeds=[1000, 1001])
  path = export.export_checkpoint(out, str(tmp_path / "export"), calibration=cal)
  prop, params = F.load_fevmf(path)
  assert (prop.config.affordance_temperature, prop.config.affordance_bias) == (0.5, -2.0)
  raw, _ = F.load_fevmf(path, calibrated=False)
  assert (raw.config.affordance_temperature, raw.config.affordance_bias) == (1.0, 0.0)
  assert "Platt scaling" in open(os.path.join(tmp_path, "export", export.TRAINING_MD)).read()
  surf, belief = _surface(seed=6), uniform_prior(GRID, 3)
  loose = lambda p: dataclasses.replace(p, config=dataclasses.replace(p.config, min_affordance=0.0))  # noqa: E731
  got = loose(prop)(params, belief, GRID, surf, jax.random.key(0))
  d = raw.distributions(params, belief, GRID, surf)
  a2, b2 = F.calibrate_affordance(d.alpha, d.beta, 0.5, -2.0)
  idx = np.asarray(F.select_points((a2 - 1) / (a2 + b2), surf.points, surf.valid, prop.config.capacity,
                                   1.5 * GRID.voxel_size)[0])
  np.testing.assert_allclose(np.asarray(got.alpha)[np.asarray(got.valid)], np.asarray(a2)[idx][np.asarray(got.valid)],
                             rtol=1e-5)
