"""Antipodal sampler (`msmem_jax.grasp.antipodal`): hand-computed boxes and prisms, trimesh cross-checks."""

import math
import os

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from msmem_jax.sim import antipodal as ap
from msmem_jax.sim.library import ClassSpec, class_mesh, default_library, make_class
from msmem_jax.sim.mjcf import GripperSpec

MU = 0.4
COS = 1.0 / math.sqrt(1.0 + MU * MU)


def _cfg(**kw):
  base = dict(num_grasps=1500, rays_per_round=1500, friction=MU, num_rolls=8)
  base.update(kw)
  return ap.AntipodalConfig(**base)


@pytest.fixture(scope="module")
def small_box():
  # 4 × 6 × 10 cm: graspable across x (4 cm) and y (6 cm), not along z (10 cm > the 8.5 cm stroke)
  return make_class(ClassSpec("test_box", "box", (0.04, 0.06, 0.10), 0.2), 1)


@pytest.fixture(scope="module")
def box_grasps(small_box):
  return ap.antipodal_grasps(small_box, _cfg(), seed=3)


# ------------------------------------------------------------------------------ hand-computed box
def test_box_pairs_lie_on_opposite_faces_with_box_widths(small_box, box_grasps):
  g = box_grasps
  assert len(g) == 1500
  he = small_box.half_extents.astype(np.float64)
  n1, n2 = g.normal1.astype(np.float64), g.normal2.astype(np.float64)
  # contacts on face planes, normals are ± unit axes, and the second face is the opposite one
  axis = np.argmax(np.abs(n1), axis=1)
  np.testing.assert_allclose(np.abs(n1).max(1), 1.0, atol=1e-6)
  np.testing.assert_allclose(n2, -n1, atol=1e-6)
  rows = np.arange(len(g))
  np.testing.assert_allclose(np.abs(g.contact1[rows, axis]), he[axis], atol=1e-6)
  np.testing.assert_allclose(np.abs(g.contact2[rows, axis]), he[axis], atol=1e-6)
  assert np.all(np.sign(g.contact1[rows, axis]) == -np.sign(g.contact2[rows, axis]))
  # the chord's extent along the face normal is exactly the box size on that axis
  chord = (g.contact2 - g.contact1).astype(np.float64)
  np.testing.assert_allclose(np.abs(chord[rows, axis]), 2 * he[axis], atol=2e-6)
  # only the 4 cm and 6 cm axes fit the gripper; both occur
  assert set(np.unique(axis)) == {0, 1}
  sizes = 2 * he[axis]
  assert np.all(g.width >= sizes - 1e-6) and np.all(g.width <= sizes * math.sqrt(1 + MU * MU) + 1e-6)


def test_box_grasps_are_antipodal_and_orthonormal(box_grasps):
  g = box_grasps
  b, a = g.baseline.astype(np.float64), g.approach.astype(np.float64)
  np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, atol=1e-5)
  np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
  assert np.abs(np.einsum("ij,ij->i", a, b)).max() < 1e-5
  np.testing.assert_allclose(g.contact1 + g.width[:, None] * g.baseline, g.contact2, atol=2e-6)
  # inside both friction cones, and the cone is actually used (max angle close to atan μ)
  assert np.all(np.einsum("ij,ij->i", -b, g.normal1) >= COS - 1e-6)
  assert np.all(np.einsum("ij,ij->i", b, g.normal2) >= COS - 1e-6)
  ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", -b, g.normal1), -1, 1)))
  assert ang.max() > 0.8 * math.degrees(math.atan(MU))


def test_friction_cone_widens_with_mu(small_box):
  narrow = ap.antipodal_grasps(small_box, _cfg(friction=0.1, num_grasps=600), seed=0)
  ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", -narrow.baseline, narrow.normal1), -1, 1)))
  assert ang.max() <= math.degrees(math.atan(0.1)) + 1e-3
  assert ang.max() > 0.8 * math.degrees(math.atan(0.1))


