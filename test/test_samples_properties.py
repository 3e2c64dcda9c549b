"""SampleStream: message fields -> blocks of states (exact rules and hypothesis properties)."""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lyap_monitor import message_fields, samples

# Fixed base: two hinges.  Floating base: free joint + two hinges + clock entry.
FIXED_XML = """
<mujoco><worldbody>
  <body name="l1"><joint name="q1" type="hinge" axis="0 1 0"/><geom type="capsule" size=".02" fromto="0 0 0 0 0 -.3"/>
    <body name="l2" pos="0 0 -.3"><joint name="q2" type="hinge" axis="0 1 0"/>
      <geom type="capsule" size=".02" fromto="0 0 0 0 0 -.3"/></body></body>
</worldbody></mujoco>"""
FLOATING_XML = """
<mujoco><worldbody>
  <body name="torso" pos="0 0 1"><freejoint name="root"/><geom type="box" size=".2 .1 .05"/>
    <body name="a" pos=".2 0 0"><joint name="hip_a" type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0 0 -.3" size=".02"/></body>
    <body name="b" pos="-.2 0 0"><joint name="hip_b" type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0 0 -.3" size=".02"/></body></body>
</worldbody></mujoco>"""
DT = 1e-3
DT_NS = 1_000_000


def _layout(xml, joints, base):
    model = mujoco.MjModel.from_xml_string(xml)
    extra = 1 if base else 0
    return message_fields.layout_from_model(model, joints, base_body=base,
                                         state_dim=model.nq + model.nv + extra)


FIXED = _layout(FIXED_XML, ("q1", "q2"), None)
FLOATING = _layout(FLOATING_XML, ("hip_a", "hip_b"), "torso")


def fixed_states(n, seed=0):
    return np.random.default_rng(seed).normal(size=(n, FIXED.state_dim))


def send_fixed(stream, x, k, order=(0, 1)):
    """Publish state ``x`` at stamp ``k`` steps, joint names in ``order``."""
    pos, vel = message_fields.joint_fields(x, FIXED)
    names = [FIXED.joint_names[i] for i in order]
    return stream.add_joint_state(*divmod(k * DT_NS, 10**9), names, pos[list(order)].tolist(),
                                  vel[list(order)].tolist())


def run_fixed(stream, states, bad=None):
    """Feed ``states`` at stamps 0, 1, …; ``bad[i]`` is a list of bad (names, pos, vel) sent before state i."""
    blocks = []
    for k, x in enumerate(states):
        for names, pos, vel in (bad or {}).get(k, []):
            assert stream.add_joint_state(*divmod(k * DT_NS, 10**9), names, pos, vel) is None
        block = send_fixed(stream, x, k, order=(1, 0) if k % 3 == 0 else (0, 1))
        if block is not None:
            blocks.append(block)
    return blocks


def test_blocks_hold_the_states_exactly_in_order_after_the_transient():
    states = fixed_states(23)
    stream = samples.SampleStream(FIXED, dt=DT, hop=5, transient=3)
    blocks = run_fixed(stream, states)
    assert len(blocks) == 4
    np.testing.assert_array_equal(np.concatenate([b.states for b in blocks]), states[3:23])
    assert [b.generation for b in blocks] == [0] * 4
    np.testing.assert_array_equal(blocks[0].stamps, np.arange(3, 8) * DT_NS)
    c = stream.counters()
    assert (c["received"], c["skipped_transient"], c["accepted"], c["filling"]) == (23, 3, 20, 0)


@pytest.mark.parametrize("stamp, reason", [(9, "stamp_backwards"), (10, "stamp_repeat"),
                                           (12, "stamp_gap"), (10.4, "stamp_early")])
def test_stamp_faults_restart_with_reason_and_skip_the_transient(stamp, reason):
    stream = samples.SampleStream(FIXED, dt=DT, hop=4, transient=2)
    states = fixed_states(20, seed=1)
    for k in range(11):
        send_fixed(stream, states[k], k)
    assert stream.counters()["filling"] == 1  # 2 skipped, 8 in two blocks, 1 filling
    pos, vel = message_fields.joint_fields(states[11], FIXED)
    ns = int(round(stamp * DT_NS))
    assert stream.add_joint_state(ns // 10**9, ns % 10**9, ["q1", "q2"], pos, vel) is None
    c = stream.counters()
    assert c[f"restart_{reason}"] == 1 and sum(v for k, v in c.items() if k.startswith("restart_")) == 1
    assert c["generation"] == 1 and c["discarded_partial"] == 1 and c["skipped_transient"] == 3
    # the new run continues from the faulty stamp: 1 more skipped, then blocks of generation 1
    blocks = [b for k in range(12, 18) if (b := send_fixed(stream, states[k], stamp + k - 11)) is not None]
    assert len(blocks) == 1 and blocks[0].generation == 1
    np.testing.assert_array_equal(blocks[0].states, states[13:17])


def test_gap_within_max_gap_periods_is_bridged():
    stream = samples.SampleStream(FIXED, dt=DT, hop=3, max_gap_periods=3.5)
    states = fixed_states(4)
    for k, x in zip((0, 1, 4), states):  # a gap of 3 periods
        block = send_fixed(stream, x, k)
    assert block is not None and stream.counters()["restart_stamp_gap"] == 0
    send_fixed(stream, states[3], 8)  # 4 periods > 3.5
    assert stream.counters()["restart_stamp_gap"] == 1


def test_consumer_restart_counts_backlog():
    stream = samples.SampleStream(FIXED, dt=DT, hop=2)
    send_fixed(stream, fixed_states(1)[0], 0)
    stream.restart("backlog")
    c = stream.counters()
    assert (c["restart_backlog"], c["generation"], c["discarded_partial"], c["filling"]) == (1, 1, 1, 0)


def test_empty_and_velocity_free_messages_are_rejected():
    stream = samples.SampleStream(FIXED, dt=DT, hop=2)
    assert stream.add_joint_state(0, 0, [], [], []) is None
    assert stream.add_joint_state(0, 0, ["q1", "q2"], [0.1, 0.2], []) is None
    assert stream.add_joint_state(0, 0, ["q1", "q2", "q3"], [0, 0, 0], [0, 0, 0]) is None
    c = stream.counters()
    assert (c["rejected_empty"], c["rejected_no_velocity"], c["rejected_names"]) == (1, 1, 1)
    assert stream.last_rejected_names == ("q1", "q2", "q3")


def test_constructor_rejects_bad_settings():
    with pytest.raises(ValueError, match="max_gap_periods"):
        samples.SampleStream(FIXED, dt=DT, hop=2, max_gap_periods=1.0)


# --- properties --------------------------------------------------------------

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
names_pool = st.sampled_from(["q1", "q2", "q3", "", "q1 "])
bad_message = st.tuples(st.lists(names_pool, max_size=4), st.lists(floats, max_size=4),
                        st.lists(floats, max_size=4))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.integers(0, 19), st.lists(bad_message, min_size=1, max_size=3), max_size=8))
