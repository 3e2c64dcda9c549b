"""The README's main job: ``python -m lyap_monitor.nodes.demo`` (what ``scripts/demo.sh`` runs).

One run of the story on the manipulator (about 25 s of windows after the
compile); its effects are read from the printed lines and from demo.csv and
compared with values computed here independently: at rest, the window L_λ
is log|det dΦ(x*; θ)| / dt at the rest state x* (a sum of logs of the QR
diagonal equals log|det|), evaluated with ``jax.jacfwd`` for each Kd.
"""
from __future__ import annotations

import csv
import os
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest
import yaml

from ros_harness import private_domain

REPO = pathlib.Path(__file__).resolve().parents[1]
LINE = re.compile(r"^(?:\[ *[0-9.]+ s\] )?spectrum \[1/s\] \[(?P<values>[^\]]*)\]  L_lambda (?P<sum>[-+0-9.e]+) 1/s  "
                  r"(?P<level>OK|WARN|ERROR|STALE): ", re.M)
STAGES = ["baseline", "push", "Kd x2", "Kd x0.01", "NaN refused", "nominal"]
CONFIG = next(v["ros__parameters"] for k, v in yaml.safe_load((REPO / "config" / "manipulator.yaml").read_text()).items()
              if k.split("/")[-1] == "monitor")  # the key may carry a namespace pattern (/**/monitor)
WINDOW_S = CONFIG["window"] * 1e-3  # the arm's dt is 1 ms
# A stage's window is "settled" when it ends 1.5 windows after the stage's event: one window to hold
# only states after the change, half a window for the monitor to adopt the simulator's new gains
# (it follows /parameter_events; measured up to 0.2 s late with the machine at load 16).
SETTLE_S = 1.5 * WINDOW_S


def run_demo(*args: str, flag: bool = True, timeout: float = 900) -> tuple[subprocess.CompletedProcess, int]:
    """The demo on a claimed private domain, given as ``--domain`` (``flag``) or only as the exported
    ``ROS_DOMAIN_ID``; returns the finished process and the domain."""
    domain = private_domain()  # also exports ROS_DOMAIN_ID to the demo
    given = ["--domain", str(domain)] if flag else []
    return subprocess.run([sys.executable, "-m", "lyap_monitor.nodes.demo", *given, *args],
                          capture_output=True, text=True, timeout=timeout), domain


def check_window_lines(stdout: str) -> list[re.Match]:
    """Every window line: 4 exponents, descending, L_lambda their sum (printed to 1e-3)."""
    lines = list(LINE.finditer(stdout))
    for m in lines:
        values = [float(v) for v in m["values"].split(",")]
        assert len(values) == 4 and values == sorted(values, reverse=True), m[0]
        assert abs(sum(values) - float(m["sum"])) < 3e-3, m[0]
    return lines


