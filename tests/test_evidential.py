"""Tests for msmem_jax.evidential against independent float64 references.

References: scipy.stats (beta, dirichlet, vonmises_fisher), scipy.special closed
forms evaluated in float64, scipy.integrate.quad and Monte Carlo with scipy
samples. All library results are float32 (JAX default).
"""

import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, special, stats

from msmem_jax import evidential as ev

LOG_4PI = math.log(4.0 * math.pi)
# jitted entry points (one compilation per input shape instead of op-by-op dispatch)
J = SimpleNamespace(**{name: jax.jit(getattr(ev, name)) for name in ev.__all__ if name != "vmf_sample"})
SAMPLE = jax.jit(ev.vmf_sample, static_argnames="shape")
EXTREME = np.array([1e-6, 1e-4, 1e-2, 0.5, 1.0, 2.0, 3.0, 10.0, 1e2, 1e4, 1e5, 1e6], np.float32)
KAPPAS = np.array([0.0, 1e-8, 1e-3, 0.1, 1.0, 10.0, 1e3, 1e4], np.float32)


def f64(x):
  return np.asarray(x, dtype=np.float64)


def unit(v):
  v = np.asarray(v, np.float64)
  return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_units(rng, n):
  return unit(rng.normal(size=(n, 3)))


def log_uniform(rng, lo, hi, size):
  return np.float32(10.0**rng.uniform(math.log10(lo), math.log10(hi), size=size))


def extreme_pairs():
  a, b = np.meshgrid(EXTREME, EXTREME)
  return a.ravel(), b.ravel()


# --------------------------------------------------------------------------- #
# float64 references
# --------------------------------------------------------------------------- #
def beta_entropy_ref(a, b):
  a, b = f64(a), f64(b)
  s = a + b
  return (special.betaln(a, b) - (a - 1) * special.digamma(a) - (b - 1) * special.digamma(b) +
          (s - 2) * special.digamma(s))


def beta_kl_ref(a1, b1, a2, b2):
  a1, b1, a2, b2 = map(f64, (a1, b1, a2, b2))
  s1 = a1 + b1
  return (special.betaln(a2, b2) - special.betaln(a1, b1) + (a1 - a2) * (special.digamma(a1) - special.digamma(s1)) +
          (b1 - b2) * (special.digamma(b1) - special.digamma(s1)))


def dirichlet_kl_ref(e1, e2):
  e1, e2 = f64(e1), f64(e2)
  s1, s2 = e1.sum(-1), e2.sum(-1)
  lb = lambda e, s: special.gammaln(e).sum(-1) - special.gammaln(s)  # noqa: E731
  dig = special.digamma(e1) - special.digamma(s1)[..., None]
  return lb(e2, s2) - lb(e1, s1) + ((e1 - e2) * dig).sum(-1)


def vmf_quad(kappa):
  """log C(κ) and A3(κ) by quadrature of the w-marginal e^{κw} on [-1, 1]."""
  k = float(kappa)
  pts = [max(-1.0, 1.0 - 30.0 / k)] if k > 30 else None
  opts = dict(epsabs=0.0, epsrel=1e-12, limit=200, points=pts)
  z = integrate.quad(lambda w: math.exp(k * (w - 1.0)), -1.0, 1.0, **opts)[0]
  if k > 1.0:
    num_f = lambda w: w * (math.exp(k * (w - 1.0)) - math.exp(-2.0 * k))  # noqa: E731
  else:
    num_f = lambda w: w * math.exp(-k) * math.expm1(k * w)  # noqa: E731
  num = integrate.quad(num_f, -1.0, 1.0, **opts)[0]
  log_c = -math.log(2.0 * math.pi) - k - math.log(z)
  return log_c, num / z


def vmf_logc64(k):
  k = f64(k)
  return np.log(k) - LOG_4PI - (k + np.log1p(-np.exp(-2 * k)) - math.log(2.0))


def vmf_a64(k):
  k = f64(k)
  return 1.0 / np.tanh(k) - 1.0 / k


def vmf_kl64(mu1, k1, mu2, k2):
  a1 = vmf_a64(k1)
  return vmf_logc64(k1) + k1 * a1 - vmf_logc64(k2) - k2 * a1 * np.sum(mu1 * mu2, -1)


def project_ref(mh, kh, mb):
  mh, mb = f64(mh), f64(mb)
  v = mh - np.sum(mb * mh, -1, keepdims=True) * mb
  n = np.linalg.norm(v, axis=-1)
  return v / n[..., None], f64(kh) * n


def central_diff(f, x, rel=1e-6):
  """Gradient of a float64 scalar function f of a float64 vector x."""
  x = f64(x)
  g = np.zeros_like(x)
  for i in range(x.size):
    h = rel * max(abs(x.flat[i]), 1.0)
    xp, xm = x.copy(), x.copy()
    xp.flat[i] += h
    xm.flat[i] -= h
    g.flat[i] = (f(xp) - f(xm)) / (2 * h)
  return g


