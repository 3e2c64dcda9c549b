"""``lyap analyze <system>``: Lyapunov spectrum, robustness L_λ and its error bar, by Jacobian backend.

Pipeline: roll out ``transient + steps`` states (MJX for ``--backend mjx``,
the MuJoCo C twin for ``--backend fd``), compute every tangent Jacobian with
`lyap_monitor.jacobians`, run the QR method (or the paper's per-step SVD)
over all of them with the basis carried through the transient, and average
the last ``steps`` rows.

Instead of a registered system, ``--model robot.xml|robot.urdf`` analyzes a
user's robot (`lyap_monitor.systems.closed_loop`): under its own actuators,
or under the joint controller of ``--controller spec.yaml``; the rollout
starts at rest from ``--keyframe`` (default ``home`` when the model has one,
else ``qpos0``).  Its default backend is ``fd`` (MuJoCo C only).  The error bar is the batch-means standard error over
``--blocks`` consecutive blocks of rows.  All exponents are per second.

``--recording REC`` (a rosbag2 of the robot) adds whether the model explains
that recording: ``model_residual``, the median one-step prediction residual
over all its consecutive state pairs (`lyap_monitor.bag.model_residual`,
`lyap_monitor.residual`), with a warning line on stderr above
``residual.THRESHOLD``.  The spectrum is still that of the rollout.
"""
from __future__ import annotations

import sys
import time

import numpy as np

from lyap_monitor import choices, systems
from lyap_monitor.cli import HelpFormatter, UsageError
from lyap_monitor.cli.common import add_model_arguments, load_params, print_json, progress, system_from_args


