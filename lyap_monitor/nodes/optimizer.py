"""The ``optimizer`` node: tunes the simulator's controller gains for robustness.

Service ``~/optimize`` (std_srvs/Trigger):

1. reads ``robot`` and θ from ``/<simulator_node>/get_parameters``;
2. runs `lyap_monitor.optimize.optimize` on that robot over the controller
   gains only (``ParamSpec.kind == "gain"``; hardware stays as it is),
   ``iterations`` Adam steps on rollouts of ``horizon_s`` seconds from x0;
3. if the result is finite and better than the start (status ``improved``),
   writes all new gains in one ``/<simulator_node>/set_parameters_atomically``
   request, so the simulator takes all of them or none;
4. answers with ``message`` = a JSON object: ``status`` (``applied``,
   ``no_improvement``, ``failed``, ``busy``), ``reason``, ``robot``,
   ``before``/``after`` = ``{loss, cost, robustness [1/s], robustness_per_step}``
   and ``params`` = the gains applied (or proposed).

A second call while one runs, or while the start-up compile runs, is refused
(``busy``, the reason says which).  A simulator that does not answer within
``timeout_s`` fails the call cleanly, as does a rollout whose loss or gradient
is not finite (``reason`` = the optimiser's, e.g. ``failed: nominal loss not
finite``); nothing is written to the simulator then.  The optimisation runs in
the service callback on a ``ReentrantCallbackGroup`` of a
``MultiThreadedExecutor``, so the node keeps answering meanwhile.

Start-up: the services come up at once; the warm-up compile of
``warm_up_robot`` (at the node's ``horizon_s``) runs in a background thread and
"ready" is logged when it is done.

``/diagnostics`` (1 Hz, status ``optimizer``): OK, or WARN while the last call
failed; values ``state`` (``compiling``, ``idle``, ``optimizing``), ``calls``,
``applied``, ``failed``, ``busy_refusals``, ``last_status``, ``last_reason``.

Topic ``~/progress`` (std_msgs/String): one JSON object per iteration with
``iteration, loss, cost, robustness [1/s], robustness_per_step, grad_norm,
accepted, reason, params``.

Parameters: iterations, horizon_s [s], learning_rate (Adam step on the
box-mapped gains), robustness_weight (w [s] of ``cost + w·L_λ``; unset = the
task's default), simulator_node, timeout_s [s], warm_up_robot (robot whose
optimisation is compiled at start-up, "" for none).
"""
from __future__ import annotations

import json
import math
import sys
import threading
import time

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.srv import GetParameters, SetParametersAtomically
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from std_msgs.msg import String
from std_srvs.srv import Trigger

from lyap_monitor import optimize, systems
from lyap_monitor.nodes import params, shutdown

DEFAULT_ROBOT = "manipulator"


class SimulatorUnavailable(RuntimeError):
    """The simulator's parameter services did not answer in time."""


def gain_keys(system: systems.System) -> tuple[str, ...]:
    """Names of the controller gains of θ (those with ``kind == "gain"``)."""
    return tuple(k for k, s in system.param_specs.items() if s.kind == "gain")


def evaluation_summary(ev: optimize.Evaluation) -> dict:
    """JSON-ready ``{loss, cost, robustness [1/s], robustness_per_step}``."""
    return {"loss": float(ev.loss), "cost": float(ev.cost), "robustness": float(ev.robustness),
            "robustness_per_step": float(ev.robustness_per_step)}


