r"""Training checkpoints: any pytree of arrays (an `nnx.State`, an optax state, keys, counters) saved with orbax,
with the model's ``config.json`` beside it and a checksummed manifest over every file.

Layout of a checkpoint folder (one per saved step)::

  <dir>/step_00001000/config.json     the JSON config that rebuilds the model (`load_config`)
  <dir>/step_00001000/state/          the arrays (orbax `PyTreeCheckpointHandler`: OCDBT + tensorstore)
  <dir>/step_00001000/manifest.json   written last: step, caller metadata, every leaf's tree path, shape and
                                      dtype, and every file's byte size and sha256

Guarantees:

* **atomic** — a checkpoint is written in ``<dir>/.tmp-<pid>-step_XXXXXXXX/`` (files fsync'd) and renamed to
  ``step_XXXXXXXX`` as the last act (then the folder is fsync'd). A crash at any point leaves either no
  ``step_`` folder for that step or a complete one; `latest` and `steps` only see complete ones. Temporary
  folders of dead processes are removed by the next `save`. Pruning (``keep``) renames a folder to a
  temporary name before deleting it, so a half-deleted checkpoint is never picked either.
* **bit-exact** — leaves are stored as their raw bytes (any dtype, bfloat16 and typed PRNG keys included) and
  restored into the caller's tree structure.
* **checked restore** — `restore` verifies every file against the manifest (a missing, truncated or garbled
  file raises `ValueError` naming it), the config against the expected one (naming ``config.json`` and the
  differing keys), and the target's tree paths, shapes and dtypes against the stored ones (naming the leaf).

Single process: every array must be addressable by this process (no multi-host sharded save).

Example::

  path = save("runs/a/checkpoints", 100, {"params": params, "opt_state": opt_state}, config=model_config, keep=3)
  path = latest("runs/a/checkpoints")          # "runs/a/checkpoints/step_00000100" (or None)
  model_config = load_config(path)             # rebuild the model, then its abstract state as the target
  restored = restore(path, {"params": params_like, "opt_state": opt_like}, config=model_config)
  params = restore(path, {"params": params_like}, partial=True).state["params"]   # only some subtrees
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import importlib.metadata
import json
import logging
import os
import re
import shutil
from typing import Any, Mapping

import jax
import numpy as np

__all__ = [
    "CONFIG_NAME", "MANIFEST_NAME", "Restored", "STATE_NAME", "checkpoint_path", "latest", "load_config",
    "read_manifest", "restore", "save", "steps", "step_dirname", "verify"
]

logger = logging.getLogger(__name__)

CONFIG_NAME = "config.json"
MANIFEST_NAME = "manifest.json"
STATE_NAME = "state"
FORMAT = "msmem_jax.train.checkpoint"
FORMAT_VERSION = 1
_STEP_RE = re.compile(r"^step_(\d{8,})$")
_TMP_PREFIX = ".tmp-"
_TMP_RE = re.compile(r"^\.tmp-(\d+)-")
_CHUNK = 1 << 20


# ------------------------------------------------------------------------------------------------------ names
def step_dirname(step: int) -> str:
  """``step_00001000``: the folder name of step ``step`` (8 digits, more if needed)."""
  step = int(step)
  if step < 0:
    raise ValueError(f"step must be >= 0, got {step}")
  return f"step_{step:08d}"


def checkpoint_path(directory: str | os.PathLike, step: int) -> str:
  """The folder of step ``step``'s checkpoint under ``directory`` (it may not exist)."""
  return os.path.join(os.fspath(directory), step_dirname(step))


def steps(directory: str | os.PathLike) -> list[int]:
  """The steps of the complete checkpoints under ``directory``, ascending (``[]`` if it does not exist).

  A folder counts when it is named ``step_XXXXXXXX`` and holds a manifest; temporary folders never count.
  """
  directory = os.fspath(directory)
  if not os.path.isdir(directory):
    return []
  out = []
  for name in os.listdir(directory):
    m = _STEP_RE.match(name)
    if m and os.path.isfile(os.path.join(directory, name, MANIFEST_NAME)):
      out.append(int(m.group(1)))
  return sorted(out)


