"""Depth and class images of shelf scenes by ray casting convex polytopes in JAX (no OpenGL).

Every object is a convex polytope (`msmem_jax.sim.types`); `scene_polytopes` moves the library's
object-frame half-spaces ``n·x ≤ d`` into the world frame and appends the shelf boards (class 0). A ray
``o + t·u`` (unit ``u``) meets a polytope on the interval ``[t_in, t_out]`` with (Kay–Kajiya slabs /
half-space clipping)

  t_in  = max over front-facing planes (n·u < 0) of (d − n·o) / (n·u),
  t_out = min over back-facing planes  (n·u > 0) of (d − n·o) / (n·u),

and misses it when ``t_in > t_out``, when ``t_out < 0`` (the polytope is behind), or when the ray runs
parallel to a plane (n·u = 0) on its outer side (d − n·o < 0). The hit distance is ``t_in``; a ray that
starts inside (``t_in < 0 ≤ t_out``) hits the exit face at ``t_out``, as `mujoco.mj_ray` does.

Forms, all pure and composable with ``jit``/``vmap``:

* `cast_ray` — one ray against a `Polytopes` set → `Hits` (distance, class label, polytope index).
* `cast_rays` — a flat batch of rays, in tiles of consecutive rays (vmapped, and chunked with
  `jax.lax.map` every ``chunk_size`` rays so memory stays O(chunk × polytopes)); a shared origin
  ``(3,)`` is cheaper than per-ray origins.
* `render_rays` / `render` — optical-axis depth and class images of one camera.
* `render_views` (a `ViewPool`, vmapped over views) and `render_worlds` (stacked `Scene`\\ s, vmapped
  over worlds and views).

Two casting methods give identical hits (`CastConfig.method`): ``"dense"`` tests every (ray, polytope)
pair in one fused kernel; ``"culled"`` intersects each ray with every polytope's bounding box first and
runs the exact test only on the boxes it enters, nearest first, stopping once the next box starts beyond
the best hit (exact, not an approximation).

Image conventions match `msmem_jax.geometry.camera` (OpenCV camera-to-world poses, optical-axis
depth) and `msmem_jax.belief.integrate_observation`: depth is NaN where there is no return (nothing hit,
or beyond ``far``), class ids are 0 for shelf/background hits, 1..K for objects and −1 for no return.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax._validate import check_pose, check_shape, is_concrete
from msmem_jax.geometry.camera import MEM_FAR, Intrinsics, ViewPool, camera_rays
from msmem_jax.sim import render_pallas
from msmem_jax.sim.raymath import AABB_PAD, box_entry, clip_by_plane, interval_hit, safe_inverse
from msmem_jax.sim.types import ObjectLibrary, Scene, ShelfSpec
from msmem_jax import _linalg as L

__all__ = [
    "CastConfig", "Hits", "Polytopes", "box_planes", "cast_ray", "cast_rays", "quat_to_mat", "render",
    "render_rays", "render_views", "render_worlds", "scene_polytopes", "shelf_polytopes",
]


# ---------------------------------------------------------------------------------------- types
@struct.dataclass
class Polytopes:
  """A padded set of world-frame convex polytopes (static count ``M``, ``P`` planes each).

  Attributes:
    planes: ``(M, P, 4)`` half-spaces ``[n, d]`` with unit ``n``: a point is inside ⇔ n·x ≤ d for all
      ``P`` planes (padding repeats a real plane, so it changes nothing).
    label: ``(M,)`` int32 class id (0 = shelf/background, 1..K objects).
    valid: ``(M,)`` bool; invalid (padded or removed) polytopes are never hit.
    lower, upper: ``(M, 3)`` world-frame axis-aligned bounding box (used for culling).
  """

  planes: jax.Array
  label: jax.Array
  valid: jax.Array
  lower: jax.Array
  upper: jax.Array

  @property
  def count(self) -> int:
    return self.planes.shape[-3]

  @property
  def num_planes(self) -> int:
    return self.planes.shape[-2]


class Hits(NamedTuple):
  """The nearest hit of each ray.

  Attributes:
    t: ray length to the hit (``inf`` where nothing is hit within ``t_max``).
    label: int32 class id of the hit polytope (−1 where nothing is hit).
    index: int32 index of the hit polytope in the `Polytopes` set (−1 where nothing is hit).
  """

  t: jax.Array
  label: jax.Array
  index: jax.Array


@dataclasses.dataclass(frozen=True)
class CastConfig:
  """How rays are cast (hashable, so it can be a static argument). All methods give the same hits.

  Attributes:
    method: ``"auto"`` (default) — ``"pallas"`` on a GPU (the fastest there; BENCHMARKS.md, "Depth + class rendering"), ``"dense"``
      elsewhere; everything computes in float32 whatever the input dtype. ``"dense"`` — every (ray, polytope)
      pair gets the full half-space test: M·P plane tests per ray in one branch-free fused kernel. ``"culled"`` — per tile of rays, each ray is first
      intersected with every polytope's world-frame bounding box (3 slabs; a lower bound on the hit
      distance); polytopes are then tested exactly ``group_size`` at a time, nearest box first, in a
      `jax.lax.while_loop` that stops once every ray's best hit lies before all untested boxes (1–3
      rounds for most tiles of a shelf view). Under ``vmap`` the loop runs as many rounds as the worst
      tile of a chunk needs. It is kept for GPUs without the Triton kernel: there it beats ``"dense"`` on
      single-world batches and loses on CPUs and many-world batches (BENCHMARKS.md, "Depth + class rendering");
      `experiments/bench_camera.py --methods dense,culled,pallas` times them on the device at hand.
      ``"pallas"`` — one fused GPU kernel program per tile (`msmem_jax.sim.render_pallas`): the tile's
      polytopes nearest-first, each skipped unless some ray enters its box before its best hit, stopping
      once the rest lie beyond every ray's hit; off the GPU it runs in the (slow) Pallas interpreter.
    tile_shape: ``(rows, cols)`` image patch per tile: `render`/`render_views` cast each patch as one
      tile, `cast_rays` uses runs of ``rows·cols`` consecutive rays (the culled and pallas methods care;
      for ``"pallas"`` a tile of ``rows·cols`` rays is one kernel program, padded to a power of two).
    group_size: polytopes tested together per culled round.
    chunk_size: rays per `jax.lax.map` step (``None``: all rays at once). Bounds memory to
      O(chunk_size × M). On XLA:CPU small chunks are markedly slower (a loop body compiles worse), so
      the default is large.
  """

  method: str = "auto"
  tile_shape: tuple[int, int] = (8, 8)
  group_size: int = 4
  chunk_size: int | None = 1 << 20

  def __post_init__(self):
    if self.method not in METHODS:
      raise ValueError(f"method must be one of {', '.join(repr(m) for m in METHODS)}, got {self.method!r}")
    ts = tuple(self.tile_shape) if isinstance(self.tile_shape, (tuple, list)) else None
    if ts is None or len(ts) != 2 or not all(_is_pos_int(v) for v in ts):
      raise ValueError(f"tile_shape must be two positive integers (rows, cols), got {self.tile_shape!r}")
    object.__setattr__(self, "tile_shape", (int(ts[0]), int(ts[1])))
    if not _is_pos_int(self.group_size):
      raise ValueError(f"group_size must be a positive integer, got {self.group_size!r}")
    object.__setattr__(self, "group_size", int(self.group_size))
    if self.chunk_size is not None:
      if not _is_pos_int(self.chunk_size):
        raise ValueError(f"chunk_size must be a positive integer or None, got {self.chunk_size!r}")
      object.__setattr__(self, "chunk_size", int(self.chunk_size))

  @property
  def tile_size(self) -> int:
    return self.tile_shape[0] * self.tile_shape[1]


def _is_pos_int(v) -> bool:
  return not isinstance(v, (bool, np.bool_)) and isinstance(v, (int, np.integer, float)) and float(v).is_integer() \
      and int(v) > 0


# ------------------------------------------------------------------------------------ polytopes
def quat_to_mat(quat):
  """Rotation matrices ``(..., 3, 3)`` of MuJoCo (w, x, y, z) quaternions ``(..., 4)`` (normalised here)."""
  q = jnp.asarray(quat)
  q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
  w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  rows = [
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
  ]
  return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def box_planes(lower, upper):
  """Half-spaces ``(..., 6, 4)`` of axis-aligned boxes with corners ``lower``/``upper`` ``(..., 3)``."""
  lo = jnp.asarray(lower)
  hi = jnp.asarray(upper)
  eye = jnp.eye(3, dtype=lo.dtype)
  n = jnp.concatenate([-eye, eye])  # (6, 3)
  d = jnp.concatenate([-lo, hi], axis=-1)  # (..., 6)
  return jnp.concatenate([jnp.broadcast_to(n, d.shape + (3,)), d[..., None]], axis=-1)


def _pad_planes(planes, p: int):
  """Pad ``(..., Q, 4)`` to ``(..., p, 4)`` by repeating the first plane."""
  q = planes.shape[-2]
  if q == p:
    return planes
  rep = jnp.broadcast_to(planes[..., :1, :], planes.shape[:-2] + (p - q, 4))
  return jnp.concatenate([planes, rep], axis=-2)


def shelf_polytopes(shelf: ShelfSpec | None = None, num_planes: int = 6, dtype=jnp.float32) -> Polytopes:
  """The shelf's floor, ceiling, side and back boards (`ShelfSpec.boxes`) as class-0 polytopes."""
  shelf = ShelfSpec() if shelf is None else shelf
  if not isinstance(shelf, ShelfSpec):
    raise ValueError(f"shelf must be a ShelfSpec or None, got {type(shelf).__name__}")
  if num_planes < 6:
    raise ValueError(f"num_planes must be ≥ 6 for box boards, got {num_planes}")
  lo, hi = shelf.boxes()
  lo, hi = jnp.asarray(lo, dtype), jnp.asarray(hi, dtype)
  m = lo.shape[0]
  return Polytopes(_pad_planes(box_planes(lo, hi), num_planes), jnp.zeros((m,), jnp.int32),
                   jnp.ones((m,), bool), lo, hi)


