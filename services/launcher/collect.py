"""`pf collect`: the paper's data collection, on a live system instead of in process.

The task's random interaction policy (the one `pf datagen` runs, `services/sim/policies.py`) is
driven by what the system perceives, and its motion goes out through the robot bridge, so the
bridge's fence, step limits and watchdog stay in force. Perception streams meanwhile. Each episode
is written in the dataset layout of `docs/dataset.md`, with the perceived clouds in `perceived/*`,
and checksummed in `manifest.json` like `pf datagen`'s. A rerun of the same command resumes: it
keeps the finished episodes and collects the rest.

An episode, with the simulator (its `pf/sim/<scene>/control` resets the world to the episode's seed):

1. Reset the world to episode seed ``SeedSequence([seed, i])``: the same layout `pf datagen` builds
   for that seed.
2. Place the tool for the policy's first push: lift, move over, lower, in bridge-sized steps.
3. Record T frames. Each frame is the first perceived snapshot showing the world at least
   ``settle`` seconds after the previous command. Between frames, the policy's next displacement
   goes to the bridge, in steps under its limit where it is longer (a move through the air), and
   what the bridge applied is stored as the action.

Each frame stores:

- ``perceived/*``: what perception published.
- ``particles/*``: the simulator's ground truth of the same frame (``pf/particles/<scene>_truth``,
  matched by ``seq``), for evaluation.
- ``tool/points``: the snapshot's tool points.
- ``ee/pose``: the arm's RobotState.

Tasks: the single-arm pushing tasks (box_pushing, rope, granular); their policy needs only
displacements. The grasping and two-arm tasks also need the gripper's grasp of a chosen vertex,
which `pf collect` does not drive yet.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

from services.common import keys
from services.common.bus import Bus, Latest
from services.common.checks import at_least
from services.common.messages import ParticleSnapshot, RobotState, SimControl, SimStatus
from services.common.tasks import TASKS as TASK_SPECS
from services.planner.robot import BridgeLink, RobotUnavailable
from services.sim import dataset as ds
from services.sim.datagen import episode_seed
from services.sim.policies import LIFT_Z
from services.sim.tasks import get_task

log = logging.getLogger(__name__)

COLLECT_VERSION = "pf-collect-1"
#: tasks whose interaction policy is displacements of one arm (no grasp to drive: ``TaskSpec.collect``)
COLLECT_TASKS = tuple(name for name, spec in TASK_SPECS.items() if spec.collect)
#: the bridge refuses steps over its --max-step (3 cm by default): moves through the air stay under it
AIR_STEP = 0.025
CONTROL_PERIOD = 0.1


class CollectError(RuntimeError):
    """An episode could not be collected (the system stopped answering, the scene is not seen)."""


@dataclasses.dataclass
class CollectOptions:
    """What `pf collect` collects.

    Attributes:
        task: one of ``COLLECT_TASKS``.
        episodes: episodes in the dataset.
        out: dataset folder.
        frames: frames per episode.
        seed: base seed; episode i resets the world to `episode_seed(seed, i)`.
        scene: the scene name of the system's keys.
        arm: the arm the policy drives.
        settle: seconds after a command before a frame may show its outcome.
        timeout: seconds to wait for a perceived frame (or the simulator) before giving up.
        val_fraction, test_fraction: split sizes, as `pf datagen`.
    """

    task: str
    episodes: int
    out: str
    frames: int = 30
    seed: int = 0
    scene: str = "demo"
    arm: str = "left"
    settle: float = 0.15
    timeout: float = 20.0
    val_fraction: float = 0.1
    test_fraction: float = 0.1

    def __post_init__(self) -> None:
        if self.task not in COLLECT_TASKS:
            raise ValueError(f"pf collect drives the pushing tasks {', '.join(COLLECT_TASKS)}; {self.task!r} needs "
                             "a grasp it does not drive yet")
        at_least(self, 1, "episodes")
        at_least(self, 2, "frames")
        if not self.settle >= CONTROL_PERIOD:
            raise ValueError(f"settle must be at least one control period ({CONTROL_PERIOD} s), got {self.settle}")

    def settings(self) -> dict:
        """What defines the data (in the manifest; a resume must match it)."""
        return {"seed": self.seed, "frames": self.frames, "episodes": self.episodes, "arm": self.arm,
                "settle": self.settle, "val_fraction": self.val_fraction, "test_fraction": self.test_fraction,
                "source": "pf collect"}


class TruthBuffer:
    """The simulator's ground-truth snapshots of the last seconds, by ``seq``."""

    def __init__(self, bus: Bus, scene: str, keep: int = 200) -> None:
        self._by_seq: OrderedDict[int, ParticleSnapshot] = OrderedDict()
        self._keep = keep
        self._cond = threading.Condition()
        bus.subscribe(keys.particles_truth(scene), ParticleSnapshot, self._on_snapshot)

    def _on_snapshot(self, snap: ParticleSnapshot, _key: str) -> None:
        with self._cond:
            self._by_seq[int(snap.seq)] = snap
            while len(self._by_seq) > self._keep:
                self._by_seq.popitem(last=False)
            self._cond.notify_all()

    def get(self, seq: int, timeout: float) -> ParticleSnapshot | None:
        """The truth of frame ``seq`` (waiting up to ``timeout`` for it), None when it never came."""
        with self._cond:
            self._cond.wait_for(lambda: seq in self._by_seq, timeout)
            return self._by_seq.get(seq)

    def newest(self) -> ParticleSnapshot | None:
        with self._cond:
            return next(reversed(self._by_seq.values()), None)


