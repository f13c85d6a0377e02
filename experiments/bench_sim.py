"""Benchmark: shelf physics throughput (world-steps/s) of C MuJoCo and MJX on one sampled scene.

Measures, in one process, on a settled `sample_scene` shelf (≈ 25 objects at the default fill, or fewer
with ``--fill``) with the kinematic gripper parked in front of the shelf:

  * C MuJoCo ``mj_step`` on one world — the reference every ratio is taken against;
  * C ``mujoco.rollout`` on 1/16/64 worlds with 1 and 2 threads;
  * MJX (``jit(vmap(scan(mjx.step)))``) on 1/16/64 worlds on CPU (few steps; compile time reported
    separately) or 1/64/1024 on GPU, with ``--impl jax`` (default) or ``warp`` (needs warp-lang).

Prints a table and appends JSON lines (name, device, sizes, median seconds, world-steps/s, ratio vs the
C reference) to ``--out``. If MJX-JAX on a GPU stays below 100k world-steps/s, the model's contact-pair
counts, contact capacities and solver iterations are printed so the bottleneck can be named.

  python experiments/bench_sim.py --quick                       # CPU smoke run (~2 min cold)
  python experiments/bench_sim.py --out bench.jsonl             # full CPU run
  python experiments/bench_sim.py --mjx-batches 1,64,1024 --mjx-steps 100   # GPU

The model is the default `ModelConfig` (NoSlip only inside grasps, so none on the idle scene; MuJoCo
constraint islands off, semi-implicit Euler); ``--noslip-always`` / ``--islands`` /
``--integrator implicitfast`` restore the earlier options; ``--sleep``
turns on MuJoCo sleeping (C only; the settled scene then sleeps, so its steps/s are not comparable). For
sweeping MJX's pair and contact work on a GPU: ``--hull-segments`` (polygon vertices of the cans' and the
mustard bottle's cross-sections; default 20 / 12), ``--pairs-per-object`` and ``--contacts-per-object``
(MJX-JAX ``max_geom_pairs`` / ``max_contact_points`` and ``nconmax``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
import warnings

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from experiments.bench_common import device_name  # noqa: E402
from msmem_jax.sim import library as L  # noqa: E402
from msmem_jax.sim import mjcf  # noqa: E402
from msmem_jax.sim import physics as P  # noqa: E402
from msmem_jax.sim.scene import SceneConfig, sample_scene  # noqa: E402


def _ints(text: str) -> list[int]:
  return [int(v) for v in text.split(",") if v.strip()]


def hull_library(segments: int | None):
  """The default library with ``segments`` cross-section vertices for the round (elliptic) classes."""
  if segments is None:
    return L.default_library()
  rows = [dataclasses.replace(s, segments=segments) if s.shape in ("cylinder", "bottle") and s.corner == 0.0
          else s for s in L.OBJECT_TABLE]
  return L.library_from_table(rows)


def islands_on(m: mujoco.MjModel) -> bool:
  return not m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_ISLAND)


def make_state(args) -> P.SimState:
  lo, hi = (float(v) for v in args.fill.split(","))
  cfg = SceneConfig(capacity=args.capacity, fill_range=(lo, hi))
  scene = sample_scene(jax.random.key(args.seed), cfg)
  defaults = mjcf.ModelConfig()
  mcfg = mjcf.ModelConfig(gripper=None if args.no_gripper else mjcf.GripperSpec(),
                          noslip_iterations=args.noslip, noslip_always=args.noslip_always, islands=args.islands,
                          sleep=args.sleep, cone=args.cone, integrator=args.integrator, iterations=args.iterations,
                          ls_iterations=args.ls_iterations,
                          pairs_per_object=args.pairs_per_object or defaults.pairs_per_object,
                          contacts_per_object=args.contacts_per_object or defaults.contacts_per_object)
  library = hull_library(args.hull_segments)
  state = P.init_state(scene, library=library, config=mcfg)
  m = state.world.model
  print(f"model: NoSlip {m.opt.noslip_iterations} per step ({mcfg.noslip_iterations} inside grasps), islands "
        f"{'on' if islands_on(m) else 'off'}, sleep {'on' if mcfg.sleep else 'off'}, mesh vertices "
        f"{[int(v) for v in m.mesh_vertnum]}")
  state, report = P.settle(state, 0.5)
  print(f"scene: {int(np.sum(state.valid))} objects, nq={state.world.model.nq}, nv={state.world.model.nv}, "
        f"settle penetration {1e3 * report.max_penetration.max():.3f} mm, ncon={int(report.ncon.max())}, "
        f"problems={report.problems() or 'none'}")
  return state


def _with_seed(args, seed: int):
  out = argparse.Namespace(**vars(args))
  out.seed = seed
  return out


def bench_mj_step(state: P.SimState, nstep: int, repeats: int) -> float:
  m = state.world.model
  d = mujoco.MjData(m)
  times = []
  for _ in range(repeats):
    mujoco.mj_setState(m, d, state.physics[0], P.FULLPHYSICS)
    d.mocap_pos[:], d.mocap_quat[:] = state.world.park_pose
    t = time.perf_counter()
    for _ in range(nstep):
      mujoco.mj_step(m, d)
    times.append(time.perf_counter() - t)
  return statistics.median(times)


def bench_rollout(state: P.SimState, batch: int, nthread: int, nstep: int, repeats: int) -> float:
  batched = P.SimState(state.world, np.repeat(state.physics[:1], batch, 0), np.repeat(state.valid[:1], batch, 0))
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    P.rollout(batched, nstep, nthread=nthread, check=False)
    times.append(time.perf_counter() - t)
  return statistics.median(times)


def bench_mjx(state: P.SimState, batch: int, nstep: int, repeats: int, impl: str):
  batched = P.SimState(state.world, np.repeat(state.physics[:1], batch, 0), np.repeat(state.valid[:1], batch, 0))
  mx = P.mjx_model(state.world, impl)
  dx = P.mjx_data(batched, impl)
  fn = P.make_mjx_step(mx, nstep)
  t = time.perf_counter()
  out = fn(dx)
  jax.block_until_ready(out)
  compile_s = time.perf_counter() - t
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    out = fn(dx)
    jax.block_until_ready(out)
    times.append(time.perf_counter() - t)
  new = batched.replace(physics=P.mjx_to_physics(state.world, out[0]))
  ref, _ = P.rollout(batched.select(0), nstep, check=False)
  drift = float(np.nanmax(np.abs(new.select(0).object_pos() - ref.object_pos())))
  full = bool(P.mjx_contact_overflow(state.world, mx, out[0], out[1]).any())
  return statistics.median(times), compile_s, drift, full


def explain_model(state: P.SimState) -> None:
  w = state.world
  m = w.model
  types = np.sort(m.geom_type[w.pairs], axis=1)
  names = {int(v): mujoco.mjtGeom(int(v)).name.replace("mjGEOM_", "").lower() for v in np.unique(types)}
  counts = {}
  for a, b in types:
    key = f"{names[int(a)]}-{names[int(b)]}"
    counts[key] = counts.get(key, 0) + 1
  print("  candidate geom pairs:", len(w.pairs), counts)
  print(f"  caps: nconmax={w.caps.nconmax} njmax={w.caps.njmax} max_contact_points={w.caps.max_contact_points} "
        f"max_geom_pairs={w.caps.max_geom_pairs}")
  print(f"  solver: {mujoco.mjtSolver(m.opt.solver).name} iterations={m.opt.iterations} "
        f"ls_iterations={m.opt.ls_iterations} cone={mujoco.mjtCone(m.opt.cone).name} "
        f"integrator={mujoco.mjtIntegrator(m.opt.integrator).name} dt={m.opt.timestep}")


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--quick", action="store_true",
                      help="CPU smoke run: ~6 objects, no gripper, few steps and batches, MJX batch 1")
  parser.add_argument("--out", default=None, help="append JSON lines to this file")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--fill", default="0.30,0.45", help="scene fill range low,high")
  parser.add_argument("--capacity", type=int, default=32)
  parser.add_argument("--no-gripper", action="store_true", help="model without the gripper")
  parser.add_argument("--noslip", type=int, default=3,
                      help="C MuJoCo NoSlip iterations inside grasps (MJX has none)")
  parser.add_argument("--noslip-always", action="store_true",
                      help="run NoSlip on every step (the model option before NoSlip was limited to grasps)")
  parser.add_argument("--islands", action="store_true", help="MuJoCo constraint islands on (default off)")
  parser.add_argument("--sleep", action="store_true",
                      help="MuJoCo sleeping on (C only; a settled scene sleeps: steps/s not comparable)")
  parser.add_argument("--hull-segments", type=int, default=None,
                      help="cross-section vertices of the round classes (default: the library's 20 / 12)")
  parser.add_argument("--pairs-per-object", type=int, default=None, help="ModelConfig.pairs_per_object")
  parser.add_argument("--contacts-per-object", type=int, default=None, help="ModelConfig.contacts_per_object")
  parser.add_argument("--cone", default="pyramidal", choices=("pyramidal", "elliptic"))
  parser.add_argument("--integrator", default=mjcf.ModelConfig().integrator,
                      choices=mjcf.INTEGRATORS, help="ModelConfig.integrator")
  parser.add_argument("--iterations", type=int, default=10, help="solver iterations")
  parser.add_argument("--ls-iterations", type=int, default=8, help="line-search iterations")
  parser.add_argument("--steps", type=int, default=500, help="C MuJoCo steps per timing")
  parser.add_argument("--batches", default="1,16,64", help="C rollout batch sizes")
  parser.add_argument("--threads", default="1,2", help="C rollout thread counts")
  parser.add_argument("--mjx-batches", default=None, help="MJX batch sizes (default 1,16,64 CPU; 1,64,1024 GPU)")
  parser.add_argument("--mjx-steps", type=int, default=None, help="MJX steps per call (default 10 CPU, 100 GPU)")
  parser.add_argument("--impl", default="jax", choices=("jax", "warp"))
  parser.add_argument("--no-mjx", action="store_true")
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--more-scenes", type=int, default=0,
                      help="also time C mj_step on this many further scenes (seeds seed+1, ...) and report the "
                           "median over all of them (scenes differ in object count and mix)")
  parser.add_argument("--cache-dir", default=os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
  args = parser.parse_args(argv)

  jax.config.update("jax_compilation_cache_dir", os.path.abspath(args.cache_dir))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
  gpu = jax.default_backend() == "gpu"
  if args.quick:
    args.fill = "0.10,0.12" if args.fill == "0.30,0.45" else args.fill
    args.steps = min(args.steps, 200)
    args.batches = "1,16" if args.batches == "1,16,64" else args.batches
    args.repeats = min(args.repeats, 2)
    args.no_gripper = True  # MJX-JAX compiles the gripper scene for ~4 min on a 2-core CPU
  mjx_batches = _ints(args.mjx_batches) if args.mjx_batches else ([1, 64, 1024] if gpu else ([1] if args.quick else [1, 16, 64]))
  mjx_steps = args.mjx_steps or (100 if gpu else (5 if args.quick else 10))
  if args.impl == "warp" and not P.warp_available():
    print("impl=warp requested but warp-lang is not installed; skipping MJX")
    args.no_mjx = True

  device = device_name()
  print(f"device: {device}; jax {jax.__version__}, mujoco {mujoco.__version__}")
  state = make_state(args)
  nobj = int(np.sum(state.valid))
  rows = []
  ref_t = bench_mj_step(state, args.steps, args.repeats)
  ref_rate = args.steps / ref_t
  rows.append(dict(name="c_mj_step", backend="c", batch=1, threads=1, steps=args.steps, median_s=ref_t,
                   world_steps_per_s=ref_rate))
  if args.more_scenes > 0:
    rates, counts = [ref_rate], [nobj]
    for k in range(1, args.more_scenes + 1):
      other = make_state(_with_seed(args, args.seed + k))
      rates.append(args.steps / bench_mj_step(other, args.steps, args.repeats))
      counts.append(int(np.sum(other.valid)))
    print("C mj_step per scene (objects: steps/s):", ", ".join(f"{c}: {r:.0f}" for c, r in zip(counts, rates)))
    rows.append(dict(name="c_mj_step_scenes", backend="c", batch=1, threads=1, steps=args.steps,
                     median_s=args.steps / statistics.median(rates), world_steps_per_s=statistics.median(rates),
                     scenes=len(rates), scene_objects=counts, scene_rates=rates))
  for nthread in _ints(args.threads):
    for b in _ints(args.batches):
      t = bench_rollout(state, b, nthread, args.steps, args.repeats)
      rows.append(dict(name="c_rollout", backend="c", batch=b, threads=nthread, steps=args.steps, median_s=t,
                       world_steps_per_s=b * args.steps / t))
  if not args.no_mjx:
    with warnings.catch_warnings():
      warnings.simplefilter("ignore", P.PhysicsWarning)
      for b in mjx_batches:
        t, comp, drift, full = bench_mjx(state, b, mjx_steps, args.repeats, args.impl)
        rows.append(dict(name=f"mjx_{args.impl}", backend=f"mjx-{args.impl}", batch=b, threads=None,
                         steps=mjx_steps, median_s=t, world_steps_per_s=b * mjx_steps / t, compile_s=comp,
                         drift_vs_c_m=drift, contact_buffer_full=full))
  print(f"\n{'name':12s} {'batch':>6s} {'thr':>4s} {'steps':>6s} {'median s':>10s} {'world-steps/s':>14s} "
        f"{'ratio':>8s} {'compile s':>10s} {'drift m':>9s}")
  for r in rows:
    r["ratio_vs_c_mj_step"] = r["world_steps_per_s"] / ref_rate
    print(f"{r['name']:12s} {r['batch']:6d} {str(r['threads'] or '-'):>4s} {r['steps']:6d} {r['median_s']:10.4f} "
          f"{r['world_steps_per_s']:14.1f} {r['ratio_vs_c_mj_step']:8.3f} "
          f"{r.get('compile_s', float('nan')):10.1f} {r.get('drift_vs_c_m', float('nan')):9.2e}")
  mjx_rows = [r for r in rows if r["backend"] == "mjx-jax"]
  if mjx_rows and gpu and max(r["world_steps_per_s"] for r in mjx_rows) < 1e5:
    print("\nMJX-JAX below 100k world-steps/s on GPU; model cost drivers:")
    explain_model(state)
  elif mjx_rows and not gpu:
    print("\nmodel cost drivers (MJX-JAX):")
    explain_model(state)
  if args.out:
    with open(args.out, "a") as f:
      for r in rows:
        m = state.world.model
        f.write(json.dumps(dict(r, device=device, objects=nobj, gripper=not args.no_gripper,
                                noslip_per_step=int(m.opt.noslip_iterations), islands=islands_on(m),
                                sleep=args.sleep, hull_vertices=[int(v) for v in m.mesh_vertnum],
                                max_geom_pairs=state.world.caps.max_geom_pairs,
                                max_contact_points=state.world.caps.max_contact_points,
                                date=time.strftime("%Y-%m-%d"), bench="bench_sim")) + "\n")
    print(f"\nappended {len(rows)} JSON lines to {args.out}")


if __name__ == "__main__":
  main()
