r"""Training the observation CNABU σ_o (mem_reference §2.4–2.6) on the view sequences of ``msmem generate maps``.

**The objective.** MEM trains σ_o *recursively*: each scene's sequence of ``V`` views starts from the uniform
prior (Beta(1, 1) per voxel, Dirichlet(1) per cell); view ``t`` is encoded (`models.observation.encode_observation`
with the model's own ``encoding``, inside the jitted step), the network maps (previous belief, view) to the new
belief, `models.losses.cnabu_loss` scores it against the scene's ground truth, and the output is the next view's
previous belief. The loss of a sequence is the mean of its ``V`` per-view losses (a `jax.lax.scan` over the
views, vmapped over the batch's scenes by the network's batch axis). Ground truth and masks: every voxel of the
grid is scored against ``occupancy`` and every top-down cell against ``class_map`` as stored (class 0 =
background is a class like any other; no region of interest).

**No gradient through the carried belief (decided).** The belief passed to the next view is
``stop_gradient``-ed, so the gradient of view ``t``'s loss reaches the weights only through step ``t``. That is
what MEM's ``update_frequency='every'`` (an optimiser step after every view) amounts to: the previous map is a
constant input of each step. It also bounds the backward pass's cost to one network application per view.
``carry_gradient=True`` back-propagates through the whole sequence instead (full BPTT, ≈ the same memory with
``remat``, more compute). Unlike MEM, one optimiser step here follows a whole sequence (the mean of its per-view
losses): V times fewer steps for the same data, each with a V-view average gradient.

**Memory and speed.** The backward pass holds every view's activations at once (a scan's residuals);
``remat=True`` (`jax.checkpoint` of a view's step) keeps only the carried beliefs and recomputes each view's forward
pass in the backward one (one more forward pass per view). The encoding of a view does not depend on the weights
and keeps nothing for the backward pass. The scan is unrolled by default (``unroll=True``): XLA's CPU backend ran
the rolled loop ≈ 3× slower (tiny preset, batch 2 × 3 views: 0.37 vs 0.12 s a gradient), at a compilation that
grows with the number of views.

Measured on a 2-core CPU shared with other jobs (load average 4–8; `loop.fit`'s ``samples_per_s``, batches of 2
scenes): tiny preset (40 × 20 × 13 grid, 4 views) ≈ 7 samples/s, 3.7 steps/s; small preset (80 × 40 × 26 grid,
10 views, no remat, ≈ 1.3 GB peak memory) 0.26–0.52 samples/s, 4–8 s a step, after ≈ 2.5 min of compilation. A
fresh small run on 144 training scenes leaves the constant-belief phase after ≈ 130 steps; at step 280 (35 min) the
training batches' occupied IoU is ≈ 0.4 (0 at step 100) and the loss 2.6 (3.7 at step 10).

**Augmentation** (MEM §2.6, on the training batches only: a batch's ``augment`` flag, False for validation):
salt noise on a fraction ``depth_noise_fraction`` of the depth pixels, N(0, ``depth_noise_std``) metres, and
a random class on a fraction ``label_noise_fraction`` of the observed top-down cells of the encoded one-hot.
MEM's random affine transform of inputs and ground truth is not done (the inputs here are camera images and the
grid is tied to the shelf's frame).

**Data.** `SequenceBatches` is the `loop.BatchSource` over a map dataset (`msmem_jax.data.map_data.MapDataset`,
or any object with its ``config``, ``len`` and ``example(i, keys)``): batch ``(epoch, index)`` is a pure function
of the source's seed, the epoch and the index. `split_scenes` holds the *last* ``round(val_fraction · N)`` scenes
by scene index (``scene_index``) out for validation: a fixed set whatever the seed, and, since the data job
alternates random and VPP sequences, one of both kinds. (A dataset that is still growing therefore moves its
split; train on complete datasets.) This module does not import `msmem_jax.data` (it would load the simulator,
docs/architecture.md): `train_observation` takes an opened dataset, or a folder and the reader
(``open_dataset=MapDataset``, which ``msmem train observation`` passes).

**The run's folder** (``out_dir``): `loop.fit`'s ``checkpoints/``, ``metrics.jsonl`` and ``curves.png``, and
``config.json``: the model (`CNABUConfig.to_dict`), the grid, camera and stride it was trained for, the
`ObservationTrainConfig`, the data (folder, seed, scenes, split) and the commands that made the run. Every
checkpoint's own ``config.json`` holds what rebuilds the module (`model_config`); `models.cnabu.LearnedPredictor.load`
reads it.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from msmem_jax.belief import uniform_prior
from msmem_jax.geometry.camera import Intrinsics
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.models.cnabu import CHECKPOINT_MODEL, CNABUConfig, ObservationCNABU, count_params
from msmem_jax.models.losses import cnabu_loss
from msmem_jax.models.observation import encode_observation
from msmem_jax.train import runs
from msmem_jax.train.loop import FitResult, TrainConfig, fit
from msmem_jax.train.runs import (RUN_CONFIG_NAME, EpochOrder, check_run_args, open_data, preset_fields, record_run,
                                  split_by_scene, start_run, train_command)

__all__ = [
    "BATCH_KEYS", "OBSERVATION_PRESETS", "ObservationLoss", "ObservationTrainConfig", "RUN_CONFIG_NAME",
    "SequenceBatches", "data_spec", "model_config", "run_summary", "split_scenes", "train_observation"
]

#: What a batch reads of an example.
BATCH_KEYS = ("depth", "labels", "poses", "occupancy", "class_map")

#: The presets' non-default fields: the top level goes to `ObservationTrainConfig`, ``train`` to its
#: `TrainConfig`. All use Adam (no weight decay) and MEM's clipping at 0.5. tiny / small are sized for a 2-core CPU
#: (module docstring, speed): batches of 2 scenes and a learning rate high enough to leave the early phase in which
#: the network outputs one constant belief everywhere within a few hundred steps (tiny, one batch overfitted: ≈ 75
#: steps at 1e-2, ≈ 150 at 3e-3, more than 200 at 1e-3). paper follows MEM: lr 1e-4 constant, 10 scenes of 10 views.
OBSERVATION_PRESETS: dict[str, dict[str, Any]] = {
    "tiny":
        dict(
            model="tiny", views=None, remat=False,
            train=dict(learning_rate=3e-3, weight_decay=0.0, warmup_steps=20, total_steps=400, final_lr_fraction=0.1,
                       clip_norm=0.5, batch_size=2, eval_every=100, eval_batches=2, log_every=10, checkpoint_every=100,
                       keep_checkpoints=2)),
    "small":
        dict(
            model="small", views=10, remat=False,
            train=dict(learning_rate=2e-3, weight_decay=0.0, warmup_steps=50, total_steps=2000, final_lr_fraction=0.1,
                       clip_norm=0.5, batch_size=2, eval_every=200, eval_batches=8, log_every=10, checkpoint_every=100,
                       keep_checkpoints=3)),
    "paper":
        dict(
            model="paper", views=10, remat=True,
            train=dict(learning_rate=1e-4, weight_decay=0.0, warmup_steps=0, total_steps=100_000, final_lr_fraction=1.0,
                       clip_norm=0.5, batch_size=10, eval_every=1000, eval_batches=10, log_every=50,
                       checkpoint_every=1000, keep_checkpoints=3)),
}


def _fraction(name: str, v, upper_open: bool = False) -> float:
  number = not isinstance(v, bool) and isinstance(v, (int, float, np.floating))
  if not number or not 0.0 <= float(v) <= 1.0 or (upper_open and float(v) == 1.0):
    raise ValueError(f"{name} must be a number in [0, 1{')' if upper_open else ']'}, got {v!r}")
  return float(v)


# ------------------------------------------------------------------------------------------------------ config
@dataclasses.dataclass(frozen=True)
class ObservationTrainConfig:
  """How σ_o is trained (hashable). Build one with `preset`.

  Attributes:
    name: the preset it came from (``"custom"`` otherwise).
    model: the `CNABUConfig.preset` name of the network (``nz`` and the classes come from the data).
    views: views per sequence: the first ``views`` of each example's (None: all of them).
    carry_gradient: back-propagate through the carried belief (module docstring; default: no).
    remat: recompute each view's forward pass in the backward pass (`jax.checkpoint`) instead of storing it.
    unroll: `jax.lax.scan`'s ``unroll`` over the views (True: all; on a CPU, XLA runs the unrolled program
      ≈ 3× faster than the rolled loop, tiny preset, at a longer compilation).
    semantic_weight: weight of the semantic head in `cnabu_loss` (MEM: 1).
    kl_max: the final KL-to-uniform weight (MEM: 1).
    kl_ramp_steps: optimiser steps of the KL weight's linear ramp (MEM: 1000).
    depth_noise_fraction: fraction of depth pixels given salt noise (MEM: 0.5 %).
    depth_noise_std: that noise's standard deviation in metres (MEM: 0.1).
    label_noise_fraction: fraction of observed top-down cells given a random class (MEM: 5 %).
    train: the generic loop's `TrainConfig` (optimizer, schedule, batch size, logging, checkpoints, seed).
  """

  name: str = "custom"
  model: str = "small"
  views: int | None = None
  carry_gradient: bool = False
  remat: bool = True
  unroll: int | bool = True
  semantic_weight: float = 1.0
  kl_max: float = 1.0
  kl_ramp_steps: int = 1000
  depth_noise_fraction: float = 0.005
  depth_noise_std: float = 0.1
  label_noise_fraction: float = 0.05
  train: TrainConfig = TrainConfig()

  def __post_init__(self):
    if not isinstance(self.name, str) or not isinstance(self.model, str):
      raise ValueError(f"ObservationTrainConfig.name and .model must be strings, got {self.name!r}, {self.model!r}")
    v = self.views
    if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1):
      raise ValueError(f"ObservationTrainConfig.views must be a positive integer or None, got {self.views!r}")
    for name in ("carry_gradient", "remat"):
      if not isinstance(getattr(self, name), bool):
        raise ValueError(f"ObservationTrainConfig.{name} must be a bool, got {getattr(self, name)!r}")
    if not isinstance(self.unroll, bool) and (not isinstance(self.unroll, int) or self.unroll < 1):
      raise ValueError(f"ObservationTrainConfig.unroll must be a bool or a positive integer, got {self.unroll!r}")
    for name in ("semantic_weight", "kl_max", "depth_noise_std"):
      v = getattr(self, name)
      if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise ValueError(f"ObservationTrainConfig.{name} must be a finite number >= 0, got {v!r}")
    if isinstance(self.kl_ramp_steps, bool) or not isinstance(self.kl_ramp_steps, int) or self.kl_ramp_steps < 1:
      raise ValueError(f"ObservationTrainConfig.kl_ramp_steps must be a positive integer, got {self.kl_ramp_steps!r}")
    for name in ("depth_noise_fraction", "label_noise_fraction"):
      _fraction(f"ObservationTrainConfig.{name}", getattr(self, name))
    if not isinstance(self.train, TrainConfig):
      raise ValueError(f"ObservationTrainConfig.train must be a TrainConfig, got {type(self.train).__name__}")

  @property
  def batch_size(self) -> int:
    """Scenes (sequences) per batch: ``train.batch_size``."""
    return self.train.batch_size

  @classmethod
  def preset(cls, name: str, **overrides) -> "ObservationTrainConfig":
    """The preset ``name`` (`OBSERVATION_PRESETS`: ``"tiny"``, ``"small"``, ``"paper"``).

    ``overrides`` replace fields of this config or, by their names, of its `TrainConfig` (e.g.
    ``preset("tiny", total_steps=40, progress=False)``).

    Raises:
      ValueError: an unknown preset or field, or a bad value.
    """
    return cls(**preset_fields(cls, OBSERVATION_PRESETS, name, overrides, "observation-training"))

  def to_dict(self) -> dict:
    """The config as JSON builtins (its `TrainConfig` nested under ``train``)."""
    return dataclasses.asdict(self)


# -------------------------------------------------------------------------------------------------------- data
def data_spec(dataset) -> dict:
  """What training needs of a map dataset's config record: its `GridSpec` (``grid``), `Intrinsics`
  (``intrinsics``), ``obs_stride``, ``num_views`` and ``n_classes`` (the library's classes + background).

  Raises:
    ValueError: the record lacks one of them.
  """
  record = getattr(dataset, "config", None)
  try:
    data = record["data"]
    return dict(grid=GridSpec.from_dict(data["grid"]), intrinsics=Intrinsics(**data["intrinsics"]),
                obs_stride=int(data["obs_stride"]), num_views=int(data["num_views"]),
                n_classes=len(record["library"]) + 1)
  except (KeyError, TypeError) as e:
    raise ValueError(f"dataset: not a map dataset's config record (msmem_jax.data.map_data), missing {e}") from None


def split_scenes(dataset, val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
  """``(train, val)`` example indices of ``dataset``: the last ``round(val_fraction · N)`` scenes by
  ``scene_index`` (at least one when ``val_fraction > 0`` and N ≥ 2) are the validation set (module docstring).

  Both are sorted by scene index.

  Raises:
    ValueError: ``val_fraction`` outside [0, 1); no training scene left.
  """
  _fraction("val_fraction", val_fraction, upper_open=True)
  scene = [int(dataset.example(i, ["scene_index"])["scene_index"]) for i in range(len(dataset))]
  return split_by_scene(scene, val_fraction)


@dataclasses.dataclass(frozen=True, eq=False)
class SequenceBatches(EpochOrder):
  """The `loop.BatchSource` of σ_o training: batches of view sequences of a map dataset, in the epoch order of
  `runs.EpochOrder` (``(epoch, index)`` alone fixes a batch).

  A batch is a dict of numpy arrays with a leading axis of ``batch_size`` scenes: ``depth`` (B, V, H, W) float32
  (NaN: no return), ``labels`` (B, V, H, W) int8, ``poses`` (B, V, 4, 4) float32, ``occupancy`` (B, nx, ny, nz)
  bool, ``class_map`` (B, nx, ny) int8, ``index`` (B,) int32 (the dataset's example indices) and ``augment`` (a
  bool scalar: `ObservationLoss` augments the batch).

  Attributes:
    dataset: a `MapDataset` (``example(i, keys)``).
    examples: the example indices it draws from (`split_scenes`).
    batch_size: scenes per batch.
    seed: the data-order seed.
    views: the first ``views`` views of each example (None: all).
    shuffle: shuffle every epoch.
    augment: the batches' ``augment`` flag.
  """

  dataset: Any
  examples: Sequence[int]
  batch_size: int
  seed: int = 0
  views: int | None = None
  shuffle: bool = True
  augment: bool = True

  def __post_init__(self):
    self._init_order("SequenceBatches", "scenes")

  def __call__(self, epoch: int, index: int) -> dict[str, np.ndarray]:
    chosen = self.chosen(epoch, index)
    items = [self.dataset.example(int(i), BATCH_KEYS) for i in chosen]
    v = self.views
    if v is not None and items[0]["depth"].shape[0] < v:
      raise ValueError(f"views={v}, but the dataset's examples have {items[0]['depth'].shape[0]} views")
    cut = slice(None) if v is None else slice(0, v)
    out = {}
    for key, dtype, per_view in (("depth", np.float32, True), ("labels", np.int8, True), ("poses", np.float32, True),
                                 ("occupancy", bool, False), ("class_map", np.int8, False)):
      out[key] = np.stack([e[key][cut] if per_view else e[key] for e in items]).astype(dtype)
    out.update(index=np.asarray(chosen, np.int32), augment=np.bool_(self.augment))
    return out


# -------------------------------------------------------------------------------------------------------- loss
@dataclasses.dataclass(frozen=True)
class ObservationLoss:
  """The recursive σ_o loss ``loss_fn(model, batch, step, rng) → (loss, metrics)`` of `loop.fit` (module
  docstring). Pure and hashable; the model is an `ObservationCNABU`, the batch a `SequenceBatches` batch.

  Metrics: ``loss``, ``occupancy_loss``, ``semantic_loss`` (means over the views), ``last_view_loss``,
  ``kl_weight``, and after the last view ``occupancy_accuracy`` (p_occ > 0.5 vs the ground truth, every voxel),
  ``occupied_iou`` (IoU of the occupied voxels), ``semantic_accuracy`` (argmax class vs ``class_map``, every cell)
  and ``object_accuracy`` (the same on the cells whose true class is an object; 0 without any).

  Attributes:
    grid: the dataset's grid (the model's ``nz`` and the ground truth's shape).
    intrinsics: the camera of the views.
    stride: the views' pixel stride (the stored images are already strided).
    semantic_weight, kl_max, kl_ramp_steps: `cnabu_loss`'s ``semantic_weight``, ``k_max``, ``ramp_steps``.
    carry_gradient: back-propagate through the carried belief.
    remat: `jax.checkpoint` each view's step.
    unroll: `jax.lax.scan`'s ``unroll`` over the views.
    depth_noise_fraction, depth_noise_std, label_noise_fraction: the augmentation (batches with ``augment``).
  """

  grid: GridSpec
  intrinsics: Intrinsics
  stride: int
  semantic_weight: float = 1.0
  kl_max: float = 1.0
  kl_ramp_steps: int = 1000
  carry_gradient: bool = False
  remat: bool = True
  unroll: int | bool = True
  depth_noise_fraction: float = 0.005
  depth_noise_std: float = 0.1
  label_noise_fraction: float = 0.05

  @classmethod
  def from_config(cls, config: ObservationTrainConfig, grid: GridSpec, intrinsics: Intrinsics,
                  stride: int) -> "ObservationLoss":
    """The loss of an `ObservationTrainConfig` on the data's grid and camera."""
    keep = ("semantic_weight", "kl_max", "kl_ramp_steps", "carry_gradient", "remat", "unroll", "depth_noise_fraction",
            "depth_noise_std", "label_noise_fraction")
    return cls(grid, intrinsics, int(stride), **{k: getattr(config, k) for k in keep})

  def augment_depth(self, depth, key, on):
    """Salt noise on a fraction of the depth pixels of one view ``(B, H, W)`` (when ``on``, the batch's flag)."""
    k_pix, k_noise = jax.random.split(jax.random.fold_in(key, 0))
    salt = (jax.random.uniform(k_pix, depth.shape) < self.depth_noise_fraction) & on
    return jnp.where(salt, depth + self.depth_noise_std * jax.random.normal(k_noise, depth.shape), depth)

  def augment_classes(self, classes, key, on):
    """A random class on a fraction of the observed cells of one view's one-hot ``(B, nx, ny, C + 1)``."""
    k_cell, k_class = jax.random.split(jax.random.fold_in(key, 1))
    n = classes.shape[-1] - 1
    observed = classes[..., n] < 0.5
    flip = (jax.random.uniform(k_cell, classes.shape[:-1]) < self.label_noise_fraction) & observed & on
    random = jax.nn.one_hot(jax.random.randint(k_class, classes.shape[:-1], 0, n), n + 1, dtype=classes.dtype)
    return jnp.where(flip[..., None], random, classes)

  def encode(self, model: ObservationCNABU, depth, labels, poses):
    """`encode_observation` of one view of every scene (B, ...) with the model's encoding config."""
    c = model.config
    one = lambda d, l, p: encode_observation(d, l, self.intrinsics, p, self.grid, c.n_classes, self.stride, c.encoding)
    return jax.vmap(one)(depth, labels, poses)

  def view_step(self, model: ObservationCNABU, occ, sem, depth, labels, poses, key, on):
    """One view of every scene: the belief ``(occ, sem)`` after it, from the previous one (augmented when
    ``on``; ``key`` is the view's)."""
    depth = self.augment_depth(jnp.asarray(depth, jnp.float32), key, on)
    obs = self.encode(model, depth, labels, poses)
    return model(occ, obs.occupied, obs.free, sem, self.augment_classes(obs.classes, key, on))

  def view_loss(self, occ, sem, batch, step):
    """`cnabu_loss` of the belief after a view against the batch's ground truth: ``(loss, metrics)``."""
    return cnabu_loss(occ, sem, batch["occupancy"], jnp.asarray(batch["class_map"], jnp.int32), step,
                      semantic_weight=self.semantic_weight, k_max=self.kl_max, ramp_steps=self.kl_ramp_steps)

  def prior(self, model: ObservationCNABU, batch_size: int):
    """The uniform prior of ``batch_size`` scenes: ``(occ (B, nx, ny, nz, 2), sem (B, nx, ny, C))``."""
    p = uniform_prior(self.grid, model.config.n_classes)
    return (jnp.broadcast_to(p.occupancy, (batch_size,) + p.occupancy.shape),
            jnp.broadcast_to(p.semantic, (batch_size,) + p.semantic.shape))

  def final_metrics(self, occ, sem, batch) -> dict:
    """The accuracies of the belief after the last view (class docstring)."""
    truth = jnp.asarray(batch["occupancy"], bool)
    pred = occ[..., 0] > occ[..., 1]
    cls = jnp.asarray(batch["class_map"], jnp.int32)
    right = jnp.argmax(sem, axis=-1) == cls
    objects = cls > 0
    union = jnp.sum(pred | truth)
    return {
        "occupancy_accuracy": jnp.mean(pred == truth),
        "occupied_iou": jnp.sum(pred & truth) / jnp.maximum(union, 1),
        "semantic_accuracy": jnp.mean(right),
        "object_accuracy": jnp.sum(right & objects) / jnp.maximum(jnp.sum(objects), 1),
    }

  def __call__(self, model: ObservationCNABU, batch, step, rng):
    if not isinstance(model, ObservationCNABU):
      raise ValueError(f"model must be an ObservationCNABU, got {type(model).__name__}")
    depth = jnp.asarray(batch["depth"])
    b, v = depth.shape[:2]
    on = jnp.asarray(batch.get("augment", False), bool)
    graphdef, params = nnx.split(model)

    def one(params, carry, xs):
      occ, sem = carry
      if not self.carry_gradient:
        occ, sem = jax.lax.stop_gradient(occ), jax.lax.stop_gradient(sem)
      d, l, p, key = xs
      occ, sem = self.view_step(nnx.merge(graphdef, params), occ, sem, d, l, p, key, on)
      loss, m = self.view_loss(occ, sem, batch, step)
      return (occ, sem), (loss, m["occupancy_loss"], m["semantic_loss"], m["kl_weight"])

    if self.remat:
      one = jax.checkpoint(one)  # prevent_cse stays on: an unrolled scan would otherwise CSE the recomputation away
    views_first = lambda a: jnp.swapaxes(jnp.asarray(a), 0, 1)
    xs = (views_first(depth), views_first(batch["labels"]), views_first(batch["poses"]), jax.random.split(rng, v))
    (occ, sem), (losses, occ_l, sem_l, kl) = jax.lax.scan(lambda c, x: one(params, c, x), self.prior(model, b), xs,
                                                          unroll=self.unroll)
    loss = jnp.mean(losses)
    metrics = {
        "loss": loss,
        "occupancy_loss": jnp.mean(occ_l),
        "semantic_loss": jnp.mean(sem_l),
        "last_view_loss": losses[-1],
        "kl_weight": kl[-1],
    }
    metrics.update(self.final_metrics(jax.lax.stop_gradient(occ), jax.lax.stop_gradient(sem), batch))
    return loss, metrics


# ------------------------------------------------------------------------------------------------------ config
def model_config(cnabu: CNABUConfig, grid: GridSpec, intrinsics: Intrinsics, stride: int) -> dict:
  """The checkpoints' ``config.json``: ``model`` (`CHECKPOINT_MODEL`), ``cnabu`` (`CNABUConfig.to_dict`, what
  `LearnedPredictor.load` rebuilds the module from) and the grid, camera and stride the network was trained for."""
  return dict(model=CHECKPOINT_MODEL, cnabu=cnabu.to_dict(), grid=grid.to_dict(), intrinsics=dataclasses.asdict(intrinsics),
              obs_stride=int(stride))


# -------------------------------------------------------------------------------------------------------- train
def train_observation(data, out_dir: str | os.PathLike, preset: str | ObservationTrainConfig = "small", *,
                      resume: bool = False, steps: int | None = None, val_fraction: float = 0.1, seed: int = 0,
                      open_dataset: Callable[[str], Any] | None = None, progress: bool | None = None,
                      command: str | None = None) -> FitResult:
  """Train σ_o on a map dataset with the generic loop (`loop.fit`); the run goes to ``out_dir``.

  Args:
    data: the dataset: a `MapDataset` (or alike: ``config``, ``len``, ``example(i, keys)``), or its folder,
      opened with ``open_dataset``.
    out_dir: the run's folder (module docstring).
    preset: an `ObservationTrainConfig` or the name of one of its presets.
    resume: continue the run in ``out_dir`` from its newest checkpoint (start afresh if it has none).
    steps: stop after this global step (its checkpoint is saved; ``resume`` continues from it); None: run to the
      preset's ``total_steps``. The schedule is the preset's either way.
    val_fraction: the fraction of scenes held out for validation (`split_scenes`; 0: none).
    seed: the seed of the weights' initialisation, the data order and the training keys.
    open_dataset: ``folder → dataset`` (``msmem_jax.data.map_data.MapDataset``) for a folder ``data``.
    progress: override the config's progress bar.
    command: the command line recorded in ``config.json`` (default: the ``msmem train observation`` command that
      does the same).

  Returns:
    `loop.fit`'s `FitResult` (``state.params`` are the trained `nnx.Param` state of the `ObservationCNABU`).

  Raises:
    FileNotFoundError: ``data`` is a folder that does not exist.
    ValueError: ``out_dir`` holds a run and ``resume`` is False; ``resume`` with another config than the run's;
      a folder ``data`` without ``open_dataset``; bad arguments; the errors of `loop.fit`.
  """
  config = preset if isinstance(preset, ObservationTrainConfig) else ObservationTrainConfig.preset(preset)
  check_run_args(seed, steps)
  _fraction("val_fraction", val_fraction, upper_open=True)
  config, out_dir = start_run(config, seed, progress, out_dir, resume)
  train_cfg = config.train
  dataset, data_dir = open_data(data, open_dataset, "msmem generate maps", "msmem_jax.data.map_data.MapDataset",
                                "MapDataset")

  spec = data_spec(dataset)
  grid, intrinsics, stride = spec["grid"], spec["intrinsics"], spec["obs_stride"]
  views = config.views if config.views is not None else spec["num_views"]
  if views > spec["num_views"]:
    raise ValueError(f"the config's views={views} exceeds the dataset's {spec['num_views']} views per scene")
  train_idx, val_idx = split_scenes(dataset, val_fraction)
  bs = config.batch_size
  if len(train_idx) < bs:
    raise ValueError(f"{len(train_idx)} training scenes, fewer than the batch size {bs} (preset {config.name!r})")
  train_src = SequenceBatches(dataset, train_idx, bs, seed=int(seed), views=views, shuffle=True, augment=True)
  val_src = None
  if len(val_idx):
    val_src = SequenceBatches(dataset, val_idx, min(bs, len(val_idx)), views=views, shuffle=False, augment=False)

  cnabu = CNABUConfig.preset(config.model, grid=grid, n_classes=spec["n_classes"])
  module = ObservationCNABU(cnabu, rngs=nnx.Rngs(int(seed)))
  graphdef, params = nnx.split(module, nnx.Param)
  mconfig = model_config(cnabu, grid, intrinsics, stride)
  record = dict(
      model=mconfig, observation=dict(config.to_dict(), views=views),
      data=dict(folder=data_dir, seed=getattr(dataset, "seed", None), scenes=len(dataset),
                train_scenes=int(len(train_idx)), val_scenes=int(len(val_idx)), val_fraction=float(val_fraction),
                views_per_scene=spec["num_views"]), parameters=count_params(module))
  if command is None and isinstance(preset, str):
    command = train_command("observation", data_dir if data_dir is not None else "DIR", out_dir, preset, resume,
                            steps, val_fraction, seed)
  elif command is None:  # no command line gives a custom config: say so
    command = (f"python: msmem_jax.train.observation.train_observation({data_dir!r}, {out_dir!r}, <the "
               f"ObservationTrainConfig under 'observation'>, resume={bool(resume)}, steps={steps}, "
               f"val_fraction={float(val_fraction)!r}, seed={int(seed)})")
  record_run(out_dir, record, command, resume, "observation")
  loss_fn = ObservationLoss.from_config(config, grid, intrinsics, stride)
  return fit(graphdef, params, loss_fn, train_src, train_cfg, workdir=out_dir, model_config=mconfig, val=val_src,
             resume=resume, max_steps=steps)


#: The metrics `run_summary` reports of a σ_o run.
SUMMARY_METRICS = ("occupancy_accuracy", "semantic_accuracy", "object_accuracy", "occupied_iou")


def run_summary(result: FitResult, start_step: int = 0, metrics: Sequence[str] = SUMMARY_METRICS) -> dict:
  """`runs.run_summary` of a σ_o run (its accuracies by default)."""
  return runs.run_summary(result, start_step, metrics)
