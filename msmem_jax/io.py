r"""Files of the agent: saved beliefs and folders of recorded RGB-D frames (agent side: no simulator).

Saved beliefs: `save_belief` and `load_belief`
----------------------------------------------

One ``.npz`` file (numpy's zip of ``.npy`` arrays, compressed; ``numpy.load`` reads it without msmem_jax) of
format `BELIEF_FORMAT` = ``"msmem_jax.belief"``, version `BELIEF_VERSION` = 1:

=================== ========================= ===================================================================
array               dtype, shape              meaning
=================== ========================= ===================================================================
``format``          str, ()                   ``"msmem_jax.belief"``
``version``         int64, ()                 1
``occupancy``       float32, (nx, ny, nz, 2)  Beta evidence: ``[..., 0] = α`` (occupied), ``[..., 1] = β`` (free)
``semantic``        float32, (nx, ny, C)      Dirichlet concentrations of the top-down classes (class 0: background)
``grid_origin``     float64, (3,)             `GridSpec.origin`: the grid's minimum corner (metres, world frame)
``grid_voxel_size`` float64, ()               `GridSpec.voxel_size` (metres)
``grid_shape``      int64, (3,)               `GridSpec.shape` ``(nx, ny, nz)``
``class_names``     str, (C,)                 optional: the name of every class id (``[0]`` the background)
``metadata``        str, ()                   optional: a JSON object (what made the belief: command, frames, σ_o)
=================== ========================= ===================================================================

Writes are atomic (`atomic_write`: a temporary file in the same folder, fsync'd, then ``os.replace``), so a
reader sees the old file or the new one, never a part. `load_belief` checks the format name and version, the
grid, the shapes against the grid, and that every evidence value is finite and positive (`Belief.validate`);
a file it cannot use raises a ValueError that names the file and the problem. A file of a newer version is
refused (it may mean something this version does not know).

Recorded frames: `open_frames` and `write_frames`
-------------------------------------------------

A folder of frames of one camera (``msmem map --frames DIR``; docs/recorded_frames.md has an example)::

  intrinsics.json      {"fx": .., "fy": .., "cx": .., "cy": .., "width": .., "height": ..}  (pixels; `Intrinsics`)
  poses.json           camera-to-world 4 × 4 per frame (OpenCV axes: x right, y down, z forward; metres):
                       {"<name>": [[..4..], [..], [..], [0, 0, 0, 1]], ...} or a list in frame order
    or poses.npy       float (N, 4, 4) in frame order
  depth/<name>.png     16-bit single-channel PNG of optical-axis depth in millimetres, 0 = no return
    or depth/<name>.npy  float (height, width) depth in metres, NaN / 0 / inf = no return
  labels/<name>.png    optional: class ids, 8-bit or 16-bit PNG; 255 (8-bit) / 65535 (16-bit) = no label
    or labels/<name>.npy   integer (height, width) class ids, −1 = no label
  classes.json         optional: ["background", "<class 1>", ...], the name of every class id

A frame is a depth file; ``<name>`` is its file name without the extension, and frames are taken in the sorted
order of their names (the order of a pose list or ``poses.npy``). Class ids follow the belief's convention: 0 =
background (shelf, floor, walls), ``1..C-1`` objects. With a ``labels/`` folder every frame needs its label
image; without one the frames carry no semantic evidence. `open_frames` checks the whole folder from the file
headers — every frame has a pose and a depth image of the intrinsics' size, every pose is rigid — and raises a
ValueError naming the file and the problem; `RecordedFrames.depth` and `RecordedFrames.labels` decode one frame.
`write_frames` writes such a folder (PNG or ``.npy``).
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import secrets
import zipfile
import zlib
from typing import Mapping, NamedTuple, Sequence

import jax.numpy as jnp
import numpy as np

from msmem_jax._validate import check_pose
from msmem_jax.belief import Belief
from msmem_jax.geometry.camera import Intrinsics
from msmem_jax.geometry.grid import GridSpec

__all__ = [
    "BELIEF_FORMAT", "BELIEF_VERSION", "DEPTH_PNG_SCALE", "NO_LABEL_PNG", "RecordedFrames", "SavedBelief",
    "atomic_write", "check_format", "frames_summary", "load_belief", "npz_bytes", "open_frames", "read_npz",
    "save_belief", "scalar_text", "write_frames"
]

BELIEF_FORMAT = "msmem_jax.belief"
BELIEF_VERSION = 1
#: PNG depth units per metre: depth PNGs hold millimetres.
DEPTH_PNG_SCALE = 1000.0
#: The label value that means "no label" (−1) in a label PNG of each bit depth.
NO_LABEL_PNG = {8: 255, 16: 65535}
INTRINSICS_FILE, POSES_JSON, POSES_NPY, CLASSES_FILE = "intrinsics.json", "poses.json", "poses.npy", "classes.json"
DEPTH_DIR, LABELS_DIR = "depth", "labels"
IMAGE_SUFFIXES = (".png", ".npy")

#: What numpy and zipfile raise on a file that is not a readable ``.npz`` (besides OSError, handled apart).
_READ_ERRORS = (ValueError, EOFError, KeyError, TypeError, zipfile.BadZipFile, zlib.error)


# ----------------------------------------------------------------------------------------------- files
def atomic_write(path: str | os.PathLike, data: bytes) -> str:
  """Write ``data`` to the file ``path`` atomically; returns ``path`` as a str.

  The bytes go to a temporary file in the same folder, which is fsync'd and renamed over ``path``
  (``os.replace``); the folder is fsync'd after. Readers see the old file or the new one, never a part; on
  any error the temporary file is removed and ``path`` is left as it was. The file gets the permissions of any
  new file (0666 less the umask).
  """
  path = os.fspath(path)
  folder = os.path.dirname(os.path.abspath(path))
  tmp = os.path.join(folder, f".{os.path.basename(path)}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
  try:
    with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), "wb") as f:
      f.write(data)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise
  try:
    dir_fd = os.open(folder, os.O_RDONLY)
  except OSError:  # pragma: no cover - platforms without folder descriptors
    return path
  try:
    os.fsync(dir_fd)
  except OSError:  # pragma: no cover
    pass
  finally:
    os.close(dir_fd)
  return path


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
  """The bytes of a compressed ``.npz`` of ``arrays`` (name → array; no pickled objects)."""
  buf = io.BytesIO()
  np.savez_compressed(buf, **{k: np.asarray(v) for k, v in arrays.items()})
  return buf.getvalue()


def read_npz(path: str | os.PathLike, what: str) -> dict[str, np.ndarray]:
  """Every array of the ``.npz`` file ``path`` (read in full, without pickles).

  Raises:
    FileNotFoundError: there is no file ``path``.
    ValueError: ``{path}: not a readable {what} file (...)`` for a file numpy cannot read as an ``.npz``.
  """
  path = os.fspath(path)
  if not os.path.exists(path):
    raise FileNotFoundError(2, f"no {what} file", path)
  if os.path.isdir(path):
    raise ValueError(f"{path}: this is a folder, not a {what} file")
  try:
    data = np.load(path, allow_pickle=False)
    if not isinstance(data, np.lib.npyio.NpzFile):
      raise ValueError("a single .npy array, not an .npz archive")
    with data:
      return {k: data[k] for k in data.files}
  except _READ_ERRORS as e:
    raise ValueError(f"{path}: not a readable {what} file ({' '.join(str(e).split()) or type(e).__name__})") from None


def scalar_text(arrays: Mapping[str, np.ndarray], key: str, source: str) -> str:
  """The 0-d string array ``arrays[key]`` as a str (ValueError naming ``source`` and ``key`` otherwise)."""
  if key not in arrays:
    raise ValueError(f"{source}: no {key!r} array")
  a = arrays[key]
  if a.shape != () or a.dtype.kind != "U":
    raise ValueError(f"{source}: {key!r} must be a 0-d string array, got dtype {a.dtype} shape {a.shape}")
  return str(a)


def check_format(arrays: Mapping[str, np.ndarray], name: str, version: int, source: str) -> int:
  """The file's version after checking its ``format`` (== ``name``) and ``version`` (1..``version``)."""
  if "format" not in arrays:
    raise ValueError(f"{source}: not a {name} file (it has no 'format' array; arrays: {sorted(arrays)})")
  found = scalar_text(arrays, "format", source)
  if found != name:
    raise ValueError(f"{source}: this is a {found!r} file, not a {name!r} file")
  v = arrays.get("version")
  if v is None or v.shape != () or v.dtype.kind not in "iu":
    raise ValueError(f"{source}: {name} needs an integer 0-d 'version' array")
  v = int(v)
  if v > version:
    raise ValueError(f"{source}: {name} version {v} was written by a newer msmem_jax; this one reads versions "
                     f"up to {version}")
  if v < 1:
    raise ValueError(f"{source}: bad {name} version {v}")
  return v


