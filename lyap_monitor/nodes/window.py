"""One estimator step of the monitor, shared with ``lyap bag`` (no ROS).

A `lyap_monitor.samples.Block` of ``hop`` states goes through the robot's
Jacobian backend (`lyap_monitor.jacobians.make_jacobian_fn`) and
`lyap_monitor.lyapunov.stream_update` (``method="qr"``: Lyapunov exponents;
``"svd"``: the paper's per-step estimator, only the sums are Lyapunov
quantities — GUIDE §2).  A block of a new generation (the stream restarted)
starts a fresh estimator.  All exponents are per second.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from lyap_monitor import lyapunov


class Windowed(NamedTuple):
    """Estimator state: the generation it belongs to and the `lyapunov.StreamState` (or ``None``)."""

    generation: int | None
    state: lyapunov.StreamState | None


EMPTY = Windowed(None, None)


def feed(est: Windowed, generation: int, states: np.ndarray, jacobian_fn, theta, *, method: str,
         window: int, dt: float) -> tuple[Windowed, lyapunov.WindowEstimate, int]:
    """Advance ``est`` by the Jacobians of ``states (hop, state_dim)``.

    Args:
      est: from `EMPTY` or a previous `feed`.
      generation: the block's generation; a change restarts the estimator.
      states: ``(hop, state_dim)`` consecutive states.
      jacobian_fn: a `lyap_monitor.jacobians.JacobianFn` of the robot.
      theta: parameter values the Jacobians are evaluated with.
      method: ``"qr"`` or ``"svd"``.
      window: window length [steps].
      dt: seconds per step.

    Returns:
      ``(new Windowed, WindowEstimate (per second), number of non-finite Jacobians)``.
    """
    state = est.state
    if generation != est.generation or state is None:
        state = lyapunov.stream_init(jacobian_fn.system.tangent_dim, window)
    jacs, finite = jacobian_fn(states, theta)
    state, estimate = lyapunov.stream_update(state, jacs, dt, method=method)
    return Windowed(generation, state), estimate, int(np.sum(~finite))
