r"""Mapping from recorded RGB-D frames (``msmem map``): a folder of frames → a belief, its figure, a saved belief.

`map_folder(frames, out, preset)` opens a recorded-frames folder (`msmem_jax.io.open_frames`; the layout is in
docs/recorded_frames.md), fuses its frames in order into the uniform prior of the preset's grid, and writes to
``out``:

* ``belief.npz`` — the belief with its grid and class names (`msmem_jax.io.save_belief`; read it with
  `msmem_jax.io.load_belief`);
* ``belief.png`` — E[occupancy] at three heights and the estimated top-down classes, with the cameras
  (`belief_map_figure`);
* ``map.json`` — what was fused and how (frames, σ_o, checkpoint, stride, grid), counts of the belief's voxels
  and cells, and the time taken.

The σ_o is chosen as in ``msmem run`` (`eval.predictors.with_predictor`): the learned observation CNABU where a
checkpoint ships for the preset's grid (``small``), else the preset's geometric ray-casting update
(`EpisodeConfig.predictor`, i.e. `belief.integrate_observation` with `eval.episodes.EPISODE_OBSERVATION`
weights, tuned for a noise-free camera; a noisy sensor may want `belief.ObservationParams` of its own, through
`map_frames`). The default pixel stride gives the rays the angular spacing of the preset's camera, which is what
the learned σ_o was trained on (`default_stride`). The classes are those of the folder's ``classes.json``, else
the simulator library's (the learned σ_o knows those 15).
"""

from __future__ import annotations

import functools
import json
import os
import time
from typing import Sequence

import jax
import numpy as np

from msmem_jax.belief import (Belief, check_labels, estimated_class, expected_occupancy, semantic_uncertainty,
                              uniform_prior)
from msmem_jax.geometry.camera import Intrinsics
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.io import RecordedFrames, atomic_write, frames_summary, open_frames, save_belief

__all__ = ["belief_map_figure", "default_stride", "map_folder", "map_frames"]

#: The files `map_folder` writes into its ``out`` folder.
BELIEF_FILE, FIGURE_FILE, SUMMARY_FILE = "belief.npz", "belief.png", "map.json"


def default_stride(intrinsics: Intrinsics, config) -> int:
  """The pixel stride whose rays have the angular spacing of ``config``'s camera at its ``obs_stride`` (an
  `EpisodeConfig`): ``max(1, round(config.obs_stride · intrinsics.fx / config.intrinsics.fx))``. A 320 × 240
  recording with MEM's field of view gets half the preset's stride."""
  return max(1, int(round(config.obs_stride * intrinsics.fx / config.intrinsics.fx)))


@functools.partial(jax.jit, static_argnames=("predictor", "intrinsics", "grid", "stride"))
def _observe(predictor, params, belief, depth, labels, pose, intrinsics, grid, stride):
  return predictor.observe(params, belief, depth, labels, intrinsics, pose, grid, stride=stride)


def map_frames(frames: RecordedFrames, grid: GridSpec, predictor, params=None, stride: int = 1,
               n_classes: int | None = None, belief: Belief | None = None, progress: bool = False) -> Belief:
  """Fuse every frame of ``frames``, in order, with σ_o ``predictor`` (a `planner.predictors.Predictor`).

  Args:
    frames: an opened folder (`msmem_jax.io.open_frames`).
    grid: the belief's `GridSpec`.
    predictor, params: σ_o and its weights (None for the geometric one); one jitted observation serves all frames.
    stride: use every ``stride``-th pixel (`default_stride`).
    n_classes: the belief's classes when it starts from the prior (default: ``len(frames.class_names)``).
    belief: the belief to start from (default: the uniform prior on ``grid``).
    progress: a tqdm bar over the frames.

  Raises:
    ValueError: a bad belief or stride; a frame whose image is unusable or whose class ids are outside
      ``[-1, C)`` (the message names the file).
  """
  if belief is None:
    n = n_classes if n_classes is not None else (len(frames.class_names) if frames.class_names else None)
    if n is None:
      raise ValueError("n_classes is needed: the frames have no classes.json and no belief was given")
    belief = uniform_prior(grid, n)
  belief.validate(grid)
  frames.intrinsics.ray_grid_shape(stride)  # ValueError for a bad stride
  # committed like the jitted update's outputs, so the first frame and the rest share one compiled program
  belief = jax.device_put(belief, jax.devices()[0])
  items = range(len(frames))
  if progress:
    from tqdm.auto import tqdm  # pylint: disable=import-outside-toplevel

    items = tqdm(items, desc="frames", unit="frame", dynamic_ncols=True)
  for i in items:
    depth, labels = frames.depth(i), frames.labels(i)
    if frames.label_files is not None:
      try:
        check_labels(labels, belief.n_classes)
      except ValueError as e:
        raise ValueError(f"{frames.label_files[i]}: {e}") from None
    belief = _observe(predictor, params, belief, depth, labels, frames.poses[i].astype(np.float32), frames.intrinsics,
                      grid, int(stride))
  return jax.block_until_ready(belief)


