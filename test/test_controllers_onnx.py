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


BAD_DECLARATIONS = {"size": {"observation": ["joint_pos", "joint_vel"]},
                    "term": {"observation": ["joint_pos", "joint_vel", "base_angular_velocity"]},
                    "tune": {"tune": ["action_scale", "gain"]},
                    "tune_type": {"tune": "last_layer"},
                    "bound": {"tune": ["last_layer"], "last_layer_bound": 1e-3},
                    "bound_alone": {"last_layer_bound": 5.0},
                    "no_layer": {"tune": ["last_layer"]}}


@pytest.mark.parametrize("case, fragment", [
    ("unknown_op", "uses op 'Softsign'"),
    ("size", "observation size mismatch"),
    ("term", "unknown observation term 'base_angular_velocity'"),
    ("tune", "policy 'tune' names unknown parameter 'gain' (tunable: action_scale, last_layer)"),
    ("tune_type", "policy 'tune' must be a list of names"),
    ("bound", "'last_layer_bound' must be a number above the last layer's largest |entry|"),
    ("bound_alone", "'last_layer_bound' needs 'last_layer' in 'tune'"),
    ("no_layer", "tune: last_layer needs a last affine layer with a constant weight and bias"),
])
def test_bad_policy_is_one_line(case, fragment, policy, tmp_path, capsys):
    declared = {"file": "policy.onnx", "action": "torque", **BAD_DECLARATIONS.get(case, {})}
    if case == "unknown_op":
        _export(tmp_path / "policy.onnx", policy["weights"], hidden_op="Softsign")
    elif case == "no_layer":  # the output layer without its bias: MatMul alone
        w = policy["weights"][0][0][:, :3]
        graph = helper.make_graph([helper.make_node("MatMul", ["obs", "W"], ["actions"])], "nobias",
                                  [helper.make_tensor_value_info("obs", TensorProto.DOUBLE, [1, 9])],
                                  [helper.make_tensor_value_info("actions", TensorProto.DOUBLE, [1, 3])],
                                  [numpy_helper.from_array(w, "W")])
        onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(tmp_path / "policy.onnx"))
    else:
        (tmp_path / "policy.onnx").write_bytes(pathlib.Path(policy["path"]).read_bytes())
    (tmp_path / "spec.yaml").write_text(json.dumps({"joints": JOINTS, "posture": POSTURE.tolist(), "policy": declared}))
    capsys.readouterr()
    assert main(["analyze", "--model", str(MODEL), "--controller", str(tmp_path / "spec.yaml"), "--steps", "5"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err and fragment in err, err


def _optimized(spec: str, out: pathlib.Path, *flags: str) -> dict:
    """``lyap optimize`` of the policy arm on MuJoCo C (20 steps); the results.json it wrote."""
    assert main(["optimize", "--model", str(MODEL), "--controller", spec, "--horizon-steps", "20",
                 "--backend", "mujoco", "--threads", "1", "--no-figures", "--out", str(out), *flags]) == 0
    doc = json.loads((out / "results.json").read_text())
    nominal, optimized = doc["nominal"], doc["optimized"]
    # a real improvement (measured: 1 to 2 % of |loss|), and L_λ not worse (w·L_λ dominates this loss)
    assert doc["status"] == "improved" and optimized["loss"] < nominal["loss"] - 0.005 * abs(nominal["loss"])
    assert optimized["robustness"] <= nominal["robustness"]
    return doc


def test_optimize_tunes_the_policy_action_scale(policy, tmp_path, capsys):
    doc = _optimized(policy["spec"], tmp_path / "out", "--iterations", "2", "--keys", "action_scale")
    assert len(doc["optimized"]["params"]["action_scale"]) == 3


@pytest.fixture(scope="module")
def tuned_spec(policy):
    """The policy's spec with ``tune: [action_scale, last_layer]``."""
    spec = policy["folder"] / "tuned.yaml"
    spec.write_text(json.dumps({"joints": JOINTS, "posture": POSTURE.tolist(), "policy": {
        "file": "policy.onnx", "action": "torque", "action_scale": SCALE, "tune": ["action_scale", "last_layer"]}}))
    return str(spec)


def test_last_layer_parameters_and_their_derivative(policy, tuned_spec):
    """``tune: last_layer`` declares the output layer's weight and bias (the exported values, bounds ±2 × the
    largest |entry|); JAX's derivative of ctrl in them and in action_scale equals central differences of
    the same law evaluated by onnxruntime on graphs exported with the perturbed entries (affine in them:
    1e-7 relative)."""
    from lyap_monitor.systems import closed_loop
    system = closed_loop.load(MODEL, tuned_spec)
    (w, b) = policy["weights"][-1]
    np.testing.assert_array_equal(system.params["last_layer_weight"], w)
    np.testing.assert_array_equal(system.params["last_layer_bias"], b)
    bound = 2 * max(np.abs(w).max(), np.abs(b).max())
    for key, shape in (("last_layer_weight", (16, 3)), ("last_layer_bias", (3,)), ("action_scale", (3,))):
        spec = system.param_specs[key]
        assert spec.shape == shape and (spec.lower, spec.upper) == ((-bound, bound) if key != "action_scale"
                                                                    else (0.0, np.inf))
    x = np.array(system.x0)
    x[3:6], x[system.robot.layout.c_slice] = [0.4, -0.3, 0.2], [0.1, -0.2, 0.05]
    params = {k: jnp.asarray(v) for k, v in system.params.items()}
    jac = jax.jacfwd(lambda p: system.robot.controller(jnp.asarray(x), p))(params)
    gear = mujoco.MjModel.from_xml_path(str(MODEL)).actuator_gear[:, 0]
    obs = np.concatenate([x[:3] - POSTURE, x[3:6], x[system.robot.layout.c_slice]])[None]

    def ctrl(weights, scale):
        path = _export(policy["folder"] / "perturbed.onnx", weights)
        a = ort.InferenceSession(path, providers=["CPUExecutionProvider"]).run(None, {"obs": obs})[0][0]
        return scale * a / gear

    h = 1e-3
    for key, index in (("last_layer_weight", 0), ("last_layer_bias", 1)):
        for entry in np.ndindex(policy["weights"][-1][index].shape):
            shifted = []
            for sign in (1, -1):
                layer = [v.copy() for v in policy["weights"][-1]]
                layer[index][entry] += sign * h
                shifted.append(ctrl(policy["weights"][:-1] + [tuple(layer)], SCALE))
            np.testing.assert_allclose(np.asarray(jac[key])[(slice(None),) + entry], (shifted[0] - shifted[1]) / (2 * h),
                                       rtol=1e-7, atol=1e-9)
    for j in range(3):
        step = h * np.eye(3)[j]
        expected = (ctrl(policy["weights"], SCALE + step) - ctrl(policy["weights"], SCALE - step)) / (2 * h)
        np.testing.assert_allclose(np.asarray(jac["action_scale"])[:, j], expected, rtol=1e-7, atol=1e-9)


def test_optimize_tunes_the_policy_last_layer(policy, tuned_spec, tmp_path, capsys):
    """``lyap optimize`` over action_scale and the last layer (54 numbers; the FD gradient's 109 rollouts a
    step); a tuned layer takes a smaller step than the task's default (measured: 0.1 overshoots)."""
    doc = _optimized(tuned_spec, tmp_path / "out", "--iterations", "2", "--learning-rate", "0.01")
    tuned = doc["optimized"]["params"]
    assert set(tuned) == {"action_scale", "last_layer_weight", "last_layer_bias"}
    w, b = policy["weights"][-1]
    bound = 2 * max(np.abs(w).max(), np.abs(b).max())
    assert np.shape(tuned["last_layer_weight"]) == (16, 3) and np.abs(tuned["last_layer_weight"]).max() < bound
    assert np.abs(np.asarray(tuned["last_layer_weight"]) - w).max() > 1e-3  # the layer itself moved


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


@pytest.mark.slow  # 2 min on the 2-core machine: the MJX forward-mode program of the policy loop compiles
def test_mjx_loss_gradient_in_the_last_layer_equals_the_c_gradient(policy, tuned_spec):
    """The optimiser's JAX derivative of the whole loss (MJX, forward mode) in the tuned last layer's bias
    equals the MuJoCo C loss's central differences (an independent path: C rollouts, FD Jacobians), at the
    exported layer and a moved one: loss 1e-9, gradient 1e-3 relative."""
    from lyap_monitor import mujoco_loss, optimize as opt
    from lyap_monitor.systems import closed_loop
    system = closed_loop.load(MODEL, tuned_spec)
    keys, horizon, x0s = ("last_layer_bias",), 10, opt.initial_states(system, 1)
    _, value_and_grad = opt._compiled(system, horizon, keys, "forward")
    c_loss = mujoco_loss.MujocoLoss(system, horizon, x0s, opt.default_weight(system), threads=1, centred=True,
                                    min_log_modulus=opt.MIN_LOG_MODULUS)
    params = {k: np.asarray(v) for k, v in system.params.items()}
    fixed = {k: jnp.asarray(v) for k, v in params.items() if k not in keys}
    to_theta = lambda v: opt.from_unconstrained(system, v)  # noqa: E731
    objective = mujoco_loss.make_objective(c_loss, params, to_theta, mujoco_loss.fd_step(system.task))
    for shift in (0.0, 0.3):
        u = {k: jnp.asarray(v) + shift for k, v in opt.to_unconstrained(system, params, keys).items()}
        loss, _, grad = value_and_grad(u, fixed, jnp.asarray(x0s), opt.default_weight(system))
        c_value, _, c_grad = objective(u)
        assert c_value == pytest.approx(float(loss), rel=1e-9)
        np.testing.assert_allclose(c_grad["last_layer_bias"], np.asarray(grad["last_layer_bias"]), rtol=1e-3)
