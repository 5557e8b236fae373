"""`pf demo`: the closed loop on the embedded simulator, from start to a report folder.

It starts the system (`pf up`), draws a goal the models never saw, hands it to the planner over
its HTTP API, prints one progress line per control step, and when the planner reaches the goal
(or gives up, or the time budget runs out) judges the result against the simulator's ground
truth and writes `result.json` and `report.png` into the report folder.

Ground truth: the simulator always publishes its true particles (fixed correspondence) on
`pf/particles/<scene>_truth`; with `--truth-particles` the planner also plans on them.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np
import torch

from services.common import keys
from services.common.bus import Latest
from services.common.geometry import PlanarPose, rigid_pose, wrap
from services.common.messages import GRANULAR, RIGID, ParticleSnapshot, PlannerState, SimControl, SimStatus
from services.common.tasks import TASKS as TASK_SPECS
from services.common.tasks import get_task_spec
from services.launcher.system import SystemOptions
from services.launcher.up import api_headers, install_stop_signals, running_system
from services.sim.goals import (FAR_GRAIN_GOALS, PERCEIVED_MARGIN_DEG, PERCEIVED_MARGIN_M, PERCEIVED_MARGIN_SHARE,
                                box_goal, grain_errors)

log = logging.getLogger(__name__)

@dataclasses.dataclass
class DemoOptions:
    system: SystemOptions
    goal: str = "random"
    out: Path = Path("reports/demo")
    budget_s: float = 900.0
    max_steps: int = 150
    ready_timeout: float = 180.0
    tolerance: float = 0.02
    yaw_tolerance_deg: float = 10.0
    #: how much tighter than the verdict the planner is asked to be with a perceived box (m, degrees;
    #: ``services.sim.goals.PERCEIVED_MARGIN_M``, as the closed-loop benchmark asks on perception)
    perception_margin: float = PERCEIVED_MARGIN_M
    perception_margin_deg: float = PERCEIVED_MARGIN_DEG
    #: how much more of the grains than the verdict's share an area goal asks of a planner on perception
    perception_margin_share: float = PERCEIVED_MARGIN_SHARE


@dataclasses.dataclass
class DemoGoal:
    """What one task's demo asks of the planner and how it judges the result on the ground truth.

    Attributes:
        label: the goal's name.
        body: the JSON of ``POST /goal``.
        describe: one line that says what is asked.
        errors: ``errors(snapshot) -> {name: value}`` (metres, degrees), shown per step and stored.
        reached: ``reached(errors) -> bool``, the demo's verdict.
        select: ``select(snapshot) -> (P, 3)`` the points drawn in the report (start / final).
        goal_points: (K, 3) the goal drawn in the report.
        series: ``(error name, plot label, scale)`` curves of the report.
        extra: more fields for result.json.
        max_steps: for goals the planner cannot judge itself (a cloud goal judged on a centroid): the
            demo stops the planner once ``reached`` holds or after this many steps; None: the planner
            decides (its pose tolerance is the demo's, less ``perception_margin`` for a
            perceived box).
    """

    label: str
    body: dict
    describe: str
    errors: Callable[[ParticleSnapshot], dict]
    reached: Callable[[dict], bool]
    select: Callable[[ParticleSnapshot], np.ndarray]
    goal_points: np.ndarray
    series: tuple[tuple[str, str, float], ...]
    extra: dict = dataclasses.field(default_factory=dict)
    max_steps: int | None = None


def box_demo_goal(opts: DemoOptions, first: ParticleSnapshot) -> DemoGoal:
    """box_pushing: a pose goal for the box, drawn by `draw_goal` from the pusher-to-box direction
    (``services.sim.goals.box_goal``, as the closed-loop benchmark draws it)."""
    rigid = _rigid_object(first)
    start_pts = np.array(first.points[first.object_id == rigid])
    drawn = box_goal(start_pts, np.asarray(first.ee_points), opts.goal, opts.system.seed)
    label, start, goal, (dx, dy, dyaw) = drawn.label, drawn.start, drawn.target, drawn.offset

    def errors(snap: ParticleSnapshot) -> dict:
        pos, yaw = _pose_error(start_pts, snap, rigid, goal)
        return {"pos_err": pos, "yaw_err_deg": abs(math.degrees(yaw))}

    perceived = not opts.system.truth_particles
    tolerance = opts.tolerance - (opts.perception_margin if perceived else 0.0)
    yaw_tolerance = opts.yaw_tolerance_deg - (opts.perception_margin_deg if perceived else 0.0)
    return DemoGoal(
        label=label,
        body={"object_id": int(rigid), "pose": [goal.x, goal.y, drawn.yaw],
              "tolerance": tolerance, "yaw_tolerance": math.radians(yaw_tolerance), "name": label},
        describe=f"move the box by ({dx * 100:.1f}, {dy * 100:.1f}) cm, turn {math.degrees(dyaw):.1f} deg",
        errors=errors,
        reached=lambda e: e["pos_err"] <= opts.tolerance and e["yaw_err_deg"] <= opts.yaw_tolerance_deg,
        select=lambda snap: np.array(snap.points[snap.object_id == rigid]),
        goal_points=_goal_cloud(start_pts, start, goal),
        series=(("pos_err", "position error (cm)", 100.0), ("yaw_err_deg", "yaw error (deg)", 1.0)),
        extra={"goal_offset": {"dx": dx, "dy": dy, "dyaw_deg": math.degrees(dyaw)}})


def grains_demo_goal(opts: DemoOptions, first: ParticleSnapshot) -> DemoGoal:
    """rope_sweeping and cloth_gathering: where the task's unseen scripted motion leaves the grains
    (``services.sim.goals.GRAIN_GOALS``, as the closed-loop benchmark draws them: a sweep with the held rope, a lift of the held
    cloth, for world ``--seed``; ``--goal far``: ``FAR_GRAIN_GOALS``, cloth_gathering's several lifts); judged on the
    grains' centroid."""
    task = opts.system.task
    make = FAR_GRAIN_GOALS[task] if opts.goal == "far" else get_task_spec(task).goal_generator()
    goal, target = make(opts.system.seed, SWEEP_PLANNER_TOLERANCE)
    goal_pts = torch.from_numpy(goal.points)

    def grains(snap: ParticleSnapshot) -> np.ndarray:
        return np.array(snap.points[snap.material == GRANULAR])

    def errors(snap: ParticleSnapshot) -> dict:
        centroid, cd = grain_errors(grains(snap), goal_pts, target)
        return {"centroid_err": centroid, "chamfer": cd}

    verb = "sweep the grains with the rope" if opts.system.task == "rope_sweeping" else "lift the cloth so the grains gather"
    return DemoGoal(
        label=goal.name,
        body={"points": goal.points.tolist(), "tolerance": SWEEP_PLANNER_TOLERANCE, "name": goal.name},
        describe=f"{verb} to where the goal cloud lies (the planner compares the grains only)",
        errors=errors,
        reached=lambda e: e["centroid_err"] <= opts.tolerance,
        select=grains,
        goal_points=goal.points,
        series=(("centroid_err", "grains' centroid error (cm)", 100.0), ("chamfer", "grains' Chamfer (cm)", 100.0)),
        extra={"goal_centroid": [float(v) for v in target]},
        max_steps=SWEEP_MAX_STEPS)


def area_demo_goal(opts: DemoOptions, first: ParticleSnapshot) -> DemoGoal:
    """rope_sweeping ``--goal area``: the paper's sweeping test (``services.sim.area``): sweep the grains
    of the test layout (the simulator's default world) into the disc drawn for world ``--seed``; the
    planner gets the disc as an area goal; judged on the share of grains inside."""
    from services.sim.area import AREA_SHARE, area_goal

    margin = 0.0 if opts.system.truth_particles else opts.perception_margin_share
    goal, area = area_goal(opts.system.seed, SWEEP_PLANNER_TOLERANCE, margin)

    def errors(snap: ParticleSnapshot) -> dict:
        grains = np.array(snap.points[snap.material == GRANULAR])
        return {"inside": area.share_inside(grains),
                "centroid_err": float(np.linalg.norm(grains[:, :2].mean(0) - area.centre))}

    return DemoGoal(
        label=goal.name,
        body={"area": goal.area.tolist(), "name": goal.name[:120]},
        describe=f"sweep at least {AREA_SHARE * 100:.0f} % of the grains into the disc with the rope",
        errors=errors,
        reached=lambda e: e["inside"] >= AREA_SHARE,
        select=lambda snap: np.array(snap.points[snap.material == GRANULAR]),
        goal_points=goal.points,
        series=(("inside", "grains inside the area (%)", 100.0), ("centroid_err", "grains' centroid to the "
                                                                               "area's centre (cm)", 100.0)),
        extra={"area_centre": [float(v) for v in area.centre], "area_radius_m": area.radius,
               "area_share_needed": AREA_SHARE},
        max_steps=SWEEP_MAX_STEPS)


def demo_goal_maker(task: str, goal: str) -> Callable[[DemoOptions, ParticleSnapshot], DemoGoal]:
    """The goal maker of ``task`` for ``--goal goal`` (``area``: rope_sweeping's area goal; ``far``:
    box_pushing's far goals or a grains task's ``FAR_GRAIN_GOALS``, as the benchmark's ``--goal far``)."""
    if goal == "area":
        if task != "rope_sweeping":
            raise ValueError(f"--goal area is rope_sweeping's; {task} has none")
        return area_demo_goal
    if goal == "far" and DEMO_TASKS[task][1] is grains_demo_goal and task not in FAR_GRAIN_GOALS:
        raise ValueError(f"--goal far is for box_pushing and {', '.join(FAR_GRAIN_GOALS)}; {task} has none")
    return DEMO_TASKS[task][1]


#: per task with a demo (``TaskSpec.in_demo``): how the demo lays out the world (``TaskSpec.demo_layout``: a
#: named sim state, or None for the task's own layout for --seed) and draws its goal: the task's goal
#: generator (``TaskSpec.goal``: the grains' tasks), else a pose goal for the box (box_pushing: box square to
#: the robot at the table centre, pusher 8 cm beyond it)
DEMO_TASKS: dict[str, tuple[str | None, Callable[[DemoOptions, ParticleSnapshot], DemoGoal]]] = {
    name: (spec.demo_layout, grains_demo_goal if spec.goal else box_demo_goal)
    for name, spec in TASK_SPECS.items() if spec.in_demo}
#: the planner's own stop rule for a cloud goal (grains' Chamfer, m): tight, so the demo's verdict decides
SWEEP_PLANNER_TOLERANCE = 0.005
SWEEP_MAX_STEPS = 30


def run_demo(opts: DemoOptions) -> int:
    sysopts = opts.system
    if sysopts.task not in DEMO_TASKS:
        print(f"demo: no demo for task {sysopts.task!r} yet; tasks with one: {', '.join(DEMO_TASKS)}")
        return 2
    # the episode is bounded in commands, not seconds: the world waits while the planner thinks, so a
    # loaded machine makes the demo slower, not different; the wall-clock budget is only a guard
    sysopts = dataclasses.replace(sysopts, planner_extra=(*sysopts.planner_extra, "--max-steps", str(opts.max_steps),
                                                          "--timeout", f"{opts.budget_s:g}"))
    state = DEMO_TASKS[sysopts.task][0]
    try:
        make_goal = demo_goal_maker(sysopts.task, opts.goal)
    except ValueError as exc:
        print(f"demo: {exc}")
        return 2
    stop = install_stop_signals()
    opts.out.mkdir(parents=True, exist_ok=True)
    base = f"http://127.0.0.1:{sysopts.api_port}"
    t_start = time.monotonic()
    # service logs go to a file (closed after the system stops); the terminal shows progress lines only
    with open(opts.out / "services.log", "w") as services_log, \
            running_system(sysopts, opts.ready_timeout, out=services_log) as (sup, bus, ready):
        if not ready:
            print("demo: the system did not come up; see", opts.out / "services.log")
            return 1
        truth: Latest[ParticleSnapshot] = bus.subscribe_latest(keys.particles_truth(sysopts.scene),
                                                                ParticleSnapshot)
        # start from a known layout: the task's named state, or the world of --seed as built
        bus.query(keys.sim_control(sysopts.scene), SimControl(command="reset", seed=sysopts.seed, state=state),
                  SimStatus, timeout=20.0)
        time.sleep(0.5)
        truth.updated.clear()
        truth.updated.wait(5.0)
        first = truth.wait(20.0)
        if first is None:
            print("demo: no ground-truth snapshot from the simulator")
            return 1
        goal = make_goal(opts, first)
        print(f"demo: task {sysopts.task}, goal {goal.label}: {goal.describe}")
        print(f"demo: planner status at {base}/  (JSON: {base}/status)")
        client = httpx.Client(base_url=base, timeout=5.0, headers=api_headers(sysopts))
        resp = client.post("/goal", json={**goal.body, "start": True})
        if resp.status_code >= 400:
            print(f"demo: the planner refused the goal: {resp.status_code} {resp.text}")
            return 1
        history, status_state, last_step = [], "planning", -1
        errors = goal.errors(first)
        deadline = time.monotonic() + opts.budget_s
        while time.monotonic() < deadline and not stop.is_set():
            time.sleep(sysopts_period(sysopts))
            try:
                status = client.get("/status").json()
            except httpx.HTTPError as exc:
                print(f"demo: planner API unreachable ({exc}); waiting")
                continue
            status_state = status.get("state", "?")
            errors = goal.errors(truth.get())
            step = int(status.get("iteration") or 0)
            if step != last_step:
                last_step = step
                cost = status.get("cost")
                history.append({"t": round(time.monotonic() - t_start, 2), "step": step, "cost": cost, **errors})
                print(f"step {step:4d}  state {status_state:<9} cost {_fmt(cost)}  {_describe(errors)}")
            if status_state in (PlannerState.REACHED, PlannerState.FAILED, PlannerState.STOPPED):
                break
            if goal.max_steps is not None and (goal.reached(errors) or step >= goal.max_steps):
                client.post("/stop")  # a cloud goal: the demo's verdict on the ground truth ends it
                status_state = PlannerState.REACHED if goal.reached(errors) else PlannerState.STOPPED
                break
        # the judgement is on the ground truth once the planner stopped, a moment (up to one planning
        # step) after the last step line: shown as a line of its own, which the summary repeats
        final = truth.get()
        errors = goal.errors(final)
        reached = goal.reached(errors)
        print(f"final      state {status_state:<9} {'':13}  {_describe(errors)}")
        result = {"task": sysopts.task, "model": sysopts.model, "goal": goal.label, **goal.extra,
                  "reached": bool(reached), "planner_state": status_state,
                  **{f"final_{_RESULT_NAMES.get(k, k)}": v for k, v in errors.items()},
                  "steps": last_step, "wall_time_s": round(time.monotonic() - t_start, 2),
                  "perception": not sysopts.truth_particles, "history": history, "restarts": sup.restarts()}
        (opts.out / "result.json").write_text(json.dumps(result, indent=2))
        _plot(opts.out / "report.png", goal.select(first), goal.goal_points, goal.select(final), final, history,
              goal.label, goal.series)
    print(f"demo: {'REACHED' if reached else 'NOT reached'}: {_describe(errors)}, measured after the "
          f"last step ({last_step}); report in {opts.out}")
    return 0 if reached else 1


#: result.json names of the errors (kept from the first demo's format)
_RESULT_NAMES = {"pos_err": "position_error_m", "yaw_err_deg": "yaw_error_deg", "centroid_err": "centroid_error_m",
                 "chamfer": "chamfer_m", "inside": "share_inside"}


def _describe(errors: dict) -> str:
    if "pos_err" in errors:
        return f"distance to goal {errors['pos_err'] * 100:5.2f} cm, yaw error {errors['yaw_err_deg']:5.1f} deg"
    if "inside" in errors:
        return (f"{errors['inside'] * 100:3.0f} % of the grains inside the area, centroid "
                f"{errors['centroid_err'] * 100:5.2f} cm from its centre")
    return (f"grains' centroid {errors['centroid_err'] * 100:5.2f} cm from the goal's, "
            f"Chamfer {errors['chamfer'] * 100:5.2f} cm")


def sysopts_period(opts: SystemOptions) -> float:
    return 0.1 / max(opts.real_time_factor, 1e-3)


def _rigid_object(snap: ParticleSnapshot) -> int:
    for obj in snap.objects:
        if obj.material == RIGID:
            return obj.id
    raise ValueError("the scene has no rigid object to bring to a pose")


def _pose_error(start_pts: np.ndarray, snap: ParticleSnapshot, rigid: int, goal: PlanarPose) -> tuple[float, float]:
    pts = np.asarray(snap.points[snap.object_id == rigid])
    xy, yaw = rigid_pose(start_pts, pts)
    return float(np.hypot(xy[0] - goal.x, xy[1] - goal.y)), wrap(yaw - goal.yaw)


def _goal_cloud(start_pts: np.ndarray, start: PlanarPose, goal: PlanarPose) -> np.ndarray:
    c, s = math.cos(goal.yaw), math.sin(goal.yaw)
    rel = start_pts[:, :2] - start_pts[:, :2].mean(0)
    xy = rel @ np.array([[c, s], [-s, c]]) + [goal.x, goal.y]
    return np.c_[xy, start_pts[:, 2]]


def _fmt(x) -> str:
    return f"{x:8.4f}" if isinstance(x, int | float) else f"{'-':>8}"


def _plot(path: Path, start, goal, final, last: ParticleSnapshot, history, label, series) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.8))
    ax.scatter(start[:, 0], start[:, 1], s=4, c="0.6", label="start")
    ax.scatter(goal[:, 0], goal[:, 1], s=4, c="tab:green", label="goal")
    ax.scatter(final[:, 0], final[:, 1], s=4, c="tab:blue", label="final")
    ee = np.asarray(last.ee_points)
    if len(ee):
        ax.scatter(ee[:, 0], ee[:, 1], s=6, c="tab:red", label="tool (final)")
    ax.set_aspect("equal")
    ax.set_title(f"top view, goal {label}")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    steps = [h["step"] for h in history]
    for key, name, scale in series:
        bx.plot(steps, [h[key] * scale for h in history], label=name)
    costs = [h["cost"] for h in history]
    curves = [bx]
    if any(isinstance(c, int | float) for c in costs):
        bx2 = bx.twinx()
        bx2.plot(steps, [c if isinstance(c, int | float) else np.nan for c in costs], "k--", lw=1,
                 label="planner cost (right axis)")
        bx2.set_ylabel("planner cost")
        curves.append(bx2)
    bx.set_xlabel("control step")
    # one legend for both axes (an axes' own lists only its own lines), on the top one so no curve hides it
    handles = [h for a in curves for h in a.get_legend_handles_labels()[0]]
    curves[-1].legend(handles=handles, loc="upper right", fontsize=8)
    bx.set_title("cost and error per step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
