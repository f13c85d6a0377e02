"""Shelf physics: C MuJoCo (the CPU default and the reference) and batched MJX stepping.

A `SimWorld` is the static part (compiled model, index layout, library, shelf, config), built once per
set of object classes; a `SimState` holds B worlds of that model as MuJoCo ``mjSTATE_FULLPHYSICS``
vectors plus which objects are still in the scene. Functions take a state and return a new one:

* `init_state` — build the model for a `Scene` and place its objects.
* `rollout` — C MuJoCo ``mujoco.rollout`` on a thread pool, with optional gripper mocap/ctrl
  trajectories.
* `settle` — let a freshly sampled scene come to rest; returns a `PhysicsReport`.
* `check_state` — contacts (penetration, buffer overflow) and objects that left the shelf.
* `mjx_rollout` — the same steps with ``jax.vmap(mjx.step)`` under ``jit`` (``impl="jax"``, or
  ``"warp"`` when warp-lang is installed; ``"auto"``, the default, takes MJX-Warp on a GPU when it can),
  with MJX contact-capacity checks.
* `scene_from_data` — read object poses back into a `Scene`.

Problems are never silent: contact-buffer overflow and objects leaving the shelf are flagged in the
returned `PhysicsReport` and, unless ``warn=False``, raised as a `PhysicsWarning`.

Objects removed from the scene (``valid == False`` after a successful grasp) keep their bodies so the
model (and a compiled MJX step) stays the same; they are parked far below the shelf at the start of
every call.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import importlib.util
import os
import threading
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from msmem_jax.robot.gripper import forearm_pose
from msmem_jax.sim import mjcf, mjx_compat
from msmem_jax.sim.library import default_library
from msmem_jax.sim.types import ObjectLibrary, Scene, ShelfSpec

FULLPHYSICS = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
CONTROL_SPEC = int(mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_MOCAP_POS
                   | mujoco.mjtState.mjSTATE_MOCAP_QUAT)


class PhysicsWarning(UserWarning):
  """Contact overflow or objects leaving the shelf during a physics call."""


# ------------------------------------------------------------------------------------- worlds
@dataclasses.dataclass(frozen=True, eq=False)
class SimWorld:
  """The static part of a simulation: one compiled model and its layout.

  Attributes:
    model: the C ``MjModel``.
    layout: index maps (`mjcf.ModelLayout`).
    class_id: ``(N,)`` classes the model was built with (its structure).
    library, shelf, config: what the model was built from.
    caps: the model's contact capacities.
    pairs: ``(G, 2)`` candidate collision geom pairs.
  """

  model: mujoco.MjModel
  layout: mjcf.ModelLayout
  class_id: np.ndarray
  library: ObjectLibrary
  shelf: ShelfSpec
  config: mjcf.ModelConfig
  caps: mjcf.ContactCaps
  pairs: np.ndarray

  @property
  def capacity(self) -> int:
    return len(self.class_id)

  @functools.cached_property
  def state_slices(self) -> dict[str, slice]:
    """Slices of ``time``, ``qpos``, ``qvel``, ``act`` in a FULLPHYSICS state vector."""
    m = self.model
    return {"time": slice(0, 1), "qpos": slice(1, 1 + m.nq), "qvel": slice(1 + m.nq, 1 + m.nq + m.nv),
            "act": slice(1 + m.nq + m.nv, 1 + m.nq + m.nv + m.na)}

  @property
  def nstate(self) -> int:
    return mujoco.mj_stateSize(self.model, FULLPHYSICS)

  @functools.cached_property
  def park_pose(self) -> tuple[np.ndarray, np.ndarray]:
    """Idle gripper ``(mocap_pos (nmocap, 3), mocap_quat (nmocap, 4))``."""
    pos = np.zeros((self.model.nmocap, 3))
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (self.model.nmocap, 1))
    if self.layout.has_gripper:
      p, r = mjcf.gripper_park_pose(self.shelf, self.config)
      pos[self.layout.gripper_mocap] = p
      quat[self.layout.gripper_mocap] = mjcf.mat_to_quat(r)
      pos[self.layout.forearm_mocap] = forearm_pose(self.config.gripper, p, r)
    return pos, quat

  def park_position(self, slot: int) -> np.ndarray:
    """Where a removed object of ``slot`` waits: far below the shelf, slots 0.5 m apart."""
    lo = np.asarray(self.shelf.interior_lower, np.float64)
    return np.array([lo[0] + 0.5 * slot, lo[1] - 2.0, lo[2] - 5.0])

  def object_geoms(self) -> np.ndarray:
    return self.layout.geom[self.layout.geom >= 0]

  @functools.cached_property
  def noslip_model(self) -> mujoco.MjModel:
    """The model with ``config.noslip_iterations`` NoSlip iterations, for the steps of a grasp.

    The compiled `model` runs NoSlip only with ``config.noslip_always``; otherwise this is a copy of it
    that differs only in ``opt.noslip_iterations`` (the same model when that is already the value).
    """
    return _with_noslip(self.model, int(self.config.noslip_iterations))


def _with_noslip(model: mujoco.MjModel, iterations: int) -> mujoco.MjModel:
  """``model`` with ``opt.noslip_iterations = iterations``: the model itself when it already has that value,
  else a copy that differs only there."""
  if model.opt.noslip_iterations == iterations:
    return model
  m = copy.copy(model)
  m.opt.noslip_iterations = iterations
  return m


def make_world(class_id, library: ObjectLibrary | None = None, shelf: ShelfSpec | None = None,
               config: mjcf.ModelConfig | None = None) -> SimWorld:
  """Compile the model for scenes whose slots hold ``class_id`` ``(N,)`` (0 = empty slot)."""
  library = library or default_library()
  shelf = shelf or ShelfSpec()
  config = config or mjcf.ModelConfig()
  cls = np.asarray(class_id, np.int32).reshape(-1)
  n = len(cls)
  dummy = Scene(jnp.asarray(cls), jnp.zeros((n, 3)), jnp.tile(jnp.array([1.0, 0, 0, 0]), (n, 1)),
                jnp.asarray(cls > 0))
  model, layout = mjcf.build_model(dummy, library, shelf, config)
  caps = mjcf.contact_caps(int(np.sum(cls > 0)), config)
  return SimWorld(model, layout, cls, library, shelf, config, caps, mjcf.candidate_pairs(model))


@dataclasses.dataclass(frozen=True, eq=False)
class SimState:
  """B worlds of one `SimWorld`.

  Attributes:
    world: the static model.
    physics: ``(B, nstate)`` MuJoCo ``mjSTATE_FULLPHYSICS`` vectors (float64).
    valid: ``(B, N)`` objects still in the scene (removed ones are parked).
  """

  world: SimWorld
  physics: np.ndarray
  valid: np.ndarray

  @property
  def batch_size(self) -> int:
    return self.physics.shape[0]

  @property
  def qpos(self) -> np.ndarray:
    return self.physics[:, self.world.state_slices["qpos"]]

  @property
  def qvel(self) -> np.ndarray:
    return self.physics[:, self.world.state_slices["qvel"]]

  def object_pos(self) -> np.ndarray:
    """``(B, N, 3)`` object centres (NaN for slots without a body)."""
    return _object_pose(self.world, self.qpos)[0]

  def object_quat(self) -> np.ndarray:
    return _object_pose(self.world, self.qpos)[1]

  def scene(self, index: int | None = None) -> Scene:
    """The batched `Scene` ``(B, N, ...)`` of the current object poses, or world ``index``'s ``(N, ...)``."""
    if index is not None:
      return jax.tree.map(lambda x: x[0], self.select(int(index)).scene())
    pos, quat = _object_pose(self.world, self.qpos)
    has = self.world.class_id > 0
    pos = np.where(has[None, :, None], pos, 0.0)
    quat = np.where(has[None, :, None], quat, np.array([1.0, 0, 0, 0]))
    b = self.batch_size
    return Scene(jnp.asarray(np.broadcast_to(self.world.class_id, (b, self.world.capacity)).astype(np.int32)),
                 jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32), jnp.asarray(self.valid))

  def replace(self, **kw) -> "SimState":
    return dataclasses.replace(self, **kw)

  def select(self, index) -> "SimState":
    """The worlds ``index`` (an int keeps a batch of one)."""
    idx = np.atleast_1d(np.arange(self.batch_size)[index])
    return SimState(self.world, self.physics[idx].copy(), self.valid[idx].copy())


