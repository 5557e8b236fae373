"""Who may do what on the bus: login identities, their credentials and the router's access control.

Every shipped configuration (`pf up`, `deploy/docker-compose.yml`) runs one Zenoh router that
is the only listener; every service is a client of it, logs in with Zenoh's user/password
authentication (a challenge over a nonce: the password does not cross the wire) and the router
filters each message by the sender's and the receiver's login name (over ``tls/``, the login name
and the common name of the client's certificate, which must agree: ``subjects``). Nothing is
allowed unless a rule below allows it (``default_permission: deny``).

Identities (SPEC section 7) and what each may do (``capabilities``; scene and model chunks are ``*``):

=============  ==============================================================================
sim            publish camera frames and ground truth (``pf/particles/*_truth``), serve the
               simulator's control and its arms (``pf/sim/*/robot/*``); with
               ``sim_publishes_particles`` also publish and serve ``pf/particles/*``
perception     receive camera frames and robot state (the tool points), publish and serve
               ``pf/particles/*``
worldmodel     serve rollouts and model cards
planner        receive particles, goals and robot state; publish plans and goals; query the
               world model and ``pf/robot/*/command``
bridge-<arm>   serve ``pf/robot/<arm>/command`` and ``pf/robot/<arm>/release``, publish its
               state, receive its e-stops, query ``pf/sim/*/robot/<arm>`` (the simulated arm);
               one login per arm of ``ARMS``
operator       what a viewer may, plus send goals, query commands, release an e-stop,
               control the simulator, query the world model (`pf demo`, the launcher, a person)
viewer         read-only tools: receive particles, camera frames, robot state, plans, goals,
               stats; query particles, model cards and stats
=============  ==============================================================================

A system run with `--ros-topic` (``keys.ros_key``: ROS 2 point clouds for zenoh-bridge-ros2dds) adds one
key outside ``pf/``: the identity that publishes ``pf/particles/<scene>`` may publish there, ``viewer`` and
``operator`` (the bridge logs in as viewer) may subscribe; nobody else may do anything there.

Every identity may publish an e-stop (``pf/robot/*/estop``, like a physical button) and ask which
services are alive; each service publishes and serves its own ``pf/stats/<service>/*`` and declares
liveliness tokens only under its own ``pf/alive/<service>/*``, a bridge only its arm's
``pf/alive/robot_bridge/<arm>`` (``LIVELINESS``): the router drops a token another identity
declares there, so a ``viewer`` cannot make `pf bus alive perception` (a health check, depends_on,
replica discovery) believe in a perception that does not run (issue 40). ``operator`` and
``viewer`` declare none (a tool's own token stays in its session).

The credentials folder (``write_credentials``, `pf credentials`):

- ``<identity>.secret``: the line ``identity:password`` (mode 0600), all a service needs;
- ``router/passwords.txt``: every identity's line (the router's dictionary, mode 0600);
- ``router/acl.json5``: the ``access_control`` block of ``access_control()``;
- ``router/zenohd.json5``: a complete zenohd configuration using both (for Docker), listening on
  ``tcp/`` and, with mutual TLS, on ``tls/`` (``ROUTER_LISTEN_TLS``);
- ``tls/``: the bus's CA and one certificate per identity, ``router/tls/`` the router's
  (`services.common.tls`: TLS across hosts).
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

from services.common import keys
from services.common.roster import SERVICES

#: the arms a credentials folder has a bridge login for (``bridge-<arm>``): every task's arms
ARMS = ("left", "right")
#: login names, in the order `pf credentials` lists them
IDENTITIES = (*(i for s in SERVICES.values() for i in dict.fromkeys(s.identity_for(arm) for arm in ARMS)),
              "operator", "viewer")

#: the identity each service logs in as when its settings name none (the bridge: ``bridge-<arm>``;
#: any other program: operator), from the table of services (``services.common.roster``)
SERVICE_IDENTITY = {s.name: s.identity for s in SERVICES.values() if "{arm}" not in s.identity}

#: the stats key chunk each identity publishes under (``pf/stats/<service>/<instance>``)
_STATS_SERVICE = {s.identity_for(arm): s.name for s in SERVICES.values() for arm in ARMS}

#: the liveliness tokens each identity may declare: its service's ``pf/alive/<service>/*``; a bridge only
#: its arm's, ``pf/alive/robot_bridge/<arm>`` (a bridge's instance is its arm), so the left arm's bridge
#: cannot pass for the right one's
LIVELINESS = {"sim": keys.alive_of("sim"), "perception": keys.alive_of("perception"),
              "worldmodel": keys.alive_of("worldmodel"), "planner": keys.alive_of("planner"),
              **{f"bridge-{arm}": keys.alive("robot_bridge", arm) for arm in ARMS}}

#: the key patterns the rules name (``services.common.keys``: no key is spelled here)
PARTICLES = keys.PARTICLES_ANY
#: what readers may subscribe to: also the wildcard a tool uses (``pf/particles/**``)
PARTICLES_READ = keys.PARTICLES_ALL
TRUTH = keys.PARTICLES_TRUTH_ALL
CAMERA = keys.CAMERA_ALL
ROBOT_COMMAND = keys.ROBOT_COMMAND_ALL
ROBOT_RELEASE = keys.ROBOT_RELEASE_ALL
ROBOT_STATE = keys.ROBOT_STATE_ALL
ROBOT_ESTOP = keys.ROBOT_ESTOP_ALL
SIM_CONTROL = keys.SIM_CONTROL_ALL
SIM_ROBOT = keys.SIM_ROBOT_ALL
ROLLOUT = keys.WORLDMODEL_ROLLOUT_ALL
MODEL_INFO = keys.WORLDMODEL_INFO_ALL
GOAL = keys.PLANNER_GOAL_ALL
PLAN = keys.PLANNER_PLAN_ALL
STATS = keys.STATS_ALL
ALIVE = keys.ALIVE_ALL

#: how each verb of ``CAPABILITIES`` maps to Zenoh messages the router lets in from the identity
#: (ingress) and out to it (egress). Declarations of interest (subscribers, queryables) go out to
#: everyone on ``pf/**``: without them a publisher or querier sees no match and sends nothing,
#: and a declaration carries no data.
_VERBS = {
    "pub": (("put", "delete"), ("declare_subscriber",)),
    "sub": (("declare_subscriber",), ("put", "delete")),
    "query": (("query",), ("reply", "declare_queryable")),
    "serve": (("declare_queryable", "reply"), ("query",)),
}


def capabilities(sim_publishes_particles: bool = False, ros_key: str = "") -> dict[str, dict[str, tuple[str, ...]]]:
    """identity -> verb (pub, sub, query, serve) -> key expressions (see the module doc). With ``ros_key``
    (a system run with `--ros-topic`, ``keys.ros_key``): the identity that publishes ``pf/particles/<scene>``
    (perception; the simulator with ``sim_publishes_particles``) may publish there too, and the viewer and
    the operator (zenoh-bridge-ros2dds logs in as viewer) may subscribe."""
    ros_read = (ros_key,) if ros_key else ()
    viewer_reads = (PARTICLES_READ, CAMERA, ROBOT_STATE, PLAN, GOAL, STATS, ROBOT_ESTOP, *ros_read)
    sim_particles = (TRUTH, PARTICLES) if sim_publishes_particles else (TRUTH,)
    caps = {
        "sim": {"pub": (CAMERA, *sim_particles), "serve": (SIM_CONTROL, SIM_ROBOT, *sim_particles)},
        # robot state: perception places each arm's tool points from it
        "perception": {"sub": (CAMERA, ROBOT_STATE), "pub": (PARTICLES,), "serve": (PARTICLES,)},
        "worldmodel": {"serve": (ROLLOUT, MODEL_INFO)},
        "planner": {"sub": (PARTICLES_READ, GOAL, ROBOT_STATE), "pub": (PLAN, GOAL),
                    "query": (ROLLOUT, MODEL_INFO, ROBOT_COMMAND)},
        **{f"bridge-{arm}": {"serve": (keys.robot_command(arm), keys.robot_release(arm)),
                             "pub": (keys.robot_state(arm),), "sub": (keys.robot_estop(arm),),
                             "query": (keys.sim_robot_any_scene(arm),)} for arm in ARMS},
        "operator": {"sub": viewer_reads, "pub": (GOAL,),
                     "query": (ROBOT_COMMAND, ROBOT_RELEASE, SIM_CONTROL, ROLLOUT, MODEL_INFO, PARTICLES, STATS)},
        "viewer": {"sub": viewer_reads, "query": (PARTICLES, MODEL_INFO, STATS)},
    }
    if ros_key:
        publisher = caps["sim" if sim_publishes_particles else "perception"]
        publisher["pub"] = (*publisher["pub"], ros_key)
    for identity, verbs in caps.items():
        verbs["pub"] = (*verbs.get("pub", ()), ROBOT_ESTOP)
        if identity in _STATS_SERVICE:
            own = keys.stats_of(_STATS_SERVICE[identity])
            verbs["pub"] = (*verbs["pub"], own)
            verbs["serve"] = (*verbs.get("serve", ()), own)
    return caps


def readable(identity: str, wanted: list[str]) -> tuple[list[str], list[str]]:
    """The subscriptions of ``wanted`` key expressions the router lets ``identity`` declare, and those it
    would refuse. A subscription broader than a rule (``pf/**`` against ``pf/camera/*/stereo``) is
    refused whole, so each wanted key is narrowed to the rules it includes. A key apart from ``pf/**`` is
    kept as it is: the running system's access control decides (with `--ros-topic`, viewer and operator
    may read its ROS 2 key)."""
    import zenoh

    rules = capabilities(sim_publishes_particles=True).get(identity, {}).get("sub", ())
    allowed: list[str] = []
    refused: list[str] = []
    for key in wanted:
        expr = zenoh.KeyExpr(key)
        if not expr.intersects(zenoh.KeyExpr(keys.ALL)):
            allowed += [key] if key not in allowed else []
            continue
        inside = [key] if any(zenoh.KeyExpr(r).includes(expr) for r in rules) else []
        narrowed = inside or [r for r in rules if expr.includes(zenoh.KeyExpr(r))]
        allowed += [k for k in narrowed if k not in allowed]
        if not narrowed:
            refused.append(key)
    return allowed, refused


def access_control(sim_publishes_particles: bool = False, ros_key: str = "") -> dict:
    """The router's ``access_control`` configuration block (Zenoh 1.x): deny by default, two
    subjects per identity (``subjects``: its login over ``tcp/``, its login with its own certificate
    over ``tls/``), one rule per identity, verb and direction (``ros_key``: see ``capabilities``)."""
    rules: list[dict] = [
        # everyone may ask who is alive and hear the answers; declaring a token is each service's own (below)
        {"id": "liveliness", "permission": "allow", "flows": ["ingress"], "key_exprs": [ALIVE],
         "messages": ["declare_liveliness_subscriber", "liveliness_query"]},
        {"id": "liveliness-out", "permission": "allow", "flows": ["egress"], "key_exprs": [ALIVE],
         "messages": ["liveliness_token", "reply"]},
        {"id": "declarations", "permission": "allow", "flows": ["egress"], "key_exprs": [keys.ALL],
         "messages": ["declare_subscriber", "declare_queryable"]},
    ]
    policies: list[dict] = []
    for identity, verbs in capabilities(sim_publishes_particles, ros_key).items():
        ids = ["liveliness", "liveliness-out", "declarations"]
        if identity in LIVELINESS:
            rules.append({"id": f"{identity}-alive", "permission": "allow", "flows": ["ingress"],
                          "messages": ["liveliness_token"], "key_exprs": [LIVELINESS[identity]]})
            ids.append(f"{identity}-alive")
        for verb, exprs in verbs.items():
            inbound, outbound = _VERBS[verb]
            for flow, messages in (("ingress", inbound), ("egress", outbound)):
                rule_id = f"{identity}-{verb}-{flow}"
                rules.append({"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
                              "key_exprs": sorted(set(exprs))})
                ids.append(rule_id)
        policies.append({"id": identity, "rules": ids, "subjects": [identity, f"{identity}{TLS_SUBJECT}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects(),
            "policies": policies}


#: the suffix of an identity's subject over ``tls/`` (``subjects``)
TLS_SUBJECT = "-tls"


def subjects() -> list[dict]:
    """Who the router takes for each identity: over ``tcp/`` its login name; over ``tls/`` its login name
    *and* the common name of the client certificate it presented (`services.common.tls` issues each
    identity's with its name), so a password used with another identity's certificate matches no subject
    and gets nothing (deny by default). A login over any other link protocol matches none either."""
    return [subject for identity in IDENTITIES for subject in (
        {"id": identity, "usernames": [identity], "link_protocols": ["tcp"]},
        {"id": f"{identity}{TLS_SUBJECT}", "usernames": [identity], "cert_common_names": [identity],
         "link_protocols": ["tls"]})]


def identity_for(service: str, identity: str = "", arm: str = "") -> str:
    """The login name of ``service`` (an explicit ``identity`` wins; a bridge's depends on its
    ``arm``); ValueError if unknown."""
    row = SERVICES.get(service)
    name = identity or (row.identity_for(arm) if row is not None else "operator")
    if name not in IDENTITIES:
        raise ValueError(f"identity must be one of {', '.join(IDENTITIES)}, got {name!r}")
    return name


def read_secret(folder: str | os.PathLike, identity: str) -> tuple[str, str]:
    """(user, password) of ``identity`` from ``folder/<identity>.secret``.

    Raises:
        FileNotFoundError: with how to make the folder.
        ValueError: the file is not one ``identity:password`` line.
    """
    path = Path(folder) / f"{identity}.secret"
    if not path.is_file():
        raise FileNotFoundError(f"no credentials for {identity!r} at {path}; make them with "
                                f"`pf credentials --out {folder}`")
    user, sep, password = path.read_text().strip().partition(":")
    if not sep or user != identity or not password:
        raise ValueError(f"{path} must hold one line '{identity}:<password>'")
    return user, password


def router_files(folder: str | os.PathLike) -> tuple[Path, Path]:
    """(the router's password dictionary, its ACL file) inside a credentials folder."""
    base = Path(folder) / "router"
    return base / "passwords.txt", base / "acl.json5"


def _write_private(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)


def write_acl(path: str | os.PathLike, sim_publishes_particles: bool = False, ros_key: str = "") -> Path:
    """Write ``access_control()`` as JSON5 (plain JSON) to ``path``; returns it."""
    path = Path(path)
    _write_private(path, json.dumps(access_control(sim_publishes_particles, ros_key), indent=1) + "\n")
    return path


#: where the zenohd of `pf credentials` listens with mutual TLS (inside its container), beside ``router_listen``
ROUTER_LISTEN_TLS = "tls/0.0.0.0:7448"
#: where the router folder is mounted in zenohd's container (deploy/docker-compose.yml)
ZENOHD_MOUNT = "/zenoh/credentials"


def write_credentials(folder: str | os.PathLike, sim_publishes_particles: bool = False,
                      rotate: bool = False, router_listen: str = "tcp/0.0.0.0:7447",
                      router_listen_tls: str = ROUTER_LISTEN_TLS, router_names: tuple[str, ...] = ()) -> list[str]:
    """Make (or complete) a credentials folder (see the module doc).

    Existing passwords are kept unless ``rotate``; the router's dictionary, ACL and zenohd
    configuration are rewritten from them every time.

    Args:
        folder: where to write (created with mode 0700).
        sim_publishes_particles: the ACL lets the simulator publish ``pf/particles/*`` (a system
            run with ``--truth-particles``, no perception).
        rotate: new passwords for every identity.
        router_listen: the endpoint of the zenohd configuration (inside its container).
        router_listen_tls: its mutual-TLS endpoint (empty: none), where the certificates could be made.
        router_names: host names and addresses clients reach the router by across hosts, in its
            certificate beside ``tls.ROUTER_NAMES`` (`services.common.tls`).

    Returns:
        the identities whose password was made now.
    """
    from services.common import tls
    from services.common.bus import ACCEPT_PENDING, ACCEPT_TIMEOUT_MS  # the router's handshake limits

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(folder, 0o700)
    made, lines = [], []
    for identity in IDENTITIES:
        path = folder / f"{identity}.secret"
        if rotate or not path.is_file():
            _write_private(path, f"{identity}:{secrets.token_urlsafe(24)}\n")
            made.append(identity)
        lines.append(":".join(read_secret(folder, identity)))
    passwords, acl = router_files(folder)
    _write_private(passwords, "\n".join(lines) + "\n")
    write_acl(acl, sim_publishes_particles)
    has_tls = tls.write_tls(folder, IDENTITIES, router_names, rotate) and bool(router_listen_tls)
    transport: dict = {"auth": {"usrpwd": {"dictionary_file": f"{ZENOHD_MOUNT}/passwords.txt"}},
                       "unicast": {"accept_pending": ACCEPT_PENDING, "accept_timeout": ACCEPT_TIMEOUT_MS}}
    if has_tls:
        transport["link"] = {"tls": tls.zenohd_link(ZENOHD_MOUNT)}
    zenohd = {"mode": "router", "listen": {"endpoints": [router_listen, *([router_listen_tls] if has_tls else [])]},
              "scouting": {"multicast": {"enabled": False}}, "transport": transport,
              "access_control": access_control(sim_publishes_particles)}
    _write_private(passwords.parent / "zenohd.json5",
                   "// zenohd with user/password logins and deny-by-default access control; written by\n"
                   "// `pf credentials` (services/common/security.py). Mount this folder at /zenoh/credentials.\n"
                   + json.dumps(zenohd, indent=1) + "\n")
    return made
