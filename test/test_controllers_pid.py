"""A ros2_control-style PID (its integral in the closed loop's state) against an independent computation.

The reference (test/independent_fd.py, ``augmented_*``) implements the PID of
control_toolbox here in numpy, steps the arm with ``mj_step``, differentiates
the augmented closed loop (qpos, qvel, i_term) by centred finite differences
in the tangent space and runs QR; it shares no code with the package.  Both
Jacobian backends must match it to 1e-6 relative on L_λ, the integral's
extra exponents included.
"""
from __future__ import annotations

import json
import pathlib

import mujoco
import numpy as np
import pytest

import independent_fd as ref
from lyap_monitor.cli import main

MODELS = pathlib.Path(__file__).with_name("models")
JOINTS = ["pan", "lift", "elbow"]
POSTURE = [0.0, -0.2, 0.6]
GAINS = {"pan": {"p": 40.0, "i": 30.0, "d": 3.0, "i_clamp_max": 50.0, "i_clamp_min": -50.0},
         "lift": {"p": 60.0, "i": 80.0, "d": 4.0, "i_clamp_max": 50.0, "i_clamp_min": -50.0},
         "elbow": {"p": 30.0, "i": 40.0, "d": 2.0}}
SUBSTEPS = 2


def _spec(path: pathlib.Path, gains=GAINS, **extra) -> str:
    path.write_text(json.dumps({"joints": JOINTS, "posture": POSTURE, "gains": gains, "substeps": SUBSTEPS,
                                **extra}))
    return str(path)


def _pid_law(model, gains=GAINS):
    """control_toolbox's PID, once per period: i_term <- clamp(i_term + dt i e), tau = p e + i_term + d e_dot."""
    dt = model.opt.timestep * SUBSTEPS
    p, i, d = (np.array([gains[j][k] for j in JOINTS]) for k in "pid")
    hi = np.array([gains[j].get("i_clamp_max", np.inf) for j in JOINTS])
    lo = np.array([gains[j].get("i_clamp_min", -np.inf) for j in JOINTS])
    gear = model.actuator_gear[:, 0]

    def law(qpos, qvel, c):
        e = np.asarray(POSTURE) - qpos
        i_term = np.clip(c + dt * i * e, lo, hi)
        return (p * e + i_term - d * qvel) / gear, i_term
    return law


@pytest.fixture(scope="module")
def reference():
    model = mujoco.MjModel.from_xml_path(str(MODELS / "arm3_pid.xml"))
    states = ref.augmented_rollout(model, model.key_qpos[0], _pid_law(model), np.zeros(3), SUBSTEPS, 200)
    jacs = ref.augmented_jacobians(model, states, _pid_law(model), SUBSTEPS)
    lam, robustness = ref.qr_spectrum(jacs, model.opt.timestep * SUBSTEPS)
    return dict(model=model, states=states, lam=lam, robustness=robustness)


@pytest.mark.parametrize("backend", ["fd", "mjx"])
def test_pid_spectrum_matches_independent_fd(backend, reference, tmp_path, capsys):
    argv = ["analyze", "--model", str(MODELS / "arm3_pid.xml"), "--controller", _spec(tmp_path / "pid.yaml"),
            "--steps", "200", "--transient", "0", "--blocks", "2", "--backend", backend, "--json"]
    capsys.readouterr()
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    model = reference["model"]
    assert out["tangent_dim"] == 2 * model.nv + 3
    assert out["sum"] == pytest.approx(reference["robustness"], rel=1e-6)
    lam = reference["lam"]
    print(f"{backend}: L_lambda {out['sum']:.9g} vs independent {reference['robustness']:.9g}; "
          f"exponents {np.round(out['exponents'], 4)} vs {np.round(lam, 4)}")
    np.testing.assert_allclose(out["exponents"], lam, rtol=1e-4, atol=1e-6 * np.abs(lam).max())


