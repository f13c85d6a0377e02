"""Information gain, VPP, OIG and DOIG against brute-force numpy and hand-computed cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax.belief import (Belief, ObservationParams, certain_changed_cells, expected_occupancy,
                              integrate_observation, uniform_prior)
from msmem_jax.geometry import GridSpec, Intrinsics, ViewPool, ViewPoolLayout, viewpoint_pool
from msmem_jax.info_gain import (MEM_IG_RAYS, MEM_VOXEL_SIZE, DOIGParams, IGParams, all_view_gains,
                                 all_view_gains_batch, cdc_penalty, cell_weight, doig, doig_batch, entropy_term,
                                 expected_return, ig_ray_weight, ig_voxel_steps, oig, semantic_entropy,
                                 simulate_observation, validate_occupancy_probability, view_frustum_mask,
                                 view_information_gain, vpp)
from msmem_jax.testing.reference_numpy import bernoulli_entropy, brute_force_view_gain, threshold_probs
from msmem_jax.testing.synthetic import random_box_world, render_depth

GRID = GridSpec((-0.4, 0.0, 0.0), 0.02, (40, 20, 13))
K = Intrinsics.from_fov(58.0, 40, 30)
LAYOUT = ViewPoolLayout(nx=4, nz=3)  # 36 views on MEM's curved grid
POOL = ViewPool.create(viewpoint_pool(LAYOUT), K, stride=2)  # 20×15 rays per view
#: raw units (MEM's per-voxel sum over the view's own rays), which the brute-force reference computes
RAW = dict(reference_rays=None, reference_voxel=None)
EXACT = IGParams(transmission_eps=0.0, **RAW)
_all_view_gains = jax.jit(all_view_gains, static_argnames=("grid", "params"))


def _mixed_prob(seed, unknown=0.3):
  rng = np.random.default_rng(seed)
  u = rng.uniform(size=GRID.shape)
  p = np.where(u < unknown, rng.uniform(0.06, 0.94, GRID.shape), np.where(u < 0.85, 0.01, 0.99))
  return p.astype(np.float32)


def _ref_gain(prob, v, params=EXACT, entropy=None):
  o, d, f = (np.asarray(x, np.float64) for x in (POOL.origins[v], POOL.directions[v], POOL.depth_factor[v]))
  return params.scale * brute_force_view_gain(prob, o, d, GRID.lower, GRID.voxel_size, params.near / f,
                                              params.far / f, params.opaque, params.transparent, entropy=entropy)


@pytest.mark.parametrize("strategy", ["dense", "wavefront", "pallas"])
def test_all_view_gains_match_brute_force(strategy):
  prob = _mixed_prob(0)
  checked = (0, 5, 17, 35)
  # pallas runs in the Pallas interpreter on CPU (same kernel code, slow), so only the checked views
  pool = POOL.subset(checked) if strategy == "pallas" else POOL
  params = IGParams(transmission_eps=0.0, strategy=strategy, lanes=512, view_chunk=7, block=64, **RAW)
  gains = np.asarray(_all_view_gains(prob, pool, GRID, params))
  assert gains.shape == (pool.num_views,)
  mine = gains if strategy == "pallas" else gains[list(checked)]
  for g, v in zip(mine, checked):
    assert g == pytest.approx(_ref_gain(prob, v), rel=2e-5)
  assert np.ptp(mine) > 0.05 * mine.max()  # the views really differ


def test_pallas_ig_kernel_lowers_to_triton_for_cuda():
  """The IG kernel compiles to Triton IR for a CUDA target (cross-platform `jax.export`, no GPU needed), so
  constructs Triton's lowering rejects are caught here, not first on a GPU."""
  from jax import export  # pylint: disable=import-outside-toplevel

  from msmem_jax.geometry import raycast_pallas  # pylint: disable=import-outside-toplevel

  n, r = GRID.num_voxels, 300
  fn = jax.jit(lambda h, q, o, d, lo, hi: raycast_pallas.ray_sums(h, q, o, d, lo, hi, GRID, block=64))
  args = (jnp.zeros(n), jnp.ones(n), jnp.zeros((r, 3)), jnp.ones((r, 3)), jnp.zeros(r), jnp.ones(r))
  skip = [export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
  assert "__gpu$xla.gpu.triton" in export.export(fn, platforms=["cuda"], disabled_checks=skip)(*args).mlir_module()


def test_early_stop_error_is_bounded():
  prob = _mixed_prob(1, unknown=0.8)
  exact = np.asarray(_all_view_gains(prob, POOL, GRID, EXACT))
  eps = 1e-3
  approx = np.asarray(_all_view_gains(prob, POOL, GRID, IGParams(transmission_eps=eps, **RAW)))
  bound = eps * np.log(2) * sum(GRID.shape) * POOL.rays_per_view * EXACT.scale
  assert np.all(approx <= exact + 1e-4) and np.all(exact - approx <= bound)


def test_single_view_and_jit_vmap_agree():
  prob = _mixed_prob(2)
  g_all = np.asarray(all_view_gains(prob, POOL, GRID, EXACT))
  one = view_information_gain(prob, POOL.origins[9], POOL.directions[9], POOL.depth_factor[9], GRID, EXACT)
  assert float(one) == pytest.approx(g_all[9], rel=1e-5)


def test_fully_known_map_has_zero_gain():
  rng = np.random.default_rng(3)
  prob = np.where(rng.uniform(size=GRID.shape) < 0.5, 0.02, 0.97).astype(np.float32)
  np.testing.assert_array_equal(np.asarray(_all_view_gains(prob, POOL, GRID, IGParams())), 0.0)


def test_opaque_wall_hides_what_is_behind():
  c = np.asarray(GRID.voxel_centers())
  wall = (c[..., 1] > 0.10) & (c[..., 1] < 0.14)
  behind = c[..., 1] >= 0.14
  base = np.full(GRID.shape, 0.01, np.float32)
  base[wall] = 0.99
  rng = np.random.default_rng(4)
  variants = [np.where(behind, x, base).astype(np.float32) for x in (0.5, rng.uniform(0, 1, GRID.shape), 0.99)]
  # the wall spans the whole grid, so no ray reaches what is behind it
  gains = [np.asarray(_all_view_gains(p, POOL, GRID, EXACT)) for p in variants]
  np.testing.assert_array_equal(gains[0], gains[1])
  np.testing.assert_array_equal(gains[0], gains[2])
  np.testing.assert_array_equal(gains[0], 0.0)
  no_wall = np.where(behind, 0.5, 0.01).astype(np.float32)
  assert np.all(np.asarray(_all_view_gains(no_wall, POOL, GRID, EXACT)) > 1.0)


def test_adding_unknown_voxels_never_lowers_gain():
  """Known (thresholded) voxels turned unknown (p = ½) never lower any view's IG.

  This holds for maps of known and unknown voxels: behind a voxel at transmission T the rest of the ray
  carries at most 2·ln 2·T, so an unknown voxel adds T·ln 2 and, by halving what follows, removes at
  most as much. With arbitrary mid probabilities (e.g. long runs of p = 0.06) it is false, so the map
  is built that way.
  """
  rng = np.random.default_rng(5)
  u = rng.uniform(size=GRID.shape)
  prob = np.where(u < 0.2, 0.5, np.where(u < 0.8, 0.01, 0.99)).astype(np.float32)
  before = np.asarray(_all_view_gains(prob, POOL, GRID, EXACT))
  for trial in range(3):
    more = prob.copy()
    flip = rng.uniform(size=GRID.shape) < 0.1
    more[flip] = 0.5  # known free or occupied voxels become unknown
    after = np.asarray(_all_view_gains(more, POOL, GRID, EXACT))
    assert np.all(after >= before - 1e-5 * np.abs(before).max())
    assert np.any(after > before + 1e-3)
    prob, before = more, after


def test_batched_and_unbatched_agree():
  probs = np.stack([_mixed_prob(s) for s in range(3)])
  batch = np.asarray(jax.jit(all_view_gains_batch, static_argnames=("grid", "params"))(probs, POOL, GRID, EXACT))
  for i in range(3):
    np.testing.assert_allclose(batch[i], np.asarray(_all_view_gains(probs[i], POOL, GRID, EXACT)), rtol=1e-5)
  with pytest.raises(ValueError, match="occ_probs"):
    all_view_gains_batch(probs[0], POOL, GRID)
  with pytest.raises(ValueError, match="occ_prob"):
    all_view_gains(probs[0][:-1], POOL, GRID)


def test_non_finite_or_out_of_range_occupancy_probability_raises():
  prob = _mixed_prob(6)
  assert validate_occupancy_probability(prob, GRID) is prob
  nan = prob.copy()
  nan[20, 10, 6] = np.nan
  # jitted, a single NaN voxel spreads to the gain of every view whose rays reach it, without an error ...
  g = np.asarray(_all_view_gains(nan, POOL, GRID, EXACT))
  assert 0 < np.isnan(g).sum() < POOL.num_views
  # ... which is why the eager entry points check values, and validate_occupancy_probability is the check to
  # call outside jit
  with pytest.raises(ValueError, match=r"occ_prob must be finite, got 1 of 10400 entries NaN or inf"):
    validate_occupancy_probability(nan, GRID)
  with pytest.raises(ValueError, match="occ_prob must be finite"):
    all_view_gains(nan, POOL, GRID, EXACT)
  o, d, f = POOL.origins[3], POOL.directions[3], POOL.depth_factor[3]
  with pytest.raises(ValueError, match="occ_prob must be finite"):
    view_information_gain(nan, o, d, f, GRID, EXACT)
  with pytest.raises(ValueError, match="occ_prob must be finite"):
    expected_return(nan, o, d, f, GRID)
  with pytest.raises(ValueError, match="occ_probs must be finite"):
    all_view_gains_batch(np.stack([prob, nan]), POOL, GRID, EXACT)
  for value, match in ((1.5, r"occ_prob must be ≤ 1.*max 1.5"), (-0.25, r"occ_prob must be non-negative.*min -0.25"),
                       (np.inf, "occ_prob must be finite")):
    bad = prob.copy()
    bad[0, 0, 0] = value
    with pytest.raises(ValueError, match=match):
      all_view_gains(bad, POOL, GRID, EXACT)
  with pytest.raises(ValueError, match="occ_probs must have shape"):
    all_view_gains_batch(np.stack([prob, prob])[:, :-1], POOL, GRID, EXACT)
  with pytest.raises(ValueError, match="occ_prob must have shape"):
    expected_return(prob[:-1], o, d, f, GRID)
  ent = np.ones(GRID.shape, np.float32)
  ent[1, 2, 3] = np.nan
  with pytest.raises(ValueError, match="entropy must be finite"):
    all_view_gains(prob, POOL, GRID, EXACT, entropy=ent)
  with pytest.raises(ValueError, match="entropy must have shape"):
    all_view_gains(prob, POOL, GRID, EXACT, entropy=ent[:-1])
  # valid input: the eager (checked) and jitted calls agree
  np.testing.assert_allclose(np.asarray(all_view_gains(prob, POOL, GRID, EXACT)),
                             np.asarray(_all_view_gains(prob, POOL, GRID, EXACT)), rtol=1e-6)
  assert np.all(np.isfinite(np.asarray(_all_view_gains(prob, POOL, GRID, EXACT))))


def test_ig_params_validate():
  with pytest.raises(ValueError, match="transparent"):
    IGParams(opaque=0.4, transparent=0.6)
  with pytest.raises(ValueError, match="strategy"):
    IGParams(strategy="fast")


# ------------------------------------------------------------------------------------------------ VPP
def _observed_belief(seed=0, views=(0, 20)):
  world = random_box_world(seed, n_objects=6, n_classes=5)
  b = uniform_prior(GRID, 5)
  for v in views:
    depth, labels = render_depth(world, K, POOL.poses[v], 1)
    b = integrate_observation(b, depth, labels, K, POOL.poses[v], GRID, stride=1)
  return b


def test_frustum_mask_and_vpp_frustum_match_reference():
  b = _observed_belief()
  res = jax.jit(vpp, static_argnames=("grid", "params", "top_k", "mode"))(b, POOL, GRID, EXACT, top_k=3)
  prob = np.asarray(expected_occupancy(b))
  first = np.asarray(res.first)
  np.testing.assert_array_equal(np.sort(np.asarray(res.candidates)), np.sort(np.argsort(-first)[:3]))
  p_t = threshold_probs(prob)
  h = bernoulli_entropy(p_t)
  for i, v in enumerate(np.asarray(res.candidates)):
    mask = np.asarray(view_frustum_mask(POOL, v, GRID, EXACT))
    assert mask.sum() > 100
    ent = np.where(mask, 0.0, h)
    ref = [_ref_gain(prob, w, entropy=ent) for w in range(POOL.num_views)]
    assert float(res.second[i]) == pytest.approx(max(ref), rel=1e-4)
    assert int(res.follow_up[i]) == int(np.argmax(ref))
    assert float(res.utility[i]) == pytest.approx(first[v] + max(ref), rel=1e-4)
  assert float(res.value) == pytest.approx(float(np.max(np.asarray(res.utility))))


def test_vpp_exact_mode_and_exclusion():
  b = _observed_belief()
  res = vpp(b, POOL, GRID, IGParams(), top_k=2, mode="exact")
  # looking again from the chosen view after simulating its observation gains less than before
  assert float(res.second[0]) < float(res.first[int(res.candidates[0])]) + float(np.max(np.asarray(res.first)))
  assert np.all(np.isfinite(np.asarray(res.utility)))
  excl = np.zeros(POOL.num_views, bool)
  excl[int(res.best_view)] = True
  res2 = vpp(b, POOL, GRID, IGParams(), top_k=2, mode="exact", exclude=jnp.asarray(excl))
  assert int(res2.best_view) != int(res.best_view)
  with pytest.raises(ValueError, match="mode"):
    vpp(b, POOL, GRID, mode="dream")
  with pytest.raises(ValueError, match="top_k"):
    vpp(b, POOL, GRID, top_k=0)


def test_vpp_and_simulation_check_their_belief_and_view():
  b = _observed_belief()
  occ = np.array(b.occupancy)
  occ[20, 10, 6, 1] = np.nan
  nan = Belief(jnp.asarray(occ), b.semantic)
  with pytest.raises(ValueError, match=r"belief\.occupancy must be finite"):
    vpp(nan, POOL, GRID, EXACT)
  with pytest.raises(ValueError, match=r"belief\.occupancy must be finite"):
    simulate_observation(nan, POOL, 3, GRID)
  with pytest.raises(ValueError, match="exclude must have shape"):
    vpp(b, POOL, GRID, EXACT, exclude=jnp.array([3, 7]))  # indices, not a (V,) mask
  with pytest.raises(ValueError, match=r"view must index one of the pool's 36 views, got 36"):
    simulate_observation(b, POOL, POOL.num_views, GRID)
  with pytest.raises(ValueError, match="view must index"):
    view_frustum_mask(POOL, 40, GRID)
  # valid input: eager and jitted simulation agree (the view is traced under jit: no range check)
  sim = jax.jit(simulate_observation, static_argnames=("grid", "params", "obs_params"))(b, POOL, jnp.int32(3), GRID)
  np.testing.assert_array_equal(np.asarray(sim.occupancy), np.asarray(simulate_observation(b, POOL, 3, GRID).occupancy))
  assert float(jnp.sum(sim.occupancy - b.occupancy)) > 10


# ------------------------------------------------------------------------------------- OIG / DOIG
def _sem_belief(sem):
  return Belief(jnp.ones(sem.shape[:2] + (1, 2)), jnp.asarray(sem, jnp.float32))


def test_entropy_term_sign_and_clip_hand_computed():
  sure = np.array([18.0, 1.0, 1.0])
  flat = np.array([1.0, 1.0, 1.0])
  before = _sem_belief(np.stack([sure, sure])[None])  # 1×2 cells
  after = _sem_belief(np.stack([flat, sure])[None])  # one cell loses certainty
  h_sure = -np.sum(sure / 20 * np.log(sure / 20))
  dh = 2 * h_sure - (np.log(3) + h_sure)  # H(before) − H(after) < 0
  assert float(semantic_entropy(before)) == pytest.approx(2 * h_sure, rel=1e-5)
  p = DOIGParams(zeta_o=0.2, reference_cell=None)  # per cell of the grid
  assert float(entropy_term(before, after, p)) == pytest.approx(0.2 * dh, rel=1e-5)
  # an entropy decrease is not rewarded when one-sided (MEM), but is under the signed Eq. 4
  assert float(entropy_term(after, before, p)) == 0.0
  assert float(entropy_term(after, before, DOIGParams(zeta_o=0.2, one_sided=False, reference_cell=None))) == \
      pytest.approx(-0.2 * dh, rel=1e-5)
  roi = jnp.array([[False, True]])
  assert float(entropy_term(before, after, p, roi=roi)) == 0.0
  # in MEM units (the default) a 2 cm cell is 16 MEM cells of 5 mm; the weight needs the grid
  grid = GridSpec((0.0, 0.0, 0.0), 0.02, (1, 2, 1))
  assert cell_weight(grid, DOIGParams()) == pytest.approx(16.0)
  assert float(entropy_term(before, after, DOIGParams(), grid=grid)) == pytest.approx(16 * 0.2 * dh, rel=1e-5)
  with pytest.raises(ValueError, match="grid"):
    entropy_term(before, after, DOIGParams())


def test_doig_differs_from_oig_exactly_by_cdc():
  world = random_box_world(7, n_objects=6, n_classes=5)
  b = uniform_prior(GRID, 5)
  for v in (0, 12, 30):
    depth, labels = render_depth(world, K, POOL.poses[v], 1)
    b = integrate_observation(b, depth, labels, K, POOL.poses[v], GRID, params=ObservationParams(w_semantic=10.0))
  # candidate post-action beliefs: clear a block of cells (as a grasp would) in three places
  afters = []
  for x0 in (5, 15, 25):
    occ = np.array(b.occupancy)
    sem = np.array(b.semantic)
    occ[x0:x0 + 6, 2:12, :, :] = [1.0, 30.0]
    sem[x0:x0 + 6, 2:12, :] = 1.0
    sem[x0:x0 + 6, 2:12, 0] = 40.0
    afters.append(Belief(jnp.asarray(occ), jnp.asarray(sem)))
  stacked = jax.tree.map(lambda *x: jnp.stack(x), *afters)
  params = DOIGParams(zeta_cdc=0.3, tau_u=0.5)
  scores = jax.jit(doig_batch, static_argnames=("grid", "params", "doig_params"))(b, stacked, POOL, GRID, EXACT, params)
  no_cdc = doig_batch(b, stacked, POOL, GRID, EXACT, DOIGParams(zeta_cdc=0.0, tau_u=0.5))
  np.testing.assert_allclose(np.asarray(scores.oig), np.asarray(no_cdc.doig), rtol=1e-6)
  n_cells = np.array([int(certain_changed_cells(b, a, 0.5).sum()) for a in afters])
  assert n_cells.max() > 0
  w = cell_weight(GRID, params)  # 2 cm cells in MEM's 5 mm cells: 16
  assert w == pytest.approx((GRID.voxel_size / MEM_VOXEL_SIZE) ** 2)
  np.testing.assert_allclose(np.asarray(scores.cdc), 0.3 * w * n_cells, rtol=1e-6)
  np.testing.assert_allclose(np.asarray(scores.oig - scores.doig), 0.3 * w * n_cells, rtol=1e-5, atol=1e-4)
  for i, a in enumerate(afters):  # batched == unbatched
    single = doig(b, a, POOL, GRID, EXACT, params)
    assert float(single.doig) == pytest.approx(float(scores.doig[i]), rel=1e-5)
    assert float(oig(b, a, POOL, GRID, EXACT, params)) == pytest.approx(float(scores.oig[i]), rel=1e-5)
    assert float(cdc_penalty(b, a, params, grid=GRID)) == pytest.approx(0.3 * w * n_cells[i])
    g = np.asarray(all_view_gains(np.asarray(expected_occupancy(a)), POOL, GRID, EXACT))
    assert float(single.view_gain) == pytest.approx(g.max(), rel=1e-5) and int(single.best_view) == int(g.argmax())
  masked = doig_batch(b, stacked, POOL, GRID, EXACT, params, valid=jnp.array([True, False, True]))
  assert np.isneginf(float(masked.doig[1])) and np.isfinite(float(masked.doig[0]))


def test_simulated_observation_returns_at_the_median_termination():
  from msmem_jax.info_gain import expected_return, simulate_observation

  c = np.asarray(GRID.voxel_centers())
  occ = np.ones(GRID.shape + (2,), np.float32)
  occ[..., 1] = 30.0  # known free (p ≈ 0.03 → transparent)
  occ[c[..., 1] > 0.2] = [30.0, 1.0]  # an opaque wall from y = 0.2
  belief = Belief(jnp.asarray(occ), jnp.ones(GRID.shape2d + (3,)))
  v = 14
  o, d, f = POOL.origins[v], POOL.directions[v], POOL.depth_factor[v]
  t = np.asarray(expected_return(np.asarray(expected_occupancy(belief)), o, d, f, GRID))
  # independent: the return is inside the first wall voxel along each ray (brute-force traversal)
  from msmem_jax.testing.reference_numpy import brute_force_traversal
  checked = 0
  for r in range(0, len(t), 2):
    idx, t_in, t_out = brute_force_traversal(np.asarray(o[r], float), np.asarray(d[r], float), GRID.lower,
                                             GRID.voxel_size, GRID.shape, 0.07 / float(f[r]), 1.5 / float(f[r]))
    wall = [k for k, ix in enumerate(idx) if c[tuple(ix)][1] > 0.2]
    if not wall:
      assert np.isnan(t[r])
      continue
    k = wall[0]
    assert t_in[k] - 1e-5 <= t[r] <= t_out[k] + 1e-5
    checked += 1
  assert checked > 20
  after = simulate_observation(belief, POOL, v, GRID)
  gained = np.asarray(after.occupancy) - occ
  assert np.all(gained[..., 0][c[..., 1] <= 0.2] == 0)  # no return before the wall
  assert gained[..., 0][c[..., 1] > 0.2].sum() > 20  # returns on the wall
  assert gained[..., 1][c[..., 1] <= 0.2].sum() > 100  # free space in front of it


def test_doig_entry_points_check_their_beliefs_and_masks():
  b = _observed_belief(views=(0,))
  occ = np.array(b.occupancy)
  occ[5, 5, 5, 0] = np.nan
  nan = Belief(jnp.asarray(occ), b.semantic)
  sem = np.array(b.semantic)
  sem[1, 2, 0] = np.inf
  inf_sem = Belief(b.occupancy, jnp.asarray(sem))
  with pytest.raises(ValueError, match=r"before\.occupancy must be finite"):
    doig(nan, b, POOL, GRID, EXACT)
  with pytest.raises(ValueError, match=r"after\.semantic must be finite"):
    doig(b, inf_sem, POOL, GRID, EXACT)
  with pytest.raises(ValueError, match=r"after\.occupancy must be finite"):
    oig(b, nan, POOL, GRID, EXACT)
  with pytest.raises(ValueError, match=r"after\.semantic must have the shape of before\.semantic"):
    doig(b, uniform_prior(GRID, 3), POOL, GRID, EXACT)
  stack = lambda *bs: jax.tree.map(lambda *x: jnp.stack(x), *bs)
  with pytest.raises(ValueError, match=r"afters\.occupancy must be finite"):
    doig_batch(b, stack(b, nan), POOL, GRID, EXACT)
  with pytest.raises(ValueError, match=r"afters\.semantic must be finite"):
    doig_batch(b, stack(inf_sem, b), POOL, GRID, EXACT)
  with pytest.raises(ValueError, match=r"before\.occupancy must be finite"):
    doig_batch(nan, stack(b, b), POOL, GRID, EXACT)
  with pytest.raises(ValueError, match=r"afters\.semantic must have shape \(2, 40, 20, 5\)"):
    doig_batch(b, stack(uniform_prior(GRID, 3), uniform_prior(GRID, 3)), POOL, GRID, EXACT)
  two = stack(b, b)
  with pytest.raises(ValueError, match="valid must have shape"):
    doig_batch(b, two, POOL, GRID, EXACT, valid=jnp.array([True, False, True]))
  with pytest.raises(ValueError, match="own must have shape"):
    doig_batch(b, two, POOL, GRID, EXACT, own=jnp.zeros((2, 40, 19), bool))
  with pytest.raises(ValueError, match="roi must have shape"):
    doig(b, b, POOL, GRID, EXACT, roi=jnp.ones((40, 1), bool))  # would broadcast over the cells
  with pytest.raises(ValueError, match="exclude must have shape"):
    doig(b, b, POOL, GRID, EXACT, exclude=jnp.zeros((POOL.num_views, 1), bool))
  with pytest.raises(ValueError, match="own must have shape"):
    doig(b, b, POOL, GRID, EXACT, own=jnp.zeros(GRID.shape2d + (1,), bool))
  # valid input: eager and jitted scores agree
  eager = doig_batch(b, two, POOL, GRID, EXACT, valid=jnp.array([True, False]))
  jitted = jax.jit(doig_batch, static_argnames=("grid", "params", "doig_params"))(
      b, two, POOL, GRID, EXACT, valid=jnp.array([True, False]))
  np.testing.assert_allclose(np.asarray(jitted.oig), np.asarray(eager.oig), rtol=1e-6)
  assert np.isfinite(float(eager.doig[0])) and np.isneginf(float(eager.doig[1]))
