"""Users' robot models (test/models): every entry point agrees with an independent computation.

The reference (test/independent_fd.py) steps the closed loop with ``mj_step``,
differentiates it by centred finite differences in the tangent space and runs
QR; it shares no code with the package.  The package must match it to 1e-6
relative on L_λ, and each mismatch between a model and a spec must end as one
line with exit status 2.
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

ARM7_POSTURE = [0, 0.2, 0, -2.0, 0, 2.2, 0.8]
ARM7_KP, ARM7_KD = [400, 400, 300, 300, 100, 100, 50], [40, 40, 30, 30, 10, 10, 5]
QUAD_JOINTS = [f"{leg}_{j}" for leg in ("FL", "FR", "RL", "RR") for j in ("hip_abd", "hip_flex", "knee")]
QUAD_POSTURE = [0, 0.8, -1.6] * 4
URDF_POSTURE = [0.2, -0.4, 0.8, 0.1, -0.3, 0.0]
URDF_KP, URDF_KD = [200, 200, 150, 50, 30, 10], [10, 10, 8, 2, 1, 0.3]


def _yaml(path: pathlib.Path, **entries) -> str:
    path.write_text("".join(f"{k}: {json.dumps(v)}\n" for k, v in entries.items()))
    return str(path)


def _pd(kp, kd, posture, qpos_index, dof_index, tau0=0.0):
    kp, kd, posture = (np.asarray(v, float) for v in (kp, kd, posture))

    def torque(qpos, qvel):
        return -kp * (qpos[qpos_index] - posture) - kd * qvel[dof_index] + tau0
    return torque


def _gravity(model, qpos, posture, qpos_index, dof_index):
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    data.qpos[qpos_index] = posture
    mujoco.mj_forward(model, data)
    return data.qfrc_bias[dof_index].copy()


# --- the four closed loops, built here without lyap_monitor -----------------

def servo_arm6(moving: bool = False):
    """The servos hold the keyframe's setpoints; ``moving``: setpoints swept sinusoidally (a recording)."""
    model = mujoco.MjModel.from_xml_path(str(MODELS / "arm6_servo.xml"))
    ctrl = model.key_ctrl[0].copy()
    sweep = 0.4 * np.sin(np.arange(6) + 1.0) if moving else np.zeros(6)
    dt = model.opt.timestep
    return dict(model=model, file="arm6_servo.xml", spec=None, qpos0=model.key_qpos[0], substeps=1,
                ctrl_fn=lambda qpos, qvel, i: ctrl + sweep * np.sin(2 * np.pi * 0.7 * i * dt))


def arm7_gripper(tmp_path):
    model = mujoco.MjModel.from_xml_path(str(MODELS / "arm7_gripper.xml"))
    qpos0 = model.key_qpos[0]
    idx = np.arange(7)
    torque = _pd(ARM7_KP, ARM7_KD, ARM7_POSTURE, idx, idx, _gravity(model, qpos0, ARM7_POSTURE, idx, idx))
    spec = _yaml(tmp_path / "arm7.yaml", joints=[f"joint{k}" for k in range(1, 8)], posture=ARM7_POSTURE,
                 kp=ARM7_KP, kd=ARM7_KD, gravity_compensation=True, substeps=2)
    return dict(model=model, file="arm7_gripper.xml", spec=spec, qpos0=qpos0, substeps=2,
                ctrl_fn=lambda qpos, qvel, i: np.concatenate([torque(qpos, qvel), [128.0]]))


def quad12(tmp_path):
    model = mujoco.MjModel.from_xml_path(str(MODELS / "quad12.xml"))
    torque = _pd([80] * 12, [2] * 12, QUAD_POSTURE, np.arange(7, 19), np.arange(6, 18))
    spec = _yaml(tmp_path / "quad.yaml", joints=QUAD_JOINTS, posture=QUAD_POSTURE, kp=[80] * 12, kd=[2] * 12)
    return dict(model=model, file="quad12.xml", spec=spec, qpos0=model.key_qpos[0], substeps=1,
                ctrl_fn=lambda qpos, qvel, i: torque(qpos, qvel))


