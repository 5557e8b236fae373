"""Closed-loop benchmark: goals reached per planner model (the paper's Fig. 5 in numbers).

    python bench/closed_loop.py [--task box_pushing|rope_sweeping|cloth_gathering] [--goals 10]
                                [--models particleformer-cpu,gbnd-cpu,particleformer-cd-cpu,oracle,dinowm]
                                [--checkpoint-dir models/<task>] [--fallback PF.pt] [--truth]
                                [--goal default|far|area] [--max-steps 30] [--steps-per-cm 0]
                                [--settle 2] [--per-goal]
                                [--planner-flags "--samples 32 --iterations 1 --horizon 5"]

The planner plans on what the robot sees (the default): each step the rig's stereo pair is
rendered from the simulator (``MUJOCO_GL=egl``), the task's perception pipeline
(``services/perception/configs/<task>.yaml``, as `pf up` runs it) turns it into the cloud the
planner gets, the tools placed from the arms' poses (``services.evaluation.perceived.PerceivedView``),
all in process, the world waiting for the planner; a box goal then asks the planner for 0.7 cm and
2 deg less than the verdict's tolerances, as `pf demo` does. Each step also measures perception's own
error: per object the Chamfer distance of its perceived cloud to its ground-truth particles (the
"perception CD" columns: the median over the steps, mm; two perfect draws of 150 points on one box
are already 8-18 mm apart by it), and the steps it was not seen. ``--truth`` plans on the
simulator's ground-truth particles instead (the earlier rows). The judge always reads the truth.
``oracle`` always plans on the truth: it simulates from MuJoCo's own state, which no cloud gives.

Each goal is an episode of the in-process closed loop (``services/evaluation/closed_loop.py``): the
`pf planner` controller on the real MuJoCo box_pushing world, world seed = goal seed, the demo
layout (box at the table centre, pusher 8 cm beyond it), a random unseen goal drawn as `pf demo`
draws it (4-8 cm ahead within +-30 deg, turned by up to +-10 deg), success = ground-truth position
within 2 cm and yaw within 10 deg, at most ``--max-steps`` commands. The planner runs with the
launcher's CPU budget for the task (``services.launcher.system.task_planner_flags``) unless ``--planner-flags``
says otherwise. Learned models come from ``<checkpoint-dir>/<model>/model.pt`` (the `pf eval
all` layout; ``<checkpoint-dir>/<model>.pt`` also works; by default each kind's shipped ``-cpu`` folder,
``default_rows``) (missing ones are
skipped with a note; ``--fallback`` stands in for a missing ParticleFormer); ``oracle`` plans with
the simulator itself (``services/sim/oracle.py``). One torch thread.

``dinowm`` (box_pushing only, a default row there) plans as DINO-WM plans, in its latent space:
CEM over the predictor's rollouts from the current frame's features, cost = feature distance to
the goal image's (the goal pose rendered: box at the goal, pusher just behind it), with the same
samples x horizon x iterations, per-axis step limit and seed as the particle planner's flags
(``services.evaluation.closed_loop.run_latent_box_episode``, ``services/worldmodel/dinowm/plan.py``);
the same goals, judge, step limit and settle periods.

``--task rope_sweeping`` is the multi-material case (a rope held by two grippers, 100 grains):
world seed = goal seed, the task's own random layout, the goal where a scripted sweep the planner
never sees leaves the grains (both grippers 18 cm in a straight line within +-20 deg of the
direction to the pile; draws that move the pile's centroid less than 3 cm are redrawn;
``services.sim.goals.sweep_goal``; a world where no draw does is skipped, with a note,
and the next seed taken); the planner compares only the grains with it; success = the grains'
centroid within 2 cm of the goal's.

``--task rope_sweeping --goal area`` is the paper's sweeping test (``services/sim/area.py``): the world
of the goal seed in the unseen test layout (the rope on one side, the grains on the other; the
models train on the rope among the grains), a disc of 10 cm radius whose centre lies 8 cm beyond
the pile's centroid, away from the rope (within +-15 deg), wholly inside the grippers' reach;
the planner gets the disc's even fill as its goal cloud; success = at least 80 % of the grains
inside the disc (the episode ends there); worlds where no draw gives a reachable disc with less
than half the grains inside at the start are skipped, with a note.

``--goal far`` is the paper's harder goals. box_pushing: 10-20 cm away within +-30 deg of straight
ahead, turned by up to +-60 deg (``services.sim.goals.DRAWN_GOALS``), the same success rule (within
2 cm and 10 deg) and at most 60 steps unless ``--max-steps`` says otherwise; the planner's re-approach
(``--reapproach``, on) takes the pusher round to another side as the turn needs. cloth_gathering:
several lifts of the held cloth (``services.sim.goals.gather_far_goal``), the grains' centroid 6-10 cm
from the start, the same rule as its default goals.

``--task cloth_gathering`` is the paper's third control task: the gripper holds the cloth's edge
(where world seed's episode grasped it) with 80 grains on the cloth; the goal is where a scripted
lift the planner never sees leaves the grains (up 7-13 cm, then 0-5 cm level within +-45 deg of
the direction to the grains; ``services.sim.goals.gather_goal``); the planner plans in
3-D on the grains' cloud; success = the grains' centroid within 2 cm of the goal's.

Prints one Markdown table: success rate, median final errors, median steps of the successful
episodes, median planning time per step.
"""

