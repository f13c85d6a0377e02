"""Run the msmem command line in a fresh interpreter and report which heavy modules it imported.

`probe(argv)` calls ``msmem_jax.cli.main(argv)`` as the entry point does and returns the finished process and its
last stdout line, ``PROBE <exit code> [<heavy modules in sys.modules>]``: ``PROBE 0 []`` is a help text (or a
successful command) that loaded none of `HEAVY`; ``PROBE 2 []`` a refusal made before anything heavy loaded.
"""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HEAVY = ("jax", "jaxlib", "mujoco", "mujoco.mjx", "flax", "optax", "orbax", "trimesh", "scipy", "matplotlib")
SCRIPT = f"""
import sys
from msmem_jax import cli
try:
  code = cli.main(sys.argv[1:])
except SystemExit as e:
  code = e.code
print('PROBE', code, sorted(m for m in {HEAVY!r} if m in sys.modules))
"""


def env() -> dict:
  """The subprocess environment: CPU JAX, no interactive start-up file."""
  out = dict(os.environ, JAX_PLATFORMS="cpu")
  out.pop("PYTHONSTARTUP", None)
  return out


def probe(argv) -> tuple[subprocess.CompletedProcess, str]:
  """``(finished process, its last stdout line)`` of ``msmem argv`` run through `SCRIPT`."""
  proc = subprocess.run([sys.executable, "-c", SCRIPT] + list(argv), cwd=ROOT, env=env(), capture_output=True,
                        text=True, check=False)
  lines = proc.stdout.strip().splitlines()
  return proc, lines[-1] if lines else ""
