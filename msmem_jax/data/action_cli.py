"""Generate the training data of the learned push and grasp updates σ_p, σ_g: executed manipulations in seeded scenes.

  msmem generate actions --skill push --out data/actions_push_small              # 600 pushes, small preset
  msmem generate actions --skill grasp --out data/actions_grasp_small --samples 800
  msmem generate actions --skill push --out data/actions_push_small --resume     # continue after a crash
  msmem generate actions --skill grasp --out /tmp/g --preset tiny --samples 4 --predictor geometric
  msmem generate actions --skill push --out data/actions_push_small --workers 2     # one writer per core

One example is one seeded, settled dense scene of the preset; the agent's belief after 1-9 random pool views fused
by its sigma_o (the shipped learned one of the grid, or --predictor geometric); one of the agent's own valid
candidates of the skill on that belief (UPS pushes; UGS grasps, FE-vMF where one ships for the grid), drawn
uniformly, with its swept volume; the candidate executed in C MuJoCo; and the ground truth before and after it.
The layout of an example is documented in msmem_jax.data.action_data; the folder is a msmem_jax.data.shards
dataset (atomic shards, checksummed manifest recording the config, checkpoints and seed; --resume keeps every
valid shard).

Workers: --workers N starts N writer processes (this command with --process-index i --process-count N), each
generating its own block of shards into its own part manifest, and merges the parts when all are done; the
dataset is byte for byte the one a single writer makes. The default is one writer per CPU core (os.cpu_count):
each C MuJoCo execution runs one world, so the workers are what puts every core to work.

Seeds: training data use job seeds >= 1000 (default --seed 6000); msmem evaluate predictors draws its held-out
actions from the evaluation keys key(seed + i) with seeds below 1000, which no data job uses.

Before any work (before JAX loads) the job refuses a --out that already holds a dataset unless --resume, and a
--out it cannot write. Errors end with one line, msmem generate actions: error: ..., and exit status 2 (unusable
input) or 1 (another failure, e.g. another process writes --out); MSMEM_DEBUG=1 shows the traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from typing import Sequence

from msmem_jax import _cli_errors as errors
from msmem_jax.data import shards

COMMAND = "msmem generate actions"
PRESETS = ("tiny", "small", "paper")
#: `msmem_jax.data.action_data.TRAIN_SEED` and the config defaults, repeated so that --help imports nothing heavy
#: (tests/test_action_data.py keeps them equal).
TRAIN_SEED = 6000
DEFAULT_SAMPLES = 600
DEFAULT_SHARD_SIZE = 10


def parser() -> argparse.ArgumentParser:
  """The job's argument parser (standard library only)."""
  paragraphs = __doc__.split("\n\n")
  examples = "\n".join(line for line in paragraphs[1].splitlines() if line.startswith("  msmem "))
  p = argparse.ArgumentParser(
      prog=COMMAND, formatter_class=argparse.RawDescriptionHelpFormatter,
      description=paragraphs[0] + "\n\n" + paragraphs[2],
      epilog=f"examples:\n{examples}\n\n" + paragraphs[3].strip() + "\n\nShard i is a pure function of (--seed, i) "
             "and the config: a resumed or batched job writes\nthe same bytes as a clean run.\n\n"
             f"{errors.HELP_EPILOG}")
  p.add_argument("--skill", choices=("push", "grasp"), help="which manipulation (required)")
  p.add_argument("--out", help="dataset folder (required)")
  p.add_argument("--preset", choices=PRESETS, default="small",
                 help="grid, scenes, candidates and robot of msmem_jax.configs (default: %(default)s)")
  p.add_argument("--samples", type=int, default=DEFAULT_SAMPLES, help="examples (default: %(default)s)")
  p.add_argument("--shard-size", type=int, default=DEFAULT_SHARD_SIZE, help="examples per shard (default: %(default)s)")
  p.add_argument("--views", type=int, nargs=2, metavar=("LO", "HI"), default=(1, 9),
                 help="views fused into each partial map, uniform in [LO, HI] (default: 1 9, MEM)")
  p.add_argument("--predictor", choices=("learned", "geometric"), default="learned",
                 help="sigma_o of the partial maps: the learned one shipped for the grid, or the geometric update "
                      "(default: %(default)s)")
  p.add_argument("--proposer", choices=("fevmf", "geometric"), default=None,
                 help="grasp proposer (default: fevmf where a checkpoint ships for the grid, else geometric)")
  p.add_argument("--seed", type=int, default=TRAIN_SEED,
                 help="job seed; training data use >= 1000, evaluation < 1000 (default: %(default)s)")
  p.add_argument("--batch", type=int, default=None,
                 help="examples processed in lockstep (default: a shard's); the data do not depend on it")
  p.add_argument("--resume", action="store_true", help="continue the job in --out (keeps valid shards)")
  p.add_argument("--no-progress", action="store_true", help="no progress bar")
  p.add_argument("--jax-cache", default=None, help="persistent JAX compilation cache folder (default: none)")
  p.add_argument("--workers", type=int, default=None, metavar="N",
                 help="writer processes, each its own block of shards, merged at the end (default: one per CPU "
                      "core, at most one per shard)")
  p.add_argument("--process-index", type=int, default=None, metavar="I",
                 help="write only part I of --process-count (what each worker runs; default: none)")
  p.add_argument("--process-count", type=int, default=None, metavar="N",
                 help="number of part writers of the job (default: none, one writer)")
  return p