def assert_all_finite(tree):
  for leaf in jax.tree_util.tree_leaves(tree):
    assert np.all(np.isfinite(np.asarray(leaf))), leaf


# --------------------------------------------------------------------------- #
# Beta
# --------------------------------------------------------------------------- #
def test_beta_moments_vs_scipy():
  rng = np.random.default_rng(0)
  a = log_uniform(rng, 1e-3, 1e6, 300)
  b = log_uniform(rng, 1e-3, 1e6, 300)
  mean, var = stats.beta.stats(f64(a), f64(b), moments="mv")
  np.testing.assert_allclose(jax.jit(ev.beta_mean)(a, b), mean, rtol=1e-6)
  np.testing.assert_allclose(jax.jit(ev.beta_variance)(a, b), var, rtol=2e-6)
  np.testing.assert_allclose(jax.jit(ev.beta_uncertainty)(a, b), 2.0 / (f64(a) + f64(b)), rtol=1e-6)
  assert float(ev.beta_uncertainty(1.0, 1.0)) == 1.0
  # broadcasting
  assert ev.beta_mean(np.ones((4, 1)), np.ones((3,))).shape == (4, 3)


def test_beta_entropy_vs_scipy_random_and_extremes():
  rng = np.random.default_rng(1)
  a = np.concatenate([log_uniform(rng, 1e-6, 1e6, 400), extreme_pairs()[0]])
  b = np.concatenate([log_uniform(rng, 1e-6, 1e6, 400), extreme_pairs()[1]])
  ref = stats.beta(f64(a), f64(b)).entropy()
  np.testing.assert_allclose(ref, beta_entropy_ref(a, b), rtol=1e-9, atol=1e-8)  # refs agree
  out = np.asarray(jax.jit(ev.beta_entropy)(a, b))
  assert np.all(np.isfinite(out))
  err = np.abs(out - ref) / np.maximum(1.0, np.abs(ref))
  assert err.max() < 2e-6, (err.max(), a[err.argmax()], b[err.argmax()])
  # uniform Beta(1, 1) has zero entropy
  assert abs(float(J.beta_entropy(1.0, 1.0))) < 1e-6


def test_beta_entropy_large_evidence_limit():
  a = b = np.float32(1e6)
  s = 2e6
  gauss = 0.5 * math.log(2 * math.pi * math.e * 1e12 / (s**2 * (s + 1)))
  out = float(J.beta_entropy(a, b))
  assert abs(out - gauss) < 1e-3
  assert abs(out - stats.beta(1e6, 1e6).entropy()) < 5e-6
  # asymmetric large evidence
  out = float(J.beta_entropy(np.float32(3e5), np.float32(7e5)))
  assert abs(out - stats.beta(3e5, 7e5).entropy()) < 5e-6


def test_beta_kl_vs_quadrature():
  cases = [(1.0, 1.0, 2.0, 3.0), (2.5, 4.0, 1.5, 1.2), (8.0, 3.0, 3.0, 8.0), (20.0, 30.0, 25.0, 22.0),
           (1.3, 7.0, 1.0, 1.0)]
  for a1, b1, a2, b2 in cases:
    p, q = stats.beta(a1, b1), stats.beta(a2, b2)
    ref = integrate.quad(lambda x: p.pdf(x) * (p.logpdf(x) - q.logpdf(x)), 0, 1, epsabs=1e-12, limit=200)[0]
    out = float(J.beta_kl(np.float32(a1), np.float32(b1), np.float32(a2), np.float32(b2)))
    assert abs(out - ref) <= 2e-6 * max(1.0, ref), (a1, b1, a2, b2, out, ref)


def test_beta_kl_vs_closed_form_extremes_and_properties():
  rng = np.random.default_rng(2)
  p = log_uniform(rng, 1e-6, 1e6, (500, 4))
  extra = np.float32([
      [1e6, 1e6, 1e6 + 1, 1e6],
      [1e6 + 1, 1e6, 1e6, 1e6],
      [1e6, 1e6, 1.1e6, 1e6],
      [1e-6, 1e6, 1e-6, 1e6],
      [1e6, 1e-6, 1e6, 2e-6],
      [5.4e4, 2.1e4, 2.5, 0.034],
      [1.4e-6, 0.625, 1.6e-4, 4.6e5],
  ])
  p = np.concatenate([p, extra])
  out = np.asarray(jax.jit(ev.beta_kl)(*p.T))
  ref = beta_kl_ref(*p.T)
  assert np.all(np.isfinite(out)) and np.all(out >= 0)
  err = np.abs(out - ref) / np.maximum(1.0, np.abs(ref))
  assert err.max() < 3e-6, (err.max(), p[err.argmax()])
  # KL(Beta(1e6+1, 1e6) || Beta(1e6, 1e6)) ≈ 2.5e-7 is resolved in float32
  tiny = float(J.beta_kl(np.float32(1e6 + 1), np.float32(1e6), np.float32(1e6), np.float32(1e6)))
  assert abs(tiny - beta_kl_ref(1e6 + 1, 1e6, 1e6, 1e6)) < 2e-8
  # KL(p||p) == 0 at any evidence, KL >= 0
  a, b = extreme_pairs()
  self_kl = np.asarray(jax.jit(ev.beta_kl)(a, b, a, b))
  assert np.all(self_kl == 0.0)
  assert np.all(np.asarray(jax.jit(ev.beta_kl)(a, b, b, a)) >= 0.0)


