"""Plain-JAX reference systems with known Lyapunov exponents.

Each factory returns a `System` whose ``step(x, params)`` is a pure JAX map.

| system      | map                                   | dt      | reference exponents            |
|-------------|---------------------------------------|---------|--------------------------------|
| vanderpol   | explicit Euler, μ=2 (the paper's)     | 1e-3 s  | ≈ (0, −2.37) s⁻¹               |
| lorenz      | RK4, σ=10, ρ=28, β=8/3                | 0.01 s  | (0.9056, 0, −14.5723) s⁻¹      |
| logistic    | x → r x (1 − x), r=4                  | 1 step  | ln 2 per step                  |
| oscillator  | exact flow of ẍ + 2ζωẋ + ω²x = 0      | 0.01 s  | (−ζω, −ζω) s⁻¹ (underdamped)   |

vanderpol and oscillator carry the optimisation task `REGULATION`: the
time-averaged squared state norm ``mean_i |x_i|²`` (regulation to the
origin), default ``w = 0.1`` s, random starts within ±0.5 of x0.
"""
from __future__ import annotations

import jax.numpy as jnp
import jax.scipy.linalg
import numpy as np

from lyap_monitor.systems.base import ParamSpec, System, Task


def _scalar(value: float) -> np.ndarray:
    return np.asarray(value, dtype=np.float64)


def regulation_cost(x0, states, params, dt):
    """``(mean_i |x_i|², {})`` of ``states (N, n)``: regulation to the origin."""
    return jnp.mean(jnp.sum(states ** 2, axis=1)), {}


REGULATION = Task(
    cost=regulation_cost, description="time-averaged squared state norm |x|^2 (regulation to the origin)",
    robustness_weight=0.1, start_spread=np.full(2, 0.5), gradient="reverse", iterations=30, learning_rate=0.1)


def vanderpol_step(x, params, dt: float = 1e-3):
    """Explicit Euler step of q̈ − μ(1 − q²)q̇ + q = 0; ``x = (q, q̇)``."""
    q, v = x[0], x[1]
    acc = params["mu"] * (1.0 - q * q) * v - q
    return jnp.stack([q + dt * v, v + dt * acc])


def vanderpol() -> System:
    """Van der Pol oscillator, μ=2, Euler with dt=1e-3 s, 100 s (the paper's setting)."""
    return System(
        name="vanderpol",
        summary="Van der Pol oscillator (mu=2), explicit Euler, dt=1e-3 s",
        dt=1e-3,
        step=vanderpol_step,
        x0=np.array([1.0, 0.0]),
        params={"mu": _scalar(2.0)},
        param_specs={"mu": ParamSpec((), 0.0, 100.0, "1", "nonlinear damping coefficient")},
        tangent_dim=2,
        default_steps=100_000,
        state_labels=("q", "qdot"),
        task=REGULATION,
    )


def _lorenz_rhs(x, params):
    sigma, rho, beta = params["sigma"], params["rho"], params["beta"]
    return jnp.stack([
        sigma * (x[1] - x[0]),
        x[0] * (rho - x[2]) - x[1],
        x[0] * x[1] - beta * x[2],
    ])


def lorenz_step(x, params, dt: float = 0.01):
    """Classical RK4 step of the Lorenz system; ``x = (x, y, z)``."""
    k1 = _lorenz_rhs(x, params)
    k2 = _lorenz_rhs(x + 0.5 * dt * k1, params)
    k3 = _lorenz_rhs(x + 0.5 * dt * k2, params)
    k4 = _lorenz_rhs(x + dt * k3, params)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def lorenz() -> System:
    """Lorenz system σ=10, ρ=28, β=8/3, RK4 with dt=0.01 s, T=1000 s after 100 s of transient."""
    return System(
        name="lorenz",
        summary="Lorenz system (10, 28, 8/3), RK4, dt=0.01 s",
        dt=0.01,
        step=lorenz_step,
        x0=np.array([1.0, 1.0, 1.0]),
        params={"sigma": _scalar(10.0), "rho": _scalar(28.0), "beta": _scalar(8.0 / 3.0)},
        param_specs={
            "sigma": ParamSpec((), 0.0, 1e3, "1", "Prandtl number"),
            "rho": ParamSpec((), 0.0, 1e3, "1", "Rayleigh number"),
            "beta": ParamSpec((), 0.0, 1e3, "1", "geometric factor"),
        },
        tangent_dim=3,
        default_steps=100_000,
        default_transient=10_000,
        state_labels=("x", "y", "z"),
    )


def logistic_step(x, params):
    """Logistic map ``x -> r x (1 - x)``; ``x`` has shape (1,)."""
    return params["r"] * x * (1.0 - x)


def logistic() -> System:
    """Logistic map at r=4 (λ = ln 2 per step); dt = 1 'second' per step."""
    return System(
        name="logistic",
        summary="logistic map x -> r x (1 - x), r=4 (per step: dt=1)",
        dt=1.0,
        step=logistic_step,
        x0=np.array([0.3]),
        params={"r": _scalar(4.0)},
        param_specs={"r": ParamSpec((), 0.0, 4.0, "1", "growth rate")},
        tangent_dim=1,
        default_steps=100_000,
        default_transient=1_000,
        state_labels=("x",),
    )


def oscillator_matrix(params) -> jnp.ndarray:
    """Continuous-time matrix A of ẋ = A x for ẍ + 2ζωẋ + ω²x = 0, ``x = (q, q̇)``."""
    omega, zeta = params["omega"], params["zeta"]
    return jnp.array([[0.0, 1.0], [-omega**2, -2.0 * zeta * omega]])


def oscillator_step(x, params, dt: float = 0.01):
    """Exact flow ``expm(A dt) x`` of the damped oscillator."""
    return jax.scipy.linalg.expm(oscillator_matrix(params) * dt) @ x


def damped_oscillator() -> System:
    """ẍ + 0.4ẋ + 4x = 0 (ω=2, ζ=0.1): exponents (−0.2, −0.2) s⁻¹ exactly."""
    return System(
        name="oscillator",
        summary="damped linear oscillator (omega=2, zeta=0.1), exact flow, dt=0.01 s",
        dt=0.01,
        step=oscillator_step,
        x0=np.array([1.0, 0.0]),
        params={"omega": _scalar(2.0), "zeta": _scalar(0.1)},
        param_specs={
            "omega": ParamSpec((), 0.0, 1e3, "rad/s", "natural frequency"),
            "zeta": ParamSpec((), 0.0, 0.999, "1", "damping ratio (underdamped)"),
        },
        tangent_dim=2,
        default_steps=100_000,
        state_labels=("q", "qdot"),
        task=REGULATION,
    )
