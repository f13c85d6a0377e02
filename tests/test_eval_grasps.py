"""``msmem evaluate grasps`` (msmem_jax.eval.grasps): the geometric proposer on the tiny preset, scenes 2, 3, 4.

Those three scenes give a mix of outcomes with 16 candidates: executed grasps that succeed and grasps that fail
(tiny plans its grasps on a 1 cm grasp belief, where each of them offers executable grasps). A scene with no
executable grasp comes from a UGS that demands an affordance no grasp reaches. The checks are independent of the
module: success@k from the recorded per-grasp list, recorded grasps executed again one at a time from the settled
scene, the ECE by numpy.
FE-vMF runs with random weights through the Python API; the CLI refuses a missing FE-vMF checkpoint in one line.
"""

import dataclasses
import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import cli_probe  # tests/: msmem in a fresh interpreter, with the heavy modules it loaded

from msmem_jax import cli, configs
from msmem_jax.eval import grasps as G
from msmem_jax.eval import mapping as M
from msmem_jax.eval.metrics import dropped_objects
from msmem_jax.robot.motion import GraspPose
from msmem_jax.sim import physics as phys
from msmem_jax.sim import skills as sk
from msmem_jax.sim.library import default_library
from msmem_jax.sim.mjcf import ModelConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENES, SEED, CAPACITY, TOP = 3, 2, 16, 10
REPORT_KEYS = ("command", "preset", "proposer", "scenes", "seed", "seeds", "top", "capacity", "views_range",
               "checkpoint", "mean", "per_scene", "no_executable", "executed", "seconds")
METRICS = ("success_at_1", "success_at_10", "executable", "affordance_ece", "coverage")


@pytest.fixture(scope="module")
def preset():
  return configs.get("tiny")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
  """The geometric run (report and its JSON as written); the antipodal tables are cached in a temporary folder."""
  out = tmp_path_factory.mktemp("grasps")
  cache = str(out / "antipodal")
  report = G.evaluate_grasps("geometric", "tiny", SCENES, SEED, capacity=CAPACITY, top=TOP, antipodal_cache=cache,
                             progress=False)
  path = G.write_report(report, str(out / "geometric.json"))
  with open(path, encoding="utf-8") as f:
    written = json.load(f)
  return dict(report=report, json=written, cache=cache, out=out)


def _in_unit(x):
  return x is None or 0.0 <= x <= 1.0


def test_report_keys_and_value_ranges(run):
  rep = run["json"]
  assert set(REPORT_KEYS) <= set(rep), sorted(set(REPORT_KEYS) - set(rep))
  assert (rep["preset"], rep["proposer"], rep["scenes"], rep["seed"], rep["top"], rep["capacity"]) == (
      "tiny", "geometric", SCENES, SEED, TOP, CAPACITY)
  assert rep["seeds"] == [SEED + i for i in range(SCENES)] and rep["checkpoint"] is None
  assert rep["command"].startswith("msmem evaluate grasps --proposer geometric --preset tiny")
  assert rep["views_range"] == [3, 10] and rep["seconds"] > 0
  assert set(METRICS) <= set(rep["mean"]) and len(rep["per_scene"]) == SCENES
  for k in ("success_at_1", "success_at_10", "affordance_ece", "coverage"):
    assert _in_unit(rep["mean"][k]), k
  assert 0 <= rep["mean"]["executable"] <= CAPACITY
  executed = 0
  for i, row in enumerate(rep["per_scene"]):
    assert (row["scene_index"], row["seed"]) == (i, SEED + i)
    assert 3 <= len(row["views"]) <= 10 and len(set(row["views"])) == len(row["views"])
    assert row["views"] == [int(v) for v in G.scene_views(SEED + i, (3, 10), 300)]
    assert set(METRICS) <= set(row) and all(_in_unit(row[k]) for k in METRICS if k != "executable")
    assert 0 <= row["executable"] <= CAPACITY and row["executed"] == min(TOP, row["executable"]) == len(row["grasps"])
    assert row["success_at_1"] in (0.0, 1.0)
    assert row["no_executable"] == (row["executable"] == 0)
    assert set(row["grasped_objects"]) | set(row["graspable_objects"]) <= set(range(8))
    assert row["graspable"] == len(row["graspable_objects"]) <= row["objects"]
    if row["graspable"]:
      hit = set(row["grasped_objects"]) & set(row["graspable_objects"])
      assert row["coverage"] == pytest.approx(len(hit) / row["graspable"])
    affs = [g["affordance"] for g in row["grasps"]]
    assert affs == sorted(affs, reverse=True) and [g["rank"] for g in row["grasps"]] == list(range(len(affs)))
    for g in row["grasps"]:
      assert 0.0 <= g["affordance"] <= 1.0 and g["success"] == (g["lifted"] and g["drops"] == 0)
      assert (g["slot"] >= 0) == g["lifted"] and np.shape(g["rot"]) == (3, 3) and len(g["pos"]) == 3
    executed += row["executed"]
  assert rep["executed"] == executed
  assert rep["no_executable"] == sum(r["no_executable"] for r in rep["per_scene"])
  for r in rep["per_scene"]:
    if r["no_executable"]:
      assert (r["success_at_1"], r["success_at_10"], r["affordance_ece"]) == (0.0, 0.0, None)
  # these scenes give mixed outcomes: successes and failures
  flags = [g["success"] for r in rep["per_scene"] for g in r["grasps"]]
  assert any(flags) and not all(flags)