# --------------------------------------------------------------------------------------------- beliefs
class SavedBelief(NamedTuple):
  """What `load_belief` returns.

  Attributes:
    belief: the `Belief` (float32 JAX arrays, bit for bit the saved ones).
    grid: its `GridSpec`.
    class_names: the name of every class id, or None when the file has none.
    metadata: the file's JSON metadata (a dict), or None.
  """

  belief: Belief
  grid: GridSpec
  class_names: tuple[str, ...] | None = None
  metadata: dict | None = None


def _evidence(name: str, x) -> np.ndarray:
  a = np.asarray(x)
  if not np.issubdtype(a.dtype, np.floating):
    raise ValueError(f"{name} must hold floating-point evidence, got dtype {a.dtype}")
  return a.astype(np.float32, copy=False)


def _class_names(names, n_classes: int, name: str) -> tuple[str, ...]:
  if isinstance(names, str) or not all(isinstance(c, str) for c in names):
    raise ValueError(f"{name} must be a sequence of strings, one per class, got {names!r}")
  names = tuple(names)
  if len(names) != n_classes:
    raise ValueError(f"{name} must name every one of the belief's {n_classes} classes, got {len(names)} names")
  return names


def save_belief(path: str | os.PathLike, belief: Belief, grid: GridSpec, class_names: Sequence[str] | None = None,
                metadata: Mapping | None = None) -> str:
  """Write ``belief`` on ``grid`` to the ``.npz`` file ``path`` (module docstring: the format), atomically.

  Args:
    path: the file (written as named; ``.npz`` is the usual suffix).
    belief: a `Belief` on ``grid`` (checked with ``belief.validate(grid)``: shapes, finite positive evidence).
      Its evidence is stored as float32 (the library's dtype: stored bit for bit).
    grid: its `GridSpec`.
    class_names: optional name of every class id (``belief.n_classes`` of them).
    metadata: optional JSON-serialisable mapping stored with the belief.

  Returns:
    ``path`` as a str.

  Raises:
    ValueError: a bad belief, grid, class names or metadata (naming which).
  """
  if not isinstance(grid, GridSpec):
    raise ValueError(f"grid must be a GridSpec, got {type(grid).__name__}")
  occ, sem = _evidence("belief.occupancy", belief.occupancy), _evidence("belief.semantic", belief.semantic)
  Belief(occ, sem).validate(grid)
  arrays = dict(format=np.array(BELIEF_FORMAT), version=np.array(BELIEF_VERSION, np.int64), occupancy=occ, semantic=sem,
                grid_origin=np.asarray(grid.origin, np.float64), grid_voxel_size=np.array(grid.voxel_size, np.float64),
                grid_shape=np.asarray(grid.shape, np.int64))
  if class_names is not None:
    arrays["class_names"] = np.array(_class_names(class_names, sem.shape[-1], "class_names"), dtype=str)
  if metadata is not None:
    if not isinstance(metadata, Mapping):
      raise ValueError(f"metadata must be a mapping (a JSON object), got {type(metadata).__name__}")
    try:
      arrays["metadata"] = np.array(json.dumps(dict(metadata), sort_keys=True))
    except (TypeError, ValueError) as e:
      raise ValueError(f"metadata must be JSON-serialisable ({e})") from None
  return atomic_write(path, npz_bytes(arrays))


