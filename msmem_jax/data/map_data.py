r"""σ_o training data (MEM §2, mem_reference §2): view sequences of settled shelf scenes, with their ground truth.

One example = one seeded shelf scene and a sequence of ``V`` distinct views of it:

1. **scene** — `msmem_jax.sim.scene.sample_scene` with the preset's `SceneConfig`, settled in C MuJoCo for the
   preset's ``settle_time`` (the episode's settling: `sim.physics.settle`, gripper parked); objects that left
   the shelf are removed (`physics.remove_fallen`). The stored objects are the settled scene.
2. **views** — ``V`` views of the preset's pool (`EpisodeConfig.pools().views`: MEM's 300 cameras). Two kinds
   of sequence, chosen per scene by `sequence_kind` (``vpp_fraction`` F: scene ``j`` is VPP iff
   ``floor((j + 1)·F) > floor(j·F)``, so a fraction F of every run of scenes is VPP, evenly spread: F = 0.5
   alternates random, VPP, random, ...; F = 0 is all random, F = 1 all VPP):

   * ``random`` — ``V`` distinct views drawn uniformly without replacement, in random order (MEM trains on
     10 random views per scene; it keeps them in index order — sort ``view_ids`` to get that);
   * ``vpp`` — the first view is the random sequence's first view; then repeatedly the best view of
     `info_gain.vpp` (the episode's `DecideParams`: ``ig``, ``vpp_top_k``, ``vpp_mode``) on the current
     geometric belief, visited views excluded. Each rendered view is fused into the belief by the agent's
     own σ_o step (`planner.agent.update` with the episode's geometric predictor), so the sequence is the one
     a view-only MEM agent would take from that start. With ``vpp_top_k = 1`` (MEM, every preset) VPP picks
     the unvisited view of highest IG(v | Φ) (`info_gain.all_view_gains`), and the job computes only that:
     the second step of the two-step utility cannot change the choice.
3. **observations** — per view, `msmem_jax.sim.render.render(scene, intrinsics, pose, library, shelf,
   stride=obs_stride)`: the episode's camera at the preset's ``obs_stride``.
4. **ground truth** — `msmem_jax.sim.groundtruth.ground_truth(scene, grid, library, shelf)` on the preset's grid.

Example layout (``V = num_views``, ``(H, W) = intrinsics.ray_grid_shape(obs_stride)``, ``S = scene.capacity``,
``(nx, ny, nz) = grid.shape``; tiny: V 4, (60, 80), S 8, (40, 20, 13); small and paper: V 10, (120, 160) and
(240, 320), S 32, (80, 40, 26) and (160, 80, 52)). A shard stacks examples along a leading axis.

==============  ==============  ===============  ==============================================================
key             shape           dtype            meaning
==============  ==============  ===============  ==============================================================
depth           (V, H, W)       float32/float16  optical-axis depth (metres), NaN where no return (``depth_dtype``)
labels          (V, H, W)       int8             class ids (0 shelf/background, 1..K objects, −1 no return)
poses           (V, 4, 4)       float32          camera-to-world pose of each view (OpenCV axes)
view_ids        (V,)            int32            the views' pool indices, in the order observed
view_gain       (V,)            float32          IG(v | Φ) of a VPP-chosen view before it (NaN: random, first)
sequence_kind   ()              int8             `SEQUENCE_RANDOM` (0) or `SEQUENCE_VPP` (1)
occupancy       (nx, ny, nz)    bool             ground-truth occupancy
class_map       (nx, ny)        int8             ground-truth top-down classes (0 background)
voxel_class     (nx, ny, nz)    int8             ground-truth voxel classes (0 free)
scene_class_id  (S,)            int32            the settled scene (`sim.types.Scene` fields; `example_scene`)
scene_pos       (S, 3)          float32          object centres (metres)
scene_quat      (S, 4)          float32          object orientations, MuJoCo (w, x, y, z)
scene_valid     (S,)            bool             real objects
scene_index     ()              int64            global scene index
==============  ==============  ===============  ==============================================================

A training step consumes ``(depth[t], labels[t], poses[t])`` for ``t = 0..V−1`` (an `agent.Observation` per
view) and the ground truth. `MapDataset` reads a dataset (examples as dicts of numpy arrays, `example_scene`) and
`MapDataset.batches` yields training batches deterministically from ``(seed, epoch, position)``.

Determinism: everything in example ``j`` derives from ``(seed, j)`` only — the scene key is
`grasp_data.scene_key` ``fold_in(key(seed), j)``, the views come from `grasp_data.scene_rng` ``(seed, j)`` and the
sequence kind from ``(vpp_fraction, j)`` — so shards are the same (byte for byte) for any shard size (per
example), batch size (``batch_scenes``) and device count, and a resumed job writes what a clean run would. The
batched JAX stages (rendering, σ_o + VPP, ground truth) are `distributed.sharded_vmap` calls over the scenes of
a batch with exactly ``device_batch`` scenes per device (padded), so each compiles once per job and runs the same
per-device program whatever the batch size or device count.

SEEDS — training data and evaluation use disjoint seed ranges. Evaluation scenes (`msmem run` /
``msmem evaluate``, scene ``i`` of a run with ``--seed s``: key ``s + i``) use seeds below `TRAIN_SEED_START`
(1000); data jobs for training start at 1000 (``msmem generate maps`` defaults to ``--seed 1000``, and warns
below it). The job seed is the seed of a whole dataset (its scenes are ``fold_in(key(seed), j)``); give separate
datasets (train / validation) separate seeds ≥ 1000.

The dataset folder is a `msmem_jax.data.shards` dataset (atomic shards, checksummed manifest recording the config,
its preset, the seed and the library; exact resume).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from typing import Callable, Iterator, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax import distributed
from msmem_jax.belief import ObservationParams, expected_occupancy
from msmem_jax.data import shards as shard_io
from msmem_jax.data.grasp_data import scene_key, scene_rng
from msmem_jax.geometry.camera import Intrinsics, ViewPool
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.info_gain import IGParams, all_view_gains, vpp
from msmem_jax.planner import agent as A
from msmem_jax.planner.predictors import GeometricPredictor, GeometricPredictorConfig
from msmem_jax.robot.gripper import GripperSpec
from msmem_jax.robot.workspace import ShelfSpec
from msmem_jax.sim import physics
from msmem_jax.sim.groundtruth import ground_truth
from msmem_jax.sim.library import default_library
from msmem_jax.sim.mjcf import ModelConfig
from msmem_jax.sim.render import render
from msmem_jax.sim.scene import SceneConfig, sample_scene
from msmem_jax.sim.types import ObjectLibrary, Scene

__all__ = ["DATASET_NAME", "PRESET_SIZES", "SEQUENCE_RANDOM", "SEQUENCE_VPP", "TRAIN_SEED_START", "MapDataConfig",
           "MapDataset", "dataset_summary", "epoch_order", "example_scene", "generate_map_data", "make_shard",
           "sequence_kind", "settled_scene"]

DATASET_NAME = "msmem_map_data"
#: The first seed of training data; evaluation uses seeds below it (module docstring, SEEDS).
TRAIN_SEED_START = 1000
SEQUENCE_RANDOM = 0
SEQUENCE_VPP = 1
#: Job sizes per preset name (scenes, scenes per shard, views per scene); other presets get ``small``'s.
#: The paper's σ_o scene count was not retrieved (mem_reference §2.6: ≤ 1000 scenes per job, 22 jobs).
PRESET_SIZES: dict[str, dict[str, int]] = {
    "tiny": dict(num_scenes=4, shard_size=2, num_views=4),
    "small": dict(num_scenes=1000, shard_size=10, num_views=10),
    "paper": dict(num_scenes=4000, shard_size=10, num_views=10),
}
_VIEW_STREAM = 0  # the `scene_rng` stream of the view draws
_DEPTH_DTYPES = ("float32", "float16")


# ------------------------------------------------------------------------------------------ config
@dataclasses.dataclass(frozen=True)
class MapDataConfig:
  """The σ_o data job (hashable). Build it from a preset with `from_preset`.

  Attributes:
    preset: the name of the preset it was built from (recorded in the manifest).
    num_scenes: scenes (examples) of the job.
    shard_size: scenes per shard.
    num_views: views per scene (V; MEM: 10).
    vpp_fraction: fraction of VPP sequences (`sequence_kind`).
    depth_dtype: ``"float32"`` or ``"float16"`` (steps of 0.5 mm below 1 m, 1 mm to the 1.5 m far plane; MEM
      stores whole millimetres). float16 shards are ≈ 3.5× smaller (small preset: ≈ 130 vs 460 kB a scene).
    grid: the ground truth's grid (the belief's).
    scene: the `SceneConfig` of the sampled scenes.
    intrinsics, obs_stride: the camera and the pixel stride of the observations.
    ig_stride: pixel stride of the pool's IG rays (VPP).
    shelf, gripper: the workspace and the gripper (parked while the scene settles).
    settle_time: seconds the sampled scene settles.
    observation: the geometric σ_o's `ObservationParams` (the VPP sequences' belief).
    ig, vpp_top_k, vpp_mode: VPP's parameters (the episode's `DecideParams`).
    device_batch: items (scenes) each device takes per call of a batched stage. Every call has exactly
      ``device_batch`` items per device (padded), so the data do not depend on ``batch_scenes`` or the device
      count. It is part of the job because XLA's vmapped programs of different widths round differently in the
      last bits (≈ 1e-6 m in depth on CPU); 1 (the default) gives exactly a jitted single-scene `render`.
  """

  preset: str = "custom"
  num_scenes: int = 4
  shard_size: int = 2
  num_views: int = 10
  vpp_fraction: float = 0.5
  depth_dtype: str = "float32"
  grid: GridSpec = GridSpec.preset("small")
  scene: SceneConfig = SceneConfig()
  intrinsics: Intrinsics = Intrinsics.mem()
  obs_stride: int = 4
  ig_stride: int = 16
  shelf: ShelfSpec = ShelfSpec()
  gripper: GripperSpec = GripperSpec()
  settle_time: float = 0.6
  observation: ObservationParams = ObservationParams()
  ig: IGParams = IGParams()
  vpp_top_k: int = 1
  vpp_mode: str = "frustum"
  device_batch: int = 1

  def __post_init__(self):
    for name in ("num_scenes", "shard_size", "num_views", "obs_stride", "ig_stride", "vpp_top_k", "device_batch"):
      v = getattr(self, name)
      if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"MapDataConfig.{name} must be a positive integer, got {v!r}")
    f = self.vpp_fraction
    if isinstance(f, bool) or not isinstance(f, (int, float, np.floating)) or not 0.0 <= float(f) <= 1.0:
      raise ValueError(f"MapDataConfig.vpp_fraction must lie in [0, 1], got {f!r}")
    if self.depth_dtype not in _DEPTH_DTYPES:
      raise ValueError(f"MapDataConfig.depth_dtype must be one of {_DEPTH_DTYPES}, got {self.depth_dtype!r}")
    if self.vpp_mode not in ("frustum", "exact"):
      raise ValueError(f"MapDataConfig.vpp_mode must be 'frustum' or 'exact', got {self.vpp_mode!r}")
    if not self.settle_time >= 0:
      raise ValueError(f"MapDataConfig.settle_time must be non-negative seconds, got {self.settle_time!r}")
    for name, kind in (("grid", GridSpec), ("scene", SceneConfig), ("intrinsics", Intrinsics), ("shelf", ShelfSpec),
                       ("gripper", GripperSpec), ("observation", ObservationParams), ("ig", IGParams)):
      if not isinstance(getattr(self, name), kind):
        raise ValueError(f"MapDataConfig.{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")

  @classmethod
  def from_preset(cls, preset, **overrides) -> "MapDataConfig":
    """The job of a `msmem_jax.configs.Preset` (its grid, scenes, camera, strides, robot, settling, σ_o, VPP).

    The job sizes default to `PRESET_SIZES` of the preset's name; ``overrides`` replace any field.

    Raises:
      ValueError: the preset's predictor is not the geometric one (the VPP belief uses the geometric σ_o); an
        unknown field; a bad value.
    """
    ep = preset.episode
    obs = getattr(getattr(ep.predictor, "config", None), "observation", None)
    if not isinstance(ep.predictor, GeometricPredictor) or not isinstance(obs, ObservationParams):
      raise ValueError(f"preset: the map-data job fuses views with the geometric σ_o; preset {preset.name!r} has "
                       f"predictor {type(ep.predictor).__name__}")
    fields = dict(preset=preset.name, grid=preset.grid, scene=preset.scene, intrinsics=ep.intrinsics,
                  obs_stride=int(ep.obs_stride), ig_stride=int(ep.ig_stride), shelf=ep.shelf, gripper=ep.gripper,
                  settle_time=float(ep.settle_time), observation=obs, ig=ep.decide.ig,
                  vpp_top_k=int(ep.decide.vpp_top_k), vpp_mode=ep.decide.vpp_mode)
    fields.update(PRESET_SIZES.get(preset.name, PRESET_SIZES["small"]))
    known = {f.name for f in dataclasses.fields(cls)}
    bad = sorted(set(overrides) - known)
    if bad:
      raise ValueError(f"unknown MapDataConfig field(s) {bad}")
    fields.update(overrides)
    return cls(**fields)

  @property
  def num_shards(self) -> int:
    return -(-self.num_scenes // self.shard_size)

  def shard_scenes(self, index: int) -> range:
    """Global scene indices of shard ``index``."""
    return range(index * self.shard_size, min((index + 1) * self.shard_size, self.num_scenes))

  @property
  def image_shape(self) -> tuple[int, int]:
    """``(H, W)`` of the observations."""
    return tuple(int(v) for v in self.intrinsics.ray_grid_shape(self.obs_stride))

  def agent(self, n_classes: int) -> A.AgentConfig:
    """The `agent.AgentConfig` whose σ_o step (`agent.update`) builds the VPP sequences' belief."""
    pred = GeometricPredictor(GeometricPredictorConfig(observation=self.observation))
    return A.AgentConfig(grid=self.grid, intrinsics=self.intrinsics, obs_stride=self.obs_stride, predictor=pred,
                         n_classes=n_classes, shelf=self.shelf, gripper=self.gripper)

  def pool(self) -> ViewPool:
    """The view pool (`EpisodeConfig.pools().views`)."""
    return _view_pool(self.ig_stride, self.intrinsics)


