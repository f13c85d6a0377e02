"""A small sharded-dataset writer and reader: atomic shards, a checksummed manifest, exact resume.

Layout of a dataset folder::

  <root>/manifest.json        the manifest (JSON, rewritten atomically after every completed shard)
  <root>/shard-00000.npz      shard 0: arrays that share a leading example axis
  <root>/shard-00001.npz      ...
  <root>/.lock                locked (``flock``) while a writer runs (shared by part writers); removed at its end
  <root>/manifest.part-00001-of-00004.json   a part writer's manifest (until `merge_parts`)

Guarantees (DESIGN.md §4, anchors.md §D):

* **shard = f(seed, index)** — the writer calls ``make_shard(index)``; the caller derives everything in
  it from the job seed and the index, so any shard can be regenerated identically.
* **atomic shards** — each shard is written to a temporary name in the same folder, flushed,
  ``fsync``'d and renamed over its final name (``os.replace``), then the folder is ``fsync``'d. A crash
  leaves either the old state or the complete new file, never a partial ``shard-*.npz``.
* **deterministic bytes** — shards are ``.npz`` (zip, deflate) files written with fixed member order
  and timestamps, so equal arrays give byte-identical files (equal sha256) in every run.
* **manifest** — records the job (name, seed, number of shards, config and its hash, library
  versions) and, per completed shard, its file, byte size, sha256, example count and array
  shapes/dtypes; ``complete`` turns true when every shard is there. It is written atomically too.
* **resume** — a shard counts as done only when the manifest lists it *and* its file exists with the
  recorded size and sha256; anything else (missing, partial, corrupted, or written but not yet in the
  manifest) is regenerated. Leftover temporary files are removed. Resuming with a different job
  (seed, shard count or config) is refused.
* **several writer processes** (multi-host) — ``write_shards(..., part=(p, c))``: process ``p`` of ``c``
  writes only its shards (default: the contiguous block ``p·n//c .. (p+1)·n//c - 1``) and records them
  in its own ``manifest.part-<p>-of-<c>.json`` (no shared file is rewritten, so no cross-host locking
  is needed); `merge_parts` (run once, by process 0, after every process is done) folds the parts into
  ``manifest.json``. With disjoint parts every shard is written exactly once. A single-writer resume
  merges leftover parts first.
* **one writer at a time** — a writer holds an exclusive ``flock`` on ``<root>/.lock`` (part writers a
  shared one, and an exclusive one on ``.lock.part-<p>``); a second writer is refused at once
  (`DatasetBusy`), never queued. The lock files are removed when their last holder ends, cleanly or
  not (see `_acquire` for why that stays safe); a killed writer leaves them, harmlessly.

Reading: `ShardedDataset` (``len``, ``shard(i)``, iteration over shards or examples, `load` to
concatenate, `verify`).
"""

from __future__ import annotations

import collections
import dataclasses
import datetime
import fcntl
import hashlib
import io
import json
import logging
import os
import platform
import sys
import time
import zipfile
from typing import Callable, Iterator, Mapping, Sequence

import numpy as np

__all__ = ["MANIFEST_NAME", "DatasetBusy", "DatasetExists", "ShardJob", "ShardedDataset", "ShardedExamples",
           "config_hash", "existing_manifests", "file_sha256", "library_versions", "merge_parts", "npz_bytes",
           "part_manifest_name", "part_shards", "read_manifest", "shard_filename", "write_atomic", "write_shards"]

logger = logging.getLogger(__name__)

MANIFEST_NAME = "manifest.json"
FORMAT = "msmem_jax.shards"
FORMAT_VERSION = 1
_TMP_PREFIX = ".tmp-"
_LOCK_NAME = ".lock"
_PART_PREFIX = "manifest.part-"
#: Zip member timestamp of every shard (the zip format's epoch): fixed, so bytes are reproducible.
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


class DatasetExists(ValueError):
  """A new (not resumed) writer found a dataset in its folder. ``root`` and ``found`` (the manifest file names)
  let a command line word its own advice (e.g. its --resume flag)."""

  def __init__(self, text: str, root: str, found: Sequence[str]):
    super().__init__(text)
    self.root, self.found = root, list(found)


class DatasetBusy(RuntimeError):
  """Another process holds the dataset folder's writer lock (or the part's lock)."""


