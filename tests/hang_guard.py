"""Subprocesses in tests wait for an event (the child exits, or reports that it reached a point), never for a
duration, so no outcome depends on how fast the machine is.

`HANG_GUARD_S` only turns a hung child into a loud failure instead of a CI job that hangs until its limit:
it is far above any healthy run (the whole suite takes minutes), and reaching it fails the test with a message
that says so. Override with ``MSMEM_TEST_HANG_GUARD_S``.
"""

import os
import select
import subprocess
from typing import Sequence

import pytest

HANG_GUARD_S = float(os.environ.get("MSMEM_TEST_HANG_GUARD_S", "1800"))


def _hung(what: str) -> None:
  pytest.fail(f"hang guard: {what} still running after {HANG_GUARD_S:.0f} s; a healthy run takes minutes, so the "
              f"child is stuck (this is not a speed check; MSMEM_TEST_HANG_GUARD_S sets the guard)")


def run(cmd: Sequence[str], **kwargs) -> subprocess.CompletedProcess:
  """`subprocess.run` until the child exits (hang guard only)."""
  try:
    return subprocess.run(cmd, timeout=HANG_GUARD_S, **kwargs)  # pylint: disable=subprocess-run-check
  except subprocess.TimeoutExpired:
    _hung(f"{' '.join(map(str, cmd))[:200]!r}")
    raise  # unreachable: pytest.fail raises


def communicate_all(procs: Sequence[subprocess.Popen]) -> list[tuple[str, str]]:
  """``communicate()`` with every process (hang guard only); kills them all if one is stuck."""
  outs = []
  try:
    for p in procs:
      try:
        outs.append(p.communicate(timeout=HANG_GUARD_S))
      except subprocess.TimeoutExpired:
        _hung(f"process {p.args!r}"[:200])
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
        p.wait()
  return outs


def wait_for_line(proc: subprocess.Popen, expected: str) -> bool:
  """Read the child's stdout pipe until the line ``expected`` arrives (True) or the child closes it (False).

  Reads the raw descriptor (no Python-side buffer for `select` to miss); the rest of the pipe stays unread.
  """
  fd, pending = proc.stdout.fileno(), b""
  while True:
    ready, _, _ = select.select([fd], [], [], HANG_GUARD_S)
    if not ready:
      _hung(f"process {proc.args!r}"[:200] + f" (waiting for the line {expected!r})")
    chunk = os.read(fd, 1 << 16)
    if not chunk:
      return False
    *lines, pending = (pending + chunk).split(b"\n")
    if any(line.decode(errors="replace").rstrip("\r") == expected for line in lines):
      return True
