r"""Training the push and grasp CNABUs σ_p and σ_g (`models.action`) on action data (``msmem train push|grasp``).

**Data.** One example is one executed action: the belief before it (``occupancy`` ``(nx, ny, nz, 2)``,
``semantic`` ``(nx, ny, C)``), the tool's swept volume ``swept`` ``(nx, ny, nz)``, a push's ``start_xy`` and
``end_xy`` (world metres; a grasp's ``center_xy`` is not used: σ_g has no motion parameters), the ground truth
before and after (``gt_occupancy_before`` / ``_after`` ``(nx, ny, nz)`` bool, ``gt_class_after`` ``(nx, ny)``
class ids), the true change mask of the columns ``changed`` ``(nx, ny)`` (a voxel's occupancy or the cell's class
differs), ``success`` (a grasp lifted its object out) and ``scene_index``. The dataset (``msmem_jax.data.
action_data.ActionDataset``, or any object with its ``config``, ``len`` and ``example(i, keys)``) names its skill
and grid in ``config["data"]["skill"]`` and ``config["data"]["grid"]`` (`GridSpec.to_dict`, or a preset name).
By default σ_g trains only on the successful grasps (``success_only``; a failed grasp need not lift anything, and
the planner predicts the outcome of a grasp that succeeds), σ_p on every push. `ActionBatches` reads the batches
from the dataset (``(epoch, index)`` alone fixes one); the split is by scene: `runs.split_by_scene` of the
dataset's distinct scene indices holds the last ``round(val_fraction · scenes)`` scenes out for validation, with
every example of theirs (a scene's actions are never split between the two sets). The examples are read into
memory once when they fit in `PRELOAD_BYTES` (≈ 0.95 MB an example at the small grid; a sharded dataset would
otherwise decode a whole shard for every example drawn from it).

**Loss** (MEM's push CNABU loss; `ActionLoss`). With the mixed prediction ``(α', β')`` per voxel and ``γ'`` per
cell (`models.action.mix_evidence`), the change evidence ``(e_c, e_u)``, the true change mask ``m_{ij}`` and the
focus weight ``w_{ij} = 1 + (f − 1)·m_{ij}`` (``f`` = ``ActionCNABUConfig.focus``):

.. math:: L = L_{\rm sem} + L_{\rm occ} + L_{\rm diff} + \lambda\,L_{\rm cons},

.. math:: L_{\rm occ} = \frac{\sum_{ijz} w_{ij}\,\ell_{\rm Beta}(\alpha'_{ijz}, \beta'_{ijz}; o_{ijz})}
                              {n_z \sum_{ij} w_{ij}}, \qquad
          L_{\rm sem} = \frac{\sum_{ij} w_{ij}\,\ell_{\rm Dir}(\gamma'_{ij}; c_{ij})}{\sum_{ij} w_{ij}}, \qquad
          L_{\rm diff} = \frac{1}{N}\sum_{ij} \ell_{\rm Beta}(e_{c,ij}, e_{u,ij}; m_{ij}),

.. math:: L_{\rm cons} = \frac{1}{(2 n_z + C)\,|U|} \sum_{(i,j) \in U}
          \Big(\sum_{z,k} |\mathrm{occ}'_{ijzk} - \mathrm{occ}_{ijzk}| + \sum_c |\gamma'_{ijc} - \gamma_{ijc}|\Big),

where ``o`` is ``gt_occupancy_after``, ``c`` is ``gt_class_after``, ``U`` the unchanged cells (``m = 0``) and
``N`` all cells of the batch; ``ℓ`` is the evidential loss of `models.losses` per cell, expected cross-entropy
plus the annealed KL to the uniform (`losses.beta_expected_ce` + k·`losses.beta_kl_to_uniform`, the Dirichlet's
with `dirichlet_expected_ce` / `kl_to_uniform`; ``k = annealing(step, kl_max, kl_ramp_steps)``) and λ =
``consistency_weight`` (MEM: 1e-3). The consistency term is the L1 distance between the *predicted* (mixed)
evidence and the input evidence on the truly unchanged columns: it asks the network to leave them alone, through
a small ``d`` or a network belief equal to the prior there.

With ``voxel_change`` the loss adds the voxel change term on the true voxel flips ``v_{ijz} = o^{after}_{ijz}
≠ o^{before}_{ijz}`` (ground truth after vs before), weighted by ``w^v_{ijz} = 1 + (f_v − 1)·v_{ijz}``
(``f_v`` = ``voxel_focus``, default 1: the plain mean):

.. math:: L_{\rm vox} = \frac{\sum_{ijz} w^v_{ijz}\,\ell_{\rm Beta}(e^v_{c,ijz}, e^v_{u,ijz}; v_{ijz})}
                               {\sum_{ijz} w^v_{ijz}}.

A flip is rare (≈ 0.5 % of the voxels of a push), and with ``f_v = 1`` the loss's decision point is ``d = ½``;
a weight ``f_v`` moves it to ``d = 1/(1 + f_v)``, trading precision for recall of the changed voxels.

**Metrics** (training and validation rows): the loss terms, ``kl_weight``; ``changed_iou``: the IoU of the
predicted changed voxels, ``(p'_occ > ½) XOR (p_occ > ½)`` (mixed prediction vs input belief), and the true ones,
``gt_occupancy_after XOR gt_occupancy_before`` (over the batch; 1 when both are empty); ``occupancy_accuracy``
(``p'_occ > ½`` vs ``gt_occupancy_after``, every voxel), ``semantic_accuracy`` (argmax class vs
``gt_class_after``, every cell), ``object_accuracy`` (the same on the cells whose true class is an object); the
"nothing moves" baselines ``keep_occupancy_accuracy`` / ``keep_semantic_accuracy`` (the input belief scored
against the ground truth after the action); ``change_cell_iou`` (``d > ½`` vs ``changed``) and the mean ``d`` on
changed and unchanged cells (``change_on_changed``, ``change_on_unchanged``).

**Initialisation.** From a trained σ_o (`models.action.init_from_observation`; ``init``: its checkpoint, default
the shipped `models.cnabu.DEFAULT_CHECKPOINT`); the network's trunk config is that σ_o's, and the data must be on
its grid height and classes.

**Augmentation** (training batches only): with probability ``mirror`` an example is mirrored in x (the grid's
``nx`` axis reversed: beliefs, swept volume, ground truth, change mask and the start and end cell maps together;
the shelf is symmetric about its mid-plane). The cell maps are computed from ``start_xy`` / ``end_xy`` first and
then mirrored, so a point on a cell boundary cannot land one cell off.

**Presets** (`ACTION_TRAIN_PRESETS`): ``cpu`` (Adam at MEM's 5e-4 with a short warmup and cosine decay, batches of
8, 1200 steps: ≈ 20 min of training steps on a 2-core CPU at the small grid, plus reading the data) and ``paper``
(MEM: Adam 5e-4 constant, batches of 10, 20 000 steps, for a GPU). Both clip gradients at σ_o's 0.5. Measured on
the 2-core CPU (shared, load average 4–6), small grid (80 × 40 × 26, 15 classes) with the shipped σ_o's widths
(24, 48, 96), one jitted training step on an in-memory batch: 0.44–0.48 s at batch 4, 0.88–0.98 s at batch 8
(push and grasp alike), after ≈ 12 s of compilation; in `loop.fit` on 300 preloaded push examples at batch 4,
8.2 samples/s (0.49 s a step). The focus ``f`` = 10 is this project's choice (the MEM reference gives the form
of the weight, not its value).

**The run's folder** is `loop.fit`'s (``checkpoints/``, ``metrics.jsonl``, ``curves.png``) with ``config.json``
(model, training config, data, the σ_o it started from, commands) beside it; every checkpoint's own ``config.json``
is `models.action.model_config` (``model: "ActionCNABU"``, the `ActionCNABUConfig`, the grid), which
`models.action.load_action_cnabu` reads. ``resume=True`` continues exactly where the newest checkpoint left off.

This module does not import `msmem_jax.data` (the simulator side): `train_action` takes an opened dataset, or a
folder and a reader (``open_dataset=msmem_jax.data.action_data.ActionDataset``, which the command line passes).
"""

