"""`pf record` / `pf replay` / `pf record info`: the bus to an MCAP file and back.

One MCAP channel per Zenoh key, its message encoding `application/msgpack`, its schema named
`pf.<Message>.v1` (from the sample's Zenoh encoding, else from the key's pattern in `keys`; no
schema for a key of unknown type), the payload bytes exactly as they arrived. A message's
`log_time` is when the recorder received it; its `publish_time` is the sample's Zenoh timestamp
when the sender gave one, else the receive time. The Zenoh encoding travels in the channel's
metadata (`zenoh_encoding`) so a replay puts every payload back as it was.

Beside those raw channels, with `foxglove` on (the default), each snapshot, plan, goal and robot
state is also written in Foxglove's protobuf schemas on its own channel (`foxglove_channels.TOPICS`:
`/pf/particles/<scene>` as `foxglove.PointCloud`, ...), so the file opens in 3-D in Foxglove and Rerun.
Those channels have message encoding `protobuf`; `read_messages` and `pf replay` skip them.

A file survives a SIGKILL: the writer finishes a chunk every `chunk_bytes` or `flush_s` seconds and
flushes it to the OS, so everything up to the last finished chunk can be read back (the file then
has no summary section; `read_messages` reads it record by record and stops at the torn end).
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path

from services.common import keys
from services.common.bus import Bus
from services.common.checks import at_least
from services.common.codec import SCHEMA_VERSION

log = logging.getLogger(__name__)

MESSAGE_ENCODING = "application/msgpack"
PROFILE = "pf"
#: the message type of each key pattern, for samples that arrive without a pf Zenoh encoding
KEY_TYPES = (
    (keys.PARTICLES_ALL, "ParticleSnapshot"),
    (keys.CAMERA_ALL, "StereoFrame"),
    (keys.ROBOT_STATE_ALL, "RobotState"),
    (keys.STATS_ALL, "Stats"),
    (keys.PLANNER_GOAL_ALL, "Goal"),
    (keys.PLANNER_PLAN_ALL, "Plan"),
)


@dataclasses.dataclass
class RecordConfig:
    """What `pf record` records and where.

    Attributes:
        keys: key expressions to subscribe to.
        out: the first file; rotation adds `-0001`, `-0002`, ... before `.mcap`.
        max_bytes: start a new file once this many payload bytes are in the current one (0: never).
        max_seconds: start a new file after this many seconds (0: never).
        duration: stop after this many seconds (0: at SIGINT/SIGTERM).
        chunk_bytes: MCAP chunk size; at most one chunk is lost to a SIGKILL.
        flush_s: finish and flush the open chunk at least this often (0: after every message).
        foxglove: also write the Foxglove protobuf channels.
    """

    keys: list[str] = dataclasses.field(default_factory=lambda: [keys.ALL])
    out: str = "recording.mcap"
    max_bytes: int = 0
    max_seconds: float = 0.0
    duration: float = 0.0
    chunk_bytes: int = 64 << 10
    flush_s: float = 1.0
    foxglove: bool = True

    def __post_init__(self) -> None:
        if not self.keys:
            raise ValueError("keys must name at least one key expression, got []")
        at_least(self, 0, "max_bytes", "max_seconds", "duration", "chunk_bytes", "flush_s")
        if not self.out.endswith(".mcap"):
            raise ValueError(f"out must end with .mcap, got {self.out!r}")


def rotated_path(out: str, index: int) -> Path:
    """`out` for the first file (index 0), `<stem>-0001.mcap` for the second, and so on."""
    path = Path(out)
    return path if index == 0 else path.with_name(f"{path.stem}-{index:04d}{path.suffix}")


def message_type(key: str, zenoh_encoding: str) -> str:
    """The pf message name of a sample: from its encoding `application/msgpack;pf.<Name>.v1`, else
    from the pattern its key matches; "" when neither says."""
    _, _, schema = zenoh_encoding.partition(";")
    parts = schema.split(".")
    if len(parts) == 3 and parts[0] == "pf" and parts[2] == f"v{SCHEMA_VERSION}":
        return parts[1]
    import zenoh

    for pattern, name in KEY_TYPES:
        if zenoh.KeyExpr(pattern).intersects(zenoh.KeyExpr(key)):
            return name
    return ""


def schema_name(msg_type: str) -> str:
    return f"pf.{msg_type}.v{SCHEMA_VERSION}" if msg_type else ""


@dataclasses.dataclass
class KeyTotals:
    messages: int = 0
    bytes: int = 0


class McapRecorder:
    """Writes received samples into a series of MCAP files (not thread-safe: one writer thread)."""

    def __init__(self, config: RecordConfig, clock: Callable[[], float] = time.monotonic):
        self.config = config
        self.totals: dict[str, KeyTotals] = defaultdict(KeyTotals)
        self.files: list[Path] = []
        self._clock = clock
        self._file = None
        self._writer = None
        self._foxglove = None
        if config.foxglove:
            from services.common.foxglove_channels import FoxgloveConverter

            self._foxglove = FoxgloveConverter()
        self._undecodable: dict[str, int] = defaultdict(int)
        self._types: dict[tuple[str, str], str] = {}

    def _open(self) -> None:
        from mcap.writer import CompressionType, Writer

        path = rotated_path(self.config.out, len(self.files))
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(path, "wb")  # noqa: SIM115 (closed in _close)
        self._writer = Writer(self._file, chunk_size=self.config.chunk_bytes, compression=CompressionType.NONE)
        self._writer.start(profile=PROFILE, library="pf record")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._fox_channels: dict[str, int] = {}
        self._sequence: dict[int, int] = defaultdict(int)
        self._file_bytes = 0
        self._opened_at = self._last_flush = self._clock()
        self.files.append(path)
        log.info("recording into %s", path)

    def _close(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._file.close()
            self._writer = self._file = None

    def _channel(self, key: str, zenoh_encoding: str) -> int:
        channel = self._channels.get(key)
        if channel is None:
            name = schema_name(message_type(key, zenoh_encoding))
            schema = 0
            if name:
                schema = self._schemas.get(name) or self._writer.register_schema(name, "", b"")
                self._schemas[name] = schema
            channel = self._writer.register_channel(key, MESSAGE_ENCODING, schema,
                                                    {"zenoh_encoding": zenoh_encoding})
            self._channels[key] = channel
        return channel

    def write(self, key: str, payload: bytes, zenoh_encoding: str, log_ns: int, publish_ns: int) -> None:
        """Append one sample, rotating first when the current file is full or old enough."""
        now = self._clock()
        cfg = self.config
        if self._writer is not None and (
                (cfg.max_bytes and self._file_bytes >= cfg.max_bytes)
                or (cfg.max_seconds and now - self._opened_at >= cfg.max_seconds)):
            self._close()
        if self._writer is None:
            self._open()
        channel = self._channel(key, zenoh_encoding)
        self._writer.add_message(channel, log_time=log_ns, data=payload, publish_time=publish_ns,
                                 sequence=self._sequence[channel])
        self._sequence[channel] += 1
        self._file_bytes += len(payload)
        totals = self.totals[key]
        totals.messages += 1
        totals.bytes += len(payload)
        if self._foxglove is not None:
            self._write_foxglove(key, payload, zenoh_encoding, log_ns, publish_ns)
        self.tick(now)

    def _write_foxglove(self, key: str, payload: bytes, zenoh_encoding: str, log_ns: int, publish_ns: int) -> None:
        from services.common import foxglove_channels as fc
        from services.common.codec import WireError

        msg_type = self._types.get((key, zenoh_encoding))
        if msg_type is None:
            msg_type = self._types[(key, zenoh_encoding)] = message_type(key, zenoh_encoding)
        try:
            converted = self._foxglove.convert(key, payload, msg_type)
        except WireError as exc:  # the raw channel keeps it; only its 3-D form is missing
            self._undecodable[key] += 1
            if self._undecodable[key] == 1:
                log.warning("%s: a %s that does not decode (%s) has no Foxglove channel message; counting",
                            key, msg_type, exc)
            return
        for fm in converted:
            channel = self._fox_channels.get(fm.topic)
            if channel is None:
                schema = self._schemas.get(fm.schema) or self._writer.register_schema(
                    fm.schema, fc.SCHEMA_ENCODING, fc.schema_data(fm.schema))
                self._schemas[fm.schema] = schema
                channel = self._fox_channels[fm.topic] = self._writer.register_channel(
                    fm.topic, fc.MESSAGE_ENCODING, schema, {"pf_key": key})
            self._writer.add_message(channel, log_time=log_ns, data=fm.data, publish_time=publish_ns,
                                     sequence=self._sequence[channel])
            self._sequence[channel] += 1
            self._file_bytes += len(fm.data)
            totals = self.totals[fm.topic]
            totals.messages += 1
            totals.bytes += len(fm.data)

    def tick(self, now: float | None = None) -> None:
        """Finish and flush the open chunk when `flush_s` has passed since the last flush."""
        now = self._clock() if now is None else now
        if self._writer is not None and now - self._last_flush >= self.config.flush_s:
            self._writer.flush()
            self._last_flush = now

    def close(self) -> None:
        """Finish the current file (summary section included); a recorder with no message writes
        one empty file so the output always exists."""
        if self._writer is None and not self.files:
            self._open()
        self._close()

    def summary(self) -> str:
        lines = [f"{'key':<40} {'messages':>9} {'bytes':>12}"]
        for key in sorted(self.totals):
            t = self.totals[key]
            lines.append(f"{key:<40} {t.messages:>9} {t.bytes:>12}")
        total = KeyTotals(sum(t.messages for t in self.totals.values()), sum(t.bytes for t in self.totals.values()))
        lines.append(f"{'total':<40} {total.messages:>9} {total.bytes:>12}")
        lines.append("files: " + ", ".join(str(p) for p in self.files))
        return "\n".join(lines)


def _stamp_ns(sample) -> int | None:
    ts = sample.timestamp
    if ts is None:
        return None
    return int(ts.get_time().timestamp() * 1e9)


def record_main(recorder: McapRecorder, bus: Bus) -> None:
    """Subscribe to the recorder's keys and write every sample until its `duration` or a signal;
    the file is closed however the loop ends (the caller prints `recorder.summary()`)."""
    config = recorder.config
    samples: queue.SimpleQueue = queue.SimpleQueue()  # unbounded: a recorder drops nothing

    def on_sample(sample) -> None:
        log_ns = time.time_ns()
        samples.put((str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding),
                     log_ns, _stamp_ns(sample) or log_ns))

    for expr in config.keys:
        bus.session.declare_subscriber(expr, on_sample)  # undeclared when the session closes
    deadline = time.monotonic() + config.duration if config.duration else None
    try:
        while deadline is None or time.monotonic() < deadline:
            try:
                recorder.write(*samples.get(timeout=min(0.1, config.flush_s or 0.1)))
            except queue.Empty:
                recorder.tick()
    finally:
        while True:  # what already arrived still goes in
            try:
                recorder.write(*samples.get_nowait())
            except queue.Empty:
                break
        recorder.close()


# --- reading ------------------------------------------------------------------------------------
@dataclasses.dataclass
class Recorded:
    key: str
    schema: str
    zenoh_encoding: str
    log_ns: int
    publish_ns: int
    sequence: int
    payload: bytes


def read_messages(path: str | Path, foxglove: bool = False) -> Iterator[Recorded]:
    """Every raw bus message of an MCAP file in file order, also from a file whose recorder was
    killed (read record by record up to the last whole chunk; the torn end is logged, not raised).
    With ``foxglove``, the Foxglove protobuf channels' messages too (their `key` is the topic)."""
    from mcap.reader import NonSeekingReader

    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            for schema, channel, msg in reader.iter_messages(log_time_order=False):
                if channel.message_encoding != MESSAGE_ENCODING and not foxglove:
                    continue
                yield Recorded(channel.topic, schema.name if schema else "",
                               channel.metadata.get("zenoh_encoding", MESSAGE_ENCODING), msg.log_time,
                               msg.publish_time, msg.sequence, msg.data)
        except Exception as exc:  # mcap raises several types at a torn end (EndOfFile, bad record)
            log.warning("%s ends early (%s: %s): a recorder stopped without closing it",
                        path, type(exc).__name__, exc)


