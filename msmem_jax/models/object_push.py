r"""The object-level learned σ_p: a push moves the belief's objects rigidly, each by a motion a network predicts.

The per-voxel push CNABU (`models.action`) has to learn where each voxel of a pushed object goes; on the CPU
data it does not beat the geometric rule (RESULTS.md). Most of what a push changes is *which* objects move
and by how much: in the shelf's dense scenes a push moves 7 objects on average, and the rule moves only the
first one the tool touches, by the tool's travel past the contact. Measured on the validation pushes of
``msmem generate actions --skill push``, moving every belief object by its true motion (an oracle) would
score a change IoU of 0.60 against the rule's 0.36; moving only the touched object by its true motion, 0.41.
This module predicts those motions.

**Objects.** The belief's objects are the connected components (4-connected) of its top-down *footprint*:
the columns holding a voxel with ``E > ½`` (`planner.predictors.footprint`). `label_components` labels them
with static shapes (max-label propagation for ``label_iterations`` steps, then the ``max_components`` largest
kept, largest first); its result is a *slot map* ``(nx, ny)`` int32, ``K = max_components`` where no kept
object lies. Objects closer than a cell merge into one component, as in the rule.

**Features** (`component_features`), in the push frame: origin at the push start, ``u`` along the push, ``v``
= ``u`` turned +90° about z; lengths in units of `FEATURE_SCALE` metres. Per object (token): its cells' mean, min
and max along ``u`` and ``v`` (columns 0–5); its area (column 6), top height and mean column fill; the share of
its cells the tool sweeps; whether it is the object the tool touches first (the rule's contact: `first_contact`)
and where along the push that contact lies; its centroid in the grid (the shelf's walls bound motion); its
distance from the centre line and its extents; its relation to the touched object and the tool (the gap from the
touched object's far face to its near face, the share of its width the touched object and the swept corridor
overlap, and the tool's travel past the contact if it is the touched one); the push (length, travel past the
contact, direction, end points in the grid); and its mean class probabilities (``n_classes``). A token per empty
slot is zero and masked out.

**Network** (`ObjectPushNet`): a linear embedding, ``depth`` pre-norm transformer blocks (masked multi-head
self-attention across the objects, so that a push's chain through its neighbours can be represented, and an
MLP), and a head with four outputs per object: the logit that it moves, its centroid's displacement along
``u`` and ``v`` and its yaw change (radians).

**Update** (`apply_motions`): objects whose move probability exceeds ``move_threshold`` leave their old
voxels, which become free with their shadow returned to the prior and their cells vacated as the rule does
(`planner.predictors.vacate`); each lands at its predicted pose: every cell of the map is mapped back by the
object's inverse rigid motion (rotation about the object's centroid, then translation) and takes the source
column's object voxels and Dirichlet (nearest cell). The swept voxels become free. All functions are pure
and single-push: batch with `jax.vmap`.

**Vacated voxels** (optional: ``config.vacate``, `with_vacate`, ``msmem train export --vacate-from``). A trained
per-voxel push CNABU (`models.action`) runs beside the object model. Where it says a voxel that is occupied
before the push is left free, and the object model keeps that voxel occupied, the voxel takes the CNABU's
evidence (`add_vacated`). This catches what rigid objects cannot express: a part of a merged component that
moved while the rest stayed, or an object that toppled. The two networks are trained apart; the CNABU's weights
travel in the same checkpoint.

**Training** (`motion_targets`, `train.object_push`): each object is matched to the scene object it holds
(the object whose pre-push position lies in its cells, nearest its centroid; else the nearest within
``match_radius``); its target is that object's yaw change and the displacement of the component's centroid
under the object's rigid motion; an object moved when the centroid moved more than ``move_epsilon`` or turned
more than ``turn_epsilon``. Unmatched objects do not count in the loss.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from msmem_jax.belief import Belief, expected_occupancy
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.models._config import jsonable, known_fields
from msmem_jax.models.action import ActionCNABU, ActionCNABUConfig
from msmem_jax.planner.predictors import GeometricPredictorConfig, footprint, vacate

__all__ = ["BASE_FEATURES", "CHECKPOINT_MODEL", "Components", "FEATURE_SCALE", "MIXERS", "ObjectPushConfig",
           "ObjectPushNet", "add_vacated", "apply_motions", "component_features", "first_contact", "label_components", "load_object_push",
           "motion_targets", "object_push_features", "pair_relations", "push_frame", "with_vacate"]

#: ``config.json``'s ``model`` of an object-level σ_p checkpoint.
CHECKPOINT_MODEL = "object_push"
#: Metres per feature unit (lengths are divided by it).
FEATURE_SCALE = 0.1
#: How object tokens exchange information: self-attention blocks or interaction-network rounds.
MIXERS = ("attention", "interaction")
#: Features per object token besides its class probabilities (`component_features`; a token has
#: ``BASE_FEATURES + n_classes``: `ObjectPushConfig.num_features`).
BASE_FEATURES = 29


@dataclasses.dataclass(frozen=True)
class ObjectPushConfig:
  """Static configuration of the object-level σ_p (module docstring).

  Attributes:
    max_components: objects kept per belief (K, the token count).
    label_iterations: steps of label propagation (bounds the size of a component along its cells).
    width, depth, heads: the transformer's token width, block count and attention heads.
    move_threshold: objects whose move probability exceeds it are moved.
    match_radius, move_epsilon, turn_epsilon: the training targets' matching radius (m) and what counts as
      moved (m, rad).
    rule: the geometric rule's config (what is an object voxel, free and prior evidence, the contact search).
    vacate: the config of a per-voxel push CNABU whose vacated voxels join the prediction (module docstring,
      "Vacated voxels"; `with_vacate`), or None.
  """

  max_components: int = 24
  n_classes: int = 15
  label_iterations: int = 60
  width: int = 64
  depth: int = 2
  heads: int = 4
  mixer: str = "attention"
  move_threshold: float = 0.5
  match_radius: float = 0.05
  move_epsilon: float = 0.01
  turn_epsilon: float = 0.1
  rule: GeometricPredictorConfig = GeometricPredictorConfig()
  vacate: ActionCNABUConfig | None = None

  def __post_init__(self):
    for name in ("max_components", "n_classes", "label_iterations", "width", "depth", "heads"):
      v = getattr(self, name)
      if not isinstance(v, int) or v < 1:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")
    if self.mixer not in MIXERS:
      raise ValueError(f"mixer must be one of {MIXERS}, got {self.mixer!r}")
    if self.width % self.heads:
      raise ValueError(f"width ({self.width}) must be a multiple of heads ({self.heads})")
    if not 0.0 < self.move_threshold < 1.0:
      raise ValueError(f"move_threshold must be in (0, 1), got {self.move_threshold}")
    for name in ("match_radius", "move_epsilon", "turn_epsilon"):
      if getattr(self, name) <= 0:
        raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
    if self.vacate is not None and (not isinstance(self.vacate, ActionCNABUConfig) or self.vacate.skill != "push"):
      raise ValueError(f"vacate must be a push ActionCNABUConfig or None, got {self.vacate!r}")

  @property
  def skill(self) -> str:
    """The manipulation this model predicts (the seam's check beside the action CNABUs')."""
    return "push"

  @property
  def num_features(self) -> int:
    """Features per object token."""
    return BASE_FEATURES + self.n_classes

  def to_dict(self) -> dict:
    return jsonable(dataclasses.asdict(self))

  @classmethod
  def from_dict(cls, data: Mapping[str, Any]) -> "ObjectPushConfig":
    data = dict(known_fields(cls, data, "object push config"))
    if isinstance(data.get("vacate"), Mapping):
      data["vacate"] = ActionCNABUConfig.from_dict(data["vacate"])
    if isinstance(data.get("rule"), Mapping):
      rule = dict(data["rule"])
      rule.pop("observation", None)  # σ_o's parameters play no part in a push
      data["rule"] = GeometricPredictorConfig(**known_fields(GeometricPredictorConfig, rule, "geometric config"))
    return cls(**data)


class Components(NamedTuple):
  """A belief's objects (module docstring): ``slots`` ``(nx, ny)`` int32 (K where none), ``mask`` ``(K,)``
  bool (slot holds an object), ``area`` ``(K,)`` cells, ``centroid`` ``(K, 2)`` world xy."""

  slots: jax.Array
  mask: jax.Array
  area: jax.Array
  centroid: jax.Array


def label_components(foot, max_components: int, iterations: int, grid: GridSpec) -> Components:
  """The 4-connected components of the bool map ``foot`` ``(nx, ny)``, the ``max_components`` largest kept
  (largest first; ties by label). Labels propagate for ``iterations`` steps: a component whose cells lie
  further apart along its cells than that splits."""
  foot = jnp.asarray(foot, bool)
  nx, ny = foot.shape
  ids = jnp.where(foot, jnp.arange(1, nx * ny + 1, dtype=jnp.int32).reshape(nx, ny), 0)

  def body(_, lab):
    m = jnp.maximum(lab, jnp.pad(lab[1:], ((0, 1), (0, 0))))
    m = jnp.maximum(m, jnp.pad(lab[:-1], ((1, 0), (0, 0))))
    m = jnp.maximum(m, jnp.pad(lab[:, 1:], ((0, 0), (0, 1))))
    m = jnp.maximum(m, jnp.pad(lab[:, :-1], ((0, 0), (1, 0))))
    return jnp.where(foot, m, 0)

  lab = jax.lax.fori_loop(0, iterations, body, ids)
  area = jnp.zeros(nx * ny + 1, jnp.float32).at[lab.ravel()].add(1.0).at[0].set(0.0)
  k = max_components
  top_area, top_label = jax.lax.top_k(area, k)
  keep = top_area > 0
  slot_of = jnp.full(nx * ny + 1, k, jnp.int32).at[top_label].set(jnp.where(keep, jnp.arange(k), k))
  slot_of = slot_of.at[0].set(k)
  slots = slot_of[lab]
  onehot = jax.nn.one_hot(slots, k, dtype=jnp.float32)  # (nx, ny, K); zero where slot == K
  xy = grid.cell_centers_2d()
  total = jnp.maximum(onehot.sum((0, 1)), 1.0)
  centroid = jnp.einsum("ijk,ijc->kc", onehot, xy) / total[:, None]
  return Components(slots, keep, top_area, centroid)


def push_frame(start_xy, end_xy):
  """``(u, v, length)``: the push's unit direction, its +90° turn and its length (a zero push points along +y)."""
  d = jnp.asarray(end_xy, jnp.float32) - jnp.asarray(start_xy, jnp.float32)
  length = jnp.linalg.norm(d)
  u = jnp.where(length > 1e-9, d / jnp.maximum(length, 1e-9), jnp.array([0.0, 1.0], jnp.float32))
  v = jnp.stack([-u[1], u[0]])
  return u, v, length


