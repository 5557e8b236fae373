"""The Zenoh bus: sessions from settings and typed pub/sub/query helpers over the codec.

Callback safety: Zenoh runs subscriber and queryable callbacks on its own threads. Every callback
installed here is wrapped so that an exception never escapes into Zenoh: a payload that does not
decode is counted as `bad_message`, a handler that raises as `handler_error` (once-per-kind
logging, see `FaultCounter`), and a queryable always answers, with `reply_err` carrying
`{"v": 1, "code", "message"}` (SPEC section 4) when it cannot serve.

Typical use inside a service's `main(settings, bus)`::

    pub = bus.publisher(keys.particles(scene), ParticleSnapshot)
    bus.subscribe(keys.robot_state(arm), RobotState, on_state)
    bus.queryable(keys.sim_control(scene), SimControl, on_control)   # returns a reply message
    status = bus.query(keys.sim_control(scene), SimControl(command="status"), SimStatus, timeout=1.0)

Replicas: several processes may serve one key (``replicated=True`` on the queryable). Each is then
declared *complete*, so a plain query reaches exactly one of them: Zenoh's default target,
``BEST_MATCHING``, routes a query to the nearest queryable that is complete for its key and, when
none is, to *every* matching queryable (so without it each replica would compute every request;
``zenoh/src/net/routing/dispatcher/queries.rs``, ``compute_final_route``). Which replica that is
stays the same while it is declared. A caller that wants a given replica (to spread its work, or to
retry elsewhere) names it, ``query(..., replica=zid)``: the query then goes to every queryable on
the key with the selector parameter ``replica=<zid>`` and only that session answers; the others drop
it unanswered. A replica is named by its session's Zenoh id, which every reply carries
(``PendingReply.replier``); ``repliers(key)`` lists those that answer a key now.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

from services.common import keys, security, tls
from services.common.codec import WireError
from services.common.logs import FaultCounter
from services.common.messages import ErrorReply
from services.common.schema import Message
from services.common.settings import ServiceSettings

log = logging.getLogger(__name__)
M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)


class BusError(Exception):
    """Base of the bus's query errors."""


class NoReply(BusError):
    """No queryable answered within the timeout (nobody serves the key, or it is too slow)."""


#: selector parameter naming the one replica of a replicated queryable that is to answer (its Zenoh id)
REPLICA_PARAMETER = "replica"


class RemoteError(BusError):
    """The queryable answered with an error reply carrying a SPEC error code."""

    def __init__(self, code: str, message: str, key: str = ""):
        super().__init__(f"{key}: {code}: {message}" if key else f"{code}: {message}")
        self.code = code
        self.message = message
        self.key = key


#: where a peer or router listens when no ``--listen`` is given: loopback on a free port, never
#: every interface (Zenoh's own default); a client listens nowhere
DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)


#: how many incoming connections may be mid-handshake at once (Zenoh's default: 100), and how long one
#: may take (ms; Zenoh's: 10,000). An idle TCP connection that never logs in holds a slot until the
#: timeout: with Zenoh's defaults 110 such connections refused 2 of 3 logins and 300 refused all
#: (issue 40). A login on loopback, challenge included, takes milliseconds; across hosts well under
#: a second. So: many slots (the router's file-descriptor limit is raised to match, `raise_fd_limit`)
#: and a short timeout; a flood must now hold ACCEPT_PENDING connections and renew them every
#: ACCEPT_TIMEOUT_MS to starve the logins.
ACCEPT_PENDING = 4096
ACCEPT_TIMEOUT_MS = 5000


