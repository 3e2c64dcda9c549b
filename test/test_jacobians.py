"""Tangent-space Jacobians: MJX autodiff vs MuJoCo C finite differences (issue 3).

The MJX Jacobians of the contact models (the resting spider, the walking
quadruped: the path ``auto`` takes on an accelerator) compile about a minute each
on 2 cores; they run in the default suite on one or three states.
"""
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import independent_fd as ref
import lyap_monitor  # noqa: F401  (float64, XLA flag)
from lyap_monitor import jacobians, lyapunov, systems
from lyap_monitor.systems import closed_loop

MODELS = pathlib.Path(__file__).parent / "models"


def _rel(a, b):
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def _settled_state(system, n_steps, params=None):
    """State after ``n_steps`` MuJoCo C steps from x0, then velocities zeroed (at rest, |ω| = 0)."""
    r = system.robot
    params = system.params if params is None else params
    model = r.mj_model_for(params)
    data = mujoco.MjData(model)
    x = system.x0.copy()
    for _ in range(n_steps):
        x = r.step_c(model, data, x, params)
    qpos, _, t = r.unpack_state(x)
    return r.pack_state(qpos, np.zeros(r.nv), t)


@pytest.fixture(scope="module")
def arm():
    return systems.get("manipulator")


@pytest.fixture(scope="module")
def arm_states(arm):
    """10 states along the nominal rollout (MuJoCo C twin, no compilation)."""
    return jacobians.c_trajectory(arm, arm.params, 400)[::40]


@pytest.fixture(scope="module")
def arm_mjx(arm):
    """One compiled MJX Jacobian function for the arm, shared (batches of 10 states)."""
    return jacobians.make_jacobian_fn(arm, "mjx")


def test_arm_mjx_equals_centred_fd(arm, arm_states, arm_mjx):
    fd_fn = jacobians.make_jacobian_fn(arm, "fd", centred=True)
    a, b = arm_mjx(arm_states, arm.params), fd_fn(arm_states, arm.params)
    assert a.jacobians.shape == (10, 4, 4) and a.finite.all() and b.finite.all()
    assert _rel(b.jacobians, a.jacobians) < 1e-6  # measured 7e-9
    # Forward differences are first-order: still close, but visibly less so.
    c = jacobians.make_jacobian_fn(arm, "fd", centred=False)(arm_states, arm.params)
    assert 1e-9 < _rel(c.jacobians, a.jacobians) < 1e-4


def test_arm_new_params_do_not_retrace(arm, arm_states, arm_mjx):
    first = arm_mjx(arm_states, arm.params)
    n = arm_mjx.n_traces
    other = arm_mjx(arm_states, {**arm.params, "m": np.array([1.0, 2.0]), "Kd": np.array([9.0, 1.0])})
    assert arm_mjx.n_traces == n == 1
    assert not np.allclose(first.jacobians, other.jacobians)
    fd = jacobians.make_jacobian_fn(arm, "fd")
    nominal = fd(arm_states[:2], arm.params).jacobians
    stiff = {**arm.params, "Kp": np.array([3.0, 4.0])}
    changed = fd(arm_states[:2], stiff).jacobians
    assert fd.n_traces == 1
    # the fd backend keeps the last parameters' JAX copies: a change of values is still a change
    assert not np.allclose(changed, nominal)
    np.testing.assert_array_equal(fd(arm_states[:2], arm.params).jacobians, nominal)
    np.testing.assert_array_equal(changed, jacobians.make_jacobian_fn(arm, "fd")(arm_states[:2], stiff).jacobians)


def test_vmap_and_map_batches_agree(arm, arm_states, arm_mjx):
    assert arm_mjx.batch == "vmap"  # contact-free: vmap even on the CPU
    b = jacobians.make_jacobian_fn(arm, "mjx", batch="map")(arm_states, arm.params)
    np.testing.assert_allclose(arm_mjx(arm_states, arm.params).jacobians, b.jacobians,
                               rtol=1e-12, atol=1e-14)


