"""Nodes with a PID spec, as real processes over DDS.

* A node given a spec it cannot use ends with one clear ERROR line and status 2.
* The monitor follows a ros2_control-style controller node: it reads that node's
  ``gains.<joint>.p/i/d`` parameters at start-up and adopts a later change.
* The monitor observes the PID's integral along the simulator's JointStates: its L_λ is the
  recording's offline one and the exact closed loop's.
* ``~/optimize`` tunes the PID gains of the running simulator, never to a higher L_λ or task cost.
"""
from __future__ import annotations

import json
import pathlib

import pytest

from rclpy.parameter import Parameter

from ros_harness import NodeProcess, Probe, private_domain

pytestmark = pytest.mark.ros

MODEL = pathlib.Path(__file__).with_name("models") / "arm3_pid.xml"
STARTUP_TIMEOUT = 120.0  # s; the machine is shared and loaded


@pytest.mark.parametrize("executable", ["monitor", "simulator"])
def test_node_with_a_missing_pid_gain_exits_2(executable, tmp_path):
    spec = tmp_path / "pid.yaml"
    spec.write_text(json.dumps({"joints": ["pan", "lift", "elbow"], "posture": [0, 0, 0],
                                "gains": {"pan": {"p": 1.0}, "lift": {"p": 1.0}, "elbow": {"i": 1.0}}}))
    private_domain()
    proc = NodeProcess(executable, params=dict(model=str(MODEL), controller=str(spec)))
    proc.proc.wait(STARTUP_TIMEOUT)
    log = proc.log()
    print(f"\n{executable}: exit {proc.proc.returncode}; log:\n{log}")
    assert proc.proc.returncode == 2, log
    errors = [line for line in log.splitlines() if "error" in line.lower()]
    assert len(errors) == 1 and "Traceback" not in log, log
    assert "missing gain gains.elbow.p" in errors[0], log


def test_monitor_follows_ros2_control_gains_of_a_controller_node(tmp_path):
    spec = tmp_path / "pid.yaml"
    spec.write_text(json.dumps({"joints": ["pan", "lift", "elbow"], "posture": [0, 0, 0],
                                "gains": {j: {"p": 1.0, "i": 0.5, "d": 0.1} for j in ("pan", "lift", "elbow")}}))
    private_domain()
    controller = Probe("pid_controller")  # stands in for a ros2_control controller: gains.<joint>.p/i/d
    for joint, (p, i, d) in {"pan": (40.0, 30.0, 3.0), "lift": (60.0, 80.0, 4.0), "elbow": (30.0, 40.0, 2.0)}.items():
        for key, value in zip("pid", (p, i, d)):
            controller.node.declare_parameter(f"gains.{joint}.{key}", value)
    monitor = NodeProcess("monitor", params=dict(model=str(MODEL), controller=str(spec),
                                                 simulator_node="/pid_controller"))
    try:
        monitor.wait_for_log("following simulator parameters: Kp=[40.0, 60.0, 30.0], Ki=[30.0, 80.0, 40.0], "
                             "Kd=[3.0, 4.0, 2.0]", STARTUP_TIMEOUT)
        assert all(r.successful for r in controller.node.set_parameters([Parameter("gains.lift.p", value=75.0)]))
        monitor.wait_for_log("following simulator parameters: Kp=[40.0, 75.0, 30.0]", 30.0)
    finally:
        code = monitor.stop()
        controller.close()
    assert code == 0 and "Traceback" not in monitor.log(), monitor.log()


