"""The msmem command line.

msmem run runs closed-loop MS-MEM episodes on the CPU path (C MuJoCo shelf, ray-cast camera, the learned σ_o
where a checkpoint ships for the preset (else the geometric one) with geometric σ_p / σ_g, UPS pushes, UGS
grasps from the geometric proposer, one jitted MMAS decide per step),
prints a per-step progress bar, a per-step table (the action of every step: view index, push or grasp, with the
executed push segment or grasp pose, and a count of views, pushes and grasps) and a final metrics table, and writes
summary.json, steps.jsonl and PNG figures (belief slices and top-down semantics before/after with the executed
pushes and grasps drawn on them, metric-vs-step curves with the action of every step) to --out, with the first
scene's final belief (belief.npz, msmem_jax.io.load_belief) and whole episode (episode.npz,
msmem_jax.eval.episode_io.load_episode).
msmem map fuses a folder of recorded RGB-D frames (docs/recorded_frames.md) into a belief and writes it
(belief.npz), its figure and map.json (msmem_jax.eval.recorded).
msmem generate grasps runs the FE-vMF training-data job; msmem generate maps the σ_o (observation model) one;
msmem generate actions the σ_p / σ_g (push and grasp update) one.
msmem evaluate is the group of evaluations: msmem evaluate mapping scores the belief a σ_o builds from views alone
(IoU, calibration) on seeded scenes (msmem_jax.eval.mapping); msmem evaluate grasps executes a grasp proposer's best
grasps on seeded scenes (msmem_jax.eval.grasps). msmem train observation trains σ_o on the maps data
(msmem_jax.train.observation).

Only the standard library is imported at module level: argument parsing (and --help) never loads JAX,
MuJoCo or the rest of msmem_jax; the command functions import them.

Errors (msmem_jax._cli_errors): a command the user's input or paths make fail ends with one line on stderr,
``msmem <command>: error: <why>``, and no traceback. Exit status 2: unusable input (argparse's usage errors, a
refused option value, path, dataset or run, a ValueError from the library); 1: another failure (an OSError while
working, e.g. a full disk; another process writing the dataset); 130: interrupted. The commands check the
folders and files they will write (--out, --json, --bench-out) before the long work starts. Set MSMEM_DEBUG=1 to
get the traceback instead of the line (other errors, i.e. bugs, always show it).

Logging: ``--log-level {debug,info,warning,error}`` (default warning; before or after the command) shows the
library's log records of that level and above on stderr (`configure_logging`); the tables and summaries the
commands print are their output, not log records.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time

from msmem_jax import _cli_errors as errors
from msmem_jax._cli_errors import UsageError  # also msmem_jax.cli.UsageError, as before


def _configure_jax(cache_dir: str | None):
  import jax

  if cache_dir:
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


#: The --log-level choices and the format of a log line on stderr.
LOG_LEVELS = ("debug", "info", "warning", "error")
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def configure_logging(level: str = "warning") -> None:
  """Show the log records of msmem_jax (``logging.getLogger("msmem_jax.…")``) from ``level`` up on stderr, one
  line each (`LOG_FORMAT`); other libraries' records from WARNING up. A root logger that already has handlers
  keeps them (`logging.basicConfig` adds one only to a bare root)."""
  import logging

  value = getattr(logging, level.upper())
  logging.basicConfig(level=max(value, logging.WARNING), format=LOG_FORMAT, datefmt="%H:%M:%S")
  # warning, the default, is what the package logger inherits from the root: leave it unset there
  logging.getLogger("msmem_jax").setLevel(logging.NOTSET if value == logging.WARNING else value)


def _log_level(argv: list[str]) -> tuple[str, list[str]]:
  """``(level, the other arguments)``: --log-level is taken from anywhere on the command line, so it also
  reaches the commands that parse their own arguments (msmem generate grasps|maps)."""
  pre = argparse.ArgumentParser(prog="msmem", add_help=False, allow_abbrev=False)
  pre.add_argument("--log-level", choices=LOG_LEVELS, default="warning")
  known, rest = pre.parse_known_args(argv)
  return known.log_level, rest


METRICS = (("occupancy_miou", "occ mIoU"), ("occupancy_iou_occupied", "occ IoU(occ)"), ("semantic_miou", "sem mIoU"),
           ("displacement", "disp (m)"), ("drops", "drops"), ("removed", "grasped"))


def action_label(step) -> str:
  """A `StepLog`'s action for the per-step table: ``view <index>``, ``push`` or ``grasp`` (``failed`` if so)."""
  if step.action == "view":
    return f"view {step.index}"
  return step.action + ("" if step.success else " (failed)")


def action_detail(step) -> str:
  """The executed push segment or grasp pose of a `StepLog` (empty for views and logs without geometry)."""
  if step.action == "push" and getattr(step, "push_start", None) is not None:
    (x0, y0), (x1, y1) = step.push_start[:2], step.push_end[:2]
    return f"({x0:.3f}, {y0:.3f}) -> ({x1:.3f}, {y1:.3f}) m"
  if step.action == "grasp" and getattr(step, "grasp_center", None) is not None:
    x, y, z = step.grasp_center[:3]
    return f"at ({x:.3f}, {y:.3f}, {z:.3f}) m, width {100 * float(step.grasp_width or 0.0):.1f} cm"
  return ""


def action_counts(steps) -> str:
  """The summary line of a list of `StepLog` records: how many views, pushes and grasps (and grasps that held)."""
  from msmem_jax.eval.figures import action_count_text  # matplotlib stays lazy: figures imports it per figure

  grasps = [s for s in steps if s.action == "grasp"]
  ok = sum(1 for s in grasps if s.success)
  return f"{len(steps)} actions: {action_count_text(steps)}" + (f" ({ok} succeeded)" if grasps else "")


def _cell(v) -> str:
  return f"{v:>12d}" if isinstance(v, int) and not isinstance(v, bool) else f"{float(v):>12.3f}"


def step_table(result) -> str:
  """The per-step table of one `EpisodeResult`: step, action, decision value, metrics, the push / grasp
  geometry, and a summary line counting views, pushes and grasps (step 0, the initial view, not counted)."""
  head = (f"{'step':>4}  {'action':<16} {'value':>8} " + " ".join(f"{h:>12}" for _, h in METRICS) + "  executed")
  lines = [head]
  for s in result.steps:
    lines.append(f"{s.step:>4}  {action_label(s):<16} {s.value:>8.3f} "
                 + " ".join(_cell(getattr(s, k)) for k, _ in METRICS) + f"  {action_detail(s)}".rstrip())
  lines.append(f"{result.policy}: " + action_counts(result.steps[1:]) + " (after the initial view)")
  return "\n".join(lines)


