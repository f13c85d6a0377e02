"""Random shelf scenes: upright objects with random yaw and non-overlapping footprints.

`sample_scene` follows MEM's placement (mem_reference.md §6.2): objects are added one by one until the
footprint area fraction of the compartment floor reaches a target drawn from ``fill_range``; each new
footprint goes to a random free position, found as the complement of the Minkowski sum of the placed
footprints (rasterised, like MEM's 1 cm-grid Minkowski search) and then verified exactly with a
separating-axis test on the convex footprint polygons (with a minimum gap). ``hard=True`` puts tall
objects in the front part of the shelf and short ones behind them (MEM's ``sample_hard``).

Placement is host-side numpy, seeded from the `jax.random` key, so the same key gives the same scene.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy.signal import fftconvolve

from msmem_jax.sim.library import default_library, footprint
from msmem_jax.sim.types import ObjectLibrary, Scene, ShelfSpec


@dataclasses.dataclass(frozen=True)
class SceneConfig:
  """How `sample_scene` fills the shelf.

  Attributes:
    capacity: number of object slots N of the returned `Scene` (static size).
    fill_range: ``(low, high)`` fraction of the interior floor area covered by footprints; a target is
      drawn uniformly in the range for every scene. Within ``[0, 0.9]``.
    class_names: classes to draw from (default: all classes of the library).
    class_weights: relative draw probabilities, one per class name (default: uniform).
    hard: put tall objects (height ≥ ``tall_height``) in the front ``front_fraction`` of the depth and
      short ones behind them.
    tall_height: height (metres) from which an object counts as tall for ``hard``.
    front_fraction: depth fraction of the front region for ``hard``, in (0, 1).
    min_gap: minimum distance between footprints (metres).
    wall_margin: minimum distance of footprints to the side and back walls and the front edge (metres).
    max_yaw: yaw is drawn uniformly in ``[0, max_yaw)`` (MEM: π).
    max_tries: failed placements (no free position) allowed per scene attempt before it is restarted.
    max_restarts: scene attempts before `sample_scene` gives up.
    resolution: cell size (metres) of the rasterised free-position search.
    lift: objects start this far above the floor (metres), so the first contact is a gentle drop.
  """

  capacity: int = 32
  fill_range: tuple[float, float] = (0.30, 0.45)
  class_names: tuple[str, ...] | None = None
  class_weights: tuple[float, ...] | None = None
  hard: bool = False
  tall_height: float = 0.15
  front_fraction: float = 0.5
  min_gap: float = 0.005
  wall_margin: float = 0.005
  max_yaw: float = math.pi
  max_tries: int = 200
  max_restarts: int = 20
  resolution: float = 0.005
  lift: float = 0.0005

  def __post_init__(self):
    if isinstance(self.capacity, bool) or not float(self.capacity).is_integer() or int(self.capacity) < 1:
      raise ValueError(f"capacity must be a positive integer, got {self.capacity!r}")
    fr = tuple(float(v) for v in self.fill_range)
    if len(fr) != 2 or not all(math.isfinite(v) for v in fr) or not (0.0 <= fr[0] <= fr[1] <= 0.9):
      raise ValueError(f"fill_range must be (low, high) with 0 <= low <= high <= 0.9, got {self.fill_range!r}")
    object.__setattr__(self, "fill_range", fr)
    if self.class_names is not None:
      names = tuple(self.class_names)
      if not names or not all(isinstance(n, str) for n in names) or len(set(names)) != len(names):
        raise ValueError(f"class_names must be a non-empty tuple of distinct names, got {self.class_names!r}")
      object.__setattr__(self, "class_names", names)
    if self.class_weights is not None:
      w = tuple(float(v) for v in self.class_weights)
      if any(not math.isfinite(v) or v < 0 for v in w) or sum(w) <= 0:
        raise ValueError(f"class_weights must be non-negative with a positive sum, got {self.class_weights!r}")
      if self.class_names is not None and len(w) != len(self.class_names):
        raise ValueError(f"class_weights must have one entry per class_names entry "
                         f"({len(self.class_names)}), got {len(w)}")
      object.__setattr__(self, "class_weights", w)
    for name in ("min_gap", "wall_margin", "lift"):
      v = float(getattr(self, name))
      if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a non-negative number of metres, got {getattr(self, name)!r}")
    for name in ("tall_height", "resolution", "max_yaw"):
      v = float(getattr(self, name))
      if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
    if not 0.0 < float(self.front_fraction) < 1.0:
      raise ValueError(f"front_fraction must lie in (0, 1), got {self.front_fraction!r}")
    for name in ("max_tries", "max_restarts"):
      if int(getattr(self, name)) < 1:
        raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")

  def resolve(self, library: ObjectLibrary, shelf: ShelfSpec) -> tuple[list[int], np.ndarray]:
    """Class ids and normalised weights to draw from; checks the classes against library and shelf.

    Raises:
      ValueError: unknown class name (``class_names``), a class that does not fit the shelf
        (``class_names``), or ``class_weights`` of the wrong length.
    """
    known = [c.name for c in library.classes]
    names = self.class_names if self.class_names is not None else tuple(known)
    unknown = [n for n in names if n not in known]
    if unknown:
      raise ValueError(f"class_names: unknown object classes {unknown}; the library has {known}")
    if self.class_weights is not None and len(self.class_weights) != len(names):
      raise ValueError(f"class_weights must have one entry per class ({len(names)}), got {len(self.class_weights)}")
    lo, hi = np.asarray(shelf.interior_lower), np.asarray(shelf.interior_upper)
    size = hi - lo
    free_xy = min(size[0], size[1]) - 2.0 * self.wall_margin
    ids = []
    for n in names:
      c = library.by_name(n)
      he = c.half_extents
      radius = float(np.max(np.linalg.norm(np.asarray(c.vertices, np.float64)[:, :2], axis=1)))
      if 2.0 * he[2] + self.lift >= size[2]:
        raise ValueError(f"class_names: {n!r} is {2 * he[2]:.3f} m tall, taller than the shelf interior "
                         f"({size[2]:.3f} m)")
      if 2.0 * radius > free_xy:
        raise ValueError(f"class_names: {n!r} footprint ({2 * radius:.3f} m across) does not fit the shelf "
                         f"floor at every yaw ({free_xy:.3f} m)")
      ids.append(c.class_id)
    w = np.ones(len(ids)) if self.class_weights is None else np.asarray(self.class_weights, np.float64)
    return ids, w / w.sum()


# ------------------------------------------------------------------------------ 2-D geometry
def _yaw_matrix(yaw: float) -> np.ndarray:
  c, s = math.cos(yaw), math.sin(yaw)
  return np.array([[c, -s], [s, c]])


def _edges(poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Unit outward edge normals and offsets of a counter-clockwise convex polygon."""
  e = np.roll(poly, -1, axis=0) - poly
  n = np.stack([e[:, 1], -e[:, 0]], -1)
  n = n / np.linalg.norm(n, axis=1, keepdims=True)
  return n, np.einsum("ij,ij->i", n, poly)


