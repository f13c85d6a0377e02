"""Generate the FE-vMF training data (MS-MEM App. C): sharded, atomic, checksummed and resumable.

  msmem generate grasps --out data/grasps                 # 4000 scenes (App. C)
  msmem generate grasps --out data/grasps --resume        # continue after a crash
  msmem generate grasps --out /tmp/tiny --preset tiny     # 4 scenes, seconds
  msmem generate grasps --out data/grasps_small --preset small   # FE-vMF's data (small preset)
  msmem generate grasps --bench --scenes 6                # scenes/hour on this device
  msmem generate grasps --out data/grasps --devices 4 --batch-scenes 16   # 4 local devices

Scaling out (`msmem_jax.distributed`): the batched JAX stages (view rendering, exact grasp collision
checks) shard their scene axis over a 1-D mesh of the local devices (``--devices``, default all);
``--batch-scenes`` scenes go through them together. The data are the same for any device count and
batch size. Several hosts: start one process per host with ``--distributed`` and
``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID`` set (see the README); each
process writes only its block of shards and process 0 merges the manifests at the end. Without
`jax.distributed` (e.g. a scheduler's job array), ``--process-index i --process-count n`` runs part
``i`` of ``n`` and ``--merge`` folds the finished parts into the manifest.

The dataset layout and its guarantees are those of `msmem_jax.data.shards`; what an example holds is
documented in `msmem_jax.data.grasp_data`. Shard ``i`` is a pure function of ``(--seed, i)`` and the
config, so a resumed job writes the same bytes a clean run would. The object-frame antipodal grasps
(1e5 per class by default) are computed once and cached under ``<out>/antipodal``.

``--bench`` times the job on a throwaway folder: the antipodal tables and the first (compiling) shard
are reported separately, then the steady-state scenes/hour with a per-stage breakdown; it prints one
JSON line per measurement (and appends them to ``--bench-out`` when given).

Before any work (before JAX loads, outside ``--distributed``) the job refuses a ``--out`` that already
holds the dataset (or, for a part writer, its part) unless ``--resume``, and a ``--out`` or
``--bench-out`` it cannot write. Errors end with one line, ``msmem generate grasps: error: ...``, and exit
status 2 (unusable input) or 1 (another failure, e.g. another process writes ``--out``); MSMEM_DEBUG=1
shows the traceback (`msmem_jax._cli_errors`).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import sys
import tempfile
import time
from typing import Callable, Sequence

from msmem_jax import _cli_errors as errors
from msmem_jax.data import shards

COMMAND = "msmem generate grasps"


def _parser() -> argparse.ArgumentParser:
  """The job's argument parser (standard library only: building it and --help import nothing heavy)."""
  examples = "\n".join(line for line in __doc__.splitlines() if line.startswith("  msmem "))
  p = argparse.ArgumentParser(
      prog=COMMAND, formatter_class=argparse.RawDescriptionHelpFormatter,
      description=__doc__.split("\n")[0],
      epilog=f"examples:\n{examples}\n\nShard i is a pure function of (--seed, i) and the config: a resumed, "
             "sharded or\nmulti-process job writes the same bytes as a clean single-device run. Without --resume an\n"
             f"existing dataset in --out is refused before any work.\n\n{errors.HELP_EPILOG}")
  p.add_argument("--out", help="dataset folder (required unless --bench)")
  p.add_argument("--scenes", type=int, default=None, help="number of scenes (default: the preset's)")
  p.add_argument("--seed", type=int, default=3000,
                 help="job seed; training data use seeds >= 1000, evaluation scenes seeds below 1000 (default: "
                      "%(default)s, apart from the maps data's 1000 and 2000)")
  p.add_argument("--shard-size", type=int, default=None, help="scenes per shard (default: the preset's)")
  p.add_argument("--preset", choices=("default", "tiny", "small"), default="default",
                 help="default: App. C sizes (4000 scenes); tiny: 4 scenes, 1 cm grid, seconds; small: FE-vMF's "
                      "training data for the small episode preset (UGS's surface points and their belief features, "
                      "1000 scenes) (default: %(default)s)")
  p.add_argument("--resume", action="store_true", help="continue the job in --out (keeps valid shards)")
  p.add_argument("--source", choices=("views", "fpp"), default=None, help="point source (default: views)")
  p.add_argument("--no-progress", action="store_true", help="no progress bar")
  p.add_argument("--jax-cache", default=None, help="persistent JAX compilation cache folder (default: none)")
  p.add_argument("--bench", action="store_true", help="measure scenes/hour instead of writing --out")
  p.add_argument("--bench-out", default=None, help="append the benchmark's JSON lines to this file (default: none)")
  p.add_argument("--devices", type=int, default=None,
                 help="shard the batched stages over the first N local devices (default: all)")
  p.add_argument("--batch-scenes", type=int, default=None,
                 help="scenes rendered and collision-checked together (default: a shard's scenes)")
  p.add_argument("--distributed", action="store_true",
                 help="start jax.distributed from JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID")
  p.add_argument("--process-index", type=int, default=None, metavar="I",
                 help="write part I of --process-count, without jax.distributed (default: none, one writer)")
  p.add_argument("--process-count", type=int, default=None, metavar="N",
                 help="number of independent writer processes (default: none, one writer)")
  p.add_argument("--merge", action="store_true", help="merge the part manifests in --out and exit")
  return p


