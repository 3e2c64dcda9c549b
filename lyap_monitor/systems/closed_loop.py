"""The closed loop of a user's robot model: model + controller spec -> robot `System`.

The spec names one controller law (``docs/controllers.md``; each law is a
module of `lyap_monitor.systems.controllers` behind ``ctrl, c_next =
law.step(x_plant, c, params)``): the model's own actuators with held ctrl
(`servo_hold`, no law keys), a joint PD on torque actuators (`joint_pd`:
``kp``/``kd``) or a PID as ros2_control computes it (`pid`: ``gains``).  This
module checks the spec against the model, resolves joints and actuators,
builds the start state ``x = (qpos, qvel, act, c, held)`` and how messages
map onto it (`Wire`, `Recovery`), and hands the law to
`mjx_robot.build_robot`.  Controller spec (YAML mapping; every key optional
except as noted; ``docs/robot_models.md`` has worked examples)::

    joints: [q1, q2]           # the law's joints (model names); needed with kp/kd or gains
    posture: [0.0, 0.0]        # q_ref [rad or m], one per joint
    kp: [20.0, 20.0]           # PD: N·m/rad (N/m for slides)
    kd: [5.0, 5.0]             # PD: N·m·s/rad
    gains: {q1: {p: 20.0, i: 1.0, d: 5.0, i_clamp_max: 2.0, i_clamp_min: -2.0}, q2: ...}   # PID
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

Every mismatch between the spec and the model is a one-line `SpecError`.
"""
from __future__ import annotations

import dataclasses
import pathlib

import jax.numpy as jnp
import mujoco
import numpy as np
import yaml

from lyap_monitor.systems import mjx_robot, robot_model
from lyap_monitor.systems.base import System, Task
from lyap_monitor.systems.controllers import jax_callable, joint_pd, onnx_policy, pid, servo_hold
from lyap_monitor.systems.controllers import joints as joints_mod
from lyap_monitor.systems.controllers.joints import joint_actuators, name_of as _name
from lyap_monitor.systems.controllers.law import Law, Plant, SpecError

COMMON_KEYS = ("setpoint", "keyframe", "base_body", "substeps", "timestep", "hold", "ignore", "joint_prefix",
               "joint_map")
PD_KEYS = ("joints", "posture", "kp", "kd", "gravity_compensation", "feedforward")
LAW_KEYS = {"servo_hold": PD_KEYS, "joint_pd": PD_KEYS,
            "pid": ("joints", "posture", "gains", "gravity_compensation", "feedforward"),
            "jax_callable": ("joints", "posture", "callable", "options"), "onnx_policy": ("joints", "posture", "policy")}
SPEC_KEYS = tuple(dict.fromkeys(PD_KEYS + ("gains", "callable", "options", "policy") + COMMON_KEYS))
FREE, BALL, SLIDE, HINGE = (int(t) for t in (mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_BALL,
                                              mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE))
_OBJ = mujoco.mjtObj
__all__ = ["SpecError", "ControllerSpec", "parse_spec", "read_spec", "build", "load", "Recovery", "Wire"]


