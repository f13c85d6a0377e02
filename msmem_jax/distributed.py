r"""Scale-out helpers: shard a batch (scene/world) axis over devices with `jax.sharding`, and multi-process start-up.

The batched jobs of this package (grasp-data generation, later CNABU data and episode evaluation) apply
one pure single-item function to many independent items — scenes, worlds, (scene, view) pairs. These
helpers run such a function with JAX's own SPMD machinery, with no process pool of our own:

* `default_mesh` — a 1-D `jax.sharding.Mesh` over this process's devices (axis ``"scenes"``).
* `shard_batch` — pad the leading axis of any pytree to a multiple of the mesh size (edge padding:
  copies of the last item, so padded rows are valid inputs) and place it with
  ``NamedSharding(mesh, P(axis))``; returns the placed tree, the real size and a validity mask.
* `sharded_vmap` — ``jit(shard_map(vmap(fn)))``: every device applies ``fn`` to its own block of the
  batch (``sequential=True``: a `jax.lax.map` loop over the block instead of `vmap`, for functions
  whose data-dependent `lax.cond` must not become a `select` of both branches). No communication:
  item ``i``'s result is computed by the same per-item program whatever the device count, so 1 and N
  devices give the same values (exactly, in practice; at least to float tolerance).
* `unshard` — the results back on the host as numpy, padding dropped; `sharded_apply` does pad →
  place → run → gather in one call.

Multi-process (multi-host): every process runs the same script; `initialize_distributed` wraps
`jax.distributed.initialize` (a no-op for a single process) and `process_slice` says which global
item indices a process owns (contiguous, balanced blocks). Meshes stay process-local by default
(`jax.local_devices()`): a process computes only what it owns, so processes never wait for one
another inside a computation and may run different numbers of steps (data-dependent loops); `barrier`
synchronises them where needed (e.g. before process 0 merges the shard manifests).

Start-up on several hosts (one process per host, all local GPUs per process)::

  # host 0                                   # host 1
  JAX_COORDINATOR_ADDRESS=10.0.0.1:1234 \    JAX_COORDINATOR_ADDRESS=10.0.0.1:1234 \
  JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=0 \     JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=1 \
  msmem generate grasps --out /shared/g      msmem generate grasps --out /shared/g

On CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set before JAX starts) gives N fake
devices that share the real cores — good for tests of sharding, not for speed.
"""

from __future__ import annotations

import functools
import os
from typing import Any, Callable, NamedTuple, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

__all__ = ["DEFAULT_AXIS", "ShardedBatch", "barrier", "batch_size", "default_mesh", "initialize_distributed",
           "is_multiprocess", "mesh_size", "pad_batch", "process_slice", "replicate", "shard_batch",
           "sharded_apply", "sharded_vmap", "unshard"]

#: Name of the mesh axis that batched jobs shard their leading (scene/world) axis over.
DEFAULT_AXIS = "scenes"

_ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
_ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
_ENV_PROCESS_ID = "JAX_PROCESS_ID"


def _is_int(v) -> bool:
  return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


# ------------------------------------------------------------------------------------------ meshes
def default_mesh(axis_name: str = DEFAULT_AXIS, devices: int | Sequence[jax.Device] | None = None) -> Mesh:
  """A 1-D `Mesh` named ``axis_name`` over this process's devices.

  Args:
    axis_name: the mesh axis name (the batch axis is sharded over it).
    devices: None — all local devices (`jax.local_devices()`); an int ``n`` — the first ``n`` of them;
      or an explicit sequence of distinct devices.

  Raises:
    ValueError: an empty or non-string ``axis_name``; ``n`` outside ``1..len(jax.local_devices())``;
      an empty or repeating device sequence, or one with non-devices.
  """
  if not isinstance(axis_name, str) or not axis_name:
    raise ValueError(f"axis_name must be a non-empty string, got {axis_name!r}")
  local = jax.local_devices()
  if devices is None:
    devs = list(local)
  elif _is_int(devices):
    if not 1 <= int(devices) <= len(local):
      raise ValueError(f"devices must lie in 1..{len(local)} (the local device count), got {devices}")
    devs = list(local[:int(devices)])
  else:
    try:
      devs = list(devices)
    except TypeError:
      raise ValueError(f"devices must be None, a device count or a sequence of devices, got {devices!r}") from None
    if not devs:
      raise ValueError("devices must not be empty")
    if not all(isinstance(d, jax.Device) for d in devs):
      raise ValueError(f"devices must hold jax.Device objects, got {[type(d).__name__ for d in devs]}")
    if len({d.id for d in devs}) != len(devs):
      raise ValueError(f"devices must be distinct, got ids {[d.id for d in devs]}")
  return Mesh(np.asarray(devs, dtype=object), (axis_name,))