def config_from_args(args):
  """The `GraspDataConfig` of parsed arguments."""
  from msmem_jax.data.grasp_data import GraspDataConfig  # pylint: disable=import-outside-toplevel

  over = {}
  if args.scenes is not None:
    over["num_scenes"] = args.scenes
  if args.shard_size is not None:
    over["shard_size"] = args.shard_size
  if args.source is not None:
    over["source"] = args.source
  if args.preset == "small":  # the small episode preset's FE-vMF data (msmem_jax.configs)
    import dataclasses  # pylint: disable=import-outside-toplevel

    from msmem_jax import configs  # pylint: disable=import-outside-toplevel

    return dataclasses.replace(configs.get("small").grasp_data, **over)
  return GraspDataConfig.preset(args.preset, **over)


def _device() -> str:
  import jax  # pylint: disable=import-outside-toplevel

  d = jax.devices()[0]
  return f"{d.platform}:{getattr(d, 'device_kind', d.platform)}"


def _emit(rows: list[dict], path: str | None) -> None:
  for r in rows:
    line = json.dumps(r, sort_keys=True)
    print(line)
    if path:
      with open(path, "a") as f:
        f.write(line + "\n")


def bench(args, collision_fn: Callable | None = None) -> list[dict]:
  """Time the job: antipodal tables, the first (compiling) shard, then steady-state scenes/hour."""
  import jax  # pylint: disable=import-outside-toplevel

  from msmem_jax.data import grasp_data as gd  # pylint: disable=import-outside-toplevel

  over = dict(num_scenes=args.scenes or 6)
  over["shard_size"] = args.shard_size or 1
  if args.source:
    over["source"] = args.source
  cfg = gd.GraspDataConfig.preset(args.preset, **over)
  from msmem_jax import distributed  # pylint: disable=import-outside-toplevel

  mesh = distributed.default_mesh(devices=args.devices)
  root = args.out or tempfile.mkdtemp(prefix="msmem-grasp-bench-")
  cache = os.path.join(root, "antipodal")
  t0 = time.perf_counter()
  res = gd.build_resources(args.seed, cfg, collision_fn=collision_fn, cache_dir=cache)
  t_table = time.perf_counter() - t0
  per_class = {int(k): len(v) for k, v in res.table.items()}
  timings: dict = {}
  t0 = time.perf_counter()
  first = gd.make_shard(0, args.seed, cfg, res, {}, mesh=mesh, batch_scenes=args.batch_scenes)
  t_first = time.perf_counter() - t0
  n_first = len(first["scene_index"])
  t0 = time.perf_counter()
  done, shapes, stats = 0, {}, dict(points=[], positives=[], gt=[], free=[], checked=[], candidates=[])
  for i in range(1, cfg.num_shards):
    sh = gd.make_shard(i, args.seed, cfg, res, timings, mesh=mesh, batch_scenes=args.batch_scenes)
    done += len(sh["scene_index"])
    shapes = {k: [list(v.shape[1:]), v.dtype.str] for k, v in sh.items()}
    stats["points"] += sh["point_mask"].sum(1).tolist()
    stats["positives"] += sh["q"].sum(1).tolist()
    stats["gt"] += sh["gt_mask"].sum(1).tolist()
    stats["free"] += sh["num_free"].tolist()
    stats["checked"] += sh["num_checked"].tolist()
    stats["candidates"] += sh["num_candidates"].tolist()
  t_steady = time.perf_counter() - t0
  if args.out is None:
    shutil.rmtree(root, ignore_errors=True)
  import numpy as np  # pylint: disable=import-outside-toplevel

  common = dict(device=_device(), preset=args.preset, source=cfg.source, jax=jax.__version__,
                date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                cpu_count=os.cpu_count(), devices=distributed.mesh_size(mesh),
                batch_scenes=args.batch_scenes or cfg.shard_size)
  rows = [dict(name="grasp_data_antipodal_tables", seconds=t_table, grasps_per_class=per_class,
               num_grasps_config=cfg.antipodal.num_grasps, **common),
          dict(name="grasp_data_first_shard", seconds=t_first, scenes=n_first,
               note="includes jit compilation of the renderer and the collision check", **common)]
  if done:
    mean = {k: float(np.mean(v)) for k, v in stats.items() if v}
    rows.append(dict(name="grasp_data_scenes_per_hour", scenes=done, seconds=t_steady,
                     scenes_per_hour=3600.0 * done / max(t_steady, 1e-9),
                     stage_seconds_per_scene={k: v / done for k, v in timings.items()}, per_scene_mean=mean,
                     example_shapes=shapes, **common))
  _emit(rows, args.bench_out)
  return rows


