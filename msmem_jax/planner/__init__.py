"""MS-MEM planning: belief predictors (σ_o, σ_p, σ_g), UGS grasp candidates, MMAS `decide` and the pure agent step.

Simulator-free: closed-loop episodes against the simulator are `msmem_jax.eval.episodes`."""

from msmem_jax.planner.predictors import GeometricPredictor
from msmem_jax.planner.predictors import GeometricPredictorConfig
from msmem_jax.planner.predictors import Predictor
from msmem_jax.planner.predictors import flood_fill
from msmem_jax.planner.predictors import footprint
from msmem_jax.planner.predictors import predict_grasps
from msmem_jax.planner.predictors import predict_pushes
from msmem_jax.planner.mmas import GRASP
from msmem_jax.planner.mmas import PUSH
from msmem_jax.planner.mmas import VIEW
from msmem_jax.planner.mmas import Candidates
from msmem_jax.planner.mmas import DecideParams
from msmem_jax.planner.mmas import Decision
from msmem_jax.planner.mmas import decide
from msmem_jax.planner.ugs import GraspCandidates
from msmem_jax.planner.ugs import UGSConfig
from msmem_jax.planner.ugs import ugs_step
from msmem_jax.planner.agent import POLICIES
from msmem_jax.planner.agent import Action
from msmem_jax.planner.agent import AgentConfig
from msmem_jax.planner.agent import AgentParams
from msmem_jax.planner.agent import AgentState
from msmem_jax.planner.agent import Observation
from msmem_jax.planner.agent import Policy
from msmem_jax.planner.agent import Pools
from msmem_jax.planner.agent import agent_step
