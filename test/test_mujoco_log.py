"""A diverging MuJoCo C rollout leaves no MUJOCO_LOG.TXT in the working directory and still gives a NaN loss.

Run in a fresh interpreter whose working directory is a temporary folder: a
pendulum on an unlimited torque motor under joint PD with a damping gain far
beyond what a control period of 0.01 s can take (the velocity grows about
1200-fold per step) diverges within a few steps (MuJoCo flags the bad qacc), through the optimisation loss (`mujoco_loss`: ``mj_step`` and
``mjd_transitionFD``) and the simulator's C step (`RobotInfo.step_c`).
"""
from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
PENDULUM = """<mujoco model="pendulum">
  <option timestep="0.01"/>
  <worldbody>
    <body><joint name="hinge" axis="0 1 0"/><geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02" mass="1"/></body>
  </worldbody>
  <actuator><motor joint="hinge"/></actuator>
</mujoco>
"""

SCRIPT = """
import json, sys
import numpy as np
from lyap_monitor import mujoco_loss
from lyap_monitor.systems import closed_loop
system = closed_loop.load(sys.argv[1], sys.argv[2])
params = {k: np.asarray(v) for k, v in system.params.items()}
loss = mujoco_loss.MujocoLoss(system, 50, system.x0[None], 1e-3, threads=2)
(value, aux), = loss([params])
robot = system.robot
model = robot.mj_model_for(params)
import mujoco
data = mujoco.MjData(model)
states = [np.asarray(system.x0)]
for _ in range(50):
    states.append(robot.step_c(model, data, states[-1], params))
stepped = int(data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
print(json.dumps({"loss": value, "robustness": aux["robustness"], "step_c_badqacc": stepped}))
"""


def test_diverging_rollouts_write_no_mujoco_log_file(tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text("joints: [hinge]\nposture: [0.5]\nkp: [10.0]\nkd: [1.0e4]\n")
    (tmp_path / "pendulum.xml").write_text(PENDULUM)
    run_dir = tmp_path / "cwd"
    run_dir.mkdir()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path / "pendulum.xml"), str(spec)], cwd=run_dir,
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    print(f"\n{out}\nstderr: {proc.stderr.strip()}")
    assert out["loss"] != out["loss"] and out["robustness"] != out["robustness"]  # NaN: the divergence is seen
    assert out["step_c_badqacc"] > 0
    assert "MuJoCo: Nan, Inf or huge value in QACC" in proc.stderr  # ... and said, once
    assert proc.stderr.count("MuJoCo: Nan, Inf or huge value in QACC") == 1, proc.stderr
    assert list(run_dir.iterdir()) == [] and not (ROOT / "MUJOCO_LOG.TXT").exists()
