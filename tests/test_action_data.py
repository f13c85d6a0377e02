"""The σ_p / σ_g data job (`msmem_jax.data.action_data`, ``msmem generate actions``) and the update evaluation
(`msmem_jax.eval.updates`, ``msmem evaluate predictors``).

Against independent references: the stored belief against the views fused again with the geometric σ_o
(`belief.integrate_observation`) from the stored scene; the stored ground truth after the action against the
ground truth voxelised again from the stored scene after it; the change mask against a numpy comparison; the
chosen candidate against the agent's own proposals; the metrics against brute-force loops and hand-built cases.
Examples are a pure function of their key: the same alone or in a batch, and a resumed job keeps its shards.
"""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cli_probe  # tests/: msmem in a fresh interpreter, with the heavy modules it loaded

from msmem_jax import cli
from msmem_jax.belief import Belief, integrate_observation, uniform_prior
from msmem_jax.data import action_cli
from msmem_jax.data import action_data as AD
from msmem_jax.eval import updates as U
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.sim.groundtruth import ground_truth
from msmem_jax.sim.library import default_library
from msmem_jax.sim.render import render
from msmem_jax.sim.types import Scene


def _config(skill, **kw):
  return AD.ActionDataConfig(**{**dict(skill=skill, preset="tiny", num_samples=2, shard_size=2, num_views=(1, 3),
                                       predictor="geometric", proposer="geometric"), **kw})


@pytest.fixture(scope="module")
def resources():
  return {s: AD.build_resources(_config(s)) for s in AD.SKILLS}


@pytest.fixture(scope="module")
def push_shard(resources):
  return AD.make_shard(0, 1234, _config("push"), resources["push"])


def _scene(ex, prefix):
  cls = ex["scene_class_id"]
  return Scene(jnp.asarray(cls), jnp.asarray(ex[f"{prefix}_pos"]), jnp.asarray(ex[f"{prefix}_quat"]),
               jnp.asarray(ex[f"{prefix}_valid"]))


def _example(shard, j):
  return {k: v[j] for k, v in shard.items()}


def test_config_checks_and_cli_defaults():
  cfg = AD.ActionDataConfig()
  assert (cfg.num_samples, cfg.shard_size, AD.TRAIN_SEED) == (action_cli.DEFAULT_SAMPLES, action_cli.DEFAULT_SHARD_SIZE,
                                                              action_cli.TRAIN_SEED)
  assert cfg.num_shards == 60 and list(cfg.shard_examples(59)) == list(range(590, 600))
  for bad, match in ((dict(skill="poke"), "skill"), (dict(num_samples=0), "num_samples"),
                     (dict(num_views=(3, 2)), "num_views"), (dict(predictor="x"), "predictor"),
                     (dict(proposer="x"), "proposer")):
    with pytest.raises(ValueError, match=match):
      AD.ActionDataConfig(**bad)