from __future__ import annotations

import dataclasses
import math
import os
import shlex
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from msmem_jax.geometry.grid import GridSpec
from msmem_jax.models import cnabu
from msmem_jax.models.action import (SKILLS, ActionCNABU, ActionCNABUConfig, cell_map, change_probability,
                                     geometric_inputs, init_from_observation, mix_evidence, model_config)
from msmem_jax.models.cnabu import ObservationCNABU, count_params
from msmem_jax.models.losses import (annealing, beta_expected_ce, beta_kl_to_uniform, dirichlet_expected_ce,
                                     kl_to_uniform)
from msmem_jax.train import runs
from msmem_jax.train.loop import FitResult, TrainConfig, fit
from msmem_jax.train.runs import (RUN_CONFIG_NAME, check_run_args, open_data, preset_fields, record_run,
                                  split_by_scene, start_run, train_command, EpochOrder)

__all__ = [
    "ACTION_TRAIN_PRESETS", "ActionBatches", "ActionLoss", "ActionTrainConfig", "BATCH_KEYS", "PRELOAD_BYTES",
    "RUN_CONFIG_NAME", "SUMMARY_METRICS", "data_spec", "load_sigma_o", "run_summary", "select_examples", "train_action"
]

#: What a batch reads of an example, per skill.
BATCH_KEYS = {
    "push": ("occupancy", "semantic", "swept", "start_xy", "end_xy", "gt_occupancy_before", "gt_occupancy_after",
             "gt_class_after", "changed"),
    "grasp": ("occupancy", "semantic", "swept", "center_xy", "gt_occupancy_before", "gt_occupancy_after",
              "gt_class_after", "changed"),
}
#: The metrics ``msmem train push|grasp`` prints at the end (`run_summary`).
SUMMARY_METRICS = ("changed_iou", "occupancy_accuracy", "semantic_accuracy", "keep_occupancy_accuracy",
                   "change_cell_iou")

