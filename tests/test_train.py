"""The generic training loop and its checkpoints (msmem_jax.train): a toy NNX MLP fits a fixed random linear map;
checkpoints round-trip bit-exactly and refuse corrupt or mismatched folders; a stopped run and a SIGKILLed one
resume to exactly the uninterrupted run (parameters, optimizer state and metrics rows)."""

import dataclasses
import os
import shutil
import signal
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from msmem_jax import train
from msmem_jax.train import checkpoint as ckpt

import hang_guard  # noqa: E402  pylint: disable=wrong-import-order  (tests/)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TESTS = os.path.dirname(os.path.abspath(__file__))

MODEL = {"din": 8, "hidden": 32, "dout": 4}
CONFIG = train.TrainConfig(learning_rate=1e-2, weight_decay=1e-4, warmup_steps=4, total_steps=32, batch_size=16,
                           eval_every=16, log_every=4, checkpoint_every=8, keep_checkpoints=2, seed=0, progress=False)
#: Row keys that measure the machine, not the computation.
TIMING = ("samples_per_s", "wall_time_s")


class MLP(nnx.Module):
  """Two dense layers and a counter of the examples seen (non-trainable state threaded through the loss)."""

  def __init__(self, din: int, hidden: int, dout: int, *, rngs: nnx.Rngs):
    self.l1 = nnx.Linear(din, hidden, rngs=rngs)
    self.l2 = nnx.Linear(hidden, dout, rngs=rngs)
    self.seen = nnx.BatchStat(jnp.zeros((), jnp.int32))

  def __call__(self, x):
    self.seen[...] = self.seen[...] + x.shape[0]
    return self.l2(nnx.relu(self.l1(x)))


def make_model(config=None):
  """``(graphdef, params, model_state)`` of the MLP of ``config`` (default `MODEL`), seed 0."""
  c = dict(MODEL if config is None else config)
  return nnx.split(MLP(c["din"], c["hidden"], c["dout"], rngs=nnx.Rngs(0)), nnx.Param, ...)


def make_data():
  """A fixed random linear map: 128 training and 64 held-out examples."""
  rng = np.random.default_rng(0)
  x = rng.normal(size=(192, MODEL["din"])).astype(np.float32)
  w = (rng.normal(size=(MODEL["din"], MODEL["dout"])) / np.sqrt(MODEL["din"])).astype(np.float32)
  y = x @ w
  return {"x": x[:128], "y": y[:128]}, {"x": x[128:], "y": y[128:]}


def loss_fn(model, batch, step, rng):
  del step, rng
  err = model(batch["x"]) - batch["y"]
  return jnp.mean(err**2), {"mae": jnp.mean(jnp.abs(err))}


def run(workdir, config=CONFIG, model_config=None, data_seed=None, **kwargs):
  """`train.fit` on the toy problem (the data order's seed is ``config.seed`` unless ``data_seed`` is given)."""
  graphdef, params, model_state = make_model(model_config)
  data, held_out = make_data()
  data_seed = config.seed if data_seed is None else data_seed
  return train.fit(graphdef, params, loss_fn, train.ArrayBatches(data, config.batch_size, seed=data_seed), config,
                   workdir=workdir, model_config=MODEL if model_config is None else model_config,
                   val=train.ArrayBatches(held_out, config.batch_size,
                                          shuffle=False), model_state=model_state, **kwargs)


def assert_trees_equal(a, b):
  """Same structure, and every leaf has the same shape, dtype and bytes (typed keys by their key data)."""
  (la, ta), (lb, tb) = jax.tree_util.tree_flatten_with_path(a), jax.tree_util.tree_flatten_with_path(b)
  assert ta == tb
  for (path, x), (_, y) in zip(la, lb):
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
      assert str(x.dtype) == str(y.dtype)
      x, y = jax.random.key_data(x), jax.random.key_data(y)
    x, y = np.asarray(x), np.asarray(y)
    where = jax.tree_util.keystr(path)
    assert (x.dtype, x.shape) == (y.dtype, y.shape), where
    assert x.tobytes() == y.tobytes(), where


def fields(state):
  """A `TrainState` as `fit` checkpoints it: a dict of its fields."""
  return {f.name: getattr(state, f.name) for f in dataclasses.fields(state)}


def computed(rows):
  """The rows without their timing fields."""
  return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.fixture(scope="module")
def full(tmp_path_factory):
  """The uninterrupted run (with a progress bar)."""
  return run(str(tmp_path_factory.mktemp("full")), config=dataclasses.replace(CONFIG, progress=True))


