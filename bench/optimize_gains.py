"""The optimizer node's call without ROS: Adam on a robot's controller gains, one row per setting.

    .venv/bin/python bench/optimize_gains.py [--robot manipulator] [--horizon-s 1.0] [--threads 1]
        [--gradient-differences central|forward] --settings W:LR:ITERATIONS ...

Runs `lyap_monitor.optimize.optimize` as ``~/optimize`` does (keys = the
gains, `lyap_monitor.nodes.optimizer.gain_keys`; MuJoCo C backend; rollouts of
``horizon_s`` from x0) for each robustness weight ``W`` [s] (``-1``: the
task's, `optimize.gains_weight`), learning rate and iteration count, and
prints a markdown row: the iterate the node's guard would apply
(`constrained_best`: lowest loss with cost and L_λ not above the start's),
how many iterates are better in both, the last iterate, and the cost and
L_λ of every iterate.  Results, not timings: the wall time is printed, but
compare it only between rows of one run on an idle machine.
"""
from __future__ import annotations

import argparse
import sys
import time


def row(robot: str, weight: float, learning_rate: float, iterations: int, horizon_s: float, threads: int,
        differences: str | None) -> str:
    import lyap_monitor  # noqa: F401  (float64, XLA flags)
    from lyap_monitor import optimize, systems
    from lyap_monitor.nodes.optimizer import constrained_best, gain_keys
    system = systems.get(robot)
    w = optimize.gains_weight(system) if weight < 0 else weight
    start = time.monotonic()
    result = optimize.optimize(system, iterations=iterations, learning_rate=learning_rate,
                               horizon_steps=max(1, round(horizon_s / system.dt)), keys=gain_keys(system),
                               robustness_weight=w, backend="mujoco", threads=threads,
                               gradient_differences=differences)
    wall = time.monotonic() - start
    history = result.history
    s = history[0]
    best = constrained_best(history, False)
    both = sum(1 for e in history[1:] if e["accepted"] and e["cost"] <= s["cost"] and e["robustness"] <= s["robustness"])
    pair = lambda e: f"{e['cost']:.4g}, {e['robustness']:.4g}"  # noqa: E731
    trace = " ".join(f"({pair(e)})" for e in history)
    shown = "—" if best is None else f"{pair(best)} (it. {best['iteration']})"
    return (f"| {robot} | {w:g} | {learning_rate:g} | {iterations} | {shown} | {both} | {pair(history[-1])} | "
            f"{wall:.1f} | {trace} |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="manipulator")
    parser.add_argument("--horizon-s", type=float, default=1.0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--gradient-differences", choices=("central", "forward"), default=None)
    parser.add_argument("--settings", nargs="+", required=True, help="W:LR:ITERATIONS, e.g. 0.03:0.1:12")
    args = parser.parse_args(argv)
    print("| robot | w [s] | learning rate | iterations | applied (cost, L_λ [1/s]) | iterates better in both | "
          "last iterate | wall [s] | every iterate (cost, L_λ) |\n|---|---|---|---|---|---|---|---|---|", flush=True)
    for text in args.settings:
        weight, learning_rate, iterations = text.split(":")
        print(row(args.robot, float(weight), float(learning_rate), int(iterations), args.horizon_s, args.threads,
                  args.gradient_differences), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
