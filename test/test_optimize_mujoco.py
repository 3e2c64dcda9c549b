"""Tests of the MuJoCo C backend of the co-optimisation (lyap_monitor.mujoco_loss).

Agreement with the MJX path on the arm (same loss to 1e-6 relative, same
gradient to 1e-3 relative at the same parameters), the backend choice, the
rejection of diverging rollouts, threads, and ``lyap optimize --backend``.
"""
from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

import independent_fd as ref
import lyap_monitor  # noqa: F401  (float64, XLA flags)
from lyap_monitor import mujoco_loss
from lyap_monitor import optimize as opt
from lyap_monitor import systems
from lyap_monitor.cli import main as lyap_main

ARM_HORIZON = 100  # as test_optimize.py, so one process compiles the MJX program once


@pytest.fixture(scope="module")
def arm():
    return systems.get("manipulator")


def _c_loss(system, horizon, x0s, **kw):
    return mujoco_loss.MujocoLoss(system, horizon, x0s, system.task.robustness_weight,
                                  min_log_modulus=opt.MIN_LOG_MODULUS, **kw)


def test_arm_loss_and_gradient_agree_with_mjx(arm):
    """At the nominal and a moved point: C loss = MJX loss to 1e-6 rel., FD gradient = MJX (forward-mode AD) to 1e-3 rel."""
    keys = tuple(sorted(arm.params))
    x0s = opt.initial_states(arm, 2, seed=0)
    _, value_and_grad = opt._compiled(arm, ARM_HORIZON, keys, "forward")
    c_loss = _c_loss(arm, ARM_HORIZON, x0s, threads=2)
    moved = {"L": np.array([0.8, 0.6]), "m": np.array([0.3, 0.7]), "Kp": np.array([40.0, 25.0]),
             "Kd": np.array([8.0, 3.0]), "Kc": np.array([2.0, 0.5])}
    for params in (dict(arm.params), moved):
        u = {k: jnp.asarray(v) for k, v in opt.to_unconstrained(arm, params, keys).items()}
        loss, aux, grad = value_and_grad(u, {}, jnp.asarray(x0s), opt.default_weight(arm))
        objective = mujoco_loss.make_objective(c_loss, params, lambda v: opt.from_unconstrained(arm, v),
                                               mujoco_loss.fd_step(arm.task))
        c_value, c_aux, c_grad = objective(u)
        assert c_value == pytest.approx(float(loss), rel=1e-6)
        assert c_aux["robustness"] == pytest.approx(float(aux["robustness"]), rel=1e-6)
        assert c_aux["cost"] == pytest.approx(float(aux["cost"]), rel=1e-9)
        assert c_aux["n_unresolved"] == int(aux["n_unresolved"]) == 0
        scale = max(float(np.max(np.abs(np.asarray(grad[k])))) for k in keys)
        for key in keys:
            np.testing.assert_allclose(np.asarray(c_grad[key]), np.asarray(grad[key]),
                                       rtol=1e-3, atol=1e-3 * 1e-3 * scale, err_msg=key)


def test_fused_rollout_states_equal_plain_c_steps(arm):
    """mjd_transitionFD leaves the state alone: the loss's states are those of RobotInfo.step_c, bit for bit."""
    quad = systems.get("quadruped")
    for system in (arm, quad):
        c_loss = _c_loss(system, 10, system.x0[None], threads=1)
        model = system.robot.mj_model_for(system.params)
        jparams = {k: jnp.asarray(v) for k, v in system.params.items()}
        states, logdets, unresolved, failed = c_loss.rollouts([model], [jparams], system.x0[None])
        plain = mujoco_loss.simulate(system, system.params, system.x0, 10)
        np.testing.assert_array_equal(states[0], plain[1:])
        assert logdets.shape == (1, 10) and np.all(np.isfinite(logdets)) and not failed[0]


def test_threads_do_not_change_the_result(arm):
    params = [dict(arm.params), {**arm.params, "Kd": np.array([9.0, 2.0])}, {**arm.params, "m": np.array([1.0, 0.2])}]
    x0s = opt.initial_states(arm, 2, seed=1)
    one = _c_loss(arm, 50, x0s, threads=1)(params)
    two = _c_loss(arm, 50, x0s, threads=2)(params)
    assert one == two


def test_lockstep_batch_equals_one_rollout_at_a_time(arm):
    """All rollouts of a call advance together (one batched controller call per step): same as alone."""
    params = [dict(arm.params), {**arm.params, "Kp": np.array([30.0, 12.0])}, {**arm.params, "L": np.array([0.9, 0.5])}]
    x0s = opt.initial_states(arm, 2, seed=3)
    c_loss = _c_loss(arm, 40, x0s, threads=1)
    together = c_loss(params)
    for p, (loss, aux) in zip(params, together):
        (alone, alone_aux), = c_loss([p])
        assert loss == pytest.approx(alone, rel=1e-13)
        assert aux["robustness"] == pytest.approx(alone_aux["robustness"], rel=1e-13)


