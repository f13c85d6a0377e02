"""Learned models: Flax NNX modules — the CNABU U-Nets σ_o / σ_p / σ_g, the PTv3 point backbone and the FE-vMF
grasp heads — and their losses.

`seam` is how such a module enters the jitted planner: split into a static function part (its `nnx.GraphDef`)
and traced parameters (its `nnx.State`), so one compiled program serves every checkpoint. Nothing here imports
MuJoCo or trimesh.
"""

from msmem_jax.models.seam import NNXPredictor
from msmem_jax.models.seam import NNXProposer
from msmem_jax.models.seam import nnx_predictor
from msmem_jax.models.seam import nnx_proposer
