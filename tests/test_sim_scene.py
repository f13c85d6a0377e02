"""Object library, generated assets and scene sampling, against independent references.

References: scipy ConvexHull (footprint areas, volumes), analytic prism volumes, trimesh OBJ loading,
matplotlib point-in-polygon tests (footprint overlap), and MuJoCo's compiled shelf geometry.
"""

import math
import os

import jax
import matplotlib.path as mpath
import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from msmem_jax.sim import library as L
from msmem_jax.sim import mjcf
from msmem_jax.sim.scene import SceneConfig, fill_fraction, sample_scene
from msmem_jax.sim.types import ObjectLibrary, Scene, ShelfSpec

ASSETS = os.path.join(os.path.dirname(os.path.dirname(__file__)), "assets")
YCB = {  # YCB object set (Calli et al. 2015): bounding sizes in metres and masses in kg
    "cracker_box": ((0.060, 0.158, 0.210), 0.411),
    "sugar_box": ((0.038, 0.089, 0.175), 0.514),
    "tomato_soup_can": ((0.066, 0.066, 0.101), 0.349),
    "master_chef_can": ((0.102, 0.102, 0.139), 0.414),
    "chips_can": ((0.075, 0.075, 0.250), 0.205),
    "mustard_bottle": ((0.050, 0.085, 0.175), 0.603),
    "bleach_cleanser": ((0.065, 0.098, 0.250), 1.131),
}


# ------------------------------------------------------------------------------------ library
def test_default_library_classes():
  lib = L.default_library()
  assert len(lib.classes) >= 12
  assert [c.class_id for c in lib.classes] == list(range(1, len(lib.classes) + 1))
  for name, (size, mass) in YCB.items():
    c = lib.by_name(name)
    np.testing.assert_allclose(2 * c.half_extents, size, atol=1e-6)
    assert c.mass == pytest.approx(mass)
  kinds = {c.kind for c in lib.classes}
  assert kinds == {"box", "hull"}


@pytest.mark.parametrize("obj", L.default_library().classes, ids=lambda c: c.name)
def test_polytope_is_consistent(obj):
  v = np.asarray(obj.vertices, np.float64)
  p = np.asarray(obj.planes, np.float64)
  assert len(v) <= L.MAX_HULL_VERTICES
  np.testing.assert_allclose(0.5 * (v.min(0) + v.max(0)), 0.0, atol=1e-6)  # bbox-centred
  np.testing.assert_allclose(np.linalg.norm(p[:, :3], axis=1), 1.0, atol=1e-5)
  s = v @ p[:, :3].T - p[:, 3]
  assert s.max() < 1e-5  # every vertex inside every half-space
  assert np.all(np.sum(np.abs(s) < 1e-5, axis=0) >= 3)  # every plane is a face (tight)
  hull = ConvexHull(v)
  assert len(hull.vertices) == len(v)  # no interior points
  # planes are merged: no two planes share a normal
  n = p[:, :3]
  assert np.max(np.triu(n @ n.T, 1)) < 1 - 1e-6
  if obj.kind == "box":
    assert len(v) == 8 and len(p) == 6
    assert hull.volume == pytest.approx(float(np.prod(2 * obj.half_extents)), rel=1e-5)


def test_cylinder_prism_volume():
  c = L.default_library().by_name("tomato_soup_can")
  n = len(c.vertices) // 2
  r, h = c.half_extents[0], 2 * c.half_extents[2]
  prism = 0.5 * n * r * r * math.sin(2 * math.pi / n) * h  # regular n-gon area × height
  assert ConvexHull(np.asarray(c.vertices, np.float64)).volume == pytest.approx(prism, rel=1e-5)
  assert prism == pytest.approx(math.pi * r * r * h, rel=0.02)


def test_subset_and_unknown_names():
  lib = L.default_library(["chips_can", "sugar_box"])
  assert lib.names == ("background", "chips_can", "sugar_box")
  assert lib.classes[0].class_id == 1
  with pytest.raises(ValueError, match="names"):
    L.default_library(["sugar_box", "no_such_thing"])


