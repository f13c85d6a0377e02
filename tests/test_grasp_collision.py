"""Gripper collision checks: hand-built shelf cases, and a brute-force numpy reference (exact separating-axis
tests of the gripper's oriented boxes and exact segment–box distances of its capsules against axis-aligned
box obstacles, along a densely sampled path) on random poses that are clearly overlapping or clearly apart."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax import robot as RB
from msmem_jax.belief import Belief, uniform_prior
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.grasp import collision as C
from msmem_jax.sim import grasp_collisions as SC
from msmem_jax.grasp import representation as R
from msmem_jax.sim import mjcf
from msmem_jax.sim import skills as S
from msmem_jax.sim.groundtruth import ground_truth
from msmem_jax.sim.library import ClassSpec, default_library, library_from_table
from msmem_jax.sim.render import quat_to_mat
from msmem_jax.sim.scene import SceneConfig, sample_scene
from msmem_jax.sim.types import ShelfSpec
from msmem_jax.testing.scenes import upright_scene

LIB = default_library()
SPEC = RB.GripperSpec()
SHELF = ShelfSpec()
GRID = GridSpec.preset("small")
CFG = C.CollisionConfig()
_belief_collisions = jax.jit(C.belief_grasp_collisions, static_argnames=("grid", "shelf", "spec", "config"))


def make_scene(items, library=LIB, capacity=4):
  """``items``: ``(class name, x, y[, z])``; upright, yaw 0, resting on the floor unless z is given."""
  return upright_scene(items, capacity, lift=0.0, library=library)


def gt_belief(scene, library=LIB, grid=GRID):
  occ = ground_truth(scene, grid, library).occupancy
  ev = jnp.where(occ[..., None], jnp.array([20.0, 1.0]), jnp.array([1.0, 20.0]))
  return Belief(ev, jnp.ones(grid.shape2d + (library.n_classes,)))


def side_grasp(x, y_front, z, width, depth_in=0.02):
  """Front (+y) approach, closing along +x from the contact at x, pads ``depth_in`` behind the front face."""
  return R.contact_to_pose(np.array([[x, y_front + depth_in, z]]), (1.0, 0, 0), (0, 1.0, 0), np.array([width]))


def flags(res):
  return tuple(bool(np.asarray(getattr(res, f))[0]) for f in ("at_grasp", "on_approach", "free", "shelf_hit"))


# ------------------------------------------------------------------------------------ hand-built
SUGAR = LIB.by_name("sugar_box").half_extents


@pytest.mark.parametrize("case", ["free", "narrow", "corridor", "wall", "floor"])
def test_hand_built_cases_scene_and_belief(case):
  hx, hy, hz = SUGAR
  x, y, z = 0.0, 0.32, hz + 0.02
  items = [("sugar_box", 0.0, 0.32)]
  width = 2 * hx
  if case == "narrow":
    width = 0.02  # fingers open at 3 cm around a 3.8 cm box
  if case == "corridor":
    # a second box 7 cm to the side, in front: the 12.5 cm palm sweeps through it on the way in, while the
    # forearm (r 4.5 cm) and wrist (r 3.75 cm) that sit in front of the gripper at the grasp miss it
    items.append(("sugar_box", 0.07, 0.08))
  if case == "wall":
    x = SHELF.interior_upper[0] - 0.03
    items = [("sugar_box", x, 0.32)]
  if case == "floor":
    z = 0.005  # the pads reach 1.1 cm below the grasp centre: into the floor board
  scene = make_scene(items)
  pose = side_grasp(x - hx, y - hy, z, width)
  expected = {"free": (False, False, True, False), "narrow": (True, True, False, False),
              "corridor": (False, True, False, False), "wall": (True, True, False, True),
              "floor": (True, True, False, True)}[case]
  res = SC.scene_grasp_collisions(scene, pose.pos, pose.rot, pose.width)
  assert flags(res) == expected
  # a belief holding the true occupancy on the 1 cm grid agrees
  res_b = _belief_collisions(gt_belief(scene), GRID, pose.pos, pose.rot, pose.width)
  assert flags(res_b) == expected


def test_belief_unknown_and_margin_rules():
  hx, hy, hz = SUGAR
  scene = make_scene([("sugar_box", 0.0, 0.32)])
  pose = side_grasp(-hx, 0.32 - hy, hz + 0.02, 2 * hx)
  prior = uniform_prior(GRID, LIB.n_classes)  # nothing observed: E[occ] = 0.5, uncertainty 1
  assert flags(_belief_collisions(prior, GRID, pose.pos, pose.rot, pose.width))[2]  # free
  strict = C.CollisionConfig(unknown_is_occupied=True)
  r = _belief_collisions(prior, GRID, pose.pos, pose.rot, pose.width, config=strict)
  assert bool(r.at_grasp[0]) and not bool(r.free[0])
  # a 1 cm margin closes the 5 mm finger clearance, in the scene and in the belief
  wide = C.CollisionConfig(margin=0.01)
  assert bool(SC.scene_grasp_collisions(scene, pose.pos, pose.rot, pose.width, config=wide).at_grasp[0])
  assert bool(_belief_collisions(gt_belief(scene), GRID, pose.pos, pose.rot, pose.width, config=wide).at_grasp[0])


def test_path_matches_simulator_entry():
  """The exit point of the checked path is the simulator's entry point (`skills._grasp_path`)."""
  rng = np.random.default_rng(3)
  gp = C.collision_points(CFG, SPEC)
  world = type("W", (), {"config": mjcf.ModelConfig(), "shelf": SHELF})()
  for i in range(12):
    a = rng.normal(size=3)
    if i % 2:
      a[1] = abs(a[1]) + 0.5
    pose = R.contact_to_pose(rng.uniform(-0.2, 0.2, 3) + [0, 0.2, 0.1], rng.normal(size=3), a, 0.05)
    path, _ = S._grasp_path(world, S.SkillConfig(), np.asarray(pose.pos, np.float64), np.asarray(pose.rot, np.float64),
                            0.05)
    x0, u1, len1, u2, len2 = C.approach_path(gp, pose.pos, pose.rot, pose.width, SPEC, SHELF, CFG)
    exit_origin = np.asarray(pose.pos) + float(len1) * np.asarray(u1) + float(len2) * np.asarray(u2)
    np.testing.assert_allclose(exit_origin, path.pos[0], atol=1e-5)
    np.testing.assert_allclose(np.asarray(pose.pos) + float(len1) * np.asarray(u1), path.pos[2], atol=1e-5)  # [1]: wait


