"""Configuration of the FE-vMF grasp-data job (`msmem_jax.data.grasp_data`): sizes, sources, presets."""

from __future__ import annotations

import dataclasses
import math

from msmem_jax.belief import ObservationParams
from msmem_jax.geometry.camera import MEM_FAR
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.sim import antipodal as ap
from msmem_jax.sim.scene import SceneConfig

__all__ = ["GraspDataConfig"]


@dataclasses.dataclass(frozen=True)
class GraspDataConfig:
  """The FE-vMF data job (frozen; recorded in the dataset manifest).

  Attributes:
    num_scenes: scenes (examples) in the dataset (App. C: 4000).
    shard_size: scenes per shard file.
    scene: `SceneConfig` of the sampled scenes (default 30–45 % fill).
    settle_duration: seconds of C-MuJoCo settling after sampling (0: use the sampled resting poses).
    grid: `GridSpec` preset whose box crops the cloud and whose voxels downsample it (and hold the FPP
      belief).
    view_stride: pixel stride of the rendered views (4: 160 × 120 rays of MEM's 640 × 480 camera).
    num_views: ``(low, high)`` views per scene, drawn uniformly (App. C: 3–10).
    num_points: points per example ``N`` (Eq. 12: 1e4).
    source: ``"views"`` (merged camera points) or ``"fpp"`` (frontier point projection of the fused
      geometric belief).
    label_radius: q† radius (metres); see the module docstring for why not the paper's 2 mm.
    num_gt: ``(low, high)`` GT grasps kept per scene; the target count is drawn uniformly in the range,
      fewer are kept when fewer are free.
    antipodal: `AntipodalConfig` of the per-object grasps (App. C: 1e5 per object).
    antipodal_seed: seed of the antipodal tables (None: the job seed).
    candidates_per_object: grasps drawn per object per round (before the prefilter).
    check_batch: survivors checked exactly per call (fixed, so the checker compiles once).
    max_checks: exact-check batches per scene at most.
    candidate_rounds: candidate draws per scene at most (when the survivors run out).
    min_inward_approach: skip candidates whose approach has ``a · inward < this`` (inward = into the
      shelf through its open front); None keeps all. Hands that approach away from the open front do
      not fit the 0.255 m compartment (the hand alone is 0.24 m long), so 0 loses nothing in practice.
    collision_margin: safety margin (metres) by which the exact check inflates the obstacles
      (`CollisionConfig.margin`; the prefilter only flags certain collisions, so it needs none).
    render_batch: (scene, view) pairs rendered per device per jitted call (fixed, padded).
    fpp_threshold: E[occupancy] threshold of the FPP surface (``source="fpp"``).
    fpp_stride: ``source="fpp"``: the front surface is found, as UGS does in an episode, with rays of every
      pool view at this pixel stride, and voxels touching the shelf's boards are not surface; the example also
      holds each point's occupancy normal, E[occupancy] and uncertainty in the fused belief (FE-vMF's input
      features). None: the surface of the observed views at ``view_stride``, boards included, no features.
    fpp_observation: ``source="fpp"``: the evidence weights of the geometric observation update that fuses the
      views (an episode's σ_o, so the points and features match what UGS sees).
    far: far clip of the cameras (metres).
  """

  num_scenes: int = 4000
  shard_size: int = 50
  scene: SceneConfig = SceneConfig()
  settle_duration: float = 0.0
  grid: str = "paper"
  view_stride: int = 4
  num_views: tuple[int, int] = (3, 10)
  num_points: int = 10_000
  source: str = "views"
  label_radius: float = 0.005
  num_gt: tuple[int, int] = (100, 400)
  antipodal: ap.AntipodalConfig = ap.AntipodalConfig()
  antipodal_seed: int | None = None
  candidates_per_object: int = 256
  check_batch: int = 256
  max_checks: int = 6
  candidate_rounds: int = 3
  min_inward_approach: float | None = 0.0
  collision_margin: float = 0.0
  render_batch: int = 16
  fpp_threshold: float = 0.5
  fpp_stride: int | None = None
  fpp_observation: ObservationParams = ObservationParams()
  far: float = MEM_FAR

  def __post_init__(self):
    for name in ("num_scenes", "shard_size", "view_stride", "num_points", "candidates_per_object", "check_batch",
                 "max_checks", "candidate_rounds", "render_batch"):
      v = getattr(self, name)
      if isinstance(v, bool) or not float(v).is_integer() or int(v) < 1:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")
      object.__setattr__(self, name, int(v))
    for name in ("num_views", "num_gt"):
      v = tuple(getattr(self, name))
      if len(v) != 2 or any(isinstance(x, bool) or not float(x).is_integer() for x in v) or not 1 <= v[0] <= v[1]:
        raise ValueError(f"{name} must be (low, high) integers with 1 <= low <= high, got {getattr(self, name)!r}")
      object.__setattr__(self, name, (int(v[0]), int(v[1])))
    if self.num_views[1] > 300:
      raise ValueError(f"num_views must not exceed the pool's 300 views, got {self.num_views!r}")
    if not isinstance(self.scene, SceneConfig):
      raise ValueError(f"scene must be a SceneConfig, got {type(self.scene).__name__}")
    if not isinstance(self.antipodal, ap.AntipodalConfig):
      raise ValueError(f"antipodal must be an AntipodalConfig, got {type(self.antipodal).__name__}")
    if self.source not in ("views", "fpp"):
      raise ValueError(f"source must be 'views' or 'fpp', got {self.source!r}")
    GridSpec.preset(self.grid)  # raises ValueError naming the preset
    for name in ("label_radius", "far"):
      v = float(getattr(self, name))
      if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive number of metres, got {getattr(self, name)!r}")
    for name in ("settle_duration", "collision_margin"):
      v = float(getattr(self, name))
      if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"{name} must be ≥ 0, got {getattr(self, name)!r}")
    if self.min_inward_approach is not None and not -1.0 <= float(self.min_inward_approach) <= 1.0:
      raise ValueError(f"min_inward_approach must lie in [-1, 1] or be None, got {self.min_inward_approach!r}")
    if self.fpp_stride is not None and (isinstance(self.fpp_stride, bool) or int(self.fpp_stride) != self.fpp_stride
                                        or self.fpp_stride < 1):
      raise ValueError(f"fpp_stride must be a positive integer or None, got {self.fpp_stride!r}")
    if not isinstance(self.fpp_observation, ObservationParams):
      raise ValueError(f"fpp_observation must be an ObservationParams, got {type(self.fpp_observation).__name__}")
    if not 0.0 < float(self.fpp_threshold) < 1.0:
      raise ValueError(f"fpp_threshold must lie in (0, 1), got {self.fpp_threshold!r}")

  @classmethod
  def tiny(cls, **overrides) -> "GraspDataConfig":
    """A seconds-scale preset for tests: 4 scenes in 2 shards, 1 cm grid, 2048 points, 2000 grasps/class.

    The label radius is 1 cm, the analogue of the default's 5 mm on this grid's 1 cm voxels.
    """
    base = dict(num_scenes=4, shard_size=2, grid="small", view_stride=8, num_views=(3, 4), num_points=2048,
                label_radius=0.01, num_gt=(20, 60), candidates_per_object=64, check_batch=128, max_checks=2,
                candidate_rounds=2, render_batch=8,
                antipodal=ap.AntipodalConfig(num_grasps=2000, rays_per_round=2000, backend="polytope"))
    base.update(overrides)
    return cls(**base)

  @classmethod
  def preset(cls, name: str, **overrides) -> "GraspDataConfig":
    """``"default"`` (App. C sizes) or ``"tiny"``, with field overrides. (The data of an episode preset, e.g.
    FE-vMF's training data for the ``small`` episodes, are its ``msmem_jax.configs.get(name).grasp_data``.)

    Raises:
      ValueError: unknown ``name``.
    """
    if name == "default":
      return cls(**overrides)
    if name == "tiny":
      return cls.tiny(**overrides)
    raise ValueError(f"preset must be 'default' or 'tiny', got {name!r}")

  @property
  def num_shards(self) -> int:
    return -(-self.num_scenes // self.shard_size)

  @property
  def grid_spec(self) -> GridSpec:
    return GridSpec.preset(self.grid)

  def shard_scenes(self, index: int) -> range:
    """Global scene indices of shard ``index``."""
    return range(index * self.shard_size, min((index + 1) * self.shard_size, self.num_scenes))
