"""The closed loop in one process: the `pf planner` controller driving the MuJoCo world directly.

No Zenoh, no subprocesses: ``SimLink`` stands in for both the particle stream (the snapshot an
*observer* makes of the world each step, ``services.evaluation.perceived``: the ground truth,
``TruthView``, or the rendered stereo pair through the perception pipeline, ``PerceivedView``)
and the robot bridge (an ``ee_delta`` per arm, then one control
period of simulation), and the planning is the ``Controller`` that `pf planner` runs, built from
the same ``PlannerSettings`` (its ``loop``, ``mppi`` and ``cost`` sections). What this
loop leaves out is only transport and wall-clock pacing; what the real system adds in between
(the world idles while the planner thinks: ~1-2 s on a CPU) is ``settle_periods`` of standing
still after each command.

The goals are the demo's (``services.sim.goals``): for box_pushing the box at the table centre,
the pusher 8 cm beyond it, the box to be moved 4-8 cm ahead within +-30 deg and turned by up to
+-10 deg (``box_goal``; ``far``: 10-20 cm, turned by up to +-60 deg, ``DRAWN_GOALS``), success judged on the world's ground truth (position within
``tolerance``, yaw within ``yaw_tolerance_deg``) exactly as `pf demo` judges it; for the grains
tasks where an unseen scripted motion leaves the grains (``GRAIN_GOALS``), success judged on the
grains' centroid.

This module sits above the planner (``tests/test_layers.py``): the planner service never imports
it, and ``bench/closed_loop.py`` and the tests do.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from services.common.geometry import PlanarPose, rigid_pose, wrap
from services.common.messages import GRANULAR, CommandAck, Goal, ParticleSnapshot, PlannerState, RobotCommand
from services.common.tasks import TASKS, get_task_spec
from services.evaluation.perceived import Observer, TruthView
from services.planner.controller import Controller
from services.planner.subset import planning_dynamics
from services.planner.settings import PlannerSettings
from services.sim.area import AREA_LAYOUT, AREA_SHARE, area_goal, grains_of
from services.sim.goals import FAR_GRAIN_GOALS, grain_errors
from services.sim.goals import box_goal as draw_box_goal
from services.sim.simulator import Simulator
from services.sim.world import WORKSPACE_HI, WORKSPACE_LO
from services.worldmodel.dinowm.frames import FrameRenderer
from services.worldmodel.dinowm.plan import LatentPlanConfig, LatentPlanner, dinowm_net, render_goal

log = logging.getLogger(__name__)


class SimLink:
    """The world as the controller sees it: newest snapshot, robot bridge, stop.

    Args:
        sim: the simulator (its current world is used at each call).
        settle_periods: control periods the world stands still after each commanded one.
        observe: what the snapshot is (``observe(sim)``: the truth by default, or perception's);
            made once per world state, as a camera gives one frame per period.
    """

    def __init__(self, sim: Simulator, settle_periods: int = 0, observe: Observer | None = None) -> None:
        self.sim = sim
        self.settle_periods = settle_periods
        self.observe = observe if observe is not None else TruthView()
        self.commands = 0
        self._seen: tuple[int, ParticleSnapshot] | None = None  # (sim frame, its snapshot)

    def snapshot(self) -> ParticleSnapshot:
        if self._seen is None or self._seen[0] != self.sim.frame:
            self._seen = (self.sim.frame, self.observe(self.sim))
        return self._seen[1]

    def snapshots(self) -> tuple[ParticleSnapshot, float]:
        return self.snapshot(), 0.0

    def present(self) -> tuple[bool, str]:
        return True, ""

    def send(self, action: np.ndarray) -> list[CommandAck]:
        acks = []
        for i, arm in enumerate(self.sim.arms):
            value = np.asarray(action[3 * i:3 * i + 3], dtype=np.float64)
            self.sim.command(arm, "ee_delta", value)
            acks.append(CommandAck(accepted=True, applied=RobotCommand(kind="ee_delta", value=value)))
        self.sim.step()
        for _ in range(self.settle_periods):
            self.sim.step()
        self.commands += 1
        return acks

    def stop(self) -> None:
        for arm in self.sim.arms:
            self.sim.command(arm, "stop", np.zeros(0))


@dataclasses.dataclass
class EpisodeResult:
    """One goal's outcome (errors from the simulator's ground truth)."""

    seed: int
    goal: str
    reached: bool
    position_error_m: float
    yaw_error_deg: float
    start_error_m: float
    steps: int
    planner_state: str
    plan_s: float  # median planning time per step
    wall_s: float
    #: the observer's ``take_errors()``: perception's median Chamfer (m) per object over the steps,
    #: ``absent:<name>`` steps it missed the object; empty on the truth
    perception: dict[str, float] = dataclasses.field(default_factory=dict)


def box_goal(sim: Simulator, name: str | tuple[float, float, float], seed: int, tolerance: float,
             yaw_tolerance: float) -> tuple[Goal, PlanarPose]:
    """The demo's goal for the box in ``sim``'s current world (``services.sim.goals.box_goal``), as
    `pf demo` draws and sends it: (the Goal with the planner's tolerances, the target pose relative
    to the box's start yaw)."""
    w = sim.world
    rigid = next(o["id"] for o in w.spec.objects if o["material"] == 1)
    drawn = draw_box_goal(w.particles()[w.object_id == rigid], w.tool_points(), name, seed)
    goal = Goal(object_ids=np.array([rigid], np.uint16), object_pose=drawn.pose()[None], name=drawn.label,
                tolerance=tolerance, yaw_tolerance=yaw_tolerance)
    return goal, drawn.target


def _box_setup(seed: int, goal: str | tuple[float, float, float], settle_periods: int, tolerance: float,
               yaw_tolerance_deg: float, state: str, observe: Observer | None = None):
    """The box_pushing world of ``seed`` in ``state``, its link, the goal drawn on it and the judge;
    the goal asks the planner for ``observe``'s margin less than the judge's tolerances.

    Returns:
        (sim, link, goal message, target pose, (N, 3) box particles at the draw, ``errors()`` ->
        (position error m, yaw error deg) of the box now, from the ground truth).
    """
    sim = Simulator("box_pushing", seed)
    sim.reset(state=state)
    link = SimLink(sim, settle_periods, observe)
    margin_m, margin_deg = link.observe.margin
    goal_msg, target = box_goal(sim, goal, seed, tolerance - margin_m, math.radians(yaw_tolerance_deg - margin_deg))
    rigid = int(goal_msg.object_ids[0])
    start_pts = sim.world.particles()[sim.world.object_id == rigid]

    def errors() -> tuple[float, float]:
        pts = sim.world.particles()[sim.world.object_id == rigid]
        xy, yaw = rigid_pose(start_pts, pts)
        return float(np.hypot(xy[0] - target.x, xy[1] - target.y)), math.degrees(abs(wrap(yaw - target.yaw)))

    return sim, link, goal_msg, target, start_pts, errors


def run_box_episode(settings: PlannerSettings, dynamics_for: Callable[[Simulator], Any], seed: int,
                    goal: str | tuple[float, float, float] = "random", max_steps: int = 40, settle_periods: int = 0, tolerance: float = 0.02,
                    yaw_tolerance_deg: float = 10.0, state: str = "demo",
                    prepare: Callable[[Simulator], None] | None = None,
                    observe: Observer | None = None) -> EpisodeResult:
    """Run the planner on box_pushing (world ``seed``, the demo layout) until reached or ``max_steps``.

    Args:
        settings: the planner's settings (as `pf planner` takes them).
        dynamics_for: ``dynamics_for(sim) -> dynamics`` (e.g. ``LocalDynamics(model)``, or the
            oracle of ``sim``'s world), called once the world is laid out.
        seed: world and goal seed (as `pf demo --seed`).
        goal: ``random``, ``far``, a named demo goal, or ``(distance m, direction deg, turn deg)``.
        max_steps: most commands sent.
        settle_periods: idle periods after each command (the real planner's thinking time).
        tolerance, yaw_tolerance_deg: success thresholds (m, degrees).
        state: the simulator's named start state.
        prepare: ``prepare(sim)`` changes the world after the goal was drawn (e.g. puts the pusher
            somewhere else), before the planner starts.
        observe: what the planner plans on (``services.evaluation.perceived``; default the truth);
            the goal asks it for its ``margin`` less than the judge's tolerances.
    """
    t0 = time.perf_counter()
    sim, link, goal_msg, target, _, errors = _box_setup(seed, goal, settle_periods, tolerance, yaw_tolerance_deg,
                                                         state, observe)
    if prepare is not None:
        prepare(sim)
    start_error, _ = errors()
    ctl, plan_times, seen = _drive(settings, sim, link, dynamics_for, goal_msg, max_steps)
    pos_err, yaw_err = errors()
    result = EpisodeResult(seed=seed, goal=goal_msg.name, reached=pos_err <= tolerance and yaw_err <= yaw_tolerance_deg,
                           position_error_m=pos_err, yaw_error_deg=yaw_err, start_error_m=start_error,
                           steps=link.commands, planner_state=ctl.state,
                           plan_s=statistics.median(plan_times) if plan_times else 0.0,
                           wall_s=time.perf_counter() - t0, perception=seen)
    log.info("seed %d %s: %s, %.1f cm / %.1f deg after %d steps", seed, result.goal,
             "reached" if result.reached else "not reached", pos_err * 100, yaw_err, result.steps)
    return result


def latent_plan_config(settings: PlannerSettings) -> LatentPlanConfig:
    """DINO-WM's CEM with the particle planner's budget and limits: its samples, horizon, iterations,
    sampling std, per-axis ``max_step``, ``planar`` and seed; the tool kept inside both the planner's
    workspace box and the table's tool workspace."""
    m, c = settings.mppi, settings.cost
    return LatentPlanConfig(horizon=m.horizon, samples=m.samples, iterations=m.iterations,
                            elites=max(2, m.samples // 8), noise_sigma=m.noise_sigma,
                            max_step=m.max_step, planar=m.planar, seed=m.seed,
                            workspace_low=np.maximum(c.workspace_low, WORKSPACE_LO),
                            workspace_high=np.minimum(c.workspace_high, WORKSPACE_HI))


def run_latent_box_episode(wm, config: LatentPlanConfig, seed: int, goal: str | tuple[float, float, float] = "random",
                           max_steps: int = 40, settle_periods: int = 0, tolerance: float = 0.02,
                           yaw_tolerance_deg: float = 10.0, state: str = "demo") -> EpisodeResult:
    """``run_box_episode`` with DINO-WM planning in its latent space against a goal image.

    The same world seed, layout, goal draw, ground-truth judge, step limit and settle periods; the
    goal pose is rendered as an image (``services.worldmodel.dinowm.plan.render_goal``: box at the
    goal, pusher just behind it), and each step the rig's two cameras render the world at the
    model's frame size, ``LatentPlanner.command`` plans from that frame and the pusher's position,
    and its first action goes to the world. As DINO-WM's MPC evaluation does, the episode ends when
    the judge finds the goal reached (``planner_state`` "reached"), else after ``max_steps``
    commands ("planning"). ``plan_s`` is the median time from frame to plan (rendering excluded:
    that is the camera's).

    Args:
        wm: a loaded dinowm ``WorldModel`` (anything else: ValueError).
        config: the CEM settings (``latent_plan_config(settings)`` gives the particle planner's budget).
    """
    planner = LatentPlanner(dinowm_net(wm), config)
    t0 = time.perf_counter()
    sim, link, goal_msg, target, start_pts, errors = _box_setup(seed, goal, settle_periods, tolerance,
                                                                yaw_tolerance_deg, state)
    shown = render_goal(sim.world, planner.spec, start_pts, (target.x, target.y), target.yaw)
    planner.set_goal(shown.left, shown.right, shown.proprio)
    start_error, _ = errors()
    camera = FrameRenderer(planner.spec)
    plan_times: list[float] = []
    reached = False
    try:
        while link.commands < max_steps:
            pos_err, yaw_err = errors()
            if pos_err <= tolerance and yaw_err <= yaw_tolerance_deg:
                reached = True
                break
            left, right = camera(sim.world)
            plan = planner.command(left, right, sim.world.tool_pos().reshape(-1))
            plan_times.append(plan.compute_s)
            link.send(plan.action.cpu().numpy())
    finally:
        camera.close()
    pos_err, yaw_err = errors()
    reached = reached or (pos_err <= tolerance and yaw_err <= yaw_tolerance_deg)
    result = EpisodeResult(seed=seed, goal=goal_msg.name, reached=reached, position_error_m=pos_err,
                           yaw_error_deg=yaw_err, start_error_m=start_error, steps=link.commands,
                           planner_state=PlannerState.REACHED if reached else PlannerState.PLANNING,
                           plan_s=statistics.median(plan_times) if plan_times else 0.0,
                           wall_s=time.perf_counter() - t0)
    log.info("dinowm seed %d %s: %s, %.1f cm / %.1f deg after %d steps", seed, result.goal,
             "reached" if result.reached else "not reached", pos_err * 100, yaw_err, result.steps)
    return result


def _drive(settings: PlannerSettings, sim: Simulator, link: SimLink, dynamics_for: Callable[[Simulator], Any],
           goal: Goal, max_steps: int,
           done: Callable[[], bool] | None = None) -> tuple[Controller, list[float], dict[str, float]]:
    """Build the `pf planner` controller on ``sim``, set the goal, start, and step it until it stops,
    ``max_steps`` commands went out, or ``done()`` (the judge's verdict on the ground truth) holds.

    Returns:
        (the controller, the planning time of each step that sent a command, the link's observer's
        errors over the episode: ``Observer.take_errors``).
    """
    link.observe.take_errors()  # what it saw before this episode is not this episode's
    # the world stands still while the planner thinks here, so no snapshot goes stale: no wall-clock bounds
    loop = settings.loop.model_copy(update={"scene": "closed-loop", "arms": tuple(sim.arms), "timeout": 1e9,
                                            "snapshot_max_age": 1e9, "settle_time": 0.0, "max_steps": 0})
    ctl = Controller(loop, settings.mppi.config(len(sim.arms)), settings.cost,
                     planning_dynamics(dynamics_for(sim), settings.contact_gate, settings.plan_particles),
                     link.snapshots, link)
    ctl.set_goal(goal)
    ctl.start()
    plan_times = []
    while ctl.state == PlannerState.PLANNING and link.commands < max_steps and not (done is not None and done()):
        before = link.commands
        ctl.step()
        if link.commands > before and ctl.last_plan is not None:
            plan_times.append(ctl.last_plan.compute_s)
        elif ctl.state == PlannerState.PLANNING:  # a step that sent nothing and did not finish: a bug, not a plan
            raise RuntimeError(f"controller sent nothing: {ctl.reason}")
    return ctl, plan_times, link.observe.take_errors()


@dataclasses.dataclass
class SweepResult:
    """One grains goal's outcome (rope_sweeping, cloth_gathering; from the simulator's ground truth)."""

    seed: int
    goal: str
    reached: bool
    centroid_error_m: float  # grains' centroid to the goal's, at the end
    start_centroid_error_m: float
    chamfer_m: float  # grains to the goal cloud, at the end
    start_chamfer_m: float
    steps: int
    planner_state: str
    plan_s: float
    wall_s: float
    perception: dict[str, float] = dataclasses.field(default_factory=dict)  # as EpisodeResult's


def grain_goals() -> dict[str, Callable[[int, float], tuple[Goal, np.ndarray]]]:
    """The tasks whose closed-loop goal is a cloud of grains made by their goal generator
    (``TaskSpec.goal``: rope_sweeping, cloth_gathering), and that generator."""
    return {name: spec.goal_generator() for name, spec in TASKS.items() if spec.goal is not None}


#: ``grain_goals()`` of the tasks known at import
GRAIN_GOALS = grain_goals()


def grain_goal_maker(task: str, goal: str = "default") -> Callable[[int, float], tuple[Goal, np.ndarray]]:
    """The grains goal generator of ``task`` (``GRAIN_GOALS``), or its ``far`` one (``FAR_GRAIN_GOALS``),
    remembering the goals it made (a scripted motion of a cloth costs a minute of simulation, and the
    benchmark asks for each goal twice: to choose its seeds, then to run it); ValueError for a task or
    goal kind without one."""
    table = {"default": grain_goals(), "far": FAR_GRAIN_GOALS}.get(goal)
    if table is None or task not in table:
        known = ", ".join(f"{kind}: {', '.join(t)}" for kind, t in (("default", grain_goals()), ("far", FAR_GRAIN_GOALS)))
        raise ValueError(f"no {goal!r} grains goal for task {task!r}; known: {known}")
    return _MADE_GOALS.setdefault((task, goal), functools.lru_cache(maxsize=64)(table[task]))


_MADE_GOALS: dict[tuple[str, str], Callable[[int, float], tuple[Goal, np.ndarray]]] = {}


def run_grains_episode(task: str, settings: PlannerSettings, dynamics_for: Callable[[Simulator], Any], seed: int,
                       max_steps: int = 30, settle_periods: int = 0, tolerance: float = 0.02,
                       planner_tolerance: float = 0.005, observe: Observer | None = None,
                       goal: str = "default") -> SweepResult:
    """Run the planner on a grains task (``GRAIN_GOALS``: rope_sweeping with the rope held by both
    grippers, cloth_gathering with the cloth's edge held) for world ``seed`` towards where the
    task's unseen scripted motion left the grains, planning on the grains' cloud only
    (``goal_materials``); cloth_gathering plans in 3-D (the lift is the point).

    Success: the grains' centroid within ``tolerance`` of the goal's; the episode ends there (as a
    box episode ends when the planner reaches its pose tolerance), after ``max_steps`` commands, or
    if the planner stops itself (the grains' Chamfer distance to the goal under ``planner_tolerance``).
    ``observe`` is what the planner plans on (default the truth); ``goal`` ``far`` takes the task's
    far goals (``services.sim.goals.FAR_GRAIN_GOALS``: cloth_gathering's several-lift ones).
    """
    make_goal = grain_goal_maker(task, goal)
    spec = get_task_spec(task)
    t0 = time.perf_counter()
    sim = Simulator(task, seed)
    link = SimLink(sim, settle_periods, observe)
    goal_msg, target = make_goal(seed, planner_tolerance)
    goal_pts = torch.from_numpy(goal_msg.points)  # (K, 3)

    def errors() -> tuple[float, float]:
        return grain_errors(sim.world.particles()[sim.world.material == GRANULAR], goal_pts, target)

    start_err, start_cd = errors()
    # the task's own planning (``TaskSpec``): the goal's materials only, in 3-D where lifting is the point
    settings = settings.replace(goal_materials=list(spec.goal_materials), arm=list(sim.arms),
                                planar=settings.mppi.planar and spec.planar)
    ctl, plan_times, seen = _drive(settings, sim, link, dynamics_for, goal_msg, max_steps,
                                   done=lambda: errors()[0] <= tolerance)
    err, cd = errors()
    result = SweepResult(seed=seed, goal=goal_msg.name, reached=err <= tolerance, centroid_error_m=err,
                         start_centroid_error_m=start_err, chamfer_m=cd, start_chamfer_m=start_cd,
                         steps=link.commands, planner_state=ctl.state,
                         plan_s=statistics.median(plan_times) if plan_times else 0.0, wall_s=time.perf_counter() - t0,
                         perception=seen)
    log.info("%s seed %d %s: %s, centroid %.1f cm (from %.1f), Chamfer %.1f cm (from %.1f) after %d steps", task,
             seed, result.goal, "reached" if result.reached else "not reached", err * 100, start_err * 100, cd * 100,
             start_cd * 100, result.steps)
    return result


def run_sweep_episode(settings: PlannerSettings, dynamics_for: Callable[[Simulator], Any], seed: int,
                      max_steps: int = 30, settle_periods: int = 0, tolerance: float = 0.02,
                      planner_tolerance: float = 0.005) -> SweepResult:
    """``run_grains_episode`` on rope_sweeping."""
    return run_grains_episode("rope_sweeping", settings, dynamics_for, seed, max_steps, settle_periods, tolerance,
                              planner_tolerance)


@dataclasses.dataclass
class AreaResult(SweepResult):
    """One area goal's outcome (rope_sweeping ``--goal area``): ``SweepResult``'s figures, the
    centroid error taken to the disc's centre, plus the share of grains inside the disc."""

    start_share: float = 0.0
    share: float = 0.0


def run_area_episode(settings: PlannerSettings, dynamics_for: Callable[[Simulator], Any], seed: int,
                     max_steps: int = 30, settle_periods: int = 0, planner_tolerance: float = 0.005,
                     observe: Observer | None = None) -> AreaResult:
    """The paper's sweeping test (``services.sim.area``): from rope_sweeping's ``--layout test`` world
    ``seed``, sweep the grains into the drawn disc, planning on the grains' cloud towards the disc's
    even fill. Success: at least ``AREA_SHARE`` of the grains inside (the episode ends there, after
    ``max_steps`` commands, or when the planner stops itself, which it does at ``observe``'s share margin
    more than that by its own count)."""
    t0 = time.perf_counter()
    sim = Simulator("rope_sweeping", seed, layout=AREA_LAYOUT)
    link = SimLink(sim, settle_periods, observe)
    goal_msg, area = area_goal(seed, planner_tolerance, link.observe.share_margin)
    goal_pts = torch.from_numpy(goal_msg.points)

    def figures() -> tuple[float, float, float]:
        grains = grains_of(sim)
        err, cd = grain_errors(grains, goal_pts, area.centre)
        return area.share_inside(grains), err, cd

    start_share, start_err, start_cd = figures()
    settings = settings.replace(goal_materials=[GRANULAR], arm=list(sim.arms))
    ctl, plan_times, seen = _drive(settings, sim, link, dynamics_for, goal_msg, max_steps,
                                   done=lambda: figures()[0] >= AREA_SHARE)
    share, err, cd = figures()
    result = AreaResult(seed=seed, goal=goal_msg.name, reached=share >= AREA_SHARE, centroid_error_m=err,
                        start_centroid_error_m=start_err, chamfer_m=cd, start_chamfer_m=start_cd, steps=link.commands,
                        planner_state=ctl.state, plan_s=statistics.median(plan_times) if plan_times else 0.0,
                        wall_s=time.perf_counter() - t0, perception=seen, start_share=start_share, share=share)
    log.info("rope_sweeping area seed %d %s: %s, %.0f %% inside (from %.0f %%) after %d steps", seed, result.goal,
             "reached" if result.reached else "not reached", share * 100, start_share * 100, result.steps)
    return result
