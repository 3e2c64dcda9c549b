"""PID on torque actuators with its integral as controller state, as ros2_control's ``control_toolbox`` computes it.

Once per control period of length dt, on each joint of ``joints``:
``e = posture − q``, ``ė = −q̇``, ``i_term ← clamp(i_term + dt·i·e, i_clamp_min, i_clamp_max)``,
``τ = p·e + i_term + d·ė + τ_g + τ_ff`` [N·m or N], ``ctrl = τ / gear``.
``i_term`` (n,) [N·m] is the controller state (tangent directions ``dc:i_term:<joint>``), 0 at the start.
The spec's gains have the layout of a ros2_control controller YAML:
``gains: {<joint>: {p, i, d, i_clamp_max, i_clamp_min}}`` (``i``, ``d`` default 0, the clamps ±∞).
Tunable: ``Kp``, ``Ki``, ``Kd`` (n,) in [0, ∞), also known by their ros2_control names
``gains.<joint>.p``/``.i``/``.d`` (`law.Law.aliases`).
"""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from lyap_monitor.systems.base import ParamSpec
from lyap_monitor.systems.controllers.law import SpecError
from lyap_monitor.systems.controllers.law import Law, Plant

GAIN_KEYS = ("p", "i", "d", "i_clamp_max", "i_clamp_min")
HINT = "a PID (gains) drives torque actuators: make it a <motor>, or drop 'gains' to use the model's actuators"


def parse_gains(data, joints: tuple[str, ...], label: str) -> dict[str, np.ndarray]:
    """``{key: (n,) float64}`` for `GAIN_KEYS` from ``gains: {<joint>: {p: .., ...}}``; `SpecError` in one line."""
    if not isinstance(data, dict) or not all(isinstance(k, str) for k in data):
        raise SpecError(f"controller spec {label}: 'gains' must be a mapping <joint>: {{p: .., i: .., d: .., "
                       f"i_clamp_max: .., i_clamp_min: ..}}")
    extra = sorted(set(data) - set(joints))
    if extra:
        raise SpecError(f"controller spec {label}: 'gains' names {extra[0]!r}, which is not in 'joints'")
    out = {k: np.empty(len(joints)) for k in GAIN_KEYS}
    defaults = {"i": 0.0, "d": 0.0, "i_clamp_max": math.inf, "i_clamp_min": -math.inf}
    for n, joint in enumerate(joints):
        gains = data.get(joint)
        if not isinstance(gains, dict):
            raise SpecError(f"controller spec {label}: missing gains of joint {joint!r} (gains.{joint}.p is required)")
        unknown = sorted(set(gains) - set(GAIN_KEYS))
        if unknown:
            raise SpecError(f"controller spec {label}: unknown gain gains.{joint}.{unknown[0]} "
                           f"(known: {', '.join(GAIN_KEYS)})")
        if "p" not in gains:
            raise SpecError(f"controller spec {label}: missing gain gains.{joint}.p")
        for key in GAIN_KEYS:
            value = gains.get(key, defaults.get(key))
            if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
                raise SpecError(f"controller spec {label}: gains.{joint}.{key} must be a number; got {value!r}")
            if key in "pid" and not (math.isfinite(value) and value >= 0):
                raise SpecError(f"controller spec {label}: gains.{joint}.{key} must be finite and >= 0; got {value!r}")
            out[key][n] = float(value)
        if not out["i_clamp_min"][n] <= 0 <= out["i_clamp_max"][n]:
            raise SpecError(f"controller spec {label}: gains.{joint} needs i_clamp_min <= 0 <= i_clamp_max "
                           f"(i_term starts at 0)")
    return out


def make(plant: Plant, posture, gains: dict[str, np.ndarray], tau_const) -> Law:
    """The PID law of ``plant.joints`` (torque joints); ``gains`` from `parse_gains`, ``tau_const`` (n,)."""
    j, nq, hold, dt = plant.joints, plant.nq, plant.hold, plant.dt
    act_j, gear_j, posture_j, tau_j = (jnp.asarray(v) for v in (j.act, j.gear, posture, tau_const))
    lo, hi = jnp.asarray(gains["i_clamp_min"]), jnp.asarray(gains["i_clamp_max"])

    def step(x, c, params):
        e, e_dot = posture_j - x[j.qpos], -x[nq + j.dof]
        i_term = jnp.clip(c + dt * params["Ki"] * e, lo, hi)
        tau = params["Kp"] * e + i_term + params["Kd"] * e_dot + tau_j
        return hold(x).at[act_j].set(tau / gear_j), i_term

    n = len(j.names)
    specs = {"Kp": ParamSpec((n,), 0.0, math.inf, "N·m/rad", "PID proportional gains (gains.<joint>.p)"),
             "Ki": ParamSpec((n,), 0.0, math.inf, "N·m/(rad·s)", "PID integral gains (gains.<joint>.i)"),
             "Kd": ParamSpec((n,), 0.0, math.inf, "N·m·s/rad", "PID derivative gains (gains.<joint>.d)")}
    return Law(description=f"PID on {n} torque actuators", step=step, c0=np.zeros(n),
               state_labels=tuple(f"dc:i_term:{name}" for name in j.names),
               params={"Kp": gains["p"], "Ki": gains["i"], "Kd": gains["d"]}, param_specs=specs,
               aliases={f"gains.{name}.{k}": (key, n) for n, name in enumerate(j.names)
                        for k, key in (("p", "Kp"), ("i", "Ki"), ("d", "Kd"))})