def _slice_indices(occupied: np.ndarray, nz: int, n: int) -> list[int]:
  """``n`` z-indices spread over the height of the likely-occupied voxels (the whole grid if there are none)."""
  zs = np.flatnonzero(occupied.any(axis=(0, 1)))
  top = zs.max() + 1 if zs.size else nz
  return sorted({min(nz - 1, int(f * top)) for f in (np.arange(n) + 0.5) / n})


def belief_map_figure(path: str, belief: Belief, grid: GridSpec, class_names: Sequence[str] | None = None, poses=None,
                      title: str = "", n_slices: int = 3) -> str:
  """A belief without ground truth: E[occupancy] at ``n_slices`` heights (spread over the height of the voxels
  with E > 0.5) with one colour bar, and the estimated top-down classes (cells still at the prior blank) with a
  legend of the class names present; ``poses`` (``(N, 4, 4)`` camera-to-world), when given, are drawn on the class
  panel as numbered cameras (dots) with their viewing direction (arrows). Writes the PNG ``path`` and returns it."""
  import matplotlib  # pylint: disable=import-outside-toplevel

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  from matplotlib.colors import BoundaryNorm, ListedColormap  # pylint: disable=import-outside-toplevel
  from matplotlib.patches import Patch  # pylint: disable=import-outside-toplevel

  occ = np.asarray(expected_occupancy(belief))
  ks = _slice_indices(occ > 0.5, grid.shape[2], max(1, int(n_slices)))
  ext = [grid.lower[0], grid.upper[0], grid.lower[1], grid.upper[1]]
  n = int(np.asarray(belief.semantic).shape[-1])
  colours = plt.get_cmap("tab20")(np.arange(n) % 20)
  colours[0] = (0.85, 0.85, 0.85, 1.0)  # background light grey; unobserved cells stay white
  cmap, norm = ListedColormap(colours), BoundaryNorm(np.arange(n + 1) - 0.5, n)
  names = list(class_names or ()) + [f"class {c}" for c in range(len(class_names or ()), n)]
  aspect = (ext[3] - ext[2]) / max(ext[1] - ext[0], 1e-9)
  cols = len(ks) + 1
  fig, ax = plt.subplots(1, cols, figsize=(3.8 * cols + 2.4, 3.8 * aspect + 1.6), squeeze=False, layout="constrained")
  ax = ax[0]
  for j, k in enumerate(ks):
    im = ax[j].imshow(occ[:, :, k].T, origin="lower", extent=ext, vmin=0, vmax=1, cmap="viridis")
    ax[j].set_title(f"E[occupancy], z = {grid.lower[2] + (k + 0.5) * grid.voxel_size:.3f} m", fontsize=9)
  fig.colorbar(im, ax=list(ax[:len(ks)]), label="E[occupancy]", fraction=0.03, pad=0.01)
  unseen = np.asarray(semantic_uncertainty(belief)) >= 1.0 - 1e-6
  est = np.ma.masked_array(np.asarray(estimated_class(belief)), unseen)
  top = ax[-1]
  top.imshow(est.T, origin="lower", extent=ext, cmap=cmap, norm=norm, interpolation="nearest")
  top.set_title("estimated class (top-down; blank = unobserved)", fontsize=9)
  lo, hi = np.asarray(ext[::2], float), np.asarray(ext[1::2], float)
  if poses is not None and len(poses):
    p = np.asarray(poses, float)
    eye, fwd = p[:, :2, 3], p[:, :2, 2]
    fwd = fwd / np.maximum(np.linalg.norm(fwd, axis=-1, keepdims=True), 1e-9)
    top.plot(eye[:, 0], eye[:, 1], "o", color="black", ms=4)
    for i, (e, f) in enumerate(zip(eye, fwd)):
      top.annotate("", xy=e + 0.06 * f, xytext=e, arrowprops=dict(arrowstyle="->", color="black", lw=1))
      top.text(e[0], e[1], f" {i}", fontsize=7, ha="left", va="top")
    lo, hi = np.minimum(lo, eye.min(0) - 0.03), np.maximum(hi, eye.max(0) + 0.03)
  top.set_xlim(lo[0], hi[0])
  top.set_ylim(lo[1], hi[1])
  for a in ax:
    a.set_xlabel("x (m)", fontsize=8)
    a.set_ylabel("y (m, into the shelf)", fontsize=8)
    a.tick_params(labelsize=7)
  present = sorted(set(np.unique(est.compressed()).tolist()))
  handles = [Patch(facecolor=colours[c], edgecolor="black", label=f"{c}: {names[c]}") for c in present if 0 <= c < n]
  if handles:
    fig.legend(handles=handles, loc="outside right center", fontsize=8, title="classes")
  if title:
    fig.suptitle(title, fontsize=10)
  fig.savefig(path, dpi=80)
  plt.close(fig)
  return path


