"""`pf bus echo KEY...`: one printed line per sample of the keys, as `ros2 topic echo` does for a topic.

Each line names the key, the pf message type (from the sample's encoding, else the key's pattern), the
sender's stamp and the message's fields, an array as its dtype and shape (a snapshot's points are 150 x 3
floats, not 450 numbers). A sample that does not decode is printed as such, with its size; nothing is
skipped, unless the terminal falls `BACKLOG` samples behind: then the oldest waiting ones are, and a
line says how many. Samples arrive on Zenoh's threads and are printed from the caller's thread
(`BusEcho.run`), so a slow terminal never blocks the bus.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections.abc import Callable

import numpy as np

from services.common.codec import WireError
from services.common.schema import Message, registry

BACKLOG = 1000  # samples waiting to be printed, at most


@dataclasses.dataclass
class EchoConfig:
    """What `pf bus echo KEY...` prints.

    Attributes:
        keys: key expressions to subscribe to (e.g. `pf/particles/**`).
        count: stop after this many samples (0: no limit).
        duration: stop after this many seconds (0: at SIGINT/SIGTERM).
    """

    keys: list[str]
    count: int = 0
    duration: float = 0.0

    def __post_init__(self) -> None:
        if not self.keys:
            raise ValueError("keys must name at least one key expression, got []")
        if self.count < 0:
            raise ValueError(f"count must be >= 0, got {self.count!r}")
        if self.duration < 0:
            raise ValueError(f"duration must be >= 0, got {self.duration!r}")


def _value(v) -> str:
    if isinstance(v, np.ndarray):
        return f"{v.dtype.str}{list(v.shape)}"
    if isinstance(v, Message):
        return f"{type(v).NAME}(...)"
    if isinstance(v, list):
        return f"[{len(v)} items]" if len(v) > 3 else repr(v)
    if isinstance(v, float):
        return f"{v:.4g}"
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def describe(key: str, payload: bytes, msg_type: str) -> str:
    """One line about a sample: key, type, stamp and fields (arrays as dtype[shape])."""
    cls = registry().get(msg_type)
    if cls is None:
        return f"{key}  {msg_type or '?'}  {len(payload)} B (not a pf message type)"
    try:
        msg = cls.decode(payload)
    except WireError as exc:
        return f"{key}  {msg_type}  {len(payload)} B, does not decode: {exc}"
    fields = " ".join(f"{f.name}={_value(getattr(msg, f.name))}" for f in msg._fields
                      if f.name not in ("v", "stamp"))
    stamp = getattr(msg, "stamp", None)
    return f"{key}  {msg_type}  stamp={stamp:.3f}  {fields}" if stamp is not None else f"{key}  {msg_type}  {fields}"


class BusEcho:
    """Subscribes to ``config.keys`` on ``bus`` and hands each sample's line to ``out``."""

    def __init__(self, config: EchoConfig, bus, out: Callable[[str], None]) -> None:
        from services.common.recording import message_type

        self.config, self._out, self._message_type = config, out, message_type
        self._queue: collections.deque = collections.deque(maxlen=BACKLOG)
        self._ready = threading.Condition()
        self.printed = 0
        self.skipped = 0  # samples the terminal fell too far behind to print
        self._skipped_said = 0
        for expr in config.keys:
            bus.session.declare_subscriber(expr, self._on_sample)  # undeclared when the session closes

    def _on_sample(self, sample) -> None:
        item = (str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding))
        with self._ready:
            if len(self._queue) == BACKLOG:
                self.skipped += 1
            self._queue.append(item)
            self._ready.notify()

    def run(self) -> int:
        """Print until ``count`` samples, ``duration`` seconds or a signal; returns the samples printed."""
        deadline = time.monotonic() + self.config.duration if self.config.duration else None
        while deadline is None or time.monotonic() < deadline:
            with self._ready:
                if not self._queue:
                    self._ready.wait(0.2)
                item = self._queue.popleft() if self._queue else None
                skipped = self.skipped
            if skipped > self._skipped_said:
                self._out(f"({skipped - self._skipped_said} older samples skipped: the terminal fell behind)")
                self._skipped_said = skipped
            if item is None:
                continue
            key, payload, encoding = item
            self._out(describe(key, payload, self._message_type(key, encoding)))
            self.printed += 1
            if self.config.count and self.printed >= self.config.count:
                break
        return self.printed
