"""Skills: pushes and grasps on C MuJoCo, and their swept volumes.

References: C MuJoCo's compiled gripper geometry at the recorded trajectory states (for the swept
volume), object poses before/after (for the effect of a skill), and brute-force point sampling.
"""

import mujoco
import numpy as np
import pytest

from msmem_jax import robot as RB
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.sim import mjcf
from msmem_jax.sim import physics as P
from msmem_jax.sim import skills as S
from msmem_jax.sim.library import default_library
from msmem_jax.sim.types import ShelfSpec
from msmem_jax.testing.scenes import upright_scene

LIB = default_library()
GRID = GridSpec.preset("small")


make_scene = upright_scene


def settled(items, capacity=4):
  state, report = P.settle(P.init_state(make_scene(items, capacity)), 0.3)
  assert report.ok.all()
  return state


def gripper_points_from_mujoco(result: S.SkillResult, world: P.SimWorld, world_index=0, per_geom=30, seed=0):
  """Random points inside the compiled gripper geoms (palm, fingers, wrist) at the recorded states."""
  m = world.model
  d = mujoco.MjData(m)
  rng = np.random.default_rng(seed)
  names = ["palm", "pad_left", "pad_right", "link_left", "link_right", "wrist"]
  gids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names]
  pts = []
  for k in range(0, result.trajectory.shape[1], 3):
    mujoco.mj_setState(m, d, result.trajectory[world_index, k], P.FULLPHYSICS)
    mujoco.mj_kinematics(m, d)
    for g in gids:
      size, pos, rot = m.geom_size[g], d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3)
      if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
        u = rng.uniform(-1, 1, (per_geom, 3)) * 0.9 * size
      else:  # capsule: points on the axis segment
        u = np.zeros((per_geom, 3))
        u[:, 2] = rng.uniform(-1, 1, per_geom) * size[1]
      pts.append(pos + u @ rot.T)
  return np.concatenate(pts)


def assert_swept_covers(swept, points, grid=GRID):
  """Every voxel holding a point of the gripper is in the (conservative) swept volume."""
  idx = np.floor((points - np.asarray(grid.origin)) / grid.voxel_size).astype(int)
  inside = np.all((idx >= 0) & (idx < np.asarray(grid.shape)), axis=1)
  assert inside.sum() > 50
  hit = swept[idx[inside, 0], idx[inside, 1], idx[inside, 2]]
  assert hit.all(), f"{np.sum(~hit)} of {len(hit)} gripper points outside the swept volume"
  # and it is not wildly larger than the voxels the points fall in
  occupied = np.zeros_like(swept)
  occupied[idx[inside, 0], idx[inside, 1], idx[inside, 2]] = True
  assert swept.sum() < 4 * occupied.sum()


# Sideways start offsets of the push below (world 0 is the unperturbed push). A round can rolls off the flat
# fingertips to either side and how far is chaotic: measured on 2026-12-18 over 76 pushes (start offsets of
# 0.1-5 mm along x and y, both signs, Euler and implicitfast), the can went 10.2-11.8 cm forward and 0.0-3.0 cm
# sideways, sideways / forward <= 0.28; the 2 cm sideways bound this test had held at the default start only.
# These offsets include ones that drift the most (-0.5 mm: 2.9 cm, -1 mm: 2.6 cm sideways).
PUSH_OFFSETS = (0.0, 1e-4, -5e-4, 1e-3, -1e-3)


def test_push_moves_target_and_not_far_object():
  state = settled([("tomato_soup_can", 0.1, 0.22), ("sugar_box", -0.25, 0.2)])
  start, end, h = (0.1, 0.12), (0.1, 0.30), 0.05
  dx = np.array([[d, 0.0] for d in PUSH_OFFSETS])
  r = S.execute_push(state, np.asarray(start) + dx, np.asarray(end) + dx, h, grid=GRID)
  p0, p1 = state.object_pos()[0], r.state.object_pos()
  forward, sideways = p1[:, 0, 1] - p0[0, 1], np.abs(p1[:, 0, 0] - p0[0, 0])
  assert np.all(forward > 0.04), forward  # from every start the can went into the shelf with the tool ...
  assert np.all(sideways < 0.35 * forward), (sideways, forward)  # ... mainly along the push
  assert np.all(np.linalg.norm(p1[:, 1] - p0[1], axis=-1) < 2e-3)  # the far box stayed put
  assert r.success.all() and r.moved[:, 0].all() and not r.moved[:, 1].any() and not r.shelf_hit.any()
  assert np.all(r.held == -1) and r.state.valid[:, :2].all()
  # the swept volume covers the gripper along its path (MuJoCo geometry at the recorded states) ...
  assert_swept_covers(r.swept[0], gripper_points_from_mujoco(r, state.world))
  # ... contains the fingertip segment at push height, and stays away from the far side of the shelf
  for y in np.linspace(start[1], end[1], 10):
    i, j, k = (np.floor((np.array([start[0], y, h]) - np.asarray(GRID.origin)) / GRID.voxel_size)).astype(int)
    assert r.swept[0, i, j, k]
  xs = np.asarray(GRID.voxel_centers())[..., 0]
  assert not r.swept[0][xs < -0.1].any()
  # the gripper ends parked outside the shelf
  assert np.all(r.report.left_shelf == False)  # noqa: E712