def test_export_roundtrip(tmp_path):
  lib = L.default_library()
  paths = L.export_meshes(str(tmp_path), lib)
  assert len(paths) == len(lib.classes)
  for c, path in zip(lib.classes, paths):
    m = trimesh.load(path, process=False)
    assert m.is_watertight
    got = np.sort(np.round(np.asarray(m.vertices), 6), axis=0)
    np.testing.assert_allclose(got, np.sort(np.round(np.asarray(c.vertices, np.float64), 6), axis=0), atol=2e-6)


def test_shipped_assets_match_generator(tmp_path):
  mjcf.export_assets(str(tmp_path))
  for rel in ["shelf.xml", "gripper.xml"] + [f"objects/{c.name}.obj" for c in L.default_library().classes]:
    shipped = os.path.join(ASSETS, rel)
    assert os.path.exists(shipped), f"{rel} missing: run python -m msmem_jax.sim.mjcf --export assets"
    with open(shipped) as f, open(tmp_path / rel) as g:
      assert f.read() == g.read(), f"assets/{rel} drifted from the generator"


def test_shelf_model_matches_spec():
  import mujoco

  shelf = ShelfSpec()
  m = mujoco.MjModel.from_xml_path(os.path.join(ASSETS, "shelf.xml"))
  assert m.nmat >= 1  # mjx.ray needs a material
  lo, hi = shelf.boxes()
  for name, a, b in zip(mjcf.SHELF_BOARDS, lo, hi):
    g = m.geom(name)
    np.testing.assert_allclose(g.pos - g.size, a, atol=1e-9)
    np.testing.assert_allclose(g.pos + g.size, b, atol=1e-9)
  # the interior is free of boards, and the floor top is z = 0
  assert m.geom("shelf_floor").pos[2] + m.geom("shelf_floor").size[2] == pytest.approx(shelf.interior_lower[2])
  gm = mujoco.MjModel.from_xml_path(os.path.join(ASSETS, "gripper.xml"))
  assert gm.nmocap == 2 and gm.nu == 1
  assert gm.actuator_ctrlrange[0, 1] == pytest.approx(0.085)


# The frozen reference models: XML written by the ElementTree generator of msmem_jax.sim.mjcf before it built
# models with mujoco.MjSpec (tests/data/README.md); never regenerated from the current code.
FROZEN = os.path.join(os.path.dirname(__file__), "data")
FROZEN_CONFIGS = {
    "frozen_scene_default.xml": {},
    "frozen_scene_options.xml": dict(gripper=None, midphase_proxy=False, mjx_caps=False, sleep=True,
                                     noslip_always=True, integrator="implicitfast", object_condim=4),
}


def _frozen_scene():
  """Five slots: a box, a hull, an empty slot, a removed hull (class kept, ``valid`` False) and a tilted box."""
  lib = L.default_library()
  names = ["sugar_box", "tomato_soup_can", None, "mustard_bottle", "cracker_box"]
  cls = np.array([0 if n is None else lib.by_name(n).class_id for n in names], np.int32)
  pos = np.array([[-0.21, 0.13, 0.0875], [0.05, 0.2, 0.0505], [0, 0, 0], [0.17, 0.31, 0.0875],
                  [-0.03, 0.33, 0.105]], np.float32)
  rot = Rotation.from_rotvec([[0, 0, 0.3], [0, 0, -1.1], [0, 0, 0], [0, 0, 2.0], [0.02, -0.01, 0.7]])
  quat = np.roll(rot.as_quat(), 1, axis=1).astype(np.float32)  # scipy (x, y, z, w) -> MuJoCo (w, x, y, z)
  valid = np.array([True, True, False, False, True])
  return Scene(class_id=cls, pos=pos, quat=quat, valid=valid)