def test_monitor_observes_the_pid_integral_as_offline(tmp_path, monkeypatch):
    """The simulator runs the PID arm with its pan integral clamped; the monitor fills the integral in
    along the JointStates it receives (`controller_observer`).  After a simulator reset (the run from
    x0, integral 0) every live window's L_λ equals ``lyap bag``'s on the same recorded states and the
    exact closed loop's (the package's MuJoCo C twin stepping the integral), to 1e-9; the answer with
    the integral held at 0 differs by 10^4 times that tolerance and more."""
    import numpy as np
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, Header
    from std_srvs.srv import Trigger

    from lyap_monitor import bag, controller_observer, jacobians
    from lyap_monitor.monitor_settings import MonitorSettings
    from test_controller_observer import GAINS, JOINTS, POSTURE, _exact_windows, pid_system
    spec = tmp_path / "pid.yaml"
    spec.write_text(json.dumps({"joints": JOINTS, "posture": POSTURE, "gains": GAINS, "substeps": 2}))
    window, hop, transient = 100, 25, 10
    private_domain()
    probe = Probe()
    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    joint_states = probe.collect(JointState, "/joint_states", reliable)
    spectra = probe.collect(Float64MultiArray, "/monitor/spectrum", reliable)
    stamps = probe.collect(Header, "/monitor/window_stamp", reliable)
    monitor = NodeProcess("monitor", params=dict(model=str(MODEL), controller=str(spec), backend="fd", window=window,
                                                 hop=hop, transient=transient))
    simulator = None
    try:
        monitor.wait_for_log("ready", STARTUP_TIMEOUT)
        # half of real time (the stamps are simulation time): no message lost in this process's recorder
        simulator = NodeProcess("simulator", params=dict(model=str(MODEL), controller=str(spec), backend="mujoco",
                                                         rate_hz=125.0))
        probe.wait_for(lambda: len(stamps) >= 2, STARTUP_TIMEOUT, "live windows")
        assert probe.call(Trigger, "/simulator/reset", Trigger.Request()).success
        probe.wait_for(lambda: sum(h.frame_id == stamps[-1].frame_id for h in list(stamps)) >= 8
                       and stamps[-1].frame_id != stamps[0].frame_id, 60.0, "8 live windows after the reset")
        assert simulator.stop() == 0
    finally:
        probe.close()
        if simulator is not None:
            simulator.stop()
        assert monitor.stop() == 0, monitor.log()
    label = stamps[-1].frame_id
    first_ns = int(label.split("first_stamp_ns=")[1])
    live = {h.stamp.sec * 10**9 + h.stamp.nanosec: float(np.sum(s.data))
            for h, s in zip(list(stamps), list(spectra)) if h.frame_id == label}
    js_ns = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in joint_states]
    reset_at = max(i for i in range(1, len(js_ns)) if js_ns[i] < js_ns[i - 1])
    assert first_ns == js_ns[reset_at] == 0  # the monitor's run starts at the reset, integral 0
    recs = [("/joint_states", bag.JOINT_STATE, ns, bag.joint_state_message(ns, m.name, list(m.position),
                                                                           list(m.velocity), list(m.effort)))
            for m, ns in zip(joint_states[reset_at:], js_ns[reset_at:])]
    bag.write_bag(tmp_path / "run", recs)
    system = pid_system(tmp_path)
    settings = MonitorSettings(window=window, hop=hop, transient=transient, backend="fd")
    offline = bag.analyze(tmp_path / "run", system, theta=system.params, settings=settings)
    with monkeypatch.context() as m:  # the answer before the observer: the integral held at 0
        m.setattr(controller_observer, "make", lambda system: None)
        held = bag.analyze(tmp_path / "run", system, theta=system.params, settings=settings)
    n = len(recs)
    exact = dict(zip(range(transient + hop - 1, n, hop), _exact_windows(system, jacobians.c_trajectory(
        system, system.params, n), system.params, n=n, transient=transient, hop=hop, window=window)[0]))
    dt_ns = round(system.dt * 1e9)
    compared, moved = 0, 0
    for stamp, value, c0_value, gen in zip(offline.stamps_ns, offline.robustness, held.robustness,
                                           offline.generations):
        if gen != 0 or stamp not in live:  # a message the monitor lost restarts its run: windows moved
            moved += stamp in live or gen != 0
            continue
        assert live[stamp] == pytest.approx(value, rel=1e-9) and value == pytest.approx(exact[stamp // dt_ns],
                                                                                          rel=1e-9)
        compared += 1
    differs = [abs(c - v) for s, v, c in zip(offline.stamps_ns, offline.robustness, held.robustness) if s in live]
    print(f"\nlive vs offline vs exact: {compared} windows agree to 1e-9 ({moved} moved); with the integral held "
          f"at 0 the live windows differ by up to {max(differs):.3g} 1/s")
    # (held at 0, the torque is wrong by the integral's value, and the plant's Jacobian depends on the torque)
    assert compared >= 5 and max(differs) > 1e-5 * abs(offline.robustness[-1])


def test_optimize_tunes_the_pid_gains_of_the_running_simulator(tmp_path):
    """``~/optimize`` with a PID spec: one call tunes Kp, Ki and Kd, the simulator runs the gains the answer
    names, and the answer's L_λ and task cost before and after are those of an independent computation
    (test/independent_fd.py: control_toolbox's PID in numpy, mj_step, centred FD) of the start's and of
    the applied gains; neither is higher after."""
    import numpy as np
    from std_srvs.srv import Trigger

    import independent_fd as ref
    import mujoco
    from test_controllers_pid import GAINS, JOINTS, POSTURE, SUBSTEPS, _pid_law
    spec = tmp_path / "pid.yaml"
    spec.write_text(json.dumps({"joints": JOINTS, "posture": POSTURE, "gains": GAINS, "substeps": SUBSTEPS}))
    model_params = dict(model=str(MODEL), controller=str(spec))
    horizon_s, iterations = 0.1, 3
    private_domain()
    probe = Probe()
    procs = [NodeProcess("simulator", params=dict(**model_params, backend="mujoco")),
             NodeProcess("optimizer", params=dict(**model_params, horizon_s=horizon_s, iterations=iterations))]
    try:
        for p in procs:
            p.wait_for_log("ready", STARTUP_TIMEOUT)
        before = probe.get_parameters("simulator", ["Kp", "Ki", "Kd"])
        response = probe.call(Trigger, "/optimizer/optimize", Trigger.Request(), timeout=120.0)
        report = json.loads(response.message)
        print(f"\noptimize: {report['reason']}")
        after = probe.get_parameters("simulator", ["Kp", "Ki", "Kd"])
    finally:
        probe.close()
        codes = [p.stop() for p in procs]
    assert codes == [0, 0], [p.log() for p in procs]
    assert response.success and report["status"] == "applied", report
    assert set(report["changes"]) == {"Kp", "Ki", "Kd"} and "changed Kp, Ki, Kd" in report["reason"]
    for key in ("Kp", "Ki", "Kd"):
        assert report["changes"][key]["before"] == list(before[key])
        assert list(after[key]) == report["params"][key] == report["changes"][key]["after"]
    model = mujoco.MjModel.from_xml_path(str(MODEL))
    horizon = report["horizon_steps"]
    assert horizon == round(horizon_s / (model.opt.timestep * SUBSTEPS))

    def independent(gains: dict) -> tuple[float, float]:
        """``(L_λ [1/s], mean squared posture error [rad²])`` of ``horizon`` periods from home."""
        law = _pid_law(model, gains)
        states = ref.augmented_rollout(model, model.key_qpos[0], law, np.zeros(3), SUBSTEPS, horizon + 1)
        jacs = ref.augmented_jacobians(model, states[:horizon], law, SUBSTEPS)
        robustness = np.mean([np.linalg.slogdet(j)[1] for j in jacs]) / (model.opt.timestep * SUBSTEPS)
        return robustness, np.mean([np.sum((q - POSTURE) ** 2) for q, _, _, _ in states[1:horizon + 1]])

    applied = {j: {**GAINS[j], **{k: report["params"][key][n] for k, key in zip("pid", ("Kp", "Ki", "Kd"))}}
               for n, j in enumerate(JOINTS)}
    for gains, side in ((GAINS, "before"), (applied, "after")):
        robustness, cost = independent(gains)
        print(f"{side}: L_lambda {report[side]['robustness']:.8g} (independent {robustness:.8g}) 1/s, "
              f"cost {report[side]['cost']:.6g} (independent {cost:.6g}) rad^2")
        assert report[side]["robustness"] == pytest.approx(robustness, rel=1e-6)
        assert report[side]["cost"] == pytest.approx(cost, rel=1e-9)
    assert report["after"]["robustness"] < report["before"]["robustness"]
    assert report["after"]["cost"] < report["before"]["cost"]
