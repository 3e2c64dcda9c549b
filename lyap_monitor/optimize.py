"""Differentiable co-optimisation of controller and hardware parameters for robustness.

No ROS here: the optimizer node and ``lyap optimize`` are thin layers over
`optimize` and `evaluate`.

The loss
--------
For parameters θ and initial states x_0^(s), s = 1..S, each rollout
``x_{i+1} = Φ(x_i; θ)`` runs ``N = horizon_steps`` steps.  Then::

    loss(θ)       = cost(θ) + w · L_λ(θ)
    L_λ(θ)        = mean_{s,i} log|det dΦ(x_i^(s); θ)| / dt          [1/s]
    robustness_per_step = L_λ · dt                                   [1/step]

``dΦ`` is the tangent-space Jacobian (`lyap_monitor.lyapunov.tangent_jacobian`
with the system's ``retract``/``difference``), so ``L_λ`` is exactly the sum of
the finite-time Lyapunov exponents of the rollout, averaged over the starts.
``cost``, the default ``w`` [s], the spread of the random starts and the
gradient mode are the system's `lyap_monitor.systems.base.Task`, defined with
the system (``System.task``; ``None``: the system cannot be optimised).

Adam (`lyap_monitor.descent.descend`) works on unconstrained variables mapped
into the parameter bounds (`lyap_monitor.box_map`).  One pass: a call
resolves its choices (backend, gradient rule, step, horizon, weight)
once into a `Plan` (`plan`), builds one objective for the plan's backend
(`OBJECTIVES`), then runs `descend` over it (docs/design.md#one-pass-through-the-optimiser).

Backends: ``"mjx"``, the differentiable JAX rollout below, or ``"mujoco"``,
the same loss on MuJoCo C rollouts with finite-difference Jacobians and a
finite-difference gradient over threads (`lyap_monitor.mujoco_loss`; no
compilation of the rollout).  ``"auto"`` picks MuJoCo C for MuJoCo robots
when JAX runs on the CPU and for models MJX cannot run, MJX on accelerators
(`mujoco_loss.resolve_backend`).

Gradients
---------
* ``"reverse"`` (`jax.grad`), for smooth robots (the arm): the rollout's
  ``log|det dΦ|`` terms carry a hand-written adjoint (`lyap_monitor.logdet_rollout`):
  each step's first and second derivatives in forward mode, a linear
  recursion backwards, memory O(states × (n + P)); the same gradient as
  ``jax.grad`` through the scan, from an XLA program a third the size.
* ``"forward"`` (`jax.jacfwd` over the optimised parameters), which works
  through MJX's iterative constraint solver (a ``while_loop``, which reverse
  mode cannot differentiate).
* ``"fd"``: finite differences of the loss in ``u`` with a deliberately large
  step ``h = Task.fd_step`` (or ``fd_step``): the gradient of the loss averaged
  over that interval, a smoothed gradient, for contact-rich rollouts whose
  exact gradient is useless (docs/design.md#smoothed-gradients-over-contact).
  Central differences take 2K+1 rollouts, run as one batch;
  ``gradient_differences="forward"`` takes ``(loss(u + h e_k) − loss(u)) / h``
  instead, K+1 rollouts (both backends; the default is
  ``Task.gradient_differences``; docs/design.md#forward-difference-gradients).

For tasks with ``check_resolution`` a step is *unresolved* when an eigenvalue
μ of ``dΦ`` has ``log|μ| < MIN_LOG_MODULUS`` or ``Re μ ≤ 0``; `descend`
rejects proposals with such steps (docs/design.md#resolved-steps).

Parameters and initial states are traced: one compilation per (system,
horizon, optimised keys, number of starts, gradient mode).  ``seed`` only
picks the random extra starts (the first start is always ``system.x0``).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple, Sequence

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from lyap_monitor import jacobians, logdet_rollout, mujoco_loss, parallel, systems
from lyap_monitor.box_map import from_unconstrained, to_unconstrained
from lyap_monitor.descent import descend
from lyap_monitor.errors import UserError
from lyap_monitor.lyapunov import rollout
from lyap_monitor.systems.base import ParameterError, System, Task, validate_params

GRADIENT_MODES = ("reverse", "forward", "fd")
MIN_LOG_MODULUS = -1.0  # smallest admissible log|eigenvalue| of dΦ per step (resolution check)
# XLA:CPU options of the reverse gradient's program: the legacy LLVM emitters instead of the MLIR
# fusion emitters, optimisation level 1.  For the arm: XLA's compile about half, each evaluation a
# quarter faster, the same loss and gradient (docs/design.md#compile-time-of-the-co-design-loss-issue-15-item-5).
REVERSE_CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 1}


# ---------------------------------------------------------------------------
# The task of a system
# ---------------------------------------------------------------------------

class NoTaskError(UserError):
    """The system defines no optimisation task (``System.task is None``)."""


def task_of(system: System) -> Task:
    """``system.task``; raises `NoTaskError` (naming the systems that have one) if it has none."""
    if system.task is None:
        raise NoTaskError(f"no optimisation task for system {system.name!r}; "
                          f"systems with one: {', '.join(systems.task_names())}")
    return system.task


def task_description(system: System) -> str:
    """One line defining the task cost of ``system`` and its unit."""
    return task_of(system).description


def default_weight(system: System) -> float:
    """The task's default robustness weight ``w`` [s]."""
    return task_of(system).robustness_weight


