"""A real `pf up` for the launcher tests: started, waited on until "system up", stopped with SIGINT."""

from __future__ import annotations

import signal
import subprocess
import time

from tests.conftest import REPO, free_port, pf_command


def start_up(creds, *extra: str, planner: bool = False, api_port: int | None = None,
             timeout: float = 150.0) -> tuple[subprocess.Popen, list[str]]:
    """`pf up --task box_pushing --credentials CREDS EXTRA...` (with ``--no-planner`` unless
    ``planner``) until it prints "system up".

    Returns (the process, the lines it printed so far); AssertionError with its last lines otherwise.
    """
    args = ["up", "--task", "box_pushing", *([] if planner else ["--no-planner"]), "--credentials", str(creds),
            "--api-port", str(api_port or free_port()), "--ready-timeout", "120", *extra]
    proc = subprocess.Popen(pf_command(*args), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if "system up" in line:
            return proc, lines
    stop_up(proc)
    raise AssertionError("".join(lines[-40:]))


def stop_up(proc: subprocess.Popen) -> None:
    """SIGINT, as Ctrl-C; SIGKILL after 30 s."""
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()


def api_headers(creds) -> dict[str, str]:
    """The planner API's token header of the `pf up` with credentials folder ``creds`` (the token file it
    writes beside the folder)."""
    from services.common.endpoint import read_api_token

    return {"Authorization": f"Bearer {read_api_token(creds)}"}
