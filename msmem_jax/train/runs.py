"""What every network's training job shares around `loop.fit`: its presets, its arguments and start (`start_run`,
`open_data`), the scene split, the run folder's ``config.json`` (the record of the model, training and data configs
and of every command that ran the job) and the one-line summary.

`train.observation` (σ_o), `train.grasp` (FE-vMF) and `train.action` (σ_p, σ_g) call these; each keeps only what is
its own (its losses, batches and records).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import shlex
from typing import Any, Mapping, Sequence

import numpy as np

from msmem_jax.train import checkpoint as ckpt
from msmem_jax.train.loop import CHECKPOINTS_DIR, METRICS_NAME, RESUMABLE_CHANGES, FitResult, TrainConfig

__all__ = ["EpochOrder", "RUN_CONFIG_NAME", "check_run_args", "holds_run", "open_data", "preset_fields", "record_run",
           "run_summary", "split_by_scene", "start_run", "train_command", "write_json"]

#: The run folder's description (the model, training and data configs and the commands).
RUN_CONFIG_NAME = "config.json"
_TRAIN_FIELDS = {f.name for f in dataclasses.fields(TrainConfig)}


def preset_fields(cls, presets: Mapping[str, Mapping[str, Any]], name: str, overrides: Mapping[str, Any],
                  what: str) -> dict:
  """The constructor fields of the training config ``cls`` for the preset ``name`` of ``presets`` (its top-level
  fields, and its ``train`` entry as a `TrainConfig`), with ``overrides`` of ``cls``'s fields or, by their names,
  of the `TrainConfig`'s.

  Raises:
    ValueError: an unknown preset (named as ``what``) or field.
  """
  try:
    spec = presets[name]
  except KeyError:
    raise ValueError(f"unknown {what} preset {name!r}; choose one of {sorted(presets)}") from None
  own = {f.name for f in dataclasses.fields(cls)} - {"train", "name"}
  unknown = sorted(set(overrides) - own - _TRAIN_FIELDS)
  if unknown:
    raise ValueError(f"unknown {cls.__name__} / TrainConfig field(s) {unknown}")
  train = {**spec["train"], **{k: v for k, v in overrides.items() if k in _TRAIN_FIELDS and k not in own}}
  top = {k: v for k, v in spec.items() if k != "train"}
  top.update({k: v for k, v in overrides.items() if k in own})
  return dict(name=name, train=TrainConfig(**train), **top)


def check_run_args(seed, steps) -> None:
  """ValueError unless ``seed`` is a non-negative integer and ``steps`` a positive integer or None."""
  if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
    raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
  if steps is not None and (isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1):
    raise ValueError(f"steps must be a positive integer or None, got {steps!r}")


def split_by_scene(scene_index, val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
  """``(train, val)`` example indices: the last ``round(val_fraction · N)`` examples by ``scene_index`` (at least one
  when ``val_fraction > 0`` and N ≥ 2) are the validation set, a fixed set whatever the seed. Both are sorted by
  scene index.

  Raises:
    ValueError: ``val_fraction`` outside [0, 1); no training scene left.
  """
  f = val_fraction
  if isinstance(f, bool) or not isinstance(f, (int, float, np.floating)) or not 0.0 <= float(f) < 1.0:
    raise ValueError(f"val_fraction must be a number in [0, 1), got {val_fraction!r}")
  f = float(f)
  order = np.argsort(np.asarray(scene_index, np.int64), kind="stable")
  n = len(order)
  n_val = int(round(f * n))
  if f > 0 and n >= 2:
    n_val = max(n_val, 1)
  if n - n_val < 1:
    raise ValueError(f"val_fraction={f} leaves no training scene of the dataset's {n}")
  return order[:n - n_val].astype(np.int64), order[n - n_val:].astype(np.int64)


class EpochOrder:
  """The epoch order of a `loop.BatchSource` over example indices (σ_o's `observation.SequenceBatches`, σ_p / σ_g's
  `action.ActionBatches`): epoch ``e`` visits ``examples`` in the order
  ``numpy.random.default_rng((seed, e)).permutation`` (in the given order when ``shuffle`` is False) and drops the
  last partial batch, so ``(epoch, index)`` alone fixes a batch.

  A mixin for frozen dataclasses with the fields ``examples``, ``batch_size``, ``seed`` and ``shuffle``; their
  ``__post_init__`` calls `_init_order` (checks, and ``examples`` as an int64 array).
  """

  def _init_order(self, what: str, items: str = "examples") -> None:
    examples = np.asarray(self.examples, np.int64).reshape(-1)
    b = self.batch_size
    if isinstance(b, bool) or not isinstance(b, (int, np.integer)) or b < 1:
      raise ValueError(f"{what}.batch_size must be a positive integer, got {b!r}")
    if len(examples) < b:
      raise ValueError(f"{what} has {len(examples)} {items}, fewer than batch_size={b}")
    object.__setattr__(self, "examples", examples)
    object.__setattr__(self, "_order", (None, None))

  @property
  def steps_per_epoch(self) -> int:
    """Full batches per epoch."""
    return len(self.examples) // self.batch_size

  def order(self, epoch: int) -> np.ndarray:
    """The example indices in ``epoch``'s order."""
    cached_epoch, cached = self._order
    if cached_epoch != epoch:
      cached = self.examples
      if self.shuffle:
        cached = cached[np.random.default_rng((int(self.seed), int(epoch))).permutation(len(cached))]
      object.__setattr__(self, "_order", (epoch, cached))
    return cached

  def chosen(self, epoch: int, index: int) -> np.ndarray:
    """The example indices of batch ``index`` of ``epoch``.

    Raises:
      ValueError: ``index`` outside ``[0, steps_per_epoch)``.
    """
    if not 0 <= index < self.steps_per_epoch:
      raise ValueError(f"batch index {index} out of range [0, {self.steps_per_epoch})")
    return self.order(epoch)[index * self.batch_size:(index + 1) * self.batch_size]


