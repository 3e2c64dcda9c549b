"""The box map: unconstrained optimiser variables ``u`` <-> parameters θ inside their bounds.

Adam works on unconstrained ``u``; every optimised parameter is
``θ = lo + (hi − lo) · sigmoid(u)`` with ``[lo, hi]`` its `ParamSpec` bounds,
elementwise, so every iterate lies strictly inside the bounds (masses,
lengths and gains stay positive when the lower bound is 0).  Near the lower
bound this is ``θ ≈ lo + (hi − lo)·e^u``, a log-parametrisation, so a step in
``u`` is roughly a relative step in θ.  A half-infinite range uses
``lo + e^u`` (or ``hi − e^{−u}``), an infinite one the identity.  Starting
values on a bound are moved inside by 1e-6 of the range.
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lyap_monitor.systems.base import System


def _bounds(system: System, key: str) -> tuple[float, float]:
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
