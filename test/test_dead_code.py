"""`lyap_monitor.dead_code.without_dead_code`: same values and derivatives, fewer equations to transform."""
import jax
import jax.numpy as jnp
import numpy as np

import lyap_monitor  # noqa: F401  (float64)
from lyap_monitor.dead_code import without_dead_code


def _with_dead_code(x, params):
    unused = jnp.exp(jnp.sin(x) ** 2 + jnp.cos(params["a"])).sum()  # no output depends on it
    del unused
    return {"y": x * params["a"] + jnp.tanh(x), "z": jnp.cumsum(x) * params["b"]}


def test_values_derivatives_and_equations():
    lean = without_dead_code(_with_dead_code)
    x = jnp.linspace(-1.0, 1.0, 5)
    params = {"a": jnp.asarray(0.3), "b": jnp.asarray(2.0)}
    for got, want in ((lean(x, params), _with_dead_code(x, params)),
                      (jax.jacfwd(lean, argnums=(0, 1))(x, params),
                       jax.jacfwd(_with_dead_code, argnums=(0, 1))(x, params)),
                      (jax.vmap(lean, in_axes=(0, None))(jnp.stack([x, -x]), params),
                       jax.vmap(_with_dead_code, in_axes=(0, None))(jnp.stack([x, -x]), params))):
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-15, atol=0), got, want)
    n_eqns = [len(jax.make_jaxpr(f)(x, params).jaxpr.eqns) for f in (lean, _with_dead_code)]
    assert n_eqns[0] < n_eqns[1] - 3, n_eqns