def gains_weight(system: System) -> float:
    """``w`` [s] for optimising the controller gains alone: ``Task.gains_robustness_weight``, else the default."""
    task = task_of(system)
    return task.robustness_weight if task.gains_robustness_weight is None else task.gains_robustness_weight


# ---------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Evaluation:
    """One parameter set, evaluated on the rollout(s).

    Attributes:
      params: all parameters, ``dict[str, np.ndarray]``.
      loss: ``cost + w · robustness``.
      cost: the task cost (see the module docstring; unit per task).
      robustness: L_λ per second over the rollout(s).
      robustness_per_step: ``robustness · dt``.
      metrics: task diagnostics averaged over the starts (e.g. ``mean_velocity``).
      n_unresolved: steps (all starts) that fail the resolution check (module
        docstring); always 0 for tasks without it.
    """

    params: dict[str, np.ndarray]
    loss: float
    cost: float
    robustness: float
    robustness_per_step: float
    metrics: dict[str, float] = dataclasses.field(default_factory=dict)
    n_unresolved: int = 0


@dataclasses.dataclass(frozen=True)
class OptimizationResult:
    """Outcome of `optimize`.

    Attributes:
      nominal: the starting parameters.
      optimized: the best accepted parameters seen (may equal ``nominal``).
      history: one dict per iteration (0 = nominal): ``iteration, loss, cost,
        robustness, robustness_per_step, grad_norm, accepted, reason, params``
        (``grad_norm`` is ``None`` for a last proposal evaluated without its gradient).
      status: ``"improved"``, ``"no_improvement"`` or ``"failed: <reason>"``.
    """

    nominal: Evaluation
    optimized: Evaluation
    history: list[dict]
    status: str


# ---------------------------------------------------------------------------
# The differentiable rollout loss
# ---------------------------------------------------------------------------

def _loss_terms(system: System, task: Task, params, x0s, horizon_steps: int, weight, adjoint: bool):
    """``(loss, aux)`` averaged over the starts ``x0s (S, n)``, sharded over every device.

    ``adjoint``: the rollout's hand-written reverse-mode gradient (`logdet_rollout`).

    ``aux``: ``cost``, ``robustness`` (L_λ [1/s]), ``n_unresolved`` (unresolved
    steps over all starts; 0 when the task does not check) and the task's ``metrics``.
    """
    def one(params_, x0):
        states, logdets, resolved = logdet_rollout.rollout_terms(
            system, params_, x0, horizon_steps, check_resolution=task.check_resolution,
            min_log_modulus=MIN_LOG_MODULUS, adjoint=adjoint)
        cost, metrics = task.cost(x0, states, params_, system.dt)
        return cost, jnp.mean(logdets) / system.dt, jnp.sum(~resolved), metrics

    costs, lams, unresolved, metrics = parallel.sharded_map(one, x0s, shared=(params,), inner=task.batch)
    cost, lam = jnp.mean(costs), jnp.mean(lams)
    aux = {"cost": cost, "robustness": lam, "n_unresolved": jnp.sum(unresolved),
           "metrics": jax.tree_util.tree_map(jnp.mean, metrics)}
    return cost + weight * lam, aux


