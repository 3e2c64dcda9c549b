"""Does the model explain the data?  One-step prediction residuals of recorded robot states.

For consecutive recorded states ``x_i, x_{i+1}`` (one control period apart)

    r_i = ‖x_{i+1} ⊖ Φ(x_i)‖ / max(‖x_{i+1} ⊖ x_i‖, REST)

with Φ the robot's closed loop stepped by MuJoCo C (the twin of `RobotInfo.step_c`: one
``mujoco.rollout`` call predicts a block's pairs) and
``⊖`` the tangent difference (position, velocity, activation coordinates, as
``mj_differentiatePos``; held ctrl entries excluded).  ``r ≈ 0`` when the
model and the controller spec reproduce the data; ``r ≳ 1`` means the
prediction misses by as much as the state moves in a step, so the spectrum
describes another system.  A window's residual is the median of its ``r_i``.
`THRESHOLD` is where the monitor warns "model does not explain the data".
Pairs whose stamps are not one period apart (a bridged gap) are skipped; a
window's median needs `MIN_PAIRS`, so one pair (a push: a real, unmodelled
impulse) never sets it.  θ may change while the data flow (`Residuals.set_params`):
the change happened between two states the stream does not mark, so each
pair within `CHANGE_SPAN_S` of where the change was learned is judged by
whichever of the old and the new θ explains it best, and the window keeps
its earlier ratios (docs/design.md#the-model-residual-across-a-parameter-change).
`REST` bounds the denominator of a robot (nearly) at rest, so it is judged
by its absolute one-step error there: the same closed loop stepped by MJX
and by MuJoCo C differs by float round-off (the manipulator settling:
‖x_{i+1} ⊖ x_i‖ 3e-10 per step after 7 s, ratio without the bound 1e-9 and
growing tenfold per second), a wrong model by far more (the servo arm with
doubled link masses at rest: about 1e-2 per step).
"""
from __future__ import annotations

import collections
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout

from lyap_monitor import fd_rollout, tangent_numpy

# A window whose median one-step prediction error exceeds half of the state's own change per step.
THRESHOLD = 0.5
# Smallest denominator [tangent norm per step: rad, m, rad/s, m/s mixed]; see the module docstring.
REST = 1e-9
# Fewest ratios of a window with a median: with three or more, one outlying pair cannot set it.
MIN_PAIRS = 3
# [s of stamps] on either side of the newest state when a θ change is learned, where pairs may
# belong to the old or the new θ: the change and the states arrive on separate topics (the
# monitor learns θ from /parameter_events), measured up to 0.2 s apart on a loaded machine.
CHANGE_SPAN_S = 1.0


class _Model(NamedTuple):
    """θ with its MuJoCo model, scratch data, FULLPHYSICS start template and the JAX copy the controller takes."""

    params: dict
    theta: dict
    model: mujoco.MjModel
    data: mujoco.MjData
    template: np.ndarray


def _same(a: dict, b: dict) -> bool:
    return a is b or (a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a))


