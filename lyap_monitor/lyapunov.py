"""Lyapunov spectra of discrete maps: the numerical core (pure JAX, no ROS, no MuJoCo).

Units
-----
``dt`` is the number of seconds per application of the map.  Every estimator
returns exponents **per second** (``exponents``) and **per step**
(``exponents_per_step = exponents * dt``), sorted in descending order.  The
robustness metric of the paper is their sum, L_λ = 1ᵀλ.

Estimators over a sequence of Jacobians ``J`` of shape ``(N, d, d)``
-----------------------------------------------------------------------
* ``"qr"`` (default): the Benettin / QR method.  An orthonormal basis is
  carried through ``Q_{i+1} R_{i+1} = J_i Q_i`` and ``λ_j = mean_i log|R_jj|``.
  These are the Lyapunov exponents.
* ``"svd"``: the paper's Algorithm 1, the per-step singular values of
  ``J_iᵀ J_i`` averaged in log space.  **Only its sum is a Lyapunov quantity**
  (``Σ_j log σ_j(J_i) = log|det J_i|``); the individual values are
  "instantaneous" exponents that depend on coordinates (a damped oscillator
  with exponents (−0.2, −0.2) gives about (+1.3, −1.7)).
* `log_det_sum`: the sum alone, through ``slogdet`` — the cheapest exact L_λ.

Invalid Jacobians
-----------------
A Jacobian with a NaN or inf entry, or one that is singular (some
``log|R_jj| = -inf``), is excluded from the averages and counted in
``n_dropped``; with ``"qr"`` the basis is left as it was, so a bad sample never
poisons later ones.
"""
from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from lyap_monitor.choices import METHODS  # noqa: F401  (re-exported: "qr", "svd")

# XLA options for the small programs that sit beside MuJoCo C (the streaming estimator, the fd
# backend's controller derivative): XLA:CPU's legacy emitters compile them in about half the time
# of its MLIR fusion emitters at the same or 12 % more run time (docs/design.md#small-programs-compile-options).
SMALL_PROGRAM_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


class Spectrum(NamedTuple):
    """Result of a spectrum estimate.

    Attributes:
      exponents: ``(d,)`` per second, descending.
      exponents_per_step: ``(d,)`` per step (= exponents × dt), descending.
      sum: L_λ per second (sum of ``exponents``).
      sum_per_step: L_λ per step.
      n_used: number of Jacobians that entered the averages.
      n_dropped: number of non-finite or singular Jacobians excluded.
      dt: seconds per step.
      method: ``"qr"`` or ``"svd"``.
    """

    exponents: np.ndarray
    exponents_per_step: np.ndarray
    sum: float
    sum_per_step: float
    n_used: int
    n_dropped: int
    dt: float
    method: str


def _check_jacobians(jacobians, dt: float) -> jax.Array:
    jacobians = jnp.asarray(jacobians, dtype=jnp.float64)
    if jacobians.ndim != 3 or jacobians.shape[1] != jacobians.shape[2]:
        raise ValueError(f"jacobians must have shape (N, d, d); got {tuple(jacobians.shape)}")
    if jacobians.shape[0] == 0 or jacobians.shape[1] == 0:
        raise ValueError(f"jacobians must be non-empty; got shape {tuple(jacobians.shape)}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds per step; got {dt!r}")
    return jacobians


def _check_basis(basis, d: int) -> jax.Array:
    if basis is None:
        return jax.device_put(np.eye(d))  # built by numpy and put: no XLA program to compile
    basis = jnp.asarray(basis, dtype=jnp.float64)
    if basis.shape != (d, d):
        raise ValueError(f"basis must have shape ({d}, {d}); got {tuple(basis.shape)}")
    return basis


_GRAM_SCHMIDT_MAX_DIM = 8


def _gram_schmidt(a: jax.Array):
    """Gram–Schmidt QR of a small ``(d, d)`` matrix, twice: ``(Q, |diag R|)``.

    Each column is orthogonalised against the previous ones in two modified
    Gram–Schmidt passes ("twice is enough"), so ``Q`` stays orthonormal to
    working precision even for nearly rank-deficient ``a``.  Unrolled in plain
    XLA ops, this is faster inside a ``scan`` than the LAPACK call for d ≤ 8.
    An exactly rank-deficient ``a`` gives NaN, which the caller treats as invalid.
    """
    columns, norms = [], []
    for j in range(a.shape[1]):
        v = a[:, j]
        for q in columns + columns:
            v = v - jnp.dot(q, v) * q
        norm = jnp.sqrt(jnp.dot(v, v))
        columns.append(v / norm)
        norms.append(norm)
    return jnp.stack(columns, axis=1), jnp.stack(norms)


