"""The ``monitor`` node: Lyapunov spectrum of the robot states it receives.

Pipeline
--------
``/joint_states`` (best effort, so it hears reliable publishers too) and, for
a floating base, ``/odom`` with the identical stamp go field by field into a
`lyap_monitor.samples.SampleStream` (decoding by joint name, rejection of
invalid messages, stamp checks, transient skip, blocks of ``hop`` states, all
counters — the same code ``lyap bag`` runs offline).  Every completed block is
queued to a worker thread, which computes the tangent-space Jacobians
``dΦ(x_i; θ)`` and advances the streaming estimator
(`lyap_monitor.samples.feed`); the subscription callback never calls JAX.  Jacobians come from
`lyap_monitor.jacobians` (``mjx``: jitted ``jacfwd`` of the same ``System.step``
the simulator steps; ``fd``: MuJoCo C ``mjd_transitionFD`` with the
controller's derivative folded in), which flags non-finite ones.  θ follows the simulator's parameters
(``param_source: simulator``, through ``/parameter_events`` and an initial
``get_parameters``) so the Jacobians match the running controller, or is the
monitor's own θ parameters (``param_source: own``).

Consecutive states must be one step apart: a stamp that goes backwards,
repeats, advances by more than ``max_gap_periods`` periods or by less than
half a period restarts the window and the cumulative estimate (counted by
reason), and ``transient`` states are then ignored again.  When more than
``max_backlog`` blocks wait for the worker, the newest is dropped and the
stream restarts with reason ``backlog``.

Joint names: until the first state is accepted, ``names_error_after``
JointStates whose names are not the robot's joints make the node log an
ERROR naming the expected and the received joints and report ERROR on
/diagnostics (the robot parameter does not match the publisher); it keeps
listening and recovers as soon as matching messages arrive.

Parameters (read-only unless noted)
-----------------------------------
robot, window [steps], hop [steps], backend (mjx|fd), fd_differences
(centred|forward, for fd), fd_threads (for fd), method (qr|svd: svd is
the paper's per-step estimator, only its sum meaningful), transient [steps],
param_source (simulator|own), simulator_node, queue_depth (subscription depth),
max_backlog [blocks], max_gap_periods [periods], names_error_after [messages];
thresholds, settable: warn_robustness, error_robustness,
warn_lambda1, error_lambda1 [1/s].

Outputs (all exponents per second)
----------------------------------
``~/spectrum`` (Float64MultiArray, window exponents, descending; one dimension
labelled ``exponent_per_second``, size = stride = d), ``~/window_stamp``
(std_msgs/Header published just before each ``~/spectrum``: stamp = the
window's last state, frame_id = ``generation=<g> first_stamp_ns=<ns>``, the
stamp where that run of the window began — how ``lyap bag`` results are
aligned with the live ones), ``~/spectrum_cumulative``
(same since the start or the last restart), ``~/robustness`` (Float64: window
L_λ = Σλ), ``/diagnostics`` (one status ``lyap_monitor: <robot>``; level
ERROR if L_λ > error_robustness or λ1 > error_lambda1 or the estimate is not
finite, WARN if above the warn thresholds, STALE until the window holds W
valid steps;
values listed in `Monitor._diagnostics`).
"""
from __future__ import annotations

import queue
import sys
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterEvent, SetParametersResult
from rcl_interfaces.srv import GetParameters
from rclpy.exceptions import InvalidHandle
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import QoSProfile, qos_profile_parameter_events, qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, Header, MultiArrayDimension

from lyap_monitor import jacobians, lyapunov, message_fields, samples, systems
from lyap_monitor.nodes import params, shutdown

DEFAULT_ROBOT = "manipulator"
BACKENDS = ("mjx", "fd")
PARAM_SOURCES = ("simulator", "own")
DRAIN_MAX = 256  # messages per topic handled per executor wake-up (see Monitor._drain)
GIL_SWITCH_INTERVAL_S = 2e-4  # see main()


def spectrum_message(values: np.ndarray) -> Float64MultiArray:
    """Float64MultiArray of ``values (d,)`` per second with a labelled 1-D layout."""
    msg = Float64MultiArray()
    d = int(values.shape[0])
    msg.layout.dim = [MultiArrayDimension(label="exponent_per_second", size=d, stride=d)]
    msg.data = [float(v) for v in values]
    return msg


