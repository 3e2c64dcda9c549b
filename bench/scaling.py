"""How the monitor's estimator cost grows with the window W, the tangent dimension d and the hop.

The streaming QR estimator (`lyapunov.stream_update`) does one QR of a d×d
matrix per new state, whatever the window: expected O(hop·d³) per update and
O(d³) per state, independent of W (the window only sets the ring's memory,
W·d floats).  A from-scratch estimate per window would cost O(W·d³) per update.
This script times `stream_update` on random, well-conditioned Jacobians
(I + 0.01·N(0,1)), warm, min/median of --repeats, and prints µs per state and
the ratio to d³ (normalised to d = 4).  The Jacobians' own cost per robot is in
docs/bench_jacobians.md.

    .venv/bin/python bench/scaling.py [--out docs/bench_scaling.md]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

import lyap_monitor  # noqa: F401
from lyap_monitor import lyapunov

DIMS = (4, 28, 44)          # arm, quadruped, spider (2nv)
WINDOWS = (500, 1000, 5000)
HOP = 100


def time_update(d: int, window: int, hop: int, repeats: int) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    jacs = np.eye(d) + 0.01 * rng.normal(size=(hop, d, d))
    state = lyapunov.stream_init(d, window)
    state, _ = lyapunov.stream_update(state, jacs, 0.01)  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, _ = lyapunov.stream_update(state, jacs, 0.01)
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[0] / hop * 1e6, times[len(times) // 2] / hop * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", default="docs/bench_scaling.md")
    args = parser.parse_args()
    rows = []
    for d in DIMS:
        for window in WINDOWS:
            rows.append((d, window, *time_update(d, window, HOP, args.repeats)))
    base = min(r[2] for r in rows if r[0] == DIMS[0])
    lines = [f"Command: `.venv/bin/python bench/scaling.py --repeats {args.repeats}`; hop {HOP} states per update.",
             "",
             "| d | window W | µs per state (min) | µs per state (median) | cost ratio to d=4 | (d/4)³ |",
             "|---|---|---|---|---|---|"]
    for d, window, t_min, t_med in rows:
        lines.append(f"| {d} | {window} | {t_min:.2f} | {t_med:.2f} | {t_min / base:.1f} | {(d / 4) ** 3:.0f} |")
    table = "\n".join(lines) + "\n"
    print(table)
    with open(args.out, "w") as f:
        f.write(table)


if __name__ == "__main__":
    main()
