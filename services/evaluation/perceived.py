"""What the in-process closed loop plans on: the simulator's truth, or the world as the robot sees it.

An *observer* is ``observe(sim) -> ParticleSnapshot``, called once per control step by
``closed_loop.SimLink``; the episode loops are the same whichever it is.

- ``TruthView``: the simulator's ground-truth particles (fixed correspondence, every particle,
  nothing occluded), the bench's ``--truth`` rows.
- ``PerceivedView``: what `pf up` with perception gives the planner, in process: the rig's
  stereo pair rendered from the simulator (``services.sim.render.StereoRenderer.pair``, the
  left and right images only), the task's shipped perception configuration
  (``services/perception/configs/<task>.yaml``: HSV masks, StereoSGBM, outlier filters, box
  completion, farthest-point sampling) through ``services.perception.pipeline.Pipeline``, and
  the tools placed at each arm's pose from proprioception (``services.perception.tools.place``),
  as the perception service assembles its snapshot. Each step it also measures perception's own
  error against the truth at the same instant: per object, the Chamfer distance of the perceived
  cloud to the object's ground-truth particles (``services.common.geometry.chamfer``: the mean
  nearest-neighbour distance both ways, summed; two perfect, independent draws of 150 points on
  the same box are already 8-18 mm apart by it, ``services.perception.offline``), for a rigid
  object also the error of the pose the planner reads from it (its centroid's distance in xy, and
  its footprint's yaw, ``footprint_yaw``, against the truth's, modulo the box's half turn), and
  the number of steps it was not seen at all.

The judge never uses an observer: it reads the simulator's truth.
"""

from __future__ import annotations

import math
import statistics
from collections import Counter
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch

from services.common.geometry import chamfer, footprint_yaw, wrap_angle
from services.common.messages import RIGID, ObjectInfo, ParticleSnapshot
from services.perception.calibration import StereoCalibration
from services.perception.config import PerceptionConfig, load_config
from services.perception.pipeline import Pipeline, PerceptionResult
from services.perception.tools import place
from services.sim.goals import PERCEIVED_MARGIN_DEG, PERCEIVED_MARGIN_M, PERCEIVED_MARGIN_SHARE

if TYPE_CHECKING:
    from services.sim.simulator import Simulator

SCENE = "closed-loop"


class Observer(Protocol):
    """``observe(sim)`` -> the snapshot the planner gets now; what it has cost in accuracy."""

    #: how much tighter than the verdict (m, degrees) the planner is asked to be on a box pose read from
    #: this observer's clouds (a planner that stops at the verdict's edge by its own estimate misses it)
    margin: tuple[float, float]
    #: how much more of the grains than the verdict's share an area goal asks of the planner on this
    #: observer's clouds
    share_margin: float

    def __call__(self, sim: Simulator) -> ParticleSnapshot: ...

    def take_errors(self) -> dict[str, float]:
        """Per object name, the median Chamfer (m) of its perceived cloud to the truth since the last
        call, for a rigid one ``centre:<name>`` (m) and ``yaw:<name>`` (deg) the median error of its
        pose, and ``absent:<name>`` steps it was not seen; cleared. Empty for the truth."""


class TruthView:
    """The simulator's ground-truth snapshot (``Simulator.snapshot``)."""

    margin = (0.0, 0.0)
    share_margin = 0.0

    def __call__(self, sim: Simulator) -> ParticleSnapshot:
        return sim.snapshot(SCENE)

    def take_errors(self) -> dict[str, float]:
        return {}


