"""Run one task episode from a seed and record it as an `Episode` at one frame per control period.

Legend: T frames, N object particles, M tool points, K arms.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import os

import numpy as np

from services.sim.dataset import FRAME_PERIOD, GENERATOR_VERSION, LEGACY_LAYOUT, Episode
from services.sim.tasks import LAYOUTS, get_task
from services.sim.world import TABLE_CENTER, TABLE_HALF, World

log = logging.getLogger(__name__)

_SETTLED: collections.OrderedDict[str, np.ndarray] = collections.OrderedDict()
_SETTLED_MAX = 64


@dataclasses.dataclass
class EpisodeConfig:
    """How long an episode is and what is recorded.

    Attributes:
        frames: recorded frames T (T - 1 actions).
        check: compute the physics health figures (penetration, strain) every frame.
        layout: the scene layout (``services.sim.tasks.LAYOUTS``).
        policy: the task's data policy variant (``Task.variants``; "" its default policy).
    """

    frames: int = 30
    check: bool = True
    layout: str = "train"
    policy: str = ""

    def __post_init__(self) -> None:
        if self.frames < 2:
            raise ValueError(f"frames must be >= 2, got {self.frames}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")


@dataclasses.dataclass
class Health:
    """Worst values seen over an episode (for tests and `pf data check`)."""

    max_penetration: float = 0.0
    max_strain: float = 0.0
    off_table: int = 0


def make_world(task: str, seed: int, board: bool = False, layout: str = "train",
               policy: str = "") -> tuple[World, object, np.random.Generator]:
    """Build, settle (cached where the task allows) and prepare a task's world for ``seed``.

    ``board``: with the ChArUco calibration board on the first arm's tool (`pf calibrate`).
    ``layout``: the scene layout (``services.sim.tasks.LAYOUTS``).
    ``policy``: the data policy variant (``Task.variants``; "" the task's default policy).

    Returns:
        (world, policy, rng) with the policy reset (tools placed, grasps made).
    """
    t = get_task(task)
    rng = np.random.default_rng(seed)
    spec = t.scene(rng, layout)
    if board:
        spec = dataclasses.replace(spec, xml=board_xml(spec.xml, spec.tools[0].body))
    world = World(spec)
    key = spec.meta.get("settle_key")
    if key is not None and key in _SETTLED and _SETTLED[key].size == world.get_state().size:
        world.set_state(_SETTLED[key])
        _SETTLED.move_to_end(key)
    else:
        world.settle(spec.settle_s)
        if key is not None:
            # continue from the stored copy, exactly as a later episode that finds it cached will
            _SETTLED[key] = world.get_state()
            world.set_state(_SETTLED[key])
            while len(_SETTLED) > _SETTLED_MAX:
                _SETTLED.popitem(last=False)
    if t.prepare is not None:
        t.prepare(world, spec, rng)
    actor = t.make_policy(spec, rng, policy)
    actor.reset(world, rng)
    world.settle(0.02)
    return world, actor, rng


def board_xml(xml: str, tool_body: str) -> str:
    """``xml`` with `services.common.charuco`'s board on ``tool_body`` (its texture written once per process)."""
    import tempfile
    from pathlib import Path

    import cv2

    from services.common.charuco import board_image, board_size_m
    from services.sim.mjcf import with_board

    png = Path(tempfile.gettempdir()) / f"pf-charuco-{os.getpid()}.png"
    if not png.exists():
        cv2.imwrite(str(png), board_image())
    return with_board(xml, tool_body, str(png), board_size_m())


def off_table(points: np.ndarray) -> int:
    """Number of particles outside the table top (xy) or below it (z < -5 mm)."""
    xy = np.abs(points[:, :2] - TABLE_CENTER) > TABLE_HALF
    return int((xy.any(1) | (points[:, 2] < -0.005)).sum())


def run_episode(task: str, seed: int, config: EpisodeConfig | None = None, renderer=None) -> tuple[Episode, Health]:
    """Generate one episode.

    Args:
        task: task name.
        seed: episode seed; the same seed gives the same episode.
        config: episode length and checks.
        renderer: optional `services.sim.render.StereoRenderer`; adds ``render`` to the episode.

    Returns:
        (episode, health).
    """
    cfg = config or EpisodeConfig()
    world, policy, rng = make_world(task, seed, layout=cfg.layout, policy=cfg.policy)
    T = cfg.frames
    N, M, K = len(world.material), len(world.tool_arm), world.n_arms
    points = np.empty((T, N, 3), np.float32)
    tool = np.empty((T, M, 3), np.float32)
    ee = np.empty((T, K, 7), np.float32)
    actions = np.empty((T - 1, 3 * K), np.float32)
    health = Health()
    frames = []
    for t in range(T):
        if t > 0:
            actions[t - 1] = policy.act(world, rng)
            world.step(actions[t - 1])
        points[t], tool[t], ee[t] = world.particles(), world.tool_points(), world.ee_pose()
        if cfg.check:
            health.max_penetration = max(health.max_penetration, world.penetration())
            health.max_strain = max(health.max_strain, world.edge_strain())
            health.off_table = max(health.off_table, off_table(points[t]))
        if renderer is not None:
            frames.append(renderer.render(world))
    if not np.isfinite(points).all():
        raise FloatingPointError(f"{task} seed {seed}: simulation produced NaN/inf particles")
    render = renderer.stack(frames) if renderer is not None else None
    ep = Episode(task=task, seed=seed, points=points, material=world.material, object_id=world.object_id,
                 objects=world.spec.objects, tool_points=tool, tool_arm=world.tool_arm, actions=actions,
                 ee_pose=ee, frame_period=FRAME_PERIOD, generator_version=GENERATOR_VERSION, render=render,
                 layout=cfg.layout if get_task(task).build_test is not None else LEGACY_LAYOUT)
    return ep, health
