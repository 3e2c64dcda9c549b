"""End-to-end tests of the three nodes as separate processes over real DDS.

One simulator + monitor + optimizer set (manipulator) is shared by the module
on a private ROS domain.  Process start + JIT compile dominates the cost; the
fixture prints the measured start-up times.
"""
from __future__ import annotations

import json
import os
import pathlib
import math
import signal
import time

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import ListParameters, SetParametersAtomically
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, Header, String
from std_srvs.srv import Trigger

from ros_harness import NodeProcess, Probe, private_domain

pytestmark = pytest.mark.ros

STARTUP_TIMEOUT = 300.0  # s; three JIT compiles share two cores with other test runs
# s from the optimizer's start; its warm-up (loss and gradient at horizon_s 0.3) took > 300 s with a
# load average of 16 on 2 cores (08:30 UTC, five suites at once); a later process loads it from the cache
OPTIMIZER_READY_TIMEOUT = 900.0
MONITOR = dict(window=500, hop=100, transient=100)
# w = 0.03 s over 0.3 s: every iterate has a lower task cost and a more negative L_lambda (cost 1.62 -> 1.46,
# L_lambda -41.5 -> -88.3 1/s; with w = 1 s the cost rises and the guard applies nothing: docs/bench_optimize_node.md)
OPTIMIZER = dict(horizon_s=0.3, iterations=4, learning_rate=0.2, timeout_s=10.0, robustness_weight=0.03)
GAINS = ("Kp", "Kd", "Kc")
JOINTS = ("q1", "q2")


@pytest.fixture(scope="module")
def ros():
    private_domain()
    procs = {
        "monitor": NodeProcess("monitor", params=MONITOR),
        "optimizer": NodeProcess("optimizer", params=OPTIMIZER),
        # no simulator of that name: must fail cleanly after timeout_s; nothing to compile
        "orphan": NodeProcess("optimizer", "-r", "__node:=orphan",
                              params=dict(simulator_node="nobody", timeout_s=1.0, warm_up_robot="")),
    }
    probe = Probe()
    box = {
        "spectrum": probe.collect(Float64MultiArray, "/monitor/spectrum"),
        "cumulative": probe.collect(Float64MultiArray, "/monitor/spectrum_cumulative"),
        "robustness": probe.collect(Float64, "/monitor/robustness"),
        "stamps": probe.collect(Header, "/monitor/window_stamp"),
        "diagnostics": probe.collect(DiagnosticArray, "/diagnostics"),
        "progress": probe.collect(String, "/optimizer/progress"),
    }
    try:
        # The simulator starts once the monitor's topics reach the probe, so that no message of the first
        # (filling) windows is lost to DDS discovery (test_only_full_windows_are_published counts them).
        monitor_topics = ("/monitor/spectrum", "/monitor/spectrum_cumulative", "/monitor/window_stamp")
        probe.wait_for(lambda: all(probe.publishers_matched(t) for t in monitor_topics), STARTUP_TIMEOUT,
                       "the monitor's publishers matched to the probe")
        procs["simulator"] = NodeProcess("simulator")
        # The optimizer's compile is the longest; tests that do not need it run meanwhile.
        startup = wait_all_ready({k: p for k, p in procs.items() if k != "optimizer"}, STARTUP_TIMEOUT)
        print(f"\nstart-up incl. JIT compile [s]: {startup}")
        yield probe, procs, box
    finally:
        probe.close()
        codes = stop_cleanly(procs)
    assert codes == {k: 0 for k in procs}, {k: procs[k].log()[-2000:] for k, c in codes.items() if c != 0}


def stop_cleanly(procs: dict) -> dict:
    """The module's clean-shutdown check, at teardown so that no test depends on running last: SIGTERM to
    the optimizers, a doubled SIGINT to the monitor, SIGINT to the simulator; the exit statuses
    (docs/design.md#shutdown-signals-and-os_exit)."""
    codes = {k: procs[k].stop(signal.SIGTERM) for k in ("optimizer", "orphan")}
    mon = procs["monitor"]
    if mon.proc.poll() is None:
        os.killpg(mon.proc.pid, signal.SIGINT)
        os.killpg(mon.proc.pid, signal.SIGINT)
    codes["monitor"] = mon.stop(signal.SIGINT)
    if "simulator" in procs:
        codes["simulator"] = procs["simulator"].stop(signal.SIGINT)
    return codes