@functools.lru_cache(maxsize=4)
def _view_pool(stride: int, intrinsics: Intrinsics) -> ViewPool:
  return ViewPool.default(stride=stride, intrinsics=intrinsics)


# ------------------------------------------------------------------------------------- per scene
def sequence_kind(index: int, vpp_fraction: float) -> int:
  """`SEQUENCE_VPP` iff ``floor((index + 1)·F) > floor(index·F)``, else `SEQUENCE_RANDOM` (module docstring)."""
  f, j = float(vpp_fraction), int(index)
  return SEQUENCE_VPP if math.floor((j + 1) * f) > math.floor(j * f) else SEQUENCE_RANDOM


def settled_scene(seed: int, index: int, config: MapDataConfig, library: ObjectLibrary | None = None) -> Scene:
  """Scene ``index`` of the job seed ``seed``: sampled from ``scene_key(seed, index)`` and settled (module doc).

  A sampling failure (`sample_scene`'s RuntimeError) draws again from ``fold_in(key, attempt)``, deterministically.
  """
  library = library or default_library()
  key = scene_key(seed, index)
  for attempt in range(8):
    try:
      scene = sample_scene(jax.random.fold_in(key, attempt) if attempt else key, config.scene, library, config.shelf)
      break
    except RuntimeError:
      if attempt == 7:
        raise
  state = physics.init_state(scene, library, config.shelf, config=ModelConfig(gripper=config.gripper))
  state, _ = physics.settle(state, config.settle_time, nthread=1, warn=False)
  return physics.remove_fallen(state).scene(0)


