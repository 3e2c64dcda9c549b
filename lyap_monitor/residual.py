"""Does the model explain the data?  One-step prediction residuals of recorded robot states.

For consecutive recorded states ``x_i, x_{i+1}`` (one control period apart)

    r_i = ‖x_{i+1} ⊖ Φ(x_i)‖ / max(‖x_{i+1} ⊖ x_i‖, REST)

with Φ the robot's closed loop stepped by MuJoCo C (`RobotInfo.step_c`) and
``⊖`` the tangent difference (position, velocity, activation coordinates, as
``mj_differentiatePos``; held ctrl entries excluded).  ``r ≈ 0`` when the
model and the controller spec reproduce the data; ``r ≳ 1`` means the
prediction misses by as much as the state moves in a step, so the spectrum
describes another system.  A window's residual is the median of its ``r_i``.
`THRESHOLD` is where the monitor warns "model does not explain the data".
Pairs whose stamps are not one period apart (a bridged gap) are skipped.
`REST` bounds the denominator of a robot (nearly) at rest, so it is judged
by its absolute one-step error there: the same closed loop stepped by MJX
and by MuJoCo C differs by float round-off (the manipulator settling:
‖x_{i+1} ⊖ x_i‖ 3e-10 per step after 7 s, ratio without the bound 1e-9 and
growing tenfold per second), a wrong model by far more (the servo arm with
doubled link masses at rest: about 1e-2 per step).
"""
from __future__ import annotations

import collections

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# A window whose median one-step prediction error exceeds half of the state's own change per step.
THRESHOLD = 0.5
# Smallest denominator [tangent norm per step: rad, m, rad/s, m/s mixed]; see the module docstring.
REST = 1e-9


class Residuals:
    """Per-window model residual of a stream of recorded blocks.

    Args:
      system: a robot `System` (with ``robot``).
      params: θ used for the predictions.
      window: how many of the latest per-step ratios the median covers (``None``: all).
    """

    def __init__(self, system, params, window: int | None):
        robot = system.robot
        self._robot, self._params = robot, params
        self._model = robot.mj_model_for(params)
        self._data = mujoco.MjData(self._model)
        self._dt_ns = system.dt * 1e9
        self._ratios: collections.deque = collections.deque(maxlen=None if window is None else int(window))
        self._generation = None
        self._last: tuple[np.ndarray, np.ndarray, int] | None = None
        self._dq = np.empty(robot.nv)
        self._ctrl = jax.jit(jax.vmap(robot.controller, in_axes=(0, None)))
        self._theta = {k: jnp.asarray(v) for k, v in params.items()}

    def _diff(self, a: np.ndarray, b: np.ndarray) -> float:
        """``‖a ⊖ b‖`` over the tangent coordinates."""
        r = self._robot
        mujoco.mj_differentiatePos(self._model, self._dq, 1.0, b[:r.nq], a[:r.nq])
        n = r.nq + r.nv + r.na
        return float(np.sqrt(self._dq @ self._dq + np.sum((a[r.nq:n] - b[r.nq:n]) ** 2)))

    def ratio(self, x: np.ndarray, x_next: np.ndarray, ctrl: np.ndarray) -> float:
        """``r`` of one pair, ``ctrl`` = the controller's output at ``x``."""
        predicted = self._robot.step_c(self._model, self._data, x, self._params, ctrl)
        return self._diff(x_next, predicted) / max(self._diff(x_next, x), REST)

    def update(self, generation: int, states: np.ndarray, stamps_ns: np.ndarray) -> float:
        """Add a block ``(hop, state_dim)`` with its stamps [ns]; the window's median ratio (NaN if none).

        A new generation (the stream restarted) starts an empty window.
        """
        if generation != self._generation:
            self._generation, self._last = generation, None
            self._ratios.clear()
        ctrls = np.asarray(self._ctrl(jnp.asarray(states), self._theta))
        for x, ctrl, stamp in zip(states, ctrls, stamps_ns):
            if self._last is not None and abs(stamp - self._last[2] - self._dt_ns) < 0.5 * self._dt_ns:
                value = self.ratio(self._last[0], x, self._last[1])
                if np.isfinite(value):
                    self._ratios.append(value)
            self._last = (np.array(x), ctrl, int(stamp))
        return self.median()

    @property
    def count(self) -> int:
        """Ratios in the window."""
        return len(self._ratios)

    def median(self) -> float:
        """The window's median ratio (NaN if none)."""
        return float(np.median(self._ratios)) if self._ratios else float("nan")
