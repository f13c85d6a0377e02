r"""The generic training loop: one jitted AdamW step over an NNX model's traced parameters, positioned batches,
validation, JSON-lines metrics, a curves PNG and exactly resumable checkpoints.

How a network plugs in. The model is an NNX module split into its static `nnx.GraphDef` and its traced state
(the seam of `msmem_jax.models.seam`); the loss is a pure function of the rebuilt module; the data is a
`BatchSource`, a function of ``(epoch, index)``::

  from flax import nnx
  from msmem_jax import train

  net = UNet(net_config, rngs=nnx.Rngs(0))                 # any nnx.Module; net_config a dataclass
  graphdef, params, model_state = nnx.split(net, nnx.Param, ...)   # trainable | the rest (batch stats, ...)

  def loss_fn(model, batch, step, rng):                    # pure; model = nnx.merge(graphdef, params, state)
    pred = model(batch["x"], rngs=nnx.Rngs(dropout=rng))
    loss = jnp.mean((pred - batch["y"]) ** 2)
    return loss, {"mse": loss}                             # scalar loss, dict of scalar metrics

  config = train.TrainConfig(learning_rate=3e-4, total_steps=20_000, batch_size=8, seed=0)
  result = train.fit(graphdef, params, loss_fn, train.ArrayBatches(data, config.batch_size, seed=config.seed),
                     config, workdir="runs/unet", model_config=dataclasses.asdict(net_config),
                     val=train.ArrayBatches(val_data, config.batch_size, shuffle=False),
                     model_state=model_state, resume=True)
  net = nnx.merge(graphdef, result.state.params, result.state.model_state)

  # Later, from the checkpoint alone (e.g. for the planner's seam):
  path = train.latest("runs/unet/checkpoints")
  net_config = UNetConfig(**train.load_config(path))
  graphdef, params_like, _ = nnx.split(nnx.eval_shape(lambda: UNet(net_config, rngs=nnx.Rngs(0))), nnx.Param, ...)
  params = train.restore(path, {"params": params_like}, partial=True).state["params"]

What `fit` does (`TrainConfig` holds every knob):

* the optimizer is ``chain(clip_by_global_norm(clip_norm), adamw(warmup_cosine_decay_schedule(...)))``
  (`make_optimizer`); weight decay applies to leaves of rank >= 2 unless ``decay_matrices_only=False``;
* one `jax.jit` step (`make_train_step`) takes the whole `TrainState` (params, the non-trainable model state,
  optimizer state, step, key) as a traced, donated argument; the step's key is ``fold_in(state.rng, step)``;
* the batch of step ``s`` is ``train(*divmod(s, train.steps_per_epoch))``, so a resumed run reads exactly the
  batches the uninterrupted run would have read;
* every ``eval_every`` steps (and at the end) the module, put in eval mode (``model.eval()``), is scored on
  ``val``'s first ``eval_batches`` batches of epoch 0 (the held-out set; each batch ``i`` gets a fixed key);
* a metrics row every ``log_every`` steps, at evaluations and at the end is appended to
  ``workdir/metrics.jsonl``: ``step``, ``epoch``, ``loss`` and ``grad_norm`` (means over the steps since the
  previous row), ``lr`` (the last step's), ``val_loss`` (null between evaluations), ``samples_per_s`` (the
  first row of a session includes compilation), ``wall_time_s`` (summed over resumes) and the loss function's
  metrics as ``train_<name>`` / ``val_<name>``; ``workdir/curves.png`` is redrawn at every evaluation and at the
  end;
* a checkpoint every ``checkpoint_every`` steps, at ``max_steps`` and at the end, in
  ``workdir/checkpoints/step_XXXXXXXX`` (`msmem_jax.train.checkpoint`; the newest ``keep_checkpoints`` are
  kept): the `TrainState` as a dict ``{"step", "params", "model_state", "opt_state", "rng"}``, ``model_config``
  as its ``config.json``, and in its metadata the training config, the data position (``epoch``, ``index``,
  ``steps_per_epoch``, the sha256 of the last batch) and the per-step metrics not yet in a row.

``resume=True`` continues from the newest checkpoint (its config must equal ``model_config``, its training config
must match in everything that changes the trajectory, and the training source must give the same batch at the
checkpoint's position: its sha256 is in the checkpoint), drops the rows written after it from
``metrics.jsonl`` and goes on: on one machine the parameters and the metrics rows (all but ``samples_per_s`` and
``wall_time_s``) equal those of an uninterrupted run bit for bit, wherever it was stopped or killed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import time
from typing import Any, Callable, Mapping, Protocol, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from msmem_jax.train import checkpoint as ckpt

logger = logging.getLogger(__name__)

__all__ = [
    "ArrayBatches", "BatchSource", "CHECKPOINTS_DIR", "CURVES_NAME", "FitResult", "METRICS_NAME", "RestoredModule",
    "TrainConfig",
    "TrainState", "evaluate", "find_checkpoint", "fit", "init_state", "make_eval_step", "make_optimizer",
    "make_train_step", "plot_curves", "read_metrics", "restore_module", "run_folder"
]

CHECKPOINTS_DIR = "checkpoints"
METRICS_NAME = "metrics.jsonl"
CURVES_NAME = "curves.png"
#: TrainConfig fields that may change on resume: they change what is logged or kept, not the trajectory.
RESUMABLE_CHANGES = ("eval_every", "eval_batches", "log_every", "checkpoint_every", "keep_checkpoints", "progress")

LossFn = Callable[[nnx.Module, Any, jax.Array, jax.Array], tuple[jax.Array, Mapping[str, jax.Array]]]


# ------------------------------------------------------------------------------------------------------ config
@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """Every knob of `fit`.

  Attributes:
    learning_rate: the peak learning rate (reached at the end of the warmup).
    weight_decay: AdamW's decoupled weight decay.
    warmup_steps: linear warmup from 0 to ``learning_rate``.
    total_steps: the length of the run and of the cosine schedule (warmup included).
    final_lr_fraction: the learning rate at ``total_steps``, as a fraction of ``learning_rate``.
    clip_norm: gradients are clipped to this global norm.
    b1: Adam's first-moment decay.
    b2: Adam's second-moment decay.
    eps: Adam's epsilon.
    decay_matrices_only: apply weight decay only to leaves of rank >= 2 (kernels; not biases or norm scales).
    batch_size: examples per batch (the batch source makes the batches; this is checked against its
      ``batch_size`` when it has one, and used for ``samples_per_s``).
    eval_every: validate every this many steps (and at the end).
    eval_batches: validation batches per evaluation (None: the validation source's whole epoch 0).
    log_every: write a metrics row every this many steps.
    checkpoint_every: save a checkpoint every this many steps (and at the end).
    keep_checkpoints: how many of the newest checkpoints to keep.
    seed: the seed of the training key (dropout etc.) and of the validation keys.
    progress: show a tqdm progress bar.
  """

  learning_rate: float = 1e-3
  weight_decay: float = 1e-4
  warmup_steps: int = 500
  total_steps: int = 20_000
  final_lr_fraction: float = 0.01
  clip_norm: float = 1.0
  b1: float = 0.9
  b2: float = 0.999
  eps: float = 1e-8
  decay_matrices_only: bool = True
  batch_size: int = 8
  eval_every: int = 500
  eval_batches: int | None = None
  log_every: int = 50
  checkpoint_every: int = 1000
  keep_checkpoints: int = 3
  seed: int = 0
  progress: bool = True

  def __post_init__(self):
    for name in ("total_steps", "batch_size", "eval_every", "log_every", "checkpoint_every", "keep_checkpoints"):
      _check_int(f"TrainConfig.{name}", getattr(self, name), 1)
    _check_int("TrainConfig.warmup_steps", self.warmup_steps, 0)
    if self.warmup_steps >= self.total_steps:
      raise ValueError(f"warmup_steps ({self.warmup_steps}) must be < total_steps ({self.total_steps})")
    if self.eval_batches is not None:
      _check_int("TrainConfig.eval_batches", self.eval_batches, 1)
    _check_int("TrainConfig.seed", self.seed, 0)
    for name, (lo, hi, lo_open, hi_open) in _REAL_RANGES.items():
      v = getattr(self, name)
      if (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < lo or
          (lo_open and v == lo) or v > hi or (hi_open and v == hi)):
        raise ValueError(f"TrainConfig.{name} must be a finite number in {'(' if lo_open else '['}{lo}, {hi}"
                         f"{')' if hi_open else ']'}, got {v!r}")
    for name in ("decay_matrices_only", "progress"):
      if not isinstance(getattr(self, name), bool):
        raise ValueError(f"TrainConfig.{name} must be a bool, got {getattr(self, name)!r}")


#: TrainConfig's real fields: (low, high, low excluded, high excluded).
_REAL_RANGES = {
    "learning_rate": (0.0, math.inf, True, True),
    "weight_decay": (0.0, math.inf, False, True),
    "final_lr_fraction": (0.0, 1.0, False, False),
    "clip_norm": (0.0, math.inf, True, True),
    "b1": (0.0, 1.0, False, True),
    "b2": (0.0, 1.0, False, True),
    "eps": (0.0, math.inf, True, True),
}


def _check_int(name: str, value, lo: int) -> None:
  if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
    raise ValueError(f"{name} must be an integer >= {lo}, got {value!r}")


# ------------------------------------------------------------------------------------------------------ batches
class BatchSource(Protocol):
  """A deterministic, positionable batch source: ``source(epoch, index)`` is the ``index``-th batch of ``epoch``.

  The same ``(epoch, index)`` must give the same batch in every process and after every restart (derive any
  shuffling from a seed and the epoch). ``steps_per_epoch`` batches make an epoch. A ``batch_size`` attribute,
  when present, is checked against `TrainConfig.batch_size`.
  """

  steps_per_epoch: int

  def __call__(self, epoch: int, index: int) -> Any:
    ...


@dataclasses.dataclass(frozen=True, eq=False)
class ArrayBatches:
  """Batches of in-memory arrays: a pytree of arrays sharing a leading example axis.

  Epoch ``e`` visits the examples in the order ``numpy.random.default_rng((seed, e)).permutation(n)`` (or in
  order when ``shuffle`` is False) and drops the last partial batch.

  Attributes:
    arrays: a pytree of arrays with a shared leading axis of ``n >= batch_size`` examples.
    batch_size: examples per batch.
    seed: the seed of the data order.
    shuffle: shuffle every epoch.
  """

  arrays: Any
  batch_size: int
  seed: int = 0
  shuffle: bool = True

  def __post_init__(self):
    leaves = jax.tree_util.tree_leaves(self.arrays)
    if not leaves:
      raise ValueError("ArrayBatches.arrays has no arrays")
    sizes = {np.shape(x)[0] if np.ndim(x) else None for x in leaves}
    if len(sizes) != 1 or None in sizes:
      raise ValueError(f"ArrayBatches.arrays must share a leading example axis, got leading sizes "
                       f"{sorted(map(str, sizes))}")
    _check_int("ArrayBatches.batch_size", self.batch_size, 1)
    n = sizes.pop()
    if n < self.batch_size:
      raise ValueError(f"ArrayBatches has {n} examples, fewer than batch_size={self.batch_size}")
    object.__setattr__(self, "arrays", jax.tree_util.tree_map(np.asarray, self.arrays))
    object.__setattr__(self, "_n", int(n))
    object.__setattr__(self, "_order", (None, None))

  @property
  def num_examples(self) -> int:
    """The number of examples."""
    return self._n

  @property
  def steps_per_epoch(self) -> int:
    """Full batches per epoch."""
    return self._n // self.batch_size

  def order(self, epoch: int) -> np.ndarray:
    """The example order of ``epoch``."""
    cached_epoch, cached = self._order
    if cached_epoch != epoch:
      if self.shuffle:
        cached = np.random.default_rng((int(self.seed), int(epoch))).permutation(self._n)
      else:
        cached = np.arange(self._n)
      object.__setattr__(self, "_order", (epoch, cached))
    return cached

  def __call__(self, epoch: int, index: int):
    if not 0 <= index < self.steps_per_epoch:
      raise ValueError(f"batch index {index} out of range [0, {self.steps_per_epoch})")
    idx = self.order(epoch)[index * self.batch_size:(index + 1) * self.batch_size]
    return jax.tree_util.tree_map(lambda a: a[idx], self.arrays)


def _check_source(name: str, source, batch_size: int | None) -> int:
  spe = getattr(source, "steps_per_epoch", None)
  if not callable(source) or isinstance(spe, bool) or not isinstance(spe, (int, np.integer)) or spe < 1:
    raise ValueError(f"{name} must be a BatchSource: callable as {name}(epoch, index) with steps_per_epoch >= 1 "
                     f"(got {type(source).__name__} with steps_per_epoch={spe!r})")
  own = getattr(source, "batch_size", None)
  if batch_size is not None and own is not None and int(own) != batch_size:
    raise ValueError(f"{name}.batch_size is {own}, TrainConfig.batch_size is {batch_size}")
  return int(spe)


# ------------------------------------------------------------------------------------------------ state, steps
@flax.struct.dataclass
class TrainState:
  """Everything a training step changes (a pytree; the checkpoint holds exactly this).

  Attributes:
    step: steps done (int32 scalar).
    params: the trainable state (an `nnx.State` of `nnx.Param`, or any pytree of float arrays).
    model_state: the module's other state (batch statistics, counters), threaded through the loss; or None.
    opt_state: the optax state.
    rng: the training key (a typed PRNG key); step ``s`` uses ``fold_in(rng, s)``.
  """

  step: jax.Array
  params: Any
  model_state: Any
  opt_state: Any
  rng: jax.Array


def make_optimizer(config: TrainConfig) -> tuple[optax.GradientTransformation, optax.Schedule]:
  """``(tx, schedule)``: global-norm clipping, then AdamW on the warmup-cosine learning rate of ``config``."""
  schedule = optax.warmup_cosine_decay_schedule(init_value=0.0, peak_value=config.learning_rate,
                                                warmup_steps=config.warmup_steps, decay_steps=config.total_steps,
                                                end_value=config.learning_rate * config.final_lr_fraction)
  mask = _matrices if config.decay_matrices_only else None
  tx = optax.chain(
      optax.clip_by_global_norm(config.clip_norm),
      optax.adamw(schedule, b1=config.b1, b2=config.b2, eps=config.eps, weight_decay=config.weight_decay, mask=mask))
  return tx, schedule


def _matrices(params):
  """The weight-decay mask: True for leaves of rank >= 2."""
  return jax.tree_util.tree_map(lambda x: jnp.ndim(x) >= 2, params)


def init_state(params, tx: optax.GradientTransformation, seed: int, model_state=None) -> TrainState:
  """A fresh `TrainState` at step 0 (copies of ``params`` / ``model_state``, so donation leaves the caller's)."""
  params = jax.tree_util.tree_map(jnp.copy, params)
  model_state = None if model_state is None else jax.tree_util.tree_map(jnp.copy, model_state)
  return TrainState(step=jnp.zeros((), jnp.int32), params=params, model_state=model_state, opt_state=tx.init(params),
                    rng=_keys(seed)[0])


def _keys(seed: int) -> tuple[jax.Array, jax.Array]:
  """The training key and the validation key of ``seed``."""
  train_key, val_key = jax.random.split(jax.random.key(int(seed)))
  return train_key, val_key


def _merge(graphdef: nnx.GraphDef, params, model_state) -> nnx.Module:
  # copy=True: fresh Variables at the current trace level, so the loss may update the model state in place.
  states = (params,) if model_state is None else (params, model_state)
  return nnx.merge(graphdef, *states, copy=True)


def _check_loss_output(out, where: str):
  if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[1], Mapping)):
    raise ValueError(f"loss_fn must return (loss, metrics) with metrics a dict of scalars ({where}), got "
                     f"{type(out).__name__}")
  loss, metrics = out
  if jnp.shape(loss) != ():
    raise ValueError(f"loss_fn's loss must be a scalar ({where}), got shape {jnp.shape(loss)}")
  for k, v in metrics.items():
    if not isinstance(k, str) or jnp.shape(v) != ():
      raise ValueError(f"loss_fn's metric {k!r} must be a scalar under a string name ({where}), got shape "
                       f"{jnp.shape(v)}")
  return loss, dict(metrics)