class Residuals:
    """Per-window model residual of a stream of recorded blocks.

    Args:
      system: a robot `System` (with ``robot``).
      params: θ used for the predictions (`set_params` changes it).
      window: how many of the latest per-step ratios the median covers (``None``: all).
    """

    def __init__(self, system, params, window: int | None):
        self._robot = system.robot
        self._dt_ns = system.dt * 1e9
        self._ratios: collections.deque = collections.deque(maxlen=None if window is None else int(window))
        self._appended = 0  # ratios appended since the window began (index of the next one)
        # (index, stamp [ns] of x_next, x, x_next) of the pairs within CHANGE_SPAN_S of the newest
        self._recent: collections.deque = collections.deque()
        self._generation = None
        self._last: tuple[np.ndarray, int] | None = None  # the newest state and its stamp [ns]
        self._index = tangent_numpy.qpos_index(self._robot.layout)
        self._ctrl = jax.jit(jax.vmap(self._robot.controller, in_axes=(0, None)))
        self._current = self._model(params)
        self._previous: _Model | None = None
        self._previous_until_ns = -np.inf  # pairs up to this stamp may still be of the previous θ

    def _model(self, params) -> _Model:
        model = self._robot.mj_model_for(params)
        data = mujoco.MjData(model)
        template = np.empty(mujoco.mj_stateSize(model, fd_rollout.FULLPHYSICS))
        mujoco.mj_getState(model, data, template, fd_rollout.FULLPHYSICS)
        return _Model(params, {k: jnp.asarray(v) for k, v in params.items()}, model, data, template)

    def _norms(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``‖a ⊖ b‖`` (p,) over the tangent coordinates of states (p, ≥ nq + nv + na)."""
        r = self._robot
        n = r.nq + r.nv + r.na
        dq = tangent_numpy.differentiate_pos(self._index, a[:, :r.nq], b[:, :r.nq])
        return np.sqrt(np.sum(dq ** 2, axis=1) + np.sum((a[:, r.nq:n] - b[:, r.nq:n]) ** 2, axis=1))

    def _pair_ratios(self, m: _Model, xs: np.ndarray, x_next: np.ndarray, ctrls: np.ndarray) -> np.ndarray:
        """``r`` (p,) of the pairs ``xs[i] → x_next[i]`` (p, state_dim) under ``m``'s θ, ``ctrls`` (p, nu)
        its controller's outputs at ``xs``: one period each from a zero warm start, as ``step_c``."""
        r = self._robot
        n = r.nq + r.nv + r.na
        start = np.repeat(m.template[None], len(xs), axis=0)
        start[:, 1:1 + n] = xs[:, :n]  # FULLPHYSICS: time, then qpos, qvel, act
        control = np.repeat(np.asarray(ctrls, np.float64)[:, None, :], r.substeps, axis=1)
        states = np.empty((len(xs), r.substeps, start.shape[1]))
        rollout.rollout([m.model] * len(xs), m.data, start, control, control_spec=fd_rollout.CTRL,
                        nstep=r.substeps, skip_checks=True, state=states)
        return self._norms(x_next, states[:, -1, 1:]) / np.maximum(self._norms(x_next, xs), REST)

    def set_params(self, params) -> None:
        """Predict with ``params`` from now on; a change re-judges the recent pairs (module docstring)."""
        if _same(params, self._current.params):
            return
        new = self._model(params)
        if self._recent:
            xs = np.stack([x for _, _, x, _ in self._recent])
            ctrls = np.asarray(self._ctrl(jnp.asarray(xs), new.theta))
            first = self._appended - len(self._ratios)  # index of the window's oldest ratio
            values = self._pair_ratios(new, xs, np.stack([x_next for *_, x_next in self._recent]), ctrls)
            for (index, *_), value in zip(self._recent, values):
                if index >= first and np.isfinite(value) and value < self._ratios[index - first]:
                    self._ratios[index - first] = value
        self._previous, self._current = self._current, new
        newest = self._last[1] if self._last is not None else -np.inf
        self._previous_until_ns = newest + CHANGE_SPAN_S * 1e9

    def update(self, generation: int, states: np.ndarray, stamps_ns: np.ndarray) -> float:
        """Add a block ``(hop, state_dim)`` with its stamps [ns]; the window's median ratio (NaN if none).

        A new generation (the stream restarted; stamps may start again) starts
        an empty window, judged by the current θ alone.
        """
        if generation != self._generation:
            self._generation, self._last, self._appended, self._previous = generation, None, 0, None
            self._ratios.clear()
            self._recent.clear()
        xs, stamps = np.asarray(states, dtype=np.float64), np.asarray(stamps_ns, dtype=np.int64)
        if self._last is not None:
            xs, stamps = np.concatenate([self._last[0][None], xs]), np.concatenate([[self._last[1]], stamps])
        models = [self._current]
        if self._previous is not None and stamps[0] <= self._previous_until_ns:
            models.append(self._previous)
        pairs = np.flatnonzero(np.abs(np.diff(stamps) - self._dt_ns) < 0.5 * self._dt_ns)  # one period apart
        if pairs.size:
            before, after = xs[pairs], xs[pairs + 1]
            ratios = np.stack([self._pair_ratios(m, before, after, np.asarray(self._ctrl(jnp.asarray(before), m.theta)))
                               for m in models])
            best = np.fmin.reduce(np.where(np.isfinite(ratios), ratios, np.nan), axis=0)  # NaN: none finite
            for i, value in zip(pairs, best):
                if np.isfinite(value):
                    self._append(float(value), int(stamps[i + 1]), xs[i], xs[i + 1])
        self._last = (np.array(xs[-1]), int(stamps[-1]))
        return self.median()

    def _append(self, value: float, stamp_ns: int, x: np.ndarray, x_next: np.ndarray) -> None:
        self._ratios.append(value)
        self._recent.append((self._appended, stamp_ns, np.array(x), np.array(x_next)))
        self._appended += 1
        while self._recent[0][1] < stamp_ns - CHANGE_SPAN_S * 1e9:
            self._recent.popleft()

    @property
    def count(self) -> int:
        """Ratios in the window."""
        return len(self._ratios)

    def median(self) -> float:
        """The window's median ratio (NaN with fewer than `MIN_PAIRS`)."""
        return float(np.median(self._ratios)) if len(self._ratios) >= MIN_PAIRS else float("nan")
