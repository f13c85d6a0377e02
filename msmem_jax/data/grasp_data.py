r"""FE-vMF training data (MS-MEM App. B–C): shelf point clouds with per-point contact-grasp labels.

One example = one random shelf scene (`msmem_jax.sim.scene.sample_scene`, 30–45 % fill; resting poses,
optionally settled with C MuJoCo):

1. **point cloud** — depth from 3–10 random views of the 300-view pool (`msmem_jax.sim.render`,
   ray-cast), back-projected, merged, cropped to the grid of ``config.grid`` (the shelf interior and the
   inner faces of its boards), voxel-downsampled on that grid (one measured point per voxel, chosen at
   random) and subsampled/padded to ``num_points`` with a mask. ``source="fpp"`` instead fuses the same
   views into a geometric belief (`msmem_jax.belief.integrate_observation`, weights ``fpp_observation``) and
   takes its frontier point projection (`msmem_jax.grasp.fpp`, Eq. 12; voxel centres). With ``fpp_stride``
   (the ``small`` preset) that is UGS's own surface — every pool view at that stride, shelf boards excluded —
   and the example also holds each point's belief features (``point_normal``, ``point_occ``,
   ``point_uncertainty``: FE-vMF's inputs, `msmem_jax.models.fevmf.point_features`).
2. **ground-truth grasps** — the object-frame antipodal grasps of every object
   (`msmem_jax.grasp.antipodal`, 1e5 per class, cached) are moved to the object poses; candidates are
   drawn per object, screened by a fast conservative box test (`prefilter_collisions`: gripper boxes
   swept along the pre-grasp approach and the forearm, against every object and shelf board), and the
   survivors are checked exactly with `msmem_jax.sim.grasp_collisions.scene_grasp_collisions` (gripper, the
   whole approach path from outside the shelf, the shelf boards) in fixed-size batches until enough
   collision-free grasps are found. 100–400 of them are kept (the count drawn uniformly per scene).
3. **labels** — every GT grasp gives two contacts, ``c`` with baseline ``b`` and ``c' = c + w·b`` with
   ``−b`` (so ``b†`` always points towards the other finger), both with the grasp's approach and width.
   A point is positive (``q† = 1``) when its nearest GT contact lies within ``label_radius``; its
   ``a†``, ``b†``, ``w†`` are those of that contact. The paper uses 2 mm (App. B), which is below the
   point spacing here (one point per 5 mm voxel, ≈ 4.6 mm between camera rays at stride 4 and 0.5 m):
   with 2 mm almost no point would be positive, so the default radius is 5 mm (≥ the half-diagonal of
   a 5 mm voxel, 4.3 mm, so every visible contact has a point within reach; Contact-GraspNet's value).

Shapes of one example (``N = num_points``, ``M = num_gt[1]``, ``S = scene.capacity``, ``V = num_views[1]``):

==================  ==========  ========  ====================================================
key                 shape       dtype     meaning
==================  ==========  ========  ====================================================
points              (N, 3)      float32   world points (metres); zeros where ``point_mask`` is off
point_mask          (N,)        bool      real (True) or padding
point_class         (N,)        int16     class id of the surface (0 shelf, 1..K objects, −1 padding)
point_normal        (N, 3)      float32   ``fpp_stride`` only: occupancy normal of the belief at the point
point_occ           (N,)        float32   ``fpp_stride`` only: E[occupancy] of its voxel
point_uncertainty   (N,)        float32   ``fpp_stride`` only: 2/(α+β) of its voxel
q                   (N,)        bool      q†: a GT contact lies within ``label_radius``
approach            (N, 3)      float32   a† of the nearest GT contact (zeros where q† is 0)
baseline            (N, 3)      float32   b† (towards the other finger; zeros where q† is 0)
width               (N,)        float32   w† (0 where q† is 0)
contact_index       (N,)        int32     nearest GT contact (``2·gt + finger``; −1 padding/no GT)
contact_distance    (N,)        float32   distance to it (inf where none)
gt_contact1         (M, 3)      float32   GT grasps: first contact c
gt_contact2         (M, 3)      float32   second contact c + w·b
gt_baseline         (M, 3)      float32   b (unit, c → c')
gt_approach         (M, 3)      float32   a (unit, ⟂ b)
gt_width            (M,)        float32   w
gt_slot             (M,)        int16     scene slot of the grasped object (−1 padding)
gt_mask             (M,)        bool      real GT grasp
scene_class_id      (S,)        int32     the scene (`Scene` fields)
scene_pos           (S, 3)      float32
scene_quat          (S, 4)      float32   (w, x, y, z)
scene_valid         (S,)        bool
view_ids            (V,)        int32     pool views used (−1 padding)
num_views           ()          int32
scene_index         ()          int64     global scene index (shard = f(seed, index))
num_candidates      ()          int32     candidates drawn / prefilter survivors / exactly checked /
num_prefiltered     ()          int32       free among the checked
num_checked         ()          int32
num_free            ()          int32
==================  ==========  ========  ====================================================

Scale-out (`msmem_jax.distributed`): the JAX-heavy stages take a device ``mesh`` (default: all local
devices) and shard their batch axis over it — the (scene, view) pairs of a batch of scenes for the
renderer, the scenes of a batch for the exact collision checks (run in lockstep, one sharded call per
round). Each device runs the same per-item program whatever the device count, so the data are the same
(byte for byte) on 1 or N devices and for any ``batch_scenes``. Several processes (hosts) each write
their own block of shards (`generate_grasp_data`, ``process``).

A shard stacks ``shard_size`` examples along a leading axis. Everything in example ``j`` derives from
``(seed, j)`` — the scene key is ``fold_in(key(seed), j)``, host randomness ``SeedSequence([seed, j])``
— and the antipodal tables from ``antipodal_seed`` (default: the job seed), so shards regenerate
bit for bit (`msmem_jax.data.shards`).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from msmem_jax import distributed
from msmem_jax.data import shards as shard_io
from msmem_jax.data.grasp_config import GraspDataConfig
from msmem_jax.data.pointcloud import contact_labels, merged_point_cloud, voxel_downsample
from msmem_jax.data.scene_grasps import (SHELF_INWARD, CollisionFn, SceneGrasps, batch_ground_truth, draw_candidates,
                                         prefilter_collisions, scene_ground_truth)
from msmem_jax.geometry.camera import ViewPool
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.sim import antipodal as ap
from msmem_jax.sim.library import default_library
from msmem_jax.sim.render import CastConfig, render_views
from msmem_jax.sim.scene import sample_scene
from msmem_jax.sim.types import ObjectLibrary, Scene, ShelfSpec

__all__ = ["DATASET_NAME", "SHELF_INWARD", "GraspDataConfig", "GraspResources", "SceneGrasps", "build_resources",
           "contact_labels", "draw_candidates", "generate_grasp_data", "make_shard", "merged_point_cloud",
           "prefilter_collisions", "scene_ground_truth", "scene_key", "scene_rng", "voxel_downsample"]

DATASET_NAME = "msmem_grasp_data"


# ------------------------------------------------------------------------------------ randomness
def scene_key(seed: int, index: int):
  """The `jax.random` key of scene ``index`` of a job: ``fold_in(key(seed), index)``."""
  return jax.random.fold_in(jax.random.key(int(seed)), int(index))


def scene_rng(seed: int, index: int, stream: int = 0) -> np.random.Generator:
  """Host randomness of scene ``index`` (views, candidates, subsampling)."""
  return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), int(stream)]))


# ------------------------------------------------------------------------------------- rendering
@functools.lru_cache(maxsize=8)
def _renderer(library: ObjectLibrary, shelf: ShelfSpec, far: float, mesh):
  """Sharded vmap over (scene, one-view pool) pairs: ``(scenes (P, ...), pools (P, 1, ...)) -> (depth, cls)``."""
  cast = CastConfig()

  def one(scene, pool):
    d, c = render_views(scene, pool, library, shelf, far, True, cast)
    return d[0], c[0]

  return distributed.sharded_vmap(one, mesh)


def _render_pairs(scenes: Sequence[Scene], pairs: np.ndarray, pool: ViewPool, config: GraspDataConfig,
                  library: ObjectLibrary, shelf: ShelfSpec, mesh=None):
  """Depth/class images ``(P, rows·cols)`` of (scene, view) ``pairs`` ``(P, 2)``.

  The pairs axis is sharded over ``mesh`` (default `distributed.default_mesh()`): each call renders
  ``render_batch`` pairs per device (padded), so every device runs the same program whatever their count.
  """
  mesh = distributed.default_mesh() if mesh is None else mesh
  fn = _renderer(library, shelf, float(config.far), mesh)
  stacked = jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]), *scenes)
  arr = _pool_arrays(config.view_stride)
  b = config.render_batch * distributed.mesh_size(mesh)
  depth, cls = [], []
  for s in range(0, len(pairs), b):
    chunk = pairs[s:s + b]
    sc = jax.tree.map(lambda x: x[chunk[:, 0]], stacked)
    sub = pool.replace(**{name: a[chunk[:, 1]][:, None] for name, a in arr.items()})
    batch = distributed.shard_batch((sc, sub), mesh, multiple=config.render_batch)
    d, c = distributed.unshard(fn(*batch.tree), batch.size)
    depth.append(d.reshape(batch.size, -1))
    cls.append(c.reshape(batch.size, -1))
  return np.concatenate(depth), np.concatenate(cls)


@functools.lru_cache(maxsize=4)
def _pool(stride: int) -> ViewPool:
  return ViewPool.default(stride=stride)


@functools.lru_cache(maxsize=4)
def _pool_arrays(stride: int) -> dict[str, np.ndarray]:
  """The pool's arrays on the host (indexing them never compiles a gather)."""
  pool = _pool(stride)
  return dict(poses=np.asarray(pool.poses), origins=np.asarray(pool.origins), directions=np.asarray(pool.directions),
              depth_factor=np.asarray(pool.depth_factor))


