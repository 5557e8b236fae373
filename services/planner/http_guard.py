"""The planner API's guard: what a request must show before any route sees it (ASGI middleware).

In order, before a byte of the body is parsed:

1. **Host** (every method): the ``Host`` header must name a host this API serves (loopback names,
   the bind address, ``--http-allowed-hosts``), else 400. A page on another site that rebinds its
   DNS name to 127.0.0.1 sends its own name as the Host, so it cannot read or drive the API.
2. **Origin** (mutating methods: POST, PUT, PATCH, DELETE): a browser sends ``Origin`` with every
   such request, cross-site or not; one naming another host (or ``null``), or a ``Sec-Fetch-Site``
   of ``cross-site``, gets 403. The planner's own page (same origin) passes.
3. **Token** (mutating methods, when one is configured; `pf up` always configures one): the
   ``Authorization: Bearer <token>`` or ``X-PF-Token`` header, compared in constant time, else 401.
4. **JSON** (mutating methods): a request with a body must say ``Content-Type: application/json``,
   else 415, so an HTML form or a ``text/plain`` "simple request" (sent cross-site without a CORS
   preflight) is refused even before the Origin rule. A bodyless POST (``/start``, ``/stop``) may
   omit the content type.
5. **Size**: a body over ``MAX_BODY_BYTES`` gets 413, by its Content-Length or as it streams in.

A refused request's body is read and dropped (up to ``DRAIN_BYTES``) before the answer: a server that
answers and closes with the body unread resets the connection, and the reset overtakes the answer
(the client of a 10 MB body saw a reset, not the 413; issue 40). A body larger than ``DRAIN_BYTES`` is
not read: its sender sees the connection closed.
"""

from __future__ import annotations

import hmac
import json
from collections.abc import Iterable
from urllib.parse import urlsplit

#: the largest request body the API reads (a 65,536-point goal cloud as JSON fits); larger: 413
MAX_BODY_BYTES = 4 << 20
#: how much of a refused body is read (and dropped) so that its sender sees the answer
DRAIN_BYTES = 16 << 20
MUTATING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
#: the names of this machine's loopback, always served
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
#: every status the guard answers, for the OpenAPI document of each route
GUARD_RESPONSES = {
    400: "the Host header names a host this API does not serve",
    401: "missing or wrong token (mutating routes)",
    403: "a mutating request from another origin",
    413: f"body over {MAX_BODY_BYTES} bytes",
    415: "a mutating request with a body that is not application/json",
}


def served_hosts(bind_host: str, extra: Iterable[str] = ()) -> frozenset[str]:
    """The host names a ``Host`` header may carry: loopback, the bind address (unless a wildcard),
    and ``extra`` (lower-cased, without ports)."""
    hosts = {*LOOPBACK_HOSTS, *(h.strip().lower().strip("[]") for h in extra if h.strip())}
    if bind_host not in ("0.0.0.0", "::", ""):
        hosts.add(bind_host.lower().strip("[]"))
    return frozenset(hosts)


def host_name(value: str) -> str:
    """``"Example.com:8700"`` -> ``"example.com"``, ``"[::1]:8700"`` -> ``"::1"`` ('' when unparsable)."""
    value = value.strip().lower()
    if value.startswith("["):
        end = value.find("]")
        return value[1:end] if end > 0 else ""
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


def refusal(method: str, headers: dict[str, str], token: str, hosts: frozenset[str]) -> tuple[int, str] | None:
    """(status, detail) of the first rule (module doc) a request breaks, or None."""
    if host_name(headers.get("host", "")) not in hosts:
        return 400, "this API does not serve that Host"
    if method not in MUTATING:
        return None
    origin = headers.get("origin")
    if origin is not None:
        parts = urlsplit(origin)
        if origin == "null" or parts.scheme not in ("http", "https") or (parts.hostname or "") not in hosts:
            return 403, "requests from another origin may not change anything"
    if headers.get("sec-fetch-site") == "cross-site":
        return 403, "requests from another site may not change anything"
    if token:
        auth = headers.get("authorization", "")
        given = headers.get("x-pf-token") or (auth[7:] if auth.startswith("Bearer ") else "")
        if not hmac.compare_digest(given.encode(), token.encode()):
            return 401, "missing or wrong token"
    has_body = headers.get("content-length", "0") != "0" or "transfer-encoding" in headers
    kind = headers.get("content-type", "").split(";", 1)[0].strip().lower()
    if (has_body or kind) and kind != "application/json":
        return 415, "a request body must be application/json"
    return None


