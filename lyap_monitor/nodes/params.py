"""ROS parameters for a robot's θ: descriptors, declaration and validation.

Every entry of ``System.params`` becomes a ROS parameter of the same name: a
``double`` for a scalar, a ``double[]`` of exactly the parameter's size for a
vector (flattened, C order).  Descriptors carry the description, the unit and
the admissible range (a ``FloatingPointRange`` for scalars; the bounds are in
the description for arrays, since ROS ranges only apply to scalars).

`robot_updates` turns a batch of ``rclpy.parameter.Parameter`` into a
validated θ with `lyap_monitor.systems.validate_params`, all or nothing.
"""
from __future__ import annotations

import math
from typing import Iterable, Mapping

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.parameter import Parameter

from lyap_monitor import systems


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


def setting(description: str, *, read_only: bool = False, lower=None, upper=None,
            integer: bool = False) -> ParameterDescriptor:
    """Descriptor of a node setting, with an optional inclusive range for a scalar."""
    descriptor = ParameterDescriptor(description=description, read_only=read_only)
    if lower is not None:
        if integer:
            descriptor.integer_range = [IntegerRange(from_value=int(lower), to_value=int(upper), step=0)]
        else:
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(lower),
                                                                  to_value=float(upper), step=0.0)]
    return descriptor