def make_train_step(graphdef: nnx.GraphDef, loss_fn: LossFn, tx: optax.GradientTransformation, schedule: optax.Schedule,
                    *, donate: bool = True):
  """The jitted step ``(state, batch) → (state, metrics)``.

  ``metrics`` holds ``loss``, ``grad_norm`` (global norm before clipping), ``lr`` (this step's) and the loss
  function's metrics as ``train_<name>``. The module is ``nnx.merge(graphdef, params[, model_state])``; after the
  loss its non-`nnx.Param` state is read back as the new ``model_state``. ``state`` is donated unless ``donate``
  is False.
  """

  def step(state: TrainState, batch):
    rng = jax.random.fold_in(state.rng, state.step)

    def objective(params):
      model = _merge(graphdef, params, state.model_state)
      loss, metrics = _check_loss_output(loss_fn(model, batch, state.step, rng), "train step")
      model_state = None
      if state.model_state is not None:
        model_state = nnx.state(model, nnx.Not(nnx.Param))
        if jax.tree_util.tree_structure(model_state) != jax.tree_util.tree_structure(state.model_state):
          raise ValueError("model_state must be the non-Param state of the module, as in "
                           "graphdef, params, model_state = nnx.split(module, nnx.Param, ...)")
      return loss, (metrics, model_state)

    (loss, (metrics, model_state)), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    out = {"loss": loss, "grad_norm": optax.tree.norm(grads), "lr": schedule(state.step)}
    out.update({f"train_{k}": v for k, v in metrics.items()})
    if model_state is not None:
      model_state = jax.lax.stop_gradient(model_state)
    new = state.replace(step=state.step + 1, params=params, model_state=model_state, opt_state=opt_state)
    return new, out

  return jax.jit(step, donate_argnums=(0,) if donate else ())


