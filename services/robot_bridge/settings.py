"""Settings of `pf robot-bridge` (light: no torch, no SDK import), with safe defaults."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from services.common.settings import ServiceSettings, stats_period_field


class BridgeSettings(ServiceSettings):
    """One bridge instance drives one arm; two arms run as two instances."""

    arm: str = Field("arm0", description="arm name, the <arm> key chunk")
    backend: Literal["sim", "xarm"] = Field("sim", description="sim (the simulator over Zenoh) or xarm (UFACTORY SDK)")
    scene: str = Field("default", description="sim backend: simulator scene name")
    sim_timeout: float = Field(1.0, description="sim backend: seconds to wait for the simulator")
    xarm_address: str = Field("", description="xarm backend: controller IP address")
    gripper: bool = Field(False, description="xarm backend: an xArm Gripper is mounted")
    tcp_offset: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0],
                                    description="TCP in the flange frame, m (must equal the controller's)")
    state_rate: float = Field(20.0, description="RobotState publish rate, Hz (>= 10)")
    connect_timeout: float = Field(15.0, description="seconds to keep trying to reach the arm at start")
    stats_period: float = stats_period_field(1.0)
    # --- safety (SafetyConfig) ---
    fence_min: list[float] = Field(default_factory=lambda: [0.15, -0.40, 0.0],
                                   description="workspace fence lower corner in base, m")
    fence_max: list[float] = Field(default_factory=lambda: [0.75, 0.40, 0.45],
                                   description="workspace fence upper corner in base, m")
    max_step: float = Field(0.03, description="refuse TCP steps longer than this, m")
    max_speed: float = Field(0.25, description="TCP speed limit, m/s (steps are clipped to it)")
    min_speed: float = Field(0.005, description="floor of a step's derived speed, m/s")
    control_period: float = Field(0.1, description="seconds one ee step is meant to take")
    max_joint_step: float = Field(0.2, description="refuse joint moves larger than this, rad")
    max_joint_speed: float = Field(1.0, description="joint speed limit, rad/s")
    joint_margin: float = Field(0.02, description="refuse joint targets closer to a limit, rad")
    check_joint_limits: bool = Field(True, description="check joint limits and reach by xArm-6 IK")
    watchdog_period: float = Field(0.3, description="hold still when no command came for this long, s")
    max_command_age: float = Field(0.5, description="refuse commands stamped longer ago, s")
    max_clock_ahead: float = Field(0.05, description="refuse commands stamped further ahead of this clock, s (each "
                                   "accepted stamp is the floor for the next: a future one holds off fresh commands)")
    min_command_interval: float = Field(0.04, description="refuse motion commands closer together, s")
    max_turn: float = Field(0.2, description="refuse ee_target orientations further than this from the tool's, rad")

    @model_validator(mode="after")
    def _check(self) -> "BridgeSettings":
        from services.common import keys

        keys.chunk(self.arm, "arm")
        keys.chunk(self.scene, "scene")
        if self.backend == "xarm" and not self.xarm_address:
            raise ValueError("xarm_address must be set for --backend xarm (PF_XARM_ADDRESS)")
        if not self.state_rate >= 10.0:
            raise ValueError(f"state_rate must be >= 10 Hz, got {self.state_rate!r}")
        if len(self.tcp_offset) != 3:
            raise ValueError(f"tcp_offset must have 3 values, got {self.tcp_offset!r}")
        if not self.instance:
            self.instance = self.arm
        self.safety_config()  # SafetyConfig validates the limits
        return self

    def safety_config(self):
        from services.robot_bridge.safety import SafetyConfig

        return SafetyConfig(
            fence_min=tuple(self.fence_min), fence_max=tuple(self.fence_max),
            max_step=self.max_step, max_speed=self.max_speed, min_speed=self.min_speed,
            control_period=self.control_period, max_joint_step=self.max_joint_step,
            max_joint_speed=self.max_joint_speed, joint_margin=self.joint_margin,
            check_joint_limits=self.check_joint_limits, watchdog_period=self.watchdog_period,
            max_command_age=self.max_command_age, max_clock_ahead=self.max_clock_ahead, min_command_interval=self.min_command_interval,
            max_turn=self.max_turn)
