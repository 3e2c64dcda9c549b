"""Tangent-space Jacobians dΦ(x) of a system's step, by MJX autodiff or MuJoCo C finite differences.

Every backend returns, for states ``(n, state_dim)``, the square Jacobians
``(n, d, d)`` with ``d = system.tangent_dim`` in the coordinates of
`lyap_monitor.systems.mjx_robot` (those of ``mjd_transitionFD``'s A matrix),
and a boolean mask ``finite (n,)``.  A Jacobian with a NaN or inf entry is
never dropped or repaired silently: it is returned as computed, flagged
``False``, and the estimators in `lyap_monitor.lyapunov` exclude it.

Backends
--------
``"auto"`` (what the monitor and ``lyap bag`` default to)
    `resolve_backend`: ``"fd"`` for every MuJoCo robot when JAX runs on the
    CPU, and on an accelerator for models MJX cannot run; ``"mjx"`` otherwise
    (plain JAX systems, MuJoCo robots on an accelerator).  On a CPU the
    ``"fd"`` backend compiles almost nothing (a node's start-up in seconds
    instead of the MJX Jacobian's tracing and compile) and steps every model
    MuJoCo can (docs/design.md#the-monitors-auto-backend).

``"mjx"``
    ``jacfwd`` of ``δ ↦ Φ(x ⊕ δ) ⊖ Φ(x)`` (`lyapunov.tangent_jacobian`),
    jit-compiled once per batch size; ``params`` are traced, so new values never
    recompile (`JacobianFn.n_traces` counts compilations).  Batching over
    states (``batch=``):

    * ``"vmap"`` — ``jit(vmap(jacfwd))``: the natural choice on a GPU and for
      contact-free models on the CPU;
    * ``"map"`` — ``jit(lax.map(jacfwd))``: sequential inside one XLA call;
    * ``"auto"`` (default) — `lyap_monitor.parallel.resolve_batch`: ``"map"``
      when the model has contacts and JAX runs on the CPU, where the vmapped
      form stalls (docs/design.md#vmap-or-laxmap), else ``"vmap"``.

``"fd"`` (robots only)
    MuJoCo C finite differences of whole control periods
    (`lyap_monitor.fd_rollout`): ``M = ∂Φ/∂x`` and ``N = ∂Φ/∂u`` of the
    period with the control held, from batched ``mujoco.rollout`` calls of
    every perturbed start (forward or centred differences, ``eps`` in
    tangent units) on ``threads`` MuJoCo C threads that run without the GIL,
    then the controller folded in,

        dΦ = M + N · ∂ctrl/∂x,

    where ``∂ctrl/∂x`` (nu, d) is the exact forward-mode derivative of the JAX
    controller in tangent coordinates (``jacfwd`` of ``δ ↦ ctrl(x ⊕ δ)``,
    vmapped over the states of a call, `JacobianFn.controller_terms`).  The
    gait clock t is not a tangent direction: it only enters through the
    controller's value at the period's start.  Each period starts from a
    zero solver warm start, like ``System.step``.  Any number of states per
    call; the cost is a fixed number of rollouts per state
    (docs/fd_rollout.md, with the thread scaling measured).
"""
from __future__ import annotations

import functools
from typing import Mapping, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from lyap_monitor import closed_loop_jacobian, fd_rollout, lyapunov, parallel
from lyap_monitor.choices import FD_DIFFERENCES  # noqa: F401  (re-exported: centred or forward)
from lyap_monitor.choices import JACOBIAN_BACKEND_CHOICES as BACKEND_CHOICES  # "auto" + BACKENDS
from lyap_monitor.choices import JACOBIAN_BACKENDS as BACKENDS  # ("mjx", "fd")
from lyap_monitor.systems.base import System
from lyap_monitor.systems.mjx_robot import MjxUnsupportedError, clear_divergence, diverged

CONTROLLER_CHUNK = 128  # states per jitted call of the fd controller derivative (128 cost what 32 did)


