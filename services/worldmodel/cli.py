"""`pf train`: train a world model on a generated dataset.

Presets (flags given explicitly override them):

- ``cpu`` (default): the 2-core CPU preset that spends an hour per model on learning: a 3-layer
  ParticleFormer of width 64, batch 32, 60 epochs of 100 steps (192,000 five-step windows, 20x
  ``cpu-small``), k = 5, warm-up 200 steps then cosine decay to 2 % of the peak rate. About an
  hour per model on one core (``bench/train.py`` measures the rate); two models train side by
  side, one per core. One torch thread: a step of this small network is too short for a second
  OpenMP thread to pay (and on a shared machine it spins against the other jobs; measured here
  under load ~10: 1.5 s/step with 1 thread, ~20 s with 2).
- ``cpu-small``: the earlier schedule the first shipped models used (batch 8, 30 epochs of 40
  steps: 9,600 windows, 12-20 minutes), kept to reproduce their cards and for quick checks.
  2 heads and ReLU MLPs because both are cheaper on a CPU: the attention kernel's softmax costs
  heads x S^2 exponentials (one B=64, N=300 step: 3.06 s with 4 heads, 2.59 s with 2, 1 thread),
  and GELU's erf took ~10% of a step.
- ``paper``: the larger GPU setting (width 256, 8 heads, batch 64, 100 epochs of 200 steps).
  The paper does not list widths or batch sizes; these are our GPU-scale choices with its
  L = 3 layers and k = 5 steps.
"""

from __future__ import annotations

import argparse
import logging

from services.common.commands import add_command

_CPU_NET = {"d_model": 64, "n_heads": 2, "activation": "relu"}

PRESETS = {
    "cpu": {"epochs": 60, "steps_per_epoch": 100, "batch_size": 32, "lr": 1e-3, "warmup_steps": 200,
            "min_lr_ratio": 0.02, "val_windows": 256, "net": dict(_CPU_NET), "max_minutes": 0.0, "threads": 1},
    "cpu-small": {"epochs": 30, "steps_per_epoch": 40, "batch_size": 8, "lr": 1e-3, "warmup_steps": 50,
                  "val_windows": 128, "net": dict(_CPU_NET), "max_minutes": 0.0, "threads": 1},
    "paper": {"epochs": 100, "steps_per_epoch": 200, "batch_size": 64, "lr": 3e-4, "warmup_steps": 500,
              "net": {"d_model": 256, "n_heads": 8, "ffn_ratio": 4}, "max_minutes": 0.0},
}

_KINDS = ("particleformer", "particleformer-cd", "gbnd", "dinowm")
# DINO-WM's architecture per preset (its own fields; the CPU presets keep DinoWMConfig's defaults).
# paper: DINOv2-S widths, the paper's 6-layer / 16-head predictor over 3 frames, 320 x 160 frames.
_DINOWM_NETS = {"paper": {"width": 320, "height": 160, "enc_dim": 384, "enc_layers": 6, "enc_heads": 6,
                          "dec_layers": 4, "pred_dim": 384, "pred_layers": 6, "pred_heads": 16, "history": 3,
                          "ffn_ratio": 4}}


def register(sub: argparse._SubParsersAction) -> None:
    from services.common.service import add_service_command

    add_service_command(
        sub, "worldmodel", "services.worldmodel.settings:WorldModelSettings", "services.worldmodel.service:main",
        help="serve world-model rollouts over Zenoh (batched)",
        description="Serve pf/worldmodel/<model>/rollout and /info for each --model NAME=CHECKPOINT; "
        "concurrent queries are coalesced into batched forward passes on a worker thread.")
    p = add_command(
        sub, "train", _train, help="train a world model (ParticleFormer, its CD-only ablation, GBND) on a dataset",
        description="Train a world model with the k-step hybrid loss on a dataset folder written by "
        "`pf datagen`. Writes model.pt, best.pt, last.pt, log.jsonl and loss.png into --out. Rerunning "
        "the same command after an interruption resumes from --out/last.pt. Data-parallel over N processes: "
        "`torchrun --nproc-per-node N $(which pf) train ...` (gloo on the CPU, NCCL with --device cuda; "
        "--batch-size stays the global batch, split over the processes).")
    p.add_argument("--task", required=True, help="task name; must match the dataset's manifest")
    p.add_argument("--data", required=True, help="dataset folder (with manifest.json)")
    p.add_argument("--model", default="particleformer", choices=_KINDS,
                   help="particleformer (hybrid loss), particleformer-cd (Chamfer only: the paper's "
                   "'w/o Hybrid'), gbnd (graph baseline), dinowm (DINO-WM design over the rendered stereo frames, "
                   "encoder trained here; frames are rendered beside the dataset on first use); default particleformer")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS), help="hyperparameter preset (default cpu)")
    p.add_argument("--source", default="truth", choices=("truth", "perceived"),
                   help="supervise with ground-truth particles or perceived clouds (default truth)")
    p.add_argument("--epochs", type=int, help="epochs")
    p.add_argument("--steps-per-epoch", type=int, help="optimizer steps per epoch")
    p.add_argument("--batch-size", type=int, help="windows per step")
    p.add_argument("--k", type=int, help="rollout steps per window (default 5)")
    p.add_argument("--lr", type=float, help="peak learning rate")
    p.add_argument("--alpha", type=float, help="Chamfer weight of the hybrid loss (default by model)")
    p.add_argument("--temperature", type=float, help="soft-Hausdorff temperature in metres (default 0.01)")
    p.add_argument("--smooth", type=float, help="pseudo-Huber epsilon of the loss in metres (default 0.003; 0 = off)")
    p.add_argument("--d-model", type=int, help="network width")
    p.add_argument("--n-heads", type=int, help="attention heads")
    p.add_argument("--rigid-points", type=int, metavar="K",
                   help="ParticleFormer: step K particles of each rigid body and move the whole body by their "
                   "rigid fit (0 = all particles, the default; see services/worldmodel/rigid.py)")
    p.add_argument("--net", action="append", default=[], metavar="KEY=VALUE",
                   help="architecture setting, repeatable (e.g. --net top_k=10 --net max_dist=0.05 for GBND, "
                   "--net n_layers=4 for ParticleFormer); applied last")
    p.add_argument("--seed", type=int, help="seed (default 0)")
    p.add_argument("--device", help="auto (default), cpu, cuda, cuda:N")
    p.add_argument("--threads", type=int, help="torch CPU threads per process (cpu preset: 1; 0 = torch's "
                   "choice, or the cores divided among torchrun's processes)")
    p.add_argument("--max-minutes", type=float, help="stop after this long (0 = no limit)")
    p.add_argument("--loss-groups", choices=("cloud", "material"),
                   help="match the hybrid loss over the whole cloud (the paper, default) or per material "
                   "(multi-material tasks: the grains a rope pushes supervise the grains)")
    p.add_argument("--match-weight", type=float,
                   help="add this weight x each particle's distance to its own target (simulator truth only; "
                   "not the paper's loss; default 0)")
    p.add_argument("--favour-motion", type=float, metavar="SHARE",
                   help="draw this share of each batch from the windows in which every material moves (the "
                   "grains a rope pushes, a box a rope drags); default 0: uniform, as the paper")
    p.add_argument("--init", metavar="CHECKPOINT",
                   help="start from this checkpoint's weights (fine-tuning: same architecture and materials; "
                   "fresh optimizer and schedule)")
    p.add_argument("--restart", action="store_true", help="ignore --out/last.pt and start over")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--log-level", default="INFO", help="logging level (default INFO)")


