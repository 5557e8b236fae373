"""A service stopped by SIGTERM exits 0 at once, however slow its interpreter's teardown would be.

`docker compose down` gives each container 10 s between SIGTERM and SIGKILL (exit 137). Unloading
torch, MuJoCo and Zenoh at interpreter exit took 0.5-1.6 s on two loaded cores; here an exit hook
that sleeps 30 s stands in for a native library that lingers there.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time

import pytest

from tests.conftest import REPO

SERVICE = textwrap.dedent("""
    import atexit, sys, time
    from services.common.runner import run_service, wait_forever
    from services.common.settings import ServiceSettings

    def main(settings, bus):
        atexit.register(lambda: (time.sleep(30), print("teardown ran", flush=True)))
        print("serving", flush=True)
        wait_forever()

    sys.exit(run_service("slowexit", ServiceSettings, main, ["--no-multicast-scouting"]))
""")


@pytest.mark.timeout(60)
def test_sigterm_exits_0_without_waiting_for_the_interpreter_teardown() -> None:
    proc = subprocess.Popen([sys.executable, "-c", SERVICE], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        while not lines or lines[-1].strip() != "serving":  # its log lines come first
            lines.append(proc.stdout.readline())
            assert lines[-1], "the service ended before serving: " + "".join(lines)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(10.0)
        except subprocess.TimeoutExpired:
            pytest.fail("the service waited for its teardown after SIGTERM")
        took = time.monotonic() - t0
        out = "".join(lines) + proc.stdout.read()
        assert code == 0, out
        assert took < 2.0, f"{took:.2f} s from SIGTERM to exit"
        assert "slowexit stopping on SIGTERM" in out and "teardown ran" not in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)


@pytest.mark.timeout(60)
def test_a_service_that_returns_by_itself_still_tears_down() -> None:
    """Only a stop by a signal skips the teardown: a main that returns exits the ordinary way."""
    script = SERVICE.replace("time.sleep(30)", "time.sleep(0)").replace("wait_forever()", "return")
    out = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert "teardown ran" in out.stdout