def raise_fd_limit(want: int = ACCEPT_PENDING + 1024) -> int:
    """Raise this process's open-file limit towards ``want`` (at most the hard limit); returns the new soft limit."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = want if hard == resource.RLIM_INFINITY else min(want, hard)
    if soft != resource.RLIM_INFINITY and soft < target:
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
        soft = target
    return soft


def effective_listen(settings: ServiceSettings) -> list[str]:
    """The endpoints a session of ``settings`` listens on."""
    if settings.listen:
        return list(settings.listen)
    return [] if settings.mode == "client" else list(DEFAULT_LISTEN)


def zenoh_config(settings: ServiceSettings, service: str = "tool") -> zenoh.Config:
    """A Zenoh config from the shared transport settings (``service`` picks the default login).

    With ``settings.credentials`` a router checks every login against the folder's password
    dictionary and applies its access control; anything else logs in as its identity and must
    be a client (a peer would take connections from peers that never logged in).

    Raises:
        ValueError: credentials in peer mode, an unknown identity, an unreadable secret or ACL file.
    """
    conf = zenoh.Config()
    if settings.credentials:
        _login(conf, settings, service)
    conf.insert_json5("mode", f'"{settings.mode}"')
    conf.insert_json5("listen/endpoints", _json_list(effective_listen(settings)))
    if settings.connect:
        conf.insert_json5("connect/endpoints", _json_list(settings.connect))
        if settings.mode == "client":  # started beside its router: wait for it, then fail clearly
            conf.insert_json5("connect/timeout_ms", str(int(settings.router_timeout * 1000)))
            conf.insert_json5("connect/exit_on_failure", "true")
    conf.insert_json5("scouting/multicast/enabled", "true" if settings.multicast_scouting else "false")
    if settings.mode != "client":  # it accepts connections: a flood of idle ones must not starve the logins
        conf.insert_json5("transport/unicast/accept_pending", str(ACCEPT_PENDING))
        conf.insert_json5("transport/unicast/accept_timeout", str(ACCEPT_TIMEOUT_MS))
    _tls(conf, settings, service)
    if settings.namespace:
        keys.chunk(settings.namespace.replace("/", "_"), "namespace")  # reject wildcards
        conf.insert_json5("namespace", f'"{settings.namespace}"')
    return conf


def _login(conf: zenoh.Config, settings: ServiceSettings, service: str) -> None:
    if settings.mode == "router":
        passwords, default_acl = security.router_files(settings.credentials)
        acl = Path(settings.acl) if settings.acl else default_acl
        for path in (passwords, acl):
            if not path.is_file():
                raise ValueError(f"router credentials: {path} is missing; make the folder with "
                                 f"`pf credentials --out {settings.credentials}`")
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"dictionary_file": str(passwords.resolve())}))
        conf.insert_json5("access_control", acl.read_text())
        return
    if settings.mode != "client":
        raise ValueError(f"--credentials needs --mode client (got {settings.mode!r}): a peer accepts peers "
                         "that never logged in")
    identity = security.identity_for(service, settings.identity, getattr(settings, "arm", ""))
    user, password = security.read_secret(settings.credentials, identity)
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))


def _tls(conf: zenoh.Config, settings: ServiceSettings, service: str) -> None:
    """A ``tls/`` endpoint: mutual TLS with the certificates of the credentials folder (`services.common.tls`);
    a router requires a client certificate of the bus's CA, a client presents its identity's."""
    listening = [e for e in effective_listen(settings) if e.startswith("tls/")]
    connecting = [e for e in settings.connect if e.startswith("tls/")]
    if not (listening or connecting):
        return
    if not settings.credentials:
        raise ValueError(f"a tls/ endpoint ({(listening or connecting)[0]}) needs --credentials: the certificates "
                         "of `pf credentials`")
    if settings.mode == "router":
        identity = "router"
    else:
        identity = security.identity_for(service, settings.identity, getattr(settings, "arm", ""))
    conf.insert_json5("transport/link/tls", tls.link_config(settings.credentials, identity))


def _json_list(values: list[str]) -> str:
    return "[" + ", ".join(f'"{v}"' for v in values) + "]"


def default_instance() -> str:
    """`<host>-<pid>`, sanitised to one key chunk."""
    raw = f"{socket.gethostname()}-{os.getpid()}"
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in raw)


class Publisher(Generic[M]):
    """A typed publisher: `put(msg)` encodes with the message's Zenoh encoding."""

    def __init__(self, pub: zenoh.Publisher, msg_type: type[M], key: str):
        self._pub = pub
        self.msg_type = msg_type
        self.key = key
        self.sent = 0

    @property
    def matched(self) -> bool:
        """Whether a subscriber for this key is known here yet (a declaration takes a moment to
        travel; what is put before then reaches no one)."""
        return self._pub.matching_status.matching

    def put(self, msg: M) -> None:
        if not isinstance(msg, self.msg_type):
            raise TypeError(f"{self.key} carries {self.msg_type.NAME}, got {type(msg).__name__}")
        self._pub.put(msg.encode(), encoding=self.msg_type.encoding())
        self.sent += 1


