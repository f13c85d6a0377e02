"""The simulator's MuJoCo model: shelf compartment, objects and the kinematic 2F-85-like gripper, all from specs.

Models are built with MuJoCo's model-editing API (`mujoco.MjSpec`, `scene_spec`) and compiled from it
(`build_model`): the shelf comes from `ShelfSpec`, the objects from the `ObjectLibrary`, the gripper from its
geometry (`msmem_jax.robot.GripperSpec`) and how it is driven (`GripperDrive`), the physics options and
contact capacities from `ModelConfig` and the scene. Numbers enter the spec rounded to 9 significant
digits (`_g9`), as the XML text this module wrote before MjSpec carried them, so compiled models stay bit
for bit what they were (a test compiles frozen XML of that generator). The MJCF text (`scene_mjcf`,
`shelf_mjcf`, `gripper_mjcf`) is `mujoco.MjSpec.to_xml`, whose numbers have MuJoCo's 6 significant digits:
for inspection and the shipped files, not for reloading in place of `build_model`. The shipped files
under ``assets/`` are written by::

  python -m msmem_jax.sim.mjcf --export assets

(``assets/shelf.xml``, ``assets/gripper.xml``, ``assets/objects/*.obj``), and a test checks they have
not drifted from the code.

Model layout (names are part of the contract with `physics` and `skills`):

* shelf boards: world geoms ``shelf_floor``, ``shelf_ceiling``, ``shelf_left``, ``shelf_right``,
  ``shelf_back`` (`ShelfSpec.boxes` order).
* scene slot ``i`` with ``class_id > 0``: body and free joint ``obj{i}``, geom ``obj{i}`` (a box, or a
  mesh ``mesh_<class>``). Slots with ``valid == False`` but a class keep their body (the model structure
  stays fixed when an object is removed) and are parked far from the shelf by `physics`.
* gripper: body ``gripper`` whose frame is the grasp frame (origin between the finger pads,
  z = approach ``a``, x = closing direction ``b``, y = a × b). It is driven kinematically by the mocap
  body ``gripper_target`` through a stiff weld (a free, gravity-compensated body, so its contacts carry
  friction: a bare mocap body can push but never lift an object); slide joints ``finger_left`` (moves to −x)
  and ``finger_right`` (+x), coupled by an equality so the opening is ``2 q``; one position actuator
  ``grip`` whose control is the opening width in metres. A wrist capsule is part of ``gripper``; the
  forearm proxy is a second mocap body ``forearm`` (a capsule from the wrist back towards −y, out of the
  shelf), placed by `robot.forearm_pose`.

Collision filtering: shelf × objects, objects × objects and gripper × objects collide; the gripper never
collides with the shelf (it is kinematic — shelf clearance is the planner's job, checked on the swept
volume), and the two fingers never collide with each other.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
from typing import Sequence

import mujoco
import numpy as np

from msmem_jax._validate import check_fields
from msmem_jax.robot.gripper import GripperSpec, forearm_pose, grasp_rotation
from msmem_jax.sim.library import default_library, export_meshes
from msmem_jax.sim.types import ObjectLibrary, Scene, ShelfSpec

SHELF_BOARDS = ("shelf_floor", "shelf_ceiling", "shelf_left", "shelf_right", "shelf_back")

#: Collision bitmasks (contype = conaffinity): shelf and gripper each collide with objects only.
CONTACT_BITS_SHELF = 1
CONTACT_BITS_GRIPPER = 2
CONTACT_BITS_OBJECT = CONTACT_BITS_SHELF | CONTACT_BITS_GRIPPER
MIDPHASE_PROXY_RADIUS = 0.001  # metres: the per-object midphase geom (ModelConfig.midphase_proxy)
GRIP_GEAR = 2.0  # the grip actuator drives the opening 2q of the two coupled finger slides
#: Largest ``2a + b`` (`GripperDrive.explicit_stability`) accepted under the Euler integrator; the
#: discrete finger servo diverges at 4.
EULER_STABILITY_LIMIT = 3.2
INTEGRATORS = ("Euler", "implicitfast", "implicit", "RK4")  # MuJoCo integrators `ModelConfig` accepts


# ------------------------------------------------------------------------------------ gripper
@dataclasses.dataclass(frozen=True)
class GripperDrive:
  """How the simulator drives the gripper (`msmem_jax.robot.GripperSpec` is its geometry): servo and contacts.

  Attributes:
    finger_mass: kg per finger. finger_armature: reflected drive inertia per finger slide (kg).
    grip_force: maximum actuator force (N). grip_kp: position gain on the opening (N/m).
    grip_kv: velocity gain on the opening (N·s/m), applied as joint damping of ``2 grip_kv`` on each
      finger slide (the opening is twice a slide's travel, so that is ``grip_kv`` on the opening), on top
      of ``finger_damping`` (N·s/m per slide). The default model integrates with MuJoCo's semi-implicit
      Euler with Euler damping off (`ModelConfig.integrator`), so these gains are explicit and must keep
      the discrete servo stable: `explicit_stability`.
    pad_friction: sliding friction of the pads. pad_torsion: their torsional friction (metres, ≈ μ ×
      contact patch radius), which keeps a grasped object from pivoting about the closing axis.
    drive_timeconst: time constant (s) of the weld that makes the gripper body track its mocap target
      (≥ 2 timesteps).
  """

  finger_mass: float = 0.05
  finger_armature: float = 0.05
  grip_force: float = 60.0
  grip_kp: float = 1500.0
  grip_kv: float = 10.0
  finger_damping: float = 2.0
  pad_friction: float = 1.0
  pad_torsion: float = 0.02
  drive_timeconst: float = 0.01

  def __post_init__(self):
    check_fields(self, positive=("finger_mass", "grip_force", "grip_kp", "pad_friction", "drive_timeconst"),
                 non_negative=("finger_armature", "grip_kv", "finger_damping"))

  @property
  def slide_damping(self) -> float:
    """Joint damping of each finger slide (N·s/m): the passive part plus the grip's velocity gain."""
    return self.finger_damping + 2.0 * self.grip_kv

  def explicit_stability(self, timestep: float) -> float:
    """``2a + b`` of the driven finger under explicit (semi-implicit Euler) damping and stiffness.

    With ``m`` a slide's mass plus armature, ``a = h c / m`` (damping ``c`` = `slide_damping`) and
    ``b = h² kp gear² / m``, the step ``v' = v + h a(x, v)``, ``x' = x + h v'`` is stable iff
    ``2a + b < 4``; `ModelConfig` refuses Euler models above `EULER_STABILITY_LIMIT`.
    """
    m = self.finger_mass + self.finger_armature
    return 2.0 * timestep * self.slide_damping / m + timestep ** 2 * self.grip_kp * GRIP_GEAR ** 2 / m


def mat_to_quat(rot: np.ndarray) -> np.ndarray:
  """MuJoCo (w, x, y, z) quaternion of a rotation matrix."""
  q = np.zeros(4)
  mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, np.float64).reshape(9))
  return q


