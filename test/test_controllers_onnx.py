"""A learned policy from ONNX: an MLP trained here by behaviour cloning, exported with ``onnx.helper``.

The JAX interpreter (`onnx_jax`) must equal onnxruntime to 1e-9 (float64 graph), and the closed
loop's L_λ, the previous action's directions included, must equal an independent centred FD of the
augmented loop whose policy is evaluated by onnxruntime (test/independent_fd.py), to 1e-6 relative.
"""
from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import optax
import pytest

import independent_fd as ref
from lyap_monitor.cli import main

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

MODEL = pathlib.Path(__file__).with_name("models") / "arm3_pid.xml"
JOINTS = ["pan", "lift", "elbow"]
POSTURE = np.array([0.0, -0.2, 0.6])
KP, KD, SCALE = np.array([40.0, 60.0, 30.0]), np.array([3.0, 4.0, 2.0]), 10.0


def _train(seed: int = 0):
    """Weights of a 9-16-16-3 MLP (tanh, sigmoid) cloning ``a = (−kp (q − posture) − kd q̇) / SCALE``."""
    key = jax.random.PRNGKey(seed)
    obs = jax.random.uniform(key, (4096, 9), minval=-1.0, maxval=1.0) * jnp.array([0.5] * 3 + [2.0] * 3 + [1.0] * 3)
    target = (-KP * obs[:, :3] - KD * obs[:, 3:6]) / SCALE
    sizes = [9, 16, 16, 3]
    keys = jax.random.split(key, 3)
    params = [(jax.random.normal(k, (m, n)) / np.sqrt(m), jnp.zeros(n)) for k, m, n in zip(keys, sizes, sizes[1:])]

    def mlp(p, x):
        h = jnp.tanh(x @ p[0][0] + p[0][1])
        h = jax.nn.sigmoid(h @ p[1][0] + p[1][1])
        return h @ p[2][0] + p[2][1]

    opt = optax.adam(1e-2)
    state = opt.init(params)

    @jax.jit
    def update(p, s):
        loss, g = jax.value_and_grad(lambda p: jnp.mean((mlp(p, obs) - target) ** 2))(p)
        u, s = opt.update(g, s)
        return optax.apply_updates(p, u), s, loss

    for _ in range(800):
        params, state, loss = update(params, state)
    return [(np.asarray(w), np.asarray(b)) for w, b in params], float(loss)