def resolve_library(library) -> ObjectLibrary:
  if library is None:
    try:
      from msmem_jax.sim.library import default_library  # pylint: disable=import-outside-toplevel
    except ImportError as e:  # pragma: no cover - depends on the other module
      raise ValueError("library is None but msmem_jax.sim.library.default_library is unavailable; "
                       "pass an ObjectLibrary") from e
    library = default_library()
  if not isinstance(library, ObjectLibrary):
    raise ValueError(f"library must be an ObjectLibrary or None, got {type(library).__name__}")
  return library


def check_scene(scene, name: str = "scene", batched: bool = False) -> int | None:
  """Raise a ValueError unless ``scene`` is a `Scene` with consistent ``(N, ...)`` (or ``(B, N, ...)``) fields.

  Returns the batch size ``B`` when ``batched`` (else ``None``).
  """
  if not isinstance(scene, Scene):
    raise ValueError(f"{name} must be a Scene, got {type(scene).__name__}")
  lead = (None, None) if batched else (None,)
  check_shape(f"{name}.class_id", scene.class_id, lead)
  shape = tuple(np.shape(scene.class_id))
  check_shape(f"{name}.pos", scene.pos, shape + (3,))
  check_shape(f"{name}.quat", scene.quat, shape + (4,))
  check_shape(f"{name}.valid", scene.valid, shape)
  return shape[0] if batched else None