# ------------------------------------------------------------------------------------- helpers
def shard_filename(index: int, num_shards: int | None = None) -> str:
  """``shard-00042.npz`` (at least 5 digits, more when ``num_shards`` needs them)."""
  digits = max(5, len(str(max(int(num_shards or 0) - 1, 0))))
  return f"shard-{int(index):0{digits}d}.npz"


def part_manifest_name(index: int, count: int) -> str:
  """``manifest.part-00001-of-00004.json``: the manifest of writer process ``index`` of ``count``."""
  return f"{_PART_PREFIX}{int(index):05d}-of-{int(count):05d}.json"


def part_shards(num_shards: int, index: int, count: int) -> range:
  """The shards owned by part ``index`` of ``count``: the contiguous block ``index·n//count ..``.

  The blocks of ``0..count-1`` partition ``range(num_shards)`` and differ in size by at most one (the
  same rule as `msmem_jax.distributed.process_slice`).
  """
  n, c, p = int(num_shards), int(count), int(index)
  return range(p * n // c, (p + 1) * n // c)


def _check_part(part) -> tuple[int, int] | None:
  if part is None:
    return None
  try:
    index, count = (int(v) for v in part)
    ok = all(not isinstance(v, bool) and float(v).is_integer() for v in part)
  except (TypeError, ValueError):
    ok = False
  if not ok or count < 1 or not 0 <= index < count:
    raise ValueError(f"part must be (index, count) integers with 0 <= index < count, got {part!r}")
  return None if count == 1 else (index, count)


def existing_manifests(root: str, part: tuple[int, int] | None = None) -> list[str]:
  """The manifest files (names) in ``root`` that make a new writer refuse to start without ``resume``.

  A single writer (``part`` None or ``(0, 1)``): ``manifest.json`` and every part manifest; part writer
  ``part = (index, count)``: ``manifest.json`` and its own part manifest. `write_shards` applies this rule
  under its lock; command lines call it before their work starts, to refuse early. A missing ``root`` holds
  none.

  Raises:
    ValueError: a bad ``part`` (see `write_shards`).
  """
  part = _check_part(part)
  if not os.path.isdir(root):
    return []
  names = [MANIFEST_NAME]
  names += ([os.path.basename(p) for p in _part_paths(root)] if part is None else [part_manifest_name(*part)])
  return [n for n in names if os.path.exists(os.path.join(root, n))]


def npz_bytes(arrays: Mapping[str, np.ndarray], compresslevel: int = 6) -> bytes:
  """A deterministic compressed ``.npz`` image of ``arrays`` (members sorted, fixed timestamps).

  `numpy.load` reads it like any ``np.savez_compressed`` file. Object arrays are refused (no pickles).

  Raises:
    ValueError: an array name is empty or has a ``/``, or an array has dtype ``object``.
  """
  buf = io.BytesIO()
  with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
    for name in sorted(arrays):
      if not name or "/" in name:
        raise ValueError(f"arrays: invalid array name {name!r}")
      arr = np.asarray(arrays[name])
      if arr.dtype == object:
        raise ValueError(f"arrays[{name!r}] has dtype object; store numeric or fixed-width string arrays")
      member = io.BytesIO()
      np.lib.format.write_array(member, np.ascontiguousarray(arr), allow_pickle=False)
      info = zipfile.ZipInfo(name + ".npy", date_time=_ZIP_EPOCH)
      info.external_attr = 0o644 << 16
      zf.writestr(info, member.getvalue(), compress_type=zipfile.ZIP_DEFLATED, compresslevel=compresslevel)
  return buf.getvalue()


def _fsync_dir(directory: str) -> None:
  try:
    fd = os.open(directory, os.O_RDONLY)
  except OSError:  # pragma: no cover - platforms without directory fds
    return
  try:
    os.fsync(fd)
  except OSError:  # pragma: no cover
    pass
  finally:
    os.close(fd)


def write_atomic(path: str, data: bytes) -> None:
  """Write ``data`` to ``path`` atomically: temporary file in the same folder, fsync, rename, fsync folder."""
  directory = os.path.dirname(os.path.abspath(path))
  tmp = os.path.join(directory, f"{_TMP_PREFIX}{os.getpid()}-{os.path.basename(path)}")
  try:
    with open(tmp, "wb") as f:
      f.write(data)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise
  _fsync_dir(directory)


def file_sha256(path: str, block: int = 1 << 20) -> str:
  """Hex sha256 of a file."""
  h = hashlib.sha256()
  with open(path, "rb") as f:
    while chunk := f.read(block):
      h.update(chunk)
  return h.hexdigest()


def library_versions() -> dict[str, str]:
  """Versions of Python, the platform and the installed scientific stack (those importable)."""
  out = {"python": sys.version.split()[0], "platform": platform.platform()}
  from importlib import metadata  # pylint: disable=import-outside-toplevel

  for mod, dist in (("numpy", "numpy"), ("jax", "jax"), ("jaxlib", "jaxlib"), ("mujoco", "mujoco"),
                    ("trimesh", "trimesh"), ("scipy", "scipy"), ("msmem_jax", "msmem-jax")):
    try:
      out[mod] = metadata.version(dist)
    except metadata.PackageNotFoundError:
      continue
  return out


def _jsonable(x):
  """``x`` as plain JSON types (tuples → lists, numpy scalars → Python, dataclasses → dicts)."""
  if dataclasses.is_dataclass(x) and not isinstance(x, type):
    return {f.name: _jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
  if isinstance(x, Mapping):
    return {str(k): _jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_jsonable(v) for v in x]
  if isinstance(x, np.generic):
    return x.item()
  if isinstance(x, np.ndarray):
    return x.tolist()
  if x is None or isinstance(x, (bool, int, float, str)):
    return x
  return repr(x)


def config_hash(config) -> str:
  """sha256 of the canonical JSON of ``config``."""
  return hashlib.sha256(json.dumps(_jsonable(config), sort_keys=True).encode()).hexdigest()


def _now() -> str:
  return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def read_manifest(root: str) -> dict:
  """The manifest of the dataset folder ``root``.

  Raises:
    ValueError: ``root`` has no manifest, or it is not a shards manifest.
  """
  path = os.path.join(root, MANIFEST_NAME)
  if not os.path.exists(path):
    raise ValueError(f"root: no {MANIFEST_NAME} in {root!r}")
  with open(path) as f:
    man = json.load(f)
  if man.get("format") != FORMAT:
    raise ValueError(f"root: {path!r} is not a {FORMAT} manifest (format={man.get('format')!r})")
  return man


def _write_manifest(root: str, man: dict, path: str | None = None) -> None:
  man["updated"] = _now()
  man["complete"] = len(man["shards"]) == man["num_shards"]
  man["num_examples"] = int(sum(s["num_examples"] for s in man["shards"].values()))
  write_atomic(path or os.path.join(root, MANIFEST_NAME), (json.dumps(man, indent=1, sort_keys=True) + "\n").encode())


# ------------------------------------------------------------------------------------- writing
@dataclasses.dataclass(frozen=True)
class ShardJob:
  """A sharded generation job.

  Attributes:
    name: dataset name (recorded; resume requires the same).
    num_shards: number of shards.
    seed: the job seed (``make_shard(i)`` must depend only on it, the config and ``i``).
    config: JSON-serialisable description of everything that determines the data (a dataclass or a
      mapping); its hash must match on resume.
    num_examples: expected total examples (for the progress bar; optional).
  """

  name: str
  num_shards: int
  seed: int
  config: object = None
  num_examples: int | None = None

  def __post_init__(self):
    if not isinstance(self.name, str) or not self.name:
      raise ValueError(f"name must be a non-empty string, got {self.name!r}")
    for attr in ("num_shards", "seed"):
      v = getattr(self, attr)
      if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or (attr == "num_shards" and v < 1) or v < 0:
        raise ValueError(f"{attr} must be a {'positive' if attr == 'num_shards' else 'non-negative'} integer, "
                         f"got {v!r}")


def _shard_ok(root: str, entry: Mapping) -> bool:
  path = os.path.join(root, entry["file"])
  try:
    return os.path.getsize(path) == entry["bytes"] and file_sha256(path) == entry["sha256"]
  except OSError:
    return False


def _cleanup_tmp(root: str, names: set[str] | None = None) -> None:
  """Remove leftover temporary files (only those of the final names in ``names`` when given)."""
  for name in os.listdir(root):
    if name.startswith(_TMP_PREFIX):
      if names is not None and name[len(_TMP_PREFIX):].split("-", 1)[-1] not in names:
        continue  # another writer's file
      try:
        os.unlink(os.path.join(root, name))
      except OSError:  # pragma: no cover - raced by another cleaner
        pass


def _check_arrays(arrays: Mapping[str, np.ndarray], index: int) -> tuple[dict[str, np.ndarray], int]:
  if not isinstance(arrays, Mapping) or not arrays:
    raise ValueError(f"make_shard({index}) must return a non-empty mapping of arrays, got {type(arrays).__name__}")
  out = {str(k): np.asarray(v) for k, v in arrays.items()}
  lead = {k: (v.shape[0] if v.ndim else None) for k, v in out.items()}
  sizes = set(lead.values())
  if len(sizes) != 1 or None in sizes:
    raise ValueError(f"make_shard({index}): every array needs the same leading (example) axis, got "
                     f"{ {k: out[k].shape for k in out} }")
  return out, int(sizes.pop())


def _same_file(f, path: str) -> bool:
  """Whether the open file ``f`` is still the file at ``path`` (same device and inode)."""
  try:
    st = os.stat(path)
  except FileNotFoundError:
    return False
  own = os.fstat(f.fileno())
  return (st.st_dev, st.st_ino) == (own.st_dev, own.st_ino)


#: How long a shared (part writer's) lock request retries a refusal: a finishing part writer holds the lock
#: exclusively for the instant it takes to remove the file (`_release`); a real writer holds it for its job.
_SHARED_PATIENCE_S = 0.2


def _acquire(path: str, shared: bool = False):
  """Open the lock file ``path`` (created if needed) and ``flock`` it without waiting (a shared request retries
  for `_SHARED_PATIENCE_S`); None if another process holds a conflicting lock.

  Why removing lock files stays safe: `_release` unlinks a lock file only while holding an exclusive lock on
  it. A process may still have opened the file just before that unlink and get its lock just after: it then
  holds a lock on an inode no path leads to any more, while the next writer creates and locks a new ``.lock``,
  and the two would run side by side. So after locking, the file must still be the one at ``path``; if not,
  it is closed and the new file tried again. Once that check passes, the path keeps naming the locked inode
  as long as the lock is held (only a holder of an exclusive lock unlinks, and ours conflicts with it), so the
  lock still excludes every other writer. (Alternatives: never removing the file, the earlier behaviour; or
  a lock in a folder outside the dataset, which readers of the dataset cannot see and part writers on
  several hosts do not share.)
  """
  deadline = time.monotonic() + (_SHARED_PATIENCE_S if shared else 0.0)
  while True:
    f = open(path, "a+")  # noqa: SIM115 - held until _release
    try:
      fcntl.flock(f.fileno(), (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
    except OSError:
      f.close()
      if time.monotonic() >= deadline:
        return None
      time.sleep(0.01)
      continue
    if _same_file(f, path):
      return f
    f.close()  # locked a removed file: its holder finished meanwhile; lock the file now at the path


def _release(f, path: str) -> None:
  """Unlock ``f`` (from `_acquire` on ``path``) and close it, removing ``path`` first if no other process holds
  it.

  An exclusive holder removes it at once. A shared holder (a part writer) first asks for an exclusive lock,
  granted only when no other process holds the file; a refusal means another part writer still runs and will
  remove it when it ends. (Linux converts a flock lock by dropping the old one first, so a refused request can
  leave this process without a lock: harmless here, the writer is done. While the exclusive lock is held, a
  part writer that starts is refused for an instant: `_acquire` retries shared requests briefly for that.)
  """
  try:
    try:
      fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # a no-op for an exclusive holder
    except OSError:
      return
    if _same_file(f, path):
      try:
        os.unlink(path)
      except OSError:  # pragma: no cover - the folder went away
        pass
  finally:
    f.close()


def write_shards(root: str, job: ShardJob, make_shard: Callable[..., Mapping[str, np.ndarray]],
                 resume: bool = False, progress: bool = True, desc: str | None = None,
                 shards: Sequence[int] | None = None, compresslevel: int = 6, report_examples: bool = False,
                 part: tuple[int, int] | None = None) -> dict:
  """Generate the shards of ``job`` into ``root`` (atomically, with a manifest), or resume doing so.

  Args:
    root: dataset folder (created if needed).
    job: the `ShardJob`.
    make_shard: ``index -> {name: array}``, all arrays with the same leading example axis; must be a
      deterministic function of (job seed, config, index).
    resume: continue a dataset already in ``root``: keep shards whose file matches the manifest's size
      and sha256, regenerate every other shard. Without it, a folder that already holds a manifest is
      refused.
    progress: show a tqdm bar (examples when ``job.num_examples`` is set, else shards).
    desc: the bar's label (default ``job.name``).
    shards: only generate these shard indices (default all, or the part's block); the manifest still
      expects all.
    compresslevel: zlib level of the shard files.
    report_examples: call ``make_shard(index, advance)`` with a callable ``advance(n)`` that moves the
      progress bar by ``n`` examples as they are made (finer than once per shard); the bar is squared
      with the shard's true example count when it is written.
    part: ``(index, count)``: write as writer process ``index`` of ``count`` (multi-host): only its
      shards (``shards``, default `part_shards`), recorded in its own `part_manifest_name` file, under a
      shared folder lock (so part writers run side by side, never beside a single writer). Merge the
      parts with `merge_parts` once every writer is done. ``count == 1`` is the single-writer mode.

  Returns:
    The final manifest (a dict; ``manifest["complete"]`` tells whether all shards exist). In part mode,
    the part's manifest.

  Raises:
    DatasetExists: ``root`` already holds a dataset (or, in part mode, this part) and ``resume`` is False
      (a ValueError; `existing_manifests` tells beforehand).
    ValueError: the manifest in ``root`` belongs to a different job (name, seed, shard count or config); a
      shard index is out of range; a bad ``part``; ``make_shard`` returned inconsistent arrays.
    DatasetBusy: another process holds the folder's writer lock (or this part's lock); a RuntimeError.

  The lock files are removed when the call ends, cleanly or by an exception (`_release`).
  """
  if not isinstance(job, ShardJob):
    raise ValueError(f"job must be a ShardJob, got {type(job).__name__}")
  part = _check_part(part)
  os.makedirs(root, exist_ok=True)
  lock_path = os.path.join(root, _LOCK_NAME)
  lock = _acquire(lock_path, shared=part is not None)
  if lock is None:
    raise DatasetBusy(f"root: another process is writing {root!r} (lock {_LOCK_NAME} held)")
  try:
    if part is None:
      return _write_locked(root, job, make_shard, resume, progress, desc, shards, compresslevel, report_examples,
                           None)
    plock_path = os.path.join(root, f"{_LOCK_NAME}.part-{part[0]:05d}")
    plock = _acquire(plock_path)
    if plock is None:
      raise DatasetBusy(f"root: another process is writing part {part[0]} of {root!r}")
    try:
      return _write_locked(root, job, make_shard, resume, progress, desc, shards, compresslevel, report_examples,
                           part)
    finally:
      _release(plock, plock_path)
  finally:
    _release(lock, lock_path)


def _check_job(root: str, man: Mapping, job: ShardJob, chash: str, what: str) -> None:
  for key, want in (("name", job.name), ("seed", int(job.seed)), ("num_shards", int(job.num_shards)),
                    ("config_hash", chash)):
    if man.get(key) != want:
      raise ValueError(f"root: the {what} in {root!r} has {key}={man.get(key)!r}, this job has {want!r}; "
                       f"resume needs the same job")


def _part_paths(root: str) -> list[str]:
  return sorted(os.path.join(root, n) for n in os.listdir(root) if n.startswith(_PART_PREFIX) and n.endswith(".json"))


def _read_json_manifest(path: str) -> dict:
  with open(path) as f:
    man = json.load(f)
  if man.get("format") != FORMAT:
    raise ValueError(f"root: {path!r} is not a {FORMAT} manifest (format={man.get('format')!r})")
  return man


def _write_locked(root, job, make_shard, resume, progress, desc, shards, compresslevel, report_examples, part):
  chash = config_hash(job.config)
  path = os.path.join(root, MANIFEST_NAME)
  own = None if part is None else os.path.join(root, part_manifest_name(*part))
  parts = _part_paths(root) if part is None else []
  found = existing_manifests(root, part)
  if found and not resume:
    raise DatasetExists(f"root: {root!r} already holds a dataset ({found[0]}); pass resume=True to continue it or "
                        f"choose another folder", root, found)
  if part is None and parts:
    _merge_locked(root)  # a multi-host job left its parts: fold them in first
  known, man = {}, None
  if os.path.exists(path):
    main = read_manifest(root)
    _check_job(root, main, job, chash, "dataset")
    known.update(main["shards"])
    man = main if part is None else None
  if own is not None and os.path.exists(own):
    man = _read_json_manifest(own)
    _check_job(root, man, job, chash, f"part manifest {os.path.basename(own)}")
    known.update(man["shards"])
  if man is None:
    man = dict(format=FORMAT, format_version=FORMAT_VERSION, name=job.name, seed=int(job.seed),
               num_shards=int(job.num_shards), config=_jsonable(job.config), config_hash=chash,
               versions=library_versions(), created=_now(), shards={}, resumed=0)

  if shards is None:
    wanted = range(job.num_shards) if part is None else part_shards(job.num_shards, *part)
  else:
    wanted = [int(i) for i in shards]
  for i in wanted:
    if not 0 <= i < job.num_shards:
      raise ValueError(f"shards: index {i} outside 0..{job.num_shards - 1}")
  if part is None:
    _cleanup_tmp(root)
  else:
    _cleanup_tmp(root, {shard_filename(i, job.num_shards) for i in wanted} | {os.path.basename(own)})
  owned = None if part is None else {str(i) for i in wanted}
  done = {key: entry for key, entry in known.items() if (owned is None or key in owned) and _shard_ok(root, entry)}
  if resume and found:
    man["resumed"] = int(man.get("resumed", 0)) + 1
    man["versions_resumed"] = library_versions()
  man["shards"] = done
  if part is not None:
    man["part"] = dict(index=part[0], count=part[1], shards=sorted(int(i) for i in wanted))
  target = path if part is None else own
  _write_manifest(root, man, target)

  todo = [i for i in wanted if str(i) not in done]
  logger.info("%s: %d shard(s) of %s to write, %d already done%s%s", root, len(todo), job.name, len(done),
              " (resumed)" if resume and found else "", "" if part is None else f" [part {part[0]}/{part[1]}]")
  by_examples = bool(job.num_examples) and part is None
  bar = None
  if progress:
    from tqdm import tqdm  # pylint: disable=import-outside-toplevel

    if by_examples:
      bar = tqdm(total=int(job.num_examples), initial=sum(e["num_examples"] for e in done.values()),
                 desc=desc or job.name, unit="ex", dynamic_ncols=True)
    else:
      total = job.num_shards if part is None else len(wanted)
      label = desc or job.name
      if part is not None:
        label = f"{label} [part {part[0]}/{part[1]}]"
      bar = tqdm(total=total, initial=len(done), desc=label, unit="shard", dynamic_ncols=True)
  moved = [0]

  def advance(n: int = 1) -> None:
    if bar is not None and by_examples:
      bar.update(n)
      moved[0] += n

  try:
    for i in todo:
      moved[0] = 0
      t_shard = time.perf_counter()
      arrays, n = _check_arrays(make_shard(i, advance) if report_examples else make_shard(i), i)
      name = shard_filename(i, job.num_shards)
      data = npz_bytes(arrays, compresslevel)
      write_atomic(os.path.join(root, name), data)
      man["shards"][str(i)] = dict(file=name, bytes=len(data), sha256=hashlib.sha256(data).hexdigest(),
                                   num_examples=n,
                                   arrays={k: dict(shape=list(v.shape), dtype=v.dtype.str) for k, v in arrays.items()})
      _write_manifest(root, man, target)
      logger.info("%s: wrote %s (%d examples, %.2f MB) in %.1f s", root, name, n, len(data) / 1e6,
                  time.perf_counter() - t_shard)
      if bar is not None:
        bar.update(n - moved[0] if by_examples else 1)
  finally:
    if bar is not None:
      bar.close()
  return man


def merge_parts(root: str) -> dict:
  """Fold the part manifests of a multi-writer job into ``manifest.json`` (and remove them).

  Run it once after every part writer has finished (e.g. process 0 after a barrier); a later
  single-writer ``write_shards(..., resume=True)`` also merges leftover parts. Shards whose file does
  not match its recorded size and sha256 are left out (a resume regenerates them). The merged
  manifest records which part listed which shards under ``"parts"``.

  Returns:
    The merged manifest.

  Raises:
    ValueError: ``root`` holds neither a manifest nor parts; parts of different jobs (name, seed,
      shard count or config), or two parts that list the same shard.
    DatasetBusy: a writer (single or part) is still running in ``root``; a RuntimeError.
  """
  if not os.path.isdir(root):
    raise ValueError(f"root: {root!r} is not a folder")
  lock_path = os.path.join(root, _LOCK_NAME)
  lock = _acquire(lock_path)
  if lock is None:
    raise DatasetBusy(f"root: a writer is still running in {root!r} (lock {_LOCK_NAME} held)")
  try:
    return _merge_locked(root)
  finally:
    _release(lock, lock_path)


def _merge_locked(root: str) -> dict:
  path = os.path.join(root, MANIFEST_NAME)
  paths = _part_paths(root)
  main = read_manifest(root) if os.path.exists(path) else None
  if not paths:
    if main is None:
      raise ValueError(f"root: no {MANIFEST_NAME} and no part manifests in {root!r}")
    return main
  parts = [_read_json_manifest(p) for p in paths]
  base = dict(main) if main is not None else {k: v for k, v in parts[0].items() if k not in ("part", "shards")}
  owner: dict[str, str] = {}
  merged = {k: e for k, e in (main["shards"].items() if main else ()) if _shard_ok(root, e)}
  listed: dict[str, list[int]] = dict(base.get("parts", {}).get("shards", {})) if main else {}
  for p, man in zip(paths, parts):
    for key in ("name", "seed", "num_shards", "config_hash"):
      if man.get(key) != base.get(key):
        raise ValueError(f"root: part {os.path.basename(p)} has {key}={man.get(key)!r}, the dataset has "
                         f"{base.get(key)!r}; parts of different jobs cannot be merged")
    info = man.get("part", {})
    for k, entry in man["shards"].items():
      if k in owner:
        raise ValueError(f"root: shard {k} is listed by both {owner[k]} and {os.path.basename(p)}")
      owner[k] = os.path.basename(p)
      if _shard_ok(root, entry):
        merged[k] = entry
    listed[str(info.get("index", len(listed)))] = sorted(int(k) for k in man["shards"])
    base["resumed"] = max(int(base.get("resumed", 0)), int(man.get("resumed", 0)))
  base["shards"] = merged
  base["parts"] = dict(count=int(parts[0].get("part", {}).get("count", len(parts))), shards=listed)
  _write_manifest(root, base, path)
  for p in paths:
    os.unlink(p)
  for name in os.listdir(root):
    if name.startswith(f"{_LOCK_NAME}.part-"):
      try:
        os.unlink(os.path.join(root, name))
      except OSError:  # pragma: no cover
        pass
  _fsync_dir(root)
  return base


# ------------------------------------------------------------------------------------- reading
class ShardedDataset:
  """Read a dataset written by `write_shards`.

  Args:
    root: the dataset folder.
    allow_incomplete: open a dataset whose manifest is not complete (only its finished shards).
    verify: check every shard's size and sha256 on open (else only when `verify` is called).

  Raises:
    ValueError: no manifest; an incomplete dataset without ``allow_incomplete``; a failed verification.
  """

  def __init__(self, root: str, allow_incomplete: bool = False, verify: bool = False):
    self.root = root
    self.manifest = read_manifest(root)
    if not self.manifest.get("complete") and not allow_incomplete:
      have, want = len(self.manifest["shards"]), self.manifest["num_shards"]
      raise ValueError(f"root: dataset {root!r} is incomplete ({have}/{want} shards); resume its job or pass "
                       f"allow_incomplete=True")
    self.indices = sorted(int(k) for k in self.manifest["shards"])
    if verify:
      bad = self.verify()
      if bad:
        raise ValueError(f"root: shards {bad} of {root!r} fail their size/sha256 check")

  @property
  def config(self) -> dict:
    return self.manifest["config"]

  @property
  def num_shards(self) -> int:
    return len(self.indices)

  @property
  def num_examples(self) -> int:
    return int(sum(self.manifest["shards"][str(i)]["num_examples"] for i in self.indices))

  def __len__(self) -> int:
    return self.num_shards

  def verify(self) -> list[int]:
    """Indices of listed shards whose file is missing or whose size/sha256 differs from the manifest."""
    return [i for i in self.indices if not _shard_ok(self.root, self.manifest["shards"][str(i)])]

  def path(self, index: int) -> str:
    return os.path.join(self.root, self.manifest["shards"][str(int(index))]["file"])

  def shard(self, index: int) -> dict[str, np.ndarray]:
    """The arrays of shard ``index`` (read fully into memory).

    Raises:
      ValueError: ``index`` is not a completed shard.
    """
    if str(int(index)) not in self.manifest["shards"]:
      raise ValueError(f"index: shard {index} is not in the dataset (have {self.indices})")
    with np.load(self.path(index), allow_pickle=False) as z:
      return {k: np.asarray(z[k]) for k in z.files}

  def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
    """Shards in index order."""
    for i in self.indices:
      yield self.shard(i)

  def examples(self, shuffle_shards: bool = False, seed: int = 0) -> Iterator[dict[str, np.ndarray]]:
    """One example (each array indexed along its leading axis) at a time, shard by shard."""
    order = list(self.indices)
    if shuffle_shards:
      np.random.default_rng(seed).shuffle(order)
    for i in order:
      arrays = self.shard(i)
      n = self.manifest["shards"][str(i)]["num_examples"]
      for j in range(n):
        yield {k: v[j] for k, v in arrays.items()}

  def load(self, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """All shards concatenated along the example axis (optionally only ``keys``)."""
    parts = [self.shard(i) for i in self.indices]
    if not parts:
      return {}
    names = keys if keys is not None else sorted(parts[0])
    return {k: np.concatenate([p[k] for p in parts]) for k in names}


class ShardedExamples:
  """Examples of one named dataset of `write_shards` by index: dicts of numpy arrays, decoded shards kept in memory
  (least recently used first out). Subclasses set `NAME`, the manifest's ``name`` they read
  (`msmem_jax.data.map_data.MapDataset`, `msmem_jax.data.action_data.ActionDataset`).

  Args:
    root: the dataset folder.
    allow_incomplete: open an unfinished dataset (its completed shards).
    verify: check every shard's size and sha256 on open.
    cache_shards: decoded shards kept in memory.

  Raises:
    ValueError: the folder holds another dataset; see `ShardedDataset`.
  """

  NAME = ""

  def __init__(self, root: str, allow_incomplete: bool = False, verify: bool = False, cache_shards: int = 4):
    self.data = ShardedDataset(root, allow_incomplete=allow_incomplete, verify=verify)
    if self.data.manifest.get("name") != self.NAME:
      raise ValueError(f"root: {root!r} holds {self.data.manifest.get('name')!r}, not a {self.NAME} dataset")
    counts = [self.data.manifest["shards"][str(i)]["num_examples"] for i in self.data.indices]
    self._starts = np.cumsum([0] + counts)
    self._cache: collections.OrderedDict = collections.OrderedDict()
    self._cache_size = max(1, int(cache_shards))

  @property
  def manifest(self) -> dict:
    return self.data.manifest

  @property
  def config(self) -> dict:
    """The job's config record (its ``data`` entry: the job's config as JSON)."""
    return self.data.config

  @property
  def seed(self) -> int:
    return int(self.data.manifest["seed"])

  def __len__(self) -> int:
    return int(self._starts[-1])

  def _shard(self, position: int, keys: tuple | None) -> dict[str, np.ndarray]:
    key = (position, keys)
    if key in self._cache:
      self._cache.move_to_end(key)
      return self._cache[key]
    with np.load(self.data.path(self.data.indices[position]), allow_pickle=False) as z:
      arrays = {k: np.asarray(z[k]) for k in (keys if keys is not None else z.files)}
    self._cache[key] = arrays
    while len(self._cache) > self._cache_size:
      self._cache.popitem(last=False)
    return arrays

  def _locate(self, i: int) -> tuple[int, int]:
    n = len(self)
    if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not -n <= i < n:
      raise IndexError(f"example index {i!r} outside 0..{n - 1}")
    i = int(i) % n
    pos = int(np.searchsorted(self._starts, i, side="right") - 1)
    return pos, i - int(self._starts[pos])

  def example(self, i: int, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Example ``i`` (in shard order), optionally only ``keys``."""
    pos, j = self._locate(i)
    arrays = self._shard(pos, None if keys is None else tuple(sorted(keys)))
    return {k: v[j] for k, v in arrays.items()}

  __getitem__ = example

  def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
    for i in range(len(self)):
      yield self.example(i)
