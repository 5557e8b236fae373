"""Which world-model replica the planner's next rollout query goes to.

Several `pf worldmodel` processes may serve one model key (`pf up --worldmodel-replicas N`,
compose's ``deploy.replicas``). Their queryables are *replicated* (``services.common.bus``): a plain
query reaches exactly one of them, the one Zenoh picks (the nearest; the same one while it is
declared), and a query addressed to a replica by its session's Zenoh id reaches only that one.
``ReplicaSet`` is the planner's view of them:

- **discovery**: the replicas are the sessions that answer the model's info key (``Bus.repliers``),
  asked again every ``rediscover`` seconds while they are needed and after every failure;
- **health**: a replica whose query failed (no reply, or an error reply other than ``bad_request``)
  sits out ``cooldown`` seconds, so a retry goes elsewhere at once;
- **spreading**: ``pick(k)`` names ``k`` distinct healthy replicas, rotating through them so each
  gets its share of the chunks.

What it counts (``counters()``): queries and the replicas that served them (``served.<zid8>``,
the first 8 hex digits of the Zenoh id, which the world model reports in its Stats info).
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable

from services.common.bus import Bus


class ReplicaSet:
    """The replicas serving one key, as seen from this planner.

    Args:
        bus: an open Bus.
        info_key: the model's info key (every replica answers it).
        rediscover: seconds a discovered list is trusted.
        cooldown: seconds a replica that failed is left out.
        clock: monotonic clock (tests).
    """

    def __init__(self, bus: Bus, info_key: str, rediscover: float = 5.0, cooldown: float = 5.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not rediscover > 0:
            raise ValueError(f"ReplicaSet.rediscover must be > 0, got {rediscover!r}")
        if not cooldown >= 0:
            raise ValueError(f"ReplicaSet.cooldown must be >= 0, got {cooldown!r}")
        self.bus = bus
        self.info_key = info_key
        self.rediscover = float(rediscover)
        self.cooldown = float(cooldown)
        self._clock = clock
        self._lock = threading.Lock()
        self._known: list[str] = []
        self._found_at = -float("inf")
        self._benched: dict[str, float] = {}  # zid -> until (monotonic)
        self._next = 0
        self.served: Counter[str] = Counter()

    def known(self, timeout: float = 0.5) -> list[str]:
        """The replicas (Zenoh ids) answering now, asking again when the list is older than
        ``rediscover`` (waiting at most ``timeout`` for their answers)."""
        if self._clock() - self._found_at > self.rediscover:
            self.refresh(timeout)
        with self._lock:
            return list(self._known)

    def refresh(self, timeout: float = 0.5) -> list[str]:
        """Ask which replicas answer now (at most ``timeout`` s) and keep the answer."""
        found = self.bus.repliers(self.info_key, timeout=max(timeout, 0.01))
        with self._lock:
            self._known, self._found_at = found, self._clock()
        return found

    def benched(self) -> set[str]:
        """The replicas sitting out a failure now."""
        now = self._clock()
        with self._lock:
            self._benched = {z: t for z, t in self._benched.items() if t > now}
            return set(self._benched)

    def healthy(self, timeout: float = 0.5) -> list[str]:
        """The known replicas that are not sitting out a failure."""
        benched = self.benched()
        return [z for z in self.known(timeout) if z not in benched]

    def pick(self, k: int, avoid: tuple[str, ...] = (), timeout: float = 0.5) -> list[str]:
        """Up to ``k`` distinct healthy replicas not in ``avoid``, in rotation (fewer when fewer
        are up; none when none is known, and the caller lets Zenoh pick)."""
        pool = [z for z in self.healthy(timeout) if z not in avoid]
        if not pool:
            return []
        with self._lock:
            start = self._next % len(pool)
            self._next += min(k, len(pool))
        return [pool[(start + i) % len(pool)] for i in range(min(k, len(pool)))]

    def failed(self, zid: str) -> None:
        """``zid`` did not serve a query: leave it out for ``cooldown`` s and look again next time."""
        with self._lock:
            if zid:
                self._benched[zid] = self._clock() + self.cooldown
            self._found_at = -float("inf")

    def record(self, zid: str) -> None:
        """``zid`` served a query."""
        with self._lock:
            self.served[zid] += 1

    def counters(self) -> dict[str, int]:
        with self._lock:
            out = {f"served.{zid[:8]}": n for zid, n in self.served.items()}
            out["replicas_known"] = len(self._known)
        return out
