r"""The agent: pure, jittable functions from what the robot sensed to what it does next. No simulator.

A closed loop alternates the agent and the world. The world is the simulator in `msmem_jax.eval.episodes`, or a
real robot and camera. Each step the agent does three things:

1. `propose`: push candidates (UPS, or MEM's random frontier sampler) with their swept volumes, and grasp
   candidates (`ugs.ugs_step`: FPP, proposer, FE-UMGF fusion into the grasp buffer, executability, swept
   volumes). A skill the policy lacks gets an empty, fixed-size set.
2. `choose`: one MMAS `decide` over views, pushes and grasps. The result is an `Action`: the skill, the
   candidate's parameters for the robot, the follow-up view and the scores. When a follow-up view is
   pending (the best view v* after a manipulation, MEM), the action is that view whatever was proposed, and
   the grasp buffer keeps its previous value.
3. `update`: the world has executed the action and reports an `Observation`. For a view it is a depth and
   label image, which σ_o fuses; the view is then marked visited. For a push, σ_p always predicts the new
   belief. For a grasp, σ_g predicts it only if the grasp succeeded: the robot feels an empty gripper.
   After any manipulation the visited views are cleared and v* becomes the pending follow-up.

**Grasp geometry belief** (``AgentConfig.grasp_geometry``, off by default). MS-MEM runs UGS on the shared belief
Φ_t. With a learned σ_o that belief is a calibrated prediction whose object boundaries are soft, and grasps planned
on it lift their object less often: on development scenes 300–319, FE-vMF's executed grasps succeed 97 % of the
time on the geometric σ_o's belief of the same views and 78 % on the learned one (RESULTS.md). With
``grasp_geometry`` set to a `GeometricPredictor`, the agent also keeps ``AgentState.geometry``: a second belief
built by those rules from the same images, poses and executed actions (its σ_o fuses every view, its σ_p / σ_g
predict every executed push and successful grasp, a failed grasp empties it between the pads). UGS — FPP, the
proposer, FE-UMGF, the executability check, the target test and the failure memory — works on it; DOIG still
scores the grasps on Φ_t (σ_g's prediction of Φ_t), so what a grasp is worth is judged on the map the robot plans
with, and whether it can be executed on the sharper geometry.

The grasp geometry belief may live on a finer grid than Φ_t (``AgentConfig.grasp_grid``). The map's resolution is
set by what information gain costs (rays through every voxel of hundreds of candidate views); a grasp needs the gaps
between objects, which at 2 cm are about one voxel wide. With ``grasp_grid`` set, the geometry belief fuses the same
images on that grid, UGS plans on it, and the candidates' swept volumes, which DOIG scores on Φ_t, are computed on
Φ_t's grid. The executed push's and grasp's swept volumes are recomputed on the grasp grid for its σ_p / σ_g.

`agent_step(state, observation, action, key, allowed, params, config, pools)` is ``update`` followed by
``propose`` and ``choose``. Every function is single-agent: batch with `jax.vmap`, which the episode runner
does over scenes. All shapes are static (candidate capacities, grid, view pool), so each function compiles
once per `AgentConfig`. ``config`` is static; ``params`` (`AgentParams`: the predictor's and proposer's
weights) are traced (`msmem_jax.models.seam`).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from msmem_jax.belief import Belief, uniform_prior
from msmem_jax.geometry.camera import Intrinsics, ViewPool
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.grasp.fusion import GraspBuffer
from msmem_jax.grasp.swept import grasp_swept_volume
from msmem_jax.info_gain import observed_voxels, unlook_changed
from msmem_jax.planner.mmas import GRASP, PUSH, VIEW, Candidates, DecideParams, Decision, decide
from msmem_jax.planner.predictors import GeometricPredictor, Predictor
from msmem_jax.planner.ugs import FailedGrasps, GraspCandidates, UGSConfig, empty_grip, ugs_step
from msmem_jax.push.candidates import PushCandidates
from msmem_jax.push.frontier import FrontierConfig, random_frontier_pushes
from msmem_jax.push.swept import push_swept_volumes, push_swept_volumes_for
from msmem_jax.push.ups import UPSConfig, ups_pushes
from msmem_jax.robot.gripper import GripperSpec
from msmem_jax.robot.motion import SkillConfig
from msmem_jax.robot.workspace import ShelfSpec

__all__ = ["POLICIES", "Action", "AgentConfig", "AgentParams", "AgentState", "Observation", "Policy", "Pools",
           "agent_step", "choose", "init_state", "propose", "update", "view_action"]


@dataclasses.dataclass(frozen=True)
class Policy:
  """Which skills a policy has and how manipulations are scored (DOIG with the CDC term, or OIG)."""

  name: str
  push: bool
  grasp: bool
  cdc: bool


#: MS-MEM §IV-A: ``ms-mem`` (views, pushes and grasps, DOIG), ``no-cdc`` (the same with OIG), ``push-only``
#: (views and pushes with OIG: vanilla MEM) and ``grasp-only`` (views and grasps, DOIG).
POLICIES: dict[str, Policy] = {
    "ms-mem": Policy("ms-mem", push=True, grasp=True, cdc=True),
    "no-cdc": Policy("no-cdc", push=True, grasp=True, cdc=False),
    "push-only": Policy("push-only", push=True, grasp=False, cdc=False),
    "grasp-only": Policy("grasp-only", push=False, grasp=True, cdc=True),
}


@dataclasses.dataclass(frozen=True)
class AgentConfig:
  """Everything the agent needs besides its state and weights (hashable: a static argument).

  Attributes:
    policy: the `Policy`.
    grid: the belief's `GridSpec`.
    intrinsics: the camera's `Intrinsics` (images fused by σ_o).
    obs_stride: pixel stride of the observation images.
    push_sampler: ``"ups"`` or ``"random"`` (MEM's frontier sampler); ups, frontier: their configs.
    grasp_capacity: the grasp buffer's capacity (= grasp candidates).
    ugs: `UGSConfig`.
    decide: `DecideParams`. Its skill switches and ``use_cdc`` come from ``policy`` (`decide_params`).
    predictor: σ_o / σ_p / σ_g (static part). proposer: the UGS grasp proposer (static part; None: geometric).
    n_classes: semantic classes of the belief, background included.
    shelf, gripper, skill: the robot (workspace, gripper geometry, motions). The planner's swept volumes and
      collision paths follow them, and so does the robot that executes the actions.
    grasp_geometry: None (default: UGS on Φ_t, MS-MEM) or a `GeometricPredictor` whose rules keep the grasp
      geometry belief ``AgentState.geometry`` that UGS works on (module docstring).
    grasp_grid: the grasp geometry belief's `GridSpec` (None: ``grid``; a finer one needs ``grasp_geometry``).
      ``ugs`` is read on it (its collision tolerances, the retry radius in its voxels).
  """

  policy: Policy = POLICIES["ms-mem"]
  grid: GridSpec = GridSpec.preset("small")
  intrinsics: Intrinsics = Intrinsics.mem()
  obs_stride: int = 4
  push_sampler: str = "ups"
  ups: UPSConfig = UPSConfig()
  frontier: FrontierConfig = FrontierConfig()
  grasp_capacity: int = 16
  ugs: UGSConfig = UGSConfig()
  decide: DecideParams = DecideParams()
  predictor: Predictor = GeometricPredictor()
  proposer: Callable | None = None
  n_classes: int = 15
  shelf: ShelfSpec = ShelfSpec()
  gripper: GripperSpec = GripperSpec()
  skill: SkillConfig = SkillConfig()
  grasp_geometry: GeometricPredictor | None = None
  grasp_grid: GridSpec | None = None

  def __post_init__(self):
    if self.grasp_geometry is not None and not isinstance(self.grasp_geometry, GeometricPredictor):
      raise ValueError("AgentConfig.grasp_geometry must be None or a GeometricPredictor, got "
                       f"{type(self.grasp_geometry).__name__}")
    if self.grasp_grid is not None:
      if not isinstance(self.grasp_grid, GridSpec):
        raise ValueError(f"AgentConfig.grasp_grid must be None or a GridSpec, got {type(self.grasp_grid).__name__}")
      if self.grasp_grid != self.grid and self.grasp_geometry is None:
        raise ValueError("AgentConfig.grasp_grid differs from grid but grasp_geometry is None: a grasp grid of its "
                         "own needs the geometric rules that keep the grasp geometry belief on it")
    if not isinstance(self.policy, Policy):
      raise ValueError(f"AgentConfig.policy must be a Policy, got {type(self.policy).__name__}")
    if self.push_sampler not in ("ups", "random"):
      raise ValueError(f"AgentConfig.push_sampler must be 'ups' or 'random', got {self.push_sampler!r}")
    if not isinstance(self.grid, GridSpec):
      raise ValueError(f"AgentConfig.grid must be a GridSpec, got {type(self.grid).__name__}")

  @property
  def decide_params(self) -> DecideParams:
    """``decide`` with the policy's skill switches and scoring."""
    p = self.policy
    return dataclasses.replace(self.decide, allow_push=p.push, allow_grasp=p.grasp, use_cdc=p.cdc)

  @property
  def geometry_grid(self) -> GridSpec:
    """The grid UGS plans grasps on: ``grasp_grid``, else the belief's."""
    return self.grid if self.grasp_grid is None else self.grasp_grid

  @property
  def push_capacity(self) -> int:
    return self.ups.capacity if self.push_sampler == "ups" else self.frontier.n_points


class AgentParams(NamedTuple):
  """The traced weights: the predictor's and the proposer's (any pytrees; None for the geometric ones)."""

  predictor: object = None
  proposer: object = None


class Pools(NamedTuple):
  """The view pools the agent scores (IG, VPP) and finds the front surface with (FPP)."""

  views: ViewPool
  fpp: ViewPool


@struct.dataclass
class AgentState:
  """What the agent carries from step to step.

  Attributes:
    belief: the belief Φ_t.
    buffer: the fused grasp buffer G_t (FE-UMGF).
    visited: ``(V,)`` bool, the pool views observed since the last manipulation.
    forced_view: ``()`` int32, the pending follow-up view v* (−1: none).
    failed: the `ugs.FailedGrasps` executed without success (UGS does not offer them again).
    looked: ``(nx, ny, nz)`` bool, the voxels the executed views' rays reached since the belief last changed
      there (`info_gain.observed_voxels`; cleared by a manipulation where its predicted belief changed). `decide`
      uses it with ``DecideParams.ig_memory`` (`info_gain`, "IG memory"), and only then is it kept (else all
      False).
    geometry: the grasp geometry belief UGS works on (``AgentConfig.grasp_geometry``, on
      ``AgentConfig.geometry_grid``; None when it is off).
  """

  belief: Belief
  buffer: GraspBuffer
  visited: jax.Array
  forced_view: jax.Array
  failed: FailedGrasps
  looked: jax.Array
  geometry: Belief | None = None


@struct.dataclass
class Observation:
  """What the world reports after an action.

  Attributes:
    depth: ``(H, W)`` depth image (metres along the optical axis; ≤ 0 or non-finite: no return) of a view.
    labels: ``(H, W)`` int32 class image.
    pose: ``(4, 4)`` camera-to-world pose (OpenCV convention).
    success: for a grasp: the object was held and removed (σ_g applies only then).
  """

  depth: jax.Array
  labels: jax.Array
  pose: jax.Array
  success: jax.Array


@struct.dataclass
class Action:
  """What the agent does next.

  Attributes:
    skill: ``()`` int32: `mmas.VIEW`, `mmas.PUSH` or `mmas.GRASP`.
    index: ``()`` int32: the view, push or grasp index.
    view: ``()`` int32: the view to observe (VIEW) or the follow-up view v* (manipulations).
    forced: ``()`` bool: a pending follow-up view, not a decision.
    push_start_xy, push_end_xy: ``(2,)``; push_height: ``()``: the push segment (fingertip centre).
    grasp_pos: ``(3,)``; grasp_rot: ``(3, 3)``; grasp_width: ``()``: the grasp pose.
    center_xy: ``(2,)`` the grasp centre's x, y (σ_g); swept: ``(nx, ny, nz)`` the tool's swept volume.
  """

  skill: jax.Array
  index: jax.Array
  view: jax.Array
  forced: jax.Array
  push_start_xy: jax.Array
  push_end_xy: jax.Array
  push_height: jax.Array
  grasp_pos: jax.Array
  grasp_rot: jax.Array
  grasp_width: jax.Array
  center_xy: jax.Array
  swept: jax.Array


def init_state(config: AgentConfig, num_views: int) -> AgentState:
  """The prior belief, an empty grasp buffer, no view visited, nothing pending."""
  prior = uniform_prior(config.grid, config.n_classes)
  geometry = None if config.grasp_geometry is None else uniform_prior(config.geometry_grid, config.n_classes)
  return AgentState(prior, GraspBuffer.empty(config.grasp_capacity), jnp.zeros((num_views,), bool),
                    jnp.asarray(-1, jnp.int32), FailedGrasps.empty(config.ugs.failure_memory),
                    jnp.zeros(config.grid.shape, bool), geometry)


def propose(state: AgentState, key, params: AgentParams, config: AgentConfig, pools: Pools):
  """Step 1: this step's `Candidates` and the state with the fused grasp buffer."""
  k_push, k_grasp = jax.random.split(key)
  pol, grid, buffer = config.policy, config.grid, state.buffer
  if pol.push:
    if config.push_sampler == "ups":
      pushes = ups_pushes(state.belief, grid, k_push, config.ups, config.shelf)
    else:
      pushes = random_frontier_pushes(state.belief, grid, k_push, config.frontier, config.shelf)
    push_swept = push_swept_volumes_for(pushes, grid, config.shelf, config.gripper, config.skill)
  else:
    pushes = PushCandidates.empty(config.push_capacity)
    push_swept = jnp.zeros((pushes.capacity,) + grid.shape, bool)
  if pol.grasp:
    grasp_belief = state.belief if state.geometry is None else state.geometry
    grasp_grid = grid if state.geometry is None else config.geometry_grid
    buffer, grasps = ugs_step(buffer, grasp_belief, pools.fpp, grasp_grid, k_grasp, config.ugs, config.shelf,
                              config.gripper, proposer=config.proposer, proposer_params=params.proposer,
                              skill=config.skill, failed=state.failed, swept_grid=None if grasp_grid == grid else grid)
  else:
    grasps = GraspCandidates.empty(config.grasp_capacity, grid)
  # a pending follow-up view keeps the buffer as it was (the step is not a decision)
  pending = state.forced_view >= 0
  buffer = jax.tree.map(lambda old, new: jnp.where(pending, old, new), state.buffer, buffer)
  return state.replace(buffer=buffer), Candidates(pushes, push_swept, grasps)


def choose(state: AgentState, candidates: Candidates, allowed, params: AgentParams, config: AgentConfig,
           pools: Pools) -> tuple[Action, Decision]:
  """Step 2: the `Action` (and the full `Decision` with its scores) for this step's candidates.

  ``allowed``: traced bool; False forces a view (MEM's manipulation window, no manipulation after a drop).
  """
  pending = state.forced_view >= 0
  d = decide(state.belief, candidates, pools.views, config.grid, config.predictor, config.decide_params,
             state.visited, jnp.asarray(allowed, bool) & ~pending, predictor_params=params.predictor,
             looked=state.looked)
  return _action(d, candidates, state.forced_view), d


def view_action(view, config: AgentConfig, forced=False) -> Action:
  """Observing pool view ``view`` as an `Action` (the initial view; a pending follow-up view when no agent of
  a batch decides this step, so that no candidates are needed)."""
  z2, z0 = jnp.zeros((2,), jnp.float32), jnp.zeros((), jnp.float32)
  view = jnp.asarray(view, jnp.int32)
  return Action(jnp.asarray(VIEW, jnp.int32), view, view, jnp.asarray(forced, bool), z2, z2, z0,
                jnp.zeros((3,), jnp.float32), jnp.eye(3, dtype=jnp.float32), z0, z2, jnp.zeros(config.grid.shape, bool))


def _action(d: Decision, cands: Candidates, forced_view) -> Action:
  pc, gc = cands.pushes, cands.grasps
  pending = forced_view >= 0
  skill = jnp.where(pending, VIEW, d.skill).astype(jnp.int32)
  index = jnp.where(pending, forced_view, d.index).astype(jnp.int32)
  view = jnp.where(pending, forced_view, d.next_view).astype(jnp.int32)
  ip = jnp.clip(d.index, 0, max(pc.capacity - 1, 0))
  ig = jnp.clip(d.index, 0, max(gc.capacity - 1, 0))

  def pick(x, i, n):
    return x[i] if n else jnp.zeros(x.shape[1:], x.dtype)

  swept_p = pick(cands.push_swept, ip, pc.capacity)
  swept_g = pick(gc.swept, ig, gc.capacity)
  swept = jnp.where(skill == PUSH, swept_p, jnp.where(skill == GRASP, swept_g, False))
  return Action(skill, index, view, pending, pick(pc.start_xy, ip, pc.capacity), pick(pc.end_xy, ip, pc.capacity),
                pick(pc.height, ip, pc.capacity), pick(gc.pos, ig, gc.capacity), pick(gc.rot, ig, gc.capacity),
                pick(gc.width, ig, gc.capacity), pick(gc.center_xy, ig, gc.capacity), swept)


def update(state: AgentState, action: Action, observation: Observation, params: AgentParams, config: AgentConfig,
           observe: bool = True, manipulate: bool = True) -> AgentState:
  """Step 3: the state after the world executed ``action`` and reported ``observation`` (module docstring).

  ``observe`` / ``manipulate`` (static) leave out the σ_o or the σ_p / σ_g branch when the caller knows that
  no agent of a batch needs it (under `jax.vmap` both branches would be computed).
  """
  grid = config.grid
  is_view = action.skill == VIEW
  visited = state.visited
  failed = state.failed
  looked = state.looked
  belief = _belief_after(state.belief, action, observation, config.predictor, params.predictor, config, grid,
                         observe, manipulate)
  if observe:
    visited = jnp.where(is_view, visited.at[jnp.clip(action.view, 0, visited.shape[0] - 1)].set(True), visited)
    if config.decide_params.ig_memory:
      rays = observed_voxels(observation.depth, config.intrinsics, observation.pose, grid, config.obs_stride)
      looked = jnp.where(is_view, looked | rays, looked)
  if manipulate and config.policy.grasp:
    miss = (action.skill == GRASP) & ~jnp.asarray(observation.success, bool)
    failed = failed.add(action.grasp_pos, action.grasp_rot[:, 0], miss)
  manip = ~is_view
  if manipulate and config.decide_params.ig_memory:  # what the predicted belief changed has to be looked at again
    looked = jnp.where(manip, unlook_changed(looked, state.belief, belief, config.decide_params.memory_change), looked)
  visited = jnp.where(manip, jnp.zeros_like(visited), visited)
  forced = jnp.where(manip, action.view, jnp.where(action.forced, -1, state.forced_view)).astype(jnp.int32)
  geometry = state.geometry
  if config.grasp_geometry is not None:  # the same report through the geometric rules (module docstring)
    ggrid = config.geometry_grid
    if manipulate and ggrid != grid:  # the executed tool's swept volume on the grasp grid (module docstring)
      action = action.replace(swept=_swept_on(action, ggrid, config))
    geometry = _belief_after(geometry, action, observation, config.grasp_geometry, None, config, ggrid, observe,
                             manipulate)
  return state.replace(belief=belief, visited=visited, forced_view=forced, failed=failed, looked=looked,
                       geometry=geometry)


def _swept_on(action: Action, grid: GridSpec, config: AgentConfig):
  """The executed push's or grasp's swept volume on ``grid`` (all False for a view)."""
  out = jnp.zeros(grid.shape, bool)
  if config.policy.push:
    push = push_swept_volumes(grid, action.push_start_xy[None], action.push_end_xy[None], action.push_height[None],
                              config.shelf, config.gripper, config.skill)[0]
    out = jnp.where(action.skill == PUSH, push, out)
  if config.policy.grasp:
    grasp = grasp_swept_volume(grid, action.grasp_pos[None], action.grasp_rot[None], action.grasp_width[None],
                               shelf=config.shelf, spec=config.gripper, skill=config.skill)[0]
    out = jnp.where(action.skill == GRASP, grasp, out)
  return out


def _belief_after(belief: Belief, action: Action, observation: Observation, predictor: Predictor, weights,
                  config: AgentConfig, grid: GridSpec, observe: bool, manipulate: bool) -> Belief:
  """``belief`` (on ``grid``) after ``action`` and its report, by ``predictor`` (weights ``weights``): σ_o fuses
  a view, σ_p predicts a push, σ_g a successful grasp, and a failed grasp empties the region between the pads
  (module docstring). The agent's belief Φ_t and its grasp geometry belief both go through here; ``action.swept``
  is on ``grid``."""
  out = belief
  if observe:
    seen = predictor.observe(weights, belief, observation.depth, observation.labels, config.intrinsics,
                             observation.pose, grid, stride=config.obs_stride)
    out = jax.tree.map(lambda n, o: jnp.where(action.skill == VIEW, n, o), seen, out)
  if manipulate:
    if config.policy.push:
      pushed = predictor.push(weights, belief, action.push_start_xy, action.push_end_xy, action.swept, grid)
      out = jax.tree.map(lambda n, o: jnp.where(action.skill == PUSH, n, o), pushed, out)
    if config.policy.grasp:
      ok = (action.skill == GRASP) & jnp.asarray(observation.success, bool)
      grasped = predictor.grasp(weights, belief, action.center_xy, action.swept, grid)
      out = jax.tree.map(lambda n, o: jnp.where(ok, n, o), grasped, out)
      if config.ugs.empty_grip_evidence is not None:  # the fingers closed through the region between the pads
        miss = (action.skill == GRASP) & ~ok
        emptied = empty_grip(belief, grid, action.grasp_pos, action.grasp_rot, action.grasp_width,
                             config.ugs.empty_grip_evidence, config.gripper, config.skill)
        out = jax.tree.map(lambda n, o: jnp.where(miss, n, o), emptied, out)
  return out


def agent_step(state: AgentState, observation: Observation, action: Action, key, allowed, params: AgentParams,
               config: AgentConfig, pools: Pools) -> tuple[AgentState, Action, Decision]:
  """`update` with the world's report on ``action``, then `propose` and `choose` the next action."""
  state = update(state, action, observation, params, config)
  state, cands = propose(state, key, params, config, pools)
  nxt, d = choose(state, cands, allowed, params, config, pools)
  return state, nxt, d
