r"""FE-vMF (MS-MEM §III-C, Eqs. 8–18): per-point grasp distributions on the PTv3 backbone, and the Eq. 18 loss.

**Heads** (Eqs. 13–14). An MLP on the backbone's per-point features outputs 12 numbers per point:
raw â ∈ R³, s_â, raw b ∈ R³, s_b, the evidence logits ê ∈ R² and the width logit. Then

* μ_b = raw b / ‖raw b‖, μ_â = raw â / ‖raw â‖; κ = κ_min + softplus(s), at most κ_max (bounded, positive);
* Eq. 9 projects the approach onto the plane ⟂ μ_b: μ_a = v / ‖v‖, κ_a = κ_â ‖v‖ with v = μ_â − (μ_bᵀμ_â) μ_b
  (`evidential.project_approach`), so an approach nearly parallel to the baseline is uncertain;
* Eq. 10: the graspability q ~ Beta(α, β), (α, β) = softplus(ê) + 1 (`evidential.evidence_from_logits`);
* the width w = max_width · sigmoid(width logit), in the gripper's stroke.

**Loss** (Eq. 18) per point i, averaged over the valid points:

.. math::

    L_i = q^\dagger_i \,[L_{BL}(a^\dagger_i;\ \mu_a, \kappa_a) + L_{BL}(b^\dagger_i;\ \mu_b, \kappa_b)
          + \lambda_w\, \mathrm{Huber}_1((w_i - w^\dagger_i) / \delta)] + L_{EDL}(q^\dagger_i;\ \alpha_i, \beta_i)

* L_BL is vMF-Contact's Bayesian vMF loss with the predicted κ read as the posterior concentration and a
  fixed likelihood concentration κ_lik: the expected negative log-likelihood of the label x under
  vMF(x | μ', κ_lik) with μ' ~ vMF(μ, κ), minus λ_H times the posterior's entropy. With
  E[μ'] = A₃(κ) μ (A₃ the mean resultant length, `evidential.vmf_mean_resultant_length`):
  L_BL = −log C₃(κ_lik) − κ_lik A₃(κ) μᵀx − λ_H H[vMF(κ)]. An aligned label (μᵀx > 0) raises κ, a misaligned
  one lowers it; the entropy term keeps κ from growing without evidence.
* L_EDL is the Beta evidential loss of the project's σ_o (`losses.beta_evidential_loss`: expected cross
  entropy plus an annealed KL to the uniform Beta) on every valid point; q† ∈ {0, 1} marks the points with a
  ground-truth grasp (the positives carry a†, b†, w†).
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Mapping

import jax
import jax.numpy as jnp
from flax import nnx, struct

from msmem_jax import evidential as E
from msmem_jax.belief import Belief, expected_occupancy, occupancy_uncertainty
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.grasp.fusion import GraspBuffer
from msmem_jax.models import losses
from msmem_jax.models._config import jsonable, known_fields
from msmem_jax.models.ptv3 import PTv3, PTv3Config

__all__ = [
    "CHECKPOINT_MODEL", "DEFAULT_CHECKPOINT", "FEVMF", "FEVMFConfig", "FEVMFProposer", "FEVMFProposerConfig",
    "GraspDistributions", "N_FEATURES", "bayesian_vmf_loss", "calibrate_affordance", "fevmf_loss", "fevmf_proposer",
    "load_fevmf", "model_config", "point_features", "select_points", "surface_inputs"
]

#: The ``model`` entry of an FE-vMF checkpoint's ``config.json``.
CHECKPOINT_MODEL = "FEVMF"
#: The checkpoint shipped with the package (episodes' default FE-vMF; `load_fevmf` with ``path=None``).
DEFAULT_CHECKPOINT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "checkpoints", "fevmf_small")
#: How to make one (the error of `load_fevmf` when none ships).
TRAIN_COMMAND = ("msmem generate grasps --out data/grasps_small --preset small, then msmem train fevmf --data "
                 "data/grasps_small --out runs/fevmf")
#: Per-point input features: position in the grid box scaled to [−1, 1] (3), the belief's occupancy normal (3),
#: E[occupancy] and the occupancy uncertainty 2/(α+β) (`point_features`).
N_FEATURES = 8


@dataclasses.dataclass(frozen=True)
class FEVMFConfig:
  """FE-vMF's architecture and loss weights (hashable).

  Attributes:
    backbone: the `PTv3Config`.
    head_hidden: width of the head MLP's hidden layer.
    kappa_min, kappa_max: bounds of the predicted concentrations.
    max_width: the gripper's stroke (metres): widths are predicted in ``(0, max_width)``.
    kappa_lik: the Bayesian loss's likelihood concentration κ_lik.
    entropy_weight: λ_H.
    width_weight: λ_w, the weight of the width's Huber loss on positives. The loss is taken of the error in
      units of δ (``Huber₁((w − w†) / δ)``, dimensionless), so an error of δ costs λ_w / 2, comparable to the
      directional terms; a Huber loss of the error in metres would be 10⁴ times smaller and leave the width
      untrained.
    huber_delta: the Huber loss's δ (metres): errors below it are squared, larger ones linear.
  """

  backbone: PTv3Config = PTv3Config.cpu()
  head_hidden: int = 64
  kappa_min: float = 0.1
  kappa_max: float = 100.0
  max_width: float = 0.085
  kappa_lik: float = 30.0
  entropy_weight: float = 1e-3
  width_weight: float = 2.0
  huber_delta: float = 0.005

  def to_dict(self) -> dict:
    """The config as JSON builtins (the backbone nested; tuples as lists): a checkpoint's ``config.json`` part
    (`from_dict` is its inverse)."""
    return jsonable(dataclasses.asdict(self))

  @classmethod
  def from_dict(cls, data: Mapping[str, Any]) -> "FEVMFConfig":
    """The config of `to_dict`'s output. Missing fields take their defaults.

    Raises:
      ValueError: not a mapping, unknown fields or bad values (the message names them).
    """
    fields = known_fields(cls, data, "FEVMFConfig")
    if "backbone" in fields:
      bb = known_fields(PTv3Config, fields["backbone"], "FEVMFConfig.backbone")
      fields["backbone"] = PTv3Config(**{k: tuple(v) if isinstance(v, list) else v for k, v in bb.items()})
    return cls(**fields)

  def __post_init__(self):
    if not isinstance(self.backbone, PTv3Config):
      raise ValueError(f"FEVMFConfig.backbone must be a PTv3Config, got {type(self.backbone).__name__}")
    if not 0 < self.kappa_min < self.kappa_max:
      raise ValueError(f"FEVMFConfig needs 0 < kappa_min < kappa_max, got {self.kappa_min}, {self.kappa_max}")
    for name in ("head_hidden", "max_width", "kappa_lik", "huber_delta"):
      if not getattr(self, name) > 0:
        raise ValueError(f"FEVMFConfig.{name} must be positive, got {getattr(self, name)!r}")
    for name in ("entropy_weight", "width_weight"):
      if not getattr(self, name) >= 0:
        raise ValueError(f"FEVMFConfig.{name} must be ≥ 0, got {getattr(self, name)!r}")




@struct.dataclass
class GraspDistributions:
  """Per-point FE-vMF outputs, each with the points' leading shape ``(..., N)``.

  Attributes:
    mu_b, kappa_b: the baseline's vMF. mu_ahat, kappa_ahat: the raw approach vMF (Eq. 13).
    mu_a, kappa_a: the approach projected ⟂ μ_b (Eq. 9). alpha, beta: q's Beta evidence (Eq. 10).
    width: the predicted opening (metres).
  """

  mu_b: jax.Array
  kappa_b: jax.Array
  mu_ahat: jax.Array
  kappa_ahat: jax.Array
  mu_a: jax.Array
  kappa_a: jax.Array
  alpha: jax.Array
  beta: jax.Array
  width: jax.Array

  @property
  def affordance(self):
    """E[q] = α / (α + β)."""
    return self.alpha / (self.alpha + self.beta)


def heads(raw, config: FEVMFConfig) -> GraspDistributions:
  """The distributions from the head's raw ``(..., 12)`` outputs (module docstring)."""

  def unit(v):
    return v / jnp.sqrt(jnp.sum(v * v, -1, keepdims=True) + 1e-12)

  def kappa(s):
    return jnp.minimum(config.kappa_min + jax.nn.softplus(s), config.kappa_max)

  mu_ahat, k_ahat = unit(raw[..., 0:3]), kappa(raw[..., 3])
  mu_b, k_b = unit(raw[..., 4:7]), kappa(raw[..., 7])
  evidence = E.evidence_from_logits(raw[..., 8:10])
  mu_a, k_a = E.project_approach(mu_ahat, k_ahat, mu_b)
  width = config.max_width * jax.nn.sigmoid(raw[..., 10])
  return GraspDistributions(mu_b, k_b, mu_ahat, k_ahat, mu_a, k_a, evidence[..., 0], evidence[..., 1], width)


