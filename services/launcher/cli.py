"""`pf up`, `pf demo`, `pf collect` and `pf calibrate`."""

from __future__ import annotations

import argparse
from pathlib import Path

from services.common import keys
from services.common.commands import add_command
from services.common.endpoint import DEFAULT_CREDENTIALS
from services.common.tasks import TASKS as TASK_SPECS
from services.launcher.system import TASKS

#: the tasks `pf demo` has a demo for (a demo layout or a goal generator in their ``TaskSpec``)
DEMO_TASKS = tuple(name for name, spec in TASK_SPECS.items() if spec.in_demo)
#: the tasks `pf collect` drives (``TaskSpec.collect``: displacements of one arm, no grasp)
COLLECT_TASKS = tuple(name for name, spec in TASK_SPECS.items() if spec.collect)


def _system_arguments(p: argparse.ArgumentParser, tasks: tuple[str, ...]) -> None:
    p.add_argument("--task", default="box_pushing", choices=tasks, help="task (default box_pushing)")
    p.add_argument("--model", default=None,
                   help="shipped model to plan with (a folder of models/<task>/): particleformer-cpu (the long cpu "
                   "preset on 1,000 episodes, where shipped), particleformer, particleformer-cd, gbnd; default: the "
                   "first of particleformer-cpu and particleformer the task ships")
    p.add_argument("--checkpoint", default=None, help="checkpoint file (default models/<task>/<model>/model.pt)")
    p.add_argument("--truth-particles", action="store_true",
                   help="skip perception and plan on the simulator's ground-truth particles")
    p.add_argument("--scene", default="demo", help="scene name used in every key (default demo)")
    p.add_argument("--seed", type=int, default=0, help="episode and goal seed (default 0)")
    p.add_argument("--api-port", type=int, default=8700, help="planner HTTP API port (default 8700)")
    p.add_argument("--real-time-factor", type=float, default=1.0, help="simulator speed (default 1.0)")
    p.add_argument("--ready-timeout", type=float, default=180.0, help="seconds to wait for all services")
    p.add_argument("--log-level", default="INFO", help="log level of the services")
    p.add_argument("--credentials", default=DEFAULT_CREDENTIALS,
                   help=f"logins of every process (`pf credentials`; made on first use; default {DEFAULT_CREDENTIALS})")


def _live_system_arguments(p: argparse.ArgumentParser, command: str) -> None:
    """The flags of a tool that works on a running system or starts its own (collect, calibrate)."""
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="a running system's router (the bus: line of pf up, or a rig's); default: start a simulated one")
    p.add_argument("--credentials", default=DEFAULT_CREDENTIALS,
                   help=f"logins (`pf credentials`; default {DEFAULT_CREDENTIALS}); {command} logs in as operator")
    p.add_argument("--ready-timeout", type=float, default=180.0, help="seconds to wait for its own system")


