"""Tests of lyap_monitor.optimize and ``lyap optimize``.

The loop's behaviour (descent, feasibility, rejection, reproducibility) is
tested on the damped oscillator, whose L_λ is exact (−2ζω per second); the
gradient against finite differences on a short manipulator rollout.
"""
from __future__ import annotations

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest

import lyap_monitor  # noqa: F401  (float64, XLA flags)
from lyap_monitor import box_map, descent
from lyap_monitor import optimize as opt
from lyap_monitor import systems
from lyap_monitor.cli import main as lyap_main

OSC_HORIZON = 200


@pytest.fixture(scope="module")
def osc():
    return systems.get("oscillator")


def _within_bounds(system, params):
    for key, value in params.items():
        spec = system.param_specs[key]
        value = np.asarray(value)
        if np.any(value <= spec.lower) or np.any(value >= spec.upper):
            return False
    return True


# --------------------------------------------------------------------------- box map

def test_box_map_round_trip_and_strict_bounds(osc):
    params = {"omega": np.array(3.0), "zeta": np.array(0.2)}
    u = box_map.to_unconstrained(osc, params, ["omega", "zeta"])
    back = box_map.from_unconstrained(osc, {k: jnp.asarray(v) for k, v in u.items()})
    for key in params:
        np.testing.assert_allclose(back[key], params[key], rtol=1e-12)
    extreme = box_map.from_unconstrained(osc, {"omega": jnp.array(-50.0), "zeta": jnp.array(50.0)})
    assert 0.0 < float(extreme["omega"]) < 1e-15 * 1e3 + 1e-12
    assert float(extreme["zeta"]) <= 0.999


# --------------------------------------------------------------------------- loss terms

def test_oscillator_robustness_is_exact(osc):
    """L_λ over any rollout of the linear oscillator is exactly −2ζω per second."""
    ev = opt.evaluate(osc, {"omega": 3.0, "zeta": 0.25}, horizon_steps=OSC_HORIZON)
    assert ev.robustness == pytest.approx(-2 * 0.25 * 3.0, rel=1e-10)
    assert ev.robustness_per_step == pytest.approx(-2 * 0.25 * 3.0 * osc.dt, rel=1e-10)
    assert ev.loss == pytest.approx(ev.cost + opt.default_weight(osc) * ev.robustness, rel=1e-12)
    # The cost is mean |x_i|² over x_1..x_N of the exact flow.
    states = opt.simulate(osc, ev.params, np.asarray(osc.x0)[None], OSC_HORIZON)[0]
    assert ev.cost == pytest.approx(np.mean(np.sum(states[1:] ** 2, axis=1)), rel=1e-12)


def test_resolution_check(osc):
    """Modes faster than one step (|μ| < 1/e) or with fewer than 4 steps per period are flagged."""
    assert opt.evaluate(osc, horizon_steps=OSC_HORIZON).n_unresolved == 0
    # ω dt = 2 > π/2: the flow map's eigenvalues have Re μ < 0 at every step.
    assert opt.evaluate(osc, {"omega": 200.0}, horizon_steps=OSC_HORIZON).n_unresolved == OSC_HORIZON
    # ζω dt = 1.35 > 1 (overdamped part of the spectrum too fast), |μ| < 1/e.
    assert opt.evaluate(osc, {"omega": 150.0, "zeta": 0.9},
                        horizon_steps=OSC_HORIZON).n_unresolved == OSC_HORIZON
    result = opt.optimize(osc, {"omega": 200.0}, iterations=2, learning_rate=0.1,
                          horizon_steps=OSC_HORIZON, n_starts=3, seed=1)
    assert result.status == f"failed: nominal rollout has {3 * OSC_HORIZON} unresolved steps"


def test_initial_states_seeded(osc):
    a = opt.initial_states(osc, 4, seed=3)
    b = opt.initial_states(osc, 4, seed=3)
    c = opt.initial_states(osc, 4, seed=4)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[0], osc.x0)
    assert not np.allclose(a[1:], c[1:])
    assert np.all(np.abs(a - osc.x0) <= 0.5)


# --------------------------------------------------------------------------- the loop

def _run_osc(osc, **kw):
    args = dict(iterations=8, learning_rate=0.1, horizon_steps=OSC_HORIZON, n_starts=3, seed=1)
    args.update(kw)
    return opt.optimize(osc, **args)


