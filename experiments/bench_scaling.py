"""Benchmark: scale-out of the grasp-data job's batched JAX stages over 1, 2, 4, 8 devices (`msmem_jax.distributed`).

The same ``--scenes`` scenes (seeded, sampled once) go through each stage for every device count (strong
scaling); the median of ``--reps`` timed calls is reported, compilation excluded (its time is listed):

  * ``render`` — every view of every scene ((scene, view) pairs sharded over the devices,
    ``render_batch`` pairs per device per call): scenes/s and rays/s;
  * ``check`` — one round of exact gripper collision checks, ``check_batch`` grasps for each scene
    (scenes sharded over the devices, one at a time per device): scenes/s and grasps/s;
  * ``shard`` — the whole `grasp_data.make_shard` of those scenes, host stages included (scene sampling,
    point clouds, candidate draws and the numpy prefilter, labels run on the host and do not scale).

Speed-up = rate / rate on 1 device (same process); efficiency = speed-up / devices. Each device count's
outputs are compared with 1 device's (``identical``: bit-equal render images, check flags, shard bytes).

Device counts above the local device count are skipped. On CPU, fake devices come from a flag that must
be set before JAX starts; they share the machine's cores, so on CPU the efficiency measures sharding
overhead, not speed-up:

  XLA_FLAGS=--xla_force_host_platform_device_count=8 python experiments/bench_scaling.py --quick
  python experiments/bench_scaling.py --preset default --scenes 64 --out bench.jsonl      # a multi-GPU host

Prints a table and appends one JSON line per (stage, devices) to ``--out``.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from msmem_jax import distributed as D  # noqa: E402
from msmem_jax.data import grasp_data as gd  # noqa: E402
from msmem_jax.data import scene_grasps as sg  # noqa: E402
from msmem_jax.data.shards import npz_bytes  # noqa: E402


def device_name() -> str:
  d = jax.local_devices()[0]
  if d.platform == "cpu":
    return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, fake devices)"
  return f"{d.platform} ({getattr(d, 'device_kind', d.platform)})"


def _ints(text: str) -> list[int]:
  return [int(v) for v in text.split(",") if v.strip()]


def _timed(fn, reps: int):
  t0 = time.perf_counter()
  out = fn()
  first = time.perf_counter() - t0
  ts = []
  for _ in range(reps):
    t0 = time.perf_counter()
    out = fn()
    ts.append(time.perf_counter() - t0)
  return out, statistics.median(ts), first


def _inputs(cfg: gd.GraspDataConfig, res: gd.GraspResources, seed: int):
  """Scenes, (scene, view) pairs and one check request per scene, made on the host once (as `make_shard` does)."""
  lib, shelf = res.library, res.shelf
  pool = gd._pool(cfg.view_stride)  # pylint: disable=protected-access
  idx = list(cfg.shard_scenes(0))
  scenes = [gd._sample(seed, j, cfg, lib, shelf) for j in idx]  # pylint: disable=protected-access
  views = []
  for j in idx:
    rng = gd.scene_rng(seed, j)
    k = int(rng.integers(cfg.num_views[0], cfg.num_views[1] + 1))
    views.append(np.sort(rng.choice(pool.num_views, k, replace=False)))
  pairs = np.array([(s, v) for s, vs in enumerate(views) for v in vs], np.int64)
  requests = []
  for j, scene in zip(idx, scenes):  # the first exact-check batch each scene's search asks for
    rng = gd.scene_rng(seed, j, 1)
    requests.append(next(sg._ground_truth_steps(scene, res.table, rng, cfg, lib, shelf)))  # pylint: disable=protected-access
  return scenes, pairs, requests


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--devices", default="1,2,4,8", help="comma list of device counts (default 1,2,4,8)")
  ap.add_argument("--scenes", type=int, default=None, help="scenes per stage (default 8 quick, 32)")
  ap.add_argument("--preset", choices=("tiny", "default"), default=None,
                  help="GraspDataConfig preset (default: tiny on CPU, default on GPU)")
  ap.add_argument("--stages", default="render,check,shard", help="comma list of stages")
  ap.add_argument("--reps", type=int, default=None, help="timed repeats (default 3 quick, 5)")
  ap.add_argument("--quick", action="store_true", help="small sizes (a few minutes on a 2-core CPU)")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--out", default=None, help="append JSON lines here")
  ap.add_argument("--cache-dir", default=os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
  args = ap.parse_args(argv)

  jax.config.update("jax_compilation_cache_dir", os.path.abspath(args.cache_dir))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
  gpu = jax.default_backend() != "cpu"
  preset = args.preset or ("default" if gpu else "tiny")
  n_scenes = args.scenes or (8 if args.quick else 32)
  reps = args.reps or (3 if args.quick else 5)
  stages = [s for s in args.stages.split(",") if s]
  for s in stages:
    if s not in ("render", "check", "shard"):
      ap.error(f"unknown stage {s!r}")
  have = len(jax.local_devices())
  counts = [d for d in _ints(args.devices) if d <= have]
  skipped = [d for d in _ints(args.devices) if d > have]
  if not counts or counts[0] != 1:
    counts = [1] + [d for d in counts if d != 1]  # the reference
  cfg = gd.GraspDataConfig.preset(preset, num_scenes=n_scenes, shard_size=n_scenes)
  device = device_name()
  print(f"device: {device}; {have} local devices; jax {jax.__version__}; preset {preset}, {n_scenes} scenes, "
        f"view stride {cfg.view_stride}, check batch {cfg.check_batch}")
  if skipped:
    print(f"skipping device counts {skipped} (only {have} local devices"
          + ("; set XLA_FLAGS=--xla_force_host_platform_device_count=N before JAX starts)" if not gpu else ")"))
  res = gd.build_resources(args.seed, cfg)
  scenes, pairs, requests = _inputs(cfg, res, args.seed)
  pool = gd._pool(cfg.view_stride)  # pylint: disable=protected-access
  rays_per_view = pool.rays_per_view
  lib, shelf = res.library, res.shelf
  ccfg = sg._collision_config(cfg)  # pylint: disable=protected-access
  host_scenes = [jax.tree.map(np.asarray, s) for s in scenes]

  rows, ref_out, ref_rate = [], {}, {}
  for d in counts:
    mesh = D.default_mesh(devices=d)
    for stage in stages:
      if stage == "render":
        def fn(mesh=mesh):
          return gd._render_pairs(scenes, pairs, pool, cfg, lib, shelf, mesh)  # pylint: disable=protected-access
        work = dict(pairs=len(pairs), rays=len(pairs) * rays_per_view)
      elif stage == "check":
        checker = sg._sharded_checker(lib, shelf, cfg.antipodal.gripper, ccfg, mesh)  # pylint: disable=protected-access
        per_dev = -(-n_scenes // d)
        w = per_dev * d
        j = np.arange(n_scenes)
        order = (j % d) * per_dev + j // d  # scenes dealt round-robin, as batch_ground_truth does
        src = np.full(w, n_scenes - 1)
        src[order] = j
        active = np.zeros(w, bool)
        active[order] = True
        tree = (active, jax.tree.map(lambda *x: np.stack(x), *[host_scenes[b] for b in src]),
                *[np.stack([requests[b][k] for b in src]) for k in range(3)])

        def fn(checker=checker, tree=tree, order=order):
          placed = D.shard_batch(tree, checker.mesh)
          return D.unshard(checker(*placed.tree))[order]
        work = dict(grasps=n_scenes * cfg.check_batch)
      else:
        def fn(mesh=mesh):
          return gd.make_shard(0, args.seed, cfg, res, mesh=mesh)
        work = {}
      out, med, first = _timed(fn, reps)
      if stage == "shard":
        digest = hashlib.sha256(npz_bytes(out)).hexdigest()
      else:
        digest = hashlib.sha256(b"".join(np.ascontiguousarray(np.nan_to_num(o, nan=-7.0)).tobytes()
                                         for o in (out if isinstance(out, tuple) else (out,)))).hexdigest()
      if d == 1:
        ref_out[stage], ref_rate[stage] = digest, n_scenes / med
      rate = n_scenes / med
      speedup = rate / ref_rate[stage]
      row = dict(name=f"scaling_{stage}", bench="bench_scaling", device=device, devices=d, preset=preset,
                 sizes=dict(scenes=n_scenes, **work), median_s=med, first_call_s=first, scenes_per_s=rate,
                 speedup_vs_1=speedup, efficiency=speedup / d, identical_to_1=digest == ref_out[stage],
                 jax=jax.__version__, cpu_count=os.cpu_count(), load_avg_1m=os.getloadavg()[0],
                 date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
      if "rays" in work:
        row["rays_per_s"] = work["rays"] / med
      if "grasps" in work:
        row["grasps_per_s"] = work["grasps"] / med
      rows.append(row)
      extra = (f"{row['rays_per_s'] / 1e6:8.2f} Mrays/s" if "rays_per_s" in row else
               f"{row['grasps_per_s']:8.0f} grasps/s" if "grasps_per_s" in row else " " * 15)
      print(f"{stage:7s} {d:3d} dev  {med * 1e3:10.1f} ms  {rate:9.2f} scenes/s  {extra}  speed-up {speedup:5.2f}  "
            f"eff {speedup / d:5.2f}  identical {row['identical_to_1']}  (first call {first:.1f} s)", flush=True)

  print(f"\n{'stage':7s} {'dev':>4s} {'median ms':>10s} {'scenes/s':>10s} {'speed-up':>9s} {'efficiency':>10s} "
        f"{'identical':>9s}")
  for r in rows:
    print(f"{r['name'][8:]:7s} {r['devices']:4d} {r['median_s'] * 1e3:10.1f} {r['scenes_per_s']:10.2f} "
          f"{r['speedup_vs_1']:9.2f} {r['efficiency']:10.2f} {str(r['identical_to_1']):>9s}")
  if args.out:
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "a") as f:
      for r in rows:
        f.write(json.dumps(r) + "\n")
    print(f"\nappended {len(rows)} JSON lines to {args.out}")
  return rows


if __name__ == "__main__":
  sys.exit(0 if main() else 1)