def _merge(fixed, theta):
    return {**fixed, **theta}


@functools.lru_cache(maxsize=16)
def _compiled(system: System, horizon_steps: int, keys: tuple[str, ...], gradient: str,
              differences: str = "central", fd_step: float | None = None):
    """Jitted ``value(params, x0s, w)`` and ``value_and_grad(u, fixed, x0s, w)``.

    ``differences`` and ``fd_step`` (default ``Task.fd_step``) shape the ``"fd"`` gradient only.

    Cached per system object (`System` hashes by identity; the cache keeps it alive).
    """
    task = task_of(system)

    def value(params, x0s, weight, adjoint=False):
        return _loss_terms(system, task, params, x0s, horizon_steps, weight, adjoint)

    def loss_u(u, fixed, x0s, weight, adjoint=False):
        return value(_merge(fixed, from_unconstrained(system, u)), x0s, weight, adjoint)

    if gradient == "reverse":
        def value_and_grad(u, fixed, x0s, weight):
            (loss, aux), grad = jax.value_and_grad(loss_u, has_aux=True)(u, fixed, x0s, weight, True)
            return loss, aux, grad
    elif gradient == "forward":
        def value_and_grad(u, fixed, x0s, weight):
            def with_aux(u_):
                loss, aux = loss_u(u_, fixed, x0s, weight)
                return loss, (loss, aux)
            grad, (loss, aux) = jax.jacfwd(with_aux, has_aux=True)(u)
            return loss, aux, grad
    elif gradient == "fd":
        step = task.fd_step if fd_step is None else fd_step

        def value_and_grad(u, fixed, x0s, weight):
            flat, unravel = jax.flatten_util.ravel_pytree(u)
            shifts = jnp.asarray(mujoco_loss.fd_shifts(flat.shape[0], step, differences))
            one = lambda d: loss_u(unravel(flat + d), fixed, x0s, weight)  # noqa: E731
            # not sharded: the loss already shards its starts (shard_map does not nest over one axis)
            losses, auxs = parallel.vmap_or_map(one, shifts, task.batch)
            grad = unravel(mujoco_loss.fd_gradient(losses, step, differences))
            return losses[0], jax.tree_util.tree_map(lambda a: a[0], auxs), grad
    else:
        raise ValueError(f"gradient must be one of {GRADIENT_MODES}; got {gradient!r}")
    options = REVERSE_CPU_COMPILER_OPTIONS if gradient == "reverse" and jax.default_backend() == "cpu" else None
    return jax.jit(value), jax.jit(value_and_grad, compiler_options=options)


def initial_states(system: System, n_starts: int, seed: int = 0, spread=None) -> np.ndarray:
    """``(n_starts, state_dim)``: ``system.x0`` then ``n_starts − 1`` random starts.

    A random start is ``x0 ⊕ δ`` with ``δ`` uniform in ``±spread``
    (``(tangent_dim,)``, the task's ``start_spread`` by default), drawn from
    ``numpy.random.default_rng(seed)``.
    """
    if n_starts < 1:
        raise ValueError(f"n_starts must be >= 1; got {n_starts}")
    spread = task_of(system).start_spread if spread is None else np.asarray(spread)
    rng = np.random.default_rng(seed)
    x0 = np.asarray(system.x0, dtype=np.float64)
    deltas = rng.uniform(-1.0, 1.0, size=(n_starts - 1, system.tangent_dim)) * spread
    retract = jax.jit(system.retract)
    starts = [x0] + [np.asarray(retract(jnp.asarray(x0), jnp.asarray(d))) for d in deltas]
    return np.stack(starts)


