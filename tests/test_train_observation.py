"""Training σ_o (`msmem_jax.train.observation`, ``msmem train observation``) on a tiny map dataset (3 scenes x 3
views, tiny preset): the recursive loss equals a hand-written loop over the views, it falls when one batch is
overfitted, the split and batches are deterministic, a run's checkpoint loads as a `LearnedPredictor` equal to
the trained model, the CNABU config round-trips through JSON, and the command line's help, refusals and resume."""

import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import cli_probe  # tests/: msmem in a fresh interpreter, with the heavy modules it loaded

from msmem_jax import cli, configs
from msmem_jax.belief import Belief, ObservationParams, uniform_prior
from msmem_jax.data import map_data as md
from msmem_jax.models.cnabu import (CNABUConfig, LearnedPredictor, ObservationCNABU,
                                    load_learned_predictor)
from msmem_jax.models.losses import cnabu_loss
from msmem_jax.models.observation import EncodingConfig, encode_observation
from msmem_jax.train import checkpoint as ckpt
from msmem_jax.train import loop
from msmem_jax.train import observation as T

#: One third of the 3 scenes: scene 2 validates, scenes 0 and 1 train (the tiny batch of 2).
VAL = 1 / 3


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
  """3 scenes x 3 views of the tiny preset in two shards (random views: the VPP planner is not needed here)."""
  out = str(tmp_path_factory.mktemp("maps") / "tiny")
  config = md.MapDataConfig.from_preset(configs.get("tiny"), num_scenes=3, shard_size=2, num_views=3, vpp_fraction=0.0)
  md.generate_map_data(out, config, seed=md.TRAIN_SEED_START, progress=False)
  return out


@pytest.fixture(scope="module")
def setup(data_dir):
  """The dataset, its spec, a tiny model (seed 0), the loss without augmentation and one training batch."""
  dataset = md.MapDataset(data_dir)
  spec = T.data_spec(dataset)
  config = T.ObservationTrainConfig.preset("tiny")
  cnabu = CNABUConfig.preset(config.model, grid=spec["grid"], n_classes=spec["n_classes"])
  model = ObservationCNABU(cnabu, rngs=nnx.Rngs(0))
  loss = T.ObservationLoss.from_config(config, spec["grid"], spec["intrinsics"], spec["obs_stride"])
  train_idx, _ = T.split_scenes(dataset, VAL)
  batch = T.SequenceBatches(dataset, train_idx, 2, seed=0, augment=False)(0, 0)
  return dict(dataset=dataset, spec=spec, config=config, model=model, loss=loss, batch=batch)


@pytest.fixture(scope="module")
def run(data_dir, tmp_path_factory):
  """A 2-step tiny run through the Python API: ``(out_dir, FitResult)``."""
  out = str(tmp_path_factory.mktemp("runs") / "sigma_o")
  result = T.train_observation(data_dir, out, "tiny", steps=2, val_fraction=VAL, seed=0, open_dataset=md.MapDataset,
                               progress=False)
  return out, result


# ------------------------------------------------------------------------------------------------ config
def test_cnabu_config_round_trips_through_json():
  configs_ = [
      CNABUConfig.preset("small"),
      CNABUConfig.preset("paper", n_classes=6, semantic_widths=(8, 16), activation="gelu", norm="group", norm_groups=4,
                         widths=(8, 16, 32, 64)),
      CNABUConfig(
          nz=7, encoding=EncodingConfig(propagate_free_up=False, fill_below_height=None,
                                        observation=ObservationParams(near=0.1, no_return_range=0.8,
                                                                      free_margin=0.004))),
  ]
  for c in configs_:
    d = json.loads(json.dumps(c.to_dict()))
    assert CNABUConfig.from_dict(d) == c
    assert hash(CNABUConfig.from_dict(d)) == hash(c)
  d = CNABUConfig.preset("tiny").to_dict()
  assert d["widths"] == [16, 32, 64] and d["encoding"]["observation"]["near"] == 0.07
  assert CNABUConfig.from_dict({"nz": 5}) == CNABUConfig(nz=5)
  with pytest.raises(ValueError, match="unknown field.*'depth'"):
    CNABUConfig.from_dict({**d, "depth": 3})
  with pytest.raises(ValueError, match="encoding.observation: unknown field"):
    CNABUConfig.from_dict({**d, "encoding": {"observation": {"w": 1}}})
  with pytest.raises(ValueError, match="'nz' is required"):
    CNABUConfig.from_dict({"n_classes": 4})
  with pytest.raises(ValueError, match="semantic_head"):
    CNABUConfig.from_dict({**d, "semantic_head": "mlp"})