def test_culled_equals_dense_on_a_sampled_scene():
  scene = sample_scene(jax.random.key(4), SceneConfig(capacity=16, fill_range=(0.15, 0.2)))
  rng = np.random.default_rng(4)
  g = 96
  vi = np.nonzero(np.asarray(scene.valid))[0]
  k = rng.choice(vi, g)
  rot = np.asarray(quat_to_mat(scene.quat))[k]
  he = LIB.half_extents[np.asarray(scene.class_id)[k]]
  # close across the object's narrower horizontal side, roughly from the front, at random heights and widths
  ax = np.argmin(he[:, :2], 1)
  b = rot[np.arange(g), :, ax]
  w = np.clip(2 * he[np.arange(g), ax] + rng.uniform(-0.006, 0.01, g), 0.0, SPEC.max_width)
  c = np.asarray(scene.pos)[k] - 0.5 * w[:, None] * b + rng.uniform(-0.5, 0.5, (g, 1)) * [0, 0, 1] * he[:, 2:]
  pose = R.contact_to_pose(c, b, np.array([0, 1.0, 0]) + 0.3 * rng.normal(size=(g, 3)), w)
  ref = SC.scene_grasp_collisions(scene, pose.pos, pose.rot, pose.width, config=C.CollisionConfig(pairs_per_grasp=None))
  for cfg in (CFG, C.CollisionConfig(pairs_per_grasp=8, chunk_size=32)):  # the second overflows → dense
    res = SC.scene_grasp_collisions(scene, pose.pos, pose.rot, pose.width, config=cfg)
    for f in ("at_grasp", "on_approach", "free", "shelf_hit"):
      np.testing.assert_array_equal(getattr(res, f), getattr(ref, f))
  assert int(ref.free.sum()) >= 8 and int(ref.at_grasp.sum()) >= 8 and int(ref.shelf_hit.sum()) >= 8


