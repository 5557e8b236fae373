"""Adding a task touches its scene and its row in the task table, nothing else: a toy task,
registered in one place (``services.sim.tasks.register_task``), goes through datagen, a short
training and a planning step (``docs/adding-a-task.md``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from services.common import tasks as table
from services.common.messages import RIGID, Goal
from services.sim import settings as sim_settings  # noqa: F401 (its TASK_NAMES: the tasks known at import)
from services.sim import tasks as scenes

TOY = "toy_push"


@pytest.fixture
def toy_task():
    box = scenes.get_task("box_pushing")

    def build(rng: np.random.Generator):
        return dataclasses.replace(box.build(rng), task=TOY)  # box_pushing's scene under another name

    spec = table.TaskSpec(TOY, (RIGID,), planner={"samples": 8, "horizon": 3, "iterations": 1}, collect=True)
    scenes.register_task(spec, build, box.policy)
    try:
        yield spec
    finally:
        del table.TASKS[TOY], scenes.TASKS[TOY]


def test_a_toy_task_registered_in_one_place_runs_datagen_training_and_planning(toy_task, tmp_path):
    from services.evaluation.closed_loop import SimLink
    from services.launcher.system import SystemOptions, service_commands, task_planner_flags
    from services.planner.controller import Controller
    from services.planner.dynamics import LocalDynamics
    from services.planner.settings import PlannerSettings
    from services.sim import dataset as ds
    from services.sim.datagen import DatagenConfig, generate
    from services.sim.settings import SimSettings
    from services.sim.simulator import Simulator
    from services.worldmodel.checkpoint import load_world_model
    from services.worldmodel.train import TrainConfig, train

    torch.set_num_threads(1)
    # every layer sees it: the simulator's settings, the launcher's command lines
    assert SimSettings(task=TOY).task == TOY
    assert "--samples" in task_planner_flags(TOY) and service_commands(SystemOptions(task=TOY))["sim"][2] == TOY

    data = tmp_path / "data"
    generate(DatagenConfig(task=TOY, episodes=4, out=str(data), frames=8, val_fraction=0.25, test_fraction=0.25),
             progress=False)
    manifest = ds.load_manifest(data)
    assert manifest["task"] == TOY and list(manifest["materials"]) == [RIGID]

    cfg = TrainConfig(k=3, epochs=1, steps_per_epoch=4, batch_size=4, warmup_steps=1, net={"d_model": 32, "n_heads": 2})
    wm = load_world_model(train(data, tmp_path / "run", cfg, task=TOY, progress=False).model_path)

    sim = Simulator(TOY, 0)
    link = SimLink(sim)
    settings = PlannerSettings(http_port=0, arm=list(sim.arms), **toy_task.planner)
    loop = settings.loop.model_copy(update={"settle_time": 0.0, "snapshot_max_age": 1e9, "timeout": 1e9})
    ctl = Controller(loop, settings.mppi.config(len(sim.arms)), settings.cost, LocalDynamics(wm), link.snapshots, link)
    box = link.snapshot().points
    ctl.set_goal(Goal(points=(box + np.float32([0.03, 0.0, 0.0])), name="3 cm ahead", tolerance=1e-4))
    ctl.start()
    ctl.step()
    assert link.commands == 1 and ctl.last_plan is not None, ctl.reason