def _check_mesh(mesh, axis: str | None) -> str:
  if not isinstance(mesh, Mesh):
    raise ValueError(f"mesh must be a jax.sharding.Mesh, got {type(mesh).__name__}")
  if axis is None:
    if len(mesh.axis_names) != 1:
      raise ValueError(f"axis must be given for a mesh with axes {mesh.axis_names}")
    return mesh.axis_names[0]
  if axis not in mesh.axis_names:
    raise ValueError(f"axis {axis!r} is not an axis of the mesh (axes {mesh.axis_names})")
  return axis


def mesh_size(mesh: Mesh, axis: str | None = None) -> int:
  """Devices along ``axis`` of ``mesh`` (None: its only axis).

  Raises:
    ValueError: ``mesh`` is not a `Mesh`; ``axis`` is not one of its axes (or None for a multi-axis mesh).
  """
  axis = _check_mesh(mesh, axis)
  return int(mesh.shape[axis])


# ------------------------------------------------------------------------------------- batching
def batch_size(tree, name: str = "tree") -> int:
  """The common leading-axis size of every array leaf of ``tree``.

  Raises:
    ValueError: no leaves, a scalar leaf, or leaves with different leading sizes.
  """
  leaves = jax.tree.leaves(tree)
  if not leaves:
    raise ValueError(f"{name} must hold at least one array")
  sizes = set()
  for x in leaves:
    shape = np.shape(x)
    if len(shape) == 0:
      raise ValueError(f"{name}: every leaf needs a leading batch axis, got a scalar")
    sizes.add(int(shape[0]))
  if len(sizes) != 1:
    raise ValueError(f"{name}: leaves disagree on the leading (batch) axis: sizes {sorted(sizes)}")
  return sizes.pop()


def pad_batch(tree, multiple: int, name: str = "tree"):
  """Pad the leading axis of every leaf of ``tree`` to a multiple of ``multiple`` with copies of the last row.

  Host-side (numpy): the padded rows are valid inputs (no zeros that could make a function divide by
  zero or produce NaNs); drop their results with the returned size.

  Returns:
    ``(padded_tree, size)`` with ``size`` the original leading size.

  Raises:
    ValueError: ``multiple`` is not a positive integer; see `batch_size`; an empty batch.
  """
  if not _is_int(multiple) or int(multiple) < 1:
    raise ValueError(f"multiple must be a positive integer, got {multiple!r}")
  n = batch_size(tree, name)
  if n == 0:
    raise ValueError(f"{name}: the batch is empty (leading axis 0); nothing to pad from")
  pad = -n % int(multiple)

  def one(x):
    x = np.asarray(x)
    return x if pad == 0 else np.concatenate([x, np.repeat(x[-1:], pad, 0)])

  return jax.tree.map(one, tree), n


class ShardedBatch(NamedTuple):
  """A pytree whose leading axis is padded and sharded over a mesh axis (`shard_batch`).

  Attributes:
    tree: the placed pytree (`jax.Array` leaves with ``NamedSharding(mesh, P(axis))``).
    size: real items (the leading size before padding).
    pad: padding rows appended (copies of the last item).
  """

  tree: Any
  size: int
  pad: int

  @property
  def padded(self) -> int:
    return self.size + self.pad

  @property
  def mask(self) -> np.ndarray:
    """``(padded,)`` True for real items."""
    return np.arange(self.padded) < self.size


