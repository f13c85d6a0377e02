r"""Training FE-vMF (MS-MEM §III-C, Eq. 18) on the grasp data of ``msmem generate grasps`` (``msmem train fevmf``).

**Data.** One example is one scene's belief surface: ``num_points`` FPP points (`msmem_jax.data.grasp_data` with
``source="fpp"`` and ``fpp_stride``, the ``small`` data preset) with their belief features (``point_normal``,
``point_occ``, ``point_uncertainty``) and per-point labels (``q``: a ground-truth contact lies within the label
radius; ``approach``, ``baseline``, ``width`` of that contact). The inputs are built inside the jitted step by
`models.fevmf.point_features`, the function UGS uses on an episode's belief, so training and planning see one
convention. The whole dataset is loaded into memory (2048 points × 1000 scenes ≈ 0.1 GB). `runs.split_by_scene` holds
the last ``round(val_fraction · N)`` scenes by scene index out for validation (a fixed set whatever the seed).

**Loss.** `models.fevmf.fevmf_loss` (Eq. 18): the Bayesian vMF loss of a† and b† and the width's Huber loss on the
positive points, plus the Beta evidential loss of q† on every valid point, its KL-to-uniform weight ramped up over
``kl_ramp_steps`` to ``kl_max``. Validation batches report the same terms and, of the points with E[q] ≥ ½, the
precision against q† (``val_precision``), the recall of the positives (``val_recall``), the mean cosine of the
predicted approach and baseline with the labels on positives (``val_cos_approach``, ``val_cos_baseline``) and the
width's mean absolute error in metres (``val_width_error``).

**Augmentation** (training batches only, a batch's ``augment`` flag): a rotation about the vertical axis through
the grid's centre by an angle uniform in ±``rotation_deg``, a mirror x → −x with probability ``mirror`` (the shelf
is symmetric about its mid-plane) and N(0, ``jitter``) metres of noise on the positions. Points, normals,
approaches and baselines are transformed together; the grid coordinates follow the moved points. Large rotations
are not used: the shelf opens only to the front, so an approach is not rotation invariant.

**Presets** (`FEVMF_TRAIN_PRESETS`): ``cpu`` (the `PTv3Config.cpu` backbone, ≈ 0.3 M parameters; AdamW, a higher
peak learning rate than the paper's so that a few thousand steps on a 2-core CPU suffice, cosine decay) and
``paper`` (the `PTv3Config.paper` backbone, ≈ 46 M; AdamW at the paper's 1e-4 with cosine decay, for a GPU).

**The run's folder** is `loop.fit`'s (``checkpoints/``, ``metrics.jsonl``, ``curves.png``) with ``config.json``
(model, training config, data, commands) beside it; every checkpoint's own ``config.json`` is
`models.fevmf.model_config` (``model: "FEVMF"``, the `FEVMFConfig`, the grid), which `models.fevmf.load_fevmf`
reads. ``resume=True`` continues exactly where the newest checkpoint left off (`loop.fit`).

This module does not import `msmem_jax.data` (the simulator side): `train_fevmf` takes the loaded arrays, or a
folder and a reader (``open_dataset=msmem_jax.data.shards.ShardedDataset``, which ``msmem train fevmf`` passes).
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from msmem_jax.geometry.grid import GridSpec
from msmem_jax.models.fevmf import FEVMF, FEVMFConfig, fevmf_loss, model_config, point_features
from msmem_jax.models.ptv3 import PTv3Config, parameter_count
from msmem_jax.train.loop import ArrayBatches, FitResult, TrainConfig, fit
from msmem_jax.train.runs import (RUN_CONFIG_NAME, check_run_args, preset_fields, record_run, split_by_scene,
                                  start_run, train_command)

__all__ = [
    "EXAMPLE_KEYS", "FEVMF_TRAIN_PRESETS", "FEVMFLoss", "FEVMFTrainConfig", "FlaggedBatches", "RUN_CONFIG_NAME",
    "SUMMARY_METRICS", "augment", "check_arrays", "dataset_grid", "train_fevmf"
]

#: What training reads of an example.
EXAMPLE_KEYS = ("points", "point_mask", "point_normal", "point_occ", "point_uncertainty", "q", "approach", "baseline",
                "width")
#: The metrics ``msmem train fevmf`` prints at the end (`runs.run_summary`).
SUMMARY_METRICS = ("precision", "recall", "cos_approach", "cos_baseline", "width_error")

#: The presets: top-level fields of `FEVMFTrainConfig`, ``train`` those of its `TrainConfig`.
FEVMF_TRAIN_PRESETS: dict[str, dict[str, Any]] = {
    "cpu":
        dict(model="cpu",
             train=dict(learning_rate=1e-3, weight_decay=1e-4, warmup_steps=100, total_steps=3000, final_lr_fraction=0.02,
                        clip_norm=1.0, batch_size=4, eval_every=250, eval_batches=12, log_every=25,
                        checkpoint_every=100, keep_checkpoints=3)),
    "paper":
        dict(model="paper",
             train=dict(learning_rate=1e-4, weight_decay=1e-2, warmup_steps=1000, total_steps=100_000,
                        final_lr_fraction=0.01, clip_norm=1.0, batch_size=16, eval_every=2000, eval_batches=20,
                        log_every=100, checkpoint_every=1000, keep_checkpoints=3)),
}


# ------------------------------------------------------------------------------------------------------ config
@dataclasses.dataclass(frozen=True)
class FEVMFTrainConfig:
  """How FE-vMF is trained (hashable). Build one with `preset`.

  Attributes:
    name: the preset it came from (``"custom"`` otherwise).
    model: the backbone: ``"cpu"`` (`PTv3Config.cpu`) or ``"paper"`` (`PTv3Config.paper`).
    rotation_deg: augmentation: rotation about the vertical axis, uniform in ± this (degrees).
    mirror: augmentation: probability of the mirror x → −x.
    jitter: augmentation: standard deviation of the position noise (metres).
    kl_max: final weight of the evidential loss's KL to the uniform Beta.
    kl_ramp_steps: optimiser steps of that weight's linear ramp.
    train: the generic loop's `TrainConfig`.
  """

  name: str = "custom"
  model: str = "cpu"
  rotation_deg: float = 10.0
  mirror: float = 0.5
  jitter: float = 0.002
  kl_max: float = 1.0
  kl_ramp_steps: int = 1000
  train: TrainConfig = TrainConfig()

  def __post_init__(self):
    if self.model not in ("cpu", "paper"):
      raise ValueError(f"FEVMFTrainConfig.model must be 'cpu' or 'paper', got {self.model!r}")
    for name in ("rotation_deg", "jitter", "kl_max"):
      v = getattr(self, name)
      if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise ValueError(f"FEVMFTrainConfig.{name} must be a finite number >= 0, got {v!r}")
    if isinstance(self.mirror, bool) or not isinstance(self.mirror, (int, float)) or not 0 <= self.mirror <= 1:
      raise ValueError(f"FEVMFTrainConfig.mirror must be a probability in [0, 1], got {self.mirror!r}")
    if isinstance(self.kl_ramp_steps, bool) or not isinstance(self.kl_ramp_steps, int) or self.kl_ramp_steps < 1:
      raise ValueError(f"FEVMFTrainConfig.kl_ramp_steps must be a positive integer, got {self.kl_ramp_steps!r}")
    if not isinstance(self.train, TrainConfig):
      raise ValueError(f"FEVMFTrainConfig.train must be a TrainConfig, got {type(self.train).__name__}")

  @classmethod
  def preset(cls, name: str, **overrides) -> "FEVMFTrainConfig":
    """The preset ``name`` (`FEVMF_TRAIN_PRESETS`), with ``overrides`` of its fields or, by their names, of its
    `TrainConfig` (``preset("cpu", total_steps=40, progress=False)``).

    Raises:
      ValueError: an unknown preset or field, or a bad value.
    """
    return cls(**preset_fields(cls, FEVMF_TRAIN_PRESETS, name, overrides, "FE-vMF training"))

  def network(self) -> FEVMFConfig:
    """The `FEVMFConfig` of the chosen backbone."""
    backbone = PTv3Config.cpu() if self.model == "cpu" else PTv3Config.paper()
    return FEVMFConfig(backbone=backbone)

  def to_dict(self) -> dict:
    return dataclasses.asdict(self)


# -------------------------------------------------------------------------------------------------------- data
def dataset_grid(record: Mapping) -> GridSpec:
  """The `GridSpec` of a grasp dataset's config record (``record["data"]["grid"]``: a grid preset name).

  Raises:
    ValueError: not a grasp dataset's record.
  """
  try:
    grid = record["data"]["grid"]
  except (KeyError, TypeError):
    raise ValueError("dataset: not a grasp dataset's config record (msmem_jax.data.grasp_data), no data.grid") from None
  return GridSpec.from_dict(grid) if isinstance(grid, Mapping) else GridSpec.preset(grid)


def check_arrays(arrays: Mapping[str, np.ndarray]) -> int:
  """The number of examples of the loaded ``arrays`` (`EXAMPLE_KEYS` and ``scene_index``).

  Raises:
    ValueError: a key is missing (the message says which data job makes them) or the shapes disagree.
  """
  missing = [k for k in EXAMPLE_KEYS + ("scene_index",) if k not in arrays]
  if missing:
    raise ValueError(f"the grasp data lack {missing}: FE-vMF trains on the belief features of source='fpp' data with "
                     f"fpp_stride (msmem generate grasps --preset small)")
  n, p = np.shape(arrays["points"])[:2]
  for k in EXAMPLE_KEYS:
    if np.shape(arrays[k])[:2] != (n, p):
      raise ValueError(f"grasp data: {k} has shape {np.shape(arrays[k])}, expected ({n}, {p}, ...)")
  return int(n)


@dataclasses.dataclass(frozen=True, eq=False)
class FlaggedBatches:
  """`loop.ArrayBatches` whose batches also carry ``augment`` (True: the loss augments them)."""

  batches: ArrayBatches
  augment: bool

  @property
  def steps_per_epoch(self) -> int:
    return self.batches.steps_per_epoch

  @property
  def batch_size(self) -> int:
    return self.batches.batch_size

  def __call__(self, epoch: int, index: int):
    return dict(self.batches(epoch, index), augment=np.bool_(self.augment))


# ------------------------------------------------------------------------------------------------- augmentation
def augment(batch: Mapping, key, grid: GridSpec, rotation_deg: float, mirror: float, jitter: float) -> dict:
  """``batch`` with one random rigid transform per example (module docstring): ``points``, ``point_normal``,
  ``approach`` and ``baseline`` transformed, the rest unchanged."""
  pts = jnp.asarray(batch["points"], jnp.float32)
  b = pts.shape[0]
  k_rot, k_mir, k_jit = jax.random.split(key, 3)
  theta = jnp.deg2rad(rotation_deg) * jax.random.uniform(k_rot, (b,), minval=-1.0, maxval=1.0)
  flip = jnp.where(jax.random.uniform(k_mir, (b,)) < mirror, -1.0, 1.0)
  c, s = jnp.cos(theta), jnp.sin(theta)
  zero, one = jnp.zeros_like(c), jnp.ones_like(c)
  rot = jnp.stack([jnp.stack([c, -s, zero], -1), jnp.stack([s, c, zero], -1), jnp.stack([zero, zero, one], -1)], -2)
  rot = rot * jnp.stack([flip, one, one], -1)[:, None, :]  # R · diag(flip, 1, 1): mirror x, then rotate
  centre = jnp.asarray(grid.lower + 0.5 * grid.extent, jnp.float32)
  apply = lambda v: jnp.einsum("bij,bnj->bni", rot, jnp.asarray(v, jnp.float32))  # noqa: E731
  out = dict(batch)
  out["points"] = centre + apply(pts - centre) + jitter * jax.random.normal(k_jit, pts.shape)
  for k in ("point_normal", "approach", "baseline"):
    out[k] = apply(batch[k])
  return out


# --------------------------------------------------------------------------------------------------------- loss
@dataclasses.dataclass(frozen=True)
class FEVMFLoss:
  """The loss of `loop.fit`: Eq. 18 on a batch (module docstring), augmented when the batch's flag says so."""

  grid: GridSpec
  config: FEVMFTrainConfig

  def inputs(self, batch):
    """``(grid_coord, features, valid)`` of a batch (`point_features`)."""
    valid = jnp.asarray(batch["point_mask"], bool)
    coord, feats = point_features(batch["points"], batch["point_normal"], batch["point_occ"],
                                  batch["point_uncertainty"], valid, self.grid)
    return coord, feats, valid

  def __call__(self, model: FEVMF, batch, step, rng):
    if not isinstance(model, FEVMF):
      raise ValueError(f"model must be an FEVMF, got {type(model).__name__}")
    cfg = self.config
    on = jnp.asarray(batch.get("augment", False), bool)
    moved = augment(batch, rng, self.grid, cfg.rotation_deg, cfg.mirror, cfg.jitter)
    batch = {k: jnp.where(on, moved[k], jnp.asarray(batch[k])) if k in moved and k != "augment" else batch[k]
             for k in batch}
    coord, feats, valid = self.inputs(batch)
    pred = model(coord, feats, valid)
    q = jnp.asarray(batch["q"], bool) & valid
    loss, parts = fevmf_loss(pred, q, batch["approach"], batch["baseline"], batch["width"], valid, step,
                             model.config, k_max=cfg.kl_max, ramp_steps=cfg.kl_ramp_steps)
    pos = q
    said = (pred.affordance >= 0.5) & valid
    n_pos = jnp.maximum(jnp.sum(pos), 1)
    metrics = dict(parts)
    metrics.update(
        precision=jnp.sum(said & pos) / jnp.maximum(jnp.sum(said), 1),
        recall=jnp.sum(said & pos) / n_pos,
        positive_fraction=jnp.sum(pos) / jnp.maximum(jnp.sum(valid), 1),
        cos_approach=jnp.sum(jnp.where(pos, jnp.sum(pred.mu_a * batch["approach"], -1), 0.0)) / n_pos,
        cos_baseline=jnp.sum(jnp.where(pos, jnp.sum(pred.mu_b * batch["baseline"], -1), 0.0)) / n_pos,
        width_error=jnp.sum(jnp.where(pos, jnp.abs(pred.width - batch["width"]), 0.0)) / n_pos,
        affordance_positive=jnp.sum(jnp.where(pos, pred.affordance, 0.0)) / n_pos,
        affordance_negative=jnp.sum(jnp.where(valid & ~pos, pred.affordance, 0.0)) / jnp.maximum(
            jnp.sum(valid & ~pos), 1))
    return loss, metrics


