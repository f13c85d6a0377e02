"""msmem_jax — multi-skill manipulation-enhanced mapping (MS-MEM) in JAX.

The functional core (pure, jit/vmap-able): evidential math (`evidential`), grids/cameras/ray traversal
(`geometry`), the evidential belief and its geometric observation update (`belief`), and occlusion-aware
information gain, VPP, OIG and DOIG (`info_gain`). The MuJoCo/MJX simulator lives in `msmem_jax.sim`
(imported on demand: it loads MuJoCo).
"""

from msmem_jax import belief
from msmem_jax import evidential
from msmem_jax import geometry
from msmem_jax import info_gain
from msmem_jax.belief import Belief
from msmem_jax.belief import ObservationParams
from msmem_jax.belief import certain_changed_cells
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
from msmem_jax.info_gain import oig
from msmem_jax.info_gain import view_information_gain
from msmem_jax.info_gain import vpp

__version__ = "0.1.0"