class BusWorld:
    """The policy's view of a live system (the `World` calls a policy makes): particles as perceived,
    the tool where the arm's RobotState says, and tool placement as bridge-sized steps."""

    def __init__(self, perceived: Latest[ParticleSnapshot], truth: TruthBuffer, link: BridgeLink, arm: str,
                 settle: float, timeout: float) -> None:
        self.perceived, self.truth, self.link, self.arm = perceived, truth, link, arm
        self.settle, self.timeout = settle, timeout
        self.last_sent = time.time()
        self.refused = 0

    # --- what a policy asks -----------------------------------------------------------------------
    def particles(self) -> np.ndarray:
        snap = self.perceived.get()
        if snap is None or not len(snap.points):
            raise CollectError(f"perception has no particles on {keys.particles(snap.scene if snap else '?')}")
        return np.asarray(snap.points, dtype=float)

    def tool_pos(self) -> np.ndarray:
        return self.state().ee_pose[None, :3].astype(float)

    def place_tool(self, index: int, pos: np.ndarray, yaw: float = 0.0) -> None:
        """Move the tool to ``pos`` through the air (its yaw is the hardware's: a bridge does not rotate)."""
        start = self.tool_pos()[0]
        up = start.copy()
        over = np.asarray(pos, dtype=float).copy()
        up[2] = over[2] = max(LIFT_Z, start[2])
        for a, b in ((start, up), (up, over), (over, np.asarray(pos, dtype=float))):
            self.move(b - a)

    # --- what collection does ---------------------------------------------------------------------
    def state(self) -> RobotState:
        state = self.link.state(self.arm)
        if state is None:
            raise CollectError(f"no RobotState from arm {self.arm}: is its robot bridge running?")
        return state

    def step(self, displacement: np.ndarray) -> np.ndarray:
        """Send one displacement, a control period after the previous at the soonest (the bridge
        rate-limits closer commands); returns what the bridge applied (zeros when it refused)."""
        wait = self.last_sent + CONTROL_PERIOD - time.time()
        if wait > 0:
            time.sleep(wait)
        try:
            (ack,) = self.link.send(np.asarray(displacement, dtype=np.float64))
        except RobotUnavailable as exc:
            raise CollectError(f"robot bridge: {exc}") from None
        self.last_sent = time.time()
        if not ack.accepted:
            self.refused += 1
            reason = ack.reason.split(":")[0]
            self.link.bus.faults.count(f"refused:{reason}", f"the bridge refused a step ({ack.reason}); recorded as "
                                       "no motion")
            return np.zeros(3, np.float32)
        return np.asarray(ack.applied.value[:3], dtype=np.float32)

    def move(self, displacement: np.ndarray) -> np.ndarray:
        """A displacement of any length as steps the bridge takes (<= ``AIR_STEP``, one per control
        period); returns what was applied in all. A policy's moves through the air (8 cm per frame)
        are longer than one bridge step; its pushes (<= 2 cm) are one."""
        displacement = np.asarray(displacement, dtype=float)
        n = max(1, int(np.ceil(np.linalg.norm(displacement) / AIR_STEP - 1e-9)))
        applied = np.zeros(3, np.float32)
        for _ in range(n):
            applied += self.step(displacement / n)
        return applied

    def frame(self) -> tuple[ParticleSnapshot, ParticleSnapshot]:
        """The first (perceived, truth) pair whose world is at least ``settle`` s past the last command."""
        deadline = time.monotonic() + self.timeout
        wanted = self.last_sent + self.settle
        while time.monotonic() < deadline:
            self.perceived.updated.clear()
            snap = self.perceived.get()
            if snap is not None:
                truth = self.truth.get(int(snap.seq), timeout=0.5)
                if truth is not None and float(truth.stamp) >= wanted:
                    return snap, truth
            self.perceived.updated.wait(0.5)
        raise CollectError(f"no perceived frame of the world {self.settle:g} s after the last command within "
                           f"{self.timeout:g} s: is perception running?")