# -------------------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class ModelConfig:
  """Physics options and contact capacities of generated models.

  Attributes:
    timestep: seconds per step.
    integrator: MuJoCo integrator name (``"Euler"``, ``"implicitfast"``, ``"implicit"``, ``"RK4"``). The
      default is semi-implicit Euler with MuJoCo's implicit Euler damping off: the only damped joints
      are the two finger slides, whose gains are sized to be stable explicitly
      (`GripperDrive.explicit_stability`, checked here), and a step is cheaper than under ``"implicitfast"``,
      whose implicit damping adds a factorization to the advance and slows the constraint solve
      (BENCHMARKS.md, "Shelf physics"). Free bodies carry no damping, so for the objects both integrators
      take the same step.
    solver: ``"Newton"`` or ``"CG"``.
    iterations, ls_iterations: solver / line-search iterations (MJX-JAX cost grows with them).
    cone: ``"pyramidal"`` or ``"elliptic"``. Elliptic cones need many more Newton iterations than the
      default 10 (with 10, a sliding box in C MuJoCo 4.0.1 slid 75 mm instead of the analytic 4 mm and
      diverged from MJX), so the default is pyramidal, which converges with few iterations and agrees
      between C and MJX.
    impratio: frictional-to-normal impedance ratio (elliptic cones).
    noslip_iterations: C MuJoCo NoSlip post-solver iterations while the gripper holds an object: without
      them a grasped object slowly slips out of the soft-contact grip. NoSlip costs about as much as the
      rest of the constraint solve (BENCHMARKS.md, "Shelf physics"), so by default
      (``noslip_always=False``) the compiled model runs without it and `physics.rollout` switches to
      `physics.SimWorld.noslip_model` only for the steps it is asked to (`skills.execute_grasp`: from the
      start of the finger closing to the end of the retraction). MJX has no NoSlip solver;
      `physics.mjx_model` always steps without it.
    noslip_always: compile ``noslip_iterations`` into the model, so every step (settling, pushes, the idle
      scene) runs NoSlip — the behaviour before NoSlip was limited to grasps.
    islands: MuJoCo's constraint islands (MuJoCo's default: on). Off, the Newton solver handles
      all constraints as one sparse problem, which on the dense shelf scene (27 one-body islands) is faster
      for the same equations (results differ by round-off only; BENCHMARKS.md, "Shelf physics"); MJX has no
      islands either.
    sleep: MuJoCo's sleeping (``mjENBL_SLEEP``, C only; MJX has none): bodies at rest for a few steps are
      frozen and skipped by collision, solver and integration until something awake touches them. Off by
      default: it changes what a step of an idle scene costs (a settled scene "steps" much faster, which
      says nothing about stepping physics), the physics (sleeping bodies do not creep) and C and MJX
      no longer step the same model. On a dense-scene push it cuts the wall time, with final object
      positions as close to the non-sleeping run as a 1 µm perturbation of the start. MuJoCo
      puts whole constraint islands to sleep, so ``sleep=True`` keeps islands on whatever ``islands``
      says. Every `mujoco.rollout` call (and so every chunk of `physics.rollout`, see
      `physics.ROLLOUT_CHUNK_BYTES`, and every NoSlip switch) starts each world with all bodies awake.
    midphase_proxy: give every object body a second geom — a massless 1 mm sphere at its origin that
      collides with nothing and that rays ignore (alpha 0) — so that MuJoCo sends object–object pairs
      through its midphase, which tests the geoms' oriented bounding boxes before the convex solver. With
      one geom per body only the bounding spheres are compared, and those of tall neighbours a few cm apart
      always overlap: on the dense shelf scene 21 such near-miss mesh pairs ran GJK every step. Bit-identical
      trajectories, cheaper collision (BENCHMARKS.md, "Shelf physics").
    gripper: the gripper's geometry (`msmem_jax.robot.GripperSpec`), or None for a model without one.
    drive: how the simulator drives it (`GripperDrive`: finger masses, servo gains, pad friction).
    contacts_per_object: contact slots per object body: sets ``nconmax`` (C and MJX-Warp) and MJX-JAX's
      ``max_contact_points`` (per condim group).
    pairs_per_object: MJX-JAX ``max_geom_pairs`` per object (per geom-type group), clipped to the group.
    contact_slack: contact slots added on top of ``contacts_per_object × bodies``.
    mjx_caps: write the MJX-JAX ``max_contact_points`` / ``max_geom_pairs`` custom numerics.
    object_condim: contact dimensionality of object contacts (pads use 4 for torsional grip).
    park_distance: how far in front of the shelf (−y, metres) the idle gripper's fingertips wait.
  """

  timestep: float = 0.004
  integrator: str = "Euler"
  solver: str = "Newton"
  iterations: int = 10
  ls_iterations: int = 8
  cone: str = "pyramidal"
  impratio: float = 1.0
  noslip_iterations: int = 3
  noslip_always: bool = False
  islands: bool = False
  sleep: bool = False
  midphase_proxy: bool = True
  gripper: GripperSpec | None = GripperSpec()
  drive: GripperDrive = GripperDrive()
  contacts_per_object: int = 12
  pairs_per_object: int = 10
  contact_slack: int = 16
  mjx_caps: bool = True
  object_condim: int = 3
  park_distance: float = 0.15

  def __post_init__(self):
    if not self.timestep > 0:
      raise ValueError(f"ModelConfig.timestep must be positive, got {self.timestep!r}")
    if self.integrator not in INTEGRATORS:
      raise ValueError(f"ModelConfig.integrator must be one of {INTEGRATORS}, got {self.integrator!r}")
    if self.integrator == "Euler" and self.gripper is not None:
      x = self.drive.explicit_stability(self.timestep)
      if x > EULER_STABILITY_LIMIT:
        raise ValueError(
            f"the gripper's finger servo is unstable under explicit Euler at timestep {self.timestep}: "
            f"2a + b = {x:.2f} > {EULER_STABILITY_LIMIT} (GripperDrive.explicit_stability); lower "
            "grip_kp/grip_kv or the timestep, raise finger_armature, or use integrator='implicitfast'")
    if self.solver not in ("Newton", "CG", "PGS"):
      raise ValueError(f"ModelConfig.solver must be Newton/CG/PGS, got {self.solver!r}")
    if self.cone not in ("pyramidal", "elliptic"):
      raise ValueError(f"ModelConfig.cone must be pyramidal/elliptic, got {self.cone!r}")
    for name in ("iterations", "ls_iterations", "contacts_per_object", "pairs_per_object"):
      if int(getattr(self, name)) < 1:
        raise ValueError(f"ModelConfig.{name} must be a positive integer, got {getattr(self, name)!r}")
    if int(self.noslip_iterations) < 0:
      raise ValueError(f"ModelConfig.noslip_iterations must be ≥ 0, got {self.noslip_iterations!r}")
    if not self.impratio >= 1:
      raise ValueError(f"ModelConfig.impratio must be ≥ 1, got {self.impratio!r}")
    if int(self.contact_slack) < 0:
      raise ValueError(f"ModelConfig.contact_slack must be ≥ 0, got {self.contact_slack!r}")
    if self.object_condim not in (1, 3, 4, 6):
      raise ValueError(f"ModelConfig.object_condim must be 1, 3, 4 or 6, got {self.object_condim!r}")
    if not self.park_distance > 0:
      raise ValueError(f"ModelConfig.park_distance must be positive, got {self.park_distance!r}")


