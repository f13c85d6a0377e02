"""Closed-loop episodes on the tiny preset: reproducibility, compile-once, executed manipulations, policies,
the Table I harness and the `msmem run` CLI."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from msmem_jax.planner import POLICIES, EpisodeConfig, run_episode
from msmem_jax.planner.episode import TINY_SCENE

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = EpisodeConfig.preset("tiny")
# any manipulation with a finite utility beats the view: every allowed step tries the manipulation
EAGER = dataclasses.replace(TINY, decide=dataclasses.replace(TINY.decide, manipulation_factor=0.0))
TIMINGS = ("t_candidates", "t_decide", "t_execute", "t_observe")


def _strip(result):
  return [{k: v for k, v in s._asdict().items() if k not in TIMINGS} for s in result.steps]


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
  if moved:
    assert a.steps[-1].displacement > 0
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
    EpisodeConfig.preset("huge")
  with pytest.raises(ValueError, match="push_sampler"):
    EpisodeConfig(push_sampler="spiral")


def test_table1_tiny_harness_writes_table_and_curves(tmp_path):
  out = tmp_path / "t1"
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  cmd = [sys.executable, os.path.join(ROOT, "experiments", "table1.py"), "--tiny", "--scenes", "2", "--steps", "2",
         "--policies", "push-only,ms-mem", "--out", str(out), "--quiet",
         "--cache", os.environ.get("MSMEM_JAX_CACHE", os.path.join(ROOT, ".jax_cache"))]
  subprocess.run(cmd, check=True, env=env, timeout=900)
  md = (out / "table1.md").read_text()
  assert "| push-only |" in md and "| ms-mem |" in md and "±" in md
  lines = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
  assert sorted((x["policy"], x["scene"]) for x in lines) == [("ms-mem", 0), ("ms-mem", 1), ("push-only", 0),
                                                               ("push-only", 1)]
  assert all(len(x["occupancy_miou"]) == 3 for x in lines)
  assert (out / "curves.png").stat().st_size > 1000
  # --resume runs nothing new and keeps every episode once
  subprocess.run(cmd + ["--resume"], check=True, env=env, timeout=900)
  again = (out / "episodes.jsonl").read_text().splitlines()
  assert len(again) == 4


def test_msmem_run_cli_prints_metrics_and_writes_figures(tmp_path, capsys):
  from msmem_jax import cli

  out = tmp_path / "run"
  assert cli.main(["run", "--preset", "tiny", "--steps", "2", "--out", str(out), "--cache", ""]) == 0
  text = capsys.readouterr().out
  assert "occ mIoU" in text and "ms-mem: 1 episode(s) × 2 steps" in text
  summary = json.loads((out / "summary.json").read_text())
  assert summary["policy"] == "ms-mem" and sum(summary["actions"].values()) == 2
  assert 0 <= summary["final"]["occupancy_miou"]["mean"] <= 1
  assert len((out / "steps.jsonl").read_text().splitlines()) == 3
  for name in ("belief.png", "curves.png"):
    assert (out / name).stat().st_size > 1000
  with pytest.raises(SystemExit):
    cli.main(["run", "--steps", "0"])