class GuardMiddleware:
    """ASGI middleware applying the rules of the module doc in front of every route.

    Args:
        app: the ASGI app.
        token: the API token mutating requests must carry ('' : none needed).
        hosts: the host names ``Host`` (and a mutating request's ``Origin``) may carry (``served_hosts``).
    """

    def __init__(self, app, token: str = "", hosts: Iterable[str] = LOOPBACK_HOSTS) -> None:
        self.app = app
        self.token = token
        self.hosts = frozenset(hosts)

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        refused = refusal(scope["method"], headers, self.token, self.hosts)
        length = headers.get("content-length")
        if refused is None and length is not None and (not length.isdigit() or int(length) > MAX_BODY_BYTES):
            refused = 413, f"body over {MAX_BODY_BYTES} bytes"
        if refused is not None:
            if length is None or (length.isdigit() and int(length) <= DRAIN_BYTES):
                await _drain(receive)
            await _reply(send, *refused)
            return
        seen = 0

        async def limited():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > MAX_BODY_BYTES:
                    raise _TooLarge()
            return message

        try:
            await self.app(scope, limited, send)
        except _TooLarge:
            await _drain(receive, DRAIN_BYTES - seen)
            await _reply(send, 413, f"body over {MAX_BODY_BYTES} bytes")


class _TooLarge(Exception):
    pass


async def _drain(receive, limit: int = DRAIN_BYTES) -> None:
    """Read a refused request's body and drop it (up to ``limit`` bytes; nothing is parsed or kept)."""
    seen = 0
    while seen <= limit:
        message = await receive()
        if message["type"] != "http.request":  # the client left
            return
        seen += len(message.get("body", b""))
        if not message.get("more_body", False):
            return


