"""Benchmark: σ_p over a batch of push candidates — the object-level learned σ_p (`models.object_push`, what ships)
against the geometric rule (the reference, same run) and the per-voxel push CNABU (`models.action`).

The belief and the candidates are realistic: a pushed example of a push dataset (``--data``, the agent's belief
after 1–9 views and its own candidate's swept volume), its candidate repeated ``--candidates`` times with the end
point jittered, so that the batch has the shape `decide` vmaps over. Each predictor runs jitted and vmapped over
the batch; median of ``--repeats`` warm calls, and the first call (compilation included).

    python experiments/bench_push_update.py --data data/actions_push_small --candidates 20 80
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

from experiments.bench_common import device_name, timed  # noqa: E402
from msmem_jax.belief import Belief  # noqa: E402
from msmem_jax.data.action_data import ActionDataset  # noqa: E402
from msmem_jax.eval import predictors as P  # noqa: E402
from msmem_jax.models import action, object_push  # noqa: E402
from msmem_jax.planner.predictors import GeometricPredictor  # noqa: E402
from msmem_jax.train.action import data_spec  # noqa: E402


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--data", required=True, help="a push dataset (msmem generate actions --skill push)")
  ap.add_argument("--example", type=int, default=0)
  ap.add_argument("--candidates", type=int, nargs="+", default=[20, 80])
  ap.add_argument("--repeats", type=int, default=5)
  ap.add_argument("--json", default=None, help="append JSON lines here")
  args = ap.parse_args(argv)

  ds = ActionDataset(args.data)
  spec = data_spec(ds)
  grid = spec["grid"]
  ex = ds.example(args.example)
  belief = Belief(jnp.asarray(ex["occupancy"]), jnp.asarray(ex["semantic"]))
  shipped = P.shipped_update("push", grid)
  if shipped is not None:
    net, weights = object_push.load_object_push(shipped), "shipped"
  else:
    net, weights = object_push.ObjectPushNet(object_push.ObjectPushConfig(n_classes=spec["n_classes"]),
                                             rngs=nnx.Rngs(0)), "random"
  cnn = action.ActionCNABU(action.ActionCNABUConfig.preset("small", "push", grid), rngs=nnx.Rngs(0))
  rule = GeometricPredictor()
  og, os_ = nnx.split(net)
  cg, cs = nnx.split(cnn)
  fns = {
      "geometric rule (reference)": lambda st, b, s, e, w: rule.push(None, b, s, e, w, grid),
      "object-level sigma_p (" + weights + ")": lambda st, b, s, e, w: nnx.merge(og, st[0]).push(b, s, e, w, grid),
      "per-voxel push CNABU": lambda st, b, s, e, w: nnx.merge(cg, st[1]).push(b, s, e, w, grid),
  }
  print(f"{device_name()} — grid {list(grid.shape)}, object model weights: {weights}")
  print(f"{'what':34s} {'candidates':>10s} {'median':>10s} {'first call':>11s} {'vs rule':>8s}")
  for n in args.candidates:
    rng = np.random.default_rng(n)
    start = jnp.broadcast_to(jnp.asarray(ex["start_xy"]), (n, 2))
    end = jnp.asarray(ex["end_xy"])[None] + jnp.asarray(rng.normal(scale=0.01, size=(n, 2)), jnp.float32)
    swept = jnp.broadcast_to(jnp.asarray(ex["swept"]), (n,) + tuple(grid.shape))
    ref = None
    for name, fn in fns.items():
      batched = jax.jit(jax.vmap(fn, in_axes=(None, None, 0, 0, 0)))
      median, first = timed(lambda: batched((os_, cs), belief, start, end, swept), args.repeats)
      ref = median if ref is None else ref
      row = dict(what=name, candidates=n, median_ms=median * 1e3, first_call_s=first, vs_rule=median / ref,
                 device=device_name(), weights=weights if "object" in name else None)
      print(f"{name:34s} {n:10d} {median * 1e3:8.1f}ms {first:10.1f}s {median / ref:7.2f}×")
      if args.json:
        with open(args.json, "a", encoding="utf-8") as f:
          f.write(json.dumps(row) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
