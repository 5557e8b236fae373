"""World-model checkpoints: one ``torch.save`` file per model, loadable with ``weights_only=True``.

Format ``pf-worldmodel-1``, a dict of plain data and tensors:

- ``format``: ``"pf-worldmodel-1"``
- ``name``: model name; ``kind``: what was trained (``particleformer``, ``particleformer-cd``,
  ``gbnd``); ``arch``: the network architecture (a key of ``services.worldmodel.registry``)
- ``config``: ``dataclasses.asdict`` of the architecture's config (rebuilds the network)
- ``state_dict``: every parameter and buffer, including the normalisation buffers
- ``normalization``: the same normalisation as plain numbers (for humans and other tools)
- ``materials``: ``{code: name}`` of the object materials the one-hot covers
- ``task``; ``dataset``: ``{"path", "manifest_sha256", "generator_version", "episodes"}``
- ``git_revision`` of the code that trained it; ``torch_version``; ``created`` (ISO UTC)
- ``train_config``: the ``TrainConfig`` as a dict; ``metrics``: final / best evaluation figures
- ``training_state`` (optional, present in ``last.pt`` while training): ``epoch``, ``step``,
  ``optimizer``, ``scheduler``, ``rng`` (torch, numpy, python), ``best_val``, ``history``

Writes are atomic (temporary file, fsync, rename). ``save_checkpoint`` then ``read_checkpoint``
gives back identical tensors (bit-exact), and the rebuilt network produces identical outputs.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import logging
import os
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from services.common.messages import MATERIALS
from services.worldmodel.registry import WorldModel, build_network, get_arch

log = logging.getLogger(__name__)

FORMAT = "pf-worldmodel-1"
MATERIAL_NAMES = MATERIALS
_REQUIRED = ("format", "name", "kind", "arch", "config", "state_dict")


def git_revision(repo: str | os.PathLike | None = None) -> str:
    """``git rev-parse HEAD`` of the source tree (``+dirty`` if it has local changes), or ``unknown``."""
    cwd = Path(repo) if repo else Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "services"],
                               cwd=cwd, capture_output=True, text=True, timeout=10).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def manifest_sha256(dataset_dir: str | os.PathLike) -> str:
    """SHA-256 of a dataset's ``manifest.json`` bytes (the manifest holds every episode's hash)."""
    return hashlib.sha256((Path(dataset_dir) / "manifest.json").read_bytes()).hexdigest()


def make_checkpoint(net: nn.Module, *, name: str, kind: str, arch: str, task: str = "", dataset: dict | None = None,
                    train_config: dict | None = None, metrics: dict | None = None,
                    training_state: dict | None = None) -> dict:
    """Assemble the checkpoint dict of ``net`` (tensors are cloned to CPU)."""
    get_arch(arch)  # fail early on an unregistered arch
    state = {k: v.detach().to("cpu", copy=True) for k, v in net.state_dict().items()}
    return {
        "format": FORMAT,
        "name": name,
        "kind": kind,
        "arch": arch,
        "config": dataclasses.asdict(net.cfg),
        "state_dict": state,
        "normalization": net.norm.as_dict(),
        "materials": {int(m): MATERIAL_NAMES.get(int(m), f"material_{int(m)}") for m in net.cfg.materials},
        "task": task,
        "dataset": dict(dataset or {}),
        "git_revision": git_revision(),
        "torch_version": str(torch.__version__),
        "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "train_config": dict(train_config or {}),
        "metrics": dict(metrics or {}),
        "training_state": training_state,
    }


def save_checkpoint(path: str | os.PathLike, ckpt: dict) -> Path:
    """Write a checkpoint dict atomically."""
    missing = [k for k in _REQUIRED if k not in ckpt]
    if missing:
        raise ValueError(f"checkpoint lacks {missing}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(ckpt, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_checkpoint(path: str | os.PathLike) -> dict:
    """Read and validate a checkpoint dict (``weights_only``: no code runs while loading).

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a world-model checkpoint of a known format.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for corrupt or foreign files
        raise ValueError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path}: format {got!r}, expected {FORMAT!r}")
    missing = [k for k in _REQUIRED if k not in ckpt]
    if missing:
        raise ValueError(f"{path}: checkpoint lacks {missing}")
    return ckpt


def network_from_checkpoint(ckpt: dict, device: str | torch.device = "cpu") -> nn.Module:
    """Rebuild the network of a checkpoint dict and load its weights (strict)."""
    net = build_network(ckpt["arch"], ckpt["config"])
    net.load_state_dict(ckpt["state_dict"], strict=True)
    return net.to(device)


def world_model_from_checkpoint(ckpt: dict, device: str | torch.device = "cpu") -> WorldModel:
    net = network_from_checkpoint(ckpt, device)
    meta: dict[str, Any] = {k: ckpt.get(k) for k in ("task", "dataset", "git_revision", "created", "metrics",
                                                    "normalization", "materials", "train_config", "config")}
    return WorldModel(net, name=ckpt["name"], kind=ckpt["kind"], arch=ckpt["arch"], meta=meta)


def load_world_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> WorldModel:
    """Load a checkpoint file as a ``WorldModel`` on ``device`` (``"cpu"``, ``"cuda"``, ``"cuda:1"``).

    Raises:
        FileNotFoundError, ValueError: see ``read_checkpoint``; ValueError also for an unknown arch.
    """
    ckpt = read_checkpoint(path)
    wm = world_model_from_checkpoint(ckpt, device)
    wm.meta["checkpoint"] = str(Path(path).resolve())
    log.info("loaded %s (%s) from %s on %s", wm.name, wm.kind, path, device)
    return wm