def _first_views(seed: int, index: int, num_views: int, pool_size: int) -> np.ndarray:
  """The random sequence of scene ``index``: ``num_views`` distinct pool views in random order."""
  return scene_rng(seed, index, _VIEW_STREAM).choice(pool_size, num_views, replace=False).astype(np.int32)


# -------------------------------------------------------------------------------- batched programs
def _programs_key(config: MapDataConfig) -> tuple:
  c = config
  return (c.grid, c.intrinsics, c.obs_stride, c.ig_stride, c.shelf, c.gripper, c.observation, c.ig, c.vpp_top_k,
          c.vpp_mode)


@functools.lru_cache(maxsize=8)
def _programs(key: tuple, library: ObjectLibrary, mesh):
  """The sharded programs of a job: render (scene, pose), σ_o + VPP (state, image, pose, view), ground truth."""
  grid, intrinsics, obs_stride, ig_stride, shelf, gripper, observation, ig, top_k, mode = key
  cfg = MapDataConfig(grid=grid, intrinsics=intrinsics, obs_stride=obs_stride, ig_stride=ig_stride, shelf=shelf,
                      gripper=gripper, observation=observation, ig=ig, vpp_top_k=top_k, vpp_mode=mode)
  acfg = cfg.agent(library.n_classes)

  def render_one(scene, pose):
    return render(scene, intrinsics, pose, library, shelf, stride=obs_stride)

  def plan_one(state, depth, labels, pose, view, pool):
    obs = A.Observation(depth, labels, pose, jnp.asarray(False))
    state = A.update(state, A.view_action(view, acfg), obs, A.AgentParams(), acfg, observe=True, manipulate=False)
    if top_k == 1:  # VPP's choice is then the best first view: its follow-up term only adds to the utility
      first = all_view_gains(expected_occupancy(state.belief), pool, grid, ig)
      best = jnp.argmax(jnp.where(state.visited, -jnp.inf, first))
    else:
      v = vpp(state.belief, pool, grid, ig, top_k=top_k, mode=mode, exclude=state.visited)
      first, best = v.first, v.best_view
    return state, best.astype(jnp.int32), first[best].astype(jnp.float32)

  def truth_one(scene):
    gt = ground_truth(scene, grid, library, shelf)
    return gt.occupancy, gt.class_map, gt.voxel_class

  sv = functools.partial(distributed.sharded_vmap, mesh=mesh)
  return dict(render=sv(render_one), plan=sv(plan_one, in_axes=(0, 0, 0, 0, 0, None)), truth=sv(truth_one),
              init=A.init_state(acfg, cfg.pool().num_views))


