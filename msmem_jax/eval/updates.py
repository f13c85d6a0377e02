r"""Push and grasp update evaluation (``msmem evaluate predictors``): how well does σ_p / σ_g predict the belief
after an executed manipulation?

`evaluate_updates(skill, predictor, preset, actions, seed)` draws ``actions`` held-out manipulations, each built
exactly like an example of ``msmem generate actions`` (`data.action_data.make_examples`): a seeded dense scene of
the preset, settled; the agent's belief after 1–9 random views fused by the shipped learned σ_o of the grid (the
geometric σ_o where none ships); one of the agent's own valid candidates of the skill, drawn uniformly; the
candidate executed in C MuJoCo; the ground truth before and after. Action ``i`` uses the key ``key(seed + i)``
(no data job uses such keys: their examples use ``fold_in(key(job seed), j)``); evaluation seeds lie below 1000.
**Grasps count only when they succeed** (σ_g is the belief after a successful grasp: the agent applies it only
then, `planner.agent.update`); failed grasps are skipped (``skipped`` in the report) and the draw goes on with
``seed + i + 1`` until ``actions`` grasps succeeded. Every push counts.

The predictor under test gets the pre-action belief and the action's own arguments — ``predictor.push(params,
belief, start_xy, end_xy, swept, grid)`` or ``predictor.grasp(params, belief, center_xy, swept, grid)`` — and its
prediction is scored against the true post-action map. The learned and the geometric predictor see the same
actions and beliefs (the draw does not depend on the predictor), so their numbers compare directly.

Metrics per action (``per_action``), ``E`` the expected occupancy α/(α + β):

* ``changed_iou`` — IoU of the predicted against the true changed voxels. A voxel is *believed occupied* when
  ``E > 0.5`` (the prior 0.5 is not occupied); predicted changed = believed occupied after the prediction XOR
  before it; true changed = occupied in the ground truth after XOR before. 1 when both sets are empty.
* ``occupancy_miou_after`` — the 2-class occupancy mIoU of the prediction against the true map after the action
  (`metrics.occupancy_iou`; voxels with ``E ≥ 0.5`` count as occupied, so unresolved space is not claimed free:
  the convention of the episodes' logs and Table I).
* ``semantic_miou_after`` — semantic mIoU of the prediction's class map (argmax of the Dirichlet) against the true
  class map after (`metrics.semantic_iou`, classes present in either).
* for reference, ``occupancy_miou_before`` and ``semantic_miou_before``: the same scores of the belief *before*
  the action against the map after (what predicting "nothing changes" would score), and the sizes of the true and
  predicted changes (``true_changed``, ``predicted_changed`` voxels).

The report's ``mean`` holds the means over the actions.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import shlex
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax.belief import Belief, estimated_class, expected_occupancy
from msmem_jax.eval.metrics import occupancy_iou, semantic_iou
from msmem_jax.planner.predictors import GeometricPredictor

logger = logging.getLogger(__name__)

__all__ = ["METRICS", "PREDICTORS", "changed_iou", "changed_voxels", "evaluate_updates", "resolve_update_predictor",
           "score_prediction", "write_report"]

PREDICTORS = ("learned", "geometric")
#: The metrics averaged in the report's ``mean``.
METRICS = ("changed_iou", "occupancy_miou_after", "semantic_miou_after", "occupancy_miou_before",
           "semantic_miou_before", "true_changed", "predicted_changed")
#: Evaluation seeds lie below this (the training range of the data jobs starts there).
TRAIN_SEED_START = 1000
#: Grasp draws per requested grasp before the evaluation gives up (a preset whose grasps almost never succeed).
MAX_DRAWS_PER_ACTION = 8


# -------------------------------------------------------------------------------------------- metrics
def changed_voxels(before, after, threshold: float = 0.5) -> np.ndarray:
  """Voxels whose occupied state differs between two occupancy maps: bool maps, or expected occupancies
  (occupied ⇔ ``> threshold``)."""
  def occ(x):
    x = np.asarray(x)
    return x if x.dtype == bool else x > threshold

  return occ(before) != occ(after)


def changed_iou(predicted, true) -> float:
  """IoU of two bool change masks (1.0 when both are empty)."""
  p, t = np.asarray(predicted, bool), np.asarray(true, bool)
  union = int(np.sum(p | t))
  return 1.0 if union == 0 else float(np.sum(p & t)) / union


def score_prediction(before: Belief, predicted: Belief, example: dict, n_classes: int) -> dict[str, float]:
  """The per-action metrics (module docstring) of ``predicted`` for an action example (`data.action_data` keys:
  ``gt_occupancy_before/after``, ``gt_class_after``)."""
  e_before = np.asarray(expected_occupancy(before))
  e_pred = np.asarray(expected_occupancy(predicted))
  true = changed_voxels(example["gt_occupancy_before"], example["gt_occupancy_after"])
  pred = changed_voxels(e_before, e_pred)
  gt_occ, gt_cls = example["gt_occupancy_after"], example["gt_class_after"]

  def maps(b: Belief, e):
    occ = occupancy_iou(e >= 0.5, gt_occ)
    sem = semantic_iou(estimated_class(b), gt_cls, n_classes)
    return float(occ.miou), float(sem.miou)

  occ_after, sem_after = maps(predicted, e_pred)
  occ_before, sem_before = maps(before, e_before)
  return dict(changed_iou=changed_iou(pred, true), occupancy_miou_after=occ_after, semantic_miou_after=sem_after,
              occupancy_miou_before=occ_before, semantic_miou_before=sem_before, true_changed=int(true.sum()),
              predicted_changed=int(pred.sum()))


# ------------------------------------------------------------------------------------------ predictors
def resolve_update_predictor(skill: str, predictor, checkpoint, config):
  """``(name, static predictor, params, checkpoint record or None)`` of the σ_p / σ_g under test.

  Args:
    skill: ``"push"`` or ``"grasp"``.
    predictor: ``"geometric"`` (the preset's `GeometricPredictor`; where ``config``'s predictor is a learned one,
      the rule it holds as ``geometric``), ``"learned"`` (the σ_p / σ_g checkpoint
      ``checkpoint``, None: the one shipped for the grid) or a ``(static predictor, params)`` pair.
    checkpoint: the learned network's checkpoint folder.
    config: the preset's `EpisodeConfig`.

  Raises:
    FileNotFoundError: ``"learned"`` and no checkpoint (none given, none ships for the grid and skill).
    ValueError: an unknown choice, or a checkpoint with the geometric predictor.
  """
  from msmem_jax.eval import predictors as P  # pylint: disable=import-outside-toplevel

  if isinstance(predictor, tuple):
    if len(predictor) != 2 or checkpoint is not None:
      raise ValueError("predictor must be 'geometric', 'learned' or a (predictor, params) pair (without checkpoint)")
    return "learned", predictor[0], predictor[1], None
  if predictor == "geometric":
    if checkpoint is not None:
      raise ValueError("checkpoint applies to the learned predictor only (predictor='learned')")
    rule = config.predictor
    if not isinstance(rule, GeometricPredictor):  # a learned predictor (the beliefs' σ_o) keeps its rule beside it
      rule = getattr(rule, "geometric", None)
      if not isinstance(rule, GeometricPredictor):
        raise ValueError(f"the configuration's predictor ({type(config.predictor).__name__}) has no geometric rule")
    return "geometric", rule, None, None
  if predictor != "learned":
    raise ValueError(f"predictor must be one of {PREDICTORS} or a (predictor, params) pair, got {predictor!r}")
  try:
    pred, params, record = P.load_action_update(skill, checkpoint, config.grid)
  except P.CheckpointMissing as e:
    raise FileNotFoundError(str(e)) from None
  return "learned", pred, params, record


@functools.lru_cache(maxsize=8)
def _update_program(skill: str, predictor, grid):
  if skill == "push":
    return jax.jit(lambda params, belief, ex: predictor.push(params, belief, ex["start_xy"], ex["end_xy"], ex["swept"],
                                                              grid))
  return jax.jit(lambda params, belief, ex: predictor.grasp(params, belief, ex["center_xy"], ex["swept"], grid))


def _command(skill, name, preset, actions, seed, checkpoint) -> str:
  argv = ["msmem", "evaluate", "predictors", "--skill", skill, "--predictor", name, "--preset", preset, "--actions",
          str(actions), "--seed", str(seed)]
  if checkpoint is not None:
    argv += ["--checkpoint", str(checkpoint)]
  return shlex.join(argv)


def evaluate_updates(skill: str = "push", predictor="geometric", preset: str = "small", actions: int = 20,
                     seed: int = 600, *, checkpoint: str | None = None, batch: int = 5, progress: bool = True,
                     command: str | None = None) -> dict[str, Any]:
  """Score σ_p / σ_g on ``actions`` held-out executed manipulations (module docstring).

  Args:
    skill: ``"push"`` or ``"grasp"``.
    predictor: ``"learned"``, ``"geometric"`` or a ``(static predictor, params)`` pair (`resolve_update_predictor`).
    preset: a preset name of `msmem_jax.configs`.
    actions: held-out actions scored (grasps: successful ones).
    seed: action ``i`` is drawn from ``key(seed + i)``; evaluation seeds stay below 1000 (a warning otherwise).
    checkpoint: the learned σ_p / σ_g checkpoint (None: the shipped one).
    batch: actions drawn in lockstep (the draw does not depend on it).
    progress: a tqdm bar over the actions.
    command: the command line to record (default: the equivalent ``msmem evaluate predictors`` line).

  Returns:
    The report: ``skill``, ``predictor``, ``preset``, ``actions``, ``seed``, ``mean`` and ``per_action`` (module
    docstring), ``skipped`` (failed grasps drawn), ``checkpoint`` (record), ``data`` (the σ_o and proposer
    checkpoints of the beliefs and candidates), ``command``, ``seconds``.

  Raises:
    ValueError: a bad skill, predictor, count or seed.
    FileNotFoundError: the learned predictor has no checkpoint.
    RuntimeError: too few grasps succeeded within ``MAX_DRAWS_PER_ACTION · actions`` draws.
  """
  from msmem_jax.data import action_data as ad  # pylint: disable=import-outside-toplevel
  from msmem_jax.sim.library import default_library  # pylint: disable=import-outside-toplevel

  if skill not in ad.SKILLS:
    raise ValueError(f"skill must be one of {ad.SKILLS}, got {skill!r}")
  for name, v, lo in (("actions", actions, 1), ("seed", seed, 0), ("batch", batch, 1)):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
      raise ValueError(f"{name} must be an integer ≥ {lo}, got {v!r}")
  t0 = time.perf_counter()
  data_cfg = ad.ActionDataConfig(skill=skill, preset=preset, num_samples=actions,
                                 predictor="learned" if _ships_sigma_o(preset) else "geometric")
  res = ad.build_resources(data_cfg)
  grid = res.episode.grid
  name, pred, params, record = resolve_update_predictor(skill, predictor, checkpoint, res.episode)
  program = _update_program(skill, pred, grid)
  n_classes = default_library().n_classes
  if seed + actions > TRAIN_SEED_START:
    logger.warning("seeds %d..%d reach the training range (>= %d)", seed, seed + actions - 1, TRAIN_SEED_START)
  bar = None
  if progress:
    from tqdm import tqdm  # pylint: disable=import-outside-toplevel

    bar = tqdm(total=actions, desc=f"{name} sigma_{skill[0]}", unit="action")
  rows, skipped, nxt = [], 0, 0
  keys_fn = lambda i: jax.random.key(seed + i)  # noqa: E731
  while len(rows) < actions:
    if nxt >= MAX_DRAWS_PER_ACTION * actions:
      raise RuntimeError(f"only {len(rows)} of {actions} {skill}s succeeded in {nxt} draws")
    idx = list(range(nxt, nxt + batch))
    nxt += batch
    for i, ex in zip(idx, ad.make_examples([keys_fn(i) for i in idx], [seed + i for i in idx], res)):
      if len(rows) == actions:
        break
      if skill == "grasp" and not bool(ex["success"]):
        skipped += 1
        continue
      before = Belief(jnp.asarray(ex["occupancy"]), jnp.asarray(ex["semantic"]))
      args = {k: jnp.asarray(ex[k]) for k in ("start_xy", "end_xy", "center_xy", "swept")}
      after = jax.tree.map(np.asarray, program(params, before, args))
      row = dict(seed=seed + i, success=bool(ex["success"]), moved=int(np.sum(ex["moved"])),
                 num_views=int(ex["num_views"]), attempt=int(ex["attempt"]),
                 **score_prediction(before, after, ex, n_classes))
      rows.append(row)
      if bar is not None:
        bar.update(1)
        bar.set_postfix(changed_iou=f"{np.mean([r['changed_iou'] for r in rows]):.3f}")
  if bar is not None:
    bar.close()
  mean = {k: float(np.mean([r[k] for r in rows])) for k in METRICS}
  return dict(skill=skill, predictor=name, preset=preset, actions=actions, seed=seed, mean=mean, per_action=rows,
              skipped=skipped, checkpoint=record, data=res.records,
              command=command or _command(skill, name, preset, actions, seed, checkpoint),
              seconds=time.perf_counter() - t0)


def _ships_sigma_o(preset: str) -> bool:
  from msmem_jax import configs  # pylint: disable=import-outside-toplevel
  from msmem_jax.eval import predictors as P  # pylint: disable=import-outside-toplevel

  return P.shipped_checkpoint(configs.get(preset).grid) is not None


def write_report(report: dict, json_path: str) -> str:
  """Write ``report`` to ``json_path`` atomically (`io.atomic_write`; NaN as null; the folder is created).
  Returns ``json_path``."""
  from msmem_jax.eval.mapping import json_ready  # pylint: disable=import-outside-toplevel
  from msmem_jax.io import atomic_write  # pylint: disable=import-outside-toplevel

  os.makedirs(os.path.dirname(os.path.abspath(json_path)), exist_ok=True)
  return atomic_write(json_path, (json.dumps(json_ready(report), indent=2, allow_nan=False) + "\n").encode())
