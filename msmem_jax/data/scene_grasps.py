"""Collision-free ground-truth grasps of a shelf scene (MS-MEM App. C, step ii).

The object-frame antipodal grasps (`msmem_jax.grasp.antipodal`) are moved to the object poses, drawn per
object, screened by `prefilter_collisions` (a sound numpy box test: it flags only certain collisions) and
checked exactly by `msmem_jax.sim.grasp_collisions.scene_grasp_collisions` in fixed-size batches
(`scene_ground_truth`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax.data.grasp_config import GraspDataConfig
from msmem_jax.grasp.collision import CollisionConfig
from msmem_jax.robot.gripper import GripperSpec
from msmem_jax.sim import antipodal as ap
from msmem_jax.sim.library import default_library
from msmem_jax.sim.render import quat_to_mat
from msmem_jax.sim.types import ObjectLibrary, Scene, ShelfSpec

__all__ = ["SHELF_INWARD", "SceneGrasps", "batch_ground_truth", "draw_candidates", "prefilter_collisions",
           "scene_ground_truth"]

#: The direction into the shelf through its open front (`ShelfSpec`: the front is the y = interior_lower.y
#: face, the boards close the other sides).
SHELF_INWARD = (0.0, 1.0, 0.0)

CollisionFn = Callable[..., object]


@dataclasses.dataclass(frozen=True, eq=False)
class SceneGrasps:
  """World-frame candidate grasps of one scene (numpy, ``G`` rows).

  Attributes:
    slot: ``(G,)`` scene slot of the object. contact1, contact2, baseline, approach: ``(G, 3)``.
    width: ``(G,)``. pos: ``(G, 3)`` grasp-frame origins; rot: ``(G, 3, 3)``.
  """

  slot: np.ndarray
  contact1: np.ndarray
  contact2: np.ndarray
  baseline: np.ndarray
  approach: np.ndarray
  width: np.ndarray

  def __len__(self) -> int:
    return len(self.width)

  def take(self, index) -> "SceneGrasps":
    return SceneGrasps(*(getattr(self, f.name)[index] for f in dataclasses.fields(self)))

  @property
  def pos(self) -> np.ndarray:
    return ap.grasp_poses(self.contact1, self.baseline, self.approach, self.width)[0]

  @property
  def rot(self) -> np.ndarray:
    return ap.grasp_poses(self.contact1, self.baseline, self.approach, self.width)[1]

  @staticmethod
  def empty() -> "SceneGrasps":
    z3 = np.zeros((0, 3))
    return SceneGrasps(np.zeros((0,), np.int64), z3, z3, z3, z3, np.zeros((0,)))

  @staticmethod
  def concat(parts: Sequence["SceneGrasps"]) -> "SceneGrasps":
    return SceneGrasps(*(np.concatenate([getattr(p, f.name) for p in parts])
                         for f in dataclasses.fields(SceneGrasps)))


def _scene_numpy(scene: Scene):
  cls = np.asarray(scene.class_id)
  pos = np.asarray(scene.pos, np.float64)
  rot = np.asarray(quat_to_mat(jnp.asarray(scene.quat, jnp.float32)), np.float64)
  valid = np.asarray(scene.valid, bool) & (cls > 0)
  return cls, pos, rot, valid


def draw_candidates(scene: Scene, table: Mapping[int, ap.ObjectGrasps], used: dict[int, np.ndarray], per_object: int,
                    min_inward: float | None, rng: np.random.Generator) -> SceneGrasps:
  """Up to ``per_object`` not yet drawn grasps of every valid object, moved to its pose (world frame).

  Args:
    scene: an unbatched `Scene`.
    table: class id → object-frame `antipodal.ObjectGrasps`.
    used: per scene slot, a mask of the grasps already drawn (updated in place; start with ``{}``).
    per_object: grasps drawn per object.
    min_inward: only grasps whose world approach has ``a · SHELF_INWARD ≥ min_inward`` (None: all).
    rng: randomness of the draw.
  """
  cls, pos, rot, valid = _scene_numpy(scene)
  inward = np.asarray(SHELF_INWARD)
  parts = []
  for s in np.flatnonzero(valid):
    g = table.get(int(cls[s]))
    if g is None or len(g) == 0:
      continue
    r, p = rot[s], pos[s]
    if s not in used:
      ok = np.ones(len(g), bool)
      if min_inward is not None:
        ok &= (g.approach.astype(np.float64) @ r.T) @ inward >= min_inward
      used[s] = ~ok  # grasps never to draw
    free = np.flatnonzero(~used[s])
    if len(free) == 0:
      continue
    pick = free[rng.choice(len(free), min(per_object, len(free)), replace=False)]
    used[s][pick] = True
    tf = lambda x: x[pick].astype(np.float64) @ r.T  # noqa: E731
    parts.append(SceneGrasps(np.full(len(pick), s, np.int64), tf(g.contact1) + p, tf(g.contact2) + p,
                             tf(g.baseline), tf(g.approach), g.width[pick].astype(np.float64)))
  return SceneGrasps.concat(parts) if parts else SceneGrasps.empty()


def _box_polytope(lo, hi):
  lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
  eye = np.eye(3)
  planes = np.concatenate([np.concatenate([-eye, -lo[:, None]], 1), np.concatenate([eye, hi[:, None]], 1)])
  verts = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T
  return planes, verts


@functools.lru_cache(maxsize=64)
def _class_edges(obj) -> np.ndarray:
  return ap.polytope_edge_directions(obj.vertices)


def prefilter_collisions(scene: Scene, grasps: SceneGrasps, library: ObjectLibrary, shelf: ShelfSpec,
                         spec: GripperSpec, approach_distance: float, open_margin: float,
                         tolerance: float = 1e-4) -> np.ndarray:
  """A fast screen that only flags certain collisions: True where a grasp surely collides (numpy).

  The boxes of the fingers and the palm (`antipodal.gripper_boxes`, fingers open at
  ``min(w + open_margin, max_width)``), swept back along −a by ``approach_distance`` (the grasp pose and
  the straight pre-grasp approach), a box inscribed in the wrist capsule (swept likewise) and boxes
  inscribed in the forearm capsule at the grasp and at the pre-grasp pose are tested against every
  valid object's polytope and every shelf board with the exact separating-axis test
  (`antipodal.boxes_overlap_polytope` with edge axes). Every box lies inside the gripper's swept volume,
  so a flagged grasp does collide; one that passes still needs the full check (capsules, the exit out of
  the shelf). Overlaps shallower than ``tolerance`` do not count. (An exact check with a safety margin
  flags a superset of these, so the screen is sound for any margin.)
  """
  n = len(grasps)
  out = np.zeros(n, bool)
  if n == 0:
    return out
  cls, opos, orot, valid = _scene_numpy(scene)
  t, r = ap.grasp_poses(grasps.contact1, grasps.baseline, grasps.approach, grasps.width)
  opening = np.minimum(grasps.width + open_margin, spec.max_width)
  centres, halves = ap.gripper_boxes(spec, opening, approach_distance, wrist="inscribed")  # (G, M, 3), (M, 3)
  wc = t[:, None, :] + np.einsum("gij,gmj->gmi", r, centres)
  axes = np.broadcast_to(r[:, None], wc.shape + (3,))
  hal = np.broadcast_to(halves, wc.shape)
  # forearm: a world-aligned capsule from the wrist end towards −y; inscribed boxes at both path ends
  rad, length = spec.forearm_radius, spec.forearm_length
  fh = np.array([rad / math.sqrt(2.0), 0.5 * length, rad / math.sqrt(2.0)])
  for back in (0.0, approach_distance):
    wrist = t + r @ np.array([0.0, 0.0, spec.wrist_end]) - back * r[:, :, 2]
    fc = wrist - np.array([0.0, 0.5 * length, 0.0])
    wc = np.concatenate([wc, fc[:, None]], 1)
    axes = np.concatenate([axes, np.broadcast_to(np.eye(3), (n, 1, 3, 3))], 1)
    hal = np.concatenate([hal, np.broadcast_to(fh, (n, 1, 3))], 1)
  ext = np.einsum("gmij,gmj->gmi", np.abs(axes), hal)
  blo, bhi = wc - ext, wc + ext  # (G, M, 3) world bounds of every box
  obstacles = []
  for s in np.flatnonzero(valid):
    obj = library.classes[int(cls[s]) - 1]
    planes = np.asarray(obj.planes, np.float64)
    nw = planes[:, :3] @ orot[s].T
    obstacles.append((np.concatenate([nw, (planes[:, 3] + nw @ opos[s])[:, None]], 1),
                      np.asarray(obj.vertices, np.float64) @ orot[s].T + opos[s], _class_edges(obj) @ orot[s].T))
  for blo_b, bhi_b in zip(*shelf.boxes()):
    obstacles.append(_box_polytope(blo_b, bhi_b) + (np.eye(3),))
  for planes, verts, edges in obstacles:
    vlo, vhi = verts.min(0), verts.max(0)
    near = ~out[:, None] & np.all((blo <= vhi) & (bhi >= vlo), axis=-1)  # (G, M)
    gi, mi = np.nonzero(near)
    if len(gi) == 0:
      continue
    hit = ap.boxes_overlap_polytope(wc[gi, mi], axes[gi, mi], hal[gi, mi], planes, verts, edges, tolerance)
    out[gi[hit]] = True
  return out


def _default_collision_fn():
  from msmem_jax.sim.grasp_collisions import scene_grasp_collisions  # pylint: disable=import-outside-toplevel
  return scene_grasp_collisions


def _collision_config(config: GraspDataConfig):
  """The exact checker's config: the same pre-grasp path and opening as the sampler and the prefilter."""
  return CollisionConfig(margin=config.collision_margin, approach_distance=config.antipodal.approach_distance,
                         open_margin=2.0 * config.antipodal.finger_clearance)


