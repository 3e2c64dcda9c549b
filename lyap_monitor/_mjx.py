"""``mujoco.mjx``, imported once with its start-up prints silenced.

mujoco-mjx 3.17 probes its optional Warp backend at import and ``print``s
"Failed to import warp: ..." to **stdout** when Warp is absent (this project
does not use it).  That would corrupt ``lyap ... --json`` output and the
one-line error messages, so the package imports MJX through this module.
"""
import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

__all__ = ["mjx"]
