"""`pf bus alive SERVICE`, the health check of a container: a real process against a real session
that does (or does not) hold the service's liveliness token."""

from __future__ import annotations

import subprocess
import time

from services.common.bus import Bus
from tests.conftest import REPO, peer_settings, pf_command


def alive(endpoint: str, service: str, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(pf_command("bus", "alive", service, "--connect", endpoint, *extra), cwd=REPO,
                          capture_output=True, text=True, timeout=60)


def test_a_service_with_its_token_is_healthy_and_one_without_is_not(endpoint):
    with Bus.open(peer_settings(listen=endpoint), "sim", "unit-test"):
        found = alive(endpoint, "sim")
        assert found.returncode == 0 and "pf/alive/sim/unit-test" in found.stdout, found.stderr
        started = time.monotonic()
        missing = alive(endpoint, "planner", "--wait", "1")
        assert missing.returncode == 1 and "no pf/alive/planner/*" in missing.stderr
        assert time.monotonic() - started < 20


def test_an_unreachable_bus_is_unhealthy(endpoint):
    gone = alive(endpoint, "sim", "--wait", "0.5", "--mode", "client", "--router-timeout", "1")
    assert gone.returncode == 1 and "pf bus alive" in gone.stderr


def test_this_host_finds_only_a_token_of_a_process_on_this_host(endpoint):
    """Compose's health check of a replicated service asks for its own container's token: default
    instances are <host>-<pid>, so --this-host looks for <host>-* and not another host's replica."""
    from services.common.bus import default_instance

    host = default_instance().rsplit("-", 1)[0]
    with Bus.open(peer_settings(listen=endpoint), "worldmodel", "elsewhere-41"):
        other = alive(endpoint, "worldmodel", "--this-host", "--wait", "1")
        assert other.returncode == 1 and f"no pf/alive/worldmodel/{host}-$*" in other.stderr, other.stderr
        assert alive(endpoint, "worldmodel", "--wait", "1").returncode == 0  # any replica's token
        with Bus.open(peer_settings(connect=endpoint), "worldmodel", f"{host}-7"):
            own = alive(endpoint, "worldmodel", "--this-host")
            assert own.returncode == 0 and f"pf/alive/worldmodel/{host}-7" in own.stdout, own.stderr
            assert "elsewhere-41" not in own.stdout
