"""``lyap optimize <system>``: co-optimise parameters for task cost and robustness.

Writes ``DIR/results.json`` (``nominal``, ``optimized``: params, cost,
robustness [1/s], robustness_per_step [1/step], metrics; ``history``; the
settings; for a robot optimised over a shorter horizon than its default,
``full_horizon`` with both re-evaluated over the default) and PNG figures in ``DIR``; ``--json`` also prints the results.  A
tqdm progress bar of the iterations goes to stderr (`common.progress`).  The loss and its units are defined in
`lyap_monitor.optimize`.
"""
from __future__ import annotations

import json
import pathlib
import sys
import time
from typing import TYPE_CHECKING

import numpy as np

from lyap_monitor import choices, systems
from lyap_monitor.cli import HelpFormatter, UsageError
from lyap_monitor.cli.common import (add_model_arguments, load_params, print_json, progress, system_from_args,
                                     to_jsonable)

if TYPE_CHECKING:  # imported in the functions: the parser (`lyap --help`) loads no JAX or MuJoCo
    from lyap_monitor import optimize as opt

N_FIGURE_TRAJECTORIES = 100


def add_parser(sub) -> None:
    p = sub.add_parser("optimize", help="co-optimise gains and hardware for task cost + robustness",
                       formatter_class=HelpFormatter,
                       description="Adam on loss = task cost + w * L_lambda over a rollout: differentiable "
                                   "MJX (lyap_monitor.optimize) or MuJoCo C with finite differences over "
                                   "threads (lyap_monitor.mujoco_loss; the default for MuJoCo robots on a CPU).")
    p.add_argument("system", nargs="?", default=None,
                   help="a registered system with an optimisation task (System.task), or give --model")
    add_model_arguments(p)
    p.add_argument("--iterations", type=int, default=None, help="Adam iterations (default: the task's)")
    p.add_argument("--learning-rate", type=float, default=None, help="Adam step size (default: the task's)")
    p.add_argument("--horizon-steps", type=int, default=None, help="rollout length (default: the system's)")
    p.add_argument("--n-starts", type=int, default=1, help="initial states in the loss (x0 + random)")
    p.add_argument("--robustness-weight", type=float, default=None,
                   help="w [s] in loss = cost + w * L_lambda[1/s] (default: the task's)")
    p.add_argument("--keys", default=None, help="comma-separated parameters to optimise (default: all)")
    p.add_argument("--params", default=None, help="YAML/JSON file of starting parameter overrides")
    p.add_argument("--backend", choices=choices.LOSS_BACKENDS, default="auto",
                   help="mjx (JAX autodiff), mujoco (MuJoCo C, FD gradient over threads) or auto "
                        "(mujoco for MuJoCo robots on a CPU and for models MJX cannot run, else mjx; "
                        "default)")
    p.add_argument("--threads", type=int, default=None,
                   help="rollouts at once on the mujoco backend (default: all CPU cores)")
    p.add_argument("--fd-differences", choices=choices.FD_DIFFERENCES, default=None,
                   help="mujoco backend: dPhi by centred or forward differences (default: forward for "
                        "contact robots, half the cost; centred otherwise)")
    p.add_argument("--gradient-differences", choices=choices.GRADIENT_DIFFERENCES, default=None,
                   help="finite-difference gradient in the box-mapped parameters: central (2K+1 rollouts) or "
                        "forward (K+1, about half the time); the mujoco backend and tasks with an fd "
                        "gradient (default: the task's; forward for the quadruped)")
    p.add_argument("--fd-step", type=float, default=None,
                   help="step h of the finite-difference gradient in the box-mapped parameters, its "
                        "smoothing width over a rough loss (default: the task's; 0.1 for the quadruped)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random initial states (default 0)")
    p.add_argument("--out", default="optimize_out", help="output directory for results.json and PNGs (default optimize_out)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--json", action="store_true", help="print the results JSON on stdout")
    p.set_defaults(func=run)


