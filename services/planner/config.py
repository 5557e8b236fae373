"""The planner's configs, one per concern, each the one place its defaults and checks live:
``MPPISettings`` (sampling and the action box), ``CostConfig`` (the planning cost's weights and
scales) and ``ControllerConfig`` (the control loop's timing and bounds).

They are the sections of ``PlannerSettings`` (``settings.mppi``, ``settings.cost``,
``settings.loop``): each field of a section is a `pf planner` flag and a ``PF_<NAME>``
environment variable of its own name (``contact_turn``: ``--contact-turn``, ``PF_CONTACT_TURN``),
except the few marked ``internal`` (set in code or derived, e.g. ``action_scale`` follows
``--max-step``). Built directly, in tests or benchmarks, they take the same defaults.

Torch-free (``pf --help`` stays instant): ``MPPISettings.config`` imports the MPPI module only
when called.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from services.common.reach import FENCE_HI, FENCE_LO

if TYPE_CHECKING:
    from services.planner.mppi import MPPIConfig


def internal(default: Any, description: str, **kwargs: Any) -> Any:
    """A config field that is not a flag or environment variable (set in code, or derived)."""
    return Field(default, description=description, json_schema_extra={"flag": False}, **kwargs)


def flag_named(name: str) -> dict[str, Any]:
    """``json_schema_extra`` for a field whose flag and variable have another name than the field."""
    return {"flag_name": name}


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class MPPISettings(_Section):
    """MPPI's sampling, per arm: x, y (and z unless planar) within +-max_step (``config``)."""

    horizon: int = Field(5, ge=1, description="MPPI horizon H (steps)")
    samples: int = Field(64, ge=3, description="MPPI samples B per iteration")
    iterations: int = Field(2, ge=1, description="MPPI refinement iterations per control step")
    noise_sigma: float = Field(0.01, gt=0, description="MPPI sampling std (m per step)")
    temperature: float = Field(0.1, gt=0, description="MPPI temperature (unitless, see mppi.py)")
    smoothing: float = Field(0.5, ge=0, lt=1, description="temporal correlation of MPPI noise in [0, 1)")
    max_step: float = Field(0.02, gt=0, description="largest end-effector step per axis (m per period)")
    shift_fill: Literal["zero", "last"] = Field(
        "last", description="what enters the end of the warm-started plan: last (keep pushing) or zero")
    planar: bool = Field(True, description="plan in the xy plane only (z steps are 0)")
    seed: int = Field(0, description="MPPI sampling seed")

    def config(self, n_arms: int) -> MPPIConfig:
        """The ``MPPIConfig`` for ``n_arms`` arms (action width 3 per arm)."""
        from services.planner.mppi import MPPIConfig

        z = 0.0 if self.planar else self.max_step
        z_sigma = 1e-6 if self.planar else self.noise_sigma  # sampled, then clipped to 0
        return MPPIConfig(
            horizon=self.horizon, num_samples=self.samples, action_dim=3 * n_arms,
            noise_sigma=(self.noise_sigma, self.noise_sigma, z_sigma) * n_arms, smoothing=self.smoothing,
            temperature=self.temperature, iterations=self.iterations,
            action_low=(-self.max_step, -self.max_step, -z) * n_arms,
            action_high=(self.max_step, self.max_step, z) * n_arms, seed=self.seed, shift_fill=self.shift_fill)


