"""Physics: generated MuJoCo models, settling, overflow/escape detection, C rollout, MJX vs C.

References: C MuJoCo itself (contact distances, compiled geometry and masses), the object library, and
for MJX a C MuJoCo rollout of the same model from the same state.
"""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from msmem_jax.sim import mjcf
from msmem_jax.sim import physics as P
from msmem_jax.sim.library import default_library
from msmem_jax.sim.scene import SceneConfig, sample_scene
from msmem_jax.sim.types import Scene, ShelfSpec

LIB = default_library()


def make_scene(items, capacity=4):
  """Upright objects ``(name, x, y, lift)`` resting ``lift`` above the floor."""
  cls = np.zeros(capacity, np.int32)
  pos = np.zeros((capacity, 3))
  quat = np.tile([1.0, 0, 0, 0], (capacity, 1))
  valid = np.zeros(capacity, bool)
  for i, (name, x, y, lift) in enumerate(items):
    c = LIB.by_name(name)
    cls[i], pos[i], valid[i] = c.class_id, (x, y, c.half_extents[2] + lift), True
  return Scene(jnp.asarray(cls), jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32), jnp.asarray(valid))


@pytest.fixture(scope="module")
def settled():
  scene = sample_scene(jax.random.key(11), SceneConfig())
  state = P.init_state(scene)
  with warnings.catch_warnings():
    warnings.simplefilter("error", P.PhysicsWarning)  # a problem here fails the test
    new, report = P.settle(state, 0.6)
  return scene, state, new, report


def test_model_matches_scene_and_library():
  scene = make_scene([("cracker_box", -0.2, 0.2, 0.0), ("mustard_bottle", 0.1, 0.25, 0.0),
                      ("tomato_soup_can", 0.25, 0.1, 0.0)])
  model, layout = mjcf.build_model(scene)
  d = mujoco.MjData(model)
  mujoco.mj_forward(model, d)
  assert model.nmat >= 1
  assert model.nconmax > 0 and model.njmax > 0
  assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, "max_contact_points") >= 0
  assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, "max_geom_pairs") >= 0
  assert not np.any(model.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER)  # MJX-JAX cannot collide them
  for i in range(3):
    c = LIB.classes[int(scene.class_id[i]) - 1]
    b = layout.body[i]
    assert model.body_mass[b] == pytest.approx(c.mass)
    assert model.geom_friction[layout.geom[i], 0] == pytest.approx(c.friction)
    # world geometry of the compiled geom equals the library polytope at the scene pose
    g = layout.geom[i]
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
      mid = model.geom_dataid[g]
      v = model.mesh_vert[model.mesh_vertadr[mid]:model.mesh_vertadr[mid] + model.mesh_vertnum[mid]]
    else:
      s = model.geom_size[g]
      v = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T * s
    world = d.geom_xpos[g] + v @ d.geom_xmat[g].reshape(3, 3).T
    expect = np.asarray(c.vertices, np.float64) + np.asarray(scene.pos[i], np.float64)
    np.testing.assert_allclose(np.sort(world, 0), np.sort(expect, 0), atol=1e-5)
  # the idle gripper is entirely in front of the shelf
  ggeoms = layout.gripper_geoms
  assert np.all(d.geom_xpos[ggeoms, 1] < ShelfSpec().interior_lower[1])


