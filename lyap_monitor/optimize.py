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
``w`` (``robustness_weight``, in seconds) trades task cost against robustness;
each task documents its default.  ``cost`` is task-specific (see `TASKS`):

* ``manipulator``: time-averaged squared end-effector distance to the target
  ``x_ref = (0.7, 0.7)`` m, ``mean_{s,i=1..N} |p(x_i) − x_ref|²`` [m²], where
  ``p`` is the end-effector position of the two-link arm with the current
  link lengths.  Default ``w = dt = 1e-3`` s: the loss adds L_λ per step,
  the unit of the paper's Table.
* ``quadruped``: ``100 · [(v̄_y − 0.4)² + mean_i (z_i − 0.3)²]`` with ``v̄_y``
  the mean forward velocity over the rollout (base displacement along +y /
  duration, m/s) and ``z_i`` the base height [m] — the squared errors in
  units of 0.1 m/s and 0.1 m (dimensionless).  Default ``w = dt = 0.01`` s:
  L_λ per step, as for the arm.  (With the issue's unit weights and L_λ per
  second, −700 s⁻¹ at the baseline, the task terms, ~0.08, would not count.)
* ``oscillator``, ``vanderpol``: time-averaged squared state norm
  ``mean_i |x_i|²`` (regulation to the origin).  Default ``w = 0.1`` s.

Feasibility: the box map
------------------------
Adam works on unconstrained ``u``; every optimised parameter is
``θ = lo + (hi − lo) · sigmoid(u)`` with ``[lo, hi]`` its `ParamSpec` bounds,
elementwise, so every iterate lies strictly inside the bounds (masses,
lengths and gains stay positive when the lower bound is 0).  Near the lower
bound this is ``θ ≈ lo + (hi − lo)·e^u``, a log-parametrisation, so the
learning rate is roughly a relative step size.  A half-infinite range uses
``lo + e^u`` (or ``hi − e^{−u}``), an infinite one the identity.  Starting
values on a bound are moved inside by 1e-6 of the range.

Gradients
---------
* ``"reverse"`` (`jax.grad`) with `jax.checkpoint` around each step, so memory
  is O(states) not O(states × XLA temporaries); for smooth robots (the arm).
* ``"forward"`` (`jax.jacfwd` over the optimised parameters), which works
  through MJX's iterative constraint solver (a ``while_loop``, which reverse
  mode cannot differentiate).
* ``"fd"``: central differences of the loss in ``u`` with a deliberately large
  step ``Task.fd_step`` — the gradient of the loss averaged over that
  interval, i.e. a smoothed gradient.  Used for the quadruped: over contact
  the exact (forward-mode) gradient of a 1-s rollout disagreed with finite
  differences in sign and size (d loss/d u_kp: 68.6 by AD, −182 by FD with
  step 1e-4; measured on an H100), as GUIDE §2 warns.  The 2K+1 rollouts of
  one iteration run as one batch.

Parameters and initial states are traced inputs: one compilation per
(system, horizon, optimised keys, number of starts, gradient mode).

The Adam loop (`descend`)
-------------------------
Each iteration proposes ``u + s · adam_update(g)``.  A proposal is rejected
when its loss or gradient is not finite, or (for tasks with
``check_resolution``: the arm and the plain systems) when its rollout has an
*unresolved* step: an eigenvalue μ of ``dΦ`` with ``|μ| < e^{-1}``
(``MIN_LOG_MODULUS``) or ``Re μ ≤ 0``.  Reason: for a flow map ``e^{A dt}``,
``μ = e^{λ dt}``, so these say that every mode's time constant is at least
one step (``Re λ ≥ −1/dt``) and every oscillation period at least four
steps (``|Im λ| dt < π/2``) — the time step resolves the dynamics.  Beyond
that, the explicit integrator's ``log|det dΦ|`` → −∞ at its dead-beat point
(``h·rate = 1``), which would reward unresolved dynamics without bound.
On rejection nothing is applied, Adam's state is kept,
and the step scale ``s`` is halved for the next proposal (it returns to 1 after
an accepted step).  The best accepted point is returned.  Everything is
deterministic given ``seed``, which only picks the random extra initial
states when ``n_starts > 1`` (the first start is always ``system.x0``).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, Mapping, NamedTuple, Sequence

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from lyap_monitor import parallel
from lyap_monitor.lyapunov import tangent_jacobian
from lyap_monitor.systems.base import ParameterError, System, validate_params

