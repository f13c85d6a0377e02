"""What the benchmark scripts share: the device's name and a timer that also reports the first (compiling) call.

Simulator-free, so scripts that run where MuJoCo is not installed (the GPU image) can import it.
"""

from __future__ import annotations

import os
import platform
import statistics
import time

import jax


def device_name() -> str:
  """``cpu (<processor>, <cores> cores)`` or ``<platform> (<device kind>)`` of the first JAX device."""
  d = jax.devices()[0]
  if d.platform == "cpu":
    return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"
  return f"{d.platform} ({getattr(d, 'device_kind', d.platform)})"


def timed(fn, repeats: int):
  """``(median seconds of `repeats` calls of fn(), seconds of the first call, compilation included)``."""
  t = time.perf_counter()
  jax.block_until_ready(fn())
  first = time.perf_counter() - t
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    jax.block_until_ready(fn())
    times.append(time.perf_counter() - t)
  return statistics.median(times), first
