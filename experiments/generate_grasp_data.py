"""Generate the FE-vMF training data (MS-MEM App. C) — the same job as ``msmem generate grasps``.

  python experiments/generate_grasp_data.py --out data/grasps            # 4000 scenes
  python experiments/generate_grasp_data.py --out /tmp/tiny --preset tiny
  python experiments/generate_grasp_data.py --bench --scenes 6           # scenes/hour on this device

See `msmem_jax.data.generate_cli` for all options.
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from msmem_jax.data.generate_cli import bench, config_from_args, main  # noqa: E402,F401

if __name__ == "__main__":
  sys.exit(main())