def make_eval_step(graphdef: nnx.GraphDef, loss_fn: LossFn):
  """The jitted ``(params, model_state, batch, step, rng) → (loss, metrics)`` on the module in eval mode."""

  def eval_step(params, model_state, batch, step, rng):
    model = _merge(graphdef, params, model_state)
    model.eval()
    return _check_loss_output(loss_fn(model, batch, step, rng), "validation")

  return jax.jit(eval_step)


def evaluate(eval_step, state: TrainState, source: BatchSource, *, num_batches: int | None = None,
             seed: int = 0) -> dict[str, float]:
  """``{"val_loss": …, "val_<name>": …}``: means over ``source``'s first ``num_batches`` batches of epoch 0.

  Batch ``i`` gets the key ``fold_in(val_key, i)`` (``val_key``: the second half of ``split(key(seed))``; the
  training key is the first), the same at every evaluation.
  """
  spe = _check_source("val", source, None)
  n = spe if num_batches is None else min(int(num_batches), spe)
  base = _keys(seed)[1]
  outs = [
      eval_step(state.params, state.model_state, source(0, i), state.step, jax.random.fold_in(base, i))
      for i in range(n)
  ]
  outs = jax.device_get(outs)
  row = {"val_loss": float(np.mean(np.array([o[0] for o in outs], np.float64)))}
  for k in outs[0][1]:
    row[f"val_{k}"] = float(np.mean(np.array([o[1][k] for o in outs], np.float64)))
  return row


