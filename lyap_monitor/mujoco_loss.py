"""The co-optimisation loss on MuJoCo C: rollouts, FD transition Jacobians, FD gradient (no ROS).

The same loss as the MJX path (`lyap_monitor.optimize`, module docstring)::

    loss(θ) = cost(θ) + w · L_λ(θ),   L_λ = mean_{s,i} log|det dΦ(x_i^(s); θ)| / dt   [1/s]

with the same task cost, box map, resolution check and averages over the
starts, but computed without XLA programs of the rollout:

* each rollout ``x_{i+1} = Φ(x_i; θ)`` runs on the robot's MuJoCo C twin
  (the steps of `RobotInfo.step_c`: zero-order-hold control, zero solver warm
  start per period);
* each ``dΦ(x_i)`` is the ``"fd"`` Jacobian of `lyap_monitor.jacobians`:
  ``mjd_transitionFD`` per substep composed by the chain rule, plus the exact
  derivative of the JAX controller (one jitted call per step returns the
  control and its tangent derivative).  Rollout and Jacobians are one pass:
  ``mjd_transitionFD`` leaves the simulation state as it was, so the states
  are bit-identical to a plain `step_c` rollout.  Centred differences for
  robots without contacts (the arm: loss equal to the MJX loss to ~1e-9
  relative), forward differences for contact robots (half the cost; the
  quadruped's L_λ moves by ~0.2 %, see docs/design.md);
* the gradient in the box-mapped parameters ``u`` is central differences,
  ``g_k = (loss(u + h e_k) − loss(u − h e_k)) / 2h``, with ``h`` the task's
  smoothing step ``Task.fd_step`` for tasks whose MJX gradient is ``"fd"``
  (the quadruped: the same smoothed gradient as the MJX path) and
  ``EXACT_FD_STEP`` otherwise (a close approximation of the exact gradient);
* the ``(2K + 1) · S`` rollouts of one gradient (K box-mapped parameters, S
  starts) are independent and run on ``threads`` threads (MuJoCo releases the
  GIL in ``mj_step`` and ``mjd_transitionFD``).

A rollout that MuJoCo flags as diverging (``mjWARN_BADQPOS/QVEL/QACC``: C
MuJoCo then resets the state silently) or whose states or Jacobians are not
finite gives a NaN loss, which `descend` rejects.
"""
from __future__ import annotations

import functools
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Mapping, Sequence

import jax
import jax.flatten_util
import jax.numpy as jnp
import mujoco
import numpy as np

from lyap_monitor.jacobians import has_contacts
from lyap_monitor.systems.base import ParameterError, System

BACKENDS = ("auto", "mjx", "mujoco")
EXACT_FD_STEP = 1e-4  # central-difference step in u for tasks with an exact (AD) MJX gradient
JACOBIAN_EPS = 1e-6   # mjd_transitionFD step, tangent units
_DIVERGED = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
             mujoco.mjtWarning.mjWARN_BADQACC)


def resolve_backend(system: System, backend: str) -> str:
    """``"mjx"`` or ``"mujoco"``: ``"auto"`` picks MuJoCo C for contact robots when JAX runs on the CPU.

    Raises:
      ParameterError: unknown backend, or ``"mujoco"`` for a system without a MuJoCo model.
    """
    if backend not in BACKENDS:
        raise ParameterError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    if backend == "auto":
        return "mujoco" if has_contacts(system) and jax.default_backend() == "cpu" else "mjx"
    if backend == "mujoco" and system.robot is None:
        raise ParameterError(f"the mujoco backend needs a MuJoCo robot; {system.name} is a plain JAX system")
    return backend


def default_threads() -> int:
    """All CPU cores of this host (``os.cpu_count()``)."""
    return os.cpu_count() or 1


@functools.cache
def _jitted(system: System):
    """Per system (hashed by identity): the jitted controller terms and task cost.

    ``control(x (state_dim,), params) -> (ctrl (nu,), ∂ctrl/∂δ (nu, d))`` in
    tangent coordinates; ``cost(x0, states, params) -> (cost, metrics)``.
    """
    robot = system.robot

    def control(x, params):
        ctrl = lambda delta: robot.controller(system.retract(x, delta), params)  # noqa: E731
        zero = jnp.zeros(system.tangent_dim, dtype=x.dtype)
        return ctrl(zero), jax.jacfwd(ctrl)(zero)

    cost = jax.jit(lambda x0, states, params: system.task.cost(x0, states, params, system.dt))
    return jax.jit(control), cost