@pytest.fixture(scope="module")
def story(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo_out")
    proc, domain = run_demo("--out", str(out))
    assert f"ROS_DOMAIN_ID={domain} (--domain)" in proc.stdout, proc.stdout[:2000]
    print(proc.stdout)  # the story as a user sees it (shown with -s or on a failure)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    with open(out / "demo.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return proc.stdout, out, rows


@pytest.fixture(scope="module")
def reference():
    """log|det dΦ(x*; Kd)| / dt [1/s] at the arm's rest state x*, for the story's Kd values.

    MuJoCo C throughout (the demo's monitor uses MJX autodiff): x* from 8 s of
    `RobotInfo.step_c`, dΦ from the ``fd`` backend (centred differences).
    """
    import mujoco

    from lyap_monitor import jacobians, systems
    arm = systems.get("manipulator")
    theta = {k: np.asarray(v) for k, v in arm.params.items()}
    model = arm.robot.mj_model_for(theta)
    data = mujoco.MjData(model)
    x = np.asarray(arm.x0, dtype=np.float64)
    for _ in range(8000):  # the velocity decays like exp(-2.48 t)
        x = arm.robot.step_c(model, data, x, theta)
    assert np.abs(x[2:]).max() < 1e-6
    fd = jacobians.make_jacobian_fn(arm, "fd")

    def robustness(kd: float) -> float:
        jac = fd(x[None], {**theta, "Kd": np.array([kd, kd])}).jacobians[0]
        return float(np.linalg.slogdet(jac)[1] / arm.dt)
    return {kd: robustness(kd) for kd in (5.0, 10.0, 0.05)}


def windows(rows, stage: str, settled: bool = True) -> list[dict]:
    """The stage's window rows; ``settled``: only those ending `SETTLE_S` or more after its event.

    The baseline has no event: its windows settle `SETTLE_S` after its first (then the arm is past
    its initial swing to the rest state even if the monitor started with the simulator).
    """
    ws = [r for r in rows if r["kind"] == "window" and r["stage"] == stage]
    events = [float(r["t_s"]) for r in rows if r["kind"] == "event" and r["stage"] == stage]
    if settled and ws:
        start = events[0] if events else float(ws[0]["t_s"])
        ws = [r for r in ws if float(r["t_s"]) >= start + SETTLE_S]
    assert ws, f"no {'settled ' if settled else ''}windows in stage {stage}"
    return ws


def spectrum(row) -> np.ndarray:
    return np.array([float(row[f"lambda_{i}_per_s"]) for i in range(1, 5)])


def test_story_prints_each_event_on_its_own_line_and_stops_both_nodes(story):
    stdout, out, _ = story
    events = [line for line in stdout.splitlines() if ">>> " in line]
    assert [e.split(">>> ")[1].split(":")[0] for e in events] == [
        "push", "damping up", "damping removed", "invalid update", "nominal gains"], stdout[-3000:]
    assert "refused: parameter 'Kd': non-finite" in events[3] and "Kd unchanged ([0.05, 0.05])" in events[3]
    lines = check_window_lines(stdout)
    assert len(lines) >= 20, stdout[-3000:]
    assert "exit status [0, 0]" in stdout
    assert f"wrote {out / 'demo.png'}" in stdout


def test_story_effects_match_the_independent_values(story, reference):
    _, _, rows = story
    base = [float(r["L_lambda_per_s"]) for r in windows(rows, "baseline")]
    # Baseline: OK, and every settled window's L_lambda is log|det| at rest (1e-3 relative).
    assert {r["level"] for r in windows(rows, "baseline", settled=False)} == {"OK"}
    assert np.allclose(base, reference[5.0], rtol=1e-3), (base, reference)

    # Push: the spectrum moves by more than 0.5 1/s and comes back to within 0.25 1/s of the
    # baseline's last window (its window-to-window jitter at rest is about 0.1); L_lambda stays OK.
    before = spectrum(windows(rows, "baseline")[-1])
    push = windows(rows, "push", settled=False)
    moved = max(np.abs(spectrum(r) - before).max() for r in push)
    assert moved > 0.5, moved
    assert np.abs(spectrum(push[-1]) - before).max() < 0.25, (spectrum(push[-1]), before)
    assert {r["level"] for r in push} == {"OK"}

    # Kd doubled: 1.5 windows later L_lambda is more negative than the baseline by more than
    # 10 1/s (measured: -34.69 against -17.25), and equals log|det| at Kd = 10.
    up = [float(r["L_lambda_per_s"]) for r in windows(rows, "Kd x2")]
    assert max(up) < reference[5.0] - 10.0, up
    assert np.allclose(up, reference[10.0], rtol=1e-3)

    # Kd near 0: L_lambda rises to log|det| at Kd = 0.05 (about -0.17 1/s) and the level is not OK
    # (L_lambda above warn_robustness = -1 alone makes it WARN).
    low = windows(rows, "Kd x0.01")
    assert np.allclose([float(r["L_lambda_per_s"]) for r in low], reference[0.05], atol=2e-3)
    assert reference[0.05] > CONFIG["warn_robustness"]
    assert "OK" not in {r["level"] for r in low}, [r["level"] for r in low]

    # The NaN update changed nothing: same L_lambda as before it, still not OK.
    refused = windows(rows, "NaN refused", settled=False)
    assert np.allclose([float(r["L_lambda_per_s"]) for r in refused], reference[0.05], atol=2e-3)
    assert "OK" not in {r["level"] for r in refused}

    # Nominal gains back: OK again, L_lambda back to the baseline's.
    back = windows(rows, "nominal")
    assert {r["level"] for r in back} == {"OK"}
    assert np.allclose([float(r["L_lambda_per_s"]) for r in back], reference[5.0], rtol=1e-3)


def test_story_never_says_the_exact_model_does_not_explain_the_data(story):
    """The push and the gain changes are the simulator's own model: no "model does not explain" in any window.

    The monitor learns each gain from /parameter_events, not at the step it took effect; the
    residual judges the pairs around the change by both gains (lyap_monitor.residual).  A wrong
    model still warns: test/test_residual.py, test/test_nodes_user_model.py (the heavy arm).
    """
    stdout, _, rows = story
    assert "model does not explain" not in stdout, [l for l in stdout.splitlines() if "model does not" in l]
    assert not [r for r in rows if "model does not explain" in r["text"]]


def test_picture_and_csv_hold_the_story(story):
    _, out, rows = story
    png = (out / "demo.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    events = [r for r in rows if r["kind"] == "event"]
    assert [e["stage"] for e in events] == STAGES[1:]
    assert all(e["text"] for e in events)
    times = [float(r["t_s"]) for r in rows]
    assert times == sorted(times)
    # Each event's stage owns the windows that follow it, up to the next event.
    for event, following in zip(events, events[1:] + [None]):
        span = [r for r in rows if r["kind"] == "window" and float(r["t_s"]) >= float(event["t_s"])
                and (following is None or float(r["t_s"]) < float(following["t_s"]))]
        assert span and {r["stage"] for r in span} == {event["stage"]}


def test_no_story_prints_every_window_and_changes_nothing_on_the_exported_domain(tmp_path):
    """``--no-story``: today's plain output for ``--duration`` s, all OK, no CSV or picture; without
    ``--domain`` the demo runs on the exported ``ROS_DOMAIN_ID`` (after the story in this module its
    nodes load their compiles from the session's cache)."""
    proc, domain = run_demo("--no-story", "--duration", "5", "--out", str(tmp_path / "out"), flag=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert f"ROS_DOMAIN_ID={domain} (ROS_DOMAIN_ID)" in proc.stdout, proc.stdout[:2000]
    lines = check_window_lines(proc.stdout)
    assert len(lines) >= 3 and not any(line[0].startswith("[") for line in lines)
    assert {m["level"] for m in lines} == {"OK"}
    assert ">>> " not in proc.stdout and not (tmp_path / "out").exists()
    assert "exit status [0, 0]" in proc.stdout


def test_unknown_robot_is_refused_before_anything_starts():
    proc = subprocess.run([sys.executable, "-m", "lyap_monitor.nodes.demo", "--robot", "foo"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.splitlines()[-1].endswith("error: --robot 'foo' is not one of "
                                                 "['manipulator', 'quadruped', 'spider']"), proc.stderr
    assert "starting simulator" not in proc.stdout


def test_a_malformed_exported_domain_is_refused_before_anything_starts():
    proc = subprocess.run([sys.executable, "-m", "lyap_monitor.nodes.demo"], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "ROS_DOMAIN_ID": "seven"})
    assert proc.returncode == 2
    assert proc.stderr.strip() == "demo: exported ROS_DOMAIN_ID='seven' is not an integer", proc.stderr
    assert "starting simulator" not in proc.stdout