@dataclasses.dataclass(frozen=True)
class ContactCaps:
  """Contact capacities of one model (from the scene's object count and `ModelConfig`).

  Attributes:
    nconmax: contacts per world (C MuJoCo discards extra contacts with a warning; MJX-Warp ``naconmax``
      is ``nconmax × nworld``).
    njmax: constraint rows per world (MJX-Warp, C memory sizing).
    max_contact_points: MJX-JAX contact slots per condim group (−1: not set).
    max_geom_pairs: MJX-JAX geom pairs per geom-type group (−1: not set).
  """

  nconmax: int
  njmax: int
  max_contact_points: int
  max_geom_pairs: int


def contact_caps(n_objects: int, config: ModelConfig) -> ContactCaps:
  """Capacities for a model with ``n_objects`` object bodies."""
  n = max(int(n_objects), 1)
  nconmax = config.contacts_per_object * (n + (2 if config.gripper is not None else 0)) + int(config.contact_slack)
  rows = 2 * (max(config.object_condim, 4) - 1) if config.cone == "pyramidal" else max(config.object_condim, 4)
  njmax = rows * nconmax + 16
  mcp = nconmax if config.mjx_caps else -1
  mgp = config.pairs_per_object * n + 8 if config.mjx_caps else -1
  return ContactCaps(nconmax=nconmax, njmax=njmax, max_contact_points=mcp, max_geom_pairs=mgp)


