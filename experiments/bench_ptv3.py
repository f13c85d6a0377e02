"""Benchmark: the PTv3 backbone's forward pass (`msmem_jax.models.ptv3`) on N surface points of a belief grid.

The points are N distinct surface voxels (``--points-kind surface``, the default: voxels on the faces of random
boxes in the grid, like the FPP surface points FE-vMF gets) or N voxels drawn uniformly from the grid
(``random``), 8 input features. In the same run:

* **forward** (the reference, ratio 1): ``PTv3(grid_coord, features, valid)``, jitted, weights traced;
* **geometry**: the part that depends on the points only — every level's neighbour tables, serialisations and
  poolings — jitted alone (the share of the forward pass a cache of it could save);
* **pointwise MLP**: a per-point MLP through the same channel widths (no attention, no convolution), a floor
  for any network of these widths;
* **training step**: ``value_and_grad`` of FE-vMF's Eq. 18 loss (`models.fevmf`: this backbone plus the grasp
  heads) over a batch of ``--batch`` clouds with synthetic labels (10 % positives), in clouds/s.

  python experiments/bench_ptv3.py --config cpu --points 2048 --json experiments/results/DATE_cpu_ptv3.jsonl
  python experiments/bench_ptv3.py --config paper --points 10000        # GPU (issue 16: <= 10 ms on an H100)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from experiments.bench_common import device_name, timed  # noqa: E402
from msmem_jax.geometry.grid import GridSpec  # noqa: E402
from msmem_jax.models import ptv3_ops as O  # noqa: E402
from msmem_jax.models import fevmf as F  # noqa: E402
from msmem_jax.models.ptv3 import PTv3, PTv3Config, parameter_count  # noqa: E402


def _surface(grid: GridSpec, n: int, rng) -> np.ndarray:
  """``n`` distinct voxels on the faces of random boxes (a quarter to a half of the grid's extent)."""
  cells: set = set()
  shape = np.array(grid.shape)
  while len(cells) < n:
    size = rng.integers(shape // 8, shape // 3 + 2)
    lo = rng.integers(0, shape - size)
    hi = lo + size - 1
    idx = np.stack(np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    face = np.any((idx == lo) | (idx == hi), -1)
    cells.update(map(tuple, idx[face]))
  cells = np.array(sorted(cells))
  return cells[rng.choice(len(cells), n, replace=False)]


def points(grid: GridSpec, n: int, batch: int, seed: int, features: int, kind: str = "surface"):
  rng = np.random.default_rng(seed)
  if n > grid.num_voxels:
    raise SystemExit(f"--points {n} exceeds the grid's {grid.num_voxels} voxels")
  if kind == "surface":
    g = np.stack([_surface(grid, n, rng) for _ in range(batch)]).astype(np.int32)
  else:
    cells = np.stack([rng.choice(grid.num_voxels, n, replace=False) for _ in range(batch)])
    g = np.stack(np.unravel_index(cells, grid.shape), -1).astype(np.int32)
  f = rng.normal(size=(batch, n, features)).astype(np.float32)
  return jnp.asarray(g), jnp.asarray(f), jnp.ones((batch, n), bool)


def geometry(cfg: PTv3Config, g, v):
  """Every level's tables, serialisations and poolings (what `PTv3.__call__` derives from the points)."""
  out = [jax.vmap(lambda a, b: O.neighbour_table(a, b, cfg.depth, cfg.stem_kernel))(g, v)]
  for s in range(len(cfg.enc_channels)):
    d = cfg.depth - s
    if s > 0:
      pool = jax.vmap(lambda a, b, d=d + 1: O.grid_pool(a, b, d))(g, v)
      g, v = pool.grid_coord, pool.valid
      out.append(pool.cluster)
    out.append(jax.vmap(lambda a, b, d=d: O.neighbour_table(a, b, d, cfg.cpe_kernel))(g, v))
    out.append(jax.vmap(lambda a, b, d=d: O.serialize(a, b, d, cfg.orders)[1])(g, v))
  return out


class PointwiseMLP(nnx.Module):
  def __init__(self, cfg: PTv3Config, rngs: nnx.Rngs):
    widths = (cfg.in_features,) + cfg.enc_channels + tuple(reversed(cfg.dec_channels))
    self.layers = nnx.List([nnx.Linear(a, b, rngs=rngs) for a, b in zip(widths[:-1], widths[1:])])

  def __call__(self, f):
    for layer in self.layers:
      f = jax.nn.gelu(layer(f))
    return f


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--config", choices=("cpu", "paper"), default="cpu", help="PTv3Config.cpu or .paper")
  ap.add_argument("--grid", choices=("tiny", "small", "paper"), default="paper", help="GridSpec preset of the points")
  ap.add_argument("--points", type=int, default=2048)
  ap.add_argument("--batch", type=int, default=4, help="clouds per training step")
  ap.add_argument("--repeats", type=int, default=5)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--points-kind", choices=("surface", "random"), default="surface")
  ap.add_argument("--pool-fraction", type=float, default=None,
                  help="PTv3Config.pool_fraction (default: the configuration's own)")
  ap.add_argument("--json", default=None, help="append the result as one JSON line here")
  args = ap.parse_args(argv)
  cfg = getattr(PTv3Config, args.config)()
  if args.pool_fraction is not None:
    cfg = dataclasses.replace(cfg, pool_fraction=args.pool_fraction)
  grid = GridSpec.preset(args.grid)
  model = PTv3(cfg, rngs=nnx.Rngs(0))
  graph, params = nnx.split(model)
  g1, f1, v1 = points(grid, args.points, 1, args.seed, cfg.in_features, args.points_kind)
  _, overflow = jax.jit(lambda p, g, f, v: nnx.merge(graph, p)(g, f, v, return_overflow=True))(params, g1, f1, v1)

  fwd = jax.jit(lambda p, g, f, v: nnx.merge(graph, p)(g, f, v))
  t_fwd, c_fwd = timed(lambda: fwd(params, g1, f1, v1), args.repeats)
  geo = jax.jit(lambda g, v: geometry(cfg, g, v))
  t_geo, _ = timed(lambda: geo(g1, v1), args.repeats)
  mg, mp = nnx.split(PointwiseMLP(cfg, nnx.Rngs(0)))
  mlp = jax.jit(lambda p, f: nnx.merge(mg, p)(f))
  t_mlp, _ = timed(lambda: mlp(mp, f1), args.repeats)
  gb, fb, vb = points(grid, args.points, args.batch, args.seed + 1, cfg.in_features, args.points_kind)
  fcfg = F.FEVMFConfig(backbone=cfg)
  fgraph, fparams = nnx.split(F.FEVMF(fcfg, rngs=nnx.Rngs(0)))
  rng = np.random.default_rng(args.seed + 2)
  b_lab = rng.normal(size=gb.shape)
  b_lab /= np.linalg.norm(b_lab, axis=-1, keepdims=True)
  a_lab = np.cross(b_lab, rng.normal(size=gb.shape))
  a_lab /= np.linalg.norm(a_lab, axis=-1, keepdims=True)
  labels = (jnp.asarray(rng.random(gb.shape[:2]) < 0.1), jnp.asarray(a_lab, jnp.float32),
            jnp.asarray(b_lab, jnp.float32), jnp.asarray(rng.uniform(0.02, 0.08, gb.shape[:2]), jnp.float32))

  def train_loss(p, g, f, v):
    return F.fevmf_loss(nnx.merge(fgraph, p)(g, f, v), *labels, v, 1000, fcfg)[0]

  step = jax.jit(jax.value_and_grad(train_loss))
  t_step, c_step = timed(lambda: step(fparams, gb, fb, vb), max(1, args.repeats // 2))

  rec = dict(bench="ptv3", config=args.config, parameters=parameter_count(model), grid=args.grid, points=args.points,
             points_kind=args.points_kind, pool_fraction=cfg.pool_fraction, overflow=bool(np.any(overflow)),
             device=device_name(), jax=jax.__version__, forward_ms=1e3 * t_fwd, forward_compile_s=c_fwd,
             geometry_ms=1e3 * t_geo, mlp_ms=1e3 * t_mlp, geometry_ratio=t_geo / t_fwd, mlp_ratio=t_mlp / t_fwd,
             train_batch=args.batch, train_step_ms=1e3 * t_step, train_compile_s=c_step,
             train_clouds_per_s=args.batch / t_step)
  print(f"PTv3 {args.config} ({rec['parameters'] / 1e6:.2f} M parameters), {args.points} {args.points_kind} points, "
        f"pool_fraction {cfg.pool_fraction}{' (OVERFLOW: parents dropped)' if rec['overflow'] else ''}, {rec['device']}")
  print(f"  forward (reference)  {rec['forward_ms']:9.2f} ms   1.00   (compile {c_fwd:.1f} s)")
  print(f"  geometry alone       {rec['geometry_ms']:9.2f} ms   {rec['geometry_ratio']:.2f}")
  print(f"  pointwise MLP        {rec['mlp_ms']:9.2f} ms   {rec['mlp_ratio']:.3f}")
  print(f"  FE-vMF training step (B={args.batch}) {rec['train_step_ms']:9.2f} ms   {rec['train_clouds_per_s']:.1f} "
        "clouds/s")
  if args.json:
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "a") as f:
      f.write(json.dumps(rec) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
