r"""UGS — uncertainty-aware grasp sampling (MS-MEM §III-C): grasp candidates for the planner.

One step, pure and jittable with static shapes:

1. **Surface.** Frontier point projection of the current belief (`grasp.fpp`, Eq. 12) from a coarse view
   pool → ``fpp_points`` observed front-surface points with normals (never-observed prior voxels and
   voxels on the shelf boards are not surface).
2. **Hypotheses G'_t.** A grasp proposer on those points. Today the *geometric* antipodal proposer
   (`grasp.proposer.geometric_grasp_proposals`, a named baseline); FE-vMF plugs in through the
   ``proposer`` argument: a static (hashable) callable ``(params, belief, grid, surface, key) → GraspBuffer``
   whose ``params`` — ``proposer_params``, any pytree, e.g. a network's `nnx.State` — are traced, so new
   weights reuse the compiled step (`msmem_jax.models.seam.nnx_proposer` makes the pair from an NNX module).
3. **Fusion.** FE-UMGF (`grasp.fusion.fuse`, Eq. 15) into the persistent `GraspBuffer` G_t.
4. **Executability.** Every fused grasp is re-checked against the *current* belief (gripper at the grasp and
   along its approach from outside the shelf, `grasp.collision.belief_grasp_collisions`), must have
   E[q] ≥ ``min_affordance``, and must still close on something: of ``target_samples`` points on the closing
   segment between the pads (through the grasp centre), at least one lies in a voxel with
   E[occupancy] ≥ ``target_threshold``. Fused hypotheses outlive their objects — after a grasp removed an
   object (σ_g frees its voxels) or a push moved it — and without this test the buffer's best grasp is the
   one that just succeeded, now closing on empty space. Grasps like one that was executed and failed
   (`FailedGrasps`: centre within ``retry_radius``, baseline within the fusion's ``cos_th`` either way) are
   not offered again: the belief is unchanged by a failure that moved nothing, so the same grasp would win
   every following step.
5. **Candidates.** Gripper poses, the grasp centre's x, y (the object σ_g removes) and the grasp swept volume
   (`grasp.swept.grasp_swept_volume`, the simulator's path) → a padded `GraspCandidates` set that
   `mmas.decide` scores by DOIG.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

from msmem_jax.belief import Belief, expected_occupancy
from msmem_jax.geometry.camera import ViewPool
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.grasp.collision import CollisionConfig, belief_grasp_collisions
from msmem_jax.grasp.fpp import frontier_point_projection
from msmem_jax.grasp.fusion import FusionConfig, GraspBuffer, fuse
from msmem_jax.grasp.proposer import ProposerConfig, geometric_grasp_proposals
from msmem_jax.grasp.representation import buffer_to_pose
from msmem_jax.grasp.swept import grasp_swept_volume
from msmem_jax.robot.gripper import GripperSpec
from msmem_jax.robot.motion import SkillConfig
from msmem_jax.robot.workspace import ShelfSpec

__all__ = ["FailedGrasps", "GraspCandidates", "UGSConfig", "closing_region", "empty_grip", "target_between_pads",
           "ugs_step"]


@struct.dataclass
class GraspCandidates:
  """G grasp candidates (padded; rows with ``valid == False`` are never chosen).

  Attributes:
    pos: ``(G, 3)`` grasp-frame origins (`robot.GraspPose.pos`, midway between the pads).
    rot: ``(G, 3, 3)`` rotations [b, a × b, a]; approach: ``(G, 3)`` a; baseline: ``(G, 3)`` b.
    width: ``(G,)`` opening before closing (metres).
    center_xy: ``(G, 2)`` world x, y of the grasp centre (σ_g removes the object under it).
    affordance: ``(G,)`` E[q] of the fused grasp; uncertainty: ``(G,)`` its Beta uncertainty 2/(α+β).
    valid: ``(G,)`` bool, executable in the current belief.
    swept: ``(G, nx, ny, nz)`` bool grasp swept volume (all False for invalid rows).
  """

  pos: jax.Array
  rot: jax.Array
  approach: jax.Array
  baseline: jax.Array
  width: jax.Array
  center_xy: jax.Array
  affordance: jax.Array
  uncertainty: jax.Array
  valid: jax.Array
  swept: jax.Array

  @property
  def capacity(self) -> int:
    return self.valid.shape[-1]

  @classmethod
  def empty(cls, capacity: int, grid: GridSpec) -> "GraspCandidates":
    """``capacity`` padding rows on ``grid`` (for policies without grasps)."""
    if isinstance(capacity, bool) or int(capacity) != capacity or capacity < 0:
      raise ValueError(f"capacity must be a non-negative integer, got {capacity!r}")
    g = int(capacity)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (g, 3, 3))
    z3 = jnp.zeros((g, 3), jnp.float32)
    z1 = jnp.zeros((g,), jnp.float32)
    return cls(z3, eye, eye[:, :, 2], eye[:, :, 0], z1, jnp.zeros((g, 2), jnp.float32), z1, jnp.ones((g,)),
               jnp.zeros((g,), bool), jnp.zeros((g,) + grid.shape, bool))


@dataclasses.dataclass(frozen=True)
class UGSConfig:
  """Parameters of `ugs_step` (hashable: a static argument).

  Attributes:
    fpp_points: surface points per step (MS-MEM: 1e4; the small preset needs far fewer).
    fpp_threshold: E[occupancy] that counts as surface in FPP.
    proposer: `ProposerConfig` of the geometric proposer (its capacity = |G'_t|).
    fusion: `FusionConfig` of FE-UMGF.
    collision: `CollisionConfig` of the executability check against the belief (fingers close on their
      target; 1 mm tolerance: what it then accepts wrongly mostly grazes, see `grasp.collision`).
    min_affordance: executable grasps need E[q] ≥ this.
    target_samples: points on the closing segment between the pads where the target is looked for.
    target_threshold: E[occupancy] at one of them that counts as a target between the pads (0.5: never-observed
      prior voxels count; an object σ_g removed or σ_p moved away does not).
    failure_memory: how many failed grasps are remembered (`FailedGrasps`, oldest forgotten first).
    retry_radius: a grasp whose centre lies within this of a failed one's (metres; None: 1.5 voxels) and whose
      baseline is parallel to it (``fusion.cos_th``) is not executable.
    empty_grip_evidence: after a failed grasp, the voxels whose centres lie in the closing region between the
      open pads get this free evidence β (α back to 1) — the fingers closed through them — and the rest of the
      matter in those columns returns to the prior (`empty_grip`). None: a failure leaves the belief unchanged.
  """

  fpp_points: int = 2048
  fpp_threshold: float = 0.5
  proposer: ProposerConfig = ProposerConfig()
  fusion: FusionConfig = FusionConfig()
  collision: CollisionConfig = CollisionConfig(pairs_per_grasp=None, tolerance=0.001)
  min_affordance: float = 0.5
  target_samples: int = 7
  target_threshold: float = 0.5
  failure_memory: int = 8
  retry_radius: float | None = None
  empty_grip_evidence: float | None = 10.0

  def __post_init__(self):
    for name in ("fpp_points", "target_samples", "failure_memory"):
      v = getattr(self, name)
      if isinstance(v, bool) or int(v) != v or v < 1:
        raise ValueError(f"UGSConfig.{name} must be a positive integer, got {v!r}")
    if not 0.0 <= float(self.min_affordance) <= 1.0:
      raise ValueError(f"UGSConfig.min_affordance must lie in [0, 1], got {self.min_affordance!r}")
    if self.retry_radius is not None and not float(self.retry_radius) >= 0:
      raise ValueError(f"UGSConfig.retry_radius must be ≥ 0 or None, got {self.retry_radius!r}")
    if self.empty_grip_evidence is not None and not float(self.empty_grip_evidence) > 0:
      raise ValueError(f"UGSConfig.empty_grip_evidence must be positive or None, got {self.empty_grip_evidence!r}")
    if not 0.0 <= float(self.target_threshold) <= 1.0:
      raise ValueError(f"UGSConfig.target_threshold must lie in [0, 1], got {self.target_threshold!r}")
    for name, cls in (("proposer", ProposerConfig), ("fusion", FusionConfig), ("collision", CollisionConfig)):
      if not isinstance(getattr(self, name), cls):
        raise ValueError(f"UGSConfig.{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}")


@struct.dataclass
class FailedGrasps:
  """A ring of the last M grasps that were executed and failed (their centres and baselines).

  Attributes:
    pos: ``(M, 3)`` grasp centres; baseline: ``(M, 3)`` unit closing directions; valid: ``(M,)`` bool.
    count: ``()`` int32, failures recorded so far (the next one goes to slot ``count % M``).
  """

  pos: jax.Array
  baseline: jax.Array
  valid: jax.Array
  count: jax.Array

  @classmethod
  def empty(cls, memory: int) -> "FailedGrasps":
    z3 = jnp.zeros((memory, 3), jnp.float32)
    return cls(z3, z3.at[:, 0].set(1.0), jnp.zeros((memory,), bool), jnp.asarray(0, jnp.int32))

  def add(self, pos, baseline, failed) -> "FailedGrasps":
    """Record the grasp (``pos`` (3,), ``baseline`` (3,)) where ``failed`` (a traced bool) holds."""
    slot = self.count % self.valid.shape[0]
    new = self.replace(pos=self.pos.at[slot].set(jnp.asarray(pos, jnp.float32)),
                       baseline=self.baseline.at[slot].set(jnp.asarray(baseline, jnp.float32)),
                       valid=self.valid.at[slot].set(True), count=self.count + 1)
    return jax.tree.map(lambda n, o: jnp.where(failed, n, o), new, self)

  def blocks(self, pos, baseline, radius: float, cos_th: float):
    """``(G,)`` bool: grasps (``pos`` (G, 3), ``baseline`` (G, 3)) like a remembered failure."""
    near = jnp.linalg.norm(pos[:, None] - self.pos[None], axis=-1) <= radius
    parallel = jnp.abs(jnp.sum(baseline[:, None] * self.baseline[None], -1)) > cos_th
    return jnp.any(near & parallel & self.valid[None], -1)


def target_between_pads(belief: Belief, grid: GridSpec, pos, baseline, width, config: UGSConfig = UGSConfig()):
  """``(G,)`` bool: the belief holds matter between the pads of each grasp (step 4 of the module docstring).

  Args:
    belief: the current `Belief`.
    grid: its `GridSpec`.
    pos, baseline, width: ``(G, 3)`` grasp centres, ``(G, 3)`` unit closing directions, ``(G,)`` widths.
    config: ``target_samples`` interior points of the segment pos ± width/2 · baseline are looked up; one with
      E[occupancy] ≥ ``target_threshold`` is a target.
  """
  n = int(config.target_samples)
  s = (jnp.arange(n, dtype=jnp.float32) + 1.0) / (n + 1) - 0.5  # interior fractions of the width, (n,)
  pts = pos[:, None, :] + (s[None, :] * width[:, None])[..., None] * baseline[:, None, :]
  prob = expected_occupancy(belief)
  return jnp.any(grid.values_at(prob, pts, 0.0) >= config.target_threshold, -1)


def closing_region(grid: GridSpec, pos, rot, width, spec: GripperSpec = GripperSpec(),
                   skill: SkillConfig = SkillConfig()):
  """``grid.shape`` bool: voxels whose centre lies between the open pads of one grasp.

  The region is the box the pads close through: ``|x| ≤ w_open/2`` (``w_open = min(w + open_margin,
  max_width)``), ``|y| ≤`` half the pad width and ``|z| ≤`` half the pad length in the grasp frame (``pos`` (3,),
  ``rot`` (3, 3) = [b, a × b, a], ``width`` ()).
  """
  half = jnp.stack([0.5 * jnp.minimum(jnp.asarray(width, jnp.float32) + skill.open_margin, spec.max_width),
                    jnp.float32(0.5 * spec.pad_size[1]), jnp.float32(0.5 * spec.pad_size[2])])
  pos = jnp.asarray(pos, jnp.float32)
  rot = jnp.asarray(rot, jnp.float32)
  # grasp-frame coordinates of the voxel centres as a sum of per-axis terms (no (nx, ny, nz, 3) constant)
  local = 0.0
  for axis in range(3):
    c = grid.origin[axis] + (jnp.arange(grid.shape[axis], dtype=jnp.float32) + 0.5) * grid.voxel_size - pos[axis]
    shape = [1, 1, 1, 3]
    shape[axis] = grid.shape[axis]
    local = local + (c[:, None] * rot[axis][None]).reshape(shape)
  return jnp.all(jnp.abs(local) <= half, -1)


def empty_grip(belief: Belief, grid: GridSpec, pos, rot, width, evidence: float, spec: GripperSpec = GripperSpec(),
               skill: SkillConfig = SkillConfig()) -> Belief:
  """The belief after a grasp that did not hold its object (the robot felt an empty grip).

  A failed grasp is an observation: the fingers closed all the way through the region between the pads
  (`closing_region`), so nothing is there now, whether the belief's matter was never there or the gripper
  pushed it away. Those voxels get free evidence β = ``evidence`` (α = 1). What the belief holds as occupied
  (E > ½) elsewhere in the columns the pads closed through (the target's cells, every height) returns to the
  Beta(1, 1) prior: the object was touched and may have moved, tipped or been pushed back, so the next view
  re-observes it instead of trusting the old evidence. The semantics are left alone. Without this the matter
  the belief still holds there is a target for the next grasps (measured on the tiny preset: a knocked-back
  box drew two more grasps at other heights of its old place, both closing on nothing).
  """
  region = closing_region(grid, pos, rot, width, spec, skill)
  occ = belief.occupancy
  cells = jnp.any(region, -1)[..., None]
  touched = cells & (expected_occupancy(belief) > 0.5) & ~region
  occ = jnp.where(touched[..., None], jnp.ones((2,), occ.dtype), occ)
  free = jnp.array([1.0, evidence], occ.dtype)
  return belief.replace(occupancy=jnp.where(region[..., None], free, occ))


def candidates_from_buffer(buffer: GraspBuffer, belief: Belief, grid: GridSpec, shelf: ShelfSpec, spec: GripperSpec,
                           config: UGSConfig, skill: SkillConfig = SkillConfig(),
                           failed: FailedGrasps | None = None, swept_grid: GridSpec | None = None) -> GraspCandidates:
  """Steps 4–5: executability against ``belief`` (and unlike the ``failed`` grasps) and swept volumes of a fused
  buffer's grasps (on ``swept_grid``, default ``grid``: the grid of the belief that DOIG scores them on)."""
  pose = buffer_to_pose(buffer, spec=spec)
  col = belief_grasp_collisions(belief, grid, pose.pos, pose.rot, pose.width, shelf, spec, config.collision)
  valid = buffer.valid & col.free & (buffer.affordance >= config.min_affordance) & target_between_pads(
      belief, grid, pose.pos, pose.baseline, pose.width, config)
  if failed is not None:
    radius = 1.5 * grid.voxel_size if config.retry_radius is None else float(config.retry_radius)
    valid = valid & ~failed.blocks(pose.pos, pose.baseline, radius, config.fusion.cos_th)
  swept = grasp_swept_volume(grid if swept_grid is None else swept_grid, pose.pos, pose.rot, pose.width, shelf=shelf,
                             spec=spec, skill=skill)
  swept = swept & valid[:, None, None, None]
  return GraspCandidates(pose.pos, pose.rot, pose.approach, pose.baseline, pose.width, pose.pos[:, :2],
                         buffer.affordance, buffer.uncertainty, valid, swept)


def ugs_step(buffer: GraspBuffer, belief: Belief, pool: ViewPool, grid: GridSpec, key,
             config: UGSConfig = UGSConfig(), shelf: ShelfSpec = ShelfSpec(), spec: GripperSpec = GripperSpec(),
             proposer: Callable | None = None, proposer_params=None,
             skill: SkillConfig = SkillConfig(),
             failed: FailedGrasps | None = None,
             swept_grid: GridSpec | None = None) -> tuple[GraspBuffer, GraspCandidates]:
  """One UGS step: FPP → proposals G'_t → FE-UMGF → executable candidates (see the module docstring).

  Args:
    buffer: the fused `GraspBuffer` G_{t−1} (its capacity is the number of grasp candidates).
    belief: the current `Belief` on ``grid``.
    pool: views defining the front surface for FPP (a coarse stride is enough).
    grid: the belief's `GridSpec` (static).
    key: PRNG key.
    config: `UGSConfig` (static).
    shelf, spec: the `ShelfSpec` and `GripperSpec` (static).
    proposer: ``(params, belief, grid, surface, key) → GraspBuffer`` (static, hashable); None: the geometric
      proposer with ``config.proposer``.
    proposer_params: the proposer's parameters, any pytree, passed as its ``params`` (traced: new values do
      not recompile); None for the geometric proposer, which has none.
    skill: the robot's `SkillConfig` (static): the swept volumes follow its grasp path.
    failed: `FailedGrasps` whose look-alikes are not executable (None: none).
    swept_grid: the grid of the candidates' swept volumes (static; None: ``grid``). Grasps planned on a finer
      grasp belief are scored by DOIG on the planner's belief, whose grid this is (`planner.agent`).

  Returns:
    ``(G_t, candidates)``.

  Raises:
    ValueError: wrong argument types; ``proposer_params`` with leaves but no ``proposer``.
  """
  if not isinstance(buffer, GraspBuffer):
    raise ValueError(f"buffer must be a GraspBuffer, got {type(buffer).__name__}")
  if not isinstance(belief, Belief):
    raise ValueError(f"belief must be a Belief, got {type(belief).__name__}")
  if not isinstance(grid, GridSpec):
    raise ValueError(f"grid must be a GridSpec, got {type(grid).__name__}")
  if swept_grid is not None and not isinstance(swept_grid, GridSpec):
    raise ValueError(f"swept_grid must be None or a GridSpec, got {type(swept_grid).__name__}")
  if proposer is None and jax.tree.leaves(proposer_params):
    raise ValueError("proposer_params given without a proposer: the geometric proposer has no parameters")
  k_fpp, k_prop = jax.random.split(key)
  surface = frontier_point_projection(belief, pool, grid, k_fpp, n_points=config.fpp_points,
                                      threshold=config.fpp_threshold, shelf=shelf)
  if proposer is None:
    new = geometric_grasp_proposals(belief, grid, surface, k_prop, shelf, spec, config.proposer)
  else:
    new = proposer(proposer_params, belief, grid, surface, k_prop)
  fused = fuse(buffer, new, config.fusion)
  return fused, candidates_from_buffer(fused, belief, grid, shelf, spec, config, skill, failed, swept_grid)