def scene_polytopes(scene: Scene, library: ObjectLibrary | None = None, shelf: ShelfSpec | None = None,
                    include_shelf: bool = True) -> Polytopes:
  """World-frame polytopes of a scene's objects, then (optionally) the shelf boards.

  Args:
    scene: a single `Scene` with capacity ``N``.
    library: the `ObjectLibrary` its class ids refer to (default: `default_library()`).
    shelf: the `ShelfSpec` (default ``ShelfSpec()``).
    include_shelf: append the 5 shelf boards as class-0 polytopes.

  Returns:
    `Polytopes` with ``M = N (+ 5)`` entries, ``P = max(library planes, 6)`` planes each. Entry ``i < N``
    is scene slot ``i`` (valid ⇔ ``scene.valid[i]`` and ``1 ≤ class_id[i] ≤ K``).
  """
  check_scene(scene)
  library = resolve_library(library)
  dtype = jnp.result_type(jnp.asarray(scene.pos).dtype, jnp.float32)
  lib_planes = jnp.asarray(library.planes, dtype)  # (K+1, P, 4)
  lib_verts = jnp.asarray(library.vertices, dtype)  # (K+1, V, 3)
  k = library.n_classes - 1
  cid = jnp.asarray(scene.class_id, jnp.int32)
  pos = jnp.asarray(scene.pos, lib_planes.dtype)
  rot = quat_to_mat(jnp.asarray(scene.quat, lib_planes.dtype))  # (N, 3, 3)
  safe = jnp.clip(cid, 0, k)
  p_obj = lib_planes[safe]  # (N, P, 4)
  n_w = L.einsum("nij,npj->npi", rot, p_obj[..., :3])
  d_w = p_obj[..., 3] + L.einsum("npi,ni->np", n_w, pos)
  v_w = L.einsum("nij,nvj->nvi", rot, lib_verts[safe]) + pos[:, None, :]
  planes = jnp.concatenate([n_w, d_w[..., None]], axis=-1)
  num_planes = max(int(lib_planes.shape[1]), 6)
  objs = Polytopes(_pad_planes(planes, num_planes), cid, jnp.asarray(scene.valid, bool) & (cid >= 1) & (cid <= k),
                   v_w.min(axis=1), v_w.max(axis=1))
  if not include_shelf:
    return objs
  boards = shelf_polytopes(shelf, num_planes, lib_planes.dtype)
  return jax.tree.map(lambda a, b: jnp.concatenate([a, b.astype(a.dtype)]), objs, boards)