#: The presets: top-level fields of `ActionTrainConfig`, ``train`` those of its `TrainConfig` (module docstring).
ACTION_TRAIN_PRESETS: dict[str, dict[str, Any]] = {
    "cpu":
        dict(
            kl_ramp_steps=300, train=dict(learning_rate=5e-4, weight_decay=0.0, warmup_steps=50, total_steps=1200,
                                          final_lr_fraction=0.1, clip_norm=0.5, batch_size=8, eval_every=200,
                                          eval_batches=6, log_every=10, checkpoint_every=100, keep_checkpoints=3)),
    "paper":
        dict(
            kl_ramp_steps=1000, train=dict(learning_rate=5e-4, weight_decay=0.0, warmup_steps=0, total_steps=20_000,
                                           final_lr_fraction=1.0, clip_norm=0.5, batch_size=10, eval_every=1000,
                                           eval_batches=10, log_every=50, checkpoint_every=1000, keep_checkpoints=3)),
}


def _nonnegative(name: str, v) -> float:
  if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
    raise ValueError(f"ActionTrainConfig.{name} must be a finite number >= 0, got {v!r}")
  return float(v)


def _check_skill(skill) -> str:
  if skill not in SKILLS:
    raise ValueError(f"skill must be one of {SKILLS}, got {skill!r}")
  return skill


# ------------------------------------------------------------------------------------------------------ config
@dataclasses.dataclass(frozen=True)
class ActionTrainConfig:
  """How σ_p / σ_g is trained (hashable). Build one with `preset`.

  Attributes:
    name: the preset it came from (``"custom"`` otherwise).
    focus: ``f`` of the focus weight ``1 + (f − 1)·changed`` (recorded in the model's `ActionCNABUConfig`).
    initial_change: the change probability the change head starts near (`ActionCNABUConfig.initial_change`).
    change_scale: the change head's learning-rate multiplier (`ActionCNABUConfig.change_scale`).
    consistency_weight: λ of the L1 consistency term on unchanged cells (MEM: 1e-3).
    kl_max: the final KL-to-uniform weight of the evidential losses.
    kl_ramp_steps: optimiser steps of that weight's linear ramp.
    mirror: augmentation: probability of the x-mirror of a training example.
    success_only: train σ_g on the successful grasps only (pushes: every example either way).
    geometric_input: the network also sees the geometric rule's prediction (`ActionCNABUConfig.geometric_input`).
    voxel_change: the network predicts a change per voxel too (`ActionCNABUConfig.voxel_change`), trained by the
      voxel change term of the loss (module docstring).
    voxel_focus: ``f_v`` of the voxel change term's weight ``1 + (f_v − 1)·flipped`` (module docstring; 1: the
      plain mean over voxels). A weight ``f_v`` on the flipped voxels moves the loss's decision point from
      ``d = ½`` to ``d = 1/(1 + f_v)``.
    train: the generic loop's `TrainConfig`.
  """

  name: str = "custom"
  focus: float = 10.0
  initial_change: float = 0.05
  change_scale: float = 10.0
  consistency_weight: float = 1e-3
  kl_max: float = 1.0
  kl_ramp_steps: int = 1000
  mirror: float = 0.5
  success_only: bool = True
  geometric_input: bool = False
  voxel_change: bool = False
  voxel_focus: float = 1.0
  train: TrainConfig = TrainConfig()

  def __post_init__(self):
    if not isinstance(self.name, str):
      raise ValueError(f"ActionTrainConfig.name must be a string, got {self.name!r}")
    for name in ("consistency_weight", "kl_max"):
      _nonnegative(name, getattr(self, name))
    for name in ("focus", "change_scale", "voxel_focus"):
      if _nonnegative(name, getattr(self, name)) == 0:
        raise ValueError(f"ActionTrainConfig.{name} must be > 0")
    v = self.initial_change
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < 0.5:
      raise ValueError(f"ActionTrainConfig.initial_change must be a number in (0, 0.5), got {v!r}")
    if isinstance(self.kl_ramp_steps, bool) or not isinstance(self.kl_ramp_steps, int) or self.kl_ramp_steps < 1:
      raise ValueError(f"ActionTrainConfig.kl_ramp_steps must be a positive integer, got {self.kl_ramp_steps!r}")
    if isinstance(self.mirror, bool) or not isinstance(self.mirror, (int, float)) or not 0 <= self.mirror <= 1:
      raise ValueError(f"ActionTrainConfig.mirror must be a probability in [0, 1], got {self.mirror!r}")
    for name in ("success_only", "geometric_input", "voxel_change"):
      if not isinstance(getattr(self, name), bool):
        raise ValueError(f"ActionTrainConfig.{name} must be a bool, got {getattr(self, name)!r}")
    if not isinstance(self.train, TrainConfig):
      raise ValueError(f"ActionTrainConfig.train must be a TrainConfig, got {type(self.train).__name__}")

  @classmethod
  def preset(cls, name: str, **overrides) -> "ActionTrainConfig":
    """The preset ``name`` (`ACTION_TRAIN_PRESETS`: ``"cpu"``, ``"paper"``), with ``overrides`` of its fields or,
    by their names, of its `TrainConfig` (``preset("cpu", total_steps=40, progress=False)``).

    Raises:
      ValueError: an unknown preset or field, or a bad value.
    """
    return cls(**preset_fields(cls, ACTION_TRAIN_PRESETS, name, overrides, "action-CNABU training"))

  def network(self, skill: str, observation: cnabu.CNABUConfig) -> ActionCNABUConfig:
    """The `ActionCNABUConfig` of ``skill`` on the σ_o trunk ``observation``."""
    return ActionCNABUConfig(skill=_check_skill(skill), observation=observation, focus=self.focus,
                             initial_change=self.initial_change, change_scale=self.change_scale,
                             geometric_input=self.geometric_input, voxel_change=self.voxel_change)

  def to_dict(self) -> dict:
    """The config as JSON builtins (its `TrainConfig` nested under ``train``)."""
    return dataclasses.asdict(self)


