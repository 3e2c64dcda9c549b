"""The closed loop of a user's robot model: model + controller spec -> robot `System`.

Two modes (``docs/robot_models.md`` has worked examples):

**The model's actuators are the controller** (no ``kp``/``kd`` in the spec,
or no spec at all; the default for a model with actuators).  Position,
velocity and ``general`` gain/bias servos and motors act as the model says.
Their ``ctrl`` is not a function of the state: it is carried in the state as
*held* entries (``x = (qpos, qvel, act, held)``) that a step keeps constant,
so the tangent map is the transition Jacobian with ctrl held over the
control period.  The held ctrl comes from the spec's ``setpoint``, else from
the keyframe's ``ctrl``, else 0; for recordings it is recovered per message
from the recorded joint efforts by inverting the actuator's affine force law
(`Recovery`).

**An external joint controller on torque actuators** (``kp``/``kd`` given):
on each joint of ``joints``, through its one torque actuator (a motor: fixed
gain, no bias, no dynamics; ``ctrl = τ / gear``)::

    τ = −kp (q − posture) − kd q̇ + τ_g + τ_ff        [N·m or N]

``τ_g`` (``gravity_compensation: true``) is the gravity generalised force at
the posture: ``qfrc_bias`` at q̇ = 0 in the x0 configuration with the PD
joints at ``posture``, evaluated once (constant, so the controller's
derivative is that of the PD terms; exact at the posture).  ``τ_ff``
(``feedforward``) is a constant torque per joint.  The tangent map is
``A + B·K`` with ``K`` the controller's derivative.  Actuators on other joints
are held as in the first mode.  A model without any actuator (a URDF) gets an
ideal torque motor (gear 1, unlimited) on each PD joint.

Controller spec (YAML mapping; every key optional except as noted)::

    joints: [q1, q2]           # PD joints (model names); needed with kp/kd
    posture: [0.0, 0.0]        # q_ref [rad or m], one per joint
    kp: [20.0, 20.0]           # N·m/rad (N/m for slides)
    kd: [5.0, 5.0]             # N·m·s/rad
    gravity_compensation: false
    feedforward: [0.0, 0.0]    # N·m
    setpoint: {actuator_or_joint: value}   # held ctrl (actuator units)
    keyframe: home             # start state (default: 'home' if the model has it, else qpos0)
    base_body: torso           # only to pick one free joint among several
    substeps: 1                # MuJoCo timesteps per control period
    timestep: 0.002            # overrides the model's timestep [s]
    hold: {finger_joint1: 0.02}  # joints not in the messages: state fixed (value or keyframe), velocity 0
    ignore: [name]             # names in the messages that are dropped
    joint_prefix: panda_       # message name = prefix + model name
    joint_map: {msg_name: model_name}

Joints: hinge and slide joints are read from ``sensor_msgs/JointState``; a
free joint anywhere in the model is the floating base (from
``nav_msgs/Odometry``, then required); ball joints must be held.  Every
mismatch between the spec and the model is a one-line `SpecError`.
"""
from __future__ import annotations

import dataclasses
import math
import pathlib

import jax.numpy as jnp
import mujoco
import numpy as np
import yaml

from lyap_monitor.errors import UserError
from lyap_monitor.systems import mjx_robot, robot_model
from lyap_monitor.systems.base import ParamSpec, System, Task

SPEC_KEYS = ("joints", "posture", "kp", "kd", "gravity_compensation", "feedforward", "setpoint", "keyframe",
             "base_body", "substeps", "timestep", "hold", "ignore", "joint_prefix", "joint_map")
FREE, BALL, SLIDE, HINGE = (int(t) for t in (mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_BALL,
                                              mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE))
_OBJ = mujoco.mjtObj


class SpecError(UserError):
    """The model and the controller spec do not fit together, or the spec is malformed; one line."""


# ---------------------------------------------------------------------------
# The spec
# ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """A parsed, shape-checked controller spec (module docstring); vectors are float64 (n_pd,)."""

    label: str
    joints: tuple[str, ...] = ()
    posture: np.ndarray | None = None
    kp: np.ndarray | None = None
    kd: np.ndarray | None = None
    gravity_compensation: bool = False
    feedforward: np.ndarray | None = None
    setpoint: dict = dataclasses.field(default_factory=dict)
    keyframe: str | None = None
    base_body: str | None = None
    substeps: int = 1
    timestep: float | None = None
    hold: dict = dataclasses.field(default_factory=dict)
    ignore: tuple[str, ...] = ()
    joint_prefix: str = ""
    joint_map: dict = dataclasses.field(default_factory=dict)

    @property
    def pd(self) -> bool:
        return self.kp is not None


