"""Serialized (CDR) ``sensor_msgs/JointState`` and ``nav_msgs/Odometry`` -> numpy fields, without ROS.

A raw subscription (``create_subscription(..., raw=True)``) and a rosbag2
record both carry the message as its DDS payload: a 4-byte encapsulation
header (``00 00`` big-endian, ``00 01`` little-endian CDR) followed by the
fields, each primitive aligned to its own size counted from the end of that
header, strings as a uint32 length (including the terminating NUL) and the
bytes, sequences as a uint32 count and the elements (an empty sequence adds no
alignment).  `JointStateReader.read` gives a JointState's fields as
`lyap_monitor.samples.SampleStream.add_joint_state` takes them, `odometry` an
Odometry's stamp and base vector as the stream's odometry input; a payload
that is truncated, of another encoding or inconsistent gives ``None``, never
an exception.  Layout and the decoding rules: docs/intake.md.
"""
from __future__ import annotations

import struct

import numpy as np

ENCAPSULATION = 4  # bytes before the first field; alignment is counted from here
# Per byte order: uint32, the stamp (int32 sec, uint32 nanosec), float64, and an Odometry's
# pose and twist after child_frame_id: position 3, orientation x y z w 4, 36 covariance
# entries skipped, linear 3, angular 3, 36 covariance entries (skipped, but must be there).
_CODECS = {
    order: (struct.Struct(f"{c}I"), struct.Struct(f"{c}iI"), np.dtype(f"{c}f8"), struct.Struct(f"{c}7d288x6d288x"))
    for order, c in ((b"\x00\x00", ">"), (b"\x00\x01", "<"))  # CDR_BE, CDR_LE
}
_EMPTY = np.zeros(0)
_EMPTY.flags.writeable = False
RECENT_NAME_LISTS = 8  # distinct serialized name lists recognised by a bytes comparison


def _align4(offset: int) -> int:
    return (offset + 3) & ~3  # ENCAPSULATION is a multiple of 4: the same counted from the header


def _align8(offset: int) -> int:
    return offset + (ENCAPSULATION - offset) % 8


def _strings(buf: bytes, offset: int, u32: struct.Struct) -> tuple[tuple[str, ...], int]:
    """A ``string[]`` at ``offset`` (4-aligned): ``(names, offset after the last byte)``; raises if truncated."""
    (count,) = u32.unpack_from(buf, offset)
    offset += 4
    names = []
    for _ in range(count):  # each string needs >= 4 bytes: a huge count runs out of buffer quickly
        offset = _align4(offset)
        (length,) = u32.unpack_from(buf, offset)
        offset += 4
        if offset + length > len(buf):
            raise ValueError("string past the end of the payload")
        end = offset + length - 1 if length else offset  # drop the terminating NUL
        names.append(buf[offset:end].decode("utf-8", "surrogateescape"))
        offset += length
    return tuple(names), offset


def _doubles(buf: bytes, offset: int, u32: struct.Struct, f8: np.dtype) -> tuple[np.ndarray, int]:
    """A ``float64[]`` at ``offset``: ``(read-only (n,) view, offset after it)``; raises if truncated."""
    offset = (offset + 3) & ~3
    (count,) = u32.unpack_from(buf, offset)
    offset += 4
    if count == 0:
        return _EMPTY, offset
    if (offset - ENCAPSULATION) % 8:
        offset += 4
    return np.frombuffer(buf, f8, count, offset), offset + 8 * count


def _header(buf: bytes, codec) -> tuple[int, int, int]:
    """``(sec, nanosec, offset after frame_id)`` of a message that starts with a ``std_msgs/Header``.

    Raises:
      struct.error: a payload too short for it.
    """
    u32, stamp, _, _ = codec
    sec, nanosec = stamp.unpack_from(buf, ENCAPSULATION)
    (frame_len,) = u32.unpack_from(buf, ENCAPSULATION + 8)
    return sec, nanosec, _align4(ENCAPSULATION + 12 + frame_len)


def _payload(buf) -> bytes:
    return buf if isinstance(buf, bytes) else bytes(buf)


class JointStateReader:
    """Decodes serialized JointStates; remembers the last `RECENT_NAME_LISTS` serialized name lists per byte order.

    A name list whose bytes (count, lengths, characters and padding) equal a
    remembered one is recognised by one ``bytes.startswith`` and returns the
    same names tuple, so `lyap_monitor.message_fields.JointStateDecoder`'s
    permutation cache is hit without decoding a string.
    """

    def __init__(self):
        self._recent: dict[bytes, list[tuple[bytes, tuple[str, ...]]]] = {order: [] for order in _CODECS}

    def read(self, buf) -> tuple | None:
        """``(sec, nanosec, names, positions, velocities, efforts)`` of a JointState payload, or ``None``.

        The arrays are ``(n,)`` float64 (rad, rad/s, N·m), read-only views of
        ``buf``; ``None`` for a truncated or inconsistent payload or an
        encapsulation other than plain CDR.
        """
        buf = _payload(buf)
        order = buf[:2]
        codec = _CODECS.get(order)
        if codec is None:
            return None
        u32, _, f8, _ = codec
        try:
            sec, nanosec, start = _header(buf, codec)
            names, offset = self._names(buf, start, u32, self._recent[order])
            positions, offset = _doubles(buf, offset, u32, f8)
            velocities, offset = _doubles(buf, offset, u32, f8)
            efforts, offset = _doubles(buf, offset, u32, f8)
        except (struct.error, ValueError):
            return None
        return sec, nanosec, names, positions, velocities, efforts

    @staticmethod
    def _names(buf: bytes, start: int, u32: struct.Struct, recent: list) -> tuple[tuple[str, ...], int]:
        for key, names in recent:
            if buf.startswith(key, start):
                return names, start + len(key)
        names, end = _strings(buf, start, u32)
        recent.insert(0, (buf[start:end], names))
        del recent[RECENT_NAME_LISTS:]
        return names, end


def odometry(buf) -> tuple[int, int, tuple[float, ...]] | None:
    """``(sec, nanosec, base)`` of an Odometry payload, or ``None`` (as `JointStateReader.read`).

    ``base`` = 13 floats: pose position (m, 3), orientation (x, y, z, w),
    twist linear (m/s, 3) and angular (rad/s, 3); frame ids and covariances
    are skipped (the covariances must be present).
    """
    buf = _payload(buf)
    codec = _CODECS.get(buf[:2])
    if codec is None:
        return None
    u32, _, _, pose_twist = codec
    try:
        sec, nanosec, offset = _header(buf, codec)
        (child_len,) = u32.unpack_from(buf, offset)
        base = pose_twist.unpack_from(buf, _align8(offset + 4 + child_len))
    except struct.error:
        return None
    return sec, nanosec, base
