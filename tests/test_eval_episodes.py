"""Closed-loop episodes (`eval.episodes`) on the tiny preset: reproducibility, compile-once, executed
manipulations, policies, lockstep batches and sharding, the Table I harness and the `msmem run` CLI.

Batches: in this process (one CPU device) three episodes in lockstep equal each episode run alone; in a
subprocess with ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` (the device count is fixed when JAX
starts) the same three keys on a 4-device mesh (padded to 4 scenes) equal a 1-device mesh. Actions are
compared exactly, metrics and beliefs to float tolerance. Seeds 3 and 4 push at step 1 and are forced to
view at step 2 while seed 5 (no valid push) decides again, so the lockstep mixes forced and decided steps.
"""

import dataclasses
import json
import os
import sys

import jax
import numpy as np
import pytest

import hang_guard  # tests/: waits for the child, never for a duration
from msmem_jax import configs
from msmem_jax.eval.episodes import POLICIES, EpisodeConfig, episode_keys, run_episode, run_episodes

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = os.environ.get("MSMEM_JAX_CACHE", os.path.join(ROOT, ".jax_cache"))
TINY_PRESET = configs.get("tiny")
TINY, TINY_SCENE = TINY_PRESET.episode, TINY_PRESET.scene
# any manipulation with a finite utility beats the view: every allowed step tries the manipulation
EAGER = dataclasses.replace(TINY, decide=dataclasses.replace(TINY.decide, manipulation_factor=0.0))


def _strip(result):  # every field but the wall times (t_candidates, t_decide, ..., t_step)
  return [{k: v for k, v in s._asdict().items() if not k.startswith("t_")} for s in result.steps]


@pytest.fixture(scope="module")
def push_episodes():
  a = run_episode(jax.random.key(3), TINY_SCENE, "push-only", 4, EAGER)
  b = run_episode(jax.random.key(3), TINY_SCENE, "push-only", 4, EAGER)
  return a, b


def test_same_key_same_episode_and_decide_compiles_once(push_episodes):
  a, b = push_episodes
  assert _strip(a) == _strip(b)
  assert a.compiles <= 1 and b.compiles == 0  # one trace per configuration, none for the second episode
  np.testing.assert_array_equal(np.asarray(a.belief.occupancy), np.asarray(b.belief.occupancy))
  c = run_episode(jax.random.key(4), TINY_SCENE, "push-only", 2, EAGER)
  assert _strip(c) != _strip(a)[:3]


def test_executed_push_moves_objects_and_forces_the_follow_up_view(push_episodes):
  a, _ = push_episodes
  acts = [s.action for s in a.steps]
  assert acts[0] == "view" and "grasp" not in acts
  assert "push" in acts, acts
  i = acts.index("push")
  assert acts[i + 1] == "view" and a.steps[i + 1].index == a.steps[i].next_view
  assert not a.steps[i + 1].manipulation_allowed  # the step after a manipulation observes
  moved = [s for s in a.steps if s.action == "push" and s.success]
  assert moved and all(s.moved > 0 for s in moved)  # seed 3's eager push succeeds and displaces its object
  assert a.steps[-1].displacement > 0
  # the executed push's segment is logged for the figures (world x, y; None on the other steps)
  assert all(len(s.push_start) == 2 and len(s.push_end) == 2 and s.push_start != s.push_end for s in moved)
  assert all(s.push_start is None and s.grasp_center is None for s in a.steps if s.action == "view")
  # every metric is a finite number in its range
  for s in a.steps:
    assert 0 <= s.occupancy_miou <= 1 and 0 <= s.semantic_miou <= 1 and s.displacement >= 0


def test_policies_use_only_their_skills():
  r = run_episode(jax.random.key(5), TINY_SCENE, "grasp-only", 3, EAGER)
  assert all(s.action in ("view", "grasp") for s in r.steps)
  assert all(np.isneginf(s.best_push) for s in r.steps)
  assert set(POLICIES) == {"ms-mem", "push-only", "grasp-only", "no-cdc"}
  with pytest.raises(ValueError, match="policy"):
    run_episode(0, TINY_SCENE, "view-only", 2, TINY)
  with pytest.raises(ValueError, match="steps"):
    run_episode(0, TINY_SCENE, "ms-mem", 0, TINY)
  with pytest.raises(ValueError, match="preset"):
    configs.get("huge")
  with pytest.raises(ValueError, match="push_sampler"):
    EpisodeConfig(push_sampler="spiral")


@pytest.mark.slow  # a subprocess compiles the episode programs of two policies afresh (~1 min of CPU)
def test_table1_tiny_harness_writes_table_and_curves(tmp_path):
  out = tmp_path / "t1"
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  cmd = [sys.executable, os.path.join(ROOT, "experiments", "table1.py"), "--tiny", "--scenes", "2", "--steps", "2",
         "--policies", "push-only,ms-mem", "--out", str(out), "--quiet",
         "--cache", os.environ.get("MSMEM_JAX_CACHE", os.path.join(ROOT, ".jax_cache"))]
  hang_guard.run(cmd, check=True, env=env)
  md = (out / "table1.md").read_text()
  assert "| push-only |" in md and "| ms-mem |" in md and "±" in md
  lines = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
  assert sorted((x["policy"], x["scene"]) for x in lines) == [("ms-mem", 0), ("ms-mem", 1), ("push-only", 0),
                                                               ("push-only", 1)]
  assert all(len(x["occupancy_miou"]) == 3 for x in lines)
  assert (out / "curves.png").stat().st_size > 1000
  # --resume runs nothing new and keeps every episode once
  hang_guard.run(cmd + ["--resume"], check=True, env=env)
  again = (out / "episodes.jsonl").read_text().splitlines()
  assert len(again) == 4