def run_episodes(policy: str = "ms-mem", scenes: int = 1, steps: int = 12, seed: int = 0, preset: str = "small",
                 out: str | None = "runs/msmem", quiet: bool = False, hard: bool = False, predictor: str | None = None,
                 checkpoint: str | None = None, proposer: str | None = None,
                 proposer_checkpoint: str | None = None) -> dict:
  """Run ``scenes`` seeded episodes of ``policy``; returns the summary dict (also ``out/summary.json``). ``out`` also
  gets the step log, the figures, and the first scene's final belief (``belief.npz``, `msmem_jax.io.save_belief`)
  and episode (``episode.npz``, `msmem_jax.eval.episode_io.save_episode`).

  ``predictor``: ``"learned"`` (the σ_o of ``checkpoint``, default the one shipped for the preset's grid) or
  ``"geometric"``; None: learned where a checkpoint ships for the grid, else geometric
  (`msmem_jax.eval.predictors.default_predictor`). ``proposer``: ``"fevmf"`` (the FE-vMF of
  ``proposer_checkpoint``, default the one shipped for the grid) or ``"geometric"``; None: FE-vMF where one ships
  for the grid, else geometric (`msmem_jax.eval.predictors.default_proposer`).
  """
  import jax
  import numpy as np

  from msmem_jax import configs
  from msmem_jax.eval import figures
  from msmem_jax.eval import predictors as P
  from msmem_jax.eval.episode_io import save_episode
  from msmem_jax.eval.episodes import run_episode
  from msmem_jax.io import save_belief
  from msmem_jax.sim.library import default_library

  chosen = configs.get(preset, scene=dict(hard=hard))
  if predictor is None:
    predictor = "learned" if checkpoint is not None else P.default_predictor(chosen.episode.grid)
  if proposer is None:
    proposer = "fevmf" if proposer_checkpoint is not None else P.default_proposer(chosen.episode.grid)
  try:
    config, params, record = P.with_predictor(chosen.episode, predictor, checkpoint)
    config, proposer_params, proposer_record = P.with_proposer(config, proposer, proposer_checkpoint)
  except (P.CheckpointMissing, ValueError) as e:
    raise UsageError(str(e)) from None
  scene_cfg = chosen.scene
  if not quiet:
    where = "" if record is None else f" ({record['resolved']})"
    grasp_where = "" if proposer_record is None else f" ({proposer_record['resolved']})"
    updates = {s: (f"learned ({(record or {})[s]['resolved']})" if (record or {}).get(s) else "geometric")
               for s in ("push", "grasp")}
    print(f"sigma_o: {predictor}{where}; sigma_p: {updates['push']}; sigma_g: {updates['grasp']}; grasp proposer: "
          f"{proposer}{grasp_where}")
    tau_from = (record or {}).get("tau_u_source")
    tau_note = "" if tau_from in (None, "config") else " (given)" if tau_from == "given" else f" ({tau_from})"
    grasp_on = ("the belief" if config.grasp_geometry is None else "a geometric grasp belief"
                + (f" ({config.grasp_grid.voxel_size * 100:g} cm grid)" if config.has_own_grasp_grid else ""))
    print(f"planner: tau_u {config.decide.doig.tau_u:g}{tau_note}; IG memory {'on' if config.decide.ig_memory else 'off'}; "
          f"grasps planned on {grasp_on}")
  results, rows = [], []
  t0 = time.time()
  if out:
    figures.ensure_dir(out)
    log_path = os.path.join(out, "steps.jsonl")
    open(log_path, "w").close()
  for i in range(scenes):
    def emit(rec, i=i):
      if out:
        with open(log_path, "a") as f:
          f.write(json.dumps(dict(scene=i, policy=policy, **rec._asdict())) + "\n")

    r = run_episode(jax.random.key(seed + i), scene_cfg, policy, steps, config, progress=not quiet, callback=emit,
                    predictor_params=params, proposer_params=proposer_params)
    results.append(r)
    rows.append(r.final._asdict())
  elapsed = time.time() - t0
  actions = [s.action for r in results for s in r.steps[1:]]
  summary = dict(policy=policy, preset=preset, scenes=scenes, steps=steps, seed=seed, predictor=predictor,
                 checkpoint=record, proposer=proposer, proposer_checkpoint=proposer_record, seconds=elapsed,
                 backend=jax.default_backend(), actions={a: actions.count(a) for a in ("view", "push", "grasp")},
                 final={k: dict(mean=float(np.mean([r[k] for r in rows])), std=float(np.std([r[k] for r in rows])))
                        for k, _ in METRICS},
                 decide_compiles=[r.compiles for r in results])
  if not quiet:
    for i, r in enumerate(results):
      print(f"\nscene {i} (seed {seed + i}):\n" + step_table(r))
    print(f"\n{'scene':>5} " + " ".join(f"{h:>12}" for _, h in METRICS) + "   actions (view/push/grasp)")
    for i, (r, row) in enumerate(zip(results, rows)):
      acts = [s.action for s in r.steps[1:]]
      print(f"{i:>5} " + " ".join(f"{row[k]:>12.3f}" for k, _ in METRICS)
            + f"   {acts.count('view')}/{acts.count('push')}/{acts.count('grasp')}")
    if scenes > 1:
      print(f"{'mean':>5} " + " ".join(f"{summary['final'][k]['mean']:>12.3f}" for k, _ in METRICS))
    print(f"\n{policy}: {scenes} episode(s) × {steps} steps in {elapsed:.1f} s on {jax.default_backend()} "
          f"(occupancy mIoU: 2-class mean of free and occupied IoU; unresolved voxels count as occupied)")
  if out:
    with open(os.path.join(out, "summary.json"), "w") as f:
      json.dump(summary, f, indent=2)
    figures.belief_figure(os.path.join(out, "belief.png"), results[0], config.grid, default_library().names)
    figures.curves_figure(os.path.join(out, "curves.png"), {policy: results}, f"{policy}, {scenes} scene(s)")
    meta = dict({k: summary[k] for k in ("policy", "preset", "steps", "seed", "predictor", "proposer")},
                source="msmem run")
    save_belief(os.path.join(out, "belief.npz"), results[0].belief, config.grid, default_library().names, meta)
    save_episode(os.path.join(out, "episode.npz"), results[0])
    if not quiet:
      print(f"wrote {out}/summary.json, steps.jsonl, belief.png, curves.png, belief.npz and episode.npz (scene 0; load "
            f"them with msmem_jax.io.load_belief and msmem_jax.eval.load_episode)")
  return summary


def _parser() -> argparse.ArgumentParser:
  """The msmem argument parser (standard library only: building it and --help import nothing heavy)."""
  fmt = argparse.RawDescriptionHelpFormatter
  parser = argparse.ArgumentParser(
      prog="msmem", formatter_class=fmt,
      description="Multi-skill manipulation-enhanced mapping (MS-MEM) in JAX: closed-loop episodes and data jobs.",
      epilog="examples:\n"
             "  msmem run                                   # one MS-MEM episode, small preset, CPU\n"
             "  msmem run --policy push-only --scenes 5 --steps 40\n"
             "  msmem generate grasps --out data/grasps     # FE-vMF training data (see its --help)\n"
             "  msmem generate maps --out data/maps         # sigma_o training data: views + ground truth\n"
             "  msmem generate actions --skill push --out data/actions_push   # sigma_p / sigma_g training data\n"
             "  msmem evaluate mapping --json runs/eval/geometric.json   # view-only mapping metrics (see its --help)\n"
             "  msmem evaluate grasps --json runs/eval/grasps.json   # grasp proposer: success of its best grasps\n"
             "  msmem evaluate table1 --json runs/t1/table1.json --out runs/t1   # Table I: policies x scenes\n"
             "  msmem train observation --data data/maps --out runs/sigma_o   # train sigma_o (see its --help)\n"
             "  msmem map --frames assets/frames_example     # recorded RGB-D frames -> a belief (see its --help)\n\n"
             + errors.HELP_EPILOG)
  parser.add_argument("--log-level", choices=LOG_LEVELS, default="warning",
                      help="show the library's log messages of this level and above on stderr; may also follow "
                           "the command (default: %(default)s)")
  sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
  r = sub.add_parser("run", help="run MS-MEM episodes on embedded defaults (small preset, CPU)", formatter_class=fmt,
                     description="Run seeded closed-loop episodes; print each step's action (view / push / grasp)\n"
                                 "and metrics, and the final metrics; write summary.json, steps.jsonl, belief.png\n"
                                 "and curves.png to --out, with the first scene's final belief (belief.npz) and\n"
                                 "episode (episode.npz).",
                     epilog="--out is created and checked for writing before JAX loads.\n\n" + errors.HELP_EPILOG)
  r.add_argument("--policy", default="ms-mem", choices=("ms-mem", "push-only", "grasp-only", "no-cdc"),
                 help="planner policy; push-only is MEM (default: %(default)s)")
  r.add_argument("--scenes", type=int, default=1,
                 help="number of seeded scenes, one episode each (default: %(default)s)")
  r.add_argument("--steps", type=int, default=12, help="actions per episode; MEM uses 40 (default: %(default)s)")
  r.add_argument("--seed", type=int, default=0, help="scene i uses key seed + i (default: %(default)s)")
  r.add_argument("--preset", default="small", choices=("small", "paper", "tiny"),
                 help="small: 1 cm grid (CPU); paper: 5 mm (GPU); tiny: 2 cm, seconds-scale smoke run "
                      "(default: %(default)s)")
  r.add_argument("--hard", action="store_true", help="tall objects in front (SceneConfig.hard)")
  r.add_argument("--predictor", choices=("learned", "geometric"), default=None,
                 help="sigma_o: the learned observation CNABU or the geometric ray-casting update (sigma_p and "
                      "sigma_g are geometric either way) (default: learned where a checkpoint ships for the "
                      "preset's grid, i.e. small; else geometric)")
  r.add_argument("--checkpoint", default=None, metavar="DIR",
                 help="learned sigma_o checkpoint: a step folder or a training run's folder (default: the one "
                      "shipped for the preset's grid)")
  r.add_argument("--proposer", choices=("fevmf", "geometric"), default=None,
                 help="UGS grasp proposer: the FE-vMF network or the geometric antipodal baseline (default: fevmf "
                      "where a checkpoint ships for the preset's grid, else geometric)")
  r.add_argument("--proposer-checkpoint", default=None, metavar="DIR",
                 help="FE-vMF checkpoint folder (default: the one shipped for the preset's grid)")
  r.add_argument("--out", default="runs/msmem",
                 help="output folder for summary, step log and figures; '' writes nothing (default: %(default)s)")
  r.add_argument("--cache", default=os.path.expanduser("~/.cache/msmem_jax/jax"),
                 help="JAX compilation cache folder; '' for none (default: %(default)s)")
  r.add_argument("--quiet", action="store_true", help="no progress bar or tables")
  r.set_defaults(handler=_run, subparser=r)
  g = sub.add_parser("generate", help="data-generation jobs (sharded, atomic, resumable)", formatter_class=fmt,
                     description="Data-generation jobs. Options of a job: msmem generate grasps --help, "
                                 "msmem generate maps --help, msmem generate actions --help")
  g.add_argument("dataset", choices=("grasps", "maps", "actions"),
                 help="grasps: the FE-vMF training data (MS-MEM App. C); maps: the sigma_o training data (view "
                      "sequences with ground truth, MEM); actions: the sigma_p / sigma_g training data (executed "
                      "pushes or grasps on partial maps, ground truth before and after)")
  g.add_argument("job_args", nargs=argparse.REMAINDER, help="job options (msmem generate grasps|maps|actions --help)")
  g.set_defaults(handler=_generate, subparser=g)
  _evaluate_parser(sub, fmt)
  _train_parser(sub, fmt)
  _map_parser(sub, fmt)
  return parser


# ------------------------------------------------------------------------------------ msmem evaluate
#: The policies of `msmem_jax.eval.episodes.POLICIES` in Table I's order (listed here: parsing loads no JAX).
TABLE1_POLICIES = ("grasp-only", "push-only", "no-cdc", "ms-mem")


