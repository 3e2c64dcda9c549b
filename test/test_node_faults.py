"""Fault handling of the simulator and optimizer nodes, as separate processes over real DDS.

Default (fast) tests share one simulator + monitor (manipulator) on a private
ROS domain: invalid parameter updates, mixed batches, the optimizer refusing
while it compiles, while the simulator is down and for invalid settings, and
both restart orders (monitor, then simulator).  The tests of an optimisation that
runs (concurrent calls, non-finite rollouts, all-or-nothing apply) use a fake
simulator node in the test process and the optimizer's CPU default, MuJoCo C
(no JIT compile of the loss).
"""
from __future__ import annotations

import json
import math
import signal
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import SetParametersResult
from rcl_interfaces.srv import SetParametersAtomically
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

import lyap_monitor  # noqa: F401  (float64, XLA flag)
from lyap_monitor import message_fields, systems
from ros_harness import NodeProcess, Probe, private_domain

pytestmark = pytest.mark.ros

STARTUP_TIMEOUT = 300.0  # s; JIT compiles share two cores with other test runs
MONITOR = dict(window=200, hop=50, transient=50)
GAINS = ("Kp", "Kd", "Kc")
SYSTEM = systems.get("manipulator")
THETA = tuple(SYSTEM.param_specs)
SIM_STATUS = "simulator: manipulator"
MON_STATUS = "lyap_monitor: manipulator"


def reports(box, name: str) -> list:
    """The statuses named ``name`` on /diagnostics so far, in order of arrival."""
    return [s for m in list(box["diagnostics"]) for s in m.status if s.name == name]


def last_status(box, name: str) -> DiagnosticStatus | None:
    found = reports(box, name)
    return found[-1] if found else None


def values_of(status: DiagnosticStatus) -> dict:
    return {kv.key: kv.value for kv in status.values}


def wait_ready(procs, timeout: float = STARTUP_TIMEOUT) -> None:
    for p in procs:
        p.wait_for_log("ready", timeout)


@pytest.fixture(scope="module")
def ros():
    private_domain()
    procs = {"simulator": NodeProcess("simulator"), "monitor": NodeProcess("monitor", params=MONITOR)}
    probe = Probe()
    box = {"diagnostics": probe.collect(DiagnosticArray, "/diagnostics"),
           "spectrum": probe.collect(Float64MultiArray, "/monitor/spectrum")}
    try:
        wait_ready(procs.values())
        yield probe, procs, box
    finally:
        probe.close()
        for p in procs.values():
            p.stop()


# --- invalid parameter updates on the simulator ---------------------------------------------

def state_of(msg: JointState, layout) -> np.ndarray:
    x = np.zeros(layout.state_dim)
    assert message_fields.JointStateDecoder(layout).decode(msg.name, msg.position, msg.velocity, x) is None
    return x


def effort_error(msgs, theta) -> float:
    """Largest |published effort − controller(x, θ)| [N·m] over ``msgs``."""
    layout = message_fields.layout_for(SYSTEM)
    worst = 0.0
    for msg in msgs:
        ctrl = np.asarray(SYSTEM.robot.controller(state_of(msg, layout), theta))
        worst = max(worst, float(np.max(np.abs(message_fields.joint_efforts(ctrl, layout) - msg.effort))))
    return worst


def theta_from(values: dict) -> dict:
    return systems.validate_params(SYSTEM, {k: np.asarray(values[k], dtype=np.float64).reshape(
        SYSTEM.param_specs[k].shape) for k in THETA})


def assert_published_with(probe, theta) -> None:
    """The efforts on /joint_states are the controller with ``theta`` (and not with doubled gains)."""
    msgs = probe.sample(JointState, "/joint_states", 50, 10.0, qos_profile_sensor_data)
    assert effort_error(msgs, theta) < 1e-9
    doubled = {**theta, **{k: 2.0 * theta[k] for k in GAINS}}
    assert effort_error(msgs, doubled) > 1e-3  # the check can tell gains apart


