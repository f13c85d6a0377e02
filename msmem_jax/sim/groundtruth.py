"""Ground-truth maps voxelised from a scene's true geometry (the convex polytopes of `msmem_jax.sim.types`).

Rule (exact, no rendering): voxel ``[i, j, k]`` of a `GridSpec` is **occupied** when at least
``min_fraction`` of its ``s³`` sample points lie inside some object polytope (``n·x ≤ d`` for all of its
planes). Samples sit at the centres of the ``s × s × s`` sub-cells, so ``supersample = 1`` (default) is
the plain *voxel-centre rule*: occupied ⇔ the voxel centre is inside an object. Polytopes are closed
(a sample exactly on a face counts as inside — e.g. an upright box whose top lies on a plane of voxel
centres fills that layer). A sample inside two interpenetrating objects takes the larger class id.

* ``occupancy`` ``(nx, ny, nz)`` bool — true 3-D occupancy (free space under overhangs stays free;
  MEM's GT is 2.5-D top-down, mem_reference.md §6.4/§8.3 — use `column_fill` for that convention).
* ``voxel_class`` ``(nx, ny, nz)`` int32 — for occupied voxels, the most frequent object class among
  its samples (ties → lower id); 0 where free or where only shelf boards occupy it.
* ``class_map`` ``(nx, ny)`` int32 — the top-down semantic map: the class of the highest object voxel
  (``voxel_class > 0``) of each column, so the highest object wins; 0 = background (no object in the
  column; shelf boards never count).

The shelf boards are left out by default (the default grids cover the interior); ``include_shelf=True``
voxelises them as occupied class-0 geometry. Pure and jittable; `ground_truth_batch` vmaps over
stacked scenes.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax.geometry.grid import GridSpec
from msmem_jax.sim.render import Polytopes, check_scene, resolve_library, scene_polytopes
from msmem_jax.sim.types import ObjectLibrary, Scene, ShelfSpec

__all__ = ["GroundTruth", "GroundTruthConfig", "column_fill", "ground_truth", "ground_truth_batch",
           "jitted_ground_truth", "points_inside"]


@dataclasses.dataclass(frozen=True)
class GroundTruthConfig:
  """How the true geometry is voxelised (hashable; a static argument).

  Attributes:
    supersample: sample points per axis per voxel (``s ≥ 1``; ``s³`` samples per voxel). 1 = centre rule.
    min_fraction: a voxel is occupied when the inside fraction of its samples is ≥ this (in (0, 1]).
    include_shelf: voxelise the shelf boards too (occupied, class 0).
    slices_per_step: x-slices of the grid per `jax.lax.map` step (``None``: the whole grid at once;
      memory is O(slices · ny · nz · s³ · M)).
  """

  supersample: int = 1
  min_fraction: float = 0.5
  include_shelf: bool = False
  slices_per_step: int | None = None

  def __post_init__(self):
    s = self.supersample
    if isinstance(s, bool) or not float(s).is_integer() or int(s) < 1:
      raise ValueError(f"supersample must be a positive integer, got {s!r}")
    object.__setattr__(self, "supersample", int(s))
    f = float(self.min_fraction)
    if not 0.0 < f <= 1.0:
      raise ValueError(f"min_fraction must lie in (0, 1], got {self.min_fraction!r}")
    object.__setattr__(self, "min_fraction", f)
    c = self.slices_per_step
    if c is not None:
      if isinstance(c, bool) or not float(c).is_integer() or int(c) < 1:
        raise ValueError(f"slices_per_step must be a positive integer or None, got {c!r}")
      object.__setattr__(self, "slices_per_step", int(c))


class GroundTruth(NamedTuple):
  """Ground-truth maps on one grid (see the module docstring for the rules).

  Attributes:
    occupancy: ``(nx, ny, nz)`` bool.
    class_map: ``(nx, ny)`` int32 top-down classes (0 = background).
    voxel_class: ``(nx, ny, nz)`` int32 (0 = free or shelf).
  """

  occupancy: jax.Array
  class_map: jax.Array
  voxel_class: jax.Array


def points_inside(polytopes: Polytopes, points):
  """Which polytope contains each point: ``(inside_any (Q,), label (Q,))`` for points ``(Q, 3)``.

  ``label`` is the largest class id among the valid polytopes containing the point (0 if none, or if
  only class-0 polytopes do). The plane loop is unrolled over ``(M, Q)`` arrays (one fused kernel).
  """
  x, y, z = points[:, 0], points[:, 1], points[:, 2]
  inside = None
  for p in range(polytopes.num_planes):
    n0, n1, n2, d = (polytopes.planes[:, p, i:i + 1] for i in range(4))  # (M, 1)
    ok = n0 * x + n1 * y + n2 * z <= d
    inside = ok if inside is None else inside & ok
  inside = inside & polytopes.valid[:, None]
  return jnp.any(inside, axis=0), jnp.max(jnp.where(inside, polytopes.label[:, None], 0), axis=0)


def _sample_offsets(grid: GridSpec, s: int) -> np.ndarray:
  """``(s³, 3)`` offsets of the sub-cell centres from the voxel centre."""
  f = (np.arange(s) + 0.5) / s - 0.5
  o = np.stack(np.meshgrid(f, f, f, indexing="ij"), -1).reshape(-1, 3)
  return o * grid.voxel_size


def _voxelise(polytopes: Polytopes, grid: GridSpec, n_classes: int, config: GroundTruthConfig):
  nx, ny, nz = grid.shape
  s3 = config.supersample ** 3
  dtype = polytopes.planes.dtype
  offsets = jnp.asarray(_sample_offsets(grid, config.supersample), dtype)
  centres = jnp.asarray(grid.voxel_centers(), dtype)  # (nx, ny, nz, 3)

  def one_slice(c):  # (ny, nz, 3) → occupied (ny, nz), class (ny, nz)
    pts = (c[:, :, None, :] + offsets).reshape(-1, 3)
    occ, lab = points_inside(polytopes, pts)
    occ = occ.reshape(ny, nz, s3)
    lab = lab.reshape(ny, nz, s3)
    frac = jnp.mean(occ.astype(dtype), axis=-1)
    occupied = frac >= config.min_fraction
    if s3 == 1:
      cls = lab[..., 0]
    else:  # most frequent object class among the samples (ties → lower id)
      counts = jnp.sum(jax.nn.one_hot(lab, n_classes, dtype=jnp.int32) * (lab > 0)[..., None], axis=-2)
      cls = jnp.where(jnp.max(counts, axis=-1) > 0, jnp.argmax(counts, axis=-1), 0)
    return occupied, jnp.where(occupied, cls, 0).astype(jnp.int32)

  if config.slices_per_step is None or config.slices_per_step >= nx:
    occ, cls = jax.vmap(one_slice)(centres)
  else:
    occ, cls = jax.lax.map(one_slice, centres, batch_size=config.slices_per_step)
  return occ, cls


def _top_class(occupancy, voxel_class):
  """Class of the highest occupied voxel of each column (0 if the column is empty)."""
  nz = occupancy.shape[-1]
  k = jnp.arange(nz, dtype=jnp.int32)
  top = jnp.max(jnp.where(occupancy, k, -1), axis=-1)
  cls = jnp.take_along_axis(voxel_class, jnp.maximum(top, 0)[..., None], axis=-1)[..., 0]
  return jnp.where(top >= 0, cls, 0).astype(jnp.int32)


def ground_truth(scene: Scene, grid: GridSpec, library: ObjectLibrary | None = None,
                 shelf: ShelfSpec | None = None, config: GroundTruthConfig = GroundTruthConfig()) -> GroundTruth:
  """Ground-truth occupancy, voxel classes and top-down class map of one scene.

  Args:
    scene: a single `Scene`.
    grid: the `GridSpec` to voxelise on.
    library: the `ObjectLibrary` (default `default_library()`); shelf: the `ShelfSpec` (default
      ``ShelfSpec()``), used when ``config.include_shelf``.
    config: `GroundTruthConfig` (sampling rule, shelf flag).

  Returns:
    `GroundTruth` ``(occupancy (nx, ny, nz) bool, class_map (nx, ny) int32, voxel_class (nx, ny, nz)
    int32)``.
  """
  if not isinstance(grid, GridSpec):
    raise ValueError(f"grid must be a GridSpec, got {type(grid).__name__}")
  if not isinstance(config, GroundTruthConfig):
    raise ValueError(f"config must be a GroundTruthConfig, got {type(config).__name__}")
  check_scene(scene)
  library = resolve_library(library)
  polys = scene_polytopes(scene, library, shelf, include_shelf=config.include_shelf)
  occ, cls = _voxelise(polys, grid, library.n_classes, config)
  return GroundTruth(occ, _top_class(cls > 0, cls), cls)


@functools.lru_cache(maxsize=16)
def jitted_ground_truth(grid: GridSpec, library: ObjectLibrary | None = None, shelf: ShelfSpec | None = None,
                        config: GroundTruthConfig = GroundTruthConfig()):
  """``scene -> GroundTruth``: `ground_truth` jitted for one grid, library, shelf and config (built once per
  configuration and cached, so every caller shares its compiled program)."""
  return jax.jit(lambda scene: ground_truth(scene, grid, library, shelf, config))


def ground_truth_batch(scenes: Scene, grid: GridSpec, library: ObjectLibrary | None = None,
                       shelf: ShelfSpec | None = None, config: GroundTruthConfig = GroundTruthConfig()) -> GroundTruth:
  """`ground_truth` vmapped over stacked scenes (leading axis ``B`` on every field)."""
  check_scene(scenes, "scenes", batched=True)
  library = resolve_library(library)
  return jax.vmap(lambda s: ground_truth(s, grid, library, shelf, config))(scenes)


def column_fill(occupancy):
  """MEM's 2.5-D convention: every voxel at or below a column's highest occupied voxel is occupied."""
  occ = jnp.asarray(occupancy, bool)
  return jnp.flip(jnp.cumsum(jnp.flip(occ, -1), axis=-1) > 0, -1)
