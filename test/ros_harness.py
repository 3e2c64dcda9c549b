"""Helpers for tests over real DDS: private domains, node processes, a probe node.

* Every node started from here uses one fresh JAX persistent compilation
  cache directory per test session (``LYAP_MONITOR_COMPILE_CACHE``), never
  the user's: the first node of a kind compiles, later ones load.
* `private_domain` claims a ``ROS_DOMAIN_ID`` in 1–101 that no other test
  process on the machine holds, and sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
  so runs stay isolated.
* `NodeProcess` starts a node executable as its own process group
  (``start_new_session=True``) and stops it by signalling the group, as a
  launch file does (docs/design.md#shutdown-signals-and-os_exit), collecting its log.
* `Probe` is a test-side node in an isolated ``rclpy.Context`` spun by a
  background executor, with blocking helpers for topics, services and
  parameters.  Its subscriptions and clients are created and destroyed only
  between two turns of the executor: rclpy's executor builds its wait set from
  the node's entity lists without a lock, and an entity destroyed from another
  thread meanwhile raises ``InvalidHandle`` in the spinning thread, which then
  ends and the probe hears nothing more (seen in fresh-clone suites: every
  later test of the module failed on "no answer").
"""
from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import threading
import time
from typing import Callable

import rclpy
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python

from lyap_monitor.nodes import domain

BIN = pathlib.Path(sys.executable).parent
# test/conftest.py sets it for the session; a script importing this module alone gets its own
COMPILE_CACHE = os.environ.setdefault("LYAP_MONITOR_COMPILE_CACHE", tempfile.mkdtemp(prefix="lyap-test-jax-cache-"))


def private_domain(seed: int | None = None) -> int:
    """Claim a ROS domain in 1–101 for this process and configure its environment for it.

    The claim is `lyap_monitor.nodes.domain`'s lock, held until the process
    exits and shared with the demo and the benchmarks, so two test processes
    on one machine (two suites side by side, or a suite beside
    ``bench/monitor_rate.py``) never share a domain: a shared one let each
    suite's monitor count the other's JointStates.
    """
    return domain.use_private(seed)


