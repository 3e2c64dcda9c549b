"""Launch the simulator, the monitor and the optimizer for one robot (ROS 2 Jazzy).

    ros2 launch lyap_monitor monitor.launch.py robot:=quadruped

Each node loads ``share/lyap_monitor/config/<robot>.yaml``.  (``launch`` and
``launch_ros`` are not on PyPI, so this file is for real ROS installs; the
tests and ``python -m lyap_monitor.nodes.demo`` start the executables directly.)
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _nodes(context):
    robot = LaunchConfiguration("robot").perform(context)
    config = os.path.join(get_package_share_directory("lyap_monitor"), "config", f"{robot}.yaml")
    return [Node(package="lyap_monitor", executable=name, name=name, output="screen",
                 parameters=[config])
            for name in ("simulator", "monitor", "optimizer")]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("robot", default_value="manipulator",
                              description="manipulator, spider or quadruped"),
        OpaqueFunction(function=_nodes),
    ])
