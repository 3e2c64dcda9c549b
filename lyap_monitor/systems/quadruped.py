"""Quadruped crawling along +y under the paper's sinusoidal gait (joint PD).

Model (``assets/quadruped.xml``)
--------------------------------
Box torso (6 kg) on a free joint; legs FL, FR, RL, RR with a hip (HFE) and a
knee (KFE) hinge about +x, positive swinging the distal segment forward (+y).
8 actuated joints, nq = 15, nv = 14, tangent_dim = 28.  Only the 4 foot
spheres and the torso touch the floor plane (pyramidal cone, μ = 1); Newton
solver with 4 iterations and 4 line-search iterations.  Euler, timestep
2 ms, 5 substeps per control period: dt = 10 ms per step of Φ; default
horizon 1000 steps = 10 s.

Gait and controller (the paper's)
---------------------------------
For each leg, with φ = δ for FL and RR and φ = 0 for FR and RL,

    HFE_ref(t) = HFE_nom + A0 sin(2π F0 t + P0 + φ)
    KFE_ref(t) = KFE_nom + A1 sin(2π F1 t + P1 + φ)
    u = kp (q_ref(t) − q) + kd (q̇_ref(t) − q̇)        [N·m]

with (HFE_nom, KFE_nom) = (0.7, −1.4) rad.  The control is held over the 5
substeps of a period and evaluated at the period's start time t.

The gait clock ``t`` [s] is the last entry of x = (qpos, qvel, t); step
advances it by dt.  The map is autonomous on (x, t); t's trivial direction
(exponent 0) is excluded from the tangent space (retract leaves it,
difference ignores it).

Baseline gait (``DEFAULT_PARAMS``): a trot (δ = π) at 1.5 Hz, A0 = A1 =
0.3 rad, P0 = 0, P1 = −π/2 (the knee folds while the hip swings forward),
kp = 60 N·m/rad, kd = 1.5 N·m·s/rad.  Measured over the default 10 s: it
crawls forward along +y at 0.177 m/s (between 2 s and 10 s) with the base at
0.344 m on average and 0.18 m of sideways drift (test/test_robots.py).
Initial state: base at 0.36 m, joints at the nominal posture, at rest, t = 0.

Optimisation task (`make_task`)
-------------------------------
Cost ``100 · [(v̄_y − 0.4)² + mean_i (z_i − 0.3)²]`` with ``v̄_y`` the mean
forward velocity over the rollout (base displacement along +y / duration,
m/s) and ``z_i`` the base height [m]: the squared errors in units of 0.1 m/s
and 0.1 m (dimensionless).  Default ``w = dt = 0.01`` s: L_λ per step, as
for the arm.  (With unit weights and L_λ per second, −700 s⁻¹ at the
baseline, the task terms, ~0.08, would not count.)  Smoothed finite-difference
gradient (docs/design.md#smoothed-gradients-over-contact): forward differences
with step h = 0.1 in the box-mapped parameters, Adam step size 0.03, the
settings chosen by measurement (docs/design.md#the-quadrupeds-optimiser-settings);
random starts within ±0.05 rad and ±0.1 rad/s on the joints, the base untouched.
"""
from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from lyap_monitor.systems import mjx_robot
from lyap_monitor.systems.base import ParamSpec, System, Task

ASSET = "quadruped.xml"
LEGS = ("FL", "FR", "RL", "RR")
JOINT_NAMES = tuple(f"{leg}_{j}" for leg in LEGS for j in ("HFE", "KFE"))
HFE_NOM, KFE_NOM = 0.7, -1.4  # [rad]
Q_NOM = np.tile([HFE_NOM, KFE_NOM], 4)
# 1 for the legs that get the extra phase δ (FL, RR), 0 for FR, RL; per joint.
DELTA_MASK = np.repeat([1.0, 0.0, 0.0, 1.0], 2)
HFE_MASK = np.tile([1.0, 0.0], 4)
BASE_HEIGHT0 = 0.36  # [m]
SUBSTEPS = 5  # MuJoCo timesteps per control period

# State layout, free joint first: x = (qpos (NQ,), qvel (NV,), t).
NQ, NV = 15, 14
BASE_Y, BASE_Z = 1, 2                # base position along +y and height, entries of qpos [m]
JOINT_QPOS = slice(7, NQ)            # joint angles in x [rad], JOINT_NAMES order
JOINT_DOF = slice(6, NV)             # joint dofs in qvel (and in each half of the tangent space)
JOINT_QVEL = slice(NQ + JOINT_DOF.start, NQ + JOINT_DOF.stop)  # joint velocities in x [rad/s]

TARGET_SPEED = 0.4   # m/s along +y
TARGET_HEIGHT = 0.3  # m
COST_SCALE = 100.0   # 1 / (0.1 m/s)², 1 / (0.1 m)²

