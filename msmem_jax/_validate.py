"""Host-side input validation: every error names the argument and the expected shape or range.

These run on concrete values before anything is traced. Inside `jax.jit` the arguments are tracers:
shape checks still apply (shapes are static) while value checks (finiteness, ranges) are skipped.
"""

from __future__ import annotations

from typing import Sequence

import jax
import numpy as np


def is_concrete(x) -> bool:
  return not isinstance(x, jax.core.Tracer)


def check_finite_vector(name: str, value, n: int) -> np.ndarray:
  """A length-``n`` vector of finite floats, returned as float64 numpy."""
  try:
    arr = np.asarray(value, dtype=np.float64)
  except (TypeError, ValueError):
    raise ValueError(f"{name} must be {n} finite numbers, got {value!r}") from None
  if arr.shape != (n,):
    raise ValueError(f"{name} must have shape ({n},), got shape {arr.shape}")
  if not np.all(np.isfinite(arr)):
    raise ValueError(f"{name} must be finite, got {arr.tolist()}")
  return arr


def check_shape(name: str, x, expected: Sequence[int | None]) -> None:
  """Raise unless ``x.shape`` matches ``expected`` (``None`` entries match any size)."""
  shape = tuple(np.shape(x))
  if len(shape) != len(expected) or any(e is not None and s != e for s, e in zip(shape, expected)):
    exp = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
    raise ValueError(f"{name} must have shape {exp} (rank {len(expected)}), got {shape}")


def check_trailing(name: str, x, trailing: Sequence[int], min_rank: int | None = None) -> None:
  """Raise unless the last axes of ``x`` are ``trailing`` (and rank ≥ ``min_rank``)."""
  shape = tuple(np.shape(x))
  k = len(trailing)
  rank_ok = len(shape) >= (min_rank if min_rank is not None else k)
  if not rank_ok or shape[len(shape) - k:] != tuple(trailing):
    raise ValueError(f"{name} must have shape (..., {', '.join(map(str, trailing))}), got {shape}")


def check_pose(name: str, pose, batched: bool = False) -> None:
  """A camera-to-world transform ``(4, 4)`` (or ``(V, 4, 4)`` when ``batched``): finite, rigid."""
  if batched:
    check_shape(name, pose, (None, 4, 4))
  else:
    check_shape(name, pose, (4, 4))
  if not is_concrete(pose):
    return
  p = np.asarray(pose, dtype=np.float64).reshape(-1, 4, 4)
  if not np.all(np.isfinite(p)):
    raise ValueError(f"{name} must be finite (got NaN or inf entries)")
  rot = p[:, :3, :3]
  err = np.abs(np.einsum("vij,vkj->vik", rot, rot) - np.eye(3)).max()
  if err > 1e-3:
    raise ValueError(f"{name} rotation block must be orthonormal (max |RRᵀ − I| = {err:.3g})")
  if np.abs(p[:, 3] - np.array([0, 0, 0, 1.0])).max() > 1e-6:
    raise ValueError(f"{name} last row must be [0, 0, 0, 1]")


def check_positive(name: str, value) -> float:
  try:
    v = float(value)
  except (TypeError, ValueError):
    raise ValueError(f"{name} must be a positive number, got {value!r}") from None
  if not np.isfinite(v) or v <= 0:
    raise ValueError(f"{name} must be a positive finite number, got {value!r}")
  return v


def check_range(name: str, value, lo: float, hi: float) -> float:
  try:
    v = float(value)
  except (TypeError, ValueError):
    raise ValueError(f"{name} must be a number in [{lo}, {hi}], got {value!r}") from None
  if not (lo <= v <= hi):
    raise ValueError(f"{name} must lie in [{lo}, {hi}], got {value!r}")
  return v


def instance_or_default(name: str, value, cls):
  """``cls()`` when ``value`` is None, else ``value`` if it is a ``cls``; a ValueError naming ``name`` otherwise."""
  if value is None:
    return cls()
  if not isinstance(value, cls):
    article = "an" if cls.__name__[:1].upper() in "AEIOU" else "a"
    raise ValueError(f"{name} must be {article} {cls.__name__} or None, got {type(value).__name__}")
  return value


