"""The `System` record: one autonomous transition map x_{i+1} = Φ(x_i; θ).

Every built-in system, plain JAX or MJX robot, is one immutable `System`.
The numerical core only needs `step`, `retract`, `difference`, `dt` and
`tangent_dim`; the rest is metadata for the CLI, the nodes and the tests,
and an optional `Task` (what ``lyap optimize`` minimises for this system).
A `System` compares and hashes by identity, so compile caches can key on it.

State conventions
-----------------
* ``x`` is a flat float64 vector of shape ``(state_dim,)``.  For MJX robots it
  is ``concat(qpos, qvel[, act][, t])``; extra non-tangent entries (such as the
  gait clock ``t``) are carried in ``x`` but excluded from the tangent space.
* The tangent space has dimension ``tangent_dim`` (``2 nv + na`` for robots).
  ``retract(x, δ)`` maps a tangent vector ``δ`` (shape ``(tangent_dim,)``) to
  the state ``x ⊕ δ``; ``difference(x_a, x_b)`` returns ``δ`` with
  ``x_b ⊕ δ = x_a``.  For Euclidean systems these are ``+`` and ``-``.
* ``params`` is a flat ``dict[str, array]`` of controller gains and hardware
  parameters θ.  It is a traced input of ``step``: new values never trigger a
  recompilation.
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, Callable, Mapping

import numpy as np

from lyap_monitor.errors import UserError

if TYPE_CHECKING:  # the registry (and so `lyap --help`, the launch file) imports this module without jax
    import jax

Params = Mapping[str, "jax.Array"]
StepFn = Callable[["jax.Array", Params], "jax.Array"]


def euclidean_retract(x: jax.Array, delta: jax.Array) -> jax.Array:
    """``x ⊕ δ = x + δ`` for systems whose state space is R^d."""
    return x + delta


def euclidean_difference(x_a: jax.Array, x_b: jax.Array) -> jax.Array:
    """``x_a ⊖ x_b = x_a - x_b`` for systems whose state space is R^d."""
    return x_a - x_b


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """Description and admissible range of one entry of θ.

    Attributes:
      shape: array shape of the parameter (``()`` for a scalar).
      lower, upper: inclusive bounds applied elementwise; a value outside is
        invalid (not clipped).
      unit: physical unit, for docs, ROS parameter descriptors and tables.
      description: one line.
      kind: ``"gain"`` (controller) or ``"hardware"`` (plant).
    """

    shape: tuple[int, ...]
    lower: float
    upper: float
    unit: str
    description: str
    kind: str = "gain"


@dataclasses.dataclass(frozen=True, eq=False)
class Task:
    """The system-specific part of the co-optimisation loss (`lyap_monitor.optimize`).

    Attributes:
      cost: ``(x0 (n,), states (N, n) = x_1..x_N, params, dt) -> (cost, metrics)``,
        a scalar and a dict of scalar diagnostics (e.g. mean velocity), for one
        rollout; the loss averages both over the starts.  Pure JAX.
      description: one line stating the cost and its unit.
      robustness_weight: default ``w`` in seconds (loss = cost + w · L_λ[1/s]).
      start_spread: ``(tangent_dim,)`` half-widths of the uniform tangent
        perturbation of ``x0`` that gives the random initial states.
      gradient: ``"reverse"``, ``"forward"`` or ``"fd"`` (see `lyap_monitor.optimize`).
      iterations, learning_rate: the defaults of ``lyap optimize`` (Adam
        iterations and step size on the box-mapped parameters).
      horizon_steps: default rollout length (``None``: ``System.default_steps``).
      batch: ``"vmap"``, ``"map"`` or ``"auto"`` over starts and FD
        perturbations (`lyap_monitor.parallel.batch_mode`).
      check_resolution: reject proposals with unresolved steps; off for
        contact models, whose impacts are legitimately near-singular.
      fd_step: finite-difference step in the unconstrained variable for
        ``gradient="fd"`` (about a relative change of the parameter near its
        lower bound): the width over which the gradient smooths the loss.
      gradient_differences: default ``"central"`` (2K + 1 losses) or
        ``"forward"`` (K + 1) differences of a finite-difference gradient
        (`lyap_monitor.mujoco_loss.fd_shifts`).
      gains_robustness_weight: ``w`` [s] of an optimisation of the controller
        gains alone (the optimizer node's default; ``None``: ``robustness_weight``),
        for tasks whose default ``w`` counts on hardware parameters to move L_λ.
    """

    cost: Callable
    description: str
    robustness_weight: float
    start_spread: np.ndarray
    gradient: str
    iterations: int
    learning_rate: float
    horizon_steps: int | None = None
    batch: str = "vmap"
    check_resolution: bool = True
    fd_step: float = 0.05
    gradient_differences: str = "central"
    gains_robustness_weight: float | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class System:
    """An autonomous discrete-time system x_{i+1} = step(x_i, params).

    Attributes:
      name: registry name (``"vanderpol"``, ``"manipulator"``, ...).
      summary: one-line description.
      dt: seconds per application of ``step`` (timestep × substeps).
        Exponents per second = exponents per step / dt.
      step: pure JAX function ``(x (state_dim,), params) -> x_next (state_dim,)``.
      x0: default initial state, shape ``(state_dim,)``.
      params: default θ, ``dict[str, np.ndarray]``.
      param_specs: ``dict[str, ParamSpec]`` with the same keys as ``params``.
      tangent_dim: dimension d of the tangent space (Jacobians are d×d).
      default_steps: rollout length used by ``lyap spectrum/analyze`` when
        ``--steps`` is not given.
      default_transient: steps discarded before averaging by default.
      retract, difference: the manifold operations described in the module
        docstring (Euclidean by default).
      state_labels: optional names of the tangent coordinates, ``(tangent_dim,)``.
      robot: optional robot-specific extras (MuJoCo model, joint names, ...),
        defined by the robot modules; ``None`` for plain systems.
      task: the optimisation `Task`, or ``None`` if the system has none.
    """

    name: str
    summary: str
    dt: float
    step: StepFn
    x0: np.ndarray
    params: Mapping[str, np.ndarray]
    param_specs: Mapping[str, ParamSpec]
    tangent_dim: int
    default_steps: int
    default_transient: int = 0
    retract: Callable[[jax.Array, jax.Array], jax.Array] = euclidean_retract
    difference: Callable[[jax.Array, jax.Array], jax.Array] = euclidean_difference
    state_labels: tuple[str, ...] = ()
    robot: Any = None
    task: Task | None = None

    @property
    def state_dim(self) -> int:
        """Length of the stored state vector ``x`` (may exceed ``tangent_dim``)."""
        return int(np.shape(self.x0)[0])


class ParameterError(UserError):
    """An invalid parameter set: unknown name, wrong shape, non-finite or out of range."""


def validate_params(system: System, updates: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Return ``system.params`` updated by ``updates``, or raise `ParameterError`.

    Every update is checked before any is applied, so a batch that mixes valid
    and invalid entries changes nothing.  Scalars are broadcast to the
    parameter's shape.

    Raises:
      ParameterError: naming the first offending key and the reason.
    """
    merged = {k: np.asarray(v, dtype=np.float64) for k, v in system.params.items()}
    for key, value in updates.items():
        spec = system.param_specs.get(key)
        if spec is None:
            known = ", ".join(sorted(system.param_specs))
            raise ParameterError(f"unknown parameter {key!r} for {system.name} (known: {known})")
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ParameterError(f"parameter {key!r}: not a number ({exc})") from None
        try:
            arr = np.broadcast_to(arr, spec.shape).copy()
        except ValueError:
            raise ParameterError(
                f"parameter {key!r}: shape {arr.shape} does not fit {spec.shape}") from None
        if not np.all(np.isfinite(arr)):
            raise ParameterError(f"parameter {key!r}: non-finite value {arr.tolist()}")
        if np.any(arr < spec.lower) or np.any(arr > spec.upper):
            raise ParameterError(
                f"parameter {key!r}: {arr.tolist()} outside [{spec.lower}, {spec.upper}] {spec.unit}")
        merged[key] = arr
    return merged