class MujocoLoss:
    """``loss(params_list) -> [(loss, aux), ...]`` by MuJoCo C rollouts; see the module docstring.

    ``aux`` has the keys of the MJX path's: ``cost``, ``robustness`` (L_λ
    [1/s]), ``n_unresolved`` and the task's ``metrics`` (floats), averaged
    (summed for ``n_unresolved``) over the starts.

    Args:
      system: a robot (``system.robot`` set) with a task (``system.task``).
      horizon_steps: rollout length N.
      x0s: ``(S, state_dim)`` initial states.
      weight: ``w`` [s].
      centred: centred (True) or forward (False) differences for dΦ;
        ``None``: forward for contact robots, centred otherwise.
      threads: rollouts run at once (default: all cores).
      min_log_modulus: the resolution check's bound on log|μ| (`optimize.MIN_LOG_MODULUS`).
    """

    def __init__(self, system: System, horizon_steps: int, x0s, weight: float, *,
                 centred: bool | None = None, threads: int | None = None, min_log_modulus: float = -1.0):
        if system.robot is None:
            raise ValueError(f"the mujoco backend needs a MuJoCo robot; {system.name} is a plain JAX system")
        threads = default_threads() if threads is None else threads
        if int(threads) != threads or threads < 1:
            raise ParameterError(f"threads must be a positive integer; got {threads!r}")
        self.system, self.task = system, system.task
        self.horizon = int(horizon_steps)
        self.x0s = np.atleast_2d(np.asarray(x0s, dtype=np.float64))
        self.weight = float(weight)
        self.centred = (not has_contacts(system)) if centred is None else bool(centred)
        self.threads = int(threads)
        self.min_log_modulus = float(min_log_modulus)
        self._control, self._cost = _jitted(system)

    def rollout(self, model: mujoco.MjModel, params, x0) -> tuple[np.ndarray, np.ndarray, bool]:
        """States ``x_1..x_N (N, state_dim)``, Jacobians ``dΦ(x_0..x_{N-1}) (N, d, d)``, diverged flag."""
        robot, system = self.system.robot, self.system
        d, nu, n = system.tangent_dim, robot.nu, self.horizon
        data = mujoco.MjData(model)
        a, b = np.zeros((d, d)), np.zeros((d, nu))
        states = np.empty((n, system.state_dim))
        jacobians = np.empty((n, d, d))
        x = np.asarray(x0, dtype=np.float64)
        for i in range(n):
            qpos, qvel, t = robot.unpack_state(x)
            ctrl, dctrl = self._control(x, params)
            data.qpos[:], data.qvel[:] = qpos, qvel
            data.qacc_warmstart[:] = 0.0
            data.ctrl[:] = ctrl
            m_acc, n_acc = np.eye(d), np.zeros((d, nu))
            for _ in range(robot.substeps):
                mujoco.mjd_transitionFD(model, data, JACOBIAN_EPS, self.centred, a, b, None, None)
                m_acc, n_acc = a @ m_acc, a @ n_acc + b
                mujoco.mj_step(model, data)
            jacobians[i] = m_acc + n_acc @ np.asarray(dctrl)
            x = robot.pack_state(data.qpos, data.qvel, t + system.dt)
            states[i] = x
        diverged = any(data.warning[w].number > 0 for w in _DIVERGED)
        return states, jacobians, diverged

    def _one(self, model, params, jparams, x0):
        """``(cost, L_λ [1/s], n_unresolved, metrics)`` of one rollout from ``x0``."""
        states, jacobians, diverged = self.rollout(model, jparams, x0)
        if diverged or not (np.all(np.isfinite(states)) and np.all(np.isfinite(jacobians))):
            return np.nan, np.nan, 0, None
        cost, metrics = self._cost(jnp.asarray(x0), jnp.asarray(states), jparams)
        lam = float(np.mean(np.linalg.slogdet(jacobians)[1])) / self.system.dt
        unresolved = 0
        if self.task.check_resolution:
            mu = np.linalg.eigvals(jacobians)
            with np.errstate(divide="ignore"):
                ok = np.all((np.log(np.abs(mu)) >= self.min_log_modulus) & (mu.real > 0), axis=1)
            unresolved = int(np.sum(~ok))
        return float(cost), lam, unresolved, {k: float(v) for k, v in metrics.items()}

    def __call__(self, params_list: Sequence[Mapping[str, np.ndarray]]) -> list[tuple[float, dict]]:
        """``(loss, aux)`` for each full parameter dict, rollouts of all of them over the threads."""
        robot = self.system.robot
        jobs = []
        for params in params_list:
            model = robot.mj_model_for(params)
            jparams = {k: jnp.asarray(v, dtype=jnp.float64) for k, v in params.items()}
            jobs += [(model, params, jparams, x0) for x0 in self.x0s]
        if self.threads == 1 or len(jobs) == 1:
            outs = [self._one(*job) for job in jobs]
        else:
            with ThreadPoolExecutor(min(self.threads, len(jobs))) as pool:
                outs = list(pool.map(lambda job: self._one(*job), jobs))
        s = self.x0s.shape[0]
        return [self._average(outs[j * s:(j + 1) * s]) for j in range(len(params_list))]

    def _average(self, outs) -> tuple[float, dict]:
        costs = np.array([o[0] for o in outs])
        lams = np.array([o[1] for o in outs])
        metrics = [o[3] for o in outs]
        if any(m is None for m in metrics):
            keys = next((m.keys() for m in metrics if m is not None), ())
            mean_metrics = {k: float("nan") for k in keys}
        else:
            mean_metrics = {k: float(np.mean([m[k] for m in metrics])) for k in metrics[0]}
        cost, lam = float(np.mean(costs)), float(np.mean(lams))
        aux = {"cost": cost, "robustness": lam, "n_unresolved": int(sum(o[2] for o in outs)),
               "metrics": mean_metrics}
        return cost + self.weight * lam, aux


