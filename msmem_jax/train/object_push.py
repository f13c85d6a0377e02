r"""Training of the object-level σ_p (`models.object_push`): ``msmem train push-objects``.

**Data.** A push dataset of ``msmem generate actions --skill push`` (the same examples as the per-voxel σ_p;
its split by scene, `train.action.select_examples`). `build_arrays` turns each example into the network's
inputs and targets once, up front: the object tokens and mask (`models.object_push.object_push_features`) and
the per-object motion targets (`models.object_push.motion_targets`). With ``mirror`` every training example
also appears mirrored about the grid's x mid-plane (the shelf is symmetric): belief and swept volume flipped
along x, push end points and object positions mirrored, yaw changes negated — the features and targets are
those of the mirrored example, computed by the same functions.

**Loss** (`object_push_loss`), over the objects matched to a scene object: the binary cross-entropy of the move
logit against ``moved``, plus, over the objects that moved, the Huber loss (δ = 1 cm) of the displacement
along ``u`` and ``v`` in centimetres and of the yaw change in units of ``turn_unit`` radians, weighted by
``motion_weight``. Metrics: ``move_accuracy``, ``displacement_cm`` (mean error norm over moved objects).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shlex
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from msmem_jax.belief import Belief
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.models import object_push as OP
from msmem_jax.models._config import jsonable
from msmem_jax.train.action import data_spec, select_examples
from msmem_jax.train.loop import ArrayBatches, FitResult, TrainConfig, fit
from msmem_jax.train.runs import check_run_args, open_data, preset_fields, record_run, start_run

logger = logging.getLogger(__name__)

__all__ = ["ARRAY_KEYS", "LossConfig", "OBJECT_PUSH_PRESETS", "ObjectPushTrainConfig", "build_arrays", "mirror_example",
           "model_config", "object_push_loss", "train_object_push"]

#: Keys of `build_arrays`' result (one leading example axis).
ARRAY_KEYS = ("tokens", "mask", "motion", "moved", "matched")
#: Example keys `build_arrays` reads.
EXAMPLE_KEYS = ("occupancy", "semantic", "swept", "start_xy", "end_xy", "scene_pos", "scene_quat", "after_pos",
                "after_quat", "scene_valid")


@dataclasses.dataclass(frozen=True)
class LossConfig:
  """Weights of `object_push_loss`: ``motion_weight`` (the motion term beside the move term), ``huber_cm`` (the
  Huber δ in cm)) and ``turn_unit`` (radians per unit of the yaw term)."""

  motion_weight: float = 1.0
  huber_cm: float = 1.0
  turn_unit: float = 0.1


def mirror_example(example: Mapping[str, np.ndarray], grid: GridSpec) -> dict[str, np.ndarray]:
  """The example mirrored about the grid's x mid-plane (module docstring, "Data")."""
  cx = float(grid.origin[0] + grid.extent[0] / 2)
  out = dict(example)
  for key in ("occupancy", "semantic", "swept"):
    out[key] = np.flip(np.asarray(example[key]), axis=0)
  for key in ("start_xy", "end_xy"):
    p = np.array(example[key], np.float32)
    p[0] = 2 * cx - p[0]
    out[key] = p
  for key in ("scene_pos", "after_pos"):
    p = np.array(example[key], np.float32)
    p[:, 0] = 2 * cx - p[:, 0]
    out[key] = p
  for key in ("scene_quat", "after_quat"):  # the reflection x → −x maps a rotation's (w, x, y, z) to (w, x, −y, −z)
    q = np.array(example[key], np.float32)
    q[:, 2:] *= -1
    out[key] = q
  return out


def build_arrays(dataset, indices, grid: GridSpec, config: OP.ObjectPushConfig, mirror: bool = False,
                 progress: bool = False) -> dict[str, np.ndarray]:
  """Inputs and targets (`ARRAY_KEYS`) of the examples ``indices`` of ``dataset`` (with ``mirror`` also their
  mirror images, after all originals)."""
  feats = jax.jit(lambda b, s, e, sw: OP.object_push_features(b, s, e, sw, grid, config))
  rows: dict[str, list] = {k: [] for k in ARRAY_KEYS}
  examples = [(int(i), False) for i in indices] + ([(int(i), True) for i in indices] if mirror else [])
  it = examples
  if progress:
    from tqdm import tqdm  # pylint: disable=import-outside-toplevel

    it = tqdm(examples, desc="object push arrays", unit="ex")
  for i, flip in it:
    ex = dataset.example(i, list(EXAMPLE_KEYS))
    if flip:
      ex = mirror_example(ex, grid)
    belief = Belief(jnp.asarray(ex["occupancy"], jnp.float32), jnp.asarray(ex["semantic"], jnp.float32))
    comps, tokens = feats(belief, jnp.asarray(ex["start_xy"]), jnp.asarray(ex["end_xy"]), jnp.asarray(ex["swept"]))
    motion, moved, matched = OP.motion_targets(comps, ex, ex["start_xy"], ex["end_xy"], grid, config)
    for k, v in zip(ARRAY_KEYS, (tokens, comps.mask, motion, moved, matched)):
      rows[k].append(np.asarray(v))
  return {k: np.stack(v) for k, v in rows.items()}


