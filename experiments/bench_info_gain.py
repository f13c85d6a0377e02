"""Benchmark: all-view occlusion-aware IG (300 views × 80×60 rays on the `paper` grid).

Measures, in one process:
  * msmem_jax `all_view_gains` (jitted) for 1 belief and for a batch of candidate beliefs, with the
    ``dense`` and ``wavefront`` marching strategies;
  * a vectorised numpy MEM-style reference (fixed 2 mm depth samples, duplicate removal, cumprod) on a
    subset of views, extrapolated linearly to all views (its cost is exactly linear in views);
and prints a table plus JSON lines (name, device, sizes, median seconds, ratio vs the reference).

The belief is realistic rather than random: a synthetic box shelf observed from a few views with the
geometric observation update, so rays stop at surfaces and pass through observed free space.

  python experiments/bench_info_gain.py                    # paper grid, 300 × 4800 rays
  python experiments/bench_info_gain.py --quick            # small grid, fewer repeats
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from experiments.bench_common import device_name  # noqa: E402,F401  (other scripts import it from here)
from msmem_jax.belief import Belief, expected_occupancy, integrate_observation, uniform_prior  # noqa: E402
from msmem_jax.geometry import GridSpec, Intrinsics, ViewPool  # noqa: E402
from msmem_jax.info_gain import IGParams, all_view_gains, all_view_gains_batch  # noqa: E402
from msmem_jax.testing.reference_numpy import mem_style_view_gains  # noqa: E402
from msmem_jax.testing.synthetic import random_box_world, render_depth  # noqa: E402


def timed(fn, *args, repeats: int):
  out = fn(*args)
  jax.block_until_ready(out)  # compile + warm-up
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t)
  return statistics.median(times), out


def make_beliefs(grid: GridSpec, n: int, seed: int, views=(245, 45, 145)):
  """A belief from a few views of a box shelf, plus ``n − 1`` variants with one object region reset."""
  intr = Intrinsics.mem()
  pool = ViewPool.default(stride=4, intrinsics=intr)
  world = random_box_world(seed, n_objects=10, n_classes=6)
  b = uniform_prior(grid, 6)
  obs = jax.jit(integrate_observation, static_argnames=("intrinsics", "grid", "params", "stride"))
  for v in views:
    depth, labels = render_depth(world, intr, pool.poses[v], 4)
    b = obs(b, depth, labels, intr, pool.poses[v], grid, stride=4)
  beliefs = [b]
  rng = np.random.default_rng(seed)
  lo, hi = np.asarray(world.lower), np.asarray(world.upper)
  c = np.asarray(grid.voxel_centers())
  for i in range(n - 1):
    j = 5 + rng.integers(0, len(lo) - 5)  # an object (the first 5 boxes are the shelf)
    m = np.all((c >= lo[j] - 0.02) & (c <= hi[j] + 0.02), -1)
    occ = np.array(b.occupancy)
    occ[m] = 1.0  # back to the prior: what a removal predictor would leave there
    beliefs.append(Belief(jnp.asarray(occ), b.semantic))
  return beliefs


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--preset", default="paper")
  ap.add_argument("--stride", type=int, default=8, help="pixel stride on 640×480 (8 → 80×60 rays)")
  ap.add_argument("--candidates", default="1,16", help="comma-separated candidate-belief batch sizes")
  ap.add_argument("--ref-views", type=int, default=12, help="views timed for the numpy reference")
  ap.add_argument("--repeats", type=int, default=5)
  ap.add_argument("--strategies", default="dense,wavefront")
  ap.add_argument("--unroll", type=int, default=4)
  ap.add_argument("--lanes", type=int, default=32768)
  ap.add_argument("--block", type=int, default=128, help="rays per kernel instance (pallas)")
  ap.add_argument("--kernel-unroll", type=int, default=8, help="steps between termination checks (pallas)")
  ap.add_argument("--view-chunk", type=int, default=0, help="views per loop for the dense strategy (0 = all)")
  ap.add_argument("--fixed-trip", action="store_true", help="dense: fixed-trip loop instead of early exit")
  ap.add_argument("--skip-reference", action="store_true", help="skip the numpy reference (no ratio)")
  ap.add_argument("--out", default="", help="append JSON lines here")
  ap.add_argument("--quick", action="store_true", help="small grid, stride 16, few repeats")
  ap.add_argument("--seed", type=int, default=0)
  args = ap.parse_args(argv)
  if args.quick:
    args.preset, args.stride, args.repeats, args.ref_views, args.candidates = "small", 16, 2, 4, "1,4"

  grid = GridSpec.preset(args.preset)
  pool = ViewPool.default(stride=args.stride)
  sizes = [int(s) for s in args.candidates.split(",")]
  beliefs = make_beliefs(grid, max(sizes), args.seed)
  probs = jnp.stack([expected_occupancy(b) for b in beliefs])
  dev = device_name()
  rows = []

  # numpy MEM-style reference on a subset of views (linear in views)
  ref_idx = np.linspace(0, pool.num_views - 1, args.ref_views).astype(int)
  o, d, f = (np.asarray(x)[ref_idx] for x in (pool.origins, pool.directions, pool.depth_factor))
  p0 = np.asarray(probs[0])
  t = time.perf_counter()
  n_ref = 1 if args.skip_reference else len(ref_idx)
  ref_gains = mem_style_view_gains(p0, o[:n_ref], d[:n_ref], f[:n_ref], grid.lower, grid.voxel_size) * IGParams().scale
  ref_per_view = (time.perf_counter() - t) / n_ref
  if args.skip_reference:
    ref_idx = ref_idx[:1]
  ref_s = ref_per_view * pool.num_views
  rows.append(dict(name="ig_numpy_mem_reference", device=f"cpu ({platform.machine()})", candidates=1,
                   views=pool.num_views, rays=pool.rays_per_view, grid=list(grid.shape),
                   median_s=ref_s, per_belief_s=ref_s, ratio=1.0,
                   note=f"timed on {n_ref} views, x{pool.num_views / n_ref:.0f} extrapolated"))

  first_gains = None  # per-view IG of the first strategy, to check that the others agree
  for strategy in args.strategies.split(","):
    params = IGParams(strategy=strategy, unroll=args.unroll, lanes=args.lanes, block=args.block,
                      kernel_unroll=args.kernel_unroll,
                      view_chunk=args.view_chunk or None, early_exit=not args.fixed_trip,
                      reference_rays=None, reference_voxel=None)  # raw units, as the per-voxel reference
    one = jax.jit(all_view_gains, static_argnames=("grid", "params"))
    batch = jax.jit(all_view_gains_batch, static_argnames=("grid", "params"))
    for n in sizes:
      t = time.perf_counter()
      if n == 1:
        med, gains = timed(lambda p: one(p, pool, grid, params), probs[0], repeats=args.repeats)
        mine = np.asarray(gains)[ref_idx]
      else:
        med, gains = timed(lambda p: batch(p, pool, grid, params), probs[:n], repeats=args.repeats)
      first = time.perf_counter() - t - med * args.repeats
      row = dict(name=f"ig_jax_{strategy}" + ("_fixed" if args.fixed_trip and strategy == "dense" else ""),
                 device=dev, candidates=n, views=pool.num_views,
                 rays=pool.rays_per_view, grid=list(grid.shape), median_s=med, per_belief_s=med / n,
                 ratio=ref_s / (med / n), compile_s=round(first, 2), unroll=args.unroll,
                 lanes=args.lanes if strategy == "wavefront" else None,
                 block=args.block if strategy == "pallas" else None,
                 kernel_unroll=args.kernel_unroll if strategy == "pallas" else None, jax=jax.__version__)
      if n == 1:
        full = np.asarray(gains)
        first_gains = full if first_gains is None else first_gains
        row["max_rel_diff_vs_first"] = float(np.max(np.abs(full - first_gains) / np.maximum(np.abs(first_gains), 1e-6)))
        row["agreement_vs_mem_style"] = dict(
            corr=float(np.corrcoef(mine, ref_gains)[0, 1]),
            median_rel_diff=float(np.median(np.abs(mine - ref_gains) / np.maximum(np.abs(ref_gains), 1e-9))))
      rows.append(row)

  # all strategies compute the same function: report their largest disagreement on the single belief
  singles = {r["name"]: r for r in rows if r["candidates"] == 1 and r["name"].startswith("ig_jax")}
  if len(singles) > 1:
    print("strategies agree: max |rel diff| of per-view IG = "
          f"{max(r['max_rel_diff_vs_first'] for r in singles.values()):.2e}")

  print(f"\nall-view IG: {pool.num_views} views × {pool.rays_per_view} rays, grid {grid.shape} "
        f"({grid.voxel_size * 1000:.0f} mm), device {dev}, jax {jax.__version__}")
  print(f"{'method':<24} {'cands':>5} {'total s':>10} {'per belief':>12} {'vs numpy':>9}")
  for r in rows:
    print(f"{r['name']:<24} {r['candidates']:>5} {r['median_s']:>10.4f} {r['per_belief_s'] * 1e3:>10.2f}ms "
          f"{r['ratio']:>8.1f}x")
  for r in rows:
    if "agreement_vs_mem_style" in r:
      a = r["agreement_vs_mem_style"]
      print(f"{r['name']}: per-view IG vs MEM-style sampling: corr {a['corr']:.4f}, "
            f"median |rel diff| {a['median_rel_diff']:.3%}")
  stamp = time.strftime("%Y-%m-%d")
  lines = [json.dumps(dict(r, date=stamp)) for r in rows]
  for line in lines:
    print(line)
  if args.out:
    with open(args.out, "a") as fh:
      fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
  main()
