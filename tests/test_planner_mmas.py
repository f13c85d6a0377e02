"""MMAS `decide`: hand-built beliefs with a known best skill, the exact CDC difference between DOIG and OIG,
agreement with `info_gain.doig_batch` on explicitly predicted beliefs, MEM's screening, bad input, and the seam
for weights: a Flax NNX predictor's parameters are traced arguments of the one compiled `decide`."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from msmem_jax.belief import Belief
from msmem_jax.geometry import GridSpec, ViewPool
from msmem_jax.info_gain import DOIGParams, IGParams, doig_batch, grasp_own_cells, push_own_cells, vpp
from msmem_jax.models.seam import NNXPredictor, nnx_predictor
from msmem_jax.planner import (GRASP, PUSH, VIEW, Candidates, DecideParams, GeometricPredictor, GraspCandidates,
                               decide, predict_grasps, predict_pushes)
from msmem_jax.planner.mmas import trace_count
from msmem_jax.push import PushCandidates

GRID = GridSpec.from_bounds((-0.4, 0.0, 0.0), (0.4, 0.4, 0.26), 0.02)
K = 6
POOL = ViewPool.default(stride=40)
PRED = GeometricPredictor()
CENTERS = np.asarray(GRID.voxel_centers())
_decide = jax.jit(decide, static_argnames=("grid", "predictor", "params"))


def _belief(wall: bool):
  """Front 10 cm known free; with ``wall``, a certain full-width, full-height wall (class 1) at y ∈ [0.10, 0.14)
  hides the unknown rest; without it, the rest is unknown and empty (nothing to manipulate)."""
  y = CENTERS[..., 1]
  occ = np.ones(GRID.shape + (2,), np.float32)
  occ[y < 0.10] = [1.0, 40.0]
  sem = np.ones(GRID.shape2d + (K,), np.float32)
  y2 = y[:, :, 0]
  sem[y2 < 0.10, 0] = 60.0
  if wall:
    w = (y >= 0.10) & (y < 0.14)
    occ[w] = [40.0, 1.0]
    sem[(y2 >= 0.10) & (y2 < 0.14), 1] = 60.0
  return Belief(jnp.asarray(occ), jnp.asarray(sem))


def _candidates(n_push=3, n_grasp=3):
  starts = np.array([[-0.2, 0.04], [0.0, 0.04], [0.2, 0.04]])[:n_push]
  ends = starts + [0.0, 0.16]
  pc = PushCandidates.create(starts, ends, 0.06, capacity=n_push + 1)
  swept = np.zeros((pc.capacity,) + GRID.shape, bool)
  for i, (s, e) in enumerate(zip(starts, ends)):
    swept[i] = ((np.abs(CENTERS[..., 0] - s[0]) < 0.03) & (CENTERS[..., 1] < e[1]) & (CENTERS[..., 2] > 0.03)
                & (CENTERS[..., 2] < 0.09))
  gc = GraspCandidates.empty(n_grasp + 1, GRID)
  gsw = np.zeros((gc.capacity,) + GRID.shape, bool)
  cxy = np.zeros((gc.capacity, 2), np.float32)
  for i, x in enumerate(np.linspace(-0.25, 0.25, n_grasp)):
    cxy[i] = (x, 0.12)
    gsw[i] = (np.abs(CENTERS[..., 0] - x) < 0.05) & (CENTERS[..., 1] < 0.10) & (np.abs(CENTERS[..., 2] - 0.1) < 0.03)
  valid = np.arange(gc.capacity) < n_grasp
  gc = gc.replace(center_xy=jnp.asarray(cxy), valid=jnp.asarray(valid), swept=jnp.asarray(gsw))
  return Candidates.create(pc, jnp.asarray(swept), gc)


@pytest.fixture(scope="module")
def wall_decisions():
  b, c = _belief(True), _candidates()
  base = DecideParams(doig=DOIGParams(certain_in="before"))
  out = {}
  for name, p in (("doig", base), ("oig", dataclasses.replace(base, use_cdc=False))):
    out[name] = _decide(b, c, POOL, GRID, PRED, p)
  return b, c, out


def test_view_when_no_manipulation_can_reveal_anything():
  b, c = _belief(False), _candidates()
  d = _decide(b, c, POOL, GRID, PRED, DecideParams())
  assert int(d.skill) == VIEW
  # an empty, half-unknown shelf: the best view sees unknown space; pushes and grasps touch no object, so
  # their predicted beliefs only free swept voxels and cannot beat the two-step view utility
  assert float(d.view_utility) > 0
  assert float(jnp.max(d.push_utility)) < float(d.view_utility)
  assert float(jnp.max(d.grasp_utility)) < float(d.view_utility)
  ref = vpp(b, POOL, GRID, IGParams())
  np.testing.assert_allclose(float(d.view_utility), float(ref.value), rtol=1e-5)
  assert int(d.index) == int(ref.best_view) == int(d.next_view)


def test_wall_of_certain_objects_prefers_a_manipulation(wall_decisions):
  b, c, out = wall_decisions
  d = out["doig"]
  assert float(d.view_utility) < 1e-3  # the opaque wall hides everything unknown
  assert int(d.skill) in (PUSH, GRASP)
  assert float(d.value) > 1.0
  util = d.grasp_utility if int(d.skill) == GRASP else d.push_utility
  assert int(d.index) == int(jnp.argmax(util))
  scores = d.grasp if int(d.skill) == GRASP else d.push
  assert int(d.next_view) == int(scores.best_view[int(d.index)])
  # forbidding manipulation this step (a traced flag: no recompilation) falls back to the view
  f = _decide(b, c, POOL, GRID, PRED, DecideParams(doig=DOIGParams(certain_in="before")), None, False)
  assert int(f.skill) == VIEW


def test_no_cdc_and_ms_mem_differ_exactly_by_the_cdc_term(wall_decisions):
  _, c, out = wall_decisions
  a, o = out["doig"], out["oig"]
  for skill in ("push", "grasp"):
    sa, so = getattr(a, skill), getattr(o, skill)
    v = np.asarray(getattr(c, "pushes" if skill == "push" else "grasps").valid)
    np.testing.assert_allclose(np.asarray(sa.oig)[v], np.asarray(so.oig)[v], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(sa.cdc)[v], np.asarray(so.cdc)[v])
    np.testing.assert_allclose(np.asarray(getattr(a, skill + "_utility"))[v],
                               np.asarray(sa.oig)[v] - np.asarray(sa.cdc)[v], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(getattr(o, skill + "_utility"))[v], np.asarray(so.oig)[v], rtol=1e-6)
    assert np.all(np.isneginf(np.asarray(getattr(a, skill + "_utility"))[~v]))
  # removing part of a certain wall changes certain cells: the term is not zero
  assert float(np.max(np.asarray(a.grasp.cdc))) > 0


def _own(b, c, params: DOIGParams):
  """Each candidate's own cells, as `decide` finds them: ``(P, nx, ny)`` pushes, ``(G, nx, ny)`` grasps."""
  pc, gc = c.pushes, c.grasps
  own_p = jax.vmap(lambda s, e: push_own_cells(b, s, e, GRID, params))(pc.start_xy, pc.end_xy)
  own_g = jax.vmap(lambda xy: grasp_own_cells(b, xy, GRID, params))(gc.center_xy)
  return own_p, own_g


