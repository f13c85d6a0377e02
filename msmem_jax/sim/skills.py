"""Manipulation skills as kinematic gripper trajectories on C MuJoCo: pushes and grasps.

The gripper (`msmem_jax.robot.GripperSpec`, Robotiq 2F-85 dimensions) is driven kinematically: a mocap target
follows the planned path and a stiff weld drags the (gravity-compensated) gripper body along, so it
pushes whatever is in the way, as a position-controlled arm would, and its contacts carry friction so it
can lift what it grasps; the fingers are position-controlled slides with a force limit. The forearm
proxy is a pure mocap capsule. Each skill:

1. builds a piecewise-linear path of grasp-frame poses and finger-opening commands per world, entering
   from outside the shelf (y < interior front), through the keyframes the planner uses too
   (`msmem_jax.robot.push_waypoints`, `msmem_jax.robot.grasp_keyframes`);
2. runs it with ``mujoco.rollout`` on all B worlds at once (threads), recording the finger opening;
3. decides success, removes a grasped object from the scene, parks the gripper and lets the scene
   settle;
4. rasterises the swept volume of gripper + forearm over the path into a `GridSpec` grid.

* `execute_push` — MEM's push (mem_reference.md §3.1): a straight horizontal segment of the fingertip
  centre at a fixed tool height, gripper closed and pointing into the shelf (+y), no yaw. The tool enters
  above the start point (``push_approach="above"``: in at transit height, down, push, up, out) or at
  push height from the front (``"front"``: in along the start's y line, push, then the path reversed as
  MEM does).
* `execute_grasp` — approach along ``a`` to the grasp centre with the fingers open, close along ``b``,
  lift, retract out of the shelf towards −y. A grasp succeeds when an object is held between both
  fingers, lifted above its start height and entirely out of the shelf; it is then removed from the
  scene (``valid = False``). From the start of the finger closing to the end of the path the physics
  runs C MuJoCo's NoSlip solver (``ModelConfig.noslip_iterations``), which keeps the object from slowly
  slipping out of the soft-contact grip; every other step (approach, pushes, settling) runs without it.

The gripper never collides with the shelf boards (it is kinematic); paths that cut through a board are
flagged in `SkillResult.shelf_hit` (the planner should reject them from the swept volume).
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from msmem_jax.geometry.grid import GridSpec
from msmem_jax.robot.gripper import GripperSpec, gripper_primitives, rasterize_gripper
from msmem_jax.robot.motion import (MAX_SAMPLE_SPACING, GraspPose, SkillConfig, grasp_keyframes, push_rotation,
                                    push_segment_speeds, push_waypoints)
from msmem_jax.sim import mjcf
from msmem_jax.sim import physics as phys
from msmem_jax.sim.physics import SimState

# `GraspPose`, `SkillConfig` and `rasterize_gripper` are the robot's (`msmem_jax.robot`), re-exported for callers here.
__all__ = ["GraspPose", "SkillConfig", "SkillResult", "execute_grasp", "execute_push", "rasterize_gripper"]


@dataclasses.dataclass(frozen=True)
class SkillResult:
  """Outcome of a skill on B worlds.

  Attributes:
    state: the worlds after the skill and the settling (gripper parked, grasped objects removed).
    success: ``(B,)`` push: some object moved, none left the shelf, the path missed the shelf boards;
      grasp: an object was held, lifted and retracted out of the shelf (and was removed).
    held: ``(B,)`` slot of the removed object (−1: none).
    moved: ``(B, N)`` objects displaced by more than ``move_threshold`` (removed objects excluded).
    shelf_hit: ``(B,)`` the gripper/forearm path cut through a shelf board.
    swept: ``(B, nx, ny, nz)`` bool swept volume of gripper + forearm (None without a grid).
    report: `PhysicsReport` of the final state (objects left in the scene).
    trajectory: ``(B, T, nstate)`` physics states recorded every ``record_every`` steps of the path.
    trajectory_time: ``(T,)`` their times (seconds from the start of the path).
  """

  state: SimState
  success: np.ndarray
  held: np.ndarray
  moved: np.ndarray
  shelf_hit: np.ndarray
  swept: np.ndarray | None
  report: phys.PhysicsReport
  trajectory: np.ndarray
  trajectory_time: np.ndarray

  @property
  def scene(self):
    """The batched `Scene` after the skill."""
    return self.state.scene()


# ------------------------------------------------------------------------------ trajectories
@dataclasses.dataclass
class _Path:
  """A piecewise-linear path of keyframes: times, grasp-frame positions, rotations, width commands.

  ``noslip_from``: path time from which the gripper may hold an object (the fingers start closing), so
  the physics runs NoSlip (`physics.SimWorld.noslip_model`) to the end of the path; None: never.
  """

  t: list
  pos: list
  rot: list
  width: list
  noslip_from: float | None = None

  @classmethod
  def start(cls, pos, rot, width) -> "_Path":
    return cls([0.0], [np.asarray(pos, np.float64)], [np.asarray(rot, np.float64)], [float(width)])

  def move(self, pos, speed: float, width: float | None = None, rot=None, min_time: float = 0.0) -> "_Path":
    pos = np.asarray(pos, np.float64)
    rot = self.rot[-1] if rot is None else np.asarray(rot, np.float64)
    w = self.width[-1] if width is None else float(width)
    dist = float(np.linalg.norm(pos - self.pos[-1]))
    ang = _rot_angle(self.rot[-1].T @ rot)
    dur = max(dist / speed, ang / 1.0, min_time)
    if dur <= 0.0:
      return self
    self.t.append(self.t[-1] + dur)
    self.pos.append(pos)
    self.rot.append(rot)
    self.width.append(w)
    return self

  def wait(self, duration: float, width: float | None = None) -> "_Path":
    return self.move(self.pos[-1], 1.0, width=width, min_time=duration)

  @property
  def duration(self) -> float:
    return self.t[-1]

  def sample(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions ``(T, 3)``, rotations ``(T, 3, 3)`` and width commands ``(T,)`` at ``times``."""
    t = np.asarray(self.t)
    times = np.clip(np.asarray(times, np.float64), 0.0, t[-1])
    seg = np.clip(np.searchsorted(t, times, side="right") - 1, 0, len(t) - 2) if len(t) > 1 else np.zeros(len(times), int)
    if len(t) == 1:
      return (np.repeat(self.pos[0][None], len(times), 0), np.repeat(self.rot[0][None], len(times), 0),
              np.full(len(times), self.width[0]))
    t0, t1 = t[seg], t[seg + 1]
    u = np.where(t1 > t0, (times - t0) / np.maximum(t1 - t0, 1e-12), 1.0)
    P = np.stack(self.pos)
    W = np.asarray(self.width)
    pos = P[seg] + u[:, None] * (P[seg + 1] - P[seg])
    width = W[seg] + u * (W[seg + 1] - W[seg])
    rot = np.stack([_slerp(self.rot[s], self.rot[s + 1], ui) for s, ui in zip(seg, u)])
    return pos, rot, width


