"""Test configuration: CPU only, a persistent compilation cache, strict numerics, bounded memory maps.

Memory maps: every XLA CPU executable a process holds costs it memory mappings (measured: 3 for a one-line
program, 28 for a small loop of matrix products), and Linux caps a process at ``vm.max_map_count`` (65530 by
default). One xdist worker runs hundreds of tests and compiles
thousands of executables, which JAX keeps alive in its caches; past the cap the next ``mmap`` fails inside
LLVM or the cache loader and the worker dies with a segfault (CI at stop 32: two workers lost in
``test_train_action``). ``_bound_memory_maps`` below empties JAX's in-memory caches after any test that leaves
the process above a fraction of the cap; later tests recompile, mostly from the persistent cache.
"""

import gc
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402

_CACHE = os.environ.get(
    "MSMEM_JAX_CACHE", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache")
)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)

import pytest  # noqa: E402

#: fraction of ``vm.max_map_count`` above which the JAX caches are emptied after a test
MAP_FRACTION = 0.4


def _map_limit():
  try:
    with open("/proc/sys/vm/max_map_count", encoding="ascii") as f:
      return int(f.read().strip())
  except (OSError, ValueError):
    return None


def map_count():
  """Number of memory mappings of this process (Linux), or None where /proc is not there."""
  try:
    with open("/proc/self/maps", "rb") as f:
      return sum(1 for _ in f)
  except OSError:
    return None


_LIMIT = _map_limit()


@pytest.fixture(autouse=True)
def _bound_memory_maps():
  yield
  if _LIMIT is None:
    return
  n = map_count()
  if n is not None and n > MAP_FRACTION * _LIMIT:
    jax.clear_caches()
    gc.collect()


def pytest_collection_modifyitems(config, items):
  """Under ``--dist loadgroup`` (pyproject's default), tests go to the xdist workers one by one, except that
  the tests of a module that use one of its module-scoped fixtures share a group (one worker), so that
  fixture is built once. Without the fixture information (another pytest), every test is distributed."""
  for item in items:
    defs = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
    if any(d and d[-1].scope == "module" for d in defs.values()) and not item.get_closest_marker("xdist_group"):
      item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