class FEVMF(nnx.Module):
  """PTv3 backbone + the FE-vMF head: ``(grid_coord, features, valid) → GraspDistributions`` per point."""

  def __init__(self, config: FEVMFConfig, *, rngs: nnx.Rngs):
    if not isinstance(config, FEVMFConfig):
      raise ValueError(f"config must be an FEVMFConfig, got {type(config).__name__}")
    self.config = config
    self.backbone = PTv3(config.backbone, rngs=rngs)
    c = config.backbone.out_features
    self.hidden = nnx.Linear(c, config.head_hidden, rngs=rngs)
    self.norm = nnx.LayerNorm(config.head_hidden, epsilon=1e-5, rngs=rngs)
    self.out = nnx.Linear(config.head_hidden, 12, rngs=rngs)

  def __call__(self, grid_coord, features, valid) -> GraspDistributions:
    x = self.backbone(grid_coord, features, valid)
    return heads(self.out(jax.nn.gelu(self.norm(self.hidden(x)), approximate=False)), self.config)


def bayesian_vmf_loss(x, mu, kappa, kappa_lik: float, entropy_weight: float):
  """L_BL per direction (module docstring): ``−log C₃(κ_lik) − κ_lik A₃(κ) μᵀx − λ_H H[vMF(κ)]``, shape ``(...)``."""
  cos = jnp.sum(mu * x, -1)
  return (-E.vmf_log_normalizer(jnp.asarray(kappa_lik, jnp.float32))
          - kappa_lik * E.vmf_mean_resultant_length(kappa) * cos - entropy_weight * E.vmf_entropy(kappa))


