"""Argument types shared by the ground-station commands."""

from __future__ import annotations

import argparse
import math


def point(text: str) -> tuple[float, float]:
    """`X,Y` in metres; negative values work with `--at=-3.5,2`."""
    return tuple(_floats(text, 2, "X,Y"))  # type: ignore[return-value]


def floats(n_min: int, n_max: int, form: str):
    """An argparse type for a comma-separated list of n_min..n_max finite numbers."""

    def parse(text: str) -> tuple[float, ...]:
        parts = text.split(",")
        if not n_min <= len(parts) <= n_max:
            raise argparse.ArgumentTypeError(f"expected {form}, got {text!r}")
        return tuple(_floats(text, len(parts), form))

    return parse


def number(text: str) -> float:
    """A finite number."""
    return _floats(text, 1, "a number")[0]


def positive(text: str) -> float:
    """A finite number > 0."""
    value = number(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def nonnegative(text: str) -> float:
    """A finite number >= 0."""
    value = number(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def count(minimum: int = 0):
    """An argparse type for a whole number >= `minimum`."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def _floats(text: str, n: int, form: str) -> list[float]:
    parts = text.split(",")
    if len(parts) != n:
        raise argparse.ArgumentTypeError(f"expected {form}, got {text!r}")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {form} as numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return values