def _rot_angle(r: np.ndarray) -> float:
  return float(np.arccos(np.clip(0.5 * (np.trace(r) - 1.0), -1.0, 1.0)))


def _slerp(r0: np.ndarray, r1: np.ndarray, u: float) -> np.ndarray:
  rel = r0.T @ r1
  ang = _rot_angle(rel)
  if ang < 1e-9:
    return r0
  q = mjcf.mat_to_quat(rel)
  axis = q[1:] / max(np.linalg.norm(q[1:]), 1e-12)
  k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
  a = u * ang
  return r0 @ (np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k)


def _push_path(world: phys.SimWorld, cfg: SkillConfig, start_xy, end_xy, height) -> _Path:
  """Grasp-frame path of a push: the fingertip centre runs ``start → end`` at ``height`` (`robot.push_waypoints`)."""
  wp = push_waypoints(np.asarray(start_xy, np.float64), np.asarray(end_xy, np.float64), np.float64(height),
                      world.shelf, world.config.gripper, cfg)
  p = _Path.start(wp[0], push_rotation(), 0.0)
  for point, speed in zip(wp[1:], push_segment_speeds(cfg)):
    p.move(point, speed)
  return p


def _grasp_path(world: phys.SimWorld, cfg: SkillConfig, center, rot, width) -> tuple[_Path, float]:
  """Path of a grasp through its `robot.grasp_keyframes`; also returns the time the lift starts."""
  k = grasp_keyframes(np.asarray(center, np.float64), np.asarray(rot, np.float64), float(width), world.shelf,
                      world.config.gripper, cfg)
  w_open = float(k.w_open)
  p = _Path.start(k.entry, rot, 0.0)
  p.wait(cfg.open_time, width=w_open)
  p.move(k.pre, cfg.transit_speed)
  p.move(k.grasp, cfg.approach_speed)
  p.noslip_from = p.duration
  p.wait(cfg.close_time, width=0.0)
  p.wait(cfg.hold_time)
  p.move(k.lifted, cfg.approach_speed)
  t_lift = p.duration
  p.move(k.retracted, cfg.retract_speed)
  p.wait(cfg.hold_time)
  return p, t_lift


