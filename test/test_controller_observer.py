"""The controller-state observer: recordings of laws with state give the closed loop's exact L_λ.

JointState messages carry no controller state.  The observer
(`lyap_monitor.controller_observer`) steps it along the received states; here
the recorded trajectories come from the package's MuJoCo C twin with the
controller state stepped exactly (`jacobians.c_trajectory`), so the observed
``c`` must equal the true one, and ``lyap bag``'s L_λ must equal ``lyap
analyze``'s on the same trajectory (the closed loop's exact L_λ) and the
windowed log|det| of the Jacobians at the true states.  The answer with ``c``
held at its start value (the observer switched off) must differ, for a PID
whose integral saturates (a clamped step's Jacobian is singular in the
integral's direction, so it is dropped) and for an ONNX policy (its previous
action enters the MLP).
"""
from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest

import lyap_monitor  # noqa: F401  (float64)
from lyap_monitor import bag, controller_observer, jacobians, message_fields, samples
from lyap_monitor.cli.analyze import analyze as analyze_run
from lyap_monitor.monitor_settings import MonitorSettings
from lyap_monitor.systems import closed_loop

MODELS = pathlib.Path(__file__).with_name("models")
JOINTS = ["pan", "lift", "elbow"]
POSTURE = [0.0, -0.2, 0.6]
# docs/controllers.md's gains, the pan integral clamped at ±0.3 N·m: saturated in periods 9-45 from home
CLAMP = 0.3
GAINS = {"pan": {"p": 40.0, "i": 30.0, "d": 3.0, "i_clamp_max": CLAMP, "i_clamp_min": -CLAMP},
         "lift": {"p": 60.0, "i": 80.0, "d": 4.0, "i_clamp_max": 50.0, "i_clamp_min": -50.0},
         "elbow": {"p": 30.0, "i": 40.0, "d": 2.0}}
N, TRANSIENT, HOP, WINDOW = 310, 10, 25, 100
SETTINGS = MonitorSettings(window=WINDOW, hop=HOP, transient=TRANSIENT, backend="fd")


def pid_system(folder: pathlib.Path):
    spec = folder / "pid.yaml"
    spec.write_text(json.dumps({"joints": JOINTS, "posture": POSTURE, "gains": GAINS, "substeps": 2}))
    return closed_loop.load(MODELS / "arm3_pid.xml", spec)


@pytest.fixture(scope="module")
def pid(tmp_path_factory):
    system = pid_system(tmp_path_factory.mktemp("pid"))
    return system, jacobians.c_trajectory(system, system.params, N)


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    pytest.importorskip("onnx")
    from test_controllers_onnx import POSTURE as P, SCALE, _export, _train
    folder = tmp_path_factory.mktemp("policy")
    weights, _ = _train()
    _export(folder / "policy.onnx", weights)
    spec = folder / "policy.yaml"
    spec.write_text(json.dumps({"joints": JOINTS, "posture": P.tolist(),
                                "policy": {"file": "policy.onnx", "action": "torque", "action_scale": SCALE}}))
    system = closed_loop.load(MODELS / "arm3_pid.xml", spec)
    return system, jacobians.c_trajectory(system, system.params, N)


def records(system, states, first_ns: int = 0):
    """JointState records of ``states`` at stamps ``first_ns + k·dt`` (positions and velocities only)."""
    layout, dt_ns = message_fields.layout_for(system), int(round(system.dt * 1e9))
    out = []
    for k, x in enumerate(states):
        pos, vel = message_fields.joint_fields(x, layout)
        ns = first_ns + k * dt_ns
        out.append(("/joint_states", bag.JOINT_STATE, ns, bag.joint_state_message(ns, layout.wire_names, pos, vel)))
    return out


