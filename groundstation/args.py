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


def count(minimum: int = 0, maximum: int = 10**9):
    """An argparse type for a whole number in [`minimum`, `maximum`]."""

    def parse(text: str) -> int:
        if len(text) > 20:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text[:20]!r}...")
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if not minimum <= value <= maximum:
            raise argparse.ArgumentTypeError(f"must be between {minimum} and {maximum:,}, got {value}")
        return value

    return parse


def _floats(text: str, n: int, form: str) -> list[float]:
    parts = text.split(",")
    if len(parts) != n:
        raise argparse.ArgumentTypeError(f"expected {form}, got {text!r}")
    if len(text) > 400:
        raise argparse.ArgumentTypeError(f"expected {form}, got a {len(text)}-character value")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {form} as numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return values


# ------------------------------------------------------------------ limits and wording
#: planning parameter -> the flag of this CLI that sets it
FLAGS = {
    "alpha": "--alpha", "gamma": "--gamma", "range": "--range", "pl0_db": "--pl0", "exponent": "--exponent",
    "tx_power_dbm": "--tx-power", "antenna_gain_db": "--antenna-gain", "sensitivity_dbm": "--sensitivity",
    "attenuation_db_per_m": "--attenuation", "step": "--grid", "grid_step": "--grid", "max_relays": "--relays",
    "max_nodes": "--force", "max_vertices": "--max-vertices", "max_cells": "--max-cells",
    "max_bytes": "--max-memory", "memory": "--max-memory", "max_units": "--max-units",
    "iterations": "--iterations", "max_iterations": "--iterations", "seed": "--seed", "vehicles": "--vehicles",
    "relays": "--relays", "kind": "--model", "method": "--method",
}

#: flags whose value is a number of bytes shown to the user in GiB
_GIB_FLAGS = {"--max-memory"}


def explain(exc: Exception) -> str:
    """The one-line message of a planning error, worded in this CLI's flags.

    `BadParameter` and `TooLarge` carry the planning parameter's name; the CLI says which
    flag sets it (and, for a limit, which flag lifts it). Other errors keep their message.
    """
    from planning.errors import BadParameter, TooLarge

    if isinstance(exc, TooLarge):
        unit = f" {exc.unit}" if exc.unit else ""
        est, lim = exc.estimate, exc.limit
        if exc.unit == "bytes":
            unit, est, lim = " GiB", est / 2**30, lim / 2**30
        msg = f"{exc.quantity} would be {_num(est)}{unit}, over the limit of {_num(lim)}{unit}"
        if exc.hint:
            msg += f"; {exc.hint}"
        flag = FLAGS.get(exc.parameter or "")
        if flag == "--force":
            msg += " (or pass --force to allow it)"
        elif flag and not math.isfinite(est):  # no limit would allow it
            msg += f" ({flag} cannot allow it)"
        elif flag:
            need = est if exc.unit != "bytes" else math.ceil(est * 100) / 100
            msg += f" (or pass {flag} {_num(need).replace(',', '')} to allow it)"
        elif exc.parameter:
            msg += f" (raise {exc.parameter} to allow it)"
        return msg
    if isinstance(exc, BadParameter) and exc.name in FLAGS:
        return f"{FLAGS[exc.name]} must be {exc.requirement}, got {exc.value!r}"
    return str(exc)


def _num(x: float) -> str:
    """A count with thousands separators, other numbers to four significant digits."""
    if float(x).is_integer() and abs(x) < 1e15:
        return f"{int(x):,}"
    return f"{x:.4g}"


def limit_flags(p, *, vertices: bool = True, memory: bool = False) -> None:
    """Flags that lift the limits a command checks before it starts work."""
    if vertices:
        from_loaders = 200_000  # planning.loaders.MAX_VERTICES, not imported here to keep start-up short
        p.add_argument("--max-vertices", type=count(1), default=from_loaders, metavar="N",
                       help=f"refuse worlds of more than N vertices (default {from_loaders:,})")
        cells = 1 << 24  # planning.loaders.MAX_CELLS
        p.add_argument("--max-cells", type=count(1, 1 << 40), default=cells, metavar="N",
                       help=f"refuse map_server images of more than N cells (default {cells:,})")
    if memory:
        p.add_argument("--max-memory", type=gib, default=4 * 2**30, metavar="GIB",
                       help="refuse work estimated to need more than GIB GiB of memory (default 4)")


def gib(text: str) -> int:
    """A positive number of GiB, returned in bytes."""
    return int(positive(text) * 2**30)


def world(spec: str, args) -> "World":  # noqa: F821 - planning.world.World, imported lazily
    """The world `spec` with this command's limits."""
    from planning.loaders import load_world

    from planning.loaders import MAX_CELLS, MAX_VERTICES

    return load_world(spec, max_vertices=getattr(args, "max_vertices", MAX_VERTICES),
                      max_cells=getattr(args, "max_cells", MAX_CELLS))


def plan_flags(p, *, what: str, clearance: bool = True) -> None:
    """`--qgc-plan` and what shapes the plans: the vehicles' WP_RADIUS and the paths' clearance."""
    p.add_argument("--qgc-plan", metavar="DIR|FILE.plan",
                   help=f"write {what} as QGroundControl plans, one NAME.plan per vehicle in DIR "
                        f"(a FILE.plan when there is one vehicle); the world is each plan's fence")
    wp = 3.0  # groundstation.qgc.DEFAULT_WP_RADIUS, not imported here to keep start-up short
    p.add_argument("--wp-radius", type=positive, default=wp, metavar="M",
                   help=f"the vehicles' WP_RADIUS: plan legs are thinned to at least M metres (default {wp:g})")
    if clearance:
        c = 2.5  # groundstation.qgc.DEFAULT_CLEARANCE: above ArduPilot's FENCE_MARGIN of 2 m
        p.add_argument("--clearance", type=nonnegative, default=c, metavar="M",
                       help=f"distance the plans' paths keep from obstacles where there is room (default {c:g}; "
                            f"keep it above the vehicles' FENCE_MARGIN)")
