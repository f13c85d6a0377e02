"""The robot as the agent knows it: its workspace, the gripper's geometry, grasp poses, motions, swept volumes.

numpy and JAX only — never mujoco or trimesh — so a real robot's planner uses the same descriptions the
simulator executes (`msmem_jax.sim.skills` runs these keyframes; `msmem_jax.sim.mjcf` builds its model from
this geometry).
"""

from msmem_jax.robot.gripper import GripperPoints
from msmem_jax.robot.gripper import GripperSpec
from msmem_jax.robot.gripper import forearm_pose
from msmem_jax.robot.gripper import grasp_rotation
from msmem_jax.robot.gripper import gripper_extent
from msmem_jax.robot.gripper import gripper_points
from msmem_jax.robot.gripper import gripper_primitives
from msmem_jax.robot.gripper import rasterize_gripper
from msmem_jax.robot.motion import MAX_SAMPLE_SPACING
from msmem_jax.robot.motion import GraspKeyframes
from msmem_jax.robot.motion import GraspPose
from msmem_jax.robot.motion import SkillConfig
from msmem_jax.robot.motion import grasp_keyframes
from msmem_jax.robot.motion import push_rotation
from msmem_jax.robot.motion import push_segment_speeds
from msmem_jax.robot.motion import push_waypoints
from msmem_jax.robot.workspace import ShelfSpec
