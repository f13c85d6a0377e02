"""The observation CNABU σ_o (`msmem_jax.models.cnabu`) and its observation encoding (`models.observation`)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from msmem_jax.belief import Belief, uniform_prior
from msmem_jax.geometry import GridSpec, ViewPool
from msmem_jax.geometry.camera import Intrinsics, look_at
from msmem_jax.models.cnabu import (CNABUConfig, LearnedPredictor, ObservationCNABU, count_params, learned_predictor,
                                    normalize_evidence, pack_heights, unpack_heights)
from msmem_jax.models.observation import EncodingConfig, encode_observation, propagate_columns
from msmem_jax.planner import Candidates, DecideParams, GeometricPredictor, GraspCandidates, agent, mmas
from msmem_jax.push import PushCandidates
from msmem_jax.testing.reference_numpy import brute_force_traversal
from msmem_jax.testing.synthetic import random_box_world, render_depth

GRID = GridSpec.preset("tiny")  # 40 × 20 × 13, 2 cm
ODD = GridSpec((-0.37, 0.0, 0.0), 0.02, (37, 21, 11))
C = 6
INTR = Intrinsics.from_fov(58.0, 64, 48)
POSE = np.asarray(look_at((0.05, -0.30, 0.20), (0.0, 0.25, 0.06)), np.float64)
EPS1 = np.float32(1.0) + np.float32(1e-3)
#: integrate_rays marks the voxel 1 % of a voxel behind a return (belief.ObservationParams.w_occupied)
NUDGE = 0.01
#: metres: ray events this close to a voxel face count as ambiguous (float32 vs float64)
TOL = 1e-5


def _config(grid=GRID, **kw):
  return CNABUConfig.preset("tiny", grid=grid, **{"n_classes": C, **kw})


@functools.partial(jax.jit, static_argnums=0)
def _forward_jit(graphdef, state, *inputs):
  return nnx.merge(graphdef, state)(*inputs)


def _forward(module, *inputs):
  """``module(*inputs)``, jitted (eager NNX calls compile op by op: slow on a CPU)."""
  graphdef, state = nnx.split(module)
  return _forward_jit(graphdef, state, *inputs)


def _random_inputs(key, b, grid, n_classes=C):
  nx, ny, nz = grid.shape
  k = jax.random.split(key, 5)
  occ = 1.0 + 60.0 * jax.random.uniform(k[0], (b, nx, ny, nz, 2))
  u = jax.random.uniform(k[1], (b, nx, ny, nz))
  occupied, free = u < 0.2, u > 0.6
  sem = 1.0 + 30.0 * jax.random.uniform(k[2], (b, nx, ny, n_classes))
  cls = jax.nn.one_hot(jax.random.randint(k[3], (b, nx, ny), 0, n_classes + 1), n_classes + 1)
  return occ, occupied, free, sem, cls


# ------------------------------------------------------------------------------- observation encoding
def _reference_direct(depth, labels, intr, pose, grid, n_classes, stride):
  """Brute-force float64 masks and one-hot (no propagation) and the voxels / cells that are ambiguous."""
  rows, cols = intr.ray_grid_shape(stride)
  u = np.arange(cols) * stride + stride // 2 + 0.5
  v = np.arange(rows) * stride + stride // 2 + 0.5
  uu, vv = np.meshgrid(u, v)
  dcam = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], -1).reshape(-1, 3)
  norm = np.linalg.norm(dcam, axis=-1)
  dirs = (dcam / norm[:, None]) @ pose[:3, :3].T
  origin = pose[:3, 3]
  d = np.asarray(depth, np.float64)[stride // 2::stride, stride // 2::stride][:rows, :cols].reshape(-1)
  lab = np.asarray(labels)[stride // 2::stride, stride // 2::stride][:rows, :cols].reshape(-1)
  shape, vs, lower = np.asarray(grid.shape), grid.voxel_size, grid.lower
  nx, ny, nz = grid.shape
  occ = np.zeros(grid.shape, bool)
  free = np.zeros(grid.shape, bool)
  amb = np.zeros(grid.shape, bool)
  best = -np.ones((nx, ny), int)
  amb_cell = np.zeros((nx, ny), bool)
  for r in range(d.size):
    if not (np.isfinite(d[r]) and 0.07 <= d[r] <= 1.5):
      continue
    length = d[r] * norm[r]
    idx, t_in, t_out = brute_force_traversal(origin, dirs[r], lower, vs, shape)
    limit = length + 0.5 * NUDGE * vs
    passes = t_out <= limit
    for ijk in idx[passes]:
      free[tuple(ijk)] = True
    near = (np.abs(t_out - limit) < TOL) | ((t_out - t_in < TOL) & (t_in < limit + TOL))
    for ijk in idx[near]:
      amb[tuple(ijk)] = True
    p = origin + (length + NUDGE * vs) * dirs[r]
    rel = (p - lower) / vs
    ijk = np.floor(rel).astype(int)
    close = np.min(np.abs(rel - np.round(rel))) * vs < TOL
    if np.all((ijk >= 0) & (ijk < shape)):
      occ[tuple(ijk)] = True
      amb[tuple(ijk)] |= close
    if 0 <= ijk[0] < nx and 0 <= ijk[1] < ny and 0 <= lab[r] < n_classes:
      key = (lab[r] > 0) * nz * n_classes + np.clip(ijk[2], 0, nz - 1) * n_classes + lab[r]
      best[ijk[0], ijk[1]] = max(best[ijk[0], ijk[1]], key)
      amb_cell[ijk[0], ijk[1]] |= close
  free &= ~occ
  onehot = np.zeros((nx, ny, n_classes + 1), np.float32)
  seen = best >= 0
  onehot[seen, best[seen] % n_classes] = 1.0
  onehot[~seen, n_classes] = 1.0
  return occ, free, onehot, amb, amb_cell


def _reference_propagation(occ, free, grid, cfg: EncodingConfig):
  """MEM's column propagation, voxel by voxel."""
  nx, ny, nz = occ.shape
  out_o, out_f = occ.copy(), free.copy()
  for i in range(nx):
    for j in range(ny):
      for k in range(nz):
        up = cfg.propagate_free_up and free[i, j, :k + 1].any()
        down = False
        if cfg.propagate_occupied_down:
          for kk in range(k, nz):
            centre = (kk + 0.5) * grid.voxel_size
            seed = cfg.fill_below_height is None or centre <= cfg.fill_below_height
            down |= bool(occ[i, j, kk] and seed)
        out_o[i, j, k] = occ[i, j, k] or (down and not free[i, j, k] and not up)
        out_f[i, j, k] = free[i, j, k] or (up and not occ[i, j, k] and not down)
  return out_o, out_f