def test_a_scene_without_an_executable_grasp(tmp_path):
  tiny = configs.get("tiny")
  strict = configs.get("tiny", episode=dict(ugs=dataclasses.replace(tiny.episode.ugs, min_affordance=1.0)))
  rep = G.evaluate_grasps("geometric", strict, 1, SEED, capacity=CAPACITY, top=TOP,
                          antipodal_cache=str(tmp_path / "antipodal"), progress=False)
  (row,) = rep["per_scene"]
  assert rep["no_executable"] == 1 and row["no_executable"] and row["executable"] == 0
  assert row["executed"] == 0 and row["grasps"] == [] and rep["executed"] == 0
  assert (row["success_at_1"], row["success_at_10"], row["affordance_ece"]) == (0.0, 0.0, None)


def test_success_at_k_from_the_grasp_list_and_the_same_start_state(run, preset):
  rep = run["json"]
  for row in rep["per_scene"]:
    ok = [g["success"] for g in row["grasps"]]
    assert row["success_at_10"] == pytest.approx(float(np.mean(ok)) if ok else 0.0)
    assert row["success_at_1"] == (float(ok[0]) if ok else 0.0)
  s1 = [r["success_at_1"] for r in rep["per_scene"]]
  s10 = [r["success_at_10"] for r in rep["per_scene"]]
  assert rep["mean"]["success_at_1"] == pytest.approx(np.mean(s1))
  assert rep["mean"]["success_at_10"] == pytest.approx(np.mean(s10))
  # execute recorded grasps again, each alone from the settled scene: the same outcome as in the batched run
  row = next(r for r in rep["per_scene"] if any(g["success"] for g in r["grasps"]) and
             not all(g["success"] for g in r["grasps"]))
  picks = [row["grasps"][0], next(g for g in row["grasps"] if not g["success"]), row["grasps"][-1]]
  cfg = preset.episode
  scene = M.evaluation_scene(row["seed"], preset)
  library = default_library()
  for g in picks:
    start = phys.init_state(scene, library, cfg.shelf, config=ModelConfig(gripper=cfg.gripper))
    pose = GraspPose(jnp.asarray(g["pos"], jnp.float32), jnp.asarray(g["rot"], jnp.float32),
                     jnp.asarray(g["width"], jnp.float32), jnp.asarray(False))
    res = sk.execute_grasp(start, pose, cfg.skill, warn=False)
    new = np.asarray(dropped_objects(res.state.scene(0), cfg.shelf)) & ~np.asarray(dropped_objects(scene, cfg.shelf))
    lifted = bool(res.success[0])
    assert (lifted, int(res.held[0]), int(new.sum())) == (g["lifted"], g["slot"], g["drops"]), g["rank"]
    assert (lifted and not new.any()) == g["success"]


def _ece(conf, ok, n=10):
  conf, ok = np.asarray(conf, np.float64), np.asarray(ok, np.float64)
  total = 0.0
  for b in range(n):
    lo, hi = b / n, (b + 1) / n
    sel = (conf > lo) & (conf <= hi) if b else (conf >= 0) & (conf <= hi)
    if sel.any():
      total += sel.sum() * abs(ok[sel].mean() - conf[sel].mean())
  return total / len(conf)


def test_affordance_ece_equals_a_brute_force_computation(run):
  rep = run["json"]
  pooled_c, pooled_ok = [], []
  for row in rep["per_scene"]:
    conf = [g["affordance"] for g in row["grasps"]]
    ok = [g["success"] for g in row["grasps"]]
    pooled_c += conf
    pooled_ok += ok
    if conf:
      assert row["affordance_ece"] == pytest.approx(_ece(conf, ok), abs=1e-5)
    else:
      assert row["affordance_ece"] is None
  assert rep["mean"]["affordance_ece"] == pytest.approx(_ece(pooled_c, pooled_ok), abs=1e-5)


