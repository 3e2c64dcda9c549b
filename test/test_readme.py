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
    from lyap_monitor.nodes import monitor, optimizer, recorder, robot_source, simulator
    tables = {"simulator": [simulator.SimulatorSettings], "monitor": [MonitorSettings, monitor.NodeSettings],
              "optimizer": [optimizer.OptimizerSettings, robot_source.ModelSettings],
              "recorder": [recorder.RecorderSettings]}[node]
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


def _readme_parameter_rows(heading: str) -> dict[str, str]:
    """``{name: default cell}`` of the parameter table after the README line ``heading``."""
    lines = README.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(heading))
    rows, i = {}, start + 1
    while i < len(lines) and not lines[i].startswith("| parameter"):
        i += 1
    for line in lines[i + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        names = re.findall(r"`([a-z_0-9]+)`", cells[0])
        defaults = [d.strip() for d in cells[1].split(",")] if len(names) > 1 else [cells[1]]
        if len(defaults) == len(names):
            rows.update(zip(names, defaults))
    return rows


def _as_readme(value) -> str:
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, str):
        return f'`{value}`' if value else '`""`'
    if isinstance(value, float):
        return repr(value).replace("-", "−")
    return str(value)


@pytest.mark.parametrize("node,heading", [("simulator", "simulator:"), ("monitor", "monitor (read-only"),
                                          ("optimizer", "optimizer:"), ("recorder", "recorder (all")])
def test_readme_parameter_defaults_are_the_declared_ones(node, heading):
    """Every default in a node's README table that is a literal equals the settings table's default."""
    from lyap_monitor import settings
    from lyap_monitor.monitor_settings import MonitorSettings
    from lyap_monitor.nodes import monitor, optimizer, recorder, robot_source, simulator
    tables = {"simulator": [robot_source.ModelSettings, simulator.SimulatorSettings],
              "monitor": [robot_source.ModelSettings, MonitorSettings, monitor.NodeSettings],
              "optimizer": [optimizer.OptimizerSettings], "recorder": [recorder.RecorderSettings]}[node]
    declared = {name: default for t in tables for name, (default, _) in settings.specs(t).items()}
    rows = _readme_parameter_rows(heading)
    compared = {name: cell for name, cell in rows.items() if name in declared
                and not isinstance(declared[name], (tuple, list)) and not cell.startswith(("1/", "the "))}
    assert len(compared) >= 4, rows
    wrong = {name: (cell, _as_readme(declared[name])) for name, cell in compared.items()
             if cell != _as_readme(declared[name])}
    assert not wrong, f"README default (cell, code): {wrong}"
