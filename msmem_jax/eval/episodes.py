r"""Closed-loop MS-MEM episodes: the simulator is the world and `planner.agent` is the robot's mind.

`run_episodes(keys, scene_config, policy, steps, config, mesh)` runs one episode per key, all B of them in
lockstep. `run_episode(key, ...)` is the B = 1 case of the same loop. An episode goes like this:

1. `sim.sample_scene` and `sim.settle` (C MuJoCo) give the world. The agent starts from the prior belief and
   observes ``initial_view``.
2. Every step, the agent proposes push candidates (UPS, or MEM's random frontier sampler) with swept volumes
   and grasp candidates (`ugs.ugs_step`), and chooses one action by the MMAS `decide` over views, pushes and
   grasps (`agent.propose`, `agent.choose`).
3. The world executes it. A view is rendered (`sim.render`: ray-cast depth and classes) and σ_o fuses it. A
   push or grasp is executed by the C MuJoCo skills. The belief then becomes σ_p's or σ_g's prediction; a
   grasp the simulator reports as failed leaves the belief unchanged, because the robot feels an empty
   gripper. The visited views are cleared, and the next step observes the manipulation's best view v*
   (MEM). All of this is `agent.update`.
4. Manipulations are allowed only inside ``manipulation_steps`` (MEM: 3 ≤ t < 39), and never after a drop.

Where the work runs:

- **Host, per scene, on threads** (``host_threads``, default the CPU count; C MuJoCo releases the GIL): scene
  sampling and settling, and each scene's push or grasp execution. Every scene keeps its own MuJoCo model and
  data, so the results do not depend on the thread count.
- **Ground truth** (jitted, per changed scene) and the **step metrics** (occupancy and semantic IoU, drops,
  displacement: one jitted call for the whole batch, on the belief where it lies).
- **Device, batched**: the agent's stages and the rendering. Each is one `distributed.sharded_vmap` call over
  the scene axis, padded to a multiple of the mesh size.
- A stage that no scene needs in a step is skipped: no candidates when every scene observes a pending
  follow-up view, and no σ_o or σ_p/σ_g branch that no scene takes. So each stage compiles once per
  configuration and mesh (`decide` once per episode configuration). Nothing is communicated between
  devices: scene ``i``'s values do not depend on the device count.

Logged per step (`StepLog`):

- the action and its scores, and the executed push segment or grasp pose (for the figures);
- occupancy IoU: the 2-class mIoU, and the IoU of occupied voxels only. Voxels the belief has not resolved
  (E[occupancy] = 0.5) count as occupied, so only space seen free is free;
- semantic mIoU, and the objects moved by the action;
- Σ planar displacement of the objects still in the shelf that were not grasped (MEM's "position
  difference", metres), and drops;
- timings of the batched stages (shared by the scenes that took part) and of each scene's simulator call.

The predictors of an `EpisodeConfig` are the **geometric** ones (`predictors.GeometricPredictor`) unless
``config.predictor`` is another `Predictor`; its weights are passed as ``predictor_params`` (traced: new
weights do not recompile; a learned predictor without them is a ValueError).
``eval.predictors.with_predictor(config, "learned")`` returns the configuration with the learned σ_o of the
checkpoint shipped for its grid, and the weights; ``msmem run`` and Table I use it by default where one ships
(``--predictor geometric`` keeps the rule-based baseline).
A learned grasp proposer is passed the same way, as ``config.proposer`` and ``proposer_params``
(`msmem_jax.models.seam`).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from msmem_jax import distributed as D
from msmem_jax.belief import Belief, ObservationParams, estimated_class, expected_occupancy
from msmem_jax.eval.metrics import dropped_objects, object_displacement, occupancy_iou, semantic_iou
from msmem_jax.geometry.camera import Intrinsics, ViewPool
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.grasp.proposer import ProposerConfig
from msmem_jax.info_gain import DOIGParams
from msmem_jax.models.seam import NNXPredictor
from msmem_jax.planner import agent as A
from msmem_jax.planner.mmas import GRASP, PUSH, SKILLS, VIEW, DecideParams, trace_count
from msmem_jax.planner.predictors import GeometricPredictor, GeometricPredictorConfig, Predictor
from msmem_jax.planner.ugs import UGSConfig
from msmem_jax.push.frontier import FrontierConfig
from msmem_jax.push.ups import UPSConfig
from msmem_jax.robot.gripper import GripperSpec
from msmem_jax.robot.motion import GraspPose, SkillConfig
from msmem_jax.robot.workspace import ShelfSpec
from msmem_jax.sim import physics as phys
from msmem_jax.sim import skills as sk
from msmem_jax.sim.groundtruth import jitted_ground_truth
from msmem_jax.sim.library import default_library
from msmem_jax.sim.mjcf import ModelConfig
from msmem_jax.sim.render import render
from msmem_jax.sim.scene import SceneConfig, sample_scene
from msmem_jax.sim.types import Scene

logger = logging.getLogger(__name__)

__all__ = ["POLICIES", "EPISODE_DECIDE", "EPISODE_OBSERVATION", "EPISODE_PREDICTOR", "EPISODE_UGS", "EPISODE_UPS",
           "EpisodeConfig", "EpisodeResult", "StepLog", "episode_stages", "run_episode", "run_episodes"]

POLICIES = A.POLICIES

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


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
  """Everything an episode needs besides the scene key and the policy (hashable). Named presets:
  `msmem_jax.configs.get` (``tiny``, ``small``, ``paper``).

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
    predictor: σ_o/σ_p/σ_g (`GeometricPredictor` by default); its weights, if any, are ``predictor_params``.
    proposer: the UGS grasp proposer (None: the geometric one); its weights, if any, are ``proposer_params``.
    shelf, gripper, skill: the robot (`msmem_jax.robot`): one description for the planner and the simulator.
    settle_time: seconds the sampled scene settles before the episode.
    stop_after_drop: no manipulation after an object left the shelf (MEM).
    grasp_geometry: None (UGS on the belief Φ_t) or the `GeometricPredictor` whose rules keep the agent's grasp
      geometry belief (`agent.AgentConfig.grasp_geometry`; `eval.predictors.with_predictor` turns it on with a
      learned σ_o).
    grasp_grid: the grasp geometry belief's `GridSpec` (`agent.AgentConfig.grasp_grid`; None: ``grid``). The
      ``tiny`` preset maps at 2 cm and plans grasps on a 1 cm geometry belief.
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
  shelf: ShelfSpec = ShelfSpec()
  gripper: GripperSpec = GripperSpec()
  skill: SkillConfig = SkillConfig()
  settle_time: float = 0.6
  stop_after_drop: bool = True
  grasp_geometry: GeometricPredictor | None = None
  grasp_grid: GridSpec | None = None

  def __post_init__(self):
    if self.push_sampler not in ("ups", "random"):
      raise ValueError(f"EpisodeConfig.push_sampler must be 'ups' or 'random', got {self.push_sampler!r}")
    for name in ("ig_stride", "obs_stride", "fpp_stride", "grasp_capacity"):
      v = getattr(self, name)
      if isinstance(v, bool) or int(v) != v or v < 1:
        raise ValueError(f"EpisodeConfig.{name} must be a positive integer, got {v!r}")
    if not isinstance(self.grid, GridSpec):
      raise ValueError(f"EpisodeConfig.grid must be a GridSpec, got {type(self.grid).__name__}")

  @property
  def has_own_grasp_grid(self) -> bool:
    """``grasp_grid`` is set and differs from ``grid`` (the grasp geometry belief lives on a grid of its own)."""
    return self.grasp_grid is not None and self.grasp_grid != self.grid

  @property
  def grasp_planning_grid(self) -> GridSpec:
    """The grid UGS plans grasps on (and a grasp proposer's network must be trained for): ``grasp_grid`` where
    the grasp geometry belief is kept on one, else ``grid``."""
    return self.grasp_grid if (self.grasp_grid is not None and self.grasp_geometry is not None) else self.grid

  def agent(self, policy: str, n_classes: int) -> A.AgentConfig:
    """The `agent.AgentConfig` of ``policy`` on this configuration."""
    return A.AgentConfig(POLICIES[policy], self.grid, self.intrinsics, self.obs_stride, self.push_sampler, self.ups,
                         self.frontier, self.grasp_capacity, self.ugs, self.decide, self.predictor, self.proposer,
                         n_classes, self.shelf, self.gripper, self.skill, self.grasp_geometry, self.grasp_grid)

  def pools(self) -> A.Pools:
    """The IG view pool (stride ``ig_stride``) and the FPP pool (same poses, stride ``fpp_stride``)."""
    pool = ViewPool.default(stride=self.ig_stride, intrinsics=self.intrinsics)
    return A.Pools(pool, ViewPool.create(pool.poses, self.intrinsics, self.fpp_stride))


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
  # the executed manipulation's geometry (world frame, metres; None on other steps), for the figures:
  push_start: tuple[float, float] | None = None  # the push segment's start and end (x, y)
  push_end: tuple[float, float] | None = None
  grasp_center: tuple[float, float, float] | None = None  # the grasp-frame origin (midway between the pads)
  grasp_baseline: tuple[float, float, float] | None = None  # unit closing direction, finger to finger
  grasp_width: float | None = None  # the opening before closing
  grasp_affordance: float | None = None  # the executed grasp's fused E[q]
  # wall times of the whole lockstep step (shared by the batch): the world's host work (the skills on threads,
  # ground truth, metrics) and the step from candidates to metrics
  t_world: float = 0.0
  t_step: float = 0.0