def _run_paths(state: SimState, paths: list[_Path], cfg: SkillConfig, nthread: int | None):
  """Roll the B paths out (padded to the longest); returns the end state and recorded states."""
  w = state.world
  dt = w.model.opt.timestep
  nstep = int(math.ceil(max(p.duration for p in paths) / dt)) + 1
  b = state.batch_size
  times = (np.arange(nstep) + 1) * dt
  nm = w.model.nmocap
  mp = np.zeros((b, nstep, nm, 3))
  mq = np.zeros((b, nstep, nm, 4))
  pp, pq = w.park_pose
  mp[:], mq[:] = pp, pq
  ctrl = np.zeros((b, nstep, w.model.nu))
  # NoSlip from the start of the finger closing on (step j runs from time j dt to (j + 1) dt)
  noslip = np.stack([(times >= p.noslip_from - 1e-9) if p.noslip_from is not None
                     else np.zeros(nstep, bool) for p in paths])
  lay = w.layout
  for i, p in enumerate(paths):
    pos, rot, width = p.sample(times)
    mp[i, :, lay.gripper_mocap] = pos
    mq[i, :, lay.gripper_mocap] = np.stack([mjcf.mat_to_quat(r) for r in rot])
    mp[i, :, lay.forearm_mocap] = pos + rot @ np.array([0.0, 0.0, w.config.gripper.wrist_end])
    mq[i, :, lay.forearm_mocap] = (1.0, 0.0, 0.0, 0.0)
    ctrl[i, :, lay.grip_actuator] = width
  # Start with the gripper body already at the path's first pose (a teleport outside the shelf).
  start = phys.place_gripper(state, np.stack([p.pos[0] for p in paths]), np.stack([p.rot[0] for p in paths]),
                             np.array([p.width[0] for p in paths]))
  end, report, rec = phys.rollout(start, nstep, mp, mq, ctrl, nthread=nthread, record_every=cfg.record_every,
                                  warn=False, noslip=noslip)
  rec_t = (np.arange(rec.shape[1]) + 1) * cfg.record_every * dt
  rec_t = np.minimum(rec_t, nstep * dt)
  return end, rec, rec_t, report.contact_overflow


def _finger_width(world: phys.SimWorld, rec: np.ndarray) -> np.ndarray:
  q = rec[..., world.state_slices["qpos"]]
  return q[..., world.layout.finger_qpos[0]] + q[..., world.layout.finger_qpos[1]]


def _park_gripper(state: SimState) -> SimState:
  return phys.place_gripper(state)


def _broadcast_state(state: SimState, b: int, name: str) -> SimState:
  if state.batch_size == b:
    return state
  if state.batch_size == 1:
    return phys.SimState(state.world, np.repeat(state.physics, b, 0), np.repeat(state.valid, b, 0))
  raise ValueError(f"{name} has batch size {b} but the state has {state.batch_size} worlds")


def _require_gripper(state: SimState) -> None:
  if not state.world.layout.has_gripper:
    raise ValueError("state: the world has no gripper (build it with ModelConfig(gripper=GripperSpec()))")