def _evaluate_parser(sub, fmt) -> None:
  """``msmem evaluate EVALUATION``: one subparser per evaluation; each sets ``handler(args, argv) -> status``."""
  e = sub.add_parser("evaluate", help="evaluations on seeded scenes (msmem evaluate mapping|grasps|predictors|table1|"
                     "certainty --help)",
                     formatter_class=fmt, description="Evaluations on seeded evaluation scenes (seeds below 1000; "
                     "training data use seeds >= 1000).\nOptions of one: msmem evaluate mapping --help, msmem evaluate "
                     "grasps --help, msmem evaluate predictors --help, msmem evaluate table1 --help")
  evaluations = e.add_subparsers(dest="evaluation", required=True, metavar="EVALUATION")
  m = evaluations.add_parser(
      "mapping", formatter_class=fmt, help="view-only mapping with one sigma_o: IoU and calibration of the belief",
      description="View-only mapping: per seeded scene (seed + i), the agent starts from the prior and fuses V\n"
                  "distinct pool views with the chosen sigma_o (agent.update, the episodes' code path); the final\n"
                  "belief is scored against the ground truth: occupancy mIoU and occupied IoU (unresolved voxels\n"
                  "count as occupied), semantic mIoU (top-down), 10-bin ECE of the Beta occupancy and of the\n"
                  "Dirichlet classes over the whole grid. The views are a function of the scene's seed only, so\n"
                  "both predictors see the same ones. Writes the JSON and, beside it (--out), <stem>_reliability.png\n"
                  "and <stem>_belief.png. Rules: msmem_jax.eval.mapping.",
      epilog="examples:\n"
             "  msmem evaluate mapping --preset tiny --scenes 2 --views 3 --json /tmp/eval/geometric.json\n"
             "  msmem evaluate mapping --predictor learned --checkpoint runs/sigma_o --json runs/eval/learned.json\n\n"
             + errors.HELP_EPILOG)
  m.add_argument("--predictor", choices=("geometric", "learned"), default="geometric",
                 help="sigma_o: the geometric ray-casting update or the learned observation CNABU "
                      "(default: %(default)s)")
  m.add_argument("--preset", choices=("tiny", "small", "paper"), default="small",
                 help="grid, scenes, camera and strides of msmem_jax.configs (default: %(default)s)")
  m.add_argument("--scenes", type=int, default=10, help="number of scenes (default: %(default)s)")
  m.add_argument("--seed", type=int, default=0,
                 help="scene i has seed seed + i; keep seed + scenes <= 1000 (default: %(default)s)")
  m.add_argument("--views", type=int, default=10, help="distinct views fused per scene (default: %(default)s)")
  m.add_argument("--json", required=True, metavar="PATH", help="the report's JSON file (required)")
  m.add_argument("--checkpoint", default=None, metavar="DIR",
                 help="learned sigma_o checkpoint: a step folder or a training run's folder (default: the one "
                      "shipped with the package, through LearnedPredictor.load)")
  m.add_argument("--out", default=None, metavar="DIR", help="folder of the figures (default: the JSON's folder)")
  m.add_argument("--cache", default=os.path.expanduser("~/.cache/msmem_jax/jax"),
                 help="JAX compilation cache folder; '' for none (default: %(default)s)")
  m.add_argument("--quiet", action="store_true", help="no progress bar")
  m.set_defaults(handler=_evaluate_mapping, subparser=m)
  _evaluate_grasps_parser(evaluations, fmt)
  _evaluate_predictors_parser(evaluations, fmt)
  c = evaluations.add_parser(
      "certainty", formatter_class=fmt, help="calibrate tau_u (Eq. 5): when a sigma_o's top-down cell is certain",
      description="Calibrates tau_u, the Dirichlet uncertainty K / sum eta below which DOIG's collateral-disturbance\n"
                  "term (Eq. 5) counts a cell as certain. Maps seeded scenes from views alone (as msmem evaluate\n"
                  "mapping), pools every top-down cell after each of --views views, and picks the largest tau whose\n"
                  "certain cells carry the true class at least --precision of the time. Writes the report (JSON)\n"
                  "and a figure of precision and coverage against tau. Saved as certainty.json in a learned\n"
                  "sigma_o's checkpoint folder, it is the tau_u the planner uses with that checkpoint (msmem run,\n"
                  "msmem evaluate table1). Rules: msmem_jax.eval.certainty.",
      epilog="examples:\n"
             "  msmem evaluate certainty --scenes 10 --seed 300 --json runs/sigma_o/certainty.json\n"
             "  msmem evaluate certainty --predictor geometric --preset tiny --scenes 2 --views 3 --json /tmp/c.json\n\n"
             + errors.HELP_EPILOG)
  c.add_argument("--predictor", choices=("geometric", "learned"), default="learned",
                 help="sigma_o to calibrate (default: %(default)s)")
  c.add_argument("--preset", choices=("tiny", "small", "paper"), default="small",
                 help="grid, scenes and camera of msmem_jax.configs (default: %(default)s)")
  c.add_argument("--scenes", type=int, default=10, help="number of scenes (default: %(default)s)")
  c.add_argument("--seed", type=int, default=300,
                 help="scene i has seed seed + i (default: %(default)s, development scenes)")
  c.add_argument("--views", default="5,10,20",
                 help="comma-separated view counts after which the map is scored, pooled (default: %(default)s)")
  c.add_argument("--precision", type=float, default=0.9,
                 help="fraction of certain cells that must carry the true class (default: %(default)s)")
  c.add_argument("--checkpoint", default=None, metavar="DIR",
                 help="learned sigma_o checkpoint folder (default: the one shipped for the preset's grid)")
  c.add_argument("--json", required=True, metavar="PATH", help="the report's JSON file (required)")
  c.add_argument("--cache", default=os.path.expanduser("~/.cache/msmem_jax/jax"),
                 help="JAX compilation cache folder; '' for none (default: %(default)s)")
  c.add_argument("--quiet", action="store_true", help="no progress bar")
  c.set_defaults(handler=_evaluate_certainty, subparser=c)
  t = evaluations.add_parser(
      "table1", formatter_class=fmt, help="Table I: closed-loop episodes of the policies on the same seeded scenes",
      description="Table I of MS-MEM: every policy runs one closed-loop episode on each of N seeded scenes (scene i\n"
                  "has seed seed + i, the same scenes for every policy; scenes of one policy run in lockstep\n"
                  "batches). At the last step: occupancy mIoU, occupied IoU, semantic mIoU, displacement, drops,\n"
                  "grasped and moved objects, mean +- std over the scenes, the paired differences ms-mem - policy,\n"
                  "and the action counts. Writes the JSON (--json), and table1.md, summary.json, curves.png and\n"
                  "episodes.jsonl (one line per finished episode; --resume continues from it) to --out. Rules:\n"
                  "msmem_jax.eval.table1. With --predictor learned (the default where checkpoints ship for the grid) the\n"
                  "sigma_o, sigma_p and sigma_g are the shipped CNABUs and the planner keeps its IG memory\n"
                  "(msmem_jax.info_gain); a GPU machine runs the small-preset table in minutes\n"
                  "(experiments/table1_gpu.sh).",
      epilog="examples:\n"
             "  msmem evaluate table1 --preset tiny --scenes 2 --steps 3 --json /tmp/t1.json --out /tmp/t1\n"
             "  msmem evaluate table1 --preset small --scenes 50 --steps 40 --json runs/t1/table1.json "
             "--out runs/t1 --resume\n\n" + errors.HELP_EPILOG)
  t.add_argument("--preset", choices=("tiny", "small", "paper"), default="small",
                 help="grid, robot, candidates and strides of msmem_jax.configs (default: %(default)s)")
  t.add_argument("--scenes", type=int, default=50, help="scenes per policy (default: %(default)s)")
  t.add_argument("--steps", type=int, default=40, help="actions after the first view (MEM: 40) (default: %(default)s)")
  t.add_argument("--seed", type=int, default=0,
                 help="scene i has seed seed + i; keep seed + scenes <= 1000 (default: %(default)s)")
  t.add_argument("--policies", default=",".join(TABLE1_POLICIES),
                 help="comma-separated policy names (default: %(default)s)")
  t.add_argument("--scene", choices=("dense", "preset"), default="dense",
                 help="dense: SceneConfig(), the paper's packed shelf; preset: the preset's own scenes (tiny: <= 8 "
                      "objects) (default: %(default)s)")
  t.add_argument("--predictor", choices=("learned", "geometric"), default=None,
                 help="sigma_o (default: learned where a checkpoint ships for the preset's grid, else geometric)")
  t.add_argument("--checkpoint", default=None, metavar="DIR",
                 help="learned sigma_o checkpoint folder (default: the one shipped for the preset's grid)")
  t.add_argument("--proposer", choices=("geometric", "fevmf"), default=None,
                 help="UGS grasp proposer (default: fevmf where an FE-vMF checkpoint ships for the preset's grid, "
                      "else geometric)")
  t.add_argument("--proposer-checkpoint", default=None, metavar="DIR",
                 help="FE-vMF checkpoint folder (default: the one shipped for the preset's grid)")
  t.add_argument("--tau-u", type=float, default=None, metavar="TAU",
                 help="tau_u of Eq. 5, the Dirichlet uncertainty K / sum eta below which a cell is certain (default: "
                      "the value calibrated for the learned sigma_o's checkpoint, its certainty.json, else MEM's 0.5; "
                      "msmem evaluate certainty)")
  t.add_argument("--batch", type=int, default=10, help="scenes per lockstep batch (default: %(default)s)")
  t.add_argument("--json", required=True, metavar="PATH", help="the table's JSON summary (required)")
  t.add_argument("--out", required=True, metavar="DIR", help="folder of table1.md, curves.png, episodes.jsonl "
                 "(required)")
  t.add_argument("--resume", action="store_true", help="keep the episodes already in --out/episodes.jsonl")
  t.add_argument("--cache", default=os.path.expanduser("~/.cache/msmem_jax/jax"),
                 help="JAX compilation cache folder; '' for none (default: %(default)s)")
  t.add_argument("--quiet", action="store_true", help="no progress bar")
  t.set_defaults(handler=_evaluate_table1, subparser=t)


def _check_proposer_args(args) -> None:
  """The ``--proposer`` / ``--proposer-checkpoint`` refusals made before JAX loads."""
  if args.proposer_checkpoint is not None and args.proposer == "geometric":
    args.subparser.error("--proposer-checkpoint applies to --proposer fevmf only")
  if args.proposer_checkpoint is not None and not os.path.exists(args.proposer_checkpoint):
    raise UsageError(f"no checkpoint at --proposer-checkpoint {args.proposer_checkpoint}; train one with `msmem "
                     f"train fevmf ...`")