def test_diverging_rollout_gives_nan_loss_and_is_rejected(arm, tmp_path, monkeypatch):
    """Kd = 200 N·m·s/rad on 10-g masses: explicit Euler blows up; MuJoCo resets the state, the loss is NaN."""
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to MUJOCO_LOG.TXT in the working directory
    ev = opt.evaluate(arm, {"Kd": np.array([200.0, 200.0]), "m": np.array([0.01, 0.01])},
                      horizon_steps=50, backend="mujoco", threads=1)
    assert np.isnan(ev.loss)
    result = opt.optimize(arm, {"Kd": np.array([200.0, 200.0]), "m": np.array([0.01, 0.01])},
                          iterations=2, learning_rate=0.1, horizon_steps=50, backend="mujoco", threads=1)
    assert result.status == "failed: nominal loss not finite"


def test_backend_choice():
    quad, arm, osc = systems.get("quadruped"), systems.get("manipulator"), systems.get("oscillator")
    assert mujoco_loss.resolve_backend(quad, "auto") == "mujoco"  # contacts, JAX on the CPU
    assert mujoco_loss.resolve_backend(arm, "auto") == "mujoco"   # any MuJoCo robot, JAX on the CPU
    assert mujoco_loss.resolve_backend(osc, "auto") == "mjx"
    assert mujoco_loss.resolve_backend(arm, "mujoco") == "mujoco"
    with pytest.raises(systems.ParameterError, match="needs a MuJoCo robot"):
        mujoco_loss.resolve_backend(osc, "mujoco")
    with pytest.raises(systems.ParameterError, match="backend must be one of"):
        mujoco_loss.resolve_backend(arm, "gpu")


def test_the_last_proposal_is_evaluated_by_its_loss_alone(arm):
    """`make_value` is `make_objective` without the gradient; a C run evaluates its last proposal by it.

    With 2 iterations: the nominal point and iteration 1 need gradients (Adam steps from them), the
    last proposal only its loss, so its entry has no gradient norm, and re-evaluating the last
    point with the gradient gives the same loss and aux.
    """
    keys = ("Kd", "Kp")
    x0s = opt.initial_states(arm, 2, seed=0)
    c_loss = _c_loss(arm, 50, x0s, threads=2)
    to_theta = lambda v: opt.from_unconstrained(arm, v)  # noqa: E731
    params = {k: np.asarray(v) for k, v in arm.params.items()}
    objective = mujoco_loss.make_objective(c_loss, params, to_theta, mujoco_loss.fd_step(arm.task))
    value = mujoco_loss.make_value(c_loss, params, to_theta)
    u = {k: jnp.asarray(v) + 0.1 for k, v in opt.to_unconstrained(arm, params, keys).items()}
    full_loss, full_aux, grad = objective(u)
    loss, aux = value(u)
    assert set(grad) == set(keys)
    assert loss == pytest.approx(full_loss, rel=1e-12)
    assert aux["cost"] == pytest.approx(full_aux["cost"], rel=1e-12)
    assert aux["robustness"] == pytest.approx(full_aux["robustness"], rel=1e-12)

    result = opt.optimize(arm, iterations=2, learning_rate=0.1, horizon_steps=50, n_starts=2, keys=keys,
                          backend="mujoco", threads=2)
    h = result.history
    assert [e["grad_norm"] is None for e in h] == [False, False, True]
    assert all(e["accepted"] for e in h)
    last = {k: jnp.asarray(v) for k, v in opt.to_unconstrained(arm, {**params, **h[-1]["params"]}, keys).items()}
    assert objective(last)[0] == pytest.approx(h[-1]["loss"], rel=1e-9)


