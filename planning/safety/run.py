"""Evaluate many plans and their sensitivity variants, in any executor (§4.10-4.11).

Plans are independent, so :func:`run_plans` cuts them into tasks and hands the tasks to a
``submit`` function the caller chooses: the built-in ``map`` (in-process), a process pool's
``map`` or a dask.distributed client's (``groundstation.cmd_safety`` wires them).
:func:`evaluate` is the task: a plain function of plain values, importable by worker
processes. Every memoised result is keyed by all its inputs and every random choice is
seeded, so the results do not depend on how the plans are cut or where they run.

Variants (§4.11.5): ``resources`` (every equipment count times ``resource_factor``),
``space`` (the scenario's moved places and obstacles), ``speed`` (every speed times
``speed_factor``; its risk is the original plan's r_π plus ξ (s'/s)^4, the speed-risk
relation, while its duration and cost come from simulating the faster equipment).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace

from planning.safety.plans import Plan
from planning.safety.scenario import Scenario
from planning.safety.scores import Choice, Figures, choose_plan, speed_risk
from planning.safety.simulate import Caches, PlanResult, simulate_plan

__all__ = ["VARIANTS", "Task", "choose", "describe_variant", "evaluate", "figures", "run_plans", "same_as",
           "variants_of"]

VARIANTS = ("original", "resources", "space", "speed")


@dataclass(frozen=True)
class Task:
    scenario: Scenario
    plans: tuple[Plan, ...]
    kinds: tuple[str, ...]
    keep_tracks: bool = False
    detail: bool = True  # keep per-queue series and heatmaps (pictures); False: the figures alone


def variants_of(sc: Scenario, with_variants: bool) -> tuple[str, ...]:
    """The variants to run: the original alone, or all that the scenario supports."""
    if not with_variants:
        return ("original",)
    return tuple(k for k in VARIANTS if k != "space" or sc.has_moves())


def describe_variant(sc: Scenario, kind: str) -> str:
    """What a variant changes in `sc`, in the scenario's own numbers (for reports)."""
    v = sc.variants
    if kind == "original":
        return "the scenario as written"
    if kind == "resources":
        return f"every activity's equipment count times {v.resource_factor}"
    if kind == "speed":
        return (f"every equipment speed times {v.speed_factor:g}; risk = the original plan's r_π plus "
                f"ξ (s'/s)^4 with ξ = {v.xi:g}, duration and cost simulated with the faster equipment")
    if kind == "space":
        moved = [o.name for o in sc.obstacles if o.moved is not None]
        places = sorted({f"{a.name}'s {e.type}" for a in sc.activities for e in a.equipment
                         if e.moved_load or e.moved_dump or e.moved_base})
        parts = ([f"obstacles {', '.join(moved)} moved"] if moved else []) + \
                ([f"the load, dump or base places of {', '.join(places)} moved"] if places else [])
        return "; ".join(parts) or "nothing moves (the scenario has no moved places)"
    raise ValueError(f"unknown variant {kind!r}")


def same_as(results: Sequence[PlanResult]) -> dict[str, str | None]:
    """Each result's name -> the first earlier result with the same variant and the same
    queues (as sets of activities), which simulates alike; None for that first one. O(n)."""
    first: dict = {}
    out: dict[str, str | None] = {}
    for r in results:
        key = (r.variant, tuple(frozenset(q) for q in r.queues))
        rep = first.setdefault(key, r.name)
        out[r.name] = rep if rep != r.name else None
    return out


def evaluate(task: Task) -> list[PlanResult]:
    """Simulate every plan of the task in every variant (the unit of parallel work)."""
    caches = Caches()
    sc = task.scenario
    base_units = sum(e.count for a in sc.activities for e in a.equipment)
    out = []
    for plan in task.plans:
        done = {}
        for kind in task.kinds:
            r = simulate_plan(sc, plan, kind, caches, task.keep_tracks, base_units)
            if kind == "speed" and r.feasible:
                orig = done.get("original") or simulate_plan(sc, plan, "original", caches, False, base_units)
                if orig.feasible:
                    risk = speed_risk(orig.risk, [1.0, sc.variants.speed_factor], sc.variants.xi)[-1]
                    r = replace(r, risk=risk)
            done[kind] = r
            out.append(r)
    if not task.detail:  # less to send back from a worker
        out = [replace(r, queue_results=(), grid=None) for r in out]
    return out


def run_plans(sc: Scenario, plans: Iterable[Plan], kinds: Sequence[str], *,
              submit: Callable = map, tasks: int = 1, keep_tracks: bool = False, detail: bool = True,
              progress: Callable[[int, int], None] | None = None) -> list[PlanResult]:
    """All plans × variants, cut into about ``tasks`` tasks run by ``submit(evaluate, tasks)``.

    ``submit`` returns an iterable of per-task result lists, in any order; ``progress(done,
    total)`` is called as plans complete; ``detail=False`` drops the per-queue series and
    heatmaps (only pictures need them). The results come back in plan order, then variant order.
    """
    plans = list(plans)
    n = len(plans)
    size = max(1, math.ceil(n / max(1, tasks)))
    work = [Task(sc, tuple(plans[i:i + size]), tuple(kinds), keep_tracks, detail) for i in range(0, n, size)]
    results: list[PlanResult] = []
    done = 0
    for chunk in submit(evaluate, work):
        results.extend(chunk)
        done += len({r.plan for r in chunk})
        if progress:
            progress(done, n)
    order = {p.name: k for k, p in enumerate(plans)}
    rank = {k: i for i, k in enumerate(kinds)}
    results.sort(key=lambda r: (order[r.plan], rank[r.variant]))
    return results


def figures(results: Iterable[PlanResult]) -> list[Figures]:
    """The feasible plans' objectives for the choice (eq. 4.13)."""
    return [Figures(r.name, r.cost, r.risk, r.duration, r.mean_risk, r.std_risk) for r in results if r.feasible]


def choose(results: Sequence[PlanResult], d: float = 2.0) -> Choice | None:
    """Eq. 4.16 over the feasible results (None when no plan is feasible)."""
    f = figures(results)
    return choose_plan(f, d) if f else None
