"""Model choice for σ_p / σ_g on the validation split of the training data (never on the evaluation actions).

    python experiments/action_validation.py --data data/actions_push_small --skill push \\
        --runs runs/sigma_p_a runs/sigma_p_b --thresholds 0.3 0.4 0.5 0.6 --mirror --json runs/val_push.json

For every validation example (the split ``msmem train push|grasp`` holds out: `train.action.select_examples`,
the last ``--val-fraction`` of the scenes by scene index) it scores, like ``msmem evaluate predictors``, the
predicted post-action belief against the ground truth: ``changed_iou`` — IoU of the predicted changed voxels
(believed occupied, E > ½, after the prediction XOR before it) and the true ones (ground truth after XOR
before), 1 when both are empty — per example, and its mean; ``pooled_iou`` — the same over all examples' voxels
together. Rows:

* ``geometric`` — the rule (`planner.predictors.GeometricPredictor`, default config);
* each run (a training run folder, ``checkpoints/`` or a step folder: `models.action.load_action_cnabu`) at each
  change gate ``--thresholds`` (the mixing of `models.action.mix_evidence` with that threshold in place of the
  checkpoint's ``change_threshold``), and with ``--mirror`` also the **mirror average**: the network run on the
  example and on its x-mirror (the shelf is symmetric about its mid-plane; training augments with that mirror),
  the mirrored run's outputs mirrored back, the two runs' raw evidence (network belief, column and voxel change)
  averaged, then gated and mixed.

Prints one line per row; ``--json`` writes them with the command.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from msmem_jax.belief import Belief  # noqa: E402
from msmem_jax.data.action_data import ActionDataset  # noqa: E402
from msmem_jax.geometry.grid import GridSpec  # noqa: E402
from msmem_jax.models import action as A  # noqa: E402
from msmem_jax.planner.predictors import GeometricPredictor  # noqa: E402
from msmem_jax.train.action import BATCH_KEYS, data_spec, select_examples  # noqa: E402


def scores(pred_before, pred_after, gt_before, gt_after) -> tuple[float, int, int]:
  """``(iou, intersection, union)`` of one example's predicted and true changed voxels."""
  said = (pred_before > 0.5) != (pred_after > 0.5)
  true = gt_before != gt_after
  inter, union = int(np.sum(said & true)), int(np.sum(said | true))
  return (1.0 if union == 0 else inter / union), inter, union


def expected(occ) -> np.ndarray:
  occ = np.asarray(occ, np.float64)
  return occ[..., 0] / (occ[..., 0] + occ[..., 1])


