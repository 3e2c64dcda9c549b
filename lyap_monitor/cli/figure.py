"""``lyap figure vanderpol|spider-gains --out DIR``: the paper's two figures, as PNG (matplotlib, Agg).

vanderpol
    Running QR estimates of (λ1, λ2) [1/s] against the number of steps for
    ``--ics`` random initial conditions (uniform in [−3, 3]², seed 0), vmapped
    over the initial conditions in one fused scan (blocks of 100 steps: the
    cumulative log|R| is sampled once per block), next to the phase portrait.
    Default 100 ICs × 100 s at dt = 1e-3 s (the paper's setting).

spider-gains
    L_λ [1/s] of the spider dropped from 1 m over ``--steps`` steps (default
    its 2 s horizon), on a ``--grid`` × ``--grid`` grid of (kp, kd), log-spaced
    over kp ∈ [2, 150] N·m/rad and kd ∈ [0.1, 6] N·m·s/rad; heatmap next to the
    torso-height trajectories.  `gain_grid_robustness` takes a batch of
    parameters, so the batch can be sharded over devices: ``backend="mjx"``
    maps one fused rollout + log|det| program over the batch (vmap or lax.map
    by `lyap_monitor.parallel.resolve_batch`); ``"fd"`` (default here) uses the
    MuJoCo C twin and ``mjd_transitionFD``, the faster one on a CPU
    (docs/bench_gpu_cpu.md).
"""
from __future__ import annotations

import functools
import pathlib

import numpy as np

from lyap_monitor import choices, systems
from lyap_monitor.cli import HelpFormatter, UsageError

BLOCK = 100  # steps per sample of the running estimate (vanderpol)


def add_parser(sub) -> None:
    p = sub.add_parser("figure", help="reproduce the paper's figures as PNG",
                       formatter_class=HelpFormatter)
    p.add_argument("which", choices=("vanderpol", "spider-gains"),
                   help="vanderpol: running spectrum estimates of random initial conditions next to the phase "
                        "portrait; spider-gains: L_lambda over a grid of joint PD gains next to the torso heights")
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("--ics", type=int, default=100, help="vanderpol: number of random initial conditions")
    p.add_argument("--seconds", type=float, default=100.0, help="vanderpol: simulated time per IC [s]")
    p.add_argument("--grid", type=int, default=5, help="spider-gains: grid points per gain axis")
    p.add_argument("--steps", type=int, default=None, help="spider-gains: steps per rollout (default 2 s)")
    p.add_argument("--backend", choices=choices.JACOBIAN_BACKENDS, default="fd",
                   help="spider-gains: Jacobian backend")
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------- numerics

@functools.cache
def _running_qr_program():
    """`_running_qr` jitted (here, not at import: the parser of ``lyap`` loads no JAX)."""
    import jax
    return jax.jit(_running_qr, static_argnames=("step", "n_blocks"))


def _running_qr(step, params, x0s, n_blocks):
    """Per IC: cumulative QR sums of log|R_jj| and the state, sampled every `BLOCK` steps.

    Returns ``(cum_log_r (n_blocks, B, d) per step, states (n_blocks, B, n))``.
    """
    import jax
    import jax.numpy as jnp

    from lyap_monitor import lyapunov

    def one(x0):
        def block(carry, _):
            x, q, total = carry

            def advance(x, _):
                return step(x, params), x
            x_next, xs = jax.lax.scan(advance, x, None, length=BLOCK)
            jacs = jax.vmap(jax.jacfwd(lambda y: step(y, params)))(xs)
            q, log_r, _ = lyapunov.qr_log_r(jacs, q)
            total = total + log_r.sum(axis=0)
            return (x_next, q, total), (total, x_next)
        d = x0.shape[0]
        _, (totals, xs) = jax.lax.scan(block, (x0, jnp.eye(d), jnp.zeros(d)), None, length=n_blocks)
        return totals, xs
    totals, xs = jax.vmap(one)(x0s)
    return jnp.swapaxes(totals, 0, 1), jnp.swapaxes(xs, 0, 1)


def vanderpol_convergence(n_ics: int, seconds: float, seed: int = 0):
    """Running (λ1, λ2) [1/s] vs steps for random ICs of the registered Van der Pol system.

    Returns ``(steps (K,), exponents (K, B, 2) descending, states (K, B, 2))``.
    """
    import jax.numpy as jnp
    system = systems.get("vanderpol")
    n_blocks = max(1, int(round(seconds / system.dt / BLOCK)))
    x0s = np.random.default_rng(seed).uniform(-3.0, 3.0, size=(n_ics, 2))
    params = {k: jnp.asarray(v) for k, v in system.params.items()}
    totals, states = _running_qr_program()(system.step, params, jnp.asarray(x0s), n_blocks)
    steps = BLOCK * np.arange(1, n_blocks + 1)
    exps = np.sort(np.asarray(totals) / steps[:, None, None] / system.dt, axis=-1)[..., ::-1]
    return steps, exps, np.asarray(states)


