"""Why float64: the QR spectrum of the Lorenz system in float32 and in float64.

Lorenz (σ = 10, ρ = 28, β = 8/3), classical RK4 with dt = 0.01 s, from
(1, 1, 1); QR (Benettin) over 100 000 steps, the first 10 000 discarded.
Each precision runs in a fresh interpreter (``jax_enable_x64`` is process-wide
and ``import lyap_monitor`` turns it on, so this script does not import the
package).  Prints λ [1/s] and the sum for both; see docs/design.md#float64.

    .venv/bin/python bench/precision.py
"""
from __future__ import annotations

import subprocess
import sys

STEPS, TRANSIENT, DT = 100_000, 10_000, 0.01

CHILD = f"""
import sys
import jax
import jax.numpy as jnp
if sys.argv[1] == "float64":
    jax.config.update("jax_enable_x64", True)
dtype = getattr(jnp, sys.argv[1])
dt = {DT}

def rhs(x):
    return jnp.stack([10 * (x[1] - x[0]), x[0] * (28 - x[2]) - x[1], x[0] * x[1] - 8 / 3 * x[2]])

def step(x):
    k1 = rhs(x); k2 = rhs(x + 0.5 * dt * k1); k3 = rhs(x + 0.5 * dt * k2); k4 = rhs(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

@jax.jit
def log_r(x0, q0):
    def body(carry, _):
        x, q = carry
        q, r = jnp.linalg.qr(jax.jacfwd(step)(x) @ q)
        sign = jnp.sign(jnp.diag(r))
        return (step(x), q * sign), jnp.log(jnp.abs(jnp.diag(r)))
    return jax.lax.scan(body, (x0, q0), None, length={STEPS})[1]

rows = log_r(jnp.ones(3, dtype), jnp.eye(3, dtype=dtype))
lam = rows[{TRANSIENT}:].mean(axis=0) / dt
print(" ".join(f"{{v:.6g}}" for v in lam), f"{{float(lam.sum()):.6g}}")
"""


def main() -> int:
    print(f"Lorenz, RK4 dt = {DT} s, QR over {STEPS} steps after {TRANSIENT}: exponents [1/s] and sum")
    for precision in ("float32", "float64"):
        out = subprocess.run([sys.executable, "-c", CHILD, precision], capture_output=True, text=True, check=True)
        print(f"{precision}: {out.stdout.strip()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
