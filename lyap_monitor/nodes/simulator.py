"""The ``simulator`` node: steps a robot's transition map Φ and publishes its state.

Every published ``/joint_states`` message is one step of Φ (``dt`` s of
simulation time), so a monitor sees consecutive states.  Stamps are
simulation time (s since the last reset; for a robot with a gait clock the
clock entry ``t`` itself), also published on ``/clock``.

Parameters
----------
robot (read-only)         one of `lyap_monitor.systems.robot_names()`; default manipulator
backend (read-only)       ``mjx`` (the jitted ``System.step`` the monitor differentiates)
                          or ``mujoco`` (``RobotInfo.step_c``, MuJoCo C, same dynamics)
rate_hz                   steps per wall-clock second when ``realtime`` (default 1/dt)
realtime                  true: pace to ``rate_hz``; false: step as fast as possible
initial_state (read-only) state vector x0 (state_dim,); empty = the system's default
perturb_scale             standard deviation of a ``~/perturb`` push, added to every
                          velocity entry (rad/s for hinges, m/s and rad/s for a free base)
<θ entries>               the robot's gains and hardware parameters, named as in
                          ``System.params`` (see `lyap_monitor.nodes.params`)

Parameter updates are validated all-or-nothing with
`lyap_monitor.systems.validate_params`; an accepted update takes effect at the
next step.  θ is a traced input of the compiled step, so nothing recompiles.
``~/set_parameters_atomically`` applies a whole batch or nothing; plain
``~/set_parameters`` applies each parameter of the request on its own (rclpy
semantics), so a batch mixing valid and invalid entries is partly applied
there.  Every rejected update (unknown name, wrong type, out of range,
non-finite, read-only) is logged as a warning with its reason and counted on
``/diagnostics`` (``rejected_parameter_updates``, ``last_rejection``).

Topics: ``/joint_states`` (sensor_msgs/JointState, RELIABLE depth 10; effort =
joint torque commanded for the step that follows, N·m), ``/odom``
(nav_msgs/Odometry, floating bases only, same stamp; frames in
`lyap_monitor.message_fields`), ``/clock``, ``/diagnostics`` (1 Hz, status
``simulator: <robot>``: ERROR once the state went non-finite; stepping stops
until ``~/reset``).

Services: ``~/reset`` (Trigger: back to ``initial_state``, time 0, clears an
error), ``~/perturb`` (Trigger: velocities += N(0, perturb_scale²) per entry).
"""
from __future__ import annotations

import sys
import threading
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import ParameterNotDeclaredException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from lyap_monitor import message_fields, systems
from lyap_monitor.nodes import params, shutdown

DEFAULT_ROBOT = "manipulator"
BACKENDS = ("mjx", "mujoco")


def make_mjx_stepper(system: systems.System):
    """Jitted ``(x, θ) -> (x_next, ctrl)``: one step of Φ and the control it applied."""
    controller = system.robot.controller
    return jax.jit(lambda x, p: (system.step(x, p), controller(x, p)))


class _MujocoStepper:
    """``(x, θ) -> (x_next, ctrl)`` with MuJoCo C (`RobotInfo.step_c`).

    The C model is rebuilt with ``mj_model_for`` only when a hardware
    parameter changes.
    """

    def __init__(self, system: systems.System):
        self._robot = system.robot
        self._hw = None
        self._model = None
        self._data = None

    def __call__(self, x, theta):
        hw = tuple(np.asarray(theta[k]).tobytes() for k in self._robot.hardware_keys)
        if hw != self._hw:
            self._model = self._robot.mj_model_for(theta)
            self._data = mujoco.MjData(self._model)
            self._hw = hw
        x_next = self._robot.step_c(self._model, self._data, x, theta)
        return x_next, self._data.ctrl.copy()


