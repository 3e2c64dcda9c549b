"""Follow a running simulator's θ: one ``get_parameters`` at start-up, then ``/parameter_events``.

`SimulatorTheta` asks the simulator node for ``robot`` and the robot's θ
entries every 0.5 s until it answers once (then for each ROS name below), and adopts every later change
the simulator announces on ``/parameter_events`` (a newer event wins over a
late initial answer).  Each accepted θ goes to ``on_theta``; the
simulator's robot goes to ``on_robot`` (``None`` when it matches, else the
message naming both robots).  A node without a ``robot`` parameter (a
ros2_control controller) is not checked; the θ entries it declares under
their ROS names (``gains.<joint>.p``: `RobotInfo.param_aliases`) are followed
like the simulator's.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
from rcl_interfaces.msg import ParameterEvent
from rcl_interfaces.srv import GetParameters
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import qos_profile_parameter_events

from lyap_monitor import systems
from lyap_monitor.nodes import params


class SimulatorTheta:
    """θ of the simulator node ``simulator_node`` (relative names resolve in ``node``'s namespace)."""

    def __init__(self, node, system: systems.System, simulator_node: str, theta: dict,
                 on_theta: Callable[[dict, list], None], on_robot: Callable[[str | None], None]):
        self._node = node
        self._system = system
        self.simulator = params.node_path(node, simulator_node)
        self.theta = theta
        self._on_theta = on_theta
        self._on_robot = on_robot
        self._from_events = False
        self._aliases = dict(system.robot.param_aliases) if system.robot is not None else {}
        # a node answers nothing to a request naming one parameter it lacks: the ROS names one by one
        self._groups = [["robot", *system.param_specs], *([name] for name in self._aliases)]
        self._answers: list = []
        node.create_subscription(ParameterEvent, "/parameter_events", self._on_event,
                                 qos_profile_parameter_events)
        self._client = node.create_client(GetParameters, f"{self.simulator}/get_parameters")
        self._future = None
        self._timer = node.create_timer(0.5 if not self._aliases else 0.1, self._poll)

    def _poll(self) -> None:
        if self._future is None:
            if self._client.service_is_ready():
                names = self._groups[len(self._answers)]
                self._future = self._client.call_async(GetParameters.Request(names=names))
            return
        if not self._future.done():
            return
        names = self._groups[len(self._answers)]
        self._answers.append([Parameter(n, value=parameter_value_to_python(v))
                              for n, v in zip(names, self._future.result().values)])
        self._future = None
        if len(self._answers) == len(self._groups):
            self._timer.cancel()
            self._adopt([p for answer in self._answers for p in answer], initial=True)

    def _on_event(self, event: ParameterEvent) -> None:
        if event.node != self.simulator:
            return
        msgs = list(event.new_parameters) + list(event.changed_parameters)
        self._adopt([Parameter.from_parameter_msg(m) for m in msgs], initial=False)

    def _adopt(self, parameters: list, initial: bool) -> None:
        robot = [p.value for p in parameters if p.name == "robot" and p.value is not None]
        if robot:
            self._on_robot(None if robot[0] == self._system.name else
                           f"simulator runs {robot[0]!r}, monitor is set up for {self._system.name!r}")
            if robot[0] != self._system.name:
                return
        if initial and self._from_events:
            return  # a parameter event already brought newer values
        relevant = [p for p in parameters if p.name in self._system.param_specs] + self._unaliased(parameters)
        if not relevant:
            return
        try:
            self.theta = params.robot_updates(self._system, relevant, self.theta)
        except systems.ParameterError as exc:
            self._node.get_logger().warning(f"ignoring simulator parameters: {exc}")
            return
        self._from_events |= not initial
        self._on_theta(self.theta, relevant)

    def _unaliased(self, parameters: list) -> list:
        """The θ entries that ``parameters`` set under their ROS names, as whole θ parameters."""
        updates: dict[str, np.ndarray] = {}
        for p in parameters:
            if p.name in self._aliases and p.value is not None:
                key, index = self._aliases[p.name]
                vector = updates.setdefault(key, np.array(self.theta[key], dtype=np.float64, copy=True))
                vector[index] = p.value
        return [Parameter(key, value=vector.tolist()) for key, vector in updates.items()]