def _finish(state0: SimState, end: SimState, paths, rec, rec_t, grid, cfg, nthread, held, success, overflow):
  """Park the gripper, remove held objects, settle, and assemble the `SkillResult`."""
  w = state0.world
  valid = end.valid.copy()
  for i, s in enumerate(held):
    if s >= 0 and success[i]:
      valid[i, s] = False
  after = _park_gripper(end.replace(valid=valid))
  nsettle = int(round(cfg.settle_time / w.model.opt.timestep))
  after, report = phys.rollout(after, nsettle, nthread=nthread, warn=False)
  report = phys.check_state(after, state0.replace(valid=state0.valid & valid),
                            overflow=report.contact_overflow | overflow)
  disp = np.linalg.norm(np.nan_to_num(after.object_pos() - state0.object_pos()), axis=-1)
  moved = (disp > cfg.move_threshold) & valid & state0.valid
  widths = _finger_width(w, rec)
  swept = None
  hit = np.zeros(state0.batch_size, bool)
  spec = w.config.gripper
  lo_b, hi_b = w.shelf.boxes()
  for i, p in enumerate(paths):
    ts = _sample_times(p, grid.voxel_size if grid is not None else 0.01, spec)
    pos, rot, _ = p.sample(ts)
    width = np.interp(ts, np.r_[0.0, rec_t], np.r_[widths[i, 0], widths[i]])
    hit[i] = _hits_boxes(spec, pos, rot, width, lo_b, hi_b)
    if grid is not None:
      if swept is None:
        swept = np.zeros((state0.batch_size,) + tuple(grid.shape), bool)
      swept[i] = rasterize_gripper(grid, pos, rot, width, spec)
  return after, report, moved, hit, swept


def _sample_times(p: _Path, voxel: float, spec: GripperSpec) -> np.ndarray:
  """Times along the path with motion ≤ ½ min(voxel, `robot.MAX_SAMPLE_SPACING`) between samples."""
  step = 0.5 * min(voxel, MAX_SAMPLE_SPACING)
  lever = spec.reach  # farthest point from the origin (for rotations)
  out = [0.0]
  for k in range(len(p.t) - 1):
    dist = np.linalg.norm(p.pos[k + 1] - p.pos[k]) + lever * _rot_angle(p.rot[k].T @ p.rot[k + 1])
    dist += abs(p.width[k + 1] - p.width[k])
    n = max(1, int(math.ceil(dist / step)))
    out.extend(np.linspace(p.t[k], p.t[k + 1], n + 1)[1:].tolist())
  return np.asarray(out)


# ------------------------------------------------------------------------------------ skills
def execute_push(state: SimState, start_xy, end_xy, height, config: SkillConfig | None = None,
                 grid: GridSpec | None = None, nthread: int | None = None, warn: bool = True) -> SkillResult:
  """Push along the segment ``start_xy → end_xy`` (fingertip centre) at tool height ``height``.

  Args:
    state: B worlds (or one, broadcast to the batch of the push arguments); needs a gripper.
    start_xy, end_xy: ``(2,)`` or ``(B, 2)`` world x, y of the segment (metres).
    height: scalar or ``(B,)`` world z of the fingertip centre (MEM: ≈ 6 cm above the floor).
    config: speeds and thresholds.
    grid: voxel grid of the swept volume (None: not computed).
    nthread: C MuJoCo threads.
    warn: emit a `physics.PhysicsWarning` for contact overflow or objects that left the shelf.

  Returns:
    A `SkillResult`; ``held`` is −1.

  Raises:
    ValueError: wrong shapes, non-finite values, or ``height`` outside the shelf interior.
  """
  cfg = config or SkillConfig()
  _require_gripper(state)
  s = np.asarray(start_xy, np.float64)
  e = np.asarray(end_xy, np.float64)
  if s.shape[-1:] != (2,) or s.ndim > 2:
    raise ValueError(f"start_xy must have shape (2,) or (B, 2), got {s.shape}")
  if e.shape[-1:] != (2,) or e.ndim > 2:
    raise ValueError(f"end_xy must have shape (2,) or (B, 2), got {e.shape}")
  b = max(s.reshape(-1, 2).shape[0], e.reshape(-1, 2).shape[0], np.size(height), state.batch_size)
  try:
    s = np.broadcast_to(s.reshape(-1, 2), (b, 2))
    e = np.broadcast_to(e.reshape(-1, 2), (b, 2))
    h = np.broadcast_to(np.asarray(height, np.float64).reshape(-1), (b,))
  except ValueError:
    raise ValueError(f"start_xy {np.shape(start_xy)}, end_xy {np.shape(end_xy)}, height {np.shape(height)} and "
                     f"the state's {state.batch_size} worlds do not broadcast to one batch") from None
  if not (np.all(np.isfinite(s)) and np.all(np.isfinite(e)) and np.all(np.isfinite(h))):
    raise ValueError("start_xy, end_xy and height must be finite")
  lo, hi = state.world.shelf.interior_lower, state.world.shelf.interior_upper
  if np.any(h < lo[2]) or np.any(h > hi[2]):
    raise ValueError(f"height must lie inside the shelf interior z ∈ [{lo[2]}, {hi[2]}], got {h.tolist()}")
  state = _broadcast_state(state, b, "start_xy")
  state = phys.park_removed(state)
  paths = [_push_path(state.world, cfg, s[i], e[i], h[i]) for i in range(b)]
  end, rec, rec_t, overflow = _run_paths(state, paths, cfg, nthread)
  held = np.full(b, -1)
  after, report, moved, hit, swept = _finish(state, end, paths, rec, rec_t, grid, cfg, nthread, held,
                                             np.zeros(b, bool), overflow)
  success = moved.any(-1) & ~report.left_shelf.any(-1) & ~hit
  if warn:
    report.warn("execute_push")
  return SkillResult(after, success, held, moved, hit, swept, report, rec, rec_t)


