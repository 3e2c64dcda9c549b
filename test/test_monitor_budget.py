"""The monitor's latency budget under a CPU hog, over real DDS (issue 25): bounded latency, no restart,
the "monitor behind" WARN with a standard error, and its recovery once the hog ends.

The monitor runs the 7-DoF test arm (d = 18, forward FD, about 0.7 ms of CPU per Jacobian here)
from its model and controller spec; this process publishes the arm's states at 400 Hz, so the
Jacobians need about a third of a core (at 200 Hz the hog left the monitor enough on a quiet machine).  Six processes spinning on the machine's two cores, each
in a session of its own (the scheduler shares the CPU between sessions first, so spinners in this
test's session would only slow this process) and at a higher priority where that is allowed (as a
robot's own control stack would run), leave the monitor less than that for a few seconds.  The
outcome depends on what else loads the machine: slow suite (a machine at a load average of 10 and
more keeps the monitor behind without the hog).
"""
from __future__ import annotations

import pathlib
import subprocess
import sys
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

import lyap_monitor  # noqa: F401
from lyap_monitor import jacobians, message_fields
from lyap_monitor.systems import closed_loop
from ros_harness import NodeProcess, Probe, private_domain

pytestmark = [pytest.mark.ros, pytest.mark.slow]

ROOT = pathlib.Path(__file__).resolve().parents[1]
MODEL, SPEC = ROOT / "test" / "models" / "arm7_gripper.xml", ROOT / "bench" / "specs" / "arm7_pd.yaml"
RATE_HZ, WINDOW, HOP, BUDGET_S = 400.0, 400, 50, 0.5  # a block every 0.125 s; the budget is four of them
QUIET_S, HOG_S, AFTER_S, SPINNERS = 5.0, 8.0, 10.0, 6
# a spinner raises its priority where it may: the robot's own stack first
SPIN = "import os\ntry:\n    os.nice(-5)\nexcept OSError:\n    pass\nwhile True:\n    pass\n"


def _values(status) -> dict:
    return {kv.key: kv.value for kv in status.values}


def test_cpu_hog_bounds_latency_warns_and_recovers():
    private_domain()
    system = closed_loop.load(MODEL, SPEC)
    layout = message_fields.layout_for(system)
    states = jacobians.c_trajectory(system, system.params, 1000)
    monitor = NodeProcess("monitor", params=dict(model=str(MODEL), controller=str(SPEC), backend="fd",
                                                 fd_differences="forward", param_source="own",
                                                 window=WINDOW, hop=HOP, transient=0,
                                                 max_latency_s=BUDGET_S))
    probe = Probe()
    diagnostics = probe.collect(DiagnosticArray, "/diagnostics", 1000)
    stderr = probe.collect(Float64, "/monitor/robustness_stderr", 1000)
    spectra = probe.collect(Float64MultiArray, "/monitor/spectrum", 1000)
    pub = probe.publisher(JointState, "/joint_states", 1000)
    spinners: list[subprocess.Popen] = []
    marks = {}
    try:
        monitor.wait_for_log("ready", 300.0)
        probe.wait_for(lambda: pub.get_subscription_count() >= 1, 20.0, "monitor subscription")
        start = time.monotonic()
        dt_ns = round(system.dt * 1e9)
        for k in range(int(RATE_HZ * (QUIET_S + HOG_S + AFTER_S))):
            t = k / RATE_HZ
            if t >= QUIET_S and "hog" not in marks:
                marks["hog"] = len(diagnostics), len(spectra)
                spinners = [subprocess.Popen([sys.executable, "-c", SPIN], start_new_session=True)
                            for _ in range(SPINNERS)]
            if t >= QUIET_S + HOG_S and "after" not in marks:
                for p in spinners:
                    p.kill()
                marks["after"] = len(diagnostics), len(spectra)
            x = states[k % len(states)]
            pos, vel = message_fields.joint_fields(x, layout)
            msg = JointState(name=list(layout.joint_names), position=list(pos), velocity=list(vel))
            msg.header.stamp.sec, msg.header.stamp.nanosec = message_fields.ns_to_stamp(k * dt_ns)
            pub.publish(msg)
            ahead = (k + 1) / RATE_HZ - (time.monotonic() - start)
            if ahead > 0:
                time.sleep(ahead)
        time.sleep(2.5)
    finally:
        for p in spinners:
            p.kill()
        probe.close()
        code = monitor.stop()
    assert code == 0, monitor.log()[-3000:]
    ours = [_values(s) | {"_level": s.level, "_message": s.message} for m in list(diagnostics) for s in m.status
            if s.name == "lyap_monitor: arm7_gripper"]
    hog, after = marks["hog"][0], marks["after"][0]
    during = [v for v in ours[hog:after + 5]]
    last = ours[-1]
    behind = [v for v in during if "monitor behind: L_lambda from" in v["_message"]]
    print(f"\nhog: {len(behind)} of {len(during)} statuses behind, fractions "
          f"{sorted({v['sampled_fraction'] for v in behind})[:6]}, latency max "
          f"{max(float(v['publish_latency_ms']) for v in ours if v['publish_latency_ms'] != 'nan'):.0f} ms, "
          f"p95 {last['publish_latency_p95_ms']} ms; spectra before/during/after "
          f"{marks['hog'][1]}/{marks['after'][1] - marks['hog'][1]}/{len(spectra) - marks['after'][1]}")
    assert behind, f"the hog never made the monitor sample: {[v['_message'] for v in during]}"
    assert all(v["_level"] == DiagnosticStatus.WARN for v in behind)
    assert any(0 < float(v["robustness_stderr"]) for v in behind) and any(s.data > 0 for s in stderr)
    # never queued, never restarted, never dropped: the budget held
    for key in ("restart_stamp_gap", "restart_backlog", "restart_stamp_backwards", "restart_stamp_early",
                "dropped_blocks_backlog", "generation"):
        assert int(last[key]) == 0, (key, last)
    latencies = np.array([float(v["publish_latency_ms"]) for v in ours if v["publish_latency_ms"] != "nan"])
    assert np.percentile(latencies, 95) <= 1e3 * BUDGET_S and latencies.max() <= 3e3 * BUDGET_S, latencies
    # recovered after the hog: a window of every state again, without the WARN, and its spectrum (later
    # windows may fall behind again on a machine other jobs load)
    caught_up = [v for v in ours[after:] if v["sampled_fraction"] == "1" and "condition/budget" not in v]
    assert caught_up, [v["sampled_fraction"] for v in ours[after:]]
    assert len(spectra) > marks["after"][1] and np.isfinite(spectra[-1].data).all()
    assert "monitor caught up" in monitor.log()