# ---------------------------------------------------------------------------- brute-force reference
def obb_aabb_separation(c, r, h, lo, hi):
  """Signed SAT separation of oriented boxes ``(S, ...)`` from one AABB: > 0 apart by at least that much,
  < 0 overlapping with penetration depth −value (face normals of both and the 9 edge cross products)."""
  bc, bh = 0.5 * (lo + hi), 0.5 * (hi - lo)
  axes = [np.broadcast_to(np.eye(3), r.shape), np.swapaxes(r, 1, 2)]
  for i in range(3):
    axes.append(np.cross(np.eye(3)[i][None, None, :], np.swapaxes(r, 1, 2)))
  ax = np.concatenate(axes, axis=1)  # (S, 15, 3)
  n = np.linalg.norm(ax, axis=-1)
  good = n > 1e-6
  ax = ax / np.maximum(n, 1e-12)[..., None]
  ra = np.abs(ax) @ bh
  rb = np.einsum("sak,sk->sa", np.abs(np.einsum("sai,sik->sak", ax, r)), h)
  t = np.abs(np.einsum("sai,si->sa", ax, c - bc))
  return np.max(np.where(good, t - ra - rb, -np.inf), axis=1)


def segment_box_distance(p0, p1, lo, hi, iters=80):
  """Exact (to ~1e-12 m) distance from segments ``(S, 3)`` to an AABB: golden-section search of the convex
  function t ↦ dist(p0 + t (p1 − p0), box)."""
  def dist(t):
    x = p0 + t[:, None] * (p1 - p0)
    return np.linalg.norm(np.maximum(np.maximum(lo - x, x - hi), 0.0), axis=-1)
  a, b = np.zeros(len(p0)), np.ones(len(p0))
  g = (np.sqrt(5) - 1) / 2
  for _ in range(iters):
    c1, c2 = b - g * (b - a), a + g * (b - a)
    left = dist(c1) < dist(c2)
    b = np.where(left, c2, b)
    a = np.where(left, a, c1)
  return dist(0.5 * (a + b))


def reference_separation(pos, rot, width, lo, hi):
  """Smallest signed separation of the rigid gripper (boxes + capsules, fixed ``rot`` and ``width``) from
  the AABB at each of the positions ``pos (T, 3)``: ``(T,)``."""
  bc, br, bh, caps = RB.gripper_primitives(SPEC, np.zeros(3), rot, width)
  t, nb = len(pos), len(bc)
  c = (pos[:, None] + bc[None]).reshape(-1, 3)
  sep = obb_aabb_separation(c, np.tile(br, (t, 1, 1)), np.tile(bh, (t, 1)), lo, hi).reshape(t, nb).min(1)
  for p0, p1, rad in caps:
    sep = np.minimum(sep, segment_box_distance(pos + p0, pos + p1, lo, hi) - rad)
  return sep


def reference_path(pos, rot, w_open, cfg=CFG, step=0.002):
  """Densely sampled poses of the checked path: grasp, back-off along −a, exit along −y (simulator entry)."""
  a = rot[:, 2]
  pre = pos - cfg.approach_distance * a
  _, emax = RB.gripper_extent(SPEC, rot, w_open)
  y_entry = SHELF.interior_lower[1] - cfg.front_clearance - emax[1]
  n1 = int(np.ceil(cfg.approach_distance / step)) + 1
  back = pos + np.linspace(0, 1, n1)[:, None] * (pre - pos)
  l2 = max(pre[1] - y_entry, 0.0)
  n2 = int(np.ceil(l2 / step)) + 1
  out = pre + np.linspace(0, 1, n2)[:, None] * np.array([0.0, -l2, 0.0])
  return back, out


BIG = library_from_table([ClassSpec("block_a", "box", (0.12, 0.16, 0.10), 1.0),
                          ClassSpec("block_b", "box", (0.20, 0.10, 0.14), 1.0)])


