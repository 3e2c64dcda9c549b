"""L_λ of a window from a stratified random subsample of its states, and the latency budget that picks its size.

Checked against the full window computed from the same states: equal when every state is
computed, unbiased with honest standard errors over many recorded windows of a smooth arm and of
a contact quadruped, and the same draw for the same key (what makes ``lyap bag`` reproduce the
live monitor).  No ROS.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import pytest

import lyap_monitor  # noqa: F401  (float64)
from lyap_monitor import budget, jacobians, lyapunov, samples, systems


def test_draw_is_a_pure_function_of_its_key_and_two_per_stratum():
    idx, strata = lyapunov.stratified_sample(100, 30, (7, 0, 12345, 100, 30))
    again, _ = lyapunov.stratified_sample(100, 30, (7, 0, 12345, 100, 30))
    other, _ = lyapunov.stratified_sample(100, 30, (8, 0, 12345, 100, 30))
    np.testing.assert_array_equal(idx, again)
    assert not np.array_equal(idx, other)
    assert idx.shape == (30,) and np.all(np.diff(idx) > 0) and strata.shape == (100,)
    assert np.array_equal(np.bincount(strata[idx]), np.full(15, 2))  # 15 contiguous strata, 2 states each
    assert np.all(np.diff(strata) >= 0) and np.bincount(strata).min() >= 6
    odd, odd_strata = lyapunov.stratified_sample(10, 5, (1,))
    assert np.array_equal(np.bincount(odd_strata[odd]), [3, 2])
    every, one = lyapunov.stratified_sample(10, 10, (1,))
    assert np.array_equal(every, np.arange(10)) and not one.any()
    with pytest.raises(ValueError):
        lyapunov.stratified_sample(10, 1, (1,))


def test_sample_sizes_are_a_few_batch_sizes():
    assert samples.sample_sizes(100) == (2, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100)
    assert samples.sample_sizes(50) == (2, 5, 10, 15, 20, 25, 30, 35, 40, 45, 50)
    assert samples.sample_sizes(1) == (1,)
    assert samples.sample_size(100, 1.0) == 100 and samples.sample_size(100, 0.45) == 40
    assert samples.sample_size(100, 0.0) == 2


def _blocks(system, n: int, hop: int):
    """``n`` consecutive states of the robot's C twin as `samples.Block`s of ``hop`` (stamps i·dt)."""
    xs = jacobians.c_trajectory(system, system.params, n)
    dt_ns = round(system.dt * 1e9)
    return [samples.Block(0, xs[i:i + hop], np.arange(i, i + hop, dtype=np.int64) * dt_ns, 0)
            for i in range(0, n, hop)]


@pytest.fixture(scope="module")
def arm():
    system = systems.get("manipulator")
    return system, jacobians.make_jacobian_fn(system, "fd"), _blocks(system, 1200, 100)


def _run(system, fn, blocks, window, sizes, seed=0):
    est, out = samples.EMPTY_WINDOW, []
    for block, m in zip(blocks, sizes):
        sample = samples.subsample(block, m, seed) if m < len(block.states) else None
        est, result, _ = samples.feed(est, 0, block.states, fn, system.params, method="qr", window=window,
                                      dt=system.dt, sample=sample)
        out.append(result)
    return out


def test_every_state_computed_gives_the_full_window_exactly(arm):
    """At 100 % the published L_λ is the QR window's, and the stratified estimate equals it with SE 0."""
    system, fn, blocks = arm
    results = _run(system, fn, blocks, 1000, [100] * len(blocks))
    xs = np.concatenate([b.states for b in blocks])
    for k, r in enumerate(results):
        if not r.complete:
            continue
        assert r.has_spectrum and r.stderr == 0.0 and r.sampled.fraction == 1.0
        end = (k + 1) * 100
        jacs = fn(xs[end - 1000:end], system.params).jacobians
        full = lyapunov.spectrum_from_jacobians(jacs, system.dt)  # independent batch QR of the same window
        assert r.robustness == pytest.approx(full.sum, abs=1e-9)
        exact, _ = lyapunov.log_det_sum(jacs, system.dt)
        assert r.sampled.value == pytest.approx(exact, abs=1e-9) and r.sampled.stderr == 0.0
    assert sum(r.complete for r in results) == 3


def test_a_subsampled_block_breaks_the_spectrum_and_a_full_window_restores_it(arm):
    system, fn, blocks = arm
    sizes = [100] * 10 + [30] + [100] * 1  # the 11th block behind: only L_λ with its SE
    results = _run(system, fn, blocks[:12], 1000, sizes)
    assert results[9].has_spectrum
    r = results[10]
    assert r.complete and not r.has_spectrum and r.spectrum is None
    assert 0 < r.stderr < 1.0 and r.sampled.fraction == pytest.approx(0.93)
    assert abs(r.robustness - results[9].robustness) < 5.0  # close to the neighbouring full window
    assert results[11].complete and not results[11].has_spectrum and results[11].spectrum.n_window == 100
    full_again = _run(system, fn, blocks[:12], 200, [100] * 10 + [30] + [100])  # window 200: 2 full blocks
    assert not full_again[10].has_spectrum and not full_again[11].has_spectrum and full_again[11].complete


@functools.cache
def _recorded(robot: str, n: int):
    """``log|det dΦ|`` per step and its validity along ``n`` states of the robot's run (after 200 steps)."""
    system = systems.get(robot)
    fn = jacobians.make_jacobian_fn(system, "fd", centred=False)
    xs = jacobians.c_trajectory(system, system.params, n + 200)[200:]
    return samples.log_abs_det(*fn(xs, system.params))


