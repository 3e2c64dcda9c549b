"""Serialized messages: lyap_monitor.cdr against rclpy's and rosbags' CDR, and the raw stream path against
the message-object path (the same blocks and counters, malformed payloads counted, never raised)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState

from lyap_monitor import bag, cdr, message_fields, samples
from test_samples_properties import DT, DT_NS, FIXED, FLOATING


def joint_state(stamp_ns: int, names, pos, vel, eff=(), frame: str = "") -> JointState:
    msg = JointState(name=list(names), position=[float(v) for v in pos], velocity=[float(v) for v in vel],
                     effort=[float(v) for v in eff])
    msg.header.stamp.sec, msg.header.stamp.nanosec = message_fields.ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame
    return msg


def odometry(stamp_ns: int, base, frame: str = "odom", child: str = "torso") -> Odometry:
    msg = Odometry()
    msg.header.stamp.sec, msg.header.stamp.nanosec = message_fields.ns_to_stamp(stamp_ns)
    msg.header.frame_id, msg.child_frame_id = frame, child
    p, o, t = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = map(float, base[:7])
    t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z = map(float, base[7:])
    msg.pose.covariance = np.arange(36, dtype=float)
    msg.twist.covariance = -np.arange(36, dtype=float)
    return msg


def rosbags_joint_state(stamp_ns, names, pos, vel, eff, frame, little_endian: bool) -> bytes:
    msg = bag.joint_state_message(stamp_ns, names, pos, vel, eff)
    msg.header.frame_id = frame
    return bytes(bag.TYPESTORE.serialize_cdr(msg, bag.JOINT_STATE, little_endian=little_endian))


# --- the decoder ----------------------------------------------------------------

@pytest.mark.parametrize("frame", ["", "a", "ab", "abc", "abcd", "abcde", "map_frame_7"])  # every padding
@pytest.mark.parametrize("lengths", [(3, 3, 3), (3, 3, 0), (3, 0, 3), (0, 0, 0), (2, 3, 1)])
def test_joint_state_fields_equal_the_message_from_rclpy_and_rosbags_either_byte_order(frame, lengths):
    rng = np.random.default_rng(len(frame) + 10 * sum(lengths))
    names = ["j", "joint_two", "knee"][:max(lengths)]
    pos, vel, eff = (rng.normal(size=n) for n in lengths)
    stamp = 1_234_567_890_123
    payloads = [serialize_message(joint_state(stamp, names, pos, vel, eff, frame))]
    payloads += [rosbags_joint_state(stamp, names, pos, vel, eff, frame, le) for le in (True, False)]
    for payload in payloads:
        sec, nanosec, got_names, *arrays = cdr.JointStateReader().read(payload)
        assert message_fields.stamp_to_ns(sec, nanosec) == stamp
        assert got_names == tuple(names)
        for got, want in zip(arrays, (pos, vel, eff)):
            np.testing.assert_array_equal(got, want)


def test_odometry_fields_equal_the_message_either_byte_order():
    base = [1.5, -2.25, 0.125, 0.1, -0.2, 0.3, 0.9, 4.0, 5.0, 6.0, -7.0, -8.0, -9.0]
    for child in ("", "b", "torso", "base_link"):
        msg = odometry(5_000_000_007, base, child=child)
        payloads = [serialize_message(msg)]
        payloads += [bytes(bag.TYPESTORE.serialize_cdr(
            bag.odometry_message(5_000_000_007, child, base[:3], base[3:7], base[7:10], base[10:]),
            bag.ODOMETRY, little_endian=le)) for le in (True, False)]
        for payload in payloads:
            sec, nanosec, got = cdr.odometry(payload)
            assert (sec, nanosec) == (5, 7) and list(got) == base


def test_every_truncation_and_foreign_encoding_is_none():
    js = rosbags_joint_state(10**9, ["a", "bc"], [1.0, 2.0], [3.0, 4.0], [5.0], "f", True)
    od = bytes(bag.TYPESTORE.serialize_cdr(bag.odometry_message(10**9, "base", [0, 0, 0], [0, 0, 0, 1],
                                                                 [0, 0, 0], [0, 0, 0]), bag.ODOMETRY))
    reader = cdr.JointStateReader()
    assert reader.read(js) is not None and cdr.odometry(od) is not None
    for n in range(len(js)):
        assert reader.read(js[:n]) is None, n
    for n in range(len(od)):
        assert cdr.odometry(od[:n]) is None, n
    for header in (b"\x00\x02\x00\x00", b"\x00\x03\x00\x00", b"\x01\x01\x00\x00"):  # PL_CDR, others
        assert reader.read(header + js[4:]) is None and cdr.odometry(header + od[4:]) is None


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200), st.integers(0, 120))
def test_corrupted_payloads_never_raise(noise, at):
    """Any bytes, or a valid payload with bytes overwritten: a tuple of fields or None, never an exception."""
    js = rosbags_joint_state(10**9, ["a", "bc"], [1.0, 2.0], [3.0, 4.0], [], "f", True)
    od = serialize_message(odometry(10**9, [0] * 6 + [1] + [0] * 6))
    reader = cdr.JointStateReader()
    for payload in (noise, b"\x00\x01\x00\x00" + noise, js[:at] + noise + js[at + len(noise):]):
        fields = reader.read(payload)
        assert fields is None or (len(fields) == 6 and isinstance(fields[2], tuple))
    for payload in (noise, b"\x00\x01\x00\x00" + noise, od[:at] + noise + od[at + len(noise):]):
        got = cdr.odometry(payload)
        assert got is None or len(got[2]) == 13


def test_a_repeated_name_list_is_recognised_by_its_bytes():
    reader = cdr.JointStateReader()
    first = reader.read(serialize_message(joint_state(0, ["q1", "q2"], [1, 2], [3, 4])))
    again = reader.read(serialize_message(joint_state(DT_NS, ["q1", "q2"], [5, 6], [7, 8], frame="other")))
    swapped = reader.read(serialize_message(joint_state(2 * DT_NS, ["q2", "q1"], [5, 6], [7, 8])))
    assert again[2] is first[2]  # the remembered tuple: no string decoded
    assert swapped[2] == ("q2", "q1")
    np.testing.assert_array_equal(again[3], [5, 6])


# --- the raw path of SampleStream = the message-object path ------------------------

def _compare(layout, events, hop=3):
    """Feed ``events`` [(kind, message or None, payload)] both ways; returns both streams' counters."""
    by_object = samples.SampleStream(layout, dt=DT, hop=hop, transient=1, pending=4)
    by_bytes = samples.SampleStream(layout, dt=DT, hop=hop, transient=1, pending=4)
    got_object, got_bytes = [], []
    for kind, msg, payload in events:
        if msg is not None:
            add = by_object.add_joint_state_message if kind == "js" else by_object.add_odometry_message
            got_object.append(add(msg))
        add = by_bytes.add_joint_state_cdr if kind == "js" else by_bytes.add_odometry_cdr
        block = add(payload)
        if msg is not None:
            got_bytes.append(block)
        else:
            assert block is None
    assert [b is None for b in got_object] == [b is None for b in got_bytes]
    for a, b in zip(got_object, got_bytes):
        if a is not None:
            assert (a.generation, a.first_ns) == (b.generation, b.first_ns)
            np.testing.assert_array_equal(a.states, b.states)
            np.testing.assert_array_equal(a.stamps, b.stamps)
    return by_object.counters(), by_bytes.counters()


