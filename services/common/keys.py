"""Every Zenoh key expression of the system (SPEC section 3), in one place.

Services import builders and patterns from here; no key string is spelled out in service code.
Each variable chunk (`scene`, `cam`, `arm`, `model`, `service`, `instance`) is one chunk of
`[A-Za-z0-9_-]`; a builder rejects anything else with `InvalidKey`, so a stray `/`, `*` or `$`
can never widen a subscription or a query. A deployment may prefix every key with Zenoh's
`namespace` setting (see `services.common.settings`); nothing here hard-codes a prefix.
"""

from __future__ import annotations

import re

ROOT = "pf"
_CHUNK = re.compile(r"[A-Za-z0-9_-]+")


class InvalidKey(ValueError):
    """A key chunk that is not a single `[A-Za-z0-9_-]+` chunk."""


def chunk(value: str, what: str = "chunk") -> str:
    """Validate one variable chunk of a key expression and return it."""
    if not isinstance(value, str) or not _CHUNK.fullmatch(value):
        raise InvalidKey(f"{what} must be one chunk of [A-Za-z0-9_-], got {value!r}")
    return value


def _key(*parts: str) -> str:
    return "/".join((ROOT, *parts))


# --- camera ---------------------------------------------------------------------------------
def camera_stereo(cam: str) -> str:
    """`pf/camera/<cam>/stereo`: StereoFrame, pub/sub."""
    return _key("camera", chunk(cam, "cam"), "stereo")


CAMERA_ALL = _key("camera", "*", "stereo")


# --- particles ------------------------------------------------------------------------------
def particles(scene: str) -> str:
    """`pf/particles/<scene>`: ParticleSnapshot, pub/sub + queryable (latest)."""
    return _key("particles", chunk(scene, "scene"))


def particles_truth(scene: str) -> str:
    """`pf/particles/<scene>_truth`: the simulator's ground truth (source "sim-truth"), always
    published beside what perception publishes on `particles(scene)`; for evaluation only."""
    return particles(f"{chunk(scene, 'scene')}_truth")


PARTICLES_ALL = _key("particles", "**")
#: one chunk below `pf/particles`: every scene's snapshots (and their `_truth` twins)
PARTICLES_ANY = _key("particles", "*")
#: every scene's ground truth (`particles_truth`)
PARTICLES_TRUTH_ALL = _key("particles", "$*_truth")


# --- world model ----------------------------------------------------------------------------
def worldmodel_rollout(model: str) -> str:
    """`pf/worldmodel/<model>/rollout`: RolloutRequest -> RolloutReply, queryable."""
    return _key("worldmodel", chunk(model, "model"), "rollout")


def worldmodel_info(model: str) -> str:
    """`pf/worldmodel/<model>/info`: ModelCard, queryable."""
    return _key("worldmodel", chunk(model, "model"), "info")


WORLDMODEL_INFO_ALL = _key("worldmodel", "*", "info")
WORLDMODEL_ROLLOUT_ALL = _key("worldmodel", "*", "rollout")


# --- planner --------------------------------------------------------------------------------
def planner_goal(scene: str) -> str:
    """`pf/planner/<scene>/goal`: Goal, pub/sub."""
    return _key("planner", chunk(scene, "scene"), "goal")


PLANNER_GOAL_ALL = _key("planner", "*", "goal")


def planner_plan(scene: str) -> str:
    """`pf/planner/<scene>/plan`: Plan, pub/sub."""
    return _key("planner", chunk(scene, "scene"), "plan")


PLANNER_PLAN_ALL = _key("planner", "*", "plan")


# --- robot ----------------------------------------------------------------------------------
def robot_state(arm: str) -> str:
    """`pf/robot/<arm>/state`: RobotState, pub/sub at 10 Hz or more."""
    return _key("robot", chunk(arm, "arm"), "state")


def robot_command(arm: str) -> str:
    """`pf/robot/<arm>/command`: RobotCommand -> CommandAck, queryable."""
    return _key("robot", chunk(arm, "arm"), "command")


def robot_estop(arm: str) -> str:
    """`pf/robot/<arm>/estop`: empty payload, pub/sub; the bridge stops the arm at once."""
    return _key("robot", chunk(arm, "arm"), "estop")


def robot_release(arm: str) -> str:
    """`pf/robot/<arm>/release`: empty -> CommandAck, queryable; the bridge lifts a latched e-stop
    (the access control lets only an operator ask)."""
    return _key("robot", chunk(arm, "arm"), "release")