# ---------------------------------------------------------------------------
# The spec
# ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """A parsed, shape-checked controller spec (module docstring); vectors are float64 (n_joints,).

    ``law`` is the controller law's module name (``"servo_hold"``, ``"joint_pd"``, ``"pid"``,
    ``"jax_callable"``, ``"onnx_policy"``); ``gains`` the PID's per-joint gains (`pid.parse_gains`);
    ``callable`` and ``options`` a user law's factory and its arguments (`jax_callable`); ``policy``
    an ONNX policy's declaration (`onnx_policy`).
    """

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
    law: str = "servo_hold"
    gains: dict | None = None
    callable: str | None = None
    options: dict = dataclasses.field(default_factory=dict)
    policy: dict | None = None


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


def _law_and_joints(data: dict, label: str) -> tuple[str, tuple[str, ...]]:
    """The law a spec mapping names and its joints, checked: no key the law does not take, the keys it needs."""
    law = _law_of(data)
    unknown = sorted(set(data) - set(LAW_KEYS[law]) - set(COMMON_KEYS))
    if unknown:
        known = ", ".join(LAW_KEYS[law] + COMMON_KEYS)
        raise SpecError(f"controller spec {label}: unknown key {unknown[0]!r} for {LAW_TITLES[law]} (known: {known})")
    joints = _names(data, "joints", label)
    if law in ("pid", "onnx_policy") and not (joints and "posture" in data):
        raise SpecError(f"controller spec {label}: {LAW_TITLES[law]} needs a non-empty 'joints' list and 'posture'")
    if law == "jax_callable" and not (isinstance(data["callable"], str) and isinstance(data.get("options", {}), dict)):
        raise SpecError(f"controller spec {label}: 'callable' must be a string 'module:function' or "
                        f"'file.py:function', 'options' a mapping")
    if law in ("joint_pd", "servo_hold"):
        gains = [k for k in ("kp", "kd", "posture") if k in data]
        if gains and len(gains) < 3:
            raise SpecError(f"controller spec {label}: joint PD needs 'posture', 'kp' and 'kd' together")
        if gains and not joints:
            raise SpecError(f"controller spec {label}: 'kp'/'kd' need a non-empty 'joints' list")
        if joints and not gains:
            raise SpecError(f"controller spec {label}: 'joints' lists the controlled joints and needs 'posture' "
                            f"with 'kp', 'kd' (PD) or 'gains' (PID)")
    if len(set(joints)) != len(joints):
        raise SpecError(f"controller spec {label}: 'joints' names a joint twice")
    return law, joints


def parse_spec(data, label: str) -> ControllerSpec:
    """Check a spec mapping (module docstring) and return it as a `ControllerSpec`."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise SpecError(f"controller spec {label} must be a YAML mapping (keys: {', '.join(SPEC_KEYS)})")
    unknown = sorted(set(data) - set(SPEC_KEYS))
    if unknown:
        raise SpecError(f"controller spec {label}: unknown key {unknown[0]!r} (known: {', '.join(SPEC_KEYS)})")
    law, joints = _law_and_joints(data, label)
    n = len(joints)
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
        joint_map={str(k): str(v) for k, v in joint_map.items()}, law=law,
        gains=pid.parse_gains(data["gains"], joints, label) if law == "pid" else None,
        callable=data.get("callable"), options=dict(data.get("options") or {}), policy=data.get("policy"))


LAW_TITLES = {"servo_hold": "the model's own actuators", "joint_pd": "a joint PD (kp, kd)", "pid": "a PID (gains)",
              "jax_callable": "a user's JAX controller (callable)", "onnx_policy": "an ONNX policy (policy)"}


def _law_of(data: dict) -> str:
    """The law a spec mapping names: ``kp``/``kd``/``posture`` a PD, ``gains`` a PID, nothing the servos."""
    if "kp" in data or "kd" in data:
        return "joint_pd"
    if "gains" in data:
        return "pid"
    if "callable" in data:
        return "jax_callable"
    if "policy" in data:
        return "onnx_policy"
    return "joint_pd" if "posture" in data else "servo_hold"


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

TORQUE_LAWS = {"joint_pd": ("PD", joint_pd.HINT), "pid": ("PID", pid.HINT)}  # law -> (role, hint)


def _role(spec: ControllerSpec) -> tuple[str, str]:
    """How messages name the spec's joints, and the hint for a wrong actuator."""
    return TORQUE_LAWS.get(spec.law, ("controlled", "a policy's torque actions need a <motor>; or declare "
                                                    "'action: position' for servos"))


def _driven(model, spec: ControllerSpec, label: str):
    """The law's joints resolved to their actuators (torque inputs for PD and PID), or ``None``."""
    if not spec.joints:
        return None
    torque = spec.law in TORQUE_LAWS or (spec.law == "onnx_policy" and isinstance(spec.policy, dict)
                                         and spec.policy.get("action", "torque") == "torque")
    return joints_mod.resolve(model, spec.joints, label, *_role(spec), torque=torque)


