"""Both install routes: pip into the venv (what the suite runs on) and colcon build.

The colcon route is the one `ros2 run lyap_monitor <node>` uses on a real
Jazzy install: executables in install/lyap_monitor/lib/lyap_monitor/, the
package.xml and ament resource marker under share/.  It is built as
docs/install.md says, ``python -m colcon build`` with the venv's Python, and
the tests check what that route promises: the executables start the building
interpreter, the share directory holds what the README's commands name, and
requirements.txt agrees with setup.py and constraints.txt.
"""
import importlib.util
import json
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
EXECUTABLES = ("simulator", "monitor", "optimizer", "recorder", "lyap")
BIN = pathlib.Path(sys.executable).parent


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory):
    if importlib.util.find_spec("colcon") is None:
        pytest.fail("colcon is not installed in the test environment (pip install -e '.[test]')")
    work = tmp_path_factory.mktemp("colcon")
    proc = subprocess.run(  # docs/install.md's command: colcon run by the venv's Python
        [sys.executable, "-m", "colcon", "build", "--paths", str(REPO), "--build-base", "build",
         "--install-base", "install"],
        cwd=work, capture_output=True, text=True, timeout=600,
        env={**os.environ, "PATH": f"{BIN}:{os.environ.get('PATH', '')}"})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return work / "install" / "lyap_monitor"


def test_colcon_installs_ros2_run_layout(colcon_install):
    for name in EXECUTABLES:
        exe = colcon_install / "lib" / "lyap_monitor" / name
        assert exe.is_file() and os.access(exe, os.X_OK), exe
    share = colcon_install / "share"
    assert (share / "ament_index" / "resource_index" / "packages" / "lyap_monitor").is_file()
    assert "<build_type>ament_python</build_type>" in (share / "lyap_monitor" / "package.xml").read_text()
    configs = sorted(p.name for p in (share / "lyap_monitor" / "config").glob("*.yaml"))
    assert configs == sorted(p.name for p in (REPO / "config").glob("*.yaml")) and configs
    assert (share / "lyap_monitor" / "launch" / "monitor.launch.py").is_file()


def test_colcon_executables_start_the_interpreter_that_built_them(colcon_install):
    """`ros2 run` executes lib/lyap_monitor/<exe>, whose first line picks the Python (docs/install.md)."""
    for name in EXECUTABLES:
        first = (colcon_install / "lib" / "lyap_monitor" / name).read_text().splitlines()[0]
        assert first == f"#!{sys.executable}", (name, first)


def test_colcon_share_holds_what_the_readme_names(colcon_install):
    from test_readme import readme_share_paths
    share = colcon_install / "share" / "lyap_monitor"
    missing = sorted(p for p in readme_share_paths() if not (share / p).is_file())
    assert not missing, missing
    models = sorted(p.name for p in (share / "models").iterdir())
    assert models == sorted(p.name for p in (REPO / "test" / "models").iterdir() if p.suffix in (".xml", ".urdf"))
    specs = sorted(p.name for p in (share / "specs").glob("*.yaml"))
    assert specs == sorted(p.name for p in (REPO / "bench" / "specs").glob("*.yaml")) and specs


def _requirements(path: pathlib.Path) -> list[str]:
    return [line.split("#")[0].strip() for line in path.read_text().splitlines()
            if line.split("#")[0].strip() and not line.startswith("-")]


def test_requirements_file_is_setup_py_and_inside_the_pins():
    """requirements.txt (docs/install.md's pip step) = install_requires; each pin of constraints.txt fits."""
    from packaging.requirements import Requirement
    from test_readme import setup_kwargs
    install_requires = setup_kwargs()["install_requires"]
    assert [str(Requirement(r)) for r in _requirements(REPO / "requirements.txt")] == \
        [str(Requirement(r)) for r in install_requires]
    assert "-c constraints.txt" in (REPO / "requirements.txt").read_text().splitlines()
    pins = {Requirement(line).name.lower(): Requirement(line) for line in _requirements(REPO / "constraints.txt")}
    for line in install_requires:
        req = Requirement(line)
        assert req.name.lower() in pins, f"{req.name} is not pinned in constraints.txt"
        (pinned,) = [s.version for s in pins[req.name.lower()].specifier]
        assert req.specifier.contains(pinned), f"constraints.txt pins {req.name}=={pinned} outside {req.specifier}"
    assert not any(r.startswith("ros-") for r in _requirements(REPO / "requirements.txt"))  # ROS comes from apt


def test_package_xml_points_to_the_install_doc():
    text = (REPO / "package.xml").read_text()
    assert "docs/install.md" in text and (REPO / "docs" / "install.md").is_file()
    doc = (REPO / "docs" / "install.md").read_text()
    for step in ("--system-site-packages", "pip install -r lyap_monitor/requirements.txt", "python -m colcon build"):
        assert step in doc, step


def test_setup_env_says_what_it_installs_before_it_installs():
    lines = (REPO / "scripts" / "setup_env.sh").read_text().splitlines()
    first_install = next(i for i, line in enumerate(lines) if "pip install" in line and "-e" in line)
    said = [line for line in lines[:first_install] if line.strip().startswith("echo") and "installing" in line]
    assert said and "about a minute" in " ".join(lines[:first_install]), said


def _site_packages(install: pathlib.Path) -> pathlib.Path:
    (site,) = install.glob("lib/python3*/site-packages")
    return site


def test_colcon_install_carries_model_assets(colcon_install):
    site = _site_packages(colcon_install)
    installed = sorted(p.name for p in (site / "lyap_monitor" / "systems" / "assets").glob("*.xml"))
    shipped = sorted(p.name for p in (REPO / "lyap_monitor" / "systems" / "assets").glob("*.xml"))
    assert installed == shipped and shipped


def test_colcon_installed_cli_runs_from_install_space(colcon_install, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(_site_packages(colcon_install))}
    proc = subprocess.run(
        [str(colcon_install / "lib" / "lyap_monitor" / "lyap"), "spectrum", "logistic", "--steps", "1000",
         "--json"], cwd=tmp_path, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    assert abs(json.loads(proc.stdout)["exponents"][0] - 0.6931) < 0.05


def test_pip_route_puts_executables_on_venv_path():
    for name in EXECUTABLES:
        assert shutil.which(name, path=str(BIN)), f"{name} missing from {BIN}"
