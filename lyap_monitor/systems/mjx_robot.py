"""Shared machinery of the MJX robots: state layout, tangent space, step, C twin.

A robot is a MuJoCo model plus a controller ``ctrl = controller(x, θ)`` held
constant (zero-order hold) over one control period of ``substeps`` MuJoCo
timesteps.  With the controller folded in, one period is the autonomous map

    x_{i+1} = Φ(x_i; θ),        dt = timestep × substeps  [s per step].

State layout
------------
``x = concat(qpos (nq,), qvel (nv,), act (na,), c (nc,), held (n_held,)[, t])``
in float64.  ``act`` are MuJoCo's actuator activations (stateful actuators;
empty for most robots).  ``c`` is the controller's own state (a PID's
integral, a policy's previous action; `lyap_monitor.systems.controllers`),
updated by the step and a tangent direction.  ``held`` are controls carried by the state and held
by ``step`` (the setpoints of servo actuators that are their own controller,
see `lyap_monitor.systems.closed_loop`).  The optional last entry ``t`` [s]
is a gait clock (quadruped): ``step`` advances it by ``dt``.  The map is
autonomous on (x, held, t); the trivial directions of ``held`` and ``t``
(exponent 0) are excluded from the tangent space: ``retract`` leaves them
unchanged and ``difference`` ignores them.  The tangent space has dimension
``2 nv + na + nc``; its first ``2 nv + na`` are those of ``mjd_transitionFD``'s A matrix.

Tangent space
-------------
As MuJoCo's ``mj_integratePos`` / ``mj_differentiatePos``: hinge and slide
coordinates add; a free joint's position adds in the world frame and its
quaternion (and a ball joint's) is perturbed on the right, ``q ⊗ exp(δθ)``
with ``δθ`` in the body frame.  This is the coordinate system of ``mjd_transitionFD``'s A matrix.

Free joint at rest (docs/design.md#free-joint-at-rest)
------------------------------------------------------
MJX integrates a quaternion through ``v / (|v| + 1e-6·[|v| = 0])``, whose
forward-mode derivative at ``|ω| = 0`` exactly is wrong (d rotation / dω = 0
instead of dt·I).  `step` therefore recomputes each free-joint quaternion after
every ``mjx.step`` with `quat_integrate`, which uses a series expansion near
zero; the value is MJX's to rounding and the derivative is right everywhere.

Solver warm start
-----------------
Each control period starts from ``qacc_warmstart = 0`` (MJX and the C twin
alike), so Φ depends on the state x only.

MJX is built lazily
-------------------
``System.step`` builds its ``mjx.Model`` on first use, so a model that only
MuJoCo C can step (implicit integrator, collision pairs MJX lacks, ...) works
with every MuJoCo C path (the ``fd`` Jacobians, the C twin); the MJX path
then fails with `MjxUnsupportedError` naming the feature.
"""
from __future__ import annotations

import dataclasses
import pathlib
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from lyap_monitor import _mjx

