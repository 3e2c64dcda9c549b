"""``lyap bag``: offline spectrum of rosbag2 recordings (MCAP and sqlite3), counters and errors."""
from __future__ import annotations

import json
import math
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import lyap_monitor  # noqa: F401  (float64, XLA flag)
from lyap_monitor import bag, jacobians, lyapunov, systems
from lyap_monitor.cli import main
from lyap_monitor.nodes import conversions

SYSTEM = systems.get("manipulator")
LAYOUT = conversions.layout_for(SYSTEM)
DT_NS = int(round(SYSTEM.dt * 1e9))
N, WINDOW, HOP, TRANSIENT = 700, 200, 50, 100
ARGS = ["--robot", "manipulator", "--window", str(WINDOW), "--hop", str(HOP), "--transient", str(TRANSIENT),
        "--backend", "fd"]


@pytest.fixture(scope="module")
def run_states():
    return jacobians.c_trajectory(SYSTEM, SYSTEM.params, N)


def records(states, names=LAYOUT.joint_names, topic="/joint_states", faults=None):
    """JointState records of ``states`` at stamps k·dt; ``faults[k]`` = extra (names, pos, vel) before state k."""
    out = []
    for k, x in enumerate(states):
        for names_f, pos_f, vel_f in (faults or {}).get(k, []):
            out.append((topic, bag.JOINT_STATE, k * DT_NS, bag.joint_state_message(k * DT_NS, names_f, pos_f, vel_f)))
        pos, vel = conversions.joint_fields(x, LAYOUT)
        order = [1, 0] if k % 2 else [0, 1]  # reordered names are accepted
        out.append((topic, bag.JOINT_STATE, k * DT_NS,
                    bag.joint_state_message(k * DT_NS, [names[i] for i in order], pos[order], vel[order])))
    return out


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_spectrum_matches_batch_estimator(tmp_path, run_states, storage):
    bag.write_bag(tmp_path / "run", records(run_states), storage=storage)
    out = tmp_path / "out"
    assert main(["bag", str(tmp_path / "run"), *ARGS, "--out", str(out)]) == 0
    result = json.loads((out / "spectrum.json").read_text())
    n_windows = (N - TRANSIENT) // HOP
    assert result["windows"] == n_windows and result["counters"]["accepted"] == N - TRANSIENT
    assert (out / "spectrum.png").stat().st_size > 10_000
    csv = (out / "spectrum.csv").read_text().splitlines()
    assert len(csv) == n_windows + 1 and csv[0].startswith("stamp_s,generation,n_window,robustness_per_s")
    assert float(csv[-1].split(",")[0]) == pytest.approx((N - 1) * SYSTEM.dt, abs=1e-9)
    # independent references: batch QR over all used states; log|det| identity for the last window
    jac = jacobians.make_jacobian_fn(SYSTEM, "fd")(run_states[TRANSIENT:], SYSTEM.params).jacobians
    batch = lyapunov.spectrum_from_jacobians(jac, SYSTEM.dt, method="qr")
    np.testing.assert_allclose(result["final_cumulative"], np.sort(batch.exponents)[::-1], rtol=1e-9, atol=1e-9)
    last_sum = lyapunov.log_det_sum(jac[-WINDOW:], SYSTEM.dt)[0]
    assert result["final_robustness"] == pytest.approx(last_sum, rel=1e-9, abs=1e-9)
    assert result["robustness"][-1] < 0  # the default PD-controlled arm is contracting


def test_bag_counts_and_skips_bad_samples_like_the_monitor(tmp_path, run_states):
    names = list(LAYOUT.joint_names)
    faults = {150: [(names, [math.nan, 0.0], [0.0, 0.0])],   # non-finite
              200: [(names + ["q3"], [0, 0, 0], [0, 0, 0])],  # extra joint
              250: [(names, [0.0, 0.0], [])],                  # no velocity
              300: [([], [], [])]}                             # empty
    recs = records(run_states, faults=faults)
    recs = [r for r in recs if r[2] != 400 * DT_NS]  # one lost message: a stamp gap of 2 periods
    bag.write_bag(tmp_path / "run", recs)
    out = tmp_path / "out"
    assert main(["bag", str(tmp_path / "run"), *ARGS, "--out", str(out), "--json"]) == 0
    result = json.loads((out / "spectrum.json").read_text())
    c = result["counters"]
    assert (c["rejected_non_finite"], c["rejected_names"], c["rejected_no_velocity"], c["rejected_empty"]) == (1, 1, 1, 1)
    assert c["restart_stamp_gap"] == 1 and c["received"] == N - 1 + 4
    # 100 transient, stamps 100-399 -> 6 blocks; the gap at 401 restarts: 100 transient again,
    # then stamps 501-699 -> 3 blocks and 49 states filling
    assert c["accepted"] == 300 + 199 and result["windows"] == 6 + 3 and c["filling"] == 49
    assert result["generations"] == [0] * 6 + [1] * 3
    assert all(np.isfinite(result["exponents"]).ravel())


def _error(capsys, argv):
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_missing_topic_is_a_one_line_error(tmp_path, run_states, capsys):
    bag.write_bag(tmp_path / "run", records(run_states[:10], topic="/other"))
    assert "no topic /joint_states" in _error(capsys, ["bag", str(tmp_path / "run"), *ARGS])


def test_wrong_joint_names_are_a_one_line_error(tmp_path, run_states, capsys):
    bag.write_bag(tmp_path / "run", records(run_states[:300], names=("shoulder", "elbow")))
    err = _error(capsys, ["bag", str(tmp_path / "run"), *ARGS])
    assert "expected ['q1', 'q2']" in err and "received ['elbow', 'shoulder']" in err  # last message's order


def test_missing_path_and_too_short_run_are_errors(tmp_path, run_states, capsys):
    assert "no such file" in _error(capsys, ["bag", str(tmp_path / "nothing"), *ARGS])
    bag.write_bag(tmp_path / "short", records(run_states[:120]))
    assert "no complete window" in _error(capsys, ["bag", str(tmp_path / "short"), *ARGS])


@pytest.mark.parametrize("storage, suffix", [("mcap", ".mcap"), ("sqlite3", ".db3")])
def test_truncated_recording_exits_2_without_traceback(tmp_path, run_states, storage, suffix):
    bag.write_bag(tmp_path / "run", records(run_states), storage=storage)
    data = next((tmp_path / "run").glob(f"*{suffix}"))
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 3])
    lyap = pathlib.Path(sys.executable).parent / "lyap"
    proc = subprocess.run([str(lyap), "bag", str(data), *ARGS, "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "cannot read recording" in proc.stderr
