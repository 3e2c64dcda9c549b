"""lyap_monitor: Lyapunov-exponent robustness monitoring for robots under control.

Importing the package changes two process-wide JAX settings, both on purpose
(docs/design.md#process-wide-jax-settings):

* ``jax_enable_x64``: float64 everywhere; the estimators need it
  (docs/design.md#float64).  Not optional.  Set through ``JAX_ENABLE_X64=1``
  when jax is not imported yet (the import of jax waits for the first module
  that needs it, so ``lyap --help`` and the launch file stay fast and
  jax-free), else through ``jax.config``.
* before jax is first imported, the flag of XLA's CPU backend (no effect on GPUs)
  ``--xla_cpu_enable_concurrency_optimized_scheduler=false`` is appended to
  ``XLA_FLAGS`` (docs/design.md#xla-cpu-scheduler-flag).  It is left out if
  ``XLA_FLAGS`` already names that flag (your value wins), if jax was
  imported first, or if ``LYAP_KEEP_XLA_FLAGS=1`` is set.
"""
import os
import sys

_XLA_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if ("jax" not in sys.modules and os.environ.get("LYAP_KEEP_XLA_FLAGS") != "1"
        and _XLA_FLAG.split("=")[0] not in os.environ.get("XLA_FLAGS", "")):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _XLA_FLAG).strip()

if "jax" in sys.modules:
    sys.modules["jax"].config.update("jax_enable_x64", True)
else:
    os.environ["JAX_ENABLE_X64"] = "1"  # read by jax's config when it is imported

__version__ = "0.1.0"