def _coverage(system, window: int, hop: int, n_windows: int, fraction: float, seeds: int):
    """|estimate − full| / SE over ``n_windows`` recorded windows × ``seeds`` draws."""
    log_det, valid = _recorded(system.name, window * n_windows)
    m = samples.sample_size(hop, fraction)
    z = []
    for w in range(n_windows):
        part = slice(w * window, (w + 1) * window)
        full = log_det[part][valid[part]].mean() / system.dt
        for seed in range(seeds):
            win = lyapunov.sampled_init(window)
            for start in range(w * window, (w + 1) * window, hop):
                idx, strata = lyapunov.stratified_sample(hop, m, (seed, start))
                win = lyapunov.sampled_update(win, strata, idx, log_det[start + idx], valid[start + idx], system.dt)
            e = lyapunov.stratified_estimate(win)
            assert e.fraction == pytest.approx(m / hop)
            z.append((e.value - full) / e.stderr)
    return np.asarray(z)


@pytest.mark.parametrize("robot, window, hop", [("manipulator", 1000, 100), ("quadruped", 500, 50)])
@pytest.mark.parametrize("fraction", [0.2, 0.5])
def test_standard_error_covers_the_full_value(robot, window, hop, fraction):
    """~95 % of recorded windows within 2 published standard errors of the full-window value (contacts too)."""
    z = _coverage(systems.get(robot), window, hop, 12, fraction, 25)
    inside = float(np.mean(np.abs(z) <= 2.0))
    print(f"\n{robot} at {fraction:.0%}: {inside:.1%} of {z.size} within 2 SE; "
          f"mean z {z.mean():+.2f}, sd {z.std():.2f}")
    assert 0.90 <= inside <= 0.995, (inside, z.mean(), z.std())
    assert abs(z.mean()) < 0.25  # unbiased: errors centred on the full value


def test_budget_computes_everything_when_it_fits_and_fewer_when_behind():
    costs = budget.Costs(per_jacobian_s=1e-3, full_block_s=2e-3, sampled_block_s=1e-3)
    kw = dict(queued=0, max_latency_s=0.2 / budget.AIM)  # plans for 0.2 s
    assert budget.states_to_compute(costs, 100, **kw) == 100  # 0.102 s of work
    assert budget.states_to_compute(costs, 100, **{**kw, "max_latency_s": 0.1 / budget.AIM}) == 90
    assert budget.states_to_compute(costs, 100, **{**kw, "queued": 20}) == 100  # 20 × 3 ms waiting still fit
    assert budget.states_to_compute(costs, 100, **{**kw, "queued": 40}) == 70  # 40 × 3 ms: 79 would fit
    assert budget.states_to_compute(costs, 100, **{**kw, "queued": 100}) == 2  # hopeless: the fewest
    assert budget.states_to_compute(costs, 100, **{**kw, "max_fraction": 0.5}) == 50
    # The block's own wait counts against its deadline: 0.1 s of the 0.2 s gone leave 0.1 s, as above.
    assert budget.states_to_compute(costs, 100, **{**kw, "waited_s": 0.1 / budget.AIM}) == 90
    # The next block arrives in 0.05 / AIM s: 1 ms + 40 Jacobians fit before it, so no queue forms.
    assert budget.states_to_compute(costs, 100, **{**kw, "interval_s": 0.05 / budget.AIM}) == 40
    assert budget.states_to_compute(costs, 100, **{**kw, "interval_s": float("nan")}) == 100  # not measured yet
    unknown = budget.UNKNOWN
    assert budget.states_to_compute(unknown, 100, **kw) == 100
    seen = budget.observe(unknown, n_jacobians=100, n_calls=1, full=True, jacobian_s=0.1, block_s=0.12)
    assert seen.per_jacobian_s == pytest.approx(1e-3) and seen.full_block_s == pytest.approx(0.02)
    slower = budget.observe(seen, n_jacobians=10, n_calls=2, full=False, jacobian_s=0.02, block_s=0.021)
    assert slower.per_jacobian_s == pytest.approx(0.7 * 1e-3 + 0.3 * 2e-3)  # averaged
    spiked = budget.observe(seen, n_jacobians=100, n_calls=1, full=True, jacobian_s=0.1, block_s=1.1)  # a one-off 1 s
    assert spiked.full_block_s == pytest.approx(0.7 * 0.02 + 0.3 * 1.0)
    for _ in range(20):  # subsampled blocks of 1 ms beside their Jacobians bring a full block back in reach
        spiked = budget.observe(spiked, n_jacobians=10, n_calls=2, full=False, jacobian_s=0.01, block_s=0.011)
    assert spiked.full_block_s < 0.002 and budget.states_to_compute(spiked, 100, **kw) == 100
    per_call, per_jacobian = budget.calibrate((2, 0.003), (100, 0.101))  # 1 ms a call, 1 ms a Jacobian
    assert per_call == pytest.approx(1e-3) and per_jacobian == pytest.approx(1e-3)
    called = budget.observe(seen._replace(per_call_s=1e-3), n_jacobians=10, n_calls=5, full=False,
                            jacobian_s=0.015, block_s=0.016)
    assert called.per_jacobian_s == pytest.approx(1e-3)  # (15 ms − 5 calls × 1 ms) / 10
    assert budget.calls(100, 100) == 1 and budget.calls(2, 100) == 1 and budget.calls(30, 100) == 3
    assert budget.calls(30, 100, any_batch=True) == 1
