"""Tests for msmem_jax.models.losses against independent float64 references.

References: the expected cross-entropy against ``scipy.integrate.quad`` of −log p under ``scipy.stats.beta`` and a
Monte Carlo estimate with numpy Dirichlet samples (tolerance from its standard error); the KL against
``scipy.stats`` entropies (KL(q ‖ uniform) = −H(q) − log Γ(K)), quadrature, and Monte Carlo of
``scipy.stats.dirichlet.logpdf``; the gradients of every loss (jax.grad, float32, all from one compiled program)
against central finite differences in float64 of numpy / scipy references, and in float64 (``jax.enable_x64``)
against central differences of the loss itself. Value tests call jitted twins (callers jit); the validation tests
call the eager functions.
"""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, special, stats

from msmem_jax import models
from msmem_jax.models import losses as L

RNG_SEED = 20240615
# jitted twins (callers jit): traced arguments, so the value checks are skipped; the validation tests call the
# eager functions
J = SimpleNamespace(**{name: jax.jit(getattr(L, name)) for name in L.__all__})


# --------------------------------------------------------------------------- #
# independent references (numpy / scipy, float64)
# --------------------------------------------------------------------------- #
def quad_beta_expect(a, b, g):
  """∫ g(p) Beta(p; a, b) dp by adaptive quadrature (the mass left out is < 1e-13)."""
  dist = stats.beta(a, b)
  lo, hi = dist.ppf(1e-14), dist.isf(1e-14)
  val, err = integrate.quad(lambda p: g(p, dist) * dist.pdf(p), lo, hi, points=[dist.mean()], limit=400, epsabs=1e-13,
                            epsrel=1e-12)
  assert err < 1e-9
  return val


def quad_beta_ce(a, b, y):
  """E_{p∼Beta(a, b)}[−y log p − (1 − y) log(1 − p)]."""
  return quad_beta_expect(a, b, lambda p, _: -(y * np.log(p) + (1.0 - y) * np.log1p(-p)))


def quad_beta_kl_uniform(a, b):
  """KL(Beta(a, b) ‖ Beta(1, 1)) = E[log f(p)], f the Beta density."""
  return quad_beta_expect(a, b, lambda p, dist: dist.logpdf(p))


def scipy_kl_uniform(alpha_tilde):
  """KL(Dir(α̃) ‖ Dir(1)) = −H(Dir(α̃)) − log Γ(K), with scipy's entropy."""
  alpha_tilde = np.asarray(alpha_tilde, np.float64)
  return -stats.dirichlet.entropy(alpha_tilde) - special.gammaln(alpha_tilde.size)


def ref_cells(alpha, y, k):
  """Per-cell CE + k·KL, float64: the digamma form of E[−Σ y log p] (checked against quad / MC below) and the KL
  from scipy's entropy."""
  alpha, y = np.asarray(alpha, np.float64), np.asarray(y, np.float64)
  s = alpha.sum(-1, keepdims=True)
  ce = np.sum(y * (special.digamma(s) - special.digamma(alpha)), -1)
  if k == 0:
    return ce
  at = (y + (1 - y) * alpha).reshape(-1, alpha.shape[-1])
  return ce + k * np.array([scipy_kl_uniform(a) for a in at]).reshape(alpha.shape[:-1])


def ref_mean(alpha, y, k, mask=None):
  cells = ref_cells(alpha, y, k)
  return cells[mask].mean() if mask is not None else cells.mean()


def two_class(y):
  return np.stack([y, 1.0 - y], -1)


def mc(samples):
  return samples.mean(), samples.std(ddof=1) / np.sqrt(samples.size)


def fd_grad(f, x, h=1e-6):
  """Central finite differences of a scalar numpy function, float64."""
  x = np.asarray(x, np.float64)
  g = np.zeros_like(x)
  for i in np.ndindex(x.shape):
    e = np.zeros_like(x)
    e[i] = h
    g[i] = (f(x + e) - f(x - e)) / (2 * h)
  return g


