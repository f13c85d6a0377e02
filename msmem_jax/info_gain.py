r"""Occlusion-aware information gain, two-step view planning (VPP), OIG (Eq. 4) and DOIG (Eq. 7).

**View information gain** (MEM): for a view v with rays r,

.. math::  \mathrm{IG}(v \mid \Phi) = s \sum_r \sum_k H(\tilde p_{r,k})\, T_{r,k},
           \qquad T_{r,k} = \prod_{j<k} (1 - \tilde p_{r,j}),

where k runs over the voxels ray r visits (each once, in order, between the near and far optical depth),
:math:`\tilde p` is E[Φ^O] with opacity thresholds (p ≥ ``opaque`` → 1, p ≤ ``transparent`` → 0) and H
is the Bernoulli entropy in nats with 0·ln 0 = 0, so thresholded voxels carry exactly no entropy and a
fully known map has exactly zero gain (MEM clips p̃ to [1e-7, 1 − 1e-7] instead, which leaves a small
residual gain on known maps). The scale s (MEM: 7/102) only
matters relative to ζ_o ΔH. Rays stop once T < ``transmission_eps`` (the neglected tail is at most
``transmission_eps · ln 2`` per remaining voxel).

**VPP** (two-step view utility): IG(v | Φ) + max_{v'} IG(v' | Φ after observing v). ``mode="frustum"`` is
MEM's approximation (every voxel v's rays sample becomes known, occlusion ignored, transmission from the
unchanged belief); ``mode="exact"`` simulates v's most likely observation (each ray returns where its
termination probability 1 − T first reaches ½) and fuses it with the geometric observation update.

**OIG / DOIG** for a manipulation with predicted post-action belief Φ̃:
OIG = ζ_o ΔH + max_v IG(v | Φ̃) with ΔH = H_sem(Φ) − H_sem(Φ̃) (semantic entropy of the Dirichlet mean,
summed over the cells of an ROI, nats). MEM penalises only entropy *increases* (``one_sided=True``:
ζ_o · min(0, ΔH)); ``one_sided=False`` uses the signed ΔH of Eq. 4. DOIG = OIG − ζ_CDC |U_diff| (Eq. 7),
with U_diff from `msmem_jax.belief.certain_changed_cells` (Eq. 5).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax import evidential
from msmem_jax.belief import Belief, ObservationParams, certain_changed_cells, expected_occupancy, integrate_rays
from msmem_jax.geometry.camera import ViewPool
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.geometry.raycast import Segment, march, march_wavefront

#: MEM's IG scale factor (``reduce_vi`` in information_gain_utils.py).
MEM_IG_SCALE = 7.0 / 102.0


@dataclasses.dataclass(frozen=True)
class IGParams:
  """Parameters of the occlusion-aware information gain (hashable: a static jit argument).

  Attributes:
    opaque: p ≥ opaque is treated as certainly occupied (blocks the ray, no entropy). MEM: 0.95.
    transparent: p ≤ transparent is treated as certainly free. MEM: 0.05.
    scale: overall factor s (MEM: 7/102).
    near, far: optical-depth range of the rays (metres).
    transmission_eps: a ray stops once its transmission falls below this (0 = never stop early).
    unroll: voxel steps per loop iteration.
    early_exit: stop the loop once every ray is done (else a fixed-trip loop of max_ray_voxels).
    view_chunk: views marched together in one loop (None = all views at once); smaller chunks stop
      earlier on CPUs, larger ones fill GPUs.
    strategy: ``"dense"`` steps every ray of a chunk until the longest is done (`march`);
      ``"wavefront"`` keeps ``lanes`` rays in flight and refills finished lanes (`march_wavefront`),
      which does far less masked work when ray lengths vary (on a 2-core CPU: ~10 % faster for one
      belief, slower under vmap); ``"auto"`` picks pallas on GPU and dense elsewhere. ``"pallas"`` runs one fused Pallas/Triton kernel in which each block of
      ``block`` rays keeps its state in registers and stops as soon as the block is done (GPU; on other
      backends it runs in the Pallas interpreter, for testing only).
    lanes: rays in flight for the wavefront strategy.
    block: rays per kernel instance for the pallas strategy (a power of two).
    kernel_unroll: DDA steps between the pallas kernel's termination checks.
  """

  opaque: float = 0.95
  transparent: float = 0.05
  scale: float = MEM_IG_SCALE
  near: float = 0.07
  far: float = 1.5
  transmission_eps: float = 1e-4
  unroll: int = 4
  early_exit: bool = True
  view_chunk: int | None = None
  strategy: str = "auto"
  lanes: int = 32768
  block: int = 128
  kernel_unroll: int = 8

  def __post_init__(self):
    if self.strategy not in ("auto", "dense", "wavefront", "pallas"):
      raise ValueError(f"strategy must be 'auto', 'dense', 'wavefront' or 'pallas', got {self.strategy!r}")
    if self.block < 1 or self.block & (self.block - 1):
      raise ValueError(f"block must be a power of two, got {self.block}")
    if not (0.0 <= self.transparent < self.opaque <= 1.0):
      raise ValueError(f"need 0 ≤ transparent < opaque ≤ 1, got transparent={self.transparent}, opaque={self.opaque}")
    if not (0.0 <= self.near < self.far):
      raise ValueError(f"need 0 ≤ near < far, got near={self.near}, far={self.far}")
    if not (0.0 <= self.transmission_eps < 1.0):
      raise ValueError(f"transmission_eps must be in [0, 1), got {self.transmission_eps}")
    if self.view_chunk is not None and int(self.view_chunk) < 1:
      raise ValueError(f"view_chunk must be a positive integer or None, got {self.view_chunk}")


def thresholded_probability(occ_prob, params: IGParams = IGParams()):
  """p̃: the opacity-thresholded occupancy probability used by the IG (exactly 0 or 1 past the thresholds)."""
  p = jnp.clip(jnp.asarray(occ_prob, jnp.float32), 0.0, 1.0)
  return jnp.where(p >= params.opaque, 1.0, jnp.where(p <= params.transparent, 0.0, p))


def bernoulli_entropy(p):
  """H(p) = −p ln p − (1 − p) ln(1 − p) in nats, with H(0) = H(1) = 0."""
  p = jnp.asarray(p)
  return jax.scipy.special.entr(p) + jax.scipy.special.entr(1.0 - p)


def ig_table(occ_prob, params: IGParams = IGParams(), entropy=None):
  """The per-voxel ``(N, 2)`` table [entropy source H(p̃), transmittance 1 − p̃] the marcher gathers.

  ``entropy`` optionally replaces the entropy source (e.g. zeroed where a view has already looked).
  """
  p = thresholded_probability(occ_prob, params)
  h = bernoulli_entropy(p) if entropy is None else jnp.asarray(entropy, jnp.float32)
  return jnp.stack([h.reshape(-1), (1.0 - p).reshape(-1)], axis=-1)


class _IGState(struct.PyTreeNode):
  trans: jax.Array  # (R,)
  gain: jax.Array  # (R,)


def ray_gains(table, origins, directions, depth_factor, grid: GridSpec, params: IGParams = IGParams()):
  """Unscaled per-ray gain Σ_k H_k T_k for a flat batch of rays ``(R, 3)`` → ``(R,)``."""
  eps = params.transmission_eps

  def step(s: _IGState, seg: Segment):
    v = jnp.take(table, seg.flat, axis=0)
    act = seg.inside
    gain = s.gain + jnp.where(act, s.trans * v[:, 0], 0.0)
    trans = jnp.where(act, s.trans * v[:, 1], s.trans)
    return _IGState(trans, gain)

  r = origins.shape[0]
  alive = (lambda s: s.trans > eps) if eps > 0 else None
  strategy = _resolve_strategy(params)
  if strategy == "pallas":
    from msmem_jax.geometry.raycast_pallas import ray_sums

    return ray_sums(table[:, 0], table[:, 1], origins, directions, params.near / depth_factor,
                    params.far / depth_factor, grid, eps=eps, block=params.block, unroll=params.kernel_unroll,
                    interpret=jax.default_backend() == "cpu")
  if strategy == "wavefront":
    return march_wavefront(
        origins, directions, grid, step,
        init_fn=lambda ids: _IGState(jnp.ones(ids.shape, jnp.float32), jnp.zeros(ids.shape, jnp.float32)),
        flush_fn=lambda s: s.gain, t_min=params.near / depth_factor, t_max=params.far / depth_factor,
        alive_fn=alive, lanes=params.lanes, unroll=params.unroll)
  init = _IGState(jnp.ones((r,), jnp.float32), jnp.zeros((r,), jnp.float32))
  out = march(origins, directions, grid, step, init, t_min=params.near / depth_factor,
              t_max=params.far / depth_factor, alive_fn=alive, unroll=params.unroll,
              early_exit=params.early_exit)
  return out.gain


def _resolve_strategy(params: IGParams) -> str:
  if params.strategy != "auto":
    return params.strategy
  return "pallas" if jax.default_backend() == "gpu" else "dense"


def view_information_gain(occ_prob, origins, directions, depth_factor, grid: GridSpec,
                          params: IGParams = IGParams(), entropy=None):
  """IG of one view from its rays ``(R, 3)``, ``(R, 3)``, ``(R,)`` on ``occ_prob`` ``(nx, ny, nz)``."""
  _check_prob(occ_prob, grid)
  table = ig_table(occ_prob, params, entropy)
  return params.scale * jnp.sum(ray_gains(table, origins, directions, depth_factor, grid, params))


def _pool_gains_from_table(table, pool: ViewPool, grid: GridSpec, params: IGParams):
  v, r = pool.num_views, pool.rays_per_view
  chunk = v if params.view_chunk is None else min(int(params.view_chunk), v)
  n_chunks = -(-v // chunk)
  pad = n_chunks * chunk - v

  def padded(x):
    if pad:
      x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)], axis=0)
    return x.reshape((n_chunks, chunk * r) + x.shape[2:])

  o, d, f = padded(pool.origins), padded(pool.directions), padded(pool.depth_factor)

  def one_chunk(args):
    oc, dc, fc = args
    return ray_gains(table, oc, dc, fc, grid, params).reshape(chunk, r).sum(-1)

  if n_chunks == 1:
    g = one_chunk((o[0], d[0], f[0]))[None]
  else:
    g = jax.lax.map(one_chunk, (o, d, f))
  return params.scale * g.reshape(-1)[:v]


def all_view_gains(occ_prob, pool: ViewPool, grid: GridSpec, params: IGParams = IGParams(), entropy=None):
  """IG of every view in ``pool`` on ``occ_prob`` ``(nx, ny, nz)`` → ``(V,)``, in one call.

  Callers jit it with ``grid`` and ``params`` static: ``jax.jit(all_view_gains, static_argnames=("grid",
  "params"))``.
  """
  _check_prob(occ_prob, grid)
  return _pool_gains_from_table(ig_table(occ_prob, params, entropy), pool, grid, params)


def all_view_gains_batch(occ_probs, pool: ViewPool, grid: GridSpec, params: IGParams = IGParams()):
  """IG of every view for a stack of candidate maps ``(B, nx, ny, nz)`` → ``(B, V)``."""
  if np.ndim(occ_probs) != 4:
    raise ValueError(f"occ_probs must have shape (B, nx, ny, nz), got {np.shape(occ_probs)}")
  return jax.vmap(lambda p: all_view_gains(p, pool, grid, params))(occ_probs)


def _check_prob(occ_prob, grid: GridSpec):
  if tuple(np.shape(occ_prob)) != grid.shape:
    raise ValueError(f"occ_prob must have shape grid.shape {grid.shape}, got {np.shape(occ_prob)}")


# ----------------------------------------------------------------------------- frustum / render
class _MaskState(struct.PyTreeNode):
  count: jax.Array


def view_frustum_mask(pool: ViewPool, view, grid: GridSpec, params: IGParams = IGParams()):
  """Voxels sampled by the rays of view ``view`` (occlusion ignored) → ``(nx, ny, nz)`` bool."""
  n = grid.num_voxels
  o, d, f = pool.origins[view], pool.directions[view], pool.depth_factor[view]

  def step(s: _MaskState, seg: Segment):
    return _MaskState(s.count.at[jnp.where(seg.inside, seg.flat, n)].add(1, mode="drop"))

  out = march(o, d, grid, step, _MaskState(jnp.zeros((n,), jnp.int32)), t_min=params.near / f,
              t_max=params.far / f, unroll=params.unroll)
  return (out.count > 0).reshape(grid.shape)


class _DepthState(struct.PyTreeNode):
  trans: jax.Array
  t_hit: jax.Array


def expected_return(occ_prob, origins, directions, depth_factor, grid: GridSpec, params: IGParams = IGParams()):
  """Most likely return of each ray on a belief: the ray length where 1 − T first reaches ½.

  Returns ``(R,)`` ray lengths (NaN where the ray leaves the grid with T > ½).
  """
  p = thresholded_probability(occ_prob, params).reshape(-1)

  def step(s: _DepthState, seg: Segment):
    pv = jnp.take(p, seg.flat)
    new_t = s.trans * (1.0 - pv)
    crossed = seg.inside & (s.trans > 0.5) & (new_t <= 0.5)
    t_hit = jnp.where(crossed, 0.5 * (seg.t_in + seg.t_out), s.t_hit)
    return _DepthState(jnp.where(seg.inside, new_t, s.trans), t_hit)

  r = origins.shape[0]
  out = march(origins, directions, grid, step,
              _DepthState(jnp.ones((r,), jnp.float32), jnp.full((r,), jnp.nan, jnp.float32)),
              t_min=params.near / depth_factor, t_max=params.far / depth_factor,
              alive_fn=lambda s: s.trans > 0.5, unroll=params.unroll)
  return out.t_hit


def simulate_observation(belief: Belief, pool: ViewPool, view, grid: GridSpec, params: IGParams = IGParams(),
                         obs_params: ObservationParams = ObservationParams()) -> Belief:
  """The belief after fusing view ``view``'s most likely observation (occupancy only; no labels)."""
  o, d, f = pool.origins[view], pool.directions[view], pool.depth_factor[view]
  t_hit = expected_return(expected_occupancy(belief), o, d, f, grid, params)
  labels = jnp.full(t_hit.shape, -1, jnp.int32)
  return integrate_rays(belief, o, d, t_hit, labels, grid, obs_params)