def wait_all_ready(procs: dict, timeout: float) -> dict:
    """Seconds from start to "ready" for each process, polled together."""
    ready: dict = {}
    deadline = time.monotonic() + timeout
    while len(ready) < len(procs):
        for name, p in procs.items():
            if name not in ready and ("ready" in p.log() or p.proc.poll() is not None
                                      or time.monotonic() > deadline):
                ready[name] = round(p.wait_for_log("ready", 0.0), 1)
        time.sleep(0.2)
    return ready


def monitor_reports(box) -> list:
    """The monitor's diagnostics statuses so far, in order of arrival."""
    return [s for m in list(box["diagnostics"]) for s in m.status if s.name == "lyap_monitor: manipulator"]


def monitor_status(box) -> DiagnosticStatus | None:
    statuses = monitor_reports(box)
    return statuses[-1] if statuses else None


def values_of(status: DiagnosticStatus) -> dict:
    return {kv.key: kv.value for kv in status.values}


def test_spectrum_robustness_and_diagnostics(ros):
    probe, _, box = ros
    # the counters are the monitor's since its start: other tests of the module inject faults
    probe.wait_for(lambda: monitor_status(box) is not None, 30.0, "monitor diagnostics")
    start = values_of(monitor_status(box))
    waited = probe.wait_for(lambda: len(box["spectrum"]) >= 3 and len(box["robustness"]) >= 3, 60.0,
                            "spectrum")
    print(f"first spectra after {waited:.1f} s")
    msg = box["spectrum"][-1]
    dim = msg.layout.dim
    assert len(dim) == 1 and (dim[0].label, dim[0].size, dim[0].stride) == ("exponent_per_second", 4, 4)
    values = np.asarray(msg.data)
    assert values.shape == (4,) and np.all(np.isfinite(values))
    assert np.all(np.diff(values) <= 0), "exponents must be descending"
    robustness = box["robustness"][-1].data
    assert robustness < 0
    # the published sum is the sum of the published window exponents
    matched = [r.data for r in box["robustness"] if math.isclose(r.data, float(values.sum()), rel_tol=1e-9)]
    assert matched
    cum = box["cumulative"][-1]
    assert cum.layout.dim[0].label == "exponent_per_second" and len(cum.data) == 4
    probe.wait_for(lambda: monitor_status(box) is not None and monitor_status(box).level == DiagnosticStatus.OK,
                   10.0, "OK diagnostics")
    vals = values_of(monitor_status(box))
    assert int(vals["windows_computed"]) >= 3
    assert int(vals["samples_received"]) > 0
    assert vals["backend"] == "fd"  # the default "auto" on a CPU (the demo's test runs the mjx backend)
    def simulator_statuses():
        return [s for m in list(box["diagnostics"]) for s in m.status if s.name == "simulator: manipulator"]
    # the simulator reports once a second: under load its first report can come after the monitor's
    probe.wait_for(lambda: simulator_statuses(), 10.0, "simulator diagnostics")
    # its "auto" on a CPU: what the monitor differentiates
    assert values_of(simulator_statuses()[-1])["backend"] == "mujoco"
    assert vals["rejected_non_finite"] == start["rejected_non_finite"], (start, vals)
    assert vals["dropped_jacobians"] == start["dropped_jacobians"], (start, vals)


def test_joint_states_are_consecutive_steps(ros):
    probe, _, box = ros
    msgs = probe.sample(JointState, "/joint_states", 200, 20.0, qos_profile_sensor_data)
    stamps = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in msgs])
    steps = np.diff(stamps)
    # best effort may lose a message now and then; most gaps are exactly one step of 1 ms
    assert np.median(steps) == pytest.approx(1e-3, abs=1e-9)
    assert tuple(msgs[-1].name) == JOINTS
    assert len(msgs[-1].effort) == 2 and np.all(np.isfinite(msgs[-1].effort))


def settled_counters(probe, box, keys) -> dict:
    """The monitor's values once two consecutive reports agree on ``keys`` (nothing more of them on its way)."""
    def same():
        found = monitor_reports(box)
        return len(found) >= 2 and all(values_of(found[-1])[k] == values_of(found[-2])[k] for k in keys)
    n = len(monitor_reports(box))
    probe.wait_for(lambda: len(monitor_reports(box)) >= n + 2 and same(), 20.0, f"settled {keys}")
    return values_of(monitor_reports(box)[-1])


