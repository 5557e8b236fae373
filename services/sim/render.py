"""A ZED-2i-like stereo camera in the simulated scene: rectified RGB pair, depth and segmentation.

The two cameras are fixed cameras in every task's model (``stereo_cameras_xml``), parallel, 0.12 m
apart along the left camera's x axis, in front of the workspace looking back at it. Images come
out already rectified (identical intrinsics, parallel optical axes), so the calibration is ``K``,
``baseline`` and the left camera's pose ``T_base_cam`` in OpenCV axes (x right, y down, z forward).
Rendering uses MuJoCo's offscreen renderer (set ``MUJOCO_GL=egl`` for headless machines).

Legend: T frames, H/W image height/width.
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)

BASELINE = 0.12                              # m, ZED 2i
FOVY_DEG = 44.0                              # vertical field of view: ZED 2i with the 4 mm lens (72 x 44 deg)
RIG_CENTRE = np.array([0.94, 0.0, 0.48])     # m, base frame: in front of the table, facing the robot
RIG_TARGET = np.array([0.46, 0.0, 0.0])
CAMERAS = ("zed_left", "zed_right")


def rig_axes() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, down, forward) unit axes of the rig in the base frame (OpenCV camera axes)."""
    fwd = RIG_TARGET - RIG_CENTRE
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    return right, down, fwd


def camera_pose(which: int) -> np.ndarray:
    """(4, 4) pose of camera ``which`` (0 left, 1 right) in the base frame, OpenCV axes."""
    right, down, fwd = rig_axes()
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, fwd], 1)
    T[:3, 3] = RIG_CENTRE + (which - 0.5) * BASELINE * right
    return T


def stereo_cameras_xml() -> str:
    """MJCF of the two fixed cameras (MuJoCo cameras look along -z with y up)."""
    right, down, _ = rig_axes()
    out = []
    for i, name in enumerate(CAMERAS):
        p = camera_pose(i)[:3, 3]
        axes = " ".join(f"{v:.6g}" for v in (*right, *(-down)))
        out.append(f'  <camera name="{name}" pos="{p[0]:.6g} {p[1]:.6g} {p[2]:.6g}" xyaxes="{axes}" '
                   f'fovy="{FOVY_DEG}"/>\n')
    return "".join(out)


def intrinsics(width: int, height: int) -> np.ndarray:
    """(3, 3) pinhole intrinsics of either camera (square pixels, centred principal point)."""
    f = 0.5 * height / np.tan(np.radians(FOVY_DEG) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float32)


class StereoRenderer:
    """Renders a World's stereo pair; one instance per process (it owns a GL context).

    Args:
        width, height: image size (640x360 default, 1280x720 option).
    """

    def __init__(self, width: int = 640, height: int = 360):
        if width < 16 or height < 16:
            raise ValueError(f"width/height must be >= 16, got {width}x{height}")
        self.width, self.height = width, height
        self.K = intrinsics(width, height)
        self._renderer = None
        self._model = None
        self._seg_lut: dict[int, np.ndarray] = {}

    def _bind(self, world) -> None:
        import mujoco
        if self._model is world.model:
            return
        self.close()
        self._renderer = mujoco.Renderer(world.model, self.height, self.width)
        self._model = world.model
        self._seg_lut = self._segmentation_table(world)

    @staticmethod
    def _segmentation_table(world) -> dict[int, np.ndarray]:
        """MuJoCo object type -> (count,) episode object id per geom / flex id, -1 for non-objects."""
        import mujoco
        m = world.model
        geoms, flexes = np.full(m.ngeom, -1, np.int32), np.full(max(m.nflex, 1), -1, np.int32)
        for tr in world.spec.trackers:
            if tr.kind == "flex":
                flexes[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, tr.name)] = tr.object_id
                continue
            for b in [tr.name] if tr.kind == "body" else list(tr.bodies):
                bid = m.body(b).id
                geoms[m.body_geomadr[bid]:m.body_geomadr[bid] + m.body_geomnum[bid]] = tr.object_id
        return {int(mujoco.mjtObj.mjOBJ_GEOM): geoms, int(mujoco.mjtObj.mjOBJ_FLEX): flexes}

    def pair(self, world) -> tuple[np.ndarray, np.ndarray]:
        """The rectified stereo pair alone, (H, W, 3) uint8 each: what a camera gives (half the
        renders of ``render``)."""
        self._bind(world)
        r, d = self._renderer, world.data
        out = []
        for cam in CAMERAS:
            r.update_scene(d, cam)
            out.append(r.render().copy())
        return out[0], out[1]

    def render(self, world) -> dict[str, np.ndarray]:
        """One frame: left/right (H, W, 3) uint8, depth (H, W) f4 metres, segmentation (H, W) i4,
        and the dense ground-truth surface (`World.surface_points`) at the same instant."""
        out = dict(zip(("left", "right"), self.pair(world)))
        r, d = self._renderer, world.data
        r.update_scene(d, CAMERAS[0])
        r.enable_depth_rendering()
        out["depth"] = r.render().astype(np.float32)
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        seg = r.render()
        r.disable_segmentation_rendering()
        ids = np.full(seg.shape[:2], -1, np.int32)
        for typ, table in self._seg_lut.items():
            hit = seg[..., 1] == typ
            ids[hit] = table[np.clip(seg[..., 0][hit], 0, len(table) - 1)]
        out["segmentation"] = ids
        if hasattr(world, "surface_points"):
            out["surface"], out["surface_object_id"] = world.surface_points()
        return out

    def stack(self, frames: list[dict]):
        """A `services.sim.dataset.Render` from per-frame renders."""
        from services.sim.dataset import Render
        dense = all("surface" in f for f in frames)
        return Render(left=np.stack([f["left"] for f in frames]), right=np.stack([f["right"] for f in frames]),
                      depth=np.stack([f["depth"] for f in frames]),
                      segmentation=np.stack([f["segmentation"] for f in frames]), K=self.K, baseline=BASELINE,
                      T_base_cam=camera_pose(0).astype(np.float32),
                      surface=np.stack([f["surface"] for f in frames]) if dense else None,
                      surface_object_id=frames[0]["surface_object_id"] if dense else None)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = None
        self._model = None
