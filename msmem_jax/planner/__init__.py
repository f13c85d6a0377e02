"""MS-MEM planning: belief predictors (σ_o, σ_p, σ_g), candidate scoring and action selection."""

from msmem_jax.planner.predictors import GeometricPredictor
from msmem_jax.planner.predictors import GeometricPredictorConfig
from msmem_jax.planner.predictors import Predictor
from msmem_jax.planner.predictors import flood_fill
from msmem_jax.planner.predictors import footprint
from msmem_jax.planner.predictors import predict_grasps
from msmem_jax.planner.predictors import predict_pushes
