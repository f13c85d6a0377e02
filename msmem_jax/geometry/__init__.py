"""Grids, cameras, viewpoint pools and ray traversal."""

from msmem_jax.geometry.camera import Intrinsics
from msmem_jax.geometry.camera import ViewPool
from msmem_jax.geometry.camera import ViewPoolLayout
from msmem_jax.geometry.camera import camera_rays
from msmem_jax.geometry.camera import look_at
from msmem_jax.geometry.camera import viewpoint_pool
from msmem_jax.geometry.grid import GRID_PRESETS
from msmem_jax.geometry.grid import GridSpec
from msmem_jax.geometry.raycast import Segment
from msmem_jax.geometry.raycast import Traversal
from msmem_jax.geometry.raycast import clip_to_grid
from msmem_jax.geometry.raycast import march
from msmem_jax.geometry.raycast import max_ray_voxels
from msmem_jax.geometry.raycast import traverse