GRADIENT_MODES = ("reverse", "forward", "fd")
MIN_LOG_MODULUS = -1.0  # smallest admissible log|eigenvalue| of dΦ per step (resolution check)


# ---------------------------------------------------------------------------
# Tasks: the system-specific part of the loss
# ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Task:
    """The system-specific part of the loss.

    Attributes:
      cost: ``(x0 (n,), states (N, n) = x_1..x_N, params, dt) -> (cost, metrics)``,
        a scalar and a dict of scalar diagnostics (e.g. mean velocity), for one
        rollout; the loss averages both over the starts.
      description: one line stating the cost and its unit.
      robustness_weight: default ``w`` in seconds (loss = cost + w · L_λ[1/s]).
      gradient: ``"reverse"``, ``"forward"`` or ``"fd"`` (module docstring).
      start_spread: ``system -> (tangent_dim,)`` half-widths of the uniform
        tangent perturbation of ``system.x0`` that gives random initial states
        (arm: ±1 rad, ±1 rad/s; quadruped: ±0.05 rad, ±0.1 rad/s on the
        joints, base untouched; plain systems: ±0.5).
      horizon_steps: default rollout length (``None``: ``system.default_steps``).
      batch: ``"vmap"``, ``"map"`` (`jax.lax.map`) or ``"auto"`` (``map`` on the
        CPU, ``vmap`` elsewhere) over starts and FD perturbations; contact
        models' vmapped Jacobians stall on the CPU (GUIDE §2).
      check_resolution: reject proposals with unresolved steps (module
        docstring); off for contact models, whose impacts are legitimately
        near-singular.
      fd_step: central-difference step in ``u`` for ``gradient="fd"`` (about a
        relative change of the parameter near its lower bound).
    """

    cost: Callable
    description: str
    robustness_weight: float
    gradient: str
    start_spread: Callable[[System], np.ndarray]
    horizon_steps: int | None = None
    batch: str = "vmap"
    check_resolution: bool = True
    fd_step: float = 0.05


def _regulation_cost(x0, states, params, dt):
    return jnp.mean(jnp.sum(states ** 2, axis=1)), {}


def arm_end_effector(x, params) -> jax.Array:
    """End-effector position (2,) [m] of the planar two-link arm.

    ``(L1 cos q1 + L2 cos(q1+q2), L1 sin q1 + L2 sin(q1+q2))`` in the arm's
    x-y plane, as in ``systems/assets/manipulator.xml`` (hinges about +z,
    q = 0 along +x, site ``ee`` at the end of link 2); ``x = (q1, q2, q̇1, q̇2)``.
    Works on a batch ``x (..., 4)`` too.
    """
    q1, q12 = x[..., 0], x[..., 0] + x[..., 1]
    length = params["L"]
    return jnp.stack([length[0] * jnp.cos(q1) + length[1] * jnp.cos(q12),
                      length[0] * jnp.sin(q1) + length[1] * jnp.sin(q12)], axis=-1)


MANIPULATOR_TARGET = np.array([0.7, 0.7])
QUADRUPED_SPEED = 0.4   # m/s along +y
QUADRUPED_HEIGHT = 0.3  # m
QUADRUPED_COST_SCALE = 100.0  # 1 / (0.1 m/s)², 1 / (0.1 m)²


def _manipulator_cost(x0, states, params, dt):
    err2 = jnp.sum((arm_end_effector(states, params) - MANIPULATOR_TARGET) ** 2, axis=1)
    return jnp.mean(err2), {"final_error": jnp.sqrt(err2[-1])}


def _quadruped_cost(x0, states, params, dt):
    duration = states.shape[0] * dt
    speed = (states[-1, 1] - x0[1]) / duration
    height = states[:, 2]
    cost = QUADRUPED_COST_SCALE * ((speed - QUADRUPED_SPEED) ** 2
                                   + jnp.mean((height - QUADRUPED_HEIGHT) ** 2))
    return cost, {"mean_velocity": speed, "mean_height": jnp.mean(height),
                  "min_height": jnp.min(height)}


