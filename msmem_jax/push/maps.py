"""Top-down map operations of the push samplers, in static shapes (jit/vmap-able).

* `shelf_roi` — the rectangle of top-down cells inside the shelf interior (host, from `GridSpec` and
  `ShelfSpec`), the 2-D region both push samplers work in (MEM crops its maps the same way).
* `uncertainty_field` — semantic Dirichlet uncertainty K/S per cell, zeroed below a floor (2506.02286).
* `instance_labels` — connected components of an object mask by iterative label propagation with pointer
  jumping (`lax.while_loop` to convergence), optionally split by estimated class. MEM segments the binary
  object mask with a distance-transform watershed instead; class-aware 4-connected components split touching
  objects of different classes and need no marker heuristics, but merge touching objects of one class.
* `multi_source_costs` — multi-source shortest paths on the 4-connected grid where entering a cell costs
  its value, by min-plus (Bellman–Ford/Jacobi) relaxation to convergence: exact, like MEM's Dijkstra.
* `points_of_interest` — greedy non-maximum suppression: the ≤ n cells of largest value at least a
  spacing apart.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax import evidential
from msmem_jax.belief import Belief, expected_occupancy
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.robot.workspace import ShelfSpec

_BIG = jnp.inf


def shelf_roi(grid: GridSpec, shelf: ShelfSpec) -> tuple[int, int, int, int]:
  """``(i0, i1, j0, j1)``: the top-down cells ``[i0, i1) × [j0, j1)`` whose centres lie in the shelf interior.

  Row ``j0`` is the shelf's front row (y = ``shelf.interior_lower[1]``, towards the robot).

  Raises:
    ValueError: the grid has no cell centre inside the shelf interior.
  """
  out = []
  for a in (0, 1):
    c = grid.origin[a] + (np.arange(grid.shape[a]) + 0.5) * grid.voxel_size
    idx = np.nonzero((c >= shelf.interior_lower[a] - 1e-9) & (c <= shelf.interior_upper[a] + 1e-9))[0]
    if len(idx) == 0:
      raise ValueError(f"grid {grid} has no cell centre inside the shelf interior {shelf} along axis {'xy'[a]}")
    out += [int(idx[0]), int(idx[-1]) + 1]
  return out[0], out[1], out[2], out[3]


def roi_mask(grid: GridSpec, shelf: ShelfSpec) -> np.ndarray:
  """``(nx, ny)`` bool mask of `shelf_roi`."""
  i0, i1, j0, j1 = shelf_roi(grid, shelf)
  m = np.zeros(grid.shape2d, bool)
  m[i0:i1, j0:j1] = True
  return m


def uncertainty_field(belief: Belief, floor: float):
  """Semantic Dirichlet uncertainty K/S per cell ``(nx, ny)``, set to 0 where it is below ``floor``."""
  u = evidential.dirichlet_uncertainty(belief.semantic)
  return jnp.where(u < floor, 0.0, u)


def semantic_confidence(belief: Belief):
  """``(nx, ny)`` confidence of the estimated class: max_c E[Φ^S_c] (the Dirichlet mean's mode value)."""
  return jnp.max(evidential.dirichlet_mean(belief.semantic), axis=-1)


def occupancy_2d(belief: Belief):
  """``(nx, ny)`` top-down occupancy: max over the column of E[Φ^O] (a column is blocked if any voxel is)."""
  return jnp.max(expected_occupancy(belief), axis=-1)


def _shift(x, di: int, dj: int, fill):
  """``y[i, j] = x[i + di, j + dj]`` (``fill`` outside)."""
  nx, ny = x.shape
  pad = jnp.pad(x, ((1, 1), (1, 1)), constant_values=fill)
  return jax.lax.dynamic_slice(pad, (1 + di, 1 + dj), (nx, ny))


_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1))