def build_config(args: argparse.Namespace):
    """TrainConfig from a preset and the explicit flags."""
    from services.worldmodel.train import TrainConfig

    kw = dict(PRESETS[args.preset])
    kw["net"] = dict(kw["net"])
    flags = {"epochs": args.epochs, "steps_per_epoch": args.steps_per_epoch, "batch_size": args.batch_size,
             "k": args.k, "lr": args.lr, "alpha": args.alpha, "temperature": args.temperature, "smooth": args.smooth,
             "seed": args.seed,
             "device": args.device, "threads": args.threads, "max_minutes": args.max_minutes,
             "loss_groups": args.loss_groups, "match_weight": args.match_weight, "init": args.init,
             "favour_motion": args.favour_motion}
    kw.update({k: v for k, v in flags.items() if v is not None})
    for flag, field in ((args.d_model, "d_model"), (args.n_heads, "n_heads"), (args.rigid_points, "rigid_points")):
        if flag is not None:
            kw["net"][field] = flag
    if args.model in ("gbnd", "dinowm"):
        if args.rigid_points:
            raise ValueError(f"--rigid-points is a ParticleFormer setting; {args.model} steps every particle")
        # the ParticleFormer widths do not apply; GBND and DINO-WM keep their own defaults
        kw["net"] = dict(_DINOWM_NETS.get(args.preset, {})) if args.model == "dinowm" else {}
    kw["net"].update(parse_net_flags(args.model, args.net))
    return TrainConfig(kind=args.model, source=args.source, **kw)


def parse_net_flags(kind: str, items: list[str]) -> dict:
    """``["top_k=10", "max_dist=0.05"]`` -> ``{"top_k": 10, "max_dist": 0.05}``, checked against the
    architecture's config fields; values are read as JSON (numbers, true/false, lists) or else kept as text.

    Raises:
        ValueError: no ``=``, an unknown key, or a key set by the dataset (materials, action_dim).
    """
    import dataclasses

    from services.worldmodel.registry import get_arch, model_kind

    arch = model_kind(kind).arch
    fields = {f.name for f in dataclasses.fields(get_arch(arch).config_cls)} - {"materials", "action_dim"}
    out = {key.strip().replace("-", "_"): value for key, value in key_values(items, "--net").items()}
    for key in out:
        if key not in fields:
            raise ValueError(f"--net {key}: not a setting of {arch}; settings: {', '.join(sorted(fields))}")
    return out


def key_values(items: list[str] | None, flag: str) -> dict:
    """``["d_effect=32", "tool_edges=all"]`` -> dict, values read as JSON where they parse, else text."""
    import json

    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{flag} takes KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _train(args: argparse.Namespace) -> int:
    from services.common.logs import setup_logging

    setup_logging(args.log_level, service="train")
    log = logging.getLogger(__name__)
    from services.worldmodel.train import train

    if args.model == "dinowm":
        from services.worldmodel.dinowm.train import train
    try:
        cfg = build_config(args)
        res = train(args.data, args.out, cfg, task=args.task, restart=args.restart, progress=not args.no_progress)
    except (ValueError, FileNotFoundError) as e:
        log.error("%s", e)
        return 2
    if res.rank:
        return 0  # rank 0 reports for a data-parallel run
    m = res.metrics
    if args.model == "dinowm":
        print(f"{res.model_path}  epochs {m.get('epochs_run', len(res.history))}  best epoch {m.get('epoch')}  val "
              f"{cfg.k}-step feature MSE {m.get('val_loss', float('nan')):.5f}  (nothing moves "
              f"{m.get('val_no_motion_loss', float('nan')):.5f})")
        return 0
    print(f"{res.model_path}  epochs {m['epochs_run']}  best epoch {m['epoch']}  val CD {m['val_cd']:.5f}  "
          f"val HD {m['val_hd']:.5f}" + (f"  val MSE {m['val_mse']:.6f}" if "val_mse" in m else ""))
    return 0