def _model_fields(m):
  """Every numeric array and scalar of an ``MjModel`` and of its ``opt``, and the names of all elements."""
  import mujoco

  out = {}
  for obj, prefix in ((m, ""), (m.opt, "opt.")):
    for k in dir(obj):
      v = getattr(obj, k) if not k.startswith("_") else None
      if isinstance(v, np.ndarray) or (isinstance(v, (int, float)) and not isinstance(v, bool)):
        out[prefix + k] = np.asarray(v)
  out["names"] = np.frombuffer(m.names, np.uint8)
  for kind, n in ((mujoco.mjtObj.mjOBJ_BODY, m.nbody), (mujoco.mjtObj.mjOBJ_GEOM, m.ngeom),
                  (mujoco.mjtObj.mjOBJ_JOINT, m.njnt), (mujoco.mjtObj.mjOBJ_MESH, m.nmesh),
                  (mujoco.mjtObj.mjOBJ_ACTUATOR, m.nu), (mujoco.mjtObj.mjOBJ_EQUALITY, m.neq),
                  (mujoco.mjtObj.mjOBJ_NUMERIC, m.nnumeric), (mujoco.mjtObj.mjOBJ_MATERIAL, m.nmat)):
    out[f"names.{kind.name}"] = np.array([mujoco.mj_id2name(m, kind, i) or "" for i in range(n)])
  return out


@pytest.mark.parametrize("frozen", sorted(FROZEN_CONFIGS))
def test_build_model_matches_frozen_xml(frozen):
  """`build_model` (MjSpec) compiles the same model, field by field and bit for bit, as frozen XML."""
  import mujoco

  with open(os.path.join(FROZEN, frozen)) as f:
    ref = _model_fields(mujoco.MjModel.from_xml_string(f.read()))
  model, layout = mjcf.build_model(_frozen_scene(), config=mjcf.ModelConfig(**FROZEN_CONFIGS[frozen]))
  got = _model_fields(model)
  assert sorted(got) == sorted(ref)
  differ = [k for k in ref if ref[k].shape != got[k].shape
            or not np.array_equal(ref[k], got[k], equal_nan=ref[k].dtype.kind == "f")]
  assert not differ, f"fields differing from tests/data/{frozen}: {differ}"
  assert layout.body.tolist()[2] == -1 and min(layout.body[[0, 1, 3, 4]]) > 0  # empty slot 2 has no body
  assert layout.has_gripper == ("gripper" not in FROZEN_CONFIGS[frozen])


# ------------------------------------------------------------------------------------ scenes
def _world_footprints(scene, lib):
  """Independent footprints: rotate the vertices by the scene quaternion (scipy) and take 2-D hulls."""
  out = []
  for i in np.flatnonzero(np.asarray(scene.valid)):
    c = lib.classes[int(scene.class_id[i]) - 1]
    w, x, y, z = np.asarray(scene.quat[i], np.float64)
    rot = Rotation.from_quat([x, y, z, w]).as_matrix()
    v = np.asarray(c.vertices, np.float64) @ rot.T + np.asarray(scene.pos[i], np.float64)
    xy = v[:, :2]
    out.append((xy[ConvexHull(xy).vertices], v))
  return out


def test_sample_scene_reproducible():
  cfg = SceneConfig()
  a = sample_scene(jax.random.key(7), cfg)
  b = sample_scene(jax.random.key(7), cfg)
  c = sample_scene(jax.random.key(8), cfg)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  assert not np.array_equal(np.asarray(a.pos), np.asarray(c.pos))
  # raw uint32 keys work too
  d = sample_scene(jax.random.PRNGKey(7), cfg)
  assert d.capacity == cfg.capacity


