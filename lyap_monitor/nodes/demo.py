"""Live demo: simulator + monitor on a private ROS domain, and a short story told to the robot.

    python -m lyap_monitor.nodes.demo [--robot manipulator] [--duration S] [--no-story]
                                      [--out demo_out] [--domain N]

Starts the ``simulator`` and ``monitor`` executables of this environment as
separate process groups on ``--domain``, else on an exported ``ROS_DOMAIN_ID``,
else on a private domain claimed with `lyap_monitor.nodes.domain`'s lock
(localhost discovery unless ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is exported).
Once the monitor's window is full it does to the robot what a user would,
through the simulator's services only (``~/perturb``, ``~/set_parameters``,
``~/get_parameters``, ``~/list_parameters``), and shows
what the monitor makes of it (`Story.plan`): baseline, push, damping doubled,
damping removed, an invalid (NaN) gain refused, nominal gains back.

Each action is announced on its own line when it is made.  A stage lasts a
number of the monitor's full windows, counted in its publications, so a slow
machine stretches the story instead of cutting it short.  Times are simulation
seconds since the first full window (windows: ``~/window_stamp``; actions: the
``/clock`` read after the service call returned).  A line is printed per full
window of a stage and at the first window of each level in it: the window
exponents [1/s], their sum L_λ [1/s] (what ``/monitor/robustness`` carries)
and the monitor's ``/diagnostics`` level and message; each stage ends with its
`demo_figure.StageSummary`.  At the end (or on Ctrl-C) it writes
``<out>/demo.csv`` and ``<out>/demo.png`` (`lyap_monitor.demo_figure`) and
stops both nodes with SIGINT to each process group.  ``--no-story`` only prints
every window until Ctrl-C or ``--duration``.  Needs nothing but this Python
environment.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import math
import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import threading
import time
from typing import Callable

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.srv import GetParameters, ListParameters, SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, Header
from std_srvs.srv import Trigger

from lyap_monitor import demo_figure, systems
from lyap_monitor.nodes import domain as ros_domain

LEVELS = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}
DAMPING_GAINS = ("Kd", "kd")  # the damping gain of the built-in robots, if a robot has one
DAMPING_UP = 2.0  # factor of the "damping doubled" stage
DAMPING_OFF = 0.01  # factor of the "damping removed" stage (manipulator: Kd 5 -> 0.05)
PUSH_SCALE = {"manipulator": 60.0}  # perturb_scale [rad/s] for the push; other robots keep their config's
SERVICE_TIMEOUT_S = 60.0


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m lyap_monitor.nodes.demo",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="manipulator", help="robot to simulate (default manipulator)")
    parser.add_argument("--duration", type=float, default=None,
                        help="seconds to run after the first full window (default: the story's length; "
                             "with --no-story until Ctrl-C); a shorter run ends the story early")
    parser.add_argument("--no-story", action="store_true",
                        help="do nothing to the robot: print every window, no CSV or picture")
    parser.add_argument("--out", default="demo_out", help="directory for demo.csv and demo.png")
    parser.add_argument("--domain", type=int, default=None,
                        help="ROS_DOMAIN_ID (default: an exported ROS_DOMAIN_ID, else a free one in 1-101)")
    parser.add_argument("--startup-timeout", type=float, default=600.0,
                        help="seconds to wait for the first full window (JIT compile included)")
    args = parser.parse_args(argv)
    if args.robot not in systems.robot_names():
        parser.error(f"--robot {args.robot!r} is not one of {systems.robot_names()}")
    if args.duration is not None and not args.duration > 0:
        parser.error(f"--duration must be positive; got {args.duration:g}")
    return args


def config_file(robot: str) -> pathlib.Path | None:
    """``config/<robot>.yaml`` of the source tree, or of the installed package share, if any."""
    candidates = [pathlib.Path(__file__).resolve().parents[2] / "config" / f"{robot}.yaml"]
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


class DemoError(Exception):
    """The nodes did not answer or ended: the demo stops with this one line."""


class Stopped(Exception):
    """Ctrl-C or the end of ``--duration`` during the story."""


@dataclasses.dataclass(frozen=True)
class Stage:
    """A story stage: ``act`` (None for the baseline) returns its announcement; then ``windows`` full windows.

    ``note``, from the stage's `demo_figure.StageSummary`, is printed at its
    end and written under its name in the picture.
    """

    name: str
    windows: int
    act: Callable[[], str] | None
    note: Callable[[demo_figure.StageSummary], str] | None = None


def _fmt(value) -> str:
    values = value if isinstance(value, (list, tuple)) else [value]
    text = ", ".join(f"{v:.4g}" for v in values)
    return f"[{text}]" if isinstance(value, (list, tuple)) else text


def _scaled(value, factor: float):
    return [v * factor for v in value] if isinstance(value, (list, tuple)) else value * factor


class Viewer:
    """The demo's node: window rows from the monitor's topics, the simulation time, service calls.

    The monitor publishes a window's ``~/window_stamp`` (stamp: its last
    state), then its ``~/spectrum``; its ``/diagnostics`` come at most every
    `lyap_monitor.nodes.monitor.DIAGNOSTICS_PERIOD_S` (a new ``windows_computed``; the 1 Hz
    repeats are skipped).  Stamps and spectra are paired first in, first out;
    a new status takes every pair waiting, each a row with that status's level
    and message (the level of a window up to a period before it).  A row is the
    window at its end in simulation time [s] since the first full window.  Rows are appended to
    ``rows`` under ``cond``; ``on_row`` prints.  `sim_now` reads the latest
    ``/clock`` on demand (a subscription of depth 1 outside the executor, so
    the 1 kHz clock costs no callbacks).
    """

    def __init__(self, domain: int, on_row: Callable[[demo_figure.Window], None], stage: str):
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = Node("demo_viewer", context=self.context)
        self.on_row = on_row
        self.cond = threading.Condition()
        self.rows: list[demo_figure.Window] = []
        self.stages: list[tuple[float, str]] = [(-math.inf, stage)]  # (start [s], name), by start
        self.t0: float | None = None  # simulation time [s] of the first full window's end
        self._stamps: collections.deque[float] = collections.deque(maxlen=100)
        self._pairs: collections.deque[tuple[float | None, tuple[float, ...]]] = collections.deque(maxlen=100)
        self._windows_seen = -1
        self.node.create_subscription(Header, "/monitor/window_stamp", self._on_window_stamp, 10)
        self.node.create_subscription(Float64MultiArray, "/monitor/spectrum", self._on_spectrum, 10)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)
        self._clients = {
            "perturb": self.node.create_client(Trigger, "/simulator/perturb"),
            "set": self.node.create_client(SetParameters, "/simulator/set_parameters"),
            "get": self.node.create_client(GetParameters, "/simulator/get_parameters"),
            "list": self.node.create_client(ListParameters, "/simulator/list_parameters"),
            "monitor_get": self.node.create_client(GetParameters, "/monitor/get_parameters"),
        }
        self._types = {"perturb": Trigger, "set": SetParameters, "get": GetParameters,
                       "list": ListParameters, "monitor_get": GetParameters}
        self._clock_node = Node("demo_clock", context=self.context)
        self._clock = self._clock_node.create_subscription(
            Clock, "/clock", lambda _: None, QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
        self._clock_last: float | None = None
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._spinner = threading.Thread(target=self.executor.spin, daemon=True)
        self._spinner.start()

    def sim_now(self) -> float:
        """The simulator's latest ``/clock`` [s] since the first full window's end.

        Read just before an action's service call, it is at or before the
        step where the action takes effect.
        """
        deadline = time.monotonic() + 1.0
        while True:
            with self._clock.handle:
                got = self._clock.handle.take_message(self._clock.msg_type, self._clock.raw)
            if got is not None:
                self._clock_last = got[0].clock.sec + got[0].clock.nanosec * 1e-9
                return self._clock_last - (self.t0 or 0.0)
            if time.monotonic() > deadline:
                if self._clock_last is None:
                    raise DemoError("no /clock from the simulator")
                return self._clock_last - (self.t0 or 0.0)
            time.sleep(0.002)

    def _on_window_stamp(self, msg) -> None:
        self._stamps.append(msg.stamp.sec + msg.stamp.nanosec * 1e-9)

    def _on_spectrum(self, msg) -> None:
        stamp = self._stamps.popleft() if self._stamps else None
        self._pairs.append((stamp, tuple(float(v) for v in msg.data)))

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if not status.name.startswith("lyap_monitor"):
                continue
            values = {kv.key: kv.value for kv in status.values}
            windows = int(values.get("windows_computed", self._windows_seen + 1))
            if windows <= self._windows_seen or not self._pairs:
                continue  # the 1 Hz repeat of a status already seen, or no window yet
            self._windows_seen = windows
            level = int.from_bytes(status.level, "little") if isinstance(status.level, bytes) \
                else int(status.level)
            level_name = LEVELS.get(level, "?")
            if level_name == "STALE":  # a partial window: no row
                self._pairs.clear()
                continue
            while self._pairs:
                stamp, spectrum = self._pairs.popleft()
                if stamp is None:  # its stamp was missed
                    continue
                with self.cond:
                    if self.t0 is None:
                        self.t0 = stamp
                    t = stamp - self.t0
                    row = demo_figure.Window(t, self.stage_at(t), spectrum, level_name, status.message)
                    self.rows.append(row)
                    self.cond.notify_all()
                self.on_row(row)

    def stage_at(self, t: float) -> str:
        """The stage a window ending at ``t`` [s] belongs to: the last one begun at or before it."""
        return [name for start, name in self.stages if start <= t][-1]

    def begin_stage(self, name: str, t: float) -> None:
        """Stage ``name`` begins at ``t`` [s]; rows already received that end at or after it join it."""
        with self.cond:
            self.stages.append((t, name))
            for i in range(len(self.rows) - 1, -1, -1):
                if self.rows[i].t < t:
                    break
                self.rows[i] = dataclasses.replace(self.rows[i], stage=name)
            self.cond.notify_all()

    # --- services -----------------------------------------------------------
    def call(self, which: str, request):
        client = self._clients[which]
        if not client.wait_for_service(timeout_sec=SERVICE_TIMEOUT_S):
            raise DemoError(f"service {client.srv_name} not available within {SERVICE_TIMEOUT_S:g} s")
        future = client.call_async(request)
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        if not done.wait(SERVICE_TIMEOUT_S) or future.result() is None:
            raise DemoError(f"no answer from {client.srv_name} within {SERVICE_TIMEOUT_S:g} s")
        return future.result()

    def request(self, which: str):
        return self._types[which].Request()

    def get(self, which: str, names: list[str]) -> dict:
        request = self.request(which)
        request.names = names
        values = self.call(which, request).values
        if len(values) != len(names):
            raise DemoError(f"{which}: asked for {names}, got {len(values)} values")
        return {n: parameter_value_to_python(v) for n, v in zip(names, values)}

    def set(self, name: str, value) -> tuple[bool, str]:
        """``~/set_parameters`` of one simulator parameter: (accepted, reason)."""
        request = self.request("set")
        kind = Parameter.Type.DOUBLE_ARRAY if isinstance(value, (list, tuple)) else Parameter.Type.DOUBLE
        request.parameters = [Parameter(name, kind, value).to_parameter_msg()]
        result = self.call("set", request).results[0]
        return result.successful, result.reason

    def simulator_parameter_names(self) -> list[str]:
        request = self.request("list")
        return list(self.call("list", request).result.names)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=5.0)
        self._spinner.join(timeout=5.0)
        self.node.destroy_node()
        self._clock_node.destroy_node()
        rclpy.try_shutdown(context=self.context)


class Story:
    """Drives the stages of `plan` and keeps the `demo_figure.Record`."""

    def __init__(self, viewer: Viewer, robot: str, per_window: int, window_s: float, thresholds: dict,
                 alive: Callable[[], bool], end: float | None, stopping: threading.Event):
        self.viewer = viewer
        self.robot = robot
        self.per_window = per_window  # publications per full window (window / hop)
        self.record = demo_figure.Record(robot=robot, window_s=window_s, thresholds=thresholds,
                                         windows=viewer.rows)
        self.alive = alive
        self.end = end
        self.stopping = stopping
        self.damping = None
        self.nominal = None

    def plan(self, names: list[str]) -> list[Stage]:
        """The stages that apply to this robot (the damping ones need a gain named in `DAMPING_GAINS`)."""
        stages = [Stage("baseline", 3, None),
                  Stage("push", 4, self.push, note=lambda s: f"λ moved ≤ {s.moved:.1f} 1/s")]
        damping = next((n for n in DAMPING_GAINS if n in names), None)
        if damping is not None:
            self.damping = damping
            self.nominal = self.viewer.get("get", [damping])[damping]
            stages += [Stage(f"{damping} x{DAMPING_UP:g}", 3, lambda: self.set_damping(DAMPING_UP, "damping up")),
                       Stage(f"{damping} x{DAMPING_OFF:g}", 4,
                             lambda: self.set_damping(DAMPING_OFF, "damping removed")),
                       Stage("NaN refused", 2, self.invalid_update, note=lambda _: f"{damping} unchanged"),
                       Stage("nominal", 3, self.restore)]
        return stages

    # --- actions ---------------------------------------------------------------
    def push(self) -> str:
        scale = PUSH_SCALE.get(self.robot)
        if scale is not None:
            ok, reason = self.viewer.set("perturb_scale", scale)
            if not ok:
                raise DemoError(f"perturb_scale {scale:g} refused: {reason}")
        response = self.viewer.call("perturb", self.viewer.request("perturb"))
        if not response.success:
            raise DemoError(f"/simulator/perturb failed: {response.message}")
        return f"push: /simulator/perturb -> {response.message} rad/s (expect: spectrum moves, L_lambda stays OK)"

    def set_damping(self, factor: float, what: str) -> str:
        value = _scaled(self.nominal, factor)
        ok, reason = self.viewer.set(self.damping, value)
        if not ok:
            raise DemoError(f"{self.damping} {_fmt(value)} refused: {reason}")
        expect = ("L_lambda more negative within one window" if factor > 1
                  else "L_lambda rises toward 0, the level leaves OK")
        return (f"{what}: set_parameters {self.damping} {_fmt(self.nominal)} x {factor:g} = {_fmt(value)}: "
                f"accepted (expect: {expect})")

    def invalid_update(self) -> str:
        before = self.viewer.get("get", [self.damping])[self.damping]
        nan = _scaled(self.nominal, math.nan)
        ok, reason = self.viewer.set(self.damping, nan)
        after = self.viewer.get("get", [self.damping])[self.damping]
        if ok:
            raise DemoError(f"the simulator accepted {self.damping} = {_fmt(nan)}")
        unchanged = "unchanged" if after == before else f"CHANGED to {_fmt(after)}"
        return (f"invalid update: set_parameters {self.damping} {_fmt(nan)}: refused: {reason}; "
                f"{self.damping} {unchanged} ({_fmt(after)})")

    def restore(self) -> str:
        ok, reason = self.viewer.set(self.damping, self.nominal)
        if not ok:
            raise DemoError(f"{self.damping} {_fmt(self.nominal)} refused: {reason}")
        return f"nominal gains: set_parameters {self.damping} {_fmt(self.nominal)}: accepted (expect: OK again)"

    # --- running -----------------------------------------------------------------
    def wait_rows(self, stage: str | None, count: float) -> None:
        """Block until ``stage`` has ``count`` rows; `Stopped` at Ctrl-C or the end of ``--duration``."""
        with self.viewer.cond:
            while sum(1 for r in self.viewer.rows if r.stage == stage) < count:
                if self.stopping.is_set() or (self.end is not None and time.monotonic() >= self.end):
                    raise Stopped
                if not self.alive():
                    raise DemoError("a node ended during the demo (see its log)")
                self.viewer.cond.wait(0.2)

    def run(self, stages: list[Stage]) -> None:
        for stage in stages:
            if stage.act is not None:
                # the stage begins when its action is asked for: read after the answer, a slow
                # answer left windows that already held changed states in the previous stage
                begun = self.viewer.sim_now()
                text = stage.act()
                event = demo_figure.Event(begun, stage.name, text)
                self.viewer.begin_stage(stage.name, event.t)
                self.record.events.append(event)
                print(f"[{event.t:6.1f} s] >>> {text}", flush=True)
            self.wait_rows(stage.name, stage.windows * self.per_window)
            self.summarise(stage)

    def summarise(self, stage: Stage) -> None:
        """Print what the stage showed (`demo_figure.summarise`); keep its note for the picture."""
        with self.viewer.cond:
            summary = demo_figure.summarise(self.record, stage.name)
        if summary is None:
            return
        if stage.note is not None:
            self.record.notes[stage.name] = stage.note(summary)
        last, before = summary.last, summary.before
        text = f"L_lambda {last.robustness:+.3f} 1/s"
        if before is not None:
            text = (f"L_lambda {before.robustness:+.3f} -> {last.robustness:+.3f} 1/s, window exponents moved "
                    f"by up to {summary.moved:.2f} 1/s (last window: {summary.moved_last:.2f})")
        print(f"{'':10}{stage.name}: {text}; level once settled: {'/'.join(summary.settled_levels)}", flush=True)


def line(row: demo_figure.Window) -> str:
    spectrum = [round(v, 3) for v in row.spectrum]
    return f"spectrum [1/s] {spectrum}  L_lambda {row.robustness:+.3f} 1/s  {row.level}: {row.message}"


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        domain, origin = ros_domain.choose(args.domain)
    except ValueError as exc:
        print(f"demo: {exc}", file=sys.stderr)
        return 2

    stopping = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stopping.set())
    print(f"demo: robot={args.robot} ROS_DOMAIN_ID={domain} ({origin}); starting simulator and monitor "
          "(JIT compile takes a while)...", flush=True)
    logs = [tempfile.NamedTemporaryFile("w+", prefix=f"lyap-demo-{name}-", suffix=".log", delete=False)
            for name in ("simulator", "monitor")]
    procs = [start(name, args.robot, dict(os.environ), log)
             for name, log in zip(("simulator", "monitor"), logs)]
    print("demo: node logs in " + ", ".join(log.name for log in logs), flush=True)

    story_mode = not args.no_story
    shown = {"stage": None, "since_stage": 0, "levels": set(), "per_window": 1}

    def on_row(row: demo_figure.Window) -> None:
        """Story: a line per full window of a stage and at a level's first window in it; else every window."""
        if row.stage != shown["stage"]:
            shown["stage"], shown["since_stage"], shown["levels"] = row.stage, 0, set()
        if (not story_mode or shown["since_stage"] % shown["per_window"] == 0
                or row.level not in shown["levels"]):
            print(f"[{row.t:6.1f} s] {line(row)}" if story_mode else line(row), flush=True)
        shown["since_stage"] += 1
        shown["levels"].add(row.level)

    viewer = Viewer(domain, on_row, stage="baseline")
    story = None
    status = 0
    try:
        try:
            wait_first(viewer, procs, logs, args.startup_timeout, stopping)
            monitor = viewer.get("monitor_get", ["window", "hop", "warn_robustness", "error_robustness",
                                                 "warn_lambda1", "error_lambda1"])
            per_window = shown["per_window"] = max(1, round(monitor["window"] / monitor["hop"]))
            thresholds = {k: float(v) for k, v in monitor.items() if k not in ("window", "hop")}
            end = None if args.duration is None else time.monotonic() + args.duration
            window_s = monitor["window"] * systems.get(args.robot).dt
            story = Story(viewer, args.robot, per_window, window_s, thresholds,
                          lambda: all(p.poll() is None for p in procs), end, stopping)
            if story_mode:
                stages = story.plan(viewer.simulator_parameter_names())
                print(f"demo: monitor window {monitor['window']} steps, an estimate every {monitor['hop']} steps; "
                      f"thresholds [1/s]: L_lambda WARN > {thresholds['warn_robustness']:g}, ERROR > "
                      f"{thresholds['error_robustness']:g}; lambda1 WARN > {thresholds['warn_lambda1']:g}, "
                      f"ERROR > {thresholds['error_lambda1']:g}", flush=True)
                print("demo: story: " + ", ".join(s.name for s in stages) + "; each stage lasts "
                      + "/".join(str(s.windows) for s in stages) + " full windows", flush=True)
                story.run(stages)
            if args.duration is not None or not story_mode:
                story.wait_rows(None, math.inf)  # until --duration or Ctrl-C
        except Stopped:
            pass
        except DemoError as exc:
            print(f"demo: {exc}", file=sys.stderr, flush=True)
            status = 1
    finally:
        viewer.close()
        codes = [stop(p) for p in procs]
        print(f"demo: stopped simulator and monitor (exit status {codes})", flush=True)
    if story_mode and story is not None and story.record.windows:
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        demo_figure.write_csv(out / "demo.csv", story.record)
        demo_figure.plot(out / "demo.png", story.record)
        print(f"demo: wrote {out / 'demo.png'} (L_lambda, level and spectrum over time) and {out / 'demo.csv'}",
              flush=True)
    return status


def wait_first(viewer: Viewer, procs, logs, timeout: float, stopping: threading.Event) -> None:
    """Block until the first full window arrives; `DemoError` with a node's log tail if it does not."""
    deadline = time.monotonic() + timeout
    with viewer.cond:
        while not viewer.rows:
            if stopping.is_set():
                raise Stopped
            failed = [log for p, log in zip(procs, logs) if p.poll() is not None]
            if failed or time.monotonic() > deadline:
                detail = pathlib.Path(failed[0].name).read_text()[-2000:] if failed else f"{timeout:g} s passed"
                raise DemoError(f"no full window arrived: {detail}")
            viewer.cond.wait(0.2)


if __name__ == "__main__":
    sys.exit(main())
