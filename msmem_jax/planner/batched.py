r"""Batched closed-loop episodes: B scenes in lockstep, their JAX work sharded over a device mesh.

`run_episodes(keys, scene_config, policy, steps, config, mesh)` runs one episode per key — the same
episode `episode.run_episode` runs for that key (same scene key, same per-step push/grasp keys, same
actions; metrics within float tolerance) — but advances all B of them together, one step at a time:

* **host, per scene** (numpy / C MuJoCo, serial): scene sampling and settling, push and grasp execution,
  ground truth, metrics, and the bookkeeping of visited views, forced follow-up views and drops;
* **device, batched** (one `distributed.sharded_vmap` call per stage over the scene axis, padded to a
  multiple of the mesh size with `distributed.shard_batch`): UPS / frontier push candidates with their
  swept volumes and UGS grasp candidates (the persistent `GraspBuffer` of every scene stacked along the
  batch axis) in one call, `mmas.decide` in one call, the belief update of every scene that manipulated
  (σ_p / σ_g) in one call, and the render + σ_o fusion of every scene that observes in one call.

A scene whose step is a forced view (the follow-up v* of its last manipulation) takes part in the
candidate and decide calls like the others, but its results are ignored (its grasp buffer is kept), so
every call has the same shapes each step and compiles once per configuration and mesh; a stage that no
scene needs this step is skipped. Nothing is communicated between devices: scene ``i``'s values do not
depend on the device count (1 and N devices agree to float tolerance).

Timings in the `StepLog`\ s are those of the batched stages (shared by the scenes that took part) and of
each scene's own simulator call.

Typical use (e.g. a Table I style evaluation of many scenes on all local GPUs)::

  from msmem_jax.distributed import default_mesh
  keys = [jax.random.key(seed) for seed in range(64)]
  results = run_episodes(keys, SceneConfig(), "ms-mem", 40, EpisodeConfig.preset("small"),
                         mesh=default_mesh())
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from msmem_jax import distributed as D
from msmem_jax.belief import Belief, uniform_prior
from msmem_jax.grasp.fusion import GraspBuffer
from msmem_jax.grasp.representation import GraspPose, pose_to_sim_grasp
from msmem_jax.planner import episode as E
from msmem_jax.planner.episode import POLICIES, EpisodeConfig, EpisodeResult, StepLog, _Observer
from msmem_jax.planner.mmas import GRASP, PUSH, SKILLS, VIEW, decide_jit, trace_count
from msmem_jax.sim import physics as phys
from msmem_jax.sim import skills as sk
from msmem_jax.sim.groundtruth import ground_truth
from msmem_jax.sim.library import default_library
from msmem_jax.sim.scene import SceneConfig, sample_scene
from msmem_jax.sim.types import Scene, ShelfSpec

__all__ = ["run_episodes"]

_NONE = 0  # belief-update modes of the manipulation stage (PUSH = 1, GRASP = 2 as in mmas)


# ----------------------------------------------------------------------------------------- keys
def _episode_keys(keys) -> list:
  """The episodes' keys as a list of typed PRNG keys (ints → ``jax.random.key``, raw uint32 keys wrapped)."""
  if isinstance(keys, (int, np.integer)) or getattr(keys, "ndim", None) == 0:
    raise ValueError("keys must be a sequence of PRNG keys or ints (one per episode), got a single key; "
                     "wrap it in a list")
  if isinstance(keys, jax.Array) and jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
    if keys.ndim != 1:
      raise ValueError(f"a typed key array must have shape (B,), got {keys.shape}")
    items = [keys[i] for i in range(keys.shape[0])]
  elif isinstance(keys, (np.ndarray, jax.Array)):
    if keys.ndim != 2 or not np.issubdtype(keys.dtype, np.unsignedinteger):
      raise ValueError(f"a raw key array must be uint32 of shape (B, 2), got {keys.dtype} {keys.shape}")
    items = list(keys)
  else:
    try:
      items = list(keys)
    except TypeError:
      raise ValueError(f"keys must be a sequence of PRNG keys or ints, got {type(keys).__name__}") from None
  if not items:
    raise ValueError("keys must not be empty (one key per episode)")
  out = []
  for n, k in enumerate(items):
    if isinstance(k, (bool, np.bool_)):
      raise ValueError(f"keys[{n}] must be an int or a PRNG key, got {k!r}")
    if isinstance(k, (int, np.integer)):
      out.append(jax.random.key(int(k)))
    elif isinstance(k, jax.Array) and jax.dtypes.issubdtype(k.dtype, jax.dtypes.prng_key) and k.ndim == 0:
      out.append(k)
    elif np.shape(k) == (2,) and np.issubdtype(np.asarray(k).dtype, np.unsignedinteger):
      out.append(jax.random.wrap_key_data(jnp.asarray(k, jnp.uint32)))  # a legacy raw key (default impl)
    else:
      raise ValueError(f"keys[{n}] must be an int or a single PRNG key, got {type(k).__name__} of shape "
                       f"{np.shape(k)}")
  impls = {str(jax.random.key_impl(k)) for k in out}
  if len(impls) != 1:
    raise ValueError(f"all keys must use the same PRNG implementation, got {sorted(impls)}")
  return out