@dataclasses.dataclass
class EpisodeResult:
  """An episode's log and its start and end states.

  Attributes:
    policy: the policy name; steps: the `StepLog` list (``steps[0]`` is the initial observation, step 0).
    scene_start, scene_end: the settled start scene and the final one (`Scene`).
    belief_start: the belief after the initial observation; belief: the final belief.
    ground_truth_start, ground_truth: `sim.groundtruth.GroundTruth` of the start and end scenes.
    compiles: how often `decide` was traced during the run (1 after a warm-up on the same shapes: 0).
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


# ----------------------------------------------------------------------------------------- checks
def _check_run(policy, steps, config, scene_config) -> tuple[int, EpisodeConfig]:
  """Validated ``(steps, config)`` of a run (``config`` None → ``EpisodeConfig()``)."""
  if policy not in POLICIES:
    raise ValueError(f"unknown policy {policy!r}; expected one of {sorted(POLICIES)}")
  if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
    raise ValueError(f"steps must be a positive integer, got {steps!r}")
  cfg = EpisodeConfig() if config is None else config
  if not isinstance(cfg, EpisodeConfig):
    raise ValueError(f"config must be an EpisodeConfig, got {type(cfg).__name__}")
  if scene_config is not None and not isinstance(scene_config, SceneConfig):
    raise ValueError(f"scene_config must be a SceneConfig or None, got {type(scene_config).__name__}")
  return int(steps), cfg


def episode_keys(keys) -> list:
  """The episodes' keys as a list of typed PRNG keys (ints → ``jax.random.key``, raw uint32 keys wrapped).

  Raises:
    ValueError: a single key (not a sequence), an empty sequence, or entries that are not keys or ints.
  """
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


def _seeds_text(keys) -> str:
  """The episodes' keys for a log line: the int seed of a key made by ``jax.random.key(seed)`` (key data
  ``[0, seed]``), else the key's data."""
  out = []
  for k in keys:
    data = np.asarray(jax.random.key_data(k)).ravel().tolist()
    out.append(str(data[1]) if len(data) == 2 and data[0] == 0 else str(data))
  return ", ".join(out)


