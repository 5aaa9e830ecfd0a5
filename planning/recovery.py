"""Single-vehicle recovery of a communication-valid state (Algorithm 5).

Problem (Problem 2 of the dissertation, §3.4.2): some units have strayed out of sight of
every vehicle (the disconnected set D, eq. 3.7). Pick one vehicle and a goal region X_G
such that, with that vehicle anywhere in X_G, the disconnected unit is seen again and
nothing that worked before breaks; among the vehicles that can do it, pick the one with the
cheapest motion. Several disconnected units are handled in turn, the state updated after
every move.

Reference: Algorithm 5 and eq. 3.8–3.9 of the dissertation (§3.6). The dissertation drops
every vehicle whose removal disconnects G_A, and builds X_G from one other vehicle k at a
time (V(r_j) ∩ V(q_k) ∩ V(H_i)); both are conservative. Here the region is exact. For
vehicle i and target units T, moving i to p gives a valid state (up to the units of D
outside T, still unseen) iff

    p ∈ ⋂_{u ∈ T ∪ H_i} V(r_u)  ∩  ⋂_{K component of G_A − i} ⋃_{k ∈ K} V(q_k)

where H_i (eq. 3.8) are the units only i sees and V is the visibility polygon (capped by the
range disk when a range is given). The second factor says p must see at least one vehicle
of every component of G_A without i: for a vehicle that is not a cut vertex that is "see
some other vehicle", for a cut vertex it is "see every side", so cut vertices are
candidates too. Units seen by another vehicle stay seen because the others do not move.
Recovery is therefore complete (it reports no single-vehicle move only when the exact
region is empty for every vehicle, up to sets of zero area) and sound (the returned goal
region lies inside the exact region; it is shrunk by a margin of 1e-6 of the world's extent
so that round-off at its edges cannot turn a goal point invalid). With a range, the kernel
draws each range disc as an inscribed 256-gon, so regions lie inside the exact ones by at
most 7.5e-5·R along the circles: still sound, complete up to that sliver.

Units are taken in index order; a unit that an earlier move already brought into sight is
skipped. If G_A itself is split (outside the dissertation's setting), every move must also
rejoin it; when no unit's move can, one move that only rejoins G_A is tried and the failed
units are tried again after it.

As in eq. 3.9 the goal region of a vehicle is the largest piece of its region (or, with
``piece="cheapest"``, the piece cheapest to reach). Motion cost comes from a planner
callable; the default `VisibilityGraphPlanner` gives the exact shortest collision-free path
of a point robot from a point to a polygonal region; a car-like RRT* planner with the same
call signature plugs in.

Complexity: per step O(n) regions, each an intersection of O(n + |H_i|) visibility
polygons (shapely overlay), plus one planner call per vehicle. The planner precomputes the
visibility graph of the W world vertices, O(W²) LoS tests and O(W² log W) all-pairs
Dijkstra; a query costs O(W·K) LoS tests for a region of K edges, usually far fewer thanks
to a lower-bound cut-off.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from planning.errors import SightlinkError
from planning.network import (
    NetworkCheck,
    components_of,
    evaluate_graphs,
    graph_edges,
    prepare_state,
    validate_range,
)
from planning.shortest_path import MotionPlanner, PlannedPath, VisibilityGraphPlanner
from planning.visibility import visibility_polygon
from planning.world import World, polygons_of

log = logging.getLogger(__name__)

__all__ = [
    "CarLikePlanner",
    "Candidate",
    "Move",
    "Recovery",
    "VisibilityCache",
    "feasible_region",
    "goal_pieces",
    "recover",
    "region_margin",
]


# --------------------------------------------------------------------------- planning


class CarLikePlanner:
    """The car-like RRT* of `planning.motion` (Dubins or Reeds-Shepp) as a `MotionPlanner`.

    Slower than the visibility graph and not exact (a sampling planner within an iteration
    budget), but its paths respect the vehicle's turning radius, as the dissertation's
    recovery experiments do (§3.8.2). `start` may carry a heading as a third value.
    """

    def __init__(self, world: World, *, vehicle: str = "dubins", turning_radius: float = 3.0,
                 radius: float = 0.0, iterations: int = 1500, seed: int = 0,
                 heading: float = 0.0) -> None:
        self.world = world
        self.options = dict(vehicle=vehicle, turning_radius=turning_radius, radius=radius,
                            method="rrtstar", iterations=iterations, seed=seed)
        self.heading = heading

    def __call__(self, start: np.ndarray, goal: BaseGeometry) -> PlannedPath | None:
        from planning.motion import GoalRegion, plan_path  # only when this planner is used

        s = np.asarray(start, dtype=float).ravel()
        pose = s[:3] if len(s) >= 3 else np.array([s[0], s[1], self.heading])
        polys = polygons_of(goal)
        if not polys:
            return None
        if shapely.union_all(polys).covers(shapely.Point(pose[:2])):
            return PlannedPath(pose[None, :2].copy(), 0.0)
        region = max(polys, key=lambda p: p.area)
        sol = plan_path(self.world, pose, GoalRegion.region(region), **self.options).solution
        if not sol.found:
            return None
        return PlannedPath(np.asarray(sol.poses, dtype=float)[:, :2], float(sol.length))


# --------------------------------------------------------------------------- regions


class VisibilityCache:
    """Visibility polygons of units and vehicles, recomputed only for what moved."""

    def __init__(self, world: World, sight_range: float | None) -> None:
        self.world = world
        self.sight_range = sight_range
        self._poly: dict[tuple[str, bytes], Polygon] = {}

    def __call__(self, point: np.ndarray) -> Polygon:
        p = np.asarray(point, dtype=float).reshape(2)
        key = ("p", p.tobytes())
        if key not in self._poly:
            self._poly[key] = visibility_polygon(self.world, p, sight_range=self.sight_range)
        return self._poly[key]


def region_margin(world: World) -> float:
    """How far goal regions are shrunk inside the exact region: 1e-6 of the world's extent."""
    minx, miny, maxx, maxy = world.bounds
    return 1e-6 * max(maxx - minx, maxy - miny, 1.0)


