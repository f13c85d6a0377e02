"""Geometric antipodal grasp proposals on a belief: geometry of the proposals against the true box, the collision
filter (belief and true scene), the evidence rule on fully / partly / un-observed beliefs, the FPP → proposals →
FE-UMGF pipeline, and one proposal executed in C MuJoCo."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmem_jax import robot as RB
from msmem_jax.belief import Belief, expected_occupancy, uniform_prior
from msmem_jax.geometry import Intrinsics, ViewPool, ViewPoolLayout, viewpoint_pool
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.grasp import collision as C
from msmem_jax.sim import grasp_collisions as SC
from msmem_jax.grasp import proposer as PR
from msmem_jax.grasp import representation as R
from msmem_jax.grasp.fpp import SurfacePoints, frontier_point_projection, occupancy_normals
from msmem_jax.grasp.fusion import GraspBuffer, fuse
from msmem_jax.sim import mjcf
from msmem_jax.sim import physics as P
from msmem_jax.sim import skills as S
from msmem_jax.sim.groundtruth import ground_truth
from msmem_jax.sim.library import default_library
from msmem_jax.testing.scenes import upright_scene

LIB = default_library()
GRID = GridSpec.preset("small")
SPEC = RB.GripperSpec()
CFG = PR.ProposerConfig(capacity=32, num_contacts=128, num_partners=512)
N_POINTS = 1024
_propose = jax.jit(PR.geometric_grasp_proposals, static_argnames=("grid", "shelf", "spec", "config"))
_belief_collisions = jax.jit(C.belief_grasp_collisions, static_argnames=("grid", "shelf", "spec", "config"))


make_scene = upright_scene


def gt_belief(scene, observed=None):
  """Certain belief of the true occupancy; voxels outside ``observed`` (mask) stay at the Beta(1, 1) prior."""
  occ = np.asarray(ground_truth(scene, GRID).occupancy)
  ev = np.where(occ[..., None], [20.0, 1.0], [1.0, 20.0]).astype(np.float32)
  if observed is not None:
    ev[~observed] = 1.0
  return Belief(jnp.asarray(ev), jnp.ones(GRID.shape2d + (LIB.n_classes,))), occ


def surface_points(belief, occ, keep=None):
  """All occupied voxels with a free 6-neighbour, as padded `SurfacePoints` with the belief's normals."""
  pad = np.pad(occ, 1)
  border = np.zeros_like(occ)
  for ax in range(3):
    for s in (-1, 1):
      border |= ~np.roll(pad, s, ax)[1:-1, 1:-1, 1:-1]
  mask = occ & border if keep is None else occ & border & keep
  c = np.asarray(GRID.voxel_centers())[mask]
  n = np.asarray(occupancy_normals(expected_occupancy(belief), GRID))[mask]
  assert len(c) <= N_POINTS
  pts, nrm, val = np.zeros((N_POINTS, 3), np.float32), np.zeros((N_POINTS, 3), np.float32), np.zeros(N_POINTS, bool)
  pts[:len(c)], nrm[:len(c)], val[:len(c)] = c, n, True
  return SurfacePoints(jnp.asarray(pts), jnp.asarray(nrm), jnp.zeros(N_POINTS, jnp.int32), jnp.asarray(val))


SUGAR = LIB.by_name("sugar_box")


