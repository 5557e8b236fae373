"""`pf eval`: test-split metrics, tables and figures; `pf eval seeds`; `pf eval sweep`; `pf eval all`.

Registration stays light: torch and the evaluation modules are imported inside the handlers.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from pathlib import Path

from services.common.commands import add_command


def _report(command: str, run: Callable[[], object], page: Path) -> int:
    """Run ``run`` and print the page it wrote; a missing file or a bad value is the caller's
    mistake: one line on stderr and exit 2, no traceback."""
    try:
        run()
    except (FileNotFoundError, ValueError) as exc:
        print(f"{command}: {exc}", file=sys.stderr)
        return 2
    print(page.read_text(), end="")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    ev = add_command(
        sub, "eval", _eval, help="evaluate world models on a test split; paper-shaped tables and figures",
        description="`pf eval --task T --data DIR --checkpoints A B C --out DIR` computes MSE, CD and CD+HD "
        "(one-step and over a k-step rollout) on the test split and writes results.json, table.md, "
        "rollout_error.png, overlay.png and attention.png. `pf eval --results R1 R2 ... --out DIR` merges "
        "the results of several tasks into one table. Subcommands: seeds, sweep, all.")
    ev.add_argument("--task", help="task name (must match the dataset and the checkpoints)")
    ev.add_argument("--data", help="dataset folder (only its test split is read)")
    ev.add_argument("--checkpoints", nargs="+", metavar="CKPT", help="model.pt files to compare")
    ev.add_argument("--results", nargs="+", metavar="DIR", help="merge these result folders into one table")
    ev.add_argument("--interaction", nargs="+", metavar="DIR",
                    help="with --results: build the table's interaction section from these result folders "
                         "(pf eval runs on held-out evaluation sets) instead")
    ev.add_argument("--out", help="output folder")
    ev.add_argument("--k", type=int, default=5, help="rollout steps (default 5, as in the paper)")
    ev.add_argument("--stride", type=int, default=1, help="frames between window starts (default 1)")
    ev.add_argument("--device", default="cpu", help="torch device (default cpu)")
    ev.add_argument("--no-figures", action="store_true", help="skip the PNGs")
    ev.add_argument("--no-progress", action="store_true", help="no progress bars")
    ev.set_defaults(eval_parser=ev)
    ev_sub = ev.add_subparsers(dest="eval_command", metavar="COMMAND")
    _register_seeds(ev_sub)
    _register_sweep(ev_sub)
    _register_all(ev_sub)


def _logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")


def _eval(args: argparse.Namespace) -> int:
    _logging()
    if args.results:
        if not args.out:
            args.eval_parser.error("--results needs --out")
        from services.worldmodel.evaluation.runner import merge_tables

        try:
            path = merge_tables(args.results, args.out, args.interaction)
        except (FileNotFoundError, ValueError, KeyError) as exc:
            print(f"pf eval: {exc}", file=sys.stderr)
            return 2
        print(path.read_text(), end="")
        return 0
    missing = [f"--{n}" for n in ("task", "data", "checkpoints", "out") if not getattr(args, n)]
    if missing:
        args.eval_parser.error(f"missing {' '.join(missing)} (or use --results to merge tables)")
    from services.worldmodel.evaluation.metrics import EvalConfig
    from services.worldmodel.evaluation.runner import run_eval

    return _report("pf eval", lambda: run_eval(args.task, args.data, args.checkpoints, args.out,
                                               EvalConfig(k=args.k, stride=args.stride), device=args.device,
                                               figures=not args.no_figures, progress=not args.no_progress),
                   Path(args.out) / "table.md")


def _overrides(items: list[str] | None, flag: str) -> dict:
    """``["d_effect=32", "tool_edges=all"]`` -> dict, values read as JSON where they parse."""
    from services.worldmodel.cli import key_values

    return key_values(items, flag)


def _register_seeds(ev_sub: argparse._SubParsersAction) -> None:
    sd = add_command(
        ev_sub, "seeds", _seeds, help="mean and spread over training seeds, from pf eval results",
        description="Group the models of pf eval results by recipe (kind, architecture, training settings and data; "
        "seed, threads, time cap and device aside), and write seeds.md (every run, mean ± sd per recipe, "
        "\"nothing moves\", each pair of recipes: difference of means, its standard error, ratio), seeds.json and "
        "seeds.png. Two runs of one recipe with the same seed are refused.")
    sd.add_argument("--results", nargs="+", required=True, metavar="DIR", help="pf eval output folders (results.json)")
    sd.add_argument("--out", required=True, help="output folder")
    sd.add_argument("--no-figures", action="store_true", help="skip seeds.png")


def _seeds(args: argparse.Namespace) -> int:
    _logging()
    from services.worldmodel.evaluation.seeds import run_seeds

    return _report("pf eval seeds", lambda: run_seeds(args.results, args.out, figures=not args.no_figures),
                   Path(args.out) / "seeds.md")


def _register_sweep(ev_sub: argparse._SubParsersAction) -> None:
    sw = add_command(
        ev_sub, "sweep", _sweep, help="GBND top_k x max_dist sensitivity vs ParticleFormer: error, step time, memory",
        description="Train a GBND for every (top_k, max_dist) and one ParticleFormer on the same dataset with the "
        "same settings, then report test error, training step time and memory as sweep.md and sweep.png. "
        "A rerun resumes unfinished trainings.")
    sw.add_argument("--data", required=True, help="dataset folder (a multi-material task)")
    sw.add_argument("--out", required=True, help="output folder")
    sw.add_argument("--top-k", nargs="+", type=int, default=[5, 10, 15], help="top_k values (default 5 10 15)")
    sw.add_argument("--max-dist", nargs="+", type=float, default=[0.02, 0.05, 0.1],
                    help="max_dist values in metres (default 0.02 0.05 0.1)")
    sw.add_argument("--epochs", type=int, default=10, help="epochs per model (default 10)")
    sw.add_argument("--steps-per-epoch", type=int, default=40, help="steps per epoch (default 40)")
    sw.add_argument("--batch-size", type=int, default=8, help="windows per step (default 8)")
    sw.add_argument("--k", type=int, default=5, help="training rollout steps (default 5)")
    sw.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (default 1e-3)")
    sw.add_argument("--max-minutes", type=float, default=0.0, help="time cap per model (default none)")
    sw.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (default 1: steadier timings on a shared machine; 0 = torch's choice)")
    sw.add_argument("--gbnd", nargs="*", metavar="KEY=VALUE", help="GBND config overrides (e.g. d_effect=32)")
    sw.add_argument("--pf", nargs="*", metavar="KEY=VALUE", help="ParticleFormer config overrides (e.g. d_model=32)")
    sw.add_argument("--no-particleformer", action="store_true", help="GBND grid only")
    sw.add_argument("--eval-k", type=int, default=5, help="rollout steps of the test metrics (default 5)")
    sw.add_argument("--profile-steps", type=int, default=10, help="timed training steps per model (default 10)")
    sw.add_argument("--device", default="cpu", help="torch device (default cpu)")
    sw.add_argument("--no-progress", action="store_true", help="no progress bars")


def _sweep(args: argparse.Namespace) -> int:
    _logging()
    from services.worldmodel.evaluation.sweep import SweepConfig, run_sweep

    def run() -> None:
        train = {"epochs": args.epochs, "steps_per_epoch": args.steps_per_epoch, "batch_size": args.batch_size,
                 "k": args.k, "lr": args.lr, "max_minutes": args.max_minutes, "threads": args.threads,
                 "warmup_steps": min(50, args.epochs * args.steps_per_epoch // 10)}
        cfg = SweepConfig(top_k=tuple(args.top_k), max_dist=tuple(args.max_dist), train=train,
                          gbnd_net=_overrides(args.gbnd, "--gbnd"), pf_net=_overrides(args.pf, "--pf"),
                          particleformer=not args.no_particleformer, eval_k=args.eval_k,
                          profile_steps=args.profile_steps)
        run_sweep(args.data, args.out, cfg, device=args.device, progress=not args.no_progress)

    return _report("pf eval sweep", run, Path(args.out) / "sweep.md")


def _register_all(ev_sub: argparse._SubParsersAction) -> None:
    from services.worldmodel.cli import PRESETS
    from services.worldmodel.evaluation.pipeline import ALL_TASKS, KNOWN_KINDS

    al = add_command(
        ev_sub, "all", _all, help="regenerate data from seeds, train every model per task, rebuild the whole table",
        description="For each task: pf datagen (from --seed), pf data check, pf train for each model kind (reusing "
        "a finished model.pt unless --retrain; resuming an interrupted one), pf eval; then one merged table.md. "
        "Extra pf train flags go after --train-args.")
    al.add_argument("--out", default="results/cpu-small",
                    help="report folder (default results/cpu-small: results/table.md is the cpu preset's table)")
    al.add_argument("--data-dir", default="data", help="dataset root, one folder per task (default data)")
    al.add_argument("--models-dir", default="models", help="checkpoint root, <task>/<kind>/ (default models)")
    al.add_argument("--tasks", nargs="+", default=list(ALL_TASKS), choices=ALL_TASKS, help="tasks (default all 7)")
    al.add_argument("--kinds", nargs="+", default=None, choices=KNOWN_KINDS,
                    help="models for every task (default: the three particle models everywhere, and dinowm on "
                    "the multi-material tasks, as the paper's Table 1)")
    al.add_argument("--episodes", type=int, default=None,
                    help="episodes per task (default 100; box_pushing 300, the data of the model pf demo uses)")
    al.add_argument("--frames", type=int, default=30, help="frames per episode (default 30)")
    al.add_argument("--seed", type=int, default=0, help="datagen base seed (default 0)")
    al.add_argument("--workers", type=int, default=1, help="datagen worker processes (default 1)")
    al.add_argument("--k", type=int, default=5, help="rollout steps of pf eval (default 5)")
    al.add_argument("--device", default="cpu", help="pf train / pf eval device (default cpu)")
    al.add_argument("--retrain", action="store_true", help="train again even where model.pt exists")
    al.add_argument("--seeds", type=int, default=3,
                    help="training runs per model while its runs stay on the no-motion plateau, seeds 0, 1, ... "
                    "(judged on validation only; default 3; 1 = off)")
    al.add_argument("--plateau-margin", type=float, default=0.02,
                    help="a run left the plateau when its best validation loss is this fraction below that of "
                    "'nothing moves' (default 0.02)")
    al.add_argument("--preset", default="cpu-small", choices=sorted(PRESETS),
                    help="pf train --preset of every model (default cpu-small: 30 epochs x 40 steps of batch 8, "
                    "the schedule of results/cpu-small/)")
    al.add_argument("--train-args", nargs=argparse.REMAINDER, default=[],
                    help="the rest of the line is passed to every pf train (e.g. --epochs 2 --steps-per-epoch 5)")


def _all(args: argparse.Namespace) -> int:
    _logging()
    from services.worldmodel.evaluation.pipeline import CommandFailed, PipelineConfig, run_all

    try:
        cfg = PipelineConfig(out=args.out, data_dir=args.data_dir, models_dir=args.models_dir, tasks=args.tasks,
                             kinds=args.kinds, episodes=args.episodes, frames=args.frames, seed=args.seed,
                             workers=args.workers, preset=args.preset, train_args=args.train_args, eval_k=args.k,
                             retrain=args.retrain, device=args.device, seeds=args.seeds,
                             plateau_margin=args.plateau_margin)
        run_all(cfg)
    except (ValueError, CommandFailed) as exc:
        print(f"pf eval all: {exc}", file=sys.stderr)
        return 2
    print((Path(args.out) / "table.md").read_text(), end="")
    return 0