@functools.partial(jax.jit, static_argnums=(2, 3))
def _encode_direct_and_propagated(depth, labels, stride, config):
  direct = EncodingConfig(propagate_free_up=False, propagate_occupied_down=False, observation=config.observation)
  enc = encode_observation(depth, labels, INTR, POSE, GRID, C, stride, direct)
  return enc, encode_observation(depth, labels, INTR, POSE, GRID, C, stride, config)


@pytest.fixture(scope="module")
def view():
  world = random_box_world(3, n_objects=6, n_classes=C)
  depth, labels = render_depth(world, INTR, jnp.asarray(POSE, jnp.float32))
  return np.asarray(depth), np.asarray(labels)


@pytest.mark.parametrize("stride", [1, 2])
def test_encoding_matches_a_brute_force_numpy_reference(view, stride):
  depth, labels = view
  occ_r, free_r, onehot_r, amb, amb_cell = _reference_direct(depth, labels, INTR, POSE, GRID, C, stride)
  assert occ_r.sum() > 50 and free_r.sum() > 500 and onehot_r[..., 1:C].sum() > 10  # the view sees objects
  assert amb.sum() <= 0.005 * amb.size and amb_cell.sum() <= 2
  cfg = EncodingConfig()  # MEM's propagation
  enc, prop = _encode_direct_and_propagated(depth, labels, stride, cfg)
  ok = ~amb
  np.testing.assert_array_equal(np.asarray(enc.occupied)[ok], occ_r[ok])
  np.testing.assert_array_equal(np.asarray(enc.free)[ok], free_r[ok])
  np.testing.assert_array_equal(np.asarray(enc.classes)[~amb_cell], onehot_r[~amb_cell])
  # MEM's propagation (the default config) vs the reference's propagation of the reference masks, in columns
  # without an ambiguous voxel
  occ_p, free_p = _reference_propagation(occ_r, free_r, GRID, cfg)
  col = ~amb.any(-1)
  np.testing.assert_array_equal(np.asarray(prop.occupied)[col], occ_p[col])
  np.testing.assert_array_equal(np.asarray(prop.free)[col], free_p[col])
  assert occ_p.sum() > occ_r.sum() and free_p.sum() > free_r.sum()  # propagation did something
  assert not np.any(np.asarray(prop.occupied) & np.asarray(prop.free))
  np.testing.assert_array_equal(np.asarray(prop.classes), np.asarray(enc.classes))
  np.testing.assert_array_equal(np.asarray(prop.classes).sum(-1), 1.0)


