r"""`geometric_grasp_proposals`: a named geometric baseline for grasp hypotheses G'_t (not FE-vMF).

Antipodal grasps on the belief's front-surface points (FPP, Eq. 12), scored geometrically and returned as
a padded `GraspBuffer` with Beta affordance evidence, so the planner can pass them through
`fusion.fuse` exactly like FE-vMF hypotheses. Steps (all static shapes, jittable):

1. **Pairs.** ``num_contacts`` first contacts are drawn uniformly from the valid surface points; by default
   (``partner_search="march"``) each one's partner is where the line p₁ − t n₁ leaves the believed object
   (the first known-free voxel; b = −n₁, so the first contact is exactly antipodal and the far side's
   occupancy normal must lie in the friction cone around b; width = the far voxel's centre along b plus half
   a voxel, plus the near contact's offset). The original rule (``"sample"``): ``num_partners`` partner
   candidates are drawn uniformly
   from the valid surface points (``key``). A pair (p₁, p₂) with baseline b = (p₂ − p₁)/‖·‖ is antipodal
   when both outward normals lie in the friction cone (half-angle atan μ): −n₁·b ≥ cos θ and n₂·b ≥ cos θ,
   its width fits the stroke, and no sample on the segment between them is known free
   (E[occupancy] < ``free_threshold``: the pair must not span a gap between two objects). Each first
   contact keeps its most antipodal partner.
2. **Contacts.** Surface points are voxel centres, on average half a voxel inside the surface, so both
   contacts are moved out by ``contact_offset`` (default half a voxel) along ∓b: c = p₁ − δ b,
   w = ‖p₂ − p₁‖ + 2δ — the width the contacts span, not inflated (the fingers open ``open_margin`` wider on
   the way in, and the executability check lets them close on what lies between them).
3. **Approach.** Candidate approaches tilt from the open front (+y) towards straight down (−z) by
   ``approach_elevations``; each is made ⟂ b by Gram–Schmidt (b primary) and skipped when that leaves less
   than half of it (sin∠(â, b) < 0.5). The first collision-free one in that order (`collision`'s belief
   check with ``collision`` config, approach path included) is kept.
4. **Quality** q ∈ [0, 1] = antipodality × width margin × approach preference, with antipodality
   (min(−n₁·b, n₂·b) − cos θ)/(1 − cos θ), width margin 1 − exp(−(max_width − w)/``width_margin``) (smooth:
   0.63 at one ``width_margin`` of spare stroke, 0.98 at four), and
   approach preference 1 − elevation/180° (front 1, top-down 0.5). Colliding or non-antipodal → invalid.
5. **Evidence** (the rule, Eq. 10 form α = e_α + 1, β = e_β + 1):

   * f_obs — observed fraction of the object surface under the two pads: a ``pad_samples²`` lattice over
     each pad's footprint (pad width along a × b, pad length along a) at the two contacts' surface
     voxels; a sample is observed when its voxel's uncertainty 2/(α+β) < ``observed_uncertainty`` (the
     interior of an object is never observed, so only the surface counts);
   * u_c — the mean occupancy uncertainty of the same samples;
   * e_α = s_e · q · f_obs,  e_β = s_e · (1 − q) · f_obs + s_u · u_c,  with s_e = ``evidence_scale``,
     s_u = ``uncertainty_scale``;
   * κ_b = ``kappa_b`` · f_obs, κ_â = ``kappa_a`` · f_obs (μ_â is the chosen approach, already ⟂ b).

   A well-observed, high-quality grasp gets E[q] → (1 + s_e)/(2 + s_e) and low uncertainty; an unobserved
   one gets little evidence either way plus β evidence from the uncertain contacts, so E[q] < 0.5 and
   `fuse` (``min_affordance`` 0.5) ignores it until more of the object has been seen.
6. The ``capacity`` grasps with the largest belief mass b = e_α/(e_α + e_β + 2) are returned (padding
   rows ``valid == False``).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax._validate import instance_or_default
from msmem_jax.belief import Belief, expected_occupancy, occupancy_uncertainty
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.grasp.collision import CollisionConfig, belief_grasp_collisions_unchecked
from msmem_jax.grasp.fpp import SurfacePoints, occupancy_normals
from msmem_jax.grasp.fusion import GraspBuffer
from msmem_jax.grasp.representation import contact_to_pose, orthonormalize
from msmem_jax.robot.gripper import GripperSpec
from msmem_jax.robot.workspace import ShelfSpec

__all__ = ["ProposerConfig", "geometric_grasp_proposals"]


@dataclasses.dataclass(frozen=True)
class ProposerConfig:
  """Parameters of `geometric_grasp_proposals` (hashable; a static argument).

  Attributes:
    capacity: size of the returned `GraspBuffer`.
    num_contacts: first contacts drawn from the surface points.
    num_partners: partner candidates drawn from the surface points.
    friction: μ of the friction cone (half-angle atan μ).
    min_width: smallest contact distance ‖p₂ − p₁‖ (metres).
    contact_offset: how far each contact is moved out of its surface voxel along the baseline (metres;
      None: half a voxel).
    width_margin: spare-stroke scale (metres) of the smooth width factor of the quality.
    segment_samples: samples between the two contacts that must not be known free.
    free_threshold: E[occupancy] below which a voxel is known free.
    approach_elevations: approach tilts (degrees) from the front (+y, 0) towards top-down (−z, 90), in
      order of preference.
    depth: contact depth d of the pose convention (`representation.contact_to_pose`).
    observed_uncertainty: a voxel counts as observed when 2/(α+β) is below this.
    pad_samples: samples per axis of the pad footprints for f_obs and u_c.
    evidence_scale, uncertainty_scale: s_e and s_u of the evidence rule (module docstring).
    kappa_b, kappa_a: vMF concentrations at full observation.
    collision: `CollisionConfig` of the belief check.
    partner_search: ``"march"`` (default): each first contact's partner is found across the object, by
      marching from p₁ along −n₁ (half-voxel steps, up to the stroke) to the first known-free sample
      (E[occupancy] < ``free_threshold``; unobserved interior counts as matter, outside the grid is no exit);
      ``"sample"``: the best of ``num_partners`` surface points drawn at random (the original rule, which
      needs both faces among the sampled front-surface points).
  """

  capacity: int = 64
  num_contacts: int = 256
  num_partners: int = 1024
  friction: float = 0.5
  min_width: float = 0.005
  contact_offset: float | None = None
  width_margin: float = 0.005
  segment_samples: int = 5
  free_threshold: float = 0.5
  approach_elevations: tuple[float, ...] = (0.0, 30.0, 60.0, 90.0)
  depth: float = 0.0
  observed_uncertainty: float = 0.5
  pad_samples: int = 3
  evidence_scale: float = 10.0
  uncertainty_scale: float = 5.0
  kappa_b: float = 20.0
  kappa_a: float = 10.0
  collision: CollisionConfig = CollisionConfig(tolerance=0.001)
  partner_search: str = "march"

  def __post_init__(self):
    for name in ("capacity", "num_contacts", "num_partners", "segment_samples", "pad_samples"):
      v = getattr(self, name)
      if isinstance(v, bool) or not float(v).is_integer() or int(v) < 1:
        raise ValueError(f"ProposerConfig.{name} must be a positive integer, got {v!r}")
    for name in ("friction", "width_margin", "evidence_scale"):
      if not float(getattr(self, name)) > 0:
        raise ValueError(f"ProposerConfig.{name} must be positive, got {getattr(self, name)!r}")
    for name in ("min_width", "uncertainty_scale", "kappa_b", "kappa_a"):
      if not float(getattr(self, name)) >= 0:
        raise ValueError(f"ProposerConfig.{name} must be ≥ 0, got {getattr(self, name)!r}")
    if self.contact_offset is not None and not float(self.contact_offset) >= 0:
      raise ValueError(f"ProposerConfig.contact_offset must be ≥ 0 or None, got {self.contact_offset!r}")
    el = tuple(float(e) for e in self.approach_elevations)
    if not el or any(not 0.0 <= e <= 90.0 for e in el):
      raise ValueError(f"ProposerConfig.approach_elevations must be angles in [0, 90] degrees, got {el!r}")
    object.__setattr__(self, "approach_elevations", el)
    for name in ("free_threshold", "observed_uncertainty"):
      if not 0.0 < float(getattr(self, name)) <= 1.0:
        raise ValueError(f"ProposerConfig.{name} must lie in (0, 1], got {getattr(self, name)!r}")
    if self.partner_search not in ("march", "sample"):
      raise ValueError(f"ProposerConfig.partner_search must be 'march' or 'sample', got {self.partner_search!r}")
    if not isinstance(self.collision, CollisionConfig):
      raise ValueError(f"ProposerConfig.collision must be a CollisionConfig, got {type(self.collision).__name__}")


def _draw(key, valid, n: int):
  """``n`` indices of valid entries, uniformly without replacement (padding: ``ok == False``)."""
  m = valid.shape[0]
  k = min(n, m)
  prio = jnp.where(valid, jax.random.uniform(key, (m,), minval=0.5, maxval=1.0), 0.0)
  top, idx = jax.lax.top_k(prio, k)
  ok = top > 0
  if k < n:
    idx = jnp.concatenate([idx, jnp.zeros((n - k,), idx.dtype)])
    ok = jnp.concatenate([ok, jnp.zeros((n - k,), bool)])
  return idx, ok


def _propose(belief, points, normals, valid, key, grid, shelf, spec, config):
  cfg = config
  vs = grid.voxel_size
  offset = 0.5 * vs if cfg.contact_offset is None else float(cfg.contact_offset)
  cos_t = 1.0 / math.sqrt(1.0 + cfg.friction ** 2)
  prob = expected_occupancy(belief)
  unc = occupancy_uncertainty(belief)
  nx, ny, nz = grid.shape
  origin = jnp.asarray(grid.origin, jnp.float32)

  def voxel_values(field, x, outside):  # field (nx, ny, nz, ...) at points x (..., 3) → (...) + field's trailing
    ijk = jnp.floor((x - origin) / vs).astype(jnp.int32)
    ok = jnp.all((ijk >= 0) & (ijk < jnp.array(grid.shape)), -1)
    flat = (ijk[..., 0] * ny + ijk[..., 1]) * nz + ijk[..., 2]
    rest = field.shape[3:]
    vals = jnp.take(field.reshape((-1,) + rest), jnp.where(ok, flat, 0), axis=0)
    return jnp.where(ok.reshape(ok.shape + (1,) * len(rest)), vals, outside)

  k1, k2 = jax.random.split(key)
  i1, ok1 = _draw(k1, valid, cfg.num_contacts)
  p1, n1 = points[i1], normals[i1]
  rows = jnp.arange(cfg.num_contacts)
  if cfg.partner_search == "march":
    # 1. the partner across the object: march from p1 along −n1 to the first known-free sample
    step = 0.5 * vs
    t = (jnp.arange(int(math.ceil(spec.max_width / step))) + 1.0) * step  # (T,)
    norm1 = jnp.linalg.norm(n1, axis=-1)
    bl = -n1 / jnp.maximum(norm1, 1e-9)[:, None]
    samples = p1[:, None] + t[None, :, None] * bl[:, None]  # (n1, T, 3)
    free = voxel_values(prob, samples, 1.0) < cfg.free_threshold  # outside the grid is not an exit
    exit_i = jnp.argmax(free, axis=1)
    t_exit = t[exit_i]
    far = p1 + (t_exit - step)[:, None] * bl  # the last sample inside
    far_c = origin + (jnp.floor((far - origin) / vs) + 0.5) * vs  # its voxel's centre
    w = offset + jnp.sum((far_c - p1) * bl, -1) + 0.5 * vs  # both surfaces half a voxel out of the centres
    n2 = voxel_values(occupancy_normals(prob, grid), far, 0.0)  # outward normal at the far side
    c2 = jnp.sum(n2 * bl, -1)
    ok = (ok1 & (norm1 > 0.5) & jnp.any(free, axis=1) & (w - 2 * offset >= cfg.min_width) & (w <= spec.max_width) &
          (c2 >= cos_t))
    anti = jnp.clip((c2 - cos_t) / (1.0 - cos_t), 0.0, 1.0)
  else:
    i2, ok2 = _draw(k2, valid, cfg.num_partners)
    p2, n2 = points[i2], normals[i2]
    # 1. antipodal pairs (num_contacts × num_partners)
    d = p2[None] - p1[:, None]
    dist = jnp.linalg.norm(d, axis=-1)
    b = d / jnp.maximum(dist, 1e-9)[..., None]
    c1 = -jnp.sum(n1[:, None] * b, -1)
    c2 = jnp.sum(n2[None] * b, -1)
    width = dist + 2 * offset
    pair_ok = (ok1[:, None] & ok2[None] & (dist >= cfg.min_width) & (width <= spec.max_width) & (c1 >= cos_t) &
               (c2 >= cos_t))
    s = (jnp.arange(cfg.segment_samples) + 1.0) / (cfg.segment_samples + 1.0)
    mids = p1[:, None, None] + s[:, None] * d[:, :, None]  # (n1, n2, S, 3)
    known_free = voxel_values(prob, mids, 1.0) < cfg.free_threshold
    pair_ok = pair_ok & ~jnp.any(known_free, -1)
    anti = (jnp.minimum(c1, c2) - cos_t) / (1.0 - cos_t)
    score = jnp.where(pair_ok, anti, -1.0)
    j = jnp.argmax(score, axis=1)
    ok = pair_ok[rows, j]
    anti = jnp.clip(anti[rows, j], 0.0, 1.0)
    bl = b[rows, j]
    w = width[rows, j]
  contact = p1 - offset * bl

  # 2. approaches, in order of preference; the first collision-free one is kept
  el = np.deg2rad(np.asarray(cfg.approach_elevations))
  a_hat = jnp.asarray(np.stack([np.zeros_like(el), np.cos(el), -np.sin(el)], -1), jnp.float32)  # (E, 3)
  ne = a_hat.shape[0]
  bb = jnp.broadcast_to(bl[:, None], (cfg.num_contacts, ne, 3))
  resid = jnp.linalg.norm(a_hat[None] - jnp.sum(a_hat[None] * bb, -1, keepdims=True) * bb, axis=-1)
  _, app = orthonormalize(bb, jnp.broadcast_to(a_hat[None], bb.shape))
  pose = contact_to_pose(jnp.broadcast_to(contact[:, None], bb.shape), bb, app,
                         jnp.broadcast_to(w[:, None], bb.shape[:2]), depth=cfg.depth, spec=spec)
  flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
  col = belief_grasp_collisions_unchecked(belief, flat(pose.pos), flat(pose.rot), flat(pose.width), grid, shelf, spec, cfg.collision)
  free = col.free.reshape(cfg.num_contacts, ne) & (resid >= 0.5)
  first = jnp.argmax(free, axis=1)
  has = jnp.any(free, axis=1)
  ok = ok & has
  a = app[rows, first]
  pref = 1.0 - jnp.asarray(np.asarray(cfg.approach_elevations) / 180.0, jnp.float32)[first]

  # 3. quality and evidence
  wfac = -jnp.expm1(-jnp.maximum(spec.max_width - w, 0.0) / cfg.width_margin)
  q = jnp.where(ok, anti * wfac * pref, 0.0)
  y_ax = jnp.cross(a, bl)
  m = cfg.pad_samples
  grid_u = (jnp.arange(m) + 0.5) / m - 0.5
  patch = (grid_u[:, None, None, None] * spec.pad_size[1] * y_ax[None, None] +
           grid_u[None, :, None, None] * spec.pad_size[2] * a[None, None])  # (m, m, n1, 3) pad footprints
  patch = jnp.moveaxis(patch.reshape(m * m, -1, 3), 0, 1)  # (n1, m², 3)
  p_far = contact + (w - offset)[:, None] * bl  # (near) the second contact's surface voxel
  under = jnp.concatenate([p1[:, None] + patch, p_far[:, None] + patch], axis=1)  # (n1, 2m², 3)
  u_pads = voxel_values(unc, under, 1.0)
  f_obs = jnp.mean((u_pads < cfg.observed_uncertainty).astype(jnp.float32), -1)
  u_c = jnp.mean(u_pads, -1)
  e_a = jnp.where(ok, cfg.evidence_scale * q * f_obs, 0.0)
  e_b = jnp.where(ok, cfg.evidence_scale * (1.0 - q) * f_obs + cfg.uncertainty_scale * u_c, 0.0)

  # 4. keep the strongest
  mass = jnp.where(ok, e_a / (e_a + e_b + 2.0), -1.0)
  cap = cfg.capacity
  k = min(cap, cfg.num_contacts)
  top, idx = jax.lax.top_k(mass, k)
  keep = top >= 0

  def pad(x, fill):
    x = x[idx]
    if k < cap:
      x = jnp.concatenate([x, jnp.broadcast_to(jnp.asarray(fill, x.dtype), (cap - k,) + x.shape[1:])])
    return x

  v = pad(keep, False)
  mask = lambda x, fill: jnp.where(v.reshape(v.shape + (1,) * (x.ndim - 1)), x, fill)  # noqa: E731
  return GraspBuffer(
      contact=mask(pad(contact, 0.0), 0.0), width=mask(pad(w, 0.0), 0.0),
      mu_b=mask(pad(bl, 0.0), jnp.array([1.0, 0.0, 0.0])), kappa_b=mask(pad(cfg.kappa_b * f_obs, 0.0), 0.0),
      mu_ahat=mask(pad(a, 0.0), jnp.array([0.0, 0.0, 1.0])), kappa_ahat=mask(pad(cfg.kappa_a * f_obs, 0.0), 0.0),
      alpha=mask(pad(1.0 + e_a, 1.0), 1.0), beta=mask(pad(1.0 + e_b, 1.0), 1.0), valid=v)


def geometric_grasp_proposals(belief: Belief, grid: GridSpec, surface: SurfacePoints, key,
                              shelf: ShelfSpec | None = None, spec: GripperSpec | None = None,
                              config: ProposerConfig | None = None) -> GraspBuffer:
  """Geometric antipodal grasp hypotheses on the belief's surface points (see the module docstring).

  Args:
    belief: the `Belief` on ``grid``.
    grid: its `GridSpec`.
    surface: `SurfacePoints` of the belief (`fpp.frontier_point_projection`; normals point outwards).
    key: PRNG key (which points become first contacts and partners).
    shelf: the `ShelfSpec` (boards and the open front for the approach check).
    spec: the `GripperSpec`.
    config: `ProposerConfig`.

  Returns:
    A `GraspBuffer` of ``config.capacity`` entries (invalid rows padded), ordered by belief mass.

  Raises:
    ValueError: wrong types or shapes.
  """
  if not isinstance(belief, Belief):
    raise ValueError(f"belief must be a Belief, got {type(belief).__name__}")
  if not isinstance(grid, GridSpec):
    raise ValueError(f"grid must be a GridSpec, got {type(grid).__name__}")
  belief.validate(grid)
  if not isinstance(surface, SurfacePoints):
    raise ValueError(f"surface must be SurfacePoints, got {type(surface).__name__}")
  n = np.shape(surface.points)[0]
  if np.shape(surface.points) != (n, 3) or np.shape(surface.normals) != (n, 3) or np.shape(surface.valid) != (n,):
    raise ValueError(f"surface must hold points (N, 3), normals (N, 3), valid (N,), got "
                     f"{np.shape(surface.points)}, {np.shape(surface.normals)}, {np.shape(surface.valid)}")
  shelf = instance_or_default("shelf", shelf, ShelfSpec)
  spec = instance_or_default("spec", spec, GripperSpec)
  config = instance_or_default("config", config, ProposerConfig)
  return _propose(belief, jnp.asarray(surface.points, jnp.float32), jnp.asarray(surface.normals, jnp.float32),
                  jnp.asarray(surface.valid, bool), key, grid, shelf, spec, config)
