"""``msmem evaluate mapping`` (msmem_jax.eval.mapping): view-only mapping on the tiny preset, 2 scenes x 3 views.

The geometric run is recomputed independently: the scenes are sampled and settled again, the same views are fused
with `belief.integrate_observation`, and IoU and ECE are computed with numpy. The learned path runs with an
untrained `ObservationCNABU` (random init) injected as ``predictor=(pred, params)``.
"""

import hashlib
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from flax import nnx

import cli_probe  # tests/: msmem in a fresh interpreter, with the heavy modules it loaded

from msmem_jax import cli, configs
from msmem_jax.belief import integrate_observation, uniform_prior
from msmem_jax.eval import mapping as M
from msmem_jax.eval import predictors
from msmem_jax.eval.episodes import EPISODE_OBSERVATION
from msmem_jax.geometry.camera import ViewPool
from msmem_jax.models import cnabu
from msmem_jax.sim import physics as phys
from msmem_jax.sim.groundtruth import ground_truth
from msmem_jax.sim.library import default_library
from msmem_jax.sim.mjcf import ModelConfig
from msmem_jax.sim.render import render
from msmem_jax.sim.scene import sample_scene

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENES, SEED, VIEWS = 2, 0, 3
TOP = ("command", "preset", "predictor", "scenes", "seed", "views", "checkpoint", "mean", "per_scene")


def _env():
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  env.pop("PYTHONSTARTUP", None)
  return env


@pytest.fixture(scope="module")
def preset():
  return configs.get("tiny")


@pytest.fixture(scope="module")
def runs(preset, tmp_path_factory):
  """The geometric and the learned (random init) runs, with their reports written to a temporary folder."""
  out = tmp_path_factory.mktemp("mapping")
  geo = M.evaluate_mapping("geometric", "tiny", SCENES, SEED, VIEWS, keep_arrays=True)
  module = cnabu.ObservationCNABU(
      cnabu.CNABUConfig.preset("tiny", grid=preset.grid, n_classes=default_library().n_classes), rngs=nnx.Rngs(0))
  learned = M.evaluate_mapping(cnabu.learned_predictor(module), preset, SCENES, SEED, VIEWS, keep_arrays=True)
  files = dict(geometric=M.write_report(geo, str(out / "geometric.json")),
               learned=M.write_report(learned, str(out / "learned.json"), str(out / "figures")))
  return dict(geometric=geo, learned=learned, files=files, out=out)


def _load(runs, name):
  with open(runs["files"][name]["json"]) as f:
    return json.load(f)


def test_json_has_every_key_and_finite_values_in_range(runs):
  for name in ("geometric", "learned"):
    rep = _load(runs, name)
    assert set(TOP) <= set(rep), sorted(set(TOP) - set(rep))
    assert (rep["preset"], rep["predictor"], rep["scenes"], rep["seed"], rep["views"]) == ("tiny", name, SCENES, SEED,
                                                                                           VIEWS)
    assert rep["command"].startswith("msmem evaluate mapping --predictor")
    assert "figure_data" not in rep and "arrays" not in rep
    assert len(rep["per_scene"]) == SCENES
    for i, row in enumerate(rep["per_scene"]):
      assert (row["scene_index"], row["seed"]) == (i, SEED + i)
      assert len(row["views"]) == VIEWS
    for row in [rep["mean"]] + rep["per_scene"]:
      for k in M.METRICS:
        assert isinstance(row[k], float) and np.isfinite(row[k]) and 0.0 <= row[k] <= 1.0, (name, k, row[k])
    for k in M.METRICS:
      assert rep["mean"][k] == pytest.approx(np.mean([r[k] for r in rep["per_scene"]]), rel=1e-12)
    for kind in ("occupancy", "semantic"):
      rel = rep["reliability"][kind]
      assert len(rel["count"]) == len(rel["confidence"]) == len(rel["accuracy"]) == M.ECE_BINS
  preset = configs.get("tiny")
  cells = dict(occupancy=np.prod(preset.grid.shape), semantic=np.prod(preset.grid.shape[:2]))
  geo, learned = _load(runs, "geometric"), _load(runs, "learned")
  for kind, n in cells.items():
    assert sum(geo["reliability"][kind]["count"]) == SCENES * n  # no mask: every voxel / cell of every scene
  assert geo["checkpoint"] is None
  ck = learned["checkpoint"]
  assert ck["source"] == "injected" and ck["path"] is None and len(ck["params_sha256"]) == 64


def test_same_view_sequence_for_both_predictors(runs):
  geo, learned = _load(runs, "geometric"), _load(runs, "learned")
  seqs = [r["views"] for r in geo["per_scene"]]
  assert seqs == [r["views"] for r in learned["per_scene"]]
  pool = configs.get("tiny").episode.pools().views.num_views
  for i, seq in enumerate(seqs):
    assert len(set(seq)) == VIEWS and all(0 <= v < pool for v in seq)
    # the documented rule: a function of the scene's seed only
    rng = np.random.default_rng(np.random.SeedSequence([M.VIEW_ENTROPY, SEED + i]))
    assert seq == rng.choice(pool, VIEWS, replace=False).tolist()
  assert seqs[0] != seqs[1]
  # the learned (random init) belief differs from the geometric one on the same views
  assert not np.allclose(runs["geometric"]["arrays"][0]["occupancy_probability"],
                         runs["learned"]["arrays"][0]["occupancy_probability"])


