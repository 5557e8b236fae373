"""HTTP half of `bench/fuzz.py`: mutated requests to every route of the planner's API.

The app is the one `pf planner` serves (`services.planner.service.build`, its own Zenoh session
on loopback, a token required on mutating routes), with one particle snapshot published so that
goal checks have objects to check against; requests go through Starlette's in-process client
(the ASGI app itself, middleware included, no socket). Each request draws a method (GET, POST,
PUT, DELETE, PATCH, HEAD), a path (every route, a route with a suffix or a query string, a random
path), the token (right, wrong, missing, in either header) and a body: a valid goal of each kind
mutated (a field replaced by a value of the wrong type, NaN / Infinity / huge numbers, huge or
negative ids, a missing or unknown field, deep nesting, long lists, long strings), raw bytes,
broken JSON, a wrong content type, or an oversized body (over the 4 MiB limit).

The attacks of issue 40 are drawn too: a foreign or malformed ``Host`` (DNS rebinding), a foreign,
``null`` or same-site ``Origin``, ``Sec-Fetch-Site: cross-site``, form and text content types.

Outcomes: the status class (2xx, 4xx), 5xx, an exception out of the client, and `hang` (one
request over 1 s of the process's CPU, the app's thread and the client's together: on a shared machine
at a low priority a request can wait seconds for a core, which is no fault of the app; the slowest
figure is CPU time too). Only 2xx, 4xx and `/readyz`'s 503 (not ready: this planner has no world model
or robot behind it) are acceptable; a URL the client itself refuses to send (`unsendable`) never
reached the app and is only counted. Two more are failures: `guard breach` (a mutating request with
a foreign Host or Origin or without the right token that was not refused, judged here independently
of the guard's code) and `undocumented` (a status the route's operation in ``/openapi.json`` does not
list: the document is the API's contract).
"""

from __future__ import annotations

import json
import random
import time
from collections import Counter

import httpx
import numpy as np

TOKEN = "fuzz-token"
ROUTES = ("/", "/healthz", "/readyz", "/status", "/metrics", "/plan", "/goal", "/start", "/stop", "/openapi.json",
          "/docs")
METHODS = ("GET", "POST", "POST", "POST", "PUT", "DELETE", "PATCH", "HEAD")
HANG_S = 1.0  # CPU seconds
#: the outcomes that are answers: success, a refusal, and /readyz's "not ready"
ACCEPTED = ("2xx", "4xx", "503 ready", "unsendable")
#: 2xx of a request the guard must refuse, a status the OpenAPI document does not list for the route
GUARD_BREACH, UNDOCUMENTED = "guard breach", "undocumented"


def valid_bodies() -> list[dict]:
    return [
        {"points": [[0.4, 0.0, 0.05], [0.41, 0.01, 0.05]], "tolerance": 0.01, "name": "cloud"},
        {"shift": [0.03, 0.0, 0.0], "tolerance": 0.01},
        {"object_id": 1, "pose": [0.45, 0.05, 0.2], "tolerance": 0.02, "yaw_tolerance": 0.2, "start": False},
    ]


def wrong(rng: random.Random):
    return rng.choice([
        None, True, -1, 0, 2**63, -(2**63), 1e308, -1e308, 1e-320, "NaN", "Infinity", "-Infinity", "", "x" * 10_000,
        [], [[]], [None] * 3, [1, 2], [1, 2, 3, 4], [[1, 2, 3]] * 70_000, {}, {"a": 1}, ["a", "b", "c"],
        [float("inf")] * 3, 3.5, -0.0, [0.1, 0.2, float("nan")], [1e20, 0, 0], [[0.1, 0.2, 0.3]] * 3,
    ])


