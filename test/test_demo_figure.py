"""The demo's record (no ROS): stage summaries, the CSV and the picture, on a hand-made run."""
import csv

import numpy as np

from lyap_monitor import demo_figure as fig

THRESHOLDS = {"warn_robustness": -1.0, "error_robustness": 0.0, "warn_lambda1": 0.0, "error_lambda1": 1.0}


def run() -> fig.Record:
    """Windows every 0.5 s; the gain stage begins at t = 2.0 s; window 1 s."""
    rec = fig.Record("manipulator", window_s=1.0, thresholds=THRESHOLDS)
    rec.windows += [fig.Window(t, "baseline", (-2.0, -3.0), "OK", "robust") for t in (0.0, 0.5, 1.0, 1.5)]
    rec.events.append(fig.Event(2.0, "gain", "gain: set_parameters Kd"))
    rec.windows += [fig.Window(2.0, "gain", (-1.0, -3.5), "OK", "robust"),      # holds states before 2.0
                    fig.Window(3.0, "gain", (0.5, -1.0), "OK", "robust"),        # ends < 1.5 windows after
                    fig.Window(3.5, "gain", (0.2, -0.4), "WARN", "L_lambda > -1"),  # settled
                    fig.Window(4.0, "gain", (0.3, -2.9), "ERROR", "estimate not finite")]
    return rec


def test_summary_settles_one_window_after_the_event():
    s = fig.summarise(run(), "gain")
    assert s.before.t == 1.5 and s.last.t == 4.0
    assert s.settled_levels == ("WARN", "ERROR")  # not the two OK windows ending before 3.5
    # largest |change| of an exponent from the window before: 1.0, 2.5, 2.6, 2.3; last 2.3
    assert np.isclose(s.moved, 2.6) and np.isclose(s.moved_last, 2.3)
    base = fig.summarise(run(), "baseline")
    assert base.before is None and base.settled_levels == ("OK",) and base.moved == 0.0


def test_csv_has_windows_and_events_in_time_order(tmp_path):
    fig.write_csv(tmp_path / "demo.csv", run())
    with open(tmp_path / "demo.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["kind"] for r in rows[3:6]] == ["window", "event", "window"]  # event before a window at 2.0
    assert rows[4]["stage"] == "gain" and rows[4]["text"] == "gain: set_parameters Kd"
    assert float(rows[6]["L_lambda_per_s"]) == -0.5 and rows[6]["lambda_1_per_s"] == "0.5"
    assert [float(r["t_s"]) for r in rows] == sorted(float(r["t_s"]) for r in rows)


def test_picture_is_written(tmp_path):
    fig.plot(tmp_path / "demo.png", run())
    assert (tmp_path / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
