"""The planner's live 3D page in a real browser (Debian's headless Chromium, WebGL by SwiftShader on the
CPU) against a real `pf up` that is planning: the page's own record of what it drew (``#view-state``)
and the pixels of a screenshot. ``PF_SCREENSHOT=FILE`` keeps the screenshot (the README's image)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import threading
import time

import httpx
import numpy as np
import pytest

from tests.conftest import free_port, wait_until
from tests.launcher.up_helpers import api_headers, start_up, stop_up

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: headless on a machine with no display, no GPU and no network (what Chromium tries to reach is refused)
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--hide-scrollbars"]
WINDOW = (1300, 640)
VIEW_BOX = (42, 602, 12, 832)  # rows, columns of the 3D view at that size (index.html: 820 x 560 at 12 px)
BACKGROUND = np.array((250, 250, 250))
#: what each layer looks like on the background: (its colour, its opacity) as view.js draws it
COLOURS = {"box": ((31, 119, 180), 1.0), "predicted": ((255, 127, 14), 1.0), "goal": ((44, 160, 44), 0.6),
           "tool": ((17, 17, 17), 1.0)}


def browse(url: str, tmp_path, *args: str, budget_ms: int = 6000) -> str:
    """Load ``url`` in headless Chromium for ``budget_ms`` of page time; its stdout."""
    if CHROMIUM is None:
        pytest.fail("Debian's chromium is not installed (make setup installs it)")
    profile = tmp_path / f"chromium-{time.monotonic_ns()}"
    out = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", f"--virtual-time-budget={budget_ms}",
                          f"--window-size={WINDOW[0]},{WINDOW[1]}", *args, url],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def view_state(dom: str) -> dict:
    match = re.search(r'<pre id="view-state"[^>]*>(.*?)</pre>', dom, re.S)
    assert match, dom[-2000:]
    return json.loads(match.group(1))


@pytest.fixture(scope="module")
def planning(tmp_path_factory):
    """A `pf up` on ground-truth particles, planning towards a box pose; its API URL once it has plans."""
    port = free_port()
    creds = tmp_path_factory.mktemp("up") / "credentials"
    proc, lines = start_up(creds, "--truth-particles", planner=True, api_port=port)
    drain = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)  # a full pipe would block it
    drain.start()
    url = f"http://127.0.0.1:{port}/"
    try:
        reply = httpx.post(url + "goal", json={"object_id": 1, "pose": [0.5, 0.05, 0.6], "start": True}, timeout=10,
                           headers=api_headers(creds))
        assert reply.status_code == 200, reply.text
        assert wait_until(lambda: len(httpx.get(url + "plan/history", timeout=5).json()) >= 3, 120, poll=0.5), \
            "".join(lines[-40:])
        yield url
    finally:
        stop_up(proc)


def test_the_page_draws_observed_predicted_goal_tool_and_candidates_in_3d(planning, tmp_path):
    dom = browse(planning, tmp_path, "--dump-dom")
    state = view_state(dom)
    iteration = re.search(r'<td class="v" id="iter">([^<]*)</td>', dom).group(1)
    assert re.fullmatch(r"\d+", iteration), iteration  # an integer reads as one, not 22.00
    assert state["goal"] > 0  # a pose goal is drawn too: the box moved to the goal pose
    assert state["webgl"] and state["frames"] > 5 and state["errors"] == 0, state
    assert state["live"] and state["snapshots"] >= 3 and state["plans"] >= 1, state  # it follows the live system
    assert state["observed"] >= 50 and state["predicted"] == state["observed"], state
    assert state["goal"] > 0 and state["tool"] > 0 and state["candidates"] >= 1, state
    assert state["rendered_points"] >= state["observed"] + state["predicted"] + state["goal"] + state["tool"], state

    png = tmp_path / "live.png"
    browse(planning, tmp_path, f"--screenshot={png}")
    import cv2

    rgb = cv2.imread(str(png))[:, :, ::-1].astype(int)
    view = rgb[VIEW_BOX[0]:VIEW_BOX[1], VIEW_BOX[2] + 200:VIEW_BOX[3]]  # right of the legend
    seen = {name: a * np.array(c) + (1 - a) * BACKGROUND for name, (c, a) in COLOURS.items()}
    drawn = {name: int((np.abs(view - c).sum(axis=-1) < 40).sum()) for name, c in seen.items()}
    if os.environ.get("PF_SCREENSHOT"):
        shutil.copy(png, os.environ["PF_SCREENSHOT"])
    assert all(n >= 20 for n in drawn.values()), drawn  # every cloud and the tool are on screen, in their colours


def test_a_link_to_a_past_plan_opens_paused_on_it(planning, tmp_path):
    history = httpx.get(planning + "plan/history", timeout=5).json()
    first = history[0]["iteration"]
    state = view_state(browse(f"{planning}?iteration={first}", tmp_path, "--dump-dom"))
    assert not state["live"] and state["iteration"] == first and state["observed"] >= 50, state
    assert state["snapshots"] == 0, state  # paused: the page draws the plan's snapshot, not the newest
