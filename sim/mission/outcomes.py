"""A mission judged by its outcome: disconnection episodes, repairs that restored sight, the bound.

Problem: the network is the product. Given the trace (true positions every `TRACE_STEP_S`),
the ground truth over it (`sim.mission.truth.truth_timeline`) and what the fleet published
(validity reports, repair decisions, ground-station decisions, vehicle states), say

- per disconnection episode (a maximal run of invalid true instants): its cause — the units no
  vehicle saw and the vehicles cut off from the largest relay group during it —, when the fleet
  detected it (first report saying invalid), the decision taken (an auction's award, the ground
  station's placement, or none), the repair drive's start and end, and the first valid
  instant at or after the drive's end (`Episode`);
- per repair drive (`Drive`): did it succeed? Only when its unit is back in some vehicle's true
  sight within `settle_s` of the drive's end, and the move cost nothing else: no other unit and
  no relay link that the vehicle at its start position would still have kept at that instant
  (a counterfactual with the mover put back, so a unit that walks off by itself is not blamed
  on the move). The drive's own outcome (arrived, stalled, ...) is counted separately: an
  arrival is not a repair;
- `bound`: the share of instants at which Algorithm 6 (`planning.placement.place`, through the
  mission's start placement `sim.mission.plan.initial_placement`) finds a placement of the
  mission's n vehicles, within its range, that is valid for the units' true positions: what a
  policy that could drive instantly would reach. Algorithm 6 is approximate (its regions come
  from a greedy set cover and the spare vehicles stand where they see a placed one), so this
  estimates the bound from below: an instant it misses may still have a valid placement.

All functions are pure over plain values (lists of tuples, arrays). Costs: episodes and drives
O(T + events · n·(n+m)) segment tests; the bound one placement per judged instant (about
0.1 s for 4 units on `urban`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from planning.world import World
from sim.mission.truth import Truth, truth_timeline

#: simulated seconds after a drive's end within which its unit must be back in true sight
SETTLE_S = 5.0

__all__ = ["SETTLE_S", "Drive", "Episode", "order_runs", "drives_from", "judge_drives", "disconnection_episodes",
           "bound", "unit_outages", "drive_outcomes"]


@dataclass(frozen=True)
class Drive:
    """One repair drive of one vehicle (a rover's won auction), as judged against the truth."""

    vehicle: int
    unit: int | None
    start: float
    end: float
    outcome: str                        # the drive's own end: arrived, stalled, refused: ..., failed
    back_in_sight: float | None = None  # first instant in [end, end + settle] the unit was truly seen
    cost: tuple[str, ...] = ()          # what the move cost at that instant: "unit 34", "relay link"
    succeeded: bool = False
    placement: bool = False             # a drive of the ground station's placement, not of an auction

    def to_json(self) -> dict:
        return {"vehicle": self.vehicle, "unit": self.unit, "start": self.start, "end": self.end,
                "outcome": self.outcome, "back_in_sight": self.back_in_sight, "cost": list(self.cost),
                "succeeded": self.succeeded, "placement": self.placement}


@dataclass(frozen=True)
class Episode:
    """One disconnection: a maximal run of instants at which the true state is invalid."""

    start: float
    end: float | None                   # first valid instant after it; None: the mission ended first
    lost_units: tuple[int, ...]
    lost_vehicles: tuple[int, ...]
    detected: float | None              # first validity report saying invalid, within the episode
    decision: str                       # "auction: rover 2 for unit 35", "ground station: ...", "none"
    drive_start: float | None
    drive_end: float | None
    valid_after_drive: float | None     # first valid instant at or after drive_end

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def order_runs(states: Iterable[tuple[float, int, int]]) -> dict[int, list[tuple[float, float | None]]]:
    """Per vehicle, the runs of states executing an order: (first state with a non-zero order id,
    first state after it without; None if the run lasted to the end). `states` are (t, vehicle,
    order_id)."""
    out: dict[int, list[tuple[float, float | None]]] = {}
    current: dict[int, tuple[float, int]] = {}
    for t, v, order in sorted(states, key=lambda s: s[0]):
        run = current.get(v)
        if order and (run is None or run[1] != order):
            if run is not None:
                out.setdefault(v, []).append((run[0], t))
            current[v] = (t, order)
        elif not order and run is not None:
            out.setdefault(v, []).append((run[0], t))
            del current[v]
    for v, (t, _) in current.items():
        out.setdefault(v, []).append((t, None))
    return out


def drives_from(decisions: Iterable[tuple[float, int, Mapping]],
                runs: Mapping[int, Sequence[tuple[float, float | None]]], slack_s: float = 2.0
                ) -> list[tuple[int, int | None, float, float, str]]:
    """(vehicle, unit, start, end, outcome) of every repair drive: a rover's published move (kind
    "move", sent when its drive ends, at t) matched to the order run of that rover ending within
    `slack_s` of t (no run: the rover was already in its goal region, start = end = t)."""
    out = []
    for t, _, d in decisions:
        if d.get("kind") != "move" or d.get("winner") is None:
            continue
        v = int(d["winner"])
        start = end = t
        near = [(s, e) for s, e in runs.get(v, ()) if e is not None and abs(e - t) <= slack_s]
        if near:
            start, end = min(near, key=lambda r: abs(r[1] - t))
        unit = d.get("unit")
        out.append((v, None if unit is None else int(unit), float(start), float(end), str(d.get("outcome") or "none")))
    return sorted(out, key=lambda d: d[3])


def _index(times: np.ndarray, t: float) -> int:
    return int(min(max(np.searchsorted(times, t - 1e-9, side="left"), 0), len(times) - 1))


def judge_drives(world: World, truth: Truth, vehicles: np.ndarray, units: np.ndarray, vehicle_ids: Sequence[int],
                 unit_ids: Sequence[int], drives: Iterable[tuple],
                 sight_range: float | None = None, settle_s: float = SETTLE_S) -> list[Drive]:
    """Each drive judged: its unit back in true sight within `settle_s` of its end, at no cost.

    `vehicles` (T, n, 2) and `units` (T, m, 2) are the trace at `truth.times`. A drive without
    a unit (a relay split) must reconnect the relay network instead. The cost at the instant the
    unit is back: units no vehicle sees that the mover, put back at its start position, would
    see; the relay network split where the mover at its start would keep it connected.
    """
    t = truth.times
    vpos = {v: k for k, v in enumerate(vehicle_ids)}
    out = []
    for v, unit, start, end, outcome, *placed in drives:  # a sixth item, True: a placement's drive
        placement = bool(placed and placed[0])
        back = None
        lo, hi = _index(t, end), _index(t, end + settle_s)
        for k in np.arange(lo, hi + 1):
            if t[k] < end - 1e-9 or t[k] > end + settle_s + 1e-9:
                continue
            if (unit is None and truth.relay_connected[k]) or (unit is not None and unit not in truth.uncovered[k]):
                back = k
                break
        if back is None or v not in vpos:
            out.append(Drive(v, unit, start, end, outcome, placement=placement))
            continue
        q = np.array(vehicles[back], float)
        q_put_back = q.copy()
        q_put_back[vpos[v]] = vehicles[_index(t, start), vpos[v]]
        both = truth_timeline(world, [0.0, 1.0], np.stack([q, q_put_back]), np.stack([units[back]] * 2),
                              unit_ids, sight_range)
        cost = [f"unit {u}" for u in both.uncovered[0] if u != unit and u not in both.uncovered[1]]
        if both.relay_connected[1] and not both.relay_connected[0]:
            cost.append("relay link")
        out.append(Drive(v, unit, start, end, outcome, float(t[back]), tuple(cost), not cost, placement))
    return out


def _split_off(world: World, q: np.ndarray, vehicle_ids: Sequence[int], sight_range: float | None) -> set[int]:
    """Vehicles outside the largest relay group of positions q (an unknown position sees nothing;
    one outside free space too, as in `truth_timeline`)."""
    from planning.visibility import visible_pairs
    from sim.mission.truth import _find

    n = len(q)
    iu, ju = np.triu_indices(n, 1)
    a, b = q[iu], q[ju]
    known = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    linked = np.zeros(len(a), bool)
    if known.any():
        linked[known] = visible_pairs(world, a[known], b[known], sight_range=sight_range)
    parent = list(np.arange(n))
    for e in np.flatnonzero(linked):
        x, y = _find(parent, int(iu[e])), _find(parent, int(ju[e]))
        if x != y:
            parent[x] = y
    roots = [_find(parent, i) for i in np.arange(n)]
    largest = max(sorted(set(roots)), key=roots.count) if roots else None
    return {int(vehicle_ids[i]) for i, root in enumerate(roots) if root != largest}


def disconnection_episodes(world: World, truth: Truth, vehicles: np.ndarray, vehicle_ids: Sequence[int],
                           reports: Iterable[tuple[float, int, bool]], decisions: Iterable[tuple[float, int, Mapping]],
                           gs_decisions: Iterable[tuple[float, Mapping]], drives: Sequence[Drive],
                           sight_range: float | None = None) -> list[Episode]:
    """Every disconnection of the truth with its cause, detection, decision, drive and restoration."""
    from sim.mission.truth import episodes

    t, valid = truth.times, np.asarray(truth.valid, bool)
    bad = sorted(float(x) for x, _, ok in reports if not ok)
    decided = sorted(((float(x), d) for x, _, d in decisions if d.get("kind") in ("awarded", "ground_station")),
                     key=lambda r: r[0])
    placed = sorted(((float(x), d) for x, d in gs_decisions), key=lambda r: r[0])
    out = []
    for start, end in episodes(t, valid):
        until = np.inf if end is None else end
        inside = (t >= start) & (t < until)
        lost_units = sorted({u for k in np.flatnonzero(inside) for u in truth.uncovered[k]})
        lost_vehicles: set[int] = set()
        for k in np.flatnonzero(inside & ~np.asarray(truth.relay_connected, bool)):
            lost_vehicles |= _split_off(world, vehicles[k], vehicle_ids, sight_range)
        detected = next((x for x in bad if start <= x < until), None)
        decision = "none"
        first = next(((x, d) for x, d in decided if start <= x < until), None)
        gs = next(((x, d) for x, d in placed if start <= x < until), None)
        if first is not None and (gs is None or first[0] <= gs[0]):
            d = first[1]
            decision = (f"auction: rover {d.get('winner')} for unit {d.get('unit')}" if d.get("kind") == "awarded"
                        else f"auction: no rover can help unit {d.get('unit')}, handed to the ground station")
        elif gs is not None:
            d = gs[1]
            orders = [o for o in d.get("orders", []) if o.get("status") == "accepted"]
            decision = f"ground station: {d.get('outcome', 'placement')}, {len(orders)} vehicle(s) ordered"
        mine = [dr for dr in drives if start <= dr.end < until or start <= dr.start < until]
        drive_start = min((dr.start for dr in mine), default=None)
        drive_end = max((dr.end for dr in mine), default=None)
        after = None
        if drive_end is not None:
            k = np.flatnonzero((t >= drive_end - 1e-9) & valid)
            after = float(t[k[0]]) if len(k) else None
        out.append(Episode(float(start), end, tuple(lost_units), tuple(sorted(lost_vehicles)), detected, decision,
                           drive_start, drive_end, after))
    return out


def unit_outages(truth: Truth, unit_ids: Sequence[int]) -> list[tuple[int, float, float | None]]:
    """(unit, first instant out of every vehicle's sight, first instant back or None) of every
    outage that began after the first instant."""
    from sim.mission.truth import episodes

    t = truth.times
    return [(u, s, e) for u in unit_ids for s, e in episodes(t, [u not in lost for lost in truth.uncovered])
            if s > t[0]]


def bound(world: World, times: Sequence[float], units: np.ndarray, n: int, sight_range: float | None,
          step_s: float = 1.0, seed: int = 0) -> float | None:
    """Share of judged instants (one every `step_s`) at which Algorithm 6 places n vehicles validly
    for the units' true positions `units` (T, m, 2); None when no instant can be judged."""
    from planning.errors import SightlinkError
    from sim.mission.plan import initial_placement

    t = np.asarray(times, float)
    rng = np.random.default_rng(seed)
    ok = judged = 0
    next_t = -np.inf
    for k in np.arange(len(t)):
        if t[k] < next_t - 1e-9:
            continue
        next_t = t[k] + step_s
        r = np.asarray(units[k], float).reshape(-1, 2)
        if not np.isfinite(r).all():
            continue
        judged += 1
        try:
            ok += initial_placement(world, r, n, sight_range, rng) is not None
        except SightlinkError:
            pass
    return ok / judged if judged else None


def drive_outcomes(drives: Iterable[Drive]) -> dict[str, int]:
    """How the drives themselves ended (arrived, stalled, ...), counted."""
    return dict(sorted(Counter(d.outcome for d in drives).items()))
