"""Table I harness: N seeded scenes × the four policies, mean ± std at the last step, Fig. 5-style curves.

    python experiments/table1.py --scenes 20 --steps 40 --out runs/table1      # the real run
    python experiments/table1.py --tiny --out /tmp/t1                          # seconds-scale smoke run (CI)

Every (policy, scene) episode uses scene key ``seed + scene``, so all policies see the same scenes. Per policy,
the scenes run in lockstep batches of ``--batch`` (one batched agent call per step for the whole batch). Each
finished batch is appended to ``episodes.jsonl`` at once (``--resume`` skips the episodes already there), and
``table1.md`` (Markdown table), ``summary.json`` and ``curves.png`` are written at the end. σ_o is the learned
observation CNABU where a checkpoint ships for the preset's grid (``--predictor geometric``: the rule-based
one; ``--checkpoint DIR``: another checkpoint); σ_p / σ_g and the grasp proposer are the geometric ones. The
table says which.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
  sys.path.insert(0, ROOT)

from msmem_jax.eval.table1 import POLICY_ORDER  # noqa: E402  (the library's Table I: msmem_jax/eval/table1.py)


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--scenes", type=int, default=20)
  ap.add_argument("--steps", type=int, default=40)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--preset", default="small", choices=("small", "paper"))
  ap.add_argument("--policies", default=",".join(POLICY_ORDER))
  ap.add_argument("--tiny", action="store_true", help="2 cm grid, few rays/candidates (CI smoke run)")
  ap.add_argument("--scene", choices=("default", "sparse"), default=None,
                  help="default: SceneConfig() (30–45 %% fill); sparse: ≤ 8 objects (default with --tiny)")
  ap.add_argument("--first-manipulation", type=int, default=None,
                  help="first step at which manipulations are allowed (MEM: 3; the tiny preset: 1)")
  ap.add_argument("--predictor", choices=("learned", "geometric"), default=None,
                  help="sigma_o (default: learned where a checkpoint ships for the preset's grid, else geometric)")
  ap.add_argument("--checkpoint", default=None, help="learned sigma_o checkpoint folder (default: the shipped one)")
  ap.add_argument("--out", default="runs/table1")
  ap.add_argument("--resume", action="store_true", help="skip episodes already in out/episodes.jsonl")
  ap.add_argument("--cache", default=os.path.expanduser("~/.cache/msmem_jax/jax"), help="JAX compilation cache")
  ap.add_argument("--quiet", action="store_true")
  ap.add_argument("--batch", type=int, default=10, help="scenes per lockstep batch (run_episodes)")
  args = ap.parse_args(argv)
  if args.scenes < 1 or args.steps < 1 or args.batch < 1:
    ap.error("--scenes, --steps and --batch must be positive")
  policies = tuple(p for p in args.policies.split(",") if p)
  from msmem_jax.eval.episodes import POLICIES

  bad = [p for p in policies if p not in POLICIES]
  if bad:
    ap.error(f"unknown policies {bad}; choose from {sorted(POLICIES)}")
  import jax

  if args.cache:
    jax.config.update("jax_compilation_cache_dir", args.cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  from msmem_jax import configs

  config = configs.get("tiny" if args.tiny else args.preset).episode
  scene_kind = args.scene or ("sparse" if args.tiny else "default")
  scene_config = configs.get("tiny" if scene_kind == "sparse" else "small").scene
  if args.first_manipulation is not None:
    config = dataclasses.replace(config, manipulation_steps=(args.first_manipulation, config.manipulation_steps[1]))
  from msmem_jax.eval import predictors as P

  predictor = args.predictor or ("learned" if args.checkpoint else P.default_predictor(config.grid))
  try:
    config, params, record = P.with_predictor(config, predictor, args.checkpoint)
  except (P.CheckpointMissing, ValueError) as e:
    ap.error(str(e))
  from msmem_jax.eval import table1 as T

  t0 = time.time()
  spec = T.Table1Spec("tiny" if args.tiny else args.preset, args.steps, args.seed, predictor, "geometric", scene_kind)
  results = T.run_table1(policies, args.scenes, spec, config, scene_config, args.out, args.resume,
                         not args.quiet, params, batch=args.batch)
  command = "python experiments/table1.py " + " ".join(argv if argv is not None else sys.argv[1:])
  summary = T.summarize(results, spec, checkpoint=record, backend=jax.default_backend(),
                        seconds=time.time() - t0, command=command)
  print("\n" + T.markdown(summary, command))
  print(f"{len(policies) * args.scenes} episodes in {time.time() - t0:.1f} s on {jax.default_backend()}")
  if args.out:
    T.write_outputs(args.out, results, summary, command)
  return 0


if __name__ == "__main__":
  sys.exit(main())