def _evaluate_table1(args, argv) -> int:
  """``msmem evaluate table1``: run `msmem_jax.eval.table1.run_table1`, write the outputs, print the table."""
  if args.scenes < 1 or args.steps < 1 or args.batch < 1 or args.seed < 0:
    args.subparser.error("--scenes, --steps and --batch must be positive and --seed non-negative")
  if args.tau_u is not None and not 0.0 < args.tau_u <= 1.0:
    args.subparser.error(f"--tau-u must be in (0, 1], got {args.tau_u}")
  policies = [p for p in args.policies.split(",") if p]
  bad = [p for p in policies if p not in TABLE1_POLICIES]
  if bad or not policies:
    raise UsageError(f"--policies: unknown {bad or policies}; choose from {', '.join(TABLE1_POLICIES)}")
  if args.checkpoint is not None and args.predictor == "geometric":
    args.subparser.error("--checkpoint applies to --predictor learned only")
  if args.checkpoint is not None and not os.path.exists(args.checkpoint):
    raise UsageError(f"no checkpoint at {args.checkpoint}; train one with `msmem train observation ...`")
  _check_proposer_args(args)
  episodes_path = os.path.join(args.out, "episodes.jsonl")
  if os.path.exists(episodes_path) and os.path.getsize(episodes_path) and not args.resume:
    raise UsageError(f"--out {args.out} already holds episodes ({episodes_path}); pass --resume to continue "
                     "them, or choose another --out (or delete it to start over)")
  errors.writable_file(args.json, "--json")
  errors.writable_dir(args.out, "--out")
  _configure_jax(args.cache)
  import jax

  from msmem_jax import configs
  from msmem_jax.eval import predictors as P
  from msmem_jax.eval import table1 as T

  preset = configs.get(args.preset)
  scene_config = configs.get("small").scene if args.scene == "dense" else preset.scene
  predictor = args.predictor or ("learned" if args.checkpoint else P.default_predictor(preset.grid))
  proposer = args.proposer or ("fevmf" if args.proposer_checkpoint else P.default_proposer(preset.grid))
  try:
    config, params, record = P.with_predictor(preset.episode, predictor, args.checkpoint, tau_u=args.tau_u)
    config, proposer_params, proposer_record = P.with_proposer(config, proposer, args.proposer_checkpoint)
  except (P.CheckpointMissing, ValueError) as e:
    raise UsageError(str(e)) from None
  own = config.grasp_geometry is not None and config.has_own_grasp_grid
  spec = T.Table1Spec(args.preset, args.steps, args.seed, predictor, proposer, args.scene, config.decide.doig.tau_u,
                      config.grasp_geometry is not None, float(config.grasp_grid.voxel_size) if own else None)
  t0 = time.time()
  results = T.run_table1(policies, args.scenes, spec, config, scene_config, args.out, args.resume, not args.quiet,
                         params, proposer_params, batch=args.batch)
  command = shlex.join(["msmem"] + argv)
  summary = T.summarize(results, spec, command=command, checkpoint=record, backend=jax.default_backend(),
                        devices=jax.device_count(), seconds=time.time() - t0, proposer_checkpoint=proposer_record)
  paths = T.write_outputs(args.out, results, summary, command, json_path=args.json)
  print(T.markdown(summary, command))
  print(f"{len(policies)} policies x {args.scenes} scenes x {args.steps} steps in {time.time() - t0:.1f} s on "
        f"{jax.default_backend()} -> {paths['json']}, {paths['table']}")
  return 0


def _evaluate_grasps_parser(evaluations, fmt) -> None:
  """``msmem evaluate grasps``: the grasp-proposer evaluation (`msmem_jax.eval.grasps`)."""
  g = evaluations.add_parser(
      "grasps", formatter_class=fmt, help="a grasp proposer's best grasps executed in C MuJoCo: success, coverage",
      description="Grasp-proposer evaluation: per seeded scene (seed + i, settled as in msmem evaluate mapping),\n"
                  "the agent fuses V views (V drawn in --views-range from the scene's seed) with the preset's\n"
                  "geometric sigma_o, runs one UGS step (agent.propose) with the chosen proposer, ranks the\n"
                  "executable candidates by E[q] and executes the best --top of them in C MuJoCo, each from the\n"
                  "same settled start state. A grasp succeeds when it lifts its object out of the shelf and no\n"
                  "other object leaves it. The JSON holds, per scene and as means: success_at_1, success_at_10\n"
                  "(the success rate of the executed grasps), executable, affordance_ece (10-bin ECE of E[q]\n"
                  "against success) and coverage (objects grasped / objects with a collision-free ground-truth\n"
                  "grasp), and every executed grasp. Rules: msmem_jax.eval.grasps.",
      epilog="examples:\n"
             "  msmem evaluate grasps --preset tiny --scenes 2 --capacity 16 --json /tmp/eval/grasps.json\n"
             "  msmem evaluate grasps --proposer fevmf --checkpoint runs/fevmf --json runs/eval/fevmf.json\n\n"
             + errors.HELP_EPILOG)
  g.add_argument("--proposer", choices=("geometric", "fevmf"), default="geometric",
                 help="the UGS grasp proposer: the geometric antipodal one or a trained FE-vMF (default: %(default)s)")
  g.add_argument("--preset", choices=("tiny", "small", "paper"), default="small",
                 help="grid, scenes, camera, UGS and robot of msmem_jax.configs (default: %(default)s)")
  g.add_argument("--scenes", type=int, default=10, help="number of scenes (default: %(default)s)")
  g.add_argument("--seed", type=int, default=0,
                 help="scene i has seed seed + i; keep seed + scenes <= 1000 (default: %(default)s)")
  g.add_argument("--views-range", type=int, nargs=2, default=(3, 10), metavar=("LO", "HI"),
                 help="views per scene, drawn uniformly in [LO, HI] from the scene's seed (default: 3 10)")
  g.add_argument("--belief", choices=("geometric", "learned"), default="geometric",
                 help="sigma_o that builds the belief the proposer and the executability check see: the preset's "
                      "geometric rule or the learned observation CNABU shipped for the grid, as in the learned "
                      "system's episodes (default: %(default)s)")
  g.add_argument("--top", type=int, default=10, help="best executable grasps executed per scene (default: %(default)s)")
  g.add_argument("--capacity", type=int, default=None, metavar="N",
                 help="grasp candidates of the UGS step (the fused buffer's capacity) (default: the preset's "
                      "grasp_capacity: tiny 4, small 16, paper 100)")
  g.add_argument("--json", required=True, metavar="PATH", help="the report's JSON file (required)")
  g.add_argument("--checkpoint", default=None, metavar="DIR",
                 help="FE-vMF checkpoint: a step folder or a training run's folder (default: the one shipped with "
                      "the package, msmem_jax/models/checkpoints/fevmf_small)")
  g.add_argument("--antipodal-cache", default=os.path.expanduser("~/.cache/msmem_jax/antipodal"), metavar="DIR",
                 help="cache of the antipodal grasp tables of the ground truth; '' for none (default: %(default)s)")
  g.add_argument("--cache", default=os.path.expanduser("~/.cache/msmem_jax/jax"),
                 help="JAX compilation cache folder; '' for none (default: %(default)s)")
  g.add_argument("--quiet", action="store_true", help="no progress bar")
  g.set_defaults(handler=_evaluate_grasps, subparser=g)


def _evaluate_grasps(args, argv) -> int:
  """``msmem evaluate grasps``: run `msmem_jax.eval.grasps.evaluate_grasps`, write the report, print one line."""
  lo, hi = args.views_range
  if args.scenes < 1 or args.top < 1 or args.seed < 0 or (args.capacity is not None and args.capacity < 1):
    args.subparser.error("--scenes, --top and --capacity must be positive and --seed non-negative")
  if not 1 <= lo <= hi:
    args.subparser.error("--views-range LO HI needs 1 <= LO <= HI")
  if args.checkpoint is not None and args.proposer != "fevmf":
    args.subparser.error("--checkpoint applies to --proposer fevmf only")
  if args.checkpoint is not None and not os.path.exists(args.checkpoint):  # before loading JAX
    raise UsageError(f"no FE-vMF checkpoint at {args.checkpoint}; train one with `msmem train fevmf ...`")
  errors.writable_file(args.json, "--json")
  if args.antipodal_cache:
    errors.writable_dir(args.antipodal_cache, "--antipodal-cache")
  _configure_jax(args.cache)
  import warnings

  from msmem_jax.eval import grasps

  try:
    with warnings.catch_warnings(record=True) as caught:
      warnings.simplefilter("always", UserWarning)
      report = grasps.evaluate_grasps(args.proposer, args.preset, args.scenes, args.seed, checkpoint=args.checkpoint,
                                      views_range=(lo, hi), top=args.top, capacity=args.capacity,
                                      antipodal_cache=args.antipodal_cache or None, progress=not args.quiet,
                                      command=shlex.join(["msmem"] + argv), belief=args.belief)
  except FileNotFoundError as e:  # no FE-vMF checkpoint: the message says how to train one
    raise UsageError(errors.message(e)) from None
  for w in caught:
    print(f"warning: {w.message}", file=sys.stderr)
  path = grasps.write_report(report, args.json)
  m = report["mean"]
  print(f"{report['proposer']} proposer on the {report['belief']} belief, {report['preset']}, {report['scenes']} "
        f"scene(s), top {report['top']}: "
        f"success@1 {_fmt(m['success_at_1'])}, success@10 {_fmt(m['success_at_10'])}, executable "
        f"{_fmt(m['executable'])}, affordance ECE {_fmt(m['affordance_ece'])}, coverage {_fmt(m['coverage'])}, "
        f"{report['no_executable']} scene(s) without an executable grasp ({report['seconds']:.1f} s) -> {path}")
  return 0


