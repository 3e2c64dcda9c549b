"""``lyap spectrum <system>``: Lyapunov spectrum of a built-in system."""
from __future__ import annotations

import numpy as np

from lyap_monitor import choices, systems
from lyap_monitor.cli import HelpFormatter, UsageError
from lyap_monitor.cli.common import load_params, print_json


def add_parser(sub) -> None:
    p = sub.add_parser("spectrum", help="Lyapunov spectrum of a built-in system",
                       formatter_class=HelpFormatter)
    p.add_argument("system", help=f"a registered system, one of {', '.join(systems.names())}")
    p.add_argument("--steps", type=int, default=None, help="steps averaged (default: the system's)")
    p.add_argument("--dt", type=float, default=None,
                   help="seconds per step used for the per-second units (default: the system's own)")
    p.add_argument("--transient", type=int, default=None, help="steps discarded first (default: the system's)")
    p.add_argument("--method", choices=choices.METHODS, default="qr",
                   help="qr: Lyapunov exponents (QR fused with the rollout); svd: the paper's Algorithm 1 "
                        "(only the sum is exact)")
    p.add_argument("--params", default=None, help="YAML/JSON file of parameter overrides")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args) -> int:
    from lyap_monitor import lyapunov
    system = systems.get(args.system)
    params = load_params(system, args.params)
    steps = system.default_steps if args.steps is None else args.steps
    transient = system.default_transient if args.transient is None else args.transient
    dt = system.dt if args.dt is None else args.dt
    if steps < 1 or transient < 0:
        raise UsageError(f"--steps must be >= 1 and --transient >= 0; got {steps}, {transient}")
    if not (np.isfinite(dt) and dt > 0):
        raise UsageError(f"--dt must be a positive number of seconds; got {dt}")
    retract = None if system.robot is None else system.retract
    difference = None if system.robot is None else system.difference
    result = lyapunov.lyapunov_spectrum(
        system.step, system.x0, steps, dt=dt, transient_steps=transient, method=args.method,
        params=params, retract=retract, difference=difference)
    if args.json:
        print_json({
            "system": system.name, "method": result.method, "dt": result.dt, "steps": steps,
            "exponents": result.exponents, "exponents_per_step": result.exponents_per_step,
            "sum": result.sum, "n_dropped": result.n_dropped,
        })
        return 0
    print(f"{system.name}: {system.summary}")
    print(f"method {result.method}, {steps} steps after {transient} transient, dt = {result.dt:g} s/step")
    print(f"{'j':>3} {'lambda [1/s]':>16} {'lambda [1/step]':>18}")
    for j, (per_s, per_step) in enumerate(zip(result.exponents, result.exponents_per_step), 1):
        print(f"{j:>3} {per_s:>16.6f} {per_step:>18.6e}")
    print(f"sum L_lambda = {result.sum:.6f} 1/s ({result.sum_per_step:.6e} 1/step); "
          f"dropped Jacobians: {result.n_dropped}")
    if args.method == "svd":
        print("note: with --method svd only the sum is a Lyapunov quantity (paper's Algorithm 1)")
    return 0