def _posture_task(system: System) -> Task:
    """A user's robot under joint PD (`lyap_monitor.systems.closed_loop`): regulation to the spec's posture."""
    reg = system.robot.regulation
    qpos_index, posture = jnp.asarray(reg.qpos_index), jnp.asarray(reg.posture)

    def cost(x0, states, params, dt):
        return jnp.mean(jnp.sum((states[:, qpos_index] - posture) ** 2, axis=1)), {}

    def spread(s: System) -> np.ndarray:  # ±0.05 rad, ±0.1 rad/s on the PD joints; the rest untouched
        out = np.zeros(s.tangent_dim)
        out[reg.dof_index] = 0.05
        out[s.robot.nv + reg.dof_index] = 0.1
        return out

    return Task(cost=cost, description="time-averaged squared distance of the PD joints to the posture [rad^2]",
                robustness_weight=1e-3, gradient="forward", start_spread=spread, batch="auto",
                check_resolution=False)


def _task_for(system: System) -> Task:
    """The `Task` of ``system``; raises ValueError for systems without one."""
    name = system.name
    if system.robot is not None and system.robot.regulation is not None:
        return _posture_task(system)
    if name == "manipulator":
        return Task(
            cost=_manipulator_cost,
            description="time-averaged squared end-effector distance to x_ref=(0.7, 0.7) m [m^2]",
            robustness_weight=1e-3, gradient="reverse",
            start_spread=lambda s: np.concatenate([np.full(2, 1.0), np.full(2, 1.0)]))
    if name == "quadruped":
        return Task(
            cost=_quadruped_cost,
            description="100 * [(mean forward velocity - 0.4 m/s)^2 + mean (base height - 0.3 m)^2]"
                        " (errors in units of 0.1 m/s and 0.1 m)",
            robustness_weight=system.dt, gradient="fd", batch="auto", check_resolution=False,
            start_spread=_quadruped_spread)
    if name in ("oscillator", "vanderpol"):
        return Task(
            cost=_regulation_cost,
            description="time-averaged squared state norm |x|^2 (regulation to the origin)",
            robustness_weight=0.1, gradient="reverse",
            start_spread=lambda s: np.full(s.tangent_dim, 0.5))
    raise ValueError(f"no optimisation task for system {name!r}; supported: {', '.join(TASKS)}")


def _quadruped_spread(system: System) -> np.ndarray:
    """±0.05 rad on the joints, ±0.1 on joint velocities; the base is left alone."""
    nv = system.tangent_dim // 2
    spread = np.zeros(system.tangent_dim)
    spread[6:nv] = 0.05
    spread[nv + 6:] = 0.1
    return spread


TASKS = ("manipulator", "quadruped", "oscillator", "vanderpol")


def task_description(system: System) -> str:
    """One line defining the task cost of ``system`` and its unit."""
    return _task_for(system).description