def test_non_finite_jacobians_are_flagged(arm, arm_states, arm_mjx):
    states = arm_states.copy()
    states[1, 2] = np.nan
    res = arm_mjx(states, arm.params)
    assert res.finite.tolist() == [True, False] + [True] * 8
    assert not np.all(np.isfinite(res.jacobians[1]))
    assert lyapunov.log_det_sum(res.jacobians, arm.dt)[1] == 1  # dropped, not averaged


def test_arm_nominal_robustness_sum_is_negative(arm):
    """FD Jacobians along the 2 s nominal rollout: L_λ = -21.24 1/s, as the independent reference
    (test/independent_fd.py: mj_step, the control law rewritten with MuJoCo's site Jacobian, centred FD)."""
    states = jacobians.c_trajectory(arm, arm.params, arm.default_steps)
    res = jacobians.make_jacobian_fn(arm, "fd")(states, arm.params)
    total, dropped = lyapunov.log_det_sum(res.jacobians, arm.dt)
    assert dropped == 0
    assert total == pytest.approx(ref.manipulator_robustness(), rel=1e-6)  # both -21.2413
    assert total < -20.0


def test_guarded_quaternion_integration_derivative_at_rest():
    """d/dω normalize(q ⊗ exp(ω h)) at ω = 0 is (h/2)·[0; I] for q = 1; MJX's own gives 0
    (docs/design.md#free-joint-at-rest)."""
    from mujoco.mjx._src import math as mjx_math
    from lyap_monitor.systems import mjx_robot
    q, h = jnp.array([1.0, 0.0, 0.0, 0.0]), 0.004
    ours = jax.jit(jax.jacfwd(lambda w: mjx_robot.quat_integrate(q, w, h)))(jnp.zeros(3))
    np.testing.assert_allclose(ours, np.vstack([np.zeros(3), 0.5 * h * np.eye(3)]), atol=1e-15)
    theirs = jax.jit(jax.jacfwd(lambda w: mjx_math.quat_integrate(q, w, h)))(jnp.zeros(3))
    assert np.allclose(theirs, 0.0)  # the upstream behaviour the guard exists for
    w = jnp.array([0.3, -0.2, 0.5])
    np.testing.assert_allclose(jax.jit(mjx_robot.quat_integrate, static_argnums=2)(q, w, h),
                               jax.jit(mjx_math.quat_integrate, static_argnums=2)(q, w, h), atol=1e-15)


def test_auto_backend_is_fd_for_robots_on_a_cpu_and_mjx_where_mjx_runs_on_an_accelerator(monkeypatch):
    """The monitor's default: MuJoCo C FD for robots on a CPU; on an accelerator MJX unless the
    model needs a feature MJX lacks; plain JAX systems always MJX; explicit choices are kept."""
    arm, vdp = systems.get("manipulator"), systems.get("vanderpol")
    implicit = closed_loop.load(MODELS / "arm7_gripper.xml")
    assert jax.default_backend() == "cpu"
    assert [jacobians.resolve_backend(s, "auto") for s in (arm, implicit, vdp)] == ["fd", "fd", "mjx"]
    assert jacobians.make_jacobian_fn(arm, "auto").backend == "fd"
    assert jacobians.resolve_backend(arm, "mjx") == "mjx" and jacobians.resolve_backend(arm, "fd") == "fd"
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert [jacobians.resolve_backend(s, "auto") for s in (arm, implicit, vdp)] == ["mjx", "fd", "mjx"]
    with pytest.raises(ValueError, match="backend must be one of"):
        jacobians.resolve_backend(arm, "jax")


def test_fd_jacobian_of_a_state_mujoco_resets_is_not_finite():
    """MuJoCo C auto-resets a data with a bad qvel (|v| > 1e10) to qpos0 and steps on: that Jacobian
    would be the rest pose's, so it is flagged non-finite; the next finite state is unaffected."""
    arm = systems.get("manipulator")
    states = np.array([[0.3, -0.2, 1e11, 0.0], [0.3, -0.2, 0.5, 0.1]])
    fn = jacobians.make_jacobian_fn(arm, "fd")
    res = fn(states, arm.params)
    assert res.finite.tolist() == [False, True]
    np.testing.assert_array_equal(res.jacobians[1], fn(states[1:], arm.params).jacobians[0])