def object_push_loss(model, batch: Mapping[str, Any], loss: LossConfig = LossConfig()):
  """``(loss, metrics)`` of a batch (module docstring, "Loss")."""
  out = model(batch["tokens"], batch["mask"])
  matched = batch["matched"] & batch["mask"]
  moved = batch["moved"] & matched
  w = matched.astype(jnp.float32)
  wm = moved.astype(jnp.float32)
  logit = out[..., 0]
  bce = optax.sigmoid_binary_cross_entropy(logit, batch["moved"].astype(jnp.float32))
  move_term = jnp.sum(bce * w) / jnp.maximum(jnp.sum(w), 1.0)
  err_cm = (out[..., 1:3] - batch["motion"][..., :2]) * 100.0
  turn = (out[..., 3] - batch["motion"][..., 2]) / loss.turn_unit
  hub = (optax.huber_loss(err_cm, delta=loss.huber_cm).sum(-1) + optax.huber_loss(turn, delta=1.0)) / 3.0
  motion_term = jnp.sum(hub * wm) / jnp.maximum(jnp.sum(wm), 1.0)
  total = move_term + loss.motion_weight * motion_term
  acc = jnp.sum(((logit > 0) == batch["moved"]) * w) / jnp.maximum(jnp.sum(w), 1.0)
  disp = jnp.sum(jnp.linalg.norm(err_cm, axis=-1) * wm) / jnp.maximum(jnp.sum(wm), 1.0)
  return total, dict(move_loss=move_term, motion_loss=motion_term, move_accuracy=acc, displacement_cm=disp)


#: Training presets: ``cpu`` (what ships; ≈ 1 min on a 2-core CPU after the ≈ 1 min of array building) and
#: ``gpu`` (wider, longer).
OBJECT_PUSH_PRESETS: dict[str, dict[str, Any]] = {
    "cpu": dict(network=dict(width=64, depth=2), train=dict(learning_rate=1e-3, weight_decay=1e-4, warmup_steps=200,
                                                            total_steps=3000, batch_size=32, eval_every=500,
                                                            log_every=100, checkpoint_every=500)),
    "gpu": dict(network=dict(width=128, depth=4), train=dict(learning_rate=5e-4, weight_decay=1e-3,
                                                             warmup_steps=500, total_steps=20_000, batch_size=128,
                                                             eval_every=1000, log_every=200,
                                                             checkpoint_every=2000)),
}


@dataclasses.dataclass(frozen=True)
class ObjectPushTrainConfig:
  """A training job of the object-level σ_p.

  Attributes:
    name: the preset's name (or ``"custom"``).
    network: `models.object_push.ObjectPushConfig` fields (the grid and class count come from the data).
    loss: the `LossConfig`.
    mirror: add the x-mirrored training examples (module docstring).
    train: the loop's `TrainConfig`.
  """

  name: str = "cpu"
  network: Mapping[str, Any] = dataclasses.field(default_factory=dict)
  loss: LossConfig = LossConfig()
  mirror: bool = True
  train: TrainConfig = TrainConfig()

  @classmethod
  def preset(cls, name: str, **overrides) -> "ObjectPushTrainConfig":
    """The preset ``name`` of `OBJECT_PUSH_PRESETS` with ``overrides`` of its fields or its `TrainConfig`'s.

    Raises:
      ValueError: an unknown preset or field.
    """
    fields = preset_fields(cls, OBJECT_PUSH_PRESETS, name, overrides, "object push training")
    return cls(**fields)

  def to_dict(self) -> dict:
    return jsonable(dataclasses.asdict(self))


def model_config(net: OP.ObjectPushConfig, grid: GridSpec) -> dict:
  """The checkpoints' ``config.json``: the model name, its config and its grid (`models.object_push.load_object_push`
  reads it back)."""
  return {"model": OP.CHECKPOINT_MODEL, "object_push": net.to_dict(), "grid": grid.to_dict()}


def _split(datasets, val_fraction: float):
  """Per dataset ``(train, val)`` example indices (each dataset split by its own scenes) and the counts."""
  parts, counts = [], []
  for ds in datasets:
    tr, va, c = select_examples(ds, "push", val_fraction)
    parts.append((tr, va))
    counts.append(c)
  return parts, counts


