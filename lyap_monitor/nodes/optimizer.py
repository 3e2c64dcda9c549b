"""The ``optimizer`` node: tunes the simulator's controller gains for robustness.

Service ``~/optimize`` (std_srvs/Trigger):

1. reads ``robot`` and θ from ``<simulator_node>/get_parameters``;
2. runs `lyap_monitor.optimize.optimize` on that robot over the controller
   gains only (``ParamSpec.kind == "gain"``; hardware stays as it is),
   ``iterations`` Adam steps on rollouts of ``horizon_s`` seconds from x0,
   minimising ``cost + w·L_λ`` (``w``: ``robustness_weight``, by default the
   task's weight for the gains alone, `lyap_monitor.optimize.gains_weight`),
   on ``backend`` as resolved once per robot
   (`lyap_monitor.mujoco_loss.resolve_backend`: ``auto`` = MuJoCo C for
   every MuJoCo robot on a CPU and for models MJX cannot run);
3. picks the accepted iterate of lowest loss among those whose L_λ and task
   cost are not above the start's (`constrained_best`; ``allow_robustness_loss: true``
   drops both conditions), so a call never makes the robot less robust or
   worse at its task unless asked to; if there is one, writes all its gains in one
   ``<simulator_node>/set_parameters_atomically`` request, so the simulator
   takes all of them or none;
4. answers with ``message`` = a JSON object: ``status`` (``applied``,
   ``no_improvement``, ``failed``, ``busy``), ``reason``, ``robot``,
   ``backend`` (``mjx`` or ``mujoco``), ``robustness_weight`` [s], ``horizon_steps``,
   ``robustness_quantity`` (what ``robustness`` is: L_λ of the optimiser's
   rollout of ``horizon_s`` from x0, not the monitor's live window),
   ``before``/``after`` = ``{loss, cost, robustness [1/s], robustness_per_step}``,
   ``delta`` = after − before of those and ``cost_relative``, ``params`` = the
   gains applied (or, without improvement, the unchanged ones), ``changes`` =
   ``{gain: {before, after}}`` of the gains that changed, and
   ``compiled_during_call`` (jaxpr traces and XLA compiles the call caused:
   zero after the warm-up).

A second call while one runs, or while the warm-up compile runs, is refused
(``busy``, the reason says which).  A simulator that does not answer within
``timeout_s`` fails the call cleanly, as does a rollout whose loss or gradient
is not finite (``reason`` = the optimiser's, e.g. ``failed: nominal loss not
finite``); nothing is written to the simulator then.  The optimisation runs in
the service callback on a ``ReentrantCallbackGroup`` of a
``MultiThreadedExecutor``, so the node keeps answering meanwhile.

The robot: a built-in one, named by the simulator's ``robot``, or the
user's own model, given exactly as to the simulator and the monitor
(`lyap_monitor.nodes.robot_source.ModelSettings`: ``model``, ``controller``,
``robot_description``, ``robot_description_topic``); the simulator must then
run the same model (its ``robot`` = the model's name), and the gains are the
controller law's tunable parameters (``Kp``/``Kd`` of a PD, ``Kp``/``Ki``/``Kd``
of a PID, a policy's ``action_scale``, a user law's own; docs/controllers.md),
the simulator's parameters of those names.

Start-up: the services come up at once; the warm-up runs in a background
thread two iterations of exactly what a call with the current settings runs
for ``warm_up_robot`` (default: the model's name with a model, else
``manipulator``; on the mjx backend the loss-and-gradient program at
``horizon_s``, on both the jitted controller, task cost and Adam update), and
"ready" is logged when it is done; a change of ``horizon_s`` or ``gradient_differences`` runs it again.  With the persistent compilation cache
(`lyap_monitor.compile_cache`) a second start loads these programs.

``/diagnostics`` (1 Hz, status ``optimizer``, prefixed by the namespace
outside ``/``): OK, or WARN while the last call failed; message and value
``state``: ``compiling``, ``ready`` or ``optimizing (i/N)``; values
``simulator``, ``calls``, ``applied``, ``no_improvement``, ``failed``,
``busy_refusals``, ``last_status``, ``last_reason``, ``jax_traces``,
``jax_xla_compiles``, ``jax_cache_hits``.

Topic ``~/progress`` (std_msgs/String): one JSON object per iteration with
``iteration, loss, cost, robustness [1/s], robustness_per_step, grad_norm,
accepted, reason, params`` (``grad_norm`` null for a last proposal evaluated
without its gradient).

Parameters: `robot_source.ModelSettings` (read-only), `OptimizerSettings`
(iterations, horizon_s [s], learning_rate, robustness_weight [s] (negative =
the task's default), allow_robustness_loss, simulator_node, timeout_s [s],
warm_up_robot, backend, gradient_differences) and ``compile_cache_dir``.  An unusable model, spec
or backend (``mjx`` for a model MJX cannot run) ends the node with one line,
exit status 2.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rcl_interfaces.srv import GetParameters, SetParametersAtomically
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from std_msgs.msg import String
from std_srvs.srv import Trigger

from lyap_monitor import compile_cache, mujoco_loss, optimize, systems
from lyap_monitor.nodes import params, robot_source, shutdown
from lyap_monitor.nodes.status import status_name
from lyap_monitor.settings import check, setting

DEFAULT_ROBOT = "manipulator"
# What the answer's L_lambda is (docs/design.md#the-optimizer-nodes-defaults): not the monitor's live window.
ROBUSTNESS_QUANTITY = ("L_lambda [1/s] of the optimiser's own rollout: mean log|det dPhi|/dt over {steps} steps "
                       "({seconds:g} s, horizon_s) from the robot's start state x0 under the task, not the "
                       "monitor's window of the running robot")


class SimulatorUnavailable(RuntimeError):
    """The simulator's parameter services did not answer in time."""