def check_fields(obj, positive=(), non_negative=(), sizes3=()) -> None:
  """Validate a config dataclass's numeric fields; the ValueError names ``Type.field`` and the value.

  Args:
    obj: the dataclass instance.
    positive: names of fields that must be > 0.
    non_negative: names of fields that must be ≥ 0.
    sizes3: names of fields that must be three positive sizes.
  """
  kind = type(obj).__name__
  for name in positive:
    if not float(getattr(obj, name)) > 0:
      raise ValueError(f"{kind}.{name} must be positive, got {getattr(obj, name)!r}")
  for name in non_negative:
    if not float(getattr(obj, name)) >= 0:
      raise ValueError(f"{kind}.{name} must be non-negative, got {getattr(obj, name)!r}")
  for name in sizes3:
    v = getattr(obj, name)
    if len(v) != 3 or any(not x > 0 for x in v):
      raise ValueError(f"{kind}.{name} must be three positive sizes, got {v!r}")


def check_integer_dtype(name: str, x, what: str = "integer ids") -> None:
  """Raise unless ``x`` has an integer dtype (bool is not one). Static: runs on tracers too."""
  dtype = x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype
  if not np.issubdtype(dtype, np.integer):
    raise ValueError(f"{name} must have an integer dtype ({what}), got dtype {dtype}")


def _concrete_extent(x):
  """``(array, min, max)`` of a concrete, non-empty ``x``; None for tracers (inside jit) and empty arrays."""
  if not is_concrete(x):
    return None
  a = np.asarray(x)
  if a.size == 0:
    return None
  return a, a.min(), a.max()


def check_int_range(name: str, x, lo: int, hi: int, what: str = "values", note: str = "") -> None:
  """For a concrete ``x``: raise unless every entry lies in ``[lo, hi)`` (``note`` follows the range in the
  message). Skipped for tracers (inside jit)."""
  extent = _concrete_extent(x)
  if extent is None:
    return
  a, mn, mx = extent
  if lo <= mn and mx < hi:
    return
  bad = int(np.count_nonzero((a < lo) | (a >= hi)))
  raise ValueError(f"{name} must hold {what} in [{lo}, {hi}){note}, got {bad} of {a.size} entries outside "
                   f"(min {mn}, max {mx})")


def check_finite_array(name: str, x, lo: float | None = None, hi: float | None = None, lo_open: bool = False) -> None:
  """For a concrete ``x``: raise unless every entry is finite and lies in ``[lo, hi]`` (``(lo, hi]`` when
  ``lo_open``; ``None`` bounds are not checked). Skipped for tracers (inside jit), so it costs two host
  reductions (a min and a max; NaN propagates into both) on concrete arrays and nothing in traced code."""
  extent = _concrete_extent(x)
  if extent is None:
    return
  a, mn, mx = extent
  lo_ok = lo is None or (mn > lo if lo_open else mn >= lo)
  if np.isfinite(mn) and np.isfinite(mx) and lo_ok and (hi is None or mx <= hi):
    return
  bad = int(np.count_nonzero(~np.isfinite(a)))
  if bad:
    raise ValueError(f"{name} must be finite, got {bad} of {a.size} entries NaN or inf")
  if not lo_ok:
    if lo_open:
      bound = "positive (> 0)" if lo == 0 else f"> {lo}"
    else:
      bound = "non-negative (≥ 0)" if lo == 0 else f"≥ {lo}"
    n = int(np.count_nonzero(a <= lo if lo_open else a < lo))
    raise ValueError(f"{name} must be {bound}, got {n} of {a.size} entries out of range (min {float(mn):.6g})")
  n = int(np.count_nonzero(a > hi))
  raise ValueError(f"{name} must be ≤ {hi}, got {n} of {a.size} entries out of range (max {float(mx):.6g})")
