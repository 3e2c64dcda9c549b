"""Property-based tests (hypothesis) of the spectrum estimators.

Properties: no exception other than the documented ValueError; outputs are
finite or explicitly flagged (NaN with a zero count); rejected Jacobians leave
the estimator's basis and accumulators untouched and are counted.
"""
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from lyap_monitor import lyapunov

D, WINDOW, HOP = 3, 8, 4
entries = st.one_of(
    st.floats(-3.0, 3.0, allow_nan=False),
    st.sampled_from([np.nan, np.inf, -np.inf, 0.0]),
)
jacobian_batches = arrays(np.float64, (HOP, D, D), elements=entries)
SETTINGS = settings(max_examples=60, deadline=None)


def _finite_or_flagged(values, count):
    values = np.asarray(values)
    return np.all(np.isfinite(values)) if count else np.all(np.isnan(values))


@SETTINGS
@given(st.lists(jacobian_batches, min_size=1, max_size=4))
def test_stream_output_is_finite_or_flagged(batches):
    state = lyapunov.stream_init(D, WINDOW)
    for batch in batches:
        state, est = lyapunov.stream_update(state, batch, 0.01)
        assert _finite_or_flagged(est.exponents, est.n_window)
        assert _finite_or_flagged(est.cumulative, est.n_used)
    assert est.n_used + est.n_dropped == HOP * len(batches)
    q = np.asarray(state.basis)
    np.testing.assert_allclose(q.T @ q, np.eye(D), atol=1e-8)  # basis stays orthonormal


# one non-finite entry per Jacobian of the batch, at a drawn place: the rest of the drawn batch stays as drawn
poison_spots = st.lists(st.tuples(st.integers(0, D - 1), st.integers(0, D - 1), st.sampled_from([np.nan, np.inf, -np.inf])),
                        min_size=HOP, max_size=HOP)


@SETTINGS
@given(jacobian_batches, poison_spots)
def test_rejected_jacobians_leave_basis_and_totals(batch, spots):
    state = lyapunov.stream_init(D, WINDOW)
    state, _ = lyapunov.stream_update(state, np.broadcast_to(np.diag([1.1, 0.9, 0.5]), (HOP, D, D)), 0.01)
    poisoned = np.array(batch)
    for k, (i, j, bad) in enumerate(spots):
        poisoned[k, i, j] = bad
    new, est = lyapunov.stream_update(state, poisoned, 0.01)
    np.testing.assert_array_equal(np.asarray(new.basis), np.asarray(state.basis))
    np.testing.assert_array_equal(np.asarray(new.total), np.asarray(state.total))
    assert int(new.n_used) == int(state.n_used)
    assert est.n_dropped_update == HOP and est.n_dropped == int(state.n_dropped) + HOP


@SETTINGS
@given(arrays(np.float64, st.tuples(st.integers(1, 6), st.just(D), st.just(D)), elements=entries),
       st.sampled_from(lyapunov.METHODS))
def test_one_shot_counts_add_up_and_values_are_finite_or_flagged(jacobians, method):
    res = lyapunov.spectrum_from_jacobians(jacobians, 0.5, method=method)
    assert res.n_used + res.n_dropped == len(jacobians)
    assert _finite_or_flagged(res.exponents, res.n_used)
    if res.n_used:
        assert np.all(np.diff(res.exponents) <= 0)  # descending


@SETTINGS
@given(st.one_of(
    arrays(np.float64, st.tuples(st.integers(0, 3), st.integers(0, 3)), elements=entries),
    arrays(np.float64, st.tuples(st.integers(0, 2), st.integers(0, 3), st.integers(0, 3)), elements=entries),
))
def test_only_value_error_for_bad_shapes(jacobians):
    try:
        lyapunov.spectrum_from_jacobians(jacobians, 0.1)
    except ValueError as exc:
        assert "shape" in str(exc)
    else:
        assert jacobians.ndim == 3 and jacobians.shape[1] == jacobians.shape[2] and jacobians.size


def test_the_suite_runs_the_fixed_hypothesis_profile():
    """test/conftest.py loads the derandomized ``ci`` profile (unless HYPOTHESIS_PROFILE names another)."""
    import os
    if os.environ.get("HYPOTHESIS_PROFILE", "ci") == "ci":
        assert settings.default.derandomize and settings.default.database is None
