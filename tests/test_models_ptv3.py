"""The PTv3 backbone (`msmem_jax.models.ptv3`): its size against the reference architecture's count, and the
properties its layers must keep on padded point sets — padded points change nothing, the output follows a
permutation of the input points, gradients are finite, and new weights reuse the compiled forward pass."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from msmem_jax.models.ptv3 import PTv3, PTv3Config, parameter_count

CFG = PTv3Config.cpu()
B, N, SIDE = 2, 260, 24


@pytest.fixture(scope="module")
def model():
  return PTv3(CFG, rngs=nnx.Rngs(0))


def _points(seed, n=N):
  rng = np.random.default_rng(seed)
  cells = np.stack([rng.choice(SIDE ** 3, n, replace=False) for _ in range(B)])  # one point per voxel
  g = np.stack(np.unravel_index(cells, (SIDE,) * 3), -1).astype(np.int32)
  f = rng.normal(size=(B, n, CFG.in_features)).astype(np.float32)
  v = rng.random((B, n)) < 0.85
  return g, f, v


_forward = nnx.jit(lambda m, g, f, v: m(g, f, v))


def test_the_paper_configuration_has_the_reference_size():
  """46.17 M parameters, the count of the reference architecture (PTv3 v3m1, ScanNet widths)."""
  m = nnx.eval_shape(lambda: PTv3(PTv3Config.paper(), rngs=nnx.Rngs(0)))
  assert parameter_count(m) == pytest.approx(46.17e6, rel=5e-3)
  assert parameter_count(nnx.eval_shape(lambda: PTv3(CFG, rngs=nnx.Rngs(0)))) < 1e6


def test_padded_points_change_nothing(model):
  g, f, v = _points(1)
  out = np.asarray(_forward(model, g, f, v))
  assert out.shape == (B, N, CFG.out_features) and np.isfinite(out).all()
  assert np.all(out[~v] == 0)
  rng = np.random.default_rng(9)
  g2, f2 = g.copy(), f.copy()
  g2[~v] = rng.integers(0, SIDE, (int((~v).sum()), 3))  # anything at the padded rows
  f2[~v] = rng.normal(size=(int((~v).sum()), CFG.in_features)) * 100
  out2 = np.asarray(_forward(model, g2, f2, v))
  np.testing.assert_allclose(out2[v], out[v], rtol=1e-5, atol=1e-5)


def test_output_follows_a_permutation_of_the_points(model):
  g, f, v = _points(2)
  out = np.asarray(_forward(model, g, f, v))
  perm = np.random.default_rng(3).permutation(N)
  outp = np.asarray(_forward(model, g[:, perm], f[:, perm], v[:, perm]))
  np.testing.assert_allclose(outp, out[:, perm], rtol=1e-4, atol=1e-5)


def test_gradients_are_finite_and_weights_are_traced(model):
  g, f, v = _points(4)
  graph, params = nnx.split(model)
  traces = []

  @jax.jit
  def loss(params, g, f, v):
    traces.append(1)
    out = nnx.merge(graph, params)(g, f, v)
    return jnp.sum(jnp.where(v[..., None], out, 0.0) ** 2)

  grads = jax.grad(loss)(params, g, f, v)
  leaves = jax.tree.leaves(grads)
  assert leaves and all(np.isfinite(np.asarray(x)).all() for x in leaves)
  assert sum(float(jnp.abs(x).sum()) > 0 for x in leaves) >= 0.9 * len(leaves)  # every layer gets a gradient
  other = nnx.state(PTv3(CFG, rngs=nnx.Rngs(1)))
  a, b = loss(params, g, f, v), loss(other, g, f, v)
  n_traces = len(traces)
  loss(other, g, f, v)
  assert len(traces) == n_traces and float(a) != float(b)  # new weights: the same compiled program


def test_bad_configurations():
  with pytest.raises(ValueError, match="decoder"):
    PTv3Config(dec_depths=(1,), dec_channels=(32,), dec_heads=(2,))
  with pytest.raises(ValueError, match="multiple of heads"):
    PTv3Config(enc_channels=(16, 33, 64))
  with pytest.raises(ValueError, match="odd"):
    PTv3Config(cpe_kernel=4)
  with pytest.raises(ValueError, match="PTv3Config"):
    PTv3(dict(), rngs=nnx.Rngs(0))


def _surface_points(seed, n=N):
  """Voxels on the faces of a few boxes (what FPP hands FE-vMF: object surfaces), one point per voxel."""
  rng = np.random.default_rng(seed)
  clouds = []
  for _ in range(B):
    occ = np.zeros((SIDE,) * 3, bool)
    for _ in range(4):
      lo = rng.integers(0, SIDE - 8, 3)
      hi = lo + rng.integers(4, 8, 3)
      occ[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = True
    inner = np.zeros_like(occ)
    inner[1:-1, 1:-1, 1:-1] = (occ[1:-1, 1:-1, 1:-1] & occ[:-2, 1:-1, 1:-1] & occ[2:, 1:-1, 1:-1] & occ[1:-1, :-2, 1:-1]
                               & occ[1:-1, 2:, 1:-1] & occ[1:-1, 1:-1, :-2] & occ[1:-1, 1:-1, 2:])
    cells = np.argwhere(occ & ~inner)
    clouds.append(cells[rng.choice(len(cells), n, replace=len(cells) < n)])
  g = np.stack(clouds).astype(np.int32)
  f = rng.normal(size=(B, n, CFG.in_features)).astype(np.float32)
  v = np.ones((B, n), bool)
  for b in range(B):  # a duplicated voxel stays valid once
    _, first = np.unique(g[b], axis=0, return_index=True)
    v[b] = np.isin(np.arange(n), first)
  return g, f, v


def test_pool_fraction_gives_the_same_output_when_the_parents_fit(model):
  """Fewer rows at the coarse levels change nothing while every parent fits; too few are reported."""
  import dataclasses
  g, f, v = _surface_points(6)
  full = np.asarray(_forward(model, g, f, v))
  half = PTv3(dataclasses.replace(CFG, pool_fraction=0.5), rngs=nnx.Rngs(0))
  nnx.update(half, nnx.state(model))
  out, overflow = nnx.jit(lambda m, g, f, v: m(g, f, v, return_overflow=True))(half, g, f, v)
  assert not np.any(np.asarray(overflow))
  np.testing.assert_allclose(np.asarray(out), full, rtol=1e-5, atol=1e-5)
  tight = PTv3(dataclasses.replace(CFG, pool_fraction=0.02), rngs=nnx.Rngs(0))
  _, overflow = nnx.jit(lambda m, g, f, v: m(g, f, v, return_overflow=True))(tight, g, f, v)
  assert np.all(np.asarray(overflow))
  with pytest.raises(ValueError, match="pool_fraction"):
    PTv3Config(pool_fraction=1.5)