def _scene(seed):
  """A small σ_o scene: a 3 x 4 x 2 voxel grid (Beta) under a 3 x 4 semantic grid of 5 classes."""
  rng = np.random.default_rng(seed)
  occ = rng.uniform(1.0, 9.0, (3, 4, 2, 2)).astype(np.float32)
  sem = rng.uniform(1.0, 9.0, (3, 4, 5)).astype(np.float32)
  occ_t = rng.uniform(size=(3, 4, 2)) < 0.4
  sem_t = rng.integers(0, 5, (3, 4))
  occ_mask = rng.uniform(size=(3, 4, 2)) < 0.7
  sem_mask = rng.uniform(size=(3, 4)) < 0.5
  sem_mask[0, 0], sem_mask[0, 1] = True, False
  return occ, sem, occ_t, sem_t, occ_mask, sem_mask


# --------------------------------------------------------------------------- #
# expected cross-entropy
# --------------------------------------------------------------------------- #
BETA_CASES = [(1.0, 1.0), (1.001, 1.001), (1.001, 40.0), (3.5, 0.7), (50.0, 50.0), (200.0, 30.0), (1e3, 1e3)]
BETA_YS = (0.0, 1.0, 0.3)


def _beta_grid():
  a = np.array([c[0] for c in BETA_CASES for _ in BETA_YS], np.float32)
  b = np.array([c[1] for c in BETA_CASES for _ in BETA_YS], np.float32)
  y = np.array([yy for _ in BETA_CASES for yy in BETA_YS], np.float32)
  return a, b, y


def test_beta_expected_ce_matches_quadrature():
  a, b, y = _beta_grid()
  got = np.asarray(J.beta_expected_ce(a, b, y), np.float64)
  want = np.array([quad_beta_ce(float(aa), float(bb), float(yy)) for aa, bb, yy in zip(a, b, y)])
  np.testing.assert_allclose(got, want, rtol=2e-6, atol=2e-6)
  # hand case: Beta(1, 1), y = 1 → ψ(2) − ψ(1) = 1
  assert got[1] == pytest.approx(1.0, abs=1e-6)


DIRICHLET_CASES = [[1.0, 1.0, 1.0], [1.001, 1.001, 1.001], [1.001, 20.0, 1.001], [1.05, 3.0, 0.8], [2.0, 5.0, 9.0],
                   [100.0, 300.0, 50.0]]
TARGETS3 = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.2, 0.5, 0.3]], np.float64)


def _dirichlet_grid():
  alpha = np.array([a for a in DIRICHLET_CASES for _ in TARGETS3], np.float32)
  y = np.array([t for _ in DIRICHLET_CASES for t in TARGETS3], np.float32)
  return alpha, y


def test_dirichlet_expected_ce_matches_monte_carlo():
  rng = np.random.default_rng(RNG_SEED)
  alpha, y = _dirichlet_grid()
  got = np.asarray(J.dirichlet_expected_ce(alpha, y), np.float64).reshape(len(DIRICHLET_CASES), len(TARGETS3))
  ses = []
  for i, a in enumerate(DIRICHLET_CASES):
    neg_log = -np.log(rng.dirichlet(a, 200_000))  # (n, 3)
    for j, t in enumerate(TARGETS3):
      mean, se = mc(neg_log @ t)
      assert abs(got[i, j] - mean) < 5 * se + 1e-5, (a, t, got[i, j], mean, se)
      ses.append(se)
  assert 5 * max(ses) < 2e-2  # the comparison has teeth: values are O(0.01 .. 5)


def test_dirichlet_expected_ce_hand_cases_and_class_ids():
  # Dir(1, ..., 1), any one-hot target: ψ(K) − ψ(1) = 1 + 1/2 + ... + 1/(K − 1)
  for k, want in ((2, 1.0), (3, 1.5), (4, 11.0 / 6.0)):
    np.testing.assert_allclose(J.dirichlet_expected_ce(np.ones((k, k)), np.arange(k)), want, atol=2e-6)
  alpha = np.array([[2.0, 5.0, 9.0], [1.5, 1.0, 30.0]], np.float32)
  ids = np.array([2, 0])
  np.testing.assert_array_equal(J.dirichlet_expected_ce(alpha, ids), J.dirichlet_expected_ce(alpha, np.eye(3)[ids]))