def huber(x, delta: float):
  a = jnp.abs(x)
  return jnp.where(a <= delta, 0.5 * x * x, delta * (a - 0.5 * delta))


def fevmf_loss(pred: GraspDistributions, q, approach, baseline, width, valid, step, config: FEVMFConfig,
               k_max: float = 1.0, ramp_steps: int = 1000):
  """Eq. 18 averaged over the valid points; returns ``(loss, parts)`` with the mean of each term.

  Args:
    pred: `GraspDistributions` ``(..., N)``.
    q: ``(..., N)`` {0, 1}: the point has a ground-truth grasp (its labels below are used only there).
    approach, baseline: ``(..., N, 3)`` unit a†, b†; width: ``(..., N)`` w† (metres).
    valid: ``(..., N)`` bool.
    step: optimiser step (the EDL KL annealing).
    config: `FEVMFConfig` (κ_lik, λ_H, λ_w, δ).
  """
  valid = jnp.asarray(valid, bool)
  q = jnp.asarray(q, jnp.float32)
  pos = valid & (q > 0.5)
  n_valid = jnp.maximum(jnp.sum(valid), 1)
  l_a = bayesian_vmf_loss(approach, pred.mu_a, pred.kappa_a, config.kappa_lik, config.entropy_weight)
  l_b = bayesian_vmf_loss(baseline, pred.mu_b, pred.kappa_b, config.kappa_lik, config.entropy_weight)
  l_w = config.width_weight * huber((pred.width - width) / config.huber_delta, 1.0)
  directional = jnp.sum(jnp.where(pos, l_a + l_b + l_w, 0.0)) / n_valid
  edl = losses.beta_evidential_loss(pred.alpha, pred.beta, q, step, mask=valid, k_max=k_max, ramp_steps=ramp_steps)
  n_pos = jnp.maximum(jnp.sum(pos), 1)
  parts = dict(approach=jnp.sum(jnp.where(pos, l_a, 0.0)) / n_pos, baseline=jnp.sum(jnp.where(pos, l_b, 0.0)) / n_pos,
               width=jnp.sum(jnp.where(pos, l_w, 0.0)) / n_pos, edl=edl)
  return directional + edl, parts