def test_settle_no_penetration_and_nothing_leaves(settled):
  scene, state, new, report = settled
  lo, hi = np.asarray(ShelfSpec().interior_lower), np.asarray(ShelfSpec().interior_upper)
  # independent C MuJoCo check of the settled state: contact distances and positions
  m = new.world.model
  d = mujoco.MjData(m)
  mujoco.mj_setState(m, d, new.physics[0], P.FULLPHYSICS)
  mujoco.mj_forward(m, d)
  assert d.ncon > 0
  dist = np.array([c.dist for c in d.contact[: d.ncon]])
  assert dist.min() > -0.002
  assert report.max_penetration[0] < 0.002
  assert not report.contact_overflow[0] and not report.left_shelf.any() and not report.dropped.any()
  pos = new.object_pos()[0][np.asarray(scene.valid)]
  assert np.all(pos >= lo) and np.all(pos <= hi)
  # upright objects stay upright and on the floor: centre height ≈ half height
  half = np.array([LIB.classes[int(c) - 1].half_extents[2] for c in np.asarray(scene.class_id)[np.asarray(scene.valid)]])
  np.testing.assert_allclose(pos[:, 2], lo[2] + half, atol=2e-3)
  # every contact is between candidate pairs, and the settled scene is at rest
  pairs = {tuple(p) for p in new.world.pairs.tolist()}
  for c in d.contact[: d.ncon]:
    assert (min(c.geom1, c.geom2), max(c.geom1, c.geom2)) in pairs
  assert np.abs(new.qvel).max() == 0.0  # settle zeroes velocities
  rest, rep2 = P.rollout(new, 50)
  assert np.nanmax(np.abs(rest.object_pos() - new.object_pos())) < 1e-3


def test_contact_overflow_is_reported():
  scene = make_scene([("cracker_box", -0.2, 0.2, 0.0), ("sugar_box", 0.0, 0.2, 0.0), ("gelatin_box", 0.2, 0.2, 0.0)])
  cfg = mjcf.ModelConfig(contacts_per_object=1, contact_slack=0)
  state = P.init_state(scene, config=cfg)
  assert state.world.model.nconmax < 12  # three boxes on a floor need ≥ 12 contacts
  with pytest.warns(P.PhysicsWarning, match="contact buffer full"):
    _, report = P.settle(state, 0.2)
  assert report.contact_overflow.all()


def test_object_leaving_the_shelf_is_reported():
  scene = make_scene([("sugar_box", 0.0, 0.2, 0.0), ("tomato_soup_can", 0.0, -0.1, 0.0)])  # can floats in front
  state = P.init_state(scene)
  with pytest.warns(P.PhysicsWarning) as record:
    fallen, report = P.settle(state, 0.4)
  messages = " ".join(str(r.message) for r in record)
  assert "objects [1] left the shelf" in messages and "objects [1] dropped" in messages
  np.testing.assert_array_equal(report.left_shelf[0], [False, True, False, False])
  assert report.dropped[0, 1] and not report.dropped[0, 0]
  cleaned = P.remove_fallen(fallen)
  np.testing.assert_array_equal(cleaned.valid[0], [True, False, False, False])


def test_scene_from_data_and_batched_rollout(settled):
  scene, _, new, _ = settled
  m = new.world.model
  d = mujoco.MjData(m)
  mujoco.mj_setState(m, d, new.physics[0], P.FULLPHYSICS)
  back = P.scene_from_data(m, d, scene)
  np.testing.assert_allclose(np.asarray(back.pos), np.asarray(jax.tree.map(lambda x: x[0], new.scene()).pos), atol=1e-6)
  np.testing.assert_array_equal(np.asarray(back.valid), np.asarray(scene.valid))
  # a batch of 3 worlds: identical starts give identical results, independent of the thread count
  batch = P.SimState(new.world, np.repeat(new.physics, 3, 0), np.repeat(new.valid, 3, 0))
  kick = batch.physics.copy()
  v = new.world.layout.dof[0]
  kick[1, new.world.state_slices["qvel"].start + v] = 0.3  # push object 0 of world 1 along +x
  batch = batch.replace(physics=kick)
  one, _ = P.rollout(batch, 100, nthread=1, warn=False)
  two, _ = P.rollout(batch, 100, nthread=2, warn=False)
  np.testing.assert_array_equal(one.physics[:, 1:], two.physics[:, 1:])
  np.testing.assert_array_equal(one.physics[0], one.physics[2])
  assert not np.allclose(one.physics[0], one.physics[1])
  # the same 100 steps with mj_step reproduce world 0
  mujoco.mj_setState(m, d, batch.physics[0], P.FULLPHYSICS)
  d.mocap_pos[:], d.mocap_quat[:] = new.world.park_pose
  for _ in range(100):
    mujoco.mj_step(m, d)
  np.testing.assert_allclose(d.qpos, one.qpos[0], atol=1e-9)


