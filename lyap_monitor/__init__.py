"""lyap_monitor: Lyapunov-exponent robustness monitoring for robots under control.

Importing the package configures JAX for this project's numerics:
float64 everywhere, and (on the CPU, before jax is first imported) the XLA
scheduler flag that avoids a measured 10x slowdown of contact-model
Jacobians with jaxlib 0.10 (see ``docs/design.md``).
"""
import os
import sys

_XLA_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if "jax" not in sys.modules and _XLA_FLAG.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _XLA_FLAG).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"
