"""The numerical core against exact and published Lyapunov exponents.

References: Sprott, *Chaos and Time-Series Analysis* (2003) for Lorenz; exact
values for the logistic map (ln 2), linear maps (log|eig|) and the damped
oscillator (−ζω, −ζω).
"""
import math

import jax.numpy as jnp
import numpy as np
import pytest

import independent_flows
from lyap_monitor import lyapunov, systems

LORENZ_REF = np.array([0.9056, 0.0, -14.5723])


def spectrum_of(name, method="qr", steps=None, transient=None, **kw):
    s = systems.get(name)
    return lyapunov.lyapunov_spectrum(
        s.step, s.x0, s.default_steps if steps is None else steps, dt=s.dt,
        transient_steps=s.default_transient if transient is None else transient,
        method=method, params=dict(s.params), **kw)


@pytest.fixture(scope="module")
def lorenz_qr():
    return spectrum_of("lorenz")


def test_lorenz_exponents_within_one_percent(lorenz_qr):
    lam = lorenz_qr.exponents
    assert abs(lam[0] - LORENZ_REF[0]) < 0.01 * LORENZ_REF[0]
    assert abs(lam[2] - LORENZ_REF[2]) < 0.01 * abs(LORENZ_REF[2])
    assert abs(lam[1]) < 0.01


def test_lorenz_sum_is_minus_sigma_plus_one_plus_beta(lorenz_qr):
    assert abs(lorenz_qr.sum - (-(10 + 1 + 8 / 3))) < 1e-3
    assert lorenz_qr.n_dropped == 0


def test_logistic_map_is_ln2_per_step():
    res = spectrum_of("logistic")
    assert res.dt == 1.0
    assert abs(res.exponents_per_step[0] - math.log(2)) < 1e-3


def test_damped_oscillator_exponents_are_minus_zeta_omega():
    res = spectrum_of("oscillator", steps=300_000)
    np.testing.assert_allclose(res.exponents, [-0.2, -0.2], atol=1e-3)


def test_svd_gets_oscillator_values_wrong_but_sum_right():
    qr = spectrum_of("oscillator", steps=20_000)
    svd = spectrum_of("oscillator", method="svd", steps=20_000)
    # Instantaneous singular values: about (+1.31, -1.71) s^-1, far from (-0.2, -0.2).
    assert svd.exponents[0] > 1.0 and svd.exponents[1] < -1.5
    assert abs(svd.sum - qr.sum) < 1e-9
    assert abs(svd.sum - (-0.4)) < 1e-9


@pytest.mark.parametrize("seed,d", [(0, 4), (1, 4), (2, 10)])  # d > 8 uses LAPACK's QR
def test_linear_map_gives_log_eigenvalue_moduli(seed, d):
    rng = np.random.default_rng(seed)
    # Real-diagonalisable matrix with distinct eigenvalue moduli.
    eig = np.array([1.3, -0.9, 0.5, 0.2, 1.1, -0.7, 0.35, 0.15, 0.8, -0.6])[:d]
    basis = rng.normal(size=(d, d))
    a = basis @ np.diag(eig) @ np.linalg.inv(basis)
    jac = np.broadcast_to(a, (2000, d, d))
    res = lyapunov.spectrum_from_jacobians(jac, dt=1.0)
    expected = np.sort(np.log(np.abs(eig)))[::-1]
    np.testing.assert_allclose(res.exponents_per_step, expected, atol=5e-3)
    assert abs(res.sum_per_step - np.log(np.abs(eig)).sum()) < 1e-10