def test_noslip_only_where_asked_and_solver_flags():
  """NoSlip runs on exactly the masked steps (as a model that always runs it); islands off unless sleep."""
  scene = make_scene([("sugar_box", -0.1, 0.2, 0.01), ("tomato_soup_can", 0.1, 0.2, 0.005)])
  island = int(mujoco.mjtDisableBit.mjDSBL_ISLAND)
  state = P.init_state(scene)
  m = state.world.model
  assert m.opt.noslip_iterations == 0 and m.opt.disableflags & island
  ns = state.world.noslip_model
  assert ns.opt.noslip_iterations == mjcf.ModelConfig().noslip_iterations > 0
  always = P.init_state(scene, config=mjcf.ModelConfig(noslip_always=True))
  assert always.world.model.opt.noslip_iterations == ns.opt.noslip_iterations
  assert always.world.noslip_model is always.world.model
  # a batch of 2: world 0 never, world 1 from step 7 on; MuJoCo restarts from the state vector there
  batch = P.SimState(state.world, np.repeat(state.physics, 2, 0), np.repeat(state.valid, 2, 0))
  mask = np.zeros((2, 20), bool)
  mask[1, 7:] = True
  out, _ = P.rollout(batch, 20, noslip=mask, warn=False)
  head, _ = P.rollout(batch, 7, warn=False)
  plain, _ = P.rollout(head.select(0), 13, warn=False)
  held, _ = P.rollout(P.SimState(always.world, head.physics[1:], head.valid[1:]), 13, warn=False)
  np.testing.assert_array_equal(out.physics[0], plain.physics[0])
  np.testing.assert_array_equal(out.physics[1], held.physics[0])
  assert not np.array_equal(out.physics[0], out.physics[1])  # NoSlip changed something
  _, _, rec = P.rollout(batch, 20, noslip=mask, record_every=5, warn=False)
  assert rec.shape[1] == 4  # a NoSlip switch inside a record chunk adds no record
  with pytest.raises(ValueError, match="noslip"):
    P.rollout(batch, 20, noslip=np.zeros((3, 20), bool))
  assert mjcf.build_model(scene, config=mjcf.ModelConfig(islands=True))[0].opt.disableflags & island == 0
  sleepy = mjcf.build_model(scene, config=mjcf.ModelConfig(sleep=True))[0].opt
  assert sleepy.enableflags & int(mujoco.mjtEnableBit.mjENBL_SLEEP) and not sleepy.disableflags & island


def _servo_response(spec: mjcf.GripperDrive, timestep: float, steps: int = 400) -> np.ndarray:
  """|q| per step of one finger slide (mass + armature, slide damping, the grip's position servo through
  gear ``GRIP_GEAR``) released 1 cm off target under the default model's options (stops on divergence)."""
  xml = f"""<mujoco><option timestep="{timestep}" integrator="Euler" gravity="0 0 0"><flag eulerdamp="disable"/>
    </option><worldbody><body><joint name="q" type="slide" axis="1 0 0" damping="{spec.slide_damping}"
    armature="{spec.finger_armature}"/><geom type="box" size=".01 .01 .01" mass="{spec.finger_mass}"
    contype="0" conaffinity="0"/></body></worldbody><actuator><position joint="q" gear="{mjcf.GRIP_GEAR}"
    kp="{spec.grip_kp}"/></actuator></mujoco>"""
  m = mujoco.MjModel.from_xml_string(xml)
  d = mujoco.MjData(m)
  d.qpos[0] = 0.01
  out = []
  for _ in range(steps):
    mujoco.mj_step(m, d)
    out.append(abs(d.qpos[0]))
    if out[-1] > 1.0:  # diverged (MuJoCo would soon reset the state)
      break
  return np.asarray(out)


