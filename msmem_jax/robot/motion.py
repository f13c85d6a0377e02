r"""The robot's two manipulation motions as keyframes: the push path and the grasp path.

One builder per motion, array-generic (``xp=numpy`` on the host, float64, for a robot driver or the
simulator; ``xp=jax.numpy`` inside jitted planners for swept volumes and collision checks), so the path the
planner reasons about is the path the robot executes (`msmem_jax.sim.skills` runs exactly these keyframes).

* **Push** (MEM's push, mem_reference §3.1): a straight horizontal segment of the fingertip centre at a
  fixed tool height, gripper closed and pointing into the shelf (+y, `push_rotation`), no yaw. The tool
  enters above the start point (``push_approach="above"``: in at transit height with the tool below the
  ceiling, down, push, up, out) or at push height from the front (``"front"``: in along the start's y line,
  push, then the same path back). `push_waypoints` gives the grasp-frame origins of the path's corners and
  the speed of each segment.
* **Grasp**: open the fingers at the entry pose E in front of the shelf (every tool point
  ``front_clearance`` before its front), move straight along +y to the pre-grasp pose
  (``pregrasp_distance`` back along −a), approach along +a, close, lift by ``lift_height``, retract along −y
  to ``y = interior_lower.y − retract_distance`` (`grasp_keyframes`).

`SkillConfig` holds the motion's speeds and clearances (and the simulator's success thresholds, which a
robot driver reads the same way).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax._validate import check_fields, instance_or_default
from msmem_jax.robot.gripper import GripperSpec, gripper_extent, grasp_rotation
from msmem_jax.robot.workspace import ShelfSpec

__all__ = ["MAX_SAMPLE_SPACING", "GraspKeyframes", "GraspPose", "SkillConfig", "grasp_keyframes", "push_rotation", "push_segment_speeds",
           "push_waypoints"]

#: Swept volumes of executed paths sample them at most ``½ min(voxel, MAX_SAMPLE_SPACING)`` apart (metres).
MAX_SAMPLE_SPACING = 0.008


@dataclasses.dataclass(frozen=True)
class SkillConfig:
  """Speeds, clearances and success thresholds of the skills.

  Attributes:
    transit_speed: m/s of moves in free space (entering / leaving the shelf).
    push_speed: m/s along the push segment (and the descent onto its start).
    approach_speed: m/s of the final grasp approach and the lift.
    retract_speed: m/s of the retraction with a grasped object.
    close_time, open_time: seconds to close / open the fingers.
    hold_time: seconds to hold still after closing and after the retraction.
    settle_time: seconds the scene settles with the gripper parked after the skill.
    push_approach: ``"above"`` or ``"front"`` (see the module docstring).
    ceiling_clearance: gap (metres) between the gripper's top and the shelf ceiling in transit.
    front_clearance: gap between the gripper and the shelf front at entry/exit.
    pregrasp_distance: standoff along −a before the final grasp approach.
    open_margin: extra opening (metres) over ``grasp.width`` during the approach.
    lift_height: how far (metres) a grasped object is lifted before the retraction.
    retract_distance: how far in front of the shelf (−y) the grasp centre is retracted.
    record_every: physics steps between recorded states (finger opening of the swept volume).
    move_threshold: displacement (metres) from which an object counts as moved.
  """

  transit_speed: float = 0.25
  push_speed: float = 0.10
  approach_speed: float = 0.08
  retract_speed: float = 0.15
  close_time: float = 0.6
  open_time: float = 0.3
  hold_time: float = 0.25
  settle_time: float = 0.5
  push_approach: str = "above"
  ceiling_clearance: float = 0.01
  front_clearance: float = 0.02
  pregrasp_distance: float = 0.08
  open_margin: float = 0.01
  lift_height: float = 0.02
  retract_distance: float = 0.30
  record_every: int = 5
  move_threshold: float = 0.005

  def __post_init__(self):
    check_fields(self, positive=("transit_speed", "push_speed", "approach_speed", "retract_speed", "close_time",
                                 "open_time"),
                 non_negative=("hold_time", "settle_time", "ceiling_clearance", "front_clearance", "pregrasp_distance",
                               "open_margin", "lift_height", "retract_distance", "move_threshold"))
    if self.push_approach not in ("above", "front"):
      raise ValueError(f"SkillConfig.push_approach must be 'above' or 'front', got {self.push_approach!r}")
    if int(self.record_every) < 1:
      raise ValueError(f"SkillConfig.record_every must be a positive integer, got {self.record_every!r}")


@struct.dataclass
class GraspPose:
  """A parallel-jaw grasp as the robot executes it: grasp-frame origin, rotation and opening, with any leading
  batch shape ``L``. The planner's grasp candidates and the simulator's `execute_grasp` share this type.

  Attributes:
    pos: ``L + (3,)`` grasp-frame origin (metres): the point midway between the finger pads at closure.
    rot: ``L + (3, 3)`` rotation ``[b, a × b, a]`` (columns): ``a`` the approach (the gripper moves along +a into
      the object, the fingertips point along it), ``b`` ⟂ a the closing direction (finger to finger).
    width: ``L`` opening before closing (metres, within ``[0, max_width]``).
    clipped: ``L`` bool, the requested width lay outside ``[0, max_width]`` and was clipped.
  """

  pos: jax.Array
  rot: jax.Array
  width: jax.Array
  clipped: jax.Array

  @property
  def baseline(self) -> jax.Array:
    return self.rot[..., :, 0]

  @property
  def approach(self) -> jax.Array:
    return self.rot[..., :, 2]

  @classmethod
  def create(cls, center, approach, baseline, width, max_width: float = 0.085) -> "GraspPose":
    """Validated pose(s) from raw vectors (unbatched ``(3,)`` or batched ``(B, 3)``): ``approach`` normalised,
    ``baseline`` orthogonalised against it and normalised (`grasp_rotation`).

    Raises:
      ValueError: wrong shapes, non-finite values, zero/parallel directions, or ``width`` outside
        ``[0, max_width]``.
    """
    c = np.asarray(center, np.float64)
    if c.shape[-1:] != (3,) or c.ndim not in (1, 2):
      raise ValueError(f"center must have shape (3,) or (B, 3), got {c.shape}")
    c2 = c.reshape(-1, 3)
    b = c2.shape[0]
    vecs = {}
    for name, v in (("approach", approach), ("baseline", baseline)):
      v = np.asarray(v, np.float64)
      if v.shape not in ((3,), (b, 3)):
        raise ValueError(f"{name} must have shape (3,) or ({b}, 3), got {v.shape}")
      vecs[name] = np.broadcast_to(v, (b, 3))
    a, bl = vecs["approach"], vecs["baseline"]
    w = np.asarray(width, np.float64)
    if w.shape not in ((), (b,)):
      raise ValueError(f"width must be a scalar or shape ({b},), got {w.shape}")
    w = np.broadcast_to(w, (b,)).copy()
    if not np.all(np.isfinite(c2)):
      raise ValueError(f"center must be finite, got {c.tolist()}")
    if not np.all(np.isfinite(w)) or np.any(w < 0) or np.any(w > max_width + 1e-9):
      raise ValueError(f"width must lie in [0, {max_width}] m, got {w.tolist()}")
    rots = np.stack([grasp_rotation(a[i], bl[i]) for i in range(b)])
    out = cls(jnp.asarray(c2, jnp.float32), jnp.asarray(rots, jnp.float32), jnp.asarray(w, jnp.float32),
              jnp.zeros((b,), bool))
    if c.ndim == 1:
      out = jax.tree.map(lambda x: x[0], out)
    return out


def _resolve(shelf, gripper, skill):
  return (instance_or_default("shelf", shelf, ShelfSpec), instance_or_default("gripper", gripper, GripperSpec),
          instance_or_default("skill", skill, SkillConfig))


# ------------------------------------------------------------------------------------------- push
def push_rotation() -> np.ndarray:
  """Grasp-frame rotation of every push: approach +y (into the shelf), closing axis +x, no yaw."""
  return grasp_rotation((0.0, 1.0, 0.0), (1.0, 0.0, 0.0))


def push_segment_speeds(skill: SkillConfig) -> tuple[float, ...]:
  """Speed (m/s) of each segment of `push_waypoints` for ``skill.push_approach``."""
  if skill.push_approach == "above":
    return (skill.transit_speed, skill.push_speed, skill.push_speed, skill.push_speed, skill.transit_speed)
  return (skill.push_speed,) * 4


def push_waypoints(start_xy, end_xy, height, shelf: ShelfSpec | None = None, gripper: GripperSpec | None = None,
                   skill: SkillConfig | None = None, xp=np):
  """Grasp-frame origins ``(W, 3)`` of the push path's corners (rotation `push_rotation` throughout).

  Args:
    start_xy, end_xy: ``(2,)`` fingertip-centre x, y of the push segment (metres).
    height: fingertip-centre z (scalar).
    shelf, gripper, skill: the workspace, the gripper geometry and the motion's clearances (defaults: the
      default `ShelfSpec`, `GripperSpec`, `SkillConfig`).
    xp: ``numpy`` (host, float64) or ``jax.numpy`` (traceable).

  Segment ``k`` (from waypoint ``k`` to ``k + 1``) runs at `push_segment_speeds` ``[k]``.
  """
  shelf, gripper, skill = _resolve(shelf, gripper, skill)
  rot = push_rotation()
  _, emax = gripper_extent(gripper, rot, 0.0)  # the pose is fixed, so this is host arithmetic
  lo, hi = np.asarray(shelf.interior_lower, np.float64), np.asarray(shelf.interior_upper, np.float64)
  tip = xp.asarray(gripper.tip_z * rot[:, 2])  # grasp origin → fingertip centre
  y_out = float(lo[1] - skill.front_clearance - emax[1])  # origin y with the whole tool in front of the shelf
  z_top = float(hi[2] - skill.ceiling_clearance - emax[2])  # origin z with the tool below the ceiling
  s = xp.stack([start_xy[0], start_xy[1], height]) - tip
  e = xp.stack([end_xy[0], end_xy[1], height]) - tip
  z_up = xp.maximum(z_top, s[2])
  y_out = xp.asarray(y_out, s.dtype)
  if skill.push_approach == "above":
    pts = [xp.stack([s[0], y_out, z_up]), xp.stack([s[0], s[1], z_up]), s, e, xp.stack([e[0], e[1], z_up]),
           xp.stack([e[0], y_out, z_up])]
  else:
    pts = [xp.stack([s[0], y_out, s[2]]), s, e, s, xp.stack([s[0], y_out, s[2]])]
  return xp.stack(pts)


# ------------------------------------------------------------------------------------------ grasp
@struct.dataclass
class GraspKeyframes:
  """Grasp-frame origins of the grasp path (leading batch axes allowed; the rotation is the grasp's).

  Attributes:
    entry: ``(..., 3)`` start, in front of the shelf (fingers open here).
    pre: ``(..., 3)`` pre-grasp pose.
    grasp: ``(..., 3)`` grasp pose (fingers close here).
    lifted: ``(..., 3)`` after the lift.
    retracted: ``(..., 3)`` end of the retraction.
    w_open: ``(...)`` opening on the way in; w_final: ``(...)`` opening from the closure on.
  """

  entry: jax.Array
  pre: jax.Array
  grasp: jax.Array
  lifted: jax.Array
  retracted: jax.Array
  w_open: jax.Array
  w_final: jax.Array


def grasp_keyframes(pos, rot, width, shelf: ShelfSpec | None = None, gripper: GripperSpec | None = None,
                    skill: SkillConfig | None = None, final_width=None, xp=np, forearm: bool = True) -> GraspKeyframes:
  """Keyframes of one grasp's path: ``pos (3,)`` grasp-frame origin, ``rot (3, 3)`` [b, a × b, a], ``width``.

  Args:
    pos, rot, width: the grasp pose and opening.
    shelf, gripper, skill: the workspace, the gripper geometry and the motion (``open_margin``,
      ``pregrasp_distance``, ``front_clearance``, ``lift_height``, ``retract_distance``).
    final_width: the opening from the closure on (default ``width``, where the fingers meet the object;
      clipped to ``[0, w_open]``).
    xp: ``numpy`` (host, float64) or ``jax.numpy`` (traceable).
    forearm: whether the entry clearance counts the forearm proxy.
  """
  shelf, gripper, skill = _resolve(shelf, gripper, skill)
  pos, rot, width = xp.asarray(pos), xp.asarray(rot), xp.asarray(width)
  w_open = xp.clip(width + skill.open_margin, 0.0, gripper.max_width)
  a = rot[:, 2]
  pre = pos - skill.pregrasp_distance * a
  _, emax = gripper_extent(gripper, rot, w_open, xp, forearm)
  y_entry = xp.minimum(pre[1], shelf.interior_lower[1] - skill.front_clearance - emax[1])
  entry = xp.stack([pre[0], y_entry, pre[2]])
  lifted = pos + xp.asarray([0.0, 0.0, skill.lift_height])
  retracted = xp.stack([lifted[0], xp.asarray(shelf.interior_lower[1] - skill.retract_distance, lifted.dtype),
                        lifted[2]])
  w_final = xp.clip(width if final_width is None else xp.asarray(final_width), 0.0, w_open)
  return GraspKeyframes(entry, pre, pos, lifted, retracted, w_open, w_final)
