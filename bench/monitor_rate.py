"""Highest JointState rate the monitor sustains, and its spectrum latency.

    .venv/bin/python bench/monitor_rate.py [--robots manipulator quadruped] [--backends mjx fd fd-forward]
        [--models MODEL[=SPEC] ...] [--seconds 4] [--out bench/monitor_rate.md]

``--models`` adds users' robots (an MJCF/URDF file, optionally ``=`` a
controller spec), run by the monitor from its ``model``/``controller``
parameters, e.g. the test models
``test/models/quad12.xml=bench/specs/quad12_pd.yaml``.

For each robot and Jacobian backend, a ``monitor`` process is started on a
private ROS domain.  This script replays a precomputed trajectory of the
robot (MuJoCo C twin of the step, one state per step, stamps dt apart) as
``/joint_states`` (+ ``/odom`` for a floating base) at increasing rates for
``--seconds`` each.  Each replay restarts the monitor's window (the stamps
jump back to 0).  From the monitor's ``/diagnostics`` counters:

* received: JointState messages the monitor counted, of those sent;
* gaps: window restarts on a stamp gap (a lost message) or on backlog;
* windows: estimator updates computed, of ``sent / hop`` expected;
* sampled fraction (min and mean of the monitor's /diagnostics during the
  replay), subsampled blocks, the median published standard error of L_λ;
* L_λ against the full-window value computed here offline from the same
  states with the same backend: the share of subsampled windows within 2
  published standard errors, and the largest difference of the exact ones;
* the monitor process's CPU time per second of replay [cores], and the
  publisher's (its thread sleeps to each message's time, as a driver waits
  for its next cycle, and publishes prebuilt CDR bytes; before 2026-12-21 it
  spun and converted each message, taking a core at 5 kHz).

A rate is *sustained* when every message arrived, no window restarted,
every update was computed, and the latency did not grow over the replay
(median of the last quarter of windows minus that of the first < 100 ms;
otherwise a backlog is building up and would eventually overflow).  Latency
is measured end to end: from publishing the last state of a hop (this
process) to receiving its ``~/robustness`` (every published window has one,
with or without a spectrum) in a separate listener process, so that
publishing does not delay the receipt (median and 95th
percentile, ms); and the monitor's own receive→publish time.

Prints a markdown table (and writes it to ``--out``).
"""
from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

import lyap_monitor  # noqa: F401  (float64, XLA flag)
from lyap_monitor import jacobians, message_fields, systems
from lyap_monitor.nodes import demo, domain

RATES = {"manipulator": (1000, 2000, 4000, 5000, 6000, 8000), "quadruped": (100, 200, 400, 500, 700, 1000),
         "spider": (100, 200, 500, 700, 1000)}
MODEL_RATES = (250, 500, 750, 1000, 1500, 2000)  # a user's model
MODEL_WINDOW_HOP = (1000, 50)
MAX_LATENCY_GROWTH_MS = 100.0  # a backlog that keeps growing is not sustained
WINDOW_HOP = {"manipulator": (1000, 100), "quadruped": (500, 50), "spider": (500, 50)}


def build_messages(system, xs):
    """Prebuilt JointState (and Odometry) messages for the states ``xs``, stamped i·dt."""
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import JointState
    layout = message_fields.layout_for(system)
    out = []
    for i, x in enumerate(xs):
        sec, ns = message_fields.seconds_to_stamp(i * system.dt if not layout.has_clock else x[-1])
        js = JointState(name=list(layout.joint_names))
        js.header.stamp.sec, js.header.stamp.nanosec = sec, ns
        pos, vel = message_fields.joint_fields(x, layout)
        js.position, js.velocity = pos.tolist(), vel.tolist()
        odom = None
        if layout.floating_base:
            p, q, lin, ang = message_fields.odometry_fields(x, layout)
            odom = Odometry()
            odom.header.stamp = js.header.stamp
            pose, twist = odom.pose.pose, odom.twist.twist
            pose.position.x, pose.position.y, pose.position.z = p.tolist()
            pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = q.tolist()
            twist.linear.x, twist.linear.y, twist.linear.z = lin.tolist()
            twist.angular.x, twist.angular.y, twist.angular.z = ang.tolist()
        out.append((js, odom))
    return out