from lyap_monitor import mujoco_log
from lyap_monitor.dead_code import without_dead_code
from lyap_monitor.errors import UserError
from lyap_monitor.systems.base import ParamSpec, System, Task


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
    """Where the free and ball joints sit in qpos/qvel (everything else is Euclidean) and the state's tail.

    Attributes:
      nq, nv: MuJoCo sizes.
      free_qpos: qpos addresses of free joints (7 entries each: pos, quat).
      free_dof: dof addresses of free joints (6 entries each: lin, ang).
      has_clock: whether ``x`` ends with the gait clock ``t``.
      na: actuator activations in ``x`` (tangent directions).
      ball_qpos, ball_dof: addresses of ball joints (4 qpos, 3 dofs each).
      n_held: held controls in ``x`` (not tangent directions).
      nc: the controller's state in ``x`` (tangent directions after ``act``).
    """

    nq: int
    nv: int
    free_qpos: tuple[int, ...]
    free_dof: tuple[int, ...]
    has_clock: bool
    na: int = 0
    ball_qpos: tuple[int, ...] = ()
    ball_dof: tuple[int, ...] = ()
    n_held: int = 0
    nc: int = 0

    @classmethod
    def from_model(cls, model: mujoco.MjModel, has_clock: bool, n_held: int = 0, nc: int = 0) -> "TangentLayout":
        types = np.asarray(model.jnt_type)
        free = np.flatnonzero(types == mujoco.mjtJoint.mjJNT_FREE)
        ball = np.flatnonzero(types == mujoco.mjtJoint.mjJNT_BALL)
        return cls(int(model.nq), int(model.nv),
                   tuple(int(model.jnt_qposadr[j]) for j in free),
                   tuple(int(model.jnt_dofadr[j]) for j in free), has_clock, int(model.na),
                   tuple(int(model.jnt_qposadr[j]) for j in ball),
                   tuple(int(model.jnt_dofadr[j]) for j in ball), int(n_held), int(nc))

    @property
    def tangent_dim(self) -> int:
        return 2 * self.nv + self.na + self.nc

    @property
    def state_dim(self) -> int:
        return self.nq + self.nv + self.na + self.nc + self.n_held + int(self.has_clock)

    @property
    def c_slice(self) -> slice:
        """Where the controller's state sits in ``x``."""
        start = self.nq + self.nv + self.na
        return slice(start, start + self.nc)

    def euclidean(self) -> tuple[np.ndarray, np.ndarray]:
        """qpos and dof indices of the hinge and slide coordinates (those that simply add)."""
        hinge_q = np.ones(self.nq, bool)
        hinge_v = np.ones(self.nv, bool)
        for qa, va in zip(self.free_qpos, self.free_dof):
            hinge_q[qa:qa + 7] = False
            hinge_v[va:va + 6] = False
        for qa, va in zip(self.ball_qpos, self.ball_dof):
            hinge_q[qa:qa + 4] = False
            hinge_v[va:va + 3] = False
        return np.flatnonzero(hinge_q), np.flatnonzero(hinge_v)


def integrate_pos(layout: TangentLayout, qpos: jax.Array, dq: jax.Array) -> jax.Array:
    """``qpos ⊕ dq`` with ``dq`` (nv,) a position-tangent vector (``mj_integratePos`` with h=1)."""
    hinge_q, hinge_v = layout.euclidean()
    out = qpos.at[hinge_q].add(dq[hinge_v])
    for qa, va in zip(layout.free_qpos, layout.free_dof):
        out = out.at[qa:qa + 3].add(dq[va:va + 3])
        out = out.at[qa + 3:qa + 7].set(quat_integrate(qpos[qa + 3:qa + 7], dq[va + 3:va + 6], 1.0))
    for qa, va in zip(layout.ball_qpos, layout.ball_dof):
        out = out.at[qa:qa + 4].set(quat_integrate(qpos[qa:qa + 4], dq[va:va + 3], 1.0))
    return out


def differentiate_pos(layout: TangentLayout, qpos_a: jax.Array, qpos_b: jax.Array) -> jax.Array:
    """``dq`` (nv,) with ``qpos_b ⊕ dq = qpos_a`` (``mj_differentiatePos`` with h=1)."""
    hinge_q, hinge_v = layout.euclidean()
    out = jnp.zeros(layout.nv, dtype=qpos_a.dtype)
    out = out.at[hinge_v].set(qpos_a[hinge_q] - qpos_b[hinge_q])
    for qa, va in zip(layout.free_qpos, layout.free_dof):
        out = out.at[va:va + 3].set(qpos_a[qa:qa + 3] - qpos_b[qa:qa + 3])
        q_rel = quat_mul(quat_conj(qpos_b[qa + 3:qa + 7]), qpos_a[qa + 3:qa + 7])
        out = out.at[va + 3:va + 6].set(quat_log(q_rel))
    for qa, va in zip(layout.ball_qpos, layout.ball_dof):
        out = out.at[va:va + 3].set(quat_log(quat_mul(quat_conj(qpos_b[qa:qa + 4]), qpos_a[qa:qa + 4])))
    return out


