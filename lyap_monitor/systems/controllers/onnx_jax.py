"""A small interpreter of ONNX graphs in JAX: the ops that exported MLP policies use, float64, differentiable.

`load` reads a graph with the ``onnx`` package (one input, one output; the
initializers become float64 constants); `evaluate` runs its nodes in order
with `OPS`.  An op outside `OPS` is a one-line `SpecError` at load time.
"""
from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from lyap_monitor.systems.controllers.law import SpecError


def _attr(node, name: str, default):
    from onnx import helper
    for a in node.attribute:
        if a.name == name:
            return helper.get_attribute_value(a)
    return default


def _gemm(node, a, b, c=None):
    a = a.T if _attr(node, "transA", 0) else a
    b = b.T if _attr(node, "transB", 0) else b
    y = _attr(node, "alpha", 1.0) * (a @ b)
    return y if c is None else y + _attr(node, "beta", 1.0) * c


def _clip(node, x, lo=None, hi=None):
    lo = _attr(node, "min", -np.inf) if lo is None else lo
    hi = _attr(node, "max", np.inf) if hi is None else hi
    return jnp.clip(x, lo, hi)


OPS = {
    "Gemm": _gemm,
    "MatMul": lambda node, a, b: a @ b,
    "Add": lambda node, a, b: a + b,
    "Sub": lambda node, a, b: a - b,
    "Mul": lambda node, a, b: a * b,
    "Div": lambda node, a, b: a / b,
    "Neg": lambda node, x: -x,
    "Relu": lambda node, x: jax.nn.relu(x),
    "LeakyRelu": lambda node, x: jnp.where(x >= 0, x, _attr(node, "alpha", 0.01) * x),
    "Tanh": lambda node, x: jnp.tanh(x),
    "Sigmoid": lambda node, x: jax.nn.sigmoid(x),
    "Elu": lambda node, x: jax.nn.elu(x, _attr(node, "alpha", 1.0)),
    "Selu": lambda node, x: _attr(node, "gamma", 1.0507009873554805) * jnp.where(
        x > 0, x, _attr(node, "alpha", 1.6732632423543772) * jnp.expm1(jnp.minimum(x, 0.0))),
    "Softplus": lambda node, x: jax.nn.softplus(x),
    "Concat": lambda node, *xs: jnp.concatenate(xs, axis=_attr(node, "axis", 0)),
    "Clip": _clip,
    "Identity": lambda node, x: x,
}


@dataclasses.dataclass(frozen=True)
class Graph:
    """A loaded ONNX graph: ``nodes`` in order, float64 ``constants``, its input and output (name, shape)."""

    nodes: tuple
    constants: dict
    input_name: str
    input_shape: tuple
    output_name: str
    output_shape: tuple


def _shape(value_info) -> tuple:
    dims = value_info.type.tensor_type.shape.dim
    return tuple(int(d.dim_value) if d.HasField("dim_value") else -1 for d in dims)


def load(path: str | pathlib.Path, label: str) -> Graph:
    """Read the ONNX file ``path``; `SpecError` (one line) if unreadable, not one-in one-out, or an op is unknown."""
    try:
        import onnx
        from onnx import numpy_helper
    except ImportError:
        raise SpecError(f"controller spec {label}: an ONNX policy needs the 'onnx' package (pip install onnx)") from None
    try:
        model = onnx.load(str(path))
    except Exception as exc:  # noqa: BLE001 - onnx raises several types for a bad file
        raise SpecError(f"controller spec {label}: cannot read ONNX policy {path}: {' '.join(str(exc).split())}") from None
    graph = model.graph
    constants = {t.name: jnp.asarray(numpy_helper.to_array(t), dtype=jnp.float64) for t in graph.initializer}
    for node in graph.node:
        if node.op_type == "Constant":
            constants[node.output[0]] = jnp.asarray(numpy_helper.to_array(_attr(node, "value", None)), jnp.float64)
        elif node.op_type not in OPS:
            raise SpecError(f"controller spec {label}: ONNX policy {path} uses op {node.op_type!r} (node "
                            f"{node.name or node.output[0]!r}), which lyap_monitor does not evaluate "
                            f"(known: {', '.join(sorted(OPS))})")
    inputs = [i for i in graph.input if i.name not in constants]
    if len(inputs) != 1 or len(graph.output) != 1:
        raise SpecError(f"controller spec {label}: ONNX policy {path} must have one input and one output; has "
                        f"{len(inputs)} and {len(graph.output)}")
    return Graph(nodes=tuple(n for n in graph.node if n.op_type != "Constant"), constants=constants,
                 input_name=inputs[0].name, input_shape=_shape(inputs[0]), output_name=graph.output[0].name,
                 output_shape=_shape(graph.output[0]))


def last_layer(graph: Graph, label: str) -> tuple[str, str]:
    """The names of the constants of the graph's last affine layer, ``(weight, bias)``.

    The last layer is the last ``Gemm`` (weight ``B``, bias ``C``) or ``MatMul`` (weight its second
    input, bias the constant of the ``Add`` on its output); ops after it (an activation, Clip,
    Identity) stay as they are.  A `SpecError` (one line) if it has no constant weight and bias.
    """
    for k in range(len(graph.nodes) - 1, -1, -1):
        node = graph.nodes[k]
        if node.op_type not in ("Gemm", "MatMul"):
            continue
        weight = node.input[1] if len(node.input) > 1 else ""
        if node.op_type == "Gemm":
            bias = node.input[2] if len(node.input) > 2 else ""
        else:
            adds = [n for n in graph.nodes[k + 1:] if n.op_type == "Add" and node.output[0] in n.input]
            bias = next((i for n in adds[:1] for i in n.input if i != node.output[0]), "")
        if weight in graph.constants and bias in graph.constants:
            return weight, bias
        break
    raise SpecError(f"controller spec {label}: tune: last_layer needs a last affine layer with a constant weight "
                    "and bias (Gemm with B and C, or MatMul then Add) in the ONNX policy")


def evaluate(graph: Graph, x: jax.Array, constants=None) -> jax.Array:
    """The graph's output for the input ``x`` (its declared shape, batch dimensions included), float64.

    ``constants``: optional ``{name: array}`` replacing initializers of the same name (traced: a
    tuned last layer, `last_layer`).
    """
    values = {**graph.constants, **(constants or {})}
    values[graph.input_name] = x
    for node in graph.nodes:
        args = [values[name] if name else None for name in node.input]
        while args and args[-1] is None:
            args.pop()
        values[node.output[0]] = OPS[node.op_type](node, *args)
    return values[graph.output_name]
