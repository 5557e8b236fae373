"""``pf eval all``: regenerate the data from seeds, train every model per task, rebuild the whole table.

Per task, with the project's own commands (run as subprocesses, each logged with its exact argv):

1. ``pf datagen --task T --episodes E --frames F --seed S --out DATA/T`` (resumes; the same seed
   gives the same episodes, so the test split is regenerated, not copied);
2. ``pf train --task T --data DATA/T --model KIND --out MODELS/T/KIND ...`` for each model kind
   (ParticleFormer, ParticleFormer-CD, GBND); a finished ``model.pt`` is reused unless
   ``--retrain``; an interrupted training resumes from its ``last.pt``;
3. ``pf eval --task T --data DATA/T --checkpoints ... --out OUT/eval/T`` (test split only);
4. a model card ``MODELS/T/KIND/card.json`` per model: the data manifest hash, the train command,
   the validation metrics chosen on, and the test metrics;

then ``pf eval --results OUT/eval/* --out OUT`` merges every task into ``OUT/table.md``.
``OUT/all.json`` records every command, its exit code and wall time.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

log = logging.getLogger(__name__)

ALL_TASKS = ("rope", "granular", "cloth", "box_pushing", "cloth_gathering", "rope_maneuver", "rope_sweeping")
ALL_KINDS = ("particleformer", "particleformer-cd", "gbnd")
DEFAULT_EPISODES = 100
# box_pushing keeps the 300 episodes its shipped models (the ones `pf demo` plans with) were trained on.
TASK_EPISODES = {"box_pushing": 300}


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
        kinds: model kinds to train per task.
        episodes: episodes per task; None = ``TASK_EPISODES`` or ``DEFAULT_EPISODES``.
        frames, seed, workers: ``pf datagen`` settings.
        train_args: extra ``pf train`` flags shared by every model (e.g. ``["--epochs", "2"]``).
        eval_k: rollout steps of ``pf eval``.
        retrain: train again even when ``model.pt`` exists (``--restart``).
        device: ``pf train`` / ``pf eval`` device.
    """

    out: str
    data_dir: str
    models_dir: str = "models"
    tasks: tuple[str, ...] = ALL_TASKS
    kinds: tuple[str, ...] = ALL_KINDS
    episodes: int | None = None
    frames: int = 30
    seed: int = 0
    workers: int = 1
    train_args: tuple[str, ...] = ()
    eval_k: int = 5
    retrain: bool = False
    device: str = "cpu"

    def __post_init__(self) -> None:
        self.tasks, self.kinds, self.train_args = tuple(self.tasks), tuple(self.kinds), tuple(self.train_args)
        bad = [t for t in self.tasks if t not in ALL_TASKS]
        if bad or not self.tasks:
            raise ValueError(f"tasks must be among {ALL_TASKS}, got {list(self.tasks)}")
        bad = [k for k in self.kinds if k not in ALL_KINDS]
        if bad or not self.kinds:
            raise ValueError(f"kinds must be among {ALL_KINDS}, got {list(self.kinds)}")
        for name in ("episodes", "frames", "workers", "eval_k"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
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
               datagen_cmd: str = "") -> Path:
    """``card.json`` beside a ``model.pt``: data hash, the commands that made the data and the
    model, validation and test metrics."""
    from services.worldmodel.checkpoint import manifest_sha256, read_checkpoint

    ck = read_checkpoint(model_dir / "model.pt")
    card = {"name": ck["name"], "kind": kind, "task": task, "arch": ck["arch"], "config": ck["config"],
            "data": str(data), "datagen_command": datagen_cmd, "data_manifest_sha256": manifest_sha256(data),
            "trained_on_manifest_sha256": ck["dataset"].get("manifest_sha256"), "command": f"{datagen_cmd} && {train_cmd}" if datagen_cmd else train_cmd,
            "train_config": ck.get("train_config"), "git_revision": ck.get("git_revision"),
            "val_metrics": ck.get("metrics"), "test_metrics": test}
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


def _run_tasks(cfg: PipelineConfig, out: Path, data_root: Path, models_root: Path, record: dict) -> None:
    from services.worldmodel.checkpoint import manifest_sha256

    cmds = record["commands"]
    eval_dirs = []
    for task in cfg.tasks:
        data = data_root / task
        gen = ["datagen", "--task", task, "--episodes", str(episodes_for(task, cfg.episodes)), "--frames",
               str(cfg.frames), "--seed", str(cfg.seed), "--out", str(data)]
        _pf(gen + ["--workers", str(cfg.workers), "--no-progress"], cmds)
        _pf(["data", "check", str(data)], cmds)
        ckpts, train_cmds = [], {}
        for kind in cfg.kinds:
            mdir = models_root / task / kind
            argv = ["train", "--task", task, "--data", str(data), "--model", kind, "--out", str(mdir),
                    "--device", cfg.device, "--no-progress", *cfg.train_args]
            train_cmds[kind] = "pf " + " ".join(argv)
            stale = (mdir / "model.pt").exists() and _trained_on(mdir / "model.pt") != manifest_sha256(data)
            if stale:
                log.warning("%s was trained on another version of %s: training again", mdir / "model.pt", data)
            unfinished = not stale and _unfinished(mdir)
            if unfinished:
                log.info("%s stopped before its last epoch: continuing it from last.pt", mdir / "model.pt")
            if cfg.retrain or stale or unfinished or not (mdir / "model.pt").exists():
                _pf(argv + (["--restart"] if cfg.retrain or stale else []), cmds)
            else:
                log.info("reusing %s", mdir / "model.pt")
            ckpts.append(mdir / "model.pt")
        edir = out / "eval" / task
        _pf(["eval", "--task", task, "--data", str(data), "--checkpoints", *map(str, ckpts), "--out", str(edir),
             "--k", str(cfg.eval_k), "--device", cfg.device, "--no-progress"], cmds)
        results = json.loads((edir / "results.json").read_text())
        for kind, m in zip(cfg.kinds, results["models"]):
            test = {"step1": m["metrics"]["step1"], "rollout": m["metrics"]["rollout"],
                    "windows": m["metrics"]["windows"], "k": results["k"]}
            write_card(models_root / task / kind, task, kind, data, train_cmds[kind], test,
                       datagen_cmd="pf " + " ".join(gen))
        record["tasks"][task] = {"data": str(data), "manifest_sha256": results["manifest_sha256"],
                                 "eval": str(edir), "checkpoints": [str(c) for c in ckpts]}
        eval_dirs.append(edir)
    _pf(["eval", "--results", *map(str, eval_dirs), "--out", str(out)], cmds)
