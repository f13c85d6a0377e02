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
   along its approach from outside the shelf, `grasp.collision.belief_grasp_collisions`) and must have
   E[q] ≥ ``min_affordance``.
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

from msmem_jax.belief import Belief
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

__all__ = ["GraspCandidates", "UGSConfig", "ugs_step"]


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
  """

  fpp_points: int = 2048
  fpp_threshold: float = 0.5
  proposer: ProposerConfig = ProposerConfig()
  fusion: FusionConfig = FusionConfig()
  collision: CollisionConfig = CollisionConfig(pairs_per_grasp=None, tolerance=0.001)
  min_affordance: float = 0.5

  def __post_init__(self):
    if isinstance(self.fpp_points, bool) or int(self.fpp_points) != self.fpp_points or self.fpp_points < 1:
      raise ValueError(f"UGSConfig.fpp_points must be a positive integer, got {self.fpp_points!r}")
    if not 0.0 <= float(self.min_affordance) <= 1.0:
      raise ValueError(f"UGSConfig.min_affordance must lie in [0, 1], got {self.min_affordance!r}")
    for name, cls in (("proposer", ProposerConfig), ("fusion", FusionConfig), ("collision", CollisionConfig)):
      if not isinstance(getattr(self, name), cls):
        raise ValueError(f"UGSConfig.{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}")


def candidates_from_buffer(buffer: GraspBuffer, belief: Belief, grid: GridSpec, shelf: ShelfSpec, spec: GripperSpec,
                           config: UGSConfig, skill: SkillConfig = SkillConfig()) -> GraspCandidates:
  """Steps 4–5: executability against ``belief`` and swept volumes of a fused buffer's grasps."""
  pose = buffer_to_pose(buffer, spec=spec)
  col = belief_grasp_collisions(belief, grid, pose.pos, pose.rot, pose.width, shelf, spec, config.collision)
  valid = buffer.valid & col.free & (buffer.affordance >= config.min_affordance)
  swept = grasp_swept_volume(grid, pose.pos, pose.rot, pose.width, shelf=shelf, spec=spec, skill=skill)
  swept = swept & valid[:, None, None, None]
  return GraspCandidates(pose.pos, pose.rot, pose.approach, pose.baseline, pose.width, pose.pos[:, :2],
                         buffer.affordance, buffer.uncertainty, valid, swept)


def ugs_step(buffer: GraspBuffer, belief: Belief, pool: ViewPool, grid: GridSpec, key,
             config: UGSConfig = UGSConfig(), shelf: ShelfSpec = ShelfSpec(), spec: GripperSpec = GripperSpec(),
             proposer: Callable | None = None, proposer_params=None,
             skill: SkillConfig = SkillConfig()) -> tuple[GraspBuffer, GraspCandidates]:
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
  return fused, candidates_from_buffer(fused, belief, grid, shelf, spec, config, skill)
