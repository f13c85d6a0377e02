"""The one place that reads MJX internals (mujoco-mjx 3.17), so a version bump has one file to check.

MJX's public API has no accessors for three things the contact-capacity checks need:

* the contact-dimension layout of MJX-JAX's static contact buffer — which slots belong to which
  ``condim`` group (`mujoco.mjx._src.collision_driver.make_condim`);
* the backend-specific contact arrays of an `mjx.Data` (MJX-JAX keeps ``contact`` under ``Data._impl``);
* MJX-Warp's running contact count ``nacon`` (also under ``Data._impl``).

Each accessor returns None or an empty result where the backend has no such thing, instead of raising, and
`tests/test_sim_physics.py` checks them against a model whose contact layout is known.
"""

from __future__ import annotations

import numpy as np

__all__ = ["contact_condims", "jax_contacts", "warp_contact_count"]


def contact_condims(mx) -> np.ndarray | None:
  """``condim`` of every slot of an MJX-JAX model's contact buffer, in buffer order; None for MJX-Warp."""
  try:
    from mujoco.mjx._src import collision_driver  # noqa: PLC0415 — private MJX module, see the docstring
    return np.asarray(collision_driver.make_condim(mx))
  except Exception:  # noqa: BLE001 — warp models have no static contact buffer
    return None


def jax_contacts(d):
  """The MJX-JAX contact arrays of ``d`` (``dist``, ``includemargin``, …, one row per buffer slot)."""
  return d._impl.contact  # pylint: disable=protected-access


def warp_contact_count(d):
  """MJX-Warp's ``nacon`` (contacts found this step, all worlds together), or None for other backends."""
  return getattr(getattr(d, "_impl", None), "nacon", None)