class NodeProcess:
    """A node executable (``simulator``, ``monitor``, ``optimizer``) as a process group."""

    def __init__(self, executable: str, *ros_args: str, params: dict | None = None,
                 params_file: str | None = None, domain: int | None = None):
        """``domain``: the ROS domain to join (default: this process's ``ROS_DOMAIN_ID``, i.e. the latest
        `private_domain`); a test that adds a node beside a module fixture's nodes passes the fixture
        probe's ``domain_id``, since another test may have claimed a newer domain meanwhile."""
        args = [str(BIN / executable), "--ros-args"]
        if params_file:
            args += ["--params-file", params_file]
        for key, value in (params or {}).items():  # after the file, so these win
            args += ["-p", f"{key}:={_ros_literal(value)}"]
        args += list(ros_args)
        self.name = executable
        self._log = tempfile.NamedTemporaryFile("w+", prefix=f"{executable}-", suffix=".log", delete=False)
        self.started = time.monotonic()
        env = dict(os.environ, **({} if domain is None else {"ROS_DOMAIN_ID": str(domain)}))
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True, env=env)

    def log(self) -> str:
        return pathlib.Path(self._log.name).read_text()

    def wait_for_log(self, text: str, timeout: float) -> float:
        """Seconds since start until ``text`` appears in the log; raises on timeout or exit."""
        deadline = time.monotonic() + timeout
        while True:
            if text in self.log():
                return time.monotonic() - self.started
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.name} exited with {self.proc.returncode}:\n{self.log()}")
            if time.monotonic() >= deadline:
                raise TimeoutError(f"{self.name}: no {text!r} within {timeout} s:\n{self.log()}")
            time.sleep(0.1)

    def stop(self, sig=signal.SIGINT, timeout: float = 15.0) -> int:
        """Signal the process group, wait, and return the exit status (kill on timeout)."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        return self.proc.returncode


def _ros_literal(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_ros_literal(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    if value == "":
        return "''"  # YAML empty string
    return str(value)


class Probe:
    """A test-side node on an isolated context, spun in a background thread."""

    def __init__(self, name: str = "probe"):
        self.context = Context()
        self.domain_id = int(os.environ["ROS_DOMAIN_ID"])  # the probe's domain, whatever is claimed later
        rclpy.init(context=self.context, domain_id=self.domain_id)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._lock = threading.Lock()  # the message boxes
        self._entities = threading.Lock()  # held for one executor turn, or one create/destroy
        self._closing = threading.Event()
        self._subscriptions: list = []
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._closing.is_set() and self.context.ok():
            with self._entities:
                self.executor.spin_once(timeout_sec=0.02)

    def collect(self, msg_type, topic: str, qos=10) -> list:
        """Subscribe; returns the list that incoming messages are appended to."""
        box: list = []

        def on_msg(msg):
            with self._lock:
                box.append(msg)
        self._subscriptions.append(self.subscribe(msg_type, topic, on_msg, qos))
        return box

    def publishers_matched(self, topic: str) -> int:
        """Publishers matched to the probe's subscriptions of ``topic`` (0 before DDS discovery; then no message is lost)."""
        with self._entities:
            return sum(sub.get_publisher_count() for sub in self._subscriptions if sub.topic_name == topic)

    def subscribe(self, msg_type, topic: str, callback: Callable, qos=10):
        """A subscription of the probe node (created between executor turns)."""
        with self._entities:
            return self.node.create_subscription(msg_type, topic, callback, qos)

    def publisher(self, msg_type, topic: str, qos=10):
        """A publisher of the probe node (created between executor turns)."""
        with self._entities:
            return self.node.create_publisher(msg_type, topic, qos)

    def client(self, srv_type, name: str):
        """A service client of the probe node (created between executor turns)."""
        with self._entities:
            return self.node.create_client(srv_type, name)

    def destroy(self, entity) -> None:
        """Destroy a publisher or client of the probe node between executor turns."""
        with self._entities:
            if entity in self.node.publishers:
                self.node.destroy_publisher(entity)
            else:
                self.node.destroy_client(entity)

    def unsubscribe_last(self) -> None:
        """Destroy the newest of the probe's subscriptions (`collect`'s box then stops growing)."""
        with self._entities:
            self.node.destroy_subscription(self._subscriptions.pop())

    def sample(self, msg_type, topic: str, count: int, timeout: float, qos=10) -> list:
        """Subscribe until ``count`` messages arrived, then unsubscribe; returns them."""
        box = self.collect(msg_type, topic, qos)
        try:
            self.wait_for(lambda: len(box) >= count, timeout, f"{count} messages on {topic}")
        finally:
            self.unsubscribe_last()
        return list(box)

    def listen(self, msg_type, topic: str, seconds: float, qos=10) -> list:
        """Messages on ``topic`` during the next ``seconds`` (subscribes, then unsubscribes)."""
        box = self.collect(msg_type, topic, qos)
        time.sleep(seconds)
        self.unsubscribe_last()
        return list(box)

    @staticmethod
    def wait_for(predicate: Callable[[], bool], timeout: float, what: str = "condition") -> float:
        """Poll ``predicate`` until true; returns the seconds waited, raises TimeoutError."""
        start = time.monotonic()
        while time.monotonic() - start < timeout:
            if predicate():
                return time.monotonic() - start
            time.sleep(0.05)
        raise TimeoutError(f"no {what} within {timeout} s")

    def call(self, srv_type, name: str, request, timeout: float = 30.0, resend_s: float | None = None):
        """Call a service and wait for the response (raises TimeoutError).

        ``resend_s``: for requests without side effects only (``get_parameters``), send the
        request again every ``resend_s`` seconds until ``timeout``.  A first request
        can be lost when the server's response writer has not yet matched this
        client's reader, although ``wait_for_service`` already succeeded (seen
        under load: no answer from a freshly started node's ``get_parameters``).
        """
        client = self.client(srv_type, name)
        try:
            start = time.monotonic()
            if not client.wait_for_service(timeout_sec=timeout):
                raise TimeoutError(f"service {name} not available within {timeout} s")
            while True:
                future = client.call_async(request)
                left = timeout - (time.monotonic() - start)
                try:
                    self.wait_for(future.done, max(0.0, min(left, resend_s or left)), f"answer from {name}")
                    return future.result()
                except TimeoutError:
                    client.remove_pending_request(future)
                    if resend_s is None or time.monotonic() - start >= timeout:
                        raise TimeoutError(f"no answer from {name} within {timeout} s") from None
        finally:
            self.destroy(client)

    def set_parameters(self, node_name: str, values: dict, timeout: float = 30.0):
        """``SetParameters`` on ``node_name``; returns the list of results."""
        request = SetParameters.Request(
            parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        return self.call(SetParameters, f"/{node_name}/set_parameters", request, timeout).results

    def set_raw_parameters(self, node_name: str, parameters, timeout: float = 30.0):
        """``SetParameters`` with prepared ``rcl_interfaces/Parameter`` messages."""
        request = SetParameters.Request(parameters=list(parameters))
        return self.call(SetParameters, f"/{node_name}/set_parameters", request, timeout).results

    def get_parameters(self, node_name: str, names, timeout: float = 30.0) -> dict:
        """``GetParameters`` on ``node_name`` as ``{name: python value}``."""
        response = self.call(GetParameters, f"/{node_name}/get_parameters",
                             GetParameters.Request(names=list(names)), timeout, resend_s=5.0)
        return {n: parameter_value_to_python(v) for n, v in zip(names, response.values)}

    def close(self) -> None:
        self._closing.set()
        self._thread.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=5.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
