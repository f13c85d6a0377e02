r"""View-only mapping evaluation (``msmem evaluate mapping``): how good is the belief a σ_o builds from V views?

`evaluate_mapping(predictor, preset, scenes, seed, views)` maps ``scenes`` seeded shelf scenes from views alone (no
pushes, no grasps) and scores the final belief against the ground truth. The geometric and the learned σ_o see
exactly the same scenes and views, so their numbers can be compared. Per scene ``i``:

1. **scene** — scene seed ``s_i = seed + i``. The scene is sampled from the first half of
   ``jax.random.split(jax.random.key(s_i))`` with the preset's `SceneConfig`, and settled in C MuJoCo for the
   preset's ``settle_time`` (`evaluation_scene`). This is the start scene of ``msmem run --seed s_i`` (the same
   rule as `eval.episodes.run_episodes`). Evaluation seeds lie below 1000; training data use seeds ≥ 1000
   (`msmem_jax.data.map_data`, SEEDS).
2. **ground truth** — `sim.groundtruth.ground_truth` on the preset's grid.
3. **views** — ``V`` distinct views of the preset's pool (`EpisodeConfig.pools().views`: MEM's 300 cameras),
   drawn uniformly without replacement and observed in the order drawn: `view_sequence` ``(s_i, V)`` =
   ``numpy.random.default_rng(SeedSequence([VIEW_ENTROPY, s_i])).choice(pool_size, V, replace=False)``. The
   views depend only on the scene's seed and V, so they do not depend on the predictor, the run's ``--scenes``,
   or where the scene sits in the run. The first V' < V views of a scene are not a prefix of its V views.
4. **mapping** — the agent starts from the prior (`agent.init_state`). Each view is rendered (`sim.render` at the
   preset's ``obs_stride``) and fused by ``agent.update(..., observe=True, manipulate=False)`` with the
   `agent.AgentConfig` of the chosen predictor. This is the σ_o code path of the episodes. The geometric σ_o
   is the preset's (``EPISODE_OBSERVATION`` weights). The learned σ_o is a `models.cnabu.LearnedPredictor`.
5. **metrics** of the final belief (`belief_metrics`), over every voxel or top-down cell of the grid (no mask;
   never-observed cells are included, at the prior):

   * ``occupancy_miou``, ``occupancy_iou_occupied``: computed as in the episode logs.
     ``occupancy_iou(E[occupancy] ≥ 0.5, gt.occupancy)`` gives the 2-class mean of the free and occupied IoU,
     and the occupied IoU alone. Unresolved voxels (E = 0.5) count as occupied.
   * ``semantic_miou``: ``semantic_iou(estimated_class, gt.class_map)`` over the top-down map. It averages over the
     classes present in the prediction or the ground truth, background included.
   * ``occupancy_ece``: `metrics.beta_ece`, the 10-bin ECE of the Beta occupancy belief. The confidence is
     ``max(p, 1 − p)`` with ``p = α / (α + β)``, and the prediction ``p > ½`` is scored against the binary ground
     truth over all voxels. A prior voxel has confidence exactly ½, and at confidence ½ the tie rule does not
     change the gap.
   * ``semantic_ece``: `metrics.dirichlet_ece`, the 10-bin ECE of the Dirichlet class probabilities. The
     confidence is the top class probability, and the argmax is scored against ``gt.class_map`` over all
     top-down cells. A never-observed cell is uniform (confidence 1/C), and its tied argmax is class 0
     (background).

   Bin ``b`` holds confidences in ``(b/10, (b + 1)/10]`` (`metrics.calibration_bins`).

The report's ``mean`` is the mean over scenes of each per-scene metric (NaN-skipping). ``reliability`` pools the
bin counts of all scenes; the reliability diagram is drawn from these pooled bins. `write_report` writes the JSON
and two PNGs beside it: ``<stem>_reliability.png`` (both beliefs: confidence bins vs accuracy, the diagonal, the
counts per bin) and ``<stem>_belief.png`` (the first scene: an E[occupancy] slice and the estimated top-down
classes beside the ground truth).

Learned predictors come from a checkpoint through ``models.cnabu.LearnedPredictor.load`` (or
``models.cnabu.load_learned_predictor``), see `load_learned`. Python callers may instead pass
``predictor=(static predictor, params)``, for example ``learned_predictor(ObservationCNABU(...))`` with random
weights.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import shlex
import time
import warnings
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax.belief import Belief, estimated_class, expected_occupancy, semantic_uncertainty
from msmem_jax.eval.episodes import EpisodeConfig
from msmem_jax.eval.predictors import (PREDICTORS, TRAIN_HINT, CheckpointMissing, checkpoint_sha256, load_learned,
                                       params_sha256, resolve_predictor)
from msmem_jax.eval.metrics import (beta_confidence, beta_ece, calibration_bins, dirichlet_confidence, dirichlet_ece,
                                    occupancy_iou, semantic_iou)
from msmem_jax.planner import agent as A
from msmem_jax.sim import physics as phys
from msmem_jax.sim.groundtruth import GroundTruth, jitted_ground_truth
from msmem_jax.sim.library import default_library
from msmem_jax.sim.mjcf import ModelConfig
from msmem_jax.sim.render import render
from msmem_jax.sim.scene import sample_scene
from msmem_jax.sim.types import Scene

__all__ = [
    "ECE_BINS", "METRICS", "PREDICTORS", "TRAIN_SEED_START", "VIEW_ENTROPY", "CheckpointMissing", "belief_figure",
    "belief_metrics", "check_count", "checkpoint_sha256", "evaluate_mapping", "evaluation_scene", "json_ready",
    "load_learned", "observation_programs", "params_sha256", "reliability_figure", "resolve_preset", "view_sequence",
    "write_report"
]

#: The report's metrics, in the order they are printed.
METRICS = ("occupancy_miou", "occupancy_iou_occupied", "semantic_miou", "occupancy_ece", "semantic_ece")
ECE_BINS = 10
#: The first seed of training data (`msmem_jax.data.map_data.TRAIN_SEED_START`): evaluation scenes stay below it.
TRAIN_SEED_START = 1000
#: The entropy word that separates the view draws from every other use of a scene's seed ("map" in ASCII).
VIEW_ENTROPY = 0x6D6170
#: The height (metres above the grid's lower face) of the E[occupancy] slice in the belief figure.
FIGURE_HEIGHT = 0.05
# ----------------------------------------------------------------------------------------- the rules
def view_sequence(scene_seed: int, num_views: int, pool_size: int) -> np.ndarray:
  """The ``(num_views,)`` int32 pool views of the scene with seed ``scene_seed``, in the order they are observed.

  They are distinct, drawn uniformly without replacement from ``range(pool_size)`` by
  ``default_rng(SeedSequence([VIEW_ENTROPY, scene_seed]))`` (module docstring).
  """
  if isinstance(num_views, bool) or int(num_views) != num_views or not 1 <= num_views <= pool_size:
    raise ValueError(f"views must be an integer in [1, {pool_size}] (the pool's size), got {num_views!r}")
  if isinstance(scene_seed, bool) or int(scene_seed) != scene_seed or scene_seed < 0:
    raise ValueError(f"scene_seed must be a non-negative integer, got {scene_seed!r}")
  rng = np.random.default_rng(np.random.SeedSequence([VIEW_ENTROPY, int(scene_seed)]))
  return rng.choice(int(pool_size), int(num_views), replace=False).astype(np.int32)


def evaluation_scene(scene_seed: int, preset) -> Scene:
  """The settled scene of seed ``scene_seed`` under ``preset`` (a `configs.Preset`). It is the start scene that
  ``run_episodes`` builds from the key ``scene_seed``."""
  cfg: EpisodeConfig = preset.episode
  library = default_library()
  k_scene, _ = jax.random.split(jax.random.key(int(scene_seed)))
  scene = sample_scene(k_scene, preset.scene, library, cfg.shelf)
  state, _ = phys.settle(phys.init_state(scene, library, cfg.shelf, config=ModelConfig(gripper=cfg.gripper)),
                         cfg.settle_time)
  return state.scene(0)


def belief_metrics(belief: Belief, gt: GroundTruth, n_classes: int, n_bins: int = ECE_BINS) -> dict[str, float]:
  """The report's five metrics of ``belief`` against ``gt`` (module docstring, item 5), as Python floats."""
  occ = occupancy_iou(expected_occupancy(belief) >= 0.5, gt.occupancy)
  sem = semantic_iou(estimated_class(belief), gt.class_map, n_classes)
  a, b = belief.occupancy[..., 0], belief.occupancy[..., 1]
  return dict(occupancy_miou=float(occ.miou), occupancy_iou_occupied=float(occ.occupied), semantic_miou=float(sem.miou),
              occupancy_ece=float(beta_ece(a, b, gt.occupancy, n_bins=n_bins)),
              semantic_ece=float(dirichlet_ece(belief.semantic, gt.class_map, n_bins=n_bins)))


