"""``pf eval all``: regenerate the data from seeds, train every model per task, rebuild the whole table.

Per task, with the project's own commands (run as subprocesses, each logged with its exact argv):

1. ``pf datagen --task T --episodes E --frames F --seed S --out DATA/T`` (resumes; the same seed
   gives the same episodes, so the test split is regenerated, not copied);
2. ``pf train --task T --data DATA/T --model KIND --out MODELS/T/KIND ...`` for each model kind
   (ParticleFormer, ParticleFormer-CD, GBND, and DINO-WM on the multi-material tasks: ``kinds_for``);
   a finished ``model.pt`` is reused unless ``--retrain``; an interrupted training resumes from its
   ``last.pt``;
3. ``pf eval --task T --data DATA/T --checkpoints ... --out OUT/eval/T`` (test split only);
4. a model card ``MODELS/T/KIND/card.json`` per model: the data manifest hash, the train command,
   the validation metrics chosen on, and the test metrics;

The no-motion plateau rule (validation only): a run whose best validation loss is not at least
``plateau_margin`` below that of "nothing moves" on the same validation windows has learned
nothing (its output is one small vector for every particle). It is moved to
``MODELS/T/KIND/plateau/seed<S>/`` and the model is trained again with the next ``--seed``, up to
``seeds`` runs; the card lists every run's check. The test split plays no part in it.

then ``pf eval --results OUT/eval/* --out OUT`` merges every task into ``OUT/table.md``.
``OUT/all.json`` records every command, its exit code and wall time.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import subprocess
import sys
import time
from pathlib import Path

from services.common.checks import at_least
from services.common.tasks import TASKS as TASK_SPECS

log = logging.getLogger(__name__)

ALL_TASKS = tuple(TASK_SPECS)  # the task table (services/common/tasks.py), in the results table's order
ALL_KINDS = ("particleformer", "particleformer-cd", "gbnd")
# Image world models (trained on frames rendered beside the dataset); the paper's Table 1 has DINO-WM
# on the multi-material tasks, so by default they are trained there only.
IMAGE_KINDS = ("dinowm",)
KNOWN_KINDS = ALL_KINDS + IMAGE_KINDS
MULTI_MATERIAL = tuple(name for name, spec in TASK_SPECS.items() if spec.multi_material)
DEFAULT_EPISODES = 100
# box_pushing keeps the 300 episodes its shipped models (the ones `pf demo` plans with) were trained on.
TASK_EPISODES = {"box_pushing": 300}
# The files of one training run, moved together when the run is set aside as stuck on the plateau.
RUN_FILES = ("model.pt", "best.pt", "last.pt", "log.jsonl", "loss.png", "card.json")


def kinds_for(task: str, kinds: tuple[str, ...] | None) -> tuple[str, ...]:
    """Model kinds trained for ``task``: ``kinds`` when given, else the particle models everywhere
    and the image models on the multi-material tasks."""
    if kinds is not None:
        return tuple(kinds)
    return ALL_KINDS + (IMAGE_KINDS if task in MULTI_MATERIAL else ())


def episodes_for(task: str, episodes: int | None) -> int:
    """Episodes generated for ``task``: ``episodes`` when given, else the task's documented default."""
    return episodes if episodes is not None else TASK_EPISODES.get(task, DEFAULT_EPISODES)