def urdf_arm6(tmp_path):
    spec = mujoco.MjSpec.from_file(str(MODELS / "urdf_arm6.urdf"))  # meshes missing: strip them
    for geom in list(spec.geoms):
        if geom.type == mujoco.mjtGeom.mjGEOM_MESH:
            spec.delete(geom)
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    for k in range(1, 7):
        motor = spec.add_actuator()
        motor.target, motor.trntype = f"joint{k}", mujoco.mjtTrn.mjTRN_JOINT
    spec.option.timestep = 0.001
    model = spec.compile()
    idx = np.arange(6)
    torque = _pd(URDF_KP, URDF_KD, URDF_POSTURE, idx, idx, _gravity(model, model.qpos0, URDF_POSTURE, idx, idx))
    yaml_spec = _yaml(tmp_path / "urdf.yaml", joints=[f"joint{k}" for k in range(1, 7)], posture=URDF_POSTURE,
                      kp=URDF_KP, kd=URDF_KD, gravity_compensation=True, timestep=0.001)
    return dict(model=model, file="urdf_arm6.urdf", spec=yaml_spec, qpos0=model.qpos0, substeps=1,
                ctrl_fn=lambda qpos, qvel, i: torque(qpos, qvel))


def _case(name, tmp_path, moving=False):
    return servo_arm6(moving) if name == "servo_arm6" else globals()[name](tmp_path)


CASES = ("servo_arm6", "arm7_gripper", "quad12", "urdf_arm6")


def _json_main(capsys, argv):
    capsys.readouterr()
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("name", CASES)
def test_analyze_matches_independent_fd(name, tmp_path, capsys):
    case = _case(name, tmp_path)
    model, n = case["model"], 200
    argv = ["analyze", "--model", str(MODELS / case["file"]), "--steps", str(n), "--transient", "0",
            "--blocks", "2", "--json"]
    if case["spec"]:
        argv += ["--controller", case["spec"]]
    out = _json_main(capsys, argv)
    states = ref.rollout(model, case["qpos0"], np.zeros(model.nv), np.zeros(model.na), case["ctrl_fn"],
                         case["substeps"], n)
    lam, robustness = ref.qr_spectrum(ref.jacobians(model, states, case["ctrl_fn"], case["substeps"]),
                                      model.opt.timestep * case["substeps"])
    assert out["tangent_dim"] == 2 * model.nv + model.na
    assert out["sum"] == pytest.approx(robustness, rel=1e-6)
    print(f"{name}: L_lambda analyze {out['sum']:.9g} vs independent {robustness:.9g} "
          f"(rel {abs(out['sum'] / robustness - 1):.1e})")
    # single exponents of near-degenerate pairs are not converged after 200 steps; the leading one is
    assert out["exponents"][0] == pytest.approx(lam[0], rel=1e-4, abs=1e-6 * np.abs(lam).max())


# --- lyap bag: a recording made here with the MuJoCo C API -----------------

def _record(path, case, n):
    """Record ``n`` periods of the case's closed loop as JointState (+ Odometry); returns the states.

    Efforts are the actuator forces on the joints (``qfrc_actuator``) at each period's start.
    """
    from lyap_monitor import bag
    model = case["model"]
    data = mujoco.MjData(model)
    states = ref.rollout(model, case["qpos0"], np.zeros(model.nv), np.zeros(model.na), case["ctrl_fn"],
                         case["substeps"], n)
    joints = [j for j in range(model.njnt) if model.jnt_type[j] in (int(mujoco.mjtJoint.mjJNT_HINGE),
                                                                    int(mujoco.mjtJoint.mjJNT_SLIDE))]
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in joints]
    qi, di = model.jnt_qposadr[joints], model.jnt_dofadr[joints]
    free = [j for j in range(model.njnt) if model.jnt_type[j] == int(mujoco.mjtJoint.mjJNT_FREE)]
    dt_ns = round(model.opt.timestep * case["substeps"] * 1e9)
    records = []
    for i, (qpos, qvel, act) in enumerate(states):
        data.qpos[:], data.qvel[:] = qpos, qvel
        data.ctrl[:] = case["ctrl_fn"](qpos, qvel, i)
        mujoco.mj_forward(model, data)
        stamp = (i + 1) * dt_ns
        records.append(("/joint_states", bag.JOINT_STATE, stamp,
                        bag.joint_state_message(stamp, names, qpos[qi], qvel[di], data.qfrc_actuator[di])))
        if free:
            qa, va = model.jnt_qposadr[free[0]], model.jnt_dofadr[free[0]]
            w, x, y, z = qpos[qa + 3:qa + 7]
            rot = np.empty(9)
            mujoco.mju_quat2Mat(rot, qpos[qa + 3:qa + 7])
            linear = rot.reshape(3, 3).T @ qvel[va:va + 3]
            records.append(("/odom", bag.ODOMETRY, stamp,
                            bag.odometry_message(stamp, "trunk", qpos[qa:qa + 3], (x, y, z, w), linear,
                                                 qvel[va + 3:va + 6])))
    bag.write_bag(path, records)
    return states


