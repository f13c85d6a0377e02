r"""Contact grasps (MS-MEM App. A, Contact-GraspNet) ↔ SE(3) poses of the 2F-85 gripper.

A contact grasp is g = {c, q, b, a, w}: the first finger's contact point c on the object, the affordance
q ∈ [0, 1], the (primary) baseline b — the unit closing direction from c towards the second contact —,
the (secondary) approach a ⟂ b, and the opening width w. The convention, shared with the antipodal
sampler and the data generator, is fixed:

* second contact: c' = c + w·b;
* grasp-frame rotation R = [b, a × b, a] (columns: x = closing direction, z = approach towards the
  fingertips, as `msmem_jax.robot.GripperSpec` and `msmem_jax.robot.GraspPose` use);
* grasp-frame origin (between the finger pads) t = c + (w/2)·b + d·a with the contact depth d
  (default 0: the contact sits at the pads' centre height; d > 0 moves the gripper further along a, so
  the contact sits nearer the palm);
* orthonormalisation: b is primary, a is made ⟂ b by Gram–Schmidt on a (a ← (a − (bᵀa) b)/‖·‖, as the
  Eq. 9 projection does); an approach parallel to b falls back to a deterministic unit vector ⟂ b;
* the width is clipped to ``[0, GripperSpec.max_width]`` when a pose is built, and `GraspPose.clipped`
  reports where that happened (the pose then puts the first finger at c with the clipped opening).

Everything is pure ``jax.numpy`` and broadcasts over any leading axes; nothing here is jitted itself
(compose with ``jax.jit``/``jax.vmap``). Poses are `msmem_jax.robot.GraspPose`, the one pose type the planner
proposes and the robot (or the simulator's `execute_grasp`) executes; conversions also cover
`msmem_jax.grasp.fusion.GraspBuffer` (whose approach is the Eq. 9 projection of its μ_â onto μ_b⊥).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from msmem_jax import evidential
from msmem_jax._validate import instance_or_default, is_concrete
from msmem_jax.grasp.fusion import GraspBuffer
from msmem_jax.robot.gripper import GripperSpec
from msmem_jax.robot.motion import GraspPose

__all__ = [
    "ContactGrasp", "GraspPose", "buffer_to_contact", "buffer_to_pose", "contact_to_buffer", "contact_to_pose",
    "grasp_rotation", "orthonormalize", "pose_to_contact",
]


# ---------------------------------------------------------------------------------------- types
@struct.dataclass
class ContactGrasp:
  """Contact grasps ``g = {c, q, b, a, w}`` with any leading batch shape ``L``.

  Attributes:
    contact: ``L + (3,)`` first-finger contact c (world, metres).
    baseline: ``L + (3,)`` unit b, from c towards the second contact.
    approach: ``L + (3,)`` unit a ⟂ b (the gripper moves along +a into the object).
    width: ``L`` opening w (metres); c' = c + w·b.
    affordance: ``L`` q ∈ [0, 1] (1 for poses converted without one).
  """

  contact: jax.Array
  baseline: jax.Array
  approach: jax.Array
  width: jax.Array
  affordance: jax.Array

  @classmethod
  def create(cls, contact, baseline, approach, width, affordance=1.0) -> "ContactGrasp":
    """Grasps from raw vectors: b normalised, a orthogonalised against b (Gram–Schmidt) and normalised.

    All arguments broadcast against each other (vectors over ``L + (3,)``, scalars over ``L``).

    Raises:
      ValueError: a vector argument does not end in 3, or (for concrete inputs) a value is not finite.
    """
    _check_vec("contact", contact)
    _check_vec("baseline", baseline)
    _check_vec("approach", approach)
    for name, v in (("contact", contact), ("baseline", baseline), ("approach", approach), ("width", width),
                    ("affordance", affordance)):
      if is_concrete(v) and not np.all(np.isfinite(np.asarray(v, np.float64))):
        raise ValueError(f"{name} must be finite")
    b, a = orthonormalize(baseline, approach)
    c = jnp.asarray(contact, jnp.result_type(b.dtype, jnp.float32))
    lead = jnp.broadcast_shapes(c.shape[:-1], b.shape[:-1], jnp.shape(width), jnp.shape(affordance))
    bc = lambda x, t=(): jnp.broadcast_to(jnp.asarray(x, c.dtype), lead + t)  # noqa: E731
    return cls(bc(c, (3,)), bc(b, (3,)), bc(a, (3,)), bc(width), bc(affordance))

  @property
  def second_contact(self) -> jax.Array:
    """c' = c + w·b."""
    return self.contact + self.width[..., None] * self.baseline

  @property
  def rotation(self) -> jax.Array:
    """``L + (3, 3)`` grasp-frame rotation [b, a × b, a]."""
    return grasp_rotation(self.baseline, self.approach)

  def to_pose(self, depth=0.0, spec: GripperSpec | None = None) -> "GraspPose":
    """`contact_to_pose` of these grasps."""
    return contact_to_pose(self.contact, self.baseline, self.approach, self.width, depth=depth, spec=spec)