@functools.lru_cache(maxsize=4)
def _fpp_fns(config: GraspDataConfig, shelf: ShelfSpec):
  from msmem_jax.belief import expected_occupancy, integrate_observation, occupancy_uncertainty  # pylint: disable=import-outside-toplevel
  from msmem_jax.grasp.fpp import frontier_point_projection  # pylint: disable=import-outside-toplevel

  grid, stride, obs = config.grid_spec, config.view_stride, config.fpp_observation
  intr = _pool(stride).intrinsics
  observe = jax.jit(lambda bel, d, c, pose: integrate_observation(bel, d, c, intr, pose, grid, obs, stride=stride))
  n, th, far = config.num_points, float(config.fpp_threshold), float(config.far)
  if config.fpp_stride is None:  # the observed views' surface, boards included
    fpp = jax.jit(lambda bel, sub, key: frontier_point_projection(bel, sub, grid, key, n, th, far=far))
  else:  # UGS's: every pool view at fpp_stride, boards excluded; with the points' features
    fpp_pool = _pool(int(config.fpp_stride))

    @jax.jit
    def fpp(bel, key):
      sp = frontier_point_projection(bel, fpp_pool, grid, key, n, th, far=far, shelf=shelf)
      return sp, expected_occupancy(bel).reshape(-1)[sp.voxel], occupancy_uncertainty(bel).reshape(-1)[sp.voxel]

  return observe, fpp


