"""Voxel grids: `GridSpec` maps between world coordinates (metres, z up) and voxel indices.

Voxel ``[i, j, k]`` has centre ``origin + (idx + 0.5) * voxel_size``. A `GridSpec` is hashable and
immutable so it can be a static argument of jitted functions; every function that touches a voxel
array takes one instead of assuming a shape.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax.numpy as jnp
import numpy as np

from msmem_jax._validate import check_finite_vector
from msmem_jax.robot.workspace import ShelfSpec

#: Voxel sizes (metres) of the named grids (`GridSpec.preset`); their bounds come from the workspace.
GRID_PRESETS: dict[str, float] = {"tiny": 0.02, "small": 0.01, "paper": 0.005}
#: Grid bounds are rounded outwards to multiples of this (metres), so every preset shares one box.
GRID_SNAP = 0.01


@dataclasses.dataclass(frozen=True)
class GridSpec:
  """An axis-aligned voxel grid.

  Attributes:
    origin: world position (metres) of the grid's minimum corner, ``(x, y, z)``.
    voxel_size: edge length of a (cubic) voxel in metres, > 0.
    shape: number of voxels ``(nx, ny, nz)``, each a positive integer.
  """

  origin: tuple[float, float, float]
  voxel_size: float
  shape: tuple[int, int, int]

  def __post_init__(self):
    origin = check_finite_vector("origin", self.origin, 3)
    try:
      vs = float(self.voxel_size)
    except (TypeError, ValueError):
      raise ValueError(f"voxel_size must be a positive number, got {self.voxel_size!r}") from None
    if not math.isfinite(vs) or vs <= 0.0:
      raise ValueError(f"voxel_size must be a positive finite number of metres, got {self.voxel_size!r}")
    shape = tuple(self.shape) if isinstance(self.shape, (tuple, list, np.ndarray)) else None
    if shape is None or len(shape) != 3:
      raise ValueError(f"shape must be three positive integers (nx, ny, nz), got {self.shape!r}")
    clean = []
    for n in shape:
      if isinstance(n, (bool, np.bool_)) or not float(n).is_integer() or int(n) <= 0:
        raise ValueError(f"shape must be three positive integers (nx, ny, nz), got {self.shape!r}")
      clean.append(int(n))
    object.__setattr__(self, "origin", tuple(float(v) for v in origin))
    object.__setattr__(self, "voxel_size", vs)
    object.__setattr__(self, "shape", tuple(clean))

  # -------------------------------------------------------------------------------------- JSON
  def to_dict(self) -> dict:
    """The grid as JSON builtins: ``{"origin": [x, y, z], "voxel_size": s, "shape": [nx, ny, nz]}``."""
    return dict(origin=list(self.origin), voxel_size=self.voxel_size, shape=list(self.shape))

  @classmethod
  def from_dict(cls, data) -> "GridSpec":
    """The inverse of `to_dict` (a mapping with ``origin``, ``voxel_size`` and ``shape``; a missing key is a
    KeyError, a bad value the constructor's ValueError)."""
    return cls(data["origin"], data["voxel_size"], data["shape"])

  # ----------------------------------------------------------------------------------- presets
  @classmethod
  def from_bounds(cls, lower: Sequence[float], upper: Sequence[float], voxel_size: float) -> "GridSpec":
    """The grid of ``voxel_size`` voxels covering the box ``[lower, upper]`` (rounded to whole voxels)."""
    lo = check_finite_vector("lower", lower, 3)
    hi = check_finite_vector("upper", upper, 3)
    if np.any(hi <= lo):
      raise ValueError(f"upper must exceed lower on every axis, got lower={lo}, upper={hi}")
    if not (float(voxel_size) > 0):
      raise ValueError(f"voxel_size must be positive, got {voxel_size!r}")
    shape = tuple(int(n) for n in np.maximum(1, np.round((hi - lo) / float(voxel_size))))
    return cls(tuple(lo.tolist()), float(voxel_size), shape)

  @classmethod
  def for_workspace(cls, shelf, voxel_size: float, snap: float = GRID_SNAP) -> "GridSpec":
    """The grid of ``voxel_size`` voxels over a shelf compartment (`msmem_jax.robot.ShelfSpec`).

    The box is the interior, widened on each side wall by half the board thickness (so the wall faces the
    cameras see are on the grid), then rounded outwards to multiples of ``snap`` metres. For the default
    0.78 × 0.40 × 0.255 m compartment that is x ∈ [−0.40, 0.40], y ∈ [0, 0.40], z ∈ [0, 0.26].
    """
    pad = np.array([0.5 * float(shelf.thickness), 0.0, 0.0])
    lo = np.asarray(shelf.interior_lower, np.float64) - pad
    hi = np.asarray(shelf.interior_upper, np.float64) + pad
    lo = np.floor(lo / snap + 1e-9) * snap
    hi = np.ceil(hi / snap - 1e-9) * snap
    return cls.from_bounds(np.round(lo, 9), np.round(hi, 9), voxel_size)

  @classmethod
  def preset(cls, name: str, shelf=None) -> "GridSpec":
    """A named resolution over a shelf compartment (default: the default `ShelfSpec`): ``"tiny"`` (2 cm),
    ``"small"`` (1 cm) or ``"paper"`` (5 mm), via `for_workspace`."""
    try:
      vs = GRID_PRESETS[name]
    except KeyError:
      raise ValueError(f"unknown grid preset {name!r}; choose one of {sorted(GRID_PRESETS)}") from None
    return cls.for_workspace(ShelfSpec() if shelf is None else shelf, vs)

  # ------------------------------------------------------------------------------- properties
  @property
  def num_voxels(self) -> int:
    return self.shape[0] * self.shape[1] * self.shape[2]

  @property
  def lower(self) -> np.ndarray:
    """Minimum corner, (3,) float64."""
    return np.asarray(self.origin, dtype=np.float64)

  @property
  def upper(self) -> np.ndarray:
    """Maximum corner, (3,) float64."""
    return self.lower + self.voxel_size * np.asarray(self.shape, dtype=np.float64)

  @property
  def extent(self) -> np.ndarray:
    return self.voxel_size * np.asarray(self.shape, dtype=np.float64)

  @property
  def shape2d(self) -> tuple[int, int]:
    """Shape of the top-down (x, y) map."""
    return self.shape[0], self.shape[1]

  # ------------------------------------------------------------------------------ conversions
  def world_to_index(self, points):
    """Integer voxel index ``floor((p − origin) / voxel_size)`` of world points ``(..., 3)``.

    Points outside the grid get indices outside ``[0, shape)``; combine with `in_bounds`.
    """
    p = jnp.asarray(points)
    if p.shape[-1:] != (3,):
      raise ValueError(f"points must have shape (..., 3), got {p.shape}")
    rel = (p - jnp.asarray(self.origin, p.dtype)) / self.voxel_size
    return jnp.floor(rel).astype(jnp.int32)

  def index_to_world(self, index):
    """World position of the centre of voxel ``index`` ``(..., 3)`` (integer or fractional)."""
    idx = jnp.asarray(index)
    if idx.shape[-1:] != (3,):
      raise ValueError(f"index must have shape (..., 3), got {idx.shape}")
    return jnp.asarray(self.origin, jnp.float32) + (idx.astype(jnp.float32) + 0.5) * self.voxel_size

  def voxel_centers_numpy(self) -> np.ndarray:
    """All voxel centres, ``(nx, ny, nz, 3)`` float64 numpy (host-side constants, also inside traced code)."""
    axes = [self.origin[a] + (np.arange(n) + 0.5) * self.voxel_size for a, n in enumerate(self.shape)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

  def voxel_centers(self):
    """All voxel centres, ``(nx, ny, nz, 3)`` float32."""
    return jnp.asarray(self.voxel_centers_numpy(), dtype=jnp.float32)

  def cell_of(self, xy):
    """Top-down cell ``(i, j, inside)`` of world points ``xy`` ``(..., 2)`` (or more trailing coordinates, of
    which x and y are used): indices clipped to the map, ``inside`` False where the point lies off it."""
    xy = jnp.asarray(xy)
    i = jnp.floor((xy[..., 0] - self.origin[0]) / self.voxel_size).astype(jnp.int32)
    j = jnp.floor((xy[..., 1] - self.origin[1]) / self.voxel_size).astype(jnp.int32)
    ok = (i >= 0) & (i < self.shape[0]) & (j >= 0) & (j < self.shape[1])
    return jnp.clip(i, 0, self.shape[0] - 1), jnp.clip(j, 0, self.shape[1] - 1), ok

  def cell_centers_2d(self):
    """Top-down cell centres ``(nx, ny, 2)`` float32 (x, y)."""
    return self.voxel_centers()[:, :, 0, :2]

  def in_bounds(self, index):
    """Boolean mask of integer indices ``(..., 3)`` that lie inside the grid."""
    idx = jnp.asarray(index)
    hi = jnp.asarray(self.shape, idx.dtype)
    return jnp.all((idx >= 0) & (idx < hi), axis=-1)

  def contains(self, points):
    """Boolean mask of world points ``(..., 3)`` inside the grid's box."""
    return self.in_bounds(self.world_to_index(points))

  def flat_index(self, index):
    """Row-major flat index of integer voxel indices ``(..., 3)``."""
    idx = jnp.asarray(index)
    _, ny, nz = self.shape
    return (idx[..., 0] * ny + idx[..., 1]) * nz + idx[..., 2]

  def values_at(self, field, points, outside):
    """``field`` ``(nx, ny, nz, ...)`` at the voxels holding world points ``(..., 3)`` → ``(...) + field``'s
    trailing axes; ``outside`` where a point lies off the grid (nearest-voxel lookup, jittable)."""
    ijk = self.world_to_index(points)
    ok = self.in_bounds(ijk)
    field = jnp.asarray(field)
    rest = field.shape[3:]
    vals = jnp.take(field.reshape((-1,) + rest), jnp.where(ok, self.flat_index(ijk), 0), axis=0)
    return jnp.where(ok.reshape(ok.shape + (1,) * len(rest)), vals, outside)

  def __repr__(self) -> str:
    o = ", ".join(f"{v:.4g}" for v in self.origin)
    return f"GridSpec(origin=({o}), voxel_size={self.voxel_size:.4g}, shape={self.shape})"



