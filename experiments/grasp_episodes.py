"""Grasp-only closed-loop episodes: how many grasps fire and how many succeed (issue 14's acceptance).

    python experiments/grasp_episodes.py --preset tiny --seed 7000 --scenes 20 --steps 20 --json runs/g_tiny.json
    python experiments/grasp_episodes.py --preset small --proposer fevmf --seed 7060 --scenes 20 --json runs/g.json

The scenes (dense `SceneConfig()`, scene i from key ``seed + i``) run in lockstep batches (`run_episodes`). A
grasp counts as successful when its object was lifted out of the shelf and nothing dropped during it (the
episode's drop count did not grow at that step). Each scene's record also holds every step's best-view utility
and best-grasp DOIG (None where no grasp was offered). The predictors are the preset's episode defaults
(geometric σ's); with ``--predictor learned`` the learned CNABUs shipped for the grid, with ``learned-o`` the
learned σ_o beside the geometric σ_p / σ_g. The grasp proposer is ``--proposer``: the geometric antipodal one
(default) or FE-vMF (``--checkpoint``, default the one shipped for the preset's grid). Prints one line per scene
and the totals (executed and successful grasps, objects removed); ``--json`` writes both.

    python experiments/grasp_episodes.py --preset small --proposer fevmf --predictor learned --seed 300 \
        --scenes 2 --steps 10 --json runs/trace.json     # the utility traces of RESULTS.md
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
  sys.path.insert(0, ROOT)


def grasp_counts(result) -> dict:
  """Executed and successful grasps of one `EpisodeResult` (success: lifted out, no drop at that step)."""
  drops = [0] + [s.drops for s in result.steps]
  grasps = [s for s in result.steps if s.action == "grasp"]
  outcomes = [bool(s.success and s.drops == drops[s.step]) for s in grasps]
  return dict(executed=len(grasps), successful=sum(outcomes), steps=[s.step for s in grasps], outcomes=outcomes,
              removed=int(result.steps[-1].removed) if result.steps else 0,
              view_utility=[round(float(s.view_utility), 2) for s in result.steps],
              best_grasp=[None if s.best_grasp == float("-inf") else round(float(s.best_grasp), 2)
                          for s in result.steps])


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--preset", default="small")
  ap.add_argument("--seed", type=int, default=7000)
  ap.add_argument("--scenes", type=int, default=10)
  ap.add_argument("--steps", type=int, default=20)
  ap.add_argument("--batch", type=int, default=10, help="scenes per lockstep batch")
  ap.add_argument("--proposer", choices=("geometric", "fevmf"), default="geometric", help="the UGS grasp proposer")
  ap.add_argument("--checkpoint", default=None, help="FE-vMF checkpoint (default: the one shipped for the grid)")
  ap.add_argument("--predictor", choices=("geometric", "learned", "learned-o"), default="geometric",
                  help="sigma_o / sigma_p / sigma_g: the preset's geometric rules (default), the learned CNABUs "
                       "shipped for the grid (geometric where none ships), or learned-o: the learned sigma_o with "
                       "the geometric sigma_p / sigma_g")
  ap.add_argument("--grasp-geometry", choices=("auto", "on", "off"), default="auto",
                  help="UGS on the agent's geometric grasp belief (auto: on with a learned sigma_o; "
                       "eval.predictors.with_predictor)")
  ap.add_argument("--capacity", type=int, default=None,
                  help="grasp buffer capacity = UGS candidates (default: the preset's grasp_capacity)")
  ap.add_argument("--json", default=None, help="write the per-scene counts and totals here")
  ap.add_argument("--cache", default=os.path.expanduser("~/.cache/msmem_jax/jax"), help="JAX compilation cache")
  args = ap.parse_args(argv)
  if args.scenes < 1 or args.steps < 1 or args.batch < 1:
    ap.error("--scenes, --steps and --batch must be positive")
  import jax

  if args.cache:
    jax.config.update("jax_compilation_cache_dir", args.cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  from msmem_jax import configs
  from msmem_jax.eval import predictors as P
  from msmem_jax.eval.episodes import run_episodes
  from msmem_jax.sim.scene import SceneConfig

  try:
    config = configs.get(args.preset).episode
  except ValueError as e:
    ap.error(str(e))
  if args.capacity is not None:
    if args.capacity < 1:
      ap.error("--capacity must be positive")
    import dataclasses

    config = dataclasses.replace(config, grasp_capacity=args.capacity)
  predictor_params, predictor_record = None, None
  if args.predictor != "geometric":
    geometry = None if args.grasp_geometry == "auto" else args.grasp_geometry == "on"
    config, predictor_params, predictor_record = P.with_predictor(config, "learned", grasp_geometry=geometry,
                                                                  updates=args.predictor == "learned")
  config, proposer_params, record = P.with_proposer(config, args.proposer, args.checkpoint)
  t0 = time.time()
  per_scene = []
  seeds = list(range(args.seed, args.seed + args.scenes))
  for lo in range(0, len(seeds), args.batch):
    chunk = seeds[lo:lo + args.batch]
    for seed, r in zip(chunk, run_episodes(chunk, SceneConfig(), "grasp-only", args.steps, config, progress=True,
                                             predictor_params=predictor_params, proposer_params=proposer_params)):
      rec = dict(seed=seed, **grasp_counts(r))
      per_scene.append(rec)
      print(f"seed {seed}: {rec['successful']}/{rec['executed']} grasps successful at steps {rec['steps']}", flush=True)
  executed = sum(r["executed"] for r in per_scene)
  successful = sum(r["successful"] for r in per_scene)
  total = dict(preset=args.preset, proposer=args.proposer, checkpoint=record, predictor=args.predictor,
               grasp_geometry=config.grasp_geometry is not None, capacity=config.grasp_capacity,
               predictor_checkpoint=predictor_record, seeds=[seeds[0], seeds[-1]],
               steps=args.steps, executed=executed, removed=sum(r["removed"] for r in per_scene),
               successful=successful, success_rate=successful / executed if executed else None,
               successful_per_scene=successful / len(per_scene),
               scenes_without_success=sum(r["successful"] == 0 for r in per_scene),
               seconds=time.time() - t0, backend=jax.default_backend())
  print(json.dumps(total))
  if args.json:
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as f:
      json.dump(dict(total=total, per_scene=per_scene), f, indent=2)
  return 0


if __name__ == "__main__":
  sys.exit(main())