def test_monitor_rejects_invalid_joint_states_with_reasons(ros):
    probe, _, box = ros
    probe.wait_for(lambda: monitor_status(box) is not None, 10.0, "monitor diagnostics")
    before = values_of(monitor_status(box))
    pub = probe.publisher(JointState, "/joint_states", 10)
    bad = {
        "names": JointState(name=["q1", "elbow"], position=[0.0, 0.0], velocity=[0.0, 0.0]),
        "length": JointState(name=list(JOINTS), position=[0.0], velocity=[0.0, 0.0]),
        "no_velocity": JointState(name=list(JOINTS), position=[0.0, 0.0]),
        "non_finite": JointState(name=list(JOINTS), position=[math.nan, 0.0], velocity=[0.0, 0.0]),
    }
    probe.wait_for(lambda: pub.get_subscription_count() >= 1, 10.0, "monitor subscription")

    def publish_all():
        for msg in bad.values():
            pub.publish(msg)

    def increase(base) -> dict:
        now = values_of(monitor_status(box))
        return {r: int(now[f"rejected_{r}"]) - int(base[f"rejected_{r}"]) for r in bad}

    def all_increased(base):
        now = values_of(monitor_status(box))
        return all(int(now[f"rejected_{r}"]) > int(base[f"rejected_{r}"]) for r in bad)
    # The first samples after matching may be lost (best effort); warm up until all four arrive,
    # then count three more of each: exactly three unless best effort lost one (then 1-3, none over).
    deadline = time.monotonic() + 10.0
    while not all_increased(before):
        assert time.monotonic() < deadline, "no rejection counted"
        publish_all()
        time.sleep(0.2)
    base = settled_counters(probe, box, [f"rejected_{r}" for r in bad])  # the warm-up's last ones counted
    for _ in range(3):
        publish_all()
        time.sleep(0.05)
    try:
        probe.wait_for(lambda: increase(base) == {r: 3 for r in bad}, 10.0, "rejections counted")
    except TimeoutError:
        got = increase(base)
        assert all(1 <= n <= 3 for n in got.values()), f"rejection counters {base} -> {got}"
    probe.destroy(pub)
    # the window is unaffected: still OK and still publishing
    n = len(box["spectrum"])
    probe.wait_for(lambda: len(box["spectrum"]) > n + 2, 10.0, "spectra after rejections")
    assert monitor_status(box).level == DiagnosticStatus.OK


BAD_SETS = [
    ({"Kp": [math.nan, 20.0]}, "non-finite"),
    ({"Kd": [-1.0, 5.0]}, "outside"),
    ({"Kp": "stiff"}, "type"),
    ({"Kc": [1.0, 1.0, 1.0]}, "expected 2 values"),
]


def test_invalid_parameters_are_rejected(ros):
    probe, _, box = ros
    before = probe.get_parameters("simulator", GAINS)
    for values, fragment in BAD_SETS:
        results = probe.set_parameters("simulator", values)
        assert len(results) == 1 and not results[0].successful, values
        assert fragment in results[0].reason, (values, results[0].reason)
    # unknown name: undeclared parameters are refused
    results = probe.set_parameters("simulator", {"bogus_gain": 1.0})
    assert not results[0].successful
    # a mixed batch (one valid, one invalid) is rejected whole
    mixed = [Parameter("Kp", value=[30.0, 30.0]).to_parameter_msg(),
             Parameter("Kd", value=[math.inf, 5.0]).to_parameter_msg()]
    response = probe.call(SetParametersAtomically, "/simulator/set_parameters_atomically",
                          SetParametersAtomically.Request(parameters=mixed))
    assert not response.result.successful and "non-finite" in response.result.reason
    # integer where a double array is declared
    wrong = ParameterMsg(name="Kd", value=ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=3))
    assert not probe.set_raw_parameters("simulator", [wrong])[0].successful
    after = probe.get_parameters("simulator", GAINS)
    for k in GAINS:
        np.testing.assert_array_equal(np.asarray(after[k]), np.asarray(before[k]))
    # and it keeps stepping
    probe.sample(JointState, "/joint_states", 100, 10.0, qos_profile_sensor_data)


def all_parameters(probe, node: str) -> dict:
    """One ``get_parameters`` with every name ``list_parameters`` gives, as ``ros2 param dump`` does."""
    names = probe.call(ListParameters, f"/{node}/list_parameters", ListParameters.Request()).result.names
    values = probe.get_parameters(node, names)
    assert len(names) > 5 and list(values) == list(names)
    return values