def first_contact(foot, start_xy, end_xy, grid: GridSpec, samples: int):
  """``(i, j, s, hit)``: the first footprint cell along the push segment (the rule's contact), its fraction
  ``s`` of the way from start to end, and whether the segment touches the footprint at all."""
  start = jnp.asarray(start_xy, jnp.float32)
  end = jnp.asarray(end_xy, jnp.float32)
  s = jnp.linspace(0.0, 1.0, samples)
  pts = start[None] + s[:, None] * (end - start)[None]
  i, j, ok = grid.cell_of(pts)
  touch = ok & foot[i, j]
  first = jnp.argmax(touch)
  return i[first], j[first], s[first], jnp.any(touch)


def component_features(belief: Belief, comps: Components, start_xy, end_xy, swept, grid: GridSpec,
                       rule: GeometricPredictorConfig):
  """``(K, BASE_FEATURES + n_classes)`` float32 tokens of a push (module docstring, "Features"); rows of empty slots are 0."""
  k = comps.mask.shape[0]
  occ3 = expected_occupancy(belief) > rule.occupied
  foot = jnp.any(occ3, -1)
  start = jnp.asarray(start_xy, jnp.float32)
  end = jnp.asarray(end_xy, jnp.float32)
  u, v, length = push_frame(start, end)
  xy = grid.cell_centers_2d()
  rel = xy - start
  a = rel @ u / FEATURE_SCALE
  b = rel @ v / FEATURE_SCALE
  nz = belief.occupancy.shape[2]
  z_top = jnp.max(jnp.where(occ3, jnp.arange(1, nz + 1), 0), -1) * grid.voxel_size / FEATURE_SCALE
  fill = occ3.sum(-1) / nz
  swept2 = jnp.any(jnp.asarray(swept, bool), -1)
  probs = belief.semantic / jnp.sum(belief.semantic, -1, keepdims=True)  # expected class probabilities per cell
  onehot = jax.nn.one_hot(comps.slots, k, dtype=jnp.float32)
  member = onehot > 0
  n = jnp.maximum(onehot.sum((0, 1)), 1.0)

  def mean(x):
    return jnp.einsum("ijk,ij->k", onehot, x) / n

  def lo(x):
    return jnp.min(jnp.where(member, x[..., None], 1e3), (0, 1))

  def hi(x):
    return jnp.max(jnp.where(member, x[..., None], -1e3), (0, 1))

  ci, cj, cs, hit = first_contact(foot, start, end, grid, rule.segment_samples)
  touched = (jnp.arange(k) == comps.slots[ci, cj]) & hit
  lower = jnp.asarray(grid.origin[:2], jnp.float32)
  extent = jnp.asarray(np.asarray(grid.extent[:2]), jnp.float32)
  cen = (comps.centroid - lower) / extent * 2.0 - 1.0
  travel = jnp.where(hit, (1.0 - cs) * length, 0.0) / FEATURE_SCALE  # the tool's travel past the contact
  push = jnp.concatenate([jnp.stack([length / FEATURE_SCALE, travel]), u, (start - lower) / extent * 2 - 1,
                          (end - lower) / extent * 2 - 1])
  a_lo, a_hi, b_lo, b_hi = lo(a), hi(a), lo(b), hi(b)
  t = touched.astype(jnp.float32)
  t_a_hi, t_b_lo, t_b_hi = (jnp.sum(t * x) for x in (a_hi, b_lo, b_hi))
  width_b = jnp.maximum(b_hi - b_lo, 1e-3)
  overlap_t = jnp.clip(jnp.minimum(b_hi, t_b_hi) - jnp.maximum(b_lo, t_b_lo), 0.0, None) / width_b
  sw_b = jnp.where(swept2, b, jnp.nan)
  s_lo, s_hi = jnp.nanmin(sw_b), jnp.nanmax(sw_b)
  overlap_s = jnp.where(jnp.any(swept2), jnp.clip(jnp.minimum(b_hi, s_hi) - jnp.maximum(b_lo, s_lo), 0.0, None) / width_b,
                        0.0)
  relation = jnp.stack([jnp.where(hit, a_lo - t_a_hi, 0.0), jnp.where(hit, overlap_t, 0.0), overlap_s,
                        t * travel], -1)
  feats = jnp.concatenate([
      jnp.stack([mean(a), a_lo, a_hi, mean(b), b_lo, b_hi], -1),
      jnp.stack([comps.area * grid.voxel_size ** 2 / FEATURE_SCALE ** 2, hi(z_top), mean(fill), mean(swept2),
                 touched.astype(jnp.float32), jnp.where(touched, cs * length / FEATURE_SCALE, 0.0)], -1),
      cen,
      jnp.stack([jnp.abs(mean(b)), a_hi - a_lo, b_hi - b_lo], -1),
      relation,
      jnp.broadcast_to(push, (k, push.shape[0])),
      jnp.einsum("ijk,ijc->kc", onehot, probs) / n[:, None],
  ], -1)
  return jnp.where(comps.mask[:, None], feats, 0.0).astype(jnp.float32)