def test_column_propagation_by_hand():
  grid = GridSpec((0.0, 0.0, 0.0), 0.03, (1, 1, 10))  # centres 0.015, 0.045, …, 0.285
  occ = np.zeros((1, 1, 10), bool)
  free = np.zeros((1, 1, 10), bool)
  free[..., 1] = True  # a free voxel low in the column …
  occ[..., 5] = True  # … an object surface above it (an overhang) …
  occ[..., 9] = True  # … and a ceiling hit at 0.285 m, above fill_below_height = 0.24
  o, f = propagate_columns(occ, free, grid, EncodingConfig())
  #                 k: 0  1  2  3  4  5  6  7  8  9
  np.testing.assert_array_equal(np.asarray(o)[0, 0], [1, 0, 0, 0, 0, 1, 0, 0, 0, 1])
  np.testing.assert_array_equal(np.asarray(f)[0, 0], [0, 1, 0, 0, 0, 0, 1, 1, 1, 0])
  o, f = propagate_columns(occ, free, grid, EncodingConfig(fill_below_height=None, propagate_free_up=False))
  np.testing.assert_array_equal(np.asarray(o)[0, 0], [1, 0, 1, 1, 1, 1, 1, 1, 1, 1])
  np.testing.assert_array_equal(np.asarray(f)[0, 0], free[0, 0])
  o, f = propagate_columns(occ, free, grid, EncodingConfig(propagate_free_up=False, propagate_occupied_down=False))
  np.testing.assert_array_equal(np.asarray(o), occ)
  np.testing.assert_array_equal(np.asarray(f), free)


# ----------------------------------------------------------------------------------------- network
@pytest.mark.parametrize("grid,head", [(GRID, "shared"), (ODD, "unet")])
def test_output_shapes_and_evidence_floor(grid, head):
  cfg = _config(grid, semantic_head=head)
  m = ObservationCNABU(cfg, rngs=nnx.Rngs(0))
  inputs = _random_inputs(jax.random.key(1), 2, grid)
  occ, sem = _forward(m, *inputs)
  nx, ny, nz = grid.shape
  assert occ.shape == (2, nx, ny, nz, 2) and sem.shape == (2, nx, ny, C)
  for x in (occ, sem):
    x = np.asarray(x)
    assert np.all(np.isfinite(x)) and np.all(x >= EPS1)
  if grid is ODD:  # batch members are independent: example 1 alone gives the same output
    occ1, sem1 = _forward(m, *(a[1] for a in inputs))
    np.testing.assert_allclose(np.asarray(occ1), np.asarray(occ[1]), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(sem1), np.asarray(sem[1]), rtol=1e-5, atol=1e-5)


def test_relu_evidence_and_group_norm_keep_the_floor():
  cfg = _config(ODD, evidence_activation="relu", norm="group", norm_groups=4)
  occ, sem = _forward(ObservationCNABU(cfg, rngs=nnx.Rngs(2)), *_random_inputs(jax.random.key(3), 1, ODD))
  for x in (np.asarray(occ), np.asarray(sem)):
    assert np.all(np.isfinite(x)) and np.all(x >= EPS1) and np.any(x == EPS1)  # ReLU clips: exactly 1 + ε


def test_height_as_channels_packing_by_hand():
  nx, ny, nz, k = 3, 2, 4, 2
  i, j, z, c = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), np.arange(k), indexing="ij")
  x = (1000 * i + 100 * j + 10 * z + c).astype(np.float32)  # a per-voxel pattern
  packed = np.asarray(pack_heights(x[None]))[0]
  assert packed.shape == (nx, ny, nz * k)
  for zz in range(nz):
    for cc in range(k):
      np.testing.assert_array_equal(packed[..., zz * k + cc], 1000 * i[..., 0, 0] + 100 * j[..., 0, 0] + 10 * zz + cc)
  np.testing.assert_array_equal(np.asarray(unpack_heights(packed, k)), x)
  np.testing.assert_array_equal(np.asarray(unpack_heights(pack_heights(x), k)), x)


