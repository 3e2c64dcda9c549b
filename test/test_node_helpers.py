"""Fast tests without DDS: message fields, ROS parameter descriptors, estimator step, diagnostics."""
from __future__ import annotations

import math
import pathlib
import re

import mujoco
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.parameter import Parameter

import lyap_monitor  # noqa: F401  (float64, XLA flag)
from lyap_monitor import lyapunov, message_fields, systems
from lyap_monitor.nodes import params
from lyap_monitor.nodes.monitor import diagnostic_level, spectrum_message

# A free-floating torso with two hinges, so the layout has a free joint first.
FLOATING_XML = """
<mujoco>
  <worldbody>
    <body name="torso" pos="0 0 1">
      <freejoint name="root"/>
      <geom type="box" size=".2 .1 .05" mass="2"/>
      <body name="leg_a" pos=".2 0 0">
        <joint name="hip_a" type="hinge" axis="0 1 0"/>
        <geom type="capsule" fromto="0 0 0 0 0 -.3" size=".02" mass=".3"/>
      </body>
      <body name="leg_b" pos="-.2 0 0">
        <joint name="hip_b" type="hinge" axis="0 1 0"/>
        <geom type="capsule" fromto="0 0 0 0 0 -.3" size=".02" mass=".3"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="hip_b" gear="2"/>
    <motor joint="hip_a" gear="1"/>
  </actuator>
</mujoco>
"""


@pytest.fixture(scope="module")
def floating():
    model = mujoco.MjModel.from_xml_string(FLOATING_XML)
    layout = message_fields.layout_from_model(model, ("hip_a", "hip_b"), base_body="torso",
                                           state_dim=model.nq + model.nv + 1)
    return model, layout


def random_state(rng, layout):
    x = rng.normal(size=layout.state_dim)
    q = rng.normal(size=4)
    x[layout.base_qpos + 3:layout.base_qpos + 7] = q / np.linalg.norm(q)
    return x


def test_layout_of_floating_model(floating):
    model, layout = floating
    assert (layout.nq, layout.nv) == (9, 8)
    assert layout.base_qpos == 0 and layout.base_qvel == 0
    assert layout.qpos_index.tolist() == [7, 8] and layout.qvel_index.tolist() == [6, 7]
    assert layout.has_clock and layout.floating_base
    # effort = gear * ctrl of the actuator on that joint (actuators listed b, a)
    np.testing.assert_array_equal(message_fields.joint_efforts([3.0, 5.0], layout), [5.0, 6.0])


def test_joint_state_round_trip_with_reordered_names(floating):
    _, layout = floating
    rng = np.random.default_rng(1)
    x = random_state(rng, layout)
    pos, vel = message_fields.joint_fields(x, layout)
    decoder = message_fields.JointStateDecoder(layout)
    out = np.zeros_like(x)
    assert decoder.decode(["hip_b", "hip_a"], pos[::-1].tolist(), vel[::-1].tolist(), out) is None
    np.testing.assert_array_equal(out[layout.qpos_index], x[layout.qpos_index])
    np.testing.assert_array_equal(out[layout.nq + layout.qvel_index], x[layout.nq + layout.qvel_index])


@pytest.mark.parametrize("names, pos, vel, reason", [
    (["hip_a", "hip_c"], [0.0, 0.0], [0.0, 0.0], "names"),
    (["hip_a"], [0.0], [0.0], "names"),
    (["hip_a", "hip_a"], [0.0, 0.0], [0.0, 0.0], "names"),
    (["hip_a", "hip_b"], [0.0], [0.0, 0.0], "length"),
    (["hip_a", "hip_b"], [0.0, 0.0], [], "no_velocity"),
    (["hip_a", "hip_b"], [0.0, math.nan], [0.0, 0.0], "non_finite"),
    (["hip_a", "hip_b"], [0.0, 0.0], [math.inf, 0.0], "non_finite"),
])
def test_invalid_joint_states_are_rejected_with_reason(floating, names, pos, vel, reason):
    _, layout = floating
    out = np.zeros(layout.state_dim)
    assert message_fields.JointStateDecoder(layout).decode(names, pos, vel, out) == reason


