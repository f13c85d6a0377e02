"""Contact grasps ↔ gripper poses: hand-computed poses, round trips on random inputs, the robot's validated
`GraspPose` constructor, conversions from a `GraspBuffer`, and one executed grasp (C MuJoCo) built from contacts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax import robot as RB
from msmem_jax import evidential
from msmem_jax.grasp import representation as R
from msmem_jax.grasp.fusion import GraspBuffer
from msmem_jax.sim import mjcf
from msmem_jax.sim import physics as P
from msmem_jax.sim import skills as S
from msmem_jax.sim.library import default_library
from msmem_jax.sim.types import Scene

SPEC = RB.GripperSpec()


def random_unit(rng, shape):
  v = rng.normal(size=shape + (3,))
  return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_hand_computed_pose():
  c = np.array([0.1, 0.2, 0.05])
  pose = R.contact_to_pose(c, (1.0, 0, 0), (0, 1.0, 0), 0.04)
  np.testing.assert_allclose(pose.pos, [0.12, 0.2, 0.05], atol=1e-7)
  # columns b = x, a × b = y × x = −z, a = y
  np.testing.assert_allclose(pose.rot, [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-7)
  assert float(pose.width) == pytest.approx(0.04) and not bool(pose.clipped)
  # contact depth d moves the origin along a
  pose_d = R.contact_to_pose(c, (1.0, 0, 0), (0, 1.0, 0), 0.04, depth=0.01)
  np.testing.assert_allclose(pose_d.pos, [0.12, 0.21, 0.05], atol=1e-7)
  # a tilted case by hand: b = (0, 0, 1) (vertical closing), a = (1, 1, 0)/√2, w = 0.06, d = 0.02
  s = 1 / np.sqrt(2)
  pose2 = R.contact_to_pose((0.0, 0.1, 0.02), (0, 0, 2.0), (1.0, 1.0, 0), 0.06, depth=0.02)
  np.testing.assert_allclose(pose2.pos, [0.02 * s, 0.1 + 0.02 * s, 0.05], atol=1e-7)
  np.testing.assert_allclose(pose2.rot[:, 1], np.cross([s, s, 0], [0, 0, 1]), atol=1e-7)  # a × b
  # the same rotation as the simulator's grasp frame
  np.testing.assert_allclose(pose2.rot, RB.grasp_rotation((s, s, 0), (0, 0, 1)), atol=1e-6)


def test_gram_schmidt_keeps_baseline_and_clips_width():
  b, a = R.orthonormalize((2.0, 0, 0), (0.5, 1.0, 0))
  np.testing.assert_allclose(b, [1, 0, 0], atol=1e-7)  # the baseline is primary: unchanged
  np.testing.assert_allclose(a, [0, 1, 0], atol=1e-7)
  pose = R.contact_to_pose((0, 0, 0), (1.0, 0, 0), (0.3, 0, 1.0), 0.1)
  assert bool(pose.clipped) and float(pose.width) == pytest.approx(SPEC.max_width)
  np.testing.assert_allclose(pose.pos, [0.5 * SPEC.max_width, 0, 0], atol=1e-7)
  neg = R.contact_to_pose((0, 0, 0), (1.0, 0, 0), (0, 0, 1.0), -0.01)
  assert bool(neg.clipped) and float(neg.width) == 0.0
  # an approach parallel to the baseline falls back to a unit vector ⟂ b
  b, a = R.orthonormalize((0, 1.0, 0), (0, -3.0, 0))
  assert np.isfinite(np.asarray(a)).all()
  assert abs(float(jnp.linalg.norm(a)) - 1) < 1e-6 and abs(float(a @ b)) < 1e-6


def test_round_trip_random_batched():
  rng = np.random.default_rng(0)
  shape = (4, 7)
  c = rng.uniform(-0.3, 0.3, shape + (3,))
  b_raw, a_raw = random_unit(rng, shape) * 1.7, random_unit(rng, shape)
  w = rng.uniform(0.0, SPEC.max_width, shape)
  d = rng.uniform(-0.01, 0.02, shape)
  g = R.ContactGrasp.create(c, b_raw, a_raw, w, affordance=rng.uniform(0, 1, shape))
  pose = g.to_pose(depth=d)
  assert pose.pos.shape == shape + (3,) and pose.rot.shape == shape + (3, 3) and not pose.clipped.any()
  rot = np.asarray(pose.rot, np.float64)
  np.testing.assert_allclose(np.einsum("...ji,...jk->...ik", rot, rot), np.broadcast_to(np.eye(3), rot.shape),
                             atol=1e-5)
  np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-5)
  # b is the normalised input baseline; a is the input approach minus its b component, normalised
  bn = b_raw / np.linalg.norm(b_raw, axis=-1, keepdims=True)
  an = a_raw - np.sum(a_raw * bn, -1, keepdims=True) * bn
  an /= np.linalg.norm(an, axis=-1, keepdims=True)
  np.testing.assert_allclose(rot[..., :, 0], bn, atol=1e-6)
  np.testing.assert_allclose(rot[..., :, 2], an, atol=1e-6)
  # t = c + w/2 b + d a (numpy), and back
  np.testing.assert_allclose(pose.pos, c + 0.5 * w[..., None] * bn + d[..., None] * an, atol=1e-6)
  back = R.pose_to_contact(pose.pos, pose.rot, pose.width, depth=d)
  np.testing.assert_allclose(back.contact, c, atol=1e-6)
  np.testing.assert_allclose(back.second_contact, c + w[..., None] * bn, atol=1e-6)
  np.testing.assert_allclose(back.baseline, g.baseline, atol=1e-6)
  np.testing.assert_allclose(back.approach, g.approach, atol=1e-6)
  # pose → contact → pose
  again = back.to_pose(depth=d)
  np.testing.assert_allclose(again.pos, pose.pos, atol=1e-6)
  np.testing.assert_allclose(again.rot, pose.rot, atol=1e-6)
  # jit + vmap
  f = jax.jit(jax.vmap(lambda c, b, a, w: R.contact_to_pose(c, b, a, w).pos))
  np.testing.assert_allclose(f(c[0], b_raw[0], a_raw[0], w[0]), R.contact_to_pose(c[0], b_raw[0], a_raw[0], w[0]).pos,
                             atol=1e-6)


def test_pose_from_contacts_equals_the_validated_constructor():
  rng = np.random.default_rng(1)
  c = rng.uniform(-0.2, 0.2, (5, 3))
  b, a = random_unit(rng, (5,)), random_unit(rng, (5,))
  w = rng.uniform(0.01, 0.08, 5)
  g = R.ContactGrasp.create(c, b, a, w)
  pose = g.to_pose(depth=0.005)
  # the robot's validated constructor from the same frame gives the same pose
  ref = RB.GraspPose.create(np.asarray(pose.pos), np.asarray(pose.approach), np.asarray(pose.baseline), np.asarray(w))
  for f in ("pos", "rot", "width"):
    np.testing.assert_allclose(getattr(pose, f), getattr(ref, f), atol=1e-6)
  assert not np.asarray(ref.clipped).any()
  back = R.pose_to_contact(ref.pos, ref.rot, ref.width, depth=0.005)
  np.testing.assert_allclose(back.contact, c, atol=1e-6)


def test_grasp_buffer_conversion_uses_projected_approach():
  rng = np.random.default_rng(2)
  n = 6
  mu_b = random_unit(rng, (n,))
  mu_ahat = random_unit(rng, (n,))
  buf = GraspBuffer.empty(n).replace(contact=jnp.asarray(rng.uniform(-0.2, 0.2, (n, 3)), jnp.float32),
                                     width=jnp.asarray(rng.uniform(0.02, 0.08, n), jnp.float32),
                                     mu_b=jnp.asarray(mu_b, jnp.float32), mu_ahat=jnp.asarray(mu_ahat, jnp.float32),
                                     kappa_ahat=jnp.full((n,), 10.0), alpha=jnp.full((n,), 4.0),
                                     valid=jnp.ones((n,), bool))
  g = R.buffer_to_contact(buf)
  mu_a, _ = evidential.project_approach(jnp.asarray(mu_ahat), 10.0, jnp.asarray(mu_b))
  np.testing.assert_allclose(g.approach, mu_a, atol=1e-5)
  np.testing.assert_allclose(g.affordance, 4.0 / 5.0, atol=1e-6)
  pose = R.buffer_to_pose(buf)
  np.testing.assert_allclose(pose.pos, buf.contact + 0.5 * buf.width[:, None] * buf.mu_b, atol=1e-6)
  np.testing.assert_allclose(pose.rot[:, :, 2], mu_a, atol=1e-5)
  # contact grasps → buffer → contact grasps
  buf2 = R.contact_to_buffer(g, alpha=3.0, beta=2.0, kappa_b=5.0, kappa_a=7.0)
  g2 = R.buffer_to_contact(buf2)
  np.testing.assert_allclose(g2.approach, g.approach, atol=1e-5)
  np.testing.assert_allclose(g2.contact, g.contact, atol=1e-7)
  np.testing.assert_allclose(buf2.affordance, 0.6, atol=1e-6)
  np.testing.assert_allclose(buf2.approach()[1], 7.0, atol=1e-4)  # a ⟂ b: the projection keeps κ


def test_validation():
  with pytest.raises(ValueError, match="contact"):
    R.contact_to_pose(np.zeros(2), (1.0, 0, 0), (0, 1.0, 0), 0.04)
  with pytest.raises(ValueError, match="rot"):
    R.pose_to_contact(np.zeros(3), np.eye(2), 0.04)
  with pytest.raises(ValueError, match="width"):
    R.ContactGrasp.create(np.zeros(3), (1.0, 0, 0), (0, 1.0, 0), np.nan)
  with pytest.raises(ValueError, match="spec"):
    R.contact_to_pose(np.zeros(3), (1.0, 0, 0), (0, 1.0, 0), 0.04, spec="2f85")


def test_contact_grasp_executes_in_the_simulator():
  """A grasp built from two contacts on a box's side faces lifts the box out of the shelf."""
  lib = default_library()
  box = lib.by_name("sugar_box")
  he = box.half_extents
  scene = Scene(jnp.asarray([box.class_id, 0], jnp.int32), jnp.asarray([[0.0, 0.2, he[2] + 5e-4], [0, 0, 0]],
                                                                        jnp.float32),
                jnp.asarray([[1.0, 0, 0, 0]] * 2, jnp.float32), jnp.asarray([True, False]))
  state, _ = P.settle(P.init_state(scene), 0.3)
  p = state.object_pos()[0, 0]
  # contacts on the left (−x) and right faces, 2 cm behind the front face, 2 cm above the centre
  c1 = np.array([p[0] - he[0], p[1] - he[1] + 0.02, p[2] + 0.02])
  c2 = c1 + np.array([2 * he[0], 0, 0])
  g = R.ContactGrasp.create(c1, c2 - c1, (0, 1.0, 0), np.linalg.norm(c2 - c1))
  r = S.execute_grasp(state, g.to_pose())
  assert r.success[0] and r.held[0] == 0
