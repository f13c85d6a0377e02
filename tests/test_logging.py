"""Logging: the library logs to ``logging.getLogger(__name__)`` below the ``msmem_jax`` logger, which has only a
NullHandler; ``msmem --log-level LEVEL`` (before or after the command) shows the library's records of that level
on stderr in `cli.LOG_FORMAT`, other libraries' only from WARNING; the default (warning) shows no INFO line.

The command-line checks run ``msmem`` in a fresh interpreter whose `run` command is stubbed to a piece of the
library that logs at INFO without any heavy work: the shard writer, on a one-shard toy dataset."""

import logging
import os
import re
import subprocess
import sys

import numpy as np

import cli_probe  # tests/: the subprocess environment and the repository root

#: ``msmem ARGV`` with `cli.run_episodes` replaced by: write a one-shard dataset into OUT (an INFO record of
#: msmem_jax.data.shards), one INFO and one WARNING record of a third-party logger, one DEBUG record of
#: msmem_jax.eval.figures. Prints ``EXIT <status>`` last.
SCRIPT = """
import logging, sys
import numpy as np
from msmem_jax import cli
from msmem_jax.data import shards

def run_episodes(*args, **kwargs):
  shards.write_shards(OUT, shards.ShardJob("toy", 1, 0), lambda i: dict(x=np.zeros(3)), progress=False)
  logging.getLogger("thirdparty").info("thirdparty info")
  logging.getLogger("thirdparty").warning("thirdparty warning")
  logging.getLogger("msmem_jax.eval.figures").debug("figures debug")
  return {}

cli.run_episodes = run_episodes
try:
  code = cli.main(sys.argv[1:])
except SystemExit as e:
  code = e.code
print("EXIT", code)
"""
RUN = ["run", "--preset", "tiny", "--out", "", "--cache", ""]
#: An INFO line of the shard writer in `cli.LOG_FORMAT`: time, level, logger, message.
SHARD_LINE = re.compile(r"^\d\d:\d\d:\d\d INFO msmem_jax\.data\.shards: .*wrote shard-00000\.npz \(3 examples",
                        re.MULTILINE)


def _msmem(tmp_path, argv) -> tuple[int, str]:
  """``(exit status, stderr)`` of ``msmem argv`` under `SCRIPT`, writing its toy dataset to a fresh folder."""
  out = tmp_path / f"data{len(list(tmp_path.iterdir()))}"
  script = f"OUT = {str(out)!r}\n" + SCRIPT
  proc = subprocess.run([sys.executable, "-c", script] + list(argv), cwd=cli_probe.ROOT, env=cli_probe.env(),
                        capture_output=True, text=True, check=False)
  last = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
  assert last.startswith("EXIT "), proc.stdout + proc.stderr
  assert (out / "shard-00000.npz").is_file()  # the stub ran: the library did its work either way
  return int(last.split()[1]), proc.stderr


def test_log_level_info_shows_the_librarys_info_lines_and_the_default_does_not(tmp_path):
  code, err = _msmem(tmp_path, RUN)
  assert code == 0
  assert "INFO" not in err and "wrote shard" not in err  # default: warning
  assert "WARNING thirdparty: thirdparty warning" in err  # warnings of any library still show
  code, err = _msmem(tmp_path, ["--log-level", "info"] + RUN)
  assert code == 0
  assert SHARD_LINE.search(err), err
  assert re.search(r"^\d\d:\d\d:\d\d INFO msmem_jax\.data\.shards: .*1 shard\(s\) of toy to write, 0 already done",
                   err, re.MULTILINE), err
  assert "thirdparty info" not in err and "figures debug" not in err  # others' INFO, and DEBUG, stay hidden
  assert "WARNING thirdparty: thirdparty warning" in err


def test_log_level_may_follow_the_command_and_debug_shows_debug(tmp_path):
  code, err = _msmem(tmp_path, RUN + ["--log-level=debug"])
  assert code == 0
  assert SHARD_LINE.search(err) and "DEBUG msmem_jax.eval.figures: figures debug" in err, err
  assert "thirdparty info" not in err
  code, err = _msmem(tmp_path, ["--log-level", "error"] + RUN)
  assert code == 0 and "wrote shard" not in err and "thirdparty warning" not in err


def test_a_bad_log_level_is_a_usage_error():
  proc, last = cli_probe.probe(["--log-level", "verbose", "run"])
  assert last == "PROBE 2 []", proc.stderr  # refused, before anything heavy loaded
  assert "argument --log-level: invalid choice: 'verbose'" in proc.stderr


def test_help_names_the_log_level_option():
  proc, last = cli_probe.probe(["--help"])
  assert last == "PROBE 0 []" and "--log-level {debug,info,warning,error}" in proc.stdout


def test_the_library_adds_no_handler_but_the_packages_null_handler():
  """In a fresh interpreter, after importing the modules that log: only ``msmem_jax`` has a handler, one
  NullHandler; the root logger has none (the library configures nothing)."""
  script = ("import logging, msmem_jax.cli, msmem_jax.configs, msmem_jax.data.shards, msmem_jax.eval.episodes, "
            "msmem_jax.train.loop, msmem_jax.train.checkpoint\n"
            "names = sorted(n for n in logging.root.manager.loggerDict if n.split('.')[0] == 'msmem_jax')\n"
            "print(repr([(n, [type(h).__name__ for h in logging.getLogger(n).handlers]) for n in names]))\n"
            "print(repr([type(h).__name__ for h in logging.root.handlers]))\n")
  proc = subprocess.run([sys.executable, "-c", script], cwd=cli_probe.ROOT, env=cli_probe.env(), capture_output=True,
                        text=True, check=False)
  assert proc.returncode == 0, proc.stderr
  import ast  # pylint: disable=import-outside-toplevel

  lines = proc.stdout.strip().splitlines()
  loggers, root = dict(ast.literal_eval(lines[-2])), ast.literal_eval(lines[-1])
  assert loggers.pop("msmem_jax") == ["NullHandler"]
  for module in ("msmem_jax.configs", "msmem_jax.data.shards", "msmem_jax.eval.episodes", "msmem_jax.train.loop",
                 "msmem_jax.train.checkpoint"):
    assert module in loggers  # the module logs to logging.getLogger(__name__)
  assert all(handlers == [] for handlers in loggers.values()), loggers
  assert root == []


def test_the_shard_writer_and_the_checkpoint_log_at_info(tmp_path, caplog):
  from msmem_jax.data import shards  # pylint: disable=import-outside-toplevel
  from msmem_jax.train import checkpoint as ckpt  # pylint: disable=import-outside-toplevel

  caplog.set_level(logging.INFO, logger="msmem_jax")
  shards.write_shards(str(tmp_path / "d"), shards.ShardJob("toy", 2, 0), lambda i: dict(x=np.zeros((i + 1, 3))),
                      progress=False)
  path = ckpt.save(str(tmp_path / "c"), 7, {"w": np.zeros(2, np.float32)}, {"model": "toy"})
  records = [(r.name, r.levelno, r.getMessage()) for r in caplog.records if r.name.startswith("msmem_jax")]
  wrote = [m for n, lv, m in records if n == "msmem_jax.data.shards" and "wrote" in m]
  assert len(wrote) == 2 and "shard-00001.npz (2 examples" in wrote[1]
  saved = [m for n, lv, m in records if n == "msmem_jax.train.checkpoint" and lv == logging.INFO]
  assert saved and saved[0].startswith(f"saved checkpoint {path} (1 array(s)")
  assert os.path.isdir(path)