# ---------------------------------------------------------------------------------- MjSpec build
_INTEGRATOR = {"Euler": mujoco.mjtIntegrator.mjINT_EULER, "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
               "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT, "RK4": mujoco.mjtIntegrator.mjINT_RK4}
_SOLVER = {"Newton": mujoco.mjtSolver.mjSOL_NEWTON, "CG": mujoco.mjtSolver.mjSOL_CG, "PGS": mujoco.mjtSolver.mjSOL_PGS}
_CONE = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}
_BOX, _MESH = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_MESH
_SPHERE, _CAPSULE = mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE


def _g9(v) -> list[float]:
  """``v`` flattened, each number rounded to 9 significant digits.

  The models were first written as XML text with ``%.9g`` numbers; rounding the same way keeps the
  compiled models bit-identical to those: float32 scene poses and mesh vertices, say, reach MuJoCo as
  the same float64 values as from that text.
  """
  return [float(f"{float(x):.9g}") for x in np.ravel(v)]


def _new_spec(model_name: str, config: ModelConfig, caps: ContactCaps | None) -> mujoco.MjSpec:
  """An empty model: compiler settings, physics options, contact capacities, the ``dummy`` material."""
  spec = mujoco.MjSpec()
  spec.modelname = model_name
  spec.compiler.degree = False  # angles in radians
  spec.compiler.autolimits = True
  opt = spec.option
  opt.timestep = _g9(config.timestep)[0]
  opt.integrator = _INTEGRATOR[config.integrator]
  opt.solver = _SOLVER[config.solver]
  opt.iterations = int(config.iterations)
  opt.ls_iterations = int(config.ls_iterations)
  opt.cone = _CONE[config.cone]
  opt.impratio = _g9(config.impratio)[0]
  opt.noslip_iterations = int(config.noslip_iterations) if config.noslip_always else 0
  # Euler damping factors M + hD each step (and slows the solver).
  opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
  if not (config.islands or config.sleep):  # MuJoCo puts whole islands to sleep: sleep needs them
    opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_ISLAND
  if config.sleep:
    opt.enableflags |= mujoco.mjtEnableBit.mjENBL_SLEEP
  if caps is not None:
    spec.nconmax = int(caps.nconmax)
    spec.njmax = int(caps.njmax)
    if caps.max_contact_points > 0:
      spec.add_numeric(name="max_contact_points", data=[float(caps.max_contact_points)])
      spec.add_numeric(name="max_geom_pairs", data=[float(caps.max_geom_pairs)])
  spec.add_material(name="dummy")  # mjx.ray crashes on models without any material
  return spec


