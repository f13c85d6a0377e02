"""One registry of named presets: ``configs.get(name, **overrides)``.

A preset bundles what a job needs at one resolution. The robot (`ShelfSpec`, `GripperSpec`, `SkillConfig`)
is given once, and everything else derives from it: the belief grid (`GridSpec.for_workspace`), the UGS
collision path (`CollisionConfig.from_skill`), and the episode's planner and simulator. The preset also holds
the scene distribution and the FE-vMF grasp-data job.

======= ============================================================================================
name    what it is for
======= ============================================================================================
tiny    2 cm grid, a sparse scene (≤ 8 objects), a handful of candidates, manipulations from step 1:
        episodes of seconds, for tests and CI; the seconds-scale grasp-data job. Grasps are planned on a
        1 cm geometric grasp belief (`EpisodeConfig.grasp_grid`)
small   1 cm grid, 16×12-pixel-stride IG rays, MEM's candidate screening: the CPU default (`msmem run`)
paper   5 mm grid, MEM's 80×60 IG rays, ≥ 80 pushes, 100 grasps, full scoring; App. C's grasp data (GPU)
======= ============================================================================================

Overrides replace fields of the `Preset`. A dict replaces fields of the named sub-config, for example
``get("small", episode=dict(ig_stride=8), scene=dict(hard=True))``. `register` adds a preset of your own.
Importing this module loads the simulator, because the presets hold simulator configurations.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Callable

from msmem_jax.data.grasp_config import GraspDataConfig
from msmem_jax.eval.episodes import EPISODE_DECIDE, EPISODE_PREDICTOR, EPISODE_UGS, EPISODE_UPS, EpisodeConfig
from msmem_jax.geometry.grid import GRID_PRESETS, GridSpec
from msmem_jax.grasp.collision import CollisionConfig
from msmem_jax.robot.gripper import GripperSpec
from msmem_jax.robot.motion import SkillConfig
from msmem_jax.robot.workspace import ShelfSpec
from msmem_jax.sim.scene import SceneConfig

__all__ = ["Preset", "get", "names", "register"]

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Preset:
  """A named bundle of configurations.

  Attributes:
    name: the preset's name.
    grid: the belief grid (the episode's ``grid``).
    scene: the `SceneConfig` of its scenes.
    episode: the `EpisodeConfig`: its ``shelf``, ``gripper`` and ``skill`` are the robot.
    grasp_data: the `GraspDataConfig` of the FE-vMF data job at this scale.
  """

  name: str
  grid: GridSpec
  scene: SceneConfig
  episode: EpisodeConfig
  grasp_data: GraspDataConfig


def _episode(grid: GridSpec, shelf: ShelfSpec, gripper: GripperSpec, skill: SkillConfig, ugs, **kw) -> EpisodeConfig:
  # the executability check walks the same grasp path the robot executes
  ugs = dataclasses.replace(ugs, collision=CollisionConfig.from_skill(skill, pairs_per_grasp=None,
                                                                  tolerance=ugs.collision.tolerance))
  return EpisodeConfig(grid=grid, shelf=shelf, gripper=gripper, skill=skill, ugs=ugs, **kw)


def _tiny() -> Preset:
  shelf, gripper, skill = ShelfSpec(), GripperSpec(), SkillConfig()
  grid = GridSpec.for_workspace(shelf, GRID_PRESETS["tiny"])
  # grasps are planned on a geometry belief of the small preset's grid: at 2 cm the gaps between the objects of a
  # dense shelf are about one voxel wide, and grasps planned there missed issue 14's bar (RESULTS.md). The
  # UGS settings are the small preset's (its 1 mm graze tolerance); tiny proposes from 256 surface points.
  grasp_grid = GridSpec.for_workspace(shelf, GRID_PRESETS["small"])
  proposer = dataclasses.replace(EPISODE_UGS.proposer, capacity=16, num_contacts=256, num_partners=128)
  ugs = dataclasses.replace(EPISODE_UGS, fpp_points=256, proposer=proposer)
  episode = _episode(grid, shelf, gripper, skill, ugs, ig_stride=40, obs_stride=8, fpp_stride=40, grasp_capacity=4,
                     manipulation_steps=(1, None), ups=dataclasses.replace(EPISODE_UPS, n_poi=2, samples_per_poi=2),
                     decide=dataclasses.replace(EPISODE_DECIDE, batch_size=4), settle_time=0.2,
                     grasp_geometry=EPISODE_PREDICTOR, grasp_grid=grasp_grid)
  return Preset("tiny", grid, SceneConfig(capacity=8, fill_range=(0.10, 0.20)), episode, GraspDataConfig.tiny())


def _fevmf_data(grid_name: str, grid: GridSpec, episode: EpisodeConfig, **fields) -> GraspDataConfig:
  """FE-vMF's training data for an episode preset: the points UGS would see in its episodes (the belief's FPP
  surface with the episode's grid, surface-point count, FPP pool stride, camera stride and σ_o weights), labelled
  within one voxel of a ground-truth contact."""
  return GraspDataConfig(grid=grid_name, source="fpp", num_points=episode.ugs.fpp_points,
                         fpp_threshold=episode.ugs.fpp_threshold, fpp_stride=episode.fpp_stride,
                         view_stride=episode.obs_stride, fpp_observation=episode.predictor.config.observation,
                         label_radius=grid.voxel_size, **fields)


def _small() -> Preset:
  shelf, gripper, skill = ShelfSpec(), GripperSpec(), SkillConfig()
  grid = GridSpec.for_workspace(shelf, GRID_PRESETS["small"])
  episode = _episode(grid, shelf, gripper, skill, EPISODE_UGS, ig_stride=16, obs_stride=4, fpp_stride=32,
                     grasp_capacity=16, decide=dataclasses.replace(EPISODE_DECIDE, screen_every=5, batch_size=1))
  return Preset("small", grid, SceneConfig(), episode, _fevmf_data("small", grid, episode, num_scenes=1000,
                                                                    shard_size=25))


def _paper() -> Preset:
  shelf, gripper, skill = ShelfSpec(), GripperSpec(), SkillConfig()
  grid = GridSpec.for_workspace(shelf, GRID_PRESETS["paper"])
  episode = _episode(grid, shelf, gripper, skill, dataclasses.replace(EPISODE_UGS, fpp_points=10_000), ig_stride=8,
                     obs_stride=2, fpp_stride=16, grasp_capacity=100,
                     ups=dataclasses.replace(EPISODE_UPS, n_poi=16, samples_per_poi=5),
                     decide=dataclasses.replace(EPISODE_DECIDE, batch_size=16))
  return Preset("paper", grid, SceneConfig(), episode, GraspDataConfig())


_REGISTRY: dict[str, Callable[[], Preset]] = {"tiny": _tiny, "small": _small, "paper": _paper}


def names() -> tuple[str, ...]:
  """The registered preset names."""
  return tuple(_REGISTRY)


def register(name: str, builder: Callable[[], Preset]) -> None:
  """Add (or replace) a preset: ``builder()`` returns its `Preset`."""
  if not isinstance(name, str) or not name:
    raise ValueError(f"name must be a non-empty string, got {name!r}")
  if not callable(builder):
    raise ValueError(f"builder must be callable, got {type(builder).__name__}")
  _REGISTRY[name] = builder


def get(name: str, **overrides) -> Preset:
  """The preset ``name`` with ``overrides`` (module docstring).

  Raises:
    ValueError: an unknown name, field or sub-config field.
  """
  try:
    preset = _REGISTRY[name]()
  except KeyError:
    raise ValueError(f"unknown preset {name!r}; choose one of {sorted(_REGISTRY)}") from None
  fields = {f.name for f in dataclasses.fields(Preset)} - {"name"}
  changes = {}
  for key, value in overrides.items():
    if key not in fields:
      raise ValueError(f"unknown preset field {key!r}; fields: {sorted(fields)}")
    if isinstance(value, dict):
      current = getattr(preset, key)
      known = {f.name for f in dataclasses.fields(current)}
      bad = sorted(set(value) - known)
      if bad:
        raise ValueError(f"unknown {type(current).__name__} field(s) {bad} in {key}=")
      value = dataclasses.replace(current, **value)
    changes[key] = value
  out = dataclasses.replace(preset, **changes)
  if "grid" in changes and "episode" not in changes:  # one grid for the belief and the episode
    out = dataclasses.replace(out, episode=dataclasses.replace(out.episode, grid=out.grid))
  logger.info("preset %s%s: grid %s voxels of %.3g cm", name, f" (overrides: {', '.join(sorted(overrides))})"
              if overrides else "", "x".join(map(str, out.episode.grid.shape)), 100 * out.episode.grid.voxel_size)
  return out
