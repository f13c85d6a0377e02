"""UGS `ugs_step` and its seam for weights: a Flax NNX grasp proposer is a static part plus traced parameters, so new
weights reuse the compiled step and decide its proposals."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from msmem_jax.belief import Belief, uniform_prior
from msmem_jax.geometry import ViewPool
from msmem_jax.grasp.fusion import GraspBuffer
from msmem_jax.grasp.proposer import geometric_grasp_proposals
from msmem_jax.models.seam import NNXProposer, nnx_proposer
from msmem_jax import configs
from msmem_jax.geometry import GridSpec
from msmem_jax.grasp.swept import grasp_swept_volume
from msmem_jax.planner.ugs import ugs_step
from msmem_jax.robot.gripper import GripperSpec
from msmem_jax.robot.motion import SkillConfig
from msmem_jax.robot.workspace import ShelfSpec
from msmem_jax.sim.groundtruth import ground_truth
from msmem_jax.sim.library import default_library
from msmem_jax.testing.scenes import upright_scene

TINY = configs.get("tiny").episode
GRID, UGS = TINY.grid, TINY.ugs
POOL = ViewPool.default(stride=40)
CAPACITY = 4
WEIGHT_SHAPE = (11, 13)
_TRACES = [0]
_ugs_step = jax.jit(ugs_step, static_argnames=("grid", "config", "shelf", "spec", "proposer", "swept_grid"))


class EvidenceScaledProposer(nnx.Module):
  """A toy learned proposer: the geometric proposals with their affordance evidence e_α scaled by the learned
  weight w (α ← 1 + w (α − 1); w = mean of an (11, 13) ``weight`` array, a shape found nowhere else in the step);
  w = 1 is the geometric proposer, w = 0 proposes nothing fusable (E[q] ≤ ½)."""

  def __init__(self, weight, config):
    self.weight = nnx.Param(jnp.full(WEIGHT_SHAPE, weight, jnp.float32))
    self.config = config  # static: part of the GraphDef

  def __call__(self, belief, grid, surface, key):
    _TRACES[0] += 1  # once per trace of the step that calls it
    buf = geometric_grasp_proposals(belief, grid, surface, key, config=self.config)
    return buf.replace(alpha=1.0 + jnp.mean(self.weight[...]) * (buf.alpha - 1.0))


@pytest.fixture(scope="module")
def belief():
  scene = upright_scene([("sugar_box", 0.003, 0.2), ("tomato_soup_can", -0.2, 0.25), ("pudding_box", 0.2, 0.15)])
  lib = default_library()
  occ = np.asarray(ground_truth(scene, GRID, lib).occupancy)
  ev = np.where(occ[..., None], [20.0, 1.0], [1.0, 20.0]).astype(np.float32)
  return Belief(jnp.asarray(ev), jnp.ones(GRID.shape2d + (lib.n_classes,)))


def _equal(a, b):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_nnx_proposer_weights_are_traced_and_the_step_compiles_once(belief):
  key = jax.random.key(4)
  empty = GraspBuffer.empty(CAPACITY)
  ref_buf, ref = _ugs_step(empty, belief, POOL, GRID, key, UGS)  # the geometric proposer
  assert int(ref.valid.sum()) >= 1
  prop, one = nnx_proposer(EvidenceScaledProposer(1.0, UGS.proposer))
  prop_b, zero = nnx_proposer(EvidenceScaledProposer(0.0, UGS.proposer))
  assert prop == prop_b and hash(prop) == hash(prop_b)
  t0 = _TRACES[0]
  buf1, c1 = _ugs_step(empty, belief, POOL, GRID, key, UGS, proposer=prop, proposer_params=one)
  buf0, c0 = _ugs_step(empty, belief, POOL, GRID, key, UGS, proposer=prop, proposer_params=zero)
  assert _TRACES[0] - t0 == 1  # the second weights reuse the compiled step
  # the weights decide the proposals: w = 1 is the geometric proposer exactly; w = 0 fuses nothing
  _equal((buf1, c1), (ref_buf, ref))
  assert not bool(np.any(np.asarray(buf0.valid))) and not bool(np.any(np.asarray(c0.valid)))
  # the weights are an input of the compiled step, not a constant baked into it
  lines = _ugs_step.lower(empty, belief, POOL, GRID, key, UGS, proposer=prop, proposer_params=one).as_text()
  lines = lines.splitlines()
  ty = "tensor<{}x{}xf32>".format(*WEIGHT_SHAPE)
  main = next(ln for ln in lines if "func.func public @main(" in ln).split(") -> ")[0]
  assert main.count(ty) == 1
  assert not [ln for ln in lines if "stablehlo.constant" in ln and ln.rstrip().endswith(": " + ty)]


def test_proposer_seam_validation(belief):
  key = jax.random.key(0)
  with pytest.raises(ValueError, match="without a proposer"):
    ugs_step(GraspBuffer.empty(CAPACITY), uniform_prior(GRID, 3), POOL, GRID, key, UGS,
             proposer_params={"w": jnp.ones(2)})
  prop, _ = nnx_proposer(EvidenceScaledProposer(1.0, UGS.proposer))
  assert isinstance(prop, NNXProposer)
  with pytest.raises(ValueError, match="proposer_params"):
    prop(None, belief, GRID, None, key)
  with pytest.raises(ValueError, match="nnx.Module"):
    nnx_proposer(geometric_grasp_proposals)


def test_target_between_pads_matches_a_brute_force_lookup(belief):
  """Step 4's target test against a numpy lookup of the occupied voxels on the closing segment."""
  from msmem_jax.planner.ugs import target_between_pads
  occ = np.asarray(belief.occupancy[..., 0] > belief.occupancy[..., 1])
  rng = np.random.default_rng(11)
  lo, hi = GRID.lower, GRID.upper
  centres = GRID.voxel_centers_numpy()[occ]
  near = centres[rng.integers(0, len(centres), 200)] + rng.uniform(-0.04, 0.04, (200, 3))
  pos = np.concatenate([near, rng.uniform(lo, hi, (200, 3))]).astype(np.float32)  # near the objects, anywhere
  b = rng.normal(size=(400, 3))
  b = (b / np.linalg.norm(b, axis=1, keepdims=True)).astype(np.float32)
  w = rng.uniform(0.0, 0.085, 400).astype(np.float32)
  got = np.asarray(target_between_pads(belief, GRID, jnp.asarray(pos), jnp.asarray(b), jnp.asarray(w), UGS))
  n = UGS.target_samples
  want = np.zeros(400, bool)
  for g in range(400):
    for i in range(n):
      p = pos[g] + ((i + 1) / (n + 1) - 0.5) * w[g] * b[g]
      ijk = np.floor((p - GRID.lower) / GRID.voxel_size).astype(int)
      if np.all(ijk >= 0) and np.all(ijk < GRID.shape) and occ[tuple(ijk)]:
        want[g] = True
  assert 40 < want.sum() < 360  # both outcomes are exercised
  np.testing.assert_array_equal(got, want)