# ---------------------------------------------------------------------------------------------------- the loop
def test_loss_falls_and_the_run_is_logged(full):
  graphdef, params, model_state = make_model()
  data, held_out = make_data()
  before = float(loss_fn(nnx.merge(graphdef, params, model_state, copy=True), data, 0, None)[0])
  after = float(loss_fn(nnx.merge(graphdef, full.state.params, full.state.model_state, copy=True), data, 0, None)[0])
  assert after < 0.5 * before, (before, after)
  assert int(full.state.step) == CONFIG.total_steps
  # the non-trainable counter went through every training step (and not through validation)
  assert int(full.state.model_state["seen"][...]) == CONFIG.total_steps * CONFIG.batch_size
  assert not params["l1"]["kernel"][...].is_deleted()  # the caller's arrays survive the donated steps

  rows = train.read_metrics(os.path.join(full.workdir, "metrics.jsonl"))
  assert rows == full.rows
  assert [r["step"] for r in rows] == list(range(CONFIG.log_every, CONFIG.total_steps + 1, CONFIG.log_every))
  for r in rows:
    assert {"step", "epoch", "loss", "val_loss", "lr", "grad_norm", "samples_per_s", "wall_time_s",
            "train_mae"} <= set(r)
    assert r["loss"] > 0 and r["grad_norm"] > 0 and 0 < r["lr"] <= CONFIG.learning_rate and r["samples_per_s"] > 0
    evaluated = r["step"] % CONFIG.eval_every == 0
    assert (r["val_loss"] is not None) == evaluated and ("val_mae" in r) == evaluated
  assert rows[-1]["loss"] < 0.5 * rows[0]["loss"]
  assert rows[-1]["val_loss"] < 0.5 * before
  assert np.all(np.diff([r["wall_time_s"] for r in rows]) >= 0)
  with open(os.path.join(full.workdir, "curves.png"), "rb") as f:
    assert f.read(8) == b"\x89PNG\r\n\x1a\n"
  cdir = os.path.join(full.workdir, "checkpoints")
  assert ckpt.steps(cdir) == [24, 32]  # keep_checkpoints=2
  assert full.checkpoint == ckpt.latest(cdir) == ckpt.checkpoint_path(cdir, 32)
  assert ckpt.load_config(full.checkpoint) == MODEL


def test_batches_are_a_function_of_epoch_and_index():
  data, _ = make_data()
  src = train.ArrayBatches(data, 16, seed=3)
  again = train.ArrayBatches(data, 16, seed=3)
  assert src.steps_per_epoch == 8
  np.testing.assert_array_equal(src(2, 5)["x"], again(2, 5)["x"])
  epoch = np.concatenate([src(1, i)["x"] for i in range(src.steps_per_epoch)])
  assert sorted(map(bytes, epoch)) == sorted(map(bytes, data["x"]))  # each epoch is a permutation
  assert not np.array_equal(src(0, 0)["x"], src(1, 0)["x"])
  with pytest.raises(ValueError, match="batch index"):
    src(0, 8)


@pytest.mark.parametrize("kw, name", [({"warmup_steps": 32}, "warmup_steps"), ({"learning_rate": 0.0}, "learning_rate"),
                                      ({"batch_size": 0}, "batch_size"), ({"clip_norm": -1.0}, "clip_norm"),
                                      ({"eval_batches": 0}, "eval_batches"), ({"b2": 1.0}, "b2")])
def test_train_config_validation(kw, name):
  with pytest.raises(ValueError, match=name):
    dataclasses.replace(CONFIG, **kw)


# ------------------------------------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip_is_bit_exact(tmp_path, full):
  tx, _ = train.make_optimizer(CONFIG)
  graphdef, params, model_state = make_model()
  target = train.init_state(params, tx, CONFIG.seed, model_state)
  # the run's own final checkpoint holds exactly the returned state
  restored = ckpt.restore(full.checkpoint, fields(target), config=MODEL)
  assert restored.step == CONFIG.total_steps and restored.config == MODEL
  assert_trees_equal(restored.state, fields(full.state))
  assert restored.metadata["epoch"] == CONFIG.total_steps // 8 and restored.metadata["index"] == 0
  # a state with a bfloat16 leaf, a typed key, an int counter, through an abstract target
  state = {
      "train": full.state,
      "extra": {"half": jnp.linspace(-3, 3, 7, dtype=jnp.bfloat16), "key": jax.random.key(7), "count": jnp.int32(5)}
  }
  path = ckpt.save(tmp_path / "c", 5, state, {"name": "toy", "sizes": (1, 2)}, metadata={"epoch": 1})
  back = ckpt.restore(path, jax.eval_shape(lambda: state), config={"name": "toy", "sizes": [1, 2]})
  assert_trees_equal(back.state, state)
  assert back.metadata == {"epoch": 1} and back.step == 5
  assert ckpt.latest(tmp_path / "c") == path and os.path.isfile(os.path.join(path, "config.json"))
  # only the parameters of a fit checkpoint (e.g. to serve the model), into an abstract target
  part = ckpt.restore(full.checkpoint, {"params": jax.eval_shape(lambda: params)}, partial=True)
  assert_trees_equal(part.state["params"], full.state.params)