# ------------------------------------------------------------------------------------------------ inputs
def point_features(points, normals, occ_prob, uncertainty, valid, grid: GridSpec):
  """The network's inputs of belief surface points: ``(grid_coord (..., N, 3) int32, features (..., N, 8))``.

  ``grid_coord`` is the voxel of each point (clipped to the grid); the features (`N_FEATURES`) are the point's
  position in the grid box scaled to [−1, 1], its occupancy normal, E[occupancy] and the uncertainty 2/(α+β) of its
  voxel. Rows where ``valid`` is False are zero. The same function builds the inputs at training time (from a
  grasp dataset's stored points, after augmentation) and in UGS (`surface_inputs`), so both see one convention.
  """
  p = jnp.asarray(points, jnp.float32)
  origin = jnp.asarray(grid.origin, jnp.float32)
  shape = jnp.asarray(grid.shape, jnp.int32)
  ijk = jnp.floor((p - origin) / grid.voxel_size).astype(jnp.int32)
  ijk = jnp.clip(ijk, 0, shape - 1)
  pos = 2.0 * (p - origin) / jnp.asarray(grid.extent, jnp.float32) - 1.0
  feats = jnp.concatenate([pos, jnp.asarray(normals, jnp.float32), jnp.asarray(occ_prob, jnp.float32)[..., None],
                           jnp.asarray(uncertainty, jnp.float32)[..., None]], -1)
  valid = jnp.asarray(valid, bool)
  return jnp.where(valid[..., None], ijk, 0), jnp.where(valid[..., None], feats, 0.0)


def surface_inputs(belief: Belief, grid: GridSpec, surface):
  """`point_features` of `grasp.fpp.SurfacePoints` of ``belief``: ``(grid_coord, features, valid)``."""
  flat = jnp.asarray(surface.voxel, jnp.int32)
  prob = expected_occupancy(belief).reshape(-1)[flat]
  unc = occupancy_uncertainty(belief).reshape(-1)[flat]
  coord, feats = point_features(surface.points, surface.normals, prob, unc, surface.valid, grid)
  return coord, feats, jnp.asarray(surface.valid, bool)


# ---------------------------------------------------------------------------------------------- proposer
@dataclasses.dataclass(frozen=True)
class FEVMFProposerConfig:
  """How FE-vMF's per-point distributions become grasp hypotheses G'_t (hashable).

  Attributes:
    capacity: hypotheses per step |G'_t| (the best by belief mass b = e_α / (α + β), one per neighbourhood).
    nms_radius: a chosen point suppresses the other points within this distance (metres; None: 1.5 voxels), so
      the hypotheses spread over the objects instead of crowding on the best one.
    contact_offset: the contact is the point moved this far against its baseline (metres; None: half a voxel):
      surface points are voxel centres, on average half a voxel inside the object.
    min_affordance: points with (calibrated) E[q] below this are never proposed.
    affordance_temperature, affordance_bias: post-hoc calibration of the graspability (Platt scaling on the
      logit): E[q] ← σ((logit E[q] − bias) / temperature), the total evidence α + β kept (`calibrate_affordance`).
      The network's q† is "a sampled ground-truth contact lies within one voxel", whose frequency is far below
      the chance that a grasp there succeeds; the shipped checkpoint carries a calibration fitted on executed
      grasps of training-range scenes (`eval.grasps.fit_affordance_calibration`). 1 and 0: none.
  """

  capacity: int = 64
  nms_radius: float | None = None
  contact_offset: float | None = None
  min_affordance: float = 0.5
  affordance_temperature: float = 1.0
  affordance_bias: float = 0.0

  def __post_init__(self):
    if isinstance(self.capacity, bool) or int(self.capacity) != self.capacity or self.capacity < 1:
      raise ValueError(f"FEVMFProposerConfig.capacity must be a positive integer, got {self.capacity!r}")
    for name in ("nms_radius", "contact_offset"):
      v = getattr(self, name)
      if v is not None and not float(v) >= 0:
        raise ValueError(f"FEVMFProposerConfig.{name} must be ≥ 0 or None, got {v!r}")
    if not 0.0 <= float(self.min_affordance) <= 1.0:
      raise ValueError(f"FEVMFProposerConfig.min_affordance must lie in [0, 1], got {self.min_affordance!r}")
    if not (math.isfinite(float(self.affordance_temperature)) and float(self.affordance_temperature) > 0):
      raise ValueError(f"FEVMFProposerConfig.affordance_temperature must be finite and > 0, got "
                       f"{self.affordance_temperature!r}")
    if not math.isfinite(float(self.affordance_bias)):
      raise ValueError(f"FEVMFProposerConfig.affordance_bias must be finite, got {self.affordance_bias!r}")


