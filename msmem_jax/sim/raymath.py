"""Ray–polytope arithmetic shared by the XLA casting methods (`render`) and the GPU kernel (`render_pallas`).

Everything works on per-axis components (lists of three broadcastable arrays), so both run the same
operations in the same order and give the same hits to the last bit.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

__all__ = ["AABB_PAD", "box_entry", "clip_by_plane", "interval_hit", "safe_inverse"]

#: Bounding boxes are grown by this much (metres) before culling, so that rounding in the exact plane
#: test can never put a hit in front of its box's entry distance.
AABB_PAD = 1e-5


def clip_by_plane(t_in, t_out, n, d, o, u):
  """Clip the ray intervals ``[t_in, t_out]`` of rays ``o + t·u`` by the half-space ``n·x ≤ d``.

  ``n``, ``o``, ``u``: per-axis components; ``t_in``/``t_out`` ``None`` start unconstrained. A front-facing
  plane (n·u < 0) raises ``t_in`` to ``(d − n·o) / (n·u)``; any other plane lowers ``t_out`` to
  ``(d − n·o) / |n·u|`` (``−inf`` for a parallel plane with the origin outside, ``+inf`` inside).
  """
  inf = math.inf  # Python scalars, not array constants: Triton's lowering (render_pallas) takes only these
  num = d - (n[0] * o[0] + n[1] * o[1] + n[2] * o[2])
  den = n[0] * u[0] + n[1] * u[1] + n[2] * u[2]
  front = den < 0
  ti = jnp.where(front, num / den, -inf)
  to = jnp.where(front, inf, num / jnp.abs(den))
  return (ti if t_in is None else jnp.maximum(t_in, ti)), (to if t_out is None else jnp.minimum(t_out, to))


def interval_hit(t_in, t_out):
  """Hit distance of clipped ray intervals: ``t_in``, or ``t_out`` for a ray starting inside; inf if missed."""
  t_hit = jnp.where(t_in >= 0, t_in, t_out)  # a ray starting inside exits at t_out
  return jnp.where((t_in <= t_out) & (t_out >= 0), t_hit, math.inf)


def safe_inverse(u):
  """``1 / u`` with components below 1e-30 in magnitude pushed to ±1e-30 (slab tests of axis-parallel rays)."""
  tiny = 1e-30
  return 1.0 / jnp.where(jnp.abs(u) < tiny, jnp.where(u < 0, -tiny, tiny), u)


def box_entry(lower, upper, o, inv):
  """Ray length ``≥ 0`` at which rays ``o + t·u`` (``inv`` = `safe_inverse` of ``u``) enter the boxes
  ``[lower, upper]`` (per-axis components); inf where they miss."""
  t0 = t1 = None
  for i in range(3):
    ta = (lower[i] - o[i]) * inv[i]
    tb = (upper[i] - o[i]) * inv[i]
    lo, hi = jnp.minimum(ta, tb), jnp.maximum(ta, tb)
    t0 = lo if t0 is None else jnp.maximum(t0, lo)
    t1 = hi if t1 is None else jnp.minimum(t1, hi)
  return jnp.where((t0 <= t1) & (t1 >= 0), jnp.maximum(t0, 0.0), math.inf)
