"""The episode figures (`eval.figures`) and the per-step table of `msmem run` on a hand-built episode (no
simulation): one view, one push and one grasp after the initial view. The figures' artists are inspected: the
action strip and legends name the three skills, the top-down panels carry the push arrow and the grasp, the
belief figure has a labelled colour bar, a legend of class names, several z-slices and a 3-D view of the occupied
voxels coloured by class, every curve has a y-label with its unit, all-zero series sit on fixed axes with a
"none" note, and the text is large enough to read at the saved size."""

import json
from typing import NamedTuple

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from msmem_jax import cli  # noqa: E402
from msmem_jax.belief import Belief, uniform_prior  # noqa: E402
from msmem_jax.eval import figures  # noqa: E402
from msmem_jax.eval.episodes import EpisodeResult, StepLog  # noqa: E402
from msmem_jax.geometry.grid import GridSpec  # noqa: E402

GRID = GridSpec.preset("tiny")  # 40 × 20 × 13 voxels of 2 cm, x ∈ [-0.4, 0.4], y ∈ [0, 0.4]
NAMES = ("background", "cereal", "can", "bottle")


class _GT(NamedTuple):
  occupancy: np.ndarray
  class_map: np.ndarray
  voxel_class: np.ndarray


def _step(step, action, index, **kw):
  base = dict(step=step, action=action, index=index, next_view=index, value=0.1 * step, view_utility=0.0,
              best_push=0.0, best_grasp=0.0, cdc=0.0, success=True, moved=0, occupancy_miou=0.5 + 0.05 * step,
              occupancy_iou_occupied=0.3, semantic_miou=0.4, displacement=0.0, drops=0, removed=0,
              manipulation_allowed=True, t_candidates=0.0, t_decide=0.0, t_execute=0.0, t_observe=0.0)
  base.update(kw)
  return StepLog(**base)


def _result(policy="ms-mem"):
  nx, ny, nz = GRID.shape
  occ = np.zeros(GRID.shape, bool)
  occ[10:15, 5:10, :6] = True
  occ[25:30, 8:12, :9] = True
  cls = np.zeros((nx, ny), np.int32)
  cls[10:15, 5:10], cls[25:30, 8:12] = 1, 3
  gt = _GT(occ, cls, np.where(occ, cls[..., None], 0))
  prior = uniform_prior(GRID, len(NAMES))
  alpha = np.where(occ, 9.0, 1.0)[..., None]
  seen = Belief(np.concatenate([alpha, np.ones_like(alpha)], -1).astype(np.float32),
                np.asarray(prior.semantic).copy())
  sem = np.asarray(seen.semantic)
  sem[cls > 0, cls[cls > 0]] = 60.0
  steps = [_step(0, "view", 245), _step(1, "view", 12),
           _step(2, "push", 3, push_start=(-0.2, 0.05), push_end=(-0.2, 0.2), moved=1),
           _step(3, "grasp", 0, grasp_center=(0.15, 0.2, 0.08), grasp_baseline=(1.0, 0.0, 0.0), grasp_width=0.07,
                 removed=1)]
  return EpisodeResult(policy, steps, None, None, prior, seen, gt, gt, 0)


@pytest.fixture
def kept(monkeypatch):
  """The figures the functions close, kept open for inspection."""
  figs, close = [], plt.close
  monkeypatch.setattr(plt, "close", figs.append)
  yield figs
  for f in figs:
    close(f)


def _texts(legend):
  return [t.get_text() for t in legend.get_texts()]


