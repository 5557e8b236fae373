"""deploy/: the Compose file is valid against the Compose Specification schema and runs exactly
the commands that `pf up` runs (and the end-to-end tests exercise)."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import pytest
import yaml

from services.cli import build_parser
from services.launcher.system import SystemOptions, service_commands

REPO = Path(__file__).resolve().parents[2]
SCHEMA = REPO / "tests" / "data" / "compose-spec.schema.json"  # compose-spec/compose-spec (see its README)
COMPOSE_FILES = ["docker-compose.yml", "docker-compose.cuda.yml", "docker-compose.rig.yml", "docker-compose.standin.yml",
                 "docker-compose.tls.yml"]


def load(name: str) -> dict:
    return yaml.safe_load((REPO / "deploy" / name).read_text())


@pytest.fixture(scope="module")
def schema() -> jsonschema.Draft7Validator:
    # the file names draft-07 as "https://json-schema.org/draft-07/schema" (no "#"), which jsonschema
    # does not recognise: say which draft rather than let it guess the newest
    return jsonschema.Draft7Validator(json.loads(SCHEMA.read_text()))


@pytest.mark.parametrize("name", COMPOSE_FILES)
def test_compose_files_validate_against_the_spec(schema, name):
    schema.validate(load(name))


def test_schema_rejects_a_broken_file(schema):
    broken = load("docker-compose.yml")
    broken["services"]["sim"]["comand"] = ["pf", "sim"]  # a typo of a key
    broken["services"]["planner"]["restart"] = 3
    with pytest.raises(jsonschema.ValidationError):
        schema.validate(broken)


#: where the compose file's commands may differ from pf up's, flag -> value: the planner's snapshot bound,
#: fitted to a planning step in the containers (deploy/docker-compose.yml says why)
CONTAINER_FLAGS = {"planner": {"--snapshot-max-age": "8.0"}}


def test_every_service_runs_the_command_pf_up_runs():
    from services.launcher.system import default_model

    compose = load("docker-compose.yml")
    services = compose["services"]
    # what `pf up --task box_pushing` runs, with the model it picks when none is named
    expected = service_commands(SystemOptions(task="box_pushing", scene="demo", model=default_model("box_pushing")))
    assert set(services) - {"zenoh"} == set(expected)
    for name, args in expected.items():
        args = list(args)
        for flag, value in CONTAINER_FLAGS.get(name, {}).items():
            assert float(value) >= float(args[args.index(flag) + 1])  # only ever a looser bound than pf up's
            args[args.index(flag) + 1] = value
        assert services[name]["command"] == ["pf", *args], name


def test_the_planner_settings_of_the_compose_file_are_valid():
    """The planner's command makes settings the planner accepts (its checks in __post_init__ included)."""
    from services.common.settings import settings_from_args
    from services.planner.settings import PlannerSettings

    args = build_parser().parse_args(load("docker-compose.yml")["services"]["planner"]["command"][1:])
    settings = settings_from_args(PlannerSettings, args)
    assert settings.loop.snapshot_max_age == 8.0 and settings.loop.settle_time < settings.loop.snapshot_max_age < settings.rollout_timeout
    assert settings.mppi.samples == 32 and settings.mppi.horizon == 5  # the MPPI budget pf up's figures were measured at


def test_every_command_parses_with_the_real_cli():
    parser = build_parser()
    for doc in ("docker-compose.yml", "docker-compose.rig.yml"):
        for name, svc in load(doc)["services"].items():
            if name == "zenoh" or "command" not in svc:
                continue
            assert svc["command"][0] == "pf"
            parser.parse_args(svc["command"][1:])  # SystemExit on an unknown flag


