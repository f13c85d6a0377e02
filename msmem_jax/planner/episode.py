r"""Closed-loop MS-MEM episodes: sample a shelf, observe, decide, act in C MuJoCo, repeat.

`run_episode(key, scene_config, policy, steps)` runs one episode on the CPU path:

1. `sim.sample_scene` + `sim.settle` (C MuJoCo) give the world; the robot starts with the prior belief and
   one observation from ``initial_view``.
2. Every step: push candidates (UPS, or MEM's random frontier sampler) with swept volumes; grasp candidates
   (`ugs.ugs_step`: FPP → geometric proposer → FE-UMGF → executability → swept volumes); one jitted
   `mmas.decide` over views, pushes and grasps.
3. A view is rendered (`sim.render`, ray-cast depth + classes) and fused by σ_o. A push or grasp is executed
   in the simulator; the belief becomes the predictor's σ_p / σ_g prediction (MEM; a grasp the simulator
   reports as failed leaves the belief unchanged — the robot feels an empty gripper), visited views are
   cleared, and the next step is forced to observe the manipulation's best view v* (MEM).
4. Manipulations are allowed only inside ``manipulation_steps`` (MEM: 3 ≤ t < 39) and never after a drop.

Logged per step (`StepLog`): the action, its scores, occupancy IoU (2-class mIoU and occupied-only; voxels
the belief has not resolved, E[occupancy] = 0.5, count as occupied, so only space seen free is free),
semantic mIoU, objects moved by the action, Σ planar displacement of the objects that are still in the shelf and were not grasped
(MEM's "position difference", metres), drops, and timings.

Policies (`POLICIES`): ``ms-mem`` (views + pushes + grasps, DOIG), ``no-cdc`` (the same with OIG),
``push-only`` (views + pushes with OIG: vanilla MEM, as in MS-MEM §IV-A) and ``grasp-only`` (views +
grasps, DOIG). The VPP branch is active for all of them (§IV-A).

The predictors here are the **geometric** ones (`predictors.GeometricPredictor`); a learned CNABU is
another `Predictor` passed as ``config.predictor`` (static) with its weights as
``run_episode(..., predictor_params=...)`` (traced), and a learned grasp proposer likewise
``config.proposer`` with ``proposer_params`` (`msmem_jax.models.seam`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax.belief import Belief, ObservationParams, estimated_class, expected_occupancy, uniform_prior
from msmem_jax.geometry.camera import Intrinsics, ViewPool
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.grasp.fusion import GraspBuffer
from msmem_jax.grasp.representation import GraspPose, pose_to_sim_grasp
from msmem_jax.planner.mmas import (PUSH, SKILLS, VIEW, Candidates, DecideParams, Decision, decide_jit,
                                    trace_count)
from msmem_jax.grasp.proposer import ProposerConfig
from msmem_jax.info_gain import DOIGParams
from msmem_jax.planner.predictors import GeometricPredictor, GeometricPredictorConfig, Predictor
from msmem_jax.planner.ugs import GraspCandidates, UGSConfig, ugs_step_jit
from msmem_jax.push.candidates import PushCandidates
from msmem_jax.push.frontier import FrontierConfig, random_frontier_pushes_jit
from msmem_jax.push.swept import push_swept_volumes_for_jit
from msmem_jax.push.ups import UPSConfig, ups_pushes_jit
from msmem_jax.sim import physics as phys
from msmem_jax.sim import skills as sk
from msmem_jax.sim.groundtruth import ground_truth
from msmem_jax.sim.library import default_library
from msmem_jax.sim.metrics import dropped_objects, object_displacement, occupancy_iou, semantic_iou
from msmem_jax.sim.render import render
from msmem_jax.sim.scene import SceneConfig, sample_scene
from msmem_jax.sim.types import Scene, ShelfSpec

__all__ = ["POLICIES", "EpisodeConfig", "EpisodeResult", "Policy", "StepLog", "run_episode"]


@dataclasses.dataclass(frozen=True)
class Policy:
  """Which skills a policy has and how manipulations are scored."""

  name: str
  push: bool
  grasp: bool
  cdc: bool


POLICIES: dict[str, Policy] = {
    "ms-mem": Policy("ms-mem", push=True, grasp=True, cdc=True),
    "no-cdc": Policy("no-cdc", push=True, grasp=True, cdc=False),
    "push-only": Policy("push-only", push=True, grasp=False, cdc=False),
    "grasp-only": Policy("grasp-only", push=False, grasp=True, cdc=True),
}


#: Evidence weights of the geometric σ_o for the simulator's noise-free ray-cast camera: one return makes a
#: voxel E[occupancy] = 11/12 (two: 0.955, opaque for IG), one pass-through E = 1/6, one labelled return a
#: top-down cell's K/S = 15/55 < τ_u (certain for Eq. 5). The core's defaults (all 1) suit a noisy sensor.
EPISODE_OBSERVATION = ObservationParams(w_occupied=10.0, w_free=4.0, w_semantic=40.0)
EPISODE_PREDICTOR = GeometricPredictor(GeometricPredictorConfig(observation=EPISODE_OBSERVATION))
#: UPS for the episode: a cell seen once is certain (floor 0.3 > 15/55), and every POI is served by its best
#: *occluded* corridor, so UPS always proposes the push that would open it and DOIG vs VPP decides.
EPISODE_UPS = UPSConfig(uncertainty_floor=0.3, occluded_corridors_only=True)
#: UGS for the episode: pads on faces no camera has seen yet are the rule in a packed shelf, so the
#: uncertainty evidence of the geometric proposer is lowered (s_u = 1).
EPISODE_UGS = UGSConfig(proposer=ProposerConfig(uncertainty_scale=1.0))
#: MMAS for the episode: the geometric σ_p/σ_g make a disturbed object *uncertain* (nobody knows where it goes),
#: so Eq. 5's certainty is read in the belief before the action (``certain_in="before"``); as printed
#: ("after") the term would never see them.
EPISODE_DECIDE = DecideParams(doig=DOIGParams(certain_in="before"))


#: A sparse scene for the ``tiny`` preset (≤ 8 objects, 10–20 % fill).
TINY_SCENE = SceneConfig(capacity=8, fill_range=(0.10, 0.20))


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
  """Everything an episode needs besides the scene key and the policy (hashable).

  Attributes:
    grid: the belief's `GridSpec` (``small``: 1 cm, for CPU; ``paper``: 5 mm).
    intrinsics: the camera (MEM's 640×480, fx = fy = 432.97).
    ig_stride: pixel stride of the IG rays of the 300-view pool (MEM: 8; 16 on CPU).
    obs_stride: pixel stride of the rendered observations.
    fpp_stride: pixel stride of the rays FPP uses to find the front surface.
    initial_view: the first view observed (default: the centre of the middle block of the pool).
    manipulation_steps: (first, last) step (last exclusive; None: ``steps − 1``) in which manipulations
      are allowed (MEM: 3 ≤ t < 39).
    push_sampler: ``"ups"`` (uncertainty-informed, 2506.02286) or ``"random"`` (MEM's frontier sampler).
    ups, frontier: their configs.
    grasp_capacity: fused-buffer capacity = number of grasp candidates.
    ugs: `UGSConfig`.
    decide: `DecideParams` (its skill switches and ``use_cdc`` are set from the policy).
    predictor: σ_o/σ_p/σ_g (`GeometricPredictor` by default); its weights, if any, are
      ``run_episode``'s ``predictor_params``.
    proposer: the UGS grasp proposer (`ugs.ugs_step`'s ``proposer``; None: the geometric one); its weights,
      if any, are ``run_episode``'s ``proposer_params``.
    skill: the simulator's `SkillConfig`.
    settle_time: seconds the sampled scene settles before the episode.
    stop_after_drop: no manipulation after an object left the shelf (MEM).
  """

  grid: GridSpec = GridSpec.preset("small")
  intrinsics: Intrinsics = Intrinsics.mem()
  ig_stride: int = 16
  obs_stride: int = 4
  fpp_stride: int = 32
  initial_view: int = 245
  manipulation_steps: tuple[int, int | None] = (3, None)
  push_sampler: str = "ups"
  ups: UPSConfig = EPISODE_UPS
  frontier: FrontierConfig = FrontierConfig()
  grasp_capacity: int = 16
  ugs: UGSConfig = EPISODE_UGS
  decide: DecideParams = EPISODE_DECIDE
  predictor: Predictor = EPISODE_PREDICTOR
  proposer: Callable | None = None
  skill: sk.SkillConfig = sk.SkillConfig()
  settle_time: float = 0.6
  stop_after_drop: bool = True

  def __post_init__(self):
    if self.push_sampler not in ("ups", "random"):
      raise ValueError(f"EpisodeConfig.push_sampler must be 'ups' or 'random', got {self.push_sampler!r}")
    for name in ("ig_stride", "obs_stride", "fpp_stride", "grasp_capacity"):
      v = getattr(self, name)
      if isinstance(v, bool) or int(v) != v or v < 1:
        raise ValueError(f"EpisodeConfig.{name} must be a positive integer, got {v!r}")
    if not isinstance(self.grid, GridSpec):
      raise ValueError(f"EpisodeConfig.grid must be a GridSpec, got {type(self.grid).__name__}")

  @classmethod
  def preset(cls, name: str, **kw) -> "EpisodeConfig":
    """``small`` (CPU: 1 cm grid, IG stride 16, MEM's candidate screening), ``paper`` (5 mm grid, MEM's
    80×60 IG rays, ≥ 80 pushes, 100 grasps, full scoring) or ``tiny`` (2 cm grid, 16×12 IG rays, a handful
    of candidates, manipulations from step 1: seconds-scale episodes for tests and CI; pair it with
    `TINY_SCENE`)."""
    if name == "tiny":
      small = GridSpec.preset("small")
      base = dict(grid=GridSpec.from_bounds(small.lower, small.upper, 2 * small.voxel_size), ig_stride=40,
                  obs_stride=8, fpp_stride=40, grasp_capacity=4, manipulation_steps=(1, None),
                  ups=dataclasses.replace(EPISODE_UPS, n_poi=2, samples_per_poi=2),
                  ugs=dataclasses.replace(EPISODE_UGS, fpp_points=256, proposer=dataclasses.replace(
                      EPISODE_UGS.proposer, capacity=8, num_contacts=32, num_partners=128)),
                  decide=dataclasses.replace(EPISODE_DECIDE, batch_size=4), settle_time=0.2)
    elif name == "small":
      base = dict(grid=GridSpec.preset("small"), ig_stride=16, obs_stride=4, fpp_stride=32, grasp_capacity=16,
                  decide=dataclasses.replace(EPISODE_DECIDE, screen_every=5, batch_size=1))
    elif name == "paper":
      base = dict(grid=GridSpec.preset("paper"), ig_stride=8, obs_stride=2, fpp_stride=16, grasp_capacity=100,
                  ups=dataclasses.replace(EPISODE_UPS, n_poi=16, samples_per_poi=5),
                  decide=dataclasses.replace(EPISODE_DECIDE, batch_size=16), ugs=dataclasses.replace(EPISODE_UGS, fpp_points=10_000))
    else:
      raise ValueError(f"unknown episode preset {name!r}; expected 'tiny', 'small' or 'paper'")
    base.update(kw)
    return cls(**base)


class StepLog(NamedTuple):
  """One step of an episode (plain Python values, JSON-ready through ``._asdict()``)."""

  step: int
  action: str
  index: int
  next_view: int
  value: float
  view_utility: float
  best_push: float
  best_grasp: float
  cdc: float
  success: bool
  moved: int
  occupancy_miou: float
  occupancy_iou_occupied: float
  semantic_miou: float
  displacement: float
  drops: int
  removed: int
  manipulation_allowed: bool
  t_candidates: float
  t_decide: float
  t_execute: float
  t_observe: float


@dataclasses.dataclass
class EpisodeResult:
  """An episode's log and its start and end states.

  Attributes:
    policy: the policy name; steps: the `StepLog` list (``steps[0]`` is the initial observation, step 0).
    scene_start, scene_end: the settled start scene and the final one (`Scene`).
    belief_start: the belief after the initial observation; belief: the final belief.
    ground_truth_start, ground_truth: `sim.groundtruth.GroundTruth` of the start and end scenes.
    compiles: how often `decide` was traced during the episode (1 after a warm-up on the same shapes: 0).
  """

  policy: str
  steps: list[StepLog]
  scene_start: Scene
  scene_end: Scene
  belief_start: Belief
  belief: Belief
  ground_truth_start: object
  ground_truth: object
  compiles: int

  def metric(self, name: str) -> np.ndarray:
    """``(steps + 1,)`` one logged field over the episode."""
    return np.asarray([getattr(s, name) for s in self.steps])

  @property
  def final(self) -> StepLog:
    return self.steps[-1]


class _Observer:
  """Renders and fuses one view (σ_o); jitted once per configuration."""

  def __init__(self, config: EpisodeConfig, library, shelf):
    self.cfg, self.library, self.shelf = config, library, shelf
    cfg = config
    pred = cfg.predictor

    def fuse(belief, depth, labels, pose, params):
      return pred.observe(params, belief, depth, labels, cfg.intrinsics, pose, cfg.grid, stride=cfg.obs_stride)

    self._fuse = jax.jit(fuse)

  def __call__(self, belief: Belief, scene: Scene, pose, params=None) -> Belief:
    """The belief after rendering ``scene`` from ``pose``; ``params``: the predictor's parameters."""
    depth, labels = render(scene, self.cfg.intrinsics, pose, self.library, self.shelf, stride=self.cfg.obs_stride)
    return self._fuse(belief, depth, labels, jnp.asarray(pose, jnp.float32), params)


def _metrics(belief: Belief, gt, n_classes: int):
  # unknown voxels (E = 0.5, e.g. object interiors and unseen space) count as occupied: the map claims free
  # only what it has seen free
  occ = occupancy_iou(expected_occupancy(belief) >= 0.5, gt.occupancy)
  sem = semantic_iou(estimated_class(belief), gt.class_map, n_classes)
  return float(occ.miou), float(occ.occupied), float(sem.miou)


def _push_candidates(belief, key, cfg: EpisodeConfig, shelf: ShelfSpec) -> PushCandidates:
  if cfg.push_sampler == "ups":
    return ups_pushes_jit(belief, cfg.grid, key, cfg.ups, shelf)
  return random_frontier_pushes_jit(belief, cfg.grid, key, cfg.frontier, shelf)


def _push_capacity(cfg: EpisodeConfig) -> int:
  return cfg.ups.capacity if cfg.push_sampler == "ups" else cfg.frontier.n_points


def _check_run(policy, steps, config, scene_config) -> tuple[Policy, int, EpisodeConfig]:
  """Validated ``(policy, steps, config)`` of an episode run (``config`` None → ``EpisodeConfig()``)."""
  if policy not in POLICIES:
    raise ValueError(f"unknown policy {policy!r}; expected one of {sorted(POLICIES)}")
  if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
    raise ValueError(f"steps must be a positive integer, got {steps!r}")
  cfg = EpisodeConfig() if config is None else config
  if not isinstance(cfg, EpisodeConfig):
    raise ValueError(f"config must be an EpisodeConfig, got {type(cfg).__name__}")
  if scene_config is not None and not isinstance(scene_config, SceneConfig):
    raise ValueError(f"scene_config must be a SceneConfig or None, got {type(scene_config).__name__}")
  return POLICIES[policy], int(steps), cfg


def _step_candidates(belief: Belief, buffer: GraspBuffer, k_push, k_grasp, cfg: EpisodeConfig, pol: Policy,
                     shelf: ShelfSpec, fpp_pool: ViewPool, proposer_params=None) -> tuple[GraspBuffer, Candidates]:
  """One step's candidates: UPS/random pushes with swept volumes and UGS grasps (empty sets for the skills
  the policy lacks; ``cfg.proposer`` with ``proposer_params``), and the fused grasp buffer."""
  grid = cfg.grid
  if pol.push:
    pushes = _push_candidates(belief, k_push, cfg, shelf)
    push_swept = push_swept_volumes_for_jit(pushes, grid, shelf, None, cfg.skill)
  else:
    pushes = PushCandidates.empty(_push_capacity(cfg))
    push_swept = jnp.zeros((pushes.capacity,) + grid.shape, bool)
  if pol.grasp:
    buffer, grasps = ugs_step_jit(buffer, belief, fpp_pool, grid, k_grasp, cfg.ugs, shelf, proposer=cfg.proposer,
                                  proposer_params=proposer_params)
  else:
    grasps = GraspCandidates.empty(cfg.grasp_capacity, grid)
  return buffer, Candidates(pushes, push_swept, grasps)


def _step_record(belief: Belief, gt, n_classes: int, shelf: ShelfSpec, start: Scene, scene_now: Scene, grasped,
                 step, action, index, next_view, value=0.0, view_u=0.0, best_p=-np.inf, best_g=-np.inf, cdc=0.0,
                 success=True, allowed=False, tc=0.0, td=0.0, te=0.0, to=0.0, moved=0) -> StepLog:
  """A step's `StepLog`: the action's fields plus the metrics of ``belief`` against ``gt`` and the drops and
  displacement of ``scene_now`` since ``start`` (``grasped``: objects removed by grasps, excluded from both)."""
  occ_miou, occ_occ, sem_miou = _metrics(belief, gt, n_classes)
  drops = np.asarray(dropped_objects(scene_now, shelf, start)) & ~grasped
  still = np.asarray(scene_now.valid) & ~grasped
  disp = float(object_displacement(start, scene_now, still))
  return StepLog(step, action, int(index), int(next_view), float(value), float(view_u), float(best_p),
                 float(best_g), float(cdc), bool(success), int(moved), occ_miou, occ_occ, sem_miou, disp,
                 int(drops.sum()), int(grasped.sum()), bool(allowed), tc, td, te, to)


def _pools_and_window(cfg: EpisodeConfig, steps: int):
  """The IG and FPP view pools of ``cfg`` and its manipulation window ``(first, last)`` for ``steps``."""
  pool = ViewPool.default(stride=cfg.ig_stride, intrinsics=cfg.intrinsics)
  fpp_pool = ViewPool.create(pool.poses, cfg.intrinsics, cfg.fpp_stride)
  if not 0 <= cfg.initial_view < pool.num_views:
    raise ValueError(f"initial_view must be in [0, {pool.num_views}), got {cfg.initial_view}")
  first, last = cfg.manipulation_steps
  return pool, fpp_pool, (first, steps - 1 if last is None else last)


def run_episode(key, scene_config: SceneConfig | None = None, policy: str = "ms-mem", steps: int = 40,
                config: EpisodeConfig | None = None, progress: bool = False, scene: Scene | None = None,
                callback: Callable[[StepLog], None] | None = None, predictor_params=None,
                proposer_params=None) -> EpisodeResult:
  """Run one closed-loop episode (see the module docstring).

  Args:
    key: PRNG key; the scene (unless ``scene`` is given) and every sampler derive from it, so the same
      key gives the same episode.
    scene_config: `SceneConfig` of the sampled scene (default ``SceneConfig()``).
    policy: a name in `POLICIES`.
    steps: number of actions after the initial observation (MEM: 40).
    config: `EpisodeConfig` (default ``EpisodeConfig()``, the small CPU preset).
    progress: show a tqdm progress bar.
    scene: use this (unsettled) scene instead of sampling one.
    callback: called with every `StepLog` as it is produced.
    predictor_params: the parameters of ``config.predictor`` (any pytree, traced: new weights do not
      recompile); None for the `GeometricPredictor`.
    proposer_params: the parameters of ``config.proposer``; None for the geometric proposer.

  Returns:
    An `EpisodeResult`.

  Raises:
    ValueError: unknown policy, ``steps < 1``, bad configs.
  """
  pol, steps, cfg = _check_run(policy, steps, config, scene_config)
  library = default_library()
  shelf = ShelfSpec()
  grid = cfg.grid
  params = dataclasses.replace(cfg.decide, allow_push=pol.push, allow_grasp=pol.grasp, use_cdc=pol.cdc)
  pool, fpp_pool, (first_manip, last_manip) = _pools_and_window(cfg, steps)

  k_scene, k_run = jax.random.split(jax.random.key(key) if isinstance(key, int) else key)
  if scene is None:
    scene = sample_scene(k_scene, scene_config or SceneConfig(), library, shelf)
  state, _ = phys.settle(phys.init_state(scene, library, shelf), cfg.settle_time)
  start_scene = state.scene(0)
  n_classes = library.n_classes
  observe = _Observer(cfg, library, shelf)

  gt = ground_truth(start_scene, grid, library, shelf)
  gt_start = gt
  belief = uniform_prior(grid, n_classes)
  t = time.perf_counter()
  belief = observe(belief, start_scene, pool.poses[cfg.initial_view], predictor_params)
  t_obs = time.perf_counter() - t
  belief_start = belief
  visited = np.zeros(pool.num_views, bool)
  visited[cfg.initial_view] = True
  buffer = GraspBuffer.empty(cfg.grasp_capacity)
  grasped = np.zeros(start_scene.valid.shape, bool)
  forced_view: int | None = None
  dropped = False
  compiles0 = trace_count()

  def log_step(scene_now, *fields, **kw):
    nonlocal dropped
    rec = _step_record(belief, gt, n_classes, shelf, start_scene, scene_now, grasped, *fields, **kw)
    dropped = dropped or rec.drops > 0
    log.append(rec)
    if callback is not None:
      callback(rec)
    return rec

  log: list[StepLog] = []
  log_step(start_scene, 0, "view", cfg.initial_view, cfg.initial_view, to=t_obs)
  scene_now = start_scene
  keys = jax.random.split(k_run, steps)
  bar = None
  if progress:
    from tqdm import tqdm

    bar = tqdm(total=steps, desc=f"{policy} episode", unit="step")
  for step in range(1, steps + 1):
    k_push, k_grasp = jax.random.split(keys[step - 1])
    allowed = (first_manip <= step < last_manip) and not (cfg.stop_after_drop and dropped) and forced_view is None
    t0 = time.perf_counter()
    if forced_view is not None:
      pose = pool.poses[forced_view]
      belief = observe(belief, scene_now, pose, predictor_params)
      visited[forced_view] = True
      t1 = time.perf_counter()
      log_step(scene_now, step, "view", forced_view, forced_view, to=t1 - t0)
      forced_view = None
      if bar is not None:
        bar.update(1)
        bar.set_postfix(occ=f"{log[-1].occupancy_miou:.3f}", sem=f"{log[-1].semantic_miou:.3f}", act="view")
      continue
    buffer, cands = _step_candidates(belief, buffer, k_push, k_grasp, cfg, pol, shelf, fpp_pool, proposer_params)
    pushes, push_swept, grasps = cands.pushes, cands.push_swept, cands.grasps
    jax.block_until_ready(cands)
    t1 = time.perf_counter()
    d: Decision = decide_jit(belief, cands, pool, grid, cfg.predictor, params, jnp.asarray(visited),
                             jnp.asarray(allowed), predictor_params=predictor_params)
    skill = int(d.skill)
    t2 = time.perf_counter()
    success, moved = True, 0
    if skill == VIEW:
      view = int(d.index)
      belief = observe(belief, scene_now, pool.poses[view], predictor_params)
      visited[view] = True
      t3 = time.perf_counter()
      cdc, t_exec, t_obs = 0.0, 0.0, t3 - t2
    else:
      i = int(d.index)
      if skill == PUSH:
        res = sk.execute_push(state, np.asarray(pushes.start_xy[i]), np.asarray(pushes.end_xy[i]),
                              float(pushes.height[i]), cfg.skill, warn=False)
        success = bool(res.success[0])
        belief = cfg.predictor.push(predictor_params, belief, pushes.start_xy[i], pushes.end_xy[i], push_swept[i],
                                    grid)
        cdc = float(d.push.cdc[i])
      else:
        pose = GraspPose(grasps.pos[i], grasps.rot[i], grasps.width[i], jnp.asarray(False))
        res = sk.execute_grasp(state, pose_to_sim_grasp(pose), cfg.skill, warn=False)
        success = bool(res.success[0])
        if success:
          grasped[int(res.held[0])] = True
          belief = cfg.predictor.grasp(predictor_params, belief, grasps.center_xy[i], grasps.swept[i], grid)
        cdc = float(d.grasp.cdc[i])
      state = res.state
      moved = int(np.asarray(res.moved[0]).sum())
      scene_now = state.scene(0)
      t3 = time.perf_counter()
      gt = ground_truth(scene_now, grid, library, shelf)
      visited[:] = False
      forced_view = int(d.next_view)
      t_exec, t_obs = t3 - t2, 0.0
    log_step(scene_now, step, SKILLS[skill], int(d.index), int(d.next_view), float(d.value), float(d.view_utility),
             float(jnp.max(d.push_utility)) if pushes.capacity else -np.inf,
             float(jnp.max(d.grasp_utility)) if grasps.capacity else -np.inf, cdc, success, allowed, t1 - t0,
             t2 - t1, t_exec, t_obs, moved)
    if bar is not None:
      bar.update(1)
      bar.set_postfix(occ=f"{log[-1].occupancy_miou:.3f}", sem=f"{log[-1].semantic_miou:.3f}", act=SKILLS[skill])
  if bar is not None:
    bar.close()
  return EpisodeResult(policy, log, start_scene, scene_now, belief_start, belief, gt_start, gt,
                       trace_count() - compiles0)

