"""Benchmark: the learned σ_o (observation CNABU) against the geometric ray-casting update, on the same belief.

The belief is realistic: a seeded shelf scene (C MuJoCo settled) observed from a few views with the geometric σ_o;
the benchmarked update fuses one more rendered view. In the same run:

* **geometric σ_o** (the reference, ratio 1): `GeometricPredictor.observe` — ray casting of the view into the belief;
* **learned σ_o**: `LearnedPredictor.observe` with the weights as a traced argument — the same ray casting with unit
  weights (`models.observation.encode_observation`) followed by the U-Net; also the two parts alone;
* **training step**: `value_and_grad` of the recursive σ_o loss (`train.observation.ObservationLoss`) over a batch
  of ``--batch`` sequences of ``--views`` rendered views (the `msmem train observation` step without the optimiser
  update, which is a negligible element-wise pass), reported as sequences per second.

The weights do not change the timings: the shipped checkpoint of the preset's grid is used when there is one,
else a random initialisation of the preset's network (the output says which).

  python experiments/bench_sigma_o.py --preset small --json experiments/results/DATE_cpu_sigma_o.jsonl
  python experiments/bench_sigma_o.py --preset paper          # GPU
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from experiments.bench_decide import timed  # noqa: E402
from experiments.bench_info_gain import device_name  # noqa: E402
from msmem_jax import configs  # noqa: E402
from msmem_jax.belief import uniform_prior  # noqa: E402
from msmem_jax.eval import predictors as P  # noqa: E402
from msmem_jax.models import cnabu  # noqa: E402
from msmem_jax.models.observation import encode_observation  # noqa: E402
from msmem_jax.sim import physics as phys  # noqa: E402
from msmem_jax.sim.library import default_library  # noqa: E402
from msmem_jax.sim.render import render  # noqa: E402
from msmem_jax.sim.scene import sample_scene  # noqa: E402
from msmem_jax.train.observation import ObservationLoss, ObservationTrainConfig  # noqa: E402


def setup(preset: str, seed: int, views: int):
  """A settled scene of the preset, ``views`` rendered views of it and the geometric belief after the first
  ``views − 1``."""
  chosen = configs.get(preset)
  cfg, lib = chosen.episode, default_library()
  scene = sample_scene(jax.random.key(seed), chosen.scene, lib, cfg.shelf)
  state, _ = phys.settle(phys.init_state(scene, lib, cfg.shelf), cfg.settle_time)
  sc = state.scene(0)
  poses = cfg.pools().views.poses
  ids = np.random.default_rng(seed).choice(poses.shape[0], views, replace=False)
  rendered = [render(sc, cfg.intrinsics, poses[v], lib, cfg.shelf, stride=cfg.obs_stride) for v in ids]
  depth = jnp.stack([d for d, _ in rendered])
  labels = jnp.stack([l for _, l in rendered])
  pose = jnp.asarray(poses[ids])
  geo = cfg.predictor
  observe = jax.jit(lambda b, d, l, p: geo.observe(None, b, d, l, cfg.intrinsics, p, cfg.grid, cfg.obs_stride))
  belief = uniform_prior(cfg.grid, lib.n_classes)
  for i in range(views - 1):
    belief = observe(belief, depth[i], labels[i], pose[i])
  return chosen, lib, belief, depth, labels, pose


def learned(chosen, n_classes: int):
  """``(LearnedPredictor, params, where)``: the shipped checkpoint of the grid, or a random initialisation."""
  cfg = chosen.episode
  if P.shipped_checkpoint(cfg.grid) is not None:
    _, pred, params, record = P.resolve_predictor("learned", None, cfg)
    return pred, params, f"shipped checkpoint {os.path.basename(os.path.dirname(record['resolved']))}"
  spec = cnabu.CNABUConfig.preset(chosen.name, grid=cfg.grid, n_classes=n_classes)
  pred, params = cnabu.learned_predictor(cnabu.ObservationCNABU(spec, rngs=nnx.Rngs(0)))
  return pred, params, f"random init of the {chosen.name} network"


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--preset", default="small", choices=("tiny", "small", "paper"))
  ap.add_argument("--seed", type=int, default=0, help="scene seed (evaluation range)")
  ap.add_argument("--views", type=int, default=4, help="views of the training batch's sequences (and belief)")
  ap.add_argument("--batch", type=int, default=2, help="sequences per training batch")
  ap.add_argument("--repeats", type=int, default=5)
  ap.add_argument("--json", default=None, help="append JSON lines here")
  args = ap.parse_args(argv)
  chosen, lib, belief, depth, labels, pose = setup(args.preset, args.seed, args.views)
  cfg = chosen.episode
  geo = cfg.predictor
  pred, params, where = learned(chosen, lib.n_classes)
  d, l, p = depth[-1], labels[-1], pose[-1]
  i, g, s = cfg.intrinsics, cfg.grid, cfg.obs_stride
  geo_fn = jax.jit(lambda b, d, l, p: geo.observe(None, b, d, l, i, p, g, s))
  lrn_fn = jax.jit(lambda w, b, d, l, p: pred.observe(w, b, d, l, i, p, g, s))
  spec = pred.module(params).config
  enc_fn = jax.jit(lambda d, l, p: encode_observation(d, l, i, p, g, spec.n_classes, s, spec.encoding))
  enc = enc_fn(d, l, p)
  net_fn = jax.jit(lambda w, b, e: pred.module(w)(b.occupancy, e.occupied, e.free, b.semantic, e.classes))
  dev = device_name()
  base = dict(preset=args.preset, device=dev, grid=list(g.shape), image=list(d.shape), weights=where,
              parameters=cnabu.count_params(pred.module(params)))
  rows = []
  t_ref, first = timed(lambda: geo_fn(belief, d, l, p), args.repeats)
  rows.append(dict(base, name="geometric sigma_o (reference)", seconds=t_ref, first_call=first, ratio=1.0))
  for name, fn in (("learned sigma_o", lambda: lrn_fn(params, belief, d, l, p)),
                   ("  encode_observation alone", lambda: enc_fn(d, l, p)),
                   ("  U-Net alone", lambda: net_fn(params, belief, enc))):
    t, first = timed(fn, args.repeats)
    rows.append(dict(base, name=name, seconds=t, first_call=first, ratio=t / t_ref))
  # one training gradient: batch × views sequences
  tcfg = ObservationTrainConfig.preset(chosen.name if chosen.name in ("tiny", "small", "paper") else "small")
  loss = ObservationLoss.from_config(tcfg, g, i, s)
  b = args.batch
  n = lambda x: jnp.broadcast_to(x, (b,) + x.shape)  # noqa: E731
  truth = belief.occupancy[..., 0] > belief.occupancy[..., 1]  # a stand-in ground truth: timing only
  batch = dict(depth=n(depth), labels=n(labels), poses=n(pose), occupancy=n(truth),
               class_map=n(jnp.argmax(belief.semantic, -1).astype(jnp.int8)), augment=jnp.asarray(True))
  graphdef, state = nnx.split(pred.module(params))

  @jax.jit
  def grad(state, batch, key):
    return jax.value_and_grad(lambda st: loss(nnx.merge(graphdef, st), batch, jnp.asarray(0), key)[0])(state)

  t, first = timed(lambda: grad(state, batch, jax.random.key(0)), max(1, args.repeats // 2))
  rows.append(dict(base, name=f"training gradient ({b} x {args.views} views)", seconds=t, first_call=first,
                   ratio=t / t_ref, sequences_per_s=b / t, remat=tcfg.remat))
  print(f"\n{dev} - preset {args.preset}: grid {base['grid']}, image {base['image']}, {where} "
        f"({base['parameters']} parameters)")
  print(f"{'what':<36} {'median':>10} {'first call':>11} {'x geometric':>12}")
  for r in rows:
    print(f"{r['name']:<36} {r['seconds'] * 1e3:>8.2f}ms {r['first_call']:>10.1f}s {r['ratio']:>11.2f}x")
  if args.json:
    with open(args.json, "a") as f:
      for r in rows:
        f.write(json.dumps(dict(bench="sigma_o", **r)) + "\n")
  return rows


if __name__ == "__main__":
  main()
