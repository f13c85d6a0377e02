"""Table I's summary, paired differences, Markdown and resume rules (`msmem_jax.eval.table1`) on hand-built episode
records, checked against numbers computed by hand with numpy; the harness end to end is in the slow CLI test."""

import json
import os

import numpy as np
import pytest

from msmem_jax.eval import table1 as T

SPEC = T.Table1Spec("tiny", 3, 100, "geometric")


def _rec(policy, scene, occ, disp, actions, success=None, moved=(0, 0, 0, 0)):
  return dict(policy=policy, scene=scene, seed=100 + scene, spec=SPEC.key(), seconds=2.0, batch=1,
              actions=actions, success=success or [True] * len(actions), compiles=0,
              occupancy_miou=occ, occupancy_iou_occupied=occ, semantic_miou=[0.1, 0.2, 0.3, 0.4],
              displacement=disp, drops=[0, 0, 0, 0], removed=[0, 0, 0, 1], moved=list(moved),
              t_candidates=[0.0, 1.0, 1.0, 1.0], t_decide=[0.0, 2.0, 2.0, 4.0], t_execute=[0.0] * 4,
              t_observe=[0.5] * 4, t_world=[0.0, 0.25, 0.25, 0.25], t_step=[0.0, 4.0, 4.0, 6.0], view_utility=[None] * 4, best_push=[None] * 4, best_grasp=[None] * 4)


RESULTS = {
    "push-only": [_rec("push-only", 0, [0.5, 0.6, 0.7, 0.8], [0, 0.1, 0.1, 0.3], ["view", "push", "view", "push"],
                       moved=(0, 2, 0, 1)),
                  _rec("push-only", 1, [0.4, 0.5, 0.6, 0.6], [0, 0.0, 0.2, 0.2], ["view", "view", "push", "view"])],
    "ms-mem": [_rec("ms-mem", 0, [0.5, 0.6, 0.7, 0.75], [0, 0, 0, 0.1], ["view", "grasp", "view", "view"],
                    success=[True, False, True, True]),
               _rec("ms-mem", 1, [0.4, 0.5, 0.6, 0.65], [0, 0, 0.05, 0.05], ["view", "view", "grasp", "view"])],
}


def test_summary_means_stds_actions_and_paired_differences():
  s = T.summarize(RESULTS, SPEC, command="x")
  po, mm = s["policies"]["push-only"], s["policies"]["ms-mem"]
  assert po["mean"]["occupancy_miou"] == pytest.approx(np.mean([0.8, 0.6]))
  assert po["std"]["occupancy_miou"] == pytest.approx(np.std([0.8, 0.6]))
  assert po["mean"]["displacement"] == pytest.approx(0.25)
  assert po["mean"]["moved"] == pytest.approx(1.5)  # summed over the episode: 3 and 0
  assert po["actions"] == {"view": 1.5, "push": 1.5, "grasp": 0.0}  # step 0 (the first view) not counted
  assert mm["actions"] == {"view": 2.0, "push": 0.0, "grasp": 1.0}
  assert (mm["grasps_executed"], mm["grasps_successful"]) == (2, 1)
  assert mm["seconds_per_step"] == pytest.approx(dict(t_candidates=1.0, t_decide=8 / 3, t_execute=0.0, t_observe=0.5,
                                                        t_world=0.25, t_step=14 / 3))
  d = s["paired"]["push-only"]
  assert d["mean"]["displacement"] == pytest.approx(np.mean([0.1 - 0.3, 0.05 - 0.2]))
  assert d["std"]["occupancy_miou"] == pytest.approx(np.std([0.75 - 0.8, 0.65 - 0.6]))
  assert "ms-mem" not in s["paired"] and s["scenes"] == 2 and s["command"] == "x"
  assert s["preset"] == "tiny" and s["steps"] == 3 and s["seed"] == 100
  md = T.markdown(s, "msmem evaluate table1 ...")
  assert "| push-only |" in md and "| ms-mem |" in md and "Paired differences" in md
  assert "25.000 ± 5.000" in md  # push-only's displacement in cm
  assert "seeds 100–101" in md and "`msmem evaluate table1 ...`" in md
  assert "geometric predictors" in md
  json.dumps(s)  # plain JSON
  # the note names the updates the learned predictor used: its record holds the learned σ_p / σ_g
  learned = dict(s, predictor="learned", checkpoint=dict(path="o", push=dict(path="p"), grasp=None))
  assert "learned σ_o (observation CNABU), learned σ_p, geometric σ_g" in T.markdown(learned)