def test_network_input_and_output_channel_layout():
  cfg = _config(ODD)
  m = ObservationCNABU(cfg, rngs=nnx.Rngs(0))
  occ, occupied, free, sem, cls = _random_inputs(jax.random.key(4), 1, ODD)
  nz = cfg.nz
  x = np.asarray(m.inputs(occ, occupied, free, sem, cls))
  assert x.shape[-1] == cfg.in_features == 4 * nz + 2 * C + 1
  z = 7
  np.testing.assert_allclose(x[..., 2 * z], np.asarray(normalize_evidence(occ[..., z, 0], 50.0)), atol=1e-6)  # α
  np.testing.assert_allclose(x[..., 2 * z + 1], np.asarray(normalize_evidence(occ[..., z, 1], 50.0)), atol=1e-6)
  np.testing.assert_array_equal(x[..., 2 * nz + z], np.where(np.asarray(occupied[..., z]), 1.0, -1.0))
  np.testing.assert_array_equal(x[..., 3 * nz + z], np.where(np.asarray(free[..., z]), 1.0, -1.0))
  np.testing.assert_allclose(x[..., 4 * nz:4 * nz + C], np.asarray(normalize_evidence(sem, 50.0)), atol=1e-6)
  np.testing.assert_array_equal(x[..., 4 * nz + C:], np.asarray(cls))
  assert x.min() >= -1.0 and x.max() <= 1.0
  # the output: a zero head kernel leaves its bias, a known per-channel pattern, in every cell
  head = m.trunk.head
  head.kernel[...] = jnp.zeros_like(head.kernel[...])
  bias = jnp.linspace(-3.0, 3.0, 2 * nz + C)
  head.bias[...] = bias
  o, s = _forward(m, occ, occupied, free, sem, cls)
  want = jax.nn.softplus(bias) + 1.0 + 1e-3
  for zz in range(nz):
    for cc in range(2):
      np.testing.assert_allclose(np.asarray(o[..., zz, cc]), float(want[2 * zz + cc]), rtol=1e-6)
  np.testing.assert_allclose(np.asarray(s), np.broadcast_to(np.asarray(want[2 * nz:]), s.shape), rtol=1e-6)


def test_every_parameter_gets_a_gradient():
  grid = GridSpec((0.0, 0.0, 0.0), 0.02, (10, 7, 5))
  # the second semantic U-Net: both U-Nets' parameters (the shared head is the trunk's head conv, wider)
  m = ObservationCNABU(_config(grid, semantic_head="unet", input_skip=True), rngs=nnx.Rngs(0))
  assert hasattr(m, "trunk_skip") and hasattr(m, "semantic_skip")
  graphdef, params = nnx.split(m, nnx.Param)
  inputs = _random_inputs(jax.random.key(5), 2, grid)
  k1, k2 = jax.random.split(jax.random.key(6))
  w_occ = jax.random.normal(k1, (2,) + grid.shape + (2,))
  w_sem = jax.random.normal(k2, (2,) + grid.shape2d + (C,))

  def loss(p):
    occ, sem = nnx.merge(graphdef, p)(*inputs)
    return jnp.sum(w_occ * jnp.log(occ)) + jnp.sum(w_sem * jnp.log(sem))

  grads = jax.jit(jax.grad(loss))(params)
  flat = jax.tree_util.tree_leaves_with_path(grads)
  assert len(flat) == len(jax.tree.leaves(params)) > 10
  dead = [jax.tree_util.keystr(path) for path, g in flat if not (np.all(np.isfinite(g)) and np.any(g != 0))]
  assert not dead, f"parameters without gradient: {dead}"


