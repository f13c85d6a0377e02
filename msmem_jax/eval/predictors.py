r"""Which σ_o / σ_p / σ_g an evaluation or an episode uses: the named choices ``"learned"`` and ``"geometric"``.

* ``"geometric"`` — the rule-based ray-casting predictor of the configuration (`EpisodeConfig.predictor`, by
  default `eval.episodes.EPISODE_PREDICTOR`); it has no weights (``params`` None).
* ``"learned"`` — the observation CNABU (`models.cnabu.LearnedPredictor`) restored from a checkpoint. Without a
  path, the checkpoint **shipped with the package** for the configuration's grid (`shipped_checkpoint`: a folder
  ``msmem_jax/models/checkpoints/sigma_o_*`` whose ``config.json`` names that grid). Its σ_p / σ_g are the learned
  push and grasp CNABUs (`models.action`) where a checkpoint ships for the grid (``sigma_p_*``, ``sigma_g_*``;
  `shipped_update`) or is given (``push_checkpoint`` / ``grasp_checkpoint``): the predictor is then a
  `models.cnabu.CNABUPredictor` whose params hold the three networks' weights. A skill without a network keeps the
  configuration's geometric rule (``updates=False``: both do).

`resolve_predictor` turns a choice into ``(name, predictor, params, record)``; the record says which checkpoint
was read (path, sha256 of its files and of the weights) so that reports can name it. `default_predictor` is the
choice of ``msmem run`` and Table I when none is given: ``"learned"`` where a checkpoint ships for the grid,
else ``"geometric"``. A learned checkpoint trained for another grid is refused (ValueError naming both grids):
the network's input width depends on the grid's height bins and its weights on the voxel size.

The grasp proposer of UGS is chosen the same way (`resolve_proposer`, `with_proposer`, `default_proposer`):
``"geometric"`` (the antipodal baseline, `grasp.proposer`) or ``"fevmf"`` (`models.fevmf.load_fevmf`; without a
path the checkpoint shipped for the grid, ``msmem_jax/models/checkpoints/fevmf_*``).
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import os

import jax
import numpy as np

from msmem_jax.geometry.grid import GridSpec
from msmem_jax.models import cnabu
from msmem_jax.models.seam import NNXPredictor
from msmem_jax.planner.predictors import GeometricPredictor

__all__ = [
    "CERTAINTY_FILE", "PREDICTORS", "PROPOSERS", "TRAIN_HINT", "CheckpointMissing", "checkpoint_grid",
    "checkpoint_model", "checkpoint_sha256", "default_predictor", "default_proposer", "load_action_update",
    "load_learned", "params_sha256", "read_tau_u", "resolve_predictor", "resolve_proposer", "shipped_checkpoint",
    "shipped_checkpoints", "shipped_proposer", "shipped_proposers", "shipped_update", "shipped_updates",
    "step_folder", "with_predictor", "with_proposer"
]

PREDICTORS = ("geometric", "learned")
TRAIN_HINT = ("train one with `msmem train observation ...` and pass its folder as --checkpoint DIR (Python: "
              "checkpoint=DIR, or predictor=(predictor, params))")


class CheckpointMissing(RuntimeError):
  """No trained σ_o: the checkpoint loader or the checkpoint itself does not exist (the message says which)."""


# ------------------------------------------------------------------------------------------------ hashes
def _sha256_file(path: str) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for chunk in iter(lambda: f.read(1 << 20), b""):
      h.update(chunk)
  return h.hexdigest()


def checkpoint_sha256(path: str) -> str:
  """The sha256 of a checkpoint: of the file itself, or, for a folder, of the lines ``relative path NUL sha256 of
  the file LF`` over all its files in sorted order of their relative paths (POSIX separators)."""
  if os.path.isfile(path):
    return _sha256_file(path)
  if not os.path.isdir(path):
    raise CheckpointMissing(f"no checkpoint at {path}; {TRAIN_HINT}")
  files = []
  for root, _, names in os.walk(path):
    files += [os.path.join(root, n) for n in names]
  h = hashlib.sha256()
  for rel, full in sorted((os.path.relpath(f, path).replace(os.sep, "/"), f) for f in files):
    h.update(f"{rel}\0{_sha256_file(full)}\n".encode())
  return h.hexdigest()


def params_sha256(params) -> str | None:
  """The sha256 of a parameter pytree: every leaf's tree path, shape, dtype and bytes, in tree order (None for an
  empty tree)."""
  leaves = jax.tree_util.tree_flatten_with_path(params)[0]
  if not leaves:
    return None
  h = hashlib.sha256()
  for path, leaf in leaves:
    x = np.asarray(leaf)
    h.update(f"{jax.tree_util.keystr(path)}|{x.shape}|{x.dtype}\n".encode())
    h.update(np.ascontiguousarray(x).tobytes())
  return h.hexdigest()


# ------------------------------------------------------------------------------------------- checkpoints
def step_folder(path: str) -> str:
  """The checkpoint step folder that the loaders read for ``path`` (a step folder, ``checkpoints/`` or a run's
  folder: its newest step, `train.loop.find_checkpoint`); ``path`` itself when it holds none (the loader then says
  what is missing)."""
  from msmem_jax.train.loop import find_checkpoint  # pylint: disable=import-outside-toplevel

  path = os.fspath(path)
  try:
    return find_checkpoint(path)
  except FileNotFoundError:
    return path


def _checkpoint_config(path: str) -> dict | None:
  """The ``config.json`` of the checkpoint a path names (step folder, ``checkpoints/`` or run folder); None when
  there is none or it is not a JSON object."""
  try:
    with open(os.path.join(step_folder(path), "config.json"), encoding="utf-8") as f:
      record = json.load(f)
  except (OSError, ValueError):
    return None
  return record if isinstance(record, dict) else None


def checkpoint_grid(path: str) -> GridSpec | None:
  """The `GridSpec` a σ_o checkpoint (step folder, ``checkpoints/`` or run folder) was trained for; None when its
  ``config.json`` names none or there is no checkpoint."""
  try:
    return GridSpec.from_dict((_checkpoint_config(path) or {})["grid"])
  except (KeyError, TypeError, ValueError):
    return None


def checkpoint_model(path: str) -> str | None:
  """The ``model`` entry of a checkpoint's ``config.json`` (step folder, ``checkpoints/`` or run folder): which
  network it holds (``models.object_push.CHECKPOINT_MODEL``, ``models.action.CHECKPOINT_MODEL``, …); None when there
  is none."""
  return (_checkpoint_config(path) or {}).get("model")


def _shipped(default_checkpoint: str, prefix: str) -> list[str]:
  """The folders ``prefix*`` beside a network's shipped default checkpoint."""
  root = os.path.dirname(default_checkpoint)
  return sorted(p for p in glob.glob(os.path.join(root, f"{prefix}*")) if os.path.isdir(p))


