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
  ``g_k = (loss(u + h e_k) − loss(u − h e_k)) / 2h``, with ``h`` (`fd_step`)
  the task's smoothing step ``Task.fd_step`` for tasks whose MJX gradient is
  ``"fd"`` (the quadruped: the same smoothed gradient as the MJX path) and
  ``EXACT_FD_STEP`` otherwise (a close approximation of the exact gradient),
  unless the caller gives ``h``;
  or, with ``differences="forward"``, ``(loss(u + h e_k) − loss(u)) / h``:
  K + 1 instead of 2K + 1 loss evaluations, the gradient of the same
  h-smoothed loss taken half a step on (docs/design.md#forward-difference-gradients;
  the quadruped's default);
* the ``(2K + 1) · S`` (or ``(K + 1) · S``) rollouts of one gradient (K box-mapped parameters, S
  starts) advance in lockstep: one batched controller call per step for all
  of them, their C work split over ``threads`` threads (MuJoCo releases the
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

from lyap_monitor import jacobians
from lyap_monitor.choices import GRADIENT_DIFFERENCES  # noqa: F401  (re-exported: 2K + 1 or K + 1 losses)
from lyap_monitor.choices import LOSS_BACKENDS as BACKENDS  # ("auto", "mjx", "mujoco")
from lyap_monitor.jacobians import closed_loop_fd, has_contacts, mjx_unsupported
from lyap_monitor.systems.base import ParameterError, System
from lyap_monitor.systems.mjx_robot import MjxUnsupportedError, diverged

EXACT_FD_STEP = 1e-4  # central-difference step in u for tasks with an exact (AD) MJX gradient
JACOBIAN_EPS = 1e-6   # mjd_transitionFD step, tangent units
JACOBIAN_BLOCK_ENTRIES = 2**22  # Jacobian entries held at once by MujocoLoss.rollouts (32 MB)


def resolve_backend(system: System, backend: str) -> str:
    """``"mjx"`` or ``"mujoco"`` for ``system``.

    ``"auto"`` is the monitor's rule (`lyap_monitor.jacobians.resolve_backend`):
    MuJoCo C for every MuJoCo robot when JAX runs on the CPU, and on an
    accelerator for models MJX cannot run (implicit integrator, collision pairs
    or cone settings MJX lacks), else MJX.  On a CPU the C
    path compiles nothing and reaches the MJX path's result in less time for
    the iteration counts of the tasks (docs/design.md#auto-backend-on-a-cpu);
    on an accelerator MJX batches the rollouts.

    Raises:
      ParameterError: unknown backend, or ``"mujoco"`` for a system without a MuJoCo model.
      MjxUnsupportedError: ``"mjx"`` for a model MJX cannot run (one line naming the feature).
    """
    if backend not in BACKENDS:
        raise ParameterError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    if backend == "auto":
        return "mujoco" if jacobians.resolve_backend(system, "auto") == "fd" else "mjx"
    if backend == "mujoco" and system.robot is None:
        raise ParameterError(f"the mujoco backend needs a MuJoCo robot; {system.name} is a plain JAX system")
    if backend == "mjx" and system.robot is not None:
        feature = mjx_unsupported(system)
        if feature:
            raise MjxUnsupportedError(f"the mjx backend cannot run model {system.name!r}: MJX does not implement "
                                      f"{feature}; use backend mujoco (--backend mujoco: MuJoCo C rollouts, "
                                      "which step every model MuJoCo can)")
    return backend


def default_threads() -> int:
    """All CPU cores of this host (``os.cpu_count()``)."""
    return os.cpu_count() or 1


@functools.cache
def _jitted(system: System):
    """Per system (hashed by identity): the jitted, batched controller terms and task cost.

    ``control(xs (J, state_dim), params (leading J)) -> (ctrl (J, nu), ∂ctrl/∂δ (J, nu, d))``
    in tangent coordinates, one call for all J rollouts of a step;
    ``cost(x0, states, params) -> (cost, metrics)``.
    """
    robot = system.robot

    def control(x, params):
        ctrl = lambda delta: robot.controller(system.retract(x, delta), params)  # noqa: E731
        zero = jnp.zeros(system.tangent_dim, dtype=x.dtype)
        return ctrl(zero), jax.jacfwd(ctrl)(zero)

    cost = jax.jit(lambda x0, states, params: system.task.cost(x0, states, params, system.dt))
    return jax.jit(jax.vmap(control)), cost


class MujocoLoss:
    """``loss(params_list) -> [(loss, aux), ...]`` by MuJoCo C rollouts; see the module docstring.

    ``aux`` has the keys of the MJX path's: ``cost``, ``robustness`` (L_λ
    [1/s]), ``n_unresolved`` and the task's ``metrics`` (floats), averaged
    (summed for ``n_unresolved``) over the starts.

    The rollouts of one call advance in lockstep: per control step one
    batched controller call for all of them (a JAX dispatch costs more than a
    contact-free C step), then each rollout's substeps and FD Jacobians in C,
    split over the threads (docs/design.md#lockstep-rollouts).

    Args:
      system: a robot (``system.robot`` set) with a task (``system.task``).
      horizon_steps: rollout length N.
      x0s: ``(S, state_dim)`` initial states.
      weight: ``w`` [s].
      centred: centred (True) or forward (False) differences for dΦ;
        ``None``: forward for contact robots, centred otherwise.
      threads: threads sharing the C work of a step (default: all cores).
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

    def rollouts(self, models: Sequence[mujoco.MjModel], params_list: Sequence[Mapping[str, np.ndarray]],
                 x0s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """J rollouts of N steps in lockstep; rollout j uses ``models[j]`` (= ``mj_model_for(params_list[j])``).

        Only what the loss needs of each Jacobian ``dΦ(x_i)`` is kept (not the
        ``(J, N, d, d)`` array: 300 MB for the spider's 19 rollouts).

        Returns:
          states ``x_1..x_N (J, N, state_dim)``, ``log|det dΦ(x_0..x_{N-1})| (J, N)`` (per step),
          the number of Jacobians failing the resolution check ``(J,)`` (0 unless the task
          checks it) and the failed flags ``(J,)``: MuJoCo's bad qpos/qvel/qacc warnings or
          a non-finite Jacobian.
        """
        robot, system = self.system.robot, self.system
        n_jobs, d, n = len(models), system.tangent_dim, self.horizon
        xs = np.array(x0s, dtype=np.float64).reshape(n_jobs, system.state_dim)
        stacked = {k: jnp.asarray(np.stack([np.asarray(p[k], np.float64) for p in params_list]))
                   for k in params_list[0]}
        datas = [mujoco.MjData(m) for m in models]
        states = np.empty((n_jobs, n, system.state_dim))
        logdets = np.empty((n_jobs, n))
        unresolved = np.zeros(n_jobs, dtype=np.int64)
        # The Jacobians of a block of steps, reduced together (numpy's per-call cost exceeds a small d's work).
        block = max(1, min(n, JACOBIAN_BLOCK_ENTRIES // (n_jobs * d * d)))
        jac = np.empty((n_jobs, block, d, d))
        chunks = [c for c in np.array_split(np.arange(n_jobs), min(self.threads, n_jobs)) if len(c)]
        scratch = [(np.zeros((d, d)), np.zeros((d, robot.nu))) for _ in chunks]
        n_state = robot.nq + robot.nv + robot.na

        def advance(i, chunk, a, b, ctrl, dctrl):
            """Step ``i`` of the rollouts in ``chunk``: substeps with their FD Jacobians, into ``jac[:, i % block]``."""
            for j in chunk:
                model, data = models[j], datas[j]
                robot.load_c(data, xs[j])
                data.ctrl[:] = ctrl[j]
                jac[j, i % block] = closed_loop_fd(model, data, robot.substeps, JACOBIAN_EPS, self.centred,
                                                   dctrl[j], a, b)
                x = states[j, i]
                x[:] = xs[j]
                x[:robot.nq], x[robot.nq:robot.nq + robot.nv] = data.qpos, data.qvel
                x[robot.nq + robot.nv:n_state] = data.act
                if robot.has_clock:
                    x[-1] += system.dt

        def reduce(first, last):
            """log|det| and the resolution check of the Jacobians of steps ``first..last-1``."""
            js = jac[:, :last - first]
            finite = np.all(np.isfinite(js), axis=(2, 3))
            js = np.where(finite[..., None, None], js, np.eye(d))
            logdets[:, first:last] = np.where(finite, np.linalg.slogdet(js)[1], np.nan)
            if self.task.check_resolution:
                mu = np.linalg.eigvals(js)
                with np.errstate(divide="ignore"):
                    ok = np.all((np.log(np.abs(mu)) >= self.min_log_modulus) & (mu.real > 0), axis=-1)
                unresolved[:] += np.sum(~ok & finite, axis=1)

        pool = ThreadPoolExecutor(len(chunks)) if len(chunks) > 1 else None
        try:
            for i in range(n):
                ctrl, dctrl = (np.asarray(v) for v in self._control(jnp.asarray(xs), stacked))
                if pool is None:
                    advance(i, chunks[0], *scratch[0], ctrl, dctrl)
                else:
                    for done in [pool.submit(advance, i, c, *sc, ctrl, dctrl) for c, sc in zip(chunks, scratch)]:
                        done.result()
                xs = states[:, i]
                if (i + 1) % block == 0 or i + 1 == n:
                    reduce(i + 1 - ((i % block) + 1), i + 1)
        finally:
            if pool is not None:
                pool.shutdown()
        failed = np.array([diverged(data) for data in datas])
        failed |= ~np.all(np.isfinite(states), axis=(1, 2)) | ~np.all(np.isfinite(logdets), axis=1)
        return states, logdets, unresolved, failed

    def _terms(self, x0, states, logdets, unresolved, failed, jparams):
        """``(cost, L_λ [1/s], n_unresolved, metrics)`` of one rollout from ``x0``."""
        if failed:
            return np.nan, np.nan, 0, None
        cost, metrics = self._cost(jnp.asarray(x0), jnp.asarray(states), jparams)
        lam = float(np.mean(logdets)) / self.system.dt
        return float(cost), lam, int(unresolved), {k: float(v) for k, v in metrics.items()}

    def __call__(self, params_list: Sequence[Mapping[str, np.ndarray]]) -> list[tuple[float, dict]]:
        """``(loss, aux)`` for each full parameter dict: all ``len(params_list) · S`` rollouts in one lockstep pass."""
        robot, s = self.system.robot, self.x0s.shape[0]
        models = [robot.mj_model_for(params) for params in params_list]
        jparams = [{k: jnp.asarray(v, dtype=jnp.float64) for k, v in params.items()} for params in params_list]
        terms = self.rollouts([m for m in models for _ in range(s)], [p for p in params_list for _ in range(s)],
                              np.tile(self.x0s, (len(params_list), 1)))
        outs = [self._terms(self.x0s[j % s], *(t[j] for t in terms), jparams[j // s]) for j in range(len(models) * s)]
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


def fd_step(task, step: float | None = None) -> float:
    """The finite-difference step in ``u``: ``step`` if given (checked), else the task's default.

    The default is the task's smoothing step ``Task.fd_step`` for ``"fd"``
    tasks, else `EXACT_FD_STEP`; a given ``step`` must be a positive number
    (a `ParameterError` otherwise).
    """
    if step is None:
        return task.fd_step if task.gradient == "fd" else EXACT_FD_STEP
    if not (np.isfinite(step) and step > 0):
        raise ParameterError(f"the finite-difference step must be a positive number; got {step!r}")
    return float(step)


def check_gradient_differences(differences: str) -> str:
    """``differences`` if it is one of `GRADIENT_DIFFERENCES`, else a `ParameterError`."""
    if differences not in GRADIENT_DIFFERENCES:
        raise ParameterError(f"gradient differences must be one of {', '.join(GRADIENT_DIFFERENCES)}; "
                             f"got {differences!r}")
    return differences


def fd_shifts(k: int, step: float, differences: str) -> np.ndarray:
    """The points ``u + shift`` of a finite-difference gradient in ``k`` variables, ``(2k + 1 | k + 1, k)``.

    Row 0 is ``u`` itself; then ``+step·e_i``, and for ``"central"`` ``−step·e_i``.
    """
    check_gradient_differences(differences)
    rows = [np.zeros((1, k)), np.eye(k)] + ([-np.eye(k)] if differences == "central" else [])
    return step * np.concatenate(rows)


def fd_gradient(losses: np.ndarray, step: float, differences: str) -> np.ndarray:
    """``(k,)`` gradient from the losses at `fd_shifts`' points (the same ``step`` and ``differences``)."""
    k = (losses.shape[0] - 1) // (2 if differences == "central" else 1)
    if differences == "central":
        return (losses[1:k + 1] - losses[k + 1:]) / (2 * step)
    return (losses[1:] - losses[0]) / step


def make_objective(loss: MujocoLoss, params: Mapping[str, np.ndarray], from_unconstrained, step: float,
                   differences: str = "central"):
    """``objective(u) -> (loss, aux, grad)`` for `optimize.descend`: finite differences in ``u``.

    ``params``: all parameters (numpy); ``u`` holds the optimised keys only;
    ``from_unconstrained(u)`` maps them to θ.  One call evaluates ``2K + 1``
    (``"central"``) or ``K + 1`` (``"forward"``) parameter sets (K = number of
    scalar entries of ``u``) in one `MujocoLoss` call (`fd_shifts`).
    """
    def objective(u):
        flat, unravel = jax.flatten_util.ravel_pytree({k: jnp.asarray(v) for k, v in u.items()})
        flat = np.asarray(flat)
        shifts = fd_shifts(flat.shape[0], step, differences)
        results = loss([_full_params(params, from_unconstrained(unravel(jnp.asarray(flat + delta))))
                        for delta in shifts])
        losses = np.array([r[0] for r in results])
        grad = {key: np.asarray(v) for key, v in
                unravel(jnp.asarray(fd_gradient(losses, step, differences))).items()}
        return losses[0], results[0][1], grad
    return objective


def make_value(loss: MujocoLoss, params: Mapping[str, np.ndarray], from_unconstrained):
    """``value(u) -> (loss, aux)`` for `optimize.descend`'s last proposal: one parameter set, no gradient.

    Equals the first two outputs of `make_objective`'s ``objective(u)``.
    """
    def value(u):
        theta = from_unconstrained({k: jnp.asarray(v) for k, v in u.items()})
        return loss([_full_params(params, theta)])[0]
    return value


def _full_params(params: Mapping[str, np.ndarray], theta: Mapping) -> dict[str, np.ndarray]:
    return {**params, **{key: np.asarray(v, dtype=np.float64) for key, v in theta.items()}}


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