def _grid_of(arrays: Mapping[str, np.ndarray], source: str) -> GridSpec:
  for key in ("grid_origin", "grid_voxel_size", "grid_shape"):
    if key not in arrays:
      raise ValueError(f"{source}: no {key!r} array (the belief's grid)")
  if arrays["grid_shape"].dtype.kind not in "iu":
    raise ValueError(f"{source}: 'grid_shape' must be integers, got dtype {arrays['grid_shape'].dtype}")
  try:
    return GridSpec(arrays["grid_origin"], arrays["grid_voxel_size"], arrays["grid_shape"])
  except (TypeError, ValueError) as e:
    raise ValueError(f"{source}: bad grid ({e})") from None


def load_belief(path: str | os.PathLike) -> SavedBelief:
  """The belief, grid, class names and metadata of a file written by `save_belief`.

  Raises:
    FileNotFoundError: there is no file ``path``.
    ValueError: ``{path}: <problem>``: not an ``.npz``, another format, a newer version, a bad grid, arrays whose
      shapes disagree with the grid or each other, evidence that is not finite and positive, bad class names or
      metadata.
  """
  source = os.fspath(path)
  arrays = read_npz(source, "saved belief")
  check_format(arrays, BELIEF_FORMAT, BELIEF_VERSION, source)
  grid = _grid_of(arrays, source)
  for key in ("occupancy", "semantic"):
    if key not in arrays:
      raise ValueError(f"{source}: no {key!r} array")
  try:
    occ, sem = _evidence("occupancy", arrays["occupancy"]), _evidence("semantic", arrays["semantic"])
    belief = Belief(occ, sem).validate(grid)
    if sem.shape[-1] < 2:
      raise ValueError(f"semantic must have at least 2 classes (background + objects), got {sem.shape[-1]}")
    names = None
    if "class_names" in arrays:
      c = arrays["class_names"]
      if c.ndim != 1 or c.dtype.kind != "U":
        raise ValueError(f"class_names must be a 1-D string array, got dtype {c.dtype} shape {c.shape}")
      names = _class_names([str(x) for x in c], sem.shape[-1], "class_names")
    metadata = None
    if "metadata" in arrays:
      metadata = json.loads(scalar_text(arrays, "metadata", source))
      if not isinstance(metadata, dict):
        raise ValueError(f"metadata must be a JSON object, got {type(metadata).__name__}")
  except ValueError as e:  # json.JSONDecodeError is one
    raise ValueError(f"{source}: {' '.join(str(e).split())}") from None
  belief = Belief(jnp.asarray(belief.occupancy), jnp.asarray(belief.semantic))
  return SavedBelief(belief, grid, names, metadata)


