"""Full-float32 products for geometry.

On GPUs with tensor cores XLA runs float32 ``dot``\\ s at the default precision as TF32 (10-bit mantissa,
relative error ≈ 5e-4): a pose rotation or a plane offset ``n·p`` of a shelf scene would then be wrong by
≈ 0.1 mm, which is the size of the voxels and depth tolerances this package works with. Geometric products
go through these helpers, which ask for ``Precision.HIGHEST`` (exact float32; the matrices are tiny, so the
cost is nothing). Networks keep JAX's default.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

HIGHEST = jax.lax.Precision.HIGHEST


def matmul(a, b):
  """``a @ b`` in full float32 precision on every backend."""
  return jnp.matmul(a, b, precision=HIGHEST)


def einsum(subscripts: str, *operands):
  """`jnp.einsum` in full float32 precision on every backend."""
  return jnp.einsum(subscripts, *operands, precision=HIGHEST)
