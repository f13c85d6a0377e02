"""Grasp side of MS-MEM: contact grasps, frontier point projection (FPP), FE-UMGF fusion."""

from msmem_jax.grasp.fusion import FusionConfig
from msmem_jax.grasp.fusion import GraspBuffer
from msmem_jax.grasp.fusion import decay
from msmem_jax.grasp.fusion import fuse
from msmem_jax.grasp.fpp import SurfacePoints
from msmem_jax.grasp.fpp import frontier_point_projection
from msmem_jax.grasp.fpp import occupancy_normals
from msmem_jax.grasp.fpp import surface_voxels
