"""Generate the σ_o training data (MEM §2): view sequences of settled shelf scenes, with their ground truth.

  msmem generate maps --out data/maps                       # small preset: 1000 scenes x 10 views
  msmem generate maps --out data/maps --resume              # continue after a crash
  msmem generate maps --out /tmp/maps --preset tiny         # 4 scenes x 4 views, a minute on a CPU
  msmem generate maps --out data/maps-val --seed 2000 --scenes 100   # a validation set: its own seed

One example is one seeded scene of the preset (settled in C MuJoCo), a sequence of --views distinct views of
the preset's 300-view pool with the rendered depth and class images (at the preset's observation stride) and
camera poses, and the scene's ground truth on the preset's grid (occupancy, top-down classes) and objects.
A fraction --vpp-fraction of the scenes (evenly spread: scene j is VPP iff floor((j+1)F) > floor(jF)) get
VPP-chosen views (a random first view, then the next best VPP view of the geometric belief, visited views
excluded); the others get random views in random order. The layout of an example is documented in
msmem_jax.data.map_data; the dataset folder is a msmem_jax.data.shards dataset (atomic shards, checksummed
manifest recording the config, preset and seed; --resume keeps every valid shard).

Seeds: training data use seeds >= 1000 (default --seed 1000); evaluation scenes (msmem run, msmem evaluate) use
seeds below 1000. Keep the two ranges disjoint, and give a validation set its own seed >= 1000.

Before any work (before JAX loads) the job refuses a --out that already holds a dataset unless --resume, and a
--out it cannot write. Errors end with one line, msmem generate maps: error: ..., and exit status 2 (unusable
input) or 1 (another failure, e.g. another process writes --out); MSMEM_DEBUG=1 shows the traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Callable, Sequence

from msmem_jax import _cli_errors as errors
from msmem_jax.data import shards

COMMAND = "msmem generate maps"

PRESETS = ("tiny", "small", "paper")
#: The job sizes of `msmem_jax.data.map_data.PRESET_SIZES` (scenes, scenes per shard, views), repeated here so
#: that --help imports nothing heavy; tests/test_map_data.py keeps the two equal.
HELP_SIZES = {"tiny": (4, 2, 4), "small": (1000, 10, 10), "paper": (4000, 10, 10)}
#: `msmem_jax.data.map_data.TRAIN_SEED_START`, repeated for the same reason.
TRAIN_SEED_START = 1000


def _sizes(i: int) -> str:
  return ", ".join(f"{name} {sizes[i]}" for name, sizes in HELP_SIZES.items())


def parser() -> argparse.ArgumentParser:
  """The job's argument parser (standard library only: building it and --help import nothing heavy)."""
  examples = "\n".join(line for line in __doc__.splitlines() if line.startswith("  msmem "))
  p = argparse.ArgumentParser(
      prog=COMMAND, formatter_class=argparse.RawDescriptionHelpFormatter,
      description=__doc__.split("\n\n")[0] + "\n\n" + __doc__.split("\n\n")[2],
      epilog=f"examples:\n{examples}\n\n" + __doc__.split("\n\n")[3].strip() + "\n\nShard i is a pure function "
             "of (--seed, i) and the config: a resumed or batched job\nwrites the same bytes as a clean run. Without "
             f"--resume an existing dataset in --out is refused\nbefore any work.\n\n{errors.HELP_EPILOG}")
  p.add_argument("--out", help="dataset folder (required)")
  p.add_argument("--preset", choices=PRESETS, default="small",
                 help="grid, scenes, camera, strides and robot of msmem_jax.configs (default: %(default)s)")
  p.add_argument("--scenes", type=int, default=None, help=f"number of scenes (default: the preset's: {_sizes(0)})")
  p.add_argument("--views", type=int, default=None, help=f"views per scene (default: the preset's: {_sizes(2)})")
  p.add_argument("--seed", type=int, default=TRAIN_SEED_START,
                 help=f"job seed; training data use >= {TRAIN_SEED_START}, evaluation < {TRAIN_SEED_START} "
                      "(default: %(default)s)")
  p.add_argument("--shard-size", type=int, default=None,
                 help=f"scenes per shard (default: the preset's: {_sizes(1)})")
  p.add_argument("--resume", action="store_true", help="continue the job in --out (keeps valid shards)")
  p.add_argument("--vpp-fraction", type=float, default=0.5,
                 help="fraction of scenes with VPP-chosen views, in [0, 1] (default: %(default)s)")
  p.add_argument("--depth-dtype", choices=("float32", "float16"), default="float32",
                 help="stored depth precision (default: %(default)s)")
  p.add_argument("--batch-scenes", type=int, default=None,
                 help="scenes processed in lockstep (default: a shard's); the data do not depend on it")
  p.add_argument("--devices", type=int, default=None,
                 help="shard the batched stages over the first N local devices (default: all)")
  p.add_argument("--device-batch", type=int, default=1,
                 help="scenes per device per batched call; part of the job's config (default: %(default)s)")
  p.add_argument("--no-progress", action="store_true", help="no progress bar")
  p.add_argument("--jax-cache", default=None, help="persistent JAX compilation cache folder (default: none)")
  return p