async def _reply(send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


# --- the OpenAPI document as the API's contract -------------------------------------------------------
#
# ``/openapi.json`` is what a client may rely on: every status a route answers is in its ``responses``
# with the shape of its body, the guard's refusals included, and a goal's "exactly one of points, shift,
# pose, area" rule is in the goal's schema. ``contract_openapi(app)`` adds to what FastAPI derives from the
# routes' signatures; tests/planner/test_openapi_contract.py sends requests generated from the document
# and checks every answer against it.

#: a refusal's body: ``{"detail": "<why>"}`` (the guard, and every HTTPException of the routes)
ERROR_SCHEMA = {"type": "object", "required": ["detail"], "properties": {"detail": {"type": "string"}},
                "title": "Error"}
#: one reason of a 422 that broke the schema (the app's RequestValidationError handler: no input echoed)
VALIDATION_ITEM = {"type": "object", "required": ["loc", "msg", "type"], "additionalProperties": False,
                   "properties": {"loc": {"type": "array", "items": {"type": "string"}}, "msg": {"type": "string"},
                                  "type": {"type": "string"}}, "title": "ValidationError"}
#: a 422's body: the schema's reasons (a list), or one sentence when the body is well formed but the goal
#: cannot be taken (exactly one of points, shift, pose, area; no snapshot to shift; an object not in the snapshot)
UNPROCESSABLE_SCHEMA = {"type": "object", "required": ["detail"], "title": "HTTPValidationError",
                        "properties": {"detail": {"oneOf": [
                            {"type": "array", "items": {"$ref": "#/components/schemas/ValidationError"}},
                            {"type": "string"}]}}}
READINESS_SCHEMA = {"type": "object", "required": ["ready", "reasons"], "title": "Readiness", "properties": {
    "ready": {"type": "boolean"},
    "reasons": {"type": "array", "items": {"type": "object", "required": ["code", "detail"],
                                           "properties": {"code": {"type": "string"}, "detail": {"type": "string"}}}}}}
#: the statuses routes answer that FastAPI cannot see in their signatures: (method, path) -> status ->
#: (description, body schema)
ROUTE_RESPONSES: dict[tuple[str, str], dict[str, tuple[str, dict]]] = {
    ("get", "/readyz"): {"200": ("ready", READINESS_SCHEMA),
                         "503": ("not ready: the reasons, each a code and a detail", READINESS_SCHEMA)},
    ("post", "/start"): {"409": ("no goal to plan towards: set one first", ERROR_SCHEMA)},
    ("post", "/goal"): {"422": ("the body breaks the schema (a list of reasons), or the goal cannot be taken now "
                                "(one sentence: no snapshot to shift, an object not in the snapshot)",
                                UNPROCESSABLE_SCHEMA)},
}
#: a goal gives exactly one of points, shift, pose (a pose with its object_id), area; null counts as not given
GOAL_ONE_OF = [
    {"required": ["points"], "properties": {"points": {"type": "array"}}, "title": "cloud goal"},
    {"required": ["shift"], "properties": {"shift": {"type": "array"}}, "title": "shifted cloud goal"},
    {"required": ["pose", "object_id"], "properties": {"pose": {"type": "array"}, "object_id": {"type": "integer"}},
     "title": "pose goal"},
    {"required": ["area"], "properties": {"area": {"type": "array"}}, "title": "area goal"},
]


def _json(description: str, schema: dict) -> dict:
    return {"description": description, "content": {"application/json": {"schema": schema}}}


def _may_fail_validation(op: dict) -> bool:
    """Whether a request can break the operation's schema: a body, or a parameter other than an
    optional string header (the token headers)."""
    if "requestBody" in op:
        return True
    for param in op.get("parameters", []):
        types = {s.get("type") for s in param.get("schema", {}).get("anyOf", [param.get("schema", {})])}
        if param.get("in") != "header" or param.get("required") or not types <= {"string", "null"}:
            return True
    return False


def contract_openapi(app) -> dict:
    """The app's OpenAPI document with every status its routes and the guard answer (module note above);
    install with ``app.openapi = lambda: contract_openapi(app)``. Built once, then cached on the app."""
    if app.openapi_schema:
        return app.openapi_schema
    from fastapi.openapi.utils import get_openapi

    spec = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    schemas = spec.setdefault("components", {}).setdefault("schemas", {})
    schemas.update({"Error": ERROR_SCHEMA, "ValidationError": VALIDATION_ITEM,
                    "HTTPValidationError": UNPROCESSABLE_SCHEMA, "Readiness": READINESS_SCHEMA})
    if "GoalBody" in schemas:
        schemas["GoalBody"]["oneOf"] = GOAL_ONE_OF
    spec["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"},
                                             "token": {"type": "apiKey", "in": "header", "name": "X-PF-Token"}}
    error = {"$ref": "#/components/schemas/Error"}
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            responses = op.setdefault("responses", {})
            for status, (description, schema) in ROUTE_RESPONSES.get((method, path), {}).items():
                responses[status] = _json(description, schema)
            for status, answer in responses.items():  # a 404 the route declared without a body shape
                if status.startswith("4") and "content" not in answer:
                    answer["content"] = {"application/json": {"schema": error}}
            if "422" in responses:
                if _may_fail_validation(op):
                    responses["422"]["content"] = {"application/json": {
                        "schema": {"$ref": "#/components/schemas/HTTPValidationError"}}}
                else:
                    del responses["422"]
            guard = {400: GUARD_RESPONSES[400], 413: GUARD_RESPONSES[413]}
            if method.upper() in MUTATING:
                guard |= {s: GUARD_RESPONSES[s] for s in (401, 403, 415)}
                op["security"] = [{"bearer": []}, {"token": []}]
            for status, description in guard.items():
                responses.setdefault(str(status), _json(description, error))
    app.openapi_schema = spec
    return spec