def blocks_of(system, states, ks=None):
    """The `samples.Block`s a `SampleStream` makes of ``states`` sent as JointStates stamped ``ks[i]·dt`` (default i·dt)."""
    layout, dt_ns = message_fields.layout_for(system), int(round(system.dt * 1e9))
    stream = samples.SampleStream(layout, dt=system.dt, hop=HOP, transient=TRANSIENT)
    out = []
    for k, x in zip(range(len(states)) if ks is None else ks, states):
        sec, nanosec = message_fields.ns_to_stamp(k * dt_ns)
        block = stream.add_joint_state(sec, nanosec, layout.wire_names, *message_fields.joint_fields(x, layout))
        if block is not None:
            out.append(block)
    return out


def observed_c(system, blocks, thetas):
    observer, obs, out = controller_observer.make(system), controller_observer.START, []
    for block, theta in zip(blocks, thetas):
        obs, states = controller_observer.observe(observer, obs, block, theta)
        out.append(states[:, system.robot.layout.c_slice])
    return np.concatenate(out)


def test_observer_steps_the_pid_integral_through_the_transient_and_the_clamp(pid):
    system, true = pid
    cs = system.robot.layout.c_slice
    blocks = blocks_of(system, true)
    assert blocks[0].lead.shape == (TRANSIENT, system.state_dim) and blocks[1].lead.shape[0] == 0
    assert np.all(np.stack([b.states for b in blocks])[..., cs] == 0)  # the messages carry no integral
    c = observed_c(system, blocks, [system.params] * len(blocks))
    np.testing.assert_allclose(c, true[TRANSIENT:N - (N - TRANSIENT) % HOP, cs], rtol=0, atol=1e-12)
    assert np.sum(np.isclose(np.abs(true[:, cs][:, 0]), CLAMP)) > 20  # the clamp was active


def test_observer_follows_a_gain_change_and_restarts_with_the_stream(pid):
    """θ pushed at a block boundary: the observer uses each block's θ.  A simulator reset (stamps back
    to 0, the run again from x0): the stream restarts and the observer starts again from c0."""
    system, _ = pid
    cs = system.robot.layout.c_slice
    robot, model = system.robot, system.robot.mj_model_for(system.params)
    import mujoco
    data = mujoco.MjData(model)
    theta2 = {**system.params, "Ki": np.array([60.0, 20.0, 10.0])}
    switch = TRANSIENT + 4 * HOP
    x, true = np.asarray(system.x0), []
    for k in range(N):
        true.append(x)
        x = robot.step_c(model, data, x, system.params if k < switch else theta2)
    true = np.stack(true)
    blocks = blocks_of(system, true)
    thetas = [system.params if b.stamps[0] < switch * round(system.dt * 1e9) else theta2 for b in blocks]
    n = len(blocks) * HOP
    np.testing.assert_allclose(observed_c(system, blocks, thetas), true[TRANSIENT:TRANSIENT + n, cs], atol=1e-12)
    stale = observed_c(system, blocks, [system.params] * len(blocks))
    assert np.abs(stale - true[TRANSIENT:TRANSIENT + n, cs]).max() > 1e-3  # the change matters
    # a reset: the run's start twice over, the second time from stamp 0 again (stamp_backwards)
    m = TRANSIENT + 2 * HOP
    twice = blocks_of(system, np.concatenate([true[:m], true[:m]]), ks=[*range(m), *range(m)])
    assert [b.generation for b in twice] == [0, 0, 1, 1] and twice[2].lead.shape[0] == TRANSIENT
    c = observed_c(system, twice, [system.params] * 4)
    np.testing.assert_array_equal(c[2 * HOP:], c[:2 * HOP])
    np.testing.assert_allclose(c[:2 * HOP], true[TRANSIENT:m, cs], rtol=0, atol=1e-12)