# --------------------------------------------------------------------------- #
# Dirichlet / categorical
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("k", [2, 3, 5])
def test_dirichlet_mean_entropy_vs_scipy(k):
  rng = np.random.default_rng(10 + k)
  eta = log_uniform(rng, 1e-6, 1e6, (200, k))
  eta[0] = 1.0
  eta[1] = 1e6
  eta[2] = 1e-6
  eta[3, 0] = 1e6  # one dominant component
  eta[3, 1:] = 1e-6
  out_h = np.asarray(jax.jit(ev.dirichlet_entropy)(eta))
  out_m = np.asarray(jax.jit(ev.dirichlet_mean)(eta))
  out_u = np.asarray(jax.jit(ev.dirichlet_uncertainty)(eta))
  ref_h = np.array([stats.dirichlet.entropy(e) for e in f64(eta)])
  ref_m = np.array([stats.dirichlet.mean(e) for e in f64(eta)])
  err = np.abs(out_h - ref_h) / np.maximum(1.0, np.abs(ref_h))
  assert err.max() < 2e-6, (err.max(), eta[err.argmax()])
  np.testing.assert_allclose(out_m, ref_m, rtol=2e-6, atol=1e-30)
  np.testing.assert_allclose(out_u, k / f64(eta).sum(-1), rtol=2e-6)
  assert abs(float(J.dirichlet_entropy(np.ones(k, np.float32))) - stats.dirichlet.entropy(np.ones(k))) < 1e-6


