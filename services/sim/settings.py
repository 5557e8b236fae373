"""Settings of `pf sim` (light to import: the CLI builds its flags from them)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from services.common import keys
from services.common.ros2 import RosCloudSettings
from services.common.settings import ServiceSettings, stats_period_field
from services.common.tasks import TASKS as TASK_SPECS

#: the task names known at import (``services.common.tasks.TASKS``; `services.sim.tasks.TASKS` holds their
#: scenes); the check of ``--task`` reads the table itself, so a task registered later counts
TASK_NAMES = tuple(TASK_SPECS)


class SimSettings(ServiceSettings, RosCloudSettings):
    """Settings of `pf sim`."""

    task: str = Field("box_pushing", description=f"task: {', '.join(TASK_NAMES)}")
    scene: str = Field("default", description="scene name (the <scene> key chunk)")
    seed: int = Field(0, description="episode seed of the initial world")
    layout: Literal["train", "test"] = Field("test", description="scene layout: test (default), the unseen scene "
                                             "the robot is judged in; train, the scenes datasets come from "
                                             "(rope_sweeping: the rope among the grains; the other tasks have one)")
    real_time_factor: float = Field(1.0, description="simulated seconds per wall-clock second "
                                    "(large: as fast as possible)")
    paused: bool = Field(False, description="start paused (advance with the `step` control)")
    render: bool = Field(False, description="render and publish the stereo pair every period")
    cam: str = Field("zed", description="camera name (the <cam> key chunk)")
    width: int = Field(640, description="rendered image width")
    height: int = Field(360, description="rendered image height")
    publish_truth: bool = Field(True, description="also publish ground truth on pf/particles/<scene> (off: perception owns that key; truth always goes to <scene>_truth)")
    max_step: float = Field(0.05, description="longest tool displacement per control period (m)")
    calibration_board: bool = Field(False, description="put the ChArUco calibration board on the first arm's tool "
                                    "(pf calibrate)")
    stats_period: float = stats_period_field(1.0)

    @field_validator("task")
    @classmethod
    def _task(cls, value: str) -> str:
        if value not in TASK_SPECS:  # the table as it is now: a task registered at run time counts
            raise ValueError(f"task must be one of {', '.join(TASK_SPECS)}, got {value!r}")
        return value

    @field_validator("scene", "cam")
    @classmethod
    def _chunk(cls, value: str) -> str:
        return keys.chunk(value)

    @field_validator("real_time_factor", "max_step")
    @classmethod
    def _positive(cls, value: float) -> float:
        if not value > 0:
            raise ValueError(f"must be > 0, got {value}")
        return value

    @field_validator("width", "height")
    @classmethod
    def _size(cls, value: int) -> int:
        if value < 16:
            raise ValueError(f"image size must be >= 16 pixels, got {value}")
        return value