def test_rules_are_functions_of_the_seed():
  counts = [G.view_count(s) for s in range(200)]
  assert min(counts) == 3 and max(counts) == 10 and counts == [G.view_count(s) for s in range(200)]
  assert G.view_count(7, (4, 4)) == 4
  assert list(G.scene_views(5, (3, 10), 300)) == list(M.view_sequence(5, G.view_count(5), 300))
  aff = np.array([0.5, 0.9, 0.9, 0.2, 0.95])
  valid = np.array([True, True, True, True, False])
  assert list(G.rank_executable(aff, valid, 3)) == [1, 2, 0]
  assert list(G.rank_executable(aff, np.zeros(5, bool), 3)) == []


def test_argument_checks():
  for kwargs, word in ((dict(views_range=(5, 3)), "views_range"), (dict(views_range=(3, 301)), "views_range"),
                       (dict(top=0), "top"), (dict(capacity=0), "capacity"), (dict(scenes=0), "scenes"),
                       (dict(checkpoint="x"), "FE-vMF proposer only"), (dict(proposer="sonar"), "proposer must be")):
    with pytest.raises(ValueError, match=word):
      G.evaluate_grasps(**dict(dict(proposer="geometric", preset="tiny", progress=False), **kwargs))
  with pytest.raises(FileNotFoundError, match="msmem train fevmf"):
    G.evaluate_grasps("fevmf", "tiny", checkpoint="/no/such/checkpoint", progress=False)
  with pytest.raises(ValueError, match="belief must be"):
    G.evaluate_grasps("geometric", "tiny", belief="sonar", progress=False)
  with pytest.raises(ValueError, match="belief='learned' only"):
    G.evaluate_grasps("geometric", "tiny", belief_checkpoint="x", progress=False)
  with pytest.raises(FileNotFoundError, match="no sigma_o checkpoint ships for this grid"):
    G.evaluate_grasps("geometric", "tiny", belief="learned", progress=False)  # none ships for the tiny grid


@pytest.mark.slow  # compiles the small preset's learned sigma_o and UGS (~2-3 min of CPU)
def test_learned_belief_is_the_learned_sigma_os_and_is_recorded(tmp_path):
  """``belief="learned"``: the belief UGS sees is the learned σ_o's of the same views (its checkpoint recorded);
  the geometric run of the same scene sees another belief, so its candidates differ."""
  from msmem_jax.eval import predictors as P

  small = configs.get("small")
  if P.shipped_checkpoint(small.grid) is None:
    pytest.skip("no sigma_o ships for the small grid")
  kw = dict(scenes=1, seed=SEED, top=3, antipodal_cache=str(tmp_path / "ap"), progress=False)
  learned = G.evaluate_grasps("geometric", "small", belief="learned", **kw)
  geo = G.evaluate_grasps("geometric", "small", **kw)
  assert learned["belief"] == "learned" and learned["belief_checkpoint"]["params_sha256"]
  assert geo["belief"] == "geometric" and geo["belief_checkpoint"] is None
  assert learned["per_scene"][0]["views"] == geo["per_scene"][0]["views"]
  assert learned["command"].endswith("--belief learned") and "--belief" not in geo["command"]
  a, b = (r["per_scene"][0]["grasps"] for r in (learned, geo))
  assert [g["pos"] for g in a] != [g["pos"] for g in b]


# ---------------------------------------------------------------------------------------------- CLI
def test_help_lists_the_options_and_imports_no_jax():
  proc, last = cli_probe.probe(["evaluate", "grasps", "--help"])
  assert proc.returncode == 0 and last == "PROBE 0 []", proc.stderr
  assert proc.stdout.startswith("usage: msmem evaluate grasps")
  text = " ".join(proc.stdout.split())
  for option, default in (("--proposer", "geometric"), ("--preset", "small"), ("--scenes", "10"), ("--seed", "0"),
                          ("--views-range", "3 10"), ("--top", "10")):
    assert option in text and f"(default: {default})" in text, option
  for option in ("--json PATH", "--checkpoint DIR", "--capacity N", "--antipodal-cache DIR", "--cache", "--quiet",
                 "{geometric,fevmf}", "MSMEM_DEBUG=1"):
    assert option in text, option
  proc, last = cli_probe.probe(["evaluate", "--help"])
  assert proc.returncode == 0 and "grasps" in proc.stdout and last == "PROBE 0 []"


