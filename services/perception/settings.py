"""Settings of `pf perception` (kept apart from the service so `pf --help` stays light)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from services.common.ros2 import RosCloudSettings
from services.common.settings import ServiceSettings, stats_period_field


class PerceptionSettings(ServiceSettings, RosCloudSettings):
    """Settings of the perception service (flags `--scene`, `--source`, ...)."""

    scene: str = Field("default", description="scene name: snapshots go to pf/particles/<scene>")
    source: Literal["sim", "replay", "zed"] = Field("sim", description="where stereo frames come from")
    cam: str = Field("zed", description="camera name: sim frames are read from pf/camera/<cam>/stereo")
    objects: str = Field("", description="perception config YAML (objects, colour ranges, budgets) or the "
                         "name of a shipped one: box_pushing, rope, granular, cloth, cloth_gathering, "
                         "rope_maneuver, rope_sweeping")
    masks: str = Field("", description="override the config's mask provider: hsv, sim or onnx")
    replay: str = Field("", description="replay folder (PNG pairs + calibration) for --source replay")
    rate: float = Field(10.0, description="frames per second read from a replay folder (0: max)")
    loop: bool = Field(False, description="replay: start over at the end")
    device: str = Field("0", description="ZED UVC device index or a side-by-side video path")
    calibration: str = Field("", description="ZED factory calibration SN<serial>.conf (or any format)")
    extrinsics: str = Field("", description="YAML with T_base_cam (4x4) of the left camera")
    stats_period: float = stats_period_field(2.0)