@functools.partial(jax.jit, static_argnames=("step", "n_steps", "batch"))
def _simulate(step, params, x0s, n_steps, batch):
    def one(x0):
        states, x_final = rollout(step, x0, n_steps, params)
        return jnp.concatenate([states, x_final[None]])
    return parallel.vmap_or_map(one, x0s, batch)


def simulate(system: System, params, x0s, n_steps: int) -> np.ndarray:
    """Trajectories ``(S, n_steps + 1, state_dim)`` from ``x0s (S, state_dim)`` (for figures)."""
    params = validate_params(system, params or {})
    batch = system.task.batch if system.task is not None else "vmap"
    return np.asarray(_simulate(system.step, params, jnp.asarray(x0s), int(n_steps), batch))


def default_horizon(system: System, horizon_steps: int | None = None) -> int:
    """``horizon_steps`` if given, else the task's default, else ``system.default_steps``."""
    return _horizon(system, task_of(system), horizon_steps)


def _horizon(system: System, task: Task, horizon_steps: int | None) -> int:
    n = horizon_steps or task.horizon_steps or system.default_steps
    if int(n) < 1:
        raise ValueError(f"horizon_steps must be >= 1; got {n}")
    return int(n)


def _evaluation(system, params, loss, aux) -> Evaluation:
    lam = float(aux["robustness"])
    return Evaluation(
        params={k: np.asarray(v, dtype=np.float64) for k, v in params.items()},
        loss=float(loss), cost=float(aux["cost"]), robustness=lam,
        robustness_per_step=lam * system.dt,
        metrics={k: float(v) for k, v in aux["metrics"].items()},
        n_unresolved=int(aux.get("n_unresolved", 0)))


# ---------------------------------------------------------------------------
# The plan: every choice of a call, resolved once
# ---------------------------------------------------------------------------

class Plan(NamedTuple):
    """What `optimize` and `evaluate` resolve from their arguments, once, before any work (`plan`).

    Attributes:
      system, task: the system and its `Task`.
      backend: ``"mjx"`` or ``"mujoco"``.
      gradient: ``"reverse"``, ``"forward"`` or ``"fd"`` (the mujoco backend's is ``"fd"``).
      differences: ``"central"`` or ``"forward"`` differences of a finite-difference gradient
        (``"central"`` for autodiff, which has none).
      fd_step: the step h in ``u`` of a finite-difference gradient; ``None`` for autodiff.
      horizon: rollout length N [steps].
      weight: w [s] in ``loss = cost + w · L_λ``.
      threads, centred: the mujoco backend's rollouts at once and dΦ differences (``None`` on MJX).
    """

    system: System
    task: Task
    backend: str
    gradient: str
    differences: str
    fd_step: float | None
    horizon: int
    weight: float
    threads: int | None
    centred: bool | None


def _backend_of(system: System, backend: str, gradient: str | None) -> str:
    """``"mjx"`` or ``"mujoco"``: `mujoco_loss.resolve_backend`, where an autodiff ``gradient`` makes ``"auto"`` MJX."""
    if gradient in ("reverse", "forward") and backend == "auto":
        backend = "mjx"  # an autodiff gradient asked for: the MJX path
    return mujoco_loss.resolve_backend(system, backend)


def _fd_step(task: Task, backend: str, gradient: str | None, fd_step: float | None) -> float | None:
    """The finite-difference gradient's step on the resolved ``backend`` (`gradient_fd_step`)."""
    if backend == "mujoco":
        return mujoco_loss.fd_step(task, fd_step)
    if (gradient or task.gradient) == "fd":
        return task.fd_step if fd_step is None else mujoco_loss.fd_step(task, fd_step)
    return None


def _keys(system: System, keys: Sequence[str] | None) -> tuple[str, ...]:
    keys = tuple(sorted(system.params) if keys is None else keys)
    unknown = [k for k in keys if k not in system.param_specs]
    if unknown or not keys:
        raise ParameterError(f"keys must be a non-empty subset of {sorted(system.param_specs)}; got {list(keys)}")
    return keys


