"""How an msmem command ends on an error the user can act on: one line on stderr, a non-zero exit, no traceback.

Every command (msmem_jax.cli and the data jobs msmem_jax.data.generate_cli and msmem_jax.data.map_cli) runs its
body through `guarded`, which turns

* `UsageError` and ValueError (an input the command or the library refuses: a bad option value, a dataset or
  run that does not match) into ``<command>: error: <message>`` and exit status 2, the status of argparse's own
  usage errors;
* OSError (a path that cannot be read or written, a full disk) into the same line and exit status 1 (the data
  jobs report another process holding the dataset's lock the same way);
* KeyboardInterrupt into ``<command>: interrupted`` and exit status 130.

Anything else (a TypeError, a KeyError, a JAX runtime error ...) is a bug, not the user's input: it propagates
with its traceback. With the environment variable MSMEM_DEBUG set to anything but "" or "0" nothing is turned
into a message: every error re-raises with its traceback (use it when a one-line message looks like a bug).

Standard library only: the commands use it before anything heavy is imported.
"""

from __future__ import annotations

import os
import sys
import tempfile
from typing import Callable

DEBUG_ENV = "MSMEM_DEBUG"
#: The --help epilog line of every command that documents the exit statuses and `DEBUG_ENV`.
HELP_EPILOG = ("errors: one line on stderr; exit status 2 for unusable input, 1 for other failures (an OSError, a\n"
               f"busy dataset); set {DEBUG_ENV}=1 to see the traceback instead.")


class UsageError(Exception):
  """A command's input cannot be used (the message says why); the command prints it and exits with status 2."""


def debug() -> bool:
  """Whether `DEBUG_ENV` asks for tracebacks instead of one-line messages."""
  return os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")


def message(error: BaseException) -> str:
  """``error`` as one line: an OSError as ``<reason>: <path>``, anything else by its text (whitespace joined)."""
  if isinstance(error, OSError) and error.strerror:
    text = error.strerror
    if error.filename is not None:
      text += f": {error.filename}"
    if error.filename2 is not None:
      text += f" -> {error.filename2}"
  else:
    text = str(error)
  return " ".join(text.split()) or type(error).__name__


def fail(command: str, text, status: int = 2) -> int:
  """Print ``<command>: error: <text>`` on stderr as one line (``text``: a string or an exception); returns
  ``status``."""
  line = message(text) if isinstance(text, BaseException) else " ".join(str(text).split())
  print(f"{command}: error: {line}", file=sys.stderr)
  return status


def guarded(command: str, body: Callable[..., int], *args, **kwargs) -> int:
  """``body(*args, **kwargs)``, an exit status, with the user's errors turned into one line each (module doc).

  Args:
    command: the line's prefix, e.g. ``msmem generate grasps``.
    body: the command; returns its exit status (argparse's SystemExit passes through).
  """
  try:
    return body(*args, **kwargs)
  except KeyboardInterrupt:
    if debug():
      raise
    print(f"{command}: interrupted", file=sys.stderr)
    return 130
  except (UsageError, ValueError) as e:
    if debug():
      raise
    return fail(command, e, 2)
  except OSError as e:
    if debug():
      raise
    return fail(command, e, 1)


def _reason(error: OSError) -> str:
  return (error.strerror or message(error)).lower()


def writable_dir(path: str, option: str) -> str:
  """Create the folder ``path`` (the value of the option ``option``) if needed and check that a file can be
  written in it (a temporary file, gone at once). Cheap: call it before the long work. Returns ``path``.

  Raises:
    UsageError: the folder cannot be created, is a file, or refuses a new file; the message names ``option``.
  """
  if os.path.exists(path) and not os.path.isdir(path):
    raise UsageError(f"{option} {path}: this is a file, not a folder")
  try:
    os.makedirs(path, exist_ok=True)
  except OSError as e:
    raise UsageError(f"{option} {path}: cannot create the folder ({_reason(e)})") from None
  try:
    with tempfile.TemporaryFile(dir=path, prefix=".msmem-probe-"):
      pass
  except OSError as e:
    raise UsageError(f"{option} {path}: cannot write in the folder ({_reason(e)})") from None
  return path


def writable_file(path: str, option: str) -> str:
  """Check that the file ``path`` (the value of ``option``) can be written: its folder (created if needed) takes
  a new file, and ``path`` is not a folder nor a read-only file. Returns ``path``.

  Raises:
    UsageError: as `writable_dir`, or ``path`` is a folder or a file without write permission.
  """
  if os.path.isdir(path):
    raise UsageError(f"{option} {path}: this is a folder; give a file name")
  try:
    writable_dir(os.path.dirname(os.path.abspath(path)), "its folder")
  except UsageError as e:
    raise UsageError(f"{option} {path}: {e}") from None
  if os.path.exists(path) and not os.access(path, os.W_OK):
    raise UsageError(f"{option} {path}: the file is not writable (permission denied)")
  return path


def dataset_exists(out: str, found) -> str:
  """The data jobs' refusal of a ``--out`` that already holds a dataset (``found``: its manifest file names)."""
  return (f"--out {out} already holds a dataset ({found[0]}); pass --resume to continue it, or choose another "
          f"--out (or delete {out} to start over)")


def dataset_busy(out: str) -> str:
  """The data jobs' message when another process holds the writer lock of ``--out``."""
  return f"another process is writing {out} (its lock is held); wait for it to end, or choose another --out"
