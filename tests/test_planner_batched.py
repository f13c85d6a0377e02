"""Batched, sharded episodes (`planner.batched.run_episodes`) on the tiny preset.

(1) In this process (one CPU device): three episodes in lockstep equal `run_episode` per key. (2) In a
subprocess with ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` (the device count is fixed when JAX
starts): the same three keys on a 4-device mesh (padded to 4 scenes) equal a 1-device mesh. Actions are
compared exactly, metrics and beliefs to float tolerance. Seeds 3 and 4 push at step 1 and are forced to
view at step 2 while seed 5 (no valid push) decides again, so the lockstep mixes forced and decided steps.
"""

import dataclasses
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from msmem_jax.planner import EpisodeConfig, run_episode, run_episodes
from msmem_jax.planner.batched import _episode_keys
from msmem_jax.planner.episode import TINY_SCENE

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = os.environ.get("MSMEM_JAX_CACHE", os.path.join(ROOT, ".jax_cache"))
TINY = EpisodeConfig.preset("tiny")
# any manipulation with a finite utility beats the view: every allowed step tries the manipulation
EAGER = dataclasses.replace(TINY, decide=dataclasses.replace(TINY.decide, manipulation_factor=0.0))
SEEDS = (3, 4, 5)
STEPS = 3
POLICY = "ms-mem"

EXACT = ("step", "action", "index", "next_view", "success", "moved", "drops", "removed", "manipulation_allowed")
CLOSE = ("value", "view_utility", "best_push", "best_grasp", "cdc", "occupancy_miou", "occupancy_iou_occupied",
         "semantic_miou", "displacement")


def assert_same_episode(got, want, tag: str) -> None:
  """Same actions (exactly), metrics, beliefs and end scene (to float tolerance); timings are not compared."""
  assert len(got.steps) == len(want.steps), tag
  for a, b in zip(got.steps, want.steps):
    for f in EXACT:
      assert getattr(a, f) == getattr(b, f), (tag, a.step, f, getattr(a, f), getattr(b, f))
    for f in CLOSE:
      np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-5, atol=1e-6, err_msg=f"{tag} step {a.step} {f}")
  for name in ("belief_start", "belief", "scene_end"):
    for x, y in zip(jax.tree.leaves(getattr(got, name)), jax.tree.leaves(getattr(want, name))):
      np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-5, err_msg=f"{tag} {name}")


def test_batched_equals_run_episode_per_key():
  keys = [jax.random.key(s) for s in SEEDS]
  got = run_episodes(keys, TINY_SCENE, POLICY, STEPS, EAGER)
  assert len(got) == len(SEEDS) and all(r.policy == POLICY for r in got)
  assert all(r.compiles <= 1 for r in got)  # decide traced at most once for the whole batch
  acts = [[s.action for s in r.steps] for r in got]
  assert any("push" in a for a in acts) and any(a[1] == "view" for a in acts), acts  # mixed lockstep
  for s, r in zip(SEEDS, got):
    assert_same_episode(r, run_episode(jax.random.key(s), TINY_SCENE, POLICY, STEPS, EAGER), f"seed {s}")


# runs in the subprocess (4 fake devices); the comparison and the settings come from this file
_SHARDED = '''
import os, sys
import jax
jax.config.update("jax_compilation_cache_dir", os.environ["MSMEM_JAX_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
sys.path.insert(0, "tests")
from test_planner_batched import EAGER, POLICY, SEEDS, STEPS, assert_same_episode
from msmem_jax import distributed as D
from msmem_jax.planner import run_episodes
from msmem_jax.planner.episode import TINY_SCENE
assert jax.local_device_count() == 4, jax.devices()
assert D.mesh_size(D.default_mesh()) == 4
keys = [jax.random.key(s) for s in SEEDS]
four = run_episodes(keys, TINY_SCENE, POLICY, STEPS, EAGER)  # default mesh: all 4 devices, 3 scenes padded to 4
one = run_episodes(keys, TINY_SCENE, POLICY, STEPS, EAGER, mesh=D.default_mesh(devices=1))
assert any(s.action == "push" for r in four for s in r.steps)
for s, a, b in zip(SEEDS, four, one):
  assert_same_episode(a, b, f"seed {s}")
print("OK", [[x.action for x in r.steps] for r in four])
'''


def test_four_fake_devices_equal_one_device():
  flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                   if not f.startswith("--xla_force_host_platform_device_count"))
  env = dict(os.environ, JAX_PLATFORMS="cpu", MSMEM_JAX_CACHE=CACHE, PYTHONPATH=ROOT,
             XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count=4".strip())
  for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
    env.pop(k, None)
  proc = subprocess.run([sys.executable, "-c", _SHARDED], cwd=ROOT, env=env, capture_output=True, text=True,
                        timeout=600)
  assert proc.returncode == 0, f"sharded run failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
  assert "OK" in proc.stdout


def test_episode_keys_forms_agree():
  want = np.asarray(jax.random.key_data(jax.random.key(7)))
  forms = ([7], [np.int64(7)], [jax.random.key(7)], jax.random.key(7)[None], [jax.random.PRNGKey(7)],
           np.asarray(jax.random.PRNGKey(7))[None])
  for keys in forms:
    (k,) = _episode_keys(keys)
    np.testing.assert_array_equal(np.asarray(jax.random.key_data(k)), want)


@pytest.mark.parametrize("kw, match", [(dict(keys=[]), "empty"), (dict(keys=3), "single key"),
                                       (dict(keys=jax.random.key(3)), "single key"), (dict(keys=[1.5]), "keys\\[0\\]"),
                                       (dict(keys=[True]), "keys\\[0\\]"), (dict(keys=np.zeros((2, 3))), "raw key"),
                                       (dict(policy="view-only"), "policy"), (dict(steps=0), "steps"),
                                       (dict(steps=1.5), "steps"), (dict(config="tiny"), "config"),
                                       (dict(scene_config="tiny"), "scene_config"), (dict(mesh="cpu"), "mesh")])
def test_bad_input_raises(kw, match):
  args = dict(keys=[0, 1], scene_config=TINY_SCENE, policy=POLICY, steps=2, config=TINY)
  args.update(kw)
  with pytest.raises(ValueError, match=match):
    run_episodes(**args)
