"""Closed-loop benchmark: goals reached per planner model (the paper's Fig. 5 in numbers).

    python bench/closed_loop.py [--task box_pushing|rope_sweeping|cloth_gathering] [--goals 10]
                                [--models particleformer,gbnd,particleformer-cd,oracle,dinowm]
                                [--checkpoint-dir models/<task>] [--fallback PF.pt]
                                [--max-steps 30] [--settle 2] [--per-goal]
                                [--planner-flags "--samples 32 --iterations 1 --horizon 5"]

Each goal is an episode of the in-process closed loop (``services/evaluation/closed_loop.py``): the
`pf planner` controller on the real MuJoCo box_pushing world, world seed = goal seed, the demo
layout (box at the table centre, pusher 8 cm beyond it), a random unseen goal drawn as `pf demo`
draws it (4-8 cm ahead within +-30 deg, turned by up to +-10 deg), success = ground-truth position
within 2 cm and yaw within 10 deg, at most ``--max-steps`` commands. The planner runs with the
launcher's CPU budget for the task (``services.launcher.system.task_planner_flags``) unless ``--planner-flags``
says otherwise. Learned models come from ``<checkpoint-dir>/<model>/model.pt`` (the `pf eval
all` layout; ``<checkpoint-dir>/<model>.pt`` also works) (missing ones are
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

from services.launcher.system import task_planner_flags  # noqa: E402
from services.evaluation.closed_loop import (GRAIN_GOALS, AreaResult, EpisodeResult, SweepResult,  # noqa: E402
                                             latent_plan_config, run_area_episode, run_box_episode, run_grains_episode,
                                             run_latent_box_episode)
from services.planner.dynamics import LocalDynamics  # noqa: E402
from services.planner.settings import PlannerSettings  # noqa: E402
from services.sim.area import AREA_OFFSET, AREA_RADIUS, AREA_SHARE, area_goal  # noqa: E402
from services.sim.oracle import SimOracle  # noqa: E402

MODELS = ("particleformer", "gbnd", "particleformer-cd", "oracle")  # the default rows; any folder of --checkpoint-dir works
LATENT_MODELS = ("dinowm",)  # image models: planned in their latent space, box_pushing only (a default row there)
LATENT_NOTE = "DINO-WM design, encoder trained here; latent cost vs goal image"


def planner_settings(flags: list[str], model: str) -> PlannerSettings:
    """PlannerSettings from `pf planner` flags (``--name value`` pairs) with no HTTP API."""
    if len(flags) % 2:
        raise SystemExit(f"--planner-flags takes --name value pairs, got {flags}")
    kwargs = {flags[i].lstrip("-").replace("-", "_"): flags[i + 1] for i in range(0, len(flags), 2)}
    return PlannerSettings(model=model, http_port=0, **kwargs)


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
    if not path.is_file() and model == "particleformer" and args.fallback:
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
            f"| {steps} | {med([r.plan_s for r in results]):.2f} | {note} |")


def goal_row(model: str, r: EpisodeResult | SweepResult) -> str:
    if isinstance(r, AreaResult):
        errors = f"{r.start_share * 100:.0f} | {r.share * 100:.0f} | {r.centroid_error_m * 100:.1f}"
    elif isinstance(r, SweepResult):
        errors = (f"{r.start_centroid_error_m * 100:.1f} | {r.centroid_error_m * 100:.1f} "
                  f"| {r.start_chamfer_m * 100:.1f} | {r.chamfer_m * 100:.1f}")
    else:
        errors = f"{r.start_error_m * 100:.1f} | {r.position_error_m * 100:.1f} | {r.yaw_error_deg:.1f}"
    return f"| {model} | {r.goal} | {'yes' if r.reached else 'no'} | {errors} | {r.steps} | {r.plan_s:.2f} |"


def goal_seeds(task: str, first: int, count: int, notes: list[str], goal: str = "default") -> list[int]:
    """``count`` world seeds from ``first`` on; for the grains tasks, those with a valid goal (noted)."""
    make = area_goal if goal == "area" else GRAIN_GOALS.get(task)
    if make is None:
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="box_pushing", choices=("box_pushing", *GRAIN_GOALS))
    parser.add_argument("--goals", type=int, default=10, help="goals (seeds 0..N-1) per model")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--models", default=None,
                        help=f"comma-separated, of {', '.join(MODELS + LATENT_MODELS)} (default: all, dinowm on "
                             "box_pushing only)")
    parser.add_argument("--checkpoint-dir", default="", help="default models/<task>")
    parser.add_argument("--fallback", default="", help="ParticleFormer checkpoint used when the shipped one is missing")
    parser.add_argument("--work", default="/tmp/closedloop", help="where the fallback is copied")
    parser.add_argument("--max-steps", type=int, default=30)
    parser.add_argument("--settle", type=int, default=2, help="idle control periods after each command")
    parser.add_argument("--planner-flags", default=None,
                        help="`pf planner` flags (default: the launcher's for the task, "
                             "services.launcher.system.task_planner_flags)")
    parser.add_argument("--goal", choices=("default", "area"), default="default",
                        help="rope_sweeping only: 'area' is the paper's sweeping test (services/sim/area.py: from the "
                             "test layout, at least 80 %% of the grains into a 10 cm disc 8 cm beyond the pile); "
                             "default: the task's goals above")
    parser.add_argument("--per-goal", action="store_true", help="also print one row per goal")
    parser.add_argument("--device", default="cpu", help="torch device of the learned particle models (default cpu)")
    args = parser.parse_args()
    if args.goal == "area" and args.task != "rope_sweeping":
        parser.error("--goal area is rope_sweeping's")
    args.checkpoint_dir = args.checkpoint_dir or f"models/{args.task}"
    if args.models is None:
        args.models = ",".join(MODELS + (LATENT_MODELS if args.task == "box_pushing" else ()))
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING)
    if args.planner_flags is None:
        args.planner_flags = " ".join(task_planner_flags(args.task))
    flags = shlex.split(args.planner_flags)
    notes: list[str] = []
    seeds = goal_seeds(args.task, args.first_seed, args.goals, notes, args.goal)
    area = args.goal == "area"
    rows, per_goal = [], []
    for model in [m.strip() for m in args.models.split(",") if m.strip()]:
        latent = model in LATENT_MODELS
        factory, note = (latent_model if latent else dynamics_factory)(model, args)
        if factory is None:
            notes.append(f"{model}: skipped ({note})")
            continue
        settings = planner_settings(flags, model)
        results = []
        for seed in seeds:
            if latent:
                r = run_latent_box_episode(factory, latent_plan_config(settings), seed, max_steps=args.max_steps,
                                           settle_periods=args.settle)
            elif area:
                r = run_area_episode(settings, factory, seed, max_steps=args.max_steps, settle_periods=args.settle)
            elif args.task in GRAIN_GOALS:
                r = run_grains_episode(args.task, settings, factory, seed, max_steps=args.max_steps,
                                       settle_periods=args.settle)
            else:
                r = run_box_episode(settings, factory, seed, max_steps=args.max_steps, settle_periods=args.settle)
            results.append(r)
            per_goal.append(goal_row(model, r))
            print(per_goal[-1], file=sys.stderr, flush=True)
        rows.append(summary_row(model, note, results))
    sweep = args.task in GRAIN_GOALS
    success = "grains' centroid within 2 cm of the goal's" if sweep else "within 2 cm and 10 deg"
    if area:
        success = (f"at least {AREA_SHARE * 100:.0f} % of the grains inside a {AREA_RADIUS * 100:.0f} cm disc "
                   f"{AREA_OFFSET * 100:.0f} cm beyond the pile (test layout)")
    print(f"\n{args.task} closed loop: {args.goals} random unseen goals (seeds {', '.join(map(str, seeds))}), "
          f"`pf planner {args.planner_flags}`, at most {args.max_steps} steps, success = {success}\n")
    errors = ("final centroid err. cm (median) | final grains Chamfer cm (median)" if sweep
              else "final pos. err. cm (median) | final yaw err. deg (median)")
    if area:
        errors = "grains inside at the end % (median) | final centroid to the disc's centre cm (median)"
    print(f"| model | success | {errors} | steps (median, successes) | plan s/step (median) | checkpoint |")
    print("|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    for n in notes:
        print(f"\n- {n}")
    if args.per_goal:
        if area:
            print("\n| model | goal | reached | inside at the start % | inside at the end % | final centroid to the "
                  "centre cm | steps | plan s |")
            print("|---|---|---|---|---|---|---|---|")
        elif sweep:
            print("\n| model | goal | reached | start centroid err. cm | final centroid err. cm | start Chamfer cm "
                  "| final Chamfer cm | steps | plan s |")
            print("|---|---|---|---|---|---|---|---|---|")
        else:
            print("\n| model | goal | reached | start err. cm | final pos. err. cm | final yaw err. deg | steps | plan s |")
            print("|---|---|---|---|---|---|---|---|")
        print("\n".join(per_goal))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
