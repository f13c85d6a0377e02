r"""Training and evaluation data of the learned push and grasp updates σ_p, σ_g (MEM §3, MS-MEM §VI-C).

One example is one executed manipulation in a seeded shelf scene:

1. **the world** — a dense scene of the preset (`sim.sample_scene`, `SceneConfig` of the preset), settled in
   C MuJoCo, and its ground truth on the preset's grid (`sim.groundtruth`: 3-D occupancy, top-down classes);
2. **the partial map** — the agent's belief after ``k`` random views of the 300-view pool (``k`` uniform in
   ``num_views``, MEM: 1–9), each rendered and fused by the agent's σ_o: the shipped learned σ_o of the grid where
   one ships (``predictor="learned"``), else the geometric update. This is the belief exactly as the agent holds
   it (the calibrated σ_o output), so σ_p / σ_g learn on the beliefs they will see in `planner.mmas.decide`;
3. **the action** — the agent's own candidates on that belief (`planner.agent.propose`: UPS pushes or UGS grasps
   with their swept volumes; the grasp proposer is FE-vMF where one ships for the grid) and one valid candidate
   drawn uniformly. A belief without a valid candidate of the skill draws a new scene (``attempt`` + 1, at most
   ``max_attempts``);
4. **the outcome** — the candidate executed by the C MuJoCo skill (`sim.skills.execute_push` /
   `execute_grasp`) from the settled state, the scene after it and its ground truth.

Keys of one example (grid ``(nx, ny, nz)``, ``C`` classes, ``S`` scene slots, ``V = num_views[1]``):

=======================  ==============  =========  ==========================================================
key                      shape           dtype      meaning
=======================  ==============  =========  ==========================================================
occupancy                (nx, ny, nz, 2) float32    pre-action Beta evidence (α, β) of the belief
semantic                 (nx, ny, C)     float32    pre-action Dirichlet
swept                    (nx, ny, nz)    bool       the candidate's swept volume (what the planner gives σ)
start_xy, end_xy         (2,)            float32    push segment (fingertip centre); zeros for a grasp
push_height              ()              float32    push tool height; 0 for a grasp
center_xy                (2,)            float32    grasp centre x, y (σ_g's argument); zeros for a push
grasp_pos                (3,)            float32    grasp frame origin; zeros for a push
grasp_rot                (3, 3)          float32    grasp rotation [b, a × b, a]; identity for a push
grasp_width              ()              float32    opening before closing; 0 for a push
affordance               ()              float32    the grasp's fused E[q]; 0 for a push
candidate                ()              int32      the candidate's index among the proposals
num_candidates           ()              int32      valid candidates of the skill on the belief
gt_occupancy_before      (nx, ny, nz)    bool       true occupancy before the action
gt_occupancy_after       (nx, ny, nz)    bool       … and after it
gt_class_before          (nx, ny)        int16      true top-down classes before (0 background)
gt_class_after           (nx, ny)        int16      … and after
changed                  (nx, ny)        bool       columns whose true occupancy or class changed
success                  ()              bool       the skill's success (grasp: object lifted out of the shelf)
held                     ()              int32      grasp: slot of the removed object (−1 none)
moved                    (S,)            bool       objects displaced by the action (removed one excluded)
dropped                  ()              bool       an object left the shelf (other than a removed one)
scene_class_id           (S,)            int32      the settled scene before the action (`Scene` fields)
scene_pos, scene_quat    (S, 3), (S, 4)  float32
scene_valid              (S,)            bool
after_pos, after_quat    (S, 3), (S, 4)  float32    the scene after the action
after_valid              (S,)            bool
view_ids                 (V,)            int32      pool views fused (−1 padding)
num_views                ()              int32
scene_index              ()              int64      the example's index in the job
attempt                  ()              int32      the scene draw that had a candidate
=======================  ==============  =========  ==========================================================

**Determinism.** Example ``j`` of job seed ``s`` derives from the key ``fold_in(key(s), j)`` (its ``attempt``-th
draw: ``fold_in(that, attempt)``); host randomness (views, the candidate draw) from ``SeedSequence`` of the key's
data. Shards therefore regenerate bit for bit, alone or in any batch (`shards`). Held-out evaluation actions
(`make_examples` with the keys ``key(seed + i)``, ``msmem evaluate predictors``) use keys no data job uses.

**Seeds.** Training data: job seed 6000 by default (`TRAIN_SEED`). Evaluation: ``key(seed + i)`` with
``seed`` < 1000.

**Execution.** Each action is executed alone (one world per C MuJoCo call): batching the skill would stretch
every path of a batch to the longest (`sim.skills`), which changes outcomes. The views, σ_o and the proposals of a
batch of examples run in lockstep as one batched program per stage (`eval.episodes`' stages).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax import distributed
from msmem_jax.data import shards as shard_io
from msmem_jax.robot.motion import GraspPose
from msmem_jax.sim import physics as phys
from msmem_jax.sim import skills as sk
from msmem_jax.sim.groundtruth import ground_truth
from msmem_jax.sim.library import default_library
from msmem_jax.sim.mjcf import ModelConfig
from msmem_jax.sim.scene import sample_scene

__all__ = ["ActionDataConfig", "ActionDataset", "ActionResources", "DATASET_NAME", "SKILLS", "TRAIN_SEED",
           "build_resources", "dataset_summary", "generate_action_data", "make_examples", "make_shard"]

DATASET_NAME = "msmem-actions"
SKILLS = ("push", "grasp")
#: The default job seed of ``msmem generate actions`` (training range; evaluation scenes use seeds < 1000).
TRAIN_SEED = 6000
#: The agent policy whose proposals a skill's data uses (it proposes only that skill's candidates).
_POLICY = {"push": "push-only", "grasp": "grasp-only"}


def _positive_int(name: str, v) -> int:
  if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
    raise ValueError(f"ActionDataConfig.{name} must be a positive integer, got {v!r}")
  return int(v)


@dataclasses.dataclass(frozen=True)
class ActionDataConfig:
  """The action-data job (hashable; recorded in the dataset's manifest).

  Attributes:
    skill: ``"push"`` or ``"grasp"``.
    preset: the `msmem_jax.configs` preset (grid, scenes, robot, candidates).
    num_samples: examples of the job.
    shard_size: examples per shard.
    num_views: ``(lo, hi)``: each partial map fuses a uniform number of views in this range (MEM: 1–9).
    predictor: σ_o of the partial maps: ``"learned"`` (the checkpoint shipped for the grid; error where none
      ships) or ``"geometric"``.
    proposer: the grasp proposer: ``"fevmf"`` or ``"geometric"`` (None: FE-vMF where one ships for the grid).
    max_attempts: scene draws per example until one has a valid candidate of the skill.
  """

  skill: str = "push"
  preset: str = "small"
  num_samples: int = 600
  shard_size: int = 10
  num_views: tuple[int, int] = (1, 9)
  predictor: str = "learned"
  proposer: str | None = None
  max_attempts: int = 6

  def __post_init__(self):
    if self.skill not in SKILLS:
      raise ValueError(f"ActionDataConfig.skill must be one of {SKILLS}, got {self.skill!r}")
    if not isinstance(self.preset, str) or not self.preset:
      raise ValueError(f"ActionDataConfig.preset must be a preset name, got {self.preset!r}")
    for name in ("num_samples", "shard_size", "max_attempts"):
      object.__setattr__(self, name, _positive_int(name, getattr(self, name)))
    try:
      lo, hi = (int(v) for v in self.num_views)
    except (TypeError, ValueError):
      raise ValueError(f"ActionDataConfig.num_views must be a pair (lo, hi), got {self.num_views!r}") from None
    if not 1 <= lo <= hi:
      raise ValueError(f"ActionDataConfig.num_views must satisfy 1 ≤ lo ≤ hi, got {self.num_views!r}")
    object.__setattr__(self, "num_views", (lo, hi))
    if self.predictor not in ("learned", "geometric"):
      raise ValueError(f"ActionDataConfig.predictor must be 'learned' or 'geometric', got {self.predictor!r}")
    if self.proposer not in (None, "fevmf", "geometric"):
      raise ValueError(f"ActionDataConfig.proposer must be None, 'fevmf' or 'geometric', got {self.proposer!r}")

  @property
  def num_shards(self) -> int:
    return -(-self.num_samples // self.shard_size)

  def shard_examples(self, index: int) -> range:
    """The example indices of shard ``index``."""
    return range(index * self.shard_size, min((index + 1) * self.shard_size, self.num_samples))


# ------------------------------------------------------------------------------------------ resources
@dataclasses.dataclass(frozen=True)
class ActionResources:
  """What the examples of one config need, built once (`build_resources`).

  Attributes:
    config: the job's `ActionDataConfig`.
    preset: the `configs.Preset`.
    episode: its `EpisodeConfig` with the chosen σ_o and grasp proposer.
    predictor_params, proposer_params: their weights (None for the geometric ones).
    records: the checkpoints used (`eval.predictors` records: path, sha256), for the manifest.
  """

  config: ActionDataConfig
  preset: object
  episode: object
  predictor_params: object
  proposer_params: object
  records: dict


def build_resources(config: ActionDataConfig) -> ActionResources:
  """The preset, its episode config with σ_o and the proposer resolved, and their weights."""
  from msmem_jax import configs  # pylint: disable=import-outside-toplevel
  from msmem_jax.eval import predictors as P  # pylint: disable=import-outside-toplevel

  preset = configs.get(config.preset)
  episode = preset.episode
  records = {}
  episode, pred_params, rec = P.with_predictor(episode, config.predictor)
  records["predictor"] = rec or {"predictor": "geometric"}
  prop_params = None
  if config.skill == "grasp":
    proposer = config.proposer or P.default_proposer(episode.grid)
    episode, prop_params, rec = P.with_proposer(episode, proposer)
    records["proposer"] = rec or {"proposer": "geometric"}
  return ActionResources(config, preset, episode, pred_params, prop_params, records)


@functools.lru_cache(maxsize=4)
def _select_fn():
  return jax.jit(lambda keep, new, old: jax.tree.map(
      lambda n, o: jnp.where(keep.reshape(keep.shape + (1,) * (n.ndim - 1)), n, o), new, old))


def _host_rng(key) -> np.random.Generator:
  return np.random.default_rng(np.random.SeedSequence([int(v) for v in np.asarray(jax.random.key_data(key)).ravel()]))


def _settled(key, res: ActionResources):
  """The settled world of ``key`` (a sampling failure draws from ``fold_in(key, 100 + n)``)."""
  library, cfg = default_library(), res.episode
  for n in range(8):
    try:
      scene = sample_scene(key if n == 0 else jax.random.fold_in(key, 100 + n), res.preset.scene, library, cfg.shelf)
      break
    except RuntimeError:
      if n == 7:
        raise
  state = phys.init_state(scene, library, cfg.shelf, config=ModelConfig(gripper=cfg.gripper))
  state, _ = phys.settle(state, cfg.settle_time, nthread=1, warn=False)
  return phys.remove_fallen(state)


def _gt(scene, res: ActionResources):
  g = ground_truth(scene, res.episode.grid, default_library(), res.episode.shelf)
  return np.asarray(g.occupancy, bool), np.asarray(g.class_map).astype(np.int16)


def _scene_arrays(scene, prefix: str) -> dict[str, np.ndarray]:
  out = {f"{prefix}_pos": np.asarray(scene.pos, np.float32), f"{prefix}_quat": np.asarray(scene.quat, np.float32),
         f"{prefix}_valid": np.asarray(scene.valid, bool)}
  if prefix == "scene":
    out["scene_class_id"] = np.asarray(scene.class_id, np.int32)
  return out


def make_examples(keys: Sequence, indices: Sequence[int], res: ActionResources, mesh=None,
                  timings: dict | None = None) -> list[dict[str, np.ndarray]]:
  """One example per key (module docstring), the views, σ_o and proposals of all of them in lockstep.

  Args:
    keys: typed PRNG keys, one per example (the job: ``fold_in(key(seed), j)``; evaluation: ``key(seed + i)``).
    indices: the examples' ``scene_index`` values.
    res: `build_resources` of the config.
    mesh: the device mesh of the batched stages (default: all local devices).
    timings: optional dict accumulating seconds per stage.

  Returns:
    The examples, in the order of ``keys``.

  Raises:
    RuntimeError: an example found no valid candidate in ``max_attempts`` scene draws.
  """
  import time  # pylint: disable=import-outside-toplevel

  from msmem_jax.eval.episodes import episode_stages  # pylint: disable=import-outside-toplevel
  from msmem_jax.planner import agent as A  # pylint: disable=import-outside-toplevel

  cfg, ep = res.config, res.episode
  timings = timings if timings is not None else {}
  mesh = distributed.default_mesh() if mesh is None else mesh
  library = default_library()
  n_classes = library.n_classes
  policy = _POLICY[cfg.skill]
  impl = str(jax.random.key_impl(keys[0]))
  stages = episode_stages(ep, policy, mesh, impl, n_classes)
  acfg = ep.agent(policy, n_classes)
  pools = ep.pools()
  pools_r = distributed.replicate(pools, mesh)
  params_r = distributed.replicate(A.AgentParams(res.predictor_params, res.proposer_params), mesh)
  n_pool = pools.views.num_views
  lo, hi = cfg.num_views
  select = _select_fn()

  def tick(name, t0):
    timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0

  def place(tree):
    return distributed.shard_batch(tree, mesh).tree

  out: dict[int, dict] = {}
  pending = list(range(len(keys)))
  attempt = {b: 0 for b in pending}
  while pending:
    b_n = len(pending)
    t0 = time.perf_counter()
    worlds, gts, views, rngs = [], [], [], []
    for b in pending:
      k = keys[b] if attempt[b] == 0 else jax.random.fold_in(keys[b], attempt[b])
      k_scene, k_run = jax.random.split(k)
      state = _settled(k_scene, res)
      worlds.append((state, k_run))
      gts.append(_gt(state.scene(0), res))
      rng = _host_rng(k_run)
      count = int(rng.integers(lo, hi + 1))
      views.append(rng.choice(n_pool, size=count, replace=False).astype(np.int32))
      rngs.append(rng)
    tick("scene", t0)
    t0 = time.perf_counter()
    scenes = place(jax.tree.map(lambda *x: np.stack(x), *[w.scene(0) for w, _ in worlds]))
    states = place(jax.tree.map(lambda *x: np.stack(x), *[A.init_state(acfg, n_pool)] * b_n))
    no_success = place(np.zeros(b_n, bool))
    for r in range(max(len(v) for v in views)):
      active = np.array([r < len(v) for v in views])
      ids = np.array([v[min(r, len(v) - 1)] for v in views], np.int32)
      acts = place(jax.tree.map(lambda *x: np.stack(x), *[A.view_action(int(i), acfg) for i in ids]))
      new = stages["update"][(True, False)](states, acts, scenes, no_success, params_r, pools_r)
      states = select(place(active), new, states)
    jax.block_until_ready(states)
    tick("views", t0)
    t0 = time.perf_counter()
    run_keys = np.stack([np.asarray(jax.random.key_data(jax.random.fold_in(k, 1))) for _, k in worlds])
    states, cands = stages["propose"](states, place(run_keys), params_r, pools_r)
    host = distributed.unshard((states.belief, cands), b_n)
    belief, cands = host
    tick("propose", t0)
    retry = []
    for row, b in enumerate(pending):
      state, _ = worlds[row]
      rng = rngs[row]
      if cfg.skill == "push":
        valid = np.asarray(cands.pushes.valid[row], bool)
      else:
        valid = np.asarray(cands.grasps.valid[row], bool)
      if not valid.any():
        attempt[b] += 1
        if attempt[b] >= cfg.max_attempts:
          raise RuntimeError(f"example {indices[b]}: no valid {cfg.skill} candidate in {cfg.max_attempts} scene "
                             "draws")
        retry.append(b)
        continue
      i = int(rng.choice(np.flatnonzero(valid)))
      t0 = time.perf_counter()
      ex = _execute(state, cands, row, i, res)
      tick("execute", t0)
      occ_b, cls_b = gts[row]
      occ_a, cls_a = _gt(ex.pop("_scene_after"), res)
      v = np.full(hi, -1, np.int32)
      v[:len(views[row])] = views[row]
      ex.update(
          occupancy=np.asarray(belief.occupancy[row], np.float32),
          semantic=np.asarray(belief.semantic[row], np.float32),
          candidate=np.int32(i), num_candidates=np.int32(valid.sum()),
          gt_occupancy_before=occ_b, gt_occupancy_after=occ_a, gt_class_before=cls_b, gt_class_after=cls_a,
          changed=np.any(occ_b != occ_a, axis=-1) | (cls_b != cls_a),
          view_ids=v, num_views=np.int32(len(views[row])), scene_index=np.int64(indices[b]),
          attempt=np.int32(attempt[b]), **_scene_arrays(state.scene(0), "scene"))
      out[b] = ex
    pending = retry
  return [out[b] for b in range(len(keys))]


def _execute(state, cands, row: int, i: int, res: ActionResources) -> dict[str, np.ndarray]:
  """Execute candidate ``i`` of row ``row`` in C MuJoCo (one world): the action's and the outcome's arrays."""
  cfg, ep = res.config, res.episode
  z2, z3 = np.zeros(2, np.float32), np.zeros(3, np.float32)
  if cfg.skill == "push":
    p = cands.pushes
    start, end, h = (np.asarray(p.start_xy[row, i], np.float32), np.asarray(p.end_xy[row, i], np.float32),
                     np.float32(p.height[row, i]))
    r = sk.execute_push(state, start, end, float(h), ep.skill, warn=False)
    action = dict(swept=np.asarray(cands.push_swept[row, i], bool), start_xy=start, end_xy=end, push_height=h,
                  center_xy=z2, grasp_pos=z3, grasp_rot=np.eye(3, dtype=np.float32), grasp_width=np.float32(0),
                  affordance=np.float32(0))
  else:
    g = cands.grasps
    pos, rot, width = (np.asarray(g.pos[row, i], np.float32), np.asarray(g.rot[row, i], np.float32),
                       np.float32(g.width[row, i]))
    pose = GraspPose(jnp.asarray(pos), jnp.asarray(rot), jnp.asarray(width), jnp.asarray(False))
    r = sk.execute_grasp(state, pose, ep.skill, warn=False)
    action = dict(swept=np.asarray(g.swept[row, i], bool), start_xy=z2, end_xy=z2, push_height=np.float32(0),
                  center_xy=np.asarray(g.center_xy[row, i], np.float32), grasp_pos=pos, grasp_rot=rot,
                  grasp_width=width, affordance=np.float32(g.affordance[row, i]))
  after = r.state.scene(0)
  held = int(r.held[0])
  left = np.asarray(r.report.left_shelf[0], bool).copy()
  if held >= 0:
    left[held] = False
  action.update(success=np.bool_(r.success[0]), held=np.int32(held), moved=np.asarray(r.moved[0], bool),
                dropped=np.bool_(left.any()), _scene_after=after, **_scene_arrays(after, "after"))
  return action


# ----------------------------------------------------------------------------------------------- the job
def _job_key(seed: int, index: int):
  return jax.random.fold_in(jax.random.key(int(seed)), int(index))


def make_shard(index: int, seed: int, config: ActionDataConfig, resources: ActionResources | None = None,
               timings: dict | None = None, advance: Callable[[int], None] | None = None, mesh=None,
               batch: int | None = None) -> dict[str, np.ndarray]:
  """The arrays of shard ``index`` of the job ``(seed, config)`` (a pure function of them), ``batch`` examples
  in lockstep at a time (default: the shard)."""
  res = resources or build_resources(config)
  idx = list(config.shard_examples(index))
  width = len(idx) if batch is None else max(1, int(batch))
  examples = []
  for s in range(0, len(idx), width):
    part = idx[s:s + width]
    examples += make_examples([_job_key(seed, j) for j in part], part, res, mesh, timings)
    if advance is not None:
      advance(len(part))
  return {k: np.stack([e[k] for e in examples]) for k in examples[0]}


def _record(config: ActionDataConfig, res: ActionResources) -> dict:
  data = dict(dataclasses.asdict(config), grid=res.episode.grid.to_dict())
  return dict(data=data, preset=config.preset, library=[c.name for c in default_library().classes],
              checkpoints=res.records)


def generate_action_data(out: str, config: ActionDataConfig | None = None, seed: int = TRAIN_SEED,
                         resume: bool = False, progress: bool = True, shards: Sequence[int] | None = None,
                         timings: dict | None = None, mesh=None, batch: int | None = None,
                         process: tuple[int, int] | None = None) -> dict:
  """Run (or resume) the action-data job into ``out`` (`msmem_jax.data.shards` layout).

  Args:
    out: dataset folder.
    config: `ActionDataConfig` (default: pushes, small preset).
    seed: job seed (default `TRAIN_SEED`; training data use seeds ≥ 1000).
    resume: continue an interrupted job (complete, checksum-valid shards are kept).
    progress: tqdm bar over examples.
    shards: only these shard indices (the manifest still expects all).
    timings: optional dict accumulating seconds per stage.
    mesh: device mesh of the batched stages.
    batch: examples per lockstep batch (default: a shard's).
    process: ``(index, count)`` of independent writers (each writes its block of shards into its own part
      manifest; merge with `shards.merge_parts` or a later resume).

  Returns:
    The manifest (this writer's part manifest with ``process``).
  """
  config = config or ActionDataConfig()
  if not isinstance(config, ActionDataConfig):
    raise ValueError(f"config must be an ActionDataConfig, got {type(config).__name__}")
  res = build_resources(config)
  job = shard_io.ShardJob(DATASET_NAME, config.num_shards, int(seed), _record(config, res), config.num_samples)

  def make(i, advance):
    return make_shard(i, seed, config, res, timings, advance, mesh, batch)

  desc = f"{config.skill} data"
  if process is None or process[1] == 1:
    return shard_io.write_shards(out, job, make, resume=resume, progress=progress, desc=desc, shards=shards,
                                 report_examples=True)
  owned = list(shard_io.part_shards(config.num_shards, *process))
  if shards is not None:
    owned = [i for i in owned if i in {int(s) for s in shards}]
  return shard_io.write_shards(out, job, make, resume=resume, progress=progress, desc=desc, shards=owned,
                               report_examples=True, part=tuple(process))


# ---------------------------------------------------------------------------------------------- reading
class ActionDataset(shard_io.ShardedExamples):
  """Read an action dataset: examples as dicts of numpy arrays (module docstring's keys; the reading is
  `shards.ShardedExamples`'). Its ``config`` holds ``data`` (the `ActionDataConfig` as JSON with ``grid``:
  `GridSpec.to_dict`), ``preset``, ``library`` and ``checkpoints``.

  Args: as `shards.ShardedExamples`.

  Raises:
    ValueError: not an action dataset; see `shards.ShardedDataset`.
  """

  NAME = DATASET_NAME

  @property
  def skill(self) -> str:
    return self.config["data"]["skill"]


def dataset_summary(root: str) -> dict:
  """Counts of an action dataset (the CLI's summary line)."""
  ds = ActionDataset(root, allow_incomplete=True)
  keys = ("success", "moved", "dropped", "changed")
  ex = [ds.example(i, keys) for i in range(len(ds))]
  size = int(sum(e["bytes"] for e in ds.manifest["shards"].values()))
  return dict(out=root, skill=ds.skill, complete=ds.manifest["complete"], examples=len(ds),
              num_samples=ds.config["data"]["num_samples"], seed=ds.seed, preset=ds.config["preset"],
              success=float(np.mean([e["success"] for e in ex])) if ex else 0.0,
              moved_objects=float(np.mean([e["moved"].sum() for e in ex])) if ex else 0.0,
              dropped=int(sum(bool(e["dropped"]) for e in ex)),
              changed_cells=float(np.mean([e["changed"].sum() for e in ex])) if ex else 0.0, bytes=size)