# ------------------------------------------------------------------------------------- recorded frames
def _read_json(path: str, what: str):
  try:
    with open(path, encoding="utf-8") as f:
      return json.load(f)
  except ValueError as e:
    raise ValueError(f"{path}: not valid JSON ({' '.join(str(e).split())}); it should hold {what}") from None


def _intrinsics(folder: str) -> Intrinsics:
  path = os.path.join(folder, INTRINSICS_FILE)
  if not os.path.isfile(path):
    raise ValueError(f"{folder}: no {INTRINSICS_FILE} (fx, fy, cx, cy, width, height of the camera, in pixels)")
  data = _read_json(path, "the camera's fx, fy, cx, cy, width and height")
  keys = ("fx", "fy", "cx", "cy", "width", "height")
  if not isinstance(data, dict) or any(k not in data for k in keys):
    have = sorted(data) if isinstance(data, dict) else type(data).__name__
    raise ValueError(f"{path}: needs the keys {', '.join(keys)} (pixels), got {have}")
  try:
    return Intrinsics(*(data[k] for k in keys))
  except (TypeError, ValueError) as e:
    raise ValueError(f"{path}: {e}") from None


def _image_files(folder: str, sub: str) -> dict[str, str]:
  """``{name: path}`` of the ``.png`` / ``.npy`` images in ``folder/sub`` (ValueError on a name given twice)."""
  where = os.path.join(folder, sub)
  out: dict[str, str] = {}
  for entry in sorted(os.listdir(where)):
    stem, ext = os.path.splitext(entry)
    if ext.lower() not in IMAGE_SUFFIXES or entry.startswith("."):
      continue
    if stem in out:
      raise ValueError(f"{where}: frame {stem!r} has two files ({os.path.basename(out[stem])} and {entry}); keep one")
    out[stem] = os.path.join(where, entry)
  return out


def _check_rigid(name: str, pose) -> np.ndarray:
  pose = np.asarray(pose, np.float64)
  check_pose(name, pose)
  if np.linalg.det(pose[:3, :3]) < 0:
    raise ValueError(f"{name} rotation block must be a rotation (determinant +1), got a reflection")
  return pose


