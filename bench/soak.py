"""Soak test: two robots (simulator + monitor each, in two namespaces) for ``--minutes``, with pushes,
kills and a CPU hog.

Starts, on a private ROS domain (the test harness, test/ros_harness.py), a
simulator and a monitor for each of ``--robots`` in the namespaces ``/robot0``,
``/robot1``, ...  Meanwhile it:

* calls every simulator's ``~/perturb`` every ``--perturb-every`` s;
* every ``--restart-every`` minutes kills (SIGKILL) every monitor and
  simulator and starts them again, timing the first full window of the new
  monitor (first ``~/robustness``) against its bound: start-up (``ready`` in its
  log and the simulator's) + `DISCOVERY_S` for the fresh processes to find each other + ``window`` steps at the simulator's rate + the transient + 2 hops;
* from minute ``--hog-at`` runs ``--hog-spinners`` processes spinning on the
  cores for ``--hog-minutes``;
* samples every ``--sample-every`` s the RSS of each node process (VmRSS,
  MiB) and the latest ``/diagnostics`` of each node.

Every ``~/robustness`` and ``~/robustness_stderr`` is collected: a non-finite one is a wrong
number; the ranges of the fully computed (standard error 0) and of the subsampled windows' L_λ are
tabled beside each other.

Verdict: PASS when no node exited on its own, each process's RSS grew by at most
``--rss-growth-mib`` between its first sample after ``--warm-up`` s of its life and its last,
every monitor published windows in every life, every first window after a restart came within its
bound, every push was accepted, and no number was non-finite.  Not part of the test suite; writes
a markdown report (default docs/soak.md).

    .venv/bin/python bench/soak.py --minutes 60
    .venv/bin/python bench/soak.py --minutes 6 --restart-every 2 --hog-at 3 --hog-minutes 1
"""
from __future__ import annotations

import argparse
import datetime
import math
import os
import pathlib
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "test"))

import lyap_monitor  # noqa: E402,F401  (XLA flag before jax)
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from lyap_monitor import systems  # noqa: E402
from ros_harness import NodeProcess, Probe, private_domain  # noqa: E402

WINDOW, HOP, TRANSIENT = 500, 100, 100
DISCOVERY_S = 1.0  # [s] allowance for fresh DDS participants to discover each other (a choice, not a measurement)


def rss_mib(pid: int) -> float:
    """Resident set size of ``pid`` in MiB (VmRSS, /proc/<pid>/status); NaN once it is gone."""
    try:
        for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except FileNotFoundError:
        pass
    return float("nan")


def latest(diagnostics: list, name: str) -> dict:
    for msg in reversed(list(diagnostics)):
        for status in msg.status:
            if status.name == name:
                return {"level": int.from_bytes(status.level, "little") if isinstance(status.level, bytes)
                        else int(status.level), "message": status.message,
                        **{kv.key: kv.value for kv in status.values}}
    return {}