def test_rolls_span_the_circle_about_the_baseline(small_box):
  g = ap.antipodal_grasps(small_box, _cfg(self_collision=False, num_grasps=800), seed=1)
  k = 8  # without the self-collision filter every pair keeps its 8 consecutive rolls
  a = g.approach.reshape(-1, k, 3).astype(np.float64)
  b = g.baseline.reshape(-1, k, 3).astype(np.float64)
  assert np.allclose(b, b[:, :1])
  u, v = ap.approach_basis(b[:, 0])
  theta = np.arctan2(np.einsum("pkj,pj->pk", a, v), np.einsum("pkj,pj->pk", a, u))
  steps = np.mod(np.diff(theta, axis=1), 2 * np.pi)
  np.testing.assert_allclose(steps, 2 * np.pi / k, atol=1e-4)


def test_self_collision_hand_computed(small_box):
  """Contact on the 4 cm face, b = +x, approach +z: the palm spans 69–149 mm behind the contacts."""
  spec = GripperSpec()
  edges = ap.polytope_edge_directions(small_box.vertices)
  z = np.array([0.04, -0.04, 0.0])  # contact heights (the box spans z ∈ [−0.05, 0.05])
  c = np.stack([np.full(3, -0.02), np.zeros(3), z], 1)
  b = np.tile([1.0, 0.0, 0.0], (3, 1))
  a = np.tile([0.0, 0.0, 1.0], (3, 1))
  t, r = ap.grasp_poses(c, b, a, np.full(3, 0.04))
  hit = ap.gripper_self_collision(small_box.planes, small_box.vertices, t, r, np.full(3, 0.05), spec, 0.0,
                                  edges=edges)
  # z = 0.04: palm at z ∈ [−0.109, −0.029], inside the box's height → hit; z = −0.04: palm below the box;
  # z = 0: palm top at −0.069 < −0.05 → clear
  assert hit.tolist() == [True, False, False]
  # the same grasps with the fingers closed on the contacts (opening 0.03 < 0.04): the pads hit the box
  assert ap.gripper_self_collision(small_box.planes, small_box.vertices, t, r, np.full(3, 0.03), spec,
                                   edges=edges).all()
  # a sweep back along −a of 0.08 reaches the box from the z = −0.04 grasp? its pads come from below: no
  assert not ap.gripper_self_collision(small_box.planes, small_box.vertices, t[1:], r[1:], np.full(2, 0.05), spec,
                                       0.08, edges=edges).any()
  free = ap.antipodal_grasps(small_box, _cfg(num_grasps=500), seed=2)
  assert free.stats["collision_free"] < free.stats["candidates"]


def test_returned_grasps_clear_the_object_per_trimesh_contains(small_box):
  """Independent reference: points filling the (swept) gripper boxes are outside the mesh (trimesh)."""
  g = ap.antipodal_grasps(small_box, _cfg(num_grasps=300), seed=4)
  spec = GripperSpec()
  t, r = g.poses()
  centres, halves = ap.gripper_boxes(spec, np.minimum(g.width + 0.01, spec.max_width), 0.08)
  s = np.linspace(-1.0, 1.0, 7)
  lattice = np.array(np.meshgrid(s, s, s, indexing="ij")).reshape(3, -1).T
  pts = centres[:, :, None, :] + lattice[None, None] * (halves[None, :, None, :] - 2e-4)  # (G, M, L, 3)
  world = t[:, None, None, :] + np.einsum("gij,gmlj->gmli", r, pts)
  inside = class_mesh(small_box).contains(world.reshape(-1, 3))
  assert not inside.any()


# ------------------------------------------------------------------------------- cylinder prism
@pytest.fixture(scope="module")
def can():
  return default_library().by_name("tomato_soup_can")  # 20-gon prism, ⌀ 66 mm, 101 mm tall


