"""MEM's random frontier push sampler (mem_reference.md §5.1, `pushing_utils.PushSampler`), in static shapes.

1. Threshold E[Φ^O] at ``occupancy_threshold`` (0.85), ignoring voxels lower than ``min_height`` above the
   floor (MEM drops its floor slices).
2. Frontier voxels: the first occupied voxel along +y (the front face seen from the robot) of every (x, z)
   column; per top-down cell keep the top-most one. Cells outside the shelf interior less ``wall_margin``
   (side walls) or within ``back_margin`` of the back wall are dropped, and so are cells lower than
   ``tall_fraction`` × the highest frontier (MEM's intended "tall" filter, §8 item 11; 0 disables it).
3. Up to ``n_points`` (80) start cells drawn uniformly without replacement (Gumbel top-k).
4. Per start, ``n_tries`` (10) targets drawn uniformly among the occupied top-down cells within
   ``target_radius`` (6 cm) of it — the 2-D occupancy (any occupied voxel above ``min_height``) eroded
   ``erosions`` (2) times with a 3 × 3 square, inside the interior — each with a length
   U(``push_length``) (5–25 cm). The start point is the cell centre moved ``start_offset`` (2 cm) towards
   the robot (−y, as MEM); the end is start + length · unit(target − start cell). The first try whose end
   lies in the shelf interior (less ``end_margin``) is kept (MEM: the first with a feasible Klampt path;
   there is no arm here), so at most one push per start and ≤ ``n_points`` candidates, padded.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax.belief import Belief, expected_occupancy
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.push import maps
from msmem_jax.push.candidates import PushCandidates
from msmem_jax.robot.workspace import ShelfSpec


@dataclasses.dataclass(frozen=True)
class FrontierConfig:
  """Parameters of MEM's random frontier push sampler (metres unless stated; hashable).

  Attributes:
    occupancy_threshold: E[Φ^O] above which a voxel is occupied (0.85).
    min_height: voxels whose centre is lower than this above the floor are ignored.
    back_margin: frontier cells closer than this to the back wall are dropped (MEM: 2.5 cm).
    wall_margin: frontier cells closer than this to the side walls are dropped (MEM: ≈ 5 mm).
    tall_fraction: keep frontier cells at least this fraction of the highest frontier's height (0: off).
    n_points: starts drawn = candidate capacity (80).
    target_radius: radius of the direction targets (6 cm).
    erosions: 3 × 3 erosions of the target map (2).
    n_tries: targets/lengths tried per start (10).
    push_length: (min, max) of the uniform push length (0.05, 0.25).
    start_offset: shift of the start towards the robot (−y) (0.02).
    tool_height: fingertip height above the floor (≈ 0.06).
    end_margin: distance kept between push ends and the interior's faces.
  """

  occupancy_threshold: float = 0.85
  min_height: float = 0.01
  back_margin: float = 0.025
  wall_margin: float = 0.005
  tall_fraction: float = 0.5
  n_points: int = 80
  target_radius: float = 0.06
  erosions: int = 2
  n_tries: int = 10
  push_length: tuple[float, float] = (0.05, 0.25)
  start_offset: float = 0.02
  tool_height: float = 0.06
  end_margin: float = 0.0

  def __post_init__(self):
    for name in ("n_points", "n_tries"):
      v = getattr(self, name)
      if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"FrontierConfig.{name} must be a positive integer, got {v!r}")
    if isinstance(self.erosions, bool) or not isinstance(self.erosions, (int, np.integer)) or self.erosions < 0:
      raise ValueError(f"FrontierConfig.erosions must be a non-negative integer, got {self.erosions!r}")
    if not (0.0 < self.occupancy_threshold < 1.0):
      raise ValueError(f"FrontierConfig.occupancy_threshold must lie in (0, 1), got {self.occupancy_threshold!r}")
    if not (0.0 <= self.tall_fraction <= 1.0):
      raise ValueError(f"FrontierConfig.tall_fraction must lie in [0, 1], got {self.tall_fraction!r}")
    for name in ("min_height", "back_margin", "wall_margin", "start_offset", "tool_height", "end_margin"):
      v = getattr(self, name)
      if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
        raise ValueError(f"FrontierConfig.{name} must be a finite number ≥ 0, got {v!r}")
    if not (self.target_radius > 0):
      raise ValueError(f"FrontierConfig.target_radius must be positive, got {self.target_radius!r}")
    l0, l1 = self.push_length
    if not (0.0 < l0 <= l1):
      raise ValueError(f"FrontierConfig.push_length must satisfy 0 < min ≤ max metres, got {self.push_length!r}")


def _masks(belief: Belief, grid: GridSpec, cfg: FrontierConfig, shelf: ShelfSpec):
  occ = expected_occupancy(belief) > cfg.occupancy_threshold
  zc = grid.origin[2] + (np.arange(grid.shape[2]) + 0.5) * grid.voxel_size - shelf.interior_lower[2]
  occ = occ & jnp.asarray(zc >= cfg.min_height - 1e-9)[None, None, :]
  xc = grid.origin[0] + (np.arange(grid.shape[0]) + 0.5) * grid.voxel_size
  yc = grid.origin[1] + (np.arange(grid.shape[1]) + 0.5) * grid.voxel_size
  lo, hi = shelf.interior_lower, shelf.interior_upper
  okx = (xc >= lo[0] + cfg.wall_margin) & (xc <= hi[0] - cfg.wall_margin)
  oky = (yc >= lo[1]) & (yc <= hi[1] - cfg.back_margin)
  cell_ok = jnp.asarray(okx[:, None] & oky[None, :])
  return occ, cell_ok, jnp.asarray(zc, jnp.float32)


def frontier_cells(belief: Belief, grid: GridSpec, config: FrontierConfig = FrontierConfig(),
                   shelf: ShelfSpec = ShelfSpec()):
  """MEM's push frontier: ``(mask (nx, ny) bool, top (nx, ny) int32)`` — cells holding a frontier voxel
  (after the wall/back/tall filters) and the z index of their top-most frontier voxel (−1 where none)."""
  belief.validate(grid)
  occ, cell_ok, zc = _masks(belief, grid, config, shelf)
  first = occ & (jnp.cumsum(occ.astype(jnp.int32), axis=1) == 1)  # first occupied voxel along +y per (x, z)
  nz = grid.shape[2]
  top = jnp.max(jnp.where(first, jnp.arange(nz)[None, None, :], -1), axis=-1).astype(jnp.int32)
  mask = (top >= 0) & cell_ok
  height = jnp.where(mask, zc[jnp.maximum(top, 0)], -jnp.inf)
  tall = height >= config.tall_fraction * jnp.max(height)
  mask = mask & tall
  return mask, jnp.where(mask, top, -1)


def target_map(belief: Belief, grid: GridSpec, config: FrontierConfig = FrontierConfig(),
               shelf: ShelfSpec = ShelfSpec()):
  """``(nx, ny)`` bool cells a random push may aim at: occupied columns, eroded, inside the interior."""
  occ, _, _ = _masks(belief, grid, config, shelf)
  occ2 = maps.erode(jnp.any(occ, axis=-1), config.erosions)
  return occ2 & jnp.asarray(maps.roi_mask(grid, shelf))


def _offsets(radius_cells: float) -> np.ndarray:
  r = int(math.floor(radius_cells))
  d = np.arange(-r, r + 1)
  off = np.stack(np.meshgrid(d, d, indexing="ij"), -1).reshape(-1, 2)
  n2 = (off ** 2).sum(1)
  return off[(n2 > 0) & (n2 <= radius_cells ** 2 + 1e-9)]


def random_frontier_pushes(belief: Belief, grid: GridSpec, key, config: FrontierConfig = FrontierConfig(),
                           shelf: ShelfSpec = ShelfSpec()) -> PushCandidates:
  """MEM's random frontier pushes: ≤ ``config.n_points`` candidates, padded (see the module doc).

  Args:
    belief: the `Belief` on ``grid``.
    grid: its `GridSpec` (static under jit).
    key: PRNG key (deterministic given it).
    config: `FrontierConfig` (static).
    shelf: the shelf compartment (static).

  Returns:
    `PushCandidates` of capacity ``n_points``; ``contact_xy`` is the frontier cell's centre.
  """
  cfg = config
  mask, _ = frontier_cells(belief, grid, cfg, shelf)
  targets = target_map(belief, grid, cfg, shelf)
  nx, ny = grid.shape2d
  vs = grid.voxel_size
  k_start, k_tgt, k_len = jax.random.split(key, 3)
  g = jax.random.gumbel(k_start, (nx * ny,))
  g = jnp.where(mask.reshape(-1), g, -jnp.inf)
  n = min(cfg.n_points, nx * ny)
  gv, flat = jax.lax.top_k(g, n)
  start_ok = jnp.isfinite(gv)
  ci, cj = flat // ny, flat % ny
  off = jnp.asarray(_offsets(cfg.target_radius / vs), jnp.int32)  # (O, 2)
  ti, tj = ci[:, None] + off[None, :, 0], cj[:, None] + off[None, :, 1]
  inb = (ti >= 0) & (ti < nx) & (tj >= 0) & (tj < ny)
  t_ok = inb & targets[jnp.clip(ti, 0, nx - 1), jnp.clip(tj, 0, ny - 1)]  # (n, O)
  has_t = jnp.any(t_ok, axis=1)
  logits = jnp.where(t_ok, 0.0, -jnp.inf)
  logits = jnp.where(has_t[:, None], logits, 0.0)
  pick = jax.random.categorical(k_tgt, logits[:, None, :], axis=-1, shape=(n, cfg.n_tries))  # (n, T)
  o = off[pick].astype(jnp.float32)  # (n, T, 2)
  d = o / jnp.linalg.norm(o, axis=-1, keepdims=True)
  length = jax.random.uniform(k_len, (n, cfg.n_tries), minval=cfg.push_length[0], maxval=cfg.push_length[1])
  centre = jnp.asarray(grid.origin[:2], jnp.float32) + (jnp.stack([ci, cj], -1).astype(jnp.float32) + 0.5) * vs
  start = centre - jnp.asarray([0.0, cfg.start_offset], jnp.float32)
  end = start[:, None, :] + length[..., None] * d
  lo = jnp.asarray(shelf.interior_lower[:2], jnp.float32) + cfg.end_margin
  hi = jnp.asarray(shelf.interior_upper[:2], jnp.float32) - cfg.end_margin
  feasible = has_t[:, None] & jnp.all((end >= lo) & (end <= hi), axis=-1)
  first = jnp.argmax(feasible, axis=1)
  valid = start_ok & jnp.any(feasible, axis=1)
  end = jnp.take_along_axis(end, first[:, None, None], axis=1)[:, 0]
  height = jnp.full((n,), shelf.interior_lower[2] + cfg.tool_height, jnp.float32)
  cands = PushCandidates(start_xy=start, end_xy=end, height=height, valid=valid, contact_xy=centre,
                         poi=jnp.full((n,), -1, jnp.int32), occluder=jnp.full((n,), -1, jnp.int32),
                         score=jnp.zeros((n,), jnp.float32)).masked()
  return cands.pad(cfg.n_points) if n < cfg.n_points else cands