def _exact_windows(system, true, theta, n=N, transient=TRANSIENT, hop=HOP, window=WINDOW):
    """Window L_λ [1/s] ending at each block: the mean log|det J| of the valid steps, J at the true states."""
    jac_fn = jacobians.make_jacobian_fn(system, "fd")
    jacs, finite = jac_fn(true[transient:], theta)
    log_det, valid = samples.log_abs_det(np.asarray(jacs), np.asarray(finite))
    out = []
    for end in range(hop, n - transient + 1, hop):
        lo = max(0, end - window)
        used = log_det[lo:end][valid[lo:end]]
        out.append(np.mean(used) / system.dt if used.size else np.nan)  # NaN: every step clamped
    return np.asarray(out), valid


def _recorded(system, true, tmp_path, monkeypatch, observe: bool):
    bag.write_bag(tmp_path / ("run" if observe else "run_c0"), records(system, true))
    with monkeypatch.context() as m:
        if not observe:  # the answer before the observer: c at its start value in every state
            m.setattr(controller_observer, "make", lambda system: None)
        return bag.analyze(tmp_path / ("run" if observe else "run_c0"), system, theta=system.params,
                           settings=SETTINGS)


@pytest.mark.parametrize("law", ["pid", "policy"])
def test_recording_gives_the_exact_closed_loop_l_lambda(law, request, tmp_path, monkeypatch):
    system, true = request.getfixturevalue(law)
    result = _recorded(system, true, tmp_path, monkeypatch, observe=True)
    exact = analyze_run(system, system.params, steps=N - TRANSIENT, transient=TRANSIENT, backend="fd",
                        method="qr", n_blocks=2)
    final = float(np.sum(result.cumulative[-1]))
    windows, valid = _exact_windows(system, true, system.params)
    old = _recorded(system, true, tmp_path, monkeypatch, observe=False)
    old_final = float(np.sum(old.cumulative[-1]))
    print(f"\n{law}: lyap bag L_lambda {final:.10g} 1/s, lyap analyze {exact['sum']:.10g} "
          f"(dropped {exact['n_dropped']}), with c at its start value {old_final:.10g}; "
          f"windows max |bag - exact| {np.nanmax(np.abs(result.robustness - windows)):.2e}, "
          f"c0 answer max |diff| {np.nanmax(np.abs(old.robustness - windows)):.3g} 1/s")
    assert final == pytest.approx(exact["sum"], rel=1e-9)
    np.testing.assert_allclose(result.robustness, windows, rtol=1e-9)
    assert int(np.sum(~valid)) == exact["n_dropped"]
    # the old answer, c held at c0, is off by 10^5 times the tolerance and more
    assert abs(old_final - exact["sum"]) > 5e-4 * abs(exact["sum"])
    assert np.nanmax(np.abs(old.robustness - windows)) > 1e-3 * np.nanmax(np.abs(windows))
    if law == "pid":
        assert exact["n_dropped"] > 20  # the clamped periods (singular in the integral's direction)


def test_subsampled_recording_observes_every_state(pid, tmp_path):
    """With half of each block's Jacobians (the monitor behind its budget), the drawn states still carry
    the integral stepped over all states: ``lyap bag``'s stratified L_λ equals the estimator's on the true
    states with the same draws."""
    system, true = pid
    settings = MonitorSettings(window=WINDOW, hop=HOP, transient=TRANSIENT, backend="fd", sample_fraction=0.5)
    bag.write_bag(tmp_path / "run", records(system, true))
    result = bag.analyze(tmp_path / "run", system, theta=system.params, settings=settings)
    jac_fn = jacobians.make_jacobian_fn(system, "fd")
    m = samples.sample_size(HOP, 0.5)
    est, expected = samples.EMPTY_WINDOW, []
    for j, block in enumerate(blocks_of(system, true)):
        exact = true[TRANSIENT + j * HOP:TRANSIENT + (j + 1) * HOP]
        est, out, _ = samples.feed(est, block.generation, exact, jac_fn, system.params, method="qr", window=WINDOW,
                                   dt=system.dt, sample=samples.subsample(block, m, settings.seed))
        expected.append(out.sampled.value)
    assert m < HOP and np.all(result.sampled_fraction < 1)
    np.testing.assert_allclose(result.robustness, expected, rtol=1e-9)