# (parameters, fragment of the reason): non-finite, negative, out of range, wrong type/size,
# unknown, read-only; θ entries and the node's own settings.
INVALID = [
    ({"Kp": [math.nan, 20.0]}, "non-finite"),
    ({"Kd": [5.0, math.inf]}, "non-finite"),
    ({"Kd": [-1.0, 5.0]}, "outside"),
    ({"Kc": [2000.0, 100.0]}, "outside"),
    ({"Kp": "stiff"}, "type"),
    ({"Kc": [1.0, 1.0, 1.0]}, "expected 2 values"),
    ({"rate_hz": -5.0}, "range"),
    ({"rate_hz": math.nan}, "range"),
    ({"rate_hz": "fast"}, "type"),
    ({"perturb_scale": -0.1}, "range"),
    ({"robot": "quadruped"}, "read-only"),
    ({"bogus_gain": 1.0}, "declared"),
]


def test_invalid_simulator_parameters_rejected_logged_and_counted(ros):
    probe, procs, box = ros
    names = THETA + ("rate_hz", "perturb_scale", "robot")
    before = probe.get_parameters("simulator", names)
    probe.wait_for(lambda: last_status(box, SIM_STATUS) is not None, 10.0, "simulator diagnostics")
    n = len(reports(box, SIM_STATUS))
    probe.wait_for(lambda: len(reports(box, SIM_STATUS)) > n, 10.0, "a report after get_parameters")  # current
    base = int(values_of(last_status(box, SIM_STATUS))["rejected_parameter_updates"])
    logged = procs["simulator"].log().count("rejected parameter update")
    for values, fragment in INVALID:
        results = probe.set_parameters("simulator", values)
        assert len(results) == 1 and not results[0].successful, values
        assert fragment in results[0].reason.lower(), (values, results[0].reason)
    after = probe.get_parameters("simulator", names)
    for k in names:
        np.testing.assert_array_equal(np.asarray(after[k]), np.asarray(before[k]), err_msg=k)
    assert_published_with(probe, theta_from(before))
    # every rejection is in the log with its reason, and counted on /diagnostics
    probe.wait_for(lambda: procs["simulator"].log().count("rejected parameter update") == logged + len(INVALID),
                   5.0, "one warning per rejection")
    assert "non-finite" in procs["simulator"].log()
    probe.wait_for(lambda: int(values_of(last_status(box, SIM_STATUS))["rejected_parameter_updates"])
                   == base + len(INVALID), 5.0, "rejections counted on /diagnostics")
    status = last_status(box, SIM_STATUS)
    assert status.level == DiagnosticStatus.OK and "bogus_gain" in values_of(status)["last_rejection"]


def atomically(probe, parameters):
    request = SetParametersAtomically.Request(parameters=[p.to_parameter_msg() for p in parameters])
    return probe.call(SetParametersAtomically, "/simulator/set_parameters_atomically", request).result


def test_mixed_batch_atomic_rejects_all_plain_applies_per_parameter(ros):
    probe, _, _ = ros
    before = probe.get_parameters("simulator", THETA)
    new_kp = [31.0, 29.0]
    for bad in (Parameter("Kd", value=[math.inf, 5.0]), Parameter("bogus_gain", value=1.0)):
        result = atomically(probe, [Parameter("Kp", value=new_kp), bad])
        assert not result.successful and result.reason, bad.name
        assert np.asarray(probe.get_parameters("simulator", ["Kp"])["Kp"]).tolist() == list(before["Kp"])
    assert_published_with(probe, theta_from(before))
    # plain SetParameters is per parameter (rclpy): the valid entry is applied, the invalid one not
    results = probe.set_parameters("simulator", {"Kp": new_kp, "Kd": [math.inf, 5.0]})
    try:
        assert [r.successful for r in results] == [True, False]
        now = probe.get_parameters("simulator", THETA)
        assert np.asarray(now["Kp"]).tolist() == new_kp and np.asarray(now["Kd"]).tolist() == list(before["Kd"])
        assert_published_with(probe, theta_from(now))
    finally:
        assert atomically(probe, [Parameter("Kp", value=list(before["Kp"]))]).successful