def _free_mask(result) -> np.ndarray:
  free = getattr(result, "free", result)
  return np.asarray(free, bool)


def _ground_truth_steps(scene: Scene, table: Mapping[int, ap.ObjectGrasps], rng: np.random.Generator,
                        config: GraspDataConfig, library: ObjectLibrary, shelf: ShelfSpec):
  """`scene_ground_truth` as a generator: yields the exact checks it needs, receives their free masks.

  Yields ``(pos (C, 3), rot (C, 3, 3), width (C,))`` float32 batches of ``C = config.check_batch``
  grasps (padded with copies of the first); the caller sends back the ``(C,)`` free mask of each
  (padding rows are ignored). Returns ``(grasps, stats)``. All randomness is drawn from ``rng`` in the
  same order whoever runs the checks, so a scene's result does not depend on how checks are batched.
  """
  spec = config.antipodal.gripper
  target = int(rng.integers(config.num_gt[0], config.num_gt[1] + 1))
  used: dict[int, np.ndarray] = {}
  stats = dict(candidates=0, prefiltered=0, checked=0, free=0)
  free_parts: list[SceneGrasps] = []
  queue: list[SceneGrasps] = []
  n_free, checks, rounds = 0, 0, 0
  open_margin = 2.0 * config.antipodal.finger_clearance
  while n_free < target and checks < config.max_checks:
    pending = sum(len(q) for q in queue)
    if pending < config.check_batch and rounds < config.candidate_rounds:
      cand = draw_candidates(scene, table, used, config.candidates_per_object, config.min_inward_approach, rng)
      rounds += 1
      stats["candidates"] += len(cand)
      if len(cand):
        hit = prefilter_collisions(scene, cand, library, shelf, spec, config.antipodal.approach_distance,
                                   open_margin)
        surv = cand.take(np.flatnonzero(~hit))
        stats["prefiltered"] += len(surv)
        queue.append(surv.take(rng.permutation(len(surv))))
      continue
    if pending == 0:
      break
    pool = SceneGrasps.concat(queue)
    batch, rest = pool.take(np.arange(min(config.check_batch, len(pool)))), pool.take(
        np.arange(min(config.check_batch, len(pool)), len(pool)))
    queue = [rest]
    k = len(batch)
    pad = np.r_[np.arange(k), np.zeros(config.check_batch - k, np.int64)]  # fixed size: one compile
    padded = batch.take(pad)
    t, r = ap.grasp_poses(padded.contact1, padded.baseline, padded.approach, padded.width)
    free = _free_mask((yield (np.asarray(t, np.float32), np.asarray(r, np.float32),
                              np.asarray(padded.width, np.float32))))[:k]
    checks += 1
    stats["checked"] += k
    free_parts.append(batch.take(np.flatnonzero(free)))
    n_free += int(free.sum())
  stats["free"] = n_free
  gt = SceneGrasps.concat(free_parts) if free_parts else SceneGrasps.empty()
  if len(gt) > target:
    gt = gt.take(np.sort(rng.choice(len(gt), target, replace=False)))
  return gt.take(rng.permutation(len(gt))), stats


