"""A traced function with its dead equations removed before JAX transforms it (no ROS).

MJX's ``step`` computes more than the next state: geom and site frames,
energies, contact and sensor data that a rollout of ``(qpos, qvel)`` never
reads.  XLA removes that code from the compiled program, but only at the
end: every JAX transformation in between (``jacfwd`` of ``jacfwd`` for the
co-design loss, ``vmap`` over a batch) traces and rewrites it first, and
trace time is proportional to the equations it sees.  `without_dead_code`
traces the function once per argument types, drops the equations no output
depends on (JAX's own ``dce_jaxpr``) and evaluates the remaining jaxpr; for
the arm's step 28 % of the equations go
(docs/design.md#compile-time-of-the-co-design-loss-issue-15-item-5).
"""
from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.extend.core
from jax._src.interpreters import partial_eval  # dce_jaxpr: JAX's dead-code pass (not re-exported)


def without_dead_code(fn: Callable) -> Callable:
    """``fn`` (a pure function of arrays returning arrays) evaluated from its dead-code-free jaxpr.

    The same values and derivatives as ``fn``; traceable under every
    transformation.  ``fn`` must not close over traced values (it is traced
    on its own, once per tree structure, shapes, dtypes and weak types of its
    arguments).
    """
    @functools.lru_cache(maxsize=16)
    def jaxpr_for(in_tree, in_avals):
        args = jax.tree.unflatten(in_tree, [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type)
                                            for a in in_avals])
        closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*args)
        jaxpr, _ = partial_eval.dce_jaxpr(closed.jaxpr, [True] * len(closed.jaxpr.outvars))
        return jax.extend.core.jaxpr_as_fun(jax.extend.core.ClosedJaxpr(jaxpr, closed.consts)), \
            jax.tree.structure(out_shape)

    @functools.wraps(fn)
    def wrapped(*args):
        leaves, in_tree = jax.tree.flatten(args)
        evaluate, out_tree = jaxpr_for(in_tree, tuple(jax.typeof(leaf) for leaf in leaves))
        return jax.tree.unflatten(out_tree, evaluate(*leaves))

    return wrapped
