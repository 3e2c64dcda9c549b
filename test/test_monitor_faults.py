"""Monitor input faults (issue 7) over real DDS: the monitor runs as a process, a test-side
publisher injects the faults in sequence, and the counters are read from /diagnostics.

One manipulator monitor (FD backend, quick start-up) serves the module's tests in order;
the floating-base test starts its own quadruped monitor.  Every test checks that the
monitor keeps running, reports the fault by reason, and that the accounting identity
``received = rejected + skipped + accepted + pending`` holds (nothing is lost unseen).
"""
from __future__ import annotations

import math
import os
import signal
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

import lyap_monitor  # noqa: F401
from lyap_monitor import jacobians, message_fields, samples, systems
from lyap_monitor.nodes import monitor
from ros_harness import NodeProcess, Probe, private_domain

pytestmark = pytest.mark.ros

STARTUP_TIMEOUT = 300.0
MANIPULATOR = systems.get("manipulator")
JOINTS = list(MANIPULATOR.robot.joint_names)
MONITOR = dict(robot="manipulator", backend="fd", param_source="own", window=200, hop=50, transient=50,
               names_error_after=5, max_gap_periods=1.5,
               max_latency_s=2.0)  # input faults, not latency: a loaded machine must not subsample them
REJECT_KEYS = [f"rejected_{r}" for r in samples.JOINT_REJECT_REASONS]


def values(status) -> dict:
    return {kv.key: kv.value for kv in status.values}


class Rig:
    """The monitor process, a JointState publisher with a running stamp, and the collected topics."""

    def __init__(self, robot: str, params: dict, node: str = "monitor"):
        self.system = systems.get(robot)
        self.layout = message_fields.layout_for(self.system)
        self.node = node
        self.proc = NodeProcess("monitor", "-r", f"__node:={node}", params=params)
        self.probe = Probe()
        self.diagnostics = self.probe.collect(DiagnosticArray, "/diagnostics")
        self.spectra = self.probe.collect(Float64MultiArray, f"/{node}/spectrum")
        self.pub = self.probe.publisher(JointState, "/joint_states", 1000)
        self.odom = self.probe.publisher(Odometry, "/odom", 1000)
        self.k = 0  # next stamp, in steps
        self.dt_ns = int(round(self.system.dt * 1e9))

    def reports(self) -> list:
        """This monitor's diagnostics statuses so far, in order of arrival."""
        return [s for m in list(self.diagnostics) for s in m.status
                if s.name == f"lyap_monitor: {self.system.name}" and s.hardware_id == f"/{self.node}"]

    def status(self) -> DiagnosticStatus | None:
        found = self.reports()
        return found[-1] if found else None

    def counters(self) -> dict:
        return {k: int(v) for k, v in values(self.status()).items() if v.lstrip("-").isdigit()}

    def joint_state(self, k: int, x, names=None, pos=None, vel=None) -> JointState:
        p, v = message_fields.joint_fields(x, self.layout)
        msg = JointState(name=list(names if names is not None else self.layout.joint_names),
                         position=list(p) if pos is None else pos, velocity=list(v) if vel is None else vel)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * self.dt_ns, 10**9)
        return msg

    def send(self, states, rate_hz: float, odom: bool = False, stamp_offset_ns: int = 0) -> None:
        """Publish ``states`` at consecutive stamps from ``self.k``, paced at ``rate_hz``."""
        start = time.monotonic()
        for i, x in enumerate(states):
            msg = self.joint_state(self.k, x)
            self.pub.publish(msg)
            if odom:
                self.odom.publish(odometry(self.k * self.dt_ns + stamp_offset_ns, x, self.layout))
            self.k += 1
            ahead = (i + 1) / rate_hz - (time.monotonic() - start)
            if ahead > 0.002:
                time.sleep(ahead)

    def settled(self, predicate, timeout: float, what: str) -> dict:
        """Wait until ``predicate(counters)`` holds and the worker's queue is empty; returns the counters."""
        def ok():
            return self.status() is not None and predicate(c := self.counters()) and c["backlog_blocks"] == 0
        try:
            self.probe.wait_for(ok, timeout, what)
        except TimeoutError:
            pytest.fail(f"{what}: counters {self.counters() if self.status() else None}\n{self.proc.log()[-3000:]}")
        n = len(self.reports())
        self.probe.wait_for(lambda: len(self.reports()) > n, 10.0, "the next diagnostics report")  # settled counters
        return self.counters()

    def quiet(self, timeout: float, what: str) -> dict:
        """`quiet` of this monitor alone."""
        return quiet([self], timeout, what)[0]

    def close(self) -> int:
        self.probe.close()
        return self.proc.stop(signal.SIGINT)


