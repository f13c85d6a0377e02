"""The evidential map belief and its geometric observation update.

`Belief` holds per-voxel Beta occupancy evidence ``(nx, ny, nz, 2)`` (``[..., 0] = α`` occupied,
``[..., 1] = β`` free) and a top-down per-cell Dirichlet over classes ``(nx, ny, C)`` (class 0 =
background/shelf). Everything here is pure and single-scene; vmap over scenes or candidates.

`integrate_observation` is the **geometric** observation update — a classic ray-casting evidence
counter — not the learned observation CNABU σ_o (which is another implementation of the same role).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax import evidential
from msmem_jax._validate import check_finite_array, check_int_range, check_integer_dtype, check_pose, check_shape
from msmem_jax.geometry.camera import Intrinsics, camera_rays
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.geometry.raycast import Segment, march


@struct.dataclass
class Belief:
  """Evidential metric-semantic belief of one scene.

  Attributes:
    occupancy: ``(nx, ny, nz, 2)`` Beta evidence, ``[..., 0] = α`` (occupied), ``[..., 1] = β`` (free).
    semantic: ``(nx, ny, C)`` Dirichlet concentrations of the top-down class map.
  """

  occupancy: jax.Array
  semantic: jax.Array

  @property
  def n_classes(self) -> int:
    return self.semantic.shape[-1]

  @property
  def grid_shape(self) -> tuple[int, int, int]:
    return tuple(self.occupancy.shape[-4:-1])

  def validate(self, grid: GridSpec | None = None, name: str = "belief") -> "Belief":
    """Check the belief; returns ``self``. The public check of a belief before a jitted call.

    Shapes are always checked: ``occupancy`` ``(nx, ny, nz, 2)`` (``grid.shape`` when ``grid`` is given) and
    ``semantic`` ``(nx, ny, C)``. For concrete (non-traced) arrays every evidence value must moreover be
    finite and positive (Beta/Dirichlet parameters > 0): one NaN voxel makes the gain of every view whose
    rays reach it NaN. Inside ``jax.jit`` the arrays are tracers and only the shapes are checked, so the
    functions of this module and of `msmem_jax.info_gain` that validate their beliefs check values only when
    called eagerly; a caller that jits them should call ``belief.validate(grid)`` once, outside jit, on each
    belief it passes in (and `msmem_jax.info_gain.validate_occupancy_probability` on a bare ``occ_prob``).

    Args:
      grid: optional `GridSpec` the belief must be on.
      name: the belief's name in error messages (e.g. ``"before"``).

    Raises:
      ValueError: naming ``{name}.occupancy`` or ``{name}.semantic`` and what is wrong.
    """
    occ, sem = self.occupancy, self.semantic
    if np.ndim(occ) != 4 or np.shape(occ)[-1] != 2:
      raise ValueError(f"{name}.occupancy must have shape (nx, ny, nz, 2), got {np.shape(occ)}")
    if np.ndim(sem) != 3:
      raise ValueError(f"{name}.semantic must have shape (nx, ny, n_classes), got {np.shape(sem)}")
    if np.shape(sem)[:2] != np.shape(occ)[:2]:
      raise ValueError(f"{name}.semantic {np.shape(sem)} and {name}.occupancy {np.shape(occ)} disagree on (nx, ny)")
    if grid is not None and tuple(np.shape(occ)[:3]) != grid.shape:
      raise ValueError(f"{name}.occupancy has grid shape {np.shape(occ)[:3]}, expected grid.shape {grid.shape}")
    # Beta / Dirichlet parameters: finite and positive (value checks skip tracers)
    check_finite_array(f"{name}.occupancy", occ, lo=0.0, lo_open=True)
    check_finite_array(f"{name}.semantic", sem, lo=0.0, lo_open=True)
    return self


def uniform_prior(grid: GridSpec, n_classes: int, evidence: float = 1.0) -> Belief:
  """Beta(e, e) in every voxel and Dirichlet(e, …, e) in every cell (MEM starts from all ones)."""
  if isinstance(n_classes, bool) or int(n_classes) != n_classes or n_classes < 2:
    raise ValueError(f"n_classes must be an integer ≥ 2 (background + objects), got {n_classes!r}")
  if not (float(evidence) > 0):
    raise ValueError(f"evidence must be positive, got {evidence!r}")
  occ = jnp.full(grid.shape + (2,), evidence, jnp.float32)
  sem = jnp.full(grid.shape2d + (int(n_classes),), evidence, jnp.float32)
  return Belief(occ, sem)


def expected_occupancy(belief: Belief):
  """E[Φ^O] = α / (α + β), ``(nx, ny, nz)`` (Eq. 1)."""
  return evidential.beta_mean(belief.occupancy[..., 0], belief.occupancy[..., 1])


def occupancy_uncertainty(belief: Belief):
  """Per-voxel epistemic uncertainty 2 / (α + β) ∈ (0, 1] at the Beta(1, 1) prior."""
  return evidential.beta_uncertainty(belief.occupancy[..., 0], belief.occupancy[..., 1])


def expected_semantics(belief: Belief):
  """E[Φ^S] = η / Σ η, ``(nx, ny, C)`` (Eq. 2)."""
  return evidential.dirichlet_mean(belief.semantic)


def semantic_uncertainty(belief: Belief):
  """Per-cell Dirichlet uncertainty K / Σ η, ``(nx, ny)`` (the quantity thresholded in Eq. 5)."""
  return evidential.dirichlet_uncertainty(belief.semantic)


def estimated_class(belief: Belief):
  """ρ = argmax_c E[Φ^S_c] per cell, ``(nx, ny)`` int32."""
  return jnp.argmax(belief.semantic, axis=-1).astype(jnp.int32)


@dataclasses.dataclass(frozen=True)
class ObservationParams:
  """Evidence weights and limits of the geometric observation update.

  Attributes:
    w_occupied: α added to a voxel that holds a return (once per observation). The voxel is the one
      just behind the surface (the return point nudged 1 % of a voxel along the ray), so a surface on
      a voxel face occupies the voxel inside the object and the shelf floor at the grid's lower face
      occupies no voxel (it still labels its top-down cell as background).
    w_free: β added to a voxel that a ray passes entirely before its return (once per observation;
      a voxel that is both hit and passed in the same observation counts as hit).
    w_semantic: Dirichlet evidence added to the observed class of a top-down cell. Object returns
      take precedence over background returns (class 0: floor, walls, ceiling board) in a cell's
      column, and the highest return of that kind decides the class (MEM's height map, which
      excludes the ceiling).
    free_margin: metres before the return within which voxels are not marked free (sensor noise).
    no_return_range: optical depth (m) to which a ray with no return (NaN/0/inf depth) is taken as free
      space; ``None`` ignores such rays entirely.
    near, far: optical-depth limits of usable returns (metres).
    unroll: voxel steps per loop iteration in the ray marcher.
  """

  w_occupied: float = 1.0
  w_free: float = 1.0
  w_semantic: float = 1.0
  free_margin: float = 0.0
  no_return_range: float | None = None
  near: float = 0.07
  far: float = 1.5
  unroll: int = 4

  def __post_init__(self):
    for name in ("w_occupied", "w_free", "w_semantic", "free_margin"):
      if not (float(getattr(self, name)) >= 0):
        raise ValueError(f"{name} must be ≥ 0, got {getattr(self, name)!r}")
    if not (0 <= float(self.near) < float(self.far)):
      raise ValueError(f"need 0 ≤ near < far, got near={self.near!r}, far={self.far!r}")


#: A return marks the voxel at ray length + this fraction of a voxel.
_SURFACE_NUDGE = 0.01


class _ObsState(struct.PyTreeNode):
  free_count: jax.Array  # (N,) int32
  done: jax.Array  # (R,) bool


def check_labels(labels, n_classes: int, name: str = "labels") -> None:
  """Raise a ValueError naming ``name`` unless ``labels`` is an integer array of class ids in ``[-1, n_classes)``.

  −1 means "no label" (the renderers' id of a pixel without a return) and gives no semantic evidence; 0 is
  background, ``1..n_classes-1`` are objects (``n_classes`` = `Belief.n_classes`). The dtype check is static
  and always runs; the range check runs only on concrete arrays, so `integrate_observation` and
  `integrate_rays` skip it inside ``jax.jit``: a caller that jits them checks its label images with this
  function outside jit.
  """
  check_integer_dtype(name, labels, "class ids")
  n = int(n_classes)
  check_int_range(name, labels, -1, n, "class ids", f" (-1: no label, 0: background, 1..{n - 1}: objects; the belief "
                  f"has n_classes = {n})")


def integrate_rays(belief: Belief, origins, directions, ray_lengths, labels, grid: GridSpec,
                   params: ObservationParams = ObservationParams(), free_lengths=None) -> Belief:
  """Geometric evidence update from a batch of rays with known return lengths.

  Args:
    belief: prior `Belief` on ``grid``.
    origins, directions: ``(R, 3)``; directions unit.
    ray_lengths: ``(R,)`` ray length (metres) to the return; non-finite or ≤ 0 means "no return".
    labels: ``(R,)`` integer class id of each return in ``[-1, C)`` (`check_labels`; ignored where there is
      no return; −1 = no label, which gives no semantic evidence).
    grid: the belief's `GridSpec`.
    params: `ObservationParams`.
    free_lengths: optional ``(R,)`` ray length up to which a no-return ray is free (else none).

  Returns:
    The updated `Belief`.

  Raises:
    ValueError: on a bad belief (`Belief.validate`), mismatched ray array shapes, or labels of a non-integer
      dtype or (for concrete arrays) outside ``[-1, C)``.
  """
  belief.validate(grid)
  check_shape("origins", origins, (None, 3))
  r = np.shape(origins)[0]
  check_shape("directions", directions, (r, 3))
  check_shape("ray_lengths", ray_lengths, (r,))
  check_shape("labels", labels, (r,))
  if free_lengths is not None:
    check_shape("free_lengths", free_lengths, (r,))
  check_labels(labels, belief.n_classes)
  return _integrate_rays(belief, origins, directions, ray_lengths, labels, grid, params, free_lengths)


def _integrate_rays(belief: Belief, origins, directions, ray_lengths, labels, grid: GridSpec, params: ObservationParams,
                    free_lengths=None) -> Belief:
  """`integrate_rays` without its input checks (callers have made them)."""
  n_vox = grid.num_voxels
  n_cls = belief.n_classes
  length = jnp.asarray(ray_lengths, jnp.float32)
  hit = jnp.isfinite(length) & (length > 0)
  if free_lengths is None:
    free_end = jnp.where(hit, length - params.free_margin, -1.0)
  else:
    free_end = jnp.where(hit, length - params.free_margin, jnp.asarray(free_lengths, jnp.float32))

  # A return marks the voxel just *behind* the surface (ray length + nudge): a surface on a voxel face
  # then occupies the voxel inside the object, and a floor/wall on the grid's boundary marks no voxel.
  nudge = _SURFACE_NUDGE * grid.voxel_size

  def step(state: _ObsState, seg: Segment):
    passes = seg.inside & (seg.t_out <= free_end + 0.5 * nudge)
    tgt = jnp.where(passes, seg.flat, n_vox)
    count = state.free_count.at[tgt].add(1, mode="drop")
    return _ObsState(count, state.done | (seg.t_out > free_end))

  state = _ObsState(jnp.zeros((n_vox,), jnp.int32), free_end <= 0)
  # march a little past free_end so the voxel holding it keeps its true exit length (not counted free)
  state = march(origins, directions, grid, step, state, t_max=jnp.maximum(free_end, 0.0) + 2 * grid.voxel_size,
                alive_fn=lambda s: ~s.done, unroll=params.unroll)

  safe_len = jnp.where(hit, length + nudge, 0.0)
  pts = origins + safe_len[:, None] * directions
  ijk = grid.world_to_index(pts)
  hit_in = hit & grid.in_bounds(ijk)
  flat = jnp.where(hit_in, grid.flat_index(ijk), n_vox)
  hit_count = jnp.zeros((n_vox,), jnp.int32).at[flat].add(1, mode="drop")
  occ = (hit_count > 0).reshape(grid.shape)
  free = (state.free_count > 0).reshape(grid.shape) & ~occ
  occupancy = belief.occupancy + jnp.stack(
      [params.w_occupied * occ.astype(jnp.float32), params.w_free * free.astype(jnp.float32)], axis=-1)

  # semantics: the top-down cell under the return; returns just below or above the grid (the floor)
  # still label their cell, at the clamped height
  labels = jnp.asarray(labels, jnp.int32)
  nx, ny, nz = grid.shape
  in_xy = (ijk[:, 0] >= 0) & (ijk[:, 0] < nx) & (ijk[:, 1] >= 0) & (ijk[:, 1] < ny)
  label_ok = hit & in_xy & (labels >= 0) & (labels < n_cls)
  cell = jnp.where(label_ok, ijk[:, 0] * ny + ijk[:, 1], nx * ny)
  # an object return beats any background return (floor, walls, the ceiling board above the objects);
  # among returns of the same kind the highest in the column wins
  key = (labels > 0) * (nz * n_cls) + jnp.clip(ijk[:, 2], 0, nz - 1) * n_cls + labels
  best = jnp.full((nx * ny,), -1, jnp.int32).at[cell].max(jnp.where(label_ok, key, -1), mode="drop")
  seen = (best >= 0).reshape(grid.shape2d)
  cls = jnp.where(best >= 0, best % n_cls, 0).reshape(grid.shape2d)
  semantic = belief.semantic + params.w_semantic * (jax.nn.one_hot(cls, n_cls) * seen[..., None])
  return Belief(occupancy, semantic)


def integrate_observation(belief: Belief, depth, labels, intrinsics: Intrinsics, pose, grid: GridSpec,
                          params: ObservationParams = ObservationParams(), stride: int = 1) -> Belief:
  """Fuse one depth + class image into the belief (geometric update, not the learned σ_o).

  Args:
    belief: prior `Belief` on ``grid``.
    depth: ``(H, W)`` optical-axis depth in metres; NaN, 0 or inf mean "no return". With
      ``stride > 1`` either the full image (sampled every ``stride`` pixels) or the already-strided
      ``(H // stride, W // stride)`` image.
    labels: integer class image of the same shape: 0 = background/shelf, ``1..C-1`` objects (C =
      ``belief.n_classes``), −1 = no label (the renderers' id where there is no return; no semantic
      evidence). Other ids and float dtypes raise (`check_labels`; the id range only outside jit).
    intrinsics: the camera's `Intrinsics`; pose: camera-to-world ``(4, 4)``.
    grid: the belief's `GridSpec`.
    params: `ObservationParams`.
    stride: use every ``stride``-th pixel.

  Returns:
    The updated `Belief`.

  Raises:
    ValueError: naming the bad argument (``belief``, ``depth``, ``labels``, ``pose``, ``stride``), with the
      shapes as passed.
  """
  belief.validate(grid)
  check_pose("pose", pose)
  rows, cols = intrinsics.ray_grid_shape(stride)
  full = (intrinsics.height, intrinsics.width)
  d_shape, l_shape = tuple(np.shape(depth)), tuple(np.shape(labels))
  if d_shape not in (full, (rows, cols)):
    raise ValueError(f"depth must have shape {full} (or the strided {(rows, cols)}), got {d_shape}")
  if l_shape != d_shape:
    raise ValueError(f"labels must have the shape of depth {d_shape}, got {l_shape}")
  check_labels(labels, belief.n_classes)
  depth = jnp.asarray(depth, jnp.float32)
  labels = jnp.asarray(labels)
  if d_shape == full and (rows, cols) != full:
    depth = depth[stride // 2::stride, stride // 2::stride][:rows, :cols]
    labels = labels[stride // 2::stride, stride // 2::stride][:rows, :cols]
  origins, dirs, factor = camera_rays(intrinsics, pose, stride)
  d = depth.reshape(-1)
  usable = jnp.isfinite(d) & (d >= params.near) & (d <= params.far)
  length = jnp.where(usable, d / factor, jnp.nan)
  free_len = None
  if params.no_return_range is not None:
    no_ret = ~(jnp.isfinite(d) & (d > 0))
    free_len = jnp.where(no_ret, params.no_return_range / factor, -1.0)
  return _integrate_rays(belief, origins, dirs, length, labels.reshape(-1), grid, params, free_len)


def certain_changed_cells(before: Belief, after: Belief, tau_u: float = 0.5, certain_in: str = "after", exclude=None):
  """Mask of top-down cells that are certain and whose estimated class changes (Eq. 5).

  A cell counts when its Dirichlet uncertainty K / Σ η is below ``tau_u`` and ρ_after ≠ ρ_before.
  Eq. 5 evaluates the certainty on the post-action belief (``certain_in="after"``, the default);
  the text around it speaks of the current belief λ_t, so ``"before"`` and ``"both"`` are offered.
  ``exclude`` (optional ``(nx, ny)`` bool) marks cells that never count — the DOIG uses it for the
  manipulated object's own cells (`msmem_jax.info_gain.grasp_own_cells`, `push_own_cells`).

  Returns:
    ``(nx, ny)`` bool.
  """
  if certain_in not in ("after", "before", "both"):
    raise ValueError(f"certain_in must be 'after', 'before' or 'both', got {certain_in!r}")
  changed = estimated_class(after) != estimated_class(before)
  c_after = semantic_uncertainty(after) < tau_u
  c_before = semantic_uncertainty(before) < tau_u
  certain = {"after": c_after, "before": c_before, "both": c_after & c_before}[certain_in]
  mask = certain & changed
  if exclude is not None:
    if np.shape(exclude) != np.shape(mask):
      raise ValueError(f"exclude must have shape {np.shape(mask)}, got {np.shape(exclude)}")
    mask = mask & ~jnp.asarray(exclude, bool)
  return mask


def flood_fill(seed, mask, iterations: int):
  """Cells of ``mask`` 4-connected to ``seed`` (both ``(nx, ny)`` bool), within ``iterations`` steps."""

  def body(_, comp):
    grown = comp
    grown = grown | jnp.pad(comp[1:], ((0, 1), (0, 0))) | jnp.pad(comp[:-1], ((1, 0), (0, 0)))
    grown = grown | jnp.pad(comp[:, 1:], ((0, 0), (0, 1))) | jnp.pad(comp[:, :-1], ((0, 0), (1, 0)))
    return grown & mask

  return jax.lax.fori_loop(0, iterations, body, seed & mask)


def class_region(belief: Belief, seed, iterations: int):
  """``(nx, ny)`` bool: the cells of ``belief``'s class map that belong to the object at ``seed``.

  ``seed`` is an ``(nx, ny)`` bool mask of one cell (or none). The region holds the cells whose estimated
  class ρ is the seed's, connected to the seed (4-connected, grown for at most ``iterations`` steps) through
  cells of that class and through background cells (ρ = 0) next to one of them (8-neighbourhood), i.e.
  across gaps of one or two cells that hold no other object. A class map is sampled by rays, so an object's
  labelled cells have holes — never-observed cells, or cells a ceiling or floor return labelled background —
  that must not split it; cells of another class and longer gaps do. The region is empty when the seed's ρ
  is background (class 0, which includes never-observed cells: a uniform Dirichlet's argmax is class 0).
  Certainty is not required of the region's cells: an uncertain cell labelled with the object's class is
  still the object's. Objects of one class less than three cells apart are one region (the class map has no
  instances).
  """
  rho = estimated_class(belief)
  seed = jnp.asarray(seed, bool)
  c = jnp.max(jnp.where(seed, rho, -1))
  same = (rho == c) & (c > 0)
  near = jax.lax.reduce_window(same, False, jax.lax.bitwise_or, (3, 3), (1, 1), "SAME")
  return flood_fill(seed & same, same | (near & (rho == 0)), iterations) & same
