"""msmem_jax — multi-skill manipulation-enhanced mapping (MS-MEM) in JAX.

The functional core (pure, jit/vmap-able): evidential math (`evidential`), grids/cameras/ray traversal
(`geometry`), the evidential belief and its geometric observation update (`belief`), occlusion-aware
information gain, VPP, OIG and DOIG (`info_gain`), and the agent's files: saved beliefs and folders of recorded
RGB-D frames (`io`). The MuJoCo/MJX simulator lives in `msmem_jax.sim`
(imported on demand: it loads MuJoCo).

The names below are loaded on first use (PEP 562 module `__getattr__`): ``import msmem_jax`` alone imports
neither JAX nor the submodules, so the ``msmem`` command line answers ``--help`` without loading JAX;
``msmem_jax.GridSpec``, ``msmem_jax.info_gain`` and ``from msmem_jax import GridSpec`` work as usual.

Logging: every module logs its diagnostics to ``logging.getLogger(__name__)``, below the package's ``msmem_jax``
logger, which has only a `logging.NullHandler` (the standard library's convention for libraries): nothing is
shown until the application configures logging, e.g. ``logging.basicConfig(level=logging.INFO)`` or the
command line's ``msmem --log-level info``.
"""

import importlib
import logging
from typing import TYPE_CHECKING

logging.getLogger(__name__).addHandler(logging.NullHandler())

_SUBMODULES = ("belief", "evidential", "geometry", "info_gain", "io")
_EXPORTS = dict(
  belief=("Belief", "ObservationParams", "certain_changed_cells", "check_labels", "estimated_class",
          "expected_occupancy", "expected_semantics", "integrate_observation", "integrate_rays",
          "occupancy_uncertainty", "semantic_uncertainty", "uniform_prior"),
  geometry=("GridSpec", "Intrinsics", "ViewPool", "camera_rays", "look_at", "viewpoint_pool"),
  info_gain=("DOIGParams", "IGParams", "all_view_gains", "all_view_gains_batch", "doig", "doig_batch",
             "grasp_own_cells", "oig", "push_own_cells", "validate_occupancy_probability", "view_information_gain",
             "vpp"),
  io=("RecordedFrames", "SavedBelief", "load_belief", "open_frames", "save_belief", "write_frames"),
)
_OWNER = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = list(_SUBMODULES) + sorted(_OWNER)
__version__ = "0.1.0"


def __getattr__(name: str):
  """Import a submodule or an exported name on first access (PEP 562)."""
  if name in _SUBMODULES:
    return importlib.import_module(f"{__name__}.{name}")
  module = _OWNER.get(name)
  if module is None:
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
  value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
  globals()[name] = value  # later look-ups skip __getattr__
  return value


def __dir__():
  return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # static analysers and IDEs see the eager imports
  from msmem_jax import belief
  from msmem_jax import evidential
  from msmem_jax import geometry
  from msmem_jax import info_gain
  from msmem_jax import io
  from msmem_jax.belief import Belief
  from msmem_jax.belief import ObservationParams
  from msmem_jax.belief import certain_changed_cells
  from msmem_jax.belief import check_labels
  from msmem_jax.belief import estimated_class
  from msmem_jax.belief import expected_occupancy
  from msmem_jax.belief import expected_semantics
  from msmem_jax.belief import integrate_observation
  from msmem_jax.belief import integrate_rays
  from msmem_jax.belief import occupancy_uncertainty
  from msmem_jax.belief import semantic_uncertainty
  from msmem_jax.belief import uniform_prior
  from msmem_jax.geometry import GridSpec
  from msmem_jax.geometry import Intrinsics
  from msmem_jax.geometry import ViewPool
  from msmem_jax.geometry import camera_rays
  from msmem_jax.geometry import look_at
  from msmem_jax.geometry import viewpoint_pool
  from msmem_jax.info_gain import DOIGParams
  from msmem_jax.info_gain import IGParams
  from msmem_jax.info_gain import all_view_gains
  from msmem_jax.info_gain import all_view_gains_batch
  from msmem_jax.info_gain import doig
  from msmem_jax.info_gain import doig_batch
  from msmem_jax.info_gain import grasp_own_cells
  from msmem_jax.info_gain import oig
  from msmem_jax.info_gain import push_own_cells
  from msmem_jax.info_gain import validate_occupancy_probability
  from msmem_jax.info_gain import view_information_gain
  from msmem_jax.info_gain import vpp
  from msmem_jax.io import RecordedFrames
  from msmem_jax.io import SavedBelief
  from msmem_jax.io import load_belief
  from msmem_jax.io import open_frames
  from msmem_jax.io import save_belief
  from msmem_jax.io import write_frames