def _bins(belief: Belief, gt: GroundTruth, n_bins: int) -> dict[str, np.ndarray]:
  """Per-bin counts and sums of confidence and accuracy (summable over scenes)."""
  out = {}
  pred, conf = beta_confidence(belief.occupancy[..., 0], belief.occupancy[..., 1])
  cls, cconf = dirichlet_confidence(belief.semantic)
  for name, c, ok in (("occupancy", conf, pred == jnp.asarray(gt.occupancy, bool)),
                      ("semantic", cconf, cls == jnp.asarray(gt.class_map, jnp.int32))):
    count, mean_conf, acc = (np.asarray(x, np.float64) for x in calibration_bins(c, ok, n_bins))
    out[name] = np.stack([count, count * mean_conf, count * acc])
  return out


def _reliability(sums: np.ndarray) -> dict[str, list]:
  count, s_conf, s_acc = sums
  safe = np.maximum(count, 1.0)
  total = count.sum()
  ece = float(np.sum(np.abs(s_acc - s_conf)) / total) if total else None
  return dict(count=[int(c) for c in count], confidence=[float(x) for x in np.where(count > 0, s_conf / safe, 0.0)],
              accuracy=[float(x) for x in np.where(count > 0, s_acc / safe, 0.0)], pooled_ece=ece)