def test_presets():
  for name in T.OBSERVATION_PRESETS:
    c = T.ObservationTrainConfig.preset(name)
    assert c.name == name and c.model == name and c.train.clip_norm == 0.5 and c.train.weight_decay == 0.0
  c = T.ObservationTrainConfig.preset("tiny", total_steps=30, progress=False, views=2, remat=True)
  assert (c.train.total_steps, c.train.progress, c.views, c.remat) == (30, False, 2, True)
  assert T.ObservationTrainConfig.preset("paper").train.learning_rate == 1e-4  # MEM
  assert json.loads(json.dumps(c.to_dict()))["train"]["total_steps"] == 30
  with pytest.raises(ValueError, match="unknown observation-training preset"):
    T.ObservationTrainConfig.preset("huge")
  with pytest.raises(ValueError, match="unknown .* field"):
    T.ObservationTrainConfig.preset("tiny", learning_rat=1.0)
  with pytest.raises(ValueError, match="views"):
    T.ObservationTrainConfig.preset("tiny", views=0)


# -------------------------------------------------------------------------------------------------- data
def test_split_and_batches_are_deterministic(setup):
  dataset = setup["dataset"]
  train_idx, val_idx = T.split_scenes(dataset, VAL)
  scene = lambda i: int(dataset.example(int(i), ["scene_index"])["scene_index"])
  assert [scene(i) for i in train_idx] == [0, 1] and [scene(i) for i in val_idx] == [2]
  assert len(T.split_scenes(dataset, 0.0)[1]) == 0
  assert len(T.split_scenes(dataset, 0.01)[1]) == 1  # at least one validation scene
  with pytest.raises(ValueError, match="val_fraction"):
    T.split_scenes(dataset, 1.0)

  src = T.SequenceBatches(dataset, np.arange(3), 2, seed=5, views=2)
  assert src.steps_per_epoch == 1
  a, b = src(3, 0), T.SequenceBatches(dataset, np.arange(3), 2, seed=5, views=2)(3, 0)
  assert set(a) == {"depth", "labels", "poses", "occupancy", "class_map", "index", "augment"}
  for k in a:
    np.testing.assert_array_equal(a[k], b[k])
  nx, ny, nz = setup["spec"]["grid"].shape
  h, w = configs.get("tiny").episode.intrinsics.ray_grid_shape(setup["spec"]["obs_stride"])
  assert a["depth"].shape == (2, 2, h, w) and a["depth"].dtype == np.float32
  assert a["poses"].shape == (2, 2, 4, 4) and a["occupancy"].shape == (2, nx, ny, nz)
  assert a["class_map"].shape == (2, nx, ny) and bool(a["augment"])
  for j, i in enumerate(a["index"]):
    ex = dataset.example(int(i))
    np.testing.assert_array_equal(a["depth"][j], ex["depth"][:2])
    np.testing.assert_array_equal(a["occupancy"][j], ex["occupancy"])
  orders = {tuple(src.order(e)) for e in range(8)}
  assert len(orders) > 1  # shuffled per epoch
  with pytest.raises(ValueError, match="out of range"):
    src(0, 1)
  with pytest.raises(ValueError, match="views=5"):
    T.SequenceBatches(dataset, np.arange(3), 2, views=5)(0, 0)


# -------------------------------------------------------------------------------------------------- loss
def _hand_written_loss(model, batch, loss, step):
  """The recursive loss as a plain Python loop over the views and scenes (eager; no scan, no vmap)."""
  c = model.config
  b, v = batch["depth"].shape[:2]
  prior = uniform_prior(loss.grid, c.n_classes)
  occ = jnp.stack([prior.occupancy] * b)
  sem = jnp.stack([prior.semantic] * b)
  losses = []
  for t in range(v):
    obs = [
        encode_observation(batch["depth"][i, t], batch["labels"][i, t], loss.intrinsics, batch["poses"][i, t],
                           loss.grid, c.n_classes, loss.stride, c.encoding) for i in range(b)
    ]
    occ, sem = model(occ, jnp.stack([o.occupied for o in obs]), jnp.stack([o.free for o in obs]), sem,
                     jnp.stack([o.classes for o in obs]))
    value, _ = cnabu_loss(occ, sem, batch["occupancy"], batch["class_map"].astype(np.int32), step)
    losses.append(float(value))
  pred = np.asarray(occ[..., 0] > occ[..., 1])
  right = np.asarray(jnp.argmax(sem, -1)) == batch["class_map"]
  return np.mean(losses), losses[-1], pred, right


