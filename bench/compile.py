"""Cold compile time of the arm co-design's loss-and-gradient program (`lyap_monitor.optimize`).

Each row runs in a fresh Python process with no persistent compilation cache:
trace + lower (wall), XLA compile (wall and CPU seconds of the process), the
optimised program's HLO instruction count, the first and a warm evaluation,
the loss and the gradient's norm (neither may depend on the compile options).
The cold start is trace + lower + compile: what a first ``~/optimize`` call
or ``lyap optimize manipulator --backend mjx`` waits before its first step,
beyond importing MJX and building the arm's model (done before the clock starts).
Rows, all the same program (the hand-written adjoint of `lyap_monitor.logdet_rollout`):

* ``shipped``: as `optimize.optimize` compiles it on the CPU, with
  `optimize.REVERSE_CPU_COMPILER_OPTIONS` (XLA:CPU's legacy LLVM emitters,
  optimisation level 1);
* ``XLA defaults``: no compile options (the MLIR fusion emitters, level 2);
* ``emitters off only`` and ``level 1 only``: one option each.

    .venv/bin/python bench/compile.py [--horizon 2000] [--out docs/bench_compile.md]

CPU seconds are the load-independent number on a shared machine (wall time
there is CPU time times the contention); the table states the load.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

ROWS = {"shipped": None, "XLA defaults": {},
        "emitters off only": {"xla_cpu_use_fusion_emitters": False},
        "level 1 only": {"xla_backend_optimization_level": 1}}


def measure(row: str, horizon: int) -> dict:
    """Compile the arm's ``value_and_grad`` cold in this process (called in a subprocess)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import lyap_monitor  # noqa: F401
    from lyap_monitor import _mjx, optimize, systems
    from lyap_monitor.box_map import to_unconstrained
    from lyap_monitor.systems import manipulator

    assert not jax.config.jax_compilation_cache_dir, "a persistent compilation cache is set"
    arm = systems.get("manipulator")
    keys = tuple(sorted(arm.params))
    _, value_and_grad = optimize._compiled(arm, horizon, keys, "reverse")
    if ROWS[row] is not None:  # the same function, jitted with other options
        value_and_grad = jax.jit(value_and_grad.__wrapped__, compiler_options=ROWS[row])
    u0 = {k: jnp.asarray(v) for k, v in to_unconstrained(arm, arm.params, keys).items()}
    args = (u0, {}, jnp.asarray(arm.x0)[None], optimize.default_weight(arm))
    _mjx.load()  # importing mujoco.mjx (about 1 s) and building the nominal mjx.Model are not compile time
    manipulator._nominal_mjx_model()
    t0 = time.perf_counter()
    lowered = value_and_grad.lower(*args)
    t1, c1 = time.perf_counter(), time.process_time()
    compiled = lowered.compile()
    t2, c2 = time.perf_counter(), time.process_time()
    loss, _, grad = compiled(*args)
    loss = float(loss)
    t3 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    t4 = time.perf_counter()
    grad_norm = float(np.linalg.norm(np.concatenate([np.ravel(g) for g in jax.tree.leaves(grad)])))
    options = optimize.REVERSE_CPU_COMPILER_OPTIONS if ROWS[row] is None else ROWS[row]
    return {"row": row, "horizon": horizon, "options": options,
            "trace_lower_s": t1 - t0, "compile_s": t2 - t1, "compile_cpu_s": c2 - c1,
            "hlo_instructions": sum(1 for line in compiled.as_text().splitlines() if " = " in line),
            "first_eval_s": t3 - t2, "eval_s": t4 - t3, "loss": loss, "grad_norm": grad_norm,
            "load": os.getloadavg()[0]}


def markdown(rows: list[dict], command: str) -> str:
    lines = ["# Cold compile of the arm co-design's loss and gradient", "",
             f"Command: `{command}` ({os.cpu_count()} cores; each row a fresh process, no persistent cache).", "",
             "| program | XLA options | trace + lower [s] | compile wall [s] | compile CPU [s] | cold start [s] | "
             "HLO instructions | first evaluation [s] | evaluation [s] | loss | gradient norm | load (1 min) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        options = ", ".join(f"{k}={v}" for k, v in r["options"].items()) or "none"
        lines.append(f"| {r['row']} ({r['horizon']} steps) | {options} | {r['trace_lower_s']:.1f} | "
                     f"{r['compile_s']:.1f} | {r['compile_cpu_s']:.1f} | "
                     f"{r['trace_lower_s'] + r['compile_s']:.1f} | {r['hlo_instructions']} | "
                     f"{r['first_eval_s']:.2f} | {r['eval_s']:.2f} | {r['loss']:.12g} | {r['grad_norm']:.12g} | "
                     f"{r['load']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=int, default=2000)
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    parser.add_argument("--repeat", type=int, default=1, help="measure the rows this many times, interleaved")
    parser.add_argument("--out", default="docs/bench_compile.md")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: one row, print JSON
    args = parser.parse_args(argv)
    if args.one:
        print(json.dumps(measure(args.one, args.horizon)))
        return 0
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    rows = []
    for _ in range(args.repeat):
        for row in args.rows:
            proc = subprocess.run([sys.executable, __file__, "--one", row, "--horizon", str(args.horizon)],
                                  capture_output=True, text=True, check=True, env=env)
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
            print(json.dumps(rows[-1]), file=sys.stderr)
    command = "python bench/compile.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = markdown(rows, command.strip())
    pathlib.Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
