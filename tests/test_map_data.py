"""σ_o data job (`msmem_jax.data.map_data`, ``msmem generate maps``): layout and manifest, the same bytes for any
batch or shard size, exact resume, the refusal without --resume, and independent checks of the stored
observations, ground truth and VPP sequences (tiny preset, 3 scenes x 3 views)."""

import dataclasses
import json
import os
import shutil

import jax
import numpy as np
import pytest

import cli_probe  # tests/: msmem in a fresh interpreter, with the heavy modules it loaded

from msmem_jax import cli, configs
from msmem_jax.belief import expected_occupancy, integrate_observation, uniform_prior
from msmem_jax.data import map_cli
from msmem_jax.data import map_data as md
from msmem_jax.data import shards as S
from msmem_jax.data.grasp_data import scene_rng
from msmem_jax.info_gain import all_view_gains, vpp
from msmem_jax.sim.groundtruth import ground_truth
from msmem_jax.sim.library import default_library
from msmem_jax.sim.render import render

SEED = md.TRAIN_SEED_START
# scene 0 random, scene 1 VPP, scene 2 random (vpp_fraction 0.5 alternates); shards {0, 1} and {2}
CFG = md.MapDataConfig.from_preset(configs.get("tiny"), num_scenes=3, shard_size=2, num_views=3)
LIB = default_library()


def _probe(argv):
  proc, _ = cli_probe.probe(argv)
  assert proc.returncode == 0, proc.stderr
  return proc


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  out = str(tmp_path_factory.mktemp("maps") / "a")
  man = md.generate_map_data(out, CFG, seed=SEED, progress=False, batch_scenes=1)
  return out, man


def _shas(man):
  return {k: e["sha256"] for k, e in man["shards"].items()}


def test_layout_and_manifest(dataset):
  out, man = dataset
  assert man["complete"] and man["num_shards"] == 2 and man["num_examples"] == 3
  assert man["name"] == md.DATASET_NAME and man["seed"] == SEED
  assert man["config"]["preset"] == "tiny" and man["config"]["data"]["num_views"] == 3
  assert man["config"]["data"]["grid"] is not None and man["config"]["library"] == [c.name for c in LIB.classes]
  for entry in man["shards"].values():
    path = os.path.join(out, entry["file"])
    assert os.path.getsize(path) == entry["bytes"] and S.file_sha256(path) == entry["sha256"]
  assert sorted(os.listdir(out)) == ["manifest.json", "shard-00000.npz", "shard-00001.npz"]  # no .lock left
  data = md.MapDataset(out, verify=True)
  assert len(data) == 3 and data.seed == SEED
  v, (h, w), s, grid = 3, CFG.image_shape, CFG.scene.capacity, CFG.grid.shape
  want = dict(depth=((v, h, w), np.float32), labels=((v, h, w), np.int8), poses=((v, 4, 4), np.float32),
              view_ids=((v,), np.int32), view_gain=((v,), np.float32), sequence_kind=((), np.int8),
              occupancy=(grid, np.bool_), class_map=(grid[:2], np.int8), voxel_class=(grid, np.int8),
              scene_class_id=((s,), np.int32), scene_pos=((s, 3), np.float32), scene_quat=((s, 4), np.float32),
              scene_valid=((s,), np.bool_), scene_index=((), np.int64))
  for j, ex in enumerate(data):
    assert {k: (x.shape, x.dtype) for k, x in ex.items()} == {k: (sh, np.dtype(t)) for k, (sh, t) in want.items()}
    assert int(ex["scene_index"]) == j and int(ex["sequence_kind"]) == j % 2
    assert ex["occupancy"].any() and ex["scene_valid"].any() and (ex["labels"] > 0).any()
    assert np.isnan(ex["view_gain"][0]) and (np.isnan(ex["view_gain"]).all() == (j % 2 == 0))


def test_same_bytes_for_any_batch_and_shard_size(dataset, tmp_path):
  out, man = dataset
  batched = md.generate_map_data(str(tmp_path / "b"), CFG, seed=SEED, progress=False, batch_scenes=2)
  assert _shas(batched) == _shas(man)
  per_scene = md.generate_map_data(str(tmp_path / "c"), dataclasses.replace(CFG, shard_size=1), seed=SEED,
                                   progress=False)
  assert per_scene["num_shards"] == 3
  a, b = S.ShardedDataset(out).load(), S.ShardedDataset(str(tmp_path / "c")).load()
  assert sorted(a) == sorted(b)
  for k in a:
    assert a[k].tobytes() == b[k].tobytes(), k
  half = md.make_shard(0, SEED, dataclasses.replace(CFG, depth_dtype="float16"))
  np.testing.assert_array_equal(half["depth"], a["depth"][:2].astype(np.float16))
  assert all(half[k].tobytes() == a[k][:2].tobytes() for k in a if k != "depth")
  other = md.make_shard(0, SEED + 1, CFG, batch_scenes=1)
  assert not np.array_equal(other["scene_pos"], a["scene_pos"][:2])