def main(argv: Sequence[str] | None, get_preset: Callable[[str], object]) -> int:
  """Entry point (``msmem generate maps``); returns the exit status (0; 2 unusable input; 1 another failure:
  `msmem_jax._cli_errors`, whose MSMEM_DEBUG=1 re-raises instead).

  Args:
    argv: command-line arguments (None: ``sys.argv[1:]``).
    get_preset: ``name -> Preset`` (`msmem_jax.configs.get`; the command line passes it, so that this data-side
      module does not import the preset registry).
  """
  return errors.guarded(COMMAND, _main, argv, get_preset)


def _main(argv: Sequence[str] | None, get_preset: Callable[[str], object]) -> int:
  p = parser()
  args = p.parse_args(argv)
  for name in ("scenes", "views", "shard_size", "batch_scenes", "devices", "device_batch"):
    v = getattr(args, name)
    if v is not None and v < 1:
      p.error(f"--{name.replace('_', '-')} must be a positive integer, got {v}")
  if not 0.0 <= args.vpp_fraction <= 1.0:
    p.error(f"--vpp-fraction must lie in [0, 1], got {args.vpp_fraction}")
  if not args.out:
    p.error("--out is required")
  found = shards.existing_manifests(args.out)
  if found and not args.resume:  # before any work: nothing heavy is imported yet
    raise errors.UsageError(errors.dataset_exists(args.out, found))
  errors.writable_dir(args.out, "--out")
  if args.seed < TRAIN_SEED_START:
    print(f"warning: --seed {args.seed} is below {TRAIN_SEED_START}, the seeds of evaluation scenes; training data "
          f"should use seeds >= {TRAIN_SEED_START}", file=sys.stderr)
  import jax  # pylint: disable=import-outside-toplevel

  if args.jax_cache:
    jax.config.update("jax_compilation_cache_dir", args.jax_cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  if args.devices is not None and args.devices > len(jax.local_devices()):
    p.error(f"--devices {args.devices}: only {len(jax.local_devices())} local devices "
            f"(on CPU, set XLA_FLAGS=--xla_force_host_platform_device_count=N)")
  from msmem_jax import distributed  # pylint: disable=import-outside-toplevel
  from msmem_jax.data import map_data as md  # pylint: disable=import-outside-toplevel

  over = dict(vpp_fraction=args.vpp_fraction, depth_dtype=args.depth_dtype, device_batch=args.device_batch)
  for arg, field in (("scenes", "num_scenes"), ("views", "num_views"), ("shard_size", "shard_size")):
    if getattr(args, arg) is not None:
      over[field] = getattr(args, arg)
  timings: dict = {}
  t0 = time.perf_counter()
  config = md.MapDataConfig.from_preset(get_preset(args.preset), **over)
  try:
    md.generate_map_data(args.out, config, seed=args.seed, resume=args.resume, progress=not args.no_progress,
                         timings=timings, mesh=distributed.default_mesh(devices=args.devices),
                         batch_scenes=args.batch_scenes)
  except shards.DatasetExists as e:  # raced by another writer since the check above
    raise errors.UsageError(errors.dataset_exists(args.out, e.found)) from None
  except shards.DatasetBusy:
    return errors.fail(COMMAND, errors.dataset_busy(args.out), 1)
  seconds = time.perf_counter() - t0
  summary = md.dataset_summary(args.out)
  made = int(timings.pop("scenes", 0))
  summary.update(made=made, seconds=round(seconds, 2),
                 stage_seconds={k: round(v, 2) for k, v in sorted(timings.items())})
  if made:
    summary["seconds_per_scene"] = round(seconds / made, 3)
  print(json.dumps(summary, sort_keys=True))
  return 0