def test_vanderpol_zero_exponent_and_sums_agree():
    """Against two references written here: the same Euler map by numpy QR (to 1e-6 1/s), and the
    continuous limit cycle (scipy DOP853: λ = (0, mean divergence) = (0, −2.383) 1/s) to 0.03 1/s, the
    Euler map's O(dt) and the 100-s average's transient from x0 (measured −2.37 here)."""
    s = systems.get("vanderpol")
    qr = spectrum_of("vanderpol")
    svd = spectrum_of("vanderpol", method="svd")
    # Algorithm 1 literally: rollout, then all Jacobians in parallel.
    _, jacs = lyapunov._jacobians_parallel(s.step, dict(s.params), jnp.asarray(s.x0), s.default_steps,
                                           None, None)
    logdet_sum, dropped = lyapunov.log_det_sum(jacs, s.dt)
    np.testing.assert_allclose(qr.exponents, independent_flows.euler_vanderpol_qr(2.0, s.dt, s.default_steps), rtol=0, atol=1e-6)
    flow = independent_flows.vanderpol_cycle_exponents(2.0)
    assert abs(qr.exponents[0] - flow[0]) < 0.02
    assert abs(qr.exponents[1] - flow[1]) < 0.03
    assert dropped == 0
    assert abs(qr.sum - svd.sum) < 1e-9
    assert abs(qr.sum - logdet_sum) < 1e-9


def test_parallel_and_fused_qr_agree():
    fused = spectrum_of("vanderpol", steps=5000)
    parallel = spectrum_of("vanderpol", steps=5000, parallel=True)
    np.testing.assert_allclose(fused.exponents, parallel.exponents, rtol=1e-10, atol=1e-12)


def test_units_per_second_times_dt_is_per_step():
    res = spectrum_of("vanderpol", steps=5000)
    np.testing.assert_allclose(res.exponents * res.dt, res.exponents_per_step, rtol=1e-14)
    assert abs(res.sum * res.dt - res.sum_per_step) < 1e-15


def test_transient_changes_state_not_units():
    with_transient = spectrum_of("vanderpol", steps=20_000, transient=20_000)
    assert with_transient.n_used == 20_000
    assert abs(with_transient.exponents[0]) < 0.05


def _window_jacobians(n=4000):
    s = systems.get("vanderpol")
    _, jacs = lyapunov._jacobians_parallel(s.step, dict(s.params), jnp.asarray(s.x0), n, None, None)
    return np.asarray(jacs), s.dt