def test_recursive_loss_equals_a_loop_over_the_views(setup):
  model, batch, step = setup["model"], setup["batch"], 300
  want, last, pred, right = _hand_written_loss(model, batch, setup["loss"], step)
  graphdef, params = nnx.split(model)
  for unroll in (1, True):
    lf = dataclasses.replace(setup["loss"], unroll=unroll)
    f = jax.jit(lambda p, b, lf=lf: lf(nnx.merge(graphdef, p), b, jnp.int32(step), jax.random.key(0)))
    got, metrics = f(params, batch)
    np.testing.assert_allclose(float(got), want, rtol=2e-5)
    np.testing.assert_allclose(float(metrics["last_view_loss"]), last, rtol=2e-5)
    assert float(metrics["kl_weight"]) == pytest.approx(0.3)
    truth = batch["occupancy"]
    assert float(metrics["occupancy_accuracy"]) == pytest.approx(np.mean(pred == truth), abs=1e-6)
    assert float(metrics["occupied_iou"]) == pytest.approx(np.sum(pred & truth) / np.sum(pred | truth), abs=1e-6)
    assert float(metrics["semantic_accuracy"]) == pytest.approx(np.mean(right), abs=1e-6)
    objects = batch["class_map"] > 0
    assert float(metrics["object_accuracy"]) == pytest.approx(np.sum(right & objects) / np.sum(objects), abs=1e-6)
    assert np.isfinite(float(metrics["occupancy_loss"])) and np.isfinite(float(metrics["semantic_loss"]))
  # augmentation: only batches flagged for it, and a function of the key
  lf = setup["loss"]
  f = jax.jit(lambda p, b, k: lf(nnx.merge(graphdef, p), b, jnp.int32(step), k)[0])
  noisy = dict(batch, augment=np.bool_(True))
  a, b = f(params, noisy, jax.random.key(1)), f(params, noisy, jax.random.key(1))
  assert float(a) == float(b) and float(a) != pytest.approx(want, rel=1e-6)
  assert float(f(params, noisy, jax.random.key(2))) != float(a)
  assert float(f(params, batch, jax.random.key(1))) == pytest.approx(want, rel=2e-5)


def test_remat_keeps_the_gradient_and_the_carry_gradient_changes_it(setup):
  batch = {k: (v[:, :2] if k in ("depth", "labels", "poses") else v) for k, v in setup["batch"].items()}
  graphdef, params = nnx.split(setup["model"])

  def grad(**fields):
    lf = dataclasses.replace(setup["loss"], **fields)
    f = jax.jit(jax.grad(lambda p: lf(nnx.merge(graphdef, p), batch, jnp.int32(300), jax.random.key(0))[0]))
    return jax.tree.leaves(f(params))

  plain, remat, through = grad(), grad(remat=True), grad(carry_gradient=True)
  for a, b in zip(plain, remat):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-7)
  # back-propagating through the carried belief adds the second view's dependence on the first's output
  assert max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(plain, through)) > 1e-4


def test_loss_falls_when_overfitting_one_batch(setup):
  config = T.ObservationTrainConfig.preset("tiny", learning_rate=1e-2, warmup_steps=0, total_steps=30, progress=False)
  graphdef, params = nnx.split(setup["model"], nnx.Param)
  tx, schedule = loop.make_optimizer(config.train)
  state = loop.init_state(params, tx, 0)
  step = loop.make_train_step(graphdef, setup["loss"], tx, schedule)
  rows = []
  for _ in range(config.train.total_steps):
    state, out = step(state, setup["batch"])
    rows.append({k: float(v) for k, v in out.items()})
  losses = [r["loss"] for r in rows]
  assert np.all(np.isfinite(losses))
  # measured: 4.06 -> ~2.4 (x 0.6) in 30 steps; both heads fall
  assert losses[-1] < 0.75 * losses[0], losses
  assert max(losses[-5:]) < min(losses[:5])
  for head in ("train_occupancy_loss", "train_semantic_loss"):
    assert rows[-1][head] < 0.9 * rows[0][head], (head, rows[0][head], rows[-1][head])