DEFAULT_PARAMS = {
    "A0": np.asarray(0.3), "A1": np.asarray(0.3),
    "F0": np.asarray(1.5), "F1": np.asarray(1.5),
    "P0": np.asarray(0.0), "P1": np.asarray(-np.pi / 2),
    "delta": np.asarray(np.pi),
    "kp": np.asarray(60.0), "kd": np.asarray(1.5),
}
PARAM_SPECS = {
    "A0": ParamSpec((), 0.0, 1.0, "rad", "HFE amplitude", "gain"),
    "A1": ParamSpec((), 0.0, 1.0, "rad", "KFE amplitude", "gain"),
    "F0": ParamSpec((), 0.0, 5.0, "Hz", "HFE frequency", "gain"),
    "F1": ParamSpec((), 0.0, 5.0, "Hz", "KFE frequency", "gain"),
    "P0": ParamSpec((), -2 * np.pi, 2 * np.pi, "rad", "HFE phase", "gain"),
    "P1": ParamSpec((), -2 * np.pi, 2 * np.pi, "rad", "KFE phase", "gain"),
    "delta": ParamSpec((), -2 * np.pi, 2 * np.pi, "rad", "extra phase of FL and RR", "gain"),
    "kp": ParamSpec((), 0.0, 500.0, "N·m/rad", "joint stiffness, all 8 joints", "gain"),
    "kd": ParamSpec((), 0.0, 15.0, "N·m·s/rad", "joint damping, all 8 joints", "gain"),
}


def reference(t, params):
    """Joint reference (8,) [rad] and its time derivative (8,) [rad/s] at time t [s]."""
    hfe = jnp.asarray(HFE_MASK)
    phase_shift = jnp.asarray(DELTA_MASK) * params["delta"]
    amp = hfe * params["A0"] + (1 - hfe) * params["A1"]
    omega = 2 * jnp.pi * (hfe * params["F0"] + (1 - hfe) * params["F1"])
    phase = hfe * params["P0"] + (1 - hfe) * params["P1"] + phase_shift
    arg = omega * t + phase
    return jnp.asarray(Q_NOM) + amp * jnp.sin(arg), amp * omega * jnp.cos(arg)


def controller(x, params):
    """Joint torques (8,) [N·m]: PD tracking of `reference` at the clock x[-1]."""
    q, v, t = x[JOINT_QPOS], x[JOINT_QVEL], x[-1]
    q_ref, v_ref = reference(t, params)
    return params["kp"] * (q_ref - q) + params["kd"] * (v_ref - v)


def task_cost(x0, states, params, dt):
    """The task cost (module docstring) of a rollout ``states (N, NQ + NV + 1)`` from ``x0``, and its metrics."""
    duration = states.shape[0] * dt
    speed = (states[-1, BASE_Y] - x0[BASE_Y]) / duration
    height = states[:, BASE_Z]
    cost = COST_SCALE * ((speed - TARGET_SPEED) ** 2 + jnp.mean((height - TARGET_HEIGHT) ** 2))
    return cost, {"mean_velocity": speed, "mean_height": jnp.mean(height), "min_height": jnp.min(height)}


def start_spread() -> np.ndarray:
    """``(2 NV,)`` half-widths: ±0.05 rad on the joint angles, ±0.1 rad/s on their velocities, base 0."""
    spread = np.zeros(2 * NV)
    spread[JOINT_DOF] = 0.05
    spread[NV + JOINT_DOF.start:NV + JOINT_DOF.stop] = 0.1
    return spread


def make_task(dt: float) -> Task:
    """The quadruped's `Task` (module docstring) for ``dt`` seconds per step."""
    return Task(
        cost=task_cost,
        description="100 * [(mean forward velocity - 0.4 m/s)^2 + mean (base height - 0.3 m)^2]"
                    " (errors in units of 0.1 m/s and 0.1 m)",
        robustness_weight=dt, start_spread=start_spread(), gradient="fd", iterations=15, learning_rate=0.03,
        batch="auto", check_resolution=False, fd_step=0.1, gradient_differences="forward")


@functools.cache
def _models() -> mjx_robot.FixedHardware:
    """No hardware parameters: the nominal models, loaded once."""
    return mjx_robot.fixed_hardware(ASSET)


def initial_state() -> np.ndarray:
    """x0 (30,): base at ``BASE_HEIGHT0``, upright, joints at ``Q_NOM``, at rest, t = 0."""
    qpos = np.concatenate([[0.0, 0.0, BASE_HEIGHT0, 1.0, 0.0, 0.0, 0.0], Q_NOM])
    return np.concatenate([qpos, np.zeros(NV), [0.0]])


def make() -> System:
    """The quadruped `System` (see the module docstring)."""
    mj_model = _models().mj_model
    assert (mj_model.nq, mj_model.nv) == (NQ, NV), "the state layout constants do not match the MJCF"
    return mjx_robot.build_robot(
        name="quadruped",
        summary="quadruped (8 joints + free base), sinusoidal trot along +y, dt=10 ms (2 ms x 5)",
        mj_model=mj_model, joint_names=JOINT_NAMES, base_body="base", substeps=SUBSTEPS, has_clock=True,
        controller=controller, mj_model_for=_models().mj_model_for, mjx_model_for=_models().mjx_model_for,
        x0=initial_state(), params=DEFAULT_PARAMS, param_specs=PARAM_SPECS, default_steps=1000,
        task=make_task(float(mj_model.opt.timestep) * SUBSTEPS))