def quiet(rigs, timeout: float, what: str) -> list:
    """Counters once each monitor has taken in all that will arrive: ``samples_received`` unchanged over
    two 1 Hz diagnostics and the worker's queue empty (best effort may lose a message: a test counts
    what the monitor says it received, never what it sent).  Several monitors wait together."""
    last, since = [None] * len(rigs), [time.monotonic()] * len(rigs)

    def ok(i, r):
        if r.status() is None:
            return False
        c = r.counters()
        if c["samples_received"] != last[i]:
            last[i], since[i] = c["samples_received"], time.monotonic()
        return c["backlog_blocks"] == 0 and time.monotonic() - since[i] > 2.2
    try:
        rigs[0].probe.wait_for(lambda: all([ok(i, r) for i, r in enumerate(rigs)]), timeout, what)
    except TimeoutError:
        pytest.fail(f"{what}: counters {[r.counters() if r.status() else None for r in rigs]}\n"
                    + "\n".join(r.proc.log()[-3000:] for r in rigs))
    return [r.counters() for r in rigs]


def odometry(stamp_ns: int, x, layout) -> Odometry:
    position, quat, linear, angular = message_fields.odometry_fields(x, layout)
    msg = Odometry()
    msg.header.stamp.sec, msg.header.stamp.nanosec = message_fields.ns_to_stamp(stamp_ns)
    msg.header.frame_id, msg.child_frame_id = message_fields.WORLD_FRAME, layout.base_frame
    p, o, t = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist
    p.x, p.y, p.z = map(float, position)
    o.x, o.y, o.z, o.w = map(float, quat)
    t.linear.x, t.linear.y, t.linear.z = map(float, linear)
    t.angular.x, t.angular.y, t.angular.z = map(float, angular)
    return msg


def accounted(c: dict) -> bool:
    """Every received JointState is rejected by a reason, skipped, accepted or waiting for its odometry."""
    return c["samples_received"] == (sum(c[k] for k in REJECT_KEYS) + c["skipped_transient"] + c["accepted"]
                                     + c["pending_joint_states"])


def blocks_accounted(c: dict, hop: int) -> bool:
    """Every completed block was either estimated or dropped for backlog (counted)."""
    blocks = (c["accepted"] - c["discarded_partial"] - c["filling"]) // hop
    return blocks == c["windows_computed"] + c["dropped_blocks_backlog"]


@pytest.fixture(scope="module")
def rig():
    private_domain()
    r = Rig("manipulator", MONITOR)
    r.states = jacobians.c_trajectory(MANIPULATOR, MANIPULATOR.params, 2000)
    try:
        r.proc.wait_for_log("ready", STARTUP_TIMEOUT)
        r.probe.wait_for(lambda: r.pub.get_subscription_count() >= 1, 20.0, "monitor subscription")
        yield r
    finally:
        assert r.close() == 0, r.proc.log()


def cycle(states, n, start=0):
    return [states[(start + i) % len(states)] for i in range(n)]


