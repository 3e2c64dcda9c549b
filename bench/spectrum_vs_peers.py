"""Lorenz spectrum: lyap_monitor against lyapax and pynamicalsys (accuracy and time).

Setting: σ=10, ρ=28, β=8/3, RK4 with h = 0.01, transient 100 s, then T = 1000 s
(100 000 steps), full spectrum, x0 = (1, 1, 1).  Reference: Sprott (2003),
(0.9056, 0, −14.5723) s⁻¹, and the exact sum −(σ + 1 + β) = −13.6667 s⁻¹.

Cold time = first call in a fresh Python process (imports excluded, JIT/Numba
compilation included); warm time = min/median of later calls in that process.

    .venv/bin/pip install -e ".[bench]"
    .venv/bin/python bench/spectrum_vs_peers.py [--repeats 3] [--out docs/bench_spectrum.md]
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time

import numpy as np

REFERENCE = np.array([0.9056, 0.0, -14.5723])
EXACT_SUM = -(10.0 + 1.0 + 8.0 / 3.0)
H, T_TRANSIENT, T_TOTAL = 0.01, 100.0, 1000.0
N_TRANSIENT, N_STEPS = int(T_TRANSIENT / H), int(T_TOTAL / H)
TOOLS = ("lyap_monitor", "lyapax", "pynamicalsys")


def run_lyap_monitor():
    from lyap_monitor import lyapunov, systems
    s = systems.get("lorenz")
    params = dict(s.params)
    return lambda: lyapunov.lyapunov_spectrum(
        s.step, s.x0, N_STEPS, dt=H, transient_steps=N_TRANSIENT, params=params).exponents


def run_lyapax():
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import lyapax

    from lyap_monitor.systems.plain import lorenz_step
    params = {"sigma": 10.0, "rho": 28.0, "beta": 8.0 / 3.0}

    def step(x):
        return lorenz_step(x, params, H)
    return lambda: np.asarray(lyapax.lyapunov_spectrum(
        step, jnp.array([1.0, 1.0, 1.0]), dt=H, n_steps=N_STEPS, t_transient=T_TRANSIENT).exponents)


def run_pynamicalsys():
    from pynamicalsys import ContinuousDynamicalSystem
    ds = ContinuousDynamicalSystem(model="lorenz system")
    ds.integrator("rk4", time_step=H)
    return lambda: np.sort(np.asarray(ds.lyapunov(
        [1.0, 1.0, 1.0], T_TOTAL + T_TRANSIENT, parameters=[10.0, 28.0, 8.0 / 3.0],
        transient_time=T_TRANSIENT)))[::-1]


def measure(tool: str, repeats: int) -> dict:
    """Run inside a fresh process: cold call, then ``repeats`` warm calls."""
    fn = {"lyap_monitor": run_lyap_monitor, "lyapax": run_lyapax, "pynamicalsys": run_pynamicalsys}[tool]()
    t0 = time.perf_counter()
    exponents = np.asarray(fn(), dtype=float)
    cold = time.perf_counter() - t0
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        warm.append(time.perf_counter() - t0)
    return {"tool": tool, "exponents": exponents.tolist(), "cold_s": cold,
            "warm_min_s": min(warm), "warm_median_s": float(np.median(warm))}


def version(tool: str) -> str:
    from importlib.metadata import version as v
    return v(tool.replace("_", "-") if tool != "lyap_monitor" else "lyap_monitor")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default="docs/bench_spectrum.md")
    parser.add_argument("--child", choices=TOOLS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args.child, args.repeats)))
        return
    rows = []
    for tool in TOOLS:
        out = subprocess.run([sys.executable, __file__, "--child", tool, "--repeats", str(args.repeats)],
                             check=True, capture_output=True, text=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
    lines = [
        "| tool | version | λ1 | λ2 | λ3 | max rel. err (λ1, λ3) | \\|λ2\\| | sum err | cold s | warm min s | warm median s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lam = np.asarray(r["exponents"])
        rel = max(abs(lam[0] - REFERENCE[0]) / REFERENCE[0], abs(lam[2] - REFERENCE[2]) / abs(REFERENCE[2]))
        lines.append(
            f"| {r['tool']} | {version(r['tool'])} | {lam[0]:.4f} | {lam[1]:.2e} | {lam[2]:.4f} | {rel:.2e} | "
            f"{abs(lam[1]):.1e} | {abs(lam.sum() - EXACT_SUM):.1e} | {r['cold_s']:.2f} | "
            f"{r['warm_min_s']:.3f} | {r['warm_median_s']:.3f} |")
    header = (
        f"Lorenz (10, 28, 8/3), RK4 h={H}, transient {T_TRANSIENT:g} s, T={T_TOTAL:g} s; reference "
        f"(0.9056, 0, −14.5723), exact sum {EXACT_SUM:.4f}.\n\n"
        f"Machine: {platform.processor() or platform.machine()}, {platform.system()} "
        f"{platform.release()}, Python {platform.python_version()}.\n"
        f"Command: `.venv/bin/python bench/spectrum_vs_peers.py --repeats {args.repeats}`\n\n")
    table = header + "\n".join(lines) + "\n"
    print(table)
    with open(args.out, "w") as f:
        f.write("# Spectrum estimator against peers\n\n" + table)
    with open(args.out.replace(".md", ".json"), "w") as f:
        json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