def _evaluate_predictors_parser(evaluations, fmt) -> None:
  """``msmem evaluate predictors``: the push / grasp update evaluation (`msmem_jax.eval.updates`)."""
  u = evaluations.add_parser(
      "predictors", formatter_class=fmt, help="sigma_p / sigma_g on held-out executed pushes or grasps: changed-voxel "
                                              "IoU, mIoU after",
      description="Push / grasp update evaluation: each held-out action (key(seed + i)) is built like an example of\n"
                  "msmem generate actions: a seeded dense scene, the agent's belief after 1-9 random views (the\n"
                  "shipped learned sigma_o of the grid), one of the agent's own valid candidates of --skill, executed\n"
                  "in C MuJoCo. The predictor gets the belief and the action and its prediction is scored against\n"
                  "the true map after the action: changed_iou (predicted vs true changed voxels, occupied <=> E > 0.5),\n"
                  "occupancy_miou_after, semantic_miou_after (and the 'nothing changes' scores of the belief before).\n"
                  "Grasps count only when they succeed (sigma_g applies only then). Rules: msmem_jax.eval.updates.",
      epilog="examples:\n"
             "  msmem evaluate predictors --skill push --predictor geometric --actions 20 --json runs/eval/push_geo.json\n"
             "  msmem evaluate predictors --skill grasp --predictor learned --checkpoint runs/sigma_g --json g.json\n\n"
             + errors.HELP_EPILOG)
  u.add_argument("--skill", choices=("push", "grasp"), required=True, help="which update: sigma_p or sigma_g")
  u.add_argument("--predictor", choices=("learned", "geometric"), default="learned",
                 help="the learned CNABU or the geometric rule (default: %(default)s)")
  u.add_argument("--preset", choices=("tiny", "small", "paper"), default="small",
                 help="grid, scenes, candidates and robot of msmem_jax.configs (default: %(default)s)")
  u.add_argument("--actions", type=int, default=20, help="held-out actions scored (default: %(default)s)")
  u.add_argument("--seed", type=int, default=600,
                 help="action i is drawn from key(seed + i); keep seed + draws below 1000 (default: %(default)s)")
  u.add_argument("--checkpoint", default=None, metavar="DIR",
                 help="the learned network's checkpoint: a step folder or a training run's folder (default: the one "
                      "shipped for the grid, msmem_jax/models/checkpoints/sigma_p_small or sigma_g_small)")
  u.add_argument("--json", required=True, metavar="PATH", help="the report's JSON file (required)")
  u.add_argument("--cache", default=os.path.expanduser("~/.cache/msmem_jax/jax"),
                 help="JAX compilation cache folder; '' for none (default: %(default)s)")
  u.add_argument("--quiet", action="store_true", help="no progress bar")
  u.set_defaults(handler=_evaluate_predictors, subparser=u)


def _evaluate_predictors(args, argv) -> int:
  """``msmem evaluate predictors``: run `msmem_jax.eval.updates.evaluate_updates`, write the report, print one line."""
  if args.actions < 1 or args.seed < 0:
    args.subparser.error("--actions must be positive and --seed non-negative")
  if args.checkpoint is not None and args.predictor != "learned":
    args.subparser.error("--checkpoint applies to --predictor learned only")
  if args.checkpoint is not None and not os.path.exists(args.checkpoint):  # before loading JAX
    raise UsageError(f"no checkpoint at {args.checkpoint}; train one with `msmem train {args.skill} ...`")
  errors.writable_file(args.json, "--json")
  _configure_jax(args.cache)
  from msmem_jax.eval import updates

  try:
    report = updates.evaluate_updates(args.skill, args.predictor, args.preset, args.actions, args.seed,
                                      checkpoint=args.checkpoint, progress=not args.quiet,
                                      command=shlex.join(["msmem"] + argv))
  except FileNotFoundError as e:  # no learned checkpoint: the message says how to train one
    raise UsageError(errors.message(e)) from None
  path = updates.write_report(report, args.json)
  m = report["mean"]
  print(f"{report['predictor']} sigma_{args.skill[0]}, {report['preset']}, {report['actions']} {args.skill}(s): "
        f"changed_iou {_fmt(m['changed_iou'])}, occupancy mIoU after {_fmt(m['occupancy_miou_after'])} (before "
        f"{_fmt(m['occupancy_miou_before'])}), semantic mIoU after {_fmt(m['semantic_miou_after'])} (before "
        f"{_fmt(m['semantic_miou_before'])}), {report['skipped']} failed grasp(s) skipped ({report['seconds']:.1f} s) "
        f"-> {path}")
  return 0


def _fmt(x) -> str:
  return "n/a" if x is None else f"{x:.3f}"


def _evaluate_mapping(args, argv) -> int:
  """``msmem evaluate mapping``: run `msmem_jax.eval.mapping.evaluate_mapping`, write the report, print one line."""
  if args.scenes < 1 or args.views < 1 or args.seed < 0:
    args.subparser.error("--scenes and --views must be positive and --seed non-negative")
  if args.checkpoint is not None and args.predictor != "learned":
    args.subparser.error("--checkpoint applies to --predictor learned only")
  if args.checkpoint is not None and not os.path.exists(args.checkpoint):  # before loading JAX
    raise UsageError(f"no checkpoint at {args.checkpoint}; train one with `msmem train observation ...`")
  errors.writable_file(args.json, "--json")  # before the work, like the rest of this block
  if args.out is not None:
    errors.writable_dir(args.out, "--out")
  _configure_jax(args.cache)
  import warnings

  from msmem_jax.eval import mapping

  try:
    with warnings.catch_warnings(record=True) as caught:
      warnings.simplefilter("always", UserWarning)
      report = mapping.evaluate_mapping(args.predictor, args.preset, args.scenes, args.seed, args.views,
                                        args.checkpoint, progress=not args.quiet, command=shlex.join(["msmem"] + argv))
  except mapping.CheckpointMissing as e:
    raise UsageError(str(e)) from None
  for w in caught:
    print(f"warning: {w.message}", file=sys.stderr)
  paths = mapping.write_report(report, args.json, args.out)
  m = report["mean"]
  print(f"{report['predictor']} sigma_o, {report['preset']}, {report['scenes']} scene(s) x {report['views']} views: "
        f"occupancy mIoU {_fmt(m['occupancy_miou'])}, IoU(occupied) {_fmt(m['occupancy_iou_occupied'])}, semantic "
        f"mIoU {_fmt(m['semantic_miou'])}, ECE occupancy {_fmt(m['occupancy_ece'])} / semantic "
        f"{_fmt(m['semantic_ece'])} ({report['seconds']:.1f} s) -> {paths['json']}")
  return 0


def _evaluate_certainty(args, argv) -> int:
  """``msmem evaluate certainty``: run `msmem_jax.eval.certainty.calibrate_tau_u`, write the report, print tau_u."""
  try:
    views = [int(v) for v in args.views.split(",") if v.strip()]
  except ValueError:
    views = []
  if not views or min(views) < 1:
    args.subparser.error(f"--views must be comma-separated positive view counts, got {args.views!r}")
  if args.scenes < 1 or args.seed < 0:
    args.subparser.error("--scenes must be positive and --seed non-negative")
  if not 0.0 < args.precision <= 1.0:
    args.subparser.error(f"--precision must be in (0, 1], got {args.precision}")
  if args.checkpoint is not None and args.predictor != "learned":
    args.subparser.error("--checkpoint applies to --predictor learned only")
  if args.checkpoint is not None and not os.path.exists(args.checkpoint):
    raise UsageError(f"no checkpoint at {args.checkpoint}; train one with `msmem train observation ...`")
  errors.writable_file(args.json, "--json")
  _configure_jax(args.cache)
  from msmem_jax.eval import certainty
  from msmem_jax.eval.predictors import CheckpointMissing

  try:
    report = certainty.calibrate_tau_u(args.predictor, args.preset, args.scenes, args.seed, views, args.precision,
                                       args.checkpoint, progress=not args.quiet,
                                       command=shlex.join(["msmem"] + argv))
  except (CheckpointMissing, ValueError) as e:
    raise UsageError(str(e)) from None
  paths = certainty.write_certainty(report, args.json)
  row = {r["tau"]: r for r in report["curve"]}.get(report["tau_u"])
  if report["tau_u"] is None:
    print(f"{report['predictor']} sigma_o, {report['preset']}: no tau reaches precision {args.precision} "
          f"({report['seconds']:.1f} s) -> {paths['json']}")
  else:
    print(f"{report['predictor']} sigma_o, {report['preset']}: tau_u = {report['tau_u']:.2f} (certain cells "
          f"{row['certain']:.0%} of the map, {row['precision']:.1%} right; {report['seconds']:.1f} s) -> "
          f"{paths['json']}")
  return 0


# ----------------------------------------------------------------------------------------- msmem map
MAP_FORMAT = """the frames folder (docs/recorded_frames.md; msmem_jax.io):
  intrinsics.json     {"fx": .., "fy": .., "cx": .., "cy": .., "width": .., "height": ..}  (pixels)
  poses.json          camera-to-world 4x4 per frame, OpenCV axes (x right, y down, z forward), metres:
                      {"<name>": [[r, r, r, x], [r, r, r, y], [r, r, r, z], [0, 0, 0, 1]], ...} or a list
                      in frame order; or poses.npy, float (N, 4, 4) in frame order
  depth/<name>.png    16-bit PNG, optical-axis depth in millimetres, 0 = no return
                      (or depth/<name>.npy: float metres, NaN / 0 / inf = no return)
  labels/<name>.png   optional: class ids, 8-bit or 16-bit PNG, 255 / 65535 = no label
                      (or labels/<name>.npy: integer ids, -1 = no label); 0 = background
  classes.json        optional: ["background", "<class 1>", ...]  (default: the simulator library's 15)
frames are the depth files in the sorted order of their names; every image is height x width."""


