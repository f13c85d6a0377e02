"""FE-vMF data job (`msmem_jax.data.grasp_data`, `experiments/generate_grasp_data.py`): shapes, labels,
ground-truth validity, determinism, and a real kill-and-resume of the job in a subprocess."""

import hashlib
import json
import os
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest

from msmem_jax.data import grasp_data as gd
from msmem_jax.data import shards as S
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.sim import antipodal as ap
from msmem_jax.sim.library import default_library
from msmem_jax.sim.render import quat_to_mat
from msmem_jax.sim.types import Scene, ShelfSpec

import hang_guard  # noqa: E402  pylint: disable=wrong-import-order  (tests/)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "experiments", "generate_grasp_data.py")  # thin wrapper of msmem_jax.data.generate_cli
sys.path.insert(0, os.path.join(ROOT, "experiments"))
import generate_grasp_data as job  # noqa: E402  pylint: disable=wrong-import-position

CFG = gd.GraspDataConfig.tiny()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  out = str(tmp_path_factory.mktemp("grasp_data"))
  man = gd.generate_grasp_data(out, CFG, seed=0, progress=False)
  return out, man, S.ShardedDataset(out, verify=True).load()


def _scene(data, i):
  return Scene(data["scene_class_id"][i], data["scene_pos"][i], data["scene_quat"][i], data["scene_valid"][i])


def test_dataset_shapes_and_dtypes(dataset):
  out, man, d = dataset
  assert man["complete"] and man["num_shards"] == 2 and man["num_examples"] == 4
  n, m, s, v = CFG.num_points, CFG.num_gt[1], CFG.scene.capacity, CFG.num_views[1]
  expect = dict(points=((n, 3), np.float32), point_mask=((n,), bool), point_class=((n,), np.int16),
                q=((n,), bool), approach=((n, 3), np.float32), baseline=((n, 3), np.float32),
                width=((n,), np.float32), contact_index=((n,), np.int32), contact_distance=((n,), np.float32),
                gt_contact1=((m, 3), np.float32), gt_contact2=((m, 3), np.float32), gt_baseline=((m, 3), np.float32),
                gt_approach=((m, 3), np.float32), gt_width=((m,), np.float32), gt_slot=((m,), np.int16),
                gt_mask=((m,), bool), scene_class_id=((s,), np.int32), scene_pos=((s, 3), np.float32),
                scene_quat=((s, 4), np.float32), scene_valid=((s,), bool), view_ids=((v,), np.int32),
                num_views=((), np.int32), scene_index=((), np.int64), num_candidates=((), np.int32),
                num_prefiltered=((), np.int32), num_checked=((), np.int32), num_free=((), np.int32))
  assert set(d) == set(expect)
  for k, (shape, dtype) in expect.items():
    assert d[k].shape == (4,) + shape, k
    assert d[k].dtype == dtype, k
  np.testing.assert_array_equal(d["scene_index"], np.arange(4))
  assert np.all((d["num_views"] >= CFG.num_views[0]) & (d["num_views"] <= CFG.num_views[1]))
  assert np.all(d["gt_mask"].sum(1) >= 1) and np.all(d["gt_mask"].sum(1) <= CFG.num_gt[1])
  assert np.all(d["point_mask"].sum(1) > 0.5 * n)
  assert man["config"]["data"]["num_points"] == n and "jax" in man["versions"]