def test_prism_grasps_are_on_the_sides_and_opposite_faces_give_the_flat_width(can):
  g = ap.antipodal_grasps(can, _cfg(backend="trimesh", num_grasps=1200), seed=0)
  assert len(g) == 1200
  # the caps are 101 mm apart (> stroke) and at right angles to the sides: no cap contacts
  assert np.abs(g.normal1[:, 2]).max() < 1e-6 and np.abs(g.normal2[:, 2]).max() < 1e-6
  assert np.abs(g.baseline[:, 2]).max() <= math.sin(math.atan(MU)) + 1e-6
  flat = can.vertices[:, :2].astype(np.float64)
  radius = np.linalg.norm(flat, axis=1).max()
  flat_to_flat = 2 * radius * math.cos(math.pi / 20)
  opposite = np.einsum("ij,ij->i", g.normal1, g.normal2) < -1 + 1e-6
  assert opposite.mean() > 0.2
  proj = g.width[opposite] * np.einsum("ij,ij->i", -g.baseline[opposite], g.normal1[opposite])
  np.testing.assert_allclose(proj, flat_to_flat, atol=2e-6)
  assert g.width.max() <= 0.085 + 1e-7 and g.width.min() >= 0.005


def test_prism_contacts_vs_trimesh_queries(can):
  """Contacts on the surface (closest_point), midpoints inside (contains), chords re-cast (ray)."""
  g = ap.antipodal_grasps(can, _cfg(backend="trimesh", num_grasps=400), seed=5)
  mesh = class_mesh(can)
  for c in (g.contact1, g.contact2):
    _, dist, _ = trimesh.proximity.closest_point(mesh, c.astype(np.float64))
    assert dist.max() < 1e-6
  mid = 0.5 * (g.contact1 + g.contact2).astype(np.float64)
  assert mesh.contains(mid).all()
  for sign, target in ((1.0, g.contact2), (-1.0, g.contact1)):
    d = sign * g.baseline.astype(np.float64)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    loc, ray, _ = mesh.ray.intersects_location(mid, d, multiple_hits=False)
    assert len(ray) == len(g)
    np.testing.assert_allclose(loc[np.argsort(ray)], target, atol=1e-5)


def test_trimesh_and_polytope_backends_agree(can):
  a = ap.antipodal_grasps(can, _cfg(backend="trimesh", num_grasps=600), seed=9)
  b = ap.antipodal_grasps(can, _cfg(backend="polytope", num_grasps=600), seed=9)
  # same random stream; the ray hits agree to float precision (edge hits may pick either face normal)
  n = min(len(a), len(b))
  same = np.all(np.abs(a.contact1[:n] - b.contact1[:n]) < 1e-5, axis=1)
  assert same.mean() > 0.98
  np.testing.assert_allclose(a.width[:n][same], b.width[:n][same], atol=1e-5)


def test_polytope_exit_matches_trimesh_rays(can):
  rng = np.random.default_rng(0)
  mesh = class_mesh(can)
  p, n = ap.sample_surface(mesh, 500, rng)
  d = ap.sample_cone(-n, COS, rng)
  o = p + 1e-5 * d
  t, idx = ap.polytope_exit(can.planes, o, d)
  loc, ray, _ = mesh.ray.intersects_location(o + 1e-4 * d, d, multiple_hits=False)
  order = np.argsort(ray)
  np.testing.assert_allclose(o[ray[order]] + t[ray[order], None] * d[ray[order]], loc[order], atol=1e-5)
  assert np.all(idx >= 0)


# --------------------------------------------------------------------------------- SAT reference
@pytest.mark.parametrize("name", ["cracker_box", "chips_can", "bleach_cleanser"])
def test_box_polytope_overlap_vs_brute_force(name):
  obj = default_library().by_name(name)
  rng = np.random.default_rng(1)
  n = 1500
  c = rng.normal(size=(n, 3)) * 0.08
  rot = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
  h = rng.uniform(0.005, 0.04, size=(n, 3))
  edges = ap.polytope_edge_directions(obj.vertices)
  exact = ap.boxes_overlap_polytope(c, rot, h, obj.planes, obj.vertices, edges, 0.0)
  faces = ap.boxes_overlap_polytope(c, rot, h, obj.planes, obj.vertices, None, 0.0)
  s = np.linspace(-1, 1, 9)
  lattice = np.array(np.meshgrid(s, s, s, indexing="ij")).reshape(3, -1).T
  bp = c[:, None] + np.einsum("nij,nmj->nmi", rot, lattice[None] * h[:, None])
  brute = np.all(bp @ obj.planes[:, :3].T <= obj.planes[:, 3] + 1e-12, -1).any(1)
  sp, _ = ap.sample_surface(class_mesh(obj), 3000, rng)
  local = np.einsum("nij,nmi->nmj", rot, sp[None] - c[:, None])
  brute |= np.all(np.abs(local) <= h[:, None], -1).any(1)
  assert not (brute & ~exact).any()  # never misses a sampled overlap
  assert (exact & ~brute).sum() <= 0.01 * n  # extra only where the sampling is too coarse to see it
  assert not (exact & ~faces).any() and faces.sum() >= exact.sum()  # face-only is a superset