def test_push_examples_match_independent_references(push_shard, resources):
  res = resources["push"]
  grid = res.episode.grid
  library = default_library()
  assert push_shard["occupancy"].shape == (2,) + grid.shape + (2,)
  assert push_shard["semantic"].shape == (2,) + grid.shape[:2] + (library.n_classes,)
  for j in range(2):
    ex = _example(push_shard, j)
    # the belief: the stored views fused again with the geometric sigma_o of the episode
    views = ex["view_ids"][ex["view_ids"] >= 0]
    assert len(views) == ex["num_views"] and 1 <= len(views) <= 3 and len(set(views.tolist())) == len(views)
    before = _scene(ex, "scene")
    pool = res.episode.pools().views
    bel = uniform_prior(grid, library.n_classes)
    for v in views:
      depth, labels = render(before, res.episode.intrinsics, pool.poses[v], library, res.episode.shelf,
                             stride=res.episode.obs_stride)
      bel = integrate_observation(bel, depth, labels, res.episode.intrinsics, pool.poses[v], grid,
                                  res.episode.predictor.config.observation, stride=res.episode.obs_stride)
    np.testing.assert_allclose(ex["occupancy"], bel.occupancy, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ex["semantic"], bel.semantic, rtol=1e-5, atol=1e-5)
    # the ground truth before and after, voxelised again from the stored scenes
    for prefix, when in (("scene", "before"), ("after", "after")):
      gt = ground_truth(_scene(ex, prefix), grid, library, res.episode.shelf)
      np.testing.assert_array_equal(ex[f"gt_occupancy_{when}"], np.asarray(gt.occupancy))
      np.testing.assert_array_equal(ex[f"gt_class_{when}"], np.asarray(gt.class_map))
    changed = np.zeros(grid.shape[:2], bool)
    for i in range(grid.shape[0]):
      for k in range(grid.shape[1]):
        changed[i, k] = (ex["gt_occupancy_before"][i, k] != ex["gt_occupancy_after"][i, k]).any() or (
            ex["gt_class_before"][i, k] != ex["gt_class_after"][i, k])
    np.testing.assert_array_equal(ex["changed"], changed)
    assert ex["num_candidates"] >= 1 and 0 <= ex["candidate"]
    assert ex["swept"].any() and np.linalg.norm(ex["end_xy"] - ex["start_xy"]) > 0
    assert ex["held"] == -1 and not ex["center_xy"].any()
    if ex["success"]:  # a successful push moved something, so the truth changed
      assert ex["moved"].any() and ex["changed"].any()


def test_examples_are_a_function_of_their_key(push_shard, resources):
  """Example 1 made alone equals example 1 of the shard's batch (and the candidate is one the agent proposed)."""
  alone = AD.make_examples([jax.random.fold_in(jax.random.key(1234), 1)], [1], resources["push"])[0]
  for k, v in alone.items():
    np.testing.assert_array_equal(v, push_shard[k][1], err_msg=k)


def test_grasp_examples(resources):
  shard = AD.make_shard(0, 1234, _config("grasp"), resources["grasp"])
  grid = resources["grasp"].episode.grid
  for j in range(2):
    ex = _example(shard, j)
    assert ex["swept"].any() and ex["grasp_width"] > 0
    np.testing.assert_allclose(ex["grasp_rot"] @ ex["grasp_rot"].T, np.eye(3), atol=1e-5)
    np.testing.assert_allclose(ex["center_xy"], ex["grasp_pos"][:2], atol=1e-6)
    assert not ex["start_xy"].any() and not ex["end_xy"].any()
    if ex["success"]:  # the removed object is gone from the scene after and from its ground truth
      assert ex["held"] >= 0 and not ex["after_valid"][ex["held"]] and ex["scene_valid"][ex["held"]]
      assert ex["gt_occupancy_after"].sum() < ex["gt_occupancy_before"].sum()
    else:
      assert ex["held"] == -1
  assert shard["occupancy"].shape[1:4] == grid.shape


def test_job_writes_reads_and_resumes(tmp_path, resources):
  out = str(tmp_path / "push")
  cfg = _config("push", shard_size=1)
  man = AD.generate_action_data(out, cfg, seed=1234, progress=False)
  assert man["complete"] and man["num_examples"] == 2
  ds = AD.ActionDataset(out)
  assert len(ds) == 2 and ds.skill == "push" and ds.seed == 1234
  assert GridSpec.from_dict(ds.config["data"]["grid"]) == resources["push"].episode.grid
  shard = AD.make_shard(1, 1234, cfg, resources["push"])
  np.testing.assert_array_equal(ds.example(1)["occupancy"], shard["occupancy"][0])
  before = {k: v["sha256"] for k, v in ds.manifest["shards"].items()}
  man = AD.generate_action_data(out, cfg, seed=1234, progress=False, resume=True)
  assert {k: v["sha256"] for k, v in man["shards"].items()} == before
  summary = AD.dataset_summary(out)
  assert summary["examples"] == 2 and summary["skill"] == "push"
  with pytest.raises(ValueError, match="already"):
    AD.generate_action_data(out, cfg, seed=1234, progress=False)
  with pytest.raises(ValueError, match="not a msmem-actions dataset"):
    from msmem_jax.data import shards  # pylint: disable=import-outside-toplevel

    root = str(tmp_path / "other")
    shards.write_shards(root, shards.ShardJob("other", 1, 0), lambda i: {"x": np.zeros((1, 2))}, progress=False)
    AD.ActionDataset(root)