class Simulator(Node):
    """Steps Φ in a worker thread; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("simulator", **kwargs)
        robot = self.declare_parameter(
            "robot", DEFAULT_ROBOT,
            params.setting(f"robot to simulate, one of {systems.robot_names()}", read_only=True)).value
        if robot not in systems.robot_names():
            raise systems.ParameterError(f"robot {robot!r} is not one of {systems.robot_names()}")
        self.system = systems.get(robot)
        self.layout = message_fields.layout_for(self.system)
        dt = self.system.dt
        backend = self.declare_parameter(
            "backend", "mjx", params.setting(f"stepping backend, one of {BACKENDS}", read_only=True)).value
        if backend not in BACKENDS:
            raise systems.ParameterError(f"backend {backend!r} is not one of {BACKENDS}")
        self._rate = self.declare_parameter(
            "rate_hz", 1.0 / dt,
            params.setting("steps per wall-clock second when realtime (default 1/dt = real time)",
                           lower=1e-3, upper=1e6)).value
        self._realtime = self.declare_parameter(
            "realtime", True, params.setting("pace to rate_hz (true) or step as fast as possible")).value
        x0 = self.declare_parameter(
            "initial_state", Parameter.Type.DOUBLE_ARRAY,
            params.setting(f"initial state x0 ({self.system.state_dim} values); unset = default",
                           read_only=True)).value
        self._x_init = self._initial_state(x0)
        self._perturb_scale = self.declare_parameter(
            "perturb_scale", 0.1,
            params.setting("std. dev. of a ~/perturb push on every velocity entry [rad/s, m/s]",
                           lower=0.0, upper=1e3)).value
        self.theta = params.declare_robot_params(self, self.system)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._step = make_mjx_stepper(self.system) if backend == "mjx" else _MujocoStepper(self.system)
        self._backend = backend
        self._lock = threading.Lock()
        self._pending_theta = None
        self._pending_reset = False
        self._pending_push = None
        self._rng = np.random.default_rng(0)
        self._stop = threading.Event()
        self._steps = 0
        self._error = ""
        self._rejected = 0
        self._last_rejection = ""

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._pub_js = self.create_publisher(JointState, "/joint_states", reliable)
        self._pub_odom = (self.create_publisher(Odometry, "/odom", reliable)
                          if self.layout.floating_base else None)
        self._pub_clock = self.create_publisher(Clock, "/clock", 10)
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.create_service(Trigger, "~/perturb", self._on_perturb)
        self.create_timer(1.0, self._publish_diagnostics)

        start = time.perf_counter()
        self._step(self._x_init, self._theta_for_backend(self.theta))  # compile once, before "ready"
        self.get_logger().info(
            f"ready: robot={robot} backend={backend} dt={dt:g} s d={self.system.tangent_dim} "
            f"(compile {time.perf_counter() - start:.1f} s)")
        self._thread = threading.Thread(target=self._run, name="stepper", daemon=True)
        self._thread.start()

    # --- parameters -------------------------------------------------------
    def _initial_state(self, values) -> np.ndarray:
        if values is None:
            return np.asarray(self.system.x0, dtype=np.float64).copy()
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (self.system.state_dim,) or not np.isfinite(values).all():
            raise systems.ParameterError(
                f"initial_state must be {self.system.state_dim} finite values; got {values.tolist()}")
        return values

    def _theta_for_backend(self, theta):
        if self._backend == "mjx":
            return {k: jnp.asarray(v) for k, v in theta.items()}
        return theta

    def set_parameters_atomically(self, parameter_list) -> SetParametersResult:
        """rclpy's batch update, with every rejection logged and counted.

        Both parameter services go through here (``set_parameters`` once per
        parameter), as do rclpy's own checks (undeclared name, type, range,
        read-only) and `_on_set_parameters`.
        """
        names = [p.name for p in parameter_list]
        try:
            result = super().set_parameters_atomically(parameter_list)
        except ParameterNotDeclaredException as exc:
            self._note_rejection(names, f"not declared: {exc}")
            raise
        if not result.successful:
            self._note_rejection(names, result.reason)
        return result

    def _note_rejection(self, names, reason: str) -> None:
        self._rejected += 1
        self._last_rejection = f"{names}: {reason}"
        self.get_logger().warning(f"rejected parameter update {self._last_rejection}; nothing changed")

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        try:
            new_theta = params.robot_updates(self.system, parameters, self.theta)
        except systems.ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        settings = {p.name: p.value for p in parameters}
        if any(p.name in self.system.param_specs for p in parameters):
            self.theta = new_theta
            with self._lock:
                self._pending_theta = self._theta_for_backend(new_theta)
        if "rate_hz" in settings:
            self._rate = float(settings["rate_hz"])
        if "realtime" in settings:
            self._realtime = bool(settings["realtime"])
        if "perturb_scale" in settings:
            self._perturb_scale = float(settings["perturb_scale"])
        return SetParametersResult(successful=True)

    # --- services ---------------------------------------------------------
    def _on_reset(self, request, response):
        with self._lock:
            self._pending_reset = True
        response.success = True
        response.message = "state reset to initial_state, time 0"
        return response

    def _on_perturb(self, request, response):
        push = self._rng.normal(0.0, self._perturb_scale, self.layout.nv)
        with self._lock:
            self._pending_push = push if self._pending_push is None else self._pending_push + push
        response.success = not self._error
        response.message = (f"velocity push, std {self._perturb_scale:g}: {np.round(push, 6).tolist()}"
                            if not self._error else f"not stepping: {self._error}")
        return response

    # --- stepping ---------------------------------------------------------
    def _sim_time(self, x) -> float:
        t = message_fields.clock_of(x, self.layout)
        return t if t is not None else self._steps * self.system.dt

    def _run(self) -> None:
        theta = self._theta_for_backend(self.theta)
        x = self._x_init.copy()
        deadline = time.perf_counter()
        nq = self.layout.nq
        while not self._stop.is_set():
            with self._lock:
                if self._pending_theta is not None:
                    theta, self._pending_theta = self._pending_theta, None
                if self._pending_reset:
                    x, self._steps, self._error = self._x_init.copy(), 0, ""
                    self._pending_reset = False
                    deadline = time.perf_counter()
                if self._pending_push is not None and not self._error:
                    x = x.copy()
                    x[nq:nq + self.layout.nv] += self._pending_push
                self._pending_push = None
            if self._error:
                self._stop.wait(0.05)
                continue
            x_next, ctrl = self._step(x, theta)
            x_next = np.asarray(x_next)
            self._publish_state(x, np.asarray(ctrl), self._sim_time(x))
            if not np.isfinite(x_next).all():
                self._error = f"state became non-finite after t={self._sim_time(x):.6f} s"
                self.get_logger().error(self._error + "; stopped until ~/reset")
                self._publish_diagnostics()
                continue
            x = x_next
            self._steps += 1
            if self._realtime:
                deadline += 1.0 / self._rate
                lag = deadline - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
                elif lag < -0.5:  # far behind: re-anchor instead of bursting
                    deadline = time.perf_counter()

    def _publish_state(self, x: np.ndarray, ctrl: np.ndarray, t: float) -> None:
        sec, nanosec = message_fields.seconds_to_stamp(t)
        pos, vel = message_fields.joint_fields(x, self.layout)
        msg = JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
        msg.name = list(self.layout.joint_names)
        msg.position = pos.tolist()
        msg.velocity = vel.tolist()
        msg.effort = message_fields.joint_efforts(ctrl, self.layout).tolist()
        if self._pub_odom is not None:
            p, q, lin, ang = message_fields.odometry_fields(x, self.layout)
            odom = Odometry()
            odom.header.stamp = msg.header.stamp
            odom.header.frame_id = message_fields.WORLD_FRAME
            odom.child_frame_id = self.layout.base_frame
            pose, twist = odom.pose.pose, odom.twist.twist
            pose.position.x, pose.position.y, pose.position.z = p.tolist()
            pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = q.tolist()
            twist.linear.x, twist.linear.y, twist.linear.z = lin.tolist()
            twist.angular.x, twist.angular.y, twist.angular.z = ang.tolist()
            self._pub_odom.publish(odom)
        self._pub_js.publish(msg)
        clock = Clock()
        clock.clock = msg.header.stamp
        self._pub_clock.publish(clock)

    def _publish_diagnostics(self) -> None:
        status = DiagnosticStatus(name=f"simulator: {self.system.name}", hardware_id=self.system.name)
        status.level = DiagnosticStatus.ERROR if self._error else DiagnosticStatus.OK
        status.message = self._error or "stepping"
        status.values = [KeyValue(key="steps", value=str(self._steps)),
                         KeyValue(key="sim_time_s", value=f"{self._steps * self.system.dt:.6f}"),
                         KeyValue(key="backend", value=self._backend),
                         KeyValue(key="rejected_parameter_updates", value=str(self._rejected)),
                         KeyValue(key="last_rejection", value=self._last_rejection)]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._pub_diag.publish(msg)

    def stop(self) -> None:
        """Stop the stepping thread (called before the node is destroyed)."""
        self._stop.set()
        self._thread.join(timeout=5.0)


def main(args=None) -> int:
    return shutdown.run("simulator", Simulator, lambda node: node.stop(), args=args)


if __name__ == "__main__":
    sys.exit(main())