def feasible_region(world: World, vehicles: np.ndarray, units: np.ndarray, vehicle: int,
                    targets, *, sight_range: float | None = None, check: NetworkCheck | None = None,
                    polygons: VisibilityCache | None = None) -> BaseGeometry:
    """Exact set of points where `vehicle` may go so that the state becomes valid.

    "Valid" apart from the disconnected units outside `targets`: with the vehicle moved to
    any point of the region, every unit in `targets` is seen, every unit seen now stays seen,
    and G_A is connected (see the module docstring for the formula).

    Returns the polygonal region (possibly empty); parts of zero area are dropped.
    """
    q = np.asarray(vehicles, dtype=float).reshape(-1, 2)
    r = np.asarray(units, dtype=float).reshape(-1, 2)
    rng = validate_range(sight_range)
    if check is None:
        check = evaluate_graphs(*graph_edges(world, q, r, rng))
    vis = polygons or VisibilityCache(world, rng)
    need_units = sorted(set(int(t) for t in targets) | set(check.hard_constrained[vehicle]))
    others = [k for k in np.arange(len(q)).tolist() if k != vehicle]
    sub = check.relay[np.ix_(others, others)]
    factors: list[BaseGeometry] = [vis(r[u]) for u in need_units]
    for comp in components_of(sub):
        factors.append(shapely.union_all([vis(q[others[k]]) for k in comp]))
    if not factors:
        return world.free_space
    factors.sort(key=lambda g: g.area)
    region = factors[0]
    for f in factors[1:]:
        if region.is_empty:
            break
        region = region.intersection(f)
    parts = polygons_of(region)
    return shapely.union_all(parts) if parts else Polygon()


def goal_pieces(region: BaseGeometry, margin: float) -> list[Polygon]:
    """Pieces of `region` shrunk by `margin` (so every point is safely inside), largest first."""
    if region.is_empty:
        return []
    shrunk = region.buffer(-margin, join_style="mitre")
    pieces = [p for p in polygons_of(shrunk) if p.area > margin * margin]
    pieces.sort(key=lambda p: -p.area)
    return pieces


# --------------------------------------------------------------------------- recovery


@dataclass(frozen=True, eq=False)
class Candidate:
    """One vehicle considered for a move: its exact region, goal region and cost."""

    vehicle: int
    region: BaseGeometry
    goal_region: Polygon | None
    motion_cost: float            # inf when the region is empty or unreachable
    path: np.ndarray | None


@dataclass(frozen=True, eq=False)
class Move:
    """One relocation: `vehicle` follows `path` into `goal_region` to serve `unit`.

    `unit` is None for a move that only reconnects the relay network.
    """

    unit: int | None
    vehicle: int
    goal_region: Polygon
    goal: np.ndarray
    path: np.ndarray
    motion_cost: float
    candidates: tuple[Candidate, ...]


@dataclass(frozen=True, eq=False)
class Recovery:
    """Result of `recover`.

    Attributes
    ----------
    recoverable : bool
        The state after all moves is communication-valid.
    moves : tuple[Move, ...]
        The moves in the order they are made (each computed on the state after the previous).
    remaining : tuple[int, ...]
        Disconnected units that no single-vehicle move could reconnect.
    vehicles : numpy.ndarray
        Vehicle positions after the moves.
    initial, final : NetworkCheck
        Algorithm 3 on the state before and after.
    """

    recoverable: bool
    moves: tuple[Move, ...]
    remaining: tuple[int, ...]
    vehicles: np.ndarray
    initial: NetworkCheck
    final: NetworkCheck