# ----------------------------------------------------------------------------------- the stages
@functools.lru_cache(maxsize=8)
def episode_stages(cfg: EpisodeConfig, policy: str, mesh: Mesh, impl: str, n_classes: int):
  """The batched, sharded programs of one (config, policy, mesh), built (and compiled) once: ``propose``, ``choose``,
  ``update[(observe, manipulate)]`` (`planner.agent` stages vmapped over the scene axis and sharded over ``mesh``;
  ``update`` renders the view from the scene) and ``view_action``. ``impl``: the PRNG key implementation."""
  acfg = cfg.agent(policy, n_classes)
  library = default_library()
  wrap = functools.partial(jax.random.wrap_key_data, impl=impl)

  def propose(state, key, params, pools):
    return A.propose(state, wrap(key), params, acfg, pools)

  def choose(state, cands, allowed, params, pools):
    return A.choose(state, cands, allowed, params, acfg, pools)

  def update(observe, manipulate, state, action, scene, success, params, pools):
    pose = pools.views.poses[jnp.clip(action.view, 0, pools.views.num_views - 1)]
    if observe:  # the world's camera: only scenes whose action is a view use the image
      depth, labels = render(scene, cfg.intrinsics, pose, library, cfg.shelf, stride=cfg.obs_stride)
    else:
      depth, labels = jnp.zeros((1, 1), jnp.float32), jnp.zeros((1, 1), jnp.int32)
    obs = A.Observation(depth, labels, pose, success)
    return A.update(state, action, obs, params, acfg, observe=observe, manipulate=manipulate)

  sv = functools.partial(D.sharded_vmap, mesh=mesh)
  return dict(propose=sv(propose, in_axes=(0, 0, None, None)),
              choose=sv(choose, in_axes=(0, 0, 0, None, None)),
              update={(o, m): sv(functools.partial(update, o, m), in_axes=(0, 0, 0, 0, None, None))
                      for o, m in ((True, False), (False, True), (True, True))},
              view_action=jax.jit(jax.vmap(lambda v: A.view_action(v, acfg, forced=True))))