def serialized(messages) -> list[tuple[bytes, bytes | None]]:
    """The CDR bytes of `build_messages`' pairs: published as they are, like a driver's prebuilt
    buffers (rclpy's message conversion per publish would make this process, not the monitor, the
    load on the machine)."""
    from rclpy.serialization import serialize_message
    return [(serialize_message(js), None if odom is None else serialize_message(odom)) for js, odom in messages]


class Publisher:
    """The replay publisher, on its own rclpy context in this process."""

    def __init__(self):
        import rclpy
        from nav_msgs.msg import Odometry
        from rclpy.context import Context
        from rclpy.node import Node
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        self.rclpy = rclpy
        self.context = Context()
        rclpy.init(context=self.context, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
        self.node = Node("rate_bench", context=self.context)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_js = self.node.create_publisher(JointState, "/joint_states", qos)
        self.pub_odom = self.node.create_publisher(Odometry, "/odom", qos)

    def replay(self, messages, rate: float) -> np.ndarray:
        """Publish ``messages`` at ``rate`` Hz: (JointState, Odometry or None) pairs, as message objects
        or as their CDR bytes (`serialized`); returns the publish times (perf_counter)."""
        times = np.empty(len(messages))
        period = 1.0 / rate
        start = time.perf_counter()
        for i, (js, odom) in enumerate(messages):
            target = start + i * period
            lag = target - time.perf_counter()
            if lag > 0:  # sleep, as a robot's driver waits for its next cycle (a spin would take a core)
                time.sleep(lag)
            if odom is not None:
                self.pub_odom.publish(odom)
            self.pub_js.publish(js)
            times[i] = time.perf_counter()
        return times

    def close(self):
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


def listen(robot: str) -> None:
    """``--listen ROBOT``: print ``robustness <perf_counter> <value>`` per ``/monitor/robustness``,
    ``stderr <value>`` per ``/monitor/robustness_stderr`` and ``status <json>`` per diagnostics
    status of the monitor, until stdin closes.

    A process of its own, so that the publisher's busy loop in the parent cannot
    delay the receive times (perf_counter is CLOCK_MONOTONIC, the same clock in
    every process of the machine).
    """
    import json

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import Float64
    rclpy.init()
    node = Node("rate_bench_listener")
    name = f"lyap_monitor: {robot}"

    def on_diag(msg):
        for s in msg.status:
            if s.name == name:
                print("status", json.dumps({kv.key: kv.value for kv in s.values}), flush=True)

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    node.create_subscription(Float64, "/monitor/robustness",
                             lambda m: print("robustness", time.perf_counter(), repr(m.data), flush=True), 100)
    node.create_subscription(Float64, "/monitor/robustness_stderr",
                             lambda m: print("stderr", repr(m.data), flush=True), 100)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    print("listening", flush=True)
    sys.stdin.read()
    executor.shutdown(timeout_sec=5.0)
    # A spinner still inside rclpy's wait when the interpreter exits aborts the process
    # ("terminate called without an active exception"): join it first.
    spinner.join(timeout=5.0)
    node.destroy_node()
    rclpy.try_shutdown()


class Listener:
    """A `listen` subprocess; its spectrum receive times and the monitor's last diagnostics counters."""

    def __init__(self, robot: str):
        import json
        self._json = json
        self.proc = subprocess.Popen([sys.executable, __file__, "--listen", robot], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=dict(os.environ))
        self.status: dict | None = None
        self.statuses: list[dict] = []
        self.spectra: list[float] = []  # receive times of ~/robustness (one per published window)
        self.values: list[float] = []
        self.stderrs: list[float] = []
        self.ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()
        if not self.ready.wait(60.0):
            raise RuntimeError("listener did not start")

    def _read(self):
        for line in self.proc.stdout:
            kind, _, rest = line.partition(" ")
            if kind == "robustness":
                t, value = rest.split()
                self.spectra.append(float(t))
                self.values.append(float(value))
            elif kind == "stderr":
                self.stderrs.append(float(rest))
            elif kind == "status":
                self.status = self._json.loads(rest)
                self.statuses.append(self.status)
            elif kind.strip() == "listening":
                self.ready.set()

    def counters(self) -> dict:
        s = self.status or {}
        return {k: int(s.get(k, 0)) for k in ("samples_received", "windows_computed", "restart_stamp_gap",
                                               "restart_backlog", "subsampled_blocks")}

    def close(self):
        self.proc.stdin.close()
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def start_monitor(robot_args: list[str], backend: str, window: int, hop: int, log) -> subprocess.Popen:
    """``robot_args``: the ``-p`` arguments that choose the robot; ``backend`` is ``mjx``, ``fd``
    (centred differences) or ``fd-forward``, each optionally with ``xN`` for ``max_threads`` N
    (``fd-forward-x2``)."""
    exe = pathlib.Path(sys.executable).parent / "monitor"
    name, _, threads = backend.partition("-x")
    backend, _, differences = name.partition("-")
    args = [str(exe), "--ros-args", *robot_args, "-p", f"backend:={backend}",
            "-p", f"fd_differences:={differences or 'centred'}", "-p", f"max_threads:={threads or 1}",
            "-p", f"window:={window}", "-p", f"hop:={hop}", "-p", "transient:=0",
            "-p", "param_source:=own", "-p", "queue_depth:=5000"]
    return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                            env=dict(os.environ))