# --------------------------------------------------------------------------------------- casting
#: Casting methods of `CastConfig` (all give the same hits).
METHODS = ("dense", "culled", "pallas", "auto")

def _slab_hits(planes, origin, dirs):
  """Hit distance of ``T`` rays with ``k`` polytopes: ``planes (k, P, 4)``, ``origin (3,)`` (shared) or
  ``(T, 3)``, ``dirs (T, 3)`` → ``(k, T)``, inf where missed.

  The plane loop is unrolled and works on ``(k, T)`` arrays (no reductions over small minor axes), and
  each division feeds exactly one select, so XLA fuses the whole loop into one elementwise kernel.
  A back-facing or parallel plane (n·u ≥ 0, including −0) contributes ``(d − n·o) / |n·u|`` to
  ``t_out``: for a parallel plane that is ``−inf`` when the origin lies outside it (the ray misses) and
  ``+inf`` when inside (no constraint); a ray lying exactly in a face plane gives NaN and misses
  (a measure-zero grazing case).
  """
  o = [origin[..., i] for i in range(3)]  # () or (T,)
  u = [dirs[:, i] for i in range(3)]  # (T,)
  t_in = t_out = None
  for p in range(planes.shape[-2]):
    t_in, t_out = clip_by_plane(t_in, t_out, [planes[:, p, i:i + 1] for i in range(3)], planes[:, p, 3:4], o, u)
  return interval_hit(t_in, t_out)


def _box_entry(lower, upper, origin, dirs):
  """Ray length at which each of ``T`` rays enters each AABB ``(M, 3)`` → ``(M, T)`` (≥ 0; inf: missed)."""
  return box_entry([lower[:, i:i + 1] for i in range(3)], [upper[:, i:i + 1] for i in range(3)],
                   [origin[..., i] for i in range(3)], [safe_inverse(dirs[:, i]) for i in range(3)])


def _finish(polytopes, t_best, idx, t_max):
  hit = (t_best <= t_max) & (t_best < jnp.inf)
  return Hits(jnp.where(hit, t_best, jnp.asarray(jnp.inf, t_best.dtype)),
              jnp.where(hit, polytopes.label[idx], -1).astype(jnp.int32), jnp.where(hit, idx, -1).astype(jnp.int32))


def _nearest(t, ids, best_t=None, best_i=None):
  """Running nearest hit over the rows of ``t (k, T)`` (row ``c`` is polytope ``ids[c]``).

  ``t`` is materialised first (`jax.lax.optimization_barrier`) and then scanned with one compare/select
  per row: on XLA:CPU this is several times faster than a variadic ``argmin`` reduction or than letting
  the half-space chain fuse into several consumers. Exact ties go to the lower polytope index (as
  ``argmin`` over all polytopes would), whatever order the rows come in.
  """
  t = jax.lax.optimization_barrier(t)
  start, ordered = 0, best_t is None
  if ordered:
    best_t, best_i, start = t[0], jnp.broadcast_to(ids[0], t.shape[1:]).astype(jnp.int32), 1
  for c in range(start, t.shape[0]):
    better = t[c] < best_t
    if not ordered:  # rows arrive out of index order: break exact ties by the lower index
      better = better | ((t[c] == best_t) & (ids[c] < best_i))
    best_t = jnp.where(better, t[c], best_t)
    best_i = jnp.where(better, ids[c], best_i)
  return best_t, best_i


