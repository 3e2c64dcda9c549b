"""Simulator + monitor over real DDS on a user's robot model (``model``/``controller`` parameters).

The 6-DoF servo arm of test/models runs under its own position servos (no
controller spec: the keyframe's setpoints are held).  The monitor's window
L_λ is checked against the independent reference of test/independent_fd.py
(``mj_step`` rollout from the keyframe, centred FD in the tangent space),
evaluated at the very states of the window (the simulator's stamps are step
indices), and the simulator's /joint_states against MuJoCo C directly: the
model's joint names and the actuator forces on the joints as efforts.  A
second monitor gets the same arm with doubled link masses as its
``robot_description`` text: its predictions miss the data, so it warns
"model does not explain the data".
"""
from __future__ import annotations

import pathlib
import tempfile

import mujoco
import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, Header, String

import independent_fd as ref
from ros_harness import NodeProcess, Probe, private_domain

pytestmark = pytest.mark.ros

MODEL = pathlib.Path(__file__).with_name("models") / "arm6_servo.xml"
STARTUP_TIMEOUT = 300.0  # s; the machine is shared and loaded
WINDOW, HOP = 200, 50


def _window_start(header: Header) -> tuple[int, int]:
    """``(generation, first stamp [ns])`` from a ``~/window_stamp`` frame_id."""
    fields = dict(item.split("=") for item in header.frame_id.split())
    return int(fields["generation"]), int(fields["first_stamp_ns"])


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def _heavy_arm_params() -> str:
    """A params file giving node ``wrong`` the servo arm with its three big links twice as heavy."""
    text = MODEL.read_text()
    for mass in ("4", "3", "2.5"):
        text = text.replace(f'mass="{mass}"', f'mass="{2 * float(mass):g}"')
    assert text != MODEL.read_text()
    path = tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False)
    yaml.safe_dump({"wrong": {"ros__parameters": {"robot_description": text}}}, path)
    path.close()
    return path.name


def _assert_window_matches(probe, stamps, spectra, model, qpos0, ctrl_fn, substeps, label):
    """The last full window's L_λ equals the reference over the same states (stamps = step indices)."""
    dt = model.opt.timestep * substeps
    probe.wait_for(lambda: len(stamps) >= 8 and len(spectra) >= 8, 120.0, "monitor windows")
    pairs = list(zip(list(stamps), [float(np.sum(m.data)) for m in list(spectra)]))
    full = [(h, r) for h, r in pairs if (_ns(h.stamp) - _window_start(h)[1]) / (dt * 1e9) + 1 >= WINDOW + 0.5]
    assert full, "no full window"
    header, value = full[-1]
    last = round(_ns(header.stamp) / (dt * 1e9))
    states = ref.rollout(model, qpos0, np.zeros(model.nv), np.zeros(model.na), ctrl_fn, substeps, last + 1)
    jacs = ref.jacobians(model, states[last + 1 - WINDOW:], ctrl_fn, substeps)
    _, expected = ref.qr_spectrum(jacs, dt)
    print(f"{label} window ending at step {last}: L_lambda monitor {value:.9g} 1/s, "
          f"independent {expected:.9g} 1/s (rel {abs(value / expected - 1):.1e})")
    assert value == pytest.approx(expected, rel=1e-6)


