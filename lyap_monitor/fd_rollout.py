"""The fd backend's plant derivatives: whole control periods of MuJoCo C, differentiated by batched rollouts.

For states ``x_i`` with the controls ``u_i`` held over the period, `PeriodFD`
returns ``M_i = ∂Φ/∂x`` (n, d, d) and ``N_i = ∂Φ/∂u`` (n, d, nu) of one
period (``substeps`` ``mj_step`` calls from a zero solver warm start) in the
tangent coordinates of ``mjd_transitionFD``'s A matrix: every perturbed start
(``x_i ⊕ ±ε e_j`` with ``u_i``, and ``x_i`` with ``u_i ± ε e_k``, one-sided
at a control limit as ``mjd_transitionFD`` does) is rolled out over the
whole period, all of a call's starts in one ``mujoco.rollout`` call on a
persistent pool of MuJoCo C threads that runs without the GIL; the
controller's derivative is folded in by `lyap_monitor.closed_loop_jacobian.compose`.
A state whose rollouts MuJoCo stopped (a divergence warning and auto-reset,
or any other warning) gets all-NaN ``M`` and ``N``.  Why rollouts of whole
periods, and what they cost: docs/fd_rollout.md.
"""
from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np
from mujoco import rollout

from lyap_monitor import tangent_numpy
from lyap_monitor.systems.mjx_robot import TangentLayout

# Start time [s] of every rollout.  MuJoCo's auto-reset sets the time to 0, and a rollout that
# hits any warning stops stepping: a start time above one timestep tells both apart from a
# period that ran to its end.  Nothing in the physics reads the time.
START_TIME = 1.0
FULLPHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS.value  # the rollouts' state vectors
CTRL = mujoco.mjtState.mjSTATE_CTRL.value  # the rollouts' control vectors


class PlantDerivatives(NamedTuple):
    """``m`` = ∂Φ/∂x (n, d, d) and ``n_u`` = ∂Φ/∂u (n, d, nu) of one period with u held; all NaN
    for a state whose rollouts MuJoCo stopped."""

    m: np.ndarray
    n_u: np.ndarray


def _state_slices(model: mujoco.MjModel) -> dict[str, slice]:
    """Where time, qpos, qvel and act sit in a ``mjSTATE_FULLPHYSICS`` vector."""
    out, start = {}, 0
    for name in ("TIME", "QPOS", "QVEL", "ACT"):
        size = mujoco.mj_stateSize(model, getattr(mujoco.mjtState, f"mjSTATE_{name}").value)
        out[name.lower()] = slice(start, start + size)
        start += size
    return out