def _qr_abs_diag(a: jax.Array):
    """``(Q, |diag R|)`` of the QR decomposition of a square matrix.

    A direction whose ``|R_jj|`` is below 64 ε of its column's norm is
    numerically singular: its ``|R_jj|`` is reported as 0 (log = −inf), so the
    step is dropped rather than its rounding noise taken as a direction.
    """
    if a.shape[0] <= _GRAM_SCHMIDT_MAX_DIM:
        q, r_diag = _gram_schmidt(a)
    else:
        q, r = jnp.linalg.qr(a)
        r_diag = jnp.abs(jnp.diagonal(r))
    floor = 64 * jnp.finfo(a.dtype).eps * jnp.linalg.norm(a, axis=0)
    return q, jnp.where(r_diag > floor, r_diag, 0.0)


def _qr_step(basis: jax.Array, jacobian: jax.Array):
    """One Benettin step.  Returns (new basis, log|R_jj| (d,), valid flag)."""
    q, r_diag = _qr_abs_diag(jacobian @ basis)
    log_r = jnp.log(r_diag)
    valid = jnp.all(jnp.isfinite(jacobian)) & jnp.all(jnp.isfinite(log_r))
    return jnp.where(valid, q, basis), jnp.where(valid, log_r, 0.0), valid


@jax.jit
def qr_log_r(jacobians: jax.Array, basis: jax.Array):
    """Per-step ``log|R_jj|`` of the QR method, with the basis carried through.

    Args:
      jacobians: ``(N, d, d)``.
      basis: ``(d, d)`` orthonormal starting basis.

    Returns:
      ``(final_basis (d, d), log_r (N, d), valid (N,) bool)``; rows of invalid
      steps are zero.
    """
    def body(q, jac):
        q, log_r, valid = _qr_step(q, jac)
        return q, (log_r, valid)

    basis, (log_r, valid) = jax.lax.scan(body, basis, jacobians)
    return basis, log_r, valid


@jax.jit
def svd_log_sigma(jacobians: jax.Array):
    """Per-step ``½ log eig(JᵀJ)`` of the paper's Algorithm 1, parallel over steps.

    The eigenvalues of ``JᵀJ`` are the squared singular values of ``J``; they
    are computed from ``J`` itself, which avoids squaring its condition number.

    Returns:
      ``(half_log_sigma (N, d) descending per row, valid (N,) bool)``.
    """
    sigma = jnp.linalg.svd(jacobians, compute_uv=False)
    log_sigma = jnp.log(sigma)
    valid = jnp.all(jnp.isfinite(jacobians), axis=(1, 2)) & jnp.all(jnp.isfinite(log_sigma), axis=1)
    return jnp.where(valid[:, None], log_sigma, 0.0), valid


@jax.jit
def log_abs_det(jacobians: jax.Array):
    """``log|det J_i|`` for each of ``(N, d, d)``; returns ``(values (N,), valid (N,))``."""
    _, logdet = jnp.linalg.slogdet(jacobians)
    valid = jnp.all(jnp.isfinite(jacobians), axis=(1, 2)) & jnp.isfinite(logdet)
    return jnp.where(valid, logdet, 0.0), valid


def _summarise(per_step_rows: np.ndarray, valid: np.ndarray, dt: float, method: str) -> Spectrum:
    n_used = int(valid.sum())
    n_dropped = int(valid.size - n_used)
    d = per_step_rows.shape[1]
    if n_used == 0:
        per_step = np.full(d, np.nan)
    else:
        per_step = np.sort(per_step_rows.sum(axis=0) / n_used)[::-1]
    return Spectrum(
        exponents=per_step / dt,
        exponents_per_step=per_step,
        sum=float(per_step.sum() / dt),
        sum_per_step=float(per_step.sum()),
        n_used=n_used,
        n_dropped=n_dropped,
        dt=float(dt),
        method=method,
    )


