"""Offline analysis of rosbag2 recordings (MCAP or sqlite3), without ROS.

`analyze` reads ``sensor_msgs/JointState`` (and, for a floating base,
``nav_msgs/Odometry``) from a recording with the ``rosbags`` library, in the
order they were logged, feeds their serialized payloads into the same
`lyap_monitor.samples.SampleStream` CDR input the live monitor's raw
subscriptions use (same decoding, rejections, restarts and counters), fills
in the controller's state along the states as the monitor does
(`lyap_monitor.controller_observer`), and
advances every completed block through the same estimator step
(`lyap_monitor.samples.feed`: the robot's Jacobian backend and
`lyap_monitor.lyapunov.stream_update`; with a sample fraction below 1, the
monitor's stratified subsample).  The result is one row per window, as the monitor publishes it.  All exponents are per second.

`write_bag` is the inverse for tests and the ``recorder`` node: it serialises
messages with the ROS 2 Jazzy typestore of ``rosbags`` (no rclpy).
"""
from __future__ import annotations

import pathlib
from typing import Callable, Iterable, NamedTuple

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from lyap_monitor import budget, controller_observer, jacobians, message_fields, residual, samples
from lyap_monitor.errors import UserError
from lyap_monitor.monitor_settings import MonitorSettings

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
JOINT_STATE = "sensor_msgs/msg/JointState"
ODOMETRY = "nav_msgs/msg/Odometry"
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}


class BagError(UserError):
    """The recording cannot be analyzed (missing topic, unreadable file, wrong robot); one line."""


class Analysis(NamedTuple):
    """Windowed spectrum of a recording, one row per window (per hop).

    Attributes:
      stamps_ns: ``(n,)`` stamp of the last state of each window [ns].
      generations: ``(n,)`` restarts before the window (a change = fresh estimator).
      exponents: ``(n, d)`` window spectrum [1/s], sorted descending (as ``~/spectrum``).
      robustness: ``(n,)`` window L_λ = Σλ [1/s] (as ``~/robustness``).
      cumulative: ``(n, d)`` spectrum since the start or last restart [1/s], descending.
      n_window: ``(n,)`` valid steps in each window.
      counters: the `SampleStream` counters at the end of the recording.
      non_finite_jacobians: Jacobians dropped as non-finite.
      model_residual: ``(n,)`` median one-step prediction residual over the
        window (`lyap_monitor.residual`; NaN where no pair was one period apart).
      robustness_stderr: ``(n,)`` standard error of ``robustness`` (0 for a fully computed window).
      sampled_fraction: ``(n,)`` share of the window's states whose Jacobians were computed.
      has_spectrum: ``(n,)`` whether ``exponents`` is a window spectrum (NaN rows after a subsampled block).
      block_fraction: the share of each block's states computed (``settings.sample_fraction``,
        or the one ``max_cpu`` chose).
    """

    stamps_ns: np.ndarray
    generations: np.ndarray
    exponents: np.ndarray
    robustness: np.ndarray
    cumulative: np.ndarray
    n_window: np.ndarray
    counters: dict
    non_finite_jacobians: int
    model_residual: np.ndarray
    robustness_stderr: np.ndarray
    sampled_fraction: np.ndarray
    has_spectrum: np.ndarray
    block_fraction: float


def resolve(path: str | pathlib.Path) -> pathlib.Path:
    """The rosbag2 directory of ``path`` (a directory, or a ``.mcap``/``.db3`` file inside one)."""
    path = pathlib.Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such file or directory")
    if path.is_file():
        path = path.parent
    if not (path / "metadata.yaml").is_file():
        raise BagError(f"{path}: not a rosbag2 recording (no metadata.yaml)")
    return path


def payloads(path: pathlib.Path, topics: dict[str, str], why: dict[str, str] | None = None
             ) -> Iterable[tuple[str, bytes]]:
    """``(topic, serialized CDR payload)`` for the wanted ``{topic: msgtype}``, in log order; raises `BagError`.

    ``why`` adds, per topic, the reason it is needed to the missing-topic error.
    """
    try:
        with AnyReader([path], default_typestore=TYPESTORE) as reader:
            present = {c.topic: c.msgtype for c in reader.connections}
            for topic, msgtype in topics.items():
                if topic not in present:
                    reason = f"; {why[topic]}" if why and topic in why else ""
                    raise BagError(f"{path}: no topic {topic} (topics: {sorted(present)}){reason}")
                if present[topic] != msgtype:
                    raise BagError(f"{path}: topic {topic} has type {present[topic]}, expected {msgtype}")
            connections = [c for c in reader.connections if c.topic in topics]
            for con, _, raw in reader.messages(connections=connections):
                yield con.topic, raw
    except BagError:
        raise
    except Exception as exc:  # rosbags raises many types for damaged files
        raise BagError(f"{path}: cannot read recording ({type(exc).__name__}: {exc})") from None


def message_count(path, topics: Iterable[str]) -> int | None:
    """Messages on ``topics`` in the recording, from its metadata (None if it cannot be read: `messages` says why)."""
    try:
        with AnyReader([resolve(path)], default_typestore=TYPESTORE) as reader:
            return sum(c.msgcount for c in reader.connections if c.topic in set(topics))
    except Exception:  # noqa: BLE001  (rosbags raises many types for damaged files; reported by `messages`)
        return None