from __future__ import annotations

import argparse
import logging
import shlex
import shutil
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common.settings import settings_from_flags  # noqa: E402
from services.launcher.system import shipped_model, task_planner_flags  # noqa: E402
from services.evaluation.closed_loop import (GRAIN_GOALS, AreaResult, EpisodeResult, SweepResult,  # noqa: E402
                                             grain_goal_maker, latent_plan_config, run_area_episode, run_box_episode,
                                             run_grains_episode, run_latent_box_episode)
from services.evaluation.perceived import TruthView, describe_errors, make_observer  # noqa: E402
from services.planner.dynamics import LocalDynamics  # noqa: E402
from services.planner.settings import PlannerSettings  # noqa: E402
from services.sim.area import AREA_OFFSET, AREA_RADIUS, AREA_SHARE, area_goal  # noqa: E402
from services.sim.goals import DRAWN_GOALS, FAR_GRAIN_GOALS  # noqa: E402

FAR_GRAIN_TASKS = tuple(FAR_GRAIN_GOALS)
from services.sim.oracle import SimOracle  # noqa: E402

KINDS = ("particleformer", "gbnd", "particleformer-cd")  # the learned particle models of the default rows
LATENT_MODELS = ("dinowm",)  # image models: planned in their latent space, box_pushing only (a default row there)
LATENT_NOTE = "DINO-WM design, encoder trained here; latent cost vs goal image"


def default_rows(checkpoint_dir: Path) -> list[str]:
    """The rows run when ``--models`` names none: per kind the folder `pf demo` would take for it
    (``services.launcher.system.shipped_model``: its ``-cpu`` one where the task ships it, else the
    results table's ``cpu-small``), then the oracle."""
    return [shipped_model(checkpoint_dir, k) for k in KINDS] + ["oracle"]


def planner_settings(flags: list[str], model: str) -> PlannerSettings:
    """PlannerSettings from `pf planner` flags, read as `pf planner` reads them, with no HTTP API."""
    return settings_from_flags(PlannerSettings, flags, model=model, http_port=0)


def checkpoint_path(model: str, args: argparse.Namespace) -> Path:
    """``<checkpoint-dir>/<model>/model.pt`` or ``<checkpoint-dir>/<model>.pt``, whichever exists (else the first)."""
    base = Path(args.checkpoint_dir)
    return next((p for p in (base / model / "model.pt", base / f"{model}.pt") if p.is_file()), base / model / "model.pt")


def latent_model(model: str, args: argparse.Namespace):
    """(loaded DINO-WM, row note) or (None, why skipped)."""
    if args.task != "box_pushing":
        return None, f"latent planning is for box_pushing's pose goals, not {args.task}"
    path = checkpoint_path(model, args)
    if not path.is_file():
        return None, f"no checkpoint at {path}"
    from services.worldmodel.dinowm.plan import load_dinowm

    return load_dinowm(path), f"{LATENT_NOTE} ({path})"


