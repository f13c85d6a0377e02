"""The robot's workspace: the shelf compartment it maps, in the world frame.

World frame: metres, z up; the compartment interior spans ``interior_lower`` to ``interior_upper``, its open
front is the plane y = ``interior_lower[1]`` (cameras and the robot are in front of it, at smaller y).
Pure data and numpy: the planner, the belief's collision checks and the simulator all read the shelf from
here, so a real robot's shelf is described the same way.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["ShelfSpec"]


@dataclasses.dataclass(frozen=True)
class ShelfSpec:
  """The shelf compartment in the world frame (docs/architecture.md): interior box and board thickness.

  The floor's top is at ``interior_lower[2]``; walls sit outside the interior on the sides, the back
  (+y) and above (the ceiling board); the front (y = interior_lower[1]) is open.
  """

  interior_lower: tuple[float, float, float] = (-0.39, 0.0, 0.0)
  interior_upper: tuple[float, float, float] = (0.39, 0.40, 0.255)
  thickness: float = 0.02

  def boxes(self) -> tuple[np.ndarray, np.ndarray]:
    """Floor, ceiling, left, right and back boards as ``(lower (5, 3), upper (5, 3))`` corners."""
    lo, hi, t = np.asarray(self.interior_lower, float), np.asarray(self.interior_upper, float), self.thickness
    b = [((lo[0] - t, lo[1], lo[2] - t), (hi[0] + t, hi[1] + t, lo[2])),
         ((lo[0] - t, lo[1], hi[2]), (hi[0] + t, hi[1] + t, hi[2] + t)),
         ((lo[0] - t, lo[1], lo[2]), (lo[0], hi[1] + t, hi[2])),
         ((hi[0], lo[1], lo[2]), (hi[0] + t, hi[1] + t, hi[2])),
         ((lo[0], hi[1], lo[2]), (hi[0], hi[1] + t, hi[2]))]
    return np.array([x[0] for x in b]), np.array([x[1] for x in b])