def register(sub: argparse._SubParsersAction) -> None:
    up = add_command(
        sub, "up", _up,
        help="start the whole system on loopback Zenoh (sim, perception, world model, planner, bridges)",
        description="Start every service as a supervised local process on loopback Zenoh: a router, "
        "pf sim, pf perception (unless --truth-particles), pf worldmodel, pf planner and one "
        "pf robot-bridge per arm. Logs are prefixed per service; a crashed service is restarted "
        "with backoff; Ctrl-C or SIGTERM stops everything.")
    _system_arguments(up, TASKS)
    up.add_argument("--no-planner", action="store_true", help="run the world only (sim, perception, bridges)")
    up.add_argument("--worldmodel-replicas", type=_at_least_one, default=1, metavar="N",
                    help="world-model processes serving the model (default 1); with more, each rollout query is "
                    "answered by one of them and the planner retries a failed rollout on another (to split each "
                    "batch over them too: PF_ROLLOUT_CHUNKS=N)")
    up.add_argument("--ros-topic", default="", metavar="TOPIC",
                    help="also publish the particle snapshots as ROS 2 sensor_msgs/msg/PointCloud2 (CDR) for this topic, "
                    "e.g. /pf/particles, on the key zenoh-bridge-ros2dds maps it to (off by default; docs/interop.md)")
    up.add_argument("--ros-namespace", default=keys.ROS_NAMESPACE, metavar="NS",
                    help=f"the namespace that bridge runs with (-n): the key is NS/TOPIC (default {keys.ROS_NAMESPACE}; "
                    "empty: none, the topic then outside /pf)")
    demo = add_command(
        sub, "demo", _demo,
        help="closed-loop demo: push the box (or sweep or gather the grains) to an unseen goal, write a report",
        description="Run `pf up`, give the planner a goal the models never saw, print a line per "
        "control step, and write result.json and report.png into --out. box_pushing: a pose goal for the box "
        "(--goal). rope_sweeping: where an unseen scripted sweep leaves the grains for world --seed, judged on "
        "the grains' centroid. cloth_gathering: where an unseen scripted lift of the held cloth leaves the "
        "grains, judged the same way (planned in 3-D).")
    _system_arguments(demo, DEMO_TASKS)
    demo.add_argument("--goal", default="random",
                      help="box_pushing's goal: 'random' (an unseen goal drawn from --seed, the default), 'far' (the "
                      "paper's harder ones: 10-20 cm away, turned up to 60 deg) or a named goal: short, straight, left, "
                      "right, turn; the grains' tasks draw theirs from --seed (cloth_gathering's 'far': several lifts, "
                      "the grains' centroid 6-10 cm from the start); rope_sweeping also takes 'area' (the paper's "
                      "sweeping test: the grains into a disc, services/sim/area.py)")
    demo.add_argument("--out", default="reports/demo", help="report folder (default reports/demo)")
    demo.add_argument("--max-steps", type=_at_least_one, default=150, metavar="N",
                      help="commands before giving up on a box goal (the planner's --max-steps; default 150): the "
                      "episode's length, the same on a loaded machine")
    demo.add_argument("--budget", type=float, default=900.0,
                      help="seconds before giving up whatever the step count (default 900): a guard, not the bound")
    collect = add_command(
        sub, "collect", _collect,
        help="collect a dataset on a live system: the random policy through the bridge, perceived clouds",
        description="Drive the task's random interaction policy (the one pf datagen runs) from what perception "
        "sees, through the robot bridge (fence, step limits and watchdog in force), and write each episode in "
        "the dataset layout with its perceived clouds (perceived/*) and the simulator's ground truth "
        "(particles/*), checksummed in manifest.json. Rerun the same command to resume. Without --connect it "
        "starts its own system (pf up --no-planner, perception on); with --connect it uses a running one, "
        "resetting the simulated world to each episode's seed. Then: pf train --source perceived --data OUT.")
    collect.add_argument("--task", required=True, choices=COLLECT_TASKS, help="task (a pushing task)")
    collect.add_argument("--episodes", type=int, required=True, help="episodes in the dataset")
    collect.add_argument("--out", required=True, help="dataset folder")
    collect.add_argument("--frames", type=int, default=30, help="frames per episode (default 30)")
    collect.add_argument("--seed", type=int, default=0, help="base seed: episode i resets the world to its seed")
    collect.add_argument("--settle", type=float, default=0.15,
                         help="seconds after a command before a frame may show its outcome (default 0.15)")
    collect.add_argument("--scene", default="demo", help="scene name used in every key (default demo)")
    _live_system_arguments(collect, "collect")
    collect.add_argument("--no-progress", action="store_true", help="no progress bar")
    cal = add_command(
        sub, "calibrate", _calibrate,
        help="hand-eye calibration of the camera pose (T_base_cam) with a ChArUco board on the arm",
        description="Move the arm that carries the ChArUco board (services/common/charuco.py) through --views poses "
        "around --centre (turned up to --turn degrees about each axis), through its robot bridge; find the board "
        "in each stereo frame taken after the arm stopped, solve the hand-eye problem (OpenCV calibrateHandEye, "
        "eye-to-hand) and write --out (extrinsics.yaml for pf perception --extrinsics) with the residual. "
        "Without --connect it starts a simulated system with the board on the tool and reports the error "
        "against the simulator's camera pose too.")
    cal.add_argument("--out", default="config/extrinsics.yaml", help="file to write (default config/extrinsics.yaml)")
    cal.add_argument("--views", type=int, default=12, help="poses to visit (default 12)")
    cal.add_argument("--centre", type=float, nargs=3, default=(0.42, 0.0, 0.12), metavar=("X", "Y", "Z"),
                     help="where the poses are drawn around, base frame, m (default 0.42 0 0.12)")
    cal.add_argument("--spread", type=float, default=0.05, help="position spread, m (default 0.05)")
    cal.add_argument("--turn", type=float, default=20.0, help="largest turn about each axis, degrees (default 20)")
    cal.add_argument("--seed", type=int, default=0, help="seed of the poses (default 0)")
    cal.add_argument("--arm", default="left", help="the arm carrying the board (default left)")
    cal.add_argument("--cam", default="zed", help="camera name: frames on pf/camera/<cam>/stereo (default zed)")
    cal.add_argument("--zed", default=None, metavar="DEVICE", help="read a ZED-2i over UVC directly (a device "
                     "index or path; with --connect, perception stopped) instead of pf/camera/<cam>/stereo")
    cal.add_argument("--zed-calibration", default=None, metavar="FILE",
                     help="the ZED's factory calibration SN<serial>.conf (with --zed)")
    _live_system_arguments(cal, "calibrate")


