r"""Grasp-proposer evaluation (``msmem evaluate grasps``): do the proposer's best grasps lift their objects?

`evaluate_grasps(proposer, preset, scenes, seed)` maps ``scenes`` seeded shelf scenes from a few views, lets the
grasp proposer offer candidates once, and executes the best of them in C MuJoCo. The geometric proposer and
FE-vMF see exactly the same scenes, views and beliefs, so their numbers can be compared. Per scene ``i``:

1. **scene** — scene seed ``s_i = seed + i``, sampled and settled by `eval.mapping.evaluation_scene` (the start
   scene of ``msmem run --seed s_i`` on the preset's own `SceneConfig`). Evaluation seeds lie below 1000
   (`mapping.TRAIN_SEED_START`); a run that reaches it warns.
2. **views** — ``V = view_count(s_i, views_range)`` views, ``V`` drawn uniformly in ``views_range`` (default
   ``(3, 10)``, App. C's range) by ``default_rng(SeedSequence([COUNT_ENTROPY, s_i])).integers(lo, hi + 1)``; the
   views themselves are `mapping.view_sequence` ``(s_i, V)``, the views ``msmem evaluate mapping --views V`` fuses
   on that scene. Both depend only on the scene's seed (`scene_views`).
3. **belief** — the agent starts from the prior and fuses the views with the preset's *geometric* σ_o through
   ``agent.update`` (the jitted step of `eval.mapping`, the episodes' σ_o code path), whatever the proposer.
4. **candidates** — one UGS step on that belief, the agent's own `agent.propose` of the ``grasp-only`` policy
   (no pushes) with an empty grasp buffer of ``capacity`` rows (default the preset's
   `EpisodeConfig.grasp_capacity`): FPP → proposer → FE-UMGF → executability in the belief. The key is
   ``fold_in(key(s_i), KEY_ENTROPY)``. The geometric proposer is the preset's (``proposer=None``); FE-vMF is a
   `models.fevmf.FEVMFProposer` with its weights as ``proposer_params``.
5. **execution** — the executable candidates (``valid``) are ranked by E[q] (``affordance``) descending, ties
   by candidate index, and the first ``top`` (default 10) are executed by `sim.skills.execute_grasp`, all from
   the **same start state**: the settled scene put back into C MuJoCo at rest (`physics.init_state`). Each
   grasp is its own `execute_grasp` call on one world, as in the episodes: nothing is executed after another
   grasp, and a batched call would pad every grasp's path to the longest one of the batch (the gripper then
   holds still for longer), which can change the outcome of a marginal grasp.
6. **success** of an executed grasp — `execute_grasp`'s ``success`` (an object held between both fingers,
   lifted and retracted entirely out of the shelf: `sim.skills._held_objects`, the success of a grasp in the
   episodes' `StepLog`) **and** no drop: no other object newly left the shelf
   (`metrics.dropped_objects` of the scene after the grasp and not of the start scene; the episodes count
   drops with the same function). ``lifted`` records `execute_grasp`'s flag alone, ``drops`` the new drops.
7. **graspable objects** — the objects of the settled scene with at least one collision-free ground-truth grasp
   (`data.scene_grasps.scene_ground_truth` with the preset's ``grasp_data`` config and the antipodal tables of
   `data.grasp_data.build_resources`, seed `ANTIPODAL_SEED`, cached in ``antipodal_cache``). The GT search
   keeps every free grasp it finds (``num_gt`` is lifted to ``max_checks · check_batch``, so nothing is
   subsampled away) within the config's ``candidate_rounds`` and ``max_checks``; its randomness is
   ``default_rng(SeedSequence([GT_ENTROPY, s_i]))``.

Metrics per scene (``per_scene``):

* ``success_at_1`` — the top-ranked executable grasp's success (0 or 1; 0 when nothing is executable, and the
  scene is then counted in the report's ``no_executable``).
* ``success_at_10`` — the fraction of the executed grasps (the first ``min(top, executable)``) that succeeded;
  0 when nothing is executable. With ``top`` ≠ 10 it is the success rate of the top ``top``.
* ``executable`` — executable candidates; ``executed`` — how many were executed.
* ``affordance_ece`` — the 10-bin ECE (`metrics.expected_calibration_error`) of the executed grasps' E[q] as the
  predicted probability of success against their success: bin ``b`` holds E[q] in ``(b/10, (b + 1)/10]``
  (bin 0 also 0). None without executed grasps.
* ``coverage`` — graspable objects with at least one successful executed grasp, over the graspable objects (None
  when none is graspable). A success on an object the GT search found no grasp for is not counted in the
  numerator; ``grasped_not_graspable`` says how many such objects there were.
* ``grasps`` — one row per executed grasp, in rank order: ``rank``, ``candidate``, ``affordance``,
  ``uncertainty``, ``success``, ``lifted``, ``drops``, ``slot`` (the removed object's scene slot, −1: none),
  and the executed pose ``pos``, ``rot`` (`robot.GraspPose`) and ``width`` (float32 values as floats: executing
  them again from the settled scene gives the same outcome).

The report's ``mean``: ``success_at_1``, ``success_at_10``, ``executable`` and ``coverage`` are means over the
scenes (coverage over the scenes that have a graspable object); ``affordance_ece`` pools every executed grasp
of the run.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import os
import shlex
import time
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax.eval.episodes import EpisodeConfig
from msmem_jax.eval.mapping import (TRAIN_SEED_START, check_count, evaluation_scene, json_ready, observation_programs,
                                    resolve_preset, view_sequence)
from msmem_jax.eval.metrics import dropped_objects, expected_calibration_error
from msmem_jax.eval import predictors as P
from msmem_jax.planner import agent as A
from msmem_jax.robot.motion import GraspPose
from msmem_jax.sim import physics as phys
from msmem_jax.sim import skills as sk
from msmem_jax.sim.library import default_library
from msmem_jax.sim.mjcf import ModelConfig
from msmem_jax.sim.types import Scene

logger = logging.getLogger(__name__)

__all__ = [
    "ANTIPODAL_CACHE", "ANTIPODAL_SEED", "COUNT_ENTROPY", "ECE_BINS", "GT_ENTROPY", "KEY_ENTROPY", "PROPOSERS",
    "TOP", "VIEWS_RANGE", "evaluate_grasps", "execute_ranked", "graspable_objects", "rank_executable",
    "resolve_proposer", "scene_views", "view_count", "write_report"
]

PROPOSERS = ("geometric", "fevmf")
#: Executed grasps per scene (``--top``).
TOP = 10
ECE_BINS = 10
#: Views per scene are drawn uniformly in this closed range (App. C's 3–10 views of the grasp data).
VIEWS_RANGE = (3, 10)
#: Entropy words that separate this evaluation's draws from every other use of a scene's seed ("grv", "grk",
#: "grg" in ASCII): the number of views, the UGS key, the ground-truth search.
COUNT_ENTROPY = 0x677276
KEY_ENTROPY = 0x67726B
GT_ENTROPY = 0x677267
#: Seed of the antipodal tables (the grasp-data job's default seed, so its cached tables are reused).
ANTIPODAL_SEED = 0
#: Where the antipodal tables are cached by default (computing them takes minutes once per preset).
ANTIPODAL_CACHE = os.path.join(os.path.expanduser("~"), ".cache", "msmem_jax", "antipodal")


# ----------------------------------------------------------------------------------------- the rules
def _views_range(views_range) -> tuple[int, int]:
  try:
    lo, hi = views_range
  except (TypeError, ValueError):
    raise ValueError(f"views_range must be a (low, high) pair of integers, got {views_range!r}") from None
  if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) for v in (lo, hi)) or not 1 <= lo <= hi:
    raise ValueError(f"views_range must be integers with 1 <= low <= high, got {views_range!r}")
  return int(lo), int(hi)


def view_count(scene_seed: int, views_range=VIEWS_RANGE) -> int:
  """How many views scene ``scene_seed`` is observed from: uniform in the closed ``views_range`` by
  ``default_rng(SeedSequence([COUNT_ENTROPY, scene_seed]))`` (module docstring, item 2)."""
  lo, hi = _views_range(views_range)
  if isinstance(scene_seed, bool) or int(scene_seed) != scene_seed or scene_seed < 0:
    raise ValueError(f"scene_seed must be a non-negative integer, got {scene_seed!r}")
  rng = np.random.default_rng(np.random.SeedSequence([COUNT_ENTROPY, int(scene_seed)]))
  return int(rng.integers(lo, hi + 1))


def scene_views(scene_seed: int, views_range, pool_size: int) -> np.ndarray:
  """The ``(V,)`` int32 pool views of scene ``scene_seed`` in the order observed: `mapping.view_sequence` of
  ``V = view_count(scene_seed, views_range)`` views."""
  return view_sequence(scene_seed, view_count(scene_seed, views_range), pool_size)


def rank_executable(affordance, valid, top: int) -> np.ndarray:
  """Indices of the first ``top`` executable candidates (``valid``) by ``affordance`` descending, ties by
  index."""
  aff, ok = np.asarray(affordance, np.float64), np.asarray(valid, bool)
  idx = np.flatnonzero(ok)
  return idx[np.argsort(-aff[idx], kind="stable")][:int(top)]


def execute_ranked(scene: Scene, pos, rot, width, config: EpisodeConfig, library=None) -> list[dict]:
  """Execute grasps ``pos (G, 3)``, ``rot (G, 3, 3)``, ``width (G,)`` each from the settled ``scene`` (one
  `execute_grasp` call per grasp on the same start state, `physics.init_state` at rest) and score them (module
  docstring, item 6).

  Returns:
    One dict per grasp: ``success`` (lifted and no new drop), ``lifted`` (`execute_grasp`'s success), ``drops``
    (objects that newly left the shelf) and ``slot`` (the removed object's slot, −1: none).
  """
  pos, rot, width = (np.asarray(x, np.float32) for x in (pos, rot, width))
  library = library or default_library()
  start = phys.init_state(scene, library, config.shelf, config=ModelConfig(gripper=config.gripper))
  before = np.asarray(dropped_objects(scene, config.shelf))
  out = []
  for j in range(len(width)):
    # one world per call, as in the episodes: a batched call pads every path to the longest one, so a grasp's
    # outcome would depend on the grasps executed beside it
    pose = GraspPose(jnp.asarray(pos[j]), jnp.asarray(rot[j]), jnp.asarray(width[j]), jnp.asarray(False))
    res = sk.execute_grasp(start, pose, config.skill, warn=False)
    for problem in res.report.problems():
      logger.info("execute_grasp (grasp %d): %s", j, problem)
    new = np.asarray(dropped_objects(res.state.scene(0), config.shelf)) & ~before
    lifted = bool(res.success[0])
    out.append(dict(success=lifted and not new.any(), lifted=lifted, drops=int(new.sum()), slot=int(res.held[0])))
  return out


def graspable_objects(scene: Scene, preset, scene_seed: int, cache_dir: str | None = ANTIPODAL_CACHE) -> list[int]:
  """The sorted scene slots of ``scene``'s objects with at least one collision-free ground-truth grasp (module
  docstring, item 7)."""
  from msmem_jax.data.grasp_data import build_resources  # pylint: disable=import-outside-toplevel
  from msmem_jax.data.scene_grasps import scene_ground_truth  # pylint: disable=import-outside-toplevel

  gcfg = preset.grasp_data
  most = gcfg.max_checks * gcfg.check_batch
  gcfg = dataclasses.replace(gcfg, num_gt=(most, most))  # keep every free grasp found: none is subsampled away
  library = default_library()
  res = build_resources(ANTIPODAL_SEED, gcfg, library, preset.episode.shelf, cache_dir=cache_dir or None)
  rng = np.random.default_rng(np.random.SeedSequence([GT_ENTROPY, int(scene_seed)]))
  gt, _ = scene_ground_truth(scene, res.table, rng, gcfg, library, preset.episode.shelf)
  return sorted(int(s) for s in np.unique(gt.slot))


# ------------------------------------------------------------------------------------------ proposers
def resolve_proposer(proposer, checkpoint, config: EpisodeConfig):
  """``(name, static proposer or None, params, checkpoint record or None)``: `eval.predictors.resolve_proposer`
  for the episode configuration ``config`` (its grid and its UGS hypothesis count), with a missing checkpoint
  raised as `FileNotFoundError` (the message says how to train one).

  Raises:
    FileNotFoundError: ``"fevmf"`` and no checkpoint at ``checkpoint`` (None: none ships for the grid).
    ValueError: an unknown choice, a checkpoint with the geometric proposer or with a pair, an FE-vMF of another
      grid.
  """
  if isinstance(proposer, tuple) and len(proposer) == 2 and not callable(proposer[0]):
    raise ValueError(f"proposer: the static part of the pair must be callable, got {type(proposer[0]).__name__}")
  try:
    return P.resolve_proposer(proposer, checkpoint, config)
  except P.CheckpointMissing as e:
    raise FileNotFoundError(str(e)) from None


# --------------------------------------------------------------------------------------- evaluation
@functools.lru_cache(maxsize=8)
def _propose_program(cfg: EpisodeConfig, n_classes: int):
  """The jitted UGS step of the agent (`agent.propose` of the grasp-only policy): its grasp candidates."""
  acfg = cfg.agent("grasp-only", n_classes)  # UGS only: no push candidates

  def propose(state, key, params, pools):
    return A.propose(state, key, params, acfg, pools)[1].grasps

  return jax.jit(propose)


def _ece(affordance, success, n_bins: int):
  if not len(affordance):
    return None
  x = float(expected_calibration_error(np.asarray(affordance, np.float32), np.asarray(success, bool), n_bins))
  return x if math.isfinite(x) else None


def _command(name, preset, scenes, seed, top, views_range, capacity, checkpoint, belief="geometric") -> str:
  argv = ["msmem", "evaluate", "grasps", "--proposer", name, "--preset", preset, "--scenes", str(scenes), "--seed",
          str(seed), "--top", str(top), "--views-range", str(views_range[0]), str(views_range[1])]
  if belief != "geometric":
    argv += ["--belief", belief]
  if capacity is not None:
    argv += ["--capacity", str(capacity)]
  if checkpoint is not None:
    argv += ["--checkpoint", str(checkpoint)]
  return shlex.join(argv)


def evaluate_grasps(proposer="geometric", preset="tiny", scenes: int = 1, seed: int = 0, *,
                    checkpoint: str | None = None, views_range=VIEWS_RANGE, top: int = TOP,
                    capacity: int | None = None, antipodal_cache: str | None = ANTIPODAL_CACHE,
                    progress: bool = True, command: str | None = None, n_bins: int = ECE_BINS,
                    belief: str = "geometric", belief_checkpoint: str | None = None) -> dict[str, Any]:
  """Propose grasps once per seeded scene and execute the best from the settled start (module docstring).

  Args:
    proposer: ``"geometric"``, ``"fevmf"`` or a ``(static proposer, params)`` pair (`resolve_proposer`), e.g.
      ``models.fevmf.fevmf_proposer(FEVMF(...), FEVMFProposerConfig(...), grid)`` with random weights, ``grid``
      the one UGS plans on (``EpisodeConfig.grasp_planning_grid``).
    preset: a preset name of `msmem_jax.configs` or a `configs.Preset`.
    scenes: number of scenes; scene ``i`` has seed ``seed + i``.
    seed: the first scene's seed (evaluation: ``seed + scenes ≤ 1000``; a warning otherwise).
    checkpoint: the FE-vMF checkpoint (None: the shipped one).
    views_range: ``(low, high)`` views per scene, drawn per scene (`view_count`).
    top: grasps executed per scene at most (the best executable ones).
    capacity: the grasp buffer's capacity, i.e. the UGS candidates (None: the preset's ``grasp_capacity``;
      tiny has 4, so raise it to execute 10).
    antipodal_cache: folder of the antipodal tables of the ground truth ('' or None: not cached on disk).
    progress: a tqdm bar over the scenes.
    command: the command line to record (None: the equivalent ``msmem evaluate grasps`` line).
    n_bins: the ECE's bins.
    belief: which σ_o builds the belief the proposer and the executability check see: ``"geometric"`` (the
      preset's rule, item 3 of the module docstring) or ``"learned"`` (the observation CNABU, as in the learned
      system's episodes).
    belief_checkpoint: the learned σ_o's checkpoint (None: the one shipped for the preset's grid).

  Returns:
    The report: ``command``, ``preset``, ``proposer``, ``belief``, ``scenes``, ``seed``, ``seeds``, ``top``, ``capacity``,
    ``views_range``, ``checkpoint`` (None for the geometric proposer, else `resolve_proposer`'s record),
    ``mean``, ``per_scene`` (module docstring; per scene also ``scene_index``, ``seed``, ``views``, ``objects``,
    ``graspable``, ``graspable_objects``, ``grasped_objects`` and ``no_executable``), ``no_executable`` (scenes
    without an executable candidate), ``executed`` (grasps in all), ``ece_bins``, ``rules``, ``antipodal``,
    ``backend`` and ``seconds``.

  Raises:
    ValueError: bad arguments.
    FileNotFoundError: ``"fevmf"`` without a checkpoint (`resolve_proposer`).
  """
  t0 = time.perf_counter()
  scenes, seed, n_bins = check_count("scenes", scenes, 1), check_count("seed", seed, 0), check_count("n_bins", n_bins, 1)
  top = check_count("top", top, 1)
  views_range = _views_range(views_range)
  chosen = resolve_preset(preset)
  base: EpisodeConfig = chosen.episode
  if capacity is not None:
    base = dataclasses.replace(base, grasp_capacity=check_count("capacity", capacity, 1))
  pool_size = int(base.pools().views.num_views)
  if views_range[1] > pool_size:
    raise ValueError(f"views_range must lie within the pool's {pool_size} views, got {views_range!r}")
  name, static, params, record = resolve_proposer(proposer, checkpoint, base)
  if seed + scenes > TRAIN_SEED_START:
    warnings.warn(
        f"scene seeds {seed}..{seed + scenes - 1} reach {TRAIN_SEED_START}+, the seeds of training data; "
        f"evaluate on seeds below {TRAIN_SEED_START}", stacklevel=2)
  cfg = dataclasses.replace(base, proposer=static)
  library = default_library()
  n_classes = library.n_classes
  pools = cfg.pools()
  poses = pools.views.poses
  # mapping's σ_o step with the preset's geometric σ_o (its configuration without the proposer, which σ_o does not
  # use: one compiled step for every proposer), or with the learned one
  if belief not in ("geometric", "learned"):
    raise ValueError(f"belief must be 'geometric' or 'learned', got {belief!r}")
  if belief_checkpoint is not None and belief != "learned":
    raise ValueError("belief_checkpoint applies to belief='learned' only")
  obs_cfg, obs_params, belief_record = base, None, None
  if belief == "learned":
    try:
      _, sigma_o, obs_params, belief_record = P.resolve_predictor("learned", belief_checkpoint, base, updates=False)
    except P.CheckpointMissing as e:
      raise FileNotFoundError(str(e)) from None
    obs_cfg = dataclasses.replace(base, predictor=sigma_o)
  acfg, observe, _ = observation_programs(obs_cfg, n_classes)
  propose = _propose_program(cfg, n_classes)
  agent_params = A.AgentParams(None, params)
  per_scene, pooled_aff, pooled_ok = [], [], []
  bar = None
  if progress:
    from tqdm.auto import tqdm  # pylint: disable=import-outside-toplevel

    bar = tqdm(total=scenes, desc=f"grasps ({name}, {chosen.name}, top {top})", unit="scene", dynamic_ncols=True)
  for i in range(scenes):
    s = seed + i
    scene = evaluation_scene(s, chosen)
    seq = scene_views(s, views_range, pool_size)
    state = A.init_state(acfg, pool_size)
    for v in seq:
      state = observe(state, jnp.asarray(v, jnp.int32), scene, obs_params, poses)
    key = jax.random.fold_in(jax.random.key(s), KEY_ENTROPY)
    cands = jax.tree.map(np.asarray, propose(state, key, agent_params, pools))
    ranked = rank_executable(cands.affordance, cands.valid, top)
    outcomes = execute_ranked(scene, cands.pos[ranked], cands.rot[ranked], cands.width[ranked], cfg, library)
    rows = [dict(rank=r, candidate=int(c), affordance=float(cands.affordance[c]),
                 uncertainty=float(cands.uncertainty[c]), **o, pos=[float(x) for x in cands.pos[c]],
                 rot=[[float(x) for x in line] for line in cands.rot[c]], width=float(cands.width[c]))
            for r, (c, o) in enumerate(zip(ranked, outcomes))]
    graspable = graspable_objects(scene, chosen, s, antipodal_cache)
    grasped = sorted({r["slot"] for r in rows if r["success"]})
    ok = [r["success"] for r in rows]
    aff = [r["affordance"] for r in rows]
    pooled_aff += aff
    pooled_ok += ok
    hit = set(grasped) & set(graspable)
    row = dict(scene_index=i, seed=s, views=[int(v) for v in seq], objects=int(np.sum(np.asarray(scene.valid))),
               executable=int(np.sum(cands.valid)), executed=len(rows), no_executable=not rows,
               success_at_1=float(ok[0]) if rows else 0.0, success_at_10=float(np.mean(ok)) if rows else 0.0,
               affordance_ece=_ece(aff, ok, n_bins),
               coverage=len(hit) / len(graspable) if graspable else None, graspable=len(graspable),
               graspable_objects=graspable, grasped_objects=grasped,
               grasped_not_graspable=len(set(grasped) - set(graspable)), grasps=rows)
    per_scene.append(row)
    logger.info("scene %d (seed %d): %d views, %d executable, %d executed, success@1 %.0f, success@%d %.3f", i, s,
                len(seq), row["executable"], row["executed"], row["success_at_1"], top, row["success_at_10"])
    if bar is not None:
      bar.update(1)
      bar.set_postfix(exe=row["executable"], s1=row["success_at_1"], s10=f"{row['success_at_10']:.2f}")
  if bar is not None:
    bar.close()
  cover = [r["coverage"] for r in per_scene if r["coverage"] is not None]
  mean = dict(success_at_1=float(np.mean([r["success_at_1"] for r in per_scene])),
              success_at_10=float(np.mean([r["success_at_10"] for r in per_scene])),
              executable=float(np.mean([r["executable"] for r in per_scene])),
              affordance_ece=_ece(pooled_aff, pooled_ok, n_bins), coverage=float(np.mean(cover)) if cover else None)
  rules = dict(
      views=(f"V = default_rng(SeedSequence([{COUNT_ENTROPY:#x}, s])).integers({views_range[0]}, "
             f"{views_range[1] + 1}); views = msmem evaluate mapping's view_sequence(s, V)"),
      candidates=(f"one UGS step (agent.propose, grasp-only) on the {belief} belief with an empty buffer of "
                  f"{cfg.grasp_capacity}; key fold_in(key(s), {KEY_ENTROPY:#x})"),
      execution=(f"the top {top} valid candidates by E[q], each alone (one execute_grasp call) from the settled "
                 "scene (physics.init_state, at rest)"),
      success="execute_grasp success (held, lifted, out of the shelf) and no object newly dropped",
      graspable=(f"objects with >= 1 collision-free ground-truth grasp (scene_ground_truth, preset grasp_data, "
                 f"every free grasp kept; rng SeedSequence([{GT_ENTROPY:#x}, s]))"))
  return dict(
      command=command if command is not None else _command(name, chosen.name, scenes, seed, top, views_range,
                                                           capacity, checkpoint, belief),
      preset=chosen.name, proposer=name, belief=belief, belief_checkpoint=belief_record, scenes=scenes, seed=seed,
      seeds=[seed + i for i in range(scenes)], top=top,
      capacity=int(cfg.grasp_capacity), views_range=list(views_range), checkpoint=record, mean=mean,
      per_scene=per_scene, no_executable=sum(r["no_executable"] for r in per_scene),
      executed=len(pooled_ok), ece_bins=n_bins, rules=rules,
      antipodal=dict(cache=os.path.abspath(antipodal_cache) if antipodal_cache else None, seed=ANTIPODAL_SEED),
      backend=jax.default_backend(), seconds=round(time.perf_counter() - t0, 3))


# ---------------------------------------------------------------------------------------------- calibration
#: The scene seeds FE-vMF's affordance calibration is fitted on (training range: ≥ 1000, unlike every evaluation).
CALIBRATION_SEED = 1000


def fit_affordance_calibration(affordance, success, l2: float = 1e-3, iterations: int = 50) -> dict:
  """Platt scaling of E[q] against executed-grasp success: the logistic regression ``P(success) = σ(a · logit q
  + c)`` by Newton's method (a small L2 penalty keeps it finite on separable data), returned as the proposer's
  ``affordance_temperature = 1 / a`` and ``affordance_bias = −c / a`` (`models.fevmf.calibrate_affordance`), with
  the pooled 10-bin ECE before and after.

  Raises:
    ValueError: fewer than 2 grasps, or all of one outcome; a fit whose slope is not positive (E[q] that does
      not rank successes above failures cannot be calibrated monotonically).
  """
  q = np.clip(np.asarray(affordance, np.float64), 1e-6, 1 - 1e-6)
  y = np.asarray(success, np.float64)
  if q.shape != y.shape or q.ndim != 1 or len(q) < 2 or y.min() == y.max():
    raise ValueError(f"affordance calibration needs ≥ 2 executed grasps with both outcomes, got {len(q)} grasps, "
                     f"{int(y.sum())} successful")
  x = np.log(q) - np.log1p(-q)
  feats = np.stack([x, np.ones_like(x)], 1)
  w = np.zeros(2)
  for _ in range(int(iterations)):
    p = 1.0 / (1.0 + np.exp(-feats @ w))
    grad = feats.T @ (p - y) + l2 * w
    hess = feats.T @ (feats * (p * (1 - p))[:, None]) + l2 * np.eye(2)
    w = w - np.linalg.solve(hess, grad)
  a, c = float(w[0]), float(w[1])
  if not a > 1e-6:
    raise ValueError(f"the affordance does not rank successes above failures (fitted slope {a:.3g}); no monotone "
                     "calibration")
  temperature, bias = 1.0 / a, -c / a
  after = 1.0 / (1.0 + np.exp(-(x - bias) / temperature))
  return dict(affordance_temperature=temperature, affordance_bias=bias, grasps=int(len(q)),
              successful=int(y.sum()), ece_before=_ece(q, y.astype(bool), 10), ece_after=_ece(after, y.astype(bool), 10))


def calibration_report(checkpoint=None, preset="small", scenes: int = 20, seed: int = CALIBRATION_SEED, top: int = 10,
                       antipodal_cache=ANTIPODAL_CACHE, progress: bool = True) -> dict:
  """Fit the affordance calibration of an FE-vMF checkpoint (`fit_affordance_calibration`) on the grasps
  `evaluate_grasps` executes in ``scenes`` scenes from ``seed`` (training range), with every threshold on E[q]
  off (the proposer's, FE-UMGF's and UGS's ``min_affordance`` 0, the checkpoint's own calibration not applied), so
  that the best-ranked grasps of every scene are executed whatever their raw E[q]. Returns the fit with the
  ``seeds``, the ``checkpoint`` record and the executed ``pairs`` of (E[q], success).
  """
  chosen = resolve_preset(preset)
  ugs = dataclasses.replace(chosen.episode.ugs, min_affordance=0.0,
                            fusion=dataclasses.replace(chosen.episode.ugs.fusion, min_affordance=0.0))
  chosen = dataclasses.replace(chosen, episode=dataclasses.replace(chosen.episode, ugs=ugs))
  _, static, params, record = resolve_proposer("fevmf", checkpoint, chosen.episode)
  raw = dataclasses.replace(static.config, min_affordance=0.0, affordance_temperature=1.0, affordance_bias=0.0)
  static = dataclasses.replace(static, config=raw)  # every threshold off, the checkpoint's own calibration not applied
  with warnings.catch_warnings():  # training-range seeds, on purpose
    warnings.simplefilter("ignore")
    report = evaluate_grasps((static, params), chosen, scenes, seed, top=top, antipodal_cache=antipodal_cache,
                             progress=progress)
  pairs = [(g["affordance"], bool(g["success"])) for r in report["per_scene"] for g in r["grasps"]]
  fit = fit_affordance_calibration([a for a, _ in pairs], [ok for _, ok in pairs])
  return dict(fit, seeds=report["seeds"], preset=chosen.name, pairs=pairs, checkpoint=record)


def write_report(report: dict, json_path: str) -> str:
  """Write ``report`` (from `evaluate_grasps`) to ``json_path`` atomically (a temporary file in its folder,
  then renamed; NaN written as null). Returns ``json_path``."""
  folder = os.path.dirname(os.path.abspath(json_path))
  os.makedirs(folder, exist_ok=True)
  tmp = f"{json_path}.tmp-{os.getpid()}"
  try:
    with open(tmp, "w", encoding="utf-8") as f:
      json.dump(json_ready(report), f, indent=2, allow_nan=False)
      f.write("\n")
    os.replace(tmp, json_path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)
  return json_path
