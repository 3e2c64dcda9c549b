"""A learned policy from ONNX: a declared observation in, joint actions out, the previous action as controller state.

Spec (``policy`` mapping, with the spec's ``joints`` and ``posture`` = the default joint positions)::

    policy:
      file: policy.onnx            # relative to the spec file's folder
      observation: [joint_pos, joint_vel, previous_action]   # terms, in the graph's input order
      scales: {joint_vel: 0.05}    # per term (default 1)
      action: torque               # or position (setpoints of servo actuators)
      action_scale: 0.5            # scalar or one per joint (tunable: action_scale)
      action_offset: [...]         # default: posture for position actions, 0 for torques
      tune: [action_scale, last_layer]   # tunable parameters (default [action_scale])
      last_layer_bound: 4.0        # |entry| bound of the tuned last layer (default 2 × its largest)

Terms: ``joint_pos`` (q − posture), ``joint_vel`` (q̇), ``previous_action`` (the
raw policy output of the previous period: the controller state, 0 at the
start), and for a floating base ``base_angular_velocity`` (body frame) and
``projected_gravity`` (the unit gravity direction in the base frame).  Action
``a`` (n,): torque ``ctrl = (scale·a + offset) / gear``, position
``ctrl = offset + scale·a``.  ``tune: last_layer`` makes the last affine layer's weight
and bias (`onnx_jax.last_layer`, as stored in the graph) parameters ``last_layer_weight``,
``last_layer_bias`` within ``±last_layer_bound``.  The graph runs in JAX (`onnx_jax`).
"""
from __future__ import annotations

import math
import pathlib

import jax.numpy as jnp
import mujoco
import numpy as np

from lyap_monitor.systems.base import ParamSpec
from lyap_monitor.systems.controllers import onnx_jax
from lyap_monitor.systems.controllers.law import Law, Plant, SpecError

TERMS = ("joint_pos", "joint_vel", "previous_action", "base_angular_velocity", "projected_gravity")
KEYS = ("file", "observation", "scales", "action", "action_scale", "action_offset", "tune", "last_layer_bound")
TUNABLE = ("action_scale", "last_layer")


def _base(model) -> tuple[int, int] | None:
    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    return (int(model.jnt_qposadr[free[0]]), int(model.jnt_dofadr[free[0]])) if free else None


def _gravity_in_base(quat):
    """``R(quat)ᵀ (0, 0, −1)``: the gravity direction in the base frame, quat (w, x, y, z)."""
    w, x, y, z = quat / jnp.sqrt(quat @ quat)
    return -jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])


def _numbers(value, n: int, what: str, label: str) -> np.ndarray:
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)).copy()
    except (TypeError, ValueError):
        raise SpecError(f"controller spec {label}: policy {what} must be a number or {n} numbers") from None
    if not np.all(np.isfinite(arr)):
        raise SpecError(f"controller spec {label}: policy {what} must be finite")
    return arr