def test_forward_difference_gradient_uses_k_plus_one_losses(arm):
    """``"forward"``: one loss call of K + 1 sets; g_k = (loss(u + h e_k) − loss(u)) / h, each loss
    re-evaluated alone; it approximates the central gradient to O(h) (h = 1e-4, relative 1e-2 here)."""
    keys = ("Kd", "Kp")
    c_loss = _c_loss(arm, 50, opt.initial_states(arm, 1), threads=2)
    sizes = []
    counted = lambda params_list: sizes.append(len(params_list)) or c_loss(params_list)  # noqa: E731
    to_theta = lambda v: opt.from_unconstrained(arm, v)  # noqa: E731
    params = {k: np.asarray(v) for k, v in arm.params.items()}
    step = mujoco_loss.fd_step(arm.task)
    forward = mujoco_loss.make_objective(counted, params, to_theta, step, "forward")
    central = mujoco_loss.make_objective(counted, params, to_theta, step)
    value = mujoco_loss.make_value(c_loss, params, to_theta)
    u = {k: jnp.asarray(v) + 0.1 for k, v in opt.to_unconstrained(arm, params, keys).items()}
    loss, _, grad = forward(u)
    k = sum(np.size(v) for v in u.values())
    assert sizes == [k + 1]
    assert loss == pytest.approx(value(u)[0], rel=1e-12)
    for key in keys:
        for i in range(np.size(u[key])):
            shifted = {**u, key: u[key].at[i].add(step) if np.ndim(u[key]) else u[key] + step}
            expected = (value(shifted)[0] - loss) / step
            assert np.ravel(grad[key])[i] == pytest.approx(expected, rel=1e-9, abs=1e-12)
    _, _, g_central = central(u)
    assert sizes[-1] == 2 * k + 1
    for key in keys:
        np.testing.assert_allclose(grad[key], g_central[key], rtol=1e-2, atol=1e-6)
    with pytest.raises(systems.ParameterError, match="gradient differences must be one of central, forward"):
        mujoco_loss.make_objective(c_loss, params, to_theta, step, "backward")(u)


def test_forward_differences_on_an_autodiff_gradient_is_one_error(arm):
    with pytest.raises(systems.ParameterError, match="needs a finite-difference gradient"):
        opt.optimize(arm, iterations=1, learning_rate=0.1, horizon_steps=20, backend="mjx",
                     gradient_differences="forward")


def test_fd_step_is_the_gradient_step(arm):
    """``fd_step`` is the h of the C path's gradient: iteration 0's gradient norm equals that of
    `make_objective` at the same h (1e-9), and differs from the default h's (a smoothed gradient)."""
    keys = ("Kd", "Kp")
    horizon = 50
    result = opt.optimize(arm, iterations=0, learning_rate=0.1, horizon_steps=horizon, keys=keys,
                          backend="mujoco", threads=2, fd_step=0.5)
    c_loss = _c_loss(arm, horizon, opt.initial_states(arm, 1), threads=2)
    params = {k: np.asarray(v) for k, v in arm.params.items()}
    to_theta = lambda v: opt.from_unconstrained(arm, v)  # noqa: E731
    u0 = {k: jnp.asarray(v) for k, v in opt.to_unconstrained(arm, params, keys).items()}
    norms = {h: np.sqrt(sum(np.sum(np.asarray(g) ** 2) for g in
                            mujoco_loss.make_objective(c_loss, params, to_theta, h)(u0)[2].values()))
             for h in (0.5, mujoco_loss.fd_step(arm.task))}
    assert result.history[0]["grad_norm"] == pytest.approx(norms[0.5], rel=1e-9)
    assert abs(norms[0.5] / norms[mujoco_loss.EXACT_FD_STEP] - 1) > 1e-3
    assert opt.gradient_fd_step(arm, "mujoco") == mujoco_loss.EXACT_FD_STEP
    assert opt.gradient_fd_step(arm, "mjx") is None  # reverse mode: no step


@pytest.mark.parametrize("kwargs, message", [
    ({"backend": "mujoco", "fd_step": 0.0}, "finite-difference step must be a positive number"),
    ({"backend": "mujoco", "fd_step": float("nan")}, "finite-difference step must be a positive number"),
    ({"backend": "mjx", "fd_step": 0.1}, "fd_step needs a finite-difference gradient"),
])
def test_bad_fd_step_is_one_error(arm, kwargs, message):
    with pytest.raises(systems.ParameterError, match=message):
        opt.optimize(arm, iterations=1, learning_rate=0.1, horizon_steps=20, **kwargs)


def test_arm_short_codesign_on_c_improves(arm):
    result = opt.optimize(arm, iterations=3, learning_rate=0.1, horizon_steps=ARM_HORIZON, n_starts=2,
                          backend="mujoco", threads=2)
    assert result.status == "improved"
    assert all(h["accepted"] for h in result.history)
    for h in result.history:
        for key, value in h["params"].items():
            spec = arm.param_specs[key]
            assert np.all((np.asarray(value) > spec.lower) & (np.asarray(value) < spec.upper))