def make_tangent_ops(layout: TangentLayout):
    """``(retract, difference)`` for states ``x = (qpos, qvel, act, c, held[, t])`` (see module docstring)."""
    nq, nv, na = layout.nq, layout.nv, layout.na + layout.nc
    n = nq + nv + na

    def retract(x: jax.Array, delta: jax.Array) -> jax.Array:
        qpos = integrate_pos(layout, x[:nq], delta[:nv])
        rest = x[nq:n] + delta[nv:2 * nv + na]
        return jnp.concatenate([qpos, rest, x[n:]])

    def difference(x_a: jax.Array, x_b: jax.Array) -> jax.Array:
        dq = differentiate_pos(layout, x_a[:nq], x_b[:nq])
        return jnp.concatenate([dq, x_a[nq:n] - x_b[nq:n]])

    return retract, difference


# ---------------------------------------------------------------------------
# Robot record and step construction
# ---------------------------------------------------------------------------

Controller = Callable[[jax.Array, Mapping[str, jax.Array]], jax.Array]


class MjxUnsupportedError(UserError):
    """The model uses a feature MJX does not implement; the MuJoCo C paths (``backend: fd``) still work.

    ``feature``: MJX's description of what it lacks (``""`` when not known).
    """

    def __init__(self, message: str, feature: str = ""):
        super().__init__(message)
        self.feature = feature


def put_mjx_model(mj_model: mujoco.MjModel, name: str):
    """``mjx.put_model(mj_model)``, or `MjxUnsupportedError` naming the feature MJX lacks."""
    try:
        with jax.ensure_compile_time_eval():
            return _mjx.load().put_model(mj_model)
    except NotImplementedError as exc:
        raise MjxUnsupportedError(
            f"the mjx backend cannot run model {name!r}: MJX does not implement {exc}; "
            "use backend fd (MuJoCo C, which steps every model MuJoCo can)", str(exc)) from None


# MuJoCo C's divergence warnings: on any of them mj_step resets the data to qpos0 (auto-reset) and
# goes on, so a diverging C rollout would continue from the model's rest pose with finite states.
DIVERGENCE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                       mujoco.mjtWarning.mjWARN_BADQACC)


def clear_divergence(mj_data: mujoco.MjData) -> None:
    """Zero the counters of `DIVERGENCE_WARNINGS` in ``mj_data`` (before the steps `diverged` judges)."""
    for w in DIVERGENCE_WARNINGS:
        mj_data.warning[w].number = 0


def diverged(mj_data: mujoco.MjData) -> bool:
    """Whether MuJoCo C flagged a bad qpos, qvel or qacc (and auto-reset) since the counters were cleared."""
    return any(mj_data.warning[w].number > 0 for w in DIVERGENCE_WARNINGS)


