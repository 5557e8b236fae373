"""DINO-WM on ``pf eval``'s test windows: frames in, lifted particles out, the same CD and CD+HD.

For every test episode and every start frame t of ``metrics.window_starts`` (the windows every
other row is scored on), the rendered stereo pair at t is encoded, the predictor rolls the
features out k steps with the recorded actions, the decoder turns each predicted step back into
a stereo pair, and ``lift.Lifter`` turns that pair into particles (``lift.carry_absent``: an
object perception misses in a predicted frame stays where it was last seen, from the lift of the
start frame on). Each lifted cloud is compared with the true particles at t + s with
``services.common.geometry`` (Chamfer, Hausdorff). MSE needs correspondence, which a lifted
cloud has not: it is left out (a dash in the table).

Two references come with it, on the same windows and through the same lifting: ``lifted_truth``
(the rendered true frame at t + s lifted: the floor any image model scored this way has, the
perception error) and ``lifted_no_motion`` (the lifted start frame kept: "nothing moves" as an
image model sees it).

Each window's per-material centroid shifts and errors (``interaction.lifted_window_motion``) are
gathered too, for ``pf eval``'s interaction section.

Legend: W windows, k steps, P lifted slots, N true particles.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from services.common import geometry
from services.sim import dataset as ds
from services.worldmodel.dinowm.frames import ensure_frames, read_camera, read_frames
from services.worldmodel.dinowm.lift import Lifted, Lifter, carry_absent
from services.worldmodel.dinowm.train import frame_spec, proprio_of
from services.worldmodel.evaluation.interaction import lifted_window_motion
from services.worldmodel.evaluation.metrics import EvalConfig, summarize, window_starts

log = logging.getLogger(__name__)

LIFT_METRICS = ("cd", "hd", "cd_hd")


def cloud_errors(lifted: list[Lifted], truth: np.ndarray) -> dict[str, np.ndarray]:
    """CD, HD and CD+HD (n,) of lifted clouds against true clouds (n, N, 3).

    A cloud with no valid slot at all (perception found nothing, in this frame or before) cannot
    be scored by distance; it is given the table's centre as its one point (a bad, defined guess).
    """
    pts = torch.from_numpy(np.stack([c.points for c in lifted]))
    mask = torch.from_numpy(np.stack([c.valid for c in lifted]))
    empty = ~mask.any(1)
    if empty.any():
        pts[empty, 0] = torch.tensor([0.45, 0.0, 0.0])
        mask[empty, 0] = True
    b = torch.from_numpy(np.ascontiguousarray(truth, np.float32))
    cd = geometry.chamfer(pts, b, mask).double().numpy()
    hd = geometry.hausdorff(pts, b, mask).double().numpy()
    return {"cd": cd, "hd": hd, "cd_hd": cd + hd}


@torch.no_grad()
def evaluate_episodes(wm, paths: list[Path], cfg: EvalConfig, data_dir: str | Path, task: str,
                      progress: bool = False) -> tuple[dict[str, np.ndarray], dict]:
    """Per-window, per-step errors of a DINO-WM over the episodes (of ``data_dir``'s test split).

    Returns:
        (errors: dict of (W, k) arrays for ``LIFT_METRICS`` plus ``episode`` and ``start`` (W,) and the
        ``interaction.motion_key`` arrays,
        extra: {"lifted_truth": summary, "lifted_no_motion": summary, "lift": counters}).
    """
    from tqdm import tqdm

    net = wm.net
    spec = frame_spec(net.cfg)
    folder = ensure_frames(data_dir, spec, "test")
    lifter = Lifter(task, read_camera(folder), (spec.width, spec.height))
    dev = wm.device
    parts: dict[str, list] = {key: [] for key in (*LIFT_METRICS, "episode", "start")}
    ref_truth: dict[str, list] = {key: [] for key in LIFT_METRICS}
    ref_still: dict[str, list] = {key: [] for key in LIFT_METRICS}
    counts = {"frames_lifted": 0, "objects_carried": 0, "objects_missing": 0}
    for i, path in enumerate(tqdm(paths, desc=f"eval {wm.name}", disable=not progress, leave=False)):
        ep = ds.read_episode(path, render=False)
        starts = window_starts(ep.n_frames, cfg.k, cfg.stride)
        if not starts:
            log.warning("%s has %d frames: no %d-step window", path, ep.n_frames, cfg.k)
            continue
        left, right = read_frames(folder, path.name)
        true_lifts = [lifter(left[t], right[t]) for t in range(ep.n_frames)]  # each frame once
        proprio = torch.from_numpy(proprio_of(ep))
        actions = torch.from_numpy(ep.actions)
        err = {key: np.zeros((len(starts), cfg.k)) for key in LIFT_METRICS}
        truth_err = {key: np.zeros((len(starts), cfg.k)) for key in LIFT_METRICS}
        still_err = {key: np.zeros((len(starts), cfg.k)) for key in LIFT_METRICS}
        for j in range(0, len(starts), cfg.batch_size):
            t = torch.tensor(starts[j:j + cfg.batch_size])
            steps = t[:, None] + torch.arange(cfg.k)  # (B, k) action indices
            z0 = net.encode(torch.from_numpy(left)[t].to(dev), torch.from_numpy(right)[t].to(dev))
            z = net.rollout_features(z0, proprio[t].to(dev), actions[steps].to(dev))  # (B, k, S, D)
            pl, pr = net.decode(z.flatten(0, 1))
            pl, pr = pl.cpu().numpy(), pr.cpu().numpy()
            for b, t0 in enumerate(t.tolist()):
                row = j + b
                clouds, prev = [], true_lifts[t0]
                for s in range(cfg.k):
                    cur, carried = carry_absent(lifter(pl[b * cfg.k + s], pr[b * cfg.k + s]), prev)
                    counts["frames_lifted"] += 1
                    counts["objects_carried"] += carried
                    counts["objects_missing"] += len(cur.absent)
                    clouds.append(cur)
                    prev = cur
                target = ep.points[t0 + 1:t0 + cfg.k + 1]
                for key, v in cloud_errors(clouds, target).items():
                    err[key][row] = v
                for key, v in lifted_window_motion(ep.points[t0], target, ep.material, true_lifts[t0],
                                                   clouds).items():
                    parts.setdefault(key, []).append(v)
                for key, v in cloud_errors(true_lifts[t0 + 1:t0 + cfg.k + 1], target).items():
                    truth_err[key][row] = v
                for key, v in cloud_errors([true_lifts[t0]] * cfg.k, target).items():
                    still_err[key][row] = v
        for key in LIFT_METRICS:
            parts[key].append(err[key])
            ref_truth[key].append(truth_err[key])
            ref_still[key].append(still_err[key])
        parts["episode"].append(np.full(len(starts), i))
        parts["start"].append(np.asarray(starts))
    if not parts["start"]:
        raise ValueError(f"no episode of {len(paths)} has more than k={cfg.k} frames")
    errors = {key: np.concatenate(v) for key, v in parts.items()}
    extra = {"lifted_truth": summarize({k: np.concatenate(v) for k, v in ref_truth.items()}),
             "lifted_no_motion": summarize({k: np.concatenate(v) for k, v in ref_still.items()}),
             "lift": counts, "frames": str(folder)}
    log.info("%s: %d predicted frames lifted, %d objects carried over from an earlier frame, %d never found",
             wm.name, counts["frames_lifted"], counts["objects_carried"], counts["objects_missing"])
    return errors, extra


@torch.no_grad()
def frames_figure(out: Path, wm, data_dir: str | Path, path: Path, start: int, k: int) -> str:
    """``frames_<name>.png``: the true left frames t..t+k over the decoded predictions of one window,
    and the start frame's reconstruction (what the frozen autoencoder keeps); returns the file name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    net = wm.net
    folder = ensure_frames(data_dir, frame_spec(net.cfg), "test")
    ep = ds.read_episode(path, render=False)
    left, right = read_frames(folder, path.name)
    k = min(k, ep.n_frames - 1 - start)
    z0 = net.encode(torch.from_numpy(left[start:start + 1]), torch.from_numpy(right[start:start + 1]))
    z = net.rollout_features(z0, torch.from_numpy(proprio_of(ep)[start:start + 1]),
                             torch.from_numpy(ep.actions[start:start + k]).unsqueeze(0))
    pred = net.decode(z[0])[0].numpy()
    recon = net.decode(z0)[0].numpy()[0]
    fig, axes = plt.subplots(2, k + 1, figsize=(2.6 * (k + 1), 3.2), dpi=110, squeeze=False)
    for s in range(k + 1):
        axes[0, s].imshow(left[start + s])
        axes[0, s].set_title(f"true t+{s}", fontsize=8)
        axes[1, s].imshow(recon if s == 0 else pred[s - 1])
        axes[1, s].set_title("reconstructed t" if s == 0 else f"predicted t+{s}", fontsize=8)
    for ax in axes.ravel():
        ax.axis("off")
    fig.suptitle(f"{wm.name}: {path.name} from frame {start} (left eye)", fontsize=9)
    fig.tight_layout()
    name = f"frames_{wm.name}.png"
    fig.savefig(out / name)
    plt.close(fig)
    return name
