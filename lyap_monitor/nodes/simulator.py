"""The ``simulator`` node: steps a robot's transition map Φ and publishes its state.

Every published ``/joint_states`` message is one step of Φ (``dt`` s of
simulation time), so a monitor sees consecutive states.  Stamps are
simulation time (s since the last reset; for a robot with a gait clock the
clock entry ``t`` itself), also published on ``/clock``.

Parameters
----------
`lyap_monitor.nodes.robot_source.ModelSettings` (model, controller,
robot_description, robot_description_topic, robot_description_wait_s: the
user's own robot, read-only; its name is then the
default of ``robot``), `SimulatorSettings`: robot (read-only), backend (read-only: ``mjx``, the
jitted ``System.step``, ``mujoco``, ``RobotInfo.step_c``, same dynamics, or
``auto``: `lyap_monitor.mujoco_loss.resolve_backend`, the monitor's rule), rate_hz (default 1/dt), realtime,
perturb_scale (standard deviation of a ``~/perturb`` push on every velocity
entry: rad/s for hinges, m/s and rad/s for a free base); ``initial_state``
(read-only, ``state_dim`` values, default the robot's ``x0``);
``compile_cache_dir`` (`lyap_monitor.compile_cache`); and the robot's gains
and hardware parameters θ, named as in ``System.params`` (see
`lyap_monitor.nodes.params`).  Every parameter has a value, so
``ros2 param dump`` shows them all and loads back with ``--params-file``.

Parameter updates are validated all-or-nothing with
`lyap_monitor.systems.validate_params`; an accepted update takes effect at the
next step.  θ is a traced input of the compiled step, so nothing recompiles.
``~/set_parameters_atomically`` applies a whole batch or nothing; plain
``~/set_parameters`` applies each parameter of the request on its own (rclpy
semantics), so a batch mixing valid and invalid entries is partly applied
there.  Every rejected update (unknown name, wrong type, out of range,
non-finite, read-only) is logged as a warning with its reason and counted on
``/diagnostics`` (``rejected_parameter_updates``, ``last_rejection``).

Topics (relative names, so ``__ns`` moves a robot; ``/clock`` and
``/diagnostics`` stay global): ``joint_states`` (sensor_msgs/JointState,
RELIABLE depth 10; the model's joint names; effort = the actuator forces
on the joints, ``qfrc_actuator``, at the state for the step that follows,
N·m or N), ``odom`` (nav_msgs/Odometry, floating bases only, same stamp;
frames in `lyap_monitor.message_fields`), ``/clock``, ``/diagnostics``
(1 Hz, status ``simulator: <robot>``, prefixed by the namespace outside
``/``: ERROR once the state went non-finite; stepping stops until
``~/reset``).

Services: ``~/reset`` (Trigger: back to ``initial_state``, time 0, clears an
error), ``~/perturb`` (Trigger: velocities += N(0, perturb_scale²) per entry).
"""
from __future__ import annotations

import dataclasses
import sys
import threading
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterNotDeclaredException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from lyap_monitor import message_fields, mujoco_loss, systems
from lyap_monitor.nodes import params, robot_source, shutdown
from lyap_monitor.nodes.status import status_name
from lyap_monitor.settings import check, setting
from lyap_monitor.systems.mjx_robot import clear_divergence, diverged

DEFAULT_ROBOT = "manipulator"
BACKENDS = mujoco_loss.BACKENDS  # auto | mjx | mujoco: the optimiser's choice, by the same rule


def make_mjx_stepper(system: systems.System):
    """Jitted ``(x, θ) -> (x_next, ctrl)``: one step of Φ and the control it applied."""
    controller = system.robot.controller
    return jax.jit(lambda x, p: (system.step(x, p), controller(x, p)))


class _CModel:
    """The robot's MuJoCo C model and a scratch ``MjData`` for θ, rebuilt only when a hardware parameter changes."""

    def __init__(self, system: systems.System):
        self._robot = system.robot
        self._theta = None
        self._hw = None
        self.model = None
        self.data = None

    def at(self, theta) -> "_CModel":
        if theta is self._theta:  # the stepping loop keeps one θ object until an update
            return self
        self._theta = theta
        hw = tuple(np.asarray(theta[k]).tobytes() for k in self._robot.hardware_keys)
        if hw != self._hw:
            self.model = self._robot.mj_model_for(theta)
            self.data = mujoco.MjData(self.model)
            self._hw = hw
        return self


class _MujocoStepper:
    """``(x, θ) -> (x_next, ctrl)`` with MuJoCo C (`RobotInfo.step_c`)."""

    def __init__(self, system: systems.System):
        self._robot = system.robot
        self._c = _CModel(system)

    def __call__(self, x, theta):
        """Non-finite ``x_next`` where MuJoCo flagged divergence (it would have reset to qpos0 and gone on)."""
        c = self._c.at(theta)
        clear_divergence(c.data)
        x_next = self._robot.step_c(c.model, c.data, x, theta)
        if diverged(c.data):
            x_next = np.full_like(x_next, np.nan)
        return x_next, c.data.ctrl.copy()


@dataclasses.dataclass(frozen=True)
class SimulatorSettings:
    """The simulator's settings (θ and ``initial_state`` are declared per robot)."""

    robot: str = setting(DEFAULT_ROBOT, f"robot to simulate: one of {', '.join(systems.robot_names())}, "
                         "or (the default with a model) the model's name")
    backend: str = setting("auto", "stepping backend (mjx: the jitted System.step; mujoco: MuJoCo C, same "
                           "dynamics; auto: mujoco where the monitor's auto is MuJoCo C, i.e. on a CPU, "
                           "else mjx)", choices=BACKENDS)
    rate_hz: float = setting(1000.0, "steps per wall-clock second when realtime (default 1/dt: real time)",
                             unit="Hz", lower=1e-3, upper=1e6, read_only=False)
    realtime: bool = setting(True, "pace to rate_hz (true) or step as fast as possible (false)",
                             read_only=False)
    perturb_scale: float = setting(0.1, "std. dev. of a ~/perturb push on every velocity entry",
                                   unit="rad/s, m/s", lower=0.0, upper=1e3, read_only=False)

    def __post_init__(self):
        check(self)


