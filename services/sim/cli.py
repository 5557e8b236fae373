"""`pf datagen`, `pf data check|show|stats` and `pf sim` (the simulated world as a service)."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from services.common.commands import add_command


def register(sub: argparse._SubParsersAction) -> None:
    dg = add_command(sub, "datagen", _datagen, help="generate a simulated dataset (one HDF5 file per episode)",
                     description="Generate episodes of one task with random interactions; resumes an "
                     "interrupted run in the same --out folder.")
    dg.add_argument("--task", required=True, help="box_pushing, rope, granular, cloth, cloth_gathering, "
                    "rope_maneuver or rope_sweeping")
    dg.add_argument("--episodes", type=int, required=True, help="episodes in the dataset")
    dg.add_argument("--out", required=True, help="dataset folder")
    dg.add_argument("--workers", type=int, default=1, help="worker processes (default 1; use one per core)")
    dg.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    dg.add_argument("--frames", type=int, default=30, help="frames per episode at 10 Hz (default 30)")
    dg.add_argument("--render", action="store_true", help="also render the stereo pair, depth, segmentation")
    dg.add_argument("--hd", action="store_true", help="render at 1280x720 instead of 640x360")
    dg.add_argument("--layout", choices=("train", "test"), default="train",
                    help="scene layout (default train): rope_sweeping's train scenes put the rope among the "
                    "grains, its test scene (the one `pf sim` and the closed loop use) the rope on one side and "
                    "the grains on the other; the other tasks have one scene for both")
    dg.add_argument("--policy", default="", metavar="NAME",
                    help="a variant of the task's data policy (default: the task's own, which the shipped data "
                    "used); rope_sweeping's scoop: half the sweeps close the grippers to 55-80 %% of the rope's "
                    "length as they drive, so the bent rope carries the grains, as the planner's area sweeps do")
    dg.add_argument("--val-fraction", type=float, default=0.1, help="share of episodes in the val split (default 0.1)")
    dg.add_argument("--test-fraction", type=float, default=0.1,
                    help="share of episodes in the test split, the last ones (default 0.1); a held-out evaluation "
                    "set for `pf eval`, which reads only the test split: --val-fraction 0 --test-fraction 0.96")
    dg.add_argument("--no-progress", action="store_true", help="no progress bar")

    data = sub.add_parser("data", help="inspect a dataset: check, show, stats", description="Dataset tools")
    data_sub = data.add_subparsers(dest="data_command", metavar="COMMAND", required=True)
    check = add_command(data_sub, "check", _check, help="verify checksums and array shapes of a dataset",
                        description="Verify every episode listed in manifest.json: present, SHA-256 "
                        "matches, arrays consistent. Exit 0 if sound, 1 otherwise.")
    check.add_argument("dir", help="dataset folder")
    show = add_command(data_sub, "show", _show, help="draw a contact sheet of frames from several episodes",
                       description="Top-down and side views of particles (coloured by material) and "
                       "tool points, several frames of several episodes, in one PNG.")
    show.add_argument("dir", help="dataset folder")
    show.add_argument("--out", required=True, help="PNG file to write")
    show.add_argument("--episodes", type=int, default=4, help="episodes (rows) to draw (default 4)")
    show.add_argument("--frames", type=int, default=5, help="frames (columns) per episode (default 5)")
    export = add_command(data_sub, "export", _export, help="write a dataset in another format (LeRobotDataset v3.0)",
                         description="Write the dataset IN as a LeRobotDataset v3.0 in OUT: parquet "
                         "frames (observation.particles (N, 3) float32, observation.material, "
                         "observation.state, action, ...), meta/info.json, stats, tasks, episodes, and "
                         "the stereo frames as video where IN was rendered (docs/interop.md).")
    export.add_argument("input", metavar="IN", help="dataset folder (with manifest.json)")
    export.add_argument("output", metavar="OUT", help="folder to write")
    export.add_argument("--format", choices=["lerobot"], default="lerobot", help="output format (default lerobot)")
    export.add_argument("--no-video", action="store_true", help="no videos, even of a rendered dataset")
    export.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    imp = add_command(data_sub, "import", _import,
                      help="read a dataset of another format (LeRobotDataset v3.0) into ours",
                      description="Read the LeRobotDataset v3.0 IN (as `pf data export` writes it) into "
                      "our layout in OUT (one HDF5 file per episode and manifest.json), so that "
                      "`pf train` trains on it. Numbers come back bit for bit; videos are not imported.")
    imp.add_argument("input", metavar="IN", help="LeRobotDataset v3.0 folder")
    imp.add_argument("output", metavar="OUT", help="dataset folder to write")
    imp.add_argument("--format", choices=["lerobot"], default="lerobot", help="input format (default lerobot)")
    imp.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    stats = add_command(data_sub, "stats", _stats, help="share of k-step windows in which each material moves",
                        description="Per material, the share of k-step windows (all splits and per "
                        "split) in which its centroid moves more than 5 mm between the window's first "
                        "and last frame, with the window counts. Reads particles/points and "
                        "particles/material only.")
    stats.add_argument("dir", help="dataset folder")
    stats.add_argument("--k", type=int, default=5, help="window length in steps (default 5, as pf eval)")
    stats.add_argument("--json", action="store_true", help="print JSON instead of the table")

    from services.common.service import add_service_command

    add_service_command(sub, "sim", "services.sim.settings:SimSettings", "services.sim.service:main",
                        prepare=_render_environment, help="run the simulated world as a service",
                        description="The simulated world: publishes ground-truth particles (and the stereo "
                        "pair with --render) every control period; serves pf/sim/<scene>/control and "
                        "pf/sim/<scene>/robot/<arm>.")


def _render_environment() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering when --render (or PF_RENDER) asks
    # Mesa's software rasteriser would take every core; one thread leaves the physics its 10 Hz.
    os.environ.setdefault("LP_NUM_THREADS", "1")


def _datagen(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.render:
        os.environ.setdefault("MUJOCO_GL", "egl")
    from services.sim.datagen import DatagenConfig, EpisodeFailures, generate
    try:
        cfg = DatagenConfig(task=args.task, episodes=args.episodes, out=args.out, workers=args.workers,
                            seed=args.seed, frames=args.frames, render=args.render,
                            width=1280 if args.hd else 640, height=720 if args.hd else 360, layout=args.layout,
                            policy=args.policy, val_fraction=args.val_fraction, test_fraction=args.test_fraction)
        man = generate(cfg, progress=not args.no_progress)
    except EpisodeFailures as exc:
        print(f"pf datagen: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        print(f"pf datagen: {exc}", file=sys.stderr)
        return 2
    print(f"{len(man['episodes'])} episodes of {man['task']} in {args.out}")
    return 0


def _check(args: argparse.Namespace) -> int:
    from services.sim.dataset import load_manifest, verify_dataset
    problems = verify_dataset(args.dir)
    for p in problems:
        print(p)
    if problems:
        print(f"{len(problems)} problem(s) in {args.dir}")
        return 1
    man = load_manifest(args.dir)
    splits = {s: sum(e["split"] == s for e in man["episodes"]) for s in ("train", "val", "test")}
    print(f"ok: {len(man['episodes'])} episodes of {man['task']} ({splits}), checksums and shapes verified")
    return 0


def _stats(args: argparse.Namespace) -> int:
    import json

    from services.sim.stats import dataset_stats, stats_table
    try:
        stats = dataset_stats(args.dir, k=args.k)
    except (FileNotFoundError, ValueError, KeyError, OSError) as exc:
        print(f"pf data stats: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(stats, indent=1) if args.json else stats_table(stats), end="\n" if args.json else "")
    return 0


def _show(args: argparse.Namespace) -> int:
    from services.sim.sheet import contact_sheet
    try:
        path = contact_sheet(args.dir, args.out, episodes=args.episodes, frames=args.frames)
    except (FileNotFoundError, ValueError) as exc:
        print(f"pf data show: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


def _export(args: argparse.Namespace) -> int:
    from services.sim.lerobot import export_lerobot
    try:
        info = export_lerobot(args.input, args.output, video=not args.no_video, overwrite=args.overwrite)
    except (OSError, ValueError, RuntimeError) as exc:
        print(f"pf data export: {exc}", file=sys.stderr)
        return 1
    videos = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    print(f"LeRobotDataset {info['codebase_version']} in {args.output}: {info['total_episodes']} episodes, "
          f"{info['total_frames']} frames at {info['fps']} fps, {info['total_tasks']} task(s)")
    for key, f in info["features"].items():
        print(f"  {key:<26} {f['dtype']:<8} {tuple(f['shape'])}")
    if not videos:
        print("  (no video: the dataset was not rendered, or --no-video)")
    return 0


def _import(args: argparse.Namespace) -> int:
    from services.sim.lerobot import import_lerobot
    try:
        manifest = import_lerobot(args.input, args.output, overwrite=args.overwrite)
    except (OSError, ValueError, KeyError) as exc:
        print(f"pf data import: {exc}", file=sys.stderr)
        return 1
    splits = {s: sum(e["split"] == s for e in manifest["episodes"]) for s in ("train", "val", "test")}
    print(f"{len(manifest['episodes'])} episodes of {manifest['task']} in {args.output} ({splits}); "
          f"`pf data check {args.output}` verifies them")
    return 0
