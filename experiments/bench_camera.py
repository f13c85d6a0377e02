"""Benchmark the JAX depth/class renderer (`msmem_jax.sim.render`) against C MuJoCo's `mj_multiRay`.

Cases: one view at 80×60 and 640×480, the 300-view pool at 80×60, and 16 / 64 worlds × the pool. For each,
images/s and rays/s of the jitted JAX renderer (median of repeats, compile excluded), the time C
`mujoco.mj_multiRay` (one thread, same scenes and rays, this process) needs for the same images, the
ratio (C time / JAX time: > 1 means JAX is faster) and the agreement of the two (fraction of pixels whose
depth agrees to 1e-4 m, class mismatches where both hit). The C time of large cases is measured on a
subset of the images and scaled to all of them (``ref_s``; ``ref_images`` says how many were timed).

Prints a table and appends one JSON line per case and method to ``--out``. Runs unchanged on GPU.

  python experiments/bench_camera.py --quick              # ~1 min on a 2-core CPU
  python experiments/bench_camera.py --out bench.jsonl    # full sizes, all casting methods of the device
  python experiments/bench_camera.py --methods pallas --tiles 8x8,8x16,16x16   # kernel tile sizes (GPU)
  python experiments/bench_camera.py --cases pool300_640x480 --methods dense   # one case
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import sys
import time

import jax
import mujoco
import numpy as np

from msmem_jax.geometry import Intrinsics, ViewPool
from msmem_jax.geometry.camera import MEM_FAR
from msmem_jax.sim import render as R
from msmem_jax.sim.library import default_library
from msmem_jax.sim.mjcf import ModelConfig, build_model
from msmem_jax.sim.scene import SceneConfig, sample_scenes
from msmem_jax.sim.types import ShelfSpec


@dataclasses.dataclass(frozen=True)
class Case:
  name: str
  worlds: int  # 0: a single unbatched scene
  views: int
  stride: int  # of MEM's 640×480 camera: 8 → 80×60, 1 → 640×480


def _cases(quick: bool) -> list[Case]:
  if quick:
    return [Case("1view_80x60", 0, 1, 8), Case("1view_640x480", 0, 1, 1), Case("pool300_80x60", 0, 300, 8),
            Case("worlds16_x_20views_80x60", 16, 20, 8)]
  return [Case("1view_80x60", 0, 1, 8), Case("1view_640x480", 0, 1, 1), Case("pool300_80x60", 0, 300, 8),
          Case("pool300_640x480", 0, 300, 1), Case("worlds16_x_pool300_80x60", 16, 300, 8),
          Case("worlds64_x_pool300_80x60", 64, 300, 8)]


def _timed(fn, *args, reps: int):
  t0 = time.perf_counter()
  out = jax.block_until_ready(fn(*args))
  compile_s = time.perf_counter() - t0
  ts = []
  for _ in range(reps):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    ts.append(time.perf_counter() - t0)
  return out, float(np.median(ts)), float(np.min(ts)), compile_s


def _mj_reference(models, scenes_idx, views: ViewPool, images: list[tuple[int, int]], far: float):
  """C `mj_multiRay` depth/class images for (world, view) pairs, and the seconds spent in the ray calls."""
  out, spent = [], 0.0
  for w, v in images:
    m, d, label = models[scenes_idx[w]]
    dirs = np.ascontiguousarray(np.asarray(views.directions[v], np.float64)).ravel()
    n = dirs.size // 3
    geom, dist = np.zeros(n, np.int32), np.zeros(n)
    org = np.asarray(views.poses[v, :3, 3], np.float64)
    t0 = time.perf_counter()
    mujoco.mj_multiRay(m, d, org, dirs, None, True, -1, geom, dist, None, n, mujoco.mjMAXVAL)
    spent += time.perf_counter() - t0
    depth = np.where(geom >= 0, dist, np.inf) * np.asarray(views.depth_factor[v], np.float64)
    ok = depth <= far
    out.append((np.where(ok, depth, np.nan), np.where(ok, label[np.maximum(geom, 0)], -1)))
  return out, spent


def _mj_models(scenes, n: int, library):
  models = []
  for i in range(n):
    s = jax.tree.map(lambda x: x[i], scenes)
    m, layout = build_model(s, library, config=ModelConfig(gripper=None))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    label = np.zeros(m.ngeom, np.int32)  # shelf boards → 0
    for slot, g in enumerate(layout.geom):
      if g >= 0:
        label[g] = int(s.class_id[slot])
    models.append((m, d, label))
  return models


def _agreement(jax_imgs, ref_imgs):
  n_px = n_ok = n_both = n_mism = 0
  for (dj, cj), (dr, cr) in zip(jax_imgs, ref_imgs):
    dj, cj = np.asarray(dj).ravel(), np.asarray(cj).ravel()
    err = np.where(np.isnan(dj) & np.isnan(dr), 0.0, np.abs(dj - dr))
    err = np.where(np.isnan(err), np.inf, err)
    both = (cj >= 0) & (cr >= 0)
    n_px += err.size
    n_ok += int((err <= 1e-4).sum())
    n_both += int(both.sum())
    n_mism += int((both & (cj != cr)).sum())
  return n_ok / max(n_px, 1), n_mism, n_both


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--quick", action="store_true", help="small sizes (about a minute on a 2-core CPU)")
  ap.add_argument("--out", default=None, help="append JSON lines here")
  ap.add_argument("--methods", default=None,
                  help="comma list of casting methods (default: dense[,culled] on CPU, dense,culled,pallas on GPU)")
  ap.add_argument("--tiles", default=None,
                  help="comma list of tile shapes ROWSxCOLS to time each method with (default: CastConfig's)")
  ap.add_argument("--reps", type=int, default=None, help="timed repeats per case")
  ap.add_argument("--ref-images", type=int, default=None, help="images timed with mj_multiRay per case")
  ap.add_argument("--chunk-size", type=int, default=None, help="CastConfig.chunk_size (rays per lax.map step)")
  ap.add_argument("--cases", default=None, help="comma list of case names to run (default: all of the size)")
  ap.add_argument("--seed", type=int, default=0)
  args = ap.parse_args(argv)
  reps = args.reps or (3 if args.quick else 5)
  ref_images = args.ref_images or (30 if args.quick else 300)
  gpu = jax.default_backend() == "gpu"
  methods = args.methods.split(",") if args.methods else (
      ["dense"] if args.quick else ["dense", "culled"] + (["pallas"] if gpu else []))
  tiles = [tuple(int(v) for v in t.split("x")) for t in args.tiles.split(",")] if args.tiles else [None]
  configs = []
  for method in methods:
    for tile in tiles:
      cfg = R.CastConfig(method=method)
      cfg = cfg if tile is None else dataclasses.replace(cfg, tile_shape=tile)
      cfg = cfg if args.chunk_size is None else dataclasses.replace(cfg, chunk_size=args.chunk_size)
      configs.append(cfg)
  device = f"{jax.default_backend()}:{jax.devices()[0].device_kind}"
  library, shelf = default_library(), ShelfSpec()
  cases = _cases(args.quick)
  if args.cases:
    names = args.cases.split(",")
    unknown = sorted(set(names) - {c.name for c in cases})
    if unknown:
      ap.error(f"unknown case(s) {unknown}; choose from {[c.name for c in cases]}")
    cases = [c for c in cases if c.name in names]
  n_worlds = max(1, max(c.worlds for c in cases))
  scenes = sample_scenes(jax.random.key(args.seed), n_worlds, SceneConfig(), library, shelf)
  models = _mj_models(scenes, min(n_worlds, 16), library)  # worlds reuse 16 C models for the reference
  single = jax.tree.map(lambda x: x[0], scenes)
  n_obj = int(np.asarray(scenes.valid).sum(1).mean())
  print(f"device {device}; jax {jax.__version__}, mujoco {mujoco.__version__}; {n_worlds} scenes, "
        f"{scenes.capacity} slots (mean {n_obj} objects) + 5 boards; far {MEM_FAR} m", flush=True)
  rows = []
  for case in cases:
    intr = Intrinsics.mem()
    pool = ViewPool.default(stride=case.stride, intrinsics=intr).subset(range(case.views))
    rows_, cols_ = pool.image_shape
    n_img = max(1, case.worlds) * case.views
    n_rays = n_img * rows_ * cols_
    ref = None
    for cfg in configs:
      method = cfg.method if args.tiles is None else f"{cfg.method}{cfg.tile_shape[0]}x{cfg.tile_shape[1]}"
      if case.worlds == 0 and case.views == 1:
        fn = jax.jit(lambda s, p, c=cfg, st=case.stride: R.render(s, intr, p, library, shelf, st, MEM_FAR, config=c))
        out, med, mn, comp = _timed(fn, single, pool.poses[0], reps=reps)
        imgs = [(out[0], out[1])]
        pairs = [(0, 0)]
      elif case.worlds == 0:
        fn = jax.jit(lambda s, c=cfg: R.render_views(s, pool, library, shelf, MEM_FAR, config=c))
        out, med, mn, comp = _timed(fn, single, reps=reps)
        pairs = [(0, v) for v in range(case.views)]
        imgs = [(out[0][v], out[1][v]) for v in range(case.views)]
      else:
        batch = jax.tree.map(lambda x: x[:case.worlds], scenes)
        fn = jax.jit(lambda s, c=cfg: R.render_worlds(s, pool, library, shelf, MEM_FAR, config=c))
        out, med, mn, comp = _timed(fn, batch, reps=reps)
        pairs = [(w, v) for w in range(case.worlds) for v in range(case.views)]
        imgs = None
      # C reference on (a subset of) the same images
      step = max(1, len(pairs) // ref_images)
      sub = pairs[::step][:ref_images]
      world_of = {w: w % len(models) for w in range(max(1, case.worlds))}
      if ref is None:  # the same images for every method: time C once per case
        ref, spent = _mj_reference(models, world_of, pool, sub, MEM_FAR)
      if imgs is None:
        dj, cj = np.asarray(out[0]), np.asarray(out[1])
        jax_sub = [(dj[w, v], cj[w, v]) for w, v in sub]
        # worlds beyond the 16 C models: compare only those that have their own model
        keep = [i for i, (w, _) in enumerate(sub) if w < len(models)]
        agree = _agreement([jax_sub[i] for i in keep], [ref[i] for i in keep])
      else:
        agree = _agreement([imgs[pairs.index(p)] for p in sub], ref)
      ref_s = spent / len(sub) * n_img
      row = dict(name=f"render_{case.name}", method=method, tile_shape=list(cfg.tile_shape), device=device,
                 sizes=dict(worlds=max(1, case.worlds), views=case.views, width=cols_, height=rows_, rays=n_rays,
                            polytopes=scenes.capacity + 5),
                 median_s=med, min_s=mn, compile_s=comp, images_per_s=n_img / med, rays_per_s=n_rays / med,
                 ref="mujoco.mj_multiRay (C, 1 thread)", ref_s=ref_s, ref_images=len(sub),
                 ratio=ref_s / med, depth_agree_1e4=agree[0], class_mismatch=agree[1], both_hit=agree[2],
                 jax=jax.__version__, mujoco=mujoco.__version__,
                 date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
      rows.append(row)
      print(f"{row['name']:34s} {method:10s} {med * 1e3:10.2f} ms  {row['images_per_s']:9.1f} img/s "
            f"{row['rays_per_s'] / 1e6:8.2f} Mrays/s | C {ref_s * 1e3:10.2f} ms  ratio {row['ratio']:6.2f} | "
            f"agree {agree[0]:.5f}, class mism {agree[1]}/{agree[2]} | compile {comp:.1f} s", flush=True)
  if args.out:
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "a") as f:
      for row in rows:
        f.write(json.dumps(row) + "\n")
    print(f"appended {len(rows)} lines to {args.out}")
  return rows


if __name__ == "__main__":
  sys.exit(0 if main() else 1)
