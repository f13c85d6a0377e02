"""The README's code blocks work as written.

Every ``python`` block runs, as a user would paste it, in a fresh interpreter from the repository root. Every
command line of the ``bash`` blocks that calls ``msmem`` or an ``experiments/`` script names a command that
exists and only options that its ``--help`` lists (running them all would take hours: `msmem run --preset paper`
is a GPU job). The README sends users only to files inside the repository.
"""

import os
import re
import shlex
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(ROOT, "README.md")


def _blocks(lang: str) -> list[str]:
  text = open(README, encoding="utf-8").read()
  return re.findall(rf"^```{lang}\n(.*?)^```", text, flags=re.S | re.M)


def _env() -> dict:
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  env.pop("PYTHONSTARTUP", None)
  return env


PYTHON = _blocks("python")


def test_the_readme_has_its_code_blocks():
  assert len(PYTHON) >= 2 and len(_blocks("bash")) >= 4


@pytest.mark.parametrize("index", [pytest.param(i, marks=[pytest.mark.slow] if "run_episode" in b else [])
                                   for i, b in enumerate(PYTHON)])
def test_python_block_runs(index, tmp_path):
  code = PYTHON[index]
  proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_env(), capture_output=True, text=True,
                        timeout=1800, check=False)
  assert proc.returncode == 0, f"README python block {index} failed:\n{code}\n--- stderr:\n{proc.stderr[-4000:]}"


def _command_lines() -> list[list[str]]:
  """The ``msmem …`` / ``python experiments/….py …`` lines of the bash blocks, as argv lists (chained ``&&`` parts
  split, comments and leading ``VAR=value`` assignments dropped)."""
  out = []
  for block in _blocks("bash"):
    for line in block.splitlines():
      line = line.split(" #")[0].strip()
      if not line or line.startswith("#"):
        continue
      for part in line.split("&&"):
        argv = shlex.split(part)
        while argv and re.fullmatch(r"[A-Z_]+=\S*", argv[0]):
          argv = argv[1:]
        if argv and (argv[0] == "msmem" or (argv[0] == "python" and len(argv) > 1
                                             and argv[1].startswith("experiments/"))):
          out.append(argv)
  return out


def _split(argv: list[str]) -> tuple[list[str], list[str]]:
  """``(command, options)``: the words before the first option and the ``--options`` used."""
  words = []
  for a in argv:
    if a.startswith("-"):
      break
    words.append(a)
  return words, [a.split("=")[0] for a in argv if a.startswith("--")]


COMMANDS = _command_lines()


def test_bash_blocks_name_commands():
  names = {" ".join(_split(a)[0][:3]) for a in COMMANDS}
  assert "msmem run" in names and any(n.startswith("msmem generate") for n in names), names


@pytest.mark.parametrize("argv", COMMANDS, ids=[" ".join(a)[:60] for a in COMMANDS])
def test_bash_command_options_exist(argv):
  words, options = _split(argv)
  if words[0] == "msmem":
    cmd = [sys.executable, "-m", "msmem_jax.cli"] + words[1:] + ["--help"]
  else:
    assert os.path.exists(os.path.join(ROOT, words[1])), f"{words[1]} is not in the repository"
    cmd = [sys.executable] + words[1:2] + ["--help"]
  proc = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600, check=False)
  assert proc.returncode == 0, f"{' '.join(words)} --help failed:\n{proc.stderr[-3000:]}"
  listed = set(re.findall(r"--[a-z][a-z0-9-]*", proc.stdout))
  missing = [o for o in options if o not in listed]
  assert not missing, f"{' '.join(argv)}: options {missing} are not in its --help"


def test_readme_points_only_to_files_in_the_repository():
  text = open(README, encoding="utf-8").read()
  paths = set(re.findall(r"`((?:docs|experiments|msmem_jax|tests|assets)/[\w./-]+\.(?:md|py|json|png))`", text))
  paths |= set(re.findall(r"`([A-Z]+\.md)`", text))
  assert "BENCHMARKS.md" in paths and "RESULTS.md" in paths
  missing = sorted(p for p in paths if not os.path.exists(os.path.join(ROOT, p)))
  assert not missing, f"README refers to files the repository does not have: {missing}"
  assert "DESIGN.md" not in text and "../shared" not in text
