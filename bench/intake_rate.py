"""CPU time of the monitor's threads per second while JointState (+ Odometry) messages arrive.

    .venv/bin/python bench/intake_rate.py [--robots quadruped] [--models MODEL[=SPEC] ...]
        [--rates 500 1000] [--seconds 20] [--backend fd-forward-x2] [--label after]
        [--monitor-pythonpath DIR] [--out FILE --append]

A ``monitor`` process (the robot's own settings, the Jacobian ``--backend`` as
in ``bench/monitor_rate.py``) receives a replay of the robot's MuJoCo C
trajectory from this process, at each rate in messages of each topic per
second (a floating-base robot: one JointState and one Odometry per state).
Over the middle ``--seconds`` of each replay the script reads each thread's
CPU time (``/proc/<pid>/task/<tid>/schedstat``) and reports it as a share of
one core: the executor thread (subscriptions, decoding, checks, blocks), the
estimator thread, the rest of the process (DDS, MuJoCo threads).  The
monitor runs inside a wrapper that names its Python threads' native ids in a
file and then calls ``lyap_monitor.nodes.monitor.main``.
``--monitor-pythonpath DIR`` runs the monitor from another checkout (a
before/after comparison in one run).  Prints a markdown table.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import lyap_monitor  # noqa: F401  (float64, XLA flag)
from lyap_monitor import jacobians
from lyap_monitor.nodes import demo, domain
from monitor_rate import (MODEL_WINDOW_HOP, WINDOW_HOP, Listener, Publisher, build_messages, robot_under_test,
                          wait_ready)

# Runs the monitor and writes {thread name: native id} to argv[1] every 0.5 s.
WRAPPER = """
import json, os, sys, threading, time
def report(path):
    while True:
        with open(path + ".tmp", "w") as f:
            json.dump({t.name: t.native_id for t in threading.enumerate()}, f)
        os.replace(path + ".tmp", path)
        time.sleep(0.5)
threading.Thread(target=report, args=(sys.argv[1],), name="thread-report", daemon=True).start()
sys.argv = ["monitor"] + sys.argv[2:]
from lyap_monitor.nodes import monitor
sys.exit(monitor.main())
"""


def cpu_ns(pid: int) -> dict[int, int]:
    """``{tid: ns on CPU}`` of every thread of ``pid``."""
    out = {}
    for task in pathlib.Path(f"/proc/{pid}/task").iterdir():
        try:
            out[int(task.name)] = int((task / "schedstat").read_text().split()[0])
        except (FileNotFoundError, ProcessLookupError):
            pass  # the thread ended
    return out


def start(robot_args, backend: str, window: int, hop: int, ids: str, pythonpath: str | None, log):
    name, _, threads = backend.partition("-x")
    backend, _, differences = name.partition("-")
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    args = [sys.executable, "-c", WRAPPER, ids, "--ros-args", *robot_args, "-p", f"backend:={backend}",
            "-p", f"fd_differences:={differences or 'centred'}", "-p", f"fd_threads:={threads or 1}",
            "-p", f"max_threads:={threads or 1}",  # the setting's name since the merge of 21 Dec; both for before/after
            "-p", f"window:={window}", "-p", f"hop:={hop}", "-p", "transient:=0",
            "-p", "param_source:=own", "-p", "queue_depth:=5000"]
    # ``-c`` puts the working directory first on sys.path: run in the checkout whose monitor is wanted.
    return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, env=env,
                            cwd=pythonpath)


def measure(proc, ids_path: str, publisher, listener, messages, rate: float, seconds: float) -> dict:
    """Replay ``messages`` at ``rate``; CPU shares of the monitor's threads over the middle ``seconds``."""
    import threading
    margin = 3.0
    count = min(len(messages), int(rate * (seconds + 2 * margin)))
    result = {}

    def sample():
        time.sleep(margin)
        before, t0 = cpu_ns(proc.pid), time.perf_counter()
        time.sleep(seconds)
        after, t1 = cpu_ns(proc.pid), time.perf_counter()
        result.update(before=before, after=after, wall=t1 - t0)

    sampler = threading.Thread(target=sample)
    received = listener.counters()["samples_received"]
    sampler.start()
    publisher.replay(messages[:count], rate)
    sampler.join()
    time.sleep(2.5)  # the monitor's 1 Hz diagnostics
    received = listener.counters()["samples_received"] - received
    names = json.loads(pathlib.Path(ids_path).read_text())
    used = {tid: result["after"][tid] - result["before"].get(tid, 0) for tid in result["after"]}
    share = {name: used.get(tid, 0) / 1e9 / result["wall"] for name, tid in names.items()}
    total = sum(used.values()) / 1e9 / result["wall"]
    return dict(rate=rate, sent=count, received=received, executor=share.get("executor", float("nan")),
                estimator=share.get("estimator", float("nan")),
                other=total - share.get("executor", 0) - share.get("estimator", 0), total=total)