def spectrum_from_jacobians(jacobians, dt: float, *, method: str = "qr", basis=None) -> Spectrum:
    """Lyapunov spectrum from a sequence of tangent-map Jacobians.

    Args:
      jacobians: ``(N, d, d)`` array, ``J_i = dΦ(x_i)``, in trajectory order.
      dt: seconds per step.
      method: ``"qr"`` (Lyapunov exponents) or ``"svd"`` (the paper's
        Algorithm 1; only the sum is meaningful).
      basis: optional ``(d, d)`` orthonormal starting basis for ``"qr"``
        (identity by default).

    Returns:
      A `Spectrum`.  All-invalid input gives NaN exponents and ``n_used = 0``.

    Raises:
      ValueError: on a wrong shape, a non-positive ``dt`` or an unknown method.
    """
    jacobians = _check_jacobians(jacobians, dt)
    if method == "qr":
        _, rows, valid = qr_log_r(jacobians, _check_basis(basis, jacobians.shape[1]))
    elif method == "svd":
        rows, valid = svd_log_sigma(jacobians)
    else:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    return _summarise(np.asarray(rows), np.asarray(valid), dt, method)


def log_det_sum(jacobians, dt: float) -> tuple[float, int]:
    """L_λ per second from ``slogdet``, and the number of dropped Jacobians.

    ``Σ_j λ_j = mean_i log|det J_i| / dt`` exactly, whatever the basis.
    """
    jacobians = _check_jacobians(jacobians, dt)
    values, valid = log_abs_det(jacobians)
    valid = np.asarray(valid)
    n_used = int(valid.sum())
    total = float(np.asarray(values).sum() / n_used / dt) if n_used else float("nan")
    return total, int(valid.size - n_used)


# ---------------------------------------------------------------------------
# Model-level entry points
# ---------------------------------------------------------------------------

def tangent_jacobian(step_fn: Callable, x: jax.Array, retract=None, difference=None) -> jax.Array:
    """``dΦ(x)`` in the tangent space: ``d/dδ [Φ(x ⊕ δ) ⊖ Φ(x)]`` at ``δ = 0``.

    With ``retract``/``difference`` left out, the state space is Euclidean and
    this is ``jax.jacfwd(step_fn)(x)``.  (`step_and_tangent_jacobian` without its ``Φ(x)``.)
    """
    return step_and_tangent_jacobian(step_fn, x, retract, difference)[1]


def step_and_tangent_jacobian(step_fn: Callable, x: jax.Array, retract=None,
                              difference=None) -> tuple[jax.Array, jax.Array]:
    """``(Φ(x) (n,), dΦ(x) (d, d))`` from one evaluation of the step and its tangents.

    ``dΦ(x)`` is `tangent_jacobian`'s, by the chain rule: with ``y = Φ(x)``,
    ``d/dδ [Φ(x ⊕ δ) ⊖ y] = D₁(⊖)(y, y) · d/dδ Φ(x ⊕ δ)``, so the step runs
    once (its primal shared by the ``d`` tangents) and ``⊖`` is differentiated
    on its own: a smaller program (docs/design.md#compile-time-of-the-co-design-loss-issue-15-item-5).
    On the state manifold it is the definition, and so are its derivatives
    along the manifold and in the step's parameters; off it (a quaternion of
    norm ≠ 1, which ``x ⊕ 0`` normalises) the two extensions differ.
    """
    if retract is None:
        jac, x_next = jax.jacfwd(lambda y: (step_fn(y),) * 2, has_aux=True)(x)
        return x_next, jac
    n_tangent = difference(x, x).shape[0]
    moved, x_next = jax.jacfwd(lambda delta: (step_fn(retract(x, delta)),) * 2, has_aux=True)(
        jnp.zeros(n_tangent, dtype=x.dtype))
    minus_next = lambda a: difference(a, x_next)  # noqa: E731
    jac = jax.vmap(lambda column: jax.jvp(minus_next, (x_next,), (column,))[1], in_axes=1, out_axes=1)(moved)
    return x_next, jac


def _bind(step_fn, params):
    """``x -> step_fn(x)``, or ``x -> step_fn(x, params)`` when params are given."""
    if params is None:
        return step_fn
    return lambda x: step_fn(x, params)


