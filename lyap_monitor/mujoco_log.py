"""MuJoCo C warnings through Python's `logging`, instead of a ``MUJOCO_LOG.TXT`` in the current directory.

MuJoCo's default warning handler prints each warning (a diverging state:
"Nan, Inf or huge value in QACC ...") and appends it to ``MUJOCO_LOG.TXT`` in
the process's working directory, which a library must not litter.  `install`
sets MuJoCo's user warning callback (process-global, called from whichever
thread steps) to log the message on the ``lyap_monitor.mujoco`` logger at
WARNING, once per distinct text without its ``Time = …`` suffix (a diverging
optimisation would repeat the same warning for every rollout).  Without a
logging configuration Python prints WARNING records to stderr, so the
divergence stays visible; the rollouts still see it in ``MjData.warning``
(the counters are kept by MuJoCo whatever the callback), which is how the
loss becomes NaN.  A callback the user installed before is left alone.
"""
from __future__ import annotations

import logging
import re
import threading

import mujoco

LOGGER = logging.getLogger("lyap_monitor.mujoco")
_TIME = re.compile(r"\s*Time = [-+0-9.eE]+\.?\s*$")
_seen: set[str] = set()
_lock = threading.Lock()


def _warning(message: str) -> None:
    key = _TIME.sub("", message)
    with _lock:
        if key in _seen:
            return
        _seen.add(key)
    LOGGER.warning("MuJoCo: %s", message)


def install() -> None:
    """Route MuJoCo's warnings to `LOGGER` (idempotent; keeps a callback set by someone else)."""
    current = mujoco.get_mju_user_warning()
    if current is None:
        mujoco.set_mju_user_warning(_warning)