def _collect(args: argparse.Namespace) -> int:
    from services.launcher.collect import CollectOptions, run_collect

    try:
        opts = CollectOptions(task=args.task, episodes=args.episodes, out=args.out, frames=args.frames,
                              seed=args.seed, settle=args.settle, scene=args.scene)
    except ValueError as exc:
        print(f"pf collect: {exc}")
        return 2
    connect = args.connect
    if connect is None:  # a `pf up` already running with these credentials: collect on it, not on a new one
        from services.common.endpoint import running_endpoint

        try:
            connect = running_endpoint(args.credentials)
            print(f"pf collect: joining the running `pf up` at {connect} as operator (credentials {args.credentials}; "
                  "stop it, or give other --credentials, to collect on a system of its own)", flush=True)
        except LookupError:
            pass  # none: start one, as documented
    return run_collect(opts, connect=connect, credentials=args.credentials, ready_timeout=args.ready_timeout,
                       progress=not args.no_progress)


def _calibrate(args: argparse.Namespace) -> int:
    from services.launcher.calibrate import CalibrateOptions, run_calibrate

    try:
        opts = CalibrateOptions(out=args.out, views=args.views, centre=tuple(args.centre), spread=args.spread,
                                turn=args.turn, seed=args.seed, arm=args.arm, cam=args.cam)
    except ValueError as exc:
        print(f"pf calibrate: {exc}")
        return 2
    if args.zed and not (args.connect and args.zed_calibration):
        print("pf calibrate: --zed needs --connect (the rig's bus) and --zed-calibration")
        return 2
    return run_calibrate(opts, connect=args.connect, credentials=args.credentials, ready_timeout=args.ready_timeout,
                         zed=args.zed, zed_calibration=args.zed_calibration)


def _at_least_one(value: str) -> int:
    n = int(value)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def _options(args: argparse.Namespace, planner: bool = True):
    from services.launcher.system import SystemOptions

    from services.launcher.system import default_model

    model = args.model or default_model(args.task)
    return SystemOptions(task=args.task, scene=args.scene, model=model, checkpoint=args.checkpoint,
                         truth_particles=args.truth_particles, planner=planner, api_port=args.api_port,
                         seed=args.seed, real_time_factor=args.real_time_factor, credentials=args.credentials,
                         worldmodel_replicas=getattr(args, "worldmodel_replicas", 1),
                         ros_topic=getattr(args, "ros_topic", ""),
                         ros_namespace=getattr(args, "ros_namespace", keys.ROS_NAMESPACE))


def _up(args: argparse.Namespace) -> int:
    from services.launcher.up import run_up

    try:
        opts = _options(args, planner=not args.no_planner)
    except ValueError as exc:
        print(f"pf up: {exc}")
        return 2
    return run_up(opts, args.ready_timeout, args.log_level)


def _demo(args: argparse.Namespace) -> int:
    from services.launcher.demo import DemoOptions, run_demo

    opts = DemoOptions(system=_options(args), goal=args.goal, out=Path(args.out), budget_s=args.budget,
                       max_steps=args.max_steps, ready_timeout=args.ready_timeout)
    return run_demo(opts)
