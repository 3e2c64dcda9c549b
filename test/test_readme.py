"""The README's tables name what the code declares: node parameters, topics, CLI subcommands."""
import pathlib
import re

import pytest

from lyap_monitor import cli

REPO = pathlib.Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()
NODES = ("simulator", "monitor", "optimizer", "recorder")
DECLARED = re.compile(r'declare(?:_parameter)?\(\s*"([a-z_0-9]+)"')


def declared_parameters(node: str) -> set[str]:
    """Names of the node's settings tables and of its other ``declare_parameter`` calls."""
    from lyap_monitor import settings
    from lyap_monitor.monitor_settings import MonitorSettings
    from lyap_monitor.nodes import monitor, optimizer, recorder, simulator
    tables = {"simulator": [simulator.SimulatorSettings], "monitor": [MonitorSettings, monitor.NodeSettings],
              "optimizer": [optimizer.OptimizerSettings], "recorder": [recorder.RecorderSettings]}[node]
    names = set(DECLARED.findall((REPO / "lyap_monitor" / "nodes" / f"{node}.py").read_text()))
    names |= set(DECLARED.findall((REPO / "lyap_monitor" / "nodes" / "params.py").read_text()))
    return names.union(*(settings.specs(t) for t in tables))


@pytest.mark.parametrize("node", NODES)
def test_every_declared_parameter_is_in_the_readme(node):
    names = declared_parameters(node)
    assert names, f"no parameters found in {node}.py"
    missing = sorted(n for n in names if f"`{n}`" not in README)
    assert not missing, f"README lacks {node} parameters {missing}"


@pytest.mark.parametrize("topic", ["joint_states", "odom", "/clock", "monitor/spectrum",
                                   "monitor/spectrum_cumulative", "monitor/robustness", "/diagnostics",
                                   "optimizer/progress", "simulator/reset", "simulator/perturb",
                                   "optimizer/optimize", "monitor/window_stamp"])
def test_interface_names_are_documented(topic):
    assert f"`{topic}`" in README


def test_every_cli_subcommand_is_in_the_readme():
    for name in cli.SUBCOMMANDS:
        assert f"`lyap {name}" in README, name
