"""From units nobody can reach and the vehicles' positions to one order per vehicle (Algorithm 6).

Problem: the fleet's own recovery (Algorithm 5, one move) has failed, so the ground station
re-places the whole fleet. Given the world, the vehicles in service with their positions
and the units with theirs, compute a placement with Algorithm 6 (`planning.placement.place`,
§3.7 of the dissertation: regions by set cover, one vehicle per region, a patrol when there
are fewer vehicles than regions or the placed vehicles do not form one relay network), then
decide which real vehicle takes which placement point, and the path each one drives.

Assignment: `place` numbers its vehicles 0..k-1 abstractly; the real vehicles are matched to
its k goal points (the patrol's first point included) so that the total motion cost is
least — a linear assignment problem, solved by scipy's `linear_sum_assignment` (the
Jonker–Volgenant shortest augmenting path method, O(n³)). Vehicles left over (more vehicles
than points) keep station. Costs are the lengths of shortest collision-free paths for a
disc of radius `clearance` (the visibility-graph planner of `planning.recovery` on the world
inflated by `clearance`, `planning.world.inflate`), so no path grazes an obstacle and the
float32 waypoints on the wire stay in free space. A pair without such a path costs infinity
and is never chosen while a finite assignment exists.

Every order is checked as the rover checks it (each waypoint, rounded to float32, in free
space; each leg a line of sight, the first from the vehicle) before it is returned: an order
that would be refused is reported, never sent.

Complexity: `place` (see its module) + n·k planner queries + O(max(n, k)³) assignment.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import shapely
from scipy.optimize import linear_sum_assignment

from planning.errors import SightlinkError
from planning.placement import Placement, place
from planning.recovery import VisibilityGraphPlanner, region_margin
from planning.visibility import visible_pairs
from planning.world import World, inflate

log = logging.getLogger(__name__)

__all__ = ["VehicleOrder", "Dispatch", "assign", "dispatch", "path_is_clear"]


@dataclass(frozen=True)
class VehicleOrder:
    """Vehicle `vehicle` drives `waypoints` (its position excluded) to `goal`; `patrol`: it
    then follows the patrol tour, whose points are the tail of `waypoints`."""

    vehicle: int
    goal: tuple[float, float]
    waypoints: tuple[tuple[float, float], ...]
    cost: float
    patrol: bool = False


@dataclass(frozen=True)
class Dispatch:
    """Result of `dispatch`.

    `orders` per moving vehicle; `idle` the vehicles that keep station (more vehicles than
    placement points, or already at their point); `unreachable` the vehicles whose point no
    collision-free path reaches; `unsafe` the orders that failed the rover's check (not in
    `orders`); `case`, `regions`, `components` summarise the placement (`Placement.case`, the
    number of regions, the relay components of the placed vehicles by vehicle id).
    """

    orders: tuple[VehicleOrder, ...]
    idle: tuple[int, ...]
    unreachable: tuple[int, ...]
    unsafe: tuple[int, ...]
    case: str
    regions: int
    covers: tuple[tuple[int, ...], ...]
    components: tuple[tuple[int, ...], ...]
    total_cost: float
    placement: Placement


def assign(cost: np.ndarray) -> tuple[np.ndarray, float]:
    """Rows (vehicles) matched to columns (points), every column once, least total cost.

    `cost` is (n, k) with n >= k, entries >= 0 or +inf (no path). Returns `match` of length
    k (`match[j]` the row for column j, -1 when only an infinite pair was left) and the total
    cost of the finite pairs. Infinite pairs are priced above any sum of finite ones, so the
    least number of infinite pairs is used first and the total is least among those.
    """
    c = np.asarray(cost, dtype=float)
    if c.ndim != 2 or c.shape[0] < c.shape[1]:
        raise SightlinkError(f"assign needs an (n, k) cost matrix with n >= k, got shape {c.shape}")
    if np.isnan(c).any() or (c < 0).any():
        raise SightlinkError("assign: costs must be numbers >= 0 or +inf")
    k = c.shape[1]
    if k == 0:
        return np.zeros(0, int), 0.0
    finite = np.isfinite(c)
    big = (c[finite].sum() + 1.0) * (k + 1) if finite.any() else 1.0
    rows, cols = linear_sum_assignment(np.where(finite, c, big))
    match = np.full(k, -1, int)
    total = 0.0
    for r, j in zip(rows.tolist(), cols.tolist()):
        if finite[r, j]:
            match[j] = r
            total += float(c[r, j])
    return match, total


def path_is_clear(world: World, start, waypoints) -> bool:
    """The rover's check of an order: waypoints (as float32, as the wire carries them) in
    free space, every leg from `start` on a line of sight."""
    pts = np.asarray(waypoints, dtype=np.float32).astype(float).reshape(-1, 2)
    if len(pts) == 0 or not np.isfinite(pts).all() or not world.contains(pts).all():
        return False
    starts = np.vstack([np.asarray(start, float).reshape(1, 2), pts[:-1]])
    return bool(np.all(visible_pairs(world, starts, pts)))


def dispatch(world: World, vehicles: Mapping[int, tuple[float, float]],
             units: Mapping[int, tuple[float, float]], *, sight_range: float | None = None,
             clearance: float = 0.5, arrived_m: float = 0.5, max_waypoints: int = 765) -> Dispatch:
    """Algorithm 6 for `units`, then one order per vehicle of `vehicles` (id -> position).

    Parameters
    ----------
    world : World
    vehicles : mapping id -> (x, y), at least one; positions in free space
    units : mapping id -> (x, y), at least one; positions in free space
    sight_range : float, optional  line-of-sight range cap
    clearance : float              radius kept from obstacles and the boundary by every path, >= 0
    arrived_m : float              a vehicle this close to its point gets no order
    max_waypoints : int            an order with more waypoints is cut (a patrol tour), >= 1

    Raises
    ------
    SightlinkError
        No vehicles or units, a position outside free space, a bad range or clearance.
    """
    if not vehicles:
        raise SightlinkError("dispatch needs at least one vehicle with a position")
    if not units:
        raise SightlinkError("dispatch needs at least one unit with a position")
    if not (np.isfinite(arrived_m) and arrived_m >= 0) or int(max_waypoints) < 1:
        raise SightlinkError("arrived_m must be >= 0 and max_waypoints >= 1")
    ids = sorted(vehicles)
    unit_ids = sorted(units)
    q = np.asarray([vehicles[v] for v in ids], dtype=float).reshape(-1, 2)
    r = np.asarray([units[u] for u in unit_ids], dtype=float).reshape(-1, 2)
    roomy = inflate(world, clearance)
    planner = VisibilityGraphPlanner(roomy)
    plain = VisibilityGraphPlanner(world)  # for a start or goal inside the clearance band
    result = place(world, r, len(ids), sight_range=sight_range, planner=planner)

    goals = [np.asarray(a.goal, float) for a in result.assignments]
    tails: list[np.ndarray] = []
    for a in result.assignments:
        tail = result.patrol.path if a.patrol and result.patrol is not None else None
        tails.append(np.zeros((0, 2)) if tail is None else np.asarray(tail, float)[1:])
    margin = max(region_margin(world), 1e-3)
    targets = [shapely.Point(g).buffer(margin, quad_segs=2) for g in goals]

    paths: dict[tuple[int, int], np.ndarray] = {}
    cost = np.full((len(ids), len(goals)), np.inf)
    for i, _ in enumerate(ids):
        for j, target in enumerate(targets):
            found = planner(q[i], target) if roomy is not world else None
            if found is None or not path_is_clear(world, q[i], found.path[1:] if len(found.path) > 1 else goals[j][None]):
                found = plain(q[i], target)
            if found is not None:
                path = np.vstack([found.path[1:], goals[j][None]]) if len(found.path) > 1 else goals[j][None]
                paths[i, j] = path
                cost[i, j] = float(np.hypot(*np.diff(np.vstack([q[i][None], path]), axis=0).T).sum())
    match, total = assign(cost)

    orders: list[VehicleOrder] = []
    unreachable: list[int] = []
    unsafe: list[int] = []
    taken: set[int] = set()
    for j, i in enumerate(match.tolist()):
        if i < 0:
            continue
        taken.add(i)
        patrol = bool(result.assignments[j].patrol)
        path = paths[i, j]
        if np.hypot(*(q[i] - goals[j])) <= arrived_m and not patrol:
            continue  # already there: keeps station
        if patrol and len(tails[j]):
            path = np.vstack([path, tails[j]])
        path = _dedupe(path)[: int(max_waypoints)]
        if not path_is_clear(world, q[i], path):
            unsafe.append(ids[i])
            continue
        orders.append(VehicleOrder(ids[i], (float(goals[j][0]), float(goals[j][1])),
                                   tuple((float(x), float(y)) for x, y in path), float(cost[i, j]), patrol))
    unassigned_points = int((match < 0).sum())
    if unassigned_points:
        # a point no free vehicle reaches: name the vehicles that reach none at all
        unreachable = [v for i, v in enumerate(ids) if i not in taken and not np.isfinite(cost[i]).any()]
    moving = {o.vehicle for o in orders}
    idle = tuple(v for v in ids if v not in moving and v not in unsafe and v not in unreachable)
    comps = tuple(tuple(ids[int(match[v])] for v in comp if match[v] >= 0) for comp in result.components)
    covers = tuple(tuple(unit_ids[u] for u in g.covers) for g in result.regions)
    log.info("dispatch: %d vehicles, %d units, case %s, %d orders, %d idle, total %.1f m",
             len(ids), len(unit_ids), result.case, len(orders), len(idle), total)
    return Dispatch(tuple(orders), idle, tuple(unreachable), tuple(unsafe), result.case, len(result.regions),
                    covers, comps, total, result)


def _dedupe(path: np.ndarray) -> np.ndarray:
    keep = np.concatenate([[True], np.any(np.abs(np.diff(path, axis=0)) > 1e-9, axis=1)])
    return path[keep]