def progress_callback(bar):
    """The optimiser's per-iteration callback: advances ``bar`` (tqdm) to the entry's iteration, shows its numbers."""
    def update(entry: dict) -> None:
        mark = "" if entry["accepted"] else f" ({entry['reason']})"
        bar.set_postfix_str(f"loss={entry['loss']:.4g} cost={entry['cost']:.4g} L={entry['robustness']:.4g} 1/s"
                            f"{mark}", refresh=False)
        bar.update(entry["iteration"] - bar.n)
    return update


def _evaluation_json(e: opt.Evaluation) -> dict:
    return {"params": e.params, "loss": e.loss, "cost": e.cost, "robustness": e.robustness,
            "robustness_per_step": e.robustness_per_step, "metrics": e.metrics}


def results_json(system, result: opt.OptimizationResult, settings: dict, full=None) -> dict:
    """The JSON document written to results.json (numpy converted to lists).

    ``full``: optional ``(nominal, optimized)`` Evaluations on the system's full
    default horizon, when the optimisation used a shorter one.
    """
    from lyap_monitor import optimize as opt
    extra = {} if full is None else {"full_horizon": {
        "horizon_steps": system.default_steps,
        "nominal": _evaluation_json(full[0]), "optimized": _evaluation_json(full[1])}}
    return to_jsonable({
        "system": system.name, "dt": system.dt, "status": result.status,
        "cost_definition": opt.task_description(system),
        "nominal": _evaluation_json(result.nominal),
        "optimized": _evaluation_json(result.optimized),
        "robustness_per_step": {"nominal": result.nominal.robustness_per_step,
                                "optimized": result.optimized.robustness_per_step},
        "history": result.history, "settings": settings, **extra,
    })


def table(system, n: opt.Evaluation, o: opt.Evaluation) -> str:
    """The paper's Table layout: parameters, cost and L_λ (both units), nominal vs optimised."""
    rows = [f"| Parameter | Nominal | Optimized |", "|---|---|---|"]
    for key in system.params:
        spec = system.param_specs[key]
        fmt = lambda v: ("(" + ", ".join(f"{x:.3g}" for x in np.ravel(v)) + ")" if np.size(v) <= 6  # noqa: E731
                         else f"{'×'.join(map(str, np.shape(v)))}, norm {np.linalg.norm(v):.4g}")
        rows.append(f"| {key} [{spec.unit}] | {fmt(n.params[key])} | {fmt(o.params[key])} |")
    rows.append(f"| **Cost** | {n.cost:.4g} | {o.cost:.4g} |")
    rows.append(f"| **L_λ [1/s]** | {n.robustness:.4g} | {o.robustness:.4g} |")
    rows.append(f"| **L_λ [1/step]** | {n.robustness_per_step:.3e} | {o.robustness_per_step:.3e} |")
    for key in n.metrics:
        rows.append(f"| {key} | {n.metrics[key]:.4g} | {o.metrics.get(key, float('nan')):.4g} |")
    return "\n".join(rows)


