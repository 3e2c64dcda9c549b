"""The co-design loss's rollout terms: states and ``log|det dΦ|``, with a hand-written gradient (no ROS).

`rollout_terms` runs ``x_{i+1} = Φ(x_i; θ)`` for N steps and returns the
states ``x_1..x_N``, ``log|det dΦ(x_i)|`` for ``i = 0..N-1`` and the
per-step resolution check (`step_terms`).  With ``adjoint=True`` it carries
a `jax.custom_vjp`, so ``jax.grad`` of a loss built on it does not
differentiate the rollout scan itself.

Why: the reverse-mode gradient of ``log|det dΦ|`` is second order in the
step.  ``jax.grad`` through the scan transposes a forward-mode Jacobian of
the whole MuJoCo step and (with `jax.checkpoint`) recomputes it: for the
2-link arm an XLA program of 76 000 instructions that took one and a half
minutes to compile.  Here every derivative of one step is taken in forward
mode, and only a small linear recursion runs backwards
(docs/design.md#compile-time-of-the-co-design-loss-issue-15-item-5).

The forward pass (one scan) evaluates, at each state ``x_i`` (ambient
coordinates, ``(n,)``) and parameters ``θ`` (all leaves flattened, ``(P,)``),
the step and its log-determinant with their first derivatives in all
``n + P`` directions::

    Φ_x (n, n), Φ_θ (n, P)           d x_{i+1} / d(x_i, θ)
    f_x (n,),   f_θ (P,)             d log|det dΦ(x_i)| / d(x_i, θ)   (second order in Φ)

(``jax.jacfwd`` of the pair; ``dΦ`` is the tangent-space Jacobian of
`lyap_monitor.lyapunov.step_and_tangent_jacobian`).  The backward pass is
the adjoint recursion of the rollout: with the cotangents ``S̄_i`` of the
states ``x_{i+1}`` and ``ℓ̄_i`` of the log-determinants, ``c_N = 0`` and for
``i = N−1 … 0``::

    a_{i+1} = S̄_i + c_{i+1}                   (the cotangent of x_{i+1})
    c_i     = a_{i+1} Φ_x,i + ℓ̄_i f_x,i
    θ̄      += a_{i+1} Φ_θ,i + ℓ̄_i f_θ,i

and ``x̄_0 = c_0``.  That is the chain rule of the same program, so the
gradient equals ``jax.grad`` through the plain scan to rounding (tested).
The residuals kept between the passes are ``N (n + 1)(n + P)`` numbers (the
arm, N = 2000: 140 000), not the step's XLA temporaries.

A loss built on the adjoint form has no forward-mode derivative
(`jax.custom_vjp` defines none): the ``"forward"`` gradient and plain
evaluations use ``adjoint=False``.
"""
from __future__ import annotations

import functools

import jax
import jax.flatten_util
import jax.numpy as jnp

from lyap_monitor.lyapunov import step_and_tangent_jacobian


def step_terms(system, params, x, check_resolution: bool, min_log_modulus: float):
    """``(x_next (n,), log|det dΦ(x)|, resolved)`` of one step (no derivatives of its own).

    ``resolved``: every eigenvalue μ of ``dΦ(x)`` has ``log|μ| ≥ min_log_modulus``
    and ``Re μ > 0`` (always True unless ``check_resolution``).
    """
    x_next, jac = step_and_tangent_jacobian(lambda y: system.step(y, params), x, system.retract,
                                            system.difference)
    _, logdet = jnp.linalg.slogdet(jac)
    if check_resolution:
        mu = jnp.linalg.eigvals(jax.lax.stop_gradient(jac))
        resolved = jnp.all((jnp.log(jnp.abs(mu)) >= min_log_modulus) & (mu.real > 0))
    else:
        resolved = jnp.array(True)
    return x_next, logdet, resolved


def _scan_terms(system, params, x0, horizon_steps, check_resolution, min_log_modulus):
    def body(x, _):
        x_next, logdet, resolved = step_terms(system, params, x, check_resolution, min_log_modulus)
        return x_next, (x_next, logdet, resolved)
    _, outputs = jax.lax.scan(body, x0, None, length=horizon_steps)
    return outputs


@functools.lru_cache(maxsize=32)
def _rollout_with_adjoint(system, horizon_steps: int, check_resolution: bool, min_log_modulus: float):
    """The `jax.custom_vjp` function ``(params, x0) -> (states, logdets, resolved)`` of these settings."""

    @jax.custom_vjp
    def rollout_fn(params, x0):
        return _scan_terms(system, params, x0, horizon_steps, check_resolution, min_log_modulus)

    def forward(params, x0):
        flat, unravel = jax.flatten_util.ravel_pytree(params)
        n = x0.shape[0]

        def pair(z):  # z = (x, θ): (x_next, logdet), with resolved as aux
            x_next, logdet, resolved = step_terms(system, unravel(z[n:]), z[:n], check_resolution, min_log_modulus)
            return jnp.concatenate([x_next, logdet[None]]), (x_next, logdet, resolved)

        def body(x, _):
            jac, (x_next, logdet, resolved) = jax.jacfwd(pair, has_aux=True)(jnp.concatenate([x, flat]))
            return x_next, ((x_next, logdet, resolved), jac)

        _, (outputs, jacs) = jax.lax.scan(body, x0, None, length=horizon_steps)
        return outputs, (jacs, params)

    def backward(residuals, cotangents):
        jacs, params = residuals  # jacs (N, n + 1, n + P)
        _, unravel = jax.flatten_util.ravel_pytree(params)
        state_bar, logdet_bar, _ = cotangents  # (N, n), (N,), float0
        n = state_bar.shape[1]
        phi_x, phi_theta = jacs[:, :n, :n], jacs[:, :n, n:]
        f_x, f_theta = jacs[:, n, :n], jacs[:, n, n:]

        def body(c_next, inputs):
            s_bar, l_bar, phi_x_i, f_x_i = inputs
            a_next = s_bar + c_next  # cotangent of x_{i+1}
            return a_next @ phi_x_i + l_bar * f_x_i, a_next

        x0_bar, a = jax.lax.scan(body, jnp.zeros(n, state_bar.dtype),
                                 (state_bar, logdet_bar, phi_x, f_x), reverse=True)
        theta_bar = jnp.einsum("in,inp->p", a, phi_theta) + logdet_bar @ f_theta
        return unravel(theta_bar), x0_bar

    rollout_fn.defvjp(forward, backward)
    return rollout_fn


def rollout_terms(system, params, x0, horizon_steps: int, *, check_resolution: bool,
                  min_log_modulus: float, adjoint: bool):
    """States ``x_1..x_N`` ``(N, n)``, ``log|det dΦ(x_i)|`` ``(N,)``, resolved ``(N,)`` bool.

    Resolved (not differentiated; all True unless ``check_resolution``): see
    `step_terms`.  ``adjoint``: the module docstring's reverse-mode gradient
    (every leaf of ``params`` is differentiated; float arrays); otherwise a
    plain scan that JAX differentiates in either mode.
    """
    if adjoint:
        fn = _rollout_with_adjoint(system, int(horizon_steps), bool(check_resolution), float(min_log_modulus))
        return fn(params, x0)
    return _scan_terms(system, params, x0, horizon_steps, check_resolution, min_log_modulus)
