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

**IG memory** (optional: ``looked``, for a σ_o whose evidence does not grow with repeated views). MEM's IG is
the entropy the rays meet, which presumes that observing a voxel again lowers its entropy, as the geometric σ_o's
accumulating evidence does. A learned σ_o (a CNABU predicting the belief from the prior and the image) keeps a
voxel it has seen at a calibrated, bounded evidence: its uncertain voxels stay uncertain however often they are
seen, so every view keeps promising the same gain and the two-step view utility stops falling (measured in
RESULTS.md). With a ``looked`` mask ``(nx, ny, nz)`` bool — the voxels some executed view's rays have reached
(`observed_voxels`) since the belief last changed there — the IG counts only the entropy of voxels not looked
at: ``H(p̃)·[not looked]`` replaces H(p̃) (the transmittance is unchanged), in both VPP steps and in the view
gains of a manipulation's predicted belief. For a manipulation the mask is first cleared where the predicted
belief differs from the current one (`unlook_changed`: |ΔE| > ``change``): what the action moves has to be
looked at again, and what it uncovers was never looked at. This generalises VPP's second step (the first
view's frustum counts as known) to the whole history. ``looked=None`` is MEM's IG.

**OIG / DOIG** for a manipulation with predicted post-action belief Φ̃:
OIG = ζ_o ΔH + max_v IG(v | Φ̃) with ΔH = H_sem(Φ) − H_sem(Φ̃) (semantic entropy of the Dirichlet mean,
summed over the cells of an ROI, nats). MEM penalises only entropy *increases* (``one_sided=True``:
ζ_o · min(0, ΔH)); ``one_sided=False`` uses the signed ΔH of Eq. 4. DOIG = OIG − ζ_CDC |U_diff| (Eq. 7),
with U_diff from `msmem_jax.belief.certain_changed_cells` (Eq. 5), less the manipulated object's own cells
(`grasp_own_cells`, `push_own_cells`; `DOIGParams.own_cells`).

**Units: every preset weighs the terms as MEM does at 5 mm and 80×60 rays.** MEM's weights (s = 7/102,
ζ_o = 0.2) are tuned on a 5 mm grid with 4800 rays per view; a sum over cells or rays means something else on
another grid or ray count. All three terms are therefore expressed in MEM's units, by conversions that are
functions of the `GridSpec` and the view's ray count (``None`` in the reference fields gives the raw sums):

* **IG, per ray and per unit length** (`IGParams.reference_rays`, ``reference_voxel``). The view's sum over R
  rays estimates MEM's sum over 4800 rays of the same image, so it is multiplied by
  ``ig_ray_weight = reference_rays / R``. Along a ray, MEM's sum is per 5 mm voxel, and its attenuation is per
  voxel too (T falls by 1 − p̃ per voxel visited), so a coarse voxel is *not* one MEM voxel: it is taken as a
  run of m = ``ig_voxel_steps = voxel_size / reference_voxel`` MEM voxels of the same p̃, whose entropy and
  transmittance are the geometric series

  .. math::  h^{(m)} = H(\tilde p)\,\frac{1 - (1 - \tilde p)^m}{\tilde p} \;(= m H \text{ at } \tilde p = 0),
             \qquad t^{(m)} = (1 - \tilde p)^m.

  This is exact for a ray along a grid axis (it crosses m MEM voxels per voxel) and reduces to MEM's
  formula at 5 mm (m = 1). Neither "per ray" alone nor "per unit length" alone is right: a ray into unknown
  space (p̃ = ½) gains Σ_k ln 2 · 2^{−k} = 2 ln 2 whatever the voxel size, a ray through a translucent region
  (n p̃ ≪ 1) gains ∝ its voxel count. On the same box scene observed from three views (EPISODE_OBSERVATION),
  the mean gain per ray (before s) is 1.97 / 2.02 / 2.04 nats at 2 cm / 1 cm / 5 mm; the per-voxel sum
  gave 1.36 / 1.78 / 2.04 (tests/test_doig_convention.py checks 2 cm against 1 cm).
* **ζ_o ΔH and ζ_CDC |U_diff|, per unit area** (`DOIGParams.reference_cell`). ΔH and |U_diff| are sums over
  top-down cells, so a cell of edge e counts as ``cell_weight = (e / reference_cell)²`` MEM cells: ζ_o is
  per nat of a 5 mm cell and ζ_CDC per changed 5 mm cell (per 25 mm²).