def test_pid_state_is_stepped_as_control_toolbox_does(reference, tmp_path):
    """The integral (MuJoCo C twin and MJX step alike) follows the reference, clamp included."""
    from lyap_monitor import jacobians
    from lyap_monitor.systems import closed_loop
    clamped = {**GAINS, "lift": {**GAINS["lift"], "i_clamp_max": 0.3, "i_clamp_min": -0.3}}
    system = closed_loop.load(MODELS / "arm3_pid.xml", _spec(tmp_path / "pid.yaml", gains=clamped))
    assert system.robot.layout.nc == 3 and system.state_labels[-3:] == tuple(f"dc:i_term:{j}" for j in JOINTS)
    c_states = jacobians.c_trajectory(system, system.params, 100)
    model = reference["model"]
    states = ref.augmented_rollout(model, model.key_qpos[0], _pid_law(model, clamped), np.zeros(3), SUBSTEPS, 100)
    expected = np.stack([np.concatenate([q, v, c]) for q, v, _, c in states])
    np.testing.assert_allclose(c_states, expected, rtol=0, atol=1e-12)
    assert np.max(np.abs(expected[:, -2])) == pytest.approx(0.3)  # the lift integral saturates
    mjx_states, _ = jacobians.trajectory(system, system.params, system.x0, 100)
    np.testing.assert_allclose(mjx_states, expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("gains, fragment", [
    ({"pan": {"p": 1.0}, "lift": {"p": 1.0}}, "missing gains of joint 'elbow' (gains.elbow.p is required)"),
    ({"pan": {"i": 1.0}, "lift": {"p": 1.0}, "elbow": {"p": 1.0}}, "missing gain gains.pan.p"),
    ({"pan": {"p": 1.0, "kp": 2}, "lift": {"p": 1.0}, "elbow": {"p": 1.0}}, "unknown gain gains.pan.kp"),
    ({"pan": {"p": -1.0}, "lift": {"p": 1.0}, "elbow": {"p": 1.0}}, "gains.pan.p must be finite and >= 0"),
    ({"pan": {"p": 1.0}, "lift": {"p": 1.0}, "elbow": {"p": 1.0}, "wrist": {"p": 1}}, "'gains' names 'wrist'"),
])
def test_bad_pid_gains_are_one_line_errors(gains, fragment, tmp_path, capsys):
    capsys.readouterr()
    argv = ["analyze", "--model", str(MODELS / "arm3_pid.xml"), "--controller",
            _spec(tmp_path / "pid.yaml", gains=gains), "--steps", "5"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err and fragment in err, err


def test_optimize_pid_gains(reference, tmp_path, capsys):
    """``lyap optimize --model … --controller pid.yaml`` tunes Kp, Ki, Kd; its nominal L_λ and cost are the
    reference's (first HORIZON periods), and it improves: the loss by more than 10 % (measured: 78 %),
    L_λ not worse (measured: −132.7 → −165.4 1/s)."""
    horizon = 30
    capsys.readouterr()
    assert main(["optimize", "--model", str(MODELS / "arm3_pid.xml"), "--controller", _spec(tmp_path / "pid.yaml"),
                 "--iterations", "2", "--keys", "Kp,Ki,Kd", "--horizon-steps", str(horizon), "--backend", "mujoco",
                 "--fd-differences", "centred", "--threads", "1", "--no-figures", "--out", str(tmp_path / "out")]) == 0
    doc = json.loads((tmp_path / "out" / "results.json").read_text())
    nominal, optimized = doc["nominal"], doc["optimized"]
    model = reference["model"]
    jacs = ref.augmented_jacobians(model, reference["states"][:horizon], _pid_law(model), SUBSTEPS)
    robustness = np.mean([np.linalg.slogdet(j)[1] for j in jacs]) / (model.opt.timestep * SUBSTEPS)
    cost = np.mean([np.sum((q - POSTURE) ** 2) for q, _, _, _ in reference["states"][1:horizon + 1]])
    assert nominal["robustness"] == pytest.approx(robustness, rel=1e-6)
    assert nominal["cost"] == pytest.approx(cost, rel=1e-9)
    assert set(doc["optimized"]["params"]) == {"Kp", "Ki", "Kd"}
    assert doc["status"] == "improved" and optimized["loss"] < nominal["loss"] - 0.1 * abs(nominal["loss"])
    assert optimized["robustness"] <= nominal["robustness"]