def polygon_gap(p: np.ndarray, q: np.ndarray) -> float:
  """Largest separation of two convex polygons along their edge normals (SAT).

  Positive: separated by at least that distance (a lower bound of the true distance); ≤ 0: overlapping.
  """
  best = -np.inf
  for a, b in ((p, q), (q, p)):
    n, _ = _edges(a)
    sa, sb = a @ n.T, b @ n.T
    best = max(best, float(np.max(sb.min(0) - sa.max(0))))
  return best


def polygon_area(poly: np.ndarray) -> float:
  """Shoelace area of a simple polygon ``(M, 2)``."""
  x, y = poly[:, 0], poly[:, 1]
  return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def scene_footprints(scene: Scene, library: ObjectLibrary | None = None) -> list[np.ndarray]:
  """World footprint polygons ``(M, 2)`` of the valid objects of an unbatched `Scene` (slot order).

  Uses each object's yaw (rotation about z); meaningful for upright objects.
  """
  library = library or default_library()
  out = []
  cls, pos, quat, valid = (np.asarray(a) for a in (scene.class_id, scene.pos, scene.quat, scene.valid))
  for i in np.flatnonzero(valid & (cls > 0)):
    w, x, y, z = quat[i].astype(np.float64)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    fp = footprint(library.classes[int(cls[i]) - 1])
    out.append(fp @ _yaw_matrix(yaw).T + pos[i, :2].astype(np.float64))
  return out