@dataclasses.dataclass
class PipelineConfig:
    """What ``pf eval all`` builds.

    Attributes:
        out: report folder (``table.md``, ``all.json``, ``eval/<task>/``).
        data_dir: dataset root (``<data_dir>/<task>``).
        models_dir: checkpoint root (``<models_dir>/<task>/<kind>/model.pt`` + ``card.json``).
        tasks: tasks to run.
        kinds: model kinds to train for every task; None = ``kinds_for``'s default (DINO-WM on the
            multi-material tasks only).
        episodes: episodes per task; None = ``TASK_EPISODES`` or ``DEFAULT_EPISODES``.
        frames, seed, workers: ``pf datagen`` settings.
        preset: the ``pf train --preset`` of every model (default ``cpu-small``, the schedule this
            pipeline's 100-episode table was trained with; ``train_args`` may override its fields).
        train_args: extra ``pf train`` flags shared by every model (e.g. ``["--epochs", "2"]``).
        eval_k: rollout steps of ``pf eval``.
        retrain: train again even when ``model.pt`` exists (``--restart``).
        device: ``pf train`` / ``pf eval`` device.
        seeds: training runs allowed per model while they stay on the no-motion plateau (seeds
            ``S, S+1, ...`` from ``--seed`` in ``train_args``, default 0); 1 turns the rule off.
        plateau_margin: how far (a fraction) a run's best validation loss must be below that of
            "nothing moves" to count as having left the plateau.
    """

    out: str
    data_dir: str
    models_dir: str = "models"
    tasks: tuple[str, ...] = ALL_TASKS
    kinds: tuple[str, ...] | None = None
    episodes: int | None = None
    frames: int = 30
    seed: int = 0
    workers: int = 1
    preset: str = "cpu-small"
    train_args: tuple[str, ...] = ()
    eval_k: int = 5
    retrain: bool = False
    device: str = "cpu"
    seeds: int = 3
    plateau_margin: float = 0.02

    def __post_init__(self) -> None:
        self.tasks, self.train_args = tuple(self.tasks), tuple(self.train_args)
        self.kinds = None if self.kinds is None else tuple(self.kinds)
        bad = [t for t in self.tasks if t not in ALL_TASKS]
        if bad or not self.tasks:
            raise ValueError(f"tasks must be among {ALL_TASKS}, got {list(self.tasks)}")
        if self.kinds is not None and (not self.kinds or any(k not in KNOWN_KINDS for k in self.kinds)):
            raise ValueError(f"kinds must be among {KNOWN_KINDS}, got {list(self.kinds)}")
        if not 0.0 <= self.plateau_margin < 1.0:
            raise ValueError(f"plateau_margin must be in [0, 1), got {self.plateau_margin}")
        at_least(self, 1, *(name for name in ("episodes", "frames", "workers", "eval_k", "seeds")
                            if getattr(self, name) is not None))
        if self.frames <= self.eval_k:
            raise ValueError(f"frames ({self.frames}) must exceed eval_k ({self.eval_k})")


class CommandFailed(RuntimeError):
    """A pipeline step exited non-zero."""


def _pf(argv: list[str], record: list[dict]) -> None:
    cmd = [sys.executable, "-m", "services.cli", *argv]
    shown = "pf " + " ".join(argv)
    log.info("$ %s", shown)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    record.append({"command": shown, "rc": proc.returncode, "wall_s": round(time.perf_counter() - t0, 2)})
    if proc.returncode != 0:
        raise CommandFailed(f"`{shown}` exited {proc.returncode}:\n{proc.stdout[-3000:]}")


def write_card(model_dir: Path, task: str, kind: str, data: Path, train_cmd: str, test: dict | None,
               datagen_cmd: str = "", plateau: dict | None = None) -> Path:
    """``card.json`` beside a ``model.pt``: data hash, the commands that made the data and the
    model, validation and test metrics."""
    from services.worldmodel.checkpoint import manifest_sha256, read_checkpoint

    ck = read_checkpoint(model_dir / "model.pt")
    card = {"name": ck["name"], "kind": kind, "task": task, "arch": ck["arch"], "config": ck["config"],
            "data": str(data), "datagen_command": datagen_cmd, "data_manifest_sha256": manifest_sha256(data),
            "trained_on_manifest_sha256": ck["dataset"].get("manifest_sha256"), "command": f"{datagen_cmd} && {train_cmd}" if datagen_cmd else train_cmd,
            "train_config": ck.get("train_config"), "git_revision": ck.get("git_revision"),
            "val_metrics": ck.get("metrics"), "test_metrics": test}
    if plateau is not None:
        card["plateau_check"] = plateau
    path = model_dir / "card.json"
    path.write_text(json.dumps(card, indent=1) + "\n")
    return path