# ------------------------------------------------------------------------------ host, per scene
@dataclasses.dataclass
class _World:
  """One episode's simulated world and its log."""

  state: object
  start: Scene
  scene: Scene
  gt: object
  gt_start: object
  grasped: np.ndarray
  step_keys: np.ndarray
  dropped: bool = False
  belief_start: Belief | None = None
  log: list = dataclasses.field(default_factory=list)


@functools.lru_cache(maxsize=8)
def _world_programs(grid: GridSpec, shelf: ShelfSpec, n_classes: int):
  """The jitted ground truth of one scene, and the step metrics of the whole batch (one call per step)."""
  truth = jitted_ground_truth(grid, default_library(), shelf)

  def metrics(belief, occupancy, class_map, scene, start, grasped):
    # unknown voxels (E = 0.5, e.g. object interiors and unseen space) count as occupied: the map claims free
    # only what it has seen free
    occ = occupancy_iou(expected_occupancy(belief) >= 0.5, occupancy)
    sem = semantic_iou(estimated_class(belief), class_map, n_classes)
    drops = dropped_objects(scene, shelf, start) & ~grasped
    still = jnp.asarray(scene.valid, bool) & ~grasped
    return occ.miou, occ.occupied, sem.miou, jnp.sum(drops), object_displacement(start, scene, still)

  return truth, jax.jit(jax.vmap(metrics))


def _parallel(fn: Callable, items: Sequence, workers: int) -> list:
  """``[fn(x) for x in items]``, on up to ``workers`` threads (C MuJoCo and XLA release the GIL while they run)."""
  items = list(items)
  if workers <= 1 or len(items) <= 1:
    return [fn(x) for x in items]
  with ThreadPoolExecutor(max_workers=min(workers, len(items))) as pool:
    return list(pool.map(fn, items))