# ---------------------------------------------------------------------------------------------------- metrics
def find_checkpoint(path: str | os.PathLike, step: int | None = None) -> str:
  """The checkpoint step folder ``path`` names: ``path`` itself when it is one (it holds a manifest), else the
  checkpoint of ``step`` (default: the newest complete one) in ``path`` or in its `CHECKPOINTS_DIR` (a training
  run's folder, as `fit` writes it).

  Raises:
    FileNotFoundError: ``path`` is not a folder, or holds no such checkpoint.
  """
  path = os.fspath(path)
  if not os.path.isdir(path):
    raise FileNotFoundError(f"{path}: no such checkpoint folder")
  if os.path.isfile(os.path.join(path, ckpt.MANIFEST_NAME)):
    return path
  for folder in (path, os.path.join(path, CHECKPOINTS_DIR)):
    found = ckpt.latest(folder) if step is None else ckpt.checkpoint_path(folder, step)
    if found is not None and os.path.isfile(os.path.join(found, ckpt.MANIFEST_NAME)):
      return found
  what = "no complete checkpoint" if step is None else f"no complete checkpoint of step {step}"
  raise FileNotFoundError(f"{path}: {what} here (a step_XXXXXXXX folder with a {ckpt.MANIFEST_NAME}, a folder of "
                          f"them, or a training run's folder holding {CHECKPOINTS_DIR}/)")