def fill_fraction(scene: Scene, library: ObjectLibrary | None = None, shelf: ShelfSpec | None = None) -> float:
  """Footprint area of the valid objects over the interior floor area."""
  shelf = shelf or ShelfSpec()
  lo, hi = np.asarray(shelf.interior_lower), np.asarray(shelf.interior_upper)
  return sum(polygon_area(p) for p in scene_footprints(scene, library)) / float((hi[0] - lo[0]) * (hi[1] - lo[1]))


class _Raster:
  """Occupancy of the shelf floor on a cell grid, for the Minkowski free-position search."""

  def __init__(self, lo: np.ndarray, hi: np.ndarray, res: float):
    self.res = res
    self.shape = tuple(int(v) for v in np.maximum(1, np.ceil((hi[:2] - lo[:2]) / res)))
    self.x = lo[0] + (np.arange(self.shape[0]) + 0.5) * res
    self.y = lo[1] + (np.arange(self.shape[1]) + 0.5) * res
    self.occ = np.zeros(self.shape, np.float64)

  def kernel(self, poly: np.ndarray, grow: float) -> np.ndarray:
    """Cells (odd-sized window centred on the polygon origin) within ``grow`` of the polygon."""
    r = int(math.ceil((np.abs(poly).max() + grow) / self.res)) + 1
    off = (np.arange(-r, r + 1)) * self.res
    pts = np.stack(np.meshgrid(off, off, indexing="ij"), -1)
    n, d = _edges(poly)
    return (np.max(pts @ n.T - d, axis=-1) <= grow).astype(np.float64)

  def add(self, poly: np.ndarray, grow: float) -> None:
    pts = np.stack(np.meshgrid(self.x, self.y, indexing="ij"), -1)
    n, d = _edges(poly)
    self.occ = np.maximum(self.occ, (np.max(pts @ n.T - d, axis=-1) <= grow).astype(np.float64))

  def free_centres(self, poly: np.ndarray, grow: float) -> np.ndarray:
    """Boolean ``shape`` mask of cell centres where ``poly`` placed there misses the occupied cells."""
    if not self.occ.any():
      return np.ones(self.shape, bool)
    k = self.kernel(poly, grow)
    hit = fftconvolve(self.occ, k[::-1, ::-1], mode="same")
    return hit < 0.5


def _rng_from_key(key) -> np.random.Generator:
  key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
  if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
    key = jax.random.key_data(key)
  data = np.asarray(key).astype(np.uint32).ravel()
  return np.random.default_rng([int(v) for v in data])


def sample_scene(key, config: SceneConfig | None = None, library: ObjectLibrary | None = None,
                 shelf: ShelfSpec | None = None) -> Scene:
  """Sample a shelf scene (reproducible: the same key gives the same scene).

  Args:
    key: a `jax.random` key (typed or raw uint32).
    config: placement settings (default `SceneConfig()`).
    library: object classes (default `default_library()`).
    shelf: the compartment (default `ShelfSpec()`).

  Returns:
    An unbatched `Scene` with ``config.capacity`` slots; the first slots hold the placed objects
    (upright, at rest ``config.lift`` above the floor, random yaw), the rest are empty.

  Raises:
    ValueError: a bad config (see `SceneConfig.resolve`).
    RuntimeError: no scene within the fill range was found in ``max_restarts`` attempts (too small a
      capacity, too high a fill or too large a ``min_gap``).
  """
  config = config or SceneConfig()
  library = library or default_library()
  shelf = shelf or ShelfSpec()
  ids, weights = config.resolve(library, shelf)
  rng = _rng_from_key(key)
  lo, hi = np.asarray(shelf.interior_lower, np.float64), np.asarray(shelf.interior_upper, np.float64)
  area = float((hi[0] - lo[0]) * (hi[1] - lo[1]))
  fps = {cid: footprint(library.classes[cid - 1]) for cid in ids}
  fp_area = {cid: polygon_area(fps[cid]) for cid in ids}
  tall = {cid: 2.0 * float(library.classes[cid - 1].half_extents[2]) >= config.tall_height for cid in ids}
  best = None
  for _ in range(config.max_restarts):
    placed = _attempt(rng, config, ids, weights, fps, fp_area, tall, lo, hi, area)
    fill = sum(fp_area[c] for c, _, _ in placed) / area
    if config.fill_range[0] - 1e-9 <= fill <= config.fill_range[1] + 1e-9:
      best = placed
      break
  if best is None:
    raise RuntimeError(f"sample_scene: no scene with fill in {config.fill_range} after {config.max_restarts} "
                       f"attempts (last fill {fill:.3f} with {len(placed)} objects); raise capacity "
                       f"({config.capacity}) or max_tries, or lower fill_range / min_gap")
  n = config.capacity
  cls = np.zeros((n,), np.int32)
  pos = np.zeros((n, 3), np.float32)
  quat = np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (n, 1))
  valid = np.zeros((n,), bool)
  for i, (cid, xy, yaw) in enumerate(best):
    cls[i] = cid
    pos[i] = (xy[0], xy[1], lo[2] + float(library.classes[cid - 1].half_extents[2]) + config.lift)
    quat[i] = (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))
    valid[i] = True
  return Scene(jnp.asarray(cls), jnp.asarray(pos), jnp.asarray(quat), jnp.asarray(valid))


