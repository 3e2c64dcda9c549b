"""The controller's state along received plant states, by the law's own update (no ROS).

``sensor_msgs/JointState`` carries the plant's state but not the controller's
``c`` (a PID's integral, a policy's previous action), which the Jacobians of
a law with state depend on.  `observe` fills it into every state of a
`lyap_monitor.samples.Block`: ``c`` starts at the law's start value ``c0``
at each stream (re)start (a new generation) and is stepped
``c_{i+1} = next_state(x_i with c_i; θ)`` over the states the stream skipped
as transient (``Block.lead``) and over all of the block's states, whichever
of them the Jacobians use, with the block's θ, in one jitted ``lax.scan``.
It is exact when the stream starts where the controller started (a recording
from the controller's start, a simulator after its reset); docs/controllers.md.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Observer(NamedTuple):
    """The observer of one system.

    Attributes:
      c0: the controller's state at a stream (re)start ``(nc,)``.
      c_slice: where ``c`` sits in a state ``x (state_dim,)``.
      scan: jitted ``(states (k, state_dim), c (nc,), θ) -> (states with c filled (k, state_dim), c after the
        last state (nc,))``.
    """

    c0: np.ndarray
    c_slice: slice
    scan: Callable


class Observed(NamedTuple):
    """Where an observer stands: the generation of the last block and ``c`` after its last state ``(nc,)``."""

    generation: int | None
    c: np.ndarray | None


START = Observed(None, None)


def make(system) -> Observer | None:
    """The `Observer` of a robot `System` whose controller has a state; ``None`` for one without."""
    robot = system.robot
    if robot is None or robot.next_state is None:
        return None
    c_slice, next_state = robot.layout.c_slice, robot.next_state

    def scan(states, c, theta):
        def one(c_i, x):
            x = x.at[c_slice].set(c_i)
            return next_state(x, theta), x

        c_end, filled = jax.lax.scan(one, c, states)
        return filled, c_end

    return Observer(np.asarray(system.x0, np.float64)[c_slice].copy(), c_slice, jax.jit(scan))


def _theta(theta) -> dict:
    return {k: jnp.asarray(v, jnp.float64) for k, v in theta.items()}


def observe(observer: Observer | None, observed: Observed, block, theta) -> tuple[Observed, np.ndarray]:
    """``(where the observer stands after ``block``, the block's states with ``c`` filled (hop, state_dim))``.

    ``block`` is a `lyap_monitor.samples.Block`; a block of another generation
    than ``observed``'s restarts ``c`` at ``c0``.  Without an observer (a law
    without state) the states are returned as they are.
    """
    if observer is None:
        return observed, block.states
    c = observer.c0 if observed.generation != block.generation else observed.c
    theta = _theta(theta)
    if block.lead.shape[0]:
        _, c = observer.scan(jnp.asarray(block.lead), jnp.asarray(c), theta)
    states, c = observer.scan(jnp.asarray(block.states), jnp.asarray(c), theta)
    return Observed(block.generation, np.asarray(c)), np.asarray(states)


def warm_up(observer: Observer | None, x0: np.ndarray, sizes, theta) -> None:
    """Compile the scan for blocks of each of ``sizes`` states (e.g. hop and transient), from ``x0``."""
    if observer is None:
        return
    for k in sorted({int(k) for k in sizes if k > 0}):
        observer.scan(jnp.asarray(np.repeat(np.asarray(x0, np.float64)[None], k, axis=0)),
                      jnp.asarray(observer.c0), _theta(theta))