# --- the optimizer: busy, simulator down, invalid settings (no compile needed) ---------------

def optimize_report(probe, node: str, timeout: float = 30.0):
    response = probe.call(Trigger, f"/{node}/optimize", Trigger.Request(), timeout=timeout)
    return response.success, json.loads(response.message)


def test_optimize_while_compiling_is_busy_and_applies_nothing(ros):
    probe, _, box = ros
    # the MJX loss-and-gradient warm-up (25-50 s of compile quiet; MuJoCo C, the CPU default, warms up in a
    # few seconds) and no persistent cache, so the call below comes long before the compile ends; the
    # optimizer is stopped during its compile, so that compile costs the suite only seconds
    opt = NodeProcess("optimizer", "-r", "__node:=compiling", params=dict(horizon_s=0.3, compile_cache_dir="",
                                                                          backend="mjx"), domain=probe.domain_id)
    try:
        opt.wait_for_log("services up", 60.0)
        before = probe.get_parameters("simulator", GAINS)
        ok, report = optimize_report(probe, "compiling")
        assert not ok and report["status"] == "busy" and "compile" in report["reason"], report
        assert "ready" not in opt.log(), "the compile finished too early for this test"

        def optimizer_status():
            found = [s for m in list(box["diagnostics"]) for s in m.status
                     if s.hardware_id == "/compiling" and values_of(s)["busy_refusals"] == "1"]
            return found[-1] if found else None
        probe.wait_for(lambda: optimizer_status() is not None, 5.0, "optimizer diagnostics")
        assert values_of(optimizer_status())["state"] == "compiling"
        assert "optimize refused: the warm-up compile is still running" in opt.log()
        after = probe.get_parameters("simulator", GAINS)
        for k in GAINS:
            np.testing.assert_array_equal(np.asarray(after[k]), np.asarray(before[k]))
    finally:
        assert opt.stop(signal.SIGTERM) == 0, opt.log()  # a stop during the compile is clean too


def test_optimizer_rejects_invalid_settings(ros):
    probe, _, _ = ros
    opt = NodeProcess("optimizer", "-r", "__node:=settings", params=dict(warm_up_robot=""), domain=probe.domain_id)
    try:
        opt.wait_for_log("ready", 60.0)
        names = ["robustness_weight", "iterations", "learning_rate", "horizon_s", "simulator_node",
                 "allow_robustness_loss"]
        before = probe.get_parameters("settings", names)
        for values, fragment in [({"robustness_weight": math.nan}, "range"),
                                 ({"robustness_weight": -2.0}, "range"),
                                 ({"iterations": -1}, "range"), ({"learning_rate": 0.0}, "range"),
                                 ({"horizon_s": math.inf}, "range"), ({"simulator_node": "other"}, "read-only"),
                                 ({"allow_robustness_loss": 1}, "type")]:
            result = probe.set_parameters("settings", values)[0]
            assert not result.successful and fragment in result.reason, (values, result.reason)
        # atomically: a valid entry next to an invalid one is not applied either
        request = SetParametersAtomically.Request(parameters=[
            Parameter("iterations", value=3).to_parameter_msg(),
            Parameter("robustness_weight", value=math.nan).to_parameter_msg()])
        assert not probe.call(SetParametersAtomically, "/settings/set_parameters_atomically",
                              request).result.successful
        assert probe.get_parameters("settings", names) == before
    finally:
        assert opt.stop(signal.SIGTERM) == 0, opt.log()


# --- restarts --------------------------------------------------------------------------------