def object_push_features(belief: Belief, start_xy, end_xy, swept, grid: GridSpec, config: ObjectPushConfig):
  """``(components, tokens)`` of one push: `label_components` of the belief's footprint and
  `component_features`."""
  foot = footprint(belief, config.rule)
  comps = label_components(foot, config.max_components, config.label_iterations, grid)
  return comps, component_features(belief, comps, start_xy, end_xy, swept, grid, config.rule)


def apply_motions(belief: Belief, comps: Components, moving, motion, start_xy, end_xy, swept, grid: GridSpec,
                  rule: GeometricPredictorConfig) -> Belief:
  """The belief after the objects ``moving`` ``(K,)`` bool made the rigid motions ``motion`` ``(K, 3)`` (centroid
  displacement along the push's ``u`` and ``v`` in metres, yaw change in radians); module docstring, "Update"."""
  k = comps.mask.shape[0]
  moving = jnp.asarray(moving, bool) & comps.mask
  u, v, _ = push_frame(start_xy, end_xy)
  disp = motion[:, 0:1] * u + motion[:, 1:2] * v  # (K, 2) world
  theta = motion[:, 2]
  occ3 = expected_occupancy(belief) > rule.occupied
  slot_moving = jnp.concatenate([moving, jnp.zeros((1,), bool)])[comps.slots]  # (nx, ny)
  swept = jnp.asarray(swept, bool)
  base, obj = vacate(belief, slot_moving, swept, rule)
  xy = grid.cell_centers_2d()  # (nx, ny, 2)
  c = comps.centroid  # (K, 2)
  # inverse motion of every cell under every object's motion: source = R(-θ)(x - c - d) + c
  p = xy[None] - (c + disp)[:, None, None, :]  # (K, nx, ny, 2)
  cos, sin = jnp.cos(-theta)[:, None, None], jnp.sin(-theta)[:, None, None]
  sx = cos * p[..., 0] - sin * p[..., 1] + c[:, 0, None, None]
  sy = sin * p[..., 0] + cos * p[..., 1] + c[:, 1, None, None]
  si, sj, ok = grid.cell_of(jnp.stack([sx, sy], -1))
  lands = ok & (comps.slots[si, sj] == jnp.arange(k)[:, None, None]) & moving[:, None, None]  # (K, nx, ny)
  any_lands = jnp.any(lands, 0)
  who = jnp.argmax(lands, 0)  # the first (largest) object landing on a cell
  src_i = jnp.take_along_axis(si, who[None], 0)[0]
  src_j = jnp.take_along_axis(sj, who[None], 0)[0]
  src_obj = obj[src_i, src_j] & any_lands[..., None]  # (nx, ny, nz): object voxels landing here
  occupancy = jnp.where(src_obj[..., None], belief.occupancy[src_i, src_j], base.occupancy)
  semantic = jnp.where(any_lands[..., None], belief.semantic[src_i, src_j], base.semantic)
  return Belief(occupancy, semantic)