class PerceivedView:
    """The rig's stereo pair through the task's perception pipeline, each call.

    Args:
        task: the task whose shipped perception configuration is used (or ``config``).
        width, height: the rendered images (the sim service's defaults: 640 x 360).
        config: a perception configuration in place of the shipped one.
    """

    margin = (PERCEIVED_MARGIN_M, PERCEIVED_MARGIN_DEG)
    share_margin = PERCEIVED_MARGIN_SHARE

    def __init__(self, task: str, width: int = 640, height: int = 360, config: PerceptionConfig | None = None):
        from services.sim.render import BASELINE, StereoRenderer, camera_pose  # mujoco's GL: at construction

        self.config = config if config is not None else load_config(task)
        self.pipeline = Pipeline(self.config)
        self.renderer = StereoRenderer(width, height)
        self.calib = StereoCalibration.rectified(self.renderer.K.astype(np.float64), BASELINE, (width, height),
                                                 camera_pose(0))
        self._tools = [t.local_points() for t in self.config.tools]  # (M_i, 3) per arm, tool frame
        self._errors: dict[str, list[float]] = {}  # "<name>", "centre:<name>", "yaw:<name>" -> per step
        self._absent: Counter[str] = Counter()
        self.steps = 0
        self.last: PerceptionResult | None = None

    def __call__(self, sim: Simulator) -> ParticleSnapshot:
        left, right = self.renderer.pair(sim.world)
        result = self.last = self.pipeline(left, right, self.calib)
        self._measure(sim, result)
        points, material, object_id = result.concatenated()
        ee_points, ee_arm = self._tool_points(sim.world.ee_pose())
        objects = [ObjectInfo(id=o.id, name=o.name, material=o.material, present=o.present) for o in result.objects]
        return ParticleSnapshot(seq=sim.frame, scene=SCENE, points=points, material=material, object_id=object_id,
                                objects=objects, ee_points=ee_points, ee_arm=ee_arm, source="perception")

    def _tool_points(self, ee_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M, 3) tool points at the arms' (K, 7) poses, (M,) arm index: perception's proprioception."""
        pts = [place(local, pose) for local, pose in zip(self._tools, np.asarray(ee_pose, np.float64), strict=True)]
        arm = [np.full(len(local), i, np.uint8) for i, local in enumerate(self._tools)]
        return np.concatenate(pts), np.concatenate(arm)

    def _measure(self, sim: Simulator, result: PerceptionResult) -> None:
        w = sim.world
        truth = w.particles()
        self.steps += 1
        for obj in result.objects:
            if not obj.present:
                self._absent[obj.name] += 1
                continue
            gt = torch.from_numpy(np.ascontiguousarray(truth[w.object_id == obj.id], np.float32))  # (N_i, 3)
            seen = torch.from_numpy(np.ascontiguousarray(obj.points, np.float32))  # (K_i, 3)
            self._errors.setdefault(obj.name, []).append(float(chamfer(seen[None], gt[None])[0]))
            if obj.material == RIGID:
                centre = float(torch.linalg.norm(seen[:, :2].mean(0) - gt[:, :2].mean(0)))
                turn = abs(float(wrap_angle(footprint_yaw(seen) - footprint_yaw(gt), math.pi)))  # a box's half turn
                self._errors.setdefault(f"centre:{obj.name}", []).append(centre)
                self._errors.setdefault(f"yaw:{obj.name}", []).append(math.degrees(turn))

    def take_errors(self) -> dict[str, float]:
        out = {key: statistics.median(v) for key, v in self._errors.items()}
        out.update({f"absent:{name}": float(n) for name, n in self._absent.items()})
        self._errors.clear()
        self._absent.clear()
        return out

    def close(self) -> None:
        self.renderer.close()


def make_observer(task: str, perceived: bool) -> Observer:
    """``PerceivedView(task)`` when ``perceived``, else ``TruthView()``."""
    return PerceivedView(task) if perceived else TruthView()


def describe_errors(errors: dict[str, float]) -> str:
    """``box 13.2 (centre 4.1 mm, yaw 1.2 deg)`` (mm, median Chamfer per object; a rigid object's pose
    error), ``; absent: box 2`` when perception missed an object; ``-`` for the truth."""
    parts = []
    for name, v in errors.items():
        if ":" in name:
            continue
        pose = (f" (centre {errors[f'centre:{name}'] * 1000:.1f} mm, yaw {errors[f'yaw:{name}']:.1f} deg)"
                if f"centre:{name}" in errors else "")
        parts.append(f"{name} {v * 1000:.1f}{pose}")
    absent = " ".join(f"{name[7:]} {v:.0f}" for name, v in errors.items() if name.startswith("absent:"))
    return (" ".join(parts) or "-") + (f"; absent: {absent}" if absent else "")