def _ctrl_sides(model: mujoco.MjModel, ctrls: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Which of ``u + ε`` and ``u − ε`` stay inside each limited actuator's ctrlrange ((n, nu) each)."""
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    free = ~model.actuator_ctrllimited.astype(bool)
    if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL:
        free[:] = True
    fwd = free | ((ctrls >= lo) & (ctrls + eps <= hi))
    back = free | ((ctrls - eps >= lo) & (ctrls <= hi))
    return fwd, back


class PeriodFD:
    """Plant derivatives of a control period of ``substeps`` steps on ``threads`` MuJoCo C threads.

    ``fd(model, states (n, state_dim), ctrls (n, nu)) -> PlantDerivatives`` for any n ≥ 1, states
    laid out as ``layout`` says (``(qpos, qvel, act, ...)``, the tail ignored); ``eps`` in tangent
    and actuator units.  The cost is ``rollouts_per_state = 1 + (1 + centred)(d + nu)`` rollouts of
    ``substeps`` steps per state.  One caller at a time; the rollouts' arrays of the largest call so
    far are kept for the next.  `close` stops the thread pool (else it stops when the object is
    garbage collected).
    """

    def __init__(self, layout: TangentLayout, nu: int, substeps: int, *, threads: int, eps: float,
                 centred: bool):
        self.layout, self.nu, self.substeps = layout, int(nu), int(substeps)
        self.threads, self.eps, self.centred = int(threads), float(eps), bool(centred)
        self._index = tangent_numpy.qpos_index(layout)
        self._pool = rollout.Rollout(nthread=self.threads if self.threads > 1 else 0)
        self._model: mujoco.MjModel | None = None
        self._datas: list[mujoco.MjData] = []
        self._template = np.empty(0)
        self._slices: dict[str, slice] = {}
        self._buffers: tuple[np.ndarray, ...] = ()  # starts, controls, states of the rollouts, reused
        self.plant_dim = 2 * layout.nv + layout.na  # the plant's tangent directions (no controller state)
        # rows of the K starts per state: the base, then +ε along each of the d state and nu control
        # directions, then (centred) −ε along each: plus rows 1…d+nu, minus rows d+nu+1…
        self.rollouts_per_state = 1 + (1 + self.centred) * (self.plant_dim + self.nu)
        sides = (1.0, -1.0) if self.centred else (1.0,)
        self._delta = np.concatenate([np.zeros((1, self.plant_dim + self.nu))]
                                     + [s * self.eps * np.eye(self.plant_dim + self.nu) for s in sides])
        self._pos_rows = np.flatnonzero(np.any(self._delta[:, :layout.nv] != 0, axis=1))
        self._ctrl_rows = np.flatnonzero(np.any(self._delta[:, self.plant_dim:] != 0, axis=1))

    def close(self) -> None:
        """Stop the pool's threads now (idempotent)."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def _bind(self, model: mujoco.MjModel) -> None:
        """Scratch data (one per thread) and the start-state template of ``model``, kept across calls."""
        if self._model is model:
            return
        self._datas = [mujoco.MjData(model) for _ in range(max(1, self.threads))]
        self._buffers = ()
        self._template = np.empty(mujoco.mj_stateSize(model, FULLPHYSICS))
        mujoco.mj_getState(model, self._datas[0], self._template, FULLPHYSICS)
        self._slices = sl = _state_slices(model)
        # each row's perturbation in FULLPHYSICS coordinates where they simply add (K, nstate)
        nv, d = self.layout.nv, self.plant_dim
        self._added = np.zeros((self.rollouts_per_state, self._template.size))
        self._added[:, sl["qpos"].start + self._index.add_q] = self._delta[:, self._index.add_v]
        self._added[:, sl["qvel"]] = self._delta[:, nv:2 * nv]
        self._added[:, sl["act"]] = self._delta[:, 2 * nv:d]
        # the tangent difference from the difference of the contiguous (qpos, qvel, act) span: the
        # span's columns that simply subtract, then the quaternions' logs (none: the span itself)
        index, nq = self._index, self.layout.nq
        self._span = slice(sl["qpos"].start, sl["act"].stop)
        self._gather = None
        if index.quat_q.size:  # nq > nv: the span's columns of the tangent coordinates
            gather = np.zeros(d, int)
            gather[index.add_v] = index.add_q
            gather[nv:] = nq + np.arange(d - nv)
            self._gather = gather
        self._model = model

    def _rollout_buffers(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Start states (n·K, nstate), controls (n·K, substeps, nu) and states (n·K, substeps, nstate) of
        the rollouts: views of arrays kept across calls (no new allocation per call)."""
        rows = n * self.rollouts_per_state
        if not self._buffers or self._buffers[0].shape[0] < rows:
            size, steps = self._template.size, self.substeps
            self._buffers = (np.empty((rows, size)), np.empty((rows, steps, self.nu)), np.empty((rows, steps, size)))
        return tuple(b[:rows] for b in self._buffers)

    def _starts(self, states: np.ndarray, ctrls: np.ndarray, fwd: np.ndarray, start: np.ndarray) -> np.ndarray:
        """Write the start states of every rollout into ``start`` (n·K, nstate); the held controls (n, K, nu).

        Each start is the state's own FULLPHYSICS vector plus the row's perturbation where the
        coordinates simply add; with quaternions, a row that perturbs a position takes its qpos from
        `tangent_numpy.integrate_pos` (they move on the right of the normalised ones); elsewhere qpos
        is as given.
        """
        lay, sl, index, d = self.layout, self._slices, self._index, self.plant_dim
        nq, nv, na = lay.nq, lay.nv, lay.na
        base = np.empty((len(states), self._template.size))
        base[:] = self._template
        base[:, sl["time"]] = START_TIME
        base[:, sl["qpos"]] = states[:, :nq]
        base[:, sl["qvel"]] = states[:, nq:nq + nv]
        base[:, sl["act"]] = states[:, nq + nv:nq + nv + na]
        start = np.add(base[:, None, :], self._added, out=start.reshape(len(states), *self._added.shape))
        if index.quat_q.size:  # the rows that move a position: qpos ⊕ δ, quaternions included
            start[:, self._pos_rows, sl["qpos"]] = tangent_numpy.integrate_pos(
                index, states[:, None, :nq], self._delta[self._pos_rows, :nv])
        u = ctrls[:, None, :] + self._delta[:, d:]
        if not self.centred:  # backward where the forward side leaves the ctrlrange
            rows = self._ctrl_rows
            u[:, rows] = np.where(fwd[:, None, :], u[:, rows], ctrls[:, None, :] - self._delta[rows, d:])
        return u

    def _prepare(self, model: mujoco.MjModel, states: np.ndarray, ctrls: np.ndarray) -> tuple:
        """``(sides, starts, controls, states buffer)`` of a call's rollouts (`_ctrl_sides`, `_rollout_buffers`)."""
        self._bind(model)
        sides = _ctrl_sides(model, ctrls, self.eps)
        starts, control, out = self._rollout_buffers(len(states))
        control[:] = self._starts(states, ctrls, sides[0], starts).reshape(len(starts), 1, self.nu)
        return sides, starts, control, out

    def _difference(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``a ⊖ b`` (..., d) of FULLPHYSICS states (..., nstate), as `tangent_numpy.differentiate_pos`."""
        span, index = self._span, self._index
        diff = a[..., span] - b[..., span]
        if self._gather is None:
            return diff
        out = diff[..., self._gather]
        if index.quat_q.size:
            q0 = self._slices["qpos"].start
            qa, qb = a[..., q0 + index.quat_q], b[..., q0 + index.quat_q]
            out[..., index.quat_v] = tangent_numpy.quat_difference(qa, qb)
        return out

    def _columns(self, end: np.ndarray, sides) -> np.ndarray:
        """∂Φ/∂(x, u) as rows (n, d + nu, d) from the end states (n, K, nstate); a control's row is
        one-sided where one side leaves the ctrlrange, zero where both do."""
        d, nu, eps = self.plant_dim, self.nu, self.eps
        fwd, back = sides
        if not self.centred:
            rows = self._difference(end[:, 1:], end[:, :1]) / eps
            rows[:, d:] *= np.where(fwd, 1.0, -1.0)[..., None]
            rows[:, d:] *= (fwd | back)[..., None]
            return rows
        rows = self._difference(end[:, 1:1 + d + nu], end[:, 1 + d + nu:]) / (2 * eps)
        i, k = np.nonzero(~(fwd & back))  # controls within ε of a limit: one side, or none
        if i.size:
            plus, minus, base = end[i, 1 + d + k], end[i, 1 + 2 * d + nu + k], end[i, 0]
            one_side = np.where(fwd[i, k, None], self._difference(plus, base), self._difference(base, minus)) / eps
            rows[i, d + k] = np.where((fwd | back)[i, k, None], one_side, 0.0)
        return rows

    def __call__(self, model: mujoco.MjModel, states: np.ndarray, ctrls: np.ndarray) -> PlantDerivatives:
        if self._pool is None:
            raise RuntimeError("PeriodFD used after close()")
        d, n, nstep = self.plant_dim, len(states), self.substeps
        sides, starts, control, out = self._prepare(model, states, ctrls)
        self._pool.rollout([model] * len(starts), self._datas, starts, control,
                           control_spec=CTRL, skip_checks=True, nstep=nstep, state=out)
        end = out[:, -1].reshape(n, self.rollouts_per_state, -1)
        ran = end[..., self._slices["time"].start] > START_TIME + (nstep - 0.5) * model.opt.timestep
        rows = self._columns(end, sides)
        m = np.ascontiguousarray(rows[:, :d].swapaxes(1, 2))
        n_u = np.ascontiguousarray(rows[:, d:].swapaxes(1, 2))
        bad = ~ran.all(axis=1)
        m[bad], n_u[bad] = np.nan, np.nan
        return PlantDerivatives(m, n_u)