def test_beta_is_the_two_class_dirichlet():
  a, b, y = _beta_grid()
  ab, y2 = np.stack([a, b], -1), two_class(y)
  np.testing.assert_allclose(J.beta_expected_ce(a, b, y), J.dirichlet_expected_ce(ab, y2), rtol=1e-6)


# --------------------------------------------------------------------------- #
# KL to the uniform Dirichlet
# --------------------------------------------------------------------------- #
def test_kl_to_uniform_matches_scipy_and_monte_carlo():
  rng = np.random.default_rng(RNG_SEED + 1)
  alpha, y = _dirichlet_grid()
  got = np.asarray(J.kl_to_uniform(alpha, y), np.float64)
  a64, y64 = alpha.astype(np.float64), y.astype(np.float64)
  alpha_tilde = y64 + (1 - y64) * a64
  np.testing.assert_allclose(got, [scipy_kl_uniform(at) for at in alpha_tilde], rtol=1e-5, atol=1e-6)
  # Monte Carlo: E_{x∼Dir(α̃)}[log p(x; α̃) − log p(x; 1)] with scipy's log density
  for i in (3, 7, 15, 19, 23):  # soft targets and a few one-hot ones
    x = rng.dirichlet(alpha_tilde[i], 100_000)
    ratio = stats.dirichlet.logpdf((x / x.sum(1, keepdims=True)).T, alpha_tilde[i]) - special.gammaln(3)
    mean, se = mc(ratio)
    assert abs(got[i] - mean) < 5 * se + 1e-6, (alpha_tilde[i], got[i], mean, se)


def test_beta_kl_to_uniform_matches_quadrature():
  a, b, y = _beta_grid()
  got = np.asarray(J.beta_kl_to_uniform(a, b, y), np.float64)
  a64, b64, y64 = (v.astype(np.float64) for v in (a, b, y))
  at, bt = y64 + (1 - y64) * a64, (1 - y64) + y64 * b64
  want = np.array([quad_beta_kl_uniform(p, q) for p, q in zip(at, bt)])
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(want, [-stats.beta(p, q).entropy() for p, q in zip(at, bt)], rtol=1e-8, atol=1e-9)


def test_kl_to_uniform_hand_cases():
  # α̃ = 1 ⇒ 0: the true class's evidence is removed, whatever it is; and the KL does not depend on it
  e = np.geomspace(1.0, 1e4, 24).astype(np.float32)
  ids = np.arange(12).reshape(3, 4) % 5
  rows, cols = np.indices((3, 4))
  alpha = np.ones((3, 4, 5), np.float32)
  alpha[rows, cols, ids] = e[:12].reshape(3, 4)
  np.testing.assert_array_equal(J.kl_to_uniform(alpha, ids), 0.0)
  alpha = np.full((3, 4, 5), 2.5, np.float32)
  alpha[rows, cols, ids] = e[:12].reshape(3, 4)
  kls = np.asarray(J.kl_to_uniform(alpha, ids))
  np.testing.assert_allclose(kls, scipy_kl_uniform([1.0, 2.5, 2.5, 2.5, 2.5]), rtol=3e-6)
  e, ones = e.reshape(3, 4, 2), np.ones((3, 4, 2), np.float32)
  np.testing.assert_array_equal(J.beta_kl_to_uniform(e, ones, ones), 0.0)
  np.testing.assert_array_equal(J.beta_kl_to_uniform(ones, e, 0 * ones), 0.0)