def gain_keys(system: systems.System) -> tuple[str, ...]:
    """Names of the controller gains of θ (those with ``kind == "gain"``)."""
    return tuple(k for k, s in system.param_specs.items() if s.kind == "gain")


def evaluation_summary(ev: optimize.Evaluation) -> dict:
    """JSON-ready ``{loss, cost, robustness [1/s], robustness_per_step}``."""
    return {"loss": float(ev.loss), "cost": float(ev.cost), "robustness": float(ev.robustness),
            "robustness_per_step": float(ev.robustness_per_step)}


@dataclasses.dataclass(frozen=True)
class OptimizerSettings:
    """The optimizer's settings; all but simulator_node and warm_up_robot can change between calls."""

    iterations: int = setting(12, "Adam iterations per call", lower=0, upper=100_000, read_only=False)
    horizon_s: float = setting(1.0, "rollout horizon of the loss", unit="s", lower=1e-3, upper=1e4,
                               read_only=False)
    learning_rate: float = setting(0.1, "Adam step size on the box-mapped gains", lower=1e-6, upper=10.0,
                                   read_only=False)
    robustness_weight: float = setting(-1.0, "w in loss = cost + w·L_lambda; negative: the task's weight for "
                                       "the gains alone (lyap_monitor.optimize.gains_weight)", unit="s",
                                       lower=-1.0, upper=1e6, read_only=False)
    allow_robustness_loss: bool = setting(False, "accept gains with a larger L_lambda than before when "
                                          "they lower the loss (trade robustness for cost)", read_only=False)
    simulator_node: str = setting("simulator", "node whose gains are read and written (relative: in this "
                                  "node's namespace)")
    timeout_s: float = setting(10.0, "how long to wait for the simulator's parameter services", unit="s",
                               lower=0.1, upper=3600.0, read_only=False)
    warm_up_robot: str = setting(DEFAULT_ROBOT, "robot whose optimisation is compiled at start-up and "
                                 "after a horizon_s change: a built-in robot or, with a model, the model's "
                                 "name (its default then); '' for none")
    backend: str = setting("auto", "the loss: mjx (JAX autodiff), mujoco (MuJoCo C rollouts, FD gradient over "
                           "threads) or auto (mujoco for MuJoCo robots on a CPU and for models MJX cannot run)",
                           choices=mujoco_loss.BACKENDS)
    gradient_differences: str = setting("central", "finite-difference gradient in the box-mapped gains: central "
                                        "(2K + 1 rollouts) or forward (K + 1, about half the time; the mujoco "
                                        "backend and tasks with an fd gradient)",
                                        choices=mujoco_loss.GRADIENT_DIFFERENCES, read_only=False)

    def __post_init__(self):
        check(self)

    def weight(self, system: systems.System) -> float:
        """``w`` [s] for ``system``: ``robustness_weight``, or if negative `lyap_monitor.optimize.gains_weight`."""
        return optimize.gains_weight(system) if self.robustness_weight < 0 else self.robustness_weight