def record_episode(opts: CollectOptions, world: BusWorld, seed: int) -> ds.Episode:
    """Reset done by the caller: place the tool, then record ``opts.frames`` frames of the policy."""
    task = get_task(opts.task)
    rng = np.random.default_rng(seed)
    policy = task.policy(task.build(rng), rng)
    policy.reset(world, rng)
    perceived, truths, poses, actions = [], [], [], []
    for t in range(opts.frames):
        if t > 0:
            actions.append(world.move(policy.act(world, rng)))
        snap, truth = world.frame()
        perceived.append(snap)
        truths.append(truth)
        poses.append(world.state().ee_pose[None].astype(np.float32))
    first = truths[0]
    # the tool as perception placed it (from the arm's state: what a rig has), when every frame has it alike
    counts = {len(s.ee_points) for s in perceived}
    tool_source = perceived if len(counts) == 1 and counts != {0} else truths
    tools = [np.asarray(s.ee_points, np.float32) for s in tool_source]
    slots = max(len(s.points) for s in perceived)
    points = np.zeros((opts.frames, slots, 3), np.float32)
    valid = np.zeros((opts.frames, slots), bool)
    material = np.zeros(slots, np.uint8)
    for t, s in enumerate(perceived):
        n = len(s.points)
        points[t, :n], valid[t, :n] = np.asarray(s.points), True
        if n == slots:
            material[:] = np.asarray(s.material)
    return ds.Episode(
        task=opts.task, seed=seed, points=np.stack([np.asarray(s.points, np.float32) for s in truths]),
        material=np.asarray(first.material, np.uint8), object_id=np.asarray(first.object_id, np.uint16),
        objects=[{"id": int(o.id), "name": o.name, "material": int(o.material)} for o in first.objects],
        tool_points=np.stack(tools), tool_arm=np.asarray(tool_source[0].ee_arm_or_zero, np.uint8),
        actions=np.stack(actions).astype(np.float32), ee_pose=np.stack(poses), generator_version=COLLECT_VERSION,
        perceived=ds.Perceived(points=points, valid=valid, material=material))


def open_manifest(opts: CollectOptions, folder: Path) -> dict:
    """The dataset's manifest: a new one, or the one a resumed run left (which must match)."""
    if (folder / ds.MANIFEST).exists():
        man = ds.load_manifest(folder)
        mismatch = {k: (man["settings"].get(k), v) for k, v in opts.settings().items() if man["settings"].get(k) != v}
        if man["task"] != opts.task or man["generator_version"] != COLLECT_VERSION or mismatch:
            raise ValueError(f"{folder} holds a different dataset (task {man['task']}, generator "
                             f"{man['generator_version']}, differing settings {mismatch}); use another --out")
        return man
    return ds.new_manifest(opts.task, get_task(opts.task).materials, opts.settings(), generator_version=COLLECT_VERSION)