def _stack(items):
  return jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]), *items)


def _call(fn, mesh, per_device: int, *args, shared=()):
  """``fn`` on the host batch ``args`` in calls of exactly ``per_device`` items per device (the last one padded)."""
  n = distributed.batch_size(args)
  step = per_device * distributed.mesh_size(mesh)
  outs = []
  for s in range(0, n, step):
    batch = distributed.shard_batch(jax.tree.map(lambda x: x[s:s + step], args), mesh, multiple=per_device)
    outs.append(distributed.unshard(fn(*batch.tree, *shared), batch.size))
  return jax.tree.map(lambda *x: np.concatenate(x), *outs)


# ----------------------------------------------------------------------------------------- shards
def make_shard(index: int, seed: int, config: MapDataConfig, library: ObjectLibrary | None = None,
               timings: dict | None = None, advance: Callable[[int], None] | None = None, mesh=None,
               batch_scenes: int | None = None) -> dict[str, np.ndarray]:
  """The arrays of shard ``index`` of the job ``(seed, config)`` (a pure function of these; module docstring).

  Args:
    index: shard index.
    seed: job seed.
    config: `MapDataConfig`.
    library: the object library (default `default_library()`).
    timings: optional dict accumulating seconds per stage (``scene``, ``render``, ``plan``, ``truth``, ``pack``)
      and the number of scenes made (``scenes``).
    advance: optional progress callback, called with the number of scenes finished after every batch.
    mesh: the device `jax.sharding.Mesh` the batched stages shard over (default: all local devices).
    batch_scenes: scenes processed in lockstep (default: a shard's); each stage then runs in calls of
      ``config.device_batch`` scenes per device. The data do not depend on it.

  Returns:
    ``{key: (n, ...)}`` stacked examples of the shard's ``n`` scenes.
  """
  if not 0 <= int(index) < config.num_shards:
    raise ValueError(f"index: shard {index} outside 0..{config.num_shards - 1}")
  if batch_scenes is None:
    batch_scenes = config.shard_size
  if isinstance(batch_scenes, bool) or not isinstance(batch_scenes, (int, np.integer)) or batch_scenes < 1:
    raise ValueError(f"batch_scenes must be a positive integer or None, got {batch_scenes!r}")
  library = library or default_library()
  mesh = distributed.default_mesh() if mesh is None else mesh
  timings = timings if timings is not None else {}
  width = min(int(batch_scenes), config.shard_size)
  idx = list(config.shard_scenes(int(index)))
  examples = []
  for s in range(0, len(idx), width):
    examples += _make_examples(idx[s:s + width], int(seed), config, library, timings, mesh)
    if advance is not None:
      advance(len(idx[s:s + width]))
  return {k: np.stack([e[k] for e in examples]) for k in examples[0]}