def test_resume_makes_only_the_missing_shards(dataset, tmp_path, monkeypatch):
  out, man = dataset
  made = []
  real = md.make_shard

  def spy(i, *args, **kw):
    made.append(int(i))
    return real(i, *args, **kw)

  monkeypatch.setattr(md, "make_shard", spy)
  # a run stopped after its first shard, then resumed
  part = str(tmp_path / "partial")
  first = md.generate_map_data(part, CFG, seed=SEED, progress=False, shards=[0])
  assert not first["complete"] and made == [0]
  done = md.generate_map_data(part, CFG, seed=SEED, progress=False, resume=True)
  assert made == [0, 1] and done["complete"] and done["resumed"] == 1 and _shas(done) == _shas(man)
  # a lost shard file
  lost = str(tmp_path / "lost")
  shutil.copytree(out, lost)
  os.unlink(os.path.join(lost, "shard-00000.npz"))
  made.clear()
  again = md.generate_map_data(lost, CFG, seed=SEED, progress=False, resume=True)
  assert made == [0] and _shas(again) == _shas(man)
  # a different job is refused on resume
  with pytest.raises(ValueError, match="seed"):
    md.generate_map_data(lost, CFG, seed=SEED + 1, progress=False, resume=True)
  assert made == [0]


def test_refuses_an_existing_dataset_without_resume(dataset, capsys):
  out, _ = dataset
  with pytest.raises(ValueError, match="resume"):
    md.generate_map_data(out, CFG, seed=SEED, progress=False)
  assert cli.main(["generate", "maps", "--out", out, "--preset", "tiny"]) == 2
  err = capsys.readouterr().err
  assert len(err.strip().splitlines()) == 1 and "--resume" in err and "Traceback" not in err
  # before any work: nothing heavy is even imported
  proc = _probe(["generate", "maps", "--out", out, "--preset", "tiny"])
  assert proc.stdout.strip().splitlines()[-1] == "PROBE 2 []"
  assert "--resume" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_observations_equal_a_fresh_render(dataset):
  data = md.MapDataset(dataset[0])
  pool = CFG.pool()
  fresh = jax.jit(lambda scene, pose: render(scene, CFG.intrinsics, pose, LIB, CFG.shelf, stride=CFG.obs_stride))
  for ex in data:
    scene = md.example_scene(ex)
    for t, v in enumerate(ex["view_ids"]):
      np.testing.assert_array_equal(ex["poses"][t], np.asarray(pool.poses[v]))
      depth, labels = fresh(scene, ex["poses"][t])
      np.testing.assert_array_equal(ex["depth"][t], np.asarray(depth))  # NaN (no return) where it is NaN
      np.testing.assert_array_equal(ex["labels"][t], np.asarray(labels))


def test_ground_truth_and_scene_recomputed(dataset):
  data = md.MapDataset(dataset[0])
  truth = jax.jit(lambda scene: ground_truth(scene, CFG.grid, LIB, CFG.shelf))
  for j, ex in enumerate(data):
    gt = truth(md.example_scene(ex))
    np.testing.assert_array_equal(ex["occupancy"], np.asarray(gt.occupancy))
    np.testing.assert_array_equal(ex["class_map"], np.asarray(gt.class_map))
    np.testing.assert_array_equal(ex["voxel_class"], np.asarray(gt.voxel_class))
    scene = md.settled_scene(SEED, j, CFG, LIB)
    for name, key in (("class_id", "scene_class_id"), ("pos", "scene_pos"), ("quat", "scene_quat"),
                      ("valid", "scene_valid")):
      np.testing.assert_array_equal(ex[key], np.asarray(getattr(scene, name)))


def test_view_sequences(dataset):
  data = md.MapDataset(dataset[0])
  pool, grid = CFG.pool(), CFG.grid
  for j, ex in enumerate(data):
    views = ex["view_ids"]
    assert len(set(views.tolist())) == len(views) and views.min() >= 0
    drawn = scene_rng(SEED, j, 0).choice(pool.num_views, len(views), replace=False)
    if ex["sequence_kind"] == md.SEQUENCE_RANDOM:
      np.testing.assert_array_equal(views, drawn)
      continue
    assert views[0] == drawn[0]
    # the first VPP step, recomputed with the belief core (not the agent): fuse view 0, best unvisited view
    prior = uniform_prior(grid, LIB.n_classes)
    belief = jax.jit(lambda d, c, p: integrate_observation(prior, d, c, CFG.intrinsics, p, grid, CFG.observation,
                                                           CFG.obs_stride))(
        ex["depth"][0], ex["labels"][0].astype(np.int32), ex["poses"][0])
    visited = np.zeros(pool.num_views, bool)
    visited[views[0]] = True
    gains = np.asarray(jax.jit(lambda b: all_view_gains(expected_occupancy(b), pool, grid, CFG.ig))(belief))
    assert views[1] == int(np.argmax(np.where(visited, -np.inf, gains)))
    result = jax.jit(lambda b, x: vpp(b, pool, grid, CFG.ig, top_k=CFG.vpp_top_k, mode=CFG.vpp_mode, exclude=x))(
        belief, visited)
    assert int(result.best_view) == views[1]
    np.testing.assert_allclose(ex["view_gain"][1], gains[views[1]], rtol=1e-5)
    np.testing.assert_allclose(ex["view_gain"][1], float(result.first[views[1]]), rtol=1e-5)


