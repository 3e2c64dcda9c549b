"""``lyap analyze <system>``: Lyapunov spectrum, robustness L_λ and its error bar, by Jacobian backend.

Pipeline: roll out ``transient + steps`` states (MJX for ``--backend mjx``,
the MuJoCo C twin for ``--backend fd``), compute every tangent Jacobian with
`lyap_monitor.jacobians`, run the QR method (or the paper's per-step SVD)
over all of them with the basis carried through the transient, and average
the last ``steps`` rows.  The error bar is the batch-means standard error over
``--blocks`` consecutive blocks of rows.  All exponents are per second.
"""
from __future__ import annotations

import argparse
import time

import jax.numpy as jnp
import numpy as np

from lyap_monitor import jacobians, lyapunov
from lyap_monitor.cli import UsageError
from lyap_monitor.cli.common import load_params, load_system, print_json


def add_parser(sub) -> None:
    p = sub.add_parser("analyze", help="spectrum, robustness and error bar of a system via MJX or FD Jacobians",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("system", help="registered system name")
    p.add_argument("--params", default=None, help="YAML/JSON file of parameter overrides")
    p.add_argument("--steps", type=int, default=None, help="steps averaged (default: the system's)")
    p.add_argument("--transient", type=int, default=None, help="steps discarded first (default: the system's)")
    p.add_argument("--backend", choices=jacobians.BACKENDS, default="mjx",
                   help="Jacobians by MJX autodiff or MuJoCo C finite differences (robots only)")
    p.add_argument("--method", choices=lyapunov.METHODS, default="qr",
                   help="qr: Lyapunov exponents; svd: the paper's Algorithm 1 (only the sum is exact)")
    p.add_argument("--blocks", type=int, default=10, help="batch-means blocks for the error bar")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def batch_means(rows: np.ndarray, valid: np.ndarray, n_blocks: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-step mean of the valid rows (d,) and its batch-means standard error (d+1,), last = the sum.

    The valid rows are split into ``n_blocks`` consecutive blocks; the error is
    ``std(block means) / sqrt(n_blocks)`` (NaN with fewer than 2 blocks).
    """
    good = rows[valid]
    mean = good.mean(axis=0) if len(good) else np.full(rows.shape[1], np.nan)
    if n_blocks < 2 or len(good) < n_blocks:
        return mean, np.full(rows.shape[1] + 1, np.nan)
    blocks = np.array([b.mean(axis=0) for b in np.array_split(good, n_blocks)])
    blocks = np.concatenate([blocks, blocks.sum(axis=1, keepdims=True)], axis=1)
    return mean, blocks.std(axis=0, ddof=1) / np.sqrt(n_blocks)


def analyze(system, params, *, steps: int, transient: int, backend: str, method: str,
            n_blocks: int = 10) -> dict:
    """The numbers ``lyap analyze`` reports (per second unless named ``*_per_step``)."""
    t0 = time.perf_counter()
    total = transient + steps
    if backend == "fd":
        states = jacobians.c_trajectory(system, params, total)
    else:
        states, _ = jacobians.trajectory(system, params, system.x0, total)
    t_rollout = time.perf_counter() - t0
    result = jacobians.make_jacobian_fn(system, backend)(states, params)
    t_jac = time.perf_counter() - t0 - t_rollout
    if method == "qr":
        _, rows, valid = lyapunov.qr_log_r(jnp.asarray(result.jacobians), jnp.eye(system.tangent_dim))
    else:
        rows, valid = lyapunov.svd_log_sigma(jnp.asarray(result.jacobians))
    rows, valid = np.asarray(rows)[transient:], np.asarray(valid)[transient:]
    mean, stderr = batch_means(rows, valid, n_blocks)
    order = np.argsort(mean)[::-1]
    dt = system.dt
    return {
        "system": system.name, "backend": backend, "method": method, "dt": dt, "steps": steps,
        "transient": transient, "exponents": mean[order] / dt, "exponents_stderr": stderr[:-1][order] / dt,
        "exponents_per_step": mean[order], "sum": float(mean.sum() / dt),
        "sum_stderr": float(stderr[-1] / dt), "n_dropped": int((~valid).sum()),
        "n_nonfinite": int((~result.finite).sum()), "tangent_dim": system.tangent_dim,
        "wall_s": {"rollout": t_rollout, "jacobians": t_jac, "total": time.perf_counter() - t0},
    }


def run(args) -> int:
    system = load_system(args.system)
    params = load_params(system, args.params)
    steps = system.default_steps if args.steps is None else args.steps
    transient = system.default_transient if args.transient is None else args.transient
    if steps < 1 or transient < 0 or args.blocks < 1:
        raise UsageError(f"need --steps >= 1, --transient >= 0, --blocks >= 1; "
                         f"got {steps}, {transient}, {args.blocks}")
    if args.backend == "fd" and system.robot is None:
        raise UsageError(f"--backend fd needs a MuJoCo robot; {system.name} is a plain system (use mjx)")
    out = analyze(system, params, steps=steps, transient=transient, backend=args.backend,
                  method=args.method, n_blocks=args.blocks)
    if args.json:
        print_json(out)
        return 0
    print(f"{system.name}: {system.summary}")
    print(f"backend {out['backend']}, method {out['method']}, {steps} steps after {transient} transient, "
          f"dt = {out['dt']:g} s/step, tangent dim {out['tangent_dim']}")
    print(f"{'j':>3} {'lambda [1/s]':>14} {'+-':>10} {'lambda [1/step]':>16}")
    for j, (lam, err, per_step) in enumerate(zip(out["exponents"], out["exponents_stderr"],
                                                 out["exponents_per_step"]), 1):
        print(f"{j:>3} {lam:>14.6f} {err:>10.2g} {per_step:>16.6e}")
    print(f"robustness L_lambda = {out['sum']:.6f} +- {out['sum_stderr']:.2g} 1/s "
          f"(batch means, {args.blocks} blocks); dropped Jacobians: {out['n_dropped']} "
          f"(non-finite: {out['n_nonfinite']})")
    print(f"wall time: rollout {out['wall_s']['rollout']:.2f} s, Jacobians {out['wall_s']['jacobians']:.2f} s, "
          f"total {out['wall_s']['total']:.2f} s")
    if args.method == "svd":
        print("note: with --method svd only the sum is a Lyapunov quantity (paper's Algorithm 1)")
    return 0