def random_cases(n, seed):
  """Random obstacles and grasp poses: half around the obstacle, half with the obstacle put on the way in."""
  rng = np.random.default_rng(seed)
  cases = []
  for i in range(n):
    name = ("block_a", "block_b")[rng.integers(2)]
    b, a = rng.normal(size=3), rng.normal(size=3)
    if rng.uniform() < 0.5:
      a[1] = abs(a[1])  # into the shelf, like real grasps
    if i % 2 == 0:
      centre = rng.uniform([-0.2, 0.12, 0.05], [0.2, 0.3, 0.2])
      pos = centre + rng.uniform(-0.2, 0.2, 3)
    else:
      pos = rng.uniform([-0.2, 0.25, 0.05], [0.2, 0.4, 0.2])
      a[1] = abs(a[1]) + 0.5
      back = pos - rng.uniform(0.1, 0.2) * a / np.linalg.norm(a)
      centre = back - [0, rng.uniform(0.0, 0.2), 0] + rng.normal(0, 0.06, 3)
    cases.append((name, centre, pos, b, a, rng.uniform(0.0, SPEC.max_width)))
  return cases


def test_scene_check_against_brute_force_reference():
  cases = random_cases(300, seed=5)
  delta = 1.5 * CFG.point_spacing
  scenes, poses, ref_at, ref_path = [], [], [], []
  for name, centre, pos, b, a, w in cases:
    he = BIG.by_name(name).half_extents
    lo, hi = centre - he, centre + he
    pose = R.contact_to_pose(pos - 0.5 * w * b / np.linalg.norm(b), b, a, w)
    p, r = np.asarray(pose.pos, np.float64), np.asarray(pose.rot, np.float64)
    w_open = min(w + CFG.open_margin, SPEC.max_width)
    sep0 = reference_separation(p[None], r, w_open, lo, hi)[0]
    sep_path = reference_separation(np.concatenate(reference_path(p, r, w_open)), r, w_open, lo, hi).min()
    scenes.append(make_scene([(name, *centre)], BIG, capacity=2))
    poses.append(pose)
    ref_at.append(np.nan if abs(sep0) < delta else sep0 < 0)
    ref_path.append(np.nan if abs(sep_path) < delta else sep_path < 0)
  ref_at, ref_path = np.array(ref_at, float), np.array(ref_path, float)
  cfg = C.CollisionConfig(check_shelf=False)
  got_at, got_any = [], []
  for sc, pose in zip(scenes, poses):
    res = SC.scene_grasp_collisions(sc, pose.pos[None], pose.rot[None], pose.width[None], BIG, config=cfg)
    got_at.append(bool(res.at_grasp[0]))
    got_any.append(not bool(res.free[0]))
  got_at, got_any = np.array(got_at), np.array(got_any)
  clear_at, clear_path = ~np.isnan(ref_at), ~np.isnan(ref_path)
  # enough clear cases of every kind
  assert (ref_at[clear_at] == 1).sum() >= 20 and (ref_at[clear_at] == 0).sum() >= 20
  assert (ref_path[clear_path] == 1).sum() >= 20 and (ref_path[clear_path] == 0).sum() >= 20
  assert ((ref_path == 1) & (ref_at == 0)).sum() >= 5  # approach-only collisions occur
  np.testing.assert_array_equal(got_at[clear_at], ref_at[clear_at] == 1)
  np.testing.assert_array_equal(got_any[clear_path], ref_path[clear_path] == 1)


