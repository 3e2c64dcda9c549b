"""Benchmark of the tangent-Jacobian backends per robot: Jacobians per second and compile times.

Usage:
    XLA_FLAGS=--xla_cpu_enable_concurrency_optimized_scheduler=false \\
        .venv/bin/python bench/jacobians.py [--robots manipulator spider quadruped]
        [--batches 64 256] [--repeats 3] [--fd-threads 1 2] [--fd-states 64]
        [--out docs/bench_jacobians.md]

For each robot, states are taken along a MuJoCo C rollout from x0 (after
``--warm`` steps, so contact models are in contact).  Rows:

* MJX single: `make_jacobian_fn(system, "mjx")` on one state per call;
* MJX batched ×B: the same function on B states per call (``batch="auto"``:
  vmap for contact-free models, lax.map for contact models on the CPU);
* FD forward / centred: the fd backend (MuJoCo C rollouts of every perturbed
  period, `lyap_monitor.fd_rollout`, with the controller's derivative) over
  ``--fd-states`` states, on each of ``--fd-threads`` thread counts, so a GPU
  row can be compared with all cores of the same host (thread scaling in
  detail: ``bench/scaling.py --fd-threads``).

Times are wall-clock per Jacobian, min and median over ``--repeats`` calls,
after one warm-up call (whose duration, minus one warm call, is reported as the
compile time).  Prints a markdown table and writes it to ``--out``.
"""
from __future__ import annotations

import argparse
import os
import pathlib
import platform
import statistics
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from lyap_monitor._mjx import mjx  # noqa: E402,F401

import lyap_monitor  # noqa: E402
from lyap_monitor import jacobians, systems  # noqa: E402

WARM_STEPS = {"manipulator": 200, "spider": 300, "quadruped": 150}


def _time_calls(fn, states, params, repeats: int):
    """(first-call seconds, [per-call seconds of the warm repeats])."""
    t0 = time.perf_counter()
    fn(states, params)
    first = time.perf_counter() - t0
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(states, params)
        warm.append(time.perf_counter() - t0)
    return first, warm


def bench_robot(name: str, batches: list[int], repeats: int, fd_threads: list[int], fd_states: int) -> list[dict]:
    system = systems.get(name)
    n_states = max(batches + [fd_states])
    warm = WARM_STEPS.get(name, 100)
    states = jacobians.c_trajectory(system, system.params, warm + n_states)[warm:]
    rows = []

    def record(label, fn, n, compile_s=None):
        first, warm_times = _time_calls(fn, states[:n], system.params, repeats)
        per = [t / n for t in warm_times]
        rows.append({
            "robot": name, "d": system.tangent_dim, "method": label, "batch": n,
            "min_ms": 1e3 * min(per), "median_ms": 1e3 * statistics.median(per),
            "per_s": 1.0 / statistics.median(per),
            "compile_s": (first - statistics.median(warm_times)) if compile_s is None else compile_s,
        })
        print(rows[-1], file=sys.stderr, flush=True)

    single = jacobians.make_jacobian_fn(system, "mjx")
    record("MJX single", single, 1)
    for b in batches:
        fn = jacobians.make_jacobian_fn(system, "mjx")
        record(f"MJX batched ({fn.batch})", fn, b)
    for threads in fd_threads:
        for label, centred in (("forward", False), ("centred", True)):
            fn = jacobians.make_jacobian_fn(system, "fd", centred=centred, threads=threads)
            record(f"FD {label}, {threads} thread{'s' if threads > 1 else ''}", fn, fd_states,
                   compile_s=float("nan"))
    return rows


def markdown(rows: list[dict], argv: list[str]) -> str:
    lines = [
        "# Tangent-Jacobian backends: throughput",
        "",
        f"Command: `XLA_FLAGS=--xla_cpu_enable_concurrency_optimized_scheduler=false "
        f".venv/bin/python bench/jacobians.py {' '.join(argv)}`",
        "",
        f"Versions: python {platform.python_version()}, jax {jax.__version__} ({jax.default_backend()}), "
        f"mujoco {mujoco.__version__}, float64; machine: {platform.machine()}, {os.cpu_count()} CPU cores "
        "(shared with other jobs while measured: treat as upper bounds on time).",
        "",
        "Per-Jacobian wall time over the warm repeats; compile = first call minus a warm call "
        "(FD needs no compilation; its controller derivative is a small jit, included in the first call).",
        "",
        "| robot | d | method | batch | min [ms] | median [ms] | Jacobians/s | compile [s] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        comp = "—" if np.isnan(r["compile_s"]) else f"{r['compile_s']:.1f}"
        lines.append(f"| {r['robot']} | {r['d']} | {r['method']} | {r['batch']} | {r['min_ms']:.3f} | "
                     f"{r['median_ms']:.3f} | {r['per_s']:.0f} | {comp} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", nargs="+", default=["manipulator", "spider", "quadruped"])
    parser.add_argument("--batches", nargs="+", type=int, default=[64, 256])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--fd-threads", nargs="+", type=int, default=[1],
                        help="thread counts of the FD rows (os.cpu_count() = all cores of this host)")
    parser.add_argument("--fd-states", type=int, default=64, help="states per FD call")
    parser.add_argument("--out", default="docs/bench_jacobians.md")
    parser.add_argument("--append", action="store_true",
                        help="add this run's command and rows to an existing --out file")
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    previous = out.read_text() if args.append and out.exists() else ""
    rows = []
    for name in args.robots:  # the file is rewritten after each robot, so a cut-short run keeps its rows
        rows += bench_robot(name, args.batches, args.repeats, args.fd_threads, args.fd_states)
        text = markdown(rows, argv)
        out.write_text(previous + ("\n" if previous else "") + text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