# ------------------------------------------------------------------------------------------ configs
def test_presets_and_config_validation():
  sizes = {}
  for name in ("tiny", "small", "paper"):
    cfg = CNABUConfig.preset(name)
    grid = GridSpec.preset(name)
    assert cfg.nz == grid.shape[2] and cfg.n_classes == 15
    assert cfg.semantic_slice == int(np.floor(0.05 / grid.voxel_size + 1e-9))
    sizes[name] = count_params(nnx.eval_shape(lambda: ObservationCNABU(cfg, rngs=nnx.Rngs(0))))
  assert sizes["tiny"] < sizes["small"] < 400_000 < 5_000_000 < sizes["paper"]
  assert CNABUConfig.preset("paper").semantic_head == "unet"
  assert hash(CNABUConfig.preset("tiny")) == hash(CNABUConfig.preset("tiny"))
  for bad, match in ((dict(semantic_head="mlp"), "semantic_head"), (dict(semantic_slice=13), "semantic_slice"),
                     (dict(norm="batch"), "norm"), (dict(norm="group", norm_groups=5), "norm_groups"),
                     (dict(widths=()), "widths"), (dict(max_alpha=1.0), "max_alpha"), (dict(epsilon=0.0), "epsilon"),
                     (dict(evidence_activation="exp"), "evidence_activation")):
    with pytest.raises(ValueError, match=match):
      dataclasses.replace(CNABUConfig.preset("tiny"), **bad)
  with pytest.raises(ValueError, match="unknown CNABU preset"):
    CNABUConfig.preset("huge")
  m = ObservationCNABU(_config(), rngs=nnx.Rngs(0))
  occ, occupied, free, sem, cls = _random_inputs(jax.random.key(0), 1, GRID)
  with pytest.raises(ValueError, match="classes"):
    m(occ, occupied, free, sem, cls[..., :C])
  with pytest.raises(ValueError, match="nz"):
    m.observe(uniform_prior(ODD, C), np.ones((48, 64)), np.zeros((48, 64), int), INTR, POSE, ODD)
  with pytest.raises(ValueError, match="ObservationCNABU"):
    learned_predictor(nnx.Linear(2, 2, rngs=nnx.Rngs(0)))


# -------------------------------------------------------------------------------- in the planner
def _wall_belief():
  centers = np.asarray(GRID.voxel_centers())
  y = centers[..., 1]
  occ = np.ones(GRID.shape + (2,), np.float32)
  occ[y < 0.10] = [1.0, 40.0]
  occ[(y >= 0.10) & (y < 0.14)] = [40.0, 1.0]
  sem = np.ones(GRID.shape2d + (C,), np.float32)
  sem[(y[..., 0] >= 0.10) & (y[..., 0] < 0.14), 1] = 60.0
  return Belief(jnp.asarray(occ), jnp.asarray(sem)), centers


def _candidates(centers):
  start, end = np.array([[0.0, 0.04]]), np.array([[0.0, 0.20]])
  pc = PushCandidates.create(start, end, 0.06, capacity=2)
  swept = np.zeros((2,) + GRID.shape, bool)
  x, y, z = centers[..., 0], centers[..., 1], centers[..., 2]
  swept[0] = (np.abs(x) < 0.03) & (y < 0.20) & (z > 0.03) & (z < 0.09)
  gc = GraspCandidates.empty(2, GRID)
  gsw = np.zeros((2,) + GRID.shape, bool)
  gsw[0] = (np.abs(x) < 0.05) & (y < 0.10) & (np.abs(z - 0.1) < 0.03)
  gc = gc.replace(center_xy=jnp.asarray([[0.0, 0.12], [0.0, 0.0]], jnp.float32), valid=jnp.asarray([True, False]),
                  swept=jnp.asarray(gsw))
  return Candidates.create(pc, jnp.asarray(swept), gc)