class _Block(nnx.Module):
  def __init__(self, width: int, heads: int, rngs: nnx.Rngs):
    self.norm1 = nnx.LayerNorm(width, rngs=rngs)
    self.attn = nnx.MultiHeadAttention(num_heads=heads, in_features=width, qkv_features=width, out_features=width,
                                       decode=False, rngs=rngs)
    self.norm2 = nnx.LayerNorm(width, rngs=rngs)
    self.fc1 = nnx.Linear(width, 2 * width, rngs=rngs)
    self.fc2 = nnx.Linear(2 * width, width, rngs=rngs)

  def __call__(self, x, mask):
    attn_mask = mask[..., None, None, :] & mask[..., None, :, None]
    h = self.norm1(x)
    x = x + self.attn(h, h, h, mask=attn_mask)
    return x + self.fc2(jax.nn.gelu(self.fc1(self.norm2(x))))


def pair_relations(tokens):
  """``(..., K, K, 6)``: for every ordered pair (i, j) of object tokens, j's offset from i along ``u`` and ``v``
  (centroids) and the gaps and overlaps of their extents along ``u`` and ``v`` (feature units)."""
  mean_a, lo_a, hi_a, mean_b, lo_b, hi_b = (tokens[..., c] for c in range(6))

  def pair(x):
    return x[..., None, :] - x[..., :, None]

  gap_a = jnp.maximum(lo_a[..., None, :] - hi_a[..., :, None], lo_a[..., :, None] - hi_a[..., None, :])
  gap_b = jnp.maximum(lo_b[..., None, :] - hi_b[..., :, None], lo_b[..., :, None] - hi_b[..., None, :])
  ahead = lo_a[..., None, :] - hi_a[..., :, None]  # how far j's near face lies ahead of i's far face
  return jnp.stack([pair(mean_a), pair(mean_b), gap_a, gap_b, ahead, jnp.minimum(gap_a, gap_b)], -1)


