"""A robot `System` from any MJCF file and a joint-PD controller spec (YAML), for ``lyap bag --model``.

Controller spec (YAML mapping)::

    joints: [q1, q2]        # hinge joints, as named in the JointStates (and the MJCF)
    posture: [0.0, 0.0]     # q_ref [rad], one per joint
    kp: [20.0, 20.0]        # N·m/rad
    kd: [5.0, 5.0]          # N·m·s/rad
    base_body: torso        # optional: floating base body (its free joint comes from /odom)
    substeps: 1             # optional: MuJoCo timesteps per control period

Control law (zero-order hold over a control period):
``τ_j = −kp_j (q_j − posture_j) − kd_j q̇_j`` on joint j, applied through the
one actuator with a joint transmission on that joint (``ctrl = τ / gear``).
θ = ``{"Kp": kp, "Kd": kd}`` (gains; the model has no hardware parameters),
so the Jacobians are those of exactly this closed loop.  x0 = (qpos0, 0).
"""
from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import yaml
from lyap_monitor._mjx import mjx

from lyap_monitor.errors import UserError
from lyap_monitor.systems.base import ParamSpec, System
from lyap_monitor.systems import mjx_robot


class SpecError(UserError):
    """The MJCF or the controller spec cannot be used; one line."""


def _vector(spec: dict, key: str, n: int) -> np.ndarray:
    value = np.asarray(spec.get(key), dtype=np.float64) if key in spec else None
    if value is None or value.shape != (n,) or not np.isfinite(value).all():
        raise SpecError(f"controller spec: {key!r} must be {n} finite numbers, one per joint")
    return value


def load(model_path: str, spec_path: str) -> System:
    """The `System` of the MJCF ``model_path`` under the PD controller of ``spec_path`` (module docstring).

    Raises:
      SpecError: unreadable files, unknown joints, a joint without exactly one
        joint actuator, a base body without a free joint, or malformed values.
      mjx_robot.UnsupportedModelError: ball joints or actuator activations.
    """
    try:
        mj_model = mujoco.MjModel.from_xml_path(str(model_path))
    except (ValueError, OSError) as exc:
        raise SpecError(f"cannot load MJCF {model_path}: {str(exc).splitlines()[0]}") from None
    try:
        spec = yaml.safe_load(pathlib.Path(spec_path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise SpecError(f"cannot read controller spec {spec_path}: {exc}") from None
    if not isinstance(spec, dict) or not isinstance(spec.get("joints"), list) or not spec["joints"]:
        raise SpecError(f"controller spec {spec_path} must be a mapping with a non-empty 'joints' list")
    joints = tuple(str(j) for j in spec["joints"])
    n = len(joints)
    posture, kp, kd = (_vector(spec, k, n) for k in ("posture", "kp", "kd"))
    substeps = spec.get("substeps", 1)
    if not isinstance(substeps, int) or isinstance(substeps, bool) or substeps < 1:
        raise SpecError(f"controller spec: 'substeps' must be a positive integer; got {substeps!r}")
    base_body = spec.get("base_body")
    if base_body is not None:
        base_body = str(base_body)
        bid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, base_body)
        if bid < 0 or not any(mj_model.jnt_bodyid[j] == bid and mj_model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
                              for j in range(mj_model.njnt)):
            raise SpecError(f"{model_path}: base_body {base_body!r} is not a body with a free joint")
    qpos_index, dof_index, act_index, gear = [], [], [], []
    for name in joints:
        jid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0 or mj_model.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE:
            raise SpecError(f"{model_path}: no hinge joint {name!r}")
        acts = [a for a in range(mj_model.nu) if mj_model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
                and mj_model.actuator_trnid[a, 0] == jid]
        if len(acts) != 1:
            raise SpecError(f"{model_path}: joint {name!r} needs exactly one joint actuator; has {len(acts)}")
        qpos_index.append(int(mj_model.jnt_qposadr[jid]))
        dof_index.append(int(mj_model.jnt_dofadr[jid]))
        act_index.append(acts[0])
        gear.append(float(mj_model.actuator_gear[acts[0], 0]))
    qpos_i, dof_i, act_i = (jnp.asarray(v) for v in (qpos_index, dof_index, act_index))
    gear_v, posture_v, nq, nu = jnp.asarray(gear), jnp.asarray(posture), int(mj_model.nq), int(mj_model.nu)

    def controller(x, params):
        tau = -params["Kp"] * (x[qpos_i] - posture_v) - params["Kd"] * x[nq + dof_i]
        return jnp.zeros(nu).at[act_i].set(tau / gear_v)

    with jax.ensure_compile_time_eval():
        mjx_model = mjx.put_model(mj_model)
    specs = {"Kp": ParamSpec((n,), 0.0, 1e6, "N·m/rad", "joint stiffness gains"),
             "Kd": ParamSpec((n,), 0.0, 1e6, "N·m·s/rad", "joint damping gains")}
    x0 = np.concatenate([mj_model.qpos0, np.zeros(mj_model.nv)])
    return mjx_robot.build_robot(
        name=pathlib.Path(model_path).stem, summary=f"{model_path} under joint PD ({spec_path})",
        mj_model=mj_model, joint_names=joints, base_body=base_body,
        substeps=substeps, has_clock=False, controller=controller,
        mj_model_for=lambda params: mj_model, mjx_model_for=lambda params: mjx_model, x0=x0,
        params={"Kp": kp, "Kd": kd}, param_specs=specs, default_steps=1000)
