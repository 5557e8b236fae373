"""Settings of `pf planner` (torch-free, so `pf --help` stays instant)."""

from __future__ import annotations

import ipaddress
from typing import Literal

from pydantic import Field, field_validator, model_validator

from services.common import keys
from services.common.settings import ServiceSettings, stats_period_field


def is_loopback(host: str) -> bool:
    """Whether an HTTP bind address only listens on this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class PlannerSettings(ServiceSettings):
    """Settings of `pf planner` (closed-loop MPPI and its HTTP API)."""

    scene: str = Field("sim", description="scene whose particles are planned on")
    model: str = Field("particleformer", description="world model name (pf/worldmodel/<model>)")
    arm: list[str] = Field(default_factory=lambda: ["arm0"], description="arm(s) to command, in action order")
    dynamics: Literal["zenoh", "local"] = Field("zenoh", description="world model over Zenoh or loaded in process")
    checkpoint: str = Field("", description="checkpoint for --dynamics local")
    stats_period: float = stats_period_field(1.0)
    device: str = Field("cpu", description="torch device for --dynamics local")
    rollout_return: Literal["trajectory", "final", "cost"] = Field(
        "trajectory", description="what the rollout service sends back: trajectory; final (less data, "
        "penalties against the objects as they are now); cost (B floats: the service computes the task cost)")
    rollout_timeout: float = Field(2.0, description="seconds one rollout may take, retries on other world-model "
                                   "replicas included")
    rollout_chunks: int = Field(1, ge=1, description="split each batch of samples into up to this many rollout "
                                "queries sent at once, each to another world-model replica (1: one query, which "
                                "Zenoh routes to one replica)")
    command_timeout: float = Field(0.5, description="seconds to wait for the robot bridge's ack")
    control_period: float = Field(0.1, description="control period (s); one world-model step")
    snapshot_max_age: float = Field(2.0, description="never plan from, nor send a command computed from, a snapshot "
                                    "older than this (s), checked again right before sending: about one planning "
                                    "step plus one control period (see /readyz planning_too_slow when it is not)")
    clock_skew: float = Field(0.25, ge=0, description="seconds the snapshot sender's clock may differ from this "
                              "one: a snapshot's age is the older of its time since arrival and its stamp's age "
                              "less this (one host: clocks agree; a rig: NTP keeps them within milliseconds)")
    settle_time: float = Field(0.25, description="plan only from a snapshot that arrived this long after the last "
                               "command (s): its step's period plus the camera's and perception's latency, so "
                               "the world a command was planned for is the one it is sent into")
    timeout: float = Field(120.0, description="give up (state failed) after this long planning (s): a wall-clock "
                           "bound, so how far a goal gets before it depends on how fast this machine plans; "
                           "--max-steps is the bound that does not")
    max_steps: int = Field(0, ge=0, description="give up (state failed) on a goal not reached after this many "
                           "commands (0: no bound): the episode length, the same on a fast and a loaded machine")
    give_up_growth: float = Field(3.0, gt=1, allow_inf_nan=False,
                                  description="give up (state failed) on a goal whose error has grown past this "
                                  "factor of its best so far (at least the tolerance) ...")
    give_up_steps: int = Field(10, ge=0, description="... and stayed there this many planned steps in a row "
                               "(0: never give up on a diverging goal)")
    drift_threshold: float = Field(0.01, gt=0, description="flag the model's one-step prediction when it is further "
                                   "than this (Chamfer, m) from the snapshot that followed it (the live view's "
                                   "drift indicator)")
    history: int = Field(600, ge=1, description="plans (and costs) kept for the live view's scrubber and /plan/history")
    candidates: int = Field(8, ge=0, description="best MPPI samples per plan whose tool paths /plan and the live "
                            "view show")
    horizon: int = Field(5, description="MPPI horizon H (steps)")
    samples: int = Field(64, description="MPPI samples B per iteration")
    iterations: int = Field(2, description="MPPI refinement iterations per control step")
    noise_sigma: float = Field(0.01, description="MPPI sampling std (m per step)")
    temperature: float = Field(0.1, description="MPPI temperature (unitless, see mppi.py)")
    smoothing: float = Field(0.5, description="temporal correlation of MPPI noise in [0, 1)")
    max_step: float = Field(0.02, description="largest end-effector step per axis (m per period)")
    shift_fill: Literal["zero", "last"] = Field(
        "last", description="what enters the end of the warm-started plan: last (keep pushing) or zero")
    contact_weight: float = Field(0.3, description="weight of the push-point shaping for pose goals (0: off; "
                                  "see services/planner/costs.py)")
    contact_lateral_gain: float = Field(6.0, description="how much more the shaping charges an offset across "
                                        "the push line than along it (keeps pushes through the centroid)")
    contact_turn: float = Field(0.5, description="offset of the push point across the push line that turns the "
                                "object towards its goal yaw, as a fraction of its half-width (0: through the "
                                "centroid; see services/planner/costs.py)")
    turn_position_weight: float = Field(0.3, description="what a pose goal's position error weighs once turning "
                                        "the object is what is left (1: as always; see CostConfig in "
                                        "services/planner/costs.py)")
    reapproach: bool = Field(True, description="give MPPI ways back behind the object when the tool has lost "
                             "contact (pose goals, one arm; see PlanningCost.proposals)")
    contact_gate: float = Field(0.015, description="objects stay put in samples whose tool paths never come this "
                                "close to them (m; 0: trust the model everywhere; see services/planner/dynamics.py)")
    action_weight: float = Field(0.01, description="weight of the action-size penalty (a step of --max-step "
                                 "per axis costs this much; see services/planner/costs.py)")
    planar: bool = Field(True, description="plan in the xy plane only (z steps are 0)")
    seed: int = Field(0, description="MPPI sampling seed")
    workspace_low: list[float] = Field(default_factory=lambda: [-0.6, -0.6, -0.02], description="workspace box low corner (m)")
    workspace_high: list[float] = Field(default_factory=lambda: [0.6, 0.6, 0.6], description="workspace box high corner (m)")
    no_pass_materials: list[int] = Field(default_factory=lambda: [1], description="materials the tool must not pass through")
    clearance: float = Field(0.01, description="penetration clearance (m), about the particle spacing")
    goal_materials: list[int] = Field(default_factory=list,
                                      description="materials a goal cloud is compared with (empty: every particle)")
    http_host: str = Field("127.0.0.1", description="HTTP API bind address (non-loopback needs --api-token)")
    http_port: int = Field(8700, description="HTTP API port (0: no HTTP API)")
    api_token: str = Field("", description="HTTP API token required on mutating routes (required off loopback)")
    http_allowed_hosts: list[str] = Field(default_factory=list, description="host names the API answers besides "
                                          "loopback and --http-host (its Host header; a DNS-rebinding page sends its own)")

    @field_validator("scene", "model")
    @classmethod
    def _chunk(cls, value: str) -> str:
        return keys.chunk(value)

    @field_validator("arm")
    @classmethod
    def _arms(cls, value: list[str]) -> list[str]:
        if not value:
            raise ValueError("arm: at least one arm")
        return [keys.chunk(a, "arm") for a in value]

    @model_validator(mode="after")
    def _check(self) -> PlannerSettings:
        for name in ("control_period", "snapshot_max_age", "timeout", "rollout_timeout", "command_timeout",
                     "noise_sigma", "temperature", "max_step", "clearance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 <= self.settle_time < self.snapshot_max_age:
            raise ValueError(f"settle_time must be >= 0 and below snapshot_max_age ({self.snapshot_max_age}), "
                             f"got {self.settle_time!r}")
        for name in ("contact_weight", "contact_lateral_gain", "contact_turn", "contact_gate", "action_weight",
                     "turn_position_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.dynamics == "local" and not self.checkpoint:
            raise ValueError("dynamics 'local' needs --checkpoint")
        if len(self.workspace_low) != 3 or len(self.workspace_high) != 3:
            raise ValueError("workspace_low and workspace_high take 3 values each")
        if self.http_port and not is_loopback(self.http_host) and not self.api_token:
            raise ValueError(f"http_host {self.http_host!r} is not loopback: set a token (--api-token or PF_API_TOKEN)")
        return self
