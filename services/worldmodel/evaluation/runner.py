"""``pf eval``: evaluate world-model checkpoints on a dataset's test split and write the report.

Output folder:

- ``results.json``: task, dataset (path, manifest hash), windowing, and per model its name,
  kind, checkpoint, training dataset hash, and ``metrics.summarize`` figures; ``reference``: the
  same figures for "nothing moves" (``metrics.NoMotion``), the floor any model must beat; per model
  and for the reference, ``interaction``: each material's captured motion and error below "nothing
  moves" on the windows where it moves (``interaction.summarize_interaction``);
- ``table.md``: the paper-shaped tables (one-step, and mean over the k-step rollout), then the
  interaction section (``table.interaction_table``);
- ``rollout_error.png``: error vs rollout step per model;
- ``overlay.png``: predicted vs true particles for a few steps of one test window;
- ``attention.png`` (when a ParticleFormer is among the models): block-wise attention heat map.

Only the test split is read. The window shown in the figures is the test window with the largest
true motion (a display choice; no number in the table depends on it).

Legend: k steps, N object particles, M tool points.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

import numpy as np
import torch

from services.sim import dataset as ds
from services.worldmodel.evaluation import plots
from services.worldmodel.evaluation.attention import attention_map
from services.worldmodel.evaluation.interaction import materials_in, summarize_interaction
from services.worldmodel.evaluation.metrics import EvalConfig, NoMotion, episode_rollouts, evaluate_episodes, summarize
from services.worldmodel.evaluation.table import MULTI_MATERIAL, interaction_table, method_labels, results_table

log = logging.getLogger(__name__)


def _manifest_sha(folder: Path) -> str:
    from services.worldmodel.checkpoint import manifest_sha256

    return manifest_sha256(folder)


def display_window(paths: list[Path], k: int) -> tuple[Path, int]:
    """The (episode, start) of the test window whose particles move most over k steps."""
    best = (paths[0], 0, -1.0)
    for p in paths:
        ep = ds.read_episode(p, render=False)
        if ep.n_frames <= k:
            continue
        motion = np.linalg.norm(ep.points[k:] - ep.points[:-k], axis=-1).mean(-1)  # (T - k,)
        t = int(motion.argmax())
        if motion[t] > best[2]:
            best = (p, t, float(motion[t]))
    return best[0], best[1]


def write_table(out: Path, results: list[dict], interaction_tasks: tuple[str, ...] | None = None,
                interaction_results: list[dict] | None = None) -> Path:
    """``table.md`` with the one-step and the k-step tables of ``results``, then the interaction
    section (``table.interaction_table``) of the tasks in ``interaction_tasks`` (None = every task)
    when their results hold interaction figures: results without them give the two tables alone,
    byte for byte as before the section existed. ``interaction_results``, when given, are the runs
    the section is built from instead (held-out evaluation sets; their data folders are listed)."""
    text = ("## One-step prediction\n\n" + results_table(results, "step1")
            + "\n## k-step rollout (mean over steps 1..k)\n\n" + results_table(results, "rollout"))
    section = interaction_table(results if interaction_results is None else interaction_results, interaction_tasks)
    if section and interaction_results is not None:
        sources = sorted({f"{r['task']}: `{os.path.relpath(r['data'])}`" for r in interaction_results
                          if interaction_tasks is None or r["task"] in interaction_tasks})
        section += f"\nScored on held-out evaluation sets that no model trained on ({'; '.join(sources)}).\n"
    if section:
        text += "\n## Interaction (each material on the windows where it moves)\n\n" + section
    path = out / "table.md"
    path.write_text(text)
    return path


def run_eval(task: str, data: str | Path, checkpoints: list[str | Path], out: str | Path,
             cfg: EvalConfig | None = None, device: str = "cpu", figures: bool = True,
             progress: bool = True) -> dict:
    """Evaluate checkpoints on the test split of ``data`` and write the report into ``out``.

    Args:
        task: expected task (the dataset's and every checkpoint's).
        data: dataset folder.
        checkpoints: ``model.pt`` files.
        out: output folder (created).
        cfg: windowing (default k = 5, every start frame).
        device: torch device for the models.
        figures: also write the PNGs.
        progress: tqdm bars.

    Returns:
        The results dict written to ``results.json``.

    Raises:
        ValueError: task mismatch, no test episodes, a checkpoint of another task.
    """
    from services.worldmodel.checkpoint import load_world_model

    cfg = cfg or EvalConfig()
    data, out = Path(data), Path(out)
    manifest = ds.load_manifest(data)
    if manifest["task"] != task:
        raise ValueError(f"dataset {data} holds task {manifest['task']!r}, not {task!r}")
    paths = ds.episode_paths(data, "test")
    if not paths:
        raise ValueError(f"dataset {data} has no test episodes")
    if not checkpoints:
        raise ValueError("no checkpoints given")
    out.mkdir(parents=True, exist_ok=True)
    sha = _manifest_sha(data)
    models, wms = [], []
    for c in checkpoints:
        wm = load_world_model(c, device)
        trained_task = wm.meta.get("task") or ""
        if trained_task and trained_task != task:
            raise ValueError(f"{c} was trained on task {trained_task!r}, evaluating {task!r}")
        trained_sha = (wm.meta.get("dataset") or {}).get("manifest_sha256")
        if trained_sha and trained_sha != sha:
            log.warning("%s was trained on another dataset version (manifest %s, evaluating %s)", c,
                        trained_sha[:12], sha[:12])
        t0 = time.perf_counter()
        extra = {}
        if wm.arch == "dinowm":  # an image model: frames in, lifted particles out (no MSE)
            from services.worldmodel.dinowm.evaluate import evaluate_episodes as evaluate_frames

            errors, extra = evaluate_frames(wm, paths, cfg, data, task, progress=progress)
        else:
            errors = evaluate_episodes(wm, paths, cfg, progress=progress, interaction=True)
        summary = summarize(errors)
        if materials_in(errors):
            extra["interaction"] = summarize_interaction(errors)
        log.info("%s on %s: one-step MSE %.3g CD %.4g CD+HD %.4g (%d windows, %.1f s)", wm.name, task,
                 summary["step1"].get("mse", float("nan")), summary["step1"]["cd"], summary["step1"]["cd_hd"],
                 summary["windows"], time.perf_counter() - t0)
        models.append({"name": wm.name, "kind": wm.kind, "arch": wm.arch, "checkpoint": str(Path(c).resolve()),
                       "trained_on_manifest_sha256": trained_sha, "config": wm.meta.get("config", {}),
                       "train_config": wm.meta.get("train_config") or {},
                       "eval_s": round(time.perf_counter() - t0, 3), "metrics": summary, **extra})
        wms.append(wm)
    still = evaluate_episodes(NoMotion(), paths, cfg, interaction=True)
    reference = {"name": NoMotion.name, "kind": NoMotion.kind, "metrics": summarize(still),
                 "interaction": summarize_interaction(still)}
    results = {"task": task, "split": "test", "data": str(data.resolve()), "manifest_sha256": sha,
               "generator_version": manifest["generator_version"], "episodes": len(paths), "k": cfg.k,
               "stride": cfg.stride, "models": models, "reference": reference,
               "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    particle = [i for i, wm in enumerate(wms) if wm.arch != "dinowm"]  # the figures draw particle rollouts
    if figures and particle:
        results["figures"] = make_figures(out, task, paths, [wms[i] for i in particle],
                                          [method_labels(models)[i] for i in particle], [models[i] for i in particle],
                                          cfg)
    if figures and len(particle) < len(wms):  # an image model: its predicted frames beside the true ones
        from services.worldmodel.dinowm.evaluate import frames_figure

        path, t = display_window(paths, cfg.k)
        for wm in (w for w in wms if w.arch == "dinowm"):
            results.setdefault("figures", {})[f"frames:{wm.name}"] = frames_figure(out, wm, data, path, t, cfg.k)
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    write_table(out, [results])
    return results


@torch.no_grad()
def make_figures(out: Path, task: str, paths: list[Path], wms: list, labels: list[str], models: list[dict],
                 cfg: EvalConfig) -> dict:
    """Write the three figures; returns {figure: file name} and the attention block matrix."""
    figs: dict = {}
    curves = {lb: m["metrics"]["per_step"] for lb, m in zip(labels, models)}
    plots.rollout_error_plot(out / "rollout_error.png", task, curves)
    figs["rollout_error"] = "rollout_error.png"
    path, t = display_window(paths, cfg.k)
    ep = ds.read_episode(path, render=False)
    one = EvalConfig(k=cfg.k, stride=10**9, batch_size=1)
    sub = _window_episode(ep, t, cfg.k)
    preds = {}
    truth = None
    for lb, wm in zip(labels, wms):
        _, pred, tr = episode_rollouts(wm, sub, one)
        preds[lb], truth = pred[0].numpy(), tr[0].numpy()
    tool = np.stack([ep.tool_points[t] + _arm_shift(ep, t, s) for s in range(1, cfg.k + 1)])
    steps = sorted({1, (cfg.k + 1) // 2, cfg.k})
    plots.overlay_plot(out / "overlay.png", task, truth, preds, ep.material, tool, steps, start=ep.points[t])
    figs["overlay"] = "overlay.png"
    figs["window"] = {"episode": path.name, "start": t}
    pf = [(lb, wm) for lb, wm in zip(labels, wms) if getattr(wm.net, "kind", None) == "particleformer"]
    if pf:
        lb, wm = pf[0]
        amap = attention_map(wm, ep.points[t], ep.material, ep.tool_points[t], ep.tool_arm, ep.actions[t])
        plots.attention_plot(out / "attention.png", f"{task}: {lb} attention ordered by material", amap)
        figs["attention"] = "attention.png"
        figs["attention_block"] = {"model": wm.name, "groups": amap.groups,
                                   "share": [[round(float(v), 4) for v in row] for row in amap.block]}
    return figs


def _arm_shift(ep: ds.Episode, t: int, s: int) -> np.ndarray:
    """(M, 3) displacement of each tool point after s commanded steps from frame t."""
    cum = ep.actions[t:t + s].sum(0)  # (A,)
    arm = ep.tool_arm.astype(int)
    return np.stack([cum[3 * arm + i] for i in range(3)], axis=1)


def _window_episode(ep: ds.Episode, t: int, k: int) -> ds.Episode:
    """The k + 1 frames t..t+k of an episode as an episode of its own."""
    import dataclasses

    return dataclasses.replace(ep, points=ep.points[t:t + k + 1], tool_points=ep.tool_points[t:t + k + 1],
                               actions=ep.actions[t:t + k], ee_pose=ep.ee_pose[t:t + k + 1], render=None,
                               perceived=None)


def merge_tables(folders: list[str | Path], out: str | Path,
                 interaction_folders: list[str | Path] | None = None) -> Path:
    """One ``table.md`` over the tasks of several result folders; its interaction section from
    ``interaction_folders`` when given (else from ``folders``)."""
    from services.worldmodel.evaluation.table import load_results

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = load_results(folders)
    inter = load_results(interaction_folders) if interaction_folders else None
    (out / "results_all.json").write_text(json.dumps(results, indent=1) + "\n")
    return write_table(out, results, MULTI_MATERIAL, inter)
