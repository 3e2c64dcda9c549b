"""Shared machinery of the MJX robots: state layout, tangent space, step, C twin.

A robot is a MuJoCo model plus a controller ``ctrl = controller(x, θ)`` held
constant (zero-order hold) over one control period of ``substeps`` MuJoCo
timesteps.  With the controller folded in, one period is the autonomous map

    x_{i+1} = Φ(x_i; θ),        dt = timestep × substeps  [s per step].

State layout
------------
``x = concat(qpos (nq,), qvel (nv,)[, t])`` in float64.  The optional last
entry ``t`` [s] is a gait clock (quadruped): ``step`` advances it by ``dt``.
The map is autonomous on (x, t); t's trivial direction (exponent 0) is
excluded from the tangent space: ``retract`` leaves it unchanged and
``difference`` ignores it.  None of the robots here has actuator activations
(na = 0), so the tangent space has dimension ``2 nv``.

Tangent space
-------------
As MuJoCo's ``mj_integratePos`` / ``mj_differentiatePos``: hinge and slide
coordinates add; a free joint's position adds in the world frame and its
quaternion is perturbed on the right, ``q ⊗ exp(δθ)`` with ``δθ`` in the body
frame.  This is the coordinate system of ``mjd_transitionFD``'s A matrix.

Free joint at rest (GUIDE §2)
-----------------------------
MJX integrates a quaternion through ``v / (|v| + 1e-6·[|v| = 0])``, whose
forward-mode derivative at ``|ω| = 0`` exactly is wrong (d rotation / dω = 0
instead of dt·I).  `step` therefore recomputes each free-joint quaternion after
every ``mjx.step`` with `quat_integrate`, which uses a series expansion near
zero; the value is MJX's to rounding and the derivative is right everywhere.

Solver warm start
-----------------
Each control period starts from ``qacc_warmstart = 0`` (MJX and the C twin
alike), so Φ depends on (qpos, qvel[, t]) only.
"""
from __future__ import annotations

import dataclasses
import pathlib
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from lyap_monitor._mjx import mjx

from lyap_monitor.errors import UserError
from lyap_monitor.systems.base import ParamSpec, System, Task


class UnsupportedModelError(UserError):
    """The MuJoCo model uses a feature outside this state layout (ball joints, actuator activations)."""


_SMALL_ANGLE2 = 1e-12  # squared angle [rad²] below which series expansions are used


# ---------------------------------------------------------------------------
# Quaternions (w, x, y, z), safe for autodiff at zero rotation
# ---------------------------------------------------------------------------

def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product ``a ⊗ b`` of (4,) quaternions (w, x, y, z)."""
    aw, av = a[0], a[1:]
    bw, bv = b[0], b[1:]
    return jnp.concatenate([(aw * bw - av @ bv)[None], aw * bv + bw * av + jnp.cross(av, bv)])


def quat_exp(rotvec: jax.Array) -> jax.Array:
    """Unit quaternion of the rotation vector ``rotvec`` (3,) [rad].

    ``(cos(θ/2), sin(θ/2)/θ · rotvec)`` with ``θ = |rotvec|``, evaluated by its
    Taylor series for θ² < 1e-12 so that value and derivatives are exact at 0.
    """
    th2 = rotvec @ rotvec
    small = th2 < _SMALL_ANGLE2
    th2_safe = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2_safe)
    c = jnp.where(small, 1.0 - th2 / 8.0, jnp.cos(0.5 * th))
    s_over = jnp.where(small, 0.5 - th2 / 48.0, jnp.sin(0.5 * th) / th)
    return jnp.concatenate([c[None], s_over * rotvec])


def quat_log(q: jax.Array) -> jax.Array:
    """Rotation vector (3,) [rad] of the unit quaternion ``q``; inverse of `quat_exp`.

    Uses the representative with ``w ≥ 0`` (angle in [0, π]) and a series near
    the identity, as ``mju_quat2Vel`` with unit time does.
    """
    q = jnp.where(q[0] < 0, -q, q)
    v = q[1:]
    s2 = v @ v
    small = s2 < _SMALL_ANGLE2
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    factor = jnp.where(small, 2.0 / q[0] * (1.0 - s2 / (3.0 * q[0] ** 2)),
                       2.0 * jnp.arctan2(s, q[0]) / s)
    return factor * v


def quat_conj(q: jax.Array) -> jax.Array:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def quat_integrate(q: jax.Array, omega: jax.Array, h: float) -> jax.Array:
    """``normalize(q ⊗ exp(ω h))``: MuJoCo's free-joint rotation update, body-frame ω [rad/s]."""
    out = quat_mul(q, quat_exp(omega * h))
    return out / jnp.sqrt(out @ out)