def test_servo_arm_from_model_parameter():
    model = mujoco.MjModel.from_xml_path(str(MODEL))
    dt = model.opt.timestep
    ctrl = model.key_ctrl[0].copy()
    private_domain()
    probe = Probe()
    stamps = probe.collect(Header, "/monitor/window_stamp")
    # ~/spectrum is published with each ~/window_stamp (a subsampled window has ~/robustness only)
    spectra = probe.collect(Float64MultiArray, "/monitor/spectrum")
    diagnostics = probe.collect(DiagnosticArray, "/diagnostics")
    procs = [NodeProcess("simulator", params=dict(model=str(MODEL), controller="", backend="mujoco")),
             NodeProcess("monitor", params=dict(model=str(MODEL), backend="fd", window=WINDOW, hop=HOP,
                                                transient=0)),
             # hop 10: blocks 0.02 s apart, so the residual is evaluated on one block in five (RESIDUAL_PERIOD_S)
             NodeProcess("monitor", "-r", "__node:=wrong", params_file=_heavy_arm_params(),
                         params=dict(backend="fd", window=WINDOW, hop=HOP // 5, transient=0))]
    try:
        for p in procs:
            print(f"\n{p.name} ready after {p.wait_for_log('ready', STARTUP_TIMEOUT):.1f} s")
        # --- /joint_states: the model's names, efforts = qfrc_actuator of the held setpoints
        msgs = probe.sample(JointState, "/joint_states", 20, 60.0, qos_profile_sensor_data)
        names = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt))
        data = mujoco.MjData(model)
        for msg in msgs:
            assert tuple(msg.name) == names
            data.qpos[:], data.qvel[:], data.ctrl[:] = msg.position, msg.velocity, ctrl
            mujoco.mj_forward(model, data)
            np.testing.assert_allclose(msg.effort, data.qfrc_actuator, rtol=1e-12, atol=1e-9)
        # --- the window L_lambda against the independent reference at the window's states
        _assert_window_matches(probe, stamps, spectra, model, model.key_qpos[0],
                               lambda qpos, qvel, i: ctrl, 1, "servo arm")
        # --- diagnostics under the model's name
        def status(node="/monitor"):  # both monitors report "lyap_monitor: servo_arm6"
            found = [s for m in list(diagnostics) for s in m.status
                     if s.name == "lyap_monitor: servo_arm6" and s.hardware_id == node]
            return found[-1] if found else None
        probe.wait_for(lambda: status() is not None and status().level == DiagnosticStatus.OK, 30.0,
                       "OK diagnostics of servo_arm6")
        # the model explains the data: the simulator steps the same model (MuJoCo C both sides)
        values = {kv.key: kv.value for kv in status().values}
        print(f"model_residual {values['model_residual']}")
        assert float(values["model_residual"]) < 1e-6
        # the heavy arm does not: WARN with the residual
        # (a WARN alone may be "monitor behind" of its small blocks: wait for the residual's)
        probe.wait_for(lambda: status("/wrong") is not None and status("/wrong").level == DiagnosticStatus.WARN
                       and "model does not explain the data" in status("/wrong").message,
                       60.0, "the residual's WARN of the monitor with the heavy arm")
        wrong = status("/wrong")
        values = {kv.key: kv.value for kv in wrong.values}
        print(f"heavy arm: {wrong.message}")
        assert "model does not explain the data" in wrong.message
        # above the threshold (0.5) by a margin: the arm still moves when the WARN comes (3.5 seen; 1e7 at rest)
        assert float(values["model_residual"]) > 4 * 0.5
    finally:
        probe.close()
        assert [p.stop() for p in procs] == [0, 0, 0], [p.log() for p in procs]


def test_urdf_arm_from_robot_description_topic(tmp_path):
    """The monitor reads the URDF from /robot_description (transient local, published before it starts)."""
    from test_robot_models import MODELS, urdf_arm6
    case = urdf_arm6(tmp_path)
    model = case["model"]
    private_domain()
    probe = Probe()
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    description = probe.publisher(String, "/robot_description", qos)
    description.publish(String(data=(MODELS / "urdf_arm6.urdf").read_text()))
    stamps = probe.collect(Header, "/monitor/window_stamp")
    # ~/spectrum is published with each ~/window_stamp (a subsampled window has ~/robustness only)
    spectra = probe.collect(Float64MultiArray, "/monitor/spectrum")
    procs = [NodeProcess("simulator", params=dict(model=str(MODELS / "urdf_arm6.urdf"), controller=case["spec"],
                                                  backend="mujoco")),
             NodeProcess("monitor", params=dict(robot_description_topic="/robot_description",
                                                controller=case["spec"], backend="fd", window=WINDOW, hop=HOP,
                                                transient=0))]
    try:
        for p in procs:
            print(f"\n{p.name} ready after {p.wait_for_log('ready', STARTUP_TIMEOUT):.1f} s")
        assert "mesh geoms dropped" in procs[1].log()
        _assert_window_matches(probe, stamps, spectra, model, case["qpos0"], case["ctrl_fn"], 1, "URDF arm")
    finally:
        probe.close()
        assert [p.stop() for p in procs] == [0, 0], [p.log() for p in procs]


def test_optimizer_tunes_a_user_model_mjx_cannot_run(tmp_path):
    """Simulator + optimizer on the implicit-integrator 7-DoF arm from ``model``/``controller``.

    The optimizer's ``backend: auto`` must resolve to MuJoCo C (MJX cannot run
    the implicit integrator); a call answers with before/after values, never
    a larger L_λ, compiles nothing after the warm-up, and the gains it applies
    are the simulator's parameters afterwards.
    """
    import json

    from std_srvs.srv import Trigger
    from test_robot_models import MODELS, arm7_gripper
    case = arm7_gripper(tmp_path)
    model_params = dict(model=str(MODELS / case["file"]), controller=case["spec"])
    private_domain()
    probe = Probe()
    diagnostics = probe.collect(DiagnosticArray, "/diagnostics")
    procs = [NodeProcess("simulator", params=dict(**model_params, backend="mujoco")),
             NodeProcess("optimizer", params=dict(**model_params, backend="auto", horizon_s=0.02, iterations=3,
                                                  learning_rate=0.2))]
    try:
        for p in procs:
            print(f"\n{p.name} ready after {p.wait_for_log('ready', STARTUP_TIMEOUT):.1f} s")
        assert "backend=mujoco" in procs[1].log()

        def state():
            found = [s for m in list(diagnostics) for s in m.status if s.name == "optimizer"]
            return {kv.key: kv.value for kv in found[-1].values}["state"] if found else None
        probe.wait_for(lambda: state() == "ready", 10.0, "optimizer diagnostics: ready")
        before_gains = probe.get_parameters("simulator", ["Kp", "Kd"])
        np.testing.assert_array_equal(before_gains["Kp"], [400, 400, 300, 300, 100, 100, 50])
        response = probe.call(Trigger, "/optimizer/optimize", Trigger.Request(), timeout=120.0)
        report = json.loads(response.message)
        print(f"optimize: {report}")
        assert report["robot"] == "arm7_gripper" and report["backend"] == "mujoco"
        # (at rest at the posture the cost is ~1e-35 rad², rounding: the guard refuses any iterate that raises
        # it, so "applied" cannot be required here; test_optimize_user_model.py checks the improvement)
        assert report["status"] in ("applied", "no_improvement"), report
        # the start's L_lambda over horizon_s = 10 periods: the independent reference (centred FD of mj_step)
        model = case["model"]
        states = ref.rollout(model, case["qpos0"], np.zeros(model.nv), np.zeros(model.na), case["ctrl_fn"], 2, 10)
        jacs = ref.jacobians(model, states, case["ctrl_fn"], 2)
        expected = np.mean([np.linalg.slogdet(j)[1] for j in jacs]) / (2 * model.opt.timestep)
        print(f"L_lambda before: optimizer {report['before']['robustness']:.10g}, independent {expected:.10g}")
        assert report["before"]["robustness"] == pytest.approx(expected, rel=1e-6)
        assert report["after"]["robustness"] <= report["before"]["robustness"]
        assert report["after"]["loss"] <= report["before"]["loss"]
        assert report["compiled_during_call"] == {"traces": 0, "xla_compiles": 0, "cache_hits": 0}, report
        gains = probe.get_parameters("simulator", ["Kp", "Kd"])
        expected = report["params"] if report["status"] == "applied" else before_gains
        for k in ("Kp", "Kd"):
            np.testing.assert_array_equal(np.asarray(gains[k]), np.asarray(expected[k]))
        assert response.success == (report["status"] == "applied")
    finally:
        probe.close()
        assert [p.stop() for p in procs] == [0, 0], [p.log() for p in procs]
