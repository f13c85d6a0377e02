"""Why grasps lose to views with the learned σ_g: DOIG's parts for the learned σ_g and the geometric rule on the
same executed grasps.

    python experiments/sigma_g_doig.py --seed 300 --grasps 10 --json runs/sigma_g_doig.json

Each grasp is built like an example of ``msmem generate actions --skill grasp`` (`data.action_data.make_examples`,
key ``key(seed + i)``, small preset by default): the agent's belief after 1–9 random views (the shipped σ_o), one
of its valid FE-vMF grasps, executed in C MuJoCo; only successful grasps count (σ_g is applied only then). For the
belief σ_g predicts — the learned CNABU shipped for the grid and the geometric rule of the episode — it reports
DOIG's parts as `mmas.decide` scores a grasp (`info_gain.doig` with the episode's IG / DOIG parameters and the
grasp's own cells): the best view's IG on the predicted belief (``ig``), the entropy term ζ_o ΔH (``entropy``),
the CDC penalty (``cdc``) and ``doig``; and where the two predictions differ: voxels whose expected occupancy
moved toward ½ by more than 0.1 (``toward_prior``, reset to uncertainty), away from ½ (``sharpened``), and the
summed binary entropy of the expected occupancy (``entropy_bits``) against the belief before.

Diagnostic only: seeds 300+ are the project's development range, not a result set.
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


def binary_entropy(p) -> float:
  p = np.clip(np.asarray(p, np.float64), 1e-9, 1 - 1e-9)
  return float(np.sum(-(p * np.log2(p) + (1 - p) * np.log2(1 - p))))


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--preset", default="small")
  ap.add_argument("--seed", type=int, default=300)
  ap.add_argument("--grasps", type=int, default=10, help="successful grasps scored")
  ap.add_argument("--json", default=None)
  args = ap.parse_args(argv)
  from msmem_jax.belief import Belief, expected_occupancy
  from msmem_jax.data import action_data as ad
  from msmem_jax.eval import predictors as P
  from msmem_jax.eval.episodes import EPISODE_PREDICTOR
  from msmem_jax.info_gain import doig, grasp_own_cells

  res = ad.build_resources(ad.ActionDataConfig(skill="grasp", preset=args.preset, num_samples=args.grasps))
  ep = res.episode
  grid = ep.grid
  pool = ep.pools().views
  learned, learned_params, record = P.load_action_update("grasp", None, grid)
  rule = EPISODE_PREDICTOR  # the episodes' geometric rule (ep.predictor is the learned σ_o's CNABUPredictor)
  programs = {
      "learned": (jax.jit(lambda p, b, c, s: learned.grasp(p, b, c, s, grid)), learned_params),
      "geometric": (jax.jit(lambda p, b, c, s: rule.grasp(p, b, c, s, grid)), None),
  }
  score = jax.jit(lambda before, after, own: doig(before, after, pool, grid, ep.decide.ig, ep.decide.doig, own=own))
  rows, i = [], 0
  while len(rows) < args.grasps and i < 8 * args.grasps:
    idx = list(range(i, i + 5))
    i += 5
    for j, ex in zip(idx, ad.make_examples([jax.random.key(args.seed + k) for k in idx], [args.seed + k for k in idx],
                                           res)):
      if len(rows) == args.grasps or not bool(ex["success"]):
        continue
      before = Belief(jnp.asarray(ex["occupancy"]), jnp.asarray(ex["semantic"]))
      e0 = np.asarray(expected_occupancy(before))
      own = grasp_own_cells(before, jnp.asarray(ex["center_xy"]), grid, ep.decide.doig)
      row = dict(seed=args.seed + j, num_views=int(ex["num_views"]), entropy_bits_before=binary_entropy(e0))
      # the removed object's true voxels (occupied before, free after): what the view after the grasp looks through
      removed = np.asarray(ex["gt_occupancy_before"]) & ~np.asarray(ex["gt_occupancy_after"])
      row["removed_voxels"] = int(removed.sum())
      for name, (fn, params) in programs.items():
        after = fn(params, before, jnp.asarray(ex["center_xy"]), jnp.asarray(ex["swept"]))
        variants = {name: after}
        if name == "learned":  # diagnostic oracle: the learned prediction with the removed voxels made certainly free
          free = jnp.asarray(removed)[..., None]
          occ = jnp.where(free, jnp.asarray([1.0, 50.0], after.occupancy.dtype), after.occupancy)
          variants["learned_true_removal"] = after.replace(occupancy=occ)
        for key, b1 in variants.items():
          s = score(before, b1, own)
          e1 = np.asarray(expected_occupancy(b1))
          moved = np.abs(e1 - e0) > 0.1
          toward = moved & (np.abs(e1 - 0.5) < np.abs(e0 - 0.5))
          row[key] = dict(ig=float(s.view_gain), entropy=float(s.entropy_term), cdc=float(s.cdc), doig=float(s.doig),
                          toward_prior=int(toward.sum()), sharpened=int((moved & ~toward).sum()),
                          entropy_bits=binary_entropy(e1),
                          removed_mean_e=float(e1[removed].mean()) if removed.any() else float("nan"),
                          removed_free=float((e1[removed] < 0.2).mean()) if removed.any() else float("nan"),
                          removed_before_e=float(e0[removed].mean()) if removed.any() else float("nan"))
      rows.append(row)
      print(json.dumps(row), flush=True)
  names = [k for k in rows[0] if isinstance(rows[0][k], dict)]
  mean = {name: {k: float(np.nanmean([r[name][k] for r in rows])) for k in rows[0][name]} for name in names}
  print(json.dumps(dict(mean=mean, grasps=len(rows))))
  if args.json:
    with open(args.json, "w", encoding="utf-8") as f:
      json.dump(dict(mean=mean, per_grasp=rows, sigma_g=record, command=" ".join([sys.executable] + sys.argv)), f,
                indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
