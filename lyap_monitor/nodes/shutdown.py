"""Spin a node until SIGINT/SIGTERM, then shut down exactly once.

rclpy's own signal handlers are not installed: the first SIGINT or SIGTERM
sets an event and every later one is ignored, while the main thread stops the
executor, destroys the nodes and shuts rclpy down in order.  Why (a doubled
SIGINT during rclpy 7.1's usual teardown segfaults or hangs) and why `leave`
may end the process with ``os._exit``: docs/design.md#shutdown-signals-and-os_exit.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Callable, Iterable

import rclpy
import rclpy.logging
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from lyap_monitor.errors import UserError

# What a node's construction raises for bad user input: our own checks, and rclpy's
# refusal of a --ros-args/params-file value of the wrong type or outside its range.
STARTUP_USER_ERRORS = (UserError, InvalidParameterTypeException, InvalidParameterValueException)
SPIN_TURN_S = 0.1  # longest wait of one executor turn [s]: how late the executor thread notices it is to leave


class Interrupted(Exception):
    """SIGINT or SIGTERM arrived while the node was still being built (e.g. waiting for its robot
    description); `run` then ends the process like a normal stop, status 0."""


_stop_event: threading.Event | None = None


def stop_requested() -> bool:
    """Whether SIGINT or SIGTERM arrived (after `install_stop_handlers`); for waits during start-up."""
    return _stop_event is not None and _stop_event.is_set()


def init(args=None) -> None:
    """``rclpy.init`` without rclpy's signal handlers (this module installs its own)."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)


def install_stop_handlers() -> threading.Event:
    """Route SIGINT and SIGTERM to a returned event (also read by `stop_requested`); ignore both after the first."""
    global _stop_event
    stop = threading.Event()
    _stop_event = stop

    def handler(signum, frame):  # noqa: ARG001 - signal API
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def spin_until_signal(executor: Executor, nodes: Iterable, stop: threading.Event,
                      on_stop: Callable[[], None] | None = None) -> None:
    """Spin ``executor`` in a thread until ``stop`` is set, then tear down.

    Order: ``on_stop`` (e.g. join the node's worker threads) while the
    executor still serves, then the executor thread is asked to leave and
    joined, then executor shutdown, destroy every node, ``rclpy.try_shutdown``.
    The executor thread turns ``spin_once`` until asked to leave: rclpy 7.1's
    ``Executor.shutdown`` does not wait for a thread inside ``spin`` and
    destroys the guard condition that thread waits on, which raised
    ``InvalidHandle`` there (docs/design.md#shutdown-signals-and-os_exit).
    The main thread only waits on the event (with a timeout, so Python signal
    handlers run).
    """
    nodes = list(nodes)
    for node in nodes:
        executor.add_node(node)
    leaving = threading.Event()

    def spin() -> None:
        turn = _turn(executor)
        while not leaving.is_set() and executor.context.ok():
            turn()

    spinner = threading.Thread(target=spin, name="executor", daemon=True)
    spinner.start()
    while not stop.wait(0.2):
        if not spinner.is_alive():  # the executor died (context shut down elsewhere)
            break
    if on_stop is not None:
        on_stop()
    leaving.set()
    executor.wake()
    spinner.join(timeout=5.0)
    executor.shutdown(timeout_sec=5.0)
    for node in nodes:
        node.destroy_node()
    rclpy.try_shutdown()


def _turn(executor) -> Callable[[], None]:
    """One turn of ``executor``, at most `SPIN_TURN_S` long.

    rclpy's Python executors: ``spin_once``.  rclpy's ``EventsExecutor``
    (whose ``spin()`` in rclpy 7.1 delivers no message and keeps a core busy):
    ``spin_until_future_complete`` on a future that never completes, which
    handles every event of the turn in C++ and measured cheaper than its
    ``spin_once`` (docs/intake.md#driving-the-eventsexecutor).
    """
    if isinstance(executor, Executor):
        return lambda: executor.spin_once(timeout_sec=SPIN_TURN_S)
    never = Future()
    return lambda: executor.spin_until_future_complete(never, timeout_sec=SPIN_TURN_S)


def leave(code: int) -> int:
    """Return ``code``, or end the process at once if a worker thread is still busy.

    A thread still inside native code (an XLA compile cannot be interrupted)
    makes interpreter teardown abort ("terminate called ..."); once the nodes
    are destroyed and rclpy is shut down nothing is lost by exiting directly.
    """
    busy = [t for t in threading.enumerate() if t is not threading.main_thread() and t.is_alive()]
    if busy:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def run(name: str, make_node: Callable, on_stop: Callable, *, args=None,
        executor: Callable[[], Executor] = SingleThreadedExecutor) -> int:
    """The executables' ``main``: init, build the node, spin until SIGINT/SIGTERM, tear down.

    A node that refuses its parameters at construction (a
    `lyap_monitor.errors.UserError` such as `lyap_monitor.systems.ParameterError`,
    or rclpy's refusal of a parameter value: `STARTUP_USER_ERRORS`) ends with
    one ERROR line of the ROS logger named ``name`` (console, as every node
    log line, and the ROS log file) and status 2; any other exception keeps
    its traceback.
    A stop signal during construction (`Interrupted`) ends it with status 0.

    Args:
      name: executable name: the logger of the error line.
      make_node: ``() -> Node``.
      on_stop: ``(node) -> None``, run before the executor stops (join workers).
      executor: executor factory.
    """
    init(args)
    stop = install_stop_handlers()
    try:
        node = make_node()
    except STARTUP_USER_ERRORS as exc:
        rclpy.logging.get_logger(name).error(str(exc))
        rclpy.try_shutdown()
        return 2
    except Interrupted:
        rclpy.try_shutdown()
        return leave(0)
    spin_until_signal(executor(), [node], stop, on_stop=lambda: on_stop(node))
    return leave(0)
