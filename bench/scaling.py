"""How the monitor's cost grows: the estimator with W, d and the hop; the fd Jacobians with threads.

Estimator (the default mode).  The streaming QR estimator
(`lyapunov.stream_update`) does one QR of a d×d matrix per new state,
whatever the window: expected O(hop·d³) per update and O(d³) per state,
independent of W (the window only sets the ring's memory, W·d floats).  A
from-scratch estimate per window would cost O(W·d³) per update.  This mode
times `stream_update` on random, well-conditioned Jacobians
(I + 0.01·N(0,1)), warm, min/median of --repeats, and prints µs per state and
the ratio to d³ (normalised to d = 4).

    .venv/bin/python bench/scaling.py [--out docs/bench_scaling.md]

fd Jacobians with threads (``--fd-threads``).  For each robot (built-in
``--robots``, users' ``--models MODEL=SPEC``), differences and thread count:
µs per Jacobian over ``--states`` states per call (states along a MuJoCo C
rollout from x0, after a warm-up so that contact models are in contact),
median of ``--repeats`` warm calls, and the speed-up over one thread of the
same implementation.  ``--impls``: ``rollout`` (the fd backend,
`lyap_monitor.fd_rollout`) and ``loop`` (the per-state Python loop it
replaced: ``mjd_transitionFD`` per substep, `jacobians.closed_loop_fd`,
contiguous chunks of states on a ThreadPoolExecutor), so that both are
measured on the same host in one run; ``rollouts-only`` times the rollout
implementation's MuJoCo C call alone (the starts prepared once, outside the
timing): what the serial numpy and JAX work around it costs.  ``--ceiling``
adds the host's own limit: T independent long rollouts on T threads.  The ``controller`` column is the
part of the rollout implementation's time spent in the JAX controller
derivative (serial).  No ROS, no MJX: it runs where only mujoco, jax and
numpy are installed.

    .venv/bin/python bench/scaling.py --fd-threads 1 2 [--robots quadruped spider]
        [--models test/models/quad12.xml=bench/specs/quad12_pd.yaml] [--impls rollout rollouts-only loop]
        [--states 128] [--ceiling] [--out docs/bench_scaling.md --append]
"""
from __future__ import annotations

import argparse
import os
import pathlib
import platform
import statistics
import time
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np
from mujoco import rollout

import lyap_monitor  # noqa: F401
from lyap_monitor import fd_rollout, jacobians, lyapunov, systems

DIMS = (4, 28, 44)          # arm, quadruped, spider (2nv)
WINDOWS = (500, 1000, 5000)
HOP = 100
WARM_STEPS = 150  # C steps from x0 before the measured states (the spider has landed, the quadruped trots)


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


def estimator_table(repeats: int) -> str:
    rows = []
    for d in DIMS:
        for window in WINDOWS:
            rows.append((d, window, *time_update(d, window, HOP, repeats)))
    base = min(r[2] for r in rows if r[0] == DIMS[0])
    lines = [f"Command: `.venv/bin/python bench/scaling.py --repeats {repeats}`; hop {HOP} states per update.",
             "",
             "| d | window W | µs per state (min) | µs per state (median) | cost ratio to d=4 | (d/4)³ |",
             "|---|---|---|---|---|---|"]
    for d, window, t_min, t_med in rows:
        lines.append(f"| {d} | {window} | {t_min:.2f} | {t_med:.2f} | {t_min / base:.1f} | {(d / 4) ** 3:.0f} |")
    return "\n".join(lines) + "\n"