# ------------------------------------------------------------------------------------------ VPP
class VPPResult(NamedTuple):
  """Two-step view utilities.

  Attributes:
    first: ``(V,)`` IG(v | Φ) of every view.
    candidates: ``(k,)`` the first views evaluated two steps deep (the top-k by ``first``).
    second: ``(k,)`` best follow-up IG after each candidate; follow_up: ``(k,)`` its view index.
    utility: ``(k,)`` first + second of each candidate.
    best_view, best_follow_up: the chosen first view and its follow-up; value: their utility.
  """

  first: jax.Array
  candidates: jax.Array
  second: jax.Array
  follow_up: jax.Array
  utility: jax.Array
  best_view: jax.Array
  best_follow_up: jax.Array
  value: jax.Array


def vpp(belief: Belief, pool: ViewPool, grid: GridSpec, params: IGParams = IGParams(), top_k: int = 1,
        mode: str = "frustum", obs_params: ObservationParams = ObservationParams(), exclude=None) -> VPPResult:
  """Two-step view utility IG(v | Φ) + max_{v'} IG(v' | Φ after v) for the top-``top_k`` first views.

  MEM evaluates only the single best first view (``top_k=1``); larger ``top_k`` searches deeper.

  Args:
    belief: current `Belief`.
    pool: candidate views.
    grid: the belief's grid.
    params: `IGParams`.
    top_k: number of first views evaluated two steps deep (static).
    mode: ``"frustum"`` (MEM's approximation) or ``"exact"`` (simulated observation); see module doc.
    obs_params: observation update used by ``mode="exact"``.
    exclude: optional ``(V,)`` bool of views not to choose (e.g. already visited): their IG is −inf.
  """
  if mode not in ("frustum", "exact"):
    raise ValueError(f"mode must be 'frustum' or 'exact', got {mode!r}")
  v = pool.num_views
  if not (1 <= int(top_k) <= v):
    raise ValueError(f"top_k must be in [1, {v}], got {top_k}")
  prob = expected_occupancy(belief)
  first = all_view_gains(prob, pool, grid, params)
  masked = first if exclude is None else jnp.where(exclude, -jnp.inf, first)
  _, cand = jax.lax.top_k(masked, int(top_k))
  p_t = thresholded_probability(prob, params)
  h = bernoulli_entropy(p_t)

  def second_step(view):
    if mode == "frustum":
      ent = jnp.where(view_frustum_mask(pool, view, grid, params), 0.0, h)
      g = all_view_gains(prob, pool, grid, params, entropy=ent)
    else:
      after = simulate_observation(belief, pool, view, grid, params, obs_params)
      g = all_view_gains(expected_occupancy(after), pool, grid, params)
    g = g if exclude is None else jnp.where(exclude, -jnp.inf, g)
    j = jnp.argmax(g)
    return g[j], j

  second, follow = jax.lax.map(second_step, cand)
  utility = masked[cand] + second
  b = jnp.argmax(utility)
  return VPPResult(first, cand, second, follow, utility, cand[b], follow[b], utility[b])


