"""``mujoco.mjx``, imported on first use and with its start-up prints silenced.

mujoco-mjx 3.17 probes its optional Warp backend at import and ``print``s
"Failed to import warp: ..." to **stdout** when Warp is absent (this project
does not use it).  That would corrupt ``lyap ... --json`` output and the
one-line error messages, so the package imports MJX through `load`.  The
import costs about a second, which the MuJoCo C paths (``fd`` Jacobians,
the ``mujoco`` optimiser backend, ``lyap bag``) never pay.
"""
import contextlib
import functools
import io


@functools.cache
def load():
    """The ``mujoco.mjx`` module (imported once, stdout silenced meanwhile)."""
    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
    return mjx
