"""`pf perception` (the service) and `pf perceive` (the pipeline over a rendered dataset).

Registration stays light: OpenCV, open3d and torch are imported inside the handlers.
"""

from __future__ import annotations

import argparse
import json
import sys

from services.common.commands import add_command


def register(sub: argparse._SubParsersAction) -> None:
    from services.common.service import add_service_command

    add_service_command(
        sub, "perception", "services.perception.settings:PerceptionSettings", "services.perception.service:main",
        help="stereo frames -> per-object particle snapshots on pf/particles/<scene>",
        description="Perceive stereo frames from the simulator (pf/camera/<cam>/stereo), a replay folder or "
        "a ZED-2i over UVC: rectify, mask, SGBM disparity, back-project, filter outliers, sample a fixed "
        "budget per object; publish ParticleSnapshot on pf/particles/<scene> and serve the newest as a "
        "queryable there. Stale frames are dropped, bad frames counted; stats on pf/stats/perception/<id>.")

    perceive = add_command(
        sub, "perceive", _perceive, help="run the perception pipeline over a rendered dataset (stores perceived/*)",
        description="For every episode with render/ data: perceive each frame and store perceived/points, "
        "perceived/valid, perceived/material in the episode file (manifest checksums updated). "
        "--eval prints Chamfer per object (median over frames) and mask IoU against the ground truth.")
    perceive.add_argument("--data", required=True, metavar="DIR", help="dataset folder (manifest.json)")
    perceive.add_argument("--objects", metavar="FILE", default=None,
                          help="perception config YAML or a shipped one's name (a sim task, e.g. rope); "
                          "default: the episode's objects, sim masks, budgets = ground-truth particle counts")
    perceive.add_argument("--masks", choices=["hsv", "sim", "onnx"], default=None,
                          help="override the config's mask provider")
    perceive.add_argument("--eval", action="store_true", help="report accuracy against the ground truth")
    perceive.add_argument("--no-write", action="store_true", help="do not modify the episode files")
    perceive.add_argument("--limit", type=int, default=None, help="at most this many episodes")
    perceive.add_argument("--split", choices=["train", "val", "test"], default=None, help="only this split")
    perceive.add_argument("--json", metavar="FILE", default=None, help="also write the accuracy table as JSON")
    perceive.add_argument("--log-level", default="INFO", help="logging level")


def _perceive(args: argparse.Namespace) -> int:
    from services.common.logs import setup_logging
    from services.perception.config import PerceptionConfig, load_config
    from services.perception.offline import perceive_dataset

    setup_logging(args.log_level.upper(), False, "perceive")
    config = None
    try:
        if args.objects:
            config = load_config(args.objects)
            if args.masks:
                config = PerceptionConfig.from_dict({**config.to_dict(), "masks": args.masks})
        elif args.masks not in (None, "sim"):
            print("pf perceive: --masks hsv/onnx needs --objects FILE with colour ranges or classes", file=sys.stderr)
            return 2
        acc = perceive_dataset(args.data, config, evaluate=args.eval, write=not args.no_write,
                               limit=args.limit, split=args.split)
    except (OSError, ValueError) as exc:
        print(f"pf perceive: {exc}", file=sys.stderr)
        return 1
    if args.eval:
        rows = acc.table()
        print("median over frames; chamfer: to the ground-truth particles; oracle: the same for rendered depth + "
              "sim masks through the same stages; surface: mean distance of the particles to the oracle's surface; "
              "dense: the full-resolution cloud (before sampling) to the simulator's dense surface, and the oracle's; "
              "seen: fraction of that surface the camera sees")
        print(f"{'object':<12}{'chamfer mm':>11}{'p90':>7}{'oracle':>8}{'surface':>10}{'dense':>8}{'d.orcl':>8}{'seen':>6}"
              f"{'IoU':>7}{'IoU min':>8}"
              f"{'|dz| mm':>8}{'valid':>7}{'frames':>7}{'absent':>7}")
        for r in rows:
            print(f"{r['object']:<12}{r['chamfer_mm']:>11.2f}{r['chamfer_p90_mm']:>7.2f}{r['oracle_mm']:>8.2f}"
                  f"{r['surface_mm']:>10.2f}{r['dense_mm']:>8.2f}{r['dense_oracle_mm']:>8.2f}{r['visible']:>6.2f}{r['iou']:>7.3f}{r['iou_min']:>8.3f}{r['depth_err_mm']:>8.2f}"
                  f"{r['depth_valid']:>7.2f}{r['frames']:>7d}{r['absent']:>7d}")
        if args.json:
            with open(args.json, "w") as f:
                json.dump(rows, f, indent=1)
    return 0