def default_weight(system: System) -> float:
    """The task's default robustness weight ``w`` [s]."""
    return _task_for(system).robustness_weight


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
        robustness, robustness_per_step, grad_norm, accepted, reason, params``.
      status: ``"improved"``, ``"no_improvement"`` or ``"failed: <reason>"``.
    """

    nominal: Evaluation
    optimized: Evaluation
    history: list[dict]
    status: str


# ---------------------------------------------------------------------------
# The box map
# ---------------------------------------------------------------------------

def _bounds(system: System, key: str):
    spec = system.param_specs[key]
    return float(spec.lower), float(spec.upper)


def to_unconstrained(system: System, params: Mapping[str, np.ndarray], keys: Sequence[str]):
    """``u`` (dict of float64 arrays) with ``from_unconstrained(u) == params[keys]``."""
    out = {}
    for key in keys:
        lo, hi = _bounds(system, key)
        theta = np.asarray(params[key], dtype=np.float64)
        if math.isfinite(lo) and math.isfinite(hi):
            eps = 1e-6 * (hi - lo)
            s = (np.clip(theta, lo + eps, hi - eps) - lo) / (hi - lo)
            out[key] = np.log(s) - np.log1p(-s)
        elif math.isfinite(lo):
            out[key] = np.log(np.maximum(theta - lo, 1e-12))
        elif math.isfinite(hi):
            out[key] = -np.log(np.maximum(hi - theta, 1e-12))
        else:
            out[key] = theta.copy()
    return out


def from_unconstrained(system: System, u: Mapping[str, jax.Array]):
    """θ for each key of ``u``, strictly inside its `ParamSpec` bounds (JAX-traceable)."""
    out = {}
    for key, value in u.items():
        lo, hi = _bounds(system, key)
        if math.isfinite(lo) and math.isfinite(hi):
            out[key] = lo + (hi - lo) * jax.nn.sigmoid(value)
        elif math.isfinite(lo):
            out[key] = lo + jnp.exp(value)
        elif math.isfinite(hi):
            out[key] = hi - jnp.exp(-value)
        else:
            out[key] = value
    return out


# ---------------------------------------------------------------------------
# The differentiable rollout loss
# ---------------------------------------------------------------------------

def rollout_terms(system: System, params, x0, horizon_steps: int, *, checkpoint: bool = True,
                  check_resolution: bool = False):
    """States ``x_1..x_N`` ``(N, n)``, ``log|det dΦ(x_i)|`` and whether step i is resolved.

    Resolved (``(N,)`` bool, not differentiated; all True unless
    ``check_resolution``): every eigenvalue μ of ``dΦ(x_i)`` has
    ``log|μ| ≥ MIN_LOG_MODULUS`` and ``Re μ > 0`` (module docstring).

    Each step is wrapped in `jax.checkpoint` (when ``checkpoint``) so that a
    reverse-mode gradient stores only the states.
    """
    def body(x, _):
        step = lambda y: system.step(y, params)  # noqa: E731
        jac = tangent_jacobian(step, x, system.retract, system.difference)
        _, logdet = jnp.linalg.slogdet(jac)
        if check_resolution:
            mu = jnp.linalg.eigvals(jax.lax.stop_gradient(jac))
            resolved = jnp.all((jnp.log(jnp.abs(mu)) >= MIN_LOG_MODULUS) & (mu.real > 0))
        else:
            resolved = jnp.array(True)
        x_next = step(x)
        return x_next, (x_next, logdet, resolved)

    if checkpoint:
        body = jax.checkpoint(body)
    _, (states, logdets, resolved) = jax.lax.scan(body, x0, None, length=horizon_steps)
    return states, logdets, resolved


def _loss_terms(system: System, task: Task, params, x0s, horizon_steps: int, weight):
    """``(loss, aux)`` averaged over the starts ``x0s (S, n)``, sharded over every device.

    ``aux``: ``cost``, ``robustness`` (L_λ [1/s]), ``n_unresolved`` (unresolved
    steps over all starts; 0 when the task does not check) and the task's ``metrics``.
    """
    def one(params_, x0):
        states, logdets, resolved = rollout_terms(system, params_, x0, horizon_steps,
                                                  check_resolution=task.check_resolution)
        cost, metrics = task.cost(x0, states, params_, system.dt)
        return cost, jnp.mean(logdets) / system.dt, jnp.sum(~resolved), metrics

    costs, lams, unresolved, metrics = parallel.sharded_map(one, x0s, shared=(params,), inner=task.batch)
    cost, lam = jnp.mean(costs), jnp.mean(lams)
    aux = {"cost": cost, "robustness": lam, "n_unresolved": jnp.sum(unresolved),
           "metrics": jax.tree_util.tree_map(jnp.mean, metrics)}
    return cost + weight * lam, aux


def _batched(batch: str, fn, xs):
    """``fn`` over the leading axis of ``xs``: ``batch`` is ``"vmap"``, ``"map"`` (`jax.lax.map`)
    or ``"auto"`` (``map`` on the CPU, ``vmap`` elsewhere; `Task.batch`).

    Not sharded: used for the finite-difference shifts, whose loss already
    shards its starts over the devices (`_loss_terms`; shard_map does not nest
    over one mesh axis), and for `simulate`.
    """
    if batch == "auto":
        batch = "map" if jax.default_backend() == "cpu" else "vmap"
    return jax.vmap(fn)(xs) if batch == "vmap" else jax.lax.map(fn, xs)


def _merge(fixed, theta):
    return {**fixed, **theta}


@functools.lru_cache(maxsize=16)
def _compiled(system_key, horizon_steps: int, keys: tuple[str, ...], gradient: str):
    """Jitted ``value(params, x0s, w)`` and ``value_and_grad(u, fixed, x0s, w)``.

    ``system_key`` is a `_Key` wrapper: the cache holds the system alive, so
    its id is stable.
    """
    system = system_key.system
    task = _task_for(system)

    def value(params, x0s, weight):
        return _loss_terms(system, task, params, x0s, horizon_steps, weight)

    def loss_u(u, fixed, x0s, weight):
        return value(_merge(fixed, from_unconstrained(system, u)), x0s, weight)

    if gradient == "reverse":
        def value_and_grad(u, fixed, x0s, weight):
            (loss, aux), grad = jax.value_and_grad(loss_u, has_aux=True)(u, fixed, x0s, weight)
            return loss, aux, grad
    elif gradient == "forward":
        def value_and_grad(u, fixed, x0s, weight):
            def with_aux(u_):
                loss, aux = loss_u(u_, fixed, x0s, weight)
                return loss, (loss, aux)
            grad, (loss, aux) = jax.jacfwd(with_aux, has_aux=True)(u)
            return loss, aux, grad
    elif gradient == "fd":
        def value_and_grad(u, fixed, x0s, weight):
            flat, unravel = jax.flatten_util.ravel_pytree(u)
            k = flat.shape[0]
            shifts = task.fd_step * jnp.concatenate([jnp.zeros((1, k)), jnp.eye(k), -jnp.eye(k)])
            one = lambda d: loss_u(unravel(flat + d), fixed, x0s, weight)  # noqa: E731
            losses, auxs = _batched(task.batch, one, shifts)
            grad = unravel((losses[1:k + 1] - losses[k + 1:]) / (2 * task.fd_step))
            return losses[0], jax.tree_util.tree_map(lambda a: a[0], auxs), grad
    else:
        raise ValueError(f"gradient must be one of {GRADIENT_MODES}; got {gradient!r}")
    return jax.jit(value), jax.jit(value_and_grad)


class _Key:
    """Hashes a `System` by identity (its dict fields make it unhashable)."""

    def __init__(self, system: System):
        self.system = system

    def __hash__(self):
        return id(self.system)

    def __eq__(self, other):
        return isinstance(other, _Key) and other.system is self.system


_KEYS: dict[int, _Key] = {}


def _system_key(system: System) -> _Key:
    key = _KEYS.get(id(system))
    if key is None or key.system is not system:
        key = _KEYS[id(system)] = _Key(system)
    return key


def initial_states(system: System, n_starts: int, seed: int = 0, spread=None) -> np.ndarray:
    """``(n_starts, state_dim)``: ``system.x0`` then ``n_starts − 1`` random starts.

    A random start is ``x0 ⊕ δ`` with ``δ`` uniform in ``±spread``
    (``(tangent_dim,)``, the task's ``start_spread`` by default), drawn from
    ``numpy.random.default_rng(seed)``.
    """
    if n_starts < 1:
        raise ValueError(f"n_starts must be >= 1; got {n_starts}")
    spread = _task_for(system).start_spread(system) if spread is None else np.asarray(spread)
    rng = np.random.default_rng(seed)
    x0 = np.asarray(system.x0, dtype=np.float64)
    deltas = rng.uniform(-1.0, 1.0, size=(n_starts - 1, system.tangent_dim)) * spread
    retract = jax.jit(system.retract)
    starts = [x0] + [np.asarray(retract(jnp.asarray(x0), jnp.asarray(d))) for d in deltas]
    return np.stack(starts)


@functools.partial(jax.jit, static_argnames=("step", "n_steps", "batch"))
def _simulate(step, params, x0s, n_steps, batch):
    def one(x0):
        def body(x, _):
            x_next = step(x, params)
            return x_next, x_next
        return jnp.concatenate([x0[None], jax.lax.scan(body, x0, None, length=n_steps)[1]])
    return _batched(batch, one, x0s)


def simulate(system: System, params, x0s, n_steps: int) -> np.ndarray:
    """Trajectories ``(S, n_steps + 1, state_dim)`` from ``x0s (S, state_dim)`` (for figures)."""
    params = validate_params(system, params or {})
    has_task = system.name in TASKS or (system.robot is not None and system.robot.regulation is not None)
    batch = _task_for(system).batch if has_task else "vmap"
    return np.asarray(_simulate(system.step, params, jnp.asarray(x0s), int(n_steps), batch))


def default_horizon(system: System, horizon_steps: int | None = None) -> int:
    """``horizon_steps`` if given, else the task's default, else ``system.default_steps``."""
    return _horizon(system, _task_for(system), horizon_steps)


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


def evaluate(system: System, params=None, *, horizon_steps: int | None = None, x0s=None,
             robustness_weight: float | None = None) -> Evaluation:
    """Loss, task cost and L_λ of ``params`` (default: ``system.params``).

    Args:
      params: full or partial parameter dict, validated against the specs.
      horizon_steps: rollout length (default: the task's, else the system's).
      x0s: ``(S, state_dim)`` initial states (default: ``system.x0`` alone).
      robustness_weight: ``w`` in seconds (default: the task's).
    """
    task = _task_for(system)
    params = validate_params(system, params or {})
    x0s = np.asarray(system.x0, dtype=np.float64)[None] if x0s is None else np.atleast_2d(x0s)
    weight = task.robustness_weight if robustness_weight is None else float(robustness_weight)
    value, _ = _compiled(_system_key(system), _horizon(system, task, horizon_steps),
                         tuple(sorted(params)), task.gradient)
    loss, aux = value(params, jnp.asarray(x0s), weight)
    return _evaluation(system, params, loss, aux)


# ---------------------------------------------------------------------------
# The Adam loop
# ---------------------------------------------------------------------------

def _finite_tree(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(leaf)))) for leaf in jax.tree_util.tree_leaves(tree))