def _map_parser(sub, fmt) -> None:
  """``msmem map``: recorded RGB-D frames into a belief (`msmem_jax.eval.recorded.map_folder`)."""
  m = sub.add_parser(
      "map", formatter_class=fmt, help="fuse a folder of recorded RGB-D frames into a belief (msmem map --help)",
      description="Fuse a folder of recorded RGB-D frames (depth, optional class labels, camera poses) in order\n"
                  "into the uniform prior on the preset's grid with sigma_o, and write to --out: belief.npz (the\n"
                  "belief with its grid and class names; msmem_jax.io.load_belief), belief.png (E[occupancy] at\n"
                  "three heights, top-down classes, the cameras) and map.json (what was fused, how, counts).\n"
                  "Rules: msmem_jax.eval.recorded.\n\n" + MAP_FORMAT,
      epilog="examples:\n"
             "  msmem map --frames assets/frames_example                     # learned sigma_o, small preset\n"
             "  msmem map --frames assets/frames_example --out /tmp/map --preset tiny --predictor geometric\n\n"
             + errors.HELP_EPILOG)
  m.add_argument("--frames", metavar="DIR", required=True, help="the recorded-frames folder (required)")
  m.add_argument("--out", metavar="DIR", default="runs/map",
                 help="output folder for belief.npz, belief.png and map.json (default: %(default)s)")
  m.add_argument("--preset", choices=("tiny", "small", "paper"), default="small",
                 help="the grid (tiny 2 cm, small 1 cm, paper 5 mm), camera stride and geometric weights of "
                      "msmem_jax.configs (default: %(default)s)")
  m.add_argument("--stride", type=int, default=None, metavar="N",
                 help="use every N-th pixel (default: the stride whose rays have the angular spacing of the "
                      "preset's camera, round(obs_stride * fx / 432.97); 2 for a 320x240 recording on small)")
  m.add_argument("--predictor", choices=("learned", "geometric"), default=None,
                 help="sigma_o: the learned observation CNABU or the geometric ray-casting update (default: "
                      "learned where a checkpoint ships for the preset's grid, i.e. small; else geometric)")
  m.add_argument("--checkpoint", default=None, metavar="DIR",
                 help="learned sigma_o checkpoint: a step folder or a training run's folder (default: the one "
                      "shipped for the preset's grid)")
  m.add_argument("--cache", default=os.path.expanduser("~/.cache/msmem_jax/jax"),
                 help="JAX compilation cache folder; '' for none (default: %(default)s)")
  m.add_argument("--quiet", action="store_true", help="no progress bar or summary line")
  m.set_defaults(handler=_map, subparser=m)


def _map(args, argv) -> int:
  """``msmem map``: refusals and the --out check before JAX loads, then `eval.recorded.map_folder`."""
  if args.stride is not None and args.stride < 1:
    args.subparser.error("--stride must be a positive integer")
  if args.checkpoint is not None and args.predictor == "geometric":
    args.subparser.error("--checkpoint applies to --predictor learned only")
  if not os.path.isdir(args.frames):
    raise UsageError(f"--frames {args.frames}: no such folder (a folder of recorded frames; see msmem map --help)")
  if args.checkpoint is not None and not os.path.exists(args.checkpoint):
    raise UsageError(f"--checkpoint {args.checkpoint}: no such checkpoint")
  errors.writable_dir(args.out, "--out")
  _configure_jax(args.cache)
  from msmem_jax.eval import predictors, recorded

  try:
    summary = recorded.map_folder(args.frames, args.out, args.preset, args.predictor, args.checkpoint, args.stride,
                                  progress=not args.quiet, command=shlex.join(["msmem"] + argv))
  except predictors.CheckpointMissing as e:
    raise UsageError(str(e)) from None
  if not args.quiet:
    f, b, g = summary["frames"], summary["belief"], summary["grid"]
    print(f"fused {f['frames']} frame(s) of {args.frames} ({summary['rays_per_frame']} rays each, stride "
          f"{summary['stride']}) with the {summary['predictor']} sigma_o on the {args.preset} grid "
          f"{'x'.join(map(str, g['shape']))} in {summary['seconds']:.1f} s: {b['likely_occupied']} voxels likely "
          f"occupied, {b['likely_free']} likely free, {b['labelled_cells']} cells labelled")
    print(f"wrote {args.out}/{recorded.BELIEF_FILE}, {recorded.FIGURE_FILE}, {recorded.SUMMARY_FILE}")
  return 0


# --------------------------------------------------------------------------------------- msmem train
def _run_options(p, seed_help: str, held_out: str = "fraction of the scenes") -> None:
  """A training job's ``--resume``, ``--steps``, ``--seed`` and ``--val-fraction``."""
  p.add_argument("--resume", action="store_true", help="continue the run in --out from its newest checkpoint")
  p.add_argument("--steps", type=int, default=None,
                 help="stop after this global step, checkpointed (--resume goes on from it); the schedule stays the "
                      "preset's (default: the preset's total steps)")
  p.add_argument("--seed", type=int, default=0, help=f"{seed_help} (default: %(default)s)")
  p.add_argument("--val-fraction", type=float, default=0.1,
                 help=f"{held_out} held out for validation, in [0, 1) (default: %(default)s)")


def _progress_options(p) -> None:
  """A training job's ``--no-progress`` and ``--cache``."""
  p.add_argument("--no-progress", action="store_true", help="no progress bar")
  p.add_argument("--cache", default=os.path.expanduser("~/.cache/msmem_jax/jax"),
                 help="JAX compilation cache folder; '' for none (default: %(default)s)")