def instance_labels(mask, class_map=None, max_iterations: int | None = None):
  """4-connected components of ``mask`` as compact ids.

  Args:
    mask: ``(nx, ny)`` bool object cells.
    class_map: optional ``(nx, ny)`` int: neighbours join only if their classes agree (None: the binary mask).
    max_iterations: cap on propagation rounds (None: ``nx · ny``, i.e. until convergence).

  Returns:
    ``(labels, count)``: ``(nx, ny)`` int32 ids 1..count (0 outside ``mask``), numbered in the order of
    each component's highest flat (row-major) cell index; ``count`` the number of components.
  """
  mask = jnp.asarray(mask, bool)
  nx, ny = mask.shape
  n = nx * ny
  flat = jnp.arange(n, dtype=jnp.int32).reshape(nx, ny)
  cls = jnp.zeros((nx, ny), jnp.int32) if class_map is None else jnp.asarray(class_map, jnp.int32)
  join = []
  for di, dj in _NEIGHBOURS:
    ok = mask & _shift(mask, di, dj, False)
    if class_map is not None:
      ok = ok & (_shift(cls, di, dj, -1) == cls)
    join.append(ok)
  init = jnp.where(mask, flat + 1, 0)
  limit = n if max_iterations is None else int(max_iterations)

  def body(state):
    lab, _, it = state
    new = lab
    for (di, dj), ok in zip(_NEIGHBOURS, join):
      new = jnp.maximum(new, jnp.where(ok, _shift(lab, di, dj, 0), 0))
    # pointer jumping: a label is the (flat index + 1) of a cell of the same component
    jumped = jnp.where(mask, jnp.take(new.reshape(-1), jnp.maximum(new - 1, 0).reshape(-1)).reshape(nx, ny), 0)
    new = jnp.maximum(new, jumped)
    return new, jnp.any(new != lab), it + 1

  lab, _, _ = jax.lax.while_loop(lambda s: s[1] & (s[2] < limit), body, (init, jnp.array(True), jnp.array(0)))
  root = mask & (lab == flat + 1)
  ids = jnp.cumsum(root.reshape(-1).astype(jnp.int32))
  labels = jnp.where(mask, jnp.take(ids, jnp.maximum(lab - 1, 0).reshape(-1)).reshape(nx, ny), 0)
  return labels.astype(jnp.int32), ids[-1]


def multi_source_costs(cost, sources, passable=None, max_iterations: int | None = None):
  """Multi-source shortest-path costs on the 4-connected grid; entering a cell costs ``cost`` there.

  Args:
    cost: ``(nx, ny)`` non-negative entry costs.
    sources: ``(nx, ny)`` bool start cells (distance 0).
    passable: optional ``(nx, ny)`` bool cells a path may use (None: all).
    max_iterations: cap on relaxation rounds (None: ``nx · ny``, enough for convergence).

  Returns:
    ``(nx, ny)`` float32 distances (``inf`` where unreachable or not passable).
  """
  cost = jnp.asarray(cost, jnp.float32)
  nx, ny = cost.shape
  passable = jnp.ones((nx, ny), bool) if passable is None else jnp.asarray(passable, bool)
  sources = jnp.asarray(sources, bool) & passable
  d0 = jnp.where(sources, 0.0, _BIG)
  limit = nx * ny if max_iterations is None else int(max_iterations)

  def body(state):
    d, _, it = state
    nb = d
    for di, dj in _NEIGHBOURS:
      nb = jnp.minimum(nb, _shift(d, di, dj, _BIG))
    new = jnp.where(passable & ~sources, jnp.minimum(d, nb + cost), d)
    return new, jnp.any(new < d), it + 1

  d, _, _ = jax.lax.while_loop(lambda s: s[1] & (s[2] < limit), body, (d0, jnp.array(True), jnp.array(0)))
  return d


def points_of_interest(value, eligible, n: int, min_spacing: float):
  """Greedy selection of ≤ ``n`` cells of largest ``value`` at least ``min_spacing`` cells apart.

  Args:
    value: ``(nx, ny)`` scores (larger first).
    eligible: ``(nx, ny)`` bool candidate cells.
    n: static number of picks.
    min_spacing: minimum Euclidean distance (cells) between picks.

  Returns:
    ``(cells (n, 2) int32, valid (n,) bool, picked_value (n,))`` in pick order; invalid slots hold (0, 0).
  """
  value = jnp.asarray(value, jnp.float32)
  nx, ny = value.shape
  ii, jj = jnp.meshgrid(jnp.arange(nx), jnp.arange(ny), indexing="ij")
  left = jnp.asarray(eligible, bool)
  cells, valid, vals = [], [], []
  for _ in range(int(n)):
    score = jnp.where(left, value, -jnp.inf).reshape(-1)
    k = jnp.argmax(score)
    ok = jnp.isfinite(score[k])
    ci, cj = k // ny, k % ny
    cells.append(jnp.where(ok, jnp.stack([ci, cj]), 0).astype(jnp.int32))
    valid.append(ok)
    vals.append(jnp.where(ok, score[k], 0.0))
    d2 = (ii - ci) ** 2 + (jj - cj) ** 2
    left = left & ~(ok & (d2 < min_spacing * min_spacing))
  return jnp.stack(cells), jnp.stack(valid), jnp.stack(vals)


def erode(mask, iterations: int = 1):
  """Binary erosion with a 3 × 3 square (cells outside the map count as empty), ``iterations`` times."""
  m = jnp.asarray(mask, bool)
  for _ in range(int(iterations)):
    out = m
    for di in (-1, 0, 1):
      for dj in (-1, 0, 1):
        if di or dj:
          out = out & _shift(m, di, dj, False)
    m = out
  return m
