"""Ground-truth voxelisation against trimesh point-in-mesh tests on the transformed hull meshes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from msmem_jax.geometry import GridSpec
from msmem_jax.sim import groundtruth as G
from msmem_jax.sim.library import default_library
from msmem_jax.sim.types import Scene, ShelfSpec

LIB = default_library()
SHELF = ShelfSpec()
GRID = GridSpec.preset("small")


def random_scene(seed, n_objects=14, capacity=18, tipped=0.4):
  rng = np.random.default_rng(seed)
  lo, hi = np.asarray(SHELF.interior_lower), np.asarray(SHELF.interior_upper)
  he = LIB.half_extents
  cid, valid = np.zeros(capacity, np.int32), np.zeros(capacity, bool)
  pos, quat = np.zeros((capacity, 3)), np.tile([1.0, 0, 0, 0], (capacity, 1))
  for s in rng.choice(capacity, n_objects, replace=False):
    c = int(rng.integers(1, LIB.n_classes))
    if rng.random() < tipped:
      q = rng.normal(size=4)
      q, z = q / np.linalg.norm(q), rng.uniform(0.06, 0.2)
    else:
      a = rng.uniform(0, np.pi)
      q, z = np.array([np.cos(a / 2), 0, 0, np.sin(a / 2)]), he[c, 2]
    cid[s], valid[s], quat[s] = c, True, q
    pos[s] = [rng.uniform(lo[0] + 0.04, hi[0] - 0.04), rng.uniform(lo[1] + 0.04, hi[1] - 0.04), z]
  free = np.flatnonzero(~valid)
  cid[free[0]], pos[free[0]] = 3, [0.0, 0.2, 0.1]  # an invalid slot: must not be voxelised
  return Scene(jnp.asarray(cid), jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32), jnp.asarray(valid))


def world_meshes(scene):
  """(class id, trimesh hull) of every valid object, from the library vertices and the scene pose."""
  out = []
  for i in np.flatnonzero(np.asarray(scene.valid)):
    c = LIB.classes[int(scene.class_id[i]) - 1]
    q = np.asarray(scene.quat[i], np.float64)
    rot = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    v = np.asarray(c.vertices, np.float64) @ rot.T + np.asarray(scene.pos[i], np.float64)
    out.append((c.class_id, trimesh.convex.convex_hull(v)))
  return out


def trimesh_maps(scene, points, tol=1e-6):
  """Inside-any and label (largest class among containing meshes) of points ``(Q, 3)``, and which points
  lie on a face (within ``tol``, from the hull's own face planes): there `mesh.contains` is undefined
  while the caster's polytopes are closed (a point on a face is inside)."""
  inside = np.zeros(len(points), bool)
  on_face = np.zeros(len(points), bool)
  label = np.zeros(len(points), np.int32)
  for cls, mesh in world_meshes(scene):
    lo, hi = mesh.bounds
    cand = np.flatnonzero(np.all((points >= lo - 1e-3) & (points <= hi + 1e-3), axis=1))
    if len(cand) == 0:
      continue
    p = points[cand]
    slack = np.max(p @ mesh.face_normals.T - np.einsum("fi,fi->f", mesh.face_normals, mesh.triangles[:, 0]), axis=1)
    face = np.abs(slack) < tol
    hit = mesh.contains(p) | face
    on_face[cand[face]] = True
    inside[cand[hit]] = True
    label[cand[hit]] = np.maximum(label[cand[hit]], cls)
  return inside, label, on_face


def top_class_numpy(occ, cls):
  out = np.zeros(occ.shape[:2], np.int32)
  for i in range(occ.shape[0]):
    for j in range(occ.shape[1]):
      k = np.flatnonzero(occ[i, j] & (cls[i, j] > 0))
      if len(k):
        out[i, j] = cls[i, j, k[-1]]
  return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_centre_rule_matches_trimesh_contains(seed):
  scene = random_scene(seed)
  gt = jax.jit(lambda s: G.ground_truth(s, GRID, LIB, SHELF))(scene)
  centres = np.asarray(GRID.voxel_centers(), np.float64).reshape(-1, 3)
  inside, label, on_face = trimesh_maps(scene, centres)
  occ = np.asarray(gt.occupancy).reshape(-1)
  assert inside.sum() > 2000  # the scene really fills voxels
  assert on_face.sum() < 0.01 * inside.sum()  # boundary cases are rare (upright tops on a centre plane)
  np.testing.assert_array_equal(occ, inside)
  np.testing.assert_array_equal(np.asarray(gt.voxel_class).reshape(-1), label)
  occ3, lab3 = inside.reshape(GRID.shape), label.reshape(GRID.shape)
  np.testing.assert_array_equal(np.asarray(gt.class_map), top_class_numpy(occ3, lab3))
  assert gt.occupancy.dtype == jnp.bool_ and gt.class_map.dtype == jnp.int32 and gt.class_map.shape == GRID.shape2d


def test_supersampled_fraction_matches_trimesh():
  scene = random_scene(4, n_objects=10)
  grid = GridSpec((-0.40, 0.0, 0.0), 0.02, (40, 20, 13))
  cfg = G.GroundTruthConfig(supersample=2, min_fraction=0.5)
  gt = G.ground_truth(scene, grid, LIB, SHELF, cfg)
  centres = np.asarray(grid.voxel_centers(), np.float64).reshape(-1, 3)
  off = (np.stack(np.meshgrid(*[[-0.25, 0.25]] * 3, indexing="ij"), -1).reshape(-1, 3)) * grid.voxel_size
  pts = (centres[:, None, :] + off[None]).reshape(-1, 3)
  inside, label, _ = trimesh_maps(scene, pts)
  frac = inside.reshape(-1, 8).mean(1)
  occ = frac >= 0.5
  np.testing.assert_array_equal(np.asarray(gt.occupancy).reshape(-1), occ)
  # voxel class: most frequent object class among the samples (ties → lower id)
  lab = label.reshape(-1, 8)
  counts = np.stack([(lab == c).sum(1) for c in range(LIB.n_classes)], 1)
  counts[:, 0] = 0
  ref_cls = np.where(occ & (counts.max(1) > 0), counts.argmax(1), 0)
  np.testing.assert_array_equal(np.asarray(gt.voxel_class).reshape(-1), ref_cls)
  # partially covered voxels make the supersampled map differ from the centre rule
  centre = G.ground_truth(scene, grid, LIB, SHELF)
  assert (np.asarray(centre.occupancy) != np.asarray(gt.occupancy)).sum() > 10
  strict = G.ground_truth(scene, grid, LIB, SHELF, G.GroundTruthConfig(supersample=2, min_fraction=1.0))
  np.testing.assert_array_equal(np.asarray(strict.occupancy).reshape(-1), frac == 1.0)


def test_stacked_objects_and_shelf_flag():
  """A gelatin box on a cereal box: the top-down map shows the upper object; the shelf is optional."""
  cereal, gelatin = LIB.by_name("cereal_box"), LIB.by_name("gelatin_box")
  h1, h2 = cereal.half_extents[2], gelatin.half_extents[2]
  scene = Scene(jnp.array([cereal.class_id, gelatin.class_id, 0]),
                jnp.array([[0.0, 0.2, h1], [0.0, 0.2, 2 * h1 + h2], [0, 0, 0]], jnp.float32),
                jnp.array([[1.0, 0, 0, 0]] * 3), jnp.array([True, True, False]))
  grid = GridSpec((-0.42, -0.01, -0.03), 0.01, (84, 44, 32))  # reaches into the floor and the walls
  gt = G.ground_truth(scene, grid, LIB, SHELF)
  i, j = 42, 21  # the column through both boxes' centres (x = 0.005, y = 0.205)
  assert int(gt.class_map[i, j]) == gelatin.class_id
  col = np.asarray(gt.voxel_class[i, j])
  assert set(col[col > 0]) == {cereal.class_id, gelatin.class_id}
  assert int(gt.class_map[i, j + 6]) == cereal.class_id  # beside the small box only the big one
  assert int(gt.class_map[5, 5]) == 0 and not np.asarray(gt.occupancy)[:, :, :3].any()  # floor not included
  with_shelf = G.ground_truth(scene, grid, LIB, SHELF, G.GroundTruthConfig(include_shelf=True))
  occ = np.asarray(with_shelf.occupancy)
  # voxel centres: x = −0.415 + 0.01 i, y = −0.005 + 0.01 j, z = −0.025 + 0.01 k
  assert occ[1:83, 1:43, 1:3].all() and not occ[:, :, 0].any() and not occ[:, 0, 1:3].any()  # floor board
  assert occ[1, 1:43, 3:28].all() and occ[82, 1:43, 3:28].all() and not occ[0].any()  # side walls
  assert occ[3:81, 41:43, 3:28].all()  # back wall
  assert (np.asarray(with_shelf.voxel_class)[:, :, :3] == 0).all()  # shelf voxels are class 0
  np.testing.assert_array_equal(np.asarray(with_shelf.class_map), np.asarray(gt.class_map))


def test_batch_matches_single_and_column_fill():
  scenes = [random_scene(10), random_scene(11)]
  stacked = jax.tree.map(lambda *x: jnp.stack(x), *scenes)
  batch = jax.jit(lambda s: G.ground_truth_batch(s, GRID, LIB, SHELF))(stacked)
  assert batch.occupancy.shape == (2,) + GRID.shape
  for b, s in enumerate(scenes):
    one = G.ground_truth(s, GRID, LIB, SHELF, G.GroundTruthConfig(slices_per_step=7))
    np.testing.assert_array_equal(np.asarray(batch.occupancy[b]), np.asarray(one.occupancy))
    np.testing.assert_array_equal(np.asarray(batch.class_map[b]), np.asarray(one.class_map))
  occ = np.zeros((2, 1, 5), bool)
  occ[0, 0, 3] = True
  occ[1, 0, [1, 2]] = True
  np.testing.assert_array_equal(np.asarray(G.column_fill(occ))[:, 0], [[1, 1, 1, 1, 0], [1, 1, 1, 0, 0]])


def test_jitted_ground_truth_is_shared_and_equals_the_eager_one():
  fn = G.jitted_ground_truth(GRID, LIB, SHELF)
  assert G.jitted_ground_truth(GRID, LIB, SHELF) is fn  # one compiled program per configuration
  scene = random_scene(12)
  got, want = fn(scene), G.ground_truth(scene, GRID, LIB, SHELF)
  for x, y in zip(got, want):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_bad_inputs():
  scene = random_scene(0)
  with pytest.raises(ValueError, match="grid"):
    G.ground_truth(scene, (0.0, 0.0, 0.0), LIB)
  with pytest.raises(ValueError, match="supersample"):
    G.GroundTruthConfig(supersample=0)
  with pytest.raises(ValueError, match="min_fraction"):
    G.GroundTruthConfig(min_fraction=0.0)
  with pytest.raises(ValueError, match="scene.quat"):
    G.ground_truth(scene.replace(quat=scene.quat[:, :3]), GRID, LIB)
  with pytest.raises(ValueError, match="scenes"):
    G.ground_truth_batch(scene, GRID, LIB)