def _grad_norm(grad) -> float:
    return float(np.sqrt(sum(np.sum(np.asarray(g) ** 2) for g in jax.tree_util.tree_leaves(grad))))


class Descent(NamedTuple):
    """What `descend` returns.

    Attributes:
      history: one dict per iteration (0 = the starting point).
      best_u, best_loss, best_aux: the best accepted point and its loss/aux.
      start_loss, start_aux: loss and aux at ``u0``.
      failure: ``None``, or why ``u0`` itself could not be used.
    """

    history: list
    best_u: object
    best_loss: float
    best_aux: dict
    start_loss: float
    start_aux: dict
    failure: str | None


def descend(objective: Callable, u0, *, iterations: int, learning_rate: float,
            callback: Callable[[dict], None] | None = None,
            should_stop: Callable[[], bool] | None = None, describe: Callable | None = None):
    """Adam on ``objective(u) -> (loss, aux, grad)`` with rejection of invalid steps.

    ``aux`` holds ``cost``, ``robustness`` and optionally ``n_unresolved`` (see
    `_loss_terms`); invalid means a non-finite loss or gradient or ``n_unresolved > 0``.

    Args:
      objective: any function of the unconstrained pytree ``u``; tests can wrap
        the real one to inject failures.
      u0: starting pytree.
      iterations: number of proposals after the evaluation of ``u0``.
      learning_rate: Adam step size (in ``u`` units: about a relative change
        of each parameter near its lower bound).
      callback: called with each history entry as it is made.
      should_stop: polled before each proposal; ``True`` ends the loop early.
      describe: ``(u, loss, aux) -> dict`` of extra history fields (params).

    Returns:
      A `Descent`.
    """
    describe = describe or (lambda u, loss, aux: {})
    optimizer = optax.adam(learning_rate)
    history: list[dict] = []

    def record(iteration, u, loss, aux, grad, accepted, reason):
        entry = {"iteration": iteration, "loss": float(loss), "cost": float(aux["cost"]),
                 "robustness": float(aux["robustness"]), "n_unresolved": int(aux.get("n_unresolved", 0)),
                 "grad_norm": _grad_norm(grad),
                 "accepted": bool(accepted), "reason": reason, **describe(u, loss, aux)}
        history.append(entry)
        if callback is not None:
            callback(entry)

    loss, aux, grad = objective(u0)
    if not np.isfinite(float(loss)):
        record(0, u0, loss, aux, grad, False, "nominal loss not finite")
        return Descent(history, u0, float(loss), aux, float(loss), aux, "nominal loss not finite")
    if not _finite_tree(grad):
        record(0, u0, loss, aux, grad, False, "nominal gradient not finite")
        return Descent(history, u0, float(loss), aux, float(loss), aux, "nominal gradient not finite")
    if int(aux.get("n_unresolved", 0)) > 0:
        reason = f"nominal rollout has {int(aux['n_unresolved'])} unresolved steps"
        record(0, u0, loss, aux, grad, False, reason)
        return Descent(history, u0, float(loss), aux, float(loss), aux, reason)
    record(0, u0, loss, aux, grad, True, "nominal")
    u, opt_state = u0, optimizer.init(u0)
    best = (u0, float(loss), aux)
    scale = 1.0
    for iteration in range(1, int(iterations) + 1):
        if should_stop is not None and should_stop():
            break
        updates, new_state = optimizer.update(grad, opt_state, u)
        proposal = optax.apply_updates(u, jax.tree_util.tree_map(lambda d: scale * d, updates))
        p_loss, p_aux, p_grad = objective(proposal)
        if not np.isfinite(float(p_loss)):
            reason = "rejected: loss not finite"
        elif not _finite_tree(p_grad):
            reason = "rejected: gradient not finite"
        elif int(p_aux.get("n_unresolved", 0)) > 0:
            reason = f"rejected: {int(p_aux['n_unresolved'])} unresolved steps"
        else:
            reason = "accepted"
        accepted = reason == "accepted"
        record(iteration, proposal, p_loss, p_aux, p_grad, accepted, reason)
        if accepted:
            u, opt_state, grad, scale = proposal, new_state, p_grad, 1.0
            if float(p_loss) < best[1]:
                best = (proposal, float(p_loss), p_aux)
        else:
            scale *= 0.5
    return Descent(history, best[0], best[1], best[2], float(loss), aux, None)