@pytest.mark.slow  # compiles the default tiny configuration (~70 s of CPU); CI's install step also runs msmem run
def test_msmem_run_cli_prints_metrics_and_writes_figures(tmp_path, capsys):
  from msmem_jax import cli

  out = tmp_path / "run"
  assert cli.main(["run", "--preset", "tiny", "--steps", "2", "--out", str(out), "--cache", ""]) == 0
  text = capsys.readouterr().out
  assert "occ mIoU" in text and "ms-mem: 1 episode(s) × 2 steps" in text
  # tiny: geometric σ's, so MEM's τ_u and no IG memory; UGS on its 1 cm grasp belief
  assert "planner: tau_u 0.5; IG memory off; grasps planned on a geometric grasp belief (1 cm grid)" in text
  summary = json.loads((out / "summary.json").read_text())
  assert summary["policy"] == "ms-mem" and sum(summary["actions"].values()) == 2
  assert 0 <= summary["final"]["occupancy_miou"]["mean"] <= 1
  assert len((out / "steps.jsonl").read_text().splitlines()) == 3
  for name in ("belief.png", "curves.png"):
    assert (out / name).stat().st_size > 1000
  with pytest.raises(SystemExit):
    cli.main(["run", "--steps", "0"])


# ------------------------------------------------------------------------------ batched, sharded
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


@pytest.mark.slow  # compiles the agent's programs for a batch of 3 and of 1 (~3 min of CPU on a 2-core machine)
def test_batched_equals_run_episode_per_key():
  keys = [jax.random.key(s) for s in SEEDS]
  got = run_episodes(keys, TINY_SCENE, POLICY, STEPS, EAGER)
  assert len(got) == len(SEEDS) and all(r.policy == POLICY for r in got)
  assert all(r.compiles <= 1 for r in got)  # decide traced at most once for the whole batch
  acts = [[s.action for s in r.steps] for r in got]
  # mixed lockstep: at some step the scenes take different skills, and both manipulations occur
  assert any(len({a[t] for a in acts}) > 1 for t in range(len(acts[0]))), acts
  assert any("push" in a for a in acts) and any("grasp" in a for a in acts), acts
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
from test_eval_episodes import EAGER, POLICY, SEEDS, STEPS, TINY_SCENE, assert_same_episode
from msmem_jax import distributed as D
from msmem_jax.eval.episodes import run_episodes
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


@pytest.mark.slow  # a subprocess compiles the agent's programs for a 4-device and a 1-device mesh
def test_four_fake_devices_equal_one_device():
  flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                   if not f.startswith("--xla_force_host_platform_device_count"))
  env = dict(os.environ, JAX_PLATFORMS="cpu", MSMEM_JAX_CACHE=CACHE, PYTHONPATH=ROOT,
             XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count=4".strip())
  for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
    env.pop(k, None)
  proc = hang_guard.run([sys.executable, "-c", _SHARDED], cwd=ROOT, env=env, capture_output=True, text=True)
  assert proc.returncode == 0, f"sharded run failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
  assert "OK" in proc.stdout


def test_episode_keys_forms_agree():
  want = np.asarray(jax.random.key_data(jax.random.key(7)))
  forms = ([7], [np.int64(7)], [jax.random.key(7)], jax.random.key(7)[None], [jax.random.PRNGKey(7)],
           np.asarray(jax.random.PRNGKey(7))[None])
  for keys in forms:
    (k,) = episode_keys(keys)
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


def test_grasp_episode_counts_need_a_lift_without_drops():
  """`experiments/grasp_episodes.py` counts a grasp as successful only when it lifted its object out and the
  episode's drop count did not grow at that step (hand-built step logs)."""
  from types import SimpleNamespace as S

  sys.path.insert(0, os.path.join(ROOT, "experiments"))
  try:
    from grasp_episodes import grasp_counts
  finally:
    sys.path.pop(0)
  inf = float("inf")
  rows = [(0, "view", True, 0, 0, 0.0, -inf), (1, "grasp", True, 0, 1, 500.0, 612.5),
          (2, "view", True, 0, 1, 480.25, -inf), (3, "grasp", False, 0, 1, 400.0, 401.0),
          (4, "grasp", True, 1, 2, 390.0, 395.125),
          (5, "push", True, 1, 2, 380.0, 10.0), (6, "grasp", True, 1, 3, 370.0, 371.0)]
  steps = [S(step=a, action=b, success=c, drops=d, removed=e, view_utility=f, best_grasp=g)
           for a, b, c, d, e, f, g in rows]
  got = grasp_counts(S(steps=steps))
  assert got == dict(executed=4, successful=2, steps=[1, 3, 4, 6], outcomes=[True, False, False, True], removed=3,
                     view_utility=[0.0, 500.0, 480.25, 400.0, 390.0, 380.0, 370.0],
                     best_grasp=[None, 612.5, None, 401.0, 395.12, 10.0, 371.0])