def info(path: str | Path) -> str:
    """A table of channels (key, schema, messages, bytes) and the time span of a recording."""
    per_key: dict[str, list] = {}
    first = last = None
    for m in read_messages(path, foxglove=True):
        row = per_key.setdefault(m.key, [m.schema, 0, 0])
        row[1] += 1
        row[2] += len(m.payload)
        first = m.log_ns if first is None else min(first, m.log_ns)
        last = m.log_ns if last is None else max(last, m.log_ns)
    n_fox = sum(k.startswith("/") for k in per_key)
    lines = [f"{path}: {len(per_key) - n_fox} channels, encoding {MESSAGE_ENCODING}"
             + (f"; {n_fox} Foxglove channels, encoding protobuf" if n_fox else ""),
             f"{'key':<40} {'schema':<28} {'messages':>9} {'bytes':>12}"]
    for key in sorted(per_key):
        schema, n, size = per_key[key]
        lines.append(f"{key:<40} {schema or '-':<28} {n:>9} {size:>12}")
    n_all, bytes_all = sum(r[1] for r in per_key.values()), sum(r[2] for r in per_key.values())
    lines.append(f"{'total':<40} {'':<28} {n_all:>9} {bytes_all:>12}")
    span = (last - first) / 1e9 if first is not None else 0.0
    when = f" ({first / 1e9:.3f} .. {last / 1e9:.3f} unix s)" if first is not None else ""
    lines.append(f"time span: {span:.3f} s{when}")
    return "\n".join(lines)