class Robot:
    """One robot's simulator and monitor in namespace ``ns``, restarted as a pair; its published windows."""

    def __init__(self, name: str, ns: str, probe: Probe):
        self.name, self.ns, self.system = name, ns, systems.get(name)
        self.values: list[tuple[float, float]] = []  # (monotonic receive time, L_λ)
        self.stderrs: list[float] = []
        probe.subscribe(Float64, f"/{ns}/monitor/robustness", lambda m: self.values.append((time.monotonic(), m.data)),
                        1000)
        probe.subscribe(Float64, f"/{ns}/monitor/robustness_stderr", lambda m: self.stderrs.append(m.data), 1000)
        self.lives: list[dict] = []
        self.sim = self.mon = None

    def start(self) -> None:
        ns = ["-r", f"__ns:=/{self.ns}"]
        started = time.monotonic()
        self.sim = NodeProcess("simulator", *ns, params=dict(robot=self.name, backend="mujoco"))
        self.mon = NodeProcess("monitor", *ns, params=dict(robot=self.name, window=WINDOW, hop=HOP,
                                                           transient=TRANSIENT))
        self.lives.append({"started": started, "values_before": len(self.values), "samples": [],
                           "first_window_s": math.nan, "bound_s": math.nan, "ready_s": math.nan})

    def wait_ready(self, timeout: float) -> None:
        life = self.lives[-1]
        ready = max(self.sim.wait_for_log("ready", timeout), self.mon.wait_for_log("ready", timeout))
        rate = 1.0 / self.system.dt  # the simulator's default rate is real time
        life["ready_s"] = ready
        life["bound_s"] = ready + DISCOVERY_S + (WINDOW + TRANSIENT + 2 * HOP) / rate

    def kill(self) -> None:
        for p in (self.sim, self.mon):
            if p.proc.poll() is None:
                os.killpg(p.proc.pid, 9)
                p.proc.wait(10)

    def exited(self) -> str | None:
        for p in (self.sim, self.mon):
            if p.proc.poll() is not None:
                return f"/{self.ns}/{p.name} exited with {p.proc.returncode}:\n{p.log()[-2000:]}"
        return None

    def sample(self, diagnostics: list, t: float) -> str:
        """Record RSS and the latest /diagnostics of this life at ``t`` [s]; a one-line summary."""
        life = self.lives[-1]
        m = latest(diagnostics, f"/{self.ns}/lyap_monitor: {self.name}")
        s = {"t": t, "age": time.monotonic() - life["started"], "rss_sim": rss_mib(self.sim.proc.pid),
             "rss_mon": rss_mib(self.mon.proc.pid), "monitor": m,
             "simulator": latest(diagnostics, f"/{self.ns}/simulator: {self.name}")}
        life["samples"].append(s)
        return (f"{self.ns}: RSS {s['rss_sim']:.0f}/{s['rss_mon']:.0f} MiB windows "
                f"{m.get('windows_published', '?')} fraction {m.get('sampled_fraction', '?')}")

    def note_first_window(self) -> None:
        life = self.lives[-1]
        if math.isnan(life["first_window_s"]) and len(self.values) > life["values_before"]:
            life["first_window_s"] = self.values[life["values_before"]][0] - life["started"]


def run(args) -> dict:
    private_domain()
    probe = Probe("soak")
    diagnostics = probe.collect(DiagnosticArray, "/diagnostics", 100)
    robots = [Robot(name, f"robot{i}", probe) for i, name in enumerate(args.robots)]
    pushes, push_failures, spinners, exits, hog = 0, 0, [], [], [math.nan, math.nan]
    start = time.monotonic()
    end = start + 60.0 * args.minutes
    try:
        for r in robots:
            r.start()
        for r in robots:
            r.wait_ready(600.0)
        next_push, next_sample = time.monotonic() + args.perturb_every, time.monotonic()
        next_restart = start + 60.0 * args.restart_every
        hog_start, hog_end = start + 60.0 * args.hog_at, start + 60.0 * (args.hog_at + args.hog_minutes)
        while time.monotonic() < end:
            now = time.monotonic()
            if hog_start <= now < hog_end and not spinners:
                spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True)
                            for _ in range(args.hog_spinners)]  # own sessions: the scheduler shares by session
                hog[0] = now - start
            if now >= hog_end and spinners:
                for p in spinners:
                    p.kill()
                spinners, hog[1] = [], now - start
            if now >= next_restart and now < end - 60.0:
                for r in robots:
                    r.kill()
                for r in robots:
                    r.start()
                for r in robots:
                    r.wait_ready(600.0)
                next_restart += 60.0 * args.restart_every
                continue
            if now >= next_push:
                for r in robots:
                    response = probe.call(Trigger, f"/{r.ns}/simulator/perturb", Trigger.Request(), timeout=10.0)
                    pushes += 1
                    push_failures += not response.success
                next_push += args.perturb_every
            for r in robots:
                r.note_first_window()
                if (why := r.exited()) is not None:
                    exits.append(why)
                    raise RuntimeError(why)
            if now >= next_sample:
                print(f"t={now - start:6.0f} s  " + "  ".join(r.sample(diagnostics, now - start) for r in robots),
                      flush=True)
                next_sample += args.sample_every
            time.sleep(0.2)
    finally:
        for p in spinners:
            p.kill()
        codes = {}
        for r in robots:
            codes[r.ns] = (r.sim.stop(), r.mon.stop()) if r.sim is not None else None
        probe.close()
    return {"robots": robots, "pushes": pushes, "push_failures": push_failures, "exits": exits,
            "exit_codes": codes, "hog": hog, "span": time.monotonic() - start}