# ------------------------------------------------------------------------------------------ run and load
def test_run_folder_and_config(run, data_dir):
  out, result = run
  assert int(result.state.step) == 2
  assert ckpt.steps(os.path.join(out, "checkpoints")) == [2]
  with open(os.path.join(out, "config.json"), encoding="utf-8") as f:
    record = json.load(f)
  assert record["model"]["model"] == "ObservationCNABU"
  assert CNABUConfig.from_dict(record["model"]["cnabu"]) == CNABUConfig.preset("tiny", n_classes=15)
  assert record["model"]["grid"]["shape"] == [40, 20, 13]
  assert record["data"]["folder"] == os.path.abspath(data_dir)
  assert (record["data"]["train_scenes"], record["data"]["val_scenes"]) == (2, 1)
  assert record["observation"]["views"] == 3 and record["observation"]["name"] == "tiny"
  assert record["command"].startswith("msmem train observation --data ")
  assert "--preset tiny" in record["command"] and "--steps 2" in record["command"]
  # each checkpoint's config.json is what rebuilds the module
  assert ckpt.load_config(ckpt.latest(os.path.join(out, "checkpoints"))) == record["model"]
  with pytest.raises(ValueError, match="already holds a run"):
    T.train_observation(data_dir, out, "tiny", steps=2, val_fraction=VAL, open_dataset=md.MapDataset)
  with pytest.raises(FileNotFoundError, match="no such dataset folder"):
    T.train_observation(os.path.join(data_dir, "missing"), out + "-b", "tiny", open_dataset=md.MapDataset)
  with pytest.raises(ValueError, match="open_dataset"):
    T.train_observation(data_dir, out + "-c", "tiny")


def test_loaded_predictor_equals_the_trained_model(run, setup):
  out, result = run
  cnabu = CNABUConfig.preset("tiny", grid=setup["spec"]["grid"], n_classes=setup["spec"]["n_classes"])
  graphdef, _ = nnx.split(ObservationCNABU(cnabu, rngs=nnx.Rngs(0)), nnx.Param)
  trained = nnx.merge(graphdef, result.state.params)
  step_dir = ckpt.latest(os.path.join(out, "checkpoints"))
  pred, params = LearnedPredictor.load(out)
  assert isinstance(pred, LearnedPredictor)
  for path in (os.path.join(out, "checkpoints"), step_dir):  # the checkpoints folder and a step folder too
    _, p = load_learned_predictor(path)
    for x, y in zip(jax.tree.leaves(p), jax.tree.leaves(params)):
      np.testing.assert_array_equal(x, y)
  grid, intr, stride = setup["spec"]["grid"], setup["spec"]["intrinsics"], setup["spec"]["obs_stride"]
  ex = setup["dataset"].example(0)
  belief = uniform_prior(grid, cnabu.n_classes)
  for t in range(2):  # two views: the second starts from the network's belief
    args = (ex["depth"][t], ex["labels"][t], intr, ex["poses"][t], grid)
    want = trained.observe(belief, *args, stride=stride)
    got = pred.observe(params, belief, *args, stride=stride)
    np.testing.assert_array_equal(got.occupancy, want.occupancy)
    np.testing.assert_array_equal(got.semantic, want.semantic)
    jitted = jax.jit(lambda p, b, d, l, pose: pred.observe(p, b, d, l, intr, pose, grid, stride=stride))
    got = jitted(params, belief, ex["depth"][t], ex["labels"][t], ex["poses"][t])
    np.testing.assert_allclose(got.occupancy, want.occupancy, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got.semantic, want.semantic, rtol=1e-5, atol=1e-5)
    belief = Belief(want.occupancy, want.semantic)
  # the trained weights differ from the initial ones (the checkpoint is not the initialisation)
  init = nnx.state(ObservationCNABU(cnabu, rngs=nnx.Rngs(0)), nnx.Param)
  assert any(not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(init), jax.tree.leaves(params)))


