"""Test configuration: CPU only, a persistent compilation cache, strict numerics."""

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


def pytest_collection_modifyitems(config, items):
  """Under ``--dist loadgroup`` (pyproject's default), tests go to the xdist workers one by one, except that
  the tests of a module that use one of its module-scoped fixtures share a group (one worker), so that
  fixture is built once. Without the fixture information (another pytest), every test is distributed."""
  import pytest  # pylint: disable=import-outside-toplevel

  for item in items:
    defs = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
    if any(d and d[-1].scope == "module" for d in defs.values()) and not item.get_closest_marker("xdist_group"):
      item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
