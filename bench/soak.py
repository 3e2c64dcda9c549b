"""Soak test: simulator + monitor for ``--minutes`` at the nominal rate, with periodic pushes.

Starts both nodes as separate processes on a private ROS domain (the test
harness, test/ros_harness.py), calls ``/simulator/perturb`` every
``--perturb-every`` s and samples every ``--sample-every`` s:

* RSS of each node process (``VmRSS`` of /proc/<pid>/status, MiB);
* the latest ``/diagnostics`` of both nodes (simulator steps; monitor
  samples received, windows computed, window restarts by reason, dropped
  Jacobian blocks, rejected messages);
* ``/joint_states`` received by this process (sensor-data QoS) and the steps
  missing between consecutive stamps (stamp difference / dt − 1).

Verdict: PASS when each process's RSS grows by at most ``--rss-growth-mib``
between the first sample after ``--warm-up`` s and the last sample, the
monitor computed windows throughout and no node exited.  Not part of the test
suite; writes a markdown report (default docs/soak.md).

    .venv/bin/python bench/soak.py --minutes 10
"""
from __future__ import annotations

import argparse
import datetime
import os
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "test"))

import lyap_monitor  # noqa: E402,F401  (XLA flag before jax)
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from lyap_monitor import message_fields, systems  # noqa: E402
from ros_harness import NodeProcess, Probe, private_domain  # noqa: E402


def rss_mib(pid: int) -> float:
    """Resident set size of ``pid`` in MiB (VmRSS, /proc/<pid>/status)."""
    for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


class StampCounter:
    """Counts received JointStates and the steps missing between consecutive stamps."""

    def __init__(self, dt: float):
        self.dt, self.received, self.missing, self.backwards, self._last = dt, 0, 0, 0, None

    def __call__(self, msg: JointState) -> None:
        t = message_fields.ns_to_seconds(message_fields.stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec))
        self.received += 1
        if self._last is not None:
            steps = round((t - self._last) / self.dt)
            if steps <= 0:
                self.backwards += 1
            else:
                self.missing += steps - 1
        self._last = t


def latest(diagnostics: list, name: str) -> dict:
    for msg in reversed(list(diagnostics)):
        for status in msg.status:
            if status.name == name:
                return {"level": int.from_bytes(status.level, "little") if isinstance(status.level, bytes)
                        else int(status.level), "message": status.message,
                        **{kv.key: kv.value for kv in status.values}}
    return {}


def run(args) -> dict:
    system = systems.get(args.robot)
    private_domain()
    sim = NodeProcess("simulator", params=dict(robot=args.robot))
    mon = NodeProcess("monitor", params=dict(robot=args.robot, window=args.window, hop=args.hop,
                                             transient=args.hop))
    probe = Probe("soak")
    diagnostics = probe.collect(DiagnosticArray, "/diagnostics")
    counter = StampCounter(system.dt)
    probe.subscribe(JointState, "/joint_states", counter, qos_profile_sensor_data)
    samples, pushes, push_failures = [], 0, 0
    try:
        for p in (sim, mon):
            p.wait_for_log("ready", 600.0)
        start = time.monotonic()
        next_push = start + args.perturb_every
        next_sample = start
        end = start + 60.0 * args.minutes
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= next_push:
                response = probe.call(Trigger, "/simulator/perturb", Trigger.Request(), timeout=10.0)
                pushes += 1
                push_failures += not response.success
                next_push += args.perturb_every
            if now >= next_sample:
                for p in (sim, mon):
                    if p.proc.poll() is not None:
                        raise RuntimeError(f"{p.name} exited with {p.proc.returncode}:\n{p.log()[-2000:]}")
                s, m = latest(diagnostics, f"simulator: {args.robot}"), latest(diagnostics, f"lyap_monitor: {args.robot}")
                samples.append({"t": now - start, "rss_sim": rss_mib(sim.proc.pid), "rss_mon": rss_mib(mon.proc.pid),
                                "steps": int(s.get("steps", 0)), "received": counter.received,
                                "missing": counter.missing, "windows": int(m.get("windows_computed", 0)),
                                "monitor": m, "simulator": s})
                print(f"t={samples[-1]['t']:6.0f} s  RSS sim {samples[-1]['rss_sim']:7.1f} MiB  "
                      f"mon {samples[-1]['rss_mon']:7.1f} MiB  steps {samples[-1]['steps']}  "
                      f"windows {samples[-1]['windows']}  missing {counter.missing}", flush=True)
                next_sample += args.sample_every
            time.sleep(0.2)
        alive = sim.proc.poll() is None and mon.proc.poll() is None
    finally:
        probe.close()
        codes = {"simulator": sim.stop(), "monitor": mon.stop()}
    return {"samples": samples, "pushes": pushes, "push_failures": push_failures, "alive": alive,
            "exit_codes": codes, "counter": counter, "system": system}


