"""Saved beliefs and recorded frames (`msmem_jax.io`), saved episodes (`eval.episode_io`) and ``msmem map``
(`eval.recorded`): bit-exact round trips, atomic writes, and files that cannot be used raise a ValueError naming
the file (one line and exit status 2 from the command line)."""

import json
import os
import shutil

import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

import msmem_jax as mm
from msmem_jax import io as mio
from msmem_jax.belief import Belief, integrate_observation, uniform_prior
from msmem_jax.geometry.camera import Intrinsics
from msmem_jax.geometry.grid import GridSpec

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(ROOT, "assets", "frames_example")
#: An off-preset grid: origin values that are not short decimals in binary, so a lossy round trip would show.
GRID = GridSpec((-0.1 + 0.2 / 3, 1e-3 / 7, -0.05), 0.0173, (5, 4, 3))


def _belief(grid=GRID, n_classes=4, seed=0) -> Belief:
  rng = np.random.default_rng(seed)
  occ = rng.uniform(0.5, 30.0, grid.shape + (2,)).astype(np.float32)
  sem = rng.uniform(0.5, 30.0, grid.shape2d + (n_classes,)).astype(np.float32)
  return Belief(jnp.asarray(occ), jnp.asarray(sem))


def _arrays(path) -> dict:
  with np.load(path) as f:
    return {k: f[k] for k in f.files}


# --------------------------------------------------------------------------------------------- beliefs
def test_belief_round_trip_is_bit_exact_with_its_grid_names_and_metadata(tmp_path):
  belief = _belief()
  path = tmp_path / "b.belief"  # written as named: no .npz appended
  names = ("background", "box", "can", "bottle")
  assert mio.save_belief(path, belief, GRID, names, metadata=dict(frames=3, note="test")) == str(path)
  saved = mm.load_belief(path)
  assert isinstance(saved, mm.SavedBelief) and saved.grid == GRID and saved.class_names == names
  assert saved.grid.origin == GRID.origin and saved.grid.voxel_size == GRID.voxel_size  # every float bit
  assert saved.metadata == dict(frames=3, note="test")
  for got, want in ((saved.belief.occupancy, belief.occupancy), (saved.belief.semantic, belief.semantic)):
    assert isinstance(got, jnp.ndarray) and got.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(got).view(np.uint32), np.asarray(want).view(np.uint32))
  # the documented layout, readable with numpy alone
  a = _arrays(path)
  assert str(a["format"]) == "msmem_jax.belief" and int(a["version"]) == 1
  assert a["occupancy"].shape == GRID.shape + (2,) and a["grid_shape"].tolist() == list(GRID.shape)
  assert list(a["class_names"]) == list(names)
  assert os.listdir(tmp_path) == ["b.belief"]  # no temporary file left behind
  bare = mio.load_belief(mio.save_belief(tmp_path / "bare.npz", belief, GRID))
  assert bare.class_names is None and bare.metadata is None


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
  path = tmp_path / "b.npz"
  mio.save_belief(path, _belief(seed=1), GRID)
  before = path.read_bytes()

  def replace(*args):
    raise OSError(28, "No space left on device")

  monkeypatch.setattr(os, "replace", replace)
  with pytest.raises(OSError, match="No space"):
    mio.save_belief(path, _belief(seed=2), GRID)
  assert path.read_bytes() == before and os.listdir(tmp_path) == ["b.npz"]


def test_save_belief_refuses_a_bad_belief_grid_or_names(tmp_path):
  path = tmp_path / "b.npz"
  with pytest.raises(ValueError, match="grid.shape"):
    mio.save_belief(path, _belief(), GridSpec((0, 0, 0), 0.01, (5, 4, 4)))
  nan = _belief()
  nan = Belief(nan.occupancy.at[0, 0, 0, 0].set(jnp.nan), nan.semantic)
  with pytest.raises(ValueError, match="finite"):
    mio.save_belief(path, nan, GRID)
  with pytest.raises(ValueError, match="class_names"):
    mio.save_belief(path, _belief(), GRID, ["background", "box"])
  with pytest.raises(ValueError, match="grid must be a GridSpec"):
    mio.save_belief(path, _belief(), None)
  with pytest.raises(ValueError, match="metadata"):
    mio.save_belief(path, _belief(), GRID, metadata=dict(x=object()))
  assert not path.exists()


