"""Which robot a node runs: a built-in one (``robot``) or the user's own model.

`ModelSettings` is the table the simulator and the monitor both declare
before their own: ``model`` (an MJCF or URDF file), ``controller`` (a
controller spec, `lyap_monitor.systems.closed_loop`), ``robot_description``
(the URDF text, as ``robot_state_publisher`` serves it as a parameter) and
``robot_description_topic`` (where ``robot_state_publisher`` publishes it:
std_msgs/String, reliable, transient local; the node waits up to
``robot_description_wait_s`` for it before it starts).  With a model the node's robot name is the model's (``<mujoco
model=…>`` / ``<robot name=…>``), which is then the default of ``robot``.
"""
from __future__ import annotations

import dataclasses
import time

from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from lyap_monitor import systems
from lyap_monitor.errors import UserError
from lyap_monitor.nodes import shutdown
from lyap_monitor.settings import check, setting
from lyap_monitor.systems import closed_loop


@dataclasses.dataclass(frozen=True)
class ModelSettings:
    """The user's robot model ('' everywhere: the built-in ``robot``)."""

    model: str = setting("", "the user's robot model: an MJCF or URDF file ('' = the built-in robot)")
    controller: str = setting("", "controller spec (YAML) of the model ('' = the model's own actuators "
                              "are the controller)")
    robot_description: str = setting("", "the robot's URDF text, as robot_state_publisher serves it "
                                     "('' = unused)")
    robot_description_topic: str = setting("", "topic to read the URDF text from at start-up (std_msgs/String, "
                                           "transient local, as robot_state_publisher publishes it), e.g. "
                                           "/robot_description ('' = unused)")
    robot_description_wait_s: float = setting(60.0, "how long to wait for the URDF on robot_description_topic",
                                              unit="s", lower=0.1, upper=1e6)

    def __post_init__(self):
        check(self)
        if sum(map(bool, (self.model, self.robot_description, self.robot_description_topic))) > 1:
            raise systems.ParameterError("give one of model, robot_description and robot_description_topic")
        if self.controller and not self.given:
            raise systems.ParameterError("controller needs a model, robot_description or robot_description_topic")

    @property
    def given(self) -> bool:
        """A user's model is to be used."""
        return bool(self.model or self.robot_description or self.robot_description_topic)


def load_model(settings: ModelSettings, node) -> systems.System | None:
    """The user's closed loop (its notes logged once on ``node``), or ``None`` without a model.

    Raises:
      UserError: a model or spec that cannot be used, or no URDF on the topic in time (one line).
    """
    if not settings.given:
        return None
    text = settings.robot_description or None
    label = settings.model or "robot_description"
    if settings.robot_description_topic:
        label = settings.robot_description_topic
        text = wait_for_description(node, label, settings.robot_description_wait_s)
    system = closed_loop.load(label, settings.controller or None, text=text)
    for note in system.robot.notes:
        node.get_logger().warning(note)
    return system


def wait_for_description(node, topic: str, timeout_s: float) -> str:
    """The first std_msgs/String on ``topic`` (reliable, transient local), spinning ``node`` meanwhile.

    Raises:
      UserError: nothing arrived within ``timeout_s`` seconds.
      shutdown.Interrupted: SIGINT or SIGTERM arrived meanwhile.
    """
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    box: list[str] = []
    subscription = node.create_subscription(String, topic, lambda msg: box.append(msg.data), qos)
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    node.get_logger().info(f"waiting up to {timeout_s:g} s for the robot description on {topic}")
    try:
        deadline = time.monotonic() + timeout_s
        while not box:
            if shutdown.stop_requested():
                raise shutdown.Interrupted(f"stopped while waiting for the robot description on {topic}")
            left = deadline - time.monotonic()
            if left <= 0:
                raise UserError(f"no robot description on {topic} within {timeout_s:g} s "
                                "(std_msgs/String, transient local)")
            executor.spin_once(timeout_sec=min(0.2, left))
    finally:
        executor.remove_node(node)
        executor.shutdown()
        node.destroy_subscription(subscription)
    return box[0]


def choose(robot: str, user: systems.System | None) -> systems.System:
    """The system a node runs: ``user`` (``robot`` must name it) or the built-in ``robot``.

    Raises:
      systems.ParameterError: a robot name that does not fit.
    """
    if user is not None:
        if robot != user.name:
            raise systems.ParameterError(f"robot {robot!r} does not name the model, whose name is "
                                         f"{user.name!r}; leave robot unset with a model")
        return user
    if robot not in systems.robot_names():
        raise systems.ParameterError(f"robot {robot!r} is not one of {systems.robot_names()} "
                                     "(or give a model)")
    return systems.get(robot)