def scene_ground_truth(scene: Scene, table: Mapping[int, ap.ObjectGrasps], rng: np.random.Generator,
                       config: GraspDataConfig, library: ObjectLibrary | None = None, shelf: ShelfSpec | None = None,
                       collision_fn: CollisionFn | None = None) -> tuple[SceneGrasps, dict]:
  """Collision-free GT grasps of one scene (App. C step ii), at most ``config.num_gt[1]``.

  Candidates come from ``table`` (object-frame antipodal grasps per class id), are screened by
  `prefilter_collisions` and checked exactly by ``collision_fn`` (default
  `msmem_jax.sim.grasp_collisions.scene_grasp_collisions`; called as ``fn(scene, pos, rot, width,
  library=, shelf=, spec=[, config=])`` and returning an object with a ``free`` mask, or the mask) in
  batches of ``config.check_batch`` (padded, so it compiles once). `batch_ground_truth` does the same
  for many scenes at once, their checks sharded over devices.

  Returns:
    ``(grasps, stats)``: the kept GT grasps (random order) and counts (candidates, prefiltered
    survivors, checked, free).
  """
  library = library or default_library()
  shelf = shelf or ShelfSpec()
  fn = collision_fn or _default_collision_fn()
  kwargs = dict(library=library, shelf=shelf, spec=config.antipodal.gripper)
  ccfg = _collision_config(config) if collision_fn is None else None
  if ccfg is not None:
    kwargs["config"] = ccfg
  steps = _ground_truth_steps(scene, table, rng, config, library, shelf)
  try:
    request = next(steps)
    while True:
      request = steps.send(fn(scene, *request, **kwargs))
  except StopIteration as stop:
    return stop.value


