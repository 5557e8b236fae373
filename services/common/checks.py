"""Field checks that configs' ``__post_init__`` share. Each raises a ``ValueError`` that names the
config's class, the field and its value (``BatcherConfig.window must be an int >= 1, got 0``), as
/work/shared/STYLE.md habit 2 asks, so that a config states its bounds in one line per bound."""

from __future__ import annotations

from typing import Any


def whole_numbers(config: Any, minimum: int, *names: str) -> None:
    """Each field ``names`` of ``config`` is an int of at least ``minimum``."""
    for name in names:
        value = getattr(config, name)
        if not isinstance(value, int) or value < minimum:
            raise ValueError(f"{type(config).__name__}.{name} must be an int >= {minimum}, got {value!r}")


def at_least(config: Any, minimum: float, *names: str) -> None:
    """Each field ``names`` of ``config`` is a number of at least ``minimum`` (NaN is not)."""
    for name in names:
        value = getattr(config, name)
        if not value >= minimum:
            raise ValueError(f"{type(config).__name__}.{name} must be >= {minimum}, got {value!r}")


def positive(config: Any, *names: str) -> None:
    """Each field ``names`` of ``config`` is above 0 (NaN is not)."""
    for name in names:
        value = getattr(config, name)
        if not value > 0:
            raise ValueError(f"{type(config).__name__}.{name} must be > 0, got {value!r}")