def make(plant: Plant, posture, policy) -> Law:
    """The policy law of ``plant.joints`` (module docstring); `SpecError` in one line for every mismatch."""
    label, j = plant.spec_label, plant.joints
    if not isinstance(policy, dict) or "file" not in policy or set(policy) - set(KEYS):
        raise SpecError(f"controller spec {label}: 'policy' must be a mapping with 'file' (keys: {', '.join(KEYS)})")
    terms = list(policy.get("observation", ["joint_pos", "joint_vel", "previous_action"]))
    base = _base(plant.model)
    for term in terms:
        if term not in TERMS or (term in TERMS[3:] and base is None):
            raise SpecError(f"controller spec {label}: unknown observation term {term!r} for this model "
                            f"(known: {', '.join(TERMS if base else TERMS[:3])})")
    scales = policy.get("scales", {})
    if not isinstance(scales, dict) or set(scales) - set(terms):
        raise SpecError(f"controller spec {label}: policy 'scales' must map observation terms to numbers")
    action = policy.get("action", "torque")
    if action not in ("torque", "position"):
        raise SpecError(f"controller spec {label}: policy 'action' must be torque or position; got {action!r}")
    n = len(j.names)
    sizes = {"joint_pos": n, "joint_vel": n, "previous_action": n, "base_angular_velocity": 3, "projected_gravity": 3}
    scale_of = {t: _numbers(scales.get(t, 1.0), sizes[t], f"scale of {t}", label) for t in terms}
    offset = _numbers(policy.get("action_offset", posture if action == "position" else 0.0), n, "action_offset", label)
    base_dir = pathlib.Path(label).parent if pathlib.Path(label).is_file() else pathlib.Path.cwd()
    path = pathlib.Path(policy["file"]) if pathlib.Path(policy["file"]).is_absolute() else base_dir / policy["file"]
    graph = onnx_jax.load(path, label)
    n_obs = sum(sizes[t] for t in terms)
    if graph.input_shape[-1:] != (n_obs,) or graph.output_shape[-1:] not in ((n,), (-1,)):
        raise SpecError(f"controller spec {label}: observation size mismatch: ONNX policy {path} takes input "
                        f"{graph.input_shape} and gives {graph.output_shape}; the spec declares {n_obs} "
                        f"observations ({' + '.join(f'{t} {sizes[t]}' for t in terms)}) and {n} actions")
    in_shape = tuple(1 if d < 0 else d for d in graph.input_shape)
    posture_j, offset_j, gear_j, act_j = (jnp.asarray(v) for v in (posture, offset, j.gear, j.act))
    scale_j = {t: jnp.asarray(v) for t, v in scale_of.items()}

    def observe(x, c):
        q, v = x[j.qpos], x[plant.nq + j.dof]
        parts = {"joint_pos": q - posture_j, "joint_vel": v, "previous_action": c}
        if base is not None:
            parts["base_angular_velocity"] = x[plant.nq + base[1] + 3:plant.nq + base[1] + 6]
            parts["projected_gravity"] = _gravity_in_base(x[base[0] + 3:base[0] + 7])
        return jnp.concatenate([parts[t] * scale_j[t] for t in terms])

    scale0 = _numbers(policy.get("action_scale", 1.0), n, "action_scale", label)
    params, specs, layer = _tunable(policy, graph, scale0, action, label)

    def step(x, c, params_):
        tuned = {name: params_[key] for key, name in layer.items()}
        a = onnx_jax.evaluate(graph, observe(x, c).reshape(in_shape), tuned).reshape(n)
        u = params_.get("action_scale", scale0) * a + offset_j
        return plant.hold(x).at[act_j].set(u / gear_j if action == "torque" else u), a

    return Law(description=f"ONNX policy {path.name} ({n_obs} observations, {action} actions on {n} joints)",
               step=step, c0=np.zeros(n), state_labels=tuple(f"dc:prev_action:{name}" for name in j.names),
               params=params, param_specs=specs)


def _tunable(policy, graph, scale0: np.ndarray, action: str, label: str):
    """``(params, param_specs, layer)`` of the policy's ``tune`` list (module docstring);
    ``layer`` maps ``last_layer_weight``/``last_layer_bias`` to the graph's constant names (empty unless tuned)."""
    tune = policy.get("tune", ["action_scale"])
    if not isinstance(tune, list) or not all(isinstance(t, str) for t in tune):
        raise SpecError(f"controller spec {label}: policy 'tune' must be a list of names (tunable: {', '.join(TUNABLE)})")
    unknown = [t for t in tune if t not in TUNABLE]
    if unknown:
        raise SpecError(f"controller spec {label}: policy 'tune' names unknown parameter {unknown[0]!r} "
                        f"(tunable: {', '.join(TUNABLE)})")
    if "last_layer_bound" in policy and "last_layer" not in tune:
        raise SpecError(f"controller spec {label}: policy 'last_layer_bound' needs 'last_layer' in 'tune'")
    params, specs, layer = {}, {}, {}
    if "action_scale" in tune:
        unit = "N·m per unit action" if action == "torque" else "rad per unit action"
        params["action_scale"] = scale0
        specs["action_scale"] = ParamSpec(scale0.shape, 0.0, math.inf, unit, "policy action scale per joint")
    if "last_layer" in tune:
        names = onnx_jax.last_layer(graph, label)
        values = [np.asarray(graph.constants[name], dtype=np.float64) for name in names]
        bound = _layer_bound(policy, values, label)
        for key, name, value, what in zip(("last_layer_weight", "last_layer_bias"), names, values, ("weight", "bias")):
            layer[key], params[key] = name, value
            specs[key] = ParamSpec(value.shape, -bound, bound, "1", f"policy last layer {what} ({name!r} in the graph)")
    return params, specs, layer


def _layer_bound(policy, values, label: str) -> float:
    """``last_layer_bound`` (checked: above every entry of the layer), default twice the largest |entry| (1 if 0)."""
    largest = max(float(np.max(np.abs(v), initial=0.0)) for v in values)
    bound = policy.get("last_layer_bound", 2.0 * largest or 1.0)
    if isinstance(bound, bool) or not isinstance(bound, (int, float)) or not (math.isfinite(bound) and bound > largest):
        raise SpecError(f"controller spec {label}: policy 'last_layer_bound' must be a number above the last "
                        f"layer's largest |entry| {largest:.4g}; got {bound!r}")
    return float(bound)
