"""The robot layer: gripper extent against dense surface samples, keyframes against hand-computed cases, and
the numpy (host) and jax.numpy (jit) forms of each builder against each other."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax import robot as R

SPEC = R.GripperSpec()
SHELF = R.ShelfSpec()
SKILL = R.SkillConfig()


def random_rotations(seed, n):
  rng = np.random.default_rng(seed)
  out = []
  while len(out) < n:
    a, b = rng.normal(size=3), rng.normal(size=3)
    if abs(a @ b) < 0.9 * np.linalg.norm(a) * np.linalg.norm(b):
      out.append(R.grasp_rotation(a, b))
  return np.stack(out)


@pytest.mark.parametrize("width", [0.0, 0.04, 0.085, 0.2])
def test_extent_bounds_dense_surface_samples(width):
  """Every surface sample of boxes and capsules lies inside the extent, and the extent is tight to them
  (within the sample spacing), for random orientations and openings (clipped to the stroke)."""
  gp = R.gripper_points(SPEC, 0.002, 0.002)
  w = min(width, SPEC.max_width)
  for rot in random_rotations(0, 6):
    hand = gp.hand + 0.5 * w * gp.finger[:, None] * np.array([1.0, 0, 0])
    pts = np.concatenate([hand @ rot.T, rot @ gp.wrist_end + gp.forearm])
    lo, hi = R.gripper_extent(SPEC, rot, width)
    assert np.all(pts.min(0) >= lo - 1e-6) and np.all(pts.max(0) <= hi + 1e-6)
    np.testing.assert_allclose(lo, pts.min(0), atol=3e-3)
    np.testing.assert_allclose(hi, pts.max(0), atol=3e-3)


def test_extent_numpy_and_jax_agree():
  rots = random_rotations(1, 8)
  f = jax.jit(lambda r, w: R.gripper_extent(SPEC, r, w, xp=jnp))
  for rot, w in zip(rots, np.linspace(0.0, 0.1, 8)):
    lo, hi = R.gripper_extent(SPEC, rot, w)
    lo_j, hi_j = f(jnp.asarray(rot, jnp.float32), jnp.float32(w))
    np.testing.assert_allclose(lo_j, lo, atol=2e-6)
    np.testing.assert_allclose(hi_j, hi, atol=2e-6)


def test_grasp_keyframes_hand_computed():
  """Approach +y into the shelf, closing along x: the fingertips lead, so the entry point has the pad tips
  ``front_clearance`` in front of the shelf; lift along +z; retract to ``retract_distance`` in front."""
  rot = R.grasp_rotation((0.0, 1.0, 0.0), (1.0, 0.0, 0.0))
  pos = np.array([0.05, 0.2, 0.1])
  k = R.grasp_keyframes(pos, rot, 0.05, SHELF, SPEC, SKILL)
  np.testing.assert_allclose(k.pre, [0.05, 0.2 - SKILL.pregrasp_distance, 0.1])
  y_entry = SHELF.interior_lower[1] - SKILL.front_clearance - SPEC.tip_z  # the pad tips are the tool's front
  np.testing.assert_allclose(k.entry, [0.05, y_entry, 0.1], atol=1e-12)
  np.testing.assert_allclose(k.lifted, [0.05, 0.2, 0.1 + SKILL.lift_height])
  np.testing.assert_allclose(k.retracted, [0.05, SHELF.interior_lower[1] - SKILL.retract_distance,
                                           0.1 + SKILL.lift_height])
  assert float(k.w_open) == pytest.approx(0.05 + SKILL.open_margin)
  assert float(R.grasp_keyframes(pos, rot, 0.084, SHELF, SPEC, SKILL).w_open) == SPEC.max_width  # clipped
  # a pre-grasp pose already in front of the shelf needs no entry move
  k2 = R.grasp_keyframes(np.array([0.0, -0.2, 0.1]), rot, 0.05, SHELF, SPEC, SKILL)
  np.testing.assert_allclose(k2.entry, k2.pre)


def test_grasp_keyframes_numpy_and_jax_agree():
  rng = np.random.default_rng(3)
  f = jax.jit(lambda p, r, w: R.grasp_keyframes(p, r, w, SHELF, SPEC, SKILL, xp=jnp))
  for rot in random_rotations(4, 6):
    pos, w = rng.uniform([-0.3, 0.05, 0.03], [0.3, 0.38, 0.2]), rng.uniform(0, SPEC.max_width)
    k = R.grasp_keyframes(pos, rot, w, SHELF, SPEC, SKILL)
    kj = f(jnp.asarray(pos, jnp.float32), jnp.asarray(rot, jnp.float32), jnp.float32(w))
    for name in ("entry", "pre", "grasp", "lifted", "retracted", "w_open", "w_final"):
      np.testing.assert_allclose(getattr(kj, name), getattr(k, name), atol=3e-6, err_msg=name)


@pytest.mark.parametrize("approach", ["above", "front"])
def test_push_waypoints_hand_computed(approach):
  skill = R.SkillConfig(push_approach=approach)
  wp = R.push_waypoints((0.1, 0.1), (0.2, 0.3), 0.06, SHELF, SPEC, skill)
  tip = np.array([0.0, SPEC.tip_z, 0.0])  # push rotation: the fingertips point +y
  np.testing.assert_allclose(R.push_rotation() @ np.array([0, 0, SPEC.tip_z]), tip, atol=1e-12)
  s, e = np.array([0.1, 0.1, 0.06]) - tip, np.array([0.2, 0.3, 0.06]) - tip
  _, emax = R.gripper_extent(SPEC, R.push_rotation(), 0.0)
  y_out = SHELF.interior_lower[1] - skill.front_clearance - emax[1]
  z_up = max(SHELF.interior_upper[2] - skill.ceiling_clearance - emax[2], s[2])
  if approach == "above":
    ref = [[s[0], y_out, z_up], [s[0], s[1], z_up], s, e, [e[0], e[1], z_up], [e[0], y_out, z_up]]
  else:
    ref = [[s[0], y_out, s[2]], s, e, s, [s[0], y_out, s[2]]]
  np.testing.assert_allclose(wp, ref, atol=1e-12)
  assert len(R.push_segment_speeds(skill)) == len(wp) - 1
  wj = jax.jit(lambda a, b, h: R.push_waypoints(a, b, h, SHELF, SPEC, skill, xp=jnp))(
      jnp.array([0.1, 0.1]), jnp.array([0.2, 0.3]), jnp.float32(0.06))
  np.testing.assert_allclose(wj, wp, atol=2e-6)


def test_bad_specs_raise():
  with pytest.raises(ValueError, match="GripperSpec.max_width"):
    R.GripperSpec(max_width=0.0)
  with pytest.raises(ValueError, match="GripperSpec.pad_size"):
    R.GripperSpec(pad_size=(0.01, 0.0, 0.03))
  with pytest.raises(ValueError, match="SkillConfig.hold_time"):
    R.SkillConfig(hold_time=-1.0)
  with pytest.raises(ValueError, match="spec must be a GripperSpec"):
    R.rasterize_gripper(None, np.zeros((1, 3)), np.eye(3)[None], 0.0, spec="2f85")
  with pytest.raises(ValueError, match="parallel"):
    R.grasp_rotation((0, 1, 0), (0, 2, 0))