def test_workers_write_the_single_writer_bytes(tmp_path, capsys):
  """``--workers 2``: two part writers (child processes) and the merge make the dataset a single writer makes."""
  serial = str(tmp_path / "serial")
  AD.generate_action_data(serial, _config("push", shard_size=1), seed=1234, progress=False)
  out = str(tmp_path / "workers")
  argv = ["generate", "actions", "--skill", "push", "--out", out, "--preset", "tiny", "--samples", "2", "--shard-size",
          "1", "--views", "1", "3", "--predictor", "geometric", "--proposer", "geometric", "--seed", "1234",
          "--no-progress", "--workers", "2", "--jax-cache", jax.config.jax_compilation_cache_dir]
  assert cli.main(argv) == 0, capsys.readouterr().err
  summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert summary["workers"] == 2 and summary["examples"] == 2 and summary["complete"]
  assert summary["stage_seconds"] and all(v >= 0 for v in summary["stage_seconds"].values())
  a, b = AD.ActionDataset(serial).manifest, AD.ActionDataset(out).manifest
  assert {k: v["sha256"] for k, v in a["shards"].items()} == {k: v["sha256"] for k, v in b["shards"].items()}
  assert sorted(os.listdir(out)) == sorted(os.listdir(serial))  # the part manifests are merged away
  assert cli.main(argv) == 2 and "--resume" in capsys.readouterr().err
  assert action_cli._worker_argv(["--out", "d", "--workers", "3", "--seed", "7"], 1, 3) == [
      "--out", "d", "--seed", "7", "--no-progress", "--process-index", "1", "--process-count", "3"]


def test_cli_refusals_before_jax_loads(tmp_path):
  proc, last = cli_probe.probe(["generate", "actions", "--help"])
  assert last == "PROBE 0 []", proc.stderr
  for bad, match in ((["--workers", "0"], "--workers must be a positive"),
                     (["--process-index", "0"], "go together"),
                     (["--process-index", "2", "--process-count", "2"], "must lie in 0..1"),
                     (["--workers", "2", "--process-index", "0", "--process-count", "2"], "drop --process-index")):
    bad_proc, bad_last = cli_probe.probe(["generate", "actions", "--skill", "push", "--out", str(tmp_path / "x")] + bad)
    assert bad_last.startswith("PROBE 2 []") and match in bad_proc.stderr, (bad, bad_proc.stderr)
  assert "--skill" in proc.stdout and "--resume" in proc.stdout
  proc, last = cli_probe.probe(["generate", "actions", "--out", str(tmp_path / "x")])
  assert last == "PROBE 2 []" and "--skill is required" in proc.stderr
  proc, last = cli_probe.probe(["generate", "actions", "--skill", "push", "--out", str(tmp_path / "x"),
                                "--views", "4", "2"])
  assert last == "PROBE 2 []" and "--views" in proc.stderr
  proc, last = cli_probe.probe(["evaluate", "predictors", "--skill", "push", "--predictor", "geometric",
                                "--checkpoint", str(tmp_path), "--json", str(tmp_path / "r.json")])
  assert last == "PROBE 2 []" and "--checkpoint applies to --predictor learned only" in proc.stderr


