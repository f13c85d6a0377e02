r"""FE-UMGF: full-evidential, uncertainty-guided multi-view grasp fusion (MS-MEM §III-C2, Eq. 15).

A fixed-capacity `GraspBuffer` holds fused contact grasps. Each carries a contact point c, a width w, a
baseline vMF (μ_b, κ_b), an intermediate approach vMF (μ_â, κ_â) and Beta affordance evidence. Every
step, `fuse` decays the buffer and folds in the new hypotheses G'_t:

1. **Decay**: e_α ← γ e_α, e_β ← γ e_β (and κ ← γ κ), so newer beliefs weigh more (Eq. 15).
2. **Match** each new grasp j to the nearest fused grasp k that is *both* close and similarly oriented:
   a contact of j within ``d_th`` of the corresponding contact of k (c ↔ c, or c ↔ c' = c + w b with the
   baseline flipped, since one grasp has two contacts with opposite baselines) and sign-aligned
   baselines with cos > ``cos_th`` (VISO-Grasp's clustering, F1/F3).
3. **Update** matched k (Eq. 15 on evidence): e_k ← γ e_k + Σ_j e_j; directions by the vMF product rule
   r = κ_k μ_k + Σ_j κ_j σ_j μ_j, μ = r/‖r‖, κ = ‖r‖ (σ_j aligns the baseline signs; the approach is a
   direction, never flipped); contact and width as evidence-weighted means of the corresponding points.
4. **Cluster** the unmatched new grasps among themselves (leaders = grasps with no higher-ranked
   redundant neighbour; the others join their best leader) and add each cluster as a new entry.
5. **Keep** the ``capacity`` entries with the largest belief mass b = e_α / (e_α + e_β + 2).

The approach of a fused grasp is recovered with Eq. 9 (`evidential.project_approach`) from the fused
(μ_â, κ_â, μ_b) — `GraspBuffer.approach`.

Deviations from VISO-Grasp's released buffer and the printed Eq. 15 (grasp_reference.md §2), on purpose:
  * baselines are sign-aligned before they are summed, and re-normalised (the buffer averaged b and −b);
  * κ follows the exact vMF product ‖r‖ (``direction_rule="product"``) instead of the pseudo-count
    κ_k + Σκ_j, which ignores misalignment (``"pseudo_count"`` is available);
  * a new grasp is "new" unless some fused grasp is close *and* similarly oriented (the buffer's AND over
    all fused grasps made far-away grasps with a similar baseline "not new");
  * Eq. 15 fuses evidence e = α − 1 rather than α (summing α re-adds the Beta(1, 1) prior mass at every
    step), and uses the current step's evidence of the new candidates (the paper's α_{t−1}^{c'} is read
    as α_t^{c'}).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from msmem_jax import evidential
from msmem_jax import _linalg as L


@struct.dataclass
class GraspBuffer:
  """A padded set of contact grasps with evidential affordance and directional uncertainty.

  The same pytree holds one step's hypotheses G'_t (from FE-vMF or a geometric proposer) and the fused
  buffer G_t. All fields have a leading capacity axis ``G``.

  Attributes:
    contact: ``(G, 3)`` first-finger contact point c (world, metres).
    width: ``(G,)`` opening w; the second contact is c' = c + w·μ_b.
    mu_b, kappa_b: baseline vMF, ``(G, 3)`` unit and ``(G,)`` ≥ 0.
    mu_ahat, kappa_ahat: intermediate approach vMF (before the Eq. 9 projection).
    alpha, beta: ``(G,)`` Beta affordance parameters (α = e_α + 1, β = e_β + 1, Eq. 10).
    valid: ``(G,)`` bool.
  """

  contact: jax.Array
  width: jax.Array
  mu_b: jax.Array
  kappa_b: jax.Array
  mu_ahat: jax.Array
  kappa_ahat: jax.Array
  alpha: jax.Array
  beta: jax.Array
  valid: jax.Array

  @classmethod
  def empty(cls, capacity: int) -> "GraspBuffer":
    z3 = jnp.zeros((capacity, 3), jnp.float32)
    z = jnp.zeros((capacity,), jnp.float32)
    ez = z3.at[:, 2].set(1.0)
    return cls(z3, z, z3.at[:, 0].set(1.0), z, ez, z, z + 1.0, z + 1.0, jnp.zeros((capacity,), bool))

  @property
  def capacity(self) -> int:
    return self.width.shape[-1]

  @property
  def affordance(self):
    """E[q] = α / (α + β) (Eq. 11)."""
    return evidential.beta_mean(self.alpha, self.beta)

  @property
  def uncertainty(self):
    """u = 2 / (α + β) (Eq. 11)."""
    return evidential.beta_uncertainty(self.alpha, self.beta)

  @property
  def belief_mass(self):
    """Subjective-logic belief b = e_α / (e_α + e_β + 2): affordance discounted by uncertainty."""
    return (self.alpha - 1.0) / (self.alpha + self.beta)

  @property
  def second_contact(self):
    return self.contact + self.width[..., None] * self.mu_b

  def approach(self):
    """``(μ_a, κ_a)`` by the orthogonal projection of the approach onto μ_b⊥ (Eq. 9)."""
    return evidential.project_approach(self.mu_ahat, self.kappa_ahat, self.mu_b)


@dataclasses.dataclass(frozen=True)
class FusionConfig:
  """FE-UMGF parameters.

  Attributes:
    gamma: decay γ of old evidence per fusion step (Eq. 15). VISO-Grasp uses 0.99 on static scenes;
      with pushes and grasps changing the scene, 0.8–0.95 keeps the buffer responsive.
    decay_kappa: decay the stored concentrations by γ too.
    d_th: contact distance (m) under which two contacts are the same (VISO-Grasp: 1 cm).
    cos_th: cosine above which two (sign-aligned) baselines are the same (VISO-Grasp: 0.86 ≈ 31°).
    min_affordance: new hypotheses with E[q] ≤ this are ignored.
    direction_rule: ``"product"`` (κ = ‖Σ κ μ‖) or ``"pseudo_count"`` (κ = Σ κ).
    min_evidence: entries whose total evidence e_α + e_β decays below this are dropped.
  """

  gamma: float = 0.9
  decay_kappa: bool = True
  d_th: float = 0.01
  cos_th: float = 0.86
  min_affordance: float = 0.5
  direction_rule: str = "product"
  min_evidence: float = 1e-3

  def __post_init__(self):
    if not (0.0 < self.gamma <= 1.0):
      raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
    if self.d_th <= 0:
      raise ValueError(f"d_th must be positive, got {self.d_th}")
    if not (-1.0 <= self.cos_th < 1.0):
      raise ValueError(f"cos_th must be in [-1, 1), got {self.cos_th}")
    if self.direction_rule not in ("product", "pseudo_count"):
      raise ValueError(f"direction_rule must be 'product' or 'pseudo_count', got {self.direction_rule!r}")


def _pair_match(a: GraspBuffer, b: GraspBuffer, cfg: FusionConfig):
  """Pairwise redundancy of a's grasps (rows) with b's (columns): (redundant, sign σ, distance)."""
  ca, cb = a.contact[:, None], b.contact[None]
  ca2, cb2 = a.second_contact[:, None], b.second_contact[None]
  same = jnp.minimum(jnp.linalg.norm(ca - cb, axis=-1), jnp.linalg.norm(ca2 - cb2, axis=-1))
  flip = jnp.minimum(jnp.linalg.norm(ca2 - cb, axis=-1), jnp.linalg.norm(ca - cb2, axis=-1))
  cos = L.matmul(a.mu_b, b.mu_b.T)
  red_same = (same < cfg.d_th) & (cos > cfg.cos_th)
  red_flip = (flip < cfg.d_th) & (-cos > cfg.cos_th)
  use_flip = red_flip & (~red_same | (flip < same))
  redundant = (red_same | red_flip) & a.valid[:, None] & b.valid[None]
  dist = jnp.where(use_flip, flip, same)
  return redundant, jnp.where(use_flip, -1.0, 1.0), dist


def _aligned(g: GraspBuffer, sigma):
  """Each grasp expressed from its other contact where σ = −1: (contact, baseline)."""
  flip = sigma < 0
  return jnp.where(flip[:, None], g.second_contact, g.contact), jnp.where(flip[:, None], -g.mu_b, g.mu_b)


def _accumulate(target: GraspBuffer, src: GraspBuffer, assign, sigma, take, cfg: FusionConfig) -> GraspBuffer:
  """Fold ``src`` rows with ``take`` into ``target`` rows ``assign`` (sign σ per src row)."""
  n = target.capacity
  idx = jnp.where(take, assign, n)
  c_src, b_src = _aligned(src, sigma)
  e_src = jnp.where(take[:, None], jnp.stack([src.alpha - 1.0, src.beta - 1.0], -1), 0.0)
  m_src = e_src.sum(-1) + 1e-9 * take
  seg = lambda x: jax.ops.segment_sum(x, idx, num_segments=n + 1)[:n]  # noqa: E731
  e_t = jnp.stack([target.alpha - 1.0, target.beta - 1.0], -1)
  m_t = jnp.where(target.valid, e_t.sum(-1) + 1e-9, 0.0)
  m_new = m_t + seg(m_src)
  contact = (m_t[:, None] * target.contact + seg(m_src[:, None] * c_src)) / jnp.maximum(m_new, 1e-12)[:, None]
  width = (m_t * target.width + seg(m_src * src.width)) / jnp.maximum(m_new, 1e-12)
  kb_src = jnp.where(take, src.kappa_b, 0.0)
  ka_src = jnp.where(take, src.kappa_ahat, 0.0)
  kb_t = jnp.where(target.valid, target.kappa_b, 0.0)
  ka_t = jnp.where(target.valid, target.kappa_ahat, 0.0)
  r_b = kb_t[:, None] * target.mu_b + seg(kb_src[:, None] * b_src)
  r_a = ka_t[:, None] * target.mu_ahat + seg(ka_src[:, None] * src.mu_ahat)
  touched = seg(take.astype(jnp.float32)) > 0

  def direction(r, old_mu, k_t, k_src):
    norm = jnp.linalg.norm(r, axis=-1)
    mu = jnp.where((norm > 1e-12)[:, None], r / jnp.maximum(norm, 1e-12)[:, None], old_mu)
    kappa = norm if cfg.direction_rule == "product" else k_t + seg(k_src)
    return mu, kappa

  mu_b, kappa_b = direction(r_b, target.mu_b, kb_t, kb_src)
  mu_a, kappa_a = direction(r_a, target.mu_ahat, ka_t, ka_src)
  e_new = e_t + seg(e_src)
  # A calibrated hypothesis (`models.fevmf.calibrate_affordance`) may have α or β below 1, i.e. negative
  # evidence; summed over views it would drive the fused parameter to 0 or below and E[q] out of [0, 1]. The
  # fused α and β are therefore never smaller than the smallest of their contributors' (a single contributor
  # is kept exactly).
  ab_src = jnp.where(take[:, None], jnp.stack([src.alpha, src.beta], -1), jnp.inf)
  ab_t = jnp.where(target.valid[:, None], jnp.stack([target.alpha, target.beta], -1), jnp.inf)
  floor = jnp.minimum(ab_t, jax.ops.segment_min(ab_src, idx, num_segments=n + 1)[:n])
  ab = jnp.where(jnp.isfinite(floor), jnp.maximum(e_new + 1.0, floor), e_new + 1.0)
  upd = lambda new, old: jnp.where(_bcast(touched, new), new, old)  # noqa: E731
  return GraspBuffer(upd(contact, target.contact), upd(width, target.width), upd(mu_b, target.mu_b),
                     upd(kappa_b, target.kappa_b), upd(mu_a, target.mu_ahat), upd(kappa_a, target.kappa_ahat),
                     ab[:, 0], ab[:, 1], target.valid | touched)


def _bcast(mask, x):
  return mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))


def decay(buffer: GraspBuffer, cfg: FusionConfig) -> GraspBuffer:
  """Scale the stored evidence (and κ if ``decay_kappa``) by γ."""
  g = cfg.gamma
  out = buffer.replace(alpha=1.0 + g * (buffer.alpha - 1.0), beta=1.0 + g * (buffer.beta - 1.0))
  if cfg.decay_kappa:
    out = out.replace(kappa_b=g * buffer.kappa_b, kappa_ahat=g * buffer.kappa_ahat)
  return out


def fuse(buffer: GraspBuffer, new: GraspBuffer, config: FusionConfig = FusionConfig()) -> GraspBuffer:
  """One FE-UMGF step: G_t ← FE-UMGF(G_{t−1}, G'_t). Pure and jit-able; shapes are static.

  Args:
    buffer: the fused `GraspBuffer` G_{t−1} (capacity G).
    new: this step's hypotheses G'_t (capacity N).
    config: `FusionConfig`.

  Returns:
    The fused buffer G_t (capacity G).
  """
  cfg = config
  new = new.replace(valid=new.valid & (new.affordance > cfg.min_affordance))
  buf = decay(buffer, cfg)

  # 2–3: match new grasps to fused ones, fold them in
  red, sigma, dist = _pair_match(new, buf, cfg)
  d = jnp.where(red, dist, jnp.inf)
  k = jnp.argmin(d, axis=1)
  matched = jnp.any(red, axis=1)
  s_k = jnp.take_along_axis(sigma, k[:, None], 1)[:, 0]
  buf = _accumulate(buf, new, k, s_k, matched, cfg)

  # 4: cluster the unmatched new grasps (ranked by belief mass) and append the clusters
  rest = new.replace(valid=new.valid & ~matched)
  n = rest.capacity
  score = jnp.where(rest.valid, rest.belief_mass, -jnp.inf)
  order = jnp.argsort(-score)
  rank = jnp.zeros((n,), jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
  rr, rs, _ = _pair_match(rest, rest, cfg)
  higher = rank[None, :] < rank[:, None]  # column ranks above row
  leader = rest.valid & ~jnp.any(rr & higher, axis=1)
  cand = rr & higher & leader[None, :]
  best = jnp.argmin(jnp.where(cand, rank[None, :], n), axis=1)
  joins = jnp.any(cand, axis=1)
  leader = leader | (rest.valid & ~joins)  # grasps whose better neighbours all joined others lead
  target = jnp.where(joins & ~leader, best, jnp.arange(n))
  sig = jnp.where(joins & ~leader, jnp.take_along_axis(rs, best[:, None], 1)[:, 0], 1.0)
  clusters = GraspBuffer.empty(n).replace(valid=jnp.zeros((n,), bool))
  clusters = _accumulate(clusters, rest, target, sig, rest.valid, cfg)
  clusters = clusters.replace(valid=clusters.valid & leader)

  # 5: keep the strongest entries
  both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), buf, clusters)
  alive = both.valid & ((both.alpha - 1.0 + both.beta - 1.0) > cfg.min_evidence)
  prio = jnp.where(alive, both.belief_mass, -jnp.inf)
  _, keep = jax.lax.top_k(prio, buffer.capacity)
  out = jax.tree.map(lambda x: x[keep], both)
  return out.replace(valid=alive[keep])