def test_labels_are_consistent_with_the_gt_contacts(dataset):
  _, _, d = dataset
  r = CFG.label_radius
  for i in range(4):
    pts = d["points"][i][d["point_mask"][i]].astype(np.float64)
    g = d["gt_mask"][i]
    c1, c2 = d["gt_contact1"][i][g], d["gt_contact2"][i][g]
    contacts = np.concatenate([c1, c2]).astype(np.float64)
    dist = np.linalg.norm(pts[:, None] - contacts[None], axis=-1)  # brute force (P, 2G)
    q = d["q"][i][d["point_mask"][i]]
    # every positive point lies within the radius of a GT contact, every negative one does not
    np.testing.assert_array_equal(q, dist.min(1) <= r)
    assert q.any()
    # every GT contact has its nearest point labelled when that point is within the radius
    near = dist.argmin(0)
    within = dist.min(0) <= r
    assert np.all(q[near[within]])
    # a†, b†, w† are those of the nearest contact; b† points towards the other finger
    j = dist.argmin(1)[q]
    other = np.r_[c2, c1][j]  # the other finger's contact: c2 for a first-finger contact, c1 for a second
    here = contacts[j]
    w = np.r_[d["gt_width"][i][g], d["gt_width"][i][g]][j]
    b_true = (other - here) / w[:, None]
    np.testing.assert_allclose(d["baseline"][i][d["point_mask"][i]][q], b_true, atol=1e-4)
    np.testing.assert_allclose(d["width"][i][d["point_mask"][i]][q], w, atol=1e-7)
    a = d["approach"][i][d["point_mask"][i]][q]
    assert np.abs(np.einsum("ij,ij->i", a, b_true)).max() < 1e-4
    assert np.all(d["width"][i][~d["q"][i]] == 0) and np.all(d["baseline"][i][~d["q"][i]] == 0)


def test_gt_grasps_are_valid_in_their_scene(dataset):
  from msmem_jax.sim.grasp_collisions import scene_grasp_collisions  # pylint: disable=import-outside-toplevel

  _, _, d = dataset
  lib = default_library()
  for i in range(4):
    scene = _scene(d, i)
    g = d["gt_mask"][i]
    c1, c2, b, a, w = (d[k][i][g].astype(np.float64) for k in ("gt_contact1", "gt_contact2", "gt_baseline",
                                                                 "gt_approach", "gt_width"))
    slots = d["gt_slot"][i][g]
    np.testing.assert_allclose(c1 + w[:, None] * b, c2, atol=1e-5)
    assert np.abs(np.einsum("ij,ij->i", a, b)).max() < 1e-5
    assert np.all(w <= ap.GripperSpec().max_width + 1e-6)
    # contacts lie on the surface of the grasped object (max plane residual ≈ 0)
    rot = np.asarray(quat_to_mat(d["scene_quat"][i][slots]), np.float64)
    for c in (c1, c2):
      local = np.einsum("gji,gj->gi", rot, c - d["scene_pos"][i][slots])
      for cid in np.unique(d["scene_class_id"][i][slots]):
        sel = d["scene_class_id"][i][slots] == cid
        planes = lib.classes[cid - 1].planes.astype(np.float64)
        resid = (local[sel] @ planes[:, :3].T - planes[:, 3]).max(1)
        assert np.abs(resid).max() < 1e-4
    # collision-free with the true scene (re-checked), and the prefilter agrees
    t, r = ap.grasp_poses(c1, b, a, w)
    pad = np.r_[np.arange(len(w)), np.zeros(CFG.check_batch - len(w), int)]  # the job's batch size: no recompile
    col = scene_grasp_collisions(scene, t[pad].astype(np.float32), r[pad].astype(np.float32),
                                 w[pad].astype(np.float32), library=lib, shelf=ShelfSpec(), spec=ap.GripperSpec())
    assert np.asarray(col.free).all()
    grasps = gd.SceneGrasps(slots.astype(np.int64), c1, c2, b, a, w)
    assert not gd.prefilter_collisions(scene, grasps, lib, ShelfSpec(), ap.GripperSpec(), 0.08, 0.01).any()


def test_points_are_on_surfaces_inside_the_grid_one_per_voxel(dataset):
  _, _, d = dataset
  grid = GridSpec.preset(CFG.grid)
  lib = default_library()
  for i in range(4):
    mask = d["point_mask"][i]
    pts = d["points"][i][mask].astype(np.float64)
    assert np.all(pts >= grid.lower - 1e-6) and np.all(pts <= grid.upper + 1e-6)
    assert np.all(d["points"][i][~mask] == 0) and np.all(d["point_class"][i][~mask] == -1)
    vox = np.minimum(np.floor((pts - grid.lower) / grid.voxel_size).astype(int), np.asarray(grid.shape) - 1)
    assert len(np.unique(vox, axis=0)) == len(vox)
    # an object-class point lies on the surface of an object of that class
    pc = d["point_class"][i][mask]
    obj = pc > 0
    scene = _scene(d, i)
    best = np.full(obj.sum(), np.inf)
    rots = np.asarray(quat_to_mat(scene.quat), np.float64)
    for s in np.flatnonzero(d["scene_valid"][i]):
      cid = d["scene_class_id"][i][s]
      sel = pc[obj] == cid
      planes = lib.classes[cid - 1].planes.astype(np.float64)
      local = (pts[obj][sel] - d["scene_pos"][i][s]) @ rots[s]
      best[sel] = np.minimum(best[sel], np.abs((local @ planes[:, :3].T - planes[:, 3]).max(1)))
    assert best.max() < 1e-3


