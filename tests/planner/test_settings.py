"""`pf planner`'s settings: three sections (mppi, cost, loop) that are the configs themselves, with
one set of defaults, and their fields still flags, `PF_*` variables and config-file keys of their
own names."""

from __future__ import annotations

import argparse

import pytest

from services.common.settings import add_settings_arguments, setting_fields, settings_from_args
from services.planner.config import ControllerConfig, CostConfig, MPPISettings
from services.planner.settings import PlannerSettings


def parse(argv: list[str]) -> PlannerSettings:
    parser = argparse.ArgumentParser()
    add_settings_arguments(parser, PlannerSettings)
    return settings_from_args(PlannerSettings, parser.parse_args([*argv, "--http-port", "0"]))


def test_the_sections_are_the_configs_with_their_own_defaults():
    s = PlannerSettings(http_port=0)
    assert isinstance(s.mppi, MPPISettings) and isinstance(s.cost, CostConfig) and isinstance(s.loop, ControllerConfig)
    assert s.mppi == MPPISettings()
    assert s.cost == CostConfig(action_scale=s.mppi.max_step)
    assert s.loop == ControllerConfig(scene=s.scene, model=s.model, arms=tuple(s.arm))


def test_a_section_field_is_a_flag_a_variable_and_a_file_key(tmp_path, monkeypatch):
    assert parse(["--settle-time", "0.1", "--samples", "16", "--contact-turn", "0.2"]).loop.settle_time == 0.1
    s = parse(["--samples", "16", "--contact-turn", "0.2", "--no-reapproach", "--goal-materials", "2"])
    assert (s.mppi.samples, s.cost.contact_turn, s.cost.reapproach, s.cost.task_materials) == (16, 0.2, False, (2,))
    monkeypatch.setenv("PF_HORIZON", "7")
    monkeypatch.setenv("PF_WORKSPACE_LOW", "[-0.5, -0.5, 0.0]")
    cfg = tmp_path / "planner.yaml"
    cfg.write_text("horizon: 4\ntimeout: 30\nmax_step: 0.01\n")
    s = parse(["--config", str(cfg)])
    assert s.mppi.horizon == 7 and s.cost.workspace_low == (-0.5, -0.5, 0.0)  # the variable over the file
    assert s.loop.timeout == 30 and s.mppi.max_step == 0.01 and s.cost.action_scale == 0.01
    assert parse(["--config", str(cfg), "--horizon", "3"]).mppi.horizon == 3  # the flag over both


def test_internal_fields_are_no_flags_and_unknown_file_keys_are_refused(tmp_path):
    flat = setting_fields(PlannerSettings)
    assert "action_scale" not in flat and "arms" not in flat and "settle_time" in flat and "goal_materials" in flat
    cfg = tmp_path / "planner.yaml"
    cfg.write_text("action_scale: 0.5\n")
    with pytest.raises(ValueError, match="action_scale"):
        parse(["--config", str(cfg)])


@pytest.mark.parametrize("change", [{"samples": 2}, {"smoothing": 1.0}, {"contact_turn": -0.1},
                                    {"settle_time": 3.0}, {"workspace_low": (1, 0, 0)}, {"give_up_growth": 1.0}])
def test_bad_values_are_refused_once_by_the_section_that_owns_them(change):
    with pytest.raises(ValueError, match=next(iter(change)) if "workspace" not in next(iter(change)) else "workspace"):
        PlannerSettings(http_port=0, **change)


def test_replace_keeps_what_was_set_and_checks_again():
    s = PlannerSettings(http_port=0, samples=16, arm=["left", "right"])
    t = s.replace(planar=False)
    assert t.mppi.samples == 16 and not t.mppi.planar and t.loop.arms == ("left", "right")
    assert t.mppi.config(2).action_dim == 6 and t.mppi.config(2).action_high[2] == t.mppi.max_step
    with pytest.raises(ValueError):
        s.replace(horizon=0)