def test_curves_show_the_action_of_every_step_and_fixed_axes(tmp_path, kept):
  path = figures.curves_figure(str(tmp_path / "curves.png"), {"ms-mem": [_result()]}, "one episode")
  assert (tmp_path / "curves.png").stat().st_size > 1000 and path.endswith("curves.png")
  (fig,) = kept
  panels = {a.get_title(): a for a in fig.axes}
  curves = [panels[label] for _, label, _ in figures.CURVES]
  assert all(a.get_ylabel() for a in curves)  # a y-label on every panel
  # the action strip: one cell per step, coloured view / push / grasp, with a legend of the three skills
  strip = next(a for a in fig.axes if a.get_title().startswith("action per step"))
  assert _texts(strip.get_legend()) == ["view", "push", "grasp"]
  from matplotlib.colors import to_rgb
  want = [to_rgb(figures.ACTION_STYLE[a][0]) for a in ("view", "view", "push", "grasp")]
  np.testing.assert_allclose(np.asarray(strip.images[0].get_array())[0], want)
  assert not strip.texts  # an episode row needs no counts
  # markers on the curves: the grasp star at step 3, the push triangle at step 2; the legend names both
  assert _texts(fig.legends[0]) == ["ms-mem", "view", "push", "grasp"]
  marks = {ln.get_marker(): ln.get_xdata().tolist() for ln in curves[0].get_lines() if ln.get_linestyle() == "None"}
  assert marks["*"] == [3] and marks[">"] == [2] and marks["o"] == [0, 1]
  # fixed limits: IoUs in [0, 1]; displacement and drops (all zero here) on a small positive range, saying "none"
  for key, a in zip((k for k, _, _ in figures.CURVES), curves):
    lo, hi = a.get_ylim()
    notes = [t.get_text() for t in a.texts]
    if key in figures.BOUNDED:
      assert (lo, hi) == (0.0, 1.0) and not notes
    else:
      assert lo == 0.0 and hi == pytest.approx(figures.MIN_RANGE[key]) and hi > 0
      assert notes == ["none: 0 at every step"]
  # y-labels name the unit; x ticks are whole steps
  units = {k: a.get_ylabel() for (k, _, _), a in zip(figures.CURVES, curves)}
  assert all(units[k].endswith("(0–1)") for k in figures.BOUNDED)
  assert units["displacement"].endswith("(m)") and units["drops"].endswith("(count)")
  fig.canvas.draw()
  for a in curves:
    ticks = [t for t in a.get_xticks() if -0.5 <= t <= 3.5]
    assert ticks == [0, 1, 2, 3]


def test_curves_accept_table1_dicts_and_scale_nonzero_series(tmp_path, kept):
  runs = {p: [dict(actions=["view", "push", "view", "grasp"], occupancy_miou=[0.5, 0.6, 0.6, 0.7],
                   occupancy_iou_occupied=[0.2, 0.3, 0.3, 0.4], semantic_miou=[0.1, 0.2, 0.2, 0.3],
                   displacement=[0.0, 0.05, 0.05, 0.06], drops=[0, 0, 0, 2]) for _ in range(2)]
          for p in ("ms-mem", "push-only")}
  figures.curves_figure(str(tmp_path / "c.png"), runs)
  (fig,) = kept
  panels = {a.get_title(): a for a in fig.axes}
  assert panels["Σ displacement"].get_ylim() == pytest.approx((0.0, 0.066))
  assert panels["dropped objects"].get_ylim() == pytest.approx((0.0, 2.2))
  assert not panels["Σ displacement"].texts and not panels["dropped objects"].texts  # not zero: no note
  strip = next(a for a in fig.axes if a.get_title().startswith("action per step"))
  assert [t.get_text() for t in strip.get_yticklabels()] == ["ms-mem #0", "ms-mem #1", "push-only #0", "push-only #1"]


def test_belief_figure_has_colour_bar_class_legend_slices_and_the_manipulations(tmp_path, kept):
  figures.belief_figure(str(tmp_path / "belief.png"), _result(), GRID, NAMES)
  assert (tmp_path / "belief.png").stat().st_size > 1000
  (fig,) = kept
  titles = [a.get_title() for a in fig.axes]
  assert sum("start: E[occupancy], z =" in t for t in titles) == 3  # three z-slices per row
  assert sum("end: E[occupancy], z =" in t for t in titles) == 3
  bars = [a for a in fig.axes if a.get_ylabel() == "E[occupancy]"]
  assert len(bars) == 2  # one colour bar per stage, its ticks named
  for bar in bars:
    assert [t.get_text() for t in bar.get_yticklabels()] == ["0 free", "0.5 unseen", "1 occupied"]
  legend = _texts(fig.legends[0])
  assert {"0: background", "1: cereal", "3: bottle"} <= set(legend)
  assert any(t.startswith("push") for t in legend) and any(t.startswith("grasp") for t in legend)
  top_down = [a for a in fig.axes if "class" in a.get_title() and a.name != "3d"]
  assert len(top_down) == 4
  for a in top_down:
    arrows = [t for t in a.texts if getattr(t, "arrow_patch", None) is not None]
    assert len(arrows) == 1  # the push, start → end
    assert arrows[0].xy == (-0.2, 0.2) and arrows[0].xyann == (-0.2, 0.05)
    assert {t.get_text().strip() for t in a.texts if t not in arrows} == {"2", "3"}  # step numbers
    stars = [ln for ln in a.get_lines() if ln.get_marker() == "*"]
    assert len(stars) == 1 and stars[0].get_xdata().tolist() == [0.15]
    (baseline,) = [ln for ln in a.get_lines() if ln.get_marker() == "o"]  # pad to pad, along the baseline
    assert np.allclose(baseline.get_xdata(), [0.115, 0.185]) and np.allclose(baseline.get_ydata(), 0.2)
  assert "actions: 1 view, 1 push, 1 grasp" in fig._suptitle.get_text()