class Optimizer(Node):
    """See the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("optimizer", **kwargs)
        declare = self.declare_parameter
        self._iterations = declare("iterations", 20, params.setting(
            "Adam iterations per call", lower=0, upper=100_000, integer=True)).value
        self._horizon_s = declare("horizon_s", 1.0, params.setting(
            "rollout horizon of the loss [s]", lower=1e-3, upper=1e4)).value
        self._learning_rate = declare("learning_rate", 0.05, params.setting(
            "Adam step size on the box-mapped gains", lower=1e-6, upper=10.0)).value
        self._simulator = declare("simulator_node", "simulator", params.setting(
            "node whose gains are read and written")).value
        self._timeout = declare("timeout_s", 10.0, params.setting(
            "how long to wait for the simulator's parameter services [s]", lower=0.1, upper=3600.0)).value
        self._weight = declare("robustness_weight", Parameter.Type.DOUBLE, params.setting(
            "w [s] in loss = cost + w·L_lambda; unset = the task's default "
            "(lyap_monitor.optimize.default_weight)")).value
        if self._weight is not None and not (math.isfinite(self._weight) and self._weight >= 0):
            raise systems.ParameterError(f"robustness_weight must be finite and >= 0 [s]; got {self._weight}")
        warm = declare("warm_up_robot", DEFAULT_ROBOT, params.setting(
            "robot whose optimisation is compiled at start-up ('' for none)", read_only=True)).value
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._busy = threading.Lock()
        self._stop = threading.Event()
        group = ReentrantCallbackGroup()
        self._get = self.create_client(GetParameters, f"/{self._simulator}/get_parameters",
                                       callback_group=group)
        self._set = self.create_client(SetParametersAtomically,
                                       f"/{self._simulator}/set_parameters_atomically",
                                       callback_group=group)
        self._progress = self.create_publisher(String, "~/progress", 10)
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._state = "compiling" if warm else "idle"
        self._counts = {"calls": 0, "applied": 0, "failed": 0, "busy_refusals": 0}
        self._last = {"status": "", "reason": ""}
        self.create_service(Trigger, "~/optimize", self._on_optimize, callback_group=group)
        self.create_timer(1.0, self._publish_diagnostics, callback_group=group)
        if warm:
            system = systems.get(warm)  # KeyError for an unknown robot, before any thread starts
            self._busy.acquire()
            self.get_logger().info(f"services up; compiling the optimisation of {warm} in the background")
            threading.Thread(target=self._warm_up, args=(system,), name="warm-up", daemon=True).start()
        else:
            self._ready(0.0)

    def _warm_up(self, system: systems.System) -> None:
        """Compile ``system``'s optimisation (0 iterations), holding the busy lock."""
        start = time.perf_counter()
        try:
            optimize.optimize(system, iterations=0, learning_rate=self._learning_rate,
                              horizon_steps=self._horizon_steps(system), keys=gain_keys(system))
        except Exception as exc:  # noqa: BLE001 - reported, and the node keeps serving
            self.get_logger().error(f"warm-up compile of {system.name} failed: {type(exc).__name__}: {exc}")
        finally:
            self._state = "idle"
            self._busy.release()
        if not self._stop.is_set():
            self._ready(time.perf_counter() - start)

    def _ready(self, compile_s: float) -> None:
        self.get_logger().info(
            f"ready: iterations={self._iterations} horizon_s={self._horizon_s:g} (compile {compile_s:.1f} s)")

    def _horizon_steps(self, system: systems.System) -> int:
        return max(1, int(round(self._horizon_s / system.dt)))

    def _on_set_parameters(self, parameters):
        """Validate the whole batch first, then apply it (ranges are checked by rclpy)."""
        for p in parameters:
            if p.name == "simulator_node":
                return SetParametersResult(successful=False, reason="simulator_node is fixed at start-up")
            if p.name == "robustness_weight" and p.value is not None and not (
                    isinstance(p.value, (int, float)) and math.isfinite(p.value) and p.value >= 0):
                return SetParametersResult(
                    successful=False, reason=f"robustness_weight must be finite and >= 0 [s]; got {p.value!r}")
        for p in parameters:
            if p.name == "iterations":
                self._iterations = int(p.value)
            elif p.name == "horizon_s":
                self._horizon_s = float(p.value)
            elif p.name == "learning_rate":
                self._learning_rate = float(p.value)
            elif p.name == "timeout_s":
                self._timeout = float(p.value)
            elif p.name == "robustness_weight":
                self._weight = None if p.value is None else float(p.value)
        return SetParametersResult(successful=True)

    # --- talking to the simulator -------------------------------------------
    def _wait(self, future, service: str):
        """Block until ``future`` is done; ``service`` is the simulator's service name, for the error."""
        deadline = time.monotonic() + self._timeout
        while not future.done():
            if time.monotonic() > deadline or self._stop.is_set():
                future.cancel()
                raise SimulatorUnavailable(
                    f"/{self._simulator}/{service}: no answer within {self._timeout:g} s")
            time.sleep(0.01)
        return future.result()

    def _read_simulator(self, names: list[str]) -> dict:
        if not self._get.wait_for_service(timeout_sec=self._timeout):
            raise SimulatorUnavailable(
                f"/{self._simulator}/get_parameters not available within {self._timeout:g} s")
        response = self._wait(self._get.call_async(GetParameters.Request(names=names)), "get_parameters")
        return {n: parameter_value_to_python(v) for n, v in zip(names, response.values)}

    def _write_simulator(self, values: dict) -> str:
        """Set all ``values`` atomically; returns the simulator's reason if it refused ("" if not)."""
        if not self._set.wait_for_service(timeout_sec=self._timeout):
            raise SimulatorUnavailable(
                f"/{self._simulator}/set_parameters_atomically not available within {self._timeout:g} s")
        request = SetParametersAtomically.Request(
            parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        result = self._wait(self._set.call_async(request), "set_parameters_atomically").result
        return "" if result.successful else (result.reason or "refused without a reason")

    # --- the service ----------------------------------------------------------
    def _on_optimize(self, request, response):
        self._counts["calls"] += 1
        if not self._busy.acquire(blocking=False):
            self._counts["busy_refusals"] += 1
            reason = ("the start-up compile is still running" if self._state == "compiling"
                      else "an optimisation is already running")
            response.success = False
            response.message = json.dumps({"status": "busy", "reason": reason})
            self.get_logger().warning(f"optimize refused: {reason}")
            return response
        self._state = "optimizing"
        try:
            report = self._optimize()
        except SimulatorUnavailable as exc:
            report = {"status": "failed", "reason": str(exc)}
        except Exception as exc:  # noqa: BLE001 - any failure is an answer, not a dead node
            report = {"status": "failed", "reason": f"{type(exc).__name__}: {exc}"}
        finally:
            self._state = "idle"
            self._busy.release()
        status = report["status"]
        if status in ("applied", "failed"):
            self._counts[status] += 1
        self._last = {"status": status, "reason": str(report.get("reason", ""))}
        response.success = status == "applied"
        response.message = json.dumps(report)
        if status == "failed":  # rclpy: one severity per call site
            self.get_logger().warning(f"optimize: {response.message}")
        else:
            self.get_logger().info(f"optimize: {response.message}")
        return response

    def _publish_diagnostics(self) -> None:
        status = DiagnosticStatus(name="optimizer", hardware_id=self._simulator)
        status.level = DiagnosticStatus.WARN if self._last["status"] == "failed" else DiagnosticStatus.OK
        status.message = (f"{self._state}; last call {self._last['status']}: {self._last['reason']}"
                          if self._last["status"] else self._state)
        status.values = ([KeyValue(key="state", value=self._state)]
                         + [KeyValue(key=k, value=str(v)) for k, v in self._counts.items()]
                         + [KeyValue(key=f"last_{k}", value=v) for k, v in self._last.items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._pub_diag.publish(msg)

    def _optimize(self) -> dict:
        robot = self._read_simulator(["robot"])["robot"]
        if robot not in systems.robot_names():
            return {"status": "failed", "reason": f"simulator reports robot {robot!r}, not a known robot"}
        system = systems.get(robot)
        current = self._read_simulator(list(system.param_specs))
        theta0 = systems.validate_params(
            system, {k: np.asarray(v, dtype=np.float64).reshape(system.param_specs[k].shape)
                     for k, v in current.items()})
        keys = gain_keys(system)

        def progress(entry: dict) -> None:
            self._progress.publish(String(data=json.dumps(entry)))

        result = optimize.optimize(system, theta0, iterations=self._iterations,
                                   learning_rate=self._learning_rate,
                                   horizon_steps=self._horizon_steps(system), keys=keys,
                                   robustness_weight=self._weight,
                                   callback=progress, should_stop=self._stop.is_set)
        gains = {k: params.ros_value(result.optimized.params[k], system.param_specs[k]) for k in keys}
        report = {"robot": robot, "before": evaluation_summary(result.nominal),
                  "after": evaluation_summary(result.optimized), "params": gains,
                  "iterations": len(result.history) - 1}
        finite = all(np.isfinite(v) for v in report["after"].values()) and all(
            np.isfinite(np.asarray(g)).all() for g in gains.values())
        if result.status.startswith("failed"):
            return {**report, "status": "failed", "reason": result.status}
        if not finite:
            return {**report, "status": "failed", "reason": "result not finite"}
        if result.status != "improved":
            return {**report, "status": "no_improvement", "reason": result.status}
        refused = self._write_simulator(gains)
        if refused:
            return {**report, "status": "failed", "reason": "simulator rejected the gains: " + refused}
        return {**report, "status": "applied", "reason": result.status}

    def stop(self) -> None:
        """Ask a running optimisation to stop at its next iteration."""
        self._stop.set()


def main(args=None) -> int:
    return shutdown.run("optimizer", Optimizer, lambda node: node.stop(), args=args,
                        executor=lambda: MultiThreadedExecutor(num_threads=4))


if __name__ == "__main__":
    sys.exit(main())
