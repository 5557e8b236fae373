"""The samples a live view shows: subscriptions to the keys it reads, handed to its own thread.

Zenoh calls subscribers on its threads; a viewer's conversion and logging must not run there. `BusTap`
puts every sample into a bounded queue; when the viewer falls behind, the oldest sample waits no longer
(a live view wants the newest state) and is counted as dropped, with one log line per key.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable

from services.common import keys
from services.common.recording import message_type

log = logging.getLogger(__name__)

#: what a live view reads (all of it readable by `viewer`, SPEC section 7)
VIEW_KEYS = (keys.PARTICLES_ALL, f"{keys.ROOT}/planner/**", keys.ROBOT_STATE_ALL)


class BusTap:
    """Samples of ``keys_`` as (key, payload, pf message type, receive time ns), newest kept."""

    def __init__(self, bus, keys_: tuple[str, ...] = VIEW_KEYS, capacity: int = 64) -> None:
        self._queue: collections.deque = collections.deque(maxlen=capacity)
        self._ready = threading.Condition()
        self._types: dict[tuple[str, str], str] = {}
        self.received = 0
        self.dropped: collections.Counter[str] = collections.Counter()
        for expr in keys_:
            bus.session.declare_subscriber(expr, self._on_sample)  # undeclared when the session closes

    def _on_sample(self, sample) -> None:
        key, enc = str(sample.key_expr), str(sample.encoding)
        item = (key, sample.payload.to_bytes(), self._type(key, enc), time.time_ns())
        with self._ready:
            if len(self._queue) == self._queue.maxlen:
                old = self._queue[0][0]
                self.dropped[old] += 1
                if self.dropped[old] == 1:
                    log.warning("the view falls behind: older samples of %s are skipped (counted)", old)
            self._queue.append(item)
            self.received += 1
            self._ready.notify()

    def _type(self, key: str, enc: str) -> str:
        t = self._types.get((key, enc))
        if t is None:
            t = self._types[(key, enc)] = message_type(key, enc)
        return t

    def get(self, timeout: float) -> tuple[str, bytes, str, int] | None:
        """The oldest waiting sample, or None after ``timeout`` seconds without one."""
        with self._ready:
            if not self._queue:
                self._ready.wait(timeout)
            return self._queue.popleft() if self._queue else None

    def forward_for(self, duration: float, forward: Callable[[str, bytes, str, int], None]) -> None:
        """Hand every sample, oldest first, to ``forward(key, payload, type, receive_ns)`` for ``duration``
        seconds (0: until a signal ends the process)."""
        deadline = time.monotonic() + duration if duration else None
        while deadline is None or time.monotonic() < deadline:
            item = self.get(timeout=0.2)
            if item is not None:
                forward(*item)
