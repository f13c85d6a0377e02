"""DOIG's conventions (issue 14 item 4): the manipulated object's own cells are not collateral disturbance
(hand-built before/after beliefs), and ζ_o ΔH, ζ_CDC |U_diff| and IG are in MEM's units (5 mm, 80×60 rays),
so the same scene on the tiny (2 cm) and small (1 cm) grids scores alike."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax.belief import (Belief, certain_changed_cells, estimated_class, expected_occupancy,
                              integrate_observation, semantic_uncertainty, uniform_prior)
from msmem_jax.geometry import GridSpec, Intrinsics, ViewPool
from msmem_jax.info_gain import (MEM_IG_RAYS, MEM_VOXEL_SIZE, DOIGParams, IGParams, all_view_gains, cdc_penalty,
                                 cell_weight, doig, grasp_own_cells, ig_ray_weight, ig_voxel_steps, push_own_cells,
                                 view_information_gain)
from msmem_jax.planner import GeometricPredictor
from msmem_jax.robot.workspace import ShelfSpec
from msmem_jax.testing.synthetic import BoxWorld, render_depth

N_CLS = 5
SURE = 40.0  # extra Dirichlet evidence of a certain cell: K / (K + SURE) = 0.11 < τ_u = 0.5


# ------------------------------------------------------------------------------ own cells, hand-built
H_GRID = GridSpec((0.0, 0.0, 0.0), 0.02, (10, 8, 2))


def _class_map(cells: dict, default=0):
  """Dirichlet ``(10, 8, K)``: every cell certain ``default``; ``cells`` maps (i, j) → class or None (prior)."""
  sem = np.ones(H_GRID.shape2d + (N_CLS,), np.float32)
  sem[..., default] += SURE
  for (i, j), c in cells.items():
    sem[i, j] = 1.0
    if c is not None:
      sem[i, j, c] += SURE
  return sem


def _belief(cells):
  return Belief(jnp.ones(H_GRID.shape + (2,), jnp.float32), jnp.asarray(_class_map(cells)))


TARGET = {(i, j): 1 for i in range(2, 5) for j in range(2, 5) if (i, j) != (3, 3)}  # (3, 3): a background hole
NEIGHBOUR = {(i, j): 2 for i in range(5, 7) for j in range(2, 5)}  # touches the target, another class
BEHIND = {(i, j): 3 for i in range(2, 5) for j in range(6, 8)}
FAR = {(i, j): 1 for i in range(8, 10) for j in range(5, 8)}  # the target's class, not connected to it
BEFORE = {**TARGET, **NEIGHBOUR, **BEHIND, **FAR}


def _cells(mask):
  return {(int(i), int(j)) for i, j in zip(*np.nonzero(np.asarray(mask)))}


def test_grasp_own_cells_are_the_target_object_in_the_before_belief():
  before = _belief(BEFORE)
  p = DOIGParams()
  own = jax.jit(grasp_own_cells, static_argnames=("grid", "params"))
  # centre on an object cell, and centre on the hole (the nearest object cell, within target_radius, seeds it)
  for xy in ((0.05, 0.05), (0.07, 0.07)):
    assert _cells(own(before, jnp.array(xy), H_GRID, p)) == set(TARGET)
  # the neighbour under its own centre; nothing near the centre → nothing; "none" → nothing
  assert _cells(own(before, jnp.array([0.11, 0.07]), H_GRID, p)) == set(NEIGHBOUR)
  assert not _cells(own(before, jnp.array([0.19, 0.01]), H_GRID, p))  # 5.8 cm from the nearest object cell
  assert not _cells(own(before, jnp.array([0.05, 0.05]), H_GRID, DOIGParams(own_cells="none")))
  # batched as decide uses it
  batch = jax.vmap(lambda c: grasp_own_cells(before, c, H_GRID, p))(jnp.array([[0.05, 0.05], [0.17, 0.13]]))
  assert _cells(batch[0]) == set(TARGET) and _cells(batch[1]) == set(FAR)


def test_cdc_counts_only_the_neighbour_when_the_target_is_grasped():
  before = _belief(BEFORE)
  # after: the target's cells are floor, one column of the neighbour and one row of FAR lost their certainty
  after = _belief({**NEIGHBOUR, **BEHIND, **FAR, **{(5, j): None for j in range(2, 5)},
                   **{(i, 5): None for i in range(8, 10)}})
  collateral = {(5, 2), (5, 3), (5, 4), (8, 5), (9, 5)}
  for mode in ("moved", "vacated", "none"):
    p = DOIGParams(certain_in="before", own_cells=mode)
    own = grasp_own_cells(before, jnp.array([0.07, 0.07]), H_GRID, p)
    u = _cells(certain_changed_cells(before, after, p.tau_u, p.certain_in, exclude=own))
    assert u == (collateral if mode != "none" else collateral | set(TARGET))
    # ζ_CDC per 5 mm cell: a 2 cm cell is 16 of them
    assert float(cdc_penalty(before, after, p, own=own, grid=H_GRID)) == pytest.approx(0.05 * 16 * len(u))
  # Eq. 5 as printed (certainty after): the prior cells do not count, the vacated target cells would
  p = DOIGParams(certain_in="after")
  own = grasp_own_cells(before, jnp.array([0.07, 0.07]), H_GRID, p)
  assert not _cells(certain_changed_cells(before, after, p.tau_u, "after", exclude=own))
  assert _cells(certain_changed_cells(before, after, p.tau_u, "after")) == set(TARGET)


def test_push_own_cells_follow_the_first_touched_object():
  before = _belief(BEFORE)
  start, end = jnp.array([0.07, 0.003]), jnp.array([0.07, 0.083])
  # first object cell on the segment: (3, 2), the target; contact y ≈ 0.0408, shift round(2.11) = 2 cells
  moved = {(i, j + 2) for i, j in TARGET}
  onto_floor = {c for c in moved if c not in BEFORE}  # (2, 5), (4, 5); (·, 6) was BEHIND, (·, 4) the target
  assert onto_floor == {(2, 5), (4, 5)}
  got = {m: _cells(push_own_cells(before, start, end, H_GRID, DOIGParams(own_cells=m)))
         for m in ("moved", "vacated", "none")}
  assert got["vacated"] == set(TARGET) and got["moved"] == set(TARGET) | onto_floor and not got["none"]
  # after, as σ_p predicts it: the target's old cells are floor, its new ones class 1, BEHIND's far row prior
  after_cells = {**NEIGHBOUR, **FAR, **BEHIND, **{c: 1 for c in moved}, **{(i, 7): None for i in range(2, 5)}}
  after = _belief(after_cells)
  u = {m: _cells(certain_changed_cells(before, after, 0.5, "before",
                                       exclude=push_own_cells(before, start, end, H_GRID, DOIGParams(own_cells=m))))
       for m in got}
  landed_on = {(2, 6), (3, 6), (4, 6)}  # the pushed object lands on BEHIND: collateral
  disturbed = {(2, 7), (3, 7), (4, 7)}
  vacated = {(2, 2), (3, 2), (4, 2), (2, 3), (4, 3)}  # (·, 4) stays class 1
  assert u["moved"] == landed_on | disturbed
  assert u["vacated"] == landed_on | disturbed | onto_floor
  assert u["none"] == landed_on | disturbed | onto_floor | vacated
  # a push that touches nothing owns nothing
  assert not _cells(push_own_cells(before, jnp.array([0.19, 0.01]), jnp.array([0.19, 0.03]), H_GRID, DOIGParams()))


def test_params_validate_the_new_fields():
  with pytest.raises(ValueError, match="own_cells"):
    DOIGParams(own_cells="target")
  with pytest.raises(ValueError, match="reference_cell"):
    DOIGParams(reference_cell=0.0)
  with pytest.raises(ValueError, match="reference_rays"):
    IGParams(reference_rays=0)
  with pytest.raises(ValueError, match="reference_voxel"):
    IGParams(reference_voxel=-1.0)


# ------------------------------------------------------------------------------------------ units
def test_units_are_mem_at_5mm_and_80x60_rays():
  paper = GridSpec.preset("paper")
  assert MEM_VOXEL_SIZE == paper.voxel_size == 0.005 and MEM_IG_RAYS == 80 * 60
  assert ig_voxel_steps(paper) == 1.0 and ig_ray_weight(MEM_IG_RAYS) == 1.0 and cell_weight(paper) == 1.0
  tiny, small = GridSpec.preset("tiny"), GridSpec.preset("small")
  assert ig_voxel_steps(tiny) == pytest.approx(4.0) and cell_weight(tiny) == pytest.approx(16.0)
  assert ig_voxel_steps(small) == pytest.approx(2.0) and cell_weight(small) == pytest.approx(4.0)
  assert ig_ray_weight(ViewPool.default(stride=40).rays_per_view) == pytest.approx(25.0)  # 16 × 12 rays
  raw = IGParams(reference_rays=None, reference_voxel=None)
  assert ig_voxel_steps(tiny, raw) == 1.0 and ig_ray_weight(192, raw) == 1.0
  assert cell_weight(tiny, DOIGParams(reference_cell=None)) == 1.0


def test_sub_voxel_ig_equals_the_refined_grid_along_axes():
  """A 2 cm voxel counts as two 1 cm voxels of the same p̃: on rays along +y the coarse grid's IG equals the
  raw IG of the grid refined ×2 (each voxel split in 2×2×2 of the same probability), exactly."""
  coarse = GridSpec((0.0, 0.0, 0.0), 0.02, (6, 10, 4))
  fine = GridSpec((0.0, 0.0, 0.0), 0.01, (12, 20, 8))
  rng = np.random.default_rng(0)
  u = rng.uniform(size=coarse.shape)
  p = np.where(u < 0.6, rng.uniform(0.06, 0.94, coarse.shape), np.where(u < 0.9, 0.01, 0.99)).astype(np.float32)
  p_fine = np.repeat(np.repeat(np.repeat(p, 2, 0), 2, 1), 2, 2)
  xs, zs = np.meshgrid((np.arange(12) + 0.5) * 0.01, (np.arange(8) + 0.5) * 0.01, indexing="ij")
  origins = np.stack([xs.ravel(), np.full(xs.size, -0.05), zs.ravel()], -1).astype(np.float32)
  dirs = np.tile(np.array([[0.0, 1.0, 0.0]], np.float32), (xs.size, 1))
  f = np.ones(xs.size, np.float32)
  ref = IGParams(transmission_eps=0.0, near=0.0, reference_rays=None, reference_voxel=0.01)
  g_coarse = float(view_information_gain(p, origins, dirs, f, coarse, ref))
  g_fine = float(view_information_gain(p_fine, origins, dirs, f, fine, ref))
  assert ig_voxel_steps(fine, ref) == 1.0 and ig_voxel_steps(coarse, ref) == 2.0
  assert g_coarse == pytest.approx(g_fine, rel=1e-5)
  per_voxel = float(view_information_gain(p, origins, dirs, f, coarse,
                                          IGParams(transmission_eps=0.0, near=0.0, reference_rays=None,
                                                   reference_voxel=None)))
  assert abs(per_voxel - g_fine) > 0.1 * g_fine  # one step per 2 cm voxel is not the refined grid


def test_ray_weight_is_reference_rays_over_the_views_rays():
  grid = GridSpec.preset("tiny")
  rng = np.random.default_rng(1)
  p = rng.uniform(0.06, 0.94, grid.shape).astype(np.float32)
  pool = ViewPool.default(stride=40).subset(np.arange(0, 300, 60))
  raw = np.asarray(all_view_gains(p, pool, grid, IGParams(reference_rays=None)))
  mem = np.asarray(all_view_gains(p, pool, grid, IGParams()))
  np.testing.assert_allclose(mem, raw * MEM_IG_RAYS / pool.rays_per_view, rtol=1e-6)


# --------------------------------------------------------------------- the same scene on two presets
OBJECTS = (((-0.20, 0.10, 0.0), (-0.10, 0.18, 0.16), 1),  # the target
           ((-0.08, 0.10, 0.0), (0.02, 0.20, 0.12), 2),  # its neighbour, 2 cm to its right
           ((0.10, 0.06, 0.0), (0.22, 0.14, 0.20), 3),
           ((-0.30, 0.24, 0.0), (-0.18, 0.32, 0.22), 4))  # all on 2 cm boundaries: exact on both grids
PRESETS = (("tiny", 40, 8), ("small", 16, 4))  # (grid, IG ray stride, observation stride) of configs.py
VIEWS = np.arange(0, 300, 15)


def _voxelised(grid):
  """The box scene as a front observation would leave it: free space in front of the objects seen once
  (Beta(1, 5), p = 1/6, translucent), object voxels certain, the rest unknown; each object's cells certain of
  its class, cells with nothing but free space certain background, the others prior."""
  c = np.asarray(grid.voxel_centers())
  obj = np.zeros(grid.shape, int)
  for lo, hi, k in OBJECTS:
    obj[np.all((c > np.asarray(lo)) & (c < np.asarray(hi)), -1)] = k
  hidden = np.cumsum(obj > 0, axis=1) > 0  # at or behind the first object along +y
  occ = np.where((obj > 0)[..., None], [40.0, 1.0], np.where(hidden[..., None], [1.0, 1.0], [1.0, 5.0]))
  sem = np.ones(grid.shape2d + (N_CLS,), np.float32)
  col = obj.max(-1)
  sem[col > 0] += SURE * np.eye(N_CLS, dtype=np.float32)[col[col > 0]]
  sem[..., 0] += SURE * (~hidden.any(-1) & (col == 0))
  return Belief(jnp.asarray(occ, jnp.float32), jnp.asarray(sem))


def _grasp_scores(name, ig_stride, own_cells="moved", units=True):
  grid = GridSpec.preset(name)
  before = _voxelised(grid)
  c = np.asarray(grid.voxel_centers())
  # the right finger passes through the 2 cm gap and 2 cm into the neighbour
  swept = ((c[..., 0] > -0.10) & (c[..., 0] < -0.06) & (c[..., 1] < 0.14) & (c[..., 2] > 0.04) & (c[..., 2] < 0.08))
  centre = jnp.array([-0.15, 0.14])
  after = GeometricPredictor().grasp(None, before, centre, jnp.asarray(swept), grid)
  ig = IGParams() if units else IGParams(reference_rays=None, reference_voxel=None)
  dp = DOIGParams(certain_in="before", own_cells=own_cells, reference_cell=MEM_VOXEL_SIZE if units else None)
  pool = ViewPool.default(stride=ig_stride).subset(VIEWS)
  own = grasp_own_cells(before, centre, grid, dp)
  return doig(before, after, pool, grid, ig, dp, own=own), float(own.sum()) * cell_weight(grid)


@pytest.fixture(scope="module")
def two_presets():
  return {name: _grasp_scores(name, stride) for name, stride, _ in PRESETS}


def test_the_same_scene_on_two_presets_scores_alike_in_mem_units(two_presets):
  (t, own_t), (s, own_s) = two_presets["tiny"], two_presets["small"]
  # own cells: the target's 10 × 8 cm footprint = 320 MEM cells on both grids
  assert own_t == own_s == pytest.approx(0.10 * 0.08 / MEM_VOXEL_SIZE ** 2)
  # CDC: the neighbour (10 × 10 cm, disturbed by the finger) only, 400 MEM cells × ζ_CDC
  assert float(t.cdc) == pytest.approx(0.05 * 400) and float(s.cdc) == pytest.approx(0.05 * 400)
  # ζ_o ΔH: the neighbour's 400 MEM cells go from certain to the prior Dirichlet
  sure = np.full(N_CLS, 1.0)
  sure[2] += SURE
  q = sure / sure.sum()
  dh = -400 * (np.log(N_CLS) + np.sum(q * np.log(q)))
  assert float(t.entropy_term) == pytest.approx(0.2 * dh, rel=1e-4)
  assert float(s.entropy_term) == pytest.approx(0.2 * dh, rel=1e-4)
  # IG: the same within a few per cent (16 × 12 rays and 2 cm voxels vs 40 × 30 rays and 1 cm)
  assert float(t.view_gain) == pytest.approx(float(s.view_gain), rel=0.08)


def test_without_the_conversions_the_presets_disagree():
  (t, _), (s, _) = (_grasp_scores(n, k, units=False) for n, k, _ in PRESETS)
  assert float(s.cdc) == pytest.approx(4 * float(t.cdc))  # per cell: 4 small cells per tiny cell
  assert float(s.view_gain) > 4 * float(t.view_gain)  # per view: 1200 rays vs 192, and per 1 cm voxel


def test_eq5_as_printed_counts_the_grasped_objects_own_cells():
  t_none, _ = _grasp_scores("tiny", 40, own_cells="none")
  assert float(t_none.cdc) == pytest.approx(0.05 * (400 + 320))


def test_observed_scene_certain_area_and_ig_agree_across_presets():
  """τ_u: a cell gains w_semantic once per observation whatever its size, so the certain area after the same
  observations is the same on both grids; the IG of the observed belief agrees in MEM units."""
  from msmem_jax.eval.episodes import EPISODE_OBSERVATION

  lo_s, hi_s = ShelfSpec().boxes()
  world = BoxWorld(jnp.asarray(np.concatenate([lo_s, [o[0] for o in OBJECTS]]), jnp.float32),
                   jnp.asarray(np.concatenate([hi_s, [o[1] for o in OBJECTS]]), jnp.float32),
                   jnp.asarray(np.concatenate([np.zeros(len(lo_s), int), [o[2] for o in OBJECTS]]), jnp.int32))
  k = Intrinsics.mem()
  poses = ViewPool.default(stride=40).poses
  area, gains = {}, {}
  for name, ig_stride, obs_stride in PRESETS:
    grid = GridSpec.preset(name)
    b = uniform_prior(grid, N_CLS)
    for v in (245, 45):
      depth, labels = render_depth(world, k, poses[v], stride=obs_stride)
      b = integrate_observation(b, depth, labels, k, poses[v], grid, EPISODE_OBSERVATION, stride=obs_stride)
    area[name] = float(jnp.sum(semantic_uncertainty(b) < DOIGParams().tau_u)) * grid.voxel_size ** 2
    assert np.any(np.asarray(estimated_class(b)) > 0)
    pool = ViewPool.default(stride=ig_stride).subset(VIEWS)
    gains[name] = np.asarray(all_view_gains(expected_occupancy(b), pool, grid, IGParams()))
  assert area["tiny"] == pytest.approx(area["small"], rel=0.05)
  np.testing.assert_allclose(gains["tiny"], gains["small"], rtol=0.12)
  assert gains["tiny"].mean() == pytest.approx(gains["small"].mean(), rel=0.05)