def test_push_front_approach_and_batch():
  state = settled([("tomato_soup_can", 0.1, 0.22), ("gelatin_box", -0.2, 0.25)])
  cfg = S.SkillConfig(push_approach="front")
  starts = np.array([[0.1, 0.05], [-0.35, 0.05]])
  ends = np.array([[0.1, 0.25], [-0.35, 0.15]])
  r = S.execute_push(state, starts, ends, 0.05, config=cfg, grid=None)
  assert r.state.batch_size == 2 and r.swept is None
  assert r.moved[0, 0] and not r.moved[1].any()
  assert not r.success[1]  # nothing moved in world 1
  assert r.shelf_hit[1]  # 4 cm from the left wall the 12.5 cm palm cuts through the board


def test_push_validation():
  state = settled([("tomato_soup_can", 0.1, 0.22)])
  with pytest.raises(ValueError, match="height"):
    S.execute_push(state, (0.0, 0.1), (0.0, 0.2), 0.5)
  with pytest.raises(ValueError, match="start_xy"):
    S.execute_push(state, (0.0, 0.1, 0.0), (0.0, 0.2), 0.05)
  with pytest.raises(ValueError, match="broadcast"):
    S.execute_push(state, np.zeros((2, 2)), np.zeros((3, 2)), 0.05)
  with pytest.raises(ValueError, match="SkillConfig.push_approach"):
    S.SkillConfig(push_approach="sideways")


def test_grasp_lifts_and_removes_isolated_box():
  state = settled([("sugar_box", 0.0, 0.2), ("gelatin_box", 0.3, 0.3)])
  box = LIB.by_name("sugar_box")
  he = box.half_extents
  p0 = state.object_pos()[0]
  # approach into the shelf (+y), close across the 38 mm side (x), pads 2 cm deep on the front face
  center = (p0[0, 0], p0[0, 1] - he[1] + 0.022, p0[0, 2] + 0.02)
  g = RB.GraspPose.create(center, (0.0, 1.0, 0.0), (1.0, 0.0, 0.0), 0.06)
  r = S.execute_grasp(state, g, grid=GRID)
  assert r.success[0] and r.held[0] == 0
  assert not r.state.valid[0, 0] and r.state.valid[0, 1]
  np.testing.assert_array_equal(np.asarray(r.scene.valid)[0], [False, True, False, False])
  # the object left with the gripper: recorded trajectory shows it lifted and carried out of the shelf
  w = state.world
  q = r.trajectory[0][:, w.state_slices["qpos"]]
  a = w.layout.qpos[0]
  assert q[:, a + 2].max() > p0[0, 2] + 0.01
  assert q[-1, a + 1] < ShelfSpec().interior_lower[1]
  # the untouched neighbour stayed put; nothing is reported as having left the shelf
  assert np.linalg.norm(r.state.object_pos()[0, 1] - p0[1]) < 2e-3
  assert not r.report.left_shelf.any()
  assert_swept_covers(r.swept[0], gripper_points_from_mujoco(r, w))


def test_grasp_path_runs_noslip_from_the_closing_on():
  """NoSlip (off in the compiled model) covers the grasp from the first closing command to the end."""
  state = settled([("sugar_box", 0.0, 0.2)])
  w = state.world
  assert w.model.opt.noslip_iterations == 0 and w.noslip_model.opt.noslip_iterations > 0
  rot = RB.grasp_rotation((0.0, 1.0, 0.0), (1.0, 0.0, 0.0))
  path, t_lift = S._grasp_path(w, S.SkillConfig(), np.array([0.0, 0.19, 0.1]), rot, 0.06)
  t, width = np.asarray(path.t), np.asarray(path.width)
  closing = np.flatnonzero(np.diff(width) < 0)[0]  # first segment that closes the fingers
  assert path.noslip_from == pytest.approx(t[closing]) and path.noslip_from < t_lift
  s_path = S._push_path(w, S.SkillConfig(), (0.0, 0.1), (0.0, 0.3), 0.05)
  assert s_path.noslip_from is None