def fd_step(task) -> float:
    """Central-difference step in ``u``: the task's smoothing step for ``"fd"`` tasks, else `EXACT_FD_STEP`."""
    return task.fd_step if task.gradient == "fd" else EXACT_FD_STEP


def make_objective(loss: MujocoLoss, params: Mapping[str, np.ndarray], from_unconstrained, step: float):
    """``objective(u) -> (loss, aux, grad)`` for `optimize.descend`: central differences in ``u``.

    ``params``: all parameters (numpy); ``u`` holds the optimised keys only;
    ``from_unconstrained(u)`` maps them to θ.  One call evaluates ``2K + 1``
    parameter sets (K = number of scalar entries of ``u``) in one `MujocoLoss` call.
    """
    def objective(u):
        flat, unravel = jax.flatten_util.ravel_pytree({k: jnp.asarray(v) for k, v in u.items()})
        flat = np.asarray(flat)
        k = flat.shape[0]
        shifts = step * np.concatenate([np.zeros((1, k)), np.eye(k), -np.eye(k)])
        thetas = []
        for delta in shifts:
            theta = from_unconstrained(unravel(jnp.asarray(flat + delta)))
            thetas.append({**params, **{key: np.asarray(v, dtype=np.float64) for key, v in theta.items()}})
        results = loss(thetas)
        losses = np.array([r[0] for r in results])
        grad = {key: np.asarray(v) for key, v in
                unravel(jnp.asarray((losses[1:k + 1] - losses[k + 1:]) / (2 * step))).items()}
        return losses[0], results[0][1], grad
    return objective


def simulate(system: System, params: Mapping[str, np.ndarray], x0, n_steps: int) -> np.ndarray:
    """States ``x_0..x_n (n_steps + 1, state_dim)`` of the robot's MuJoCo C twin from ``x0`` (for figures)."""
    robot = system.robot
    model = robot.mj_model_for(params)
    data = mujoco.MjData(model)
    jparams = {k: jnp.asarray(v, dtype=jnp.float64) for k, v in params.items()}
    states = [np.asarray(x0, dtype=np.float64)]
    for _ in range(int(n_steps)):
        states.append(robot.step_c(model, data, states[-1], jparams))
    return np.stack(states)