def test_default_integrator_and_finger_servo_stability_bound():
  """The default model steps semi-implicit Euler with explicit damping; `GripperDrive.explicit_stability`
  is C MuJoCo's stability boundary of the finger servo (decays below 4, grows above), and the check
  refuses unstable gains."""
  cfg = mjcf.ModelConfig()
  m = mjcf.build_model(make_scene([("sugar_box", 0.0, 0.2, 0.0)]), config=cfg)[0]
  assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
  assert m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
  assert np.count_nonzero(m.dof_damping) == 2  # only the finger slides are damped
  np.testing.assert_allclose(m.dof_damping[m.dof_damping > 0], cfg.drive.slide_damping)
  spec, h = cfg.drive, cfg.timestep
  assert spec.explicit_stability(h) <= mjcf.EULER_STABILITY_LIMIT
  assert _servo_response(spec, h)[-1] < 1e-6  # the default servo settles
  # scale kp so that 2a + b sits just below / above 4: C MuJoCo decays / diverges accordingly
  m_f = spec.finger_mass + spec.finger_armature
  two_a = 2 * h * spec.slide_damping / m_f
  for target, grows in ((3.9, False), (4.1, True)):
    kp = (target - two_a) * m_f / (h ** 2 * mjcf.GRIP_GEAR ** 2)
    s = dataclasses.replace(spec, grip_kp=kp)
    assert s.explicit_stability(h) == pytest.approx(target)
    q = _servo_response(s, h)
    assert (q.max() > 0.02) == grows and (q[-1] < 1e-6) != grows, (target, q.max(), q[-1])
  with pytest.raises(ValueError, match="explicit_stability"):
    mjcf.ModelConfig(timestep=0.008)
  mjcf.ModelConfig(timestep=0.008, integrator="implicitfast")  # implicit damping: no bound checked
  mjcf.ModelConfig(timestep=0.008, gripper=None)


@pytest.mark.parametrize("name", ["sugar_box", "tomato_soup_can"])
def test_sliding_friction_matches_coulomb(name):
  """A resting object launched at v slides v² / (2 μ g) (μ = max of the two geoms' frictions)."""
  state, _ = P.settle(P.init_state(make_scene([(name, 0.0, 0.2, 0.0)]), config=mjcf.ModelConfig(gripper=None)), 0.3)
  v0 = 0.2
  ph = state.physics.copy()
  ph[0, state.world.state_slices["qvel"].start + state.world.layout.dof[0] + 1] = v0
  new, _ = P.rollout(state.replace(physics=ph), 150)
  mu = max(LIB.by_name(name).friction, 0.5)
  slide = new.object_pos()[0, 0, 1] - state.object_pos()[0, 0, 1]
  assert slide == pytest.approx(v0 ** 2 / (2 * mu * 9.81), rel=0.15)
  assert abs(new.object_pos()[0, 0, 2] - state.object_pos()[0, 0, 2]) < 1e-3  # no hop or tilt


def test_removed_objects_are_parked():
  scene = make_scene([("sugar_box", 0.0, 0.2, 0.0), ("gelatin_box", 0.2, 0.2, 0.0)])
  scene = scene.replace(valid=scene.valid.at[1].set(False))
  state = P.init_state(scene)
  new, report = P.settle(state, 0.2)
  pos = new.object_pos()[0]
  assert pos[1, 2] < -1.0  # far below the shelf
  assert not report.left_shelf.any()  # removed objects are not reported
  np.testing.assert_array_equal(np.asarray(new.scene().valid)[0], [True, False, False, False])


def test_bad_arguments():
  scene = make_scene([("sugar_box", 0.0, 0.2, 0.0)])
  state = P.init_state(scene)
  with pytest.raises(ValueError, match="impl"):
    P.mjx_model(state.world, impl="cuda")
  if not P.warp_available():
    with pytest.raises(ValueError, match="warp"):
      P.mjx_model(state.world, impl="warp")
  with pytest.raises(ValueError, match="impl"):
    P.mjx_rollout(state, 1, impl="mjwarp")
  other = make_scene([("chips_can", 0.0, 0.2, 0.0)])
  with pytest.raises(ValueError, match="class_id"):
    P.state_from_scene(state.world, other)
  with pytest.raises(ValueError, match="nstep"):
    P.rollout(state, -1)
  with pytest.raises(ValueError, match="timestep"):
    mjcf.ModelConfig(timestep=0.0)