def _fpp_cloud(depth, cls, views, raw, raw_cls, config: GraspDataConfig, library: ObjectLibrary, shelf: ShelfSpec,
               key):
  """The FPP points of the fused views: ``(points, mask, class, extra)`` (``extra``: the per-point features of a
  config with ``fpp_stride``, else empty)."""
  from msmem_jax.belief import uniform_prior  # pylint: disable=import-outside-toplevel

  grid = config.grid_spec
  pool = _pool(config.view_stride)
  observe, fpp = _fpp_fns(config, shelf)
  rows, cols = pool.image_shape
  bel = uniform_prior(grid, library.n_classes)
  poses = _pool_arrays(config.view_stride)["poses"]
  for d, c, v in zip(depth, cls, views):
    bel = observe(bel, jnp.asarray(d.reshape(rows, cols)), jnp.asarray(c.reshape(rows, cols)), jnp.asarray(poses[v]))
  extra = {}
  if config.fpp_stride is None:
    vv = np.r_[views, np.repeat(views[:1], config.num_views[1] - len(views))]  # fixed count; repeats change nothing
    sub = pool.replace(**{name: jnp.asarray(a[vv]) for name, a in _pool_arrays(config.view_stride).items()})
    sp = fpp(bel, sub, key)
  else:
    sp, prob, unc = fpp(bel, key)
  pts = np.array(sp.points, np.float32)
  mask = np.array(sp.valid, bool)
  if config.fpp_stride is not None:
    extra = dict(point_normal=np.where(mask[:, None], np.asarray(sp.normals), 0.0).astype(np.float32),
                 point_occ=np.where(mask, np.asarray(prob), 0.0).astype(np.float32),
                 point_uncertainty=np.where(mask, np.asarray(unc), 0.0).astype(np.float32))
  pcls = np.full(len(pts), -1, np.int16)
  if mask.any() and len(raw):
    _, j = cKDTree(raw).query(pts[mask].astype(np.float64), k=1)
    pcls[mask] = raw_cls[j]
  pts[~mask] = 0.0
  return pts, mask, pcls, extra