def _poses(folder: str, names: Sequence[str]) -> np.ndarray:
  js, npy = os.path.join(folder, POSES_JSON), os.path.join(folder, POSES_NPY)
  if os.path.isfile(js) and os.path.isfile(npy):
    raise ValueError(f"{folder}: both {POSES_JSON} and {POSES_NPY}; keep one")
  if not (os.path.isfile(js) or os.path.isfile(npy)):
    raise ValueError(f"{folder}: no {POSES_JSON} or {POSES_NPY} (a camera-to-world 4x4 pose per frame)")
  if os.path.isfile(js):
    source = js
    data = _read_json(js, "a camera-to-world 4x4 pose per frame")
    if isinstance(data, dict):
      extra = sorted(set(data) - set(names))
      if extra:
        raise ValueError(f"{js}: a pose for {extra[0]!r}, which has no depth image in {DEPTH_DIR}/")
      missing = [n for n in names if n not in data]
      if missing:
        raise ValueError(f"{js}: no pose for frame {missing[0]!r} ({len(missing)} of {len(names)} frames have none)")
      items = [data[n] for n in names]
    elif isinstance(data, list):
      items = data
    else:
      raise ValueError(f"{js}: must hold a list of 4x4 poses or an object {{frame name: 4x4 pose}}, got "
                       f"{type(data).__name__}")
  else:
    source = npy
    try:
      items = np.load(npy, allow_pickle=False)
    except _READ_ERRORS as e:
      raise ValueError(f"{npy}: not a readable .npy array ({' '.join(str(e).split())})") from None
    if items.ndim != 3 or items.shape[1:] != (4, 4) or not np.issubdtype(items.dtype, np.number):
      raise ValueError(f"{npy}: must be a numeric (N, 4, 4) array, got dtype {items.dtype} shape {items.shape}")
  if len(items) != len(names):
    first = names[len(items)] if len(items) < len(names) else None
    detail = (f"frame {first!r} and after have none" if first is not None else "more poses than frames")
    raise ValueError(f"{source}: {len(items)} poses for {len(names)} depth images in {DEPTH_DIR}/ ({detail}; poses "
                     f"are listed in the sorted order of the frame names)")
  out = np.empty((len(names), 4, 4), np.float64)
  for i, (n, p) in enumerate(zip(names, items)):
    try:
      out[i] = _check_rigid(f"{source}: the pose of frame {n!r}", np.asarray(p, np.float64))
    except (TypeError, ValueError) as e:
      text = str(e)
      raise ValueError(text if text.startswith(source) else f"{source}: the pose of frame {n!r}: {text}") from None
  return out


def _png_header(path: str) -> tuple[tuple[int, int], str]:
  from PIL import Image, UnidentifiedImageError  # pylint: disable=import-outside-toplevel

  try:
    with Image.open(path) as im:
      return (im.size[1], im.size[0]), im.mode
  except (UnidentifiedImageError, OSError, ValueError) as e:
    raise ValueError(f"{path}: not a readable PNG ({' '.join(str(e).split())})") from None


def _npy_header(path: str) -> tuple[tuple[int, ...], np.dtype]:
  try:
    with open(path, "rb") as f:
      major, _ = np.lib.format.read_magic(f)
      read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
      shape, _, dtype = read(f)
      return tuple(shape), np.dtype(dtype)
  except _READ_ERRORS as e:
    raise ValueError(f"{path}: not a readable .npy array ({' '.join(str(e).split())})") from None


DEPTH_MODES = ("I;16", "I;16L", "I;16B", "I")
LABEL_MODES = ("L", "P", "I;16", "I;16L", "I;16B", "I")


def _check_image(path: str, kind: str, size: tuple[int, int]) -> None:
  """Header checks of one depth or label image: its size and its pixel type."""
  if path.lower().endswith(".png"):
    shape, mode = _png_header(path)
    modes = DEPTH_MODES if kind == "depth" else LABEL_MODES
    if mode not in modes:
      want = ("a single-channel 16-bit PNG of millimetres"
              if kind == "depth" else "a single-channel 8-bit or 16-bit PNG of class ids")
      raise ValueError(f"{path}: PNG mode {mode!r}; {kind} images must be {want}")
  else:
    shape, dtype = _npy_header(path)
    if kind == "depth" and not np.issubdtype(dtype, np.floating):
      raise ValueError(f"{path}: dtype {dtype}; depth .npy images must be floating-point metres")
    if kind == "labels" and (not np.issubdtype(dtype, np.integer) or dtype == np.bool_):
      raise ValueError(f"{path}: dtype {dtype}; label .npy images must be integer class ids (-1: no label)")
  if tuple(shape) != size:
    raise ValueError(f"{path}: {kind} image of shape {tuple(shape)}, expected (height, width) = {size} from "
                     f"{INTRINSICS_FILE}")