@functools.lru_cache(maxsize=16)
def _sharded_checker(library: ObjectLibrary, shelf: ShelfSpec, spec: GripperSpec, ccfg, mesh):
  """``(active (W,), scenes (W, ...), pos (W, C, 3), rot (W, C, 3, 3), width (W, C)) -> free (W, C)``.

  Sharded over the scene axis of ``mesh``; each device runs its scenes one at a time (`jax.lax.map`),
  so the culling branch of the exact check stays a real branch, and inactive rows are skipped.
  """
  from msmem_jax import distributed  # pylint: disable=import-outside-toplevel
  from msmem_jax.sim.grasp_collisions import scene_grasp_collisions  # pylint: disable=import-outside-toplevel

  def one(active, scene, pos, rot, width):
    def check():
      return scene_grasp_collisions(scene, pos, rot, width, library=library, shelf=shelf, spec=spec, config=ccfg).free

    return jax.lax.cond(active, check, lambda: jnp.zeros(width.shape, bool))

  return distributed.sharded_vmap(one, mesh, sequential=True)


def batch_ground_truth(scenes: Sequence[Scene], table: Mapping[int, ap.ObjectGrasps],
                       rngs: Sequence[np.random.Generator], config: GraspDataConfig,
                       library: ObjectLibrary | None = None, shelf: ShelfSpec | None = None,
                       collision_fn: CollisionFn | None = None, mesh=None,
                       width: int | None = None) -> list[tuple[SceneGrasps, dict]]:
  """`scene_ground_truth` of several scenes, their exact checks batched and sharded over ``mesh``.

  The scenes advance in lockstep: every round, each scene still searching contributes its next check
  batch, and one sharded call (`msmem_jax.distributed.sharded_vmap` over the scene axis, scenes dealt
  round-robin to the devices) checks them all. Each scene draws from its own ``rng`` exactly as
  `scene_ground_truth` does, so results do not depend on the device count, the batch or its order.
  A custom ``collision_fn`` has no batched form: it is called scene by scene on the host.

  Args:
    scenes: unbatched `Scene` values. rngs: one generator per scene.
    table, config, library, shelf, collision_fn: as in `scene_ground_truth`.
    mesh: the device `Mesh` (default `msmem_jax.distributed.default_mesh()`).
    width: scene rows per sharded call (rounded up to a multiple of the mesh size; default
      ``len(scenes)``); keep it fixed across calls so the check compiles once.

  Returns:
    ``[(grasps, stats), ...]`` per scene.
  """
  from msmem_jax import distributed  # pylint: disable=import-outside-toplevel

  if len(scenes) != len(rngs):
    raise ValueError(f"rngs must hold one generator per scene: {len(rngs)} for {len(scenes)} scenes")
  library = library or default_library()
  shelf = shelf or ShelfSpec()
  if collision_fn is not None:
    return [scene_ground_truth(s, table, g, config, library, shelf, collision_fn) for s, g in zip(scenes, rngs)]
  if not scenes:
    return []
  mesh = distributed.default_mesh() if mesh is None else mesh
  ndev = distributed.mesh_size(mesh)
  per_dev = -(-max(int(width or len(scenes)), 1) // ndev)
  w = per_dev * ndev
  checker = _sharded_checker(library, shelf, config.antipodal.gripper, _collision_config(config), mesh)
  results: list = [None] * len(scenes)
  pending: dict[int, tuple] = {}
  gens = [_ground_truth_steps(s, table, g, config, library, shelf) for s, g in zip(scenes, rngs)]

  def advance(b, value=None, first=False):
    try:
      pending[b] = next(gens[b]) if first else gens[b].send(value)
    except StopIteration as stop:
      pending.pop(b, None)
      results[b] = stop.value

  for b in range(len(scenes)):
    advance(b, first=True)
  host = [jax.tree.map(np.asarray, s) for s in scenes]
  while pending:
    todo = sorted(pending)
    for start in range(0, len(todo), w):
      group = todo[start:start + w]
      j = np.arange(len(group))
      rows = (j % ndev) * per_dev + j // ndev  # deal the scenes round-robin over the devices
      src = np.full(w, group[0])
      src[rows] = group
      active = np.zeros(w, bool)
      active[rows] = True
      sc = jax.tree.map(lambda *x: np.stack(x), *[host[b] for b in src])
      req = [np.stack([pending[b][k] for b in src]) for k in range(3)]
      placed = distributed.shard_batch((active, sc) + tuple(req), mesh)
      free = distributed.unshard(checker(*placed.tree))
      for b, row in zip(group, rows):
        advance(b, free[row])
  return results