def analyze(path, system, *, theta, settings: MonitorSettings = MonitorSettings(),
            joint_topic: str = "/joint_states", odom_topic: str = "/odom",
            progress: Callable[[int], object] | None = None, max_cpu: float | None = None) -> Analysis:
    """Windowed Lyapunov spectrum of a recorded robot run (module docstring).

    Args:
      path: rosbag2 directory or a storage file in it.
      system: the robot `System` whose joints the recording carries.
      theta: parameter values for the Jacobians.
      settings: window, hop, transient [steps], max_gap_periods [periods],
        backend, fd_differences, max_threads, method, sample_fraction, seed: the
        monitor's settings.  With ``sample_fraction`` below 1 every block's L_λ
        terms come from the same stratified subsample the live monitor draws
        with that fraction and seed (docs/monitor.md#a-latency-budget-instead-of-a-backlog).
      joint_topic, odom_topic: topic names (odometry only for a floating base).
      progress: called with the number of messages read since its last call, after each window and at the end.
      max_cpu: instead of ``sample_fraction``: core-seconds of Jacobians per
        second of data; the fraction is chosen from the cost measured on the
        first block and used for every block.

    Raises:
      BagError: missing topic, unreadable recording, joint names of another
        robot, or too few valid states for one window.
    """
    layout, topics, why = _topics(system, joint_topic, odom_topic)
    s = settings
    stream = samples.SampleStream(layout, dt=system.dt, hop=s.hop, transient=s.transient,
                                  max_gap_periods=s.max_gap_periods)
    jac_fn = budget.TimedJacobians(jacobians.make_jacobian_fn(system, s.backend, centred=s.fd_differences == "centred",
                                                              threads=s.max_threads))
    est = samples.EMPTY_WINDOW
    observer, observed = controller_observer.make(system), controller_observer.START
    tracker = residual.Residuals(system, theta, s.window)
    rows, non_finite, unreported = [], 0, 0
    fraction = s.sample_fraction if max_cpu is None else None
    for topic, payload in payloads(resolve(path), topics, why):
        unreported += 1
        block = (stream.add_joint_state_cdr(payload) if topic == joint_topic
                 else stream.add_odometry_cdr(payload))
        if block is None:
            continue
        observed, states = controller_observer.observe(observer, observed, block, theta)
        if fraction is None:
            fraction = _fraction_for(max_cpu, jac_fn, states, theta, system.dt)
        m = samples.sample_size(s.hop, fraction)
        est, result, bad = samples.feed(est, block.generation, states, jac_fn, theta, method=s.method,
                                        window=s.window, dt=system.dt,
                                        sample=samples.subsample(block, m, s.seed) if m < s.hop else None)
        non_finite += bad
        rows.append((int(block.stamps[-1]), block.generation, *_row(result, system.tangent_dim),
                     tracker.update(block.generation, states, block.stamps)))
        if progress is not None:
            progress(unreported)
            unreported = 0
    if progress is not None:
        progress(unreported)
    counters = stream.counters()
    if not rows:
        raise _no_data(stream, system, layout, joint_topic,
                       f"no complete window: {counters['received']} messages, {counters['accepted']} states "
                       f"accepted after a transient of {s.transient}, need {s.hop} per window")
    stamps, gens, exps, sums, cums, nwin, stderr, frac, spec, resid = zip(*rows)
    return Analysis(np.asarray(stamps, np.int64), np.asarray(gens), np.stack(exps), np.asarray(sums),
                    np.stack(cums), np.asarray(nwin), counters, non_finite, np.asarray(resid),
                    np.asarray(stderr), np.asarray(frac), np.asarray(spec), float(fraction))


def _fraction_for(max_cpu: float, jac_fn: budget.TimedJacobians, states: np.ndarray, theta, dt: float) -> float:
    """The share of a block's states whose Jacobians take ``max_cpu`` core-seconds per second of data.

    Timed on the block's ``states (hop, state_dim)`` after a first call that compiles.
    """
    jac_fn(states, theta)
    jac_fn.seconds = 0.0
    jac_fn(states, theta)
    return min(1.0, max_cpu * dt / max(jac_fn.seconds / states.shape[0], 1e-12))


def _row(result: samples.Estimate, d: int) -> tuple:
    """``(exponents, L_λ, cumulative, n_window, stderr, sampled fraction, has spectrum)`` of one block.

    A fully computed stretch reports the QR estimator as it stands (also while
    the window fills, as before); after a subsampled block the exponents are
    NaN and L_λ is the stratified estimate.
    """
    spec, sampled = result.spectrum, result.sampled
    if spec is not None and sampled.fraction == 1.0:
        return (np.sort(spec.exponents)[::-1], spec.sum, np.sort(spec.cumulative)[::-1], spec.n_window, 0.0, 1.0,
                result.has_spectrum)
    nan = np.full(d, np.nan)
    return nan, sampled.value, nan, sampled.n_states, sampled.stderr, sampled.fraction, False