def test_belief_figure_shows_the_occupied_voxels_in_3d(tmp_path, kept):
  figures.belief_figure(str(tmp_path / "belief.png"), _result(), GRID, NAMES)
  (fig,) = kept
  views = [a for a in fig.axes if a.name == "3d"]
  assert [a.get_title().split(":")[0] for a in views] == ["start", "end"]
  assert all("E[occupancy] > 0.5" in a.get_title() for a in views)
  start, end = views
  assert not start.collections and [t.get_text() for t in start.texts] == ["no voxel with E[occupancy] > 0.5"]
  # the two boxes (E = 0.9): ax.voxels draws every occupied voxel with a face in view, i.e. all but the interior
  assert len(end.collections) == (5 * 5 * 6 - 3 * 3 * 4) + (5 * 4 * 9 - 3 * 2 * 7)
  assert (start.elev, start.azim) == figures.VIEW_3D and end.get_zlim() == pytest.approx((GRID.lower[2],
                                                                                          GRID.upper[2]))
  figures.belief_figure(str(tmp_path / "flat.png"), _result(), GRID, NAMES, view_3d=False, n_slices=4)
  flat = kept[1]
  assert not [a for a in flat.axes if a.name == "3d"]
  assert sum("end: E[occupancy], z =" in a.get_title() for a in flat.axes) == 4


def test_3d_voxels_take_their_columns_class_colour_and_coarse_grids_are_blocked(kept, monkeypatch):
  res = _result()
  occ = np.asarray(res.belief.occupancy[..., 0] / res.belief.occupancy.sum(-1))  # E[occupancy]: 0.9 or 0.5
  classes = np.asarray(res.ground_truth.class_map)
  colours = figures._class_colours(plt, len(NAMES))  # pylint: disable=protected-access
  fig = plt.figure()
  ax = fig.add_subplot(projection="3d")
  drawn = {}
  monkeypatch.setattr(ax, "voxels", lambda *args, **kw: drawn.update(args=args, **kw))
  assert figures.draw_belief_3d(ax, occ, classes, GRID, colours) == (5 * 5 * 6 + 5 * 4 * 9, 1)
  filled, faces = drawn["args"][3], np.asarray(drawn["facecolors"])
  assert filled.shape == GRID.shape and drawn["args"][0].shape == tuple(s + 1 for s in GRID.shape)
  np.testing.assert_allclose(faces[12, 7, 3], colours[1])  # inside the class-1 box
  np.testing.assert_allclose(faces[27, 10, 8], colours[3])  # inside the class-3 box
  # a grid finer than max_cells along an axis: blocks of 2 (any voxel occupied), the largest class id in it
  assert figures.draw_belief_3d(ax, occ, classes, GRID, colours, max_cells=20) == (3 * 3 * 3 + 3 * 2 * 5, 2)
  filled, faces = drawn["args"][3], np.asarray(drawn["facecolors"])
  assert filled.shape == (20, 10, 7) and filled[5:8, 2:5, :3].all() and filled[12:15, 4:6, :5].all()
  np.testing.assert_allclose(faces[6, 3, 0], colours[1])
  np.testing.assert_allclose(drawn["args"][0][-1, 0, 0], GRID.upper[0])  # the block edges end at the grid's
  # occupied voxels with no object class (background, e.g. a shelf board): faint, so they hide no object
  figures.draw_belief_3d(ax, occ, np.zeros_like(classes), GRID, colours)
  np.testing.assert_allclose(np.asarray(drawn["facecolors"])[12, 7, 3], figures.BACKGROUND_3D[0])
  assert figures.BACKGROUND_3D[0][3] < 0.5
  plt.close(fig)


def test_belief_figure_names_the_librarys_classes_by_default(tmp_path, kept):
  from msmem_jax.sim.library import default_library  # pylint: disable=import-outside-toplevel

  names = default_library().names
  figures.belief_figure(str(tmp_path / "belief.png"), _result(), GRID)
  classes = [t for t in _texts(kept[0].legends[0]) if t[0].isdigit()]
  assert classes == [f"0: {names[0]}", f"1: {names[1]}", f"3: {names[3]}"]


