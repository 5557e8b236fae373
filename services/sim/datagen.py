"""Dataset generation: many episodes of one task, in parallel, resumable.

Workers write each episode file themselves (atomically) and report its checksum; the parent alone
updates ``manifest.json`` (also atomically) after every finished episode. A killed run leaves at
most temporary files, which the next run deletes; episodes already in the manifest are skipped,
and complete episode files that the manifest missed (killed between the two renames) are adopted.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing as mp
import os
import signal
import time
from pathlib import Path

import numpy as np

from services.common.checks import at_least
from services.sim import dataset as ds

log = logging.getLogger(__name__)


def episode_seed(base_seed: int, index: int) -> int:
    """Seed of episode ``index`` in a dataset generated with ``base_seed`` (independent streams)."""
    return int(np.random.SeedSequence([base_seed, index]).generate_state(1, np.uint32)[0])


@dataclasses.dataclass
class DatagenConfig:
    """What `pf datagen` generates.

    Attributes:
        task: task name.
        episodes: number of episodes in the dataset.
        out: dataset folder.
        workers: worker processes (1 = in this process).
        seed: base seed; episode i uses `episode_seed(seed, i)`.
        frames: frames per episode.
        render: also render the stereo pair, depth and segmentation.
        width, height: render size.
        val_fraction, test_fraction: split sizes.
        layout: the scene layout (``services.sim.tasks.LAYOUTS``; rope_sweeping's differ, the other
            tasks have one scene for both and record no layout).
        policy: the task's data policy variant (``Task.variants``, recorded in the manifest when
            set; "" its default policy).
    """

    task: str
    episodes: int
    out: str
    workers: int = 1
    seed: int = 0
    frames: int = 30
    render: bool = False
    width: int = 640
    height: int = 360
    val_fraction: float = 0.1
    test_fraction: float = 0.1
    layout: str = "train"
    policy: str = ""

    def __post_init__(self) -> None:
        from services.sim.tasks import LAYOUTS, get_task
        get_task(self.task).check_policy(self.policy)  # unknown tasks and variants: ValueError naming the known
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        at_least(self, 1, "episodes", "workers")
        at_least(self, 2, "frames")
        at_least(self, 16, "width", "height")

    def settings(self) -> dict:
        """Settings that define the data (recorded in the manifest; a resume must match them). The
        layout is recorded for a task whose layouts differ and the policy where it is a variant, so the
        other manifests stay as they were."""
        from services.sim.tasks import get_task
        out = {"seed": self.seed, "frames": self.frames, "render": self.render, "width": self.width,
               "height": self.height, "episodes": self.episodes, "val_fraction": self.val_fraction,
               "test_fraction": self.test_fraction}
        if get_task(self.task).build_test is not None:
            out["layout"] = self.layout
        if self.policy:
            out["policy"] = self.policy
        return out


_RENDERER = None


def _work(job: tuple) -> dict:
    """Generate and write one episode (runs in a worker process)."""
    global _RENDERER
    task, index, seed, folder, frames, render, width, height, layout, policy = job
    from services.sim.episode import EpisodeConfig, run_episode
    if render and (_RENDERER is None or (_RENDERER.width, _RENDERER.height) != (width, height)):
        # one renderer per worker process, made again when a later run in the same process asks another size
        from services.sim.render import StereoRenderer
        if _RENDERER is not None:
            _RENDERER.close()
        _RENDERER = StereoRenderer(width=width, height=height)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        ep, health = run_episode(task, seed, EpisodeConfig(frames=frames, layout=layout, policy=policy), renderer=_RENDERER if render else None)
    except (FloatingPointError, ValueError) as exc:  # a diverged simulation or an unplaceable layout
        return {"index": index, "seed": seed, "error": f"{type(exc).__name__}: {exc}"}
    name = ds.episode_filename(index)
    ds.write_episode(Path(folder) / name, ep)
    return {"index": index, "file": name, "seed": seed, "frames": ep.n_frames,
            "sha256": ds.file_sha256(Path(folder) / name), "seconds": time.perf_counter() - t0,
            "cpu_seconds": time.process_time() - c0,
            "max_penetration": health.max_penetration, "max_strain": health.max_strain}


def _open_manifest(cfg: DatagenConfig, folder: Path) -> dict:
    from services.sim.tasks import get_task
    if (folder / ds.MANIFEST).exists():
        man = ds.load_manifest(folder)
        old = man["settings"]
        mismatch = {k: (old.get(k), v) for k, v in cfg.settings().items() if old.get(k) != v}
        if man["task"] != cfg.task or man["generator_version"] != ds.GENERATOR_VERSION or mismatch:
            raise ValueError(f"{folder} holds a different dataset (task {man['task']}, generator "
                             f"{man['generator_version']}, differing settings {mismatch}); use another --out")
        return man
    return ds.new_manifest(cfg.task, get_task(cfg.task).materials, cfg.settings())


def _adopt_orphans(cfg: DatagenConfig, folder: Path, man: dict) -> None:
    """Add complete episode files that a killed run wrote but did not list."""
    listed = {e["file"] for e in man["episodes"]}
    for i in range(cfg.episodes):
        name = ds.episode_filename(i)
        if name in listed or not (folder / name).exists():
            continue
        try:
            ep = ds.read_episode(folder / name, render=False)
        except (OSError, ValueError) as e:
            log.warning("removing unreadable %s: %s", name, e)
            (folder / name).unlink()
            continue
        if ep.seed != episode_seed(cfg.seed, i) or ep.n_frames != cfg.frames:
            log.warning("removing %s: seed/frames do not match this dataset", name)
            (folder / name).unlink()
            continue
        split = ds.assign_split(i, cfg.episodes, cfg.val_fraction, cfg.test_fraction)
        ds.upsert_entry(man, ds.manifest_entry(folder, name, ep.seed, split, ep.n_frames))
        log.info("adopted %s written by an interrupted run", name)


def generate(cfg: DatagenConfig, progress: bool = True) -> dict:
    """Generate (or finish) the dataset ``cfg.out``.

    Args:
        cfg: what to generate.
        progress: show a tqdm bar with rate and ETA.

    Returns:
        The final manifest.

    Raises:
        EpisodeFailures: some episodes failed (all others are written; a rerun retries them).
    """
    folder = Path(cfg.out)
    folder.mkdir(parents=True, exist_ok=True)
    for tmp in folder.glob(".*.tmp"):
        tmp.unlink()  # left by a killed writer; never a complete episode
    man = _open_manifest(cfg, folder)
    _adopt_orphans(cfg, folder, man)
    ds.write_manifest(folder, man)
    done = {e["file"] for e in man["episodes"] if (folder / e["file"]).exists()}
    man["episodes"] = [e for e in man["episodes"] if e["file"] in done]
    jobs = [(cfg.task, i, episode_seed(cfg.seed, i), str(folder), cfg.frames, cfg.render, cfg.width, cfg.height,
             cfg.layout, cfg.policy)
            for i in range(cfg.episodes) if ds.episode_filename(i) not in done]
    log.info("%s: %d of %d episodes to generate in %s", cfg.task, len(jobs), cfg.episodes, folder)
    from tqdm import tqdm
    bar = tqdm(total=cfg.episodes, initial=cfg.episodes - len(jobs), desc=f"datagen {cfg.task}", unit="ep",
               disable=not progress, dynamic_ncols=True)
    pool = None
    failed: list[dict] = []
    try:
        if cfg.workers == 1 or len(jobs) <= 1:
            results = map(_work, jobs)
        else:
            # Rendering workers start from a clean forkserver: a child forked from a process that
            # has used software OpenGL (llvmpipe keeps a thread pool) deadlocks in its first render.
            method = "forkserver" if cfg.render else "fork"
            pool = mp.get_context(method).Pool(min(cfg.workers, len(jobs)), initializer=_worker_init,
                                               initargs=(os.getpid() if method == "fork" else None,))
            results = pool.imap_unordered(_work, jobs)
        for r in results:
            if "error" in r:
                failed.append(r)
                log.error("episode %d (seed %d) failed: %s", r["index"], r["seed"], r["error"])
                continue
            split = ds.assign_split(r["index"], cfg.episodes, cfg.val_fraction, cfg.test_fraction)
            ds.upsert_entry(man, {"file": r["file"], "seed": r["seed"], "split": split, "sha256": r["sha256"],
                                  "frames": r["frames"]})
            ds.write_manifest(folder, man)
            bar.update(1)
            log.debug("%s in %.2fs (penetration %.2f mm, strain %.4f)", r["file"], r["seconds"],
                      r["max_penetration"] * 1000, r["max_strain"])
    finally:
        bar.close()
        if pool is not None:  # all results are in (or we are unwinding): stop the workers
            pool.terminate()
            pool.join()
    if failed:
        raise EpisodeFailures(failed)
    return ds.load_manifest(folder)


class EpisodeFailures(RuntimeError):
    """Some episodes could not be generated (the others are written and listed)."""

    def __init__(self, failed: list[dict]):
        super().__init__(f"{len(failed)} episode(s) failed: "
                         + "; ".join(f"#{r['index']} seed {r['seed']}: {r['error']}" for r in failed[:5]))
        self.failed = failed


def _worker_init(parent: int | None) -> None:
    # One simulation per core: keep numpy/BLAS from oversubscribing the cores we split across.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's software rasteriser: one thread per worker
    # A parent killed with SIGKILL runs no clean-up; without this its workers would live on
    # (blocked on the task queue, or still writing an episode beside a resumed run).
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        log.debug("no prctl: workers will not follow a killed parent")
    if parent is not None and os.getppid() != parent:
        os._exit(0)  # the parent died before we could ask to follow it (a forkserver child follows
        # the server, which exits with the parent)