# --------------------------------------------------------------------------- #
# gradients
# --------------------------------------------------------------------------- #
def test_gradients_match_finite_differences_of_scipy_references():
  occ, sem, occ_t, sem_t, occ_mask, sem_mask = _scene(RNG_SEED + 2)
  occ[0, 0, 0], occ[2, 3, 1] = [1.0001, 30.0], [60.0, 40.0]  # near the floor and large
  sem[0, 0], sem[1, 1] = [1.0001] * 5, [40.0, 2.0, 60.0, 1.0001, 5.0]
  soft_occ = np.float32(0.8) * occ_t + np.float32(0.1)
  soft_sem = np.random.default_rng(RNG_SEED + 3).dirichlet(np.full(5, 2.0), (3, 4)).astype(np.float32)
  occ_tf = occ_t.astype(np.float32)
  bad = sem.copy()  # non-finite and zero evidence in unselected cells: checks are skipped under jax.grad
  bad[~sem_mask] = np.nan
  bad[2][~sem_mask[2]] = 0.0
  placeholder_t = np.where(sem_mask, sem_t, 5)  # an "unobserved" id beyond the classes
  none = np.zeros_like(sem_mask)
  onehot = np.eye(5)[sem_t]

  # (jax loss of its own input, float64 reference of it, the input)
  cases = dict(
      beta_ce=(lambda e: jnp.sum(L.beta_expected_ce(e[..., 0], e[..., 1], soft_occ)),
               lambda e: ref_cells(e, two_class(soft_occ), 0.0).sum(), occ),
      beta_kl=(lambda e: jnp.sum(L.beta_kl_to_uniform(e[..., 0], e[..., 1], occ_tf)), lambda e:
               (ref_cells(e, two_class(occ_tf), 1.0) - ref_cells(e, two_class(occ_tf), 0.0)).sum(), occ),
      dirichlet_ce=(lambda a: jnp.sum(L.dirichlet_expected_ce(a, soft_sem)),
                    lambda a: ref_cells(a, soft_sem, 0.0).sum(), sem),
      kl=(lambda a: jnp.sum(L.kl_to_uniform(a, sem_t)), lambda a:
          (ref_cells(a, onehot, 1.0) - ref_cells(a, onehot, 0.0)).sum(), sem),
      loss=(lambda a: L.evidential_loss(a, soft_sem, 700, mask=sem_mask),
            lambda a: ref_mean(a, soft_sem, 0.7, sem_mask), sem),
      beta_loss=(lambda e: L.beta_evidential_loss(e[..., 0], e[..., 1], occ_tf, 250, mask=occ_mask),
                 lambda e: ref_mean(e, two_class(occ_tf), 0.25, occ_mask), occ),
      cnabu_occ=(lambda e: L.cnabu_loss(e, sem, occ_t, sem_t, 600, occ_mask, sem_mask, 0.7)[0],
                 lambda e: ref_mean(e, two_class(occ_tf), 0.6, occ_mask) + 0.7 * ref_mean(sem, onehot, 0.6, sem_mask),
                 occ),
      cnabu_sem=(lambda a: L.cnabu_loss(occ, a, occ_t, sem_t, 600, occ_mask, sem_mask, 0.7)[0],
                 lambda a: ref_mean(occ, two_class(occ_tf), 0.6, occ_mask) + 0.7 * ref_mean(a, onehot, 0.6, sem_mask),
                 sem),
      masked_bad=(lambda a: L.evidential_loss(a, placeholder_t, 600, mask=sem_mask), None, bad),
      masked_clean=(lambda a: L.evidential_loss(a, placeholder_t, 600, mask=sem_mask), None, sem),
      none_selected=(lambda a: L.evidential_loss(a, sem_t, 600, mask=none), None, sem),
  )

  # one program for all gradients (each case has its own input, so d(sum)/d(input) is that case's gradient)
  total = lambda xs: sum(f(xs[name]) for name, (f, _, _) in cases.items())
  grads = jax.jit(jax.grad(total))({name: jnp.asarray(c[2]) for name, c in cases.items()})
  for name, (_, ref, x) in cases.items():
    if ref is not None:
      np.testing.assert_allclose(grads[name], fd_grad(ref, x.astype(np.float64)), rtol=2e-4, atol=5e-6, err_msg=name)
  # masked cells: exactly zero gradient, whatever they hold; nothing selected: a zero gradient, never NaN
  for name, mask in (("loss", sem_mask), ("beta_loss", occ_mask), ("cnabu_occ", occ_mask), ("cnabu_sem", sem_mask)):
    g = np.asarray(grads[name])
    assert np.all(g[~mask] == 0) and np.all(np.abs(g[mask]).sum(-1) > 0), name
  np.testing.assert_array_equal(grads["masked_bad"], grads["masked_clean"])
  assert np.all(np.asarray(grads["none_selected"]) == 0)
  # and the value (traced, so unchecked) is that of the clean input
  value = J.evidential_loss(bad, placeholder_t, 600, mask=sem_mask)
  np.testing.assert_allclose(value, ref_mean(sem, onehot, 0.6, sem_mask), rtol=2e-6)


