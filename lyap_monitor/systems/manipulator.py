"""Planar 2-link manipulator under joint PD + Cartesian stiffness (the paper's arm).

Model (``assets/manipulator.xml``)
----------------------------------
Two hinges q1, q2 about +z in the x-y plane, gravity 9.81 m/s² along −y.
Link lengths L = (L1, L2) [m]; point masses m = (m1, m2) [kg] at the link
ends.  The links are massless; each point mass carries a small regularising
inertia ``m · (0.01 m)²`` on its diagonal (a sphere of gyration radius 1 cm),
because MuJoCo needs positive body inertia.  No contacts, no joint limits,
no torque limits (motors with ``ctrllimited="false"``): the arm studies the
controller, not saturation.  Euler integration, timestep 1e-3 s, one
timestep per control period, so dt = 1e-3 s per step; default horizon 2000
steps = 2 s.  Initial state x0: q = (0, 0) (arm stretched along +x), v = 0.

Controller (per control period, zero-order hold)
------------------------------------------------
    u = −Kp ⊙ (q − q_ref) − Kd ⊙ q̇ − J(q)ᵀ (Kc ⊙ (x_ee(q) − x_ref))   [N·m]

with x_ref = (0.7, 0.7) m.  The paper writes the Cartesian term with a +
under its sign convention for the error; here every term is written so that a
positive gain is stabilising.  x_ee and J are the analytic forward kinematics
of the current L.  q_ref is the analytic inverse kinematics of x_ref for the
current L (recomputed inside the step, so it stays consistent when lengths
are optimised), on the branch q2 = +arccos(·) ≥ 0 (elbow to the right of the
line from the base to the target); an unreachable target is clipped to the
stretched/folded arm.  Gravity is not compensated.

Hardware parameters
-------------------
``L`` and ``m`` act on the mjx.Model through `apply_hardware`, which writes
every field they change (see its docstring); `compile_model` builds the same
model with MuJoCo's compiler (used for ``mj_model_for`` and in the tests).

State x = (q1, q2, q̇1, q̇2); tangent_dim = 4.

Optimisation task (`TASK`)
--------------------------
Cost: time-averaged squared end-effector distance to x_ref,
``mean_{s,i=1..N} |x_ee(q_i) − x_ref|²`` [m²], with the current link lengths.
Default ``w = dt = 1e-3`` s: the loss adds L_λ per step, the unit of the
paper's Table.  Over the gains alone (the optimizer node) ``w = 0.03`` s: with
1e-3 the cost decides every step and L_λ rises
(docs/design.md#the-optimizer-nodes-defaults).  Random starts: q and q̇
uniform within ±1 rad, ±1 rad/s.
"""
from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from lyap_monitor import _mjx
from lyap_monitor.systems import mjx_robot
from lyap_monitor.systems.base import ParamSpec, System, Task

if TYPE_CHECKING:
    from mujoco import mjx

X_REF = (0.7, 0.7)  # Cartesian target [m]
GYRATION_RADIUS = 0.01  # [m], regularising inertia m r² of each point mass
ASSET = "manipulator.xml"

DEFAULT_PARAMS = {
    "L": np.array([1.0, 1.0]),
    "m": np.array([0.5, 0.5]),
    "Kp": np.array([20.0, 20.0]),
    "Kd": np.array([5.0, 5.0]),
    "Kc": np.array([1.0, 1.0]),
}

PARAM_SPECS = {
    "L": ParamSpec((2,), 0.1, 3.0, "m", "link lengths L1, L2", "hardware"),
    "m": ParamSpec((2,), 0.01, 20.0, "kg", "point masses at the link ends m1, m2", "hardware"),
    "Kp": ParamSpec((2,), 0.0, 1000.0, "N·m/rad", "joint stiffness gains", "gain"),
    "Kd": ParamSpec((2,), 0.0, 200.0, "N·m·s/rad", "joint damping gains", "gain"),
    "Kc": ParamSpec((2,), 0.0, 1000.0, "N/m", "Cartesian stiffness gains (x, y)", "gain"),
}

# Fields of mjx.Model that MuJoCo's compiler derives from L and m but that MJX
# never reads for this model (they only enter constraint rows, muscle
# actuators or statistics; the arm has no constraints).  `apply_hardware`
# leaves them at their nominal values; test/test_robots.py checks that every
# other field equals the compiled model's.
UNUSED_DERIVED_FIELDS = ("body_invweight0", "dof_invweight0", "dof_M0", "actuator_acc0", "stat")


def end_effector(q, L):
    """End-effector position (..., 2) [m] of joint angles ``q (..., 2)`` [rad], link lengths ``L (2,)``.

    ``(L1 cos q1 + L2 cos(q1+q2), L1 sin q1 + L2 sin(q1+q2))`` in the arm's
    x-y plane (hinges about +z, q = 0 along +x, site ``ee`` at the end of link 2).
    """
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    return jnp.stack([L[0] * jnp.cos(q1) + L[1] * jnp.cos(q12),
                      L[0] * jnp.sin(q1) + L[1] * jnp.sin(q12)], axis=-1)


def forward_kinematics(q, L):
    """End-effector position (2,) [m] and its Jacobian (2, 2) [m/rad]."""
    c1, s1 = jnp.cos(q[0]), jnp.sin(q[0])
    c12, s12 = jnp.cos(q[0] + q[1]), jnp.sin(q[0] + q[1])
    jac = jnp.array([[-L[0] * s1 - L[1] * s12, -L[1] * s12],
                     [L[0] * c1 + L[1] * c12, L[1] * c12]])
    return end_effector(q, L), jac