def test_dirichlet_k2_matches_beta():
  rng = np.random.default_rng(3)
  e = log_uniform(rng, 1e-6, 1e6, (100, 2))
  e2 = log_uniform(rng, 1e-6, 1e6, (100, 2))
  np.testing.assert_allclose(J.dirichlet_entropy(e), J.beta_entropy(e[:, 0], e[:, 1]), rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(J.dirichlet_kl(e, e2), J.beta_kl(e[:, 0], e[:, 1], e2[:, 0], e2[:, 1]), rtol=1e-6,
                             atol=1e-6)


def test_dirichlet_kl_monte_carlo():
  rng = np.random.default_rng(4)
  cases = [([2.0, 3.0, 4.0], [1.0, 1.0, 1.0]), ([5.0, 1.5, 2.0, 8.0], [3.0, 3.0, 2.0, 4.0]), ([30.0,
                                                                                               20.0], [25.0, 28.0])]
  n = 20000
  for e1, e2 in cases:
    x = stats.dirichlet.rvs(e1, size=n, random_state=rng)
    x = np.clip(x, 1e-300, None)
    x /= x.sum(-1, keepdims=True)
    llr = stats.dirichlet.logpdf(x.T, e1) - stats.dirichlet.logpdf(x.T, e2)
    mc, se = llr.mean(), llr.std() / math.sqrt(n)
    out = float(J.dirichlet_kl(np.float32(e1), np.float32(e2)))
    assert abs(out - mc) < 5 * se + 1e-4, (e1, e2, out, mc, se)
    assert abs(out - dirichlet_kl_ref(e1, e2)) < 2e-6 * max(1.0, out)


@pytest.mark.parametrize("k", [3, 6])
def test_dirichlet_kl_closed_form_extremes_and_properties(k):
  rng = np.random.default_rng(20 + k)
  e1 = log_uniform(rng, 1e-6, 1e6, (300, k))
  e2 = log_uniform(rng, 1e-6, 1e6, (300, k))
  # near-identical, large evidence; dominant component
  e1[0], e2[0] = 1e6, 1e6
  e2[0, 0] = 1e6 + 1
  e1[1], e2[1] = 1e-6, 1e-6
  e1[1, 0], e2[1, 0] = 1e6, 2e6
  out = np.asarray(jax.jit(ev.dirichlet_kl)(e1, e2))
  ref = dirichlet_kl_ref(e1, e2)
  assert np.all(np.isfinite(out)) and np.all(out >= 0)
  err = np.abs(out - ref) / np.maximum(1.0, np.abs(ref))
  assert err.max() < 3e-6, (err.max(), e1[err.argmax()], e2[err.argmax()])
  assert np.all(np.asarray(jax.jit(ev.dirichlet_kl)(e1, e1)) == 0.0)
  # broadcasting of a prior over a batch
  prior = np.ones(k, np.float32)
  assert jax.eval_shape(ev.dirichlet_kl, e1, prior).shape == (300,)


def test_categorical_entropy_and_gradients():
  rng = np.random.default_rng(5)
  p = rng.dirichlet(np.ones(4), size=50).astype(np.float32)
  p[0] = [1.0, 0.0, 0.0, 0.0]
  p[1] = [0.5, 0.5, 0.0, 0.0]
  out = np.asarray(jax.jit(ev.categorical_entropy)(p))
  np.testing.assert_allclose(out, stats.entropy(f64(p), axis=-1), rtol=1e-5, atol=1e-6)
  assert out[0] == 0.0
  assert abs(float(ev.categorical_entropy(p.T, axis=0)[1]) - math.log(2)) < 1e-6
  g = jax.jit(jax.grad(lambda q: ev.categorical_entropy(q).sum()))(p)
  assert_all_finite(g)
  np.testing.assert_allclose(g[2], -(np.log(f64(p[2])) + 1.0), rtol=1e-5, atol=1e-5)


def test_evidence_from_logits():
  x = np.array([-100.0, -5.0, 0.0, 3.0, 80.0], np.float32)
  out = np.asarray(ev.evidence_from_logits(x))
  np.testing.assert_allclose(out, np.logaddexp(0.0, f64(x)) + 1.0, rtol=1e-6)
  assert np.all(out >= 1.0)


# --------------------------------------------------------------------------- #
# von Mises-Fisher
# --------------------------------------------------------------------------- #
def test_vmf_scalar_functions_vs_quadrature_at_extremes():
  ref = np.array([vmf_quad(k) for k in KAPPAS])
  log_c_ref, a_ref = ref[:, 0], ref[:, 1]
  h_ref = -log_c_ref - f64(KAPPAS) * a_ref
  log_c = np.asarray(jax.jit(ev.vmf_log_normalizer)(KAPPAS))
  a3 = np.asarray(jax.jit(ev.vmf_mean_resultant_length)(KAPPAS))
  h = np.asarray(jax.jit(ev.vmf_entropy)(KAPPAS))
  for out in (log_c, a3, h):
    assert np.all(np.isfinite(out))
  # log C is O(κ) large: float32 relative precision; A3 and H absolute
  np.testing.assert_allclose(log_c, log_c_ref, rtol=2e-7, atol=1e-6)
  np.testing.assert_allclose(a3, a_ref, rtol=2e-6, atol=5e-7)
  np.testing.assert_allclose(h, h_ref, rtol=0, atol=1e-6)
  assert float(J.vmf_log_normalizer(0.0)) == np.float32(-LOG_4PI)
  assert float(J.vmf_mean_resultant_length(0.0)) == 0.0
  assert float(J.vmf_entropy(0.0)) == np.float32(LOG_4PI)
  assert abs(float(J.vmf_mean_resultant_length(1e4)) - (1 - 1e-4)) < 1e-7
  assert abs(float(J.vmf_entropy(1e4)) - math.log(2 * math.pi * math.e / 1e4)) < 1e-6


def test_vmf_dense_kappa_sweep_vs_float64_closed_form():
  k = np.float32(np.concatenate([np.geomspace(1e-2, 1e4, 400), np.linspace(0.05, 1.0, 200)]))
  kk = f64(k)
  a_ref = vmf_a64(kk)
  np.testing.assert_allclose(J.vmf_log_normalizer(k), vmf_logc64(kk), rtol=1e-7, atol=8e-7)
  np.testing.assert_allclose(J.vmf_mean_resultant_length(k), a_ref, rtol=0, atol=5e-7)
  np.testing.assert_allclose(J.vmf_entropy(k), -vmf_logc64(kk) - kk * a_ref, rtol=0, atol=8e-7)


def test_vmf_logpdf_and_entropy_vs_scipy():
  rng = np.random.default_rng(6)
  for kappa in [0.05, 1.0, 10.0, 1000.0]:
    mu = random_units(rng, 1)[0]
    x = np.concatenate([random_units(rng, 64), [mu, -mu]])
    dist = stats.vonmises_fisher(mu, kappa)
    ref = dist.logpdf(x)
    out = np.asarray(J.vmf_log_prob(np.float32(x), np.float32(mu), np.float32(kappa)))
    # float32 rounding of the unit vectors costs ~κ·1e-7
    np.testing.assert_allclose(out, ref, rtol=0, atol=2e-6 * (1 + kappa))
    assert abs(float(J.vmf_entropy(np.float32(kappa))) - dist.entropy()) < 1e-6


def test_vmf_kl_vs_monte_carlo_and_properties():
  rng = np.random.default_rng(7)
  n = 20000
  cases = [(2.0, 5.0, 0.7), (10.0, 1.0, 2.0), (0.5, 3.0, 0.0), (50.0, 40.0, 0.2)]
  for k1, k2, ang in cases:
    mu1 = np.array([0.0, 0.0, 1.0])
    mu2 = np.array([math.sin(ang), 0.0, math.cos(ang)])
    x = stats.vonmises_fisher(mu1, k1).rvs(n, random_state=rng)
    llr = stats.vonmises_fisher(mu1, k1).logpdf(x) - stats.vonmises_fisher(mu2, k2).logpdf(x)
    mc, se = llr.mean(), llr.std() / math.sqrt(n)
    out = float(J.vmf_kl(np.float32(mu1), np.float32(k1), np.float32(mu2), np.float32(k2)))
    assert abs(out - mc) < 5 * se + 1e-5, (k1, k2, ang, out, mc, se)
    assert abs(out - vmf_kl64(mu1, k1, mu2, k2)) < 2e-6 * max(1.0, out)
  # random batch vs float64 closed form, KL(p||p) = 0, KL >= 0, KL(p || uniform)
  m = 200
  mu1, mu2 = np.float32(random_units(rng, m)), np.float32(random_units(rng, m))
  k1, k2 = log_uniform(rng, 1e-2, 1e4, m), log_uniform(rng, 1e-2, 1e4, m)
  out = np.asarray(jax.jit(ev.vmf_kl)(mu1, k1, mu2, k2))
  ref = vmf_kl64(f64(mu1), f64(k1), f64(mu2), f64(k2))
  assert np.all(out >= 0)
  err = np.abs(out - ref) / (3e-6 * np.abs(ref) + 2e-6 * (1 + f64(k2)))
  assert err.max() < 1.0, (err.max(), k1[err.argmax()], k2[err.argmax()])
  kk = np.broadcast_to(KAPPAS, (3, KAPPAS.size)).ravel()
  mus = np.float32(random_units(rng, kk.size))
  assert np.all(np.asarray(J.vmf_kl(mus, kk, mus, kk)) == 0.0)
  to_uniform = np.asarray(J.vmf_kl(mus, kk, mus[::-1], np.zeros_like(kk)))
  np.testing.assert_allclose(to_uniform, LOG_4PI - np.asarray(J.vmf_entropy(kk)), atol=2e-6)


# --------------------------------------------------------------------------- #
# Sampling
# --------------------------------------------------------------------------- #
def test_vmf_sample_mean_unit_and_large_kappa():
  n = 40000
  key = jax.random.PRNGKey(0)
  kappas = np.float32([0.0, 1.0, 10.0, 1000.0, 1e4])
  mus = np.float32(unit([[0.3, -0.5, 0.8], [0, 0, -1], [1, 0, 0], [-0.2, 0.9, 0.1], [0, 0, 1]]))
  x = np.asarray(SAMPLE(key, mus, kappas, shape=(n,)))
  assert x.shape == (n, 5, 3)
  assert np.all(np.isfinite(x))
  np.testing.assert_allclose(np.linalg.norm(x, axis=-1), 1.0, atol=1e-6)
  a3 = f64(J.vmf_mean_resultant_length(kappas))
  for i in range(5):
    expected = a3[i] * f64(mus[i])
    tol = 5 * math.sqrt(max(1 - a3[i]**2, 1e-12) / n) + 1e-6
    assert np.abs(x[:, i].mean(0) - expected).max() < tol, (kappas[i], x[:, i].mean(0), expected)
  # at κ = 1e4, 1 - w must still be resolved: E[1 - w] = 1 - A3 ≈ 1e-4
  one_minus_w = 0.5 * np.sum((f64(x[:, 4]) - f64(mus[4]))**2, -1)
  assert abs(one_minus_w.mean() - (1 - a3[4])) < 5 * (1 - a3[4]) / math.sqrt(n)


def test_vmf_sample_ks_cosine_and_azimuth():
  kappa = 2.5
  mu = unit([1.0, 2.0, -2.0])
  x = f64(SAMPLE(jax.random.PRNGKey(1), np.float32(mu), np.float32(kappa), shape=(4000,)))
  w = np.clip(x @ mu, -1, 1)
  cdf = lambda t: np.expm1(kappa * (np.asarray(t) + 1)) / np.expm1(2 * kappa)  # noqa: E731
  assert stats.kstest(w, cdf).pvalue > 1e-3
  assert stats.kstest(w, lambda t: (np.asarray(t) + 1) / 2).pvalue < 1e-6  # test has power
  # azimuth about mu is uniform (in an independent frame)
  e1 = unit(np.cross(mu, [0.0, 0.0, 1.0]))
  e2 = np.cross(mu, e1)
  phi = (np.arctan2(x @ e2, x @ e1) + math.pi) / (2 * math.pi)
  assert stats.kstest(phi, "uniform").pvalue > 1e-3
  # κ = 0: uniform on the sphere, so w is uniform on [-1, 1]
  x0 = f64(SAMPLE(jax.random.PRNGKey(2), np.float32(mu), np.float32(0.0), shape=(4000,)))
  assert stats.kstest(x0 @ mu, lambda t: (np.asarray(t) + 1) / 2).pvalue > 1e-3


def test_vmf_sample_determinism_shapes_vmap_jit():
  key = jax.random.PRNGKey(3)
  mu = np.float32(random_units(np.random.default_rng(8), 4))
  kappa = np.float32([0.0, 1.0, 10.0, 100.0])
  sample = SAMPLE
  a = sample(key, mu, kappa, shape=(7,))
  b = sample(key, mu, kappa, shape=(7,))
  c = sample(jax.random.PRNGKey(4), mu, kappa, shape=(7,))
  assert a.shape == (7, 4, 3)
  np.testing.assert_array_equal(a, b)
  assert not np.allclose(a, c)
  eager = ev.vmf_sample(key, mu, kappa, shape=(7,))
  np.testing.assert_allclose(eager, a, atol=1e-6)
  # broadcasting: one mu, several kappas; several mus, one kappa; no sample shape
  shape_of = lambda m, k, shape=(): jax.eval_shape(lambda m_, k_: ev.vmf_sample(key, m_, k_, shape), m, k
                                                  ).shape  # noqa: E731
  assert shape_of(mu[0], kappa) == (4, 3)
  assert shape_of(mu, np.float32(5.0), (2, 3)) == (2, 3, 4, 3)
  assert shape_of(mu[0], np.float32(5.0)) == (3,)
  assert shape_of(mu[:, None], np.ones((1, 5), np.float32)) == (4, 5, 3)
  keys = jax.random.split(key, 5)
  one = jax.jit(lambda k: ev.vmf_sample(k, mu[0], np.float32(5.0), shape=(2,)))
  batched = jax.jit(jax.vmap(one))(keys)
  assert batched.shape == (5, 2, 3)
  np.testing.assert_allclose(batched[1], one(keys[1]), atol=1e-6)


# --------------------------------------------------------------------------- #
# project_approach (MS-MEM Eq. 9)
# --------------------------------------------------------------------------- #
def test_project_approach_hand_cases():
  b = np.float32([0.0, 0.0, 1.0])
  s30 = np.float32([math.sin(math.radians(30)), 0.0, math.cos(math.radians(30))])  # 30° from b
  mu, k = J.project_approach(s30, np.float32(8.0), b)
  np.testing.assert_allclose(mu, [1.0, 0.0, 0.0], atol=1e-6)
  assert abs(float(k) - 4.0) < 1e-5
  # orthogonal input is unchanged
  mu, k = J.project_approach(np.float32([0.0, 1.0, 0.0]), np.float32(3.0), b)
  np.testing.assert_allclose(mu, [0.0, 1.0, 0.0], atol=1e-7)
  assert abs(float(k) - 3.0) < 1e-6
  # 150° from b also projects to +x with κ/2
  mu, k = J.project_approach(np.float32([0.5, 0.0, -math.sqrt(3) / 2]), np.float32(8.0), b)
  np.testing.assert_allclose(mu, [1.0, 0.0, 0.0], atol=1e-6)
  assert abs(float(k) - 4.0) < 1e-5


def test_project_approach_random_and_parallel_guard():
  rng = np.random.default_rng(9)
  n = 200
  mh, mb = random_units(rng, n), random_units(rng, n)
  kh = log_uniform(rng, 0.1, 1e3, n)
  mu, k = jax.jit(ev.project_approach)(np.float32(mh), kh, np.float32(mb))
  mu, k = f64(mu), f64(k)
  np.testing.assert_allclose(np.linalg.norm(mu, axis=-1), 1.0, atol=1e-6)
  assert np.abs(np.sum(mu * mb, -1)).max() < 1e-6
  angle = np.arccos(np.clip(np.sum(mh * mb, -1), -1, 1))
  np.testing.assert_allclose(k, f64(kh) * np.sin(angle), rtol=1e-5, atol=1e-5)
  mu_ref, _ = project_ref(mh, kh, mb)
  np.testing.assert_allclose(mu, mu_ref, atol=1e-5)
  # parallel / antiparallel / nearly parallel: finite values, unit μ_a ⟂ μ_b, κ_a ≈ 0
  bs = np.float32(unit([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0.3, -0.4, 0.5], [0, 0, 1]]))
  hats = bs.copy()
  hats[1] = -bs[1]
  hats[4] = unit([1e-8, 0.0, 1.0])
  mu, k = J.project_approach(hats, np.float32(100.0), bs)
  assert_all_finite((mu, k))
  np.testing.assert_allclose(np.linalg.norm(mu, axis=-1), 1.0, atol=1e-6)
  assert np.abs(np.sum(f64(mu) * f64(bs), -1)).max() < 1e-6
  assert np.all(np.asarray(k) < 1e-3)
  # deterministic fallback
  mu2, _ = J.project_approach(hats, np.float32(100.0), bs)
  np.testing.assert_array_equal(mu, mu2)

  def loss(mh_, kh_, mb_):
    m, kk = J.project_approach(mh_, kh_, mb_)
    return jnp.sum(m * jnp.arange(1.0, 4.0)) + jnp.sum(kk)

  grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(hats, np.full(5, 100.0, np.float32), bs)
  assert_all_finite(grads)