WINDOW, HOP = 200, 100


@pytest.mark.parametrize("name", CASES)
def test_bag_matches_independent_fd_and_the_model_explains_the_data(name, tmp_path, capsys):
    case = _case(name, tmp_path, moving=True)
    model, n = case["model"], 2 * WINDOW
    states = _record(tmp_path / "run", case, n)
    argv = ["bag", str(tmp_path / "run"), "--model", str(MODELS / case["file"]), "--window", str(WINDOW),
            "--hop", str(HOP), "--transient", "0", "--out", str(tmp_path / "out"), "--json"]
    if case["spec"]:
        argv += ["--controller", case["spec"]]
    out = _json_main(capsys, argv)
    dt = model.opt.timestep * case["substeps"]
    jacs = ref.jacobians(model, states[n - WINDOW:], lambda q, v, i: case["ctrl_fn"](q, v, i + n - WINDOW),
                         case["substeps"])
    robustness = np.mean([np.linalg.slogdet(j)[1] for j in jacs]) / dt
    assert out["windows"] == n // HOP and out["counters"]["accepted"] == n
    assert out["final_robustness"] == pytest.approx(robustness, rel=1e-6)
    assert out["final_model_residual"] < 1e-6
    table = json.loads((tmp_path / "out" / "spectrum.json").read_text())
    assert len(table["model_residual"]) == out["windows"]
    print(f"{name}: L_lambda bag {out['final_robustness']:.9g} vs independent {robustness:.9g} "
          f"(rel {abs(out['final_robustness'] / robustness - 1):.1e}); residual {out['final_model_residual']:.1e}")


# --- every mismatch is one line, exit status 2 ------------------------------

def _error(capsys, argv) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_servo_treated_as_torque_is_an_error_and_the_residual_flags_a_wrong_model(tmp_path, capsys):
    spec = _yaml(tmp_path / "pd.yaml", joints=["shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2",
                                               "wrist_3"], posture=[0.0] * 6, kp=[100.0] * 6, kd=[10.0] * 6)
    err = _error(capsys, ["analyze", "--model", str(MODELS / "arm6_servo.xml"), "--controller", spec])
    assert "'a_shoulder_pan' on PD joint 'shoulder_pan' is a position servo (kp = 2500)" in err
    # the same arm with the servos replaced by motors: a recording of the servo arm is not explained
    motors = mujoco.MjSpec.from_file(str(MODELS / "arm6_servo.xml"))
    for act in motors.actuators:
        act.gaintype, act.biastype = mujoco.mjtGain.mjGAIN_FIXED, mujoco.mjtBias.mjBIAS_NONE
        act.gainprm[0], act.biasprm[:3] = 1.0, 0.0
        act.ctrlrange = [-1e4, 1e4]
    (tmp_path / "motors.xml").write_text(motors.to_xml())
    _record(tmp_path / "run", servo_arm6(moving=True), 2 * WINDOW)
    out = _json_main(capsys, ["bag", str(tmp_path / "run"), "--model", str(tmp_path / "motors.xml"),
                              "--controller", spec, "--window", str(WINDOW), "--hop", str(HOP), "--transient", "0",
                              "--out", str(tmp_path / "out"), "--json"])
    assert out["final_model_residual"] > out["model_residual_threshold"]


def test_implicit_integrator_with_the_mjx_backend_is_an_error(tmp_path, capsys):
    case = arm7_gripper(tmp_path)
    err = _error(capsys, ["analyze", "--model", str(MODELS / case["file"]), "--controller", case["spec"],
                          "--backend", "mjx", "--steps", "10"])
    assert "MJX does not implement mjtIntegrator.mjINT_IMPLICIT; use backend fd" in err
    err = _error(capsys, ["optimize", "--model", str(MODELS / case["file"]), "--controller", case["spec"],
                          "--backend", "mjx", "--iterations", "1", "--horizon-steps", "2", "--no-figures",
                          "--out", str(tmp_path)])
    assert "MJX does not implement mjtIntegrator.mjINT_IMPLICIT" in err and "--backend mujoco" in err


def test_missing_odometry_of_a_floating_base_is_an_error(tmp_path, capsys):
    case = quad12(tmp_path)
    _record(tmp_path / "run", case, 10)
    err = _error(capsys, ["bag", str(tmp_path / "run"), "--model", str(MODELS / case["file"]),
                          "--controller", case["spec"], "--odom", "/base_odom"])
    assert "no topic /base_odom" in err and "floating base (body 'trunk')" in err


