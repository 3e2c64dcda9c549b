"""Benchmark of the co-optimisation loop (lyap_monitor.optimize) on this machine.

For each system, in its own subprocess (so that peak RSS is per system):
compile time of the loss gradient, seconds per Adam iteration (min / median;
one iteration = one loss + gradient evaluation at the proposal), peak RSS,
and the nominal -> optimised cost and L_λ.  Writes a markdown table to
docs/bench_optimize.md (or --out) and prints it.

    .venv/bin/python bench/optimize.py [--systems manipulator quadruped] [--iterations 10]
        [--quadruped-horizon 1000] [--quadruped-iterations 10] [--backends mjx mujoco] [--threads N]

Each system runs once per backend (``mjx``: the compiled JAX loss; ``mujoco``:
MuJoCo C rollouts and finite differences over ``--threads`` threads, default
all cores), side by side in one run; the table states the backend, the
threads and the host's core count.  On a 2-core CPU the MJX quadruped at
the full 1000 steps takes hours; pass a short --quadruped-horizon for it.

Iteration 0 = compilation + one evaluation (wall time); on a loaded CPU
subtracting an iteration time from it is not a reliable compile time, so it
is reported as is.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

import report  # bench/report.py

# Per system: settings of the timed run (the CLI defaults unless stated).
SETTINGS = {
    "manipulator": {"learning_rate": 0.2, "horizon_steps": 2000, "n_starts": 1},
    "quadruped": {"learning_rate": 0.03, "horizon_steps": None, "n_starts": 1},  # fd gradient
}


def measure(name: str, iterations: int, horizon_steps: int | None = None, backend: str = "mjx",
            threads: int | None = None) -> dict:
    """Run `optimize` once for ``name`` and time it (called in a subprocess)."""
    import lyap_monitor  # noqa: F401
    from lyap_monitor import optimize, systems

    system = systems.get(name)
    settings = dict(SETTINGS[name])
    if horizon_steps:
        settings["horizon_steps"] = horizon_steps
    stamps = [time.perf_counter()]
    result = optimize.optimize(system, iterations=iterations, learning_rate=settings["learning_rate"],
                               horizon_steps=settings["horizon_steps"], n_starts=settings["n_starts"],
                               callback=lambda entry: stamps.append(time.perf_counter()),
                               backend=backend, threads=threads)
    durations = [b - a for a, b in zip(stamps, stamps[1:])]
    per_iter = sorted(durations[1:]) or [float("nan")]
    median = per_iter[len(per_iter) // 2]
    horizon = settings["horizon_steps"] or system.default_steps
    return {
        "system": name, "backend": backend, "threads": threads, "cores": __import__("os").cpu_count(),
        "horizon_steps": horizon, "dt": system.dt, "n_starts": settings["n_starts"],
        "iterations": len(durations) - 1, "first_s": durations[0],
        "iter_min_s": per_iter[0], "iter_median_s": median,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "gradient": _gradient_label(system, backend), "status": result.status,
        "device": __import__("jax").devices()[0].device_kind,
        "cost": [result.nominal.cost, result.optimized.cost],
        "robustness": [result.nominal.robustness, result.optimized.robustness],
    }


def _gradient_label(system, backend: str) -> str:
    """``"reverse"``, or e.g. ``"forward FD (h = 0.1)"`` for the finite-difference gradients."""
    from lyap_monitor import optimize
    task = optimize.task_of(system)
    step = optimize.gradient_fd_step(system, backend)
    return task.gradient if step is None else f"{task.gradient_differences} FD (h = {step:g})"


def versions() -> str:
    import jax
    import mujoco
    import optax
    from importlib.metadata import version
    return (f"python {platform.python_version()}, jax {jax.__version__}, mujoco {mujoco.__version__}, "
            f"mujoco-mjx {version('mujoco-mjx')}, optax {optax.__version__}, "
            f"{platform.machine()} CPU x{__import__('os').cpu_count()}")


def markdown(rows: list[dict], command: str) -> str:
    lines = [
        "# Co-optimisation benchmark", "",
        f"Command: `{command}`", "",
        f"Versions: {versions()}", "",
        "| system | backend (threads / cores) | device | horizon [steps] | dt [s] | starts | gradient | iterations | "
        "iteration 0 = compile + 1 evaluation [s] | "
        "s/iteration min | s/iteration median | peak RSS [MB] | cost nominal -> optimised | "
        "L_λ [1/s] nominal -> optimised |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['system']} | {r['backend']} ({r['threads'] or '-'} / {r['cores']}) | {r['device']} | {r['horizon_steps']} | {r['dt']:g} | {r['n_starts']} | "
            f"{r['gradient']} | {r['iterations']} | {r['first_s']:.1f} | {r['iter_min_s']:.2f} | {r['iter_median_s']:.2f} | "
            f"{r['peak_rss_mb']:.0f} | {r['cost'][0]:.4g} -> {r['cost'][1]:.4g} | "
            f"{r['robustness'][0]:.4g} -> {r['robustness'][1]:.4g} |")
    lines += ["", "One iteration = one loss + gradient evaluation of an Adam proposal over the whole "
              "rollout. On a shared CPU with other "
              "jobs running, min and median differ by the contention; treat them as indicative.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--quadruped-horizon", type=int, default=None,
                        help="quadruped rollout length (default: the full 1000 steps)")
    parser.add_argument("--quadruped-iterations", type=int, default=None)
    parser.add_argument("--out", default="docs/bench_optimize.md")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: measure one system, print JSON
    parser.add_argument("--horizon", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--backends", nargs="+", default=["mjx", "mujoco"], choices=["mjx", "mujoco"])
    parser.add_argument("--threads", type=int, default=os.cpu_count(),
                        help="threads of the mujoco backend (default: all cores of this host)")
    parser.add_argument("--backend", default="mjx", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.one:
        threads = args.threads if args.backend == "mujoco" else None
        print(json.dumps(measure(args.one, args.iterations, args.horizon, args.backend, threads)))
        return 0
    rows = []
    for name, backend in [(n, b) for n in args.systems for b in args.backends]:
        iterations = args.iterations
        extra = []
        if name == "quadruped":
            iterations = args.quadruped_iterations or iterations
            extra = ["--horizon", str(args.quadruped_horizon)] if args.quadruped_horizon else []
        proc = subprocess.run([sys.executable, __file__, "--one", name, "--iterations", str(iterations),
                               "--backend", backend, "--threads", str(args.threads), *extra],
                              capture_output=True, text=True, check=True)
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), file=sys.stderr)
    return report.write_table(markdown(rows, report.command_line("optimize.py", argv).strip()), args.out)


if __name__ == "__main__":
    sys.exit(main())
