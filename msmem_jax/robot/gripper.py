r"""The gripper's geometry: a parallel-jaw hand with Robotiq 2F-85 dimensions, its wrist and a forearm proxy.

Everything the planner needs to know about the hand, and nothing about how a simulator drives it (servo
gains, masses and frictions are `msmem_jax.sim.mjcf.GripperDrive`). The grasp frame has its origin midway
between the finger pads, z along the approach ``a`` (towards the fingertips) and x along the closing
direction ``b``: rotation ``R = [b, a × b, a]`` (columns, `grasp_rotation`). The hand is boxes (two pads,
two finger links, the palm) and a wrist capsule, all rigid in the grasp frame except the fingers, which
sit at ``x = ±w/2`` for an opening ``w``; the forearm proxy is a capsule from the wrist end towards world
−y that keeps its world orientation (an arm reaching into the shelf from the front).

One description serves every consumer:

* `gripper_extent` — world-axis bounds of the whole tool at a pose (array-generic: numpy on the host for
  the simulator's path builder, ``jax.numpy`` inside jitted planners);
* `gripper_primitives` / `rasterize_gripper` — world boxes and capsules at a pose, and the host voxel
  rasteriser of a sampled path (the simulator's swept volume and the reference of the JAX swept volumes);
* `gripper_points` — static surface samples for the batched collision checks.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from msmem_jax._validate import check_fields, instance_or_default

__all__ = ["GripperSpec", "GripperPoints", "forearm_pose", "gripper_extent", "gripper_extent_points",
           "gripper_points", "gripper_primitives", "grasp_rotation", "rasterize_gripper"]


@dataclasses.dataclass(frozen=True)
class GripperSpec:
  """The gripper's geometry (Robotiq 2F-85 dimensions) in the grasp frame; all sizes are full extents (m).

  Attributes:
    max_width: stroke (finger opening) of the 2F-85.
    pad_size: finger pad ``(thickness x, width y, length z)`` — the 2F-85 pads are ≈ 22 × 38 mm.
    finger_size: the finger link behind each pad (towards the palm), same inner face as the pad.
    palm_size: the gripper base housing ``(x, y, z)``.
    wrist_radius, wrist_length: the wrist/tool-flange capsule behind the palm (along −z).
    forearm_radius, forearm_length: the forearm proxy capsule, from the wrist end towards −y (world).
  """

  max_width: float = 0.085
  pad_size: tuple[float, float, float] = (0.008, 0.022, 0.038)
  finger_size: tuple[float, float, float] = (0.014, 0.027, 0.050)
  palm_size: tuple[float, float, float] = (0.125, 0.065, 0.080)
  wrist_radius: float = 0.0375
  wrist_length: float = 0.09
  forearm_radius: float = 0.045
  forearm_length: float = 0.40

  def __post_init__(self):
    check_fields(self, positive=("max_width", "wrist_radius", "wrist_length", "forearm_radius", "forearm_length"),
                 sizes3=("pad_size", "finger_size", "palm_size"))

  @property
  def palm_z(self) -> tuple[float, float]:
    """``(bottom, top)`` z of the palm box in the grasp frame (the top faces the fingers)."""
    top = -0.5 * self.pad_size[2] - self.finger_size[2]
    return top - self.palm_size[2], top

  @property
  def wrist_end(self) -> float:
    """z (grasp frame) of the far end of the wrist capsule's axis, where the forearm proxy starts."""
    return self.palm_z[0] - self.wrist_length

  @property
  def tip_z(self) -> float:
    """z (grasp frame) of the fingertips."""
    return 0.5 * self.pad_size[2]

  @property
  def reach(self) -> float:
    """Distance from the grasp origin to the farthest tool point along the forearm (rotation lever arm)."""
    return self.forearm_length - self.wrist_end

  def finger_boxes(self) -> tuple[tuple[str, np.ndarray, np.ndarray], ...]:
    """``(name, centre, half)`` of one finger's boxes in its body frame, for the +x (right) finger.

    The finger body sits at ``x = +width/2`` (its inner pad face); the left finger is the mirror image.
    """
    pt, _, pl = self.pad_size
    ft, _, fl = self.finger_size
    return (("pad", np.array([0.5 * pt, 0.0, 0.0]), 0.5 * np.array(self.pad_size)),
            ("link", np.array([0.5 * ft, 0.0, -0.5 * pl - 0.5 * fl]), 0.5 * np.array(self.finger_size)))

  def palm_box(self) -> tuple[np.ndarray, np.ndarray]:
    """Grasp-frame ``(centre, half)`` of the palm box."""
    zb, zt = self.palm_z
    return np.array([0.0, 0.0, 0.5 * (zb + zt)]), 0.5 * np.array(self.palm_size)

  def boxes(self, width: float) -> tuple[np.ndarray, np.ndarray]:
    """All gripper boxes at opening ``width`` as grasp-frame ``(centres (M, 3), halves (M, 3))``."""
    w = float(np.clip(width, 0.0, self.max_width))
    cs, hs = [], []
    for sign in (-1.0, 1.0):
      for _, c, h in self.finger_boxes():
        cs.append(np.array([sign * (0.5 * w + c[0]), c[1], c[2]]))
        hs.append(h)
    pc, ph = self.palm_box()
    cs.append(pc)
    hs.append(ph)
    return np.array(cs), np.array(hs)

  def box_corners(self) -> tuple[np.ndarray, np.ndarray]:
    """Grasp-frame corners ``(C, 3)`` of all boxes with the fingers closed, and each corner's finger sign
    ``(C,)`` (−1 left, +1 right, 0 palm): at opening ``w`` a corner sits at ``corner + sign·(w/2)·x``."""
    cs, hs = self.boxes(0.0)
    signs8 = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T
    corners = (cs[:, None, :] + signs8[None] * hs[:, None, :]).reshape(-1, 3)
    finger = np.repeat(np.array([-1.0, -1.0, 1.0, 1.0, 0.0]), 8)
    return corners, finger

  def wrist_capsule(self) -> tuple[np.ndarray, np.ndarray, float]:
    """Grasp-frame ``(p0, p1, radius)`` of the wrist capsule axis."""
    return np.array([0.0, 0.0, self.palm_z[0]]), np.array([0.0, 0.0, self.wrist_end]), self.wrist_radius