def shard_batch(tree, mesh: Mesh | None = None, axis: str | None = None, multiple: int = 1) -> ShardedBatch:
  """Pad ``tree``'s leading axis to a multiple of ``mesh_size · multiple`` and shard it over ``axis``.

  Args:
    tree: any pytree of arrays sharing a leading batch axis (numpy or JAX).
    mesh: the `Mesh` (default `default_mesh()`).
    axis: the mesh axis (None: the mesh's only axis).
    multiple: items per device the padded size must be a multiple of (fixed call sizes compile once).

  Returns:
    `ShardedBatch` ``(tree, size, pad)``.

  Raises:
    ValueError: see `pad_batch` and `mesh_size`.
  """
  mesh = default_mesh() if mesh is None else mesh
  axis = _check_mesh(mesh, axis)
  if not _is_int(multiple) or int(multiple) < 1:
    raise ValueError(f"multiple must be a positive integer, got {multiple!r}")
  padded, n = pad_batch(tree, mesh_size(mesh, axis) * int(multiple))
  sharding = NamedSharding(mesh, P(axis))
  placed = jax.tree.map(lambda x: jax.device_put(x, sharding), padded)
  return ShardedBatch(placed, n, batch_size(padded) - n)


def replicate(tree, mesh: Mesh | None = None):
  """Place every leaf of ``tree`` on every device of ``mesh`` (``NamedSharding(mesh, P())``)."""
  mesh = default_mesh() if mesh is None else mesh
  if not isinstance(mesh, Mesh):
    raise ValueError(f"mesh must be a jax.sharding.Mesh, got {type(mesh).__name__}")
  sharding = NamedSharding(mesh, P())
  return jax.tree.map(lambda x: jax.device_put(x, sharding), tree)


def unshard(tree, size: int | None = None):
  """Gather every leaf of ``tree`` to the host as numpy, keeping the first ``size`` rows (None: all).

  Arrays that span other processes' devices are gathered with
  `jax.experimental.multihost_utils.process_allgather` (every process must call it then).
  """
  if size is not None and (not _is_int(size) or int(size) < 0):
    raise ValueError(f"size must be a non-negative integer or None, got {size!r}")

  def one(x):
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
      from jax.experimental import multihost_utils  # pylint: disable=import-outside-toplevel

      x = multihost_utils.process_allgather(x, tiled=True)
    x = np.asarray(x)
    return x if size is None else x[:int(size)]

  return jax.tree.map(one, tree)


def _normalise_in_axes(in_axes, n_args: int | None) -> tuple | int:
  if in_axes == 0 or in_axes is None:
    return in_axes
  if isinstance(in_axes, (tuple, list)):
    bad = [a for a in in_axes if a not in (0, None)]
    if bad:
      raise ValueError(f"in_axes entries must be 0 (batched on the leading axis) or None (shared), got {in_axes!r}")
    if n_args is not None and len(in_axes) != n_args:
      raise ValueError(f"in_axes has {len(in_axes)} entries for {n_args} arguments")
    return tuple(in_axes)
  raise ValueError(f"in_axes must be 0, None or a tuple of 0/None per argument, got {in_axes!r}")