def _export(path: pathlib.Path, weights, hidden_op: str = "Sigmoid", n_obs: int = 9) -> str:
    inits, nodes, prev = [], [], "obs"
    for k, (w, b) in enumerate(weights):
        inits += [numpy_helper.from_array(w, f"W{k}"), numpy_helper.from_array(b, f"b{k}")]
        nodes.append(helper.make_node("Gemm", [prev, f"W{k}", f"b{k}"], [f"z{k}"]))
        prev = f"z{k}"
        if k < len(weights) - 1:
            nodes.append(helper.make_node("Tanh" if k == 0 else hidden_op, [prev], [f"h{k}"]))
            prev = f"h{k}"
    nodes.append(helper.make_node("Identity", [prev], ["actions"]))
    graph = helper.make_graph(nodes, "policy", [helper.make_tensor_value_info("obs", TensorProto.DOUBLE, [1, n_obs])],
                              [helper.make_tensor_value_info("actions", TensorProto.DOUBLE, [1, 3])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.save(model, str(path))
    return str(path)


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    weights, loss = _train()
    assert loss < 0.05, loss  # the clone is a stabilising posture controller
    folder = tmp_path_factory.mktemp("policy")
    path = _export(folder / "policy.onnx", weights)
    spec = folder / "policy.yaml"
    spec.write_text(json.dumps({"joints": JOINTS, "posture": POSTURE.tolist(),
                                "policy": {"file": "policy.onnx", "action": "torque", "action_scale": SCALE}}))
    return dict(path=path, spec=str(spec), folder=folder, weights=weights)


def test_jax_interpreter_equals_onnxruntime(policy):
    from lyap_monitor.systems.controllers import onnx_jax
    graph = onnx_jax.load(policy["path"], "test")
    session = ort.InferenceSession(policy["path"], providers=["CPUExecutionProvider"])
    xs = np.random.default_rng(1).normal(0.0, 1.5, (50, 1, 9))
    ours = np.stack([np.asarray(onnx_jax.evaluate(graph, jnp.asarray(x))) for x in xs])
    theirs = np.stack([session.run(None, {"obs": x})[0] for x in xs])
    assert ours.dtype == theirs.dtype == np.float64
    np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=1e-12)


def test_jax_interpreter_ops_equal_onnxruntime(tmp_path):
    """MatMul, Add, Sub, Mul, Div, Neg, Relu, LeakyRelu, Clip (inputs and a Constant), Concat, Gemm (transB)."""
    from lyap_monitor.systems.controllers import onnx_jax
    rng = np.random.default_rng(2)
    arrays = {"W": rng.normal(size=(4, 5)), "b": rng.normal(size=5), "k": rng.normal(size=4), "lo": np.array(-0.5),
              "G": rng.normal(size=(3, 9)), "g": rng.normal(size=3)}
    node = helper.make_node
    nodes = [node("MatMul", ["x", "W"], ["m"]), node("Add", ["m", "b"], ["a"]), node("Relu", ["a"], ["r"]),
             node("Mul", ["x", "k"], ["p"]), node("Sub", ["p", "x"], ["s"]), node("Neg", ["s"], ["n"]),
             node("Constant", [], ["hi"], value=numpy_helper.from_array(np.array(0.7), "hi")),
             node("Clip", ["n", "lo", "hi"], ["c"]), node("Concat", ["r", "c"], ["cat"], axis=1),
             node("Div", ["cat", "b2"], ["d"]), node("LeakyRelu", ["d"], ["l"], alpha=0.1),
             node("Gemm", ["l", "G", "g"], ["y"], transB=1, alpha=0.5, beta=2.0)]
    arrays["b2"] = rng.uniform(1.0, 2.0, size=9)
    graph = helper.make_graph(nodes, "ops", [helper.make_tensor_value_info("x", TensorProto.DOUBLE, [1, 4])],
                              [helper.make_tensor_value_info("y", TensorProto.DOUBLE, [1, 3])],
                              [numpy_helper.from_array(v, k) for k, v in arrays.items()])
    path = str(tmp_path / "ops.onnx")
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    loaded = onnx_jax.load(path, "test")
    session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    for x in rng.normal(0.0, 2.0, (30, 1, 4)):
        np.testing.assert_allclose(np.asarray(onnx_jax.evaluate(loaded, jnp.asarray(x))),
                                   session.run(None, {"x": x})[0], rtol=1e-9, atol=1e-12)


def test_policy_closed_loop_matches_independent_fd(policy, capsys):
    capsys.readouterr()
    assert main(["analyze", "--model", str(MODEL), "--controller", policy["spec"], "--steps", "200",
                 "--transient", "0", "--blocks", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    model = mujoco.MjModel.from_xml_path(str(MODEL))
    session = ort.InferenceSession(policy["path"], providers=["CPUExecutionProvider"])
    gear = model.actuator_gear[:, 0]

    def law(qpos, qvel, prev):
        obs = np.concatenate([qpos - POSTURE, qvel, prev])[None]
        a = session.run(None, {"obs": obs})[0][0]
        return SCALE * a / gear, a

    states = ref.augmented_rollout(model, model.key_qpos[0], law, np.zeros(3), 1, 200)
    lam, robustness = ref.qr_spectrum(ref.augmented_jacobians(model, states, law, 1), model.opt.timestep)
    assert out["tangent_dim"] == 2 * model.nv + 3
    assert out["sum"] == pytest.approx(robustness, rel=1e-6)
    # The two fastest directions (per-step moduli ~1e-3) split between themselves by 0.3 % when the
    # Jacobians differ by 1e-8 (measured: the package's and the reference's, on the same states, through
    # the same QR); the leading seven and their sum (L_λ) are resolved.
    np.testing.assert_allclose(out["exponents"][:7], lam[:7], rtol=1e-4, atol=1e-6 * np.abs(lam).max())


@pytest.mark.parametrize("case, fragment", [
    ("unknown_op", "uses op 'Softsign'"),
    ("size", "observation size mismatch"),
    ("term", "unknown observation term 'base_angular_velocity'"),
])
def test_bad_policy_is_one_line(case, fragment, policy, tmp_path, capsys):
    declared = {"file": "policy.onnx", "action": "torque"}
    if case == "unknown_op":
        _export(tmp_path / "policy.onnx", policy["weights"], hidden_op="Softsign")
    else:
        (tmp_path / "policy.onnx").write_bytes(pathlib.Path(policy["path"]).read_bytes())
        declared["observation"] = (["joint_pos", "joint_vel"] if case == "size"
                                   else ["joint_pos", "joint_vel", "base_angular_velocity"])
    (tmp_path / "spec.yaml").write_text(json.dumps({"joints": JOINTS, "posture": POSTURE.tolist(), "policy": declared}))
    capsys.readouterr()
    assert main(["analyze", "--model", str(MODEL), "--controller", str(tmp_path / "spec.yaml"), "--steps", "5"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err and fragment in err, err


def test_optimize_tunes_the_policy_action_scale(policy, tmp_path, capsys):
    capsys.readouterr()
    assert main(["optimize", "--model", str(MODEL), "--controller", policy["spec"], "--iterations", "2",
                 "--keys", "action_scale", "--horizon-steps", "20", "--backend", "mujoco", "--threads", "1",
                 "--no-figures", "--out", str(tmp_path / "out")]) == 0
    doc = json.loads((tmp_path / "out" / "results.json").read_text())
    assert doc["optimized"]["loss"] <= doc["nominal"]["loss"]
    assert np.isfinite([doc["nominal"]["robustness"], doc["optimized"]["robustness"]]).all()
    assert len(doc["optimized"]["params"]["action_scale"]) == 3


def test_position_actions_drive_the_servo_setpoints(tmp_path):
    """On the servo arm, ``action: position``: ctrl = posture + scale · a at the policy's joints (onnxruntime's a)."""
    from lyap_monitor.systems import closed_loop
    rng = np.random.default_rng(3)
    joints = ["shoulder_pan", "shoulder_lift", "elbow"]
    weights = [(rng.normal(size=(9, 8)) / 3, rng.normal(size=8)), (rng.normal(size=(8, 3)) / 3, rng.normal(size=3))]
    path = _export(tmp_path / "servo.onnx", weights)
    posture = [0.1, -0.3, 0.5]
    (tmp_path / "spec.yaml").write_text(json.dumps({"joints": joints, "posture": posture, "policy": {
        "file": "servo.onnx", "action": "position", "action_scale": [0.2, 0.3, 0.4], "scales": {"joint_vel": 0.5}}}))
    system = closed_loop.load(MODEL.with_name("arm6_servo.xml"), tmp_path / "spec.yaml")
    x = np.array(system.x0)
    robot = system.robot
    x[robot.nq:robot.nq + 3] = [0.3, -0.2, 0.1]
    x[robot.layout.c_slice] = [0.05, -0.1, 0.2]  # the previous action
    ctrl = robot.ctrl_numpy(x, system.params)
    obs = np.concatenate([x[:3] - posture, 0.5 * x[robot.nq:robot.nq + 3], x[robot.layout.c_slice]])[None]
    a = ort.InferenceSession(path, providers=["CPUExecutionProvider"]).run(None, {"obs": obs})[0][0]
    np.testing.assert_allclose(ctrl[:3], np.asarray(posture) + np.array([0.2, 0.3, 0.4]) * a, rtol=1e-12)
    model = robot.mj_model
    np.testing.assert_array_equal(ctrl[3:], model.key_ctrl[0][3:])  # the other servos hold the keyframe
