"""MS-MEM planning: belief predictors (σ_o, σ_p, σ_g), UGS grasp candidates, MMAS `decide`, closed-loop episodes.

Importing this package loads MuJoCo (the episode runner drives the simulator)."""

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
from msmem_jax.planner.mmas import decide_jit
from msmem_jax.planner.ugs import GraspCandidates
from msmem_jax.planner.ugs import UGSConfig
from msmem_jax.planner.ugs import ugs_step
from msmem_jax.planner.episode import POLICIES
from msmem_jax.planner.episode import EpisodeConfig
from msmem_jax.planner.episode import EpisodeResult
from msmem_jax.planner.episode import run_episode
from msmem_jax.planner.batched import run_episodes