def test_scores_equal_doig_batch_on_predicted_beliefs(wall_decisions):
  b, c, out = wall_decisions
  params = DOIGParams(certain_in="before")
  pc, gc = c.pushes, c.grasps
  own_p, own_g = _own(b, c, params)
  after_p = predict_pushes(PRED, b, pc.start_xy, pc.end_xy, c.push_swept, GRID)
  ref_p = doig_batch(b, after_p, POOL, GRID, IGParams(), params, valid=pc.valid, own=own_p)
  after_g = predict_grasps(PRED, b, gc.center_xy, gc.swept, GRID)
  ref_g = doig_batch(b, after_g, POOL, GRID, IGParams(), params, valid=gc.valid, own=own_g)
  d = out["doig"]
  for got, ref, v in ((d.push, ref_p, pc.valid), (d.grasp, ref_g, gc.valid)):
    v = np.asarray(v)
    np.testing.assert_allclose(np.asarray(got.doig)[v], np.asarray(ref.doig)[v], rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(got.best_view)[v], np.asarray(ref.best_view)[v])
  # the grasped and pushed wall is the manipulated object: its own cells are out of U_diff (Eq. 5 as printed,
  # own_cells="none", counts them and penalises more)
  v = np.asarray(gc.valid)
  assert np.all(np.asarray(own_g).reshape(len(v), -1)[v].any(-1))
  printed = doig_batch(b, after_g, POOL, GRID, IGParams(), DOIGParams(certain_in="before", own_cells="none"),
                       valid=gc.valid)
  assert np.all(np.asarray(printed.cdc)[v] > np.asarray(ref_g.cdc)[v])