@dataclasses.dataclass(frozen=True, eq=False)
class RecordedFrames:
  """A checked folder of recorded frames (`open_frames`); the images are decoded one at a time.

  Attributes:
    folder: the folder.
    intrinsics: the camera's `Intrinsics`.
    names: the frame names, in order.
    poses: ``(N, 4, 4)`` float64 camera-to-world poses (OpenCV axes).
    depth_files: the depth image of every frame.
    label_files: the label image of every frame, or None (no ``labels/`` folder).
    class_names: the names of ``classes.json``, or None.
  """

  folder: str
  intrinsics: Intrinsics
  names: tuple[str, ...]
  poses: np.ndarray
  depth_files: tuple[str, ...]
  label_files: tuple[str, ...] | None = None
  class_names: tuple[str, ...] | None = None

  def __len__(self) -> int:
    return len(self.names)

  def depth(self, i: int) -> np.ndarray:
    """Frame ``i``'s depth, ``(height, width)`` float32 metres, NaN where there is no return.

    Raises:
      ValueError: naming the file: negative depth, or a PNG whose values do not fit 16 bits.
    """
    path = self.depth_files[i]
    if path.lower().endswith(".png"):
      mm, _ = _png_pixels(path)
      if mm.min(initial=0) < 0 or mm.max(initial=0) > 65535:
        raise ValueError(f"{path}: depth PNG values must be 0..65535 millimetres")
      d = mm.astype(np.float32) / np.float32(DEPTH_PNG_SCALE)
      return np.where(mm > 0, d, np.float32(np.nan)).astype(np.float32)
    d = _npy_pixels(path).astype(np.float32)
    if np.any(d < 0):
      raise ValueError(f"{path}: negative depth in {int(np.count_nonzero(d < 0))} pixels (metres; NaN, 0 or inf "
                       "mean no return)")
    return np.where(np.isfinite(d) & (d > 0), d, np.float32(np.nan)).astype(np.float32)

  def labels(self, i: int) -> np.ndarray:
    """Frame ``i``'s class ids, ``(height, width)`` int32, −1 where there is no label (all −1 without a
    ``labels/`` folder).

    Raises:
      ValueError: naming the file: ids below −1 in an ``.npy``.
    """
    h, w = self.intrinsics.height, self.intrinsics.width
    if self.label_files is None:
      return np.full((h, w), -1, np.int32)
    path = self.label_files[i]
    if path.lower().endswith(".png"):
      ids, mode = _png_pixels(path)
      bits = 8 if mode in ("L", "P") else 16
      return np.where(ids == NO_LABEL_PNG[bits], -1, ids.astype(np.int64)).astype(np.int32)
    ids = _npy_pixels(path)
    if ids.min(initial=0) < -1 or ids.max(initial=0) > np.iinfo(np.int32).max:
      raise ValueError(f"{path}: class ids must be -1 (no label) or 0..C-1, got min {ids.min()} max {ids.max()}")
    return ids.astype(np.int32)


def _png_pixels(path: str) -> tuple[np.ndarray, str]:
  """The pixels of a PNG and its PIL mode."""
  from PIL import Image  # pylint: disable=import-outside-toplevel

  try:
    with Image.open(path) as im:
      return np.asarray(im).copy(), im.mode
  except (OSError, ValueError) as e:
    raise ValueError(f"{path}: not a readable PNG ({' '.join(str(e).split())})") from None


def _npy_pixels(path: str) -> np.ndarray:
  try:
    return np.load(path, allow_pickle=False)
  except _READ_ERRORS as e:
    raise ValueError(f"{path}: not a readable .npy array ({' '.join(str(e).split())})") from None