def test_fd_backend_rejects_plain_systems():
    with pytest.raises(ValueError, match="plain system"):
        jacobians.make_jacobian_fn(systems.get("vanderpol"), "fd")


@pytest.mark.parametrize("name, nv", [("spider", 22), ("quadruped", 14)])
def test_contact_model_fd_jacobian_is_square(name, nv):
    system = systems.get(name)
    assert system.tangent_dim == 2 * nv + system.robot.na
    res = jacobians.make_jacobian_fn(system, "fd")(system.x0[None], system.params)
    assert res.jacobians.shape == (1, 2 * nv, 2 * nv) and res.finite.all()
    _, logdet = np.linalg.slogdet(res.jacobians[0])
    assert np.isfinite(logdet)  # no spurious zero singular value from the quaternion


def test_resting_spider_mjx_equals_fd():
    """At |ω| = 0 exactly MJX's own quaternion autodiff is wrong; our step guards it
    (docs/design.md#free-joint-at-rest)."""
    spider = systems.get("spider")
    x = _settled_state(spider, 400)
    assert np.all(x[spider.robot.nq:] == 0.0)
    a = jacobians.make_jacobian_fn(spider, "mjx")(x[None], spider.params)
    b = jacobians.make_jacobian_fn(spider, "fd", centred=True)(x[None], spider.params)
    assert a.jacobians.shape == (1, 44, 44) and a.finite.all()
    assert _rel(b.jacobians, a.jacobians) < 1e-5  # measured 1.6e-7
    # d(rotation)/d(ω) is far from the zero block an unguarded MJX step gives (about 0.6 h here,
    # contact damping included).
    assert np.all(np.diag(a.jacobians[0][3:6, 22 + 3:22 + 6]) > 0.5 * spider.robot.timestep)


def test_forward_fd_keeps_the_spider_window_sum():
    """Forward differences (the spider's monitor config) vs centred along its fall and settling:
    the window sum L_λ agrees to 1e-6 relative (measured 4e-11), the Jacobians to 1e-3 (measured 4e-4)."""
    spider = systems.get("spider")
    states = jacobians.c_trajectory(spider, spider.params, 300)
    sums, jacs = {}, {}
    for centred in (True, False):
        res = jacobians.make_jacobian_fn(spider, "fd", centred=centred)(states, spider.params)
        jacs[centred] = res.jacobians
        total, dropped = lyapunov.log_det_sum(res.jacobians, spider.dt)
        assert dropped == 0
        sums[centred] = total
    assert sums[False] == pytest.approx(sums[True], rel=1e-6)
    assert sums[True] < 0
    assert 0 < _rel(jacs[False], jacs[True]) < 1e-3


def test_fd_threads_give_the_same_jacobians():
    """FD states split over 3 threads (each its own MjData) equal the one-thread loop exactly."""
    quad = systems.get("quadruped")
    states = jacobians.c_trajectory(quad, quad.params, 40)[5:]
    one = jacobians.make_jacobian_fn(quad, "fd", centred=False)(states, quad.params)
    three = jacobians.make_jacobian_fn(quad, "fd", centred=False, threads=3)(states, quad.params)
    np.testing.assert_array_equal(three.jacobians, one.jacobians)
    assert one.finite.all()
    with pytest.raises(ValueError, match="threads"):
        jacobians.make_jacobian_fn(quad, "fd", threads=0)


def test_quadruped_mjx_equals_fd_while_walking():
    """Measured 2.4e-7 (worst of 3 states, 1.0–1.5 s into the trot)."""
    quad = systems.get("quadruped")
    states = jacobians.c_trajectory(quad, quad.params, 151)[100::25]
    a = jacobians.make_jacobian_fn(quad, "mjx")(states, quad.params)
    b = jacobians.make_jacobian_fn(quad, "fd", centred=True)(states, quad.params)
    assert a.jacobians.shape == (3, 28, 28) and a.finite.all()
    assert _rel(b.jacobians, a.jacobians) < 1e-5