def test_short_optimisation_lowers_loss_and_stays_feasible(osc):
    seen = []
    result = _run_osc(osc, callback=seen.append)
    assert result.status == "improved"
    assert result.optimized.loss < result.nominal.loss - 0.1
    assert seen == result.history and len(seen) == 9
    assert all(h["accepted"] for h in result.history)
    assert result.optimized.loss == min(h["loss"] for h in result.history)
    for h in result.history:
        assert _within_bounds(osc, h["params"])
    assert _within_bounds(osc, result.optimized.params)
    # The optimized Evaluation is consistent with a fresh evaluation of its parameters.
    x0s = opt.initial_states(osc, 3, seed=1)
    fresh = opt.evaluate(osc, result.optimized.params, horizon_steps=OSC_HORIZON, x0s=x0s)
    assert fresh.loss == pytest.approx(result.optimized.loss, rel=1e-9)


def test_smoothed_fd_gradient_close_to_exact(osc):
    """gradient="fd" (central differences, step 0.05 in u) vs reverse mode at the same point: within 3 % (O(h²) truncation)."""
    keys = ("omega", "zeta")
    u0 = {k: jnp.asarray(v) for k, v in box_map.to_unconstrained(osc, osc.params, keys).items()}
    x0s = jnp.asarray(opt.initial_states(osc, 3, seed=1))
    out = {mode: opt._compiled(osc, OSC_HORIZON, keys, mode)[1](u0, {}, x0s, 0.1)
           for mode in ("fd", "reverse")}
    assert float(out["fd"][0]) == pytest.approx(float(out["reverse"][0]), rel=1e-12)
    for key in keys:
        assert float(out["fd"][2][key]) == pytest.approx(float(out["reverse"][2][key]), rel=3e-2)
    result = _run_osc(osc, iterations=3, gradient="fd")
    assert result.optimized.loss < result.nominal.loss


def test_forward_difference_fd_gradient_on_mjx(osc):
    """gradient="fd" with forward differences: g_k = (loss(u + h e_k) − loss(u)) / h from K + 1 losses,
    each checked against the central program's loss at the shifted point (to 1e-9); an autodiff gradient
    with forward differences is one error."""
    keys = ("omega", "zeta")
    h = osc.task.fd_step
    u0 = {k: jnp.asarray(v) for k, v in box_map.to_unconstrained(osc, osc.params, keys).items()}
    x0s = jnp.asarray(opt.initial_states(osc, 3, seed=1))
    forward = opt._compiled(osc, OSC_HORIZON, keys, "fd", "forward")[1]
    central = opt._compiled(osc, OSC_HORIZON, keys, "fd")[1]
    loss, _, grad = forward(u0, {}, x0s, 0.1)
    assert float(loss) == pytest.approx(float(central(u0, {}, x0s, 0.1)[0]), rel=1e-12)
    for key in keys:
        shifted = {**u0, key: u0[key] + h}
        expected = (float(central(shifted, {}, x0s, 0.1)[0]) - float(loss)) / h
        assert float(grad[key]) == pytest.approx(expected, rel=1e-9)
    result = _run_osc(osc, iterations=3, gradient="fd", gradient_differences="forward")
    assert result.optimized.loss < result.nominal.loss
    with pytest.raises(systems.ParameterError, match="needs a finite-difference gradient"):
        _run_osc(osc, iterations=1, gradient_differences="forward")  # the oscillator's task: reverse mode


def test_only_selected_keys_move(osc):
    result = _run_osc(osc, keys=["zeta"], iterations=3)
    assert float(result.optimized.params["omega"]) == 2.0
    assert float(result.optimized.params["zeta"]) != pytest.approx(0.1, abs=1e-6)


def test_seeded_runs_are_reproducible(osc):
    a = _run_osc(osc, seed=5)
    b = _run_osc(osc, seed=5)
    c = _run_osc(osc, seed=6)
    assert a.history == b.history
    assert a.history != c.history


def _inject(at_call: int, what: str):
    """Wrap an objective so that its ``at_call``-th call returns a NaN loss or gradient."""
    def wrap(objective):
        calls = []

        def wrapped(u):
            calls.append(1)
            loss, aux, grad = objective(u)
            if len(calls) == at_call:
                if what == "grad":
                    grad = {k: v * jnp.nan for k, v in grad.items()}
                else:
                    loss = loss * jnp.nan
            return loss, aux, grad
        return wrapped
    return wrap