def test_odometry_round_trip_and_twist_frame(floating):
    model, layout = floating
    rng = np.random.default_rng(2)
    for _ in range(20):
        x = random_state(rng, layout)
        p, q_xyzw, lin, ang = message_fields.odometry_fields(x, layout)
        out = np.zeros_like(x)
        assert message_fields.write_base(np.concatenate([p, q_xyzw, lin, ang]), layout, out) is None
        np.testing.assert_allclose(out[0:7], x[0:7], rtol=0, atol=1e-14)
        np.testing.assert_allclose(out[9:15], x[9:15], rtol=0, atol=1e-13)
    # The convention against MuJoCo itself: integrating qvel for h moves the base by
    # h * (world linear velocity), and rotates it by h * (body angular velocity).
    x = random_state(rng, layout)
    qpos, qvel, h = x[:9].copy(), x[9:17], 1e-7
    mujoco.mj_integratePos(model, qpos, qvel, h)
    _, _, lin_base, ang_base = message_fields.odometry_fields(x, layout)
    rot = message_fields.quat_to_matrix(x[3:7])
    np.testing.assert_allclose((qpos[0:3] - x[0:3]) / h, rot @ lin_base, rtol=1e-7, atol=1e-7)
    omega = np.zeros(3)
    mujoco.mju_quat2Vel(omega, _rel(x[3:7], qpos[3:7]), h)
    np.testing.assert_allclose(omega, ang_base, rtol=1e-6, atol=1e-6)


def _rel(q_from, q_to):
    """Body-frame relative rotation q_from⁻¹ ⊗ q_to (MuJoCo order)."""
    inv = np.zeros(4)
    mujoco.mju_negQuat(inv, q_from)
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, inv, q_to)
    return out


def test_write_base_rejects_bad_quaternion_and_nan(floating):
    _, layout = floating
    out = np.zeros(layout.state_dim)
    assert message_fields.write_base([0, 0, 0, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0], layout, out) == "quaternion"
    assert message_fields.write_base([0, 0, math.nan, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0], layout, out) == "non_finite"


def test_stamp_conversion_round_trip():
    for t in (0.0, 0.001, 1.2345678919, 12345.000000001):
        sec, ns = message_fields.seconds_to_stamp(t)
        assert 0 <= ns < 1_000_000_000
        total = message_fields.stamp_to_ns(sec, ns)
        assert message_fields.ns_to_stamp(total) == (sec, ns)
        assert abs(message_fields.ns_to_seconds(total) - t) <= 0.5e-9 + 1e-12 * t


def test_manipulator_layout():
    system = systems.get("manipulator")
    layout = message_fields.layout_for(system)
    assert layout.joint_names == system.robot.joint_names
    assert not layout.floating_base and not layout.has_clock
    x = np.array([0.1, 0.2, 0.3, 0.4])
    pos, vel = message_fields.joint_fields(x, layout)
    np.testing.assert_array_equal(np.concatenate([pos, vel]), x)


# --- parameters ------------------------------------------------------------

def test_descriptors_carry_ranges_and_types():
    spec_vec = systems.ParamSpec((2,), 0.0, 10.0, "N·m/rad", "stiffness", "gain")
    spec_sc = systems.ParamSpec((), 0.5, 2.0, "Hz", "frequency", "gain")
    d_vec, d_sc = params.robot_descriptor("Kp", spec_vec), params.robot_descriptor("F0", spec_sc)
    assert d_vec.type == Parameter.Type.DOUBLE_ARRAY.value and not d_vec.floating_point_range
    assert "[0.0, 10.0]" in d_vec.description and "N·m/rad" in d_vec.description
    assert d_sc.type == Parameter.Type.DOUBLE.value
    assert (d_sc.floating_point_range[0].from_value, d_sc.floating_point_range[0].to_value) == (0.5, 2.0)


