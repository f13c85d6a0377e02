"""Choosing σ_o (msmem_jax.eval.predictors), exporting weights for shipping (msmem_jax.train.export), and the
checkpoint that ships with the package."""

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
