"""Evaluation metrics of MS-MEM / MEM (mem_reference.md §7.1, §8 items 14–15): object displacement, drops,
occupancy and semantic IoU, expected calibration error.

All functions are pure jnp (jittable, vmappable over episodes); masks select the evaluated cells (e.g.
the shelf-interior ROI). IoUs also return their intersection / union counts, so they can be accumulated
over cells and episodes the way MEM's ``Cumulative_mIoU`` does (sum the counts, then `iou_from_counts`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from msmem_jax.sim.render import check_scene
from msmem_jax.sim.types import Scene, ShelfSpec

__all__ = [
    "DropConfig", "OccupancyIoU", "SemanticIoU", "beta_confidence", "beta_ece", "calibration_bins",
    "dirichlet_confidence", "dirichlet_ece", "dropped_objects", "expected_calibration_error", "iou_from_counts",
    "object_displacement", "occupancy_iou", "planar_displacements", "semantic_iou",
]


# ------------------------------------------------------------------------------- displacement
def _check_pair(start, now):
  check_scene(start, "start")
  check_scene(now, "now")
  if start.class_id.shape != now.class_id.shape:
    raise ValueError(f"start and now must have the same capacity, got {start.class_id.shape} and "
                     f"{now.class_id.shape}")


def planar_displacements(start: Scene, now: Scene):
  """Per-object planar (x, y) displacement ``‖xy_now − xy_start‖₂`` in metres, ``(N,)`` (0 for slots not
  valid in both scenes)."""
  _check_pair(start, now)
  diff = jnp.asarray(now.pos)[..., :2] - jnp.asarray(start.pos)[..., :2]
  sq = jnp.sum(diff * diff, axis=-1)
  dist = jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)  # exact 0 and a finite gradient there
  return jnp.where(jnp.asarray(start.valid) & jnp.asarray(now.valid), dist, 0.0)


def object_displacement(start: Scene, now: Scene, mask=None):
  """MEM's "position difference": the **sum** (not mean) over objects of the planar displacement since
  ``start`` (the episode start), in metres. Objects count when valid in both scenes (and in ``mask``,
  an optional ``(N,)`` bool). An untouched scene gives exactly 0."""
  d = planar_displacements(start, now)
  if mask is not None:
    d = jnp.where(jnp.asarray(mask, bool), d, 0.0)
  return jnp.sum(d)


@dataclasses.dataclass(frozen=True)
class DropConfig:
  """When an object counts as dropped (left the shelf); distances in metres, applied to object centres.

  Attributes:
    below_floor: centre lower than the compartment floor by more than this.
    above_top: centre higher than the compartment top (``interior_upper[2]``) by more than this.
    outside_xy: centre outside the interior's x range or y range (front/back) by more than this.
    rest_tolerance: with a ``start`` scene, also a vertical move of the centre by more than this from its
      start height (``None``: off; a toppled box moves its centre by its half-size difference, so keep
      this above that).

  MEM's rule (mem_reference.md §1.1) — base z < floor − 0.115 m or > floor + 0.385 m — is
  ``DropConfig(below_floor=0.115, above_top=0.13, outside_xy=float("inf"))`` (MEM tests z only).
  """

  below_floor: float = 0.02
  above_top: float = 0.0
  outside_xy: float = 0.0
  rest_tolerance: float | None = None

  def __post_init__(self):
    for name in ("below_floor", "above_top", "outside_xy"):
      v = getattr(self, name)
      if not float(v) >= 0:
        raise ValueError(f"{name} must be a non-negative number of metres, got {v!r}")
    if self.rest_tolerance is not None and not float(self.rest_tolerance) > 0:
      raise ValueError(f"rest_tolerance must be positive or None, got {self.rest_tolerance!r}")


def dropped_objects(scene: Scene, shelf: ShelfSpec | None = None, start: Scene | None = None,
                    config: DropConfig = DropConfig()):
  """Which valid objects have left the shelf, ``(N,)`` bool (see `DropConfig` for the tests)."""
  check_scene(scene)
  shelf = ShelfSpec() if shelf is None else shelf
  if not isinstance(shelf, ShelfSpec):
    raise ValueError(f"shelf must be a ShelfSpec or None, got {type(shelf).__name__}")
  lo = jnp.asarray(shelf.interior_lower, jnp.float32)
  hi = jnp.asarray(shelf.interior_upper, jnp.float32)
  p = jnp.asarray(scene.pos, jnp.float32)
  out = (p[..., 2] < lo[2] - config.below_floor) | (p[..., 2] > hi[2] + config.above_top)
  m = config.outside_xy
  out |= jnp.any((p[..., :2] < lo[:2] - m) | (p[..., :2] > hi[:2] + m), axis=-1)
  if start is not None and config.rest_tolerance is not None:
    _check_pair(start, scene)
    out |= jnp.abs(p[..., 2] - jnp.asarray(start.pos, jnp.float32)[..., 2]) > config.rest_tolerance
  return jnp.asarray(scene.valid, bool) & out


# ----------------------------------------------------------------------------------------- IoU
def iou_from_counts(intersection, union):
  """Per-class IoU (NaN where the union is 0) and their mean over the classes with a non-empty union."""
  inter = jnp.asarray(intersection, jnp.float32)
  uni = jnp.asarray(union, jnp.float32)
  present = uni > 0
  iou = jnp.where(present, inter / jnp.where(present, uni, 1.0), jnp.nan)
  n = jnp.sum(present)
  mean = jnp.where(n > 0, jnp.sum(jnp.where(present, iou, 0.0)) / jnp.maximum(n, 1), jnp.nan)
  return iou, mean


class OccupancyIoU(NamedTuple):
  """Occupancy IoU of a prediction against the ground truth.

  Attributes:
    miou: 2-class mean IoU = (IoU(free) + IoU(occupied)) / 2 over the classes present (MEM's
      ``Cumulative_mIoU`` with 2 classes — most plausibly what MS-MEM's Table I reports as "Occupancy IoU").
    occupied: IoU of the occupied class alone (NaN if neither map has an occupied cell).
    free: IoU of the free class alone.
    intersection, union: ``(2,)`` cell counts ``[free, occupied]`` (sum over episodes to accumulate).
  """

  miou: jax.Array
  occupied: jax.Array
  free: jax.Array
  intersection: jax.Array
  union: jax.Array


def _mask(mask, shape):
  if mask is None:
    return jnp.ones(shape, bool)
  m = jnp.asarray(mask, bool)
  try:
    return jnp.broadcast_to(m, shape)
  except ValueError:
    raise ValueError(f"mask of shape {m.shape} does not broadcast to the map shape {shape}") from None


def occupancy_iou(pred, gt, mask=None, threshold: float = 0.5) -> OccupancyIoU:
  """Occupancy IoU: BOTH the 2-class mIoU (mean of free-IoU and occupied-IoU) and the occupied-only IoU.

  The two can differ by more than 10 points on shelf maps (free space dominates); MEM's Table I is most
  plausibly the 2-class mIoU (mem_reference.md §8.14) — say which one you report.

  Args:
    pred: predicted occupancy — bool, or probabilities (occupied ⇔ ``p > threshold``).
    gt: ground-truth occupancy, bool (or 0/1) of the same shape.
    mask: optional bool mask (broadcastable) of the evaluated cells (e.g. the ROI).
    threshold: probability threshold for float predictions.

  Returns:
    `OccupancyIoU`.
  """
  pred = jnp.asarray(pred)
  gt = jnp.asarray(gt)
  if pred.shape != gt.shape:
    raise ValueError(f"pred and gt must have the same shape, got {pred.shape} and {gt.shape}")
  p = pred if pred.dtype == jnp.bool_ else pred > threshold
  g = gt.astype(bool)
  m = _mask(mask, g.shape)
  inter = jnp.stack([jnp.sum(~p & ~g & m), jnp.sum(p & g & m)])
  union = jnp.stack([jnp.sum((~p | ~g) & m), jnp.sum((p | g) & m)])
  iou, miou = iou_from_counts(inter, union)
  return OccupancyIoU(miou, iou[1], iou[0], inter, union)


class SemanticIoU(NamedTuple):
  """Semantic IoU of a class map against the ground truth.

  Attributes:
    miou: mean IoU over the classes present in pred ∪ gt (background class 0 included, as in MEM).
    per_class: ``(n_classes,)`` IoU, NaN for classes in neither map.
    intersection, union: ``(n_classes,)`` cell counts (sum over episodes to accumulate).
  """

  miou: jax.Array
  per_class: jax.Array
  intersection: jax.Array
  union: jax.Array


def semantic_iou(pred_class_map, gt_class_map, n_classes: int, mask=None) -> SemanticIoU:
  """Semantic (class-map) IoU per class and its mean over the classes present in pred ∪ gt.

  Args:
    pred_class_map: int class ids (any shape); ids outside ``[0, n_classes)`` (e.g. −1 "unobserved")
      belong to no class, so such a cell only counts against the gt class.
    gt_class_map: int class ids of the same shape, in ``[0, n_classes)``.
    n_classes: K + 1 (background 0 included).
    mask: optional bool mask of the evaluated cells.
  """
  if isinstance(n_classes, bool) or not float(n_classes).is_integer() or int(n_classes) < 1:
    raise ValueError(f"n_classes must be a positive integer, got {n_classes!r}")
  n = int(n_classes)
  pred = jnp.asarray(pred_class_map)
  gt = jnp.asarray(gt_class_map)
  if pred.shape != gt.shape:
    raise ValueError(f"pred_class_map and gt_class_map must have the same shape, got {pred.shape} and {gt.shape}")
  m = _mask(mask, gt.shape).reshape(-1)
  pred, gt = pred.reshape(-1).astype(jnp.int32), gt.reshape(-1).astype(jnp.int32)
  ok_p = m & (pred >= 0) & (pred < n)
  ok_g = m & (gt >= 0) & (gt < n)
  count = lambda ids, ok: jax.ops.segment_sum(ok.astype(jnp.int32), jnp.where(ok, ids, n), n + 1)[:n]  # noqa: E731
  inter = count(gt, ok_g & ok_p & (pred == gt))
  union = count(pred, ok_p) + count(gt, ok_g) - inter
  iou, miou = iou_from_counts(inter, union)
  return SemanticIoU(miou, iou, inter, union)


# ---------------------------------------------------------------------------------- calibration
def calibration_bins(confidences, correct, n_bins: int = 10, mask=None):
  """Reliability-diagram statistics over ``n_bins`` equal-width confidence bins.

  Bin ``b`` holds confidences in ``(b/n, (b+1)/n]`` (bin 0 also takes 0); values are clipped to [0, 1].

  Returns:
    ``(count, mean_confidence, accuracy)``, each ``(n_bins,)`` (means are 0 in empty bins).
  """
  if isinstance(n_bins, bool) or not float(n_bins).is_integer() or int(n_bins) < 1:
    raise ValueError(f"n_bins must be a positive integer, got {n_bins!r}")
  conf = jnp.clip(jnp.asarray(confidences, jnp.float32), 0.0, 1.0)
  corr = jnp.asarray(correct)
  if corr.shape != conf.shape:
    raise ValueError(f"correct must have the shape of confidences {conf.shape}, got {corr.shape}")
  m = _mask(mask, conf.shape).reshape(-1)
  conf, corr = conf.reshape(-1), corr.reshape(-1).astype(jnp.float32)
  edges = jnp.linspace(0.0, 1.0, int(n_bins) + 1, dtype=jnp.float32)
  b = jnp.sum(conf[:, None] > edges[None, 1:-1], axis=1)  # compare with the edges themselves: no rounding
  w = m.astype(jnp.float32)
  nb = int(n_bins)
  count = jax.ops.segment_sum(w, b, nb)
  s_conf = jax.ops.segment_sum(w * conf, b, nb)
  s_acc = jax.ops.segment_sum(w * corr, b, nb)
  safe = jnp.maximum(count, 1.0)
  return count, jnp.where(count > 0, s_conf / safe, 0.0), jnp.where(count > 0, s_acc / safe, 0.0)


def expected_calibration_error(confidences, correct, n_bins: int = 10, mask=None):
  """ECE = Σ_b (n_b / N) · |accuracy_b − mean confidence_b| over ``n_bins`` equal-width bins (MEM: 10).

  Args:
    confidences: predicted confidence of each sample (e.g. the max-class probability), in [0, 1].
    correct: bool (or 0/1) — whether the prediction was right; same shape.
    n_bins: number of equal-width bins on [0, 1].
    mask: optional bool mask of the samples to use.

  Returns:
    Scalar ECE in [0, 1] (NaN when no sample is selected).
  """
  count, conf, acc = calibration_bins(confidences, correct, n_bins, mask)
  total = jnp.sum(count)
  return jnp.where(total > 0, jnp.sum(count * jnp.abs(acc - conf)) / jnp.maximum(total, 1.0), jnp.nan)


def beta_confidence(alpha, beta):
  """Occupancy prediction from Beta evidence: ``(occupied ⇔ p > ½, confidence max(p, 1 − p))`` with
  ``p = α / (α + β)`` the expected occupancy probability."""
  a = jnp.asarray(alpha, jnp.float32)
  b = jnp.asarray(beta, jnp.float32)
  p = a / (a + b)
  return p > 0.5, jnp.maximum(p, 1.0 - p)


def dirichlet_confidence(alpha):
  """Class prediction from Dirichlet evidence ``(..., K)``: ``(argmax of the mean, its probability)``."""
  a = jnp.asarray(alpha, jnp.float32)
  p = a / jnp.sum(a, axis=-1, keepdims=True)
  return jnp.argmax(p, axis=-1).astype(jnp.int32), jnp.max(p, axis=-1)


def beta_ece(alpha, beta, gt_occupancy, mask=None, n_bins: int = 10, gt_occupied_only: bool = False):
  """ECE of a Beta occupancy belief against the ground truth.

  ``gt_occupied_only=True`` evaluates only cells whose GT is occupied — MEM's occupancy "mECE"
  (mem_reference.md §7.1).
  """
  pred, conf = beta_confidence(alpha, beta)
  g = jnp.asarray(gt_occupancy).astype(bool)
  m = _mask(mask, g.shape)
  if gt_occupied_only:
    m = m & g
  return expected_calibration_error(conf, pred == g, n_bins, m)


def dirichlet_ece(alpha, gt_class, mask=None, n_bins: int = 10, per_class: bool = False):
  """ECE of a Dirichlet class belief ``(..., K)`` against ground-truth classes ``(...)``.

  With ``per_class=True``: the mean over the object classes ≥ 1 present in the (masked) ground truth of
  the ECE restricted to that class's cells (MEM's ``mECE_Calibration_calc_3D`` averages per GT class over
  classes ≠ 0; it scores absent classes as 1.0, which this leaves out). NaN if none is present.
  """
  pred, conf = dirichlet_confidence(alpha)
  g = jnp.asarray(gt_class).astype(jnp.int32)
  if g.shape != pred.shape:
    raise ValueError(f"gt_class must have shape {pred.shape} (alpha without its class axis), got {g.shape}")
  m = _mask(mask, g.shape)
  if not per_class:
    return expected_calibration_error(conf, pred == g, n_bins, m)
  k = jnp.asarray(alpha).shape[-1]
  eces = jnp.stack([expected_calibration_error(conf, pred == g, n_bins, m & (g == c)) for c in range(1, k)])
  present = jnp.isfinite(eces)
  n = jnp.sum(present)
  return jnp.where(n > 0, jnp.sum(jnp.where(present, eces, 0.0)) / jnp.maximum(n, 1), jnp.nan)