def life_stats(life: dict, warm_up: float) -> dict:
    """RSS growth of one life after its warm-up [MiB] and its windows published."""
    samples = [s for s in life["samples"] if s["age"] >= warm_up] or life["samples"][-1:]
    growth = {k: (samples[-1][k] - samples[0][k]) if samples else math.nan for k in ("rss_sim", "rss_mon")}
    windows = int(life["samples"][-1]["monitor"].get("windows_published", 0)) if life["samples"] else 0
    return {"growth": growth, "windows": windows, "n": len(samples)}


def numbers(robot: Robot) -> dict:
    """Non-finite values, and the ranges of fully computed and of subsampled windows' L_λ."""
    k = min(len(robot.values), len(robot.stderrs))
    v, se = np.array([x for _, x in robot.values[:k]]), np.array(robot.stderrs[:k])
    bad = int(np.sum(~np.isfinite(v)) + np.sum(~np.isfinite(se)))
    exact, sampled = v[se == 0], v[se > 0]
    rng = lambda a: (float(a.min()), float(a.max())) if a.size else (math.nan, math.nan)  # noqa: E731
    return {"non_finite": bad, "windows": k, "exact": rng(exact), "sampled": rng(sampled),
            "n_sampled": int(sampled.size),
            "stderr_med": float(np.median(se[se > 0])) if (se > 0).any() else 0.0}


def verdict(result: dict, args) -> tuple[bool, dict]:
    stats = {r.ns: [life_stats(life, args.warm_up) for life in r.lives] for r in result["robots"]}
    nums = {r.ns: numbers(r) for r in result["robots"]}
    rss_ok = all(max(s["growth"].values()) <= args.rss_growth_mib for lives in stats.values() for s in lives
                 if s["n"] >= 2)
    windows_ok = all(s["windows"] > 0 for lives in stats.values() for s in lives)
    first_ok = all(life["first_window_s"] <= life["bound_s"] for r in result["robots"] for life in r.lives)
    ok = (not result["exits"] and rss_ok and windows_ok and first_ok and result["push_failures"] == 0
          and all(n["non_finite"] == 0 for n in nums.values()))
    return ok, {"lives": stats, "numbers": nums, "rss_ok": rss_ok, "windows_ok": windows_ok, "first_ok": first_ok}


