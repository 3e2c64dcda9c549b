"""ROS domain claims shared by the demo, the test harness and the benchmarks: a domain in 1–101 is claimed by an
exclusive ``flock`` on ``<tempdir>/lyap-monitor-ros-domain-<id>.lock``, held until the claiming process exits,
so two processes on one machine that both go through this module (a suite beside a benchmark or a demo) never
share a domain and cannot count each other's messages; `choose` is the demo's rule (``--domain``, else an
exported ``ROS_DOMAIN_ID``, else a claimed private one)."""
from __future__ import annotations

import fcntl
import os
import random
import tempfile
import time

DOMAINS = range(1, 102)  # 1-101: valid on every RMW with the default port mapping, 0 left to the user's own graph
_held: dict = {}  # domain -> open, locked file: each claim stays this process's until it exits


def _lock_path(domain: int) -> str:
    return os.path.join(tempfile.gettempdir(), f"lyap-monitor-ros-domain-{domain}.lock")


def hold(domain: int) -> bool:
    """Try to claim ``domain`` for this process (non-blocking); True if this process holds it now."""
    if domain in _held:
        return True
    lock = open(_lock_path(domain), "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.close()
        return False
    _held[domain] = lock
    return True


def claim(seed: int | None = None) -> int:
    """Claim a new domain in 1–101, held by no process (this one included: each claim is a fresh domain, so
    processes left over from an earlier claim cannot cross-talk), in a random order (``seed`` fixes it).

    Raises RuntimeError if every domain is held.
    """
    rng = random.Random(seed if seed is not None else os.getpid() * 1000 + time.time_ns() % 1000)
    for domain in rng.sample(DOMAINS, len(DOMAINS)):
        if domain not in _held and hold(domain):
            return domain
    raise RuntimeError(f"every ROS domain {DOMAINS.start}-{DOMAINS.stop - 1} is claimed by another process")


def use_private(seed: int | None = None) -> int:
    """Claim a domain and set this process's ``ROS_DOMAIN_ID`` and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``."""
    domain = claim(seed)
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return domain


def choose(requested: int | None) -> tuple[int, str]:
    """The demo's domain: ``requested`` (``--domain``), else an exported ``ROS_DOMAIN_ID``, else a claimed one.

    Returns ``(domain, origin)`` with origin ``"--domain"``, ``"ROS_DOMAIN_ID"`` or ``"private"``; a chosen
    domain is also claimed where free, so that test suites and benchmarks beside it keep off it.  Sets
    ``ROS_DOMAIN_ID``; a private domain also gets localhost discovery, a chosen one keeps an
    exported ``ROS_AUTOMATIC_DISCOVERY_RANGE`` (localhost if none).  Raises ValueError for an exported
    value that is not an integer.
    """
    exported = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if requested is not None:
        domain, origin = requested, "--domain"
    elif exported:
        try:
            domain, origin = int(exported), "ROS_DOMAIN_ID"
        except ValueError:
            raise ValueError(f"exported ROS_DOMAIN_ID={exported!r} is not an integer") from None
    else:
        return use_private(), "private"
    hold(domain)
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return domain, origin
