"""The fd backend's plant derivatives: whole control periods of MuJoCo C, differentiated by batched rollouts.

For states ``x_i`` with the controls ``u_i`` held over the period, `PeriodFD`
returns ``M_i = ∂Φ/∂x`` (n, d, d) and ``N_i = ∂Φ/∂u`` (n, d, nu) of one
period (``substeps`` ``mj_step`` calls from a zero solver warm start) in the
tangent coordinates of ``mjd_transitionFD``'s A matrix: every perturbed start
(``x_i ⊕ ±ε e_j`` with ``u_i``, and ``x_i`` with ``u_i ± ε e_k``, one-sided
at a control limit as ``mjd_transitionFD`` does) is rolled out over the
whole period, all of a call's starts in one ``mujoco.rollout`` call on a
persistent pool of MuJoCo C threads that runs without the GIL;
`closed_loop` folds in the controller's derivative, ``dΦ = M + N · ∂u/∂x``.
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
_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
_CTRL = mujoco.mjtState.mjSTATE_CTRL.value


class PlantDerivatives(NamedTuple):
    """``m`` = ∂Φ/∂x (n, d, d) and ``n_u`` = ∂Φ/∂u (n, d, nu) of one period with u held; all NaN
    for a state whose rollouts MuJoCo stopped."""

    m: np.ndarray
    n_u: np.ndarray


def closed_loop(plant: PlantDerivatives, dctrl: np.ndarray) -> np.ndarray:
    """``dΦ = M + N · ∂u/∂x`` (n, d, d) from the plant's derivatives and ``dctrl`` (n, nu, d)."""
    return plant.m + plant.n_u @ dctrl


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
    ``substeps`` steps per state.  One caller at a time.  `close` stops the thread pool (else it
    stops when the object is garbage collected).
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
        d, nu, c = layout.tangent_dim, self.nu, 1 + self.centred
        # rows of the K starts per state: the base, c·d state perturbations, c·nu control ones
        self.rollouts_per_state = 1 + c * (d + nu)
        self._dx = np.zeros((self.rollouts_per_state, d))
        self._dx[1:1 + d] = self.eps * np.eye(d)
        if self.centred:
            self._dx[1 + d:1 + 2 * d] = -self.eps * np.eye(d)
        self._pos_rows = np.flatnonzero(np.any(self._dx[:, :layout.nv] != 0, axis=1))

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
        self._template = np.empty(mujoco.mj_stateSize(model, _FULL))
        mujoco.mj_getState(model, self._datas[0], self._template, _FULL)
        self._slices = _state_slices(model)
        self._model = model

    def _starts(self, states: np.ndarray, ctrls: np.ndarray, sides) -> tuple[np.ndarray, np.ndarray]:
        """Start states (n, K, nstate) and held controls (n, K, nu) of every rollout."""
        lay, sl = self.layout, self._slices
        nq, nv, na, nu, d = lay.nq, lay.nv, lay.na, self.nu, lay.tangent_dim
        n, k = len(states), self.rollouts_per_state
        x = states[:, None, :]
        start = np.empty((n, k, self._template.size))
        start[...] = self._template
        start[..., sl["time"]] = START_TIME
        start[..., sl["qpos"]] = x[..., :nq]  # as given where qpos is not perturbed (no renormalisation)
        start[:, self._pos_rows, sl["qpos"]] = tangent_numpy.integrate_pos(
            self._index, x[..., :nq], self._dx[self._pos_rows, :nv])
        start[..., sl["qvel"]] = x[..., nq:nq + nv] + self._dx[:, nv:2 * nv]
        start[..., sl["act"]] = x[..., nq + nv:nq + nv + na] + self._dx[:, 2 * nv:]
        u = np.repeat(ctrls[:, None, :], k, axis=1)
        first = 1 + (1 + self.centred) * d
        eye = self.eps * np.eye(nu)
        if self.centred:
            u[:, first:first + nu] += eye
            u[:, first + nu:] -= eye
        else:  # backward where the forward side leaves the ctrlrange
            u[:, first:] += np.where(sides[0][:, :, None], 1.0, -1.0) * eye
        return start, u

    def _difference(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``a ⊖ b`` (..., d) of FULLPHYSICS states (..., nstate)."""
        sl = self._slices
        dq = tangent_numpy.differentiate_pos(self._index, a[..., sl["qpos"]], b[..., sl["qpos"]])
        return np.concatenate([dq, a[..., sl["qvel"]] - b[..., sl["qvel"]], a[..., sl["act"]] - b[..., sl["act"]]],
                              axis=-1)

    def _control_columns(self, end: np.ndarray, sides) -> np.ndarray:
        """∂Φ/∂u as rows (n, nu, d) from the end states, one-sided where a side leaves the ctrlrange."""
        d, nu, eps = self.layout.tangent_dim, self.nu, self.eps
        base, first = end[:, :1], 1 + (1 + self.centred) * d
        fwd, back = (s[:, :, None] for s in sides)
        if not self.centred:
            sign = np.where(fwd, 1.0, -1.0)
            return np.where(fwd | back, sign * self._difference(end[:, first:], base) / eps, 0.0)
        plus, minus = end[:, first:first + nu], end[:, first + nu:]
        both = self._difference(plus, minus) / (2 * eps)
        one = np.where(fwd, self._difference(plus, base), self._difference(base, minus)) / eps
        return np.where(fwd & back, both, np.where(fwd | back, one, 0.0))

    def __call__(self, model: mujoco.MjModel, states: np.ndarray, ctrls: np.ndarray) -> PlantDerivatives:
        if self._pool is None:
            raise RuntimeError("PeriodFD used after close()")
        self._bind(model)
        d, nu = self.layout.tangent_dim, self.nu
        n, k, nstep = len(states), self.rollouts_per_state, self.substeps
        sides = _ctrl_sides(model, ctrls, self.eps)
        start, u = self._starts(states, ctrls, sides)
        control = np.ascontiguousarray(np.broadcast_to(u.reshape(n * k, 1, nu), (n * k, nstep, nu)))
        out = np.empty((n * k, nstep, start.shape[-1]))
        self._pool.rollout([model] * (n * k), self._datas, start.reshape(n * k, -1), control,
                           control_spec=_CTRL, skip_checks=True, nstep=nstep, state=out)
        end = out[:, -1].reshape(n, k, -1)
        ran = end[..., self._slices["time"].start] > START_TIME + (nstep - 0.5) * model.opt.timestep
        if self.centred:
            dx = self._difference(end[:, 1:1 + d], end[:, 1 + d:1 + 2 * d]) / (2 * self.eps)
        else:
            dx = self._difference(end[:, 1:1 + d], end[:, :1]) / self.eps
        m = np.ascontiguousarray(dx.swapaxes(1, 2))
        n_u = np.ascontiguousarray(self._control_columns(end, sides).swapaxes(1, 2))
        bad = ~ran.all(axis=1)
        m[bad], n_u[bad] = np.nan, np.nan
        return PlantDerivatives(m, n_u)