def open_frames(folder: str | os.PathLike) -> RecordedFrames:
  """Check the recorded-frames folder ``folder`` (module docstring: the layout) and return its `RecordedFrames`.

  Everything that the file headers tell is checked here, before any image is decoded: the intrinsics, one pose
  per frame (rigid, finite), every depth and label image of the intrinsics' ``(height, width)`` and pixel type,
  a label image for every frame when there is a ``labels/`` folder, and ``classes.json``.

  Raises:
    ValueError: naming the file (or folder) and the problem.
  """
  folder = os.fspath(folder)
  if not os.path.isdir(folder):
    raise ValueError(f"{folder}: no such folder of recorded frames")
  intr = _intrinsics(folder)
  if not os.path.isdir(os.path.join(folder, DEPTH_DIR)):
    raise ValueError(f"{folder}: no {DEPTH_DIR}/ folder (a depth image per frame: <name>.png in mm or <name>.npy "
                     "in metres)")
  depth = _image_files(folder, DEPTH_DIR)
  if not depth:
    raise ValueError(f"{os.path.join(folder, DEPTH_DIR)}: no depth images (<name>.png or <name>.npy)")
  names = tuple(sorted(depth))
  poses = _poses(folder, names)
  size = (intr.height, intr.width)
  for n in names:
    _check_image(depth[n], "depth", size)
  label_files = None
  if os.path.isdir(os.path.join(folder, LABELS_DIR)):
    labels = _image_files(folder, LABELS_DIR)
    where = os.path.join(folder, LABELS_DIR)
    missing = [n for n in names if n not in labels]
    if missing:
      raise ValueError(f"{where}: no label image for frame {missing[0]!r} ({len(missing)} of {len(names)} frames "
                       f"have none; remove {LABELS_DIR}/ to map without semantics)")
    extra = sorted(set(labels) - set(names))
    if extra:
      raise ValueError(f"{where}: a label image for {extra[0]!r}, which has no depth image in {DEPTH_DIR}/")
    for n in names:
      _check_image(labels[n], "labels", size)
    label_files = tuple(labels[n] for n in names)
  class_names = None
  path = os.path.join(folder, CLASSES_FILE)
  if os.path.isfile(path):
    data = _read_json(path, "a list of class names")
    if not isinstance(data, list) or len(data) < 2 or not all(isinstance(c, str) for c in data):
      raise ValueError(f"{path}: must be a list of at least 2 class names (index = class id, [0] the background)")
    class_names = tuple(data)
  return RecordedFrames(folder, intr, names, poses, tuple(depth[n] for n in names), label_files, class_names)


def _png_bytes(pixels: np.ndarray) -> bytes:
  from PIL import Image  # pylint: disable=import-outside-toplevel

  buf = io.BytesIO()
  Image.fromarray(pixels).save(buf, format="PNG", optimize=True)
  return buf.getvalue()


