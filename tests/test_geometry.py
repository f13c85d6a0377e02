"""GridSpec, intrinsics, look-at poses, the viewpoint pool and camera rays."""

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax.geometry import GridSpec, Intrinsics, ViewPool, ViewPoolLayout, camera_rays, look_at, viewpoint_pool

# MEM's 300 camera poses converted to our frame (copied from shared/data; see tests/data/README.md)
MEM_VIEWS = os.path.join(os.path.dirname(__file__), "data", "mem_viewpoints.npz")


# ------------------------------------------------------------------------------------------ GridSpec
def test_presets_have_documented_shapes_and_extent():
  small, paper = GridSpec.preset("small"), GridSpec.preset("paper")
  assert small.shape == (80, 40, 26) and small.voxel_size == pytest.approx(0.01)
  assert paper.shape == (160, 80, 52) and paper.voxel_size == pytest.approx(0.005)
  np.testing.assert_allclose(paper.lower, [-0.40, 0.0, 0.0])
  np.testing.assert_allclose(paper.upper, [0.40, 0.40, 0.26], atol=1e-12)
  with pytest.raises(ValueError, match="unknown grid preset"):
    GridSpec.preset("huge")


@pytest.mark.parametrize("vs", [0.0, -0.01, float("nan"), float("inf"), "a"])
def test_bad_voxel_size_names_argument(vs):
  with pytest.raises(ValueError, match="voxel_size"):
    GridSpec((0, 0, 0), vs, (4, 4, 4))


@pytest.mark.parametrize("shape", [(4, 4), (4, 4, 0), (4, 4, 2.5), (4, -1, 3), "abc"])
def test_bad_shape_names_argument(shape):
  with pytest.raises(ValueError, match="shape"):
    GridSpec((0, 0, 0), 0.01, shape)


def test_bad_origin_names_argument():
  with pytest.raises(ValueError, match="origin"):
    GridSpec((0, float("nan"), 0), 0.01, (2, 2, 2))
  with pytest.raises(ValueError, match="origin"):
    GridSpec((0, 0), 0.01, (2, 2, 2))


def test_world_index_round_trip_and_centres():
  g = GridSpec((-0.1, 0.2, 0.05), 0.02, (5, 7, 3))
  idx = np.stack(np.meshgrid(*[np.arange(n) for n in g.shape], indexing="ij"), -1).reshape(-1, 3)
  centres = np.asarray(g.index_to_world(idx))
  expected = np.asarray(g.origin) + (idx + 0.5) * g.voxel_size
  np.testing.assert_allclose(centres, expected, atol=1e-6)
  np.testing.assert_array_equal(np.asarray(g.world_to_index(centres)), idx)
  np.testing.assert_allclose(np.asarray(g.voxel_centers()).reshape(-1, 3), expected, atol=1e-6)
  flat = np.asarray(g.flat_index(idx))
  np.testing.assert_array_equal(flat, np.ravel_multi_index(idx.T, g.shape))


def test_in_bounds_and_contains():
  g = GridSpec((0, 0, 0), 0.1, (2, 3, 4))
  idx = np.array([[0, 0, 0], [1, 2, 3], [2, 0, 0], [0, 3, 0], [0, 0, -1]])
  np.testing.assert_array_equal(np.asarray(g.in_bounds(idx)), [True, True, False, False, False])
  pts = np.array([[0.05, 0.05, 0.05], [0.199, 0.299, 0.399], [0.21, 0.1, 0.1], [-0.001, 0.1, 0.1]])
  np.testing.assert_array_equal(np.asarray(g.contains(pts)), [True, True, False, False])


def test_gridspec_is_hashable_static():
  a = GridSpec((0, 0, 0), 0.01, (3, 3, 3))
  b = GridSpec([0.0, 0.0, 0.0], 0.01, [3, 3, 3])
  assert a == b and hash(a) == hash(b)
  f = jax.jit(lambda x, grid: x * grid.voxel_size, static_argnames="grid")
  assert float(f(jnp.float32(2.0), grid=a)) == pytest.approx(0.02)


# ---------------------------------------------------------------------------------------- Intrinsics
@pytest.mark.parametrize("field,value", [("width", 0), ("height", -2), ("width", 3.5), ("fx", 0.0), ("fy", -1.0),
                                         ("cx", float("nan"))])
def test_bad_intrinsics_name_argument(field, value):
  kw = dict(fx=100.0, fy=100.0, cx=32.0, cy=24.0, width=64, height=48)
  kw[field] = value
  with pytest.raises(ValueError, match=field):
    Intrinsics(**kw)


def test_from_fov_matches_mem_camera():
  k = Intrinsics.mem()
  assert k.width == 640 and k.height == 480
  assert k.fx == pytest.approx(432.97, abs=0.01) and k.cx == 320 and k.cy == 240
  np.testing.assert_allclose(k.matrix, np.load(MEM_VIEWS)["intrinsic"], atol=1e-3)
  # independent: tan(fovy/2) = (h/2) / f
  assert math.degrees(2 * math.atan(240 / k.fy)) == pytest.approx(58.0)
  with pytest.raises(ValueError, match="fovy_deg"):
    Intrinsics.from_fov(0.0, 64, 48)
  assert Intrinsics.mem().ray_grid_shape(8) == (60, 80)
  with pytest.raises(ValueError, match="stride"):
    Intrinsics.mem().ray_grid_shape(0)


