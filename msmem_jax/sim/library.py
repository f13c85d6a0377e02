"""The default object library: grocery items with YCB / MEM dimensions, as convex polytopes.

Every class is generated in code from one row of `OBJECT_TABLE` (a data table, no geometry literals
elsewhere): boxes as 8-vertex / 6-plane boxes, round objects as convex prisms (cans) or hulls of stacked
cross-sections (bottles), with ≤ 64 vertices, so that MJX-JAX can collide them (no cylinders) and a
half-space ray caster can render them. Dimensions and masses follow the YCB object set (Calli et al.,
2015) where a YCB item exists, and the box-shaped grocery items of MEM (mem_reference.md §1.4)
otherwise.

The object frame has its origin at the centre of the bounding box, +z up (the object's upright pose),
so an upright object resting on the floor ``z = 0`` has its centre at ``z = half_extents[2]``.

The meshes can be written to OBJ files for other tools::

  python -m msmem_jax.sim.library --export assets/objects

but the library never reads those files: `default_library()` always generates the geometry.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from typing import Sequence

import numpy as np
import trimesh

from msmem_jax.sim.types import ObjectClass, ObjectLibrary

#: Largest hull vertex count of a generated class (MJX-JAX convex–convex collision cost grows with it).
MAX_HULL_VERTICES = 64


@dataclasses.dataclass(frozen=True)
class ClassSpec:
  """One row of the object table: how to generate an `ObjectClass`.

  Attributes:
    name: class name (unique).
    shape: ``"box"``, ``"cylinder"``, ``"rounded_box"`` or ``"bottle"``.
    size: bounding box ``(x, y, z)`` in metres, z = upright height. For a cylinder ``x == y`` is the
      diameter.
    mass: kg.
    friction: sliding friction coefficient.
    rgba: display colour.
    segments: polygon vertices per cross-section (cylinder / bottle) or per corner (rounded box).
    corner: corner radius of a rounded box or a rounded-rectangle bottle body (metres).
    profile: bottle cross-sections ``((z_frac, x_frac, y_frac), ...)`` from bottom to top, as fractions
      of ``size``; each section is an ellipse (``corner == 0``) or rounded rectangle.
    source: where the dimensions come from.
  """

  name: str
  shape: str
  size: tuple[float, float, float]
  mass: float
  friction: float = 0.5
  rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
  segments: int = 20
  corner: float = 0.0
  profile: tuple[tuple[float, float, float], ...] = ()
  source: str = ""


#: The default classes, in class-id order (class_id = row index + 1). Sizes/masses: YCB where named.
OBJECT_TABLE: tuple[ClassSpec, ...] = (
    ClassSpec("cracker_box", "box", (0.060, 0.158, 0.210), 0.411, rgba=(0.85, 0.20, 0.15, 1),
              source="YCB 003"),
    ClassSpec("sugar_box", "box", (0.038, 0.089, 0.175), 0.514, rgba=(0.95, 0.85, 0.30, 1),
              source="YCB 004"),
    ClassSpec("pudding_box", "box", (0.035, 0.110, 0.089), 0.187, rgba=(0.55, 0.35, 0.20, 1),
              source="YCB 008"),
    ClassSpec("gelatin_box", "box", (0.028, 0.085, 0.073), 0.097, rgba=(0.90, 0.45, 0.60, 1),
              source="YCB 009"),
    ClassSpec("cereal_box", "box", (0.087, 0.185, 0.220), 0.390, rgba=(0.95, 0.60, 0.10, 1),
              source="MEM collezione box"),
    ClassSpec("muesli_box", "box", (0.060, 0.140, 0.220), 0.500, rgba=(0.40, 0.65, 0.30, 1),
              source="MEM muesli box"),
    ClassSpec("milk_carton", "box", (0.070, 0.070, 0.230), 0.600, rgba=(0.90, 0.92, 0.95, 1),
              source="MEM vollmilch carton (mass: 0.5 L)"),
    ClassSpec("baking_mix_box", "box", (0.051, 0.080, 0.170), 0.300, rgba=(0.75, 0.60, 0.45, 1),
              source="MEM backmeel box"),
    ClassSpec("tomato_soup_can", "cylinder", (0.066, 0.066, 0.101), 0.349, rgba=(0.80, 0.10, 0.10, 1),
              source="YCB 005"),
    ClassSpec("master_chef_can", "cylinder", (0.102, 0.102, 0.139), 0.414, rgba=(0.15, 0.35, 0.80, 1),
              source="YCB 002"),
    ClassSpec("chips_can", "cylinder", (0.075, 0.075, 0.250), 0.205, rgba=(0.95, 0.75, 0.15, 1),
              source="YCB 001"),
    ClassSpec("potted_meat_can", "rounded_box", (0.050, 0.097, 0.082), 0.370, rgba=(0.20, 0.30, 0.70, 1),
              segments=4, corner=0.012, source="YCB 010"),
    ClassSpec("mustard_bottle", "bottle", (0.050, 0.085, 0.175), 0.603, rgba=(0.95, 0.85, 0.05, 1),
              segments=12,
              profile=((0.0, 1.0, 1.0), (0.70, 1.0, 1.0), (0.86, 0.45, 0.55), (1.0, 0.30, 0.35)),
              source="YCB 006"),
    ClassSpec("bleach_cleanser", "bottle", (0.065, 0.098, 0.250), 1.131, rgba=(0.92, 0.92, 0.85, 1),
              segments=3, corner=0.015,
              profile=((0.0, 1.0, 1.0), (0.76, 1.0, 1.0), (0.88, 0.62, 0.75), (1.0, 0.40, 0.35)),
              source="YCB 021"),
)


# ------------------------------------------------------------------------------- 2-D sections
def _ellipse(rx: float, ry: float, n: int) -> np.ndarray:
  """``n`` points on an ellipse; with ``n % 4 == 0`` the polygon's bounding box is ``2rx × 2ry``."""
  t = 2.0 * np.pi * np.arange(n) / n
  return np.stack([rx * np.cos(t), ry * np.sin(t)], -1)