@pytest.mark.parametrize("param, fragment", [
    (Parameter("Kp", value=[math.nan, 1.0]), "non-finite"),
    (Parameter("Kd", value=[-1.0, 5.0]), "outside"),
    (Parameter("Kp", value="high"), "expected double"),
    (Parameter("Kp", value=[1.0, 2.0, 3.0]), "expected 2 values"),
])
def test_robot_updates_reject_with_reason(param, fragment):
    system = systems.get("manipulator")
    current = {k: np.asarray(v) for k, v in system.params.items()}
    with pytest.raises(systems.ParameterError, match=fragment):
        params.robot_updates(system, [Parameter("Kc", value=[2.0, 2.0]), param], current)


def test_robot_updates_merge_into_current_values():
    system = systems.get("manipulator")
    current = {**{k: np.asarray(v) for k, v in system.params.items()}, "Kd": np.array([7.0, 8.0])}
    new = params.robot_updates(system, [Parameter("Kp", value=[30.0, 31.0]),
                                        Parameter("rate_hz", value=5.0)], current)
    np.testing.assert_array_equal(new["Kp"], [30.0, 31.0])
    np.testing.assert_array_equal(new["Kd"], [7.0, 8.0])  # untouched entries keep current values
    assert "rate_hz" not in new


# --- estimator and messages --------------------------------------------------

