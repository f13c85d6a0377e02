"""Grasp swept volumes: the path against the simulator's (`skills._grasp_path`), the closed-form swept-primitive
distances against brute-force sampling, the volume against the simulator's rasteriser on a densely sampled path,
and against the swept volume `execute_grasp` reports (C MuJoCo, measured finger widths)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax import robot as RB
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.grasp import representation as R
from msmem_jax.grasp import swept as W
from msmem_jax.sim import mjcf
from msmem_jax.sim import physics as P
from msmem_jax.sim import skills as S
from msmem_jax.sim.library import default_library
from msmem_jax.sim.types import ShelfSpec
from msmem_jax.testing.scenes import upright_scene

LIB = default_library()
GRID = GridSpec.preset("small")
SPEC = RB.GripperSpec()
SKILL = S.SkillConfig()
_swept_volume = jax.jit(W.grasp_swept_volume, static_argnames=("grid", "shelf", "spec", "skill", "conservative"))


def dedupe(points):
  out = [points[0]]
  for p in points[1:]:
    if np.linalg.norm(p - out[-1]) > 1e-7:
      out.append(p)
  return np.array(out)


def test_keyframes_match_simulator_path():
  rng = np.random.default_rng(0)
  world = type("W", (), {"config": mjcf.ModelConfig(), "shelf": ShelfSpec()})()
  n = 12
  c = rng.uniform([-0.3, 0.02, 0.03], [0.3, 0.38, 0.2], (n, 3))
  a = rng.normal(size=(n, 3))
  a[::2, 1] = np.abs(a[::2, 1])  # the others from any side (the wrist or forearm may set the entry point)
  a[0] = (0, -1.0, 0)  # pre-grasp already in front of the shelf: the entry move vanishes
  pose = R.contact_to_pose(c, rng.normal(size=(n, 3)), a, rng.uniform(0.0, SPEC.max_width, n))
  k = W.grasp_keyframes_batch(pose.pos, pose.rot, pose.width)
  for i in range(n):
    path, _ = S._grasp_path(world, SKILL, np.asarray(pose.pos[i], np.float64), np.asarray(pose.rot[i], np.float64),
                            float(pose.width[i]))
    ours = dedupe(np.stack([np.asarray(getattr(k, f)[i]) for f in ("entry", "pre", "grasp", "lifted", "retracted")]))
    np.testing.assert_allclose(ours, dedupe(np.stack(path.pos)), atol=2e-6)
    assert float(k.w_open[i]) == pytest.approx(max(path.width), abs=1e-6)


def box_dist_ref(x, c, rb, h, delta, n=4001):
  ts = np.linspace(0.0, 1.0, n)
  y = (x[:, None, :] - c - ts[None, :, None] * delta) @ rb
  e = np.maximum(np.abs(y) - h, 0.0)
  return np.sum(e * e, -1).min(1)


def capsule_dist_ref(x, p0, p1, delta, n=2001):
  """Min over finely sampled axis points s of the exact distance to the segment they sweep along delta."""
  s = np.linspace(0.0, 1.0, n)
  a = p0 + s[:, None] * (p1 - p0)  # (n, 3)
  w = x[:, None, :] - a[None]  # (Q, n, 3)
  t = np.clip(w @ delta / max(delta @ delta, 1e-18), 0.0, 1.0)
  r = w - t[..., None] * delta
  return (r * r).sum(-1).min(1)


def test_swept_primitive_distances_against_sampling():
  rng = np.random.default_rng(1)
  for trial in range(6):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    h = rng.uniform(0.005, 0.06, 3)
    c = rng.uniform(-0.05, 0.05, 3)
    delta = rng.normal(size=3) * 0.08 if trial else np.zeros(3)  # also a static box
    if trial == 5:
      delta = q[:, 0] * 0.05  # along a box axis (parallel faces)
    x = c + rng.uniform(-0.15, 0.15, (300, 3))
    got = np.asarray(W._box_sweep_dist2(tuple(jnp.asarray(x[:, k]) for k in range(3)), jnp.asarray(c),
                                        jnp.asarray(q), jnp.asarray(h), jnp.asarray(delta)))
    ref = box_dist_ref(x, c, q, h, delta)
    # the sampled reference is an upper bound, within (step · |delta|)² of the exact minimum
    assert np.all(got <= ref + 1e-7)
    np.testing.assert_allclose(np.sqrt(got), np.sqrt(ref), atol=2e-4)
    p0, p1 = rng.uniform(-0.05, 0.05, (2, 3))
    got_c = np.asarray(W._capsule_sweep_dist2(tuple(jnp.asarray(x[:, k]) for k in range(3)), jnp.asarray(p0),
                                              jnp.asarray(p1), jnp.asarray(delta)))
    np.testing.assert_allclose(np.sqrt(got_c), np.sqrt(capsule_dist_ref(x, p0, p1, delta)), atol=3e-4)


def dense_path(k, i, step=0.002):
  """Poses and widths along the keyframes, ≤ ``step`` apart (numpy), for the simulator's rasteriser."""
  g = lambda f: np.asarray(getattr(k, f)[i], np.float64)  # noqa: E731
  wo, wf = float(k.w_open[i]), float(k.w_final[i])
  legs = [(g("entry"), g("entry"), 0.0, wo), (g("entry"), g("pre"), wo, wo), (g("pre"), g("grasp"), wo, wo),
          (g("grasp"), g("grasp"), wo, wf), (g("grasp"), g("lifted"), wf, wf), (g("lifted"), g("retracted"), wf, wf)]
  pos, wid = [], []
  for a, b, w0, w1 in legs:
    n = max(2, int(np.ceil(max(np.linalg.norm(b - a), abs(w1 - w0)) / step)) + 1)
    u = np.linspace(0, 1, n)
    pos.append(a + u[:, None] * (b - a))
    wid.append(w0 + u * (w1 - w0))
  return np.concatenate(pos), np.concatenate(wid)


