"""Two vehicles moved at once, when no single move brings a lost unit back (dissertation §3.7).

Problem: unit B_j is seen by no vehicle, and Algorithm 5 (`planning.recovery`) finds no vehicle
whose move alone makes the state valid again: every place from which B_j can be seen is out
of sight of the rest of the relay network, or would give up a unit only that vehicle sees.
§3.7 shows that placing several vehicles is NP-hard in general and answers it from scratch
with Algorithm 6 (a set cover of visibility faces, `planning.placement`); a fleet in service
wants fewer moves than a new placement. This module looks for the cheapest pair of moves.

Method. For every vehicle a, the *lead*, its lead region is V(r_j) ∩ V(H_a): where it sees B_j
and still sees the units only it sees (eq. 3.8), without the relay constraint that made the
single move fail. A few candidate points p_a of that region are taken (the end of the cheapest
path into each of its pieces, each piece's point nearest to every other vehicle, a point
well inside each piece). With a at p_a, the state is checked again (Algorithm 3) and, for
every other vehicle b, the *follower*, its exact feasible region for that state
(`planning.recovery.feasible_region`: every unit still unseen is seen, everything seen stays
seen, the relay network is connected) is computed; a nonempty one gives a pair. The pair
kept is the one whose slower drive is shortest (both drive at once), then the least total.
The result is checked once more with Algorithm 3 before it is returned.

Sound: a returned pair makes the state valid (checked). Not complete: the lead's candidates
are samples of its region, so a pair may exist that is not found. Complexity: for n vehicles
and K candidates per lead, O(n² K) feasible regions and O(n K) motion plans.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Point
from shapely.ops import nearest_points

from planning.errors import BadParameter
from planning.network import NetworkCheck, evaluate_graphs, graph_edges, prepare_state, validate_range
from planning.recovery import VisibilityCache, feasible_region, goal_pieces, region_margin
from planning.shortest_path import MotionPlanner, VisibilityGraphPlanner
from planning.world import World, polygons_of

log = logging.getLogger(__name__)

__all__ = ["PairMove", "PairRepair", "pair_repair"]


@dataclass(frozen=True, eq=False)
class PairMove:
    """One of the two moves: `vehicle` (index) drives `path` to `goal` (cost `motion_cost`)."""

    vehicle: int
    goal: np.ndarray
    path: np.ndarray
    motion_cost: float


@dataclass(frozen=True, eq=False)
class PairRepair:
    """Result of `pair_repair`: `found`, the lead (sees the unit) and the follower moves, and
    Algorithm 3 on the state with both moved (`final`, valid whenever `found`)."""

    found: bool
    unit: int
    lead: PairMove | None = None
    follower: PairMove | None = None
    vehicles: np.ndarray | None = None
    final: NetworkCheck | None = None
    tried: int = 0

    @property
    def cost(self) -> float:
        """The slower of the two drives (they drive at once); inf when nothing was found."""
        if not self.found:
            return math.inf
        return max(self.lead.motion_cost, self.follower.motion_cost)


def _lead_candidates(world: World, start: np.ndarray, others: np.ndarray, region, planner: MotionPlanner,
                     margin: float, most: int) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """(point, path, cost) candidates for the lead in `region`."""
    out: list[tuple[np.ndarray, np.ndarray, float]] = []
    for piece in goal_pieces(region, margin)[:3]:
        plan = planner(start, piece)
        if plan is not None and len(plan.path):
            out.append((np.asarray(plan.path[-1], float), np.asarray(plan.path, float), float(plan.cost)))
        inner = piece.buffer(-min(1.0, math.sqrt(piece.area) / 10))
        spots = [p for p in (nearest_points(inner if not inner.is_empty else piece, Point(o))[0] for o in others)]
        spots.append(piece.representative_point())
        for spot in spots:
            pt = np.array([spot.x, spot.y], float)
            if not piece.covers(spot) or not world.contains(pt[None])[0]:
                continue
            near = piece.intersection(spot.buffer(max(margin * 10, 0.05)))
            parts = polygons_of(near)
            if not parts:
                continue
            plan = planner(start, max(parts, key=lambda g: g.area))
            if plan is not None and len(plan.path):
                out.append((np.asarray(plan.path[-1], float), np.asarray(plan.path, float), float(plan.cost)))
        if len(out) >= most:
            break
    return out[:most]


def pair_repair(world: World, vehicles, units, unit: int, *, sight_range: float | None = None,
                planner: MotionPlanner | None = None, candidates: int = 8) -> PairRepair:
    """The cheapest pair of moves found that brings unit index `unit` back into sight with the
    state valid (see the module docstring).

    Parameters
    ----------
    world : World
    vehicles, units : (n, 2), (m, 2) positions
    unit : index of the lost unit
    sight_range : line-of-sight range cap, None for unlimited
    planner : motion cost and path into a region (default `VisibilityGraphPlanner(world)`)
    candidates : lead points tried per lead vehicle

    Returns
    -------
    PairRepair (found False when no pair was found, or the unit is not lost)

    Raises
    ------
    BadParameter
        `unit` not an index of `units`, fewer than two vehicles, `candidates` < 1.
    SightlinkError
        Positions outside free space, a bad range.
    """
    q, r = prepare_state(world, vehicles, units)
    if not 0 <= int(unit) < len(r):
        raise BadParameter("unit", unit, f"an index of the {len(r)} units")
    if len(q) < 2:
        raise BadParameter("vehicles", len(q), "at least two vehicles")
    if candidates < 1:
        raise BadParameter("candidates", candidates, "at least 1")
    j = int(unit)
    rng = validate_range(sight_range)
    planner = planner or VisibilityGraphPlanner(world)
    vis = VisibilityCache(world, rng)
    margin = region_margin(world)
    check = evaluate_graphs(*graph_edges(world, q, r, rng))
    if j not in check.disconnected_units:
        return PairRepair(False, j)
    best: tuple[tuple[float, float], PairMove, PairMove, np.ndarray] | None = None
    tried = 0
    for a in np.arange(len(q)).tolist():
        factors = [vis(r[j])] + [vis(r[h]) for h in check.hard_constrained[a]]
        region = factors[0]
        for f in factors[1:]:
            region = region.intersection(f)
        if region.is_empty:
            continue
        others = np.delete(q, a, axis=0)
        for point, path, cost in _lead_candidates(world, q[a], others, region, planner, margin, candidates):
            if best is not None and cost >= best[0][0]:
                continue  # this lead alone drives longer than the best pair
            moved = q.copy()
            moved[a] = point
            after = evaluate_graphs(*graph_edges(world, moved, r, rng))
            if j in after.disconnected_units:
                continue
            for b in np.arange(len(q)).tolist():
                if b == a:
                    continue
                tried += 1
                fr = feasible_region(world, moved, r, b, after.disconnected_units, sight_range=rng, check=after,
                                     polygons=vis)
                for piece in goal_pieces(fr, margin)[:2]:
                    plan = planner(q[b], piece)
                    if plan is None or not len(plan.path):
                        continue
                    key = (max(cost, plan.cost), cost + plan.cost)
                    if best is None or key < best[0]:
                        lead = PairMove(a, point.copy(), path, cost)
                        follow = PairMove(b, np.asarray(plan.path[-1], float).copy(), np.asarray(plan.path, float),
                                          float(plan.cost))
                        final = moved.copy()
                        final[b] = follow.goal
                        best = (key, lead, follow, final)
    if best is None:
        log.info("unit %d: no pair of moves found (%d followers tried)", j, tried)
        return PairRepair(False, j, tried=tried)
    _, lead, follow, final = best
    done = evaluate_graphs(*graph_edges(world, final, r, rng))
    if not done.valid:  # round-off at a region's edge: say so rather than send two vehicles for nothing
        log.warning("unit %d: the best pair of moves leaves the state invalid; none returned", j)
        return PairRepair(False, j, tried=tried)
    return PairRepair(True, j, lead, follow, final, done, tried)