def test_every_parameter_has_a_value_and_a_dump_loads_back(ros, tmp_path):
    """Each node answers one get_parameters for all its names; the dump restarts a node with the same settings."""
    probe, procs, _ = ros
    scale = probe.get_parameters("simulator", ["perturb_scale"])["perturb_scale"]
    assert scale != 0.25 and probe.set_parameters("simulator", {"perturb_scale": 0.25})[0].successful  # changed
    try:
        dump_and_reload(probe, tmp_path)
    finally:  # the module's other tests see the simulator's own setting
        assert probe.set_parameters("simulator", {"perturb_scale": scale})[0].successful


def dump_and_reload(probe, tmp_path) -> None:
    """`test_every_parameter_has_a_value_and_a_dump_loads_back`'s body, with perturb_scale changed."""
    dumps = {}
    for node in ("simulator", "monitor", "optimizer", "orphan"):
        values = all_parameters(probe, node)
        missing = [k for k, v in values.items() if v is None]
        assert not missing, f"{node}: no value for {missing}"
        dumps[node] = values
    assert dumps["simulator"]["initial_state"] == [0.0, 0.0, 0.0, 0.0]
    assert dumps["optimizer"]["robustness_weight"] == OPTIMIZER["robustness_weight"]
    assert dumps["orphan"]["robustness_weight"] == -1.0  # the documented "task default" value
    assert dumps["simulator"]["perturb_scale"] == 0.25  # the changed setting is dumped
    # ros2 param dump's file, keyed for the copies' namespace; each copy starts from it alone
    # (the optimizer's copy is the orphan's: a copy of "optimizer" would compile beside it)
    copies = {}
    try:
        for node, executable in (("simulator", "simulator"), ("monitor", "monitor"), ("orphan", "optimizer")):
            path = tmp_path / f"{node}.yaml"
            path.write_text(yaml.safe_dump({f"/roundtrip/{node}": {"ros__parameters": dumps[node]}}))
            copies[node] = NodeProcess(executable, "-r", "__ns:=/roundtrip", "-r", f"__node:={node}",
                                       params_file=str(path), domain=probe.domain_id)
        for node, proc in copies.items():
            print(f"\n{node} copy ready after {proc.wait_for_log('ready', STARTUP_TIMEOUT):.1f} s")
            assert all_parameters(probe, f"roundtrip/{node}") == dumps[node], node
    finally:
        for proc in copies.values():
            assert proc.stop() == 0, proc.log()


def test_only_full_windows_are_published(ros):
    """~/spectrum, ~/robustness and ~/window_stamp start once the window holds W steps; progress comes before."""
    probe, _, box = ros
    probe.wait_for(lambda: len(box["stamps"]) >= 3, 60.0, "window stamps")
    window_ns = (MONITOR["window"] - 1) * 1_000_000  # W steps of 1 ms span W-1 periods
    for header in list(box["stamps"]):
        first_ns = int(header.frame_id.split("first_stamp_ns=")[1])
        last_ns = header.stamp.sec * 10**9 + header.stamp.nanosec
        assert last_ns - first_ns >= window_ns, header.frame_id
    # the cumulative spectrum reported the filling window first: at least W/hop - 1 blocks before
    assert len(box["cumulative"]) >= len(box["spectrum"]) + MONITOR["window"] // MONITOR["hop"] - 1


def optimizer_state(box, name: str = "optimizer") -> str | None:
    found = [s for m in list(box["diagnostics"]) for s in m.status
             if s.name == "optimizer" and s.hardware_id == f"/{name}"]
    return values_of(found[-1])["state"] if found else None