def test_edge_directions_of_a_box_and_a_prism(small_box, can):
  e = ap.polytope_edge_directions(small_box.vertices)
  assert e.shape == (3, 3)
  np.testing.assert_allclose(np.sort(np.abs(e), axis=0), np.sort(np.eye(3), axis=0), atol=1e-9)
  assert len(ap.polytope_edge_directions(can.vertices)) == 11  # vertical + 10 directions of the 20-gon


# ---------------------------------------------------------------------------- convention, cache
def test_grasp_poses_match_representation(box_grasps):
  from msmem_jax.grasp.representation import contact_to_pose  # pylint: disable=import-outside-toplevel

  g = box_grasps.take(np.arange(50))
  t, r = ap.grasp_poses(g.contact1, g.baseline, g.approach, g.width)
  pose = contact_to_pose(jnp.asarray(g.contact1), jnp.asarray(g.baseline), jnp.asarray(g.approach),
                         jnp.asarray(g.width))
  np.testing.assert_allclose(t, np.asarray(pose.pos), atol=1e-6)
  np.testing.assert_allclose(r, np.asarray(pose.rot), atol=1e-5)
  np.testing.assert_allclose(t + 0.5 * g.width[:, None] * g.baseline, g.contact2, atol=2e-6)


def test_deterministic_and_cached(tmp_path, small_box):
  cfg = _cfg(num_grasps=200)
  a = ap.antipodal_grasps(small_box, cfg, seed=7)
  b = ap.antipodal_grasps(small_box, cfg, seed=7)
  c = ap.antipodal_grasps(small_box, cfg, seed=8)
  for f in ap.ObjectGrasps._FIELDS:
    np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
  assert not np.array_equal(a.contact1, c.contact1)
  lib = default_library(["gelatin_box"])
  t1 = ap.grasp_table(lib, cfg, seed=7, cache_dir=str(tmp_path))
  files = os.listdir(tmp_path)
  assert len(files) == 1 and files[0].startswith("gelatin_box-")
  ap._MEMORY.clear()
  t2 = ap.grasp_table(lib, cfg, seed=7, cache_dir=str(tmp_path))  # from the file
  np.testing.assert_array_equal(t1[1].contact1, t2[1].contact1)
  ap._MEMORY.clear()
  with open(tmp_path / files[0], "wb") as f:
    f.write(b"corrupted")
  t3 = ap.grasp_table(lib, cfg, seed=7, cache_dir=str(tmp_path))  # regenerated
  np.testing.assert_array_equal(t1[1].contact1, t3[1].contact1)


def test_too_wide_object_has_no_grasps():
  g = ap.antipodal_grasps(default_library().by_name("cereal_box"), _cfg(), seed=0)  # 87 mm > 85 mm
  assert len(g) == 0 and g.stats["rounds"] <= 3


@pytest.mark.parametrize("kw, name", [(dict(friction=0.0), "friction"), (dict(num_rolls=0), "num_rolls"),
                                      (dict(max_width=0.2), "max_width"), (dict(backend="embree"), "backend"),
                                      (dict(min_width=0.09), "min_width")])
def test_config_validation(kw, name):
  with pytest.raises(ValueError, match=name):
    ap.AntipodalConfig(**kw)
