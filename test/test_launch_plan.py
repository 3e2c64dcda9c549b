"""launch/monitor.launch.py's arguments and what they start (`lyap_monitor.launch_plan`; `launch` is not on PyPI)."""
import ast
import pathlib
import subprocess
import sys

import pytest

from lyap_monitor import launch_plan, systems

REPO = pathlib.Path(__file__).resolve().parents[1]
LAUNCH_FILE = REPO / "launch" / "monitor.launch.py"
SHARE = "/ws/install/lyap_monitor/share/lyap_monitor"


def test_a_built_in_robot_gets_its_config_file_on_every_node():
    nodes = launch_plan.plan(SHARE, robot="quadruped", optimizer="true", namespace="arm1")
    assert [(n.executable, n.name, n.namespace) for n in nodes] == [
        ("simulator", "simulator", "arm1"), ("monitor", "monitor", "arm1"), ("optimizer", "optimizer", "arm1")]
    assert all(n.parameters == [f"{SHARE}/config/quadruped.yaml"] for n in nodes)
    default = launch_plan.plan(SHARE)  # no arguments: the manipulator, without the optimizer
    assert [n.name for n in default] == ["simulator", "monitor"]
    assert default[0].parameters == [f"{SHARE}/config/manipulator.yaml"]


def test_an_unknown_robot_without_a_model_is_refused_naming_the_built_ins_and_model():
    with pytest.raises(launch_plan.LaunchError) as err:
        launch_plan.plan(SHARE, robot="iiwa")
    assert "robot:=iiwa" in str(err.value) and "model:=" in str(err.value)
    assert all(name in str(err.value) for name in systems.robot_names())


def test_a_model_goes_to_every_node_with_its_controller_and_no_config_file():
    nodes = launch_plan.plan(SHARE, model="/m/iiwa.urdf", controller="/m/pd.yaml", optimizer="true")
    assert [n.name for n in nodes] == ["simulator", "monitor", "optimizer"]
    for n in nodes:
        assert n.parameters == [{"model": "/m/iiwa.urdf", "controller": "/m/pd.yaml"}]
    # any robot name is allowed with a model (the nodes check that it names the model)
    assert launch_plan.plan(SHARE, model="/m/iiwa.xml", robot="iiwa")[0].parameters == [
        {"model": "/m/iiwa.xml", "robot": "iiwa"}]


def test_robot_description_topic_goes_to_every_node():
    nodes = launch_plan.plan(SHARE, robot_description_topic="/robot_description", controller="/m/pd.yaml")
    assert [n.parameters for n in nodes] == [[{"robot_description_topic": "/robot_description",
                                               "controller": "/m/pd.yaml"}]] * 2


@pytest.mark.parametrize("arguments, fragment", [
    (dict(model="/m.xml", robot_description_topic="/robot_description"), "not both"),
    (dict(controller="/m/pd.yaml"), "controller:= needs model"),
    (dict(optimizer="yes"), "optimizer:=yes must be true or false"),
])
def test_invalid_combinations_are_refused(arguments, fragment):
    with pytest.raises(launch_plan.LaunchError, match=fragment):
        launch_plan.plan(SHARE, **arguments)


def test_the_arguments_are_the_plan_parameters_and_describe_themselves():
    import inspect
    keywords = [p for p in inspect.signature(launch_plan.plan).parameters if p != "share_dir"]
    assert list(launch_plan.ARGUMENTS) == keywords
    assert {"robot", "model", "controller", "robot_description_topic", "optimizer", "namespace"} == set(keywords)
    assert all(arg.description for arg in launch_plan.ARGUMENTS.values())
    assert launch_plan.ROBOTS == systems.robot_names()


def test_the_launch_file_declares_the_plans_arguments_and_starts_its_nodes():
    """The launch file is only a shell around `launch_plan` (its source; `launch` cannot run here)."""
    source = LAUNCH_FILE.read_text()
    compile(source, str(LAUNCH_FILE), "exec")
    tree = ast.parse(source)
    calls = {ast.unparse(node.func) for node in ast.walk(tree) if isinstance(node, ast.Call)}
    assert {"launch_plan.plan", "DeclareLaunchArgument", "Node", "OpaqueFunction"} <= calls
    assert "launch_plan.ARGUMENTS.items()" in source and "launch_plan.ARGUMENTS" in source
    node_call = next(node for node in ast.walk(tree) if isinstance(node, ast.Call) and ast.unparse(node.func) == "Node")
    assert {k.arg for k in node_call.keywords} >= {"executable", "name", "namespace", "parameters"}


def test_launch_plan_imports_without_jax_or_mujoco():
    """`ros2 launch` runs the launch file on the system Python, which has neither: importing the plan must not."""
    code = ("import sys; from lyap_monitor import launch_plan; launch_plan.plan('/s', model='/m.xml'); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'mujoco', 'rclpy')))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stdout + proc.stderr
