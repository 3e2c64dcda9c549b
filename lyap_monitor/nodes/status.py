"""A node's ``/diagnostics`` status as one entry per condition, combined when published.

Each condition (say ``robot``, ``joint_names``, ``estimate``) is set by the
code that observes it, from any thread; `StatusBoard.status` reports the
worst level (OK < WARN < STALE < ERROR) with the messages of the conditions
at that level, and every condition's own level and message as a value
``condition/<name>``.  One condition cannot overwrite another: the worker's
new estimate leaves a robot-mismatch ERROR in place.
"""
from __future__ import annotations

import threading

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

OK, WARN, ERROR, STALE = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR,
                          DiagnosticStatus.STALE)
_RANK = {OK: 0, WARN: 1, STALE: 2, ERROR: 3}
_NAMES = {OK: "OK", WARN: "WARN", STALE: "STALE", ERROR: "ERROR"}


def status_name(node, text: str) -> str:
    """``text`` prefixed with the node's namespace (``/arm1/lyap_monitor: arm``); as is in ``/``."""
    namespace = node.get_namespace()
    return text if namespace == "/" else f"{namespace}/{text}"


class StatusBoard:
    """Conditions of one diagnostic status, in the order they were first set."""

    def __init__(self, name: str, hardware_id: str):
        self.name = name
        self.hardware_id = hardware_id
        self._lock = threading.Lock()
        self._entries: dict[str, tuple[bytes, str]] = {}

    def set(self, condition: str, level: bytes, message: str) -> None:
        """Set ``condition`` to ``level`` (a ``DiagnosticStatus`` level) with ``message``."""
        with self._lock:
            self._entries[condition] = (level, message)

    def clear(self, condition: str) -> None:
        """Forget ``condition`` (it no longer contributes)."""
        with self._lock:
            self._entries.pop(condition, None)

    def get(self, condition: str) -> tuple[bytes, str] | None:
        with self._lock:
            return self._entries.get(condition)

    def level(self) -> bytes:
        """The worst level of all conditions (OK if none)."""
        with self._lock:
            entries = list(self._entries.values())
        return max((lvl for lvl, _ in entries), key=_RANK.__getitem__, default=OK)

    def status(self, values: dict[str, str]) -> DiagnosticStatus:
        """The combined status, with ``values`` and one ``condition/<name>`` value per condition."""
        with self._lock:
            entries = dict(self._entries)
        level = max((lvl for lvl, _ in entries.values()), key=_RANK.__getitem__, default=OK)
        message = "; ".join(msg for lvl, msg in entries.values() if lvl == level) or "ok"
        pairs = {**values, **{f"condition/{c}": f"{_NAMES[lvl]}: {msg}" for c, (lvl, msg) in entries.items()}}
        return DiagnosticStatus(level=level, name=self.name, message=message, hardware_id=self.hardware_id,
                                values=[KeyValue(key=k, value=v) for k, v in pairs.items()])
