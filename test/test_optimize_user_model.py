"""``lyap optimize --model`` on a model only MuJoCo C can step, as a user runs it (a subprocess).

The 7-DoF arm of test/models has the implicit integrator, which MJX does not
implement: ``--backend auto`` must pick MuJoCo C and run to completion, and
the nominal L_λ in results.json must equal the independent reference
(test/independent_fd.py: centred FD of ``mj_step`` + log|det|, no package code)
to 1e-6 relative.  (``--backend mjx`` on it is a one-line error:
test_robot_models.py.)
"""
from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import mujoco
import numpy as np
import pytest

import independent_fd as ref

MODELS = pathlib.Path(__file__).with_name("models")
ROOT = pathlib.Path(__file__).resolve().parents[1]
# the keyframe 'home' (the start) with joint 4 at -2.0 rad: the PD pulls it 0.1 rad to the posture, so the
# posture cost is a real number (about 1e-2 rad²) and lowering it needs a faster, not only a stiffer, arm
POSTURE = np.array([0, 0.2, 0, -1.9, 0, 2.2, 0.8])
KP, KD = np.array([400, 400, 300, 300, 100, 100, 50.0]), np.array([40, 40, 30, 30, 10, 10, 5.0])
SUBSTEPS, HORIZON = 2, 20


def _spec(path: pathlib.Path) -> str:
    entries = dict(joints=[f"joint{k}" for k in range(1, 8)], posture=POSTURE.tolist(), kp=KP.tolist(),
                   kd=KD.tolist(), gravity_compensation=True, substeps=SUBSTEPS)
    path.write_text("".join(f"{k}: {json.dumps(v)}\n" for k, v in entries.items()))
    return str(path)


def _lyap(*argv, cwd):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "lyap_monitor.cli", *argv], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def _reference(n: int) -> tuple[float, float]:
    """(L_λ [1/s], posture cost [rad²]) of the first ``n`` periods, MuJoCo C and numpy only."""
    model = mujoco.MjModel.from_xml_path(str(MODELS / "arm7_gripper.xml"))
    qpos0, idx = model.key_qpos[0], np.arange(7)
    data = mujoco.MjData(model)
    data.qpos[:] = qpos0
    data.qpos[idx] = POSTURE
    mujoco.mj_forward(model, data)
    gravity = data.qfrc_bias[idx].copy()

    def ctrl_fn(qpos, qvel, i):  # PD + gravity at the posture on the motors, the gripper servo at the keyframe
        return np.concatenate([-KP * (qpos[idx] - POSTURE) - KD * qvel[idx] + gravity, model.key_ctrl[0][7:]])

    states = ref.rollout(model, qpos0, np.zeros(model.nv), np.zeros(model.na), ctrl_fn, SUBSTEPS, n + 1)
    jacs = ref.jacobians(model, states[:n], ctrl_fn, SUBSTEPS)
    robustness = np.mean([np.linalg.slogdet(j)[1] for j in jacs]) / (SUBSTEPS * model.opt.timestep)
    cost = np.mean([np.sum((q[:7] - POSTURE) ** 2) for q, _, _ in states[1:]])
    return float(robustness), float(cost)


def test_optimize_a_model_mjx_cannot_run(tmp_path):
    spec = _spec(tmp_path / "arm7.yaml")
    run = _lyap("optimize", "--model", str(MODELS / "arm7_gripper.xml"), "--controller", spec,
                "--iterations", "1", "--keys", "Kd", "--horizon-steps", str(HORIZON), "--n-starts", "1", "--threads", "2",
                "--fd-differences", "centred", "--no-figures", "--out", "out", cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    doc = json.loads((tmp_path / "out" / "results.json").read_text())
    assert doc["settings"]["backend"] == "mujoco" and doc["settings"]["fd_differences"] == "centred"
    assert not doc["status"].startswith("failed")
    nominal, optimized = doc["nominal"], doc["optimized"]
    assert np.isfinite([nominal["loss"], optimized["loss"], nominal["robustness"]]).all()
    # the one iteration on Kd lowers the loss (an improvement exists: more damping contracts more)
    assert doc["status"] == "improved", doc["status"]
    assert optimized["loss"] < nominal["loss"] and optimized["robustness"] < nominal["robustness"]
    robustness, cost = _reference(HORIZON)
    print(f"arm7 nominal L_lambda: lyap optimize {nominal['robustness']:.10g}, independent {robustness:.10g} "
          f"(rel {abs(nominal['robustness'] / robustness - 1):.1e})")
    assert nominal["robustness"] == pytest.approx(robustness, rel=1e-6)
    assert cost > 1e-3 and nominal["cost"] == pytest.approx(cost, rel=1e-9)

