"""Figures of episodes: belief slices and top-down semantic maps before/after, and metric-vs-step curves.

Matplotlib (Agg) is imported lazily; every function writes one PNG and returns its path.
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np

CURVES = (("occupancy_miou", "occupancy mIoU"), ("semantic_miou", "semantic mIoU"),
          ("displacement", "Σ displacement (m)"), ("drops", "dropped objects"))


def _plt():
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  return plt


def belief_figure(path: str, result, grid, height: float = 0.05) -> str:
  """E[occupancy] at ``height`` and the estimated top-down classes, start vs end, beside the ground truth."""
  from msmem_jax.belief import estimated_class, expected_occupancy, semantic_uncertainty

  plt = _plt()
  k = min(grid.shape[2] - 1, max(0, int(height / grid.voxel_size)))
  ext = [grid.lower[0], grid.upper[0], grid.lower[1], grid.upper[1]]
  fig, ax = plt.subplots(2, 3, figsize=(15, 6.5))
  rows = (("start", result.belief_start, result.ground_truth_start), ("end", result.belief, result.ground_truth))
  n = result.belief.semantic.shape[-1]
  for r, (name, belief, gt) in enumerate(rows):
    prob = np.asarray(expected_occupancy(belief))[:, :, k]
    ax[r, 0].imshow(prob.T, origin="lower", extent=ext, vmin=0, vmax=1, cmap="viridis")
    ax[r, 0].set_title(f"{name}: E[occupancy] at z = {(k + 0.5) * grid.voxel_size:.3f} m")
    unseen = np.asarray(semantic_uncertainty(belief)) >= 1.0 - 1e-6  # still at the prior: shown blank
    cls = np.ma.masked_array(np.asarray(estimated_class(belief)), unseen)
    ax[r, 1].imshow(cls.T, origin="lower", extent=ext, cmap="tab20", vmin=0, vmax=max(n - 1, 1),
                    interpolation="nearest")
    ax[r, 1].set_title(f"{name}: estimated class (top-down; blank = unobserved)")
    ax[r, 2].imshow(np.asarray(gt.class_map).T, origin="lower", extent=ext, cmap="tab20", vmin=0, vmax=max(n - 1, 1),
                    interpolation="nearest")
    ax[r, 2].set_title(f"{name}: ground-truth classes")
  for a in ax.ravel():
    a.set_xlabel("x (m)")
    a.set_ylabel("y (m, into the shelf)")
  fig.suptitle(f"policy {result.policy}: belief before / after the episode")
  fig.tight_layout()
  fig.savefig(path, dpi=80)
  plt.close(fig)
  return path


def curves_figure(path: str, runs: Mapping[str, Sequence[np.ndarray]] | Mapping[str, Sequence], title: str = "") -> str:
  """Metric-vs-step curves (mean ± std over episodes) per policy (Fig. 5 style).

  Args:
    path: output PNG.
    runs: policy name → list of `EpisodeResult` (or of dicts ``metric → (T,) array``).
    title: figure title.
  """
  plt = _plt()
  fig, ax = plt.subplots(1, len(CURVES), figsize=(4.2 * len(CURVES), 3.4))
  for policy, results in runs.items():
    for a, (key, label) in zip(ax, CURVES):
      series = [np.asarray(r.metric(key) if hasattr(r, "metric") else r[key], float) for r in results]
      t = min(len(s) for s in series)
      arr = np.stack([s[:t] for s in series])
      m, s = arr.mean(0), arr.std(0)
      x = np.arange(t)
      a.plot(x, m, label=policy)
      a.fill_between(x, m - s, m + s, alpha=0.2)
      a.set_xlabel("step")
      a.set_title(label)
  ax[0].legend(fontsize=8)
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  fig.savefig(path, dpi=80)
  plt.close(fig)
  return path


def ensure_dir(path: str) -> str:
  os.makedirs(path, exist_ok=True)
  return path