def _train_parser(sub, fmt) -> None:
  """``msmem train MODEL``: one subparser per network; each sets ``handler(args, argv) -> status``."""
  t = sub.add_parser("train", help="train the networks (msmem train observation --help)", formatter_class=fmt,
                     description="Training jobs. Options of one: msmem train observation --help, msmem train fevmf --help, "
                     "msmem train push --help, msmem train push-objects --help, msmem train grasp --help, msmem train export --help")
  models = t.add_subparsers(dest="model", required=True, metavar="MODEL")
  o = models.add_parser(
      "observation", formatter_class=fmt, help="the observation CNABU sigma_o, on msmem generate maps data",
      description="Train the observation CNABU sigma_o recursively on view sequences: each scene's views are fed\n"
                  "one after another from the uniform prior, the output belief is the next view's input, and the\n"
                  "evidential loss against the ground truth is averaged over the views. The last --val-fraction\n"
                  "of the scenes by scene index are the validation set. --out gets config.json (model, training\n"
                  "and data configs, the commands), checkpoints/, metrics.jsonl and curves.png; the trained\n"
                  "predictor loads with LearnedPredictor.load(OUT). Rules: msmem_jax.train.observation.",
      epilog="examples:\n"
             "  msmem generate maps --out data/maps --preset small\n"
             "  msmem train observation --data data/maps --out runs/sigma_o --preset small\n"
             "  msmem train observation --data data/maps --out runs/sigma_o --preset small --resume\n\n"
             + errors.HELP_EPILOG)
  o.add_argument("--data", metavar="DIR", help="dataset folder of msmem generate maps (required)")
  o.add_argument("--out", metavar="DIR", help="the run's folder (required)")
  o.add_argument("--preset", default="small", choices=("tiny", "small", "paper"),
                 help="network size, views, batch and schedule; the data set the grid (default: %(default)s)")
  _run_options(o, "seed of the weights, data order and noise")
  _progress_options(o)
  o.set_defaults(handler=_train_observation, subparser=o)
  g = models.add_parser(
      "fevmf", formatter_class=fmt, help="the FE-vMF grasp network (PTv3 + vMF/Beta heads), on msmem generate grasps data",
      description="Train FE-vMF by Eq. 18 on the belief surface points of msmem generate grasps --preset small:\n"
                  "the Bayesian vMF loss of the approach and baseline and the width's Huber loss on the points\n"
                  "with a ground-truth contact, plus the Beta evidential loss of the graspability on every point;\n"
                  "AdamW with warmup and cosine decay; rotation about z, mirror and jitter augmentation. The last\n"
                  "--val-fraction of the scenes by scene index are the validation set. --out gets config.json,\n"
                  "checkpoints/, metrics.jsonl and curves.png; load the proposer with\n"
                  "msmem_jax.models.fevmf.load_fevmf(OUT). Rules: msmem_jax.train.grasp.",
      epilog="examples:\n"
             "  msmem generate grasps --out data/grasps_small --preset small\n"
             "  msmem train fevmf --data data/grasps_small --out runs/fevmf --preset cpu\n"
             "  msmem train fevmf --data data/grasps_small --out runs/fevmf --preset cpu --resume\n\n"
             + errors.HELP_EPILOG)
  g.add_argument("--data", metavar="DIR", help="dataset folder of msmem generate grasps --preset small (required)")
  g.add_argument("--out", metavar="DIR", help="the run's folder (required)")
  g.add_argument("--preset", default="cpu", choices=("cpu", "paper"),
                 help="cpu: the small PTv3 that trains on a 2-core CPU; paper: the 46 M-parameter PTv3 for a GPU "
                      "(default: %(default)s)")
  _run_options(g, "seed of the weights, data order and augmentation")
  _progress_options(g)
  g.set_defaults(handler=_train_fevmf, subparser=g)
  for skill, sigma, origin in (("push", "sigma_p", "MEM's push CNABU"), ("grasp", "sigma_g", "MS-MEM's grasp CNABU")):
    a = models.add_parser(
        skill, formatter_class=fmt, help=f"the {skill} CNABU {sigma}, from a trained sigma_o, on {skill} action data",
        description=f"Train the {skill} CNABU {sigma} ({origin}): sigma_o's U-Net with\n"
                    f"the swept volume{' and the start and end cells' if skill == 'push' else ''} as extra inputs "
                    f"and a change head whose change\nprobability d mixes the network's evidence with the pre-action "
                    f"belief's. Starts from the\nsigma_o of --init; loss: evidential semantics + occupancy (changed "
                    f"cells weighted by the\nfocus), evidential change, 1e-3 L1 consistency on unchanged cells."
                    f"{' Successful grasps only.' if skill == 'grasp' else ''}\nThe last --val-fraction of the scenes "
                    f"by scene index are the validation set. --out gets\nconfig.json, checkpoints/, metrics.jsonl and "
                    f"curves.png; load the network with\nmsmem_jax.models.action.load_action_cnabu(OUT). Rules: "
                    f"msmem_jax.train.action.",
        epilog="examples:\n"
               f"  msmem generate actions --skill {skill} --out data/actions_{skill}\n"
               f"  msmem train {skill} --data data/actions_{skill} --out runs/{sigma} --preset cpu\n"
               f"  msmem train {skill} --data data/actions_{skill} --out runs/{sigma} --preset cpu --resume\n\n"
               + errors.HELP_EPILOG)
    a.add_argument("--data", metavar="DIR", help=f"dataset folder of msmem generate actions --skill {skill} (required)")
    a.add_argument("--out", metavar="DIR", help="the run's folder (required)")
    a.add_argument("--preset", default="cpu", choices=("cpu", "paper"),
                   help="cpu: batches of 8, 1200 steps for a 2-core CPU; paper: MEM's batches of 10, constant lr, "
                        "for a GPU (default: %(default)s)")
    a.add_argument("--init", metavar="DIR", default=None,
                   help="the sigma_o checkpoint to start from: a step folder, checkpoints/ or a msmem train "
                        "observation run (default: the one shipped for the small grid)")
    _run_options(a, "seed of the data order and augmentation")
    a.add_argument("--focus", type=float, default=None, metavar="F",
                   help="focus f of the loss: changed cells weigh 1 + (f - 1) (default: the preset's, "
                        "train.action.ACTION_TRAIN_PRESETS)")
    a.add_argument("--geometric-input", choices=("on", "off"), default=None,
                   help="also feed the network the geometric rule's prediction (models.action, 'Geometric input') "
                        "(default: the preset's)")
    a.add_argument("--voxel-change", choices=("on", "off"), default=None,
                   help="also predict the change per voxel and mix the occupancy per voxel (models.action, "
                        "'Voxel change') (default: the preset's)")
    a.add_argument("--voxel-focus", type=float, default=None, metavar="F",
                   help="with --voxel-change on: flipped voxels weigh F in the voxel change term (1 + (F - 1)), "
                        "moving its decision point to 1/(1 + F) (default: the preset's, 1)")
    _progress_options(a)
    a.set_defaults(handler=_train_action, subparser=a)
  po = models.add_parser(
      "push-objects", formatter_class=fmt,
      help="the object-level sigma_p: a network that moves each belief object rigidly, on push action data",
      description="Train the object-level sigma_p: the belief's objects (connected components of its occupied\n"
                  "columns) are tokens of a small transformer that predicts, for each, whether the push moves it\n"
                  "and its displacement and yaw change; the predicted belief moves each object's voxels and cells\n"
                  "rigidly and frees what it left. Targets: each object's true motion in the data's ground-truth\n"
                  "poses. Several --data folders (of one preset) are joined, each split by its own scenes (the last\n"
                  "--val-fraction by scene index are validation). --out gets config.json, checkpoints/,\n"
                  "metrics.jsonl and curves.png; load with msmem_jax.models.object_push.load_object_push(OUT), or\n"
                  "pass OUT to msmem evaluate predictors --skill push --checkpoint. Rules: msmem_jax.train.object_push.",
      epilog="examples:\n"
             "  msmem generate actions --skill push --out data/actions_push\n"
             "  msmem train push-objects --data data/actions_push --out runs/sigma_p_objects\n"
             "  msmem train push-objects --data data/actions_push --out runs/sigma_p_objects --resume\n\n"
             + errors.HELP_EPILOG)
  po.add_argument("--data", metavar="DIR", action="append", default=None,
                  help="dataset folder of msmem generate actions --skill push; repeat for several (required)")
  po.add_argument("--out", metavar="DIR", help="the run's folder (required)")
  po.add_argument("--preset", default="cpu", choices=("cpu", "gpu"),
                  help="cpu: width 64, 2 blocks, 3000 steps of 32 (minutes on a 2-core CPU); gpu: width 128, 4 "
                       "blocks, 20000 steps of 128 (default: %(default)s)")
  _run_options(po, "seed of the weights and the batch order", "fraction of each dataset's scenes")
  _progress_options(po)
  po.set_defaults(handler=_train_push_objects, subparser=po)
  x = models.add_parser(
      "export", formatter_class=fmt, help="write a run's weights (no optimiser state) for shipping",
      description="Export the weights of a training run's checkpoint to a folder the loaders read like any\n"
                  "checkpoint (LearnedPredictor.load(OUT), --checkpoint OUT), with TRAINING.md and\n"
                  "training.json beside it: the run's commands, data, steps, wall time, samples/s and last\n"
                  "metrics. Refuses an export over 16 MB. Rules: msmem_jax.train.export.",
      epilog="example:\n"
             "  msmem train export --run runs/sigma_o --out msmem_jax/models/checkpoints/sigma_o_small\n\n"
             + errors.HELP_EPILOG)
  x.add_argument("--run", metavar="DIR", help="the training run's folder, its checkpoints/ or a step folder (required)")
  x.add_argument("--out", metavar="DIR", help="the export folder; a previous export in it is replaced (required)")
  x.add_argument("--step", type=int, default=None, help="the checkpoint step (default: the newest)")
  x.add_argument("--calibrate", action="store_true",
                 help="sigma_o: fit an occupancy temperature on the run's validation scenes (held out of training); "
                      "FE-vMF: fit the affordance's Platt scaling on the grasps msmem evaluate grasps executes in "
                      "training-range scenes (seeds from 1000); shipped with the weights")
  x.add_argument("--calibration-scenes", type=int, default=20,
                 help="FE-vMF --calibrate: scenes whose grasps are executed (default: %(default)s)")
  x.add_argument("--data", metavar="DIR", default=None,
                 help="with --calibrate: the run's dataset folder (default: the one its config.json names)")
  x.add_argument("--vacate-from", metavar="DIR", default=None,
                 help="an object-level sigma_p run only: a msmem train push run (per-voxel push CNABU) whose vacated "
                      "voxels join the predictions (models.object_push, 'Vacated voxels'); shipped in the same "
                      "checkpoint (default: none)")
  x.set_defaults(handler=_train_export, subparser=x)


def _fit_calibration(args) -> dict:
  """The occupancy temperature of ``msmem train export --calibrate``: fitted on the run's validation split."""
  from msmem_jax.train import checkpoint as ckpt
  from msmem_jax.train.loop import find_checkpoint

  if (ckpt.load_config(find_checkpoint(args.run, args.step)) or {}).get("model") == "FEVMF":
    return _fit_affordance_calibration(args)
  from msmem_jax.data.map_data import MapDataset
  from msmem_jax.models.cnabu import LearnedPredictor
  from msmem_jax.train import calibration, observation
  from msmem_jax.train.loop import find_checkpoint, run_folder

  step_dir = find_checkpoint(args.run, args.step)
  run_dir = run_folder(step_dir)
  cfg_path = os.path.join(run_dir, "config.json")
  if not os.path.isfile(cfg_path):
    raise FileNotFoundError(f"{args.run}: no training run's config.json found (needed for --calibrate)")
  with open(cfg_path, encoding="utf-8") as f:
    record = json.load(f)
  data_dir = args.data or (record.get("data") or {}).get("folder")
  if not data_dir or not os.path.isfile(os.path.join(data_dir, "manifest.json")):
    raise FileNotFoundError(f"--calibrate: no dataset at {data_dir!r}; pass --data DIR (the run's data)")
  dataset = MapDataset(data_dir)
  spec = observation.data_spec(dataset)
  _, val = observation.split_scenes(dataset, float((record.get("data") or {}).get("val_fraction", 0.1)))
  if not len(val):
    raise ValueError("--calibrate: the run has no validation scenes (val_fraction 0)")
  pred, params = LearnedPredictor.load(step_dir)
  views = (record.get("observation") or {}).get("views")
  keys = ("depth", "labels", "poses", "occupancy")
  examples = []
  for i in val:
    e = dataset.example(int(i), keys)
    cut = slice(None) if views is None else slice(0, int(views))
    examples.append(dict(e, depth=e["depth"][cut], labels=e["labels"][cut], poses=e["poses"][cut]))
  fit = calibration.fit_occupancy_temperature(pred, params, examples, spec["grid"], spec["intrinsics"],
                                              spec["obs_stride"], progress=True)
  fit["data"] = dict(folder=os.path.abspath(data_dir), seed=dataset.seed, scene_indices=[int(i) for i in val])
  print(f"occupancy temperature {fit['temperature']:g}: validation ECE {fit['ece']:.4f} (uncalibrated "
        f"{fit['uncalibrated_ece']:.4f}) on {fit['scenes']} held-out scenes")
  return fit