def _good(tmp_path):
  path = tmp_path / "good.npz"
  mio.save_belief(path, _belief(), GRID, ("background", "a", "b", "c"), dict(k=1))
  return _arrays(path)


def _case(a, name):
  a = dict(a)
  if name == "no_format":
    del a["format"]
  elif name == "other_format":
    a["format"] = np.array("msmem_jax.episode")
  elif name == "newer_version":
    a["version"] = np.array(2, np.int64)
  elif name == "occupancy_vs_grid":
    a["grid_shape"] = np.array([5, 4, 4], np.int64)
  elif name == "semantic_vs_occupancy":
    a["semantic"] = a["semantic"][:, :3]
  elif name == "nan_evidence":
    a["occupancy"] = a["occupancy"].copy()
    a["occupancy"][1, 1, 1, 1] = np.nan
  elif name == "zero_evidence":
    a["semantic"] = np.zeros_like(a["semantic"])
  elif name == "bad_grid":
    a["grid_voxel_size"] = np.array(-0.01)
  elif name == "integer_evidence":
    a["occupancy"] = np.ones(a["occupancy"].shape, np.int32)
  elif name == "class_names":
    a["class_names"] = np.array(["background", "a"])
  elif name == "no_semantic":
    del a["semantic"]
  elif name == "metadata":
    a["metadata"] = np.array("[1, 2")
  return a