def dynamics_factory(model: str, args: argparse.Namespace):
    """(factory ``sim -> dynamics``, checkpoint note) or (None, why skipped)."""
    if model == "oracle":
        return (lambda sim: LocalDynamics(SimOracle(sim.world, max_step=sim.max_step))), "MuJoCo itself"
    path = checkpoint_path(model, args)
    if not path.is_file() and model in ("particleformer", "particleformer-cpu") and args.fallback:
        copy = Path(args.work) / "particleformer.pt"  # the fallback may be rewritten by a training run
        copy.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(args.fallback, copy)
        path = copy
    if not path.is_file():
        return None, f"no checkpoint at {path}"
    from services.worldmodel.checkpoint import load_world_model

    wm = load_world_model(path, device=args.device)
    return (lambda sim: LocalDynamics(wm, args.device)), str(path)


def summary_row(model: str, note: str, results: list[EpisodeResult] | list[SweepResult]) -> str:
    ok = [r for r in results if r.reached]
    med = statistics.median
    steps = f"{med([r.steps for r in ok]):.0f}" if ok else "-"
    if isinstance(results[0], AreaResult):
        errors = (f"{med([r.share for r in results]) * 100:.0f} "
                  f"| {med([r.centroid_error_m for r in results]) * 100:.1f}")
    elif isinstance(results[0], SweepResult):
        errors = (f"{med([r.centroid_error_m for r in results]) * 100:.1f} "
                  f"| {med([r.chamfer_m for r in results]) * 100:.1f}")
    else:
        errors = f"{med([r.position_error_m for r in results]) * 100:.1f} | {med([r.yaw_error_deg for r in results]):.1f}"
    return (f"| {model} | {len(ok)}/{len(results)} ({100 * len(ok) / len(results):.0f}%) | {errors} "
            f"| {steps} | {med([r.plan_s for r in results]):.2f} | {perception_medians(results)} | {note} |")


def perception_medians(results: list[EpisodeResult] | list[SweepResult]) -> str:
    """Per object, the median over the episodes of their median perception Chamfer (mm), and the
    steps perception missed it in all; ``-`` on the truth."""
    names = {k for r in results for k in r.perception}
    merged = {k: (sum if k.startswith("absent:") else statistics.median)([r.perception[k] for r in results
                                                                          if k in r.perception]) for k in sorted(names)}
    return describe_errors(merged)


def goal_row(model: str, r: EpisodeResult | SweepResult) -> str:
    if isinstance(r, AreaResult):
        errors = f"{r.start_share * 100:.0f} | {r.share * 100:.0f} | {r.centroid_error_m * 100:.1f}"
    elif isinstance(r, SweepResult):
        errors = (f"{r.start_centroid_error_m * 100:.1f} | {r.centroid_error_m * 100:.1f} "
                  f"| {r.start_chamfer_m * 100:.1f} | {r.chamfer_m * 100:.1f}")
    else:
        errors = f"{r.start_error_m * 100:.1f} | {r.position_error_m * 100:.1f} | {r.yaw_error_deg:.1f}"
    return (f"| {model} | {r.goal} | {'yes' if r.reached else 'no'} | {errors} | {r.steps} | {r.plan_s:.2f} "
            f"| {describe_errors(r.perception)} |")