# ----------------------------------------------------------------------------------------- shards
@dataclasses.dataclass(frozen=True, eq=False)
class GraspResources:
  """What every shard of a job shares (built once per process by `build_resources`).

  Attributes:
    library: the object library. shelf: the shelf.
    table: class id → object-frame `antipodal.ObjectGrasps`.
    collision_fn: the exact collision check (None: `scene_grasp_collisions`).
  """

  library: ObjectLibrary
  shelf: ShelfSpec
  table: Mapping[int, ap.ObjectGrasps]
  collision_fn: CollisionFn | None


def _sample(seed: int, index: int, config: GraspDataConfig, library: ObjectLibrary, shelf: ShelfSpec) -> Scene:
  key = scene_key(seed, index)
  for attempt in range(8):  # a failed placement draws again, deterministically
    try:
      scene = sample_scene(jax.random.fold_in(key, attempt) if attempt else key, config.scene, library, shelf)
      break
    except RuntimeError:
      if attempt == 7:
        raise
  if config.settle_duration > 0:
    from msmem_jax.sim import physics  # pylint: disable=import-outside-toplevel

    state = physics.init_state(scene, library, shelf)
    state, _ = physics.settle(state, config.settle_duration, nthread=1, warn=False)
    state = physics.remove_fallen(state)
    scene = state.scene(0)
  return scene


def make_shard(index: int, seed: int, config: GraspDataConfig, resources: "GraspResources | None" = None,
               timings: dict | None = None, advance: Callable[[int], None] | None = None, mesh=None,
               batch_scenes: int | None = None) -> dict[str, np.ndarray]:
  """The arrays of shard ``index`` of the job ``(seed, config)`` (a pure function of these).

  The shard's scenes are processed ``batch_scenes`` at a time: the views of all scenes of a batch are
  rendered in sharded calls over the (scene, view) pairs, and their exact grasp collision checks run in
  lockstep, one sharded call per round (`scene_grasps.batch_ground_truth`). Scene sampling, point
  clouds, the prefilter and the labels stay on the host (numpy / C MuJoCo). Every scene's randomness
  comes from ``(seed, scene index)`` only, so the result is the same for any mesh and batch size.

  Args:
    index: shard index.
    seed: job seed.
    config: `GraspDataConfig`.
    resources: library, shelf, antipodal table and collision function (built from the config when None).
    timings: optional dict that accumulates seconds per stage (scene, render, cloud, grasps, labels).
    advance: optional progress callback, called with the number of scenes finished after every batch.
    mesh: the device `jax.sharding.Mesh` the batched stages shard over (default
      `msmem_jax.distributed.default_mesh()`: all local devices).
    batch_scenes: scenes per batch (default: the whole shard). Larger batches keep more devices busy
      and need more memory; the data does not change.

  Returns:
    ``{key: (S, ...)}`` stacked examples (see the module docstring).
  """
  res = resources or build_resources(seed, config)
  timings = timings if timings is not None else {}
  mesh = distributed.default_mesh() if mesh is None else mesh
  idx = list(config.shard_scenes(index))
  if batch_scenes is None:
    batch_scenes = config.shard_size
  if isinstance(batch_scenes, bool) or not isinstance(batch_scenes, (int, np.integer)) or batch_scenes < 1:
    raise ValueError(f"batch_scenes must be a positive integer or None, got {batch_scenes!r}")
  width = min(int(batch_scenes), config.shard_size)  # fixed per job: the batched checks compile once
  examples = []
  for s in range(0, len(idx), width):
    examples += _make_examples(idx[s:s + width], seed, config, res, timings, mesh, width)
    if advance is not None:
      advance(len(idx[s:s + width]))
  return {k: np.stack([e[k] for e in examples]) for k in examples[0]}


