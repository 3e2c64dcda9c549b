"""How the quadruped's 10-iteration CPU co-optimisation depends on its optimiser settings.

The paper's setting (1000 steps at dt = 0.01 s, 9 gait parameters, one start,
``w = dt``) on the MuJoCo C backend, once per setting: the finite-difference
gradient's differences (central 2K + 1 or forward K + 1 rollouts), Adam's
learning rate, and the smoothing step ``h`` of the gradient in the box-mapped
parameters (``Task.fd_step``).  The loss of a walking gait over contacts is
rough, so 10 Adam steps land on different gaits for nearby settings; this
table shows how much, instead of one lucky run.  Each setting runs in its own
process with ``--threads`` threads; ``--parallel`` settings at once (use it on
a host with ``parallel × threads`` cores, and compare wall times only between
rows of one run).

    .venv/bin/python bench/optimize_settings.py [--iterations 10] [--threads 2] [--parallel 1]
        [--settings central:0.05:0.05 forward:0.03:0.1 ...] [--out docs/bench_optimize_settings.md]

A setting is ``differences:learning_rate:fd_step``.  Columns: wall time, the
best accepted point's cost, L_λ and mean forward velocity (the task asks for
0.4 m/s), and the iteration that reached it.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

import report  # bench/report.py

# the rows of docs/bench_optimize_settings.md (the task's defaults: forward:0.03:0.1)
DEFAULT_SETTINGS = ("central:0.05:0.05", "forward:0.05:0.05", "forward:0.03:0.05", "forward:0.05:0.1",
                    "forward:0.03:0.1", "central:0.05:0.1", "forward:0.02:0.1", "forward:0.04:0.1",
                    "forward:0.03:0.15")


def parse_setting(text: str) -> dict:
    differences, learning_rate, fd_step = text.split(":")
    return {"differences": differences, "learning_rate": float(learning_rate), "fd_step": float(fd_step)}


def measure(setting: dict, iterations: int, threads: int, progress: pathlib.Path | None) -> dict:
    """One `optimize` run of the quadruped at ``setting`` (called in a subprocess)."""
    import lyap_monitor  # noqa: F401
    from lyap_monitor import optimize, systems

    base = systems.get("quadruped")
    system = dataclasses.replace(base, task=dataclasses.replace(base.task, fd_step=setting["fd_step"]))

    def record(entry):
        if progress is not None:
            with progress.open("a") as stream:
                stream.write(json.dumps({k: v for k, v in entry.items() if k != "params"}, default=float) + "\n")

    t0 = time.perf_counter()
    result = optimize.optimize(system, iterations=iterations, learning_rate=setting["learning_rate"],
                               backend="mujoco", threads=threads,
                               gradient_differences=setting["differences"], callback=record)
    wall = time.perf_counter() - t0
    best = min((e for e in result.history if e["accepted"]), key=lambda e: e["loss"])
    return {**setting, "iterations": iterations, "threads": threads, "wall_s": wall, "status": result.status,
            "cost": [result.nominal.cost, result.optimized.cost],
            "robustness": [result.nominal.robustness, result.optimized.robustness],
            "velocity": [float(result.nominal.metrics["mean_velocity"]),
                         float(result.optimized.metrics["mean_velocity"])],
            "best_iteration": best["iteration"], "costs": [e["cost"] for e in result.history]}


def markdown(rows: list[dict], command: str) -> str:
    import jax
    import mujoco
    lines = ["# Quadruped co-optimisation: optimiser settings", "",
             f"Command: `{command}`", "",
             f"Host: {platform.machine()} CPU x{os.cpu_count()}; python {platform.python_version()}, "
             f"jax {jax.__version__}, mujoco {mujoco.__version__}; backend mujoco; 1000 steps, one start, w = dt.", "",
             "| differences | learning rate | h | threads | wall [s] | best at iteration | cost nominal -> best | "
             "L_λ [1/s] nominal -> best | velocity [m/s] nominal -> best | cost per iteration |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['differences']} | {r['learning_rate']:g} | {r['fd_step']:g} | {r['threads']} | "
                     f"{r['wall_s']:.0f} | {r['best_iteration']} | {r['cost'][0]:.3f} -> {r['cost'][1]:.3f} | "
                     f"{r['robustness'][0]:.1f} -> {r['robustness'][1]:.1f} | "
                     f"{r['velocity'][0]:.3f} -> {r['velocity'][1]:.3f} | "
                     + " ".join(f"{c:.2f}" for c in r["costs"]) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--parallel", type=int, default=1, help="settings run at once")
    parser.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS))
    parser.add_argument("--out", default="docs/bench_optimize_settings.md")
    parser.add_argument("--progress-dir", default=None, help="per-setting JSON lines of each iteration")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: one setting, print JSON
    args = parser.parse_args(argv)
    if args.one:
        progress = pathlib.Path(args.progress_dir) / (args.one.replace(":", "_") + ".jsonl") if args.progress_dir else None
        print(json.dumps(measure(parse_setting(args.one), args.iterations, args.threads, progress)))
        return 0
    for setting in args.settings:
        parse_setting(setting)
    if args.progress_dir:
        pathlib.Path(args.progress_dir).mkdir(parents=True, exist_ok=True)
    pending, running, rows = list(args.settings), [], {}
    while pending or running:
        while pending and len(running) < args.parallel:
            setting = pending.pop(0)
            extra = ["--progress-dir", args.progress_dir] if args.progress_dir else []
            running.append((setting, subprocess.Popen(
                [sys.executable, __file__, "--one", setting, "--iterations", str(args.iterations),
                 "--threads", str(args.threads), *extra], stdout=subprocess.PIPE, text=True)))
        time.sleep(1.0)
        for setting, proc in list(running):
            if proc.poll() is not None:
                running.remove((setting, proc))
                out = proc.stdout.read().strip().splitlines()
                if proc.returncode == 0 and out:
                    rows[setting] = json.loads(out[-1])
                    print(json.dumps(rows[setting]), file=sys.stderr, flush=True)
                else:
                    print(f"{setting}: exit status {proc.returncode}", file=sys.stderr, flush=True)
    table = markdown([rows[s] for s in args.settings if s in rows],
                     report.command_line("optimize_settings.py", argv).strip())
    return report.write_table(table, args.out)


if __name__ == "__main__":
    sys.exit(main())