def grasp_rotation(approach, baseline) -> np.ndarray:
  """Rotation ``R = [b, a × b, a]`` (columns) of the grasp frame; ``b`` is orthogonalised against ``a``.

  Raises:
    ValueError: ``approach`` or ``baseline`` is not a finite non-zero 3-vector, or they are parallel.
  """
  a = np.asarray(approach, np.float64).reshape(-1)
  b = np.asarray(baseline, np.float64).reshape(-1)
  if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-9:
    raise ValueError(f"approach must be a finite non-zero 3-vector, got {approach!r}")
  if b.shape != (3,) or not np.all(np.isfinite(b)) or np.linalg.norm(b) < 1e-9:
    raise ValueError(f"baseline must be a finite non-zero 3-vector, got {baseline!r}")
  a = a / np.linalg.norm(a)
  b = b - a * (a @ b)
  if np.linalg.norm(b) < 1e-6:
    raise ValueError("baseline must not be parallel to approach")
  b = b / np.linalg.norm(b)
  return np.stack([b, np.cross(a, b), a], axis=1)


def forearm_pose(spec: GripperSpec, pos, rot, xp=np):
  """World position of the forearm's start (the wrist end) for a grasp-frame pose ``(pos, rot)``.

  The forearm keeps the identity orientation; its capsule runs from there towards −y.
  """
  return xp.asarray(pos) + _matvec(xp, xp.asarray(rot), xp.asarray([0.0, 0.0, spec.wrist_end]))


def _matvec(xp, m, v):
  if xp is np:
    return m @ v
  from msmem_jax import _linalg as L  # noqa: PLC0415 — jax only where jax arrays are asked for
  return L.matmul(m, v)


