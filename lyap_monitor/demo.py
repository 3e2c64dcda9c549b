"""Live demo: simulator + monitor on a private ROS domain, printing the spectrum.

    python -m lyap_monitor.demo [--robot manipulator] [--duration S] [--domain N]

Starts the ``simulator`` and ``monitor`` executables of this environment as
separate process groups on a private ``ROS_DOMAIN_ID`` (localhost discovery
only), subscribes to ``/monitor/spectrum`` and ``/diagnostics``, and prints
one line per window: the window exponents [1/s], their sum L_λ [1/s] (the
value ``/monitor/robustness`` carries) and the monitor's latest diagnostic
level and message.  It stops on Ctrl-C (or
after ``--duration`` seconds of output) and then stops both nodes cleanly
(SIGINT to each process group).  Needs nothing but this Python environment.
"""
from __future__ import annotations

import argparse
import os
import pathlib
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time

LEVELS = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m lyap_monitor.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="manipulator", help="robot to simulate (default manipulator)")
    parser.add_argument("--duration", type=float, default=None,
                        help="seconds to print after the first spectrum (default: until Ctrl-C)")
    parser.add_argument("--domain", type=int, default=None, help="ROS_DOMAIN_ID (default: random in 1-101)")
    parser.add_argument("--startup-timeout", type=float, default=300.0,
                        help="seconds to wait for the first spectrum (JIT compile included)")
    return parser.parse_args(argv)


def config_file(robot: str) -> pathlib.Path | None:
    """``config/<robot>.yaml`` of the source tree, or of the installed package share, if any."""
    candidates = [pathlib.Path(__file__).resolve().parents[1] / "config" / f"{robot}.yaml"]
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            candidates.append(pathlib.Path(get_package_share_directory("lyap_monitor")) / "config"
                              / f"{robot}.yaml")
        except (PackageNotFoundError, OSError):  # OSError: no AMENT_PREFIX_PATH (pip install)
            pass
    except ImportError:
        pass
    return next((c for c in candidates if c.is_file()), None)


def start(executable: str, robot: str, env: dict, log) -> subprocess.Popen:
    """A node executable next to this interpreter, as its own process group, logging to ``log``.

    The robot's ``config/<robot>.yaml`` is loaded as the parameter file when it
    exists (it picks the fast backends per robot); ``robot`` is set explicitly.
    """
    exe = pathlib.Path(sys.executable).parent / executable
    args = [str(exe)] if exe.exists() else [sys.executable, "-m", f"lyap_monitor.nodes.{executable}"]
    ros_args = ["--ros-args"]
    config = config_file(robot)
    if config is not None:
        ros_args += ["--params-file", str(config)]
    return subprocess.Popen([*args, *ros_args, "-p", f"robot:={robot}"], env=env,
                            start_new_session=True, stdout=log, stderr=subprocess.STDOUT)


def stop(proc: subprocess.Popen, timeout: float = 15.0) -> int:
    """SIGINT the process group; SIGKILL if it has not ended within ``timeout`` s."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode


def main(argv=None) -> int:
    args = parse_args(argv)
    domain = args.domain if args.domain is not None else random.randint(1, 101)
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray

    stopping = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stopping.set())
    print(f"demo: robot={args.robot} ROS_DOMAIN_ID={domain}; starting simulator and monitor "
          "(JIT compile takes a while)...", flush=True)
    logs = [tempfile.NamedTemporaryFile("w+", prefix=f"lyap-demo-{name}-", suffix=".log", delete=False)
            for name in ("simulator", "monitor")]
    procs = [start(name, args.robot, dict(os.environ), log)
             for name, log in zip(("simulator", "monitor"), logs)]
    print("demo: node logs in " + ", ".join(log.name for log in logs), flush=True)
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    node = Node("demo_viewer", context=context)
    latest = {"spectrum": None, "windows": 0}
    first = threading.Event()

    def on_spectrum(msg):
        latest["spectrum"] = [round(v, 3) for v in msg.data]

    def on_diagnostics(msg):
        # The monitor publishes each window's ~/spectrum and then its /diagnostics; a line is
        # printed when the diagnostics report a new window, with that window's spectrum and
        # level.  L_lambda is the sum of the window exponents (what ~/robustness carries).
        for status in msg.status:
            if status.name != f"lyap_monitor: {args.robot}":
                continue
            values = {kv.key: kv.value for kv in status.values}
            windows = int(values.get("windows_computed", 0))
            if latest["spectrum"] is None or windows <= latest["windows"]:
                continue
            latest["windows"] = windows
            level = int.from_bytes(status.level, "little") if isinstance(status.level, bytes) \
                else int(status.level)
            print(f"spectrum [1/s] {latest['spectrum']}  L_lambda {float(values['robustness']):+.3f} 1/s  "
                  f"{LEVELS.get(level, '?')}: {status.message}", flush=True)
            first.set()

    node.create_subscription(Float64MultiArray, "/monitor/spectrum", on_spectrum, 10)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    status = 0
    try:
        deadline = time.monotonic() + args.startup_timeout
        while not first.is_set() and not stopping.is_set():
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                failed = [log for p, log in zip(procs, logs) if p.poll() is not None]
                detail = pathlib.Path(failed[0].name).read_text()[-2000:] if failed else "timed out"
                print(f"demo: no spectrum arrived: {detail}", file=sys.stderr)
                status = 1
                break
            stopping.wait(0.2)
        end = None if args.duration is None else time.monotonic() + args.duration
        while status == 0 and not stopping.is_set() and (end is None or time.monotonic() < end):
            stopping.wait(0.2)
    finally:
        executor.shutdown(timeout_sec=5.0)
        spinner.join(timeout=5.0)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        codes = [stop(p) for p in procs]
        print(f"demo: stopped simulator and monitor (exit status {codes})", flush=True)
    return status


if __name__ == "__main__":
    sys.exit(main())