def test_services_are_logged_in_clients_of_a_secured_router(tmp_path):
    from services.common import security
    from services.launcher.system import SERVICE_OF_COMMAND

    compose = load("docker-compose.yml")
    router = compose["services"]["zenoh"]
    assert router["image"].startswith("eclipse/zenoh")
    assert router["ports"] == ["127.0.0.1:7447:7447"]  # loopback only, and no REST plugin
    (mount,) = router["volumes"]
    source, target = mount.split(":")[:2]
    assert source == "../.pf/credentials/router" and router["command"] == ["-c", f"{target}/zenohd.json5"]
    # the configuration `pf credentials` writes there checks logins against the mounted dictionary
    security.write_credentials(tmp_path)
    conf = json.loads((tmp_path / "router" / "zenohd.json5").read_text().split("\n", 2)[2])
    assert conf["transport"]["auth"]["usrpwd"]["dictionary_file"] == f"{target}/passwords.txt"
    assert conf["access_control"]["default_permission"] == "deny" and "plugins" not in conf
    for name, svc in compose["services"].items():
        assert svc.get("init") is True, name
        if name == "zenoh":
            continue
        env = svc["environment"]
        assert env["PF_MODE"] == "client"
        assert json.loads(env["PF_CONNECT"]) == ["tcp/zenoh:7447"]
        cmd = svc["command"]
        arm = cmd[cmd.index("--arm") + 1] if "--arm" in cmd else ""
        identity = security.identity_for(SERVICE_OF_COMMAND[cmd[1]], arm=arm if cmd[1] == "robot-bridge" else "")
        secrets = [v for v in svc["volumes"] if ".secret" in v]
        assert secrets == [f"../.pf/credentials/{identity}.secret:{env['PF_CREDENTIALS']}/{identity}.secret:ro"], name
        mounts = " ".join(svc["volumes"])
        assert "/app/models" in mounts and "/app/data" in mounts
        assert all(p.startswith("127.0.0.1:") for p in svc.get("ports", [])), name
    planner = compose["services"]["planner"]
    assert "readyz" in " ".join(planner["healthcheck"]["test"])
    assert "127.0.0.1:8700:8700" in planner["ports"]
    assert planner["environment"]["PF_API_TOKEN"].startswith("${PF_API_TOKEN")


def test_every_service_is_healthy_by_its_own_token_and_starts_after_what_it_needs():
    """Each service's health check asks for its own liveliness token, logged in as its own identity (the
    one secret in its container); a service starts once what it uses is healthy, not merely started."""
    from services.common import security
    from services.launcher.system import SERVICE_OF_COMMAND

    services = load("docker-compose.yml")["services"]
    parser = build_parser()
    for name, svc in services.items():
        if name == "zenoh":
            continue
        test = svc["healthcheck"]["test"]
        assert test[0] == "CMD", name
        if name == "planner":  # the API the user reaches; its token is declared once that API serves
            assert "8700/readyz" in " ".join(test)
        else:
            args = parser.parse_args(test[2:])
            assert test[1:4] == ["pf", "bus", "alive"] and args.service == SERVICE_OF_COMMAND[svc["command"][1]], name
            assert args.identity == name and name in security.IDENTITIES, name
            # a replicated service checks its own container's token, not any replica's
            assert args.this_host == ("replicas" in svc.get("deploy", {})), name
        for dep, cond in svc["depends_on"].items():
            assert cond["condition"] == ("service_started" if dep == "zenoh" else "service_healthy"), (name, dep)
    assert set(services["planner"]["depends_on"]) == {"zenoh", "worldmodel", "bridge-left", "perception"}
    assert set(services["perception"]["depends_on"]) == {"zenoh", "sim"}


def test_the_image_installs_the_lock_and_the_lock_pins_every_dependency():
    """Two builds install the same versions: every dependency, direct or not, is pinned exactly in
    deploy/requirements.lock, which the image installs before the package (with --no-deps)."""
    import re

    from packaging.requirements import Requirement

    lock = (REPO / "deploy" / "requirements.lock").read_text().splitlines()
    pins = dict(line.split("==") for line in lock if line and not line.startswith("#"))
    assert all(re.fullmatch(r"[A-Za-z0-9_.-]+", n) and re.fullmatch(r"[0-9][0-9A-Za-z.+!-]*", v) for n, v in pins.items())
    norm = {re.sub(r"[-_.]+", "-", n).lower() for n in pins}
    import tomllib

    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    for dep in deps:
        name = re.sub(r"[-_.]+", "-", Requirement(dep).name).lower()
        assert name == "torch" or name in norm, name  # torch: the Dockerfile's TORCH_VERSION, from its index
    assert "torch" not in norm
    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    assert "pip install -r requirements.lock" in dockerfile and "pip install --no-deps ." in dockerfile
    assert dockerfile.index("requirements.lock") < dockerfile.index("pip install --no-deps .")