def test_mjx_compat_reads_the_contact_buffer_layout():
  """`mjx_compat` (the one reader of MJX internals): the condim layout covers MJX-JAX's contact buffer slot
  for slot, the per-group slot counts are MuJoCo's ``max_contact_points`` caps, and the JAX backend has no
  warp contact count."""
  from mujoco import mjx
  from msmem_jax.sim import mjx_compat

  scene = make_scene([("sugar_box", -0.1, 0.2, 0.01), ("tomato_soup_can", 0.1, 0.2, 0.005)], capacity=2)
  state = P.init_state(scene, config=mjcf.ModelConfig(gripper=None, noslip_iterations=0))
  mx = P.mjx_model(state.world, impl="jax")
  dims = mjx_compat.contact_condims(mx)
  d = mjx.put_data(P.mjx_host_model(state.world), mujoco.MjData(P.mjx_host_model(state.world)), impl="jax")
  contacts = mjx_compat.jax_contacts(d)
  assert dims is not None and dims.shape == contacts.dist.shape and len(dims) > 0
  assert set(np.unique(dims)) <= {1, 3, 4, 6}
  cap = state.world.caps.max_contact_points
  assert cap > 0
  for c in np.unique(dims):  # one capped group per condim the model's geoms use
    assert 0 < np.sum(dims == c) <= cap
  assert mjx_compat.warp_contact_count(d) is None


@pytest.mark.slow
@pytest.mark.parametrize("impl", ["jax", pytest.param("warp", marks=pytest.mark.skipif(
    not P.warp_available(), reason="impl='warp' needs warp-lang (mujoco-mjx[warp])"))])
def test_mjx_matches_c_mujoco(impl):
  """MJX (float32; MJX-JAX, and MJX-Warp when warp-lang is installed) and C MuJoCo agree on a short
  rollout of two differing worlds of a small falling scene (≤ 1 mm); contacts are counted."""
  scene = make_scene([("sugar_box", -0.1, 0.2, 0.01), ("tomato_soup_can", 0.1, 0.2, 0.005),
                      ("gelatin_box", 0.0, 0.3, 0.02)], capacity=3)
  cfg = mjcf.ModelConfig(gripper=None, noslip_iterations=0)
  state = P.init_state(scene, config=cfg)
  state = P.SimState(state.world, np.repeat(state.physics, 2, 0), np.repeat(state.valid, 2, 0))
  ph = state.physics.copy()
  ph[1, state.world.state_slices["qvel"].start + state.world.layout.dof[1] + 1] = 0.2  # slide the can in y
  state = state.replace(physics=ph)
  nstep = 40
  new, report, mreport = P.mjx_rollout(state, nstep, impl=impl)
  ref, _ = P.rollout(state, nstep)
  moved = np.nanmax(np.abs(ref.object_pos() - state.object_pos()))
  assert moved > 5e-3  # the objects really fall / slide
  assert np.nanmax(np.abs(ref.object_pos()[1] - ref.object_pos()[0])) > 1e-3  # the worlds differ
  np.testing.assert_allclose(new.object_pos(), ref.object_pos(), atol=1e-3)
  assert not mreport.contact_overflow.any() and not mreport.pair_overflow.any()
  if impl == "jax":  # MJX-Warp has no per-group contact slots to count
    assert mreport.peak_active.max() > 0  # contacts happened and were counted
  assert report.max_penetration.max() < 0.002