@functools.cache
def mjx_unsupported(system: System) -> str:
    """The feature of the robot's nominal model that MJX does not implement, or ``""`` if MJX can run it.

    Cached per system (hashed by identity): building the MJX model costs up to seconds.
    """
    try:
        system.robot.mjx_model_for(system.params)
    except MjxUnsupportedError as exc:
        return exc.feature
    return ""


def resolve_backend(system: System, backend: str) -> str:
    """``"mjx"`` or ``"fd"`` for ``backend`` in `BACKEND_CHOICES` (see the module docstring for ``"auto"``)."""
    if backend not in BACKEND_CHOICES:
        raise ValueError(f"backend must be one of {BACKEND_CHOICES}; got {backend!r}")
    if backend != "auto":
        return backend
    if system.robot is not None and (jax.default_backend() == "cpu" or mjx_unsupported(system)):
        return "fd"
    return "mjx"


class Jacobians(NamedTuple):
    """Jacobians ``(n, d, d)`` (numpy float64) and ``finite (n,)`` (False = has NaN/inf)."""

    jacobians: np.ndarray
    finite: np.ndarray


def has_contacts(system: System) -> bool:
    """Whether the robot's MuJoCo model can generate contacts (False for plain systems)."""
    if system.robot is None:
        return False
    model = system.robot.mj_model
    if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT:
        return False
    return bool(np.any(model.geom_contype) and np.any(model.geom_conaffinity))


def _as_jax_params(params: Mapping) -> dict:
    """float64 JAX arrays of ``params``; host values are converted by numpy and put (no XLA program)."""
    return {k: v if isinstance(v, jax.Array) and v.dtype == jnp.float64 else jax.device_put(np.asarray(v, np.float64))
            for k, v in params.items()}


def _finite(jacobians: np.ndarray) -> np.ndarray:
    return np.all(np.isfinite(jacobians), axis=(1, 2))


