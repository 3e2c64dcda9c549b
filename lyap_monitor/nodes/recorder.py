"""The ``recorder`` node: writes a rosbag2 (MCAP or sqlite3) that ``lyap bag`` reads.

A minimal stand-in for ``ros2 bag record /joint_states /odom`` on installs
without rosbag2 (the PyPI rclpy wheels).  Each topic is subscribed *raw*
(the CDR bytes DDS delivered, nothing is deserialised or re-serialised) and
queued to one writer thread, which owns the ``rosbags`` Writer (sqlite3
objects must stay in the thread that made them); the message definitions
come from the ROS 2 Jazzy typestore of ``rosbags``.  Log time = this node's
clock at reception [ns].

Parameters (read-only, `RecorderSettings`)
------------------------------------------
path (output directory, must not exist), storage (mcap|sqlite3),
topics (names ending in ``joint_states`` or ``odom``; relative names resolve
in the node's namespace), monitor_outputs (also record ``monitor/spectrum``,
``monitor/window_stamp`` and ``monitor/robustness``), reliable (subscribe
reliable instead of best effort; a reliable publisher then never drops for
the recorder).  The bag's topics are the resolved names (``/joint_states``
in ``/``, ``/arm1/joint_states`` under ``__ns:=/arm1``).  Stops and closes
the bag on SIGINT/SIGTERM.
"""
from __future__ import annotations

import dataclasses
import pathlib
import queue
import sys
import threading

from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosbags.rosbag2 import Writer
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, Header

from lyap_monitor import bag, systems
from lyap_monitor.nodes import params, shutdown
from lyap_monitor.settings import check, setting

TOPIC_TYPES = {"joint_states": JointState, "odom": Odometry}  # by the last part of the name
MONITOR_TYPES = {"monitor/spectrum": Float64MultiArray, "monitor/window_stamp": Header,
                 "monitor/robustness": Float64}


@dataclasses.dataclass(frozen=True)
class RecorderSettings:
    """What the recorder writes where (all read-only)."""

    path: str = setting("", "output rosbag2 directory (required; must not exist)")
    storage: str = setting("mcap", "storage plugin", choices=tuple(bag.STORAGES))
    topics: tuple = setting(("joint_states", "odom"), f"topics to record, names ending in {sorted(TOPIC_TYPES)}")
    monitor_outputs: bool = setting(True, "also record the monitor's spectrum, window stamps and robustness")
    reliable: bool = setting(True, "subscribe reliable (true) or best effort (false)")

    def __post_init__(self):
        check(self)
        if not self.path:
            raise systems.ParameterError("parameter 'path' (output directory) is required")
        if pathlib.Path(self.path).exists():
            raise systems.ParameterError(f"path {self.path!r} exists; rosbag2 needs a new directory")
        unknown = [t for t in self.topics if t.rstrip("/").split("/")[-1] not in TOPIC_TYPES]
        if unknown:
            raise systems.ParameterError(f"cannot record {unknown}: names must end in {sorted(TOPIC_TYPES)}")


def type_name(msg_type) -> str:
    """``sensor_msgs/msg/JointState`` of an rclpy message class."""
    module = msg_type.__module__.split(".")[0]
    return f"{module}/msg/{msg_type.__name__}"


class Recorder(Node):
    """See the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("recorder", **kwargs)
        s = params.declare_settings(self, RecorderSettings)
        topics = {t: TOPIC_TYPES[t.rstrip("/").split("/")[-1]] for t in s.topics}
        wanted = {self.resolve_topic_name(t): m
                  for t, m in {**topics, **(MONITOR_TYPES if s.monitor_outputs else {})}.items()}
        path, storage, reliable = s.path, s.storage, s.reliable
        self.counts = dict.fromkeys(wanted, 0)
        self._queue: queue.Queue = queue.Queue()
        self._closed = False
        opened = threading.Event()
        self._thread = threading.Thread(target=self._write_all, name="bag-writer", daemon=True,
                                        args=(pathlib.Path(path), bag.STORAGES[storage],
                                              {t: type_name(m) for t, m in wanted.items()}, opened))
        self._thread.start()
        if not opened.wait(10.0):
            raise systems.ParameterError(f"cannot open a {storage} bag at {path!r}")
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE if reliable
                         else ReliabilityPolicy.BEST_EFFORT)
        for topic, msg_type in wanted.items():
            self.create_subscription(msg_type, topic, self._enqueue_for(topic), qos, raw=True)
        self.get_logger().info(f"ready: recording {sorted(wanted)} to {path} ({storage})")

    def _enqueue_for(self, topic: str):
        """The raw callback of ``topic``; its first message is logged once ("first message on <topic>")."""
        first = [True]

        def enqueue(raw: bytes) -> None:
            if self._closed:
                return
            self._queue.put((topic, self.get_clock().now().nanoseconds, raw))
            if first[0]:
                first[0] = False
                self.get_logger().info(f"first message on {topic}")
        return enqueue

    def _write_all(self, path: pathlib.Path, storage, types: dict, opened: threading.Event) -> None:
        with Writer(path, version=9, storage_plugin=storage) as writer:
            connections = {t: writer.add_connection(t, m, typestore=bag.TYPESTORE) for t, m in types.items()}
            opened.set()
            while (item := self._queue.get()) is not None:
                topic, stamp_ns, raw = item
                writer.write(connections[topic], stamp_ns, raw)
                self.counts[topic] += 1

    def close(self) -> None:
        """Write what is queued and close the bag (called on shutdown); later messages are ignored."""
        self._closed = True
        self._queue.put(None)
        self._thread.join(timeout=30.0)
        self.get_logger().info(f"closed: {self.counts}")


def main(args=None) -> int:
    return shutdown.run("recorder", Recorder, lambda node: node.close(), args=args)


if __name__ == "__main__":
    sys.exit(main())