def loop_fn(system, centred: bool, threads: int):
    """The fd backend before the rollouts: per state, ``closed_loop_fd`` (mjd_transitionFD per substep,
    the GIL taken between MuJoCo calls), contiguous chunks of states on ``threads`` Python threads."""
    robot, d, nu = system.robot, system.tangent_dim, system.robot.nu
    ctrl_fn = jacobians.make_jacobian_fn(system, "fd", centred=centred)  # its controller derivative only
    model = robot.mj_model_for(system.params)
    datas = [mujoco.MjData(model) for _ in range(threads)]
    pool = ThreadPoolExecutor(threads) if threads > 1 else None

    def rows(data, states, ctrls, dctrl, idx, out):
        a, b = np.zeros((d, d)), np.zeros((d, nu))
        for i in idx:
            robot.load_c(data, states[i])
            data.ctrl[:] = ctrls[i]
            out[i] = jacobians.closed_loop_fd(model, data, robot.substeps, 1e-6, centred, dctrl[i], a, b)

    def call(states, params):
        ctrls, dctrl, _ = ctrl_fn.controller_terms(states, params)  # no controller state in these robots
        out = np.empty((len(states), d, d))
        chunks = [c for c in np.array_split(np.arange(len(states)), threads) if c.size]
        if pool is None:
            rows(datas[0], states, ctrls, dctrl, chunks[0], out)
        else:
            for done in [pool.submit(rows, data, states, ctrls, dctrl, c, out) for c, data in zip(chunks, datas)]:
                done.result()
        return out

    def close():
        if pool is not None:
            pool.shutdown()
        ctrl_fn.close()

    call.close = close
    return call


def rollouts_only_fn(system, centred: bool, threads: int):
    """The fd backend's MuJoCo C rollout call alone, on the starts of ``states`` (prepared once, outside
    the timing): the part of a call that runs on the pool, without the serial numpy and JAX around it."""
    fn = jacobians.make_jacobian_fn(system, "fd", centred=centred, threads=threads)
    plant, model = fn._plant, fn._fd_model(system.params)
    prepared = {}

    def call(states, params):
        if "args" not in prepared:
            prepared["args"] = plant._prepare(model, states, fn.controller_terms(states, params)[0])[1:]
        start, control, out = prepared["args"]
        plant._pool.rollout([model] * len(start), plant._datas, start, control, control_spec=fd_rollout.CTRL,
                            skip_checks=True, nstep=plant.substeps, state=out)

    call.close = fn.close
    return call


def ceiling_rows(system, threads_list, repeats: int, seconds: float = 0.1) -> list[dict]:
    """The host's own limit: T independent rollouts of about ``seconds`` each (nothing shared, nothing
    serial) on T MuJoCo C threads against one on one thread; speed-up = T · t(1) / t(T)."""
    model = system.robot.mj_model_for(system.params)
    data = mujoco.MjData(model)
    start = np.empty(mujoco.mj_stateSize(model, fd_rollout.FULLPHYSICS))
    mujoco.mj_getState(model, data, start, fd_rollout.FULLPHYSICS)
    probe = _timed(lambda: [mujoco.mj_step(model, data) for _ in range(200)]) / 200
    nstep = max(100, int(seconds / probe))
    rows, base = [], None
    for threads in threads_list:
        pool = rollout.Rollout(nthread=threads if threads > 1 else 0)
        datas = [mujoco.MjData(model) for _ in range(threads)]
        starts = np.repeat(start[None], threads, axis=0)
        out = np.empty((threads, nstep, start.size))
        call = lambda: pool.rollout([model] * threads, datas, starts, nstep=nstep, state=out,  # noqa: E731
                                    chunk_size=1, skip_checks=True)
        seconds = _median_seconds(call, repeats)
        pool.close()
        base = seconds if base is None else base
        rows.append(dict(robot=system.name, threads=threads, speedup=threads * base / seconds))
        print(rows[-1], flush=True)
    return rows


def _timed(call) -> float:
    start = time.perf_counter()
    call()
    return time.perf_counter() - start


def ceiling_table(rows: list[dict]) -> str:
    lines = ["Ceiling: T independent rollouts of about 0.1 s each on T threads against one on one thread.", "",
             "| robot | threads | speed-up | efficiency |", "|---|---|---|---|"]
    lines += [f"| {r['robot']} | {r['threads']} | {r['speedup']:.2f} | {r['speedup'] / r['threads']:.2f} |" for r in rows]
    return "\n".join(lines) + "\n"


def _median_seconds(call, repeats: int) -> float:
    """Median wall seconds of ``call()`` over ``repeats`` calls after one warm-up (compiles, scratch data)."""
    call()
    return statistics.median(_timed(call) for _ in range(repeats))