def run_folder(step_folder: str | os.PathLike) -> str:
  """The training run's folder of a checkpoint step folder (``<run>/checkpoints/step_XXXXXXXX``), absolute."""
  return os.path.dirname(os.path.dirname(os.path.abspath(os.fspath(step_folder))))


def read_metrics(path: str | os.PathLike) -> list[dict]:
  """The rows of a ``metrics.jsonl`` ([] if it does not exist; a partly written last line is skipped).

  Raises:
    ValueError: a line other than the last is not a JSON object (the message names the file and line).
  """
  path = os.fspath(path)
  if not os.path.exists(path):
    return []
  with open(path, encoding="utf-8") as f:
    lines = f.read().split("\n")
  rows = []
  for i, line in enumerate(lines):
    if not line.strip():
      continue
    try:
      row = json.loads(line)
      if not isinstance(row, dict) or "step" not in row:
        raise ValueError("not a metrics row")
    except ValueError as e:
      if i == len(lines) - 1:  # the last line has no newline: a write that was cut off
        break
      raise ValueError(f"{path}:{i + 1}: bad metrics row ({e})") from None
    rows.append(row)
  return rows


def _write_rows(path: str, rows: Sequence[Mapping]) -> None:
  tmp = f"{path}.tmp-{os.getpid()}"
  with open(tmp, "w", encoding="utf-8") as f:
    for row in rows:
      f.write(json.dumps(row) + "\n")
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)