def _trained_for(paths: list[str], grid: GridSpec) -> str | None:
  """The first of ``paths`` whose checkpoint was trained for ``grid`` (None: none)."""
  for path in paths:
    g = checkpoint_grid(path)
    if g is not None and _same_grid(g, grid):
      return path
  return None


def shipped_checkpoints() -> list[str]:
  """The σ_o checkpoints shipped inside the package: ``msmem_jax/models/checkpoints/sigma_o_*`` folders."""
  return _shipped(cnabu.DEFAULT_CHECKPOINT, "sigma_o_")


def _same_grid(a: GridSpec, b: GridSpec) -> bool:
  return (tuple(a.shape) == tuple(b.shape) and np.isclose(a.voxel_size, b.voxel_size)
          and np.allclose(a.origin, b.origin, atol=1e-9))


def shipped_checkpoint(grid: GridSpec) -> str | None:
  """The shipped σ_o checkpoint trained for ``grid`` (None: none ships for it)."""
  return _trained_for(shipped_checkpoints(), grid)


def default_predictor(grid: GridSpec) -> str:
  """``"learned"`` when a σ_o checkpoint ships for ``grid`` (`shipped_checkpoint`), else ``"geometric"``."""
  return "learned" if shipped_checkpoint(grid) is not None else "geometric"


def _loader():
  load = getattr(getattr(cnabu, "LearnedPredictor", None), "load", None)
  return load if callable(load) else getattr(cnabu, "load_learned_predictor", None)