def test_svd_window_matches_batch_estimator():
    rng = np.random.default_rng(3)
    jacs = np.eye(3) + 0.2 * rng.normal(size=(50, 3, 3))
    dt, w = 0.01, 20
    state = lyapunov.stream_init(3, w)
    for chunk in np.split(jacs, 5):
        state, est = lyapunov.stream_update(state, chunk, dt, method="svd")
    last = lyapunov.spectrum_from_jacobians(jacs[-w:], dt, method="svd")
    full = lyapunov.spectrum_from_jacobians(jacs, dt, method="svd")
    np.testing.assert_allclose(est.exponents, last.exponents, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(est.cumulative, full.exponents, rtol=1e-12, atol=1e-12)
    # Σ log σ = log|det|: the sum is exact
    np.testing.assert_allclose(est.cumulative_sum, lyapunov.log_det_sum(jacs, dt)[0], rtol=1e-10)


def test_qr_window_of_linear_map_gives_log_moduli():
    a = np.array([[0.9, 0.2], [0.0, 0.5]])
    state = lyapunov.stream_init(2, 100)
    for _ in range(3):
        state, est = lyapunov.stream_update(state, np.repeat(a[None], 100, axis=0), 0.1, method="qr")
    np.testing.assert_allclose(est.exponents, np.log([0.9, 0.5]) / 0.1, rtol=1e-9)


def test_spectrum_message_layout():
    msg = spectrum_message(np.array([-1.0, -2.0, -3.0, -4.0]))
    assert len(msg.layout.dim) == 1
    dim = msg.layout.dim[0]
    assert (dim.label, dim.size, dim.stride) == ("exponent_per_second", 4, 4)
    assert list(msg.data) == [-1.0, -2.0, -3.0, -4.0]


def test_diagnostic_levels_follow_thresholds():
    th = {"warn_robustness": -1.0, "error_robustness": 0.0, "warn_lambda1": 0.0, "error_lambda1": 1.0}
    assert diagnostic_level(-5.0, -0.5, th)[0] == DiagnosticStatus.OK
    assert diagnostic_level(-0.5, -0.5, th)[0] == DiagnosticStatus.WARN
    assert diagnostic_level(0.5, -0.5, th)[0] == DiagnosticStatus.ERROR
    assert diagnostic_level(-5.0, 0.5, th)[0] == DiagnosticStatus.WARN
    assert diagnostic_level(-5.0, 1.5, th)[0] == DiagnosticStatus.ERROR
    assert diagnostic_level(math.nan, -0.5, th) == (DiagnosticStatus.ERROR, "estimate not finite")


def test_simulator_step_takes_new_params_without_recompiling():
    """θ is a traced input of the simulator's jitted step: new values, one compilation."""
    from lyap_monitor.nodes.simulator import make_mjx_stepper
    import jax.numpy as jnp
    system = systems.get("manipulator")
    stepper = make_mjx_stepper(system)
    x = np.array([0.3, -0.2, 0.5, 0.1])
    theta = {k: jnp.asarray(v) for k, v in system.params.items()}
    x1, ctrl1 = stepper(x, theta)
    x2, ctrl2 = stepper(x, {**theta, "Kd": jnp.array([50.0, 50.0])})
    assert stepper._cache_size() == 1
    # u = −Kp(q − q_ref) − Kd q̇ − Jᵀ Kc e: only the damping term changes, by −ΔKd ⊙ q̇
    np.testing.assert_allclose(np.asarray(ctrl2) - np.asarray(ctrl1), -(50.0 - 5.0) * x[2:], rtol=1e-12)
    assert not np.allclose(np.asarray(x1), np.asarray(x2))


def test_simulator_auto_backend_steps_what_the_monitors_auto_differentiates(monkeypatch):
    """``auto``: MuJoCo C on a CPU; on an accelerator MJX, unless the model needs a feature MJX lacks."""
    import jax
    from lyap_monitor.mujoco_loss import resolve_backend  # the simulator's choice, as the optimiser's
    from lyap_monitor.nodes.simulator import BACKENDS, SimulatorSettings
    from lyap_monitor.systems import closed_loop
    from lyap_monitor.systems.mjx_robot import MjxUnsupportedError
    arm = systems.get("manipulator")
    implicit = closed_loop.load(pathlib.Path(__file__).parent / "models" / "arm7_gripper.xml")
    assert SimulatorSettings().backend == "auto" and BACKENDS == ("auto", "mjx", "mujoco")
    assert [resolve_backend(s, "auto") for s in (arm, implicit)] == ["mujoco", "mujoco"]
    assert resolve_backend(arm, "mjx") == "mjx" and resolve_backend(arm, "mujoco") == "mujoco"
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert [resolve_backend(s, "auto") for s in (arm, implicit)] == ["mjx", "mujoco"]
    with pytest.raises(systems.ParameterError, match="backend must be one of auto, mjx, mujoco; got 'jax'"):
        resolve_backend(arm, "jax")
    with pytest.raises(MjxUnsupportedError, match="the mjx backend cannot run model"):
        resolve_backend(implicit, "mjx")  # one line at the simulator's start, not MJX's traceback


def test_simulator_c_stepper_reports_divergence_instead_of_mujocos_reset():
    """A state MuJoCo C would reset to qpos0 (bad qvel) steps to NaN, which stops the simulator with ERROR."""
    import jax.numpy as jnp
    from lyap_monitor.nodes.simulator import _MujocoStepper
    arm = systems.get("manipulator")
    stepper = _MujocoStepper(arm)
    theta = {k: jnp.asarray(v) for k, v in arm.params.items()}
    x_bad, _ = stepper(np.array([0.3, -0.2, 1e11, 0.0]), theta)
    assert np.isnan(x_bad).all()
    x_ok, _ = stepper(np.array([0.3, -0.2, 0.5, 0.1]), theta)  # the counters are cleared per step
    assert np.isfinite(x_ok).all()


@pytest.mark.parametrize("robot", systems.robot_names())
def test_config_files_parse_as_ros_params_files(robot):
    """config/<robot>.yaml is accepted by rcl's --params-file parser for all three nodes."""
    import pathlib

    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    from ros_harness import private_domain
    path = pathlib.Path(__file__).resolve().parents[1] / "config" / f"{robot}.yaml"
    context = Context()
    rclpy.init(args=["--ros-args", "--params-file", str(path)], context=context, domain_id=private_domain())
    try:
        values = {}
        for name in ("simulator", "monitor", "optimizer"):
            node = Node(name, context=context, automatically_declare_parameters_from_overrides=True,
                        start_parameter_services=False, enable_rosout=False)
            values[name] = {k: p.value for k, p in node.get_parameters_by_prefix("").items()}
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    assert values["simulator"]["robot"] == robot and values["monitor"]["robot"] == robot
    assert values["optimizer"]["simulator_node"] == "simulator"
    # every entry is a setting of its node, and the node's tables accept the values
    from lyap_monitor import settings
    from lyap_monitor.monitor_settings import MonitorSettings
    from lyap_monitor.nodes.monitor import NodeSettings
    from lyap_monitor.nodes.optimizer import OptimizerSettings
    from lyap_monitor.nodes.simulator import SimulatorSettings
    system = systems.get(robot)
    tables = {"simulator": (SimulatorSettings,), "monitor": (MonitorSettings, NodeSettings),
              "optimizer": (OptimizerSettings,)}
    for node, classes in tables.items():
        given = {k: v for k, v in values[node].items() if k not in ("use_sim_time", "start_type_description_service")}
        for cls in classes:
            cls(**{k: v for k, v in given.items() if k in settings.specs(cls)})
        known = set().union(*(settings.specs(c) for c in classes)) | set(system.param_specs)
        assert set(given) <= known, (node, set(given) - known)


# --- settings tables, status board, the optimizer's choice ------------------------------------

def test_settings_tables_validate_type_range_choices_and_cross_checks():
    from lyap_monitor.monitor_settings import MonitorSettings
    assert MonitorSettings().window == 1000
    assert MonitorSettings(max_gap_periods=2).max_gap_periods == 2.0  # int accepted for a float, as float
    assert isinstance(MonitorSettings(max_gap_periods=2).max_gap_periods, float)
    for values, fragment in [(dict(window=1), "outside [2, 10000000]"), (dict(hop=2.5), "must be an integer"),
                             (dict(backend="jax"), "'jax' is not one of ['auto', 'mjx', 'fd']"),
                             (dict(max_gap_periods=math.nan), "finite"),
                             (dict(window=100, hop=200), "hop 200 must not exceed window 100"),
                             (dict(method=True), "must be a str")]:
        with pytest.raises(systems.ParameterError, match=re.escape(fragment)):
            MonitorSettings(**values)


def test_fd_threads_is_the_deprecated_name_of_max_threads():
    """Old configs' ``fd_threads`` still set the thread bound; two different values are refused."""
    from lyap_monitor.monitor_settings import MonitorSettings
    assert MonitorSettings().max_threads == 1 and MonitorSettings(fd_threads=3).max_threads == 3
    assert MonitorSettings(max_threads=3, fd_threads=3).max_threads == 3
    assert MonitorSettings(max_threads=4).max_threads == 4
    with pytest.raises(systems.ParameterError, match="fd_threads 3 .* disagrees with max_threads 2"):
        MonitorSettings(max_threads=2, fd_threads=3)


def test_node_tables_declare_every_setting_with_a_typed_value():
    """Each field has a default of a ROS-declarable type and a descriptor with its limits."""
    from lyap_monitor import settings
    from lyap_monitor.monitor_settings import MonitorSettings
    from lyap_monitor.nodes.monitor import NodeSettings
    from lyap_monitor.nodes.optimizer import OptimizerSettings
    from lyap_monitor.nodes.simulator import SimulatorSettings
    for cls in (MonitorSettings, NodeSettings, SimulatorSettings, OptimizerSettings):
        cls()  # the defaults are valid
        for name, (default, spec) in settings.specs(cls).items():
            assert type(default) in (int, float, bool, str, tuple), (cls, name)
            descriptor = params.settings_descriptor(spec, default)
            assert descriptor.description and descriptor.read_only == spec.read_only
            if spec.lower is not None and isinstance(default, int) and not isinstance(default, bool):
                assert descriptor.integer_range[0].from_value == spec.lower
    d = params.settings_descriptor(*reversed(settings.specs(MonitorSettings)["max_gap_periods"]))
    assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == (1.01, 1e6)
    assert "one of auto, mjx, fd" in settings.specs(MonitorSettings)["backend"][1].text()


def test_updated_settings_is_all_or_nothing():
    from lyap_monitor.nodes.monitor import NodeSettings
    current = NodeSettings()
    new = params.updated_settings(current, [Parameter("warn_robustness", value=-3.0),
                                            Parameter("Kp", value=[1.0, 1.0])])
    assert new.warn_robustness == -3.0 and current.warn_robustness == -1.0
    with pytest.raises(systems.ParameterError, match="finite"):
        params.updated_settings(current, [Parameter("error_lambda1", value=math.inf)])


def test_one_text_form_for_parameter_values():
    import array
    assert params.show(array.array("d", [20.0, 20.5])) == "[20.0, 20.5]"
    assert params.show([20.0, 20.5]) == params.show(np.array([20.0, 20.5])) == "[20.0, 20.5]"
    assert (params.show(1.5), params.show(3), params.show(True), params.show("mjx")) == ("1.5", "3", "true", "'mjx'")


def test_status_board_keeps_each_condition():
    from lyap_monitor.nodes import status
    board = status.StatusBoard("lyap_monitor: arm", "/monitor")
    board.set("estimate", status.STALE, "window filling: 100/1000 steps")
    assert board.status({}).level == status.STALE
    board.set("robot", status.ERROR, "simulator runs 'spider'")
    board.set("estimate", status.OK, "robust")  # the worker's new estimate cannot hide the ERROR
    s = board.status({"windows_computed": "3"})
    assert (s.level, s.message, s.hardware_id) == (status.ERROR, "simulator runs 'spider'", "/monitor")
    values = {kv.key: kv.value for kv in s.values}
    assert values == {"windows_computed": "3", "condition/estimate": "OK: robust",
                      "condition/robot": "ERROR: simulator runs 'spider'"}
    board.clear("robot")
    assert board.status({}).level == status.OK and board.status({}).message == "robust"
    board.set("estimate", status.WARN, "a")
    board.set("joint_names", status.WARN, "b")
    assert board.status({}).message == "a; b"


def entry(iteration, loss, robustness, accepted=True, cost=None):
    return {"iteration": iteration, "loss": loss, "cost": loss if cost is None else cost, "robustness": robustness,
            "accepted": accepted}


def test_constrained_best_never_trades_robustness_unless_allowed():
    from lyap_monitor.nodes.optimizer import constrained_best
    history = [entry(0, 1.0, -20.0), entry(1, 0.5, -18.0), entry(2, 0.8, -21.0), entry(3, 0.7, -22.0),
               entry(4, 0.1, -30.0, accepted=False)]
    assert constrained_best(history, False)["iteration"] == 3  # lowest loss with L_lambda <= -20
    assert constrained_best(history, True)["iteration"] == 1  # lowest loss overall (accepted)
    assert constrained_best(history[:2], False) is None  # only a less robust iterate: no improvement
    assert constrained_best([entry(0, 1.0, -20.0), entry(1, 1.0, -25.0)], False) is None  # loss not lower


def test_constrained_best_never_trades_the_task_cost_unless_allowed():
    from lyap_monitor.nodes.optimizer import constrained_best
    # iteration 1: lower loss and more robust, but a worse task (a heavy weight lets L_lambda buy cost)
    history = [entry(0, 0.5, -25.0, cost=0.8), entry(1, -1.0, -111.0, cost=1.7), entry(2, -0.6, -40.0, cost=0.35)]
    assert constrained_best(history, False)["iteration"] == 2
    assert constrained_best(history, True)["iteration"] == 1
    assert constrained_best(history[:2], False) is None


def test_the_answer_names_what_changed_and_by_how_much():
    from lyap_monitor.nodes.optimizer import changes, deltas
    assert changes({"Kp": [20.0, 20.0], "Kd": [5.0, 5.0]}, {"Kp": [20.0, 20.0], "Kd": [9.5, 6.0]}) == {
        "Kd": {"before": [5.0, 5.0], "after": [9.5, 6.0]}}
    before = {"loss": 0.8, "cost": 0.8, "robustness": -25.0, "robustness_per_step": -0.025}
    after = {"loss": 0.2, "cost": 0.6, "robustness": -40.0, "robustness_per_step": -0.04}
    d = deltas(before, after)
    assert d["robustness"] == -15.0 and d["cost"] == pytest.approx(-0.2) and d["cost_relative"] == pytest.approx(-0.25)
    assert d["robustness_per_step"] == pytest.approx(-0.015) and d["loss"] == pytest.approx(-0.6)


# --- package files ----------------------------------------------------------------------------

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_package_xml_declares_what_the_package_uses():
    import xml.etree.ElementTree as ET
    root = ET.parse(ROOT / "package.xml").getroot()
    exec_deps = {e.text for e in root.iter("exec_depend")}
    test_deps = {e.text for e in root.iter("test_depend")}
    assert {"launch", "launch_ros", "ament_index_python", "python3-matplotlib", "rclpy"} <= exec_deps
    assert {"python3-pytest", "python3-hypothesis"} <= test_deps


def test_launch_arguments_robot_optimizer_namespace_and_the_users_model():
    """The launch file declares `launch_plan.ARGUMENTS` (test_launch_plan.py checks that it does)."""
    from lyap_monitor import launch_plan
    args = launch_plan.ARGUMENTS
    assert set(args) == {"robot", "model", "controller", "robot_description_topic", "optimizer", "namespace"}
    assert launch_plan.ROBOTS == systems.robot_names()
    assert launch_plan.plan("/s")[0].parameters == ["/s/config/manipulator.yaml"]  # robot's default
    assert args["optimizer"].default == "false" and args["optimizer"].choices == ("true", "false")
    assert args["namespace"].default == "" and args["model"].default == ""


def test_every_robot_has_a_params_file_for_any_namespace():
    for robot in systems.robot_names():
        text = (ROOT / "config" / f"{robot}.yaml").read_text()
        for node in ("simulator", "monitor", "optimizer"):
            assert f"\n/**/{node}:\n" in text, (robot, node)


def test_domain_claims_are_exclusive_across_processes():
    """`domain.claim` skips a domain another process holds (the same seed's first choice here)."""
    import subprocess
    import sys

    from lyap_monitor.nodes import domain
    held = domain.claim(seed=1)
    code = f"from lyap_monitor.nodes import domain; print(domain.hold({held}), domain.claim(seed=1))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    other_holds, other_claim = proc.stdout.split()
    assert other_holds == "False" and int(other_claim) != held and int(other_claim) in domain.DOMAINS
    assert domain.claim(seed=1) != held  # a second claim of this process is a new domain too


def test_demo_domain_is_the_flag_else_the_exported_id_else_a_claimed_private_one(monkeypatch):
    import os

    from lyap_monitor.nodes import domain
    monkeypatch.setenv("ROS_DOMAIN_ID", "42")
    monkeypatch.delenv("ROS_AUTOMATIC_DISCOVERY_RANGE", raising=False)
    assert domain.choose(None) == (42, "ROS_DOMAIN_ID")
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET")  # the user's own choice is kept
    assert domain.choose(7) == (7, "--domain")
    assert (os.environ["ROS_DOMAIN_ID"], os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"]) == ("7", "SUBNET")
    monkeypatch.delenv("ROS_DOMAIN_ID")
    drawn, origin = domain.choose(None)
    assert origin == "private" and drawn in domain._held and os.environ["ROS_DOMAIN_ID"] == str(drawn)
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    monkeypatch.setenv("ROS_DOMAIN_ID", "seven")
    with pytest.raises(ValueError, match="exported ROS_DOMAIN_ID='seven' is not an integer"):
        domain.choose(None)
