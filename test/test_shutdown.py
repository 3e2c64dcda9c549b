"""Ctrl-C at any moment ends a node cleanly (docs/design.md#shutdown-signals-and-os_exit).

The monitor reading its URDF from ``robot_description_topic`` (published here,
transient local, as ``robot_state_publisher`` does) while this test publishes
the arm's joint states: it is interrupted with SIGINT to its process group at
random moments — while it waits for the description, while it compiles, while
it receives — and every time it must end with status 0 and nothing in its
output that looks like a traceback.  The moments start at the node's first
log line: before it the interpreter is still importing jax and rclpy, the
node's handlers are not installed yet, and SIGINT is Python's own
KeyboardInterrupt.  Before the stop path waited for the
executor thread to leave its wait set, about one stop in six printed
``Exception in thread executor: ... InvalidHandle: cannot use Destroyable
because destruction was requested``.
"""
from __future__ import annotations

import random
import threading
import time

import pytest
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from ros_harness import NodeProcess, Probe, private_domain
from test_robot_models import MODELS, urdf_arm6

pytestmark = pytest.mark.ros

STOPS = 10
SEED = 24  # the random moments are printed; a failing moment can be replayed
STARTUP_TIMEOUT = 300.0  # s, the first start (the machine is shared)
JOINT_RATE_HZ = 200.0
WAITING = "waiting up to"  # the node's first log line: its stop handlers are installed (shutdown.run)
BAD_OUTPUT = ("Traceback", "Exception in thread", "InvalidHandle", "Segmentation fault", "terminate called")


def _publish_joint_states(probe: Probe, stop: threading.Event) -> None:
    """The arm at its URDF rest pose, stamps one period (1 ms) apart, at `JOINT_RATE_HZ` until ``stop``."""
    publisher = probe.publisher(JointState, "joint_states", 10)
    names = [f"joint{k}" for k in range(1, 7)]
    step = 0
    while not stop.wait(1.0 / JOINT_RATE_HZ):
        msg = JointState(name=names, position=[0.0] * 6, velocity=[0.0] * 6)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(step * 1_000_000, 1_000_000_000)
        publisher.publish(msg)
        step += 1


def test_monitor_with_robot_description_topic_stops_cleanly_at_random_moments(tmp_path):
    case = urdf_arm6(tmp_path)
    private_domain()
    probe = Probe()
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    probe.publisher(String, "/robot_description", qos).publish(String(data=(MODELS / "urdf_arm6.urdf").read_text()))
    stop_publishing = threading.Event()
    publisher = threading.Thread(target=_publish_joint_states, args=(probe, stop_publishing), daemon=True)
    publisher.start()
    params = dict(robot_description_topic="/robot_description", controller=case["spec"], backend="fd",
                  window=100, hop=20, transient=0)
    rng = random.Random(SEED)
    outcomes = []  # (when [s after the start], "start-up" or "receiving", exit status, log)
    try:
        # The first start fills the compile cache; each start that reaches "ready" measures how long
        # the start-up after the first log line takes, the span of the next start-up moments.
        first = NodeProcess("monitor", params=params)
        span = -first.wait_for_log(WAITING, STARTUP_TIMEOUT) + first.wait_for_log("ready", STARTUP_TIMEOUT)
        time.sleep(0.5)
        outcomes.append((time.monotonic() - first.started, "receiving", first.stop(), first.log()))
        for i in range(1, STOPS):
            # Every fourth start waits for a description nobody publishes: a stop certainly in start-up,
            # however fast a warm compile cache makes the rest of it.
            silent = dict(params, robot_description_topic="/robot_description_unpublished") if i % 4 == 1 else params
            proc = NodeProcess("monitor", params=silent)
            waiting = proc.wait_for_log(WAITING, STARTUP_TIMEOUT)
            if i % 4 == 1:  # while waiting for the description
                time.sleep(rng.uniform(0.0, 1.0))
            elif i % 2:  # during start-up: loading the URDF, compiling (the log line is seen late: 0.6 of the span)
                time.sleep(rng.uniform(0.0, 0.6 * span))
            else:  # while receiving joint states
                span = proc.wait_for_log("ready", STARTUP_TIMEOUT) - waiting
                time.sleep(rng.uniform(0.0, 1.0))
            moment = time.monotonic() - proc.started
            code = proc.stop()
            log = proc.log()
            outcomes.append((moment, "receiving" if "ready:" in log else "start-up", code, log))
    finally:
        stop_publishing.set()
        publisher.join(5.0)
        probe.close()
    print(f"\nSIGINT at [s] {[(round(t, 2), phase) for t, phase, _, _ in outcomes]}")
    for moment, phase, code, log in outcomes:
        assert code == 0 and not any(bad in log for bad in BAD_OUTPUT), \
            f"SIGINT {moment:.2f} s after the start ({phase}): exit {code}\n{log}"
    phases = [phase for _, phase, _, _ in outcomes]
    assert phases.count("receiving") >= STOPS // 2 and phases.count("start-up") >= STOPS // 4, phases
