"""The arithmetic of a mission's report: ground truth over a trace, the fleet's verdict, events.

Problem: `sightlink-sim mission` records where every vehicle and unit truly was (a trace, one
instant every `TRACE_STEP_S` simulated seconds) and what the fleet published (validity
reports, repair decisions). Its report compares the two. Everything here is a pure function
of plain arrays, so that the tests check it against brute force:

- `truth_timeline`: at every instant, is the true state communication-valid (Definition
  3.4.1 of the dissertation: every unit seen by a vehicle, the vehicles one relay network —
  what Algorithm 3, `planning.network.check_network`, decides for one state)? One vectorised
  line-of-sight call for all the instants' vehicle–vehicle and vehicle–unit pairs, then a
  union–find per instant. A position that is unknown (NaN) or outside free space sees
  nothing. O(T·n·(n+m)) segment tests, O(T·n²·α) for the components.
- `verdict`: the fleet's published validity at every instant — the latest report of any rover
  (or of the given rovers) received at or before it; unknown before the first.
- `episodes`: the disconnections — maximal runs of invalid instants, (start, end) with end
  None when the mission ended first.
- `detection_delays` / `repair_times`: per disconnection, from its start to the first report
  that says invalid (before the next disconnection starts), and to the end of the run.
- `follows`: per rover, the share of instants at which its latest report equals the truth at
  some instant at most `tolerance_s` earlier (a rover that follows within 2 s scores 1);
  `stale_valid`, per rover, the instants at which it says valid while the truth has been
  invalid for longer than that (the fault a late verdict is).
- `quantiles`: {median, p95} of a list (None for an empty one); `repair_counts` over the
  repair decisions the rovers published, `auction_counts` from the auction awards and order
  arrivals when only the radio carried the fleet (the decisions do not fit its frames).

Times are simulated seconds since the mission's start.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from planning.visibility import visible_pairs
from planning.world import World

_count = range  # `range` is the line-of-sight range below, as in planning

__all__ = ["Truth", "truth_timeline", "verdict", "agreement", "episodes", "detection_delays", "repair_times", "stale_valid",
           "follows", "quantiles", "repair_counts", "auction_counts"]


@dataclass(frozen=True, eq=False)
class Truth:
    """Ground truth per trace instant: `valid`, `relay_connected`, and `uncovered[k]`, the unit
    ids no vehicle saw at `times[k]`."""

    times: np.ndarray
    valid: np.ndarray
    relay_connected: np.ndarray
    uncovered: tuple[tuple[int, ...], ...]


def _find(parent: list[int], i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


def truth_timeline(world: World, times: Sequence[float], vehicles: np.ndarray, units: np.ndarray,
                   unit_ids: Sequence[int], sight_range: float | None = None) -> Truth:
    """Validity of the true state at each instant; `vehicles` (T, n, 2), `units` (T, m, 2)."""
    t = np.asarray(times, float)
    q = np.asarray(vehicles, float).reshape(len(t), -1, 2)
    r = np.asarray(units, float).reshape(len(t), -1, 2)
    T, n, m = len(t), q.shape[1], r.shape[1]
    iu, ju = np.triu_indices(n, 1)
    a = np.concatenate([q[:, iu].reshape(-1, 2), np.repeat(q, m, axis=1).reshape(-1, 2)])
    b = np.concatenate([q[:, ju].reshape(-1, 2), np.tile(r, (1, n, 1)).reshape(-1, 2)])
    known = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    seen = np.zeros(len(a), bool)
    if known.any():
        seen[known] = visible_pairs(world, a[known], b[known], sight_range=sight_range)
    relay = seen[: T * len(iu)].reshape(T, len(iu))
    cover = seen[T * len(iu):].reshape(T, n, m)
    valid = np.zeros(T, bool)
    connected = np.zeros(T, bool)
    uncovered = []
    for k in _count(T):
        parent = list(_count(n))
        for e in np.flatnonzero(relay[k]):
            x, y = _find(parent, int(iu[e])), _find(parent, int(ju[e]))
            if x != y:
                parent[x] = y
        connected[k] = n > 0 and len({_find(parent, i) for i in _count(n)}) == 1
        lost = tuple(int(unit_ids[j]) for j in np.flatnonzero(~cover[k].any(axis=0)))
        uncovered.append(lost)
        valid[k] = connected[k] and not lost
    return Truth(t, valid, connected, tuple(uncovered))


def verdict(times: Sequence[float], reports: Iterable[tuple[float, int, bool]],
            rovers: Iterable[int] | None = None) -> np.ndarray:
    """(T,) float: 1 valid, 0 invalid, NaN unknown — the latest report (t, rover, valid) at or
    before each instant, among `rovers` (default: any)."""
    keep = None if rovers is None else set(rovers)
    rows = sorted((float(t), bool(v)) for t, who, v in reports if keep is None or who in keep)
    t = np.asarray(times, float)
    out = np.full(len(t), np.nan)
    if not rows:
        return out
    rt = np.array([x for x, _ in rows])
    rv = np.array([v for _, v in rows], float)
    k = np.searchsorted(rt, t, side="right") - 1
    out[k >= 0] = rv[k[k >= 0]]
    return out


def agreement(truth_valid: np.ndarray, fleet: np.ndarray) -> float | None:
    """Share of the instants with a known verdict at which it equals the truth (None: none known)."""
    known = np.isfinite(fleet)
    if not known.any():
        return None
    return float(np.mean((fleet[known] > 0.5) == np.asarray(truth_valid, bool)[known]))


def episodes(times: Sequence[float], valid: Sequence[bool]) -> list[tuple[float, float | None]]:
    """Maximal runs of invalid instants as (first invalid instant, first valid one after or None)."""
    t = np.asarray(times, float)
    v = np.asarray(valid, bool)
    out: list[tuple[float, float | None]] = []
    start = None
    for k in range(len(t)):
        if not v[k] and start is None:
            start = float(t[k])
        elif v[k] and start is not None:
            out.append((start, float(t[k])))
            start = None
    if start is not None:
        out.append((start, None))
    return out


def detection_delays(events: Sequence[tuple[float, float | None]],
                     reports: Iterable[tuple[float, int, bool]]) -> list[float | None]:
    """Per disconnection, seconds from its start to the first invalid report at or after it and
    before the next disconnection starts (None: never detected)."""
    bad = np.array(sorted(float(t) for t, _, v in reports if not v))
    out: list[float | None] = []
    for k, (start, _) in enumerate(events):
        limit = events[k + 1][0] if k + 1 < len(events) else np.inf
        i = int(np.searchsorted(bad, start, side="left"))
        out.append(float(bad[i] - start) if i < len(bad) and bad[i] < limit else None)
    return out


def repair_times(events: Sequence[tuple[float, float | None]]) -> list[float]:
    """Seconds each disconnection lasted, for those that ended before the mission did."""
    return [end - start for start, end in events if end is not None]


def _in_window(times: np.ndarray, flags: np.ndarray, window_s: float) -> np.ndarray:
    """(T,) bool: whether `flags` holds at some instant of [t − window_s, t], for every instant t."""
    c = np.concatenate(([0], np.cumsum(flags, dtype=np.int64)))
    lo = np.searchsorted(times, times - window_s - 1e-9, side="left")
    return c[np.arange(1, len(times) + 1)] - c[lo] > 0


def follows(times: Sequence[float], truth_valid: Sequence[bool], reports: Iterable[tuple[float, int, bool]],
            rovers: Iterable[int], tolerance_s: float, after: float = 0.0) -> dict[int, float]:
    """Per rover: share of the instants from `after` on (and from its first report on) at which
    its latest report equals the truth at some instant in [t − tolerance_s, t]. O(T log T) per rover."""
    t = np.asarray(times, float)
    v = np.asarray(truth_valid, bool)
    was_valid, was_invalid = _in_window(t, v, tolerance_s), _in_window(t, ~v, tolerance_s)
    rows = list(reports)
    out: dict[int, float] = {}
    for rover in rovers:
        mine = verdict(t, rows, [rover])
        judged = np.isfinite(mine) & (t >= after)
        good = np.where(mine > 0.5, was_valid, was_invalid) & judged
        out[rover] = float(good.sum() / judged.sum()) if judged.any() else 0.0
    return out


def stale_valid(times: Sequence[float], truth_valid: Sequence[bool], reports: Iterable[tuple[float, int, bool]],
                rovers: Iterable[int], hold_s: float = 2.0) -> dict[int, int]:
    """Per rover: the instants at which its latest report says valid while the truth has been
    invalid at every instant of [t − hold_s, t]: a "valid" older than it may be (a verdict is
    allowed to lag the truth by `hold_s`, not more)."""
    t = np.asarray(times, float)
    was_valid = _in_window(t, np.asarray(truth_valid, bool), hold_s)
    rows = list(reports)
    return {rover: int(np.sum((verdict(t, rows, [rover]) > 0.5) & ~was_valid)) for rover in rovers}


def quantiles(values: Iterable[float | None]) -> dict[str, float | None]:
    """{median, p95} of the known values (None when there are none)."""
    x = np.array([float(v) for v in values if v is not None], float)
    if not len(x):
        return {"median": None, "p95": None}
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95))}


def _event_key(decision: Mapping) -> tuple:
    event = decision.get("event")
    return (tuple(event) if isinstance(event, list) else event, decision.get("unit"))


def repair_counts(decisions: Iterable[Mapping]) -> dict[str, int]:
    """{tried, succeeded, to_ground_station} over the repair decisions the rovers published.

    Decisions are grouped by (event, unit): the auctioneer publishes the auction's result
    (kind awarded, unconfirmed, ground_station or cancelled) and the winner its move (kind
    move, with the outcome when the drive ends). Tried: events awarded or driven; succeeded:
    events whose move arrived; to the ground station: events the auction handed to it.
    """
    events: dict[tuple, tuple[set, set]] = {}
    for d in decisions:
        kinds, outcomes = events.setdefault(_event_key(d), (set(), set()))
        kinds.add(d.get("kind"))
        if d.get("outcome"):
            outcomes.add(d["outcome"])
    return {"tried": sum(1 for k, _ in events.values() if k & {"awarded", "move"}),
            "succeeded": sum(1 for _, o in events.values() if "arrived" in o),
            "to_ground_station": sum(1 for k, _ in events.values() if "ground_station" in k)}


def auction_counts(awards: Iterable[tuple[float, int, int, str, int]],
                   arrivals: Iterable[tuple[float, int]]) -> dict[str, int]:
    """{tried, succeeded, to_ground_station} from what travels on the radio, for a fleet whose
    repair decisions (too large for a radio frame) were not heard.

    `awards` are (t, auctioneer, event, kind, winner) of the AuctionAward messages heard (kind
    "awarded", "ground_station", ...; one event counts once); `arrivals` are (t, vehicle) of
    the order progress reports with status arrived. An awarded event succeeded when its
    winner reported an arrival after the award and before its next award.
    """
    first: dict[tuple[int, int], tuple[float, str, int]] = {}
    for t, auctioneer, event, kind, winner in sorted(awards):
        first.setdefault((auctioneer, event), (t, kind, winner))
    arrived = sorted(arrivals)
    by_winner: dict[int, list[float]] = {}
    for t, kind, winner in first.values():
        if kind == "awarded":
            by_winner.setdefault(winner, []).append(t)
    succeeded = 0
    for winner, times in by_winner.items():
        times.sort()
        for k, t in enumerate(times):
            until = times[k + 1] if k + 1 < len(times) else float("inf")
            succeeded += any(v == winner and t < a < until for a, v in arrived)
    return {"tried": sum(1 for _, kind, _ in first.values() if kind == "awarded"), "succeeded": succeeded,
            "to_ground_station": sum(1 for _, kind, _ in first.values() if kind == "ground_station")}
