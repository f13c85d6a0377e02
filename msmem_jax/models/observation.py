r"""What the observation CNABU σ_o sees of one view: per-voxel occupied / free masks and a top-down class one-hot.

MEM (mem_reference §2.1) turns a depth + segmentation image into three inputs of its observation U-Net: an
*occupied* mask (voxels holding a return), a *free* mask (voxels the camera saw through) and the top-down
semantic observation as a one-hot with an extra "not observed" channel (MEM's 16 = 15 classes + 1).

`encode_observation` computes them with the project's own ray traversal: it runs the geometric update
`belief.integrate_observation` (→ `integrate_rays` → `geometry.raycast.march`) with unit evidence weights on the
Beta(1, 1) / Dirichlet(1) prior, and reads the masks off the added evidence. So σ_o's input and the geometric
σ_o agree, voxel for voxel, on which voxels a view hits and passes:

* **occupied** — the voxel just behind a return (the return point nudged 1 % of a voxel along the ray, as in
  `integrate_rays`: a floor on the grid's lower face occupies no voxel);
* **free** — a voxel some ray leaves before its return (minus ``free_margin``), and which no return occupies;
* **classes** — ``(nx, ny, C + 1)``: the class `integrate_rays` gives a top-down cell (object returns beat
  background returns in a column, the highest of a kind wins; MEM's height map keeps the highest point), and
  channel ``C`` = 1 where no usable return landed in the column.

**Column propagation (MEM's 2.5-D assumption, a config switch).** Objects stand on the floor and do not
overhang, so a column is solid from the floor up to the object's top and free above it. MEM therefore propagates
free *upward* (everything above a free voxel is free) and occupied *downward* (everything below an occupied
voxel is occupied). Here, as decided for this implementation:

* ``propagate_free_up``: a voxel at or above a free voxel of its column is free by propagation;
* ``propagate_occupied_down``: a voxel at or below an occupied voxel whose centre is at most
  ``fill_below_height`` above the grid's lower face is occupied by propagation (MEM drops returns above
  z index 50, 0.225 m above its floor, for the same reason: a hit on the ceiling board must not fill the whole
  column below it);
* what a ray measured directly wins over propagation, and a voxel claimed by both propagations (a free voxel
  below, an occupied one above: the scene breaks the 2.5-D assumption there, e.g. an overhang) gets neither.

The two masks are therefore disjoint. Everything is pure and jittable (``grid``, ``intrinsics``, ``stride``,
``n_classes`` and the config are static); batch with `jax.vmap`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from msmem_jax.belief import ObservationParams, integrate_observation, uniform_prior
from msmem_jax.geometry.camera import Intrinsics
from msmem_jax.geometry.grid import GridSpec

__all__ = ["EncodingConfig", "EncodedObservation", "encode_observation", "propagate_columns"]


@dataclasses.dataclass(frozen=True)
class EncodingConfig:
  """How a view becomes σ_o's masks (module docstring). Hashable: part of the model's static configuration.

  Attributes:
    propagate_free_up: free spreads upward in its column (MEM).
    propagate_occupied_down: occupied spreads downward in its column (MEM).
    fill_below_height: metres above the grid's lower face; only occupied voxels whose centre is at or below it
      spread downward (``None``: all do). The default lies between the tallest objects of the scene sets
      (0.23 m) and the underside of the default shelf's ceiling board (0.255 m).
    observation: the ray casting's limits and margins (``near``, ``far``, ``free_margin``,
      ``no_return_range``, ``unroll``); its evidence weights are ignored (the masks are 0 / 1).
  """

  propagate_free_up: bool = True
  propagate_occupied_down: bool = True
  fill_below_height: float | None = 0.24
  observation: ObservationParams = ObservationParams()

  def __post_init__(self):
    for name in ("propagate_free_up", "propagate_occupied_down"):
      if not isinstance(getattr(self, name), bool):
        raise ValueError(f"EncodingConfig.{name} must be a bool, got {getattr(self, name)!r}")
    if self.fill_below_height is not None and not float(self.fill_below_height) >= 0:
      raise ValueError(f"EncodingConfig.fill_below_height must be ≥ 0 or None, got {self.fill_below_height!r}")
    if not isinstance(self.observation, ObservationParams):
      raise ValueError(f"EncodingConfig.observation must be ObservationParams, got {type(self.observation).__name__}")


class EncodedObservation(NamedTuple):
  """σ_o's view of one observation.

  Attributes:
    occupied: ``(nx, ny, nz)`` bool.
    free: ``(nx, ny, nz)`` bool, disjoint from ``occupied``.
    classes: ``(nx, ny, C + 1)`` float32 one-hot; ``[..., C]`` = no usable return in the column.
  """

  occupied: jax.Array
  free: jax.Array
  classes: jax.Array


def propagate_columns(occupied, free, grid: GridSpec, config: EncodingConfig = EncodingConfig()):
  """MEM's column propagation of direct ``(nx, ny, nz)`` bool masks (module docstring); ``(occupied, free)``.

  Index ``k`` along the last axis increases upward (z up).
  """
  occupied = jnp.asarray(occupied, bool)
  free = jnp.asarray(free, bool)
  none = jnp.zeros_like(occupied)
  up_free = jnp.cumsum(free, axis=-1) > 0 if config.propagate_free_up else none
  if config.propagate_occupied_down:
    seeds = occupied
    if config.fill_below_height is not None:
      centre = (jnp.arange(grid.shape[2]) + 0.5) * grid.voxel_size
      seeds = seeds & (centre <= config.fill_below_height)
    down_occ = jnp.flip(jnp.cumsum(jnp.flip(seeds, -1), axis=-1), -1) > 0
  else:
    down_occ = none
  occ = occupied | (down_occ & ~free & ~up_free)
  fr = free | (up_free & ~occupied & ~down_occ)
  return occ, fr


def encode_observation(depth, labels, intrinsics: Intrinsics, pose, grid: GridSpec, n_classes: int, stride: int = 1,
                       config: EncodingConfig = EncodingConfig()) -> EncodedObservation:
  """σ_o's masks and class one-hot of one depth + class image (module docstring).

  Args:
    depth: ``(H, W)`` optical-axis depth in metres (NaN, 0 or inf: no return), or the already-strided
      ``(H // stride, W // stride)`` image (as `belief.integrate_observation`).
    labels: integer class image of the same shape (0 = background, ``1..C-1`` objects, −1 = no label; other ids
      raise, `belief.check_labels`).
    intrinsics: the camera's `Intrinsics`; pose: camera-to-world ``(4, 4)``.
    grid: the belief's `GridSpec`.
    n_classes: ``C``, the belief's classes (background included).
    stride: use every ``stride``-th pixel.
    config: `EncodingConfig`.

  Returns:
    An `EncodedObservation`.
  """
  params = dataclasses.replace(config.observation, w_occupied=1.0, w_free=1.0, w_semantic=1.0)
  seen = integrate_observation(uniform_prior(grid, n_classes), depth, labels, intrinsics, pose, grid, params, stride)
  occupied = seen.occupancy[..., 0] > 1.5
  free = seen.occupancy[..., 1] > 1.5
  observed = seen.semantic > 1.5
  occupied, free = propagate_columns(occupied, free, grid, config)
  unobserved = ~jnp.any(observed, axis=-1, keepdims=True)
  classes = jnp.concatenate([observed, unobserved], axis=-1).astype(jnp.float32)
  return EncodedObservation(occupied, free, classes)
