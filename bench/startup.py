"""Start-up time of the nodes on a first start (empty compilation cache) and a second start (same cache).

For each of ``--starts`` starts, on a private ROS domain and with one fresh
persistent compilation cache directory shared by all starts:

* simulator + monitor (node defaults for ``--robot``; the monitor started
  with the simulator): seconds from the monitor's process start to its
  "ready" log line and to its first ``/monitor/spectrum`` message (the first
  full window: ``window`` + ``transient`` steps of simulation after the
  stream starts);
* optimizer (node defaults, warm-up for ``--robot``, started alone after the
  monitor pair is stopped): seconds to "ready".

Writes a markdown report (default docs/bench_startup.md).

    .venv/bin/python bench/startup.py --starts 2
"""
from __future__ import annotations

import argparse
import datetime
import os
import pathlib
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "test"))

from std_msgs.msg import Float64MultiArray  # noqa: E402

from ros_harness import NodeProcess, Probe, private_domain  # noqa: E402


def monitor_start(robot: str, timeout: float) -> dict:
    private_domain()
    sim = NodeProcess("simulator", params=dict(robot=robot))
    mon = NodeProcess("monitor", params=dict(robot=robot))
    probe = Probe()
    spectra = probe.collect(Float64MultiArray, "/monitor/spectrum")
    try:
        ready = mon.wait_for_log("ready", timeout)
        probe.wait_for(lambda: len(spectra) >= 1, timeout, "first full window")
        first = time.monotonic() - mon.started
        return {"simulator ready [s]": sim.wait_for_log("ready", 0.0), "monitor ready [s]": ready,
                "monitor first full window [s]": first}
    finally:
        probe.close()
        mon.stop()
        sim.stop()


def optimizer_start(robot: str, timeout: float) -> dict:
    private_domain()
    opt = NodeProcess("optimizer", params=dict(warm_up_robot=robot))
    try:
        return {"optimizer ready [s]": opt.wait_for_log("ready", timeout)}
    finally:
        opt.stop()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="manipulator")
    parser.add_argument("--starts", type=int, default=2)
    parser.add_argument("--timeout", type=float, default=1800.0)
    parser.add_argument("--skip-optimizer", action="store_true", help="measure the simulator and monitor only")
    parser.add_argument("--out", default=str(ROOT / "docs" / "bench_startup.md"))
    args = parser.parse_args()
    cache = tempfile.mkdtemp(prefix="lyap-startup-cache-")
    os.environ["LYAP_MONITOR_COMPILE_CACHE"] = cache  # the harness's own temp dir is replaced
    rows = []
    for i in range(args.starts):
        load = os.getloadavg()[0]
        row = {"start": i + 1, "load (1 min)": round(load, 1),
               **monitor_start(args.robot, args.timeout),
               **({} if args.skip_optimizer else optimizer_start(args.robot, args.timeout))}
        rows.append({k: round(v, 1) if isinstance(v, float) else v for k, v in row.items()})
        print(rows[-1], flush=True)
    keys = list(rows[0])
    lines = [f"# Node start-up: first vs second start ({args.robot})", "",
             f"`bench/startup.py --robot {args.robot} --starts {args.starts}"
             f"{' --skip-optimizer' if args.skip_optimizer else ''}`, "
             f"{datetime.date.today()}, {os.cpu_count()} cores; start 1 with an empty persistent "
             "compilation cache, later starts with the cache start 1 filled. Node defaults "
             "(monitor: window 1000, hop 100, transient 200; optimizer: horizon_s 1.0, iterations 20).", "",
             "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows]
    pathlib.Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
