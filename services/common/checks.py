"""Field checks that configs' ``__post_init__`` share. Each raises a ``ValueError`` that names the
config's class, the field and its value (``BatcherConfig.window must be an int >= 1, got 0``), as
/work/shared/STYLE.md habit 2 asks, so that a config states its bounds in one line per bound."""

from __future__ import annotations

import math
import numbers
from typing import Any


def whole_numbers(config: Any, minimum: int, *names: str) -> None:
    """Each field ``names`` of ``config`` is an int of at least ``minimum``."""
    for name in names:
        value = getattr(config, name)
        if not isinstance(value, int) or value < minimum:
            raise ValueError(f"{type(config).__name__}.{name} must be an int >= {minimum}, got {value!r}")


def at_least(config: Any, minimum: float, *names: str, finite: bool = False) -> None:
    """Each field ``names`` of ``config`` is a number of at least ``minimum`` (NaN is not);
    ``finite``: a real number, infinity not."""
    for name in names:
        value = getattr(config, name)
        if (finite and not _finite(value)) or not value >= minimum:
            raise ValueError(f"{type(config).__name__}.{name} must be {_number(finite)}>= {minimum}, got {value!r}")


def positive(config: Any, *names: str, finite: bool = False) -> None:
    """Each field ``names`` of ``config`` is above 0 (NaN is not); ``finite``: a real number,
    infinity not."""
    for name in names:
        value = getattr(config, name)
        if (finite and not _finite(value)) or not value > 0:
            raise ValueError(f"{type(config).__name__}.{name} must be {_number(finite)}> 0, got {value!r}")


def box(config: Any, low: str, high: str, dims: int = 3) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Fields ``low`` and ``high`` of ``config`` are the corners of a box: ``dims`` finite numbers each,
    ``low`` below ``high`` on every axis. Returns the corners as tuples of floats."""
    lo, hi = getattr(config, low), getattr(config, high)
    try:
        corners = tuple(float(v) for v in lo), tuple(float(v) for v in hi)
    except (TypeError, ValueError):
        corners = (), ()
    lo_f, hi_f = corners
    if not (len(lo_f) == len(hi_f) == dims and all(map(math.isfinite, lo_f + hi_f))
            and all(a < b for a, b in zip(lo_f, hi_f))):
        raise ValueError(f"{type(config).__name__}.{low}/{high} must be {dims} finite numbers each, {low} below "
                         f"{high} on every axis, got {lo!r}, {hi!r}")
    return corners


def _finite(value: Any) -> bool:
    return isinstance(value, numbers.Real) and math.isfinite(value)


def _number(finite: bool) -> str:
    return "a finite number " if finite else ""
