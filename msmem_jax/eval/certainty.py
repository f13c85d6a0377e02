r"""Which Dirichlet uncertainty counts as "certain" (τ_u of Eq. 5) for a σ_o: ``msmem evaluate certainty``.

The CDC of DOIG (Eq. 5–7) counts the top-down cells that are *certain*, K / Σ_c η_c < τ_u, and whose estimated
class a manipulation changes. MEM sets τ_u = 0.5 for its counting update, whose evidence grows by a fixed amount
per observation: after a few views most seen cells pass it. A learned σ_o (the observation CNABU) predicts a
*calibrated* Dirichlet whose total evidence stays bounded (Σ η ≈ 25 on object cells after 10 views with the
shipped small checkpoint, against K / 0.5 = 30 needed at τ_u = 0.5 with K = 15 classes): at MEM's τ_u almost no
cell is certain, U_diff is empty for every candidate and DOIG falls back to OIG. τ_u is therefore a property of
the σ_o's evidence scale and is measured, not carried over.

**The rule.** `calibrate_tau_u` maps ``scenes`` seeded scenes from views alone, exactly as ``msmem evaluate
mapping`` does (`eval.mapping`: same settled scenes, same view draws, the σ_o code path of the episodes), and
after each of the first ``max(views)`` views listed in ``views`` pools, over every top-down cell of the grid and
every scene, for each threshold τ of a grid: how many cells are certain (u < τ) and how many of those carry the
true class (ρ = ground-truth class, background included). τ_u is the **largest τ of the grid whose certain cells
are right at least ``precision`` of the time** (default 0.9): "certain" then means what the word says, a cell
whose class the map has right with that probability. The report also gives, per τ, the fraction of cells
certain (coverage) and the same two numbers over the object cells alone (ground truth ≠ background).

**Where it is used.** Written as ``certainty.json`` into a σ_o checkpoint's folder (its step folder or its run
folder), it is read by `eval.predictors.with_predictor`, which sets ``DOIGParams.tau_u`` of the episode's planner
to it whenever that checkpoint is the σ_o (``msmem run``, ``msmem evaluate table1``); an explicit ``tau_u``
overrides it. The checkpoint shipped for the small preset carries one, measured on the development scenes
300–309 (the command is in the file). The geometric σ_o keeps MEM's τ_u = 0.5.

Seeds: use development scenes (below 1000 and outside the evaluation seeds of the reports); training data use
seeds ≥ 1000.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import time
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from msmem_jax.belief import estimated_class, semantic_uncertainty
from msmem_jax.eval.mapping import (TRAIN_SEED_START, check_count, evaluation_scene, json_ready, observation_programs,
                                    resolve_preset, view_sequence)
from msmem_jax.eval.predictors import CERTAINTY_FILE, read_tau_u, resolve_predictor
from msmem_jax.planner import agent as A
from msmem_jax.sim.library import default_library

__all__ = ["CERTAINTY_FILE", "DEFAULT_TAUS", "calibrate_tau_u", "certainty_counts", "choose_tau", "read_tau_u",
           "write_certainty"]

#: The thresholds τ the calibration tries: 0.05, 0.10, …, 1.00.
DEFAULT_TAUS = tuple(round(0.05 * k, 2) for k in range(1, 21))


def certainty_counts(uncertainty, estimated, truth, taus: Sequence[float]) -> np.ndarray:
  """``(len(taus), 4)`` int64 counts over the cells of one top-down map, per threshold τ: cells certain
  (u < τ), certain and right (ρ = truth), object cells (truth ≠ 0) certain, object cells certain and right.

  ``uncertainty``, ``estimated`` and ``truth`` are ``(nx, ny)``: K / Σ η, the estimated class and the true class.
  """
  shapes = {np.shape(uncertainty), np.shape(estimated), np.shape(truth)}
  if len(shapes) != 1:
    raise ValueError(f"uncertainty, estimated and truth must have the same shape, got {sorted(shapes)}")
  u = np.asarray(uncertainty, np.float64).reshape(-1)
  right = np.asarray(estimated).reshape(-1) == np.asarray(truth).reshape(-1)
  obj = np.asarray(truth).reshape(-1) > 0
  out = np.zeros((len(taus), 4), np.int64)
  for i, t in enumerate(taus):
    c = u < float(t)
    out[i] = (c.sum(), (c & right).sum(), (c & obj).sum(), (c & obj & right).sum())
  return out


def choose_tau(taus: Sequence[float], counts, precision: float) -> float | None:
  """The largest τ of ``taus`` whose pooled certain cells (``counts[:, 0]``) are right (``counts[:, 1]``) at least
  ``precision`` of the time; None when no τ with a certain cell reaches it."""
  counts = np.asarray(counts)
  best = None
  for t, (n, ok) in zip(taus, counts[:, :2]):
    if n > 0 and ok / n >= precision:
      best = float(t) if best is None else max(best, float(t))
  return best


def _command(predictor, preset, scenes, seed, views, precision, checkpoint) -> str:
  argv = ["msmem", "evaluate", "certainty", "--predictor", predictor, "--preset", preset, "--scenes", str(scenes),
          "--seed", str(seed), "--views", ",".join(str(v) for v in views), "--precision", str(precision)]
  if checkpoint is not None:
    argv += ["--checkpoint", checkpoint]
  return shlex.join(argv)


def calibrate_tau_u(predictor="learned", preset="small", scenes: int = 10, seed: int = 300,
                    views: Sequence[int] = (5, 10, 20), precision: float = 0.9, checkpoint: str | None = None,
                    taus: Sequence[float] = DEFAULT_TAUS, *, progress: bool = False,
                    command: str | None = None) -> dict[str, Any]:
  """Measure τ_u for a σ_o on view-only mapped scenes (module docstring).

  Args:
    predictor: ``"learned"`` (a checkpoint, `eval.predictors.load_learned`), ``"geometric"`` or a
      ``(static predictor, params)`` pair.
    preset: a preset name or a `configs.Preset`.
    scenes: number of scenes, seeds ``seed … seed + scenes − 1``.
    seed: the first scene's seed.
    views: the view counts after which the map is scored (pooled); ``max(views)`` views are fused per scene.
    precision: the fraction of certain cells that must carry the true class, in (0, 1].
    checkpoint: the learned σ_o's checkpoint (None: the one shipped for the preset's grid).
    taus: the thresholds tried, each in (0, 1].
    progress: a tqdm bar over the scenes.
    command: the command line to record (None: the equivalent ``msmem evaluate certainty`` line).

  Returns:
    The report: ``tau_u`` (None when no τ reaches ``precision``), ``precision``, ``curve`` (per τ: ``tau``,
    ``certain``, ``precision``, ``object_certain``, ``object_precision``; fractions), ``per_views`` (the same at
    each view count), ``counts`` (pooled raw counts), the inputs, the checkpoint record, ``command`` and
    ``seconds``.
  """
  t0 = time.perf_counter()
  scenes, seed = check_count("scenes", scenes, 1), check_count("seed", seed, 0)
  views = sorted({check_count("views", int(v), 1) for v in views})
  if not views:
    raise ValueError("views must name at least one view count")
  if not 0.0 < float(precision) <= 1.0:
    raise ValueError(f"precision must be in (0, 1], got {precision!r}")
  taus = [float(t) for t in taus]
  if not taus or any(not 0.0 < t <= 1.0 for t in taus):
    raise ValueError("taus must be thresholds in (0, 1]")
  if seed + scenes > TRAIN_SEED_START:
    raise ValueError(f"scene seeds {seed}..{seed + scenes - 1} reach {TRAIN_SEED_START}+, the training seeds")
  chosen = resolve_preset(preset)
  base = chosen.episode
  name, pred, params, record = resolve_predictor(predictor, checkpoint, base)
  cfg = dataclasses.replace(base, predictor=pred)
  n_classes = default_library().n_classes
  poses = cfg.pools().views.poses
  pool_size = int(poses.shape[0])
  acfg, observe, truth = observation_programs(cfg, n_classes)
  summary = jax.jit(lambda b: (semantic_uncertainty(b), estimated_class(b)))
  per_views = {v: np.zeros((len(taus), 5), np.int64) for v in views}  # + total cells
  bar = None
  if progress:
    from tqdm.auto import tqdm  # pylint: disable=import-outside-toplevel

    bar = tqdm(total=scenes, desc=f"certainty ({name}, {chosen.name})", unit="scene", dynamic_ncols=True)
  for i in range(scenes):
    s = seed + i
    scene = evaluation_scene(s, chosen)
    gt_class = np.asarray(truth(scene).class_map)
    state = A.init_state(acfg, pool_size)
    for k, v in enumerate(view_sequence(s, views[-1], pool_size), start=1):
      state = observe(state, jnp.asarray(v, jnp.int32), scene, params, poses)
      if k in per_views:
        u, rho = summary(state.belief)
        c = certainty_counts(u, rho, gt_class, taus)
        per_views[k][:, :4] += c
        per_views[k][:, 4] += gt_class.size
    if bar is not None:
      bar.update(1)
  if bar is not None:
    bar.close()
  pooled = sum(per_views.values())

  def curve(c):
    rows = []
    for t, (n, ok, no, nok, total) in zip(taus, c):
      rows.append(dict(tau=t, certain=n / total, precision=(ok / n) if n else None,
                       object_certain_cells=int(no), object_precision=(nok / no) if no else None))
    return rows

  tau_u = choose_tau(taus, pooled, float(precision))
  return dict(
      tau_u=tau_u, precision=float(precision), predictor=name, preset=chosen.name, scenes=scenes, seed=seed,
      views=views, taus=taus, checkpoint=record, curve=curve(pooled),
      per_views={str(v): curve(c) for v, c in per_views.items()},
      counts=dict(columns=["certain", "certain_right", "object_certain", "object_certain_right", "cells"],
                  pooled=pooled.tolist()),
      rule=(f"tau_u = the largest tau of taus whose certain cells (K / sum eta < tau, every top-down cell of "
            f"{scenes} scene(s) after each of {views} views, pooled) carry the true class at least {precision} of "
            "the time"),
      command=command if command is not None else _command(name, chosen.name, scenes, seed, views, precision,
                                                           checkpoint),
      backend=jax.default_backend(), seconds=round(time.perf_counter() - t0, 3))


def write_certainty(report: dict, json_path: str, figure: bool = True) -> dict[str, str]:
  """Write the report to ``json_path`` (atomically) and, with ``figure``, ``<stem>.png`` beside it: precision and
  coverage of the certain cells against τ, with the chosen τ_u marked. Returns the paths."""
  folder = os.path.dirname(os.path.abspath(json_path))
  os.makedirs(folder, exist_ok=True)
  paths = dict(json=json_path)
  if figure:
    import matplotlib  # pylint: disable=import-outside-toplevel

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel

    fig, ax = plt.subplots(figsize=(6, 4))
    taus = [r["tau"] for r in report["curve"]]
    ax.plot(taus, [np.nan if r["precision"] is None else r["precision"] for r in report["curve"]], "o-",
            label="precision of certain cells")
    ax.plot(taus, [r["certain"] for r in report["curve"]], "s-", label="fraction of cells certain")
    ax.plot(taus, [np.nan if r["object_precision"] is None else r["object_precision"] for r in report["curve"]],
            "^--", label="precision, object cells")
    ax.axhline(report["precision"], color="grey", lw=0.8, ls=":")
    if report["tau_u"] is not None:
      ax.axvline(report["tau_u"], color="k", lw=1, label=f"tau_u = {report['tau_u']:.2f}")
    ax.set_xlabel("tau (certain: K / sum eta < tau)")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"{report['predictor']} sigma_o, {report['preset']}: {report['scenes']} scenes, views {report['views']}",
                 fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths["figure"] = os.path.join(folder, os.path.splitext(os.path.basename(json_path))[0] + ".png")
    fig.savefig(paths["figure"], dpi=110)
    plt.close(fig)
  body = dict(report, figures={k: os.path.basename(v) for k, v in paths.items() if k != "json"})  # beside the JSON
  tmp = f"{json_path}.tmp-{os.getpid()}"
  with open(tmp, "w") as f:
    json.dump(json_ready(body), f, indent=2, allow_nan=False)
    f.write("\n")
  os.replace(tmp, json_path)
  return paths
