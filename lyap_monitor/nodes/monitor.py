"""The ``monitor`` node: Lyapunov spectrum and L_λ of the robot states it receives, within a latency budget.

``joint_states`` (+ ``odom``) go through `lyap_monitor.samples.SampleStream`
into blocks of ``hop`` states; a worker thread computes their Jacobians
(`lyap_monitor.jacobians`), all of them or, when it cannot keep up within
``max_latency_s``, a stratified random subsample (`lyap_monitor.budget`), and
publishes the window's ``~/spectrum`` (fully computed windows only),
``~/robustness`` with ``~/robustness_stderr``, ``~/window_stamp``,
``~/spectrum_cumulative`` and ``/diagnostics``, all per second.  Pipeline,
restarts, the budget, parameters and outputs: docs/monitor.md.
"""
from __future__ import annotations

import collections
import dataclasses
import math
import queue
import sys
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, Header, MultiArrayDimension

from lyap_monitor import budget, controller_observer, jacobians, message_fields, residual, samples, systems
from lyap_monitor.monitor_settings import MonitorSettings
from lyap_monitor.nodes import params, robot_source, shutdown, status
from lyap_monitor.nodes.follow import SimulatorTheta
from lyap_monitor.nodes.status import StatusBoard, status_name
from lyap_monitor.settings import check, setting

DEFAULT_ROBOT = "manipulator"
PARAM_SOURCES = ("simulator", "own")
GIL_SWITCH_INTERVAL_S = 2e-4  # see main()
ARRIVALS = 11  # blocks over whose arrival times the interval between blocks is measured
RECENT = 200  # windows over which the latency quantiles and the spectrum's duty cycle are reported
DIAGNOSTICS_PERIOD_S = 0.25  # /diagnostics: at most this often after new windows; a heartbeat once a second
RESIDUAL_PAIRS = 10  # consecutive pairs per block whose model residual is evaluated
RESIDUAL_PERIOD_S = 0.1  # [s] about one block's pairs evaluated per period (measured block interval)
# (docs/design.md#the-monitors-model-residual-a-sample-of-each-block)


def spectrum_message(values: np.ndarray) -> Float64MultiArray:
    """Float64MultiArray of ``values (d,)`` per second with a labelled 1-D layout."""
    msg = Float64MultiArray()
    d = int(values.shape[0])
    msg.layout.dim = [MultiArrayDimension(label="exponent_per_second", size=d, stride=d)]
    msg.data = [float(v) for v in values]
    return msg


def _names_detail(layout, stream) -> str:
    """For a rejection by joint names: the expected and received joints and how a spec maps them; else ""."""
    if stream.last_reject_reason != "names":
        return ""
    return (f": expected joints {list(layout.joint_names)}, received {list(stream.last_rejected_names)}; "
            "message names that differ from the model's are mapped by the controller spec's joint_prefix or "
            "joint_map (docs/robot_models.md)")


def diagnostic_level(robustness: float, lambda1: float | None, thresholds: dict) -> tuple[bytes, str]:
    """``(level, reason)`` from the window L_λ and λ1 [1/s] (None: no spectrum) and the four thresholds."""
    if not (np.isfinite(robustness) and (lambda1 is None or np.isfinite(lambda1))):
        return DiagnosticStatus.ERROR, "estimate not finite"
    lambda1 = -np.inf if lambda1 is None else lambda1
    if robustness > thresholds["error_robustness"]:
        return DiagnosticStatus.ERROR, f"L_lambda {robustness:.4g} 1/s > {thresholds['error_robustness']:g}"
    if lambda1 > thresholds["error_lambda1"]:
        return DiagnosticStatus.ERROR, f"lambda1 {lambda1:.4g} 1/s > {thresholds['error_lambda1']:g}"
    if robustness > thresholds["warn_robustness"]:
        return DiagnosticStatus.WARN, f"L_lambda {robustness:.4g} 1/s > {thresholds['warn_robustness']:g}"
    if lambda1 > thresholds["warn_lambda1"]:
        return DiagnosticStatus.WARN, f"lambda1 {lambda1:.4g} 1/s > {thresholds['warn_lambda1']:g}"
    return DiagnosticStatus.OK, f"robust: L_lambda {robustness:.4g} 1/s"