def test_isolated_box_proposals_and_execution():
  scene = make_scene([("sugar_box", 0.003, 0.2)])
  belief, occ = gt_belief(scene)
  buf = _propose(belief, GRID, surface_points(belief, occ), jax.random.key(0), config=CFG)
  v = np.asarray(buf.valid)
  assert buf.capacity == CFG.capacity and v.sum() >= 16
  b = np.asarray(buf.mu_b)[v]
  w = np.asarray(buf.width)[v]
  c1 = np.asarray(buf.contact)[v]
  c2 = np.asarray(buf.second_contact)[v]
  # the 8.9 × 17.5 cm sides exceed the 8.5 cm stroke: every grasp closes across the 3.8 cm side
  assert np.all(np.abs(b[:, 0]) > 0.95)
  assert np.all((w >= 2 * SUGAR.half_extents[0]) & (w <= SPEC.max_width))
  # both contacts lie on the box faces: the free boundary is within half a voxel of the true face (in this
  # ground-truth belief a voxel's centre decides it) and found to within an eighth of a voxel ("span" adds no
  # contact offset)
  tol = 0.625 * GRID.voxel_size + 1e-6
  lo = np.asarray(scene.pos[0]) - SUGAR.half_extents
  hi = np.asarray(scene.pos[0]) + SUGAR.half_extents
  for c in (c1, c2):
    gap = np.maximum(np.maximum(lo - c, c - hi), 0.0)
    assert np.all(np.linalg.norm(gap, axis=1) <= tol)
    assert np.all(np.abs(np.abs(c[:, 0] - float(scene.pos[0, 0])) - SUGAR.half_extents[0]) <= tol)
  # approach ⟂ baseline, towards the shelf (+y) or downwards
  a = np.asarray(buf.mu_ahat)[v]
  assert np.all(np.abs(np.sum(a * b, 1)) < 1e-5) and np.all(a[:, 1] > -1e-6) and np.all(a[:, 2] < 1e-6)
  # evidence: confident (fully observed), ordered by belief mass, padding at the prior
  assert np.all(np.asarray(buf.affordance)[v] > 0.8)
  mass = np.asarray(buf.belief_mass)[v]
  assert np.all(np.diff(mass) <= 1e-6)
  assert np.all(np.asarray(buf.alpha)[~v] == 1.0) and np.all(np.asarray(buf.beta)[~v] == 1.0)
  # collision-free in the belief (re-checked), and mostly in the true scene (the belief is voxel-accurate)
  pose = R.buffer_to_pose(buf)
  res_b = _belief_collisions(belief, GRID, pose.pos, pose.rot, pose.width)
  assert np.all(np.asarray(res_b.free)[v])
  res_s = SC.scene_grasp_collisions(scene, pose.pos, pose.rot, pose.width)
  assert np.asarray(res_s.free)[v].mean() >= 0.7
  # the best scene-free proposal lifts the box out of the shelf
  best = int(np.nonzero(v & np.asarray(res_s.free))[0][0])
  state, _ = P.settle(P.init_state(scene), 0.3)
  g = jax.tree.map(lambda x: x[best], pose)
  r = S.execute_grasp(state, g)
  assert r.success[0] and r.held[0] == 0


def test_collision_filter_rejects_grasps_into_the_wall():
  x_wall = 0.39 - SUGAR.half_extents[0] - 0.005  # the 12.5 cm palm closing along x reaches into the board
  for x, expect in ((x_wall, False), (0.1, True)):
    scene = make_scene([("sugar_box", x, 0.2)])
    belief, occ = gt_belief(scene)
    buf = _propose(belief, GRID, surface_points(belief, occ), jax.random.key(1), config=CFG)
    assert bool(np.any(buf.valid)) == expect


def test_evidence_follows_observation():
  scene = make_scene([("sugar_box", 0.003, 0.2)])
  full, occ = gt_belief(scene)
  # the right half of the scene was seen only once: still occupied / free (E = 2/3 or 1/3), but uncertain
  x = np.asarray(GRID.voxel_centers())[..., 0]
  once = np.where(occ[..., None], [2.0, 1.0], [1.0, 2.0]).astype(np.float32)
  part = full.replace(occupancy=jnp.where(jnp.asarray(x > 0.003)[..., None], once, full.occupancy))
  pts = surface_points(full, occ)
  key = jax.random.key(2)
  b_full = _propose(full, GRID, pts, key, config=CFG)
  b_part = _propose(part, GRID, pts, key, config=CFG)
  vf, vp = np.asarray(b_full.valid), np.asarray(b_part.valid)
  assert vf.sum() >= 8 and vp.sum() >= 8
  # the rule by hand for a fully observed q ≈ 1 grasp: α = 1 + s_e, β = 1 + s_u · 2/21 (evidence 20 + 1); q is 1
  # up to the smooth width factor 1 − exp(−spare / width_margin), > 0.999 with ≥ 4 cm of spare stroke
  np.testing.assert_allclose(np.asarray(b_full.alpha)[vf][0], 1 + CFG.evidence_scale, rtol=1e-3)
  q = (float(np.asarray(b_full.alpha)[vf][0]) - 1) / CFG.evidence_scale
  np.testing.assert_allclose(np.asarray(b_full.beta)[vf][0], 1 + CFG.evidence_scale * (1 - q) + CFG.uncertainty_scale * 2 / 21,
                             rtol=1e-4)
  # half of the surface under the pads unobserved: half the α evidence, more β evidence
  np.testing.assert_allclose(np.asarray(b_part.alpha)[vp][0], 1 + 0.5 * CFG.evidence_scale, rtol=1e-3)
  assert np.mean(np.asarray(b_part.affordance)[vp]) < np.mean(np.asarray(b_full.affordance)[vf]) - 0.1
  assert np.mean(np.asarray(b_part.uncertainty)[vp]) > np.mean(np.asarray(b_full.uncertainty)[vf])
  assert np.mean(np.asarray(b_part.kappa_b)[vp]) < np.mean(np.asarray(b_full.kappa_b)[vf])
  # nothing observed: no known-free exit, so the march finds no partner; the sampled-partner rule proposes
  # grasps that carry only uncertainty evidence, E[q] < 0.5, so fusion ignores them
  prior = uniform_prior(GRID, LIB.n_classes)
  assert not np.any(np.asarray(_propose(prior, GRID, pts, key, config=CFG).valid))
  b_none = _propose(prior, GRID, pts, key, config=dataclasses.replace(CFG, partner_search="sample"))
  vn = np.asarray(b_none.valid)
  assert vn.sum() >= 8 and np.all(np.asarray(b_none.affordance)[vn] < 0.5)
  assert not bool(np.any(fuse(GraspBuffer.empty(16), b_none).valid))