def test_screening_rescores_the_winner_on_every_view(wall_decisions):
  b, c, out = wall_decisions
  p = DecideParams(doig=DOIGParams(certain_in="before"), screen_every=5)
  d = _decide(b, c, POOL, GRID, PRED, p)
  full = out["doig"]
  for skill in ("push", "grasp"):
    u = np.asarray(getattr(d, skill + "_utility"))
    i = int(np.argmax(u))
    np.testing.assert_allclose(u[i], np.asarray(getattr(full, skill + "_utility"))[i], rtol=1e-5)
    assert np.all(np.asarray(getattr(d, skill).best_view)[np.isfinite(u)] < POOL.num_views)


def test_skills_switched_off_are_not_scored():
  b, c = _belief(True), _candidates()
  d = _decide(b, c, POOL, GRID, PRED, DecideParams(allow_push=False, allow_grasp=False))
  assert int(d.skill) == VIEW
  assert np.all(np.isneginf(np.asarray(d.push_utility))) and np.all(np.isneginf(np.asarray(d.grasp_utility)))


def test_validation():
  b, c = _belief(False), _candidates()
  with pytest.raises(ValueError, match="screen_every"):
    DecideParams(screen_every=0)
  with pytest.raises(ValueError, match="vpp_mode"):
    DecideParams(vpp_mode="greedy")
  with pytest.raises(ValueError, match="visited"):
    decide(b, c, POOL, GRID, visited=jnp.zeros(3, bool))
  with pytest.raises(ValueError, match="candidates"):
    decide(b, "pushes", POOL, GRID)
  with pytest.raises(ValueError, match="push_swept"):
    Candidates.create(c.pushes, c.push_swept[:1], c.grasps)
  small = GridSpec.from_bounds((-0.4, 0.0, 0.0), (0.4, 0.4, 0.26), 0.04)
  with pytest.raises(ValueError, match="grid shape"):
    decide(b, c, POOL, small)


class EvidenceScaledPredictor(nnx.Module):
  """A toy learned σ_p / σ_g: the geometric prediction with every voxel's occupied evidence e_α scaled by the
  learned weight w (α ← 1 + w (α − 1); w = mean of the ``weight`` array, so ``weight`` can be made large)."""

  def __init__(self, weight, shape=()):
    self.weight = nnx.Param(jnp.broadcast_to(jnp.asarray(weight, jnp.float32), shape))
    self.geometric = PRED  # a static attribute: part of the GraphDef

  def _scaled(self, b: Belief) -> Belief:
    w = jnp.mean(self.weight[...])
    return Belief(b.occupancy.at[..., 0].set(1.0 + w * (b.occupancy[..., 0] - 1.0)), b.semantic)

  def push(self, belief, start_xy, end_xy, swept, grid):
    return self._scaled(self.geometric.push(None, belief, start_xy, end_xy, swept, grid))

  def grasp(self, belief, center_xy, swept, grid):
    return self._scaled(self.geometric.grasp(None, belief, center_xy, swept, grid))


def test_nnx_predictor_weights_are_traced_and_decide_compiles_once(wall_decisions):
  b, c, out = wall_decisions
  p = DecideParams(doig=DOIGParams(certain_in="before"))
  pred, one = nnx_predictor(EvidenceScaledPredictor(1.0))
  pred_b, quarter = nnx_predictor(EvidenceScaledPredictor(0.25))
  assert pred == pred_b and hash(pred) == hash(pred_b)  # one static part for every weight value
  t0 = trace_count()
  d1 = _decide(b, c, POOL, GRID, predictor=pred, params=p, predictor_params=one)
  d2 = _decide(b, c, POOL, GRID, predictor=pred, params=p, predictor_params=quarter)
  assert trace_count() - t0 == 1  # the second weights reuse the compiled program
  # w = 1 is the geometric predictor: the same decision and scores
  g = out["doig"]
  for f in ("skill", "index", "next_view"):
    assert int(getattr(d1, f)) == int(getattr(g, f))
  for f in ("push_utility", "grasp_utility"):
    np.testing.assert_allclose(np.asarray(getattr(d1, f)), np.asarray(getattr(g, f)), rtol=1e-5, atol=1e-5)
  # each weight's scores are those of its own predictions, computed eagerly outside `decide`
  pc, gc = c.pushes, c.grasps
  for d, params in ((d1, one), (d2, quarter)):
    own_p, own_g = _own(b, c, p.doig)
    ref_p = doig_batch(b, predict_pushes(pred, b, pc.start_xy, pc.end_xy, c.push_swept, GRID, params=params), POOL,
                       GRID, IGParams(), p.doig, valid=pc.valid, own=own_p)
    ref_g = doig_batch(b, predict_grasps(pred, b, gc.center_xy, gc.swept, GRID, params=params), POOL, GRID,
                       IGParams(), p.doig, valid=gc.valid, own=own_g)
    for got, ref, v in ((d.push, ref_p, np.asarray(pc.valid)), (d.grasp, ref_g, np.asarray(gc.valid))):
      np.testing.assert_allclose(np.asarray(got.doig)[v], np.asarray(ref.doig)[v], rtol=1e-5, atol=1e-4)
  # and the weights matter: less occupied evidence in the prediction, other scores
  v = np.asarray(pc.valid)
  assert np.max(np.abs(np.asarray(d1.push_utility)[v] - np.asarray(d2.push_utility)[v])) > 1e-2


