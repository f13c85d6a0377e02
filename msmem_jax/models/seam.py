r"""The seam for weights: a learned module enters the jitted planner as a static function part plus traced params.

The planner's jitted programs take a belief predictor (σ_o / σ_p / σ_g, `planner.predictors.Predictor`) and a
grasp proposer (`planner.ugs.ugs_step`) as **static** arguments, and their parameters as **traced** ones::

  decide_jit = jax.jit(mmas.decide, static_argnames=("grid", "predictor", "params"))
  ugs_jit = jax.jit(ugs.ugs_step, static_argnames=("grid", "config", "shelf", "spec", "proposer", "skill"))
  decide_jit(belief, candidates, pool, grid, predictor=pred, predictor_params=params, ...)
  ugs_jit(buffer, belief, pool, grid, key, proposer=prop, proposer_params=params, ...)

A Flax NNX module is split the NNX way, ``graphdef, state = nnx.split(module)``: the `nnx.GraphDef` (the
module's structure and its static attributes; hashable, equal for every instance of one architecture) is the
static part, the `nnx.State` (its arrays, a pytree) the traced params, and inside the jitted function
``nnx.merge(graphdef, state)`` rebuilds the module. One compiled program then serves every checkpoint of an
architecture, and the weights are arguments of that program, not constants copied into its HLO::

  pred, params = nnx_predictor(cnabu)          # an nnx.Module with observe / push / grasp methods
  d = decide_jit(belief, cands, pool, grid, predictor=pred, predictor_params=params)
  d = decide_jit(belief, cands, pool, grid, predictor=pred, predictor_params=other_params)  # no recompilation

  prop, params = nnx_proposer(fe_vmf)          # an nnx.Module: (belief, grid, surface, key) → GraspBuffer
  buffer, grasps = ugs_jit(buffer, belief, pool, grid, key, proposer=prop, proposer_params=params)

The module is rebuilt from ``params`` at every call and used read-only: whatever it writes to its variables
inside the planner (batch statistics, RNG counters) is discarded. Put it in evaluation mode before splitting
(``module.eval()``: dropout off, batch norm on its running averages).
"""

from __future__ import annotations

import dataclasses

from flax import nnx

__all__ = ["NNXPredictor", "NNXProposer", "nnx_predictor", "nnx_proposer"]


def _split(module, what: str):
  if not isinstance(module, nnx.Module):
    raise ValueError(f"{what} must be a flax.nnx.Module, got {type(module).__name__}")
  return nnx.split(module)


def _merge(graphdef: nnx.GraphDef, params, what: str, split_with: str, keyword: str):
  if params is None:
    raise ValueError(f"{what} needs its parameters: pass the nnx.State that {split_with}(module) returned as "
                     f"{keyword}=")
  return nnx.merge(graphdef, params)


@dataclasses.dataclass(frozen=True)
class NNXPredictor:
  """A `Predictor` (σ_o / σ_p / σ_g) whose functions are an NNX module's ``observe`` / ``push`` / ``grasp``.

  Hashable (a static argument); the module's weights are the ``params`` every method takes first. Make one
  with `nnx_predictor`.

  Attributes:
    graphdef: the module's `nnx.GraphDef`.
  """

  graphdef: nnx.GraphDef

  def module(self, params):
    """The module rebuilt from ``params`` (its `nnx.State`)."""
    return _merge(self.graphdef, params, "NNXPredictor", "nnx_predictor", "predictor_params")

  def observe(self, params, belief, depth, labels, intrinsics, pose, grid, **kwargs):
    """σ_o: ``module.observe(belief, depth, labels, intrinsics, pose, grid, **kwargs)``."""
    return self.module(params).observe(belief, depth, labels, intrinsics, pose, grid, **kwargs)

  def push(self, params, belief, start_xy, end_xy, swept, grid):
    """σ_p: ``module.push(belief, start_xy, end_xy, swept, grid)``."""
    return self.module(params).push(belief, start_xy, end_xy, swept, grid)

  def grasp(self, params, belief, center_xy, swept, grid):
    """σ_g: ``module.grasp(belief, center_xy, swept, grid)``."""
    return self.module(params).grasp(belief, center_xy, swept, grid)


@dataclasses.dataclass(frozen=True)
class NNXProposer:
  """A UGS grasp proposer ``(params, belief, grid, surface, key) → GraspBuffer`` calling an NNX module.

  Hashable (a static argument of `planner.ugs.ugs_step`); the module is called as
  ``module(belief, grid, surface, key)``. Make one with `nnx_proposer`.

  Attributes:
    graphdef: the module's `nnx.GraphDef`.
  """

  graphdef: nnx.GraphDef

  def module(self, params):
    """The module rebuilt from ``params`` (its `nnx.State`)."""
    return _merge(self.graphdef, params, "NNXProposer", "nnx_proposer", "proposer_params")

  def __call__(self, params, belief, grid, surface, key):
    return self.module(params)(belief, grid, surface, key)


def nnx_predictor(module: nnx.Module) -> tuple[NNXPredictor, nnx.State]:
  """``(static predictor, params)`` of an NNX module with ``observe`` / ``push`` / ``grasp`` methods.

  The methods take the `GeometricPredictor`'s arguments without ``params`` (``push(belief, start_xy, end_xy,
  swept, grid)``, …); a module used only for σ_p / σ_g (`planner.mmas.decide`) may leave ``observe`` out.

  Raises:
    ValueError: ``module`` is not an `nnx.Module`.
  """
  graphdef, state = _split(module, "module")
  return NNXPredictor(graphdef), state


def nnx_proposer(module: nnx.Module) -> tuple[NNXProposer, nnx.State]:
  """``(static proposer, params)`` of an NNX module called as ``module(belief, grid, surface, key) → GraspBuffer``.

  Raises:
    ValueError: ``module`` is not an `nnx.Module`.
  """
  graphdef, state = _split(module, "module")
  return NNXProposer(graphdef), state
