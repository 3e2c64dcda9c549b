"""The monitor's streaming estimator, for either method (no ROS).

* ``"qr"``: `lyap_monitor.lyapunov.stream_update` — Benettin QR with the basis
  carried across windows; these are Lyapunov exponents.
* ``"svd"``: the paper's Algorithm 1 applied per step (``½ log eig(JᵀJ)``),
  averaged over the last W steps.  Only the **sum** is a Lyapunov quantity
  (GUIDE §2); the individual values are coordinate-dependent.  No batch-means
  error bar is kept for it (``cumulative_stderr`` is NaN).

Both report a `lyap_monitor.lyapunov.WindowEstimate` (per second, descending).
"""
from __future__ import annotations

from typing import NamedTuple, Union

import numpy as np

from lyap_monitor import lyapunov


class SvdStream(NamedTuple):
    """Ring of per-step ``log σ_j`` (``(W, d)``, descending per row) and totals since start."""

    ring: np.ndarray
    ring_valid: np.ndarray
    ring_pos: int
    total: np.ndarray
    n_used: int
    n_dropped: int


State = Union[lyapunov.StreamState, SvdStream]


def init(method: str, d: int, window: int) -> State:
    """Empty estimator for ``(d, d)`` Jacobians and windows of ``window`` steps."""
    if method == "qr":
        return lyapunov.stream_init(d, window)
    if method == "svd":
        return SvdStream(np.zeros((window, d)), np.zeros(window, bool), 0, np.zeros(d), 0, 0)
    raise ValueError(f"method must be one of {lyapunov.METHODS}; got {method!r}")


def update(state: State, jacobians: np.ndarray, dt: float) -> tuple[State, lyapunov.WindowEstimate]:
    """Feed ``(n, d, d)`` Jacobians (trajectory order, ``dt`` s per step); report the window."""
    if isinstance(state, lyapunov.StreamState):
        return lyapunov.stream_update(state, jacobians, dt)
    rows, valid = lyapunov.svd_log_sigma(np.asarray(jacobians, dtype=np.float64))
    rows, valid = np.asarray(rows), np.asarray(valid)
    window = state.ring.shape[0]
    ring, ring_valid = state.ring.copy(), state.ring_valid.copy()
    slots = (state.ring_pos + np.arange(rows.shape[0])) % window
    ring[slots], ring_valid[slots] = rows, valid  # later rows win when n > W
    new = SvdStream(ring, ring_valid, int((state.ring_pos + rows.shape[0]) % window),
                    state.total + rows.sum(axis=0), state.n_used + int(valid.sum()),
                    state.n_dropped + int((~valid).sum()))
    d = ring.shape[1]
    n_window = int(ring_valid.sum())
    win = ring.sum(axis=0) / n_window / dt if n_window else np.full(d, np.nan)
    cum = new.total / new.n_used / dt if new.n_used else np.full(d, np.nan)
    return new, lyapunov.WindowEstimate(
        exponents=win, sum=float(win.sum()), cumulative=cum, cumulative_sum=float(cum.sum()),
        cumulative_stderr=np.full(d, np.nan), cumulative_sum_stderr=float("nan"),
        n_window=n_window, n_dropped_update=int((~valid).sum()),
        n_used=new.n_used, n_dropped=new.n_dropped)
