"""The planner API's guard (``services.planner.http_guard``) against a real uvicorn server, as issue 40
attacked it: a web page (foreign Origin, a form's content type, a DNS-rebinding Host), a local process
without the token, a 3 MB goal name, a 10 MB body."""

from __future__ import annotations

import socket

import httpx
import pytest

from services.planner.app import create_app
from services.planner.http_guard import MAX_BODY_BYTES, host_name, served_hosts
from services.planner.service import serve_http
from services.planner.settings import PlannerSettings
from tests.conftest import free_port
from tests.planner.test_app import Checks
from tests.planner.test_controller import FakeWorld, make

TOKEN = "s3cret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def api():
    """(base URL, controller) of a real planner API with a token."""
    world = FakeWorld()
    ctl, _, _ = make(world)
    port = free_port()
    settings = PlannerSettings(scene="test", model="push", http_port=port, api_token=TOKEN)
    server = serve_http(create_app(settings, ctl, Checks().readiness(world)), "127.0.0.1", port)
    try:
        yield f"http://127.0.0.1:{port}", ctl
    finally:
        server.should_exit = True


def test_host_names() -> None:
    assert host_name("Example.com:8700") == "example.com" and host_name("[::1]:80") == "::1"
    assert host_name("127.0.0.1") == "127.0.0.1" and host_name("") == ""
    assert served_hosts("0.0.0.0", ["planner.lan"]) == {"127.0.0.1", "localhost", "::1", "planner.lan"}


def test_what_a_web_page_or_a_tokenless_process_sends_is_refused(api) -> None:
    url, ctl = api
    goal = {"points": [[0.4, 0.0, 0.02]]}
    assert httpx.post(url + "/stop").status_code == 401  # no token
    assert httpx.post(url + "/goal", json=goal).status_code == 401
    evil = {**AUTH, "Origin": "http://evil.example"}  # even with the token: a page may not drive the arm
    assert httpx.post(url + "/stop", headers=evil).status_code == 403
    assert httpx.post(url + "/goal", json=goal, headers={**AUTH, "Origin": "null"}).status_code == 403
    assert httpx.post(url + "/stop", headers={**AUTH, "Sec-Fetch-Site": "cross-site"}).status_code == 403
    rebound = {**AUTH, "Host": "evil.example"}  # DNS rebinding: the page's own name in Host
    assert httpx.post(url + "/stop", headers=rebound).status_code == 400
    assert httpx.get(url + "/status", headers={"Host": "evil.example:8700"}).status_code == 400
    form = {**AUTH, "Content-Type": "application/x-www-form-urlencoded"}  # a form or text/plain: no preflight
    assert httpx.post(url + "/goal", content=b'{"shift": [0.01, 0, 0]}', headers=form).status_code == 415
    text = {**AUTH, "Content-Type": "text/plain"}
    assert httpx.post(url + "/goal", content=b'{"shift": [0.01, 0, 0]}', headers=text).status_code == 415
    assert ctl.goal is None and ctl.status().state == "idle"
    # what is allowed: the token, JSON, this host (as the page itself sends it: its own origin)
    own = {**AUTH, "Origin": url, "Sec-Fetch-Site": "same-origin"}
    assert httpx.post(url + "/goal", json=goal, headers=own).status_code == 200
    assert httpx.post(url + "/stop", headers=AUTH).status_code == 200
    assert httpx.get(url.replace("127.0.0.1", "localhost") + "/status").status_code == 200


def test_a_3_mb_goal_name_is_refused_and_status_stays_small(api) -> None:
    url, ctl = api
    r = httpx.post(url + "/goal", json={"points": [[0.4, 0.0, 0.02]], "name": "x" * (3 << 20)}, headers=AUTH, timeout=30)
    assert r.status_code == 422 and ctl.goal is None
    assert httpx.post(url + "/goal", json={"points": [[0.4, 0.0, 0.02]], "name": "x" * 200}, headers=AUTH).status_code == 200
    assert len(httpx.get(url + "/status").content) < 20_000


def test_a_10_mb_body_is_answered_413_not_reset(api) -> None:
    """The guard used to answer by the Content-Length and close with the body unread: the client's
    kernel got a reset, not the 413. Sent through a plain socket, so nothing in a client library hides it."""
    url, _ = api
    port = int(url.rsplit(":", 1)[1])
    body = b"{" + b" " * (10 << 20) + b"}"
    assert len(body) > MAX_BODY_BYTES
    for headers in (f"Authorization: Bearer {TOKEN}\r\n", ""):  # over the limit, with and without the token
        with socket.create_connection(("127.0.0.1", port), timeout=30.0) as sock:
            sock.sendall(b"POST /goal HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                         + headers.encode() + b"Content-Length: %d\r\n\r\n" % len(body))
            sock.sendall(body)  # a server that closed early makes this (or the read below) fail with a reset
            answer = b""
            while chunk := sock.recv(65536):
                answer += chunk
        status = answer.split(b"\r\n", 1)[0]
        assert status in (b"HTTP/1.1 413 Request Entity Too Large", b"HTTP/1.1 401 Unauthorized"), answer[:200]
        assert (b"413" in status) == bool(headers)
    # the same, with httpx: an answer, not a transport error
    r = httpx.post(url + "/goal", content=body, headers={**AUTH, "Content-Type": "application/json"}, timeout=30)
    assert r.status_code == 413