class _Interaction(nnx.Module):
  """One round of an interaction network: messages from every object j to every object i (an MLP of both
  tokens and their `pair_relations`), summed over j, update i's token through an MLP (residual)."""

  def __init__(self, width: int, rngs: nnx.Rngs):
    self.norm = nnx.LayerNorm(width, rngs=rngs)
    self.edge1 = nnx.Linear(2 * width + 6, width, rngs=rngs)
    self.edge2 = nnx.Linear(width, width, rngs=rngs)
    self.node1 = nnx.Linear(2 * width, 2 * width, rngs=rngs)
    self.node2 = nnx.Linear(2 * width, width, rngs=rngs)

  def __call__(self, x, rel, mask):
    h = self.norm(x)
    k = h.shape[-2]
    hi = jnp.broadcast_to(h[..., :, None, :], h.shape[:-1] + (k, h.shape[-1]))
    hj = jnp.broadcast_to(h[..., None, :, :], h.shape[:-1] + (k, h.shape[-1]))
    e = self.edge2(jax.nn.gelu(self.edge1(jnp.concatenate([hi, hj, rel], -1))))
    pair_mask = mask[..., None, :] & mask[..., :, None] & ~jnp.eye(k, dtype=bool)
    msg = jnp.sum(jnp.where(pair_mask[..., None], e, 0.0), -2)
    return x + self.node2(jax.nn.gelu(self.node1(jnp.concatenate([h, msg], -1))))