def test_learned_predictor_weights_are_traced_in_the_planner(view):
  pred, params_a = learned_predictor(ObservationCNABU(_config(), rngs=nnx.Rngs(0)))
  pred_b, params_b = learned_predictor(ObservationCNABU(_config(), rngs=nnx.Rngs(1)))
  assert isinstance(pred, LearnedPredictor) and pred == pred_b and hash(pred) == hash(pred_b)
  belief, centers = _wall_belief()
  cands = _candidates(centers)
  pool = ViewPool.default(stride=40)
  dp = DecideParams(batch_size=1)
  decide_jit = jax.jit(mmas.decide, static_argnames=("grid", "predictor", "params"))
  t0 = mmas.trace_count()
  d_a = decide_jit(belief, cands, pool, GRID, predictor=pred, params=dp, predictor_params=params_a)
  d_b = decide_jit(belief, cands, pool, GRID, predictor=pred, params=dp, predictor_params=params_b)
  assert mmas.trace_count() - t0 == 1  # new weights, the same compiled decide
  # decide scores pushes and grasps only, and σ_p / σ_g are still the geometric ones: same decision as theirs
  d_g = decide_jit(belief, cands, pool, GRID, predictor=GeometricPredictor(), params=dp)
  for d in (d_a, d_b):
    for f in ("push_utility", "grasp_utility"):
      np.testing.assert_allclose(np.asarray(getattr(d, f)), np.asarray(getattr(d_g, f)), rtol=1e-5, atol=1e-5)
    assert int(d.skill) == int(d_g.skill) and int(d.index) == int(d_g.index)

  # σ_o, where the weights act: the agent's update step, jitted once for both weight states
  depth, labels = view
  config = agent.AgentConfig(grid=GRID, intrinsics=INTR, obs_stride=1, predictor=pred, n_classes=C)
  traces = [0]

  def update(state, action, obs, params):
    traces[0] += 1
    return agent.update(state, action, obs, agent.AgentParams(predictor=params), config, manipulate=False)

  update_jit = jax.jit(update)
  state = agent.init_state(config, pool.num_views)
  action = agent.view_action(0, config)
  obs = agent.Observation(jnp.asarray(depth), jnp.asarray(labels, jnp.int32), jnp.asarray(POSE, jnp.float32),
                          jnp.asarray(False))
  s_a = update_jit(state, action, obs, params_a)
  s_b = update_jit(state, action, obs, params_b)
  assert traces[0] == 1
  assert np.max(np.abs(np.asarray(s_a.belief.occupancy) - np.asarray(s_b.belief.occupancy))) > 1e-2
  assert np.max(np.abs(np.asarray(s_a.belief.semantic) - np.asarray(s_b.belief.semantic))) > 1e-2
  # σ_o is the network fed with the view's encoding
  module_a = pred.module(params_a)
  enc = _encode_direct_and_propagated(depth, labels, 1, module_a.config.encoding)[1]
  occ, sem = _forward(module_a, state.belief.occupancy, enc.occupied, enc.free, state.belief.semantic, enc.classes)
  np.testing.assert_allclose(np.asarray(s_a.belief.occupancy), np.asarray(occ), rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(np.asarray(s_a.belief.semantic), np.asarray(sem), rtol=1e-4, atol=1e-4)
  assert bool(s_a.visited[0])
  with pytest.raises(ValueError, match="predictor_params"):  # the weights are required
    pred.observe(None, state.belief, depth, labels, INTR, POSE, GRID)


def test_input_skip_is_a_linear_path_from_the_input_to_the_head():
  """With the U-Net's head zeroed, the pre-activation is the 1×1 skip of the normalised input: checked against
  numpy (softplus(x · W) + 1 + ε per cell), for the shared head's occupancy and semantic channels."""
  cfg = _config(ODD, input_skip=True)
  m = ObservationCNABU(cfg, rngs=nnx.Rngs(2))
  m.trunk.head.kernel[...] = jnp.zeros_like(m.trunk.head.kernel[...])
  m.trunk.head.bias[...] = jnp.zeros_like(m.trunk.head.bias[...])
  inputs = _random_inputs(jax.random.key(8), 1, ODD)
  o, s = _forward(m, *inputs)
  x = np.asarray(m.inputs(*inputs), np.float64)
  w = np.asarray(m.trunk_skip.kernel[...], np.float64)[0, 0]  # (in, out)
  pre = x @ w
  want = np.log1p(np.exp(pre)) + 1.0 + 1e-3
  nz = cfg.nz
  np.testing.assert_allclose(np.asarray(o).reshape(o.shape[:3] + (2 * nz,)), want[..., :2 * nz], rtol=2e-5)
  np.testing.assert_allclose(np.asarray(s), want[..., 2 * nz:], rtol=2e-5)
  # an old checkpoint's config (no input_skip field) rebuilds the network without the path
  old = {k: v for k, v in _config(ODD).to_dict().items() if k != "input_skip"}
  assert CNABUConfig.from_dict(old).input_skip is False
  with pytest.raises(ValueError, match="input_skip"):
    _config(ODD, input_skip=1)