@functools.lru_cache(maxsize=8)
def _mjx_log_det_program(system_name: str, n_steps: int, batch: str):
    """Batched over params: rollout from x0 + Σ log|det dΦ|, heights; one compile per batch size.

    Cached per (system, steps, batch mode), so repeated sweeps reuse the compilation.
    """
    import jax
    import jax.numpy as jnp

    from lyap_monitor import lyapunov, parallel
    system = systems.get(system_name)

    def one(params):
        def body(x, _):
            x_next, jac = lyapunov.step_and_tangent_jacobian(lambda y: system.step(y, params), x,
                                                             system.retract, system.difference)
            logdet = jnp.linalg.slogdet(jac)[1]
            return x_next, (logdet, x[2])
        _, (logdets, heights) = jax.lax.scan(body, jnp.asarray(system.x0), None, length=n_steps)
        ok = jnp.isfinite(logdets)
        return jnp.where(ok, logdets, 0.0).sum() / jnp.maximum(ok.sum(), 1), (~ok).sum(), heights
    # Sharded over every device (several GPUs or hosts), vmap or lax.map inside each.
    return lambda param_batch: parallel.map_batched(one, param_batch, inner=batch)


def gain_grid_robustness(system, param_batch: dict, n_steps: int, backend: str = "fd"):
    """L_λ [1/s] for each entry of a batch of parameters, and the base height trajectories.

    Args:
      system: a floating-base robot (the base height is ``x[2]``).
      param_batch: ``{name: (B, ...) array}``, missing names taken from
        ``system.params``.
      n_steps: steps of each rollout from ``system.x0``.
      backend: ``"fd"`` (C twin + mjd_transitionFD, sequential) or ``"mjx"``
        (one batched program sharded over every device with
        `lyap_monitor.parallel.map_batched`, vmap or lax.map by `parallel.resolve_batch`).

    Returns:
      ``(sums (B,) per second, n_dropped (B,), heights (B, n_steps) [m])``.
    """
    import jax.numpy as jnp

    from lyap_monitor import jacobians, lyapunov, parallel
    size = len(next(iter(param_batch.values())))
    full = {k: np.broadcast_to(np.asarray(param_batch.get(k, v), np.float64),
                               (size,) + np.shape(v)) for k, v in system.params.items()}
    if backend == "mjx":
        batch = parallel.resolve_batch("auto", contacts=jacobians.has_contacts(system))
        program = _mjx_log_det_program(system.name, n_steps, batch)
        means, dropped, heights = program({k: jnp.asarray(v) for k, v in full.items()})
        return np.asarray(means) / system.dt, np.asarray(dropped), np.asarray(heights)
    fd = jacobians.make_jacobian_fn(system, "fd")
    sums, dropped, heights = np.empty(size), np.empty(size, int), np.empty((size, n_steps))
    for i in range(size):
        params = {k: v[i] for k, v in full.items()}
        states = jacobians.c_trajectory(system, params, n_steps)
        res = fd(states, params)
        sums[i], dropped[i] = lyapunov.log_det_sum(res.jacobians, system.dt)
        heights[i] = states[:, 2]
    return sums, dropped, heights


# ---------------------------------------------------------------------------- plots

