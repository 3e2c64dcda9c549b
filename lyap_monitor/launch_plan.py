"""What ``launch/monitor.launch.py`` starts: its arguments (`ARGUMENTS`) and the nodes they give (`plan`).

Plain Python without ROS, JAX or MuJoCo, so that the launch file (run by
``ros2 launch`` on the system Python) can import it and the tests can check
it here, where the ``launch`` package is not installed.  A built-in ``robot``
gets its parameters file ``share/lyap_monitor/config/<robot>.yaml``; a user's
robot comes as ``model`` (an MJCF or URDF file) or ``robot_description_topic``
(the URDF that ``robot_state_publisher`` publishes), with an optional
``controller`` spec, and every node then takes those parameters (its ``robot``
defaults to the model's name).  Invalid combinations raise `LaunchError`
before any node starts.
"""
from __future__ import annotations

import os
from typing import NamedTuple

from lyap_monitor import systems
from lyap_monitor.errors import UserError

ROBOTS = systems.robot_names()  # the built-in robots `robot` may name without a model


class Argument(NamedTuple):
    """One ``DeclareLaunchArgument``: default (a string, as launch has it), description, allowed values."""

    default: str
    description: str
    choices: tuple[str, ...] = ()


ARGUMENTS: dict[str, Argument] = {
    "robot": Argument("", f"built-in robot to simulate and monitor ({', '.join(ROBOTS)}; default "
                          "manipulator); with model or robot_description_topic: the model's name (default)"),
    "model": Argument("", "your robot's MJCF (.xml) or URDF file, instead of a built-in robot"),
    "controller": Argument("", "controller spec (YAML, docs/robot_models.md) of the model; "
                               "empty: the model's own actuators are the controller"),
    "robot_description_topic": Argument("", "instead of model: the topic robot_state_publisher publishes "
                                            "the URDF on, e.g. /robot_description"),
    "optimizer": Argument("false", "also start the optimizer (its compile competes with the monitor's)",
                          ("true", "false")),
    "namespace": Argument("", "namespace of the nodes and their topics (e.g. arm1)"),
}


class LaunchError(UserError):
    """Launch arguments that cannot be used; the message names the argument and the fix."""


class NodePlan(NamedTuple):
    """One node to start: ``launch_ros.actions.Node(executable=..., name=..., namespace=..., parameters=...)``."""

    executable: str
    name: str
    namespace: str
    parameters: list  # parameters files (str) and {name: value} dicts, in the order launch applies them


def plan(share_dir: str, *, robot: str = "", model: str = "", controller: str = "",
         robot_description_topic: str = "", optimizer: str = "false", namespace: str = "") -> list[NodePlan]:
    """The nodes of one launch, from the launch arguments (all strings, as ``LaunchConfiguration`` gives them).

    Raises:
      LaunchError: an unknown built-in robot without a model, both ``model`` and
        ``robot_description_topic``, a ``controller`` without either, or ``optimizer`` not true/false.
    """
    if optimizer not in ARGUMENTS["optimizer"].choices:
        raise LaunchError(f"optimizer:={optimizer} must be true or false")
    if model and robot_description_topic:
        raise LaunchError("give model:=FILE or robot_description_topic:=TOPIC, not both")
    user_robot = bool(model or robot_description_topic)
    if not user_robot:
        if controller:
            raise LaunchError("controller:= needs model:=FILE or robot_description_topic:=TOPIC")
        robot = robot or "manipulator"
        if robot not in ROBOTS:
            raise LaunchError(f"robot:={robot} is not a built-in robot ({', '.join(ROBOTS)}); "
                              "for your own robot give model:=FILE (MJCF or URDF) [controller:=SPEC]")
        parameters = [os.path.join(share_dir, "config", f"{robot}.yaml")]
    else:
        given = {"model": model, "robot_description_topic": robot_description_topic,
                 "controller": controller, "robot": robot}
        parameters = [{name: value for name, value in given.items() if value}]
    names = ["simulator", "monitor"] + (["optimizer"] if optimizer == "true" else [])
    return [NodePlan(name, name, namespace, list(parameters)) for name in names]
