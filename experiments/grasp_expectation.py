"""Grasp-only episodes with and without the expected grasp utility (`DecideParams.expected_grasp`).

    python experiments/grasp_expectation.py --expected on --seed 7090 --scenes 10 --steps 20 --out runs/eq/on

Runs `eval.table1.run_table1` for the ``grasp-only`` policy on the preset's learned system (as ``msmem evaluate
table1`` builds it: learned σ's where they ship, FE-vMF, IG memory) with ``expected_grasp`` switched on or off,
and prints the executed grasps, their success rate and mean E[q], the objects removed and the drops. With
``--expected off`` it is ``msmem evaluate table1 --policies grasp-only`` itself. Writes the summary
(``summary.json``) and the episodes (``episodes.jsonl``) to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np  # noqa: E402


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--expected", choices=("on", "off"), required=True)
  ap.add_argument("--preset", default="small")
  ap.add_argument("--seed", type=int, default=7090)
  ap.add_argument("--scenes", type=int, default=10)
  ap.add_argument("--steps", type=int, default=20)
  ap.add_argument("--batch", type=int, default=10)
  ap.add_argument("--out", required=True)
  args = ap.parse_args(argv)
  from msmem_jax import configs
  from msmem_jax.eval import predictors as P
  from msmem_jax.eval import table1 as T

  preset = configs.get(args.preset)
  config, params, record = P.with_predictor(preset.episode, P.default_predictor(preset.grid))
  config, proposer_params, _ = P.with_proposer(config, P.default_proposer(preset.grid))
  config = dataclasses.replace(config, decide=dataclasses.replace(config.decide, expected_grasp=args.expected == "on"))
  spec = T.Table1Spec(args.preset, args.steps, args.seed, P.default_predictor(preset.grid),
                      P.default_proposer(preset.grid), f"dense, expected_grasp={args.expected}")
  results = T.run_table1(["grasp-only"], args.scenes, spec, config, configs.get("small").scene, args.out,
                         resume=True, predictor_params=params, proposer_params=proposer_params, batch=args.batch)
  eps = results["grasp-only"]
  grasps = [(ok, q) for e in eps for a, ok, q in zip(e["actions"][1:], e["success"][1:], e["grasp_affordance"][1:])
            if a == "grasp"]
  out = dict(expected_grasp=args.expected, seed=args.seed, scenes=args.scenes, steps=args.steps,
             grasps=len(grasps), successful=int(sum(ok for ok, _ in grasps)),
             success_rate=float(np.mean([ok for ok, _ in grasps])) if grasps else None,
             mean_affordance=float(np.mean([q for _, q in grasps])) if grasps else None,
             removed=int(sum(e["removed"][-1] for e in eps)), drops=int(sum(e["drops"][-1] for e in eps)),
             occupancy_miou=float(np.mean([e["occupancy_miou"][-1] for e in eps])),
             semantic_miou=float(np.mean([e["semantic_miou"][-1] for e in eps])), sigma=record)
  with open(os.path.join(args.out, "summary.json"), "w", encoding="utf-8") as f:
    json.dump(out, f, indent=1)
  print(json.dumps({k: v for k, v in out.items() if k != "sigma"}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
