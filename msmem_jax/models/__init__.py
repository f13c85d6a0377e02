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
from msmem_jax.models.losses import annealing
from msmem_jax.models.losses import beta_evidential_loss
from msmem_jax.models.losses import beta_expected_ce
from msmem_jax.models.losses import beta_kl_to_uniform
from msmem_jax.models.losses import cnabu_loss
from msmem_jax.models.losses import dirichlet_expected_ce
from msmem_jax.models.losses import evidential_loss
from msmem_jax.models.losses import kl_to_uniform
from msmem_jax.models.cnabu import CNABUConfig
from msmem_jax.models.cnabu import LearnedPredictor
from msmem_jax.models.cnabu import ObservationCNABU
from msmem_jax.models.cnabu import learned_predictor
from msmem_jax.models.observation import EncodingConfig
from msmem_jax.models.observation import encode_observation
from msmem_jax.models.ptv3 import PTv3
from msmem_jax.models.ptv3 import PTv3Config
from msmem_jax.models.fevmf import FEVMF
from msmem_jax.models.fevmf import FEVMFConfig
from msmem_jax.models.fevmf import fevmf_loss