def holds_run(out_dir: str) -> str | None:
  """What shows that ``out_dir`` already holds a run (its newest checkpoint, metrics or run config), or None."""
  found = ckpt.latest(os.path.join(out_dir, CHECKPOINTS_DIR))
  if found is not None:
    return found
  for name in (METRICS_NAME, RUN_CONFIG_NAME):
    if os.path.exists(os.path.join(out_dir, name)):
      return os.path.join(out_dir, name)
  return None


def start_run(config, seed: int, progress: bool | None, out_dir, resume: bool):
  """``(config, out_dir)`` of a training job: ``config`` (a trainer's config with a ``train`` `TrainConfig`) with the
  run's ``seed`` and, unless None, ``progress``; ``out_dir`` as a str.

  Raises:
    ValueError: ``out_dir`` already holds a run (`holds_run`) and ``resume`` is False.
  """
  train_cfg = dataclasses.replace(config.train, seed=int(seed))
  if progress is not None:
    train_cfg = dataclasses.replace(train_cfg, progress=bool(progress))
  config = dataclasses.replace(config, train=train_cfg)
  out_dir = os.fspath(out_dir)
  existing = holds_run(out_dir)
  if existing is not None and not resume:
    raise ValueError(f"{out_dir} already holds a run ({existing}): pass resume=True (--resume) to continue it, or "
                     f"choose another output folder")
  return config, out_dir


def open_data(data, open_dataset, job: str, reader: str, opened: str):
  """``(dataset, folder or None)`` of a trainer's ``data`` argument: a folder opened with ``open_dataset`` (the
  data side's reader, which `msmem_jax.train` does not import), or an opened dataset (its folder, when it has one,
  from ``dataset.data.root``).

  Args:
    job: the data job's command, for the missing-folder message (``msmem generate maps``).
    reader: the reader to pass, for the message (``msmem_jax.data.map_data.MapDataset``).
    opened: what may be passed instead, for the message (``MapDataset``).

  Raises:
    FileNotFoundError: ``data`` is a folder that does not exist.
    ValueError: a folder without ``open_dataset``.
  """
  if isinstance(data, (str, os.PathLike)):
    folder = os.path.abspath(os.fspath(data))
    if not os.path.isdir(folder):
      raise FileNotFoundError(f"{folder}: no such dataset folder (make one with {job} --out DIR)")
    if open_dataset is None:
      raise ValueError(f"a dataset folder needs open_dataset={reader} (msmem_jax.train does not import the data side), "
                       f"or pass an opened {opened}")
    return open_dataset(folder), folder
  root = getattr(getattr(data, "data", None), "root", None)
  return data, (os.path.abspath(root) if root else None)