def run_all(cfg: PipelineConfig) -> dict:
    """Run the whole pipeline (see the module doc); returns the ``all.json`` record."""
    out, data_root, models_root = Path(cfg.out), Path(cfg.data_dir), Path(cfg.models_dir)
    out.mkdir(parents=True, exist_ok=True)
    record: dict = {"config": dataclasses.asdict(cfg), "commands": [], "tasks": {},
                    "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    cmds = record["commands"]
    try:
        _run_tasks(cfg, out, data_root, models_root, record)
        record["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    finally:
        (out / "all.json").write_text(json.dumps(record, indent=1) + "\n")
    return record


def _unfinished(model_dir: Path) -> bool:
    """A ``model.pt`` whose training stopped before its schedule's last epoch (a time budget, a
    kill) and that ``last.pt`` beside it can continue."""
    from services.worldmodel.checkpoint import read_checkpoint

    last = model_dir / "last.pt"
    if not last.exists():
        return False
    ck = read_checkpoint(last)
    return int((ck.get("training_state") or {}).get("epoch", 0)) < int(ck["train_config"]["epochs"])


def _trained_on(model: Path) -> str | None:
    from services.worldmodel.checkpoint import read_checkpoint

    return read_checkpoint(model)["dataset"].get("manifest_sha256")


def plateau_check(model: Path, data: Path, margin: float) -> dict:
    """A run's best validation loss against "nothing moves" on its own validation windows.

    Checkpoints from before ``pf train`` recorded ``val_no_motion_loss`` get it computed here,
    on the windows their training validated on (same split, seed and count).
    """
    import torch

    from services.worldmodel.checkpoint import read_checkpoint
    from services.worldmodel.data import load_split
    from services.worldmodel.train import TrainConfig, evaluate_no_motion, validation_index

    ck = read_checkpoint(model)
    metrics = ck["metrics"]
    tc = {**dataclasses.asdict(TrainConfig(kind=ck["kind"])), **(ck.get("train_config") or {})}
    no_motion = metrics.get("val_no_motion_loss")
    if no_motion is None:
        windows = load_split(data, "val", tc["k"], tc["source"], torch.device("cpu"))
        if windows is None:
            windows = load_split(data, "train", tc["k"], tc["source"], torch.device("cpu"))
        index = validation_index(len(windows), tc["seed"], tc["val_windows"])
        no_motion = evaluate_no_motion(windows, index, tc["alpha"], tc["temperature"])["loss"]
    val = float(metrics["val_loss"])
    return {"seed": int(tc["seed"]), "val_loss": val, "no_motion_val_loss": float(no_motion),
            "gain": 1.0 - val / float(no_motion), "stuck": val > (1.0 - margin) * float(no_motion)}


def _split_seed(train_args: tuple[str, ...]) -> tuple[int, list[str]]:
    """``--seed S`` out of the shared pf train flags: (S or 0, the other flags)."""
    args, seed = list(train_args), 0
    for i, a in enumerate(args):
        if a == "--seed" and i + 1 < len(args):
            seed = int(args[i + 1])
            return seed, args[:i] + args[i + 2:]
        if a.startswith("--seed="):
            return int(a.split("=", 1)[1]), args[:i] + args[i + 1:]
    return seed, args


def _set_aside(mdir: Path, seed: int) -> Path:
    """Move one run's files to ``mdir/plateau/seed<seed>/`` (replacing an older copy)."""
    dest = mdir / "plateau" / f"seed{seed}"
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    for name in RUN_FILES:
        if (mdir / name).exists():
            (mdir / name).replace(dest / name)
    return dest


def _train_kind(cfg: PipelineConfig, task: str, kind: str, data: Path, mdir: Path, cmds: list[dict]) -> tuple[str, dict]:
    """Train (or reuse, or continue) one model with the plateau rule; returns (train command, plateau record)."""
    from services.worldmodel.checkpoint import manifest_sha256, read_checkpoint

    first_seed, shared = _split_seed(cfg.train_args)
    base = ["train", "--task", task, "--data", str(data), "--model", kind, "--out", str(mdir),
            "--device", cfg.device, "--preset", cfg.preset, "--no-progress", *shared]
    model = mdir / "model.pt"
    stale = model.exists() and _trained_on(model) != manifest_sha256(data)
    if stale:
        log.warning("%s was trained on another version of %s: training again", model, data)
    fresh = cfg.retrain or stale
    if fresh and (mdir / "plateau").exists():
        shutil.rmtree(mdir / "plateau")
    seed = first_seed
    if model.exists() and not fresh:
        seed = int(read_checkpoint(model)["train_config"]["seed"])  # a later seed kept by an earlier run
    while True:
        argv = base + (["--seed", str(seed)] if seed != 0 else [])
        unfinished = not fresh and _unfinished(mdir)
        if unfinished:
            log.info("%s stopped before its last epoch: continuing it from last.pt", model)
        if fresh or unfinished or not model.exists():
            _pf(argv + (["--restart"] if fresh else []), cmds)
        else:
            log.info("reusing %s", model)
        check = plateau_check(model, data, cfg.plateau_margin)
        if not check["stuck"] or seed + 1 >= first_seed + cfg.seeds:
            break
        dest = _set_aside(mdir, seed)
        log.warning("%s %s seed %d stayed on the no-motion plateau (validation loss %.5f, nothing moves %.5f): "
                    "set aside in %s, training seed %d", task, kind, seed, check["val_loss"],
                    check["no_motion_val_loss"], dest, seed + 1)
        seed, fresh = seed + 1, True
    if check["stuck"]:
        log.warning("%s %s: every one of %d seeds stayed on the no-motion plateau; keeping seed %d",
                    task, kind, cfg.seeds, seed)
    earlier = sorted((mdir / "plateau").glob("seed*/model.pt"), key=lambda p: int(p.parent.name[4:]))
    runs = [dict(plateau_check(p, data, cfg.plateau_margin), dir=str(p.parent.relative_to(mdir))) for p in earlier]
    record = {"margin": cfg.plateau_margin, "kept_seed": seed, "runs": runs + [dict(check, dir=".")]}
    return "pf " + " ".join(argv), record


def _run_tasks(cfg: PipelineConfig, out: Path, data_root: Path, models_root: Path, record: dict) -> None:
    cmds = record["commands"]
    eval_dirs = []
    for task in cfg.tasks:
        data = data_root / task
        gen = ["datagen", "--task", task, "--episodes", str(episodes_for(task, cfg.episodes)), "--frames",
               str(cfg.frames), "--seed", str(cfg.seed), "--out", str(data)]
        _pf(gen + ["--workers", str(cfg.workers), "--no-progress"], cmds)
        _pf(["data", "check", str(data)], cmds)
        ckpts, train_cmds, plateaus = [], {}, {}
        kinds = kinds_for(task, cfg.kinds)
        for kind in kinds:
            mdir = models_root / task / kind
            train_cmds[kind], plateaus[kind] = _train_kind(cfg, task, kind, data, mdir, cmds)
            ckpts.append(mdir / "model.pt")
        edir = out / "eval" / task
        _pf(["eval", "--task", task, "--data", str(data), "--checkpoints", *map(str, ckpts), "--out", str(edir),
             "--k", str(cfg.eval_k), "--device", cfg.device, "--no-progress"], cmds)
        results = json.loads((edir / "results.json").read_text())
        for kind, m in zip(kinds, results["models"]):
            test = {"step1": m["metrics"]["step1"], "rollout": m["metrics"]["rollout"],
                    "windows": m["metrics"]["windows"], "k": results["k"]}
            write_card(models_root / task / kind, task, kind, data, train_cmds[kind], test,
                       datagen_cmd="pf " + " ".join(gen), plateau=plateaus[kind])
        record["tasks"][task] = {"data": str(data), "manifest_sha256": results["manifest_sha256"],
                                 "eval": str(edir), "checkpoints": [str(c) for c in ckpts]}
        eval_dirs.append(edir)
    _pf(["eval", "--results", *map(str, eval_dirs), "--out", str(out)], cmds)
