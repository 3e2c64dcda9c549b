"""MJX robots: models, steps, hardware parameters, C twin (issue 3)."""
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import independent_fd as ref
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


def test_arm_end_effector_matches_mujoco_site():
    """`end_effector` (the task's kinematics), one state and a batch, against MuJoCo's ``ee`` site."""
    arm = systems.get("manipulator")
    params = {"L": np.array([0.8, 0.4]), "m": np.array([0.5, 0.5])}
    model = arm.robot.mj_model_for({**arm.params, **params})
    data = mujoco.MjData(model)
    qs = np.array([[0.3, -1.1], [2.0, 0.5], [-0.7, 2.9]])
    batch = manipulator.end_effector(jnp.asarray(qs), params["L"])
    for q, ee_batch in zip(qs, batch):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(manipulator.end_effector(jnp.asarray(q), params["L"]), data.site("ee").xpos[:2],
                                   atol=1e-12)
        np.testing.assert_allclose(ee_batch, data.site("ee").xpos[:2], atol=1e-12)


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
    """Fused MJX QR over the nominal 2 s: L_λ = -21.24 1/s, the independent reference (test/independent_fd.py)."""
    res = lyapunov.lyapunov_spectrum(arm.step, arm.x0, arm.default_steps, dt=arm.dt,
                                     params=_jparams(arm.params), retract=arm.retract,
                                     difference=arm.difference)
    assert res.n_dropped == 0
    assert res.sum < -5.0
    assert res.sum == pytest.approx(ref.manipulator_robustness(), rel=1e-4)  # autodiff vs centred FD


def _log_volume_loss(arm, n_steps):
    """θ -> Σ_i log|det dΦ(x_i; θ)| over an ``n_steps`` rollout from x0 (per-step units)."""
    def loss(params):
        def body(x, _):
            jac = lyapunov.tangent_jacobian(lambda y: arm.step(y, params), x, arm.retract, arm.difference)
            return arm.step(x, params), jnp.linalg.slogdet(jac)[1]
        _, logdets = jax.lax.scan(body, jnp.asarray(arm.x0), None, length=n_steps)
        return logdets.sum()
    return loss


@pytest.mark.slow  # 47 s of MJX forward-mode compile; the MJX gradient of the loss is checked against central
# differences in test_optimize.py (slow too: on a CPU the default optimiser backend is MuJoCo C)
def test_arm_forward_sensitivity_of_robustness_sum_is_finite(arm):
    """d(Σ log|det dΦ|)/dθ over 100 steps by forward mode (jvp), wrt masses, lengths and gains.

    One compiled jvp serves every direction; its primal output at θ ± ε gives a
    central difference to check against, without a second compilation.
    """
    loss = _log_volume_loss(arm, 100)
    sens = jax.jit(lambda p, t: jax.jvp(loss, (p,), (t,)))
    p = _jparams(arm.params)

    def direction(key, i):
        t = {k: jnp.zeros_like(v) for k, v in p.items()}
        t[key] = t[key].at[i].set(1.0)
        return t

    values = {}
    for key, i in [("m", 0), ("m", 1), ("L", 0), ("Kp", 1), ("Kd", 0), ("Kd", 1), ("Kc", 0)]:
        value, deriv = sens(p, direction(key, i))
        values[key, i] = float(deriv)
        assert np.isfinite(float(value)) and np.isfinite(float(deriv)), (key, i)
    # More damping contracts more (measured d/dKd = -0.2022, -1.0122 per unit gain).
    np.testing.assert_allclose([values["Kd", 0], values["Kd", 1]], [-0.2022, -1.0122], rtol=1e-3)
    eps = 1e-4
    up = float(sens({**p, "m": p["m"].at[1].add(eps)}, direction("m", 1))[0])
    dn = float(sens({**p, "m": p["m"].at[1].add(-eps)}, direction("m", 1))[0])
    assert values["m", 1] == pytest.approx((up - dn) / (2 * eps), rel=1e-5)


@pytest.mark.slow
def test_arm_reverse_gradient_of_robustness_sum_matches_fd(arm):
    """Reverse mode through the same loss; one component against a central difference."""
    loss = _log_volume_loss(arm, 100)
    p = _jparams(arm.params)
    grads = jax.jit(jax.grad(loss))(p)
    for key in ("m", "L", "Kp", "Kd", "Kc"):
        assert np.all(np.isfinite(np.asarray(grads[key]))), key
    eps = 1e-4
    f = jax.jit(loss)
    fd = (float(f({**p, "m": p["m"].at[1].add(eps)})) - float(f({**p, "m": p["m"].at[1].add(-eps)}))) / (2 * eps)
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


# --------------------------------------------------------------------------- contact robots

def _c_rollout(system, n_steps, params=None):
    """States x_1 … x_n (n, state_dim) of the MuJoCo C twin from x0."""
    r = system.robot
    params = system.params if params is None else params
    model = r.mj_model_for(params)
    data = mujoco.MjData(model)
    x, out = system.x0.copy(), []
    for _ in range(n_steps):
        x = r.step_c(model, data, x, params)
        out.append(x)
    return np.array(out)


@pytest.mark.parametrize("name, nq, nv, n_joints, clock", [
    ("spider", 23, 22, 16, False), ("quadruped", 15, 14, 8, True)])
