"""The ``msmem`` command line.

``msmem run`` currently runs the functional-core demo: an active-vision mapping loop in a synthetic box
shelf (analytic renderer, geometric observation update, two-step VPP view selection), printing the
per-step metrics and the best next view's two-step utility (its DOIG: for a view action DOIG = OIG =
VPP), and writing figures. It becomes the full MS-MEM episode once the simulator and planner land.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _configure_jax(cache_dir: str | None):
  import jax

  if cache_dir:
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def run_demo(preset: str = "small", seed: int = 0, steps: int = 4, stride: int = 16, top_k: int = 4,
             obs_stride: int = 4, out: str | None = "runs/demo", quiet: bool = False) -> dict:
  """The demo mapping loop; returns a summary dict (also written to ``out/summary.json``)."""
  import jax
  import jax.numpy as jnp
  import numpy as np
  from tqdm import tqdm

  from msmem_jax.belief import ObservationParams, estimated_class, expected_occupancy, integrate_observation, uniform_prior
  from msmem_jax.geometry import GridSpec, Intrinsics, ViewPool
  from msmem_jax.info_gain import IGParams, vpp
  from msmem_jax.testing.synthetic import random_box_world, render_depth

  grid = GridSpec.preset(preset)
  intr = Intrinsics.mem()
  pool = ViewPool.default(stride=stride, intrinsics=intr)
  n_classes = 6
  world = random_box_world(seed, n_objects=8, n_classes=n_classes)
  gt = _box_ground_truth(world, grid)
  ig_params = IGParams()
  obs_params = ObservationParams()
  plan = jax.jit(vpp, static_argnames=("grid", "params", "top_k", "mode", "obs_params"))
  observe = jax.jit(integrate_observation, static_argnames=("intrinsics", "grid", "params", "stride"))

  belief = uniform_prior(grid, n_classes)
  visited = np.zeros(pool.num_views, bool)
  view = pool.num_views - 50 - 5  # start from the middle block's centre column
  log = []
  t0 = time.time()
  bar = tqdm(range(steps), desc="mapping", disable=quiet, unit="view")
  for step in bar:
    depth, labels = render_depth(world, intr, pool.poses[view], obs_stride)
    belief = observe(belief, depth, labels, intr, pool.poses[view], grid, obs_params, obs_stride)
    visited[view] = True
    res = plan(belief, pool, grid, ig_params, top_k=top_k, mode="frustum", exclude=jnp.asarray(visited))
    iou = _occupancy_iou(np.asarray(expected_occupancy(belief)) > 0.5, gt)
    log.append(dict(step=step, view=int(view), occupancy_iou=iou, next_view=int(res.best_view),
                    next_ig=float(res.first[res.best_view]), next_two_step=float(res.value)))
    bar.set_postfix(iou=f"{iou:.3f}", next=int(res.best_view))
    view = int(res.best_view)
  elapsed = time.time() - t0

  summary = dict(preset=preset, seed=seed, grid=list(grid.shape), views=pool.num_views,
                 rays_per_view=pool.rays_per_view, steps=log, best_view=int(res.best_view),
                 best_view_follow_up=int(res.best_follow_up), best_view_ig=float(res.first[res.best_view]),
                 best_view_doig=float(res.value), seconds=elapsed)
  if not quiet:
    print(f"\n{'step':>4} {'view':>5} {'occ IoU':>8} {'next':>5} {'IG(next)':>9} {'2-step':>8}")
    for r in log:
      print(f"{r['step']:>4} {r['view']:>5} {r['occupancy_iou']:>8.3f} {r['next_view']:>5} {r['next_ig']:>9.3f} "
            f"{r['next_two_step']:>8.3f}")
    print(f"\nbest next view {summary['best_view']} (follow-up {summary['best_view_follow_up']}): "
          f"IG = {summary['best_view_ig']:.3f}, DOIG (two-step VPP) = {summary['best_view_doig']:.3f}")
    print(f"{steps} steps in {elapsed:.1f} s on {jax.default_backend()}")
  if out:
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "summary.json"), "w") as f:
      json.dump(summary, f, indent=2)
    _figures(out, grid, belief, gt, np.asarray(res.first), visited, estimated_class)
    if not quiet:
      print(f"wrote {out}/summary.json and {out}/belief.png")
  return summary


def _box_ground_truth(world, grid):
  import numpy as np

  c = np.asarray(grid.voxel_centers())
  lo, hi, lab = (np.asarray(x) for x in (world.lower, world.upper, world.label))
  occ = np.zeros(grid.shape, bool)
  for a, b, l in zip(lo, hi, lab):
    if l > 0:
      occ |= np.all((c >= a) & (c <= b), axis=-1)
  return occ


def _occupancy_iou(pred, gt):
  import numpy as np

  ious = [np.sum(pred & gt) / max(np.sum(pred | gt), 1), np.sum(~pred & ~gt) / max(np.sum(~pred | ~gt), 1)]
  return float(np.mean(ious))


def _figures(out, grid, belief, gt, first_gains, visited, estimated_class):
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  import numpy as np

  from msmem_jax.belief import expected_occupancy

  prob = np.asarray(expected_occupancy(belief))
  k = min(grid.shape[2] - 1, int(0.05 / grid.voxel_size))
  ext = [grid.lower[0], grid.upper[0], grid.lower[1], grid.upper[1]]
  fig, ax = plt.subplots(1, 4, figsize=(18, 4))
  ax[0].imshow(prob[:, :, k].T, origin="lower", extent=ext, vmin=0, vmax=1, cmap="viridis")
  ax[0].set_title(f"E[occupancy] at z = {(k + 0.5) * grid.voxel_size:.3f} m")
  ax[1].imshow(gt.any(-1).T, origin="lower", extent=ext, cmap="gray_r")
  ax[1].set_title("ground-truth footprint")
  ax[2].imshow(np.asarray(estimated_class(belief)).T, origin="lower", extent=ext, cmap="tab10", interpolation="nearest")
  ax[2].set_title("estimated class (top-down)")
  g = np.where(visited, np.nan, first_gains).reshape(-1, 10, 10)
  ax[3].imshow(np.concatenate(list(g.transpose(0, 2, 1)[:, ::-1]), axis=1), cmap="magma")
  ax[3].set_title("IG per view (3 targets × 10 × 10; visited blank)")
  for a in ax[:3]:
    a.set_xlabel("x (m)")
    a.set_ylabel("y (m, into the shelf)")
  ax[3].axis("off")
  fig.tight_layout()
  fig.savefig(os.path.join(out, "belief.png"), dpi=90)
  plt.close(fig)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="msmem", description=__doc__.split("\n\n")[0])
  sub = parser.add_subparsers(dest="command", required=True)
  r = sub.add_parser("run", help="run the mapping demo on embedded defaults")
  r.add_argument("--preset", default="small", help="grid preset: small (1 cm, CPU) or paper (5 mm)")
  r.add_argument("--seed", type=int, default=0)
  r.add_argument("--steps", type=int, default=4, help="views to observe")
  r.add_argument("--stride", type=int, default=16, help="IG ray stride on the 640×480 camera (8 = MEM's 80×60)")
  r.add_argument("--top-k", type=int, default=4, help="first views evaluated two steps deep")
  r.add_argument("--out", default="runs/demo", help="output folder for summary.json and figures ('' = none)")
  r.add_argument("--cache", default=os.path.expanduser("~/.cache/msmem_jax/jax"), help="JAX compilation cache")
  r.add_argument("--quiet", action="store_true")
  g = sub.add_parser("generate", help="data-generation jobs (sharded, atomic, resumable)")
  g.add_argument("dataset", choices=("grasps",), help="grasps: the FE-vMF training data (MS-MEM App. C)")
  g.add_argument("job_args", nargs=argparse.REMAINDER, help="job options (msmem generate grasps --help)")
  if argv is None:
    argv = sys.argv[1:]
  if len(argv) >= 2 and argv[0] == "generate" and argv[1] == "grasps":
    from msmem_jax.data.generate_cli import main as generate_grasps

    return generate_grasps(list(argv[2:]))
  args = parser.parse_args(argv)
  if args.command == "run":
    _configure_jax(args.cache)
    run_demo(args.preset, args.seed, args.steps, args.stride, args.top_k, out=args.out or None, quiet=args.quiet)
  return 0


if __name__ == "__main__":
  sys.exit(main())