def test_midphase_proxy_changes_nothing_but_the_pair_filter():
  """`ModelConfig.midphase_proxy` adds one massless, non-colliding, ray-invisible geom per object: a dense
  sampled scene (with pushes of contact-rich neighbours: a falling start) steps bit-identically with and
  without it, masses and inertias are unchanged, and `mj_ray` from inside an object never reports it."""
  scene = sample_scene(jax.random.key(3), SceneConfig(capacity=24, fill_range=(0.30, 0.40)))
  with_proxy = P.init_state(scene, config=mjcf.ModelConfig(gripper=None))
  without = P.init_state(scene, config=mjcf.ModelConfig(gripper=None, midphase_proxy=False))
  m1, m0 = with_proxy.world.model, without.world.model
  n_obj = int(np.sum(np.asarray(scene.valid)))
  assert m1.ngeom == m0.ngeom + n_obj and m1.nq == m0.nq
  np.testing.assert_array_equal(m1.body_mass, m0.body_mass)
  np.testing.assert_array_equal(m1.body_inertia, m0.body_inertia)
  proxies = [g for g in range(m1.ngeom) if m1.geom(g).name.endswith("_midphase")]
  assert len(proxies) == n_obj
  assert all(m1.geom_contype[g] == 0 and m1.geom_conaffinity[g] == 0 for g in proxies)
  a, _ = P.rollout(with_proxy, 150, check=False)  # settling from the sampled poses: many contacts
  b, _ = P.rollout(without, 150, check=False)
  np.testing.assert_array_equal(a.physics, b.physics)
  d = mujoco.MjData(m1)
  mujoco.mj_setState(m1, d, a.physics[0], P.FULLPHYSICS)
  mujoco.mj_forward(m1, d)
  geomid = np.zeros(1, np.int32)
  for g in proxies:  # a ray from the proxy's centre (inside its object) exits through the object
    mujoco.mj_ray(m1, d, d.geom_xpos[g], np.array([0.0, 0.0, 1.0]), None, 1, -1, geomid)
    assert geomid[0] not in proxies


def test_auto_impl_takes_warp_only_on_a_gpu_with_warp_lang(monkeypatch):
  """``impl="auto"`` (the `mjx_rollout` default) is MJX-Warp on a GPU when warp-lang is importable, else
  MJX-JAX; explicit choices pass through."""
  assert P.resolve_impl("jax") == "jax" and P.resolve_impl("warp") == "warp"
  assert P.resolve_impl("auto") == "jax"  # the test process runs on the CPU
  monkeypatch.setattr(P.jax, "default_backend", lambda: "gpu")
  monkeypatch.setattr(P, "warp_available", lambda: True)
  assert P.resolve_impl("auto") == "warp"
  monkeypatch.setattr(P, "warp_available", lambda: False)
  assert P.resolve_impl("auto") == "jax"


def test_ab_sim_script_parses_options_and_runs(tmp_path, capsys):
  """`experiments/ab_sim.py`: ModelConfig key=value option sets, a one-scene run, JSON lines out."""
  import json
  import os
  import sys
  sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))
  import ab_sim
  assert ab_sim.parse_options("integrator=implicitfast, midphase_proxy=False iterations=4") == dict(
      integrator="implicitfast", midphase_proxy=False, iterations=4)
  assert ab_sim.parse_options("") == {} and ab_sim.seeds_from("2-4") == [2, 3, 4]
  with pytest.raises(ValueError, match="ModelConfig field"):
    ab_sim.parse_options("integrater=Euler")
  out = tmp_path / "ab.jsonl"
  ab_sim.main(["--a", "integrator=implicitfast", "--seeds", "3", "--rounds", "1", "--steps", "20",
               "--settle", "0.05", "--out", str(out)])
  row = json.loads(out.read_text().strip())
  assert row["seed"] == 3 and row["a_options"] == {"integrator": "implicitfast"} and row["b_options"] == {}
  assert row["a"] > 0 and row["b"] > 0 and row["ratio"] == pytest.approx(row["b"] / row["a"])
  assert row["apart_m"] < 1e-3  # 20 idle steps from the same settled state
  assert "median over 1 scenes" in capsys.readouterr().out
