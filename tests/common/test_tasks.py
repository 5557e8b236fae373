"""The task table (``services/common/tasks.py``): every layer's view of a task comes from its row."""

from __future__ import annotations

import pytest

from services.common.messages import GRANULAR, RIGID
from services.common.settings import setting_fields
from services.common.tasks import TASKS, TaskSpec, get_task_spec


def test_every_row_has_a_scene_and_the_scenes_follow_the_table():
    from services.sim import tasks as scenes
    from services.sim.settings import TASK_NAMES

    assert tuple(scenes.TASKS) == tuple(TASKS) == TASK_NAMES
    assert all(scenes.get_task(name).materials == spec.materials for name, spec in TASKS.items())


def test_planner_overrides_are_planner_settings_and_valid():
    from services.planner.settings import PlannerSettings

    known = setting_fields(PlannerSettings)
    for spec in TASKS.values():
        assert set(spec.planner) <= set(known), (spec.name, set(spec.planner) - set(known))
        PlannerSettings(http_port=0, **spec.planner)  # validates: a bad value fails here, not in pf up


def test_goal_generators_import_and_the_launcher_reads_the_rows():
    from services.launcher.system import SystemOptions, service_commands

    for spec in TASKS.values():
        if spec.goal is not None:
            assert callable(spec.goal_generator())
        planner = service_commands(SystemOptions(task=spec.name))["planner"]
        arms = planner[planner.index("--arm") + 1:planner.index("--http-port")]
        assert tuple(arms) == spec.arms and ("--no-planar" in planner) == (not spec.planar)
        assert ("--goal-materials" in planner) == bool(spec.goal_materials)
    assert get_task_spec("rope_sweeping").goal_materials == (GRANULAR,) and not get_task_spec("cloth_gathering").planar


def test_bad_rows_are_refused():
    with pytest.raises(ValueError, match="materials"):
        TaskSpec("empty", ())
    with pytest.raises(ValueError, match="goal"):
        TaskSpec("toy", (RIGID,), goal="no_colon")
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        get_task_spec("nope")
    with pytest.raises(TypeError):
        get_task_spec("rope_sweeping").planner["samples"] = 1  # rows are read-only