def _tile_dense(polytopes: Polytopes, origin, dirs, t_max, config):
  del config
  t = _slab_hits(polytopes.planes, origin, dirs)  # (M, T)
  t = jnp.where(polytopes.valid[:, None], t, jnp.inf)
  best_t, best_i = _nearest(t, jnp.arange(polytopes.count, dtype=jnp.int32))
  return _finish(polytopes, best_t, best_i, t_max)


def _tile_culled(polytopes: Polytopes, origin, dirs, t_max, config):
  """Exact nearest hits of one coherent tile of ``T`` rays, testing polytopes nearest-box-first in groups.

  Each ray's entry distance into every (padded) bounding box is a lower bound on its hit distance there.
  Polytopes are sorted by their smallest entry over the tile and tested ``k = group_size`` at a time
  (one small gather per tile, dense inside the group); the loop ends once, for every ray, all untested
  boxes start beyond its best hit (or all polytopes were tested).
  """
  m = polytopes.count
  k = min(config.group_size, m)
  n_groups = -(-m // k)
  pad = jnp.asarray(AABB_PAD, dirs.dtype)
  inf = jnp.asarray(jnp.inf, dirs.dtype)
  entry = _box_entry(polytopes.lower - pad, polytopes.upper + pad, origin, dirs)  # (M, T)
  entry = jnp.where(polytopes.valid[:, None] & (entry <= t_max[None, :]), entry, inf)
  tile_entry = jnp.min(entry, axis=1)  # (M,)
  order = jnp.argsort(tile_entry).astype(jnp.int32)
  rank = jnp.zeros((m,), jnp.int32).at[order].set(jnp.arange(m, dtype=jnp.int32))
  order = jnp.concatenate([order, jnp.broadcast_to(order[-1:], (n_groups * k - m,))])
  t_rays = dirs.shape[0]

  def cond(state):
    g, best_t, _ = state
    untested = jnp.min(jnp.where(rank[:, None] >= g * k, entry, inf), axis=0)
    return (g < n_groups) & jnp.any(untested < best_t)

  def body(state):
    g, best_t, best_i = state
    idx = jax.lax.dynamic_slice(order, (g * k,), (k,))
    t = _slab_hits(polytopes.planes[idx], origin, dirs)  # (k, T)
    t = jnp.where((tile_entry[idx] < inf)[:, None], t, inf)
    best_t, best_i = _nearest(t, idx, best_t, best_i)
    return g + 1, best_t, best_i

  init = (jnp.asarray(0, jnp.int32), jnp.full((t_rays,), inf), jnp.full((t_rays,), m, jnp.int32))
  _, best_t, best_i = jax.lax.while_loop(cond, body, init)
  return _finish(polytopes, best_t, best_i, t_max)


def _check_polytopes(polytopes):
  if not isinstance(polytopes, Polytopes):
    raise ValueError(f"polytopes must be a Polytopes set, got {type(polytopes).__name__}")
  check_shape("polytopes.planes", polytopes.planes, (None, None, 4))
  m = polytopes.planes.shape[0]
  if m == 0:
    raise ValueError("polytopes must hold at least one polytope (pad with valid=False)")
  for name in ("label", "valid"):
    check_shape(f"polytopes.{name}", getattr(polytopes, name), (m,))
  for name in ("lower", "upper"):
    check_shape(f"polytopes.{name}", getattr(polytopes, name), (m, 3))


def resolve_method(method: str) -> str:
  """The casting method ``"auto"`` stands for on the default backend: ``"pallas"`` on a GPU, else
  ``"dense"``; other methods are returned unchanged."""
  if method != "auto":
    return method
  return "pallas" if jax.default_backend() == "gpu" else "dense"


def _cast_tiles(polytopes, origins, dirs, t_max, config: CastConfig) -> Hits:
  """Hits ``(n, T)`` of ``n`` tiles of ``T`` rays: ``origins (n, 3)`` (one per tile), ``(g, 3)`` (one per
  run of ``n / g`` consecutive tiles, e.g. a view's camera centre) or ``(n, T, 3)``, ``dirs (n, T, 3)``,
  ``t_max (n, T)``. XLA methods vmap the tiles, ``chunk_size // T`` at a time (`jax.lax.map`); ``"pallas"``
  runs one kernel program per tile (interpreted off the GPU)."""
  n, tile = dirs.shape[:2]
  method = resolve_method(config.method)
  if method != "pallas" and origins.ndim == 2 and origins.shape[0] != n:
    origins = jnp.repeat(origins, n // origins.shape[0], axis=0)
  if method == "pallas":

    t, idx = render_pallas.nearest_hits(polytopes.planes, polytopes.lower, polytopes.upper, polytopes.valid,
                                        origins, dirs, t_max, interpret=jax.default_backend() != "gpu")
    return _finish(polytopes, t.astype(dirs.dtype), idx, t_max)
  fn = _tile_culled if method == "culled" else _tile_dense
  one = lambda x: fn(polytopes, x[0], x[1], x[2], config)  # noqa: E731
  per_chunk = None if config.chunk_size is None else max(1, config.chunk_size // tile)
  if per_chunk is None or n <= per_chunk:
    return jax.vmap(one)((origins, dirs, t_max))
  return jax.lax.map(one, (origins, dirs, t_max), batch_size=per_chunk)


def _cast_flat(polytopes, origins, directions, t_max, config: CastConfig) -> Hits:
  """`cast_rays` without validation: tiles of ``tile_size`` consecutive rays."""
  r = directions.shape[0]
  tile = min(config.tile_size, r)
  n_tiles = -(-r // tile)
  pad = n_tiles * tile - r

  def tiled(x):
    if pad:
      x = jnp.concatenate([x, jnp.broadcast_to(x[-1:], (pad,) + x.shape[1:])])
    return x.reshape((n_tiles, tile) + x.shape[1:])

  origins = jnp.broadcast_to(origins, (n_tiles, 3)) if origins.ndim == 1 else tiled(origins)
  hits = _cast_tiles(polytopes, origins, tiled(directions), tiled(t_max), config)
  return jax.tree.map(lambda a: a.reshape(-1)[:r], hits)


def cast_rays(polytopes: Polytopes, origins, directions, t_max=None, config: CastConfig = CastConfig()) -> Hits:
  """Nearest polytope hits of a flat batch of rays ``origin + t·direction``, ``0 ≤ t ≤ t_max``.

  Rays are processed in tiles of ``config.tile_size`` consecutive rays (vmapped, and chunked with
  `jax.lax.map` every ``config.chunk_size`` rays); the culled method is fastest when the rays of a tile
  are close together (an image patch, as `render` orders them).

  Args:
    polytopes: a single scene's `Polytopes`.
    origins: ``(R, 3)`` per-ray origins, or ``(3,)`` shared by all rays (a camera centre: cheaper).
    directions: ``(R, 3)`` unit directions (so ``t`` is in metres).
    t_max: ``None`` (no limit), a scalar or ``(R,)`` far limits on the ray length.
    config: `CastConfig`.

  Returns:
    `Hits` with ``(R,)`` fields. A ray starting inside a polytope hits that polytope's exit face (as
    `mujoco.mj_ray` does); invalid polytopes are never hit.
  """
  _check_polytopes(polytopes)
  directions = jnp.asarray(directions)
  if not jnp.issubdtype(directions.dtype, jnp.floating):
    directions = directions.astype(jnp.float32)
  check_shape("directions", directions, (None, 3))
  r = directions.shape[0]
  if r == 0:
    raise ValueError("directions must hold at least one ray, got shape (0, 3)")
  origins = jnp.asarray(origins, directions.dtype)
  check_shape("origins", origins, (3,) if origins.ndim == 1 else (r, 3))
  if t_max is None:
    t_max = jnp.full((r,), jnp.inf, directions.dtype)
  else:
    t_max = jnp.asarray(t_max, directions.dtype)
    if t_max.ndim not in (0, 1) or (t_max.ndim == 1 and t_max.shape[0] != r):
      raise ValueError(f"t_max must be None, a scalar or shape ({r},), got shape {t_max.shape}")
    t_max = jnp.broadcast_to(t_max, (r,))
  polytopes = jax.tree.map(lambda a: a.astype(directions.dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a,
                           polytopes)
  return _cast_flat(polytopes, origins, directions, t_max, config)


def cast_ray(polytopes: Polytopes, origin, direction, t_max=None, config: CastConfig = CastConfig()) -> Hits:
  """The nearest hit of one ray (`cast_rays` with ``R = 1``): `Hits` of scalars."""
  direction = jnp.asarray(direction)
  check_shape("direction", direction, (3,))
  check_shape("origin", origin, (3,))
  hits = cast_rays(polytopes, origin, direction[None], None if t_max is None else jnp.reshape(t_max, (1,)), config)
  return jax.tree.map(lambda a: a[0], hits)


# ------------------------------------------------------------------------------------- rendering
def render_rays(polytopes: Polytopes, origins, directions, depth_factor, far: float = MEM_FAR,
                config: CastConfig = CastConfig()):
  """Optical-axis depth ``(R,)`` (NaN: no return) and class ids ``(R,)`` (−1: no return) of camera rays.

  Args:
    polytopes: a single scene's `Polytopes`.
    origins: ``(3,)`` camera centre or ``(R, 3)``; directions: ``(R, 3)`` unit; depth_factor: ``(R,)``
      (optical depth = ray length · factor), as returned by `camera_rays`.
    far: returns with optical depth beyond ``far`` are dropped (like a far clip plane).
    config: `CastConfig`.
  """
  directions = jnp.asarray(directions)
  factor = jnp.asarray(depth_factor, directions.dtype)
  check_shape("depth_factor", factor, (directions.shape[0],))
  hits = cast_rays(polytopes, origins, directions, far / factor, config)
  depth = hits.t * factor
  ok = jnp.isfinite(depth)
  return jnp.where(ok, depth, jnp.nan), jnp.where(ok, hits.label, -1)


def _image_tiles(rows: int, cols: int, tile_shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
  """Ray order that makes every ``tile_shape`` image patch a run of consecutive rays.

  Returns ``(order, back)``: ``order`` lists row-major pixel indices patch by patch (edge patches repeat
  the last row/column), ``back[i]`` is the position of pixel ``i`` in ``order``.
  """
  th, tw = min(tile_shape[0], rows), min(tile_shape[1], cols)
  pr, pc = -(-rows // th) * th, -(-cols // tw) * tw
  ii, jj = np.meshgrid(np.minimum(np.arange(pr), rows - 1), np.minimum(np.arange(pc), cols - 1), indexing="ij")
  order = (ii * cols + jj).reshape(pr // th, th, pc // tw, tw).transpose(0, 2, 1, 3).reshape(-1)
  back = np.empty(rows * cols, np.int64)
  back[order[::-1]] = np.arange(order.size)[::-1]  # first occurrence wins
  return order, back


def _render_cameras(polytopes, origins, dirs, factor, rows, cols, far, config):
  """Depth and class images ``(V, rows, cols)`` of ``V`` cameras (centres ``(V, 3)``, row-major rays
  ``(V, R, 3)`` and depth factors ``(V, R)``), all views' ``tile_shape`` patches cast as one tile batch."""
  v = dirs.shape[0]
  th, tw = min(config.tile_shape[0], rows), min(config.tile_shape[1], cols)
  cfg = dataclasses.replace(config, tile_shape=(th, tw))
  order, back = _image_tiles(rows, cols, (th, tw))
  tile = th * tw
  n = order.size // tile
  dirs_t = dirs[:, order].reshape(v * n, tile, 3)
  factor_t = jnp.asarray(factor, dirs.dtype)[:, order].reshape(v * n, tile)
  polytopes = jax.tree.map(lambda a: a.astype(dirs.dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, polytopes)
  hits = _cast_tiles(polytopes, origins, dirs_t, far / factor_t, cfg)  # one origin per view's n tiles
  depth = (hits.t * factor_t).reshape(v, -1)[:, back]
  cls = hits.label.reshape(v, -1)[:, back]
  ok = jnp.isfinite(depth)
  return (jnp.where(ok, depth, jnp.nan).reshape(v, rows, cols), jnp.where(ok, cls, -1).reshape(v, rows, cols))


def _check_intrinsics(intrinsics):
  if not isinstance(intrinsics, Intrinsics):
    raise ValueError(f"intrinsics must be an Intrinsics, got {type(intrinsics).__name__}")


def render(scene: Scene, intrinsics: Intrinsics, pose, library: ObjectLibrary | None = None,
           shelf: ShelfSpec | None = None, stride: int = 1, far: float = MEM_FAR, include_shelf: bool = True,
           config: CastConfig = CastConfig()):
  """Depth and class images of one scene seen by one pinhole camera.

  Args:
    scene: a single `Scene`.
    intrinsics: the camera's `Intrinsics`.
    pose: camera-to-world ``(4, 4)``, OpenCV axes (x right, y down, z forward).
    library: the `ObjectLibrary` (default `default_library()`); shelf: `ShelfSpec` (default ``ShelfSpec()``).
    stride: render every ``stride``-th pixel (``(H // stride, W // stride)`` image, pixel centres as in
      `camera_rays`).
    far: far clip on optical depth (metres); default MEM's 1.5 m.
    include_shelf: render the shelf boards (class 0).
    config: `CastConfig`.

  Returns:
    ``(depth, class_ids)``: ``(rows, cols)`` optical-axis depth in metres (NaN where no return) and int32
    class ids (0 shelf/background, 1..K objects, −1 no return).
  """
  _check_intrinsics(intrinsics)
  check_pose("pose", pose)
  _check_far(far)
  rows, cols = intrinsics.ray_grid_shape(stride)
  polytopes = scene_polytopes(scene, library, shelf, include_shelf)
  pose = jnp.asarray(pose, jnp.float32)
  _, dirs, factor = camera_rays(intrinsics, pose, stride)
  depth, cls = _render_cameras(polytopes, pose[None, :3, 3], dirs[None], factor[None], rows, cols, far, config)
  return depth[0], cls[0]


def _check_far(far):
  if not is_concrete(far):
    return
  try:
    ok = float(far) > 0
  except (TypeError, ValueError):
    ok = False
  if not ok:
    raise ValueError(f"far must be a positive number of metres, got {far!r}")


def _render_pool(polytopes, views: ViewPool, far, config):
  rows, cols = views.image_shape
  return _render_cameras(polytopes, views.poses[:, :3, 3], views.directions, views.depth_factor, rows, cols,
                         far, config)


def _check_views(views):
  if not isinstance(views, ViewPool):
    raise ValueError(f"views must be a ViewPool, got {type(views).__name__}")


def render_views(scene: Scene, views: ViewPool, library: ObjectLibrary | None = None,
                 shelf: ShelfSpec | None = None, far: float = MEM_FAR, include_shelf: bool = True,
                 config: CastConfig = CastConfig()):
  """Depth and class images of one scene from every view of a `ViewPool` (vmapped over views).

  Returns:
    ``(depth (V, rows, cols), class_ids (V, rows, cols))`` with ``(rows, cols) = views.image_shape``.
  """
  _check_views(views)
  _check_far(far)
  polytopes = scene_polytopes(scene, library, shelf, include_shelf)
  return _render_pool(polytopes, views, far, config)


def render_worlds(scenes: Scene, views: ViewPool, library: ObjectLibrary | None = None,
                  shelf: ShelfSpec | None = None, far: float = MEM_FAR, include_shelf: bool = True,
                  config: CastConfig = CastConfig()):
  """Depth and class images of stacked scenes (leading axis ``B``) from every view (vmapped twice).

  Returns:
    ``(depth (B, V, rows, cols), class_ids (B, V, rows, cols))``.
  """
  check_scene(scenes, "scenes", batched=True)
  _check_views(views)
  _check_far(far)
  library = resolve_library(library)
  b = scenes.class_id.shape[0]
  if config.chunk_size is not None:  # keep each lax.map step at ~chunk_size rays over all worlds
    config = dataclasses.replace(config, chunk_size=max(config.tile_size, config.chunk_size // b))
  polys = jax.vmap(lambda s: scene_polytopes(s, library, shelf, include_shelf))(scenes)
  return jax.vmap(lambda p: _render_pool(p, views, far, config))(polys)
