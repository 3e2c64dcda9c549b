"""Nodes with a PID spec, as real processes over DDS.

* A node given a spec it cannot use ends with one clear ERROR line and status 2.
* The monitor follows a ros2_control-style controller node: it reads that node's
  ``gains.<joint>.p/i/d`` parameters at start-up and adopts a later change.
"""
from __future__ import annotations

import json
import pathlib

import pytest

from rclpy.parameter import Parameter

from ros_harness import NodeProcess, Probe, private_domain

pytestmark = pytest.mark.ros

MODEL = pathlib.Path(__file__).with_name("models") / "arm3_pid.xml"
STARTUP_TIMEOUT = 120.0  # s; the machine is shared and loaded


@pytest.mark.parametrize("executable", ["monitor", "simulator"])
def test_node_with_a_missing_pid_gain_exits_2(executable, tmp_path):
    spec = tmp_path / "pid.yaml"
    spec.write_text(json.dumps({"joints": ["pan", "lift", "elbow"], "posture": [0, 0, 0],
                                "gains": {"pan": {"p": 1.0}, "lift": {"p": 1.0}, "elbow": {"i": 1.0}}}))
    private_domain()
    proc = NodeProcess(executable, params=dict(model=str(MODEL), controller=str(spec)))
    proc.proc.wait(STARTUP_TIMEOUT)
    log = proc.log()
    print(f"\n{executable}: exit {proc.proc.returncode}; log:\n{log}")
    assert proc.proc.returncode == 2, log
    errors = [line for line in log.splitlines() if "error" in line.lower()]
    assert len(errors) == 1 and "Traceback" not in log, log
    assert "missing gain gains.elbow.p" in errors[0], log


def test_monitor_follows_ros2_control_gains_of_a_controller_node(tmp_path):
    spec = tmp_path / "pid.yaml"
    spec.write_text(json.dumps({"joints": ["pan", "lift", "elbow"], "posture": [0, 0, 0],
                                "gains": {j: {"p": 1.0, "i": 0.5, "d": 0.1} for j in ("pan", "lift", "elbow")}}))
    private_domain()
    controller = Probe("pid_controller")  # stands in for a ros2_control controller: gains.<joint>.p/i/d
    for joint, (p, i, d) in {"pan": (40.0, 30.0, 3.0), "lift": (60.0, 80.0, 4.0), "elbow": (30.0, 40.0, 2.0)}.items():
        for key, value in zip("pid", (p, i, d)):
            controller.node.declare_parameter(f"gains.{joint}.{key}", value)
    monitor = NodeProcess("monitor", params=dict(model=str(MODEL), controller=str(spec),
                                                 simulator_node="/pid_controller"))
    try:
        monitor.wait_for_log("following simulator parameters: Kp=[40.0, 60.0, 30.0], Ki=[30.0, 80.0, 40.0], "
                             "Kd=[3.0, 4.0, 2.0]", STARTUP_TIMEOUT)
        assert all(r.successful for r in controller.node.set_parameters([Parameter("gains.lift.p", value=75.0)]))
        monitor.wait_for_log("following simulator parameters: Kp=[40.0, 75.0, 30.0]", 30.0)
    finally:
        code = monitor.stop()
        controller.close()
    assert code == 0 and "Traceback" not in monitor.log(), monitor.log()
