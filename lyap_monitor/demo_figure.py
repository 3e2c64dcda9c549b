"""The record of a demo run and its CSV and PNG (no ROS).

A run is a list of `Window` rows (one per published window estimate) and
`Event` rows (what the demo did, when), split into named stages.  Times are
wall-clock seconds since the first full window; exponents are per second.
`write_csv` and `plot` turn a `Record` into ``demo.csv`` and ``demo.png``.
"""
from __future__ import annotations

import csv
import dataclasses
import pathlib

import numpy as np

# A window counts as settled once it ends this many windows after its stage's event: one window so that
# it holds only states after the change, half a window more for the monitor to adopt the simulator's
# new parameters (it follows them through /parameter_events; measured up to 0.2 s late at load 16).
SETTLE_WINDOWS = 1.5
LEVEL_COLOURS = {"OK": "#4caf50", "WARN": "#ffb300", "ERROR": "#e53935", "STALE": "#9e9e9e"}


@dataclasses.dataclass(frozen=True)
class Window:
    """One window estimate: ``spectrum`` (d,) [1/s], descending, and its /diagnostics level."""

    t: float
    stage: str
    spectrum: tuple[float, ...]
    level: str
    message: str

    @property
    def robustness(self) -> float:
        """L_λ = Σλ [1/s]."""
        return float(sum(self.spectrum))


@dataclasses.dataclass(frozen=True)
class Event:
    """Something the demo did at ``t`` [s]: it starts stage ``stage``; ``text`` is its announcement."""

    t: float
    stage: str
    text: str


@dataclasses.dataclass
class Record:
    """A demo run: the robot, the monitor's window [s] and thresholds [1/s], the rows, a note per stage."""

    robot: str
    window_s: float
    thresholds: dict[str, float]
    windows: list[Window] = dataclasses.field(default_factory=list)
    events: list[Event] = dataclasses.field(default_factory=list)
    notes: dict[str, str] = dataclasses.field(default_factory=dict)

    def start(self, stage: str) -> float:
        """When ``stage`` began [s]: its event's time, or its first window's for the first stage."""
        times = [e.t for e in self.events if e.stage == stage]
        return times[0] if times else min((w.t for w in self.windows if w.stage == stage), default=0.0)


@dataclasses.dataclass(frozen=True)
class StageSummary:
    """What a stage showed.

    ``before``: the last window before the stage (None for the first);
    ``last``: the stage's last window; ``settled_levels``: the levels of its
    windows ending at least `SETTLE_WINDOWS` windows after its event (all of
    them for the first stage; the last window if none), mildest first; ``moved``: the largest change of any exponent from
    ``before`` [1/s] over the stage; ``moved_last``: that change in ``last``.
    """

    before: Window | None
    last: Window
    settled_levels: tuple[str, ...]
    moved: float
    moved_last: float


def summarise(record: Record, stage: str) -> StageSummary | None:
    """The `StageSummary` of ``stage``, or None before it has a window."""
    rows = [w for w in record.windows if w.stage == stage]
    if not rows:
        return None
    earlier = [w for w in record.windows if w.t < rows[0].t]
    before = earlier[-1] if earlier else None
    start = record.start(stage)
    settled = [w for w in rows if before is None or w.t >= start + SETTLE_WINDOWS * record.window_s] or rows[-1:]
    levels = tuple(k for k in LEVEL_COLOURS if any(w.level == k for w in settled))
    moves = [max(abs(a - b) for a, b in zip(w.spectrum, before.spectrum)) if before else 0.0 for w in rows]
    return StageSummary(before, rows[-1], levels, max(moves), moves[-1])


def write_csv(path: pathlib.Path, record: Record) -> None:
    """One row per window (``kind=window``) and per event (``kind=event``), in time order.

    Columns: ``t_s, kind, stage, level, L_lambda_per_s, lambda_1 … lambda_d,
    text`` (``text``: the diagnostic message, or the event's announcement).
    """
    d = max((len(w.spectrum) for w in record.windows), default=0)
    rows = [(w.t, 0, ["window", w.stage, w.level, f"{w.robustness:.6g}",
                      *[f"{v:.6g}" for v in w.spectrum], *[""] * (d - len(w.spectrum)), w.message])
            for w in record.windows]
    rows += [(e.t, -1, ["event", e.stage, "", "", *[""] * d, e.text]) for e in record.events]
    rows.sort(key=lambda r: (r[0], r[1]))  # an event before a window of the same time
    with open(path, "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["t_s", "kind", "stage", "level", "L_lambda_per_s",
                      *[f"lambda_{i + 1}_per_s" for i in range(d)], "text"])
        for t, _, row in rows:
            out.writerow([f"{t:.3f}", *row])


