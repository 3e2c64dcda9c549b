"""MJX robots: models, steps, hardware parameters, C twin (issue 3)."""
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import lyap_monitor  # noqa: F401  (float64)
from lyap_monitor import lyapunov, systems
from lyap_monitor.systems import manipulator, mjx_robot


def _jparams(params):
    return {k: jnp.asarray(v) for k, v in params.items()}


@pytest.fixture(scope="module")
def arm():
    return systems.get("manipulator")


@pytest.fixture(scope="module")
def arm_rollout(arm):
    step = jax.jit(arm.step)
    return step


# --------------------------------------------------------------------------- manipulator

def test_arm_interface(arm):
    r = arm.robot
    assert isinstance(r, mjx_robot.RobotInfo)
    assert arm.dt == pytest.approx(1e-3) and arm.default_steps == 2000
    assert arm.tangent_dim == 4 and arm.state_dim == 4
    assert r.joint_names == ("q1", "q2") and not r.floating_base and r.base_body is None
    assert set(arm.params) == {"L", "m", "Kp", "Kd", "Kc"}
    assert set(r.hardware_keys) == {"L", "m"}
    np.testing.assert_array_equal(r.pack_state([0.1, 0.2], [0.3, 0.4]), [0.1, 0.2, 0.3, 0.4])
    qpos, qvel, t = r.unpack_state(np.array([0.1, 0.2, 0.3, 0.4]))
    np.testing.assert_array_equal(qpos, [0.1, 0.2])
    np.testing.assert_array_equal(qvel, [0.3, 0.4])
    assert t == 0.0


def test_arm_kinematics_round_trip():
    L = jnp.array([0.8, 1.3])
    q = manipulator.inverse_kinematics(jnp.array(manipulator.X_REF), L)
    x_ee, jac = manipulator.forward_kinematics(q, L)
    np.testing.assert_allclose(x_ee, manipulator.X_REF, atol=1e-12)
    assert q[1] >= 0
    np.testing.assert_allclose(jac, jax.jacfwd(lambda qq: manipulator.forward_kinematics(qq, L)[0])(q),
                               atol=1e-12)


def test_arm_controller_is_zero_at_target_posture():
    """At q = q_ref, v = 0 the end effector is at x_ref, so every term vanishes."""
    p = _jparams(manipulator.DEFAULT_PARAMS)
    q_ref = manipulator.inverse_kinematics(jnp.array(manipulator.X_REF), p["L"])
    u = manipulator.controller(jnp.concatenate([q_ref, jnp.zeros(2)]), p)
    np.testing.assert_allclose(u, 0.0, atol=1e-10)


HW = {"L": np.array([0.8, 1.3]), "m": np.array([1.2, 0.3])}


def test_arm_hardware_mapping_equals_compiled_model(arm):
    """apply_hardware writes every field the compiler changes, except the declared unused ones."""
    params = {**arm.params, **HW}
    mapped = manipulator.mjx_model_for(params)
    compiled = mjx.put_model(manipulator.compile_model(params))
    nominal = mjx.put_model(arm.robot.mj_model)
    checked = 0
    for field in dataclasses.fields(mjx.Model):
        name = field.name
        if name.startswith("_") or name in manipulator.UNUSED_DERIVED_FIELDS:
            continue
        a, b = getattr(mapped, name), getattr(compiled, name)
        if not isinstance(b, (np.ndarray, jax.Array)) or np.asarray(b).dtype.kind != "f":
            continue
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-15, err_msg=name)
        checked += not np.allclose(np.asarray(getattr(nominal, name)), np.asarray(b))
    assert checked >= 8  # the edit really changed body_pos, ipos, mass, inertia, geoms, site, ...


def test_arm_step_with_mapped_model_equals_compiled_c_model(arm, arm_rollout):
    """200 steps of the MJX step (traced hardware params) vs MuJoCo C on the compiled model."""
    params = {**arm.params, **HW, "Kp": np.array([30.0, 10.0])}
    r = arm.robot
    model = r.mj_model_for(params)
    data = mujoco.MjData(model)
    x_mjx = jnp.asarray(arm.x0)
    x_c = arm.x0.copy()
    jp = _jparams(params)
    for _ in range(200):
        x_mjx = arm_rollout(x_mjx, jp)
        x_c = r.step_c(model, data, x_c, params)
    assert np.max(np.abs(x_c)) > 0.1  # it moved
    np.testing.assert_allclose(np.asarray(x_mjx), x_c, rtol=0, atol=1e-11)


def test_arm_nominal_robustness_sum_is_negative(arm):
    """L_λ over the nominal 2 s; the value measured when this test was written is -21.24 1/s."""
    res = lyapunov.lyapunov_spectrum(arm.step, arm.x0, arm.default_steps, dt=arm.dt,
                                     params=_jparams(arm.params), retract=arm.retract,
                                     difference=arm.difference)
    assert res.n_dropped == 0
    assert res.sum < -5.0
    assert res.sum == pytest.approx(-21.24, abs=0.05)


def test_arm_gradient_of_robustness_sum_is_finite(arm):
    """Reverse-mode d(Σ log|det dΦ|)/dθ over a 100-step rollout wrt masses and gains."""
    def loss(params):
        def body(x, _):
            jac = lyapunov.tangent_jacobian(lambda y: arm.step(y, params), x, arm.retract, arm.difference)
            return arm.step(x, params), jnp.linalg.slogdet(jac)[1]
        _, logdets = jax.lax.scan(body, jnp.asarray(arm.x0), None, length=100)
        return logdets.sum()

    p = _jparams(arm.params)
    grads = jax.jit(jax.grad(loss))(p)
    for key in ("m", "Kp", "Kd", "Kc", "L"):
        assert np.all(np.isfinite(np.asarray(grads[key]))), key
    # More damping contracts more: d/dKd of the log-volume is negative.
    assert np.all(np.asarray(grads["Kd"]) < 0)
    # Check one component against a central finite difference.
    eps = 1e-4
    up = {**p, "m": p["m"].at[1].add(eps)}
    dn = {**p, "m": p["m"].at[1].add(-eps)}
    fd = (float(jax.jit(loss)(up)) - float(jax.jit(loss)(dn))) / (2 * eps)
    assert float(grads["m"][1]) == pytest.approx(fd, rel=1e-5)


def test_arm_new_params_do_not_retrace(arm):
    traces = []

    def step(x, params):
        traces.append(1)
        return arm.step(x, params)

    f = jax.jit(step)
    x = jnp.asarray(arm.x0)
    f(x, _jparams(arm.params))
    f(x, _jparams({**arm.params, **HW, "Kd": np.array([1.0, 2.0])}))
    assert len(traces) == 1