def _make_examples(idx: Sequence[int], seed: int, config: MapDataConfig, library: ObjectLibrary, timings: dict,
                   mesh) -> list[dict[str, np.ndarray]]:
  """The examples of the global scene indices ``idx`` (one lockstep batch; see `make_shard`)."""
  clock = time.perf_counter

  def tick(name, t0):
    timings[name] = timings.get(name, 0.0) + clock() - t0

  progs = _programs(_programs_key(config), library, mesh)
  pool = config.pool()
  n_pool, v_count = pool.num_views, config.num_views
  if v_count > n_pool:
    raise ValueError(f"num_views ({v_count}) exceeds the pool's {n_pool} views")
  poses_host = np.asarray(pool.poses, np.float32)
  t0 = clock()
  scenes = [settled_scene(seed, j, config, library) for j in idx]
  kinds = np.array([sequence_kind(j, config.vpp_fraction) for j in idx], np.int8)
  views = np.stack([_first_views(seed, j, v_count, n_pool) for j in idx])
  views[kinds == SEQUENCE_VPP, 1:] = -1  # chosen by VPP below
  values = np.full(views.shape, np.nan, np.float32)
  tick("scene", t0)
  n = len(idx)
  stacked = _stack(scenes)
  vb = np.flatnonzero(kinds == SEQUENCE_VPP)
  states = _stack([progs["init"]] * len(vb)) if len(vb) else None
  pool_r = distributed.replicate(pool, mesh) if len(vb) else None
  depth = np.zeros((n, v_count) + config.image_shape, np.float32)
  labels = np.zeros((n, v_count) + config.image_shape, np.int32)
  for t in range(v_count):
    t0 = clock()
    pose_t = poses_host[views[:, t]]
    depth[:, t], labels[:, t] = _call(progs["render"], mesh, config.device_batch, stacked, pose_t)
    tick("render", t0)
    if len(vb) and t < v_count - 1:
      t0 = clock()
      states, nxt, val = _call(progs["plan"], mesh, config.device_batch, states, depth[vb, t], labels[vb, t],
                               pose_t[vb], views[vb, t], shared=(pool_r,))
      views[vb, t + 1], values[vb, t + 1] = nxt, val
      tick("plan", t0)
  for b in vb:
    if len(set(views[b].tolist())) != v_count or views[b].min() < 0:
      raise RuntimeError(f"VPP sequence of scene {idx[b]} repeats a view: {views[b].tolist()}")
  t0 = clock()
  occ, cmap, vcls = _call(progs["truth"], mesh, config.device_batch, stacked)
  tick("truth", t0)
  t0 = clock()
  out = []
  for b, (j, scene) in enumerate(zip(idx, scenes)):
    out.append(dict(
        depth=depth[b].astype(config.depth_dtype), labels=labels[b].astype(np.int8),
        poses=poses_host[views[b]], view_ids=views[b].astype(np.int32), view_gain=values[b],
        sequence_kind=np.int8(kinds[b]), occupancy=np.asarray(occ[b], bool), class_map=cmap[b].astype(np.int8),
        voxel_class=vcls[b].astype(np.int8), scene_class_id=np.asarray(scene.class_id, np.int32),
        scene_pos=np.asarray(scene.pos, np.float32), scene_quat=np.asarray(scene.quat, np.float32),
        scene_valid=np.asarray(scene.valid, bool), scene_index=np.int64(j)))
  tick("pack", t0)
  timings["scenes"] = timings.get("scenes", 0) + len(idx)
  return out