# --------------------------------------------------------------------------- #
# Gradients
# --------------------------------------------------------------------------- #
GRAD_BATCH = 144  # = len(extreme_pairs()[0]); every batched gradient uses this size
_GRAD_FNS = {}


def _batched_grad(fn, argnums, *args):
  """jit(vmap(grad(fn))) at rows of args, padded to GRAD_BATCH rows so that each
    gradient program is compiled once for the whole module."""
  key = (fn.__name__, argnums)
  if key not in _GRAD_FNS:
    _GRAD_FNS[key] = jax.jit(jax.vmap(jax.grad(fn, argnums=argnums)))
  args = [np.float32(a) for a in args]
  n = args[0].shape[0]
  assert n <= GRAD_BATCH
  padded = [np.concatenate([a, np.repeat(a[-1:], GRAD_BATCH - n, axis=0)]) for a in args]
  out = _GRAD_FNS[key](*padded)
  return jax.tree_util.tree_map(lambda g: np.asarray(g)[:n], out)


def test_gradients_finite_at_extremes():
  a, b = extreme_pairs()
  g_be = _batched_grad(ev.beta_entropy, (0, 1), a, b)
  g_bk = _batched_grad(ev.beta_kl, (0, 1, 2, 3), a, b, b, a)
  g_bk_self = _batched_grad(ev.beta_kl, (0, 1, 2, 3), a, b, a, b)
  eta = np.stack([a, b, np.roll(a, 3)], -1)
  g_de = _batched_grad(ev.dirichlet_entropy, 0, eta)
  g_dk = _batched_grad(ev.dirichlet_kl, (0, 1), eta, eta[::-1])
  g_dk_self = _batched_grad(ev.dirichlet_kl, (0, 1), eta, eta)
  assert_all_finite((g_be, g_bk, g_bk_self, g_de, g_dk, g_dk_self))
  kap = np.tile(KAPPAS, GRAD_BATCH // KAPPAS.size + 1)[:GRAD_BATCH]
  mu = np.float32(random_units(np.random.default_rng(11), kap.size))
  for fn in [ev.vmf_log_normalizer, ev.vmf_mean_resultant_length, ev.vmf_entropy]:
    assert_all_finite(_batched_grad(fn, 0, kap))
  g_kl = _batched_grad(ev.vmf_kl, (0, 1, 2, 3), mu, kap, mu[::-1], kap[::-1])
  g_kl_self = _batched_grad(ev.vmf_kl, (0, 1, 2, 3), mu, kap, mu, kap)
  g_lp = _batched_grad(ev.vmf_log_prob, (0, 1, 2), mu, mu[::-1], kap)
  g_lp_self = _batched_grad(ev.vmf_log_prob, (0, 1, 2), mu, mu, kap)
  assert_all_finite((g_kl, g_kl_self, g_lp, g_lp_self))
  # exact small-κ slopes
  assert float(_batched_grad(ev.vmf_mean_resultant_length, 0, [0.0])[0]) == pytest.approx(1 / 3, rel=1e-6)
  assert float(_batched_grad(ev.vmf_log_normalizer, 0, [0.0])[0]) == 0.0


def test_gradients_match_finite_differences_beta_dirichlet():
  tol = dict(rtol=2e-4, atol=1e-6)
  pts = np.array([(0.7, 3.0), (5.0, 2.0), (50.0, 400.0), (2e3, 1e3), (0.02, 0.3)])
  g = np.stack(_batched_grad(ev.beta_entropy, (0, 1), pts[:, 0], pts[:, 1]), -1)
  fd = np.stack([central_diff(lambda p: float(beta_entropy_ref(p[0], p[1])), p) for p in pts])
  np.testing.assert_allclose(g, fd, **tol)
  pts = np.array([(0.7, 3.0, 2.0, 1.5), (5.0, 2.0, 6.0, 2.5), (50.0, 40.0, 30.0, 80.0), (1e3, 10.0, 1.1e3, 9.0)])
  g = np.stack(_batched_grad(ev.beta_kl, (0, 1, 2, 3), *pts.T), -1)
  fd = np.stack([central_diff(lambda q: float(beta_kl_ref(*q)), p) for p in pts])
  np.testing.assert_allclose(g, fd, **tol)
  e1, e2 = np.array([[0.8, 2.0, 5.0], [40.0, 3.0, 200.0]]), np.array([[3.0, 1.2, 7.0], [38.0, 3.5, 190.0]])
  g = _batched_grad(ev.dirichlet_entropy, 0, e1)
  fd = np.stack([central_diff(lambda e: stats.dirichlet.entropy(e), e) for e in e1])
  np.testing.assert_allclose(g, fd, **tol)
  g1, g2 = _batched_grad(ev.dirichlet_kl, (0, 1), e1, e2)
  fd1 = np.stack([central_diff(lambda e: float(dirichlet_kl_ref(e, y)), x) for x, y in zip(e1, e2)])
  fd2 = np.stack([central_diff(lambda e: float(dirichlet_kl_ref(x, e)), y) for x, y in zip(e1, e2)])
  np.testing.assert_allclose(g1, fd1, **tol)
  np.testing.assert_allclose(g2, fd2, **tol)


def test_gradients_match_finite_differences_vmf_and_projection():
  # vMF scalar functions across both sides of every series switch
  ks = np.array([0.05, 0.3, 0.45, 0.55, 0.7, 2.0, 20.0, 300.0])
  refs = [
      (ev.vmf_log_normalizer, vmf_logc64),
      (ev.vmf_mean_resultant_length, vmf_a64),
      (ev.vmf_entropy, lambda k: -vmf_logc64(k) - k * vmf_a64(k)),
  ]
  for fn, ref in refs:
    g = _batched_grad(fn, 0, ks)
    fd = np.array([central_diff(lambda k: float(ref(k[0])), [k0])[0] for k0 in ks])
    np.testing.assert_allclose(g, fd, rtol=2e-4, atol=2e-6)
  mu1, mu2 = unit([0.2, 0.1, 0.9]), unit([-0.3, 0.5, 0.7])
  kk = np.array([(0.3, 2.0), (5.0, 1.0), (40.0, 60.0)])
  m1, m2 = np.tile(mu1, (3, 1)), np.tile(mu2, (3, 1))
  _, gk1, gm2, gk2 = _batched_grad(ev.vmf_kl, (0, 1, 2, 3), m1, kk[:, 0], m2, kk[:, 1])
  for i, (k1, k2) in enumerate(kk):
    fd = central_diff(lambda k: float(vmf_kl64(mu1, k[0], mu2, k[1])), [k1, k2])
    np.testing.assert_allclose([gk1[i], gk2[i]], fd, rtol=2e-4, atol=2e-6)
    fdm = central_diff(lambda m: float(vmf_kl64(mu1, k1, m, k2)), mu2)
    # compare in the tangent space of the sphere at mu2 (the radial part is convention)
    tang = lambda v: v - np.dot(v, mu2) * mu2  # noqa: E731
    np.testing.assert_allclose(tang(f64(gm2[i])), tang(fdm), rtol=2e-4, atol=2e-5)
  # log prob gradient w.r.t. kappa
  x = unit([0.5, -0.1, 0.8])
  g = _batched_grad(ev.vmf_log_prob, 2, np.tile(x, (3, 1)), m1, kk[:, 0])
  fd = [central_diff(lambda k: float(vmf_logc64(k[0]) + k[0] * x @ mu1), [k0])[0] for k0 in kk[:, 0]]
  np.testing.assert_allclose(g, fd, rtol=2e-4, atol=2e-6)
  # project_approach: gradient of a scalar function of both outputs
  weights = np.array([1.0, -2.0, 0.5])
  z0 = np.concatenate([unit([0.3, -0.2, 0.8]), [7.0], unit([0.1, 0.6, 0.4])])

  def scal(z):
    m, k = J.project_approach(z[:3], z[3], z[4:])
    return jnp.dot(m, weights) + k

  def scal_ref(z):
    m, k = project_ref(z[:3], z[3], z[4:])
    return float(m @ weights + k)

  g = jax.jit(jax.grad(scal))(np.float32(z0))
  np.testing.assert_allclose(g, central_diff(scal_ref, z0), rtol=2e-4, atol=1e-5)


# --------------------------------------------------------------------------- #
# jit / vmap consistency
# --------------------------------------------------------------------------- #
def test_jit_and_vmap_agree_with_eager():
  rng = np.random.default_rng(12)
  n = 16
  a, b, c, d = (log_uniform(rng, 1e-3, 1e5, n) for _ in range(4))
  eta1, eta2 = log_uniform(rng, 1e-3, 1e5, (n, 4)), log_uniform(rng, 1e-3, 1e5, (n, 4))
  mu1, mu2 = np.float32(random_units(rng, n)), np.float32(random_units(rng, n))
  k1, k2 = log_uniform(rng, 1e-3, 1e4, n), log_uniform(rng, 1e-3, 1e4, n)
  cases = [
      (ev.beta_mean, (a, b)),
      (ev.beta_variance, (a, b)),
      (ev.beta_uncertainty, (a, b)),
      (ev.beta_entropy, (a, b)),
      (ev.beta_kl, (a, b, c, d)),
      (ev.dirichlet_mean, (eta1,)),
      (ev.dirichlet_uncertainty, (eta1,)),
      (ev.dirichlet_entropy, (eta1,)),
      (ev.dirichlet_kl, (eta1, eta2)),
      (ev.categorical_entropy, (eta1 / eta1.sum(-1, keepdims=True),)),
      (ev.evidence_from_logits, (np.log(a),)),
      (ev.vmf_log_normalizer, (k1,)),
      (ev.vmf_mean_resultant_length, (k1,)),
      (ev.vmf_entropy, (k1,)),
      (ev.vmf_log_prob, (mu1, mu2, k1)),
      (ev.vmf_kl, (mu1, k1, mu2, k2)),
      (ev.project_approach, (mu1, k1, mu2)),
  ]
  for fn, args in cases:
    eager = fn(*args)
    jitted = jax.jit(fn)(*args)
    vmapped = jax.jit(jax.vmap(fn))(*args)
    for e, j, v in zip(jax.tree_util.tree_leaves(eager), jax.tree_util.tree_leaves(jitted),
                       jax.tree_util.tree_leaves(vmapped)):
      np.testing.assert_allclose(j, e, rtol=1e-6, atol=1e-6, err_msg=fn.__name__)
      np.testing.assert_allclose(v, e, rtol=1e-6, atol=1e-6, err_msg=fn.__name__)