def _attempt(rng, config, ids, weights, fps, fp_area, tall, lo, hi, area):
  """One placement attempt: add objects until the drawn target fill is reached or placement fails."""
  target = rng.uniform(*config.fill_range) * area
  cap = config.fill_range[1] * area
  raster = _Raster(lo, hi, config.resolution)
  grow = config.min_gap + 0.5 * math.sqrt(2.0) * config.resolution
  placed: list[tuple[int, np.ndarray, float]] = []
  polys: list[np.ndarray] = []
  filled, failures = 0.0, 0
  split = lo[1] + config.front_fraction * (hi[1] - lo[1])
  ids = np.asarray(ids)
  while filled < target and len(placed) < config.capacity and failures < config.max_tries:
    room = np.array([filled + fp_area[c] <= cap + 1e-12 for c in ids])
    if not room.any():
      break
    w = np.where(room, weights, 0.0)
    cid = int(rng.choice(ids, p=w / w.sum()))
    yaw = float(rng.uniform(0.0, config.max_yaw))
    poly = fps[cid] @ _yaw_matrix(yaw).T
    # centre bounds: footprint inside the floor (with margins), and the hard-layout region
    m = config.wall_margin
    xmin, xmax = lo[0] + m - poly[:, 0].min(), hi[0] - m - poly[:, 0].max()
    ymin, ymax = lo[1] + m - poly[:, 1].min(), hi[1] - m - poly[:, 1].max()
    if config.hard:
      if tall[cid]:
        ymax = min(ymax, split)
      else:
        ymin = max(ymin, split)
    ok = raster.free_centres(poly, grow)
    ok &= ((raster.x >= xmin) & (raster.x <= xmax))[:, None] & ((raster.y >= ymin) & (raster.y <= ymax))[None, :]
    cells = np.argwhere(ok)
    success = False
    for _ in range(8):
      if len(cells) == 0:
        break
      j = int(rng.integers(len(cells)))
      xy = np.array([raster.x[cells[j, 0]], raster.y[cells[j, 1]]])
      cand = poly + xy
      if all(polygon_gap(cand, q) >= config.min_gap for q in polys):
        success = True
        break
      cells = np.delete(cells, j, axis=0)
    if not success:
      failures += 1
      continue
    placed.append((cid, xy, yaw))
    polys.append(cand)
    raster.add(cand, config.min_gap)
    filled += fp_area[cid]
  return placed


def sample_scenes(key, n: int, config: SceneConfig | None = None, library: ObjectLibrary | None = None,
                  shelf: ShelfSpec | None = None) -> Scene:
  """``n`` scenes from ``jax.random.split(key, n)``, stacked along a leading batch axis."""
  scenes = [sample_scene(k, config, library, shelf) for k in jax.random.split(key, n)]
  return jax.tree.map(lambda *x: jnp.stack(x), *scenes)


def yaw_of(quat: Sequence[float]) -> float:
  """Yaw (rotation about world z) of a MuJoCo (w, x, y, z) quaternion."""
  w, x, y, z = (float(v) for v in quat)
  return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