def _make_examples(idx: Sequence[int], seed: int, config: GraspDataConfig, res: "GraspResources", timings: dict,
                   mesh, width: int) -> list[dict[str, np.ndarray]]:
  """The examples of the global scene indices ``idx`` (one batch; see `make_shard`)."""
  clock = time.perf_counter

  def tick(name, t0):
    timings[name] = timings.get(name, 0.0) + clock() - t0

  lib, shelf = res.library, res.shelf
  pool = _pool(config.view_stride)
  grid = config.grid_spec
  t0 = clock()
  scenes = [_sample(seed, j, config, lib, shelf) for j in idx]
  rngs = [scene_rng(seed, j) for j in idx]
  vmax = config.num_views[1]
  views = []
  for rng in rngs:
    k = int(rng.integers(config.num_views[0], vmax + 1))
    views.append(np.sort(rng.choice(pool.num_views, k, replace=False)))
  pairs = np.array([(s, v) for s, vs in enumerate(views) for v in vs], np.int64)
  tick("scene", t0)
  t0 = clock()
  depth, cls = _render_pairs(scenes, pairs, pool, config, lib, shelf, mesh)
  tick("render", t0)
  t0 = clock()
  arr = _pool_arrays(config.view_stride)
  clouds = []
  for s, (j, rng, vs) in enumerate(zip(idx, rngs, views)):
    rows = np.flatnonzero(pairs[:, 0] == s)
    pts, mask, pcls, raw, raw_cls = merged_point_cloud(
        depth[rows], cls[rows], arr["poses"][vs, :3, 3], arr["directions"][vs], arr["depth_factor"][vs], grid,
        config.num_points, rng)
    extra = {}
    if config.source == "fpp":
      pts, mask, pcls, extra = _fpp_cloud(depth[rows], cls[rows], vs, raw, raw_cls, config, lib, shelf,
                                          jax.random.fold_in(scene_key(seed, j), 1))
    clouds.append((pts, mask, pcls, extra))
  tick("cloud", t0)
  t0 = clock()
  truth = batch_ground_truth(scenes, res.table, rngs, config, lib, shelf, res.collision_fn, mesh, width)
  tick("grasps", t0)
  t0 = clock()
  examples = []
  m = config.num_gt[1]
  for j, scene, vs, (pts, mask, pcls, extra), (gt, stats) in zip(idx, scenes, views, clouds, truth):
    n_gt = len(gt)
    pad3 = lambda x: np.concatenate([np.asarray(x, np.float32), np.zeros((m - n_gt, 3), np.float32)])  # noqa: E731
    gt_mask = np.arange(m) < n_gt
    ex = dict(
        points=pts, point_mask=mask, point_class=pcls,
        gt_contact1=pad3(gt.contact1), gt_contact2=pad3(gt.contact2), gt_baseline=pad3(gt.baseline),
        gt_approach=pad3(gt.approach),
        gt_width=np.r_[np.asarray(gt.width, np.float32), np.zeros(m - n_gt, np.float32)],
        gt_slot=np.r_[np.asarray(gt.slot, np.int16), np.full(m - n_gt, -1, np.int16)], gt_mask=gt_mask,
        scene_class_id=np.asarray(scene.class_id, np.int32), scene_pos=np.asarray(scene.pos, np.float32),
        scene_quat=np.asarray(scene.quat, np.float32), scene_valid=np.asarray(scene.valid, bool),
        view_ids=np.r_[vs, np.full(vmax - len(vs), -1)].astype(np.int32), num_views=np.int32(len(vs)),
        scene_index=np.int64(j), num_candidates=np.int32(stats["candidates"]),
        num_prefiltered=np.int32(stats["prefiltered"]), num_checked=np.int32(stats["checked"]),
        num_free=np.int32(stats["free"]), **extra)
    ex.update(contact_labels(pts, mask, ex["gt_contact1"], ex["gt_contact2"], ex["gt_baseline"], ex["gt_approach"],
                             ex["gt_width"], gt_mask, config.label_radius))
    examples.append(ex)
  tick("labels", t0)
  return examples