def _real_time_rate(user: systems.System | None):
    """Default ``rate_hz``: 1/dt of the user's model, else of the robot declared before it."""
    def rate(values: dict) -> float:
        if user is not None:
            return 1.0 / user.dt
        robot = values["robot"]
        return 1.0 / systems.get(robot).dt if robot in systems.robot_names() else 1000.0  # reported later
    return rate


class Simulator(Node):
    """Steps Φ in a worker thread; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("simulator", **kwargs)
        params.declare_compile_cache(self)
        self.model_settings = params.declare_settings(self, robot_source.ModelSettings)
        user = robot_source.load_model(self.model_settings, self)
        self.settings = params.declare_settings(self, SimulatorSettings, rate_hz=_real_time_rate(user),
                                                **({"robot": user.name} if user else {}))
        self.system = robot_source.choose(self.settings.robot, user)
        self.layout = message_fields.layout_for(self.system)
        x0 = self.declare_parameter(
            "initial_state", [float(v) for v in np.asarray(self.system.x0, dtype=np.float64)],
            ParameterDescriptor(description=f"initial state x0 ({self.system.state_dim} values; default: "
                                "the robot's rest state); ~/reset returns to it", read_only=True)).value
        self._x_init = self._initial_state(x0)
        self.theta = params.declare_robot_params(self, self.system)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        # auto: step what the monitor's auto differentiates (docs/design.md#the-simulators-auto-backend)
        backend = mujoco_loss.resolve_backend(self.system, self.settings.backend)
        self._step = make_mjx_stepper(self.system) if backend == "mjx" else _MujocoStepper(self.system)
        self._backend = backend
        self._efforts = _CModel(self.system)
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
        self._pub_js = self.create_publisher(JointState, "joint_states", reliable)
        self._pub_odom = (self.create_publisher(Odometry, "odom", reliable)
                          if self.layout.floating_base else None)
        self._pub_clock = self.create_publisher(Clock, "/clock", 10)
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._status_name = status_name(self, f"simulator: {self.system.name}")
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.create_service(Trigger, "~/perturb", self._on_perturb)
        self.create_timer(1.0, self._publish_diagnostics)

        start = time.perf_counter()
        self._step(self._x_init, self._theta_for_backend(self.theta))  # compile once, before "ready"
        self.get_logger().info(
            f"ready: robot={self.system.name} backend={backend} dt={self.system.dt:g} s "
            f"d={self.system.tangent_dim} (compile {time.perf_counter() - start:.1f} s)")
        self._thread = threading.Thread(target=self._run, name="stepper", daemon=True)
        self._thread.start()

    # --- parameters -------------------------------------------------------
    def _initial_state(self, values) -> np.ndarray:
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (self.system.state_dim,) or not np.isfinite(values).all():
            raise systems.ParameterError(
                f"initial_state must be {self.system.state_dim} finite values; got {params.show(values)}")
        return values

    @staticmethod
    def _theta_for_backend(theta):
        """θ as JAX arrays, once per update: both steppers call the jitted controller with it each step
        (numpy arguments would be converted at every call: 0.2 ms a step for the quadruped's nine)."""
        return {k: jnp.asarray(v) for k, v in theta.items()}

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
            new_settings = params.updated_settings(self.settings, parameters)
        except systems.ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if any(p.name in self.system.param_specs for p in parameters):
            self.theta = new_theta
            with self._lock:
                self._pending_theta = self._theta_for_backend(new_theta)
        self.settings = new_settings
        return SetParametersResult(successful=True)

    # --- services ---------------------------------------------------------
    def _on_reset(self, request, response):
        with self._lock:
            self._pending_reset = True
        response.success = True
        response.message = "state reset to initial_state, time 0"
        return response

    def _on_perturb(self, request, response):
        push = self._rng.normal(0.0, self.settings.perturb_scale, self.layout.nv)
        with self._lock:
            self._pending_push = push if self._pending_push is None else self._pending_push + push
        response.success = not self._error
        response.message = (f"velocity push, std {self.settings.perturb_scale:g}: {np.round(push, 6).tolist()}"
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
            self._publish_state(x, np.asarray(ctrl), theta, self._sim_time(x))
            if not np.isfinite(x_next).all():
                self._error = f"state became non-finite after t={self._sim_time(x):.6f} s"
                self.get_logger().error(self._error + "; stopped until ~/reset")
                self._publish_diagnostics()
                continue
            x = x_next
            self._steps += 1
            if self.settings.realtime:
                deadline += 1.0 / self.settings.rate_hz
                lag = deadline - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
                elif lag < -0.5:  # far behind: re-anchor instead of bursting
                    deadline = time.perf_counter()

    def _publish_state(self, x: np.ndarray, ctrl: np.ndarray, theta, t: float) -> None:
        sec, nanosec = message_fields.seconds_to_stamp(t)
        pos, vel = message_fields.joint_fields(x, self.layout)
        msg = JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
        msg.name = list(self.layout.wire_names)
        msg.position = pos.tolist()
        msg.velocity = vel.tolist()
        c = self._efforts.at(theta)
        msg.effort = message_fields.actuator_efforts(c.model, c.data, x, ctrl, self.layout).tolist()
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
        status = DiagnosticStatus(name=self._status_name, hardware_id=self.get_fully_qualified_name())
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