def load_learned(checkpoint: str | None = None, geometric: GeometricPredictor | None = None):
  """``(LearnedPredictor, params, checkpoint record)`` of the checkpoint ``checkpoint``, or of the shipped default
  when it is None.

  The loader is ``models.cnabu.LearnedPredictor.load``, or else ``models.cnabu.load_learned_predictor``. It is
  called as ``load(checkpoint)`` (``load()`` for the default; ``geometric``, when given, as the second argument:
  the σ_p / σ_g) and returns ``(predictor, params)``. The record holds ``path`` (absolute), ``resolved`` (the step
  folder read: the newest checkpoint of a run's folder), ``sha256`` of the resolved folder's files
  (`checkpoint_sha256`), ``params_sha256`` of the loaded weights (`params_sha256`), and ``source``
  (``"checkpoint"`` or ``"default"``).

  Raises:
    CheckpointMissing: ``checkpoint`` does not exist, no checkpoint is found there or ships with the package, or
      there is no loader yet. The one-line message names what is missing and how to train a checkpoint.
    ValueError: the checkpoint is not a σ_o checkpoint, or it is corrupt (the loader's message).
  """
  if checkpoint is not None and not os.path.exists(checkpoint):
    raise CheckpointMissing(f"no checkpoint at {checkpoint}; {TRAIN_HINT}")
  load = _loader()
  if load is None:
    raise CheckpointMissing("no trained sigma_o to load: msmem_jax.models.cnabu has no LearnedPredictor.load or "
                            f"load_learned_predictor yet (and no checkpoint ships with the package); {TRAIN_HINT}")
  extra = () if geometric is None else (geometric,)
  try:
    out = load(checkpoint, *extra) if (checkpoint is not None or extra) else load()
  except FileNotFoundError as e:
    msg = " ".join(str(e).split())
    raise CheckpointMissing(msg if "msmem train" in msg else f"{msg}; {TRAIN_HINT}") from None
  if not (isinstance(out, tuple) and len(out) == 2):
    raise ValueError(f"{getattr(load, '__qualname__', load)} returned {type(out).__name__}, expected a "
                     "(predictor, params) pair")
  pred, params = out
  path = checkpoint if checkpoint is not None else getattr(cnabu, "DEFAULT_CHECKPOINT", None)
  resolved = None if path is None else step_folder(path)
  record = dict(path=None if path is None else os.path.abspath(path),
                resolved=None if resolved is None else os.path.abspath(resolved),
                sha256=checkpoint_sha256(resolved) if resolved is not None and os.path.exists(resolved) else None,
                params_sha256=params_sha256(params), source="checkpoint" if checkpoint is not None else "default")
  return pred, params, record


def _injected_record(params) -> dict | None:
  """The record of weights passed in directly (no checkpoint): their sha256 (None for no weights)."""
  digest = params_sha256(params)
  return None if digest is None else dict(path=None, resolved=None, sha256=None, params_sha256=digest,
                                          source="injected")


