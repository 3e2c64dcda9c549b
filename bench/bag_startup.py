"""Start-up of ``lyap bag`` on a user's model with the ``fd`` backend: nothing to compile.

    .venv/bin/python bench/bag_startup.py [--models MODEL=SPEC ...] [--repeats 3] [--out docs/bench_bag_startup.md]

For each model (an MJCF/URDF file ``=`` a controller spec), a short recording
of its closed loop (MuJoCo C twin, ``--steps`` states as JointState, plus
Odometry for a floating base) is written as an MCAP bag, then ``lyap bag``
is run on it as a fresh process with ``--window`` = ``--hop`` = the whole
recording: once with an empty compilation cache (a new temporary
``LYAP_MONITOR_COMPILE_CACHE``: the first run on a machine), then
``--repeats`` times with the cache that run filled (every later run).
Reported, in wall seconds of the fresh process: ``python -c "import
lyap_monitor"`` alone, and the whole ``lyap bag --no-figure`` run (import,
model build, reading the bag, the Jacobians of its states and the spectrum)
— an upper bound on its start-up —, and the same with its figure
(matplotlib).
"""
from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
MODELS = [f"{ROOT}/test/models/quad12.xml={ROOT}/bench/specs/quad12_pd.yaml",
          f"{ROOT}/test/models/arm7_gripper.xml={ROOT}/bench/specs/arm7_pd.yaml"]


def record(path: pathlib.Path, system, steps: int) -> None:
    """``steps`` states of ``system``'s C closed loop from x0, stamped i·dt, as a bag at ``path``."""
    from lyap_monitor import bag, jacobians, message_fields
    layout = message_fields.layout_for(system)
    records = []
    for i, x in enumerate(jacobians.c_trajectory(system, system.params, steps)):
        stamp = (i + 1) * round(system.dt * 1e9)
        pos, vel = message_fields.joint_fields(x, layout)
        records.append(("/joint_states", bag.JOINT_STATE, stamp,
                        bag.joint_state_message(stamp, list(layout.joint_names), pos, vel)))
        if layout.floating_base:
            p, q, lin, ang = message_fields.odometry_fields(x, layout)
            records.append(("/odom", bag.ODOMETRY, stamp, bag.odometry_message(stamp, "base", p, q, lin, ang)))
    bag.write_bag(path, records)


def timed(argv: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, env=dict(os.environ))
    return time.perf_counter() - start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=MODELS, metavar="MODEL=SPEC")
    parser.add_argument("--steps", type=int, default=100, help="states in the recording")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    from lyap_monitor.systems import closed_loop
    lyap = str(pathlib.Path(sys.executable).parent / "lyap")
    # the floor of every command: the package with JAX (the package alone no longer imports jax)
    imports = [timed([sys.executable, "-c", "import lyap_monitor, jax"]) for _ in range(args.repeats)]
    rows = [f"| `import lyap_monitor, jax` | — | — | {min(imports):.2f} | {statistics.median(imports):.2f} |"]
    with tempfile.TemporaryDirectory() as tmp:
        for entry in args.models:
            model, _, spec = entry.partition("=")
            system = closed_loop.load(model, spec or None)
            rec = pathlib.Path(tmp) / system.name
            record(rec, system, args.steps)
            command = [lyap, "bag", str(rec), "--model", model, *(["--controller", spec] if spec else []),
                       "--backend", "fd", "--window", str(args.steps), "--hop", str(args.steps),
                       "--transient", "0", "--out", str(pathlib.Path(tmp) / f"{system.name}-out"), "--json"]
            for label, extra in (("", ["--no-figure"]), (" + spectrum.png", [])):
                os.environ["LYAP_MONITOR_COMPILE_CACHE"] = tempfile.mkdtemp(dir=tmp)  # empty
                cold = timed(command + extra)
                warm = [timed(command + extra) for _ in range(args.repeats)]
                rows.append(f"| `lyap bag` {system.name}{label} | {system.tangent_dim} | {cold:.2f} | "
                            f"{min(warm):.2f} | {statistics.median(warm):.2f} |")
                print(rows[-1], flush=True)
    load = os.getloadavg()[0]
    text = (f"`bench/bag_startup.py {' '.join(argv or sys.argv[1:])}` — {args.steps}-state recordings, "
            f"one fresh process with an empty compilation cache, then {args.repeats} with the filled cache; "
            f"load average at the end {load:.1f} on {os.cpu_count()} cores.\n\n"
            "| run | d | empty cache [s] | filled cache min [s] | filled cache median [s] |\n"
            "|---|---|---|---|---|\n" + "\n".join(rows) + "\n")
    print(text)
    if args.out:
        pathlib.Path(args.out).write_text("# `lyap bag` start-up on users' models (fd backend)\n\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
