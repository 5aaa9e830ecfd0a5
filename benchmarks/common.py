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