class ObjectPushNet(nnx.Module):
  """Object tokens ``(..., K, num_features)`` and their mask ``(..., K)`` → ``(..., K, 4)``: move logit,
  displacement along ``u`` and ``v`` (metres) and yaw change (radians). Module docstring, "Network"."""

  def __init__(self, config: ObjectPushConfig, *, rngs: nnx.Rngs):
    self.config = config
    self.embed = nnx.Linear(config.num_features, config.width, rngs=rngs)
    block = _Interaction if config.mixer == "interaction" else _Block
    self.blocks = nnx.List([block(config.width, config.heads, rngs) if block is _Block else block(config.width, rngs)
                            for _ in range(config.depth)])
    self.norm = nnx.LayerNorm(config.width, rngs=rngs)
    self.head = nnx.Linear(config.width, 4, rngs=rngs)
    self.vacate_net = None if config.vacate is None else ActionCNABU(config.vacate, rngs=rngs)

  def __call__(self, tokens, mask):
    x = self.embed(tokens)
    rel = pair_relations(tokens) if self.config.mixer == "interaction" else None
    for block in self.blocks:
      x = block(x, rel, mask) if rel is not None else block(x, mask)
    out = self.head(self.norm(x))
    return jnp.concatenate([out[..., :1], out[..., 1:3] * FEATURE_SCALE, out[..., 3:]], -1)

  def push(self, belief: Belief, start_xy, end_xy, swept, grid: GridSpec, move_threshold=None) -> Belief:
    """σ_p of one push (`planner.predictors.Predictor.push` without ``params``); ``move_threshold`` (may be traced)
    replaces the config's.

    Raises:
      ValueError: a belief with another number of classes than the network's.
    """
    c = self.config
    if belief.semantic.shape[-1] != c.n_classes:
      raise ValueError(f"the belief has {belief.semantic.shape[-1]} classes; this object push model was trained on "
                       f"{c.n_classes}")
    comps, tokens = object_push_features(belief, start_xy, end_xy, swept, grid, c)
    out = self(tokens, comps.mask)
    moving = jax.nn.sigmoid(out[:, 0]) > (c.move_threshold if move_threshold is None else move_threshold)
    after = apply_motions(belief, comps, moving, out[:, 1:], start_xy, end_xy, swept, grid, c.rule)
    if self.vacate_net is None:
      return after
    return add_vacated(belief, after, self.vacate_net.push(belief, start_xy, end_xy, swept, grid), c.rule.occupied)


def add_vacated(before: Belief, objects: Belief, voxels: Belief, occupied: float = 0.5) -> Belief:
  """The object model's prediction ``objects`` with the voxels that the per-voxel prediction ``voxels`` vacates
  added: where a voxel is occupied (``E > occupied``) before the push and in ``objects`` but not in ``voxels``,
  it takes ``voxels``' evidence (module docstring, "Vacated voxels"); cells keep ``objects``' semantics."""
  e0, e1, e2 = (expected_occupancy(b) > occupied for b in (before, objects, voxels))
  vacated = e0 & e1 & ~e2
  return Belief(jnp.where(vacated[..., None], voxels.occupancy, objects.occupancy), objects.semantic)


