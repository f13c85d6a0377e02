"""`PushCandidates`: a padded, fixed-capacity set of push actions (MEM's push parametrisation).

A push (mem_reference.md §3.1) is a straight horizontal segment of the fingertip centre from ``start_xy`` to
``end_xy`` at tool height ``height`` (world metres), executed by `msmem_jax.sim.skills.execute_push`. The
start and end are two explicit points (MEM's 6-int motion vector is ambiguous, §8 item 10). Candidate sets
have a static capacity K with a ``valid`` mask so a planner that scores them compiles once per episode;
entries with ``valid = False`` are padding and hold zeros (``poi``/``occluder`` −1).
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax._validate import check_shape


@struct.dataclass
class PushCandidates:
  """K push candidates (padded).

  Attributes:
    start_xy: ``(K, 2)`` world x, y of the fingertip centre at the push start (metres).
    end_xy: ``(K, 2)`` world x, y at the push end.
    height: ``(K,)`` world z of the fingertip centre (metres).
    valid: ``(K,)`` bool, real candidates (False: padding).
    contact_xy: ``(K, 2)`` provenance: the point on the pushed object's boundary the push aims at
      (UPS), or the frontier cell the start was taken from (random sampler).
    poi: ``(K,)`` int32 provenance: rank of the point of interest the push serves (UPS; −1 otherwise).
    occluder: ``(K,)`` int32 provenance: instance id of the object to push (UPS; −1 otherwise).
    score: ``(K,)`` float32 provenance: the POI's best visibility-corridor score (UPS, lower is better;
      0 otherwise).
  """

  start_xy: jax.Array
  end_xy: jax.Array
  height: jax.Array
  valid: jax.Array
  contact_xy: jax.Array
  poi: jax.Array
  occluder: jax.Array
  score: jax.Array

  @property
  def capacity(self) -> int:
    """The static number of slots K."""
    return self.valid.shape[-1]

  def num_valid(self):
    """Number of real candidates (a traced int under jit)."""
    return jnp.sum(self.valid.astype(jnp.int32), axis=-1)

  @property
  def direction(self):
    """``(K, 2)`` unit push directions (zero for zero-length pushes)."""
    d = self.end_xy - self.start_xy
    n = jnp.linalg.norm(d, axis=-1, keepdims=True)
    return jnp.where(n > 0, d / jnp.where(n > 0, n, 1.0), 0.0)

  @property
  def length(self):
    """``(K,)`` push lengths (metres)."""
    return jnp.linalg.norm(self.end_xy - self.start_xy, axis=-1)

  @classmethod
  def empty(cls, capacity: int) -> "PushCandidates":
    """``capacity`` invalid (padding) slots."""
    if isinstance(capacity, bool) or int(capacity) != capacity or capacity < 0:
      raise ValueError(f"capacity must be a non-negative integer, got {capacity!r}")
    k = int(capacity)
    z2 = jnp.zeros((k, 2), jnp.float32)
    return cls(z2, z2, jnp.zeros((k,), jnp.float32), jnp.zeros((k,), bool), z2, jnp.full((k,), -1, jnp.int32),
               jnp.full((k,), -1, jnp.int32), jnp.zeros((k,), jnp.float32))

  @classmethod
  def create(cls, start_xy, end_xy, height, valid=None, capacity: int | None = None, contact_xy=None, poi=None,
             occluder=None, score=None) -> "PushCandidates":
    """Candidates from arrays of N pushes, padded to ``capacity`` (default N).

    Args:
      start_xy, end_xy: ``(N, 2)`` world x, y (metres).
      height: scalar or ``(N,)`` tool height.
      valid: optional ``(N,)`` bool (default all True).
      capacity: static K ≥ N.
      contact_xy, poi, occluder, score: optional provenance (defaults: start, −1, −1, 0).

    Raises:
      ValueError: shapes that disagree, ``capacity < N``, or non-finite values of valid entries.
    """
    s = jnp.asarray(start_xy, jnp.float32)
    check_shape("start_xy", s, (None, 2))
    n = s.shape[0]
    e = jnp.asarray(end_xy, jnp.float32)
    check_shape("end_xy", e, (n, 2))
    h = jnp.broadcast_to(jnp.asarray(height, jnp.float32), (n,)) if np.ndim(height) == 0 else \
        jnp.asarray(height, jnp.float32)
    check_shape("height", h, (n,))
    v = jnp.ones((n,), bool) if valid is None else jnp.asarray(valid, bool)
    check_shape("valid", v, (n,))
    c = s if contact_xy is None else jnp.asarray(contact_xy, jnp.float32)
    check_shape("contact_xy", c, (n, 2))
    p = jnp.full((n,), -1, jnp.int32) if poi is None else jnp.asarray(poi, jnp.int32)
    check_shape("poi", p, (n,))
    o = jnp.full((n,), -1, jnp.int32) if occluder is None else jnp.asarray(occluder, jnp.int32)
    check_shape("occluder", o, (n,))
    sc = jnp.zeros((n,), jnp.float32) if score is None else jnp.asarray(score, jnp.float32)
    check_shape("score", sc, (n,))
    k = n if capacity is None else capacity
    if isinstance(k, bool) or int(k) != k or k < n:
      raise ValueError(f"capacity must be an integer ≥ the {n} pushes given, got {capacity!r}")
    out = cls(s, e, h, v, c, p, o, sc)
    if not isinstance(s, jax.core.Tracer) and not isinstance(v, jax.core.Tracer):
      vv = np.asarray(v)
      for name, arr in (("start_xy", s), ("end_xy", e), ("height", h)):
        a = np.asarray(arr).reshape(n, -1)
        if not np.all(np.isfinite(a[vv])):
          raise ValueError(f"{name} must be finite for valid candidates")
    return out.pad(int(k)).masked()

  def pad(self, capacity: int) -> "PushCandidates":
    """The same candidates in ``capacity ≥ K`` slots (appended padding)."""
    k = self.capacity
    if int(capacity) < k:
      raise ValueError(f"capacity must be ≥ the current capacity {k}, got {capacity!r}")
    if int(capacity) == k:
      return self
    return concatenate([self, PushCandidates.empty(int(capacity) - k)])

  def masked(self) -> "PushCandidates":
    """Padding entries reset to the canonical zeros/−1 (valid entries unchanged)."""
    v = self.valid
    z = lambda x, fill: jnp.where(v.reshape(v.shape + (1,) * (x.ndim - v.ndim)), x, jnp.asarray(fill, x.dtype))
    return PushCandidates(z(self.start_xy, 0), z(self.end_xy, 0), z(self.height, 0), v, z(self.contact_xy, 0),
                          z(self.poi, -1), z(self.occluder, -1), z(self.score, 0))

  def compact(self) -> "PushCandidates":
    """Valid candidates moved to the front (stable order), padding after them; same capacity."""
    order = jnp.argsort(~self.valid, stable=True)
    return jax.tree.map(lambda x: jnp.take(x, order, axis=0), self)

  def to_numpy(self) -> dict[str, np.ndarray]:
    """The valid candidates as host numpy arrays (for `execute_push`)."""
    v = np.asarray(self.valid)
    return {name: np.asarray(getattr(self, name))[v] for name in
            ("start_xy", "end_xy", "height", "contact_xy", "poi", "occluder", "score")}


def concatenate(parts: Sequence[PushCandidates]) -> PushCandidates:
  """Candidates of several sets side by side (capacity = sum of capacities)."""
  if not parts:
    raise ValueError("parts must hold at least one PushCandidates")
  return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *parts)