def test_shards_are_a_pure_function_of_seed_and_index(dataset):
  out, man, _ = dataset
  res = gd.build_resources(0, CFG)
  again = gd.make_shard(1, 0, CFG, res)
  stored = S.ShardedDataset(out).shard(1)
  for k in stored:
    np.testing.assert_array_equal(again[k], stored[k], err_msg=k)
  assert hashlib.sha256(S.npz_bytes(again)).hexdigest() == man["shards"]["1"]["sha256"]
  other = gd.make_shard(1, 1, CFG, gd.build_resources(1, CFG))
  assert not np.array_equal(other["points"], stored["points"])


def test_contact_labels_hand_computed():
  c1 = np.array([[0.0, 0.0, 0.0]])
  b = np.array([[1.0, 0.0, 0.0]])
  a = np.array([[0.0, 1.0, 0.0]])
  w = np.array([0.05])
  pts = np.array([[0.003, 0.0, 0.0], [0.05, 0.004, 0.0], [0.025, 0.0, 0.0], [9.0, 9.0, 9.0]])
  mask = np.array([True, True, True, False])
  lab = gd.contact_labels(pts, mask, c1, c1 + w[:, None] * b, b, a, w, np.array([True]), 0.005)
  assert lab["q"].tolist() == [True, True, False, False]
  np.testing.assert_allclose(lab["baseline"][:2], [[1, 0, 0], [-1, 0, 0]])
  np.testing.assert_allclose(lab["approach"][:2], [[0, 1, 0], [0, 1, 0]])
  np.testing.assert_allclose(lab["width"], [0.05, 0.05, 0.0, 0.0])
  assert lab["contact_index"].tolist() == [0, 1, 0, -1]
  np.testing.assert_allclose(lab["contact_distance"][:3], [0.003, 0.004, 0.025], atol=1e-7)
  # the paper's 2 mm radius: neither point is positive at this spacing
  assert not gd.contact_labels(pts, mask, c1, c1 + w[:, None] * b, b, a, w, np.array([True]), 0.002)["q"].any()


def test_fpp_source_gives_voxel_centre_points():
  cfg = gd.GraspDataConfig.tiny(source="fpp", num_scenes=1, shard_size=1)
  sh = gd.make_shard(0, 0, cfg, gd.build_resources(0, cfg))
  grid = GridSpec.preset(cfg.grid)
  pts = sh["points"][0][sh["point_mask"][0]].astype(np.float64)
  frac = (pts - grid.lower) / grid.voxel_size - 0.5
  np.testing.assert_allclose(frac, np.round(frac), atol=1e-3)
  assert sh["q"][0].any() and sh["gt_mask"][0].any()


@pytest.mark.parametrize("kw, name", [(dict(num_views=(0, 3)), "num_views"), (dict(source="mesh"), "source"),
                                      (dict(grid="huge"), "grid preset"), (dict(label_radius=0.0), "label_radius"),
                                      (dict(num_gt=(5, 2)), "num_gt")])
def test_config_validation(kw, name):
  with pytest.raises(ValueError, match=name):
    gd.GraspDataConfig(**kw)
  with pytest.raises(ValueError, match="preset"):
    gd.GraspDataConfig.preset("huge")


