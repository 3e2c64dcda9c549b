"""A user's own JAX controller: the spec's ``callable`` names a factory that returns the `Law`.

``callable: my_pkg.my_module:make`` (an importable module) or
``callable: controllers/my_law.py:make`` (a file; relative to the spec file's
folder); the factory is called as ``make(plant, options)`` with the `Plant`
(model, control period, the spec's ``joints`` resolved to their actuators,
the held actuators' ctrl) and the spec's ``options`` mapping, and returns a
`Law`.  Its step is checked once on the start state (shapes, finite values);
anything that fails is a one-line `SpecError`.  ``docs/controllers.md`` has a
complete example.
"""
from __future__ import annotations

import importlib
import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from lyap_monitor.systems.base import ParamSpec
from lyap_monitor.systems.controllers.law import Law, Plant, SpecError


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def load_factory(ref: str, base: pathlib.Path, label: str):
    """The callable named by ``module:function`` or ``path.py:function`` (relative paths from ``base``)."""
    where, sep, attr = ref.rpartition(":")
    if not sep or not where or not attr:
        raise SpecError(f"controller spec {label}: callable {ref!r} must be 'module:function' or 'file.py:function'")
    try:
        if where.endswith(".py"):
            path = pathlib.Path(where) if pathlib.Path(where).is_absolute() else base / where
            if not path.is_file():
                raise SpecError(f"controller spec {label}: callable file {str(path)!r} does not exist")
            module_spec = importlib.util.spec_from_file_location(f"lyap_user_controller_{path.stem}", path)
            module = importlib.util.module_from_spec(module_spec)
            module_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(where)
    except SpecError:
        raise
    except Exception as exc:  # noqa: BLE001 - any failure of the user's module is their input's
        raise SpecError(f"controller spec {label}: cannot load {where!r} of callable {ref!r}: {_one_line(exc)}") from None
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise SpecError(f"controller spec {label}: {where!r} has no callable {attr!r}")
    return factory


def check(law, plant: Plant, ref: str) -> Law:
    """``law`` if it is a `Law` whose step maps the start state to ``ctrl (nu,)``, ``c_next (nc,)``, finite."""
    label = plant.spec_label
    if not isinstance(law, Law):
        raise SpecError(f"controller spec {label}: callable {ref!r} returned {type(law).__name__}, not a "
                        "lyap_monitor.systems.controllers.law.Law")
    if set(law.params) != set(law.param_specs) or not all(isinstance(s, ParamSpec) for s in law.param_specs.values()):
        raise SpecError(f"controller spec {label}: callable {ref!r}: params and param_specs need the same keys "
                        "(each a ParamSpec)")
    for key, spec in law.param_specs.items():
        if np.shape(law.params[key]) != tuple(spec.shape):
            raise SpecError(f"controller spec {label}: callable {ref!r}: parameter {key!r} has shape "
                            f"{np.shape(law.params[key])}, its ParamSpec says {tuple(spec.shape)}")
    if len(law.state_labels) != law.nc:
        raise SpecError(f"controller spec {label}: callable {ref!r}: {law.nc} controller states, "
                        f"{len(law.state_labels)} state_labels")
    x = jnp.concatenate([jnp.asarray(plant.qpos0), jnp.zeros(plant.state_dim - plant.nq)])
    params = {k: jnp.asarray(v, jnp.float64) for k, v in law.params.items()}
    try:
        ctrl, c_next = jax.jit(law.step)(x, jnp.asarray(law.c0, jnp.float64), params)
    except Exception as exc:  # noqa: BLE001 - a failing user step is their input's
        raise SpecError(f"controller spec {label}: the step of callable {ref!r} failed: {_one_line(exc)}") from None
    if np.shape(ctrl) != (plant.nu,) or np.shape(c_next) != (law.nc,):
        raise SpecError(f"controller spec {label}: the step of callable {ref!r} returned shapes "
                        f"{np.shape(ctrl)}, {np.shape(c_next)}; expected ctrl ({plant.nu},), c_next ({law.nc},)")
    if not (np.all(np.isfinite(ctrl)) and np.all(np.isfinite(c_next))):
        raise SpecError(f"controller spec {label}: the step of callable {ref!r} is not finite at the start state")
    return law


def make(plant: Plant, ref: str, options: dict) -> Law:
    """The `Law` the user's factory ``ref`` returns for ``plant`` and ``options`` (module docstring)."""
    label = plant.spec_label
    base = pathlib.Path(label).parent if pathlib.Path(label).is_file() else pathlib.Path.cwd()
    factory = load_factory(ref, base, label)
    try:
        law = factory(plant, dict(options))
    except Exception as exc:  # noqa: BLE001 - a failing user factory is their input's
        raise SpecError(f"controller spec {label}: callable {ref!r} raised {_one_line(exc)}") from None
    return check(law, plant, ref)