def test_sequence_kind_rule():
  assert [md.sequence_kind(j, 0.5) for j in range(6)] == [0, 1, 0, 1, 0, 1]
  assert {md.sequence_kind(j, 0.0) for j in range(50)} == {md.SEQUENCE_RANDOM}
  assert {md.sequence_kind(j, 1.0) for j in range(50)} == {md.SEQUENCE_VPP}
  assert sum(md.sequence_kind(j, 0.3) for j in range(100)) == 30


def test_batches_are_deterministic(dataset):
  data = md.MapDataset(dataset[0], cache_shards=1)
  full = list(data.batches(1, seed=7, epoch=2))
  assert [int(b["index"][0]) for b in full] == md.epoch_order(3, 7, 2).tolist()
  again = list(data.batches(1, seed=7, epoch=2, position=1))
  assert len(again) == 2
  for a, b in zip(full[1:], again):
    assert sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
  pair = next(data.batches(2, seed=7, epoch=2, keys=("depth", "poses", "occupancy")))
  assert sorted(pair) == ["depth", "index", "occupancy", "poses"] and pair["depth"].shape[:2] == (2, 3)
  assert data.num_batches(2) == 1 and data.num_batches(2, drop_remainder=False) == 2
  assert len(list(data.batches(2, drop_remainder=False))) == 2
  assert not np.array_equal(md.epoch_order(100, 7, 0), md.epoch_order(100, 7, 1))
  with pytest.raises(ValueError, match="batch_size"):
    next(data.batches(0))


def test_cli_runs_the_job_and_prints_one_summary_line(tmp_path, capsys):
  out = str(tmp_path / "cli")
  argv = ["generate", "maps", "--out", out, "--preset", "tiny", "--scenes", "2", "--views", "3", "--shard-size", "1",
          "--no-progress"]
  assert cli.main(argv) == 0
  line = capsys.readouterr().out.strip().splitlines()
  assert len(line) == 1
  summary = json.loads(line[0])
  assert summary["complete"] and summary["scenes"] == 2 and summary["made"] == 2 and summary["seed"] == 1000
  assert summary["vpp_scenes"] == 1 and summary["preset"] == "tiny" and summary["bytes"] > 0
  assert cli.main(argv + ["--resume"]) == 0
  assert json.loads(capsys.readouterr().out)["made"] == 0
  assert cli.main(argv[:-1] + ["--seed", "5"]) == 2  # refused (exists), before the seed warning
  assert cli.main(argv + ["--resume", "--seed", "1001"]) == 2  # another job: refused, one line
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 2 and all(e.startswith("msmem generate maps: error: ") for e in err)


def test_cli_help_lists_the_options_with_defaults():
  proc = _probe(["generate", "maps", "--help"])
  out = proc.stdout
  assert out.startswith("usage: msmem generate maps") and out.strip().splitlines()[-1] == "PROBE 0 []"
  for opt in ("--out", "--preset", "--scenes", "--views", "--seed", "--shard-size", "--resume", "--vpp-fraction"):
    assert opt in out, opt
  for default in ("(default: small)", "(default: 1000)", "(default: 0.5)", "tiny 4, small 1000, paper 4000"):
    assert default in " ".join(out.split()), default
  assert "evaluation" in out and ">= 1000" in out
  top = _probe(["generate", "--help"]).stdout
  assert "maps" in top and top.strip().splitlines()[-1] == "PROBE 0 []"


def test_help_mirrors_the_job_sizes():
  assert map_cli.HELP_SIZES == {k: (v["num_scenes"], v["shard_size"], v["num_views"])
                                for k, v in md.PRESET_SIZES.items()}
  assert map_cli.TRAIN_SEED_START == md.TRAIN_SEED_START
  assert tuple(map_cli.PRESETS) == tuple(md.PRESET_SIZES)


def test_config_validation():
  with pytest.raises(ValueError, match="vpp_fraction"):
    md.MapDataConfig(vpp_fraction=1.5)
  with pytest.raises(ValueError, match="depth_dtype"):
    md.MapDataConfig(depth_dtype="int8")
  with pytest.raises(ValueError, match="unknown"):
    md.MapDataConfig.from_preset(configs.get("tiny"), no_such=1)
  small = md.MapDataConfig.from_preset(configs.get("small"))
  assert (small.num_scenes, small.num_views, small.obs_stride, small.grid) == (1000, 10, 4, configs.get("small").grid)
  assert small.observation == configs.get("small").episode.predictor.config.observation
  with pytest.raises(ValueError, match="num_views"):
    md.make_shard(0, SEED, md.MapDataConfig.from_preset(configs.get("tiny"), num_views=301))
