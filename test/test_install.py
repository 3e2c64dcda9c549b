"""Both install routes: pip into the venv (what the suite runs on) and colcon build.

The colcon route is the one `ros2 run lyap_monitor <node>` uses on a real
Jazzy install: executables in install/lyap_monitor/lib/lyap_monitor/, the
package.xml and ament resource marker under share/.
"""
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
    colcon = BIN / "colcon"
    if not colcon.exists():
        pytest.fail("colcon is not installed in the test environment (pip install -e '.[test]')")
    work = tmp_path_factory.mktemp("colcon")
    proc = subprocess.run(
        [str(colcon), "build", "--paths", str(REPO), "--build-base", "build", "--install-base", "install"],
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