def execute_grasp(state: SimState, grasp: GraspPose, config: SkillConfig | None = None,
                  grid: GridSpec | None = None, nthread: int | None = None, warn: bool = True) -> SkillResult:
  """Execute grasp(s): approach along ``a``, close along ``b``, lift, retract out of the shelf (−y).

  Args:
    state: B worlds (or one, broadcast to the grasp batch); needs a gripper.
    grasp: a `robot.GraspPose` (unbatched or batched ``(B, ...)``; from raw vectors: `GraspPose.create`).
    config: speeds and thresholds.
    grid: voxel grid of the swept volume (None: not computed).
    nthread: C MuJoCo threads.
    warn: emit a `physics.PhysicsWarning` for contact overflow or objects (other than the removed one)
      that left the shelf.

  Returns:
    A `SkillResult`: ``success`` per world, ``held`` the removed object's slot.
  """
  cfg = config or SkillConfig()
  _require_gripper(state)
  spec = state.world.config.gripper
  c = np.asarray(grasp.pos, np.float64).reshape(-1, 3)
  rot = np.asarray(grasp.rot, np.float64).reshape(-1, 3, 3)
  width = np.asarray(grasp.width, np.float64).reshape(-1)
  if not (len(c) == len(rot) == len(width)):
    raise ValueError(f"grasp fields must share a batch size, got center {c.shape}, width {width.shape}")
  if np.any(width > spec.max_width + 1e-9) or np.any(width < 0):
    raise ValueError(f"grasp.width must lie in [0, {spec.max_width}], got {width.tolist()}")
  b = max(len(c), state.batch_size)
  if len(c) == 1 and b > 1:
    c, rot, width = np.repeat(c, b, 0), np.repeat(rot, b, 0), np.repeat(width, b, 0)
  state = _broadcast_state(state, b, "grasp")
  state = phys.park_removed(state)
  built = [_grasp_path(state.world, cfg, c[i], rot[i], width[i]) for i in range(b)]
  paths = [p for p, _ in built]
  end, rec, rec_t, overflow = _run_paths(state, paths, cfg, nthread)
  held, success = _held_objects(state, end)
  after, report, moved, hit, swept = _finish(state, end, paths, rec, rec_t, grid, cfg, nthread, held, success,
                                             overflow)
  if warn:
    report.warn("execute_grasp")
  return SkillResult(after, success, np.where(success, held, -1), moved, hit, swept, report, rec, rec_t)


