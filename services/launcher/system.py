"""Which processes make up the system for a task, and their command lines.

One function, `service_commands`, decides every service's `pf` command line for a task; the
local launcher (`pf up`) runs those commands on loopback and `deploy/docker-compose.yml` runs the
same commands in containers (a test checks that the two agree, transport flags aside).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from services.common import keys
from services.common.endpoint import DEFAULT_CREDENTIALS  # where `pf up` keeps its logins (gitignored)
from services.common.roster import SERVICE_OF_COMMAND  # the service each command's process declares
from services.common.tasks import TASKS as TASK_SPECS
from services.common.tasks import get_task_spec

REPO = Path(__file__).resolve().parents[2]
MODELS_DIR = REPO / "models"

#: the tasks (``services.common.tasks.TASKS``: arms, goal materials, 3-D planning, planner overrides)
TASKS = tuple(TASK_SPECS)
CAMERA = "zed"
#: MPPI budget that replans within about a second on a 2-core CPU (0.45-0.7 s measured at N = 150-250
#: with two trainings running), and a snapshot bound of about one such step plus one control period,
#: with room for load: no command leaves from a snapshot older than 2 s. A task's ``TaskSpec.planner``
#: changes it (rope_sweeping: see its row in ``services/common/tasks.py``).
PLANNER_CPU = {"samples": 32, "iterations": 1, "horizon": 5, "snapshot_max_age": 2.0, "rollout_timeout": 10.0}


def planner_flags(settings: dict[str, object]) -> list[str]:
    """`pf planner` flags of ``PlannerSettings`` field values: ``--name value``, a boolean as ``--name`` or
    ``--no-name`` (how `pf planner` reads one; ``--contact-lane True`` is refused there), a tuple or list as
    ``--name v1 v2 ...``."""
    def flag(name: str, value: object) -> list[str]:
        dashed = name.replace("_", "-")
        if isinstance(value, bool):
            return [f"--{dashed}" if value else f"--no-{dashed}"]
        if isinstance(value, (tuple, list)):
            return [f"--{dashed}", *map(str, value)]
        return [f"--{dashed}", str(value)]

    return [arg for name, value in settings.items() for arg in flag(name, value)]


#: the turning fixes of box_pushing's far goals (``--goal far``: long pushes, large turns): the push point
#: in its own lane, the push itself among the proposals, and the shaping fading for samples that already
#: bring the box closer (``CostConfig.contact_lane``, ``push_through``, ``contact_progress``;
#: services/planner/pushing.py)
FAR_BOX_TURNING = {"contact_lane": True, "push_through": True, "contact_progress": 0.2}

#: what the far goals add to the planner: the turning fixes and twice the samples (on perception's clouds
#: the end game, turning the box in place near its goal position, needs an off-centre push that 32 samples
#: seldom find: far goals on perception 8/10 against 6/10 on seeds 200-209, where it was chosen, and 9/10
#: against 7/10 on 100-109; bench/results_closed_loop_perceived.md), and a snapshot bound that a plan of 64
#: samples keeps in the running system (2.2-3.3 s a plan in `pf demo --goal far` here, all dropped as stale at
#: the default 2 s; the in-process bench waits for the planner and has no bound); the default goals plan
#: without them
FAR_BOX_PLANNER = {**FAR_BOX_TURNING, "samples": 64, "snapshot_max_age": 5.0}

#: the CPU budget as `pf planner` flags
PLANNER_CPU_FLAGS = tuple(planner_flags(PLANNER_CPU))


def task_planner_flags(task: str, goal: str = "default") -> list[str]:
    """`pf planner` flags for ``task``: the CPU budget with the task's own changes (``--name value``
    pairs; the task's value replaces the budget's, new flags follow it), and for box_pushing's
    ``far`` goals ``FAR_BOX_PLANNER``."""
    far = FAR_BOX_PLANNER if (task, goal) == ("box_pushing", "far") else {}
    return planner_flags({**PLANNER_CPU, **get_task_spec(task).planner, **far})


@dataclasses.dataclass(frozen=True)
class SystemOptions:
    """What `pf up` runs.

    Attributes:
        task: one of TASKS.
        scene: the scene name used in every key.
        model: checkpoint kind to plan with (`particleformer`, `gbnd`, `particleformer-cd`).
        checkpoint: path of the checkpoint (default: the shipped one for task and model).
        truth_particles: skip perception; the simulator publishes ground-truth snapshots.
        planner: run the planner (False: the world only, for tools).
        api_port: the planner's HTTP port.
        seed: the simulator's episode seed.
        real_time_factor: simulator speed (1.0 = real time).
        credentials: the credentials folder every process logs in with (`pf credentials`; made
            on first use), relative to the repository root or absolute.
        calibration: the scene of `pf calibrate`: the board on the tool, rendered at 1280 x 720.
        worldmodel_replicas: world-model processes serving the model (``services.worldmodel.service``:
            each query is answered by one of them); with more than one, the planner retries a failed
            rollout on another. It does not split its batches over them (``--rollout-chunks``, e.g.
            ``PF_ROLLOUT_CHUNKS=2`` in pf up's environment): on 2 cores that was no faster
            (bench/replicas.py).
        planner_extra: more `pf planner` flags after the task's (`pf demo`'s episode bounds).
        ros_topic: also publish the particle snapshots as ROS 2 PointCloud2 for this topic (empty: off),
            from the service that publishes ``pf/particles/<scene>`` (perception, or the simulator with
            ``truth_particles``), on ``ros_key``; the run's access control lets that identity alone put
            there (``security.capabilities``).
        ros_namespace: the namespace zenoh-bridge-ros2dds runs with (``keys.ros_key``).
    """

    task: str = "box_pushing"
    scene: str = "demo"
    model: str = "particleformer"
    checkpoint: str | None = None
    truth_particles: bool = False
    planner: bool = True
    api_port: int = 8700
    seed: int = 0
    real_time_factor: float = 1.0
    credentials: str = DEFAULT_CREDENTIALS
    calibration: bool = False
    worldmodel_replicas: int = 1
    planner_extra: tuple[str, ...] = ()
    ros_topic: str = ""
    ros_namespace: str = keys.ROS_NAMESPACE

    def __post_init__(self) -> None:
        if not (isinstance(self.worldmodel_replicas, int) and self.worldmodel_replicas >= 1):
            raise ValueError(f"worldmodel_replicas must be an integer >= 1, got {self.worldmodel_replicas!r}")
        if self.task not in TASK_SPECS:
            raise ValueError(f"task must be one of {TASKS}, got {self.task!r}")
        keys.chunk(self.scene, "scene")
        keys.chunk(self.model.replace(".", "_"), "model")
        if self.ros_topic:
            keys.ros_key(self.ros_topic, self.ros_namespace)

    @property
    def ros_key(self) -> str:
        """The key the ROS 2 point clouds go to ("" without ``ros_topic``)."""
        return keys.ros_key(self.ros_topic, self.ros_namespace) if self.ros_topic else ""

    @property
    def arms(self) -> tuple[str, ...]:
        return get_task_spec(self.task).arms

    @property
    def model_name(self) -> str:
        """The served model's key chunk."""
        return self.model

    def checkpoint_path(self) -> str:
        """Relative to the repository root (the working directory of every service)."""
        return self.checkpoint or f"models/{self.task}/{self.model}/model.pt"