def _add_shelf(spec: mujoco.MjSpec, shelf: ShelfSpec, friction: float = 0.5) -> None:
  lo, hi = shelf.boxes()
  for name, a, b in zip(SHELF_BOARDS, lo, hi):
    spec.worldbody.add_geom(name=name, type=_BOX, pos=_g9(0.5 * (a + b)), size=_g9(0.5 * (b - a)),
                            friction=[*_g9(friction), 0.005, 0.0001], contype=CONTACT_BITS_SHELF,
                            conaffinity=CONTACT_BITS_SHELF, rgba=[0.8, 0.75, 0.65, 1.0], material="dummy")


def _add_objects(spec: mujoco.MjSpec, cls: np.ndarray, pos: np.ndarray, quat: np.ndarray,
                 library: ObjectLibrary, config: ModelConfig) -> None:
  """Meshes of the classes in use, and one free body ``obj{i}`` per slot with ``class_id > 0``."""
  for cid in sorted({int(c) for c in cls if c > 0}):
    obj = library.classes[cid - 1]
    if obj.kind != "box":
      spec.add_mesh(name=f"mesh_{obj.name}", uservert=_g9(obj.vertices))
  for i, cid in enumerate(cls):
    if cid <= 0:
      continue
    obj = library.classes[int(cid) - 1]
    body = spec.worldbody.add_body(name=f"obj{i}", pos=_g9(pos[i]), quat=_g9(quat[i]))
    body.add_freejoint(name=f"obj{i}")
    geom = body.add_geom(name=f"obj{i}", mass=_g9(obj.mass)[0], friction=[*_g9(obj.friction), 0.005, 0.0001],
                         rgba=_g9(obj.rgba), contype=CONTACT_BITS_OBJECT, conaffinity=CONTACT_BITS_OBJECT,
                         condim=int(config.object_condim), material="dummy")
    if obj.kind == "box":
      geom.type, geom.size = _BOX, _g9(obj.half_extents)
    else:
      geom.type, geom.meshname = _MESH, f"mesh_{obj.name}"
    if config.midphase_proxy:  # see ModelConfig.midphase_proxy: massless, never collides, never seen by rays
      body.add_geom(name=f"obj{i}_midphase", type=_SPHERE, size=[MIDPHASE_PROXY_RADIUS, 0.0, 0.0], mass=0.0,
                    contype=0, conaffinity=0, group=5, rgba=[0.0, 0.0, 0.0, 0.0])


def gripper_park_pose(shelf: ShelfSpec, config: ModelConfig) -> tuple[np.ndarray, np.ndarray]:
  """Idle gripper pose (grasp-frame ``pos``, ``rot``): pointing +y, fingertips ``park_distance`` in front."""
  lo, hi = np.asarray(shelf.interior_lower), np.asarray(shelf.interior_upper)
  spec = config.gripper or GripperSpec()
  rot = grasp_rotation((0.0, 1.0, 0.0), (1.0, 0.0, 0.0))
  pos = np.array([0.5 * (lo[0] + hi[0]), lo[1] - config.park_distance - spec.tip_z, 0.5 * (lo[2] + hi[2])])
  return pos, rot