def plot_curves(rows: Sequence[Mapping], path: str | os.PathLike) -> None:
  """Draw the loss (train and validation), gradient-norm and learning-rate curves of ``rows`` as a PNG.

  Uses matplotlib's object API with the Agg canvas (imported here; pyplot and the global backend are untouched).
  Written to a temporary file and renamed, so the PNG is always whole.
  """
  from matplotlib.backends.backend_agg import FigureCanvasAgg  # pylint: disable=import-outside-toplevel
  from matplotlib.figure import Figure  # pylint: disable=import-outside-toplevel

  path = os.fspath(path)
  fig = Figure(figsize=(12, 3.6))
  FigureCanvasAgg(fig)
  axes = fig.subplots(1, 3)
  fig.subplots_adjust(left=0.06, right=0.99, bottom=0.15, top=0.9, wspace=0.25)

  def series(key):
    pts = [(r["step"], r[key]) for r in rows if r.get(key) is not None and math.isfinite(r[key])]
    return [p[0] for p in pts], [p[1] for p in pts]

  for key, label in (("loss", "train"), ("val_loss", "validation")):
    xs, ys = series(key)
    if xs:
      axes[0].plot(xs, ys, marker="o" if len(xs) < 30 else None, markersize=3, label=label)
  _, losses = series("loss")
  if losses and min(losses) > 0:
    axes[0].set_yscale("log")
  axes[0].set_title("loss")
  if axes[0].get_lines():
    axes[0].legend()
  else:  # no finite loss logged yet (a run stopped before its first log line)
    axes[0].text(0.5, 0.5, "no loss logged yet", ha="center", va="center", transform=axes[0].transAxes)
  for ax, key in ((axes[1], "grad_norm"), (axes[2], "lr")):
    ax.plot(*series(key))
    ax.set_title({"grad_norm": "gradient norm (before clipping)", "lr": "learning rate"}[key])
  for ax in axes:
    ax.set_xlabel("step")
    ax.grid(alpha=0.3)
  tmp = f"{path}.tmp-{os.getpid()}.png"
  fig.savefig(tmp, dpi=100)
  os.replace(tmp, path)


def _host_rows(pending: list) -> list[dict]:
  return [{k: float(v) for k, v in out.items()} for out in jax.device_get(pending)]


def _summary(done: int, window: Sequence[Mapping[str, float]], steps_per_epoch: int) -> dict:
  row = {"step": done, "epoch": done / steps_per_epoch}
  for k in window[-1]:
    vals = np.array([w[k] for w in window], np.float64)
    row[k] = float(vals[-1]) if k == "lr" else float(np.mean(vals))
  return row


# -------------------------------------------------------------------------------------------------------- fit
@dataclasses.dataclass(frozen=True)
class FitResult:
  """What `fit` returns.

  Attributes:
    state: the final `TrainState` (``state.params``, ``state.model_state`` rebuild the module).
    rows: every metrics row of the run (earlier sessions' included), as in ``metrics.jsonl``.
    checkpoint: the folder of the last checkpoint (None if no step ran and there was none).
    workdir: the run's folder.
  """

  state: TrainState
  rows: list[dict]
  checkpoint: str | None
  workdir: str


def _as_dict(state: TrainState) -> dict:
  """The checkpointed form of a `TrainState`: ``{"step", "params", "model_state", "opt_state", "rng"}``."""
  return {f.name: getattr(state, f.name) for f in dataclasses.fields(state)}


def _batch_digest(batch) -> str:
  """sha256 of a batch: every leaf's tree path, dtype, shape and bytes."""
  h = hashlib.sha256()
  for path, leaf in jax.tree_util.tree_flatten_with_path(jax.device_get(batch))[0]:
    a = np.ascontiguousarray(leaf)
    h.update(f"{jax.tree_util.keystr(path)}|{a.dtype}|{a.shape}|".encode())
    h.update(a.tobytes())
  return h.hexdigest()


def _resume_check(path: str, meta: Mapping, config: TrainConfig, steps_per_epoch: int) -> None:
  stored = meta.get("train_config", {})
  now = dataclasses.asdict(config)
  diffs = [
      f"{k}: checkpoint {stored.get(k)!r} vs now {now[k]!r}" for k in now
      if k not in RESUMABLE_CHANGES and stored.get(k) != now[k]
  ]
  if diffs:
    raise ValueError(f"{path}: cannot resume with another training config ({'; '.join(diffs)}); only "
                     f"{', '.join(RESUMABLE_CHANGES)} may change")
  if meta.get("steps_per_epoch") != steps_per_epoch:
    raise ValueError(f"{path}: the checkpoint's data has {meta.get('steps_per_epoch')} batches per epoch, the "
                     f"training source {steps_per_epoch}: the data order would differ")


