"""An independent reference for robot spectra, written only with MuJoCo C calls and numpy.

It shares no code with ``lyap_monitor``: the closed loop is stepped with
``mj_step`` (ctrl computed by the caller's ``ctrl_fn`` at the period's start and
held for ``substeps`` timesteps, solver warm start zeroed at each period's
start), the tangent Jacobian of one period is a centred finite difference in
the coordinates of ``mj_integratePos`` / ``mj_differentiatePos`` (position
tangent nv, velocity nv, activation na), and the spectrum is the QR (Benettin)
method.  A controller with its own state (an integrator, a previous action) is
the `augmented_*` pair: the state gains ``c`` and the tangent ``dc``.  Tests compare
the package's numbers against these.
"""
from __future__ import annotations

import functools
import pathlib

import mujoco
import numpy as np


def period(model, data, qpos, qvel, act, ctrl, substeps):
    """``(qpos, qvel, act)`` after one control period from the given state with ``ctrl`` held."""
    data.qpos[:], data.qvel[:] = qpos, qvel
    if model.na:
        data.act[:] = act
    data.qacc_warmstart[:] = 0.0
    data.ctrl[:] = ctrl
    for _ in range(substeps):
        mujoco.mj_step(model, data)
    return data.qpos.copy(), data.qvel.copy(), data.act.copy()


def rollout(model, qpos0, qvel0, act0, ctrl_fn, substeps, n):
    """States ``(qpos, qvel, act)`` of ``n`` periods (the first is the start), lists of arrays."""
    data = mujoco.MjData(model)
    out = []
    qpos, qvel, act = np.array(qpos0, float), np.array(qvel0, float), np.array(act0, float)
    for i in range(n):
        out.append((qpos, qvel, act))
        qpos, qvel, act = period(model, data, qpos, qvel, act, ctrl_fn(qpos, qvel, i), substeps)
    return out


def jacobian(model, data, state, ctrl_fn, i, substeps, eps=1e-6):
    """Centred-FD tangent Jacobian ``(2nv+na, 2nv+na)`` of one period at ``state``.

    ``ctrl_fn(qpos, qvel, i)`` is evaluated at every perturbed state, so a
    state feedback is differentiated with the plant.
    """
    qpos, qvel, act = state
    nv, na = model.nv, model.na
    d = 2 * nv + na

    def phi(delta):
        qp = qpos.copy()
        mujoco.mj_integratePos(model, qp, delta[:nv], 1.0)
        qv = qvel + delta[nv:2 * nv]
        ac = act + delta[2 * nv:]
        return period(model, data, qp, qv, ac, ctrl_fn(qp, qv, i), substeps)

    return centred_columns(model, phi, d, eps)


def centred_columns(model, phi, d, eps):
    """``(d, d)`` centred differences of ``phi(delta) -> (qpos, *euclidean parts)`` in tangent coordinates:
    qpos by ``mj_differentiatePos``, every other part by subtraction, concatenated in order."""
    jac = np.empty((d, d))
    for k in range(d):
        e = np.zeros(d)
        e[k] = eps
        plus, minus = phi(e), phi(-e)
        dq = np.empty(model.nv)
        mujoco.mj_differentiatePos(model, dq, 1.0, minus[0], plus[0])
        jac[:, k] = np.concatenate([dq, *(p - m for p, m in zip(plus[1:], minus[1:]))]) / (2 * eps)
    return jac


def jacobians(model, states, ctrl_fn, substeps, eps=1e-6):
    """Jacobians ``(n, d, d)`` at every state of ``states`` (as returned by `rollout`)."""
    data = mujoco.MjData(model)
    return np.stack([jacobian(model, data, s, ctrl_fn, i, substeps, eps) for i, s in enumerate(states)])


def qr_spectrum(jacs, dt, skip=0):
    """Lyapunov exponents [1/s], descending, by QR over ``jacs`` (basis carried from the first),
    averaged over the rows from ``skip`` on; and L_λ = mean log|det| / dt over the same rows."""
    d = jacs.shape[1]
    q = np.eye(d)
    logs = []
    for jac in jacs:
        q, r = np.linalg.qr(jac @ q)
        logs.append(np.log(np.abs(np.diag(r))))
    logs = np.asarray(logs)[skip:]
    lam = np.sort(logs.mean(axis=0))[::-1] / dt
    robustness = float(np.mean([np.linalg.slogdet(j)[1] for j in jacs[skip:]]) / dt)
    return lam, robustness


