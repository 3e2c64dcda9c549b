"""The controller's part of a closed-loop Jacobian: its tangent derivatives by JAX and the augmented composition.

With the plant's period ``(M, N) = (∂x_p'/∂x_p, ∂x_p'/∂ctrl)`` from MuJoCo C
and a law ``ctrl, c' = law(x_p, c)`` of controller state ``c`` (nc,), the
closed loop's tangent map on ``(x_p, c)`` is
``[[M + N ∂ctrl/∂x_p, N ∂ctrl/∂c], [∂c'/∂x_p, ∂c'/∂c]]``; without controller
state it is ``M + N ∂ctrl/∂x``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def controller_terms(system, x, params):
    """``(ctrl (nu,), ∂ctrl/∂δ (nu, d), c' (nc,), ∂c'/∂δ (nc, d))`` at the state ``x`` (state_dim,), exact
    (forward mode).

    ``δ`` is the closed loop's tangent vector (d = ``system.tangent_dim``, the
    controller state's directions last); ``c'`` is the controller's state after the period.
    """
    robot = system.robot
    zero = jnp.zeros(system.tangent_dim)
    ctrl = lambda delta: robot.controller(system.retract(x, delta), params)  # noqa: E731
    if robot.next_state is None:
        return ctrl(zero), jax.jacfwd(ctrl)(zero), jnp.zeros(0), jnp.zeros((0, system.tangent_dim))
    after = lambda delta: robot.next_state(system.retract(x, delta), params)  # noqa: E731
    return ctrl(zero), jax.jacfwd(ctrl)(zero), after(zero), jax.jacfwd(after)(zero)


def compose(m: np.ndarray, n: np.ndarray, dctrl: np.ndarray, dnext: np.ndarray) -> np.ndarray:
    """The closed loop's dΦ (..., d, d) from the plant's ``M (..., p, p)``, ``N (..., p, nu)`` and the
    controller's ``∂ctrl/∂δ (..., nu, d)``, ``∂c'/∂δ (..., nc, d)`` (`controller_terms`), ``d = p + nc``
    (module docstring); leading batch axes broadcast."""
    top = n @ dctrl
    if dnext.shape[-2] == 0:
        return m + top
    top[..., :m.shape[-1]] += m
    return np.concatenate([top, dnext], axis=-2)
