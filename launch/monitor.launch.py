"""Launch the simulator and the monitor (and optionally the optimizer) for one robot (ROS 2 Jazzy).

    ros2 launch lyap_monitor monitor.launch.py robot:=quadruped
    ros2 launch lyap_monitor monitor.launch.py robot:=manipulator namespace:=arm1 optimizer:=true

Arguments: ``robot`` (one of `ROBOTS`; another value is refused before
anything starts), ``optimizer`` (``true``/``false``, default ``false``: its
start-up compile competes with the monitor's for the CPU), ``namespace``
(all nodes and their relative topics move there; ``/clock`` and
``/diagnostics`` stay global).  Every node loads the robot's parameters file
``share/lyap_monitor/config/<robot>.yaml`` (its keys ``/**/simulator`` etc.
match in any namespace).  ``launch`` and ``launch_ros`` are not on PyPI, so
this file is for real ROS installs; the tests and ``python -m lyap_monitor.nodes.demo``
start the executables directly.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

ROBOTS = ["manipulator", "quadruped", "spider"]  # = lyap_monitor.systems.robot_names() (a test checks)


def _nodes(context):
    robot = LaunchConfiguration("robot").perform(context)
    namespace = LaunchConfiguration("namespace").perform(context)
    with_optimizer = LaunchConfiguration("optimizer").perform(context) == "true"
    config = os.path.join(get_package_share_directory("lyap_monitor"), "config", f"{robot}.yaml")
    names = ["simulator", "monitor"] + (["optimizer"] if with_optimizer else [])
    return [Node(package="lyap_monitor", executable=name, name=name, namespace=namespace,
                 output="screen", parameters=[config])
            for name in names]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("robot", default_value="manipulator", choices=ROBOTS,
                              description="robot to simulate and monitor"),
        DeclareLaunchArgument("optimizer", default_value="false", choices=["true", "false"],
                              description="also start the optimizer (its compile competes with the monitor's)"),
        DeclareLaunchArgument("namespace", default_value="",
                              description="namespace of the nodes and their topics (e.g. arm1)"),
        OpaqueFunction(function=_nodes),
    ])