def test_foreign_joint_names_are_an_error_at_start_up():
    """Before any valid state, messages of another robot's joints: ERROR naming both sets, still running;
    matching states then end the error (a monitor of its own: the check is a start-up one)."""
    private_domain()
    r = Rig("manipulator", MONITOR)
    try:
        r.proc.wait_for_log("ready", STARTUP_TIMEOUT)
        r.probe.wait_for(lambda: r.pub.get_subscription_count() >= 1, 20.0, "monitor subscription")
        states = jacobians.c_trajectory(MANIPULATOR, MANIPULATOR.params, 400)
        foreign = ["shoulder", "elbow"]
        deadline = time.monotonic() + 20.0
        while not (r.status() and r.status().level == DiagnosticStatus.ERROR):
            assert time.monotonic() < deadline, f"no ERROR; status {r.status()}\n{r.proc.log()}"
            r.pub.publish(r.joint_state(r.k, states[0], names=foreign))
            time.sleep(0.05)
        message = r.status().message
        assert "expected ['q1', 'q2']" in message and "received ['shoulder', 'elbow']" in message, message
        assert "joint names do not match robot 'manipulator'" in r.proc.log()
        assert r.counters()["accepted"] == 0 and r.proc.proc.poll() is None
        r.send(states, rate_hz=1000.0)
        c = r.settled(lambda c: c["windows_computed"] >= 1, 30.0, "windows after the matching states")
        assert "joint names" not in r.status().message and c["accepted"] > 0
    finally:
        assert r.close() == 0, r.proc.log()


def test_matching_stream_recovers_and_publishes(rig):
    n = len(rig.spectra)
    before = rig.settled(lambda c: True, 10.0, "baseline")
    rig.k += 1000  # a new run of the window whatever ran before (a stamp gap), so its transient is skipped
    rig.send(cycle(rig.states, 400), rate_hz=1000.0)
    c = rig.quiet(30.0, "the 400 states")
    received = c["samples_received"] - before["samples_received"]  # 400 unless best effort lost some
    assert 300 <= received <= 400, c
    assert c["skipped_transient"] - before["skipped_transient"] == MONITOR["transient"]
    assert c["accepted"] - before["accepted"] == received - MONITOR["transient"] and accounted(c)
    assert blocks_accounted(c, MONITOR["hop"]) and c["windows_computed"] - before["windows_computed"] >= 5
    assert "joint names" not in rig.status().message  # the start-up error is over (levels now judge λ)
    assert len(rig.spectra) > n and np.isfinite(rig.spectra[-1].data).all()


def test_diagnostics_come_at_most_every_period_and_end_on_the_last_window(rig):
    """20 windows a second (hop 50 at 1 kHz) give statuses at most every `DIAGNOSTICS_PERIOD_S`, yet
    more often than the idle heartbeat, and the last one counts the last window."""
    warmed(rig)
    n, start = len(rig.reports()), time.monotonic()
    rig.send(cycle(rig.states, 2000, start=100), rate_hz=1000.0)  # 40 blocks in 2 s
    sent_s = time.monotonic() - start
    during = len(rig.reports()) - n
    c = rig.quiet(30.0, "the 2000 states")
    assert 2.5 * sent_s <= during <= sent_s / monitor.DIAGNOSTICS_PERIOD_S + 3, (during, sent_s)
    assert blocks_accounted(c, MONITOR["hop"]) and c["backlog_blocks"] == 0, c


def warmed(rig) -> dict:
    """A fresh run of 100 states past its transient, so that a test starts on a running window in any order,
    and more until the monitor has estimated a block since it started (its first restart before any block is
    logged as a start-up one, not as "window restarted: <reason>"; the first states a fresh monitor is sent
    can be lost to discovery: 54 of 150 once)."""
    rig.k += 1000
    for _ in range(5):
        rig.send(cycle(rig.states, 100, start=900), rate_hz=1000.0)
        c = rig.quiet(20.0, "the warm-up states")
        if c["windows_computed"] >= 1:
            return c
    pytest.fail(f"no block estimated after 500 warm-up states: {c}")


