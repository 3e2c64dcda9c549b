"""Cold compile time of the arm co-design's loss-and-gradient program (`lyap_monitor.optimize`).

Each row runs in a fresh Python process with no persistent compilation cache:
trace + lower (wall), XLA compile (wall and CPU seconds of the process), the
optimised program's HLO instruction count, the first and a warm evaluation,
and the loss (which must not depend on the compile options).  Rows:

* ``shipped``: the program as `optimize.optimize` compiles it;
* ``fusion emitters off``: the same program with XLA:CPU's legacy LLVM
  emitters instead of its MLIR fusion emitters (``xla_cpu_use_fusion_emitters``):
  less compile time, slower evaluations (docs/design.md);
* ``cheap LLVM passes``: ``xla_llvm_disable_expensive_passes``, alone and with
  the legacy emitters.

    .venv/bin/python bench/compile.py [--horizon 2000] [--gradient reverse] [--out docs/bench_compile.md]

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

ROWS = {"shipped": {}, "fusion emitters off": {"xla_cpu_use_fusion_emitters": False},
        "cheap LLVM passes": {"xla_llvm_disable_expensive_passes": True},
        "emitters off + cheap LLVM passes": {"xla_cpu_use_fusion_emitters": False,
                                             "xla_llvm_disable_expensive_passes": True}}


def measure(row: str, horizon: int, gradient: str) -> dict:
    """Compile the arm's ``value_and_grad`` cold in this process (called in a subprocess)."""
    import jax
    import jax.numpy as jnp

    import lyap_monitor  # noqa: F401
    from lyap_monitor import optimize, systems
    from lyap_monitor.box_map import to_unconstrained

    assert not jax.config.jax_compilation_cache_dir, "a persistent compilation cache is set"
    arm = systems.get("manipulator")
    keys = tuple(sorted(arm.params))
    options = ROWS[row]
    _, value_and_grad = optimize._compiled(arm, horizon, keys, gradient)
    u0 = {k: jnp.asarray(v) for k, v in to_unconstrained(arm, arm.params, keys).items()}
    args = (u0, {}, jnp.asarray(arm.x0)[None], optimize.default_weight(arm))
    t0 = time.perf_counter()
    lowered = value_and_grad.lower(*args)
    t1, c1 = time.perf_counter(), time.process_time()
    compiled = lowered.compile(compiler_options=options)
    t2, c2 = time.perf_counter(), time.process_time()
    loss = float(compiled(*args)[0])
    t3 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    t4 = time.perf_counter()
    return {"row": row, "horizon": horizon, "gradient": gradient, "options": options,
            "trace_lower_s": t1 - t0, "compile_s": t2 - t1, "compile_cpu_s": c2 - c1,
            "hlo_instructions": sum(1 for line in compiled.as_text().splitlines() if " = " in line),
            "first_eval_s": t3 - t2, "eval_s": t4 - t3, "loss": loss, "load": os.getloadavg()[0]}


def markdown(rows: list[dict], command: str) -> str:
    lines = ["# Cold compile of the arm co-design's loss and gradient", "",
             f"Command: `{command}` ({os.cpu_count()} cores; each row a fresh process, no persistent cache).", "",
             "| program | trace + lower [s] | compile wall [s] | compile CPU [s] | HLO instructions | "
             "first evaluation [s] | evaluation [s] | loss | load (1 min) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['row']} ({r['gradient']}, {r['horizon']} steps) | {r['trace_lower_s']:.1f} | "
                     f"{r['compile_s']:.1f} | {r['compile_cpu_s']:.1f} | {r['hlo_instructions']} | "
                     f"{r['first_eval_s']:.2f} | {r['eval_s']:.2f} | {r['loss']:.12g} | {r['load']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=int, default=2000)
    parser.add_argument("--gradient", default="reverse", choices=["reverse", "forward"])
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    parser.add_argument("--out", default="docs/bench_compile.md")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: one row, print JSON
    args = parser.parse_args(argv)
    if args.one:
        print(json.dumps(measure(args.one, args.horizon, args.gradient)))
        return 0
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    rows = []
    for row in args.rows:
        proc = subprocess.run([sys.executable, __file__, "--one", row, "--horizon", str(args.horizon),
                               "--gradient", args.gradient], capture_output=True, text=True, check=True, env=env)
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), file=sys.stderr)
    command = "python bench/compile.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = markdown(rows, command.strip())
    pathlib.Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