def _np_iou(pred, gt, classes):
  ious = []
  for c in classes:
    union = np.sum((pred == c) | (gt == c))
    if union:
      ious.append(np.sum((pred == c) & (gt == c)) / union)
    else:
      ious.append(np.nan)
  return np.asarray(ious), float(np.nanmean(ious))


def test_geometric_metrics_equal_an_independent_recomputation(runs, preset):
  cfg, library = preset.episode, default_library()
  grid, intr, stride = cfg.grid, cfg.intrinsics, cfg.obs_stride
  poses = ViewPool.default(stride=cfg.ig_stride, intrinsics=intr).poses
  cast = jax.jit(lambda scene, pose: render(scene, intr, pose, library, cfg.shelf, stride=stride))
  fuse = jax.jit(lambda b, d, l, pose: integrate_observation(b, d, l, intr, pose, grid, EPISODE_OBSERVATION, stride))
  rep = runs["geometric"]
  for row, arrays in zip(rep["per_scene"], rep["arrays"]):
    k_scene, _ = jax.random.split(jax.random.key(row["seed"]))
    scene = sample_scene(k_scene, preset.scene, library, cfg.shelf)
    state, _ = phys.settle(phys.init_state(scene, library, cfg.shelf, config=ModelConfig(gripper=cfg.gripper)),
                           cfg.settle_time)
    scene = state.scene(0)
    gt = ground_truth(scene, grid, library, cfg.shelf)
    belief = uniform_prior(grid, library.n_classes)
    for v in row["views"]:
      depth, labels = cast(scene, poses[v])
      belief = fuse(belief, depth, labels, poses[v])
    occ_ev, sem_ev = np.asarray(belief.occupancy, np.float64), np.asarray(belief.semantic, np.float64)
    p = occ_ev[..., 0] / occ_ev.sum(-1)
    g_occ, g_cls = np.asarray(gt.occupancy), np.asarray(gt.class_map)
    np.testing.assert_array_equal(arrays["gt_occupancy"], g_occ)
    np.testing.assert_array_equal(arrays["gt_class_map"], g_cls)
    np.testing.assert_allclose(arrays["occupancy_probability"], p, atol=1e-6)
    occ_ious, occ_miou = _np_iou(p >= 0.5, g_occ, (False, True))  # E = 0.5 counts as occupied
    _, sem_miou = _np_iou(np.argmax(sem_ev, -1), g_cls, range(library.n_classes))
    assert row["occupancy_miou"] == pytest.approx(occ_miou, abs=1e-6)
    assert row["occupancy_iou_occupied"] == pytest.approx(occ_ious[1], abs=1e-6)
    assert row["semantic_miou"] == pytest.approx(sem_miou, abs=1e-6)
    assert 0.0 < row["occupancy_iou_occupied"] < row["occupancy_miou"] < 1.0  # free space dominates


def _np_ece(conf, correct, n_bins=10):
  conf, correct = np.asarray(conf, np.float32).ravel(), np.asarray(correct, bool).ravel()
  edges = np.linspace(0.0, 1.0, n_bins + 1, dtype=np.float32)
  total = 0.0
  for b in range(n_bins):
    sel = (conf <= edges[b + 1]) & ((conf > edges[b]) if b else True)
    if sel.any():
      total += sel.sum() * abs(correct[sel].mean() - conf[sel].astype(np.float64).mean())
  return total / conf.size


def test_ece_equals_a_brute_force_computation(runs):
  # metrics.calibration_bins sums confidences in float32 (16 k voxels here: errors of a few 1e-5); numpy in float64
  for name in ("geometric", "learned"):
    rep = runs[name]
    for row, a in zip(rep["per_scene"], rep["arrays"]):
      p = a["occupancy_probability"]
      occ = _np_ece(np.maximum(p, 1 - p), (p > 0.5) == a["gt_occupancy"])
      q = a["class_probability"]
      sem = _np_ece(q.max(-1), q.argmax(-1) == a["gt_class_map"])
      assert row["occupancy_ece"] == pytest.approx(occ, abs=1e-4), name
      assert row["semantic_ece"] == pytest.approx(sem, abs=1e-4), name


def test_figures_are_written(runs):
  for name, folder in (("geometric", runs["out"]), ("learned", runs["out"] / "figures")):
    files = runs["files"][name]
    rep = _load(runs, name)
    assert rep["figures"] == {k: files[k] for k in ("reliability", "belief")}
    for key, fname in (("reliability", f"{name}_reliability.png"), ("belief", f"{name}_belief.png")):
      assert files[key] == str(folder / fname)
      with open(files[key], "rb") as f:
        data = f.read()
      assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1024, (name, key, len(data))


