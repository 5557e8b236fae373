"""A request the planner's API refuses on its headers is answered after its body has come in.

The guard refuses a POST without the token before anything of its body is parsed. Answering and
closing with the body still unread makes the server's kernel reset the connection (TCP RST) as that
body arrives, and the reset can overtake the answer: a client of Docker's published port
(deploy/compose-smoke.sh) got "peer closed connection without sending complete message body
(received 0 bytes, expected 36)" instead of the 401. So the guard reads the body and drops it first.
"""

from __future__ import annotations

import socket

from services.planner.app import create_app
from services.planner.service import serve_http
from services.planner.settings import PlannerSettings
from tests.conftest import free_port
from tests.planner.test_app import Checks
from tests.planner.test_controller import FakeWorld, make


def read_all(sock: socket.socket) -> bytes:
    chunks = []
    while True:
        chunk = sock.recv(65536)
        if not chunk:
            return b"".join(chunks)
        chunks.append(chunk)


def test_a_refused_post_is_answered_once_its_body_is_in_and_closed_cleanly() -> None:
    world = FakeWorld()
    ctl, _, _ = make(world)
    port = free_port()
    settings = PlannerSettings(scene="test", model="push", http_port=port, api_token="s3cret")
    server = serve_http(create_app(settings, ctl, Checks().readiness(world)), "127.0.0.1", port)
    body = b'{"shift": [0.01, 0, 0]}'
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=5.0) as sock:
            sock.sendall(b"POST /goal HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                         b"Content-Length: %d\r\n\r\n" % len(body))
            sock.settimeout(0.5)
            try:  # the body is not in yet: no answer, and above all no close
                early = sock.recv(65536)
            except TimeoutError:
                early = b""
            assert early == b"", early
            sock.settimeout(5.0)
            sock.sendall(body)  # a socket the server had closed would answer this with a reset
            answer = read_all(sock)  # to the server's clean close (EOF); a reset raises here
        head, _, rest = answer.partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 401") and rest == b'{"detail": "missing or wrong token"}', answer
        assert ctl.goal is None  # refused: nothing was taken
    finally:
        server.should_exit = True
