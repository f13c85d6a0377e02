"""FE-vMF heads and the Eq. 18 loss (`msmem_jax.models.fevmf`): the heads' constraints, the Bayesian vMF loss against a
Monte Carlo expectation under scipy's von Mises–Fisher, the loss's gradient against central differences, and a few
AdamW steps on one labelled cloud lowering the loss."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx
from scipy.stats import vonmises_fisher

from msmem_jax import evidential as E
from msmem_jax.models import fevmf as F

CFG = F.FEVMFConfig()


def _unit(v):
  return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_heads_respect_their_constraints():
  raw = jnp.asarray(np.random.default_rng(0).normal(size=(500, 12)) * 5, jnp.float32)
  d = F.heads(raw, CFG)
  for mu in (d.mu_b, d.mu_ahat, d.mu_a):
    np.testing.assert_allclose(np.linalg.norm(np.asarray(mu), axis=-1), 1.0, atol=1e-5)
  np.testing.assert_allclose(np.sum(np.asarray(d.mu_a) * np.asarray(d.mu_b), -1), 0.0, atol=1e-4)  # Eq. 9 (float32)
  kb, ka = np.asarray(d.kappa_b), np.asarray(d.kappa_ahat)
  assert np.all((kb >= CFG.kappa_min) & (kb <= CFG.kappa_max)) and np.all((ka >= CFG.kappa_min) & (ka <= CFG.kappa_max))
  assert np.all(np.asarray(d.kappa_a) <= ka + 1e-5)  # the projection only lowers the concentration
  assert np.all(np.asarray(d.alpha) > 1) and np.all(np.asarray(d.beta) > 1)
  w = np.asarray(d.width)
  assert np.all((w > 0) & (w < CFG.max_width))
  np.testing.assert_allclose(np.asarray(d.affordance), np.asarray(d.alpha / (d.alpha + d.beta)))


@pytest.mark.parametrize("kappa, cos", [(2.0, 0.9), (15.0, 0.5), (40.0, -0.3)])
def test_bayesian_loss_is_the_expected_likelihood_under_the_posterior(kappa, cos):
  """E_{μ' ~ vMF(μ, κ)}[−log vMF(x | μ', κ_lik)] by Monte Carlo with scipy, against L_BL without its entropy term;
  and the entropy term is scipy's vMF entropy."""
  mu = np.array([0.0, 0.0, 1.0])
  x = np.array([np.sqrt(1 - cos ** 2), 0.0, cos])
  samples = vonmises_fisher(mu, kappa).rvs(40000, random_state=np.random.default_rng(1))
  kl = CFG.kappa_lik
  nll = np.array([-vonmises_fisher(m, kl).logpdf(x) for m in samples[:4000]])
  # the log-pdf is linear in μ'·x, so the mean over all samples follows from the mean cosine
  nll_all = -(np.log(kl / (4 * np.pi * np.sinh(kl))) + kl * samples @ x)
  np.testing.assert_allclose(nll.mean(), nll_all[:4000].mean(), rtol=1e-6)  # scipy agrees with the closed form
  got = float(F.bayesian_vmf_loss(jnp.asarray(x, jnp.float32), jnp.asarray(mu, jnp.float32), jnp.float32(kappa), kl,
                                  0.0))
  se = nll_all.std() / np.sqrt(len(nll_all))
  assert abs(got - nll_all.mean()) < 4 * se + 1e-3, (got, nll_all.mean(), se)
  h = float(E.vmf_entropy(jnp.float32(kappa)))
  assert h == pytest.approx(vonmises_fisher(mu, kappa).entropy(), rel=1e-4)
  with_h = float(F.bayesian_vmf_loss(jnp.asarray(x, jnp.float32), jnp.asarray(mu, jnp.float32), jnp.float32(kappa),
                                     kl, 0.01))
  assert with_h == pytest.approx(got - 0.01 * h, rel=1e-5, abs=1e-5)


def _labels(n, seed):
  rng = np.random.default_rng(seed)
  b = _unit(rng.normal(size=(n, 3)))
  a = _unit(np.cross(b, rng.normal(size=(n, 3))))  # ⟂ b
  q = (rng.random(n) < 0.4).astype(np.float32)
  w = rng.uniform(0.02, 0.08, n).astype(np.float32)
  valid = rng.random(n) < 0.9
  return (jnp.asarray(q), jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32), jnp.asarray(w),
          jnp.asarray(valid))


def test_loss_gradient_matches_central_differences():
  n = 6
  raw = np.random.default_rng(2).normal(size=(n, 12)).astype(np.float32)
  labels = _labels(n, 3)

  def loss(r):
    return F.fevmf_loss(F.heads(r, CFG), *labels, 500, CFG)[0]

  g = np.asarray(jax.grad(loss)(jnp.asarray(raw)))
  rng = np.random.default_rng(4)
  for _ in range(12):
    i, j = int(rng.integers(n)), int(rng.integers(12))
    h = 1e-2
    up, dn = raw.copy(), raw.copy()
    up[i, j] += h
    dn[i, j] -= h
    fd = (float(loss(jnp.asarray(up))) - float(loss(jnp.asarray(dn)))) / (2 * h)
    assert g[i, j] == pytest.approx(fd, rel=3e-2, abs=2e-3), (i, j)
  parts = F.fevmf_loss(F.heads(jnp.asarray(raw), CFG), *labels, 500, CFG)[1]
  assert set(parts) == {"approach", "baseline", "width", "edl"}


def test_a_few_adamw_steps_lower_the_loss_on_one_cloud():
  rng = np.random.default_rng(5)
  n, side = 96, 16
  cells = rng.choice(side ** 3, n, replace=False)
  g = jnp.asarray(np.stack(np.unravel_index(cells, (side,) * 3), -1)[None], jnp.int32)
  f = jnp.asarray(rng.normal(size=(1, n, CFG.backbone.in_features)), jnp.float32)
  q, a, b, w, valid = (x[None] for x in _labels(n, 6))
  model = F.FEVMF(CFG, rngs=nnx.Rngs(0))
  graph, params = nnx.split(model)
  opt = optax.adamw(3e-3)
  state = opt.init(params)

  @jax.jit
  def step(params, state, i):
    def loss(p):
      return F.fevmf_loss(nnx.merge(graph, p)(g, f, valid), q, a, b, w, valid, i, CFG)[0]

    value, grads = jax.value_and_grad(loss)(params)
    updates, state = opt.update(grads, state, params)
    return optax.apply_updates(params, updates), state, value

  values = []
  for i in range(40):
    params, state, v = step(params, state, i)
    values.append(float(v))
  assert np.all(np.isfinite(values)) and np.mean(values[-5:]) < 0.8 * np.mean(values[:5]), values
