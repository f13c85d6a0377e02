"""Antipodal ground-truth grasps of one object in isolation, in the object frame (MS-MEM App. C, step i).

The sampler follows the ACRONYM / BURG recipe (grasp_reference.md §5.3–5.4) with our own vectorised numpy
on a trimesh mesh (ray casting through trimesh's rtree-backed intersector):

1. sample surface points ``c1`` uniformly by area, with their outward face normals ``n1``;
2. cast one ray per point from just inside ``c1`` along a direction ``b`` drawn uniformly (by solid
   angle) in the friction cone of half-angle ``atan μ`` around ``−n1``; the first hit is where the ray
   leaves the object, the second contact ``c2`` with outward normal ``n2``;
3. keep pairs that are antipodal — ``b`` also lies in the friction cone around ``+n2``
   (``b·n2 ≥ cos atan μ``) — and whose width ``w = ‖c2 − c1‖`` lies in ``[min_width, max_width]``;
4. give every pair ``num_rolls`` approach directions ``a ⟂ b`` (rotations about the baseline, evenly
   spaced over 2π with a random phase per pair);
5. drop grasps whose gripper (`GripperSpec` boxes, opened ``finger_clearance`` wider than ``w`` on each
   side, plus the wrist as a box) collides with the object itself, at the grasp pose or anywhere on the
   straight pre-grasp approach of length ``approach_distance`` along ``+a`` (boxes swept along their own
   z axis are longer boxes, so the sweep is exact).

Grasp convention (shared with `msmem_jax.grasp.collision` and `msmem_jax.grasp.representation`): a
contact grasp is ``{c, b, a, w}``: contact ``c`` of the first finger, unit baseline ``b`` from ``c``
towards the second finger, unit approach ``a ⟂ b`` (the gripper moves along +a into the object), width
``w``; the second contact is ``c' = c + w·b``, the grasp-frame origin ``t = c + (w/2)·b`` and the
rotation ``R = [b, a × b, a]`` (columns) — the frame of `msmem_jax.sim.mjcf.GripperSpec` (x closing,
z approach, origin between the pads). Both contacts therefore lie on the pad centres: the
representation has no depth offset along ``a`` (§5.4's 0–2 cm offsets are not used).

Self-collision test: the separating-axis test of each gripper box against the object's convex polytope,
with the face normals of both and every box-edge × polytope-edge axis (`boxes_overlap_polytope`), which is
exact for boxes; the wrist capsule enters as its bounding box, so near the wrist the test may drop a
grasp that in fact clears the object, never keep one that does not. A non-convex object would need
its convex pieces; the default library is convex.

Everything is deterministic from ``seed`` and the object's name; `grasp_table` caches the grasps of a
library per class (in memory, and optionally as ``.npz`` files keyed by a hash of geometry, config and
seed).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
import zlib
from typing import Mapping, Sequence

import numpy as np
import trimesh

from msmem_jax.sim.library import class_mesh, default_library
from msmem_jax.robot.gripper import GripperSpec
from msmem_jax.sim.types import ObjectClass, ObjectLibrary

__all__ = [
    "AntipodalConfig", "ObjectGrasps", "antipodal_grasps", "approach_basis", "boxes_overlap_polytope", "grasp_poses",
    "grasp_table", "gripper_boxes", "gripper_self_collision", "polytope_edge_directions", "polytope_exit",
    "sample_cone", "sample_surface",
]


# ---------------------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class AntipodalConfig:
  """How antipodal grasps are sampled per object (hashable; frozen).

  Attributes:
    num_grasps: grasps to return per object (App. C: 1e5). Fewer come back only when ``max_rounds``
      rounds of ``rays_per_round`` rays do not find enough (e.g. an object too wide for the gripper).
    friction: Coulomb friction coefficient μ; the cone half-angle is ``atan μ`` (§5.4: 0.3–0.5).
    num_rolls: approach directions per contact pair, evenly spaced rotations about ``b`` over 2π with a
      random phase per pair (§5.4: 8–16).
    min_width: smallest accepted width (metres): shorter chords are edge artefacts, not grasps.
    max_width: largest accepted width (metres); ``None``: the gripper's stroke ``gripper.max_width``.
    finger_clearance: the fingers are opened this much wider than ``w`` on each side for the
      collision test (capped at the stroke) — the pre-grasp opening (`SkillConfig.open_margin` / 2).
    approach_distance: length (metres) of the straight approach path along ``+a`` that must be free
      of the object (the gripper boxes are swept back along ``−a`` by this much); the simulator's
      pre-grasp standoff (`SkillConfig.pregrasp_distance`).
    collision_tolerance: boxes overlapping the object by less than this (metres) do not collide
      (touching is allowed).
    self_collision: drop grasps whose gripper collides with the object (step 5).
    exact_collision: test the edge × edge separating axes too (exact box–polytope test); False tests
      face normals only (faster, conservative: drops a few free grasps near edges).
    rays_per_round: surface samples (one ray each) per sampling round.
    max_rounds: sampling rounds before giving up on reaching ``num_grasps``.
    ray_offset: rays start this far (metres) inside the surface, and hits closer than this to the
      start are ignored (they are the entry face, which trimesh's tolerance reports).
    backend: ``"trimesh"`` (default: rays against the mesh with trimesh's rtree intersector, any
      closed mesh) or ``"polytope"`` (exact exit through the object's half-spaces; convex only, faster).
    gripper: the gripper geometry (`GripperSpec`, Robotiq 2F-85 dimensions).
  """

  num_grasps: int = 100_000
  friction: float = 0.4
  num_rolls: int = 12
  min_width: float = 0.005
  max_width: float | None = None
  finger_clearance: float = 0.005
  approach_distance: float = 0.08
  collision_tolerance: float = 1e-4
  self_collision: bool = True
  exact_collision: bool = True
  rays_per_round: int = 20_000
  max_rounds: int = 40
  ray_offset: float = 1e-5
  backend: str = "trimesh"
  gripper: GripperSpec = GripperSpec()

  def __post_init__(self):
    for name in ("num_grasps", "num_rolls", "rays_per_round", "max_rounds"):
      v = getattr(self, name)
      if isinstance(v, bool) or not float(v).is_integer() or int(v) < 1:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")
      object.__setattr__(self, name, int(v))
    if not (math.isfinite(float(self.friction)) and float(self.friction) > 0):
      raise ValueError(f"friction must be a positive coefficient μ, got {self.friction!r}")
    for name in ("min_width", "finger_clearance", "approach_distance", "collision_tolerance", "ray_offset"):
      v = float(getattr(self, name))
      if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a non-negative number of metres, got {getattr(self, name)!r}")
    if not isinstance(self.gripper, GripperSpec):
      raise ValueError(f"gripper must be a GripperSpec, got {type(self.gripper).__name__}")
    if self.max_width is not None:
      mw = float(self.max_width)
      if not (math.isfinite(mw) and 0 < mw <= self.gripper.max_width):
        raise ValueError(f"max_width must lie in (0, gripper.max_width = {self.gripper.max_width}], "
                         f"got {self.max_width!r}")
    if self.width_limit <= float(self.min_width):
      raise ValueError(f"min_width ({self.min_width}) must be below max_width ({self.width_limit})")
    if self.backend not in ("trimesh", "polytope"):
      raise ValueError(f"backend must be 'trimesh' or 'polytope', got {self.backend!r}")

  @property
  def width_limit(self) -> float:
    """The largest accepted width: ``max_width`` or the gripper stroke."""
    return float(self.gripper.max_width if self.max_width is None else self.max_width)

  @property
  def cos_cone(self) -> float:
    """Cosine of the friction-cone half-angle ``atan μ``."""
    return 1.0 / math.sqrt(1.0 + float(self.friction) ** 2)

  def to_dict(self) -> dict:
    d = dataclasses.asdict(self)
    d["gripper"] = dataclasses.asdict(self.gripper)
    return d


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectGrasps:
  """Antipodal grasps of one object class, in its object frame (float32 arrays, ``G`` grasps).

  Attributes:
    class_id: the class id in its library. name: the class name.
    contact1: ``(G, 3)`` first contact ``c``. contact2: ``(G, 3)`` second contact ``c + w·b``.
    baseline: ``(G, 3)`` unit ``b`` (from contact1 towards contact2).
    approach: ``(G, 3)`` unit ``a ⟂ b``.
    width: ``(G,)`` ``w = ‖contact2 − contact1‖``.
    normal1, normal2: ``(G, 3)`` outward surface normals at the contacts.
    stats: sampling counts (rays cast, antipodal pairs, grasps before/after the self-collision test).
  """

  class_id: int
  name: str
  contact1: np.ndarray
  contact2: np.ndarray
  baseline: np.ndarray
  approach: np.ndarray
  width: np.ndarray
  normal1: np.ndarray
  normal2: np.ndarray
  stats: Mapping[str, int] = dataclasses.field(default_factory=dict)

  _FIELDS = ("contact1", "contact2", "baseline", "approach", "width", "normal1", "normal2")

  def __len__(self) -> int:
    return int(self.width.shape[0])

  def take(self, index) -> "ObjectGrasps":
    """The grasps ``index`` (an index array or mask)."""
    return dataclasses.replace(self, **{f: getattr(self, f)[index] for f in self._FIELDS})

  def poses(self) -> tuple[np.ndarray, np.ndarray]:
    """Object-frame grasp poses: origins ``(G, 3)`` and rotations ``(G, 3, 3)`` (see `grasp_poses`)."""
    return grasp_poses(self.contact1, self.baseline, self.approach, self.width)

  def arrays(self) -> dict[str, np.ndarray]:
    return {f: getattr(self, f) for f in self._FIELDS}


# ------------------------------------------------------------------------------------- geometry
def grasp_poses(contact, baseline, approach, width) -> tuple[np.ndarray, np.ndarray]:
  """Grasp-frame origins ``t = c + (w/2)·b`` ``(..., 3)`` and rotations ``R = [b, a × b, a]`` ``(..., 3, 3)``.

  ``a`` is not re-orthogonalised: pass ``a ⟂ b`` (as the sampler returns).
  """
  c, b, a = (np.asarray(x, np.float64) for x in (contact, baseline, approach))
  w = np.asarray(width, np.float64)
  t = c + 0.5 * w[..., None] * b
  return t, np.stack([b, np.cross(a, b), a], axis=-1)


def sample_surface(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
  """``n`` points uniform by area on ``mesh`` and their outward face normals, ``(n, 3)`` each."""
  area = np.asarray(mesh.area_faces, np.float64)
  face = rng.choice(len(area), size=n, p=area / area.sum())
  r = rng.random((n, 2))
  flip = r.sum(1) > 1.0
  r[flip] = 1.0 - r[flip]
  tri = np.asarray(mesh.triangles, np.float64)[face]
  pts = tri[:, 0] + r[:, :1] * (tri[:, 1] - tri[:, 0]) + r[:, 1:] * (tri[:, 2] - tri[:, 0])
  return pts, np.asarray(mesh.face_normals, np.float64)[face]


def approach_basis(axis) -> tuple[np.ndarray, np.ndarray]:
  """Two unit vectors ``(u, v)`` ``(..., 3)`` with ``(u, v, axis)`` a right-handed orthonormal frame."""
  z = np.asarray(axis, np.float64)
  z = z / np.linalg.norm(z, axis=-1, keepdims=True)
  helper = np.where((np.abs(z[..., :1]) < 0.9), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
  u = np.cross(helper, z)
  u = u / np.linalg.norm(u, axis=-1, keepdims=True)
  return u, np.cross(z, u)


def sample_cone(axis, cos_half_angle: float, rng: np.random.Generator) -> np.ndarray:
  """One unit direction per row of ``axis`` ``(n, 3)``, uniform by solid angle within the cone."""
  axis = np.asarray(axis, np.float64)
  n = axis.shape[0]
  cos_t = 1.0 - rng.random(n) * (1.0 - cos_half_angle)
  sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
  phi = 2.0 * np.pi * rng.random(n)
  u, v = approach_basis(axis)
  d = (cos_t[:, None] * axis + sin_t[:, None] * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v))
  return d / np.linalg.norm(d, axis=-1, keepdims=True)


def polytope_exit(planes, origins, directions) -> tuple[np.ndarray, np.ndarray]:
  """Where rays from inside a convex polytope leave it: ray lengths ``(n,)`` and the exit-plane index.

  ``planes`` ``(P, 4)`` are outward ``[n, d]`` (inside ⇔ n·x ≤ d); origins/directions ``(n, 3)``.
  Rays that leave through no plane (not inside, or a degenerate polytope) get ``inf`` and index −1.
  """
  planes = np.asarray(planes, np.float64)
  n, d = planes[:, :3], planes[:, 3]
  den = directions @ n.T  # (n, P)
  num = d[None, :] - origins @ n.T
  with np.errstate(divide="ignore", invalid="ignore"):
    t = np.where(den > 1e-12, num / den, np.inf)
  idx = np.argmin(t, axis=1)
  tmin = t[np.arange(len(t)), idx]
  ok = np.isfinite(tmin) & (tmin >= 0)
  return np.where(ok, tmin, np.inf), np.where(ok, idx, -1)


def _mesh_exit(mesh: trimesh.Trimesh, origins, directions, min_t: float) -> tuple[np.ndarray, np.ndarray]:
  """Nearest hits beyond ``min_t`` of rays on ``mesh`` (trimesh + rtree): lengths ``(n,)`` (inf: none)
  and the outward normals of the hit faces.

  All hits are requested and the nearest one with ``t > min_t`` is kept: trimesh's tolerance also reports
  the face a ray starts on (at ``t ≈ 0`` or slightly negative), which is not the exit.
  """
  m = len(origins)
  t = np.full(m, np.inf)
  normals = np.zeros((m, 3))
  locs, ray, tri = mesh.ray.intersects_location(origins, directions, multiple_hits=True)
  if len(ray):
    th = np.einsum("ij,ij->i", locs - origins[ray], directions[ray])
    keep = th > min_t
    ray, tri, th = ray[keep], tri[keep], th[keep]
    order = np.lexsort((th, ray))  # by ray, nearest first
    ray, tri, th = ray[order], tri[order], th[order]
    first = np.r_[True, ray[1:] != ray[:-1]]
    t[ray[first]] = th[first]
    normals[ray[first]] = np.asarray(mesh.face_normals, np.float64)[tri[first]]
  return t, normals


def gripper_boxes(spec: GripperSpec, opening, sweep: float = 0.0,
                  wrist: str = "bound") -> tuple[np.ndarray, np.ndarray]:
  """Grasp-frame boxes of the gripper: both fingers (pad and link each), the palm and the wrist.

  Args:
    spec: the gripper.
    opening: ``(G,)`` finger openings (the inner pad faces sit at ``x = ±opening/2``).
    sweep: every box is extended back along −z (−a) by this length: exactly the volume it sweeps on a
      straight approach of that length.
    wrist: the wrist capsule as its bounding box (``"bound"``: contains the capsule, for tests that
      must not miss a collision) or an inscribed box (``"inscribed"``: inside the capsule's cylinder,
      for tests that must not report a collision that is not there).

  Returns:
    ``(centres (G, M, 3), halves (M, 3))`` in the grasp frame (``M = 6``: the four finger boxes as in
    `GripperSpec.boxes`, the palm, the wrist).
  """
  if wrist not in ("bound", "inscribed"):
    raise ValueError(f"wrist must be 'bound' or 'inscribed', got {wrist!r}")
  opening = np.asarray(opening, np.float64).reshape(-1)
  cs, hs = spec.boxes(0.0)  # finger boxes at x = ±(their inner offset); shifted by ±opening/2 below
  side = np.sign(cs[:, 0]) * (np.abs(cs[:, 0]) > 1e-12)
  p0, p1, r = spec.wrist_capsule()
  wrist_c = 0.5 * (p0 + p1)
  half_len = 0.5 * abs(p0[2] - p1[2])
  if wrist == "bound":
    wrist_h = np.array([r, r, half_len + r])
  else:  # the largest square prism inside the cylinder part
    wrist_h = np.array([r / math.sqrt(2.0), r / math.sqrt(2.0), half_len])
  cs = np.concatenate([cs, wrist_c[None]])
  hs = np.concatenate([hs, wrist_h[None]])
  side = np.concatenate([side, [0.0]])
  centres = np.broadcast_to(cs, (len(opening),) + cs.shape).copy()
  centres[..., 0] += side[None, :] * 0.5 * opening[:, None]
  centres[..., 2] -= 0.5 * sweep
  hs = hs.copy()
  hs[:, 2] += 0.5 * sweep
  return centres, hs


def polytope_edge_directions(vertices, tol: float = 1e-6) -> np.ndarray:
  """Unit directions ``(E, 3)`` of the edges of the convex hull of ``vertices``, one per parallel class.

  Only true edges count (between hull faces that are not coplanar), so a box has 3 directions.
  """
  hull = trimesh.convex.convex_hull(np.asarray(vertices, np.float64))
  edges = hull.face_adjacency_edges[np.asarray(hull.face_adjacency_angles) > tol]
  v = np.asarray(hull.vertices, np.float64)
  d = v[edges[:, 1]] - v[edges[:, 0]]
  d = d / np.linalg.norm(d, axis=1, keepdims=True)
  # canonical sign (largest component positive), then merge parallel directions
  d = d * np.sign(d[np.arange(len(d)), np.argmax(np.abs(d), axis=1)])[:, None]
  out: list[np.ndarray] = []
  for e in d:
    if not any(abs(float(e @ f)) > 1.0 - 1e-9 for f in out):
      out.append(e)
  return np.array(out).reshape(-1, 3)


def boxes_overlap_polytope(centres, axes, halves, planes, vertices, edges=None, tolerance: float = 1e-4) -> np.ndarray:
  """Whether oriented boxes overlap a convex polytope, by separating axes.

  Args:
    centres: ``(..., 3)`` box centres; axes: ``(..., 3, 3)`` box rotations (columns = box axes);
      halves: ``(..., 3)`` half extents (all broadcast against each other).
    planes: ``(P, 4)`` polytope half-spaces ``[n, d]`` (inside ⇔ n·x ≤ d); vertices: ``(V, 3)``.
    edges: ``(E, 3)`` the polytope's edge directions (`polytope_edge_directions`). With them the test is
      exact (face normals of both and all edge × edge axes); without, only the face normals are tested,
      which is conservative: an overlap may be reported where the shapes are separated only along an
      edge × edge axis, but a real overlap is never missed.
    tolerance: overlaps shallower than this (metres) along the separating axis do not count (touching
      is allowed).

  Returns:
    ``(...)`` bool.

  Cheap certain cases are settled first (a box centre inside the polytope, a polytope vertex inside a
  box), so the edge × edge axes are only computed for the few boxes that graze the polytope.
  """
  planes = np.asarray(planes, np.float64)
  verts = np.asarray(vertices, np.float64)
  c = np.asarray(centres, np.float64)
  r = np.asarray(axes, np.float64)
  h = np.asarray(halves, np.float64)
  shape = np.broadcast_shapes(c.shape[:-1], r.shape[:-2], h.shape[:-1])
  c = np.broadcast_to(c, shape + (3,)).reshape(-1, 3)
  r = np.broadcast_to(r, shape + (3, 3)).reshape(-1, 3, 3)
  h = np.broadcast_to(h, shape + (3,)).reshape(-1, 3)
  pn, pd = planes[:, :3], planes[:, 3]
  pmin = (verts @ pn.T).min(0)
  hit = np.zeros(len(c), bool)
  # 1. a box centre deeper than the tolerance inside the polytope: certain overlap
  ctr = c @ pn.T  # (N, P)
  hit |= np.all(ctr <= pd - tolerance, axis=1)
  todo = np.flatnonzero(~hit)
  if len(todo) == 0:
    return hit.reshape(shape)
  # 2. face axes of the polytope (the box's interval along each normal)
  rt, ht, ct = r[todo], h[todo], ctr[todo]
  rad = np.einsum("tpj,tj->tp", np.abs(np.einsum("pk,tkj->tpj", pn, rt)), ht)
  sep = np.any((ct - rad >= pd - tolerance) | (ct + rad <= pmin + tolerance), axis=1)
  todo, rt, ht = todo[~sep], rt[~sep], ht[~sep]
  if len(todo) == 0:
    return hit.reshape(shape)
  # 3. face axes of the box (the polytope's extent in box coordinates); a vertex inside: certain overlap
  u = np.einsum("vk,tkj->tvj", verts, rt) - np.einsum("tk,tkj->tj", c[todo], rt)[:, None, :]  # (T, V, 3)
  sep = np.any((u.max(1) <= -ht + tolerance) | (u.min(1) >= ht - tolerance), axis=1)
  deep = np.any(np.all(np.abs(u) <= ht[:, None, :] - tolerance, axis=-1), axis=1)
  hit[todo[~sep & deep]] = True
  rest = ~sep & ~deep
  todo, rt, ht = todo[rest], rt[rest], ht[rest]
  if edges is None or len(edges) == 0:
    hit[todo] = True
    return hit.reshape(shape)
  if len(todo) == 0:
    return hit.reshape(shape)
  # 4. edge × edge axes
  e = np.asarray(edges, np.float64)
  ax = np.cross(np.swapaxes(rt, 1, 2)[:, :, None, :], e[None, None, :, :]).reshape(len(todo), -1, 3)  # (T, 3E, 3)
  norm = np.linalg.norm(ax, axis=-1)
  good = norm > 1e-9
  ax = ax / np.where(good, norm, 1.0)[..., None]
  pv = np.einsum("vk,tak->tav", verts, ax)  # (T, 3E, V)
  cc = np.einsum("tk,tak->ta", c[todo], ax)
  rb = np.einsum("taj,tj->ta", np.abs(np.einsum("tak,tkj->taj", ax, rt)), ht)
  sep = np.any(good & ((cc + rb <= pv.min(-1) + tolerance) | (cc - rb >= pv.max(-1) - tolerance)), axis=1)
  hit[todo[~sep]] = True
  return hit.reshape(shape)


def gripper_self_collision(planes, vertices, pos, rot, opening, spec: GripperSpec | None = None,
                           sweep: float = 0.0, tolerance: float = 1e-4, chunk: int = 4096,
                           edges=None) -> np.ndarray:
  """Whether the gripper at each pose overlaps a convex polytope (`boxes_overlap_polytope` per box).

  Args:
    planes: ``(P, 4)`` polytope half-spaces (same frame as the poses); vertices: ``(V, 3)``.
    pos: ``(G, 3)`` grasp-frame origins; rot: ``(G, 3, 3)`` grasp rotations ``[b, a × b, a]``.
    opening: ``(G,)`` finger opening (clipped to the stroke).
    spec: gripper geometry (default `GripperSpec()`).
    sweep: sweep every gripper box back along ``−a`` by this length (the approach path).
    tolerance: overlaps shallower than this (metres) do not count.
    chunk: poses per vectorised block.
    edges: the polytope's edge directions for the exact test (see `boxes_overlap_polytope`); None tests
      face normals only (conservative near edges).

  Returns:
    ``(G,)`` bool, True where some gripper box overlaps the polytope.
  """
  spec = spec or GripperSpec()
  pos = np.asarray(pos, np.float64).reshape(-1, 3)
  rot = np.asarray(rot, np.float64).reshape(-1, 3, 3)
  opening = np.clip(np.broadcast_to(np.asarray(opening, np.float64).reshape(-1), (len(pos),)), 0.0, spec.max_width)
  out = np.zeros(len(pos), bool)
  centres, halves = gripper_boxes(spec, opening, sweep)  # (G, M, 3), (M, 3)
  # palm, wrist, links, pads: the likeliest collisions first; a grasp already hit is not tested again
  order = sorted(range(halves.shape[0]), key=lambda m: -float(np.prod(halves[m])))
  for m in order:
    for s in range(0, len(pos), chunk):
      idx = s + np.flatnonzero(~out[s:s + chunk])
      if len(idx) == 0:
        continue
      world = pos[idx] + np.einsum("gij,gj->gi", rot[idx], centres[idx, m])
      out[idx] |= boxes_overlap_polytope(world, rot[idx], halves[m], planes, vertices, edges, tolerance)
  return out


# -------------------------------------------------------------------------------------- sampler
#: Rounds without a single grasp after which the sampler gives up on an object.
_PATIENCE = 3


def _class_seed(seed: int, name: str) -> np.random.SeedSequence:
  return np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode())])


def antipodal_grasps(obj: ObjectClass, config: AntipodalConfig | None = None, seed: int = 0,
                     mesh: trimesh.Trimesh | None = None) -> ObjectGrasps:
  """Antipodal grasps of one object in isolation, in its object frame (deterministic in ``seed``).

  Args:
    obj: the `ObjectClass` (its convex polytope).
    config: `AntipodalConfig` (default: 1e5 grasps, μ = 0.4, 12 rolls).
    seed: integer seed; the stream is also keyed by ``obj.name``.
    mesh: optional closed mesh to cast rays against (default `class_mesh(obj)`), in the object frame.

  Returns:
    `ObjectGrasps` with ``min(config.num_grasps, found)`` grasps.

  Raises:
    ValueError: ``obj`` is not an `ObjectClass`.
  """
  if not isinstance(obj, ObjectClass):
    raise ValueError(f"obj must be an ObjectClass, got {type(obj).__name__}")
  config = config or AntipodalConfig()
  mesh = class_mesh(obj) if mesh is None else mesh
  rng = np.random.default_rng(_class_seed(seed, obj.name))
  planes = np.asarray(obj.planes, np.float64)
  verts = np.asarray(obj.vertices, np.float64)
  cos_c = config.cos_cone
  wmax = config.width_limit
  edges = polytope_edge_directions(verts) if config.exact_collision else None
  spec = config.gripper
  k = config.num_rolls
  parts: list[dict[str, np.ndarray]] = []
  have = 0
  stats = dict(rays=0, antipodal_pairs=0, candidates=0, collision_free=0, rounds=0)
  for rnd in range(config.max_rounds):
    if have >= config.num_grasps or (have == 0 and rnd >= _PATIENCE):
      break  # done, or nothing graspable after a few rounds (e.g. wider than the stroke everywhere)
    stats["rounds"] += 1
    n = config.rays_per_round
    p1, n1 = sample_surface(mesh, n, rng)
    d = sample_cone(-n1, cos_c, rng)
    origins = p1 + config.ray_offset * d
    if config.backend == "polytope":
      t, idx = polytope_exit(planes, origins, d)
      n2 = np.where((idx >= 0)[:, None], planes[np.maximum(idx, 0), :3], 0.0)
    else:
      t, n2 = _mesh_exit(mesh, origins, d, config.ray_offset)
    p2 = origins + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    w = np.linalg.norm(p2 - p1, axis=1)
    ok = np.isfinite(t) & (w >= config.min_width) & (w <= wmax) & (np.einsum("ij,ij->i", d, n2) >= cos_c)
    stats["rays"] += n
    stats["antipodal_pairs"] += int(ok.sum())
    p1, p2, n1, n2, b, w = p1[ok], p2[ok], n1[ok], n2[ok], d[ok], w[ok]
    b = (p2 - p1) / w[:, None]
    m = len(w)
    if m == 0:
      continue
    # k approach directions per pair: rolls about b, evenly spaced, random phase
    u, v = approach_basis(b)
    theta = rng.random(m)[:, None] * (2.0 * np.pi / k) + (2.0 * np.pi / k) * np.arange(k)[None, :]
    a = np.cos(theta)[..., None] * u[:, None] + np.sin(theta)[..., None] * v[:, None]  # (m, k, 3)
    rep = lambda x: np.repeat(x, k, axis=0)  # noqa: E731
    g = dict(contact1=rep(p1), contact2=rep(p2), baseline=rep(b), approach=a.reshape(-1, 3), width=rep(w),
             normal1=rep(n1), normal2=rep(n2))
    stats["candidates"] += len(g["width"])
    if config.self_collision:
      t_g, r_g = grasp_poses(g["contact1"], g["baseline"], g["approach"], g["width"])
      opening = np.minimum(g["width"] + 2.0 * config.finger_clearance, spec.max_width)
      hit = gripper_self_collision(planes, verts, t_g, r_g, opening, spec, config.approach_distance,
                                   config.collision_tolerance, edges=edges)
      g = {key: val[~hit] for key, val in g.items()}
    stats["collision_free"] += len(g["width"])
    parts.append(g)
    have += len(g["width"])
  if parts:
    arr = {key: np.concatenate([p[key] for p in parts])[:config.num_grasps].astype(np.float32) for key in parts[0]}
  else:
    arr = {key: np.zeros((0,) if key == "width" else (0, 3), np.float32) for key in ObjectGrasps._FIELDS}
  return ObjectGrasps(class_id=int(obj.class_id), name=obj.name, stats=stats, **arr)


# ---------------------------------------------------------------------------------------- cache
_MEMORY: dict[str, ObjectGrasps] = {}
#: Part of every cache key: bump it when the sampler's output for a given config and seed changes.
_ALGORITHM_VERSION = 1


def _cache_key(obj: ObjectClass, config: AntipodalConfig, seed: int) -> str:
  h = hashlib.sha256()
  h.update(json.dumps(config.to_dict(), sort_keys=True, default=str).encode())
  h.update(f"{_ALGORITHM_VERSION}|{seed}|{obj.name}|{obj.class_id}".encode())
  h.update(np.ascontiguousarray(obj.vertices, np.float32).tobytes())
  h.update(np.ascontiguousarray(obj.planes, np.float32).tobytes())
  return h.hexdigest()[:20]


def _save_npz_atomic(path: str, grasps: ObjectGrasps) -> None:
  directory = os.path.dirname(path) or "."
  os.makedirs(directory, exist_ok=True)
  fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=directory)
  try:
    with os.fdopen(fd, "wb") as f:
      np.savez(f, class_id=np.int64(grasps.class_id), name=np.array(grasps.name),
               stats=np.array(json.dumps(dict(grasps.stats))), **grasps.arrays())
      f.flush()
      os.fsync(f.fileno())
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise


def _load_npz(path: str) -> ObjectGrasps:
  with np.load(path, allow_pickle=False) as z:
    return ObjectGrasps(class_id=int(z["class_id"]), name=str(z["name"]), stats=json.loads(str(z["stats"])),
                        **{f: np.asarray(z[f]) for f in ObjectGrasps._FIELDS})


def grasp_table(library: ObjectLibrary | None = None, config: AntipodalConfig | None = None, seed: int = 0,
                cache_dir: str | None = None, classes: Sequence[int] | None = None) -> dict[int, ObjectGrasps]:
  """Antipodal grasps of every class of ``library`` (class id → `ObjectGrasps`), cached per class.

  Args:
    library: the `ObjectLibrary` (default `default_library()`).
    config: `AntipodalConfig`.
    seed: integer seed (each class draws from its own stream keyed by its name).
    cache_dir: optional folder for ``<name>-<hash>.npz`` files (written atomically; the hash covers the
      geometry, config and seed, so a stale file is never used). Results are also kept in memory.
    classes: only these class ids (default: all).
  """
  library = library or default_library()
  if not isinstance(library, ObjectLibrary):
    raise ValueError(f"library must be an ObjectLibrary, got {type(library).__name__}")
  config = config or AntipodalConfig()
  ids = [c.class_id for c in library.classes] if classes is None else [int(c) for c in classes]
  out = {}
  for cid in ids:
    if not 1 <= cid <= len(library.classes):
      raise ValueError(f"classes: class id {cid} is not in 1..{len(library.classes)}")
    obj = library.classes[cid - 1]
    key = _cache_key(obj, config, seed)
    if key in _MEMORY:
      out[cid] = _MEMORY[key]
      continue
    path = os.path.join(cache_dir, f"{obj.name}-{key}.npz") if cache_dir else None
    grasps = None
    if path and os.path.exists(path):
      try:
        grasps = _load_npz(path)
      except Exception:  # a corrupted cache file is regenerated  # pylint: disable=broad-except
        grasps = None
    if grasps is None:
      grasps = antipodal_grasps(obj, config, seed)
      if path:
        _save_npz_atomic(path, grasps)
    _MEMORY[key] = grasps
    out[cid] = grasps
  return out