def fd_rows(system, threads_list, impls, differences, n_states: int, repeats: int) -> list[dict]:
    states = jacobians.c_trajectory(system, system.params, WARM_STEPS + n_states)[WARM_STEPS:]
    rows = []
    for impl in impls:
        for diff in differences:
            base = None
            for threads in threads_list:
                centred = diff == "centred"
                if impl == "rollout":
                    fn = jacobians.make_jacobian_fn(system, "fd", centred=centred, threads=threads)
                    ctrl_s = _median_seconds(lambda: fn.controller_terms(states, system.params), repeats)
                elif impl == "rollouts-only":
                    fn, ctrl_s = rollouts_only_fn(system, centred, threads), float("nan")
                else:
                    fn, ctrl_s = loop_fn(system, centred, threads), float("nan")
                per = _median_seconds(lambda: fn(states, system.params), repeats) / n_states
                fn.close()
                base = per if base is None else base
                rows.append(dict(robot=system.name, d=system.tangent_dim, nu=system.robot.nu,
                                 substeps=system.robot.substeps, impl=impl, diff=diff, threads=threads,
                                 us=per * 1e6, speedup=base / per, ctrl_us=ctrl_s / n_states * 1e6))
                print(rows[-1], flush=True)
    return rows


def fd_table(rows: list[dict], argv: list[str], n_states: int) -> str:
    lines = [f"Command: `bench/scaling.py {' '.join(argv)}`", "",
             f"Host: {platform.machine()}, {os.cpu_count()} CPU cores, python {platform.python_version()}, "
             f"mujoco {mujoco.__version__}; load average at the end {os.getloadavg()[0]:.1f}; "
             f"{n_states} states per call.", "",
             "| robot (d, nu, substeps) | implementation | differences | threads | µs per Jacobian | "
             "speed-up over 1 thread | efficiency (speed-up / threads) | controller part [µs] |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ctrl = "—" if np.isnan(r["ctrl_us"]) else f"{r['ctrl_us']:.1f}"
        lines.append(f"| {r['robot']} ({r['d']}, {r['nu']}, {r['substeps']}) | {r['impl']} | {r['diff']} | "
                     f"{r['threads']} | {r['us']:.1f} | {r['speedup']:.2f} | {r['speedup'] / r['threads']:.2f} | "
                     f"{ctrl} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    import sys
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", default=None, help="also write the table here (default: print only)")
    parser.add_argument("--append", action="store_true", help="add this run's table to --out")
    parser.add_argument("--fd-threads", nargs="+", type=int, default=None,
                        help="fd thread-scaling mode: these thread counts (the first is the baseline)")
    parser.add_argument("--robots", nargs="+", default=["quadruped", "spider"])
    parser.add_argument("--models", nargs="+", default=[], metavar="MODEL=SPEC")
    parser.add_argument("--impls", nargs="+", default=["rollout", "loop"], choices=["rollout", "rollouts-only", "loop"])
    parser.add_argument("--differences", nargs="+", default=["forward", "centred"],
                        choices=jacobians.FD_DIFFERENCES)
    parser.add_argument("--states", type=int, default=128, help="states per fd call")
    parser.add_argument("--ceiling", action="store_true",
                        help="also time independent long rollouts on each thread count (the host's limit)")
    args = parser.parse_args(argv)
    if args.fd_threads is None:
        table = estimator_table(args.repeats)
    else:
        from lyap_monitor.systems import closed_loop
        rows, ceiling = [], []
        for entry in args.robots + args.models:
            model, _, spec = entry.partition("=")
            system = systems.get(entry) if entry in args.robots else closed_loop.load(model, spec or None)
            rows += fd_rows(system, args.fd_threads, args.impls, args.differences, args.states, args.repeats)
            ceiling += ceiling_rows(system, args.fd_threads, args.repeats) if args.ceiling else []
        table = fd_table(rows, argv, args.states) + ("\n" + ceiling_table(ceiling) if ceiling else "")
    print(table)
    if args.out is None:
        return
    out = pathlib.Path(args.out)
    previous = out.read_text() + "\n" if args.append and out.exists() else ""
    out.write_text(previous + table)


if __name__ == "__main__":
    main()