class JacobianFn:
    """``fn(states (n, state_dim), params) -> Jacobians``; see the module docstring.

    Attributes:
      system, backend and batch (both resolved), centred, eps, threads.
      any_batch: every batch size runs without a new compile and gives each state the same values
        (``fd``), so a subsample is computed in one call.
      n_traces: how many times the JAX part was traced (compiled); stays
        constant when only parameter values change.
    """

    def __init__(self, system: System, backend: str, batch: str, centred: bool, eps: float, threads: int):
        backend = resolve_backend(system, backend)
        if backend == "fd" and system.robot is None:
            raise ValueError(f"the fd backend needs a MuJoCo robot; {system.name} is a plain system")
        if not (np.isfinite(eps) and eps > 0):
            raise ValueError(f"eps must be a positive number; got {eps!r}")
        if int(threads) != threads or threads < 1:
            raise ValueError(f"threads must be a positive integer; got {threads!r}")
        batch = parallel.resolve_batch(batch, contacts=has_contacts(system))
        self.system, self.backend, self.batch = system, backend, batch
        self.centred, self.eps, self.threads = bool(centred), float(eps), int(threads)
        self.any_batch = backend == "fd"  # padded controller chunks, per-state rollouts: no compile per size
        self.n_traces = 0
        self._mjx_batched = jax.jit(self._mjx_batch)
        self._ctrl_terms = jax.jit(self._controller_terms, compiler_options=lyapunov.SMALL_PROGRAM_OPTIONS)
        self._fd_models: dict[bytes, mujoco.MjModel] = {}
        self._jax_params_cache: tuple = (None, None)
        # the MuJoCo C thread pool and scratch data, kept across calls (a thread start costs ms)
        robot = system.robot
        self._plant = (fd_rollout.PeriodFD(robot.layout, robot.nu, robot.substeps, threads=self.threads,
                                           eps=self.eps, centred=self.centred) if backend == "fd" else None)

    # -- MJX ------------------------------------------------------------------
    def _single(self, x, params):
        s = self.system
        robot = s.robot is not None
        return lyapunov.tangent_jacobian(lambda y: s.step(y, params), x,
                                         s.retract if robot else None, s.difference if robot else None)

    def _mjx_batch(self, states, params):
        self.n_traces += 1  # Python side effect: runs once per trace only
        return parallel.vmap_or_map(lambda x: self._single(x, params), states, self.batch)

    # -- FD -------------------------------------------------------------------
    def _controller_terms(self, states, params):
        """ctrl (n, nu), ∂ctrl/∂x (n, nu, d) and ∂c'/∂x (n, nc, d) in tangent coordinates, in one call."""
        self.n_traces += 1
        return jax.vmap(lambda x: closed_loop_jacobian.controller_terms(self.system, x, params))(states)

    def _jax_params(self, params) -> dict:
        """`_as_jax_params` of ``params``, kept for the next call with the same values (a put costs
        about 0.2 ms an array, several times the controller's derivative of a small batch)."""
        key = tuple((k, np.asarray(v, np.float64).tobytes()) for k, v in params.items())
        if key != self._jax_params_cache[0]:
            self._jax_params_cache = (key, _as_jax_params(params))
        return self._jax_params_cache[1]

    def _fd_model(self, params) -> mujoco.MjModel:
        robot = self.system.robot
        key = b"".join(np.asarray(params[k], np.float64).tobytes() for k in robot.hardware_keys)
        if key not in self._fd_models:
            self._fd_models = {key: robot.mj_model_for(params)}  # keep the latest only
        return self._fd_models[key]

    def controller_terms(self, states: np.ndarray, params) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """ctrl (n, nu), ∂ctrl/∂x (n, nu, d) and ∂c'/∂x (n, nc, d) in tangent coordinates at ``states``
        (n, state_dim).

        Jitted calls over chunks of `CONTROLLER_CHUNK` states (the last one
        padded by repeating its last state): one program whatever n, and each
        state's values do not depend on the other states of the call (XLA's
        rounding does depend on the batch shape, and forward differences
        through contacts amplify it).
        """
        n, c = len(states), CONTROLLER_CHUNK
        padded = np.concatenate([states, np.repeat(states[-1:], -n % c, axis=0)])
        jparams = self._jax_params(params)
        parts = [self._ctrl_terms(jax.device_put(padded[i:i + c]), jparams) for i in range(0, n, c)]
        return tuple(np.concatenate([np.asarray(p[j]) for p in parts])[:n] for j in (0, 1, 3))

    def plant_derivatives(self, states: np.ndarray, params, ctrls: np.ndarray) -> fd_rollout.PlantDerivatives:
        """``M`` (n, d, d) and ``N`` (n, d, nu) of one period from ``states`` with ``ctrls`` (n, nu) held
        (`lyap_monitor.fd_rollout`), on the model of ``params``'s hardware."""
        return self._plant(self._fd_model(params), states, ctrls)

    def _fd(self, states: np.ndarray, params) -> np.ndarray:
        ctrls, dctrl, dnext = self.controller_terms(states, params)
        plant = self.plant_derivatives(states, params, ctrls)
        return closed_loop_jacobian.compose(plant.m, plant.n_u, dctrl, dnext)

    def close(self) -> None:
        """Stop the fd backend's MuJoCo threads now (else when garbage collected); idempotent.

        Only when no call is in flight; a later call raises ``RuntimeError``.
        """
        if self._plant is not None:
            self._plant.close()

    # -- public ---------------------------------------------------------------
    def device_jacobians(self, states: jax.Array, params) -> jax.Array:
        """MJX Jacobians ``(n, d, d)`` left on the device (no host copy, no finite mask).

        For batch work and device benchmarks; ``states`` is ``(n, state_dim)``.
        """
        if self.backend != "mjx":
            raise ValueError("device_jacobians needs the mjx backend")
        return self._mjx_batched(jnp.asarray(states, dtype=jnp.float64), _as_jax_params(params))

    def __call__(self, states, params) -> Jacobians:
        states = np.atleast_2d(np.asarray(states, dtype=np.float64))
        if states.shape[1] != self.system.state_dim:
            raise ValueError(f"states must be (n, {self.system.state_dim}); got {states.shape}")
        if self.backend == "mjx":
            jac = np.asarray(self._mjx_batched(jnp.asarray(states), _as_jax_params(params)))
        else:
            jac = self._fd(states, params)
        return Jacobians(jac, _finite(jac))