def _small_checkpoint(root):
  state = {"w": jnp.arange(4096, dtype=jnp.float32).reshape(64, 64), "b": jnp.ones(3)}
  return state, ckpt.save(root, 1, state, MODEL)


def _largest_array_file(path):
  files = [os.path.join(r, n) for r, _, ns in os.walk(os.path.join(path, "state")) for n in ns]
  return max(files, key=os.path.getsize)


@pytest.mark.parametrize("damage", ["truncate", "garble", "delete", "config"])
def test_corrupt_checkpoint_raises_naming_the_file(tmp_path, damage):
  state, path = _small_checkpoint(tmp_path)
  victim = os.path.join(path, "config.json") if damage == "config" else _largest_array_file(path)
  if damage == "truncate":
    with open(victim, "r+b") as f:
      f.truncate(os.path.getsize(victim) // 2)
  elif damage == "delete":
    os.remove(victim)
  else:  # same length, other bytes
    with open(victim, "r+b") as f:
      data = bytearray(f.read())
      data[len(data) // 2] ^= 0xFF
      f.seek(0)
      f.write(bytes(data))
  with pytest.raises(ValueError, match=os.path.basename(victim)) as info:
    ckpt.restore(path, state)
  assert victim in str(info.value)
  with pytest.raises(ValueError, match=os.path.basename(victim)):
    ckpt.verify(path)


def test_damaged_manifest_and_missing_folder(tmp_path):
  state, path = _small_checkpoint(tmp_path)
  manifest = os.path.join(path, "manifest.json")
  with open(manifest, "r+b") as f:
    f.truncate(10)
  with pytest.raises(ValueError, match="manifest.json"):
    ckpt.restore(path, state)
  os.remove(manifest)
  assert ckpt.latest(tmp_path) is None  # a folder without a manifest is not a checkpoint
  with pytest.raises(ValueError, match="step_00000001"):
    ckpt.restore(path, state)
  with pytest.raises(ValueError, match="no such checkpoint"):
    ckpt.restore(tmp_path / "nowhere", state)


def test_mismatched_checkpoint_raises(tmp_path, full):
  tx, _ = train.make_optimizer(CONFIG)
  other = {**MODEL, "hidden": 16}
  graphdef, params, model_state = make_model(other)
  with pytest.raises(ValueError, match=r"config\.json.*hidden"):
    ckpt.restore(full.checkpoint, fields(train.init_state(params, tx, 0, model_state)), config=other)
  with pytest.raises(ValueError, match=r"step_00000032.*\['l1'\]\['bias'\].*\(32,\).*\(16,\)"):
    ckpt.restore(full.checkpoint, fields(train.init_state(params, tx, 0, model_state)))
  _, params, model_state = make_model()
  cast = jax.tree_util.tree_map(lambda x: x.astype(jnp.float16), params)
  with pytest.raises(ValueError, match="float16"):
    ckpt.restore(full.checkpoint, fields(train.init_state(cast, tx, 0, model_state)))
  with pytest.raises(ValueError, match="lacks"):
    ckpt.restore(full.checkpoint, fields(train.init_state(params, tx, 0, None)))  # the checkpoint has model_state
  # fit refuses to resume another model or another training config, and to overwrite a run
  work = str(tmp_path / "run")
  shutil.copytree(full.workdir, work)
  with pytest.raises(ValueError, match="config.json"):
    run(work, model_config={**MODEL, "name": "other"}, resume=True)
  with pytest.raises(ValueError, match="learning_rate"):
    run(work, config=dataclasses.replace(CONFIG, learning_rate=2e-2), resume=True)
  with pytest.raises(ValueError, match=r"manifest\.json.*batch \(epoch 3, index 7\)"):
    run(work, data_seed=1, resume=True)  # another data order
  with pytest.raises(ValueError, match="resume=True"):
    run(work)


def test_latest_skips_incomplete_folders_and_keep_prunes(tmp_path):
  state = {"w": jnp.ones(3)}
  for step in (1, 2, 3, 4):
    ckpt.save(tmp_path, step, state, MODEL, keep=2)
  assert ckpt.steps(tmp_path) == [3, 4]
  os.makedirs(tmp_path / "step_00000009")  # no manifest: e.g. copied by hand, half-way
  dead = subprocess.Popen([sys.executable, "-c", "pass"])
  dead.wait()
  os.makedirs(tmp_path / f".tmp-{dead.pid}-step_00000010")  # what a killed writer leaves
  assert ckpt.latest(tmp_path) == ckpt.checkpoint_path(tmp_path, 4)
  ckpt.save(tmp_path, 5, state, MODEL, keep=2)
  assert ckpt.steps(tmp_path) == [4, 5]
  assert not any(n.startswith(".tmp-") for n in os.listdir(tmp_path))  # the dead writer's folder is gone


# ------------------------------------------------------------------------------------------------------ resume
def test_stopped_and_resumed_run_equals_the_uninterrupted_one(tmp_path, full):
  work = str(tmp_path / "run")
  # stop at 10: a checkpoint off the logging grid, with two steps not yet in a row
  first = run(work, max_steps=10)
  assert int(first.state.step) == 10
  assert first.checkpoint == ckpt.checkpoint_path(os.path.join(work, "checkpoints"), 10)
  assert [r["step"] for r in first.rows] == [4, 8]
  second = run(work, resume=True)
  assert_trees_equal(second.state, full.state)
  assert computed(second.rows) == computed(full.rows)
  assert computed(train.read_metrics(os.path.join(work, "metrics.jsonl"))) == computed(full.rows)
  again = run(work, resume=True)  # nothing left to do
  assert int(again.state.step) == CONFIG.total_steps and again.rows == second.rows


# The run in a child process that blocks just before committing its step-16 checkpoint (the temporary folder is
# written, the rename not done) and prints BLOCKED; the parent SIGKILLs it on that line, so where the kill lands
# does not depend on how fast either process runs.
_KILLABLE_RUN = """
import os, sys, threading
sys.path.insert(0, sys.argv[1])
import jax
jax.config.update("jax_compilation_cache_dir", sys.argv[2])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
import test_train
from msmem_jax.train import checkpoint
blocked, replace = checkpoint.step_dirname(int(sys.argv[4])), os.replace

def blocking_replace(src, dst):
  if os.path.basename(dst) == blocked:
    print("BLOCKED", flush=True)
    threading.Event().wait()  # until SIGKILL
  replace(src, dst)

os.replace = blocking_replace
test_train.run(sys.argv[3])
"""


def test_killed_run_resumes_to_the_uninterrupted_one(tmp_path, full):
  work = str(tmp_path / "run")
  cache = os.environ.get("MSMEM_JAX_CACHE", os.path.join(ROOT, ".jax_cache"))
  with open(tmp_path / "stderr.txt", "w+b") as err:
    proc = subprocess.Popen([sys.executable, "-c", _KILLABLE_RUN, TESTS, cache, work, "16"], cwd=ROOT,
                            env=dict(os.environ, JAX_PLATFORMS="cpu"), stdout=subprocess.PIPE, stderr=err)
    try:
      if not hang_guard.wait_for_line(proc, "BLOCKED"):
        proc.wait()
        err.seek(0)
        pytest.fail(f"the run ended (rc {proc.returncode}) before its step-16 checkpoint: "
                    f"{err.read().decode(errors='replace')[-2000:]}")
      proc.send_signal(signal.SIGKILL)
      proc.wait()
    finally:
      if proc.poll() is None:
        proc.kill()
        proc.wait()
      proc.stdout.close()
  assert proc.returncode == -signal.SIGKILL
  cdir = os.path.join(work, "checkpoints")
  assert ckpt.steps(cdir) == [8]  # step 16 was written but never committed
  assert sorted(os.listdir(cdir)) == [f".tmp-{proc.pid}-step_00000016", "step_00000008"]
  logged = [r["step"] for r in train.read_metrics(os.path.join(work, "metrics.jsonl"))]
  assert logged == [4, 8, 12, 16]  # rows past the checkpoint, to be dropped on resume
  resumed = run(work, resume=True)
  assert_trees_equal(resumed.state, full.state)
  assert computed(resumed.rows) == computed(full.rows)
  assert computed(train.read_metrics(os.path.join(work, "metrics.jsonl"))) == computed(full.rows)
  assert ckpt.steps(cdir) == [24, 32] and not any(n.startswith(".tmp-") for n in os.listdir(cdir))
