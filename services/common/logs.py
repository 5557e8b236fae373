"""Logging, configured once at a process entry point, and per-kind fault counting.

`FaultCounter` is how services "never drop data silently" without flooding the log: every fault
is counted by kind; the first of a kind is logged at WARNING with its message, later ones of the
same kind only at 10, 100, 1000, ... occurrences.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
from collections import Counter

_configured = False


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {
            "t": round(record.created, 3),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out)


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever `sys.stderr` is at emit time, not the one set when logging was configured
    (a harness that swaps stderr, such as pytest's capture, would otherwise leave a closed stream)."""

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def setup_logging(level: str = "INFO", json_lines: bool = False, service: str = "") -> None:
    """Configure the root logger once per process (later calls only change the level)."""
    global _configured
    root = logging.getLogger()
    root.setLevel(level)
    if _configured:
        return
    handler = _StderrHandler()
    if json_lines:
        handler.setFormatter(_JsonFormatter())
    else:
        prefix = f"{service} " if service else ""
        handler.setFormatter(
            logging.Formatter(f"%(asctime)s.%(msecs)03d {prefix}%(levelname)-7s %(name)s: %(message)s", "%H:%M:%S")
        )
    root.handlers[:] = [handler]
    for noisy in ("zenoh", "uvicorn.access", "matplotlib", "PIL", "h5py"):
        logging.getLogger(noisy).setLevel(max(logging.WARNING, root.level))
    _configured = True


class FaultCounter:
    """Thread-safe counts of faults by kind, logged once per kind (then at powers of ten)."""

    def __init__(self, logger: logging.Logger):
        self._log = logger
        self._counts: Counter[str] = Counter()
        self._lock = threading.Lock()

    def count(self, kind: str, detail: str = "") -> int:
        """Count one fault of `kind`; log it if it is the first (or the 10th, 100th, ...)."""
        with self._lock:
            self._counts[kind] += 1
            n = self._counts[kind]
        if n == 1:
            self._log.warning("%s: %s (counted; further ones of this kind are not logged each)", kind, detail)
        elif _is_power_of_ten(n):
            self._log.warning("%s: %d so far; latest: %s", kind, n, detail)
        return n

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def __getitem__(self, kind: str) -> int:
        with self._lock:
            return self._counts.get(kind, 0)


def _is_power_of_ten(n: int) -> bool:
    while n >= 10 and n % 10 == 0:
        n //= 10
    return n == 1
