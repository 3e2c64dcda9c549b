"""`descend`: Adam with rejection of invalid steps, on any ``objective(u) -> (loss, aux, grad)``.

Each iteration proposes ``u + s · adam_update(g)``.  A proposal is rejected
(`_rejection_reason`) when its loss or gradient is not finite, or when its
rollout has unresolved steps (``aux["n_unresolved"] > 0``; see
`lyap_monitor.optimize` and docs/design.md#resolved-steps).  On rejection
nothing is applied, Adam's state is kept, and the step scale ``s`` is halved
for the next proposal (it returns to 1 after an accepted step).  The best
accepted point is returned.  The starting point is checked by the same rule:
if it fails, nothing is proposed.  Nothing steps from the last proposal, so its
gradient is never used: given ``value``, it is evaluated by ``value`` alone (a
finite-difference gradient saves all but one of its 2K + 1 loss evaluations)
and judged by its loss and resolution.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import numpy as np
import optax


def _finite_tree(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(leaf)))) for leaf in jax.tree_util.tree_leaves(tree))


def _grad_norm(grad) -> float | None:
    if grad is None:
        return None
    return float(np.sqrt(sum(np.sum(np.asarray(g) ** 2) for g in jax.tree_util.tree_leaves(grad))))


def _rejection_reason(loss, aux: dict, grad) -> str | None:
    """Why a point cannot be used (``None`` if it can): non-finite loss or gradient (if any), unresolved steps."""
    if not np.isfinite(float(loss)):
        return "loss not finite"
    if grad is not None and not _finite_tree(grad):
        return "gradient not finite"
    n_unresolved = int(aux.get("n_unresolved", 0))
    if n_unresolved > 0:
        return f"rollout has {n_unresolved} unresolved steps"
    return None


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
            should_stop: Callable[[], bool] | None = None, describe: Callable | None = None,
            value: Callable | None = None) -> Descent:
    """Adam on ``objective(u) -> (loss, aux, grad)`` with rejection of invalid steps (module docstring).

    ``aux`` holds ``cost``, ``robustness`` and optionally ``n_unresolved``.

    Args:
      objective: any function of the unconstrained pytree ``u``; tests can wrap
        the real one to inject failures.
      u0: starting pytree.
      iterations: number of proposals after the evaluation of ``u0``.
      learning_rate: Adam step size (in ``u`` units: about a relative change
        of each parameter near its lower bound, see `lyap_monitor.box_map`).
      callback: called with each history entry as it is made.
      should_stop: polled before each proposal; ``True`` ends the loop early.
      describe: ``(u, loss, aux) -> dict`` of extra history fields (params).
      value: optional ``value(u) -> (loss, aux)``, the objective without its
        gradient, for the last proposal (its history entry has
        ``grad_norm: None``); default: ``objective`` there too.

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
    problem = _rejection_reason(loss, aux, grad)
    if problem is not None:
        reason = f"nominal {problem}"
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
        if value is not None and iteration == int(iterations):
            (p_loss, p_aux), p_grad = value(proposal), None
        else:
            p_loss, p_aux, p_grad = objective(proposal)
        problem = _rejection_reason(p_loss, p_aux, p_grad)
        accepted = problem is None
        record(iteration, proposal, p_loss, p_aux, p_grad, accepted,
               "accepted" if accepted else f"rejected: {problem}")
        if accepted:
            u, opt_state, grad, scale = proposal, new_state, p_grad, 1.0
            if float(p_loss) < best[1]:
                best = (proposal, float(p_loss), p_aux)
        else:
            scale *= 0.5
    return Descent(history, best[0], best[1], best[2], float(loss), aux, None)
