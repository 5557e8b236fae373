"""`pf foxglove`: the live bus in the Foxglove app, through the Foxglove SDK's WebSocket server.

The server listens on loopback by default (`--host` chooses another address: it has no login of its
own, so anyone who reaches the port sees the bus); the Foxglove app connects to ws://HOST:PORT. Each
snapshot, plan, goal and robot state goes out on the channels `pf record` writes
(`foxglove_channels.TOPICS`, protobuf, schemas advertised as FileDescriptorSets), created as their first
message arrives.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

from services.common import foxglove_channels as fc
from services.common.codec import WireError
from services.common.settings import is_loopback
from services.interop.tap import VIEW_KEYS, BusTap

log = logging.getLogger(__name__)


@dataclasses.dataclass
class FoxgloveConfig:
    """Where `pf foxglove` serves.

    Attributes:
        host: address of the WebSocket server (default loopback).
        port: its TCP port (8765, the Foxglove app's default; 0: any free port).
        keys: key expressions shown.
        duration: stop after this many seconds (0: at SIGINT/SIGTERM).
    """

    host: str = "127.0.0.1"
    port: int = 8765
    keys: tuple[str, ...] = VIEW_KEYS
    duration: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be 0..65535, got {self.port!r}")
        if self.duration < 0:
            raise ValueError(f"duration must be >= 0, got {self.duration!r}")
        if not self.host:
            raise ValueError("host must name an address, got ''")

    @property
    def loopback(self) -> bool:
        return is_loopback(self.host)


class FoxgloveBridge:
    """Converted bus samples onto Foxglove SDK channels (one per topic, made on first use)."""

    def __init__(self, context=None) -> None:
        self._converter = fc.FoxgloveConverter()
        self._channels: dict[str, object] = {}
        self._context = context
        self.sent = 0
        self.undecodable = 0

    @property
    def channels(self) -> list[str]:
        """The topics served so far."""
        return list(self._channels)

    def _channel(self, topic: str, schema: str):
        channel = self._channels.get(topic)
        if channel is None:
            import foxglove

            channel = self._channels[topic] = foxglove.Channel(
                topic, message_encoding=fc.MESSAGE_ENCODING, context=self._context,
                schema=foxglove.Schema(name=schema, encoding=fc.SCHEMA_ENCODING, data=fc.schema_data(schema)))
        return channel

    def forward(self, key: str, payload: bytes, msg_type: str, log_ns: int) -> None:
        try:
            converted = self._converter.convert(key, payload, msg_type)
        except WireError as exc:
            self.undecodable += 1
            if self.undecodable == 1:
                log.warning("%s: a %s that does not decode (%s) is not shown; counting", key, msg_type, exc)
            return
        for m in converted:
            self._channel(m.topic, m.schema).log(m.data, log_time=log_ns)
            self.sent += 1


def serve(config: FoxgloveConfig, bus, on_ready: Callable[[int], None] | None = None,
          on_start: Callable[[FoxgloveBridge], None] | None = None) -> FoxgloveBridge:
    """Serve the bus until ``config.duration`` or a signal; ``on_start(bridge)`` before it listens (the
    caller's handle on its counts, also when a signal ends it), ``on_ready(port)`` once it listens."""
    import foxglove

    if not config.loopback:
        log.warning("the Foxglove server listens on %s: it has no login, anyone who reaches port %d sees the bus",
                    config.host, config.port)
    context = foxglove.Context()
    server = foxglove.start_server(name="ParticleFormer", host=config.host, port=config.port, context=context)
    bridge = FoxgloveBridge(context)
    if on_start is not None:
        on_start(bridge)
    try:
        tap = BusTap(bus, config.keys)
        if on_ready is not None:
            on_ready(server.port)
        tap.forward_for(config.duration, bridge.forward)
    finally:
        server.stop()
        log.info("served %d Foxglove messages", bridge.sent)
    return bridge
