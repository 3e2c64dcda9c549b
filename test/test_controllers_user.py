"""A user's own JAX controller named in the spec (``callable``), with state, against an independent computation.

test/controllers/filtered_pd.py is the user's file (a PD on a low-pass filtered velocity, the filter's
memory as controller state); the reference re-implements the same law in numpy and differentiates the
augmented closed loop by centred finite differences (test/independent_fd.py).
"""
from __future__ import annotations

import json
import pathlib
import shutil

import mujoco
import numpy as np
import pytest

import independent_fd as ref
from lyap_monitor.cli import main

HERE = pathlib.Path(__file__).parent
MODEL = HERE / "models" / "arm3_pid.xml"
JOINTS = ["pan", "lift", "elbow"]
OPTIONS = {"posture": [0.0, -0.2, 0.6], "kp": [40.0, 60.0, 30.0], "kd": [3.0, 4.0, 2.0], "a": 0.3}


def _spec(tmp_path: pathlib.Path, ref_: str = "ctl/filtered_pd.py:make") -> str:
    (tmp_path / "ctl").mkdir(exist_ok=True)
    shutil.copy(HERE / "controllers" / "filtered_pd.py", tmp_path / "ctl" / "filtered_pd.py")
    path = tmp_path / "user.yaml"
    path.write_text(json.dumps({"joints": JOINTS, "posture": OPTIONS["posture"], "callable": ref_,
                                "options": OPTIONS}))
    return str(path)


def _law(model):
    gear, kp, kd, a = model.actuator_gear[:, 0], np.array(OPTIONS["kp"]), np.array(OPTIONS["kd"]), OPTIONS["a"]

    def law(qpos, qvel, c):
        c_next = c + a * (qvel - c)
        return (-kp * (qpos - OPTIONS["posture"]) - kd * c_next) / gear, c_next
    return law


def test_user_controller_spectrum_matches_independent_fd(tmp_path, capsys):
    capsys.readouterr()
    assert main(["analyze", "--model", str(MODEL), "--controller", _spec(tmp_path), "--steps", "200",
                 "--transient", "0", "--blocks", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    model = mujoco.MjModel.from_xml_path(str(MODEL))
    states = ref.augmented_rollout(model, model.key_qpos[0], _law(model), np.zeros(3), 1, 200)
    lam, robustness = ref.qr_spectrum(ref.augmented_jacobians(model, states, _law(model), 1), model.opt.timestep)
    assert out["tangent_dim"] == 2 * model.nv + 3
    assert out["sum"] == pytest.approx(robustness, rel=1e-6)
    np.testing.assert_allclose(out["exponents"], lam, rtol=1e-4, atol=1e-6 * np.abs(lam).max())


@pytest.mark.parametrize("ref_, fragment", [
    ("ctl/filtered_pd.py:broken", "raised RuntimeError: calibration file missing"),
    ("ctl/missing.py:make", "missing.py' does not exist"),
    ("ctl/filtered_pd.py:nope", "has no callable 'nope'"),
    ("no_such_module_xyz:make", "cannot load 'no_such_module_xyz'"),
    ("filtered_pd", "must be 'module:function' or 'file.py:function'"),
])
def test_bad_user_controller_is_one_line(ref_, fragment, tmp_path, capsys):
    capsys.readouterr()
    assert main(["analyze", "--model", str(MODEL), "--controller", _spec(tmp_path, ref_), "--steps", "5"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err and fragment in err, err


def test_optimize_tunes_the_user_controllers_parameters(tmp_path, capsys):
    """``lyap optimize`` tunes the callable's declared ``kp``, ``kd`` (its ParamSpecs' bounds): the loss
    improves by more than 2 % (measured: 5.6 %), L_λ not worse, every gain stays inside [0, ∞)."""
    capsys.readouterr()
    assert main(["optimize", "--model", str(MODEL), "--controller", _spec(tmp_path), "--iterations", "3",
                 "--horizon-steps", "30", "--backend", "mujoco", "--threads", "1", "--no-figures",
                 "--out", str(tmp_path / "out")]) == 0
    doc = json.loads((tmp_path / "out" / "results.json").read_text())
    nominal, optimized = doc["nominal"], doc["optimized"]
    assert set(optimized["params"]) == {"kp", "kd"} and nominal["params"]["kp"] == OPTIONS["kp"]
    assert doc["status"] == "improved" and optimized["loss"] < nominal["loss"] - 0.02 * abs(nominal["loss"])
    assert optimized["robustness"] <= nominal["robustness"]
    assert all(v > 0 for key in ("kp", "kd") for v in optimized["params"][key])
    assert optimized["params"]["kd"] != OPTIONS["kd"]
