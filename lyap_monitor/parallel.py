"""Batch work spread over every visible device with JAX's own sharding (no ROS).

The batch paths (gain sweeps, multi-start spectra, multi-start optimisation
losses) map a per-example function over a leading batch axis.  `map_batched`
shards that axis over a 1-D device mesh (``jax.sharding.Mesh`` with axis
``"batch"``) and runs each device's shard with ``jax.shard_map``; it runs
unchanged on one CPU, one GPU, N GPUs, or several hosts.

* Inside a shard the examples run either vectorised (``inner="vmap"``, the
  natural choice on GPUs) or one after another (``inner="map"``, ``lax.map``).
  `resolve_batch` is the one rule for ``"auto"``, used by every batched path
  of the package: ``"map"`` for work on contact models on the CPU, where a
  ``vmap`` of ``jacfwd(mjx.step)`` stalls (docs/design.md#vmap-or-laxmap),
  ``"vmap"`` otherwise.  `vmap_or_map` applies the resolved mode without sharding.
* The batch is padded (by repeating its last example) to a multiple of the
  device count and the padding is cut off the result, so any batch size works.
* Several hosts: call `initialize_distributed` once per process before any
  other JAX call; `jax.devices()` then lists every host's devices and the mesh
  spans them all (see the README, "Several GPUs and hosts").

To test on a CPU with several devices:
``XLA_FLAGS=--xla_force_host_platform_device_count=4``.
"""
from __future__ import annotations

import functools
import os
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from lyap_monitor.errors import UserError

BATCH_AXIS = "batch"
BATCH_MODES = ("auto", "vmap", "map")