def augmented_rollout(model, qpos0, law, c0, substeps, n):
    """States ``(qpos, qvel, act, c)`` of ``n`` periods under ``law(qpos, qvel, c) -> (ctrl, c_next)``,
    a controller with state ``c`` evaluated at each period's start; lists of arrays."""
    data = mujoco.MjData(model)
    out = []
    qpos, qvel, act, c = np.array(qpos0, float), np.zeros(model.nv), np.zeros(model.na), np.array(c0, float)
    for _ in range(n):
        out.append((qpos, qvel, act, c))
        ctrl, c_next = law(qpos, qvel, c)
        qpos, qvel, act = period(model, data, qpos, qvel, act, ctrl, substeps)
        c = np.asarray(c_next, float)
    return out


def augmented_jacobians(model, states, law, substeps, eps=1e-6):
    """Centred-FD Jacobians ``(n, d, d)``, ``d = 2nv + na + nc``, of the closed loop with controller state
    (tangent ``(dq, dv, da, dc)``) at every state of ``states`` (from `augmented_rollout`)."""
    data = mujoco.MjData(model)
    nv, na = model.nv, model.na
    out = []
    for qpos, qvel, act, c in states:
        d = 2 * nv + na + len(c)

        def phi(delta):
            qp = qpos.copy()
            mujoco.mj_integratePos(model, qp, delta[:nv], 1.0)
            qv, ac, cc = qvel + delta[nv:2 * nv], act + delta[2 * nv:2 * nv + na], c + delta[2 * nv + na:]
            ctrl, c_next = law(qp, qv, cc)
            return (*period(model, data, qp, qv, ac, ctrl, substeps), np.asarray(c_next, float))

        out.append(centred_columns(model, phi, d, eps))
    return np.stack(out)


def manipulator_ctrl_fn(model, kp=(20.0, 20.0), kd=(5.0, 5.0), kc=(1.0, 1.0), target=(0.7, 0.7)):
    """``ctrl_fn`` of the planar 2-link arm's documented law u = −Kp(q − q_ref) − Kd q̇ − Jᵀ Kc (x_ee − x_ref).

    Written from the law, not from the package: x_ee and J come from MuJoCo's site ``ee``
    (``mj_kinematics`` + ``mj_jacSite``), q_ref by the law of cosines (elbow branch q2 ≥ 0)
    from the model's link lengths (link2's origin and the site's offset).
    """
    kp, kd, kc, target = (np.asarray(a, float) for a in (kp, kd, kc, target))
    l1, l2 = float(model.body("link2").pos[0]), float(model.site("ee").pos[0])
    q2 = np.arccos(np.clip((target @ target - l1 ** 2 - l2 ** 2) / (2 * l1 * l2), -1.0, 1.0))
    q_ref = np.array([np.arctan2(target[1], target[0]) - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2)), q2])
    scratch, site = mujoco.MjData(model), model.site("ee").id
    jacp = np.zeros((3, model.nv))

    def ctrl_fn(qpos, qvel, i):
        scratch.qpos[:] = qpos
        mujoco.mj_kinematics(model, scratch)
        mujoco.mj_comPos(model, scratch)
        mujoco.mj_jacSite(model, scratch, jacp, None, site)
        error = scratch.site_xpos[site][:2] - target
        return -kp * (qpos - q_ref) - kd * qvel - jacp[:2].T @ (kc * error)
    return ctrl_fn


# the built-in arm's MJCF (data; its nominal L = (1, 1) m, m = (0.5, 0.5) kg are the package's defaults)
MANIPULATOR_XML = pathlib.Path(__file__).resolve().parents[1] / "lyap_monitor" / "systems" / "assets" / "manipulator.xml"


@functools.lru_cache(maxsize=8)
def manipulator_logdets(xml_path=MANIPULATOR_XML, n_steps: int = 2000, start=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    """log|det| (n_steps,) [per step] of the nominal arm's centred-FD Jacobians at the first ``n_steps``
    states of its rollout from ``start`` = (q1, q2, q̇1, q̇2) [rad, rad/s] (default the arm's x0: rest at 0)."""
    model = mujoco.MjModel.from_xml_path(str(xml_path))
    ctrl_fn = manipulator_ctrl_fn(model)
    start = np.asarray(start, float)
    states = rollout(model, start[:2], start[2:], np.zeros(0), ctrl_fn, 1, n_steps)
    logdets = np.array([np.linalg.slogdet(j)[1] for j in jacobians(model, states, ctrl_fn, 1)])
    logdets.flags.writeable = False
    return logdets


def manipulator_robustness(xml_path=MANIPULATOR_XML, n_steps: int = 2000, start=(0.0, 0.0, 0.0, 0.0)) -> float:
    """L_λ [1/s] of the nominal arm over ``n_steps`` periods of 1 ms from ``start``: the mean of
    `manipulator_logdets` per second."""
    model = mujoco.MjModel.from_xml_path(str(xml_path))
    return float(np.mean(manipulator_logdets(xml_path, n_steps, tuple(start))) / model.opt.timestep)
