r"""Saved episodes: `save_episode` and `load_episode` write and read an `EpisodeResult` as one ``.npz`` file.

The file (numpy's compressed zip of ``.npy`` arrays, no pickles) has format `EPISODE_FORMAT` =
``"msmem_jax.episode"``, version `EPISODE_VERSION` = 1:

=========================================== ==================================================================
array                                       what
=========================================== ==================================================================
``format``, ``version``                     ``"msmem_jax.episode"``, 1 (0-d str, 0-d int64)
``meta``                                    0-d str, a JSON object: ``policy``, ``compiles``, ``step_fields``
                                            (the `StepLog` field names) and ``steps`` (one object per step)
``belief_start.occupancy``, ``.semantic``   the belief after the initial view (float32, as in `Belief`)
``belief.occupancy``, ``belief.semantic``   the final belief
``scene_start.<field>``, ``scene_end.<f>``  the `Scene` fields ``class_id``, ``pos``, ``quat``, ``valid``
``ground_truth_start.<field>``,             the `GroundTruth` fields ``occupancy``, ``class_map``,
``ground_truth.<field>``                    ``voxel_class`` (absent when the result holds None)
=========================================== ==================================================================

Every array is stored with its dtype and read back bit for bit. The step logs go through JSON, whose floats
are Python's shortest round-tripping ``repr`` (``-Infinity`` / ``NaN`` for the non-finite scores), so every
`StepLog` comes back equal; tuples (the push and grasp geometry) come back as tuples. A file written before a
`StepLog` field with a default existed loads with that default; a field this version does not know is refused.
Writes are atomic (`msmem_jax.io.atomic_write`); a file that cannot be used raises a ValueError naming it.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax.belief import Belief
from msmem_jax.eval.episodes import EpisodeResult, StepLog
from msmem_jax.io import atomic_write, check_format, npz_bytes, read_npz, scalar_text
from msmem_jax.sim.groundtruth import GroundTruth
from msmem_jax.sim.types import Scene

__all__ = ["EPISODE_FORMAT", "EPISODE_VERSION", "load_episode", "save_episode"]

EPISODE_FORMAT = "msmem_jax.episode"
EPISODE_VERSION = 1


def _parameters(cls) -> dict[str, object]:
  """Field name → default (``inspect.Parameter.empty`` for none) of a NamedTuple or dataclass, in order."""
  return {k: p.default for k, p in inspect.signature(cls).parameters.items()}


SCENE_FIELDS = tuple(f.name for f in dataclasses.fields(Scene))
GROUND_TRUTH_FIELDS = tuple(_parameters(GroundTruth))
STEP_FIELDS = _parameters(StepLog)
BELIEFS = ("belief_start", "belief")
SCENES = ("scene_start", "scene_end")
TRUTHS = ("ground_truth_start", "ground_truth")


def _plain(value, where: str):
  """A `StepLog` value as JSON builtins (numpy scalars to Python ones, tuples to lists)."""
  if value is None or isinstance(value, (bool, str)):
    return value
  if isinstance(value, (np.generic, np.ndarray)) and np.ndim(value) == 0:
    return value.item()
  if isinstance(value, (int, float)):
    return value
  if isinstance(value, (tuple, list, np.ndarray)):
    return [_plain(v, where) for v in value]
  raise ValueError(f"{where}: cannot store a {type(value).__name__} in the step log")


def _step_value(value):
  """A value read back from JSON: lists become tuples (the geometry fields are tuples)."""
  return tuple(_step_value(v) for v in value) if isinstance(value, list) else value


def save_episode(path: str | os.PathLike, result: EpisodeResult) -> str:
  """Write ``result`` to the ``.npz`` file ``path`` (module docstring: the format), atomically; returns ``path``.

  Raises:
    ValueError: ``result`` is not an `EpisodeResult`, or a step log holds a value JSON cannot store.
  """
  if not isinstance(result, EpisodeResult):
    raise ValueError(f"result must be an EpisodeResult, got {type(result).__name__}")
  steps = [{k: _plain(v, f"steps[{i}].{k}") for k, v in s._asdict().items()} for i, s in enumerate(result.steps)]
  meta = dict(policy=result.policy, compiles=int(result.compiles), step_fields=list(STEP_FIELDS), steps=steps,
              ground_truth=[name for name in TRUTHS if getattr(result, name) is not None])
  arrays = dict(format=np.array(EPISODE_FORMAT), version=np.array(EPISODE_VERSION, np.int64),
                meta=np.array(json.dumps(meta, allow_nan=True)))
  for name in BELIEFS:
    b = getattr(result, name)
    arrays[f"{name}.occupancy"], arrays[f"{name}.semantic"] = np.asarray(b.occupancy), np.asarray(b.semantic)
  for name in SCENES:
    for f in SCENE_FIELDS:
      arrays[f"{name}.{f}"] = np.asarray(getattr(getattr(result, name), f))
  for name in TRUTHS:
    gt = getattr(result, name)
    if gt is not None:
      for f in GROUND_TRUTH_FIELDS:
        arrays[f"{name}.{f}"] = np.asarray(getattr(gt, f))
  return atomic_write(path, npz_bytes(arrays))


def _device(x: np.ndarray):
  """``x`` as a JAX array when JAX holds its dtype as is (64-bit types only with x64 on), else the numpy array."""
  if x.dtype.itemsize > 4 and not jax.config.jax_enable_x64:
    return x
  return jnp.asarray(x)


def _fields(arrays, name: str, fields, source: str) -> dict:
  missing = [f for f in fields if f"{name}.{f}" not in arrays]
  if missing:
    raise ValueError(f"{source}: no {name}.{missing[0]} array")
  return {f: _device(arrays[f"{name}.{f}"]) for f in fields}


def _steps(meta: dict, source: str) -> list[StepLog]:
  fields = meta.get("step_fields")
  rows = meta.get("steps")
  if not isinstance(fields, list) or not isinstance(rows, list):
    raise ValueError(f"{source}: meta needs 'step_fields' and 'steps' lists")
  unknown = sorted(set(fields) - set(STEP_FIELDS))
  if unknown:
    raise ValueError(f"{source}: step fields {unknown} are not StepLog fields of this msmem_jax (a newer file?)")
  required = [f for f, default in STEP_FIELDS.items() if default is inspect.Parameter.empty]
  lacking = [f for f in required if f not in fields]
  if lacking:
    raise ValueError(f"{source}: the step log lacks the field {lacking[0]!r}")
  out = []
  for i, row in enumerate(rows):
    if not isinstance(row, dict) or set(row) != set(fields):
      raise ValueError(f"{source}: steps[{i}] must be an object with the fields {fields}")
    out.append(StepLog(**{k: _step_value(v) for k, v in row.items()}))
  return out


def load_episode(path: str | os.PathLike) -> EpisodeResult:
  """The `EpisodeResult` of a file written by `save_episode`: the same step logs, the arrays bit for bit.

  Arrays come back as JAX arrays (as an episode makes them), except 64-bit ones while JAX's x64 mode is off,
  which stay numpy (so no bit is lost).

  Raises:
    FileNotFoundError: there is no file ``path``.
    ValueError: ``{path}: <problem>``: not an ``.npz``, another format, a newer version, missing arrays, bad
      step logs, or beliefs that `Belief.validate` refuses.
  """
  source = os.fspath(path)
  arrays = read_npz(source, "saved episode")
  check_format(arrays, EPISODE_FORMAT, EPISODE_VERSION, source)
  try:
    meta = json.loads(scalar_text(arrays, "meta", source))
  except ValueError as e:
    raise ValueError(f"{source}: bad meta JSON ({' '.join(str(e).split())})") from None
  if not isinstance(meta, dict) or not isinstance(meta.get("policy"), str):
    raise ValueError(f"{source}: meta must be a JSON object with a 'policy' string")
  compiles = meta.get("compiles")
  if isinstance(compiles, bool) or not isinstance(compiles, int):
    raise ValueError(f"{source}: meta 'compiles' must be an integer, got {compiles!r}")
  steps = _steps(meta, source)
  beliefs = {}
  for name in BELIEFS:
    parts = _fields(arrays, name, ("occupancy", "semantic"), source)
    try:
      beliefs[name] = Belief(parts["occupancy"], parts["semantic"]).validate(name=name)
    except ValueError as e:
      raise ValueError(f"{source}: {e}") from None
  scenes = {name: Scene(**_fields(arrays, name, SCENE_FIELDS, source)) for name in SCENES}
  present = meta.get("ground_truth", list(TRUTHS))
  truths = {
      name: GroundTruth(**_fields(arrays, name, GROUND_TRUTH_FIELDS, source)) if name in present else None
      for name in TRUTHS
  }
  return EpisodeResult(meta["policy"], steps, scenes["scene_start"], scenes["scene_end"], beliefs["belief_start"],
                       beliefs["belief"], truths["ground_truth_start"], truths["ground_truth"], compiles)
