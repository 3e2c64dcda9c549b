"""A user's JAX controller for the tests: joint PD whose damping acts on a low-pass filtered velocity.

State ``c`` (n,) is the filtered velocity [rad/s]: ``c' = c + a (q̇ − c)`` per period; torque
``τ = −kp (q − posture) − kd c'``.  Options: ``posture``, ``kp``, ``kd`` (lists, one per joint), ``a``.
"""
import math

import jax.numpy as jnp
import numpy as np

from lyap_monitor.systems.base import ParamSpec
from lyap_monitor.systems.controllers.law import Law


def make(plant, options):
    joints = plant.joints
    posture = jnp.asarray(options["posture"], dtype=float)
    a = float(options["a"])

    def step(x, c, params):
        q, qdot = x[joints.qpos], x[plant.nq + joints.dof]
        c_next = c + a * (qdot - c)
        tau = -params["kp"] * (q - posture) - params["kd"] * c_next
        return plant.hold(x).at[joints.act].set(tau / joints.gear), c_next

    n = len(joints.names)
    return Law(description=f"filtered-velocity PD on {n} joints", step=step, c0=np.zeros(n),
               state_labels=tuple(f"dc:vfilt:{j}" for j in joints.names),
               params={"kp": np.asarray(options["kp"], float), "kd": np.asarray(options["kd"], float)},
               param_specs={"kp": ParamSpec((n,), 0.0, math.inf, "N·m/rad", "stiffness"),
                            "kd": ParamSpec((n,), 0.0, math.inf, "N·m·s/rad", "damping on the filtered velocity")})


def broken(plant, options):
    raise RuntimeError("calibration file missing")