def gripper_extent_points(spec: GripperSpec, rot, width, xp=np, forearm: bool = True):
  """World offsets from the grasp origin ``(E, 3)`` of points whose per-axis bounds are the tool's own.

  Box corners, the wrist axis ends ± radius and the forearm axis ends ± radius along each world axis:
  their min/max per world axis bound every box and capsule of hand and forearm exactly (for a capsule, a
  segment's axis-aligned bounds grown by its radius). ``rot (3, 3)`` and ``width`` may be numpy (host,
  float64) or JAX arrays (pass ``xp=jax.numpy``; traceable, full float32 products). ``forearm=False``
  leaves the forearm proxy out.
  """
  corners, finger = spec.box_corners()
  rot = xp.asarray(rot)
  w = xp.clip(xp.asarray(width), 0.0, spec.max_width)
  x_axis = np.array([1.0, 0.0, 0.0])
  hand = xp.asarray(corners) + (0.5 * w * xp.asarray(finger))[:, None] * xp.asarray(x_axis)
  p0, p1, r = spec.wrist_capsule()
  wrist = _matvec(xp, xp.asarray(np.stack([p0, p1])), rot.T)
  wrist_end = forearm_pose(spec, xp.zeros(3), rot, xp)
  fore = xp.stack([wrist_end, wrist_end - xp.asarray([0.0, spec.forearm_length, 0.0])])
  out = [_matvec(xp, hand, rot.T)]
  for ends, rad in ((wrist, r), (fore, spec.forearm_radius))[:2 if forearm else 1]:
    grow = np.concatenate([rad * np.eye(3), -rad * np.eye(3)])
    out.append((ends[None, :, :] + xp.asarray(grow)[:, None, :]).reshape(-1, 3))
  return xp.concatenate(out)


def gripper_extent(spec: GripperSpec, rot, width, xp=np, forearm: bool = True):
  """World-axis ``(min (3,), max (3,))`` offsets of all gripper and forearm geometry from the grasp origin."""
  pts = gripper_extent_points(spec, rot, width, xp, forearm)
  return pts.min(0), pts.max(0)


def gripper_primitives(spec: GripperSpec, pos, rot, width):
  """World boxes and capsules of the gripper + forearm at one pose (host, float64).

  Returns:
    ``(box_centres (M, 3), box_rots (M, 3, 3), box_halves (M, 3), capsules [(p0, p1, r), ...])``.
  """
  pos = np.asarray(pos, np.float64)
  rot = np.asarray(rot, np.float64)
  cs, hs = spec.boxes(width)
  centres = pos + cs @ rot.T
  p0, p1, r = spec.wrist_capsule()
  wrist = (pos + rot @ p0, pos + rot @ p1, r)
  w = forearm_pose(spec, pos, rot)
  fore = (w, w - np.array([0.0, spec.forearm_length, 0.0]), spec.forearm_radius)
  return centres, np.repeat(rot[None], len(cs), 0), hs, [wrist, fore]


def _index_range(grid, lo, hi):
  o = np.asarray(grid.origin)
  i0 = np.maximum(np.floor((np.asarray(lo) - o) / grid.voxel_size - 0.5).astype(int), 0)
  i1 = np.minimum(np.ceil((np.asarray(hi) - o) / grid.voxel_size - 0.5).astype(int) + 1, np.asarray(grid.shape))
  return i0, i1


