"""`pf bus endpoint` and docs/examples/watch_particles.py: another tool finds the bus of a running
`pf up` and watches its particles as the read-only viewer (real processes: `pf up`, the example)."""

from __future__ import annotations

import os
import re
import subprocess
import sys

from services.common.endpoint import endpoint_file
from tests.conftest import REPO, pf_command
from tests.launcher.up_helpers import start_up, stop_up

EXAMPLE = REPO / "docs" / "examples" / "watch_particles.py"


def test_a_script_finds_the_bus_and_the_example_watches_the_particles(tmp_path):
    creds = tmp_path / "credentials"
    ask = pf_command("bus", "endpoint", "--credentials", str(creds))
    before = subprocess.run(ask, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert before.returncode == 1 and "no `pf up` runs" in before.stderr, before
    proc, lines = start_up(creds, "--truth-particles")
    try:
        printed = next((m for x in lines if (m := re.match(r"bus: (tcp/127\.0\.0\.1:\d+) ", x))), None)
        assert printed, "".join(lines)
        got = subprocess.run(ask, cwd=REPO, capture_output=True, text=True, timeout=60)
        assert got.returncode == 0 and got.stdout == printed.group(1) + "\n", got
        assert endpoint_file(creds) == tmp_path / "endpoint"
        # the example as a user runs it: the endpoint from the file `pf up` keeps, the viewer's login
        watch = subprocess.run([sys.executable, str(EXAMPLE), "--credentials", str(creds), "--count", "3"],
                               cwd=REPO, capture_output=True, text=True, timeout=90)
        assert watch.returncode == 0, watch.stdout + watch.stderr
        snaps = [x for x in watch.stdout.splitlines() if x.startswith("seq")]
        assert len(snaps) == 3, watch.stdout
        assert all("sim-truth" in x and "box (rigid)" in x for x in snaps), watch.stdout
    finally:
        stop_up(proc)
    assert not endpoint_file(creds).exists()  # removed when `pf up` stops
    after = subprocess.run(ask, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert after.returncode == 1 and "no `pf up` runs" in after.stderr, after


def readme_tool_snippet() -> str:
    """The "Adding your own tool" code block of docs/security.md (the README links it), as a user copies it."""
    text = (REPO / "docs" / "security.md").read_text()
    start = text.index("**Adding your own tool**")
    block = text[text.index("```python\n", start) + len("```python\n"):]
    block = block[:block.index("```")]
    return "\n".join(line[2:] if line.startswith("  ") else line for line in block.splitlines()) + "\n"


def test_the_readme_snippet_runs_as_written_against_a_live_pf_up(tmp_path):
    creds = REPO / ".pf" / "credentials"  # the snippet's own path: `pf up`'s default folder
    proc, _ = start_up(creds, "--truth-particles")
    try:
        script = tmp_path / "mytool.py"
        script.write_text(readme_tool_snippet())
        run = subprocess.run([sys.executable, str(script)], cwd=REPO, capture_output=True, text=True, timeout=120,
                             env={**os.environ, "PYTHONPATH": str(REPO)})
        assert run.returncode == 0, run.stdout + run.stderr
        lines = [x for x in run.stdout.splitlines() if x.startswith("pf/particles/demo ")]
        assert len(lines) == 3, run.stdout + run.stderr
    finally:
        stop_up(proc)
