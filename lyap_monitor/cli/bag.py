"""``lyap bag <recording> --robot NAME``: windowed spectrum of a recorded rosbag2 run.

Reads ``/joint_states`` (and ``/odom`` for a floating base) from an MCAP or
sqlite3 rosbag2 recording, rebuilds the states exactly as the live monitor
does (`lyap_monitor.samples.SampleStream`: same rejections, restarts and
counters) and computes the windowed spectrum with the monitor's estimator
step (`lyap_monitor.bag.analyze`).  Writes ``spectrum.csv`` (one row per
window: stamp [s], generation, valid steps, L_λ [1/s], model residual, λ1…λd [1/s]),
``spectrum.json`` (the same plus the counters) and ``spectrum.png`` (the
spectrum and L_λ over time) to ``--out``.

Instead of a registered ``--robot``, ``--model robot.xml|robot.urdf
[--controller spec.yaml]`` analyzes a user's robot whose joint names match
the recording (`lyap_monitor.systems.closed_loop`).  Each window also gets
its ``model_residual``: the median one-step prediction residual of the
recorded states (`lyap_monitor.residual`; above ``residual.THRESHOLD`` the
model does not explain the data).
"""
from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from lyap_monitor import settings, systems
from lyap_monitor.cli import HelpFormatter, UsageError
from lyap_monitor.cli.common import (add_model_arguments, load_params, print_json, progress, system_from_args,
                                     to_jsonable)
from lyap_monitor.monitor_settings import MonitorSettings

# A window estimate varying by less than this fraction of its magnitude (or this many 1/s near 0) is drawn
# flat: far above float64 rounding of a window's mean of log|det| terms, far below any change of the
# robot (docs/bag.md#the-figures-axis-range).
FLAT_RELATIVE = 1e-6
FLAT_ABSOLUTE = 1e-9


def add_parser(sub) -> None:
    p = sub.add_parser("bag", help="windowed spectrum of a rosbag2 recording (MCAP or sqlite3)",
                       formatter_class=HelpFormatter)
    p.add_argument("recording", help="rosbag2 directory, or its .mcap/.db3 file")
    p.add_argument("--robot", default=None, help=f"robot of the recording, one of {', '.join(systems.robot_names())} (or give --model)")
    add_model_arguments(p)
    p.add_argument("--params", default=None, help="YAML/JSON file of parameter overrides (θ of the run)")
    p.add_argument("--joint-states", default="/joint_states", help="JointState topic")
    p.add_argument("--odom", default="/odom", help="Odometry topic (floating-base robots)")
    settings.add_arguments(p, MonitorSettings)
    p.add_argument("--max-cpu", type=float, default=None, metavar="CORES",
                   help="instead of --sample-fraction: core-seconds of Jacobians per second of data; the "
                        "fraction is chosen from the cost measured on the first block (printed, so "
                        "--sample-fraction reproduces the run)")
    p.add_argument("--out", default="bag_out", help="directory for spectrum.csv/.json/.png")
    p.add_argument("--no-figure", action="store_true", help="skip spectrum.png")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=run)


def table(result) -> str:
    """CSV text of a `bag.Analysis`: stamp_s, generation, n_window, robustness, model_residual, robustness
    standard error, sampled fraction, lambda_1..lambda_d (1/s; NaN after a subsampled block)."""
    from lyap_monitor import message_fields
    d = result.exponents.shape[1]
    lines = [",".join(["stamp_s", "generation", "n_window", "robustness_per_s", "model_residual",
                       "robustness_stderr_per_s", "sampled_fraction",
                       *(f"lambda_{j}_per_s" for j in range(1, d + 1))])]
    for i in range(result.stamps_ns.shape[0]):
        lines.append(",".join([f"{message_fields.ns_to_seconds(result.stamps_ns[i]):.9f}", str(result.generations[i]),
                               str(result.n_window[i]), repr(float(result.robustness[i])),
                               repr(float(result.model_residual[i])), repr(float(result.robustness_stderr[i])),
                               repr(float(result.sampled_fraction[i])),
                               *(repr(float(v)) for v in result.exponents[i])]))
    return "\n".join(lines) + "\n"