def verdict(result: dict, args) -> tuple[bool, dict]:
    samples = result["samples"]
    warm = [s for s in samples if s["t"] >= args.warm_up] or samples[-1:]
    growth = {k: warm[-1][k] - warm[0][k] for k in ("rss_sim", "rss_mon")}
    t = np.array([s["t"] for s in warm])
    slope = {k: (float(np.polyfit(t, [s[k] for s in warm], 1)[0]) * 3600.0 if len(warm) > 2 else float("nan"))
             for k in ("rss_sim", "rss_mon")}
    windows = [s["windows"] for s in samples]
    steady = windows[-1] > windows[len(windows) // 2] > 0
    ok = (all(g <= args.rss_growth_mib for g in growth.values()) and steady and result["alive"]
          and result["push_failures"] == 0)
    return ok, {"growth": growth, "slope": slope, "steady": steady}


def report(result: dict, args, ok: bool, stats: dict) -> str:
    samples = result["samples"]
    first, last = samples[0], samples[-1]
    span = last["t"] - first["t"]

    def delta(source: str, key: str) -> int:
        return int(last[source].get(key, 0)) - int(first[source].get(key, 0))
    steps = last["steps"] - first["steps"]
    received = last["received"] - first["received"]
    lines = [
        "# Soak test: simulator + monitor",
        "",
        f"Run {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC on this machine "
        f"({os.cpu_count()} cores, shared with other jobs): robot `{args.robot}`, "
        f"{args.minutes:g} min at the nominal rate (1/dt = {1 / result['system'].dt:g} steps/s), "
        f"monitor window {args.window} / hop {args.hop} steps, `~/perturb` every {args.perturb_every:g} s, "
        f"samples every {args.sample_every:g} s.",
        "",
        f"Reproduce: `.venv/bin/python bench/soak.py --minutes {args.minutes:g}`",
        "",
        f"**Verdict: {'PASS' if ok else 'FAIL'}** — bound: RSS growth of each process between the first "
        f"sample after {args.warm_up:g} s and the last sample ≤ {args.rss_growth_mib:g} MiB; the monitor "
        "keeps computing windows; no node exits; every push accepted.",
        "",
        "| | simulator | monitor |",
        "|---|---|---|",
        f"| RSS at first sample [MiB] | {first['rss_sim']:.1f} | {first['rss_mon']:.1f} |",
        f"| RSS after warm-up [MiB] | {last['rss_sim'] - stats['growth']['rss_sim']:.1f} | "
        f"{last['rss_mon'] - stats['growth']['rss_mon']:.1f} |",
        f"| RSS at the end [MiB] | {last['rss_sim']:.1f} | {last['rss_mon']:.1f} |",
        f"| growth after warm-up [MiB] | {stats['growth']['rss_sim']:+.1f} | {stats['growth']['rss_mon']:+.1f} |",
        f"| linear trend after warm-up [MiB/h] | {stats['slope']['rss_sim']:+.1f} | {stats['slope']['rss_mon']:+.1f} |",
        f"| exit code | {result['exit_codes']['simulator']} | {result['exit_codes']['monitor']} |",
        "",
        f"Counts between the first and the last sample ({span:.0f} s; counters from 1 Hz /diagnostics, ± 1 s):",
        "",
        "| count | value |",
        "|---|---|",
        f"| simulator steps published (its /diagnostics) | {steps} ({steps / max(span, 1e-9):.0f} steps/s; "
        f"nominal {1 / result['system'].dt:g}) |",
        f"| /joint_states received by the soak probe | {received} |",
        f"| steps missing between consecutive stamps at the probe (dropped on the way to it) | "
        f"{last['missing'] - first['missing']} |",
        f"| monitor samples received | {delta('monitor', 'samples_received')} |",
        f"| monitor windows computed | {delta('monitor', 'windows_computed')} |",
        f"| monitor window restarts: stamp gap (a dropped message) / backwards / backlog | "
        f"{delta('monitor', 'restart_stamp_gap')} / {delta('monitor', 'restart_stamp_backwards')} / "
        f"{delta('monitor', 'restart_backlog')} |",
        f"| monitor dropped Jacobian blocks | {delta('monitor', 'dropped_jacobians')} |",
        f"| ~/perturb calls (failed) | {result['pushes']} ({result['push_failures']}) |",
        f"| monitor status at the end | {last['monitor'].get('message', '?')} |",
        "",
        "The probe and the monitor subscribe best-effort (sensor-data QoS) to a 1 kHz topic; both are "
        "Python processes on a shared 2-core machine, so a missing stamp may be a message the "
        "subscriber's executor could not take in time rather than one lost by DDS.",
        "",
        "RSS over time [MiB]:",
        "",
        "| t [s] | simulator | monitor | sim steps | monitor windows | probe-missing steps |",
        "|---|---|---|---|---|---|",
    ]
    step = max(1, len(samples) // 20)
    for s in samples[::step] + ([last] if (len(samples) - 1) % step else []):
        lines.append(f"| {s['t']:.0f} | {s['rss_sim']:.1f} | {s['rss_mon']:.1f} | {s['steps']} | "
                     f"{s['windows']} | {s['missing']} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--robot", default="manipulator")
    parser.add_argument("--window", type=int, default=500, help="monitor window [steps]")
    parser.add_argument("--hop", type=int, default=100, help="monitor hop [steps]")
    parser.add_argument("--perturb-every", type=float, default=10.0, help="[s]")
    parser.add_argument("--sample-every", type=float, default=10.0, help="[s]")
    parser.add_argument("--warm-up", type=float, default=60.0, help="RSS baseline taken after this [s]")
    parser.add_argument("--rss-growth-mib", type=float, default=20.0, help="allowed RSS growth [MiB]")
    parser.add_argument("--out", default=str(ROOT / "docs" / "soak.md"))
    args = parser.parse_args(argv)
    result = run(args)
    ok, stats = verdict(result, args)
    text = report(result, args, ok, stats)
    pathlib.Path(args.out).write_text(text)
    print(text)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