def test_monitor_restart_while_simulator_runs(ros):
    probe, procs, box = ros
    probe.wait_for(lambda: len(box["spectrum"]) >= 2, 60.0, "spectra before the restart")
    assert procs["monitor"].stop(signal.SIGINT) == 0
    procs["monitor"] = NodeProcess("monitor", params=MONITOR, domain=probe.domain_id)
    n = len(box["spectrum"])
    waited = probe.wait_for(lambda: len(box["spectrum"]) >= n + 3, STARTUP_TIMEOUT, "spectra after the restart")
    print(f"\nmonitor restart: spectra again after {waited:.1f} s (incl. its compile)")
    probe.wait_for(lambda: last_status(box, MON_STATUS) is not None
                   and last_status(box, MON_STATUS).level == DiagnosticStatus.OK
                   and int(values_of(last_status(box, MON_STATUS))["windows_computed"]) >= 3, 10.0,
                   "new monitor OK")
    assert np.all(np.isfinite(box["spectrum"][-1].data))


def test_simulator_crash_and_restart_while_monitor_runs(ros):
    """SIGKILL the simulator; the optimizer fails cleanly meanwhile; a new simulator is picked up."""
    probe, procs, box = ros
    probe.wait_for(lambda: last_status(box, MON_STATUS) is not None
                   and last_status(box, MON_STATUS).level == DiagnosticStatus.OK, 60.0, "monitor OK")
    base = values_of(last_status(box, MON_STATUS))
    opt = NodeProcess("optimizer", params=dict(warm_up_robot="", timeout_s=1.0), domain=probe.domain_id)
    try:
        opt.wait_for_log("ready", 60.0)
        procs["simulator"].stop(signal.SIGKILL)
        # (b) ~/optimize while the simulator is down: a clear failure within ~timeout_s, nothing applied
        for _ in range(2):  # and the optimizer keeps serving (a call that hung would time out)
            ok, report = optimize_report(probe, "optimizer")
            assert not ok and report["status"] == "failed", report
            assert "/simulator/get_parameters" in report["reason"] and "1 s" in report["reason"], report
        assert "after" not in report and "params" not in report
        assert opt.proc.poll() is None and procs["monitor"].proc.poll() is None
        procs["simulator"] = NodeProcess("simulator", domain=probe.domain_id)
        procs["simulator"].wait_for_log("ready", STARTUP_TIMEOUT)
        # the new simulator's stamps start again at 0: the monitor restarts its window and resumes
        probe.wait_for(lambda: int(values_of(last_status(box, MON_STATUS))["restart_stamp_backwards"])
                       >= int(base["restart_stamp_backwards"]) + 1, 30.0, "monitor window restart")
        n = int(values_of(last_status(box, MON_STATUS))["windows_computed"])
        probe.wait_for(lambda: int(values_of(last_status(box, MON_STATUS))["windows_computed"]) >= n + 3
                       and last_status(box, MON_STATUS).level == DiagnosticStatus.OK, 30.0,
                       "monitor windows after the simulator restart")
        warn = [s for m in list(box["diagnostics"]) for s in m.status
                if s.name == "optimizer" and s.level == DiagnosticStatus.WARN]
        assert warn and "failed" in warn[-1].message and values_of(warn[-1])["failed"] == "2"
    finally:
        assert opt.stop(signal.SIGTERM) == 0, opt.log()


# --- an optimisation that runs, against a fake simulator -------------------------------------