def resolve_predictor(predictor, checkpoint, config, *, updates: bool = True, push_checkpoint: str | None = None,
                      grasp_checkpoint: str | None = None):
  """``(name, Predictor, params, checkpoint record or None)`` of a choice on the configuration ``config`` (an
  `EpisodeConfig`: its ``grid`` and its geometric ``predictor``).

  Args:
    predictor: ``"geometric"``, ``"learned"`` or a ``(static predictor, params)`` pair (reported as ``"learned"``
      for an NNX predictor, with ``source`` ``"injected"``).
    checkpoint: the learned σ_o's checkpoint folder; None: the one shipped for ``config.grid``.
    config: the `EpisodeConfig`.
    updates: ``"learned"`` also takes the learned σ_p / σ_g (``push_checkpoint`` / ``grasp_checkpoint``, else the
      ones shipped for the grid, else geometric); False keeps both geometric.
    push_checkpoint, grasp_checkpoint: σ_p / σ_g checkpoint folders (`load_action_update`).

  Raises:
    CheckpointMissing: ``"learned"`` and no checkpoint (none given, none ships for the grid).
    ValueError: an unknown choice; a checkpoint with the geometric predictor; a checkpoint trained for
      another grid.
  """
  if isinstance(predictor, tuple):
    if len(predictor) != 2:
      raise ValueError(f"predictor must be 'geometric', 'learned' or a (predictor, params) pair, got a tuple of "
                       f"{len(predictor)}")
    if checkpoint is not None:
      raise ValueError("pass either predictor=(predictor, params) or checkpoint=, not both")
    pred, params = predictor
    name = ("learned" if isinstance(pred, NNXPredictor) else
            "geometric" if isinstance(pred, GeometricPredictor) else type(pred).__name__)
    record = _injected_record(params)
    return name, pred, params, record
  if predictor == "geometric":
    if checkpoint is not None:
      raise ValueError("checkpoint applies to the learned predictor only (predictor='learned')")
    return "geometric", config.predictor, None, None
  if predictor != "learned":
    raise ValueError(f"predictor must be one of {PREDICTORS} or a (predictor, params) pair, got {predictor!r}")
  geometric = config.predictor if isinstance(config.predictor, GeometricPredictor) else None
  source = "checkpoint"
  if checkpoint is None:
    checkpoint = shipped_checkpoint(config.grid)
    source = "default"
    if checkpoint is None:
      shipped = [os.path.basename(p) for p in shipped_checkpoints()]
      raise CheckpointMissing(f"no sigma_o checkpoint ships for this grid ({_grid_text(config.grid)}; shipped: "
                              f"{', '.join(shipped) or 'none'}): use the geometric predictor, or {TRAIN_HINT}")
  elif not os.path.exists(checkpoint):
    raise CheckpointMissing(f"no checkpoint at {checkpoint}; {TRAIN_HINT}")
  trained = checkpoint_grid(checkpoint)
  if trained is not None and not _same_grid(trained, config.grid):
    raise ValueError(f"the sigma_o checkpoint {checkpoint} was trained for the grid {_grid_text(trained)}, but this "
                     f"configuration's grid is {_grid_text(config.grid)}: use a checkpoint of that grid (its preset)")
  pred, params, record = load_learned(checkpoint, geometric)
  record = dict(record, source=source)
  if not updates:
    if push_checkpoint is not None or grasp_checkpoint is not None:
      raise ValueError("push_checkpoint / grasp_checkpoint need updates=True")
    return "learned", pred, params, record
  modules = {}
  for skill, path in (("push", push_checkpoint), ("grasp", grasp_checkpoint)):
    if path is None and shipped_update(skill, config.grid) is None:
      modules[skill] = None
      continue
    module, rec = _load_action_module(skill, path, config.grid)
    modules[skill] = module
    record[skill] = rec
  if modules["push"] is None and modules["grasp"] is None:
    return "learned", pred, params, record
  full, full_params = cnabu.cnabu_predictor((pred, params), modules["push"], modules["grasp"])
  return "learned", full, full_params, record


def _grid_text(g: GridSpec) -> str:
  return f"shape {tuple(int(n) for n in g.shape)}, voxel {float(g.voxel_size):g} m"