def flat_limits(values, relative: float = FLAT_RELATIVE, absolute: float = FLAT_ABSOLUTE) -> tuple[float, float] | None:
    """y-limits ``(lo, hi)`` that draw ``values`` as flat when they vary by less than their own error, else ``None``.

    The floor is ``max(relative · max|values|, absolute)`` (same unit as the
    values): when the finite values spread over less than it, the axis spans
    the floor on either side of their middle, so a change in the 10th digit
    is not drawn as a swing; otherwise ``None`` (matplotlib's own range).
    """
    finite = np.asarray(values, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        return None
    lo, hi = float(finite.min()), float(finite.max())
    floor = max(relative * max(abs(lo), abs(hi)), absolute)
    if hi - lo >= floor:
        return None
    middle = 0.5 * (lo + hi)
    return middle - floor, middle + floor


def draw(result, title: str):
    """The figure of ``spectrum.png``: window λ_j and L_λ over the stamps (a matplotlib Figure)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lyap_monitor import message_fields
    t = message_fields.ns_to_seconds(result.stamps_ns)
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 5), layout="constrained")
    d = result.exponents.shape[1]
    if d <= 8:
        ax1.plot(t, result.exponents, lw=1, label=[f"λ{j} (sorted)" for j in range(1, d + 1)])
        ax1.legend(fontsize=7, ncol=min(d, 4))
    else:  # one colour per rank j on a colour bar: a legend of d entries is unreadable
        cmap = plt.get_cmap("viridis")
        for j in range(d):
            ax1.plot(t, result.exponents[:, j], lw=0.8, color=cmap(j / (d - 1)))
        bar = fig.colorbar(matplotlib.cm.ScalarMappable(matplotlib.colors.Normalize(1, d), cmap),
                           ax=(ax1, ax2), pad=0.01, shrink=0.5, anchor=(0.0, 1.0))  # both axes keep one width
        bar.set_label("j (λ_j sorted)", fontsize=8)
    ax1.set_ylabel("window λ_j [1/s]")
    ax1.set_title(title)
    ax2.plot(t, result.robustness, color="k", lw=1.2)
    ax2.set_ylabel("L_λ [1/s]")
    for ax, values in ((ax1, result.exponents), (ax2, result.robustness)):
        ax.ticklabel_format(axis="y", useOffset=False, style="plain")  # values as they are, no "+1.5e3"
        limits = flat_limits(values)
        if limits is not None:
            ax.set_ylim(*limits)
    ax2.set_xlabel("stamp [s]")
    for restart in t[1:][np.diff(result.generations) != 0]:
        for ax in (ax1, ax2):
            ax.axvline(restart, color="r", ls=":", lw=0.8)
    return fig


def plot(result, path: pathlib.Path, title: str) -> None:
    """Write `draw`'s figure to ``path`` (PNG)."""
    import matplotlib.pyplot as plt
    fig = draw(result, title)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args) -> int:
    from lyap_monitor import bag, residual, samples
    if (args.robot is None) == (args.model is None) or (args.model is None and args.controller is not None):
        raise UsageError("give either --robot NAME or --model FILE [--controller SPEC.yaml]")
    system = system_from_args(args) if args.model is not None else systems.get(args.robot)
    if system.robot is None:
        raise UsageError(f"{args.robot} is not a robot; robots: {systems.robot_names()}")
    monitor = settings.from_arguments(MonitorSettings, args)  # a ParameterError is a UserError: one line
    if args.max_cpu is not None and not (np.isfinite(args.max_cpu) and args.max_cpu > 0):
        raise UsageError(f"--max-cpu must be a positive number of cores; got {args.max_cpu}")
    if args.max_cpu is not None and monitor.sample_fraction != 1.0:
        raise UsageError("give either --max-cpu or --sample-fraction, not both")
    theta = load_params(system, args.params)
    total = bag.message_count(args.recording, [args.joint_states, args.odom])
    with progress("bag", total, "messages", "reading") as bar:
        result = bag.analyze(args.recording, system, theta=theta, settings=monitor,
                             joint_topic=args.joint_states, odom_topic=args.odom, progress=bar.update,
                             max_cpu=args.max_cpu)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "spectrum.csv").write_text(table(result))
    summary = {
        "robot": system.name, **dataclasses.asdict(monitor), "dt": system.dt, "windows": int(result.stamps_ns.shape[0]),
        "final_window_exponents": result.exponents[-1], "final_robustness": float(result.robustness[-1]),
        "final_cumulative": result.cumulative[-1], "counters": result.counters,
        "non_finite_jacobians": result.non_finite_jacobians,
        "final_model_residual": float(result.model_residual[-1]),
        "model_residual_threshold": residual.THRESHOLD,
        "block_sampled_fraction": result.block_fraction,
        "final_robustness_stderr": float(result.robustness_stderr[-1]),
    }
    (out / "spectrum.json").write_text(json.dumps(to_jsonable({
        **summary, "stamps_ns": result.stamps_ns, "generations": result.generations,
        "n_window": result.n_window, "exponents": result.exponents, "robustness": result.robustness,
        "cumulative": result.cumulative, "model_residual": result.model_residual,
        "robustness_stderr": result.robustness_stderr, "sampled_fraction": result.sampled_fraction,
        "has_spectrum": result.has_spectrum}), indent=1))
    if not args.no_figure:
        plot(result, out / "spectrum.png", f"{system.name}: {args.recording}")
    if args.json:
        print_json(summary)
        return 0
    c = result.counters
    rejected = {k[9:]: v for k, v in c.items() if k.startswith("rejected_") and v}
    restarts = {k[8:]: v for k, v in c.items() if k.startswith("restart_") and v}
    print(f"{system.name}: {summary['windows']} windows of {monitor.window} steps (hop {monitor.hop}), "
          f"{c['received']} joint states, {c['accepted']} states used; rejected {rejected or 'none'}; "
          f"restarts {restarts or 'none'}")
    print(f"last window: L_lambda = {summary['final_robustness']:.6g} 1/s, lambda = "
          f"{np.array2string(result.exponents[-1], precision=4)} 1/s")
    if result.block_fraction < 1.0:
        size = samples.sample_size(monitor.hop, result.block_fraction)
        print(f"subsampled: {size} of {monitor.hop} states per block (--sample-fraction "
              f"{result.block_fraction:.6g} --seed {monitor.seed}); L_lambda standard error of the last window "
              f"{summary['final_robustness_stderr']:.3g} 1/s; no spectrum from subsampled windows")
    if system.robot.wire is not None and system.robot.wire.unrecovered:
        print(f"note: ctrl of {list(system.robot.wire.unrecovered)} held at the spec's setpoint or the keyframe's "
              "ctrl (not recoverable from joint efforts)")
    verdict = ("model does not explain the data" if result.model_residual[-1] > residual.THRESHOLD
               else "the model explains the data")
    print(f"model residual (median one-step prediction error / step): {result.model_residual[-1]:.3g} "
          f"({verdict}; threshold {residual.THRESHOLD:g})")
    print(f"wrote {out / 'spectrum.csv'}, {out / 'spectrum.json'}" + ("" if args.no_figure else f", {out / 'spectrum.png'}"))
    return 0