def calibrate_affordance(alpha, beta, temperature, bias, epsilon: float = 1e-6):
  """``(α', β')`` with E[q] mapped to σ((logit E[q] − bias) / temperature) and the total evidence α + β kept."""
  a, b = jnp.asarray(alpha, jnp.float32), jnp.asarray(beta, jnp.float32)
  total = a + b
  logit = jnp.log(a) - jnp.log(b)
  q = jnp.clip(jax.nn.sigmoid((logit - bias) / temperature), epsilon, 1.0 - epsilon)
  return q * total, (1.0 - q) * total


def select_points(score, points, valid, capacity: int, radius: float):
  """Greedy non-maximum suppression: ``(index (capacity,), chosen (capacity,) bool)`` of the best-scoring valid
  points, each at least ``radius`` from the ones chosen before it (descending score)."""
  score = jnp.where(valid, jnp.asarray(score, jnp.float32), -jnp.inf)
  pts = jnp.asarray(points, jnp.float32)

  def body(i, carry):
    s, idx, ok = carry
    j = jnp.argmax(s)
    good = jnp.isfinite(s[j])
    idx = idx.at[i].set(j.astype(jnp.int32))
    ok = ok.at[i].set(good)
    near = jnp.sum((pts - pts[j]) ** 2, -1) <= radius * radius
    s = jnp.where(near & good, -jnp.inf, s)
    return s, idx, ok

  init = (score, jnp.zeros((capacity,), jnp.int32), jnp.zeros((capacity,), bool))
  _, idx, ok = jax.lax.fori_loop(0, capacity, body, init)
  return idx, ok


@dataclasses.dataclass(frozen=True)
class FEVMFProposer:
  """The UGS proposer of a trained FE-vMF: ``(params, belief, grid, surface, key) → GraspBuffer`` (hashable: a
  static argument of `planner.ugs.ugs_step`; the weights are its traced ``params``). Make one with
  `fevmf_proposer` or `load_fevmf`.

  The network runs on the FPP surface points (`surface_inputs`); each point's distributions give one contact
  grasp: contact = point − ``contact_offset`` · μ_b, baseline μ_b (κ_b), raw approach μ_â (κ_â; the buffer projects
  it, Eq. 9), the predicted width and the Beta evidence (α, β) of its graspability. The ``capacity`` points of
  largest belief mass (non-maximum suppressed) become G'_t, which FE-UMGF fuses.

  Attributes:
    graphdef: the `FEVMF` module's `nnx.GraphDef`.
    config: `FEVMFProposerConfig`.
    grid: the grid the network was trained on (None: not checked); another grid is a ValueError at trace time.
  """

  graphdef: nnx.GraphDef
  config: FEVMFProposerConfig = FEVMFProposerConfig()
  grid: GridSpec | None = None

  def module(self, params) -> "FEVMF":
    if params is None:
      raise ValueError("FEVMFProposer needs its weights: pass the nnx.State of fevmf_proposer / load_fevmf as "
                       "proposer_params")
    return nnx.merge(self.graphdef, params)

  def distributions(self, params, belief: Belief, grid: GridSpec, surface) -> GraspDistributions:
    """The network's per-point `GraspDistributions` ``(N,)`` on ``surface``."""
    if self.grid is not None and grid != self.grid:
      raise ValueError(f"this FE-vMF was trained on the grid {self.grid.to_dict()}, not {grid.to_dict()}: train one "
                       "for this grid (msmem train fevmf on grasp data of its preset)")
    coord, feats, valid = surface_inputs(belief, grid, surface)
    out = self.module(params)(coord[None], feats[None], valid[None])
    return jax.tree.map(lambda x: x[0], out)

  def __call__(self, params, belief: Belief, grid: GridSpec, surface, key):
    del key  # deterministic
    cfg = self.config
    d = self.distributions(params, belief, grid, surface)
    if cfg.affordance_temperature != 1.0 or cfg.affordance_bias != 0.0:
      alpha, beta = calibrate_affordance(d.alpha, d.beta, cfg.affordance_temperature, cfg.affordance_bias)
      d = d.replace(alpha=alpha, beta=beta)
    valid = jnp.asarray(surface.valid, bool) & (d.affordance >= cfg.min_affordance)
    mass = (d.alpha - 1.0) / (d.alpha + d.beta)
    radius = 1.5 * grid.voxel_size if cfg.nms_radius is None else float(cfg.nms_radius)
    idx, ok = select_points(mass, surface.points, valid, int(cfg.capacity), radius)
    offset = 0.5 * grid.voxel_size if cfg.contact_offset is None else float(cfg.contact_offset)
    take = lambda x: x[idx]  # noqa: E731
    mu_b = take(d.mu_b)
    contact = take(jnp.asarray(surface.points, jnp.float32)) - offset * mu_b
    return GraspBuffer(contact=contact, width=take(d.width), mu_b=mu_b, kappa_b=take(d.kappa_b),
                       mu_ahat=take(d.mu_ahat), kappa_ahat=take(d.kappa_ahat), alpha=jnp.where(ok, take(d.alpha), 1.0),
                       beta=jnp.where(ok, take(d.beta), 1.0), valid=ok)