# ---------------------------------------------------------------------------------- the stages
def _select(flag, new, old):
  return jax.tree.map(lambda n, o: jnp.where(flag, n, o), new, old)


@functools.lru_cache(maxsize=8)
def _stages(cfg: EpisodeConfig, policy: str, mesh: Mesh, impl: str):
  """The batched, sharded per-stage programs of one (config, policy, mesh): built (and compiled) once."""
  pol = POLICIES[policy]
  library, shelf, grid = default_library(), ShelfSpec(), cfg.grid
  params = dataclasses.replace(cfg.decide, allow_push=pol.push, allow_grasp=pol.grasp, use_cdc=pol.cdc)
  observer = _Observer(cfg, library, shelf)
  wrap = functools.partial(jax.random.wrap_key_data, impl=impl)

  # the predictor's and proposer's parameters (`pp`, `qp`) are shared by the batch (in_axes None), traced
  def observe(belief, scene, pose, do, pp):
    return _select(do, observer(belief, scene, pose, pp), belief)

  def candidates(belief, buffer, k_push, k_grasp, do, fpp_pool, qp):
    fused, cands = E._step_candidates(belief, buffer, wrap(k_push), wrap(k_grasp), cfg, pol, shelf, fpp_pool, qp)
    return _select(do, fused, buffer), cands  # a forced-view step leaves the buffer as it was

  def decide(belief, cands, visited, allowed, pool, pp):
    return decide_jit(belief, cands, pool, grid, cfg.predictor, params, visited, allowed, predictor_params=pp)

  def manipulated(belief, cands, index, mode, pp):
    out = belief
    if pol.push and cands.pushes.capacity > 0:
      pc = cands.pushes
      i = jnp.minimum(index, pc.capacity - 1)
      out = _select(mode == PUSH, cfg.predictor.push(pp, belief, pc.start_xy[i], pc.end_xy[i], cands.push_swept[i],
                                                     grid), out)
    if pol.grasp and cands.grasps.capacity > 0:
      gc = cands.grasps
      i = jnp.minimum(index, gc.capacity - 1)
      out = _select(mode == GRASP, cfg.predictor.grasp(pp, belief, gc.center_xy[i], gc.swept[i], grid), out)
    return out

  sv = functools.partial(D.sharded_vmap, mesh=mesh)
  return dict(observe=sv(observe, in_axes=(0, 0, 0, 0, None)),
              candidates=sv(candidates, in_axes=(0, 0, 0, 0, 0, None, None)),
              decide=sv(decide, in_axes=(0, 0, 0, 0, None, None)),
              manipulated=sv(manipulated, in_axes=(0, 0, 0, 0, None)))