def test_gradients_match_finite_differences_float64():
  # float64: jax.grad of a masked loss with soft targets (the KL's closed-form derivative) against central
  # differences of the loss itself (its float32-stable KL value)
  _, sem, _, _, _, sem_mask = _scene(RNG_SEED + 6)
  sem[1, 1] = [40.0, 2.0, 60.0, 1.0001, 5.0]
  sem64 = sem.astype(np.float64)
  soft = np.random.default_rng(RNG_SEED + 7).dirichlet(np.full(5, 0.7), (3, 4))
  with jax.enable_x64(True):
    f = lambda a: L.evidential_loss(a, soft, 400, mask=sem_mask)
    g = jax.jit(jax.grad(f))(sem64)
    assert g.dtype == jnp.float64
    f = jax.jit(f)
    np.testing.assert_allclose(g, fd_grad(lambda a: float(f(a)), sem64), rtol=1e-6, atol=1e-10)
    # (evidential's series are truncated for float32: its float64 values are good to ~1e-8)
    np.testing.assert_allclose(f(sem64), ref_mean(sem64, soft, 0.4, sem_mask), rtol=1e-7)


# --------------------------------------------------------------------------- #
# annealing, loss assembly, masks
# --------------------------------------------------------------------------- #
def test_annealing_schedule():
  assert float(L.annealing(0)) == 0.0
  assert float(L.annealing(500)) == pytest.approx(0.5)
  assert float(L.annealing(1000)) == 1.0
  assert float(L.annealing(10**6)) == 1.0
  assert float(L.annealing(5, k_max=0.4, ramp_steps=10)) == pytest.approx(0.2)
  assert float(L.annealing(11, k_max=0.4, ramp_steps=10)) == pytest.approx(0.4)
  traced = jax.jit(jax.vmap(L.annealing))(jnp.array([0, 250, 500, 1000, 3000]))
  np.testing.assert_allclose(traced, [0.0, 0.25, 0.5, 1.0, 1.0], rtol=1e-7)
  assert float(jax.jit(L.annealing)(-5)) == 0.0  # traced: checks skipped, clipped at 0