def generate_map_data(out: str, config: MapDataConfig | None = None, seed: int = TRAIN_SEED_START,
                      resume: bool = False, progress: bool = True, library: ObjectLibrary | None = None,
                      shards: Sequence[int] | None = None, timings: dict | None = None, mesh=None,
                      batch_scenes: int | None = None) -> dict:
  """Run (or resume) the σ_o data job into the folder ``out`` (`msmem_jax.data.shards` layout).

  Args:
    out: dataset folder.
    config: `MapDataConfig` (default ``MapDataConfig()``; use `MapDataConfig.from_preset`).
    seed: job seed (training data: ≥ `TRAIN_SEED_START`; module docstring, SEEDS).
    resume: continue an interrupted job (complete, checksum-valid shards are kept). Without it a folder that
      already holds a dataset is refused before any work.
    progress: tqdm bar over scenes.
    library: the object library (default `default_library()`).
    shards: only these shard indices (the manifest still expects all).
    timings: optional dict accumulating seconds per stage and the scenes made (`make_shard`).
    mesh: the device `jax.sharding.Mesh` of the batched stages (default: all local devices).
    batch_scenes: scenes per lockstep batch (default: a shard's); see `make_shard`.

  Returns:
    The manifest dict.

  Raises:
    ValueError: see `shards.write_shards` (an existing dataset without ``resume``, a different job on resume).
  """
  config = config or MapDataConfig()
  if not isinstance(config, MapDataConfig):
    raise ValueError(f"config must be a MapDataConfig, got {type(config).__name__}")
  library = library or default_library()
  record = dict(data=config, preset=config.preset, library=[c.name for c in library.classes])
  job = shard_io.ShardJob(DATASET_NAME, config.num_shards, int(seed), record, config.num_scenes)

  def make(i, advance):
    return make_shard(i, seed, config, library, timings, advance, mesh, batch_scenes)

  return shard_io.write_shards(out, job, make, resume=resume, progress=progress, desc="map data", shards=shards,
                               report_examples=True)


