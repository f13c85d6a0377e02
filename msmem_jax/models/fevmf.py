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
          + \lambda_w\, \mathrm{Huber}(w_i - w^\dagger_i)] + L_{EDL}(q^\dagger_i;\ \alpha_i, \beta_i)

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

import jax
import jax.numpy as jnp
from flax import nnx, struct

from msmem_jax import evidential as E
from msmem_jax.models import losses
from msmem_jax.models.ptv3 import PTv3, PTv3Config

__all__ = ["FEVMF", "FEVMFConfig", "GraspDistributions", "bayesian_vmf_loss", "fevmf_loss"]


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
    width_weight: λ_w (the width's Huber loss, in metres, on positives).
    huber_delta: the Huber loss's δ (metres).
  """

  backbone: PTv3Config = PTv3Config.cpu()
  head_hidden: int = 64
  kappa_min: float = 0.1
  kappa_max: float = 100.0
  max_width: float = 0.085
  kappa_lik: float = 30.0
  entropy_weight: float = 1e-3
  width_weight: float = 10.0
  huber_delta: float = 0.01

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
  l_w = config.width_weight * huber(pred.width - width, config.huber_delta)
  directional = jnp.sum(jnp.where(pos, l_a + l_b + l_w, 0.0)) / n_valid
  edl = losses.beta_evidential_loss(pred.alpha, pred.beta, q, step, mask=valid, k_max=k_max, ramp_steps=ramp_steps)
  n_pos = jnp.maximum(jnp.sum(pos), 1)
  parts = dict(approach=jnp.sum(jnp.where(pos, l_a, 0.0)) / n_pos, baseline=jnp.sum(jnp.where(pos, l_b, 0.0)) / n_pos,
               width=jnp.sum(jnp.where(pos, l_w, 0.0)) / n_pos, edl=edl)
  return directional + edl, parts