def _add_gripper(spec: mujoco.MjSpec, gripper: GripperSpec, drive: GripperDrive, pos, rot) -> None:
  bits = dict(contype=CONTACT_BITS_GRIPPER, conaffinity=CONTACT_BITS_GRIPPER)
  pos9, quat = _g9(pos), _g9(mat_to_quat(rot))
  world = spec.worldbody
  # The kinematic driver: a geometry-free mocap body. The gripper itself is a free, gravity-compensated
  # body welded to it, so that it has velocities and its contacts carry friction (a mocap body's
  # contacts would push but never drag or lift anything).
  world.add_body(name="gripper_target", mocap=True, pos=pos9, quat=quat)
  body = world.add_body(name="gripper", pos=pos9, quat=quat, gravcomp=1.0)
  body.add_freejoint(name="gripper")
  palm_c, palm_h = gripper.palm_box()
  body.add_geom(name="palm", type=_BOX, pos=_g9(palm_c), size=_g9(palm_h), rgba=[0.2, 0.2, 0.2, 1.0], mass=0.5,
                **bits)
  p0, p1, r = gripper.wrist_capsule()
  body.add_geom(name="wrist", type=_CAPSULE, fromto=_g9(np.r_[p0, p1]), size=[*_g9(r), 0.0, 0.0],
                rgba=[0.5, 0.5, 0.55, 1.0], mass=0.5, **bits)
  half = _g9(0.5 * gripper.max_width)[0]
  for side, sign in (("left", -1.0), ("right", 1.0)):
    fb = body.add_body(name=f"finger_{side}", gravcomp=1.0)
    # The grip's velocity gain is joint damping split over both slides rather than the actuator's kv on
    # the driven one: under explicit damping that halves the largest damping a single slide carries.
    fb.add_joint(name=f"finger_{side}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[sign, 0.0, 0.0], range=[0.0, half],
                 damping=_g9(drive.slide_damping)[0], armature=_g9(drive.finger_armature)[0])
    for gname, c, h in gripper.finger_boxes():
      geom = fb.add_geom(name=f"{gname}_{side}", type=_BOX, pos=_g9(c * np.array([sign, 1.0, 1.0])), size=_g9(h),
                         mass=_g9(0.5 * drive.finger_mass)[0], rgba=[0.1, 0.1, 0.1, 1.0], **bits)
      if gname == "pad":
        geom.friction, geom.condim = [*_g9([drive.pad_friction, drive.pad_torsion]), 0.0001], 4
  fa = world.add_body(name="forearm", mocap=True, pos=_g9(forearm_pose(gripper, pos, rot)))
  fa.add_geom(name="forearm", type=_CAPSULE, fromto=_g9([0, 0, 0, 0, -gripper.forearm_length, 0]),
              size=[*_g9(gripper.forearm_radius), 0.0, 0.0], rgba=[0.6, 0.6, 0.65, 1.0], mass=1.0, **bits)
  for b1, b2 in (("finger_left", "finger_right"), ("forearm", "gripper"), ("forearm", "finger_left"),
                 ("forearm", "finger_right")):
    spec.add_exclude(bodyname1=b1, bodyname2=b2)
  weld = spec.add_equality(name="gripper_drive", type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY,
                           name1="gripper", name2="gripper_target", solref=[*_g9(drive.drive_timeconst), 1.0])
  weld.data[:10] = [0.0] * 6 + [1.0, 0.0, 0.0, 0.0]  # anchor 0, relpose the identity (not the initial offset)
  coupling = spec.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, name1="finger_right", name2="finger_left",
                               solref=[0.01, 1.0])
  coupling.data[:5] = [0.0, 1.0, 0.0, 0.0, 0.0]  # polycoef: q_right = q_left
  grip = spec.add_actuator(name="grip", trntype=mujoco.mjtTrn.mjTRN_JOINT, target="finger_left",
                           gear=[GRIP_GEAR, 0.0, 0.0, 0.0, 0.0, 0.0], ctrlrange=[0.0, _g9(gripper.max_width)[0]],
                           forcerange=_g9([-drive.grip_force, drive.grip_force]))
  grip.set_to_position(kp=_g9(drive.grip_kp)[0])


def scene_spec(scene: Scene | None = None, library: ObjectLibrary | None = None,
               shelf: ShelfSpec | None = None, config: ModelConfig | None = None,
               model_name: str = "msmem_shelf") -> mujoco.MjSpec:
  """The `mujoco.MjSpec` of a shelf world: shelf boards, the scene's objects and (optionally) the gripper.

  Args:
    scene: objects to add (an unbatched `Scene`); slots with ``class_id > 0`` get a free body ``obj{i}``
      at their pose. None: the empty shelf.
    library: the object library (default: `default_library()`).
    shelf: the compartment (default: `ShelfSpec()`).
    config: options and capacities (default: `ModelConfig()`).
    model_name: the model name.

  Returns:
    An uncompiled spec (meshes are inline vertex lists); `build_model` compiles it, `scene_mjcf` writes it.
  """
  library = library or default_library()
  shelf = shelf or ShelfSpec()
  config = config or ModelConfig()
  cls, pos, quat = _scene_arrays(scene, library)
  spec = _new_spec(model_name, config, contact_caps(int(np.sum(cls > 0)), config))
  _add_shelf(spec, shelf)
  _add_objects(spec, cls, pos, quat, library, config)
  if config.gripper is not None:
    p, r = gripper_park_pose(shelf, config)
    _add_gripper(spec, config.gripper, config.drive, p, r)
  return spec


def scene_mjcf(scene: Scene | None = None, library: ObjectLibrary | None = None,
               shelf: ShelfSpec | None = None, config: ModelConfig | None = None,
               model_name: str = "msmem_shelf") -> str:
  """The MJCF text (`mujoco.MjSpec.to_xml`) of `scene_spec`: shelf boards, objects and optionally the gripper.

  Args:
    scene, library, shelf, config, model_name: as for `scene_spec`.

  Returns:
    MJCF XML as a string (self-contained; meshes are inline vertex lists). Its numbers have MuJoCo's 6
    significant digits: `build_model` compiles `scene_spec` itself, not this text.
  """
  return scene_spec(scene, library, shelf, config, model_name).to_xml()