def latest(directory: str | os.PathLike) -> str | None:
  """The folder of the newest complete checkpoint under ``directory``, or None when there is none."""
  found = steps(directory)
  return checkpoint_path(directory, found[-1]) if found else None


# ----------------------------------------------------------------------------------------------- tree helpers
def _is_key(x) -> bool:
  dtype = getattr(x, "dtype", None)
  return dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)


def _leaf_spec(x) -> tuple[tuple[int, ...], Any]:
  """(shape, dtype) of a leaf: an array, a `jax.ShapeDtypeStruct` or a Python / numpy scalar."""
  if hasattr(x, "shape") and hasattr(x, "dtype"):
    return tuple(int(d) for d in x.shape), x.dtype
  a = np.asarray(x)
  return a.shape, a.dtype


def _flatten(tree) -> tuple[list[str], list[Any], Any]:
  """Leaf tree paths (``jax.tree_util.keystr``), leaves and treedef."""
  with_path, treedef = jax.tree_util.tree_flatten_with_path(tree)
  return [jax.tree_util.keystr(p) for p, _ in with_path], [v for _, v in with_path], treedef


def _normalized(obj, what: str = "config", allow_nan: bool = False) -> Any:
  """``obj`` as JSON would give it back (tuples → lists, keys → strings); ValueError if not JSON-able."""
  try:
    return json.loads(json.dumps(obj, allow_nan=allow_nan, sort_keys=True))
  except (TypeError, ValueError) as e:
    finite = "finite " if not allow_nan else ""
    raise ValueError(f"{what} must be JSON-serialisable (dicts, lists, strings, {finite}numbers, bools, None): "
                     f"{e}") from None


def _config_diff(stored, expected) -> str:
  if isinstance(stored, dict) and isinstance(expected, dict):
    keys = sorted(set(stored) | set(expected))
    diffs = [
        f"{k}: checkpoint {stored.get(k, '<missing>')!r} vs expected {expected.get(k, '<missing>')!r}" for k in keys
        if stored.get(k, object()) != expected.get(k, object())
    ]
    return "; ".join(diffs[:8]) + ("; ..." if len(diffs) > 8 else "")
  return f"checkpoint {stored!r} vs expected {expected!r}"


# ------------------------------------------------------------------------------------------------- file helpers
def _fsync_file(path: str) -> None:
  fd = os.open(path, os.O_RDONLY)
  try:
    os.fsync(fd)
  finally:
    os.close(fd)


def _fsync_dir(path: str) -> None:
  try:
    _fsync_file(path)
  except OSError:  # some file systems do not fsync folders
    pass


def _sha256(path: str) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    while chunk := f.read(_CHUNK):
      h.update(chunk)
  return h.hexdigest()


def _write_json(path: str, obj, allow_nan: bool = False) -> None:
  with open(path, "w", encoding="utf-8") as f:
    json.dump(obj, f, indent=2, sort_keys=True, allow_nan=allow_nan)
    f.write("\n")
    f.flush()
    os.fsync(f.fileno())


def _pid_alive(pid: int) -> bool:
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:
    return True
  return True


def _remove_stale_tmp(directory: str) -> None:
  """Remove temporary folders left by processes that are no longer running."""
  for name in os.listdir(directory):
    m = _TMP_RE.match(name)
    if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
      shutil.rmtree(os.path.join(directory, name), ignore_errors=True)


def _discard(directory: str, name: str) -> None:
  """Rename ``name`` to a temporary name first, so a half-deleted folder is never taken for a checkpoint."""
  trash = os.path.join(directory, f"{_TMP_PREFIX}{os.getpid()}-deleting-{name}")
  shutil.rmtree(trash, ignore_errors=True)
  os.replace(os.path.join(directory, name), trash)
  shutil.rmtree(trash, ignore_errors=True)


def _orbax():
  import orbax.checkpoint as ocp  # pylint: disable=import-outside-toplevel
  return ocp