# The job in a child process that stops itself in the middle of writing shard 1, after shard 0 and its manifest
# entry are on disk: it leaves that shard's half-written temporary file, prints BLOCKED and waits to be killed.
# The parent kills it on that line, so where the kill lands does not depend on how fast either process runs.
_KILLABLE_JOB = """
import os, sys, threading
sys.path.insert(0, sys.argv[1])
from msmem_jax.data import shards
blocked_name, write = sys.argv[2], shards.write_atomic

def write_atomic(path, data):
  if os.path.basename(path) == blocked_name:
    tmp = os.path.join(os.path.dirname(path), f"{shards._TMP_PREFIX}{os.getpid()}-{blocked_name}")
    with open(tmp, "wb") as f:
      f.write(data[: len(data) // 2])
    print("BLOCKED", flush=True)
    threading.Event().wait()  # until SIGKILL
  write(path, data)

shards.write_atomic = write_atomic
import generate_grasp_data as job
sys.exit(job.main(sys.argv[3:]))
"""


def test_killed_job_resumes_without_losing_or_duplicating_shards(tmp_path, dataset):
  """SIGKILL a subprocess running the job while it writes its second shard, resume it, compare with a clean run."""
  args = ["--preset", "tiny", "--scenes", "6", "--shard-size", "1", "--seed", "3", "--no-progress"]
  killed, clean = str(tmp_path / "killed"), str(tmp_path / "clean")
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  cache = os.environ.get("MSMEM_JAX_CACHE", os.path.join(ROOT, ".jax_cache"))
  with open(tmp_path / "stderr.txt", "w+b") as err:
    proc = subprocess.Popen([sys.executable, "-c", _KILLABLE_JOB, os.path.join(ROOT, "experiments"),
                             S.shard_filename(1, 6), "--out", killed, "--jax-cache", cache] + args,
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=err)
    try:
      blocked = hang_guard.wait_for_line(proc, "BLOCKED")
      if not blocked:
        proc.wait()
        err.seek(0)
        pytest.fail(f"the job ended (rc {proc.returncode}) before it reached shard 1: "
                    f"{err.read().decode(errors='replace')[-2000:]}")
      proc.send_signal(signal.SIGKILL)
      proc.wait()
    finally:
      if proc.poll() is None:
        proc.kill()
        proc.wait()
      proc.stdout.close()
  assert proc.returncode == -signal.SIGKILL
  man = S.read_manifest(killed)
  assert not man["complete"] and sorted(man["shards"]) == ["0"]  # shard 0 committed, shard 1 not
  assert [n for n in os.listdir(killed) if n.startswith(".tmp-")] == [f".tmp-{proc.pid}-{S.shard_filename(1, 6)}"]
  # resume (the same entry point the CLI runs) and a clean run, both in this process
  assert job.main(["--out", killed, "--resume"] + args) == 0
  assert job.main(["--out", clean] + args) == 0
  man_k, man_c = S.read_manifest(killed), S.read_manifest(clean)
  assert man_k["complete"] and man_k["resumed"] == 1 and len(man_k["shards"]) == 6
  files = sorted(n for n in os.listdir(killed) if n.startswith("shard-"))
  assert files == [S.shard_filename(i) for i in range(6)]
  assert not any(n.startswith(".tmp-") for n in os.listdir(killed))
  ds = S.ShardedDataset(killed, verify=True)
  np.testing.assert_array_equal(np.sort(ds.load(["scene_index"])["scene_index"]), np.arange(6))
  for i in range(6):
    assert man_k["shards"][str(i)]["sha256"] == man_c["shards"][str(i)]["sha256"], i
    with open(os.path.join(killed, S.shard_filename(i)), "rb") as f:
      assert hashlib.sha256(f.read()).hexdigest() == man_k["shards"][str(i)]["sha256"]


def test_cli_refuses_an_existing_dataset_without_resume(dataset, capsys):
  out, _, _ = dataset
  assert job.main(["--out", out, "--preset", "tiny", "--no-progress"]) == 2
  assert "resume" in capsys.readouterr().err


def test_bench_mode_prints_json_lines(capsys):
  assert job.main(["--bench", "--preset", "tiny", "--scenes", "2", "--shard-size", "1"]) == 0
  rows = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
  names = [r["name"] for r in rows]
  assert names == ["grasp_data_antipodal_tables", "grasp_data_first_shard", "grasp_data_scenes_per_hour"]
  assert rows[-1]["scenes_per_hour"] > 0 and rows[-1]["device"].startswith(jax.default_backend())