def _vector(data: dict, key: str, n: int, label: str, default=None) -> np.ndarray | None:
    if key not in data:
        return default
    try:
        value = np.asarray(data[key], dtype=np.float64)
    except (TypeError, ValueError):
        value = None
    if value is None or value.shape != (n,) or not np.isfinite(value).all():
        raise SpecError(f"controller spec {label}: {key!r} must be {n} finite numbers, one per joint")
    return value


def _names(data: dict, key: str, label: str) -> tuple[str, ...]:
    value = data.get(key, [])
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise SpecError(f"controller spec {label}: {key!r} must be a list of names")
    return tuple(value)


def _mapping(data: dict, key: str, label: str, values: str) -> dict:
    value = data.get(key, {})
    if isinstance(value, list) and key == "hold":
        value = dict.fromkeys(value)
    if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
        raise SpecError(f"controller spec {label}: {key!r} must be a mapping of name: {values}")
    return value


def parse_spec(data, label: str) -> ControllerSpec:
    """Check a spec mapping (module docstring) and return it as a `ControllerSpec`."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise SpecError(f"controller spec {label} must be a YAML mapping (keys: {', '.join(SPEC_KEYS)})")
    unknown = sorted(set(data) - set(SPEC_KEYS))
    if unknown:
        raise SpecError(f"controller spec {label}: unknown key {unknown[0]!r} (known: {', '.join(SPEC_KEYS)})")
    joints = _names(data, "joints", label)
    gains = [k for k in ("kp", "kd", "posture") if k in data]
    if gains and len(gains) < 3:
        raise SpecError(f"controller spec {label}: joint PD needs 'posture', 'kp' and 'kd' together")
    if gains and not joints:
        raise SpecError(f"controller spec {label}: 'kp'/'kd' need a non-empty 'joints' list")
    if joints and not gains:
        raise SpecError(f"controller spec {label}: 'joints' lists PD joints and needs 'posture', 'kp', 'kd'")
    n = len(joints)
    if len(set(joints)) != n:
        raise SpecError(f"controller spec {label}: 'joints' names a joint twice")
    setpoint = _mapping(data, "setpoint", label, "number")
    for key, value in setpoint.items():
        if not isinstance(value, (int, float)) or not np.isfinite(value):
            raise SpecError(f"controller spec {label}: setpoint of {key!r} must be a finite number")
    hold = _mapping(data, "hold", label, "number (or a list of names)")
    for key, value in hold.items():
        if value is not None and (not isinstance(value, (int, float)) or not np.isfinite(value)):
            raise SpecError(f"controller spec {label}: hold value of {key!r} must be a finite number")
    joint_map = _mapping(data, "joint_map", label, "model joint name")
    substeps = data.get("substeps", 1)
    if not isinstance(substeps, int) or isinstance(substeps, bool) or substeps < 1:
        raise SpecError(f"controller spec {label}: 'substeps' must be a positive integer; got {substeps!r}")
    timestep = data.get("timestep")
    if timestep is not None and (not isinstance(timestep, (int, float)) or not timestep > 0):
        raise SpecError(f"controller spec {label}: 'timestep' must be a positive number [s]")
    for key in ("keyframe", "base_body", "joint_prefix"):
        if key in data and not isinstance(data[key], str):
            raise SpecError(f"controller spec {label}: {key!r} must be a string")
    if not isinstance(data.get("gravity_compensation", False), bool):
        raise SpecError(f"controller spec {label}: 'gravity_compensation' must be true or false")
    return ControllerSpec(
        label=label, joints=joints, posture=_vector(data, "posture", n, label), kp=_vector(data, "kp", n, label),
        kd=_vector(data, "kd", n, label), gravity_compensation=data.get("gravity_compensation", False),
        feedforward=_vector(data, "feedforward", n, label, np.zeros(n)), setpoint=dict(setpoint),
        keyframe=data.get("keyframe"), base_body=data.get("base_body"), substeps=substeps,
        timestep=None if timestep is None else float(timestep), hold=dict(hold),
        ignore=_names(data, "ignore", label), joint_prefix=data.get("joint_prefix", ""),
        joint_map={str(k): str(v) for k, v in joint_map.items()})


def read_spec(path: str | pathlib.Path) -> ControllerSpec:
    """Read and check a controller spec file (YAML); `SpecError` in one line if it cannot be used."""
    try:
        data = yaml.safe_load(pathlib.Path(path).read_text())
    except OSError as exc:
        raise SpecError(f"cannot read controller spec {path}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or type(exc).__name__
        raise SpecError(f"controller spec {path} is not valid YAML{where}: {problem}") from None
    return parse_spec(data, str(path))


# ---------------------------------------------------------------------------
# Messages -> state
# ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Recovery:
    """Held ctrl of servo actuators from recorded joint efforts (numpy, per message).

    For an actuator with a joint transmission (gear ``g``) and no dynamics,
    MuJoCo's force is ``f = gain·ctrl + bias`` with ``gain = g0 + g1 L + g2 V``
    and ``bias = b0 + b1 L + b2 V``, ``L = g q``, ``V = g q̇``, and the joint
    effort is ``g f``.  So ``ctrl = (effort / g − bias) / gain``.

    Attributes (all ``(k,)`` or ``(k, 3)``, one row per recovered actuator):
      held_slot: state index of the held ctrl entry.
      joint: index of the actuator's joint in `Wire` order (the JointState's effort).
      qpos, qvel: state indices of that joint's position and velocity.
      gear, gain, bias: the force law's coefficients.
    """

    held_slot: np.ndarray
    joint: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    gear: np.ndarray
    gain: np.ndarray
    bias: np.ndarray

    def ctrl(self, x: np.ndarray, efforts: np.ndarray) -> np.ndarray:
        """Recovered ctrl ``(k,)`` given the state ``x`` (joints written) and efforts in `Wire` order."""
        length = self.gear * x[self.qpos]
        velocity = self.gear * x[self.qvel]
        gain = self.gain[:, 0] + self.gain[:, 1] * length + self.gain[:, 2] * velocity
        bias = self.bias[:, 0] + self.bias[:, 1] * length + self.bias[:, 2] * velocity
        return (efforts[self.joint] / self.gear - bias) / gain


@dataclasses.dataclass(frozen=True)
class Wire:
    """How ``sensor_msgs/JointState`` messages map onto the state of a user's model.

    Attributes:
      names: message names, parallel to ``RobotInfo.joint_names`` (model names).
      ignore: message names that are dropped.
      template: ``(state_dim,)`` values of the entries no message writes (held
        joints, held ctrl defaults); the odometry writes the base.
      held_start: index of the held ctrl block in ``x``.
      recovery: the held ctrl recovered from efforts, or ``None``.
      unrecovered: actuators whose held ctrl stays at its default in recordings.
    """

    names: tuple[str, ...]
    ignore: frozenset
    template: np.ndarray
    held_start: int
    recovery: Recovery | None
    unrecovered: tuple[str, ...]


# ---------------------------------------------------------------------------
# Build
# ---------------------------------------------------------------------------

def _name(model, obj, i: int) -> str:
    return mujoco.mj_id2name(model, obj, i) or f"#{i}"


def _actuator_kind(model, a: int) -> str | None:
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


def _joint_actuators(model, jid: int) -> list[int]:
    return [a for a in range(model.nu) if int(model.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT)
            and model.actuator_trnid[a, 0] == jid]


def _keyframe(model, spec: ControllerSpec | None, keyframe: str | None, label: str) -> int | None:
    name = keyframe or (spec.keyframe if spec else None)
    keys = [_name(model, _OBJ.mjOBJ_KEY, k) for k in range(model.nkey)]
    if name is None:
        return keys.index("home") if "home" in keys else None
    if name not in keys:
        raise SpecError(f"model {label} has no keyframe {name!r} (keyframes: {keys or 'none'})")
    return keys.index(name)


def build(loaded: robot_model.Loaded, spec: ControllerSpec | None = None, *,
          keyframe: str | None = None) -> System:
    """The robot `System` of a loaded model under a controller spec (module docstring).

    Args:
      loaded: from `robot_model.load` (its MjSpec is edited: timestep, added motors).
      spec: the controller spec, or ``None`` (the model's actuators are the controller).
      keyframe: start-state keyframe, overriding the spec's (default ``home`` if present, else qpos0).

    Raises:
      SpecError, robot_model.ModelError: one line for every mismatch.
    """
    label = loaded.source
    spec = spec or ControllerSpec(label="(none)")
    notes = list(loaded.notes)
    mjspec = loaded.spec
    if spec.timestep is not None:
        mjspec.option.timestep = spec.timestep
    joint_names_spec = {j.name for j in mjspec.joints}
    for name in spec.joints:
        if name not in joint_names_spec:
            raise SpecError(f"model {label} has no joint {name!r} (controller spec {spec.label}; "
                            f"joints: {sorted(joint_names_spec)})")
    if spec.pd and len(mjspec.actuators) == 0:
        for name in spec.joints:
            motor = mjspec.add_actuator()
            motor.name, motor.target, motor.trntype = f"{name}_motor", name, int(mujoco.mjtTrn.mjTRN_JOINT)
        notes.append(f"model has no actuators: ideal torque motors (gear 1, unlimited) added on the "
                     f"{len(spec.joints)} PD joints")
    model = robot_model.compile_spec(loaded)
    if not spec.pd and model.nu == 0:
        raise SpecError(f"model {label} has no actuators and no controller: give a controller spec with "
                        f"joint PD gains (joints, posture, kp, kd)")

    # joints: floating base, held, on the wire
    types = [int(t) for t in model.jnt_type]
    jname = [_name(model, _OBJ.mjOBJ_JOINT, j) for j in range(model.njnt)]
    free = [j for j in range(model.njnt) if types[j] == FREE]
    if spec.base_body is not None:
        bid = mujoco.mj_name2id(model, _OBJ.mjOBJ_BODY, spec.base_body)
        base = [j for j in free if model.jnt_bodyid[j] == bid]
        if not base:
            raise SpecError(f"model {label}: base_body {spec.base_body!r} is not a body with a free joint "
                            f"(free joints: {[jname[j] for j in free] or 'none'})")
        free_other = [j for j in free if j not in base]
    else:
        base, free_other = free[:1], free[1:]
    if free_other:
        raise SpecError(f"model {label} has {len(free)} free joints ({[jname[j] for j in free]}); only the "
                        "floating base can be estimated (set base_body, remove the other free bodies)")
    base_body = _name(model, _OBJ.mjOBJ_BODY, int(model.jnt_bodyid[base[0]])) if base else None
    for name in spec.hold:
        if name not in jname or types[jname.index(name)] == FREE:
            raise SpecError(f"controller spec {spec.label}: 'hold' names {name!r}, not a hinge, slide or "
                            f"ball joint of model {label}")
    wire_joints = [j for j in range(model.njnt) if types[j] in (HINGE, SLIDE)
                   and jname[j] not in spec.hold]
    for j in range(model.njnt):
        if types[j] == BALL and jname[j] not in spec.hold:
            raise SpecError(f"model {label}: ball joint {jname[j]!r} cannot be read from a JointState; "
                            f"add it to the spec's 'hold'")
    for name in spec.joints:
        if name in spec.hold:
            raise SpecError(f"controller spec {spec.label}: PD joint {name!r} is also held")

    # actuators: PD torque inputs and held ctrl
    pd_act, gear = [], []
    for name in spec.joints:
        jid = jname.index(name)
        if types[jid] not in (HINGE, SLIDE):
            raise SpecError(f"model {label}: PD joint {name!r} is not a hinge or slide joint")
        acts = _joint_actuators(model, jid)
        if len(acts) != 1:
            raise SpecError(f"model {label}: PD joint {name!r} needs exactly one actuator with a joint "
                            f"transmission; has {len(acts)}")
        kind = _actuator_kind(model, acts[0])
        if kind is not None:
            raise SpecError(f"model {label}: actuator {_name(model, _OBJ.mjOBJ_ACTUATOR, acts[0])!r} on PD joint "
                            f"{name!r} is {kind}; drop kp/kd from the spec to use the model's actuators as the "
                            f"controller, or make it a <motor>")
        pd_act.append(acts[0])
        gear.append(float(model.actuator_gear[acts[0], 0] * model.actuator_gainprm[acts[0], 0]))
    held_act = [a for a in range(model.nu) if a not in pd_act]
    act_names = [_name(model, _OBJ.mjOBJ_ACTUATOR, a) for a in range(model.nu)]
    key = _keyframe(model, spec, keyframe, label)
    held_default = np.asarray(model.key_ctrl[key][held_act] if key is not None else np.zeros(len(held_act)))
    setpoint_act = set()
    for name, value in spec.setpoint.items():
        if name in act_names:
            a = act_names.index(name)
        elif name in jname and len(_joint_actuators(model, jname.index(name))) == 1:
            a = _joint_actuators(model, jname.index(name))[0]
        else:
            raise SpecError(f"controller spec {spec.label}: setpoint {name!r} is neither an actuator nor a joint "
                            f"with one actuator of model {label} (actuators: {act_names})")
        if a in pd_act:
            raise SpecError(f"controller spec {spec.label}: setpoint {name!r} is on a PD joint")
        held_default[held_act.index(a)] = float(value)
        setpoint_act.add(a)

    # start state and template
    nq, nv, na = int(model.nq), int(model.nv), int(model.na)
    qpos0 = np.array(model.key_qpos[key] if key is not None else model.qpos0)
    act0 = np.array(model.key_act[key]) if key is not None and na else np.zeros(na)
    for name, value in spec.hold.items():
        if value is not None:
            qpos0[model.jnt_qposadr[jname.index(name)]] = value
    layout = mjx_robot.TangentLayout.from_model(model, False, len(held_act))
    x0 = np.concatenate([qpos0, np.zeros(nv), act0, held_default])
    held_start = nq + nv + na

    # recovery of held ctrl from efforts
    wire_index = {j: i for i, j in enumerate(wire_joints)}
    rows, unrecovered = [], []
    for slot, a in enumerate(held_act):
        jid = int(model.actuator_trnid[a, 0])
        ok = (a not in setpoint_act and int(model.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT)
              and jid in wire_index and len(_joint_actuators(model, jid)) == 1
              and int(model.actuator_dyntype[a]) == int(mujoco.mjtDyn.mjDYN_NONE)
              and int(model.actuator_gaintype[a]) in (int(mujoco.mjtGain.mjGAIN_FIXED), int(mujoco.mjtGain.mjGAIN_AFFINE))
              and int(model.actuator_biastype[a]) in (int(mujoco.mjtBias.mjBIAS_NONE), int(mujoco.mjtBias.mjBIAS_AFFINE)))
        if not ok:
            if a not in setpoint_act:
                unrecovered.append(act_names[a])
            continue
        fixed = int(model.actuator_gaintype[a]) == int(mujoco.mjtGain.mjGAIN_FIXED)
        gain = model.actuator_gainprm[a, :3] * (np.array([1.0, 0, 0]) if fixed else 1.0)
        bias = (model.actuator_biasprm[a, :3] if int(model.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_AFFINE)
                else np.zeros(3))
        rows.append((slot, wire_index[jid], int(model.jnt_qposadr[jid]), nq + int(model.jnt_dofadr[jid]),
                     float(model.actuator_gear[a, 0]), gain, bias))
    recovery = None
    if rows:
        slot, joint, qi, vi, g, gain, bias = zip(*rows)
        recovery = Recovery(held_start + np.asarray(slot), np.asarray(joint), np.asarray(qi), np.asarray(vi),
                            np.asarray(g), np.stack(gain), np.stack(bias))
    reverse = {v: k for k, v in spec.joint_map.items()}
    wire = Wire(names=tuple(reverse.get(jname[j], spec.joint_prefix + jname[j]) for j in wire_joints),
                ignore=frozenset(spec.ignore), template=x0.copy(), held_start=held_start, recovery=recovery,
                unrecovered=tuple(unrecovered))
    for msg_name, model_name in spec.joint_map.items():
        if model_name not in [jname[j] for j in wire_joints]:
            raise SpecError(f"controller spec {spec.label}: joint_map target {model_name!r} is not a "
                            f"JointState joint of model {label}")

    # controller
    pd_qpos = np.array([model.jnt_qposadr[jname.index(n)] for n in spec.joints], dtype=int)
    pd_dof = np.array([model.jnt_dofadr[jname.index(n)] for n in spec.joints], dtype=int)
    tau_const = np.zeros(len(spec.joints))
    if spec.pd:
        tau_const = spec.feedforward.copy()
        if spec.gravity_compensation:
            data = mujoco.MjData(model)
            data.qpos[:] = qpos0
            data.qpos[pd_qpos] = spec.posture
            mujoco.mj_forward(model, data)
            tau_const += data.qfrc_bias[pd_dof]
    nu = int(model.nu)
    pd_act_j, held_act_j = jnp.asarray(pd_act, dtype=int), jnp.asarray(held_act, dtype=int)
    gear_j, posture_j = jnp.asarray(gear), jnp.asarray(spec.posture if spec.pd else np.zeros(0))
    tau_j, n_held = jnp.asarray(tau_const), len(held_act)

    def controller(x, params):
        ctrl = jnp.zeros(nu, dtype=x.dtype)
        if n_held:
            ctrl = ctrl.at[held_act_j].set(x[held_start:held_start + n_held])
        if pd_act:
            tau = -params["Kp"] * (x[pd_qpos] - posture_j) - params["Kd"] * x[nq + pd_dof] + tau_j
            ctrl = ctrl.at[pd_act_j].set(tau / gear_j)
        return ctrl

    if spec.pd:
        params = {"Kp": spec.kp, "Kd": spec.kd}
        # [0, inf): the box map is then theta = e^u, a log-parametrisation at any scale of gains
        specs = {"Kp": ParamSpec((len(spec.joints),), 0.0, math.inf, "N·m/rad", "joint stiffness gains"),
                 "Kd": ParamSpec((len(spec.joints),), 0.0, math.inf, "N·m·s/rad", "joint damping gains")}
        mode = f"joint PD on {len(spec.joints)} torque actuators"
    else:
        params, specs = {}, {}
        mode = f"its own {nu} actuators, ctrl held"
    if n_held and spec.pd:
        mode += f", {n_held} actuators held"
    hardware = mjx_robot.FixedHardware(model, loaded.name)
    return mjx_robot.build_robot(
        name=loaded.name, summary=f"{label} ({loaded.fmt}) under {mode}", mj_model=model,
        joint_names=tuple(jname[j] for j in wire_joints), base_body=base_body, substeps=spec.substeps,
        has_clock=False, controller=controller, mj_model_for=hardware.mj_model_for,
        mjx_model_for=hardware.mjx_model_for, x0=x0, params=params, param_specs=specs, default_steps=1000,
        task=_posture_task(pd_qpos, pd_dof, spec.posture, nv, layout.tangent_dim) if spec.pd else None,
        n_held=layout.n_held, wire=wire, notes=tuple(notes))


def _posture_task(qpos_index, dof_index, posture, nv: int, tangent_dim: int) -> Task:
    """Optimisation task of a PD spec: regulation of the PD joints to the posture (``lyap optimize --model``).

    Cost: time-averaged ``Σ_j (q_j − posture_j)²`` [rad²]; default ``w = 1e-3`` s;
    random starts ±0.05 rad, ±0.1 rad/s on the PD joints; forward-mode
    gradient (few gains, any solver setting); no resolution check (contacts).
    """
    qpos_j, posture_j = jnp.asarray(qpos_index), jnp.asarray(posture)

    def cost(x0, states, params, dt):
        return jnp.mean(jnp.sum((states[:, qpos_j] - posture_j) ** 2, axis=1)), {}

    spread = np.zeros(tangent_dim)
    spread[dof_index] = 0.05
    spread[nv + np.asarray(dof_index)] = 0.1
    return Task(cost=cost, description="time-averaged squared distance of the PD joints to the posture [rad^2]",
                robustness_weight=1e-3, start_spread=spread, gradient="forward", iterations=20,
                learning_rate=0.1, batch="auto", check_resolution=False)


def load(model: str | pathlib.Path, controller: str | pathlib.Path | None = None, *,
         keyframe: str | None = None, text: str | None = None) -> System:
    """`build` from a model file (or ``text``) and an optional controller spec file."""
    spec = read_spec(controller) if controller is not None else None
    return build(robot_model.load(model, text=text), spec, keyframe=keyframe)
