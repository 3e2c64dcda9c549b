"""Registry of the built-in systems, by name.

Robots import MuJoCo lazily, so ``names()`` is cheap and ``get(name)`` builds
only what is asked for.  The CLI, the nodes and the tests all list systems
through this module.
"""
from __future__ import annotations

import functools
import importlib

from lyap_monitor.errors import UserError
from lyap_monitor.systems.base import ParameterError, ParamSpec, System, Task, validate_params


class UnknownSystemError(UserError):
    """No system is registered under the requested name."""

# name -> (module, factory, is_robot).  Factories take no arguments.
_REGISTRY: dict[str, tuple[str, str, bool]] = {
    "vanderpol": ("lyap_monitor.systems.plain", "vanderpol", False),
    "lorenz": ("lyap_monitor.systems.plain", "lorenz", False),
    "logistic": ("lyap_monitor.systems.plain", "logistic", False),
    "oscillator": ("lyap_monitor.systems.plain", "damped_oscillator", False),
    "manipulator": ("lyap_monitor.systems.manipulator", "make", True),
    "spider": ("lyap_monitor.systems.spider", "make", True),
    "quadruped": ("lyap_monitor.systems.quadruped", "make", True),
}


def register(name: str, module: str, factory: str, *, robot: bool) -> None:
    """Add a system factory ``module:factory`` under ``name``."""
    _REGISTRY[name] = (module, factory, robot)


def names() -> list[str]:
    """All registered system names, sorted."""
    return sorted(_REGISTRY)


def robot_names() -> list[str]:
    """Names of the MJX robots (those the ROS nodes can run)."""
    return sorted(n for n, (_, _, robot) in _REGISTRY.items() if robot)


def task_names() -> list[str]:
    """Names of the systems that define an optimisation `Task` (builds every system once)."""
    return [n for n in names() if get(n).task is not None]


@functools.cache
def get(name: str) -> System:
    """The `System` registered as ``name`` (built once per process).

    Raises:
      UnknownSystemError: with the list of known names, if ``name`` is unknown.
    """
    if name not in _REGISTRY:
        raise UnknownSystemError(f"unknown system {name!r}; known: {', '.join(names())}")
    module, factory, _ = _REGISTRY[name]
    return getattr(importlib.import_module(module), factory)()


__all__ = ["System", "ParamSpec", "ParameterError", "Task", "UnknownSystemError", "validate_params",
           "get", "names", "robot_names", "task_names", "register"]