class FakeSimulator:
    """A node named ``fakesim`` in the test process with the manipulator's parameters.

    It refuses any update that contains ``refuse`` (a parameter name) and records
    the names of every batch its parameter callback saw.
    """

    def __init__(self, refuse: str | None = None):
        self.probe = Probe("fakesim")
        node = self.probe.node
        node.declare_parameter("robot", "manipulator")
        for k in THETA:
            node.declare_parameter(k, [float(v) for v in SYSTEM.params[k]])
        self.refuse = refuse
        self.batches: list[list[str]] = []
        node.add_on_set_parameters_callback(self._on_set)

    def _on_set(self, parameters):
        names = [p.name for p in parameters]
        self.batches.append(names)
        if self.refuse in names:
            return SetParametersResult(successful=False, reason=f"fakesim refuses {self.refuse}")
        return SetParametersResult(successful=True)

    def values(self) -> dict:
        return {k: list(self.probe.node.get_parameter(k).value) for k in THETA}

    def reset(self) -> None:
        """The nominal θ again, so that each test starts where an improvement exists (any test order)."""
        self.refuse, self.batches = None, []
        assert all(r.successful for r in self.probe.node.set_parameters(
            [Parameter(k, value=[float(v) for v in SYSTEM.params[k]]) for k in THETA]))


@pytest.fixture(scope="module")
def compiled():
    """A fake simulator and an optimizer bound to it, after its (long) warm-up compile."""
    private_domain()
    fake = FakeSimulator()
    opt = NodeProcess("optimizer", params=dict(simulator_node="fakesim", horizon_s=0.3, iterations=3,
                                               learning_rate=0.2, robustness_weight=0.03, timeout_s=10.0))
    try:
        print(f"\noptimizer warm-up compile: {opt.wait_for_log('ready', 600.0):.1f} s")
        yield fake, opt
    finally:
        assert opt.stop(signal.SIGTERM) == 0, opt.log()
        fake.probe.close()


def test_optimize_twice_concurrently(compiled):
    fake, _ = compiled
    fake.reset()
    client = fake.probe.client(Trigger, "/optimizer/optimize")
    assert client.wait_for_service(timeout_sec=10.0)
    calls = [client.call_async(Trigger.Request()), client.call_async(Trigger.Request())]  # at once, no sleep
    fake.probe.wait_for(lambda: all(c.done() for c in calls), 300.0, "both optimize answers")
    answers = [(c.result().success, json.loads(c.result().message)) for c in calls]
    busy = [a for a in answers if a[1]["status"] == "busy"]
    assert busy == [(False, {"status": "busy", "reason": "an optimisation is already running"})], answers
    ok, report = next(a for a in answers if a[1]["status"] != "busy")
    assert ok and report["status"] == "applied", report
    assert {k: fake.values()[k] for k in GAINS} == report["params"]
    fake.probe.destroy(client)


def test_optimize_applies_all_gains_or_none(compiled):
    """The gains go in one atomic request: a simulator refusing Kc keeps its old Kp and Kd too."""
    fake, _ = compiled
    fake.reset()
    before = fake.values()
    fake.refuse, fake.batches = "Kc", []
    try:
        ok, report = optimize_report(fake.probe, "optimizer", timeout=300.0)
    finally:
        fake.refuse = None
    assert not ok and report["status"] == "failed", report
    assert "simulator rejected the gains: fakesim refuses Kc" == report["reason"]
    assert sorted(fake.batches[-1]) == sorted(GAINS)  # one batch with all gains
    assert fake.values() == before


def test_optimize_non_finite_rollout_fails_and_applies_nothing(compiled):
    """m = 10 g with Kd = 199 N·m·s/rad: explicit Euler grows ~19× per 1 ms step, overflowing in 0.3 s."""
    fake, opt = compiled
    fake.reset()
    assert all(r.successful for r in fake.probe.node.set_parameters(
        [Parameter("m", value=[0.01, 0.01]), Parameter("Kd", value=[199.0, 199.0])]))
    before = fake.values()
    fake.batches = []
    ok, report = optimize_report(fake.probe, "optimizer", timeout=300.0)
    assert not ok and report["status"] == "failed", report
    assert report["reason"].startswith("failed: nominal") and "not finite" in report["reason"], report
    assert fake.values() == before and fake.batches == []  # nothing was written
    assert "not finite" in opt.log()