# ---------------------------------------------------------------------------
# Joint layout and tangent operations
# ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class TangentLayout:
    """Where the free joints sit in qpos/qvel; everything else is Euclidean.

    Attributes:
      nq, nv: MuJoCo sizes.
      free_qpos: qpos addresses of free joints (7 entries each: pos, quat).
      free_dof: dof addresses of free joints (6 entries each: lin, ang).
      has_clock: whether ``x`` ends with the gait clock ``t``.
    """

    nq: int
    nv: int
    free_qpos: tuple[int, ...]
    free_dof: tuple[int, ...]
    has_clock: bool

    @classmethod
    def from_model(cls, model: mujoco.MjModel, has_clock: bool) -> "TangentLayout":
        types = np.asarray(model.jnt_type)
        if np.any(types == mujoco.mjtJoint.mjJNT_BALL):
            raise UnsupportedModelError("ball joints are not supported by this tangent layout")
        free = np.flatnonzero(types == mujoco.mjtJoint.mjJNT_FREE)
        return cls(int(model.nq), int(model.nv),
                   tuple(int(model.jnt_qposadr[j]) for j in free),
                   tuple(int(model.jnt_dofadr[j]) for j in free), has_clock)

    @property
    def tangent_dim(self) -> int:
        return 2 * self.nv

    @property
    def state_dim(self) -> int:
        return self.nq + self.nv + int(self.has_clock)


def integrate_pos(layout: TangentLayout, qpos: jax.Array, dq: jax.Array) -> jax.Array:
    """``qpos ⊕ dq`` with ``dq`` (nv,) a position-tangent vector (``mj_integratePos`` with h=1)."""
    hinge_q = np.ones(layout.nq, bool)
    hinge_v = np.ones(layout.nv, bool)
    for qa, va in zip(layout.free_qpos, layout.free_dof):
        hinge_q[qa:qa + 7] = False
        hinge_v[va:va + 6] = False
    out = qpos.at[np.flatnonzero(hinge_q)].add(dq[np.flatnonzero(hinge_v)])
    for qa, va in zip(layout.free_qpos, layout.free_dof):
        out = out.at[qa:qa + 3].add(dq[va:va + 3])
        out = out.at[qa + 3:qa + 7].set(quat_integrate(qpos[qa + 3:qa + 7], dq[va + 3:va + 6], 1.0))
    return out


def differentiate_pos(layout: TangentLayout, qpos_a: jax.Array, qpos_b: jax.Array) -> jax.Array:
    """``dq`` (nv,) with ``qpos_b ⊕ dq = qpos_a`` (``mj_differentiatePos`` with h=1)."""
    hinge_q = np.ones(layout.nq, bool)
    hinge_v = np.ones(layout.nv, bool)
    for qa, va in zip(layout.free_qpos, layout.free_dof):
        hinge_q[qa:qa + 7] = False
        hinge_v[va:va + 6] = False
    out = jnp.zeros(layout.nv, dtype=qpos_a.dtype)
    out = out.at[np.flatnonzero(hinge_v)].set(qpos_a[np.flatnonzero(hinge_q)]
                                              - qpos_b[np.flatnonzero(hinge_q)])
    for qa, va in zip(layout.free_qpos, layout.free_dof):
        out = out.at[va:va + 3].set(qpos_a[qa:qa + 3] - qpos_b[qa:qa + 3])
        q_rel = quat_mul(quat_conj(qpos_b[qa + 3:qa + 7]), qpos_a[qa + 3:qa + 7])
        out = out.at[va + 3:va + 6].set(quat_log(q_rel))
    return out


def make_tangent_ops(layout: TangentLayout):
    """``(retract, difference)`` for states ``x = (qpos, qvel[, t])`` (see module docstring)."""
    nq, nv = layout.nq, layout.nv

    def retract(x: jax.Array, delta: jax.Array) -> jax.Array:
        qpos = integrate_pos(layout, x[:nq], delta[:nv])
        qvel = x[nq:nq + nv] + delta[nv:2 * nv]
        return jnp.concatenate([qpos, qvel, x[nq + nv:]])

    def difference(x_a: jax.Array, x_b: jax.Array) -> jax.Array:
        dq = differentiate_pos(layout, x_a[:nq], x_b[:nq])
        return jnp.concatenate([dq, x_a[nq:nq + nv] - x_b[nq:nq + nv]])

    return retract, difference


# ---------------------------------------------------------------------------
# Robot record and step construction
# ---------------------------------------------------------------------------

Controller = Callable[[jax.Array, Mapping[str, jax.Array]], jax.Array]