def _scene_arrays(scene: Scene | None, library: ObjectLibrary):
  if scene is None:
    return np.zeros((0,), int), np.zeros((0, 3)), np.zeros((0, 4))
  cls = np.asarray(scene.class_id)
  if cls.ndim != 1:
    raise ValueError(f"scene must be unbatched (class_id shape (N,)), got class_id shape {cls.shape}")
  if np.any(cls > len(library.classes)) or np.any(cls < 0):
    raise ValueError(f"scene.class_id must lie in 0..{len(library.classes)}, got {cls.tolist()}")
  return cls, np.asarray(scene.pos, np.float64), np.asarray(scene.quat, np.float64)


def gripper_mjcf(config: ModelConfig | None = None, shelf: ShelfSpec | None = None) -> str:
  """A standalone MJCF of the gripper and forearm proxy (at the park pose), for inspection."""
  config = config or ModelConfig()
  if config.gripper is None:
    raise ValueError("config.gripper must be a GripperSpec for gripper_mjcf")
  spec = _new_spec("msmem_gripper", config, None)
  p, r = gripper_park_pose(shelf or ShelfSpec(), config)
  _add_gripper(spec, config.gripper, config.drive, p, r)
  return spec.to_xml()


def shelf_mjcf(shelf: ShelfSpec | None = None, config: ModelConfig | None = None) -> str:
  """The MJCF of the empty shelf compartment (no objects, no gripper)."""
  config = dataclasses.replace(config or ModelConfig(), gripper=None)
  return scene_mjcf(None, shelf=shelf, config=config, model_name="msmem_shelf")


# ------------------------------------------------------------------------------------- layout
@dataclasses.dataclass(frozen=True, eq=False)
class ModelLayout:
  """Index maps of a compiled scene model (host-side numpy, read from the model by name).

  Attributes:
    body: ``(N,)`` body id of scene slot i (−1: no body). qpos: ``(N,)`` qpos address of its free joint.
    dof: ``(N,)`` dof address. geom: ``(N,)`` geom id.
    shelf_geoms: ``(5,)`` geom ids of the shelf boards.
    gripper_mocap, forearm_mocap: mocap indices of ``gripper_target`` and ``forearm`` (−1 without gripper).
    gripper_qpos, gripper_dof: qpos / dof address of the gripper body's free joint (−1 without gripper).
    finger_qpos: ``(2,)`` qpos addresses of ``finger_left``, ``finger_right`` (−1 without gripper).
    grip_actuator: actuator index of ``grip`` (−1 without gripper).
    gripper_geoms: geom ids of all gripper geoms; pad_geoms: ``(2,)`` left/right pad geom ids.
  """

  body: np.ndarray
  qpos: np.ndarray
  dof: np.ndarray
  geom: np.ndarray
  shelf_geoms: np.ndarray
  gripper_mocap: int
  forearm_mocap: int
  gripper_qpos: int
  gripper_dof: int
  finger_qpos: np.ndarray
  grip_actuator: int
  gripper_geoms: np.ndarray
  pad_geoms: np.ndarray

  @property
  def capacity(self) -> int:
    return len(self.body)

  @property
  def has_gripper(self) -> bool:
    return self.gripper_mocap >= 0


