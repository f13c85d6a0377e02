"""Agent-side grasp reasoning of MS-MEM: contact grasps ↔ gripper poses, gripper collision checks against a
belief, frontier point projection (FPP), FE-UMGF fusion, grasp swept volumes and the geometric grasp proposer.

Never imports the simulator. Ground truth from a simulated scene — antipodal grasps of the object meshes and
exact collision checks against the true scene — is simulator side: `msmem_jax.sim.antipodal`,
`msmem_jax.sim.grasp_collisions`.
"""

from msmem_jax.grasp.collision import CollisionConfig
from msmem_jax.grasp.collision import GraspCollisions
from msmem_jax.grasp.collision import belief_grasp_collisions
from msmem_jax.grasp.collision import obstacle_grid
from msmem_jax.grasp.fpp import SurfacePoints
from msmem_jax.grasp.fpp import frontier_point_projection
from msmem_jax.grasp.fpp import occupancy_normals
from msmem_jax.grasp.fpp import surface_voxels
from msmem_jax.grasp.fusion import FusionConfig
from msmem_jax.grasp.fusion import GraspBuffer
from msmem_jax.grasp.fusion import decay
from msmem_jax.grasp.fusion import fuse
from msmem_jax.grasp.proposer import ProposerConfig
from msmem_jax.grasp.proposer import geometric_grasp_proposals
from msmem_jax.grasp.representation import ContactGrasp
from msmem_jax.grasp.representation import GraspPose
from msmem_jax.grasp.representation import buffer_to_pose
from msmem_jax.grasp.representation import contact_to_pose
from msmem_jax.grasp.representation import pose_to_contact
from msmem_jax.grasp.swept import grasp_keyframes_batch
from msmem_jax.grasp.swept import grasp_swept_volume
