"""τ_u calibration (`msmem_jax.eval.certainty`, ``msmem evaluate certainty``) and its use by the planner.

The counts are checked against a brute-force numpy recount on the beliefs of ``msmem evaluate mapping`` (same
scenes, same views: its own test checks those beliefs against an independent re-run), the rule on hand-built
counts, and `with_predictor` against the τ_u file the shipped checkpoint carries.
"""

import json
import os

import numpy as np
import pytest

import cli_probe  # tests/: msmem in a fresh interpreter

from msmem_jax import configs
from msmem_jax.eval import certainty as C
from msmem_jax.eval import mapping as M
from msmem_jax.eval import predictors as P
from msmem_jax.sim.library import default_library

TAUS = (0.1, 0.3, 0.5, 0.7, 0.9, 1.0)


def test_counts_match_a_hand_computed_map():
  u = np.array([[0.2, 0.6], [0.4, 0.95]])
  est = np.array([[1, 0], [2, 3]])
  truth = np.array([[1, 0], [0, 3]])
  got = C.certainty_counts(u, est, truth, (0.3, 0.5, 0.7, 1.0))
  # τ 0.3: cell (0,0) certain, right, an object; 0.5: + (1,0), wrong, background; 0.7: + (0,1), right,
  # background; 1.0: + (1,1), right, an object
  np.testing.assert_array_equal(got, [[1, 1, 1, 1], [2, 1, 1, 1], [3, 2, 1, 1], [4, 3, 2, 2]])
  with pytest.raises(ValueError, match="same shape"):
    C.certainty_counts(u, est[:1], truth, (0.5,))


def test_choose_tau_takes_the_largest_threshold_that_is_precise_enough():
  counts = np.array([[0, 0], [10, 10], [20, 19], [40, 34], [80, 72], [100, 70]])
  taus = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
  assert C.choose_tau(taus, counts, 0.9) == 0.5  # 72 / 80 = 0.9 holds, 70 / 100 does not
  assert C.choose_tau(taus, counts, 0.95) == 0.3  # 34 / 40 = 0.85 breaks; 19 / 20 = 0.95
  assert C.choose_tau(taus, counts[:1], 0.5) is None  # no certain cell at all


def test_calibration_counts_equal_a_numpy_recount_of_the_mapping_beliefs(tmp_path):
  """Geometric σ_o, tiny preset, 2 scenes × 3 views: the report's counts against u = K / Σ η recomputed with numpy
  from `evaluate_mapping`'s final beliefs; then the written file and the chosen τ_u."""
  k = default_library().n_classes
  rep = C.calibrate_tau_u("geometric", "tiny", scenes=2, seed=0, views=(3,), precision=0.6, taus=TAUS)
  ref = M.evaluate_mapping("geometric", "tiny", 2, 0, 3, keep_arrays=True)
  want = np.zeros((len(TAUS), 5), np.int64)
  for a in ref["arrays"]:
    u = k / a["class_evidence"].astype(np.float64)
    est = np.argmax(a["class_probability"], -1)
    gt = a["gt_class_map"]
    for i, t in enumerate(TAUS):
      c = u < t
      want[i] += [c.sum(), (c & (est == gt)).sum(), (c & (gt > 0)).sum(), (c & (gt > 0) & (est == gt)).sum(), gt.size]
  np.testing.assert_array_equal(np.asarray(rep["counts"]["pooled"]), want)
  prec = [ok / n if n else None for n, ok in want[:, :2]]
  ok_taus = [t for t, p in zip(TAUS, prec) if p is not None and p >= 0.6]
  assert rep["tau_u"] == (max(ok_taus) if ok_taus else None)
  for row, (n, _, _, _, total), p in zip(rep["curve"], want, prec):
    assert row["certain"] == pytest.approx(n / total) and row["precision"] == (None if p is None else pytest.approx(p))
  paths = C.write_certainty(rep, str(tmp_path / "certainty.json"))
  assert os.path.getsize(paths["figure"]) > 0
  with open(paths["json"]) as f:
    assert json.load(f)["counts"]["pooled"] == want.tolist()
  if rep["tau_u"] is not None:
    assert P.read_tau_u(str(tmp_path)) == (rep["tau_u"], str(tmp_path / "certainty.json"))


def test_calibration_refuses_bad_arguments():
  for kw, word in ((dict(precision=0.0), "precision"), (dict(views=()), "views"), (dict(taus=(0.5, 1.5)), "taus"),
                   (dict(seed=995, scenes=10), "training")):
    with pytest.raises(ValueError, match=word):
      C.calibrate_tau_u("geometric", "tiny", **kw)


def test_read_tau_u_reads_checks_and_ignores(tmp_path):
  assert P.read_tau_u(None) is None and P.read_tau_u(str(tmp_path)) is None
  f = tmp_path / P.CERTAINTY_FILE
  f.write_text(json.dumps({"tau_u": 0.7}))
  assert P.read_tau_u(str(tmp_path)) == (0.7, str(f))
  f.write_text(json.dumps({"tau_u": None}))
  assert P.read_tau_u(str(tmp_path)) is None
  for bad in ({"tau_u": 1.5}, {"tau_u": "0.5"}, {"other": 1}):
    f.write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="tau_u"):
      P.read_tau_u(str(tmp_path))


def test_with_predictor_uses_the_shipped_checkpoints_tau_u_unless_told_otherwise():
  small = configs.get("small").episode
  shipped = P.shipped_checkpoint(small.grid)
  if shipped is None:
    pytest.skip("no sigma_o ships for the small grid")
  with open(os.path.join(shipped, P.CERTAINTY_FILE)) as f:
    calibrated = json.load(f)["tau_u"]
  assert calibrated is not None and 0.0 < calibrated <= 1.0
  cfg, _, rec = P.with_predictor(small, "learned")
  assert cfg.decide.doig.tau_u == calibrated and rec["tau_u"] == calibrated
  assert rec["tau_u_source"] == os.path.join(os.path.abspath(shipped), P.CERTAINTY_FILE)
  cfg, _, rec = P.with_predictor(small, "learned", tau_u=0.6)
  assert cfg.decide.doig.tau_u == 0.6 and rec["tau_u_source"] == "given"
  cfg, params, rec = P.with_predictor(small, "geometric")
  assert rec is None and cfg.decide.doig.tau_u == small.decide.doig.tau_u  # MEM's, untouched


@pytest.mark.parametrize("extra,word", [(["--precision", "0"], "--precision"), (["--views", "a,b"], "--views"),
                                         (["--predictor", "geometric", "--checkpoint", "x"], "--checkpoint")])
def test_cli_refuses_bad_input_before_loading_jax(tmp_path, extra, word):
  proc, last = cli_probe.probe(["evaluate", "certainty", "--json", str(tmp_path / "c.json")] + extra)
  assert last == "PROBE 2 []", (proc.stdout, proc.stderr)
  lines = proc.stderr.strip().splitlines()
  assert lines[-1].startswith("msmem evaluate certainty: error:") and word in lines[-1], lines
