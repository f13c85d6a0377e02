"""Pinhole cameras, look-at poses, the viewpoint pool and per-pixel rays.

Conventions: camera-to-world 4×4 transforms in the OpenCV camera convention (x right, y down, z forward =
optical axis), world frame in metres with z up (DESIGN.md §1). Depth images hold optical-axis depth.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax import _linalg as L
from msmem_jax._validate import check_finite_vector, check_pose, check_positive, check_shape


@dataclasses.dataclass(frozen=True)
class Intrinsics:
  """Pinhole intrinsics in pixels. Hashable, so it can be a static jit argument.

  Attributes:
    fx, fy: focal lengths (px), > 0.
    cx, cy: principal point (px).
    width, height: image size (px), positive integers.
  """

  fx: float
  fy: float
  cx: float
  cy: float
  width: int
  height: int

  def __post_init__(self):
    for name in ("fx", "fy"):
      object.__setattr__(self, name, check_positive(name, getattr(self, name)))
    for name in ("cx", "cy"):
      v = getattr(self, name)
      try:
        v = float(v)
      except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number of pixels, got {v!r}") from None
      if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number of pixels, got {v!r}")
      object.__setattr__(self, name, v)
    for name in ("width", "height"):
      v = getattr(self, name)
      if isinstance(v, bool) or not float(v).is_integer() or int(v) <= 0:
        raise ValueError(f"{name} must be a positive integer number of pixels, got {v!r}")
      object.__setattr__(self, name, int(v))

  @classmethod
  def from_fov(cls, fovy_deg: float, width: int, height: int) -> "Intrinsics":
    """Square-pixel intrinsics with vertical field of view ``fovy_deg`` and a centred principal point."""
    fovy = check_positive("fovy_deg", fovy_deg)
    if fovy >= 180.0:
      raise ValueError(f"fovy_deg must be in (0, 180), got {fovy_deg!r}")
    if isinstance(height, bool) or not float(height).is_integer() or int(height) <= 0:
      raise ValueError(f"height must be a positive integer number of pixels, got {height!r}")
    f = 0.5 * int(height) / math.tan(math.radians(fovy) / 2)
    return cls(f, f, 0.5 * width, 0.5 * height, width, height)

  @classmethod
  def from_matrix(cls, k, width: int, height: int) -> "Intrinsics":
    """From a 3×3 camera matrix ``K``."""
    check_shape("k", k, (3, 3))
    k = np.asarray(k, dtype=np.float64)
    return cls(k[0, 0], k[1, 1], k[0, 2], k[1, 2], width, height)

  @classmethod
  def mem(cls) -> "Intrinsics":
    """MEM's simulated camera: 640×480, fx = fy = 432.97 px (58° vertical FOV), centred."""
    return cls.from_fov(MEM_FOVY_DEG, 640, 480)

  @property
  def matrix(self) -> np.ndarray:
    return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

  def ray_grid_shape(self, stride: int = 1) -> tuple[int, int]:
    """``(rows, cols)`` of the ray image sampled every ``stride`` pixels."""
    stride = _check_stride(stride)
    rows, cols = self.height // stride, self.width // stride
    if rows == 0 or cols == 0:
      raise ValueError(f"stride {stride} is larger than the image ({self.width}×{self.height})")
    return rows, cols


#: MEM's camera: vertical field of view (degrees), near and far clip (metres).
MEM_FOVY_DEG = 58.0
MEM_NEAR = 0.07
MEM_FAR = 1.5


def _check_stride(stride) -> int:
  if isinstance(stride, bool) or not float(stride).is_integer() or int(stride) <= 0:
    raise ValueError(f"stride must be a positive integer, got {stride!r}")
  return int(stride)


