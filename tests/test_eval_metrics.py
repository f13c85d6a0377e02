"""Metrics against brute-force numpy loops and hand-computed cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax.eval import metrics as M
from msmem_jax.sim.types import Scene, ShelfSpec


def _scene(pos, valid=None, cid=None):
  pos = np.asarray(pos, np.float32)
  n = len(pos)
  return Scene(jnp.asarray(np.ones(n, np.int32) if cid is None else cid), jnp.asarray(pos),
               jnp.tile(jnp.array([1.0, 0, 0, 0]), (n, 1)), jnp.asarray(np.ones(n, bool) if valid is None else valid))


# ------------------------------------------------------------------------------- displacement
def test_displacement_is_the_planar_sum_and_exactly_zero_when_untouched():
  rng = np.random.default_rng(0)
  start = _scene(rng.uniform(-0.3, 0.3, (6, 3)), valid=[1, 1, 1, 1, 1, 0])
  assert float(M.object_displacement(start, start)) == 0.0
  assert float(jax.jit(M.object_displacement)(start, start)) == 0.0
  moved = np.asarray(start.pos).copy()
  moved[0, :2] += [0.03, 0.04]  # 5 cm
  moved[1, 2] += 0.2  # lifted only: no planar displacement
  moved[2, :2] -= [0.06, 0.08]  # 10 cm
  moved[5, :2] += 1.0  # invalid slot: ignored
  now = start.replace(pos=jnp.asarray(moved))
  assert float(M.object_displacement(start, now)) == pytest.approx(0.15, abs=1e-6)  # summed, not averaged
  np.testing.assert_allclose(np.asarray(M.planar_displacements(start, now)), [0.05, 0, 0.1, 0, 0, 0], atol=1e-6)
  assert float(M.object_displacement(start, now, mask=np.array([0, 1, 1, 1, 1, 1], bool))) == pytest.approx(0.1)
  removed = now.replace(valid=now.valid.at[2].set(False))  # only objects valid in both count
  assert float(M.object_displacement(start, removed)) == pytest.approx(0.05, abs=1e-6)
  g = jax.grad(lambda p: M.object_displacement(start, start.replace(pos=p)))(start.pos)
  assert np.all(np.isfinite(np.asarray(g)))  # no NaN gradient at zero displacement
  batch = jax.vmap(M.object_displacement)(jax.tree.map(lambda *x: jnp.stack(x), start, start),
                                          jax.tree.map(lambda *x: jnp.stack(x), start, now))
  np.testing.assert_allclose(np.asarray(batch), [0.0, 0.15], atol=1e-6)


def test_dropped_objects_rules():
  shelf = ShelfSpec()
  pos = [[0.0, 0.2, 0.1],  # resting: fine
         [0.0, 0.2, -0.3],  # fell below the floor
         [0.0, -0.05, 0.1],  # slid out of the open front
         [0.45, 0.2, 0.1],  # beyond the right wall
         [0.0, 0.2, 0.4],  # above the compartment
         [0.0, 0.2, -0.3]]  # invalid slot
  scene = _scene(pos, valid=[1, 1, 1, 1, 1, 0])
  np.testing.assert_array_equal(np.asarray(M.dropped_objects(scene, shelf)), [0, 1, 1, 1, 1, 0])
  lenient = M.DropConfig(below_floor=0.5, above_top=0.5, outside_xy=0.1)
  np.testing.assert_array_equal(np.asarray(M.dropped_objects(scene, shelf, config=lenient)), [0, 0, 0, 0, 0, 0])
  start_pos = np.asarray(pos)
  start_pos[0, 2] = 0.2  # object 0 sank 10 cm from where it rested (e.g. fell off a stack)
  start = _scene(start_pos)
  rest = M.DropConfig(below_floor=0.5, above_top=0.5, outside_xy=0.1, rest_tolerance=0.05)
  np.testing.assert_array_equal(np.asarray(M.dropped_objects(scene, shelf, start, rest)), [1, 0, 0, 0, 0, 0])
  np.testing.assert_array_equal(np.asarray(M.dropped_objects(scene, shelf, start, lenient)), [0] * 6)
  with pytest.raises(ValueError, match="rest_tolerance"):
    M.DropConfig(rest_tolerance=0.0)


# ------------------------------------------------------------------------------------- IoU
def _iou_numpy(p, g, m):
  out = []
  for cls in (False, True):
    a, b = (p == cls) & m, (g == cls) & m
    u = (a | b).sum()
    out.append((a & b).sum() / u if u else np.nan)
  return out


def test_occupancy_iou_matches_brute_force_and_reports_both_definitions():
  rng = np.random.default_rng(1)
  prob = rng.uniform(size=(12, 9, 7))
  gt = rng.uniform(size=(12, 9, 7)) < 0.2
  mask = rng.uniform(size=(12, 9, 7)) < 0.8
  res = jax.jit(M.occupancy_iou)(prob, gt, mask)
  free, occ = _iou_numpy(prob > 0.5, gt, mask)
  assert float(res.free) == pytest.approx(free, rel=1e-6) and float(res.occupied) == pytest.approx(occ, rel=1e-6)
  assert float(res.miou) == pytest.approx(0.5 * (free + occ), rel=1e-6)
  assert abs(float(res.miou) - float(res.occupied)) > 0.1  # the two definitions really differ
  # hand case: 4 cells, pred [1,1,0,0], gt [1,0,0,0] → occ 1/2, free 2/3
  r = M.occupancy_iou(np.array([1, 1, 0, 0], bool), np.array([1, 0, 0, 0], bool))
  assert (float(r.occupied), float(r.free), float(r.miou)) == pytest.approx((0.5, 2 / 3, 7 / 12))
  np.testing.assert_array_equal(np.asarray(r.intersection), [2, 1])
  np.testing.assert_array_equal(np.asarray(r.union), [3, 2])
  # threshold: p > threshold is occupied; all-free maps have no occupied class → NaN, mIoU = free IoU
  r = M.occupancy_iou(np.array([0.2, 0.6]), np.array([0, 0]), threshold=0.7)
  assert np.isnan(float(r.occupied)) and float(r.miou) == 1.0
  # a mask selecting nothing → NaN
  assert np.isnan(float(M.occupancy_iou(prob, gt, np.zeros_like(mask)).miou))


def test_semantic_iou_matches_brute_force():
  rng = np.random.default_rng(2)
  n = 6
  gt = rng.integers(0, n - 1, (30, 20))  # class 5 never in gt
  pred = np.where(rng.uniform(size=gt.shape) < 0.7, gt, rng.integers(-1, n - 1, gt.shape))
  pred[0, 0] = 5  # class 5 only in pred
  mask = rng.uniform(size=gt.shape) < 0.9
  mask[0, 0] = True
  res = M.semantic_iou(pred, gt, n, mask)
  ref = np.full(n, np.nan)
  for c in range(n):
    a, b = (pred == c) & mask, (gt == c) & mask
    if (a | b).sum():
      ref[c] = (a & b).sum() / (a | b).sum()
  np.testing.assert_allclose(np.asarray(res.per_class), ref, rtol=1e-6)
  assert float(res.per_class[5]) == 0.0  # present in pred only → counted, IoU 0
  assert float(res.miou) == pytest.approx(np.nanmean(ref), rel=1e-6)
  # hand case: classes {0, 1, 2} present, class 3 absent → excluded from the mean
  r = M.semantic_iou(np.array([0, 1, 1, 2, -1]), np.array([0, 1, 2, 2, 1]), 4)
  np.testing.assert_allclose(np.asarray(r.per_class), [1.0, 1 / 3, 1 / 2, np.nan])
  assert float(r.miou) == pytest.approx((1 + 1 / 3 + 1 / 2) / 3)
  # accumulating counts over episodes = IoU of the concatenation (MEM's Cumulative_mIoU)
  r2 = M.semantic_iou(pred, gt, n)
  r3 = M.semantic_iou(np.concatenate([pred, pred[:5]]), np.concatenate([gt, gt[:5]]), n)
  iou, miou = M.iou_from_counts(r2.intersection + M.semantic_iou(pred[:5], gt[:5], n).intersection,
                                r2.union + M.semantic_iou(pred[:5], gt[:5], n).union)
  np.testing.assert_allclose(np.asarray(iou), np.asarray(r3.per_class), rtol=1e-6)
  with pytest.raises(ValueError, match="same shape"):
    M.semantic_iou(pred, gt[:-1], n)


# ----------------------------------------------------------------------------------- calibration
def _ece_numpy(conf, correct, n_bins):
  ece, total = 0.0, len(conf)
  for b in range(n_bins):
    lo, hi = b / n_bins, (b + 1) / n_bins
    sel = (conf > lo) & (conf <= hi) if b > 0 else (conf <= hi)
    if sel.any():
      ece += sel.sum() / total * abs(correct[sel].mean() - conf[sel].mean())
  return ece


def test_ece_hand_computed_and_brute_force():
  # bins of 0.1: {0.05, 0.05} acc 1/2 → |0.5 − 0.05|; {0.95, 0.95} acc 1 → |1 − 0.95|; weights 1/2 each
  ece = M.expected_calibration_error(np.array([0.05, 0.05, 0.95, 0.95]), np.array([1, 0, 1, 1], bool))
  assert float(ece) == pytest.approx(0.5 * 0.45 + 0.5 * 0.05, rel=1e-6)
  # perfectly calibrated bins → 0
  conf = np.array([0.25] * 4 + [0.75] * 4)
  corr = np.array([1, 0, 0, 0, 1, 1, 1, 0], bool)
  assert float(M.expected_calibration_error(conf, corr)) == pytest.approx(0.0, abs=1e-7)
  # edges: 0.3 belongs to (0.2, 0.3], 0 to bin 0, 1 to the last bin
  count, _, _ = M.calibration_bins(np.array([0.3, 0.0, 1.0, 0.30001]), np.ones(4, bool))
  np.testing.assert_array_equal(np.asarray(count), [1, 0, 1, 1, 0, 0, 0, 0, 0, 1])
  rng = np.random.default_rng(3)
  conf = rng.uniform(size=5000).astype(np.float32)
  corr = rng.uniform(size=5000) < conf ** 0.7
  for n_bins in (10, 7):
    assert float(M.expected_calibration_error(conf, corr, n_bins)) == pytest.approx(
        _ece_numpy(conf, corr, n_bins), rel=1e-5)
  m = rng.uniform(size=5000) < 0.5
  assert float(M.expected_calibration_error(conf, corr, mask=m)) == pytest.approx(
      _ece_numpy(conf[m], corr[m], 10), rel=1e-5)
  assert np.isnan(float(M.expected_calibration_error(conf, corr, mask=np.zeros(5000, bool))))


def test_belief_helpers():
  pred, conf = M.beta_confidence(np.array([3.0, 1.0, 2.0]), np.array([1.0, 3.0, 2.0]))
  np.testing.assert_array_equal(np.asarray(pred), [True, False, False])
  np.testing.assert_allclose(np.asarray(conf), [0.75, 0.75, 0.5])
  cls, conf = M.dirichlet_confidence(np.array([[1.0, 6.0, 3.0], [5.0, 2.5, 2.5]]))
  np.testing.assert_array_equal(np.asarray(cls), [1, 0])
  np.testing.assert_allclose(np.asarray(conf), [0.6, 0.5])
  rng = np.random.default_rng(4)
  a, b = rng.uniform(0.5, 20, (20, 10)), rng.uniform(0.5, 20, (20, 10))
  gt = rng.uniform(size=(20, 10)) < 0.4
  p = a / (a + b)
  c = np.maximum(p, 1 - p)
  ok = (p > 0.5) == gt
  assert float(M.beta_ece(a, b, gt)) == pytest.approx(_ece_numpy(c.ravel(), ok.ravel(), 10), rel=1e-5)
  assert float(M.beta_ece(a, b, gt, gt_occupied_only=True)) == pytest.approx(
      _ece_numpy(c[gt], ok[gt], 10), rel=1e-5)
  alpha = rng.uniform(0.5, 10, (40, 5))
  g = rng.integers(0, 4, 40)
  pm = alpha / alpha.sum(1, keepdims=True)
  cc, okc = pm.max(1), pm.argmax(1) == g
  assert float(M.dirichlet_ece(alpha, g)) == pytest.approx(_ece_numpy(cc, okc, 10), rel=1e-5)
  per = [_ece_numpy(cc[g == k], okc[g == k], 10) for k in range(1, 5) if (g == k).any()]
  assert float(M.dirichlet_ece(alpha, g, per_class=True)) == pytest.approx(np.mean(per), rel=1e-5)
  with pytest.raises(ValueError, match="gt_class"):
    M.dirichlet_ece(alpha, g[:-1])
  with pytest.raises(ValueError, match="n_bins"):
    M.expected_calibration_error(cc, okc, n_bins=0)