def test_losses_are_masked_means_of_ce_plus_annealed_kl():
  occ, alpha, occ_t, ids, occ_mask, mask = _scene(RNG_SEED + 4)
  ce = np.asarray(J.dirichlet_expected_ce(alpha, ids), np.float64)
  kl = np.asarray(J.kl_to_uniform(alpha, ids), np.float64)
  for step, k in ((0, 0.0), (300, 0.3), (1000, 1.0), (5000, 1.0)):
    np.testing.assert_allclose(J.evidential_loss(alpha, ids, step), ce.mean() + k * kl.mean(), rtol=2e-6)
  masked = J.evidential_loss(alpha, ids, 600, mask=mask)
  np.testing.assert_allclose(masked, (ce + 0.6 * kl)[mask].mean(), rtol=2e-6)
  a, b, y = occ[..., 0], occ[..., 1], occ_t.astype(np.float32)
  beta_cells = np.asarray(J.beta_expected_ce(a, b, y) + 0.3 * J.beta_kl_to_uniform(a, b, y), np.float64)
  np.testing.assert_allclose(J.beta_evidential_loss(a, b, y, 300, mask=occ_mask), beta_cells[occ_mask].mean(),
                             rtol=2e-6)
  # 0/1 numbers are a mask too; a mask broadcasts over leading axes
  np.testing.assert_array_equal(J.evidential_loss(alpha, ids, 600, mask=mask.astype(np.int32)), masked)
  row = np.array([True, False, True, True])
  np.testing.assert_allclose(J.evidential_loss(alpha, ids, 600, mask=row), (ce + 0.6 * kl)[:, row].mean(), rtol=2e-6)
  # unselected cells do not matter, placeholders (an out-of-range "unobserved" id) included
  alpha2, ids2 = alpha.copy(), ids.copy()
  alpha2[~mask] = 1e5
  ids2[~mask] = 5
  np.testing.assert_array_equal(J.evidential_loss(alpha2, ids2, 600, mask=mask), masked)
  # no cell selected: 0, never NaN
  assert float(J.evidential_loss(alpha, ids, 600, mask=np.zeros_like(mask))) == 0.0
  assert float(J.beta_evidential_loss(a, b, y, 600, mask=np.zeros_like(occ_mask))) == 0.0
  total, m = J.cnabu_loss(occ, alpha, occ_t, ids, 600, np.zeros_like(occ_mask), np.zeros_like(mask),
                          semantic_weight=1.0)
  assert float(total) == 0.0 and int(m["occupancy_cells"]) == 0 and int(m["semantic_cells"]) == 0


def test_cnabu_loss_combines_both_heads():
  occ, sem, occ_t, sem_t, occ_mask, sem_mask = _scene(RNG_SEED + 4)
  shelf = occ_mask[0]  # (ny, nz): a mask shared along x
  total, m = J.cnabu_loss(occ, sem, occ_t, sem_t, 200, np.broadcast_to(shelf, occ_t.shape), sem_mask,
                          semantic_weight=0.5)
  occ_loss = J.beta_evidential_loss(occ[..., 0], occ[..., 1], occ_t.astype(np.float32), 200,
                                    mask=np.broadcast_to(shelf, occ_t.shape))
  sem_loss = J.evidential_loss(sem, sem_t, 200, mask=sem_mask)
  np.testing.assert_allclose(m["occupancy_loss"], occ_loss, rtol=1e-6)
  np.testing.assert_allclose(m["semantic_loss"], sem_loss, rtol=1e-6)
  np.testing.assert_allclose(total, occ_loss + 0.5 * sem_loss, rtol=1e-6)
  np.testing.assert_allclose(m["occupancy_loss"], m["occupancy_ce"] + 0.2 * m["occupancy_kl"], rtol=1e-6)
  np.testing.assert_allclose(m["semantic_loss"], m["semantic_ce"] + 0.2 * m["semantic_kl"], rtol=1e-6)
  assert float(m["kl_weight"]) == pytest.approx(0.2) and float(m["loss"]) == float(total)
  assert int(m["occupancy_cells"]) == 3 * shelf.sum() and int(m["semantic_cells"]) == sem_mask.sum()
  # class ids and one-hot targets give the same loss
  np.testing.assert_allclose(J.evidential_loss(sem, np.eye(5)[sem_t], 200, mask=sem_mask), sem_loss, rtol=1e-6)