def write_json(path: str, obj) -> None:
  """``obj`` as indented, sorted JSON, written to a temporary file and renamed."""
  tmp = f"{path}.tmp-{os.getpid()}"
  with open(tmp, "w", encoding="utf-8") as f:
    json.dump(obj, f, indent=2, sort_keys=True)
    f.write("\n")
  os.replace(tmp, path)


def train_command(model: str, data_dir, out_dir, preset, resume, steps, val_fraction, seed) -> str:
  """The ``msmem train MODEL`` command line of these arguments."""
  args = ["msmem", "train", model, "--data", str(data_dir), "--out", str(out_dir)]
  args += ["--preset", str(preset), "--seed", str(seed), "--val-fraction", repr(float(val_fraction))]
  if steps is not None:
    args += ["--steps", str(steps)]
  if resume:
    args.append("--resume")
  return shlex.join(args)


def _comparable(stored: Mapping, record: Mapping, training: str) -> dict:
  """``{part: (stored, now)}`` of the run-config parts a resume must keep: ``model``, ``training`` (the training
  config's part, without the `TrainConfig` fields that may change on resume) and ``data`` (without its folder)."""
  out = {}
  for part in ("model", training, "data"):
    a, b = (json.loads(json.dumps(r.get(part))) for r in (stored, record))
    for t in (a, b):
      if isinstance(t, dict) and part == training and isinstance(t.get("train"), dict):
        t["train"] = {n: v for n, v in t["train"].items() if n not in RESUMABLE_CHANGES}
      if isinstance(t, dict) and part == "data":
        t.pop("folder", None)
    out[part] = (a, b)
  return out


def record_run(out_dir: str, record: dict, command: str, resume: bool, training: str) -> dict:
  """Write the run folder's ``config.json``: ``record`` (``model``, ``training`` under the key ``training``,
  ``data``, …) with ``command`` (the first command of the run) and ``commands`` (every command so far, with its
  time and whether it resumed). Returns the written record.

  Raises:
    ValueError: the folder's run has a checkpoint and was made with another model, training or data config.
  """
  run_path = os.path.join(out_dir, RUN_CONFIG_NAME)
  os.makedirs(out_dir, exist_ok=True)
  history = []
  if os.path.exists(run_path):
    with open(run_path, encoding="utf-8") as f:
      stored = json.load(f)
    if ckpt.latest(os.path.join(out_dir, CHECKPOINTS_DIR)) is not None:
      diffs = [k for k, (a, b) in _comparable(stored, record, training).items() if a != b]
      if diffs:
        raise ValueError(f"{run_path}: the run was made with another {' / '.join(diffs)} config; resume it with the "
                         f"same data, preset, seed and val_fraction")
    history = list(stored.get("commands", []))
  now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
  record = dict(record, command=history[0]["command"] if history else command,
                commands=history + [dict(command=command, time=now, resume=bool(resume))])
  write_json(run_path, record)
  return record


def run_summary(result: FitResult, start_step: int = 0, metrics: Sequence[str] = ()) -> dict:
  """A one-line summary of a run: steps, the last losses and ``metrics`` (train and validation), the speed and the
  checkpoint."""
  rows = [r for r in result.rows if r["step"] > start_step]
  last = rows[-1] if rows else (result.rows[-1] if result.rows else {})
  vals = [r for r in result.rows if r.get("val_loss") is not None]
  # the first row of a session includes compilation: the speed is over the later rows
  timed = rows[1:] if len(rows) > 1 else rows
  speed = [r["samples_per_s"] for r in timed if r.get("samples_per_s")]
  out = dict(step=int(result.state.step), start_step=int(start_step), checkpoint=result.checkpoint,
             workdir=result.workdir, loss=last.get("loss"), val_loss=vals[-1]["val_loss"] if vals else None)
  for k in metrics:
    if f"train_{k}" in last:
      out[f"train_{k}"] = last[f"train_{k}"]
    if vals and f"val_{k}" in vals[-1]:
      out[f"val_{k}"] = vals[-1][f"val_{k}"]
  out["samples_per_s"] = float(np.median(speed)) if speed else None
  return out