def _gradient_rule(task: Task, backend: str, gradient: str | None) -> str:
    """The gradient on the resolved ``backend``: finite differences on MuJoCo C, else ``gradient`` or the task's."""
    if backend == "mujoco":
        if gradient not in (None, "fd"):
            raise ParameterError(f"the mujoco backend's gradient is finite differences; got gradient={gradient!r}")
        return "fd"
    gradient = gradient or task.gradient
    if gradient not in GRADIENT_MODES:
        raise ValueError(f"gradient must be one of {GRADIENT_MODES}; got {gradient!r}")
    return gradient


def plan(system: System, *, backend: str = "auto", gradient: str | None = None,
         gradient_differences: str | None = None, fd_step: float | None = None,
         horizon_steps: int | None = None, robustness_weight: float | None = None,
         threads: int | None = None, centred: bool | None = None) -> Plan:
    """Resolve and check `optimize`'s choices (its arguments of the same names) into a `Plan`.

    Raises:
      NoTaskError, ParameterError, ValueError, MjxUnsupportedError: one line, before any work.
    """
    task = task_of(system)
    horizon = _horizon(system, task, horizon_steps)
    weight = task.robustness_weight if robustness_weight is None else float(robustness_weight)
    differences = mujoco_loss.check_gradient_differences(gradient_differences or task.gradient_differences)
    resolved = _backend_of(system, backend, gradient)
    step = _fd_step(task, resolved, gradient, fd_step)
    for name, asked in (("fd_step", fd_step is not None), ("gradient_differences", differences != "central")):
        if asked and step is None:
            raise ParameterError(f"{name} needs a finite-difference gradient (backend mujoco, or a task with "
                                 f"gradient 'fd'); {system.name}'s MJX gradient is {gradient or task.gradient!r}")
    rule = _gradient_rule(task, resolved, gradient)
    if resolved == "mujoco":
        threads = mujoco_loss.default_threads() if threads is None else threads
        if int(threads) != threads or threads < 1:
            raise ParameterError(f"threads must be a positive integer; got {threads!r}")
        centred = (not jacobians.has_contacts(system)) if centred is None else bool(centred)
    else:
        threads = centred = None
    return Plan(system, task, resolved, rule, differences, step, horizon, weight,
                None if threads is None else int(threads), centred)


def gradient_fd_step(system: System, backend: str = "auto", fd_step: float | None = None,
                     gradient: str | None = None) -> float | None:
    """The step ``h`` in ``u`` of `optimize`'s finite-difference gradient for these arguments; ``None`` for autodiff.

    ``fd_step`` (checked: a positive number, else a `ParameterError`), or by
    default: on the mujoco backend `mujoco_loss.fd_step` (the task's smoothing
    step, or `mujoco_loss.EXACT_FD_STEP` for tasks with an autodiff gradient),
    on the MJX path with an ``"fd"`` gradient ``Task.fd_step``.
    """
    task = task_of(system)
    return _fd_step(task, _backend_of(system, backend, gradient), gradient, fd_step)


# ---------------------------------------------------------------------------
# One objective per backend
# ---------------------------------------------------------------------------

def _mjx_objective(p: Plan, params: dict, keys: tuple[str, ...], x0s):
    """``(objective(u) -> (loss, aux, grad), None)`` by the jitted MJX program (`_compiled`); that
    program serves the last proposal too (no second compile), so there is no separate value."""
    fixed = {k: jnp.asarray(v) for k, v in params.items() if k not in keys}
    _, value_and_grad = _compiled(p.system, p.horizon, keys, p.gradient, p.differences, p.fd_step)

    def objective(u):
        # Host arrays in and out: the gradient's sharding ({Auto: ('batch',)}) would ride into
        # Adam's state and proposals, and each new input sharding traces and compiles again.
        loss, aux, grad = value_and_grad({k: np.asarray(v) for k, v in u.items()}, fixed, x0s, p.weight)
        return loss, aux, jax.tree_util.tree_map(np.asarray, grad)
    return objective, None