def _held_objects(start: SimState, end: SimState) -> tuple[np.ndarray, np.ndarray]:
  """Slot held between both fingers at the end of the path, and whether it is out of the shelf.

  Out of the shelf: every vertex in front of the interior (y < front) and above the floor's top (it was
  lifted clear and has not slipped down).
  """
  w = end.world
  m = w.model
  d = mujoco.MjData(m)
  left = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{g}_left") for g in ("pad", "link")}
  right = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{g}_right") for g in ("pad", "link")}
  slot_of = {int(g): s for s, g in enumerate(w.layout.geom) if g >= 0}
  lo = np.asarray(w.shelf.interior_lower)
  held = np.full(end.batch_size, -1)
  ok = np.zeros(end.batch_size, bool)
  for i in range(end.batch_size):
    mujoco.mj_setState(m, d, end.physics[i], phys.FULLPHYSICS)
    mujoco.mj_forward(m, d)
    touch_l, touch_r = set(), set()
    for c in d.contact[: d.ncon]:
      for ga, gb in ((int(c.geom1), int(c.geom2)), (int(c.geom2), int(c.geom1))):
        if ga in left and gb in slot_of:
          touch_l.add(slot_of[gb])
        if ga in right and gb in slot_of:
          touch_r.add(slot_of[gb])
    both = sorted(s for s in touch_l & touch_r if end.valid[i, s])
    if not both:
      continue
    s = both[0]
    held[i] = s
    g = w.layout.geom[s]
    verts = _geom_world_vertices(m, d, int(g), w.library.classes[int(w.class_id[s]) - 1])
    out = verts[:, 1].max() < lo[1]
    above = verts[:, 2].min() > lo[2]
    ok[i] = bool(out and above)
  return held, ok


def _geom_world_vertices(m, d, g: int, obj) -> np.ndarray:
  body = m.geom_bodyid[g]
  return d.xpos[body] + np.asarray(obj.vertices, np.float64) @ d.xmat[body].reshape(3, 3).T


# --------------------------------------------------------------------------------- swept volume
def _obb_aabb_overlap(c, r, h, lo, hi) -> np.ndarray:
  """Separating-axis test of oriented boxes (``c (S, 3)``, rotation columns ``r (S, 3, 3)``, halves
  ``h (S, 3)``) against one axis-aligned box ``[lo, hi]``; returns ``(S,)`` overlap flags."""
  bc, bh = 0.5 * (lo + hi), 0.5 * (hi - lo)
  eye = np.broadcast_to(np.eye(3), r.shape)
  cross = np.cross(eye[:, :, None, :], np.swapaxes(r, 1, 2)[:, None, :, :]).reshape(len(c), 9, 3)
  axes = np.concatenate([eye, np.swapaxes(r, 1, 2), cross], axis=1)  # (S, 15, 3)
  n = np.linalg.norm(axes, axis=-1, keepdims=True)
  axes = np.where(n > 1e-9, axes / np.maximum(n, 1e-12), 0.0)
  ra = np.abs(axes) @ bh
  rb = np.einsum("sak,sk->sa", np.abs(np.einsum("sai,sik->sak", axes, r)), h)
  t = np.einsum("sai,si->sa", axes, c - bc)
  sep = (np.abs(t) > ra + rb + 1e-12) & (n[..., 0] > 1e-9)
  return ~np.any(sep, axis=1)


def _hits_boxes(spec, pos, rot, width, lo_b, hi_b) -> bool:
  """Whether any gripper box or capsule (as its bounding OBB) overlaps a shelf board at any sample."""
  prims = [[] for _ in range(3)]
  for s in range(len(pos)):
    bc, br, bh, caps = gripper_primitives(spec, pos[s], rot[s], width[s])
    for c, r, h in zip(bc, br, bh):
      for lst, v in zip(prims, (c, r, h)):
        lst.append(v)
    for p0, p1, rad in caps:
      d = p1 - p0
      length = np.linalg.norm(d)
      z = d / max(length, 1e-12)
      x = np.cross(z, [1.0, 0, 0]) if abs(z[0]) < 0.9 else np.cross(z, [0, 1.0, 0])
      x /= np.linalg.norm(x)
      for lst, v in zip(prims, (0.5 * (p0 + p1), np.stack([x, np.cross(z, x), z], 1),
                                np.array([rad, rad, 0.5 * length + rad]))):
        lst.append(v)
  c, r, h = (np.stack(v) for v in prims)
  return any(bool(np.any(_obb_aabb_overlap(c, r, h, lo, hi))) for lo, hi in zip(lo_b, hi_b))