def network_outputs(graphdef, params, skill: str, grid: GridSpec, ex: dict, mirror: bool):
  """`models.action.raw_outputs` of one example (its cell maps and geometric input computed as the predictor does)."""
  model = nnx.merge(graphdef, params)
  occ, sem, swept = (jnp.asarray(ex[k], jnp.float32) for k in ("occupancy", "semantic", "swept"))
  maps = ()
  if skill == "push":
    maps = (A.cell_map(jnp.asarray(ex["start_xy"], jnp.float32), grid),
            A.cell_map(jnp.asarray(ex["end_xy"], jnp.float32), grid))
  geo = None
  if model.config.geometric_input:
    kw = (dict(start_xy=ex["start_xy"], end_xy=ex["end_xy"]) if skill == "push" else dict(center_xy=ex["center_xy"]))
    geo = A.geometric_inputs(skill, occ, sem, swept, grid, **{k: jnp.asarray(v, jnp.float32) for k, v in kw.items()})
  return A.raw_outputs(model, occ, sem, swept, maps, geo, mirror=mirror)


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--data", required=True, help="the action dataset the runs were trained on")
  ap.add_argument("--skill", required=True, choices=A.SKILLS)
  ap.add_argument("--runs", nargs="*", default=[], help="training runs / checkpoints to score")
  ap.add_argument("--thresholds", nargs="+", type=float, default=[0.5], help="change gates to try (default: 0.5)")
  ap.add_argument("--mirror", action="store_true", help="also score the mirror average of each run")
  ap.add_argument("--val-fraction", type=float, default=0.1)
  ap.add_argument("--limit", type=int, default=None, help="only the first N validation examples")
  ap.add_argument("--json", default=None)
  args = ap.parse_args(argv)

  dataset = ActionDataset(args.data)
  spec = data_spec(dataset)
  if spec["skill"] != args.skill:
    ap.error(f"{args.data} holds {spec['skill']} data, not {args.skill}")
  grid = spec["grid"]
  _, val, counts = select_examples(dataset, args.skill, args.val_fraction)
  if args.limit:
    val = val[:args.limit]
  keys = list(BATCH_KEYS[args.skill])
  rows: dict[str, dict] = {}

  def add(name, iou, inter, union):
    r = rows.setdefault(name, dict(per_example=[], inter=0, union=0))
    r["per_example"].append(iou)
    r["inter"] += inter
    r["union"] += union

  rule = GeometricPredictor()
  geo_fn = jax.jit(lambda b, *a: (rule.push(None, b, *a, grid) if args.skill == "push" else rule.grasp(None, b, *a, grid)))
  models = []
  for path in args.runs:
    m = A.load_action_cnabu(path)
    graphdef, params = nnx.split(m)
    fn = jax.jit(lambda p, ex, mirror, g=graphdef: network_outputs(g, p, args.skill, grid, ex, mirror), static_argnums=2)
    models.append((path, params, fn))

  for n, i in enumerate(val):
    ex = dataset.example(int(i), keys)
    gt_b, gt_a = np.asarray(ex["gt_occupancy_before"], bool), np.asarray(ex["gt_occupancy_after"], bool)
    before = expected(ex["occupancy"])
    belief = Belief(jnp.asarray(ex["occupancy"], jnp.float32), jnp.asarray(ex["semantic"], jnp.float32))
    a = ((ex["start_xy"], ex["end_xy"]) if args.skill == "push" else (ex["center_xy"],))
    out = geo_fn(belief, *(jnp.asarray(x, jnp.float32) for x in a), jnp.asarray(ex["swept"]))
    add("geometric", *scores(before, expected(out.occupancy), gt_b, gt_a))
    jex = {k: jnp.asarray(v) for k, v in ex.items()}
    for path, params, fn in models:
      for mirror in ((False, True) if args.mirror else (False,)):
        net_occ, net_sem, change, voxel = fn(params, jex, mirror)
        if n == 0 and not mirror:  # this script's mixing is the predictor's at the checkpoint's own gate
          m = nnx.merge(nnx.graphdef(A.load_action_cnabu(path)), params)
          own, _ = A.mix_evidence(belief.occupancy, belief.semantic, net_occ, net_sem, change,
                                  m.config.change_threshold, voxel_change=voxel)
          ref = m.push(belief, *(jnp.asarray(x, jnp.float32) for x in a), jnp.asarray(ex["swept"]), grid) \
              if args.skill == "push" else m.grasp(belief, *(jnp.asarray(x, jnp.float32) for x in a),
                                                   jnp.asarray(ex["swept"]), grid)
          np.testing.assert_allclose(np.asarray(own), np.asarray(ref.occupancy), rtol=1e-4, atol=1e-4)
        for t in args.thresholds:
          occ, _ = A.mix_evidence(belief.occupancy, belief.semantic, net_occ, net_sem, change, t, voxel_change=voxel)
          add(f"{path} t={t:g}{' mirror' if mirror else ''}", *scores(before, expected(occ), gt_b, gt_a))
    if (n + 1) % 25 == 0:
      print(f"  {n + 1}/{len(val)} examples", file=sys.stderr, flush=True)

  report = dict(command=shlex.join([sys.executable, *sys.argv]), data=args.data, skill=args.skill, counts=counts,
                validation_examples=len(val), rows={})
  for name, r in rows.items():
    mean = float(np.mean(r["per_example"]))
    pooled = r["inter"] / max(r["union"], 1)
    report["rows"][name] = dict(changed_iou=mean, pooled_iou=pooled, per_example=r["per_example"])
    print(f"{name:60s} changed_iou {mean:.4f}  pooled {pooled:.4f}")
  if args.json:
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w", encoding="utf-8") as f:
      json.dump(report, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