@dataclasses.dataclass(frozen=True)
class RobotInfo:
    """Robot-specific extras stored in ``System.robot``.

    Attributes:
      mj_model: nominal ``mujoco.MjModel`` (default parameters applied).
      joint_names: measured/actuated hinge joints in qpos order (the names used
        in ``sensor_msgs/JointState``).
      floating_base: whether qpos starts with a free joint.
      base_body: name of the floating base body, or ``None``.
      nq, nv, na, nu: MuJoCo sizes.
      timestep: MuJoCo timestep [s]; substeps: timesteps per control period.
      has_clock: whether ``x`` ends with the gait clock ``t`` [s].
      layout: the `TangentLayout`.
      controller: pure JAX ``(x (state_dim,), params) -> ctrl (nu,)`` [N·m].
      mj_model_for: ``params -> mujoco.MjModel`` with the hardware parameters
        applied (a fresh compiled C model; numpy, not traced).
      mjx_model_for: ``params -> mjx.Model`` with the hardware parameters
        applied by traceable JAX (differentiable, no recompilation).
      hardware_keys: names of the hardware parameters (``kind == "hardware"``).
    """

    mj_model: mujoco.MjModel
    joint_names: tuple[str, ...]
    floating_base: bool
    base_body: str | None
    nq: int
    nv: int
    na: int
    nu: int
    timestep: float
    substeps: int
    has_clock: bool
    layout: TangentLayout
    controller: Controller
    mj_model_for: Callable[[Mapping[str, Any]], mujoco.MjModel]
    mjx_model_for: Callable[[Mapping[str, Any]], mjx.Model]
    hardware_keys: tuple[str, ...]
    _controller_jit: Callable = dataclasses.field(repr=False, compare=False, default=None)

    @property
    def dt(self) -> float:
        """Seconds per control period (= per step of Φ)."""
        return self.timestep * self.substeps

    def pack_state(self, qpos, qvel, t: float = 0.0) -> np.ndarray:
        """``x`` (state_dim,) from qpos (nq,), qvel (nv,) and the clock t [s] (kept only if used)."""
        parts = [np.asarray(qpos, np.float64).reshape(self.nq), np.asarray(qvel, np.float64).reshape(self.nv)]
        if self.has_clock:
            parts.append(np.array([t], np.float64))
        return np.concatenate(parts)

    def unpack_state(self, x) -> tuple[np.ndarray, np.ndarray, float]:
        """``(qpos (nq,), qvel (nv,), t [s])``; ``t = 0.0`` for robots without a clock."""
        x = np.asarray(x, np.float64)
        t = float(x[self.nq + self.nv]) if self.has_clock else 0.0
        return x[:self.nq].copy(), x[self.nq:self.nq + self.nv].copy(), t

    def ctrl_numpy(self, x, params) -> np.ndarray:
        """``controller(x, params)`` evaluated by a cached jit, as numpy (nu,)."""
        return np.asarray(self._controller_jit(jnp.asarray(x), params))

    def step_c(self, mj_model: mujoco.MjModel, mj_data: mujoco.MjData, x, params) -> np.ndarray:
        """One control period with MuJoCo C: the twin of ``System.step``.

        ``mj_model`` must be ``mj_model_for(params)`` (build it once per
        parameter set).  ``mj_data`` is scratch space, overwritten.  The same
        zero-order-hold control and zero warm start as the MJX step are used;
        from the same state the two agree to rounding (measured: arm 1e-11
        after 200 steps, spider 4e-15 and quadruped 1e-13 per step; see
        test/test_robots.py).  Long walking-quadruped trajectories of the two
        still drift apart (~0.02 after 1 s) because contact events amplify
        rounding differences.

        Returns:
          ``x_next`` (state_dim,) numpy.
        """
        qpos, qvel, t = self.unpack_state(x)
        mj_data.qpos[:] = qpos
        mj_data.qvel[:] = qvel
        mj_data.qacc_warmstart[:] = 0.0
        mj_data.ctrl[:] = self.ctrl_numpy(x, params)
        for _ in range(self.substeps):
            mujoco.mj_step(mj_model, mj_data)
        return self.pack_state(mj_data.qpos, mj_data.qvel, t + self.dt)


