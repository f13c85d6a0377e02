r"""`geometric_grasp_proposals`: a named geometric baseline for grasp hypotheses G'_t (not FE-vMF).

Antipodal grasps on the belief's front-surface points (FPP, Eq. 12), scored geometrically and returned as
a padded `GraspBuffer` with Beta affordance evidence, so the planner can pass them through
`fusion.fuse` exactly like FE-vMF hypotheses. Steps (all static shapes, jittable):

1. **Candidates.** ``num_contacts`` first points are drawn uniformly from the valid surface points. By default
   (``partner_search="span"``, the rule for a robot reaching into a shelf from its open front) every point is
   tried with every approach of the set ``approach_yaws`` × ``approach_elevations`` (degrees; yaw about z from
   the open front +y, elevation positive downwards): the pads' centre is pushed ``grasp_depth`` into the object
   along the approach a (it must be believed occupied, E[occupancy] ≥ ``free_threshold``), the baseline b is
   the horizontal direction ⟂ a, and the line through the centre is marched both ways along ±b in
   quarter-voxel steps to the first known-free samples (E < ``free_threshold``; unobserved space counts as
   matter, so an exit is always observed free space, never a gap nobody has seen). The width is the distance
   between the two free boundaries plus ``contact_offset`` on each side (default 0): the observation update
   marks a voxel free only when a ray passed all the way through it, so the true surface usually lies on the
   object's side of the boundary and an offset only adds clearance — at 2 cm a half-voxel offset on each side
   made the open fingers need more free space than a dense shelf's gaps hold. (A ray grazing a curved face
   can clear a voxel the face still cuts; the width is then up to a voxel short, the commonest cause of the
   failed grasps measured at 1 cm.) The contact
   faces must be observed and within the friction cone (half-angle atan μ) around ∓b, measured from the free
   boundaries themselves rather than from occupancy normals (which unobserved neighbours bias): the same
   march half a pad width above and below the centre line, and ``slant_depth`` deeper along a, must find
   free space, and the boundary's slope between those lines must be below μ on both sides (a face that widens
   behind the contacts, like a rotated box's front corner, squeezes the object out of the pads). The pads
   open past the widest sampled boundary.
   The ``span_keep`` best options per point (by quality, step 4) go on to the collision check, and the first
   free one is kept.

   The older rules pair contacts on the surface (b from the points, a from the elevations at yaw 0 in order of
   preference, each made ⟂ b by Gram–Schmidt and skipped when that leaves less than half of it):
   ``"march"`` finds each first contact's partner where the line p₁ − t n₁ leaves the believed object (the
   first known-free voxel; b = −n₁; width = the far voxel's centre along b plus half a voxel, plus the near
   contact's offset; the far normal must lie in the friction cone around b); ``"sample"`` draws
   ``num_partners`` partner candidates uniformly from the surface points and keeps the most antipodal pair
   whose normals both lie in the cone, whose width fits the stroke and whose segment crosses no known-free
   sample (``segment_samples``). Both move the contacts out by ``contact_offset`` along ∓b (surface points
   are voxel centres, on average half a voxel inside the surface): c = p₁ − δ b, w = ‖p₂ − p₁‖ + 2δ.
2. **Widths** are what the contacts span, not inflated: the fingers open ``open_margin`` wider on the way in
   and the executability check lets them close on what lies between them.
3. **Executability.** Each option is checked against the belief (`collision`'s belief check with
   ``collision`` config, approach path included); per point the first free option is kept.
4. **Quality** q ∈ [0, 1] = antipodality × width margin × approach preference, with antipodality
   (min of the two normals' cosines with ∓b − cos θ)/(1 − cos θ), width margin 1 − exp(−(max_width − w)/``width_margin``) (smooth:
   0.63 at one ``width_margin`` of spare stroke, 0.98 at four), and
   approach preference 1 − ∠(a, +y)/180° (front 1, top-down 0.5). Colliding or non-antipodal → invalid.
5. **Evidence** (the rule, Eq. 10 form α = e_α + 1, β = e_β + 1):

   * f_obs — observed fraction of the object surface under the two pads: a ``pad_samples²`` lattice over
     each pad's footprint (pad width along a × b, pad length along a) at the two contacts' surface
     voxels (the last voxels inside the object); a sample is observed when its voxel's uncertainty 2/(α+β) < ``observed_uncertainty`` (the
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
    contact_offset: how far each contact is moved out along the baseline (metres; None: ``"span"`` 0 — its
      contacts are the free boundaries —, ``"march"``/``"sample"`` half a voxel — their contacts are surface
      voxel centres).
    width_margin: spare-stroke scale (metres) of the smooth width factor of the quality.
    segment_samples: samples between the two contacts that must not be known free.
    free_threshold: E[occupancy] below which a voxel is known free.
    approach_elevations: approach tilts (degrees, in [−90, 90]) from the front (+y, 0) towards top-down (−z, 90);
      negative tilts upwards. ``"span"``: every (yaw, elevation) pair is tried; ``"march"``/``"sample"``: the
      elevations at yaw 0, in order of preference.
    approach_yaws: ``"span"``: approach rotations about z (degrees, in [−90, 90]) from the open front.
    grasp_depth: ``"span"``: how far (metres) the pads' centre lies behind the surface point along the approach.
    slant_depth: ``"span"``: the contact faces' slant along the approach is measured between the pads' centre line
      and a line this much deeper (metres; None: 1.5 voxels, so the two lines always lie in different voxel
      layers; 0: not measured).
    span_keep: ``"span"``: options per point (the best by quality) that are checked for collisions.
    depth: contact depth d of the pose convention (`representation.contact_to_pose`).
    observed_uncertainty: a voxel counts as observed when 2/(α+β) is below this.
    pad_samples: samples per axis of the pad footprints for f_obs and u_c.
    evidence_scale, uncertainty_scale: s_e and s_u of the evidence rule (module docstring).
    kappa_b, kappa_a: vMF concentrations at full observation.
    collision: `CollisionConfig` of the belief check.
    partner_search: ``"span"`` (default): approach first — from each point pushed ``grasp_depth`` in along each
      approach, the horizontal line ⟂ a is marched both ways to known-free space (module docstring, step 1);
      ``"march"``: each first contact's partner is found across the object, by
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
  approach_elevations: tuple[float, ...] = (0.0, 25.0, -15.0)
  approach_yaws: tuple[float, ...] = (0.0, -20.0, 20.0)
  grasp_depth: float = 0.0125
  slant_depth: float | None = None
  span_keep: int = 2
  depth: float = 0.0
  observed_uncertainty: float = 0.5
  pad_samples: int = 3
  evidence_scale: float = 10.0
  uncertainty_scale: float = 5.0
  kappa_b: float = 20.0
  kappa_a: float = 10.0
  collision: CollisionConfig = CollisionConfig(tolerance=0.001)
  partner_search: str = "span"

  def __post_init__(self):
    for name in ("capacity", "num_contacts", "num_partners", "segment_samples", "pad_samples", "span_keep"):
      v = getattr(self, name)
      if isinstance(v, bool) or not float(v).is_integer() or int(v) < 1:
        raise ValueError(f"ProposerConfig.{name} must be a positive integer, got {v!r}")
    for name in ("friction", "width_margin", "evidence_scale"):
      if not float(getattr(self, name)) > 0:
        raise ValueError(f"ProposerConfig.{name} must be positive, got {getattr(self, name)!r}")
    for name in ("min_width", "uncertainty_scale", "kappa_b", "kappa_a", "grasp_depth"):
      if not float(getattr(self, name)) >= 0:
        raise ValueError(f"ProposerConfig.{name} must be ≥ 0, got {getattr(self, name)!r}")
    if self.slant_depth is not None and not float(self.slant_depth) >= 0:
      raise ValueError(f"ProposerConfig.slant_depth must be ≥ 0 or None, got {self.slant_depth!r}")
    if self.contact_offset is not None and not float(self.contact_offset) >= 0:
      raise ValueError(f"ProposerConfig.contact_offset must be ≥ 0 or None, got {self.contact_offset!r}")
    for name in ("approach_elevations", "approach_yaws"):
      ang = tuple(float(e) for e in getattr(self, name))
      if not ang or any(not -90.0 <= e <= 90.0 for e in ang):
        raise ValueError(f"ProposerConfig.{name} must be angles in [-90, 90] degrees, got {ang!r}")
      object.__setattr__(self, name, ang)
    for name in ("free_threshold", "observed_uncertainty"):
      if not 0.0 < float(getattr(self, name)) <= 1.0:
        raise ValueError(f"ProposerConfig.{name} must lie in (0, 1], got {getattr(self, name)!r}")
    if self.partner_search not in ("span", "march", "sample"):
      raise ValueError(f"ProposerConfig.partner_search must be 'span', 'march' or 'sample', got {self.partner_search!r}")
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


def _approach_set(yaws, elevations):
  """Unit approaches (K, 3) of the yaw × elevation set (degrees), their horizontal baselines b ⟂ a, and
  preferences."""
  yaw, el = np.meshgrid(np.deg2rad(yaws), np.deg2rad(elevations), indexing="ij")
  yaw, el = yaw.reshape(-1), el.reshape(-1)
  a = np.stack([np.sin(yaw) * np.cos(el), np.cos(yaw) * np.cos(el), -np.sin(el)], -1)
  b = np.stack([np.cos(yaw), -np.sin(yaw), np.zeros_like(yaw)], -1)  # horizontal, ⟂ a (b = x at yaw 0)
  tilt = np.degrees(np.arccos(np.clip(a[:, 1], -1.0, 1.0)))  # angle from the open front +y
  return a, b, 1.0 - tilt / 180.0


def _first_free(prob, start, direction, t, cfg, grid):
  """Along ``start + t·direction`` (T samples): any known-free sample, the first one's index."""
  samples = start[..., None, :] + t[:, None] * direction[..., None, :]
  free = grid.values_at(prob, samples, 1.0) < cfg.free_threshold  # outside the grid is not an exit
  return jnp.any(free, -1), jnp.argmax(free, -1)