# ------------------------------------------------------------------------------ host, per scene
@dataclasses.dataclass
class _Lane:
  """One episode's host state."""

  state: object
  start: Scene
  scene: Scene
  gt: object
  gt_start: object
  visited: np.ndarray
  grasped: np.ndarray
  push_keys: np.ndarray
  grasp_keys: np.ndarray
  forced: int | None = None
  dropped: bool = False
  belief_start: Belief | None = None
  log: list = dataclasses.field(default_factory=list)


def _log_step(lane: _Lane, belief: Belief, n_classes: int, shelf: ShelfSpec, *fields, **kw) -> StepLog:
  """`episode._step_record` of the lane, appended to its log (and its drop flag updated)."""
  rec = E._step_record(belief, lane.gt, n_classes, shelf, lane.start, lane.scene, lane.grasped, *fields, **kw)
  lane.dropped = lane.dropped or rec.drops > 0
  lane.log.append(rec)
  return rec


def _row(tree, b: int):
  return jax.tree.map(lambda x: x[b], tree)


def _stack(items):
  return jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]), *items)


def run_episodes(keys: Sequence, scene_config: SceneConfig | None = None, policy: str = "ms-mem", steps: int = 40,
                 config: EpisodeConfig | None = None, mesh: Mesh | None = None,
                 progress: bool = False, predictor_params=None, proposer_params=None) -> list[EpisodeResult]:
  r"""Run one closed-loop episode per key, all in lockstep, the JAX work sharded over ``mesh`` (module docstring).

  Args:
    keys: one PRNG key (typed, or a raw uint32 ``(2,)`` key) or int seed per episode — a sequence, a
      ``(B,)`` typed key array or a ``(B, 2)`` raw key array. Episode ``i`` equals
      ``run_episode(keys[i], scene_config, policy, steps, config)``.
    scene_config: `SceneConfig` of the sampled scenes (default ``SceneConfig()``; one capacity for all).
    policy: a name in `episode.POLICIES`.
    steps: actions after the initial observation (MEM: 40).
    config: `EpisodeConfig` (default ``EpisodeConfig()``).
    mesh: a 1-D `jax.sharding.Mesh` whose axis the scene axis is sharded over (default
      `distributed.default_mesh()`: all local devices). The batch is padded to a multiple of its size.
    progress: show a tqdm progress bar over the steps.
    predictor_params, proposer_params: the parameters of ``config.predictor`` and ``config.proposer`` (any
      pytrees, replicated on every device and traced; None for the geometric ones), as in `run_episode`.

  Returns:
    A list of B `EpisodeResult`\ s in the order of ``keys`` (``compiles``: traces of `decide` during the
    whole batched run, the same number in every result).

  Raises:
    ValueError: empty or malformed keys, unknown policy, ``steps < 1``, a bad config or mesh.
  """
  _, steps, cfg = E._check_run(policy, steps, config, scene_config)
  mesh = D.default_mesh() if mesh is None else mesh
  D.mesh_size(mesh)  # a Mesh with one axis, else ValueError
  key_list = _episode_keys(keys)
  steps, n = int(steps), len(key_list)
  library, shelf, grid = default_library(), ShelfSpec(), cfg.grid
  n_classes = library.n_classes
  pool, fpp_pool, (first_manip, last_manip) = E._pools_and_window(cfg, steps)
  stages = _stages(cfg, policy, mesh, str(jax.random.key_impl(key_list[0])))
  poses = np.asarray(pool.poses, np.float32)
  pool_r, fpp_r = D.replicate(pool, mesh), D.replicate(fpp_pool, mesh)
  pp_r, qp_r = D.replicate(predictor_params, mesh), D.replicate(proposer_params, mesh)

  def place(tree):
    return D.shard_batch(tree, mesh).tree

  # ---- per scene on the host: sample, settle, ground truth, key schedule (as run_episode derives them)
  lanes: list[_Lane] = []
  for k in key_list:
    k_scene, k_run = jax.random.split(k)
    scene = sample_scene(k_scene, scene_config or SceneConfig(), library, shelf)
    state, _ = phys.settle(phys.init_state(scene, library, shelf), cfg.settle_time)
    start = state.scene(0)
    gt = ground_truth(start, grid, library, shelf)
    step_keys = jax.vmap(jax.random.split)(jax.random.split(k_run, steps))  # (steps, 2): (k_push, k_grasp)
    data = np.asarray(jax.random.key_data(step_keys))
    lanes.append(_Lane(state, start, start, gt, gt, np.zeros(pool.num_views, bool), np.zeros(start.valid.shape, bool),
                       data[:, 0], data[:, 1]))
  capacities = {ln.start.capacity for ln in lanes}
  if len(capacities) != 1:  # pragma: no cover - one scene_config gives one capacity
    raise ValueError(f"all scenes must have the same slot capacity, got {sorted(capacities)}")
  compiles0 = trace_count()

  def host_beliefs(tree) -> list[Belief]:
    h = D.unshard(tree, n)
    return [_row(h, b) for b in range(n)]

  def observe(beliefs, do: np.ndarray, views: Sequence[int]):
    scenes = _stack([ln.scene for ln in lanes])
    pose = np.stack([poses[v] for v in views])
    return stages["observe"](beliefs, place(scenes), place(pose), place(do), pp_r)

  # ---- the initial observation of every scene (one batched call)
  beliefs = place(_stack([uniform_prior(grid, n_classes)] * n))
  t = time.perf_counter()
  beliefs = observe(beliefs, np.ones(n, bool), [cfg.initial_view] * n)
  jax.block_until_ready(beliefs)
  t_obs = time.perf_counter() - t
  buffers = place(_stack([GraspBuffer.empty(cfg.grasp_capacity)] * n))
  for ln, b in zip(lanes, host_beliefs(beliefs)):
    ln.visited[cfg.initial_view] = True
    ln.belief_start = b
    _log_step(ln, b, n_classes, shelf, 0, "view", cfg.initial_view, cfg.initial_view, to=t_obs)

  bar = None
  if progress:
    from tqdm import tqdm  # pylint: disable=import-outside-toplevel

    bar = tqdm(total=steps, desc=f"{policy} × {n} episodes", unit="step")
  for step in range(1, steps + 1):
    forced = np.array([ln.forced is not None for ln in lanes])
    allowed = np.array([(first_manip <= step < last_manip) and not (cfg.stop_after_drop and ln.dropped)
                        and ln.forced is None for ln in lanes])
    deciding = ~forced
    t0 = time.perf_counter()
    tc = td = 0.0
    dec = cands = None
    if deciding.any():
      k_push = np.stack([ln.push_keys[step - 1] for ln in lanes])
      k_grasp = np.stack([ln.grasp_keys[step - 1] for ln in lanes])
      buffers, cands = stages["candidates"](beliefs, buffers, place(k_push), place(k_grasp), place(deciding), fpp_r,
                                            qp_r)
      jax.block_until_ready(cands)
      t1 = time.perf_counter()
      visited = np.stack([ln.visited for ln in lanes])
      d = stages["decide"](beliefs, cands, place(visited), place(allowed), pool_r, pp_r)
      dec = D.unshard(d, n)
      t2 = time.perf_counter()
      tc, td = t1 - t0, t2 - t1
    # what every scene does this step: VIEW (forced or decided), PUSH or GRASP
    skill = np.where(forced, VIEW, dec.skill if dec is not None else VIEW)
    view = np.array([ln.forced if ln.forced is not None else int(dec.index[b]) for b, ln in enumerate(lanes)])
    obs = skill == VIEW
    t_view = 0.0
    if obs.any():
      t = time.perf_counter()
      beliefs = observe(beliefs, obs, np.where(obs, view, 0))
      jax.block_until_ready(beliefs)
      t_view = time.perf_counter() - t
    # manipulations: each scene's own C MuJoCo call, then one batched σ_p / σ_g update
    manip = ~obs
    mode = np.full(n, _NONE, np.int32)
    outcome: dict[int, tuple] = {}
    if manip.any():
      pc = D.unshard((cands.pushes.start_xy, cands.pushes.end_xy, cands.pushes.height), n)
      gc = D.unshard((cands.grasps.pos, cands.grasps.rot, cands.grasps.width), n)
      for b in np.flatnonzero(manip):
        ln, i = lanes[b], int(dec.index[b])
        t = time.perf_counter()
        if skill[b] == PUSH:
          res = sk.execute_push(ln.state, pc[0][b, i], pc[1][b, i], float(pc[2][b, i]), cfg.skill, warn=False)
          success = bool(res.success[0])
          mode[b] = PUSH
          cdc = float(dec.push.cdc[b, i])
        else:
          pose = GraspPose(jnp.asarray(gc[0][b, i]), jnp.asarray(gc[1][b, i]), jnp.asarray(gc[2][b, i]),
                           jnp.asarray(False))
          res = sk.execute_grasp(ln.state, pose_to_sim_grasp(pose), cfg.skill, warn=False)
          success = bool(res.success[0])
          if success:
            ln.grasped[int(res.held[0])] = True
            mode[b] = GRASP
          cdc = float(dec.grasp.cdc[b, i])
        ln.state = res.state
        ln.scene = ln.state.scene(0)
        outcome[b] = (success, int(np.asarray(res.moved[0]).sum()), cdc, time.perf_counter() - t)
      if (mode != _NONE).any():
        index = np.where(manip, dec.index, 0).astype(np.int32)
        beliefs = stages["manipulated"](beliefs, cands, place(index), place(mode), pp_r)
      for b in np.flatnonzero(manip):
        ln = lanes[b]
        ln.gt = ground_truth(ln.scene, grid, library, shelf)
        ln.visited[:] = False
        ln.forced = int(dec.next_view[b])
    # ---- bookkeeping and the step records, per scene
    for b, (ln, belief) in enumerate(zip(lanes, host_beliefs(beliefs))):
      if forced[b]:
        ln.visited[view[b]] = True
        ln.forced = None
        _log_step(ln, belief, n_classes, shelf, step, "view", view[b], view[b], to=t_view)
        continue
      s = int(skill[b])
      best_p = float(np.max(dec.push_utility[b])) if dec.push_utility.shape[1] else -np.inf
      best_g = float(np.max(dec.grasp_utility[b])) if dec.grasp_utility.shape[1] else -np.inf
      if s == VIEW:
        ln.visited[view[b]] = True
        success, moved, cdc, te, to = True, 0, 0.0, 0.0, t_view
      else:
        success, moved, cdc, te = outcome[b]
        to = 0.0
      _log_step(ln, belief, n_classes, shelf, step, SKILLS[s], dec.index[b], dec.next_view[b], dec.value[b],
                dec.view_utility[b], best_p, best_g, cdc, success, allowed[b], tc, td, te, to, moved)
    if bar is not None:
      bar.update(1)
      bar.set_postfix(occ=f"{np.mean([ln.log[-1].occupancy_miou for ln in lanes]):.3f}",
                      sem=f"{np.mean([ln.log[-1].semantic_miou for ln in lanes]):.3f}")
  if bar is not None:
    bar.close()
  compiles = trace_count() - compiles0
  final = host_beliefs(beliefs)
  as_jax = functools.partial(jax.tree.map, jnp.asarray)
  return [EpisodeResult(policy, ln.log, ln.start, ln.scene, as_jax(ln.belief_start), as_jax(final[b]), ln.gt_start,
                        ln.gt, compiles) for b, ln in enumerate(lanes)]