def test_urdf_without_actuators_and_without_spec_is_an_error(capsys):
    err = _error(capsys, ["analyze", "--model", str(MODELS / "urdf_arm6.urdf")])
    assert "has no actuators and no controller" in err


@pytest.mark.parametrize("text, fragment", [
    ("joints: [joint1\nkp: [1]\n", "is not valid YAML at line"),
    ("joints: [joint1]\nposture: [0]\nkp: [1]\nkd: [1]\ngains: 3\n", "unknown key 'gains'"),
    ("joints: [nope]\nposture: [0]\nkp: [1]\nkd: [1]\n", "has no joint 'nope'"),
    ("joints: [joint1]\nposture: [0, 1]\nkp: [1]\nkd: [1]\n", "'posture' must be 1 finite numbers"),
])
def test_broken_or_mismatched_spec_is_an_error(tmp_path, capsys, text, fragment):
    (tmp_path / "spec.yaml").write_text(text)
    err = _error(capsys, ["analyze", "--model", str(MODELS / "urdf_arm6.urdf"), "--controller",
                          str(tmp_path / "spec.yaml")])
    assert fragment in err


def test_urdf_meshes_resolve_through_the_ament_index(tmp_path, monkeypatch):
    """With the package installed (a minimal ament prefix here), the meshes are kept as collision geoms."""
    from lyap_monitor.systems import robot_model
    share = tmp_path / "prefix" / "share"
    (share / "ament_index" / "resource_index" / "packages").mkdir(parents=True)
    (share / "ament_index" / "resource_index" / "packages" / "urdf_arm_description").write_text("")
    meshes = share / "urdf_arm_description" / "meshes"
    meshes.mkdir(parents=True)
    vertices = np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]], float)
    for name in ("base_link", *(f"link{k}" for k in range(1, 7))):
        (meshes / f"{name}.stl").write_bytes(_stl(vertices))
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "prefix"))
    loaded = robot_model.load(MODELS / "urdf_arm6.urdf")
    assert loaded.notes == () and loaded.name == "urdf_arm6"
    model = robot_model.compile_spec(loaded)
    assert model.nmesh == 7 and model.ngeom >= 7
    monkeypatch.delenv("AMENT_PREFIX_PATH")
    dropped = robot_model.load(MODELS / "urdf_arm6.urdf")
    assert len(dropped.notes) == 1 and "14 mesh geoms dropped" in dropped.notes[0]


def _stl(vertices) -> bytes:
    """A binary STL of the tetrahedron on ``vertices`` (4, 3)."""
    import struct
    faces = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]
    out = bytearray(80) + struct.pack("<I", len(faces))
    for f in faces:
        out += struct.pack("<3f", 0, 0, 0)
        for v in f:
            out += struct.pack("<3f", *vertices[v])
        out += struct.pack("<H", 0)
    return bytes(out)


@pytest.mark.slow
def test_optimize_nominal_matches_independent_fd(tmp_path, capsys):
    """``lyap optimize --model --backend mjx``: the nominal L_λ (MJX autodiff) and posture cost against the reference.

    (The default CPU backend, MuJoCo C, is checked the same way in test_optimize_user_model.py.)"""
    case, n = urdf_arm6(tmp_path), 20
    doc = _json_main(capsys, ["optimize", "--model", str(MODELS / case["file"]), "--controller", case["spec"],
                              "--iterations", "1", "--horizon-steps", str(n), "--no-figures", "--backend", "mjx",
                              "--out", str(tmp_path / "out"), "--json"])
    model = case["model"]
    states = ref.rollout(model, case["qpos0"], np.zeros(model.nv), np.zeros(0), case["ctrl_fn"], 1, n + 1)
    jacs = ref.jacobians(model, states[:n], case["ctrl_fn"], 1)
    robustness = np.mean([np.linalg.slogdet(j)[1] for j in jacs]) / model.opt.timestep
    cost = np.mean([np.sum((q[:6] - URDF_POSTURE) ** 2) for q, _, _ in states[1:]])
    assert doc["nominal"]["robustness"] == pytest.approx(robustness, rel=1e-6)
    assert doc["nominal"]["cost"] == pytest.approx(cost, rel=1e-9)