def rollout(step_fn: Callable, x0, n_steps: int, params=None):
    """States ``x_0 … x_{n-1}`` ``(n, state_dim)`` and the final ``x_n`` of ``x -> step_fn(x[, params])``.

    The package's one rollout scan: traceable (no jit of its own), so it
    serves inside jitted, vmapped and differentiated code alike.
    """
    step_fn = _bind(step_fn, params)

    def body(x, _):
        return step_fn(x), x
    x_final, states = jax.lax.scan(body, x0, None, length=n_steps)
    return states, x_final


@functools.partial(jax.jit, static_argnames=("step_fn", "n_steps"))
def advance(step_fn: Callable, params, x0, n_steps: int):
    """The state ``x_n`` after ``n_steps`` steps of ``step_fn(x, params)`` from ``x0`` (jitted; traced params)."""
    return rollout(step_fn, x0, n_steps, params)[1]


@functools.partial(jax.jit, static_argnames=("step_fn", "n_steps", "retract", "difference"))
def _qr_fused(step_fn, params, x0, basis, n_steps, retract, difference):
    """Rollout and QR in one scan: memory O(d²), independent of ``n_steps``."""
    step_fn = _bind(step_fn, params)

    def body(carry, _):
        x, q = carry
        x_next, jac = step_and_tangent_jacobian(step_fn, x, retract, difference)
        q, log_r, valid = _qr_step(q, jac)
        return (x_next, q), (log_r, valid)
    (x_final, basis), (rows, valid) = jax.lax.scan(body, (x0, basis), None, length=n_steps)
    return x_final, basis, rows, valid


def exponents_per_step(step_fn: Callable, x0, n_steps: int, *, params=None, retract=None,
                       difference=None) -> tuple[jax.Array, jax.Array]:
    """Traceable QR spectrum from ``x0``, for use inside ``vmap``/``shard_map``.

    Returns:
      ``(exponents_per_step (d,), n_valid ())``: per-step exponents in
      Lyapunov index order (descending once converged; sort for display) and
      the number of valid Jacobians.  Divide by dt for per second.
    """
    x0 = jnp.asarray(x0, dtype=jnp.float64)
    d = x0.shape[0] if retract is None else difference(x0, x0).shape[0]
    _, _, rows, valid = _qr_fused(step_fn, params, x0, jnp.eye(d), n_steps, retract, difference)
    n_valid = valid.sum()
    return rows.sum(axis=0) / jnp.maximum(n_valid, 1), n_valid


@functools.partial(jax.jit, static_argnames=("step_fn", "n_steps", "retract", "difference"))
def _jacobians_parallel(step_fn, params, x0, n_steps, retract, difference):
    """Algorithm 1, lines 2–6: rollout first, then every Jacobian at once (vmap)."""
    step_fn = _bind(step_fn, params)
    states, x_final = rollout(step_fn, x0, n_steps)
    jacs = jax.vmap(lambda x: tangent_jacobian(step_fn, x, retract, difference))(states)
    return x_final, jacs


