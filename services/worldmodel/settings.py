"""Settings of `pf worldmodel` (torch-free, so `pf --help` stays instant)."""

from __future__ import annotations

from pydantic import Field, field_validator

from services.common import keys
from services.common.settings import ServiceSettings, stats_period_field


class WorldModelSettings(ServiceSettings):
    """Settings of `pf worldmodel` (the rollout service)."""

    model: list[str] = Field(default_factory=list, description="models to serve, each NAME=CHECKPOINT")
    device: str = Field("cpu", description="torch device: cpu, cuda, cuda:1")
    max_batch: int = Field(256, description="most samples in one forward pass (and per request)")
    max_wait_ms: float = Field(2.0, description="longest a request waits to share a forward pass (ms)")
    max_queue: int = Field(32, description="most queued requests per model; more get 'overloaded'")
    max_horizon: int = Field(50, description="longest horizon H accepted")
    max_particles: int = Field(4096, description="most object particles N accepted")
    max_work: int = Field(200_000, description="most B x H x N one request may ask for (0: no bound); about 2 s of "
                          "a 3-layer width-64 ParticleFormer on one core of a 2-core CPU, so a request inside it is "
                          "answered within the planner's rollout timeout and a larger one is refused at once")
    slice_work: int = Field(32_000, ge=0, description="most B x H x N one forward pass computes (0: no bound); a "
                            "larger request is served in slices of its samples with other requests between them, so "
                            "a small rollout never waits for the whole of a large one. 32,000 is one request of the "
                            "planner's CPU budget (32 samples x horizon 5 x 200 particles), about 0.3 s on one core")
    worker_stall_s: float = Field(30.0, gt=0, description="a forward pass computing longer than this (s) means the "
                                  "model is stuck: the service withdraws its liveliness token and exits, to be "
                                  "restarted (one pass is at most --slice-work, about 0.3 s)")
    torch_threads: int = Field(0, description="torch intra-op threads (0: torch's default)")
    stats_period: float = stats_period_field(1.0)

    @field_validator("model")
    @classmethod
    def _models(cls, value: list[str]) -> list[str]:
        for spec in value:
            name, sep, path = spec.partition("=")
            if not sep or not path:
                raise ValueError(f"--model takes NAME=CHECKPOINT, got {spec!r}")
            keys.chunk(name, "model name")
        return value
