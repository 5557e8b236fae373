"""The supervisor with real subprocesses: prefixed logs, restart with backoff, no orphans."""

from __future__ import annotations

import io
import os
import sys
import time

import pytest

from services.launcher.supervisor import ProcessSpec, Supervisor
from tests.conftest import wait_until

PY = sys.executable


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0); it is gone for our purpose
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_logs_are_prefixed_per_service():
    out = io.StringIO()
    specs = [ProcessSpec("alpha", [PY, "-c", "print('hello from a')"], restart=False),
             ProcessSpec("b", [PY, "-c", "import sys; print('oops', file=sys.stderr)"], restart=False)]
    with Supervisor(specs, out=out, colour=False) as sup:
        assert wait_until(lambda: out.getvalue().count("exited with code 0") == 2, 20)
    text = out.getvalue()
    assert "alpha | hello from a" in text
    assert "b     | oops" in text
    assert "exited with code 0 (not restarted)" in text
    assert sup.restarts() == {"alpha": 0, "b": 0}


def test_crashed_service_is_restarted_with_backoff():
    out = io.StringIO()
    spec = ProcessSpec("crashy", [PY, "-c", "import sys; print('up'); sys.exit(3)"])
    with Supervisor([spec], out=out, colour=False, max_backoff=2.0) as sup:
        assert wait_until(lambda: sup.restarts()["crashy"] >= 2, 30)
        times = [t for t, name, what in sup.events if what.startswith("started")]
    text = out.getvalue()
    assert "crashed with code 3; restarting in 1 s" in text
    assert "crashed with code 3; restarting in 2 s" in text
    assert times[2] - times[1] >= 1.5  # the second wait doubled


def test_stop_leaves_no_orphans():
    # a service that starts a grandchild and ignores SIGTERM: both must be gone after stop()
    code = (
        "import os, signal, subprocess, sys, time\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)'])\n"
        "print('grandchild', child.pid, flush=True)\n"
        "time.sleep(600)\n"
    )
    out = io.StringIO()
    sup = Supervisor([ProcessSpec("stubborn", [PY, "-c", code])], out=out, colour=False)
    sup.start()
    assert wait_until(lambda: "grandchild" in out.getvalue(), 20)
    grandchild = int(out.getvalue().split("grandchild")[1].split()[0])
    pid = sup.pids()["stubborn"]
    t0 = time.monotonic()
    sup.stop(timeout=1.0)
    assert time.monotonic() - t0 < 10
    assert wait_until(lambda: not pid_alive(pid) and not pid_alive(grandchild), 5)
    assert "did not stop within 1 s; killing" in out.getvalue()


def test_names_must_be_unique():
    with pytest.raises(ValueError, match="unique"):
        Supervisor([ProcessSpec("a", ["true"]), ProcessSpec("a", ["true"])])


def test_the_api_token_reaches_only_the_child_whose_spec_gives_it(monkeypatch):
    """Issue 40: `PF_API_TOKEN` in the launcher's environment was in all six processes' environments."""
    monkeypatch.setenv("PF_API_TOKEN", "from-the-shell")
    show = "import os; print('token=' + os.environ.get('PF_API_TOKEN', '-'))"
    out = io.StringIO()
    specs = [ProcessSpec("planner", [PY, "-c", show], restart=False, env={"PF_API_TOKEN": "given"}),
             ProcessSpec("other", [PY, "-c", show], restart=False)]
    with Supervisor(specs, out=out, colour=False):
        assert wait_until(lambda: out.getvalue().count("exited with code 0") == 2, 20)
    assert "planner | token=given" in out.getvalue() and "other   | token=-" in out.getvalue()
