"""k-step autoregressive training of any registered world-model architecture (paper section 3.3).

Each iteration samples random windows (random episode, random start frame t), rolls the model
out for k steps from the state at t, feeding it its own predictions, and minimises the hybrid
loss against the clouds at t+1..t+k. AdamW (decay on matrices only), linear warm-up then cosine
decay, gradient-norm clipping, one seeded ``torch.Generator`` for all sampling.

Output folder:

- ``last.pt``: checkpoint with ``training_state`` after every epoch; a rerun of the same command
  resumes from it (same sampling stream, optimizer and schedule, so the result is the one an
  uninterrupted run would give).
- ``best.pt``: weights of the epoch with the lowest validation loss.
- ``model.pt``: the final deliverable (best weights, final metrics, no training state).
- ``log.jsonl``: one line per epoch (train/val losses, CD, HD, MSE, learning rate, time).
- ``loss.png``: train and validation loss per epoch.

CPU and CUDA share this code path: the data lives on the training device as padded tensors.

Several processes (``torchrun --nproc-per-node N $(which pf) train ...``) train one model with
DistributedDataParallel, the global batch split over them (see ``distributed``); the run, its
output folder and its checkpoints are the ones one process would make.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from services.common.checks import at_least, positive
from services.sim import dataset as ds
from services.worldmodel import checkpoint as ckpt_io
from services.worldmodel import distributed
from services.worldmodel.distributed import Replicas
from services.worldmodel.data import SOURCES, EpisodeWindows, load_split
from services.worldmodel.losses import correspondence_loss, hybrid_loss, rollout_metrics
from services.worldmodel.registry import get_arch, model_kind

log = logging.getLogger(__name__)

#: what the hybrid loss matches: the whole cloud (paper Eq. 6) or each material's particles apart
LOSS_GROUPS = ("cloud", "material")


@dataclasses.dataclass
class TrainConfig:
    """Training hyperparameters (the network's own live in ``net``, a dict of config overrides).

    Attributes:
        kind: ``particleformer``, ``particleformer-cd`` or another key of ``registry.MODEL_KINDS``.
        alpha: Chamfer weight of the hybrid loss; None takes the kind's default (0.5 / 1.0).
        temperature: soft-Hausdorff temperature in metres.
        smooth: pseudo-Huber epsilon (metres) of the loss's NN distances (see ``losses``); 0 = off.
        k: rollout steps per window (paper: 5).
        batch_size: windows per iteration (the global batch: split over the processes of a
            data-parallel run, so it must be a multiple of their number).
        epochs: epochs of ``steps_per_epoch`` iterations each.
        steps_per_epoch: optimizer steps per epoch.
        lr: peak learning rate; weight_decay: AdamW decay (matrices only).
        warmup_steps: linear warm-up length; min_lr_ratio: cosine floor as a fraction of lr.
        grad_clip: max gradient norm (0 = off).
        seed: seeds the network init, the sampling stream and dropout.
        device: ``auto`` (CUDA if present), ``cpu``, ``cuda``, ``cuda:1``.
        source: ``truth`` (ground-truth particles) or ``perceived`` (perceived clouds, no correspondence).
        val_windows: fixed validation windows evaluated after every epoch.
        net: overrides of the architecture config (e.g. ``{"d_model": 128}``).
        threads: torch CPU threads per process (0 = torch's default for one process; with
            several processes on a machine, its cores divided among them).
        max_minutes: stop cleanly after this long (0 = no limit); ``model.pt`` is still written.
        loss_groups: ``cloud`` (Eq. 6 over the whole cloud, as the paper) or ``material`` (Eq. 6
            per material, averaged; see ``losses``). Validation uses the same loss.
        match_weight: weight of ``losses.correspondence_loss`` added to Eq. 6 (each particle
            against its own target; needs ``source="truth"``); 0 = the paper's loss alone.
        init: a checkpoint whose weights and normalisation a new run starts from (fine-tuning:
            same architecture and materials; optimizer and schedule start fresh); None = random init.
        favour_motion: share of each batch drawn from the train windows in which every material
            moves (``EpisodeWindows.all_materials_move``: in rope_sweeping the grains the rope pushes,
            in 33 % of its windows); 0 = uniform over all windows, as the paper. Needs ``source="truth"``.
    """

    kind: str = "particleformer"
    alpha: float | None = None
    temperature: float = 0.01
    smooth: float = 0.003
    k: int = 5
    batch_size: int = 16
    epochs: int = 40
    steps_per_epoch: int = 50
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 100
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    seed: int = 0
    device: str = "auto"
    source: str = "truth"
    val_windows: int = 256
    net: dict = dataclasses.field(default_factory=dict)
    threads: int = 0
    max_minutes: float = 0.0
    loss_groups: str = "cloud"
    match_weight: float = 0.0
    init: str | None = None
    favour_motion: float = 0.0

    def __post_init__(self) -> None:
        model_kind(self.kind)
        if self.loss_groups not in LOSS_GROUPS:
            raise ValueError(f"loss_groups must be one of {LOSS_GROUPS}, got {self.loss_groups!r}")
        if self.alpha is None:
            self.alpha = model_kind(self.kind).alpha
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")
        if self.source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}, got {self.source!r}")
        at_least(self, 1, "k", "batch_size", "epochs", "steps_per_epoch", "val_windows")
        positive(self, "temperature", "lr")
        if not 0.0 <= self.favour_motion <= 1.0:
            raise ValueError(f"favour_motion must be in [0, 1], got {self.favour_motion}")
        if self.favour_motion and self.source != "truth":
            raise ValueError("favour_motion needs source='truth' (a perceived centroid moves with what the camera sees)")
        if self.match_weight and self.source != "truth":
            raise ValueError("match_weight needs source='truth' (perceived clouds have no correspondence)")
        at_least(self, 0, "smooth", "weight_decay", "warmup_steps", "grad_clip", "threads", "max_minutes", "match_weight")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(f"min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")

    @property
    def total_steps(self) -> int:
        return self.epochs * self.steps_per_epoch


@dataclasses.dataclass
class TrainResult:
    """What ``train`` produced: paths, the per-epoch history and the final metrics (the same in
    every process of a data-parallel run; ``rank`` says which process this is)."""

    model_path: Path
    history: list[dict]
    metrics: dict
    resumed_from_epoch: int
    rank: int = 0


def resolve_device(device: str) -> torch.device:
    """``auto`` (CUDA if present), ``cpu``, ``cuda``, ``cuda:1`` as a device of one process."""
    return distributed.resolve_device(device, Replicas())


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to 1, then cosine decay to ``min_lr_ratio`` at ``total_steps``."""
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    span = max(1, cfg.total_steps - cfg.warmup_steps)
    progress = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def make_optimizer(net: torch.nn.Module, cfg: TrainConfig) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    decay = [p for p in net.parameters() if p.requires_grad and p.dim() >= 2]
    no_decay = [p for p in net.parameters() if p.requires_grad and p.dim() < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg))
    return opt, sched


