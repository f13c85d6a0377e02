"""Hand-placed shelf scenes for tests and examples."""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
import numpy as np

from msmem_jax.sim.library import default_library
from msmem_jax.sim.types import ObjectLibrary, Scene


def upright_scene(items: Sequence[tuple], capacity: int = 4, lift: float = 5e-4,
                  library: ObjectLibrary | None = None) -> Scene:
  """A `Scene` of upright, yaw-0 objects.

  Args:
    items: ``(class name, x, y)`` — resting ``lift`` above the floor — or ``(class name, x, y, z)`` with an
      explicit centre height.
    capacity: slots of the scene (the rest are empty).
    lift: gap between an object's bottom and the floor when no z is given (metres).
    library: the `ObjectLibrary` (default `default_library()`).
  """
  library = default_library() if library is None else library
  if len(items) > capacity:
    raise ValueError(f"{len(items)} items do not fit a scene of capacity {capacity}")
  cls = np.zeros(capacity, np.int32)
  pos = np.zeros((capacity, 3))
  valid = np.zeros(capacity, bool)
  for i, item in enumerate(items):
    c = library.by_name(item[0])
    z = item[3] if len(item) > 3 else c.half_extents[2] + lift
    cls[i], pos[i], valid[i] = c.class_id, (item[1], item[2], z), True
  quat = np.tile([1.0, 0, 0, 0], (capacity, 1))
  return Scene(jnp.asarray(cls), jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32), jnp.asarray(valid))
