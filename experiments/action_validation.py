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
* each object-level σ_p run (``msmem train push-objects``: `models.object_push.load_object_push`) at each move
  threshold ``--thresholds`` and its own (its push with that threshold; ``move>T`` rows);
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

from msmem_jax.belief import Belief, expected_occupancy  # noqa: E402
from msmem_jax.data.action_data import ActionDataset  # noqa: E402
from msmem_jax.eval.predictors import checkpoint_model  # noqa: E402
from msmem_jax.eval.updates import changed_iou, changed_voxels  # noqa: E402
from msmem_jax.geometry.grid import GridSpec  # noqa: E402
from msmem_jax.models import action as A  # noqa: E402
from msmem_jax.models import object_push as OP  # noqa: E402
from msmem_jax.planner.predictors import GeometricPredictor  # noqa: E402
from msmem_jax.train.action import BATCH_KEYS, data_spec, select_examples  # noqa: E402


def scores(belief_before: Belief, belief_after: Belief, gt_before, gt_after) -> tuple[float, int, int]:
  """``(iou, intersection, union)`` of one example's predicted and true changed voxels (`eval.updates`' rules)."""
  said = changed_voxels(np.asarray(expected_occupancy(belief_before)), np.asarray(expected_occupancy(belief_after)))
  true = changed_voxels(np.asarray(gt_before, bool), np.asarray(gt_after, bool))
  return changed_iou(said, true), int(np.sum(said & true)), int(np.sum(said | true))


def network_outputs(graphdef, params, grid: GridSpec, belief: Belief, swept, xy: dict, mirror: bool):
  """`models.action.raw_outputs` of one example, its cell maps and geometric input those of the predictor
  (`ActionCNABU.action_inputs`)."""
  model = nnx.merge(graphdef, params)
  maps, geo = model.action_inputs(belief, swept, grid, **xy)
  return A.raw_outputs(model, belief.occupancy, belief.semantic, swept, maps, geo, mirror=mirror)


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
  xy_keys = ("start_xy", "end_xy") if args.skill == "push" else ("center_xy",)
  geo_fn = jax.jit(lambda b, s, xy: (rule.push(None, b, xy["start_xy"], xy["end_xy"], s, grid) if args.skill == "push"
                                     else rule.grasp(None, b, xy["center_xy"], s, grid)))
  models, object_models = [], []
  for path in args.runs:
    if checkpoint_model(path) == OP.CHECKPOINT_MODEL:  # the object-level σ_p: its own push at each move threshold
      if args.skill != "push":
        ap.error(f"{path} holds an object-level push model; --skill must be push")
      net = OP.load_object_push(path)
      graphdef, params = nnx.split(net)
      fn = jax.jit(lambda p, b, s, xy, t, g=graphdef: nnx.merge(g, p).push(b, xy["start_xy"], xy["end_xy"], s, grid,
                                                                          move_threshold=t))
      object_models.append((path, net.config.move_threshold, params, fn))
      continue
    model = A.load_action_cnabu(path)
    graphdef, params = nnx.split(model)
    fn = jax.jit(lambda p, b, s, xy, mirror, g=graphdef: network_outputs(g, p, grid, b, s, xy, mirror),
                 static_argnums=4)

    def method(p, b, s, xy, g=graphdef):  # the predictor's own push / grasp, for the check below
      return getattr(nnx.merge(g, p), args.skill)(b, *(xy[k] for k in xy_keys), s, grid)

    method = jax.jit(method)
    models.append((path, model.config.change_threshold, params, fn, method))

  for n, i in enumerate(val):
    ex = dataset.example(int(i), keys)
    belief = Belief(jnp.asarray(ex["occupancy"], jnp.float32), jnp.asarray(ex["semantic"], jnp.float32))
    swept = jnp.asarray(ex["swept"])
    xy = {k: jnp.asarray(ex[k], jnp.float32) for k in xy_keys}
    truth = (ex["gt_occupancy_before"], ex["gt_occupancy_after"])
    add("geometric", *scores(belief, geo_fn(belief, swept, xy), *truth))
    for path, own_t, params, fn in object_models:
      for t in sorted(set(args.thresholds) | {own_t}):
        add(f"{path} move>{t:g}", *scores(belief, fn(params, belief, swept, xy, t), *truth))
    for path, own_gate, params, fn, method in models:
      for mirror in ((False, True) if args.mirror else (False,)):
        net_occ, net_sem, change, voxel = fn(params, belief, swept, xy, mirror)
        if n == 0 and not mirror:  # this script's mixing is the predictor's at the checkpoint's own gate
          own, _ = A.mix_evidence(belief.occupancy, belief.semantic, net_occ, net_sem, change, own_gate,
                                  voxel_change=voxel)
          np.testing.assert_allclose(np.asarray(own), np.asarray(method(params, belief, swept, xy).occupancy),
                                     rtol=1e-4, atol=1e-4)
        for t in args.thresholds:
          occ, sem = A.mix_evidence(belief.occupancy, belief.semantic, net_occ, net_sem, change, t, voxel_change=voxel)
          add(f"{path} t={t:g}{' mirror' if mirror else ''}", *scores(belief, Belief(occ, sem), *truth))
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
