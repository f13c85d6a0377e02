r"""The observation CNABU σ_o (mem_reference §2.1–2.3): a 2-D U-Net with height as channels, in Flax NNX.

**Inputs** (MEM's mode ``3D_semantic_augmented_all_inputs``), per top-down cell ``(i, j)``:

* the previous Beta evidence ``(nx, ny, nz, 2)`` → ``2·nz`` channels,
* the view's occupied and free masks ``(nx, ny, nz)`` → ``nz`` + ``nz`` channels (`models.observation`),
* the previous Dirichlet ``(nx, ny, C)`` → ``C`` channels,
* the view's top-down class one-hot ``(nx, ny, C + 1)`` (the last channel: not observed) → ``C + 1`` channels;

``4·nz + 2·C + 1`` channels in all (MEM: 4·102 + 2·15 + 1 = 439). **Height as channels**: a 3-D array
``(nx, ny, nz, k)`` becomes ``(nx, ny, nz·k)`` with channel ``z·k + c`` = ``[..., z, c]`` (`pack_heights`; the
occupancy head's ``2·nz`` channels go back through `unpack_heights`, its inverse). So ``[..., 2z]`` is α (occupied)
and ``[..., 2z + 1]`` β (free) at height ``z``: the project's order, the reverse of MEM's (even = β).

**Normalisation** (MEM's, `normalize_evidence`): evidence is clipped to ``[1, max_alpha]`` and mapped affinely to
``[−1, 1]``; the masks ``{0, 1}`` → ``{−1, 1}``; the one-hot stays raw.

**Network.** A plain 2-D U-Net (`UNet2D`) over ``(nx, ny)``, not MEM's ImageNet ResNet-18 encoder (there are no
such weights here): per level two 3×3 conv–norm–activation layers, 2×2 max-pool down, bilinear ×2 up with the
skip concatenated, a 1×1 head. Level 0 runs at full resolution (the role of MEM's full-resolution branch).
``(nx, ny)`` is zero-padded internally to a multiple of the downsampling factor ``2^(levels − 1)`` (split evenly
between the two sides) and cropped back, so every grid shape works (MEM's 120 × 200 crop is not assumed).

**Normalisation layers.** ``"layer"`` (default): LayerNorm over the channels of each cell. It has no batch
statistics (no train / eval mode: the module is used read-only inside the planner, `models.seam`) and does not
mix cells, so the padding and the batch do not change a cell's statistics. ``"group"``: GroupNorm (statistics
over the padded map too). ``"none"``. BatchNorm (MEM) is not offered: recurrent batch-of-one rollouts and the
padded cells would make its statistics a poor fit.

**Outputs.** Beta evidence per voxel ``(nx, ny, nz, 2)`` and a Dirichlet per cell ``(nx, ny, C)``, each
``g(x) + 1 + ε`` (so every evidence ≥ 1 + ε). ``g`` is ``softplus`` by default: MEM's ReLU (``"relu"``) has no
gradient for a negative pre-activation, which at initialisation is half of the outputs; softplus is smooth,
positive, and ≈ ReLU for large ``x``. The network outputs the new belief, not an increment (MEM's recursive use:
the output is the next view's previous map).

**Semantic head.** ``"unet"`` (MEM, the paper preset): a second U-Net whose input is the *predicted* occupancy's
p_occ and normalised total evidence α + β at height slice ``semantic_slice`` (MEM: slice 15 at 5 mm, ≈ 5 cm above
the shelf floor), the normalised previous Dirichlet and the one-hot (``2 + 2·C + 1`` channels).
``"shared"`` (tiny / small): the trunk's 1×1 head emits the ``C`` semantic channels beside the ``2·nz`` occupancy
ones — one U-Net, about half the cost.

**Input skip** (``input_skip``; not in MEM). A 1×1 convolution of a U-Net's (normalised) input is added to its
head's output before the evidence activation: a linear path from every input channel to every output channel
at full resolution. The U-Net's full-resolution stage is narrow in the CPU presets (24 channels in ``small``)
while the head emits ``2·nz + C`` channels (67 in ``small``), so without the path the previous evidence and the
observed classes of a cell must squeeze through that stage to reach the output; with it, keeping or raising a
cell's evidence of the class it was seen as is one weight. The network still outputs the new belief (not an
increment); the skip only adds a way to compute it. The presets leave it off (the shipped ``small`` checkpoint
was trained without it); it is an option for new runs.

**In the planner.** `LearnedPredictor` is the `planner.predictors.Predictor`: the module's `nnx.GraphDef` is its
static part and its `nnx.State` the traced ``params`` (`models.seam`), so one compiled program serves every
checkpoint. Its σ_o is the network; its σ_p / σ_g are the `GeometricPredictor`'s. `CNABUPredictor`
(`cnabu_predictor`) adds the learned push and grasp CNABUs (`models.action.ActionCNABU`): its params are a dict of
the three networks' states, and `eval.predictors.resolve_predictor` builds it where σ_p / σ_g checkpoints ship. `LearnedPredictor.load` rebuilds one from a training run's checkpoint
(`msmem_jax.train.observation`, ``msmem train observation``); without a path, the checkpoint shipped in the
package for the ``small`` grid (``models/checkpoints/sigma_o_small``, made by ``msmem train export``).
Its occupancy temperature (``calibration`` in its ``config.json``) is applied (`LearnedPredictor.observe_calibrated`).
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Mapping

import jax
import jax.numpy as jnp
from flax import nnx

from msmem_jax.belief import Belief, ObservationParams
from msmem_jax.geometry.camera import Intrinsics
from msmem_jax.geometry.grid import GRID_PRESETS, GridSpec
from msmem_jax.models._config import jsonable, known_fields
from msmem_jax.models.observation import EncodingConfig, encode_observation
from msmem_jax.models.seam import NNXPredictor
from msmem_jax.planner.predictors import GeometricPredictor

__all__ = [
    "CHECKPOINT_MODEL", "CNABUConfig", "CNABUPredictor", "CNABU_PRESETS", "ConvBlock", "DEFAULT_CHECKPOINT",
    "LearnedPredictor", "ObservationCNABU", "UNet2D", "calibrate_occupancy", "cnabu_predictor", "count_params",
    "learned_predictor", "load_learned_predictor", "normalize_evidence", "pack_heights", "signed_mask", "unpack_heights"
]

ACTIVATIONS = {"relu": jax.nn.relu, "gelu": jax.nn.gelu, "silu": jax.nn.silu}
EVIDENCE_ACTIVATIONS = {"softplus": jax.nn.softplus, "relu": jax.nn.relu}
NORMS = ("layer", "group", "none")
SEMANTIC_HEADS = ("shared", "unet")

#: The ``model`` entry of an `ObservationCNABU` checkpoint's ``config.json`` (`load_learned_predictor`).
CHECKPOINT_MODEL = "ObservationCNABU"
#: Where `LearnedPredictor.load` looks without a path: the σ_o checkpoint shipped inside the package (small grid).
DEFAULT_CHECKPOINT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "checkpoints", "sigma_o_small")
#: How to train one (`LearnedPredictor.load`'s error message).
TRAIN_COMMAND = ("msmem generate maps --out data/maps --preset small, then "
                 "msmem train observation --data data/maps --out runs/sigma_o --preset small")

#: Network sizes of the named presets (the grid's nz and the semantic slice come from the grid).
CNABU_PRESETS: dict[str, dict] = {
    "tiny": dict(widths=(16, 32, 64), semantic_head="shared"),
    "small": dict(widths=(24, 48, 96), semantic_head="shared"),
    "paper": dict(widths=(64, 128, 256, 512), semantic_head="unet"),
}


def _positive_int(name, v):
  if isinstance(v, bool) or not float(v).is_integer() or int(v) < 1:
    raise ValueError(f"CNABUConfig.{name} must be a positive integer, got {v!r}")
  return int(v)


@dataclasses.dataclass(frozen=True)
class CNABUConfig:
  """The observation CNABU's architecture (hashable: it is part of the module's static `nnx.GraphDef`).

  Attributes:
    nz: height bins of the grid (height as channels fixes the input width).
    n_classes: ``C``, semantic classes with background (MEM: 15).
    widths: channels per U-Net level, full resolution first; ``len(widths) − 1`` poolings.
    semantic_head: ``"shared"`` (trunk head) or ``"unet"`` (MEM's second U-Net; module docstring).
    semantic_widths: the second U-Net's widths (``None``: ``widths``).
    semantic_slice: height index whose predicted p_occ and α + β feed the second U-Net (`for_grid` sets it
      from a height in metres).
    max_alpha: evidence clip of the input normalisation (MEM: 50).
    epsilon: evidence floor above 1 (MEM: 0.001).
    evidence_activation: ``"softplus"`` or ``"relu"`` (MEM); evidence = g(x) + 1 + ε.
    activation: hidden activation, ``"relu"``, ``"gelu"`` or ``"silu"``.
    norm: ``"layer"``, ``"group"`` or ``"none"`` (module docstring).
    norm_groups: GroupNorm's groups (must divide every width).
    encoding: how a view becomes the masks (`models.observation.EncodingConfig`); part of the model, since
      its training data must be encoded the same way.
    input_skip: add a 1×1 convolution of each U-Net's input to its head's output (before the evidence
      activation; module docstring, "Input skip").
  """

  nz: int
  n_classes: int = 15
  widths: tuple[int, ...] = (16, 32, 64)
  semantic_head: str = "shared"
  semantic_widths: tuple[int, ...] | None = None
  semantic_slice: int = 0
  max_alpha: float = 50.0
  epsilon: float = 1e-3
  evidence_activation: str = "softplus"
  activation: str = "relu"
  norm: str = "layer"
  norm_groups: int = 8
  encoding: EncodingConfig = EncodingConfig()
  input_skip: bool = False

  def __post_init__(self):
    object.__setattr__(self, "nz", _positive_int("nz", self.nz))
    n_classes = _positive_int("n_classes", self.n_classes)
    if n_classes < 2:
      raise ValueError(f"CNABUConfig.n_classes must be ≥ 2 (background + objects), got {self.n_classes!r}")
    object.__setattr__(self, "n_classes", n_classes)
    for name in ("widths", "semantic_widths"):
      w = getattr(self, name)
      if w is None and name == "semantic_widths":
        continue
      if isinstance(w, (int, str)) or len(tuple(w)) < 1:
        raise ValueError(f"CNABUConfig.{name} must be a non-empty sequence of positive integers, got {w!r}")
      object.__setattr__(self, name, tuple(_positive_int(name, v) for v in w))
    if self.semantic_head not in SEMANTIC_HEADS:
      raise ValueError(f"CNABUConfig.semantic_head must be one of {SEMANTIC_HEADS}, got {self.semantic_head!r}")
    k = self.semantic_slice
    if isinstance(k, bool) or int(k) != k or not 0 <= k < self.nz:
      raise ValueError(f"CNABUConfig.semantic_slice must be an integer in [0, nz = {self.nz}), got "
                       f"{self.semantic_slice!r}")
    object.__setattr__(self, "semantic_slice", int(self.semantic_slice))
    if not (math.isfinite(self.max_alpha) and self.max_alpha > 1):
      raise ValueError(f"CNABUConfig.max_alpha must be finite and > 1, got {self.max_alpha!r}")
    if not (math.isfinite(self.epsilon) and self.epsilon > 0):
      raise ValueError(f"CNABUConfig.epsilon must be finite and > 0, got {self.epsilon!r}")
    if self.evidence_activation not in EVIDENCE_ACTIVATIONS:
      raise ValueError(f"CNABUConfig.evidence_activation must be one of {tuple(EVIDENCE_ACTIVATIONS)}, got "
                       f"{self.evidence_activation!r}")
    if self.activation not in ACTIVATIONS:
      raise ValueError(f"CNABUConfig.activation must be one of {tuple(ACTIVATIONS)}, got {self.activation!r}")
    if self.norm not in NORMS:
      raise ValueError(f"CNABUConfig.norm must be one of {NORMS}, got {self.norm!r}")
    object.__setattr__(self, "norm_groups", _positive_int("norm_groups", self.norm_groups))
    if self.norm == "group":
      bad = [w for w in self.widths + (self.semantic_widths or ()) if w % self.norm_groups]
      if bad:
        raise ValueError(f"CNABUConfig.norm_groups = {self.norm_groups} must divide every width, not {bad}")
    if not isinstance(self.encoding, EncodingConfig):
      raise ValueError(f"CNABUConfig.encoding must be an EncodingConfig, got {type(self.encoding).__name__}")
    if not isinstance(self.input_skip, bool):
      raise ValueError(f"CNABUConfig.input_skip must be a bool, got {self.input_skip!r}")

  # ------------------------------------------------------------------------------------ channels
  @property
  def in_features(self) -> int:
    """Trunk input channels: 2·nz (Beta) + nz (occupied) + nz (free) + C (Dirichlet) + C + 1 (one-hot)."""
    return 4 * self.nz + 2 * self.n_classes + 1

  @property
  def semantic_in_features(self) -> int:
    """Second U-Net input channels: p_occ and α + β at the slice, C (Dirichlet), C + 1 (one-hot)."""
    return 2 + 2 * self.n_classes + 1

  @property
  def downsampling(self) -> int:
    """The factor (nx, ny) are padded to a multiple of (the larger of the two U-Nets')."""
    levels = len(self.widths)
    if self.semantic_head == "unet":
      levels = max(levels, len(self.semantic_widths or self.widths))
    return 2**(levels - 1)

  # ---------------------------------------------------------------------------------------- JSON
  def to_dict(self) -> dict:
    """The config as JSON-able builtins (nested dicts; tuples as lists): a checkpoint's ``config.json`` part that
    rebuilds the module (`from_dict` is its inverse)."""
    return jsonable(dataclasses.asdict(self))

  @classmethod
  def from_dict(cls, data: Mapping[str, Any]) -> "CNABUConfig":
    """The config of `to_dict`'s output (lists back to tuples; ``encoding`` and its ``observation`` rebuilt).
    Missing fields take their defaults (``nz`` has none).

    Raises:
      ValueError: ``data`` is not a mapping, has unknown fields, lacks ``nz``, or holds a bad value (the message
        names the field).
    """
    fields = known_fields(cls, data, "CNABUConfig")
    if "nz" not in fields:
      raise ValueError("CNABUConfig.from_dict: the field 'nz' is required")
    for name in ("widths", "semantic_widths"):
      if isinstance(fields.get(name), list):
        fields[name] = tuple(fields[name])
    if "encoding" in fields:
      enc = known_fields(EncodingConfig, fields["encoding"], "CNABUConfig.encoding")
      if "observation" in enc:
        enc["observation"] = ObservationParams(
            **known_fields(ObservationParams, enc["observation"], "CNABUConfig.encoding.observation"))
      fields["encoding"] = EncodingConfig(**enc)
    return cls(**fields)

  # ------------------------------------------------------------------------------------- presets
  @classmethod
  def for_grid(cls, grid: GridSpec, semantic_height: float = 0.05, **fields) -> "CNABUConfig":
    """The config for ``grid``: ``nz`` from its shape, ``semantic_slice`` the height bin ``semantic_height``
    metres above its lower face lies in (MEM: 5 cm above the floor), other fields as given."""
    if not isinstance(grid, GridSpec):
      raise ValueError(f"grid must be a GridSpec, got {type(grid).__name__}")
    if not float(semantic_height) >= 0:
      raise ValueError(f"semantic_height must be ≥ 0 metres, got {semantic_height!r}")
    nz = grid.shape[2]
    k = min(nz - 1, int(math.floor(float(semantic_height) / grid.voxel_size + 1e-9)))
    return cls(**{"nz": nz, "semantic_slice": k, **fields})

  @classmethod
  def preset(cls, name: str, grid: GridSpec | None = None, **fields) -> "CNABUConfig":
    """``"tiny"``, ``"small"`` (small widths, shared semantic head: fast on a CPU) or ``"paper"`` (MEM-sized
    widths and a second semantic U-Net: for a GPU), on ``grid`` (default: `GridSpec.preset` of the same name).

    ``fields`` override the preset's (e.g. ``n_classes=6``).
    """
    try:
      sizes = CNABU_PRESETS[name]
    except KeyError:
      raise ValueError(f"unknown CNABU preset {name!r}; choose one of {sorted(CNABU_PRESETS)}") from None
    if grid is None:
      grid = GridSpec.preset(name) if name in GRID_PRESETS else None
    return cls.for_grid(grid, **{**sizes, **fields})


# ----------------------------------------------------------------------------- height as channels
def pack_heights(x):
  """``(..., nx, ny, nz, k)`` → ``(..., nx, ny, nz·k)``; channel ``z·k + c`` is ``x[..., z, c]``."""
  x = jnp.asarray(x)
  if x.ndim < 4:
    raise ValueError(f"pack_heights needs (..., nx, ny, nz, k), got shape {x.shape}")
  return x.reshape(x.shape[:-2] + (x.shape[-2] * x.shape[-1],))


def unpack_heights(x, k: int):
  """The inverse of `pack_heights`: ``(..., nx, ny, nz·k)`` → ``(..., nx, ny, nz, k)``."""
  x = jnp.asarray(x)
  if x.ndim < 3 or x.shape[-1] % k:
    raise ValueError(f"unpack_heights needs (..., nx, ny, nz·{k}), got shape {x.shape}")
  return x.reshape(x.shape[:-1] + (x.shape[-1] // k, k))


def normalize_evidence(x, max_value: float, min_value: float = 1.0):
  """MEM's input normalisation: clip to ``[min_value, max_value]``, map affinely to ``[−1, 1]``."""
  a = 2.0 / (max_value - min_value)
  return a * (jnp.clip(x, min_value, max_value) - min_value) - 1.0


def signed_mask(mask):
  """``{0, 1}`` → ``{−1, 1}``: how the networks see a bool mask (σ_o's view masks, the action CNABUs' swept volume)."""
  return 2.0 * jnp.asarray(mask, jnp.float32) - 1.0


_signed = signed_mask


# -------------------------------------------------------------------------------------- modules
def _norm(kind: str, features: int, groups: int, rngs: nnx.Rngs):
  if kind == "layer":
    return nnx.LayerNorm(features, rngs=rngs)
  if kind == "group":
    return nnx.GroupNorm(features, num_groups=groups, rngs=rngs)
  return None


class ConvBlock(nnx.Module):
  """Two 3×3 conv → norm → activation layers, ``(B, H, W, in_features)`` → ``(B, H, W, out_features)``."""

  def __init__(self, in_features: int, out_features: int, *, norm: str = "layer", groups: int = 8,
               activation: str = "relu", rngs: nnx.Rngs):
    bias = norm == "none"
    self.conv1 = nnx.Conv(in_features, out_features, (3, 3), use_bias=bias, rngs=rngs)
    self.conv2 = nnx.Conv(out_features, out_features, (3, 3), use_bias=bias, rngs=rngs)
    self.norm1 = nnx.data(_norm(norm, out_features, groups, rngs))
    self.norm2 = nnx.data(_norm(norm, out_features, groups, rngs))
    self.activation = activation

  def __call__(self, x):
    act = ACTIVATIONS[self.activation]
    x = self.conv1(x)
    x = act(x if self.norm1 is None else self.norm1(x))
    x = self.conv2(x)
    return act(x if self.norm2 is None else self.norm2(x))


class UNet2D(nnx.Module):
  """A 2-D U-Net ``(B, H, W, in_features)`` → ``(B, H, W, out_features)`` for any ``H, W`` (module docstring).

  Attributes:
    widths: channels per level (full resolution first).
    factor: the downsampling factor ``2^(len(widths) − 1)``; ``(H, W)`` are padded to its multiples.
  """

  def __init__(self, in_features: int, out_features: int, widths, *, norm: str = "layer", groups: int = 8,
               activation: str = "relu", rngs: nnx.Rngs):
    widths = tuple(int(w) for w in widths)
    kw = dict(norm=norm, groups=groups, activation=activation, rngs=rngs)
    self.widths = widths
    self.down = nnx.List([ConvBlock(c, w, **kw) for c, w in zip((in_features,) + widths[:-1], widths)])
    self.up = nnx.List(
        [ConvBlock(widths[l + 1] + widths[l], widths[l], **kw) for l in reversed(range(len(widths) - 1))])
    self.head = nnx.Conv(widths[0], out_features, (1, 1), rngs=rngs)

  @property
  def factor(self) -> int:
    return 2**(len(self.widths) - 1)

  def __call__(self, x):
    _, h, w, _ = x.shape
    ph, pw = (-h) % self.factor, (-w) % self.factor
    x = jnp.pad(x, ((0, 0), (ph // 2, ph - ph // 2), (pw // 2, pw - pw // 2), (0, 0)))
    skips = []
    for i, block in enumerate(self.down):
      if i > 0:
        x = nnx.max_pool(x, (2, 2), strides=(2, 2))
      x = block(x)
      skips.append(x)
    for block, skip in zip(self.up, reversed(skips[:-1])):
      x = jax.image.resize(x, skip.shape[:3] + (x.shape[-1],), "bilinear")
      x = block(jnp.concatenate([x, skip], axis=-1))
    x = self.head(x)
    return x[:, ph // 2:ph // 2 + h, pw // 2:pw // 2 + w]


def _check_input(name: str, x, shape: tuple):
  if tuple(jnp.shape(x)) != shape:
    raise ValueError(f"{name} must have shape {shape}, got {tuple(jnp.shape(x))}")


class ObservationCNABU(nnx.Module):
  """σ_o: (previous Beta evidence, occupied mask, free mask, previous Dirichlet, class one-hot) → (Beta evidence,
  Dirichlet) (module docstring).

  Attributes:
    config: its `CNABUConfig` (static).
    trunk: the occupancy `UNet2D` (``2·nz`` outputs, ``+ C`` with the shared semantic head).
    semantic_net: the semantic `UNet2D` (``semantic_head="unet"`` only).
  """

  def __init__(self, config: CNABUConfig, *, rngs: nnx.Rngs):
    if not isinstance(config, CNABUConfig):
      raise ValueError(f"config must be a CNABUConfig, got {type(config).__name__}")
    self.config = config
    kw = dict(norm=config.norm, groups=config.norm_groups, activation=config.activation, rngs=rngs)
    shared = config.semantic_head == "shared"
    out = 2 * config.nz + (config.n_classes if shared else 0)
    self.trunk = UNet2D(config.in_features, out, config.widths, **kw)
    if config.input_skip:
      self.trunk_skip = nnx.Conv(config.in_features, out, (1, 1), use_bias=False, rngs=rngs)
    if not shared:
      self.semantic_net = UNet2D(config.semantic_in_features, config.n_classes, config.semantic_widths or config.widths,
                                 **kw)
      if config.input_skip:
        self.semantic_skip = nnx.Conv(config.semantic_in_features, config.n_classes, (1, 1), use_bias=False,
                                      rngs=rngs)

  def _evidence(self, x):
    c = self.config
    return EVIDENCE_ACTIVATIONS[c.evidence_activation](x) + 1.0 + c.epsilon

  def inputs(self, occupancy, occupied, free, semantic, classes):
    """The trunk's normalised, height-packed input ``(B, nx, ny, 4·nz + 2·C + 1)``: channels ``[0, 2·nz)`` the
    Beta evidence (``2z`` α, ``2z + 1`` β), then ``nz`` occupied, ``nz`` free, ``C`` Dirichlet, ``C + 1``
    one-hot (arguments as `__call__`, batched)."""
    c = self.config
    return jnp.concatenate([
        pack_heights(normalize_evidence(occupancy, c.max_alpha)),
        _signed(occupied),
        _signed(free),
        normalize_evidence(semantic, c.max_alpha),
        jnp.asarray(classes, jnp.float32),
    ], axis=-1)

  def __call__(self, occupancy, occupied, free, semantic, classes):
    """One σ_o step. Arrays carry a leading batch axis ``B`` (or none, for a single scene).

    Args:
      occupancy: ``(B, nx, ny, nz, 2)`` previous Beta evidence (α, β).
      occupied, free: ``(B, nx, ny, nz)`` bool (or 0 / 1) masks of the view (`encode_observation`).
      semantic: ``(B, nx, ny, C)`` previous Dirichlet.
      classes: ``(B, nx, ny, C + 1)`` the view's class one-hot (last channel: not observed).

    Returns:
      ``(occupancy (B, nx, ny, nz, 2), semantic (B, nx, ny, C))``, every evidence ≥ 1 + ε.
    """
    c = self.config
    single = jnp.ndim(occupancy) == 4
    if single:
      occupancy, occupied, free, semantic, classes = (
          jnp.asarray(a)[None] for a in (occupancy, occupied, free, semantic, classes))
    if jnp.ndim(occupancy) != 5 or jnp.shape(occupancy)[-2:] != (c.nz, 2):
      raise ValueError(f"occupancy must have shape (B, nx, ny, nz = {c.nz}, 2), got {jnp.shape(occupancy)}")
    b, nx, ny = jnp.shape(occupancy)[:3]
    _check_input("occupied", occupied, (b, nx, ny, c.nz))
    _check_input("free", free, (b, nx, ny, c.nz))
    _check_input("semantic", semantic, (b, nx, ny, c.n_classes))
    _check_input("classes", classes, (b, nx, ny, c.n_classes + 1))
    x = self.inputs(occupancy, occupied, free, semantic, classes)
    y = self.trunk(x)
    if c.input_skip:
      y = y + self.trunk_skip(x)
    occ = self._evidence(unpack_heights(y[..., :2 * c.nz], 2))
    if c.semantic_head == "shared":
      sem = self._evidence(y[..., 2 * c.nz:])
    else:
      alpha, beta = occ[..., c.semantic_slice, 0], occ[..., c.semantic_slice, 1]
      total = alpha + beta
      s = jnp.concatenate([
          _signed(alpha / total)[..., None],
          normalize_evidence(total, 2.0 * c.max_alpha, 2.0)[..., None],
          normalize_evidence(semantic, c.max_alpha),
          jnp.asarray(classes, jnp.float32),
      ], axis=-1)
      y_sem = self.semantic_net(s)
      if c.input_skip:
        y_sem = y_sem + self.semantic_skip(s)
      sem = self._evidence(y_sem)
    if single:
      return occ[0], sem[0]
    return occ, sem

  def observe(self, belief: Belief, depth, labels, intrinsics: Intrinsics, pose, grid: GridSpec,
              stride: int = 1) -> Belief:
    """σ_o of one scene: the belief after the depth + class image (`encode_observation`, then the network)."""
    c = self.config
    belief.validate(grid)
    if grid.shape[2] != c.nz or belief.n_classes != c.n_classes:
      raise ValueError(f"the network was built for nz = {c.nz} and {c.n_classes} classes; got grid.shape "
                       f"{grid.shape} and a belief with {belief.n_classes} classes")
    obs = encode_observation(depth, labels, intrinsics, pose, grid, c.n_classes, stride, c.encoding)
    occ, sem = self(belief.occupancy, obs.occupied, obs.free, belief.semantic, obs.classes)
    return Belief(occ, sem)


def calibrate_occupancy(occupancy, temperature, epsilon: float = 1e-6):
  r"""Temperature scaling of a Beta occupancy belief ``(..., 2)`` (α, β), exactly invertible.

  The expected occupancy ``p = α / (α + β)`` becomes ``q = σ(logit(p) / T)``; the total evidence ``S = α + β`` is
  kept: ``α' = q·S``, ``β' = (1 − q)·S`` (Guo et al. 2017's temperature scaling, on the Beta mean). ``T < 1``
  sharpens, ``T > 1`` softens; ``T`` then ``1 / T`` gives the input back (up to rounding), ``T = 1`` changes
  nothing, and which side of ½ a voxel is on (the occupied / free prediction) never changes. ``q`` is kept
  in ``[epsilon, 1 − epsilon]``, so both evidences stay positive; one of them may fall below 1 (a sharper
  Beta than the network's floor of 1 + ε), which every consumer of a belief accepts (they read ``p`` and ``S``).
  ``temperature`` may be traced.
  """
  occ = jnp.asarray(occupancy, jnp.float32)
  a, b = occ[..., 0], occ[..., 1]
  total = a + b
  logit = jnp.log(a) - jnp.log(b)
  q = jnp.clip(jax.nn.sigmoid(logit / jnp.asarray(temperature, jnp.float32)), epsilon, 1.0 - epsilon)
  return jnp.stack([q * total, (1.0 - q) * total], axis=-1)


def count_params(module: nnx.Module) -> int:
  """Number of scalars in the module's `nnx.Param` variables (also of an abstract one, from `nnx.eval_shape`)."""
  return int(sum(math.prod(x.shape) for x in jax.tree.leaves(nnx.state(module, nnx.Param))))


# ------------------------------------------------------------------------------------ predictor
@dataclasses.dataclass(frozen=True)
class LearnedPredictor(NNXPredictor):
  """The `planner.predictors.Predictor` of an `ObservationCNABU`: σ_o is the network, with its `nnx.State` as the
  traced ``params``; σ_p / σ_g are the ``geometric`` predictor's (their ``params`` are not used; the learned push
  and grasp CNABUs join in `CNABUPredictor`). Hashable: a static argument. Make one with `learned_predictor`.

  Attributes:
    graphdef: the module's `nnx.GraphDef`.
    geometric: the rule-based σ_p / σ_g.
  """

  geometric: GeometricPredictor = GeometricPredictor()
  occupancy_temperature: float = 1.0

  def observe(self, params, belief: Belief, depth, labels, intrinsics: Intrinsics, pose, grid: GridSpec,
              stride: int = 1) -> Belief:
    """σ_o: `ObservationCNABU.observe` of the module rebuilt from ``params``, calibrated with
    ``occupancy_temperature`` (1: none; `observe_calibrated`)."""
    if self.occupancy_temperature == 1.0:
      return self.module(params).observe(belief, depth, labels, intrinsics, pose, grid, stride=stride)
    return self.observe_calibrated(params, belief, depth, labels, intrinsics, pose, grid, self.occupancy_temperature,
                                   stride)

  def observe_calibrated(self, params, belief: Belief, depth, labels, intrinsics: Intrinsics, pose, grid: GridSpec,
                         temperature, stride: int = 1) -> Belief:
    """σ_o with an occupancy temperature ``T`` (may be traced). The stored belief is calibrated
    (`calibrate_occupancy` with ``T``), while the network keeps seeing the beliefs it was trained on: its input is
    the stored belief mapped back with ``1 / T`` (the inverse, up to rounding), its output is calibrated with
    ``T``."""
    module = self.module(params)
    raw = Belief(calibrate_occupancy(belief.occupancy, 1.0 / jnp.asarray(temperature, jnp.float32)), belief.semantic)
    out = module.observe(raw, depth, labels, intrinsics, pose, grid, stride=stride)
    return Belief(calibrate_occupancy(out.occupancy, temperature), out.semantic)

  @staticmethod
  def load(
      path: str | os.PathLike | None = None, geometric: GeometricPredictor = GeometricPredictor()
  ) -> tuple["LearnedPredictor", nnx.State]:
    """``(predictor, params)`` of a trained checkpoint: `load_learned_predictor` (``path=None``: the shipped
    default; without one it raises `FileNotFoundError` saying how to train one)."""
    return load_learned_predictor(path, geometric)

  def push(self, params, belief: Belief, start_xy, end_xy, swept, grid: GridSpec) -> Belief:
    """σ_p: the geometric predictor's (``params`` unused)."""
    return self.geometric.push(None, belief, start_xy, end_xy, swept, grid)

  def grasp(self, params, belief: Belief, center_xy, swept, grid: GridSpec) -> Belief:
    """σ_g: the geometric predictor's (``params`` unused)."""
    return self.geometric.grasp(None, belief, center_xy, swept, grid)


def load_learned_predictor(
    path: str | os.PathLike | None = None, geometric: GeometricPredictor = GeometricPredictor()
) -> tuple[LearnedPredictor, nnx.State]:
  """``(predictor, params)`` of a trained σ_o checkpoint, the module rebuilt from its ``config.json``.

  Args:
    path: a checkpoint step folder (``…/checkpoints/step_XXXXXXXX``), a ``checkpoints/`` folder or a training
      run's folder (``msmem train observation --out``; both: the newest complete checkpoint). None: the
      checkpoint shipped with the package, `DEFAULT_CHECKPOINT`.
    geometric: the σ_p / σ_g of the predictor.

  Returns:
    As `learned_predictor` of the restored module: a `LearnedPredictor` and its ``params``.

  Raises:
    FileNotFoundError: no checkpoint at ``path`` (for None, the message says how to train one).
    ValueError: the checkpoint is corrupt, or its ``config.json`` is not an `ObservationCNABU`'s (``model`` must
      be `CHECKPOINT_MODEL`, ``cnabu`` a `CNABUConfig.to_dict`), or its weights do not fit that config.
  """
  from msmem_jax.train.loop import restore_module  # pylint: disable=import-outside-toplevel

  if path is None:
    if not os.path.isdir(DEFAULT_CHECKPOINT):
      raise FileNotFoundError(f"no trained σ_o checkpoint ships with this installation (looked in {DEFAULT_CHECKPOINT}). "
                              f"Train one: {TRAIN_COMMAND}; then load it with LearnedPredictor.load('runs/sigma_o')")
    path = DEFAULT_CHECKPOINT
  got = restore_module(path, CHECKPOINT_MODEL, "cnabu", CNABUConfig.from_dict,
                            lambda c, rngs: ObservationCNABU(c, rngs=rngs), "CNABU")
  config, where = got.record, got.where
  calibration = config.get("calibration") or {}
  try:
    temperature = float(calibration.get("occupancy_temperature", 1.0))
  except (AttributeError, TypeError, ValueError):
    raise ValueError(f"{where}: bad \"calibration\" entry {calibration!r} (want {{\"occupancy_temperature\": T}})") from None
  if not (math.isfinite(temperature) and temperature > 0):
    raise ValueError(f"{where}: calibration.occupancy_temperature must be finite and > 0, got {temperature!r}")
  pred, state = learned_predictor(got.module(), geometric)
  return dataclasses.replace(pred, occupancy_temperature=temperature), state


def learned_predictor(
    module: ObservationCNABU,
    geometric: GeometricPredictor = GeometricPredictor()) -> tuple[LearnedPredictor, nnx.State]:
  """``(static predictor, params)`` of an `ObservationCNABU` (``nnx.split``; the module is not modified).

  Raises:
    ValueError: ``module`` is not an `ObservationCNABU`.
  """
  if not isinstance(module, ObservationCNABU):
    raise ValueError(f"module must be an ObservationCNABU, got {type(module).__name__}")
  graphdef, state = nnx.split(module)
  return LearnedPredictor(graphdef, geometric), state


# ------------------------------------------------------------------------ σ_o, σ_p and σ_g together
@dataclasses.dataclass(frozen=True)
class CNABUPredictor(NNXPredictor):
  """The `planner.predictors.Predictor` of the three CNABUs: σ_o (`ObservationCNABU`) and the learned push and grasp
  updates σ_p, σ_g (`models.action.ActionCNABU`). Hashable: a static argument. Make one with `cnabu_predictor`.

  Its ``params`` (traced) is a dict ``{"observe": σ_o's nnx.State, "push": σ_p's or None, "grasp": σ_g's or
  None}``. A skill whose graphdef is None (no learned network for it) is the ``geometric`` predictor's, and its
  entry must be None. Inside `planner.mmas.decide` the push / grasp methods are vmapped over every candidate
  (`planner.predictors.predict_pushes`): one batched U-Net call on the K candidates' inputs.

  Attributes:
    graphdef: σ_o's `nnx.GraphDef`.
    geometric: the rule-based σ_p / σ_g of skills without a network.
    occupancy_temperature: σ_o's calibration (`LearnedPredictor.observe_calibrated`).
    push_graphdef, grasp_graphdef: the `nnx.GraphDef` of σ_p / σ_g (None: geometric).
  """

  geometric: GeometricPredictor = GeometricPredictor()
  occupancy_temperature: float = 1.0
  push_graphdef: Any = None
  grasp_graphdef: Any = None

  @property
  def observation(self) -> LearnedPredictor:
    """σ_o alone, as a `LearnedPredictor` (its params: ``params["observe"]``)."""
    return LearnedPredictor(self.graphdef, self.geometric, self.occupancy_temperature)

  @staticmethod
  def _part(params, name: str):
    if not isinstance(params, Mapping) or name not in params:
      raise ValueError(f"CNABUPredictor params must be a dict with 'observe', 'push' and 'grasp' entries (the "
                       f"nnx.State of each network, None for a geometric skill), got {type(params).__name__}")
    return params[name]

  def observe(self, params, belief: Belief, depth, labels, intrinsics: Intrinsics, pose, grid: GridSpec,
              stride: int = 1) -> Belief:
    """σ_o: `LearnedPredictor.observe` with ``params["observe"]``."""
    return self.observation.observe(self._part(params, "observe"), belief, depth, labels, intrinsics, pose, grid,
                                    stride=stride)

  def push(self, params, belief: Belief, start_xy, end_xy, swept, grid: GridSpec) -> Belief:
    """σ_p: the push CNABU's `ActionCNABU.push` (the geometric rule without one)."""
    if self.push_graphdef is None:
      return self.geometric.push(None, belief, start_xy, end_xy, swept, grid)
    return nnx.merge(self.push_graphdef, self._part(params, "push")).push(belief, start_xy, end_xy, swept, grid)

  def grasp(self, params, belief: Belief, center_xy, swept, grid: GridSpec) -> Belief:
    """σ_g: the grasp CNABU's `ActionCNABU.grasp` (the geometric rule without one)."""
    if self.grasp_graphdef is None:
      return self.geometric.grasp(None, belief, center_xy, swept, grid)
    return nnx.merge(self.grasp_graphdef, self._part(params, "grasp")).grasp(belief, center_xy, swept, grid)


def cnabu_predictor(observation: tuple[LearnedPredictor, Any], push: nnx.Module | None = None,
                    grasp: nnx.Module | None = None) -> tuple[CNABUPredictor, dict]:
  """``(CNABUPredictor, params)`` of a σ_o ``(LearnedPredictor, params)`` pair (e.g. `load_learned_predictor`'s) and
  the push / grasp CNABUs (`models.action.ActionCNABU`, e.g. `models.action.load_action_cnabu`'s; None: geometric).

  Raises:
    ValueError: ``observation`` is not a LearnedPredictor pair, or a network is not an action CNABU of its skill.
  """
  if not (isinstance(observation, tuple) and len(observation) == 2 and isinstance(observation[0], LearnedPredictor)):
    raise ValueError("observation must be a (LearnedPredictor, params) pair (load_learned_predictor's result)")
  pred, obs_params = observation
  graphdefs, params = {}, {"observe": obs_params}
  for skill, module in (("push", push), ("grasp", grasp)):
    if module is None:
      graphdefs[skill], params[skill] = None, None
      continue
    got = getattr(getattr(module, "config", None), "skill", None)
    if not isinstance(module, nnx.Module) or got != skill:
      raise ValueError(f"{skill} must be an ActionCNABU of skill {skill!r}, got a {type(module).__name__} "
                       f"(skill {got!r})")
    graphdefs[skill], params[skill] = nnx.split(module)
  return CNABUPredictor(pred.graphdef, pred.geometric, pred.occupancy_temperature, graphdefs["push"],
                        graphdefs["grasp"]), params
