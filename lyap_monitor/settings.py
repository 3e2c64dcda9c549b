"""Settings tables: frozen dataclasses whose fields carry their own description and limits (no ROS).

A settings class lists its fields with `setting`; each field keeps a `Spec`
(description, unit, inclusive range or choices, whether it may change while
a node runs).  Calling `check` from ``__post_init__`` validates every field,
so an instance is always valid.  A node declares one ROS parameter per field
(`lyap_monitor.nodes.params.declare_settings`); the CLI makes one option per
field of the same table (`add_arguments`).  The value's type is the type of
the default (``int``, ``float``, ``bool``, ``str`` or a tuple of ``str``).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

from lyap_monitor.systems.base import ParameterError


@dataclasses.dataclass(frozen=True)
class Spec:
    """What a settings field means and which values it admits.

    Attributes:
      description: one line, without the unit.
      unit: e.g. ``"steps"``, ``"1/s"``; ``""`` for none.
      lower, upper: inclusive bounds of a number (``None``: unbounded; floats must be finite).
      choices: admissible values of a string (empty: any).
      read_only: fixed once a node is constructed.
    """

    description: str
    unit: str = ""
    lower: float | None = None
    upper: float | None = None
    choices: tuple = ()
    read_only: bool = True

    def text(self) -> str:
        """The description with unit, range and choices, as shown by ``ros2 param describe`` or ``--help``."""
        parts = [self.description + (f" [{self.unit}]" if self.unit else "")]
        if self.choices:
            parts.append(f"one of {', '.join(map(str, self.choices))}")
        if self.lower is not None or self.upper is not None:
            parts.append(f"in [{self.lower if self.lower is not None else '-inf'}, "
                         f"{self.upper if self.upper is not None else 'inf'}]")
        return "; ".join(parts)


def setting(default, description: str, *, unit: str = "", lower=None, upper=None, choices=(),
            read_only: bool = True):
    """A dataclass field with ``default`` and its `Spec`."""
    spec = Spec(description, unit, lower, upper, tuple(choices), read_only)
    return dataclasses.field(default=default, metadata={"spec": spec})


def specs(cls_or_instance) -> dict[str, tuple[Any, Spec]]:
    """``{name: (default, Spec)}`` of a settings class, in declaration order."""
    return {f.name: (f.default, f.metadata["spec"]) for f in dataclasses.fields(cls_or_instance)}


def check(instance) -> None:
    """Validate every field of ``instance`` against its default's type and its `Spec`.

    Integers given for a float field become floats, lists for a tuple field
    become tuples (the instance is updated in place, once, before it is used).

    Raises:
      ParameterError: naming the first invalid field and why.
    """
    for name, (default, spec) in specs(instance).items():
        value = _typed(name, getattr(instance, name), default)
        object.__setattr__(instance, name, value)
        if spec.choices and value not in spec.choices:
            raise ParameterError(f"{name} {value!r} is not one of {list(spec.choices)}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ParameterError(f"{name} must be finite; got {value!r}")
        if ((spec.lower is not None and value < spec.lower)
                or (spec.upper is not None and value > spec.upper)):
            raise ParameterError(f"{name} {value!r} is outside [{spec.lower}, {spec.upper}]")


def _typed(name: str, value, default):
    kind = type(default)
    if kind is bool or kind is str:
        if type(value) is not kind:
            raise ParameterError(f"{name} must be a {kind.__name__}; got {value!r}")
        return value
    if kind is int:
        if type(value) is not int:
            raise ParameterError(f"{name} must be an integer; got {value!r}")
        return value
    if kind is float:
        if type(value) not in (int, float):
            raise ParameterError(f"{name} must be a number; got {value!r}")
        return float(value)
    if kind is tuple:
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ParameterError(f"{name} must be a list of strings; got {value!r}")
        return tuple(value)
    raise TypeError(f"settings field {name}: unsupported default type {kind.__name__}")


def add_arguments(parser, cls, *, defaults=None, names=None) -> None:
    """Add ``--<name>`` options (``_`` as ``-``) for the fields ``names`` of ``cls`` (default: all).

    ``defaults`` overrides the class defaults for the command line.
    """
    defaults = defaults or {}
    for name, (default, spec) in specs(cls).items():
        if names is not None and name not in names:
            continue
        default = defaults.get(name, default)
        kind = type(default)
        parser.add_argument(f"--{name.replace('_', '-')}", dest=name, default=default,
                            type=kind if kind in (int, float, str) else None,
                            choices=spec.choices or None, help=spec.text())


def from_arguments(cls, args, **extra):
    """An instance of ``cls`` from the ``argparse`` namespace of `add_arguments` (raises ParameterError)."""
    values = {name: getattr(args, name) for name in specs(cls) if hasattr(args, name)}
    return cls(**values, **extra)