# ------------------------------------------------------------------------------------ predictors
# --------------------------------------------------------------------------------------- mapping
@functools.lru_cache(maxsize=8)
def observation_programs(cfg: EpisodeConfig, n_classes: int):
  """The jitted σ_o step (render + `agent.update` of a view) and ground truth of one configuration."""
  acfg = cfg.agent("ms-mem", n_classes)  # the policy does not matter: views only
  library = default_library()

  def observe(state, view, scene, params, poses):
    pose = poses[view]
    depth, labels = render(scene, cfg.intrinsics, pose, library, cfg.shelf, stride=cfg.obs_stride)
    obs = A.Observation(depth, labels, pose, jnp.asarray(False))
    return A.update(state, A.view_action(view, acfg), obs, A.AgentParams(params), acfg, observe=True, manipulate=False)

  truth = jitted_ground_truth(cfg.grid, library, cfg.shelf)
  return acfg, jax.jit(observe), truth


def resolve_preset(preset):
  """The `configs.Preset` of a preset name (or the preset itself)."""
  if isinstance(preset, str):
    from msmem_jax import configs  # pylint: disable=import-outside-toplevel

    return configs.get(preset)
  if not (hasattr(preset, "episode") and hasattr(preset, "scene") and hasattr(preset, "name")):
    raise ValueError(f"preset must be a preset name or a configs.Preset, got {type(preset).__name__}")
  return preset


def check_count(name: str, v, lo: int):
  """``v`` as an int, a ValueError naming ``name`` unless it is an integer ≥ ``lo``."""
  if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
    raise ValueError(f"{name} must be an integer ≥ {lo}, got {v!r}")
  return int(v)


def _finite_or_none(x: float):
  return float(x) if math.isfinite(x) else None


def _command(name, preset, scenes, seed, views, checkpoint) -> str:
  options = dict(predictor=name, preset=preset, scenes=scenes, seed=seed, views=views, checkpoint=checkpoint)
  argv = ["msmem", "evaluate", "mapping"]
  for key, value in options.items():
    if value is not None:
      argv += [f"--{key}", str(value)]
  return shlex.join(argv)