def test_the_stand_in_router_is_pf_bus_router_with_the_same_logins_and_port(tmp_path):
    """Without the eclipse/zenoh image (deploy/docker-compose.standin.yml): `pf bus router` from the
    project's image, reading the router files `pf credentials` writes, on the port zenohd publishes."""
    from services.common import security

    base, standin = load("docker-compose.yml")["services"]["zenoh"], load("docker-compose.standin.yml")["services"]["zenoh"]
    assert standin["image"] == load("docker-compose.yml")["services"]["sim"]["image"]
    args = build_parser().parse_args(standin["command"][1:])
    assert standin["command"][:3] == ["pf", "bus", "router"] and args.listen == ["tcp/0.0.0.0:7447", "tls/0.0.0.0:7448"]
    assert "ports" not in standin and base["ports"] == ["127.0.0.1:7447:7447"]  # the same published port
    (mount,) = standin["volumes"]
    source, target = mount.split(":")[:2]
    assert source == "../.pf/credentials/router" and target == f"{args.credentials}/router"
    security.write_credentials(tmp_path)
    passwords, acl = security.router_files(tmp_path)
    assert passwords.is_file() and acl.is_file()  # what the router reads under --credentials
    conf = json.loads((tmp_path / "router" / "zenohd.json5").read_text().split("\n", 2)[2])
    assert conf["listen"]["endpoints"] == args.listen  # zenohd's endpoints, TLS included


def test_across_hosts_every_service_reaches_the_router_over_mutual_tls(tmp_path):
    """deploy/docker-compose.tls.yml: each service connects to tls/ with its own identity's certificate folder
    (never the CA's key), and the router's TLS port, which zenohd.json5 listens on with mutual TLS, is published."""
    from services.common import security, tls
    from services.launcher.system import SERVICE_OF_COMMAND

    base, over = load("docker-compose.yml")["services"], load("docker-compose.tls.yml")["services"]
    assert set(over) == set(base)
    assert over["zenoh"]["ports"] == ["7448:7448"]
    security.write_credentials(tmp_path)
    conf = json.loads((tmp_path / "router" / "zenohd.json5").read_text().split("\n", 2)[2])
    port = conf["listen"]["endpoints"][1].rsplit(":", 1)[1]
    assert conf["listen"]["endpoints"][1].startswith("tls/") and port == "7448"
    link = conf["transport"]["link"]["tls"]
    assert link["enable_mtls"] is True and all(v.startswith(security.ZENOHD_MOUNT + "/tls/") for k, v in link.items()
                                               if isinstance(v, str))
    for name, svc in base.items():
        if name == "zenoh":
            continue
        cmd = svc["command"]
        arm = cmd[cmd.index("--arm") + 1] if cmd[1] == "robot-bridge" else ""
        identity = security.identity_for(SERVICE_OF_COMMAND[cmd[1]], arm=arm)
        assert json.loads(over[name]["environment"]["PF_CONNECT"]) == ["tls/${PF_ROUTER_HOST:-zenoh}:7448"], name
        (mount,) = over[name]["volumes"]
        source, target, mode = mount.split(":")
        assert mode == "ro" and source == f"../.pf/credentials/tls/{identity}", name
        assert target == str(tls.tls_folder(svc["environment"]["PF_CREDENTIALS"], identity)), name
        assert tls.has_tls(tmp_path, identity) and not (tmp_path / "tls" / identity / "ca.key").exists()


@pytest.mark.parametrize("script", ["compose-smoke.sh", "base-image.sh", "wheel-index.sh", "docker-host.sh"])
def test_every_deploy_script_explains_itself(script):
    import subprocess

    out = subprocess.run(["bash", str(REPO / "deploy" / script), "--help"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "set -euo" not in out.stdout and len(out.stdout.splitlines()) >= 3, out


def test_the_smoke_check_refuses_a_move_larger_than_its_push():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, str(REPO / "deploy" / "smoke_check.py"), "--token", "t", "--push", "0.01",
                          "--min-move", "0.02"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--min-move <= --push" in out.stderr