* **τ_u needs no conversion.** It thresholds the per-cell ratio K / Σ η (Eq. 5), which depends on the number
  of classes K and on the Dirichlet evidence a cell has gathered — with the geometric σ_o, ``w_semantic`` once
  per observation per cell it is seen in (`belief.integrate_rays`), whatever the cell size or ray count, as
  long as at least one ray meets the cell (the presets' observation strides give ~2 rays per cell edge). So
  with the geometric σ_o a cell is certain after the same number of observations in every preset, and the
  certain *area* is the same. A learned σ_o's evidence per cell is what its checkpoint (one per grid) was
  trained to output; τ_u is then to be read against that checkpoint's evidence scale.

**Input checks.** The public functions check shapes always and, on concrete (non-traced) inputs, values too:
``occ_prob`` must be finite and in [0, 1], a `Belief`'s evidence finite and positive (`Belief.validate`) — one
NaN voxel would otherwise make the gain of every view whose rays reach it NaN. Inside ``jax.jit`` only the
shapes are checked, so a caller that jits these functions calls `validate_occupancy_probability` /
``belief.validate(grid)`` on its inputs once, outside jit.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax import evidential
from msmem_jax._validate import check_finite_array, check_shape, is_concrete
from msmem_jax.belief import (Belief, ObservationParams, certain_changed_cells, class_region, estimated_class,
                              expected_occupancy, integrate_observation, integrate_rays)
from msmem_jax.geometry.camera import Intrinsics, ViewPool
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.geometry.raycast import Segment, march, march_wavefront

#: MEM's IG scale factor (``reduce_vi`` in information_gain_utils.py).
MEM_IG_SCALE = 7.0 / 102.0
#: MEM's voxel (and top-down cell) edge, metres (mem_reference.md §1): the unit length and area of the weights.
MEM_VOXEL_SIZE = 0.005
#: MEM's IG ray stride on its 640×480 camera (mem_reference.md §4.1).
MEM_IG_STRIDE = 8
#: MEM's IG rays per view, 80 × 60 = 4800: the unit ray count of the IG.
MEM_IG_RAYS = math.prod(Intrinsics.mem().ray_grid_shape(MEM_IG_STRIDE))


@dataclasses.dataclass(frozen=True)
class IGParams:
  """Parameters of the occlusion-aware information gain (hashable: a static jit argument).

  Attributes:
    opaque: p ≥ opaque is treated as certainly occupied (blocks the ray, no entropy). MEM: 0.95.
    transparent: p ≤ transparent is treated as certainly free. MEM: 0.05.
    scale: overall factor s (MEM: 7/102).
    reference_rays: the IG is expressed per view of this many rays: a view of R rays is weighted
      reference_rays / R (`ig_ray_weight`; MEM: 4800). None: the raw sum over the view's rays.
    reference_voxel: metres; a voxel of edge e counts along a ray as e / reference_voxel MEM voxels of the
      same p̃ (`ig_voxel_steps`, module docstring; MEM: 5 mm). None: one step per voxel (raw).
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
  reference_rays: int | None = MEM_IG_RAYS
  reference_voxel: float | None = MEM_VOXEL_SIZE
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
    if self.reference_rays is not None and (isinstance(self.reference_rays, bool) or int(self.reference_rays) !=
                                            self.reference_rays or self.reference_rays < 1):
      raise ValueError(f"reference_rays must be a positive integer or None, got {self.reference_rays!r}")
    if self.reference_voxel is not None and not (math.isfinite(self.reference_voxel) and self.reference_voxel > 0):
      raise ValueError(f"reference_voxel must be a positive length or None, got {self.reference_voxel!r}")


def ig_ray_weight(rays_per_view: int, params: IGParams = IGParams()) -> float:
  """Weight of a view's ray sum in MEM units: ``reference_rays / rays_per_view`` (1 when ``reference_rays`` is None)."""
  if params.reference_rays is None:
    return 1.0
  return float(params.reference_rays) / float(rays_per_view)


def ig_voxel_steps(grid: GridSpec, params: IGParams = IGParams()) -> float:
  """MEM voxels per voxel along a ray: ``voxel_size / reference_voxel`` (1 when ``reference_voxel`` is None)."""
  if params.reference_voxel is None:
    return 1.0
  return float(grid.voxel_size) / float(params.reference_voxel)


def thresholded_probability(occ_prob, params: IGParams = IGParams()):
  """p̃: the opacity-thresholded occupancy probability used by the IG (exactly 0 or 1 past the thresholds)."""
  p = jnp.clip(jnp.asarray(occ_prob, jnp.float32), 0.0, 1.0)
  return jnp.where(p >= params.opaque, 1.0, jnp.where(p <= params.transparent, 0.0, p))


def bernoulli_entropy(p):
  """H(p) = −p ln p − (1 − p) ln(1 − p) in nats, with H(0) = H(1) = 0."""
  p = jnp.asarray(p)
  return jax.scipy.special.entr(p) + jax.scipy.special.entr(1.0 - p)


def voxel_transmittance(p, steps: float = 1.0):
  """Transmittance (1 − p̃)^steps of a voxel that counts as ``steps`` MEM voxels along a ray."""
  return 1.0 - p if steps == 1.0 else jnp.power(1.0 - p, steps)


def ig_table(occ_prob, params: IGParams = IGParams(), entropy=None, steps: float = 1.0):
  """The per-voxel ``(N, 2)`` table [entropy source, transmittance] the marcher gathers.

  With ``steps`` = 1 (one MEM voxel per voxel) it is [H(p̃), 1 − p̃]; a voxel that counts as m = ``steps``
  MEM voxels (`ig_voxel_steps`) gives [H(p̃)(1 − (1 − p̃)^m)/p̃, (1 − p̃)^m] (module docstring).
  ``entropy`` optionally replaces H(p̃) (e.g. zeroed where a view has already looked).
  """
  p = thresholded_probability(occ_prob, params)
  h = bernoulli_entropy(p) if entropy is None else jnp.asarray(entropy, jnp.float32)
  t = voxel_transmittance(p, steps)
  if steps != 1.0:  # Σ_{i<m} H (1 − p)^i; its p → 0 limit is m H
    h = h * jnp.where(p > 0, (1.0 - t) / jnp.where(p > 0, p, 1.0), steps)
  return jnp.stack([h.reshape(-1), t.reshape(-1)], axis=-1)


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
  """IG of one view from its rays ``(R, 3)``, ``(R, 3)``, ``(R,)`` on ``occ_prob`` ``(nx, ny, nz)`` (MEM units:
  weighted by `ig_ray_weight` of R and with `ig_voxel_steps`). Inputs are checked as by `all_view_gains`."""
  validate_occupancy_probability(occ_prob, grid)
  _check_entropy(entropy, grid)
  table = ig_table(occ_prob, params, entropy, ig_voxel_steps(grid, params))
  weight = params.scale * ig_ray_weight(np.shape(origins)[0], params)
  return weight * jnp.sum(ray_gains(table, origins, directions, depth_factor, grid, params))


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
  return params.scale * ig_ray_weight(r, params) * g.reshape(-1)[:v]


def all_view_gains(occ_prob, pool: ViewPool, grid: GridSpec, params: IGParams = IGParams(), entropy=None):
  """IG of every view in ``pool`` on ``occ_prob`` ``(nx, ny, nz)`` → ``(V,)``, in one call (MEM units, module
  docstring).

  Callers jit it with ``grid`` and ``params`` static: ``jax.jit(all_view_gains, static_argnames=("grid",
  "params"))``. ``occ_prob`` must have ``grid.shape`` and, when concrete, be finite and in [0, 1]; ``entropy``
  (optional, replaces H(p̃)) must have ``grid.shape`` and, when concrete, be finite and ≥ 0 (ValueError naming
  the argument otherwise). Under jit the values are not checked: call `validate_occupancy_probability` outside.
  """
  validate_occupancy_probability(occ_prob, grid)
  _check_entropy(entropy, grid)
  return _view_gains(occ_prob, pool, grid, params, entropy)


def _view_gains(occ_prob, pool: ViewPool, grid: GridSpec, params: IGParams, entropy=None):
  """`all_view_gains` without its input checks."""
  return _pool_gains_from_table(ig_table(occ_prob, params, entropy, ig_voxel_steps(grid, params)), pool, grid, params)


def all_view_gains_batch(occ_probs, pool: ViewPool, grid: GridSpec, params: IGParams = IGParams()):
  """IG of every view for a stack of candidate maps ``(B, nx, ny, nz)`` → ``(B, V)`` (inputs checked as by
  `all_view_gains`, under the name ``occ_probs``)."""
  if np.ndim(occ_probs) != 4 or tuple(np.shape(occ_probs)[1:]) != grid.shape:
    raise ValueError(f"occ_probs must have shape (B, {', '.join(map(str, grid.shape))}) (B maps of grid.shape), "
                     f"got {np.shape(occ_probs)}")
  check_finite_array("occ_probs", occ_probs, lo=0.0, hi=1.0)
  return jax.vmap(lambda p: _view_gains(p, pool, grid, params))(occ_probs)


def validate_occupancy_probability(occ_prob, grid: GridSpec | None = None, name: str = "occ_prob"):
  """Check an occupancy probability map; returns it. The public check of ``occ_prob`` before a jitted call.

  The shape must be ``grid.shape`` (when ``grid`` is given) and, for a concrete (non-traced) array, every
  entry finite and in [0, 1]; a ValueError names ``name`` otherwise. Inside ``jax.jit`` only the shape is
  checked (the values are tracers), which is why `all_view_gains` and its siblings check values only when
  called eagerly: a caller that jits them calls this (or ``belief.validate(grid)`` on the belief the map
  comes from) once, outside jit.
  """
  if grid is not None and tuple(np.shape(occ_prob)) != grid.shape:
    raise ValueError(f"{name} must have shape grid.shape {grid.shape}, got {np.shape(occ_prob)}")
  check_finite_array(name, occ_prob, lo=0.0, hi=1.0)
  return occ_prob


def _check_entropy(entropy, grid: GridSpec):
  if entropy is None:
    return
  if tuple(np.shape(entropy)) != grid.shape:
    raise ValueError(f"entropy must have shape grid.shape {grid.shape}, got {np.shape(entropy)}")
  check_finite_array("entropy", entropy, lo=0.0)


def _check_view(view, pool: ViewPool):
  """A concrete scalar view index must index the pool (JAX would clamp an index past the end silently)."""
  if np.ndim(view) != 0:
    raise ValueError(f"view must be a scalar view index, got shape {np.shape(view)}")
  if is_concrete(view):
    v, n = int(view), pool.num_views
    if not -n <= v < n:
      raise ValueError(f"view must index one of the pool's {n} views, got {v}")


def _check_view_mask(name: str, mask, pool: ViewPool):
  if mask is not None:
    check_shape(name, mask, (pool.num_views,))


# ----------------------------------------------------------------------------- frustum / render
class _MaskState(struct.PyTreeNode):
  count: jax.Array


def view_frustum_mask(pool: ViewPool, view, grid: GridSpec, params: IGParams = IGParams()):
  """Voxels sampled by the rays of view ``view`` (occlusion ignored) → ``(nx, ny, nz)`` bool."""
  _check_view(view, pool)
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
  """Most likely return of each ray on a belief: the ray length where 1 − T first reaches ½ (T as in the IG,
  with `ig_voxel_steps`).

  Returns ``(R,)`` ray lengths (NaN where the ray leaves the grid with T > ½). ``occ_prob`` is checked as by
  `all_view_gains`.
  """
  validate_occupancy_probability(occ_prob, grid)
  return _expected_return(occ_prob, origins, directions, depth_factor, grid, params)


def _expected_return(occ_prob, origins, directions, depth_factor, grid: GridSpec, params: IGParams):
  t_voxel = voxel_transmittance(thresholded_probability(occ_prob, params), ig_voxel_steps(grid, params)).reshape(-1)

  def step(s: _DepthState, seg: Segment):
    new_t = s.trans * jnp.take(t_voxel, seg.flat)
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
  belief.validate(grid)
  _check_view(view, pool)
  return _simulate_observation(belief, pool, view, grid, params, obs_params)


def _simulate_observation(belief: Belief, pool: ViewPool, view, grid: GridSpec, params: IGParams,
                          obs_params: ObservationParams) -> Belief:
  o, d, f = pool.origins[view], pool.directions[view], pool.depth_factor[view]
  t_hit = _expected_return(expected_occupancy(belief), o, d, f, grid, params)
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


def observed_voxels(depth, intrinsics: Intrinsics, pose, grid: GridSpec, stride: int = 1,
                    params: ObservationParams = ObservationParams()):
  """``(nx, ny, nz)`` bool: the voxels a depth image's rays reached — passed through as free or hit — by the
  geometric observation model (`belief.integrate_observation` applied to a zero-evidence counter), whatever
  σ_o then makes of the image. What `vpp` / `doig` take as ``looked`` (module docstring, "IG memory")."""
  counter = Belief(jnp.ones(grid.shape + (2,), jnp.float32), jnp.ones(grid.shape2d + (2,), jnp.float32))
  labels = jnp.full(jnp.shape(depth), -1, jnp.int32)
  seen = integrate_observation(counter, depth, labels, intrinsics, pose, grid, params, stride)
  return jnp.sum(seen.occupancy, -1) > 2.0


def unlook_changed(looked, before: Belief, after: Belief, change: float = 0.1):
  """``looked`` cleared where ``after``'s expected occupancy differs from ``before``'s by more than ``change``."""
  moved = jnp.abs(expected_occupancy(after) - expected_occupancy(before)) > change
  return jnp.asarray(looked, bool) & ~moved


def _unlooked_entropy(prob, params: IGParams, looked):
  """H(p̃) where not ``looked`` (0 where looked); None without a mask (MEM's IG)."""
  if looked is None:
    return None
  return jnp.where(looked, 0.0, bernoulli_entropy(thresholded_probability(prob, params)))


def vpp(belief: Belief, pool: ViewPool, grid: GridSpec, params: IGParams = IGParams(), top_k: int = 1,
        mode: str = "frustum", obs_params: ObservationParams = ObservationParams(), exclude=None,
        looked=None) -> VPPResult:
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
    looked: optional ``(nx, ny, nz)`` bool voxels already looked at, which carry no gain (module docstring,
      "IG memory"; ``mode="exact"`` ignores it in the second step).

  Raises:
    ValueError: on a bad ``belief`` (`Belief.validate`: shapes, and finite positive evidence when concrete),
      ``exclude`` not of shape ``(V,)``, ``looked`` not of the grid's shape, or a bad ``mode`` / ``top_k``.
  """
  if mode not in ("frustum", "exact"):
    raise ValueError(f"mode must be 'frustum' or 'exact', got {mode!r}")
  v = pool.num_views
  if not (1 <= int(top_k) <= v):
    raise ValueError(f"top_k must be in [1, {v}], got {top_k}")
  belief.validate(grid)
  _check_view_mask("exclude", exclude, pool)
  if looked is not None:
    check_shape("looked", looked, grid.shape)
  prob = expected_occupancy(belief)
  h_left = _unlooked_entropy(prob, params, looked)
  first = _view_gains(prob, pool, grid, params, entropy=h_left)
  masked = first if exclude is None else jnp.where(exclude, -jnp.inf, first)
  _, cand = jax.lax.top_k(masked, int(top_k))
  h = bernoulli_entropy(thresholded_probability(prob, params)) if h_left is None else h_left

  def second_step(view):
    if mode == "frustum":
      ent = jnp.where(view_frustum_mask(pool, view, grid, params), 0.0, h)
      g = _view_gains(prob, pool, grid, params, entropy=ent)
    else:
      after = _simulate_observation(belief, pool, view, grid, params, obs_params)
      g = _view_gains(expected_occupancy(after), pool, grid, params)
    g = g if exclude is None else jnp.where(exclude, -jnp.inf, g)
    j = jnp.argmax(g)
    return g[j], j

  second, follow = jax.lax.map(second_step, cand)
  utility = masked[cand] + second
  b = jnp.argmax(utility)
  return VPPResult(first, cand, second, follow, utility, cand[b], follow[b], utility[b])


# ---------------------------------------------------------------------------------- OIG / DOIG
def semantic_entropy(belief: Belief, roi=None):
  """Σ over cells (optionally an ``(nx, ny)`` bool ROI) of the entropy of E[Φ^S] (nats, per cell of the grid)."""
  h = evidential.categorical_entropy(evidential.dirichlet_mean(belief.semantic))
  return jnp.sum(h if roi is None else jnp.where(roi, h, 0.0))


OWN_CELLS = ("none", "vacated", "moved")


@dataclasses.dataclass(frozen=True)
class DOIGParams:
  """Weights of OIG (Eq. 4) and DOIG (Eq. 7), in MEM's units (module docstring).

  Attributes:
    zeta_o: ζ_o, weight of the semantic entropy change ΔH, per nat of a ``reference_cell`` cell (MEM: 0.2).
    one_sided: MEM's choice — only an entropy increase is penalised (ζ_o·min(0, ΔH)); False uses the
      signed ΔH of Eq. 4.
    zeta_cdc: ζ_CDC, IG units per certain ``reference_cell`` cell whose class changes (Lagrange multiplier
      of Eq. 6).
    tau_u: τ_u, the Dirichlet-uncertainty threshold K/Σ η of a certain cell (Eq. 5). A per-cell ratio set
      by the evidence per observation per cell and the class count, not by the cell size or ray count, so
      one value serves every preset (module docstring).
    certain_in: which belief's certainty Eq. 5 uses: "after" (as printed), "before" or "both".
    reference_cell: metres; ΔH and |U_diff| are counted in cells of this edge (`cell_weight`; MEM: 5 mm).
      None: per cell of the grid (raw).
    own_cells: which cells of the manipulated object are not collateral disturbance (`grasp_own_cells`,
      `push_own_cells`): ``"moved"`` (default) its cells before the action and, for a push, the
      background cells it is pushed onto; ``"vacated"`` only its cells before the action; ``"none"``
      every cell counts (Eq. 5 as printed; the behaviour before this convention).
    max_object_size: metres; bounds the flood fill that finds the object's cells (iterations = size / cell).
    target_radius: metres; a grasp centre outside every object cell takes the nearest object cell within
      this distance (the pads close on the object, so it is within about half the opening).
  """

  zeta_o: float = 0.2
  one_sided: bool = True
  zeta_cdc: float = 0.05
  tau_u: float = 0.5
  certain_in: str = "after"
  reference_cell: float | None = MEM_VOXEL_SIZE
  own_cells: str = "moved"
  max_object_size: float = 0.25
  target_radius: float = 0.04

  def __post_init__(self):
    if self.certain_in not in ("after", "before", "both"):
      raise ValueError(f"certain_in must be 'after', 'before' or 'both', got {self.certain_in!r}")
    if self.zeta_o < 0 or self.zeta_cdc < 0 or self.tau_u <= 0:
      raise ValueError("zeta_o and zeta_cdc must be ≥ 0 and tau_u > 0")
    if self.own_cells not in OWN_CELLS:
      raise ValueError(f"own_cells must be one of {OWN_CELLS}, got {self.own_cells!r}")
    if self.reference_cell is not None and not (math.isfinite(self.reference_cell) and self.reference_cell > 0):
      raise ValueError(f"reference_cell must be a positive length or None, got {self.reference_cell!r}")
    if not (self.max_object_size > 0 and self.target_radius >= 0):
      raise ValueError("max_object_size must be > 0 and target_radius ≥ 0")


def cell_weight(grid: GridSpec | None, params: DOIGParams = DOIGParams()) -> float:
  """MEM cells per top-down cell: ``(voxel_size / reference_cell)²`` (1 when ``reference_cell`` is None)."""
  if params.reference_cell is None:
    return 1.0
  if grid is None:
    raise ValueError("the cell weight needs the grid (pass grid=), or use DOIGParams(reference_cell=None) for "
                     "per-cell sums")
  return (float(grid.voxel_size) / float(params.reference_cell)) ** 2


def entropy_term(before: Belief, after: Belief, params: DOIGParams = DOIGParams(), roi=None, grid=None):
  """ζ_o ΔH with ΔH = H_sem(before) − H_sem(after) (clipped to ≤ 0 when ``one_sided``), in MEM cells."""
  dh = semantic_entropy(before, roi) - semantic_entropy(after, roi)
  if params.one_sided:
    dh = jnp.minimum(dh, 0.0)
  return params.zeta_o * cell_weight(grid, params) * dh


def cdc_penalty(before: Belief, after: Belief, params: DOIGParams = DOIGParams(), roi=None, own=None, grid=None):
  """ζ_CDC |U_diff(Φ, Φ̃)| (Eq. 7) in MEM cells: the collateral-disturbance penalty of a manipulation.

  ``own`` (optional ``(nx, ny)`` bool): the manipulated object's own cells, which are not counted
  (`grasp_own_cells`, `push_own_cells`).
  """
  mask = certain_changed_cells(before, after, params.tau_u, params.certain_in, exclude=own)
  if roi is not None:
    mask = mask & roi
  return params.zeta_cdc * cell_weight(grid, params) * jnp.sum(mask).astype(jnp.float32)


# ------------------------------------------------------------------ the manipulated object's own cells
_OWN_DOC = r"""
**Convention: the manipulated object's own cells are not collateral disturbance.** Eq. 5 as printed counts
every certain cell u whose class changes, U_diff = {u | N_cls / Σ_c η_{t+1,u,c} < τ_u, ρ_{t+1,u} ≠ ρ_{t,u}};
taken literally, grasping an object counts every certain cell it vacates (37–45 cells per grasp at 2 cm).
The paper's wording says what the term is for: "While manipulation actions inherently alter the map state,
whose introduced uncertainty is captured by ΔH(Φ_t, Φ̃_{t+1}), the resulting scene change to mapped and
certain regions shall be additionally penalized for disturbing the scene stability" — a *Collateral*
Disturbance Constraint, "a localized scene change penalty", so that "the selected optimal action a_t*
effectively balances targeted occluder reduction with the preservation of previously mapped evidential
certainty". The change to the manipulated object itself is the intended, "inherent" one (ΔH's part); the
CDC penalises the change to the rest of the map. So its cells are taken out of U_diff:

* the object is found in the belief *before* the action, without the predictor (σ_g, σ_p, learned or
  geometric, may predict anything): it is the connected region of the before-belief's class map ρ_t that
  contains the target cell and has its class (`msmem_jax.belief.class_region`: 4-connected, same ρ,
  ρ ≠ background, across gaps of one or two cells that hold no other object, grown for at most
  ``max_object_size`` / cell steps). Certainty is not required for membership, so the exclusion depends
  neither on τ_u nor on ``certain_in``;
* grasp: the target cell is the cell under the grasp centre (``center_xy``, between the pads); if that cell is
  not an object cell (a face never seen from above), the object cell nearest to the centre within
  ``target_radius``;
* push: the target cell is the first object cell on the segment ``start_xy`` → ``end_xy`` (the object the tool
  touches first, as σ_p's contact); with ``own_cells="moved"`` the object's region shifted by the push
  (end − contact, the tool's travel after contact) is its own too where it covers cells that were
  background before (floor it now stands on); where it lands on another object, those cells still count;
* everything else — neighbours the fingers or the tool sweep through, objects a pushed object lands on, other
  objects of a footprint a predictor merges with the target — still counts.

Objects of one class less than three cells apart are one region (the class map has no instances);
``max_object_size`` bounds it. ``own_cells="none"`` restores Eq. 5 as printed.
"""


def _object_iterations(grid: GridSpec, params: DOIGParams) -> int:
  return max(1, int(round(params.max_object_size / grid.voxel_size)))


def _shift_cells(mask, di, dj):
  """``mask`` ``(nx, ny)`` shifted by (di, dj) cells (traced), uncovered cells False."""
  nx, ny = mask.shape
  ii = jnp.arange(nx)[:, None] - di
  jj = jnp.arange(ny)[None, :] - dj
  inside = (ii >= 0) & (ii < nx) & (jj >= 0) & (jj < ny)
  return inside & mask[jnp.clip(ii, 0, nx - 1), jnp.clip(jj, 0, ny - 1)]


def grasp_own_cells(before: Belief, center_xy, grid: GridSpec, params: DOIGParams = DOIGParams()):
  """``(nx, ny)`` bool: the cells of the object a grasp at ``center_xy`` removes, in ``before`` (see below).

  Pure and single-candidate; ``jax.vmap`` over ``center_xy`` ``(G, 2)``.
  """
  if params.own_cells == "none":
    return jnp.zeros(grid.shape2d, bool)
  c = jnp.asarray(center_xy, jnp.float32)
  nx, ny = grid.shape2d
  vs = grid.voxel_size
  cx = grid.origin[0] + (jnp.arange(nx, dtype=jnp.float32) + 0.5) * vs
  cy = grid.origin[1] + (jnp.arange(ny, dtype=jnp.float32) + 0.5) * vs
  dx, dy = jnp.abs(cx - c[0])[:, None], jnp.abs(cy - c[1])[None, :]
  obj = estimated_class(before) > 0
  centre_d2 = jnp.where(obj, dx ** 2 + dy ** 2, jnp.inf)  # nearest cell centre = the cell holding the point
  k = jnp.argmin(centre_d2.reshape(-1))
  gap = jnp.hypot(jnp.maximum(dx - 0.5 * vs, 0.0), jnp.maximum(dy - 0.5 * vs, 0.0)).reshape(-1)[k]
  ok = jnp.isfinite(centre_d2.reshape(-1)[k]) & (gap <= params.target_radius)
  seed = (jnp.arange(nx * ny) == k).reshape(nx, ny) & ok
  return class_region(before, seed, _object_iterations(grid, params))


def push_own_cells(before: Belief, start_xy, end_xy, grid: GridSpec, params: DOIGParams = DOIGParams()):
  """``(nx, ny)`` bool: the cells of the object a push ``start_xy`` → ``end_xy`` moves, in ``before`` (see below).

  Pure and single-candidate; ``jax.vmap`` over the pushes.
  """
  if params.own_cells == "none":
    return jnp.zeros(grid.shape2d, bool)
  start = jnp.asarray(start_xy, jnp.float32)
  end = jnp.asarray(end_xy, jnp.float32)
  nx, ny = grid.shape2d
  n = 2 * (nx + ny) + 1  # ≥ 2 samples per cell along any segment inside the grid
  s = jnp.linspace(0.0, 1.0, n)
  pts = start[None] + s[:, None] * (end - start)[None]
  i, j, ok = grid.cell_of(pts)
  rho = estimated_class(before)
  touch = ok & (rho[i, j] > 0)
  first = jnp.argmax(touch)
  hit = jnp.any(touch)
  seed = jnp.zeros(grid.shape2d, bool).at[i[first], j[first]].set(hit)
  region = class_region(before, seed, _object_iterations(grid, params))
  if params.own_cells == "moved":
    shift = jnp.where(hit, jnp.round((end - pts[first]) / grid.voxel_size), 0.0).astype(jnp.int32)
    region = region | (_shift_cells(region, shift[0], shift[1]) & (rho == 0))
  return region


grasp_own_cells.__doc__ += _OWN_DOC
push_own_cells.__doc__ += _OWN_DOC


class DOIGScores(NamedTuple):
  """Scores of manipulation candidates (each field ``(N,)`` in the batched form), in MEM units.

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
         doig_params: DOIGParams = DOIGParams(), roi=None, exclude=None, own=None, looked=None,
         change: float = 0.1) -> DOIGScores:
  """OIG and DOIG of one manipulation with predicted post-action belief ``after``.

  ``looked``: optional ``(nx, ny, nz)`` bool, the voxels already looked at (IG memory, module docstring); the
  view gains on ``after`` then count only voxels not looked at once `unlook_changed` (``change``) cleared what
  the action changes.

  ``exclude``: optional ``(V,)`` bool views not to choose. ``own``: optional ``(nx, ny)`` bool, the manipulated
  object's own cells, left out of U_diff (`grasp_own_cells` / `push_own_cells`; `mmas.decide` passes them).
  ``roi``: optional ``(nx, ny)`` bool cells the entropy and CDC terms count.

  Raises:
    ValueError: naming ``before`` / ``after`` (`Belief.validate`: shapes, and finite positive evidence when
      concrete; both must have the same classes), or ``roi`` / ``exclude`` / ``own`` of the wrong shape.
  """
  before.validate(grid, "before")
  after.validate(grid, "after")
  if np.shape(after.semantic) != np.shape(before.semantic):
    raise ValueError(f"after.semantic must have the shape of before.semantic {np.shape(before.semantic)}, "
                     f"got {np.shape(after.semantic)}")
  _check_doig_masks(pool, grid, roi, exclude, own)
  if looked is not None:
    check_shape("looked", looked, grid.shape)
  return _doig(before, after, pool, grid, params, doig_params, roi, exclude, own, looked, change)


def _check_doig_masks(pool: ViewPool, grid: GridSpec, roi=None, exclude=None, own=None, n=None):
  """Shapes of `doig`'s masks (``own`` with a leading candidate axis of ``n`` when given)."""
  if roi is not None:
    check_shape("roi", roi, grid.shape2d)
  _check_view_mask("exclude", exclude, pool)
  if own is not None:
    check_shape("own", own, grid.shape2d if n is None else (n,) + grid.shape2d)


def _doig(before: Belief, after: Belief, pool: ViewPool, grid: GridSpec, params: IGParams,
          doig_params: DOIGParams, roi=None, exclude=None, own=None, looked=None, change: float = 0.1) -> DOIGScores:
  """`doig` without its input checks."""
  prob = expected_occupancy(after)
  if looked is not None:
    looked = unlook_changed(looked, before, after, change)
  g = _view_gains(prob, pool, grid, params, entropy=_unlooked_entropy(prob, params, looked))
  if exclude is not None:
    g = jnp.where(exclude, -jnp.inf, g)
  j = jnp.argmax(g)
  et = entropy_term(before, after, doig_params, roi, grid)
  o = et + g[j]
  c = cdc_penalty(before, after, doig_params, roi, own, grid)
  return DOIGScores(g[j], j, et, o, c, o - c)


def oig(before: Belief, after: Belief, pool: ViewPool, grid: GridSpec, params: IGParams = IGParams(),
        doig_params: DOIGParams = DOIGParams(), roi=None):
  """OIG (Eq. 4) of one manipulation: ζ_o ΔH + max_v IG(v | Φ̃)."""
  return doig(before, after, pool, grid, params, doig_params, roi).oig


def doig_batch(before: Belief, afters: Belief, pool: ViewPool, grid: GridSpec, params: IGParams = IGParams(),
               doig_params: DOIGParams = DOIGParams(), roi=None, valid=None, own=None) -> DOIGScores:
  """Score a stack of candidate post-action beliefs (leading axis N) in one call → `DOIGScores` of ``(N,)``.

  ``valid`` ``(N,)`` bool marks real candidates in a padded set; invalid ones get ``doig = −inf``.
  ``own`` ``(N, nx, ny)`` bool: each candidate's own cells (see `doig`). Inputs are checked as by `doig`, the
  stack under the names ``afters.occupancy`` / ``afters.semantic`` (shapes ``(N,) +`` before's; finite,
  positive evidence when concrete).
  """
  before.validate(grid, "before")
  if np.ndim(afters.occupancy) != 5:
    raise ValueError(f"afters.occupancy must have shape (N, nx, ny, nz, 2), got {np.shape(afters.occupancy)}")
  n = np.shape(afters.occupancy)[0]
  for field in ("occupancy", "semantic"):
    want, got = (n,) + np.shape(getattr(before, field)), np.shape(getattr(afters, field))
    if got != want:
      raise ValueError(f"afters.{field} must have shape {want} (N candidates of before.{field}), got {got}")
    check_finite_array(f"afters.{field}", getattr(afters, field), lo=0.0, lo_open=True)
  _check_doig_masks(pool, grid, roi, None, own, n)
  if valid is not None:
    check_shape("valid", valid, (n,))
  if own is None:
    scores = jax.vmap(lambda a: _doig(before, a, pool, grid, params, doig_params, roi))(afters)
  else:
    scores = jax.vmap(lambda a, m: _doig(before, a, pool, grid, params, doig_params, roi, own=m))(afters, own)
  if valid is not None:
    scores = scores._replace(doig=jnp.where(valid, scores.doig, -jnp.inf), oig=jnp.where(valid, scores.oig, -jnp.inf))
  return scores