def plot(path: pathlib.Path, record: Record) -> None:
    """PNG: the stages, L_λ with its thresholds, the diagnostic level and the spectrum over time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    windows = record.windows
    t = np.array([w.t for w in windows])
    L = np.array([w.robustness for w in windows])

    th = record.thresholds
    t_end = float(t[-1]) if t.size else 1.0
    fig, (ax_st, ax_l, ax_lev, ax_s) = plt.subplots(
        4, 1, figsize=(11, 8), sharex=True, gridspec_kw={"height_ratios": [0.9, 3, 0.3, 3], "hspace": 0.08})
    fig.suptitle(f"lyap_monitor demo on the {record.robot}: what the monitor saw", fontsize=12,
                 fontweight="bold")

    # Stages: shaded bands with the stage's name and its last window's L_lambda and level.
    starts = [(0.0, windows[0].stage)] if windows else []
    starts += [(e.t, e.stage) for e in record.events]
    for k, (t0, stage) in enumerate(starts):
        t1 = starts[k + 1][0] if k + 1 < len(starts) else t_end
        ax_st.axvspan(t0, t1, color="#eceff1" if k % 2 else "#cfd8dc", lw=0)
        ax_st.text((t0 + t1) / 2, 0.8, stage, ha="center", va="center", fontsize=9, fontweight="bold")
        summary = summarise(record, stage)
        if summary is not None:
            ax_st.text((t0 + t1) / 2, 0.36, "\n".join(_band_lines(record, stage, summary)), ha="center",
                       va="center", fontsize=7.5, linespacing=1.25)
    ax_st.set_yticks([])
    ax_st.set_ylim(0, 1)
    for ax in (ax_st, ax_l, ax_lev, ax_s):
        for t0, _ in starts[1:]:
            ax.axvline(t0, color="#37474f", lw=1.0, ls=":")

    # L_lambda, with the regions the thresholds define.
    lo = min(float(L.min()) if L.size else -1.0, th["warn_robustness"])
    span = max(th["error_robustness"], float(L.max()) if L.size else 0.0) - lo
    top = max(th["error_robustness"], float(L.max()) if L.size else 0.0) + 0.12 * span
    ax_l.plot(*_broken(t, L), color="black", lw=1.8, label="window $L_\\lambda$", zorder=3)
    ax_l.axhspan(th["error_robustness"], top, color=LEVEL_COLOURS["ERROR"], alpha=0.15, lw=0)
    ax_l.axhspan(th["warn_robustness"], th["error_robustness"], color=LEVEL_COLOURS["WARN"], alpha=0.35, lw=0)
    ax_l.axhline(th["warn_robustness"], color=LEVEL_COLOURS["WARN"], ls="--", lw=1.2,
                 label=f"WARN above {th['warn_robustness']:g}")
    ax_l.axhline(th["error_robustness"], color=LEVEL_COLOURS["ERROR"], ls="--", lw=1.2,
                 label=f"ERROR above {th['error_robustness']:g}")
    ax_l.set_ylim(lo - 0.08 * span, top)
    ax_l.set_ylabel("$L_\\lambda = \\Sigma\\lambda_i$  [1/s]\n(more negative: more robust)")
    ax_l.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)

    # The level /diagnostics reported for each window.
    spacing = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    for i, w in enumerate(windows):  # up to the next window, or 3 spacings into a gap
        end = min(windows[i + 1].t, w.t + 3 * spacing) if i + 1 < len(windows) else w.t
        ax_lev.axvspan(w.t, end, color=LEVEL_COLOURS.get(w.level, "white"), lw=0)
    ax_lev.set_yticks([])
    ax_lev.set_ylabel("level", rotation=0, ha="right", va="center")
    seen = [k for k in LEVEL_COLOURS if any(w.level == k for w in windows)]
    ax_lev.legend(handles=[Patch(color=LEVEL_COLOURS[k], label=k) for k in seen], loc="center left",
                  bbox_to_anchor=(1.0, 0.5), fontsize=7.5, frameon=False, ncol=len(seen),
                  handlelength=0.8, columnspacing=0.8, handletextpad=0.3)

    # The window spectrum.
    d = max((len(w.spectrum) for w in windows), default=0)
    spectra = np.array([list(w.spectrum) + [np.nan] * (d - len(w.spectrum)) for w in windows]).reshape(-1, d)
    colours = plt.cm.viridis(np.linspace(0.0, 0.85, max(d, 1)))
    for i in range(d):
        ax_s.plot(*_broken(t, spectra[:, i]), color=colours[i], lw=1.8 if i == 0 else 1.1,
                  label=f"$\\lambda_{{{i + 1}}}$" if d <= 8 or i in (0, d - 1) else None)
    ax_s.axhline(th["warn_lambda1"], color=LEVEL_COLOURS["WARN"], ls="--", lw=1.2,
                 label=f"$\\lambda_1$ WARN above {th['warn_lambda1']:g}")
    ax_s.axhline(th["error_lambda1"], color=LEVEL_COLOURS["ERROR"], ls="--", lw=1.2,
                 label=f"$\\lambda_1$ ERROR above {th['error_lambda1']:g}")
    ax_s.set_ylabel("window exponents $\\lambda_i$  [1/s]")
    ax_s.set_xlabel(f"simulation time since the first full window [s]   (each point: the window of the "
                    f"{record.window_s:g} s before it)")
    ax_s.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)
    ax_s.set_xlim(0.0, t_end)
    fig.subplots_adjust(left=0.09, right=0.84, top=0.94, bottom=0.07)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _broken(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(t, y)`` with a NaN point inside every gap over 3 median spacings, so no line crosses it.

    Such a gap means the monitor published no window for a while (it restarted its window).
    """
    steps = np.diff(t)
    if steps.size == 0:
        return t, y
    at = np.flatnonzero(steps > 3 * np.median(steps)) + 1
    return np.insert(t.astype(float), at, np.nan), np.insert(y.astype(float), at, np.nan)


def _band_lines(record: Record, stage: str, summary: StageSummary) -> list[str]:
    """Under a stage's name: L_λ (before → after when it changed by over 1 1/s), the settled levels, a note."""
    last = summary.last.robustness
    before = summary.before.robustness if summary.before else last
    lines = [f"$L_\\lambda$ {before:.2f} → {last:.2f}" if abs(last - before) > 1.0 else f"$L_\\lambda$ {last:.2f}",
             "/".join(summary.settled_levels)]
    note = record.notes.get(stage)
    return lines + ([note] if note else [])