def goal_seeds(task: str, first: int, count: int, notes: list[str], goal: str = "default") -> list[int]:
    """``count`` world seeds from ``first`` on; for the grains tasks, those with a valid goal (noted)."""
    if goal == "area":
        make = area_goal
    elif task in GRAIN_GOALS:
        make = grain_goal_maker(task, goal)
    else:
        return list(range(first, first + count))
    seeds, seed = [], first
    while len(seeds) < count:
        try:
            make(seed, 0.005)
            seeds.append(seed)
        except RuntimeError as exc:
            notes.append(f"skipped: {exc}")
        seed += 1
    return seeds


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="box_pushing", choices=("box_pushing", *GRAIN_GOALS))
    parser.add_argument("--goals", type=int, default=10, help="goals (seeds 0..N-1) per model")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--models", default=None,
                        help="comma-separated folders of --checkpoint-dir (NAME/model.pt: particleformer-cpu, "
                             "gbnd-cpu, particleformer-cd-cpu are the shipped `cpu` preset, particleformer, gbnd, "
                             "particleformer-cd the results table's cpu-small), oracle (MuJoCo as the model) or "
                             f"{', '.join(LATENT_MODELS)} (default: each kind's -cpu folder where the task ships one, "
                             "else its cpu-small one, the oracle, and dinowm on box_pushing)")
    parser.add_argument("--checkpoint-dir", default="", help="default models/<task>")
    parser.add_argument("--fallback", default="", help="ParticleFormer checkpoint used when the shipped one is missing")
    parser.add_argument("--work", default="/tmp/closedloop", help="where the fallback is copied")
    parser.add_argument("--max-steps", type=int, default=None, help="default 30; 60 for box_pushing's --goal far")
    parser.add_argument("--steps-per-cm", type=float, default=0.0,
                        help="box_pushing: each goal may take this many steps per cm of the box's start distance "
                             "from it, where that is more than --max-steps (0: --max-steps for every goal)")
    parser.add_argument("--settle", type=int, default=2, help="idle control periods after each command")
    parser.add_argument("--planner-flags", default=None,
                        help="`pf planner` flags (default: the launcher's for the task, "
                             "services.launcher.system.task_planner_flags)")
    parser.add_argument("--goal", choices=("default", "far", "area"), default="default",
                        help="'far': the paper's harder goals (box_pushing, cloth_gathering; above); 'area' "
                             "(rope_sweeping) the paper's sweeping test (services/sim/area.py: from the test layout, at "
                             "least 80 %% of the grains into a 10 cm disc 8 cm beyond the pile); default: the task's "
                             "goals above")
    parser.add_argument("--truth", action="store_true",
                        help="plan on the simulator's ground-truth particles, not on perception's clouds")
    parser.add_argument("--per-goal", action="store_true", help="also print one row per goal")
    parser.add_argument("--device", default="cpu", help="torch device of the learned particle models (default cpu)")
    args = parser.parse_args(argv)
    if args.goal == "area" and args.task != "rope_sweeping":
        parser.error("--goal area is rope_sweeping's")
    if args.goal == "far" and args.task not in ("box_pushing", *FAR_GRAIN_TASKS):
        parser.error(f"--goal far is for box_pushing and {', '.join(FAR_GRAIN_TASKS)}")
    if args.max_steps is None:
        args.max_steps = 60 if (args.task, args.goal) == ("box_pushing", "far") else 30
    args.checkpoint_dir = args.checkpoint_dir or f"models/{args.task}"
    if args.models is None:
        rows = default_rows(Path(args.checkpoint_dir)) + (list(LATENT_MODELS) if args.task == "box_pushing" else [])
        args.models = ",".join(rows)
    if args.planner_flags is None:
        args.planner_flags = " ".join(task_planner_flags(args.task, args.goal))
    return args


def run_episode(args: argparse.Namespace, model: str, factory, settings: PlannerSettings, seed: int, observe):
    """One goal's episode for ``model`` as the flags ask."""
    steps, settle = args.max_steps, args.settle
    if model in LATENT_MODELS:
        return run_latent_box_episode(factory, latent_plan_config(settings), seed, max_steps=steps,
                                      settle_periods=settle)
    if model == "oracle":  # it simulates from MuJoCo's live state: only the truth is that state
        observe = TruthView()
    if args.goal == "area":
        return run_area_episode(settings, factory, seed, max_steps=steps, settle_periods=settle, observe=observe)
    if args.task in GRAIN_GOALS:
        return run_grains_episode(args.task, settings, factory, seed, max_steps=steps, settle_periods=settle,
                                  observe=observe, goal=args.goal)
    goal = "far" if args.goal == "far" else "random"
    return run_box_episode(settings, factory, seed, goal=goal, max_steps=steps, settle_periods=settle,
                           observe=observe, steps_per_cm=args.steps_per_cm)