# ---------------------------------------------------------------------------------- OIG / DOIG
def semantic_entropy(belief: Belief, roi=None):
  """Σ over cells (optionally an ``(nx, ny)`` bool ROI) of the entropy of E[Φ^S] (nats)."""
  h = evidential.categorical_entropy(evidential.dirichlet_mean(belief.semantic))
  return jnp.sum(h if roi is None else jnp.where(roi, h, 0.0))


@dataclasses.dataclass(frozen=True)
class DOIGParams:
  """Weights of OIG (Eq. 4) and DOIG (Eq. 7).

  Attributes:
    zeta_o: ζ_o, weight of the semantic entropy change ΔH (MEM: 0.2).
    one_sided: MEM's choice — only an entropy increase is penalised (ζ_o·min(0, ΔH)); False uses the
      signed ΔH of Eq. 4.
    zeta_cdc: ζ_CDC, IG units per certain cell whose class changes (Lagrange multiplier of Eq. 6).
    tau_u: τ_u, the Dirichlet-uncertainty threshold K/Σ η of a certain cell (Eq. 5).
    certain_in: which belief's certainty Eq. 5 uses: "after" (as printed), "before" or "both".
  """

  zeta_o: float = 0.2
  one_sided: bool = True
  zeta_cdc: float = 0.05
  tau_u: float = 0.5
  certain_in: str = "after"

  def __post_init__(self):
    if self.certain_in not in ("after", "before", "both"):
      raise ValueError(f"certain_in must be 'after', 'before' or 'both', got {self.certain_in!r}")
    if self.zeta_o < 0 or self.zeta_cdc < 0 or self.tau_u <= 0:
      raise ValueError("zeta_o and zeta_cdc must be ≥ 0 and tau_u > 0")