def test_optimize_applies_better_gains(ros):
    probe, procs, box = ros
    print(f"\noptimizer start-up incl. JIT compile: {procs['optimizer'].wait_for_log('ready', OPTIMIZER_READY_TIMEOUT):.1f} s")
    probe.wait_for(lambda: optimizer_state(box) == "ready", 10.0, "optimizer diagnostics: ready")
    probe.wait_for(lambda: len(box["robustness"]) >= 5, 60.0, "robustness")
    before_gains = probe.get_parameters("simulator", GAINS)
    before = float(np.median([r.data for r in list(box["robustness"])[-5:]]))
    start = time.monotonic()
    client = probe.client(Trigger, "/optimizer/optimize")
    assert client.wait_for_service(timeout_sec=10.0)
    # two calls at once (no sleep between them): exactly one runs, the other is answered "busy"
    calls = [client.call_async(Trigger.Request()), client.call_async(Trigger.Request())]
    probe.wait_for(lambda: all(c.done() for c in calls), 240.0, "both optimize answers")
    probe.destroy(client)
    answers = [c.result() for c in calls]
    busy = [a for a in answers if json.loads(a.message)["status"] == "busy"]
    assert len(busy) == 1 and not busy[0].success, [a.message for a in answers]
    response = next(a for a in answers if a is not busy[0])
    elapsed = time.monotonic() - start
    report = json.loads(response.message)
    print(f"optimize took {elapsed:.1f} s: {report}")
    assert response.success, report
    assert report["status"] == "applied"
    assert report["after"]["loss"] < report["before"]["loss"]
    assert report["after"]["robustness"] < report["before"]["robustness"]
    # the warm-up compiled exactly what this first call needed
    assert report["compiled_during_call"] == {"traces": 0, "xla_compiles": 0, "cache_hits": 0}, report
    assert len(box["progress"]) >= 1 and "loss" in json.loads(box["progress"][-1].data)
    applied = probe.get_parameters("simulator", GAINS)
    for k in GAINS:
        np.testing.assert_allclose(np.asarray(applied[k]), report["params"][k], rtol=0, atol=0)
    assert any(np.any(np.asarray(applied[k]) != np.asarray(before_gains[k])) for k in GAINS)
    # the monitor follows: after a full window under the new gains, robustness is more negative
    n = len(box["robustness"])
    probe.wait_for(lambda: len(box["robustness"]) >= n + 12, 30.0, "robustness after optimisation")
    after = float(np.median([r.data for r in list(box["robustness"])[-5:]]))
    print(f"monitor robustness before {before:.4f} 1/s, after {after:.4f} 1/s")
    assert after < before


def test_optimize_without_improvement_applies_nothing(ros):
    """With 0 iterations the best point is the start: status no_improvement, gains untouched."""
    probe, procs, _ = ros
    procs["optimizer"].wait_for_log("ready", OPTIMIZER_READY_TIMEOUT)
    assert all(r.successful for r in probe.set_parameters("optimizer", {"iterations": 0}))
    before = probe.get_parameters("simulator", GAINS)
    try:
        response = probe.call(Trigger, "/optimizer/optimize", Trigger.Request(), timeout=120.0)
    finally:
        probe.set_parameters("optimizer", {"iterations": OPTIMIZER["iterations"]})
    report = json.loads(response.message)
    assert not response.success and report["status"] == "no_improvement", report
    after = probe.get_parameters("simulator", GAINS)
    for k in GAINS:
        np.testing.assert_array_equal(np.asarray(after[k]), np.asarray(before[k]))


def test_optimizer_without_simulator_fails_cleanly(ros):
    probe, _, _ = ros
    # (a call that hung instead of failing after timeout_s = 1 s would time out here)
    response = probe.call(Trigger, "/orphan/optimize", Trigger.Request(), timeout=30.0)
    report = json.loads(response.message)
    assert not response.success and report["status"] == "failed"
    assert "/nobody/get_parameters" in report["reason"] and "1 s" in report["reason"]