def test_grasp_batch_hit_and_miss():
  state = settled([("tomato_soup_can", 0.0, 0.2)])
  can = LIB.by_name("tomato_soup_can")
  z = can.half_extents[2]
  g = RB.GraspPose.create(np.array([[0.0, 0.2 - 0.012, z], [0.25, 0.2, z]]), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0), 0.08)
  r = S.execute_grasp(state, g, nthread=2)
  np.testing.assert_array_equal(r.success, [True, False])
  np.testing.assert_array_equal(r.held, [0, -1])
  assert r.state.valid[1, 0] and not r.state.valid[0, 0]


def test_grasp_validation():
  with pytest.raises(ValueError, match="width"):
    RB.GraspPose.create((0, 0.2, 0.1), (0, 1, 0), (1, 0, 0), 0.1)
  with pytest.raises(ValueError, match="parallel"):
    RB.GraspPose.create((0, 0.2, 0.1), (0, 1, 0), (0, 2, 0), 0.05)
  with pytest.raises(ValueError, match="approach"):
    RB.GraspPose.create((0, 0.2, 0.1), (0, 0, 0), (1, 0, 0), 0.05)
  with pytest.raises(ValueError, match="center"):
    RB.GraspPose.create((0, 0.2), (0, 1, 0), (1, 0, 0), 0.05)
  g = RB.GraspPose.create((0, 0.2, 0.1), (0, 2, 0), (1, 1, 0), 0.05)
  np.testing.assert_allclose(np.asarray(g.approach), [0, 1, 0], atol=1e-6)
  np.testing.assert_allclose(np.asarray(g.baseline), [1, 0, 0], atol=1e-6)  # orthogonalised
  rot = np.asarray(g.rot)
  np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-6)
  state = P.init_state(make_scene([("sugar_box", 0.0, 0.2)]), config=mjcf.ModelConfig(gripper=None))
  with pytest.raises(ValueError, match="gripper"):
    S.execute_grasp(state, g)


@pytest.mark.parametrize("conservative", [False, True])
def test_rasterize_gripper_matches_brute_force(conservative):
  spec = RB.GripperSpec()
  grid = GridSpec.from_bounds((-0.2, -0.6, -0.1), (0.2, 0.3, 0.3), 0.008)
  rot = RB.grasp_rotation((0.3, 1.0, -0.2), (1.0, 0.0, 0.4))
  pos = np.array([0.01, 0.1, 0.1])
  vox = RB.rasterize_gripper(grid, pos[None], rot[None], np.array([0.05]), spec, conservative=conservative)
  grow = 0.5 * np.sqrt(3) * grid.voxel_size if conservative else 0.0
  # brute force: classify every voxel centre against the boxes and capsules directly
  c = np.asarray(grid.voxel_centers(), np.float64).reshape(-1, 3)
  inside = np.zeros(len(c), bool)
  cs, hs = spec.boxes(0.05)
  for cc, hh in zip(cs, hs):
    local = (c - (pos + rot @ cc)) @ rot
    inside |= np.linalg.norm(np.maximum(np.abs(local) - hh, 0), axis=1) <= grow + 1e-12
  p0, p1, r = spec.wrist_capsule()
  fa = RB.forearm_pose(spec, pos, rot)
  for a, b, rad in ((pos + rot @ p0, pos + rot @ p1, r), (fa, fa - np.array([0, spec.forearm_length, 0]), spec.forearm_radius)):
    t = np.clip((c - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
    inside |= np.linalg.norm(c - (a + t[:, None] * (b - a)), axis=1) <= rad + grow
  np.testing.assert_array_equal(vox.reshape(-1), inside)
  if conservative:  # every voxel the gripper touches: random gripper points land in marked voxels
    rng = np.random.default_rng(0)
    for cc, hh in zip(cs, hs):
      p = pos + (cc + rng.uniform(-1, 1, (500, 3)) * hh) @ rot.T
      idx = np.floor((p - np.asarray(grid.origin)) / grid.voxel_size).astype(int)
      assert vox[idx[:, 0], idx[:, 1], idx[:, 2]].all()
  assert inside.sum() > 1000
