"""Batch work spread over every visible device with JAX's own sharding (no ROS).

The batch paths (gain sweeps, multi-start spectra, multi-start optimisation
losses) map a per-example function over a leading batch axis.  `map_batched`
shards that axis over a 1-D device mesh (``jax.sharding.Mesh`` with axis
``"batch"``) and runs each device's shard with ``jax.shard_map``; it runs
unchanged on one CPU, one GPU, N GPUs, or several hosts.

* Inside a shard the examples run either vectorised (``inner="vmap"``, the
  natural choice on GPUs) or one after another (``inner="map"``, ``lax.map``):
  on this project's CPUs a ``vmap`` of ``jacfwd(mjx.step)`` over contact
  models was seen to deadlock, while ``lax.map`` works.  ``inner="auto"``
  picks ``"vmap"`` on accelerators and ``"map"`` on the CPU.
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
from jax.sharding import Mesh, NamedSharding, PartitionSpec

BATCH_AXIS = "batch"
INNER_MODES = ("auto", "vmap", "map")


def batch_mesh(devices=None) -> Mesh:
    """1-D mesh over ``devices`` (default: all devices of all processes)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (BATCH_AXIS,))


def _resolve_inner(inner: str, mesh: Mesh) -> str:
    if inner not in INNER_MODES:
        raise ValueError(f"inner must be one of {INNER_MODES}; got {inner!r}")
    if inner != "auto":
        return inner
    return "map" if mesh.devices.flat[0].platform == "cpu" else "vmap"


@functools.lru_cache(maxsize=64)
def _compiled(fn: Callable, mesh: Mesh, inner: str, n_args: int) -> Callable:
    spec = PartitionSpec(BATCH_AXIS)

    def shard(*args):
        if inner == "vmap":
            return jax.vmap(fn)(*args)
        return jax.lax.map(lambda a: fn(*a), args)

    # Examples are independent: no collective, so the varying-axis check adds nothing.
    mapped = jax.shard_map(shard, mesh=mesh, in_specs=(spec,) * n_args, out_specs=spec, check_vma=False)
    return jax.jit(mapped)


def _pad(x: jax.Array, n_padded: int) -> jax.Array:
    n = x.shape[0]
    if n == n_padded:
        return x
    return jnp.concatenate([x, jnp.repeat(x[-1:], n_padded - n, axis=0)], axis=0)


def map_batched(fn: Callable, *batched, mesh: Mesh | None = None, inner: str = "auto"):
    """``[fn(*example) for example in zip(*batched)]``, stacked, sharded over devices.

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
    inner = _resolve_inner(inner, mesh)
    leaves = jax.tree.leaves(batched)
    if not leaves:
        raise ValueError("map_batched needs at least one batched argument")
    n = int(leaves[0].shape[0])
    if n == 0 or any(int(leaf.shape[0]) != n for leaf in leaves):
        raise ValueError(f"batched arguments need the same non-zero leading size; got "
                         f"{[tuple(np.shape(leaf)) for leaf in leaves]}")
    n_padded = -(-n // mesh.size) * mesh.size
    sharding = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
    padded = jax.tree.map(lambda a: jax.device_put(_pad(jnp.asarray(a), n_padded), sharding), batched)
    out = _compiled(fn, mesh, inner, len(batched))(*padded)
    return jax.tree.map(lambda a: a[:n], out)


def initialize_distributed() -> bool:
    """Join a multi-process JAX run when the environment asks for one.

    Reads ``LYAP_COORDINATOR`` (``host:port`` of process 0),
    ``LYAP_NUM_PROCESSES`` and ``LYAP_PROCESS_ID``; with none of them set but
    ``LYAP_DISTRIBUTED=auto`` it lets JAX detect the cluster (Slurm, Open MPI,
    ...).  Returns True when ``jax.distributed.initialize`` was called.
    """
    coordinator = os.environ.get("LYAP_COORDINATOR")
    if coordinator:
        try:
            num_processes = int(os.environ["LYAP_NUM_PROCESSES"])
            process_id = int(os.environ["LYAP_PROCESS_ID"])
        except (KeyError, ValueError):
            raise ValueError("LYAP_COORDINATOR needs integer LYAP_NUM_PROCESSES and LYAP_PROCESS_ID") from None
        jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)
        return True
    if os.environ.get("LYAP_DISTRIBUTED") == "auto":
        jax.distributed.initialize()
        return True
    return False