# the conservative volume (what collision checks use) in the default run; the exact one (~25 s of CPU) is slow
@pytest.mark.parametrize("conservative", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_volume_matches_rasterised_dense_path(conservative):
  rng = np.random.default_rng(2)
  c = np.array([[0.0, 0.2, 0.06], [-0.25, 0.3, 0.1]])
  a = np.array([[0.0, 1.0, 0.0], [0.4, 1.0, -0.5]])
  b = np.array([[1.0, 0, 0], rng.normal(size=3)])
  pose = R.contact_to_pose(c, b, a, np.array([0.05, 0.03]))
  vol = np.asarray(_swept_volume(GRID, pose.pos, pose.rot, pose.width, conservative=conservative))
  k = W.grasp_keyframes_batch(pose.pos, pose.rot, pose.width)
  for i in range(2):
    pos, wid = dense_path(k, i)
    ref = RB.rasterize_gripper(GRID, pos, np.repeat(np.asarray(pose.rot[i])[None], len(pos), 0), wid, SPEC,
                              conservative=conservative)
    assert ref.sum() > 1000
    assert (vol[i] & ref).sum() == ref.sum()  # exact sweeps contain the sampled ones
    assert vol[i].sum() <= 1.01 * ref.sum()  # … and the samples miss little


place = upright_scene


def test_volume_matches_executed_grasps():
  state, _ = P.settle(P.init_state(place([("sugar_box", 0.0, 0.22), ("tomato_soup_can", 0.2, 0.25),
                                          ("cracker_box", -0.2, 0.3)])), 0.3)
  p = state.object_pos()[0]
  he = LIB.by_name("sugar_box").half_extents
  # sugar box from the front; the can with a downward-tilted approach; the cracker box from front-left
  cs = np.array([[p[0, 0] - he[0], p[0, 1] - he[1] + 0.02, p[0, 2] + 0.02], [p[1, 0] - 0.033, p[1, 1], p[1, 2] + 0.02],
                 [p[2, 0] - 0.03, p[2, 1] - 0.079 + 0.025, p[2, 2] + 0.03]])
  grasps = R.ContactGrasp.create(cs, np.array([1.0, 0, 0]), np.array([[0, 1.0, 0], [0, 1.0, -0.4], [0.3, 1.0, 0]]),
                                 np.array([2 * he[0], 0.066, 0.06]))
  pose = grasps.to_pose()
  r = S.execute_grasp(state, pose, grid=GRID)
  assert r.success.all()
  sim = r.swept
  ours = np.asarray(_swept_volume(GRID, pose.pos, pose.rot, pose.width))
  coverage = (ours & sim).sum((1, 2, 3)) / sim.sum((1, 2, 3))
  ratio = ours.sum((1, 2, 3)) / sim.sum((1, 2, 3))
  assert np.all(coverage >= 0.99), coverage
  assert np.all(ratio <= 1.03), ratio
  # with the finger opening the simulator measured once it closed, the agreement is (nearly) exact
  widths = S._finger_width(state.world, r.trajectory)
  closed = widths[:, widths.shape[1] // 2:].min(1)
  ours_m = np.asarray(_swept_volume(GRID, pose.pos, pose.rot, pose.width, final_width=closed))
  coverage_m = (ours_m & sim).sum((1, 2, 3)) / sim.sum((1, 2, 3))
  assert np.all(coverage_m >= 0.999), coverage_m
  assert np.all(ours_m.sum((1, 2, 3)) <= 1.03 * sim.sum((1, 2, 3)))


def test_validation_and_empty():
  with pytest.raises(ValueError, match="rot"):
    W.grasp_swept_volume(GRID, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(2))
  with pytest.raises(ValueError, match="final_width"):
    W.grasp_swept_volume(GRID, np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)), np.zeros(2), final_width=np.zeros(3))
  with pytest.raises(ValueError, match="skill"):
    W.grasp_swept_volume(GRID, np.zeros((1, 3)), np.eye(3)[None], np.zeros(1), skill="fast")
  assert W.grasp_swept_volume(GRID, np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0)).shape == (0,) + GRID.shape