def look_at(eye, target, up=(0.0, 0.0, 1.0)):
  """Camera-to-world transform of a camera at ``eye`` looking at ``target`` (OpenCV axes, no roll).

  The camera's x axis is ``normalize(forward × up)`` and y = z × x (pointing down for an upright camera).
  Works on batches: ``eye``/``target`` may be ``(..., 3)``; returns ``(..., 4, 4)``.
  """
  eye = jnp.asarray(eye, jnp.float32)
  target = jnp.asarray(target, jnp.float32)
  up = jnp.broadcast_to(jnp.asarray(up, jnp.float32), eye.shape)
  fwd = target - eye
  fwd = fwd / jnp.linalg.norm(fwd, axis=-1, keepdims=True)
  x = jnp.cross(fwd, up)
  x = x / jnp.linalg.norm(x, axis=-1, keepdims=True)
  y = jnp.cross(fwd, x)
  rot = jnp.stack([x, y, fwd], axis=-1)
  top = jnp.concatenate([rot, eye[..., None]], axis=-1)
  bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], jnp.float32), eye.shape[:-1] + (1, 4))
  return jnp.concatenate([top, bottom], axis=-2)


def _validated_look_at(eye, target, up):
  eye = np.asarray(eye, np.float64)
  target = np.asarray(target, np.float64)
  if eye.shape[-1:] != (3,) or target.shape[-1:] != (3,):
    raise ValueError(f"eye and target must have shape (..., 3), got {eye.shape} and {target.shape}")
  if not (np.all(np.isfinite(eye)) and np.all(np.isfinite(target))):
    raise ValueError("eye and target must be finite")
  fwd = target - eye
  n = np.linalg.norm(fwd, axis=-1)
  if np.any(n < 1e-9):
    raise ValueError("eye and target must differ")
  cross = np.linalg.norm(np.cross(fwd / n[..., None], np.asarray(up, np.float64)), axis=-1)
  if np.any(cross < 1e-6):
    raise ValueError("up must not be parallel to the viewing direction")
  return look_at(eye, target, up)


@dataclasses.dataclass(frozen=True)
class ViewPoolLayout:
  """Parameters of MEM's curved grid of viewpoints, in the shelf frame (DESIGN.md §1).

  ``len(targets)`` blocks of ``nx × nz`` cameras; camera ``(b, i, j)`` (index ``b·nx·nz + i·nz + j``) sits at

    x = x_range[0] + (x_range[1] − x_range[0])·s,            s = i / (nx − 1)
    z = z_range[0] + (z_range[1] − z_range[0])·r + z_bulge·r(1 − r),   r = j / (nz − 1)
    y = y_plane − y_bulge · sin(π s) · sin(π r)

  and looks at ``targets[b]`` with world +z up. The defaults reproduce MEM's 300 poses
  (``shared/data/mem_viewpoints.npz``) to float32 precision.
  """

  targets: tuple[tuple[float, float, float], ...] = ((-0.3, 0.25, 0.155), (0.3, 0.25, 0.155), (0.0, 0.25, 0.155))
  x_range: tuple[float, float] = (-0.3375, 0.3375)
  z_range: tuple[float, float] = (0.0542969, 0.2542969)
  z_bulge: float = 0.0028125
  y_plane: float = -0.2
  y_bulge: float = 0.1
  nx: int = 10
  nz: int = 10

  def positions(self) -> np.ndarray:
    """Camera positions ``(nx·nz, 3)`` of one block (float64)."""
    if self.nx < 2 or self.nz < 2:
      raise ValueError(f"nx and nz must be ≥ 2, got {self.nx}, {self.nz}")
    s = np.arange(self.nx)[:, None] / (self.nx - 1)
    r = np.arange(self.nz)[None, :] / (self.nz - 1)
    x = self.x_range[0] + (self.x_range[1] - self.x_range[0]) * s + 0 * r
    z = self.z_range[0] + (self.z_range[1] - self.z_range[0]) * r + self.z_bulge * r * (1 - r) + 0 * s
    y = self.y_plane - self.y_bulge * np.sin(np.pi * s) * np.sin(np.pi * r)
    return np.stack([x, y, z], axis=-1).reshape(-1, 3)


def viewpoint_pool(layout: ViewPoolLayout | None = None):
  """Camera-to-world poses ``(V, 4, 4)`` of the viewpoint pool (default: MEM's 300 views)."""
  layout = layout or ViewPoolLayout()
  pos = layout.positions()
  eyes, targets = [], []
  for t in layout.targets:
    check_finite_vector("targets", t, 3)
    eyes.append(pos)
    targets.append(np.broadcast_to(np.asarray(t, np.float64), pos.shape))
  return _validated_look_at(np.concatenate(eyes), np.concatenate(targets), (0.0, 0.0, 1.0))