def success_rule(args: argparse.Namespace) -> str:
    if args.goal == "area":
        return (f"at least {AREA_SHARE * 100:.0f} % of the grains inside a {AREA_RADIUS * 100:.0f} cm disc "
                f"{AREA_OFFSET * 100:.0f} cm beyond the pile (test layout)")
    if args.task in GRAIN_GOALS:
        rule = "grains' centroid within 2 cm of the goal's"
        return rule + ("; goals: several lifts, the grains' centroid 6-10 cm from the start" if args.goal == "far"
                       else "")
    (d0, d1), (a0, a1), (t0, t1) = DRAWN_GOALS["far" if args.goal == "far" else "random"]
    return (f"within 2 cm and 10 deg; goals {d0 * 100:.0f}-{d1 * 100:.0f} cm away within {a0:+.0f}..{a1:+.0f} deg "
            f"of straight ahead, turned by {t0:+.0f}..{t1:+.0f} deg")


def print_tables(args: argparse.Namespace, seeds: list[int], rows: list[str], notes: list[str],
                 per_goal: list[str]) -> None:
    sweep, area = args.task in GRAIN_GOALS, args.goal == "area"
    seen = "ground-truth particles" if args.truth else "perception's clouds of the rendered stereo pair"
    if not args.truth and "oracle" in args.models.split(","):
        seen += " (the oracle's row: the truth)"
    budget = f"at most {args.max_steps} steps"
    if args.steps_per_cm and not sweep:
        budget = f"at most max({args.max_steps}, {args.steps_per_cm:g} x the start distance in cm) steps"
    print(f"\n{args.task} closed loop on {seen}: {args.goals} random unseen {args.goal} goals (seeds "
          f"{', '.join(map(str, seeds))}), `pf planner {args.planner_flags}`, {budget}, "
          f"success = {success_rule(args)}\n")
    errors = ("final centroid err. cm (median) | final grains Chamfer cm (median)" if sweep
              else "final pos. err. cm (median) | final yaw err. deg (median)")
    if area:
        errors = "grains inside at the end % (median) | final centroid to the disc's centre cm (median)"
    print(f"| model | success | {errors} | steps (median, successes) | plan s/step (median) "
          f"| perception CD mm (median; steps unseen) | checkpoint |")
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    for n in notes:
        print(f"\n- {n}")
    if not args.per_goal:
        return
    if area:
        head = "inside at the start % | inside at the end % | final centroid to the centre cm"
    elif sweep:
        head = "start centroid err. cm | final centroid err. cm | start Chamfer cm | final Chamfer cm"
    else:
        head = "start err. cm | final pos. err. cm | final yaw err. deg"
    print(f"\n| model | goal | reached | {head} | steps | plan s | perception CD mm |")
    print("|" + "---|" * (head.count("|") + 7))
    print("\n".join(per_goal))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING)
    flags = shlex.split(args.planner_flags)
    notes: list[str] = []
    seeds = goal_seeds(args.task, args.first_seed, args.goals, notes, args.goal)
    observe = make_observer(args.task, perceived=not args.truth)
    rows, per_goal = [], []
    for model in [m.strip() for m in args.models.split(",") if m.strip()]:
        factory, note = (latent_model if model in LATENT_MODELS else dynamics_factory)(model, args)
        if factory is None:
            notes.append(f"{model}: skipped ({note})")
            continue
        if model == "oracle" and not args.truth:
            note += "; plans on the truth (it simulates from MuJoCo's live state)"
        settings = planner_settings(flags, model)
        results = []
        for seed in seeds:
            results.append(run_episode(args, model, factory, settings, seed, observe))
            per_goal.append(goal_row(model, results[-1]))
            print(per_goal[-1], file=sys.stderr, flush=True)
        rows.append(summary_row(model, note, results))
    print_tables(args, seeds, rows, notes, per_goal)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