def test_cli_on_c(arm, tmp_path, capsys):
    """``--backend mujoco`` end to end on the arm (quick: its C rollouts, also the full-horizon re-evaluation),
    with the user's ``--learning-rate``, ``--robustness-weight`` and ``--seed``, and the arm's figures."""
    rc = lyap_main(["optimize", "manipulator", "--iterations", "1", "--horizon-steps", "20", "--backend", "mujoco",
                    "--threads", "2", "--out", str(tmp_path), "--json", "--learning-rate", "0.05",
                    "--robustness-weight", "0.002", "--seed", "3", "--n-starts", "2"])
    assert rc == 0
    saved = json.loads((tmp_path / "results.json").read_text())
    assert json.loads(capsys.readouterr().out) == saved
    assert saved["settings"]["backend"] == "mujoco" and saved["settings"]["threads"] == 2
    assert (saved["settings"]["learning_rate"], saved["settings"]["robustness_weight"], saved["settings"]["seed"]) \
        == (0.05, 0.002, 3)
    for ev in (saved["nominal"], saved["optimized"]):  # the weight given is the weight used
        assert ev["loss"] == pytest.approx(ev["cost"] + 0.002 * ev["robustness"], rel=1e-9)
    # the seed draws the second start: the same seed gives the same nominal loss, another seed another
    again = opt.optimize(arm, iterations=0, learning_rate=0.05, horizon_steps=20, n_starts=2, seed=3,
                         backend="mujoco", threads=2, robustness_weight=0.002)
    other = opt.optimize(arm, iterations=0, learning_rate=0.05, horizon_steps=20, n_starts=2, seed=4,
                         backend="mujoco", threads=2, robustness_weight=0.002)
    assert again.nominal.loss == pytest.approx(saved["nominal"]["loss"], rel=1e-12)
    assert other.nominal.loss != pytest.approx(saved["nominal"]["loss"], rel=1e-6)
    for name in ("cost.png", "state_space.png", "cartesian.png"):  # optimize_figures.arm_figures ran
        png = (tmp_path / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000, name
    assert saved["settings"]["gradient_differences"] == "central"
    assert saved["settings"]["fd_step"] == mujoco_loss.EXACT_FD_STEP  # the arm's gradient is autodiff on MJX
    assert len(saved["history"]) == 2 and np.isfinite(saved["optimized"]["loss"])
    assert saved["full_horizon"]["horizon_steps"] == 2000
    # the full horizon's nominal L_λ: the mean over the two starts (x0 and the one seed 3 draws) of the
    # independent reference (test/independent_fd.py) from each
    starts = opt.initial_states(arm, 2, seed=3)
    expected = np.mean([ref.manipulator_robustness(start=tuple(float(v) for v in x)) for x in starts])
    assert saved["full_horizon"]["nominal"]["robustness"] == pytest.approx(expected, rel=1e-6)


def test_cli_takes_the_quadrupeds_gradient_defaults(tmp_path, capsys):
    """Without flags the quadruped's gradient is its task's (forward differences, h = 0.1): the same first
    gradient as asking for them explicitly, and the settings record them."""
    rc = lyap_main(["optimize", "quadruped", "--iterations", "0", "--horizon-steps", "5", "--backend", "mujoco",
                    "--threads", "2", "--out", str(tmp_path), "--json"])
    assert rc == 0
    saved = json.loads(capsys.readouterr().out)
    for name in ("cost.png", "gait.png"):  # optimize_figures.gait_figure ran (MuJoCo C, the default horizon)
        png = (tmp_path / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000, name
    assert (saved["settings"]["gradient_differences"], saved["settings"]["fd_step"]) == ("forward", 0.1)
    quad = systems.get("quadruped")
    explicit = opt.optimize(quad, iterations=0, learning_rate=0.03, horizon_steps=5, backend="mujoco", threads=2,
                            gradient_differences="forward", fd_step=0.1)
    central = opt.optimize(quad, iterations=0, learning_rate=0.03, horizon_steps=5, backend="mujoco", threads=2,
                           gradient_differences="central", fd_step=0.1)
    assert saved["history"][0]["grad_norm"] == pytest.approx(explicit.history[0]["grad_norm"], rel=1e-12)
    assert saved["history"][0]["grad_norm"] != pytest.approx(central.history[0]["grad_norm"], rel=1e-6)


@pytest.mark.parametrize("flags, message", [
    (["--backend", "mujoco", "--fd-step", "-0.1"], "finite-difference step must be a positive number"),
    (["--backend", "mjx", "--fd-step", "0.1"], "--fd-step needs a finite-difference gradient"),
    (["--backend", "mjx", "--gradient-differences", "forward"], "--gradient-differences forward needs a"),
])
def test_cli_rejects_a_bad_gradient_setting_before_any_work(tmp_path, capsys, flags, message):
    assert lyap_main(["optimize", "manipulator", *flags, "--iterations", "1", "--horizon-steps", "20",
                      "--out", str(tmp_path), "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_cli_rejects_mujoco_backend_for_plain_system(tmp_path, capsys):
    assert lyap_main(["optimize", "oscillator", "--backend", "mujoco", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "needs a MuJoCo robot" in err and len(err.strip().splitlines()) == 1
