"""The episode figures (`eval.figures`) and the per-step table of `msmem run` on a hand-built episode (no
simulation): one view, one push and one grasp after the initial view. The figures' artists are inspected: the
action strip and legends name the three skills, the top-down panels carry the push arrow and the grasp, the
belief figure has a colour bar, a class legend and several z-slices, and all-zero series sit on fixed axes."""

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
  # fixed limits: IoUs in [0, 1]; displacement and drops (all zero here) on a small positive range
  for key, a in zip((k for k, _, _ in figures.CURVES), curves):
    lo, hi = a.get_ylim()
    if key in figures.BOUNDED:
      assert (lo, hi) == (0.0, 1.0)
    else:
      assert lo == 0.0 and hi == pytest.approx(figures.MIN_RANGE[key])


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
  strip = next(a for a in fig.axes if a.get_title().startswith("action per step"))
  assert [t.get_text() for t in strip.get_yticklabels()] == ["ms-mem #0", "ms-mem #1", "push-only #0", "push-only #1"]


def test_belief_figure_has_colour_bar_class_legend_slices_and_the_manipulations(tmp_path, kept):
  figures.belief_figure(str(tmp_path / "belief.png"), _result(), GRID, NAMES)
  assert (tmp_path / "belief.png").stat().st_size > 1000
  (fig,) = kept
  titles = [a.get_title() for a in fig.axes]
  assert sum("start: E[occupancy], z =" in t for t in titles) == 3  # three z-slices per row
  assert sum("end: E[occupancy], z =" in t for t in titles) == 3
  assert sum(a.get_ylabel() == "E[occupancy]" for a in fig.axes) == 2  # one colour bar per row
  legend = _texts(fig.legends[0])
  assert {"0: background", "1: cereal", "3: bottle"} <= set(legend)
  assert any(t.startswith("push") for t in legend) and any(t.startswith("grasp") for t in legend)
  top_down = [a for a in fig.axes if "class" in a.get_title()]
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