def constrained_best(history: list[dict], allow_robustness_loss: bool) -> dict | None:
    """The accepted iterate of lowest loss below the start's, with L_λ and the task cost not above the start's.

    ``history`` is `lyap_monitor.optimize.optimize`'s (entry 0 = the start);
    with ``allow_robustness_loss`` the L_λ and cost conditions are dropped
    (the loss alone decides).  ``None`` when no iterate qualifies.
    """
    start = history[0]
    candidates = [e for e in history[1:] if e["accepted"] and e["loss"] < start["loss"]
                  and (allow_robustness_loss or (e["robustness"] <= start["robustness"]
                                                 and e["cost"] <= start["cost"]))]
    return min(candidates, key=lambda e: e["loss"]) if candidates else None


def changes(before: dict, after: dict) -> dict:
    """``{name: {"before", "after"}}`` of the parameters whose values differ (ROS values: floats or lists)."""
    return {k: {"before": before[k], "after": after[k]} for k in after if not np.array_equal(before[k], after[k])}


def deltas(before: dict, after: dict) -> dict:
    """``after − before`` of ``loss``, ``cost``, ``robustness`` [1/s] and ``robustness_per_step``, and the cost's relative change."""
    out = {k: after[k] - before[k] for k in ("loss", "cost", "robustness", "robustness_per_step")}
    out["cost_relative"] = out["cost"] / abs(before["cost"]) if before["cost"] else float("nan")
    return out


