"""The joints a law drives: each resolved to its one actuator, checked, and the constant torques of a spec."""
from __future__ import annotations

import mujoco
import numpy as np

from lyap_monitor.systems.controllers.law import JointActuators, SpecError

HINGE, SLIDE = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)


def name_of(model, obj, i: int) -> str:
    return mujoco.mj_id2name(model, obj, i) or f"#{i}"


def actuator_kind(model, a: int) -> str | None:
    """``None`` for a torque input (motor), else a short description of the servo."""
    bias = model.actuator_biasprm[a]
    if int(model.actuator_dyntype[a]) != int(mujoco.mjtDyn.mjDYN_NONE):
        return "an actuator with internal dynamics (dyntype != none)"
    if int(model.actuator_gaintype[a]) != int(mujoco.mjtGain.mjGAIN_FIXED) or (
            int(model.actuator_biastype[a]) != int(mujoco.mjtBias.mjBIAS_NONE) and np.any(bias[:3] != 0)):
        if bias[1] != 0:
            return f"a position servo (kp = {-bias[1]:g}): its ctrl is a position setpoint, not a torque"
        if bias[2] != 0:
            return f"a velocity servo (kv = {-bias[2]:g}): its ctrl is a velocity setpoint, not a torque"
        return "not a pure torque input (gain/bias law)"
    return None  # a motor (a scaled gain is still a torque input: ctrl = τ / (gear · gain))


def joint_actuators(model, jid: int) -> list[int]:
    """The actuators with a joint transmission on joint ``jid``."""
    return [a for a in range(model.nu) if int(model.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT)
            and model.actuator_trnid[a, 0] == jid]


def resolve(model, names, label: str, role: str, hint: str, torque: bool = True) -> JointActuators:
    """The `JointActuators` of the joints ``names`` of ``model``; `SpecError` on a mismatch.

    ``role`` names the joints in messages (``"PD"``); ``torque``: each actuator must be a
    torque input (a motor), and ``hint`` says what to change in the spec if it is not.  ``gear``
    is ``gear · gain`` for motors and 1 for servos (their ctrl is a setpoint).
    """
    jname = [name_of(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)]
    acts, gear = [], []
    for name in names:
        jid = jname.index(name)
        if int(model.jnt_type[jid]) not in (HINGE, SLIDE):
            raise SpecError(f"model {label}: {role} joint {name!r} is not a hinge or slide joint")
        found = joint_actuators(model, jid)
        if len(found) != 1:
            raise SpecError(f"model {label}: {role} joint {name!r} needs exactly one actuator with a joint "
                           f"transmission; has {len(found)}")
        kind = actuator_kind(model, found[0])
        if torque and kind is not None:
            raise SpecError(f"model {label}: actuator {name_of(model, mujoco.mjtObj.mjOBJ_ACTUATOR, found[0])!r} "
                           f"on {role} joint {name!r} is {kind}; {hint}")
        acts.append(found[0])
        gear.append(float(model.actuator_gear[found[0], 0] * model.actuator_gainprm[found[0], 0])
                    if kind is None else 1.0)
    ids = [jname.index(n) for n in names]
    return JointActuators(names=tuple(names), qpos=np.array([model.jnt_qposadr[j] for j in ids], dtype=int),
                          dof=np.array([model.jnt_dofadr[j] for j in ids], dtype=int),
                          act=np.asarray(acts, dtype=int), gear=np.asarray(gear))


def constant_torque(model, joints: JointActuators, qpos0, posture, feedforward, gravity: bool) -> np.ndarray:
    """``τ_ff (+ τ_g)`` (n,) [N·m or N]: ``τ_g`` is ``qfrc_bias`` at q̇ = 0 in ``qpos0`` with the joints at ``posture``."""
    tau = np.array(feedforward, dtype=np.float64)
    if gravity:
        data = mujoco.MjData(model)
        data.qpos[:] = qpos0
        data.qpos[joints.qpos] = posture
        mujoco.mj_forward(model, data)
        tau += data.qfrc_bias[joints.dof]
    return tau