@dataclasses.dataclass(frozen=True)
class RobotInfo:
    """Robot-specific extras stored in ``System.robot``.

    Attributes:
      mj_model: nominal ``mujoco.MjModel`` (default parameters applied).
      joint_names: the joints carried by ``sensor_msgs/JointState`` (hinge
        and slide), in qpos order, as named in the model.
      floating_base: whether the model has a free joint (the base, from odometry).
      base_body: name of the floating base body, or ``None``.
      nq, nv, na, nu: MuJoCo sizes.
      timestep: MuJoCo timestep [s]; substeps: timesteps per control period.
      has_clock: whether ``x`` ends with the gait clock ``t`` [s].
      layout: the `TangentLayout`.
      controller: pure JAX ``(x (state_dim,), params) -> ctrl (nu,)`` (actuator units).
      next_state: pure JAX ``(x, params) -> c_next (nc,)``, the controller's state after the
        period, or ``None`` for a controller without state.
      param_aliases: ``{ros_name: (θ key, index)}``: single θ entries under the names a ROS
        controller node declares (``gains.<joint>.p``), for the nodes that follow one.
      mj_model_for: ``params -> mujoco.MjModel`` with the hardware parameters
        applied (a fresh compiled C model; numpy, not traced).
      mjx_model_for: ``params -> mjx.Model`` with the hardware parameters
        applied by traceable JAX (differentiable, no recompilation).
      hardware_keys: names of the hardware parameters (``kind == "hardware"``).
      wire: how messages map onto the state (`lyap_monitor.systems.closed_loop.Wire`)
        for a user's model; ``None`` for the built-in robots (names as in the model,
        every non-free joint on the wire).
      notes: one-line remarks for the user about the model (dropped meshes, ...).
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
    mjx_model_for: Callable[[Mapping[str, Any]], Any]
    hardware_keys: tuple[str, ...]
    wire: Any = None
    notes: tuple[str, ...] = ()
    next_state: Callable | None = None
    param_aliases: Mapping[str, tuple[str, int]] = dataclasses.field(default_factory=dict)
    _controller_jit: Callable = dataclasses.field(repr=False, compare=False, default=None)
    _next_state_jit: Callable = dataclasses.field(repr=False, compare=False, default=None)

    @property
    def dt(self) -> float:
        """Seconds per control period (= per step of Φ)."""
        return self.timestep * self.substeps

    @property
    def n_held(self) -> int:
        """Held controls carried in the state (see the module docstring)."""
        return self.layout.n_held

    def pack_state(self, qpos, qvel, t: float = 0.0, act=None, held=None) -> np.ndarray:
        """``x`` (state_dim,) from qpos (nq,), qvel (nv,), the clock t [s] (kept only if used),
        act (na,) and the held controls (n_held,) (zeros when ``None``; the controller state is 0)."""
        parts = [np.asarray(qpos, np.float64).reshape(self.nq), np.asarray(qvel, np.float64).reshape(self.nv),
                 np.zeros(self.na) if act is None else np.asarray(act, np.float64).reshape(self.na),
                 np.zeros(self.layout.nc),
                 np.zeros(self.n_held) if held is None else np.asarray(held, np.float64).reshape(self.n_held)]
        if self.has_clock:
            parts.append(np.array([t], np.float64))
        return np.concatenate(parts)

    def unpack_state(self, x) -> tuple[np.ndarray, np.ndarray, float]:
        """``(qpos (nq,), qvel (nv,), t [s])``; ``t = 0.0`` for robots without a clock."""
        x = np.asarray(x, np.float64)
        t = float(x[-1]) if self.has_clock else 0.0
        return x[:self.nq].copy(), x[self.nq:self.nq + self.nv].copy(), t

    def load_c(self, mj_data: mujoco.MjData, x) -> None:
        """Write the state ``x`` (qpos, qvel, act) into ``mj_data`` and zero the solver warm start."""
        x = np.asarray(x, np.float64)
        nq, nv, na = self.nq, self.nv, self.na
        mj_data.qpos[:] = x[:nq]
        mj_data.qvel[:] = x[nq:nq + nv]
        if na:
            mj_data.act[:] = x[nq + nv:nq + nv + na]
        mj_data.qacc_warmstart[:] = 0.0

    def ctrl_numpy(self, x, params) -> np.ndarray:
        """``controller(x, params)`` evaluated by a cached jit, as numpy (nu,)."""
        return np.asarray(self._controller_jit(jnp.asarray(x), params))

    def step_c(self, mj_model: mujoco.MjModel, mj_data: mujoco.MjData, x, params, ctrl=None) -> np.ndarray:
        """One control period with MuJoCo C: the twin of ``System.step``.

        ``mj_model`` must be ``mj_model_for(params)`` (build it once per
        parameter set).  ``mj_data`` is scratch space, overwritten.  ``ctrl``
        (nu,), if given, is ``controller(x, params)`` computed by the caller.  The same
        zero-order-hold control and zero warm start as the MJX step are used;
        from the same state the two agree to rounding (measured: arm 1e-11
        after 200 steps, spider 4e-15 and quadruped 1e-13 per step; see
        test/test_robots.py).  Long walking-quadruped trajectories of the two
        still drift apart (~0.02 after 1 s) because contact events amplify
        rounding differences.

        Returns:
          ``x_next`` (state_dim,) numpy, the controller's state (if any) advanced by ``next_state``.
        """
        x = np.asarray(x, np.float64)
        self.load_c(mj_data, x)
        mj_data.ctrl[:] = self.ctrl_numpy(x, params) if ctrl is None else ctrl
        for _ in range(self.substeps):
            mujoco.mj_step(mj_model, mj_data)
        out = self.read_c(mj_data, x)
        if self.next_state is not None:
            out[self.layout.c_slice] = np.asarray(self._next_state_jit(jnp.asarray(x), params))
        return out

    def read_c(self, mj_data: mujoco.MjData, x) -> np.ndarray:
        """The state after a period that started at ``x``: qpos, qvel, act from ``mj_data``;
        the held controls kept; the clock (if any) advanced by ``dt``.  ``(state_dim,)`` numpy."""
        n = self.nq + self.nv + self.na
        out = np.array(x, np.float64)
        out[:self.nq], out[self.nq:self.nq + self.nv] = mj_data.qpos, mj_data.qvel
        out[self.nq + self.nv:n] = mj_data.act
        if self.has_clock:
            out[-1] += self.dt
        return out


class LazyStep:
    """``step(x, params) -> x_next`` whose MJX program is built on the first call (module docstring).

    ``build()`` returns the step function; it may raise `MjxUnsupportedError`.
    """

    def __init__(self, build: Callable[[], Callable]):
        self._build = build
        self._fn: Callable | None = None

    def __call__(self, x, params):
        if self._fn is None:
            with jax.ensure_compile_time_eval():  # the first call may come inside a trace
                self._fn = self._build()
        return self._fn(x, params)


def make_step(*, mj_model: mujoco.MjModel, layout: TangentLayout, controller: Controller,
              mjx_model_for: Callable, substeps: int, timestep: float, next_state: Callable | None = None) -> Callable:
    """``step(x, params) -> x_next``: one control period with MJX (see module docstring).

    The controller is evaluated once at the period's start and held for
    ``substeps`` MJX steps of ``timestep`` seconds; ``mjx_model_for(params)``
    applies the hardware parameters (traced); ``next_state(x, params)`` (if given) is the
    controller's state after the period.
    """
    substeps = int(substeps)
    h = float(timestep)
    dt = h * substeps
    nq, nv, na = layout.nq, layout.nv, layout.na
    template = _mjx.load().make_data(mj_model)
    quats = ([(qa + 3, va + 3) for qa, va in zip(layout.free_qpos, layout.free_dof)]
             + list(zip(layout.ball_qpos, layout.ball_dof)))

    def fix_quaternions(qpos_old, qpos_new, qvel_new):
        for qa, va in quats:
            qpos_new = qpos_new.at[qa:qa + 4].set(quat_integrate(qpos_old[qa:qa + 4], qvel_new[va:va + 3], h))
        return qpos_new

    def step(x: jax.Array, params) -> jax.Array:
        model = mjx_model_for(params)
        ctrl = controller(x, params)
        data = template.replace(qpos=x[:nq], qvel=x[nq:nq + nv], ctrl=ctrl)
        if na:
            data = data.replace(act=x[nq + nv:nq + nv + na])

        def substep(d, _):
            d_next = _mjx.load().step(model, d)
            if quats:
                d_next = d_next.replace(qpos=fix_quaternions(d.qpos, d_next.qpos, d_next.qvel))
            return d_next, None

        if substeps == 1:
            data, _ = substep(data, None)
        else:
            data, _ = jax.lax.scan(substep, data, None, length=substeps)
        tail = x[nq + nv + na:]
        if next_state is not None:
            tail = jnp.concatenate([next_state(x, params), tail[layout.nc:]])
        if layout.has_clock:
            tail = tail.at[-1].add(dt)
        return jnp.concatenate([data.qpos, data.qvel, data.act if na else data.qvel[:0], tail])

    return without_dead_code(step)


def build_robot(*, name: str, summary: str, mj_model: mujoco.MjModel, joint_names: tuple[str, ...],
                base_body: str | None, substeps: int, has_clock: bool, controller: Controller,
                mj_model_for, mjx_model_for, x0: np.ndarray, params: dict, param_specs: dict[str, ParamSpec],
                default_steps: int, default_transient: int = 0, task: Task | None = None, n_held: int = 0,
                wire: Any = None, notes: tuple[str, ...] = (), next_state: Callable | None = None,
                n_controller_state: int = 0, controller_state_labels: tuple[str, ...] = (),
                param_aliases: Mapping[str, tuple[str, int]] | None = None) -> System:
    """Assemble the `System` (with a `RobotInfo` in ``robot``, and its optimisation ``task``) of one robot.

    The MJX step is built on its first call (`LazyStep`); ``mjx_model_for`` is
    not called before.  A controller with state gives ``next_state`` (the state after a period,
    ``n_controller_state`` entries, tangent labels ``controller_state_labels``).  MuJoCo's warnings are routed to Python's logging
    (`lyap_monitor.mujoco_log`: no ``MUJOCO_LOG.TXT`` in the working directory).
    """
    mujoco_log.install()
    layout = TangentLayout.from_model(mj_model, has_clock, n_held, n_controller_state)
    timestep = float(mj_model.opt.timestep)
    info = RobotInfo(
        mj_model=mj_model, joint_names=tuple(joint_names), floating_base=bool(layout.free_qpos),
        base_body=base_body, nq=layout.nq, nv=layout.nv, na=int(mj_model.na), nu=int(mj_model.nu),
        timestep=timestep, substeps=int(substeps), has_clock=has_clock, layout=layout,
        controller=controller, mj_model_for=mj_model_for, mjx_model_for=mjx_model_for,
        hardware_keys=tuple(k for k, s in param_specs.items() if s.kind == "hardware"),
        wire=wire, notes=tuple(notes), next_state=next_state, param_aliases=dict(param_aliases or {}),
        _controller_jit=jax.jit(controller),
        _next_state_jit=None if next_state is None else jax.jit(next_state))
    step = LazyStep(lambda: make_step(mj_model=mj_model, layout=layout, controller=controller,
                                      mjx_model_for=mjx_model_for, substeps=substeps, timestep=timestep,
                                      next_state=next_state))
    retract, difference = make_tangent_ops(layout)
    labels = tangent_labels(mj_model) + tuple(controller_state_labels)
    return System(
        name=name, summary=summary, dt=info.dt, step=step, x0=np.asarray(x0, np.float64),
        params={k: np.asarray(v, np.float64) for k, v in params.items()}, param_specs=param_specs,
        tangent_dim=layout.tangent_dim, default_steps=default_steps, default_transient=default_transient,
        retract=retract, difference=difference, state_labels=labels, robot=info, task=task)

def tangent_labels(model: mujoco.MjModel) -> tuple[str, ...]:
    """Names of the 2 nv + na tangent coordinates: ``dq:<dof>``, ``dv:<dof>``, then ``da:<actuator>``."""
    dof_names = []
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            dof_names += [f"{name}.{c}" for c in ("x", "y", "z", "wx", "wy", "wz")]
        elif model.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL:
            dof_names += [f"{name}.{c}" for c in ("wx", "wy", "wz")]
        else:
            dof_names.append(name)
    acts = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"actuator{a}"
            for a in range(model.nu) if model.actuator_actadr[a] >= 0
            for _ in range(model.actuator_actnum[a])]
    return (tuple(f"dq:{n}" for n in dof_names) + tuple(f"dv:{n}" for n in dof_names)
            + tuple(f"da:{n}" for n in acts))


def asset_path(filename: str) -> str:
    """Absolute path of an MJCF file in ``lyap_monitor/systems/assets``."""
    return str(pathlib.Path(__file__).with_name("assets") / filename)


class FixedHardware:
    """The models of a robot without hardware parameters, loaded once from its MJCF.

    ``mj_model_for(params)`` and ``mjx_model_for(params)`` ignore ``params``
    (they fit `RobotInfo`'s fields); ``mj_model`` is the nominal MjModel.  The
    mjx.Model is built on the first ``mjx_model_for`` call (`put_mjx_model`).
    """

    def __init__(self, mj_model: mujoco.MjModel, name: str):
        self.mj_model = mj_model
        self._name = name
        self._mjx_model = None

    def mj_model_for(self, params) -> mujoco.MjModel:  # noqa: ARG002 - RobotInfo signature
        return self.mj_model

    def mjx_model_for(self, params):  # noqa: ARG002 - RobotInfo signature
        if self._mjx_model is None:
            self._mjx_model = put_mjx_model(self.mj_model, self._name)
        return self._mjx_model


def fixed_hardware(filename: str) -> FixedHardware:
    """Load ``assets/<filename>`` as a `FixedHardware`."""
    return FixedHardware(mujoco.MjModel.from_xml_path(asset_path(filename)), pathlib.Path(filename).stem)