class Optimizer(Node):
    """See the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("optimizer", **kwargs)
        params.declare_compile_cache(self)
        self.compiles = compile_cache.CompileCounter()
        self.model_settings = params.declare_settings(self, robot_source.ModelSettings)
        self._user = robot_source.load_model(self.model_settings, self)
        self.settings = params.declare_settings(
            self, OptimizerSettings, **({"warm_up_robot": self._user.name} if self._user else {}))
        if self.settings.warm_up_robot:
            self._system(self.settings.warm_up_robot)  # a name that fits: else one line, exit 2
        self._backends: dict[str, str] = {}
        if self._user is not None:
            self._backend_of(self._user)  # mjx for a model MJX cannot run: one line, exit 2
        self._simulator = params.node_path(self, self.settings.simulator_node)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._busy = threading.Lock()
        self._stop = threading.Event()
        group = ReentrantCallbackGroup()
        self._get = self.create_client(GetParameters, f"{self._simulator}/get_parameters",
                                       callback_group=group)
        self._set = self.create_client(SetParametersAtomically,
                                       f"{self._simulator}/set_parameters_atomically",
                                       callback_group=group)
        self._progress = self.create_publisher(String, "~/progress", 10)
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._status_name = status_name(self, "optimizer")
        self._state = "ready"
        self._counts = {"calls": 0, "applied": 0, "no_improvement": 0, "failed": 0, "busy_refusals": 0}
        self._last = {"status": "", "reason": ""}
        self.create_service(Trigger, "~/optimize", self._on_optimize, callback_group=group)
        self.create_timer(1.0, self._publish_diagnostics, callback_group=group)
        if self.settings.warm_up_robot:
            self.get_logger().info(f"services up; compiling the optimisation of {self.settings.warm_up_robot} "
                                   "in the background")
            self._start_warm_up()
        else:
            self._ready(0.0)

    # --- warm-up ----------------------------------------------------------------
    def _start_warm_up(self) -> None:
        """Compile, in a background thread holding the busy lock, what a call with the current settings runs."""
        if not self._busy.acquire(blocking=False):
            return  # a call is running; it compiles what it needs itself
        self._state = "compiling"
        threading.Thread(target=self._warm_up, args=(self._system(self.settings.warm_up_robot), self.settings),
                         name="warm-up", daemon=True).start()

    def _warm_up(self, system: systems.System, settings: OptimizerSettings) -> None:
        """Two Adam iterations from the robot's nominal θ: the programs of a call (loss and gradient, Adam's first and later updates)."""
        start = time.perf_counter()
        try:
            optimize.optimize(system, iterations=min(2, settings.iterations),
                              learning_rate=settings.learning_rate,
                              horizon_steps=self._horizon_steps(system, settings), keys=gain_keys(system),
                              robustness_weight=settings.weight(system), should_stop=self._stop.is_set,
                              backend=self._backend_of(system), gradient_differences=settings.gradient_differences)
        except Exception as exc:  # noqa: BLE001 - reported, and the node keeps serving
            self.get_logger().error(f"warm-up compile of {system.name} failed: {type(exc).__name__}: {exc}")
        finally:
            self._state = "ready"
            self._busy.release()
        if not self._stop.is_set():
            self._ready(time.perf_counter() - start)

    def _ready(self, compile_s: float) -> None:
        s = self.settings
        backend = f" backend={self._backend_of(self._system(s.warm_up_robot))}" if s.warm_up_robot else ""
        self.get_logger().info(f"ready: iterations={s.iterations} horizon_s={s.horizon_s:g}{backend} "
                               f"(compile {compile_s:.1f} s)")

    # --- robots -----------------------------------------------------------------
    def _system(self, robot: str) -> systems.System:
        """The user's model if ``robot`` names it, else the built-in ``robot``.

        Raises:
          systems.ParameterError: a name that is neither.
        """
        if self._user is not None and robot == self._user.name:
            return self._user
        if robot in systems.robot_names():
            return systems.get(robot)
        known = ([repr(self._user.name)] if self._user is not None else []) + list(systems.robot_names())
        raise systems.ParameterError(f"robot {robot!r} is not one of {', '.join(known)} "
                                     "(a user's robot needs the model, controller or robot_description "
                                     "parameters here too)")

    def _backend_of(self, system: systems.System) -> str:
        """``mjx`` or ``mujoco`` for ``system`` (resolved once per robot)."""
        if system.name not in self._backends:
            self._backends[system.name] = mujoco_loss.resolve_backend(system, self.settings.backend)
        return self._backends[system.name]

    @staticmethod
    def _horizon_steps(system: systems.System, settings: OptimizerSettings) -> int:
        return max(1, int(round(settings.horizon_s / system.dt)))

    def _on_set_parameters(self, parameters):
        """Validate the whole batch, then apply it; a new horizon_s or gradient_differences re-runs the warm-up (if idle)."""
        try:
            new = params.updated_settings(self.settings, parameters)
        except systems.ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        programs_changed = (new.horizon_s, new.gradient_differences) != (self.settings.horizon_s,
                                                                          self.settings.gradient_differences)
        self.settings = new
        if programs_changed and new.warm_up_robot and self._state == "ready":
            self._start_warm_up()
        return SetParametersResult(successful=True)

    # --- talking to the simulator -------------------------------------------
    def _wait(self, future, service: str):
        """Block until ``future`` is done; ``service`` is the simulator's service name, for the error."""
        timeout = self.settings.timeout_s
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline or self._stop.is_set():
                future.cancel()
                raise SimulatorUnavailable(f"{self._simulator}/{service}: no answer within {timeout:g} s")
            time.sleep(0.01)
        return future.result()

    def _read_simulator(self, names: list[str]) -> dict:
        timeout = self.settings.timeout_s
        if not self._get.wait_for_service(timeout_sec=timeout):
            raise SimulatorUnavailable(f"{self._simulator}/get_parameters not available within {timeout:g} s")
        response = self._wait(self._get.call_async(GetParameters.Request(names=names)), "get_parameters")
        return {n: parameter_value_to_python(v) for n, v in zip(names, response.values)}

    def _write_simulator(self, values: dict) -> str:
        """Set all ``values`` atomically; returns the simulator's reason if it refused ("" if not)."""
        timeout = self.settings.timeout_s
        if not self._set.wait_for_service(timeout_sec=timeout):
            raise SimulatorUnavailable(
                f"{self._simulator}/set_parameters_atomically not available within {timeout:g} s")
        request = SetParametersAtomically.Request(
            parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        result = self._wait(self._set.call_async(request), "set_parameters_atomically").result
        return "" if result.successful else (result.reason or "refused without a reason")

    # --- the service ----------------------------------------------------------
    def _on_optimize(self, request, response):
        self._counts["calls"] += 1
        if not self._busy.acquire(blocking=False):
            self._counts["busy_refusals"] += 1
            reason = ("the warm-up compile is still running" if self._state == "compiling"
                      else "an optimisation is already running")
            response.success = False
            response.message = json.dumps({"status": "busy", "reason": reason})
            self.get_logger().warning(f"optimize refused: {reason}")
            return response
        settings = self.settings
        self._state = f"optimizing (0/{settings.iterations})"
        before = self.compiles.snapshot()
        try:
            report = self._optimize(settings)
        except SimulatorUnavailable as exc:
            report = {"status": "failed", "reason": str(exc)}
        except Exception as exc:  # noqa: BLE001 - any failure is an answer, not a dead node
            report = {"status": "failed", "reason": f"{type(exc).__name__}: {exc}"}
        finally:
            self._state = "ready"
            self._busy.release()
        after = self.compiles.snapshot()
        report["compiled_during_call"] = {k: after[k] - before[k] for k in after}
        status = report["status"]
        if status in self._counts:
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
        status = DiagnosticStatus(name=self._status_name, hardware_id=self.get_fully_qualified_name())
        status.level = DiagnosticStatus.WARN if self._last["status"] == "failed" else DiagnosticStatus.OK
        status.message = (f"{self._state}; last call {self._last['status']}: {self._last['reason']}"
                          if self._last["status"] else self._state)
        status.values = ([KeyValue(key="state", value=self._state),
                          KeyValue(key="simulator", value=self._simulator)]
                         + [KeyValue(key=k, value=str(v)) for k, v in self._counts.items()]
                         + [KeyValue(key=f"last_{k}", value=v) for k, v in self._last.items()]
                         + [KeyValue(key=f"jax_{k}", value=str(v)) for k, v in self.compiles.snapshot().items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._pub_diag.publish(msg)

    def _optimize(self, settings: OptimizerSettings) -> dict:
        robot = self._read_simulator(["robot"])["robot"]
        try:
            system = self._system(robot)
        except systems.ParameterError as exc:
            return {"status": "failed", "reason": f"simulator reports robot {robot!r}: {exc}"}
        backend = self._backend_of(system)
        current = self._read_simulator(list(system.param_specs))
        theta0 = systems.validate_params(
            system, {k: np.asarray(v, dtype=np.float64).reshape(system.param_specs[k].shape)
                     for k, v in current.items()})
        keys = gain_keys(system)

        def progress(entry: dict) -> None:
            self._state = f"optimizing ({entry['iteration']}/{settings.iterations})"
            self._progress.publish(String(data=json.dumps(entry)))

        result = optimize.optimize(system, theta0, iterations=settings.iterations,
                                   learning_rate=settings.learning_rate,
                                   horizon_steps=self._horizon_steps(system, settings), keys=keys,
                                   robustness_weight=settings.weight(system),
                                   callback=progress, should_stop=self._stop.is_set, backend=backend,
                                   gradient_differences=settings.gradient_differences)
        unchanged = {k: params.ros_value(theta0[k], system.param_specs[k]) for k in keys}
        horizon = self._horizon_steps(system, settings)
        report = {"robot": robot, "backend": backend, "robustness_weight": settings.weight(system),
                  "horizon_steps": horizon,
                  "robustness_quantity": ROBUSTNESS_QUANTITY.format(steps=horizon, seconds=horizon * system.dt),
                  "before": evaluation_summary(result.nominal), "iterations": len(result.history) - 1}
        if result.status.startswith("failed"):
            return {**report, "after": report["before"], "params": unchanged, "changes": {},
                    "delta": deltas(report["before"], report["before"]), "status": "failed", "reason": result.status}
        best = constrained_best(result.history, settings.allow_robustness_loss)
        if best is None:
            why = ("no accepted iterate lowered the loss" if settings.allow_robustness_loss else
                   "no accepted iterate lowered the loss without raising L_lambda or the task cost "
                   "(allow_robustness_loss: false)")
            return {**report, "after": report["before"], "params": unchanged, "changes": {},
                    "delta": deltas(report["before"], report["before"]), "status": "no_improvement", "reason": why}
        gains = {k: params.ros_value(np.asarray(best["params"][k]), system.param_specs[k]) for k in keys}
        after = {k: float(best[k]) for k in ("loss", "cost", "robustness", "robustness_per_step")}
        report = {**report, "after": after, "params": gains, "changes": changes(unchanged, gains),
                  "delta": deltas(report["before"], after), "best_iteration": best["iteration"]}
        if not (all(np.isfinite(list(after.values())))
                and all(np.isfinite(np.asarray(g)).all() for g in gains.values())):
            return {**report, "status": "failed", "reason": "result not finite"}
        refused = self._write_simulator(gains)
        if refused:
            return {**report, "status": "failed", "reason": "simulator rejected the gains: " + refused}
        b, d = report["before"], report["delta"]
        return {**report, "status": "applied", "reason": (
            f"iteration {best['iteration']}: task cost {b['cost']:.4g} -> {after['cost']:.4g} "
            f"({100 * d['cost_relative']:+.1f} %), L_lambda {b['robustness']:.4g} -> {after['robustness']:.4g} 1/s "
            f"({d['robustness']:+.4g} 1/s); changed {', '.join(report['changes']) or 'nothing'}")}

    def stop(self) -> None:
        """Ask a running optimisation to stop at its next iteration."""
        self._stop.set()


def main(args=None) -> int:
    return shutdown.run("optimizer", Optimizer, lambda node: node.stop(), args=args,
                        executor=lambda: MultiThreadedExecutor(num_threads=4))


if __name__ == "__main__":
    sys.exit(main())