def test_fpp_pipeline_and_fusion():
  scene = make_scene([("sugar_box", 0.003, 0.2), ("tomato_soup_can", -0.2, 0.25), ("pudding_box", 0.2, 0.15)])
  belief, _ = gt_belief(scene)
  pool = ViewPool.create(viewpoint_pool(ViewPoolLayout(nx=4, nz=3)), Intrinsics.from_fov(58.0, 64, 48), stride=1)
  surf = frontier_point_projection(belief, pool, GRID, jax.random.key(3), n_points=N_POINTS)
  assert int(surf.valid.sum()) > 100
  propose = jax.jit(PR.geometric_grasp_proposals, static_argnames=("grid", "shelf", "spec", "config"))
  buf = propose(belief, GRID, surf, jax.random.key(4), config=CFG)
  v = np.asarray(buf.valid)
  assert v.sum() >= 4
  fused = fuse(GraspBuffer.empty(16), buf)
  assert int(fused.valid.sum()) >= 1
  # every fused grasp sits on one of the objects (its contacts within 1.5 voxels of an object box)
  cs = np.asarray(fused.contact)[np.asarray(fused.valid)]
  d = []
  for i in range(3):
    cl = LIB.classes[int(scene.class_id[i]) - 1]
    gap = np.maximum(np.abs(cs - np.asarray(scene.pos[i])) - cl.half_extents, 0.0)
    d.append(np.linalg.norm(gap, axis=1))
  assert np.all(np.min(d, axis=0) <= 1.5 * GRID.voxel_size)


def test_validation():
  belief = uniform_prior(GRID, 3)
  pts = SurfacePoints(jnp.zeros((4, 3)), jnp.zeros((4, 3)), jnp.zeros(4, jnp.int32), jnp.zeros(4, bool))
  with pytest.raises(ValueError, match="surface"):
    PR.geometric_grasp_proposals(belief, GRID, pts.replace(normals=jnp.zeros((3, 3))), jax.random.key(0))
  with pytest.raises(ValueError, match="approach_elevations"):
    PR.ProposerConfig(approach_elevations=(0.0, 120.0))
  with pytest.raises(ValueError, match="capacity"):
    PR.ProposerConfig(capacity=0)
  with pytest.raises(ValueError, match="grid"):
    PR.geometric_grasp_proposals(belief, GridSpec((0, 0, 0), 0.02, (4, 4, 4)), pts, jax.random.key(0))
  out = _propose(belief, GRID, pts, jax.random.key(0), config=CFG)  # no surface points
  assert out.capacity == CFG.capacity and not bool(np.any(out.valid))