# -------------------------------------------------------------------------------------------------------- data
def data_spec(dataset) -> dict:
  """What training needs of an action dataset: its ``skill``, `GridSpec` (``grid``) and ``n_classes`` (the last
  axis of an example's ``semantic``).

  Raises:
    ValueError: the dataset's ``config`` has no ``data.skill`` / ``data.grid``, or it has no examples.
  """
  record = getattr(dataset, "config", None)
  try:
    data = record["data"]
    skill, grid = data["skill"], data["grid"]
  except (KeyError, TypeError) as e:
    raise ValueError(f"dataset: not an action dataset's config record (msmem_jax.data.action_data), missing {e}") \
        from None
  grid = GridSpec.from_dict(grid) if isinstance(grid, Mapping) else GridSpec.preset(grid)
  if len(dataset) < 1:
    raise ValueError("dataset: no examples")
  n_classes = int(np.shape(dataset.example(0, ["semantic"])["semantic"])[-1])
  return dict(skill=_check_skill(skill), grid=grid, n_classes=n_classes)


def select_examples(dataset, skill: str, val_fraction: float,
                    success_only: bool = True) -> tuple[np.ndarray, np.ndarray, dict]:
  """``(train, val, counts)``: the example indices of each set (module docstring, "Data": grasps without
  ``success`` left out when ``success_only``; the split by scene) and a record of the counts.

  Raises:
    ValueError: ``val_fraction`` outside [0, 1); no example left; no training scene left.
  """
  n = len(dataset)
  scene = np.empty(n, np.int64)
  keep = np.ones(n, bool)
  filtered = skill == "grasp" and success_only
  for i in range(n):
    e = dataset.example(i, ["scene_index", "success"] if filtered else ["scene_index"])
    scene[i] = int(e["scene_index"])
    if filtered:
      keep[i] = bool(e["success"])
  used = np.flatnonzero(keep)
  if not len(used):
    raise ValueError(f"none of the dataset's {n} grasps succeeded: σ_g trains on successful grasps "
                     f"(success_only=False trains on all)")
  scenes = np.unique(scene[used])
  _, val_scenes = split_by_scene(scenes, val_fraction)
  held = np.isin(scene[used], scenes[val_scenes])
  train_idx, val_idx = used[~held], used[held]
  counts = dict(examples=int(n), used_examples=int(len(used)), train_examples=int(len(train_idx)),
                val_examples=int(len(val_idx)), scenes=int(len(scenes)),
                train_scenes=int(len(scenes) - len(val_scenes)), val_scenes=int(len(val_scenes)))
  return train_idx, val_idx, counts


#: The batch dtypes of `BATCH_KEYS` (the others are bool).
_DTYPES = {
    "occupancy": np.float32, "semantic": np.float32, "start_xy": np.float32, "end_xy": np.float32, "center_xy": np.float32,
    "gt_class_after": np.int32
}
#: `train_action` preloads the data (`ActionBatches.preload`) when it takes at most this many bytes in memory.
PRELOAD_BYTES = 2 * 1024**3


