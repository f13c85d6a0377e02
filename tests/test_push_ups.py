"""UPS (uncertainty-informed push sampling, 2506.02286) and MEM's random frontier sampler.

References: scipy.ndimage.label (components), scipy.sparse.csgraph.dijkstra (shortest paths), brute-force
numpy (POI selection, frontier voxels, erosion via scipy.ndimage), and hand-built maps whose answer is known.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage as ndi
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from msmem_jax.belief import Belief
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.push import PushCandidates, concatenate
from msmem_jax.push import corridors as C
from msmem_jax.push import frontier as F
from msmem_jax.push import maps as M
from msmem_jax.push import ups as U
from msmem_jax.sim.types import ShelfSpec

SMALL = GridSpec.preset("small")
SHELF = ShelfSpec()
N_CLASSES = 6
_ups_pushes = jax.jit(U.ups_pushes, static_argnames=("grid", "config", "shelf", "return_info"))
_random_frontier_pushes = jax.jit(F.random_frontier_pushes, static_argnames=("grid", "config", "shelf"))


def make_belief(grid, labels, heights, n_classes=N_CLASSES, evidence=500.0):
  """A belief from a top-down map: ``labels`` −1 unknown (prior), 0 background, c > 0 object of class c;
  object columns are occupied up to ``heights`` (metres), everything else in known cells is free."""
  nx, ny, nz = grid.shape
  sem = np.ones((nx, ny, n_classes), np.float32)
  known = labels >= 0
  sem[known, labels[known]] += evidence
  occ = np.ones((nx, ny, nz, 2), np.float32)
  zc = grid.origin[2] + (np.arange(nz) + 0.5) * grid.voxel_size
  filled = (zc[None, None, :] < heights[..., None]) & known[..., None]
  occ[..., 0] += evidence * filled
  occ[..., 1] += evidence * (~filled & known[..., None])
  return Belief(jnp.asarray(occ), jnp.asarray(sem))


def cell_xy(grid):
  xs = grid.origin[0] + (np.arange(grid.shape[0]) + 0.5) * grid.voxel_size
  ys = grid.origin[1] + (np.arange(grid.shape[1]) + 0.5) * grid.voxel_size
  return np.meshgrid(xs, ys, indexing="ij")


def box(grid, x0, x1, y0, y1):
  x, y = cell_xy(grid)
  return (x > x0) & (x < x1) & (y > y0) & (y < y1)


def one_occluder_scene(grid):
  """A certain, free shelf; one certain box (class 3) with an unknown region right behind it."""
  labels = np.zeros(grid.shape2d, int)
  heights = np.zeros(grid.shape2d)
  obj = box(grid, -0.10, 0.10, 0.10, 0.16)
  labels[obj], heights[obj] = 3, 0.15
  unk = box(grid, -0.08, 0.08, 0.16, 0.30)
  labels[unk] = -1
  return make_belief(grid, labels, heights), obj, unk


def rect_distance(p, mask, grid):
  """Distance (m) from points ``p (N, 2)`` to the union of the cells of ``mask`` (as squares)."""
  i, j = np.nonzero(mask)
  lo = np.stack([grid.origin[0] + i * grid.voxel_size, grid.origin[1] + j * grid.voxel_size], -1)
  hi = lo + grid.voxel_size
  d = np.maximum(np.maximum(lo[None] - p[:, None], p[:, None] - hi[None]), 0.0)
  return np.sqrt((d ** 2).sum(-1)).min(1)


# ------------------------------------------------------------------------------------- map operations
def test_roi_and_uncertainty_field():
  assert M.shelf_roi(SMALL, SHELF) == (1, 79, 0, 40)
  assert M.shelf_roi(GridSpec.preset("paper"), SHELF) == (2, 158, 0, 80)
  with pytest.raises(ValueError, match="shelf interior"):
    M.shelf_roi(GridSpec((1.0, 0.0, 0.0), 0.01, (10, 10, 10)), SHELF)
  rng = np.random.default_rng(0)
  eta = np.exp(rng.uniform(-1.0, 3.5, (7, 5, N_CLASSES))).astype(np.float32)
  b = Belief(jnp.ones((7, 5, 3, 2)), jnp.asarray(eta))
  u = np.asarray(M.uncertainty_field(b, 0.1))
  ref = N_CLASSES / eta.sum(-1)
  ref[ref < 0.1] = 0.0
  np.testing.assert_allclose(u, ref, rtol=1e-6)
  assert (ref == 0).any() and (ref > 0).any()


def _partition_equal(a, b, mask):
  pairs = set(zip(a[mask].tolist(), b[mask].tolist()))
  return len(pairs) == len(np.unique(a[mask])) == len(np.unique(b[mask]))


@pytest.mark.parametrize("by_class", [True, False])
def test_connected_components_match_scipy(by_class):
  rng = np.random.default_rng(1)
  fn = jax.jit(lambda m, c: M.instance_labels(m, c if by_class else None))
  for trial in range(4):
    cls = ndi.zoom(rng.integers(0, 4, (8, 6)), 4, order=0)[:29, :21]  # blobs of classes 0..3
    cls = np.where(rng.random(cls.shape) < 0.08, 0, cls)  # speckle holes
    mask = cls > 0
    lab, count = fn(jnp.asarray(mask), jnp.asarray(cls))
    lab = np.asarray(lab)
    if by_class:
      ref = np.zeros_like(cls)
      n = 0
      for c in range(1, 4):
        l, k = ndi.label(cls == c)
        ref[l > 0] = l[l > 0] + n
        n += k
    else:
      ref, n = ndi.label(mask)
    assert int(count) == n
    assert (lab[~mask] == 0).all() and (lab[mask] > 0).all() and lab.max() == n
    assert _partition_equal(lab, ref, mask)


def test_multi_source_costs_match_dijkstra():
  rng = np.random.default_rng(2)
  nx, ny = 15, 11
  for trial in range(3):
    u = rng.uniform(0.1, 1.0, (nx, ny)).astype(np.float32)
    src = rng.random((nx, ny)) < 0.05
    src[0, 0] = True
    u[src] = 0.0
    passable = np.ones((nx, ny), bool)
    passable[5:8, 2:9] = False  # a wall
    passable[src] = True
    d = np.asarray(jax.jit(M.multi_source_costs)(jnp.asarray(u), jnp.asarray(src), jnp.asarray(passable)))
    rows, cols, w = [], [], []
    for i in range(nx):
      for j in range(ny):
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
          a, b = i + di, j + dj
          if 0 <= a < nx and 0 <= b < ny and passable[i, j] and passable[a, b] and u[a, b] > 0:
            rows.append(i * ny + j), cols.append(a * ny + b), w.append(float(u[a, b]))
    g = csr_matrix((w, (rows, cols)), shape=(nx * ny, nx * ny))
    ref = dijkstra(g, directed=True, indices=np.flatnonzero(src), min_only=True).reshape(nx, ny)
    ref[~passable] = np.inf
    np.testing.assert_array_equal(np.isfinite(d), np.isfinite(ref))
    np.testing.assert_allclose(d[np.isfinite(ref)], ref[np.isfinite(ref)], rtol=1e-5)
    assert ref[np.isfinite(ref)].max() > 2.0


def test_points_of_interest_greedy_reference():
  rng = np.random.default_rng(3)
  v = rng.random((20, 14)).astype(np.float32)
  elig = rng.random((20, 14)) < 0.7
  cells, valid, vals = M.points_of_interest(jnp.asarray(v), jnp.asarray(elig), 6, 4.5)
  left = elig.copy()
  ii, jj = np.meshgrid(np.arange(20), np.arange(14), indexing="ij")
  for k in range(6):
    if not left.any():
      assert not valid[k]
      continue
    flat = np.argmax(np.where(left, v, -np.inf))
    c = np.unravel_index(flat, v.shape)
    assert valid[k] and tuple(np.asarray(cells[k])) == c and vals[k] == v[c]
    left &= (ii - c[0]) ** 2 + (jj - c[1]) ** 2 >= 4.5 ** 2
  assert np.asarray(valid).sum() >= 4


# ------------------------------------------------------------------------------------------ corridors
def test_group_corridors_scores_and_widths():
  # 9 rays: [1] ×3, [1, 2] ×3, [1] ×3 — equal lengths, no free occupancy
  objs = np.zeros((9, 4), np.int32)
  objs[:, 0] = 1
  objs[3:6, 1] = 2
  rays = C.RayFeatures(objects=jnp.asarray(objs), n_objects=jnp.asarray((objs > 0).sum(1), jnp.int32),
                       length=jnp.full((9,), 10.0), free_occupancy=jnp.zeros(9), n_samples=jnp.full((9,), 20),
                       valid=jnp.ones(9, bool))
  w = C.CorridorWeights()
  cor = C.group_corridors(rays, w, length_norm=200.0)
  np.testing.assert_array_equal(np.asarray(cor.width)[:4], [3, 3, 3, 0])
  np.testing.assert_array_equal(np.asarray(cor.n_objects)[:3], [1, 2, 1])
  ref = 5 * np.array([1, 2, 1]) + 5 * 10 / 200 - 5 * np.log(4)
  np.testing.assert_allclose(np.asarray(cor.score)[:3], ref, rtol=1e-6)
  assert np.isinf(np.asarray(cor.score)[3:]).all()
  assert int(cor.best()) == 0  # fewer objects win at equal width
  capped = C.group_corridors(rays, w, 200.0, max_width=2)
  np.testing.assert_array_equal(np.asarray(capped.width)[:7], [2, 1, 2, 1, 2, 1, 0])


def test_ray_features_sequence_and_ignore():
  inst = np.zeros((20, 5), np.int32)
  inst[3:5, 2] = 7
  inst[8:10, 2] = 4
  inst[12:14, 2] = 7
  occ = np.full((20, 5), 0.25, np.float32)
  o = jnp.asarray([[0.5, 2.5], [0.5, 2.5]])
  d = jnp.asarray([[1.0, 0.0], [1.0, 0.0]])
  f = C.cast_ray_features(jnp.asarray(inst), jnp.asarray(occ), o, d, jnp.asarray([19.0, 6.0]), 40, 0.5,
                          (0, 20, 0, 5), ignore_id=0, max_objects=3)
  np.testing.assert_array_equal(np.asarray(f.objects), [[7, 4, 7], [7, 0, 0]])
  np.testing.assert_array_equal(np.asarray(f.n_objects), [3, 1])
  g = C.cast_ray_features(jnp.asarray(inst), jnp.asarray(occ), o, d, jnp.asarray([19.0, 6.0]), 40, 0.5,
                          (0, 20, 0, 5), ignore_id=7, max_objects=3)
  np.testing.assert_array_equal(np.asarray(g.objects)[0], [4, 0, 0])
  # samples: t = 0, 0.5, …, 19 → 39; 8 fall on instance 7 (ignored), 4 on instance 4
  assert int(g.n_samples[0]) == 39 - 8
  np.testing.assert_allclose(float(g.free_occupancy[0]), 0.25 * (39 - 8 - 4), rtol=1e-6)


# ----------------------------------------------------------------------------------------------- UPS
def _check_pushes(c, grid, occluder_mask, cfg=U.UPSConfig(), shelf=SHELF, select=True):
  v = np.asarray(c.valid) & select
  assert v.any()
  s, e, con = (np.asarray(x)[v] for x in (c.start_xy, c.end_xy, c.contact_xy))
  d = (e - s) / np.linalg.norm(e - s, axis=1, keepdims=True)
  # never towards the robot: at least 60° away from −y
  assert np.all(d @ np.array([0.0, -1.0]) <= math.cos(math.radians(cfg.push_angles[0])) + 1e-5)
  # contacts on the object's boundary (outside, within one ray step), start = contact − offset·d
  dist = rect_distance(con, occluder_mask, grid)
  assert np.all(dist <= cfg.ray_step * grid.voxel_size + 1e-6) and np.all(dist >= -1e-9)
  ci = np.floor((con - np.asarray(grid.origin[:2])) / grid.voxel_size).astype(int)
  assert not occluder_mask[ci[:, 0], ci[:, 1]].any()
  np.testing.assert_allclose(s, con - cfg.start_offset * d, atol=1e-5)
  # on the side opposite to the push: the push runs from the contact towards the object
  i, j = np.nonzero(occluder_mask)
  centroid = np.stack([grid.origin[0] + (i + 0.5) * grid.voxel_size, grid.origin[1] + (j + 0.5) * grid.voxel_size],
                      -1).mean(0)
  assert np.all(np.einsum("nk,nk->n", centroid - con, d) > 0)
  # within the shelf, lengths in range, tool height
  lo, hi = np.asarray(shelf.interior_lower), np.asarray(shelf.interior_upper)
  assert np.all((e >= lo[:2] - 1e-6) & (e <= hi[:2] + 1e-6))
  assert np.all((s[:, 0] >= lo[0]) & (s[:, 0] <= hi[0]) & (s[:, 1] >= lo[1] - cfg.start_offset - 1e-6)
                & (s[:, 1] <= hi[1]))
  length = np.linalg.norm(e - s, axis=1)
  assert np.all((length >= cfg.min_push_length - 1e-6) & (length <= cfg.push_length[1] + 1e-5))
  np.testing.assert_allclose(np.asarray(c.height)[v], lo[2] + cfg.tool_height, atol=1e-6)


@pytest.mark.parametrize("preset", ["small", "paper"])
def test_ups_single_occluder(preset):
  grid = GridSpec.preset(preset)
  belief, obj, unk = one_occluder_scene(grid)
  c, info = _ups_pushes(belief, grid, jax.random.PRNGKey(0), return_info=True)
  assert c.capacity == U.UPSConfig().capacity == 20
  inst = np.asarray(info.instances)
  obj_id = np.unique(inst[obj])
  assert len(obj_id) == 1 and obj_id[0] > 0 and (inst[~obj] == 0).all()
  pv = np.asarray(info.poi_valid)
  cells = np.asarray(info.poi_cell)[pv]
  assert len(cells) >= 2 and unk[cells[:, 0], cells[:, 1]].all()  # every POI lies in the uncertain region
  # the deepest uncertain cell (largest accumulated cost) is a POI, at the region's middle
  cost = np.where(unk, np.asarray(info.cost), -np.inf)
  deepest = np.unravel_index(np.argmax(cost), cost.shape)
  assert any(tuple(c_) == deepest for c_ in cells.tolist())
  act = np.asarray(info.active)
  assert act[0] and (np.asarray(info.occluder)[act] == obj_id[0]).all()
  np.testing.assert_allclose(np.asarray(info.centroid_xy)[0], [0.0, 0.13], atol=1e-5)
  v = np.asarray(c.valid)
  assert (np.asarray(c.occluder)[v] == obj_id[0]).all()
  assert (np.asarray(c.poi)[v] < act.sum()).all()
  _check_pushes(c, grid, obj)
  # padding is canonical
  assert np.all(np.asarray(c.start_xy)[~v] == 0) and np.all(np.asarray(c.occluder)[~v] == -1)


def test_ups_prefers_corridor_crossing_fewer_objects():
  grid = SMALL
  labels = np.zeros(grid.shape2d, int)
  heights = np.zeros(grid.shape2d)
  a = box(grid, -0.20, 0.20, 0.15, 0.19)  # the object right in front of the unknown region
  b = box(grid, -0.10, 0.10, 0.05, 0.09)  # a second object in front of it, in the middle
  labels[a], heights[a] = 2, 0.2
  labels[b], heights[b] = 4, 0.2
  unk = box(grid, -0.03, 0.03, 0.19, 0.33)
  labels[unk] = -1
  belief = make_belief(grid, labels, heights)
  c, info = _ups_pushes(belief, grid, jax.random.PRNGKey(1), return_info=True)
  inst = np.asarray(info.instances)
  id_a, id_b = int(inst[a][0]), int(inst[b][0])
  # the rank-0 POI's corridors: recompute them with the public pieces
  cfg = U.UPSConfig()
  i0, i1, j0, j1 = M.shelf_roi(grid, SHELF)
  p = np.asarray(info.poi_cell[0], np.float32) + 0.5
  tgt = np.stack([np.arange(i0, i1) + 0.5, np.full(i1 - i0, j0 + 0.5)], -1).astype(np.float32)
  vec = p - tgt
  ln = np.linalg.norm(vec, axis=1)
  rays = C.cast_ray_features(info.instances, M.occupancy_2d(belief), jnp.asarray(tgt), jnp.asarray(vec / ln[:, None]),
                             jnp.asarray(ln), 200, cfg.ray_step, (i0, i1, j0, j1))
  cor = C.group_corridors(rays, cfg.view_weights, cfg.length_norm / grid.voxel_size)
  n_obj, width = np.asarray(cor.n_objects), np.asarray(cor.width)
  seqs = np.asarray(cor.objects)
  two = (n_obj == 2) & (seqs[:, 0] == id_b) & (seqs[:, 1] == id_a)
  one = (n_obj == 1) & (seqs[:, 0] == id_a)
  assert two.any() and one.any()
  # the 2-object corridor is even wider than the 1-object ones: the object count decides
  assert width[two].max() >= width[one].max()
  best = int(cor.best())
  assert one[best]
  assert int(info.view_objects[0]) == 1 and int(info.occluder[0]) == id_a
  np.testing.assert_allclose(float(info.poi_score[0]), float(cor.score[best]), rtol=1e-5)
  v = np.asarray(c.valid) & (np.asarray(c.poi) == 0)
  assert v.any() and (np.asarray(c.occluder)[v] == id_a).all()
  _check_pushes(c, grid, a, select=np.asarray(c.occluder) == id_a)


def test_ups_visible_region_gets_no_push_and_padding():
  grid = SMALL
  labels = np.zeros(grid.shape2d, int)
  unk = box(grid, -0.05, 0.05, 0.20, 0.30)  # nothing in front of it
  labels[unk] = -1
  belief = make_belief(grid, labels, np.zeros(grid.shape2d))
  c, info = _ups_pushes(belief, grid, jax.random.PRNGKey(0), return_info=True)
  assert np.asarray(info.poi_valid).any() and not np.asarray(info.active).any()
  assert not np.asarray(c.valid).any() and int(c.num_valid()) == 0
  assert np.all(np.asarray(c.poi) == -1)


def test_ups_jit_compiles_once_and_is_deterministic():
  traces = []

  def fn(belief, key):
    traces.append(1)
    return U.ups_pushes(belief, SMALL, key)

  jitted = jax.jit(fn)
  b1, obj, _ = one_occluder_scene(SMALL)
  rng = np.random.default_rng(4)
  labels = rng.integers(-1, 3, SMALL.shape2d)
  labels = ndi.zoom(labels[::5, ::5], 5, order=0)[: SMALL.shape[0], : SMALL.shape[1]]
  b2 = make_belief(SMALL, labels, np.where(labels > 0, 0.1, 0.0))
  c1 = jitted(b1, jax.random.PRNGKey(0))
  c2 = jitted(b2, jax.random.PRNGKey(0))
  c1b = jitted(b1, jax.random.PRNGKey(0))
  c1c = jitted(b1, jax.random.PRNGKey(5))
  assert len(traces) == 1
  assert jax.tree.map(lambda x: x.shape, c1) == jax.tree.map(lambda x: x.shape, c2)
  jax.tree.map(np.testing.assert_array_equal, c1, c1b)
  assert not np.array_equal(np.asarray(c1.start_xy), np.asarray(c1c.start_xy))
  # the random sampler too
  tr = []

  def fr(belief, key):
    tr.append(1)
    return F.random_frontier_pushes(belief, SMALL, key)

  jf = jax.jit(fr)
  f1, f2 = jf(b1, jax.random.PRNGKey(0)), jf(b2, jax.random.PRNGKey(0))
  assert len(tr) == 1 and f1.capacity == f2.capacity == 80


def test_config_and_input_validation():
  with pytest.raises(ValueError, match="n_poi"):
    U.UPSConfig(n_poi=0)
  with pytest.raises(ValueError, match="push_angles"):
    U.UPSConfig(push_angles=(200.0, 100.0))
  with pytest.raises(ValueError, match="push_length"):
    U.UPSConfig(push_length=(0.3, 0.1))
  with pytest.raises(ValueError, match="min_confidence"):
    U.UPSConfig(min_confidence=1.5)
  with pytest.raises(ValueError, match="n_points"):
    F.FrontierConfig(n_points=0)
  with pytest.raises(ValueError, match="tall_fraction"):
    F.FrontierConfig(tall_fraction=2.0)
  b, _, _ = one_occluder_scene(SMALL)
  with pytest.raises(ValueError, match="grid.shape"):
    U.ups_pushes(b, GridSpec.preset("paper"), jax.random.PRNGKey(0))
  with pytest.raises(ValueError, match="grid"):
    U.ups_pushes(b, "small", jax.random.PRNGKey(0))


# ---------------------------------------------------------------------------------- random frontier
def brute_force_frontier(p, grid, cfg, shelf):
  nx, ny, nz = p.shape
  zc = grid.origin[2] + (np.arange(nz) + 0.5) * grid.voxel_size - shelf.interior_lower[2]
  occ = (p > cfg.occupancy_threshold) & (zc >= cfg.min_height)[None, None, :]
  top = np.full((nx, ny), -1)
  for i in range(nx):
    for k in range(nz):
      for j in range(ny):
        if occ[i, j, k]:
          top[i, j] = max(top[i, j], k)
          break
  xs, ys = cell_xy(grid)
  lo, hi = shelf.interior_lower, shelf.interior_upper
  ok = ((xs >= lo[0] + cfg.wall_margin) & (xs <= hi[0] - cfg.wall_margin) & (ys >= lo[1])
        & (ys <= hi[1] - cfg.back_margin))
  mask = (top >= 0) & ok
  h = np.where(mask, zc[np.maximum(top, 0)], -np.inf)
  mask &= h >= cfg.tall_fraction * h.max()
  return mask, np.where(mask, top, -1), occ


def random_box_belief(grid, seed, n=7):
  rng = np.random.default_rng(seed)
  nx, ny, nz = grid.shape
  occ = np.ones((nx, ny, nz, 2), np.float32)
  occ[..., 1] += 30.0 * (rng.random((nx, ny, nz)) < 0.7)  # mostly free, some unknown
  for _ in range(n):
    i, j = rng.integers(2, nx - 8), rng.integers(0, ny - 8)
    w, d, h = rng.integers(3, 8), rng.integers(3, 8), rng.integers(3, nz)
    occ[i:i + w, j:j + d, :h] = [40.0, 1.0]
  occ[..., 0] += 40.0 * (rng.random((nx, ny, nz)) < 0.01)  # speckle
  return Belief(jnp.asarray(occ), jnp.ones((nx, ny, N_CLASSES), jnp.float32))


def test_random_frontier_matches_brute_force():
  cfg = F.FrontierConfig()
  for seed in range(2):
    b = random_box_belief(SMALL, seed)
    p = np.asarray(b.occupancy[..., 0] / b.occupancy.sum(-1))
    mask, top = F.frontier_cells(b, SMALL, cfg, SHELF)
    ref_mask, ref_top, occ = brute_force_frontier(p, SMALL, cfg, SHELF)
    np.testing.assert_array_equal(np.asarray(mask), ref_mask)
    np.testing.assert_array_equal(np.asarray(top), ref_top)
    assert ref_mask.sum() > 10
    # targets: occupied columns, eroded twice with a 3×3 square, inside the interior
    tmap = ndi.binary_erosion(occ.any(-1), np.ones((3, 3), bool), iterations=2, border_value=0)
    tmap &= M.roi_mask(SMALL, SHELF)
    np.testing.assert_array_equal(np.asarray(F.target_map(b, SMALL, cfg, SHELF)), tmap)
    c = _random_frontier_pushes(b, SMALL, jax.random.PRNGKey(seed), cfg)
    v = np.asarray(c.valid)
    assert c.capacity == cfg.n_points and 0 < v.sum() <= min(cfg.n_points, ref_mask.sum())
    s, e, con = (np.asarray(x)[v] for x in (c.start_xy, c.end_xy, c.contact_xy))
    ci = np.floor((con - np.asarray(SMALL.origin[:2])) / SMALL.voxel_size).astype(int)
    assert ref_mask[ci[:, 0], ci[:, 1]].all() and len({tuple(x) for x in ci.tolist()}) == len(ci)  # distinct
    np.testing.assert_allclose(s, con - [0.0, cfg.start_offset], atol=1e-6)
    d = (e - s) / np.linalg.norm(e - s, axis=1, keepdims=True)
    r = cfg.target_radius / SMALL.voxel_size
    for k in range(len(s)):  # the direction points at an eroded occupied cell within the radius
      ti, tj = np.nonzero(tmap)
      off = np.stack([ti - ci[k, 0], tj - ci[k, 1]], -1).astype(float)
      n = np.linalg.norm(off, axis=1)
      near = (n > 0) & (n <= r + 1e-9)
      assert near.any()
      assert np.max(off[near] @ d[k] / n[near]) > 1 - 1e-5
    length = np.linalg.norm(e - s, axis=1)
    assert np.all((length >= cfg.push_length[0] - 1e-5) & (length <= cfg.push_length[1] + 1e-5))
    lo, hi = np.asarray(SHELF.interior_lower[:2]), np.asarray(SHELF.interior_upper[:2])
    assert np.all((e >= lo - 1e-6) & (e <= hi + 1e-6))
    assert np.all(np.asarray(c.start_xy)[~v] == 0)


def test_random_frontier_capacity_and_empty():
  nx, ny, nz = SMALL.shape
  empty = Belief(jnp.ones((nx, ny, nz, 2)), jnp.ones((nx, ny, N_CLASSES)))
  c = _random_frontier_pushes(empty, SMALL, jax.random.PRNGKey(0))
  assert c.capacity == 80 and not np.asarray(c.valid).any()
  b = random_box_belief(SMALL, 3, n=14)
  c = _random_frontier_pushes(b, SMALL, jax.random.PRNGKey(0), F.FrontierConfig(n_points=5, tall_fraction=0.0))
  assert c.capacity == 5 and 1 <= int(c.num_valid()) <= 5  # starts without a target nearby are dropped


# ------------------------------------------------------------------------------------ the container
def test_push_candidates_container():
  c = PushCandidates.create([[0.0, 0.1], [0.1, 0.2]], [[0.0, 0.2], [0.2, 0.2]], 0.06, valid=[True, False],
                            capacity=4)
  assert c.capacity == 4 and int(c.num_valid()) == 1
  np.testing.assert_array_equal(np.asarray(c.valid), [True, False, False, False])
  np.testing.assert_array_equal(np.asarray(c.end_xy)[1], [0.0, 0.0])  # invalid entries canonical
  np.testing.assert_allclose(np.asarray(c.length)[0], 0.1, rtol=1e-6)
  np.testing.assert_allclose(np.asarray(c.direction)[0], [0.0, 1.0], atol=1e-6)
  both = concatenate([PushCandidates.empty(2), c])
  assert both.capacity == 6
  comp = both.compact()
  assert bool(comp.valid[0]) and not np.asarray(comp.valid)[1:].any()
  np.testing.assert_allclose(comp.to_numpy()["start_xy"], [[0.0, 0.1]])
  with pytest.raises(ValueError, match="end_xy"):
    PushCandidates.create(np.zeros((2, 2)), np.zeros((3, 2)), 0.06)
  with pytest.raises(ValueError, match="capacity"):
    PushCandidates.create(np.zeros((2, 2)), np.zeros((2, 2)), 0.06, capacity=1)
  with pytest.raises(ValueError, match="start_xy must be finite"):
    PushCandidates.create([[np.nan, 0.0]], [[0.0, 0.0]], 0.06)


def box_world_belief(grid, seed, n_objects=12):
  """Footprints of a random box world; cells hidden from every camera (2-D lines from y = −0.3 over
  x ∈ [−0.5, 0.5]) by another object's footprint are unknown."""
  from msmem_jax.testing.synthetic import random_box_world

  world = random_box_world(seed, n_objects=n_objects, n_classes=N_CLASSES)
  n_shelf = len(SHELF.boxes()[0])
  lo, hi = np.asarray(world.lower)[n_shelf:], np.asarray(world.upper)[n_shelf:]
  x, y = cell_xy(grid)
  labels = np.zeros(grid.shape2d, int)
  inst = np.zeros(grid.shape2d, int)
  heights = np.zeros(grid.shape2d)
  for k, (l, h) in enumerate(zip(lo, hi)):
    m = (x > l[0]) & (x < h[0]) & (y > l[1]) & (y < h[1])
    labels[m], inst[m], heights[m] = 1 + k % (N_CLASSES - 1), k + 1, h[2]
  t = np.linspace(0.0, 1.0, 80)[:-2]
  seen = np.zeros(grid.shape2d, bool)
  for cx in np.linspace(-0.5, 0.5, 21):
    px = cx + t[None, None] * (x[..., None] - cx)
    py = -0.3 + t[None, None] * (y[..., None] + 0.3)
    ii = np.floor((px - grid.origin[0]) / grid.voxel_size).astype(int)
    jj = np.floor((py - grid.origin[1]) / grid.voxel_size).astype(int)
    ok = (ii >= 0) & (ii < grid.shape[0]) & (jj >= 0) & (jj < grid.shape[1])
    other = inst[np.clip(ii, 0, grid.shape[0] - 1), np.clip(jj, 0, grid.shape[1] - 1)]
    blocked = ok & (other > 0) & (other != inst[..., None])
    seen |= ~blocked.any(-1)
  return make_belief(grid, np.where(seen, labels, -1), heights), inst, seen