@pytest.mark.parametrize("what", ["grad", "loss"])
def test_non_finite_step_is_rejected_and_not_applied(osc, what):
    result = _run_osc(osc, iterations=5, wrap_objective=_inject(3, what))  # call 3 = iteration 2
    h = result.history
    assert [e["accepted"] for e in h] == [True, True, False, True, True, True]
    assert h[2]["reason"] == f"rejected: {'gradient' if what == 'grad' else 'loss'} not finite"
    # Nothing was applied: the next proposal starts from iteration 1's point with
    # Adam's unchanged update halved, u3 - u1 = (u2 - u1) / 2 in the box-mapped space.
    u = [box_map.to_unconstrained(osc, h[i]["params"], ["omega", "zeta"]) for i in (1, 2, 3)]
    for key in ("omega", "zeta"):
        np.testing.assert_allclose(u[2][key] - u[0][key], 0.5 * (u[1][key] - u[0][key]), rtol=1e-7)
    assert np.isfinite(result.optimized.loss) and result.status == "improved"


def test_descend_evaluates_the_last_proposal_by_value_alone():
    """On f(u) = |u - 1|²: the objective serves the nominal point and all proposals but the last, which
    ``value`` evaluates (no gradient: grad_norm None); a non-finite ``value`` loss rejects it."""
    calls = {"objective": 0, "value": 0}

    def objective(u):
        calls["objective"] += 1
        r = u["x"] - 1.0
        return float(np.sum(r ** 2)), {"cost": float(np.sum(r ** 2)), "robustness": 0.0}, {"x": 2.0 * r}

    def value(u):
        calls["value"] += 1
        return objective(u)[:2]

    out = descent.descend(objective, {"x": np.zeros(2)}, iterations=4, learning_rate=0.1, value=value)
    assert calls == {"objective": 4 + 1, "value": 1}  # value's own objective call included
    assert [h["grad_norm"] is None for h in out.history] == [False, False, False, False, True]
    assert all(h["accepted"] for h in out.history) and out.best_loss < out.start_loss

    nan_value = lambda u: (float("nan"), {"cost": float("nan"), "robustness": 0.0})  # noqa: E731
    out = descent.descend(objective, {"x": np.zeros(2)}, iterations=2, learning_rate=0.1, value=nan_value)
    assert [h["reason"] for h in out.history] == ["nominal", "accepted", "rejected: loss not finite"]


def test_non_finite_nominal_fails_cleanly(osc):
    result = _run_osc(osc, iterations=3, wrap_objective=_inject(1, "loss"))
    assert result.status == "failed: nominal loss not finite"
    assert len(result.history) == 1 and not result.history[0]["accepted"]


def test_should_stop_ends_early(osc):
    result = _run_osc(osc, iterations=10, should_stop=lambda: True)
    assert len(result.history) == 1


def test_tasks_live_with_their_systems(osc):
    assert systems.task_names() == ["manipulator", "oscillator", "quadruped", "spider", "vanderpol"]
    for name in systems.task_names():
        system = systems.get(name)
        assert system.task.start_spread.shape == (system.tangent_dim,)
        assert opt.default_weight(system) == system.task.robustness_weight > 0
    # identity equality and hash: compile caches keyed on a system never mix two systems
    twin = dataclasses.replace(osc)
    assert twin != osc and twin == twin and len({osc, twin, osc}) == 2


def test_bad_arguments(osc):
    with pytest.raises(systems.ParameterError, match="keys"):
        opt.optimize(osc, iterations=1, learning_rate=0.1, keys=["nope"], horizon_steps=10)
    with pytest.raises(opt.NoTaskError, match="no optimisation task for system 'lorenz'; systems with one: "
                                            "manipulator, oscillator, quadruped, spider, vanderpol"):
        opt.evaluate(systems.get("lorenz"))


# --------------------------------------------------------------------------- CLI

