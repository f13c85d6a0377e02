r"""Table I of MS-MEM: N seeded scenes × the policies, mean ± std at the last step, paired differences, curves.

`run_table1` runs every (policy, scene) episode with scene key ``seed + scene``, so every policy sees the same
scenes. Per policy, the scenes still to do run in lockstep batches (`episodes.run_episodes`: one batched agent
call per step for the whole batch). Each finished batch is appended to ``<out>/episodes.jsonl`` at once, so an
interrupted run resumes where it stopped (``resume=True`` skips the episodes already there, after checking that
the file belongs to the same table: preset, steps, seed, predictor). `summarize` turns the per-episode records
into the JSON summary that ``msmem evaluate table1 --json`` writes::

    {"policies": {"ms-mem": {"mean": {"occupancy_miou": …, "semantic_miou": …, "displacement": …, …},
                             "std": {…}, "actions": {"view": …, "push": …, "grasp": …}, "episodes": N}, …},
     "paired": {"no-cdc": {"mean": {…}, "std": {…}}, …},   # ms-mem − that policy, per scene
     "scenes": N, "steps": T, "seed": S, "preset": …, "predictor": …, "proposer": …, "checkpoint": {…}, …}

Metrics (`METRICS`) are taken at the last step, except ``moved`` (objects moved, summed over the episode);
``displacement`` is in metres (Σ planar displacement of the objects still in the shelf that were not grasped),
``removed`` counts the grasped objects. ``actions`` are the mean counts per episode, step 0 (the initial view)
not counted; ``seconds_per_step`` splits a lockstep step's wall time of a batch into candidates, decide, one
scene's skill execution, the update (σ's and rendering) and the batch's host work (skills on threads, ground
truth, metrics), beside the whole step (``t_step``). `markdown` is the table, `write_outputs` writes it with ``summary.json`` and Fig. 5-style curves.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Callable, Sequence

import numpy as np

__all__ = ["METRICS", "POLICY_ORDER", "Table1Spec", "markdown", "paired_differences", "run_table1", "summarize",
           "write_outputs"]

POLICY_ORDER = ("grasp-only", "push-only", "no-cdc", "ms-mem")
#: (JSON key, Markdown header, scale of the Markdown cell)
METRICS = (("occupancy_miou", "Occupancy mIoU ↑", 1.0), ("occupancy_iou_occupied", "Occ. IoU (occupied) ↑", 1.0),
           ("semantic_miou", "Semantic mIoU ↑", 1.0), ("displacement", "Σ displacement (cm) ↓", 100.0),
           ("drops", "Drops ↓", 1.0), ("removed", "Grasped", 1.0), ("moved", "Objects moved (Σ) ↓", 1.0))
ACTIONS = ("view", "push", "grasp")
_TRACE = ("view_utility", "best_push", "best_grasp", "cdc")
#: the per-step wall times of a `StepLog` (seconds): candidates, decide, one scene's skill execution, the update
#: (σ's and rendering), the world's host work for the batch (skills on threads, ground truth, metrics), the step
_TIMES = ("t_candidates", "t_decide", "t_execute", "t_observe", "t_world", "t_step")


@dataclasses.dataclass(frozen=True)
class Table1Spec:
  """What a table is: it must match for ``resume`` to reuse episodes (recorded in every episode line)."""

  preset: str
  steps: int
  seed: int
  predictor: str
  proposer: str = "geometric"
  scene: str = "default"
  tau_u: float = 0.5  # τ_u of Eq. 5 the planner used (`eval.certainty`: calibrated for a learned σ_o)
  grasp_geometry: bool = False  # UGS on the agent's geometric grasp belief (`planner.agent`)
  grasp_voxel: float | None = None  # its voxel size where it has a grid of its own (``EpisodeConfig.grasp_grid``)

  def key(self) -> dict:
    key = dataclasses.asdict(self)
    if key["grasp_voxel"] is None:  # records written before the field existed stay resumable
      del key["grasp_voxel"]
    return key


def _last(rec: dict, key: str) -> float:
  return float(np.sum(rec[key])) if key == "moved" else float(rec[key][-1])


def _record(policy: str, scene: int, spec: Table1Spec, result, seconds: float, batch: int) -> dict:
  return dict(policy=policy, scene=scene, seed=spec.seed + scene, spec=spec.key(), seconds=seconds, batch=batch,
              actions=[s.action for s in result.steps], success=[bool(s.success) for s in result.steps],
              compiles=result.compiles, **{k: result.metric(k).tolist() for k, _, _ in METRICS},
              **{k: result.metric(k).tolist() for k in _TIMES},
              **{k: [None if not np.isfinite(v) else float(v) for v in result.metric(k)] for k in _TRACE},
              grasp_affordance=[s.grasp_affordance for s in result.steps])


def _load_done(path: str, spec: Table1Spec) -> dict[tuple[str, int], dict]:
  done = {}
  with open(path, encoding="utf-8") as f:
    lines = [line for line in f if line.strip()]
  for n, line in enumerate(lines, 1):
    try:
      rec = json.loads(line)
    except json.JSONDecodeError:
      if n == len(lines):  # the last line, cut by an interruption: that batch is run again
        continue
      raise ValueError(f"{path}: line {n} is not JSON; delete the file to start over") from None
    if rec.get("spec") != spec.key():
      raise ValueError(f"{path} holds episodes of another table ({rec.get('spec')}, this one is {spec.key()}); "
                       "choose another output folder or delete it to start over")
    done[(rec["policy"], int(rec["scene"]))] = rec
  return done


def run_table1(policies: Sequence[str], scenes: int, spec: Table1Spec, config, scene_config, out: str | None = None,
               resume: bool = False, progress: bool = True, predictor_params=None, proposer_params=None,
               batch: int = 10, scene_offset: int = 0,
               on_batch: Callable[[str, list[int]], None] | None = None) -> dict[str, list[dict]]:
  """Run (or resume) the table's episodes; returns ``{policy: [per-episode record, in scene order]}``.

  Args:
    policies: names in `episodes.POLICIES`.
    scenes: scenes per policy; scene i uses key ``spec.seed + i``.
    spec: the `Table1Spec` (its ``steps`` and ``seed`` drive the run; all of it guards ``resume``).
    config: the `EpisodeConfig` (predictor and proposer already chosen); scene_config: the `SceneConfig`.
    out: folder of ``episodes.jsonl`` (None: nothing is written).
    resume: keep the episodes already in ``out/episodes.jsonl`` (else it is started afresh).
    progress: a tqdm bar over the steps of all episodes to run.
    predictor_params, proposer_params: the weights of a learned predictor / proposer (traced).
    batch: scenes per lockstep batch.
    scene_offset: unused scenes before the first (a table over scenes ``offset .. offset + scenes - 1``).
    on_batch: called as ``on_batch(policy, scenes)`` after each finished batch.

  Raises:
    ValueError: unknown policies, non-positive sizes, or an ``episodes.jsonl`` of another table on resume.
  """
  import jax
  from tqdm import tqdm

  from msmem_jax.eval.episodes import POLICIES, run_episodes

  bad = [p for p in policies if p not in POLICIES]
  if bad:
    raise ValueError(f"policies: unknown {bad}; choose from {sorted(POLICIES)}")
  if scenes < 1 or spec.steps < 1 or batch < 1:
    raise ValueError(f"scenes, steps and batch must be positive, got {scenes}, {spec.steps}, {batch}")
  path = os.path.join(out, "episodes.jsonl") if out else None
  done: dict[tuple[str, int], dict] = {}
  if path:
    os.makedirs(out, exist_ok=True)
    if resume and os.path.exists(path):
      done = _load_done(path, spec)
      tmp = path + ".tmp"  # rewritten without a line an interruption cut, so appends start on a new line
      with open(tmp, "w", encoding="utf-8") as f:
        f.writelines(json.dumps(rec) + "\n" for rec in done.values())
      os.replace(tmp, path)
    else:
      open(path, "w", encoding="utf-8").close()
  ids = list(range(scene_offset, scene_offset + scenes))
  todo = [(p, [s for s in ids if (p, s) not in done]) for p in policies]
  bar = tqdm(total=sum(len(t) for _, t in todo) * spec.steps, desc="table I steps", unit="step", disable=not progress)
  for policy, left in todo:
    for lo in range(0, len(left), batch):
      chunk = left[lo:lo + batch]
      bar.set_postfix(policy=policy, scenes=f"{chunk[0]}–{chunk[-1]}")
      t0 = time.time()

      def tick(b, rec, n=len(chunk)):
        if rec.step > 0 and b == n - 1:
          bar.update(n)

      rs = run_episodes([jax.random.key(spec.seed + s) for s in chunk], scene_config, policy, spec.steps, config,
                        predictor_params=predictor_params, proposer_params=proposer_params, callback=tick)
      seconds = (time.time() - t0) / len(chunk)
      lines = []
      for scene, r in zip(chunk, rs):
        rec = _record(policy, scene, spec, r, seconds, len(chunk))
        done[(policy, scene)] = rec
        lines.append(json.dumps(rec) + "\n")
      if path:
        with open(path, "a", encoding="utf-8") as f:
          f.writelines(lines)
          f.flush()
          os.fsync(f.fileno())
      if on_batch is not None:
        on_batch(policy, chunk)
  bar.close()
  return {p: [done[(p, s)] for s in ids] for p in policies}


def _stats(values: np.ndarray) -> tuple[float, float]:
  return float(np.mean(values)), float(np.std(values))


def paired_differences(results: dict[str, list[dict]], reference: str = "ms-mem") -> dict[str, dict]:
  """Per-scene differences ``reference − policy`` of every metric: ``{policy: {"mean": {…}, "std": {…}}}``."""
  if reference not in results:
    return {}
  ref = {r["scene"]: r for r in results[reference]}
  out = {}
  for policy, eps in results.items():
    if policy == reference:
      continue
    pairs = [(ref[e["scene"]], e) for e in eps if e["scene"] in ref]
    if not pairs:
      continue
    mean, std = {}, {}
    for key, _, _ in METRICS:
      d = np.asarray([_last(a, key) - _last(b, key) for a, b in pairs])
      mean[key], std[key] = _stats(d)
    out[policy] = dict(mean=mean, std=std, scenes=len(pairs))
  return out


def summarize(results: dict[str, list[dict]], spec: Table1Spec, **extra) -> dict:
  """The JSON summary of a table (module docstring); ``extra`` entries (command, checkpoint, …) are added."""
  policies = {}
  for policy, eps in results.items():
    mean, std = {}, {}
    for key, _, _ in METRICS:
      mean[key], std[key] = _stats(np.asarray([_last(e, key) for e in eps]))
    acts = {a: float(np.mean([e["actions"][1:].count(a) for e in eps])) for a in ACTIONS}
    grasps = [(a, ok) for e in eps for a, ok in zip(e["actions"][1:], e["success"][1:]) if a == "grasp"]
    policies[policy] = dict(mean=mean, std=std, actions=acts, episodes=len(eps),
                            grasps_executed=len(grasps), grasps_successful=sum(ok for _, ok in grasps),
                            seconds_per_episode=float(np.mean([e["seconds"] for e in eps])),
                            seconds_per_step={k: float(np.mean([np.mean(e[k][1:]) for e in eps if len(e.get(k, [])) > 1]
                                                               or [np.nan])) for k in _TIMES})
  scenes = max((len(v) for v in results.values()), default=0)
  return dict(policies=policies, paired=paired_differences(results), scenes=scenes, **spec.key(), **extra)


def markdown(summary: dict, command: str | None = None) -> str:
  """Markdown Table I (mean ± std at the last step) from `summarize`'s dict, with its setup and command."""
  head = "| Policy | " + " | ".join(c for _, c, _ in METRICS) + " | Actions per episode (view/push/grasp) |"
  lines = [head, "|" + "---|" * (len(METRICS) + 2)]
  for policy, s in summary["policies"].items():
    cells = [f"{s['mean'][k] * scale:.3f} ± {s['std'][k] * scale:.3f}" for k, _, scale in METRICS]
    a = s["actions"]
    cells.append(f"{a['view']:.1f}/{a['push']:.1f}/{a['grasp']:.1f}")
    lines.append(f"| {policy} | " + " | ".join(cells) + " |")
  if summary.get("paired"):
    lines += ["", "Paired differences, ms-mem − policy (mean ± std over the same scenes):", "",
              "| Policy | " + " | ".join(c for _, c, _ in METRICS) + " |", "|" + "---|" * (len(METRICS) + 1)]
    for policy, d in summary["paired"].items():
      cells = [f"{d['mean'][k] * scale:+.3f} ± {d['std'][k] * scale:.3f}" for k, _, scale in METRICS]
      lines.append(f"| {policy} | " + " | ".join(cells) + " |")
  timed = {p: v["seconds_per_step"] for p, v in summary["policies"].items() if "seconds_per_step" in v}
  if timed:
    lines += ["", "Wall time per lockstep step of a batch (s): candidates / decide / one scene's skill / update / "
              "host work of the batch (skills on threads, ground truth, metrics) / whole step:", ""]
    lines += [f"- {p}: " + " / ".join(f"{t[k]:.2f}" for k in _TIMES) for p, t in timed.items()]
  record = summary.get("checkpoint") or {}
  updates = ", ".join(f"{'learned' if record.get(skill) else 'geometric'} {name}"
                      for skill, name in (("push", "σ_p"), ("grasp", "σ_g")))
  sigma = (f"learned σ_o (observation CNABU), {updates}" if summary.get("predictor") == "learned" else
           "geometric predictors (rule-based σ_o/σ_p/σ_g)")
  if record.get("ig_memory"):
    sigma += "; IG memory (views and manipulations gain only where no view has looked since the last change)"
  if summary.get("grasp_geometry"):
    voxel = summary.get("grasp_voxel")
    sigma += ("; UGS plans grasps on the agent's geometric grasp belief"
              + ("" if voxel is None else f" on a {voxel * 100:g} cm grid of its own")
              + " (DOIG scores them on the belief)")
  if summary.get("tau_u") is not None:
    where = record.get("tau_u_source")
    sigma += (f"; τ_u = {summary['tau_u']:g} (Eq. 5"
              + (", calibrated for the σ_o checkpoint: `msmem evaluate certainty`" if where not in (None, "config", "given")
                 else ", given" if where == "given" else "") + ")")
  note = (f"\n{summary['scenes']} scenes (seeds {summary['seed']}–{summary['seed'] + summary['scenes'] - 1}) × "
          f"{summary['steps']} steps, `{summary['preset']}` preset, last step; {sigma}; "
          f"{summary.get('proposer', 'geometric')} grasp proposer. Occupancy mIoU = mean of free and occupied IoU, "
          "unresolved voxels counted as occupied. Σ displacement: objects still in the shelf and not grasped.\n")
  if command:
    note += f"\nCommand: `{command}`\n"
  return "\n".join(lines) + "\n" + note