def _mujoco_loss(p: Plan, x0s) -> mujoco_loss.MujocoLoss:
    return mujoco_loss.MujocoLoss(p.system, p.horizon, x0s, p.weight, threads=p.threads, centred=p.centred,
                                  min_log_modulus=MIN_LOG_MODULUS)


def _mujoco_objective(p: Plan, params: dict, keys: tuple[str, ...], x0s):
    """``(objective(u) -> (loss, aux, grad), value(u) -> (loss, aux))`` on MuJoCo C rollouts (`mujoco_loss`);
    ``u`` holds the ``keys``."""
    c_loss = _mujoco_loss(p, x0s)
    to_theta = functools.partial(from_unconstrained, p.system)
    return (mujoco_loss.make_objective(c_loss, params, to_theta, p.fd_step, p.differences),
            mujoco_loss.make_value(c_loss, params, to_theta))


OBJECTIVES = {"mjx": _mjx_objective, "mujoco": _mujoco_objective}  # Plan.backend -> objective builder


def evaluate(system: System, params=None, *, horizon_steps: int | None = None, x0s=None,
             robustness_weight: float | None = None, backend: str = "auto",
             threads: int | None = None, centred: bool | None = None) -> Evaluation:
    """Loss, task cost and L_λ of ``params`` (default: ``system.params``).

    Args:
      params: full or partial parameter dict, validated against the specs.
      horizon_steps: rollout length (default: the task's, else the system's).
      x0s: ``(S, state_dim)`` initial states (default: ``system.x0`` alone).
      robustness_weight: ``w`` in seconds (default: the task's).
      backend: ``"mjx"``, ``"mujoco"`` or ``"auto"`` (module docstring).
      threads: rollouts at once on the mujoco backend (default: all cores).
      centred: the mujoco backend's dΦ by centred (True) or forward (False)
        differences (default: forward for contact robots, centred otherwise).
    """
    p = plan(system, backend=backend, horizon_steps=horizon_steps, robustness_weight=robustness_weight,
             threads=threads, centred=centred)
    params = validate_params(system, params or {})
    x0s = np.asarray(system.x0, dtype=np.float64)[None] if x0s is None else np.atleast_2d(x0s)
    if p.backend == "mujoco":
        (loss, aux), = _mujoco_loss(p, x0s)([params])
    else:
        value, _ = _compiled(system, p.horizon, tuple(sorted(params)), p.gradient, p.differences, p.fd_step)
        loss, aux = value(params, jnp.asarray(x0s), p.weight)
    return _evaluation(system, params, loss, aux)


# ---------------------------------------------------------------------------
# Optimisation
# ---------------------------------------------------------------------------