def report(result: dict, args, ok: bool, stats: dict) -> str:
    robots = result["robots"]
    lines = [
        "# Soak test: two robots, pushes, kills and a CPU hog",
        "",
        f"Run {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC on this machine "
        f"({os.cpu_count()} cores, shared; load average at the end {os.getloadavg()[0]:.1f}): "
        + ", ".join(f"`{r.name}` in `/{r.ns}`" for r in robots)
        + f", {args.minutes:g} min ({result['span']:.0f} s), simulators at their nominal rate, monitors with "
        f"their defaults but window {WINDOW} / hop {HOP} / transient {TRANSIENT} steps; `~/perturb` every "
        f"{args.perturb_every:g} s; every monitor and simulator SIGKILLed and restarted every "
        f"{args.restart_every:g} min; {args.hog_spinners} spinning processes from "
        f"{result['hog'][0]:.0f} s to {result['hog'][1]:.0f} s.",
        "",
        f"Reproduce: `.venv/bin/python bench/soak.py {' '.join(sys.argv[1:])}`",
        "",
        f"**Verdict: {'PASS' if ok else 'FAIL'}** — no node exited on its own ({len(result['exits'])} did); "
        f"RSS growth of each process after {args.warm_up:g} s of its life ≤ {args.rss_growth_mib:g} MiB "
        f"({'yes' if stats['rss_ok'] else 'no'}); windows in every life ({'yes' if stats['windows_ok'] else 'no'}); "
        f"first window after each (re)start within start-up + window + transient + 2 hops "
        f"({'yes' if stats['first_ok'] else 'no'}); pushes {result['pushes']} ({result['push_failures']} failed); "
        f"non-finite numbers {sum(n['non_finite'] for n in stats['numbers'].values())}.",
        "",
        "| robot | life | start-up [s] | first window [s] (bound) | windows published | RSS sim / monitor at the end "
        "[MiB] | growth after warm-up sim / monitor [MiB] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in robots:
        for i, (life, s) in enumerate(zip(r.lives, stats["lives"][r.ns])):
            last = life["samples"][-1] if life["samples"] else {"rss_sim": math.nan, "rss_mon": math.nan}
            lines.append(f"| /{r.ns} {r.name} | {i} | {life['ready_s']:.1f} | {life['first_window_s']:.1f} "
                         f"({life['bound_s']:.1f}) | {s['windows']} | {last['rss_sim']:.0f} / {last['rss_mon']:.0f} | "
                         f"{s['growth']['rss_sim']:+.1f} / {s['growth']['rss_mon']:+.1f} |")
    lines += ["", "| robot | windows | fully computed L_λ range [1/s] | subsampled windows | their L_λ range [1/s] | "
              "median stderr [1/s] | non-finite |", "|---|---|---|---|---|---|---|"]
    for r in robots:
        n = stats["numbers"][r.ns]
        lines.append(f"| /{r.ns} {r.name} | {n['windows']} | {n['exact'][0]:.4g} … {n['exact'][1]:.4g} | "
                     f"{n['n_sampled']} | {n['sampled'][0]:.4g} … {n['sampled'][1]:.4g} | {n['stderr_med']:.3g} | "
                     f"{n['non_finite']} |")
    lines += ["", "Samples (every ~1/10 of the run): t [s], per robot: monitor status, sampled fraction, "
              "restarts by stamp gap, publish latency p95 [ms].", "",
              "| t [s] | " + " | ".join(f"/{r.ns}" for r in robots) + " |", "|---|" + "---|" * len(robots)]
    rows = sorted({round(s["t"]) for r in robots for life in r.lives for s in life["samples"]})
    for t in rows[::max(1, len(rows) // 10)]:
        cells = []
        for r in robots:
            found = [s for life in r.lives for s in life["samples"] if round(s["t"]) == t]
            m = found[0]["monitor"] if found else {}
            cells.append(f"{m.get('message', '?')[:60]}; {m.get('sampled_fraction', '?')}; "
                         f"{m.get('restart_stamp_gap', '?')}; {m.get('publish_latency_p95_ms', '?')}")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    if result["exits"]:
        lines += ["", "Exits:", "", *("    " + line for why in result["exits"] for line in why.splitlines())]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--robots", nargs="+", default=["manipulator", "quadruped"])
    parser.add_argument("--perturb-every", type=float, default=10.0, help="[s]")
    parser.add_argument("--restart-every", type=float, default=10.0, help="[min]")
    parser.add_argument("--hog-at", type=float, default=25.0, help="[min]")
    parser.add_argument("--hog-minutes", type=float, default=5.0)
    parser.add_argument("--hog-spinners", type=int, default=2 * (os.cpu_count() or 2))
    parser.add_argument("--sample-every", type=float, default=10.0, help="[s]")
    parser.add_argument("--warm-up", type=float, default=60.0, help="RSS baseline this long into a life [s]")
    parser.add_argument("--rss-growth-mib", type=float, default=20.0, help="allowed RSS growth per life [MiB]")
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