def test_grasps_on_a_removed_object_and_failed_grasps_are_not_offered_again(belief):
  """After σ_g removed the grasped object, the fused buffer's grasps on it close on free space and are not
  executable; grasps on the other objects still are. A remembered failure blocks its look-alikes only."""
  from msmem_jax.planner.predictors import GeometricPredictor
  from msmem_jax.planner.ugs import FailedGrasps, candidates_from_buffer
  buf, cand = _ugs_step(GraspBuffer.empty(16), belief, POOL, GRID, jax.random.key(2), UGS)
  valid = np.asarray(cand.valid)
  assert valid.sum() >= 2
  g = int(np.flatnonzero(valid)[0])
  centre = np.asarray(cand.center_xy)
  removed = GeometricPredictor().grasp(None, belief, cand.center_xy[g], cand.swept[g], GRID)
  after = np.asarray(candidates_from_buffer(buf, removed, GRID, TINY.shelf, TINY.gripper, UGS, TINY.skill).valid)
  assert not after[g]
  # the object under grasp g: every valid grasp within 3 cm of its centre closed on it
  same = valid & (np.linalg.norm(centre - centre[g], axis=1) < 0.03)
  assert not np.any(after & same)
  assert np.any(after & valid & ~same)  # the other objects' grasps survive
  # failures: remembered grasps block grasps at the same place with a parallel baseline (either sign)
  pos, base = np.asarray(cand.pos), np.asarray(cand.baseline)
  failed = FailedGrasps.empty(2).add(cand.pos[g], -cand.baseline[g], jnp.asarray(True))
  failed = failed.add(cand.pos[g] + 1.0, cand.baseline[g], jnp.asarray(False))  # not a failure: not recorded
  assert int(failed.count) == 1 and np.asarray(failed.valid).tolist() == [True, False]
  blocked = np.asarray(candidates_from_buffer(buf, belief, GRID, TINY.shelf, TINY.gripper, UGS, TINY.skill,
                                              failed).valid)
  radius = 1.5 * GRID.voxel_size
  like = (np.linalg.norm(pos - pos[g], axis=1) <= radius) & (np.abs(base @ base[g]) > UGS.fusion.cos_th)
  np.testing.assert_array_equal(blocked, valid & ~like)
  assert not blocked[g] and blocked.sum() >= 1
  # a ring: the oldest failure is forgotten first
  far = jnp.asarray([9.0, 9.0, 9.0])
  ring = failed.add(far, cand.baseline[g], jnp.asarray(True)).add(far, cand.baseline[g], jnp.asarray(True))
  assert int(ring.count) == 3 and np.allclose(np.asarray(ring.pos), 9.0)