def evaluate_mapping(predictor="geometric", preset="tiny", scenes: int = 1, seed: int = 0, views: int = 10,
                     checkpoint: str | None = None, *, progress: bool = False, command: str | None = None,
                     keep_arrays: bool = False, n_bins: int = ECE_BINS) -> dict[str, Any]:
  """View-only mapping of ``scenes`` seeded scenes with one σ_o, scored against the ground truth (module docstring).

  Args:
    predictor: ``"geometric"`` (the preset's σ_o), ``"learned"`` (a checkpoint through `load_learned`) or a
      ``(static predictor, params)`` pair (e.g. ``models.cnabu.learned_predictor(module)``), which is reported as
      ``"learned"`` for an NNX predictor.
    preset: a preset name of `msmem_jax.configs` or a `configs.Preset`.
    scenes: number of scenes; scene ``i`` has seed ``seed + i``.
    seed: the first scene's seed (evaluation: ``seed + scenes ≤ 1000``; a warning otherwise).
    views: views per scene (1 to the pool size).
    checkpoint: the learned predictor's checkpoint folder (None: the shipped default).
    progress: a tqdm bar over the scenes.
    command: the command line to record (None: the equivalent ``msmem evaluate mapping`` line).
    keep_arrays: also return ``arrays``: one dict per scene with the final belief's ``occupancy_probability``
      ``(nx, ny, nz)`` and ``class_probability`` ``(nx, ny, C)`` (float32), ``class_evidence`` Σ_c η_c
      ``(nx, ny)``, ``gt_occupancy`` and ``gt_class_map``.
      `write_report` leaves them out of the JSON.
    n_bins: the ECE's bins.

  Returns:
    The report: ``command``, ``preset``, ``predictor``, ``scenes``, ``seed``, ``views``, ``checkpoint`` (None for
    the geometric σ_o, else `load_learned`'s record: ``path``, ``resolved``, ``sha256`` of its files,
    ``params_sha256`` and ``source``; an injected pair has ``source`` ``"injected"`` and no path), ``mean`` and
    ``per_scene`` (each with the `METRICS`; per scene also ``scene_index``, ``seed``, ``views`` and ``objects``),
    ``reliability`` (pooled bins), ``ece_bins``, ``mask``, ``view_rule``, ``backend`` and ``seconds``. NaN metrics
    are None. Also ``figure_data`` (the first scene's belief and ground truth, for `write_report`), not
    written to the JSON.

  Raises:
    ValueError: bad arguments.
    CheckpointMissing: ``predictor="learned"`` without a loadable checkpoint.
  """
  t0 = time.perf_counter()
  scenes, seed, n_bins = check_count("scenes", scenes, 1), check_count("seed", seed, 0), check_count("n_bins", n_bins, 1)
  views = check_count("views", views, 1)
  chosen = resolve_preset(preset)
  base: EpisodeConfig = chosen.episode
  name, pred, params, record = resolve_predictor(predictor, checkpoint, base)
  if seed + scenes > TRAIN_SEED_START:
    warnings.warn(
        f"scene seeds {seed}..{seed + scenes - 1} reach {TRAIN_SEED_START}+, the seeds of training data; "
        f"evaluate on seeds below {TRAIN_SEED_START}", stacklevel=2)
  cfg = dataclasses.replace(base, predictor=pred)
  library = default_library()
  n_classes = library.n_classes
  poses = cfg.pools().views.poses
  pool_size = int(poses.shape[0])
  view_sequence(seed, views, pool_size)  # validates views against the pool before any work
  acfg, observe, truth = observation_programs(cfg, n_classes)
  per_scene, arrays, figure_data = [], [], None
  sums = {k: np.zeros((3, n_bins)) for k in ("occupancy", "semantic")}
  bar = None
  if progress:
    from tqdm.auto import tqdm  # pylint: disable=import-outside-toplevel

    bar = tqdm(total=scenes, desc=f"mapping ({name}, {chosen.name}, {views} views)", unit="scene", dynamic_ncols=True)
  for i in range(scenes):
    s = seed + i
    scene = evaluation_scene(s, chosen)
    gt = truth(scene)
    seq = view_sequence(s, views, pool_size)
    state = A.init_state(acfg, pool_size)
    for v in seq:
      state = observe(state, jnp.asarray(v, jnp.int32), scene, params, poses)
    belief = jax.tree.map(np.asarray, state.belief)
    row = dict(scene_index=i, seed=s, views=[int(v) for v in seq], objects=int(np.sum(np.asarray(scene.valid))))
    row.update({k: _finite_or_none(v) for k, v in belief_metrics(belief, gt, n_classes, n_bins).items()})
    per_scene.append(row)
    for k, b in _bins(belief, gt, n_bins).items():
      sums[k] += b
    if i == 0:
      figure_data = dict(belief=belief, gt=jax.tree.map(np.asarray, gt), grid=cfg.grid, names=library.names, seed=s,
                         views=row["views"])
    if keep_arrays:
      occ = np.asarray(expected_occupancy(belief), np.float32)
      cls = np.asarray(belief.semantic / np.sum(belief.semantic, -1, keepdims=True), np.float32)
      arrays.append(
          dict(occupancy_probability=occ, class_probability=cls,
               class_evidence=np.asarray(np.sum(belief.semantic, -1), np.float32), gt_occupancy=np.asarray(gt.occupancy),
               gt_class_map=np.asarray(gt.class_map)))
    if bar is not None:
      bar.update(1)
      bar.set_postfix(occ=row["occupancy_miou"], sem=row["semantic_miou"])
  if bar is not None:
    bar.close()
  mean = {}
  for k in METRICS:
    vals = [r[k] for r in per_scene if r[k] is not None]
    mean[k] = float(np.mean(vals)) if vals else None
  report = dict(
      command=command if command is not None else _command(name, chosen.name, scenes, seed, views, checkpoint),
      preset=chosen.name, predictor=name, scenes=scenes, seed=seed, views=views, checkpoint=record, mean=mean,
      per_scene=per_scene, reliability={k: _reliability(v) for k, v in sums.items()}, ece_bins=n_bins,
      mask="none: occupancy over every voxel of the grid, semantics over every top-down cell (unobserved included)",
      view_rule=(f"scene seed s = seed + scene_index; views = numpy default_rng(SeedSequence([{VIEW_ENTROPY:#x}, s]))"
                 f".choice({pool_size}, views, replace=False), observed in that order"), backend=jax.default_backend(),
      seconds=round(time.perf_counter() - t0, 3), figure_data=figure_data)
  if keep_arrays:
    report["arrays"] = arrays
  return report