def run(args) -> int:
    from lyap_monitor import jacobians, mujoco_loss
    from lyap_monitor import optimize as opt
    if (args.system is None) == (args.model is None):
        raise UsageError("give either a system name or --model FILE --controller SPEC")
    if args.model is not None:
        system = system_from_args(args)
        if system.task is None:
            raise UsageError(f"optimising {system.name} needs a --controller spec with joint PD gains "
                             "(joints, posture, kp, kd): they are the parameters optimised")
    else:
        system = systems.get(args.system)
    task = opt.task_of(system)
    params0 = load_params(system, args.params)
    iterations = task.iterations if args.iterations is None else args.iterations
    lr = task.learning_rate if args.learning_rate is None else args.learning_rate
    n_starts = args.n_starts
    keys = None if args.keys is None else [k.strip() for k in args.keys.split(",") if k.strip()]
    if iterations < 0 or not lr > 0 or n_starts < 1:
        raise UsageError("need --iterations >= 0, --learning-rate > 0 and --n-starts >= 1")
    if args.horizon_steps is not None and args.horizon_steps < 1:
        raise UsageError(f"--horizon-steps must be >= 1; got {args.horizon_steps}")
    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads must be >= 1; got {args.threads}")
    backend = mujoco_loss.resolve_backend(system, args.backend)
    threads = (args.threads or mujoco_loss.default_threads()) if backend == "mujoco" else None
    if args.fd_differences is not None and backend != "mujoco":
        raise UsageError("--fd-differences applies to the mujoco backend only")
    differences = None
    if backend == "mujoco":
        differences = args.fd_differences or ("forward" if jacobians.has_contacts(system) else "centred")
    centred = differences == "centred"
    gradient_differences = args.gradient_differences or task.gradient_differences
    fd_step = opt.gradient_fd_step(system, backend, args.fd_step)  # checked before any work
    for flag, asked in (("--fd-step", args.fd_step is not None), ("--gradient-differences forward",
                                                                  gradient_differences != "central")):
        if asked and fd_step is None:
            raise UsageError(f"{flag} needs a finite-difference gradient (--backend mujoco); {system.name}'s MJX "
                             f"gradient is {task.gradient!r}")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    first = (f"MuJoCo C rollouts on {threads} threads" if backend == "mujoco"
             else "compiling the loss gradient (once)")
    print(f"{system.name}: {first}, then {iterations} Adam iterations", file=sys.stderr)
    started = time.monotonic()
    with progress("optimize", iterations, "iterations", "Adam") as bar:
        result = opt.optimize(system, params0, iterations=iterations, learning_rate=lr,
                              horizon_steps=args.horizon_steps, keys=keys, seed=args.seed,
                              n_starts=n_starts, robustness_weight=args.robustness_weight,
                              callback=progress_callback(bar), backend=backend, threads=threads,
                              centred=centred, gradient_differences=gradient_differences,
                              fd_step=args.fd_step)
    horizon = opt.default_horizon(system, args.horizon_steps)
    full = None
    if (system.robot is not None and horizon != system.default_steps
            and not result.status.startswith("failed")):
        print(f"evaluating nominal and optimized on the full {system.default_steps} steps", file=sys.stderr)
        x0s = opt.initial_states(system, n_starts, args.seed)
        full = tuple(opt.evaluate(system, ev.params, horizon_steps=system.default_steps, x0s=x0s,
                                  robustness_weight=args.robustness_weight, backend=backend,
                                  threads=threads, centred=centred)
                     for ev in (result.nominal, result.optimized))
    settings = {"iterations": iterations, "learning_rate": lr, "n_starts": n_starts, "seed": args.seed,
                "horizon_steps": horizon, "keys": keys, "backend": backend, "threads": threads,
                "fd_differences": differences, "gradient_differences": gradient_differences,
                "fd_step": fd_step,
                "robustness_weight": (opt.default_weight(system) if args.robustness_weight is None
                                      else args.robustness_weight),
                "wall_s": time.monotonic() - started}
    doc = results_json(system, result, settings, full)
    (out / "results.json").write_text(json.dumps(doc, indent=1))
    if not args.no_figures:
        from lyap_monitor.cli import optimize_figures
        optimize_figures.write_all(system, result, out, seed=args.seed, n=N_FIGURE_TRAJECTORIES,
                                   backend=backend)
    if args.json:
        print_json(doc)
    else:
        print(f"{system.name}: {result.status}; cost = {opt.task_description(system)}")
        print(table(system, result.nominal, result.optimized))
        if full is not None:
            print(f"on the full horizon of {system.default_steps} steps:")
            print(table(system, *full))
        print(f"results in {out}/results.json")
    return 0 if not result.status.startswith("failed") else 1