CASES = {
    "no_format": "no 'format' array", "other_format": "'msmem_jax.episode' file", "newer_version": "newer msmem_jax",
    "occupancy_vs_grid": "expected grid.shape", "semantic_vs_occupancy": "disagree", "nan_evidence": "finite",
    "zero_evidence": "positive", "bad_grid": "bad grid", "integer_evidence": "floating-point",
    "class_names": "class_names", "no_semantic": "no 'semantic' array", "metadata": "Expecting"
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_mismatched_belief_file_raises_value_error_naming_the_file(tmp_path, case):
  path = tmp_path / f"{case}.npz"
  np.savez(path, **_case(_good(tmp_path), case))
  with pytest.raises(ValueError) as e:
    mio.load_belief(path)
  assert str(e.value).startswith(f"{path}: ") and CASES[case] in str(e.value), str(e.value)
  assert "\n" not in str(e.value)


@pytest.mark.parametrize("kind", ["garbage", "truncated", "npy", "empty", "folder"])
def test_a_corrupt_belief_file_raises_value_error_naming_the_file(tmp_path, kind):
  good = tmp_path / "good.npz"
  mio.save_belief(good, _belief(), GRID)
  path = tmp_path / f"{kind}.npz"
  if kind == "garbage":
    path.write_bytes(b"not a belief at all" * 10)
  elif kind == "truncated":
    path.write_bytes(good.read_bytes()[:len(good.read_bytes()) // 2])
  elif kind == "npy":
    with open(path, "wb") as f:
      np.save(f, np.ones(3))
  elif kind == "empty":
    path.write_bytes(b"")
  else:
    path.mkdir()
  with pytest.raises(ValueError, match="saved belief") as e:
    mio.load_belief(path)
  assert str(e.value).startswith(f"{path}: ")
  with pytest.raises(FileNotFoundError):
    mio.load_belief(tmp_path / "missing.npz")


# ---------------------------------------------------------------------------------------- recorded frames
INTR = Intrinsics(30.0, 31.0, 8.2, 5.9, 16, 12)


def _frames(n=3, seed=0):
  rng = np.random.default_rng(seed)
  poses = np.asarray(mm.viewpoint_pool(), np.float64)[[245, 215, 275, 150][:n]]
  depth = rng.uniform(0.1, 1.2, (n, INTR.height, INTR.width)).astype(np.float32)
  depth[:, 0, :3] = np.nan
  depth[:, 1, 0] = 0.0
  labels = rng.integers(-1, 15, depth.shape).astype(np.int32)
  return poses, depth, labels


@pytest.mark.parametrize("image_format", ["png", "npy"])
def test_write_frames_then_open_frames_round_trip(tmp_path, image_format):
  poses, depth, labels = _frames()
  frames = mio.write_frames(tmp_path / "f", INTR, poses, depth, labels, class_names=("bg",) + ("x",) * 14,
                            image_format=image_format)
  assert len(frames) == 3 and frames.names == ("000000", "000001", "000002") and frames.intrinsics == INTR
  np.testing.assert_array_equal(frames.poses, poses)
  assert frames.class_names == ("bg",) + ("x",) * 14
  for i in range(3):
    d, l = frames.depth(i), frames.labels(i)
    assert d.dtype == np.float32 and d.shape == (12, 16) and l.dtype == np.int32
    nan = ~np.isfinite(depth[i]) | (depth[i] == 0)
    np.testing.assert_array_equal(np.isnan(d), nan)
    np.testing.assert_array_equal(l, labels[i])
    if image_format == "npy":
      np.testing.assert_array_equal(d[~nan], depth[i][~nan])
    else:  # millimetres
      assert np.abs(d[~nan] - depth[i][~nan]).max() <= 0.5e-3 + 1e-6
  if image_format == "png":
    with Image.open(frames.depth_files[0]) as im:
      assert im.mode == "I;16"
    with Image.open(frames.label_files[0]) as im:
      assert im.mode == "L" and 255 in np.asarray(im)  # 8-bit, 255 = no label
  # ids >= 255 go to 16-bit label PNGs (65535 = no label); no labels/ folder: all -1
  big = mio.write_frames(tmp_path / "g", INTR, poses[:1], depth[:1], np.where(labels[:1] > 3, 300, labels[:1]))
  assert set(np.unique(big.labels(0))) <= {-1, 0, 1, 2, 3, 300}
  bare = mio.write_frames(tmp_path / "h", INTR, poses[:1], depth[:1])
  assert bare.label_files is None and (bare.labels(0) == -1).all()


def _folder(tmp_path):
  dst = tmp_path / "frames"
  shutil.copytree(EXAMPLE, dst)
  return dst


def _break(folder, case):
  """Break a copy of the shipped example; returns the file the error must name."""
  if case == "missing_pose":
    poses = json.loads((folder / "poses.json").read_text())
    del poses["000002"]
    (folder / "poses.json").write_text(json.dumps(poses))
    return folder / "poses.json", "no pose for frame '000002'"
  if case == "short_pose_list":
    poses = json.loads((folder / "poses.json").read_text())
    (folder / "poses.json").write_text(json.dumps([poses[k] for k in sorted(poses)][:3]))
    return folder / "poses.json", "3 poses for 4 depth images"
  if case == "short_poses_npy":
    poses = json.loads((folder / "poses.json").read_text())
    (folder / "poses.json").unlink()
    np.save(folder / "poses.npy", np.asarray([poses[k] for k in sorted(poses)][:2]))
    return folder / "poses.npy", "frame '000002' and after have none"
  if case == "depth_shape":
    Image.fromarray(np.ones((100, 50), np.uint16)).save(folder / "depth" / "000001.png")
    return folder / "depth" / "000001.png", "shape (100, 50), expected (height, width) = (240, 320)"
  if case == "depth_8bit":
    Image.fromarray(np.ones((240, 320), np.uint8)).save(folder / "depth" / "000003.png")
    return folder / "depth" / "000003.png", "16-bit"
  if case == "depth_npy_int":
    (folder / "depth" / "000000.png").unlink()
    np.save(folder / "depth" / "000000.npy", np.ones((240, 320), np.int32))
    return folder / "depth" / "000000.npy", "floating-point metres"
  if case == "labels_missing":
    (folder / "labels" / "000001.png").unlink()
    return folder / "labels", "no label image for frame '000001'"
  if case == "label_shape":
    np.save(folder / "labels" / "000000.npy", np.zeros((240, 321), np.int32))
    (folder / "labels" / "000000.png").unlink()
    return folder / "labels" / "000000.npy", "expected (height, width)"
  if case == "not_rigid":
    poses = json.loads((folder / "poses.json").read_text())
    poses["000000"][0][0] = 2.0
    (folder / "poses.json").write_text(json.dumps(poses))
    return folder / "poses.json", "orthonormal"
  if case == "no_intrinsics":
    (folder / "intrinsics.json").unlink()
    return folder, "no intrinsics.json"
  if case == "bad_intrinsics":
    (folder / "intrinsics.json").write_text(json.dumps(dict(fx=1, fy=1, cx=0, cy=0, width=320)))
    return folder / "intrinsics.json", "height"
  if case == "two_files":
    np.save(folder / "depth" / "000000.npy", np.ones((240, 320), np.float32))
    return folder / "depth", "two files"
  raise AssertionError(case)


BROKEN = [
    "missing_pose", "short_pose_list", "short_poses_npy", "depth_shape", "depth_8bit", "depth_npy_int",
    "labels_missing", "label_shape", "not_rigid", "no_intrinsics", "bad_intrinsics", "two_files"
]


@pytest.mark.parametrize("case", BROKEN)
def test_a_broken_frames_folder_raises_value_error_naming_the_file(tmp_path, case):
  folder = _folder(tmp_path)
  where, what = _break(folder, case)
  with pytest.raises(ValueError) as e:
    mio.open_frames(folder)
  assert str(e.value).startswith(str(where)) and what in str(e.value), str(e.value)


def test_the_shipped_example_opens_and_is_small():
  frames = mio.open_frames(EXAMPLE)
  assert len(frames) == 4 and frames.intrinsics.width == 320 and frames.label_files is not None
  assert frames.class_names is not None and len(frames.class_names) == 15
  size = sum(os.path.getsize(os.path.join(r, n)) for r, _, names in os.walk(EXAMPLE) for n in names)
  assert size < 1_000_000
  assert "make_frames_example.py" in open(os.path.join(EXAMPLE, "README.txt")).read()
  d = frames.depth(0)
  assert 0.1 < np.nanmin(d) and np.nanmax(d) < 1.5 and np.isfinite(d).mean() > 0.5


def test_default_stride_keeps_the_preset_cameras_ray_spacing():
  from msmem_jax import configs  # pylint: disable=import-outside-toplevel
  from msmem_jax.eval.recorded import default_stride  # pylint: disable=import-outside-toplevel

  small, tiny = configs.get("small").episode, configs.get("tiny").episode
  assert default_stride(Intrinsics.mem(), small) == small.obs_stride == 4
  half = Intrinsics.from_fov(58.0, 320, 240)
  assert default_stride(half, small) == 2 and default_stride(half, tiny) == 4
  assert default_stride(Intrinsics.from_fov(58.0, 64, 48), small) == 1


def test_map_frames_names_the_label_file_with_an_unknown_class_and_needs_a_class_count(tmp_path):
  from msmem_jax.eval.episodes import EPISODE_PREDICTOR  # pylint: disable=import-outside-toplevel
  from msmem_jax.eval.recorded import map_frames  # pylint: disable=import-outside-toplevel

  poses, depth, labels = _frames(2)
  grid = GridSpec.preset("tiny")
  frames = mio.write_frames(tmp_path / "f", INTR, poses, depth, np.where(labels == 3, 20, labels))
  with pytest.raises(ValueError, match="n_classes is needed"):
    map_frames(frames, grid, EPISODE_PREDICTOR)
  with pytest.raises(ValueError) as e:
    map_frames(frames, grid, EPISODE_PREDICTOR, n_classes=15)
  assert str(e.value).startswith(frames.label_files[0]) and "[-1, 15)" in str(e.value)
  ok = mio.write_frames(tmp_path / "g", INTR, poses, depth, labels)
  belief = map_frames(ok, grid, EPISODE_PREDICTOR, n_classes=15)
  assert float(belief.occupancy.sum()) > float(uniform_prior(grid, 15).occupancy.sum())


# ------------------------------------------------------------------------------------------- msmem map
def _reference_belief(folder, grid, stride):
  """Fuse the example's frames with `integrate_observation` directly, reading the files with PIL and json only."""
  from msmem_jax.eval.episodes import EPISODE_OBSERVATION  # pylint: disable=import-outside-toplevel

  intr = Intrinsics(**json.loads(open(os.path.join(folder, "intrinsics.json")).read()))
  poses = json.loads(open(os.path.join(folder, "poses.json")).read())
  belief = uniform_prior(grid, 15)
  for name in sorted(poses):
    mm_ = np.asarray(Image.open(os.path.join(folder, "depth", f"{name}.png"))).astype(np.float32)
    depth = np.where(mm_ > 0, mm_ / 1000.0, np.nan).astype(np.float32)
    ids = np.asarray(Image.open(os.path.join(folder, "labels", f"{name}.png"))).astype(np.int32)
    labels = np.where(ids == 255, -1, ids).astype(np.int32)
    belief = integrate_observation(belief, depth, labels, intr, np.asarray(poses[name]), grid, EPISODE_OBSERVATION,
                                   stride=stride)
  return belief


def test_msmem_map_writes_the_belief_and_figure_equal_to_direct_fusion(tmp_path, capsys):
  from msmem_jax import cli  # pylint: disable=import-outside-toplevel

  out = tmp_path / "map"
  argv = ["map", "--frames", EXAMPLE, "--out", str(out), "--preset", "tiny", "--predictor", "geometric", "--cache", ""]
  assert cli.main(argv) == 0
  text = capsys.readouterr().out
  assert "fused 4 frame(s)" in text and "geometric sigma_o" in text and "belief.npz" in text
  for name in ("belief.npz", "belief.png", "map.json"):
    assert (out / name).stat().st_size > 1000 or name == "map.json"
  saved = mio.load_belief(out / "belief.npz")
  grid = GridSpec.preset("tiny")
  summary = json.loads((out / "map.json").read_text())
  assert summary["stride"] == 4 and summary["predictor"] == "geometric" and summary["frames"]["frames"] == 4
  assert saved.grid == grid and saved.class_names[0] == "background" and saved.metadata["source"] == "msmem map"
  assert summary["belief"]["likely_occupied"] > 100 and summary["belief"]["labelled_cells"] > 100
  want = _reference_belief(EXAMPLE, grid, 4)
  np.testing.assert_array_equal(np.asarray(saved.belief.occupancy), np.asarray(want.occupancy))
  np.testing.assert_array_equal(np.asarray(saved.belief.semantic), np.asarray(want.semantic))


@pytest.mark.parametrize("case", ["missing_pose", "depth_shape"])
def test_msmem_map_on_a_broken_folder_fails_in_one_line(tmp_path, capsys, case):
  from msmem_jax import cli  # pylint: disable=import-outside-toplevel

  folder = _folder(tmp_path)
  where, what = _break(folder, case)
  frames, out = str(folder), str(tmp_path / "out")
  status = cli.main([
      "map", "--frames", frames, "--out", out, "--preset", "tiny", "--predictor", "geometric", "--cache", "", "--quiet"
  ])
  err = capsys.readouterr().err.strip().splitlines()
  assert status == 2 and len(err) == 1, err
  assert err[0].startswith(f"msmem map: error: {where}") and what in err[0]
  assert not (tmp_path / "out" / "belief.npz").exists()


def test_msmem_map_as_a_process_exits_non_zero_with_one_line(tmp_path):
  import cli_probe  # pylint: disable=import-outside-toplevel

  folder = _folder(tmp_path)
  _break(folder, "missing_pose")
  out = str(tmp_path / "out")
  proc, last = cli_probe.probe(["map", "--frames", str(folder), "--out", out, "--cache", "", "--quiet"])
  assert last.startswith("PROBE 2") and "Traceback" not in proc.stderr
  lines = proc.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("msmem map: error: ") and "000002" in lines[0], proc.stderr
  proc, last = cli_probe.probe(["map", "--frames", str(tmp_path / "nowhere"), "--out", str(tmp_path / "out")])
  assert last == "PROBE 2 []" and proc.stderr.strip().endswith("no such folder (a folder of recorded frames; see "
                                                               "msmem map --help)")


# --------------------------------------------------------------------------------------------- episodes
def _episode(ground_truth=True):
  from msmem_jax.eval.episodes import EpisodeResult, StepLog  # pylint: disable=import-outside-toplevel
  from msmem_jax.sim.groundtruth import GroundTruth  # pylint: disable=import-outside-toplevel
  from msmem_jax.sim.types import Scene  # pylint: disable=import-outside-toplevel

  rng = np.random.default_rng(3)
  base = dict(next_view=7, value=0.1 + 0.2, view_utility=1 / 3, best_push=-np.inf, best_grasp=float("-inf"), cdc=0.0,
              success=True, moved=0, occupancy_miou=0.71234567890123, occupancy_iou_occupied=2**-40,
              semantic_miou=1e-300, displacement=0.0, drops=0, removed=0, manipulation_allowed=False, t_candidates=0.0,
              t_decide=1.5e-3, t_execute=0.0, t_observe=0.25)
  steps = [
      StepLog(0, "view", 245, **base),
      StepLog(1, "push", 3, **dict(base, best_push=0.5, moved=2, displacement=0.0123, manipulation_allowed=True),
              push_start=(-0.1, 0.05), push_end=(0.1 / 3, 0.2)),
      StepLog(2, "grasp", 0, **dict(base, success=False, best_grasp=2.5), grasp_center=(0.01, 0.2, 0.07),
              grasp_baseline=(1.0, 0.0, 0.0), grasp_width=0.085)
  ]

  def scene(k):
    return Scene(jnp.asarray(rng.integers(0, 15, k), jnp.int32), jnp.asarray(rng.normal(size=(k, 3)), jnp.float32),
                 jnp.asarray(rng.normal(size=(k, 4)), jnp.float32), jnp.asarray(rng.random(k) > 0.3))

  def truth():
    return GroundTruth(jnp.asarray(rng.random(GRID.shape) > 0.5),
                       jnp.asarray(rng.integers(0, 4, GRID.shape2d), jnp.int32),
                       jnp.asarray(rng.integers(0, 4, GRID.shape), jnp.int32))

  gts = (truth(), truth()) if ground_truth else (None, None)
  return EpisodeResult("ms-mem", steps, scene(6), scene(6), _belief(seed=4), _belief(seed=5), gts[0], gts[1], 1)


def _assert_same_episode(got, want):
  import dataclasses  # pylint: disable=import-outside-toplevel

  assert got.policy == want.policy and got.compiles == want.compiles
  assert got.steps == want.steps and all(type(s) is type(t) for s, t in zip(got.steps, want.steps))
  for s, t in zip(got.steps, want.steps):
    assert [type(x) for x in s] == [type(x) for x in t], s
  for name in ("belief_start", "belief", "scene_start", "scene_end", "ground_truth_start", "ground_truth"):
    a, b = getattr(got, name), getattr(want, name)
    if b is None:
      assert a is None, name
      continue
    fields = b._fields if hasattr(b, "_fields") else [f.name for f in dataclasses.fields(b)]
    for f in fields:
      x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
      assert x.dtype == y.dtype and x.shape == y.shape, (name, f)
      np.testing.assert_array_equal(x.view(np.uint8), y.view(np.uint8), err_msg=f"{name}.{f}")


@pytest.mark.parametrize("ground_truth", [True, False], ids=["with-ground-truth", "without"])
def test_episode_round_trip_keeps_step_logs_and_arrays_exactly(tmp_path, ground_truth):
  from msmem_jax.eval import load_episode, save_episode  # pylint: disable=import-outside-toplevel

  result = _episode(ground_truth)
  path = save_episode(tmp_path / "e.npz", result)
  got = load_episode(path)
  _assert_same_episode(got, result)
  assert got.steps[1].push_start == (-0.1, 0.05) and np.isneginf(got.steps[0].best_push)
  assert got.steps[0].push_start is None and got.final.grasp_width == 0.085
  assert os.listdir(tmp_path) == ["e.npz"]


def test_episode_and_belief_files_are_told_apart(tmp_path):
  from msmem_jax.eval import load_episode, save_episode  # pylint: disable=import-outside-toplevel

  ep = save_episode(tmp_path / "e.npz", _episode())
  b = mio.save_belief(tmp_path / "b.npz", _belief(), GRID)
  with pytest.raises(ValueError, match=r"e\.npz: this is a 'msmem_jax\.episode' file, not a 'msmem_jax\.belief'"):
    mio.load_belief(ep)
  with pytest.raises(ValueError, match=r"b\.npz: this is a 'msmem_jax\.belief' file"):
    load_episode(b)
  a = _arrays(ep)
  meta = json.loads(str(a["meta"]))
  meta["step_fields"].append("new_field")
  for row in meta["steps"]:
    row["new_field"] = 1
  np.savez(tmp_path / "newer.npz", **dict(a, meta=np.array(json.dumps(meta))))
  with pytest.raises(ValueError, match="newer.npz: step fields \\['new_field'\\]"):
    load_episode(tmp_path / "newer.npz")
  del a["belief.semantic"]
  np.savez(tmp_path / "part.npz", **a)
  with pytest.raises(ValueError, match="part.npz: no belief.semantic array"):
    load_episode(tmp_path / "part.npz")


@pytest.mark.slow  # compiles the tiny episode programs (~1 min of CPU on a cold cache)
def test_msmem_run_saves_a_belief_and_an_episode_that_load_back_exactly(tmp_path, monkeypatch):
  from msmem_jax import cli, configs  # pylint: disable=import-outside-toplevel
  from msmem_jax.eval import episodes, load_episode  # pylint: disable=import-outside-toplevel

  made = []

  def run_episode(*args, **kwargs):
    made.append(real(*args, **kwargs))
    return made[-1]

  real = episodes.run_episode
  monkeypatch.setattr(episodes, "run_episode", run_episode)
  out = tmp_path / "run"
  assert cli.main(["run", "--preset", "tiny", "--steps", "1", "--out", str(out), "--cache", "", "--quiet"]) == 0
  (result,) = made
  _assert_same_episode(load_episode(out / "episode.npz"), result)
  saved = mio.load_belief(out / "belief.npz")
  assert saved.grid == configs.get("tiny").grid and saved.metadata["policy"] == "ms-mem"
  np.testing.assert_array_equal(np.asarray(saved.belief.occupancy), np.asarray(result.belief.occupancy))
  np.testing.assert_array_equal(np.asarray(saved.belief.semantic), np.asarray(result.belief.semantic))
  logged = [json.loads(line) for line in (out / "steps.jsonl").read_text().splitlines()]
  assert [row["action"] for row in logged] == [s.action for s in result.steps]