def rasterize_gripper(grid, pos, rot, width, spec: GripperSpec | None = None, conservative: bool = True) -> np.ndarray:
  """Boolean ``grid.shape`` mask of the voxels the gripper or forearm occupies at any of the samples (host).

  Args:
    grid: the voxel grid (`msmem_jax.geometry.GridSpec`).
    pos: ``(S, 3)`` grasp-frame origins; rot: ``(S, 3, 3)`` rotations; width: ``(S,)`` finger openings.
    spec: gripper geometry (default `GripperSpec()`).
    conservative: mark every voxel that may touch the gripper (centre within half a voxel diagonal of
      it — a superset of the voxels it intersects), as a collision check needs; False: only voxels whose
      centre lies inside.
  """
  spec = instance_or_default("spec", spec, GripperSpec)
  pos = np.asarray(pos, np.float64).reshape(-1, 3)
  rot = np.asarray(rot, np.float64).reshape(-1, 3, 3)
  width = np.broadcast_to(np.asarray(width, np.float64).reshape(-1), (len(pos),))
  out = np.zeros(grid.shape, bool)
  o, vs = np.asarray(grid.origin), grid.voxel_size
  grow = 0.5 * math.sqrt(3.0) * vs if conservative else 0.0

  def centres(i0, i1):
    ax = [o[k] + (np.arange(i0[k], i1[k]) + 0.5) * vs for k in range(3)]
    return np.stack(np.meshgrid(*ax, indexing="ij"), -1)

  for s in range(len(pos)):
    bc, br, bh, caps = gripper_primitives(spec, pos[s], rot[s], width[s])
    for c, r, h in zip(bc, br, bh):
      ext = np.abs(r) @ h + grow
      i0, i1 = _index_range(grid, c - ext, c + ext)
      if np.any(i1 <= i0):
        continue
      excess = np.maximum(np.abs((centres(i0, i1) - c) @ r) - h, 0.0)
      inside = np.einsum("...k,...k->...", excess, excess) <= grow * grow + 1e-15
      out[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]] |= inside
    for p0, p1, rad in caps:
      i0, i1 = _index_range(grid, np.minimum(p0, p1) - rad - grow, np.maximum(p0, p1) + rad + grow)
      if np.any(i1 <= i0):
        continue
      x = centres(i0, i1)
      d = p1 - p0
      t = np.clip(((x - p0) @ d) / max(d @ d, 1e-12), 0.0, 1.0)
      dist = np.linalg.norm(x - (p0 + t[..., None] * d), axis=-1)
      out[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]] |= dist <= rad + grow
  return out


# ------------------------------------------------------------------------------ surface samples
@dataclasses.dataclass(frozen=True, eq=False)
class GripperPoints:
  """Static surface samples of the gripper (numpy, float32).

  Attributes:
    hand: ``(Qh, 3)`` grasp-frame points of fingers, palm and wrist, fingers at opening 0.
    finger: ``(Qh,)`` −1 (left finger), +1 (right finger) or 0: a point sits at ``hand + finger·(w/2)·x``.
    forearm: ``(Qf, 3)`` forearm points as world-frame offsets from the wrist end.
    part: ``(Qh + Qf,)`` int part id (0 pads, 1 links, 2 palm, 3 wrist, 4 forearm).
    wrist_end: ``(3,)`` grasp-frame start of the forearm.
    clusters: ``(nc, S)`` indices into the ``hand + forearm`` points: compact groups of one part (and one
      finger), padded by repeating a member, for bounding-box culling.
  """

  hand: np.ndarray
  finger: np.ndarray
  forearm: np.ndarray
  part: np.ndarray
  wrist_end: np.ndarray
  clusters: np.ndarray

  @property
  def count(self) -> int:
    return len(self.hand) + len(self.forearm)


def _grid_1d(half: float, spacing: float) -> np.ndarray:
  n = max(2, int(math.ceil(2.0 * half / spacing - 1e-9)) + 1)
  return np.linspace(-half, half, n)


def _box_surface(half: np.ndarray, spacing: float) -> np.ndarray:
  """Points on the six faces of a centred box (edges included), spacing ≤ ``spacing``."""
  axes = [_grid_1d(h, spacing) for h in half]
  pts = []
  for k in range(3):
    i, j = [a for a in range(3) if a != k]
    u, v = np.meshgrid(axes[i], axes[j], indexing="ij")
    for s in (-1.0, 1.0):
      p = np.zeros(u.shape + (3,))
      p[..., i], p[..., j], p[..., k] = u, v, s * half[k]
      pts.append(p.reshape(-1, 3))
  return np.unique(np.round(np.concatenate(pts), 9), axis=0)


def _perp_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  t = np.array([1.0, 0, 0]) if abs(u[0]) < 0.9 else np.array([0, 1.0, 0])
  e1 = np.cross(u, t)
  e1 /= np.linalg.norm(e1)
  return e1, np.cross(u, e1)