def test_load_without_a_checkpoint_says_how_to_train_one(tmp_path, monkeypatch):
  from msmem_jax.models import cnabu

  monkeypatch.setattr(cnabu, "DEFAULT_CHECKPOINT", str(tmp_path / "not_shipped"))  # as if none shipped
  with pytest.raises(FileNotFoundError, match="msmem train observation --data"):
    LearnedPredictor.load()
  with pytest.raises(FileNotFoundError, match="no complete checkpoint"):
    LearnedPredictor.load(str(tmp_path))
  with pytest.raises(FileNotFoundError, match="no such checkpoint folder"):
    LearnedPredictor.load(str(tmp_path / "nothing"))
  ckpt.save(str(tmp_path / "other"), 1, {"params": {"w": np.zeros(2, np.float32)}}, {"model": "MLP"})
  with pytest.raises(ValueError, match="not an ObservationCNABU checkpoint"):
    LearnedPredictor.load(str(tmp_path / "other"))


# ----------------------------------------------------------------------------------------------------- CLI
def _probe(argv):
  return cli_probe.probe(argv)


@pytest.mark.parametrize("argv", [["train", "--help"], ["train", "observation", "--help"]], ids=" ".join)
def test_cli_help_imports_no_jax(argv):
  proc, last = _probe(argv)
  assert last == "PROBE 0 []", proc.stderr
  assert proc.stdout.startswith("usage: msmem train")
  if argv[1] == "observation":
    assert "--data DIR" in proc.stdout and "--resume" in proc.stdout and "(default: small)" in proc.stdout


def test_cli_refusals_before_jax_loads(run, tmp_path):
  out, _ = run
  proc, last = _probe(["train", "observation", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "o")])
  assert last == "PROBE 2 []"
  assert proc.stderr.strip().splitlines() == [
      f"msmem train observation: error: no dataset at --data {tmp_path / 'none'} (no manifest.json); "
      f"make one with msmem generate maps"
  ]
  data = json.load(open(os.path.join(out, "config.json"), encoding="utf-8"))["data"]["folder"]
  proc, last = _probe(["train", "observation", "--data", data, "--out", out, "--preset", "tiny"])
  assert last == "PROBE 2 []"
  assert len(proc.stderr.strip().splitlines()) == 1 and "already holds a run" in proc.stderr
  assert "--resume" in proc.stderr
  proc, last = _probe(["train", "observation", "--out", out])
  assert last == "PROBE 2 []" and "--data and --out are required" in proc.stderr
  proc, last = _probe(["train", "observation", "--data", data, "--out", str(tmp_path / "o"), "--steps", "0"])
  assert last == "PROBE 2 []" and "--steps must be positive" in proc.stderr


def test_cli_resume_continues_a_stopped_run(run, data_dir, tmp_path, capsys):
  out = str(tmp_path / "run")
  shutil.copytree(run[0], out)

  def argv(steps, seed=0, resume=True):
    common = ["train", "observation", "--data", data_dir, "--out", out, "--preset", "tiny", "--no-progress"]
    return common + ["--steps", f"{steps}", "--seed", f"{seed}", "--val-fraction",
                     repr(VAL), "--cache", ""] + (["--resume"] if resume else [])

  assert cli.main(argv(4, resume=False)) == 2
  assert "already holds a run" in capsys.readouterr().err
  assert cli.main(argv(4)) == 0
  summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert (summary["start_step"], summary["step"]) == (2, 4)
  assert ckpt.steps(os.path.join(out, "checkpoints")) == [2, 4]
  meta = ckpt.read_manifest(ckpt.checkpoint_path(os.path.join(out, "checkpoints"), 4))["metadata"]
  assert (meta["epoch"], meta["index"]) == (4, 0)  # one batch per epoch: 4 steps = 4 epochs
  with open(os.path.join(out, "config.json"), encoding="utf-8") as f:
    record = json.load(f)
  assert [c["resume"] for c in record["commands"]] == [False, True]
  assert record["commands"][1]["command"].endswith("--resume")
  assert record["command"] == record["commands"][0]["command"]
  assert cli.main(argv(6, seed=1)) == 2  # another seed cannot continue the run
  assert "another observation config" in capsys.readouterr().err