def test_empty_grip_frees_the_closing_region_and_resets_the_touched_columns(belief):
  """`closing_region` against a numpy transform of every voxel centre into the grasp frame, for random poses;
  `empty_grip`: the region is free, the believed-occupied voxels of its columns are back at the prior, every
  other voxel and the semantics are unchanged."""
  from scipy.spatial.transform import Rotation
  from msmem_jax.planner.ugs import closing_region, empty_grip
  spec, skill = TINY.gripper, TINY.skill
  centres = GRID.voxel_centers_numpy().reshape(-1, 3)
  occ = np.asarray(belief.occupancy)
  prob = occ[..., 0] / occ.sum(-1)
  rng = np.random.default_rng(5)
  filled = centres[(prob > 0.5).reshape(-1)]
  hits = resets = 0
  for k in range(6):
    rot = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix().astype(np.float32)
    pool = filled if k % 2 == 0 else centres  # on an object, or anywhere
    pos = (pool[rng.integers(len(pool))] + rng.uniform(-0.01, 0.01, 3)).astype(np.float32)
    width = np.float32(rng.uniform(0.0, spec.max_width))
    local = (centres - pos) @ rot
    half = np.array([0.5 * min(width + skill.open_margin, spec.max_width), 0.5 * spec.pad_size[1],
                     0.5 * spec.pad_size[2]])
    want = np.all(np.abs(local) <= half, -1).reshape(GRID.shape)
    got = np.asarray(closing_region(GRID, pos, rot, width, spec, skill))
    np.testing.assert_array_equal(got, want)
    after = empty_grip(belief, GRID, pos, rot, width, 7.0, spec, skill)
    a = np.asarray(after.occupancy)
    np.testing.assert_array_equal(a[want], np.broadcast_to([1.0, 7.0], a[want].shape))
    column = np.any(want, -1)[..., None] & ~want
    reset = column & (prob > 0.5)
    np.testing.assert_array_equal(a[reset], np.ones_like(a[reset]))
    keep = ~(want | reset)
    np.testing.assert_array_equal(a[keep], occ[keep])
    np.testing.assert_array_equal(np.asarray(after.semantic), np.asarray(belief.semantic))
    hits += int(want.sum() > 0)
    resets += int(reset.sum() > 0)
  assert hits >= 4 and resets >= 2


def test_swept_volumes_on_the_planners_grid_for_grasps_planned_on_a_finer_one():
  """UGS on a 1 cm ground-truth belief with ``swept_grid`` the 2 cm grid: the same grasps, and each executable
  one's swept volume is `grasp_swept_volume` on the 2 cm grid (what DOIG scores on the planner's belief)."""
  fine = GridSpec.preset("small")
  scene = upright_scene([("sugar_box", 0.003, 0.2), ("tomato_soup_can", -0.2, 0.25), ("pudding_box", 0.2, 0.15)])
  lib = default_library()
  occ = np.asarray(ground_truth(scene, fine, lib).occupancy)
  ev = np.where(occ[..., None], [20.0, 1.0], [1.0, 20.0]).astype(np.float32)
  b = Belief(jnp.asarray(ev), jnp.ones(fine.shape2d + (lib.n_classes,)))
  key, empty = jax.random.key(2), GraspBuffer.empty(CAPACITY)
  buf_f, on_fine = _ugs_step(empty, b, POOL, fine, key, UGS)
  buf_c, on_coarse = _ugs_step(empty, b, POOL, fine, key, UGS, swept_grid=GRID)
  _equal(buf_f, buf_c)
  valid = np.asarray(on_coarse.valid)
  assert valid.sum() >= 1
  np.testing.assert_array_equal(valid, np.asarray(on_fine.valid))
  assert on_coarse.swept.shape[1:] == GRID.shape and on_fine.swept.shape[1:] == fine.shape
  ref = np.asarray(grasp_swept_volume(GRID, on_coarse.pos, on_coarse.rot, on_coarse.width, shelf=ShelfSpec(),
                                      spec=GripperSpec(), skill=SkillConfig()))
  ref = ref & valid[:, None, None, None]
  np.testing.assert_array_equal(np.asarray(on_coarse.swept), ref)
  assert ref[valid].reshape(int(valid.sum()), -1).any(-1).all()
  with pytest.raises(ValueError, match="swept_grid"):
    ugs_step(empty, b, POOL, fine, key, UGS, swept_grid=0.02)