def _fit_affordance_calibration(args) -> dict:
  """FE-vMF's affordance calibration of ``msmem train export --calibrate``: fitted on executed grasps of
  training-range scenes (`eval.grasps.calibration_report`)."""
  from msmem_jax.eval import grasps
  from msmem_jax.train.loop import find_checkpoint

  step_dir = find_checkpoint(args.run, args.step)
  fit = grasps.calibration_report(step_dir, "small", args.calibration_scenes, grasps.CALIBRATION_SEED)
  print(f"affordance calibration: temperature {fit['affordance_temperature']:.4g}, bias "
        f"{fit['affordance_bias']:.4g}: ECE {fit['ece_after']:.4f} (uncalibrated {fit['ece_before']:.4f}) on "
        f"{fit['grasps']} executed grasps ({fit['successful']} successful) of the scenes {fit['seeds'][0]}.."
        f"{fit['seeds'][-1]}")
  return fit


def _train_export(args, argv) -> int:
  """``msmem train export``: `train.export.export_checkpoint`."""
  if not args.run or not args.out:
    args.subparser.error("--run and --out are required")
  if not os.path.exists(args.run):
    raise UsageError(f"--run {args.run}: no such training run, checkpoints/ or step folder")
  if args.vacate_from is not None and not os.path.exists(args.vacate_from):
    raise UsageError(f"--vacate-from {args.vacate_from}: no such push CNABU run, checkpoints/ or step folder")
  errors.writable_dir(args.out, "--out")
  from msmem_jax.train import export

  try:
    calibration = _fit_calibration(args) if args.calibrate else None
    path = export.export_checkpoint(args.run, args.out, step=args.step, command=shlex.join(["msmem"] + argv),
                                    calibration=calibration, vacate_from=args.vacate_from)
  except FileNotFoundError as e:  # what --run or --data names is not there: the user's input
    raise UsageError(errors.message(e)) from None
  size = sum(os.path.getsize(os.path.join(r, n)) for r, _, names in os.walk(path) for n in names)
  print(f"exported {path} ({size / 1e6:.2f} MB) with {export.TRAINING_MD} and {export.TRAINING_JSON}")
  return 0


def _require_dataset(folder: str, data_job: str) -> None:
  """UsageError unless ``folder`` holds a dataset (its ``manifest.json``); ``data_job`` makes one."""
  if not os.path.isfile(os.path.join(folder, "manifest.json")):
    raise UsageError(f"no dataset at --data {folder} (no manifest.json); make one with {data_job}")


def _check_train_args(args, data_job: str) -> None:
  """The refusals of a ``msmem train MODEL`` job made before JAX loads (``data_job`` makes its dataset), then
  JAX's compilation cache."""
  if not args.data or not args.out:
    args.subparser.error("--data and --out are required")
  if (args.steps is not None and args.steps < 1) or args.seed < 0 or not 0.0 <= args.val_fraction < 1.0:
    args.subparser.error("--steps must be positive, --seed non-negative and --val-fraction in [0, 1)")
  _require_dataset(args.data, data_job)
  held = [p for p in (os.path.join(args.out, n) for n in ("config.json", "metrics.jsonl", "checkpoints"))
          if os.path.exists(p)]
  if held and not args.resume:
    raise UsageError(f"--out {args.out} already holds a run ({held[0]}); pass --resume to continue it, or choose "
                     f"another --out")
  errors.writable_dir(args.out, "--out")
  _configure_jax(args.cache)


def _train_observation(args, argv) -> int:
  """``msmem train observation``: refusals before JAX loads, then `train.observation.train_observation`."""
  _check_train_args(args, "msmem generate maps")
  from msmem_jax.data.map_data import MapDataset
  from msmem_jax.train import checkpoint, observation

  done = checkpoint.steps(os.path.join(args.out, "checkpoints")) if args.resume else []
  result = observation.train_observation(args.data, args.out, args.preset, resume=args.resume, steps=args.steps,
                                         val_fraction=args.val_fraction, seed=args.seed, open_dataset=MapDataset,
                                         progress=False if args.no_progress else None,
                                         command=shlex.join(["msmem"] + argv))
  print(json.dumps(observation.run_summary(result, done[-1] if done else 0), sort_keys=True))
  return 0


def _train_fevmf(args, argv) -> int:
  """``msmem train fevmf``: refusals before JAX loads, then `train.grasp.train_fevmf`."""
  _check_train_args(args, "msmem generate grasps --preset small")
  from msmem_jax.data.shards import ShardedDataset
  from msmem_jax.train import checkpoint, grasp, runs

  done = checkpoint.steps(os.path.join(args.out, "checkpoints")) if args.resume else []
  result = grasp.train_fevmf(args.data, args.out, args.preset, resume=args.resume, steps=args.steps,
                             val_fraction=args.val_fraction, seed=args.seed, open_dataset=ShardedDataset,
                             progress=False if args.no_progress else None, command=shlex.join(["msmem"] + argv))
  print(json.dumps(runs.run_summary(result, done[-1] if done else 0, grasp.SUMMARY_METRICS), sort_keys=True))
  return 0


def _train_action(args, argv) -> int:
  """``msmem train push`` / ``msmem train grasp``: refusals before JAX loads, then `train.action.train_action`."""
  for flag, v in (("--focus", args.focus), ("--voxel-focus", args.voxel_focus)):
    if v is not None and not v > 0:
      args.subparser.error(f"{flag} must be > 0, got {v}")
  if args.init is not None and not os.path.exists(args.init):
    raise UsageError(f"--init {args.init}: no such sigma_o checkpoint (a step folder, checkpoints/ or a msmem train "
                     f"observation run)")
  _check_train_args(args, f"msmem generate actions --skill {args.model}")
  from msmem_jax.data.action_data import ActionDataset
  from msmem_jax.train import action, checkpoint

  done = checkpoint.steps(os.path.join(args.out, "checkpoints")) if args.resume else []
  over = {k: v for k, v in (("focus", args.focus), ("voxel_focus", args.voxel_focus)) if v is not None}
  for name in ("geometric_input", "voxel_change"):
    if getattr(args, name) is not None:
      over[name] = getattr(args, name) == "on"
  preset = action.ActionTrainConfig.preset(args.preset, **over) if over else args.preset
  result = action.train_action(args.data, args.out, args.model, preset, init=args.init, resume=args.resume,
                               steps=args.steps, val_fraction=args.val_fraction, seed=args.seed,
                               open_dataset=ActionDataset, progress=False if args.no_progress else None,
                               command=shlex.join(["msmem"] + argv))
  print(json.dumps(action.run_summary(result, done[-1] if done else 0), sort_keys=True))
  return 0


def _train_push_objects(args, argv) -> int:
  """``msmem train push-objects``: refusals before JAX loads, then `train.object_push.train_object_push`."""
  folders = list(args.data or [])
  job = "msmem generate actions --skill push"
  for folder in folders[1:]:
    _require_dataset(folder, job)
  args.data = folders[0] if folders else None
  _check_train_args(args, job)
  from msmem_jax.data.action_data import ActionDataset
  from msmem_jax.train import checkpoint, object_push, runs

  done = checkpoint.steps(os.path.join(args.out, "checkpoints")) if args.resume else []
  result = object_push.train_object_push(folders, args.out, args.preset, resume=args.resume, steps=args.steps,
                                         val_fraction=args.val_fraction, seed=args.seed, open_dataset=ActionDataset,
                                         progress=False if args.no_progress else None,
                                         command=shlex.join(["msmem"] + argv))
  print(json.dumps(runs.run_summary(result, done[-1] if done else 0, ("move_accuracy", "displacement_cm")),
                   sort_keys=True))
  return 0


def _generate(args, argv) -> int:
  """``msmem generate DATASET ...`` when `main` did not hand the job its arguments directly."""
  del argv
  if args.dataset == "grasps":
    from msmem_jax.data.generate_cli import main as generate_grasps

    return generate_grasps(list(args.job_args))
  if args.dataset == "actions":
    from msmem_jax.data.action_cli import main as generate_actions

    return generate_actions(list(args.job_args))
  from msmem_jax.data.map_cli import main as generate_maps

  return generate_maps(list(args.job_args), _preset)


def _preset(name: str):
  """``configs.get(name)``, imported only when a job needs it."""
  from msmem_jax import configs

  return configs.get(name)


def _run(args, argv) -> int:
  """``msmem run``: refusals and the --out check before JAX loads, then `run_episodes`."""
  del argv
  if args.scenes < 1 or args.steps < 1:
    args.subparser.error("--scenes and --steps must be positive")
  if args.checkpoint is not None and args.predictor == "geometric":
    args.subparser.error("--checkpoint applies to --predictor learned only")
  _check_proposer_args(args)
  if args.out:
    errors.writable_dir(args.out, "--out")
  _configure_jax(args.cache)
  run_episodes(args.policy, args.scenes, args.steps, args.seed, args.preset, args.out or None, args.quiet, args.hard,
               args.predictor, args.checkpoint, args.proposer, args.proposer_checkpoint)
  return 0


def main(argv=None) -> int:
  """Entry point of the msmem command; returns the exit status (module doc: 0, 2 unusable input, 1 another
  failure, 130 interrupted; MSMEM_DEBUG=1 re-raises instead of printing the one-line message)."""
  parser = _parser()
  level, argv = _log_level(list(sys.argv[1:] if argv is None else argv))
  configure_logging(level)
  if len(argv) >= 2 and argv[0] == "generate" and argv[1] == "grasps":
    from msmem_jax.data.generate_cli import main as generate_grasps

    return generate_grasps(list(argv[2:]))
  if len(argv) >= 2 and argv[0] == "generate" and argv[1] == "maps":
    from msmem_jax.data.map_cli import main as generate_maps

    return generate_maps(list(argv[2:]), _preset)
  if len(argv) >= 2 and argv[0] == "generate" and argv[1] == "actions":
    from msmem_jax.data.action_cli import main as generate_actions

    return generate_actions(list(argv[2:]))
  args = parser.parse_args(argv)
  return errors.guarded(args.subparser.prog, args.handler, args, list(argv))


if __name__ == "__main__":
  sys.exit(main())
