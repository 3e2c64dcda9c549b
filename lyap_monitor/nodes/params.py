"""ROS parameters for a robot's θ: descriptors, declaration and validation.

Every entry of ``System.params`` becomes a ROS parameter of the same name: a
``double`` for a scalar, a ``double[]`` of exactly the parameter's size for a
vector (flattened, C order).  Descriptors carry the description, the unit and
the admissible range (a ``FloatingPointRange`` for scalars; the bounds are in
the description for arrays, since ROS ranges only apply to scalars).

`robot_updates` turns a batch of ``rclpy.parameter.Parameter`` into a
validated θ with `lyap_monitor.systems.validate_params`, all or nothing.

A node's own settings come from a settings table (`lyap_monitor.settings`):
`declare_settings` declares one parameter per field and returns the
validated, frozen settings object; `updated_settings` applies a batch of
changes to it, all or nothing.  `show` is the one text form of a parameter
value in the logs.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Iterable, Mapping

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter

from lyap_monitor import compile_cache, settings, systems


def robot_descriptor(name: str, spec: systems.ParamSpec) -> ParameterDescriptor:
    """Descriptor of robot parameter ``name`` (range only for finite scalar bounds)."""
    size = int(np.prod(spec.shape)) if spec.shape else 1
    shape = "scalar" if not spec.shape else f"{size} values"
    text = (f"{spec.description} [{spec.unit}] ({spec.kind}, {shape}, "
            f"each in [{spec.lower}, {spec.upper}])")
    descriptor = ParameterDescriptor(
        name=name, description=text,
        type=ParameterType.PARAMETER_DOUBLE if not spec.shape else ParameterType.PARAMETER_DOUBLE_ARRAY)
    if not spec.shape and math.isfinite(spec.lower) and math.isfinite(spec.upper):
        descriptor.floating_point_range = [FloatingPointRange(from_value=float(spec.lower),
                                                              to_value=float(spec.upper), step=0.0)]
    return descriptor


def show(value) -> str:
    """One text form of a parameter value for the logs: ``20.0``, ``[20.0, 20.0]``, ``'mjx'``."""
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, (bool, int)):
        return str(value).lower() if isinstance(value, bool) else str(value)
    if isinstance(value, float):
        return repr(value)
    return "[" + ", ".join(show(v.item() if hasattr(v, "item") else v) for v in np.asarray(value).ravel()) + "]"


def ros_value(value: np.ndarray, spec: systems.ParamSpec):
    """θ entry as a ROS parameter value: ``float`` or ``list[float]``."""
    arr = np.asarray(value, dtype=np.float64)
    return float(arr) if not spec.shape else [float(v) for v in arr.ravel()]


def declare_robot_params(node, system: systems.System) -> dict[str, np.ndarray]:
    """Declare every θ entry on ``node``; returns the validated initial θ.

    Values given by ``--params-file``/``-p`` overrides are validated too.

    Raises:
      systems.ParameterError: if an override is invalid.
    """
    values = {}
    for name, spec in system.param_specs.items():
        param = node.declare_parameter(name, ros_value(system.params[name], spec),
                                       robot_descriptor(name, spec))
        values[name] = param.value
    return systems.validate_params(system, _shaped(system, values))


def _shaped(system: systems.System, values: Mapping[str, object]) -> dict[str, np.ndarray]:
    """ROS values to arrays of each parameter's exact shape (raises ParameterError)."""
    out = {}
    for name, value in values.items():
        spec = system.param_specs.get(name)
        if spec is None:
            out[name] = value  # validate_params reports the unknown name
            continue
        arr = np.asarray(value, dtype=np.float64)
        size = int(np.prod(spec.shape)) if spec.shape else 1
        if arr.size != size or (not spec.shape and arr.ndim != 0):
            raise systems.ParameterError(
                f"parameter {name!r}: expected {'a scalar' if not spec.shape else f'{size} values'}, "
                f"got {arr.size}")
        out[name] = arr.reshape(spec.shape)
    return out


