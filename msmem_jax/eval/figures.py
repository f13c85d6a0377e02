"""Figures of episodes: the belief before/after (E[occupancy] slices with a colour bar, top-down semantic maps
with a class legend and the executed manipulations, a 3-D view of the occupied voxels), and metric-vs-step
curves with the action of every step.

Matplotlib (Agg) is imported lazily, inside the functions; every function writes one PNG and returns its path.
Class names are passed in (``class_names``); without them `belief_figure` takes the object library's
(``sim.library.default_library().names``, imported on that call only).
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np

#: (key, title, y-label with the unit) of the curve panels.
CURVES = (("occupancy_miou", "occupancy mIoU", "mean IoU of free, occupied (0–1)"),
          ("occupancy_iou_occupied", "occupied IoU", "IoU of occupied voxels (0–1)"),
          ("semantic_miou", "semantic mIoU", "mean IoU of top-down classes (0–1)"),
          ("displacement", "Σ displacement", "Σ planar displacement (m)"),
          ("drops", "dropped objects", "objects dropped (count)"))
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
#: Resolution of the saved PNGs and the font sizes (points) of panel titles, axis labels and tick labels: with
#: panels about 4 inches wide, the text stays readable at the saved size.
DPI = 100
TITLE_SIZE, LABEL_SIZE, TICK_SIZE = 10, 9, 8
#: The 3-D belief view: (elevation, azimuth) in degrees (from above, right of the open front), and the most cubes
#: drawn along an axis (finer grids are drawn in blocks).
VIEW_3D = (28.0, -62.0)
MAX_3D_CELLS = 40
#: Face and edge RGBA of the 3-D voxels with no object class.
BACKGROUND_3D = ((0.6, 0.6, 0.6, 0.12), (0.4, 0.4, 0.4, 0.15))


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


def _class_colours(plt, n: int) -> np.ndarray:
  """``(n, 4)`` RGBA of the class ids: tab20, the background (``0``) in light grey."""
  colours = plt.get_cmap("tab20")(np.arange(n) % 20)
  colours[0] = (0.85, 0.85, 0.85, 1.0)
  return colours


def _block_reduce(x: np.ndarray, f: int, fill, op) -> np.ndarray:
  """``x`` reduced by ``op`` over blocks of ``f`` cells along every axis (padded with ``fill`` to a multiple)."""
  if f == 1:
    return x
  x = np.pad(x, [(0, -s % f) for s in x.shape], constant_values=fill)
  blocks = x.reshape(sum(((s // f, f) for s in x.shape), ()))
  return op(blocks, axis=tuple(range(1, 2 * x.ndim, 2)))


def draw_belief_3d(ax, occupancy, classes, grid, colours, max_cells: int = MAX_3D_CELLS) -> tuple[int, int]:
  """The voxels of ``occupancy`` (``(X, Y, Z)`` E[occupancy]) above 0.5 as cubes on a 3-D axis, each coloured by
  its column's id in ``classes`` (``(X, Y)``, into ``colours``); voxels with no object class (``0``: the
  background, e.g. a shelf board, or not observed) are faint grey (`BACKGROUND_3D`), so they hide no object.

  A grid with more than ``max_cells`` voxels along an axis is drawn in cubic blocks (occupied if any voxel in
  it is; the block's class is the largest id of its occupied columns). The view (`VIEW_3D`) looks from above
  and to the right of the shelf's open front (``y = grid.lower[1]``).

  Returns:
    ``(cubes, block)``: how many cubes are filled (voxels or blocks), and the edge of one in voxels.
  """
  from matplotlib.ticker import MaxNLocator  # pylint: disable=import-outside-toplevel

  occ = np.asarray(occupancy) > 0.5
  f = max(1, -(-max(occ.shape) // max(1, int(max_cells))))
  filled = _block_reduce(occ, f, False, np.any)
  column = _block_reduce(np.where(occ.any(-1), np.asarray(classes), -1), f, -1, np.max)
  known = (column > 0)[..., None]
  rgba = np.where(known, colours[np.clip(column, 0, len(colours) - 1)], BACKGROUND_3D[0])
  faces = np.broadcast_to(rgba[:, :, None, :], filled.shape + (4,))
  lines = np.broadcast_to(np.where(known, (0.0, 0.0, 0.0, 0.3), BACKGROUND_3D[1])[:, :, None, :], faces.shape)
  edges = [np.minimum(grid.lower[a] + grid.voxel_size * f * np.arange(filled.shape[a] + 1), grid.upper[a])
           for a in range(3)]
  if filled.any():
    ax.voxels(*np.meshgrid(*edges, indexing="ij"), filled, facecolors=faces, edgecolors=lines, linewidth=0.2)
  else:
    ax.text2D(0.5, 0.5, "no voxel with E[occupancy] > 0.5", transform=ax.transAxes, ha="center", fontsize=TICK_SIZE)
  ext = [(float(grid.lower[a]), float(grid.upper[a])) for a in range(3)]
  ax.set(xlim=ext[0], ylim=ext[1], zlim=ext[2])
  ax.set_box_aspect([hi - lo for lo, hi in ext], zoom=1.3)
  ax.view_init(elev=VIEW_3D[0], azim=VIEW_3D[1])
  for axis, name in zip((ax.xaxis, ax.yaxis, ax.zaxis), "xyz"):
    axis.set_major_locator(MaxNLocator(3))
    axis.set_label_text(f"{name} (m)", fontsize=TICK_SIZE)
    axis.labelpad = -2
  ax.tick_params(labelsize=TICK_SIZE - 1, pad=0)
  return int(filled.sum()), f


def belief_figure(path: str, result, grid, class_names: Sequence[str] | None = None,
                  heights: Sequence[float] | None = None, n_slices: int = 3, view_3d: bool = True,
                  dpi: int = DPI) -> str:
  """The belief at the start (after the first view) and at the end of an episode, beside the ground truth.

  Per stage (start, end) two rows: E[occupancy] at ``n_slices`` heights (default: spread over the true objects'
  height; ``heights`` in metres above the grid's floor overrides them) with one colour bar (0 free, 0.5 not
  observed, 1 occupied); then the estimated top-down classes (unobserved cells blank), the true classes and, with
  ``view_3d``, the voxels with E[occupancy] > 0.5 in 3-D coloured by their estimated class (`draw_belief_3d`).
  The executed pushes and grasps of the episode (`draw_actions`) are drawn on the top-down class panels; one
  legend names the classes present and the action marks.

  Args:
    path: output PNG.
    result: an `EpisodeResult` (``belief_start``, ``belief``, ``ground_truth_start``, ``ground_truth``,
      ``steps``, ``policy``).
    grid: the belief's `GridSpec`.
    class_names: the name of every class id (``[0]`` the background); None: the object library's
      (``sim.library.default_library().names``); ids beyond them show as ``class c``.
    heights, n_slices: the E[occupancy] slices (above).
    view_3d: add the 3-D panel of each stage.
    dpi: resolution of the PNG.
  """
  from matplotlib.colors import BoundaryNorm, ListedColormap  # pylint: disable=import-outside-toplevel
  from matplotlib.patches import Patch  # pylint: disable=import-outside-toplevel

  from msmem_jax.belief import estimated_class, expected_occupancy, semantic_uncertainty

  plt = _plt()
  if class_names is None:
    from msmem_jax.sim.library import default_library  # pylint: disable=import-outside-toplevel

    class_names = default_library().names
  if heights is None:
    ks = _slice_heights(grid, result.ground_truth_start, max(1, int(n_slices)))
  else:
    ks = sorted({min(grid.shape[2] - 1, max(0, int(h / grid.voxel_size))) for h in heights})
  ext = [grid.lower[0], grid.upper[0], grid.lower[1], grid.upper[1]]
  n = int(np.asarray(result.belief.semantic).shape[-1])
  colours = _class_colours(plt, n)  # unobserved cells stay blank (white)
  cmap, norm = ListedColormap(colours), BoundaryNorm(np.arange(n + 1) - 0.5, n)
  names = list(class_names) + [f"class {c}" for c in range(len(class_names), n)]
  cols = max(len(ks), 3 if view_3d else 2)
  width = 3.9  # inches per panel: titles and ticks stay readable at `dpi`
  height = width * (ext[3] - ext[2]) / max(ext[1] - ext[0], 1e-9) + 0.9
  fig = plt.figure(figsize=(width * cols + 3.0, 4 * height + 0.4), layout="constrained")
  cells = fig.add_gridspec(4, cols)
  steps = _steps_of(result)
  bounds = _action_bounds(steps)  # a push may start in front of the shelf: widen the top-down view to show it
  lo = np.minimum(ext[::2], bounds[0] - 0.02) if bounds is not None else np.asarray(ext[::2])
  hi = np.maximum(ext[1::2], bounds[1] + 0.02) if bounds is not None else np.asarray(ext[1::2])
  rows = (("start", result.belief_start, result.ground_truth_start), ("end", result.belief, result.ground_truth))
  present: set[int] = set()
  flat = []
  for r, (name, belief, gt) in enumerate(rows):
    occ = np.asarray(expected_occupancy(belief))
    slices = [fig.add_subplot(cells[2 * r, j]) for j in range(len(ks))]
    for a, k in zip(slices, ks):
      im = a.imshow(occ[:, :, k].T, origin="lower", extent=ext, vmin=0, vmax=1, cmap="viridis")
      a.set_title(f"{name}: E[occupancy], z = {grid.lower[2] + (k + 0.5) * grid.voxel_size:.3f} m",
                  fontsize=TITLE_SIZE)
    bar = fig.colorbar(im, ax=slices, fraction=0.04, pad=0.01, aspect=12)
    bar.set_label("E[occupancy]", fontsize=LABEL_SIZE)
    bar.set_ticks([0.0, 0.5, 1.0], labels=["0 free", "0.5 unseen", "1 occupied"], fontsize=TICK_SIZE)
    unseen = np.asarray(semantic_uncertainty(belief)) >= 1.0 - 1e-6  # still at the prior: shown blank
    est_ids = np.asarray(estimated_class(belief))
    est = np.ma.masked_array(est_ids, unseen)
    true = np.asarray(gt.class_map)
    a_est, a_true = fig.add_subplot(cells[2 * r + 1, 0]), fig.add_subplot(cells[2 * r + 1, 1])
    a_est.imshow(est.T, origin="lower", extent=ext, cmap=cmap, norm=norm, interpolation="nearest")
    a_est.set_title(f"{name}: estimated class (top-down)\nblank: not observed", fontsize=TITLE_SIZE)
    a_true.imshow(true.T, origin="lower", extent=ext, cmap=cmap, norm=norm, interpolation="nearest")
    a_true.set_title(f"{name}: ground-truth classes (top-down)", fontsize=TITLE_SIZE)
    present |= set(np.unique(true).tolist()) | set(np.unique(est.compressed()).tolist())
    for a in (a_est, a_true):
      draw_actions(a, steps)
      a.set_xlim(lo[0], hi[0])
      a.set_ylim(lo[1], hi[1])
    flat += slices + [a_est, a_true]
    if view_3d:
      a3 = fig.add_subplot(cells[2 * r + 1, 2], projection="3d")
      _, block = draw_belief_3d(a3, occ, np.where(unseen, 0, est_ids), grid, colours)
      a3.set_title(f"{name}: voxels with E[occupancy] > 0.5 (3-D)\ncoloured by estimated class"
                   + (f" (blocks of {block}³)" if block > 1 else ""), fontsize=TITLE_SIZE)
  for a in flat:
    a.set_xlabel("x (m)", fontsize=LABEL_SIZE)
    a.set_ylabel("y (m, into the shelf)", fontsize=LABEL_SIZE)
    a.tick_params(labelsize=TICK_SIZE)
  handles = [Patch(facecolor=colours[c], edgecolor="black", label=f"{c}: {names[c]}")
             for c in sorted(present) if 0 <= c < n]
  fig.legend(handles=handles + _action_handles(), loc="outside right center", fontsize=LABEL_SIZE,
             title="classes / actions", title_fontsize=LABEL_SIZE)
  fig.suptitle(f"policy {result.policy}: belief after the first view (start) and after the episode (end)\nactions: "
               + action_count_text(steps[1:]), fontsize=TITLE_SIZE + 2)
  fig.savefig(path, dpi=dpi)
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


def _panel_note(ax, text: str) -> None:
  """A grey note in the middle of a metric panel (``"none: 0 at every step"``, ``"no data"``)."""
  ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.35", fontsize=LABEL_SIZE + 1,
          bbox=dict(boxstyle="round", facecolor="white", edgecolor="0.7"))


def curves_figure(path: str, runs: Mapping[str, Sequence], title: str = "", columns: int = 3,
                  dpi: int = DPI) -> str:
  """Metric-vs-step curves (mean ± std over episodes) per policy (Fig. 5 style), with the action of every step.

  The panels of `CURVES` fill ``columns`` columns, the legend (policies, action markers) the next free cell. A
  policy with one episode gets a marker per step on its curves (view ○, push ▶, grasp ★); below the panels an
  action strip shows every episode's action per step (one row per policy when there are many episodes: its
  colour mixes the actions by their share of the episodes at that step, and the cell names how many pushed (p)
  and grasped (g)). Each panel has a y-label with its unit and fixed limits (`set_metric_limits`); a metric
  that is 0 throughout (no displacement, no drops) says so in its panel, and one no run records says "no data".

  Args:
    path: output PNG.
    runs: policy name → list of `EpisodeResult` (or of dicts ``metric → (T,) list``, with ``actions``).
    title: figure title.
    columns: panels per row.
    dpi: resolution of the PNG.
  """
  from matplotlib.lines import Line2D  # pylint: disable=import-outside-toplevel
  from matplotlib.patches import Patch  # pylint: disable=import-outside-toplevel
  from matplotlib.ticker import MaxNLocator  # pylint: disable=import-outside-toplevel

  plt = _plt()
  columns = max(1, int(columns))
  panel_rows = -(-(len(CURVES) + 1) // columns)  # + one cell for the legend (it goes outside if none is free)
  strip = _strip_rows(runs)
  strip_h = 0.8 + 0.25 * len(strip) if strip else 0.0
  fig = plt.figure(figsize=(4.2 * columns + (0.0 if len(CURVES) % columns else 1.8), 3.2 * panel_rows + strip_h),
                   layout="constrained")
  heights = [3.2] * panel_rows + ([strip_h] if strip else [])
  cells = fig.add_gridspec(len(heights), columns, height_ratios=heights)
  ax = [fig.add_subplot(cells[j // columns, j % columns]) for j in range(len(CURVES))]
  t_max, tops = 1, {}
  for p, (policy, results) in enumerate(runs.items()):
    colour = POLICY_COLOURS[p % len(POLICY_COLOURS)]
    for a, (key, _, _) in zip(ax, CURVES):
      series = [s for s in (_series(r, key) for r in results) if s is not None and s.size]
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
  for a, (key, label, ylabel) in zip(ax, CURVES):
    a.set_title(label, fontsize=TITLE_SIZE + 1)
    a.set_ylabel(ylabel, fontsize=LABEL_SIZE)
    a.set_xlabel("step", fontsize=LABEL_SIZE)
    a.tick_params(labelsize=TICK_SIZE)
    set_metric_limits(a, key, tops.get(key, 0.0))
    a.set_xlim(-0.5, t_max - 0.5)
    a.xaxis.set_major_locator(MaxNLocator(integer=True))  # steps are whole numbers
    if key not in tops:
      _panel_note(a, "no data")
    elif key in MIN_RANGE and tops[key] == 0.0:
      _panel_note(a, "none: 0 at every step")
  policy_handles = ax[0].get_legend_handles_labels()
  marker_handles = [Line2D([], [], ls="none", marker=ACTION_STYLE[n][1], color=ACTION_STYLE[n][0], mec="black",
                           mew=0.5, ms=9 if n == "grasp" else 6, label=n) for n in ACTIONS]
  where = dict(loc="outside right upper")
  if len(CURVES) % columns:  # the legend takes the first free cell of the panel grid
    cell = fig.add_subplot(cells[len(CURVES) // columns, len(CURVES) % columns])
    cell.axis("off")
    where = dict(loc="center", bbox_to_anchor=(0.5, 0.5), bbox_transform=cell.transAxes)
  fig.legend(policy_handles[0] + marker_handles, policy_handles[1] + list(ACTIONS), fontsize=LABEL_SIZE,
             title="policy / action", title_fontsize=LABEL_SIZE, **where)
  if strip:
    from matplotlib.colors import to_rgb  # pylint: disable=import-outside-toplevel

    sa = fig.add_subplot(cells[panel_rows, :])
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
            sa.text(s_, i, text, ha="center", va="center", fontsize=TICK_SIZE - 1)
    sa.imshow(rgb, aspect="auto", interpolation="nearest", extent=(-0.5, t - 0.5, len(strip) - 0.5, -0.5))
    sa.set_yticks(range(len(strip)), [name for name, _, _ in strip], fontsize=TICK_SIZE)
    sa.set_xticks(range(t) if t <= 40 else np.arange(0, t, 5))
    sa.tick_params(axis="x", labelsize=TICK_SIZE)
    sa.set_xlabel("step", fontsize=LABEL_SIZE)
    sa.set_ylabel("episode", fontsize=LABEL_SIZE)
    sa.set_title("action per step (step 0: the initial view)", fontsize=TITLE_SIZE)
    sa.legend(handles=[Patch(facecolor=ACTION_STYLE[n][0], label=n) for n in ACTIONS], loc="center left",
              bbox_to_anchor=(1.005, 0.5), fontsize=LABEL_SIZE, title="action", title_fontsize=LABEL_SIZE)
  if title:
    fig.suptitle(title, fontsize=TITLE_SIZE + 2)
  fig.savefig(path, dpi=dpi)
  plt.close(fig)
  return path


def ensure_dir(path: str) -> str:
  os.makedirs(path, exist_ok=True)
  return path