def write_outputs(out: str, results: dict[str, list[dict]], summary: dict, command: str | None = None,
                  json_path: str | None = None, figure: bool = True) -> dict[str, str]:
  """Write ``table1.md``, ``summary.json`` (and ``json_path`` if given) and ``curves.png`` to ``out``; returns the
  paths written (``curves.png`` is left out, with a note in the summary, where matplotlib is missing)."""
  os.makedirs(out, exist_ok=True)
  paths = {}
  md = markdown(summary, command)
  paths["table"] = os.path.join(out, "table1.md")
  with open(paths["table"], "w", encoding="utf-8") as f:
    f.write(md)
  if figure:
    from msmem_jax.eval import figures

    title = (f"{summary['scenes']} scenes × {summary['steps']} steps, {summary['preset']} preset "
             f"({summary.get('predictor', 'geometric')} σ_o)")
    try:
      paths["curves"] = figures.curves_figure(os.path.join(out, "curves.png"), results, title)
    except ImportError as e:  # a headless machine without matplotlib: the table and JSON are still written
      summary = dict(summary, figure_skipped=str(e))
  for key, p in (("summary", os.path.join(out, "summary.json")), ("json", json_path)):
    if p:
      os.makedirs(os.path.dirname(os.path.abspath(p)), exist_ok=True)
      tmp = p + ".tmp"
      with open(tmp, "w", encoding="utf-8") as f:
        json.dump(summary, f, indent=2)
      os.replace(tmp, p)
      paths[key] = p
  return paths