def test_cli_writes_results(osc, tmp_path, capsys):
    rc = lyap_main(["optimize", "oscillator", "--iterations", "3", "--horizon-steps", str(OSC_HORIZON),
                    "--out", str(tmp_path), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert out == saved
    for key in ("nominal", "optimized", "robustness_per_step", "history"):
        assert key in saved
    assert saved["nominal"]["robustness"] == pytest.approx(-0.4, rel=1e-9)
    assert saved["robustness_per_step"]["nominal"] == pytest.approx(-0.4 * osc.dt, rel=1e-9)
    assert len(saved["history"]) == 4
    assert (tmp_path / "cost.png").stat().st_size > 1000


def test_cli_rejects_system_without_task(tmp_path, capsys):
    assert lyap_main(["optimize", "lorenz", "--out", str(tmp_path)]) == 2
    assert "no optimisation task" in capsys.readouterr().err


# --------------------------------------------------------------------------- manipulator

ARM_HORIZON = 100


@pytest.fixture(scope="module")
def arm():
    return systems.get("manipulator")


@pytest.mark.parametrize("mode", [
    "reverse",  # the arm's own gradient, the hand-written adjoint: 25-50 s of compile on 2 cores
    "forward",  # 73-108 s of compile on 2 cores, shared with the other forward-mode tests of the session
])
def test_arm_gradient_matches_central_differences(arm, mode):
    """d loss / d u (all 10 box-mapped parameters, 100 steps, two starts) vs central differences.

    Relative error ≤ 1e-5 (h = 1e-5: truncation and rounding both below 1e-7
    of these derivatives).  The MJX path; on a CPU the default backend is MuJoCo C.
    """
    keys = tuple(sorted(arm.params))
    _, value_and_grad = opt._compiled(arm, ARM_HORIZON, keys, mode)
    x0s = jnp.asarray(opt.initial_states(arm, 2, seed=0))
    u0 = {k: jnp.asarray(v) for k, v in box_map.to_unconstrained(arm, arm.params, keys).items()}
    weight = opt.default_weight(arm)
    loss, aux, grad = value_and_grad(u0, {}, x0s, weight)
    assert np.isfinite(float(loss)) and float(aux["robustness"]) < 0
    h = 1e-5
    for key in keys:
        for j in range(2):
            shifted = [{k: v.at[j].add(s * h) if k == key else v for k, v in u0.items()} for s in (1, -1)]
            plus, minus = (float(value_and_grad(u, {}, x0s, weight)[0]) for u in shifted)
            fd = (plus - minus) / (2 * h)
            g = float(grad[key][j])
            assert abs(g - fd) <= 1e-5 * max(abs(g), 1e-3), (key, j, g, fd)


def test_arm_short_codesign_improves_and_stays_feasible(arm):
    result = opt.optimize(arm, iterations=3, learning_rate=0.1, horizon_steps=ARM_HORIZON,
                          n_starts=2, gradient="forward")
    assert result.status == "improved"
    assert result.optimized.loss < result.nominal.loss
    assert all(h["accepted"] for h in result.history)
    for h in result.history:
        assert _within_bounds(arm, h["params"])
    assert set(result.optimized.params) == set(arm.params)


def test_arm_reverse_mode_matches_forward_mode(arm):
    keys = tuple(sorted(arm.params))
    x0s = jnp.asarray(opt.initial_states(arm, 2, seed=0))
    u0 = {k: jnp.asarray(v) for k, v in box_map.to_unconstrained(arm, arm.params, keys).items()}
    grads = [opt._compiled(arm, ARM_HORIZON, keys, mode)[1](
        u0, {}, x0s, opt.default_weight(arm))[2] for mode in ("forward", "reverse")]
    for key in keys:
        np.testing.assert_allclose(grads[1][key], grads[0][key], rtol=1e-8)


def test_quadruped_tiny_fd_descent():
    """One FD-gradient iteration on a 5-step quadruped rollout: finite, within bounds."""
    quad = systems.get("quadruped")
    result = opt.optimize(quad, iterations=1, learning_rate=0.05, horizon_steps=5)
    assert not result.status.startswith("failed")
    assert all(np.isfinite(h["loss"]) for h in result.history)
    for h in result.history:
        assert _within_bounds(quad, h["params"])
    assert result.nominal.metrics["min_height"] > 0.2


# --------------------------------------------------------------------------- spider

def test_spider_node_defaults_improve_robustness_at_no_task_cost():
    """``~/optimize``'s call on the spider without ROS: config/spider.yaml's optimizer settings, gains only.

    The iterate the node's guard applies (`constrained_best`) has L_λ below and
    the task cost not above the nominal's, both from the same rollouts (x0,
    ``horizon_s``); measured 0.4743 → 0.1049 and −1627 → −2533 1/s.
    """
    import pathlib

    import yaml

    from lyap_monitor.nodes.optimizer import constrained_best, gain_keys
    config = pathlib.Path(__file__).resolve().parents[1] / "config" / "spider.yaml"
    settings = yaml.safe_load(config.read_text())["/**/optimizer"]["ros__parameters"]
    spider = systems.get("spider")
    result = opt.optimize(spider, iterations=settings["iterations"], learning_rate=settings["learning_rate"],
                          horizon_steps=round(settings["horizon_s"] / spider.dt), keys=gain_keys(spider),
                          robustness_weight=opt.gains_weight(spider), backend="mujoco",
                          gradient_differences=settings["gradient_differences"])
    nominal, best = result.history[0], constrained_best(result.history, False)
    assert best is not None and best["accepted"]
    assert best["robustness"] < nominal["robustness"] - 50.0  # 1/s, well beyond FD noise
    assert best["cost"] < nominal["cost"]
    assert result.nominal.metrics["min_height"] > 0.2  # it landed on its feet: the cost is the posture's
    for h in result.history:
        assert _within_bounds(spider, h["params"])
