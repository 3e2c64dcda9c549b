"""Node start-up with a user's robot, as real processes: a stop signal while waiting, and a backend that cannot run.

* A node waiting for its URDF on ``robot_description_topic`` (nobody
  publishes it) and given SIGINT ends like a normal Ctrl-C: status 0, no
  traceback, long before ``robot_description_wait_s``.
* The optimizer with ``backend: mjx`` on the implicit-integrator arm ends with
  one line naming what MJX lacks and suggesting the mujoco backend, status 2.
"""
from __future__ import annotations

import signal
import time

import pytest

from ros_harness import NodeProcess, private_domain

pytestmark = pytest.mark.ros

STARTUP_TIMEOUT = 120.0  # s; the machine is shared and loaded


@pytest.mark.parametrize("executable", ["monitor", "optimizer"])
def test_sigint_while_waiting_for_the_robot_description_exits_cleanly(executable):
    private_domain()
    proc = NodeProcess(executable, params=dict(robot_description_topic="/robot_description",
                                               robot_description_wait_s=600.0))
    # logged once its subscription and executor exist, right before the loop that checks for a stop
    proc.wait_for_log("waiting up to 600 s for the robot description on /robot_description", STARTUP_TIMEOUT)
    start = time.monotonic()
    code = proc.stop(signal.SIGINT, timeout=15.0)
    log = proc.log()
    print(f"\n{executable}: exit {code} {time.monotonic() - start:.2f} s after SIGINT; log:\n{log}")
    assert code == 0, log
    assert "Traceback" not in log and "error" not in log.lower(), log


def test_optimizer_mjx_backend_on_a_model_mjx_cannot_run_is_one_line(tmp_path):
    from test_robot_models import MODELS, arm7_gripper
    case = arm7_gripper(tmp_path)
    private_domain()
    proc = NodeProcess("optimizer", params=dict(model=str(MODELS / case["file"]), controller=case["spec"],
                                                backend="mjx"))
    proc.proc.wait(STARTUP_TIMEOUT)
    log = proc.log()
    print(f"\noptimizer: exit {proc.proc.returncode}; log:\n{log}")
    assert proc.proc.returncode == 2, log
    errors = [line for line in log.splitlines() if "error" in line.lower()]
    assert len(errors) == 1 and "Traceback" not in log, log
    # through the ROS logger (rcutils' console format: [ERROR] [time] [name]: message)
    assert errors[0].startswith("[ERROR] [") and "[optimizer]: the mjx backend cannot run model 'arm7_gripper'" in errors[0]
    assert "MJX does not implement mjtIntegrator.mjINT_IMPLICIT" in errors[0] and "--backend mujoco" in errors[0]