def _mean_figures(predict, windows: EpisodeWindows, index: torch.Tensor, alpha: float, temperature: float,
                  batch_size: int, loss_groups: str = "cloud") -> dict[str, float]:
    """Mean loss, CD, HD and, with correspondence, MSE over ``index`` of ``predict(batch)``'s
    k-step rollouts.

    The loss is the exact hybrid loss (matched as ``loss_groups`` says), never the pseudo-Huber
    one training minimises (``TrainConfig.smooth``), nor with the correspondence term: so
    validation figures compare across runs whatever their training loss.
    """
    sums: dict[str, float] = {}
    count = 0
    for chunk in index.split(batch_size):
        w = windows.batch(chunk)
        pred = predict(w)
        n = chunk.numel()
        loss = hybrid_loss(pred, w.target, w.obj_mask, w.target_mask, alpha, temperature,
                           groups=w.material if loss_groups == "material" else None)
        sums["loss"] = sums.get("loss", 0.0) + float(loss) * n
        for key, v in rollout_metrics(pred, w.target, w.obj_mask, w.target_mask, w.corresponds).items():
            sums[key] = sums.get(key, 0.0) + float(v.sum())
        count += n
    return {key: v / count for key, v in sums.items()}


@torch.no_grad()
def evaluate(net: torch.nn.Module, windows: EpisodeWindows, index: torch.Tensor, alpha: float, temperature: float,
             batch_size: int = 64, loss_groups: str = "cloud") -> dict[str, float]:
    """Mean exact hybrid loss, CD, HD and, with correspondence, MSE of k-step rollouts over
    ``index`` (see ``_mean_figures``)."""
    was_training = net.training
    net.eval()
    out = _mean_figures(lambda w: net.rollout(w.obj_x, w.material, w.tool_x, w.tool_arm, w.actions, w.obj_mask,
                                              w.tool_mask), windows, index, alpha, temperature, batch_size,
                        loss_groups)
    net.train(was_training)
    return out