def _capsule_surface(p0: np.ndarray, p1: np.ndarray, r: float, spacing: float) -> np.ndarray:
  """Points on a capsule's surface (cylinder rings and hemispherical caps), spacing ≤ ``spacing``."""
  d = p1 - p0
  length = float(np.linalg.norm(d))
  u = d / length if length > 1e-12 else np.array([0.0, 0.0, 1.0])
  e1, e2 = _perp_basis(u)
  nc = max(6, int(math.ceil(2 * math.pi * r / spacing)))
  ang = 2 * math.pi * np.arange(nc) / nc
  ring = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2  # (nc, 3)
  na = max(2, int(math.ceil(length / spacing)) + 1)
  ts = np.linspace(0.0, 1.0, na)
  pts = [(p0 + t * d + r * ring) for t in ts]
  nl = max(1, int(math.ceil(0.5 * math.pi * r / spacing)))
  for end, sgn in ((p0, -1.0), (p1, 1.0)):
    for th in (np.arange(1, nl + 1) / nl) * 0.5 * math.pi:
      rr = r * math.cos(th)
      n = max(1, int(math.ceil(2 * math.pi * rr / spacing)))
      a = 2 * math.pi * np.arange(n) / n
      circ = np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2
      pts.append(end + sgn * r * math.sin(th) * u + rr * circ)
  return np.concatenate(pts)


def _kd_clusters(points: np.ndarray, groups: np.ndarray, size: int) -> np.ndarray:
  """Split each group of points at the median of its longest axis until ≤ ``size`` points; pad."""
  out = []

  def split(idx):
    if len(idx) <= size:
      out.append(np.concatenate([idx, np.repeat(idx[:1], size - len(idx))]))
      return
    p = points[idx]
    ax = int(np.argmax(p.max(0) - p.min(0)))
    order = idx[np.argsort(p[:, ax], kind="stable")]
    h = len(order) // 2
    split(order[:h])
    split(order[h:])

  for gid in np.unique(groups):
    split(np.nonzero(groups == gid)[0])
  return np.stack(out).astype(np.int32)


@functools.lru_cache(maxsize=32)
def gripper_points(spec: GripperSpec | None = None, point_spacing: float = 0.01, finger_point_spacing: float = 0.005,
                   include_forearm: bool = True, cluster_size: int = 32) -> GripperPoints:
  """Surface samples of the gripper (cached per arguments).

  Args:
    spec: the gripper (default `GripperSpec()`).
    point_spacing: spacing on palm, wrist and forearm (metres).
    finger_point_spacing: spacing on pads and links.
    include_forearm: sample the forearm proxy (else ``forearm`` is empty).
    cluster_size: points per culling cluster.
  """
  spec = instance_or_default("spec", spec, GripperSpec)
  if not (point_spacing > 0 and finger_point_spacing > 0):
    raise ValueError(f"point spacings must be positive, got {point_spacing!r}, {finger_point_spacing!r}")
  hand, finger, part = [], [], []
  for sign in (-1.0, 1.0):
    for pid, (_, c, h) in enumerate(spec.finger_boxes()):
      pts = _box_surface(h, finger_point_spacing) + np.array([sign * c[0], c[1], c[2]])
      hand.append(pts)
      finger.append(np.full(len(pts), sign))
      part.append(np.full(len(pts), pid))
  palm_c, palm_h = spec.palm_box()
  pts = _box_surface(palm_h, point_spacing) + palm_c
  hand.append(pts)
  finger.append(np.zeros(len(pts)))
  part.append(np.full(len(pts), 2))
  p0, p1, r = spec.wrist_capsule()
  pts = _capsule_surface(p0, p1, r, point_spacing)
  hand.append(pts)
  finger.append(np.zeros(len(pts)))
  part.append(np.full(len(pts), 3))
  if include_forearm:
    fore = _capsule_surface(np.zeros(3), np.array([0.0, -spec.forearm_length, 0.0]), spec.forearm_radius,
                            point_spacing)
  else:
    fore = np.zeros((0, 3))
  part.append(np.full(len(fore), 4))
  hand_a, finger_a, part_a = np.concatenate(hand), np.concatenate(finger), np.concatenate(part)
  allp = np.concatenate([hand_a + 0.5 * spec.max_width * finger_a[:, None] * np.array([1.0, 0, 0]), fore])
  groups = part_a * 3 + np.concatenate([finger_a, np.zeros(len(fore))]).astype(int) + 1
  clusters = _kd_clusters(allp, groups, int(cluster_size))
  f32 = lambda x: np.ascontiguousarray(x, np.float32)  # noqa: E731
  return GripperPoints(f32(hand_a), f32(finger_a), f32(fore), part_a.astype(np.int32),
                       np.array([0.0, 0.0, spec.wrist_end], np.float32), clusters)