# ------------------------------------------------------------------------------------------------------- save
def save(directory: str | os.PathLike, step: int, state, config: Mapping[str, Any], *,
         metadata: Mapping[str, Any] | None = None, keep: int | None = None) -> str:
  """Save ``state`` as the checkpoint of ``step`` under ``directory``, atomically; return its folder.

  Args:
    directory: the run's checkpoint folder (created if missing).
    step: the step number (the folder is ``step_XXXXXXXX``; an existing checkpoint of that step is replaced).
    state: any pytree of arrays: `nnx.State`, optax states, typed PRNG keys; Python scalars are saved as numpy
      (int64 / float64) arrays.
    config: a JSON-serialisable mapping that rebuilds the model; written as ``config.json``.
    metadata: JSON-serialisable extras (data position, schedule bookkeeping; NaN allowed), stored in the manifest.
    keep: keep only the newest ``keep`` checkpoints (None: keep all).

  Returns:
    The checkpoint folder.

  Raises:
    ValueError: a bad ``step`` / ``keep``, a ``config`` or ``metadata`` JSON cannot hold, or a state without
      arrays.
  """
  directory = os.fspath(directory)
  name = step_dirname(step)
  if keep is not None and int(keep) < 1:
    raise ValueError(f"keep must be >= 1 or None, got {keep}")
  if not isinstance(config, Mapping):
    raise ValueError(f"config must be a mapping (the model's JSON config), got {type(config).__name__}")
  config = _normalized(dict(config))
  metadata = _normalized(dict(metadata or {}), "metadata", allow_nan=True)
  paths, leaves, _ = _flatten(state)
  if not leaves:
    raise ValueError("state has no arrays to save")
  leaf_entries, arrays = [], {}
  for i, (p, x) in enumerate(zip(paths, leaves)):
    shape, dtype = _leaf_spec(x)
    entry = {"path": p, "name": f"leaf_{i:06d}", "shape": list(shape), "dtype": str(dtype)}
    if _is_key(x):
      entry["key_impl"] = str(jax.random.key_impl(x))
      x = jax.random.key_data(x)
    arrays[entry["name"]] = np.asarray(jax.device_get(x))
    leaf_entries.append(entry)

  os.makedirs(directory, exist_ok=True)
  _remove_stale_tmp(directory)
  tmp = os.path.join(directory, f"{_TMP_PREFIX}{os.getpid()}-{name}")
  shutil.rmtree(tmp, ignore_errors=True)
  os.makedirs(tmp)
  try:
    ocp = _orbax()
    with ocp.Checkpointer(ocp.PyTreeCheckpointHandler()) as ckptr:
      ckptr.save(os.path.abspath(os.path.join(tmp, STATE_NAME)), args=ocp.args.PyTreeSave(arrays))
    _write_json(os.path.join(tmp, CONFIG_NAME), config)
    files = []
    for root, _, names in os.walk(tmp):
      for n in sorted(names):
        full = os.path.join(root, n)
        _fsync_file(full)
        files.append({"file": os.path.relpath(full, tmp), "bytes": os.path.getsize(full), "sha256": _sha256(full)})
    files.sort(key=lambda e: e["file"])
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "step": int(step), "metadata": metadata,
        "leaves": leaf_entries, "files": files,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), "versions": _versions()
    }
    _write_json(os.path.join(tmp, MANIFEST_NAME), manifest, allow_nan=True)
    for root, dirs, _ in os.walk(tmp):
      for d in dirs:
        _fsync_dir(os.path.join(root, d))
    _fsync_dir(tmp)
    final = os.path.join(directory, name)
    if os.path.exists(final):
      _discard(directory, name)
    os.replace(tmp, final)
    _fsync_dir(directory)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  logger.info("saved checkpoint %s (%d array(s), %.2f MB)", final, len(leaf_entries),
              sum(e["bytes"] for e in files) / 1e6)
  if keep is not None:
    for old in steps(directory)[:-int(keep)]:
      _discard(directory, step_dirname(old))
      logger.debug("removed checkpoint step %d of %s (keep=%d)", old, directory, int(keep))
    _fsync_dir(directory)
  return final


def _versions() -> dict[str, str]:
  out = {}
  for dist in ("jax", "flax", "optax", "orbax-checkpoint"):
    try:
      out[dist] = importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
      out[dist] = "unknown"
  return out