def _plan_into(planner: MotionPlanner, start: np.ndarray, piece: Polygon, margin: float
               ) -> PlannedPath | None:
    """The planner's path into `piece`, or None; a path that stops outside the piece (a
    plugged-in planner's tolerance) is accepted only within half the margin, which keeps
    its end inside the exact region."""
    plan = planner(start, piece)
    if plan is None or len(plan.path) == 0:
        return None
    if piece.distance(shapely.Point(plan.path[-1])) > 0.5 * margin:
        log.warning("planner stopped outside the goal region; treating it as unreachable")
        return None
    return plan


def _best_move(world: World, q: np.ndarray, r: np.ndarray, unit: int | None,
               check: NetworkCheck, rng: float | None, planner: MotionPlanner,
               polygons: VisibilityCache, piece: str, margin: float) -> Move | None:
    """The cheapest single move serving `unit` (None: relay only), or None if there is none."""
    targets = () if unit is None else (unit,)
    cands = []
    for i in range(len(q)):
        region = feasible_region(world, q, r, i, targets, sight_range=rng, check=check,
                                 polygons=polygons)
        pieces = goal_pieces(region, margin)
        chosen, plan = None, None
        for p in pieces:
            pl = _plan_into(planner, q[i], p, margin)
            if pl is not None and (plan is None or pl.cost < plan.cost):
                chosen, plan = p, pl
                if piece == "largest":
                    # eq. 3.9 keeps the largest piece; an unreachable one gives way to the next
                    break
        cands.append(Candidate(i, region, chosen, plan.cost if plan else np.inf,
                               plan.path if plan else None))
        log.debug("unit %s: vehicle %d region area %.3g, %d pieces, cost %s", unit, i,
                  region.area, len(pieces), plan.cost if plan else None)
    reachable = [c for c in cands if np.isfinite(c.motion_cost)]
    if not reachable:
        return None
    best = min(reachable, key=lambda c: (c.motion_cost, c.vehicle))
    return Move(unit, best.vehicle, best.goal_region, best.path[-1].copy(), best.path,
                best.motion_cost, tuple(cands))


def recover(world: World, vehicles, units, *, sight_range: float | None = None,
            planner: MotionPlanner | None = None, piece: str = "largest") -> Recovery:
    """Algorithm 5 for every disconnected unit in turn, the state updated after each move.

    Parameters
    ----------
    world : World
    vehicles, units : array-like (n, 2), (m, 2)
    sight_range : float, optional
        Line-of-sight range cap.
    planner : MotionPlanner, optional
        Motion cost and path from a vehicle's position into a goal region; defaults to
        `VisibilityGraphPlanner(world)`.
    piece : {"largest", "cheapest"}
        Which piece of a vehicle's region is its goal region: the largest (eq. 3.9) or the
        one cheapest to reach.

    Returns
    -------
    Recovery

    Raises
    ------
    SightlinkError
        Bad positions (outside free space, not finite), no vehicle, bad range or `piece`.
    """
    if piece not in ("largest", "cheapest"):
        raise SightlinkError(f"piece must be 'largest' or 'cheapest', got {piece!r}")
    q, r = prepare_state(world, vehicles, units)
    q = q.copy()
    rng = validate_range(sight_range)
    planner = planner or VisibilityGraphPlanner(world)
    polygons = VisibilityCache(world, rng)
    margin = region_margin(world)

    def state() -> NetworkCheck:
        return evaluate_graphs(*graph_edges(world, q, r, rng))

    initial = check = state()
    moves: list[Move] = []
    remaining: list[int] = []

    def attempt(unit: int | None) -> bool:
        nonlocal check
        move = _best_move(world, q, r, unit, check, rng, planner, polygons, piece, margin)
        if move is None:
            return False
        q[move.vehicle] = move.goal
        moves.append(move)
        check = state()
        log.info("vehicle %d moves to (%.3f, %.3f) for unit %s, cost %.3f", move.vehicle,
                 move.goal[0], move.goal[1], unit, move.motion_cost)
        return True

    for j in initial.disconnected_units:
        if j in check.disconnected_units and not attempt(j):
            remaining.append(j)
    if not check.relay_connected and attempt(None):
        # with the relay network whole again, units that failed before may now succeed
        retry, remaining = remaining, []
        for j in retry:
            if j in check.disconnected_units and not attempt(j):
                remaining.append(j)
    remaining = [j for j in remaining if j in check.disconnected_units]
    return Recovery(check.valid, tuple(moves), tuple(remaining), q.copy(), initial, check)