def test_windows_with_carried_basis_average_to_one_shot():
    jacs, dt = _window_jacobians()
    window = 500
    state = lyapunov.stream_init(2, window)
    window_means = []
    for start in range(0, len(jacs), window):
        state, est = lyapunov.stream_update(state, jacs[start:start + window], dt)
        window_means.append(est.exponents)
    one_shot = lyapunov.spectrum_from_jacobians(jacs, dt)
    # Each window's exponents are sorted; with the basis carried, the two
    # directions stay separated, so the mean of sorted windows is the mean.
    np.testing.assert_allclose(np.mean(window_means, axis=0), one_shot.exponents, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(est.cumulative, one_shot.exponents, rtol=1e-12, atol=1e-12)
    assert est.n_used == len(jacs) and est.n_window == window
    # Batch means over 8 blocks give a finite error bar.
    assert np.all(np.isfinite(est.cumulative_stderr)) and np.isfinite(est.cumulative_sum_stderr)


def test_window_is_sliding_last_w_steps():
    jacs, dt = _window_jacobians(1200)
    state = lyapunov.stream_init(2, 1000)
    for start in range(0, 1200, 100):
        state, est = lyapunov.stream_update(state, jacs[start:start + 100], dt)
    last = lyapunov.spectrum_from_jacobians(jacs[200:], dt)  # same sum whatever the basis
    assert abs(est.sum - last.sum) < 1e-9
    assert est.n_window == 1000


def test_stream_state_is_not_mutated():
    jacs, dt = _window_jacobians(200)
    state = lyapunov.stream_init(2, 100)
    before = [np.asarray(leaf).copy() for leaf in state]
    lyapunov.stream_update(state, jacs[:100], dt)
    for a, b in zip(before, state):
        np.testing.assert_array_equal(a, np.asarray(b))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_jacobians_are_counted_and_excluded(bad):
    jacs, dt = _window_jacobians(1000)
    clean = lyapunov.spectrum_from_jacobians(np.delete(jacs, [10, 500], axis=0), dt)
    dirty = jacs.copy()
    dirty[10, 0, 1] = bad
    dirty[500, 1, 1] = bad
    for method in lyapunov.METHODS:
        res = lyapunov.spectrum_from_jacobians(dirty, dt, method=method)
        assert res.n_dropped == 2 and res.n_used == 998
        assert np.all(np.isfinite(res.exponents))
    res = lyapunov.spectrum_from_jacobians(dirty, dt)
    np.testing.assert_allclose(res.exponents, clean.exponents, rtol=1e-12)
    total, dropped = lyapunov.log_det_sum(dirty, dt)
    assert dropped == 2 and abs(total - clean.sum) < 1e-9


def test_singular_jacobian_is_dropped_not_minus_inf():
    jacs = np.broadcast_to(np.diag([0.5, 0.25]), (10, 2, 2)).copy()
    jacs[3] = np.diag([0.5, 0.0])  # log|det| = -inf
    for method in lyapunov.METHODS:
        res = lyapunov.spectrum_from_jacobians(jacs, 1.0, method=method)
        assert res.n_dropped == 1
        np.testing.assert_allclose(res.exponents, np.log([0.5, 0.25]), rtol=1e-12)


def test_stream_drops_bad_jacobians_and_keeps_basis():
    jacs, dt = _window_jacobians(400)
    dirty = jacs.copy()
    dirty[50] = np.nan
    state = lyapunov.stream_init(2, 400)
    state, est = lyapunov.stream_update(state, dirty, dt)
    clean = lyapunov.spectrum_from_jacobians(np.delete(jacs, 50, axis=0), dt)
    assert est.n_dropped_update == 1 and est.n_dropped == 1 and est.n_window == 399
    # Short run: index order need not be descending yet; compare as sets.
    np.testing.assert_allclose(np.sort(est.cumulative)[::-1], clean.exponents, rtol=1e-12)


def test_all_invalid_gives_nan_and_counts():
    res = lyapunov.spectrum_from_jacobians(np.full((5, 2, 2), np.nan), 0.1)
    assert res.n_used == 0 and res.n_dropped == 5
    assert np.all(np.isnan(res.exponents))


@pytest.mark.parametrize("shape", [(3, 3), (4, 2, 3), (0, 2, 2), (2, 0, 0), (1, 2, 2, 2)])
def test_wrong_shapes_raise_value_error(shape):
    with pytest.raises(ValueError, match="shape"):
        lyapunov.spectrum_from_jacobians(np.zeros(shape), 0.1)


@pytest.mark.parametrize("dt", [0.0, -1.0, float("nan")])
def test_bad_dt_raises(dt):
    with pytest.raises(ValueError, match="dt"):
        lyapunov.spectrum_from_jacobians(np.eye(2)[None], dt)


def test_unknown_method_and_bad_basis_raise():
    with pytest.raises(ValueError, match="method"):
        lyapunov.spectrum_from_jacobians(np.eye(2)[None], 0.1, method="lu")
    with pytest.raises(ValueError, match="basis"):
        lyapunov.spectrum_from_jacobians(np.eye(2)[None], 0.1, basis=np.eye(3))
    state = lyapunov.stream_init(2, 10)
    with pytest.raises(ValueError, match="jacobians"):
        lyapunov.stream_update(state, np.zeros((1, 3, 3)), 0.1)


def test_stream_svd_sum_matches_qr_sum():
    jacs, dt = _window_jacobians(600)
    qr_state = lyapunov.stream_init(2, 300)
    svd_state = lyapunov.stream_init(2, 300)
    for start in (0, 300):
        qr_state, qr_est = lyapunov.stream_update(qr_state, jacs[start:start + 300], dt)
        svd_state, svd_est = lyapunov.stream_update(svd_state, jacs[start:start + 300], dt, method="svd")
    assert abs(qr_est.sum - svd_est.sum) < 1e-9
    assert abs(qr_est.cumulative_sum - svd_est.cumulative_sum) < 1e-9
    assert svd_est.exponents[0] > qr_est.exponents[0] + 0.5  # instantaneous values differ