# ------------------------------------------------------------------------------------ helpers
def _check_vec(name: str, v) -> None:
  if np.ndim(v) < 1 or np.shape(v)[-1] != 3:
    raise ValueError(f"{name} must have shape (..., 3), got {np.shape(v)}")


def _check_rot(name: str, r) -> None:
  if np.ndim(r) < 2 or tuple(np.shape(r)[-2:]) != (3, 3):
    raise ValueError(f"{name} must have shape (..., 3, 3), got {np.shape(r)}")


def _resolve_spec(spec) -> GripperSpec:
  return instance_or_default("spec", spec, GripperSpec)


def _unit(v, eps=1e-12):
  n = jnp.linalg.norm(v, axis=-1, keepdims=True)
  return v / jnp.maximum(n, eps)


def orthonormalize(baseline, approach, eps: float = 1e-6):
  """``(b, a)``: unit baseline and the unit approach made ⟂ b by Gram–Schmidt (b primary, Eq. 9).

  Where the approach is (nearly) parallel to b (‖a − (bᵀa) b‖ < eps), a is the deterministic unit
  vector ⟂ b of `evidential.project_approach`'s guard. Broadcasts over leading axes.
  """
  b = _unit(jnp.asarray(baseline, jnp.result_type(jnp.asarray(baseline).dtype, jnp.float32)))
  a_hat = _unit(jnp.asarray(approach, b.dtype))
  b, a_hat = jnp.broadcast_arrays(b, a_hat)
  a, _ = evidential.project_approach(a_hat, jnp.ones(a_hat.shape[:-1], b.dtype), b, eps)
  return b, a


def grasp_rotation(baseline, approach) -> jax.Array:
  """``(..., 3, 3)`` rotation [b, a × b, a] (columns) of unit, orthogonal ``baseline``/``approach``."""
  b, a = jnp.broadcast_arrays(jnp.asarray(baseline), jnp.asarray(approach))
  return jnp.stack([b, jnp.cross(a, b), a], axis=-1)


# -------------------------------------------------------------------------------- conversions
def contact_to_pose(contact, baseline, approach, width, depth=0.0, spec: GripperSpec | None = None) -> GraspPose:
  """Gripper pose of contact grasps: t = c + (w/2)·b + d·a, R = [b, a × b, a].

  Args:
    contact: ``(..., 3)`` first-finger contacts c.
    baseline: ``(..., 3)`` baselines (normalised here).
    approach: ``(..., 3)`` approaches (made ⟂ b by Gram–Schmidt here).
    width: ``(...)`` openings; clipped to ``[0, spec.max_width]`` (reported in ``clipped``).
    depth: contact depth d along a (metres; scalar or ``(...)``).
    spec: the gripper (default `GripperSpec()`), for its stroke.

  Returns:
    A `GraspPose` of the broadcast batch shape.
  """
  _check_vec("contact", contact)
  _check_vec("baseline", baseline)
  _check_vec("approach", approach)
  spec = _resolve_spec(spec)
  b, a = orthonormalize(baseline, approach)
  c = jnp.asarray(contact, b.dtype)
  w_in = jnp.asarray(width, b.dtype)
  w = jnp.clip(w_in, 0.0, spec.max_width)
  d = jnp.asarray(depth, b.dtype)
  pos = c + 0.5 * w[..., None] * b + d[..., None] * a
  lead = pos.shape[:-1]
  rot = jnp.broadcast_to(grasp_rotation(b, a), lead + (3, 3))
  return GraspPose(pos, rot, jnp.broadcast_to(w, lead), jnp.broadcast_to(w_in != w, lead))