# --------------------------------------------------------------------------------------- figures
def _plt():
  import matplotlib  # pylint: disable=import-outside-toplevel

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel

  return plt


def reliability_figure(path: str, reliability: dict, title: str = "") -> str:
  """Reliability diagrams of the occupancy and semantic beliefs. The top row shows the accuracy per confidence bin
  against the diagonal; the bottom row shows the counts per bin (log scale). ``reliability`` is a report's
  ``reliability`` entry. Returns ``path``."""
  plt = _plt()
  fig, ax = plt.subplots(2, 2, figsize=(10, 6.5), gridspec_kw=dict(height_ratios=(3, 1.3)), sharex=True)
  for c, (key, label) in enumerate((("occupancy", "occupancy (Beta)"), ("semantic", "semantic (Dirichlet)"))):
    r = reliability[key]
    count = np.asarray(r["count"], float)
    n = len(count)
    centres = (np.arange(n) + 0.5) / n
    used = count > 0
    top, bottom = ax[0, c], ax[1, c]
    top.bar(centres[used],
            np.asarray(r["accuracy"])[used], width=1.0 / n, edgecolor="black", color="tab:blue", alpha=0.75,
            label="accuracy")
    top.plot(
        np.asarray(r["confidence"])[used],
        np.asarray(r["accuracy"])[used], "o", color="tab:orange", label="(mean confidence, accuracy)")
    top.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
    top.set_xlim(0, 1)
    top.set_ylim(0, 1)
    top.set_ylabel("accuracy")
    ece = r.get("pooled_ece")
    top.set_title(f"{label}: pooled ECE = {ece:.3f}" if ece is not None else label)
    top.legend(loc="best", fontsize=7)
    bottom.bar(centres, np.maximum(count, 0), width=1.0 / n, edgecolor="black", color="tab:gray")
    if used.any():
      bottom.set_yscale("log")
      bottom.set_ylim(bottom=0.8)
    for x, k in zip(centres, count):
      if k > 0:
        bottom.annotate(f"{int(k)}", (x, k), ha="center", va="bottom", fontsize=7)
    bottom.set_xlabel("confidence")
    bottom.set_ylabel("count")
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  fig.savefig(path, dpi=90)
  plt.close(fig)
  return path


