"""JAX's persistent compilation cache, so that a second start loads compiled programs instead of compiling.

`configure` points JAX at a directory before the first compile of the
process; XLA programs that took at least `MIN_COMPILE_S` to compile are
written there and loaded by every later process that compiles the same
program (same shapes, same jax/jaxlib, same XLA flags).  `default_dir` is
``$LYAP_MONITOR_COMPILE_CACHE`` if set, else ``$ROS_HOME/lyap_monitor/jax_cache``
if ``ROS_HOME`` is set, else ``$XDG_CACHE_HOME/lyap_monitor/jax`` (default
``~/.cache/lyap_monitor/jax``).  An empty path turns the persistent cache off.
The nodes and the ``lyap`` command share that directory.

`CompileCounter` counts traces and XLA compiles in this process (the
optimizer's diagnostics show them, so a test can check that a call after
the warm-up compiles nothing).
"""
from __future__ import annotations

import os
import pathlib
import threading

import jax
from jax import monitoring

ENV = "LYAP_MONITOR_COMPILE_CACHE"
MIN_COMPILE_S = 0.2  # smaller programs compile about as fast as they load
# The lyap command caches every program: its ~20 small estimator and controller programs
# together took ~3 s per run to compile (docs/bench_bag_startup.md).
CLI_MIN_COMPILE_S = 0.0
_TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"
_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"


def default_dir() -> str:
    """The cache directory used when none is configured (see the module docstring)."""
    if ENV in os.environ:
        return os.environ[ENV]
    if os.environ.get("ROS_HOME"):
        return str(pathlib.Path(os.environ["ROS_HOME"]) / "lyap_monitor" / "jax_cache")
    base = os.environ.get("XDG_CACHE_HOME") or str(pathlib.Path.home() / ".cache")
    return str(pathlib.Path(base) / "lyap_monitor" / "jax")


def configure(path: str, min_compile_s: float = MIN_COMPILE_S) -> None:
    """Use ``path`` as JAX's persistent compilation cache ("" = none); call before the first compile.

    Programs that compiled in less than ``min_compile_s`` seconds are not written.

    Raises:
      OSError: if the directory cannot be created.
    """
    if not path:
        jax.config.update("jax_enable_compilation_cache", False)
        return
    pathlib.Path(path).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_s))


class CompileCounter:
    """Counts, from construction on, jaxpr traces, XLA compiles and persistent-cache hits of this process."""

    def __init__(self):
        self._lock = threading.Lock()
        self.counts = {"traces": 0, "xla_compiles": 0, "cache_hits": 0}
        monitoring.register_event_duration_secs_listener(self._on_duration)
        monitoring.register_event_listener(self._on_event)

    def _on_duration(self, event: str, duration: float, **kwargs) -> None:  # noqa: ARG002
        key = {_TRACE_EVENT: "traces", _COMPILE_EVENT: "xla_compiles"}.get(event)
        if key is not None:
            with self._lock:
                self.counts[key] += 1

    def _on_event(self, event: str, **kwargs) -> None:  # noqa: ARG002
        if event == _CACHE_HIT_EVENT:
            with self._lock:
                self.counts["cache_hits"] += 1

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)