def _span(p1, ok1, prob, grid, spec, cfg, offset, cos_t, step):
  """"span" candidates: per surface point the best grasps over the approach set (module docstring, step 1)."""
  a_k, b_k, pref_k = (jnp.asarray(x, jnp.float32)  # (K, 3), (K, 3), (K,)
                      for x in _approach_set(cfg.approach_yaws, cfg.approach_elevations))
  nk = a_k.shape[0]
  fine = 0.5 * step  # quarter-voxel samples: the known-free boundary to within an eighth of a voxel
  t = (jnp.arange(int(math.ceil(spec.max_width / fine))) + 1.0) * fine  # (T,)
  centre = p1[:, None] + cfg.grasp_depth * a_k[None]  # (N, K, 3): the pads' centre line, inside the object
  inside = grid.values_at(prob, centre, 0.0) >= cfg.free_threshold
  bb = jnp.broadcast_to(b_k[None], centre.shape)
  has_p, ip = _first_free(prob, centre, bb, t, cfg, grid)
  has_m, im = _first_free(prob, centre, -bb, t, cfg, grid)
  tp, tm = t[ip] - 0.5 * fine, t[im] - 0.5 * fine  # where the known-free space begins on either side
  last_p = centre + (tp - 0.5 * fine)[..., None] * bb  # the last samples inside the object
  last_m = centre - (tm - 0.5 * fine)[..., None] * bb
  # the contact faces' slant, from the free boundaries along the pads' footprint: a half pad width above and
  # below (y = a × b) and ``slant_depth`` deeper along a (a face that widens behind the contacts — a rotated
  # box's corner — squeezes the object out of the pads); each must be found, i.e. that face observed
  aa = jnp.broadcast_to(a_k[None], centre.shape)
  y_ax = jnp.cross(aa, bb)
  h_y = 0.5 * spec.pad_size[1]
  h_a = 1.5 * grid.voxel_size if cfg.slant_depth is None else float(cfg.slant_depth)
  slope, reach = [], []
  for sign, t_mid in ((1.0, tp), (-1.0, tm)):
    ends = [_first_free(prob, centre + off, sign * bb, t, cfg, grid) for off in (h_y * y_ax, -h_y * y_ax, h_a * aa)]
    (hu, iu), (hd, idn), (ha, ia) = ends
    s_y = jnp.where(hu & hd, jnp.abs(t[iu] - t[idn]) / (2.0 * h_y), jnp.inf)
    t_deep = t[ia] - 0.5 * fine
    s_a = jnp.where(ha, jnp.abs(t_deep - t_mid) / h_a, jnp.inf) if h_a > 0 else 0.0
    slope.append(jnp.maximum(s_y, s_a))
    reach.append(jnp.maximum(t_mid, jnp.where(ha, t_deep, t_mid)))
  c_anti = 1.0 / jnp.sqrt(1.0 + jnp.maximum(slope[0], slope[1]) ** 2)  # cos of the steepest face's tilt from ∓b
  tp, tm = reach  # the pads open past the widest of the sampled boundaries
  w = tp + tm + 2.0 * offset  # each contact ``offset`` beyond that boundary
  contact = centre - (tm + offset)[..., None] * bb
  span = tp + tm  # the believed extent between the two boundaries
  ok = (ok1[:, None] & inside & has_p & has_m & (span >= cfg.min_width) & (w <= spec.max_width) & (c_anti >= cos_t))
  anti = jnp.clip((c_anti - cos_t) / (1.0 - cos_t), 0.0, 1.0)
  wfac = -jnp.expm1(-jnp.maximum(spec.max_width - w, 0.0) / cfg.width_margin)
  score = jnp.where(ok, anti * wfac * pref_k[None], -1.0)
  keep = min(int(cfg.span_keep), nk)
  _, order = jax.lax.top_k(score, keep)  # (N, keep) the best approaches per point, checked for collisions
  take = lambda x: jnp.take_along_axis(x, order.reshape(order.shape + (1,) * (x.ndim - 2)), axis=1)  # noqa: E731
  n = p1.shape[0]
  a = jnp.broadcast_to(a_k[None], centre.shape)
  sel = dict(a=take(a), b=take(bb), c=take(contact), w=take(w), ok=take(ok), anti=take(anti),
             pref=take(jnp.broadcast_to(pref_k[None], ok.shape)), near=take(last_m), far=take(last_p))
  return sel, n, keep