def _rounded_rect(hx: float, hy: float, r: float, per_corner: int) -> np.ndarray:
  """A rounded rectangle ``2hx × 2hy`` with corner radius ``r`` (``per_corner`` arc points each)."""
  r = min(r, hx, hy)
  pts = []
  for cx, cy, a0 in ((hx - r, hy - r, 0.0), (-hx + r, hy - r, 0.5 * np.pi),
                     (-hx + r, -hy + r, np.pi), (hx - r, -hy + r, 1.5 * np.pi)):
    t = a0 + 0.5 * np.pi * np.arange(per_corner) / max(per_corner - 1, 1)
    pts.append(np.stack([cx + r * np.cos(t), cy + r * np.sin(t)], -1))
  return np.concatenate(pts)


def _section(spec: ClassSpec, hx: float, hy: float) -> np.ndarray:
  if spec.corner > 0.0:
    return _rounded_rect(hx, hy, spec.corner, spec.segments)
  return _ellipse(hx, hy, spec.segments)


def _points(spec: ClassSpec) -> np.ndarray:
  """Points whose convex hull is the object (any frame; re-centred later)."""
  sx, sy, sz = spec.size
  if spec.shape == "box":
    c = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T
    return 0.5 * c * np.array(spec.size)
  if spec.shape in ("cylinder", "rounded_box"):
    if spec.shape == "cylinder":
      if abs(sx - sy) > 1e-9:
        raise ValueError(f"{spec.name}: a cylinder needs size x == y (diameter), got {spec.size}")
      sec = _ellipse(0.5 * sx, 0.5 * sy, spec.segments)
    else:
      sec = _rounded_rect(0.5 * sx, 0.5 * sy, spec.corner, spec.segments)
    return np.concatenate([np.c_[sec, np.zeros(len(sec))], np.c_[sec, np.full(len(sec), sz)]])
  if spec.shape == "bottle":
    if len(spec.profile) < 2:
      raise ValueError(f"{spec.name}: a bottle needs ≥ 2 profile sections, got {spec.profile}")
    levels = []
    for zf, xf, yf in spec.profile:
      sec = _section(spec, 0.5 * sx * xf, 0.5 * sy * yf)
      levels.append(np.c_[sec, np.full(len(sec), sz * zf)])
    return np.concatenate(levels)
  raise ValueError(f"{spec.name}: unknown shape {spec.shape!r}; use box, cylinder, rounded_box, bottle")


# ---------------------------------------------------------------------------------- polytopes
def _merge_planes(normals: np.ndarray, offsets: np.ndarray, tol: float = 1e-6) -> np.ndarray:
  """Unique ``[n, d]`` rows (coplanar triangles of a hull collapse to one plane)."""
  planes: list[np.ndarray] = []
  for n, d in zip(normals, offsets):
    n = n / np.linalg.norm(n)
    if not any(np.abs(p[:3] - n).max() < tol and abs(p[3] - d) < tol for p in planes):
      planes.append(np.r_[n, d])
  return np.array(planes)