@pytest.mark.parametrize("hard", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scene_fill_overlap_and_pose(seed, hard):
  lib, shelf = L.default_library(), ShelfSpec()
  cfg = SceneConfig(hard=hard)
  scene = sample_scene(jax.random.key(seed), cfg)
  lo, hi = np.asarray(shelf.interior_lower), np.asarray(shelf.interior_upper)
  area = (hi[0] - lo[0]) * (hi[1] - lo[1])
  fps = _world_footprints(scene, lib)
  fill = sum(ConvexHull(p).volume for p, _ in fps) / area  # 2-D hull "volume" is the area
  assert cfg.fill_range[0] - 1e-6 <= fill <= cfg.fill_range[1] + 1e-6
  assert fill == pytest.approx(fill_fraction(scene, lib, shelf), rel=1e-5)
  # footprints inside the floor, objects upright and resting just above it
  for i, (p, v) in zip(np.flatnonzero(np.asarray(scene.valid)), fps):
    assert p[:, 0].min() >= lo[0] - 1e-6 and p[:, 0].max() <= hi[0] + 1e-6
    assert p[:, 1].min() >= lo[1] - 1e-6 and p[:, 1].max() <= hi[1] + 1e-6
    assert v[:, 2].min() == pytest.approx(lo[2] + cfg.lift, abs=1e-5)
    q = np.asarray(scene.quat[i], np.float64)
    assert abs(q[1]) < 1e-6 and abs(q[2]) < 1e-6
  # no two footprints overlap: point-in-polygon counts on a dense grid (matplotlib)
  xs, ys = np.meshgrid(np.linspace(lo[0], hi[0], 400), np.linspace(lo[1], hi[1], 200))
  pts = np.c_[xs.ravel(), ys.ravel()]
  count = np.zeros(len(pts), int)
  for p, _ in fps:
    count += mpath.Path(p).contains_points(pts)
  assert count.max() <= 1
  # and the separating-axis gaps respect min_gap pairwise (distance between hulls via dense sampling)
  for a in range(len(fps)):
    for b in range(a + 1, len(fps)):
      pa, pb = fps[a][0], fps[b][0]
      d = np.min(np.linalg.norm(_edge_points(pa)[:, None] - _edge_points(pb)[None], axis=-1))
      assert d >= cfg.min_gap - 1e-3
  if hard:
    split = lo[1] + cfg.front_fraction * (hi[1] - lo[1])
    for i in np.flatnonzero(np.asarray(scene.valid)):
      c = lib.classes[int(scene.class_id[i]) - 1]
      y = float(scene.pos[i, 1])
      if 2 * c.half_extents[2] >= cfg.tall_height:
        assert y <= split + 1e-6
      else:
        assert y >= split - 1e-6


def _edge_points(poly, n=40):
  e = np.roll(poly, -1, 0)
  t = np.linspace(0, 1, n, endpoint=False)[:, None, None]
  return (poly[None] + t * (e - poly)[None]).reshape(-1, 2)


def test_class_subset_and_weights():
  cfg = SceneConfig(class_names=("sugar_box", "tomato_soup_can"), class_weights=(1.0, 0.0), fill_range=(0.1, 0.2))
  scene = sample_scene(jax.random.key(3), cfg)
  lib = L.default_library()
  ids = set(np.asarray(scene.class_id)[np.asarray(scene.valid)].tolist())
  assert ids == {lib.by_name("sugar_box").class_id}


def test_config_validation():
  with pytest.raises(ValueError, match="class_names"):
    sample_scene(jax.random.key(0), SceneConfig(class_names=("sugar_box", "flux_capacitor")))
  with pytest.raises(ValueError, match="fill_range"):
    SceneConfig(fill_range=(0.3, 0.95))
  with pytest.raises(ValueError, match="fill_range"):
    SceneConfig(fill_range=(-0.1, 0.3))
  with pytest.raises(ValueError, match="fill_range"):
    SceneConfig(fill_range=(0.5, 0.4))
  with pytest.raises(ValueError, match="capacity"):
    SceneConfig(capacity=0)
  with pytest.raises(ValueError, match="class_weights"):
    SceneConfig(class_names=("sugar_box",), class_weights=(1.0, 2.0))
  # objects larger than the shelf: too tall, and too wide for the floor at some yaw
  tall = L.ClassSpec("tower", "box", (0.05, 0.05, 0.30), 0.5)
  wide = L.ClassSpec("plank", "box", (0.05, 0.45, 0.05), 0.5)
  for spec in (tall, wide):
    lib = L.library_from_table(L.OBJECT_TABLE[:2] + (spec,))
    with pytest.raises(ValueError, match="class_names"):
      sample_scene(jax.random.key(0), SceneConfig(), library=lib)
    # fine when the offending class is not drawn
    sample_scene(jax.random.key(0), SceneConfig(class_names=("cracker_box",), fill_range=(0.05, 0.1)), library=lib)
  assert isinstance(lib, ObjectLibrary)


def test_capacity_too_small_raises():
  with pytest.raises(RuntimeError, match="capacity"):
    sample_scene(jax.random.key(0), SceneConfig(capacity=2, fill_range=(0.3, 0.4), max_restarts=2))
