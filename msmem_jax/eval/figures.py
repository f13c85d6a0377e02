"""Figures of episodes: belief slices and top-down semantic maps before/after with the executed manipulations, and
metric-vs-step curves with the action of every step.

Matplotlib (Agg) is imported lazily; every function writes one PNG and returns its path. Class names are passed
in (``class_names``, e.g. ``sim.library.default_library().names``); nothing here imports the simulator.
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np

#: (key, title, y-label) of the curve panels.
CURVES = (("occupancy_miou", "occupancy mIoU", "mIoU (free / occupied)"),
          ("occupancy_iou_occupied", "occupied IoU", "IoU of occupied voxels"),
          ("semantic_miou", "semantic mIoU", "mIoU (top-down classes)"),
          ("displacement", "Σ displacement", "Σ planar displacement (m)"),
          ("drops", "dropped objects", "objects dropped"))
#: The skills in plotting order and their colour and marker (curves, action strip and top-down overlays).
ACTIONS = ("view", "push", "grasp")
_PLURAL = {"view": "views", "push": "pushes", "grasp": "grasps"}
ACTION_STYLE = {"view": ("#9ecae1", "o"), "push": ("#ff7f0e", ">"), "grasp": ("#d62728", "*")}
#: Policy line colours, none of them an action colour.
POLICY_COLOURS = ("black", "tab:green", "tab:purple", "tab:brown", "tab:cyan", "tab:olive", "tab:pink", "tab:gray")

#: Fixed y-ranges: IoUs live in [0, 1]; displacement and drops start at 0 and show at least this range, so an
#: all-zero series sits on a meaningful axis instead of an autoscaled one around 0.
BOUNDED = ("occupancy_miou", "occupancy_iou_occupied", "semantic_miou")
MIN_RANGE = {"displacement": 0.01, "drops": 1.0}
#: Most episode rows the action strip draws; beyond that it shows one row per policy (the most frequent action).
MAX_STRIP_ROWS = 24


def action_count_text(steps) -> str:
  """``"8 views, 4 pushes, 1 grasp"``: how many of ``steps`` (`StepLog` records) are of each skill."""
  counts = {a: sum(s.action == a for s in steps) for a in ACTIONS}
  return ", ".join(f"{counts[a]} {a if counts[a] == 1 else _PLURAL[a]}" for a in ACTIONS)


def _plt():
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  return plt


# ----------------------------------------------------------------------------------------- belief
def _slice_heights(grid, gt, n: int) -> list[int]:
  """``n`` z-indices spread over the height of the true occupied space (the whole grid if it is empty)."""
  occ = np.asarray(gt.occupancy)
  zs = np.flatnonzero(occ.any(axis=(0, 1)))
  top = zs.max() + 1 if zs.size else grid.shape[2]
  return sorted({min(grid.shape[2] - 1, int(f * top)) for f in (np.arange(n) + 0.5) / n})


def _steps_of(result):
  return list(getattr(result, "steps", []) or [])


def _action_bounds(steps) -> np.ndarray | None:
  """``(2, 2)`` [min, max] of x and y of every drawn push end point and grasp pad, or None if none is drawn."""
  pts = []
  for s in steps:
    if s.action == "push" and getattr(s, "push_start", None) is not None:
      pts += [s.push_start[:2], s.push_end[:2]]
    elif s.action == "grasp" and getattr(s, "grasp_center", None) is not None:
      half = 0.5 * float(s.grasp_width or 0.0) * np.asarray(s.grasp_baseline[:2], float)
      pts += [np.asarray(s.grasp_center[:2]) - half, np.asarray(s.grasp_center[:2]) + half]
  return np.stack([np.min(pts, 0), np.max(pts, 0)]) if pts else None


def draw_actions(ax, steps, label_steps: bool = True) -> None:
  """The executed pushes (arrow start → end) and grasps (star at the centre, line along the baseline over the
  opening; a hollow star for a failed grasp) of ``steps`` (`StepLog`\\ s) on a top-down axis (world x, y)."""
  import matplotlib.patheffects as pe  # pylint: disable=import-outside-toplevel

  halo = [pe.withStroke(linewidth=3.5, foreground="white")]
  for s in steps:
    if s.action == "push" and getattr(s, "push_start", None) is not None:
      (x0, y0), (x1, y1) = s.push_start[:2], s.push_end[:2]
      ax.annotate("", xy=(x1, y1), xytext=(x0, y0),
                  arrowprops=dict(arrowstyle="-|>", color=ACTION_STYLE["push"][0], lw=2.2, mutation_scale=14,
                                  path_effects=halo))
      if label_steps:
        ax.text(x0, y0, f" {s.step}", color="black", fontsize=8, ha="right", va="center", path_effects=halo)
    elif s.action == "grasp" and getattr(s, "grasp_center", None) is not None:
      c, b = np.asarray(s.grasp_center, float), np.asarray(s.grasp_baseline, float)
      half = 0.5 * float(s.grasp_width or 0.0) * b[:2]
      ax.plot([c[0] - half[0], c[0] + half[0]], [c[1] - half[1], c[1] + half[1]], "-o", color=ACTION_STYLE["grasp"][0],
              lw=2.2, ms=4, mec="black", mew=0.6, path_effects=halo)  # the pads' positions at the opening
      ok = bool(s.success)
      ax.plot([c[0]], [c[1]], ACTION_STYLE["grasp"][1], ms=10, mec="black", mew=0.8,
              mfc=ACTION_STYLE["grasp"][0] if ok else "none")
      if label_steps:
        ax.text(c[0], c[1], f"  {s.step}" + ("" if ok else " (failed)"), color="black", fontsize=8, ha="left",
                va="bottom", path_effects=halo)


def _action_handles():
  from matplotlib.lines import Line2D  # pylint: disable=import-outside-toplevel

  return [Line2D([], [], color=ACTION_STYLE["push"][0], lw=2.2, marker=">", label="push: start → end (step)"),
          Line2D([], [], color=ACTION_STYLE["grasp"][0], lw=2.2, marker="*", ms=10, mec="black",
                 label="grasp: centre (step; hollow = failed)"),
          Line2D([], [], color=ACTION_STYLE["grasp"][0], lw=2.2, marker="o", ms=4, mec="black",
                 label="grasp: baseline, pad to pad at the opening")]


def belief_figure(path: str, result, grid, class_names: Sequence[str] | None = None, heights: Sequence[float] | None
                  = None, n_slices: int = 3) -> str:
  """The belief at the start (after the first view) and at the end of an episode, beside the ground truth.

  Per row (start, end): E[occupancy] at ``n_slices`` heights (default: spread over the true objects' height;
  ``heights`` in metres above the grid's floor overrides them) with one colour bar, the estimated top-down
  classes (unobserved cells blank) and the true classes, with a legend of the class names present. The
  executed pushes and grasps of the episode (`draw_actions`) are drawn on the top-down class panels.

  Args:
    path: output PNG.
    result: an `EpisodeResult` (``belief_start``, ``belief``, ``ground_truth_start``, ``ground_truth``,
      ``steps``, ``policy``).
    grid: the belief's `GridSpec`.
    class_names: the name of every class id (``[0]`` the background); missing ones show as ``class c``.
  """
  from matplotlib.colors import BoundaryNorm, ListedColormap  # pylint: disable=import-outside-toplevel
  from matplotlib.patches import Patch  # pylint: disable=import-outside-toplevel

  from msmem_jax.belief import estimated_class, expected_occupancy, semantic_uncertainty

  plt = _plt()
  if heights is None:
    ks = _slice_heights(grid, result.ground_truth_start, max(1, int(n_slices)))
  else:
    ks = sorted({min(grid.shape[2] - 1, max(0, int(h / grid.voxel_size))) for h in heights})
  ext = [grid.lower[0], grid.upper[0], grid.lower[1], grid.upper[1]]
  n = int(np.asarray(result.belief.semantic).shape[-1])
  colours = plt.get_cmap("tab20")(np.arange(n) % 20)
  colours[0] = (0.85, 0.85, 0.85, 1.0)  # the background in light grey; unobserved cells stay blank (white)
  cmap, norm = ListedColormap(colours), BoundaryNorm(np.arange(n + 1) - 0.5, n)
  names = list(class_names or ()) + [f"class {c}" for c in range(len(class_names or ()), n)]
  cols = len(ks) + 2
  aspect = (ext[3] - ext[2]) / max(ext[1] - ext[0], 1e-9)
  fig, ax = plt.subplots(2, cols, figsize=(3.6 * cols + 2.2, 2 * (3.6 * aspect + 0.9)), squeeze=False,
                         layout="constrained")
  steps = _steps_of(result)
  rows = (("start", result.belief_start, result.ground_truth_start), ("end", result.belief, result.ground_truth))
  present: set[int] = set()
  for r, (name, belief, gt) in enumerate(rows):
    occ = np.asarray(expected_occupancy(belief))
    for j, k in enumerate(ks):
      im = ax[r, j].imshow(occ[:, :, k].T, origin="lower", extent=ext, vmin=0, vmax=1, cmap="viridis")
      ax[r, j].set_title(f"{name}: E[occupancy], z = {grid.lower[2] + (k + 0.5) * grid.voxel_size:.3f} m",
                         fontsize=9)
    fig.colorbar(im, ax=list(ax[r, :len(ks)]), label="E[occupancy]", fraction=0.03, pad=0.01)
    unseen = np.asarray(semantic_uncertainty(belief)) >= 1.0 - 1e-6  # still at the prior: shown blank
    est = np.ma.masked_array(np.asarray(estimated_class(belief)), unseen)
    true = np.asarray(gt.class_map)
    a_est, a_true = ax[r, len(ks)], ax[r, len(ks) + 1]
    a_est.imshow(est.T, origin="lower", extent=ext, cmap=cmap, norm=norm, interpolation="nearest")
    a_est.set_title(f"{name}: estimated class (top-down; blank = unobserved)", fontsize=9)
    a_true.imshow(true.T, origin="lower", extent=ext, cmap=cmap, norm=norm, interpolation="nearest")
    a_true.set_title(f"{name}: ground-truth classes", fontsize=9)
    present |= set(np.unique(true).tolist()) | set(np.unique(est.compressed()).tolist())
    bounds = _action_bounds(steps)  # a push may start in front of the shelf: widen the view to show it
    lo = np.minimum(ext[::2], bounds[0] - 0.02) if bounds is not None else np.asarray(ext[::2])
    hi = np.maximum(ext[1::2], bounds[1] + 0.02) if bounds is not None else np.asarray(ext[1::2])
    for a in (a_est, a_true):
      draw_actions(a, steps)
      a.set_xlim(lo[0], hi[0])
      a.set_ylim(lo[1], hi[1])
  for a in ax.ravel():
    a.set_xlabel("x (m)", fontsize=8)
    a.set_ylabel("y (m, into the shelf)", fontsize=8)
    a.tick_params(labelsize=7)
  handles = [Patch(facecolor=colours[c], edgecolor="black", label=f"{c}: {names[c]}")
             for c in sorted(present) if 0 <= c < n]
  fig.legend(handles=handles + _action_handles(), loc="outside right center", fontsize=8, title="classes / actions")
  fig.suptitle(f"policy {result.policy}: belief after the first view (start) and after the episode (end); actions: "
               + action_count_text(steps[1:]))
  fig.savefig(path, dpi=80)
  plt.close(fig)
  return path


# ----------------------------------------------------------------------------------------- curves
def _series(run, key):
  """``(T,)`` float array of ``key`` of one run (an `EpisodeResult` or a dict of lists), or None if absent."""
  if hasattr(run, "metric"):
    return np.asarray(run.metric(key), float)
  return np.asarray(run[key], float) if key in run else None


def _actions(run) -> list[str] | None:
  """The action of every step (``[0]``: the initial view) of one run, or None if it has no action log."""
  if hasattr(run, "steps"):
    return [s.action for s in run.steps]
  for key in ("actions", "action"):
    if key in run:
      return list(run[key])
  return None


def _strip_rows(runs) -> list[tuple[str, np.ndarray, int]]:
  """``(label, shares, episodes)`` rows of the action strip, ``shares`` ``(T, len(ACTIONS))``: one row per
  episode (a share of 1 for its action), or one per policy (the fraction of its ``episodes`` taking each action
  at each step) when there are more than `MAX_STRIP_ROWS` episodes."""
  per = {p: [a for a in map(_actions, rs) if a is not None] for p, rs in runs.items()}

  def shares(acts_list):
    t = min(len(a) for a in acts_list)
    out = np.zeros((t, len(ACTIONS)))
    for acts in acts_list:
      for i, a in enumerate(acts[:t]):
        if a in ACTIONS:
          out[i, ACTIONS.index(a)] += 1.0
    return out / len(acts_list)

  if sum(len(v) for v in per.values()) <= MAX_STRIP_ROWS:
    return [(p if len(v) == 1 else f"{p} #{i}", shares([a]), 1) for p, v in per.items() for i, a in enumerate(v)]
  return [(f"{p} (share of {len(v)})", shares(v), len(v)) for p, v in per.items() if v]


def set_metric_limits(ax, key: str, top: float) -> None:
  """Fixed y-limits of a metric panel: [0, 1] for IoUs; [0, max(1.1 · top, `MIN_RANGE`)] for displacement and
  drops (integer ticks for drops)."""
  if key in BOUNDED:
    ax.set_ylim(0.0, 1.0)
  elif key in MIN_RANGE:
    ax.set_ylim(0.0, max(1.1 * float(top) if np.isfinite(top) else 0.0, MIN_RANGE[key]))
    if key == "drops":
      from matplotlib.ticker import MaxNLocator  # pylint: disable=import-outside-toplevel

      ax.yaxis.set_major_locator(MaxNLocator(integer=True))


def curves_figure(path: str, runs: Mapping[str, Sequence], title: str = "") -> str:
  """Metric-vs-step curves (mean ± std over episodes) per policy (Fig. 5 style), with the action of every step.

  A policy with one episode gets a marker per step on its curves (view ○, push ▶, grasp ★); below the panels an
  action strip shows every episode's action per step (one row per policy when there are many episodes: its
  colour mixes the actions by their share of the episodes at that step, and the cell names how many pushed (p)
  and grasped (g)). Each
  panel has a y-label and fixed limits (`set_metric_limits`).

  Args:
    path: output PNG.
    runs: policy name → list of `EpisodeResult` (or of dicts ``metric → (T,) list``, with ``actions``).
    title: figure title.
  """
  from matplotlib.lines import Line2D  # pylint: disable=import-outside-toplevel
  from matplotlib.patches import Patch  # pylint: disable=import-outside-toplevel

  plt = _plt()
  strip = _strip_rows(runs)
  strip_h = 0.45 + 0.22 * len(strip) if strip else 0.0
  fig = plt.figure(figsize=(3.9 * len(CURVES), 3.5 + strip_h), layout="constrained")
  grid = fig.add_gridspec(2 if strip else 1, len(CURVES), height_ratios=[3.5, strip_h] if strip else [1])
  ax = [fig.add_subplot(grid[0, j]) for j in range(len(CURVES))]
  t_max, tops = 1, {}
  for p, (policy, results) in enumerate(runs.items()):
    colour = POLICY_COLOURS[p % len(POLICY_COLOURS)]
    for a, (key, label, ylabel) in zip(ax, CURVES):
      series = [s for s in (_series(r, key) for r in results) if s is not None and s.size]
      a.set_title(label)
      a.set_ylabel(ylabel)
      a.set_xlabel("step")
      if not series:
        continue
      t = min(len(s) for s in series)
      t_max = max(t_max, t)
      arr = np.stack([s[:t] for s in series])
      m, sd = arr.mean(0), arr.std(0)
      x = np.arange(t)
      a.plot(x, m, label=policy, color=colour, zorder=2)
      a.fill_between(x, np.maximum(m - sd, 0.0), m + sd, alpha=0.2, color=colour, lw=0)
      acts = _actions(results[0]) if len(results) == 1 else None
      if acts is not None:
        for name in ACTIONS:
          sel = [i for i in range(min(t, len(acts))) if acts[i] == name]
          if sel:
            c, mk = ACTION_STYLE[name]
            a.plot(x[sel], m[sel], mk, ls="none", color=c, mec="black", mew=0.5, ms=9 if name == "grasp" else 6,
                   zorder=3, clip_on=False)
      tops[key] = max(tops.get(key, 0.0), float(np.max(m + sd)))
  for a, (key, _, _) in zip(ax, CURVES):
    set_metric_limits(a, key, tops.get(key, 0.0))
    a.set_xlim(-0.5, t_max - 0.5)
  policy_handles = ax[0].get_legend_handles_labels()
  marker_handles = [Line2D([], [], ls="none", marker=ACTION_STYLE[n][1], color=ACTION_STYLE[n][0], mec="black",
                           mew=0.5, ms=9 if n == "grasp" else 6, label=n) for n in ACTIONS]
  fig.legend(policy_handles[0] + marker_handles, policy_handles[1] + list(ACTIONS), fontsize=8,
             loc="outside right upper", title="policy / action")
  if strip:
    from matplotlib.colors import to_rgb  # pylint: disable=import-outside-toplevel

    sa = fig.add_subplot(grid[1, :])
    t = max(len(sh) for _, sh, _ in strip)
    colours = np.asarray([to_rgb(ACTION_STYLE[n][0]) for n in ACTIONS])
    rgb = np.ones((len(strip), t, 3))  # white: no record
    for i, (_, sh, n) in enumerate(strip):
      seen = sh.sum(1) > 0
      rgb[i, :len(sh)][seen] = (sh[seen] @ colours) / sh[seen].sum(1, keepdims=True)
      if n > 1:  # a policy row: how many of its episodes pushed / grasped at each step
        for s_, row in enumerate(sh):
          text = " ".join(f"{round(row[k] * n)}{ACTIONS[k][0]}" for k in range(1, len(ACTIONS)) if row[k] > 0)
          if text:
            sa.text(s_, i, text, ha="center", va="center", fontsize=6)
    sa.imshow(rgb, aspect="auto", interpolation="nearest", extent=(-0.5, t - 0.5, len(strip) - 0.5, -0.5))
    sa.set_yticks(range(len(strip)), [name for name, _, _ in strip], fontsize=7)
    sa.set_xticks(range(t) if t <= 40 else np.arange(0, t, 5))
    sa.tick_params(axis="x", labelsize=7)
    sa.set_xlabel("step")
    sa.set_ylabel("episode", fontsize=8)
    sa.set_title("action per step (step 0: the initial view)", fontsize=9)
    sa.legend(handles=[Patch(facecolor=ACTION_STYLE[n][0], label=n) for n in ACTIONS], loc="center left",
              bbox_to_anchor=(1.005, 0.5), fontsize=8, title="action")
  if title:
    fig.suptitle(title)
  fig.savefig(path, dpi=80)
  plt.close(fig)
  return path


def ensure_dir(path: str) -> str:
  os.makedirs(path, exist_ok=True)
  return path