@dataclasses.dataclass(frozen=True, eq=False)
class ActionBatches(EpochOrder):
  """The `loop.BatchSource` of σ_p / σ_g training: batches of an action dataset's examples, in the epoch order of
  `runs.EpochOrder` (``(epoch, index)`` alone fixes a batch).
  A batch is a dict of numpy arrays with a leading axis of ``batch_size`` examples: `BATCH_KEYS` of the skill
  (``occupancy`` and ``semantic`` float32, ``swept``, the ground truth occupancies and ``changed`` bool,
  ``gt_class_after`` int32, ``start_xy`` / ``end_xy`` float32 for a push), ``index`` (B,) int32 (the dataset's
  example indices) and ``augment`` (a bool scalar: `ActionLoss` augments the batch).

  ``preload`` reads every example once, in index order, into memory (a sharded dataset then decodes each shard
  once, not once per example drawn from it); the batches are the same either way.

  Attributes:
    dataset: an action dataset (``example(i, keys)``).
    skill: ``"push"`` or ``"grasp"`` (which keys are read).
    examples: the example indices it draws from (`select_examples`).
    batch_size: examples per batch.
    seed: the data-order seed.
    shuffle: shuffle every epoch.
    augment: the batches' ``augment`` flag.
    preload: hold the examples in memory.
  """

  dataset: Any
  skill: str
  examples: Sequence[int]
  batch_size: int
  seed: int = 0
  shuffle: bool = True
  augment: bool = True
  preload: bool = False

  def __post_init__(self):
    _check_skill(self.skill)
    self._init_order("ActionBatches")
    memory = None
    if self.preload:
      stored = np.unique(self.examples)
      memory = (stored, self._stack([self.dataset.example(int(i), BATCH_KEYS[self.skill]) for i in stored]))
    object.__setattr__(self, "_memory", memory)

  def _stack(self, items: Sequence[Mapping]) -> dict[str, np.ndarray]:
    out = {}
    for key in BATCH_KEYS[self.skill]:
      dtype = _DTYPES.get(key, bool)
      out[key] = np.stack([np.asarray(e[key]) for e in items]).astype(dtype)
    return out

  def __call__(self, epoch: int, index: int) -> dict[str, np.ndarray]:
    chosen = self.chosen(epoch, index)
    if self._memory is None:
      out = self._stack([self.dataset.example(int(i), BATCH_KEYS[self.skill]) for i in chosen])
    else:
      stored, arrays = self._memory
      rows = np.searchsorted(stored, chosen)
      out = {k: v[rows] for k, v in arrays.items()}
    out.update(index=np.asarray(chosen, np.int32), augment=np.bool_(self.augment))
    return out


# -------------------------------------------------------------------------------------------------------- loss
#: The batch entries with the grid's (nx, ny) as their axes 1 and 2 (what the x-mirror reverses).
_MAPS = ("occupancy", "semantic", "swept", "start_map", "end_map", "gt_occupancy_before", "gt_occupancy_after",
         "gt_class_after", "changed")


