"""Wall time of the optimizer node's ``~/optimize`` with a robot's config file, simulator running.

    .venv/bin/python bench/optimize_node.py [--robot quadruped] [--calls 1] [--out FILE]

Starts ``simulator`` and ``optimizer`` with ``config/<robot>.yaml`` (the
node defaults of that robot, as ``ros2 launch`` gives them) on a private ROS
domain, waits for both to be ready, then times each ``~/optimize`` call from
request to response and reports the answer's status, backend, cost and L_λ
before and after (the optimiser's rollout from x0, the answer's
``robustness_quantity``), the gains it changed, and the XLA compiles the call
caused.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "test"))

from std_srvs.srv import Trigger  # noqa: E402

from ros_harness import NodeProcess, Probe, private_domain  # noqa: E402


def _changes(changes: dict) -> str:
    """``Kd [5, 5] → [9.1, 7.3]; ...`` (3 significant digits)."""
    show = lambda v: json.dumps(float(f"{v:.3g}") if isinstance(v, float) else [float(f"{x:.3g}") for x in v])  # noqa: E731
    return "; ".join(f"{k} {show(c['before'])} → {show(c['after'])}" for k, c in changes.items()) or "none"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="quadruped")
    parser.add_argument("--calls", type=int, default=1)
    parser.add_argument("--timeout", type=float, default=1800.0)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    private_domain()
    config = str(ROOT / "config" / f"{args.robot}.yaml")
    sim = NodeProcess("simulator", params_file=config)
    opt = NodeProcess("optimizer", params_file=config)
    probe = Probe()
    rows = []
    try:
        sim_ready, opt_ready = sim.wait_for_log("ready", args.timeout), opt.wait_for_log("ready", args.timeout)
        for call in range(1, args.calls + 1):
            start = time.monotonic()
            response = probe.call(Trigger, "/optimizer/optimize", Trigger.Request(), timeout=args.timeout)
            wall = time.monotonic() - start
            report = json.loads(response.message)
            before, after = report.get("before", {}), report.get("after", {})
            rows.append(f"| {args.robot} | {call} | {wall:.1f} | {report['status']} | {report.get('backend', '?')} | "
                        f"{before.get('cost', float('nan')):.4g} → {after.get('cost', float('nan')):.4g} | "
                        f"{before.get('robustness', float('nan')):.4g} → {after.get('robustness', float('nan')):.4g} | "
                        f"{_changes(report.get('changes', {}))} | {report.get('compiled_during_call')} |")
            print(rows[-1], flush=True)
    finally:
        probe.close()
        opt.stop()
        sim.stop()
    text = (f"`bench/optimize_node.py {' '.join(argv or sys.argv[1:])}` with `config/{args.robot}.yaml`; simulator "
            f"ready after {sim_ready:.1f} s, optimizer after {opt_ready:.1f} s; load average at the end "
            f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores.\n\n"
            "| robot | call | wall [s] | status | backend | cost before → after | L_λ [1/s] before → after | "
            "gains changed | compiled during call |\n|---|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n")
    print(text)
    if args.out:
        pathlib.Path(args.out).write_text("# The optimizer node's `~/optimize` with a robot's config\n\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