@torch.no_grad()
def evaluate_no_motion(windows: EpisodeWindows, index: torch.Tensor, alpha: float, temperature: float,
                       batch_size: int = 64, loss_groups: str = "cloud") -> dict[str, float]:
    """``evaluate``'s figures for the prediction "nothing moves" (every particle stays put).

    The floor a model must get under to have learned anything: a run whose validation loss stays
    at this value is on the no-motion plateau (its output is the same small vector everywhere).
    """
    return _mean_figures(lambda w: w.obj_x.unsqueeze(1).expand(-1, w.actions.shape[1], -1, -1),
                         windows, index, alpha, temperature, batch_size, loss_groups)


def train_step(net: torch.nn.Module, opt: torch.optim.Optimizer, sched, windows: EpisodeWindows, cfg: TrainConfig,
               gen: torch.Generator, replicas: Replicas = Replicas()) -> float:
    """One optimizer step of ``train``: sample ``cfg.batch_size`` windows with ``gen``, k-step
    rollout, hybrid loss, backward, gradient clipping, AdamW and schedule step.

    With several ``replicas`` ``net`` is a ``distributed.DistributedRollout``: this process rolls
    out its shard of the global batch, backward averages the gradients over the processes.

    Returns:
        the loss of the global batch (the same in every process).
    """
    w = windows.sample(cfg.batch_size, gen, replicas.shard)
    pred = net.rollout(w.obj_x, w.material, w.tool_x, w.tool_arm, w.actions, w.obj_mask, w.tool_mask)
    groups = w.material if cfg.loss_groups == "material" else None
    loss = hybrid_loss(pred, w.target, w.obj_mask, w.target_mask, cfg.alpha, cfg.temperature, cfg.smooth, groups=groups)
    if cfg.match_weight:
        loss = loss + cfg.match_weight * correspondence_loss(pred, w.target, w.obj_mask, w.target_mask, cfg.smooth,
                                                             groups=groups)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if cfg.grad_clip:
        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip, foreach=True)
    opt.step()
    sched.step()
    return replicas.mean(loss.detach())


def validation_index(n_windows: int, seed: int, val_windows: int) -> torch.Tensor:
    """The fixed validation windows of a run with ``seed`` (evaluated after every epoch)."""
    return torch.randperm(n_windows, generator=torch.Generator().manual_seed(seed + 1))[:val_windows]


def _rng_state(gen: torch.Generator) -> dict:
    # All training randomness comes from these two: the sampling stream and torch's global RNG
    # (dropout). Nothing here draws from numpy or Python's random.
    return {"sampler": gen.get_state(), "torch": torch.get_rng_state()}


def _set_rng_state(gen: torch.Generator, state: dict) -> None:
    gen.set_state(state["sampler"])
    torch.set_rng_state(state["torch"])


def write_log(path: Path, history: list[dict]) -> None:
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(h) + "\n" for h in history))
    tmp.replace(path)


