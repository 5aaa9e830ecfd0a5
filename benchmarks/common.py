"""Small timing helpers shared by the benchmarks."""

from __future__ import annotations

import time
from typing import Callable


def best_of(fn: Callable[[], object], repeat: int = 3) -> float:
    """Best wall-clock seconds of `repeat` calls (the least disturbed run)."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def row(label: str, value: float, unit: str, reference: float | None = None, target: str | None = None) -> None:
    """One printed figure: value, the reference's value and the speed-up ratio, the target."""
    text = f"  {label:<48} {value:>10.4g} {unit}"
    if reference is not None:
        text += f"   reference {reference:>10.4g} {unit}   ratio {reference / value:>7.1f}x"
    if target:
        text += f"   target {target}"
    print(text, flush=True)


def samples(fn: Callable[[], object], repeat: int = 5) -> list[float]:
    """Wall-clock seconds of `repeat` calls."""
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def median_of(fn: Callable[[], object], repeat: int = 5) -> float:
    """Median wall-clock seconds of `repeat` calls (best-of would hide the noise of a shared
    machine; the median reports it)."""
    import statistics

    return statistics.median(samples(fn, repeat))


def load() -> str:
    """The machine's load, to print beside every figure."""
    import os

    one, five, _ = os.getloadavg()
    return f"load average {one:.1f} (5 min {five:.1f}) on {os.cpu_count()} cores"


#: rows of the summary table that benchmarks/run.py prints at the end: dicts with `what`,
#: `target`, `value` (text) and optional `ratio` (reference time / our time)
TABLE: list[dict] = []


def table_row(what: str, target: str, value: str, ratio: float | None = None, reference: str = "") -> None:
    TABLE.append({"what": what, "target": target, "value": value, "ratio": ratio, "reference": reference})