@dataclasses.dataclass(frozen=True)
class NodeSettings:
    """The monitor node's own settings (the estimator's are `MonitorSettings`); thresholds are settable."""

    robot: str = setting(DEFAULT_ROBOT, f"robot whose states arrive: one of {', '.join(systems.robot_names())}, "
                         "or (the default with a model) the model's name")
    param_source: str = setting("simulator", "simulator: follow the simulator's θ (initial get_parameters, "
                                "then /parameter_events); own: this node's θ parameters",
                                choices=PARAM_SOURCES)
    simulator_node: str = setting("simulator", "simulator node whose θ is followed (relative: in this "
                                  "node's namespace)")
    queue_depth: int = setting(1000, "depth of the best-effort joint_states/odom subscriptions",
                               unit="messages", lower=1, upper=100_000)
    max_backlog: int = setting(50, "blocks queued for the worker before the newest is dropped (restart; "
                               "a safety net: the latency budget keeps the queue short)",
                               unit="blocks", lower=1, upper=100_000)
    max_latency_s: float = setting(0.0, "latency budget from a block's last state to its publication: "
                                   "the worker computes the Jacobians of as many of the block's states as "
                                   "fit (0: two hops, 2 hop dt, or two measured block intervals if data "
                                   "comes slower, and each block's work within the interval between "
                                   "blocks)", unit="s", lower=0.0, upper=3600.0)
    names_error_after: int = setting(10, "JointStates with foreign joint names, before any valid one, that "
                                     "raise the start-up ERROR", unit="messages", lower=1, upper=1_000_000)
    warn_robustness: float = setting(-1.0, "WARN when the window L_lambda exceeds this", unit="1/s",
                                     read_only=False)
    error_robustness: float = setting(0.0, "ERROR when the window L_lambda exceeds this", unit="1/s",
                                      read_only=False)
    warn_lambda1: float = setting(0.0, "WARN when the window lambda1 exceeds this", unit="1/s",
                                  read_only=False)
    error_lambda1: float = setting(1.0, "ERROR when the window lambda1 exceeds this", unit="1/s",
                                   read_only=False)

    def __post_init__(self):
        check(self)

    def latency_budget_s(self, hop: int, dt: float, interval_s: float = float("nan")) -> float:
        """``max_latency_s``, or when it is 0 two hops: ``2 · max(hop · dt, interval_s)`` [s].

        ``interval_s`` is the measured time between blocks: data slower than
        real time (a simulator at a quarter of it) gets two of its own hops.
        """
        if self.max_latency_s > 0:
            return self.max_latency_s
        return 2.0 * max(hop * dt, interval_s if np.isfinite(interval_s) else 0.0)

    @property
    def thresholds(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in ("warn_robustness", "error_robustness",
                                              "warn_lambda1", "error_lambda1")}


