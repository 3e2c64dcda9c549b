"""Joint PD on torque actuators: ``τ = −kp (q − posture) − kd q̇ + τ_g + τ_ff`` (no controller state).

On each joint of the spec's ``joints``, through its one torque actuator
(``ctrl = τ / gear``); ``τ_g + τ_ff`` is `joints.constant_torque`.  The
actuators on other joints are held (`servo_hold`).  Tunable: ``Kp`` [N·m/rad]
and ``Kd`` [N·m·s/rad], one per joint, in [0, ∞).
"""
from __future__ import annotations

import math

import jax.numpy as jnp

from lyap_monitor.systems.base import ParamSpec
from lyap_monitor.systems.controllers.law import Law, Plant

HINT = "drop kp/kd from the spec to use the model's actuators as the controller, or make it a <motor>"


def make(plant: Plant, posture, kp, kd, tau_const) -> Law:
    """The PD law of ``plant.joints`` (resolved as torque joints) with constant torques ``tau_const`` (n,)."""
    j = plant.joints
    nq, hold = plant.nq, plant.hold
    pd_act_j, gear_j, posture_j, tau_j = (jnp.asarray(v) for v in (j.act, j.gear, posture, tau_const))
    pd_qpos, pd_dof = j.qpos, j.dof

    def step(x, c, params):
        tau = -params["Kp"] * (x[pd_qpos] - posture_j) - params["Kd"] * x[nq + pd_dof] + tau_j
        return hold(x).at[pd_act_j].set(tau / gear_j), c

    n = len(j.names)
    # [0, inf): the box map is then theta = e^u, a log-parametrisation at any scale of gains
    specs = {"Kp": ParamSpec((n,), 0.0, math.inf, "N·m/rad", "joint stiffness gains"),
             "Kd": ParamSpec((n,), 0.0, math.inf, "N·m·s/rad", "joint damping gains")}
    return Law(description=f"joint PD on {n} torque actuators", step=step,
               params={"Kp": kp, "Kd": kd}, param_specs=specs)