def body_bytes(rng: random.Random) -> tuple[bytes | None, str]:
    """(body, content type) of one request."""
    kind = rng.random()
    if kind < 0.1:
        return None, "application/json"
    if kind < 0.15:
        return rng.randbytes(rng.randint(1, 4096)), rng.choice(["application/json", "text/plain",
                                                                 "application/octet-stream"])
    if kind < 0.2:
        return b'{"points": [[0.1, 0.2, ' + b"[" * rng.randint(1, 5000), "application/json"
    if kind < 0.22:
        return b'{"points": ' + b" " * (4 << 20) + b"[]}", "application/json"  # over the size limit
    if kind < 0.25:
        depth = rng.randint(10, 3000)  # written as text: json.dumps itself cannot nest this deep
        return b'{"points": ' + b"[" * depth + b"1" + b"]" * depth + b"}", "application/json"
    body = dict(rng.choice(valid_bodies()))
    for _ in range(rng.randint(0, 3)):
        op = rng.random()
        keys = list(body) or ["points"]
        if op < 0.5:
            body[rng.choice(keys + ["object_id", "pose", "shift", "points", "tolerance"])] = wrong(rng)
        elif op < 0.7:
            body.pop(rng.choice(keys), None)
        elif op < 0.85:
            body[rng.choice(["extra", "__proto__", "start", "name", "yaw_tolerance"])] = wrong(rng)
        else:
            body["object_id"] = rng.choice([-1, 10**20, 65536, 2, 1, 0, 99, 1.5, "1"])
    text = json.dumps(body, allow_nan=True)
    return text.encode(), rng.choice(["application/json"] * 8 + ["text/plain", "application/x-www-form-urlencoded"])


def path(rng: random.Random) -> str:
    r = rng.random()
    base = rng.choice(ROUTES)
    if r < 0.8:
        return base
    if r < 0.9:
        return base + rng.choice(["/", "/x", "?a=1", "?" + "b" * 5000, "%00", "/../status", "//"])
    return "/" + "".join(rng.choice("abc/%.-_") for _ in range(rng.randint(1, 40)))


SERVED = ("127.0.0.1", "localhost", "::1")
HOSTS = ("evil.example", "", "127.0.0.1:8700", "localhost", "[::1]:8700", "127.0.0.1.evil.example", "h" * 300,
         "LOCALHOST:1", "127.0.0.1:8700:1", "[::1")
ORIGINS = ("http://evil.example", "null", "http://127.0.0.1:8700", "https://localhost", "file://",
           "http://127.0.0.1.evil.example", "http://[::1]:8700", "javascript:alert(1)", "")


def headers(rng: random.Random, content_type: str) -> dict:
    h = {"content-type": content_type}
    r = rng.random()
    if r < 0.5:
        h["authorization"] = f"Bearer {TOKEN}"
    elif r < 0.6:
        h["x-pf-token"] = TOKEN
    elif r < 0.8:
        h["authorization"] = rng.choice(["Bearer wrong", "Basic abc", "Bearer", "", "Bearer " + "t" * 10_000])
    if rng.random() < 0.15:
        h["host"] = rng.choice(HOSTS)
    if rng.random() < 0.2:
        h["origin"] = rng.choice(ORIGINS)
    if rng.random() < 0.05:
        h["sec-fetch-site"] = rng.choice(["cross-site", "same-origin", "none"])
    return h


def must_refuse(method: str, h: dict) -> bool:
    """Whether the guard must refuse this request (a foreign Host, or a mutating one from another origin or
    without the token), judged without its code."""
    from urllib.parse import urlsplit

    host = h.get("host", "127.0.0.1").lower()
    name = host[1:host.index("]")] if host.startswith("[") and "]" in host else (
        host.rsplit(":", 1)[0] if host.count(":") == 1 else host)
    if name not in SERVED:
        return True
    if method not in ("POST", "PUT", "PATCH", "DELETE"):
        return False
    origin = h.get("origin")
    if origin is not None:
        try:
            origin_host = urlsplit(origin).hostname or ""
        except ValueError:
            origin_host = ""
        if origin == "null" or not origin.startswith(("http://", "https://")) or origin_host not in SERVED:
            return True
    return h.get("sec-fetch-site") == "cross-site" or (
        h.get("authorization") != f"Bearer {TOKEN}" and h.get("x-pf-token") != TOKEN)