def entropy_term(before: Belief, after: Belief, params: DOIGParams = DOIGParams(), roi=None):
  """ζ_o ΔH with ΔH = H_sem(before) − H_sem(after) (clipped to ≤ 0 when ``one_sided``)."""
  dh = semantic_entropy(before, roi) - semantic_entropy(after, roi)
  if params.one_sided:
    dh = jnp.minimum(dh, 0.0)
  return params.zeta_o * dh


def cdc_penalty(before: Belief, after: Belief, params: DOIGParams = DOIGParams(), roi=None):
  """ζ_CDC |U_diff(Φ, Φ̃)| (Eq. 7): the collateral-disturbance penalty of a manipulation."""
  mask = certain_changed_cells(before, after, params.tau_u, params.certain_in)
  if roi is not None:
    mask = mask & roi
  return params.zeta_cdc * jnp.sum(mask).astype(jnp.float32)


class DOIGScores(NamedTuple):
  """Scores of manipulation candidates (each field ``(N,)`` in the batched form).

  Attributes:
    view_gain: max_v IG(v | Φ̃); best_view: its view index.
    entropy_term: ζ_o ΔH; oig: entropy_term + view_gain (Eq. 4).
    cdc: ζ_CDC |U_diff|; doig: oig − cdc (Eq. 7).
  """

  view_gain: jax.Array
  best_view: jax.Array
  entropy_term: jax.Array
  oig: jax.Array
  cdc: jax.Array
  doig: jax.Array