def test_eager_jit_and_vmap_agree():
  # (concrete, closed-over masks and targets against traced ones: test_targets_are_checked_on_evaluated_cells_only)
  scenes = [_scene(RNG_SEED + 4), _scene(RNG_SEED + 5)]
  occ, sem, occ_t, sem_t, occ_mask, sem_mask = scenes[0]
  # eager (op by op; the CE, the KL-free part, keeps this affordable) against jitted
  a, b, y = occ[..., 0], occ[..., 1], occ_t.astype(np.float32)
  np.testing.assert_allclose(L.beta_expected_ce(a, b, y), J.beta_expected_ce(a, b, y), rtol=1e-6)
  np.testing.assert_allclose(L.dirichlet_expected_ce(sem, sem_t), J.dirichlet_expected_ce(sem, sem_t), rtol=1e-6)
  np.testing.assert_allclose(L.annealing(300), J.annealing(300), rtol=1e-7)
  # vmap over scenes equals scene by scene
  occ, occ_t, occ_mask = (np.stack([s[i] for s in scenes]) for i in (0, 2, 4))
  beta_loss = lambda e, y, m: L.beta_evidential_loss(e[..., 0], e[..., 1], y, 350, mask=m)
  batched = jax.jit(jax.vmap(beta_loss))(occ, occ_t.astype(np.float32), occ_mask)
  per_scene = [J.cnabu_loss(*s[:4], 350, *s[4:], semantic_weight=1.0)[1]["occupancy_loss"] for s in scenes]
  np.testing.assert_allclose(batched, per_scene, rtol=1e-6)
  np.testing.assert_allclose(
      jax.vmap(J.dirichlet_expected_ce)(sem, sem_t), J.dirichlet_expected_ce(sem, sem_t), rtol=1e-6)


# --------------------------------------------------------------------------- #
# validation
# --------------------------------------------------------------------------- #
OCC, SEM, OCC_T, SEM_T, OCC_MASK, SEM_MASK = _scene(RNG_SEED + 4)
A3 = np.array([[2.0, 3.0, 4.0], [1.5, 1.0, 7.0]], np.float32)


def _with(a, idx, value):
  a = np.array(a, copy=True)
  a[idx] = value
  return a