def sharded_vmap(fn: Callable, mesh: Mesh | None = None, axis: str | None = None, in_axes=0,
                 sequential: bool = False) -> Callable:
  """``jit(shard_map(vmap(fn)))``: ``fn`` of one item applied to a batch sharded over ``axis`` of ``mesh``.

  Every device applies ``fn`` to its own contiguous block of the batch; nothing is communicated, so the
  result of item ``i`` does not depend on the device count. The batched arguments' leading size must
  be a multiple of the mesh size (use `shard_batch` or `sharded_apply`).

  Args:
    fn: a pure function of one item (positional array/pytree arguments; close over static ones).
    mesh: the `Mesh` (default `default_mesh()`).
    axis: the mesh axis (None: the mesh's only axis).
    in_axes: ``0`` (every argument batched on its leading axis), or a tuple with ``0`` or ``None``
      (shared: replicated on every device) per positional argument.
    sequential: run each device's block with `jax.lax.map` (one item at a time) instead of `vmap` —
      keeps `lax.cond`/`while_loop` branches data-dependent per item (under `vmap` a batched `cond`
      evaluates both branches), at the cost of intra-device batching.

  Returns:
    A jitted callable with ``fn``'s positional arguments whose outputs have the batch as leading axis
    (sharded over ``axis``).

  Raises:
    ValueError: bad ``mesh``/``axis``/``in_axes`` (at construction); a batched argument whose leading
      size is not a multiple of the mesh size (at call).
  """
  if not callable(fn):
    raise ValueError(f"fn must be callable, got {type(fn).__name__}")
  mesh = default_mesh() if mesh is None else mesh
  axis = _check_mesh(mesh, axis)
  in_axes = _normalise_in_axes(in_axes, None)
  ndev = mesh_size(mesh, axis)

  def per_device(*args):
    axes = in_axes if isinstance(in_axes, tuple) else (in_axes,) * len(args)
    if not sequential:
      return jax.vmap(fn, in_axes=axes)(*args)
    batched = [a for a, ax in zip(args, axes) if ax == 0]

    def one(xs):
      it = iter(xs)
      return fn(*[next(it) if ax == 0 else a for a, ax in zip(args, axes)])

    return jax.lax.map(one, batched)

  @functools.lru_cache(maxsize=None)
  def compiled(n_args: int):
    axes = in_axes if isinstance(in_axes, tuple) else (in_axes,) * n_args
    _normalise_in_axes(axes, n_args)
    if all(ax is None for ax in axes):
      raise ValueError("in_axes: at least one argument must be batched (0)")
    specs = tuple(P(axis) if ax == 0 else P() for ax in axes)
    return jax.jit(jax.shard_map(per_device, mesh=mesh, in_specs=specs, out_specs=P(axis), check_vma=False))

  def call(*args):
    axes = in_axes if isinstance(in_axes, tuple) else (in_axes,) * len(args)
    if len(axes) != len(args):
      raise ValueError(f"in_axes has {len(axes)} entries for {len(args)} arguments")
    for k, (a, ax) in enumerate(zip(args, axes)):
      if ax == 0:
        n = batch_size(a, f"argument {k}")
        if n % ndev:
          raise ValueError(f"argument {k}: leading size {n} is not a multiple of the {ndev} devices of mesh axis "
                           f"{axis!r}; pad it (shard_batch / pad_batch)")
    return compiled(len(args))(*args)

  call.mesh = mesh  # type: ignore[attr-defined]
  call.axis = axis  # type: ignore[attr-defined]
  return call


def sharded_apply(fn: Callable, *args, mesh: Mesh | None = None, axis: str | None = None, in_axes=0,
                  sequential: bool = False, multiple: int = 1):
  """Pad, shard, run ``sharded_vmap(fn)`` and gather: ``fn`` over the batch, as numpy without the padding.

  ``fn`` may be a callable made by `sharded_vmap` (reused: it compiles once per input shape) or a plain
  single-item function (wrapped here; pass the same wrapper yourself to avoid re-tracing per call).
  ``multiple`` pads to a multiple of ``mesh_size · multiple`` items (fixed sizes compile once).
  """
  sfn = fn if hasattr(fn, "mesh") and hasattr(fn, "axis") else sharded_vmap(fn, mesh, axis, in_axes, sequential)
  axes = _normalise_in_axes(in_axes, len(args))
  axes = axes if isinstance(axes, tuple) else (axes,) * len(args)
  placed, size = [], None
  for k, (a, ax) in enumerate(zip(args, axes)):
    if ax is None:
      placed.append(a)
      continue
    sb = shard_batch(a, sfn.mesh, sfn.axis, multiple)
    if size is not None and sb.size != size:
      raise ValueError(f"argument {k}: batch size {sb.size} differs from the other batched arguments' {size}")
    size = sb.size
    placed.append(sb.tree)
  if size is None:
    raise ValueError("in_axes: at least one argument must be batched (0)")
  return unshard(sfn(*placed), size)


# ------------------------------------------------------------------------------ multi-process
def is_multiprocess() -> bool:
  """Whether JAX runs as one of several processes (after `initialize_distributed`)."""
  return jax.process_count() > 1