def with_predictor(config, predictor="learned", checkpoint: str | None = None, ig_memory: bool | None = None,
                   tau_u: float | None = None, grasp_geometry: bool | None = None, **updates):
  """``(config with its predictor replaced, params, record)``: `resolve_predictor` applied to an `EpisodeConfig`
  (``record`` None for the geometric one; ``updates``: its σ_p / σ_g keywords).

  ``ig_memory`` sets ``config.decide.ig_memory`` (`planner.mmas.DecideParams`; None: on with a learned σ_o,
  whose evidence does not grow with repeated views, and as the configuration has it with the geometric one).

  ``tau_u`` sets τ_u of Eq. 5 (``config.decide.doig.tau_u``). None: the τ_u calibrated for the learned σ_o's
  checkpoint where it carries one (its ``certainty.json``, `eval.certainty`), else the configuration's (MEM's
  0.5). The record says which (``tau_u``, ``tau_u_source``: the file, ``"given"`` or ``"config"``).

  ``grasp_geometry`` keeps the agent's grasp geometry belief with the configuration's geometric rules
  (`planner.agent`, ``EpisodeConfig.grasp_geometry``: UGS plans grasps on it, DOIG scores them on the learned
  belief). None: on with a learned σ_o; with the geometric one, as the configuration has it where its grasp
  belief lives on a grid of its own (``EpisodeConfig.grasp_grid``, the ``tiny`` preset), else off (it would
  duplicate the belief). The record has ``grasp_geometry``."""
  geometric = config.predictor if isinstance(config.predictor, GeometricPredictor) else config.grasp_geometry
  name, pred, params, record = resolve_predictor(predictor, checkpoint, config, **updates)
  record = None if record is None else dict(record, predictor=name)
  own_grid = config.has_own_grasp_grid
  keep = (name == "learned" or own_grid) if grasp_geometry is None else bool(grasp_geometry)
  if keep and geometric is None:
    raise ValueError("grasp_geometry needs the configuration's geometric predictor (config.predictor or "
                     "config.grasp_geometry)")
  geometry = geometric if keep and (name == "learned" or own_grid) else None
  if own_grid and geometry is None:
    raise ValueError("grasp_geometry=False with a grasp grid of its own (config.grasp_grid): UGS plans on that "
                     "grid; drop config.grasp_grid to plan on the belief")
  memory = (name == "learned" or config.decide.ig_memory) if ig_memory is None else bool(ig_memory)
  doig = config.decide.doig
  source = "config"
  if tau_u is not None:
    doig, source = dataclasses.replace(doig, tau_u=float(tau_u)), "given"
  elif record is not None and record.get("path") is not None:
    found = read_tau_u(record["path"])
    if found is not None:
      doig, source = dataclasses.replace(doig, tau_u=found[0]), found[1]
  decide = dataclasses.replace(config.decide, ig_memory=memory, doig=doig)
  if record is not None:
    record = dict(record, ig_memory=memory, tau_u=doig.tau_u, tau_u_source=source, grasp_geometry=geometry is not None)
  return dataclasses.replace(config, predictor=pred, decide=decide, grasp_geometry=geometry), params, record


#: The file in a σ_o checkpoint's folder that holds its calibrated τ_u (`read_tau_u`; written by ``msmem evaluate
#: certainty``, `eval.certainty`).
CERTAINTY_FILE = "certainty.json"


def read_tau_u(checkpoint: str | None) -> tuple[float, str] | None:
  """``(τ_u, path)`` of the ``certainty.json`` that a σ_o checkpoint carries: in the folder the loader reads (its
  newest step folder), else in ``checkpoint`` itself; None when neither has one or its ``tau_u`` is null.

  Raises:
    ValueError: the file exists but is not a report with a ``tau_u`` in (0, 1].
  """
  if checkpoint is None:
    return None
  for folder in dict.fromkeys((step_folder(checkpoint), os.fspath(checkpoint))):
    path = os.path.join(folder, CERTAINTY_FILE)
    if os.path.isfile(path):
      try:
        with open(path, encoding="utf-8") as f:
          tau = json.load(f)["tau_u"]
      except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is not a certainty report with a tau_u ({e})") from None
      if tau is None:
        return None
      if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not 0.0 < float(tau) <= 1.0:
        raise ValueError(f"{path}: tau_u must be in (0, 1], got {tau!r}")
      return float(tau), os.path.abspath(path)
  return None


# ------------------------------------------------------------------------------------------- σ_p and σ_g
#: The folder prefixes of the shipped push and grasp CNABU checkpoints.
UPDATE_PREFIX = {"push": "sigma_p_", "grasp": "sigma_g_"}
UPDATE_TRAIN_HINT = ("train one with `msmem generate actions --skill {skill}` and `msmem train {skill} ...`, and pass its "
                     "folder as --checkpoint DIR")


def shipped_updates(skill: str) -> list[str]:
  """The σ_p (``skill="push"``) or σ_g (``"grasp"``) checkpoints shipped inside the package:
  ``msmem_jax/models/checkpoints/sigma_p_*`` / ``sigma_g_*`` folders."""
  if skill not in UPDATE_PREFIX:
    raise ValueError(f"skill must be 'push' or 'grasp', got {skill!r}")
  return _shipped(cnabu.DEFAULT_CHECKPOINT, UPDATE_PREFIX[skill])


def shipped_update(skill: str, grid: GridSpec) -> str | None:
  """The shipped σ_p / σ_g checkpoint trained for ``grid`` (None: none ships for it)."""
  return _trained_for(shipped_updates(skill), grid)


