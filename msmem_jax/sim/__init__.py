"""MuJoCo/MJX shelf worlds: object library, scene sampling, MJCF, physics, skills, rendering, ground truth.

Importing this package loads MuJoCo. Engineers: add re-exports by appending lines.
"""

from msmem_jax.sim.types import ObjectClass, ObjectLibrary, Scene, ShelfSpec
from msmem_jax.sim.library import OBJECT_TABLE, ClassSpec, default_library, export_meshes, footprint
from msmem_jax.sim.scene import SceneConfig, fill_fraction, sample_scene, sample_scenes, scene_footprints
from msmem_jax.sim.mjcf import (GripperDrive, GripperSpec, ModelConfig, build_model, gripper_mjcf, scene_mjcf,
                                shelf_mjcf)
from msmem_jax.sim.physics import (MjxReport, PhysicsReport, PhysicsWarning, SimState, SimWorld, check_state,
                                   init_state, make_world, mjx_rollout, remove_fallen, rollout, scene_from_data, settle,
                                   state_from_scene, warp_available)
from msmem_jax.sim.skills import GraspPose, SkillConfig, SkillResult, execute_grasp, execute_push, rasterize_gripper
# `render` (one camera image) stays in its module, `msmem_jax.sim.render.render`: re-exporting it here
# would shadow the submodule of the same name.
from msmem_jax.sim.render import (CastConfig, Hits, Polytopes, cast_ray, cast_rays, render_rays, render_views,
                                  render_worlds, scene_polytopes)
from msmem_jax.sim.groundtruth import GroundTruth, GroundTruthConfig, column_fill, ground_truth, ground_truth_batch
