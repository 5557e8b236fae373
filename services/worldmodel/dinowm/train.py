"""``pf train --model dinowm``: the two training stages of the image world model.

1. **Autoencoder** (the first ``ae_share`` of the epochs and of a ``--max-minutes`` budget): the
   encoder and decoder learn to reconstruct single frames (both eyes, random episodes and
   times) with a pixel MSE. This stands in for DINOv2's pretraining, which cannot be had here
   (``services.worldmodel.dinowm.model``); the encoder is then frozen, as DINO-WM freezes its
   encoder, and so is the decoder.
2. **Predictor** (the rest): every train and val frame is encoded once; the predictor learns, with
   teacher forcing over windows of ``history`` frames, the next frame's normalised features
   (MSE, the paper's loss). After each epoch it is validated by autoregressive k-step latent
   rollouts on fixed validation windows against "nothing moves" (the start frame's features
   kept); ``best.pt`` is the epoch with the lowest k-step feature MSE.

Same schedule and outputs as the particle models' trainer: AdamW (decay on matrices), linear
warm-up then cosine decay per stage, gradient clipping, ``last.pt`` after every epoch (a rerun
resumes), ``best.pt``, ``model.pt``, ``log.jsonl`` and ``loss.png``. The frames are rendered on
first use (``frames.ensure_frames``, beside the dataset).

Legend: E episodes, T frames, S tokens per frame (2 P), D feature width, B batch, k steps.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from services.sim import dataset as ds
from services.worldmodel import checkpoint as ckpt_io
from services.worldmodel.dinowm.frames import FrameSpec, ensure_frames, read_frames
from services.worldmodel.dinowm.model import DinoWM, DinoWMConfig, warmup_cosine
from services.worldmodel.train import TrainConfig, TrainResult, resolve_device, validation_index, write_log

log = logging.getLogger(__name__)

STAGES = ("autoencoder", "predictor")


def frame_spec(cfg: DinoWMConfig) -> FrameSpec:
    return FrameSpec(width=cfg.width, height=cfg.height, crop_top=cfg.crop_top, crop_height=cfg.crop_height)


@dataclasses.dataclass
class FrameEpisodes:
    """The frames, actions and end-effector positions of one split, padded to the longest episode.

    Attributes:
        files: episode file names.
        left, right: (E, T, H, W, 3) uint8.
        actions: (E, T - 1, A) metres; proprio: (E, T, A) end-effector positions.
        frames: (E,) frame counts.
    """

    files: list[str]
    left: torch.Tensor
    right: torch.Tensor
    actions: torch.Tensor
    proprio: torch.Tensor
    frames: np.ndarray

    @classmethod
    def load(cls, data_dir: Path, split: str, spec: FrameSpec) -> FrameEpisodes | None:
        paths = ds.episode_paths(data_dir, split)
        if not paths:
            return None
        folder = ensure_frames(data_dir, spec, split)
        eps = [ds.read_episode(p, render=False) for p in paths]
        T = max(e.n_frames for e in eps)
        A = eps[0].actions.shape[1]
        left = np.zeros((len(eps), T, spec.height, spec.width, 3), np.uint8)
        right = np.zeros_like(left)
        actions = np.zeros((len(eps), T - 1, A), np.float32)
        proprio = np.zeros((len(eps), T, A), np.float32)
        for i, (p, e) in enumerate(zip(paths, eps)):
            n = e.n_frames
            left[i, :n], right[i, :n] = read_frames(folder, p.name)
            actions[i, :n - 1] = e.actions
            proprio[i, :n] = proprio_of(e)
        return cls([p.name for p in paths], torch.from_numpy(left), torch.from_numpy(right),
                   torch.from_numpy(actions), torch.from_numpy(proprio), np.array([e.n_frames for e in eps]))

    def starts(self, span: int) -> torch.Tensor:
        """(W, 2) (episode, t) of every window whose frames t..t+span exist."""
        return torch.tensor([(i, t) for i, n in enumerate(self.frames) for t in range(int(n) - span)],
                            dtype=torch.long).view(-1, 2)


def proprio_of(ep: ds.Episode) -> np.ndarray:
    """(T, A) end-effector positions, arm a in columns 3a:3a+3 (the action's layout)."""
    return ep.ee_pose[:, :, :3].reshape(ep.n_frames, -1)


@torch.no_grad()
def encode_all(net: DinoWM, data: FrameEpisodes, batch: int = 64) -> torch.Tensor:
    """(E, T, S, D) normalised features of every frame (padding frames encoded too, never used)."""
    E, T = data.left.shape[:2]
    flat_l, flat_r = data.left.flatten(0, 1), data.right.flatten(0, 1)
    out = [net.encode(flat_l[i:i + batch], flat_r[i:i + batch]) for i in range(0, E * T, batch)]
    return torch.cat(out).view(E, T, *out[0].shape[1:])


@torch.no_grad()
def latent_rollout_errors(net: DinoWM, z: torch.Tensor, data: FrameEpisodes, index: torch.Tensor,
                          starts: torch.Tensor, k: int, batch: int = 32) -> dict[str, float]:
    """Mean feature MSE of k-step autoregressive rollouts over windows ``starts[index]``, with the
    one-step MSE and the same figures for "nothing moves" (the start features kept)."""
    sums = dict.fromkeys(("loss", "step1", "no_motion", "no_motion_step1"), 0.0)
    for chunk in index.split(batch):
        e, t = starts[chunk].unbind(1)
        steps = t[:, None] + torch.arange(k)
        target = z[e[:, None], steps + 1]  # (B, k, S, D)
        pred = net.rollout_features(z[e, t], data.proprio[e, t], data.actions[e[:, None], steps])
        err = (pred - target).pow(2).mean((2, 3))  # (B, k)
        still = (z[e, t].unsqueeze(1) - target).pow(2).mean((2, 3))
        n = chunk.numel()
        sums["loss"] += float(err.mean()) * n
        sums["step1"] += float(err[:, 0].mean()) * n
        sums["no_motion"] += float(still.mean()) * n
        sums["no_motion_step1"] += float(still[:, 0].mean()) * n
    return {key: v / index.numel() for key, v in sums.items()}


def _optimizer(params, cfg: TrainConfig, total: int):
    params = [p for p in params if p.requires_grad]
    groups = [{"params": [p for p in params if p.dim() >= 2], "weight_decay": cfg.weight_decay},
              {"params": [p for p in params if p.dim() < 2], "weight_decay": 0.0}]
    opt = torch.optim.AdamW(groups, lr=cfg.lr)
    warm = min(cfg.warmup_steps, total // 4)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: warmup_cosine(s, total, warm, cfg.min_lr_ratio))
    return opt, sched


def _step(loss: torch.Tensor, params, opt, sched, grad_clip: float) -> float:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip:
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
    opt.step()
    sched.step()
    return float(loss.detach())


def _stage_epochs(cfg: TrainConfig, net_cfg: DinoWMConfig) -> tuple[int, int]:
    if cfg.epochs < 2:
        raise ValueError(f"dinowm trains in two stages and needs epochs >= 2, got {cfg.epochs}")
    ae = min(cfg.epochs - 1, max(1, round(net_cfg.ae_share * cfg.epochs)))
    return ae, cfg.epochs - ae


def _frame_batch(data: FrameEpisodes, gen: torch.Generator, B: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3, H, W) random frames in [0, 1] of random eyes, and the eyes (B,) (0 left, 1 right)."""
    e = torch.randint(len(data.files), (B,), generator=gen)
    t = (torch.rand(B, generator=gen) * torch.from_numpy(data.frames)[e]).long()
    eye = (torch.rand(B, generator=gen) < 0.5).long()
    frames = torch.where(eye[:, None, None, None].bool(), data.right[e, t], data.left[e, t])
    return DinoWM.to_images(frames), eye


def mean_frames(data: FrameEpisodes) -> tuple[torch.Tensor, torch.Tensor]:
    """Each eye's mean frame (3, H, W) over the split (the decoder's starting canvas)."""
    valid = torch.cat([torch.arange(n) + i * data.left.shape[1] for i, n in enumerate(data.frames)])
    return tuple(DinoWM.to_images(x.flatten(0, 1)[valid]).mean(0) for x in (data.left, data.right))


def plot_losses(path: Path, history: list[dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5), dpi=100)
    for ax, stage, keys in ((axes[0], "autoencoder", ("train_loss", "val_recon")),
                            (axes[1], "predictor", ("train_loss", "val_loss", "val_no_motion"))):
        rows = [h for h in history if h["stage"] == stage]
        for key in keys:
            if rows and key in rows[0]:
                ax.plot([h["epoch"] for h in rows], [h[key] for h in rows], label=key.replace("_", " "))
        ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.set_title(f"{stage}: " + ("pixel MSE" if stage == "autoencoder" else "feature MSE (val: k-step)"))
        ax.grid(True, alpha=0.3)
        if rows:
            ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def train(data_dir: str | Path, out_dir: str | Path, cfg: TrainConfig, task: str | None = None,
          restart: bool = False, progress: bool = True, stop_after_epochs: int | None = None) -> TrainResult:
    """Train (or resume) DINO-WM on a dataset folder; the interface of ``services.worldmodel.train.train``.

    ``cfg.kind`` must be ``dinowm``; ``cfg.net`` sets ``DinoWMConfig`` fields; ``cfg.batch_size`` is
    frames per autoencoder step and windows per predictor step; ``cfg.k`` the validation rollout.

    Raises:
        ValueError: task mismatch, empty train split, a ``last.pt`` of another kind or dataset, or
            ``source`` other than ``truth`` (the model learns from frames; perceived clouds play no part).
    """
    data_dir, out_dir = Path(data_dir), Path(out_dir)
    if cfg.kind != "dinowm":
        raise ValueError(f"this trainer is for kind 'dinowm', got {cfg.kind!r}")
    if cfg.source != "truth":
        raise ValueError("dinowm learns from rendered frames; --source perceived does not apply")
    manifest = ds.load_manifest(data_dir)
    if task and manifest["task"] != task:
        raise ValueError(f"dataset {data_dir} holds task {manifest['task']!r}, not {task!r}")
    task = manifest["task"]
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device)
    out_dir.mkdir(parents=True, exist_ok=True)
    last_path = out_dir / "last.pt"
    dataset_info = {"path": str(data_dir.resolve()), "manifest_sha256": ckpt_io.manifest_sha256(data_dir),
                    "generator_version": manifest["generator_version"], "episodes": len(manifest["episodes"]),
                    "source": "frames"}
    materials = sorted(int(m) for m in manifest["materials"] if int(m) != ds.END_EFFECTOR)
    probe = ds.read_episode(ds.episode_paths(data_dir)[0], render=False)
    net_cfg = DinoWMConfig(**{**cfg.net, "materials": tuple(materials), "action_dim": probe.actions.shape[1]})
    spec = frame_spec(net_cfg)
    train_d = FrameEpisodes.load(data_dir, "train", spec)
    if train_d is None:
        raise ValueError(f"dataset {data_dir} has no train episodes")
    val_d = FrameEpisodes.load(data_dir, "val", spec)
    if val_d is None:
        log.warning("dataset %s has no val episodes; validating on train windows", data_dir)
        val_d = train_d

    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    history: list[dict] = []
    best_val, step = math.inf, 0
    resumed = None
    if last_path.exists() and not restart:
        resumed = ckpt_io.read_checkpoint(last_path)
        if resumed.get("training_state") is None or resumed["kind"] != "dinowm":
            raise ValueError(f"{last_path} is not a resumable dinowm run; pass restart=True to start over")
        if resumed["dataset"].get("manifest_sha256") != dataset_info["manifest_sha256"]:
            raise ValueError(f"{last_path} was trained on another dataset (manifest hash differs); "
                             "use a new --out or restart")
        net = ckpt_io.network_from_checkpoint(resumed, device)
        st = resumed["training_state"]
        step, best_val, history = st["step"], st["best_val"], list(st["history"])
        gen.set_state(st["rng"]["sampler"])
        torch.set_rng_state(st["rng"]["torch"])
        log.info("resuming dinowm after epoch %d (%s stage next) from %s", len(history), STAGES[st["stage"]], last_path)
    else:
        net = DinoWM(net_cfg).to(device)
        net.decoder.set_canvas(*mean_frames(train_d))
        motion = train_d.actions[train_d.actions.abs().sum(-1) > 0]
        prop = torch.cat([train_d.proprio[i, :n] for i, n in enumerate(train_d.frames)])
        net.norm.set(action_scale=max(float(motion.pow(2).mean().sqrt()) if motion.numel() else 0.01, 1e-4),
                     proprio_center=prop.mean(0),
                     proprio_scale=max(float((prop - prop.mean(0)).norm(dim=1).mean()), 1e-3))
    net_cfg = net.cfg
    ae_epochs, _ = _stage_epochs(cfg, net_cfg)
    name = f"dinowm-{task}"
    meta = dict(name=name, kind="dinowm", arch="dinowm", task=task, dataset=dataset_info,
                train_config=dataclasses.asdict(cfg))
    t0 = time.monotonic() - (history[-1]["elapsed_s"] if history else 0.0)
    t_call = time.monotonic()
    budget_s = 60 * cfg.max_minutes
    calls = {"epochs": 0}

    def save(next_stage: int, opt, sched, entry: dict) -> None:
        state = {"stage": next_stage, "epoch": len(history), "step": step, "best_val": best_val, "history": history,
                 "rng": {"sampler": gen.get_state(), "torch": torch.get_rng_state()},
                 "optimizer": opt.state_dict(), "scheduler": sched.state_dict()}
        ckpt_io.save_checkpoint(last_path, ckpt_io.make_checkpoint(net, **meta, metrics=entry, training_state=state))
        write_log(out_dir / "log.jsonl", history)
        calls["epochs"] += 1

    def interrupted() -> bool:
        return stop_after_epochs is not None and calls["epochs"] >= stop_after_epochs

    stage = resumed["training_state"]["stage"] if resumed is not None else 0
    if stage == 0:  # stage 1: the autoencoder
        params = list(net.encoder.parameters()) + list(net.decoder.parameters())
        opt, sched = _optimizer(params, cfg, ae_epochs * cfg.steps_per_epoch)
        if resumed is not None:
            opt.load_state_dict(resumed["training_state"]["optimizer"])
            sched.load_state_dict(resumed["training_state"]["scheduler"])
        val_frames, val_eyes = _frame_batch(val_d, torch.Generator().manual_seed(cfg.seed + 3), min(64, cfg.val_windows))
        net.train()
        for epoch in range(len(history), ae_epochs):
            losses = []
            for _ in tqdm(range(cfg.steps_per_epoch), desc=f"{name} autoencoder {epoch + 1}/{ae_epochs}",
                          disable=not progress, leave=False, dynamic_ncols=True):
                img, eye = _frame_batch(train_d, gen, cfg.batch_size)
                img, eye = img.to(device), eye.to(device)
                losses.append(_step(F.mse_loss(net.decoder(net.encoder(img), eye), img), params, opt, sched,
                                    cfg.grad_clip))
                step += 1
                if not math.isfinite(losses[-1]):
                    raise FloatingPointError(f"autoencoder loss became {losses[-1]} at step {step}")
            with torch.no_grad():
                net.eval()
                vf = val_frames.to(device)
                val_recon = float(F.mse_loss(net.decoder(net.encoder(vf), val_eyes.to(device)), vf))
                net.train()
            entry = {"epoch": epoch + 1, "stage": "autoencoder", "step": step, "train_loss": float(np.mean(losses)),
                     "val_recon": val_recon, "lr": sched.get_last_lr()[0],
                     "elapsed_s": round(time.monotonic() - t0, 2),
                     "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
            history.append(entry)
            log.info("epoch %d/%d autoencoder: train %.5f val recon %.5f (pixel MSE)", epoch + 1, cfg.epochs,
                     entry["train_loss"], val_recon)
            done = epoch + 1 == ae_epochs
            if not done and budget_s and time.monotonic() - t_call > net_cfg.ae_share * budget_s:
                log.warning("the autoencoder's share (%.1f min) of the time budget is used up after epoch %d: "
                            "freezing the encoder", net_cfg.ae_share * cfg.max_minutes, epoch + 1)
                done = True
            if done:
                _freeze_and_normalize(net, train_d, device)
            save(1 if done else 0, opt, sched, entry)
            if done:
                break
            if interrupted():
                return _finish(out_dir, history, name, None)
        resumed = None  # the predictor's optimizer starts fresh
        if interrupted():
            return _finish(out_dir, history, name, None)

    # stage 2: the predictor on frozen features
    net.encoder.requires_grad_(False)
    net.decoder.requires_grad_(False)
    ae_run = sum(h["stage"] == "autoencoder" for h in history)
    pred_epochs = cfg.epochs - ae_run
    z_train = encode_all(net.eval(), train_d)
    z_val = encode_all(net, val_d) if val_d is not train_d else z_train
    h = net_cfg.history
    train_starts = train_d.starts(h)
    val_starts = val_d.starts(cfg.k)
    if not len(train_starts) or not len(val_starts):
        raise ValueError(f"episodes are too short for history {h} and k {cfg.k}")
    v_index = validation_index(len(val_starts), cfg.seed, cfg.val_windows)
    params = list(net.predictor.parameters())
    opt, sched = _optimizer(params, cfg, pred_epochs * cfg.steps_per_epoch)
    if resumed is not None and history[-1]["stage"] == "predictor":
        opt.load_state_dict(resumed["training_state"]["optimizer"])
        sched.load_state_dict(resumed["training_state"]["scheduler"])
    # the predictor's share of a budget: what the autoencoder left of it, at least its own share
    ae_s = next((x["elapsed_s"] for x in reversed(history) if x["stage"] == "autoencoder"), 0.0)
    pred_budget = max((1 - net_cfg.ae_share) * budget_s, budget_s - ae_s) if budget_s else 0.0
    pred_s0 = history[-1]["elapsed_s"] - ae_s if history[-1]["stage"] == "predictor" else 0.0
    t_stage = time.monotonic() - pred_s0
    no_motion = next((x["val_no_motion"] for x in reversed(history) if x["stage"] == "predictor"), None)
    for epoch in range(len(history), cfg.epochs):
        net.predictor.train()
        losses = []
        for _ in tqdm(range(cfg.steps_per_epoch), desc=f"{name} predictor {epoch + 1}/{cfg.epochs}",
                      disable=not progress, leave=False, dynamic_ncols=True):
            e, t = train_starts[torch.randint(len(train_starts), (cfg.batch_size,), generator=gen)].unbind(1)
            steps = t[:, None] + torch.arange(h)  # (B, h)
            a, p = net.condition(train_d.actions[e[:, None], steps], train_d.proprio[e[:, None], steps])
            pred = net.predictor(z_train[e[:, None], steps].to(device), a.to(device), p.to(device))
            losses.append(_step(F.mse_loss(pred, z_train[e[:, None], steps + 1].to(device)), params, opt, sched,
                                cfg.grad_clip))
            step += 1
            if not math.isfinite(losses[-1]):
                raise FloatingPointError(f"predictor loss became {losses[-1]} at step {step}")
        net.predictor.eval()
        val = latent_rollout_errors(net, z_val, val_d, v_index, val_starts, cfg.k)
        no_motion = val["no_motion"]
        entry = {"epoch": epoch + 1, "stage": "predictor", "step": step, "train_loss": float(np.mean(losses)),
                 "val_loss": val["loss"], "val_step1": val["step1"], "val_no_motion": val["no_motion"],
                 "val_no_motion_step1": val["no_motion_step1"], "lr": sched.get_last_lr()[0],
                 "elapsed_s": round(time.monotonic() - t0, 2),
                 "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        history.append(entry)
        log.info("epoch %d/%d predictor: train %.5f val %d-step %.5f (nothing moves %.5f) feature MSE", epoch + 1,
                 cfg.epochs, entry["train_loss"], cfg.k, val["loss"], val["no_motion"])
        if val["loss"] < best_val:
            best_val = val["loss"]
            ckpt_io.save_checkpoint(out_dir / "best.pt", ckpt_io.make_checkpoint(
                net, **meta, metrics={"epoch": epoch + 1, "val_loss": val["loss"], "val_step1": val["step1"],
                                      "val_no_motion_loss": val["no_motion"],
                                      "val_no_motion_step1": val["no_motion_step1"]}))
        save(1, opt, sched, entry)
        if interrupted():
            break
        if pred_budget and time.monotonic() - t_stage > pred_budget:
            log.warning("time budget of %.1f min used up after epoch %d", cfg.max_minutes, epoch + 1)
            break
    return _finish(out_dir, history, name, no_motion)


def _freeze_and_normalize(net: DinoWM, data: FrameEpisodes, device) -> None:
    """Freeze encoder and decoder; set the feature normalisation from the training frames."""
    net.encoder.requires_grad_(False)
    net.decoder.requires_grad_(False)
    net.eval()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        imgs = _frame_batch(data, g, 256)[0].to(device)
        z = torch.cat([net.encoder(imgs[i:i + 64]) for i in range(0, len(imgs), 64)])  # (n, P, D)
        flat = z.reshape(-1, z.shape[-1])
        net.norm.set(feat_mean=flat.mean(0), feat_std=flat.std(0).clamp_min(1e-3))


def _finish(out_dir: Path, history: list[dict], name: str, no_motion: float | None) -> TrainResult:
    write_log(out_dir / "log.jsonl", history)
    plot_losses(out_dir / "loss.png", history, name)
    if not (out_dir / "best.pt").exists():
        return TrainResult(model_path=out_dir / "last.pt", history=history, metrics={}, resumed_from_epoch=0)
    best = ckpt_io.read_checkpoint(out_dir / "best.pt")
    final = dict(best["metrics"], epochs_run=len(history), train_loss_last=history[-1]["train_loss"],
                 elapsed_s=history[-1]["elapsed_s"])
    if no_motion is not None:
        final["val_no_motion_loss"] = no_motion
    best["metrics"] = final
    best["training_state"] = None
    path = ckpt_io.save_checkpoint(out_dir / "model.pt", best)
    return TrainResult(model_path=path, history=history, metrics=final, resumed_from_epoch=0)
