"""`pf up` and `pf demo` offer what they do: `--goal` is the demo's, `pf demo --task` names the tasks
with a demo (the real parser, in process)."""

from __future__ import annotations

import pytest

from services.cli import build_parser
from services.launcher import cli
from services.launcher.system import TASKS


def _options(command: str) -> dict:
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return {o: a for a in sub.choices[command]._actions for o in a.option_strings}


def test_pf_up_offers_no_goal_it_would_ignore(capsys):
    assert "--goal" not in _options("up") and "--goal" in _options("demo")
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["up", "--goal", "left"])
    assert exc.value.code == 2 and "--goal" in capsys.readouterr().err


def test_pf_demo_offers_the_tasks_that_have_a_demo(capsys):
    from services.launcher.demo import DEMO_TASKS

    assert tuple(DEMO_TASKS) == cli.DEMO_TASKS  # the list the parser offers is demo.py's
    assert tuple(_options("demo")["--task"].choices) == cli.DEMO_TASKS
    assert tuple(_options("up")["--task"].choices) == TASKS
    no_demo = next(t for t in TASKS if t not in DEMO_TASKS)
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["demo", "--task", no_demo])
    assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err


def test_pf_collect_offers_the_tasks_it_drives_and_refuses_the_others():
    from services.launcher.collect import COLLECT_TASKS, CollectOptions

    assert tuple(COLLECT_TASKS) == cli.COLLECT_TASKS == tuple(_options("collect")["--task"].choices)
    with pytest.raises(ValueError, match="grasp"):
        CollectOptions(task="cloth", episodes=1, out="x")
    with pytest.raises(ValueError, match="settle"):
        CollectOptions(task="box_pushing", episodes=1, out="x", settle=0.05)