def make_step(*, mj_model: mujoco.MjModel, layout: TangentLayout, controller: Controller,
              mjx_model_for: Callable, substeps: int, timestep: float) -> Callable:
    """``step(x, params) -> x_next``: one control period with MJX (see module docstring).

    The controller is evaluated once at the period's start and held for
    ``substeps`` MJX steps of ``timestep`` seconds; ``mjx_model_for(params)``
    applies the hardware parameters (traced).
    """
    substeps = int(substeps)
    h = float(timestep)
    dt = h * substeps
    nq, nv = layout.nq, layout.nv
    template = mjx.make_data(mj_model)

    def fix_quaternions(qpos_old, qpos_new, qvel_new):
        for qa, va in zip(layout.free_qpos, layout.free_dof):
            qpos_new = qpos_new.at[qa + 3:qa + 7].set(
                quat_integrate(qpos_old[qa + 3:qa + 7], qvel_new[va + 3:va + 6], h))
        return qpos_new

    def step(x: jax.Array, params) -> jax.Array:
        model = mjx_model_for(params)
        ctrl = controller(x, params)
        data = template.replace(qpos=x[:nq], qvel=x[nq:nq + nv], ctrl=ctrl)

        def substep(d, _):
            d_next = mjx.step(model, d)
            if layout.free_qpos:
                d_next = d_next.replace(qpos=fix_quaternions(d.qpos, d_next.qpos, d_next.qvel))
            return d_next, None

        if substeps == 1:
            data, _ = substep(data, None)
        else:
            data, _ = jax.lax.scan(substep, data, None, length=substeps)
        tail = [x[nq + nv:] + dt] if layout.has_clock else []
        return jnp.concatenate([data.qpos, data.qvel, *tail])

    return step


def build_robot(*, name: str, summary: str, mj_model: mujoco.MjModel, joint_names: tuple[str, ...],
                base_body: str | None, substeps: int, has_clock: bool, controller: Controller,
                mj_model_for, mjx_model_for, x0: np.ndarray, params: dict, param_specs: dict[str, ParamSpec],
                default_steps: int, default_transient: int = 0, task: Task | None = None) -> System:
    """Assemble the `System` (with a `RobotInfo` in ``robot``, and its optimisation ``task``) of one MJX robot."""
    if int(mj_model.na) != 0:
        raise UnsupportedModelError("actuator activations are not part of this state layout")
    layout = TangentLayout.from_model(mj_model, has_clock)
    timestep = float(mj_model.opt.timestep)
    info = RobotInfo(
        mj_model=mj_model, joint_names=tuple(joint_names), floating_base=bool(layout.free_qpos),
        base_body=base_body, nq=layout.nq, nv=layout.nv, na=int(mj_model.na), nu=int(mj_model.nu),
        timestep=timestep, substeps=int(substeps), has_clock=has_clock, layout=layout,
        controller=controller, mj_model_for=mj_model_for, mjx_model_for=mjx_model_for,
        hardware_keys=tuple(k for k, s in param_specs.items() if s.kind == "hardware"),
        _controller_jit=jax.jit(controller))
    step = make_step(mj_model=mj_model, layout=layout, controller=controller,
                     mjx_model_for=mjx_model_for, substeps=substeps, timestep=timestep)
    retract, difference = make_tangent_ops(layout)
    labels = tangent_labels(mj_model)
    return System(
        name=name, summary=summary, dt=info.dt, step=step, x0=np.asarray(x0, np.float64),
        params={k: np.asarray(v, np.float64) for k, v in params.items()}, param_specs=param_specs,
        tangent_dim=layout.tangent_dim, default_steps=default_steps, default_transient=default_transient,
        retract=retract, difference=difference, state_labels=labels, robot=info, task=task)


def tangent_labels(model: mujoco.MjModel) -> tuple[str, ...]:
    """Names of the 2 nv tangent coordinates: ``dq:<dof>`` then ``dv:<dof>``."""
    dof_names = []
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            dof_names += [f"{name}.{c}" for c in ("x", "y", "z", "wx", "wy", "wz")]
        else:
            dof_names.append(name)
    return tuple(f"dq:{n}" for n in dof_names) + tuple(f"dv:{n}" for n in dof_names)


def asset_path(filename: str) -> str:
    """Absolute path of an MJCF file in ``lyap_monitor/systems/assets``."""
    return str(pathlib.Path(__file__).with_name("assets") / filename)


@dataclasses.dataclass(frozen=True)
class FixedHardware:
    """The models of a robot without hardware parameters, loaded once from its MJCF.

    ``mj_model_for(params)`` and ``mjx_model_for(params)`` ignore ``params``
    (they fit `RobotInfo`'s fields); ``mj_model`` is the nominal MjModel.
    """

    mj_model: mujoco.MjModel
    mjx_model: Any

    def mj_model_for(self, params) -> mujoco.MjModel:  # noqa: ARG002 - RobotInfo signature
        return self.mj_model

    def mjx_model_for(self, params):  # noqa: ARG002 - RobotInfo signature
        return self.mjx_model


def fixed_hardware(filename: str) -> FixedHardware:
    """Load ``assets/<filename>`` as a `FixedHardware` (MjModel and its mjx.Model)."""
    mj_model = mujoco.MjModel.from_xml_path(asset_path(filename))
    with jax.ensure_compile_time_eval():
        return FixedHardware(mj_model, mjx.put_model(mj_model))