def test_invalid_messages_are_rejected_by_reason_and_never_enter_the_window(rig):
    before = warmed(rig)
    x = rig.states[5]
    p, v = (list(a) for a in message_fields.joint_fields(x, rig.layout))
    faults = {
        "non_finite": [dict(pos=[math.nan, p[1]]), dict(vel=[v[0], math.inf]), dict(pos=[-math.inf, 0.0])],
        "names": [dict(names=["q1"], pos=p[:1], vel=v[:1]), dict(names=JOINTS + ["q3"], pos=p + [0.0], vel=v + [0.0]),
                  dict(names=["q1", "q1"])],
        "length": [dict(pos=p[:1]), dict(vel=v + [0.0])],
        "empty": [dict(names=[], pos=[], vel=[])],
        "no_velocity": [dict(vel=[])],
    }
    payload = serialize_message(rig.joint_state(rig.k, x))
    truncated = [payload[:3], payload[:30], payload[:-20]]  # raw bytes on the wire: a "malformed" message each
    for i in range(3):  # three rounds, interleaved with valid states
        for reason, variants in faults.items():
            for variant in variants:
                rig.pub.publish(rig.joint_state(rig.k, x, **variant))
        for cut in truncated:
            rig.pub.publish(cut)
        rig.send(cycle(rig.states, 100, start=400 + 100 * i), rate_hz=1000.0)
    faults["malformed"] = truncated
    c = rig.quiet(30.0, "rejections counted")
    sent = 3 * sum(len(vs) for vs in faults.values()) + 300
    received = c["samples_received"] - before["samples_received"]  # all `sent`, unless best effort lost some
    got = {r: c[f"rejected_{r}"] - before[f"rejected_{r}"] for r in faults}
    for r, variants in faults.items():
        assert 0 < got[r] <= 3 * len(variants) and (received < sent or got[r] == 3 * len(variants)), (r, got, c)
    assert sum(c[k] - before[k] for k in REJECT_KEYS) == sum(got.values())  # no other reason
    assert c["accepted"] - before["accepted"] == received - sum(got.values()) and received > 0.9 * sent
    assert c["generation"] == before["generation"]  # rejections never restart the window
    assert accounted(c) and blocks_accounted(c, MONITOR["hop"])
    assert np.isfinite(rig.spectra[-1].data).all() and c["non_finite_jacobians"] == 0


def test_reordered_names_are_accepted(rig):
    before = warmed(rig)
    for x in cycle(rig.states, 100, start=900):
        p, v = message_fields.joint_fields(x, rig.layout)
        rig.pub.publish(rig.joint_state(rig.k, x, names=JOINTS[::-1], pos=list(p[::-1]), vel=list(v[::-1])))
        rig.k += 1
        time.sleep(0.001)
    c = rig.quiet(20.0, "reordered states")
    received = c["samples_received"] - before["samples_received"]
    assert 90 <= received <= 100 and c["accepted"] - before["accepted"] == received, c
    assert c["rejected_names"] == before["rejected_names"] and c["generation"] == before["generation"]


@pytest.mark.parametrize("fault, reason", [("backwards", "stamp_backwards"), ("repeat", "stamp_repeat"),
                                           ("gap", "stamp_gap")])