def _log_step(world: _World, metrics: tuple, step, action, index, next_view, value=0.0, view_u=0.0,
              best_p=-np.inf, best_g=-np.inf, cdc=0.0, success=True, allowed=False, tc=0.0, td=0.0, te=0.0, to=0.0,
              moved=0, geometry=None, tw=0.0, ts=0.0) -> StepLog:
  """The step's `StepLog` (the action's fields and ``metrics``: occupancy mIoU, occupied IoU, semantic mIoU,
  drops and the displacement since the start of objects not removed by grasps, from `_world_programs`),
  appended to the world's log. ``geometry``: the executed manipulation's `StepLog` geometry fields
  (`_manipulation_geometry`)."""
  occ_miou, occ_occ, sem_miou, drops, disp = (float(v) for v in metrics)
  rec = StepLog(int(step), action, int(index), int(next_view), float(value), float(view_u), float(best_p),
                float(best_g), float(cdc), bool(success), int(moved), occ_miou, occ_occ, sem_miou, disp,
                int(drops), int(world.grasped.sum()), bool(allowed), tc, td, te, to, **(geometry or {}),
                t_world=tw, t_step=ts)
  world.dropped = world.dropped or rec.drops > 0
  world.log.append(rec)
  return rec


def _manipulation_geometry(skill: int, act, b: int, affordance=None) -> dict:
  """The `StepLog` geometry fields of scene ``b``'s executed push or grasp (``act``: the host action tuple;
  ``affordance``: the step's ``(B, G)`` candidate E[q], for the executed grasp's)."""
  def floats(x):
    return tuple(float(v) for v in np.asarray(x).ravel())

  if skill == PUSH:
    return dict(push_start=floats(act[3][b]), push_end=floats(act[4][b]))
  if skill == GRASP:
    out = dict(grasp_center=floats(act[6][b]), grasp_baseline=floats(np.asarray(act[7][b])[:, 0]),
               grasp_width=float(act[8][b]))
    if affordance is not None and np.shape(affordance)[1] > 0:
      out["grasp_affordance"] = float(affordance[b, int(act[1][b])])
    return out
  return {}


def _row(tree, b: int):
  return jax.tree.map(lambda x: x[b], tree)


def _stack(items):
  return jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]), *items)


