"""The co-design loss's rollout terms (`lyap_monitor.logdet_rollout`) and the one-primal tangent Jacobian.

The hand-written adjoint must be the chain rule of the plain scan: its
gradient is compared with ``jax.grad`` and ``jax.jacfwd`` through the plain
scan to 1e-10 (rounding), on Van der Pol (nonlinear in x and θ) and on a
smooth test map on a floating-base robot's state manifold (quaternion
coordinates, so the ambient-coordinate recursion and the tangent-space
Jacobian are both exercised).  The arm's shipped gradient against central
differences of its loss: test/test_optimize.py.
"""
from __future__ import annotations

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

import lyap_monitor  # noqa: F401  (float64, XLA flags)
from lyap_monitor import logdet_rollout, lyapunov, systems
from lyap_monitor import optimize as opt
from lyap_monitor.systems import mjx_robot

HORIZON = 40


class ManifoldMap:
    """A smooth map ``x ↦ x ⊕ dt·g(x, θ)`` on a robot's state manifold: a ball joint and a hinge.

    State ``x = (qpos (5,), qvel (4,))`` in MuJoCo's layout (a quaternion
    first), tangent dimension 8, with the robots' own ``⊕``/``⊖``
    (`mjx_robot.make_tangent_ops`).  ``g`` mixes every state coordinate
    through ``tanh`` with a fixed random matrix scaled by the parameter ``a``,
    so the map and its log-determinant depend nonlinearly on x and θ.
    Hashes by identity, as `System` does.
    """

    def __init__(self):
        layout = mjx_robot.TangentLayout(nq=5, nv=4, free_qpos=(), free_dof=(), has_clock=False,
                                         ball_qpos=(0,), ball_dof=(0,))
        self.retract, self.difference = mjx_robot.make_tangent_ops(layout)
        self.x0 = jnp.zeros(9).at[0].set(1.0)
        rng = np.random.default_rng(3)
        self.mix = jnp.asarray(rng.normal(size=(8, 9)) / np.sqrt(8))
        self.offset = jnp.asarray(rng.normal(size=8))
        self.params = {"a": jnp.asarray(0.7), "b": jnp.asarray([0.3, -0.2])}

    def step(self, x, params):
        drive = params["a"] * jnp.tanh(self.mix @ x + self.offset)
        drive = drive.at[:2].add(params["b"] * jnp.sin(x[:2]))
        return self.retract(x, 0.05 * drive)


def _loss(system, params, x0, adjoint):
    states, logdets, resolved = logdet_rollout.rollout_terms(
        system, params, x0, HORIZON, check_resolution=True, min_log_modulus=opt.MIN_LOG_MODULUS,
        adjoint=adjoint)
    weights = jnp.linspace(0.5, 1.5, states.shape[1])
    return jnp.mean(jnp.sin(states) @ weights) + 0.3 * jnp.mean(logdets ** 2), resolved


@pytest.mark.parametrize("which", ["vanderpol", "manifold"])
def test_adjoint_gradient_is_the_chain_rule_of_the_scan(which):
    """The adjoint's d loss / d(θ, x0) = jax.grad through the plain scan, to 1e-10 (and jax.jacfwd on Van der Pol)."""
    if which == "vanderpol":
        system = systems.get("vanderpol")
        params = {"mu": jnp.asarray(2.0)}
        x0 = jnp.asarray([1.2, -0.4])
    else:
        system = ManifoldMap()
        params, x0 = system.params, system.x0
    gradients = {mode: jax.jit(jax.grad(lambda p, x, m=mode: _loss(system, p, x, m == "adjoint")[0],
                                        argnums=(0, 1)))(params, x0)
                 for mode in ("adjoint", "plain")}
    if which == "vanderpol":
        gradients["forward"] = jax.jit(jax.jacfwd(lambda p, x: _loss(system, p, x, False)[0], argnums=(0, 1)))(
            params, x0)
    flat = {mode: jax.flatten_util.ravel_pytree(g)[0] for mode, g in gradients.items()}
    assert float(jnp.max(jnp.abs(flat["plain"]))) > 1e-3  # the comparison is not of zeros
    for mode in flat:
        np.testing.assert_allclose(flat[mode], flat["plain"], rtol=1e-10, atol=1e-12, err_msg=mode)


def test_step_and_tangent_jacobian_is_the_definition():
    """On the quaternion manifold: Φ(x), dΦ(x) and the derivatives of dΦ along the manifold and in θ.

    They equal those of the definition ``d/dδ [Φ(x ⊕ δ) ⊖ Φ(x)]``.  (Off the
    manifold, along a quaternion's norm, the two extensions differ, since
    ``x ⊕ 0`` normalises; states and their θ-derivatives never leave it.)
    """
    system = ManifoldMap()
    x = system.retract(system.x0, 0.3 * jnp.sin(jnp.arange(8.0) + 1.0))

    def definition(y, params):
        step = lambda z: system.step(z, params)  # noqa: E731
        return jax.jacfwd(lambda delta: system.difference(step(system.retract(y, delta)), step(y)))(jnp.zeros(8))

    def one_primal(y, params):
        return lyapunov.step_and_tangent_jacobian(lambda z: system.step(z, params), y, system.retract,
                                                  system.difference)

    x_next, jac = jax.jit(one_primal)(x, system.params)
    np.testing.assert_allclose(x_next, system.step(x, system.params), rtol=0, atol=1e-15)
    np.testing.assert_allclose(jac, jax.jit(definition)(x, system.params), rtol=1e-12, atol=1e-14)
    # derivatives along the manifold (x ⊕ e) and in θ, in one program per form
    derivatives = {name: jax.jit(jax.jacfwd(lambda e, p, f=f: f(system.retract(x, e), p), argnums=(0, 1)))(
                       jnp.zeros(8), system.params)
                   for name, f in (("definition", definition), ("one primal", lambda y, p: one_primal(y, p)[1]))}
    flat = {name: jax.flatten_util.ravel_pytree(d)[0] for name, d in derivatives.items()}
    assert float(jnp.max(jnp.abs(flat["definition"]))) > 1e-3
    np.testing.assert_allclose(flat["one primal"], flat["definition"], rtol=1e-10, atol=1e-12)