def export_foxglove(src: str | Path, dst: str | Path) -> McapRecorder:
    """Write ``dst``: every raw message of the recording ``src`` as it was, plus its Foxglove
    protobuf channels (a file recorded before they existed, or with `--no-foxglove`). Foxglove
    channels already in ``src`` are made afresh, not copied twice.

    Returns:
        the recorder that wrote ``dst`` (its `summary()` is the table `pf record` prints).
    """
    if Path(src).resolve() == Path(dst).resolve():
        raise ValueError(f"the output must be another file than the input, got {dst} twice")
    recorder = McapRecorder(RecordConfig(out=str(dst), foxglove=True))
    try:
        for m in read_messages(src):
            recorder.write(m.key, m.payload, m.zenoh_encoding, m.log_ns, m.publish_ns)
    finally:
        recorder.close()
    return recorder


# --- replay -------------------------------------------------------------------------------------
@dataclasses.dataclass
class ReplayConfig:
    """How `pf replay` plays a file back.

    Attributes:
        file: the MCAP file.
        rate: speed factor on the recorded timing (2.0: twice as fast).
        fast: no waiting between messages at all.
        step: wait for Enter before each message.
        keys: only messages whose key intersects one of these (empty: all).
        wait_s: up to this long at the start for a subscriber to match every key of the file.
    """

    file: str
    rate: float = 1.0
    fast: bool = False
    step: bool = False
    keys: list[str] = dataclasses.field(default_factory=list)
    wait_s: float = 2.0

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ValueError(f"rate must be > 0, got {self.rate!r}")
        if self.wait_s < 0:
            raise ValueError(f"wait_s must be >= 0, got {self.wait_s!r}")
        if self.fast and self.step:
            raise ValueError("fast and step exclude each other, got both")