def main(argv: Sequence[str] | None = None) -> int:
  """Entry point (``msmem generate actions``); returns the exit status (0; 2 unusable input; 1 another failure)."""
  return errors.guarded(COMMAND, _main, argv)


def _main(argv: Sequence[str] | None) -> int:
  p = parser()
  args = p.parse_args(argv)
  if not args.skill:
    p.error("--skill is required (push or grasp)")
  if not args.out:
    p.error("--out is required")
  for name in ("samples", "shard_size", "batch", "workers", "process_count"):
    v = getattr(args, name)
    if v is not None and v < 1:
      p.error(f"--{name.replace('_', '-')} must be a positive integer, got {v}")
  lo, hi = args.views
  if not 1 <= lo <= hi:
    p.error(f"--views LO HI must satisfy 1 <= LO <= HI, got {lo} {hi}")
  if (args.process_index is None) != (args.process_count is None):
    p.error("--process-index and --process-count go together")
  if args.process_index is not None and not 0 <= args.process_index < args.process_count:
    p.error(f"--process-index must lie in 0..{args.process_count - 1}, got {args.process_index}")
  part = None if args.process_index is None else (args.process_index, args.process_count)
  if part is not None and args.workers is not None:
    p.error("--workers starts the part writers itself; drop --process-index / --process-count")
  found = shards.existing_manifests(args.out, part if part is not None and part[1] > 1 else None)
  if found and not args.resume:
    raise errors.UsageError(errors.dataset_exists(args.out, found))
  errors.writable_dir(args.out, "--out")
  if args.seed < 1000 and part is None:
    print(f"warning: --seed {args.seed} is below 1000, the seeds of evaluation scenes; training data should use "
          "seeds >= 1000", file=sys.stderr)
  num_shards = -(-args.samples // args.shard_size)
  workers = min(args.workers if args.workers is not None else (os.cpu_count() or 1), num_shards)
  if part is None and workers > 1:
    return _run_workers(args, argv, workers, num_shards)
  import jax  # pylint: disable=import-outside-toplevel

  if args.jax_cache:
    jax.config.update("jax_compilation_cache_dir", args.jax_cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  from msmem_jax.data import action_data as ad  # pylint: disable=import-outside-toplevel
  from msmem_jax.eval.predictors import CheckpointMissing  # pylint: disable=import-outside-toplevel

  config = ad.ActionDataConfig(skill=args.skill, preset=args.preset, num_samples=args.samples,
                               shard_size=args.shard_size, num_views=(lo, hi), predictor=args.predictor,
                               proposer=args.proposer)
  timings: dict = {}
  t0 = time.perf_counter()
  try:
    ad.generate_action_data(args.out, config, seed=args.seed, resume=args.resume, progress=not args.no_progress,
                            timings=timings, batch=args.batch, process=part)
  except CheckpointMissing as e:
    raise errors.UsageError(str(e)) from None
  except shards.DatasetExists as e:
    raise errors.UsageError(errors.dataset_exists(args.out, e.found)) from None
  except shards.DatasetBusy:
    return errors.fail(COMMAND, errors.dataset_busy(args.out), 1)
  seconds = time.perf_counter() - t0
  if part is not None and part[1] > 1:  # a part writer: its own record (the dataset is whole after the merge)
    print(json.dumps(dict(part=list(part), seconds=round(seconds, 2),
                          stage_seconds={k: round(v, 2) for k, v in sorted(timings.items())}), sort_keys=True))
    return 0
  summary = ad.dataset_summary(args.out)
  summary.update(seconds=round(seconds, 2), stage_seconds={k: round(v, 2) for k, v in sorted(timings.items())})
  print(json.dumps(summary, sort_keys=True))
  return 0


def _worker_argv(argv: Sequence[str], index: int, count: int) -> list[str]:
  """The command line of worker ``index``: this job's arguments without ``--workers`` and the progress bar, with
  its part."""
  out, skip = [], False
  for a in argv:
    if skip:
      skip = False
      continue
    if a == "--workers":
      skip = True
      continue
    if a.startswith("--workers=") or a == "--no-progress":
      continue
    out.append(a)
  return out + ["--no-progress", "--process-index", str(index), "--process-count", str(count)]


def _done_shards(root: str, num_shards: int) -> int:
  names = {shards.shard_filename(i, num_shards) for i in range(num_shards)}
  try:
    return sum(1 for n in os.listdir(root) if n in names)
  except FileNotFoundError:
    return 0


def _run_workers(args, argv: Sequence[str], workers: int, num_shards: int) -> int:
  """``--workers N``: run the N part writers as child processes (module docstring, "Workers"), show one progress
  bar over the shards, merge the parts, print the dataset's summary with the workers' summed stage times."""
  argv = list(sys.argv[1:] if argv is None else argv)
  os.makedirs(args.out, exist_ok=True)
  env = dict(os.environ)
  # one core per worker: XLA's CPU thread pool would otherwise spread every worker over all cores
  env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
  cmd = [sys.executable, "-m", "msmem_jax.data.action_cli"]
  t0 = time.perf_counter()
  procs = [subprocess.Popen(cmd + _worker_argv(argv, i, workers), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True) for i in range(workers)]
  bar = None
  if not args.no_progress:
    from tqdm.auto import tqdm  # pylint: disable=import-outside-toplevel

    bar = tqdm(total=num_shards, desc=f"{args.skill} data ({workers} workers)", unit="shard")
  try:
    while any(pr.poll() is None for pr in procs):
      if bar is not None:
        bar.n = _done_shards(args.out, num_shards)
        bar.refresh()
      time.sleep(1.0)
  except KeyboardInterrupt:
    for pr in procs:
      pr.terminate()
    raise
  finally:
    if bar is not None:
      bar.n = _done_shards(args.out, num_shards)
      bar.close()
  results = [(pr.returncode, *pr.communicate()) for pr in procs]
  failed = [(i, rc, err) for i, (rc, _, err) in enumerate(results) if rc != 0]
  if failed:
    i, rc, err = failed[0]
    tail = (err or "").strip().splitlines()[-1:] or ["(no output)"]
    return errors.fail(COMMAND, f"worker {i} of {workers} exited with status {rc}: {tail[0]} (the finished shards "
                       f"are kept: rerun with --resume)", 1)
  shards.merge_parts(args.out)
  from msmem_jax.data import action_data as ad  # pylint: disable=import-outside-toplevel

  stages: dict = {}
  for _, out, _ in results:
    rec = json.loads(out.strip().splitlines()[-1])
    for k, v in rec["stage_seconds"].items():
      stages[k] = stages.get(k, 0.0) + v
  summary = ad.dataset_summary(args.out)
  summary.update(seconds=round(time.perf_counter() - t0, 2), workers=workers,
                 stage_seconds={k: round(v, 2) for k, v in sorted(stages.items())})
  print(json.dumps(summary, sort_keys=True))
  return 0


if __name__ == "__main__":
  sys.exit(main())
