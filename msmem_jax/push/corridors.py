"""Visibility corridors (after arXiv 2506.02286): fans of 2-D rays grouped by the objects they cross.

A ray is sampled at fixed steps (in cells) over the top-down instance map. Per ray we keep the ordered
sequence of object instances it crosses (consecutive samples of one instance count once; background
between two visits of the same instance does not split it), the ray length and the occupancy of its free
samples. Adjacent rays (in fan order) with the same ordered sequence merge into a corridor, optionally
capped at a maximum width. A corridor's score (lower is better) is

  w_obj · #objects + w_len · mean length / length_norm + w_free · Σ_free occ / #samples − w_width · ln(1 + width)

where the third term is 2506.02286's "mean occupancy of the free parts × free fraction" aggregated over the
corridor's rays. Everything is static-shape: R rays give R corridor slots (unused slots are invalid, score +inf).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct


@dataclasses.dataclass(frozen=True)
class CorridorWeights:
  """Weights of the corridor score (lower is better).

  Attributes:
    objects: per object instance crossed (2506.02286: 5).
    length: on mean ray length / length_norm (view corridors 5: short is better; push corridors −10:
      long free space is better).
    free_occupancy: on the free samples' occupancy × free fraction (2).
    width: on ln(1 + width), subtracted (5: wide corridors are better).
  """

  objects: float = 5.0
  length: float = 5.0
  free_occupancy: float = 2.0
  width: float = 5.0


@struct.dataclass
class RayFeatures:
  """Per-ray features of a fan of R rays.

  Attributes:
    objects: ``(R, M)`` int32 ordered instance ids crossed from the ray's origin (0 = unused slot).
    n_objects: ``(R,)`` int32 number of instance visits (may exceed M; the sequence is truncated).
    length: ``(R,)`` float32 ray length (cells).
    free_occupancy: ``(R,)`` sum of the occupancy of the free (non-object) samples.
    n_samples: ``(R,)`` int32 counted samples (object + free; ignored instance excluded).
    valid: ``(R,)`` bool.
  """

  objects: jax.Array
  n_objects: jax.Array
  length: jax.Array
  free_occupancy: jax.Array
  n_samples: jax.Array
  valid: jax.Array


@struct.dataclass
class Corridors:
  """Corridors of a fan of R rays (R slots; slot c is the c-th corridor in fan order).

  Attributes:
    ray_corridor: ``(R,)`` int32 corridor slot of each ray.
    first_ray, last_ray: ``(R,)`` int32 fan index of each corridor's first / last ray.
    width: ``(R,)`` int32 number of rays (0 for unused slots).
    objects: ``(R, M)`` the corridor's ordered instance sequence; n_objects ``(R,)``.
    mean_length: ``(R,)`` mean ray length (cells).
    free_term: ``(R,)`` Σ free occupancy / Σ samples.
    valid: ``(R,)`` bool (used slot made of valid rays).
    score: ``(R,)`` float32 (+inf where invalid).
  """

  ray_corridor: jax.Array
  first_ray: jax.Array
  last_ray: jax.Array
  width: jax.Array
  objects: jax.Array
  n_objects: jax.Array
  mean_length: jax.Array
  free_term: jax.Array
  valid: jax.Array
  score: jax.Array

  def best(self):
    """Slot of the lowest-score valid corridor (first on ties)."""
    return jnp.argmin(self.score)


def exit_distance(origins, directions, bounds):
  """Distance (cells) from ``origins (R, 2)`` along unit ``directions`` to the edge of the rectangle
  ``bounds = (i0, i1, j0, j1)`` (cell coordinates; origins assumed inside)."""
  lo = jnp.asarray([bounds[0], bounds[2]], jnp.float32)
  hi = jnp.asarray([bounds[1], bounds[3]], jnp.float32)
  d = directions
  safe = jnp.where(jnp.abs(d) > 1e-12, d, 1.0)
  t = jnp.where(d > 1e-12, (hi - origins) / safe, jnp.where(d < -1e-12, (lo - origins) / safe, jnp.inf))
  return jnp.maximum(jnp.min(t, axis=-1), 0.0)


def cast_ray_features(instances, occupancy, origins, directions, lengths, n_steps: int, step: float, bounds,
                      ignore_id=0, max_objects: int = 8) -> RayFeatures:
  """Sample R rays ``origin + k·step·direction`` (k = 0..n_steps−1, up to each ray's length) on the maps.

  Args:
    instances: ``(nx, ny)`` int32 instance ids (0 = no object).
    occupancy: ``(nx, ny)`` top-down occupancy of the free samples.
    origins: ``(R, 2)`` ray origins in cell coordinates (cell ``i`` spans ``[i, i + 1)``).
    directions: ``(R, 2)`` unit directions (cells).
    lengths: ``(R,)`` ray lengths (cells); samples beyond are dropped.
    n_steps: static number of samples per ray.
    step: sample spacing (cells).
    bounds: ``(i0, i1, j0, j1)`` static region; samples outside it are dropped.
    ignore_id: instance id treated as absent (neither object nor free), e.g. the pushed object itself;
      0 ignores nothing.
    max_objects: static length M of the stored instance sequences.
  """
  nx, ny = instances.shape
  t = jnp.arange(n_steps, dtype=jnp.float32) * step  # (S,)
  pts = origins[:, None, :] + t[None, :, None] * directions[:, None, :]  # (R, S, 2)
  cell = jnp.floor(pts).astype(jnp.int32)
  inside = ((cell[..., 0] >= bounds[0]) & (cell[..., 0] < bounds[1]) & (cell[..., 1] >= bounds[2])
            & (cell[..., 1] < bounds[3]))
  ok = inside & (t[None, :] <= lengths[:, None] + 1e-4)
  ci = jnp.clip(cell[..., 0], 0, nx - 1)
  cj = jnp.clip(cell[..., 1], 0, ny - 1)
  ids = instances[ci, cj]
  occ = occupancy[ci, cj]
  ignored = (ids == ignore_id) & (ignore_id != 0)
  counted = ok & ~ignored
  obj_id = jnp.where(counted & (ids > 0), ids, 0)
  # previous object id seen along the ray (background in between does not reset it)
  s_idx = jnp.arange(n_steps)
  last = jax.lax.cummax(jnp.where(obj_id > 0, s_idx[None, :], -1), axis=1)
  prev_last = jnp.concatenate([jnp.full((last.shape[0], 1), -1, last.dtype), last[:, :-1]], axis=1)
  prev_id = jnp.where(prev_last >= 0, jnp.take_along_axis(obj_id, jnp.maximum(prev_last, 0), axis=1), 0)
  start = (obj_id > 0) & (obj_id != prev_id)
  order = jnp.cumsum(start.astype(jnp.int32), axis=1)  # visit number of each start sample
  slots = jnp.arange(1, max_objects + 1)
  hit = start[:, :, None] & (order[:, :, None] == slots[None, None, :])  # (R, S, M)
  objects = jnp.max(jnp.where(hit, obj_id[:, :, None], 0), axis=1).astype(jnp.int32)
  free = counted & (obj_id == 0)
  return RayFeatures(objects=objects, n_objects=order[:, -1].astype(jnp.int32),
                     length=jnp.asarray(lengths, jnp.float32),
                     free_occupancy=jnp.sum(jnp.where(free, occ, 0.0), axis=1),
                     n_samples=jnp.sum(counted, axis=1).astype(jnp.int32), valid=jnp.any(ok, axis=1))


def group_corridors(rays: RayFeatures, weights: CorridorWeights, length_norm: float,
                    max_width: int | None = None, valid=None) -> Corridors:
  """Merge adjacent rays with equal instance sequences into corridors and score them.

  Args:
    rays: `RayFeatures` of R rays in fan order.
    weights: `CorridorWeights`.
    length_norm: length (cells) that divides the mean ray length.
    max_width: static cap on rays per corridor (longer runs are split; None: no cap).
    valid: optional extra ``(R,)`` ray mask.
  """
  r = rays.valid.shape[0]
  ok = rays.valid if valid is None else rays.valid & valid
  idx = jnp.arange(r)
  same_prev = jnp.all(rays.objects[1:] == rays.objects[:-1], axis=1) & (rays.n_objects[1:] == rays.n_objects[:-1])
  same_prev = same_prev & ok[1:] & ok[:-1]
  new = jnp.concatenate([jnp.array([True]), ~same_prev])
  if max_width is not None:
    run_start = jax.lax.cummax(jnp.where(new, idx, 0), axis=0)
    new = new | ((idx - run_start) % int(max_width) == 0)
  cid = jnp.cumsum(new.astype(jnp.int32)) - 1
  seg = lambda x: jax.ops.segment_sum(x, cid, num_segments=r)
  width = seg(jnp.ones((r,), jnp.int32))
  used = width > 0
  first = jnp.where(used, jax.ops.segment_min(idx, cid, num_segments=r), 0)
  last = jnp.where(used, jax.ops.segment_max(idx, cid, num_segments=r), 0)
  all_ok = seg(ok.astype(jnp.int32)) == width
  valid_c = used & all_ok
  wf = jnp.maximum(width, 1).astype(jnp.float32)
  mean_len = seg(rays.length) / wf
  n_samp = seg(rays.n_samples).astype(jnp.float32)
  free_term = seg(rays.free_occupancy) / jnp.maximum(n_samp, 1.0)
  n_obj = jnp.take(rays.n_objects, first)
  objects = jnp.take(rays.objects, first, axis=0)
  score = (weights.objects * n_obj + weights.length * mean_len / length_norm + weights.free_occupancy * free_term
           - weights.width * jnp.log1p(width.astype(jnp.float32)))
  score = jnp.where(valid_c, score, jnp.inf)
  return Corridors(ray_corridor=cid.astype(jnp.int32), first_ray=first.astype(jnp.int32),
                   last_ray=last.astype(jnp.int32), width=width.astype(jnp.int32), objects=objects,
                   n_objects=jnp.where(used, n_obj, 0), mean_length=jnp.where(used, mean_len, 0.0),
                   free_term=jnp.where(used, free_term, 0.0), valid=valid_c, score=score.astype(jnp.float32))