def lyapunov_spectrum(step_fn: Callable, x0, n_steps: int, *, dt: float, transient_steps: int = 0,
                      method: str = "qr", parallel: bool = False, params=None,
                      retract=None, difference=None) -> Spectrum:
    """Lyapunov spectrum of the autonomous map ``x -> step_fn(x)`` from ``x0``.

    Args:
      step_fn: pure JAX function ``x (n,) -> x_next (n,)``, or
        ``(x, params) -> x_next`` when ``params`` is given.  It is a static
        argument of the compiled code: the same function object reuses the
        compilation.
      params: optional pytree of parameters θ passed to ``step_fn``; they are
        traced, so new values do not recompile.
      x0: initial state ``(n,)``.
      n_steps: number of Jacobians averaged (after the transient).
      dt: seconds per step.
      transient_steps: steps discarded first.  With ``"qr"`` the basis is
        propagated through them too, so that it is aligned when averaging starts.
      method: ``"qr"`` or ``"svd"`` (see the module docstring).
      parallel: follow Algorithm 1 literally — roll out all ``n_steps`` states
        first, then compute all Jacobians in parallel with ``vmap``
        (memory O(n_steps·d²)).  Otherwise rollout, Jacobian and QR are fused
        in one scan (memory O(d²)).  ``"svd"`` always uses the parallel form.
      retract, difference: manifold operations for non-Euclidean states (see
        `lyap_monitor.systems.base`); ``None`` for R^n.

    Returns:
      A `Spectrum` (per second and per step, descending).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    if int(n_steps) < 1 or int(transient_steps) < 0:
        raise ValueError(f"need n_steps >= 1 and transient_steps >= 0; got {n_steps}, {transient_steps}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds per step; got {dt!r}")
    x = jnp.asarray(x0, dtype=jnp.float64)
    d = int(jnp.shape(x)[0]) if retract is None else int(difference(x, x).shape[0])
    basis = jnp.eye(d)
    if transient_steps:
        if method == "qr":
            x, basis, _, _ = _qr_fused(step_fn, params, x, basis, int(transient_steps),
                                       retract, difference)
        else:
            x = advance(step_fn, params, x, int(transient_steps))
    if method == "qr" and not parallel:
        _, _, rows, valid = _qr_fused(step_fn, params, x, basis, int(n_steps), retract, difference)
        return _summarise(np.asarray(rows), np.asarray(valid), dt, method)
    _, jacs = _jacobians_parallel(step_fn, params, x, int(n_steps), retract, difference)
    return spectrum_from_jacobians(jacs, dt, method=method, basis=basis)


# ---------------------------------------------------------------------------
# Streaming, windowed estimator (the monitor's core)
# ---------------------------------------------------------------------------

class StreamState(NamedTuple):
    """State of the streaming QR estimator; an immutable pytree.

    Attributes:
      basis: ``(d, d)`` orthonormal basis carried across windows.
      ring: ``(W, d)`` per-step ``log|R_jj|`` of the last W steps.
      ring_valid: ``(W,)`` bool, whether each ring slot holds a valid step.
      ring_pos: index of the next slot to write.
      total: ``(d,)`` sum of ``log|R_jj|`` since the start (valid steps).
      n_used, n_dropped: counts since the start.
      block: ``(d,)`` running sum over the current batch-means block.
      block_n: valid steps in the current block (block length = W steps, counted
        with dropped ones).
      block_steps: steps (valid or not) in the current block.
      n_blocks: completed blocks.
      block_mean, block_m2: ``(d+1,)`` Welford mean and M2 of the completed
        blocks' per-step means (the last entry is their sum).
    """

    basis: jax.Array
    ring: jax.Array
    ring_valid: jax.Array
    ring_pos: jax.Array
    total: jax.Array
    n_used: jax.Array
    n_dropped: jax.Array
    block: jax.Array
    block_n: jax.Array
    block_steps: jax.Array
    n_blocks: jax.Array
    block_mean: jax.Array
    block_m2: jax.Array


class WindowEstimate(NamedTuple):
    """What one `stream_update` reports (numpy, per second unless stated).

    Exponents are ordered by Lyapunov index j (the j-th column of the carried
    QR basis).  That order is descending for converged estimates; a short
    window's finite-time values may be out of order, and are deliberately not
    re-sorted, so that the mean of consecutive windows equals the cumulative
    spectrum exactly.

    Attributes:
      exponents: ``(d,)`` finite-time spectrum of the last W steps.
      sum: L_λ of the window.
      cumulative: ``(d,)`` spectrum since the start (or the last reset).
      cumulative_sum: L_λ since the start.
      cumulative_stderr: ``(d,)`` batch-means standard error of ``cumulative``
        (blocks of W steps; NaN until two blocks are complete).
      cumulative_sum_stderr: standard error of ``cumulative_sum``.
      n_window: valid steps in the window.
      n_dropped_update: Jacobians dropped in this update.
      n_used, n_dropped: totals since the start.
    """

    exponents: np.ndarray
    sum: float
    cumulative: np.ndarray
    cumulative_sum: float
    cumulative_stderr: np.ndarray
    cumulative_sum_stderr: float
    n_window: int
    n_dropped_update: int
    n_used: int
    n_dropped: int


def stream_init(d: int, window: int, basis=None) -> StreamState:
    """Empty estimator for ``d``-dimensional tangent maps and windows of ``window`` steps."""
    if int(d) < 1 or int(window) < 1:
        raise ValueError(f"need d >= 1 and window >= 1; got d={d}, window={window}")
    d, window = int(d), int(window)
    zeros = lambda *shape, dtype=np.float64: jax.device_put(np.zeros(shape, dtype))  # noqa: E731 (no XLA program)
    return StreamState(
        basis=_check_basis(basis, d),
        ring=zeros(window, d), ring_valid=zeros(window, dtype=bool),
        ring_pos=zeros(dtype=np.int64), total=zeros(d), n_used=zeros(dtype=np.int64),
        n_dropped=zeros(dtype=np.int64), block=zeros(d), block_n=zeros(dtype=np.int64),
        block_steps=zeros(dtype=np.int64), n_blocks=zeros(dtype=np.int64),
        block_mean=zeros(d + 1), block_m2=zeros(d + 1),
    )


def _svd_step(basis: jax.Array, jacobian: jax.Array):
    """One step of the paper's per-step estimator; the basis is not used."""
    log_sigma, valid = svd_log_sigma(jacobian[None])
    return basis, log_sigma[0], valid[0]