def process_slice(n: int, process_index: int | None = None, process_count: int | None = None) -> range:
  """Global item indices ``0..n-1`` owned by a process: a contiguous, balanced block.

  Process ``p`` of ``c`` owns ``range(p·n // c, (p+1)·n // c)``: the blocks partition ``range(n)``
  (every index owned exactly once) and differ in length by at most one.

  Args:
    n: number of items (scenes, shards, episodes).
    process_index: this process (default `jax.process_index()`).
    process_count: number of processes (default `jax.process_count()`).

  Raises:
    ValueError: ``n < 0``, ``process_count < 1`` or ``process_index`` outside ``0..process_count-1``.
  """
  if not _is_int(n) or int(n) < 0:
    raise ValueError(f"n must be a non-negative integer, got {n!r}")
  count = jax.process_count() if process_count is None else process_count
  index = jax.process_index() if process_index is None else process_index
  if not _is_int(count) or int(count) < 1:
    raise ValueError(f"process_count must be a positive integer, got {count!r}")
  if not _is_int(index) or not 0 <= int(index) < int(count):
    raise ValueError(f"process_index must lie in 0..{int(count) - 1}, got {index!r}")
  n, count, index = int(n), int(count), int(index)
  return range(index * n // count, (index + 1) * n // count)


def _env_int(name: str) -> int | None:
  v = os.environ.get(name)
  if v is None or v == "":
    return None
  try:
    return int(v)
  except ValueError:
    raise ValueError(f"environment variable {name} must be an integer, got {v!r}") from None


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None, local_device_ids: Sequence[int] | None = None,
                           **kwargs) -> bool:
  """Start JAX's multi-process runtime (`jax.distributed.initialize`) when more than one process is asked for.

  Call it first thing in every process, before any JAX computation. Each argument falls back to an
  environment variable: ``JAX_COORDINATOR_ADDRESS`` (``host:port`` of process 0, reachable from every
  host), ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` (``0..num_processes-1``). With
  ``num_processes`` unset or 1 nothing happens (a single-process run), so scripts can call it
  unconditionally. Calling it again after a successful start is a no-op. ``local_device_ids`` (or
  JAX's own ``JAX_LOCAL_DEVICE_IDS``) restricts a process to some local GPUs, e.g. one process per GPU
  when host-side stages dominate. On SLURM / Open MPI / TPU
  pods, pass ``cluster_detection_method`` (forwarded, as are other keyword arguments) to let JAX find
  the values itself.

  Returns:
    True when the distributed runtime is (now) running, False for a single process.

  Raises:
    ValueError: ``num_processes < 1``, ``process_id`` outside ``0..num_processes-1``, a missing
      coordinator address or process id for a multi-process start, or a non-integer environment value.
  """
  from jax._src import distributed as _dist  # pylint: disable=import-outside-toplevel

  if getattr(_dist.global_state, "client", None) is not None:
    return True
  address = coordinator_address or os.environ.get(_ENV_COORDINATOR) or None
  nproc = num_processes if num_processes is not None else _env_int(_ENV_NUM_PROCESSES)
  pid = process_id if process_id is not None else _env_int(_ENV_PROCESS_ID)
  auto = kwargs.get("cluster_detection_method") not in (None, "deactivate")
  if not auto:
    if nproc is None or int(nproc) == 1:
      return False
    if not _is_int(nproc) or int(nproc) < 1:
      raise ValueError(f"num_processes must be a positive integer, got {nproc!r}")
    if not address:
      raise ValueError(f"coordinator_address (or ${_ENV_COORDINATOR}) is required for {nproc} processes")
    if pid is None or not _is_int(pid) or not 0 <= int(pid) < int(nproc):
      raise ValueError(f"process_id (or ${_ENV_PROCESS_ID}) must lie in 0..{int(nproc) - 1}, got {pid!r}")
  jax.distributed.initialize(coordinator_address=address, num_processes=None if nproc is None else int(nproc),
                             process_id=None if pid is None else int(pid), local_device_ids=local_device_ids,
                             **kwargs)
  return True


def barrier(name: str) -> None:
  """Wait until every process reaches ``barrier(name)`` (a no-op for a single process)."""
  if not isinstance(name, str) or not name:
    raise ValueError(f"name must be a non-empty string, got {name!r}")
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils  # pylint: disable=import-outside-toplevel

    multihost_utils.sync_global_devices(name)
