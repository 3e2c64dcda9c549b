"""The model's own actuators as the controller: their ctrl is held, carried in the state (no controller state).

Position, velocity and ``general`` servos and motors act as the model says;
their ctrl is not a function of the state but *held* entries of it
(``x_plant = (qpos, qvel, act, held)``) that a step keeps constant.  The held
value comes from the spec's ``setpoint``, else the keyframe's ``ctrl``, else 0.
"""
from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np

from lyap_monitor.systems.controllers.joints import joint_actuators, name_of
from lyap_monitor.systems.controllers.law import Law, Plant, SpecError


def held_controls(model, driven: list[int], key: int | None, setpoint: dict, spec_label: str,
                  label: str) -> tuple[list[int], np.ndarray, set]:
    """``(held actuators, their default ctrl (n_held,), the actuators a setpoint names)``.

    Every actuator not in ``driven`` is held; `SpecError` for a setpoint that names no actuator.
    """
    held_act = [a for a in range(model.nu) if a not in driven]
    act_names = [name_of(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in range(model.nu)]
    jname = [name_of(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)]
    held_default = np.asarray(model.key_ctrl[key][held_act] if key is not None else np.zeros(len(held_act)))
    setpoint_act = set()
    for name, value in setpoint.items():
        if name in act_names:
            a = act_names.index(name)
        elif name in jname and len(joint_actuators(model, jname.index(name))) == 1:
            a = joint_actuators(model, jname.index(name))[0]
        else:
            raise SpecError(f"controller spec {spec_label}: setpoint {name!r} is neither an actuator nor a joint "
                           f"with one actuator of model {label} (actuators: {act_names})")
        if a in driven:
            raise SpecError(f"controller spec {spec_label}: setpoint {name!r} is on a PD joint")
        held_default[held_act.index(a)] = float(value)
        setpoint_act.add(a)
    return held_act, held_default, setpoint_act


def make_hold(nu: int, held_act: list[int], held_start: int):
    """``x_plant -> ctrl (nu,)``: the held entries ``x_plant[held_start:]`` at ``held_act``, 0 elsewhere."""
    held_act_j, n_held = jnp.asarray(held_act, dtype=int), len(held_act)

    def hold(x):
        ctrl = jnp.zeros(nu, dtype=x.dtype)
        if n_held:
            ctrl = ctrl.at[held_act_j].set(x[held_start:held_start + n_held])
        return ctrl
    return hold


def make(plant: Plant) -> Law:
    """The servo-hold law of ``plant`` (every actuator held)."""
    return Law(description=f"its own {plant.nu} actuators, ctrl held", step=lambda x, c, params: (plant.hold(x), c))