def _keyframe(model, spec: ControllerSpec | None, keyframe: str | None, label: str) -> int | None:
    name = keyframe or (spec.keyframe if spec else None)
    keys = [_name(model, _OBJ.mjOBJ_KEY, k) for k in range(model.nkey)]
    if name is None:
        return keys.index("home") if "home" in keys else None
    if name not in keys:
        raise SpecError(f"model {label} has no keyframe {name!r} (keyframes: {keys or 'none'})")
    return keys.index(name)


def _compile(loaded: robot_model.Loaded, spec: ControllerSpec, notes: list) -> mujoco.MjModel:
    """The compiled model with the spec's timestep, and torque motors added to a model without actuators."""
    label, mjspec = loaded.source, loaded.spec
    if spec.timestep is not None:
        mjspec.option.timestep = spec.timestep
    joint_names_spec = {j.name for j in mjspec.joints}
    for name in spec.joints:
        if name not in joint_names_spec:
            raise SpecError(f"model {label} has no joint {name!r} (controller spec {spec.label}; "
                            f"joints: {sorted(joint_names_spec)})")
    if spec.joints and len(mjspec.actuators) == 0:
        for name in spec.joints:
            motor = mjspec.add_actuator()
            motor.name, motor.target, motor.trntype = f"{name}_motor", name, int(mujoco.mjtTrn.mjTRN_JOINT)
        notes.append(f"model has no actuators: ideal torque motors (gear 1, unlimited) added on the "
                     f"{len(spec.joints)} {_role(spec)[0]} joints")
    model = robot_model.compile_spec(loaded)
    if spec.law == "servo_hold" and model.nu == 0:
        raise SpecError(f"model {label} has no actuators and no controller: give a controller spec with "
                        f"joint PD gains (joints, posture, kp, kd)")
    return model


def _joints(model, spec: ControllerSpec, label: str) -> tuple[list[str], list[int], str | None]:
    """``(joint names, the JointState joints, the floating base body or None)``; checks free, ball and held joints."""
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
    wire_joints = [j for j in range(model.njnt) if types[j] in (HINGE, SLIDE) and jname[j] not in spec.hold]
    for j in range(model.njnt):
        if types[j] == BALL and jname[j] not in spec.hold:
            raise SpecError(f"model {label}: ball joint {jname[j]!r} cannot be read from a JointState; "
                            f"add it to the spec's 'hold'")
    for name in spec.joints:
        if name in spec.hold:
            raise SpecError(f"controller spec {spec.label}: PD joint {name!r} is also held")
    return jname, wire_joints, base_body