def model_residual(path, system, *, theta, joint_topic: str = "/joint_states", odom_topic: str = "/odom",
                   max_gap_periods: float = MonitorSettings().max_gap_periods) -> tuple[float, int]:
    """Does the model explain the whole recording?  ``(median r, number of pairs)``.

    ``r`` is `lyap_monitor.residual`'s one-step prediction residual of every
    pair of consecutive accepted states one period apart, read through the
    monitor's `SampleStream` (no transient); the median is over all of them.

    Raises:
      BagError: as `analyze`, or no pair of states one period apart.
    """
    layout, topics, why = _topics(system, joint_topic, odom_topic)
    stream = samples.SampleStream(layout, dt=system.dt, hop=1, transient=0, max_gap_periods=max_gap_periods)
    tracker = residual.Residuals(system, theta, window=None)
    observer, observed = controller_observer.make(system), controller_observer.START
    for topic, payload in payloads(resolve(path), topics, why):
        block = (stream.add_joint_state_cdr(payload) if topic == joint_topic
                 else stream.add_odometry_cdr(payload))
        if block is not None:
            observed, states = controller_observer.observe(observer, observed, block, theta)
            tracker.update(block.generation, states, block.stamps)
    if not tracker.count:
        counters = stream.counters()
        raise _no_data(stream, system, layout, joint_topic,
                       f"no two consecutive states one period ({system.dt:g} s) apart: "
                       f"{counters['received']} messages, {counters['accepted']} states accepted")
    return tracker.median(), tracker.count


def _topics(system, joint_topic: str, odom_topic: str):
    """``(layout, {topic: msgtype}, {topic: why needed})`` of a recording of ``system``."""
    layout = message_fields.layout_for(system)
    topics = {joint_topic: JOINT_STATE}
    why = {}
    if layout.floating_base:
        topics[odom_topic] = ODOMETRY
        why[odom_topic] = (f"robot {system.name!r} has a floating base (body {layout.base_frame!r}), whose state "
                           f"comes from nav_msgs/Odometry (give --odom TOPIC)")
    return layout, topics, why


def _no_data(stream, system, layout, joint_topic: str, otherwise: str) -> BagError:
    """The `BagError` for a recording that gave nothing to analyze: wrong names, no efforts, else ``otherwise``."""
    counters = stream.counters()
    if counters["rejected_names"] and stream.last_rejected_names is not None and not counters["accepted"]:
        return BagError(f"{joint_topic}: joint names do not match robot {system.name!r}: expected "
                        f"{list(layout.wire_names)}, received {list(stream.last_rejected_names)}")
    if counters["rejected_no_effort"] and not counters["accepted"]:
        return BagError(f"{joint_topic}: the messages carry no efforts, from which the setpoints of robot "
                        f"{system.name!r}'s servo actuators are recovered; give them as 'setpoint' in a "
                        f"controller spec")
    return BagError(f"{joint_topic}: {otherwise}")


# --- writing ----------------------------------------------------------------

def joint_state_message(stamp_ns: int, names, positions, velocities, efforts=()):
    """A rosbags ``sensor_msgs/msg/JointState`` (rad, rad/s, N·m) stamped ``stamp_ns``."""
    types = TYPESTORE.types
    sec, nanosec = message_fields.ns_to_stamp(stamp_ns)
    header = types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                          frame_id="")
    return types[JOINT_STATE](header=header, name=list(names),
                              position=np.asarray(positions, np.float64),
                              velocity=np.asarray(velocities, np.float64),
                              effort=np.asarray(efforts, np.float64))


def odometry_message(stamp_ns: int, child_frame: str, position, orientation_xyzw, linear_base, angular_base,
                     frame: str = message_fields.WORLD_FRAME):
    """A rosbags ``nav_msgs/msg/Odometry`` (m, quaternion x y z w, m/s and rad/s in the base frame)."""
    t = TYPESTORE.types
    sec, nanosec = message_fields.ns_to_stamp(stamp_ns)
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                      frame_id=frame)
    vec = t["geometry_msgs/msg/Vector3"]
    pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](*map(float, position)),
                                       orientation=t["geometry_msgs/msg/Quaternion"](*map(float, orientation_xyzw)))
    twist = t["geometry_msgs/msg/Twist"](linear=vec(*map(float, linear_base)), angular=vec(*map(float, angular_base)))
    return t[ODOMETRY](header=header, child_frame_id=child_frame,
                       pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                       twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))


def write_bag(path, records: Iterable[tuple[str, str, int, object]], storage: str = "mcap") -> None:
    """Write ``(topic, msgtype, log time ns, rosbags message)`` records to a new rosbag2 at ``path``."""
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {tuple(STORAGES)}; got {storage!r}")
    with Writer(pathlib.Path(path), version=9, storage_plugin=STORAGES[storage]) as writer:
        connections: dict[str, object] = {}
        for topic, msgtype, log_ns, msg in records:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=TYPESTORE)
            writer.write(connections[topic], int(log_ns), TYPESTORE.serialize_cdr(msg, msgtype))
