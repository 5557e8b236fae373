"""services/common/checks.py: the field checks configs share name the class, the field and the value,
and refuse what the hand-written checks they replace refused (a float for an int, NaN as positive)."""

from dataclasses import dataclass

import pytest

from services.common.checks import at_least, box, positive, whole_numbers
from services.worldmodel.batcher import BatcherConfig


@dataclass
class Box:
    count: object = 2
    width: object = 0.5
    depth: object = 0.5


@pytest.mark.parametrize("count", [0, -3, 2.0, "2", None])
def test_whole_numbers_refuses_what_is_not_an_int_at_least_the_minimum(count):
    with pytest.raises(ValueError, match=rf"^Box\.count must be an int >= 1, got {count!r}$"):
        whole_numbers(Box(count=count), 1, "count")


def test_whole_numbers_takes_ints_at_the_minimum_and_above():
    whole_numbers(Box(count=1), 1, "count")
    whole_numbers(Box(count=0), 0, "count")


@pytest.mark.parametrize("bad", [0, 0.0, -1e-9, float("nan")])
def test_positive_refuses_zero_negative_and_nan_naming_the_first_bad_field(bad):
    with pytest.raises(ValueError, match=r"^Box\.depth must be > 0, got "):
        positive(Box(depth=bad), "width", "depth")
    positive(Box(), "width", "depth")


def test_a_config_built_on_them_names_its_own_field():
    with pytest.raises(ValueError, match=r"BatcherConfig\.window must be an int >= 1, got 0"):
        BatcherConfig(window=0)
    with pytest.raises(ValueError, match=r"BatcherConfig\.slice_work must be an int >= 0, got -1"):
        BatcherConfig(slice_work=-1)
    assert BatcherConfig(slice_work=0).slice_work == 0


@pytest.mark.parametrize("width", [0.25, -1, float("nan")])
def test_at_least_refuses_numbers_below_the_minimum_and_nan(width):
    with pytest.raises(ValueError, match=r"^Box\.width must be >= 0\.5, got "):
        at_least(Box(width=width), 0.5, "width")
    at_least(Box(width=0.5), 0.5, "width")


@pytest.mark.parametrize("bad", [float("inf"), float("nan"), "1", None, 0.0])
def test_finite_refuses_infinity_and_what_is_not_a_number(bad):
    with pytest.raises(ValueError, match=r"^Box\.depth must be a finite number > 0, got "):
        positive(Box(depth=bad), "depth", finite=True)
    with pytest.raises(ValueError, match=r"^Box\.depth must be a finite number >= 0, got "):
        at_least(Box(depth=bad if bad != 0.0 else -1.0), 0, "depth", finite=True)
    positive(Box(depth=float("inf")), "depth")  # without finite, infinity is a positive number


@dataclass
class Fence:
    lo: object = (0.0, -1.0, 0.0)
    hi: object = (1, 1, 0.5)


def test_box_returns_its_corners_as_floats():
    assert box(Fence(), "lo", "hi") == ((0.0, -1.0, 0.0), (1.0, 1.0, 0.5))


@pytest.mark.parametrize("lo, hi", [((0, 0, 1), (1, 1, 1)), ((0, 0), (1, 1)), ((0, 0, float("nan")), (1, 1, 1)),
                                    ((0, 0, 0), (1, 1, float("inf"))), (None, (1, 1, 1)), (("a", 0, 0), (1, 1, 1))])
def test_box_refuses_a_corner_not_below_the_other_or_not_three_finite_numbers(lo, hi):
    with pytest.raises(ValueError, match=r"^Fence\.lo/hi must be 3 finite numbers each, lo below hi on every axis"):
        box(Fence(lo=lo, hi=hi), "lo", "hi")