def diagnostic_level(robustness: float, lambda1: float, thresholds: dict) -> tuple[bytes, str]:
    """``(level, reason)`` from the window L_λ and λ1 [1/s] and the four thresholds."""
    if not (np.isfinite(robustness) and np.isfinite(lambda1)):
        return DiagnosticStatus.ERROR, "estimate not finite"
    if robustness > thresholds["error_robustness"]:
        return DiagnosticStatus.ERROR, f"L_lambda {robustness:.4g} 1/s > {thresholds['error_robustness']:g}"
    if lambda1 > thresholds["error_lambda1"]:
        return DiagnosticStatus.ERROR, f"lambda1 {lambda1:.4g} 1/s > {thresholds['error_lambda1']:g}"
    if robustness > thresholds["warn_robustness"]:
        return DiagnosticStatus.WARN, f"L_lambda {robustness:.4g} 1/s > {thresholds['warn_robustness']:g}"
    if lambda1 > thresholds["warn_lambda1"]:
        return DiagnosticStatus.WARN, f"lambda1 {lambda1:.4g} 1/s > {thresholds['warn_lambda1']:g}"
    return DiagnosticStatus.OK, f"robust: L_lambda {robustness:.4g} 1/s"


class Monitor(Node):
    """See the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("monitor", **kwargs)
        declare = self.declare_parameter
        robot = declare("robot", DEFAULT_ROBOT, params.setting(
            f"robot whose states arrive, one of {systems.robot_names()}", read_only=True)).value
        if robot not in systems.robot_names():
            raise systems.ParameterError(f"robot {robot!r} is not one of {systems.robot_names()}")
        self.system = systems.get(robot)
        self.layout = message_fields.layout_for(self.system)
        self.window = declare("window", 1000, params.setting(
            "window length [steps]", read_only=True, lower=2, upper=10_000_000, integer=True)).value
        self.hop = declare("hop", 100, params.setting(
            "states per estimator update and publication [steps]", read_only=True,
            lower=1, upper=1_000_000, integer=True)).value
        self.backend = declare("backend", "mjx", params.setting(
            f"Jacobian backend, one of {BACKENDS}", read_only=True)).value
        self.fd_differences = declare("fd_differences", "centred", params.setting(
            f"finite differences of the fd backend, one of {jacobians.FD_DIFFERENCES} "
            "(forward: about half the cost, less accurate)", read_only=True)).value
        self.fd_threads = declare("fd_threads", 1, params.setting(
            "threads sharing the fd backend's Jacobians of a block (MuJoCo releases the GIL)",
            read_only=True, lower=1, upper=64, integer=True)).value
        self.method = declare("method", "qr", params.setting(
            "qr (Lyapunov exponents) or svd (paper's per-step estimator; only the sum is meaningful)",
            read_only=True)).value
        self.transient = declare("transient", 200, params.setting(
            "states ignored at the start and after every restart [steps]", read_only=True,
            lower=0, upper=10_000_000, integer=True)).value
        self.param_source = declare("param_source", "simulator", params.setting(
            "simulator: follow the simulator's θ via /parameter_events; own: this node's θ parameters",
            read_only=True)).value
        self.simulator_node = declare("simulator_node", "simulator", params.setting(
            "name of the simulator node whose parameters are followed", read_only=True)).value
        depth = declare("queue_depth", 1000, params.setting(
            "depth of the best-effort /joint_states subscription", read_only=True,
            lower=1, upper=100_000, integer=True)).value
        self.max_backlog = declare("max_backlog", 50, params.setting(
            "blocks queued for the worker before the oldest data is dropped (restart)", read_only=True,
            lower=1, upper=100_000, integer=True)).value
        max_gap = declare("max_gap_periods", 1.5, params.setting(
            "largest stamp advance accepted without a restart [periods dt]", read_only=True,
            lower=1.01, upper=1e6)).value
        self.names_error_after = declare("names_error_after", 10, params.setting(
            "JointStates with foreign joint names, before any valid one, that raise the start-up ERROR",
            read_only=True, lower=1, upper=1_000_000, integer=True)).value
        self.thresholds = {
            "warn_robustness": declare("warn_robustness", -1.0, params.setting(
                "WARN when the window L_lambda [1/s] exceeds this")).value,
            "error_robustness": declare("error_robustness", 0.0, params.setting(
                "ERROR when the window L_lambda [1/s] exceeds this")).value,
            "warn_lambda1": declare("warn_lambda1", 0.0, params.setting(
                "WARN when the window lambda1 [1/s] exceeds this")).value,
            "error_lambda1": declare("error_lambda1", 1.0, params.setting(
                "ERROR when the window lambda1 [1/s] exceeds this")).value,
        }
        for name, choices in (("backend", BACKENDS), ("fd_differences", jacobians.FD_DIFFERENCES),
                              ("method", lyapunov.METHODS),
                              ("param_source", PARAM_SOURCES)):
            if getattr(self, name) not in choices:
                raise systems.ParameterError(f"{name} {getattr(self, name)!r} is not one of {choices}")
        if self.hop > self.window:
            raise systems.ParameterError(f"hop {self.hop} must not exceed window {self.window}")
        self.theta = ({k: np.asarray(v) for k, v in self.system.params.items()}
                      if self.param_source == "simulator" else params.declare_robot_params(self, self.system))
        self._theta_from_events = False
        self.add_on_set_parameters_callback(self._on_set_parameters)

        # Receiving side (executor thread only).
        self.stream = samples.SampleStream(self.layout, dt=self.system.dt, hop=self.hop,
                                           transient=self.transient, max_gap_periods=max_gap)
        self._names_error = False
        self._names_checked = False  # the start-up name check has run (or a state was accepted)

        # Worker side.
        self._jacobians = jacobians.make_jacobian_fn(self.system, self.backend,
                                                     centred=self.fd_differences == "centred",
                                                     threads=self.fd_threads)
        self._queue: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._windows = 0
        self._dropped_blocks = 0
        self._dropped = 0
        self._non_finite = 0
        self._latency_ms = float("nan")
        self._compute_ms = float("nan")
        self._estimate = None
        self._lambda1 = float("nan")
        self._status = (DiagnosticStatus.STALE, "waiting for joint states")

        self._pub_stamp = self.create_publisher(Header, "~/window_stamp", 10)
        self._pub_spec = self.create_publisher(Float64MultiArray, "~/spectrum", 10)
        self._pub_cum = self.create_publisher(Float64MultiArray, "~/spectrum_cumulative", 10)
        self._pub_rob = self.create_publisher(Float64, "~/robustness", 10)
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        sensor = QoSProfile(depth=depth, reliability=qos_profile_sensor_data.reliability,
                            durability=qos_profile_sensor_data.durability,
                            history=qos_profile_sensor_data.history)
        # (subscription, the SampleStream method that takes its messages)
        self._sources = [(self.create_subscription(JointState, "/joint_states", self._on_joint_state, sensor),
                          self.stream.add_joint_state_message)]
        if self.layout.floating_base:
            self._sources.append((self.create_subscription(Odometry, "/odom", self._on_odom, sensor),
                                  self.stream.add_odometry_message))
        self._warned_at: dict[str, float] = {}
        if self.param_source == "simulator":
            self.create_subscription(ParameterEvent, "/parameter_events", self._on_parameter_event,
                                     qos_profile_parameter_events)
            self._get_client = self.create_client(GetParameters, f"/{self.simulator_node}/get_parameters")
            self._get_future = None
            self._get_timer = self.create_timer(0.5, self._request_simulator_params)
        self.create_timer(1.0, self._publish_diagnostics)

        start = time.perf_counter()
        self._warm_up()
        self.get_logger().info(
            f"ready: robot={robot} d={self.system.tangent_dim} window={self.window} hop={self.hop} "
            f"backend={self.backend} method={self.method} (compile {time.perf_counter() - start:.1f} s)")
        self._worker = threading.Thread(target=self._work, name="estimator", daemon=True)
        self._worker.start()

    # --- start-up ---------------------------------------------------------
    def _warm_up(self) -> None:
        """Compile the Jacobians and the estimator update for ``hop`` states once."""
        states = np.repeat(np.asarray(self.system.x0, dtype=np.float64)[None], self.hop, axis=0)
        samples.feed(samples.EMPTY_WINDOW, 0, states, self._jacobians, self.theta, method=self.method,
                     window=self.window, dt=self.system.dt)

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        try:
            new_theta = (params.robot_updates(self.system, parameters, self.theta)
                         if self.param_source == "own" else self.theta)
        except systems.ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        for p in parameters:
            if p.name in self.thresholds:
                self.thresholds[p.name] = float(p.value)
        self.theta = new_theta
        return SetParametersResult(successful=True)

    # --- following the simulator's θ ------------------------------------------
    def _request_simulator_params(self) -> None:
        if self._get_future is not None and not self._get_future.done():
            return
        if self._get_future is not None:
            response = self._get_future.result()
            self._get_timer.cancel()
            names = ["robot", *self.system.param_specs]
            values = [Parameter(n, value=parameter_value_to_python(v))
                      for n, v in zip(names, response.values)]
            self._adopt_simulator_params(values, initial=True)
            return
        if self._get_client.service_is_ready():
            request = GetParameters.Request(names=["robot", *self.system.param_specs])
            self._get_future = self._get_client.call_async(request)

    def _adopt_simulator_params(self, parameters, initial: bool = False) -> None:
        robot = [p.value for p in parameters if p.name == "robot"]
        if robot and robot[0] != self.system.name:
            self._status = (DiagnosticStatus.ERROR,
                            f"simulator runs {robot[0]!r}, monitor is set up for {self.system.name!r}")
            return
        if initial and self._theta_from_events:
            return  # a parameter event already brought newer values
        relevant = [p for p in parameters if p.name in self.system.param_specs]
        if not relevant:
            return
        try:
            self.theta = params.robot_updates(self.system, relevant, self.theta)
        except systems.ParameterError as exc:
            self.get_logger().warning(f"ignoring simulator parameters: {exc}")
            return
        self._theta_from_events |= not initial
        self.get_logger().info("following simulator parameters: " + ", ".join(
            f"{p.name}={p.value!r}" for p in relevant))

    def _on_parameter_event(self, event: ParameterEvent) -> None:
        if event.node.lstrip("/") != self.simulator_node.lstrip("/"):
            return
        msgs = list(event.new_parameters) + list(event.changed_parameters)
        self._adopt_simulator_params([Parameter.from_parameter_msg(m) for m in msgs])

    # --- receiving ----------------------------------------------------------
    def _on_joint_state(self, msg: JointState) -> None:
        self._take(self.stream.add_joint_state_message, msg)
        self._drain()

    def _on_odom(self, msg: Odometry) -> None:
        self._take(self.stream.add_odometry_message, msg)
        self._drain()

    def _drain(self) -> None:
        """Handle the messages already queued behind the one just received.

        The executor's cost per wake-up (rebuilding and waiting on its wait
        set, ~50-100 µs in rclpy) is what bounds the receive rate, not the
        handling of a message.  Taking what is already queued here handles a
        burst for one wake-up.  Both topics are taken in turn, so a
        JointState and its Odometry stay close in the pairing by stamp.  At
        most `DRAIN_MAX` messages per topic, so timers and services still run.
        """
        for _ in range(DRAIN_MAX):
            took = False
            for subscription, add in self._sources:
                try:
                    with subscription.handle:
                        got = subscription.handle.take_message(subscription.msg_type, subscription.raw)
                except InvalidHandle:  # destroyed during shutdown
                    return
                if got is not None:
                    self._take(add, got[0])
                    took = True
            if not took:
                return

    def _take(self, add, msg) -> None:
        """Feed ``msg`` to the stream with ``add`` (a `SampleStream.add_*_message`); report, queue its block."""
        stream = self.stream
        rejected, generation = stream.n_rejected, stream.generation
        block = add(msg)
        if stream.n_rejected != rejected or stream.generation != generation:
            self._report(rejected, generation)
        self._enqueue(block)

    def _warn(self, key: str, period_s: float, text) -> None:
        """Log ``text()`` as a WARN at most once per ``period_s`` for ``key``.

        rclpy's own ``throttle_duration_sec`` inspects the caller's frame on
        every call (~0.1 ms), which under a flood of bad input costs more
        than handling the message; this check is a dict lookup.
        """
        now = time.monotonic()
        if now - self._warned_at.get(key, -np.inf) >= period_s:
            self._warned_at[key] = now
            self.get_logger().warning(text())

    def _report(self, rejected: int, generation: int) -> None:
        """Log a rejection or restart the last message caused (throttled; /diagnostics counts them all)."""
        stream = self.stream
        if stream.generation != generation:
            self._warn("restart", 1.0, lambda: f"window restarted: {stream.last_restart_reason} "
                                                f"(restarts by reason on /diagnostics)")
        if stream.n_rejected != rejected:
            self._warn("reject", 2.0, lambda: f"rejected input: {stream.last_reject_reason} "
                                               f"(rejections by reason on /diagnostics)")
            if not self._names_checked and stream.last_reject_reason == "names":
                self._check_names()

    def _check_names(self) -> None:
        """Start-up check: foreign joint names before any accepted state mean a wrong robot."""
        counts = self.stream.counters()
        if counts["accepted"] + counts["skipped_transient"] + counts["pending_joint_states"] > 0:
            self._names_checked = True  # matching states arrived first: not a start-up mismatch
            return
        if counts["rejected_names"] < self.names_error_after:
            return
        self._names_error = self._names_checked = True
        message = (f"joint names do not match robot {self.system.name!r}: expected "
                   f"{list(self.layout.joint_names)}, received {list(self.stream.last_rejected_names)}")
        self.get_logger().error(message)
        self._status = (DiagnosticStatus.ERROR, message)

    def _enqueue(self, block: samples.Block | None) -> None:
        if block is None:
            return
        self._names_checked = True
        if self._names_error:  # matching names arrived: the start-up error is over
            self._names_error = False
            self._status = (DiagnosticStatus.STALE, "receiving joint states")
        if self._queue.qsize() >= self.max_backlog:
            self.stream.restart("backlog")
            self._dropped_blocks += 1
            self._warn("backlog", 1.0, lambda: f"window restarted: backlog ({self._queue.qsize()} blocks "
                                                f"waiting for the worker; dropped the newest)")
            return
        self._queue.put((block, self.theta, time.perf_counter()))

    # --- estimating (worker thread) --------------------------------------------
    def _work(self) -> None:
        est = samples.EMPTY_WINDOW
        while not self._stop.is_set():
            try:
                block, theta, received = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            start = time.perf_counter()
            est, result, non_finite = samples.feed(est, block.generation, block.states, self._jacobians, theta,
                                                   method=self.method, window=self.window, dt=self.system.dt)
            done = time.perf_counter()
            self._dropped += result.n_dropped_update
            self._non_finite += non_finite
            self._windows += 1
            self._publish(result, block)
            self._compute_ms = (done - start) * 1e3
            self._latency_ms = (time.perf_counter() - received) * 1e3

    def _publish(self, est: lyapunov.WindowEstimate, block: samples.Block) -> None:
        # The core keeps Lyapunov index order (a short window may be out of order);
        # the topics carry the values sorted descending, so λ1 is the largest.
        window_desc = np.sort(est.exponents)[::-1]
        self._estimate = est
        self._lambda1 = float(window_desc[0])
        stamp = Header(frame_id=f"generation={block.generation} first_stamp_ns={block.first_ns}")
        stamp.stamp.sec, stamp.stamp.nanosec = divmod(int(block.stamps[-1]), 1_000_000_000)
        self._pub_stamp.publish(stamp)
        self._pub_spec.publish(spectrum_message(window_desc))
        self._pub_cum.publish(spectrum_message(np.sort(est.cumulative)[::-1]))
        self._pub_rob.publish(Float64(data=float(est.sum)))
        if est.n_window < self.window:  # finite-time values of a partial window are not judged
            self._status = (DiagnosticStatus.STALE, f"window filling: {est.n_window}/{self.window} steps")
        else:
            self._status = diagnostic_level(float(est.sum), self._lambda1, self.thresholds)
        self._publish_diagnostics()

    def _diagnostics(self) -> DiagnosticStatus:
        est = self._estimate
        level, message = self._status
        values = {
            "robustness": f"{est.sum:.6g}" if est else "nan",
            "lambda1": f"{self._lambda1:.6g}" if est else "nan",
            "cumulative_robustness": f"{est.cumulative_sum:.6g}" if est else "nan",
            "windows_computed": str(self._windows),
            **{("samples_received" if k == "received" else k): str(n)
               for k, n in self.stream.counters().items()},
            "dropped_blocks_backlog": str(self._dropped_blocks),
            "dropped_jacobians": str(self._dropped),
            "non_finite_jacobians": str(self._non_finite),
            "compute_latency_ms": f"{self._compute_ms:.3f}",
            "publish_latency_ms": f"{self._latency_ms:.3f}",
            "backlog_blocks": str(self._queue.qsize()),
            "backend": self.backend,
            "method": self.method,
        }
        return DiagnosticStatus(level=level, name=f"lyap_monitor: {self.system.name}", message=message,
                                hardware_id=self.system.name,
                                values=[KeyValue(key=k, value=v) for k, v in values.items()])

    def _publish_diagnostics(self) -> None:
        msg = DiagnosticArray(status=[self._diagnostics()])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._pub_diag.publish(msg)

    def stop(self) -> None:
        """Stop the worker thread (called before the node is destroyed)."""
        self._stop.set()
        self._worker.join(timeout=5.0)


def main(args=None) -> int:
    # The executor thread (draining messages) and the estimator thread share
    # the GIL; with Python's default 5 ms switch interval the estimator waits
    # up to 5 ms at each of its many GIL re-acquisitions.  Arm at 5 kHz
    # (bench/monitor_rate.py, 2 cores): median window latency 69-344 ms with
    # 5 ms, 10-12 ms with 0.5 ms, 8.4 ms with 0.2 ms.
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    return shutdown.run("monitor", Monitor, lambda node: node.stop(), args=args)


if __name__ == "__main__":
    sys.exit(main())
