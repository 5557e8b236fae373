"""services/perception/config.py: the stereo and filter configs refuse bounds they cannot work with,
naming the config, the field and the value."""

import pytest

from services.perception.config import FilterConfig, SgbmConfig


@pytest.mark.parametrize("field,value,bound", [
    ("thin", 0.5, ">= 1"), ("min_points", 0, ">= 1"), ("erode", -1, ">= 0"), ("stat_neighbors", -2, ">= 0"),
    ("mad_k", 0.0, "> 0"), ("stat_std", -1.0, "> 0"), ("max_depth", float("nan"), "> 0"),
])
def test_filter_config_names_the_field_out_of_its_bound(field, value, bound):
    with pytest.raises(ValueError, match=rf"^FilterConfig\.{field} must be {bound}, got {value!r}$"):
        FilterConfig(**{field: value})


def test_filter_config_takes_its_bounds_themselves():
    cfg = FilterConfig(thin=1, min_points=1, erode=0, stat_neighbors=0)
    assert (cfg.thin, cfg.min_points, cfg.erode, cfg.stat_neighbors) == (1, 1, 0, 0)


def test_sgbm_config_refuses_a_negative_crop_margin():
    with pytest.raises(ValueError, match=r"^SgbmConfig\.crop_margin must be >= 0, got -1$"):
        SgbmConfig(crop_margin=-1)
    assert SgbmConfig(crop_margin=0).crop_margin == 0