def main(argv: Sequence[str] | None = None, collision_fn: Callable | None = None) -> int:
  """Entry point (``msmem generate grasps``); returns the exit status (0; 2 unusable input; 1 another failure:
  `msmem_jax._cli_errors`, whose MSMEM_DEBUG=1 re-raises instead).

  Args:
    argv: command-line arguments (default ``sys.argv[1:]``).
    collision_fn: replace the exact collision check (library use and tests; not on the command line).
  """
  return errors.guarded(COMMAND, _main, argv, collision_fn)


def _refuse_existing(out: str, part: tuple[int, int] | None, resume: bool) -> None:
  """Refuse, before any work, a ``--out`` that holds this job's dataset (or part) without ``--resume``."""
  found = shards.existing_manifests(out, part)
  if found and not resume:
    raise errors.UsageError(errors.dataset_exists(out, found))


def _main(argv: Sequence[str] | None, collision_fn: Callable | None) -> int:
  p = _parser()
  args = p.parse_args(argv)
  for name in ("scenes", "shard_size", "devices", "batch_scenes", "process_count"):
    v = getattr(args, name)
    if v is not None and v < 1:
      p.error(f"--{name.replace('_', '-')} must be a positive integer, got {v}")
  if (args.process_index is None) != (args.process_count is None):
    p.error("--process-index and --process-count go together")
  if args.process_index is not None and not 0 <= args.process_index < args.process_count:
    p.error(f"--process-index must lie in 0..{args.process_count - 1}, got {args.process_index}")
  if args.distributed and args.process_index is not None:
    p.error("--distributed takes the process index and count from jax.distributed; drop --process-*")
  if args.merge and not args.out:
    p.error("--merge needs --out")
  if not (args.out or args.bench):
    p.error("--out is required (or use --bench)")
  writes = not (args.bench or args.merge)  # a generation job into --out
  process = None if args.process_index is None else (args.process_index, args.process_count)
  if writes and not args.distributed:  # before JAX loads; under jax.distributed the part is known below
    _refuse_existing(args.out, process, args.resume)
  if args.out and not args.merge:
    errors.writable_dir(args.out, "--out")
  if args.bench_out:
    errors.writable_file(args.bench_out, "--bench-out")
  if args.jax_cache:
    import jax  # pylint: disable=import-outside-toplevel

    jax.config.update("jax_compilation_cache_dir", args.jax_cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  if args.distributed:
    import jax  # pylint: disable=import-outside-toplevel

    from msmem_jax.distributed import initialize_distributed  # pylint: disable=import-outside-toplevel

    initialize_distributed()  # a ValueError (bad environment) is the user's: one line, status 2
    if writes:
      count = jax.process_count()
      _refuse_existing(args.out, (jax.process_index(), count) if count > 1 else None, args.resume)
  try:
    return _run(p, args, process, collision_fn)
  except shards.DatasetExists as e:  # raced by another writer since the check above
    raise errors.UsageError(errors.dataset_exists(args.out, e.found)) from None
  except shards.DatasetBusy:
    return errors.fail(COMMAND, errors.dataset_busy(args.out), 1)


def _run(p: argparse.ArgumentParser, args, process: tuple[int, int] | None, collision_fn: Callable | None) -> int:
  """The job of checked arguments: --merge, --bench or the generation."""
  if args.merge:
    man = shards.merge_parts(args.out)
    print(json.dumps(dict(out=args.out, complete=man["complete"], shards=len(man["shards"]),
                          num_shards=man["num_shards"], scenes=man["num_examples"])))
    return 0
  if args.devices is not None:
    import jax  # pylint: disable=import-outside-toplevel

    if args.devices > len(jax.local_devices()):
      p.error(f"--devices {args.devices}: only {len(jax.local_devices())} local devices "
              f"(on CPU, set XLA_FLAGS=--xla_force_host_platform_device_count=N)")
  if args.bench:
    bench(args, collision_fn)
    return 0
  from msmem_jax import distributed  # pylint: disable=import-outside-toplevel
  from msmem_jax.data.grasp_data import generate_grasp_data  # pylint: disable=import-outside-toplevel

  cfg = config_from_args(args)
  man = generate_grasp_data(args.out, cfg, seed=args.seed, resume=args.resume, progress=not args.no_progress,
                            collision_fn=collision_fn, mesh=distributed.default_mesh(devices=args.devices),
                            batch_scenes=args.batch_scenes, process=process)
  print(json.dumps(dict(out=args.out, complete=man["complete"], shards=len(man["shards"]),
                        num_shards=man["num_shards"], scenes=man["num_examples"], resumed=man.get("resumed", 0),
                        **({"part": man["part"]} if "part" in man else {}))))
  return 0


if __name__ == "__main__":
  sys.exit(main())