def run(entry: str, is_model: bool, args) -> list[dict]:
    system, robot_args, _, _ = robot_under_test(entry, is_model)
    window, hop = MODEL_WINDOW_HOP if is_model else WINDOW_HOP[entry]
    log = tempfile.NamedTemporaryFile("w+", prefix=f"bench-intake-{system.name}-", suffix=".log", delete=False)
    ids = log.name + ".threads.json"
    proc = start(robot_args, args.backend, window, hop, ids, args.monitor_pythonpath, log)
    publisher, listener = Publisher(), Listener(system.name)
    rows = []
    try:
        wait_ready(proc, log.name)
        n = int(max(args.rates) * (args.seconds + 6.0))
        messages = build_messages(system, jacobians.c_trajectory(system, system.params, n))
        time.sleep(2.0)  # discovery
        for rate in args.rates:
            row = measure(proc, ids, publisher, listener, messages, rate, args.seconds)
            row.update(robot=f"{system.name} (d={system.tangent_dim})", label=args.label,
                       topics=2 if messages[0][1] is not None else 1, backend=args.backend)
            rows.append(row)
            print(row, flush=True)
            time.sleep(2.0)
    finally:
        listener.close()
        publisher.close()
        demo.stop(proc)
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| monitor | robot | backend | states/s | messages/s | JointStates received / sent | "
             "executor thread [% of a core] | "
             "executor µs per state | estimator thread [%] | other threads (DDS, FD pool) [%] | process [%] |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['label']} | {r['robot']} | {r['backend']} | {r['rate']:.0f} | "
                     f"{r['rate'] * r['topics']:.0f} | {r['received']} / {r['sent']} | {100 * r['executor']:.1f} | "
                     f"{1e6 * r['executor'] / r['rate']:.0f} | {100 * r['estimator']:.1f} | "
                     f"{100 * r['other']:.1f} | {100 * r['total']:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", nargs="+", default=None, help="built-in robots (default: quadruped)")
    parser.add_argument("--models", nargs="+", default=[], metavar="MODEL[=SPEC]")
    parser.add_argument("--rates", nargs="+", type=float, default=[500.0, 1000.0], help="states per second")
    parser.add_argument("--seconds", type=float, default=20.0, help="measured part of each replay [s]")
    parser.add_argument("--backend", default="fd-forward-x2", help="as bench/monitor_rate.py --backends")
    parser.add_argument("--label", default="this checkout", help="first column of the table")
    parser.add_argument("--monitor-pythonpath", default=None, help="run the monitor from this checkout")
    parser.add_argument("--out", default=None)
    parser.add_argument("--append", action="store_true")
    args = parser.parse_args(argv)
    domain.use_private()  # the test harness's lock: a suite running beside this benchmark keeps off its domain
    robots = args.robots if args.robots is not None else ([] if args.models else ["quadruped"])
    rows = []
    for entry, is_model in [(r, False) for r in robots] + [(m, True) for m in args.models]:
        rows += run(entry, is_model, args)
    text = table(rows)
    print(text)
    if args.out:
        out = pathlib.Path(args.out)
        section = (f"`{' '.join(['bench/intake_rate.py', *(argv or sys.argv[1:])])}` (load average at the "
                   f"end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)\n\n{text}\n")
        out.write_text((out.read_text() + "\n" if args.append and out.exists() else "") + section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