BAD_INPUTS = [
    ("zero alpha", lambda: L.dirichlet_expected_ce(_with(A3, (0, 1), 0.0), [0, 1]), "alpha must be positive"),
    ("negative alpha", lambda: L.kl_to_uniform(_with(A3, (1, 2), -1.0), [0, 1]), "alpha must be positive"),
    ("nan alpha", lambda: L.evidential_loss(_with(A3, (0, 0), np.nan), [0, 1], 0), "alpha must be finite"),
    ("inf beta", lambda: L.beta_expected_ce([1.0, 2.0], [np.inf, 2.0], [0.0, 1.0]), "beta must be finite"),
    ("beta shape", lambda: L.beta_expected_ce([1.0, 2.0], [1.0, 2.0, 3.0], [0.0, 1.0]), "beta must have the shape"),
    ("y shape beta", lambda: L.beta_kl_to_uniform([1.0, 2.0], [1.0, 2.0], [0.0]), "y must have the shape"),
    ("y shape dirichlet", lambda: L.kl_to_uniform(A3, np.zeros((2, 4))), "y must be class ids of shape"),
    ("float ids", lambda: L.dirichlet_expected_ce(A3, [0.0, 1.0]), "integer class ids"),
    ("ids out of range", lambda: L.dirichlet_expected_ce(A3, [0, 3]), r"class ids must lie in \[0, 3\)"),
    ("y above 1", lambda: L.beta_expected_ce([1.0, 2.0], [1.0, 2.0], [0.0, 1.5]), r"y must be probabilities"),
    ("y nan", lambda: L.beta_evidential_loss([1.0, 2.0], [1.0, 2.0], [np.nan, 1.0], 0), "y must be finite"),
    ("y sum", lambda: L.kl_to_uniform(A3, [[0.5, 0.2, 0.2], [0, 0, 1]]), "y must sum to 1"),
    ("mask shape", lambda: L.evidential_loss(A3, [0, 1], 0, mask=np.ones(3, bool)), "mask must be broadcastable"),
    ("mask weights", lambda: L.evidential_loss(A3, [0, 1], 0, mask=[0.5, 1.0]), "mask must be bool or hold only 0"),
    ("negative step", lambda: L.annealing(-1), "step must be"),
    ("nan step", lambda: L.evidential_loss(A3, [0, 1], np.nan), "step must be"),
    ("vector step", lambda: L.annealing(np.arange(3)), "step must be a scalar"),
    ("ramp", lambda: L.annealing(3, ramp_steps=0), "ramp_steps must be"),
    ("k_max", lambda: L.annealing(3, k_max=-1.0), "k_max must be"),
    ("occ channels", lambda: L.cnabu_loss(OCC[..., :1], SEM, OCC_T, SEM_T, 0), "occ_evidence must have shape"),
    ("grid mismatch", lambda: L.cnabu_loss(OCC, SEM[:, :3], OCC_T, SEM_T, 0), "sem_evidence's leading"),
    ("occ target shape", lambda: L.cnabu_loss(OCC, SEM, OCC_T[..., :1], SEM_T, 0), "occ_target must have the shape"),
    ("sem target shape", lambda: L.cnabu_loss(OCC, SEM, OCC_T, SEM_T[:, :2], 0), "sem_target must be class ids"),
    ("occ evidence", lambda: L.cnabu_loss(_with(OCC, (0, 0, 0, 1), 0.0), SEM, OCC_T, SEM_T, 0),
     r"occ_evidence\[\.\.\., 1\] must be positive"),
    ("sem evidence", lambda: L.cnabu_loss(OCC, _with(SEM, (0, 1, 1), np.inf), OCC_T, SEM_T, 0),
     "sem_evidence must be finite"),
    ("occ target", lambda: L.cnabu_loss(OCC, SEM, OCC_T + 2, SEM_T, 0), "occ_target must be probabilities"),
    ("sem ids", lambda: L.cnabu_loss(OCC, SEM, OCC_T, SEM_T + 5, 0), "sem_target class ids"),
    ("sem mask", lambda: L.cnabu_loss(OCC, SEM, OCC_T, SEM_T, 0, sem_mask=np.ones(3, bool)),
     "sem_mask must be broadcastable"),
    ("semantic weight", lambda: L.cnabu_loss(OCC, SEM, OCC_T, SEM_T, 0, semantic_weight=-1.0),
     "semantic_weight must be"),
]


@pytest.mark.parametrize("call, match", [c[1:] for c in BAD_INPUTS], ids=[c[0] for c in BAD_INPUTS])
def test_bad_inputs_raise_value_errors_naming_the_argument(call, match):
  with pytest.raises(ValueError, match=match):
    call()


def test_targets_are_checked_on_evaluated_cells_only_and_traced_inputs_skip_value_checks():
  # an out-of-range "unobserved" id in an unselected cell is fine; targets and mask are closed over, so concrete
  # and checked (the evidence is traced)
  placeholder = np.where(SEM_MASK, SEM_T, 15)
  value = jax.jit(lambda a: L.evidential_loss(a, placeholder, 600, mask=SEM_MASK))(SEM)
  np.testing.assert_allclose(value, J.evidential_loss(SEM, SEM_T, 600, mask=SEM_MASK), rtol=1e-6)
  with pytest.raises(ValueError, match="sem_target class ids"):
    jax.jit(lambda a: L.cnabu_loss(OCC, a, OCC_T, placeholder, 350, OCC_MASK, None))(SEM)
  # traced: no value check (zero evidence gives a non-finite value instead of an error), shapes still checked
  zero_on_target = _with(SEM, (0, 1, SEM_T[0, 1]), 0.0)
  assert not np.isfinite(J.dirichlet_expected_ce(zero_on_target, SEM_T)[0, 1])
  with pytest.raises(ValueError, match="beta must have the shape"):
    J.beta_expected_ce(jnp.ones(2), jnp.ones(3), jnp.ones(2))


def test_exported_from_models():
  for name in L.__all__:
    assert getattr(models, name) is getattr(L, name)
