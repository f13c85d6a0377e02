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
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
  sys.path.insert(0, ROOT)

POLICY_ORDER = ("grasp-only", "push-only", "no-cdc", "ms-mem")
COLUMNS = (("occupancy_miou", "Occupancy mIoU ↑", 1.0), ("occupancy_iou_occupied", "Occ. IoU (occupied) ↑", 1.0),
           ("semantic_miou", "Semantic mIoU ↑", 1.0), ("displacement", "Σ displacement (cm) ↓", 100.0),
           ("drops", "Drops ↓", 1.0), ("removed", "Grasped", 1.0), ("moved", "Objects moved (Σ) ↓", 1.0))


def run(policies, scenes: int, steps: int, seed: int, config, scene_config, out: str | None, resume: bool = False,
        quiet: bool = False, predictor_params=None, batch: int = 10) -> dict:
  """Run the grid of episodes; returns ``{policy: [per-episode dict of metric arrays]}``.

  Per policy, the scenes still to do run in lockstep batches of ``batch`` (`run_episodes`: one batched agent
  call per step for all of them; the same key gives the same episode alone or in any batch), and each
  finished batch is appended to ``episodes.jsonl``.
  """
  import jax

  from msmem_jax.eval.episodes import run_episodes

  done: dict[tuple[str, int], dict] = {}
  path = os.path.join(out, "episodes.jsonl") if out else None
  if path and resume and os.path.exists(path):
    with open(path) as f:
      for line in f:
        if line.strip():
          rec = json.loads(line)
          done[(rec["policy"], rec["scene"])] = rec
  elif path:
    os.makedirs(out, exist_ok=True)
    open(path, "w").close()
  from tqdm import tqdm

  todo = [(p, [s for s in range(scenes) if (p, s) not in done]) for p in policies]
  bar = tqdm(total=sum(len(t) for _, t in todo) * steps, desc="table I steps", unit="step", disable=quiet)
  for policy, left in todo:
    for lo in range(0, len(left), batch):
      chunk = left[lo:lo + batch]
      bar.set_postfix(policy=policy, scenes=f"{chunk[0]}–{chunk[-1]}")
      t0 = time.time()

      def tick(b, rec, n=len(chunk)):
        if rec.step > 0 and b == n - 1:
          bar.update(n)

      rs = run_episodes([jax.random.key(seed + s) for s in chunk], scene_config, policy, steps, config,
                        predictor_params=predictor_params, callback=tick)
      seconds = (time.time() - t0) / len(chunk)
      for scene, r in zip(chunk, rs):
        rec = dict(policy=policy, scene=scene, seed=seed + scene, seconds=seconds, batch=len(chunk),
                   actions=[s.action for s in r.steps], success=[bool(s.success) for s in r.steps],
                   compiles=r.compiles, **{k: r.metric(k).tolist() for k, _, _ in COLUMNS},
                   t_decide=r.metric("t_decide").tolist(),
                   **{k: [None if not np.isfinite(v) else float(v) for v in r.metric(k)]
                      for k in ("view_utility", "best_push", "best_grasp")})
        done[(policy, scene)] = rec
        if path:
          with open(path, "a") as f:
            f.write(json.dumps(rec) + "\n")
  bar.close()
  return {p: [done[(p, s)] for s in range(scenes)] for p in policies}


def table(results: dict, steps: int, scenes: int, command: str, predictor: str = "geometric") -> str:
  """Markdown Table I: mean ± std over scenes at the last step."""
  head = "| Policy | " + " | ".join(c for _, c, _ in COLUMNS) + " | Actions (view/push/grasp) |"
  lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
  for policy, eps in results.items():
    cells = []
    for key, _, scale in COLUMNS:
      last = (lambda e: float(np.sum(e[key]))) if key == "moved" else (lambda e: e[key][-1])
      v = np.asarray([last(e) for e in eps], float) * scale
      cells.append(f"{v.mean():.3f} ± {v.std():.3f}")
    acts = [a for e in eps for a in e["actions"][1:]]
    cells.append(f"{acts.count('view')}/{acts.count('push')}/{acts.count('grasp')}")
    lines.append(f"| {policy} | " + " | ".join(cells) + " |")
  which = ("learned σ_o (observation CNABU), geometric σ_p/σ_g" if predictor == "learned" else
           "geometric predictors (rule-based σ_o/σ_p/σ_g)")
  note = (f"\n{scenes} scenes × {steps} steps, last step; {which}, geometric "
          f"grasp proposer (not FE-vMF). Occupancy mIoU = mean of free and occupied IoU, unresolved voxels counted "
          f"as occupied. Σ displacement: objects still in the shelf and not grasped.\n\nCommand: `{command}`\n")
  return "\n".join(lines) + "\n" + note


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
  t0 = time.time()
  results = run(policies, args.scenes, args.steps, args.seed, config, scene_config, args.out, args.resume, args.quiet,
                params, args.batch)
  command = "python experiments/table1.py " + " ".join(argv if argv is not None else sys.argv[1:])
  md = table(results, args.steps, args.scenes, command, predictor)
  print("\n" + md)
  print(f"{len(policies) * args.scenes} episodes in {time.time() - t0:.1f} s on {jax.default_backend()}")
  if args.out:
    from msmem_jax.eval import figures

    with open(os.path.join(args.out, "table1.md"), "w") as f:
      f.write(md)
    with open(os.path.join(args.out, "summary.json"), "w") as f:
      json.dump(dict(scenes=args.scenes, steps=args.steps, seed=args.seed, tiny=args.tiny, preset=args.preset,
                     predictor=predictor, checkpoint=record,
                     backend=jax.default_backend(), seconds=time.time() - t0,
                     final={p: {k: [e[k][-1] for e in eps] for k, _, _ in COLUMNS} for p, eps in results.items()}),
                f, indent=2)
    try:
      figures.curves_figure(os.path.join(args.out, "curves.png"), results,
                            f"{args.scenes} scenes × {args.steps} steps ({predictor} σ_o)")
    except ImportError as e:  # a headless machine without matplotlib: the table and JSON are still written
      print(f"curves.png skipped: {e}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