def polytope(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Convex hull of ``points`` re-centred on its bounding box: ``(vertices (V, 3), planes (P, 4))``.

  Planes are unit outward ``[n, d]`` with inside ⇔ ``n·x ≤ d``; coplanar hull faces are merged.
  """
  hull = trimesh.convex.convex_hull(np.asarray(points, np.float64))
  verts = np.asarray(hull.vertices, np.float64)
  verts = verts - 0.5 * (verts.min(0) + verts.max(0))
  normals = np.asarray(hull.face_normals, np.float64)
  offsets = np.einsum("fi,fi->f", normals, verts[hull.faces[:, 0]])
  return verts, _merge_planes(normals, offsets)


def make_class(spec: ClassSpec, class_id: int) -> ObjectClass:
  """The `ObjectClass` of one table row."""
  if any(not (s > 0) for s in spec.size):
    raise ValueError(f"{spec.name}: size must be positive, got {spec.size}")
  if not spec.mass > 0:
    raise ValueError(f"{spec.name}: mass must be positive, got {spec.mass}")
  verts, planes = polytope(_points(spec))
  if len(verts) > MAX_HULL_VERTICES:
    raise ValueError(f"{spec.name}: {len(verts)} hull vertices > {MAX_HULL_VERTICES}; use fewer segments")
  kind = "box" if spec.shape == "box" else "hull"
  return ObjectClass(name=spec.name, class_id=class_id, kind=kind, vertices=verts.astype(np.float32),
                     planes=planes.astype(np.float32), mass=float(spec.mass),
                     friction=float(spec.friction), rgba=tuple(float(c) for c in spec.rgba))


def library_from_table(table: Sequence[ClassSpec]) -> ObjectLibrary:
  """An `ObjectLibrary` of the rows of ``table``, class ids 1..K in row order."""
  names = [s.name for s in table]
  if len(set(names)) != len(names):
    raise ValueError(f"table: class names must be unique, got {names}")
  return ObjectLibrary(tuple(make_class(s, i + 1) for i, s in enumerate(table)))


def default_library(names: Sequence[str] | None = None) -> ObjectLibrary:
  """The default grocery library (`OBJECT_TABLE`), optionally only the classes ``names`` (in that order).

  Raises:
    ValueError: ``names`` holds an unknown class.
  """
  if names is None:
    return _DEFAULT
  by = {s.name: s for s in OBJECT_TABLE}
  unknown = [n for n in names if n not in by]
  if unknown:
    raise ValueError(f"names: unknown object classes {unknown}; known: {sorted(by)}")
  return library_from_table([by[n] for n in names])


def class_mesh(obj: ObjectClass) -> trimesh.Trimesh:
  """The object's closed triangle mesh (object frame) — the convex hull of its vertices."""
  return trimesh.convex.convex_hull(np.asarray(obj.vertices, np.float64))


def footprint(obj: ObjectClass) -> np.ndarray:
  """Counter-clockwise convex footprint polygon ``(M, 2)`` of the upright object (object frame)."""
  from scipy.spatial import ConvexHull

  xy = np.asarray(obj.vertices, np.float64)[:, :2]
  return xy[ConvexHull(xy).vertices]


def export_meshes(directory: str, library: ObjectLibrary | None = None) -> list[str]:
  """Write ``<name>.obj`` for every class of ``library`` into ``directory``; returns the paths."""
  library = library or default_library()
  os.makedirs(directory, exist_ok=True)
  paths = []
  for c in library.classes:
    path = os.path.join(directory, f"{c.name}.obj")
    text = trimesh.exchange.obj.export_obj(class_mesh(c), include_normals=False, include_texture=False,
                                           header=f"msmem_jax object class {c.class_id}: {c.name}")
    with open(path, "w") as f:
      f.write(text)
    paths.append(path)
  return paths


_DEFAULT = library_from_table(OBJECT_TABLE)


def main(argv: Sequence[str] | None = None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--export", metavar="DIR", help="write one OBJ per class into DIR")
  args = parser.parse_args(argv)
  lib = default_library()
  for c in lib.classes:
    he = c.half_extents
    print(f"{c.class_id:2d} {c.name:18s} {c.kind:4s} {2 * he[0]:.3f}x{2 * he[1]:.3f}x{2 * he[2]:.3f} m "
          f"{c.mass:.3f} kg V={len(c.vertices):2d} P={len(c.planes):2d}")
  if args.export:
    for p in export_meshes(args.export, lib):
      print("wrote", p)


if __name__ == "__main__":
  main()
