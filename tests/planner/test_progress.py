"""A goal's progress (``services/planner/progress.py``): best cost, command count, and the
divergence rule the controller gives up by, without a controller around it."""

from __future__ import annotations

import math

from services.planner.progress import GoalProgress


def test_best_cost_and_history_follow_the_observations_and_a_new_goal_clears_them():
    p = GoalProgress(give_up_growth=3.0, give_up_steps=2, history=3)
    for cost in (0.5, 0.2, 0.4, 0.3):
        p.observe(0.01, cost)
    assert p.best_cost == 0.2 and p.current_cost == 0.3 and [c for _, c in p.cost_history] == [0.2, 0.4, 0.3]
    p.commands = 5
    p.new_goal()
    assert math.isnan(p.best_cost) and not p.cost_history and p.commands == 0


def test_an_error_over_growth_times_its_best_for_the_steps_gives_up():
    p = GoalProgress(give_up_growth=3.0, give_up_steps=2, history=10)
    assert p.diverging(0.02, tolerance=0.005) == ""  # best 2 cm
    assert p.diverging(0.07, 0.005) == ""  # over 3 x 2 cm: one step
    assert p.diverging(0.05, 0.005) == ""  # back under: the count starts over
    assert p.diverging(0.07, 0.005) == ""
    reason = p.diverging(0.08, 0.005)
    assert reason.startswith("diverging: goal error 8.0 cm") and "3 x its best 2.0 cm for 2 steps" in reason


def test_the_tolerance_floors_the_best_error_and_zero_steps_never_give_up():
    p = GoalProgress(give_up_growth=2.0, give_up_steps=1, history=10)
    p.diverging(0.001, tolerance=0.01)  # best 1 mm, but the floor is the 1 cm tolerance
    assert p.diverging(0.015, 0.01) == ""  # 1.5 cm < 2 x 1 cm
    assert p.diverging(0.025, 0.01) != ""
    never = GoalProgress(give_up_growth=2.0, give_up_steps=0, history=10)
    assert all(never.diverging(e, 0.001) == "" for e in (0.01, 1.0, 10.0))
    p.restart()
    assert p.diverging(0.5, 0.01) == "" and p.commands == 0  # a restart forgets the best error