finite = st.floats(-10, 10, allow_nan=False)
value = st.one_of(finite, finite, finite, st.sampled_from([math.nan, math.inf, -math.inf]))
joint_message = st.tuples(
    st.sampled_from([("q1", "q2"), ("q2", "q1"), ("q1",), ("q1", "q2", "q3"), (), ("q1", "q1")]),
    st.lists(value, max_size=3), st.lists(value, max_size=3),
    st.sampled_from([0, 1, 1, 1, 1, 2, 0.4]),  # stamp advance in periods: repeats, gaps, early
    st.integers(-1, 60))  # truncate the payload to this many bytes (-1: intact)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(joint_message, max_size=30))
def test_raw_joint_states_give_the_blocks_and_counters_of_message_objects(messages):
    """Good, invalid and truncated JointStates: the same blocks and counters, plus ``malformed`` for truncations."""
    events, k, truncated = [], 0.0, 0
    for names, pos, vel, advance, cut in messages:
        k += advance
        msg = joint_state(round(k * DT_NS), names, pos, vel)
        payload = serialize_message(msg)
        if 0 <= cut < len(payload) - 8:  # rclpy's buffer carries padding at its end
            events.append(("js", None, payload[:cut]))
            truncated += 1
        events.append(("js", msg, payload))
    by_object, by_bytes = _compare(FIXED, events)
    assert by_bytes["rejected_malformed"] == truncated
    assert by_bytes["received"] == by_object["received"] + truncated
    by_bytes["rejected_malformed"] -= truncated
    by_bytes["received"] -= truncated
    assert by_bytes == by_object


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.booleans(), st.booleans(), st.sampled_from(["ok", "nan", "quat"])),
                max_size=25))
def test_raw_odometry_pairs_like_message_objects(events_spec):
    """JointState / Odometry halves in either order, bad bases and truncated odometry: identical outcome."""
    rng = np.random.default_rng(3)
    events, truncated = [], 0
    for k, (send_js, send_odom, odom_first, kind) in enumerate(events_spec):
        x = rng.normal(size=FLOATING.state_dim)
        x[3:7] /= np.linalg.norm(x[3:7])
        stamp = k * DT_NS
        pos, vel = message_fields.joint_fields(x, FLOATING)
        base = np.concatenate(message_fields.odometry_fields(x, FLOATING))
        base[[0, 3]] = {"ok": base[[0, 3]], "nan": [math.nan, base[3]], "quat": [base[0], 3.0]}[kind]
        js, od = joint_state(stamp, ["hip_b", "hip_a"], pos[::-1], vel[::-1]), odometry(stamp, base)
        pair = [("js", js, serialize_message(js))] if send_js else []
        if send_odom:
            payload = serialize_message(od)
            if kind == "ok" and k % 3 == 0:
                events.append(("odom", None, payload[:k * 7 % 60]))
                truncated += 1
            pair.append(("odom", od, payload))
        events += pair[::-1] if odom_first else pair
    by_object, by_bytes = _compare(FLOATING, events, hop=1)
    assert by_bytes["odom_malformed"] == truncated
    by_bytes["odom_malformed"] -= truncated
    by_bytes["odom_received"] -= truncated
    assert by_bytes == by_object
