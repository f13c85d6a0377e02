"""Sharded datasets (`msmem_jax.data.shards`): atomic shards, manifest, checksums, exact resume."""

import fcntl
import hashlib
import json
import os
import types

import numpy as np
import pytest

from msmem_jax.data import shards as S


def _make(seed):
  calls = []

  def make(i):
    calls.append(i)
    rng = np.random.default_rng([seed, i])
    n = 3 if i < 4 else 2  # the last shard is shorter
    return dict(x=rng.normal(size=(n, 5)).astype(np.float32), y=rng.integers(0, 9, size=(n,)).astype(np.int16),
                idx=np.arange(i * 3, i * 3 + n, dtype=np.int64), flag=rng.random((n, 4)) > 0.5)

  return make, calls


def _job(seed=0, config=None):
  return S.ShardJob("toy", 5, seed, config if config is not None else dict(a=1, b=[1, 2]), 14)


def _sha(path):
  return hashlib.sha256(open(path, "rb").read()).hexdigest()


def test_roundtrip_manifest_and_loader(tmp_path):
  make, calls = _make(0)
  man = S.write_shards(str(tmp_path), _job(), make, progress=False)
  assert calls == [0, 1, 2, 3, 4]
  assert man["complete"] and man["num_examples"] == 14 and man["num_shards"] == 5
  on_disk = json.load(open(tmp_path / S.MANIFEST_NAME))
  assert on_disk == man
  for i in range(5):
    e = man["shards"][str(i)]
    path = tmp_path / e["file"]
    assert e["sha256"] == _sha(path) and e["bytes"] == os.path.getsize(path)
    assert e["arrays"]["x"]["shape"] == [e["num_examples"], 5] and e["arrays"]["y"]["dtype"] == "<i2"
  assert man["config"] == dict(a=1, b=[1, 2]) and "numpy" in man["versions"]
  ds = S.ShardedDataset(str(tmp_path), verify=True)
  assert len(ds) == 5 and ds.num_examples == 14
  full = ds.load()
  np.testing.assert_array_equal(full["idx"], np.r_[np.arange(12), 12, 13])
  assert full["x"].dtype == np.float32 and full["flag"].dtype == bool and full["x"].shape == (14, 5)
  ref = make(2)
  np.testing.assert_array_equal(ds.shard(2)["x"], ref["x"])
  ex = list(ds.examples())
  assert len(ex) == 14 and ex[4]["x"].shape == (5,)
  assert sorted(os.listdir(tmp_path)) == [S.MANIFEST_NAME] + [S.shard_filename(i) for i in range(5)]  # no .lock


def test_bytes_are_deterministic_and_numpy_readable(tmp_path):
  arrays = dict(b=np.arange(10.0), a=np.eye(3, dtype=np.float32), s=np.array(["ab", "c"]))
  one, two = S.npz_bytes(arrays), S.npz_bytes(dict(reversed(list(arrays.items()))))
  assert one == two
  (tmp_path / "f.npz").write_bytes(one)
  with np.load(tmp_path / "f.npz", allow_pickle=False) as z:
    assert sorted(z.files) == ["a", "b", "s"]
    np.testing.assert_array_equal(z["a"], np.eye(3))
  with pytest.raises(ValueError, match="object"):
    S.npz_bytes(dict(o=np.array([{}], dtype=object)))