def fevmf_proposer(module: "FEVMF", config: FEVMFProposerConfig = FEVMFProposerConfig(),
                   grid: GridSpec | None = None) -> tuple[FEVMFProposer, nnx.State]:
  """``(static proposer, params)`` of an `FEVMF` module (``nnx.split``; the module is not modified).

  Raises:
    ValueError: ``module`` is not an `FEVMF`.
  """
  if not isinstance(module, FEVMF):
    raise ValueError(f"module must be an FEVMF, got {type(module).__name__}")
  graphdef, state = nnx.split(module)
  return FEVMFProposer(graphdef, config, grid), state


def model_config(config: FEVMFConfig, grid: GridSpec) -> dict:
  """An FE-vMF checkpoint's ``config.json``: ``model`` (`CHECKPOINT_MODEL`), ``fevmf`` (`FEVMFConfig.to_dict`)
  and the ``grid`` of the points it was trained on."""
  return dict(model=CHECKPOINT_MODEL, fevmf=config.to_dict(), grid=grid.to_dict())


def load_fevmf(path: str | os.PathLike | None = None, config: FEVMFProposerConfig = FEVMFProposerConfig(),
               calibrated: bool = True) -> tuple[FEVMFProposer, nnx.State]:
  """``(proposer, params)`` of a trained FE-vMF checkpoint, the module rebuilt from its ``config.json``.

  Args:
    path: a checkpoint step folder, a ``checkpoints/`` folder or a training run's folder (``msmem train fevmf
      --out``: the newest complete checkpoint). None: the checkpoint shipped with the package
      (`DEFAULT_CHECKPOINT`).
    config: how the proposer turns the network's outputs into hypotheses.
    calibrated: apply the checkpoint's affordance calibration (its ``config.json``'s ``calibration``:
      ``affordance_temperature``, ``affordance_bias``), replacing ``config``'s; False keeps ``config``'s.

  Raises:
    FileNotFoundError: no checkpoint at ``path`` (for None, the message says how to train one).
    ValueError: the checkpoint is corrupt or not an FE-vMF's, or its weights do not fit its config.
  """
  from msmem_jax.train.loop import restore_module  # pylint: disable=import-outside-toplevel

  if path is None:
    if not os.path.isdir(DEFAULT_CHECKPOINT):
      raise FileNotFoundError(f"no trained FE-vMF checkpoint ships with this installation (looked in "
                              f"{DEFAULT_CHECKPOINT}). Train one: {TRAIN_COMMAND}")
    path = DEFAULT_CHECKPOINT
  got = restore_module(path, CHECKPOINT_MODEL, "fevmf", FEVMFConfig.from_dict,
                            lambda c, rngs: FEVMF(c, rngs=rngs), "FE-vMF")
  record, where = got.record, got.where
  try:
    grid = GridSpec.from_dict(record["grid"]) if record.get("grid") is not None else None
  except (KeyError, TypeError, ValueError) as e:
    raise ValueError(f"{where}: bad grid ({e})") from None
  cal = record.get("calibration") or {}
  if calibrated and cal:
    try:
      config = dataclasses.replace(config, affordance_temperature=float(cal["affordance_temperature"]),
                                   affordance_bias=float(cal["affordance_bias"]))
    except (KeyError, TypeError, ValueError) as e:
      raise ValueError(f"{where}: bad \"calibration\" entry {cal!r} (want affordance_temperature and "
                       f"affordance_bias; {e})") from None
  return fevmf_proposer(got.module(), config, grid)
