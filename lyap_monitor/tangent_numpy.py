"""Batched numpy twins of MuJoCo's ``mj_integratePos`` and ``mj_differentiatePos`` (unit time step).

Over any leading batch shape and for the joints of a `TangentLayout`: hinge
and slide coordinates add; a free joint's position adds in the world frame and
its quaternion (and a ball joint's) moves on the right,
``normalize(q) ⊗ exp(δθ)`` with ``δθ`` [rad] in the body frame, as
``mju_quatIntegrate`` does; the difference is ``log(conj(q_b) ⊗ q_a)`` with
the angle in (−π, π], as ``mju_subQuat``.  They agree with MuJoCo's
functions to rounding (test/test_fd_rollout.py) and let the fd backend
perturb and difference whole batches of states in a few numpy calls instead
of one MuJoCo call per state.
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np

from lyap_monitor.systems.mjx_robot import TangentLayout

_CONJUGATE = np.array([1.0, -1.0, -1.0, -1.0])  # a quaternion times this is its conjugate


@dataclasses.dataclass(frozen=True)
class QposIndex:
    """Index arrays of a joint layout: ``add_q``/``add_v`` coordinates that simply add (hinge, slide,
    free-joint position), ``quat_q`` (J, 4) qpos addresses and ``quat_v`` (J, 3) dof addresses of
    the J free- and ball-joint quaternions; ``nq``, ``nv``."""

    nq: int
    nv: int
    add_q: np.ndarray
    add_v: np.ndarray
    quat_q: np.ndarray
    quat_v: np.ndarray


@functools.cache
def qpos_index(layout: TangentLayout) -> QposIndex:
    """The `QposIndex` of ``layout`` (cached: layouts are frozen)."""
    hinge_q, hinge_v = layout.euclidean()
    free_pos_q = [qa + k for qa in layout.free_qpos for k in range(3)]
    free_pos_v = [va + k for va in layout.free_dof for k in range(3)]
    quat_q = [[qa + 3 + k for k in range(4)] for qa in layout.free_qpos] + \
             [[qa + k for k in range(4)] for qa in layout.ball_qpos]
    quat_v = [[va + 3 + k for k in range(3)] for va in layout.free_dof] + \
             [[va + k for k in range(3)] for va in layout.ball_dof]
    return QposIndex(layout.nq, layout.nv,
                     np.concatenate([hinge_q, free_pos_q]).astype(int),
                     np.concatenate([hinge_v, free_pos_v]).astype(int),
                     np.asarray(quat_q, int).reshape(-1, 4), np.asarray(quat_v, int).reshape(-1, 3))


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a ⊗ b`` of quaternions (..., 4), (w, x, y, z), broadcast."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_exp(rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) of rotation vectors (..., 3) [rad] (exact at zero angle)."""
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    # sin(θ/2)/θ = sinc(θ/2π)/2, finite at θ = 0
    return np.concatenate([np.cos(0.5 * angle), 0.5 * np.sinc(angle / (2 * np.pi)) * rotvec], axis=-1)


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) [rad] of quaternions (..., 4), angle in (−π, π] (``mju_quat2Vel``, dt 1)."""
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    angle = np.where(angle > np.pi, angle - 2.0 * np.pi, angle)
    return np.divide(angle, s, out=np.zeros_like(s), where=s > 0) * v


def quat_difference(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) [rad] from unit quaternions ``q_b`` to ``q_a`` (..., 4): ``log(conj(q_b) ⊗ q_a)``."""
    return quat_log(quat_mul(q_b * _CONJUGATE, q_a))


def integrate_pos(index: QposIndex, qpos: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """``qpos ⊕ dq``: qpos (..., nq), position tangents dq (..., nv), broadcast; a new array."""
    shape = np.broadcast_shapes(qpos.shape[:-1], dq.shape[:-1]) + (index.nq,)
    out = np.array(np.broadcast_to(qpos, shape))
    out[..., index.add_q] += dq[..., index.add_v]
    if index.quat_q.size:
        q = qpos[..., index.quat_q]
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        out[..., index.quat_q] = quat_mul(q, quat_exp(dq[..., index.quat_v]))
    return out


def differentiate_pos(index: QposIndex, qpos_a: np.ndarray, qpos_b: np.ndarray) -> np.ndarray:
    """``qpos_a ⊖ qpos_b`` (..., nv): the dq with ``qpos_b ⊕ dq = qpos_a`` (inputs (..., nq), broadcast)."""
    shape = np.broadcast_shapes(qpos_a.shape[:-1], qpos_b.shape[:-1]) + (index.nv,)
    out = np.empty(shape)
    out[..., index.add_v] = qpos_a[..., index.add_q] - qpos_b[..., index.add_q]
    if index.quat_q.size:
        qa, qb = qpos_a[..., index.quat_q], qpos_b[..., index.quat_q]
        out[..., index.quat_v] = quat_difference(qa, qb)
    return out