def add_parser(sub) -> None:
    p = sub.add_parser("analyze", help="spectrum, robustness and error bar of a system via MJX or FD Jacobians",
                       formatter_class=HelpFormatter)
    p.add_argument("system", nargs="?", default=None,
                   help=f"a registered system, one of {', '.join(systems.names())} (or give --model)")
    add_model_arguments(p)
    p.add_argument("--params", default=None, help="YAML/JSON file of parameter overrides")
    p.add_argument("--steps", type=int, default=None, help="steps averaged (default: the system's)")
    p.add_argument("--transient", type=int, default=None, help="steps discarded first (default: the system's)")
    p.add_argument("--backend", choices=choices.JACOBIAN_BACKENDS, default=None,
                   help="Jacobians by MJX autodiff or MuJoCo C finite differences (robots only); "
                        "default mjx, fd with --model")
    p.add_argument("--method", choices=choices.METHODS, default="qr",
                   help="qr: Lyapunov exponents; svd: the paper's Algorithm 1 (only the sum is exact)")
    p.add_argument("--blocks", type=int, default=10, help="batch-means blocks for the error bar")
    p.add_argument("--initial-states", type=int, default=None, metavar="N",
                   help="instead: QR spectra from N random starts x0 ⊕ δ, δ ~ N(0, spread²) in tangent "
                        "coordinates, sharded over every device (MJX, qr)")
    p.add_argument("--spread", type=float, default=0.1, help="--initial-states: std. dev. of δ")
    p.add_argument("--seed", type=int, default=0, help="--initial-states: random seed")
    p.add_argument("--recording", default=None,
                   help="a rosbag2 recording of the robot: also report model_residual, whether the model "
                        "explains it (median one-step prediction residual; a warning above its threshold)")
    p.add_argument("--joint-states", default="/joint_states", help="--recording: JointState topic")
    p.add_argument("--odom", default="/odom", help="--recording: Odometry topic (floating-base robots)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def recording_residual(system, params, args) -> dict:
    """``model_residual`` of ``--recording`` (JSON keys), the warning line printed to stderr."""
    from lyap_monitor import bag, residual
    value, pairs = bag.model_residual(args.recording, system, theta=params, joint_topic=args.joint_states,
                                      odom_topic=args.odom)
    if value > residual.THRESHOLD:
        print(f"lyap analyze: warning: model does not explain the data: model_residual {value:.3g} > "
              f"{residual.THRESHOLD:g} over {pairs} one-step pairs of {args.recording}", file=sys.stderr)
    return {"recording": str(args.recording), "model_residual": value, "model_residual_pairs": pairs,
            "model_residual_threshold": residual.THRESHOLD}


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


def jacobians_in_blocks(jac_fn, states: np.ndarray, params, bar, n_blocks: int = 20):
    """``jac_fn(states, params)`` as ``(jacobians (n, d, d), finite (n,))``, computed in ``n_blocks`` blocks.

    A state's Jacobian depends on that state alone, so the blocks give the
    same numbers as one call; the last block is padded with its final state,
    so every call has one shape (one compile).  ``bar`` advances per block.
    """
    size = -(-len(states) // n_blocks)
    jacs, finite = [], []
    for start in range(0, len(states), size):
        block = states[start:start + size]
        padded = np.concatenate([block, np.repeat(block[-1:], size - len(block), axis=0)])
        result = jac_fn(padded, params)
        jacs.append(result.jacobians[:len(block)])
        finite.append(result.finite[:len(block)])
        bar.update(len(block))
    return np.concatenate(jacs), np.concatenate(finite)


def analyze(system, params, *, steps: int, transient: int, backend: str, method: str,
            n_blocks: int = 10) -> dict:
    """The numbers ``lyap analyze`` reports (per second unless named ``*_per_step``); a progress bar on stderr."""
    import jax.numpy as jnp

    from lyap_monitor import jacobians, lyapunov
    t0 = time.perf_counter()
    total = transient + steps
    with progress("analyze", total, "states", f"{backend} Jacobians") as bar:
        bar.set_postfix_str("rollout")
        if backend == "fd":
            states = jacobians.c_trajectory(system, params, total)
        else:
            states, _ = jacobians.trajectory(system, params, system.x0, total)
        t_rollout = time.perf_counter() - t0
        bar.set_postfix_str("Jacobians")
        jacs, finite = jacobians_in_blocks(jacobians.make_jacobian_fn(system, backend), states, params, bar)
        t_jac = time.perf_counter() - t0 - t_rollout
        bar.set_postfix_str(method)
        if method == "qr":
            _, rows, valid = lyapunov.qr_log_r(jnp.asarray(jacs), jnp.eye(system.tangent_dim))
        else:
            rows, valid = lyapunov.svd_log_sigma(jnp.asarray(jacs))
    rows, valid = np.asarray(rows)[transient:], np.asarray(valid)[transient:]
    mean, stderr = batch_means(rows, valid, n_blocks)
    order = np.argsort(mean)[::-1]
    dt = system.dt
    return {
        "system": system.name, "backend": backend, "method": method, "dt": dt, "steps": steps,
        "transient": transient, "exponents": mean[order] / dt, "exponents_stderr": stderr[:-1][order] / dt,
        "exponents_per_step": mean[order], "sum": float(mean.sum() / dt),
        "sum_stderr": float(stderr[-1] / dt), "n_dropped": int((~valid).sum()),
        "n_nonfinite": int((~finite).sum()), "tangent_dim": system.tangent_dim,
        "wall_s": {"rollout": t_rollout, "jacobians": t_jac, "total": time.perf_counter() - t0},
    }


def unresolved_warning(out: dict) -> str | None:
    """A warning when λ1 or L_λ of `analyze`'s result has a batch-means error bar larger than its value, else None.

    The error of a time average shrinks as 1/sqrt(steps), so the warning names
    the ``--steps`` that would bring the error bar to half the value's size
    (a value that is truly 0 stays unresolved at any length).
    """
    quantities = [("lambda1", out["exponents"][0], out["exponents_stderr"][0]),
                  ("L_lambda", out["sum"], out["sum_stderr"])]
    unresolved = [(name, value, err) for name, value, err in quantities if np.isfinite(err) and err > abs(value)]
    if not unresolved:
        return None
    factor = max((2.0 * err / max(abs(value), 1e-12 * err)) ** 2 for _, value, err in unresolved)
    needed = int(min(float(f"{out['steps'] * factor:.1g}"), 1e9))
    shown = ", ".join(f"{name} = {value:.3g} +- {err:.2g} 1/s" for name, value, err in unresolved)
    return (f"{shown}: the error bar is larger than the value, so not even its sign is resolved after "
            f"{out['steps']} steps; the error bar shrinks as 1/sqrt(steps): try --steps {max(needed, 2 * out['steps'])}")


def multi_start(system, params, *, n_states: int, steps: int, transient: int, spread: float,
                seed: int) -> dict:
    """QR spectra from ``n_states`` random starts, batched with `parallel.map_batched`.

    Each start is ``x0 ⊕ δ`` with ``δ ~ N(0, spread²)`` per tangent coordinate;
    it is advanced ``transient`` steps, then averaged over ``steps``.  Reports
    the mean and standard deviation over the starts (per second) and each
    start's L_λ.
    """
    import jax
    import jax.numpy as jnp

    from lyap_monitor import lyapunov, parallel
    t0 = time.perf_counter()
    robot = system.robot is not None
    retract = system.retract if robot else None
    difference = system.difference if robot else None
    deltas = spread * np.random.default_rng(seed).normal(size=(n_states, system.tangent_dim))
    x0 = jnp.asarray(system.x0, dtype=jnp.float64)
    step = retract if robot else (lambda x, d: x + d)
    x0s = jax.vmap(step, in_axes=(None, 0))(x0, jnp.asarray(deltas))
    theta = {k: jnp.asarray(v) for k, v in params.items()}

    def one(start):
        x = lyapunov.advance(system.step, theta, start, transient) if transient else start
        return lyapunov.exponents_per_step(system.step, x, steps, params=theta, retract=retract,
                                           difference=difference)

    lam, n_valid = parallel.map_batched(one, x0s)
    lam = np.sort(np.asarray(lam), axis=1)[:, ::-1] / system.dt
    sums = lam.sum(axis=1)
    return {
        "system": system.name, "backend": "mjx", "method": "qr", "dt": system.dt, "steps": steps,
        "transient": transient, "initial_states": n_states, "spread": spread, "seed": seed,
        "devices": jax.device_count(), "exponents": lam.mean(axis=0), "exponents_std": lam.std(axis=0),
        "sum": float(sums.mean()), "sum_std": float(sums.std()), "sums": sums,
        "n_dropped": int((steps - np.asarray(n_valid)).sum()), "tangent_dim": system.tangent_dim,
        "wall_s": {"total": time.perf_counter() - t0},
    }


def run(args) -> int:
    if (args.system is None) == (args.model is None):
        raise UsageError("give either a system name or --model FILE [--controller SPEC]")
    system = system_from_args(args) if args.model is not None else systems.get(args.system)
    if args.backend is None:
        args.backend = "fd" if args.model is not None else "mjx"
    params = load_params(system, args.params)
    steps = system.default_steps if args.steps is None else args.steps
    transient = system.default_transient if args.transient is None else args.transient
    if steps < 1 or transient < 0 or args.blocks < 1:
        raise UsageError(f"need --steps >= 1, --transient >= 0, --blocks >= 1; "
                         f"got {steps}, {transient}, {args.blocks}")
    if args.backend == "fd" and system.robot is None:
        raise UsageError(f"--backend fd needs a MuJoCo robot; {system.name} is a plain system (use mjx)")
    if args.recording is not None and (system.robot is None or args.initial_states is not None):
        raise UsageError("--recording needs a MuJoCo robot and the single-rollout analysis")
    if args.initial_states is not None:
        if args.initial_states < 1 or not (np.isfinite(args.spread) and args.spread >= 0):
            raise UsageError(f"need --initial-states >= 1 and a finite --spread >= 0; "
                             f"got {args.initial_states}, {args.spread}")
        if args.backend != "mjx" or args.method != "qr":
            raise UsageError("--initial-states uses the batched MJX QR path: leave --backend mjx --method qr")
        out = multi_start(system, params, n_states=args.initial_states, steps=steps, transient=transient,
                          spread=args.spread, seed=args.seed)
        if args.json:
            print_json(out)
            return 0
        print(f"{system.name}: {out['initial_states']} starts (spread {out['spread']:g}, seed {out['seed']}), "
              f"{steps} steps after {transient} transient, dt = {out['dt']:g} s/step, "
              f"{out['devices']} device(s)")
        print(f"{'j':>3} {'mean lambda [1/s]':>18} {'std over starts':>16}")
        for j, (lam, sd) in enumerate(zip(out["exponents"], out["exponents_std"]), 1):
            print(f"{j:>3} {lam:>18.6f} {sd:>16.3g}")
        print(f"robustness L_lambda = {out['sum']:.6f} (std over starts {out['sum_std']:.3g}) 1/s; "
              f"dropped Jacobians: {out['n_dropped']}; wall time {out['wall_s']['total']:.2f} s")
        return 0
    out = analyze(system, params, steps=steps, transient=transient, backend=args.backend,
                  method=args.method, n_blocks=args.blocks)
    if args.recording is not None:
        out.update(recording_residual(system, params, args))
    warning = unresolved_warning(out)
    if warning is not None:
        print(f"lyap analyze: warning: {warning}", file=sys.stderr)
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
    if args.recording is not None:
        from lyap_monitor import residual
        print(f"model_residual = {out['model_residual']:.3g} over {out['model_residual_pairs']} one-step pairs "
              f"of {args.recording} (median ||x+ - Phi(x)|| / ||x+ - x||; above {residual.THRESHOLD:g}: the model "
              "does not explain the data)")
    return 0