# ---------------------------------------------------------------------------------------- reading
def example_scene(example: Mapping[str, np.ndarray]) -> Scene:
  """The settled `Scene` of one example (its ``scene_*`` arrays)."""
  return Scene(jnp.asarray(example["scene_class_id"], jnp.int32), jnp.asarray(example["scene_pos"], jnp.float32),
               jnp.asarray(example["scene_quat"], jnp.float32), jnp.asarray(example["scene_valid"], bool))


def epoch_order(num_examples: int, seed: int, epoch: int) -> np.ndarray:
  """The example order of ``epoch``: a permutation of ``range(num_examples)`` from ``SeedSequence([seed, epoch])``."""
  rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch)]))
  return rng.permutation(int(num_examples))


class MapDataset(shard_io.ShardedExamples):
  """Read a dataset of `generate_map_data`: examples as dicts of numpy arrays (module docstring's layout; the
  reading is `shards.ShardedExamples`'; its ``config`` holds ``data``, the `MapDataConfig` as JSON, ``preset`` and
  ``library``).

  Args: as `shards.ShardedExamples`.

  Raises:
    ValueError: not a map dataset; see `shards.ShardedDataset`.
  """

  NAME = DATASET_NAME

  def num_batches(self, batch_size: int, drop_remainder: bool = True) -> int:
    """Batches per epoch."""
    n = len(self)
    return n // int(batch_size) if drop_remainder else -(-n // int(batch_size))

  def batches(self, batch_size: int, seed: int = 0, epoch: int = 0, position: int = 0, drop_remainder: bool = True,
              keys: Sequence[str] | None = None) -> Iterator[dict[str, np.ndarray]]:
    """The batches of ``epoch`` from batch ``position`` on: ``{key: (batch_size, ...)}`` stacked examples.

    The order is `epoch_order` ``(len, seed, epoch)``, a pure function of its arguments, so a training loop that
    stopped after ``position`` batches resumes with the same data. ``drop_remainder`` leaves out a last partial
    batch. Every array also gets the example's dataset index as ``"index"`` ``(batch_size,)`` int64.

    Raises:
      ValueError: a non-positive ``batch_size``; a negative ``position``.
    """
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
      raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    if isinstance(position, bool) or not isinstance(position, (int, np.integer)) or position < 0:
      raise ValueError(f"position must be a non-negative integer, got {position!r}")
    order = epoch_order(len(self), seed, epoch)
    for b in range(int(position), self.num_batches(batch_size, drop_remainder)):
      chosen = order[b * batch_size:(b + 1) * batch_size]
      items = [self.example(int(i), keys) for i in chosen]
      batch = {k: np.stack([e[k] for e in items]) for k in items[0]}
      batch["index"] = chosen.astype(np.int64)
      yield batch


def dataset_summary(root: str) -> dict:
  """Counts of a map dataset (the CLI's summary line): shards, scenes, VPP scenes, views, bytes."""
  man = shard_io.read_manifest(root)
  data = man["config"]["data"]
  done = [int(k) for k in man["shards"]]
  per = data["shard_size"]
  scenes = [j for i in done for j in range(i * per, min((i + 1) * per, data["num_scenes"]))]
  size = int(sum(e["bytes"] for e in man["shards"].values()))
  return dict(out=root, complete=man["complete"], shards=len(done), num_shards=man["num_shards"], scenes=len(scenes),
              vpp_scenes=sum(sequence_kind(j, data["vpp_fraction"]) for j in scenes), views=data["num_views"],
              preset=man["config"]["preset"], seed=man["seed"], bytes=size,
              bytes_per_scene=size // max(len(scenes), 1), resumed=man.get("resumed", 0))