def test_stamp_faults_restart_the_window_with_reason(rig, fault, reason):
    warmed(rig)  # the fault follows a running stream in any test order
    before = rig.settled(lambda c: True, 10.0, "baseline")
    rig.k += {"backwards": -20, "repeat": -1, "gap": 5}[fault]
    rig.send(cycle(rig.states, 150, start=1000), rate_hz=1000.0)
    c = rig.settled(lambda c: c[f"restart_{reason}"] > before[f"restart_{reason}"], 20.0, f"{reason} restart")
    assert c[f"restart_{reason}"] == before[f"restart_{reason}"] + 1
    assert c["generation"] == before["generation"] + 1
    restarts = [k for k in c if k.startswith("restart_")]
    assert sum(c[k] for k in restarts) == sum(before[k] for k in restarts) + 1
    # the window restarted: transient skipped again, and the new run yields windows
    assert c["skipped_transient"] == before["skipped_transient"] + MONITOR["transient"]
    assert accounted(c)
    # and the log names it (at most one such line a second: settled() waited longer since the last restart)
    rig.probe.wait_for(lambda: rig.proc.log().count(f"window restarted: {reason}") >= 1, 10.0,
                       f"log line 'window restarted: {reason}'")


def test_burst_of_ten_times_the_rate_is_survived_and_accounted(rig):
    before = rig.settled(lambda c: True, 10.0, "baseline")
    sent = 20_000
    burst = [rig.joint_state(rig.k + i, x) for i, x in enumerate(cycle(rig.states, sent, start=0))]
    rig.k += sent
    t0 = time.monotonic()
    for msg in burst:  # prebuilt and unpaced, so that a loaded machine still drives a burst
        rig.pub.publish(msg)
    rate = sent / (time.monotonic() - t0)
    c = rig.quiet(60.0, "after the burst")
    print(f"\nburst: {rate:.0f} JointState/s sent; received {c['samples_received'] - before['samples_received']}, "
          f"restarts gap {c['restart_stamp_gap'] - before['restart_stamp_gap']}, "
          f"backlog {c['restart_backlog'] - before['restart_backlog']}")
    assert rig.proc.proc.poll() is None
    # (measured 15 000/s sent quiet, 2 900/s in a suite beside a second one; no threshold: a slow machine
    # slows the monitor as much; test_backlog_beyond_max_backlog forces the drop path on purpose)
    assert accounted(c) and blocks_accounted(c, MONITOR["hop"]), c
    received = c["samples_received"] - before["samples_received"]
    lost = sent - received
    assert 0 <= lost and (lost == 0 or c["restart_stamp_gap"] > before["restart_stamp_gap"])
    assert c["restart_backlog"] == c["dropped_blocks_backlog"]
    # and it recovers at the nominal rate
    n = c["windows_computed"]
    rig.send(cycle(rig.states, 300), rate_hz=1000.0)
    rig.settled(lambda c: c["windows_computed"] >= n + 3, 30.0, "windows after the burst")
    assert np.isfinite(rig.spectra[-1].data).all()


def test_backlog_beyond_max_backlog_drops_the_newest_block_and_restarts():
    """``max_backlog`` = 1 with a block per state: an unpaced burst outruns the worker (per block a Jacobian,
    an estimator update, a residual and three publications, against a state every 0.07-0.35 ms), so blocks are
    dropped, each counted as a ``backlog`` restart and logged, and the monitor goes on estimating.
    (Written against ``max_backlog`` as the monitor has it today.)"""
    private_domain()
    r = Rig("manipulator", dict(MONITOR, window=20, hop=1, transient=0, max_backlog=1))
    try:
        r.proc.wait_for_log("ready", STARTUP_TIMEOUT)
        r.probe.wait_for(lambda: r.pub.get_subscription_count() >= 1, 20.0, "monitor subscription")
        states = jacobians.c_trajectory(MANIPULATOR, MANIPULATOR.params, 3000)
        burst = [r.joint_state(k, x) for k, x in enumerate(states)]
        r.k = len(burst)
        for msg in burst:
            r.pub.publish(msg)
        c = r.quiet(60.0, "after the burst")
        print(f"\nbacklog: received {c['samples_received']}, dropped {c['dropped_blocks_backlog']} blocks")
        assert c["restart_backlog"] >= 1 and c["restart_backlog"] == c["dropped_blocks_backlog"], c
        assert accounted(c) and blocks_accounted(c, 1), c
        r.probe.wait_for(lambda: "window restarted: backlog" in r.proc.log(), 10.0, "the backlog log line")
        n = c["windows_computed"]
        r.send(cycle(states, 30), rate_hz=20.0)  # paced: the worker takes new blocks again
        c = r.settled(lambda c: c["windows_computed"] > n, 30.0, "blocks estimated after the backlog")
        assert r.proc.proc.poll() is None and np.isfinite(r.spectra[-1].data).all()
    finally:
        assert r.close() == 0, r.proc.log()