def with_vacate(net: ObjectPushNet, cnabu: ActionCNABU) -> ObjectPushNet:
  """A new `ObjectPushNet` with ``net``'s weights whose predictions also vacate what the push CNABU ``cnabu`` vacates
  (its config's ``vacate`` is ``cnabu``'s config; ``msmem train export --vacate-from``).

  Raises:
    ValueError: ``cnabu`` is not a push CNABU, or ``net`` has a vacate network already.
  """
  if not isinstance(cnabu, ActionCNABU) or cnabu.config.skill != "push":
    raise ValueError(f"the vacate network must be a push ActionCNABU, got {type(cnabu).__name__}")
  if net.config.vacate is not None:
    raise ValueError("this object push model already has a vacate network")
  config = dataclasses.replace(net.config, vacate=cnabu.config)
  combined = nnx.eval_shape(lambda: ObjectPushNet(config, rngs=nnx.Rngs(0)))
  graphdef, _ = nnx.split(combined, nnx.Param)
  own = nnx.to_pure_dict(nnx.state(net, nnx.Param))
  own["vacate_net"] = nnx.to_pure_dict(nnx.state(cnabu, nnx.Param))
  state = nnx.state(combined, nnx.Param)
  nnx.replace_by_pure_dict(state, own)
  return nnx.merge(graphdef, state)


def load_object_push(path) -> ObjectPushNet:
  """The trained `ObjectPushNet` of a checkpoint (a step folder, ``checkpoints/`` or a ``msmem train push-objects``
  run folder: the newest complete checkpoint), rebuilt from its ``config.json``.

  Raises:
    FileNotFoundError: no checkpoint at ``path``.
    ValueError: a corrupt checkpoint, or one that is not an object push model's.
  """
  from msmem_jax.train.loop import restore_module  # pylint: disable=import-outside-toplevel

  return restore_module(path, CHECKPOINT_MODEL, "object_push", ObjectPushConfig.from_dict,
                        lambda c, rngs: ObjectPushNet(c, rngs=rngs), "object push").module()


# ---------------------------------------------------------------------------------------------- training targets
def _yaw(q) -> np.ndarray:
  q = np.asarray(q, np.float64)
  w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def motion_targets(comps: Components, example: Mapping[str, np.ndarray], start_xy, end_xy, grid: GridSpec,
                   config: ObjectPushConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """``(motion (K, 3), moved (K,), matched (K,))`` training targets of one push example (module docstring,
  "Training"; ``example`` has ``scene_pos/quat``, ``after_pos/quat``, ``scene_valid``)."""
  slots = np.asarray(comps.slots)
  mask = np.asarray(comps.mask)
  cen = np.asarray(comps.centroid, np.float64)
  k = mask.shape[0]
  valid = np.asarray(example["scene_valid"], bool)
  p0 = np.asarray(example["scene_pos"], np.float64)[:, :2]
  p1 = np.asarray(example["after_pos"], np.float64)[:, :2]
  dyaw = _yaw(example["after_quat"]) - _yaw(example["scene_quat"])
  dyaw = (dyaw + math.pi) % (2 * math.pi) - math.pi
  i, j, inside = (np.asarray(a) for a in grid.cell_of(p0))
  obj_slot = np.where(inside & valid, slots[i, j], k)
  u, v, _ = (np.asarray(a, np.float64) for a in push_frame(start_xy, end_xy))
  motion = np.zeros((k, 3), np.float32)
  moved = np.zeros(k, bool)
  matched = np.zeros(k, bool)
  for s in np.flatnonzero(mask):
    dist = np.linalg.norm(p0 - cen[s], axis=1)
    dist[~valid] = np.inf
    inside_s = np.flatnonzero(obj_slot == s)
    o = int(inside_s[np.argmin(dist[inside_s])]) if len(inside_s) else int(np.argmin(dist))
    if not len(inside_s) and dist[o] > config.match_radius:
      continue
    th = float(dyaw[o])
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    d = p1[o] + rot @ (cen[s] - p0[o]) - cen[s]
    motion[s] = (d @ u, d @ v, th)
    moved[s] = np.linalg.norm(d) > config.move_epsilon or abs(th) > config.turn_epsilon
    matched[s] = True
  return motion, moved, matched
