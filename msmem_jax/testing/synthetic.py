"""A synthetic box world: axis-aligned boxes in the shelf, rendered analytically.

Used by the demo, tests and benchmarks to make realistic beliefs without the MuJoCo simulator
(`msmem_jax.sim`). Each box has a class label; the shelf's floor, walls and ceiling are boxes of class 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax.geometry.camera import Intrinsics, camera_rays
from msmem_jax.robot.workspace import ShelfSpec


@struct.dataclass
class BoxWorld:
  """Axis-aligned boxes: ``lower``/``upper`` ``(B, 3)`` corners and integer ``label`` ``(B,)``."""

  lower: jax.Array
  upper: jax.Array
  label: jax.Array


def random_box_world(seed: int, n_objects: int = 8, n_classes: int = 6, interior_lower=(-0.39, 0.0, 0.0),
                     interior_upper=(0.39, 0.40, 0.255)) -> BoxWorld:
  """Shelf plus ``n_objects`` non-overlapping upright boxes with labels in ``1..n_classes-1``."""
  rng = np.random.default_rng(seed)
  lo_s, hi_s = ShelfSpec(tuple(interior_lower), tuple(interior_upper)).boxes()
  lo, hi = np.asarray(interior_lower), np.asarray(interior_upper)
  objs_lo, objs_hi, labels = [], [], []
  tries = 0
  while len(objs_lo) < n_objects and tries < 1000:
    tries += 1
    half = rng.uniform([0.02, 0.02, 0.04], [0.06, 0.05, 0.11])
    c = rng.uniform(lo[:2] + half[:2] + 0.01, hi[:2] - half[:2] - 0.01)
    b_lo = np.array([c[0] - half[0], c[1] - half[1], lo[2]])
    b_hi = np.array([c[0] + half[0], c[1] + half[1], min(lo[2] + 2 * half[2], hi[2] - 0.01)])
    if any(np.all(b_lo[:2] < oh[:2] + 0.005) and np.all(b_hi[:2] > ol[:2] - 0.005) for ol, oh in zip(objs_lo, objs_hi)):
      continue
    objs_lo.append(b_lo)
    objs_hi.append(b_hi)
    labels.append(int(rng.integers(1, n_classes)))
  lower = np.concatenate([lo_s, np.array(objs_lo).reshape(-1, 3)])
  upper = np.concatenate([hi_s, np.array(objs_hi).reshape(-1, 3)])
  label = np.concatenate([np.zeros(len(lo_s), int), np.array(labels, int)])
  return BoxWorld(jnp.asarray(lower, jnp.float32), jnp.asarray(upper, jnp.float32), jnp.asarray(label, jnp.int32))


def render_rays(world: BoxWorld, origins, directions):
  """Ray lengths ``(R,)`` to the first box hit (inf if none) and the hit box's label ``(R,)`` (−1 if none)."""
  inv = 1.0 / jnp.where(jnp.abs(directions) < 1e-12, 1e-12, directions)
  ta = (world.lower[None] - origins[:, None]) * inv[:, None]
  tb = (world.upper[None] - origins[:, None]) * inv[:, None]
  t0 = jnp.max(jnp.minimum(ta, tb), -1)
  t1 = jnp.min(jnp.maximum(ta, tb), -1)
  hit = (t1 >= t0) & (t1 > 0)
  t = jnp.where(hit, jnp.maximum(t0, 0.0), jnp.inf)
  j = jnp.argmin(t, axis=1)
  tmin = jnp.take_along_axis(t, j[:, None], 1)[:, 0]
  return tmin, jnp.where(jnp.isfinite(tmin), world.label[j], -1)


def render_depth(world: BoxWorld, intrinsics: Intrinsics, pose, stride: int = 1, far: float = 1.5):
  """Optical-axis depth ``(rows, cols)`` (NaN beyond ``far`` or no hit) and class image (−1 = none)."""
  rows, cols = intrinsics.ray_grid_shape(stride)
  o, d, f = camera_rays(intrinsics, pose, stride)
  t, lab = render_rays(world, o, d)
  depth = t * f
  depth = jnp.where(depth <= far, depth, jnp.nan)
  return depth.reshape(rows, cols), jnp.where(jnp.isnan(depth), -1, lab).reshape(rows, cols)
