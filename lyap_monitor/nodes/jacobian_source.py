"""Batched tangent-space Jacobians for the monitor: ``(states, θ) -> (J, finite)``.

* ``"mjx"``: ``jax.jit`` of ``lax.map`` over the states of
  `lyap_monitor.lyapunov.tangent_jacobian` of ``System.step`` (the map the
  simulator steps).  θ is a traced argument, so new values never recompile;
  ``lax.map`` rather than ``vmap`` because a vmapped ``jacfwd`` of a contact
  model stalls on the CPU (GUIDE §2).
* ``"fd"``: MuJoCo C finite differences from `lyap_monitor.jacobians`.

Both return ``J`` of shape ``(n, d, d)`` (numpy, d = ``tangent_dim``) and a
boolean mask ``(n,)`` of the Jacobians whose entries are all finite; the
estimator excludes the others and counts them.
"""
from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from lyap_monitor import lyapunov, systems

JacobianFn = Callable[[np.ndarray, dict], tuple[np.ndarray, np.ndarray]]


def _mjx(system: systems.System) -> JacobianFn:
    @jax.jit
    def batch(states, theta):
        def one(x):
            return lyapunov.tangent_jacobian(functools.partial(system.step, params=theta), x,
                                             system.retract, system.difference)
        return jax.lax.map(one, states)

    def fn(states, theta):
        jacs = np.asarray(batch(jnp.asarray(states), {k: jnp.asarray(v) for k, v in theta.items()}))
        return jacs, np.isfinite(jacs).all(axis=(1, 2))
    return fn


def _fd(system: systems.System) -> JacobianFn:
    from lyap_monitor import jacobians  # MuJoCo C backend, owned by the robots module

    inner = jacobians.make_jacobian_fn(system, backend="fd")

    def fn(states, theta):
        out = inner(np.asarray(states), theta)
        jacs = np.asarray(out[0] if isinstance(out, tuple) else out)
        return jacs, np.isfinite(jacs).all(axis=(1, 2))
    return fn


def make_jacobian_fn(system: systems.System, backend: str) -> JacobianFn:
    """Jacobian function for ``backend`` in ``("mjx", "fd")`` (see the module docstring)."""
    if backend == "mjx":
        return _mjx(system)
    if backend == "fd":
        return _fd(system)
    raise ValueError(f"backend must be 'mjx' or 'fd'; got {backend!r}")