# -------------------------------------------------------------------------------------------------------- train
def _load(data, open_dataset) -> tuple[dict, dict, str | None, Any]:
  """``(arrays, record, folder, seed)`` of the ``data`` argument of `train_fevmf`."""
  if isinstance(data, (str, os.PathLike)):
    folder = os.path.abspath(os.fspath(data))
    if not os.path.isdir(folder):
      raise FileNotFoundError(f"{folder}: no such dataset folder (make one with msmem generate grasps --preset small "
                              f"--out DIR)")
    if open_dataset is None:
      raise ValueError("a dataset folder needs open_dataset=msmem_jax.data.shards.ShardedDataset (msmem_jax.train "
                       "does not import the data side), or pass the loaded arrays and record")
    ds = open_dataset(folder)
    if ds.manifest.get("name") != "msmem_grasp_data":
      raise ValueError(f"{folder} holds {ds.manifest.get('name')!r}, not an msmem_grasp_data dataset (msmem generate "
                       f"grasps)")
    arrays = ds.load()
    return {k: arrays[k] for k in EXAMPLE_KEYS + ("scene_index",) if k in arrays}, ds.config, folder, \
        ds.manifest.get("seed")
  if not (isinstance(data, tuple) and len(data) == 2 and isinstance(data[0], Mapping)):
    raise ValueError("data must be a dataset folder or (arrays, config record)")
  return dict(data[0]), dict(data[1]), None, None


