"""The model residual across parameter changes and pushes (`lyap_monitor.residual`, no ROS).

Data: the manipulator stepped by MuJoCo C (`RobotInfo.step_c`, what the
simulator runs) with the damping changed between two states and a push of
60 rad/s (the demo's), fed block by block as the monitor feeds it (blocks of
100 states, the first 10 pairs of each, a window of 10 blocks).  The tracker
learns each change up to 0.2 s late or early (the monitor hears
/parameter_events and /joint_states on separate topics): the exact model must
never be judged wrong, a model whose masses differ must be, changes or not.
"""
from __future__ import annotations

import numpy as np
import pytest

import lyap_monitor  # noqa: F401  (float64)
from lyap_monitor import residual, systems

HOP, PAIRS = 100, 10
WINDOW = 10 * PAIRS
CHANGES = {605: 10.0, 2505: 0.05, 3305: 5.0}  # step -> Kd [N·m·s/rad] from that step's transition on
PUSH = 1805  # the state published after this step carries a velocity push


@pytest.fixture(scope="module")
def run():
    """``(arm, states (4000, 4), stamps [ns], Kd in force at each step)``."""
    arm = systems.get("manipulator")
    theta = {k: np.asarray(v) for k, v in arm.params.items()}
    model = arm.robot.mj_model_for(theta)
    data = __import__("mujoco").MjData(model)
    x = np.asarray(arm.x0, dtype=np.float64)
    kd = 5.0
    states, kds = [], []
    rng = np.random.default_rng(0)
    for i in range(4000):
        kd = CHANGES.get(i, kd)
        if i == PUSH:
            x = x.copy()
            x[2:] += rng.normal(0.0, 60.0, 2)
        states.append(x)
        kds.append(kd)
        x = arm.robot.step_c(model, data, x, {**theta, "Kd": np.array([kd, kd])})
    return arm, np.array(states), np.arange(4000, dtype=np.int64) * 1_000_000, np.array(kds)


def _medians(arm, states, stamps, told_kd, mass=1.0):
    """The tracker's median after each block; ``told_kd[b]``: the Kd it is given with block b."""
    theta = {k: np.asarray(v) for k, v in arm.params.items()}
    theta["m"] = theta["m"] * mass
    tracker = residual.Residuals(arm, theta, WINDOW)
    medians = []
    for b in range(len(states) // HOP):
        tracker.set_params({**theta, "Kd": np.array([told_kd[b]] * 2)})
        block = slice(b * HOP, b * HOP + PAIRS + 1)
        medians.append(tracker.update(0, states[block], stamps[block]))
    return np.array(medians)


@pytest.mark.parametrize("lag_blocks", [-2, -1, 0, 2])
def test_exact_model_is_never_judged_wrong_across_changes_and_a_push(run, lag_blocks):
    """Kd learned 0.2 s early, on time or 0.2 s late; the push's pair is one of the window's."""
    arm, states, stamps, kds = run
    told = np.roll(kds[::HOP], lag_blocks)  # the Kd in force at each block's start, shifted
    if lag_blocks > 0:
        told[:lag_blocks] = kds[0]
    elif lag_blocks < 0:
        told[lag_blocks:] = kds[-1]
    medians = _medians(arm, states, stamps, told)
    assert np.all(np.isfinite(medians)) and medians.max() < 1e-3 * residual.THRESHOLD, medians


def test_a_model_with_other_masses_is_judged_wrong_changes_or_not(run):
    arm, states, stamps, kds = run
    told = kds[::HOP]
    medians = _medians(arm, states, stamps, told, mass=2.0)
    after_swing = medians[10:]  # the arm moving or settling: the heavier arm predicts other states
    assert np.all(after_swing > residual.THRESHOLD), medians


def test_one_pair_does_not_set_the_median():
    arm = systems.get("manipulator")
    tracker = residual.Residuals(arm, {k: np.asarray(v) for k, v in arm.params.items()}, None)
    x = np.asarray(arm.x0, dtype=np.float64)
    kicked = x + np.array([0.0, 0.0, 50.0, 0.0])  # no model step gives this: a huge ratio
    assert np.isnan(tracker.update(0, np.stack([x, kicked]), np.array([0, 1_000_000])))  # fewer than MIN_PAIRS
    assert tracker.count == 1
    theta = {k: np.asarray(v) for k, v in arm.params.items()}
    model = arm.robot.mj_model_for(theta)
    data = __import__("mujoco").MjData(model)
    following = [kicked]
    for _ in range(3):
        following.append(arm.robot.step_c(model, data, following[-1], theta))
    median = tracker.update(0, np.stack(following[1:]), np.arange(2, 5) * 1_000_000)
    assert tracker.count == 4 and median < 1e-6, median  # the kick's ratio is one of four