def test_perturb_blow_up_and_reset(ros):
    """A push is accepted; a diverging state stops the simulator with ERROR until ~/reset."""
    probe, procs, box = ros
    response = probe.call(Trigger, "/simulator/perturb", Trigger.Request())
    assert response.success and "velocity push" in response.message
    states = probe.collect(JointState, "/joint_states", qos_profile_sensor_data)  # (unsubscribed below)
    probe.wait_for(lambda: len(states) >= 10, 10.0, "joint states")

    def monitor_took_in() -> int:
        vals = values_of(monitor_status(box)) if monitor_status(box) is not None else {}
        return int(vals.get("accepted", 0)) + int(vals.get("skipped_transient", 0))
    # the monitor has states of this run (alone, this test can come before its DDS match): the reset's are then
    # stamped backwards
    probe.wait_for(lambda: monitor_took_in() > 0, 30.0, "states taken in by the monitor")
    restarts = int(values_of(monitor_status(box))["restart_stamp_backwards"])
    restore = probe.get_parameters("simulator", ["m", "Kd"])  # (another test may have tuned Kd)
    # Explicit Euler with Kd/m·dt = 200/0.01·1e-3 = 20 per step diverges within a few hundred steps.
    results = probe.set_parameters("simulator", {"m": [0.01, 0.01], "Kd": [200.0, 200.0]})
    assert all(r.successful for r in results), [r.reason for r in results]

    def simulator_reports():
        return [s for m in list(box["diagnostics"]) for s in m.status if s.name == "simulator: manipulator"]

    def simulator_error():
        statuses = simulator_reports()
        return statuses and statuses[-1].level == DiagnosticStatus.ERROR
    try:
        probe.wait_for(simulator_error, 10.0, "simulator ERROR diagnostics")
        message = simulator_reports()[-1].message
        assert "non-finite" in message, message
        last_t = float(message.split("after t=")[1].split(" s")[0])  # the last finite state, published
        # no stepping while in error: the simulator's step count stands still over two more reports, and no
        # JointState after its last finite state arrives meanwhile (not the monitor's output: at load 7 it
        # still published the windows of blocks queued before the stop)
        n = len(simulator_reports())
        probe.wait_for(lambda: len(simulator_reports()) >= n + 2, 10.0, "two reports in error")
        steps = [values_of(s)["steps"] for s in simulator_reports()[n - 1:]]
        assert len(set(steps)) == 1, steps
    finally:
        probe.unsubscribe_last()
    latest = max(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in states)
    assert latest <= last_t + 1e-6, f"no stepping while in error: a JointState at {latest} s, error after {last_t} s"
    assert all(r.successful for r in probe.set_parameters("simulator", {k: list(v) for k, v in restore.items()}))
    assert probe.call(Trigger, "/simulator/reset", Trigger.Request()).success
    msgs = probe.sample(JointState, "/joint_states", 20, 10.0, qos_profile_sensor_data)
    assert min(m.header.stamp.sec for m in msgs) == 0  # time restarts at 0
    probe.wait_for(lambda: not simulator_error(), 5.0, "simulator OK after reset")
    # the monitor restarts its window on the backwards stamp and recovers
    try:
        probe.wait_for(lambda: int(values_of(monitor_status(box))["restart_stamp_backwards"]) > restarts, 10.0,
                       "monitor restart")
        probe.wait_for(lambda: monitor_status(box).level == DiagnosticStatus.OK, 20.0, "monitor OK after reset")
    except TimeoutError as exc:
        pytest.fail(f"{exc}: {values_of(monitor_status(box))}\n{procs['monitor'].log()[-3000:]}")


@pytest.mark.parametrize("robot, dim, base", [("quadruped", 28, "base"), ("spider", 44, "torso")])
def test_floating_base_over_dds(robot, dim, base):
    """Floating base: /odom joined to /joint_states by stamp, MuJoCo C simulator, FD monitor (both contact robots)."""
    private_domain()
    procs = [NodeProcess("simulator", params=dict(robot=robot, backend="mujoco")),
             # (a contact robot's Jacobians can cost more than its period on a loaded machine; the latency budget
             # would then subsample and publish no spectrum: this test is about the floating base, so it may lag)
             NodeProcess("monitor", params=dict(robot=robot, backend="fd", fd_differences="forward", max_threads=2,
                                                window=200, hop=50, transient=50, max_latency_s=600.0))]
    probe = Probe()
    spectra = probe.collect(Float64MultiArray, "/monitor/spectrum")
    diagnostics = probe.collect(DiagnosticArray, "/diagnostics")
    try:
        print(f"\n{robot} start-up [s]: {wait_all_ready(dict(zip(('sim', 'mon'), procs)), STARTUP_TIMEOUT)}")
        probe.wait_for(lambda: len(spectra) >= 3, 120.0, f"{robot} spectrum")
        assert spectra[-1].layout.dim[0].size == dim and len(spectra[-1].data) == dim
        assert np.all(np.isfinite(spectra[-1].data))
        odom = probe.sample(Odometry, "/odom", 5, 10.0, qos_profile_sensor_data)
        assert odom[-1].child_frame_id == base and odom[-1].header.frame_id == "odom"
        def status():
            found = [s for m in list(diagnostics) for s in m.status if s.name == f"lyap_monitor: {robot}"]
            return found[-1] if found else None
        probe.wait_for(lambda: status() is not None and int(values_of(status())["windows_computed"]) >= 3,
                       10.0, f"{robot} diagnostics")
        vals = values_of(status())
        for reason in ("names", "length", "non_finite", "quaternion"):
            assert int(vals[f"rejected_{reason}"]) == 0, vals
        print(f"{robot} window spectrum [1/s]: {np.round(spectra[-1].data, 3).tolist()}; {status().message}")
    finally:
        probe.close()
        assert [p.stop() for p in procs] == [0, 0]