def test_queue_depth_is_what_a_stalled_monitor_keeps():
    """``queue_depth`` is the depth of the JointState subscription: two monitors, ``queue_depth`` 1 and 1000, are
    stopped (SIGSTOP) while 300 states arrive and then continued; the deep one takes in the 300 its DDS reader
    kept, the shallow one only the last few (the rest overwritten in its one-message history), and both account
    for what they took in.  (300 stay below the 512 messages a shared-memory port queues per reader.)"""
    private_domain()
    shallow = Rig("manipulator", dict(MONITOR, queue_depth=1), node="shallow")
    deep = Rig("manipulator", dict(MONITOR, queue_depth=1000), node="deep")
    rigs = (shallow, deep)
    try:
        for r in rigs:
            r.proc.wait_for_log("ready", STARTUP_TIMEOUT)
        shallow.probe.wait_for(lambda: shallow.pub.get_subscription_count() >= 2, 20.0, "both subscriptions")
        states = jacobians.c_trajectory(MANIPULATOR, MANIPULATOR.params, 400)
        # paced states until both monitors count some (the first after matching may be lost), then settled
        deadline = time.monotonic() + 30.0
        while not all(r.status() and r.counters()["samples_received"] > 0 for r in rigs):
            assert time.monotonic() < deadline, [r.status() for r in rigs]
            shallow.send(cycle(states, 50), rate_hz=1000.0)
        # (once in five runs the stopped deep monitor got none of the 300: DDS's delivery into a stopped process
        # is not certain, so the stop is tried up to three times, and judged on a round the deep one kept)
        for _ in range(3):
            before = quiet(rigs, 30.0, "the states before the stop")
            for r in rigs:
                os.killpg(r.proc.proc.pid, signal.SIGSTOP)
            try:
                for x in cycle(states, 300, start=100):
                    shallow.pub.publish(shallow.joint_state(shallow.k, x))
                    shallow.k += 1
            finally:
                for r in rigs:
                    os.killpg(r.proc.proc.pid, signal.SIGCONT)
            after = quiet(rigs, 30.0, "the states queued while stopped")
            got = {r.node: a["samples_received"] - b["samples_received"] for r, b, a in zip(rigs, before, after)}
            print(f"\nstates taken in after the stop: {got}")
            if got["deep"] >= 290:
                break
        assert got["deep"] >= 290 and got["shallow"] <= 30, got
        assert all(accounted(c) and blocks_accounted(c, MONITOR["hop"]) for c in after), after
        assert all(r.proc.proc.poll() is None for r in rigs)
    finally:
        codes = [r.close() for r in rigs]
        assert codes == [0, 0], [r.proc.log()[-2000:] for r in rigs]


def test_wrong_names_beside_good_data_warn_with_both_joint_lists(rig):
    """Foreign joint names while matching states flow (no start-up ERROR then): the throttled WARN names
    the expected and received joints and the spec keys that map them."""
    x = rig.states[7]
    expected = "rejected input: names: expected joints ['q1', 'q2'], received ['panda_q1', 'panda_q2']"
    deadline = time.monotonic() + 20.0
    # the warning is throttled (one a 2 s) and best effort may lose a message: again until it is logged
    while expected not in rig.proc.log():
        assert time.monotonic() < deadline, f"no names warning\n{rig.proc.log()[-3000:]}"
        rig.pub.publish(rig.joint_state(rig.k, x, names=["panda_q1", "panda_q2"]))
        rig.send(cycle(rig.states, 50, start=300), rate_hz=1000.0)  # matching states: 50 ms
    line = next(line for line in rig.proc.log().splitlines() if expected in line)
    assert "joint_prefix" in line and "joint_map" in line, line