def fit(graphdef: nnx.GraphDef, params, loss_fn: LossFn, train: BatchSource, config: TrainConfig, *,
        workdir: str | os.PathLike, model_config: Mapping[str, Any], val: BatchSource | None = None, model_state=None,
        resume: bool = False, max_steps: int | None = None) -> FitResult:
  """Train ``nnx.merge(graphdef, params[, model_state])`` on ``loss_fn`` over ``train`` (see the module docs).

  Args:
    graphdef: the module's static part (``nnx.split``).
    params: its trainable state (differentiated and updated; not modified in place).
    loss_fn: ``loss_fn(model, batch, step, rng) → (loss, metrics)``: pure, a scalar loss and a dict of scalars.
    train: the training `BatchSource`; step ``s`` reads ``train(*divmod(s, train.steps_per_epoch))``.
    config: the `TrainConfig`.
    workdir: the run's folder: ``checkpoints/``, ``metrics.jsonl``, ``curves.png``.
    model_config: the JSON config that rebuilds the module (each checkpoint's ``config.json``).
    val: the validation `BatchSource` (None: no validation).
    model_state: the module's non-trainable state (``nnx.split(module, nnx.Param, ...)``'s third part), or None.
    resume: continue from the newest checkpoint in ``workdir`` (start afresh when there is none).
    max_steps: stop after this global step (a checkpoint is saved there); None: run to ``config.total_steps``.

  Returns:
    A `FitResult`.

  Raises:
    ValueError: bad sources or config; ``workdir`` holds a run and ``resume`` is False; the checkpoint to resume
      is corrupt, or has another model config, other shapes, another training config or data length.
  """
  if not isinstance(config, TrainConfig):
    raise ValueError(f"config must be a TrainConfig, got {type(config).__name__}")
  spe = _check_source("train", train, config.batch_size)
  if val is not None:
    _check_source("val", val, None)
  if max_steps is not None:
    _check_int("max_steps", max_steps, 1)
  if not isinstance(model_config, Mapping):
    raise ValueError(f"model_config must be a JSON mapping, got {type(model_config).__name__}")
  workdir = os.fspath(workdir)
  ckpt_dir = os.path.join(workdir, CHECKPOINTS_DIR)
  metrics_path = os.path.join(workdir, METRICS_NAME)
  curves_path = os.path.join(workdir, CURVES_NAME)
  os.makedirs(workdir, exist_ok=True)

  tx, schedule = make_optimizer(config)
  state = init_state(params, tx, config.seed, model_state)
  found = ckpt.latest(ckpt_dir)
  if not resume and (found is not None or read_metrics(metrics_path)):
    raise ValueError(f"{workdir} already holds a run ({found or metrics_path}): pass resume=True to continue it, "
                     f"or use another folder")
  window, wall_before, rows = [], 0.0, []
  if found is not None:
    restored = ckpt.restore(found, _as_dict(state), config=model_config)
    _resume_check(os.path.join(found, ckpt.MANIFEST_NAME), restored.metadata, config, spe)
    state = TrainState(**restored.state)
    if restored.step > 0 and "last_batch_sha256" in restored.metadata:
      epoch, index = divmod(restored.step - 1, spe)
      if _batch_digest(train(epoch, index)) != restored.metadata["last_batch_sha256"]:
        raise ValueError(f"{os.path.join(found, ckpt.MANIFEST_NAME)}: the training source's batch (epoch {epoch}, "
                         f"index {index}) differs from the one step {restored.step - 1} trained on: another data set, "
                         f"seed or order would not continue the run")
    window = list(restored.metadata.get("window", []))
    wall_before = float(restored.metadata.get("wall_time_s", 0.0))
    rows = [r for r in read_metrics(metrics_path) if r["step"] <= restored.step]
    _write_rows(metrics_path, rows)
    logger.info("resuming %s from its checkpoint of step %d", workdir, restored.step)
  elif os.path.exists(metrics_path):
    os.remove(metrics_path)

  start = int(state.step)
  end = config.total_steps if max_steps is None else min(int(max_steps), config.total_steps)
  if start >= end:
    logger.info("%s: nothing to train (at step %d of %d)", workdir, start, end)
    return FitResult(state=state, rows=rows, checkpoint=found, workdir=workdir)
  logger.info("training %s: steps %d..%d of %d, batch %d, %d steps per epoch", workdir, start, end,
              config.total_steps, config.batch_size, spe)

  from tqdm.auto import tqdm  # pylint: disable=import-outside-toplevel

  train_step = make_train_step(graphdef, loss_fn, tx, schedule)
  eval_step = make_eval_step(graphdef, loss_fn) if val is not None else None
  bar = tqdm(total=config.total_steps, initial=start, desc="train", unit="step", dynamic_ncols=True,
             disable=not config.progress)
  t0 = t_window = time.perf_counter()
  pending, steps_here, last = [], 0, found
  try:
    with open(metrics_path, "a", encoding="utf-8") as log:
      for s in range(start, end):
        batch = train(*divmod(s, spe))
        state, out = train_step(state, batch)
        pending.append(out)
        steps_here += 1
        done = s + 1
        do_eval = val is not None and (done % config.eval_every == 0 or done == config.total_steps)
        do_row = do_eval or done % config.log_every == 0 or done == config.total_steps
        do_ckpt = done % config.checkpoint_every == 0 or done == end
        if do_row or do_ckpt:
          window.extend(_host_rows(pending))
          pending = []
        if do_row:
          now = time.perf_counter()
          row = _summary(done, window, spe)
          row["val_loss"] = None
          if do_eval:
            row.update(evaluate(eval_step, state, val, num_batches=config.eval_batches, seed=config.seed))
          row["samples_per_s"] = config.batch_size * steps_here / max(now - t_window, 1e-9)
          row["wall_time_s"] = wall_before + (now - t0)
          log.write(json.dumps(row) + "\n")
          log.flush()
          logger.debug("step %d: %s", done, ", ".join(f"{k} {v:.4g}" for k, v in row.items()
                                                       if isinstance(v, float) and k != "wall_time_s"))
          rows.append(row)
          window = []
          post = {"loss": f"{row['loss']:.4g}", "samples/s": f"{row['samples_per_s']:.3g}"}
          if row["val_loss"] is not None:
            post["val"] = f"{row['val_loss']:.4g}"
          bar.set_postfix(post, refresh=False)
        if do_ckpt:
          meta = {
              "train_config": dataclasses.asdict(config), "steps_per_epoch": spe, "epoch": done // spe,
              "index": done % spe, "last_batch_sha256": _batch_digest(batch), "window": window,
              "wall_time_s": wall_before + (time.perf_counter() - t0)
          }
          last = ckpt.save(ckpt_dir, done, _as_dict(state), model_config, metadata=meta, keep=config.keep_checkpoints)
        if do_eval or done == end:
          plot_curves(rows, curves_path)
        if do_row or do_ckpt:
          t_window, steps_here = time.perf_counter(), 0
        bar.update(1)
  finally:
    bar.close()
  return FitResult(state=state, rows=rows, checkpoint=last, workdir=workdir)