def belief_figure(path: str, belief: Belief, gt: GroundTruth, grid, class_names: Sequence[str], title: str = "",
                  height: float = FIGURE_HEIGHT) -> str:
  """The belief beside the ground truth. The top row shows E[occupancy] at ``height`` (metres above the grid's
  lower face) with a colour bar, beside the true occupancy of that slice. The bottom row shows the estimated
  top-down classes (unobserved cells blank) beside the true class map, with a class legend. Returns ``path``."""
  from matplotlib.colors import BoundaryNorm, ListedColormap  # pylint: disable=import-outside-toplevel
  from matplotlib.patches import Patch  # pylint: disable=import-outside-toplevel

  plt = _plt()
  k = min(grid.shape[2] - 1, max(0, int(height / grid.voxel_size)))
  ext = [grid.lower[0], grid.upper[0], grid.lower[1], grid.upper[1]]
  n = int(np.asarray(belief.semantic).shape[-1])
  colours = plt.get_cmap("tab20")(np.arange(n) % 20)
  cmap, norm = ListedColormap(colours), BoundaryNorm(np.arange(n + 1) - 0.5, n)
  fig, ax = plt.subplots(2, 2, figsize=(13, 7.5))
  z = (k + 0.5) * grid.voxel_size
  im = ax[0, 0].imshow(
      np.asarray(expected_occupancy(belief))[:, :, k].T, origin="lower", extent=ext, vmin=0, vmax=1, cmap="viridis")
  ax[0, 0].set_title(f"belief: E[occupancy] at z = {z:.3f} m")
  fig.colorbar(im, ax=ax[0, 0], label="E[occupancy]", fraction=0.046, pad=0.02)
  im = ax[0, 1].imshow(
      np.asarray(gt.occupancy)[:, :, k].T.astype(float), origin="lower", extent=ext, vmin=0, vmax=1, cmap="viridis")
  ax[0, 1].set_title(f"ground truth: occupancy at z = {z:.3f} m")
  fig.colorbar(im, ax=ax[0, 1], label="occupied", fraction=0.046, pad=0.02)
  unseen = np.asarray(semantic_uncertainty(belief)) >= 1.0 - 1e-6  # still at the prior
  est = np.ma.masked_array(np.asarray(estimated_class(belief)), unseen)
  ax[1, 0].imshow(est.T, origin="lower", extent=ext, cmap=cmap, norm=norm, interpolation="nearest")
  ax[1, 0].set_title("belief: estimated class (top-down; blank = unobserved)")
  true = np.asarray(gt.class_map)
  ax[1, 1].imshow(true.T, origin="lower", extent=ext, cmap=cmap, norm=norm, interpolation="nearest")
  ax[1, 1].set_title("ground truth: top-down classes")
  present = sorted(set(np.unique(true).tolist()) | set(np.unique(est.compressed()).tolist()))
  names = list(class_names) + [f"class {c}" for c in range(len(class_names), n)]
  handles = [Patch(facecolor=colours[c], edgecolor="black", label=f"{c}: {names[c]}") for c in present if 0 <= c < n]
  fig.legend(handles=handles, loc="center right", fontsize=8, title="classes")
  for a in ax.ravel():
    a.set_xlabel("x (m)")
    a.set_ylabel("y (m, into the shelf)")
  if title:
    fig.suptitle(title)
  fig.tight_layout(rect=(0, 0, 0.85, 1))
  fig.savefig(path, dpi=80)
  plt.close(fig)
  return path


def json_ready(x):
  """``x`` with numpy scalars as Python numbers and non-finite floats as None (strict JSON)."""
  if isinstance(x, dict):
    return {k: json_ready(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [json_ready(v) for v in x]
  if isinstance(x, (float, np.floating)):
    return float(x) if math.isfinite(x) else None
  if isinstance(x, np.integer):
    return int(x)
  return x


def write_report(report: dict, json_path: str, out: str | None = None) -> dict[str, str]:
  """Write ``report`` (from `evaluate_mapping`) to ``json_path``, without ``figure_data`` and ``arrays``, and the
  figures ``<stem>_reliability.png`` and ``<stem>_belief.png`` to ``out`` (default: the JSON's folder). The
  figure paths are recorded in the JSON under ``figures``. Returns ``{"json", "reliability", "belief"}`` paths."""
  out = os.path.dirname(os.path.abspath(json_path)) if out is None else out
  os.makedirs(out, exist_ok=True)
  os.makedirs(os.path.dirname(os.path.abspath(json_path)), exist_ok=True)
  stem = os.path.splitext(os.path.basename(json_path))[0]
  title = (f"{report['predictor']} sigma_o, preset {report['preset']}: {report['scenes']} scene(s) x "
           f"{report['views']} views (seed {report['seed']})")
  paths = dict(
      reliability=reliability_figure(os.path.join(out, f"{stem}_reliability.png"), report["reliability"], title +
                                     ", pooled bins"))
  fd = report.get("figure_data")
  if fd is not None:
    paths["belief"] = belief_figure(
        os.path.join(out, f"{stem}_belief.png"), fd["belief"], fd["gt"], fd["grid"], fd["names"],
        f"{report['predictor']} sigma_o, scene seed {fd['seed']} after views "
        f"{fd['views']}")
  body = {k: v for k, v in report.items() if k not in ("figure_data", "arrays")}
  body["figures"] = dict(paths)
  tmp = f"{json_path}.tmp-{os.getpid()}"
  with open(tmp, "w") as f:
    json.dump(json_ready(body), f, indent=2, allow_nan=False)
    f.write("\n")
  os.replace(tmp, json_path)
  return dict(json=json_path, **paths)