def train_object_push(data: str | Sequence[str] | Any, out_dir: str | os.PathLike, preset: str | ObjectPushTrainConfig = "cpu",
                      *, steps: int | None = None, resume: bool = False, val_fraction: float = 0.1, seed: int = 0,
                      open_dataset: Callable[[str], Any] | None = None, progress: bool | None = None,
                      command: str | None = None) -> FitResult:
  """Train the object-level σ_p on one or more push datasets with the generic loop (`loop.fit`).

  Args:
    data: a push dataset (or its folder, opened with ``open_dataset``), or a list of them (same grid and
      classes); each is split by its own scenes (`train.action.select_examples`) and the parts are joined.
    out_dir: the run's folder (``config.json``, ``checkpoints/``, ``metrics.jsonl``, ``curves.png``).
    preset: an `ObjectPushTrainConfig` or the name of one of `OBJECT_PUSH_PRESETS`.
    steps: stop after this global step (checkpointed; ``resume`` goes on from it); None: the preset's total.
    resume: continue the run in ``out_dir`` from its newest checkpoint.
    val_fraction: the fraction of each dataset's scenes held out for validation (0: none).
    seed: the seed of the weights and of the batch order.
    open_dataset: ``folder → dataset`` (``msmem_jax.data.action_data.ActionDataset``).
    progress: override the config's progress bar.
    command: the command line recorded in ``config.json``.

  Raises:
    FileNotFoundError: a data folder that does not exist.
    ValueError: not push data; datasets of different grids or classes; ``out_dir`` holds a run and ``resume`` is
      False; a resume with another config; the errors of `loop.fit`.
  """
  from flax import nnx  # pylint: disable=import-outside-toplevel

  config = preset if isinstance(preset, ObjectPushTrainConfig) else ObjectPushTrainConfig.preset(preset)
  check_run_args(seed, steps)
  config, out_dir = start_run(config, seed, progress, out_dir, resume)
  items = list(data) if isinstance(data, (list, tuple)) else [data]
  if not items:
    raise ValueError("data: no dataset given")
  opened = [open_data(d, open_dataset, "msmem generate actions --skill push", "msmem_jax.data.action_data.ActionDataset",
                      "dataset") for d in items]
  datasets = [d for d, _ in opened]
  specs = [data_spec(d) for d in datasets]
  for spec, (_, folder) in zip(specs, opened):
    if spec["skill"] != "push":
      raise ValueError(f"{folder or 'a dataset'} holds {spec['skill']} examples, not push ones")
    if spec["grid"] != specs[0]["grid"] or spec["n_classes"] != specs[0]["n_classes"]:
      raise ValueError("the datasets differ in grid or classes; train on datasets of one preset")
  grid = specs[0]["grid"]
  net = OP.ObjectPushConfig(**dict(config.network), n_classes=int(specs[0]["n_classes"]))
  parts, counts = _split(datasets, val_fraction)
  show = config.train.progress
  train = [build_arrays(ds, tr, grid, net, mirror=config.mirror, progress=show) for ds, (tr, _) in zip(datasets, parts)]
  train = {k: np.concatenate([t[k] for t in train]) for k in ARRAY_KEYS}
  vals = [build_arrays(ds, va, grid, net, progress=show) for ds, (_, va) in zip(datasets, parts) if len(va)]
  bs = config.train.batch_size
  if len(train["tokens"]) < bs:
    raise ValueError(f"{len(train['tokens'])} training examples, fewer than the batch size {bs}")
  train_src = ArrayBatches(train, bs, seed=int(seed))
  val_src = None
  if vals:
    val = {k: np.concatenate([v[k] for v in vals]) for k in ARRAY_KEYS}
    val_src = ArrayBatches(val, min(bs, len(val["tokens"])), shuffle=False)
  module = OP.ObjectPushNet(net, rngs=nnx.Rngs(int(seed)))
  graphdef, params = nnx.split(module, nnx.Param)
  mconfig = model_config(net, grid)
  folders = [f for _, f in opened]
  record = dict(model=mconfig, training=config.to_dict(),
                data=dict(folders=folders, seeds=[getattr(d, "seed", None) for d in datasets], skill="push",
                          val_fraction=float(val_fraction), counts=counts,
                          train_examples=int(len(train["tokens"])),
                          val_examples=0 if val_src is None else int(val_src.num_examples)),
                parameters=int(sum(np.size(x) for x in jax.tree.leaves(params))))
  if command is None:
    argv = ["msmem", "train", "push-objects"]
    for f in folders:
      argv += ["--data", str(f or "DIR")]
    argv += ["--out", str(out_dir), "--preset", config.name, "--seed", str(seed), "--val-fraction",
             repr(float(val_fraction))]
    argv += (["--steps", str(steps)] if steps is not None else []) + (["--resume"] if resume else [])
    command = shlex.join(argv)
  record_run(out_dir, record, command, resume, "training")
  loss_cfg = config.loss

  def loss_fn(model, batch, step, rng):
    del step, rng
    return object_push_loss(model, batch, loss_cfg)

  return fit(graphdef, params, loss_fn, train_src, config.train, workdir=out_dir, model_config=mconfig, val=val_src,
             resume=resume, max_steps=steps)