def optimize(system: System, params0=None, *, iterations: int, learning_rate: float,
             horizon_steps: int | None = None, keys: Sequence[str] | None = None, seed: int = 0,
             n_starts: int = 1, robustness_weight: float | None = None,
             callback: Callable[[dict], None] | None = None,
             should_stop: Callable[[], bool] | None = None, gradient: str | None = None,
             wrap_objective: Callable[[Callable], Callable] | None = None, backend: str = "auto",
             threads: int | None = None, centred: bool | None = None,
             gradient_differences: str | None = None, fd_step: float | None = None) -> OptimizationResult:
    """Minimise ``cost + w · L_λ`` over ``keys`` of θ with Adam (see the module docstring).

    One pass: the keys are checked and the choices resolved into a `Plan`
    (`plan`), one objective is built for its backend (`OBJECTIVES`), then
    `descend` runs over it.

    Args:
      system: a system with a task (``System.task``).
      params0: starting parameters (full or partial; default ``system.params``).
      iterations: Adam proposals after the nominal evaluation.
      learning_rate: Adam step size on the box-mapped parameters.
      horizon_steps: rollout length in steps (default: the task's, else the system's).
      keys: parameters to optimise (default: all); the others stay fixed.
      seed: picks the random initial states when ``n_starts > 1``.
      n_starts: number of initial states (``system.x0`` plus random ones).
      robustness_weight: ``w`` in seconds (default: the task's).
      callback: receives each history entry as it is made.
      should_stop: polled before each iteration; ``True`` stops early.
      gradient: ``"reverse"``, ``"forward"`` or ``"fd"`` (default: the task's;
        MJX only: with ``backend="auto"`` an autodiff gradient selects MJX);
        reverse and forward give the same gradient to rounding.
      wrap_objective: optional ``f -> f'`` applied to the
        ``objective(u) -> (loss, aux, grad)`` (for tests: inject failures).
      backend: ``"mjx"``, ``"mujoco"`` (MuJoCo C rollouts, FD Jacobians and a
        finite-difference gradient, `lyap_monitor.mujoco_loss`) or ``"auto"``
        (MuJoCo C for MuJoCo robots when JAX runs on the CPU and for models
        MJX cannot run, else MJX).
      threads: rollouts at once on the mujoco backend (default: all cores).
      centred: the mujoco backend's dΦ by centred (True) or forward (False)
        differences (default: forward for contact robots, centred otherwise).
      gradient_differences: a finite-difference gradient's ``"central"``
        (2K + 1 losses) or ``"forward"`` (K + 1) differences in ``u``: the
        mujoco backend's, and the MJX path's ``"fd"`` gradient (default: the
        task's ``Task.gradient_differences``); an autodiff gradient takes
        ``"central"`` only (it has no differences).
      fd_step: the step ``h`` of a finite-difference gradient in ``u`` (the
        smoothing width over a rough loss; default: the task's, see
        `mujoco_loss.fd_step`); an autodiff gradient takes none.

    Returns:
      An `OptimizationResult`; ``optimized`` is the best accepted point.
    """
    task_of(system)
    params = validate_params(system, params0 or {})
    keys = _keys(system, keys)
    if iterations < 0 or not (learning_rate > 0):
        raise ValueError(f"need iterations >= 0 and learning_rate > 0; got {iterations}, {learning_rate}")
    p = plan(system, backend=backend, gradient=gradient, gradient_differences=gradient_differences,
             fd_step=fd_step, horizon_steps=horizon_steps, robustness_weight=robustness_weight,
             threads=threads, centred=centred)
    x0s = jnp.asarray(initial_states(system, n_starts, seed))
    objective, value = OBJECTIVES[p.backend](p, params, keys, x0s)
    if wrap_objective is not None:
        objective, value = wrap_objective(objective), None
    return _descend(p, params, keys, objective, value, iterations=iterations, learning_rate=learning_rate,
                    callback=callback, should_stop=should_stop)


def _descend(p: Plan, params: dict, keys: tuple[str, ...], objective, value, **adam) -> OptimizationResult:
    """`descend` over ``objective`` (and ``value``) from ``params``, moving ``keys``; as an `OptimizationResult`."""
    system = p.system

    def full_params(u):
        theta = from_unconstrained(system, {k: jnp.asarray(v) for k, v in u.items()})
        return {**params, **{k: np.asarray(v) for k, v in theta.items()}}

    def describe(u, loss, aux):
        return {"robustness_per_step": float(aux["robustness"]) * system.dt,
                "params": {k: np.asarray(v).tolist() for k, v in full_params(u).items() if k in keys}}

    u0 = {k: jnp.asarray(v) for k, v in to_unconstrained(system, params, keys).items()}
    outcome = descend(objective, u0, describe=describe, value=value, **adam)
    nominal = _evaluation(system, params, outcome.start_loss, outcome.start_aux)
    if outcome.failure:
        return OptimizationResult(nominal, nominal, outcome.history, f"failed: {outcome.failure}")
    optimized = _evaluation(system, full_params(outcome.best_u), outcome.best_loss, outcome.best_aux)
    status = "improved" if outcome.best_loss < nominal.loss else "no_improvement"
    return OptimizationResult(nominal, optimized, outcome.history, status)