def _stream_step(state: StreamState, jacobian: jax.Array, method: str) -> StreamState:
    """Advance the estimator by one Jacobian (d, d)."""
    basis, log_r, valid = (_qr_step if method == "qr" else _svd_step)(state.basis, jacobian)
    window = state.ring.shape[0]
    block = state.block + log_r
    block_n = state.block_n + valid
    block_steps = state.block_steps + 1
    # Close the block after W steps: fold its per-step mean into Welford's statistics.
    close = (block_steps >= window) & (block_n > 0)
    block_value = jnp.concatenate([block, block.sum()[None]]) / jnp.maximum(block_n, 1)
    n_blocks = state.n_blocks + close
    delta = block_value - state.block_mean
    mean = jnp.where(close, state.block_mean + delta / jnp.maximum(n_blocks, 1), state.block_mean)
    m2 = jnp.where(close, state.block_m2 + delta * (block_value - mean), state.block_m2)
    reset_block = block_steps >= window
    return StreamState(
        basis=basis,
        ring=state.ring.at[state.ring_pos].set(log_r),
        ring_valid=state.ring_valid.at[state.ring_pos].set(valid),
        ring_pos=(state.ring_pos + 1) % window,
        total=state.total + log_r,
        n_used=state.n_used + valid,
        n_dropped=state.n_dropped + (~valid),
        block=jnp.where(reset_block, 0.0, block),
        block_n=jnp.where(reset_block, 0, block_n),
        block_steps=jnp.where(reset_block, 0, block_steps),
        n_blocks=n_blocks, block_mean=mean, block_m2=m2,
    )


@functools.partial(jax.jit, static_argnames="method", compiler_options=SMALL_PROGRAM_OPTIONS)
def _stream_scan(state: StreamState, jacobians: jax.Array, method: str) -> StreamState:
    return jax.lax.scan(lambda s, j: (_stream_step(s, j, method), None), state, jacobians)[0]


