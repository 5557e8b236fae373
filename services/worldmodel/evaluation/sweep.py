"""``pf eval sweep``: GBND's sensitivity to ``top_k`` and ``max_dist`` against ParticleFormer (paper Fig. 4
and the appendix TopK / MaxDist figures).

For every (top_k, max_dist) of the grid a GBND is trained with the project's training loop on one
dataset (same data, schedule and hybrid loss for all), and so is one ParticleFormer. Each model
then gets:

- test-split errors (``metrics``: MSE and CD+HD, one-step and k-step mean);
- training cost measured on one fixed batch of a freshly built network of the same config: the
  median wall time of a full training step (rollout, loss, backward, optimizer), and the memory the
  step needs: on CUDA the peak allocated during the step, on any device the bytes autograd keeps for
  the backward pass (``saved_tensors_hooks``; distinct storages counted once), which is what grows
  with the number of edges;
- the mean number of incoming edges per receiving particle on that batch's first graph.

Outputs in ``--out``: one training folder per model, ``sweep.json``, ``sweep.md`` (one table) and
``sweep.png`` (error, memory and step time against top_k, one line per max_dist, ParticleFormer as
a dashed line). The grid is a sensitivity study: nothing in the main results table is chosen from it.

Legend: B batch, k steps, N object particles, M tool points.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import statistics
import time
from pathlib import Path

import torch

from services.common.checks import at_least
from services.sim import dataset as ds
from services.worldmodel.evaluation.metrics import EvalConfig, evaluate_episodes, summarize
from services.worldmodel.evaluation.table import fmt

log = logging.getLogger(__name__)


@dataclasses.dataclass
class SweepConfig:
    """The grid and the shared training settings.

    Attributes:
        top_k: GBND ``top_k`` values (paper: 5, 10, 15).
        max_dist: GBND ``max_dist`` values in metres.
        train: ``TrainConfig`` fields shared by every model (epochs, steps_per_epoch, batch_size ...).
        gbnd_net: other GBND config overrides (widths); pf_net: ParticleFormer config overrides.
        particleformer: also train and measure a ParticleFormer.
        eval_k: rollout steps of the test metrics.
        profile_steps: timed training steps per model (after 2 warm-up steps).
    """

    top_k: tuple[int, ...] = (5, 10, 15)
    max_dist: tuple[float, ...] = (0.02, 0.05, 0.1)
    train: dict = dataclasses.field(default_factory=dict)
    gbnd_net: dict = dataclasses.field(default_factory=dict)
    pf_net: dict = dataclasses.field(default_factory=dict)
    particleformer: bool = True
    eval_k: int = 5
    profile_steps: int = 10

    def __post_init__(self) -> None:
        self.top_k = tuple(int(v) for v in self.top_k)
        self.max_dist = tuple(float(v) for v in self.max_dist)
        if not self.top_k or min(self.top_k) < 1:
            raise ValueError(f"top_k must be non-empty values >= 1, got {self.top_k}")
        if not self.max_dist or min(self.max_dist) <= 0:
            raise ValueError(f"max_dist must be non-empty values > 0, got {self.max_dist}")
        at_least(self, 1, "eval_k", "profile_steps")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def profile_train_step(net: torch.nn.Module, windows, batch_size: int, alpha: float, temperature: float,
                       steps: int = 10, seed: int = 0) -> dict:
    """Time and memory of one training step of ``net`` on a fixed batch (the net is trained a few steps).

    Returns:
        ``step_ms`` (median), ``step_ms_all``, ``saved_mb`` (autograd saved tensors), ``cuda_peak_mb``
        (None on CPU), ``edges_per_receiver`` (GBND only, else None).
    """
    from services.worldmodel.losses import hybrid_loss

    device = next(net.parameters()).device
    w = windows.sample(batch_size, torch.Generator().manual_seed(seed))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    net.train()

    def forward():
        pred = net.rollout(w.obj_x, w.material, w.tool_x, w.tool_arm, w.actions, w.obj_mask, w.tool_mask)
        return hybrid_loss(pred, w.target, w.obj_mask, w.target_mask, alpha, temperature)

    def step():
        loss = forward()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(2):
        step()
    times = []
    for _ in range(steps):
        _sync(device)
        t0 = time.perf_counter()
        step()
        _sync(device)
        times.append(1e3 * (time.perf_counter() - t0))
    seen: dict[int, int] = {}

    def pack(t):
        try:
            s = t.untyped_storage()
            seen.setdefault(s.data_ptr(), s.nbytes())
        except (RuntimeError, NotImplementedError):  # a tensor without storage (e.g. a wrapper)
            pass
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss = forward()
    del loss
    cuda_peak = None
    if device.type == "cuda":
        torch.cuda.empty_cache()
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        step()
        _sync(device)
        cuda_peak = (torch.cuda.max_memory_allocated(device) - base) / 2**20
    edges = None
    if hasattr(net, "graph"):
        g = net.graph(w.obj_x, w.tool_x, w.obj_mask, w.tool_mask)
        receivers = torch.cat([w.obj_mask, w.tool_mask], dim=1)
        edges = float(g.mask.sum()) / max(1, int(receivers.sum()))
    return {"step_ms": statistics.median(times), "step_ms_all": [round(t, 3) for t in times],
            "saved_mb": sum(seen.values()) / 2**20, "cuda_peak_mb": cuda_peak, "edges_per_receiver": edges}


def _train_and_measure(data: Path, out: Path, kind: str, net_over: dict, cfg: SweepConfig, device: str,
                       progress: bool) -> dict:
    from services.worldmodel.checkpoint import load_world_model
    from services.worldmodel.data import load_split
    from services.worldmodel.registry import build_network
    from services.worldmodel.train import TrainConfig, resolve_device, train

    tcfg = TrainConfig(**{**cfg.train, "kind": kind, "net": dict(net_over), "device": device})
    t0 = time.perf_counter()
    res = train(data, out, tcfg, progress=progress)
    train_s = time.perf_counter() - t0
    wm = load_world_model(res.model_path, resolve_device(device))
    summary = summarize(evaluate_episodes(wm, ds.episode_paths(data, "test"), EvalConfig(k=cfg.eval_k)))
    windows = load_split(data, "train", tcfg.k, tcfg.source, resolve_device(device))
    torch.manual_seed(tcfg.seed)
    fresh = build_network(wm.arch, dataclasses.asdict(wm.net.cfg)).to(resolve_device(device))
    fresh.norm.load_state_dict(wm.net.norm.state_dict())
    prof = profile_train_step(fresh, windows, tcfg.batch_size, tcfg.alpha, tcfg.temperature, cfg.profile_steps,
                              tcfg.seed)
    return {"kind": kind, "name": wm.name, "checkpoint": str(res.model_path), "config": dataclasses.asdict(wm.net.cfg),
            "train_s_this_call": round(train_s, 2), "epochs_run": res.metrics.get("epochs_run"),
            "metrics": summary, "profile": prof}


def run_sweep(data: str | Path, out: str | Path, cfg: SweepConfig, device: str = "cpu",
              progress: bool = True) -> dict:
    """Train, evaluate and profile the grid; write ``sweep.json``, ``sweep.md``, ``sweep.png``.

    Training folders are reused: a rerun resumes unfinished models and re-measures finished ones.
    """
    data, out = Path(data), Path(out)
    manifest = ds.load_manifest(data)
    if not ds.episode_paths(data, "test"):
        raise ValueError(f"dataset {data} has no test episodes")
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for k in cfg.top_k:
        for d in cfg.max_dist:
            name = f"gbnd_k{k}_d{d:g}"
            log.info("sweep: %s", name)
            row = _train_and_measure(data, out / name, "gbnd", {**cfg.gbnd_net, "top_k": k, "max_dist": d}, cfg,
                                     device, progress)
            rows.append({"label": f"GBND top_k={k} max_dist={d:g}", "top_k": k, "max_dist": d, **row})
    if cfg.particleformer:
        log.info("sweep: particleformer")
        row = _train_and_measure(data, out / "particleformer", "particleformer", cfg.pf_net, cfg, device, progress)
        rows.append({"label": "ParticleFormer", "top_k": None, "max_dist": None, **row})
    result = {"task": manifest["task"], "data": str(data.resolve()), "device": device, "eval_k": cfg.eval_k,
              "train": cfg.train, "gbnd_net": cfg.gbnd_net, "pf_net": cfg.pf_net, "rows": rows,
              "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (out / "sweep.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / "sweep.md").write_text(sweep_table(result))
    sweep_plot(out / "sweep.png", result)
    return result


def sweep_table(result: dict) -> str:
    """One Markdown table: a row per model, errors and training cost."""
    cuda = any(r["profile"]["cuda_peak_mb"] is not None for r in result["rows"])
    head = ["Model", "edges / particle", "MSE 1-step (m²)", "CD+HD 1-step (m)", f"MSE {result['eval_k']}-step (m²)",
            f"CD+HD {result['eval_k']}-step (m)", "train step (ms)", "autograd memory (MB)"]
    if cuda:
        head.append("CUDA peak (MB)")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in result["rows"]:
        m, p = r["metrics"], r["profile"]
        cells = [r["label"], fmt(p["edges_per_receiver"]), fmt(m["step1"]["mse"]), fmt(m["step1"]["cd_hd"]),
                 fmt(m["rollout"]["mse"]), fmt(m["rollout"]["cd_hd"]), f"{p['step_ms']:.1f}", f"{p['saved_mb']:.1f}"]
        if cuda:
            cells.append(fmt(p["cuda_peak_mb"]))
        lines.append("| " + " | ".join(cells) + " |")
    tr = result["train"]
    return ("\n".join(lines) + f"\n\nTask {result['task']}, test split, device {result['device']}; every model "
            f"trained with the same settings {json.dumps(tr, sort_keys=True)}.\n")


def sweep_plot(path: str | Path, result: dict) -> Path:
    """Error, memory and step time against top_k (one line per max_dist; ParticleFormer dashed)."""
    from services.worldmodel.evaluation.plots import _plt, save_figure

    plt = _plt()
    k = result["eval_k"]
    panels = ((lambda r: r["metrics"]["rollout"]["mse"], f"test MSE, {k}-step mean (m²)", True),
              (lambda r: r["profile"]["saved_mb"], "autograd memory per step (MB)", False),
              (lambda r: r["profile"]["step_ms"], "training step (ms, median)", False))
    gb = [r for r in result["rows"] if r["kind"] == "gbnd"]
    pf = [r for r in result["rows"] if r["kind"] != "gbnd"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), dpi=100)
    for ax, (value, title, logy) in zip(axes, panels):
        for d in sorted({r["max_dist"] for r in gb}):
            rs = sorted((r for r in gb if r["max_dist"] == d), key=lambda r: r["top_k"])
            ax.plot([r["top_k"] for r in rs], [value(r) for r in rs], marker="o", label=f"GBND max_dist={d:g} m")
        for r in pf:
            ax.axhline(value(r), color="k", ls="--", lw=1, label=r["label"])
        ax.set_xlabel("GBND top_k")
        ax.set_title(title, fontsize=9)
        ax.grid(True, alpha=0.3)
        if logy:
            ax.set_yscale("log")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{result['task']}: GBND top_k / max_dist sensitivity vs ParticleFormer ({result['device']})")
    return save_figure(fig, path)