def belief_counts(belief: Belief) -> dict[str, int]:
  """Voxels with E[occupancy] above, below and at ½, and top-down cells no longer at the prior."""
  occ = np.asarray(expected_occupancy(belief))
  labelled = np.asarray(semantic_uncertainty(belief)) < 1.0 - 1e-6
  return dict(likely_occupied=int(np.count_nonzero(occ > 0.5)), likely_free=int(np.count_nonzero(occ < 0.5)),
              unresolved=int(np.count_nonzero(occ == 0.5)), labelled_cells=int(np.count_nonzero(labelled)))


def map_folder(frames_dir: str, out: str, preset: str = "small", predictor: str | None = None,
               checkpoint: str | None = None, stride: int | None = None, progress: bool = False,
               command: str | None = None) -> dict:
  """Map the recorded-frames folder ``frames_dir`` on ``preset``'s grid and write ``out`` (module docstring).

  Args:
    frames_dir: the folder (docs/recorded_frames.md).
    out: the output folder (created if needed).
    preset: a `msmem_jax.configs` preset name: its grid, camera stride and geometric σ_o.
    predictor: ``"learned"``, ``"geometric"`` or None (learned where a checkpoint ships for the grid).
    checkpoint: the learned σ_o's checkpoint (default: the one shipped for the grid).
    stride: the pixel stride (default `default_stride`).
    progress: a tqdm bar over the frames.
    command: the command line, recorded in ``map.json`` and the belief's metadata.

  Returns:
    The summary written to ``map.json``.

  Raises:
    ValueError: an unusable folder or frame (naming the file), an unknown preset, a checkpoint of another grid.
    eval.predictors.CheckpointMissing: ``"learned"`` without a checkpoint for the grid.
  """
  from msmem_jax import configs  # pylint: disable=import-outside-toplevel
  from msmem_jax.eval import predictors as P  # pylint: disable=import-outside-toplevel
  from msmem_jax.sim.library import default_library  # pylint: disable=import-outside-toplevel

  t0 = time.time()
  frames = open_frames(frames_dir)
  chosen = configs.get(preset)
  grid = chosen.episode.grid
  if predictor is None:
    predictor = "learned" if checkpoint is not None else P.default_predictor(grid)
  config, params, record = P.with_predictor(chosen.episode, predictor, checkpoint)
  names = frames.class_names or default_library().names
  stride = default_stride(frames.intrinsics, config) if stride is None else int(stride)
  rows, cols = frames.intrinsics.ray_grid_shape(stride)
  belief = map_frames(frames, grid, config.predictor, params, stride, n_classes=len(names), progress=progress)
  os.makedirs(out, exist_ok=True)
  info = dict(command=command, preset=preset, predictor=predictor, checkpoint=record, stride=stride,
              frames=frames_summary(frames))
  paths = dict(belief=os.path.join(out, BELIEF_FILE), figure=os.path.join(out, FIGURE_FILE),
               summary=os.path.join(out, SUMMARY_FILE))
  save_belief(paths["belief"], belief, grid, names, metadata=dict(info, source="msmem map"))
  belief_map_figure(
      paths["figure"], belief, grid, names, frames.poses,
      f"{len(frames)} recorded frame(s) of {frames.folder}, {predictor} sigma_o, stride {stride} "
      f"({cols}x{rows} rays), preset {preset}")
  summary = dict(info, grid=grid.to_dict(), rays_per_frame=rows * cols, n_classes=len(names),
                 belief=belief_counts(belief), files=paths, backend=jax.default_backend(), seconds=time.time() - t0)
  atomic_write(paths["summary"], (json.dumps(summary, indent=2) + "\n").encode())
  return summary