def test_dense_scene_proposals_are_executable_and_mostly_truly_free():
  """Dense sampled scenes (test seeds), certain ground-truth belief, FPP front surface: every returned grasp passes
  the belief check it was filtered by (the buffer's ``valid`` rows are the checked ones), fits the stroke, and
  most are collision-free in the true scene (exact polytope check)."""
  from msmem_jax.sim.scene import SceneConfig, sample_scene
  shelf = RB.ShelfSpec()
  pool = ViewPool.create(viewpoint_pool(ViewPoolLayout(nx=4, nz=3)), Intrinsics.from_fov(58.0, 64, 48), stride=1)
  cfg = dataclasses.replace(CFG, num_contacts=256, capacity=64)
  coll = cfg.collision
  n_valid = n_true = 0
  for seed in (21, 22, 23):
    scene = sample_scene(jax.random.key(seed), SceneConfig())
    belief, _ = gt_belief(scene)
    surf = frontier_point_projection(belief, pool, GRID, jax.random.key(seed), n_points=N_POINTS, shelf=shelf)
    buf = _propose(belief, GRID, surf, jax.random.key(seed), shelf=shelf, config=cfg)
    v = np.asarray(buf.valid)
    assert v.sum() >= 5, seed
    pose = R.buffer_to_pose(buf)
    res_b = _belief_collisions(belief, GRID, pose.pos, pose.rot, pose.width, shelf, SPEC, coll)
    assert np.all(np.asarray(res_b.free)[v]), seed
    w = np.asarray(buf.width)[v]
    assert np.all((w >= cfg.min_width) & (w <= SPEC.max_width + 1e-6))
    a = np.asarray(buf.mu_ahat)[v]
    assert np.all(a[:, 1] > 0.8)  # from the open front, within the approach set's yaw and elevation
    res_s = SC.scene_grasp_collisions(scene, np.asarray(pose.pos)[v], np.asarray(pose.rot)[v], w, LIB, shelf, SPEC,
                                      coll)
    n_valid += int(v.sum())
    n_true += int(np.asarray(res_s.free).sum())
  assert n_true >= 0.5 * n_valid, (n_true, n_valid)


def test_span_rejects_contacts_on_slanted_faces():
  """Fully observed hand-built beliefs. A wedge that widens behind its front edge (faces at ±45° to the approach,
  90° apart: no antipodal pair) gets no grasp from the slant check, but without it the pads' centre line
  alone looks like a fine 4–5 cm grasp across it. A box turned 45° about z: every proposal closes
  on a pair of its faces within the friction cone."""
  c = np.asarray(GRID.voxel_centers())
  x, y, z = c[..., 0], c[..., 1], c[..., 2]
  y0 = 0.05
  wedge = (np.abs(x) <= (y - y0) + 0.01) & (y >= y0) & (y <= y0 + 0.06) & (z >= 0.02) & (z <= 0.15)

  def certain(occ):
    ev = np.where(occ[..., None], [20.0, 1.0], [1.0, 20.0]).astype(np.float32)
    return Belief(jnp.asarray(ev), jnp.ones(GRID.shape2d + (LIB.n_classes,)))

  wb = certain(wedge)
  pts = surface_points(wb, wedge)
  # the fingers' deeper half would hit the widening wedge too: leave the belief's obstacles out of the
  # collision check (E = 20/21 stays below the threshold) so that only the slant check decides
  blind = dataclasses.replace(CFG, collision=dataclasses.replace(CFG.collision, occupancy_threshold=0.99))
  assert not np.any(np.asarray(_propose(wb, GRID, pts, jax.random.key(5), config=blind).valid))
  loose = _propose(wb, GRID, pts, jax.random.key(5), config=dataclasses.replace(blind, slant_depth=0.0))
  assert np.asarray(loose.valid).sum() >= 1

  scene = make_scene([("baking_mix_box", 0.0, 0.15)])
  yaw = np.deg2rad(45.0)
  quat = np.asarray(scene.quat).copy()
  quat[0] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
  scene = scene.replace(quat=jnp.asarray(quat, jnp.float32))
  belief, occ = gt_belief(scene)
  buf = _propose(belief, GRID, surface_points(belief, occ), jax.random.key(5), config=CFG)
  v = np.asarray(buf.valid)
  assert v.sum() >= 1
  b = np.asarray(buf.mu_b)[v][:, :2]
  b = b / np.linalg.norm(b, axis=1, keepdims=True)
  normals = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])  # the two face-normal axes (xy)
  angle = np.degrees(np.arccos(np.clip(np.max(np.abs(b @ normals.T), axis=1), -1.0, 1.0)))
  assert angle.max() <= np.degrees(np.arctan(CFG.friction)) + 3.0, angle
