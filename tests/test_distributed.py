"""Scale-out (`msmem_jax.distributed`) and the sharded grasp-data job.

Sharded runs need several devices, and the device count is fixed when JAX starts, so those cases run in
subprocesses with ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` (this file doubles as their
entry point: ``python tests/test_distributed.py <case> <dir>``); the pytest process keeps its one CPU
device. References: the unsharded, unpadded ``jit(vmap(f))`` for the helpers, and the same job run on a
single device in this process for the data (its shard files, byte for byte). The multi-process case
starts two real `jax.distributed` processes on localhost (2 fake devices each).
"""

import hashlib
import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

import hang_guard  # tests/: waits for the child, never for a duration

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "experiments", "generate_grasp_data.py")
CACHE = os.environ.get("MSMEM_JAX_CACHE", os.path.join(ROOT, ".jax_cache"))
FAKE_DEVICES = 4
SEED = 0


def _tiny(**kw):
  from msmem_jax.data import grasp_data as gd  # pylint: disable=import-outside-toplevel

  base = dict(num_scenes=5, shard_size=3)  # shards of 3 and 2 scenes: neither fills 4 devices
  base.update(kw)
  return gd.GraspDataConfig.tiny(**base)


def _env(devices: int, **extra) -> dict:
  flags = os.environ.get("XLA_FLAGS", "")
  flags = " ".join(f for f in flags.split() if not f.startswith("--xla_force_host_platform_device_count"))
  env = dict(os.environ, JAX_PLATFORMS="cpu", MSMEM_JAX_CACHE=CACHE,
             XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count={devices}".strip(), PYTHONPATH=ROOT)
  for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
    env.pop(k, None)
  env.update(extra)
  return env


def _run_case(case: str, path: str) -> None:
  proc = hang_guard.run([sys.executable, os.path.abspath(__file__), case, path], cwd=ROOT, env=_env(FAKE_DEVICES),
                        capture_output=True, text=True)
  assert proc.returncode == 0, f"case {case!r} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"


def _sha(path):
  with open(path, "rb") as f:
    return hashlib.sha256(f.read()).hexdigest()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
  """The tiny job on one device in this process (unsharded)."""
  import jax  # pylint: disable=import-outside-toplevel

  from msmem_jax import distributed as D  # pylint: disable=import-outside-toplevel
  from msmem_jax.data import grasp_data as gd  # pylint: disable=import-outside-toplevel
  from msmem_jax.data import shards as S  # pylint: disable=import-outside-toplevel

  out = str(tmp_path_factory.mktemp("reference"))
  man = gd.generate_grasp_data(out, _tiny(), seed=SEED, progress=False, mesh=D.default_mesh(devices=[jax.devices()[0]]))
  return out, man, S.ShardedDataset(out, verify=True).load()


# ----------------------------------------------------------------------------------- helpers
def test_helpers_on_four_fake_devices(tmp_path):
  """shard_batch + sharded_vmap equal the unsharded jit(vmap(f)) for every batch size 1..9 (padding)."""
  _run_case("helpers", str(tmp_path))


def _case_helpers(_path):
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  from jax.sharding import PartitionSpec as P  # pylint: disable=import-outside-toplevel

  from msmem_jax import distributed as D  # pylint: disable=import-outside-toplevel

  assert jax.local_device_count() == FAKE_DEVICES
  mesh = D.default_mesh()
  assert D.mesh_size(mesh) == FAKE_DEVICES and mesh.axis_names == ("scenes",)
  assert D.mesh_size(D.default_mesh("worlds", 2)) == 2
  one = D.default_mesh(devices=1)
  for bad in (0, FAKE_DEVICES + 1, [], [jax.devices()[0]] * 2, ["cpu:0"]):
    with pytest.raises(ValueError, match="devices"):
      D.default_mesh(devices=bad)
  with pytest.raises(ValueError, match="axis_name"):
    D.default_mesh("")

  def f(item, shared):
    """A pytree in and out: matmul, reductions, a data-dependent branch."""
    z = jnp.tanh(item["x"] @ shared)
    return dict(s=z.sum(-1) * item["y"], m=jax.lax.cond(item["y"] > 0, lambda: z.max(), lambda: -z.min()),
                k=jnp.argmax(z.sum(0)))

  rng = np.random.default_rng(0)
  shared = rng.normal(size=(3, 5)).astype(np.float32)
  ref_fn = jax.jit(jax.vmap(f, in_axes=(0, None)))
  sv = D.sharded_vmap(f, mesh, in_axes=(0, None))
  sq = D.sharded_vmap(f, mesh, in_axes=(0, None), sequential=True)
  sq1 = D.sharded_vmap(f, one, in_axes=(0, None), sequential=True)
  for n in range(1, 10):
    tree = dict(x=rng.normal(size=(n, 7, 3)).astype(np.float32), y=rng.normal(size=(n,)).astype(np.float32))
    want = jax.tree.map(np.asarray, ref_fn(tree, shared))  # unsharded, unpadded
    sb = D.shard_batch(tree, mesh)
    assert sb.size == n and sb.pad == -n % FAKE_DEVICES and sb.padded % FAKE_DEVICES == 0
    np.testing.assert_array_equal(sb.mask, np.arange(sb.padded) < n)
    assert sb.tree["x"].sharding.spec == P("scenes")
    blocks = sb.tree["x"].addressable_shards
    assert len({s.device for s in blocks}) == FAKE_DEVICES
    assert all(s.data.shape == (sb.padded // FAKE_DEVICES, 7, 3) for s in blocks)
    np.testing.assert_array_equal(np.asarray(sb.tree["x"])[:n], tree["x"])
    np.testing.assert_array_equal(np.asarray(sb.tree["x"])[n:], np.repeat(tree["x"][-1:], sb.pad, 0))  # edge pad
    out = sv(sb.tree, shared)
    assert out["s"].sharding.spec == P("scenes") and len(out["s"].sharding.device_set) == FAKE_DEVICES
    got = D.unshard(out, n)
    seq = D.unshard(sq(sb.tree, shared), n)
    applied = D.sharded_apply(sv, tree, shared, in_axes=(0, None))
    for k in want:
      assert got[k].shape == want[k].shape and want[k].shape[0] == n, k
      for g in (got, seq, applied):
        np.testing.assert_allclose(g[k], want[k], rtol=1e-6, atol=1e-6, err_msg=k)
    # the per-item program of sequential mode does not depend on the device count: 1 and 4 agree exactly
    seq1 = D.sharded_apply(sq1, tree, shared, in_axes=(0, None))
    for k in want:
      np.testing.assert_array_equal(seq1[k], seq[k], err_msg=k)
  # a one-off sharded_apply of a plain function, every argument batched
  np.testing.assert_allclose(D.sharded_apply(lambda a, b: a * b + 1, np.arange(6.0), np.arange(6.0), mesh=mesh),
                             np.arange(6.0) ** 2 + 1)

  with pytest.raises(ValueError, match="multiple"):
    sv(dict(x=np.zeros((5, 7, 3), np.float32), y=np.zeros(5, np.float32)), shared)
  with pytest.raises(ValueError, match="leading"):
    D.shard_batch(dict(a=np.zeros(3), b=np.zeros(4)), mesh)
  with pytest.raises(ValueError, match="scalar"):
    D.shard_batch(dict(a=np.zeros(3), b=np.float32(1.0)), mesh)
  with pytest.raises(ValueError, match="at least one"):
    D.shard_batch({}, mesh)
  with pytest.raises(ValueError, match="empty"):
    D.shard_batch(np.zeros((0, 2)), mesh)
  with pytest.raises(ValueError, match="multiple"):
    D.shard_batch(np.zeros(3), mesh, multiple=0)
  with pytest.raises(ValueError, match="in_axes"):
    D.sharded_vmap(f, mesh, in_axes=(1, None))
  with pytest.raises(ValueError, match="axis"):
    D.sharded_vmap(f, mesh, axis="worlds")
  with pytest.raises(ValueError, match="mesh"):
    D.shard_batch(np.zeros(3), mesh="cpu")


def test_process_slice_partitions_and_validates():
  from msmem_jax import distributed as D  # pylint: disable=import-outside-toplevel
  from msmem_jax.data import shards as S  # pylint: disable=import-outside-toplevel

  for n in range(0, 23):
    for c in range(1, 7):
      blocks = [D.process_slice(n, p, c) for p in range(c)]
      flat = [i for b in blocks for i in b]
      assert flat == list(range(n)), (n, c)  # each index owned once, in order
      assert max(map(len, blocks)) - min(map(len, blocks)) <= 1
      assert all(b == S.part_shards(n, p, c) for p, b in enumerate(blocks))
  assert D.process_slice(7) == range(7)  # one process owns everything
  for kw, match in ((dict(n=-1), "n must"), (dict(n=3, process_count=0), "process_count"),
                    (dict(n=3, process_index=2, process_count=2), "process_index"),
                    (dict(n=2.5), "n must")):
    with pytest.raises(ValueError, match=match):
      D.process_slice(**kw)


def test_initialize_distributed_is_a_noop_for_one_process_and_validates(monkeypatch):
  from msmem_jax import distributed as D  # pylint: disable=import-outside-toplevel

  for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
    monkeypatch.delenv(k, raising=False)
  assert D.initialize_distributed() is False
  assert D.initialize_distributed(num_processes=1) is False
  assert not D.is_multiprocess()
  D.barrier("single-process")  # a no-op
  with pytest.raises(ValueError, match="coordinator_address"):
    D.initialize_distributed(num_processes=2, process_id=0)
  with pytest.raises(ValueError, match="process_id"):
    D.initialize_distributed("127.0.0.1:1", num_processes=2, process_id=2)
  monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
  with pytest.raises(ValueError, match="JAX_NUM_PROCESSES"):
    D.initialize_distributed()
  with pytest.raises(ValueError, match="name"):
    D.barrier("")


# ------------------------------------------------------------------------------- grasp data
def test_grasp_data_sharded_matches_unsharded(tmp_path, reference):
  """The tiny job on 4 fake devices (whole-shard and 1-scene batches) writes the unsharded run's bytes."""
  from msmem_jax.data import shards as S  # pylint: disable=import-outside-toplevel

  ref_out, ref_man, ref = reference
  _run_case("grasp", str(tmp_path))
  for name in ("four", "four_batch1"):
    out = str(tmp_path / name)
    man = S.read_manifest(out)
    assert man["complete"] and man["num_shards"] == 2 and man["num_examples"] == 5
    assert man["config_hash"] == ref_man["config_hash"]
    for i in range(2):
      e, r = man["shards"][str(i)], ref_man["shards"][str(i)]
      assert e["sha256"] == r["sha256"], (name, i)  # byte-identical shard files
      assert _sha(os.path.join(out, e["file"])) == e["sha256"]
    data = S.ShardedDataset(out, verify=True).load()
    for k in ref:
      np.testing.assert_array_equal(data[k], ref[k], err_msg=f"{name}: {k}")
  np.testing.assert_array_equal(ref["scene_index"], np.arange(5))
  assert np.all(ref["gt_mask"].sum(1) >= 1) and np.all(ref["q"].any(1))  # non-trivial data was compared


def _case_grasp(path):
  import jax  # pylint: disable=import-outside-toplevel

  from msmem_jax import distributed as D  # pylint: disable=import-outside-toplevel
  from msmem_jax.data import grasp_data as gd  # pylint: disable=import-outside-toplevel

  assert jax.local_device_count() == FAKE_DEVICES
  cfg = _tiny()
  mesh = D.default_mesh()
  gd.generate_grasp_data(os.path.join(path, "four"), cfg, seed=SEED, progress=False, mesh=mesh)
  gd.generate_grasp_data(os.path.join(path, "four_batch1"), cfg, seed=SEED, progress=False, mesh=mesh,
                         batch_scenes=1)


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


@pytest.mark.slow  # two fresh jax.distributed processes, each compiling the job's programs (~45 s of CPU)
def test_two_processes_write_each_shard_once(tmp_path, reference):
  """Two jax.distributed processes (2 fake devices each): disjoint shard blocks, one merged manifest."""
  from msmem_jax.data import shards as S  # pylint: disable=import-outside-toplevel

  _, _, ref = reference
  out = str(tmp_path / "multi")
  args = [sys.executable, SCRIPT, "--out", out, "--preset", "tiny", "--scenes", "5", "--shard-size", "1",
          "--seed", str(SEED), "--no-progress", "--distributed", "--jax-cache", CACHE]
  port = _free_port()
  procs = [subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(2, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2",
                                     JAX_PROCESS_ID=str(p))) for p in range(2)]
  outs = hang_guard.communicate_all(procs)
  for p, (so, se) in zip(procs, outs):
    assert p.returncode == 0, f"{so[-2000:]}\n{se[-6000:]}"
  lines = [json.loads(so.strip().splitlines()[-1]) for so, _ in outs]
  assert all(line["complete"] and line["shards"] == 5 for line in lines)  # both report the merged manifest
  man = S.read_manifest(out)
  assert man["complete"] and man["num_shards"] == 5 and man["num_examples"] == 5
  # each process wrote exactly its block; none lost or duplicated
  assert man["parts"] == dict(count=2, shards={"0": [0, 1], "1": [2, 3, 4]})
  names = sorted(os.listdir(out))
  assert [n for n in names if n.startswith("shard-")] == [S.shard_filename(i) for i in range(5)]
  assert not any(n.startswith((".tmp-", "manifest.part-", ".lock")) for n in names)  # .lock too: removed at the end
  data = S.ShardedDataset(out, verify=True).load()
  for k in ref:  # a scene depends on (seed, index) only: shard layout and process count do not matter
    np.testing.assert_array_equal(data[k], ref[k], err_msg=k)


def test_cli_parts_without_jax_distributed_then_merge(tmp_path, reference, capsys):
  """--process-index/--process-count parts (a job array) and --merge give the single-process scenes."""
  sys.path.insert(0, os.path.join(ROOT, "experiments"))
  import generate_grasp_data as job  # pylint: disable=import-outside-toplevel
  from msmem_jax.data import shards as S  # pylint: disable=import-outside-toplevel

  _, _, ref = reference
  out = str(tmp_path / "parts")
  args = ["--out", out, "--preset", "tiny", "--scenes", "3", "--shard-size", "1", "--seed", str(SEED), "--no-progress"]
  for p in (1, 0):
    assert job.main(args + ["--process-index", str(p), "--process-count", "2"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["part"]["shards"] == list(S.part_shards(3, p, 2)) and not line["complete"]
  assert not os.path.exists(os.path.join(out, S.MANIFEST_NAME))
  assert job.main(["--out", out, "--merge"]) == 0
  man = S.read_manifest(out)
  assert man["complete"] and man["parts"]["shards"] == {"0": [0], "1": [1, 2]}
  assert not any(n.startswith(".lock") for n in os.listdir(out))  # the parts and the merge removed their locks
  data = S.ShardedDataset(out, verify=True).load()
  for k in ref:
    np.testing.assert_array_equal(data[k], ref[k][:3], err_msg=k)


@pytest.mark.parametrize("extra, match", [(["--devices", "99"], "local devices"), (["--devices", "0"], "positive"),
                                          (["--process-index", "0"], "go together"),
                                          (["--process-index", "2", "--process-count", "2"], "process-index"),
                                          (["--distributed", "--process-index", "0", "--process-count", "2"],
                                           "distributed")])
def test_cli_rejects_bad_scale_out_options(tmp_path, extra, match, capsys):
  sys.path.insert(0, os.path.join(ROOT, "experiments"))
  import generate_grasp_data as job  # pylint: disable=import-outside-toplevel

  with pytest.raises(SystemExit):
    job.main(["--out", str(tmp_path / "x"), "--preset", "tiny"] + extra)
  assert match in capsys.readouterr().err


def _main(argv):
  case, path = argv
  import jax  # pylint: disable=import-outside-toplevel

  jax.config.update("jax_compilation_cache_dir", CACHE)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
  {"helpers": _case_helpers, "grasp": _case_grasp}[case](path)
  return 0


if __name__ == "__main__":
  sys.exit(_main(sys.argv[1:]))
