"""PNG figures of ``lyap optimize``: cost curve and nominal-vs-optimised trajectories.

* ``cost.png``: loss, task cost and L_λ [1/s] per Adam iteration (rejected
  proposals marked ×).
* manipulator: ``state_space.png`` (joint angle vs joint velocity) and
  ``cartesian.png`` (end-effector paths, target marked), each with the
  optimised system on the left and the nominal on the right, for ``n``
  trajectories from random joint positions and velocities (2 s), as in the
  paper's figure.
* quadruped: ``gait.png``, forward position and base height over time.
"""
from __future__ import annotations

import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from lyap_monitor import mujoco_loss, optimize as opt  # noqa: E402
from lyap_monitor.systems import manipulator, quadruped  # noqa: E402

# Half-widths of the random starts of the manipulator figures: joint angles
# ±π/2 rad and joint velocities ±2 rad/s around system.x0.
ARM_FIGURE_SPREAD = np.array([np.pi / 2, np.pi / 2, 2.0, 2.0])


def cost_curve(result: opt.OptimizationResult, path: pathlib.Path) -> None:
    it = np.array([h["iteration"] for h in result.history])
    ok = np.array([h["accepted"] for h in result.history])
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, style in (("loss", "k-"), ("cost", "C0--")):
        values = np.array([h[key] for h in result.history])
        ax.plot(it[ok], values[ok], style, marker="o", ms=3, label=key)
        ax.plot(it[~ok], np.where(np.isfinite(values[~ok]), values[~ok], np.nan), "rx")
    ax.set_xlabel("Adam iteration")
    ax.set_ylabel("loss, task cost")
    ax2 = ax.twinx()
    rob = np.array([h["robustness"] for h in result.history])
    ax2.plot(it[ok], rob[ok], "C1:", marker="s", ms=3, label="L_λ [1/s]")
    ax2.set_ylabel("L_λ [1/s]", color="C1")
    lines = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    ax.legend(lines, [ln.get_label() for ln in lines], loc="upper right")
    ax.set_title("cost during co-optimisation")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _arm_trajectories(system, result, seed: int, n: int):
    x0s = opt.initial_states(system, n + 1, seed, spread=ARM_FIGURE_SPREAD)[1:]
    steps = int(round(2.0 / system.dt))
    return {label: opt.simulate(system, ev.params, x0s, steps)
            for label, ev in (("optimized", result.optimized), ("nominal", result.nominal))}


def arm_figures(system, result, out: pathlib.Path, seed: int, n: int) -> None:
    trajs = _arm_trajectories(system, result, seed, n)
    evs = {"optimized": result.optimized, "nominal": result.nominal}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5), sharex=True, sharey=True)
    for ax, (label, tr) in zip(axes, trajs.items()):
        for j, color in ((0, "C0"), (1, "C3")):
            ax.plot(tr[:, :, j].T, tr[:, :, 2 + j].T, color=color, lw=0.4, alpha=0.5)
            ax.plot([], [], color=color, label=f"joint {j + 1}")
        ax.set_title(f"{label}: L_λ = {evs[label].robustness:.3g} 1/s")
        ax.set_xlabel("q [rad]")
        ax.legend(loc="upper right")
    axes[0].set_ylabel("q̇ [rad/s]")
    fig.suptitle(f"{n} trajectories from random joint positions and velocities (2 s)")
    fig.tight_layout()
    fig.savefig(out / "state_space.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(10, 5), sharex=True, sharey=True)
    for ax, (label, tr) in zip(axes, trajs.items()):
        ee = np.asarray(manipulator.end_effector(tr[..., :2], evs[label].params["L"]))
        ax.plot(ee[:, :, 0].T, ee[:, :, 1].T, color="C0", lw=0.4, alpha=0.5)
        ax.plot(ee[:, -1, 0], ee[:, -1, 1], "k.", ms=3)
        ax.plot(*manipulator.X_REF, "r*", ms=14, label="x_ref")
        ax.set_aspect("equal")
        ax.set_title(f"{label}: cost = {evs[label].cost:.3g} m²")
        ax.set_xlabel("x [m]")
        ax.legend(loc="lower left")
    axes[0].set_ylabel("y [m]")
    fig.suptitle("end-effector paths (dots: final positions)")
    fig.tight_layout()
    fig.savefig(out / "cartesian.png", dpi=110)
    plt.close(fig)


def gait_figure(system, result, out: pathlib.Path, backend: str = "mjx") -> None:
    """Base y and height over the default horizon, simulated on ``backend`` (the optimisation's)."""
    steps = system.default_steps
    t = np.arange(steps + 1) * system.dt
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for label, ev, color in (("nominal", result.nominal, "C0"), ("optimized", result.optimized, "C1")):
        if backend == "mujoco":
            tr = mujoco_loss.simulate(system, ev.params, system.x0, steps)
        else:
            tr = opt.simulate(system, ev.params, np.asarray(system.x0)[None], steps)[0]
        ax1.plot(t, tr[:, quadruped.BASE_Y], color=color, label=label)
        ax2.plot(t, tr[:, quadruped.BASE_Z], color=color, label=label)
    ax1.plot(t, quadruped.TARGET_SPEED * t + system.x0[quadruped.BASE_Y], "k:",
             label=f"{quadruped.TARGET_SPEED:g} m/s")
    ax2.axhline(quadruped.TARGET_HEIGHT, color="k", ls=":", label=f"{quadruped.TARGET_HEIGHT:g} m")
    ax1.set_ylabel("base y [m]")
    ax2.set_ylabel("base height z [m]")
    ax2.set_xlabel("t [s]")
    ax1.legend()
    ax2.legend()
    fig.tight_layout()
    fig.savefig(out / "gait.png", dpi=110)
    plt.close(fig)


def write_all(system, result: opt.OptimizationResult, out: pathlib.Path, *, seed: int, n: int,
              backend: str = "mjx") -> list:
    """Write every figure for ``system`` into ``out``; returns the paths.

    ``backend``: the optimisation's (``"mjx"`` or ``"mujoco"``); the gait is
    simulated on it (contact rollouts of the two drift apart).  The arm's
    figures use MJX (its two rollouts agree to rounding).
    """
    out = pathlib.Path(out)
    cost_curve(result, out / "cost.png")
    paths = [out / "cost.png"]
    if system.name == "manipulator":
        arm_figures(system, result, out, seed, n)
        paths += [out / "state_space.png", out / "cartesian.png"]
    elif system.name == "quadruped":
        gait_figure(system, result, out, backend)
        paths.append(out / "gait.png")
    return paths
