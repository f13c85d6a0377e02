"""The command line's help: ``msmem --help`` (and its subcommands' help) parses arguments before anything heavy
is imported, so it never loads JAX or MuJoCo; and the lazy package namespace (``msmem_jax.GridSpec`` etc.)."""

import os
import subprocess
import sys

import pytest

import cli_probe  # tests/: msmem in a fresh interpreter, with the heavy modules it loaded

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HEAVY = cli_probe.HEAVY


def _env():
  return cli_probe.env()


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["generate", "--help"],
                                  ["generate", "grasps", "--help"]], ids=" ".join)
def test_help_imports_neither_jax_nor_mujoco(argv):
  proc, last = cli_probe.probe(argv)
  assert proc.returncode == 0, proc.stderr
  assert proc.stdout.startswith("usage: msmem"), proc.stdout
  if argv[:-1] in (["run"], ["generate", "grasps"]):  # the commands with options show their defaults
    assert "(default: " in proc.stdout
  assert "``" not in proc.stdout and ":func:" not in proc.stdout  # plain text, no reST markup
  assert last == "PROBE 0 []"


def test_installed_entry_point_help_imports_no_jax():
  """The ``msmem`` console script itself, under ``-X importtime`` (every imported module is listed on stderr)."""
  script = os.path.join(os.path.dirname(sys.executable), "msmem")
  if not os.path.isfile(script):
    pytest.skip(f"no msmem console script next to {sys.executable} (package not installed with pip)")
  proc = subprocess.run([sys.executable, "-X", "importtime", script, "--help"], cwd=ROOT, env=_env(),
                        capture_output=True, text=True, check=False)
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert proc.stdout.startswith("usage: msmem") and "generate" in proc.stdout
  imported = {line.rsplit("|", 1)[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}
  assert "msmem_jax.cli" in imported  # the listing is complete enough to contain the entry point's module
  assert not imported & set(HEAVY), sorted(imported & set(HEAVY))


def test_lazy_package_namespace():
  import msmem_jax as mm  # pylint: disable=import-outside-toplevel
  from msmem_jax import belief, geometry, info_gain  # pylint: disable=import-outside-toplevel

  assert mm.GridSpec is geometry.GridSpec and mm.vpp is info_gain.vpp and mm.Belief is belief.Belief
  assert mm.info_gain is info_gain and mm.all_view_gains is info_gain.all_view_gains
  for name in mm.__all__:
    assert getattr(mm, name) is not None, name
  assert set(mm.__all__) <= set(dir(mm))
  with pytest.raises(AttributeError, match="no_such_name"):
    mm.no_such_name  # pylint: disable=pointless-statement