def test_cli_refusals_in_one_line(tmp_path):
  # before JAX loads: an explicit checkpoint that is not there, a checkpoint for the geometric proposer
  # (argparse's own usage errors print the usage above their error line)
  base = ["evaluate", "grasps", "--preset", "tiny", "--json", str(tmp_path / "g.json"), "--cache", ""]
  for extra, word, one_line in ((["--proposer", "fevmf", "--checkpoint", str(tmp_path / "none")],
                                 "no FE-vMF checkpoint", True),
                                (["--checkpoint", str(tmp_path)], "--proposer fevmf only", False),
                                (["--views-range", "4", "3"], "--views-range", False)):
    proc, last = cli_probe.probe(base + extra)
    assert last == "PROBE 2 []", (extra, proc.stderr)
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert "Traceback" not in proc.stderr and lines[-1].startswith("msmem evaluate grasps: error: ")
    assert word in lines[-1] and (len(lines) == 1 or not one_line), proc.stderr
  assert not os.path.exists(tmp_path / "g.json")


def test_cli_without_an_fevmf_checkpoint_for_the_grid_says_how_to_train_one(tmp_path):
  """The shipped FE-vMF is the small grid's (which the tiny preset's grasp belief has); the paper preset has none."""
  argv = ["evaluate", "grasps", "--proposer", "fevmf", "--preset", "paper", "--scenes", "1", "--json",
          str(tmp_path / "f.json"), "--cache", "", "--antipodal-cache", str(tmp_path / "ap")]
  proc = subprocess.run([sys.executable, "-m", "msmem_jax.cli"] + argv, cwd=ROOT, env=cli_probe.env(),
                        capture_output=True, text=True, check=False)
  assert proc.returncode == 2, proc.stderr
  lines = [l for l in proc.stderr.splitlines() if l.strip()]
  assert len(lines) == 1 and lines[0].startswith("msmem evaluate grasps: error: "), proc.stderr
  assert "train one" in lines[0].lower() and "msmem train fevmf" in lines[0]
  assert not os.path.exists(tmp_path / "f.json")


def test_cli_runs_in_process_and_writes_the_same_scene(run, tmp_path, capsys):
  path = str(tmp_path / "out" / "g.json")
  argv = ["evaluate", "grasps", "--preset", "tiny", "--scenes", "1", "--seed", str(SEED), "--capacity", str(CAPACITY),
          "--json", path, "--antipodal-cache", run["cache"], "--quiet", "--cache", ""]
  assert cli.main(argv) == 0
  lines = [l for l in capsys.readouterr().out.splitlines() if l.strip()]
  assert len(lines) == 1 and lines[0].startswith("geometric proposer on the geometric belief, tiny, 1 scene(s), top 10: "
                                                 "success@1")
  with open(path, encoding="utf-8") as f:
    rep = json.load(f)
  assert rep["command"] == "msmem " + " ".join(argv[:-1]) + " ''"
  assert rep["per_scene"][0] == run["json"]["per_scene"][0]  # same scene, views, candidates and outcomes


# ------------------------------------------------------------------------------------- FE-vMF (random)
def test_random_fevmf_proposer_through_the_python_api(run, preset):
  from flax import nnx  # pylint: disable=import-outside-toplevel

  from msmem_jax.models.fevmf import FEVMF, FEVMFConfig, FEVMFProposerConfig, fevmf_proposer  # pylint: disable=C

  module = FEVMF(FEVMFConfig(), rngs=nnx.Rngs(0))
  prop, params = fevmf_proposer(module, FEVMFProposerConfig(capacity=16, min_affordance=0.0),
                                preset.episode.grasp_planning_grid)  # the grid UGS plans on
  rep = G.evaluate_grasps((prop, params), preset, 1, SEED, capacity=CAPACITY, top=4, antipodal_cache=run["cache"],
                          progress=False)
  assert rep["proposer"] == "fevmf" and rep["checkpoint"]["source"] == "injected"
  assert rep["checkpoint"]["params_sha256"] and rep["checkpoint"]["sha256"] is None
  row = rep["per_scene"][0]
  geo = run["json"]["per_scene"][0]
  assert row["views"] == geo["views"] and row["graspable_objects"] == geo["graspable_objects"]  # same scene
  assert row["executed"] == min(4, row["executable"]) == len(row["grasps"])
  assert row["success_at_10"] == (float(np.mean([g["success"] for g in row["grasps"]])) if row["grasps"] else 0.0)
  assert all(_in_unit(row[k]) for k in ("success_at_1", "success_at_10", "affordance_ece", "coverage"))
  with open(G.write_report(rep, str(run["out"] / "fevmf.json")), encoding="utf-8") as f:
    assert json.load(f)["per_scene"][0]["grasps"] == row["grasps"]