def test_contact_robot_interface(name, nq, nv, n_joints, clock):
    s = systems.get(name)
    r = s.robot
    assert (r.nq, r.nv, r.na, r.nu) == (nq, nv, 0, n_joints)
    assert r.floating_base and r.base_body is not None and r.has_clock == clock
    assert s.tangent_dim == 2 * nv and len(s.state_labels) == 2 * nv
    assert s.state_dim == nq + nv + clock and len(r.joint_names) == n_joints
    hinge_qpos = [r.mj_model.jnt_qposadr[r.mj_model.joint(n).id] for n in r.joint_names]
    assert hinge_qpos == sorted(hinge_qpos)  # names in qpos order
    assert r.hardware_keys == ()


def test_quadruped_params_and_steps():
    s = systems.get("quadruped")
    assert set(s.params) == {"A0", "A1", "F0", "F1", "P0", "P1", "delta", "kp", "kd"}
    assert s.dt == pytest.approx(0.01) and s.robot.substeps == 5 and s.default_steps == 1000
    assert s.robot.joint_names[:2] == ("FL_HFE", "FL_KFE")


def test_tangent_ops_match_mujoco_integrate_and_differentiate():
    """retract/difference equal mj_integratePos/mj_differentiatePos; the clock is left alone."""
    s = systems.get("quadruped")
    r = s.robot
    rng = np.random.default_rng(0)
    x = s.x0.copy()
    x[3:7] = [0.9, 0.1, -0.3, 0.2]
    x[3:7] /= np.linalg.norm(x[3:7])
    x[-1] = 1.25
    delta = rng.normal(size=s.tangent_dim) * 0.3
    y = np.asarray(jax.jit(s.retract)(jnp.asarray(x), jnp.asarray(delta)))
    qpos = x[:r.nq].copy()
    mujoco.mj_integratePos(r.mj_model, qpos, delta[:r.nv], 1.0)
    np.testing.assert_allclose(y[:r.nq], qpos, atol=1e-14)
    np.testing.assert_allclose(y[r.nq:r.nq + r.nv], x[r.nq:r.nq + r.nv] + delta[r.nv:], atol=1e-15)
    assert y[-1] == 1.25
    back = np.asarray(jax.jit(s.difference)(jnp.asarray(y), jnp.asarray(x)))
    np.testing.assert_allclose(back, delta, atol=1e-12)
    dq = np.zeros(r.nv)
    mujoco.mj_differentiatePos(r.mj_model, dq, 1.0, x[:r.nq], y[:r.nq])
    np.testing.assert_allclose(back[:r.nv], dq, atol=1e-12)
    y_t = y.copy()
    y_t[-1] = 7.0
    np.testing.assert_allclose(np.asarray(s.difference(jnp.asarray(y_t), jnp.asarray(x))), delta, atol=1e-12)


def test_quadruped_baseline_gait_crawls_forward():
    """Measured on the C twin: 0.177 m/s along +y between 2 s and 10 s, base at 0.344 m."""
    s = systems.get("quadruped")
    xs = _c_rollout(s, s.default_steps)
    speed = (xs[-1, 1] - xs[199, 1]) / 8.0
    height = xs[200:, 2].mean()
    assert 0.1 < speed < 0.4
    assert speed == pytest.approx(0.177, abs=0.01)
    assert 0.28 < height < 0.4
    assert abs(xs[-1, 0]) < 0.5 * xs[-1, 1]  # mostly straight
    assert xs[-1, -1] == pytest.approx(10.0)  # the clock advanced by dt per step


def test_spider_drops_and_settles():
    s = systems.get("spider")
    xs = _c_rollout(s, s.default_steps)
    z = xs[:, 2]
    assert z[0] < 1.0 and z.min() < 0.3  # it fell and landed
    assert z[-1] == pytest.approx(0.29, abs=0.01)
    assert np.max(np.abs(xs[-1, s.robot.nq:])) < 0.01  # settled (rad/s, m/s)


def test_spider_damping_corner_is_more_robust():
    """Paper's claim on a 1.2 s horizon: high kd / low kp contracts more than low kd / high kp."""
    from lyap_monitor import jacobians
    s = systems.get("spider")
    fd = jacobians.make_jacobian_fn(s, "fd")
    sums = {}
    for kp, kd in [(5.0, 6.0), (150.0, 0.2)]:
        params = {"kp": np.asarray(kp), "kd": np.asarray(kd)}
        states = np.concatenate([s.x0[None], _c_rollout(s, 299, params)])
        res = fd(states, params)
        sums[kp, kd] = lyapunov.log_det_sum(res.jacobians, s.dt)[0]
    assert sums[5.0, 6.0] < sums[150.0, 0.2] < 0


@pytest.mark.parametrize("name", ["spider", "quadruped"])
def test_contact_robot_mjx_step_equals_c_twin(name):
    """One MJX step equals one C step from the same state, along 3 s of the C trajectory.

    Measured max deviation: spider 4e-15, quadruped 1e-13.  Whole trajectories
    agree to 1e-14 for the spider, but the walking quadruped's drift from 1e-13
    at 0.5 s to ~0.02 by 1 s (a contact event amplifies rounding), so the twins
    are compared step by step.
    """
    s = systems.get(name)
    r = s.robot
    xs = _c_rollout(s, 300)
    step = jax.jit(s.step)
    p = _jparams(s.params)
    model = r.mj_model_for(s.params)
    data = mujoco.MjData(model)
    worst = 0.0
    for x in xs[::10]:
        worst = max(worst, float(np.max(np.abs(np.asarray(step(jnp.asarray(x), p)) - r.step_c(model, data, x, s.params)))))
    assert worst < 1e-10
