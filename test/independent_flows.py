"""Independent references for the plain systems, written with scipy and numpy only (no ``lyap_monitor`` code).

Van der Pol: `euler_vanderpol_qr` is the package's explicit-Euler map rewritten in numpy with its analytic
Jacobian and a plain QR loop; on the limit cycle of a planar autonomous flow one exponent is 0 and the other is the cycle's
mean divergence, λ₂ = (1/T)∮ μ(1 − q²) dt (Liouville: the two sum to the mean divergence).  The cycle is
found by integrating the ODE with a tight-tolerance Runge–Kutta (DOP853) past its transient; the period
is the time between two upward zero crossings of q.
"""
from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp


def vanderpol_cycle_exponents(mu: float, transient_s: float = 30.0) -> tuple[float, float, float]:
    """``(λ₁, λ₂, T)`` [1/s, 1/s, s] of the Van der Pol limit cycle q̈ − μ(1 − q²)q̇ + q = 0."""
    def rhs(_, y):
        q, v = y[:2]
        return [v, mu * (1.0 - q * q) * v - q, mu * (1.0 - q * q)]  # third: the running divergence integral

    def upward(_, y):
        return y[0]
    upward.direction = 1.0
    warm = solve_ivp(rhs, (0.0, transient_s), [1.0, 0.0, 0.0], method="DOP853", rtol=1e-11, atol=1e-12)
    start = np.array([*warm.y[:2, -1], 0.0])
    run = solve_ivp(rhs, (0.0, 2.0 * transient_s), start, method="DOP853", rtol=1e-11, atol=1e-12,
                    events=upward)
    times, states = run.t_events[0], run.y_events[0]
    t0, t1 = times[0], times[-1]  # whole periods between the first and the last upward crossing
    n_periods = len(times) - 1
    mean_divergence = (states[-1][2] - states[0][2]) / (t1 - t0)
    return 0.0, float(mean_divergence), float((t1 - t0) / n_periods)


def euler_vanderpol_qr(mu: float, dt: float, n: int, transient: int = 0) -> np.ndarray:
    """Exponents [1/s], descending, of the explicit-Euler Van der Pol map (q, v) -> (q + dt v,
    v + dt(μ(1 − q²)v − q)) from (1, 0): QR over ``n`` steps after ``transient`` (the basis carried through)."""
    q, v, basis, logs = 1.0, 0.0, np.eye(2), np.zeros(2)
    for i in range(transient + n):
        jac = np.array([[1.0, dt], [dt * (-2.0 * mu * q * v - 1.0), 1.0 + dt * mu * (1.0 - q * q)]])
        basis, r = np.linalg.qr(jac @ basis)
        if i >= transient:
            logs += np.log(np.abs(np.diag(r)))
        q, v = q + dt * v, v + dt * (mu * (1.0 - q * q) * v - q)
    return np.sort(logs)[::-1] / (n * dt)