def test_cli_runs_in_process_and_prints_one_summary_line(runs, tmp_path, capsys):
  path = str(tmp_path / "run" / "geo.json")
  argv = [
      "evaluate", "mapping", "--preset", "tiny", "--scenes", "1", "--seed",
      str(SEED), "--views",
      str(VIEWS), "--json", path, "--out",
      str(tmp_path / "figs"), "--quiet", "--cache", ""
  ]
  assert cli.main(argv) == 0
  lines = [l for l in capsys.readouterr().out.splitlines() if l.strip()]
  assert len(lines) == 1 and lines[0].startswith("geometric sigma_o, tiny, 1 scene(s) x 3 views: occupancy mIoU")
  with open(path) as f:
    rep = json.load(f)
  assert rep["command"] == "msmem " + " ".join(argv[:-1]) + " ''"
  assert rep["per_scene"][0] == _load(runs, "geometric")["per_scene"][0]  # same scene, views and metrics
  assert os.path.getsize(tmp_path / "figs" / "geo_reliability.png") > 1024
  assert os.path.getsize(tmp_path / "figs" / "geo_belief.png") > 1024


@pytest.mark.parametrize("where", ["missing folder", "default"])
def test_cli_refuses_learned_without_a_checkpoint(tmp_path, where):
  argv = [
      "evaluate", "mapping", "--predictor", "learned", "--preset", "tiny", "--scenes", "1", "--views", "2", "--json",
      str(tmp_path / "l.json"), "--cache", ""
  ]
  if where == "missing folder":
    argv += ["--checkpoint", str(tmp_path / "no_such_checkpoint")]
  elif predictors.shipped_checkpoint(configs.get("tiny").grid) is not None:
    pytest.skip("a sigma_o checkpoint for the tiny grid ships with the package")
  proc = subprocess.run([sys.executable, "-m", "msmem_jax.cli"] + argv, cwd=ROOT, env=_env(), capture_output=True,
                        text=True, check=False)
  assert proc.returncode != 0
  assert "Traceback" not in proc.stderr
  lines = [l for l in proc.stderr.splitlines() if l.strip()]
  assert len(lines) == 1 and lines[0].startswith("msmem evaluate mapping: error: "), proc.stderr
  assert "msmem train observation" in lines[0]
  assert not os.path.exists(tmp_path / "l.json")


def test_help_lists_the_options_with_defaults_and_imports_no_jax():
  for argv in (["evaluate", "--help"], ["evaluate", "mapping", "--help"]):
    proc, last = cli_probe.probe(argv)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: msmem evaluate"), proc.stdout
    assert last == "PROBE 0 []"
  text = " ".join(proc.stdout.split())
  for option, default in (("--predictor", "geometric"), ("--preset", "small"), ("--scenes", "10"), ("--seed", "0"),
                          ("--views", "10")):
    assert option in text and f"(default: {default})" in text, option
  for option in ("--json PATH", "--checkpoint DIR", "--out DIR", "--quiet"):
    assert option in text, option
  assert "default: the JSON's folder" in text and "LearnedPredictor.load" in text


def test_load_learned_records_the_checkpoint(tmp_path, monkeypatch, preset):
  module = cnabu.ObservationCNABU(cnabu.CNABUConfig.preset("tiny", grid=preset.grid), rngs=nnx.Rngs(1))
  folder = tmp_path / "ck"
  (folder / "state").mkdir(parents=True)
  (folder / "manifest.json").write_text("{}")
  (folder / "state" / "a.bin").write_bytes(b"weights")
  seen = []

  def fake_load(path=None):
    seen.append(path)
    return cnabu.learned_predictor(module)

  monkeypatch.setattr(cnabu.LearnedPredictor, "load", staticmethod(fake_load))
  pred, params, record = M.load_learned(str(folder))
  assert seen == [str(folder)] and isinstance(pred, cnabu.LearnedPredictor)
  lines = "".join(f"{rel}\0{hashlib.sha256(data).hexdigest()}\n" for rel, data in (("manifest.json", b"{}"),
                                                                                   ("state/a.bin", b"weights")))
  assert record == dict(path=str(folder), resolved=str(folder), sha256=hashlib.sha256(lines.encode()).hexdigest(),
                        params_sha256=M.params_sha256(params), source="checkpoint")
  monkeypatch.delattr(cnabu.LearnedPredictor, "load")
  monkeypatch.delattr(cnabu, "load_learned_predictor", raising=False)
  with pytest.raises(M.CheckpointMissing, match="msmem train observation"):
    M.load_learned(str(folder))


def test_argument_checks():
  with pytest.raises(ValueError, match="views"):
    M.evaluate_mapping("geometric", "tiny", 1, 0, 301)
  with pytest.raises(ValueError, match="learned predictor only"):
    M.evaluate_mapping("geometric", "tiny", 1, 0, 3, checkpoint="x")
  with pytest.raises(ValueError, match="predictor must be"):
    M.evaluate_mapping("sonar", "tiny", 1, 0, 3)
  with pytest.raises(ValueError, match="scenes"):
    M.evaluate_mapping("geometric", "tiny", 0, 0, 3)
  with pytest.raises(M.CheckpointMissing, match="no checkpoint at"):
    M.evaluate_mapping("learned", "tiny", 1, 0, 3, checkpoint="/no/such/folder")