def closed_loop_fd(model: mujoco.MjModel, data: mujoco.MjData, substeps: int, eps: float, centred: bool,
                   dctrl: np.ndarray, a: np.ndarray, b: np.ndarray, dnext: np.ndarray | None = None) -> np.ndarray:
    """dΦ (d, d) of one control period from the state in ``data`` (ctrl set), leaving ``data`` one period on.

    Per substep ``mjd_transitionFD`` gives ``A (d, d)``, ``B (d, nu)`` (written into the scratch
    ``a``, ``b``), then ``mj_step`` advances; the chain rule composes them, and the held control's
    tangent derivative ``dctrl (nu, d)`` folds in: ``dΦ = M + N · dctrl``; with a controller state,
    ``dnext (nc, d)`` (∂c'/∂x) completes the augmented map (`closed_loop_jacobian.compose`).  All NaN where MuJoCo
    flagged a diverging state meanwhile (`mjx_robot.diverged`: it auto-reset the data to qpos0).
    One state per call: the ``mujoco`` optimiser's loss (`lyap_monitor.mujoco_loss`) uses it; the
    ``fd`` backend differentiates whole periods in batches instead (`lyap_monitor.fd_rollout`).
    """
    clear_divergence(data)
    for sub in range(substeps):
        mujoco.mjd_transitionFD(model, data, eps, centred, a, b, None, None)
        m_acc, n_acc = (a.copy(), b.copy()) if sub == 0 else (a @ m_acc, a @ n_acc + b)
        mujoco.mj_step(model, data)
    dnext = np.zeros((0, dctrl.shape[1])) if dnext is None else dnext
    if diverged(data):
        return np.full((dctrl.shape[1],) * 2, np.nan)
    return closed_loop_jacobian.compose(m_acc, n_acc, dctrl, dnext)


def make_jacobian_fn(system: System, backend: str = "mjx", *, batch: str = "auto",
                     centred: bool = True, eps: float = 1e-6, threads: int = 1) -> JacobianFn:
    """Build the Jacobian function of ``system`` once; call it as ``fn(states, params)``.

    Args:
      system: a registered `System` (``"fd"`` needs an MJX robot).
      backend: ``"auto"``, ``"mjx"`` or ``"fd"`` (`resolve_backend`).
      batch: ``"auto"``, ``"vmap"`` or ``"map"`` (``"mjx"`` only).
      centred: centred (True) or forward (False) differences (``"fd"`` only).
      eps: finite-difference step in tangent units (``"fd"`` only).
      threads: MuJoCo C threads running the rollouts of a call (``"fd"`` only; 1:
        the calling thread, with the GIL released).

    Returns:
      A `JacobianFn`; the MJX program is compiled on its first call for each
      batch size and reused for all parameter values.
    """
    return JacobianFn(system, backend, batch, centred, eps, threads)


_trajectory = jax.jit(lyapunov.rollout, static_argnames=("step_fn", "n_steps"))


def trajectory(system: System, params, x0, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """States ``x_0 … x_{n-1}`` (n, state_dim) of ``system.step`` and the final ``x_n`` (MJX, jitted).

    These are the points at which ``dΦ`` enters the Lyapunov estimate.
    """
    states, x_final = _trajectory(system.step, jnp.asarray(x0, dtype=jnp.float64), int(n_steps),
                                  _as_jax_params(params))
    return np.asarray(states), np.asarray(x_final)


def c_trajectory(system, params, n_steps: int) -> np.ndarray:
    """States x_0 … x_{n-1} (n, state_dim) of a robot's MuJoCo C twin from ``system.x0``."""
    robot = system.robot
    model = robot.mj_model_for(params)
    data = mujoco.MjData(model)
    states = np.empty((n_steps, system.state_dim))
    x = np.asarray(system.x0, np.float64)
    jparams = {k: jnp.asarray(v) for k, v in params.items()}
    for i in range(n_steps):
        states[i] = x
        x = robot.step_c(model, data, x, jparams)
    return states