def model_layout(model: mujoco.MjModel, capacity: int) -> ModelLayout:
  """The `ModelLayout` of a model built by `scene_spec` for a scene of ``capacity`` slots."""
  def nid(kind, name):
    return mujoco.mj_name2id(model, kind, name)

  body = np.array([nid(mujoco.mjtObj.mjOBJ_BODY, f"obj{i}") for i in range(capacity)], np.int64)
  jnt = np.array([nid(mujoco.mjtObj.mjOBJ_JOINT, f"obj{i}") for i in range(capacity)], np.int64)
  geom = np.array([nid(mujoco.mjtObj.mjOBJ_GEOM, f"obj{i}") for i in range(capacity)], np.int64)
  qpos = np.where(jnt >= 0, model.jnt_qposadr[np.maximum(jnt, 0)], -1)
  dof = np.where(jnt >= 0, model.jnt_dofadr[np.maximum(jnt, 0)], -1)
  shelf = np.array([nid(mujoco.mjtObj.mjOBJ_GEOM, n) for n in SHELF_BOARDS], np.int64)
  g_body = nid(mujoco.mjtObj.mjOBJ_BODY, "gripper")
  if g_body >= 0:
    t_body = nid(mujoco.mjtObj.mjOBJ_BODY, "gripper_target")
    f_body = nid(mujoco.mjtObj.mjOBJ_BODY, "forearm")
    gj = nid(mujoco.mjtObj.mjOBJ_JOINT, "gripper")
    fj = [nid(mujoco.mjtObj.mjOBJ_JOINT, f"finger_{s}") for s in ("left", "right")]
    gbodies = {g_body, f_body, *(nid(mujoco.mjtObj.mjOBJ_BODY, f"finger_{s}") for s in ("left", "right"))}
    ggeoms = np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] in gbodies], np.int64)
    pads = np.array([nid(mujoco.mjtObj.mjOBJ_GEOM, f"pad_{s}") for s in ("left", "right")], np.int64)
    return ModelLayout(body, qpos, dof, geom, shelf, int(model.body_mocapid[t_body]),
                       int(model.body_mocapid[f_body]), int(model.jnt_qposadr[gj]), int(model.jnt_dofadr[gj]),
                       model.jnt_qposadr[fj].astype(np.int64),
                       nid(mujoco.mjtObj.mjOBJ_ACTUATOR, "grip"), ggeoms, pads)
  return ModelLayout(body, qpos, dof, geom, shelf, -1, -1, -1, -1, np.array([-1, -1]), -1,
                     np.zeros((0,), np.int64), np.array([-1, -1]))


def build_model(scene: Scene | None = None, library: ObjectLibrary | None = None,
                shelf: ShelfSpec | None = None, config: ModelConfig | None = None
                ) -> tuple[mujoco.MjModel, ModelLayout]:
  """Compile `scene_spec` into an ``MjModel`` and read its `ModelLayout`."""
  model = scene_spec(scene, library, shelf, config).compile()
  capacity = 0 if scene is None else int(np.asarray(scene.class_id).shape[0])
  return model, model_layout(model, capacity)


def candidate_pairs(model: mujoco.MjModel) -> np.ndarray:
  """Geom pairs ``(G, 2)`` that can collide (bitmask, body, weld and exclusion filters of MuJoCo)."""
  excl = {(int(s >> 16), int(s & 0xFFFF)) for s in model.exclude_signature}
  pairs = []
  for g1, g2 in itertools.combinations(range(model.ngeom), 2):
    b1, b2 = int(model.geom_bodyid[g1]), int(model.geom_bodyid[g2])
    if b1 == b2:
      continue
    ok = (model.geom_contype[g1] & model.geom_conaffinity[g2]) or (model.geom_contype[g2] & model.geom_conaffinity[g1])
    if not ok:
      continue
    w1, w2 = int(model.body_weldid[b1]), int(model.body_weldid[b2])
    if w1 == w2:
      continue
    static1 = w1 == 0 or model.body_mocapid[w1] >= 0
    static2 = w2 == 0 or model.body_mocapid[w2] >= 0
    if static1 and static2:
      continue  # static and mocap geometry never collide with each other
    p1, p2 = int(model.body_weldid[model.body_parentid[w1]]), int(model.body_weldid[model.body_parentid[w2]])
    if w1 != 0 and w2 != 0 and (p1 == w2 or p2 == w1):
      continue  # MuJoCo's default parent-child filter (not applied to the world body)
    if (min(b1, b2), max(b1, b2)) in excl:
      continue
    pairs.append((g1, g2))
  return np.array(pairs, np.int64).reshape(-1, 2)


# ------------------------------------------------------------------------------------- export
def export_assets(directory: str, shelf: ShelfSpec | None = None, config: ModelConfig | None = None,
                  library: ObjectLibrary | None = None) -> list[str]:
  """Write ``shelf.xml``, ``gripper.xml`` and ``objects/*.obj`` under ``directory``; returns the paths."""
  os.makedirs(directory, exist_ok=True)
  paths = []
  for name, text in (("shelf.xml", shelf_mjcf(shelf, config)), ("gripper.xml", gripper_mjcf(config, shelf))):
    path = os.path.join(directory, name)
    with open(path, "w") as f:
      f.write(text)
    paths.append(path)
  paths += export_meshes(os.path.join(directory, "objects"), library)
  return paths


def main(argv: Sequence[str] | None = None) -> None:
  parser = argparse.ArgumentParser(description="Write the generated shelf/gripper MJCF and object meshes.")
  parser.add_argument("--export", metavar="DIR", default="assets", help="output folder (default: assets)")
  args = parser.parse_args(argv)
  for p in export_assets(args.export):
    print("wrote", p)


if __name__ == "__main__":
  main()
