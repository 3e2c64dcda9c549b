"""The ``optimizer`` node: tunes the simulator's controller gains for robustness.

Service ``~/optimize`` (std_srvs/Trigger):

1. reads ``robot`` and θ from ``/<simulator_node>/get_parameters``;
2. runs `lyap_monitor.optimize.optimize` on that robot over the controller
   gains only (``ParamSpec.kind == "gain"``; hardware stays as it is),
   ``iterations`` Adam steps on rollouts of ``horizon_s`` seconds from x0;
3. if the result is finite and better than the start (status ``improved``),
   writes the new gains with ``/<simulator_node>/set_parameters`` and checks
   every result;
4. answers with ``message`` = a JSON object: ``status`` (``applied``,
   ``no_improvement``, ``failed``, ``busy``), ``reason``, ``robot``,
   ``before``/``after`` = ``{loss, cost, robustness [1/s], robustness_per_step}``
   and ``params`` = the gains applied (or proposed).

A second call while one runs is refused (``busy``).  A simulator that does
not answer within ``timeout_s`` fails the call cleanly.  The optimisation runs
in the service callback on a ``ReentrantCallbackGroup`` of a
``MultiThreadedExecutor``, so the node keeps answering meanwhile.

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
import sys
import threading
import time

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.exceptions import ParameterException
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
        warm = declare("warm_up_robot", DEFAULT_ROBOT, params.setting(
            "robot whose optimisation is compiled at start-up ('' for none)", read_only=True)).value
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._busy = threading.Lock()
        self._stop = threading.Event()
        group = ReentrantCallbackGroup()
        self._get = self.create_client(GetParameters, f"/{self._simulator}/get_parameters",
                                       callback_group=group)
        self._set = self.create_client(SetParameters, f"/{self._simulator}/set_parameters",
                                       callback_group=group)
        self._progress = self.create_publisher(String, "~/progress", 10)
        self.create_service(Trigger, "~/optimize", self._on_optimize, callback_group=group)

        start = time.perf_counter()
        if warm:
            system = systems.get(warm)
            optimize.optimize(system, iterations=0, learning_rate=self._learning_rate,
                              horizon_steps=self._horizon_steps(system), keys=gain_keys(system))
        self.get_logger().info(
            f"ready: warm_up_robot={warm or '-'} iterations={self._iterations} horizon_s={self._horizon_s:g} "
            f"(compile {time.perf_counter() - start:.1f} s)")

    def _horizon_steps(self, system: systems.System) -> int:
        return max(1, int(round(self._horizon_s / system.dt)))

    def _on_set_parameters(self, parameters):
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
            elif p.name == "simulator_node":
                return SetParametersResult(successful=False, reason="simulator_node is fixed at start-up")
        return SetParametersResult(successful=True)

    # --- talking to the simulator -------------------------------------------
    def _wait(self, future, what: str):
        deadline = time.monotonic() + self._timeout
        while not future.done():
            if time.monotonic() > deadline or self._stop.is_set():
                future.cancel()
                raise SimulatorUnavailable(f"{what}: no answer from /{self._simulator} within {self._timeout:g} s")
            time.sleep(0.01)
        return future.result()

    def _read_simulator(self, names: list[str]) -> dict:
        if not self._get.wait_for_service(timeout_sec=self._timeout):
            raise SimulatorUnavailable(
                f"/{self._simulator}/get_parameters not available within {self._timeout:g} s")
        response = self._wait(self._get.call_async(GetParameters.Request(names=names)), "get_parameters")
        return {n: parameter_value_to_python(v) for n, v in zip(names, response.values)}

    def _write_simulator(self, values: dict) -> list[str]:
        """Set ``values``; returns the failure reasons (empty when all succeeded)."""
        if not self._set.wait_for_service(timeout_sec=self._timeout):
            raise SimulatorUnavailable(
                f"/{self._simulator}/set_parameters not available within {self._timeout:g} s")
        request = SetParameters.Request(
            parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        results = self._wait(self._set.call_async(request), "set_parameters").results
        return [f"{k}: {r.reason}" for k, r in zip(values, results) if not r.successful]

    # --- the service ----------------------------------------------------------
    def _on_optimize(self, request, response):
        if not self._busy.acquire(blocking=False):
            response.success = False
            response.message = json.dumps({"status": "busy", "reason": "an optimisation is already running"})
            return response
        try:
            report = self._optimize()
        except SimulatorUnavailable as exc:
            report = {"status": "failed", "reason": str(exc)}
        except (systems.ParameterError, ValueError, KeyError) as exc:
            report = {"status": "failed", "reason": f"{type(exc).__name__}: {exc}"}
        finally:
            self._busy.release()
        response.success = report["status"] == "applied"
        response.message = json.dumps(report)
        self.get_logger().info(f"optimize: {response.message}")
        return response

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
        if result.status != "improved" or not finite:
            reason = result.status if finite else "result not finite"
            return {**report, "status": "no_improvement" if finite and not result.status.startswith("failed")
                    else "failed", "reason": reason}
        failures = self._write_simulator(gains)
        if failures:
            return {**report, "status": "failed", "reason": "simulator rejected: " + "; ".join(failures)}
        return {**report, "status": "applied", "reason": result.status}

    def stop(self) -> None:
        """Ask a running optimisation to stop at its next iteration."""
        self._stop.set()


def main(args=None) -> int:
    shutdown.init(args)
    stop = shutdown.install_stop_handlers()
    try:
        node = Optimizer()
    except (systems.ParameterError, ParameterException, KeyError) as exc:
        print(f"optimizer: error: {exc}", file=sys.stderr)
        shutdown.rclpy.try_shutdown()
        return 2
    shutdown.spin_until_signal(MultiThreadedExecutor(num_threads=4), [node], stop, on_stop=node.stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