def build_resources(seed: int, config: GraspDataConfig, library: ObjectLibrary | None = None,
                    shelf: ShelfSpec | None = None, collision_fn: CollisionFn | None = None,
                    cache_dir: str | None = None) -> GraspResources:
  """Library, shelf, the antipodal grasp table (cached in ``cache_dir``) and the collision function."""
  library = library or default_library()
  shelf = shelf or ShelfSpec()
  aseed = seed if config.antipodal_seed is None else int(config.antipodal_seed)
  table = ap.grasp_table(library, config.antipodal, aseed, cache_dir=cache_dir)
  return GraspResources(library, shelf, table, collision_fn)


def generate_grasp_data(out: str, config: GraspDataConfig | None = None, seed: int = 0, resume: bool = False,
                        progress: bool = True, collision_fn: CollisionFn | None = None,
                        library: ObjectLibrary | None = None, shelf: ShelfSpec | None = None,
                        shards: Sequence[int] | None = None, timings: dict | None = None, mesh=None,
                        batch_scenes: int | None = None, process: tuple[int, int] | None = None) -> dict:
  """Run (or resume) the FE-vMF data job into the folder ``out``.

  Args:
    out: dataset folder (`msmem_jax.data.shards` layout; the antipodal tables are cached in
      ``out/antipodal``).
    config: `GraspDataConfig` (default: App. C sizes).
    seed: job seed.
    resume: continue an interrupted job (complete, checksum-valid shards are kept).
    progress: tqdm bar over scenes.
    collision_fn: the exact grasp collision check (default `scene_grasp_collisions`).
    library, shelf: object library and shelf (defaults).
    shards: only these shard indices.
    timings: optional dict accumulating seconds per stage.
    mesh: the device `jax.sharding.Mesh` of the batched stages (default: all local devices).
    batch_scenes: scenes per batch (default: a shard's); see `make_shard`.
    process: ``(index, count)`` of this writer among several (default ``(jax.process_index(),
      jax.process_count())``). With ``count > 1`` the process writes only the shards it owns
      (`msmem_jax.distributed.process_slice` over the shards) into its own part manifest; under
      `jax.distributed` every process then waits at a barrier and process 0 merges the parts into
      ``manifest.json`` (`shards.merge_parts`). An explicit ``process`` in a single JAX process (e.g.
      independent jobs started by a scheduler) returns the part manifest; merge with
      `shards.merge_parts` or a later ``resume=True`` run.

  Returns:
    The manifest dict (the merged one under `jax.distributed`, else this writer's).
  """
  config = config or GraspDataConfig()
  library = library or default_library()
  shelf = shelf or ShelfSpec()
  cfg_record = dict(data=config, library=[c.name for c in library.classes], shelf=shelf,
                    collision=("default" if collision_fn is None else getattr(collision_fn, "__name__", "custom")))
  job = shard_io.ShardJob(DATASET_NAME, config.num_shards, int(seed), cfg_record, config.num_scenes)
  index, count = process if process is not None else (jax.process_index(), jax.process_count())
  owned = list(distributed.process_slice(config.num_shards, index, count))
  if shards is not None:
    keep = {int(i) for i in shards}
    owned = [i for i in owned if i in keep]
  mesh = distributed.default_mesh() if mesh is None else mesh
  os.makedirs(out, exist_ok=True)
  holder: dict = {}

  def make(i, advance):
    if "res" not in holder:  # built lazily: nothing to do when every shard is already complete
      holder["res"] = build_resources(seed, config, library, shelf, collision_fn, os.path.join(out, "antipodal"))
    return make_shard(i, seed, config, holder["res"], timings, advance, mesh, batch_scenes)

  if count == 1:
    return shard_io.write_shards(out, job, make, resume=resume, progress=progress, desc="grasp data", shards=shards,
                                 report_examples=True)
  man = shard_io.write_shards(out, job, make, resume=resume, progress=progress, desc="grasp data", shards=owned,
                              report_examples=True, part=(index, count))
  if jax.process_count() > 1 and count == jax.process_count():
    distributed.barrier("msmem_grasp_data_written")
    if index == 0:
      shard_io.merge_parts(out)
    distributed.barrier("msmem_grasp_data_merged")
    man = shard_io.read_manifest(out)
  return man