ROBOT_STATE_ALL = _key("robot", "*", "state")
ROBOT_ESTOP_ALL = _key("robot", "*", "estop")
ROBOT_COMMAND_ALL = _key("robot", "*", "command")
ROBOT_RELEASE_ALL = _key("robot", "*", "release")


# --- simulator ------------------------------------------------------------------------------
def sim_control(scene: str) -> str:
    """`pf/sim/<scene>/control`: SimControl -> SimStatus, queryable."""
    return _key("sim", chunk(scene, "scene"), "control")


def sim_robot(scene: str, arm: str) -> str:
    """`pf/sim/<scene>/robot/<arm>`: RobotCommand (or empty) -> RobotState, queryable."""
    return _key("sim", chunk(scene, "scene"), "robot", chunk(arm, "arm"))


SIM_CONTROL_ALL = _key("sim", "*", "control")
SIM_ROBOT_ALL = _key("sim", "*", "robot", "*")


def sim_robot_any_scene(arm: str) -> str:
    """`pf/sim/*/robot/<arm>`: the simulated arm ``arm`` in any scene (its bridge's access rule)."""
    return _key("sim", "*", "robot", chunk(arm, "arm"))


# --- service bookkeeping --------------------------------------------------------------------
def service_stats(service: str, instance: str) -> str:
    """`pf/stats/<service>/<instance>`: Stats, pub/sub + queryable (counters and timings)."""
    return _key("stats", chunk(service, "service"), chunk(instance, "instance"))


STATS_ALL = _key("stats", "**")


def stats_of(service: str) -> str:
    """`pf/stats/<service>/*`: every instance's stats of ``service``."""
    return _key("stats", chunk(service, "service"), "*")


def alive(service: str, instance: str) -> str:
    """`pf/alive/<service>/<instance>`: liveliness token of every running service."""
    return _key("alive", chunk(service, "service"), chunk(instance, "instance"))


ALIVE_ALL = _key("alive", "**")


def alive_of(service: str) -> str:
    """`pf/alive/<service>/*`: the liveliness tokens of every instance of ``service``."""
    return _key("alive", chunk(service, "service"), "*")


#: everything of the system (what `pf record` records by default)
ALL = _key("**")


# --- ROS 2, through zenoh-bridge-ros2dds ------------------------------------------------------
#: where ROS 2 traffic goes on the bus, apart from pf's own msgpack keys: the namespace a bridge runs
#: with (`zenoh-bridge-ros2dds -n /ros`) to show `ros/<topic>` as the ROS topic `/<topic>`
ROS_NAMESPACE = "ros"
_ROS_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*")


def ros_key(topic: str, namespace: str = ROS_NAMESPACE) -> str:
    """The key zenoh-bridge-ros2dds routes the ROS 2 topic ``topic`` on, the bridge run with ``namespace``:
    `/a/b` -> `<namespace>/a/b` (`a/b` with no namespace; the bridge adds its namespace to every topic it
    routes, absolute ones too).

    Raises:
        InvalidKey: ``topic`` is not an absolute ROS 2 topic name (`/` then tokens of letters, digits and
            `_`, each starting with a letter), ``namespace`` not such tokens (a leading `/` is dropped, as
            in the bridge's `-n /ros`), or the key falls under `pf/**`: every payload there is a pf
            msgpack message (SPEC section 4), and the tools subscribed to `pf/particles/**` would get
            CDR bytes where they decode snapshots.
    """
    if not (isinstance(topic, str) and topic.startswith("/") and _ROS_NAME.fullmatch(topic[1:])):
        raise InvalidKey(f"a ROS 2 topic is absolute, like /pf/particles (tokens of letters, digits and _, "
                         f"each starting with a letter), got {topic!r}")
    ns = namespace.strip("/") if isinstance(namespace, str) else namespace
    if ns and not _ROS_NAME.fullmatch(ns):
        raise InvalidKey(f"a ROS 2 namespace is tokens of letters, digits and _ (like ros or /ros), got {namespace!r}")
    key = f"{ns}/{topic[1:]}" if ns else topic[1:]
    if key == ROOT or key.startswith(ROOT + "/"):
        raise InvalidKey(f"the ROS 2 topic {topic!r} with namespace {namespace!r} maps to the key {key!r}, inside "
                         f"{ROOT}/**, where every payload is a pf message; give the namespace the bridge runs with "
                         f"(default {ROS_NAMESPACE!r}: `zenoh-bridge-ros2dds -n /{ROS_NAMESPACE}`) or a topic outside /{ROOT}")
    return key
