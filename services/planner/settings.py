"""Settings of `pf planner` (torch-free, so `pf --help` stays instant)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from services.common import keys
from services.common.messages import RolloutReturn
from services.common.settings import ServiceSettings, is_loopback, stats_period_field
from services.planner.config import ControllerConfig, CostConfig, MPPISettings


class PlannerSettings(ServiceSettings):
    """Settings of `pf planner` (closed-loop MPPI and its HTTP API).

    Three sections are the configs themselves (``config.py``): ``mppi`` (``MPPISettings``),
    ``cost`` (``CostConfig``) and ``loop`` (``ControllerConfig``); their fields are flags and
    ``PF_*`` variables of their own names, as the fields here are.
    """

    scene: str = Field("sim", description="scene whose particles are planned on")
    model: str = Field("particleformer", description="world model name (pf/worldmodel/<model>)")
    arm: list[str] = Field(default_factory=lambda: ["arm0"], description="arm(s) to command, in action order")
    dynamics: Literal["zenoh", "local"] = Field("zenoh", description="world model over Zenoh or loaded in process")
    checkpoint: str = Field("", description="checkpoint for --dynamics local")
    stats_period: float = stats_period_field(1.0)
    device: str = Field("cpu", description="torch device for --dynamics local")
    rollout_return: RolloutReturn = Field(
        RolloutReturn.TRAJECTORY, description="what the rollout service sends back: trajectory; final (less data, "
        "penalties against the objects as they are now); cost (B floats: the service computes the task cost)")
    rollout_timeout: float = Field(2.0, gt=0, description="seconds one rollout may take, retries on other "
                                   "world-model replicas included")
    rollout_chunks: int = Field(1, ge=1, description="split each batch of samples into up to this many rollout "
                                "queries sent at once, each to another world-model replica (1: one query, which "
                                "Zenoh routes to one replica)")
    command_timeout: float = Field(0.5, gt=0, description="seconds to wait for the robot bridge's ack")
    clock_skew: float = Field(0.25, ge=0, description="seconds the snapshot sender's clock may differ from this "
                              "one: a snapshot's age is the older of its time since arrival and its stamp's age "
                              "less this (one host: clocks agree; a rig: NTP keeps them within milliseconds)")
    contact_gate: float = Field(0.015, ge=0, description="objects stay put in samples whose tool paths never come "
                                "this close to them (m; 0: trust the model everywhere; see "
                                "services/planner/dynamics.py)")
    plan_particles: int = Field(0, ge=0, description="roll out at most this many particles per object (a "
                                "farthest-point subset; the rest of each object follows it, so the cost sees every "
                                "particle; 0: all of them; see services/planner/subset.py)")
    mppi: MPPISettings = Field(default_factory=MPPISettings, description="MPPI's sampling")
    cost: CostConfig = Field(default_factory=CostConfig, description="the planning cost")
    loop: ControllerConfig = Field(default_factory=ControllerConfig, description="the control loop")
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
        # the loop plans for this scene, model and these arms; the cost's step unit is the step limit
        self.loop = self.loop.model_copy(update={"scene": self.scene, "model": self.model, "arms": tuple(self.arm)})
        if "action_scale" not in self.cost.model_fields_set:
            self.cost = self.cost.model_copy(update={"action_scale": self.mppi.max_step})
        if self.dynamics == "local" and not self.checkpoint:
            raise ValueError("dynamics 'local' needs --checkpoint")
        if self.http_port and not is_loopback(self.http_host) and not self.api_token:
            raise ValueError(f"http_host {self.http_host!r} is not loopback: set a token (--api-token or PF_API_TOKEN)")
        return self
