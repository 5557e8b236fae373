"""`pf up --worldmodel-replicas N` and compose's ``deploy.replicas``: several world-model processes, one key.

The last test runs a real `pf up` (ground-truth particles, planner on) with two replicas and the planner
splitting its batches over them (``PF_ROLLOUT_CHUNKS=2``, so addressed queries cross the router's access
control), plans towards a box pose, SIGKILLs one replica while planning and checks that the planner went
on without a failed plan and that the supervisor's restarted replica serves again.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import threading

import httpx
import psutil
import pytest
import yaml

from services.common import keys
from services.common.bus import Bus
from services.common.messages import Stats
from services.common.settings import ServiceSettings
from services.launcher.supervisor import ProcessSpec
from services.launcher.system import SystemOptions
from services.launcher.up import system_specs, wait_ready
from tests.conftest import REPO, free_port, pf_command, wait_until
from tests.launcher.up_helpers import api_headers, start_up, stop_up


def test_pf_up_help_names_the_replicas_flag_and_refuses_zero():
    out = subprocess.run(pf_command("up", "--help"), capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 0 and "--worldmodel-replicas N" in out.stdout
    bad = subprocess.run(pf_command("up", "--worldmodel-replicas", "0"), capture_output=True, text=True, cwd=REPO,
                         timeout=60)
    assert bad.returncode == 2 and "must be at least 1" in bad.stderr
    with pytest.raises(ValueError, match="worldmodel_replicas"):
        SystemOptions(worldmodel_replicas=0)


def test_n_replicas_are_n_processes_each_its_own_instance_and_token():
    endpoint = "tcp/127.0.0.1:7447"
    one = {s.name: s for s in system_specs(SystemOptions(), endpoint)}
    assert "worldmodel" in one and one["worldmodel"].ready == "pf/alive/worldmodel/*"
    assert "--rollout-chunks" not in one["planner"].argv and "--instance" not in one["worldmodel"].argv
    three = {s.name: s for s in system_specs(SystemOptions(worldmodel_replicas=3), endpoint)}
    names = [n for n in three if n.startswith("worldmodel")]
    assert names == ["worldmodel-1", "worldmodel-2", "worldmodel-3"]
    instances = [three[n].argv[three[n].argv.index("--instance") + 1] for n in names]
    assert len(set(instances)) == 3
    assert [three[n].ready for n in names] == [keys.alive("worldmodel", i) for i in instances]
    for n in names:  # the same command as a single world model, plus its instance
        argv = three[n].argv
        i = argv.index("--instance")
        assert argv[:i] + argv[i + 2:] == one["worldmodel"].argv
    assert three["planner"].argv == one["planner"].argv  # it fails over; it splits batches only when asked


def test_wait_ready_waits_for_each_replicas_own_token(endpoint):
    settings = ServiceSettings(listen=[endpoint], multicast_scouting=False)
    client = ServiceSettings(connect=[endpoint], multicast_scouting=False)
    with Bus.open(settings, "worldmodel", "host-worldmodel10"), Bus.open(client, "test", "launcher") as bus:
        ten = keys.alive("worldmodel", "host-worldmodel10")
        assert wait_until(lambda: ten in bus.alive(), 10)
        said: list[str] = []
        # the token of replica 10 is not replica 1's, though one key starts with the other
        one = keys.alive("worldmodel", "host-worldmodel1")
        assert not wait_ready(bus, [ProcessSpec("worldmodel-1", ["true"], ready=one)], timeout=1.0,
                              progress=said.append)
        assert said == ["not ready after 1 s: worldmodel-1"]
        assert wait_ready(bus, [ProcessSpec("worldmodel-10", ["true"], ready=ten)], timeout=5.0, progress=said.append)


def test_compose_replicates_the_world_model_from_an_environment_variable():
    compose = yaml.safe_load((REPO / "deploy" / "docker-compose.yml").read_text())
    wm = compose["services"]["worldmodel"]
    assert wm["deploy"]["replicas"] == "${PF_WORLDMODEL_REPLICAS:-1}"
    assert SystemOptions().worldmodel_replicas == 1  # the variable's default is pf up's
    # each replica its own instance: the default <hostname>-<pid>, and Docker gives every container its own
    # hostname unless one is set; nothing a replica would share may be pinned either
    assert not {"hostname", "container_name", "ports"} & set(wm), sorted(wm)
    assert "PF_INSTANCE" not in wm.get("environment", {})
    assert "--instance" not in wm["command"]  # (that the command is pf up's: test_deploy.py)


@pytest.mark.skipif(shutil.which("docker") is None, reason="no docker CLI")
@pytest.mark.parametrize("env, replicas", [({}, 1), ({"PF_WORLDMODEL_REPLICAS": "3"}, 3)])
def test_docker_compose_resolves_the_replica_count(env, replicas):
    plugin = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True, timeout=60)
    if plugin.returncode != 0:  # a docker CLI without the Compose v2 plugin (Debian bookworm's, or a static one)
        pytest.skip(f"no docker compose plugin: {(plugin.stderr or plugin.stdout).strip()[:200]}")
    out = subprocess.run(["docker", "compose", "-f", "deploy/docker-compose.yml", "config", "--format", "json"],
                         capture_output=True, text=True, cwd=REPO, timeout=60,
                         env={**{k: v for k, v in os.environ.items() if k != "PF_WORLDMODEL_REPLICAS"},
                              "PF_API_TOKEN": "x", **env})
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["services"]["worldmodel"]["deploy"]["replicas"] == replicas


# --- a real pf up with two replicas -------------------------------------------------------------


def stats_of(bus: Bus, service: str) -> list[Stats]:
    """Every instance's Stats (the key of each service's own rule: the router refuses a query on pf/stats/**
    towards a service that may only serve pf/stats/<service>/*)."""
    key = keys.service_stats(service, "x").rsplit("/", 1)[0] + "/*"
    return [s for s in bus.query_all(key, None, Stats, timeout=5.0) if isinstance(s, Stats)]


def planner_stats(bus: Bus) -> Stats:
    (stats,) = stats_of(bus, "planner")
    return stats


def replica_zids(bus: Bus) -> dict[str, str]:
    """instance -> Zenoh id of every world model up."""
    return {s.instance: s.info["zid"] for s in stats_of(bus, "worldmodel")}


def served_by(stats: Stats) -> dict[str, int]:
    return {k.removeprefix("served."): v for k, v in stats.counters.items() if k.startswith("served.")}


@pytest.mark.timeout(500)
def test_pf_up_with_two_replicas_spreads_and_plans_through_a_killed_replica(tmp_path, monkeypatch):
    monkeypatch.setenv("PF_ROLLOUT_CHUNKS", "2")  # the planner's setting, from the environment pf up passes on
    port = free_port()
    creds = tmp_path / "credentials"
    proc, lines = start_up(creds, "--truth-particles", "--worldmodel-replicas", "2", planner=True, api_port=port,
                           timeout=300)
    drain = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)  # a full pipe would block it
    drain.start()
    url = f"http://127.0.0.1:{port}/"
    try:
        text = "".join(lines)
        assert "ready: worldmodel-1" in text and "ready: worldmodel-2" in text
        endpoint = re.search(r"bus: (tcp/127\.0\.0\.1:\d+)", text).group(1)
        settings = ServiceSettings(mode="client", connect=[endpoint], credentials=str(creds), identity="operator")
        with Bus.open(settings, "test") as bus:
            zids = replica_zids(bus)
            assert len(zids) == 2 and len(set(zids.values())) == 2
            reply = httpx.post(url + "goal", json={"object_id": 1, "pose": [0.5, 0.05, 0.6], "start": True}, timeout=10,
                               headers=api_headers(creds))
            assert reply.status_code == 200, reply.text
            # both replicas serve the planner's batches (it spreads each over the two)
            assert wait_until(lambda: {z[:8] for z in zids.values()} <= set(served_by(planner_stats(bus))), 120,
                              poll=0.5), (planner_stats(bus).counters, "".join(lines[-30:]))
            status = httpx.get(url + "status", timeout=5).json()
            assert status["state"] == "planning", status
            victim = next(p for p in psutil.Process(proc.pid).children(recursive=True)
                          if "worldmodel" in p.cmdline() and "--instance" in p.cmdline())
            victim_instance = victim.cmdline()[victim.cmdline().index("--instance") + 1]
            before = status["iteration"]
            holds_before = status["counters"].get("hold_model", 0)
            victim.send_signal(signal.SIGKILL)
            # planning goes on on the other replica, without a failed rollout (no hold for the model)
            assert wait_until(lambda: httpx.get(url + "status", timeout=5).json()["iteration"] >= before + 5, 120,
                              poll=0.5), httpx.get(url + "status", timeout=5).json()
            status = httpx.get(url + "status", timeout=5).json()
            assert status["state"] in ("planning", "reached"), status
            assert status["counters"].get("hold_model", 0) == holds_before, status["counters"]
            # the supervisor restarts it (a new session, a new Zenoh id) and the planner finds it again
            assert wait_until(lambda: len(replica_zids(bus)) == 2 and replica_zids(bus)[victim_instance]
                              != zids[victim_instance], 90, poll=0.5), "".join(lines[-30:])
            reborn = replica_zids(bus)[victim_instance][:8]
            if status["state"] == "planning":
                assert wait_until(lambda: reborn in served_by(planner_stats(bus)), 60, poll=0.5), \
                    planner_stats(bus).counters
        assert any(re.search(r"worldmodel-\d .*crashed with code -9; restarting", line) for line in lines)
    finally:
        stop_up(proc)
    assert proc.returncode == 0, "".join(lines[-30:])
