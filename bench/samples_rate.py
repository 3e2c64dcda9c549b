"""Cost of the monitor's pipeline without DDS: per message and per block, in-process.

    .venv/bin/python bench/samples_rate.py [--messages 100000] [--blocks 20] [--out FILE]

* ``SampleStream.add_joint_state`` per JointState (fields as rclpy delivers them:
  a list of names and ``array.array('d')`` values), manipulator; window 1000 / hop 100.
* ``samples.feed`` per block of hop = 100 states (Jacobians + ``stream_update``,
  after one warm-up call), manipulator, each backend and method.

The implied rate is 1e6 / (µs per message + µs per state of the block step): the
highest JointState rate one core could follow if DDS and rclpy cost nothing.
Prints a markdown table (and writes it to ``--out``).
"""
from __future__ import annotations

import argparse
import array
import pathlib
import time

import numpy as np

import lyap_monitor  # noqa: F401  (float64, XLA flag)
from lyap_monitor import jacobians, message_fields, samples, systems

WINDOW, HOP = 1000, 100


def per_message_us(system, n: int) -> float:
    layout = message_fields.layout_for(system)
    stream = samples.SampleStream(layout, dt=system.dt, hop=HOP)
    names = list(layout.joint_names)
    pos, vel = array.array("d", [0.1] * len(names)), array.array("d", [0.2] * len(names))
    dt_ns = round(system.dt * message_fields.NS_PER_S)
    start = time.perf_counter()
    for k in range(n):
        stream.add_joint_state(*message_fields.ns_to_stamp(k * dt_ns), names, pos, vel)
    return (time.perf_counter() - start) / n * 1e6


def per_state_us(system, backend: str, method: str, blocks: int) -> float:
    fn = jacobians.make_jacobian_fn(system, backend)
    states = jacobians.c_trajectory(system, system.params, HOP * (blocks + 1)).reshape(blocks + 1, HOP, -1)
    est, _, _ = samples.feed(samples.EMPTY_WINDOW, 0, states[0], fn, system.params, method=method,
                             window=WINDOW, dt=system.dt)
    start = time.perf_counter()
    for b in states[1:]:
        est, result, _ = samples.feed(est, 0, b, fn, system.params, method=method, window=WINDOW, dt=system.dt)
    assert np.isfinite(result.exponents).all()
    return (time.perf_counter() - start) / (blocks * HOP) * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=100_000)
    parser.add_argument("--blocks", type=int, default=20)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    system = systems.get("manipulator")
    msg_us = per_message_us(system, args.messages)
    rows = ["| robot | backend | method | SampleStream µs/message | block step µs/state (hop 100) | implied max rate [Hz] |",
            "|---|---|---|---|---|---|"]
    for backend in ("fd", "mjx"):
        for method in ("qr", "svd"):
            state_us = per_state_us(system, backend, method, args.blocks)
            rows.append(f"| manipulator | {backend} | {method} | {msg_us:.2f} | {state_us:.1f} | "
                        f"{1e6 / (msg_us + state_us):.0f} |")
    table = "\n".join(rows) + "\n"
    print(table)
    if args.out:
        pathlib.Path(args.out).write_text(table)


if __name__ == "__main__":
    main()