def snapshot():
    from services.common.messages import ObjectInfo, ParticleSnapshot

    pts = np.random.default_rng(0).uniform([0.35, -0.05, 0.0], [0.45, 0.05, 0.05], (60, 3)).astype(np.float32)
    return ParticleSnapshot(seq=1, scene="fuzz", points=pts, material=np.ones(60, np.uint8),
                            object_id=np.ones(60, np.uint16), objects=[ObjectInfo(id=1, name="box", material=1)],
                            ee_points=np.array([[0.3, 0.0, 0.05]], np.float32), source="sim-truth")


def run(n: int, seed: int) -> tuple[Counter, dict[str, Counter], float, dict[str, str]]:
    """Send ``n`` requests. Returns (outcomes, outcomes by route, slowest request in CPU s, first example
    of each bad outcome)."""
    from fastapi.testclient import TestClient

    from services.common import keys
    from services.common.bus import Bus
    from services.common.settings import ServiceSettings
    from services.launcher.up import free_port
    from services.planner.service import build
    from services.planner.settings import PlannerSettings

    rng = random.Random(seed)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    outcomes: Counter = Counter()
    by_route: dict[str, Counter] = {}
    examples: dict[str, str] = {}
    slowest = 0.0
    settings = PlannerSettings(scene="fuzz", listen=[endpoint], http_port=free_port(), api_token=TOKEN,
                               multicast_scouting=False)
    with Bus.open(settings, "planner") as bus, \
            Bus.open(ServiceSettings(connect=[endpoint], multicast_scouting=False), "fuzz") as world:
        _controller, app = build(settings, bus)
        publisher = world.publisher(keys.particles("fuzz"), type(snapshot()))
        snap = snapshot()
        for _ in range(50):  # until the planner has it
            publisher.put(snap)
            time.sleep(0.05)
        with TestClient(app, base_url="http://127.0.0.1", raise_server_exceptions=False) as client:
            spec = client.get("/openapi.json").json()["paths"]
            for i in range(n):
                method, url = rng.choice(METHODS), path(rng)
                body, ctype = body_bytes(rng)
                sent = headers(rng, ctype)
                t0 = time.process_time()
                resp = None
                try:
                    resp = client.request(method, url, content=body, headers=sent)
                    code = resp.status_code
                    outcome = f"{code // 100}xx"
                    operation = spec.get(url, {}).get(method.lower())
                    if code < 300 and must_refuse(method, sent):
                        outcome = GUARD_BREACH
                    elif operation is not None and str(code) not in operation["responses"]:
                        outcome = UNDOCUMENTED
                except Exception as exc:  # the app let an exception out, or the client would not send the URL
                    # (httpx's InvalidURL, or that of the httpx fork Starlette's test client may use): nothing
                    # reached the app
                    unsendable = isinstance(exc, httpx.InvalidURL) or type(exc).__name__ == "InvalidURL"
                    outcome, code = ("unsendable" if unsendable else f"exception {type(exc).__name__}"), 0
                dt = time.process_time() - t0
                slowest = max(slowest, dt)
                if dt > HANG_S:
                    outcome = "hang"
                route = url.split("?")[0] if url.split("?")[0] in ROUTES else "other"
                if code == 503 and resp is not None and "reasons" in resp.text:
                    outcome = "503 ready"  # /readyz's "not ready, because ...": an answer, not a failure
                outcomes[outcome] += 1
                by_route.setdefault(f"{method} {route}", Counter())[outcome] += 1
                if outcome not in ACCEPTED and outcome not in examples:
                    examples[outcome] = (f"{method} {url[:80]} headers {str(sent)[:200]} body {(body or b'')[:120]!r}: "
                                         f"{code}")
    return outcomes, by_route, slowest, examples