def test_belief_check_against_brute_force_reference():
  """Voxel-aligned box obstacles as a belief: the sampled back-off and the exact column exit agree with the
  reference on clear cases."""
  cases = random_cases(160, seed=6)
  delta = 1.5 * CFG.point_spacing
  got, want = [], []
  cfg = C.CollisionConfig(check_shelf=False)
  for name, centre, pos, b, a, w in cases:
    he = BIG.by_name(name).half_extents
    centre = np.round(centre / GRID.voxel_size) * GRID.voxel_size  # faces on voxel boundaries
    lo, hi = np.maximum(centre - he, GRID.lower), np.minimum(centre + he, GRID.upper)  # the part on the grid
    if np.any(hi - lo < 2 * GRID.voxel_size):
      continue
    pose = R.contact_to_pose(pos - 0.5 * w * b / np.linalg.norm(b), b, a, w)
    p, r = np.asarray(pose.pos, np.float64), np.asarray(pose.rot, np.float64)
    w_open = min(w + CFG.open_margin, SPEC.max_width)
    seps = reference_separation(np.concatenate(reference_path(p, r, w_open)), r, w_open, lo, hi)
    if abs(seps.min()) < delta:  # neither clearly overlapping nor clearly apart
      continue
    centres = np.asarray(GRID.voxel_centers())
    occ = np.all((centres > lo) & (centres < hi), -1)
    bel = Belief(jnp.where(jnp.asarray(occ)[..., None], jnp.array([9.0, 1.0]), jnp.array([1.0, 9.0])),
                 jnp.ones(GRID.shape2d + (3,)))
    res = _belief_collisions(bel, GRID, pose.pos[None], pose.rot[None], pose.width[None], config=cfg)
    got.append(not bool(res.free[0]))
    want.append(seps.min() < 0)
  got, want = np.array(got), np.array(want)
  assert want.sum() >= 15 and (~want).sum() >= 15
  np.testing.assert_array_equal(got, want)


def test_validation():
  scene = make_scene([("sugar_box", 0.0, 0.3)])
  with pytest.raises(ValueError, match="rot"):
    SC.scene_grasp_collisions(scene, np.zeros((2, 3)), np.zeros((3, 3, 3)), np.zeros(2))
  with pytest.raises(ValueError, match="width"):
    SC.scene_grasp_collisions(scene, np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)), np.zeros(3))
  with pytest.raises(ValueError, match="approach_samples"):
    C.CollisionConfig(approach_samples=1)
  with pytest.raises(ValueError, match="grid"):
    C.belief_grasp_collisions(uniform_prior(GRID, 3), GridSpec((0, 0, 0), 0.02, (4, 4, 4)), np.zeros((1, 3)),
                              np.eye(3)[None], np.zeros(1))
  empty = SC.scene_grasp_collisions(scene, np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0))
  assert empty.free.shape == (0,)


# ------------------------------------------------------ the fingers close on their target (issue 14)
def _gt_belief_and_truth(seed, table, cfg, per_object=24, grid=GRID):
  """A dense sampled scene, its voxel-centre ground-truth belief on ``grid`` and the data job's candidate
  grasps with their exact true-scene flags (free at zero tolerance, free with 2 mm inflation, collision
  deeper than 2 mm)."""
  import dataclasses
  from msmem_jax.data import scene_grasps as SG
  from msmem_jax.sim import antipodal as ap
  scene = sample_scene(jax.random.key(seed), SceneConfig())
  cand = SG.draw_candidates(scene, table, {}, per_object, 0.0, np.random.default_rng(seed))
  pos, rot = (np.asarray(x, np.float32) for x in ap.grasp_poses(cand.contact1, cand.baseline, cand.approach,
                                                                 cand.width))
  w = cand.width.astype(np.float32)
  exact = lambda c: np.asarray(SC.scene_grasp_collisions(scene, pos, rot, w, LIB, SHELF, SPEC, c).free)  # noqa: E731
  free = exact(dataclasses.replace(cfg, tolerance=0.0))
  clear_free = exact(dataclasses.replace(cfg, tolerance=0.0, margin=0.002))
  deep = ~exact(dataclasses.replace(cfg, tolerance=0.002))
  res = _belief_collisions(gt_belief(scene, grid=grid), grid, pos, rot, w, SHELF, SPEC, cfg)
  return np.asarray(res.free), free, clear_free, deep