def pose_to_contact(pos, rot, width, depth=0.0, affordance=1.0) -> ContactGrasp:
  """Contact grasps of gripper poses: b = R[:, 0], a = R[:, 2], c = t − (w/2)·b − d·a.

  Args:
    pos: ``(..., 3)`` grasp-frame origins; rot: ``(..., 3, 3)`` rotations [b, a × b, a];
    width: ``(...)`` openings; depth: the contact depth d; affordance: q to attach (default 1).
  """
  _check_vec("pos", pos)
  _check_rot("rot", rot)
  r = jnp.asarray(rot)
  b, a = r[..., :, 0], r[..., :, 2]
  t = jnp.asarray(pos, jnp.result_type(r.dtype, jnp.float32))
  w = jnp.asarray(width, t.dtype)
  d = jnp.asarray(depth, t.dtype)
  c = t - 0.5 * w[..., None] * b - d[..., None] * a
  lead = jnp.broadcast_shapes(c.shape[:-1], jnp.shape(affordance))
  bc = lambda x, tail=(): jnp.broadcast_to(jnp.asarray(x, t.dtype), lead + tail)  # noqa: E731
  return ContactGrasp(bc(c, (3,)), bc(b, (3,)), bc(a, (3,)), bc(w), bc(affordance))


def buffer_to_contact(buffer: GraspBuffer) -> ContactGrasp:
  """Contact grasps of a `GraspBuffer`: b = μ_b (normalised), a = the Eq. 9 projection of μ_â onto μ_b⊥,
  q = E[q] = α / (α + β). Padding rows (``valid == False``) are converted too; mask them with
  ``buffer.valid``."""
  mu_b = _unit(jnp.asarray(buffer.mu_b))
  mu_a, _ = buffer.approach()
  mu_a = _unit(mu_a - jnp.sum(mu_a * mu_b, -1, keepdims=True) * mu_b)  # exact ⟂ after normalising μ_b
  return ContactGrasp(jnp.asarray(buffer.contact), mu_b, mu_a, jnp.asarray(buffer.width), buffer.affordance)


def buffer_to_pose(buffer: GraspBuffer, depth=0.0, spec: GripperSpec | None = None) -> GraspPose:
  """Gripper poses ``(G,)`` of a `GraspBuffer`'s grasps (Eq. 9 approach; see `buffer_to_contact`)."""
  return buffer_to_contact(buffer).to_pose(depth, spec)


def contact_to_buffer(grasps: ContactGrasp, alpha, beta, kappa_b=0.0, kappa_a=0.0, valid=None) -> GraspBuffer:
  """A `GraspBuffer` ``(G,)`` holding contact grasps ``(G,)`` with the given evidence.

  Args:
    grasps: ``(G,)`` contact grasps (their ``affordance`` is not stored: the buffer's is α / (α + β)).
    alpha, beta: ``(G,)`` (or scalar) Beta parameters (≥ 1 for evidence on top of the uniform prior).
    kappa_b, kappa_a: vMF concentrations of the baseline and of the (already orthogonal) approach,
      stored as μ_â = a so that the Eq. 9 projection returns a unchanged.
    valid: ``(G,)`` bool (default all True).
  """
  if np.ndim(grasps.width) != 1:
    raise ValueError(f"grasps must have one batch axis (G,), got width shape {np.shape(grasps.width)}")
  g = grasps.width.shape[0]
  f = lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), (g,))  # noqa: E731
  v = jnp.ones((g,), bool) if valid is None else jnp.broadcast_to(jnp.asarray(valid, bool), (g,))
  return GraspBuffer(jnp.asarray(grasps.contact, jnp.float32), f(grasps.width),
                     jnp.asarray(grasps.baseline, jnp.float32), f(kappa_b),
                     jnp.asarray(grasps.approach, jnp.float32), f(kappa_a), f(alpha), f(beta), v)
