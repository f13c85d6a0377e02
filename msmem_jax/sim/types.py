"""Shared data types of the simulator: object classes, the object library and scene pytrees.

The shelf (`ShelfSpec`) is the robot's workspace and lives in `msmem_jax.robot`; it is re-exported here.

Every object is a convex polytope (a box, or a convex prism/hull with ≤ 64 vertices for round objects,
since MJX-JAX has no cylinder–box/mesh contacts and `mjx.ray` misses cylinders). A polytope is stored
both as vertices (for MuJoCo meshes and trimesh) and as half-spaces ``n·x ≤ d`` (for ray casting and
voxelisation), in the object frame whose origin is the centre of the object's bounding box.
Class 0 is the background (shelf, floor, empty); object classes are 1..K.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax.robot.workspace import ShelfSpec

__all__ = ["ObjectClass", "ObjectLibrary", "Scene", "ShelfSpec"]


@dataclasses.dataclass(frozen=True)
class ObjectClass:
  """One object type.

  Attributes:
    name: e.g. ``"cracker_box"``.
    class_id: semantic id in 1..K.
    kind: ``"box"`` or ``"hull"`` (convex prism or hull).
    vertices: ``(V, 3)`` object-frame vertices (metres), centred on the bounding box.
    planes: ``(P, 4)`` object-frame half-spaces ``[n, d]`` with unit ``n``: inside ⇔ n·x ≤ d for all.
    mass: kg. friction: sliding friction coefficient.
    rgba: display colour.
  """

  name: str
  class_id: int
  kind: str
  vertices: np.ndarray
  planes: np.ndarray
  mass: float
  friction: float = 0.5
  rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)

  @property
  def half_extents(self) -> np.ndarray:
    return 0.5 * (self.vertices.max(0) - self.vertices.min(0))

  def __hash__(self):
    return hash((self.name, self.class_id))

  def __eq__(self, other):
    return isinstance(other, ObjectClass) and (self.name, self.class_id) == (other.name, other.class_id)


@struct.dataclass
class Scene:
  """A shelf scene with up to N objects (padded; static capacity).

  Attributes:
    class_id: ``(N,)`` int32 semantic class (0 = empty slot).
    pos: ``(N, 3)`` world position of each object's centre (metres).
    quat: ``(N, 4)`` world orientation, MuJoCo's (w, x, y, z).
    valid: ``(N,)`` bool, real objects (False for padding and removed objects).
  """

  class_id: jax.Array
  pos: jax.Array
  quat: jax.Array
  valid: jax.Array

  @property
  def capacity(self) -> int:
    return self.class_id.shape[-1]

  @classmethod
  def empty(cls, capacity: int) -> "Scene":
    return cls(jnp.zeros((capacity,), jnp.int32), jnp.zeros((capacity, 3), jnp.float32),
               jnp.tile(jnp.array([1.0, 0, 0, 0], jnp.float32), (capacity, 1)), jnp.zeros((capacity,), bool))


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectLibrary:
  """The object classes of a scene distribution, with padded per-class arrays for batched code.

  Index 0 of every array is the background class (no geometry; its rows repeat class 1's so they
  stay finite). Polytopes with fewer planes/vertices than the maximum repeat their first entry.

  Attributes:
    classes: the `ObjectClass` list, ``classes[i].class_id == i + 1``.
  """

  classes: tuple[ObjectClass, ...]

  def __post_init__(self):
    if not self.classes:
      raise ValueError("classes must hold at least one ObjectClass")
    for i, c in enumerate(self.classes):
      if c.class_id != i + 1:
        raise ValueError(f"classes[{i}].class_id must be {i + 1}, got {c.class_id} ({c.name})")

  @property
  def n_classes(self) -> int:
    """K + 1 (background included) — the semantic map's channel count."""
    return len(self.classes) + 1

  @property
  def names(self) -> tuple[str, ...]:
    return ("background",) + tuple(c.name for c in self.classes)

  def by_name(self, name: str) -> ObjectClass:
    for c in self.classes:
      if c.name == name:
        return c
    raise ValueError(f"unknown object class {name!r}; known: {[c.name for c in self.classes]}")

  def _padded(self, attr: str) -> np.ndarray:
    rows = [getattr(c, attr) for c in self.classes]
    n = max(len(r) for r in rows)
    out = [np.concatenate([r, np.repeat(r[:1], n - len(r), 0)]) for r in rows]
    return np.stack([out[0]] + out).astype(np.float32)

  @property
  def planes(self) -> np.ndarray:
    """``(K + 1, P, 4)`` object-frame half-spaces."""
    return self._padded("planes")

  @property
  def vertices(self) -> np.ndarray:
    """``(K + 1, V, 3)`` object-frame vertices."""
    return self._padded("vertices")

  @property
  def half_extents(self) -> np.ndarray:
    """``(K + 1, 3)`` bounding half extents."""
    he = np.stack([c.half_extents for c in self.classes])
    return np.concatenate([he[:1], he]).astype(np.float32)

  def __hash__(self):
    return hash(self.classes)

  def __eq__(self, other):
    return isinstance(other, ObjectLibrary) and self.classes == other.classes