def _load_action_module(skill: str, checkpoint: str | None, grid: GridSpec):
  """``(module, record)`` of ``checkpoint`` (None: the one shipped for ``grid``): an `models.action.ActionCNABU`,
  or for a push the object-level `models.object_push.ObjectPushNet` when the checkpoint holds one."""
  from msmem_jax.models import action, object_push  # pylint: disable=import-outside-toplevel

  hint = UPDATE_TRAIN_HINT.format(skill=skill)
  source = "checkpoint"
  if checkpoint is None:
    checkpoint, source = shipped_update(skill, grid), "default"
    if checkpoint is None:
      shipped = [os.path.basename(p) for p in shipped_updates(skill)]
      raise CheckpointMissing(f"no sigma_{skill[0]} checkpoint ships for this grid ({_grid_text(grid)}; shipped: "
                              f"{', '.join(shipped) or 'none'}): use the geometric predictor, or {hint}")
  elif not os.path.exists(checkpoint):
    raise CheckpointMissing(f"no checkpoint at {checkpoint}; {hint}")
  trained = checkpoint_grid(checkpoint)
  if trained is not None and not _same_grid(trained, grid):
    raise ValueError(f"the sigma_{skill[0]} checkpoint {checkpoint} was trained for the grid {_grid_text(trained)}, but "
                     f"this configuration's grid is {_grid_text(grid)}")
  try:
    module = (object_push.load_object_push(checkpoint) if checkpoint_model(checkpoint) == object_push.CHECKPOINT_MODEL
              else action.load_action_cnabu(checkpoint))
  except FileNotFoundError as e:
    raise CheckpointMissing(f"{' '.join(str(e).split())}; {hint}") from None
  if module.config.skill != skill:
    raise ValueError(f"{checkpoint} holds a {module.config.skill} CNABU, not a {skill} one")
  resolved = step_folder(checkpoint)
  from flax import nnx  # pylint: disable=import-outside-toplevel

  record = dict(path=os.path.abspath(checkpoint), resolved=os.path.abspath(resolved),
                sha256=checkpoint_sha256(resolved), params_sha256=params_sha256(nnx.state(module)), source=source)
  return module, record


def load_action_update(skill: str, checkpoint: str | None, grid: GridSpec):
  """``(static predictor, params, record)`` of the learned σ_p / σ_g alone (`models.seam.nnx_predictor` of the
  network: its ``push`` / ``grasp`` methods; ``observe`` is not defined), from ``checkpoint`` (None: the one
  shipped for ``grid``).

  Raises:
    CheckpointMissing: no checkpoint there (None: none ships for the grid).
    ValueError: a checkpoint of another skill or grid, or a corrupt one.
  """
  from msmem_jax.models.seam import nnx_predictor  # pylint: disable=import-outside-toplevel

  module, record = _load_action_module(skill, checkpoint, grid)
  pred, params = nnx_predictor(module)
  return pred, params, dict(record, predictor="learned", skill=skill)


# --------------------------------------------------------------------------------------------- grasp proposers
#: The named grasp proposers of UGS.
PROPOSERS = ("geometric", "fevmf")
PROPOSER_TRAIN_HINT = ("train one with `msmem generate grasps --preset small` and `msmem train fevmf ...`, and pass "
                       "its folder as --proposer-checkpoint DIR (Python: checkpoint=DIR)")


def shipped_proposers() -> list[str]:
  """The FE-vMF checkpoints shipped inside the package: ``msmem_jax/models/checkpoints/fevmf_*`` folders."""
  from msmem_jax.models import fevmf  # pylint: disable=import-outside-toplevel

  return _shipped(fevmf.DEFAULT_CHECKPOINT, "fevmf_")


def shipped_proposer(grid: GridSpec) -> str | None:
  """The shipped FE-vMF checkpoint trained on ``grid``'s surface points (None: none ships for it)."""
  return _trained_for(shipped_proposers(), grid)


def default_proposer(grid: GridSpec) -> str:
  """``"fevmf"`` when an FE-vMF checkpoint ships for ``grid`` (`shipped_proposer`), else ``"geometric"``."""
  return "fevmf" if shipped_proposer(grid) is not None else "geometric"