def stream_update(state: StreamState, jacobians, dt: float,
                  method: str = "qr") -> tuple[StreamState, WindowEstimate]:
    """Feed the next Jacobians (in trajectory order) and report the window.

    Call it once per hop with the ``(hop, d, d)`` Jacobians of the states that
    arrived since the last call; the reported window is the last W steps
    (fewer until W have arrived).  The compiled update is reused as long as the
    hop length stays the same.

    Args:
      state: from `stream_init` or a previous `stream_update`.
      jacobians: ``(n, d, d)``.
      dt: seconds per step.
      method: ``"qr"`` (Lyapunov exponents) or ``"svd"`` (the paper's per-step
        estimator: only the window sums are Lyapunov quantities).

    Returns:
      ``(new_state, WindowEstimate)``; ``state`` itself is not modified.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    jacobians = _check_jacobians(jacobians, dt)
    d = state.basis.shape[0]
    if jacobians.shape[1] != d:
        raise ValueError(f"jacobians must be (n, {d}, {d}) for this estimator; got {tuple(jacobians.shape)}")
    new = _stream_scan(state, jacobians, method)
    return new, window_estimate(new, dt, n_dropped_before=int(state.n_dropped))


def window_estimate(state: StreamState, dt: float, n_dropped_before: int | None = None) -> WindowEstimate:
    """Summarise ``state`` (see `WindowEstimate`) without advancing it."""
    ring = np.asarray(state.ring)
    ring_valid = np.asarray(state.ring_valid)
    n_window = int(ring_valid.sum())
    n_used = int(state.n_used)
    n_dropped = int(state.n_dropped)
    d = ring.shape[1]
    window = ring.sum(axis=0) / n_window / dt if n_window else np.full(d, np.nan)
    cumulative = np.asarray(state.total) / n_used / dt if n_used else np.full(d, np.nan)
    n_blocks = int(state.n_blocks)
    if n_blocks >= 2:
        # M2 >= 0 exactly; rounding can leave -1e-30 when every block is equal
        stderr = np.sqrt(np.maximum(np.asarray(state.block_m2), 0.0) / (n_blocks - 1) / n_blocks) / dt
    else:
        stderr = np.full(d + 1, np.nan)
    return WindowEstimate(
        exponents=window,
        sum=float(window.sum()),
        cumulative=cumulative,
        cumulative_sum=float(cumulative.sum()),
        cumulative_stderr=stderr[:d],
        cumulative_sum_stderr=float(stderr[d]),
        n_window=n_window,
        n_dropped_update=n_dropped - (n_dropped if n_dropped_before is None else n_dropped_before),
        n_used=n_used,
        n_dropped=n_dropped,
    )


# ---------------------------------------------------------------------------
# L_λ of a window from a stratified random subsample of its states
# ---------------------------------------------------------------------------
# L_λ of a window is the mean of per-state terms ℓ_i = log|det dΦ(x_i)| / dt: any random subset of the
# window's states estimates it without bias, with no chain of Jacobians.  Reasons and coverage:
# docs/monitor.md#a-latency-budget-instead-of-a-backlog.

PER_STRATUM = 2  # states drawn per stratum: the fewest that give a within-stratum variance


def stratified_sample(n: int, m: int, key) -> tuple[np.ndarray, np.ndarray]:
    """A stratified random sample of ``m`` of ``n`` consecutive states, a pure function of ``key``.

    The ``n`` states are cut into ``k = m // 2`` contiguous strata of nearly
    equal size (``np.array_split``); two states are drawn without replacement
    in each (three in the first when ``m`` is odd).  ``m >= n`` takes every
    state, in one stratum.

    Args:
      n: states in the block.
      m: states to draw (at least ``min(n, 2)``).
      key: sequence of non-negative integers seeding ``numpy.random.SeedSequence``
        (the same key gives the same sample on every machine).

    Returns:
      ``(indices (min(m, n),) ascending, strata (n,))``: the drawn states and
      every state's stratum label ``0 … k-1``.
    """
    n, m = int(n), int(m)
    if n < 1 or m < min(n, PER_STRATUM):
        raise ValueError(f"need n >= 1 and m >= min(n, {PER_STRATUM}); got n={n}, m={m}")
    if m >= n:
        return np.arange(n), np.zeros(n, dtype=np.int64)
    k = m // PER_STRATUM
    sizes = np.array([len(s) for s in np.array_split(np.arange(n), k)])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    draws = np.full(k, PER_STRATUM)
    draws[0] += m - PER_STRATUM * k
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(v) for v in key])))
    u = rng.random((k, int(sizes.max())))
    u[np.arange(sizes.max())[None, :] >= sizes[:, None]] = np.inf  # past each stratum's end
    order = np.argsort(u, axis=1, kind="stable")
    picked = [starts[h] + order[h, :draws[h]] for h in range(k)]
    return np.sort(np.concatenate(picked)), np.repeat(np.arange(k, dtype=np.int64), sizes)


class SampledWindow(NamedTuple):
    """The per-state terms of the last W states of a run, for `stratified_estimate`; immutable.

    Attributes:
      ell: ``(W,)`` ``log|det dΦ(x_i)| / dt`` [1/s] where computed and valid, else 0.
      computed: ``(W,)`` whether the state's Jacobian was computed.
      valid: ``(W,)`` computed and finite (non-singular).
      stratum: ``(W,)`` stratum label, unique over the run (increasing with time).
      n: states held (at most W).
      pos: next slot to write.
      next_label: first stratum label of the next block.
    """

    ell: np.ndarray
    computed: np.ndarray
    valid: np.ndarray
    stratum: np.ndarray
    n: int
    pos: int
    next_label: int


class SampledL(NamedTuple):
    """`stratified_estimate` of a window: L_λ [1/s], its standard error [1/s], the fraction of states computed."""

    value: float
    stderr: float
    fraction: float
    n_states: int


def sampled_init(window: int) -> SampledWindow:
    """An empty `SampledWindow` of ``window`` states."""
    w = int(window)
    return SampledWindow(np.zeros(w), np.zeros(w, bool), np.zeros(w, bool), np.zeros(w, np.int64), 0, 0, 0)


def sampled_update(win: SampledWindow, strata: np.ndarray, indices: np.ndarray, log_det: np.ndarray,
                   valid: np.ndarray, dt: float) -> SampledWindow:
    """``win`` with the next block appended: ``strata (n,)`` of `stratified_sample`, the computed
    ``indices (m,)``, their ``log|det dΦ| (m,)`` per step and ``valid (m,)``."""
    n, w = strata.shape[0], win.ell.shape[0]
    ell, computed, ok, stratum = (np.zeros(n), np.zeros(n, bool), np.zeros(n, bool), strata + win.next_label)
    computed[indices] = True
    ok[indices] = valid
    ell[indices] = np.where(valid, log_det, 0.0) / dt
    slots = (win.pos + np.arange(n)) % w
    arrays = [a.copy() for a in (win.ell, win.computed, win.valid, win.stratum)]
    for a, new in zip(arrays, (ell, computed, ok, stratum)):
        a[slots] = new[-w:] if n > w else new
    return SampledWindow(*arrays, min(w, win.n + n), int((win.pos + n) % w), int(stratum.max()) + 1)


def stratified_estimate(win: SampledWindow) -> SampledL:
    """The window's L_λ from its computed states, and the standard error of that estimate.

    The stratified estimator ``Σ_h w_h ȳ_h`` over the strata in the window
    (``ȳ_h`` the mean of the stratum's valid computed terms, ``w_h`` its share
    of the window's valid states, estimated from the computed ones), with the
    variance ``Σ_h w_h² (1 − m_h/N_h) s_h² / m_h`` (``s_h²`` the within-stratum
    sample variance; a fully computed stratum adds nothing, so a fully
    computed window is the exact mean with standard error 0).  A stratum cut
    by the window's start with a single computed state borrows ``s²`` of the
    nearest stratum; one with none is left out.  NaN for an empty window.
    """
    held = slice(0, win.n)
    labels, inv = np.unique(win.stratum[held], return_inverse=True)
    comp, ok, ell = win.computed[held], win.valid[held], win.ell[held]
    size = np.bincount(inv, minlength=labels.size).astype(float)
    n_comp = np.bincount(inv, comp, minlength=labels.size)
    n_ok = np.bincount(inv, ok, minlength=labels.size)
    used = n_ok > 0
    if not used.any():
        return SampledL(float("nan"), float("nan"), float(comp.mean()) if win.n else 0.0, win.n)
    mean = np.bincount(inv, ell, minlength=labels.size) / np.maximum(n_ok, 1)
    dev = np.where(ok, ell - mean[inv], 0.0)
    s2 = np.bincount(inv, dev * dev, minlength=labels.size) / np.maximum(n_ok - 1, 1)
    full = n_comp == size
    own = used & (n_ok >= PER_STRATUM)
    borrow = used & ~full & ~own
    if borrow.any():
        if not own.any():
            return _summary(mean, size, n_comp, n_ok, used, None, comp, win.n)
        donors = np.flatnonzero(own)
        nearest = donors[np.abs(np.flatnonzero(borrow)[:, None] - donors[None, :]).argmin(axis=1)]
        s2 = s2.copy()
        s2[borrow] = s2[nearest]
    return _summary(mean, size, n_comp, n_ok, used, s2, comp, win.n)


def _summary(mean, size, n_comp, n_ok, used, s2, comp, n_states) -> SampledL:
    """`SampledL` from per-stratum statistics (``s2`` None: standard error unknown, NaN)."""
    est_size = np.where(used, size * n_ok / np.maximum(n_comp, 1), 0.0)  # valid states, estimated
    w = est_size / est_size.sum()
    value = float(np.sum(w[used] * mean[used]))
    if s2 is None:
        stderr = float("nan")
    else:
        fpc = np.where(used, 1.0 - n_ok / np.maximum(est_size, 1e-300), 0.0)
        stderr = float(np.sqrt(max(0.0, np.sum((w * w * np.maximum(fpc, 0.0) * s2 / np.maximum(n_ok, 1))[used]))))
    return SampledL(value, stderr, float(comp.mean()), int(n_states))
