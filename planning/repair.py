"""One vehicle's bid to repair a disconnection: its exact goal region and a car-like path into it.

Problem (local recovery, dissertation §3.6 and §3.8.2): after a validity round reports that
unit B_j is seen by no vehicle, every vehicle computes, from the merged fleet state, whether
it alone can bring B_j back into sight without breaking anything that works (Algorithm 5
for one candidate), and at what motion cost. The cheapest vehicle is chosen by an auction
among the rovers (`comms.auction`); this module computes what one rover bids.

Method. The goal region is the exact feasible region of `planning.recovery.feasible_region`
(with the vehicle anywhere in it: B_j is seen, every unit seen now stays seen, and the relay
network is connected), shrunk by `planning.recovery.region_margin` and by the vehicle's
clearance (a disc of that radius must fit there). A vehicle whose every move would leave
some other vehicle or a unit it alone sees without a link has an empty region, and does not
bid. A vehicle stops anywhere within its arrival radius of the path's end, so the region is
shrunk by that radius too (`tolerance`) where it has room: a path to the nearest edge of
the region would otherwise end a stop short of repairing anything. The path is planned by the car-like RRT* of `planning.motion` (Dubins, or Reeds-Shepp
for a vehicle that may reverse) from the vehicle's pose into the whole region: the planner
picks the cheapest piece, where eq. 3.9 keeps the largest, because the bid is the motion
cost. Planning is bounded by an iteration budget and, for a time budget, by the caller's
`stop` condition (the caller owns the clock: this module reads none).

Why in `planning` and not in the rover: it is a pure function of plain values (world, poses,
unit positions) that returns a dataclass, and the ground station and the simulator ask the
same question (what would each rover bid) without a daemon.

Complexity: one `feasible_region` (O(n + |H_i|) visibility polygons intersected) plus one
RRT* run of at most `iterations` iterations, O(k log n) steering and validity work each.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from planning.errors import BadParameter
from planning.network import evaluate_graphs, graph_edges, prepare_state, validate_range
from planning.recovery import feasible_region, goal_pieces, region_margin
from planning.world import World

log = logging.getLogger(__name__)

__all__ = ["RepairBid", "CarPath", "repair_bid", "plan_car_path"]

#: why a vehicle does not bid (`RepairBid.reason`)
REASONS = ("nothing to repair", "no goal region", "no room for the clearance in the goal region",
           "start closer to an obstacle than the clearance", "no path found within the budget")


@dataclass(frozen=True, eq=False)
class CarPath:
    """A car-like path: `poses` (P, 3) x, y, yaw (radians, ENU) sampled along it, `length` metres."""

    found: bool
    poses: np.ndarray
    length: float
    iterations: int


@dataclass(frozen=True, eq=False)
class RepairBid:
    """What `vehicle` offers for repairing `unit` (ids as given).

    `can_help` False carries `reason` (one of `REASONS`) and an infinite `cost`. Otherwise
    `cost` is the path length in metres, `path` its poses (x, y, yaw) from the vehicle's pose
    to `goal` (the path's last position), which lies in `goal_region` (the piece of the
    shrunk region the path ends in); `region` is the exact feasible region before shrinking.
    """

    vehicle: int
    unit: int | None
    can_help: bool
    cost: float
    reason: str = ""
    region: BaseGeometry | None = None
    goal_region: Polygon | None = None
    goal: np.ndarray | None = None
    path: np.ndarray | None = None
    iterations: int = 0


def plan_car_path(world: World, start: np.ndarray, goal: BaseGeometry, *, vehicle: str = "dubins",
                  turning_radius: float = 3.0, clearance: float = 0.0, iterations: int = 2000,
                  stop: Callable[[int], bool] | None = None, seed: int = 0,
                  resolution: float = 0.25) -> CarPath:
    """Shortest car-like path found by RRT* from the pose `start` into the region `goal`.

    The one place that calls `planning.motion.plan_path`, so a change of its result type
    touches only this function. `stop(iterations)` ends planning early (a time budget).
    """
    from planning.motion import GoalRegion, plan_path

    budget = iterations
    if stop is not None:
        # plan_path takes one stop condition: the iteration budget joins the caller's
        def stop_at(i: int, _stop=stop) -> bool:
            return i >= budget or _stop(i)
        result = plan_path(world, np.asarray(start, float), GoalRegion.region(goal), vehicle=vehicle,
                           turning_radius=turning_radius, radius=clearance, method="rrtstar",
                           stop=stop_at, seed=seed, resolution=resolution)
    else:
        result = plan_path(world, np.asarray(start, float), GoalRegion.region(goal), vehicle=vehicle,
                           turning_radius=turning_radius, radius=clearance, method="rrtstar",
                           iterations=budget, seed=seed, resolution=resolution)
    solution = result.solution if hasattr(result, "solution") else result[0]
    if not solution.found:
        return CarPath(False, np.zeros((0, 3)), math.inf, int(solution.iterations))
    return CarPath(True, np.asarray(solution.poses, float), float(solution.length), int(solution.iterations))


def repair_bid(world: World, vehicle_ids: Sequence[int], poses, unit_ids: Sequence[int], units,
               me: int, unit: int | None, *, turning_radius: float, clearance: float = 0.0,
               tolerance: float = 0.0, range: float | None = None, vehicle: str = "dubins", iterations: int = 2000,
               stop: Callable[[int], bool] | None = None, seed: int = 0) -> RepairBid:
    """Vehicle `me`'s bid for bringing unit `unit` back into sight (None: rejoin the relay network).

    Parameters
    ----------
    world : World
    vehicle_ids, poses : the fleet's vehicles, ids and (n, 3) x, y, yaw (radians, ENU)
    unit_ids, units : the units, ids and (m, 2) positions
    me, unit : ids of the bidding vehicle and of the disconnected unit
    turning_radius : metres; clearance : the vehicle's radius, metres
    tolerance : how far from the path's end the vehicle may stop (its arrival radius), metres:
        the path ends at least this deep inside the goal region where the region has room for
        it, so the vehicle repairs wherever within that radius it stops
    range : line-of-sight range cap, None for unlimited
    vehicle : "dubins" (forward only) or "reeds_shepp"
    iterations : RRT* budget; stop : the caller's time budget, `stop(iterations) -> bool`
    seed : of the planner's random generator

    Returns
    -------
    RepairBid

    Raises
    ------
    BadParameter
        Unknown ids, a pose that is not (n, 3) and finite, a bad turning radius or clearance.
    SightlinkError
        A vehicle or unit outside free space, a bad range.
    """
    vids, uids = [int(v) for v in vehicle_ids], [int(u) for u in unit_ids]
    p = np.asarray(poses, dtype=float)
    if p.ndim != 2 or p.shape != (len(vids), 3) or not np.isfinite(p).all():
        raise BadParameter("poses", p.shape, f"({len(vids)}, 3) finite x, y, yaw")
    if len(set(vids)) != len(vids) or len(set(uids)) != len(uids):
        raise BadParameter("vehicle_ids", vids, "unique ids")
    if me not in vids:
        raise BadParameter("me", me, "one of the vehicle ids")
    if unit is not None and unit not in uids:
        raise BadParameter("unit", unit, "one of the unit ids")
    if not (math.isfinite(turning_radius) and turning_radius > 0):
        raise BadParameter("turning_radius", turning_radius, "a finite number > 0")
    if not (math.isfinite(clearance) and clearance >= 0):
        raise BadParameter("clearance", clearance, "a finite number >= 0")
    if not (math.isfinite(tolerance) and tolerance >= 0):
        raise BadParameter("tolerance", tolerance, "a finite number >= 0")
    q, r = prepare_state(world, p[:, :2], units)
    if len(r) != len(uids):
        raise BadParameter("units", len(r), f"{len(uids)} positions, one per unit id")
    rng = validate_range(range)
    i = vids.index(me)
    j = None if unit is None else uids.index(unit)
    check = evaluate_graphs(*graph_edges(world, q, r, rng))

    def no(reason: str, region: BaseGeometry | None = None, used: int = 0) -> RepairBid:
        log.debug("vehicle %d for unit %s: no bid (%s)", me, unit, reason)
        return RepairBid(me, unit, False, math.inf, reason, region, iterations=used)

    if (j is not None and j not in check.disconnected_units) or (j is None and check.relay_connected):
        return no(REASONS[0])
    region = feasible_region(world, q, r, i, () if j is None else (j,), range=rng, check=check)
    pieces = goal_pieces(region, region_margin(world))
    if not pieces:
        return no(REASONS[1], region)
    room = world.free_space.buffer(-clearance) if clearance > 0 else world.free_space
    goal = shapely.union_all([piece.intersection(room) for piece in pieces])
    goal_parts = [g for g in shapely.get_parts(goal) if isinstance(g, Polygon) and g.area > 0]
    if not goal_parts:
        return no(REASONS[2], region)
    if tolerance > 0:
        # a region too thin for the whole radius keeps its exact shape: a stop there may fall
        # short, but it is still the only way this vehicle can help
        deep = [d for g in goal_parts for d in shapely.get_parts(g.buffer(-tolerance))
                if isinstance(d, Polygon) and d.area > 0]
        goal_parts = deep or goal_parts
    goal = shapely.union_all(goal_parts)
    start = p[i]
    if clearance > 0 and shapely.Point(start[:2]).distance(world.free_space.boundary) < clearance:
        return no(REASONS[3], region)
    if goal.covers(shapely.Point(start[:2])):
        here = next(g for g in goal_parts if g.covers(shapely.Point(start[:2])))
        return RepairBid(me, unit, True, 0.0, "", region, here, start[:2].copy(), start[None, :].copy())
    car = plan_car_path(world, start, goal, vehicle=vehicle, turning_radius=turning_radius,
                        clearance=clearance, iterations=iterations, stop=stop, seed=seed)
    if not car.found:
        return no(REASONS[4], region, car.iterations)
    end = shapely.Point(car.poses[-1, :2])
    ending = [g for g in goal_parts if g.covers(end)]
    if not ending:
        # the planner's goal test and shapely disagree only at the region's edge: no bid
        log.warning("vehicle %d: planned path ends outside its goal region; not bidding", me)
        return no(REASONS[4], region, car.iterations)
    return RepairBid(me, unit, True, car.length, "", region, ending[0], car.poses[-1, :2].copy(),
                     car.poses, car.iterations)