def resolve_proposer(proposer, checkpoint, config):
  """``(name, static proposer or None, params, checkpoint record or None)`` of a proposer choice for the
  `EpisodeConfig` ``config``.

  Args:
    proposer: ``"geometric"`` (the configuration's antipodal proposer: None), ``"fevmf"``
      (`models.fevmf.load_fevmf` of ``checkpoint``; None: the one shipped for the grid UGS plans grasps on,
      ``config.grasp_planning_grid``), or a ``(static
      proposer, params)`` pair (``source`` ``"injected"``).
    checkpoint: the FE-vMF checkpoint folder (a step folder, ``checkpoints/`` or a training run's folder).
    config: the `EpisodeConfig`: its grid and its UGS hypothesis count (``ugs.proposer.capacity``, which the
      FE-vMF proposer keeps).

  Raises:
    CheckpointMissing: ``"fevmf"`` and no checkpoint (none given, none ships for the grid).
    ValueError: an unknown choice; a checkpoint with the geometric proposer; a checkpoint of another grid; a
      corrupt checkpoint.
  """
  if isinstance(proposer, tuple):
    if len(proposer) != 2:
      raise ValueError(f"proposer must be 'geometric', 'fevmf' or a (proposer, params) pair, got a tuple of "
                       f"{len(proposer)}")
    if checkpoint is not None:
      raise ValueError("pass either proposer=(proposer, params) or checkpoint=, not both")
    static, params = proposer
    record = _injected_record(params)
    return ("geometric" if static is None else "fevmf"), static, params, record
  if proposer == "geometric":
    if checkpoint is not None:
      raise ValueError("a proposer checkpoint applies to the FE-vMF proposer only (proposer='fevmf')")
    return "geometric", None, None, None
  if proposer != "fevmf":
    raise ValueError(f"proposer must be one of {PROPOSERS} or a (proposer, params) pair, got {proposer!r}")
  from msmem_jax.models import fevmf  # pylint: disable=import-outside-toplevel

  grid = config.grasp_planning_grid  # UGS runs the proposer on the grasp belief's grid
  source = "checkpoint"
  if checkpoint is None:
    checkpoint = shipped_proposer(grid)
    source = "default"
    if checkpoint is None:
      shipped = [os.path.basename(p) for p in shipped_proposers()]
      raise CheckpointMissing(f"no FE-vMF checkpoint ships for this grid ({_grid_text(grid)}; shipped: "
                              f"{', '.join(shipped) or 'none'}): use the geometric proposer, or {PROPOSER_TRAIN_HINT}")
  elif not os.path.exists(checkpoint):
    raise CheckpointMissing(f"no checkpoint at {checkpoint}; {PROPOSER_TRAIN_HINT}")
  trained = checkpoint_grid(checkpoint)
  if trained is not None and not _same_grid(trained, grid):
    raise ValueError(f"the FE-vMF checkpoint {checkpoint} was trained on the grid {_grid_text(trained)}, but this "
                     f"configuration plans grasps on the grid {_grid_text(grid)}: train one on grasp data of its preset")
  cap = int(config.ugs.proposer.capacity)
  try:
    static, params = fevmf.load_fevmf(checkpoint, fevmf.FEVMFProposerConfig(capacity=cap))
  except FileNotFoundError as e:
    raise CheckpointMissing(f"{' '.join(str(e).split())}; {PROPOSER_TRAIN_HINT}") from None
  static = dataclasses.replace(static, grid=grid)  # the same grid, up to rounding (checked above)
  resolved = step_folder(checkpoint)
  record = dict(path=os.path.abspath(checkpoint), resolved=os.path.abspath(resolved),
                sha256=checkpoint_sha256(resolved) if os.path.exists(resolved) else None,
                params_sha256=params_sha256(params), source=source)
  return "fevmf", static, params, record


def with_proposer(config, proposer="fevmf", checkpoint: str | None = None):
  """``(config with its UGS proposer replaced, params, record)``: `resolve_proposer` applied to an `EpisodeConfig`
  (``record`` None for the geometric one)."""
  name, static, params, record = resolve_proposer(proposer, checkpoint, config)
  record = None if record is None else dict(record, proposer=name)
  return dataclasses.replace(config, proposer=static), params, record
