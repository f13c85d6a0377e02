r"""The learned push and grasp belief updates σ_p and σ_g (MEM's push CNABU, MS-MEM's grasp CNABU), in Flax NNX.

One module, `ActionCNABU`, serves both skills (``ActionCNABUConfig.skill``): it extends the observation CNABU σ_o's
trunk (`models.cnabu.UNet2D`, height as channels, the ``"shared"`` semantic head) with the action's inputs and a
change head, and mixes its output with the belief it was given.

**Inputs**, per top-down cell ``(i, j)`` (``B`` scenes or candidates, grid ``(nx, ny, nz)``, ``C`` classes):

* σ_o's whole input layout (`ObservationCNABU.inputs`) for an **empty observation**: the pre-action Beta evidence
  (``2·nz``, normalised by `normalize_evidence`), the occupied and free masks all 0 (``nz`` + ``nz`` channels of
  −1 after `signed_mask`), the pre-action Dirichlet (``C``, normalised) and the class one-hot with only its last
  channel, "not observed", set (``C + 1``). These ``4·nz + 2·C + 1`` channels come first and in σ_o's order, so
  σ_o's first-layer weights apply to them unchanged (`init_from_observation`);
* the tool's **swept volume** ``(nx, ny, nz)`` → ``nz`` channels, signed ``{0, 1} → {−1, 1}`` like σ_o's masks;
* for a push only, two one-hot **cell maps** ``(nx, ny)``: the cells of the push's start and end points
  (`cell_map` of `GridSpec.cell_of`), raw ``{0, 1}`` like σ_o's class one-hot (an all-zero map where the point
  lies off the grid). A grasp has no motion parameters (MS-MEM: σ_g is the push CNABU "besides the removal of
  motion parametrization"): its swept volume alone says where the gripper goes.

``4·nz + 2·C + 1 + nz (+ 2)`` channels in all (``ActionCNABUConfig.in_features``).

**Outputs.** The trunk's 1×1 head emits σ_o's ``2·nz + C`` channels (per-voxel Beta evidence, channel ``2z`` α
and ``2z + 1`` β; then the cell's Dirichlet) and two more: the **change evidence** ``(e_c, e_u)`` of the cell
(changed, unchanged), a Beta with α = changed. Every evidence is ``g(x) + 1 + ε`` (σ_o's ``evidence_activation``
``g`` and ``epsilon``); the change channels' pre-activation is first multiplied by ``change_scale`` (below).

**Evidence mixing** (MEM's post-processing). With the cell's change probability

.. math:: d = \frac{e_c}{e_c + e_u} \in (0, 1),

the predicted belief mixes the evidence parameters of the prior (the input belief) and of the network, per column
for all its voxels and for the cell's Dirichlet:

.. math:: \alpha'_{ijz} = (1 - d_{ij})\,\alpha^{\rm prior}_{ijz} + d_{ij}\,\alpha^{\rm net}_{ijz}, \qquad
          \beta'_{ijz} = (1 - d_{ij})\,\beta^{\rm prior}_{ijz} + d_{ij}\,\beta^{\rm net}_{ijz}, \qquad
          \gamma'_{ijc} = (1 - d_{ij})\,\gamma^{\rm prior}_{ijc} + d_{ij}\,\gamma^{\rm net}_{ijc}

(`mix_evidence`). Where the network is sure nothing changed (d → 0) the belief passes through untouched; where it
is sure the column changed (d → 1) its prediction replaces the prior. A convex mix of positive evidence stays
positive, so the output is a valid belief whatever the input's evidence (a calibrated σ_o belief may hold
evidence below 1).

**Initialisation from σ_o** (MS-MEM trains σ_g "with the observation CNABU network as a starting point"; the same
here for σ_p). `init_from_observation` copies every weight of a shared-head `ObservationCNABU`'s trunk; the first
convolution's kernel (and the optional ``input_skip`` convolution's) gets zero rows for the extra input channels,
so the module's raw occupancy and semantic outputs are exactly σ_o's for the same belief and an empty view. The
head gets two new output columns for the change evidence (`ActionCNABU.__init__`, also for a fresh module):

* the bias ``(b_c, b_u) = (1, g^{-1}(e_u − 1 − ε)) / s`` with ``e_c = g(1) + 1 + ε`` and
  ``e_u = e_c·(1 − d_0) / d_0`` (``s`` = ``change_scale``), so that a cell starts near the change probability
  ``d_0 = initial_change`` (default 0.05): the untrained module is almost the identity on the belief. ``b_c = 1``
  (not a large negative number) keeps the changed channel off its activation's flat part;
* the conv's random initial kernel divided by ``s``: the change logits then vary by O(1) around the bias (with
  the shipped σ_o, ``d_0`` = 0.05: ``d`` in [0.025, 0.135] on push data), and the change loss reaches the trunk
  from the first step. With a zero kernel, the change head and the zero input rows of the action's channels
  start at a saddle point, each waiting for the other to move: measured on 300 examples of push data (small
  grid, shipped σ_o, batches of 4, lr 5e-4, ``s`` = 10), after 200 steps the mean ``d`` on the validation's
  changed / unchanged cells was 0.25 / 0.10 (cell IoU of ``d > ½``: 0.20) from a zero kernel and 0.45 / 0.15
  (0.37) from the random one.

**The change scale** ``s`` (``change_scale``, default 10; not in MEM). The change logits are ``s`` times the
head's outputs. A confident change evidence needs logits of tens (``e_u`` ≈ 40 at ``d_0`` = 0.05 must fall to
about 1 where a column changes), while Adam moves every weight by about the learning rate per step whatever its
gradient, so at MEM's 5e-4 the change head alone would need thousands of steps; ``s`` is a learning-rate
multiplier of that head. Measured as above (200 steps): with ``s = 10`` the mean ``d`` on the validation's
changed / unchanged cells reached 0.45 / 0.15 (cell IoU 0.37), with ``s = 1`` 0.14 / 0.07 (IoU 0).

**Geometric input** (``geometric_input``; not in MEM). The network can also be given the rule-based predictor's
answer for the same action (`planner.predictors.GeometricPredictor`, default config: the first-touched object moved
rigidly by a push, the object under the grasp centre removed, swept voxels freed, disturbed neighbours reset):
its expected occupancy per voxel (``nz`` channels, ``2p − 1``) and a cell map of the cells it changed (1 channel,
raw), after the action's other channels (`geometric_inputs`, computed inside the jitted step from the same belief
and action arguments; for training on the unmirrored example, then mirrored with it). The network then learns a
correction of the rule — where objects really go, which neighbours really move — instead of the whole update from
scratch. The rows of these channels start at zero in `init_from_observation`, like the other action channels.

**The change gate** (``change_threshold``, default ½; not in MEM). The predicted belief keeps the prior exactly in
every column whose ``d`` is at most the threshold: ``d ← d·[d > ½]`` in the mixing. MEM mixes everywhere, and a
small ``d`` then still overwrites *weak* prior evidence — the low-evidence voxels of σ_o's map completion, where a
few units of network evidence flip which side of ½ a voxel is on — in columns the change head itself calls
unchanged. Measured on the validation scenes of the small-preset action data (this project's first σ_g, trained
with soft mixing): the change-voxel IoU against the truth was 0.57 with MEM's mixing and 0.80 with the gate, at the
same occupancy and semantic mIoU (0.766, 0.448); σ_p 0.30 and 0.34. Setting ``d = 1`` above the gate instead was
worse for pushes (0.24). Training mixes softly (``gate=False``: every column's ``d`` gets the gradient of the
occupancy and semantic losses); the predictor methods and the validation metrics gate.

**Voxel change** (``voxel_change``; not in MEM). The head also emits a change evidence per voxel
``(e_c, e_u)_{ijz}`` (``2·nz`` channels after the column's two, initialised like them), and the occupancy mixes
per voxel with its own ``d_{ijz}`` (gated alike), the Dirichlet still with the column's ``d_{ij}``. Training adds
the voxel term ``mean_{ijz} ℓ_Beta(e_c, e_u; o^{after}_{ijz} ≠ o^{before}_{ijz})`` on the true voxel flips
(`train.action.ActionLoss`). Why: measured on the validation scenes of the small-preset push data with the σ_p of
the geometric input, the network's own occupancy is right where voxels truly change — taking it in exactly the
truly changed voxels scores a change-voxel IoU of 0.87, in exactly the truly changed columns 0.67 — while its
column gate finds the changed columns with a cell IoU of only 0.37 (0.376 overall). A changed column holds both
changed voxels and unchanged ones, whose network occupancy need not match the belief's.

**Mirror average** (``mirror_average``; not in MEM). The shelf is symmetric about its mid-plane, and training
augments with the x-mirror (`train.action.ActionLoss.augment`). With this flag the predictor methods run the
network on the action's inputs and on their x-mirror (the grid's ``nx`` axis reversed; the start and end cell maps
and the geometric input are computed first and mirrored with the rest), mirror the second run's outputs back,
average the two runs' raw evidence (network belief, column and voxel change evidence: means of positive numbers),
and then gate and mix as above (`mirrored_average`, `raw_outputs`). ``__call__`` itself (the training path) is one run.

**The semantic head** must be ``"shared"`` (σ_o's tiny and small presets, and every shipped σ_o). MEM's second
semantic U-Net (``"unet"``, σ_o's paper preset) is not offered for the action updates: `ActionCNABUConfig.preset`
uses the preset's widths with the shared head.

**In the planner.** `ActionCNABU.push` and `ActionCNABU.grasp` have the signatures of
`planner.predictors.Predictor`'s σ_p and σ_g without ``params`` (`models.seam.nnx_predictor` wraps them): a single
candidate and a single scene, pure, ``jax.jit``- and ``jax.vmap``-able over candidates (`predict_pushes`).
`load_action_cnabu` rebuilds a trained module from a checkpoint of ``msmem train push`` / ``msmem train grasp``
(`msmem_jax.train.action`). Training (the loss, the data): `msmem_jax.train.action`.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from msmem_jax.belief import Belief
from msmem_jax.geometry.grid import GRID_PRESETS, GridSpec
from msmem_jax.models._config import jsonable, known_fields
from msmem_jax.planner.predictors import GeometricPredictor, GeometricPredictorConfig
from msmem_jax.models.cnabu import (CNABU_PRESETS, EVIDENCE_ACTIVATIONS, CNABUConfig, ObservationCNABU, UNet2D,
                                    normalize_evidence, pack_heights, signed_mask, unpack_heights)

__all__ = [
    "CHECKPOINT_MODEL", "SKILLS", "ActionCNABU", "ActionCNABUConfig", "ActionOutput", "cell_map", "change_probability",
    "geometric_inputs", "init_from_observation", "load_action_cnabu", "mirrored_average", "mix_evidence",
    "model_config", "raw_outputs"
]

#: The ``model`` entry of an `ActionCNABU` checkpoint's ``config.json`` (`load_action_cnabu`).
CHECKPOINT_MODEL = "ActionCNABU"
#: The skills an `ActionCNABU` is built for.
SKILLS = ("push", "grasp")
#: How to train one (`load_action_cnabu`'s error message).
TRAIN_COMMAND = "msmem train push --data DIR --out runs/sigma_p (or msmem train grasp --data DIR --out runs/sigma_g)"
#: The changed channel's initial bias (module docstring, "Initialisation from σ_o").
CHANGED_BIAS = 1.0


def _number(name: str, v, lo: float, hi: float = math.inf) -> float:
  """``v`` as a float in the open interval ``(lo, hi)``."""
  if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo < v < hi:
    bounds = f"> {lo:g}" if hi == math.inf else f"in ({lo:g}, {hi:g})"
    raise ValueError(f"ActionCNABUConfig.{name} must be a finite number {bounds}, got {v!r}")
  return float(v)


@dataclasses.dataclass(frozen=True)
class ActionCNABUConfig:
  """The push or grasp CNABU's architecture (hashable: it is part of the module's static `nnx.GraphDef`).

  Attributes:
    skill: ``"push"`` (σ_p: swept volume and the start and end cells) or ``"grasp"`` (σ_g: the swept volume).
    observation: the σ_o trunk it extends (`CNABUConfig`; ``semantic_head`` must be ``"shared"``).
    focus: ``f`` of the training loss's per-cell weight ``1 + (f − 1)·changed`` (`train.action.ActionLoss`);
      kept here because the model's checkpoints record how it was trained to weigh changed cells.
    initial_change: the change probability ``d_0`` in (0, ½) the cells start near (the change head's bias).
    change_scale: ``s``, the factor of the change head's pre-activation (module docstring, "The change scale").
    geometric_input: also feed the network the geometric rule's prediction for the same action (module docstring,
      "Geometric input"; not in MEM).
    change_threshold: a column whose change probability ``d`` is at most this keeps the prior belief exactly
      (module docstring, "The change gate"; 0: MEM's soft mixing everywhere).
    voxel_change: also predict a change probability per voxel and mix the occupancy per voxel with it (module
      docstring, "Voxel change"; not in MEM). The column's ``d`` still mixes the cell's Dirichlet.
    mirror_average: the predictor methods average the network's run on the belief and on its x-mirror (module
      docstring, "Mirror average"; not in MEM). Twice the compute per prediction; training is unchanged.
  """

  skill: str
  observation: CNABUConfig
  focus: float = 10.0
  initial_change: float = 0.05
  change_scale: float = 10.0
  geometric_input: bool = False
  change_threshold: float = 0.5
  voxel_change: bool = False
  mirror_average: bool = False

  def __post_init__(self):
    if self.skill not in SKILLS:
      raise ValueError(f"ActionCNABUConfig.skill must be one of {SKILLS}, got {self.skill!r}")
    if not isinstance(self.observation, CNABUConfig):
      raise ValueError(f"ActionCNABUConfig.observation must be a CNABUConfig, got {type(self.observation).__name__}")
    if self.observation.semantic_head != "shared":
      raise ValueError(f"ActionCNABUConfig.observation.semantic_head must be 'shared' (the trunk's head emits the "
                       f"classes), got {self.observation.semantic_head!r}")
    object.__setattr__(self, "focus", _number("focus", self.focus, 0.0))
    object.__setattr__(self, "initial_change", _number("initial_change", self.initial_change, 0.0, 0.5))
    object.__setattr__(self, "change_scale", _number("change_scale", self.change_scale, 0.0))
    t = self.change_threshold
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not 0.0 <= t < 1.0:
      raise ValueError(f"ActionCNABUConfig.change_threshold must be a number in [0, 1), got {t!r}")
    object.__setattr__(self, "change_threshold", float(t))
    for name in ("geometric_input", "voxel_change", "mirror_average"):
      if not isinstance(getattr(self, name), bool):
        raise ValueError(f"ActionCNABUConfig.{name} must be a bool, got {getattr(self, name)!r}")

  # ------------------------------------------------------------------------------------ channels
  @property
  def nz(self) -> int:
    return self.observation.nz

  @property
  def n_classes(self) -> int:
    return self.observation.n_classes

  @property
  def extra_features(self) -> int:
    """The action's input channels after σ_o's: ``nz`` (swept volume) ``+ 2`` (start and end cells) for a push
    ``+ nz + 1`` (the geometric rule's occupancy and changed cells) with ``geometric_input``."""
    return self.nz + (2 if self.skill == "push" else 0) + (self.nz + 1 if self.geometric_input else 0)

  @property
  def in_features(self) -> int:
    """Trunk input channels: σ_o's ``4·nz + 2·C + 1`` and `extra_features`."""
    return self.observation.in_features + self.extra_features

  @property
  def change_features(self) -> int:
    """The head's change channels (its last ones): the column's ``(e_c, e_u)``, then with ``voxel_change`` the
    voxels' (``2·nz``, channel ``2z`` changed and ``2z + 1`` unchanged, like the Beta channels)."""
    return 2 + (2 * self.nz if self.voxel_change else 0)

  @property
  def out_features(self) -> int:
    """Head channels: ``2·nz`` (Beta) ``+ C`` (Dirichlet) ``+`` `change_features`."""
    return 2 * self.nz + self.n_classes + self.change_features

  def change_bias(self) -> tuple[float, float]:
    """``(b_c, b_u)``: the change logits that give the change probability ``initial_change`` (module docstring; the
    head's bias is these divided by ``change_scale``)."""
    o = self.observation
    g = {"softplus": lambda x: math.log1p(math.exp(x)), "relu": lambda x: max(x, 0.0)}[o.evidence_activation]
    e_c = g(CHANGED_BIAS) + 1.0 + o.epsilon
    d0 = self.initial_change
    target = e_c * (1.0 - d0) / d0 - 1.0 - o.epsilon  # g(b_u) must equal this: > e_c − 1 − ε > 0 for d0 < ½
    if o.evidence_activation == "relu":
      return CHANGED_BIAS, target
    return CHANGED_BIAS, target + math.log(-math.expm1(-target))  # softplus⁻¹(t) = t + log(1 − e^−t)

  # ---------------------------------------------------------------------------------------- JSON
  def to_dict(self) -> dict:
    """The config as JSON-able builtins (``observation`` as `CNABUConfig.to_dict`); `from_dict` is its inverse."""
    return jsonable(dataclasses.asdict(self))

  @classmethod
  def from_dict(cls, data: Mapping[str, Any]) -> "ActionCNABUConfig":
    """The config of `to_dict`'s output.

    Raises:
      ValueError: ``data`` is not a mapping, has unknown fields, lacks ``skill`` or ``observation``, or holds a bad
        value (the message names the field).
    """
    fields = known_fields(cls, data, "ActionCNABUConfig")
    for name in ("skill", "observation"):
      if name not in fields:
        raise ValueError(f"ActionCNABUConfig.from_dict: the field {name!r} is required")
    fields["observation"] = CNABUConfig.from_dict(fields["observation"])
    return cls(**fields)

  # ------------------------------------------------------------------------------------- presets
  @classmethod
  def preset(cls, name: str, skill: str, grid: GridSpec | None = None, **fields) -> "ActionCNABUConfig":
    """The ``skill``'s CNABU on the σ_o preset ``name`` (`CNABUConfig.preset`: ``"tiny"``, ``"small"``,
    ``"paper"``) with the shared semantic head, on ``grid`` (default: `GridSpec.preset` of the same name).

    ``fields`` override this config's fields (``focus``, ``initial_change``) or, by their names, the σ_o config's
    (``n_classes=6``, ``widths=(8, 16)``).

    Raises:
      ValueError: an unknown preset, skill or field, or a bad value.
    """
    if name not in CNABU_PRESETS:
      raise ValueError(f"unknown action CNABU preset {name!r}; choose one of {sorted(CNABU_PRESETS)}")
    own = {f.name for f in dataclasses.fields(cls)} - {"skill", "observation"}
    top = {k: v for k, v in fields.items() if k in own}
    rest = {k: v for k, v in fields.items() if k not in own}
    known = {f.name for f in dataclasses.fields(CNABUConfig)}
    unknown = sorted(set(rest) - known)
    if unknown:
      raise ValueError(f"unknown ActionCNABUConfig / CNABUConfig field(s) {unknown}")
    if grid is None:
      grid = GridSpec.preset(name) if name in GRID_PRESETS else None
    obs = CNABUConfig.preset(name, grid=grid, **{"semantic_head": "shared", **rest})
    return cls(skill=skill, observation=obs, **top)


class ActionOutput(NamedTuple):
  """What `ActionCNABU.__call__` returns (leading batch axes as its inputs').

  Attributes:
    occupancy: ``(…, nx, ny, nz, 2)`` the predicted Beta evidence after the action (mixed, `mix_evidence`).
    semantic: ``(…, nx, ny, C)`` the predicted Dirichlet after the action (mixed).
    change: ``(…, nx, ny, 2)`` the change evidence ``(e_c, e_u)`` (changed, unchanged).
    net_occupancy: ``(…, nx, ny, nz, 2)`` the network's own Beta evidence (before mixing).
    net_semantic: ``(…, nx, ny, C)`` the network's own Dirichlet (before mixing).
    voxel_change: ``(…, nx, ny, nz, 2)`` the voxels' change evidence with ``voxel_change``, else None.
  """

  occupancy: jax.Array
  semantic: jax.Array
  change: jax.Array
  net_occupancy: jax.Array
  net_semantic: jax.Array
  voxel_change: jax.Array | None = None


def change_probability(change):
  """``d = e_c / (e_c + e_u)`` of change evidence ``(…, 2)``: the expected probability that a column changed."""
  change = jnp.asarray(change)
  return change[..., 0] / (change[..., 0] + change[..., 1])


def mix_evidence(prior_occupancy, prior_semantic, net_occupancy, net_semantic, change, threshold: float = 0.0,
                 voxel_change=None):
  r"""MEM's evidence mixing (module docstring): ``(1 − d)·prior + d·net`` per column, ``d`` = `change_probability`,
  with the change gate: ``d`` is taken as 0 where it is at most ``threshold`` (0: no gate). With
  ``voxel_change`` the occupancy mixes per voxel with the voxels' own ``d`` (gated alike) and only the Dirichlet
  with the column's.

  Args:
    prior_occupancy, net_occupancy: ``(…, nx, ny, nz, 2)`` Beta evidence.
    prior_semantic, net_semantic: ``(…, nx, ny, C)`` Dirichlet concentrations.
    change: ``(…, nx, ny, 2)`` change evidence ``(e_c, e_u)``.
    threshold: the gate (`ActionCNABUConfig.change_threshold`).
    voxel_change: ``(…, nx, ny, nz, 2)`` per-voxel change evidence, or None (per column).

  Returns:
    ``(occupancy (…, nx, ny, nz, 2), semantic (…, nx, ny, C))``.
  """

  def gated(ch):
    d = change_probability(ch)
    return jnp.where(d > threshold, d, 0.0) if threshold > 0 else d

  d = gated(change)
  dv = d[..., None] if voxel_change is None else gated(voxel_change)
  occ = (1.0 - dv)[..., None] * prior_occupancy + dv[..., None] * net_occupancy
  sem = (1.0 - d)[..., None] * prior_semantic + d[..., None] * net_semantic
  return occ, sem


def cell_map(xy, grid: GridSpec):
  """``(…, nx, ny)`` float32 one-hot of the top-down cell of the points ``xy`` ``(…, 2)`` (`GridSpec.cell_of`);
  all zeros where a point lies off the grid."""
  i, j, ok = grid.cell_of(jnp.asarray(xy, jnp.float32))
  nx, ny = grid.shape[:2]
  hit = ((jnp.arange(nx)[:, None] == i[..., None, None]) & (jnp.arange(ny)[None, :] == j[..., None, None]) &
         ok[..., None, None])
  return hit.astype(jnp.float32)


def geometric_inputs(skill: str, occupancy, semantic, swept, grid: GridSpec, start_xy=None, end_xy=None,
                     center_xy=None, config: GeometricPredictorConfig = GeometricPredictorConfig()):
  """The geometric rule's prediction for one action, as the network's extra input (module docstring, "Geometric
  input"): ``(p (nx, ny, nz), changed (nx, ny))`` float32 — the expected occupancy α/(α + β) of
  `planner.predictors.GeometricPredictor`'s σ_p / σ_g, and the cells where it changed the belief (any of the
  column's evidence or the cell's Dirichlet). Single action; vmap for a batch."""
  belief = Belief(jnp.asarray(occupancy, jnp.float32), jnp.asarray(semantic, jnp.float32))
  rule = GeometricPredictor(config)
  if skill == "push":
    out = rule.push(None, belief, start_xy, end_xy, swept, grid)
  else:
    out = rule.grasp(None, belief, center_xy, swept, grid)
  p = out.occupancy[..., 0] / (out.occupancy[..., 0] + out.occupancy[..., 1])
  moved = (jnp.any(jnp.abs(out.occupancy - belief.occupancy) > 1e-6, axis=(-2, -1))
           | jnp.any(jnp.abs(out.semantic - belief.semantic) > 1e-6, axis=-1))
  return p.astype(jnp.float32), moved.astype(jnp.float32)


def _check_input(name: str, x, shape: tuple):
  if tuple(jnp.shape(x)) != shape:
    raise ValueError(f"{name} must have shape {shape}, got {tuple(jnp.shape(x))}")


class ActionCNABU(nnx.Module):
  """σ_p or σ_g: (pre-action belief, swept volume[, start and end cells]) → the belief after the action (module
  docstring).

  Attributes:
    config: its `ActionCNABUConfig` (static).
    trunk: the `UNet2D` (``config.out_features`` outputs).
    trunk_skip: the 1×1 input skip (σ_o's ``input_skip`` only).
  """

  def __init__(self, config: ActionCNABUConfig, *, rngs: nnx.Rngs):
    if not isinstance(config, ActionCNABUConfig):
      raise ValueError(f"config must be an ActionCNABUConfig, got {type(config).__name__}")
    self.config = config
    o = config.observation
    kw = dict(norm=o.norm, groups=o.norm_groups, activation=o.activation, rngs=rngs)
    self.trunk = UNet2D(config.in_features, config.out_features, o.widths, **kw)
    head = self.trunk.head
    n = config.change_features
    kernel = head.kernel[...]
    head.kernel[...] = kernel.at[..., -n:].set(kernel[..., -n:] / config.change_scale)
    bias = jnp.tile(jnp.asarray(config.change_bias(), jnp.float32), n // 2) / config.change_scale
    head.bias[...] = head.bias[...].at[-n:].set(bias.astype(head.bias.dtype))
    if o.input_skip:
      self.trunk_skip = nnx.Conv(config.in_features, config.out_features, (1, 1), use_bias=False, rngs=rngs)
      self.trunk_skip.kernel[...] = self.trunk_skip.kernel[...].at[..., -n:].set(0.0)

  def _evidence(self, x):
    o = self.config.observation
    return EVIDENCE_ACTIVATIONS[o.evidence_activation](x) + 1.0 + o.epsilon

  def inputs(self, occupancy, semantic, swept, start_cell_map=None, end_cell_map=None, geometric=None):
    """The trunk's normalised input ``(B, nx, ny, in_features)`` (module docstring's order; arguments as
    `__call__`, batched): σ_o's channels for an empty view, then the swept volume (signed), then for a push the
    start and end cell maps (raw), then with ``geometric_input`` the rule's occupancy (``2p − 1``) and changed
    cells (raw)."""
    o = self.config.observation
    b, nx, ny = jnp.shape(occupancy)[:3]
    unseen = jnp.full((b, nx, ny, o.nz), -1.0, jnp.float32)  # signed_mask of the empty occupied / free masks
    classes = jnp.broadcast_to(jax.nn.one_hot(o.n_classes, o.n_classes + 1, dtype=jnp.float32),
                               (b, nx, ny, o.n_classes + 1))
    parts = [
        pack_heights(normalize_evidence(occupancy, o.max_alpha)), unseen, unseen,
        normalize_evidence(semantic, o.max_alpha), classes,
        signed_mask(swept)
    ]
    if self.config.skill == "push":
      parts += [jnp.asarray(start_cell_map, jnp.float32)[..., None], jnp.asarray(end_cell_map, jnp.float32)[..., None]]
    if self.config.geometric_input:
      p, changed = geometric
      parts += [2.0 * jnp.asarray(p, jnp.float32) - 1.0, jnp.asarray(changed, jnp.float32)[..., None]]
    return jnp.concatenate(parts, axis=-1)

  def __call__(self, occupancy, semantic, swept, start_cell_map=None, end_cell_map=None, geometric=None,
               gate: bool = True) -> ActionOutput:
    """One σ_p / σ_g step. Arrays carry a leading batch axis ``B`` (or none, for a single scene).

    Args:
      occupancy: ``(B, nx, ny, nz, 2)`` the pre-action Beta evidence (α, β).
      semantic: ``(B, nx, ny, C)`` the pre-action Dirichlet.
      swept: ``(B, nx, ny, nz)`` bool (or 0 / 1): the voxels the tool sweeps.
      start_cell_map, end_cell_map: ``(B, nx, ny)`` one-hot maps of the push's start and end cells (`cell_map`);
        a push needs both, a grasp takes neither.
      geometric: with ``geometric_input`` (only then), ``(p (B, nx, ny, nz), changed (B, nx, ny))`` of
        `geometric_inputs`.
      gate: apply the change gate (``change_threshold``) to the mixing; training mixes without it (``False``:
        `train.action.ActionLoss`), the predictor methods with it.

    Returns:
      An `ActionOutput`: the mixed belief, the change evidence and the network's own belief.

    Raises:
      ValueError: shapes that do not fit the config, cell maps missing for a push or given for a grasp.
    """
    c = self.config
    o = c.observation
    push = c.skill == "push"
    if push and (start_cell_map is None or end_cell_map is None):
      raise ValueError("the push CNABU needs start_cell_map and end_cell_map (cell_map of start_xy and end_xy)")
    if not push and (start_cell_map is not None or end_cell_map is not None):
      raise ValueError("the grasp CNABU has no motion parameters: pass no start_cell_map / end_cell_map")
    if c.geometric_input != (geometric is not None):
      raise ValueError("pass geometric=(p, changed) (geometric_inputs) exactly when config.geometric_input is on")
    single = jnp.ndim(occupancy) == 4
    maps = (start_cell_map, end_cell_map) if push else ()
    if single:
      occupancy, semantic, swept = (jnp.asarray(a)[None] for a in (occupancy, semantic, swept))
      maps = tuple(jnp.asarray(m)[None] for m in maps)
      if geometric is not None:
        geometric = tuple(jnp.asarray(g)[None] for g in geometric)
    if jnp.ndim(occupancy) != 5 or jnp.shape(occupancy)[-2:] != (o.nz, 2):
      raise ValueError(f"occupancy must have shape (B, nx, ny, nz = {o.nz}, 2), got {jnp.shape(occupancy)}")
    b, nx, ny = jnp.shape(occupancy)[:3]
    _check_input("semantic", semantic, (b, nx, ny, o.n_classes))
    _check_input("swept", swept, (b, nx, ny, o.nz))
    for name, m in zip(("start_cell_map", "end_cell_map"), maps):
      _check_input(name, m, (b, nx, ny))
    if geometric is not None:
      _check_input("geometric p", geometric[0], (b, nx, ny, o.nz))
      _check_input("geometric changed", geometric[1], (b, nx, ny))
    x = self.inputs(occupancy, semantic, swept, *maps, geometric=geometric)
    y = self.trunk(x)
    if o.input_skip:
      y = y + self.trunk_skip(x)
    k = 2 * o.nz
    net_occ = self._evidence(unpack_heights(y[..., :k], 2))
    net_sem = self._evidence(y[..., k:k + o.n_classes])
    j = k + o.n_classes
    change = self._evidence(c.change_scale * y[..., j:j + 2])
    voxel = self._evidence(c.change_scale * unpack_heights(y[..., j + 2:], 2)) if c.voxel_change else None
    occ, sem = mix_evidence(jnp.asarray(occupancy, jnp.float32), jnp.asarray(semantic, jnp.float32), net_occ, net_sem,
                            change, c.change_threshold if gate else 0.0, voxel_change=voxel)
    out = ActionOutput(occ, sem, change, net_occ, net_sem, voxel)
    if single:
      return ActionOutput(*(None if a is None else a[0] for a in out))
    return out

  # --------------------------------------------------------------------------- predictor methods
  def _check(self, skill: str, belief: Belief, grid: GridSpec):
    c = self.config
    if c.skill != skill:
      raise ValueError(f"this ActionCNABU is σ for {c.skill!r}: call its {c.skill}() method, not {skill}()")
    if not isinstance(grid, GridSpec):
      raise ValueError(f"grid must be a GridSpec, got {type(grid).__name__}")
    belief.validate(grid)
    if grid.shape[2] != c.nz or belief.n_classes != c.n_classes:
      raise ValueError(f"the network was built for nz = {c.nz} and {c.n_classes} classes; got grid.shape "
                       f"{grid.shape} and a belief with {belief.n_classes} classes")

  def push(self, belief: Belief, start_xy, end_xy, swept, grid: GridSpec) -> Belief:
    """σ_p of one push: the belief after pushing from ``start_xy`` to ``end_xy`` (world metres, ``(2,)``) with the
    tool sweeping ``swept`` ``(nx, ny, nz)`` (`planner.predictors.Predictor.push` without ``params``).

    Raises:
      ValueError: a grasp CNABU, or a belief / grid the network was not built for.
    """
    self._check("push", belief, grid)
    return self._predict(belief, swept, *self.action_inputs(belief, swept, grid, start_xy=start_xy, end_xy=end_xy))

  def action_inputs(self, belief: Belief, swept, grid: GridSpec, *, start_xy=None, end_xy=None,
                    center_xy=None) -> tuple[tuple, tuple | None]:
    """``(maps, geometric)``: the inputs of one action that `__call__` takes beside the belief and the swept
    volume — a push's ``(cell_map(start_xy), cell_map(end_xy))`` (``()`` for a grasp) and, with
    ``geometric_input``, `geometric_inputs` of the action (else None); what `push` / `grasp` pass (single
    action)."""
    c = self.config
    geo = None
    if c.geometric_input:
      kw = dict(start_xy=start_xy, end_xy=end_xy) if c.skill == "push" else dict(center_xy=center_xy)
      geo = geometric_inputs(c.skill, belief.occupancy, belief.semantic, swept, grid, **kw)
    maps = (cell_map(start_xy, grid), cell_map(end_xy, grid)) if c.skill == "push" else ()
    return maps, geo

  def _predict(self, belief: Belief, swept, maps: tuple, geo) -> Belief:
    """The predicted belief of one action: one gated run, or with ``mirror_average`` `mirrored_average`'s."""
    if not self.config.mirror_average:
      out = self(belief.occupancy, belief.semantic, swept, *maps, geometric=geo)
      return Belief(out.occupancy, out.semantic)
    occ, sem = mirrored_average(self, belief.occupancy, belief.semantic, swept, maps, geo)
    return Belief(occ, sem)

  def grasp(self, belief: Belief, center_xy, swept, grid: GridSpec) -> Belief:
    """σ_g of one grasp: the belief after the gripper sweeps ``swept`` ``(nx, ny, nz)`` and lifts what it holds
    (`planner.predictors.Predictor.grasp` without ``params``). ``center_xy`` is not an input of the network: σ_g has
    no motion parameters (MS-MEM), the swept volume places the grasp; only the geometric rule of
    ``geometric_input`` uses it.

    Raises:
      ValueError: a push CNABU, or a belief / grid the network was not built for.
    """
    self._check("grasp", belief, grid)
    return self._predict(belief, swept, *self.action_inputs(belief, swept, grid, center_xy=center_xy))


def raw_outputs(model: ActionCNABU, occupancy, semantic, swept, maps: tuple = (), geometric=None,
                mirror: bool = False) -> tuple:
  """The network's ungated raw evidence for one action, ``(net_occupancy, net_semantic, change, voxel_change)``
  (`ActionOutput`'s fields; ``voxel_change`` None without the voxel head), before mixing. With ``mirror``: the
  mean of the run on the inputs and the run on their x-mirror (axis 0 reversed), mirrored back (module
  docstring, "Mirror average"). Arguments as `mirrored_average`."""

  def run(flip: bool):
    f = (lambda x: jnp.flip(jnp.asarray(x), axis=0)) if flip else jnp.asarray
    out = model(f(occupancy), f(semantic), f(swept), *(f(m) for m in maps),
                geometric=None if geometric is None else tuple(f(g) for g in geometric), gate=False)
    return [None if a is None else f(a) for a in (out.net_occupancy, out.net_semantic, out.change, out.voxel_change)]

  outs = run(False)
  if mirror:
    outs = [None if x is None else 0.5 * (x + y) for x, y in zip(outs, run(True))]
  return tuple(outs)


def mirrored_average(model: ActionCNABU, occupancy, semantic, swept, maps: tuple = (), geometric=None):
  """The mirror average of one action (module docstring, "Mirror average"): ``model`` run on the inputs and on
  their x-mirror (axis 0 of the single-scene arrays reversed), the second run's outputs mirrored back, the raw
  evidence of the two runs averaged, then gated (``config.change_threshold``) and mixed with the input belief.

  Args:
    model: an `ActionCNABU` (its ``mirror_average`` flag is not read).
    occupancy, semantic, swept: the single-scene inputs of `ActionCNABU.__call__` (no batch axis).
    maps: a push's ``(start_cell_map, end_cell_map)``; ``()`` for a grasp.
    geometric: `geometric_inputs`'s ``(p, changed)`` with ``geometric_input``, else None.

  Returns:
    ``(occupancy (nx, ny, nz, 2), semantic (nx, ny, C))``: the predicted belief's evidence.
  """

  net_occ, net_sem, change, voxel = raw_outputs(model, occupancy, semantic, swept, maps, geometric, mirror=True)
  return mix_evidence(jnp.asarray(occupancy, jnp.float32), jnp.asarray(semantic, jnp.float32), net_occ, net_sem,
                      change, model.config.change_threshold, voxel_change=voxel)


# ------------------------------------------------------------------------------------ from σ_o
def _key_names(path) -> tuple:
  return tuple(getattr(k, "key", getattr(k, "idx", k)) for k in path)


def init_from_observation(config: ActionCNABUConfig, sigma_o: ObservationCNABU, rngs: nnx.Rngs) -> ActionCNABU:
  """An `ActionCNABU` whose trunk is ``sigma_o``'s (module docstring, "Initialisation from σ_o").

  Every weight of ``sigma_o`` is copied; the first convolution's kernel (and the input skip's) gets zero rows for
  the action's input channels; the head's change columns keep the fresh module's initialisation (a small random
  kernel and `ActionCNABUConfig.change_bias` / ``change_scale``).
  The result's ``net_occupancy`` / ``net_semantic`` equal ``sigma_o``'s outputs on the same belief and an empty
  view (to float rounding: the zero rows add zeros). ``sigma_o`` is not modified.

  Args:
    config: the action CNABU's config; ``config.observation`` must equal ``sigma_o.config``.
    sigma_o: a trained (or any) `ObservationCNABU` with the shared semantic head.
    rngs: the random stream of the module's construction (the change columns' random kernel; every other weight is
      overwritten).

  Raises:
    ValueError: ``sigma_o`` is not an `ObservationCNABU`, or its config is not ``config.observation``.
  """
  if not isinstance(config, ActionCNABUConfig):
    raise ValueError(f"config must be an ActionCNABUConfig, got {type(config).__name__}")
  if not isinstance(sigma_o, ObservationCNABU):
    raise ValueError(f"sigma_o must be an ObservationCNABU, got {type(sigma_o).__name__}")
  if sigma_o.config != config.observation:
    raise ValueError("config.observation must be sigma_o's CNABUConfig (build the config with "
                     "ActionCNABUConfig(skill, sigma_o.config, ...))")
  module = ActionCNABU(config, rngs=rngs)
  n_in = config.observation.in_features
  src = dict(jax.tree_util.tree_flatten_with_path(nnx.to_pure_dict(nnx.state(sigma_o, nnx.Param)))[0])
  src = {_key_names(p): v for p, v in src.items()}
  state = nnx.state(module, nnx.Param)
  pure = nnx.to_pure_dict(state)
  flat, tree = jax.tree_util.tree_flatten_with_path(pure)
  names = [_key_names(p) for p, _ in flat]
  if set(names) != set(src):
    raise ValueError(f"sigma_o's weights do not match the action CNABU's: {sorted(set(names) ^ set(src))}")
  first = ("trunk", "down", 0, "conv1", "kernel")
  leaves = []
  for name, (_, dst) in zip(names, flat):
    s = jnp.asarray(src[name], dst.dtype)
    if s.shape == dst.shape:
      leaves.append(s)
      continue
    if s.ndim != dst.ndim or any(a > b for a, b in zip(s.shape, dst.shape)):
      raise ValueError(f"sigma_o's weight {'/'.join(map(str, name))} {s.shape} does not fit {dst.shape}")
    new = jnp.asarray(dst).at[tuple(slice(0, n) for n in s.shape)].set(s)
    if name == first or name == ("trunk_skip", "kernel"):
      new = new.at[..., n_in:, :].set(0.0)  # the action's input channels start without influence
    leaves.append(new)
  nnx.replace_by_pure_dict(state, jax.tree_util.tree_unflatten(tree, leaves))
  nnx.update(module, state)
  return module


# ------------------------------------------------------------------------------------ checkpoints
def model_config(config: ActionCNABUConfig, grid: GridSpec) -> dict:
  """An action CNABU checkpoint's ``config.json``: ``model`` (`CHECKPOINT_MODEL`), ``action``
  (`ActionCNABUConfig.to_dict`, what `load_action_cnabu` rebuilds the module from) and the ``grid`` it was trained
  on."""
  return dict(model=CHECKPOINT_MODEL, action=config.to_dict(), grid=grid.to_dict())


def load_action_cnabu(path: str | os.PathLike) -> ActionCNABU:
  """The trained `ActionCNABU` of a checkpoint, rebuilt from its ``config.json``.

  Args:
    path: a checkpoint step folder (``…/checkpoints/step_XXXXXXXX``), a ``checkpoints/`` folder or a training run's
      folder (``msmem train push|grasp --out``; both: the newest complete checkpoint).

  Raises:
    FileNotFoundError: no checkpoint at ``path`` (None: no action CNABU ships; the message says how to train one).
    ValueError: the checkpoint is corrupt, its ``config.json`` is not an action CNABU's (``model`` must be
      `CHECKPOINT_MODEL`, ``action`` an `ActionCNABUConfig.to_dict`), or its weights do not fit that config.
  """
  from msmem_jax.train.loop import restore_module  # pylint: disable=import-outside-toplevel

  if path is None:
    raise FileNotFoundError(f"no trained push / grasp CNABU ships with this installation; train one: {TRAIN_COMMAND}")
  return restore_module(path, CHECKPOINT_MODEL, "action", ActionCNABUConfig.from_dict,
                             lambda c, rngs: ActionCNABU(c, rngs=rngs), "action CNABU").module()
