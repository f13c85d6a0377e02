"""The conftest's bound on memory maps: XLA executables cost mappings, and emptying JAX's caches frees them."""

import gc

import jax
import jax.numpy as jnp
import pytest

from conftest import map_count


def test_clearing_the_caches_frees_the_mappings_of_compiled_executables():
  if map_count() is None:
    pytest.skip("no /proc/self/maps on this platform")
  jax.clear_caches()
  gc.collect()
  before = map_count()
  x = jnp.arange(8.0)
  # distinct programs (a different constant each), so each one is compiled and kept by jit's cache
  fns = [jax.jit(lambda v, k=k: jnp.sin(v) * k + k) for k in range(100)]
  for f in fns:
    f(x).block_until_ready()
  grown = map_count()
  assert grown - before > 100, (before, grown)  # at least one mapping per executable kept alive
  jax.clear_caches()
  del fns
  gc.collect()
  after = map_count()
  assert after - before < 0.5 * (grown - before), (before, grown, after)