def test_resume_reuses_the_same_table_only(tmp_path):
  out = tmp_path / "t"
  out.mkdir()
  path = out / "episodes.jsonl"
  lines = [json.dumps(r) for eps in RESULTS.values() for r in eps]
  path.write_text("\n".join(lines) + "\n" + lines[0][:40])  # a last line cut by an interruption
  done = T._load_done(str(path), SPEC)
  assert sorted(done) == [("ms-mem", 0), ("ms-mem", 1), ("push-only", 0), ("push-only", 1)]
  # every episode is there: nothing runs, and the cut line is gone from the rewritten file
  got = T.run_table1(["push-only", "ms-mem"], 2, SPEC, None, None, str(out), resume=True, progress=False)
  assert [r["scene"] for r in got["ms-mem"]] == [0, 1]
  assert len(path.read_text().splitlines()) == 4
  other = T.Table1Spec("tiny", 5, 100, "geometric")
  with pytest.raises(ValueError, match="another table"):
    T.run_table1(["ms-mem"], 2, other, None, None, str(out), resume=True, progress=False)
  path.write_text("{not json\n" + "\n".join(lines) + "\n")
  with pytest.raises(ValueError, match="line 1"):
    T._load_done(str(path), SPEC)


def test_bad_arguments():
  with pytest.raises(ValueError, match="policies"):
    T.run_table1(["spiral"], 1, SPEC, None, None)
  with pytest.raises(ValueError, match="positive"):
    T.run_table1(["ms-mem"], 0, SPEC, None, None)


@pytest.mark.slow  # compiles the tiny episode programs of two policies (~1–2 min of CPU)
def test_msmem_evaluate_table1_tiny_end_to_end(tmp_path, capsys):
  """`msmem evaluate table1` on the tiny preset: the JSON contract (policies → mean/std of every metric and the
  action counts, the command, the seeds), the Markdown table and curves, and --resume running nothing new."""
  from msmem_jax import cli

  out, js = tmp_path / "t1", tmp_path / "t1.json"
  argv = ["evaluate", "table1", "--preset", "tiny", "--scene", "preset", "--scenes", "2", "--steps", "2",
          "--seed", "7", "--policies", "push-only,ms-mem", "--predictor", "geometric", "--json", str(js),
          "--out", str(out), "--quiet", "--cache", os.environ.get("MSMEM_JAX_CACHE", "")]
  assert cli.main(argv) == 0
  s = json.loads(js.read_text())
  assert sorted(s["policies"]) == ["ms-mem", "push-only"]
  for p in s["policies"].values():
    assert set(p["mean"]) == set(p["std"]) == {k for k, _, _ in T.METRICS}
    assert 0.0 <= p["mean"]["occupancy_miou"] <= 1.0 and p["episodes"] == 2
    assert sum(p["actions"].values()) == pytest.approx(2.0)  # two actions per episode after the first view
  assert set(s["paired"]) == {"push-only"} and s["seed"] == 7 and s["steps"] == 2
  assert s["command"].startswith("msmem evaluate table1") and s["predictor"] == "geometric"
  lines = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
  assert sorted((x["policy"], x["seed"]) for x in lines) == [("ms-mem", 7), ("ms-mem", 8), ("push-only", 7),
                                                             ("push-only", 8)]
  assert "| ms-mem |" in (out / "table1.md").read_text() and (out / "curves.png").stat().st_size > 1000
  assert "| push-only |" in capsys.readouterr().out
  assert cli.main(argv + ["--resume"]) == 0  # nothing new to run: the same four episodes
  assert len((out / "episodes.jsonl").read_text().splitlines()) == 4
  assert json.loads(js.read_text())["policies"] == s["policies"]