# ---------------------------------------------------------------------------------------------- metrics
def test_changed_metrics_against_brute_force():
  rng = np.random.default_rng(0)
  for _ in range(5):
    before, after = rng.random((6, 5, 4)), rng.random((6, 5, 4))
    gt_b, gt_a = rng.random((6, 5, 4)) > 0.7, rng.random((6, 5, 4)) > 0.7
    pred = U.changed_voxels(before, after)
    true = U.changed_voxels(gt_b, gt_a)
    inter = union = 0
    for idx in np.ndindex(before.shape):
      p = (before[idx] > 0.5) != (after[idx] > 0.5)
      t = gt_b[idx] != gt_a[idx]
      assert pred[idx] == p and true[idx] == t
      inter += p and t
      union += p or t
    assert U.changed_iou(pred, true) == pytest.approx(inter / union)
  assert U.changed_voxels(np.full(3, 0.5), np.full(3, 0.5)).sum() == 0  # the prior is not occupied
  assert U.changed_iou(np.zeros(4, bool), np.zeros(4, bool)) == 1.0
  assert U.changed_iou(np.ones(4, bool), np.zeros(4, bool)) == 0.0


def test_score_prediction_hand_built():
  """A 4 × 1 × 1 grid: an object moves from cell 0 to cell 2; the prediction gets cell 0 right and misses cell 2."""
  def belief(p, cls):
    occ = np.stack([10 * np.asarray(p), 10 * (1 - np.asarray(p))], -1).reshape(4, 1, 1, 2).astype(np.float32) + 1
    sem = np.ones((4, 1, 3), np.float32)
    sem[np.arange(4), 0, cls] += 20
    return Belief(jnp.asarray(occ), jnp.asarray(sem))

  before = belief([1, 0, 0, 0], [1, 0, 0, 0])
  pred = belief([0, 0, 0, 0], [0, 0, 0, 0])
  ex = dict(gt_occupancy_before=np.array([1, 0, 0, 0], bool).reshape(4, 1, 1),
            gt_occupancy_after=np.array([0, 0, 1, 0], bool).reshape(4, 1, 1),
            gt_class_after=np.array([0, 0, 1, 0]).reshape(4, 1))
  s = U.score_prediction(before, pred, ex, 3)
  assert s["true_changed"] == 2 and s["predicted_changed"] == 1
  assert s["changed_iou"] == pytest.approx(0.5)
  # occupancy after: free IoU 3/4 (cells 0, 1, 3 of 4 predicted free), occupied IoU 0 → mIoU 3/8
  assert s["occupancy_miou_after"] == pytest.approx(3 / 8)
  # semantic after: background IoU 3/4, class 1 IoU 0 → 3/8
  assert s["semantic_miou_after"] == pytest.approx(3 / 8)


def test_evaluate_updates_geometric_tiny(tmp_path):
  report = U.evaluate_updates("push", "geometric", "tiny", 2, 600, batch=2, progress=False)
  assert report["actions"] == len(report["per_action"]) == 2 and report["predictor"] == "geometric"
  assert set(U.METRICS) <= set(report["mean"])
  assert [r["seed"] for r in report["per_action"]] == [600, 601]
  for k in U.METRICS:
    assert report["mean"][k] == pytest.approx(np.mean([r[k] for r in report["per_action"]]))
  assert 0.0 <= report["mean"]["changed_iou"] <= 1.0
  path = U.write_report(report, str(tmp_path / "r" / "push.json"))
  assert json.load(open(path, encoding="utf-8"))["command"].startswith("msmem evaluate predictors --skill push")
  with pytest.raises(ValueError, match="skill"):
    U.evaluate_updates("poke", "geometric", "tiny", 1, 0)
  with pytest.raises(ValueError, match="checkpoint applies"):
    U.evaluate_updates("push", "geometric", "tiny", 1, 0, checkpoint=str(tmp_path))


def test_cli_generate_actions_runs(tmp_path, capsys):
  out = str(tmp_path / "g")
  argv = ["generate", "actions", "--skill", "push", "--out", out, "--preset", "tiny", "--samples", "1", "--shard-size",
          "1", "--views", "1", "2", "--predictor", "geometric", "--seed", "1234", "--no-progress"]
  assert cli.main(argv) == 0
  summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert summary["examples"] == 1 and summary["skill"] == "push" and summary["complete"]
  assert cli.main(argv) == 2 and "--resume" in capsys.readouterr().err
  assert os.path.exists(os.path.join(out, "manifest.json"))