def _pairs(p1, n1, ok1, k2, points, normals, valid, prob, grid, spec, cfg, offset, cos_t, step):
  """"march" / "sample" pairs: baseline, width, antipodality per first contact (module docstring, step 1)."""
  rows = jnp.arange(cfg.num_contacts)
  if cfg.partner_search == "march":
    # the partner across the object: march from p1 along −n1 to the first known-free sample
    t = (jnp.arange(int(math.ceil(spec.max_width / step))) + 1.0) * step  # (T,)
    norm1 = jnp.linalg.norm(n1, axis=-1)
    bl = -n1 / jnp.maximum(norm1, 1e-9)[:, None]
    has, exit_i = _first_free(prob, p1, bl, t, cfg, grid)
    t_exit = t[exit_i]
    far = p1 + (t_exit - step)[:, None] * bl  # the last sample inside
    far_c = grid.index_to_world(grid.world_to_index(far))  # its voxel's centre
    w = offset + jnp.sum((far_c - p1) * bl, -1) + 0.5 * grid.voxel_size  # surfaces half a voxel out
    n2 = grid.values_at(occupancy_normals(prob, grid), far, 0.0)  # outward normal at the far side
    c2 = jnp.sum(n2 * bl, -1)
    ok = (ok1 & (norm1 > 0.5) & has & (w - 2 * offset >= cfg.min_width) & (w <= spec.max_width) & (c2 >= cos_t))
    anti = jnp.clip((c2 - cos_t) / (1.0 - cos_t), 0.0, 1.0)
  else:
    i2, ok2 = _draw(k2, valid, cfg.num_partners)
    p2, n2 = points[i2], normals[i2]
    # antipodal pairs (num_contacts × num_partners)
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
    known_free = grid.values_at(prob, mids, 1.0) < cfg.free_threshold
    pair_ok = pair_ok & ~jnp.any(known_free, -1)
    anti = (jnp.minimum(c1, c2) - cos_t) / (1.0 - cos_t)
    score = jnp.where(pair_ok, anti, -1.0)
    j = jnp.argmax(score, axis=1)
    ok = pair_ok[rows, j]
    anti = jnp.clip(anti[rows, j], 0.0, 1.0)
    bl = b[rows, j]
    w = width[rows, j]
  contact = p1 - offset * bl
  # approaches in order of preference (elevations at yaw 0), each made ⟂ b; all are checked, the first free is kept
  a_k, _, pref_k = (jnp.asarray(x, jnp.float32) for x in _approach_set((0.0,), cfg.approach_elevations))
  ne = a_k.shape[0]
  bb = jnp.broadcast_to(bl[:, None], (cfg.num_contacts, ne, 3))
  resid = jnp.linalg.norm(a_k[None] - jnp.sum(a_k[None] * bb, -1, keepdims=True) * bb, axis=-1)
  _, app = orthonormalize(bb, jnp.broadcast_to(a_k[None], bb.shape))
  rep = lambda x: jnp.broadcast_to(x[:, None], x.shape[:1] + (ne,) + x.shape[1:])  # noqa: E731
  sel = dict(a=app, b=bb, c=rep(contact), w=rep(w), ok=rep(ok) & (resid >= 0.5), anti=rep(anti),
             pref=jnp.broadcast_to(pref_k[None], (cfg.num_contacts, ne)), near=rep(p1), far=rep(contact + (w - offset)[:, None] * bl))
  return sel, cfg.num_contacts, ne