class CostConfig(_Section):
    """Weights and scales of the planning cost (``costs.py``; the terms are explained there).

    ``pos_scale``, ``yaw_scale``, ``yaw_symmetry`` and ``square_tolerance`` are the pose goals'
    (``goal_kinds.PoseGoal``), ``area_margin`` and ``area_*_spread`` the area goals' (``goal_kinds.AreaGoal``);
    ``contact_*``, ``reapproach*`` and ``turn_*`` the pushing
    heuristics' (``pushing.Pushing``).
    """

    workspace_low: tuple[float, float, float] = Field(
        (FENCE_LO[0], FENCE_LO[1], -0.02), description="workspace box low corner (m, base frame; default: the arm's "
        "reach, services/common/reach.py, 2 cm below the table for a planar tool's points)")
    workspace_high: tuple[float, float, float] = Field(FENCE_HI, description="workspace box high corner (m, base "
                                                       "frame; default: the arm's reach)")
    workspace_margin: float = internal(0.02, "metres outside the workspace box that cost 1 per point-step", gt=0)
    workspace_weight: float = internal(1.0, "weight of the workspace penalty", ge=0)
    object_workspace: bool = internal(False, "also penalise predicted particles leaving the workspace box")
    no_pass_materials: tuple[int, ...] = Field((1,), description="materials the tool must not pass through")
    clearance: float = Field(0.01, gt=0, description="penetration clearance (m), about the particle spacing")
    penetration_weight: float = internal(0.5, "weight of the penetration penalty", ge=0)
    action_scale: float = internal(0.02, "step length that costs 1 (m); the planner's is --max-step", gt=0)
    action_weight: float = Field(0.01, ge=0, description="weight of the action-size penalty (a step of --max-step "
                                 "per axis costs this much; see services/planner/costs.py)")
    task_materials: tuple[int, ...] | None = Field(
        None, description="materials a goal cloud is compared with (empty: every particle)",
        json_schema_extra=flag_named("goal_materials"))
    pos_scale: float = internal(0.05, "position error (m) that costs 1 (pose goals)", gt=0)
    yaw_scale: float = internal(math.radians(30.0), "yaw error (rad) that costs 1 (pose goals)", gt=0)
    yaw_symmetry: float = internal(math.pi, "yaw period of the object's shape (rad); pi for a box", gt=0)
    area_margin: float = internal(0.02, "an area goal's task term counts particles beyond a disc this much smaller "
                                  "than the target (m; see goal_kinds.AreaGoal)", ge=0)
    area_min_spread: float = Field(0.55, ge=0, le=1, description="an area goal's samples whose grippers come "
                                   "closer together than this fraction of the held rope's length are charged "
                                   "(contact_weight x the shortfall's share, 0..1; 0: off; see "
                                   "services/planner/sweeping.py)")
    area_max_spread: float = Field(0.7, ge=0, description="an area goal's samples whose grippers stay further "
                                   "apart than this fraction of the held rope's length are charged the excess's "
                                   "share, so the rope bends into a scoop before it meets the grains (0: no upper "
                                   "bound; 0.7 chosen on the area sweep's goal seeds 200-213; see "
                                   "services/planner/sweeping.py)")
    square_tolerance: float = internal(
        0.08, "a pose goal's object whose footprint sides (as observed when the goal is set) differ by less than "
        "this fraction of the longer one is square: its yaw period becomes pi/2", ge=0)
    contact_weight: float = Field(0.3, ge=0, description="weight of the goals' shaping: the push point for pose "
                                  "goals, the grippers' spread for area goals (0: off; "
                                  "see services/planner/pushing.py)")
    contact_margin: float = internal(0.003, "gap between the tool and the object's back at the push point (m)", ge=0)
    contact_lateral_gain: float = Field(6.0, ge=0, description="how much more the shaping charges an offset across "
                                        "the push line than along it (keeps pushes through the centroid)")
    contact_turn: float = Field(0.5, ge=0, description="offset of the push point across the push line that turns "
                                "the object towards its goal yaw, as a fraction of its half-width (0: through the "
                                "centroid; see services/planner/pushing.py)")
    contact_progress: float = Field(0.0, ge=0, description="the task-term gain over standing still at which a "
                                    "sample's push-point shaping is gone (it fades linearly up to it; 0: never "
                                    "fades; see services/planner/costs.py)")
    reapproach: bool = Field(True, description="give MPPI the goal's own paths beside its samples: ways back "
                             "behind the object when the tool has lost contact (pose goals, one arm; see "
                             "Pushing.proposals), a held rope bent and carried to the disc (area goals, two "
                             "arms; see Sweeping.proposals)")
    contact_lane: bool = Field(False, description="the push point stands off the object's back in its own lane "
                               "across the push, not at the object's furthest reach (pose goals; see "
                               "services/planner/pushing.py)")
    push_through: bool = Field(False, description="with --reapproach, also propose the push itself: to the push "
                               "point and on towards the goal (pose goals, one arm; see Pushing.proposals)")
    reapproach_clearance: float = internal(0.02, "how far the ways back pass beside and behind the object (m)", gt=0)
    turn_lever: float = internal(0.7, "once a turn is what is left, where the tool pushes a long side, as a "
                                 "fraction of the half-length from the centre", gt=0)
    turn_position_weight: float = Field(0.3, ge=0, description="what a pose goal's position error weighs once "
                                        "turning the object is what is left (1: as always; see "
                                        "services/planner/pushing.py)")

    @field_validator("task_materials", mode="before")
    @classmethod
    def _every_particle(cls, value: Any) -> Any:
        return None if value is not None and len(value) == 0 else value  # empty: every particle

    @model_validator(mode="after")
    def _box(self) -> CostConfig:
        if any(lo >= hi for lo, hi in zip(self.workspace_low, self.workspace_high)):
            raise ValueError(f"CostConfig.workspace_low must be below workspace_high, got {self.workspace_low!r}")
        return self


class ControllerConfig(_Section):
    """The control loop's timing and bounds (``controller.py`` explains the rules they set)."""

    scene: str = internal("sim", "the scene planned on (the planner's --scene)")
    model: str = internal("model", "the world model planned with (the planner's --model)")
    arms: tuple[str, ...] = internal(("arm0",), "the arms commanded, in action order (the planner's --arm)",
                                     min_length=1)
    control_period: float = Field(0.1, gt=0, description="control period (s); one world-model step")
    snapshot_max_age: float = Field(2.0, gt=0, description="never plan from, nor send a command computed from, a "
                                    "snapshot older than this (s), checked again right before sending: about one "
                                    "planning step plus one control period (see /readyz planning_too_slow when it "
                                    "is not)")
    settle_time: float = Field(0.25, ge=0, allow_inf_nan=False, description="plan only from a snapshot that "
                               "arrived this long after the last command (s): its step's period plus the camera's "
                               "and perception's latency, so the world a command was planned for is the one it is "
                               "sent into")
    timeout: float = Field(120.0, gt=0, description="give up (state failed) after this long planning (s): a "
                           "wall-clock bound, so how far a goal gets before it depends on how fast this machine "
                           "plans; --max-steps is the bound that does not")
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
    history: int = Field(600, ge=1, description="plans (and costs) kept for the live view's scrubber and "
                         "/plan/history")
    candidates: int = Field(8, ge=0, description="best MPPI samples per plan whose tool paths /plan and the live "
                            "view show")

    @model_validator(mode="after")
    def _settled_and_fresh(self) -> ControllerConfig:
        if self.settle_time >= self.snapshot_max_age:
            raise ValueError(f"ControllerConfig.settle_time ({self.settle_time}) must be below snapshot_max_age "
                             f"({self.snapshot_max_age}): no snapshot could be both settled and fresh")
        return self