def plot_losses(path: Path, history: list[dict], title: str, cfg: TrainConfig | None = None) -> None:
    """Train and validation loss per epoch, log scale, each labelled with what it is.

    Not the same quantity: training minimises the pseudo-Huber hybrid loss (``cfg.smooth`` > 0),
    plus the correspondence term with ``cfg.match_weight``; validation is the exact hybrid loss.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ep = [h["epoch"] for h in history]
    ax.plot(ep, [h["train_loss"] for h in history], label=_train_loss_label(cfg))
    if any("val_loss" in h for h in history):
        ax.plot(ep, [h.get("val_loss", float("nan")) for h in history], label="validation (exact hybrid)")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("hybrid loss (m)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _train_loss_label(cfg: TrainConfig | None) -> str:
    if cfg is None:
        return "train"
    terms = f"pseudo-Huber hybrid, eps {cfg.smooth * 1000:g} mm" if cfg.smooth > 0 else "exact hybrid"
    if cfg.match_weight:
        terms += f" + {cfg.match_weight:g} x correspondence"
    return f"train ({terms})"


def _initial_network(cfg: TrainConfig, arch: str, materials: list[int], action_dim: int,
                     device: torch.device) -> torch.nn.Module:
    """The network of checkpoint ``cfg.init`` (weights and normalisation), checked against this run."""
    start = ckpt_io.read_checkpoint(cfg.init)
    if start["arch"] != arch:
        raise ValueError(f"--init {cfg.init} is a {start['arch']!r} network, this run trains {arch!r}")
    net = ckpt_io.network_from_checkpoint(start, device)
    have = tuple(int(m) for m in net.cfg.materials)
    if have != tuple(materials) or net.cfg.action_dim != action_dim:
        raise ValueError(f"--init {cfg.init} has materials {have} and action width {net.cfg.action_dim}; "
                         f"this dataset has {tuple(materials)} and {action_dim}")
    for key, value in cfg.net.items():
        if getattr(net.cfg, key, value) != value:
            raise ValueError(f"--init {cfg.init} has {key}={getattr(net.cfg, key)!r}; --net asks for {value!r}")
    log.info("starting from the weights of %s", cfg.init)
    return net


def train(data_dir: str | Path, out_dir: str | Path, cfg: TrainConfig, task: str | None = None,
          restart: bool = False, progress: bool = True, stop_after_epochs: int | None = None,
          replicas: Replicas | None = None) -> TrainResult:
    """Train (or resume training) a world model on a dataset folder.

    Args:
        data_dir: dataset folder with ``manifest.json`` (``services.sim.dataset`` layout).
        out_dir: output folder (see module doc); an existing ``last.pt`` there is resumed with the
            configuration given now (pass the same one: the schedule depends on epochs and steps).
        cfg: training configuration.
        task: expected task name; a mismatch with the manifest raises ValueError.
        restart: ignore an existing ``last.pt`` and start over.
        progress: show a tqdm bar with the running loss (rank 0 only).
        stop_after_epochs: stop after this many epochs of this call (simulates an interruption).
        replicas: this process's place in a data-parallel run; None reads torchrun's environment
            (one process without it). The process group is joined here unless it is up already.

    Returns:
        TrainResult (the same in every process); ``model.pt`` is written also when the time
        budget stops training early.

    Raises:
        ValueError: task mismatch, empty train split, a ``last.pt`` of another kind or dataset, or a
            batch that does not split over the processes.
    """
    replicas = distributed.from_env() if replicas is None else replicas
    replicas.local_batch(cfg.batch_size)  # fail before any process group is up
    device = distributed.resolve_device(cfg.device, replicas)
    threads = cfg.threads or (replicas.default_threads() if replicas.local_world_size > 1 else 0)
    if threads:
        torch.set_num_threads(threads)
        if threads * replicas.local_world_size > distributed.available_cores() and replicas.is_main:
            log.warning("%d processes x %d threads on %d cores: they will spin against each other",
                        replicas.local_world_size, threads, distributed.available_cores())
    started = distributed.start(replicas, device)
    try:
        return _train(Path(data_dir), Path(out_dir), cfg, task, restart, progress, stop_after_epochs, replicas,
                      device)
    finally:
        if started:
            distributed.stop()


def _train(data_dir: Path, out_dir: Path, cfg: TrainConfig, task: str | None, restart: bool, progress: bool,
           stop_after_epochs: int | None, replicas: Replicas, device: torch.device) -> TrainResult:
    """``train`` in each process, the process group (if any) up."""
    manifest = ds.load_manifest(data_dir)
    if task and manifest["task"] != task:
        raise ValueError(f"dataset {data_dir} holds task {manifest['task']!r}, not {task!r}")
    task = manifest["task"]
    kind = model_kind(cfg.kind)
    arch = get_arch(kind.arch)
    main = replicas.is_main
    if main:
        out_dir.mkdir(parents=True, exist_ok=True)
    last_path = out_dir / "last.pt"
    dataset_info = {"path": str(data_dir.resolve()), "manifest_sha256": ckpt_io.manifest_sha256(data_dir),
                    "generator_version": manifest["generator_version"], "episodes": len(manifest["episodes"]),
                    "source": cfg.source}

    train_w = load_split(data_dir, "train", cfg.k, cfg.source, device)
    if train_w is None:
        raise ValueError(f"dataset {data_dir} has no train episodes")
    val_w = load_split(data_dir, "val", cfg.k, cfg.source, device)
    if val_w is None:
        if main:
            log.warning("dataset %s has no val episodes; validating on train windows", data_dir)
        val_w = train_w
    materials = sorted(set(train_w.materials) | set(val_w.materials)
                       | {int(m) for m in manifest["materials"]} - {ds.END_EFFECTOR})

    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    resumed = None
    if last_path.exists() and not restart:
        resumed = ckpt_io.read_checkpoint(last_path)
        if resumed.get("training_state") is None:
            raise ValueError(f"{last_path} holds no training state; pass restart=True to start over")
        for key, want in (("kind", cfg.kind), ("arch", kind.arch)):
            if resumed[key] != want:
                raise ValueError(f"{last_path} is a {key}={resumed[key]!r} run, this run asks for {want!r}")
        if resumed["dataset"].get("manifest_sha256") != dataset_info["manifest_sha256"]:
            raise ValueError(f"{last_path} was trained on another dataset (manifest hash differs); "
                             "use a new --out or restart")
        net = ckpt_io.network_from_checkpoint(resumed, device)
    elif cfg.init:
        net = _initial_network(cfg, kind.arch, materials, train_w.action_dim, device)
    else:
        net_cfg = arch.config_cls(**{**cfg.net, "materials": tuple(materials), "action_dim": train_w.action_dim})
        net = arch.net_cls(net_cfg).to(device)
    if cfg.favour_motion:
        moving = train_w.all_materials_move()
        train_w.favour(moving, cfg.favour_motion)
        if main:
            log.info("favour_motion=%.2f: %d of %d train windows move every material (%.1f %%)", cfg.favour_motion,
                     int(moving.sum()), len(train_w), 100.0 * float(moving.float().mean()))
    rigid_points = getattr(net.cfg, "rigid_points", 0)
    if rigid_points:
        # Train on the reduced scenes; validation stays whole (rollouts move each full body by the
        # rigid fit of its kept particles), so its figures compare with a model that steps them all.
        train_w.reduce_rigid(rigid_points)
    if resumed is None and not cfg.init:
        net.norm.set(**train_w.normalization())
    net.train()
    model = distributed.replicate(net, replicas, device)  # what train_step rolls out; checkpoints take net
    opt, sched = make_optimizer(net, cfg)
    history: list[dict] = []
    start_epoch, best_val, step = 0, math.inf, 0
    if resumed is not None:
        st = resumed["training_state"]
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        _set_rng_state(gen, st["rng"])
        start_epoch, step, best_val, history = st["epoch"], st["step"], st["best_val"], list(st["history"])
        if main:
            log.info("resuming %s from epoch %d (step %d) of %s", cfg.kind, start_epoch, step, last_path)
    if replicas.enabled and main:
        log.info("%d processes, %d windows each of a global batch of %d, %d torch threads each",
                 replicas.world_size, replicas.local_batch(cfg.batch_size), cfg.batch_size, torch.get_num_threads())
    val_index = validation_index(len(val_w), cfg.seed, cfg.val_windows)
    no_motion = math.nan
    if main:
        no_motion = evaluate_no_motion(val_w, val_index, cfg.alpha, cfg.temperature,
                                       loss_groups=cfg.loss_groups)["loss"]
        log.info("validation loss of \"nothing moves\" on the same windows: %.5f", no_motion)
    name = f"{cfg.kind}-{task}"
    meta = dict(name=name, kind=cfg.kind, arch=kind.arch, task=task, dataset=dataset_info,
                train_config=dataclasses.asdict(cfg))
    t0 = time.monotonic() - (history[-1]["elapsed_s"] if history else 0.0)
    t_call = time.monotonic()
    epochs_done = 0
    for epoch in range(start_epoch, cfg.epochs):
        bar = tqdm(range(cfg.steps_per_epoch), desc=f"{name} epoch {epoch + 1}/{cfg.epochs}",
                   disable=not (progress and main), leave=False, dynamic_ncols=True)
        running, losses = None, []
        for _ in bar:
            value = train_step(model, opt, sched, train_w, cfg, gen, replicas)
            step += 1
            if not math.isfinite(value):
                raise FloatingPointError(f"loss became {value} at step {step}; lower lr or check the data")
            losses.append(value)
            running = value if running is None else 0.9 * running + 0.1 * value
            bar.set_postfix(loss=f"{running:.4g}")
        bar.close()
        epochs_done += 1
        stop = False
        if main:  # the others wait in `agree` below
            val = evaluate(net, val_w, val_index, cfg.alpha, cfg.temperature, loss_groups=cfg.loss_groups)
            entry = {"epoch": epoch + 1, "step": step, "train_loss": float(np.mean(losses)),
                     **{f"val_{k}": v for k, v in val.items()}, "lr": sched.get_last_lr()[0],
                     "elapsed_s": round(time.monotonic() - t0, 2),
                     "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
            history.append(entry)
            log.info("epoch %d/%d train %.5f val %.5f (cd %.5f hd %.5f)", epoch + 1, cfg.epochs, entry["train_loss"],
                     val["loss"], val["cd"], val["hd"])
            if val["loss"] < best_val:
                best_val = val["loss"]
                ckpt_io.save_checkpoint(out_dir / "best.pt", ckpt_io.make_checkpoint(
                    net, **meta, metrics={"epoch": epoch + 1, **{f"val_{k}": v for k, v in val.items()}}))
            state = {"epoch": epoch + 1, "step": step, "optimizer": opt.state_dict(),
                     "scheduler": sched.state_dict(), "rng": _rng_state(gen), "best_val": best_val,
                     "history": history}
            ckpt_io.save_checkpoint(last_path, ckpt_io.make_checkpoint(net, **meta, metrics=entry,
                                                                       training_state=state))
            write_log(out_dir / "log.jsonl", history)
            if stop_after_epochs is not None and epochs_done >= stop_after_epochs:
                log.info("stopping after %d epochs as asked", epochs_done)
                stop = True
            elif cfg.max_minutes and time.monotonic() - t_call > 60 * cfg.max_minutes:
                log.warning("time budget of %.1f min used up after epoch %d", cfg.max_minutes, epoch + 1)
                stop = True
        if replicas.agree(stop, device):
            break
    if main:
        write_log(out_dir / "log.jsonl", history)
        plot_losses(out_dir / "loss.png", history, name, cfg)
        best = ckpt_io.read_checkpoint(out_dir / "best.pt")
        final = dict(best["metrics"], epochs_run=len(history), train_loss_last=history[-1]["train_loss"],
                     elapsed_s=history[-1]["elapsed_s"], val_no_motion_loss=no_motion)
        best["metrics"] = final
        best["training_state"] = None
        ckpt_io.save_checkpoint(out_dir / "model.pt", best)
    replicas.barrier()  # model.pt is written
    model_path = out_dir / "model.pt"
    if not main:
        history = [json.loads(line) for line in (out_dir / "log.jsonl").read_text().splitlines()]
        final = ckpt_io.read_checkpoint(model_path)["metrics"]
    return TrainResult(model_path=model_path, history=history, metrics=final, resumed_from_epoch=start_epoch,
                       rank=replicas.rank)
