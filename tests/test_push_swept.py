"""Push swept volumes: the JAX separable rasteriser against the host reference (the simulator's own
`rasterize_gripper` on the path samples) and against the swept volume `sim.skills.execute_push` records."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax.geometry.grid import GridSpec
from msmem_jax.push import PushCandidates
from msmem_jax import robot as R
from msmem_jax.push import swept as W
from msmem_jax.sim import physics as P
from msmem_jax.sim import skills as S
from msmem_jax.sim.library import default_library
from msmem_jax.sim.types import Scene, ShelfSpec

SMALL = GridSpec.preset("small")
#: an odd grid: shifted origin, voxel size that is not a divisor of the shelf
ODD = GridSpec((-0.33, -0.07, 0.004), 0.0073, (80, 60, 30))
_push_swept_volumes = jax.jit(W.push_swept_volumes, static_argnames=("grid", "shelf", "gripper", "config"))


def random_pushes(seed, n):
  rng = np.random.default_rng(seed)
  s = rng.uniform([-0.3, 0.0], [0.3, 0.3], (n, 2))
  e = np.clip(s + rng.uniform(-0.15, 0.2, (n, 2)), [-0.35, 0.0], [0.35, 0.38])
  h = rng.uniform(0.02, 0.12, n)
  return s, e, h


@pytest.mark.parametrize("approach", ["above", "front"])
@pytest.mark.parametrize("grid", [SMALL, ODD], ids=["small", "odd"])
def test_jax_matches_host_reference(approach, grid):
  cfg = S.SkillConfig(push_approach=approach)
  s, e, h = random_pushes(0 if approach == "above" else 1, 4)
  s[0], e[0] = (0.05, 0.1), (0.05, 0.1)  # zero-length push
  vol = np.asarray(_push_swept_volumes(grid, s, e, h, config=cfg))
  assert vol.shape == (4,) + grid.shape and vol.dtype == bool
  for k in range(4):
    ref = W.push_swept_volume_reference(grid, s[k], e[k], h[k], config=cfg)
    assert ref.sum() > 100
    np.testing.assert_array_equal(vol[k], ref)


def test_discrete_min_brute_force():
  rng = np.random.default_rng(2)
  for trial in range(20):
    m = int(rng.integers(1, 4))
    d = rng.normal(size=m) * (rng.random(m) < 0.8)
    h = rng.uniform(0, 0.5, m)
    n = float(rng.integers(1, 40))
    deltas = [rng.normal(size=(50,)) for _ in range(m)]
    got = np.asarray(W._discrete_min([jnp.asarray(x, jnp.float32) for x in deltas], [jnp.float32(x) for x in d],
                                     [jnp.float32(x) for x in h], jnp.float32(n)))
    u = np.arange(int(n) + 1) / n
    f = sum(np.maximum(np.abs(x[:, None] - u[None] * di) - hi, 0) ** 2 for x, di, hi in zip(deltas, d, h))
    np.testing.assert_allclose(got, f.min(1), rtol=1e-4, atol=1e-6)


def test_path_samples_spacing():
  for vs in (0.01, 0.005, 0.02):
    p = W.push_path_samples((0.1, 0.1), (0.2, 0.3), 0.06, vs)
    gaps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert gaps.max() <= 0.5 * min(vs, R.MAX_SAMPLE_SPACING) + 1e-12
    wp = R.push_waypoints((0.1, 0.1), (0.2, 0.3), 0.06)
    tip = np.array([0.0, 0.019, 0.0])  # grasp origin → fingertip (pads 38 mm long, pointing +y)
    np.testing.assert_allclose(wp[2] + tip, [0.1, 0.1, 0.06], atol=1e-12)
    np.testing.assert_allclose(wp[3] + tip, [0.2, 0.3, 0.06], atol=1e-12)
    assert wp[0, 1] < ShelfSpec().interior_lower[1] and wp[-1, 1] < ShelfSpec().interior_lower[1]


@pytest.mark.parametrize("approach", ["above", "front"])
def test_matches_simulator_swept_volume(approach):
  lib = default_library()
  can = lib.by_name("tomato_soup_can")
  cls = np.array([can.class_id, 0], np.int32)
  pos = np.array([[0.1, 0.22, can.half_extents[2] + 5e-4], [0, 0, 0]])
  scene = Scene(jnp.asarray(cls), jnp.asarray(pos, jnp.float32), jnp.asarray(np.tile([1.0, 0, 0, 0], (2, 1)),
                jnp.float32), jnp.asarray([True, False]))
  state, report = P.settle(P.init_state(scene), 0.3)
  assert report.ok.all()
  cfg = S.SkillConfig(push_approach=approach)
  starts = np.array([[0.1, 0.12], [-0.2, 0.05]])
  ends = np.array([[0.13, 0.30], [-0.05, 0.15]])
  heights = np.array([0.05, 0.08])
  r = S.execute_push(state, starts, ends, heights, config=cfg, grid=SMALL, warn=False)
  assert r.moved[0, 0]  # the push really ran into the can
  w = state.world
  vol = np.asarray(_push_swept_volumes(SMALL, starts, ends, heights, w.shelf, w.config.gripper, cfg))
  for k in range(2):
    sim = r.swept[k]
    assert sim.sum() > 500
    # the simulator rasterises at its recorded finger opening (≈ 1e-5 m off closed): allow a handful
    # of boundary voxels, none in practice
    assert (sim ^ vol[k]).sum() <= 3, (sim.sum(), vol[k].sum(), (sim ^ vol[k]).sum())


def test_batched_candidates_padding_and_single_compile():
  s, e, h = random_pushes(3, 3)
  c = PushCandidates.create(s, e, h, valid=[True, False, True], capacity=5)
  traces = []

  def fn(cands):
    traces.append(1)
    return W.push_swept_volumes_for(cands, SMALL)

  jf = jax.jit(fn)
  vol = np.asarray(jf(c))
  s2, e2, h2 = random_pushes(4, 5)
  vol2 = np.asarray(jf(PushCandidates.create(s2, e2, h2)))
  assert len(traces) == 1 and vol.shape == vol2.shape == (5,) + SMALL.shape
  assert not vol[1].any() and not vol[3:].any()
  np.testing.assert_array_equal(vol[2], W.push_swept_volume_reference(SMALL, s[2], e[2], h[2]))
  with pytest.raises(ValueError, match="end_xy"):
    W.push_swept_volumes(SMALL, s, e[:2], h)