def write_frames(folder: str | os.PathLike, intrinsics: Intrinsics, poses, depth, labels=None,
                 names: Sequence[str] | None = None, class_names: Sequence[str] | None = None,
                 image_format: str = "png") -> RecordedFrames:
  """Write a recorded-frames folder (module docstring) and return it opened (`open_frames`).

  Args:
    folder: the folder (created if needed; files of the same names are replaced, each atomically).
    intrinsics: the camera's `Intrinsics` (``intrinsics.json``).
    poses: ``(N, 4, 4)`` camera-to-world poses (``poses.json``, an object keyed by frame name).
    depth: ``(N, height, width)`` depth in metres, NaN / 0 / inf for no return.
    labels: optional ``(N, height, width)`` integer class ids, −1 for no label.
    names: the frame names (default ``000000``, ``000001``, ...; they must sort in frame order).
    class_names: optional ``classes.json``.
    image_format: ``"png"`` (depth: 16-bit millimetres, rounded; labels: 8-bit, or 16-bit for ids ≥ 255) or
      ``"npy"`` (depth: float32 metres; labels: int32).

  Raises:
    ValueError: mismatched shapes, names that do not sort in order, depth beyond 65.535 m in a PNG, label ids
      below −1.
  """
  if image_format not in ("png", "npy"):
    raise ValueError(f"image_format must be 'png' or 'npy', got {image_format!r}")
  folder = os.fspath(folder)
  poses = np.asarray(poses, np.float64)
  depth = np.asarray(depth)
  n = len(poses)
  size = (intrinsics.height, intrinsics.width)
  if poses.shape != (n, 4, 4) or n == 0:
    raise ValueError(f"poses must have shape (N, 4, 4) with N >= 1, got {poses.shape}")
  if depth.shape != (n,) + size or not np.issubdtype(depth.dtype, np.floating):
    raise ValueError(f"depth must be floating metres of shape {(n,) + size}, got {depth.dtype} {depth.shape}")
  if labels is not None:
    labels = np.asarray(labels)
    if labels.shape != depth.shape or not np.issubdtype(labels.dtype, np.integer):
      raise ValueError(f"labels must be integer class ids of shape {depth.shape}, got {labels.dtype} {labels.shape}")
    if labels.size and labels.min() < -1:
      raise ValueError(f"labels must be -1 (no label) or class ids >= 0, got min {labels.min()}")
  names = tuple(f"{i:06d}" for i in range(n)) if names is None else tuple(names)
  if len(names) != n or list(names) != sorted(names) or len(set(names)) != n:
    raise ValueError(f"names must be {n} distinct frame names in sorted order, got {names!r}")
  for i in range(n):
    _check_rigid(f"poses[{i}]", poses[i])
  os.makedirs(os.path.join(folder, DEPTH_DIR), exist_ok=True)
  if labels is not None:
    os.makedirs(os.path.join(folder, LABELS_DIR), exist_ok=True)
  text = json.dumps({k: getattr(intrinsics, k) for k in ("fx", "fy", "cx", "cy", "width", "height")}, indent=2)
  atomic_write(os.path.join(folder, INTRINSICS_FILE), (text + "\n").encode())
  rows = ",\n".join(f"  {json.dumps(k)}: {json.dumps(p.tolist())}" for k, p in zip(names, poses))
  atomic_write(os.path.join(folder, POSES_JSON), ("{\n" + rows + "\n}\n").encode())
  if class_names is not None:
    atomic_write(os.path.join(folder, CLASSES_FILE), (json.dumps(list(class_names)) + "\n").encode())
  for i, name in enumerate(names):
    d = depth[i].astype(np.float64)
    if image_format == "png":
      ok = np.isfinite(d) & (d > 0)
      mm = np.where(ok, np.round(np.where(ok, d, 0.0) * DEPTH_PNG_SCALE), 0.0)
      if mm.max(initial=0) > 65535:
        raise ValueError(f"depth[{i}] reaches {d[ok].max():.3f} m: a 16-bit millimetre PNG holds at most 65.535 m "
                         "(use image_format='npy')")
      atomic_write(os.path.join(folder, DEPTH_DIR, f"{name}.png"), _png_bytes(mm.astype(np.uint16)))
    else:
      atomic_write(os.path.join(folder, DEPTH_DIR, f"{name}.npy"), _npy_bytes(depth[i].astype(np.float32)))
    if labels is None:
      continue
    ids = labels[i].astype(np.int64)
    if image_format == "png":
      bits = 8 if ids.max(initial=0) < NO_LABEL_PNG[8] else 16
      if ids.max(initial=0) >= NO_LABEL_PNG[16]:
        raise ValueError(f"labels[{i}] has ids >= {NO_LABEL_PNG[16]}, more than a 16-bit PNG holds (use 'npy')")
      png = np.where(ids < 0, NO_LABEL_PNG[bits], ids).astype(np.uint8 if bits == 8 else np.uint16)
      atomic_write(os.path.join(folder, LABELS_DIR, f"{name}.png"), _png_bytes(png))
    else:
      atomic_write(os.path.join(folder, LABELS_DIR, f"{name}.npy"), _npy_bytes(ids.astype(np.int32)))
  return open_frames(folder)


def _npy_bytes(a: np.ndarray) -> bytes:
  buf = io.BytesIO()
  np.save(buf, a, allow_pickle=False)
  return buf.getvalue()


def frames_summary(frames: RecordedFrames) -> dict:
  """JSON builtins describing ``frames``: folder, count, names, image size and formats (for reports)."""
  kinds = sorted({os.path.splitext(p)[1].lower() for p in frames.depth_files})
  return dict(folder=os.path.abspath(frames.folder), frames=len(frames), names=list(frames.names),
              width=frames.intrinsics.width, height=frames.intrinsics.height, depth_files=kinds,
              labels=frames.label_files is not None,
              class_names=None if frames.class_names is None else list(frames.class_names))