#: the presets a task's model of one kind may ship as, best first, by folder suffix: the long `cpu` preset on
#: 1,000 episodes (``particleformer-cpu``), then the `cpu-small` one of the results table (the kind's own name)
PRESET_SUFFIXES = ("-cpu", "")


def shipped_model(task_dir: Path, kind: str) -> str:
    """The folder of ``task_dir`` holding the best preset of ``kind`` (``PRESET_SUFFIXES``) that has a
    ``model.pt``, else ``kind`` itself."""
    return next((kind + s for s in PRESET_SUFFIXES if (task_dir / (kind + s) / "model.pt").is_file()), kind)


def default_model(task: str) -> str:
    """The model `pf up` and `pf demo` plan with when none is named: the task's best shipped ParticleFormer."""
    return shipped_model(MODELS_DIR / task, "particleformer")


def shipped_checkpoint(task: str, model: str = "particleformer") -> Path:
    """`models/<task>/<kind>/model.pt`, the layout `pf eval all` trains into (with card.json)."""
    return MODELS_DIR / task / model / "model.pt"


def service_commands(opts: SystemOptions) -> dict[str, list[str]]:
    """`pf` arguments (without the `pf` itself and without transport flags) per service name."""
    cmds: dict[str, list[str]] = {
        "sim": ["sim", "--task", opts.task, "--scene", opts.scene, "--seed", str(opts.seed),
                "--real-time-factor", str(opts.real_time_factor)]
        + ([] if opts.truth_particles and not opts.calibration else ["--render", "--cam", CAMERA])
        + (["--calibration-board", "--width", "1280", "--height", "720"] if opts.calibration else [])
        + (["--publish-truth"] if opts.truth_particles else ["--no-publish-truth"]),
    }
    if not opts.truth_particles:
        cmds["perception"] = ["perception", "--scene", opts.scene, "--source", "sim", "--cam", CAMERA,
                              "--objects", f"services/perception/configs/{opts.task}.yaml"]
    if opts.ros_topic:  # from the service that publishes pf/particles/<scene>
        cmds["sim" if opts.truth_particles else "perception"] += ["--ros-topic", opts.ros_topic,
                                                                  "--ros-namespace", opts.ros_namespace]
    for arm in opts.arms:
        cmds[f"bridge-{arm}"] = ["robot-bridge", "--arm", arm, "--backend", "sim", "--scene", opts.scene]
    if opts.planner:
        cmds["worldmodel"] = ["worldmodel", "--model", f"{opts.model_name}={opts.checkpoint_path()}",
                              "--torch-threads", "1"]
        cmds["planner"] = ["planner", "--scene", opts.scene, "--model", opts.model_name,
                           "--arm", *opts.arms, "--http-port", str(opts.api_port), *task_planner_flags(opts.task)]
        spec = get_task_spec(opts.task)
        if spec.goal_materials:
            cmds["planner"] += ["--goal-materials", *map(str, spec.goal_materials)]
        if not spec.planar:
            cmds["planner"] += ["--no-planar"]
        cmds["planner"] += list(opts.planner_extra)
    return cmds



def alive_pattern(args: list[str]) -> str:
    """Liveliness key expression that shows the service of `args` is up."""
    return keys.alive_of(SERVICE_OF_COMMAND[args[0]])


def pf_argv(args: list[str]) -> list[str]:
    """The full argv that runs `pf ARGS` with this interpreter."""
    return [sys.executable, "-m", "services.cli", *args]


def transport_flags(endpoint: str, mode: str = "peer") -> list[str]:
    return ["--mode", mode, "--connect", endpoint]