@dataclasses.dataclass(frozen=True)
class RestoredModule:
  """What `restore_module` returns.

  Attributes:
    path: the checkpoint step folder found.
    record: its ``config.json``.
    config: the module's config (``from_dict`` of ``record[key]``).
    graphdef: the module's `nnx.GraphDef` (of its ``nnx.Param`` split).
    params: the restored ``nnx.Param`` state.
  """

  path: str
  record: dict
  config: Any
  graphdef: Any
  params: Any

  @property
  def where(self) -> str:
    """The checkpoint's ``config.json`` (error messages name it)."""
    return os.path.join(self.path, ckpt.CONFIG_NAME)

  def module(self):
    """The module with the restored weights (``nnx.merge``)."""
    return nnx.merge(self.graphdef, self.params)


def restore_module(path: str | os.PathLike, model: str, key: str, from_dict, build, label: str) -> RestoredModule:
  """Rebuild a Flax NNX module from a checkpoint whose ``config.json`` names it: ``"model": model`` and
  ``key``: its config as JSON (the loaders of σ_o, σ_p / σ_g and FE-vMF).

  Args:
    path: a checkpoint step folder, a ``checkpoints/`` folder or a training run's folder (`find_checkpoint`:
      the newest complete checkpoint).
    model: the ``model`` entry the checkpoint must have.
    key: the ``config.json`` entry holding the module's config.
    from_dict: that config's parser (``CNABUConfig.from_dict``); its TypeError / ValueError become this
      function's ValueError naming the file.
    build: ``build(config, rngs)`` → the module (shapes only: it runs under `nnx.eval_shape`).
    label: the config's name in messages (``"CNABU"``).

  Raises:
    FileNotFoundError: no checkpoint at ``path``.
    ValueError: the checkpoint is corrupt, its ``config.json`` is not a ``model`` one, its config is bad, or its
      weights do not fit that config.
  """
  found = find_checkpoint(path)
  record = ckpt.load_config(found)
  where = os.path.join(found, ckpt.CONFIG_NAME)
  if not isinstance(record, dict) or record.get("model") != model or key not in record:
    raise ValueError(f"{where}: not an {model} checkpoint (config.json needs \"model\": \"{model}\" and "
                     f"\"{key}\": the {label} config)")
  try:
    config = from_dict(record[key])
  except (KeyError, TypeError, ValueError) as e:
    raise ValueError(f"{where}: bad {label} config ({e})") from None
  abstract = nnx.eval_shape(lambda: build(config, nnx.Rngs(0)))
  graphdef, params_like = nnx.split(abstract, nnx.Param)
  params = ckpt.restore(found, {"params": params_like}, partial=True).state["params"]
  return RestoredModule(found, record, config, graphdef, params)