_NUMERIC = {Parameter.Type.DOUBLE, Parameter.Type.DOUBLE_ARRAY}


def robot_updates(system: systems.System, parameters: Iterable[Parameter],
                  current: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Validate the θ entries among ``parameters``; return ``current`` updated by them.

    Entries whose names are not θ are ignored here (the node validates its
    own settings).  Raises `systems.ParameterError` with the reason for the
    first wrong type, size, non-finite or out-of-range value; nothing is
    applied then.
    """
    values = {}
    for param in parameters:
        if param.name not in system.param_specs:
            continue
        if param.type_ not in _NUMERIC:
            raise systems.ParameterError(
                f"parameter {param.name!r}: expected double/double[], got {param.type_.name.lower()}")
        values[param.name] = param.value
    return systems.validate_params(system, {**current, **_shaped(system, values)})


def settings_descriptor(spec: settings.Spec, default) -> ParameterDescriptor:
    """ROS descriptor of a settings field: description, read-only, range of a number, choices."""
    descriptor = ParameterDescriptor(description=spec.text(), read_only=spec.read_only)
    if spec.choices:
        descriptor.additional_constraints = f"one of {list(spec.choices)}"
    if spec.lower is not None and spec.upper is not None and not isinstance(default, (bool, str, tuple)):
        if isinstance(default, int):
            descriptor.integer_range = [IntegerRange(from_value=int(spec.lower), to_value=int(spec.upper), step=0)]
        else:
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(spec.lower),
                                                                  to_value=float(spec.upper), step=0.0)]
    return descriptor


def declare_settings(node, cls, **defaults):
    """Declare one parameter per field of the settings class ``cls``; return the validated instance.

    ``defaults`` replaces class defaults; a callable default is called with
    the values declared before it (``rate_hz=lambda v: 1 / dt(v["robot"])``).
    Overrides (``-p``, ``--params-file``) are validated by rclpy (type,
    range) and by ``cls`` (choices, cross-checks).

    Raises:
      systems.ParameterError: for an invalid override, with the reason.
    """
    values = {}
    for name, (default, spec) in settings.specs(cls).items():
        default = defaults.get(name, default)
        if callable(default):
            default = default(values)
        try:
            param = node.declare_parameter(name, list(default) if isinstance(default, tuple) else default,
                                           settings_descriptor(spec, default))
        except ParameterException as exc:
            raise systems.ParameterError(f"parameter {name!r}: {exc}") from None
        values[name] = param.value
    return cls(**values)


def updated_settings(current, parameters: Iterable[Parameter]):
    """``current`` with the fields named in ``parameters`` replaced, validated (raises ParameterError)."""
    fields = settings.specs(current)
    changes = {p.name: p.value for p in parameters if p.name in fields}
    return dataclasses.replace(current, **changes) if changes else current


def node_path(node, name: str) -> str:
    """Fully qualified name of node ``name`` as seen from ``node`` (relative names are in its namespace)."""
    if name.startswith("/"):
        return name
    return node.get_namespace().rstrip("/") + "/" + name


def declare_compile_cache(node) -> str:
    """Declare ``compile_cache_dir`` and configure JAX's persistent cache with it; returns the path.

    Call before the node compiles anything (`lyap_monitor.compile_cache`).
    """
    path = node.declare_parameter("compile_cache_dir", compile_cache.default_dir(), ParameterDescriptor(
        description=("JAX persistent compilation cache directory ('' = none); default "
                     f"${compile_cache.ENV}, else $ROS_HOME/lyap_monitor/jax_cache, "
                     "else ~/.cache/lyap_monitor/jax"), read_only=True)).value
    try:
        compile_cache.configure(path)
    except OSError as exc:
        raise systems.ParameterError(f"compile_cache_dir {path!r}: {exc}") from None
    return path