# ---------------------------------------------------------------------------------- look-at, pool
def test_look_at_axes():
  eye, target = np.array([0.1, -0.3, 0.2]), np.array([0.0, 0.25, 0.1])
  t = np.asarray(look_at(eye, target))
  rot = t[:3, :3]
  np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-6)
  assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-6)
  fwd = (target - eye) / np.linalg.norm(target - eye)
  np.testing.assert_allclose(rot[:, 2], fwd, atol=1e-6)  # optical axis at the target
  assert abs(rot[2, 0]) < 1e-6  # no roll: camera x is horizontal
  assert rot[2, 1] < 0  # camera y (image down) points down in the world
  np.testing.assert_allclose(t[:3, 3], eye, atol=1e-7)
  np.testing.assert_allclose(t[3], [0, 0, 0, 1])


def test_default_pool_reproduces_mem_viewpoints():
  ref = np.load(MEM_VIEWS)
  pool = np.asarray(viewpoint_pool())
  assert pool.shape == (300, 4, 4)
  np.testing.assert_allclose(pool[:, :3, 3], ref["position"], atol=1e-5)
  np.testing.assert_allclose(pool[:, :3, :3], ref["camera_to_world"][:, :3, :3], atol=2e-5)
  # every optical axis passes through its block's look-at target
  for v in range(0, 300, 37):
    d = pool[v, :3, 2]
    to_t = ref["look_at_target"][v] - pool[v, :3, 3]
    assert np.linalg.norm(np.cross(d, to_t / np.linalg.norm(to_t))) < 1e-5


def test_pool_layout_is_data():
  layout = ViewPoolLayout(targets=((0.0, 0.2, 0.1),), nx=3, nz=4)
  pool = np.asarray(viewpoint_pool(layout))
  assert pool.shape == (12, 4, 4)
  np.testing.assert_allclose(pool[0, :3, 3], [layout.x_range[0], layout.y_plane, layout.z_range[0]], atol=1e-6)


# -------------------------------------------------------------------------------------- camera rays
def test_camera_rays_project_back_to_pixel_centres():
  k = Intrinsics(300.0, 280.0, 40.5, 29.0, 80, 60)
  pose = np.asarray(look_at([0.05, -0.3, 0.1], [0.0, 0.2, 0.12]))
  for stride in (1, 4):
    o, d, f = (np.asarray(a, np.float64) for a in camera_rays(k, pose, stride))
    rows, cols = k.ray_grid_shape(stride)
    assert o.shape == (rows * cols, 3) and d.shape == (rows * cols, 3) and f.shape == (rows * cols,)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    t = 0.37
    pts_world = o + t * d
    cam = (pts_world - pose[:3, 3]) @ pose[:3, :3]  # world -> camera
    np.testing.assert_allclose(cam[:, 2], t * f, rtol=1e-5)  # optical depth
    u = k.fx * cam[:, 0] / cam[:, 2] + k.cx
    v = k.fy * cam[:, 1] / cam[:, 2] + k.cy
    uu, vv = np.meshgrid(np.arange(cols) * stride + stride // 2 + 0.5, np.arange(rows) * stride + stride // 2 + 0.5)
    np.testing.assert_allclose(u, uu.ravel(), atol=2e-3)
    np.testing.assert_allclose(v, vv.ravel(), atol=2e-3)


def test_camera_rays_validate_pose():
  k = Intrinsics.from_fov(60, 32, 24)
  bad = np.eye(4)
  bad[0, 3] = np.nan
  with pytest.raises(ValueError, match="pose"):
    camera_rays(k, bad)
  with pytest.raises(ValueError, match="pose"):
    camera_rays(k, np.eye(3))
  with pytest.raises(ValueError, match="pose"):
    camera_rays(k, np.diag([2.0, 1, 1, 1]))
  with pytest.raises(ValueError, match="poses"):
    ViewPool.create(np.eye(4), k, 1)


def test_view_pool_rays_match_camera_rays():
  k = Intrinsics.from_fov(58, 64, 48)
  pool = ViewPool.default(stride=4, intrinsics=k)
  assert pool.num_views == 300 and pool.rays_per_view == 16 * 12 and pool.image_shape == (12, 16)
  o, d, f = camera_rays(k, pool.poses[123], 4)
  np.testing.assert_allclose(np.asarray(pool.directions[123]), np.asarray(d), atol=1e-6)
  np.testing.assert_allclose(np.asarray(pool.depth_factor[123]), np.asarray(f), atol=1e-7)
  sub = pool.subset([3, 5])
  np.testing.assert_allclose(np.asarray(sub.origins[1]), np.asarray(pool.origins[5]))


def test_grid_dict_round_trip():
  g = GridSpec((-0.4, 0.0, 0.0), 0.01, (80, 40, 26))
  d = g.to_dict()
  assert d == {"origin": [-0.4, 0.0, 0.0], "voxel_size": 0.01, "shape": [80, 40, 26]}
  assert GridSpec.from_dict(json.loads(json.dumps(d))) == g
  with pytest.raises(KeyError):
    GridSpec.from_dict({"origin": [0, 0, 0], "shape": [1, 1, 1]})
