"""Launch the simulator and the monitor (and optionally the optimizer) for one robot (ROS 2 Jazzy).

    ros2 launch lyap_monitor monitor.launch.py robot:=quadruped
    ros2 launch lyap_monitor monitor.launch.py robot:=manipulator namespace:=arm1 optimizer:=true
    ros2 launch lyap_monitor monitor.launch.py model:=/path/robot.xml [controller:=/path/spec.yaml]
    ros2 launch lyap_monitor monitor.launch.py robot_description_topic:=/robot_description controller:=spec.yaml

The arguments and the nodes they start are `lyap_monitor.launch_plan` (``ARGUMENTS``, ``plan``): ``robot``
(a built-in robot, checked before anything starts when no model is given), ``model``, ``controller``,
``robot_description_topic`` (your robot), ``optimizer`` (``true``/``false``, default ``false``: its
start-up compile competes with the monitor's for the CPU) and ``namespace`` (all nodes and their
relative topics move there; ``/clock`` and ``/diagnostics`` stay global).  A built-in robot's nodes load
``share/lyap_monitor/config/<robot>.yaml`` (keys ``/**/simulator`` etc. match in any namespace).
``launch`` and ``launch_ros`` are not on PyPI, so this file is for real ROS installs; the tests check
``launch_plan`` and start the executables directly.
"""
from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from lyap_monitor import launch_plan


def _nodes(context):
    values = {name: LaunchConfiguration(name).perform(context) for name in launch_plan.ARGUMENTS}
    nodes = launch_plan.plan(get_package_share_directory("lyap_monitor"), **values)
    return [Node(package="lyap_monitor", executable=n.executable, name=n.name, namespace=n.namespace,
                 output="screen", parameters=n.parameters)
            for n in nodes]


def generate_launch_description():
    arguments = [DeclareLaunchArgument(name, default_value=arg.default, description=arg.description,
                                       **({"choices": list(arg.choices)} if arg.choices else {}))
                 for name, arg in launch_plan.ARGUMENTS.items()]
    return LaunchDescription([*arguments, OpaqueFunction(function=_nodes)])
