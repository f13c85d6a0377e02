"""Benchmark: one MMAS `decide` (VPP over the view pool + DOIG of every push and grasp candidate).

The belief is realistic: a sampled shelf scene (C MuJoCo settled), observed from a few views with the
geometric σ_o; push candidates from UPS, grasp candidates from UGS, both padded to the preset's
capacities. `decide` evaluates every slot (padding included: the compiled program does not depend on how
many are valid), so the timing is that of the full candidate set. In the same run, the reference is the
same scores computed candidate by candidate (a jitted single-candidate σ + DOIG called in a Python loop,
plus the jitted VPP) — what a straightforward port of MEM's planner does.

``--predictor learned`` times `decide` with the learned σ_p / σ_g (`models.cnabu.CNABUPredictor`; every push
candidate one call of the object-level σ_p of `models.object_push` with its vacate U-Net, every grasp one of the
grasp U-Net, batched): the checkpoints shipped for the preset's grid, or, where none ships (the paper preset), the
same networks with random weights (the U-Nets at the preset's size) — the same compute, since the timing does not
depend on the weights (the JSON rows say which: ``weights``).

  python experiments/bench_decide.py --preset small                        # CPU: 1 cm grid, 300 × 1200 rays
  python experiments/bench_decide.py --preset small --predictor learned    # the same with learned sigma_p, sigma_g
  python experiments/bench_decide.py --preset paper --predictor learned    # GPU: 5 mm grid, 300 × 4800 rays, 80 + 100
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402

from experiments.bench_common import device_name, timed  # noqa: E402,F401  (bench_sigma_o imports timed from here)
from msmem_jax import configs  # noqa: E402
from msmem_jax.info_gain import doig, observed_voxels, vpp  # noqa: E402
from msmem_jax.planner import agent as A  # noqa: E402
from msmem_jax.planner.mmas import decide  # noqa: E402
from msmem_jax.sim import physics as phys  # noqa: E402
from msmem_jax.sim.library import default_library  # noqa: E402
from msmem_jax.sim.render import render  # noqa: E402
from msmem_jax.sim.scene import sample_scene  # noqa: E402

decide_jit = jax.jit(decide, static_argnames=("grid", "predictor", "params"))


def setup(preset: str, seed: int, views=(245, 240, 250)):
  """A settled scene of the preset observed from ``views``, the agent's candidates for it, and the voxels those
  views looked at (the IG memory's ``looked``, `info_gain.observed_voxels`)."""
  chosen = configs.get(preset)
  cfg, lib = chosen.episode, default_library()
  scene = sample_scene(jax.random.key(seed), chosen.scene, lib, cfg.shelf)
  state, _ = phys.settle(phys.init_state(scene, lib, cfg.shelf), cfg.settle_time)
  sc = state.scene(0)
  acfg, pools, params = cfg.agent("ms-mem", lib.n_classes), cfg.pools(), A.AgentParams()
  agent = A.init_state(acfg, pools.views.num_views)
  looked = jax.numpy.zeros(cfg.grid.shape, bool)
  update = jax.jit(A.update, static_argnames=("config", "observe", "manipulate"))
  for v in views:
    pose = pools.views.poses[v]
    depth, labels = render(sc, cfg.intrinsics, pose, lib, cfg.shelf, stride=cfg.obs_stride)
    agent = update(agent, A.view_action(v, acfg), A.Observation(depth, labels, pose, False), params, acfg,
                   manipulate=False)
    looked = looked | observed_voxels(depth, cfg.intrinsics, pose, cfg.grid, cfg.obs_stride)
  _, cands = jax.jit(A.propose, static_argnames=("config",))(agent, jax.random.key(1), params, acfg, pools)
  return cfg, agent.belief, cands, pools.views, looked


def learned_predictor(preset: str, cfg):
  """``(CNABUPredictor, params, weights)`` with learned σ_p / σ_g: the shipped checkpoints of the grid, else
  random-weight networks of the preset's size (``weights`` says which)."""
  from flax import nnx  # pylint: disable=import-outside-toplevel

  from msmem_jax.eval import predictors as P  # pylint: disable=import-outside-toplevel
  from msmem_jax.models import action, cnabu, object_push  # pylint: disable=import-outside-toplevel

  geometric = cfg.predictor
  if P.shipped_update("push", cfg.grid) is not None and P.shipped_update("grasp", cfg.grid) is not None:
    _, pred, params, _ = P.resolve_predictor("learned", None, cfg)
    return pred, params, "shipped"
  spec = cnabu.CNABUConfig.preset(preset if preset in cnabu.CNABU_PRESETS else "small", cfg.grid)
  obs = cnabu.learned_predictor(cnabu.ObservationCNABU(spec, rngs=nnx.Rngs(0)), geometric)
  # the networks that ship for the small grid: the object-level σ_p (models.object_push) and the grasp CNABU
  push = object_push.with_vacate(
      object_push.ObjectPushNet(object_push.ObjectPushConfig(n_classes=spec.n_classes), rngs=nnx.Rngs(1)),
      action.ActionCNABU(action.ActionCNABUConfig.preset(preset, "push", cfg.grid), rngs=nnx.Rngs(2)))
  grasp = action.ActionCNABU(action.ActionCNABUConfig.preset(preset, "grasp", cfg.grid), rngs=nnx.Rngs(1))
  pred, params = cnabu.cnabu_predictor(obs, push, grasp)
  return pred, params, "random"


def reference_loop(cfg, belief, cands, pool, params, pred, pred_params):
  """Candidate-by-candidate scores (jitted single σ + DOIG, Python loop) and the jitted VPP."""
  grid = cfg.grid

  @jax.jit
  def one_push(w, s, e, sw):
    return doig(belief, pred.push(w, belief, s, e, sw, grid), pool, grid, params.ig, params.doig).doig

  @jax.jit
  def one_grasp(w, c, sw):
    return doig(belief, pred.grasp(w, belief, c, sw, grid), pool, grid, params.ig, params.doig).doig

  view = jax.jit(lambda b: vpp(b, pool, grid, params.ig).value)
  pc, gc = cands.pushes, cands.grasps

  def run():
    out = [view(belief)]
    out += [one_push(pred_params, pc.start_xy[i], pc.end_xy[i], cands.push_swept[i]) for i in range(pc.capacity)]
    out += [one_grasp(pred_params, gc.center_xy[i], gc.swept[i]) for i in range(gc.capacity)]
    return out

  return run


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--preset", default="small", choices=("tiny", "small", "paper"))
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--repeats", type=int, default=5)
  ap.add_argument("--predictor", default="geometric", choices=("geometric", "learned"),
                  help="sigma_p / sigma_g: the geometric rules or the learned CNABUs (module docstring)")
  ap.add_argument("--no-reference", action="store_true", help="skip the per-candidate loop")
  ap.add_argument("--json", default=None, help="append JSON lines here")
  args = ap.parse_args(argv)
  cfg, belief, cands, pool, looked = setup(args.preset, args.seed)
  pred, pred_params, weights = cfg.predictor, None, None
  if args.predictor == "learned":
    pred, pred_params, weights = learned_predictor(args.preset, cfg)
  dev = device_name()
  rows = []
  variants = [("decide", cfg.decide)]
  if cfg.decide.screen_every > 1:
    variants.append(("decide, no screening", dataclasses.replace(cfg.decide, screen_every=1)))
  else:
    variants.append(("decide, MEM screening /5", dataclasses.replace(cfg.decide, screen_every=5)))
  # the learned system's planner (`eval.predictors.with_predictor`): the same decide with the IG memory
  variants += [(f"{name}, IG memory", dataclasses.replace(p, ig_memory=True)) for name, p in list(variants)]
  base = dict(preset=args.preset, device=dev, predictor=args.predictor, weights=weights, grid=list(cfg.grid.shape), views=pool.num_views,
              rays_per_view=pool.rays_per_view, pushes=cands.pushes.capacity, grasps=cands.grasps.capacity,
              valid_pushes=int(cands.pushes.valid.sum()), valid_grasps=int(cands.grasps.valid.sum()))
  ref_t = None
  if not args.no_reference:
    ref_t, ref_first = timed(reference_loop(cfg, belief, cands, pool, cfg.decide, pred, pred_params), max(1, args.repeats // 2))
    rows.append(dict(base, name="reference: per-candidate loop", seconds=ref_t, first_call=ref_first, ratio=1.0))
  for name, params in variants:
    fn = lambda p=params: decide_jit(belief, cands, pool, cfg.grid, pred, p, predictor_params=pred_params,  # noqa: E731
                                     looked=looked)
    t, first = timed(fn, args.repeats)
    rows.append(dict(base, name=name, screen_every=params.screen_every, seconds=t, first_call=first,
                     ratio=(ref_t / t) if ref_t else None))
  print(f"\n{dev} — preset {args.preset}, {args.predictor} sigma_p/sigma_g{f' ({weights} weights)' if weights else ''}: grid {base['grid']}, {base['views']} views × {base['rays_per_view']} rays, "
        f"{base['pushes']} pushes ({base['valid_pushes']} valid) + {base['grasps']} grasps ({base['valid_grasps']} valid)")
  print(f"{'what':<32} {'median':>10} {'first call':>11} {'speed-up':>9}")
  for r in rows:
    sp = f"{r['ratio']:.1f}×" if r.get("ratio") else "-"
    print(f"{r['name']:<32} {r['seconds'] * 1e3:>8.1f}ms {r['first_call']:>10.1f}s {sp:>9}")
  if args.json:
    with open(args.json, "a") as f:
      for r in rows:
        f.write(json.dumps(dict(bench="decide", **r)) + "\n")
  return rows


if __name__ == "__main__":
  main()