def _all_text(fig):
  from matplotlib.text import Text  # pylint: disable=import-outside-toplevel

  return [t for t in fig.findobj(Text) if t.get_text().strip() and t.get_visible()]


@pytest.mark.parametrize("which", ["belief", "curves"])
def test_figure_text_is_readable_at_the_saved_size(tmp_path, kept, which):
  """At least 7 pt at `figures.DPI` (about 10 px) for every text; the PNG is not so wide that a screen shrinks
  it much; the curves' legend sits in the free cell of the panel grid, clear of every panel."""
  from matplotlib.image import imread  # pylint: disable=import-outside-toplevel

  path = str(tmp_path / f"{which}.png")
  if which == "belief":
    figures.belief_figure(path, _result(), GRID, NAMES)
  else:
    figures.curves_figure(path, {"ms-mem": [_result()]}, "one episode")
  (fig,) = kept
  assert min(t.get_fontsize() for t in _all_text(fig)) >= 7
  height, width = imread(path).shape[:2]
  assert figures.DPI == 100 and width <= 1600 and height <= 1300
  assert (width, height) == pytest.approx(tuple(fig.get_size_inches() * figures.DPI), abs=1)
  if which == "curves":
    fig.canvas.draw()
    box = fig.legends[0].get_window_extent()
    panels = [a for a in fig.axes if a.get_title() in {label for _, label, _ in figures.CURVES}]
    assert len(panels) == len(figures.CURVES)
    assert not any(box.overlaps(a.get_window_extent()) for a in panels)
    assert 0 <= box.x0 and box.x1 <= fig.bbox.x1


def test_step_table_names_the_action_of_every_step():
  text = cli.step_table(_result())
  lines = text.splitlines()
  assert "action" in lines[0] and "occ mIoU" in lines[0]
  assert lines[1].split()[:3] == ["0", "view", "245"] and lines[2].split()[:3] == ["1", "view", "12"]
  assert lines[3].split()[:2] == ["2", "push"] and "(-0.200, 0.050) -> (-0.200, 0.200) m" in lines[3]
  assert lines[4].split()[:2] == ["3", "grasp"] and "width 7.0 cm" in lines[4]
  assert lines[-1] == "ms-mem: 3 actions: 1 view, 1 push, 1 grasp (1 succeeded) (after the initial view)"
  r = _result()
  r.steps[3] = r.steps[3]._replace(success=False)
  assert "grasp (failed)" in cli.step_table(r) and "(0 succeeded)" in cli.step_table(r)


def test_steplog_geometry_fields_default_to_none_and_serialise():
  s = _step(1, "view", 3)
  assert s.push_start is None and s.grasp_center is None and s.grasp_width is None
  assert json.loads(json.dumps(_result().steps[2]._asdict()))["push_end"] == [-0.2, 0.2]


def test_action_strip_of_many_episodes_shows_one_row_per_policy(tmp_path, kept):
  many = [dict(actions=["view", "push" if i % 3 else "view", "grasp"], occupancy_miou=[0.5, 0.6, 0.7])
          for i in range(figures.MAX_STRIP_ROWS + 1)]
  figures.curves_figure(str(tmp_path / "many.png"), {"ms-mem": many})
  (fig,) = kept
  strip = next(a for a in fig.axes if a.get_title().startswith("action per step"))
  n = figures.MAX_STRIP_ROWS + 1
  assert [t.get_text() for t in strip.get_yticklabels()] == [f"ms-mem (share of {n})"]
  # each cell mixes the action colours by their share of the episodes; manipulation counts are written in it
  from matplotlib.colors import to_rgb
  view, push, grasp = (np.asarray(to_rgb(figures.ACTION_STYLE[a][0])) for a in figures.ACTIONS)
  pushes = sum(1 for i in range(n) if i % 3)
  rgb = np.asarray(strip.images[0].get_array())[0]
  np.testing.assert_allclose(rgb[0], view)
  np.testing.assert_allclose(rgb[1], (pushes * push + (n - pushes) * view) / n)
  np.testing.assert_allclose(rgb[2], grasp)
  assert sorted(t.get_text() for t in strip.texts) == sorted([f"{pushes}p", f"{n}g"])
  # metrics no run records: a fixed axis that says so
  panels = {a.get_title(): a for a in fig.axes}
  assert [t.get_text() for t in panels["Σ displacement"].texts] == ["no data"]
  assert not panels["occupancy mIoU"].texts
