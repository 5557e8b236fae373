"""Episodes -> k-step training windows, held as padded tensors on the training device.

A window starts at frame t of an episode and holds the state at t (object particles, tool
points), the k actions t..t+k-1 and the target clouds at t+1..t+k. Targets are either the
ground-truth particles (``source="truth"``, with correspondence, so MSE is defined too) or the
perceived point clouds (``source="perceived"``: no correspondence, a validity mask per frame;
the model then also starts from the perceived cloud, as on the real robot).

Every episode is padded to the largest N, M and T of the split once, at load time; a batch is
then a gather by (episode, start) indices, with no per-sample Python work. Padded object slots
carry the first material code of the data (they are masked out of attention anyway).

Legend: E episodes, T frames, N object particles (or perceived slots), M tool points,
A action width, k rollout steps, B batch.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import torch

from services.sim import dataset as ds
from services.sim.stats import MOVE_THRESHOLD_M
from services.worldmodel import rigid

log = logging.getLogger(__name__)

SOURCES = ("truth", "perceived")


@dataclasses.dataclass
class Window:
    """A batch of k-step windows (all tensors on one device).

    Attributes:
        obj_x: (B, N, 3) object particles at the start frame.
        material: (B, N) long material codes.
        obj_mask: (B, N) bool valid object slots at the start frame.
        tool_x: (B, M, 3) tool points at the start frame.
        tool_arm: (B, M) long arm index per tool point.
        tool_mask: (B, M) bool.
        actions: (B, k, A).
        target: (B, k, N, 3) target clouds after each step.
        target_mask: (B, k, N) bool.
        corresponds: whether target slot i is start slot i's particle (MSE is meaningful).
    """

    obj_x: torch.Tensor
    material: torch.Tensor
    obj_mask: torch.Tensor
    tool_x: torch.Tensor
    tool_arm: torch.Tensor
    tool_mask: torch.Tensor
    actions: torch.Tensor
    target: torch.Tensor
    target_mask: torch.Tensor
    corresponds: bool


class EpisodeWindows:
    """All k-step windows of the episodes of one split.

    Args:
        paths: episode files.
        k: rollout steps per window.
        source: ``truth`` or ``perceived``.
        device: where the tensors live.
    """

    def __init__(self, paths: list[Path], k: int, source: str = "truth",
                 device: str | torch.device = "cpu") -> None:
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        if source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
        if not paths:
            raise ValueError("no episode files given")
        self.k, self.source, self.device = k, source, torch.device(device)
        eps = [ds.read_episode(p, render=False) for p in paths]
        if source == "perceived":
            lacking = [str(p) for p, e in zip(paths, eps) if e.perceived is None]
            if lacking:
                raise ValueError(f"source='perceived' but {len(lacking)} episodes lack perceived/points: {lacking[:3]}")
        self.task = eps[0].task
        widths = {e.actions.shape[1] for e in eps}
        if len(widths) != 1:
            raise ValueError(f"episodes disagree on action width: {sorted(widths)}")
        self.action_dim = widths.pop()
        self.n_episodes = len(eps)
        self.frames = np.array([e.n_frames for e in eps])
        if int(self.frames.max()) <= k:
            raise ValueError(f"episodes have at most {int(self.frames.max())} frames; k={k} needs more than k")
        self._pack(eps)
        # Window starts: every t with t + k < T of its episode.
        starts = [(i, t) for i, T in enumerate(self.frames) for t in range(int(T) - k)]
        self.starts = torch.tensor(starts, dtype=torch.long, device=self.device)  # (W, 2)
        self.favoured: torch.Tensor | None = None  # (F,) window numbers ``sample`` draws a share from
        self.favour_share = 0.0
        log.info("%d episodes, %d windows (k=%d, source=%s, N<=%d, M<=%d)", self.n_episodes, len(starts), k,
                 source, self.points.shape[2], self.tool.shape[2])

    def _pack(self, eps: list[ds.Episode]) -> None:
        E, T = len(eps), int(self.frames.max())
        if self.source == "truth":
            clouds = [(e.points, np.ones(e.points.shape[:2], bool), e.material) for e in eps]
        else:
            clouds = [(e.perceived.points, e.perceived.valid, e.perceived.material) for e in eps]
        N = max(c[0].shape[1] for c in clouds)
        M = max(e.tool_points.shape[1] for e in eps)
        pts = np.zeros((E, T, N, 3), np.float32)
        valid = np.zeros((E, T, N), bool)
        mat = np.zeros((E, N), np.int64)
        tool = np.zeros((E, T, M, 3), np.float32)
        tmask = np.zeros((E, M), bool)
        arm = np.zeros((E, M), np.int64)
        acts = np.zeros((E, T - 1, self.action_dim), np.float32)
        materials: set[int] = set()
        for i, (e, (p, v, m)) in enumerate(zip(eps, clouds)):
            t, n = p.shape[:2]
            pts[i, :t, :n], valid[i, :t, :n], mat[i, :n] = p, v, m
            tool[i, :t, : e.tool_points.shape[1]] = e.tool_points
            tmask[i, : e.tool_points.shape[1]] = True
            arm[i, : e.tool_arm.shape[0]] = e.tool_arm
            acts[i, : t - 1] = e.actions
            materials |= set(np.unique(m[v.any(0)]).tolist())
        self.object_id = None
        if self.source == "truth":
            oid = np.full((E, N), -1, np.int64)  # -1: padding
            for i, e in enumerate(eps):
                oid[i, : e.object_id.shape[0]] = e.object_id
            self.object_id = torch.from_numpy(oid).to(self.device)  # (E, N)
        self.materials = sorted(materials - {ds.END_EFFECTOR})
        if not self.materials:
            raise ValueError("episodes hold no object particles with a material code")
        # Padded slots and slots never valid get a known code (they are masked out anyway).
        mat[~valid.any(1)] = self.materials[0]
        dev = self.device
        self.points = torch.from_numpy(pts).to(dev)  # (E, T, N, 3)
        self.valid = torch.from_numpy(valid).to(dev)  # (E, T, N)
        self.material = torch.from_numpy(mat).to(dev)  # (E, N)
        self.tool = torch.from_numpy(tool).to(dev)  # (E, T, M, 3)
        self.tool_mask = torch.from_numpy(tmask).to(dev)  # (E, M)
        self.tool_arm = torch.from_numpy(arm).to(dev)  # (E, M)
        self.actions = torch.from_numpy(acts).to(dev)  # (E, T-1, A)

    def reduce_rigid(self, k: int) -> None:
        """Keep ``k`` particles of each rigid object of every episode (``services.worldmodel.rigid``).

        The kept ones are a farthest-point sample of the object on its episode's first frame, the
        same slots in every frame, so targets keep their correspondence; the other materials keep
        all theirs. Episodes whose rigid objects already have ``k`` or fewer are left as they are.

        Raises:
            ValueError: ``k`` not valid for ``rigid_points``, perceived windows (their slots follow
                no particle from frame to frame, so no subset is the same particles throughout),
                or an episode with two rigid objects of one material (a rollout could not tell
                them apart).
        """
        k = rigid.check_rigid_points(k)
        if not k:
            return
        if self.object_id is None:
            raise ValueError("rigid_points needs source='truth': perceived slots are not the same particles "
                             "from frame to frame")
        E, T, N, _ = self.points.shape
        real = self.valid.any(1)  # (E, N)
        keep = real.clone()
        for code in rigid.RIGID_MATERIALS:
            body = (self.material == code) & real  # (E, N)
            for e in torch.nonzero(body.any(1)).flatten().tolist():
                ids = self.object_id[e][body[e]].unique()
                if len(ids) > 1:
                    raise ValueError(f"episode {e} holds {len(ids)} rigid objects of material {code} "
                                     f"(ids {ids.tolist()}); rigid_points needs one per material")
            chosen = rigid.farthest_points(self.points[:, 0], body, k)
            keep &= ~body | chosen
        order, slot = rigid.kept_slots(keep)  # (E, N') each
        width = order.shape[1]
        before = int(real.sum())
        self.points = self.points.gather(2, order[:, None, :, None].expand(E, T, width, 3)).contiguous()
        self.valid = self.valid.gather(2, order[:, None, :].expand(E, T, width)) & slot[:, None]
        self.material = torch.where(slot, self.material.gather(1, order), self.materials[0])
        self.object_id = torch.where(slot, self.object_id.gather(1, order), -1)
        log.info("rigid_points=%d: %d of %d object particles kept (N<=%d)", k, int(keep.sum()), before, width)

    def __len__(self) -> int:
        return int(self.starts.shape[0])

    def all_materials_move(self, threshold: float = MOVE_THRESHOLD_M) -> torch.Tensor:
        """(W,) bool: the windows in which every material's centroid moves more than ``threshold`` (m)
        from the window's first frame to its last: in a multi-material task, the windows where the tool
        moves the material it does not hold too (rope_sweeping: the rope and the grains), as `pf data stats`
        and `pf eval`'s interaction metrics count them (``services.sim.stats``). Needs ``source="truth"``
        (a perceived cloud's centroid jitters with what the camera sees)."""
        if self.source != "truth":
            raise ValueError("all_materials_move needs source='truth'")
        e, t = self.starts.unbind(1)  # (W,)
        moving = torch.ones(len(self), dtype=torch.bool, device=self.device)
        for code in self.materials:
            mask = (self.valid & (self.material == code)[:, None, :]).float()  # (E, T, N)
            count = mask.sum(-1).clamp(min=1.0)  # (E, T)
            centroid = (self.points * mask[..., None]).sum(2) / count[..., None]  # (E, T, 3)
            shift = (centroid[e, t + self.k] - centroid[e, t]).norm(dim=-1)  # (W,)
            present = mask[e, t].sum(-1) > 0
            moving &= ~present | (shift > threshold)
        return moving

    def favour(self, windows: torch.Tensor, share: float) -> None:
        """Draw ``share`` of every ``sample`` batch from the windows flagged in ``windows`` (W,) bool,
        the rest from all windows as before (``share`` 0: uniform, the paper's sampling)."""
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"favour share must be in [0, 1], got {share}")
        chosen = torch.nonzero(windows.to(self.device)).flatten()
        if share > 0 and chosen.numel() == 0:
            raise ValueError("no window to favour: none of the flagged windows exists")
        self.favoured, self.favour_share = (chosen, float(share)) if share > 0 else (None, 0.0)

    def batch(self, index: torch.Tensor) -> Window:
        """Windows number ``index`` (B,) (long, any device) as one padded batch."""
        e, t = self.starts[index.to(self.device)].unbind(1)  # (B,), (B,)
        steps = t.unsqueeze(1) + torch.arange(1, self.k + 1, device=self.device)  # (B, k)
        return Window(
            obj_x=self.points[e, t], material=self.material[e], obj_mask=self.valid[e, t],
            tool_x=self.tool[e, t], tool_arm=self.tool_arm[e], tool_mask=self.tool_mask[e],
            actions=self.actions[e.unsqueeze(1), steps - 1],
            target=self.points[e.unsqueeze(1), steps], target_mask=self.valid[e.unsqueeze(1), steps],
            corresponds=self.source == "truth")

    def sample(self, batch_size: int, generator: torch.Generator, shard: tuple[int, int] = (0, 1)) -> Window:
        """A random batch of windows (random episodes and start frames), drawn with ``generator``.

        Args:
            batch_size: windows of the whole (global) batch.
            generator: the sampling stream; every process of a data-parallel run holds the same one.
            shard: ``(rank, world_size)``: the rank-th of ``world_size`` contiguous equal slices of
                the global batch (the default is all of it). The processes draw the same indices
                and keep disjoint slices, so together they train on the batch one process would.

        With ``favour`` set, the batch's first ``share`` of windows come from the favoured ones.
        """
        rank, world = shard
        if batch_size % world or not 0 <= rank < world:
            raise ValueError(f"shard {shard} does not split a batch of {batch_size}")
        idx = torch.randint(len(self), (batch_size,), generator=generator)  # (B,)
        if self.favoured is not None:
            n = round(self.favour_share * batch_size)
            pick = torch.randint(self.favoured.numel(), (n,), generator=generator)
            idx[:n] = self.favoured.cpu()[pick]
        per = batch_size // world
        return self.batch(idx[rank * per:(rank + 1) * per])

    def normalization(self) -> dict:
        """Statistics for ``Normalizer.set``: centre and scale of positions, motion and displacement."""
        pv = self.valid.unsqueeze(-1)
        obj = self.points[pv.expand_as(self.points)].view(-1, 3)
        tool = self.tool[self.tool_mask[:, None, :, None].expand_as(self.tool)].view(-1, 3)
        allp = torch.cat([obj, tool]).double()
        centre = allp.mean(0)
        pos_scale = (allp - centre).pow(2).sum(1).mean().sqrt()  # RMS distance from the centre
        motion = self.actions.double()
        motion_scale = motion[motion.abs().sum(-1) > 0].pow(2).mean().sqrt() if (motion != 0).any() else None
        if self.source == "truth":
            both = self.valid[:, 1:] & self.valid[:, :-1]
            d = (self.points[:, 1:] - self.points[:, :-1]).double()[both]
            delta_scale = d.pow(2).mean().sqrt() if d.numel() else None
        else:
            delta_scale = None  # no correspondence: borrow the motion scale
        floor = 1e-4
        motion_scale = float(motion_scale) if motion_scale is not None else floor
        delta_scale = float(delta_scale) if delta_scale is not None else motion_scale
        return {"pos_center": centre.float().tolist(), "pos_scale": max(float(pos_scale), floor),
                "motion_scale": max(motion_scale, floor), "delta_scale": max(delta_scale, floor)}


def load_split(folder: str | Path, split: str, k: int, source: str = "truth",
               device: str | torch.device = "cpu") -> EpisodeWindows | None:
    """Windows of one split of a dataset folder, or None when the split has no episodes."""
    paths = ds.episode_paths(folder, split)
    if not paths:
        return None
    return EpisodeWindows(paths, k, source, device)