def inverse_kinematics(target, L):
    """Joint angles (2,) [rad] reaching ``target`` (2,) [m], branch q2 ≥ 0."""
    r2 = target @ target
    cos_q2 = (r2 - L[0] ** 2 - L[1] ** 2) / (2.0 * L[0] * L[1])
    q2 = jnp.arccos(jnp.clip(cos_q2, -1.0 + 1e-12, 1.0 - 1e-12))
    q1 = jnp.arctan2(target[1], target[0]) - jnp.arctan2(L[1] * jnp.sin(q2), L[0] + L[1] * jnp.cos(q2))
    return jnp.stack([q1, q2])


def controller(x, params):
    """Joint torques (2,) [N·m] of the module docstring's control law."""
    q, v = x[:2], x[2:4]
    L = params["L"]
    target = jnp.asarray(X_REF)
    q_ref = inverse_kinematics(target, L)
    x_ee, jac = forward_kinematics(q, L)
    return (-params["Kp"] * (q - q_ref) - params["Kd"] * v
            - jac.T @ (params["Kc"] * (x_ee - target)))


def task_cost(x0, states, params, dt):
    """``(mean squared distance to X_REF [m²], {"final_error": last distance [m]})`` of ``states (N, 4)``."""
    err2 = jnp.sum((end_effector(states[:, :2], params["L"]) - jnp.asarray(X_REF)) ** 2, axis=1)
    return jnp.mean(err2), {"final_error": jnp.sqrt(err2[-1])}


TASK = Task(
    cost=task_cost,
    description=f"time-averaged squared end-effector distance to x_ref=({X_REF[0]:g}, {X_REF[1]:g}) m [m^2]",
    robustness_weight=1e-3, start_spread=np.ones(4), gradient="reverse", iterations=30, learning_rate=0.2,
    gains_robustness_weight=0.03)


@functools.cache
def _nominal_mj_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(mjx_robot.asset_path(ASSET))


@functools.cache
def _nominal_mjx_model() -> mjx.Model:
    with jax.ensure_compile_time_eval():  # concrete arrays even if first called under a trace
        return _mjx.load().put_model(_nominal_mj_model())


def compile_model(params) -> mujoco.MjModel:
    """The arm compiled by MuJoCo from the MJCF with ``params["L"]``, ``params["m"]`` set."""
    L = np.asarray(params["L"], np.float64)
    m = np.asarray(params["m"], np.float64)
    spec = mujoco.MjSpec.from_file(mjx_robot.asset_path(ASSET))
    spec.body("link2").pos = [L[0], 0.0, 0.0]
    for i, name in enumerate(("link1", "link2")):
        body = spec.body(name)
        body.ipos = [L[i], 0.0, 0.0]
        body.mass = m[i]
        body.inertia = [m[i] * GYRATION_RADIUS ** 2] * 3
        geom = spec.geom(name)
        geom.pos = [L[i] / 2, 0.0, 0.0]
        geom.size = [geom.size[0], L[i] / 2, 0.0]
    spec.site("ee").pos = [L[1], 0.0, 0.0]
    return spec.compile()


def apply_hardware(model: mjx.Model, L, m) -> mjx.Model:
    """The arm's mjx.Model with link lengths ``L`` (2,) [m] and masses ``m`` (2,) [kg].

    Traceable JAX (L, m may be tracers).  Writes every field the compiler
    derives from them and MJX reads: ``body_pos`` (link2 origin at L1),
    ``body_ipos`` (point masses at the link ends), ``body_mass``,
    ``body_inertia`` (m r²), ``body_subtreemass``, ``geom_pos``/``geom_size``
    (capsule centre and half-length L/2), ``geom_rbound``, ``geom_aabb`` and
    ``site_pos`` (end-effector site).  Fields in `UNUSED_DERIVED_FIELDS` are
    left nominal.  Body indices: 0 world, 1 link1, 2 link2.
    """
    L = jnp.asarray(L)
    m = jnp.asarray(m)
    zeros = jnp.zeros_like(L)
    link_axis = jnp.stack([L, zeros, zeros], axis=1)  # (2, 3)
    radius = model.geom_size[:, 0]
    half = L / 2
    return model.replace(
        body_pos=model.body_pos.at[2].set(link_axis[0]),
        body_ipos=model.body_ipos.at[1:3].set(link_axis),
        body_mass=model.body_mass.at[1:3].set(m),
        body_inertia=model.body_inertia.at[1:3].set(jnp.outer(m * GYRATION_RADIUS ** 2, jnp.ones(3))),
        body_subtreemass=jnp.stack([m[0] + m[1], m[0] + m[1], m[1]]),
        geom_pos=model.geom_pos.at[:, 0].set(half),
        geom_size=model.geom_size.at[:, 1].set(half),
        geom_rbound=radius + half,
        geom_aabb=model.geom_aabb.at[:, 3:].set(jnp.stack([radius, radius, radius + half], axis=1)),
        site_pos=model.site_pos.at[0].set(link_axis[1]),
    )


def mjx_model_for(params) -> mjx.Model:
    """`apply_hardware` on the nominal mjx.Model with ``params["L"]``, ``params["m"]``."""
    return apply_hardware(_nominal_mjx_model(), params["L"], params["m"])


def make() -> System:
    """The manipulator `System` (see the module docstring)."""
    mj_model = _nominal_mj_model()
    return mjx_robot.build_robot(
        name="manipulator",
        summary="planar 2-link arm, joint PD + Cartesian stiffness to (0.7, 0.7) m, dt=1e-3 s",
        mj_model=mj_model, joint_names=("q1", "q2"), base_body=None, substeps=1, has_clock=False,
        controller=controller, mj_model_for=compile_model, mjx_model_for=mjx_model_for,
        x0=np.zeros(4), params=DEFAULT_PARAMS, param_specs=PARAM_SPECS, default_steps=2000, task=TASK)
