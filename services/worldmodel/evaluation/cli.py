"""`pf eval`: test-split metrics, tables and figures; `pf eval sweep`; `pf eval all`.

Registration stays light: torch and the evaluation modules are imported inside the handlers.
"""

from __future__ import annotations

import argparse
import logging
import sys


def register(sub: argparse._SubParsersAction) -> None:
    ev = sub.add_parser(
        "eval", help="evaluate world models on a test split; paper-shaped tables and figures",
        description="`pf eval --task T --data DIR --checkpoints A B C --out DIR` computes MSE, CD and CD+HD "
        "(one-step and over a k-step rollout) on the test split and writes results.json, table.md, "
        "rollout_error.png, overlay.png and attention.png. `pf eval --results R1 R2 ... --out DIR` merges "
        "the results of several tasks into one table. Subcommands: sweep, all.")
    ev.add_argument("--task", help="task name (must match the dataset and the checkpoints)")
    ev.add_argument("--data", help="dataset folder (only its test split is read)")
    ev.add_argument("--checkpoints", nargs="+", metavar="CKPT", help="model.pt files to compare")
    ev.add_argument("--results", nargs="+", metavar="DIR", help="merge these result folders into one table")
    ev.add_argument("--out", help="output folder")
    ev.add_argument("--k", type=int, default=5, help="rollout steps (default 5, as in the paper)")
    ev.add_argument("--stride", type=int, default=1, help="frames between window starts (default 1)")
    ev.add_argument("--device", default="cpu", help="torch device (default cpu)")
    ev.add_argument("--no-figures", action="store_true", help="skip the PNGs")
    ev.add_argument("--no-progress", action="store_true", help="no progress bars")
    ev.set_defaults(func=_eval, eval_parser=ev)


def _logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")


def _eval(args: argparse.Namespace) -> int:
    _logging()
    if args.results:
        if not args.out:
            args.eval_parser.error("--results needs --out")
        from services.worldmodel.evaluation.runner import merge_tables

        try:
            path = merge_tables(args.results, args.out)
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

    try:
        cfg = EvalConfig(k=args.k, stride=args.stride)
        run_eval(args.task, args.data, args.checkpoints, args.out, cfg, device=args.device,
                 figures=not args.no_figures, progress=not args.no_progress)
    except (FileNotFoundError, ValueError) as exc:
        print(f"pf eval: {exc}", file=sys.stderr)
        return 2
    from pathlib import Path

    print((Path(args.out) / "table.md").read_text(), end="")
    return 0