def train_fevmf(data, out_dir: str | os.PathLike, preset: str | FEVMFTrainConfig = "cpu", *, resume: bool = False,
                steps: int | None = None, val_fraction: float = 0.1, seed: int = 0,
                open_dataset: Callable[[str], Any] | None = None, progress: bool | None = None,
                command: str | None = None) -> FitResult:
  """Train FE-vMF on grasp data with the generic loop (`loop.fit`); the run goes to ``out_dir``.

  Args:
    data: a dataset folder (opened with ``open_dataset``), or ``(arrays, record)``: the loaded `EXAMPLE_KEYS` and
      ``scene_index`` arrays and the dataset's config record (its ``data.grid`` names the grid).
    out_dir: the run's folder (module docstring).
    preset: an `FEVMFTrainConfig` or the name of one of its presets.
    resume: continue the run in ``out_dir`` from its newest checkpoint (start afresh if it has none).
    steps: stop after this global step (checkpointed; ``resume`` continues from it); None: the preset's
      ``total_steps``. The schedule is the preset's either way.
    val_fraction: the fraction of scenes held out for validation (`runs.split_by_scene`; 0: none).
    seed: the seed of the weights, the data order and the augmentation.
    open_dataset: ``folder → dataset`` (`msmem_jax.data.shards.ShardedDataset`) for a folder ``data``.
    progress: override the config's progress bar.
    command: the command line recorded in ``config.json`` (default: the equivalent ``msmem train fevmf``).

  Raises:
    FileNotFoundError: ``data`` is a folder that does not exist.
    ValueError: ``out_dir`` holds a run and ``resume`` is False; a resume with another config; data without the
      belief features; bad arguments; the errors of `loop.fit`.
  """
  config = preset if isinstance(preset, FEVMFTrainConfig) else FEVMFTrainConfig.preset(preset)
  check_run_args(seed, steps)
  config, out_dir = start_run(config, seed, progress, out_dir, resume)
  train_cfg = config.train
  arrays, record, data_dir, data_seed = _load(data, open_dataset)
  n = check_arrays(arrays)
  grid = dataset_grid(record)
  train_idx, val_idx = split_by_scene(arrays["scene_index"], val_fraction)
  bs = train_cfg.batch_size
  if len(train_idx) < bs:
    raise ValueError(f"{len(train_idx)} training scenes, fewer than the batch size {bs} (preset {config.name!r})")
  take = lambda idx: {k: np.asarray(arrays[k])[idx] for k in EXAMPLE_KEYS}  # noqa: E731
  train_src = FlaggedBatches(ArrayBatches(take(train_idx), bs, seed=int(seed)), augment=True)
  val_src = None
  if len(val_idx):
    val_src = FlaggedBatches(ArrayBatches(take(val_idx), min(bs, len(val_idx)), shuffle=False), augment=False)

  net = config.network()
  module = FEVMF(net, rngs=nnx.Rngs(int(seed)))
  graphdef, params = nnx.split(module, nnx.Param)
  mconfig = model_config(net, grid)
  rec = dict(model=mconfig, training=config.to_dict(),
             data=dict(folder=data_dir, seed=data_seed, scenes=n, train_scenes=int(len(train_idx)),
                       val_scenes=int(len(val_idx)), val_fraction=float(val_fraction),
                       points=int(np.shape(arrays["points"])[1]),
                       positive_fraction=float(np.mean(np.asarray(arrays["q"])[np.asarray(arrays["point_mask"])]))),
             parameters=parameter_count(module))
  if command is None and isinstance(preset, str):
    command = train_command("fevmf", data_dir if data_dir is not None else "DIR", out_dir, preset, resume, steps,
                            val_fraction, seed)
  elif command is None:
    command = (f"python: msmem_jax.train.grasp.train_fevmf({data_dir!r}, {out_dir!r}, <the FEVMFTrainConfig under "
               f"'training'>, resume={bool(resume)}, steps={steps}, val_fraction={float(val_fraction)!r}, "
               f"seed={int(seed)})")
  record_run(out_dir, rec, command, resume, "training")
  loss_fn = FEVMFLoss(grid, config)
  return fit(graphdef, params, loss_fn, train_src, train_cfg, workdir=out_dir, model_config=mconfig, val=val_src,
             resume=resume, max_steps=steps)