def _object_pose(world: SimWorld, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  adr = world.layout.qpos
  has = adr >= 0
  pos = np.full(qpos.shape[:-1] + (len(adr), 3), np.nan)
  quat = np.full(qpos.shape[:-1] + (len(adr), 4), np.nan)
  a = adr[has]
  pos[..., has, :] = np.stack([qpos[..., a + k] for k in range(3)], -1)
  quat[..., has, :] = np.stack([qpos[..., a + 3 + k] for k in range(4)], -1)
  return pos, quat


def _check_scene(scene: Scene) -> None:
  cls = np.asarray(scene.class_id)
  if cls.ndim not in (1, 2):
    raise ValueError(f"scene.class_id must have shape (N,) or (B, N), got {cls.shape}")
  n = cls.shape[-1]
  for name, arr, tail in (("pos", scene.pos, (n, 3)), ("quat", scene.quat, (n, 4)), ("valid", scene.valid, (n,))):
    if tuple(np.shape(arr))[-len(tail):] != tail or np.ndim(arr) != cls.ndim + len(tail) - 1:
      raise ValueError(f"scene.{name} must have shape {cls.shape[:-1] + tail}, got {np.shape(arr)}")


def state_from_scene(world: SimWorld, scene: Scene) -> SimState:
  """Worlds of ``world`` with the objects at the poses of ``scene`` (``(N,)`` or batched ``(B, N)``), at rest.

  Raises:
    ValueError: the scene's classes differ from the world's.
  """
  _check_scene(scene)
  cls = np.asarray(scene.class_id)
  cls2 = cls.reshape(-1, cls.shape[-1])
  if cls2.shape[1] != world.capacity or np.any(cls2 != world.class_id[None]):
    raise ValueError(f"scene.class_id {cls2.tolist()} does not match the world's classes "
                     f"{world.class_id.tolist()}")
  b = cls2.shape[0]
  pos = np.asarray(scene.pos, np.float64).reshape(b, -1, 3)
  quat = np.asarray(scene.quat, np.float64).reshape(b, -1, 4)
  valid = np.asarray(scene.valid, bool).reshape(b, -1) & (world.class_id[None] > 0)
  m = world.model
  d = mujoco.MjData(m)
  phys = np.zeros((b, world.nstate))
  for i in range(b):
    mujoco.mj_resetData(m, d)
    for s in np.flatnonzero(world.layout.qpos >= 0):
      a = world.layout.qpos[s]
      d.qpos[a:a + 3] = pos[i, s]
      q = quat[i, s]
      d.qpos[a + 3:a + 7] = q / max(np.linalg.norm(q), 1e-12)
    mujoco.mj_getState(m, d, phys[i], FULLPHYSICS)
  return place_gripper(park_removed(SimState(world, phys, valid)))


def init_state(scene: Scene, library: ObjectLibrary | None = None, shelf: ShelfSpec | None = None,
               config: mjcf.ModelConfig | None = None) -> SimState:
  """Build the model for ``scene`` (unbatched, or batched with equal classes) and place its objects."""
  _check_scene(scene)
  cls = np.asarray(scene.class_id)
  world = make_world(cls.reshape(-1, cls.shape[-1])[0], library, shelf, config)
  return state_from_scene(world, scene)


def place_gripper(state: SimState, pos=None, rot=None, width=None) -> SimState:
  """Teleport the gripper body (at rest) to grasp-frame poses ``pos (B|1, 3)``, ``rot (B|1, 3, 3)``.

  Defaults: the park pose; ``width`` (finger opening, metres) defaults to closed.
  """
  w = state.world
  if not w.layout.has_gripper:
    return state
  b = state.batch_size
  if pos is None or rot is None:
    p, r = mjcf.gripper_park_pose(w.shelf, w.config)
    pos = p if pos is None else pos
    rot = r if rot is None else rot
  pos = np.broadcast_to(np.asarray(pos, np.float64).reshape(-1, 3), (b, 3))
  rot = np.broadcast_to(np.asarray(rot, np.float64).reshape(-1, 3, 3), (b, 3, 3))
  width = np.broadcast_to(np.asarray(0.0 if width is None else width, np.float64).reshape(-1), (b,))
  sl = w.state_slices
  phys = state.physics.copy()
  q = phys[:, sl["qpos"]]
  v = phys[:, sl["qvel"]]
  a, d = w.layout.gripper_qpos, w.layout.gripper_dof
  q[:, a:a + 3] = pos
  q[:, a + 3:a + 7] = np.stack([mjcf.mat_to_quat(r) for r in rot])
  v[:, d:d + 6] = 0.0
  for k, adr in enumerate(w.layout.finger_qpos):
    q[:, adr] = 0.5 * width
  for j in ("finger_left", "finger_right"):
    jid = mujoco.mj_name2id(w.model, mujoco.mjtObj.mjOBJ_JOINT, j)
    v[:, w.model.jnt_dofadr[jid]] = 0.0
  phys[:, sl["qpos"]] = q
  phys[:, sl["qvel"]] = v
  return state.replace(physics=phys)


def remove_fallen(state: SimState, tolerance: float = 0.0) -> SimState:
  """Mark valid objects whose centre is outside the shelf interior as removed (and park them).

  Use after a `PhysicsReport` flagged ``left_shelf``: such objects fall without end (there is no
  ground below the shelf), so a planner should treat them as gone from the scene.
  """
  pos = np.nan_to_num(state.object_pos(), nan=0.0)
  out = outside_shelf(state.world, pos, tolerance) & (state.world.class_id[None] > 0)
  return park_removed(state.replace(valid=state.valid & ~out))


def park_removed(state: SimState) -> SimState:
  """Teleport removed objects (``valid == False`` with a body) to their park positions, at rest."""
  w = state.world
  sl = w.state_slices
  phys = state.physics.copy()
  for s in np.flatnonzero(w.layout.qpos >= 0):
    gone = ~state.valid[:, s]
    if not gone.any():
      continue
    a, v = w.layout.qpos[s], w.layout.dof[s]
    q = phys[:, sl["qpos"]]
    q[gone, a:a + 3] = w.park_position(int(s))
    q[gone, a + 3:a + 7] = (1.0, 0.0, 0.0, 0.0)
    phys[:, sl["qpos"]] = q
    qv = phys[:, sl["qvel"]]
    qv[gone, v:v + 6] = 0.0
    phys[:, sl["qvel"]] = qv
  return state.replace(physics=phys)


# ------------------------------------------------------------------------------------- report
@dataclasses.dataclass(frozen=True)
class PhysicsReport:
  """What a physics call did to the objects (host numpy; B = worlds, N = slots).

  Attributes:
    max_penetration: ``(B,)`` deepest contact penetration (metres, ≥ 0) among contacts with objects.
    shelf_penetration: ``(B,)`` deepest object–shelf penetration.
    ncon: ``(B,)`` contacts at the end. nconmax: contact capacity per world.
    contact_overflow: ``(B,)`` the contact buffer was full (contacts dropped) at some point.
    left_shelf: ``(B, N)`` valid objects whose centre is outside the shelf interior.
    dropped: ``(B, N)`` valid objects whose centre fell more than ``drop_tolerance`` during the call.
    max_speed: ``(B,)`` fastest valid object at the end (m/s).
  """

  max_penetration: np.ndarray
  shelf_penetration: np.ndarray
  ncon: np.ndarray
  nconmax: int
  contact_overflow: np.ndarray
  left_shelf: np.ndarray
  dropped: np.ndarray
  max_speed: np.ndarray

  @property
  def ok(self) -> np.ndarray:
    """``(B,)`` no overflow and no object left the shelf or dropped."""
    return ~self.contact_overflow & ~self.left_shelf.any(-1) & ~self.dropped.any(-1)

  def problems(self) -> list[str]:
    out = []
    for b in range(len(self.ncon)):
      if self.contact_overflow[b]:
        out.append(f"world {b}: contact buffer full ({self.ncon[b]} of nconmax={self.nconmax}); contacts were "
                   "dropped — raise ModelConfig.contacts_per_object")
      if self.left_shelf[b].any():
        out.append(f"world {b}: objects {np.flatnonzero(self.left_shelf[b]).tolist()} left the shelf")
      if self.dropped[b].any():
        out.append(f"world {b}: objects {np.flatnonzero(self.dropped[b]).tolist()} dropped")
    return out

  def warn(self, context: str) -> None:
    for p in self.problems():
      warnings.warn(f"{context}: {p}", PhysicsWarning, stacklevel=3)


def outside_shelf(world: SimWorld, pos: np.ndarray, tolerance: float = 0.0) -> np.ndarray:
  """Object centres ``(..., 3)`` outside the interior box (grown by ``tolerance``)."""
  lo = np.asarray(world.shelf.interior_lower) - tolerance
  hi = np.asarray(world.shelf.interior_upper) + tolerance
  return np.any((pos < lo) | (pos > hi), axis=-1)


def check_state(state: SimState, reference: SimState | None = None, drop_tolerance: float = 0.05,
                overflow: np.ndarray | None = None) -> PhysicsReport:
  """Contacts and object positions of every world (C MuJoCo collision at the current state).

  Args:
    state: the worlds to check.
    reference: earlier worlds for the ``dropped`` test (default: no drop test).
    drop_tolerance: metres an object centre may fall before it counts as dropped.
    overflow: ``(B,)`` overflow flags gathered during the call (ORed into the report).
  """
  w = state.world
  m = w.model
  d = mujoco.MjData(m)
  obj = set(int(g) for g in w.object_geoms())
  shelf = set(int(g) for g in w.layout.shelf_geoms)
  b = state.batch_size
  pen, spen, ncon = np.zeros(b), np.zeros(b), np.zeros(b, np.int64)
  full = np.zeros(b, bool) if overflow is None else np.asarray(overflow, bool).copy()
  for i in range(b):
    mujoco.mj_setState(m, d, state.physics[i], FULLPHYSICS)
    mujoco.mj_forward(m, d)
    ncon[i] = d.ncon
    full[i] |= d.warning[mujoco.mjtWarning.mjWARN_CONTACTFULL].number > 0
    full[i] |= m.nconmax > 0 and d.ncon >= m.nconmax
    for c in d.contact[: d.ncon]:
      g1, g2 = int(c.geom1), int(c.geom2)
      if g1 in obj or g2 in obj:
        pen[i] = max(pen[i], -float(c.dist))
        if g1 in shelf or g2 in shelf:
          spen[i] = max(spen[i], -float(c.dist))
  pos = state.object_pos()
  valid = state.valid & (w.class_id[None] > 0)
  left = outside_shelf(w, np.nan_to_num(pos, nan=0.0)) & valid
  if reference is not None:
    dropped = (reference.object_pos()[..., 2] - pos[..., 2] > drop_tolerance) & valid & reference.valid
  else:
    dropped = np.zeros_like(valid)
  qv = state.qvel
  speed = np.zeros(b)
  for s in np.flatnonzero(w.layout.dof >= 0):
    v = w.layout.dof[s]
    sp = np.linalg.norm(qv[:, v:v + 3], axis=-1)
    speed = np.maximum(speed, np.where(valid[:, s], sp, 0.0))
  return PhysicsReport(np.maximum(pen, 0.0), np.maximum(spen, 0.0), ncon, int(m.nconmax), full, left,
                       np.asarray(dropped, bool), speed)


# ------------------------------------------------------------------------------ C stepping
# One set of rollout pools per Python thread: callers may step different worlds from threads of their own
# (`eval.episodes` executes each scene's skill on a thread); a pool is never shared between two threads.
_POOLS = threading.local()


def _pool(nthread: int) -> mj_rollout.Rollout:
  pools = getattr(_POOLS, "pools", None)
  if pools is None:
    pools = _POOLS.pools = {}
  if nthread not in pools:
    pools[nthread] = mj_rollout.Rollout(nthread=nthread)
  return pools[nthread]


def default_threads(batch: int) -> int:
  return max(1, min(batch, os.cpu_count() or 1))


def controls(world: SimWorld, batch: int, nstep: int, mocap_pos=None, mocap_quat=None, ctrl=None) -> np.ndarray:
  """The ``(B, T, nu + 7 nmocap)`` control array of `rollout` (park pose and closed gripper by default).

  ``mocap_pos`` ``(B|1, T|1, nmocap, 3)``, ``mocap_quat`` ``(B|1, T|1, nmocap, 4)``, ``ctrl``
  ``(B|1, T|1, nu)`` broadcast to the batch and step counts.
  """
  m = world.model
  pp, pq = world.park_pose
  mp = np.broadcast_to(pp if mocap_pos is None else np.asarray(mocap_pos, np.float64), (batch, nstep, m.nmocap, 3))
  mq = np.broadcast_to(pq if mocap_quat is None else np.asarray(mocap_quat, np.float64),
                       (batch, nstep, m.nmocap, 4))
  u = np.broadcast_to(np.zeros(m.nu) if ctrl is None else np.asarray(ctrl, np.float64), (batch, nstep, m.nu))
  return np.concatenate([u, mp.reshape(batch, nstep, -1), mq.reshape(batch, nstep, -1)], -1)


#: Bytes of states one `mujoco.rollout` call may return (it returns every step's state); longer rollouts
#: run as several calls, each restarting MuJoCo from the state vector (without the solver warm start).
ROLLOUT_CHUNK_BYTES = 128 << 20


def _segments(nstep: int, k: int, noslip: np.ndarray | None) -> list[tuple[int, int]]:
  """``(start, stop)`` step ranges of at most ``k`` steps, cut wherever a world's NoSlip flag changes."""
  cuts = set(range(0, nstep, k)) | {nstep}
  if noslip is not None and nstep > 1:
    cuts |= set((np.flatnonzero(np.any(noslip[:, 1:] != noslip[:, :-1], axis=0)) + 1).tolist())
  cuts = sorted(cuts)
  return list(zip(cuts[:-1], cuts[1:]))


def rollout(state: SimState, nstep: int, mocap_pos=None, mocap_quat=None, ctrl=None,
            nthread: int | None = None, record_every: int = 0, check: bool = True, warn: bool = True,
            drop_tolerance: float = 0.05, noslip=None):
  """Step every world ``nstep`` times with C MuJoCo (``mujoco.rollout`` on ``nthread`` threads).

  Args:
    state: B worlds.
    nstep: steps.
    mocap_pos, mocap_quat, ctrl: optional per-step inputs (see `controls`); default: gripper parked.
    noslip: optional ``(B|1, T|1)`` bool: the steps that run with the NoSlip solver
      (`SimWorld.noslip_model`, ``ModelConfig.noslip_iterations``), e.g. while the gripper holds an
      object. Default: none beyond what the compiled model does (``ModelConfig.noslip_always``).
    nthread: worker threads (default: min(B, CPU count)).
    record_every: if > 0, also return the states every ``record_every`` steps, ``(B, T // k, nstate)``.
    check: compute a `PhysicsReport` at the end.
    warn: emit a `PhysicsWarning` for problems in the report.
    drop_tolerance: see `check_state`.

  Returns:
    ``(state, report)``, or ``(state, report, recorded)`` when ``record_every > 0``; ``report`` is None
    when ``check`` is False.
  """
  if int(nstep) < 0:
    raise ValueError(f"nstep must be non-negative, got {nstep!r}")
  start = park_removed(state)
  w = state.world
  b = state.batch_size
  nthread = default_threads(b) if nthread is None else int(nthread)
  if nthread < 1:
    raise ValueError(f"nthread must be a positive integer, got {nthread!r}")
  ctrl_all = controls(w, b, int(nstep), mocap_pos, mocap_quat, ctrl)
  datas = [mujoco.MjData(w.model) for _ in range(nthread)]
  pool = _pool(nthread if nthread > 1 else 0)
  every = int(record_every) if record_every and record_every > 0 else 0
  # One rollout call per chunk of whole record intervals: every call restarts MuJoCo from the state
  # vector (which drops the solver warm start) and costs a call overhead.
  per_step = b * w.nstate * 8
  k = max(1, min(int(nstep), ROLLOUT_CHUNK_BYTES // per_step))
  if every:
    k = max(every, k // every * every)
  mask = None
  if noslip is not None and nstep > 0:
    try:
      mask = np.broadcast_to(np.asarray(noslip, bool), (b, int(nstep)))
    except ValueError:
      raise ValueError(f"noslip must broadcast to (B, T) = ({b}, {nstep}), got shape {np.shape(noslip)}") from None
    if w.noslip_model is w.model or not mask.any():
      mask = None
  phys = start.physics
  recorded = []
  for a, e in _segments(int(nstep), k, mask):
    models = [w.model] if mask is None else [w.noslip_model if mask[i, a] else w.model for i in range(b)]
    out, _ = pool.rollout(models, datas, initial_state=phys, control=ctrl_all[:, a:e],
                          control_spec=CONTROL_SPEC, nstep=e - a)
    phys = np.ascontiguousarray(out[:, -1])
    if every:  # the states after steps every, 2 every, ... and after the last step
      done = np.arange(a + 1, e + 1)
      keep = (done % every == 0) | (done == nstep)
      recorded.extend(np.ascontiguousarray(out[:, j]) for j in np.flatnonzero(keep))
  full = np.zeros(b, bool)
  full |= any(dd.warning[mujoco.mjtWarning.mjWARN_CONTACTFULL].number > 0 for dd in datas)
  new = start.replace(physics=phys)
  report = None
  if check:
    report = check_state(new, start, drop_tolerance, full)
    if warn:
      report.warn("rollout")
  if record_every:
    return new, report, np.stack(recorded, 1) if recorded else np.zeros((b, 0, w.nstate))
  return new, report


def settle(state: SimState, duration: float = 0.6, nthread: int | None = None, warn: bool = True,
           drop_tolerance: float = 0.05) -> tuple[SimState, PhysicsReport]:
  """Let the objects come to rest for ``duration`` seconds (gripper parked), then zero their velocities.

  Returns:
    ``(state, report)``: the report gives the max penetration, contact overflow, objects that left the
    shelf or dropped by more than ``drop_tolerance`` (e.g. toppled), and the max speed before zeroing.
  """
  if not duration >= 0:
    raise ValueError(f"duration must be non-negative seconds, got {duration!r}")
  nstep = int(round(duration / state.world.model.opt.timestep))
  new, report = rollout(state, nstep, nthread=nthread, warn=False, drop_tolerance=drop_tolerance)
  if warn:
    report.warn("settle")
  phys = new.physics.copy()
  sl = state.world.state_slices
  phys[:, sl["qvel"]] = 0.0
  return new.replace(physics=phys), report


def scene_from_data(model: mujoco.MjModel, data: mujoco.MjData, scene: Scene) -> Scene:
  """``scene`` (unbatched) with the object poses read from ``data`` (bodies ``obj{i}`` of ``model``)."""
  _check_scene(scene)
  n = scene.capacity
  pos = np.asarray(scene.pos, np.float64).copy()
  quat = np.asarray(scene.quat, np.float64).copy()
  for i in range(n):
    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"obj{i}")
    if j < 0:
      continue
    a = model.jnt_qposadr[j]
    pos[i] = data.qpos[a:a + 3]
    quat[i] = data.qpos[a + 3:a + 7]
  return scene.replace(pos=jnp.asarray(pos, jnp.float32), quat=jnp.asarray(quat, jnp.float32))


# ------------------------------------------------------------------------------------ MJX
def warp_available() -> bool:
  """Whether ``impl="warp"`` can run (warp-lang importable)."""
  return importlib.util.find_spec("warp") is not None


def resolve_impl(impl: str) -> str:
  """The MJX implementation ``impl`` stands for: ``"auto"`` is ``"warp"`` on a GPU when warp-lang is
  installed (much faster there on shelf worlds; BENCHMARKS.md, "Shelf physics"), else ``"jax"``; ``"jax"`` and
  ``"warp"`` are returned unchanged."""
  if impl == "auto":
    return "warp" if jax.default_backend() == "gpu" and warp_available() else "jax"
  return impl


def _check_impl(impl: str) -> str:
  if impl not in ("auto", "jax", "warp"):
    raise ValueError(f"impl must be 'auto', 'jax' or 'warp', got {impl!r}")
  impl = resolve_impl(impl)
  if impl == "warp" and not warp_available():
    raise ValueError("impl='warp' needs warp-lang (pip install 'msmem_jax[warp]' or 'mujoco-mjx[warp]'); "
                     "it is not installed")
  return impl


_MJX_MODELS: dict[tuple[int, str], tuple[SimWorld, object]] = {}
_MJX_STEPS: dict[tuple[int, str, int], tuple[SimWorld, object]] = {}


def mjx_host_model(world: SimWorld) -> mujoco.MjModel:
  """The C model MJX steps: the world's model without the NoSlip post-solver (MJX has none).

  With the default ``ModelConfig.noslip_always=False`` this is the world's model itself.
  """
  return _with_noslip(world.model, 0)


def mjx_model(world: SimWorld, impl: str = "jax"):
  """``mjx.put_model`` of the world's model (cached per world).

  MJX has no NoSlip solver: a model with ``noslip_iterations > 0`` is put without it (compare MJX with
  C on `mjx_host_model`).
  """
  from mujoco import mjx

  impl = _check_impl(impl)
  key = (id(world), impl)
  if key not in _MJX_MODELS or _MJX_MODELS[key][0] is not world:
    if len(_MJX_MODELS) > 8:
      _MJX_MODELS.clear()
    _MJX_MODELS[key] = (world, mjx.put_model(mjx_host_model(world), impl=impl))
  return _MJX_MODELS[key][1]


def mjx_data(state: SimState, impl: str = "jax"):
  """Batched ``mjx.Data`` ``(B, ...)`` of the state (removed objects parked, gripper parked)."""
  from mujoco import mjx

  impl = _check_impl(impl)
  state = park_removed(state)
  m = mjx_host_model(state.world)
  if impl == "warp":
    return _warp_data(state, m)
  return jax.tree.map(lambda *x: jnp.stack(x), *(mjx.put_data(m, d, impl=impl) for d in _forward_worlds(state, m)))


def _forward_worlds(state: SimState, m: mujoco.MjModel):
  """Yield, world by world, one `mujoco.MjData` of ``m`` set to the world's state with the gripper parked
  and zero controls, after `mj_forward` (the same object each time: read it before the next)."""
  d = mujoco.MjData(m)
  pp, pq = state.world.park_pose
  for i in range(state.batch_size):
    mujoco.mj_setState(m, d, state.physics[i], FULLPHYSICS)
    d.mocap_pos[:] = pp
    d.mocap_quat[:] = pq
    d.ctrl[:] = 0.0
    mujoco.mj_forward(m, d)
    yield d


def _warp_data(state: SimState, m: mujoco.MjModel):
  """Batched MJX-Warp data: ``vmap(make_data)`` filled with the worlds' C states.

  MJX-Warp batches implicitly: some of its fields (the contact buffer of ``naconmax`` contacts shared by
  all worlds, empty placeholders) carry no world axis, so per-world ``put_data`` results cannot simply be
  stacked. The state that `mjx.step` reads (time, qpos, qvel, act, mocap, ctrl, warm start) is copied in.
  """
  from mujoco import mjx

  b = state.batch_size
  w = state.world
  naconmax, njmax = w.caps.nconmax * b, w.caps.njmax
  fields = {k: [] for k in ("time", "qpos", "qvel", "act", "mocap_pos", "mocap_quat", "ctrl", "qacc_warmstart")}
  for d in _forward_worlds(state, m):
    for k, v in fields.items():
      v.append(np.array(getattr(d, k), np.float32))
  dx = jax.vmap(lambda _: mjx.make_data(m, impl="warp", naconmax=naconmax, njmax=njmax))(jnp.arange(b))
  return dx.replace(**{k: jnp.asarray(np.stack(v)).reshape(getattr(dx, k).shape) for k, v in fields.items()})


def make_mjx_step(mx, nstep: int):
  """A jitted ``(dx (B, ...)) -> (dx, max_active (B, ngroups))`` running ``nstep`` MJX steps per world.

  ``max_active`` is, per condim group of the MJX contact buffer, the largest number of active
  (penetrating or within margin) contacts seen over the steps — equal to the group's size means the
  buffer was full and MJX-JAX may have dropped contacts.
  """
  from mujoco import mjx

  groups = _condim_groups(mx)

  def one(d):
    def body(carry, _):
      d, peak = carry
      d = mjx.step(mx, d)
      return (d, jnp.maximum(peak, _active_counts(d, groups))), None

    peak0 = jnp.zeros((len(groups),), jnp.int32)
    (d, peak), _ = jax.lax.scan(body, (d, peak0), None, length=nstep)
    return d, peak

  return jax.jit(jax.vmap(one))


def _condim_groups(mx) -> tuple[tuple[int, int], ...]:
  """``(start, stop)`` of each condim group in the MJX-JAX contact buffer (empty for warp)."""
  dims = mjx_compat.contact_condims(mx)
  if dims is None:
    return ()
  out, start = [], 0
  for c in sorted(set(int(v) for v in dims)):
    n = int(np.sum(dims == c))
    out.append((start, start + n))
    start += n
  return tuple(out)


def _active_counts(d, groups):
  if not groups:
    return jnp.zeros((0,), jnp.int32)
  c = mjx_compat.jax_contacts(d)
  act = c.dist < c.includemargin
  return jnp.stack([jnp.sum(act[a:b]).astype(jnp.int32) for a, b in groups])


@dataclasses.dataclass(frozen=True)
class MjxReport:
  """MJX contact-capacity checks of one `mjx_rollout` (B worlds).

  Attributes:
    group_sizes: contact slots per condim group (MJX-JAX ``max_contact_points`` or the full count).
    peak_active: ``(B, G)`` most active contacts seen per group; equal to the size = overflow.
    contact_overflow: ``(B,)`` a group was full (MJX-JAX) or ``nacon`` reached ``naconmax`` (warp).
    pair_overflow: ``(B,)`` more geom pairs of one type group had overlapping bounding spheres at the
      end than ``max_geom_pairs`` lets through (contacts may be lost to the broad phase).
  """

  group_sizes: tuple[int, ...]
  peak_active: np.ndarray
  contact_overflow: np.ndarray
  pair_overflow: np.ndarray


def pair_overflow(world: SimWorld, state: SimState) -> np.ndarray:
  """``(B,)`` whether a geom-type group has more bounding-sphere-overlapping pairs than ``max_geom_pairs``."""
  cap = world.caps.max_geom_pairs
  b = state.batch_size
  if cap < 0 or len(world.pairs) == 0:
    return np.zeros(b, bool)
  m = world.model
  d = mujoco.MjData(m)
  types = np.sort(m.geom_type[world.pairs], axis=1)
  keys = types[:, 0] * 100 + types[:, 1]
  out = np.zeros(b, bool)
  for i in range(b):
    mujoco.mj_setState(m, d, state.physics[i], FULLPHYSICS)
    mujoco.mj_kinematics(m, d)
    p1, p2 = d.geom_xpos[world.pairs[:, 0]], d.geom_xpos[world.pairs[:, 1]]
    near = np.linalg.norm(p1 - p2, axis=1) < m.geom_rbound[world.pairs].sum(1)
    for k in np.unique(keys):
      if np.sum(near & (keys == k)) > cap:
        out[i] = True
  return out


def mjx_contact_overflow(world: SimWorld, mx, dx, peak) -> np.ndarray:
  """``(B,)`` whether MJX's contact buffer filled up during a `make_mjx_step` call returning ``(dx, peak)``.

  MJX-JAX: some condim group had all its slots active at some step. MJX-Warp (no groups): the contact
  buffer that all B worlds share reached ``naconmax`` (then every world is flagged).
  """
  b = int(np.shape(dx.qpos)[0])
  groups = _condim_groups(mx)
  if groups:
    return np.any(np.asarray(peak) >= np.asarray([e - a for a, e in groups])[None], axis=-1)
  nacon = mjx_compat.warp_contact_count(dx)
  if nacon is None:
    return np.zeros(b, bool)
  return np.broadcast_to(np.any(np.asarray(nacon) >= world.caps.nconmax * b), (b,)).copy()


def mjx_rollout(state: SimState, nstep: int, impl: str = "auto", warn: bool = True):
  """Step every world ``nstep`` times with MJX (``jit(vmap(scan(mjx.step)))``), gripper parked.

  Args:
    state: B worlds.
    nstep: steps (a new value recompiles; MJX-JAX on CPU compiles for ~1–2 min).
    impl: ``"auto"`` (default: MJX-Warp on a GPU when warp-lang is installed, else MJX-JAX; see
      `resolve_impl`), ``"jax"`` or ``"warp"`` (needs warp-lang).
    warn: emit a `PhysicsWarning` for overflow or objects leaving the shelf.

  Returns:
    ``(state, report, mjx_report)``: the new worlds (converted back to C state vectors; MJX-JAX runs
    in float32), the C-checked `PhysicsReport` of the end state, and the `MjxReport`.
  """
  impl = _check_impl(impl)
  w = state.world
  start = park_removed(state)
  mx = mjx_model(w, impl)
  dx = mjx_data(start, impl)
  key = (id(w), impl, int(nstep))
  if key not in _MJX_STEPS or _MJX_STEPS[key][0] is not w:
    if len(_MJX_STEPS) > 8:
      _MJX_STEPS.clear()
    _MJX_STEPS[key] = (w, make_mjx_step(mx, int(nstep)))
  fn = _MJX_STEPS[key][1]
  dx, peak = fn(dx)
  new = start.replace(physics=mjx_to_physics(w, dx))
  peak = np.asarray(peak)
  sizes = tuple(b - a for a, b in _condim_groups(mx))
  cover = mjx_contact_overflow(w, mx, dx, peak)
  pairs = pair_overflow(w, new)
  report = check_state(new, start, overflow=cover)
  mreport = MjxReport(sizes, peak, cover, pairs)
  if warn:
    report.warn(f"mjx_rollout(impl={impl!r})")
    if pairs.any():
      warnings.warn(f"mjx_rollout: worlds {np.flatnonzero(pairs).tolist()} have more near geom pairs than "
                    f"max_geom_pairs={w.caps.max_geom_pairs}; raise ModelConfig.pairs_per_object",
                    PhysicsWarning, stacklevel=2)
  return new, report, mreport


def mjx_to_physics(world: SimWorld, dx) -> np.ndarray:
  """FULLPHYSICS vectors ``(B, nstate)`` of a batched ``mjx.Data``."""
  m = world.model
  b = np.asarray(dx.qpos).shape[0]
  phys = np.zeros((b, world.nstate))
  sl = world.state_slices
  phys[:, sl["time"]] = np.asarray(dx.time, np.float64).reshape(b, 1)
  phys[:, sl["qpos"]] = np.asarray(dx.qpos, np.float64)
  phys[:, sl["qvel"]] = np.asarray(dx.qvel, np.float64)
  if m.na:
    phys[:, sl["act"]] = np.asarray(dx.act, np.float64)
  return phys