@dataclasses.dataclass(frozen=True)
class ActionLoss:
  """The σ_p / σ_g loss ``loss_fn(model, batch, step, rng) → (loss, metrics)`` of `loop.fit` (module docstring).
  Pure and hashable; the model is an `ActionCNABU` of ``skill``, the batch an `ActionBatches` batch.

  Attributes:
    grid: the dataset's grid (the start and end points' cells).
    skill: ``"push"`` or ``"grasp"``.
    consistency_weight: λ of the L1 consistency term.
    kl_max, kl_ramp_steps: the KL weight's schedule (`losses.annealing`).
    mirror: the x-mirror's probability on batches with ``augment``.
    voxel_focus: ``f_v`` of the voxel change term (`ActionTrainConfig.voxel_focus`).
  """

  grid: GridSpec
  skill: str
  consistency_weight: float = 1e-3
  kl_max: float = 1.0
  kl_ramp_steps: int = 1000
  mirror: float = 0.5
  voxel_focus: float = 1.0

  @classmethod
  def from_config(cls, config: ActionTrainConfig, grid: GridSpec, skill: str) -> "ActionLoss":
    """The loss of an `ActionTrainConfig` on the data's grid."""
    return cls(grid, _check_skill(skill), config.consistency_weight, config.kl_max, config.kl_ramp_steps, config.mirror,
               config.voxel_focus)

  def maps(self, batch) -> dict:
    """The batch's arrays with (nx, ny) axes (`_MAPS`), the push's cell maps (`models.action.cell_map` of
    ``start_xy`` / ``end_xy``) included."""
    out = {k: jnp.asarray(batch[k]) for k in _MAPS if k in batch}
    if self.skill == "push":
      out["start_map"] = cell_map(batch["start_xy"], self.grid)
      out["end_map"] = cell_map(batch["end_xy"], self.grid)
    return out

  def geometric(self, batch):
    """`models.action.geometric_inputs` of every example of ``batch`` (vmapped): ``(p (B, nx, ny, nz), changed
    (B, nx, ny))``."""
    xy = (("start_xy", "end_xy") if self.skill == "push" else ("center_xy",))
    args = [jnp.asarray(batch[k], jnp.float32) for k in xy]

    def one(occ, sem, swept, *a):
      kw = dict(start_xy=a[0], end_xy=a[1]) if self.skill == "push" else dict(center_xy=a[0])
      return geometric_inputs(self.skill, occ, sem, swept, self.grid, **kw)

    return jax.vmap(one)(jnp.asarray(batch["occupancy"]), jnp.asarray(batch["semantic"]), jnp.asarray(batch["swept"]),
                         *args)

  def augment(self, maps: Mapping, key, on) -> dict:
    """``maps`` with each example mirrored in x (axis 1 reversed) with probability ``mirror`` when ``on``."""
    b = next(iter(maps.values())).shape[0]
    flip = (jax.random.uniform(key, (b,)) < self.mirror) & on
    out = {}
    for k, v in maps.items():
      f = flip.reshape((b,) + (1,) * (v.ndim - 1))
      out[k] = jnp.where(f, jnp.flip(v, axis=1), v)
    return out

  def terms(self, out, maps, step, focus) -> dict:
    """The loss terms of a prediction ``out`` (`ActionOutput`) against ``maps`` (class docstring)."""
    changed = jnp.asarray(maps["changed"], bool)
    m = changed.astype(jnp.float32)
    w = 1.0 + (focus - 1.0) * m
    k = annealing(step, self.kl_max, self.kl_ramp_steps)
    occ = out.occupancy
    y = jnp.asarray(maps["gt_occupancy_after"], jnp.float32)
    occ_l = beta_expected_ce(occ[..., 0], occ[..., 1], y) + k * beta_kl_to_uniform(occ[..., 0], occ[..., 1], y)
    nz = occ.shape[-2]
    l_occ = jnp.sum(w[..., None] * occ_l) / (nz * jnp.sum(w))
    cls = jnp.asarray(maps["gt_class_after"], jnp.int32)
    sem_l = dirichlet_expected_ce(out.semantic, cls) + k * kl_to_uniform(out.semantic, cls)
    l_sem = jnp.sum(w * sem_l) / jnp.sum(w)
    ch = out.change
    diff_l = beta_expected_ce(ch[..., 0], ch[..., 1], m) + k * beta_kl_to_uniform(ch[..., 0], ch[..., 1], m)
    l_diff = jnp.mean(diff_l)
    terms = {}
    if out.voxel_change is not None:  # per voxel: did its true occupancy flip?
      v = jnp.asarray(maps["gt_occupancy_after"], bool) ^ jnp.asarray(maps["gt_occupancy_before"], bool)
      vc, v = out.voxel_change, v.astype(jnp.float32)
      wv = 1.0 + (self.voxel_focus - 1.0) * v
      lv = beta_expected_ce(vc[..., 0], vc[..., 1], v) + k * beta_kl_to_uniform(vc[..., 0], vc[..., 1], v)
      terms["voxel_change_loss"] = jnp.sum(wv * lv) / jnp.sum(wv)
    keep = 1.0 - m
    gap = (jnp.sum(jnp.abs(occ - maps["occupancy"]), axis=(-2, -1)) +
           jnp.sum(jnp.abs(out.semantic - maps["semantic"]), axis=-1))
    entries = occ.shape[-2] * 2 + out.semantic.shape[-1]
    l_cons = jnp.sum(keep * gap) / (entries * jnp.maximum(jnp.sum(keep), 1.0))
    loss = l_sem + l_occ + l_diff + self.consistency_weight * l_cons + terms.get("voxel_change_loss", 0.0)
    return dict(loss=loss, semantic_loss=l_sem, occupancy_loss=l_occ, change_loss=l_diff, consistency=l_cons,
                kl_weight=k, **terms)

  @staticmethod
  def metrics(out, maps) -> dict:
    """The accuracies of a prediction (module docstring, "Metrics")."""
    prior = maps["occupancy"]
    before = prior[..., 0] > prior[..., 1]
    after = out.occupancy[..., 0] > out.occupancy[..., 1]
    truth = jnp.asarray(maps["gt_occupancy_after"], bool)
    true_changed = truth ^ jnp.asarray(maps["gt_occupancy_before"], bool)
    pred_changed = after ^ before
    union = jnp.sum(pred_changed | true_changed)
    cls = jnp.asarray(maps["gt_class_after"], jnp.int32)
    right = jnp.argmax(out.semantic, axis=-1) == cls
    objects = cls > 0
    d = change_probability(out.change)
    changed = jnp.asarray(maps["changed"], bool)
    said = d > 0.5
    cell_union = jnp.sum(said | changed)
    n_changed = jnp.sum(changed)
    n_kept = changed.size - n_changed
    extra = {}
    if out.voxel_change is not None:
      said_v = change_probability(out.voxel_change) > 0.5
      union_v = jnp.sum(said_v | true_changed)
      extra["voxel_change_iou"] = jnp.where(union_v > 0, jnp.sum(said_v & true_changed) / jnp.maximum(union_v, 1), 1.0)
    return {
        **extra,
        "changed_iou": jnp.where(union > 0,
                                 jnp.sum(pred_changed & true_changed) / jnp.maximum(union, 1), 1.0),
        "occupancy_accuracy": jnp.mean(after == truth),
        "semantic_accuracy": jnp.mean(right),
        "object_accuracy": jnp.sum(right & objects) / jnp.maximum(jnp.sum(objects), 1),
        "keep_occupancy_accuracy": jnp.mean(before == truth),
        "keep_semantic_accuracy": jnp.mean(jnp.argmax(maps["semantic"], axis=-1) == cls),
        "change_cell_iou": jnp.where(cell_union > 0,
                                     jnp.sum(said & changed) / jnp.maximum(cell_union, 1), 1.0),
        "change_on_changed": jnp.sum(jnp.where(changed, d, 0.0)) / jnp.maximum(n_changed, 1),
        "change_on_unchanged": jnp.sum(jnp.where(changed, 0.0, d)) / jnp.maximum(n_kept, 1),
    }

  def __call__(self, model: ActionCNABU, batch, step, rng):
    if not isinstance(model, ActionCNABU) or model.config.skill != self.skill:
      raise ValueError(f"model must be the {self.skill} ActionCNABU, got "
                       f"{getattr(getattr(model, 'config', None), 'skill', type(model).__name__)!r}")
    on = jnp.asarray(batch.get("augment", False), bool)
    maps = self.maps(batch)
    if model.config.geometric_input:  # the rule on the example as stored, then mirrored with it
      maps["geometric_p"], maps["geometric_changed"] = self.geometric(batch)
    maps = self.augment(maps, rng, on)
    cells = (maps["start_map"], maps["end_map"]) if self.skill == "push" else ()
    geo = (maps["geometric_p"], maps["geometric_changed"]) if model.config.geometric_input else None
    out = model(maps["occupancy"], maps["semantic"], maps["swept"], *cells, geometric=geo, gate=False)
    terms = self.terms(out, maps, step, model.config.focus)
    metrics = dict(terms)
    held = jax.tree.map(jax.lax.stop_gradient, out)
    occ, sem = mix_evidence(maps["occupancy"], maps["semantic"], held.net_occupancy, held.net_semantic, held.change,
                            model.config.change_threshold, voxel_change=held.voxel_change)  # the metrics score what the predictor returns: gated
    metrics.update(self.metrics(held._replace(occupancy=occ, semantic=sem), maps))
    return terms["loss"], metrics