def doig(before: Belief, after: Belief, pool: ViewPool, grid: GridSpec, params: IGParams = IGParams(),
         doig_params: DOIGParams = DOIGParams(), roi=None, exclude=None) -> DOIGScores:
  """OIG and DOIG of one manipulation with predicted post-action belief ``after``."""
  g = all_view_gains(expected_occupancy(after), pool, grid, params)
  if exclude is not None:
    g = jnp.where(exclude, -jnp.inf, g)
  j = jnp.argmax(g)
  et = entropy_term(before, after, doig_params, roi)
  o = et + g[j]
  c = cdc_penalty(before, after, doig_params, roi)
  return DOIGScores(g[j], j, et, o, c, o - c)


def oig(before: Belief, after: Belief, pool: ViewPool, grid: GridSpec, params: IGParams = IGParams(),
        doig_params: DOIGParams = DOIGParams(), roi=None):
  """OIG (Eq. 4) of one manipulation: ζ_o ΔH + max_v IG(v | Φ̃)."""
  return doig(before, after, pool, grid, params, doig_params, roi).oig


def doig_batch(before: Belief, afters: Belief, pool: ViewPool, grid: GridSpec, params: IGParams = IGParams(),
               doig_params: DOIGParams = DOIGParams(), roi=None, valid=None) -> DOIGScores:
  """Score a stack of candidate post-action beliefs (leading axis N) in one call → `DOIGScores` of ``(N,)``.

  ``valid`` ``(N,)`` bool marks real candidates in a padded set; invalid ones get ``doig = −inf``.
  """
  if np.ndim(afters.occupancy) != 5:
    raise ValueError(f"afters.occupancy must have shape (N, nx, ny, nz, 2), got {np.shape(afters.occupancy)}")
  scores = jax.vmap(lambda a: doig(before, a, pool, grid, params, doig_params, roi))(afters)
  if valid is not None:
    scores = scores._replace(doig=jnp.where(valid, scores.doig, -jnp.inf), oig=jnp.where(valid, scores.oig, -jnp.inf))
  return scores
