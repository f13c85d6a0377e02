"""Push side of MS-MEM: push candidates and their swept volumes.

* `PushCandidates` — padded fixed-capacity push sets (start/end/height/valid + provenance).
* `ups_pushes` — uncertainty-informed push sampling with visibility corridors (arXiv 2506.02286, MS-MEM
  §III-D); `ups_analysis` exposes its intermediate maps and choices.
* `random_frontier_pushes` — MEM's random frontier sampler.
* `push_swept_volumes` — gripper + forearm swept volumes along the robot's push path (`robot.push_waypoints`,
  which the simulator's `execute_push` executes).

Simulator-free: the shelf and gripper come from `msmem_jax.robot`.
"""

from msmem_jax.push.candidates import PushCandidates, concatenate
from msmem_jax.push.corridors import CorridorWeights, Corridors, RayFeatures, cast_ray_features, group_corridors
from msmem_jax.push.frontier import FrontierConfig, frontier_cells, random_frontier_pushes
from msmem_jax.push.maps import (instance_labels, multi_source_costs, points_of_interest, shelf_roi,
                                 uncertainty_field)
from msmem_jax.push.swept import (push_path_samples, push_swept_volume, push_swept_volume_reference,
                                  push_swept_volumes, push_swept_volumes_for, push_waypoints)
from msmem_jax.push.ups import UPSConfig, UPSInfo, direction_from_angle, ups_analysis, ups_pushes