def optimize(system: System, params0=None, *, iterations: int, learning_rate: float,
             horizon_steps: int | None = None, keys: Sequence[str] | None = None, seed: int = 0,
             n_starts: int = 1, robustness_weight: float | None = None,
             callback: Callable[[dict], None] | None = None,
             should_stop: Callable[[], bool] | None = None, gradient: str | None = None,
             wrap_objective: Callable[[Callable], Callable] | None = None) -> OptimizationResult:
    """Minimise ``cost + w · L_λ`` over ``keys`` of θ with Adam (see the module docstring).

    Args:
      system: a registered system with a task (`TASKS`).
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
      gradient: ``"reverse"`` or ``"forward"`` (default: the task's); both
        give the same gradient to rounding.
      wrap_objective: optional ``f -> f'`` applied to the compiled
        ``objective(u) -> (loss, aux, grad)`` (for tests: inject failures).

    Returns:
      An `OptimizationResult`; ``optimized`` is the best accepted point.
    """
    task = _task_for(system)
    params = validate_params(system, params0 or {})
    keys = tuple(sorted(system.params) if keys is None else keys)
    unknown = [k for k in keys if k not in system.param_specs]
    if unknown or not keys:
        raise ParameterError(f"keys must be a non-empty subset of {sorted(system.param_specs)}; got {list(keys)}")
    if iterations < 0 or not (learning_rate > 0):
        raise ValueError(f"need iterations >= 0 and learning_rate > 0; got {iterations}, {learning_rate}")
    horizon = _horizon(system, task, horizon_steps)
    weight = task.robustness_weight if robustness_weight is None else float(robustness_weight)
    x0s = jnp.asarray(initial_states(system, n_starts, seed))
    fixed = {k: jnp.asarray(v) for k, v in params.items() if k not in keys}
    _, value_and_grad = _compiled(_system_key(system), horizon, keys, gradient or task.gradient)

    def objective(u):
        return value_and_grad(u, fixed, x0s, weight)
    if wrap_objective is not None:
        objective = wrap_objective(objective)

    def full_params(u):
        theta = from_unconstrained(system, {k: jnp.asarray(v) for k, v in u.items()})
        return {**params, **{k: np.asarray(v) for k, v in theta.items()}}

    def describe(u, loss, aux):
        return {"robustness_per_step": float(aux["robustness"]) * system.dt,
                "params": {k: np.asarray(v).tolist() for k, v in full_params(u).items() if k in keys}}

    u0 = {k: jnp.asarray(v) for k, v in to_unconstrained(system, params, keys).items()}
    outcome = descend(
        objective, u0, iterations=iterations, learning_rate=learning_rate,
        callback=callback, should_stop=should_stop, describe=describe)
    nominal = _evaluation(system, params, outcome.start_loss, outcome.start_aux)
    if outcome.failure:
        return OptimizationResult(nominal, nominal, outcome.history, f"failed: {outcome.failure}")
    optimized = _evaluation(system, full_params(outcome.best_u), outcome.best_loss, outcome.best_aux)
    status = "improved" if outcome.best_loss < nominal.loss else "no_improvement"
    return OptimizationResult(nominal, optimized, outcome.history, status)
