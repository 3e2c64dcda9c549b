"""State vector <-> ROS message fields, in plain numpy (no JAX on the hot path).

A robot state is ``x = concat(qpos (nq,), qvel (nv,)[, t])`` (see
`lyap_monitor.systems.base`).  On the wire it is split into

* ``sensor_msgs/JointState``: one entry per hinge joint in
  ``RobotInfo.joint_names`` — position (rad), velocity (rad/s) and effort
  (the joint torque commanded by the controller, N·m);
* ``nav_msgs/Odometry`` (floating-base robots only): the free joint of the
  base body.

Frame conventions (floating base)
---------------------------------
MuJoCo's free joint stores ``qpos[0:3]`` = base position in the world frame
(m), ``qpos[3:7]`` = orientation quaternion ``(w, x, y, z)`` (body to world),
``qvel[0:3]`` = linear velocity **in the world frame** (m/s) and
``qvel[3:6]`` = angular velocity **in the body frame** (rad/s).

ROS ``nav_msgs/Odometry`` gives the pose in ``header.frame_id`` (the world,
``"odom"``) and the twist in ``child_frame_id`` (the base body), so:

* ``pose.position = qpos[0:3]``, ``pose.orientation = (x, y, z, w)``;
* ``twist.linear = Rᵀ qvel[0:3]`` (world → base frame, ``R`` = body-to-world);
* ``twist.angular = qvel[3:6]`` (already in the base frame).

The inverse maps are exact up to rounding (tested as a round trip).

The gait clock ``t`` (quadruped) is not sent as a field: the simulator
stamps every message with the simulation time, and for a system with a clock
entry that time *is* ``t`` (see `MessageLayout.has_clock`).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import mujoco
import numpy as np

WORLD_FRAME = "odom"


@dataclasses.dataclass(frozen=True)
class MessageLayout:
    """Where each published quantity lives in the state vector.

    Attributes:
      joint_names: hinge joints, in the order the simulator publishes them.
      qpos_index, qvel_index: ``(n_joints,)`` int indices of each joint's
        position in ``qpos`` and velocity in ``qvel``.
      nq, nv: sizes of ``qpos`` and ``qvel``.
      base_qpos: start of the free joint's 7 entries in ``qpos`` (or ``None``).
      base_qvel: start of the free joint's 6 entries in ``qvel`` (or ``None``).
      base_frame: ``child_frame_id`` of the odometry (the base body's name).
      has_clock: the state carries a trailing clock entry ``t`` (seconds).
      effort_matrix: ``(n_joints, nu)``; joint effort (N·m) = ``effort_matrix @ ctrl``
        (the gear of every actuator that drives that joint).
      wire_names: the names in the messages, parallel to ``joint_names``.
      ignore: message names that are dropped (not an error).
      template: ``(state_dim,)`` values of the state entries no message writes
        (held joints, held ctrl), or ``None`` for zeros.
      recovery: held ctrl recovered from the message's efforts
        (`lyap_monitor.systems.closed_loop.Recovery`), or ``None``.
      extra_dim: state entries after qpos and qvel (activations, held ctrl, clock).
    """

    joint_names: tuple[str, ...]
    qpos_index: np.ndarray
    qvel_index: np.ndarray
    nq: int
    nv: int
    base_qpos: int | None
    base_qvel: int | None
    base_frame: str
    has_clock: bool
    effort_matrix: np.ndarray
    wire_names: tuple[str, ...] = ()
    ignore: frozenset = frozenset()
    template: np.ndarray | None = None
    recovery: Any = None
    extra_dim: int | None = None

    @property
    def floating_base(self) -> bool:
        return self.base_qpos is not None

    @property
    def state_dim(self) -> int:
        extra = int(self.has_clock) if self.extra_dim is None else self.extra_dim
        return self.nq + self.nv + extra


def layout_from_model(model: mujoco.MjModel, joint_names: Sequence[str], *,
                      base_body: str | None, state_dim: int, has_clock: bool | None = None,
                      wire=None) -> MessageLayout:
    """Build the `MessageLayout` of a MuJoCo model.

    Args:
      model: the robot's ``mujoco.MjModel``.
      joint_names: the hinge joints to publish (``RobotInfo.joint_names``).
      base_body: name of the floating base body (``None`` for a fixed base);
        its free joint provides the odometry.
      state_dim: length of the system's state vector (``nq + nv`` or
        ``nq + nv + 1`` with a clock entry, unless ``has_clock`` is given).
      has_clock: whether the state ends with a clock entry (default: inferred).
      wire: a user model's `lyap_monitor.systems.closed_loop.Wire` (message
        names, ignored names, template, effort recovery), or ``None``.
    """
    qpos_index, qvel_index = [], []
    for name in joint_names:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise ValueError(f"joint {name!r} is not in the model")
        qpos_index.append(int(model.jnt_qposadr[jid]))
        qvel_index.append(int(model.jnt_dofadr[jid]))
    base_qpos = base_qvel = None
    if base_body is not None:
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, base_body)
        free = [j for j in range(model.njnt)
                if model.jnt_bodyid[j] == bid and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        if not free:
            raise ValueError(f"base body {base_body!r} has no free joint")
        base_qpos, base_qvel = int(model.jnt_qposadr[free[0]]), int(model.jnt_dofadr[free[0]])
    extra = state_dim - model.nq - model.nv
    if has_clock is None and extra not in (0, 1):
        raise ValueError(f"state_dim {state_dim} is not nq + nv (+1 clock) = {model.nq} + {model.nv}")
    effort = np.zeros((len(joint_names), model.nu))
    for a in range(model.nu):
        if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT:
            jid = int(model.actuator_trnid[a, 0])
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, jid)
            if name in joint_names:
                effort[list(joint_names).index(name), a] = model.actuator_gear[a, 0]
    return MessageLayout(
        joint_names=tuple(joint_names),
        qpos_index=np.asarray(qpos_index, dtype=np.intp),
        qvel_index=np.asarray(qvel_index, dtype=np.intp),
        nq=int(model.nq), nv=int(model.nv),
        base_qpos=base_qpos, base_qvel=base_qvel,
        base_frame=base_body or "",
        has_clock=extra == 1 if has_clock is None else bool(has_clock),
        effort_matrix=effort,
        wire_names=tuple(joint_names) if wire is None else tuple(wire.names),
        ignore=frozenset() if wire is None else wire.ignore,
        template=None if wire is None else np.array(wire.template),
        recovery=None if wire is None else wire.recovery,
        extra_dim=extra,
    )


def layout_for(system) -> MessageLayout:
    """The `MessageLayout` of a robot `System` (one with ``system.robot``)."""
    robot = system.robot
    return layout_from_model(robot.mj_model, robot.joint_names,
                             base_body=robot.base_body if robot.floating_base else None,
                             state_dim=system.state_dim, has_clock=robot.has_clock, wire=robot.wire)


# --- quaternions (MuJoCo order w, x, y, z) ---------------------------------

def quat_to_matrix(quat_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` (body to world) of a quaternion ``(w, x, y, z)`` (normalised first)."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    return np.array(_rotation_rows(*(q / np.linalg.norm(q)).tolist()))


def _rotation_rows(w: float, x: float, y: float, z: float) -> tuple:
    """Rows of the rotation matrix of the unit quaternion ``(w, x, y, z)``, as Python floats."""
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


# --- state -> message fields -----------------------------------------------

def joint_fields(x: np.ndarray, layout: MessageLayout) -> tuple[np.ndarray, np.ndarray]:
    """``(positions (n_joints,) rad, velocities (n_joints,) rad/s)`` of state ``x``."""
    x = np.asarray(x, dtype=np.float64)
    return x[layout.qpos_index], x[layout.nq + layout.qvel_index]


def joint_efforts(ctrl: np.ndarray, layout: MessageLayout) -> np.ndarray:
    """Joint efforts ``(n_joints,)`` in N·m from the actuator controls ``ctrl (nu,)``."""
    return layout.effort_matrix @ np.asarray(ctrl, dtype=np.float64)


def actuator_efforts(model: mujoco.MjModel, data: mujoco.MjData, x: np.ndarray, ctrl: np.ndarray,
                     layout: MessageLayout) -> np.ndarray:
    """Joint efforts ``(n_joints,)`` [N·m or N] the actuators apply at state ``x`` with ``ctrl (nu,)``.

    ``qfrc_actuator`` at each joint's dof, from MuJoCo C (``data`` is scratch):
    what a simulator should publish as ``JointState.effort`` for servo
    actuators, whose ``ctrl`` is a setpoint (`joint_efforts` is gear·ctrl,
    right for motors only).  Inverted by the closed loop's effort recovery.
    """
    x = np.asarray(x, dtype=np.float64)
    nq, nv, na = layout.nq, layout.nv, int(model.na)
    data.qpos[:], data.qvel[:] = x[:nq], x[nq:nq + nv]
    if na:
        data.act[:] = x[nq + nv:nq + nv + na]
    data.ctrl[:] = ctrl
    mujoco.mj_fwdPosition(model, data)
    mujoco.mj_fwdVelocity(model, data)
    mujoco.mj_fwdActuation(model, data)
    return data.qfrc_actuator[layout.qvel_index].copy()


def odometry_fields(x: np.ndarray, layout: MessageLayout):
    """Base pose and twist of ``x`` in the ROS Odometry convention (module docstring).

    Returns:
      ``(position (3,) m world, orientation (4,) (x, y, z, w),
      linear (3,) m/s base frame, angular (3,) rad/s base frame)``.
    """
    x = np.asarray(x, dtype=np.float64)
    p, v = layout.base_qpos, layout.nq + layout.base_qvel
    quat = x[p + 3:p + 7]
    rot = quat_to_matrix(quat)
    linear = rot.T @ x[v:v + 3]
    return x[p:p + 3].copy(), np.array([quat[1], quat[2], quat[3], quat[0]]), linear, x[v + 3:v + 6].copy()


def clock_of(x: np.ndarray, layout: MessageLayout) -> float | None:
    """The clock entry ``t`` (seconds) of ``x``, or ``None`` if the state has none."""
    return float(x[-1]) if layout.has_clock else None


# --- message fields -> state ------------------------------------------------

MAX_NAME_ORDERS = 1024  # distinct name tuples whose permutation is cached


class JointStateDecoder:
    """Maps JointState arrays into a state vector, by joint name.

    The permutation from a message's name order to the layout's is computed
    once per distinct name tuple and cached (at most `MAX_NAME_ORDERS`), so
    reordered names cost nothing after the first message.  Decoding writes
    into a caller-provided buffer.
    """

    def __init__(self, layout: MessageLayout):
        self._layout = layout
        self._wire = layout.wire_names or layout.joint_names
        self._wanted = set(self._wire)
        self._slots = np.concatenate([layout.qpos_index, layout.nq + layout.qvel_index])
        self._perm: dict[tuple[str, ...], tuple | None] = {}

    def permutation(self, names: Sequence[str]) -> np.ndarray | None:
        """Index array ``p`` with ``positions[p]`` in layout order, or ``None`` if the names
        (less the layout's ignored ones) are not exactly the layout's joints (missing, extra or repeated)."""
        found = self._lookup(names)
        return None if found is None else found[0]

    def _lookup(self, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray] | None:
        """``(p, concat(p, n + p))`` of `permutation` (the second picks from ``concat(positions, velocities)``)."""
        key = tuple(names)
        found = self._perm.get(key, False)
        if found is False:
            if len(self._perm) >= MAX_NAME_ORDERS:  # a publisher inventing names must not grow memory
                self._perm.clear()
            used = [n for n in key if n not in self._layout.ignore]
            found = None
            if len(used) == len(self._wanted) and set(used) == self._wanted:
                perm = np.array([key.index(n) for n in self._wire], dtype=np.intp)
                found = perm, np.concatenate([perm, len(key) + perm])
            self._perm[key] = found
        return found

    def decode(self, names: Sequence[str], positions, velocities, out: np.ndarray, efforts=()) -> str | None:
        """Write the joint entries of the state into ``out`` (state_dim,).

        Args:
          names: joint names of the message.
          positions, velocities: sequences of floats (rad, rad/s), same order.
          out: destination state vector; only the joint entries (and, with a
            ``recovery``, the held ctrl entries) are written.
          efforts: the message's efforts (N·m), used only by a layout's ``recovery``.

        Returns:
          ``None`` on success, else the rejection reason: ``"names"``,
          ``"length"``, ``"no_velocity"``, ``"no_effort"`` or ``"non_finite"``.
          ``out`` is written only on success.
        """
        found = self._lookup(names)
        if found is None:
            return "names"
        perm, both = found
        n = len(names)
        if len(velocities) == 0:
            return "no_velocity"
        if len(positions) != n or len(velocities) != n:
            return "length"
        layout = self._layout
        recovery = layout.recovery
        if recovery is not None and len(efforts) != n:
            return "no_effort"
        values = np.concatenate((positions, velocities), dtype=np.float64)
        if not all_finite(values):
            return "non_finite"
        joint_values = values[both]  # layout order: positions, then velocities
        if recovery is not None:
            x = out.copy()
            x[self._slots] = joint_values
            held = recovery.ctrl(x, np.asarray(efforts, dtype=np.float64)[perm])
            if not np.isfinite(held).all():
                return "non_finite"
            out[recovery.held_slot] = held
        out[self._slots] = joint_values
        return None


def all_finite(values: np.ndarray) -> bool:
    """Whether every entry of the 1-D float array ``values`` is finite.

    On the per-message path: for a few dozen entries this is several times
    cheaper than ``np.isfinite(values).all()`` (a numpy reduction's fixed cost).
    """
    return all(map(math.isfinite, values.tolist()))


def write_base(base, layout: MessageLayout, out: np.ndarray) -> str | None:
    """Inverse of `odometry_fields`: write the free-joint entries into ``out``.

    Args:
      base: 13 floats: position (m), orientation (x, y, z, w), linear and
        angular velocity in the base frame (m/s, rad/s).
      layout, out: the robot's layout and its ``(state_dim,)`` state.

    Returns ``None`` on success, else ``"non_finite"`` or ``"quaternion"``
    (a quaternion far from unit norm).  The quaternion is normalised.  Plain
    float arithmetic: for 13 numbers it costs a fraction of numpy's per-call overhead.
    """
    vals = list(map(float, base))
    if not all(map(math.isfinite, vals)):
        return "non_finite"
    px, py, pz, qx, qy, qz, qw, lx, ly, lz, ax, ay, az = vals
    norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if abs(norm - 1.0) > 1e-3:
        return "quaternion"
    w, x, y, z = qw / norm, qx / norm, qy / norm, qz / norm
    r0, r1, r2 = _rotation_rows(w, x, y, z)
    p, v = layout.base_qpos, layout.nq + layout.base_qvel
    out[p:p + 7] = (px, py, pz, w, x, y, z)
    out[v:v + 6] = (r0[0] * lx + r0[1] * ly + r0[2] * lz, r1[0] * lx + r1[1] * ly + r1[2] * lz,
                    r2[0] * lx + r2[1] * ly + r2[2] * lz, ax, ay, az)
    return None


# --- stamps: builtin_interfaces/Time (sec, nanosec) <-> integer nanoseconds <-> seconds ----------

NS_PER_S = 1_000_000_000


def stamp_to_ns(sec: int, nanosec: int) -> int:
    """``builtin_interfaces/Time`` fields to integer nanoseconds (exact)."""
    return int(sec) * NS_PER_S + int(nanosec)


def ns_to_stamp(ns: int) -> tuple[int, int]:
    """Integer nanoseconds (≥ 0) to ``(sec, nanosec)`` (exact)."""
    return divmod(int(ns), NS_PER_S)


def seconds_to_stamp(t: float) -> tuple[int, int]:
    """Seconds (t ≥ 0) to ``(sec, nanosec)``, rounded to the nearest nanosecond."""
    return ns_to_stamp(round(t * NS_PER_S))


def ns_to_seconds(ns):
    """Nanoseconds (int or integer array) to seconds (float or float array)."""
    return ns * 1e-9
