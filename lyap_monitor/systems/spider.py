"""Eight-legged spider dropped onto a plane under joint PD (the paper's gain study).

Model (``assets/spider.xml``)
-----------------------------
Free-floating spherical torso (1 kg, r = 0.1 m) and 8 legs at 45° spacing,
each with a hip and a knee hinge about the leg's tangential axis (positive =
foot down); 16 actuated joints, nq = 23, nv = 22, tangent_dim = 44.  Contacts:
only the 8 foot spheres and the torso sphere touch the floor plane (9
sphere-plane pairs, pyramidal friction cone, μ = 1).  Solver: Newton with 4
iterations and 4 line-search iterations — small to keep MJX Jacobians cheap;
at rest on the floor the MJX Jacobian still equals MuJoCo's centred FD to
1.6e-7 (relative, test/test_jacobians.py).  Euler,
timestep 4 ms, one timestep per control period: dt = 4 ms per step; default
horizon 500 steps = 2 s.  Joint armature 0.02 kg·m² keeps the explicit PD
damping stable for kd < 2·armature/timestep ≈ 10 N·m·s/rad (upper bound of
``kd``: 8).

Controller
----------
    u_j = kp (q_ref_j − q_j) − kd q̇_j      [N·m], all 16 joints,

with the fixed posture q_ref = (hip 0.5 rad, knee 1.0 rad) on every leg and
scalar gains ``kp`` [N·m/rad] and ``kd`` [N·m·s/rad] shared by all joints.

Initial state x0: torso 1 m above the floor, upright, joints at q_ref, at rest
(|ω| = 0 exactly: the case of docs/design.md#free-joint-at-rest).  It falls,
lands after about 0.4 s and settles as the PD damping and the contacts
dissipate energy.

Optimisation task (`make_task`)
-------------------------------
Cost: the mean over x_1..x_N and the 16 joints of the squared joint
deviation from ``Q_REF`` in units of (0.01 rad)², i.e. 10⁴ · mean (q − q_ref)²
[rad²] (how far the landing and the load push the posture away; zero during
the free fall).  Default ``w = 1 ms``: w·L_λ ≈ −1.6 at the nominal gains,
a few times the cost (0.47), so both count; with ``w = dt`` L_λ dominates and
the cost rose 0.47 → 0.63 in 5 iterations (docs/bench_optimize_node.md).
Smoothed forward-difference gradient on MuJoCo C (contacts), random starts
within ±0.05 rad and ±0.1 rad/s on the joints, the torso untouched.  Defaults
(as in ``config/spider.yaml``): 5 Adam iterations at 0.2 on 200 steps (0.8 s:
fall, landing, settling), measured in docs/bench_optimize_node.md.
"""
from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from lyap_monitor.systems import mjx_robot
from lyap_monitor.systems.base import ParamSpec, System, Task

ASSET = "spider.xml"
N_LEGS = 8
HIP_REF, KNEE_REF = 0.5, 1.0  # posture [rad]
DROP_HEIGHT = 1.0  # [m], torso centre at t = 0
JOINT_NAMES = tuple(f"{j}{k}" for k in range(N_LEGS) for j in ("hip", "knee"))
Q_REF = np.tile([HIP_REF, KNEE_REF], N_LEGS)
NQ, NV = 23, 22
COST_SCALE = 1e4  # 1 / (0.01 rad)²
ROBUSTNESS_WEIGHT = 1e-3  # w [s]
JOINT_QPOS = slice(7, NQ)  # joint angles in x [rad]
JOINT_DOF = slice(6, NV)   # joint dofs in qvel (and in each half of the tangent space)

ITERATIONS, LEARNING_RATE, HORIZON_STEPS = 5, 0.2, 200  # `lyap optimize spider` defaults (200 steps = 0.8 s)

DEFAULT_PARAMS = {"kp": np.asarray(20.0), "kd": np.asarray(1.0)}
PARAM_SPECS = {
    "kp": ParamSpec((), 0.0, 200.0, "N·m/rad", "joint stiffness, shared by all 16 joints", "gain"),
    "kd": ParamSpec((), 0.0, 8.0, "N·m·s/rad", "joint damping, shared by all 16 joints", "gain"),
}


def controller(x, params):
    """Joint torques (16,) [N·m]: PD to the fixed posture ``Q_REF``."""
    q = x[7:7 + 16]
    v = x[23 + 6:23 + 22]
    return params["kp"] * (jnp.asarray(Q_REF) - q) - params["kd"] * v


def task_cost(x0, states, params, dt):
    """Mean squared joint deviation from ``Q_REF`` [(0.01 rad)²] of ``states (N, 45)``, and metrics.

    Metrics: ``final_joint_rms`` [rad] (the last state's), ``min_height`` (the torso's lowest, m).
    """
    dev2 = (states[:, JOINT_QPOS] - jnp.asarray(Q_REF)) ** 2
    metrics = {"final_joint_rms": jnp.sqrt(jnp.mean(dev2[-1])), "min_height": jnp.min(states[:, 2])}
    return COST_SCALE * jnp.mean(dev2), metrics


def start_spread() -> np.ndarray:
    """``(2 NV,)`` half-widths: ±0.05 rad on the joint angles, ±0.1 rad/s on their velocities, torso 0."""
    spread = np.zeros(2 * NV)
    spread[JOINT_DOF] = 0.05
    spread[NV + JOINT_DOF.start:NV + JOINT_DOF.stop] = 0.1
    return spread


def make_task() -> Task:
    """The spider's `Task` (module docstring)."""
    return Task(
        cost=task_cost, description="1e4 * mean squared joint deviation from the posture q_ref over the rollout"
                                    " (in units of (0.01 rad)^2)",
        robustness_weight=ROBUSTNESS_WEIGHT, start_spread=start_spread(), gradient="fd", iterations=ITERATIONS,
        learning_rate=LEARNING_RATE, horizon_steps=HORIZON_STEPS, batch="auto", check_resolution=False,
        fd_step=0.1, gradient_differences="forward")


@functools.cache
def _models() -> mjx_robot.FixedHardware:
    """No hardware parameters: the nominal models, loaded once."""
    return mjx_robot.fixed_hardware(ASSET)


def initial_state() -> np.ndarray:
    """x0 (45,): torso at ``DROP_HEIGHT``, upright, joints at ``Q_REF``, at rest."""
    qpos = np.concatenate([[0.0, 0.0, DROP_HEIGHT, 1.0, 0.0, 0.0, 0.0], Q_REF])
    return np.concatenate([qpos, np.zeros(22)])


def make() -> System:
    """The spider `System` (see the module docstring)."""
    return mjx_robot.build_robot(
        name="spider",
        summary="8-legged spider (16 hinges + free base) dropped from 1 m, joint PD, dt=4 ms",
        mj_model=_models().mj_model, joint_names=JOINT_NAMES, base_body="torso", substeps=1, has_clock=False,
        controller=controller, mj_model_for=_models().mj_model_for, mjx_model_for=_models().mjx_model_for,
        x0=initial_state(), params=DEFAULT_PARAMS, param_specs=PARAM_SPECS, default_steps=500,
        task=make_task())