# -------------------------------------------------------------------------------------------------------- train
def load_sigma_o(init) -> tuple[ObservationCNABU, str | None]:
  """``(module, path)`` of the σ_o an action CNABU starts from: an `ObservationCNABU` as it is (path None), or the
  checkpoint at ``init`` (None: the shipped `models.cnabu.DEFAULT_CHECKPOINT`; `models.cnabu.load_learned_predictor`,
  whose errors it raises)."""
  if isinstance(init, ObservationCNABU):
    return init, None
  path = cnabu.DEFAULT_CHECKPOINT if init is None else os.path.abspath(os.fspath(init))
  pred, params = cnabu.load_learned_predictor(path)
  return nnx.merge(pred.graphdef, params), path


def train_action(data, out_dir: str | os.PathLike, skill: str, preset: str | ActionTrainConfig = "cpu", *, init=None,
                 steps: int | None = None, resume: bool = False, val_fraction: float = 0.1, seed: int = 0,
                 open_dataset: Callable[[str], Any] | None = None, progress: bool | None = None,
                 command: str | None = None, preload: bool | None = None) -> FitResult:
  """Train σ_p (``skill="push"``) or σ_g (``"grasp"``) with the generic loop (`loop.fit`); the run goes to
  ``out_dir``.

  Args:
    data: the action dataset (``config``, ``len``, ``example(i, keys)``), or its folder, opened with
      ``open_dataset``.
    out_dir: the run's folder (module docstring).
    skill: ``"push"`` or ``"grasp"``; the dataset's ``config["data"]["skill"]`` must say the same.
    preset: an `ActionTrainConfig` or the name of one of its presets.
    init: the σ_o to start from: its checkpoint (a step, ``checkpoints/`` or run folder), an `ObservationCNABU`, or
      None (the shipped `models.cnabu.DEFAULT_CHECKPOINT`).
    steps: stop after this global step (checkpointed; ``resume`` continues from it); None: the preset's
      ``total_steps``. The schedule is the preset's either way.
    resume: continue the run in ``out_dir`` from its newest checkpoint (start afresh if it has none).
    val_fraction: the fraction of scenes held out for validation (`select_examples`; 0: none).
    seed: the seed of the data order and the augmentation (the weights come from ``init``).
    open_dataset: ``folder → dataset`` (``msmem_jax.data.action_data.ActionDataset``) for a folder ``data``.
    progress: override the config's progress bar.
    command: the command line recorded in ``config.json`` (default: the equivalent ``msmem train push|grasp``).
    preload: hold the training and validation examples in memory (`ActionBatches.preload`); None: when they take
      at most `PRELOAD_BYTES` (the small grid: ≈ 0.95 MB an example). The batches, and so the run, are the same
      either way.

  Returns:
    `loop.fit`'s `FitResult` (``state.params``: the trained `nnx.Param` state of the `ActionCNABU`).

  Raises:
    FileNotFoundError: ``data`` is a folder that does not exist; no σ_o checkpoint at ``init``.
    ValueError: ``out_dir`` holds a run and ``resume`` is False; a resume with another config; a dataset of the
      other skill, or on another grid height or classes than the σ_o; bad arguments; the errors of `loop.fit`.
  """
  _check_skill(skill)
  config = preset if isinstance(preset, ActionTrainConfig) else ActionTrainConfig.preset(preset)
  check_run_args(seed, steps)
  config, out_dir = start_run(config, seed, progress, out_dir, resume)
  train_cfg = config.train
  dataset, data_dir = open_data(data, open_dataset, f"msmem generate actions --skill {skill}",
                                "msmem_jax.data.action_data.ActionDataset", "dataset")

  spec = data_spec(dataset)
  grid = spec["grid"]
  if spec["skill"] != skill:
    raise ValueError(f"the dataset holds {spec['skill']} examples, not {skill} ones")
  sigma_o, init_path = load_sigma_o(init)
  obs = sigma_o.config
  if obs.nz != grid.shape[2] or obs.n_classes != spec["n_classes"]:
    raise ValueError(f"the σ_o to start from was built for nz = {obs.nz} and {obs.n_classes} classes; the data have "
                     f"grid.shape {grid.shape} and {spec['n_classes']} classes")
  train_idx, val_idx, counts = select_examples(dataset, skill, val_fraction, config.success_only)
  bs = train_cfg.batch_size
  if len(train_idx) < bs:
    raise ValueError(f"{len(train_idx)} training examples, fewer than the batch size {bs} (preset {config.name!r})")
  if preload is None:
    one = dataset.example(int(train_idx[0]), BATCH_KEYS[skill])
    size = sum(np.asarray(v).size * np.dtype(_DTYPES.get(k, bool)).itemsize for k, v in one.items())
    preload = size * (len(train_idx) + len(val_idx)) <= PRELOAD_BYTES
  train_src = ActionBatches(dataset, skill, train_idx, bs, seed=int(seed), shuffle=True, augment=True,
                            preload=bool(preload))
  val_src = None
  if len(val_idx):
    val_src = ActionBatches(dataset, skill, val_idx, min(bs, len(val_idx)), shuffle=False, augment=False,
                            preload=bool(preload))

  net = config.network(skill, obs)
  module = init_from_observation(net, sigma_o, nnx.Rngs(int(seed)))
  graphdef, params = nnx.split(module, nnx.Param)
  mconfig = model_config(net, grid)
  record = dict(
      model=mconfig, training=config.to_dict(),
      data=dict(folder=data_dir, seed=getattr(dataset, "seed", None), skill=skill, val_fraction=float(val_fraction),
                success_only=bool(config.success_only), **counts), init=dict(checkpoint=init_path, cnabu=obs.to_dict()),
      parameters=count_params(module))
  if command is None and isinstance(preset, str):
    command = train_command(skill, data_dir if data_dir is not None else "DIR", out_dir, preset, resume, steps,
                            val_fraction, seed)
    if init is not None:
      command += " " + shlex.join(["--init", init_path or "<an ObservationCNABU module>"])
  elif command is None:
    command = (f"python: msmem_jax.train.action.train_action({data_dir!r}, {out_dir!r}, {skill!r}, <the "
               f"ActionTrainConfig under 'training'>, init={init_path!r}, resume={bool(resume)}, steps={steps}, "
               f"val_fraction={float(val_fraction)!r}, seed={int(seed)})")
  record_run(out_dir, record, command, resume, "training")
  loss_fn = ActionLoss.from_config(config, grid, skill)
  return fit(graphdef, params, loss_fn, train_src, train_cfg, workdir=out_dir, model_config=mconfig, val=val_src,
             resume=resume, max_steps=steps)


def run_summary(result: FitResult, start_step: int = 0, metrics: Sequence[str] = SUMMARY_METRICS) -> dict:
  """`runs.run_summary` of a σ_p / σ_g run (`SUMMARY_METRICS` by default)."""
  return runs.run_summary(result, start_step, metrics)