# ---------------------------------------------------------------------------------------------------- restore
@dataclasses.dataclass(frozen=True)
class Restored:
  """What `restore` gives back.

  Attributes:
    path: the checkpoint folder.
    step: the saved step.
    state: the restored pytree, in the target's structure (jax arrays).
    config: the stored ``config.json``.
    metadata: the metadata given to `save`.
  """

  path: str
  step: int
  state: Any
  config: dict
  metadata: dict


def read_manifest(path: str | os.PathLike) -> dict:
  """The manifest of the checkpoint folder ``path``.

  Raises:
    ValueError: ``path`` is not a checkpoint folder, or its manifest is missing or unreadable (the message names
      the folder or the file).
  """
  path = os.fspath(path)
  if not os.path.isdir(path):
    raise ValueError(f"{path}: no such checkpoint folder")
  mpath = os.path.join(path, MANIFEST_NAME)
  if not os.path.isfile(mpath):
    raise ValueError(f"{path}: no {MANIFEST_NAME}, not a complete checkpoint")
  try:
    with open(mpath, encoding="utf-8") as f:
      manifest = json.load(f)
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ValueError(f"{mpath}: unreadable checkpoint manifest ({e})") from None
  if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
    raise ValueError(f"{mpath}: not a {FORMAT} manifest")
  if manifest.get("format_version") != FORMAT_VERSION:
    raise ValueError(f"{mpath}: format version {manifest.get('format_version')!r}, this code reads "
                     f"{FORMAT_VERSION}")
  for key in ("step", "leaves", "files", "metadata"):
    if key not in manifest:
      raise ValueError(f"{mpath}: the manifest has no {key!r} entry")
  return manifest


def verify(path: str | os.PathLike) -> dict:
  """Check every file of the checkpoint folder ``path`` against its manifest (size and sha256); return it.

  Raises:
    ValueError: a missing, truncated, extended or garbled file (the message names it), or a bad manifest.
  """
  path = os.fspath(path)
  manifest = read_manifest(path)
  for entry in manifest["files"]:
    full = os.path.join(path, entry["file"])
    if not os.path.isfile(full):
      raise ValueError(f"{full}: missing from the checkpoint (listed in its {MANIFEST_NAME})")
    size = os.path.getsize(full)
    if size != entry["bytes"]:
      raise ValueError(f"{full}: corrupt checkpoint file ({size} bytes, the manifest says {entry['bytes']}: "
                       f"truncated or overwritten)")
    if _sha256(full) != entry["sha256"]:
      raise ValueError(f"{full}: corrupt checkpoint file (sha256 differs from the manifest's)")
  return manifest


def load_config(path: str | os.PathLike) -> dict:
  """The ``config.json`` of the checkpoint folder ``path`` (the model's config).

  Raises:
    ValueError: the folder or the file is missing or unreadable (the message names it).
  """
  path = os.fspath(path)
  cpath = os.path.join(path, CONFIG_NAME)
  if not os.path.isfile(cpath):
    raise ValueError(f"{path}: no {CONFIG_NAME} in this checkpoint folder")
  try:
    with open(cpath, encoding="utf-8") as f:
      return json.load(f)
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ValueError(f"{cpath}: unreadable config ({e})") from None