def test_two_robots_in_two_namespaces_do_not_cross_talk():
    """simulator + monitor in /arm1 and in /arm2 on one domain: each monitor hears only its simulator."""
    private_domain()
    procs = {}
    for ns, rate in (("arm1", 1000.0), ("arm2", 500.0)):
        procs[f"{ns}/simulator"] = NodeProcess("simulator", "-r", f"__ns:=/{ns}",
                                               params=dict(backend="mujoco", rate_hz=rate))
        procs[f"{ns}/monitor"] = NodeProcess("monitor", "-r", f"__ns:=/{ns}",
                                             params=dict(backend="fd", window=200, hop=50, transient=50))
    probe = Probe()
    spectra = {ns: probe.collect(Float64MultiArray, f"/{ns}/monitor/spectrum") for ns in ("arm1", "arm2")}
    diagnostics = probe.collect(DiagnosticArray, "/diagnostics")
    root = probe.collect(JointState, "/joint_states", qos_profile_sensor_data)

    def status(name):
        found = [s for m in list(diagnostics) for s in m.status if s.name == name]
        return found[-1] if found else None
    try:
        print(f"\nnamespaced start-up [s]: {wait_all_ready(procs, STARTUP_TIMEOUT)}")
        probe.wait_for(lambda: all(len(s) >= 3 for s in spectra.values()), 60.0, "spectra in both namespaces")
        # a gain change in /arm2 reaches /arm2's monitor only
        assert probe.set_parameters("arm2/simulator", {"Kd": [8.0, 8.0]})[0].successful
        procs["arm2/monitor"].wait_for_log("following simulator parameters: Kd=[8.0, 8.0]", 10.0)
        # then one in /arm1: once /arm1's monitor follows it, the earlier /arm2 event has passed it by too
        assert probe.set_parameters("arm1/simulator", {"Kd": [7.0, 7.0]})[0].successful
        procs["arm1/monitor"].wait_for_log("following simulator parameters: Kd=[7.0, 7.0]", 10.0)
        assert "Kd=[8.0, 8.0]" not in procs["arm1/monitor"].log()
        assert "Kd=[7.0, 7.0]" not in procs["arm2/monitor"].log()
        for ns in ("arm1", "arm2"):
            probe.wait_for(lambda: status(f"/{ns}/lyap_monitor: manipulator") is not None
                           and status(f"/{ns}/simulator: manipulator") is not None, 10.0, f"{ns} diagnostics")
            mon = status(f"/{ns}/lyap_monitor: manipulator")
            assert mon.hardware_id == f"/{ns}/monitor"
            assert status(f"/{ns}/simulator: manipulator").hardware_id == f"/{ns}/simulator"
            vals = values_of(mon)
            # two streams with the same stamps would restart the window all the time
            assert int(vals["restart_stamp_backwards"]) == 0 and int(vals["restart_stamp_repeat"]) == 0, vals
            assert int(vals["windows_published"]) >= 3
        assert root == [], "nothing on the global /joint_states"
    finally:
        probe.close()
        assert [p.stop() for p in procs.values()] == [0] * 4