def _pixel_directions(intrinsics: Intrinsics, stride: int) -> np.ndarray:
  """Camera-frame ray directions K⁻¹[u, v, 1] at sampled pixel centres, ``(rows·cols, 3)``, z = 1."""
  rows, cols = intrinsics.ray_grid_shape(stride)
  u = np.arange(cols) * stride + stride // 2 + 0.5
  v = np.arange(rows) * stride + stride // 2 + 0.5
  uu, vv = np.meshgrid(u, v)
  d = np.stack([(uu - intrinsics.cx) / intrinsics.fx, (vv - intrinsics.cy) / intrinsics.fy, np.ones_like(uu)], -1)
  return d.reshape(-1, 3)


def camera_rays(intrinsics: Intrinsics, pose, stride: int = 1):
  """World-frame rays through every ``stride``-th pixel centre of a camera.

  Ray ``(row, col)`` passes through the centre of image pixel ``(row·stride + stride//2, col·stride +
  stride//2)``, so a full-resolution image sampled as ``img[stride//2::stride, stride//2::stride]``
  lines up with the rays.

  Args:
    intrinsics: the camera's `Intrinsics`.
    pose: camera-to-world ``(4, 4)`` (OpenCV axes).
    stride: pixel stride (8 gives MEM's 80×60 rays for a 640×480 image).

  Returns:
    ``(origins, directions, depth_factor)``: ``(R, 3)``, unit ``(R, 3)`` and ``(R,)`` with
    ``R = rows·cols`` in row-major image order. A point at ray length ``t`` has optical-axis depth
    ``t · depth_factor``.
  """
  check_pose("pose", pose)
  return _rays_unchecked(intrinsics, jnp.asarray(pose, jnp.float32), _check_stride(stride))


@struct.dataclass
class ViewPool:
  """A set of candidate camera poses with their precomputed rays.

  Array fields carry a leading view axis ``V``; ``R = rows·cols`` rays per view.

  Attributes:
    poses: camera-to-world ``(V, 4, 4)``.
    origins: ``(V, R, 3)``; directions: unit ``(V, R, 3)``; depth_factor: ``(V, R)``.
    intrinsics: the shared `Intrinsics` (static).
    stride: pixel stride of the rays (static).
  """

  poses: jax.Array
  origins: jax.Array
  directions: jax.Array
  depth_factor: jax.Array
  intrinsics: Intrinsics = struct.field(pytree_node=False)
  stride: int = struct.field(pytree_node=False)

  @classmethod
  def create(cls, poses, intrinsics: Intrinsics, stride: int = 8) -> "ViewPool":
    check_pose("poses", poses, batched=True)
    poses = jnp.asarray(poses, jnp.float32)
    o, d, f = jax.vmap(lambda p: _rays_unchecked(intrinsics, p, stride))(poses)
    return cls(poses, o, d, f, intrinsics, int(stride))

  @classmethod
  def default(cls, stride: int = 8, intrinsics: Intrinsics | None = None,
              layout: ViewPoolLayout | None = None) -> "ViewPool":
    """MEM's 300-view layout with MEM's 640×480 camera, rays every ``stride`` pixels."""
    return cls.create(viewpoint_pool(layout), intrinsics or Intrinsics.mem(), stride)

  @property
  def num_views(self) -> int:
    return self.poses.shape[0]

  @property
  def rays_per_view(self) -> int:
    return self.origins.shape[1]

  @property
  def image_shape(self) -> tuple[int, int]:
    return self.intrinsics.ray_grid_shape(self.stride)

  def subset(self, indices: Sequence[int]) -> "ViewPool":
    idx = np.asarray(indices)
    return self.replace(poses=self.poses[idx], origins=self.origins[idx], directions=self.directions[idx],
                        depth_factor=self.depth_factor[idx])


def _rays_unchecked(intrinsics, pose, stride):
  d_cam = _pixel_directions(intrinsics, stride)
  norm = np.linalg.norm(d_cam, axis=-1, keepdims=True)
  d_unit = jnp.asarray(d_cam / norm, jnp.float32)
  dirs = L.matmul(d_unit, pose[:3, :3].T)
  return jnp.broadcast_to(pose[:3, 3], dirs.shape), dirs, jnp.asarray(1.0 / norm[:, 0], jnp.float32)
