"""The tasks, one row each: what every layer knows of a task, torch-free (``pf --help`` stays instant).

``TASKS`` is the one table the simulator, the world model's evaluation, the planner's closed loop,
the launcher (`pf up`, `pf demo`, `pf collect`) and the benchmarks read: a task's materials, the
arms it drives, whether it is planned in the table's plane or in 3-D, the materials its goal
clouds concern, its planner overrides (typed: ``PlannerSettings`` field names and values), its
goal generator and its demo layout.

Adding a task (``docs/adding-a-task.md`` walks through it):

1. its scene builder and interaction policy in ``services/sim/tasks.py`` (``SCENES``);
2. a ``TaskSpec`` row here (or ``register(spec)`` at run time, as ``tests/test_toy_task.py``
   does: it registers a toy task in one place and runs datagen, a short training and a
   planning step on it).

Everything else (`pf sim --task`, `pf datagen`, `pf train`, `pf up`'s command lines, `pf eval`'s
table) follows from these two.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any

from services.common.messages import CLOTH, GRANULAR, RIGID, ROPE
from services.common.reach import FENCE_HI

#: the arms of a one-arm and of a two-arm task (one robot bridge each)
ONE_ARM = ("left",)
TWO_ARMS = ("left", "right")


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """One task.

    Attributes:
        name: the CLI name (``--task``) and the key of the simulator's scene (``services.sim.tasks``).
        materials: the objects' material codes (``services.common.messages``).
        arms: the arms the task drives, in action order (`pf up` runs one robot bridge each).
        planar: planned in the table's plane (z steps 0); False: in 3-D (`pf planner --no-planar`).
        goal_materials: the materials a goal cloud is compared with (`--goal-materials`; empty: every
            particle).
        planner: `pf planner` settings this task changes from the launcher's CPU budget, by
            ``PlannerSettings`` field name (``{"samples": 64}``); checked against the settings by
            ``tests/common/test_tasks.py``.
        goal: ``"module:function"`` of the task's closed-loop goal generator (``seed, tolerance ->
            (Goal, (2,) target centroid)``), or None (no closed-loop goal, or drawn by the demo's
            own rule, as box_pushing's pose goals are).
        demo_layout: the simulator's named start state `pf demo` resets to (None: the task's own
            layout for ``--seed``); a task is in `pf demo` when it has a demo layout or a goal.
        collect: `pf collect` can drive its interaction policy (displacements of one arm, no grasp).
    """

    name: str
    materials: tuple[int, ...]
    arms: tuple[str, ...] = ONE_ARM
    planar: bool = True
    goal_materials: tuple[int, ...] = ()
    planner: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    goal: str | None = None
    demo_layout: str | None = None
    collect: bool = False

    def __post_init__(self) -> None:
        if not self.materials:
            raise ValueError(f"TaskSpec.materials of {self.name!r} must name at least one material")
        if not self.arms:
            raise ValueError(f"TaskSpec.arms of {self.name!r} must name at least one arm")
        if self.goal is not None and ":" not in self.goal:
            raise ValueError(f"TaskSpec.goal of {self.name!r} must be 'module:function', got {self.goal!r}")
        object.__setattr__(self, "planner", MappingProxyType(dict(self.planner)))

    @property
    def multi_material(self) -> bool:
        """More than one material (the results table marks these)."""
        return len(self.materials) > 1

    @property
    def in_demo(self) -> bool:
        return self.demo_layout is not None or self.goal is not None

    def goal_generator(self) -> Callable[..., Any]:
        """The goal generator ``goal`` names, imported (ValueError when the task has none)."""
        if self.goal is None:
            raise ValueError(f"task {self.name!r} has no goal generator")
        module, _, name = self.goal.partition(":")
        return getattr(importlib.import_module(module), name)


#: the tasks, in the results table's order
TASKS: dict[str, TaskSpec] = {t.name: t for t in (
    TaskSpec("rope", (ROPE,), collect=True),
    TaskSpec("granular", (GRANULAR,), collect=True),
    TaskSpec("cloth", (CLOTH,)),
    # box_pushing keeps the planner's workspace box short of the arm's reach in x (0.6 m, not 0.75): its demo
    # layout starts the pusher at 0.57-0.60 m, beyond the box, and a box ending there charges the samples that
    # back the pusher away from it. Its closed loop was tuned with that box (which was every task's until issue
    # 39 gave the planner the arm's reach, services/common/reach.py): with the reach, the oracle's 1 cm push at
    # 16 x 3 stopped at 1.2 cm and the in-place turn of seed 300 drifted 2.5 cm (tests/evaluation/test_closed_loop.py).
    TaskSpec("box_pushing", (RIGID,), demo_layout="demo", collect=True,
             planner={"workspace_high": (0.6, *FENCE_HI[1:])}),
    TaskSpec("cloth_gathering", (CLOTH, GRANULAR), planar=False, goal_materials=(GRANULAR,),
             goal="services.sim.goals:gather_goal"),
    TaskSpec("rope_maneuver", (ROPE, RIGID), arms=TWO_ARMS),
    # rope_sweeping: no action penalty. The learned models predict a small share of the grains' motion in a
    # sweep (0.2 mm where MuJoCo moves the pile 1 cm), so what a sweep gains in predicted cost is less than the
    # penalty charges for the step, standing still looks best and the grains never move; without it the
    # planner takes the sweep the model ranks best (bench/closed_loop.py --task rope_sweeping on goal seeds
    # 200-204: 0/5 reached with the penalty, every goal where it started; 2/5 without, every goal closer).
    # And two refinement iterations of 64 samples: on goal seeds 200-209 with the `cpu` ParticleFormer, 6/10
    # reached against 5/10 with the budget's one iteration of 32 (horizon 8: 6/10 with two iterations, 3/10
    # with one; bench/results_closed_loop_rope_sweeping.md). A step then plans in about 1.8 s on a loaded
    # 2-core CPU, so the snapshot bound is 4 s: the grains and the held rope stand still while it thinks.
    TaskSpec("rope_sweeping", (ROPE, GRANULAR), arms=TWO_ARMS, goal_materials=(GRANULAR,),
             planner={"action_weight": 0.0, "samples": 64, "iterations": 2, "snapshot_max_age": 4.0},
             goal="services.sim.goals:sweep_goal"),
)}


def register(spec: TaskSpec) -> TaskSpec:
    """Add (or replace) ``spec`` in ``TASKS`` at run time (a task defined outside this file)."""
    TASKS[spec.name] = spec
    return spec


def task_names() -> tuple[str, ...]:
    return tuple(TASKS)


def get_task_spec(name: str) -> TaskSpec:
    """The task called ``name``; ValueError listing the known tasks otherwise."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(TASKS)}") from None