def collect(opts: CollectOptions, bus: Bus, progress: bool = True, stop: threading.Event | None = None) -> dict:
    """Collect (or finish collecting) ``opts.out`` on the system ``bus`` reaches. Returns the manifest.

    Raises:
        CollectError: the system stopped answering (what was finished is kept).
    """
    from tqdm import tqdm

    stop = stop or threading.Event()
    folder = Path(opts.out)
    folder.mkdir(parents=True, exist_ok=True)
    for tmp in folder.glob(".*.tmp"):
        tmp.unlink()  # left by a killed writer; never a complete episode
    man = open_manifest(opts, folder)
    done = {e["file"] for e in man["episodes"] if (folder / e["file"]).exists()}
    man["episodes"] = [e for e in man["episodes"] if e["file"] in done]
    ds.write_manifest(folder, man)
    todo = [i for i in range(opts.episodes) if ds.episode_filename(i) not in done]
    perceived = bus.subscribe_latest(keys.particles(opts.scene), ParticleSnapshot)
    truth = TruthBuffer(bus, opts.scene)
    link = BridgeLink(bus, [opts.arm], timeout=2.0, state_max_age=1.0)
    world = BusWorld(perceived, truth, link, opts.arm, opts.settle, opts.timeout)
    log.info("%s: %d of %d episodes to collect in %s", opts.task, len(todo), opts.episodes, folder)
    bar = tqdm(total=opts.episodes, initial=opts.episodes - len(todo), desc=f"collect {opts.task}", unit="ep",
               disable=not progress, dynamic_ncols=True)
    try:
        for i in todo:
            if stop.is_set():
                break
            seed = episode_seed(opts.seed, i)
            t0 = time.monotonic()
            bus.query(keys.sim_control(opts.scene), SimControl(command="reset", seed=seed), SimStatus,
                      timeout=opts.timeout)
            world.last_sent = time.time()  # the reset: frames must show the world after it
            world.frame()
            ep = record_episode(opts, world, seed)
            name = ds.episode_filename(i)
            ds.write_episode(folder / name, ep)
            split = ds.assign_split(i, opts.episodes, opts.val_fraction, opts.test_fraction)
            ds.upsert_entry(man, ds.manifest_entry(folder, name, seed, split, ep.n_frames))
            ds.write_manifest(folder, man)
            bar.update(1)
            log.debug("%s in %.1f s (%d steps refused so far)", name, time.monotonic() - t0, world.refused)
    finally:
        bar.close()
    return {**ds.load_manifest(folder), "refused": world.refused}


def run_collect(opts: CollectOptions, connect: str | None = None, credentials: str = "", ready_timeout: float = 180.0,
                progress: bool = True) -> int:
    """`pf collect`: on the system at ``connect``, or on one it starts (its logs in ``OUT/services.log``).

    Returns 0 when every episode is in the dataset, 1 when the system failed (finished episodes kept),
    130 when stopped by a signal (likewise).
    """
    from services.launcher.system import SystemOptions
    from services.launcher.up import SystemNotReady, install_stop_signals, operator_bus

    stop = install_stop_signals()
    Path(opts.out).mkdir(parents=True, exist_ok=True)
    services_log = Path(opts.out) / "services.log"
    try:
        system = SystemOptions(task=opts.task, scene=opts.scene, planner=False, seed=opts.seed)
        with operator_bus("collect", connect, credentials, system, ready_timeout, services_log) as bus:
            man = collect(opts, bus, progress, stop)
    except SystemNotReady as exc:
        print(f"pf collect: {exc}")
        return 1
    except (CollectError, ValueError, ConnectionError) as exc:
        print(f"pf collect: {exc} (finished episodes are kept; rerun to resume)")
        return 1
    done = len(man["episodes"])
    print(f"{done} of {opts.episodes} episodes in {opts.out}" + ("" if done == opts.episodes else " (stopped)")
          + f"; {man['refused']} steps refused by the bridge")
    return 0 if done == opts.episodes else 130