@pytest.mark.parametrize("seed", [3, 7])
def test_ups_invariants_on_random_scenes(seed):
  belief, gt_inst, seen = box_world_belief(SMALL, seed)
  c, info = _ups_pushes(belief, SMALL, jax.random.PRNGKey(seed), return_info=True)
  assert (~seen).any() and np.asarray(info.active).any()
  v = np.asarray(c.valid)
  assert v.any()
  inst = np.asarray(info.instances)
  cells = np.asarray(info.poi_cell)[np.asarray(info.poi_valid)]
  assert (np.asarray(info.uncertainty)[cells[:, 0], cells[:, 1]] > 0).all()
  for occ in np.unique(np.asarray(c.occluder)[v]):
    _check_pushes(c, SMALL, inst == occ, select=np.asarray(c.occluder) == occ)
  # starts and contacts never lie on an object cell
  for name in ("start_xy", "contact_xy"):
    p = np.asarray(getattr(c, name))[v]
    ij = np.floor((p - np.asarray(SMALL.origin[:2])) / SMALL.voxel_size).astype(int)
    inside = (ij[:, 1] >= 0)
    assert (inst[ij[inside, 0], ij[inside, 1]] == 0).all()


def test_ups_degenerate_beliefs():
  from msmem_jax.belief import uniform_prior

  # nothing observed: the front row is the source, POIs exist, but there is no object to push
  c, info = _ups_pushes(uniform_prior(SMALL, N_CLASSES), SMALL, jax.random.PRNGKey(0), return_info=True)
  assert np.asarray(info.poi_valid).all() and not np.asarray(info.active).any() and int(c.num_valid()) == 0
  assert np.asarray(info.poi_cell)[0, 1] == SMALL.shape[1] - 1  # the deepest cell is at the back
  # everything certain: no POI at all
  b = make_belief(SMALL, np.zeros(SMALL.shape2d, int), np.zeros(SMALL.shape2d))
  c, info = _ups_pushes(b, SMALL, jax.random.PRNGKey(0), return_info=True)
  assert not np.asarray(info.poi_valid).any() and int(c.num_valid()) == 0
  assert all(np.isfinite(np.asarray(x)).all() for x in (c.start_xy, c.end_xy, c.contact_xy, c.score))
