"""The fd backend's batched rollouts (lyap_monitor.fd_rollout, lyap_monitor.tangent_numpy) against MuJoCo's
own functions: mj_integratePos / mj_differentiatePos, and mjd_transitionFD for a one-step period."""
import subprocess
import sys

import mujoco
import numpy as np
import pytest

import lyap_monitor  # noqa: F401  (float64)
from lyap_monitor import fd_rollout, jacobians, systems, tangent_numpy
from lyap_monitor.systems.mjx_robot import TangentLayout

# A free base, a ball joint, a hinge and a slide; the hinge's motor is ctrl-limited to [-1, 1].
CHAIN_XML = """
<mujoco>
  <option timestep="0.002"/>
  <worldbody>
    <geom type="plane" size="5 5 .1"/>
    <body pos="0 0 0.3">
      <freejoint/>
      <geom type="box" size=".1 .05 .03"/>
      <body pos=".1 0 0">
        <joint name="ball" type="ball" damping="0.1"/>
        <geom type="capsule" fromto="0 0 0 .2 0 0" size=".02"/>
        <body pos=".2 0 0">
          <joint name="hinge" axis="0 1 0" damping="0.1"/>
          <geom type="capsule" fromto="0 0 0 .2 0 0" size=".02"/>
          <body pos=".2 0 0">
            <joint name="slide" type="slide" axis="1 0 0" damping="1"/>
            <geom type="sphere" size=".03"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="hinge" ctrlrange="-1 1" ctrllimited="true"/>
    <motor joint="slide" gear="2"/>
  </actuator>
</mujoco>
"""


@pytest.fixture(scope="module")
def chain():
    model = mujoco.MjModel.from_xml_string(CHAIN_XML)
    return model, TangentLayout.from_model(model, has_clock=False)


def _random_qpos(model, rng, n):
    qpos = np.tile(model.qpos0, (n, 1)) + 0.3 * rng.normal(size=(n, model.nq))
    for qa in (3, 7):  # the free joint's and the ball joint's quaternions
        qpos[:, qa:qa + 4] /= np.linalg.norm(qpos[:, qa:qa + 4], axis=1, keepdims=True)
    return qpos


def test_numpy_tangent_ops_equal_mujoco(chain):
    """Batched ⊕ and ⊖ equal mj_integratePos / mj_differentiatePos row by row, rotations beyond π and
    zero steps included."""
    model, layout = chain
    index = tangent_numpy.qpos_index(layout)
    rng = np.random.default_rng(1)
    qpos = _random_qpos(model, rng, 12)
    dq = rng.normal(size=(12, model.nv)) * np.r_[0.0, 0.01, 0.5, 2.5, 4.0, [1.0] * 7][:, None]
    out = tangent_numpy.integrate_pos(index, qpos, dq)
    back = tangent_numpy.differentiate_pos(index, out, qpos)
    for i in range(12):
        ref = qpos[i].copy()
        mujoco.mj_integratePos(model, ref, dq[i], 1.0)
        np.testing.assert_allclose(out[i], ref, atol=1e-14)
        ref_dq = np.empty(model.nv)
        mujoco.mj_differentiatePos(model, ref_dq, 1.0, qpos[i], out[i])
        np.testing.assert_allclose(back[i], ref_dq, atol=1e-12)
    small = np.abs(dq).max(axis=1) < 0.5  # rotations below π come back as they went
    np.testing.assert_allclose(back[small], dq[small], atol=1e-12)


def _mjd(model, x, ctrl, eps, centred, nq, nv):
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:], data.ctrl[:] = x[:nq], x[nq:nq + nv], ctrl
    a = np.zeros((2 * nv + model.na,) * 2)
    b = np.zeros((2 * nv + model.na, model.nu))
    mujoco.mjd_transitionFD(model, data, eps, centred, a, b, None, None)
    return a, b


@pytest.mark.parametrize("centred", [True, False])
def test_one_step_period_equals_mjd_transition_fd(chain, centred):
    """With one substep the period is mjd_transitionFD's step: M = A and N = B, at a control inside its
    range, on its limits (one-sided there, as MuJoCo's) and beyond them (clamped: no derivative).
    Contacts (deep in some of these random states) amplify rounding: measured worst 6e-8 (M), 1e-8 (N)."""
    model, layout = chain
    rng = np.random.default_rng(2)
    qpos = _random_qpos(model, rng, 6)
    states = np.concatenate([qpos, rng.normal(size=(6, model.nv))], axis=1)
    ctrls = np.array([[0.3, 0.1], [1.0, -0.2], [-1.0, 0.5], [1.5, 0.0], [-0.9999999, 0.2], [0.0, 3.0]])
    fd = fd_rollout.PeriodFD(layout, model.nu, 1, threads=1, eps=1e-6, centred=centred)
    plant = fd(model, states, ctrls)
    for i in range(6):
        a, b = _mjd(model, states[i], ctrls[i], 1e-6, centred, model.nq, model.nv)
        np.testing.assert_allclose(plant.m[i], a, rtol=0, atol=1e-6 * np.abs(a).max())
        np.testing.assert_allclose(plant.n_u[i], b, rtol=0, atol=1e-6 * np.abs(b).max())
    assert np.all(plant.n_u[3][:, 0] == 0.0)  # beyond the limit the clamped control does nothing
    fd.close()
    fd.close()
    with pytest.raises(RuntimeError, match="after close"):
        fd(model, states, ctrls)


def test_any_subset_of_states_gives_the_rows_of_the_whole_block():
    """The monitor may differentiate a random subset of a block: each state's Jacobian is the same
    whatever else is in the call (and whatever calls came before it)."""
    quad = systems.get("quadruped")
    states = jacobians.c_trajectory(quad, quad.params, 40)[10:]
    whole = jacobians.make_jacobian_fn(quad, "fd", centred=False, threads=2)
    full = whole(states, quad.params).jacobians
    for idx in ([0], [3, 17, 29], list(range(1, 30, 2))):
        part = whole(states[idx], quad.params).jacobians
        np.testing.assert_allclose(part, full[idx], rtol=0, atol=1e-12 * np.abs(full).max())
    # the rollouts' arrays are kept across calls: a larger call after smaller ones, then the first again
    twice = whole(np.concatenate([states, states]), quad.params).jacobians
    np.testing.assert_allclose(twice, np.concatenate([full, full]), rtol=0, atol=1e-12 * np.abs(full).max())
    np.testing.assert_array_equal(whole(states, quad.params).jacobians, full)
    whole.close()


EXIT_SCRIPT = """
import numpy as np
import lyap_monitor
from lyap_monitor import jacobians, systems
s = systems.get("spider")
fn = jacobians.make_jacobian_fn(s, "fd", threads=3)
assert fn(np.repeat(s.x0[None], 4, 0), s.params).finite.all()
if {close}:
    fn.close()
print("done", flush=True)
"""


@pytest.mark.parametrize("close", [True, False])
def test_a_process_with_a_thread_pool_exits_cleanly(close):
    """The MuJoCo C pool, closed or left to the interpreter's teardown, ends with status 0 and nothing on
    stderr (no 'terminate called ...')."""
    proc = subprocess.run([sys.executable, "-c", EXIT_SCRIPT.format(close=close)], capture_output=True,
                          text=True, timeout=300)
    assert (proc.returncode, proc.stdout, proc.stderr) == (0, "done\n", "")