class Latest(Generic[M]):
    """The newest message on a key, with its arrival time (monotonic)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._msg: M | None = None
        self._t = 0.0
        self._key = ""
        self.received = 0
        self.updated = threading.Event()

    def _set(self, msg: M, key: str) -> None:
        with self._lock:
            self._msg, self._t, self._key = msg, time.monotonic(), key
            self.received += 1
        self.updated.set()

    def get(self) -> M | None:
        with self._lock:
            return self._msg

    def age(self) -> float:
        """Seconds since the newest message arrived (inf if none yet)."""
        with self._lock:
            return time.monotonic() - self._t if self._msg is not None else float("inf")

    def wait(self, timeout: float) -> M | None:
        """The newest message, waiting up to `timeout` s for a first one."""
        if self.get() is None:
            self.updated.wait(timeout)
        return self.get()


class PendingQuery(Generic[M]):
    """A query held for a deferred reply from any thread. Reply exactly once."""

    def __init__(self, query: zenoh.Query, request: M | None, key: str, reply_key: str,
                 faults: FaultCounter):
        self._query = query
        self.request = request
        self.key = key
        self._reply_key = reply_key
        self._faults = faults
        self._lock = threading.Lock()
        self._done = False
        self.received_at = time.monotonic()

    @property
    def done(self) -> bool:
        return self._done

    def reply(self, msg: Message) -> None:
        with self._lock:
            if self._done:
                return
            self._done = True
            try:
                self._query.reply(self._reply_key, msg.encode(), encoding=type(msg).encoding())
            except Exception as exc:  # encoding bug or a closed session: never escape
                self._faults.count("reply_failed", f"{self.key}: {exc!r}")
            finally:
                self._query.drop()

    def reply_error(self, code: str, message: str) -> None:
        with self._lock:
            if self._done:
                return
            self._done = True
            try:
                self._query.reply_err(ErrorReply(code=code, message=message).encode())
            except Exception as exc:
                self._faults.count("reply_failed", f"{self.key}: {exc!r}")
            finally:
                self._query.drop()


class PendingReply(Generic[R]):
    """A query in flight (``Bus.ask``): ``result()`` waits for its first reply.

    Attributes:
        replier: the Zenoh id of the session that answered ('' until one did).
    """

    def __init__(self, replies: Any, reply_type: type[R], key: str, timeout: float) -> None:
        self._replies = replies
        self._reply_type = reply_type
        self._key = key
        self._timeout = timeout
        self.replier = ""

    def result(self) -> R:
        """The first reply. Raises ``NoReply``, ``RemoteError`` or ``WireError`` as ``Bus.query``."""
        for reply in self._replies:
            rid = reply.replier_id
            self.replier = str(rid.zid) if rid is not None else ""
            return Bus._unwrap(reply, self._reply_type, self._key)
        raise NoReply(f"no reply on {self._key} within {self._timeout:.2f} s")


class Bus:
    """A Zenoh session plus typed helpers, fault counters and the service's liveliness token.

    The token (``pf/alive/<service>/<instance>``) is what `pf up` waits on: it means "this service
    can do its job". A service that needs more than a session for that (the planner's HTTP API,
    a model) opens its bus with ``announce=False`` and calls ``announce()`` once it is ready.
    """

    def __init__(self, session: zenoh.Session, service: str = "tool", instance: str = "",
                 announce: bool = True):
        self.session = session
        self.service = keys.chunk(service, "service")
        self.instance = keys.chunk(instance or default_instance(), "instance")
        self.zid = str(session.zid())  # this session's Zenoh id: a replica's name (REPLICA_PARAMETER)
        self.faults = FaultCounter(logging.getLogger(f"services.{service}.faults"))
        self._declared: list[Any] = []
        self._token: Any = None
        if announce:
            self.announce()

    def announce(self) -> None:
        """Declare the liveliness token (once; later calls do nothing)."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(keys.alive(self.service, self.instance))

    def withdraw(self) -> None:
        """Undeclare the liveliness token (the service can no longer do its job); ``announce`` may
        declare it again."""
        token, self._token = self._token, None
        if token is not None:
            with contextlib.suppress(Exception):
                token.undeclare()

    @property
    def announced(self) -> bool:
        """Whether the liveliness token is declared."""
        return self._token is not None

    @classmethod
    @contextlib.contextmanager
    def open(cls, settings: ServiceSettings, service: str = "tool",
             instance: str | None = None, announce: bool = True) -> Iterator[Bus]:
        """Open a session from settings; closes it (and every declaration) on exit.

        ``announce=False`` leaves the liveliness token to ``Bus.announce()``.
        """
        conf = zenoh_config(settings, service)
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as exc:
            hint = (f"; the router refuses a login that is not in its dictionary: is {settings.credentials} the "
                    "folder the router was started with?" if settings.credentials else "")
            raise ConnectionError(f"cannot open a Zenoh session ({settings.mode}, connect "
                                  f"{settings.connect or '-'}): {exc}{hint}") from exc
        with session:
            bus = cls(session, service, instance or settings.instance, announce=announce)
            try:
                yield bus
            finally:
                bus._undeclare_all()

    def _undeclare_all(self) -> None:
        for decl in reversed(self._declared):
            with contextlib.suppress(Exception):
                decl.undeclare()
        self._declared.clear()
        if self._token is not None:
            with contextlib.suppress(Exception):
                self._token.undeclare()
            self._token = None

    @property
    def counters(self) -> dict[str, int]:
        """Faults counted so far by kind."""
        return self.faults.snapshot()

    # --- pub/sub --------------------------------------------------------------------------
    def publisher(self, key: str, msg_type: type[M], block: bool = False) -> Publisher[M]:
        """A typed publisher on `key`.

        Zenoh drops a sample when the outgoing queue is full (the default, right for camera frames
        and clouds where only the newest matters); `block=True` waits for room instead, for senders
        that must not lose a sample.
        """
        congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        pub = self.session.declare_publisher(key, encoding=msg_type.encoding(),
                                             congestion_control=congestion)
        self._declared.append(pub)
        return Publisher(pub, msg_type, key)

    def put(self, key: str, msg: Message) -> None:
        """Publish once without declaring a publisher."""
        self.session.put(key, msg.encode(), encoding=type(msg).encoding())

    def put_raw(self, key: str, payload: bytes = b"") -> None:
        """Publish raw bytes (e.g. the empty e-stop message)."""
        self.session.put(key, payload)

    def subscribe(self, key: str, msg_type: type[M] | None,
                  handler: Callable[[Any, str], None]) -> zenoh.Subscriber:
        """Call `handler(msg, key)` for each decodable sample; `msg_type=None` passes raw bytes."""

        def on_sample(sample: zenoh.Sample) -> None:
            skey = str(sample.key_expr)
            try:
                raw = sample.payload.to_bytes()
                msg = msg_type.decode(raw) if msg_type is not None else raw
            except WireError as exc:
                self.faults.count(f"bad_message:{msg_type.NAME}", f"{skey}: {exc.message}")
                return
            except Exception as exc:
                self.faults.count("bad_message:undecodable", f"{skey}: {exc!r}")
                return
            try:
                handler(msg, skey)
            except Exception as exc:
                self.faults.count(f"handler_error:{type(exc).__name__}", f"{skey}: {exc!r}")
                log.debug("handler for %s raised", skey, exc_info=True)

        sub = self.session.declare_subscriber(key, on_sample)
        self._declared.append(sub)
        return sub

    def subscribe_latest(self, key: str, msg_type: type[M]) -> Latest[M]:
        """Keep only the newest message on `key` (and everything it matches)."""
        latest: Latest[M] = Latest()
        self.subscribe(key, msg_type, lambda msg, k: latest._set(msg, k))
        return latest

    # --- queryables -----------------------------------------------------------------------
    def _decode_request(self, query: zenoh.Query, req_type: type[M] | None, key: str) -> M | None:
        payload = query.payload
        raw = payload.to_bytes() if payload is not None else b""
        if req_type is None:
            return None
        if not raw:
            raise WireError("bad_request", f"{key} needs a {req_type.NAME} payload")
        return req_type.decode(raw)

    def _reply_key(self, key: str, query: zenoh.Query) -> str:
        return key if "*" not in key and "$" not in key else str(query.key_expr)

    def queryable(self, key: str, req_type: type[M] | None,
                  handler: Callable[[Any, str], Message], *, allow_empty: bool = False,
                  replicated: bool = False) -> zenoh.Queryable:
        """Serve `key`: `handler(request, key)` returns the reply message, or raises WireError.

        `req_type=None` ignores the payload; `allow_empty=True` passes None for an empty payload
        (e.g. "read the state") and decodes a non-empty one as `req_type`. `replicated=True`: other
        processes may serve `key` too (see the module doc).
        """

        def answer(query: zenoh.Query, pending: PendingQuery) -> None:
            if allow_empty and (query.payload is None or not query.payload.to_bytes()):
                request = None
            else:
                request = self._decode_request(query, req_type, key)
            pending.request = request
            reply = handler(request, str(query.key_expr))
            if not isinstance(reply, Message):
                raise TypeError(f"handler for {key} returned {type(reply).__name__}, not a message")
            pending.reply(reply)

        return self._serve(key, answer, replicated)

    def queryable_deferred(self, key: str, req_type: type[M],
                           handler: Callable[[PendingQuery[M]], None], *,
                           replicated: bool = False) -> zenoh.Queryable:
        """Serve `key` with replies sent later: `handler(pending)` must return quickly (enqueue),
        and some thread calls `pending.reply(msg)` or `pending.reply_error(code, message)`.
        A WireError raised by the handler (e.g. `overloaded`) is answered at once.
        `replicated=True`: other processes may serve `key` too (see the module doc)."""

        def answer(query: zenoh.Query, pending: PendingQuery[M]) -> None:
            pending.request = self._decode_request(query, req_type, key)
            handler(pending)

        return self._serve(key, answer, replicated)

    def _serve(self, key: str, answer: Callable[[zenoh.Query, PendingQuery], None],
               replicated: bool) -> zenoh.Queryable:
        """Declare a queryable on `key` whose queries `answer(query, pending)` takes, the part both
        kinds of queryable share: a replicated key's query for another replica is dropped; a
        WireError that `answer` raises is answered with its code, any other exception with
        ``internal``, each counted (``request_<code>:<key>``, ``handler_error:<type>``)."""

        def on_query(query: zenoh.Query) -> None:
            if replicated and not self._addressed_here(query):
                query.drop()  # another replica's
                return
            # Every path below replies once; PendingQuery drops the query after replying.
            pending = PendingQuery(query, None, key, self._reply_key(key, query), self.faults)
            try:
                answer(query, pending)
            except WireError as exc:
                self.faults.count(f"request_{exc.code}:{key}", exc.message)
                pending.reply_error(exc.code, exc.message)
            except Exception as exc:
                self.faults.count(f"handler_error:{type(exc).__name__}", f"{key}: {exc!r}")
                log.debug("queryable %s raised", key, exc_info=True)
                pending.reply_error("internal", f"{type(exc).__name__}: {exc}")

        qbl = self.session.declare_queryable(key, on_query, complete=replicated)
        self._declared.append(qbl)
        return qbl

    def _addressed_here(self, query: zenoh.Query) -> bool:
        """Whether a query to a replicated key is this replica's: it names none, or this session."""
        wanted = query.parameters.get(REPLICA_PARAMETER)
        return wanted is None or wanted == self.zid

    # --- queries --------------------------------------------------------------------------
    def query(self, key: str, request: Message | None, reply_type: type[R], timeout: float = 2.0,
              replica: str = "") -> R:
        """One reply to `request` on `key` (from the replica whose Zenoh id is `replica`, if given).

        Raises:
            NoReply: nobody answered within `timeout` seconds.
            RemoteError: the replier answered with an error (`.code` is the SPEC code).
            WireError: the reply did not decode as `reply_type`.
        """
        return self.ask(key, request, reply_type, timeout, replica).result()

    def ask(self, key: str, request: Message | None, reply_type: type[R], timeout: float = 2.0,
            replica: str = "") -> PendingReply[R]:
        """Send the query now and return at once; ``result()`` waits for the reply (as `query`).
        With `replica` (a Zenoh id) only that replica of a replicated key answers."""
        if replica:
            replies = self._get(f"{key}?{REPLICA_PARAMETER}={replica}", request, timeout, everyone=True)
        else:
            replies = self._get(key, request, timeout)
        return PendingReply(replies, reply_type, key, timeout)

    def repliers(self, key: str, timeout: float = 1.0) -> list[str]:
        """The Zenoh ids of the sessions that answer an empty query on `key` now (every replica of a
        replicated key, each once), sorted."""
        found = set()
        for reply in self._get(key, None, timeout, everyone=True):
            if reply.ok is not None and reply.replier_id is not None:
                found.add(str(reply.replier_id.zid))
        return sorted(found)

    def query_all(self, key: str, request: Message | None, reply_type: type[R],
                  timeout: float = 2.0) -> list[R | RemoteError]:
        """Every reply (e.g. from a wildcard key), error replies as RemoteError items."""
        out: list[R | RemoteError] = []
        for reply in self._get(key, request, timeout):
            try:
                out.append(self._unwrap(reply, reply_type, key))
            except RemoteError as exc:
                out.append(exc)
        return out

    def _get(self, key: str, request: Message | None, timeout: float, everyone: bool = False):
        kwargs: dict[str, Any] = {"timeout": timeout}
        if everyone:  # every queryable gets it, and each reply is passed on as it arrives
            kwargs["target"] = zenoh.QueryTarget.ALL
            kwargs["consolidation"] = zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE)
        if request is not None:
            kwargs["payload"] = request.encode()
            kwargs["encoding"] = type(request).encoding()
        return self.session.get(key, **kwargs)

    @staticmethod
    def _unwrap(reply: zenoh.Reply, reply_type: type[R], key: str) -> R:
        if reply.ok is not None:
            return reply_type.decode(reply.ok.payload.to_bytes())
        raw = reply.err.payload.to_bytes()
        if raw == b"Timeout":  # Zenoh's own error reply when the replier did not finish in time
            raise NoReply(f"{key}: the replier did not answer within the timeout")
        try:
            err = ErrorReply.decode(raw)
        except WireError:
            raise RemoteError("internal", f"undecodable error reply {raw[:80]!r}", key) from None
        raise RemoteError(err.code, err.message, key)

    def alive(self, pattern: str = keys.ALIVE_ALL, timeout: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens matching `pattern` (which services are up)."""
        found = []
        for reply in self.session.liveliness().get(pattern, timeout=timeout):
            if reply.ok is not None:
                found.append(str(reply.ok.key_expr))
        return sorted(found)
