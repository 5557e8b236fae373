"""A killed launcher leaves no orphans: its children stop with it, SIGKILL included."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import psutil

from tests.conftest import REPO, free_port, wait_until

LAUNCHER = textwrap.dedent("""
    import sys, time
    from services.launcher.supervisor import ProcessSpec, Supervisor
    from services.launcher.system import pf_argv
    sup = Supervisor([ProcessSpec("router", pf_argv(["bus", "router", "--listen", sys.argv[1]]))])
    sup.start()
    while True:
        print(sup.pids()["router"], flush=True)
        time.sleep(0.2)
""")


def test_children_stop_when_the_launcher_is_killed():
    proc = subprocess.Popen([sys.executable, "-c", LAUNCHER, f"tcp/127.0.0.1:{free_port()}"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        child = None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and child is None:
            line = proc.stdout.readline().strip()
            if line.isdigit():
                child = int(line)
        assert child is not None
        # the router is up (its Python has run far enough to follow its parent)
        assert wait_until(lambda: any(c.status == psutil.CONN_LISTEN for c in psutil.Process(child).net_connections()),
                          60.0)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        assert wait_until(lambda: not psutil.pid_exists(child) or psutil.Process(child).status() == psutil.STATUS_ZOMBIE,
                          15.0), "the router outlived its launcher"
    finally:
        if proc.poll() is None:
            proc.kill()
