"""Issue 40's second security round, tried as an attacker on the machine would against a real `pf up`
(planner on, logins and access control on): the planner API without the token, from a web page (foreign
Origin, a form, a DNS-rebinding Host), a 3 MB goal name, a 10 MB body; the token in other processes'
environments; a command stamped in the future; a second `pf up` in the same checkout.
"""

from __future__ import annotations

import os
import re
import socket
import threading
import time

import httpx
import numpy as np
import psutil
import pytest

from services.common import keys
from services.common.bus import Bus
from services.common.endpoint import api_token_file, endpoint_file, read_api_token
from services.common.messages import CommandAck, RobotCommand
from services.common.settings import ServiceSettings
from tests.conftest import free_port
from tests.launcher.up_helpers import start_up, stop_up


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    """(pf up process, its printed lines, credentials folder, API URL, bus endpoint)."""
    creds = tmp_path_factory.mktemp("up") / "credentials"
    port = free_port()
    env_token = os.environ.pop("PF_API_TOKEN", None)
    try:
        proc, lines = start_up(creds, "--truth-particles", planner=True, api_port=port)
    finally:
        if env_token is not None:
            os.environ["PF_API_TOKEN"] = env_token
    drain = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)  # a full pipe would block it
    drain.start()
    endpoint = re.search(r"bus: (tcp/127\.0\.0\.1:\d+)", "".join(lines)).group(1)
    try:
        yield proc, lines, creds, f"http://127.0.0.1:{port}", endpoint
    finally:
        stop_up(proc)


def operator(creds, endpoint: str) -> ServiceSettings:
    return ServiceSettings(mode="client", connect=[endpoint], credentials=str(creds), identity="operator")


def test_the_api_token_is_made_private_printed_as_a_path_and_given_to_the_planner_alone(system):
    proc, lines, creds, _, _ = system
    token, path = read_api_token(creds), api_token_file(creds)
    assert len(token) >= 32 and path.stat().st_mode & 0o777 == 0o600
    text = "".join(lines)
    assert str(path) in text and token not in text
    holders = []
    for child in psutil.Process(proc.pid).children(recursive=True):
        try:
            environ = open(f"/proc/{child.pid}/environ", "rb").read().split(b"\0")
        except (FileNotFoundError, ProcessLookupError):
            continue
        if any(e.startswith(b"PF_API_TOKEN=") for e in environ):
            holders.append(child.cmdline())
    assert len(holders) == 1 and "planner" in holders[0], holders


def test_the_api_refuses_a_tokenless_process_and_a_web_page(system):
    _, _, creds, url, _ = system
    auth = {"Authorization": f"Bearer {read_api_token(creds)}"}
    before = httpx.get(url + "/status").json()
    assert httpx.post(url + "/stop").status_code == 401
    assert httpx.post(url + "/goal", json={"object_id": 1, "pose": [0.5, 0.0, 0.0]}).status_code == 401
    assert httpx.post(url + "/stop", headers={**auth, "Origin": "http://evil.example"}).status_code == 403
    assert httpx.post(url + "/stop", headers={**auth, "Host": "evil.example"}).status_code == 400
    assert httpx.get(url + "/status", headers={"Host": "evil.example"}).status_code == 400
    form = {**auth, "Content-Type": "application/x-www-form-urlencoded"}
    assert httpx.post(url + "/goal", content=b"object_id=1", headers=form).status_code == 415
    big_name = {"object_id": 1, "pose": [0.5, 0.05, 0.6], "name": "x" * (3 << 20)}
    assert httpx.post(url + "/goal", json=big_name, headers=auth, timeout=30).status_code == 422
    huge = b"{" + b" " * (10 << 20) + b"}"
    r = httpx.post(url + "/goal", content=huge, headers={**auth, "Content-Type": "application/json"}, timeout=30)
    assert r.status_code == 413
    after = httpx.get(url + "/status").json()
    assert after["goal"] == before["goal"] and after["state"] == before["state"]  # nothing was changed
    # the owner of the token sets a goal and starts
    ok = httpx.post(url + "/goal", json={"object_id": 1, "pose": [0.5, 0.05, 0.6], "start": True}, headers=auth,
                    timeout=10)
    assert ok.status_code == 200 and ok.json()["state"] == "planning", ok.text
    assert len(httpx.get(url + "/status").content) < 100_000


def test_a_command_stamped_in_the_future_holds_off_no_fresh_command(system):
    """A command stamped 0.45 s ahead made the bridge refuse every fresher command for that long (each accepted
    stamp is the floor for the next). Now it is refused, and the next fresh command is taken."""
    _, _, creds, url, endpoint = system
    auth = {"Authorization": f"Bearer {read_api_token(creds)}"}
    assert httpx.post(url + "/stop", headers=auth).status_code == 200  # the planner sends nothing meanwhile
    time.sleep(0.5)
    with Bus.open(operator(creds, endpoint), "attacker") as attacker, \
            Bus.open(operator(creds, endpoint), "other") as other:
        ahead = RobotCommand(kind="ee_delta", value=np.array([0.0, 0.0, 0.0]), stamp=time.time() + 0.45, seq=1)
        ack = attacker.query(keys.robot_command("left"), ahead, CommandAck, timeout=3.0)
        assert not ack.accepted and ack.reason.startswith("stale"), ack.reason
        time.sleep(0.1)  # the bridge's rate limit
        fresh = RobotCommand(kind="ee_delta", value=np.array([0.002, 0.0, 0.0]), stamp=time.time(), seq=1)
        ack = other.query(keys.robot_command("left"), fresh, CommandAck, timeout=3.0)
        assert ack.accepted, ack.reason


def test_a_second_pf_up_in_the_same_checkout_leaves_the_first_ones_endpoint(system):
    _, _, creds, _, endpoint = system
    path = endpoint_file(creds)
    assert path.read_text().strip() == endpoint
    second, _ = start_up(creds, "--truth-particles")  # no planner: the world alone, on its own router
    try:
        assert path.read_text().strip() != endpoint  # the newer while both run
    finally:
        stop_up(second)
    assert path.read_text().strip() == endpoint  # the first one's again: it still runs
    host, port = endpoint.removeprefix("tcp/").split(":")
    socket.create_connection((host, int(port)), timeout=2.0).close()