def test_interleaved_garbage_never_changes_the_blocks(bad):
    """Any message is either rejected (counted, nothing else changes) or decoded exactly."""
    states = fixed_states(20, seed=2)
    reference = run_fixed(samples.SampleStream(FIXED, dt=DT, hop=4, transient=2), states)
    # keep only messages that must be rejected: a valid one at the same stamp would restart
    def valid(names, pos, vel):
        return (sorted(names) == ["q1", "q2"] and len(pos) == len(vel) == 2
                and all(math.isfinite(v) for v in pos + vel))
    bad = {k: [m for m in msgs if not valid(*m)] for k, msgs in bad.items()}
    stream = samples.SampleStream(FIXED, dt=DT, hop=4, transient=2)
    blocks = run_fixed(stream, states, bad)
    assert len(blocks) == len(reference) == 4
    for got, want in zip(blocks, reference):
        np.testing.assert_array_equal(got.states, want.states)
        assert np.isfinite(got.states).all()
    c = stream.counters()
    n_bad = sum(len(m) for m in bad.values())
    rejected = sum(c[f"rejected_{r}"] for r in samples.JOINT_REJECT_REASONS)
    assert rejected == n_bad and c["received"] == 20 + n_bad
    assert c["generation"] == 0


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.booleans(), st.booleans()), min_size=1, max_size=40))
def test_floating_base_blocks_only_hold_matched_states(events):
    """JointState and Odometry halves in any order: blocks hold exactly the fully matched states."""
    rng = np.random.default_rng(5)
    stream = samples.SampleStream(FLOATING, dt=DT, hop=1, max_gap_periods=1e6, pending=4)
    truth = {}
    got = []
    for k, (jitter, send_js, send_odom) in enumerate(events):
        x = rng.normal(size=FLOATING.state_dim)
        q = rng.normal(size=4)
        x[3:7] = q / np.linalg.norm(q)
        stamp = (k * 10 + jitter) * DT_NS  # strictly increasing per k
        x[-1] = stamp * 1e-9
        truth[stamp] = x
        sec, ns = divmod(stamp, 10**9)
        pos, vel = message_fields.joint_fields(x, FLOATING)
        p, o, lin, ang = message_fields.odometry_fields(x, FLOATING)
        calls = []
        if send_js:
            calls.append(lambda: stream.add_joint_state(sec, ns, ["hip_b", "hip_a"], pos[::-1], vel[::-1]))
        if send_odom:
            calls.append(lambda: stream.add_odometry(sec, ns, p, o, lin, ang))
        for call in (calls[::-1] if jitter % 2 else calls):  # odometry first for odd jitter
            if (block := call()) is not None:
                got.append(block)
    matched = [s for s, (j, a, b) in zip(truth, events) if a and b]
    assert [int(b.stamps[0]) for b in got] == matched
    for b in got:
        np.testing.assert_allclose(b.states[0], truth[int(b.stamps[0])], rtol=1e-12, atol=1e-12)
    c = stream.counters()
    js_only = sum(1 for _, a, b in events if a and not b)
    odom_only = sum(1 for _, a, b in events if b and not a)
    assert c["rejected_unmatched"] + c["pending_joint_states"] == js_only
    assert c["odom_unmatched"] + c["pending_odometry"] == odom_only
    assert c["pending_joint_states"] <= 4 and c["pending_odometry"] <= 4


@settings(max_examples=200, deadline=None)
@given(bad_message)
def test_decoder_output_is_finite_exact_or_untouched(message):
    """decode either returns a documented reason and leaves ``out`` untouched, or writes the exact values."""
    names, pos, vel = message
    out = np.full(FIXED.state_dim, 7.0)
    reason = message_fields.JointStateDecoder(FIXED).decode(names, pos, vel, out)
    if reason is None:
        assert np.isfinite(out).all()
        order = [names.index(n) for n in FIXED.joint_names]
        np.testing.assert_array_equal(out[FIXED.qpos_index], np.asarray(pos)[order])
        np.testing.assert_array_equal(out[FIXED.nq + FIXED.qvel_index], np.asarray(vel)[order])
    else:
        assert reason in ("names", "length", "no_velocity", "non_finite")
        np.testing.assert_array_equal(out, 7.0)