def test_floating_base_without_matching_odometry_never_fills_the_window():
    private_domain()
    quad = systems.get("quadruped")
    # a quadruped Jacobian (centred, every substep) costs more than 10 ms of a 10 ms period here: the budget
    # would subsample (no spectrum); this test is about odometry matching, so it lets the monitor lag
    r = Rig("quadruped", dict(robot="quadruped", backend="fd", param_source="own", window=60, hop=20,
                              transient=10, max_latency_s=600.0))
    x0 = np.asarray(quad.x0, np.float64)
    try:
        r.proc.wait_for_log("ready", STARTUP_TIMEOUT)
        r.probe.wait_for(lambda: r.pub.get_subscription_count() >= 1 and r.odom.get_subscription_count() >= 1,
                         20.0, "monitor subscriptions")
        r.send([x0] * 100, rate_hz=100.0)  # no /odom at all
        # Best effort: a few of the 100 may be lost on a loaded machine; wait for most of them.
        c = r.settled(lambda c: c["samples_received"] >= 90, 20.0, "joint states without odometry")
        assert c["rejected_unmatched"] == c["samples_received"] - c["pending_joint_states"] > 0
        assert c["accepted"] == 0 and c["windows_computed"] == 0
        r.send([x0] * 100, rate_hz=100.0, odom=True, stamp_offset_ns=1)  # stamps off by 1 ns
        c = r.settled(lambda c: c["odom_received"] >= 90, 20.0, "unmatched odometry")
        assert c["odom_unmatched"] + c["pending_odometry"] == c["odom_received"]
        assert c["accepted"] == 0 and c["windows_computed"] == 0 and accounted(c)
        r.send([x0] * 100, rate_hz=100.0, odom=True)  # matched: the window fills
        c = r.settled(lambda c: c["windows_computed"] >= 4, 30.0, "windows with matched odometry")
        assert c["accepted"] >= 80 and accounted(c) and np.isfinite(r.spectra[-1].data).all()
        payload = serialize_message(odometry(r.k * r.dt_ns, x0, r.layout))
        for cut in (payload[:2], payload[:40], payload[:-8]):  # truncated: counted, never raised
            r.odom.publish(cut)
        c = r.settled(lambda c: c["odom_malformed"] >= 3, 20.0, "malformed odometry counted")
        assert c["odom_malformed"] == 3 and r.proc.proc.poll() is None
    finally:
        assert r.close() == 0, r.proc.log()


@pytest.mark.parametrize("params, fragment", [
    (dict(backend="fd", fd_differences="sideways"), "fd_differences 'sideways' is not one of"),
    (dict(backend="jax"), "backend 'jax' is not one of"),
    (dict(backend="fd", max_threads=0), "Parameter max_threads out of range. Min: 1, Max: 64"),
    (dict(backend="fd", queue_depth=0), "Parameter queue_depth out of range. Min: 1, Max: 100000"),
    (dict(backend="fd", max_backlog=0), "Parameter max_backlog out of range. Min: 1, Max: 100000"),
])
def test_monitor_refuses_invalid_settings_at_start_up(params, fragment):
    """An invalid read-only setting ends the monitor with one error line and status 2."""
    private_domain()
    proc = NodeProcess("monitor", params=params)
    try:
        code = proc.proc.wait(STARTUP_TIMEOUT)
    finally:
        proc.stop()
    log = proc.log()
    assert code == 2 and "[ERROR]" in log and "[monitor]: " in log and fragment in log and "Traceback" not in log, log
    assert len(log.strip().splitlines()) == 1, log