def test_resume_regenerates_missing_corrupt_partial_and_unlisted_shards(tmp_path):
  clean, bad = tmp_path / "clean", tmp_path / "bad"
  make, _ = _make(1)
  S.write_shards(str(clean), _job(1), make, progress=False)
  S.write_shards(str(bad), _job(1), make, progress=False)
  man = S.read_manifest(str(bad))
  os.unlink(bad / man["shards"]["0"]["file"])  # missing
  data = bytearray((bad / man["shards"]["1"]["file"]).read_bytes())
  data[len(data) // 2] ^= 0xFF
  (bad / man["shards"]["1"]["file"]).write_bytes(bytes(data))  # corrupted, same size
  p2 = bad / man["shards"]["2"]["file"]
  p2.write_bytes(p2.read_bytes()[:-7])  # truncated (partial)
  del man["shards"]["3"]  # written but the manifest update was lost (crash between rename and manifest)
  man["complete"] = False
  (bad / S.MANIFEST_NAME).write_text(json.dumps(man))
  (bad / ".tmp-123-shard-00004.npz").write_bytes(b"half a shard")  # a temporary file left by a crash
  with pytest.raises(ValueError, match="incomplete"):
    S.ShardedDataset(str(bad))
  partial = S.ShardedDataset(str(bad), allow_incomplete=True)
  assert partial.indices == [0, 1, 2, 4] and partial.verify() == [0, 1, 2]
  make2, calls = _make(1)
  man2 = S.write_shards(str(bad), _job(1), make2, resume=True, progress=False)
  assert sorted(calls) == [0, 1, 2, 3]
  assert man2["complete"] and man2["resumed"] == 1
  assert not any(n.startswith(".tmp-") for n in os.listdir(bad))
  for i in range(5):
    f = S.shard_filename(i)
    assert _sha(bad / f) == _sha(clean / f)
  assert S.ShardedDataset(str(bad)).verify() == []
  # resuming a complete dataset generates nothing
  make3, calls3 = _make(1)
  S.write_shards(str(bad), _job(1), make3, resume=True, progress=False)
  assert calls3 == []


def test_refuses_existing_dataset_and_foreign_jobs(tmp_path):
  make, _ = _make(0)
  S.write_shards(str(tmp_path), _job(), make, progress=False)
  with pytest.raises(ValueError, match="resume=True"):
    S.write_shards(str(tmp_path), _job(), make, progress=False)
  with pytest.raises(ValueError, match="seed"):
    S.write_shards(str(tmp_path), _job(seed=5), make, resume=True, progress=False)
  with pytest.raises(ValueError, match="config_hash"):
    S.write_shards(str(tmp_path), _job(config=dict(a=2)), make, resume=True, progress=False)
  with pytest.raises(ValueError, match="root"):
    S.ShardedDataset(str(tmp_path / "nothing"))


def test_lock_blocks_a_second_writer(tmp_path):
  make, calls = _make(0)
  with open(tmp_path / ".lock", "a+") as f:
    fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    with pytest.raises(S.DatasetBusy, match="another process"):
      S.write_shards(str(tmp_path), _job(), make, progress=False)
    assert os.path.exists(tmp_path / ".lock")  # the refused writer leaves the holder's lock file alone
    with pytest.raises(RuntimeError, match="still running"):
      S.merge_parts(str(tmp_path))
  assert calls == []


def test_lock_file_is_removed_after_a_clean_finish_and_after_a_failure(tmp_path):
  make, _ = _make(0)
  S.write_shards(str(tmp_path / "ok"), _job(), make, progress=False)
  assert ".lock" not in os.listdir(tmp_path / "ok")

  def broken(i):
    if i == 2:
      raise ZeroDivisionError("shard 2 fails")
    return make(i)

  with pytest.raises(ZeroDivisionError):
    S.write_shards(str(tmp_path / "bad"), _job(), broken, progress=False)
  assert sorted(os.listdir(tmp_path / "bad")) == [S.MANIFEST_NAME, S.shard_filename(0), S.shard_filename(1)]
  make2, calls = _make(0)
  man = S.write_shards(str(tmp_path / "bad"), _job(), make2, resume=True, progress=False)
  assert calls == [2, 3, 4] and man["complete"] and ".lock" not in os.listdir(tmp_path / "bad")


@pytest.mark.parametrize("third_writer", [True, False], ids=["new-file-held", "new-file-free"])
def test_a_writer_that_locked_a_removed_lock_file_locks_the_new_one(tmp_path, monkeypatch, third_writer):
  """The race of removing ``.lock``: writer B opens it, the holder A finishes and unlinks it, then B's flock
  succeeds on the dead inode. B must notice and lock the file now at the path: refused if a third writer C
  created and locked it meanwhile (without the check B and C would both write), else B runs normally."""
  real, held = fcntl.flock, []
  lock = str(tmp_path / ".lock")

  def flock(fd, op):
    if not held:  # B's first flock, on the file it opened: A unlinks it first, C may start
      os.unlink(lock)
      held.append(open(lock, "a+") if third_writer else None)
      if third_writer:
        real(held[0].fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    return real(fd, op)

  monkeypatch.setattr(S, "fcntl", types.SimpleNamespace(flock=flock, LOCK_SH=fcntl.LOCK_SH, LOCK_EX=fcntl.LOCK_EX,
                                                        LOCK_NB=fcntl.LOCK_NB))
  make, calls = _make(0)
  try:
    if third_writer:
      with pytest.raises(S.DatasetBusy, match="another process"):
        S.write_shards(str(tmp_path), _job(), make, progress=False)
      assert calls == [] and os.path.exists(lock)  # C's file stays
    else:
      assert S.write_shards(str(tmp_path), _job(), make, progress=False)["complete"]
      assert calls == [0, 1, 2, 3, 4] and not os.path.exists(lock)
  finally:
    if held and held[0] is not None:
      held[0].close()


def test_part_writers_share_the_lock_and_the_last_one_removes_it(tmp_path):
  lock = tmp_path / ".lock"
  S.write_shards(str(tmp_path), _job(), _make(0)[0], progress=False, part=(0, 2))
  assert sorted(os.listdir(tmp_path)) == [S.part_manifest_name(0, 2), S.shard_filename(0), S.shard_filename(1)]
  with open(lock, "a+") as other:  # part 1 still running (a shared lock) while part 0 runs again and ends
    fcntl.flock(other.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
    make, calls = _make(0)
    S.write_shards(str(tmp_path), _job(), make, resume=True, progress=False, part=(0, 2))
    assert calls == [] and lock.exists()  # not the last holder: the file stays ...
    with pytest.raises(S.DatasetBusy):  # ... and still keeps a single writer and a merge out
      S.write_shards(str(tmp_path), _job(), make, resume=True, progress=False)
    with pytest.raises(S.DatasetBusy):
      S.merge_parts(str(tmp_path))
  S.write_shards(str(tmp_path), _job(), make, progress=False, part=(1, 2))
  assert not any(n.startswith(".lock") for n in os.listdir(tmp_path))
  assert S.merge_parts(str(tmp_path))["complete"] and not lock.exists()


@pytest.mark.parametrize("part", [(0, 2), None], ids=["part-writer", "single-writer"])
def test_only_a_part_writer_retries_a_refused_lock(tmp_path, monkeypatch, part):
  """A finishing part writer holds ``.lock`` exclusively for the instant it takes to remove it: a part writer
  starting then is refused once and must try again; a single writer is refused at once, as before."""
  real, tries = fcntl.flock, []

  def flock(fd, op):
    tries.append(op)
    if len(tries) == 1:  # the first request finds the lock held
      raise BlockingIOError(11, "Resource temporarily unavailable")
    return real(fd, op)

  monkeypatch.setattr(S, "fcntl", types.SimpleNamespace(flock=flock, LOCK_SH=fcntl.LOCK_SH, LOCK_EX=fcntl.LOCK_EX,
                                                        LOCK_NB=fcntl.LOCK_NB))
  make, calls = _make(0)
  if part is None:
    with pytest.raises(S.DatasetBusy):
      S.write_shards(str(tmp_path), _job(), make, progress=False)
    assert tries == [fcntl.LOCK_EX | fcntl.LOCK_NB] and calls == []
    assert os.listdir(tmp_path) == [".lock"]  # a refused writer never removes a lock file: it is not its holder
  else:
    assert S.write_shards(str(tmp_path), _job(), make, progress=False, part=part)["part"]["index"] == 0
    assert tries[:2] == [fcntl.LOCK_SH | fcntl.LOCK_NB] * 2 and calls == [0, 1]
    assert not any(n.startswith(".lock") for n in os.listdir(tmp_path))


def test_existing_manifests_tells_beforehand_what_a_new_writer_refuses(tmp_path):
  root = str(tmp_path)
  assert S.existing_manifests(str(tmp_path / "missing")) == [] and S.existing_manifests(root) == []
  S.write_shards(root, _job(), _make(0)[0], progress=False, part=(1, 2))
  part1 = S.part_manifest_name(1, 2)
  assert S.existing_manifests(root) == [part1] and S.existing_manifests(root, (1, 2)) == [part1]
  assert S.existing_manifests(root, (0, 2)) == []  # another part's manifest does not stop part 0
  for part in (None, (1, 2)):
    with pytest.raises(S.DatasetExists, match="resume=True") as info:
      S.write_shards(root, _job(), _make(0)[0], progress=False, part=part)
    assert info.value.root == root and info.value.found == [part1]
  S.write_shards(root, _job(), _make(0)[0], resume=True, progress=False)
  assert S.existing_manifests(root) == [S.MANIFEST_NAME] == S.existing_manifests(root, (0, 2))
  with pytest.raises(ValueError, match="part"):
    S.existing_manifests(root, (2, 2))


def test_inconsistent_arrays_and_bad_jobs_are_refused(tmp_path):
  with pytest.raises(ValueError, match="leading"):
    S.write_shards(str(tmp_path), _job(), lambda i: dict(a=np.zeros(3), b=np.zeros(4)), progress=False)
  with pytest.raises(ValueError, match="num_shards"):
    S.ShardJob("toy", 0, 0)
  with pytest.raises(ValueError, match="shards"):
    S.write_shards(str(tmp_path / "x"), _job(), _make(0)[0], shards=[7], progress=False)


def test_partial_job_with_shard_subset(tmp_path):
  make, calls = _make(0)
  man = S.write_shards(str(tmp_path), _job(), make, shards=[1, 3], progress=False)
  assert calls == [1, 3] and not man["complete"] and man["num_examples"] == 6
  man = S.write_shards(str(tmp_path), _job(), make, resume=True, progress=False)
  assert calls == [1, 3, 0, 2, 4] and man["complete"]


def test_part_writers_write_disjoint_blocks_and_merge(tmp_path):
  """Three part writers (multi-host mode) + merge == one writer: same bytes, every shard written once."""
  clean, multi = tmp_path / "clean", tmp_path / "multi"
  S.write_shards(str(clean), _job(), _make(0)[0], progress=False)
  calls = {}
  for p in (2, 0, 1):  # any order; each writer only touches its block and its own part manifest
    make, calls[p] = _make(0)
    man = S.write_shards(str(multi), _job(), make, progress=False, part=(p, 3))
    assert calls[p] == list(S.part_shards(5, p, 3)) and man["part"]["index"] == p
    assert os.path.exists(multi / S.part_manifest_name(p, 3)) and not os.path.exists(multi / S.MANIFEST_NAME)
  assert sorted(i for c in calls.values() for i in c) == list(range(5))  # each shard made exactly once
  with pytest.raises(ValueError, match="already holds"):  # the same part again, without resume
    S.write_shards(str(multi), _job(), _make(0)[0], progress=False, part=(1, 3))
  man = S.merge_parts(str(multi))
  assert man["complete"] and man["num_examples"] == 14
  assert man["parts"] == dict(count=3, shards={"0": [0], "1": [1, 2], "2": [3, 4]})
  ref = S.read_manifest(str(clean))
  for i in range(5):
    assert man["shards"][str(i)]["sha256"] == ref["shards"][str(i)]["sha256"]
  assert sorted(os.listdir(multi)) == [S.MANIFEST_NAME] + [S.shard_filename(i) for i in range(5)]
  assert S.ShardedDataset(str(multi), verify=True).verify() == []
  make, again = _make(0)
  S.write_shards(str(multi), _job(), make, resume=True, progress=False)
  assert again == []


def test_single_writer_resume_merges_unfinished_parts(tmp_path):
  make, _ = _make(0)
  S.write_shards(str(tmp_path), _job(), make, progress=False, part=(0, 2))  # part 1 never ran
  with pytest.raises(ValueError, match="resume"):
    S.write_shards(str(tmp_path), _job(), make, progress=False)
  make2, calls = _make(0)
  man = S.write_shards(str(tmp_path), _job(), make2, resume=True, progress=False)
  assert calls == [2, 3, 4] and man["complete"]
  assert not any(n.startswith("manifest.part-") for n in os.listdir(tmp_path))


def test_part_writers_refuse_conflicts(tmp_path):
  make, _ = _make(0)
  for bad in ((2, 2), (-1, 3), (0, 0), (1.5, 3), "ab"):
    with pytest.raises(ValueError, match="part"):
      S.write_shards(str(tmp_path / "x"), _job(), make, progress=False, part=bad)
  with open(tmp_path / ".lock", "a+") as f:  # a single writer holds the folder: parts must not start
    fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    with pytest.raises(RuntimeError, match="another process"):
      S.write_shards(str(tmp_path), _job(), make, progress=False, part=(0, 2))
  with open(tmp_path / ".lock", "a+") as f:  # a part writer is running: no merge yet
    fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
    with pytest.raises(RuntimeError, match="still running"):
      S.merge_parts(str(tmp_path))
  S.write_shards(str(tmp_path), _job(), make, progress=False, part=(0, 2))
  S.write_shards(str(tmp_path), _job(seed=9), _make(9)[0], progress=False, part=(1, 2))
  with pytest.raises(ValueError, match="seed"):
    S.merge_parts(str(tmp_path))
  (tmp_path / "empty").mkdir()
  with pytest.raises(ValueError, match="no manifest"):
    S.merge_parts(str(tmp_path / "empty"))
  with pytest.raises(ValueError, match="not a folder"):
    S.merge_parts(str(tmp_path / "missing"))
  # two parts that claim the same shard
  dup = tmp_path / "dup"
  S.write_shards(str(dup), _job(), make, progress=False, part=(0, 2), shards=[0, 1])
  S.write_shards(str(dup), _job(), make, progress=False, part=(1, 2), shards=[1, 2])
  with pytest.raises(ValueError, match="both"):
    S.merge_parts(str(dup))