class Monitor(Node):
    """See the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("monitor", **kwargs)
        params.declare_compile_cache(self)
        self.model_settings = params.declare_settings(self, robot_source.ModelSettings)
        user = robot_source.load_model(self.model_settings, self)
        self.node_settings = params.declare_settings(self, NodeSettings, **({"robot": user.name} if user else {}))
        self.settings = s = params.declare_settings(self, MonitorSettings)
        self.system = robot_source.choose(self.node_settings.robot, user)
        self.layout = message_fields.layout_for(self.system)
        self.theta = (params.declare_robot_params(self, self.system) if self.node_settings.param_source == "own"
                      else {k: np.asarray(v) for k, v in self.system.params.items()})
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.board = StatusBoard(status_name(self, f"lyap_monitor: {self.system.name}"),
                                 self.get_fully_qualified_name())
        self.board.set("estimate", status.STALE, "waiting for joint states")

        # Receiving side (executor thread only).
        self.stream = samples.SampleStream(self.layout, dt=self.system.dt, hop=s.hop,
                                           transient=s.transient, max_gap_periods=s.max_gap_periods)
        self._names_checked = False  # the start-up name check has run (or a state was accepted)
        self._blocks = 0  # blocks queued for the worker so far

        # Worker side.
        self._jacobians = budget.TimedJacobians(jacobians.make_jacobian_fn(
            self.system, s.backend, centred=s.fd_differences == "centred", threads=s.max_threads))
        self._queue: queue.Queue = queue.Queue()
        # Controller state: stepped along every block's states before the Jacobians.
        self._observer = controller_observer.make(self.system)
        self._costs = budget.UNKNOWN
        self._arrivals: collections.deque = collections.deque(maxlen=ARRIVALS)  # when blocks were queued
        self._interval_s = float("nan")  # mean seconds between those blocks (executor thread)
        self._block_fraction = 1.0  # share of the last block's states computed
        self._result: samples.Estimate | None = None
        self._recent_latency: collections.deque = collections.deque(maxlen=RECENT)
        self._recent_spectrum: collections.deque = collections.deque(maxlen=RECENT)
        self._subsampled_blocks = 0
        self._stop = threading.Event()
        self._windows = 0
        self._dropped_blocks = 0
        self._dropped = 0
        self._non_finite = 0
        self._latency_ms = float("nan")
        self._compute_ms = float("nan")
        self._estimate = None
        self._lambda1 = float("nan")
        self._full_windows = 0
        self._residuals: residual.Residuals | None = None
        self._residual = float("nan")
        self._residual_due = (None, 0)  # (generation, blocks to skip) before the next evaluated block
        self._started_restart_logged = False

        self._pub_stamp = self.create_publisher(Header, "~/window_stamp", 10)
        self._pub_spec = self.create_publisher(Float64MultiArray, "~/spectrum", 10)
        self._pub_cum = self.create_publisher(Float64MultiArray, "~/spectrum_cumulative", 10)
        self._pub_rob = self.create_publisher(Float64, "~/robustness", 10)
        self._pub_stderr = self.create_publisher(Float64, "~/robustness_stderr", 10)
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        sensor = QoSProfile(depth=self.node_settings.queue_depth, reliability=qos_profile_sensor_data.reliability,
                            durability=qos_profile_sensor_data.durability,
                            history=qos_profile_sensor_data.history)
        # Raw subscriptions: the serialized payload goes to the stream's CDR decoder, no message object is built.
        self.create_subscription(JointState, "joint_states", self._on_joint_state, sensor, raw=True)
        if self.layout.floating_base:
            self.create_subscription(Odometry, "odom", self._on_odom, sensor, raw=True)
        self._warned_at: dict[str, float] = {}
        if self.node_settings.param_source == "simulator":
            self.follower = SimulatorTheta(self, self.system, self.node_settings.simulator_node, self.theta,
                                           self._on_simulator_theta, self._on_simulator_robot)
        self._diagnostics_due, self._diagnostics_at = False, -math.inf
        self.create_timer(DIAGNOSTICS_PERIOD_S, self._tick_diagnostics)

        start = time.perf_counter()
        self._warm_up()
        self.get_logger().info(
            f"ready: robot={self.system.name} d={self.system.tangent_dim} window={s.window} hop={s.hop} "
            f"backend={self._jacobians.fn.backend} method={s.method} latency budget "
            f"{self.node_settings.latency_budget_s(s.hop, self.system.dt):g} s "
            f"(compile {time.perf_counter() - start:.1f} s)")
        self._worker = threading.Thread(target=self._work, name="estimator", daemon=True)
        self._worker.start()

    # --- start-up ---------------------------------------------------------
    def _warm_up(self) -> None:
        """Compile the Jacobians (every batch size a subsample uses) and the estimator update once; time them."""
        s, x0 = self.settings, np.asarray(self.system.x0, dtype=np.float64)
        states = np.repeat(x0[None], s.hop, axis=0)
        timed = {}
        for m in sorted({samples.chunk_size(s.hop), min(s.hop, 2), s.hop}):
            for _ in range(2):  # the first call compiles, the second is timed
                start = time.perf_counter()
                self._jacobians.fn(states[:m], self.theta)
            timed[m] = time.perf_counter() - start
        per_call, _ = budget.calibrate((min(timed), timed[min(timed)]), (s.hop, timed[s.hop]))
        for _ in range(2):  # the second call measures the costs the budget starts from
            self._jacobians.seconds, self._jacobians.calls = 0.0, 0
            start = time.perf_counter()
            samples.feed(samples.EMPTY_WINDOW, 0, states, self._jacobians, self.theta, method=s.method,
                         window=s.window, dt=self.system.dt)
            self._costs = budget.observe(budget.UNKNOWN._replace(per_call_s=per_call), n_jacobians=s.hop,
                                         n_calls=1, full=True, jacobian_s=self._jacobians.seconds,
                                         block_s=time.perf_counter() - start)
        self._model_residual(-1, states, np.zeros(len(states), dtype=np.int64), self.theta)
        controller_observer.warm_up(self._observer, x0, (s.hop, s.transient), self.theta)

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        try:
            new_theta = (params.robot_updates(self.system, parameters, self.theta)
                         if self.node_settings.param_source == "own" else self.theta)
            new_settings = params.updated_settings(self.node_settings, parameters)
        except systems.ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.node_settings, self.theta = new_settings, new_theta
        return SetParametersResult(successful=True)

    # --- following the simulator's θ ------------------------------------------
    def _on_simulator_theta(self, theta: dict, changed: list) -> None:
        self.theta = theta
        self.get_logger().info("following simulator parameters: " + ", ".join(
            f"{p.name}={params.show(p.value)}" for p in changed))

    def _on_simulator_robot(self, mismatch: str | None) -> None:
        if mismatch is None:
            self.board.clear("robot")
        else:
            if self.board.get("robot") is None:
                self.get_logger().error(mismatch)
            self.board.set("robot", status.ERROR, mismatch)

    # --- receiving ----------------------------------------------------------
    def _on_joint_state(self, payload: bytes) -> None:
        self._take(self.stream.add_joint_state_cdr, payload)

    def _on_odom(self, payload: bytes) -> None:
        self._take(self.stream.add_odometry_cdr, payload)

    def _take(self, add, payload: bytes) -> None:
        """Feed ``payload`` to the stream with ``add`` (a `SampleStream.add_*_cdr`); report, queue its block."""
        stream = self.stream
        rejected, generation = stream.n_rejected, stream.generation
        block = add(payload)
        if stream.n_rejected != rejected or stream.generation != generation:
            self._report(rejected, generation)
        self._enqueue(block)

    def _warn(self, key: str, period_s: float, text) -> None:
        """Log ``text()`` as a WARN at most once per ``period_s`` for ``key``.

        rclpy's own ``throttle_duration_sec`` inspects the caller's frame on
        every call, which under a flood of bad input costs more than handling
        the message (docs/bench_targets.md); this check is a dict lookup.
        """
        now = time.monotonic()
        if now - self._warned_at.get(key, -np.inf) >= period_s:
            self._warned_at[key] = now
            self.get_logger().warning(text())

    def _report(self, rejected: int, generation: int) -> None:
        """Log a rejection or restart the last message caused (throttled; /diagnostics counts them all)."""
        stream = self.stream
        if stream.generation != generation:
            if self._blocks == 0 and not self._started_restart_logged:
                # The first states after start-up follow the queued ones with a gap: expected, once.
                self._started_restart_logged = True
                self.get_logger().info(f"window restarted at start-up: {stream.last_restart_reason} "
                                       f"(states queued while the node started; expected)")
            else:
                self._warn("restart", 1.0, lambda: f"window restarted: {stream.last_restart_reason} "
                                                    f"(restarts by reason on /diagnostics)")
        if stream.n_rejected != rejected:
            self._warn("reject", 2.0, lambda: f"rejected input: {stream.last_reject_reason}"
                                               f"{_names_detail(self.layout, stream)} "
                                               f"(rejections by reason on /diagnostics)")
            if not self._names_checked and stream.last_reject_reason == "names":
                self._check_names()

    def _check_names(self) -> None:
        """Start-up check: foreign joint names before any accepted state mean a wrong robot."""
        counts = self.stream.counters()
        if counts["accepted"] + counts["skipped_transient"] + counts["pending_joint_states"] > 0:
            self._names_checked = True  # matching states arrived first: not a start-up mismatch
            return
        if counts["rejected_names"] < self.node_settings.names_error_after:
            return
        self._names_checked = True
        message = (f"joint names do not match robot {self.system.name!r}: expected "
                   f"{list(self.layout.joint_names)}, received {list(self.stream.last_rejected_names)}")
        self.get_logger().error(message)
        self.board.set("joint_names", status.ERROR, message)

    def _enqueue(self, block: samples.Block | None) -> None:
        if block is None:
            return
        self._names_checked = True
        if self.board.get("joint_names") is not None:  # matching names arrived: the start-up error is over
            self.board.clear("joint_names")
        if self._queue.qsize() >= self.node_settings.max_backlog:
            self.stream.restart("backlog")
            self._dropped_blocks += 1
            self._warn("backlog", 1.0, lambda: f"window restarted: backlog ({self._queue.qsize()} blocks "
                                                f"waiting for the worker; dropped the newest)")
            return
        self._blocks += 1
        now = time.perf_counter()
        arrivals = self._arrivals
        arrivals.append(now)
        if len(arrivals) == ARRIVALS:  # over the last blocks: the executor hands them over in bunches
            self._interval_s = (arrivals[-1] - arrivals[0]) / (len(arrivals) - 1)
        self._queue.put((block, self.theta, now))

    # --- estimating (worker thread) --------------------------------------------
    def _work(self) -> None:
        est, observed = samples.EMPTY_WINDOW, controller_observer.START
        s = self.settings
        while not self._stop.is_set():
            try:
                block, theta, received = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            start = time.perf_counter()
            observed, states = controller_observer.observe(self._observer, observed, block, theta)
            m = budget.states_to_compute(
                self._costs, s.hop, queued=self._queue.qsize(), max_latency_s=self._budget_s(),
                waited_s=start - received, interval_s=self._rate_bound_s(), max_fraction=s.sample_fraction,
                any_batch=self._jacobians.any_batch)
            self._jacobians.seconds, self._jacobians.calls = 0.0, 0
            est, result, non_finite = samples.feed(
                est, block.generation, states, self._jacobians, theta, method=s.method, window=s.window,
                dt=self.system.dt, sample=samples.subsample(block, m, s.seed) if m < s.hop else None)
            self._residual = self._model_residual(block.generation, states, block.stamps, theta)
            done = time.perf_counter()
            self._costs = budget.observe(self._costs, n_jacobians=m, n_calls=self._jacobians.calls,
                                         full=m == s.hop, jacobian_s=self._jacobians.seconds, block_s=done - start)
            self._block_fraction = m / s.hop
            self._subsampled_blocks += m < s.hop
            self._dropped += result.spectrum.n_dropped_update if result.spectrum is not None else 0
            self._non_finite += non_finite
            self._windows += 1
            self._publish(result, block)
            self._compute_ms = (done - start) * 1e3
            self._latency_ms = (time.perf_counter() - received) * 1e3
            if result.complete:
                self._recent_latency.append(self._latency_ms)

    def _rate_bound_s(self) -> float:
        """The interval between blocks that bounds a block's work with the default budget [s]; inf with an
        explicit ``max_latency_s``, whose deadline alone then rules (docs/monitor.md)."""
        return self._interval_s if self.node_settings.max_latency_s <= 0 else math.inf

    def _budget_s(self) -> float:
        """The latency budget now [s] (`NodeSettings.latency_budget_s` at the measured block interval)."""
        return self.node_settings.latency_budget_s(self.settings.hop, self.system.dt, self._interval_s)

    def _model_residual(self, generation: int, states: np.ndarray, stamps: np.ndarray, theta) -> float:
        """Median one-step prediction residual of the window (`lyap_monitor.residual`); WARN above its threshold.

        The first `RESIDUAL_PAIRS` pairs of a block are evaluated, of one block in
        every `RESIDUAL_PERIOD_S` at the measured block interval (the first of a
        generation always); the median covers the pairs of the last window's worth
        of evaluated blocks (docs/design.md#the-monitors-model-residual-a-sample-of-each-block);
        a new θ (the block's) is given to the tracker, which judges the pairs
        around the change by the old and the new θ and keeps the window
        (`residual.Residuals.set_params`).
        """
        s, interval = self.settings, self._interval_s
        every = max(1, round(RESIDUAL_PERIOD_S / interval)) if interval > 0 else 1  # blocks (NaN: unknown yet)
        if self._residuals is None:
            self._residuals = residual.Residuals(self.system, theta, max(1, s.window // s.hop) * RESIDUAL_PAIRS)
        self._residuals.set_params(theta)
        due_generation, skip = self._residual_due
        if generation == due_generation and skip > 0:
            self._residual_due = (generation, skip - 1)
            return self._residual
        self._residual_due = (generation, every - 1)
        n = RESIDUAL_PAIRS + 1  # the first pairs of the block: a sample of the window
        value = self._residuals.update(generation, states[:n], stamps[:n])
        if np.isfinite(value) and value > residual.THRESHOLD:
            self.board.set("model", status.WARN, f"model does not explain the data: median one-step "
                                                 f"residual {value:.3g} > {residual.THRESHOLD:g}")
        else:
            self.board.clear("model")
        return value

    def _publish(self, result: samples.Estimate, block: samples.Block) -> None:
        """Publish the cumulative spectrum (full blocks); the window's only once it is complete (`samples.Estimate`)."""
        self._result = result
        if result.spectrum is not None:
            self._estimate = result.spectrum
            self._pub_cum.publish(spectrum_message(np.sort(result.spectrum.cumulative)[::-1]))
        self._report_budget(result)
        if not result.complete:  # a partial window is no estimate: progress only
            filled = result.spectrum.n_window if result.spectrum is not None else result.sampled.n_states
            self.board.set("estimate", status.STALE, f"window filling: {filled}/{self.settings.window} steps")
            self._diagnostics_due = True
            return
        self._recent_spectrum.append(result.has_spectrum)
        if result.has_spectrum:
            # The core keeps Lyapunov index order; the topics carry the values descending, so λ1 is first.
            window_desc = np.sort(result.spectrum.exponents)[::-1]
            self._lambda1 = float(window_desc[0])
            stamp = Header(frame_id=f"generation={block.generation} first_stamp_ns={block.first_ns}")
            stamp.stamp.sec, stamp.stamp.nanosec = message_fields.ns_to_stamp(block.stamps[-1])
            self._pub_stamp.publish(stamp)
            self._pub_spec.publish(spectrum_message(window_desc))
        else:
            self._lambda1 = float("nan")  # no spectrum from a subsampled window
        self._pub_rob.publish(Float64(data=result.robustness))
        self._pub_stderr.publish(Float64(data=result.stderr))
        self._full_windows += 1
        level, reason = diagnostic_level(result.robustness, self._lambda1 if result.has_spectrum else None,
                                         self.node_settings.thresholds)
        if not result.has_spectrum and np.isfinite(result.robustness):
            reason += f" (± {result.stderr:.2g}; lambda1 unknown: no spectrum)"
        self.board.set("estimate", level, reason)
        self._diagnostics_due = True

    def _report_budget(self, result: samples.Estimate) -> None:
        """WARN while the window's L_λ comes from part of its states; cleared once it is whole again."""
        fraction = result.sampled.fraction
        if fraction < 1.0:
            self.board.set("budget", status.WARN, f"monitor behind: L_lambda from {100 * fraction:.0f} % of "
                                                  f"states (standard error {result.sampled.stderr:.2g} 1/s)")
            self._warn("budget", 5.0, lambda: f"monitor behind: computing {100 * self._block_fraction:.0f} % "
                                              f"of each block's Jacobians to stay within the latency budget")
        elif self.board.get("budget") is not None:
            self.board.clear("budget")
            self.get_logger().info("monitor caught up: L_lambda from every state again")

    def _diagnostics(self) -> DiagnosticStatus:
        est, result = self._estimate, self._result
        full = self._full_windows > 0 and result is not None and result.complete
        latency = tuple(self._recent_latency)  # a copy: the worker appends meanwhile
        p50, p95 = np.quantile(latency, (0.5, 0.95)) if latency else (np.nan, np.nan)
        spectra = tuple(self._recent_spectrum)
        values = {
            "robustness": f"{result.robustness:.6g}" if full else "nan",
            "robustness_stderr": f"{result.stderr:.6g}" if full else "nan",
            "sampled_fraction": f"{result.sampled.fraction:.4g}" if result is not None else "nan",
            "block_sampled_fraction": f"{self._block_fraction:.4g}",
            "lambda1": f"{self._lambda1:.6g}" if full and result.has_spectrum else "nan",
            "cumulative_robustness": f"{est.cumulative_sum:.6g}" if est else "nan",
            "model_residual": f"{self._residual:.6g}",
            "window_steps": str(result.sampled.n_states if result else 0),
            "windows_computed": str(self._windows),
            "windows_published": str(self._full_windows),
            "subsampled_blocks": str(self._subsampled_blocks),
            "spectrum_duty_cycle": f"{sum(spectra) / len(spectra):.3g}" if spectra else "nan",
            **{("samples_received" if k == "received" else k): str(n)
               for k, n in self.stream.counters().items()},
            "dropped_blocks_backlog": str(self._dropped_blocks),
            "dropped_jacobians": str(self._dropped),
            "non_finite_jacobians": str(self._non_finite),
            "compute_latency_ms": f"{self._compute_ms:.3f}",
            "publish_latency_ms": f"{self._latency_ms:.3f}",
            "publish_latency_p50_ms": f"{p50:.3f}",
            "publish_latency_p95_ms": f"{p95:.3f}",
            "latency_budget_ms": f"{1e3 * self._budget_s():.3f}",
            "jacobian_cost_ms": f"{1e3 * self._costs.per_jacobian_s:.4f}",
            "backlog_blocks": str(self._queue.qsize()),
            "backend": self._jacobians.fn.backend,
            "method": self.settings.method,
        }
        return self.board.status(values)

    def _tick_diagnostics(self) -> None:
        """Publish /diagnostics when a window came since the last (the worker marks it), else once a second.

        The executor thread builds and publishes it (about 1 ms): a status per window
        at 50 windows/s took a tenth of the worker's cycle (docs/monitor.md).
        """
        now = time.monotonic()
        if self._diagnostics_due or now - self._diagnostics_at >= 1.0:
            self._diagnostics_due, self._diagnostics_at = False, now
            msg = DiagnosticArray(status=[self._diagnostics()])
            msg.header.stamp = self.get_clock().now().to_msg()
            self._pub_diag.publish(msg)

    def stop(self) -> None:
        """Stop the worker thread, then the Jacobians' MuJoCo threads (called before the node is destroyed).

        A worker still inside a call after the timeout keeps them; the process then ends by
        ``os._exit`` (`shutdown.leave`).
        """
        self._stop.set()
        self._worker.join(timeout=5.0)
        if not self._worker.is_alive():
            self._jacobians.close()


def main(args=None) -> int:
    # The executor and estimator threads share the GIL: a short switch interval
    # keeps the estimator from waiting behind the executor (docs/design.md#gil-switch-interval).
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    # rclpy's EventsExecutor: about a third of the SingleThreadedExecutor's cost per message (docs/intake.md).
    return shutdown.run("monitor", Monitor, lambda node: node.stop(), args=args, executor=EventsExecutor)


if __name__ == "__main__":
    sys.exit(main())
