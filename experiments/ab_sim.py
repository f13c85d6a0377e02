"""A/B benchmark: C MuJoCo ``mj_step`` rate of two `ModelConfig` option sets, interleaved in one process.

This development machine is noisy (the same binary varies up to 2× between minutes), so the two option
sets are timed in alternating rounds on the same settled scenes, and each scene's best round is kept.
Option sets are ``key=value`` lists of `ModelConfig` fields (values parsed as Python literals, strings
otherwise); an empty list is the default model.

  python experiments/ab_sim.py --a integrator=implicitfast --b "" --seeds 0-9
  python experiments/ab_sim.py --a midphase_proxy=False --out experiments/results/ab.jsonl

Prints per-scene rates and the median over scenes for both, and their ratio (B / A), and how far apart
the objects of A and B end after the timed idle steps (both start from B's settled state).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import datetime
import json
import os
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from msmem_jax.sim import mjcf  # noqa: E402
from msmem_jax.sim import physics as P  # noqa: E402
from msmem_jax.sim.scene import SceneConfig, sample_scene  # noqa: E402


def parse_options(text: str) -> dict:
  """``"a=1 b=Euler"`` (spaces or commas) → ``{"a": 1, "b": "Euler"}``; unknown fields raise ValueError."""
  fields = {f.name for f in dataclasses.fields(mjcf.ModelConfig)}
  out = {}
  for item in text.replace(",", " ").split():
    key, sep, value = item.partition("=")
    if not sep or key not in fields:
      raise ValueError(f"option {item!r}: expected key=value with key a ModelConfig field ({sorted(fields)})")
    try:
      out[key] = ast.literal_eval(value)
    except (ValueError, SyntaxError):
      out[key] = value
  return out


def seeds_from(text: str) -> list[int]:
  if "-" in text:
    lo, hi = (int(v) for v in text.split("-"))
    return list(range(lo, hi + 1))
  return [int(v) for v in text.split(",")]


def time_steps(state: P.SimState, physics0: np.ndarray, nstep: int) -> tuple[float, np.ndarray]:
  """Steps/s of ``nstep`` C `mj_step` calls from ``physics0`` (gripper parked), and the end state vector."""
  m = state.world.model
  d = mujoco.MjData(m)
  mujoco.mj_setState(m, d, physics0, P.FULLPHYSICS)
  d.mocap_pos[:], d.mocap_quat[:] = state.world.park_pose
  t = time.perf_counter()
  for _ in range(nstep):
    mujoco.mj_step(m, d)
  dt = time.perf_counter() - t
  out = np.empty(state.world.nstate)
  mujoco.mj_getState(m, d, out, P.FULLPHYSICS)
  return nstep / dt, out


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--a", default="integrator=implicitfast", help="option set A (the reference)")
  parser.add_argument("--b", default="", help="option set B (default: the default ModelConfig)")
  parser.add_argument("--seeds", default="0-9", help="scene seeds: 'lo-hi' or a comma list")
  parser.add_argument("--rounds", type=int, default=5)
  parser.add_argument("--steps", type=int, default=1000)
  parser.add_argument("--settle", type=float, default=0.5, help="settle seconds (under B) before timing")
  parser.add_argument("--out", default=None, help="append JSON lines to this file")
  args = parser.parse_args(argv)
  if args.rounds < 1 or args.steps < 1:
    parser.error("--rounds and --steps must be positive")
  opts = {"a": parse_options(args.a), "b": parse_options(args.b)}
  cfgs = {k: mjcf.ModelConfig(**v) for k, v in opts.items()}
  device = f"cpu ({platform.machine()}, {os.cpu_count()} cores)"
  print(f"A: {opts['a'] or 'defaults'}   B: {opts['b'] or 'defaults'}   device: {device}, mujoco "
        f"{mujoco.__version__}")
  rows = []
  for seed in seeds_from(args.seeds):
    scene = sample_scene(jax.random.key(seed), SceneConfig())
    states = {k: P.init_state(scene, config=c) for k, c in cfgs.items()}
    if states["a"].world.nstate != states["b"].world.nstate:
      raise ValueError("option sets A and B give models with different state vectors (e.g. gripper=None on "
                       "one side): both must start from the same settled state")
    settled, _ = P.settle(states["b"], args.settle)
    start = settled.physics[0]
    best = {k: 0.0 for k in cfgs}
    final = {}
    for _ in range(args.rounds):
      for k, st in states.items():
        rate, final[k] = time_steps(st, start, args.steps)
        best[k] = max(best[k], rate)
    nobj = int(np.sum(settled.valid))
    pos = {k: settled.replace(physics=ph[None]).object_pos()[0] for k, ph in final.items()}
    valid = settled.valid[0]
    apart = float(np.max(np.linalg.norm(pos["a"][valid] - pos["b"][valid], axis=-1)))
    row = dict(name="c_mj_step_ab", seed=seed, objects=nobj, a=best["a"], b=best["b"], ratio=best["b"] / best["a"],
               apart_m=apart, a_options=opts["a"], b_options=opts["b"], device=device, steps=args.steps,
               rounds=args.rounds, stat="best round, interleaved", date=datetime.date.today().isoformat(),
               mujoco=mujoco.__version__)
    rows.append(row)
    print(f"seed {seed}: {nobj:2d} objects  A {best['a']:7.0f}/s  B {best['b']:7.0f}/s  B/A {row['ratio']:.3f}  "
          f"objects apart after {args.steps} steps {apart * 1e3:.3f} mm", flush=True)
  med = {k: statistics.median(r[k] for r in rows) for k in ("a", "b")}
  print(f"median over {len(rows)} scenes: A {med['a']:.0f}/s  B {med['b']:.0f}/s  B/A {med['b'] / med['a']:.3f}")
  if args.out:
    with open(args.out, "a") as f:
      for r in rows:
        f.write(json.dumps(r) + "\n")


if __name__ == "__main__":
  main()