def _recovery(model, wire_joints: list[int], held_act: list[int], setpoint_act: set,
              held_start: int) -> tuple[Recovery | None, list[str]]:
    """The held ctrl recoverable from recorded efforts (`Recovery`), and the actuators that are not."""
    nq = int(model.nq)
    act_names = [_name(model, _OBJ.mjOBJ_ACTUATOR, a) for a in range(model.nu)]
    wire_index = {j: i for i, j in enumerate(wire_joints)}
    rows, unrecovered = [], []
    for slot, a in enumerate(held_act):
        jid = int(model.actuator_trnid[a, 0])
        ok = (a not in setpoint_act and int(model.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT)
              and jid in wire_index and len(joint_actuators(model, jid)) == 1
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
    if not rows:
        return None, unrecovered
    slot, joint, qi, vi, g, gain, bias = zip(*rows)
    return Recovery(held_start + np.asarray(slot), np.asarray(joint), np.asarray(qi), np.asarray(vi),
                    np.asarray(g), np.stack(gain), np.stack(bias)), unrecovered


def _make_law(plant: Plant, spec: ControllerSpec) -> Law:
    """The spec's law (its own module builds it)."""
    if spec.law in TORQUE_LAWS:
        tau = joints_mod.constant_torque(plant.model, plant.joints, plant.qpos0, spec.posture, spec.feedforward,
                                         spec.gravity_compensation)
        if spec.law == "pid":
            return pid.make(plant, spec.posture, spec.gains, tau)
        return joint_pd.make(plant, spec.posture, spec.kp, spec.kd, tau)
    if spec.law == "jax_callable":
        return jax_callable.make(plant, spec.callable, spec.options)
    if spec.law == "onnx_policy":
        return onnx_policy.make(plant, spec.posture, spec.policy)
    return servo_hold.make(plant)


def _fold(law: Law, plant_end: int):
    """``(controller(x, θ) -> ctrl, next_state(x, θ) -> c_next or None)`` of the law on the full state
    ``x = (qpos, qvel, act, c, held)``, with ``c`` at ``x[plant_end:plant_end + nc]``."""
    nc = law.nc
    if nc == 0:
        return (lambda x, params: law.step(x, x[:0], params)[0]), None

    def split(x):
        return jnp.concatenate([x[:plant_end], x[plant_end + nc:]]), x[plant_end:plant_end + nc]
    return (lambda x, params: law.step(*split(x), params)[0]), (lambda x, params: law.step(*split(x), params)[1])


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
    label, spec, notes = loaded.source, spec or ControllerSpec(label="(none)"), list(loaded.notes)
    model = _compile(loaded, spec, notes)
    jname, wire_joints, base_body = _joints(model, spec, label)
    driven = _driven(model, spec, label)
    key = _keyframe(model, spec, keyframe, label)
    held_act, held_default, setpoint_act = servo_hold.held_controls(
        model, [] if driven is None else list(driven.act), key, spec.setpoint, spec.label, label)
    nq, nv, na = int(model.nq), int(model.nv), int(model.na)
    qpos0 = np.array(model.key_qpos[key] if key is not None else model.qpos0)
    act0 = np.array(model.key_act[key]) if key is not None and na else np.zeros(na)
    for name, value in spec.hold.items():
        if value is not None:
            qpos0[model.jnt_qposadr[jname.index(name)]] = value
    plant = Plant(model=model, label=label, spec_label=spec.label, dt=float(model.opt.timestep) * spec.substeps,
                  qpos0=qpos0, joints=driven, hold=servo_hold.make_hold(int(model.nu), held_act, nq + nv + na),
                  n_held=len(held_act))
    law = _make_law(plant, spec)
    x0 = np.concatenate([qpos0, np.zeros(nv), act0, law.c0, held_default])
    held_start = nq + nv + na + law.nc
    recovery, unrecovered = _recovery(model, wire_joints, held_act, setpoint_act, held_start)
    reverse = {v: k for k, v in spec.joint_map.items()}
    wire = Wire(names=tuple(reverse.get(jname[j], spec.joint_prefix + jname[j]) for j in wire_joints),
                ignore=frozenset(spec.ignore), template=x0.copy(), held_start=held_start, recovery=recovery,
                unrecovered=tuple(unrecovered))
    for msg_name, model_name in spec.joint_map.items():
        if model_name not in [jname[j] for j in wire_joints]:
            raise SpecError(f"controller spec {spec.label}: joint_map target {model_name!r} is not a "
                            f"JointState joint of model {label}")
    controller, next_state = _fold(law, nq + nv + na)
    mode = law.description + (f", {len(held_act)} actuators held" if held_act and driven is not None else "")
    hardware = mjx_robot.FixedHardware(model, loaded.name)
    task = (_posture_task(driven.qpos, driven.dof, spec.posture, nv, 2 * nv + na + law.nc)
            if driven is not None and spec.posture is not None else None)
    return mjx_robot.build_robot(
        name=loaded.name, summary=f"{label} ({loaded.fmt}) under {mode}", mj_model=model,
        joint_names=tuple(jname[j] for j in wire_joints), base_body=base_body, substeps=spec.substeps,
        has_clock=False, controller=controller, mj_model_for=hardware.mj_model_for,
        mjx_model_for=hardware.mjx_model_for, x0=x0, params=dict(law.params), param_specs=dict(law.param_specs),
        default_steps=1000, task=task, n_held=len(held_act), wire=wire, notes=tuple(notes),
        next_state=next_state, n_controller_state=law.nc, controller_state_labels=law.state_labels,
        param_aliases=law.aliases)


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