def test_prefix_hold_and_ignore_map_messages_onto_the_state(tmp_path):
    """``joint_prefix`` renames, ``hold`` fixes the fingers at their value at rest, ``ignore`` drops names."""
    from lyap_monitor import message_fields, samples
    from lyap_monitor.systems import closed_loop
    spec = _yaml(tmp_path / "arm7.yaml", joints=[f"joint{k}" for k in range(1, 8)], posture=ARM7_POSTURE,
                 kp=ARM7_KP, kd=ARM7_KD, hold={"finger_joint1": 0.03, "finger_joint2": None},
                 ignore=["panda_extra"], joint_prefix="panda_")
    system = closed_loop.load(MODELS / "arm7_gripper.xml", spec)
    layout = message_fields.layout_for(system)
    stream = samples.SampleStream(layout, dt=system.dt, hop=1)
    names = [f"panda_joint{k}" for k in range(7, 0, -1)] + ["panda_extra"]  # reordered, one extra
    q, v = np.linspace(0.1, 0.7, 7), np.linspace(-1, 1, 7)
    block = stream.add_joint_state(0, 0, names, list(q[::-1]) + [9.0], list(v[::-1]) + [9.0])
    x = block.states[0]
    np.testing.assert_array_equal(x[:7], q)
    np.testing.assert_array_equal(x[9:16], v)
    assert (x[7], x[8]) == (0.03, 0.02)  # held: the spec's value, else the keyframe's
    assert np.all(x[16:18] == 0) and x[18] == 128.0  # fingers at rest; the gripper's held ctrl
    assert stream.add_joint_state(0, 10**6, names[:-1] + ["other"], list(q) + [0], list(v) + [0]) is None
    assert stream.counters()["rejected_names"] == 1


def test_published_actuator_efforts_recover_the_servo_setpoints():
    """`message_fields.actuator_efforts` (what a simulator publishes) -> the stream recovers ctrl exactly."""
    from lyap_monitor import message_fields, samples
    from lyap_monitor.systems import closed_loop
    system = closed_loop.load(MODELS / "arm6_servo.xml")
    robot, layout = system.robot, message_fields.layout_for(system)
    data = mujoco.MjData(robot.mj_model)
    stream = samples.SampleStream(layout, dt=system.dt, hop=1)
    rng = np.random.default_rng(1)
    for k in range(5):
        x = robot.pack_state(robot.mj_model.key_qpos[0] + rng.normal(0, 0.3, 6), rng.normal(0, 1, 6),
                             held=rng.normal(0, 1, 6))
        ctrl = robot.ctrl_numpy(x, system.params)
        efforts = message_fields.actuator_efforts(robot.mj_model, data, x, ctrl, layout)
        q, v = message_fields.joint_fields(x, layout)
        block = stream.add_joint_state(0, k * 2_000_000, layout.wire_names, q, v, efforts)
        np.testing.assert_allclose(block.states[0], x, rtol=1e-12, atol=1e-12)


def test_analyze_with_a_recording_reports_whether_the_model_explains_it(tmp_path, capsys):
    """``lyap analyze --model --recording``: the right model explains a recording of it, a heavier one does not."""
    _record(tmp_path / "run", servo_arm6(moving=True), 300)
    heavy = (MODELS / "arm6_servo.xml").read_text()
    for mass in ("4", "3", "2.5"):
        heavy = heavy.replace(f'mass="{mass}"', f'mass="{2 * float(mass):g}"')
    (tmp_path / "heavy.xml").write_text(heavy)
    results = {}
    for label, model in (("right", MODELS / "arm6_servo.xml"), ("heavy", tmp_path / "heavy.xml")):
        capsys.readouterr()
        assert main(["analyze", "--model", str(model), "--steps", "20", "--transient", "0", "--blocks", "2",
                     "--recording", str(tmp_path / "run"), "--json"]) == 0
        captured = capsys.readouterr()
        results[label] = (json.loads(captured.out), captured.err)
    (right, right_err), (heavy, heavy_err) = results["right"], results["heavy"]
    print(f"model_residual: right model {right['model_residual']:.2e}, doubled masses {heavy['model_residual']:.3g} "
          f"({right['model_residual_pairs']} pairs)")
    assert right["model_residual_pairs"] == heavy["model_residual_pairs"] == 299
    # (20 steps also leave lambda1's error bar above its value: that is a warning of its own, not this one)
    assert right["model_residual"] < 1e-6 and "model does not explain" not in right_err
    assert heavy["model_residual"] > heavy["model_residual_threshold"]  # 0.78 measured
    warning = [line for line in heavy_err.splitlines() if "warning: model" in line]
    assert len(warning) == 1 and "model does not explain the data" in warning[0], heavy_err