def restore(path: str | os.PathLike, target, *, config: Mapping[str, Any] | None = None, partial: bool = False,
            check: bool = True) -> Restored:
  """Restore the checkpoint folder ``path`` into the structure of ``target``.

  Args:
    path: a checkpoint folder (`latest`, `checkpoint_path`).
    target: a pytree like the saved state: arrays or `jax.ShapeDtypeStruct` leaves (e.g. from `jax.eval_shape`
      or `nnx.eval_shape`). Its tree paths, shapes and dtypes must equal the stored ones. Where the target has a
      jax array or a `jax.ShapeDtypeStruct`, the restored leaf is a jax array with its sharding (or on the
      default device); where it has a numpy array or a scalar, a numpy array.
    config: the expected model config; when given, the stored ``config.json`` must equal it (after a JSON round
      trip, so tuples match lists).
    partial: restore only the target's leaves (their paths must exist in the checkpoint), e.g.
      ``{"params": params_like}`` out of a whole training state.
    check: verify every file's size and sha256 against the manifest first (reads the whole checkpoint once).

  Returns:
    A `Restored` (step, state, config, metadata, path).

  Raises:
    ValueError: the checkpoint is corrupt (the message names the file), its config differs from ``config``
      (names ``config.json`` and the keys), or its tree paths / shapes / dtypes differ from the target's
      (names the folder and the leaf).
  """
  path = os.fspath(path)
  manifest = verify(path) if check else read_manifest(path)
  stored_config = load_config(path)
  if config is not None:
    if not isinstance(config, Mapping):
      raise ValueError(f"config must be a mapping (the model's JSON config), got {type(config).__name__}")
    expected = _normalized(dict(config))
    if stored_config != expected:
      raise ValueError(f"{os.path.join(path, CONFIG_NAME)}: the checkpoint's config differs from the expected "
                       f"one: {_config_diff(stored_config, expected)}")
  stored = {e["path"]: e for e in manifest["leaves"]}
  paths, leaves, treedef = _flatten(target)
  missing = [p for p in paths if p not in stored]
  extra = [] if partial else [p for p in stored if p not in set(paths)]
  if missing or extra:
    parts = []
    if missing:
      parts.append(f"the target has {len(missing)} leaves the checkpoint lacks ({', '.join(missing[:4])}"
                   f"{', ...' if len(missing) > 4 else ''})")
    if extra:
      parts.append(f"the checkpoint has {len(extra)} leaves the target lacks ({', '.join(extra[:4])}"
                   f"{', ...' if len(extra) > 4 else ''})")
    raise ValueError(f"{path}: the checkpoint's tree does not match the target: {'; '.join(parts)}")
  default = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  abstract, entries = {}, []
  for p, leaf in zip(paths, leaves):
    entry = stored[p]
    shape, dtype = _leaf_spec(leaf)
    if list(shape) != list(entry["shape"]) or str(dtype) != entry["dtype"]:
      raise ValueError(f"{path}: leaf {p} is {entry['dtype']}{tuple(entry['shape'])} in the checkpoint, the target "
                       f"wants {dtype}{shape}")
    # jax targets (arrays, ShapeDtypeStructs) come back as jax arrays; numpy arrays and scalars as numpy arrays
    as_jax = isinstance(leaf, (jax.Array, jax.ShapeDtypeStruct))
    sharding = (getattr(leaf, "sharding", None) or default) if as_jax else None
    if "key_impl" in entry:
      data = jax.eval_shape(jax.random.key_data, jax.ShapeDtypeStruct(shape, dtype))
      abstract[entry["name"]] = jax.ShapeDtypeStruct(data.shape, data.dtype, sharding=default)
    else:
      abstract[entry["name"]] = jax.ShapeDtypeStruct(shape, dtype, sharding=sharding)
    entries.append(entry)
  ocp = _orbax()
  spath = os.path.abspath(os.path.join(path, STATE_NAME))
  try:
    with ocp.Checkpointer(ocp.PyTreeCheckpointHandler()) as ckptr:
      arrays = ckptr.restore(
          spath,
          args=ocp.args.PyTreeRestore(item=abstract, restore_args=ocp.checkpoint_utils.construct_restore_args(abstract),
                                      partial_restore=True))
  except Exception as e:  # pylint: disable=broad-except
    raise ValueError(f"{spath}: the checkpoint's arrays could not be read ({type(e).__name__}: {e})") from e
  out = []
  for entry, leaf in zip(entries, leaves):
    x = arrays[entry["name"]]
    if "key_impl" in entry:
      x = jax.random.wrap_key_data(x, impl=entry["key_impl"])
      sharding = getattr(leaf, "sharding", None)
      if sharding is not None:
        x = jax.device_put(x, sharding)
    out.append(x)
  return Restored(path=path, step=int(manifest["step"]), state=jax.tree_util.tree_unflatten(treedef, out),
                  config=stored_config, metadata=dict(manifest["metadata"]))

