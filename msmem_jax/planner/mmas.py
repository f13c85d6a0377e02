r"""MMAS — multi-manipulation action selection (MS-MEM §III-E): one jitted `decide` over all skills.

Given the belief Φ_t and padded candidate sets, `decide` scores

* **views** by MEM's two-step VPP utility IG(v | Φ_t) + max_{v'} IG(v' | Φ_t after v) (`info_gain.vpp`;
  visited views excluded, as MEM zeroes them);
* **pushes** and **grasps** by DOIG (Eq. 7) of the belief their predictor σ_p / σ_g predicts:
  DOIG = max_v IG(v | Φ̃) + ζ_o ΔH − ζ_CDC |U_diff(Φ_t, Φ̃)| (``use_cdc=False``: OIG, Eq. 4, the same
  without the CDC term — the ``no-cdc`` and MEM ``push-only`` policies). U_diff leaves out the manipulated
  object's own cells (``DOIGParams.own_cells``): for each candidate, `info_gain.grasp_own_cells` of its grasp
  centre or `info_gain.push_own_cells` of its push segment, found in Φ_t. All terms are in MEM's units (5 mm,
  80×60 rays; `msmem_jax.info_gain`), so one `DecideParams` weighs them alike in every preset;

and returns the best action of any skill. The rule is MEM's (mem_reference §4.3): the best manipulation is
chosen when its utility exceeds ``manipulation_factor`` × the view utility (MEM: 1.0) and manipulation is
allowed this step; otherwise the best view. A manipulation's follow-up view is its DOIG's best view
(v*_p, v*_g). Visited views are not excluded for manipulations: the scene changes, MEM clears the list.

Everything has static shapes: the candidate capacities, the grid and the view pool fix the compiled
program, so an episode compiles `decide` once (``allow_manipulation`` is a traced flag). Predictions and
their IG are evaluated in batches of ``batch_size`` candidates (`jax.lax.map`) to bound memory.

The predictor is static and its parameters are traced (``predictor=``, ``predictor_params=``; see
`predictors.Predictor` and `msmem_jax.models.seam`): a learned σ_p / σ_g with new weights reuses the
compiled ``jax.jit(decide, static_argnames=("grid", "predictor", "params"))``, and its weights are arguments of the program, not constants baked into it.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax.belief import Belief
from msmem_jax.geometry.camera import ViewPool
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.info_gain import DOIGParams, DOIGScores, IGParams, doig, grasp_own_cells, push_own_cells, vpp
from msmem_jax.planner.predictors import GeometricPredictor, Predictor
from msmem_jax.planner.ugs import GraspCandidates
from msmem_jax.push.candidates import PushCandidates

__all__ = ["VIEW", "PUSH", "GRASP", "SKILLS", "Candidates", "DecideParams", "Decision", "decide", "trace_count"]

VIEW, PUSH, GRASP = 0, 1, 2
SKILLS = ("view", "push", "grasp")

_TRACES = [0]


def trace_count() -> int:
  """How many times `decide` has been traced (compiled) in this process — for compile-once checks."""
  return _TRACES[0]


@struct.dataclass
class Candidates:
  """The manipulation candidates of one step.

  Attributes:
    pushes: `PushCandidates` (P slots).
    push_swept: ``(P, nx, ny, nz)`` bool swept volumes of the pushes (`push.push_swept_volumes_for`).
    grasps: `GraspCandidates` (G slots, swept volumes included).
  """

  pushes: PushCandidates
  push_swept: jax.Array
  grasps: GraspCandidates

  @classmethod
  def create(cls, pushes: PushCandidates, push_swept, grasps: GraspCandidates) -> "Candidates":
    if not isinstance(pushes, PushCandidates):
      raise ValueError(f"pushes must be PushCandidates, got {type(pushes).__name__}")
    if not isinstance(grasps, GraspCandidates):
      raise ValueError(f"grasps must be GraspCandidates, got {type(grasps).__name__}")
    p = pushes.capacity
    if np.ndim(push_swept) != 4 or np.shape(push_swept)[0] != p:
      raise ValueError(f"push_swept must have shape ({p}, nx, ny, nz), got {np.shape(push_swept)}")
    if np.shape(push_swept)[1:] != np.shape(grasps.swept)[1:]:
      raise ValueError(f"push_swept grid {np.shape(push_swept)[1:]} differs from the grasps' "
                       f"{np.shape(grasps.swept)[1:]}")
    return cls(pushes, jnp.asarray(push_swept, bool), grasps)


@dataclasses.dataclass(frozen=True)
class DecideParams:
  """Parameters of `decide` (hashable: a static argument).

  Attributes:
    ig: `IGParams` (opacity thresholds, IG scale, strategy).
    doig: `DOIGParams` (ζ_o, ζ_CDC, τ_u, which belief's certainty Eq. 5 uses).
    use_cdc: score manipulations by DOIG (True) or OIG (False).
    allow_push, allow_grasp: which manipulation skills the policy has (False: not evaluated at all).
    vpp_top_k: first views evaluated two steps deep (MEM: 1).
    vpp_mode: ``"frustum"`` (MEM's approximation) or ``"exact"``.
    manipulation_factor: a manipulation wins when its utility > factor × the view utility (MEM: 1.0).
    batch_size: candidates predicted and scored per `jax.lax.map` step (memory bound).
    screen_every: MEM's screening (mem_reference §4.3): candidates are scored on every ``screen_every``-th
      view, and each skill's winner is re-scored on the full pool before the comparison (1: no screening;
      MEM: 5). Non-winning rows of ``Decision.push``/``grasp`` then hold their screening scores.
    ig_memory: the agent keeps the voxels its views have looked at (`agent.AgentState.looked`) and `decide`
      counts IG only where nothing has looked since the belief last changed there (`info_gain` module
      docstring, "IG memory"). Off: MEM's IG. On for a learned σ_o, whose evidence does not grow with
      repeated views (`eval.predictors.with_predictor`).
    memory_change: |ΔE[occupancy]| above which a manipulation's predicted belief clears ``looked``.
    expected_grasp: score a grasp by its expected two-step utility, ``E[q]·DOIG + (1 − E[q])·IG(v* | Φ_t)``:
      with probability E[q] (its fused affordance) it succeeds and DOIG applies; otherwise the belief stays
      and the step after it observes the grasp's best view v* on the current belief. Off: Eq. 7's DOIG, as
      the paper compares skills (an executable grasp needs E[q] ≥ `UGSConfig.min_affordance`).
  """

  ig: IGParams = IGParams()
  doig: DOIGParams = DOIGParams()
  use_cdc: bool = True
  allow_push: bool = True
  allow_grasp: bool = True
  vpp_top_k: int = 1
  vpp_mode: str = "frustum"
  manipulation_factor: float = 1.0
  batch_size: int = 8
  screen_every: int = 1
  ig_memory: bool = False
  memory_change: float = 0.1
  expected_grasp: bool = False

  def __post_init__(self):
    if not isinstance(self.ig, IGParams) or not isinstance(self.doig, DOIGParams):
      raise ValueError("DecideParams.ig must be IGParams and DecideParams.doig DOIGParams")
    if self.vpp_mode not in ("frustum", "exact"):
      raise ValueError(f"DecideParams.vpp_mode must be 'frustum' or 'exact', got {self.vpp_mode!r}")
    for name in ("vpp_top_k", "batch_size", "screen_every"):
      v = getattr(self, name)
      if isinstance(v, bool) or int(v) != v or v < 1:
        raise ValueError(f"DecideParams.{name} must be a positive integer, got {v!r}")
    if not (np.isfinite(self.manipulation_factor) and self.manipulation_factor >= 0):
      raise ValueError(f"DecideParams.manipulation_factor must be finite and ≥ 0, got {self.manipulation_factor!r}")
    if not (np.isfinite(self.memory_change) and 0 <= self.memory_change < 1):
      raise ValueError(f"DecideParams.memory_change must be in [0, 1), got {self.memory_change!r}")


class Decision(NamedTuple):
  """The chosen action and every score behind it.

  Attributes:
    skill: ``()`` int32 `VIEW`, `PUSH` or `GRASP`.
    index: ``()`` int32 the view index, or the push / grasp slot.
    next_view: ``()`` int32 the view to observe next: the chosen view, or the manipulation's best view.
    value: ``()`` utility of the chosen action.
    view_utility: ``()`` VPP two-step utility of the best view; best_view, follow_up: its views.
    view_gains: ``(V,)`` one-step IG of every view (visited −inf).
    push: `DOIGScores` ``(P,)``; push_utility: ``(P,)`` what was compared (DOIG or OIG; −inf invalid).
    grasp: `DOIGScores` ``(G,)``; grasp_utility: ``(G,)`` (the expected utility with ``expected_grasp``).
  """

  skill: jax.Array
  index: jax.Array
  next_view: jax.Array
  value: jax.Array
  view_utility: jax.Array
  best_view: jax.Array
  follow_up: jax.Array
  view_gains: jax.Array
  push: DOIGScores
  push_utility: jax.Array
  grasp: DOIGScores
  grasp_utility: jax.Array


def _empty_scores(n: int) -> DOIGScores:
  ninf = jnp.full((n,), -jnp.inf, jnp.float32)
  z = jnp.zeros((n,), jnp.float32)
  return DOIGScores(ninf, jnp.zeros((n,), jnp.int32), z, ninf, z, ninf)


def _expected(utility, view, expect, row=None):
  """A grasp's expected utility (``DecideParams.expected_grasp``): ``q·utility + (1 − q)·first[view]`` with
  ``expect = (q (N,), first (V,))``; ``row`` picks one candidate's q. None: the utility itself."""
  if expect is None:
    return utility
  q, first = expect
  q = jnp.clip(q if row is None else q[row], 0.0, 1.0)  # a fused E[q] can leave [0, 1] (RESULTS.md, FE-UMGF)
  return q * utility + (1.0 - q) * first[view]


def _score(before: Belief, predict, own, args, valid, pool: ViewPool, grid, params: DecideParams, roi, looked=None,
           expect=None):
  """Scores of the candidates ``args`` (leading axis N) whose predicted beliefs ``predict`` gives and whose
  own cells (left out of U_diff) ``own`` gives.

  Returns ``(scores, utility, best)``: `DOIGScores` ``(N,)`` (on the screening views when
  ``params.screen_every > 1``, view indices mapped back to ``pool``), the compared utility (DOIG or OIG,
  −inf for invalid rows; the best row re-scored on the full pool) and the best row.
  """
  step = int(params.screen_every)
  screen = pool if step == 1 else pool.subset(np.arange(0, pool.num_views, step))

  def one(a, views):
    return doig(before, predict(a), views, grid, params.ig, params.doig, roi, own=own(a), looked=looked,
                change=params.memory_change)

  scores = jax.lax.map(lambda a: one(a, screen), args, batch_size=min(params.batch_size, int(valid.shape[0])))
  scores = scores._replace(best_view=scores.best_view * step)
  pick = (lambda s: s.doig) if params.use_cdc else (lambda s: s.oig)
  util = jnp.where(valid, _expected(pick(scores), scores.best_view, expect), -jnp.inf)
  best = jnp.argmax(util)
  if step > 1:  # MEM: screen on a view subset, re-score the winner on every view
    full = one(jax.tree.map(lambda x: x[best], args), pool)
    scores = jax.tree.map(lambda x, f: x.at[best].set(f), scores, full)
    util = util.at[best].set(jnp.where(valid[best], _expected(pick(full), full.best_view, expect, best), -jnp.inf))
  return scores, util, best


def decide(belief: Belief, candidates: Candidates, pool: ViewPool, grid: GridSpec,
           predictor: Predictor = GeometricPredictor(), params: DecideParams = DecideParams(), visited=None,
           allow_manipulation=True, roi=None, predictor_params=None, looked=None) -> Decision:
  """Choose the next action of any skill (see the module docstring).

  Args:
    belief: the current `Belief` Φ_t on ``grid``.
    candidates: `Candidates` (pushes with swept volumes, grasps); capacities are static.
    pool: the view candidates (`ViewPool`).
    grid: the belief's `GridSpec` (static).
    predictor: σ_p / σ_g (static; the `GeometricPredictor`, or e.g. `models.seam.nnx_predictor`'s for a
      learned CNABU).
    params: `DecideParams` (static).
    visited: optional ``(V,)`` bool, views already observed (excluded from the view branch).
    allow_manipulation: traced bool; False forces a view (e.g. MEM's step window, after a drop).
    roi: optional ``(nx, ny)`` bool ROI of the semantic terms.
    predictor_params: the predictor's parameters, any pytree (traced: new values do not recompile); None
      (an empty pytree) for the `GeometricPredictor`.
    looked: optional ``(nx, ny, nz)`` bool, the voxels already looked at (``params.ig_memory``; ignored when it
      is off): views and manipulations gain only where nothing has looked (`info_gain`, "IG memory").

  Returns:
    A `Decision`.
  """
  _TRACES[0] += 1
  if not isinstance(belief, Belief):
    raise ValueError(f"belief must be a Belief, got {type(belief).__name__}")
  if not isinstance(candidates, Candidates):
    raise ValueError(f"candidates must be Candidates, got {type(candidates).__name__}")
  if not isinstance(grid, GridSpec):
    raise ValueError(f"grid must be a GridSpec, got {type(grid).__name__}")
  if not isinstance(params, DecideParams):
    raise ValueError(f"params must be DecideParams, got {type(params).__name__}")
  belief.validate(grid)
  if tuple(np.shape(candidates.push_swept)[1:]) != grid.shape:
    raise ValueError(f"candidates' swept volumes have grid shape {np.shape(candidates.push_swept)[1:]}, "
                     f"expected {grid.shape}")
  if visited is not None and np.shape(visited) != (pool.num_views,):
    raise ValueError(f"visited must have shape ({pool.num_views},), got {np.shape(visited)}")

  if not params.ig_memory:
    looked = None
  elif looked is None or np.shape(looked) != tuple(grid.shape):
    raise ValueError(f"params.ig_memory needs looked of shape {grid.shape}, got "
                     f"{None if looked is None else np.shape(looked)}")
  v = vpp(belief, pool, grid, params.ig, top_k=params.vpp_top_k, mode=params.vpp_mode, exclude=visited, looked=looked)
  view_gains = v.first if visited is None else jnp.where(visited, -jnp.inf, v.first)

  pc, gc = candidates.pushes, candidates.grasps

  def branch(enabled: bool, predict, own, args, valid, expect=None):
    """(scores, utility, best row, its utility, its best view) of one manipulation skill."""
    n = int(valid.shape[0])
    if not (enabled and n > 0):
      empty = _empty_scores(n)
      zero = jnp.asarray(0, jnp.int32)
      return empty, empty.doig, zero, jnp.asarray(-jnp.inf, jnp.float32), zero
    scores, util, best = _score(belief, predict, own, args, valid, pool, grid, params, roi, looked, expect)
    return scores, util, best, util[best], scores.best_view[best]

  push, push_u, ip, up, vp = branch(params.allow_push,
                                    lambda a: predictor.push(predictor_params, belief, a[0], a[1], a[2], grid),
                                    lambda a: push_own_cells(belief, a[0], a[1], grid, params.doig),
                                    (pc.start_xy, pc.end_xy, candidates.push_swept), pc.valid)
  grasp, grasp_u, ig_, ug, vg = branch(params.allow_grasp,
                                       lambda a: predictor.grasp(predictor_params, belief, a[0], a[1], grid),
                                       lambda a: grasp_own_cells(belief, a[0], grid, params.doig),
                                       (gc.center_xy, gc.swept), gc.valid,
                                       (gc.affordance, v.first) if params.expected_grasp else None)

  grasp_better = ug > up
  um = jnp.where(grasp_better, ug, up)
  manip = jnp.asarray(allow_manipulation, bool) & jnp.isfinite(um) & (um > params.manipulation_factor * v.value)
  skill = jnp.where(manip, jnp.where(grasp_better, GRASP, PUSH), VIEW).astype(jnp.int32)
  index = jnp.where(skill == VIEW, v.best_view, jnp.where(skill == GRASP, ig_, ip)).astype(jnp.int32)
  next_view = jnp.where(skill == VIEW, v.best_view, jnp.where(skill == GRASP, vg, vp)).astype(jnp.int32)
  value = jnp.where(manip, um, v.value)
  return Decision(skill, index, next_view, value, v.value, v.best_view.astype(jnp.int32),
                  v.best_follow_up.astype(jnp.int32), view_gains, push, push_u, grasp, grasp_u)
