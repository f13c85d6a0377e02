"""FE-UMGF fusion: hand-computed cases for matching, sign alignment, decay, vMF products, capacity."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax.grasp import FusionConfig, GraspBuffer, decay, fuse


def _grasps(contacts, baselines, widths=0.05, alpha=5.0, beta=2.0, kappa_b=10.0, approach=(0.0, 1.0, 0.0),
            kappa_a=8.0, capacity=None):
  c = np.asarray(contacts, np.float32).reshape(-1, 3)
  n = len(c)
  cap = capacity or n
  b = np.asarray(baselines, np.float32).reshape(-1, 3)
  b = b / np.linalg.norm(b, axis=1, keepdims=True)
  pad = lambda x, fill=0.0: np.concatenate([x, np.full((cap - n,) + x.shape[1:], fill, np.float32)])  # noqa
  full = lambda v: np.broadcast_to(np.asarray(v, np.float32), (n,)).copy()  # noqa
  a = np.broadcast_to(np.asarray(approach, np.float32) / np.linalg.norm(approach), (n, 3))
  return GraspBuffer(jnp.asarray(pad(c)), jnp.asarray(pad(full(widths))), jnp.asarray(pad(b, 1.0)),
                     jnp.asarray(pad(full(kappa_b))), jnp.asarray(pad(a, 1.0)), jnp.asarray(pad(full(kappa_a))),
                     jnp.asarray(pad(full(alpha), 1.0)), jnp.asarray(pad(full(beta), 1.0)),
                     jnp.asarray(np.arange(cap) < n))


FUSE = jax.jit(fuse, static_argnames="config")
X = (1.0, 0.0, 0.0)


def _valid(buf):
  v = np.asarray(buf.valid)
  return {k: np.asarray(getattr(buf, k))[v] for k in ("contact", "width", "mu_b", "kappa_b", "alpha", "beta")}


def test_fusing_same_grasps_twice_raises_confidence_without_duplicates():
  cfg = FusionConfig(gamma=0.9)
  new = _grasps([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.2, 0.2, 0.1]], [X, X, (0, 0, 1), (0, 1, 1)])
  buf = FUSE(GraspBuffer.empty(16), new, cfg)
  once = _valid(buf)
  assert len(once["alpha"]) == 4
  np.testing.assert_allclose(once["alpha"], 5.0)
  buf2 = FUSE(buf, new, cfg)
  twice = _valid(buf2)
  assert len(twice["alpha"]) == 4
  np.testing.assert_allclose(twice["alpha"] - 1, 0.9 * 4 + 4, rtol=1e-6)  # e = γ e + e
  np.testing.assert_allclose(twice["beta"] - 1, 0.9 * 1 + 1, rtol=1e-6)
  u1, u2 = (np.asarray(b.uncertainty)[np.asarray(b.valid)] for b in (buf, buf2))
  assert np.all(u2 < u1.min())  # more total evidence, lower epistemic uncertainty
  np.testing.assert_allclose(np.sort(np.asarray(buf2.belief_mass)[np.asarray(buf2.valid)]),
                             np.full(4, 7.6 / (7.6 + 1.9 + 2)), rtol=1e-6)


def test_opposite_sign_baselines_of_one_grasp_merge():
  c, w = np.array([0.05, 0.2, 0.1]), 0.04
  a = _grasps([c], [X], widths=w, kappa_b=10.0)
  b = _grasps([c + w * np.array(X)], [(-1.0, 0, 0)], widths=w, kappa_b=10.0)  # the other finger's view
  buf = FUSE(FUSE(GraspBuffer.empty(8), a, FusionConfig(gamma=0.5)), b, FusionConfig(gamma=0.5))
  out = _valid(buf)
  assert len(out["alpha"]) == 1
  np.testing.assert_allclose(out["mu_b"][0], X, atol=1e-6)
  np.testing.assert_allclose(out["kappa_b"][0], 0.5 * 10 + 10, rtol=1e-6)  # aligned product: ‖γκb + κb‖
  np.testing.assert_allclose(out["contact"][0], c, atol=1e-6)


def test_old_evidence_decays_by_gamma():
  cfg = FusionConfig(gamma=0.8)
  buf = FUSE(GraspBuffer.empty(4), _grasps([[0, 0, 0]], [X], alpha=11.0, beta=3.0, kappa_b=5.0), cfg)
  empty_new = _grasps([[0, 0, 0]], [X]).replace(valid=jnp.zeros(1, bool))
  after = _valid(FUSE(buf, empty_new, cfg))
  np.testing.assert_allclose(after["alpha"] - 1, 0.8 * 10, rtol=1e-6)
  np.testing.assert_allclose(after["beta"] - 1, 0.8 * 2, rtol=1e-6)
  np.testing.assert_allclose(after["kappa_b"], 0.8 * 5, rtol=1e-6)
  d = decay(buf, FusionConfig(gamma=0.8, decay_kappa=False))
  np.testing.assert_allclose(np.asarray(d.kappa_b)[np.asarray(d.valid)], 5.0)


def test_vmf_product_of_two_directions_hand_computed():
  ang = np.deg2rad(20.0)
  b1, b2 = np.array([1.0, 0, 0]), np.array([np.cos(ang), np.sin(ang), 0])
  cfg = FusionConfig(gamma=1.0)
  buf = FUSE(GraspBuffer.empty(4), _grasps([[0, 0, 0]], [b1], kappa_b=10.0), cfg)
  out = _valid(FUSE(buf, _grasps([[0.002, 0, 0]], [b2], kappa_b=10.0), cfg))
  assert len(out["alpha"]) == 1
  half = np.array([np.cos(ang / 2), np.sin(ang / 2), 0])
  np.testing.assert_allclose(out["mu_b"][0], half, atol=1e-6)
  np.testing.assert_allclose(out["kappa_b"][0], 20 * np.cos(ang / 2), rtol=1e-6)
  np.testing.assert_allclose(out["contact"][0], [0.001, 0, 0], atol=1e-7)  # equal evidence: midpoint
  pseudo = _valid(FUSE(buf, _grasps([[0.002, 0, 0]], [b2], kappa_b=10.0), FusionConfig(gamma=1.0,
                                                                                      direction_rule="pseudo_count")))
  np.testing.assert_allclose(pseudo["kappa_b"][0], 20.0, rtol=1e-6)


def test_close_grasps_with_different_baselines_or_far_away_stay_apart():
  cfg = FusionConfig()
  new = _grasps([[0, 0, 0], [0.003, 0, 0], [0.3, 0, 0]], [X, (0, 1, 0), X])
  out = _valid(FUSE(GraspBuffer.empty(8), new, cfg))
  assert len(out["alpha"]) == 3  # 90° apart, or 30 cm apart with the same baseline: all distinct


def test_redundant_new_grasps_cluster_into_one_entry():
  cfg = FusionConfig()
  new = _grasps([[0, 0, 0], [0.004, 0.0, 0.0], [0.0, 0.004, 0.0]], [X, (1, 0.2, 0), (1, -0.2, 0)],
                alpha=[9.0, 5.0, 5.0], beta=2.0)
  out = _valid(FUSE(GraspBuffer.empty(8), new, cfg))
  assert len(out["alpha"]) == 1
  np.testing.assert_allclose(out["alpha"][0] - 1, 8 + 4 + 4, rtol=1e-6)
  np.testing.assert_allclose(np.linalg.norm(out["mu_b"][0]), 1.0, atol=1e-6)
  assert out["mu_b"][0][0] > 0.99


def test_low_affordance_ignored_and_capacity_keeps_the_strongest():
  cfg = FusionConfig(min_affordance=0.5)
  weak = _grasps([[0, 0, 0]], [X], alpha=2.0, beta=5.0)
  assert not np.any(np.asarray(FUSE(GraspBuffer.empty(4), weak, cfg).valid))
  xs = [[0.05 * i, 0, 0] for i in range(6)]
  many = _grasps(xs, [X] * 6, alpha=[3, 9, 4, 8, 5, 7], beta=1.5)
  buf = FUSE(GraspBuffer.empty(3), many, cfg)
  kept = np.sort(np.asarray(buf.alpha)[np.asarray(buf.valid)])
  np.testing.assert_allclose(kept, [7, 8, 9])


def test_approach_is_projected_orthogonal_to_baseline():
  buf = FUSE(GraspBuffer.empty(4), _grasps([[0, 0, 0]], [X], approach=(0.5, 1.0, 0.0), kappa_a=10.0),
             FusionConfig())
  mu_a, kappa_a = buf.approach()
  v = np.asarray(buf.valid)
  mu_a, kappa_a, mu_b = np.asarray(mu_a)[v][0], np.asarray(kappa_a)[v][0], np.asarray(buf.mu_b)[v][0]
  assert abs(mu_a @ mu_b) < 1e-6
  ahat = np.array([0.5, 1.0, 0]) / np.linalg.norm([0.5, 1.0, 0])
  np.testing.assert_allclose(kappa_a, 10.0 * np.sqrt(1 - (ahat @ mu_b) ** 2), rtol=1e-5)


def test_config_validation():
  with pytest.raises(ValueError, match="gamma"):
    FusionConfig(gamma=0.0)
  with pytest.raises(ValueError, match="direction_rule"):
    FusionConfig(direction_rule="mean")


def test_calibrated_hypotheses_below_the_prior_keep_the_fused_affordance_a_probability():
  """A calibrated hypothesis with β < 1 (negative evidence) fused over views: the sum alone would give
  β = 1 + 3·(0.3 − 1) < 0 and E[q] > 1; the fused β stays at the smallest contributor's, so E[q] =
  α / (α + 0.3) with α from the evidence sums (hand-computed), and a single hypothesis is kept exactly."""
  cfg = FusionConfig(gamma=1.0)
  one = _grasps([[0, 0, 0]], [X], alpha=4.0, beta=0.3)
  buf = FUSE(GraspBuffer.empty(4), one, cfg)
  np.testing.assert_allclose(_valid(buf)["alpha"], [4.0], rtol=1e-6)
  np.testing.assert_allclose(_valid(buf)["beta"], [0.3], rtol=1e-6)
  for _ in range(2):
    buf = FUSE(buf, one, cfg)
  v = _valid(buf)
  assert len(v["alpha"]) == 1
  np.testing.assert_allclose(v["alpha"], [1.0 + 3 * 3.0], rtol=1e-5)  # evidence 3 per view, γ = 1
  np.testing.assert_allclose(v["beta"], [0.3], rtol=1e-6)
  q = np.asarray(buf.affordance)[np.asarray(buf.valid)]
  assert np.all((q > 0) & (q < 1)) and q[0] == pytest.approx(10.0 / 10.3, rel=1e-5)
  # ordinary evidential hypotheses (α, β ≥ 1) still add their evidence exactly
  ok = FUSE(FUSE(GraspBuffer.empty(4), _grasps([[0, 0, 0]], [X]), cfg), _grasps([[0, 0, 0]], [X]), cfg)
  np.testing.assert_allclose(_valid(ok)["alpha"], [9.0], rtol=1e-6)
  np.testing.assert_allclose(_valid(ok)["beta"], [3.0], rtol=1e-6)
