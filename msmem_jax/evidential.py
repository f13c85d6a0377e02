r"""Evidential beliefs: Beta, Dirichlet and von Mises-Fisher (S^2) utilities.

Every public function is pure, ``jax.jit``-able (callers compose ``jax.jit``;
``categorical_entropy``'s ``axis`` and ``vmf_sample``'s ``shape`` are then
static), ``jax.vmap``/``jax.grad`` safe (no Python control flow on traced
values) and broadcasts over leading axes. Guarded points use the "double
``where``" pattern (the unused branch is fed a safe dummy input) so that
values *and* gradients stay finite.

Float32 stability at large evidence
-----------------------------------
Textbook ``lgamma``/``digamma`` formulas for Beta/Dirichlet entropies and KLs
cancel catastrophically in float32 once the evidence reaches ~1e4..1e6 (the
Beta(1e6, 1e6) entropy, about -6.53, is a difference of terms of size ~1.4e7).
We therefore split off the Stirling part of ``lnΓ`` and ``ψ``:

.. math::

    g(x) = \ln\Gamma(x) - [(x - \tfrac12)\ln x - x], \qquad
    h(x) = \psi(x) - \ln x ,

which are O(1) and smooth, and rewrite every quantity so that only O(1) terms
(or terms that vanish exactly when two distributions coincide) are added:

.. math::

    \ln B(\eta) = \sum_k \eta_k \ln\frac{\eta_k}{S}
        - \tfrac12\sum_k\ln\eta_k + \tfrac12\ln S + \sum_k g(\eta_k) - g(S),

    H_{Dir}(\eta) = \tfrac12\sum_k \ln\frac{\eta_k}{S} - \tfrac{K-1}{2}\ln S
        + \sum_k g(\eta_k) - g(S) - \sum_k(\eta_k - 1)\,(h(\eta_k) - h(S)),

    \psi(\eta_k) - \psi(S) = \ln\frac{\eta_k}{S} + h(\eta_k) - h(S),

with :math:`S = \sum_k \eta_k` (the Beta functions evaluate the K = 2 case,
``eta = (alpha, beta)``). ``g`` and ``h`` use their asymptotic series for
x >= 3 and, below that, the exact three-step recurrence
``Γ(x) = Γ(x+3) / (x(x+1)(x+2))`` written with ``log1p`` so that no large
terms cancel. Measured float32 error against float64/mpmath: |Δg| <= 5e-7 for
x >= 1e-3 and |Δh| <= 3.1e-7 for x >= 0.5 (relative <= 9e-7 for all x in
[1e-6, 1e7]).

Three further rewrites remove the remaining cancellations (see
``dirichlet_kl``): ``h(η_k) - h(S)`` and ``g(η2) - g(η1)`` are computed as
divided differences instead of differences of rounded values; ``S - η_k`` is a
prefix + suffix sum; and for nearby beliefs the O(evidence·δ) first-order
parts of :math:`\sum_k \eta_{2k}\Delta_k` are summed in closed form. Measured
(float32 vs mpmath, evidence 1e-6..1e6): entropies within 3.4e-7·max(1, |H|),
KLs within 1.3e-6·max(1, KL), and KLs below 1e-6 between nearby beliefs
within 5e-10 absolute.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

__all__ = [
    "beta_mean",
    "beta_variance",
    "beta_uncertainty",
    "beta_entropy",
    "beta_kl",
    "dirichlet_mean",
    "dirichlet_uncertainty",
    "dirichlet_entropy",
    "dirichlet_kl",
    "categorical_entropy",
    "evidence_from_logits",
    "vmf_log_normalizer",
    "vmf_log_prob",
    "vmf_mean_resultant_length",
    "vmf_entropy",
    "vmf_sample",
    "vmf_kl",
    "project_approach",
]

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_2PI = math.log(2.0 * math.pi)
_LOG_4PI = math.log(4.0 * math.pi)

# Switch point between the recurrence and the asymptotic series of g and h.
_GH_SWITCH = 3.0
# vMF small-kappa series switch points (float32 error of both branches is
# <= ~3e-7 absolute at the switch; the truncated series error is far below that).
_VMF_LOGC_SWITCH = 0.5
_VMF_A3_SWITCH = 0.5
_VMF_ENTROPY_SWITCH = 0.5
_VMF_SAMPLE_SWITCH = 1e-4
# Relative mismatch below which KLs use the log1p form of ln(η2/S2) - ln(η1/S1).
_NEAR = 0.5


# --------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------- #
def _as_float(*xs):
  """Converts inputs to arrays sharing one floating dtype (at least float32)."""
  arrs = [jnp.asarray(x) for x in xs]
  dtype = jnp.result_type(*[a.dtype for a in arrs], jnp.float32)
  if not jnp.issubdtype(dtype, jnp.floating):  # pragma: no cover - defensive
    dtype = jnp.float32
  out = tuple(a.astype(dtype) for a in arrs)
  return out if len(out) > 1 else out[0]


def _safe_sqrt(x):
  """sqrt(x) for x >= 0 with a finite (zero) gradient at x <= 0."""
  pos = x > 0
  return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _g0(x):
  r"""Stirling remainder of the log-gamma function, without its constant.

    ``_g0(x) = g(x) - ½ln 2π``: the constants cancel in the KLs, and ~1/(12x)
    keeps full relative precision at large x.

    .. math::

        g(x) = \ln\Gamma(x) - [(x - \tfrac12)\ln x - x]
             \approx \tfrac12\ln 2\pi + \frac{1}{12x} - \frac{1}{360x^3}
               + \frac{1}{1260x^5} - \frac{1}{1680x^7} + \frac{1}{1188x^9}

    for x >= 3 (truncation error < 5e-8). For x < 3 the recurrence
    :math:`\ln\Gamma(x) = \ln\Gamma(x+3) - \ln[x(x+1)(x+2)]` gives exactly

    .. math::

        g(x) = g(x+3) + (x + \tfrac12)\,\mathrm{log1p}(3/x)
               + \mathrm{log1p}\Big(\frac{3x+7}{(x+1)(x+2)}\Big) - 3 .

    Args:
      x: positive array.

    Returns:
      g(x), same shape.
    """
  lo = x < _GH_SWITCH
  xl = jnp.where(lo, x, 1.0)
  xh = jnp.where(lo, x + 3.0, x)
  r = 1.0 / xh
  r2 = r * r
  series = r * (1.0 / 12.0 + r2 * (-1.0 / 360.0 + r2 * (1.0 / 1260.0 + r2 * (-1.0 / 1680.0 + r2 * (1.0 / 1188.0)))))
  corr = ((xl + 0.5) * jnp.log1p(3.0 / xl) + jnp.log1p((3.0 * xl + 7.0) / ((xl + 1.0) * (xl + 2.0))) - 3.0)
  return series + jnp.where(lo, corr, 0.0)


def _series_divdiff(r1, r2, coefs):
  """[Σ_n c_n (r2^n - r1^n)] / (r2 - r1) = Σ_n c_n P_n, P_n = Σ_{k<n} r1^(n-1-k) r2^k."""
  p = jnp.ones_like(r1)
  r2n = r2  # r2^(n-1) at the top of iteration n
  acc = coefs.get(1, 0.0) * p
  for n in range(2, max(coefs) + 1):
    p = r1 * p + r2n
    r2n = r2n * r2
    if n in coefs:
      acc = acc + coefs[n] * p
  return acc


def _log_shift_ratio(x1, x2, d):
  """log1p(3/x2) - log1p(3/x1) = log1p(z), z = -3d/((x1+3) x2), plus z itself.

    For |z| ≥ 0.5 (z → -1 when x1 ≪ 1 ≪ d) it is evaluated from the exact
    factorisation 1 + z = x1 (x2 + 3) / ((x1 + 3) x2) instead.
    """
  z = -3.0 * d / ((x1 + 3.0) * x2)
  near = jnp.abs(z) < 0.5
  lp_near = jnp.log1p(jnp.where(near, z, 0.0))
  lp_far = jnp.log(x1 / x2) + jnp.log((x2 + 3.0) / (x1 + 3.0))
  return jnp.where(near, lp_near, lp_far), z


_G_COEFS = {1: 1.0 / 12.0, 3: -1.0 / 360.0, 5: 1.0 / 1260.0, 7: -1.0 / 1680.0, 9: 1.0 / 1188.0}
_H_COEFS = {1: -0.5, 2: -1.0 / 12.0, 4: 1.0 / 120.0, 6: -1.0 / 252.0, 8: 1.0 / 240.0, 10: -1.0 / 132.0}


def _h_divdiff(x, d):
  r"""Divided difference [h(x + d) - h(x)] / d without cancellation (x, d > 0).

    Here h(x) = ψ(x) - ln x, whose asymptotic series (truncation error < 4e-8
    for x >= 3) is

    .. math::

        h(x) \approx -\frac{1}{2x} - \frac{1}{12x^2} + \frac{1}{120x^4}
               - \frac{1}{252x^6} + \frac{1}{240x^8} - \frac{1}{132x^{10}},

    and for x < 3, from :math:`\psi(x) = \psi(x+3) - \sum_{k<3} 1/(x+k)`,
    :math:`h(x) = h(x+3) + \mathrm{log1p}(3/x) - 1/x - 1/(x+1) - 1/(x+2)`.

    ``h(x) - h(x + d)`` is needed whenever the second argument is a sum
    ``S = x + d`` (e.g. ``h(α) - h(α + β)``); computing it as a difference of two
    rounded ``h`` values loses all accuracy when d ≪ x ~ O(1) although it gets
    multiplied by a large evidence in the KLs. Piece by piece, with
    x1 = x, x2 = x + d and the same branch (recurrence if x1 < 3) for both:

    .. math::

        \frac{r_2^n - r_1^n}{d} = -r_1 r_2\sum_{k<n} r_1^{n-1-k} r_2^{k},\quad
        r_i = 1/y_i \text{ (series part)},

        \frac{\mathrm{corr}(x_2)-\mathrm{corr}(x_1)}{d} =
          \frac{1}{x_1x_2} + \frac{1}{(x_1+1)(x_2+1)} + \frac{1}{(x_1+2)(x_2+2)}
          + \frac{\mathrm{log1p}(z)}{d},\quad z = -\frac{3d}{(x_1+3)x_2}

    (with :math:`\mathrm{log1p}(z)/d = -3\,\mathrm{log1p}(z)/(z (x_1+3)x_2)`
    by series for |z| < 1e-3).
    """
  lo = x < _GH_SWITCH
  x2 = x + d
  y1 = jnp.where(lo, x + 3.0, x)
  y2 = jnp.where(lo, x2 + 3.0, x2)
  r1 = 1.0 / y1
  r2 = 1.0 / y2
  dseries = -(r1 * r2) * _series_divdiff(r1, r2, _H_COEFS)
  # recurrence correction (only where x < 3)
  xl = jnp.where(lo, x, 1.0)
  dl = jnp.where(lo, d, 1.0)
  x2l = xl + dl
  lp, z = _log_shift_ratio(xl, x2l, dl)
  tiny = jnp.abs(z) < 1e-3
  z_series = 1.0 + z * (-0.5 + z * (1.0 / 3.0 - z * 0.25))  # log1p(z)/z
  lp_over_d = jnp.where(tiny, -3.0 / ((xl + 3.0) * x2l) * z_series, lp / jnp.where(tiny, 1.0, dl))
  dcorr = (1.0 / (xl * x2l) + 1.0 / ((xl + 1.0) * (x2l + 1.0)) + 1.0 / ((xl + 2.0) * (x2l + 2.0)) + lp_over_d)
  return dseries + jnp.where(lo, dcorr, 0.0)


def _g0_diff(x, x2, d):
  r"""g(x2) - g(x) without cancellation, given d = x2 - x (x, x2 > 0, d of any sign).

    For |d| > x/2 the plain difference is accurate enough and is used. Otherwise
    the recurrence branch is used for both points when min(x, x + d) < 3:

    .. math::

        \mathrm{corr}(x_2) - \mathrm{corr}(x_1) = d\,\mathrm{log1p}(3/x_2)
          + (x_1 + \tfrac12)\,\mathrm{log1p}(z)
          + 2\,\mathrm{log1p}\tfrac{d}{x_1+3} - \mathrm{log1p}\tfrac{d}{x_1+1}
          - \mathrm{log1p}\tfrac{d}{x_1+2},

    and the divided difference of the series part as in ``_h_divdiff``. The
    naive difference of two ``g`` values has an absolute error ~5e-7 that does
    not shrink as the two beliefs approach each other.
    """
  near = jnp.abs(d) <= 0.5 * x
  far = _g0(x2) - _g0(x)
  dn = jnp.where(near, d, 0.0)
  x2 = jnp.where(near, x2, x)
  lo = jnp.minimum(x, x2) < _GH_SWITCH
  y1 = jnp.where(lo, x + 3.0, x)
  y2 = jnp.where(lo, x2 + 3.0, x2)
  r1 = 1.0 / y1
  r2 = 1.0 / y2
  dseries = -dn * (r1 * r2) * _series_divdiff(r1, r2, _G_COEFS)
  xl = jnp.where(lo, x, 1.0)
  dl = jnp.where(lo, dn, 0.0)
  x2l = xl + dl
  lp, _ = _log_shift_ratio(xl, x2l, dl)
  dcorr = (dl * jnp.log1p(3.0 / x2l) + (xl + 0.5) * lp + 2.0 * jnp.log1p(dl / (xl + 3.0)) - jnp.log1p(dl / (xl + 1.0)) -
           jnp.log1p(dl / (xl + 2.0)))
  return jnp.where(near, dseries + jnp.where(lo, dcorr, 0.0), far)


def _exclusive_sum(x):
  """For each k, sum_{j != k} x_j over the last axis, without cancellation."""
  zeros = jnp.zeros_like(x[..., :1])
  pre = jnp.concatenate([zeros, jnp.cumsum(x, axis=-1)[..., :-1]], axis=-1)
  rev = jnp.flip(x, axis=-1)
  suf = jnp.flip(jnp.concatenate([zeros, jnp.cumsum(rev, axis=-1)[..., :-1]], axis=-1), axis=-1)
  return pre + suf


def _cancel_min(p, q, r, s, p2, q2, r2, s2):
  """p*q - r*s or p2*q2 - r2*s2 (equal in exact arithmetic), whichever has the
    smaller terms and hence the smaller rounding error of the cancellation."""
  first = jnp.abs(p * q) + jnp.abs(r * s) <= jnp.abs(p2 * q2) + jnp.abs(r2 * s2)
  return jnp.where(first, p * q - r * s, p2 * q2 - r2 * s2)


def _log1p_minus_id(r):
  """log1p(r) - r for |r| < 0.5 without cancellation (series below |r| = 0.1)."""
  small = jnp.abs(r) < 0.1
  rb = jnp.where(small, 0.25, r)
  # -r^2 (1/2 - r/3 + r^2/4 - ... - r^9/11)
  poly = 1.0 / 11.0
  for n in range(10, 1, -1):
    poly = 1.0 / n - r * poly
  return jnp.where(small, -r * r * poly, jnp.log1p(rb) - rb)


def _sum_x2_log_frac_diff(num, x1, s1, x2, s2):
  r"""Σ_k x2_k [ln(x2_k/S2) - ln(x1_k/S1)] over the last axis, float32-stable.

    ``num`` must equal ``x2*S1 - x1*S2`` computed without cancellation (and
    ``s1``, ``s2`` have a kept last axis). With :math:`r_k = num_k/(x1_k S_2)`,
    :math:`\Delta_k = \mathrm{log1p}(r_k)` is accurate when the fractions are
    close; otherwise the plain difference of logs is used (also avoids
    overflow). When *all* components are close, the first-order parts, each of
    size ~ evidence·r, are summed in closed form,

    .. math::

        \sum_k x_{2k} r_k = \sum_k \frac{num_k^2}{S_1 S_2 x_{1k}} \ge 0,

    so that nothing of size O(evidence·r) cancels: Σ x2 Δ =
    Σ num²/(S1 S2 x1) + Σ x2 (log1p(r) − r). This resolves KLs ~1e-7 between
    nearby beliefs with evidence ~1e6.
    """
  r = num / (x1 * s2)
  near = jnp.abs(r) < _NEAR
  r_safe = jnp.where(near, r, 0.0)
  far = jnp.log(x2 / s2) - jnp.log(x1 / s1)
  form_a = jnp.sum(x2 * jnp.where(near, jnp.log1p(r_safe), far), axis=-1)
  all_near = jnp.all(near, axis=-1)
  num_safe = jnp.where(all_near[..., None], num, 0.0)
  form_b = jnp.sum(jnp.square(num_safe) / (s1 * s2 * x1) + x2 * _log1p_minus_id(r_safe), axis=-1)
  return jnp.where(all_near, form_b, form_a)


def _log_ratio(x2, x1, d):
  """ln(x2/x1) given d = x2 - x1: log1p(d/x1) when close, else log(x2/x1)."""
  r = d / x1
  near = jnp.abs(r) < _NEAR
  return jnp.where(near, jnp.log1p(jnp.where(near, r, 0.0)), jnp.log(x2 / x1))


# --------------------------------------------------------------------------- #
# Beta
# --------------------------------------------------------------------------- #
def beta_mean(alpha, beta):
  r"""Mean of Beta(α, β): :math:`\alpha / (\alpha + \beta)`.

    Args:
      alpha: positive (occupied / positive) evidence, any shape.
      beta: positive (free / negative) evidence, broadcastable with ``alpha``.

    Returns:
      The mean, broadcast shape.
    """
  alpha, beta = _as_float(alpha, beta)
  return alpha / (alpha + beta)


def beta_variance(alpha, beta):
  r"""Variance of Beta(α, β).

    .. math:: \mathrm{Var} = \frac{\alpha\beta}{S^2 (S + 1)}
              = \frac{(\alpha/S)(\beta/S)}{S + 1}, \quad S = \alpha + \beta

    (the second form cannot overflow).

    Args:
      alpha: positive evidence.
      beta: positive evidence, broadcastable with ``alpha``.

    Returns:
      The variance, broadcast shape.
    """
  alpha, beta = _as_float(alpha, beta)
  s = alpha + beta
  return (alpha / s) * (beta / s) / (s + 1.0)


def beta_uncertainty(alpha, beta):
  """Subjective-logic uncertainty mass of a binomial opinion: :math:`u = 2 / S`.

    Args:
      alpha: positive evidence.
      beta: positive evidence, broadcastable with ``alpha``.

    Returns:
      u in (0, ∞) (u = 1 for the uniform prior α = β = 1), broadcast shape.
    """
  alpha, beta = _as_float(alpha, beta)
  return 2.0 / (alpha + beta)


def beta_entropy(alpha, beta):
  r"""Differential entropy of Beta(α, β), float32-stable at large evidence.

    .. math::

        H = \ln B(\alpha,\beta) - (\alpha-1)\psi(\alpha) - (\beta-1)\psi(\beta)
            + (S-2)\psi(S)
          = \tfrac12\Big[\ln\frac{\alpha}{S} + \ln\frac{\beta}{S} - \ln S\Big]
            + g(\alpha) + g(\beta) - g(S)
            - (\alpha-1)(h(\alpha)-h(S)) - (\beta-1)(h(\beta)-h(S)),

    with g, h the Stirling remainders (module docstring), evaluated as the K = 2
    case of ``dirichlet_entropy``. For large evidence
    :math:`H \to \tfrac12\ln(2\pi e\,\alpha\beta / (S^2(S+1)))`.

    Args:
      alpha: positive evidence.
      beta: positive evidence, broadcastable with ``alpha``.

    Returns:
      Entropy in nats (≤ 0, zero for the uniform Beta(1, 1)), broadcast shape.
    """
  alpha, beta = _as_float(alpha, beta)
  return dirichlet_entropy(jnp.stack(jnp.broadcast_arrays(alpha, beta), axis=-1))


def beta_kl(alpha1, beta1, alpha2, beta2):
  r"""KL(Beta(α1, β1) ‖ Beta(α2, β2)), float32-stable at large evidence.

    Written as cross-entropy minus entropy with the Stirling split; with
    :math:`\Delta_\alpha = \ln(\alpha_2/S_2) - \ln(\alpha_1/S_1)` (likewise
    :math:`\Delta_\beta`), :math:`d_\alpha = \alpha_2-\alpha_1`,
    :math:`d_\beta = \beta_2-\beta_1`:

    .. math::

        KL = \alpha_2\Delta_\alpha + \beta_2\Delta_\beta
             + \tfrac12\Big[\ln\frac{\alpha_1}{\alpha_2} + \ln\frac{\beta_1}{\beta_2}
             + \ln\frac{S_2}{S_1}\Big]
             + [g(\alpha_2)+g(\beta_2)-g(S_2)] - [g(\alpha_1)+g(\beta_1)-g(S_1)]
             - d_\alpha (h(\alpha_1)-h(S_1)) - d_\beta (h(\beta_1)-h(S_1)).

    Evaluated as the K = 2 case of ``dirichlet_kl`` (see there for the
    cancellation-free evaluation of each term): KL(p‖p) == 0 exactly at any
    evidence, and e.g. KL(Beta(1e6, 1e6) ‖ Beta(1e6 + 1, 1e6)) ≈ 2.5e-7 is
    resolved in float32. The result is clamped at 0.

    Args:
      alpha1, beta1: evidence of the first distribution (p).
      alpha2, beta2: evidence of the second distribution (q).

    Returns:
      KL(p‖q) ≥ 0 in nats, broadcast shape.
    """
  a1, b1, a2, b2 = jnp.broadcast_arrays(*_as_float(alpha1, beta1, alpha2, beta2))
  return dirichlet_kl(jnp.stack([a1, b1], axis=-1), jnp.stack([a2, b2], axis=-1))


# --------------------------------------------------------------------------- #
# Dirichlet (categories along the last axis)
# --------------------------------------------------------------------------- #
def dirichlet_mean(eta):
  r"""Mean of Dir(η) over the last axis: :math:`\eta_k / S`, :math:`S = \sum_k\eta_k`.

    Args:
      eta: positive concentrations, shape (..., K).

    Returns:
      Probability vectors, shape (..., K).
    """
  eta = _as_float(eta)
  return eta / jnp.sum(eta, axis=-1, keepdims=True)


def dirichlet_uncertainty(eta):
  """Subjective-logic uncertainty mass :math:`u = K / S` of Dir(η).

    Args:
      eta: positive concentrations, shape (..., K).

    Returns:
      u, shape (...) (u = 1 for the uniform prior η = 1).
    """
  eta = _as_float(eta)
  k = eta.shape[-1]
  return k / jnp.sum(eta, axis=-1)


def dirichlet_entropy(eta):
  r"""Differential entropy of Dir(η) (last axis), float32-stable at large evidence.

    .. math::

        H = \ln B(\eta) + (S-K)\psi(S) - \sum_k(\eta_k-1)\psi(\eta_k)
          = \tfrac12\sum_k\ln\frac{\eta_k}{S} - \tfrac{K-1}{2}\ln S
            + \sum_k g(\eta_k) - g(S) - \sum_k(\eta_k-1)(h(\eta_k)-h(S))

    (identical to :math:`\tfrac12\sum_k\ln\eta_k - (K-\tfrac12)\ln S + \dots`),
    with :math:`h(\eta_k) - h(S) = -R_k\,Dh(\eta_k, R_k)` where
    :math:`R_k = \sum_{j
e k}\eta_j` (a prefix + suffix sum, never S − η_k)
    and Dh the cancellation-free divided difference of h. The entropy is taken
    w.r.t. the Lebesgue measure on the first K-1 coordinates of the simplex (the
    convention of ``scipy.stats.dirichlet``; for K = 2 it is the Beta entropy).

    Args:
      eta: positive concentrations, shape (..., K).

    Returns:
      Entropy in nats, shape (...).
    """
  eta = _as_float(eta)
  k = eta.shape[-1]
  s = jnp.sum(eta, axis=-1, keepdims=True)
  rest = _exclusive_sum(eta)
  g0 = _g0(jnp.concatenate([eta, s], axis=-1))  # one fused call for η_k and S
  terms = 0.5 * jnp.log(eta / s) + g0[..., :k] + (eta - 1.0) * rest * _h_divdiff(eta, rest)
  s = s[..., 0]
  return (jnp.sum(terms, axis=-1) - 0.5 * (k - 1) * jnp.log(s) - g0[..., k] + (k - 1) * _HALF_LOG_2PI)


def dirichlet_kl(eta1, eta2):
  r"""KL(Dir(η1) ‖ Dir(η2)) over the last axis, float32-stable.

    Cross-entropy minus entropy with the Stirling split. With
    :math:`d = \eta_2 - \eta_1`, :math:`D = \sum_k d_k = S_2 - S_1`,
    :math:`\Delta_k = \ln(\eta_{2k}/S_2) - \ln(\eta_{1k}/S_1)`,
    :math:`R_{1k} = \sum_{j
e k}\eta_{1j}`:

    .. math::

        KL = \sum_k \eta_{2k}\Delta_k
             + \tfrac12\Big[\sum_k\ln\frac{\eta_{1k}}{\eta_{2k}} + \ln\frac{S_2}{S_1}\Big]
             + \sum_k [g(\eta_{2k}) - g(\eta_{1k})] - [g(S_2) - g(S_1)]
             + \sum_k d_k R_{1k}\,Dh(\eta_{1k}, R_{1k}),

    which is :math:`\ln B(\eta_2) - \ln B(\eta_1) + \sum_k(\eta_{1k}-\eta_{2k})
    (\psi(\eta_{1k})-\psi(S_1))` regrouped so that every term vanishes
    identically at η1 = η2 (KL(p‖p) == 0 exactly) and no term cancels
    catastrophically for nearby beliefs:

    * :math:`\Delta_k = \mathrm{log1p}(r_k)`,
      :math:`r_k = (\eta_{2k}S_1 - \eta_{1k}S_2)/(\eta_{1k}S_2)` with the
      numerator from the exact identities
      :math:`d_kR_{1k} - \eta_{1k}(D - d_k) = \eta_{2k}R_{1k} - \eta_{1k}R_{2k}`
      (whichever has the smaller terms); when all :math:`|r_k| < 1/2`,
      :math:`\sum_k\eta_{2k}\Delta_k = \sum_k num_k^2/(S_1S_2\eta_{1k}) +
      \sum_k\eta_{2k}(\mathrm{log1p}(r_k) - r_k)`, free of O(evidence·r) terms;
    * g differences and the h divided difference are evaluated without
      subtracting rounded values (``_g0_diff``, ``_h_divdiff``);
    * log ratios use ``log1p(d/η1)`` when close.

    Measured float32 error against mpmath (evidence 1e-6..1e6, K = 2, 4):
    relative ≲ 1.2e-6 of max(1, KL); absolute ≲ 5e-10 for KL < 1e-6 between
    nearby beliefs (e.g. KL(Beta(1e6, 1e6) ‖ Beta(1e6 + 1, 1e6)) = 2.5e-7 is
    resolved). The result is clamped at 0.

    Args:
      eta1: concentrations of p, shape (..., K).
      eta2: concentrations of q, broadcastable with ``eta1``.

    Returns:
      KL(p‖q) ≥ 0 in nats, shape (...).
    """
  e1, e2 = _as_float(eta1, eta2)
  e1, e2 = jnp.broadcast_arrays(e1, e2)
  k = e1.shape[-1]
  s1 = jnp.sum(e1, axis=-1, keepdims=True)
  s2 = jnp.sum(e2, axis=-1, keepdims=True)
  d = e2 - e1
  dd = jnp.sum(d, axis=-1, keepdims=True)
  rest1 = _exclusive_sum(e1)
  rest2 = _exclusive_sum(e2)
  num = _cancel_min(d, rest1, e1, _exclusive_sum(d), e2, rest1, e1, rest2)
  mixed = _sum_x2_log_frac_diff(num, e1, s1, e2, s2)
  # components and the totals S in one fused call each
  x1 = jnp.concatenate([e1, s1], axis=-1)
  x2 = jnp.concatenate([e2, s2], axis=-1)
  dx = jnp.concatenate([d, dd], axis=-1)
  sign = jnp.concatenate([jnp.ones((k,), e1.dtype), -jnp.ones((1,), e1.dtype)])
  gdiff = _g0_diff(x1, x2, dx)
  lratio = _log_ratio(x2, x1, dx)  # ln(x2/x1)
  terms = sign * (gdiff - 0.5 * lratio)
  hterm = d * rest1 * _h_divdiff(e1, rest1)  # = -d_k (h(η1k) - h(S1))
  kl = mixed + jnp.sum(terms, axis=-1) + jnp.sum(hterm, axis=-1)
  return jnp.maximum(kl, 0.0)


def categorical_entropy(p, axis=-1):
  r"""Shannon entropy :math:`-\sum_k p_k \ln p_k` with :math:`0\ln 0 = 0`.

    Gradients are finite at p_k = 0 (they are taken as 0 there).

    Args:
      p: probabilities (non-negative, summing to 1 along ``axis``).
      axis: the category axis.

    Returns:
      Entropy in nats, ``p`` with ``axis`` removed.
    """
  p = _as_float(p)
  pos = p > 0
  p_safe = jnp.where(pos, p, 1.0)
  return -jnp.sum(jnp.where(pos, p * jnp.log(p_safe), 0.0), axis=axis)


def evidence_from_logits(logits):
  """Evidence parameters from unconstrained network outputs: softplus(logits) + 1.

    Args:
      logits: any real array.

    Returns:
      Concentrations ≥ 1 (zero logit → ln 2 + 1), same shape.
    """
  return jax.nn.softplus(_as_float(logits)) + 1.0


# --------------------------------------------------------------------------- #
# von Mises-Fisher on S^2 (unit vectors along the last axis, size 3)
# --------------------------------------------------------------------------- #
def _one_minus_exp_m2k(kappa):
  """t(κ) = 1 - e^{-2κ} = -expm1(-2κ), computed without cancellation."""
  return -jnp.expm1(-2.0 * kappa)


def _vmf_log_c_plus_kappa(kappa):
  """ℓ(κ) = log C(κ) + κ = log κ - log 2π - log(1 - e^{-2κ}) (series near 0)."""
  small = kappa < _VMF_LOGC_SWITCH
  ks = jnp.where(small, kappa, 0.0)
  kl = jnp.where(small, 1.0, kappa)
  k2 = ks * ks
  series = -_LOG_4PI + ks + k2 * (-1.0 / 6.0 + k2 * (1.0 / 180.0 + k2 * (-1.0 / 2835.0 + k2 *
                                                                         (1.0 / 37800.0 - k2 / 467775.0))))
  large = jnp.log(kl) - _LOG_2PI - jnp.log(_one_minus_exp_m2k(kl))
  return jnp.where(small, series, large)


def vmf_log_normalizer(kappa):
  r"""Log normaliser of the vMF density on S²: :math:`\log C(\kappa)`.

    .. math::

        C(\kappa) = \frac{\kappa}{4\pi\sinh\kappa}, \qquad
        \log C = \log\kappa - \log 2\pi - \kappa - \log(-\mathrm{expm1}(-2\kappa)).

    For κ < 0.5 the series :math:`\log(\kappa/\sinh\kappa) = -\kappa^2/6 +
    \kappa^4/180 - \kappa^6/2835 + \kappa^8/37800 - \kappa^{10}/467775` is used, so κ = 0 gives exactly
    :math:`-\log 4\pi` with a finite (zero) gradient. Stable for κ ≫ 1e4.

    Args:
      kappa: concentration ≥ 0.

    Returns:
      log C(κ), same shape.
    """
  kappa = _as_float(kappa)
  return _vmf_log_c_plus_kappa(kappa) - kappa


def vmf_log_prob(x, mu, kappa):
  r"""Log density of vMF(μ, κ) on S² w.r.t. the area measure.

    .. math::

        \log p(x) = \log C(\kappa) + \kappa\,\mu^\top x
                   = [\log C(\kappa) + \kappa] - \tfrac{\kappa}{2}\|x - \mu\|^2,

    the second form (used here, exact for unit x and μ) avoids cancelling two
    terms of size κ.

    Args:
      x: unit vectors, shape (..., 3).
      mu: unit mean directions, broadcastable with ``x``.
      kappa: concentrations ≥ 0, broadcastable with ``x[..., 0]``.

    Returns:
      Log densities, broadcast batch shape (last axis removed).
    """
  x, mu, kappa = _as_float(x, mu, kappa)
  half_sq = 0.5 * jnp.sum(jnp.square(x - mu), axis=-1)  # = 1 - mu.x for unit vectors
  return _vmf_log_c_plus_kappa(kappa) - kappa * half_sq


def _vmf_a3_parts(kappa):
  """Returns (A₃(κ), 1 - A₃(κ)), both without cancellation."""
  small = kappa < _VMF_A3_SWITCH
  ks = jnp.where(small, kappa, 0.0)
  kl = jnp.where(small, 1.0, kappa)
  k2 = ks * ks
  series = ks * (1.0 / 3.0 + k2 * (-1.0 / 45.0 + k2 * (2.0 / 945.0 + k2 * (-1.0 / 4725.0 + k2 * (2.0 / 93555.0)))))
  t = _one_minus_exp_m2k(kl)
  e = jnp.exp(-2.0 * kl)
  inv = 1.0 / kl
  # coth κ = 1 + 2 e^{-2κ}/t
  a_large = 1.0 + 2.0 * e / t - inv
  om_large = inv - 2.0 * e / t
  a = jnp.where(small, series, a_large)
  om = jnp.where(small, 1.0 - series, om_large)
  return a, om


def vmf_mean_resultant_length(kappa):
  r"""Mean resultant length of vMF on S²: :math:`A_3(\kappa) = \coth\kappa - 1/\kappa`.

    :math:`E[x] = A_3(\kappa)\,\mu`. Uses :math:`\coth\kappa = 1 + 2e^{-2\kappa}/
    (1 - e^{-2\kappa})` and, for κ < 0.5, the series
    :math:`\kappa/3 - \kappa^3/45 + 2\kappa^5/945 - \kappa^7/4725 + 2\kappa^9/93555`.
    A₃(0) = 0 (gradient 1/3); A₃(κ) → 1 − 1/κ for large κ.

    Args:
      kappa: concentration ≥ 0.

    Returns:
      A₃(κ) ∈ [0, 1), same shape.
    """
  kappa = _as_float(kappa)
  return _vmf_a3_parts(kappa)[0]


def vmf_entropy(kappa):
  r"""Differential entropy of vMF on S² (w.r.t. area): :math:`H = -\log C(\kappa) - \kappa A_3(\kappa)`.

    Rearranged to avoid cancelling O(κ) terms:

    .. math::

        H = \log 2\pi + 1 - \log\kappa + \log(1 - e^{-2\kappa})
            - \frac{2\kappa e^{-2\kappa}}{1 - e^{-2\kappa}},

    and for κ < 0.5 the series :math:`\log 4\pi - \kappa^2/6 + \kappa^4/60 -
    \kappa^6/567 + \kappa^8/5400 - \kappa^{10}/51975`. H(0) = log 4π (uniform sphere); for large κ
    :math:`H \approx \log(2\pi e/\kappa)`.

    Args:
      kappa: concentration ≥ 0.

    Returns:
      Entropy in nats, same shape.
    """
  kappa = _as_float(kappa)
  small = kappa < _VMF_ENTROPY_SWITCH
  ks = jnp.where(small, kappa, 0.0)
  kl = jnp.where(small, 1.0, kappa)
  k2 = ks * ks
  series = _LOG_4PI + k2 * (-1.0 / 6.0 + k2 * (1.0 / 60.0 + k2 * (-1.0 / 567.0 + k2 * (1.0 / 5400.0 - k2 / 51975.0))))
  t = _one_minus_exp_m2k(kl)
  large = _LOG_2PI + 1.0 - jnp.log(kl) + jnp.log(t) - 2.0 * kl * jnp.exp(-2.0 * kl) / t
  return jnp.where(small, series, large)


def vmf_kl(mu1, kappa1, mu2, kappa2):
  r"""KL(vMF(μ1, κ1) ‖ vMF(μ2, κ2)) on S².

    .. math::

        KL = \log C(\kappa_1) + \kappa_1 A_3(\kappa_1) - \log C(\kappa_2)
             - \kappa_2 A_3(\kappa_1)\,\mu_2^\top\mu_1
           = \ell(\kappa_1) - \ell(\kappa_2) - (\kappa_1-\kappa_2)(1 - A_3(\kappa_1))
             + \tfrac12\kappa_2 A_3(\kappa_1)\|\mu_1-\mu_2\|^2,

    with :math:`\ell = \log C + \kappa` (no O(κ) terms cancel; the last form
    uses :math:`1-\mu_1^\top\mu_2 = \tfrac12\|\mu_1-\mu_2\|^2` for unit
    vectors). KL(p‖p) == 0 exactly; clamped at 0. Measured float32 error
    against mpmath for κ ∈ [0, 1e4]: ≤ 6e-7·max(1, KL) (inputs' own rounding
    contributes ~1e-7·κ2).

    Args:
      mu1: unit mean of p, shape (..., 3).
      kappa1: concentration of p (≥ 0), shape (...).
      mu2: unit mean of q, shape (..., 3).
      kappa2: concentration of q (≥ 0), shape (...).

    Returns:
      KL(p‖q) ≥ 0 in nats, broadcast batch shape.
    """
  mu1, kappa1, mu2, kappa2 = _as_float(mu1, kappa1, mu2, kappa2)
  a1, om1 = _vmf_a3_parts(kappa1)
  # ℓ(κ1) - ℓ(κ2); both in the large branch: log(κ1/κ2) + log(t2/t1).
  both = (kappa1 >= _VMF_LOGC_SWITCH) & (kappa2 >= _VMF_LOGC_SWITCH)
  k1s = jnp.where(both, kappa1, 1.0)
  k2s = jnp.where(both, kappa2, 1.0)
  dl_large = jnp.log(k1s / k2s) + jnp.log(_one_minus_exp_m2k(k2s) / _one_minus_exp_m2k(k1s))
  dl = jnp.where(both, dl_large, _vmf_log_c_plus_kappa(kappa1) - _vmf_log_c_plus_kappa(kappa2))
  half_sq = 0.5 * jnp.sum(jnp.square(mu1 - mu2), axis=-1)
  kl = dl - (kappa1 - kappa2) * om1 + kappa2 * a1 * half_sq
  return jnp.maximum(kl, 0.0)


def _tangent_basis(n):
  """Two unit vectors (e1, e2) with (e1, e2, n) a right-handed orthonormal frame.

    Branch-free construction (Duff et al., 2017, "Building an orthonormal
    basis, revisited"): with s = sign(n_z) (s = 1 at n_z = 0), a = -1/(s + n_z),
    b = n_x n_y a,
    e1 = (1 + s n_x² a, s b, -s n_x), e2 = (b, s + n_y² a, -n_y).
    Continuous except across n_z = 0; deterministic everywhere.
    """
  x, y, z = n[..., 0], n[..., 1], n[..., 2]
  s = jnp.where(z >= 0, 1.0, -1.0).astype(n.dtype)
  a = -1.0 / (s + z)
  b = x * y * a
  e1 = jnp.stack([1.0 + s * x * x * a, s * b, -s * x], axis=-1)
  e2 = jnp.stack([b, s + y * y * a, -y], axis=-1)
  return e1, e2


def vmf_sample(key, mu, kappa, shape=()):
  r"""Exact samples from vMF(μ, κ) on S² (Wood's algorithm, closed form for p = 3).

    The cosine :math:`w = \mu^\top x` has density ∝ :math:`e^{\kappa w}` on
    [−1, 1] and is drawn by inversion with u ∈ (0, 1]:

    .. math::

        w = 1 + \frac{1}{\kappa}\log\big(u + (1-u)e^{-2\kappa}\big)
          = 1 + \frac{\mathrm{log1p}((1-u)\,\mathrm{expm1}(-2\kappa))}{\kappa},

    evaluated as :math:`\delta = 1 - w` (so the tangent radius
    :math:`\sqrt{1-w^2} = \sqrt{\delta(2-\delta)}` keeps full precision at large κ);
    for κ < 1e-4, :math:`w = 2u - 1 + 2\kappa u(1-u) + O(\kappa^2)` (uniform at κ = 0).
    The tangent direction is uniform on the circle, built from a deterministic
    orthonormal basis (e1, e2) of μ⊥: :math:`x = w\mu + \sqrt{1-w^2}(\cos\phi\,e_1 +
    \sin\phi\,e_2)`.

    Shape convention (as in ``sample(sample_shape)`` of probabilistic
    libraries): the batch shape is ``B = broadcast(mu.shape[:-1], kappa.shape)``
    and the result has shape ``shape + B + (3,)``; every sample and every batch
    element uses independent randomness from the single ``key``.

    Args:
      key: a ``jax.random`` key.
      mu: unit mean directions, shape B_mu + (3,).
      kappa: concentrations ≥ 0, shape B_kappa (broadcastable with B_mu).
      shape: sample shape prepended to the output.

    Returns:
      Unit vectors, shape ``tuple(shape) + B + (3,)``.
    """
  mu, kappa = _as_float(mu, kappa)
  batch = jnp.broadcast_shapes(mu.shape[:-1], kappa.shape)
  shape = (shape,) if isinstance(shape, int) else tuple(shape)
  full = shape + tuple(batch)
  mu = jnp.broadcast_to(mu, tuple(batch) + (3,))
  kappa = jnp.broadcast_to(kappa, batch)
  ku, kphi = jax.random.split(key)
  u = 1.0 - jax.random.uniform(ku, full, dtype=mu.dtype)  # (0, 1]
  phi = (2.0 * math.pi) * jax.random.uniform(kphi, full, dtype=mu.dtype)
  k = jnp.broadcast_to(kappa, full)
  small = k < _VMF_SAMPLE_SWITCH
  kl = jnp.where(small, 1.0, k)
  delta_large = -jnp.log1p((1.0 - u) * jnp.expm1(-2.0 * kl)) / kl
  delta_small = 2.0 * (1.0 - u) - 2.0 * k * u * (1.0 - u)
  delta = jnp.clip(jnp.where(small, delta_small, delta_large), 0.0, 2.0)
  w = 1.0 - delta
  rad = _safe_sqrt(delta * (2.0 - delta))
  e1, e2 = _tangent_basis(mu)
  tangent = jnp.cos(phi)[..., None] * e1 + jnp.sin(phi)[..., None] * e2
  return w[..., None] * mu + rad[..., None] * tangent


def project_approach(mu_a_hat, kappa_a_hat, mu_b, eps=1e-6):
  r"""Projects an approach-direction vMF onto the plane orthogonal to μ_b (MS-MEM Eq. 9).

    .. math::

        v = \hat\mu_a - (\mu_b^\top\hat\mu_a)\,\mu_b, \qquad
        \mu_a = v / \|v\|, \qquad \kappa_a = \hat\kappa_a \|v\|,

    so for unit inputs :math:`\|v\| = \sin\angle(\hat\mu_a, \mu_b)`: the
    confidence in the approach direction shrinks as it becomes parallel to μ_b.
    Guard: when ‖v‖ < eps (â ∥ b) μ_a is a deterministic unit vector ⟂ μ_b
    (the first vector of the ``_tangent_basis`` frame of μ_b) and κ_a is still
    κ̂·‖v‖ (≈ 0). Values and gradients are finite everywhere (the gradient of
    ‖v‖ is taken as 0 at v = 0 exactly).

    Args:
      mu_a_hat: unit predicted approach directions, shape (..., 3).
      kappa_a_hat: predicted concentrations ≥ 0, shape (...).
      mu_b: unit directions that μ_a must be orthogonal to, shape (..., 3).
      eps: threshold on ‖v‖ for the parallel guard.

    Returns:
      (mu_a, kappa_a): unit vectors ⟂ μ_b of the broadcast shape (..., 3), and
      concentrations of shape (...).
    """
  mu_a_hat, kappa_a_hat, mu_b = _as_float(mu_a_hat, kappa_a_hat, mu_b)
  c = jnp.sum(mu_b * mu_a_hat, axis=-1, keepdims=True)
  v = mu_a_hat - c * mu_b
  norm = _safe_sqrt(jnp.sum(v * v, axis=-1))
  ok = norm >= eps
  n_safe = jnp.where(ok, norm, 1.0)
  fallback, _ = _tangent_basis(jnp.broadcast_to(mu_b, v.shape))
  mu_a = jnp.where(ok[..., None], v / n_safe[..., None], fallback)
  kappa_a = kappa_a_hat * norm
  return mu_a, kappa_a