def _propose(belief, points, normals, valid, key, grid, shelf, spec, config):
  cfg = config
  vs = grid.voxel_size
  if cfg.contact_offset is not None:
    offset = float(cfg.contact_offset)
  else:
    offset = 0.0 if cfg.partner_search == "span" else 0.5 * vs
  cos_t = 1.0 / math.sqrt(1.0 + cfg.friction ** 2)
  step = 0.5 * vs
  prob = expected_occupancy(belief)
  unc = occupancy_uncertainty(belief)

  # 1. candidates: (N points, K options) each — approach, baseline, first contact, width, antipodality
  k1, k2 = jax.random.split(key)
  i1, ok1 = _draw(k1, valid, cfg.num_contacts)
  p1, n1 = points[i1], normals[i1]
  if cfg.partner_search == "span":
    sel, n, k = _span(p1, ok1, prob, grid, spec, cfg, offset, cos_t, step)
  else:
    sel, n, k = _pairs(p1, n1, ok1, k2, points, normals, valid, prob, grid, spec, cfg, offset, cos_t, step)

  # 2. executability in the belief; per point the first free option (in order of preference / score) is kept
  flat = lambda x: x.reshape((n * k,) + x.shape[2:])  # noqa: E731
  pose = contact_to_pose(flat(sel["c"]), flat(sel["b"]), flat(sel["a"]), flat(sel["w"]), depth=cfg.depth, spec=spec)
  col = belief_grasp_collisions_unchecked(belief, pose.pos, pose.rot, pose.width, grid, shelf, spec, cfg.collision)
  free = col.free.reshape(n, k) & sel["ok"]
  first = jnp.argmax(free, axis=1)
  ok = jnp.any(free, axis=1)
  rows = jnp.arange(n)
  pick = lambda x: x[rows, first]  # noqa: E731
  a, bl, contact, w, anti, pref = (pick(sel[name]) for name in ("a", "b", "c", "w", "anti", "pref"))
  pad_near, pad_far = pick(sel["near"]), pick(sel["far"])

  # 3. quality and evidence
  wfac = -jnp.expm1(-jnp.maximum(spec.max_width - w, 0.0) / cfg.width_margin)
  q = jnp.where(ok, anti * wfac * pref, 0.0)
  y_ax = jnp.cross(a, bl)
  m = cfg.pad_samples
  grid_u = (jnp.arange(m) + 0.5) / m - 0.5
  patch = (grid_u[:, None, None, None] * spec.pad_size[1] * y_ax[None, None] +
           grid_u[None, :, None, None] * spec.pad_size[2] * a[None, None])  # (m, m, n1, 3) pad footprints
  patch = jnp.moveaxis(patch.reshape(m * m, -1, 3), 0, 1)  # (n1, m², 3)
  under = jnp.concatenate([pad_near[:, None] + patch, pad_far[:, None] + patch], axis=1)  # (n1, 2m², 3)
  u_pads = grid.values_at(unc, under, 1.0)
  f_obs = jnp.mean((u_pads < cfg.observed_uncertainty).astype(jnp.float32), -1)
  u_c = jnp.mean(u_pads, -1)
  e_a = jnp.where(ok, cfg.evidence_scale * q * f_obs, 0.0)
  e_b = jnp.where(ok, cfg.evidence_scale * (1.0 - q) * f_obs + cfg.uncertainty_scale * u_c, 0.0)

  # 4. keep the strongest
  mass = jnp.where(ok, e_a / (e_a + e_b + 2.0), -1.0)
  cap = cfg.capacity
  k = min(cap, cfg.num_contacts)
  _, idx = jax.lax.top_k(mass, k)

  def pad(x, fill):  # per point → (cap, ...) in top-k order
    x = x[idx]
    if k < cap:
      x = jnp.concatenate([x, jnp.broadcast_to(jnp.asarray(fill, x.dtype), (cap - k,) + x.shape[1:])])
    return x

  v = pad(ok, False)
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