def test_belief_check_lets_fingers_close_on_their_target():
  """Against the exact true-scene check on ground-truth beliefs of dense scenes at 1 cm: without the gap
  exemption the gripper collides with its own target (almost nothing is accepted); with it, nearly every
  truly free grasp is accepted and what it accepts wrongly only grazes (≤ 2 mm)."""
  import dataclasses
  from msmem_jax.sim import antipodal as ap
  table = ap.grasp_table(LIB, ap.AntipodalConfig(num_grasps=2000, rays_per_round=2000, backend="polytope"), seed=3)
  cfg = C.CollisionConfig.from_skill(S.SkillConfig(), pairs_per_grasp=None, tolerance=0.001)
  old = dataclasses.replace(cfg, exempt_gap=False, tolerance=0.0)
  n = dict(free=0, clear=0, acc=0, acc_free=0, acc_clear=0, acc_deep=0, old_acc_free=0)
  for seed in (21, 22, 23, 24, 25, 26):
    acc, free, clear, deep = _gt_belief_and_truth(seed, table, cfg)
    old_acc = _gt_belief_and_truth(seed, table, old)[0]
    n["free"] += free.sum(); n["clear"] += clear.sum(); n["acc"] += acc.sum()
    n["acc_free"] += (acc & free).sum(); n["acc_clear"] += (acc & clear).sum(); n["acc_deep"] += (acc & deep).sum()
    n["old_acc_free"] += (old_acc & free).sum()
  assert n["free"] >= 60 and n["clear"] >= 20, n
  assert n["old_acc_free"] / n["free"] < 0.5, n  # the bug this guards against
  print(n)
  assert n["acc_free"] / n["free"] >= 0.8, n
  assert n["acc_clear"] / n["clear"] >= 0.95, n
  assert n["acc_deep"] / n["acc"] <= 0.05, n
  assert (n["acc"] - n["acc_free"]) / n["acc"] <= 0.15, n


def test_gap_exemption_hand_built():
  """A block held between the pads is not an obstacle; a block wider than the opening, a second block
  reaching into a finger, or the block reaching past the palm's top face still are (1 cm voxels)."""
  import dataclasses
  x, y, z = -0.004, 0.32, 0.11  # the block's right face 1 mm beyond a plane of voxel centres
  cfg = C.CollisionConfig(include_forearm=False, open_margin=0.004)  # 2 mm finger clearance
  centre = np.array([x, y, z])

  def belief_of(boxes):
    cen = np.asarray(GRID.voxel_centers())
    occ = np.zeros(GRID.shape, bool)
    for lo, hi in boxes:
      occ |= np.all((cen >= lo) & (cen <= hi), -1)
    return Belief(jnp.where(jnp.asarray(occ)[..., None], jnp.array([20.0, 1.0]), jnp.array([1.0, 20.0])),
                  jnp.ones(GRID.shape2d + (3,)))

  # front approach (+y) to a 4 cm wide block, closing along x, pads at the block's depth centre
  w = 0.04
  half = np.array([0.5 * w, 0.03, 0.03])
  block = (centre - half, centre + half)
  pose = R.contact_to_pose(np.array([[x - 0.5 * w, y, z]]), (1.0, 0, 0), (0, 1.0, 0), np.array([w]))
  free = lambda boxes, c=cfg: bool(_belief_collisions(belief_of(boxes), GRID, pose.pos, pose.rot, pose.width,  # noqa: E731
                                                       config=c).free[0])
  assert free([block])
  assert not free([block], dataclasses.replace(cfg, exempt_gap=False))  # its own target's voxel holds the pad
  grow = np.array([0.015, 0.0, 0.0])
  assert not free([(block[0] - grow, block[1] + grow)])  # wider than the opening: the fingers land on it
  outer = 0.5 * w + 0.002 + max(SPEC.pad_size[0], SPEC.finger_size[0])  # the right finger's outer face
  side = (centre + np.array([outer + 0.004, -0.03, -0.03]), centre + np.array([outer + 0.03, 0.03, 0.03]))
  assert free([block, side])  # a neighbour beside the finger, not touching it
  side_in = (side[0] - np.array([0.012, 0, 0]), side[1])
  assert not free([block, side_in])  # the neighbour reaches into the finger
  long = (block[0] - np.array([0.0, 0.08, 0.0]), block[1])
  assert not free([long])  # the block reaches past the palm's top face towards the robot