def batch_mesh(devices=None) -> Mesh:
    """1-D mesh over ``devices`` (default: all devices of all processes)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (BATCH_AXIS,))


def resolve_batch(batch: str, *, contacts: bool = True, platform: str | None = None) -> str:
    """``"vmap"`` or ``"map"`` for a batch mode; ``"auto"``: ``"map"`` iff contacts on the CPU.

    Args:
      batch: ``"auto"``, ``"vmap"`` or ``"map"``.
      contacts: whether the batched work steps a contact model; ``True`` when
        the caller cannot tell (the safe choice on the CPU).
      platform: the devices' platform (default: ``jax.default_backend()``).
    """
    if batch not in BATCH_MODES:
        raise ValueError(f"batch mode must be one of {BATCH_MODES}; got {batch!r}")
    if batch != "auto":
        return batch
    platform = jax.default_backend() if platform is None else platform
    return "map" if contacts and platform == "cpu" else "vmap"


def vmap_or_map(fn: Callable, xs, batch: str):
    """``fn`` over the leading axis of the pytree ``xs`` on one device: ``jax.vmap`` or ``jax.lax.map``.

    ``batch`` is resolved by `resolve_batch` (contacts assumed).  Traceable;
    not sharded (for work inside an already sharded function).  A batch of
    one calls ``fn`` once, with no batching transformation to trace through
    (the co-design loss of one start traces in half the time,
    docs/design.md#compile-time-of-the-co-design-loss-issue-15-item-5).
    """
    mode = resolve_batch(batch)
    if _batch_size((xs,)) == 1:
        return jax.tree.map(lambda a: a[None], fn(jax.tree.map(lambda a: a[0], xs)))
    return jax.vmap(fn)(xs) if mode == "vmap" else jax.lax.map(fn, xs)


def _resolve_inner(inner: str, mesh: Mesh) -> str:
    return resolve_batch(inner, platform=mesh.devices.flat[0].platform)


def _pad(x: jax.Array, n_padded: int) -> jax.Array:
    n = x.shape[0]
    if n == n_padded:
        return x
    return jnp.concatenate([x, jnp.repeat(x[-1:], n_padded - n, axis=0)], axis=0)


def _batch_size(batched) -> int:
    leaves = jax.tree.leaves(batched)
    if not leaves:
        raise ValueError("a batched map needs at least one batched argument")
    n = int(leaves[0].shape[0])
    if n == 0 or any(int(leaf.shape[0]) != n for leaf in leaves):
        raise ValueError(f"batched arguments need the same non-zero leading size; got "
                         f"{[tuple(np.shape(leaf)) for leaf in leaves]}")
    return n


def sharded_map(fn: Callable, *batched, shared: tuple = (), mesh: Mesh | None = None,
                inner: str = "auto"):
    """Traceable ``[fn(*shared, *example) for example in zip(*batched)]``, sharded over ``mesh``.

    Usable inside ``jit``, ``grad`` and ``jacfwd`` (the optimizer's multi-start
    loss uses it): the batch is padded to a multiple of the device count, each
    device maps ``fn`` over its shard (``inner``: ``"vmap"``, ``"map"`` or
    ``"auto"``, see the module docstring), and the padding is cut off.
    Values that every example needs (parameters) go in ``shared`` and are
    replicated; ``fn`` must not close over traced values of an enclosing
    transformation (shard_map cannot differentiate through such closures).

    Returns:
      ``fn``'s output pytree with a leading axis of the batch size.
    """
    mesh = batch_mesh() if mesh is None else mesh
    inner = _resolve_inner(inner, mesh)
    n = _batch_size(batched)
    n_padded = -(-n // mesh.size) * mesh.size
    padded = jax.tree.map(lambda a: _pad(jnp.asarray(a), n_padded), batched)
    spec = PartitionSpec(BATCH_AXIS)

    n_shared = len(shared)

    def shard(*args):
        common, examples = args[:n_shared], args[n_shared:]
        return vmap_or_map(lambda e: fn(*common, *e), examples, inner)

    # Examples are independent: no collective, so the varying-axis check adds nothing.
    in_specs = (PartitionSpec(),) * n_shared + (spec,) * len(batched)
    out = jax.shard_map(shard, mesh=mesh, in_specs=in_specs, out_specs=spec,
                        check_vma=False)(*shared, *padded)
    return jax.tree.map(lambda a: a[:n], out)


@functools.lru_cache(maxsize=64)
def _compiled(fn: Callable, mesh: Mesh, inner: str) -> Callable:
    return jax.jit(lambda *args: sharded_map(fn, *args, mesh=mesh, inner=inner))


def map_batched(fn: Callable, *batched, mesh: Mesh | None = None, inner: str = "auto"):
    """`sharded_map` compiled once per ``(fn, mesh, inner)``: the entry point for host code.

    Args:
      fn: pure JAX function of one example (each argument without the batch
        axis) returning a pytree of arrays.  It is a static argument: the same
        function object reuses the compilation.
      *batched: arrays (or pytrees of arrays) with the same leading batch size B.
      mesh: device mesh from `batch_mesh` (default: all devices).
      inner: ``"vmap"``, ``"map"`` or ``"auto"`` (see the module docstring).

    Returns:
      ``fn``'s output pytree with a leading axis of size B (jax arrays).
    """
    mesh = batch_mesh() if mesh is None else mesh
    return _compiled(fn, mesh, _resolve_inner(inner, mesh))(*batched)


def initialize_distributed() -> bool:
    """Join a multi-process JAX run when the environment asks for one.

    Reads ``LYAP_COORDINATOR`` (``host:port`` of process 0),
    ``LYAP_NUM_PROCESSES`` and ``LYAP_PROCESS_ID``; with none of them set but
    ``LYAP_DISTRIBUTED=auto`` it lets JAX detect the cluster (Slurm, Open MPI,
    ...).  Returns True when ``jax.distributed.initialize`` was called.

    Raises:
      UserError: ``LYAP_COORDINATOR`` without integer ``LYAP_NUM_PROCESSES`` and ``LYAP_PROCESS_ID``.
    """
    coordinator = os.environ.get("LYAP_COORDINATOR")
    if coordinator:
        try:
            num_processes = int(os.environ["LYAP_NUM_PROCESSES"])
            process_id = int(os.environ["LYAP_PROCESS_ID"])
        except (KeyError, ValueError):
            raise UserError("LYAP_COORDINATOR needs integer LYAP_NUM_PROCESSES and LYAP_PROCESS_ID") from None
        jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)
        return True
    if os.environ.get("LYAP_DISTRIBUTED") == "auto":
        jax.distributed.initialize()
        return True
    return False