def test_optimize_on_the_default_launch_makes_the_arm_more_robust_at_no_task_cost():
    """Issue 24: simulator and optimizer with config/manipulator.yaml (what ``ros2 launch`` gives), one call.

    The call must apply gains whose L_lambda is more negative and whose task cost is not higher,
    say what changed and by how much, and the simulator must run the gains it names.  Its before
    and after values are recomputed here on the MuJoCo C loss (lyap_monitor.optimize.evaluate)
    from the gains read back from the simulator.
    """
    from lyap_monitor import optimize, systems
    config = str(pathlib.Path(__file__).resolve().parents[1] / "config" / "manipulator.yaml")
    private_domain()
    procs = {"simulator": NodeProcess("simulator", params_file=config),
             "optimizer": NodeProcess("optimizer", params_file=config)}
    probe = Probe()
    try:
        procs["simulator"].wait_for_log("ready", STARTUP_TIMEOUT)
        print(f"\noptimizer ready after {procs['optimizer'].wait_for_log('ready', OPTIMIZER_READY_TIMEOUT):.1f} s")
        before = probe.get_parameters("simulator", GAINS)
        start = time.monotonic()
        response = probe.call(Trigger, "/optimizer/optimize", Trigger.Request(), timeout=600.0)
        print(f"default launch, {time.monotonic() - start:.1f} s: {response.message}")
        report = json.loads(response.message)
        after = probe.get_parameters("simulator", GAINS)
    finally:
        probe.close()
        assert [p.stop() for p in procs.values()] == [0, 0]
    assert response.success and report["status"] == "applied", report
    assert report["after"]["robustness"] < report["before"]["robustness"], report
    assert report["after"]["cost"] <= report["before"]["cost"], report
    assert report["delta"]["robustness"] == pytest.approx(report["after"]["robustness"] - report["before"]["robustness"])
    assert "x0" in report["robustness_quantity"] and "not the monitor" in report["robustness_quantity"]
    assert report["changes"], report
    for k in GAINS:
        np.testing.assert_array_equal(np.asarray(after[k]), report["params"][k])
        if k in report["changes"]:
            assert report["changes"][k] == {"before": list(before[k]), "after": list(after[k])}
        else:
            np.testing.assert_array_equal(np.asarray(after[k]), np.asarray(before[k]))
    arm = systems.get("manipulator")
    for side, gains in (("before", before), ("after", after)):
        ev = optimize.evaluate(arm, {k: np.asarray(v) for k, v in gains.items()}, horizon_steps=report["horizon_steps"],
                               robustness_weight=report["robustness_weight"], backend="mujoco")
        assert ev.robustness == pytest.approx(report[side]["robustness"], rel=1e-9), side
        assert ev.cost == pytest.approx(report[side]["cost"], rel=1e-9), side



def test_realtime_paces_the_simulator_and_false_steps_as_fast_as_it_can():
    """``realtime`` (settable at run time): paced at ``rate_hz`` = 5 the simulator's step counter grows by at most
    5 per second of its own diagnostics stamps; with ``realtime: false`` it outgrows that pace by far (any
    machine steps the arm more than 50 times a second); paced again, it keeps the pace again (no catch-up burst).
    One simulator, compared with its own clock: no twin, no rate a loaded machine must reach."""
    rate = 5.0
    private_domain()
    sim = NodeProcess("simulator", "-r", "__node:=pacer", params=dict(backend="mujoco", rate_hz=rate))
    probe = Probe()
    diagnostics = probe.collect(DiagnosticArray, "/diagnostics")

    def reports() -> list:
        """(publication stamp [s], steps) of each diagnostics report of the pacer, in order."""
        return [(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, int(values_of(s)["steps"]))
                for m in list(diagnostics) for s in m.status if s.hardware_id == "/pacer"]

    def steps_per_second(after: int):
        """Steps per second between the first report after index ``after`` and the latest one, once ≥ 2 s apart."""
        found = reports()[after:]
        if len(found) < 2 or found[-1][0] - found[0][0] < 2.0:
            return None
        return (found[-1][1] - found[0][1]) / (found[-1][0] - found[0][0]), found[-1][0] - found[0][0]

    def paced(what: str) -> None:
        after = len(reports())
        probe.wait_for(lambda: steps_per_second(after) is not None, 30.0, what)
        measured, span = steps_per_second(after)
        print(f"\n{what}: {measured:.2f} steps/s over {span:.1f} s")
        assert measured * span <= rate * span + 2, (what, reports()[after:])  # ±1 step at each end

    try:
        sim.wait_for_log("ready", STARTUP_TIMEOUT)
        paced("paced at 5 Hz")
        assert probe.set_parameters("pacer", {"realtime": False})[0].successful
        after = len(reports())
        probe.wait_for(lambda: (r := steps_per_second(after)) is not None and r[0] > 10 * rate, 60.0,
                       "the unpaced simulator past ten times its pace")
        print(f"unpaced: {steps_per_second(after)[0]:.0f} steps/s")
        assert probe.set_parameters("pacer", {"realtime": True})[0].successful
        probe.wait_for(lambda: len(reports()) > after + 3, 10.0, "a report after the switch")  # (applied by then)
        paced("paced again")
    finally:
        probe.close()
        assert sim.stop() == 0, sim.log()