def _weights_in_program(text: str, ty: str) -> tuple[int, int]:
  """(inputs of the lowered program's ``main`` of type ``ty``, constants of type ``ty``) in StableHLO text."""
  lines = text.splitlines()
  main = next(ln for ln in lines if "func.func public @main(" in ln).split(") -> ")[0]
  consts = [ln for ln in lines if "stablehlo.constant" in ln and ln.rstrip().endswith(": " + ty)]
  return main.count(ty), len(consts)


def test_nnx_predictor_weights_are_inputs_of_the_program_not_constants():
  b, c = _belief(True), _candidates()
  p = DecideParams(doig=DOIGParams(certain_in="before"))
  weight = jax.random.uniform(jax.random.key(0), (123, 7), minval=0.5, maxval=1.5)
  pred, params = nnx_predictor(EvidenceScaledPredictor(weight, weight.shape))
  ty = "tensor<123x7xf32>"
  lowered = _decide.lower(b, c, POOL, GRID, predictor=pred, params=p, predictor_params=params)
  assert _weights_in_program(lowered.as_text(), ty) == (1, 0)
  # the check can fail: the same weights closed over (static) are baked into the program as a constant
  baked = jax.jit(functools.partial(decide, grid=GRID, predictor=pred, params=p, predictor_params=params))
  assert _weights_in_program(baked.lower(b, c, POOL).as_text(), ty) == (0, 1)


def test_nnx_seam_validation():
  b, c = _belief(False), _candidates()
  pred, _ = nnx_predictor(EvidenceScaledPredictor(1.0))
  assert isinstance(pred, NNXPredictor)
  pc = c.pushes
  with pytest.raises(ValueError, match="predictor_params"):  # weights missing
    pred.push(None, b, pc.start_xy[0], pc.end_xy[0], c.push_swept[0], GRID)
  with pytest.raises(ValueError, match="no parameters"):  # weights for the geometric predictor
    _decide(b, c, POOL, GRID, predictor_params={"w": jnp.ones(2)})
  with pytest.raises(ValueError, match="nnx.Module"):
    nnx_predictor(PRED)


def test_expected_grasp_utility_weighs_doig_by_the_affordance():
  """``expected_grasp``: utility = E[q]·DOIG + (1 − E[q])·IG(v* | Φ_t) per valid grasp (hand-computed from the
  same decision's scores); push utilities are unchanged, and E[q] = 1 gives Eq. 7's DOIG."""
  b, c = _belief(False), _candidates()
  q = np.array([0.9, 0.6, 0.3, 0.5], np.float32)
  c = c.replace(grasps=c.grasps.replace(affordance=jnp.asarray(q)))
  plain = _decide(b, c, POOL, GRID, PRED, DecideParams())
  exp = _decide(b, c, POOL, GRID, PRED, DecideParams(expected_grasp=True))
  v = np.asarray(c.grasps.valid)
  doig_, view = np.asarray(exp.grasp.doig), np.asarray(exp.view_gains)
  want = q * doig_ + (1 - q) * view[np.asarray(exp.grasp.best_view)]
  np.testing.assert_allclose(np.asarray(exp.grasp_utility)[v], want[v], rtol=1e-5)
  np.testing.assert_allclose(np.asarray(exp.grasp.doig)[v], np.asarray(plain.grasp.doig)[v], rtol=1e-6)
  np.testing.assert_allclose(np.asarray(exp.push_utility), np.asarray(plain.push_utility), rtol=1e-6)
  assert float(np.max(view)) > 0 and np.all(np.isneginf(np.asarray(exp.grasp_utility)[~v]))
  sure = _decide(b, c.replace(grasps=c.grasps.replace(affordance=jnp.ones(4))), POOL, GRID, PRED,
                 DecideParams(expected_grasp=True))
  np.testing.assert_allclose(np.asarray(sure.grasp_utility)[v], np.asarray(plain.grasp_utility)[v], rtol=1e-5)