def replay_main(config: ReplayConfig, bus: Bus, prompt: Callable[[str], bool] | None = None,
                counts: dict[str, int] | None = None) -> dict[str, int]:
    """Put every message of the file back on its key with its payload bytes and Zenoh encoding,
    in file order (the order the recorder received them). The file is read twice, never held in
    memory: once for its keys and count, once to put.

    Args:
        prompt: with `config.step`, called with a line about the next message before it is put;
            False stops the replay.
        counts: filled with the messages put per key as they go (also when a signal stops it).

    Returns:
        messages put per key (`counts`).
    """
    import zenoh

    wanted = [zenoh.KeyExpr(k) for k in config.keys]

    def selected() -> Iterator[Recorded]:
        for m in read_messages(config.file):
            if not wanted or any(w.intersects(zenoh.KeyExpr(m.key)) for w in wanted):
                yield m

    encodings: dict[str, str] = {}
    total = 0
    for m in selected():
        encodings.setdefault(m.key, m.zenoh_encoding)
        total += 1
    publishers = {key: bus.session.declare_publisher(key, encoding=zenoh.Encoding(enc),
                                                     congestion_control=zenoh.CongestionControl.BLOCK)
                  for key, enc in encodings.items()}
    deadline = time.monotonic() + config.wait_s
    while time.monotonic() < deadline and not all(p.matching_status.matching for p in publishers.values()):
        time.sleep(0.02)
    unmatched = sorted(k for k, p in publishers.items() if not p.matching_status.matching)
    if unmatched:
        log.info("no subscriber yet for %s; replaying anyway", ", ".join(unmatched))
    log.info("replaying %d messages on %d keys from %s", total, len(publishers), config.file)
    counts = {} if counts is None else counts
    start = t0 = None
    try:
        for i, m in enumerate(selected()):
            if config.step:
                if prompt is None or not prompt(f"[{i + 1}/{total}] {m.key} {m.schema or '-'} {len(m.payload)} B"):
                    break
            elif not config.fast:
                if start is None:
                    start, t0 = time.monotonic(), m.log_ns
                wait = start + (m.log_ns - t0) / 1e9 / config.rate - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            publishers[m.key].put(m.payload)
            counts[m.key] = counts.get(m.key, 0) + 1
    finally:
        for p in publishers.values():
            p.undeclare()
        log.info("replayed %d of %d messages", sum(counts.values()), total)
    return counts