def robot_under_test(entry: str, is_model: bool):
    """``(system, monitor -p arguments, (window, hop), rate ladder)`` of a built-in robot or a ``MODEL[=SPEC]``."""
    if not is_model:
        return systems.get(entry), ["-p", f"robot:={entry}"], WINDOW_HOP[entry], RATES[entry]
    from lyap_monitor.systems import closed_loop
    model, _, spec = entry.partition("=")
    model, spec = str(pathlib.Path(model).resolve()), spec and str(pathlib.Path(spec).resolve())
    args = ["-p", f"model:={model}"] + (["-p", f"controller:={spec}"] if spec else [])
    return closed_loop.load(model, spec or None), args, MODEL_WINDOW_HOP, MODEL_RATES


def run(entry: str, is_model: bool, backend: str, seconds: float, rates) -> list[dict]:
    system, robot_args, (window, hop), ladder = robot_under_test(entry, is_model)
    robot, rates = system.name, rates or ladder
    log = tempfile.NamedTemporaryFile("w+", prefix=f"bench-monitor-{robot}-{backend}-", suffix=".log",
                                      delete=False)
    proc = start_monitor(robot_args, backend, window, hop, log)
    rows = []
    publisher, bench = Publisher(), Listener(robot)
    try:
        startup = wait_ready(proc, log.name)
        n = int(max(rates) * seconds)
        n -= n % hop
        xs = jacobians.c_trajectory(system, system.params, n)
        messages = build_messages(system, xs)
        full = full_window_values(system, received_states(system, messages, hop), backend, window, hop)
        wire = serialized(messages)
        time.sleep(2.0)  # discovery
        for rate in rates:
            count = int(rate * seconds) - int(rate * seconds) % hop
            before = bench.counters()
            first_spectrum, first_status = len(bench.spectra), len(bench.statuses)
            first_value, first_stderr = len(bench.values), len(bench.stderrs)
            cpu_before, publisher_before = cpu_seconds(proc.pid), time.thread_time()
            sent_at = publisher.replay(wire[:count], rate)
            span = sent_at[-1] - sent_at[0] if count > 1 else float("nan")
            cpu = (cpu_seconds(proc.pid) - cpu_before) / span
            publisher_cpu = (time.thread_time() - publisher_before) / span
            time.sleep(3.0 + 2 * hop / rate)
            after = bench.counters()
            delta = {k: after[k] - before[k] for k in after}
            got = bench.spectra[first_spectrum:]
            ends = sent_at[window - 1::hop]  # only full windows are published: the first after `window` states
            k = min(len(got), len(ends))
            latency = (np.asarray(got[:k]) - ends[:k]) * 1e3 if k else np.array([np.nan])
            q = max(1, k // 4)
            growth = float(np.median(latency[-q:]) - np.median(latency[:q])) if k else float("nan")
            sustained = (delta["samples_received"] == count and delta["restart_stamp_gap"] == 0
                         and delta["restart_backlog"] == 0 and delta["windows_computed"] == count // hop
                         and growth < MAX_LATENCY_GROWTH_MS)
            quality = compare(bench.values[first_value:], bench.stderrs[first_stderr:], full)
            fractions = [float(st["sampled_fraction"]) for st in bench.statuses[first_status:]
                         if st.get("sampled_fraction", "nan") != "nan"]
            rows.append(dict(robot=f"{robot} (d={system.tangent_dim})", backend=backend, rate=rate, sent=count,
                             achieved=count / (sent_at[-1] - sent_at[0]) if count > 1 else float("nan"),
                             received=delta["samples_received"], gaps=delta["restart_stamp_gap"]
                             + delta["restart_backlog"], windows=delta["windows_computed"],
                             expected=count // hop, growth=growth, lat_med=float(np.median(latency)),
                             lat_p95=float(np.percentile(latency, 95)),
                             internal=float((bench.status or {}).get("publish_latency_p50_ms", "nan")),
                             internal_p95=float((bench.status or {}).get("publish_latency_p95_ms", "nan")),
                             fraction_min=min(fractions, default=float("nan")),
                             fraction_mean=float(np.mean(fractions)) if fractions else float("nan"),
                             subsampled=delta["subsampled_blocks"], cpu=cpu, publisher_cpu=publisher_cpu, **quality,
                             sustained=sustained, startup=startup))
            print(rows[-1], flush=True)
    finally:
        bench.close()
        publisher.close()
        demo.stop(proc)
    return rows


def wait_ready(proc: subprocess.Popen, log_path: str, timeout: float = 600.0) -> float:
    """Seconds until the monitor ``proc`` logs "ready" in ``log_path``; its log's tail if it exits or times out."""
    t0 = time.perf_counter()
    while "ready" not in pathlib.Path(log_path).read_text():
        if proc.poll() is not None or time.perf_counter() - t0 > timeout:
            raise RuntimeError(pathlib.Path(log_path).read_text()[-3000:])
        time.sleep(0.2)
    return time.perf_counter() - t0


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (and its reaped children: none here) from /proc."""
    fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def received_states(system, messages, hop: int) -> np.ndarray:
    """``(n, state_dim)`` the states the monitor rebuilds from the replayed ``messages`` (its own
    `samples.SampleStream`): fields a JointState does not carry are not the simulator's."""
    from lyap_monitor import samples
    stream = samples.SampleStream(message_fields.layout_for(system), dt=system.dt, hop=hop)
    blocks = []
    for js, odom in messages:
        if odom is not None:
            stream.add_odometry_message(odom)
        block = stream.add_joint_state_message(js)
        if block is not None:
            blocks.append(block.states)
    return np.concatenate(blocks)


def full_window_values(system, xs: np.ndarray, backend: str, window: int, hop: int) -> np.ndarray:
    """Offline L_λ [1/s] of every full window of the states ``xs`` (as received), from all their Jacobians.

    The k-th is the window ending at state ``window − 1 + k·hop``, the one the
    monitor publishes k-th after a replay starts (same backend and differences).
    """
    from lyap_monitor import samples
    name = backend.partition("-x")[0]
    fn = jacobians.make_jacobian_fn(system, name.partition("-")[0], centred=name.partition("-")[2] != "forward")
    log_det, valid = samples.log_abs_det(*fn(xs, system.params))
    ends = range(window, xs.shape[0] + 1, hop)
    return np.array([log_det[e - window:e][valid[e - window:e]].mean() / system.dt for e in ends])


def compare(values: list[float], stderrs: list[float], full: np.ndarray) -> dict:
    """The published L_λ against the offline full-window values: share within 2 published standard
    errors (subsampled windows), largest difference of the exact ones (standard error 0)."""
    k = min(len(values), len(stderrs), len(full))
    v, se, f = np.asarray(values[:k]), np.asarray(stderrs[:k]), full[:k]
    sampled = se > 0
    return dict(within_2se=float(np.mean(np.abs(v - f)[sampled] <= 2 * se[sampled])) if sampled.any()
                else float("nan"),
                exact_diff=float(np.max(np.abs(v - f)[~sampled])) if (~sampled).any() else float("nan"),
                stderr_med=float(np.median(se[sampled])) if sampled.any() else 0.0, compared=k)


def table(rows: list[dict]) -> str:
    lines = ["| robot | backend | target Hz | achieved Hz | received / sent | window restarts | "
             "windows / expected | latency median / p95 [ms] | latency growth [ms] | monitor recv→pub median / p95 [ms] | "
             "sampled fraction min / mean | subsampled blocks | L_λ stderr median [1/s] | "
             "within 2 SE of offline full / exact windows max diff [1/s] | monitor / publisher CPU [cores] | sustained |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['robot']} | {r['backend']} | {r['rate']} | {r['achieved']:.0f} | "
                     f"{r['received']} / {r['sent']} | {r['gaps']} | {r['windows']} / {r['expected']} | "
                     f"{r['lat_med']:.1f} / {r['lat_p95']:.1f} | {r['growth']:.0f} | {r['internal']:.1f} / {r['internal_p95']:.1f} | "
                     f"{r['fraction_min']:.2f} / {r['fraction_mean']:.2f} | {r['subsampled']} | "
                     f"{r['stderr_med']:.3g} | {r['within_2se']:.0%} / {r['exact_diff']:.1e} ({r['compared']}) | "
                     f"{r['cpu']:.2f} / {r['publisher_cpu']:.2f} | {'yes' if r['sustained'] else 'no'} |")
    starts = sorted({(r['robot'], r['backend'], round(r['startup'], 1)) for r in rows})
    lines.append("")
    lines.append("Monitor start-up incl. JIT compile [s]: " + ", ".join(f"{a}/{b}: {c}" for a, b, c in starts))
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", nargs="+", default=None,
                        help="built-in robots (default: manipulator, unless --models are given)")
    parser.add_argument("--models", nargs="+", default=[], metavar="MODEL[=SPEC]",
                        help="users' robots: an MJCF/URDF file, optionally =controller spec")
    parser.add_argument("--backends", nargs="+", default=["mjx", "fd"],
                        help="mjx, fd (centred differences) or fd-forward; -xN: N fd threads")
    parser.add_argument("--seconds", type=float, default=4.0, help="replay length per rate [s]")
    parser.add_argument("--rates", nargs="+", type=float, default=None, help="override the rate ladder [Hz]")
    parser.add_argument("--out", default=None, help="also write the markdown table here")
    parser.add_argument("--append", action="store_true", help="append to --out instead of overwriting")
    parser.add_argument("--listen", metavar="ROBOT", help=argparse.SUPPRESS)  # the listener subprocess
    args = parser.parse_args(argv)
    if args.listen:
        listen(args.listen)
        return 0
    domain.use_private()  # the test harness's lock: a suite running beside this benchmark keeps off its domain
    rows = []
    robots = args.robots if args.robots is not None else ([] if args.models else ["manipulator"])
    for entry, is_model in [(r, False) for r in robots] + [(m, True) for m in args.models]:
        for backend in args.backends:
            rows += run(entry, is_model, backend, args.seconds, args.rates)
    text = table(rows)
    print(text)
    if args.out:
        load = os.getloadavg()[0]
        section = (f"`{' '.join(['bench/monitor_rate.py', *(argv or sys.argv[1:])])}` "
                   f"(load average at the end: {load:.1f} on {os.cpu_count()} cores)\n\n{text}\n")
        out = pathlib.Path(args.out)
        if args.append and out.exists():
            out.write_text(out.read_text() + "\n" + section)
        else:
            out.write_text("# Monitor rate benchmark\n\n" + section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
