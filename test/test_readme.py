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


# --- the README's commands, as a user on a colcon workspace types them ---------------------------------

SHARE_PREFIXES = ("$(ros2 pkg prefix lyap_monitor)/share/lyap_monitor/", "$share/")
SHARE_PATH = re.compile(r"(?:\$\(ros2 pkg prefix lyap_monitor\)/share/lyap_monitor/|\$share/)([\w./-]+)")


def readme_share_paths() -> set[str]:
    """Paths under ``share/lyap_monitor/`` that README commands name (``$share/...`` or the full prefix)."""
    assert "share=$(ros2 pkg prefix lyap_monitor)/share/lyap_monitor" in README  # what $share means
    return set(SHARE_PATH.findall(README))


def setup_kwargs() -> dict:
    """The keyword arguments setup.py passes to ``setuptools.setup`` (captured, not run)."""
    import os
    import runpy
    import unittest.mock
    with unittest.mock.patch("setuptools.setup") as setup:
        cwd = os.getcwd()
        os.chdir(REPO)  # setup.py globs relative to its directory, as pip and colcon run it
        try:
            runpy.run_path(str(REPO / "setup.py"))
        finally:
            os.chdir(cwd)
    return setup.call_args.kwargs


def setup_data_files() -> dict[str, list[str]]:
    """``{install dir: [source files]}`` of setup.py's data_files."""
    return {dest: sources for dest, sources in setup_kwargs()["data_files"]}


def test_every_share_path_in_the_readme_is_installed():
    installed = {f"{dest}/{pathlib.Path(src).name}" for dest, sources in setup_data_files().items() for src in sources}
    paths = readme_share_paths()
    assert {"models/arm6_servo.xml", "config/manipulator.yaml", "specs/arm7_pd.yaml"} <= paths, paths
    missing = sorted(p for p in paths if f"share/lyap_monitor/{p}" not in installed)
    assert not missing, f"README names share/lyap_monitor/{missing}, which setup.py does not install"


def test_no_readme_node_command_names_a_bare_model_or_spec_file():
    """A bare ``model:=arm6_servo.xml`` is read relative to the user's shell: it fails as typed."""
    bare = re.findall(r"(?:(?:model|controller):=|--params-file )(?!\$)([\w./-]+\.(?:xml|urdf|yaml))", README)
    assert not bare, bare


def test_readme_model_and_spec_pairs_load():
    """Each README node command's model (+ controller) builds a closed loop (what the node does first)."""
    from lyap_monitor.systems import closed_loop
    sources = {f"{dest}/{pathlib.Path(src).name}": REPO / src for dest, srcs in setup_data_files().items()
               for src in srcs}
    text = README.replace("\\\n", " ")
    pairs = set(re.findall(r"model:=\$share/(\S+)(?:\s+(?:-p\s+)?controller:=\$share/(\S+))?", text))
    assert len(pairs) >= 3, pairs
    for model, spec in pairs:
        system = closed_loop.load(str(sources[f"share/lyap_monitor/{model}"]),
                                  str(sources[f"share/lyap_monitor/{spec}"]) if spec else None)
        assert system.tangent_dim > 0


def test_readme_nan_example_is_what_ros2_param_parses_as_a_double_array():
    """``ros2 param set`` parses its value as YAML: ``.nan`` is a float, ``nan`` a string."""
    import math

    import yaml
    (value,) = re.findall(r'ros2 param set /simulator Kd "(\[[^"]*nan[^"]*\])"', README)
    parsed = yaml.safe_load(value)
    assert isinstance(parsed, list) and all(isinstance(v, float) and math.isnan(v) for v in parsed), parsed
    assert yaml.safe_load("[nan, nan]") == ["nan", "nan"]  # why the README does not write it that way
    assert ".nan" in README[README.index(value):][:1200] and "string" in README[README.index(value):][:1200]