def run_episodes(keys: Sequence, scene_config: SceneConfig | None = None, policy: str = "ms-mem", steps: int = 40,
                 config: EpisodeConfig | None = None, mesh: Mesh | None = None, progress: bool = False,
                 predictor_params=None, proposer_params=None, scenes: Sequence[Scene] | None = None,
                 callback: Callable[[int, StepLog], None] | None = None,
                 host_threads: int | None = None) -> list[EpisodeResult]:
  r"""Run one closed-loop episode per key, all in lockstep, the JAX work sharded over ``mesh`` (module docstring).

  Args:
    keys: one PRNG key (typed, or a raw uint32 ``(2,)`` key) or int seed per episode — a sequence, a
      ``(B,)`` typed key array or a ``(B, 2)`` raw key array. Each key fixes its scene and every sampler, so
      the same key gives the same episode, alone or in any batch.
    scene_config: `SceneConfig` of the sampled scenes (default ``SceneConfig()``; one capacity for all).
    policy: a name in `POLICIES`.
    steps: actions after the initial observation (MEM: 40).
    config: `EpisodeConfig` (default ``EpisodeConfig()``, the small CPU preset).
    mesh: a 1-D `jax.sharding.Mesh` whose axis the scene axis is sharded over (default
      `distributed.default_mesh()`: all local devices). The batch is padded to a multiple of its size.
    progress: show a tqdm progress bar over the steps.
    predictor_params, proposer_params: the weights of ``config.predictor`` and ``config.proposer`` (any
      pytrees, replicated on every device and traced; None for the geometric ones).
    scenes: use these (unsettled) scenes instead of sampling one per key.
    callback: called as ``callback(episode_index, step_log)`` with every `StepLog` as it is produced.
    host_threads: threads for the per-scene host work (settling, each scene's push or grasp in C MuJoCo;
      default: the CPU count). Results do not depend on it: every scene has its own world and MuJoCo data.

  Returns:
    A list of B `EpisodeResult`\ s in the order of ``keys`` (``compiles``: traces of `decide` during the
    run, the same number in every result).

  Raises:
    ValueError: empty or malformed keys, unknown policy, ``steps < 1``, a bad config, mesh or scene list.
  """
  steps, cfg = _check_run(policy, steps, config, scene_config)
  if isinstance(cfg.predictor, NNXPredictor) and predictor_params is None:
    raise ValueError(f"config.predictor is a learned {type(cfg.predictor).__name__}: pass its weights as "
                     "predictor_params (eval.predictors.with_predictor(config, 'learned') returns both)")
  mesh = D.default_mesh() if mesh is None else mesh
  D.mesh_size(mesh)  # a Mesh with one axis, else ValueError
  key_list = episode_keys(keys)
  n = len(key_list)
  workers = (os.cpu_count() or 1) if host_threads is None else int(host_threads)
  if workers < 1:
    raise ValueError(f"host_threads must be a positive integer or None, got {host_threads!r}")
  if scenes is not None and len(scenes) != n:
    raise ValueError(f"scenes must hold one scene per key ({n}), got {len(scenes)}")
  library, shelf, grid = default_library(), cfg.shelf, cfg.grid
  n_classes = library.n_classes
  pools = cfg.pools()
  if not 0 <= cfg.initial_view < pools.views.num_views:
    raise ValueError(f"initial_view must be in [0, {pools.views.num_views}), got {cfg.initial_view}")
  first_manip, last_manip = cfg.manipulation_steps
  last_manip = steps - 1 if last_manip is None else last_manip
  t_run = time.perf_counter()
  logger.info("episodes start: %d scene(s), policy %s, %d steps, seeds %s; grid %s of %.3g cm, sigma_o %s, "
              "%d device(s)", n, policy, steps, _seeds_text(key_list), "x".join(map(str, grid.shape)),
              100 * grid.voxel_size, type(cfg.predictor).__name__, D.mesh_size(mesh))
  stages = episode_stages(cfg, policy, mesh, str(jax.random.key_impl(key_list[0])), n_classes)
  pools_r = D.replicate(pools, mesh)
  params_r = D.replicate(A.AgentParams(predictor_params, proposer_params), mesh)
  model = ModelConfig(gripper=cfg.gripper)

  def place(tree):
    return D.shard_batch(tree, mesh).tree

  def host(tree):
    return D.unshard(tree, n)

  truth, step_metrics = _world_programs(grid, shelf, n_classes)

  # ---- per scene on the host (threads): sample, settle, ground truth, the key schedule
  def make_world(b: int) -> _World:
    k_scene, k_run = jax.random.split(key_list[b])
    scene = sample_scene(k_scene, scene_config or SceneConfig(), library, shelf) if scenes is None else scenes[b]
    state, _ = phys.settle(phys.init_state(scene, library, shelf, config=model), cfg.settle_time, nthread=1)
    start = state.scene(0)
    gt = jax.device_get(truth(start))
    data = np.asarray(jax.random.key_data(jax.random.split(k_run, steps)))  # (steps, 2): one key per step
    logger.debug("scene %d: %d objects settled", b, int(np.asarray(start.valid).sum()))
    return _World(state, start, start, gt, gt, np.zeros(start.valid.shape, bool), data)

  worlds = _parallel(make_world, range(n), workers)
  if len({w.start.capacity for w in worlds}) != 1:
    raise ValueError(f"all scenes must have the same slot capacity, got {sorted({w.start.capacity for w in worlds})}")
  compiles0 = trace_count()
  starts = _stack([w.start for w in worlds])
  now = starts  # the stacked scenes as they are now (restacked after every step with a manipulation)

  def measure():
    """Every scene's metrics of this step, in one call (the belief stays on the device)."""
    rows = jax.tree.leaves(states.belief)[0].shape[0]  # the sharded batch, padded to the mesh

    def pad(x):
      return np.concatenate([x, np.repeat(x[:1], rows - n, 0)]) if rows > n else x

    args = jax.tree.map(pad, (np.stack([w.gt.occupancy for w in worlds]), np.stack([w.gt.class_map for w in worlds]),
                              now, starts, np.stack([w.grasped for w in worlds])))
    return [np.asarray(v)[:n] for v in step_metrics(states.belief, *args)]

  def log(b, *fields, **kw):
    rec = _log_step(worlds[b], tuple(m[b] for m in metrics), *fields, **kw)
    if callback is not None:
      callback(b, rec)

  acfg = cfg.agent(policy, n_classes)
  states = place(_stack([A.init_state(acfg, pools.views.num_views)] * n))
  # ---- the initial observation of every scene (one batched call)
  first = _stack([A.view_action(cfg.initial_view, acfg)] * n)
  no_success = np.zeros(n, bool)
  t = time.perf_counter()
  states = stages["update"][(True, False)](states, place(first), place(now), place(no_success), params_r, pools_r)
  jax.block_until_ready(states)
  t_obs = time.perf_counter() - t
  first_beliefs = host(states.belief)
  metrics = measure()
  for b, w in enumerate(worlds):
    w.belief_start = _row(first_beliefs, b)
    log(b, 0, "view", cfg.initial_view, cfg.initial_view, to=t_obs)

  bar = None
  if progress:
    from tqdm import tqdm  # pylint: disable=import-outside-toplevel

    bar = tqdm(total=steps, desc=f"{policy} × {n} episode{'s' if n > 1 else ''}", unit="step")
  for step in range(1, steps + 1):
    forced = np.asarray(host(states.forced_view)) >= 0
    allowed = np.array([(first_manip <= step < last_manip) and not (cfg.stop_after_drop and w.dropped)
                        and not forced[b] for b, w in enumerate(worlds)])
    t0 = time.perf_counter()
    tc = td = 0.0
    dec = None
    if (~forced).any():
      keys_now = np.stack([w.step_keys[step - 1] for w in worlds])
      states, cands = stages["propose"](states, place(keys_now), params_r, pools_r)
      jax.block_until_ready(cands)
      affordance = host(cands.grasps.affordance)
      t1 = time.perf_counter()
      actions, d = stages["choose"](states, cands, place(allowed), params_r, pools_r)
      dec = host(d)
      t2 = time.perf_counter()
      tc, td = t1 - t0, t2 - t1
    else:
      actions = place(stages["view_action"](jnp.asarray(host(states.forced_view))))
    act = host((actions.skill, actions.index, actions.view, actions.push_start_xy, actions.push_end_xy,
                actions.push_height, actions.grasp_pos, actions.grasp_rot, actions.grasp_width))
    skill, index, view = act[0], act[1], act[2]
    # ---- the world executes the manipulations: each scene's own C MuJoCo call, the scenes on threads
    success = np.zeros(n, bool)
    outcome: dict[int, tuple] = {}

    def execute(b):
      t = time.perf_counter()
      if skill[b] == PUSH:
        res = sk.execute_push(worlds[b].state, act[3][b], act[4][b], float(act[5][b]), cfg.skill, warn=False,
                              nthread=1)
      else:
        pose = GraspPose(np.asarray(act[6][b]), np.asarray(act[7][b]), np.asarray(act[8][b]), np.asarray(False))
        res = sk.execute_grasp(worlds[b].state, pose, cfg.skill, warn=False, nthread=1)
      return res, time.perf_counter() - t

    t = time.perf_counter()
    manipulating = np.flatnonzero(skill != VIEW)
    for b, (res, te) in zip(manipulating, _parallel(execute, manipulating, workers)):
      w, i = worlds[b], int(index[b])
      if skill[b] == PUSH:
        cdc = float(dec.push.cdc[b, i])
      else:
        if bool(res.success[0]):
          w.grasped[int(res.held[0])] = True
        cdc = float(dec.grasp.cdc[b, i])
      success[b] = bool(res.success[0])
      for problem in res.report.problems():  # warn=False above: the metrics count drops, the log tells
        logger.info("scene %d, step %d, %s: %s", b, step, SKILLS[int(skill[b])], problem)
      w.state = res.state
      w.scene = w.state.scene(0)
      outcome[b] = (int(np.asarray(res.moved[0]).sum()), cdc, te)
    if outcome:
      now = _stack([w.scene for w in worlds])
    t_skills = time.perf_counter() - t
    # ---- the agent takes in what happened: σ_o for views, σ_p / σ_g for manipulations (one batched call)
    observe, manipulate = bool((skill == VIEW).any()), bool((skill != VIEW).any())
    t = time.perf_counter()
    states = stages["update"][(observe, manipulate)](states, actions, place(now), place(success), params_r,
                                                      pools_r)
    jax.block_until_ready(states)
    t_view = time.perf_counter() - t
    t = time.perf_counter()
    for b in outcome:
      worlds[b].gt = jax.device_get(truth(worlds[b].scene))
    metrics = measure()
    t_end = time.perf_counter()
    tw, ts = t_skills + t_end - t, t_end - t0
    # ---- the step records, per scene
    for b in range(n):
      if forced[b]:
        log(b, step, "view", view[b], view[b], to=t_view, tw=tw, ts=ts)
        continue
      s = int(skill[b])
      best_p = float(np.max(dec.push_utility[b])) if dec.push_utility.shape[1] else -np.inf
      best_g = float(np.max(dec.grasp_utility[b])) if dec.grasp_utility.shape[1] else -np.inf
      if s == VIEW:
        moved, cdc, te, to = 0, 0.0, 0.0, t_view
      else:
        (moved, cdc, te), to = outcome[b], 0.0
      log(b, step, SKILLS[s], dec.index[b], dec.next_view[b], dec.value[b], dec.view_utility[b], best_p, best_g, cdc,
          bool(success[b]) or s == VIEW, allowed[b], tc, td, te, to, moved,
          geometry=_manipulation_geometry(s, act, b, affordance), tw=tw, ts=ts)
    logger.debug("step %d in %.2f s: the action per scene: %s", step, time.perf_counter() - t0,
                 " ".join(w.log[-1].action for w in worlds))
    if bar is not None:
      bar.update(1)
      bar.set_postfix(occ=f"{np.mean([w.log[-1].occupancy_miou for w in worlds]):.3f}",
                      sem=f"{np.mean([w.log[-1].semantic_miou for w in worlds]):.3f}")
  if bar is not None:
    bar.close()
  compiles = trace_count() - compiles0
  for b, w in enumerate(worlds):
    f = w.log[-1]
    logger.debug("scene %d final: occupancy mIoU %.3f, semantic mIoU %.3f, displacement %.3f m, %d drop(s)", b,
                 f.occupancy_miou, f.semantic_miou, f.displacement, f.drops)
  logger.info("episodes end: %d scene(s) x %d steps in %.1f s; mean occupancy mIoU %.3f, semantic mIoU %.3f; "
              "decide traced %d time(s) during the run", n, steps, time.perf_counter() - t_run,
              np.mean([w.log[-1].occupancy_miou for w in worlds]), np.mean([w.log[-1].semantic_miou for w in worlds]),
              compiles)
  as_jax = functools.partial(jax.tree.map, jnp.asarray)
  last = host(states.belief)
  return [EpisodeResult(policy, w.log, w.start, w.scene, as_jax(w.belief_start), as_jax(_row(last, b)),
                        as_jax(w.gt_start), as_jax(w.gt), compiles) for b, w in enumerate(worlds)]


def run_episode(key, scene_config: SceneConfig | None = None, policy: str = "ms-mem", steps: int = 40,
                config: EpisodeConfig | None = None, progress: bool = False, scene: Scene | None = None,
                callback: Callable[[StepLog], None] | None = None, predictor_params=None,
                proposer_params=None) -> EpisodeResult:
  """One closed-loop episode: `run_episodes` with a batch of one on one device (module docstring).

  Args:
    key: PRNG key or int seed; the scene (unless ``scene`` is given) and every sampler derive from it.
    scene_config, policy, steps, config, progress, predictor_params, proposer_params: as for `run_episodes`.
    scene: use this (unsettled) scene instead of sampling one.
    callback: called with every `StepLog` as it is produced.

  Returns:
    An `EpisodeResult`.
  """
  return run_episodes([key], scene_config, policy, steps, config, D.default_mesh(devices=1), progress,
                      predictor_params, proposer_params, None if scene is None else [scene],
                      None if callback is None else (lambda _, rec: callback(rec)))[0]