def plot_vanderpol(steps, exps, states, dt, path: pathlib.Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.2), layout="constrained")
    for b in range(exps.shape[1]):
        ax.plot(steps, exps[:, b, 0], color="tab:blue", lw=0.4, alpha=0.5)
        ax.plot(steps, exps[:, b, 1], color="tab:red", lw=0.4, alpha=0.5)
    final = np.median(exps[-1], axis=0)
    ax.axhline(final[0], color="tab:blue", ls="--", lw=1, label=f"λ1 → {final[0]:.3f} 1/s")
    ax.axhline(final[1], color="tab:red", ls="--", lw=1, label=f"λ2 → {final[1]:.3f} 1/s")
    ax.set_xscale("log")
    ax.set_ylim(-4, 2)
    ax.set_xlabel(f"steps (dt = {dt:g} s)")
    ax.set_ylabel("running QR estimate [1/s]")
    ax.set_title(f"Van der Pol μ=2: {exps.shape[1]} random initial conditions")
    ax.legend(loc="lower right")
    for b in range(states.shape[1]):
        ax2.plot(states[:, b, 0], states[:, b, 1], lw=0.3, alpha=0.6)
    ax2.set_xlabel("q")
    ax2.set_ylabel("q̇")
    ax2.set_title("phase portrait (sampled every 0.1 s)")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_spider_gains(kp, kd, sums, heights, dt, path: pathlib.Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.2), layout="constrained")
    grid = sums.reshape(len(kd), len(kp))  # rows: kd, columns: kp
    image = ax.imshow(grid, origin="lower", cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(kp)), [f"{v:.3g}" for v in kp])
    ax.set_yticks(range(len(kd)), [f"{v:.3g}" for v in kd])
    threshold = 0.5 * (grid.min() + grid.max())
    for i in range(len(kd)):
        for j in range(len(kp)):
            ax.text(j, i, f"{grid[i, j]:.0f}", ha="center", va="center", fontsize=7,
                    color="w" if grid[i, j] < threshold else "k")
    fig.colorbar(image, ax=ax, label="L_λ [1/s]")
    ax.set_xlabel("kp [N·m/rad] (log-spaced)")
    ax.set_ylabel("kd [N·m·s/rad] (log-spaced)")
    ax.set_title("spider: robustness L_λ over the gains")
    t = dt * np.arange(heights.shape[1])
    for b in range(len(sums)):
        ax2.plot(t, heights[b], color="0.7", lw=0.6)
    kp_b, kd_b = np.meshgrid(kp, kd)
    for b, color, what in [(np.argmin(sums), "tab:blue", "most negative"), (np.argmax(sums), "tab:red", "least negative")]:
        ax2.plot(t, heights[b], color=color, lw=1.2,
                 label=f"{what} L_λ: kp={kp_b.ravel()[b]:.3g}, kd={kd_b.ravel()[b]:.3g}")
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("torso height [m]")
    ax2.set_title(f"torso height, all {len(sums)} gain pairs (grey)")
    ax2.legend(loc="upper right", fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args) -> int:
    out = pathlib.Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create output directory {out}: {exc}") from None
    if args.which == "vanderpol":
        if args.ics < 1 or not args.seconds > 0:
            raise UsageError(f"need --ics >= 1 and --seconds > 0; got {args.ics}, {args.seconds}")
        steps, exps, states = vanderpol_convergence(args.ics, args.seconds)
        path = out / "vanderpol_spectrum.png"
        plot_vanderpol(steps, exps, states, systems.get("vanderpol").dt, path)
        med = np.median(exps[-1], axis=0)
        print(f"median over {args.ics} ICs after {steps[-1]} steps: lambda = ({med[0]:.4f}, {med[1]:.4f}) 1/s, "
              f"sum {med.sum():.4f} 1/s; spread of lambda1 {exps[-1, :, 0].min():.4f}..{exps[-1, :, 0].max():.4f}")
    else:
        if args.grid < 2:
            raise UsageError(f"need --grid >= 2; got {args.grid}")
        system = systems.get("spider")
        n_steps = system.default_steps if args.steps is None else args.steps
        if n_steps < 1:
            raise UsageError(f"need --steps >= 1; got {n_steps}")
        kp = np.geomspace(2.0, 150.0, args.grid)
        kd = np.geomspace(0.1, 6.0, args.grid)
        kp_b, kd_b = np.meshgrid(kp, kd)  # rows: kd, columns: kp
        sums, dropped, heights = gain_grid_robustness(
            system, {"kp": kp_b.ravel(), "kd": kd_b.ravel()}, n_steps, args.backend)
        path = out / "spider_gains.png"
        plot_spider_gains(kp, kd, sums, heights, system.dt, path)
        best, worst = np.argmin(sums), np.argmax(sums)
        print(f"L_lambda over {args.grid}x{args.grid} gains, {n_steps} steps: most negative "
              f"{sums[best]:.1f} 1/s at kp={kp_b.ravel()[best]:.3g}, kd={kd_b.ravel()[best]:.3g}; "
              f"least negative {sums[worst]:.1f} 1/s at kp={kp_b.ravel()[worst]:.3g}, "
              f"kd={kd_b.ravel()[worst]:.3g}; dropped Jacobians {int(dropped.sum())}")
        for i, d in enumerate(kd):
            print(f"  kd={d:7.3f}: " + " ".join(f"{v:8.1f}" for v in sums.reshape(len(kd), len(kp))[i]))
    print(f"wrote {path}")
    return 0
