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
the region would otherwise end a stop short of repairing anything.

The bid's cost, two ways. With `shortest` (a `ShortestPaths`, what the rovers use): the
exact shortest collision-free path of a disc of the clearance's radius from the vehicle's
position into the whole region (`planning.shortest_path.VisibilityGraphPlanner` on the world
inflated by the clearance, its corners bevelled by chords inscribed in the arcs). It is a
deterministic function of the fleet's picture that costs milliseconds, so every rover's bid
is the same at any speed-up and on any load, and it is a lower bound of the length of every
car-like path into the region that keeps the clearance (a car path is one collision-free path
among all; the bevels only let more through). Only the winner plans the path it drives
(`ShortestPaths.legs`): the shortest path in the world inflated, with mitred corners, by the
clearance and the arrival radius, as straight legs. A vehicle that stops anywhere within the
arrival radius of a corner and drives straight on to the next corner stays within that
radius of the planned leg, so it keeps the clearance (ArduPilot Rover steers along
waypoints itself). Without `shortest`: the car-like RRT* of
`planning.motion` (Dubins, or Reeds-Shepp for a vehicle that may reverse) from the vehicle's
pose into the whole region, bounded by an iteration budget and, for a time budget, by the
caller's `stop` condition (the caller owns the clock: this module reads none). Either way the
planner picks the cheapest piece, where eq. 3.9 keeps the largest, because the bid is the
motion cost.

Lookahead (`velocities` with a `Lookahead`): a repair arrives after an auction and a drive, and
units walk meanwhile. The target unit's positions now, on the predicted arrival and `dwell`
after it (`planning.anticipate.walk`), and the hard-constrained units' positions on arrival
and after, all join the targets of the feasible region, so the vehicle arrives where it sees
the unit then, not where it saw it. The arrival is guessed, planned for, and planned once more
from the first path's drive time. Beyond the dissertation, this also answers "nothing to
repair" for a unit whose walk brings it back into the fleet's sight within the window, and
bids for a unit still in sight whose walk leaves it (a proactive move).

Why in `planning` and not in the rover: it is a pure function of plain values (world, poses,
unit positions) that returns a dataclass, and the ground station and the simulator ask the
same question (what would each rover bid) without a daemon.

Complexity: one `feasible_region` (O(n + |H_i|) visibility polygons intersected) plus, with
`shortest`, one point-to-region query of the visibility graph (O(W·K) LoS tests for
W world vertices and a region of K edges; the graphs are built once, O(W²) LoS tests), or one
RRT* run of at most `iterations` iterations, O(k log n) steering and validity work each.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from planning.anticipate import walk
from planning.errors import BadParameter, SightlinkError
from planning.network import evaluate_graphs, graph_edges, prepare_state, validate_range
from planning.recovery import VisibilityCache, feasible_region, goal_pieces, region_margin
from planning.shortest_path import PlannedPath, VisibilityGraphPlanner
from planning.visibility import visible_pairs
from planning.world import World, inflate

log = logging.getLogger(__name__)

__all__ = ["RepairBid", "CarPath", "Lookahead", "ShortestPaths", "repair_bid", "plan_car_path", "poses_along"]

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
    #: seconds the vehicle's hard-constrained units are predicted out of every vehicle's sight
    #: while it drives (counted in `cost`, see `repair_bid`'s `velocities`)
    hard_lost_s: float = 0.0
    #: (k, 2) the corners of the bid's shortest path (the start left out), for a bid planned
    #: with `ShortestPaths`; None for a car-like path (drive `path`)
    waypoints: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class ShortestPaths:
    """The exact shortest-path planners of `repair_bid`'s `shortest`, built once per world,
    clearance and arrival radius (`ShortestPaths.build`).

    `cost`: in the world inflated by `clearance` with inscribed round corners
    (`planning.world.inflate`): its path length is the bid, a lower bound of every path that
    keeps the clearance. `drive`: inflated by `clearance + tolerance` with mitred corners (which
    keep at least that), for the winner's `legs` (None where that leaves no room). `plain`: the
    world itself, for a start within the clearance band.
    """

    world: World
    clearance: float
    tolerance: float
    cost: VisibilityGraphPlanner
    drive: VisibilityGraphPlanner | None
    plain: VisibilityGraphPlanner

    @classmethod
    def build(cls, world: World, clearance: float, tolerance: float = 0.0) -> "ShortestPaths":
        """Planners for a vehicle of radius `clearance` that stops within `tolerance` of a waypoint.
        O(W²) LoS tests for each of the (up to) three visibility graphs of W world vertices."""
        for name, x in (("clearance", clearance), ("tolerance", tolerance)):
            if not (math.isfinite(x) and x >= 0):
                raise BadParameter(name, x, "a finite number >= 0")
        plain = VisibilityGraphPlanner(world)
        cost = VisibilityGraphPlanner(inflate(world, clearance, inscribed=True)) if clearance > 0 else plain
        try:
            drive = VisibilityGraphPlanner(inflate(world, clearance + tolerance)) if tolerance > 0 else cost
        except SightlinkError:  # no room for the larger disc anywhere: drive the cost's legs
            drive = None
        return cls(world, float(clearance), float(tolerance), cost, drive, plain)

    def _ask(self, planner: VisibilityGraphPlanner | None, start: np.ndarray, goal: BaseGeometry
             ) -> PlannedPath | None:
        """`planner`'s path, asked only from a start in its own free space."""
        start = np.asarray(start, float).reshape(2)
        if planner is None or not bool(planner.world.contains(start[None])[0]):
            return None
        return planner(start, goal)

    def lower_bound(self, start: np.ndarray, goal: BaseGeometry) -> PlannedPath | None:
        """The bid's path from the point `start` into `goal` (None: out of reach): in the world
        inflated by the clearance, or in the world itself from a start within the clearance band."""
        return self._ask(self.cost, start, goal) or self._ask(self.plain, start, goal)

    def legs(self, start: np.ndarray, goal: BaseGeometry) -> PlannedPath | None:
        """The path to drive from `start` into `goal`: its legs keep the clearance from wherever
        within the arrival radius of a corner the vehicle stops; else (no room for that) the
        lower bound's path; None when the goal is out of reach."""
        found = self._ask(self.drive, start, goal) if self.drive is not self.cost else None
        return found or self.lower_bound(start, goal)


def poses_along(points: np.ndarray, step: float = 0.5) -> np.ndarray:
    """(P, 3) x, y, yaw sampled at most `step` metres apart along the polyline `points` (k, 2),
    every corner included; yaw (ENU radians) is the heading of the leg a pose lies on."""
    pts = np.asarray(points, float).reshape(-1, 2)
    if len(pts) < 2:
        return np.c_[pts, np.zeros(len(pts))]
    out = []
    for a, b in zip(pts[:-1], pts[1:]):
        d = float(np.hypot(*(b - a)))
        n = max(1, int(math.ceil(d / step)))
        t = np.arange(n)[:, None] / n
        yaw = math.atan2(b[1] - a[1], b[0] - a[0])
        out.append(np.c_[a + t * (b - a), np.full(n, yaw)])
    out.append(np.array([[*pts[-1], out[-1][-1, 2]]]))
    return np.vstack(out)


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


def _seen_by(world: World, q: np.ndarray, points: np.ndarray, rng: float | None) -> np.ndarray:
    """(k,) True where some vehicle of `q` (n, 2) sees the point."""
    pts = np.asarray(points, float).reshape(-1, 2)
    if not len(q) or not len(pts):
        return np.zeros(len(pts), bool)
    a = np.repeat(q, len(pts), axis=0)
    b = np.tile(pts, (len(q), 1))
    return visible_pairs(world, a, b, sight_range=rng).reshape(len(q), len(pts)).any(axis=0)


@dataclass(frozen=True)
class Lookahead:
    """How far ahead a bid looks (seconds of the caller's clock, the one `velocities` and
    `speed` are measured in).

    `latency`: before the drive starts (the auction); `dwell`: how long after arrival the unit
    must still be in sight; `speed`: the vehicle's drive speed (m/s), which turns a path's
    length into its drive time.
    """

    speed: float
    latency: float = 0.0
    dwell: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise BadParameter("speed", self.speed, "a finite number > 0")
        for name in ("latency", "dwell"):
            x = getattr(self, name)
            if not (math.isfinite(x) and x >= 0):
                raise BadParameter(name, x, "a finite number >= 0")


def repair_bid(world: World, vehicle_ids: Sequence[int], poses, unit_ids: Sequence[int], units,
               me: int, unit: int | None, *, turning_radius: float, clearance: float = 0.0,
               tolerance: float = 0.0, sight_range: float | None = None, vehicle: str = "dubins", iterations: int = 2000,
               stop: Callable[[int], bool] | None = None, seed: int = 0,
               velocities=None, lookahead: Lookahead | None = None,
               shortest: ShortestPaths | None = None) -> RepairBid:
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
    sight_range : line-of-sight range cap, None for unlimited
    vehicle : "dubins" (forward only) or "reeds_shepp"
    iterations : RRT* budget; stop : the caller's time budget, `stop(iterations) -> bool`
    seed : of the planner's random generator
    shortest : `ShortestPaths.build(world, clearance, tolerance)`: the bid is then the exact
        shortest collision-free path into the goal region, not a car-like path (see the module
        docstring): `cost` is its length in the world inflated by `clearance`, a lower bound
        of any car path into the region that keeps the clearance and of the path driven;
        `waypoints` are its corners and `path` their poses. Deterministic, and no RRT* runs
        (`iterations`, `stop`, `seed` and `vehicle` are not used). The winner plans the legs
        it drives with `ShortestPaths.legs` into `goal_region`
    velocities : (m, 2) the units' velocities, with `lookahead`: the goal region is built for
        where the units will be (`planning.anticipate.walk`), not where they are: the unit
        in sight from the arrival for `lookahead.dwell`, the units only this vehicle sees
        (H_i, eq. 3.8) in sight on arrival and `dwell` after. There is "nothing to repair"
        when the current fleet will see the unit over the whole lookahead window (it walks
        back by itself), and a unit still in sight may be bid for when it will leave it
        (a move before it is lost). Time this vehicle's hard-constrained units spend out of
        every vehicle's sight while it drives is added to the cost as the distance it would
        drive meanwhile (`RepairBid.hard_lost_s`).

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
    if shortest is not None and (shortest.world is not world or shortest.clearance != clearance
                                 or shortest.tolerance != tolerance):
        raise BadParameter("shortest", (shortest.world.name, shortest.clearance, shortest.tolerance),
                           f"planners built for this world, clearance {clearance:g} and tolerance {tolerance:g}")
    q, r = prepare_state(world, p[:, :2], units)
    if len(r) != len(uids):
        raise BadParameter("units", len(r), f"{len(uids)} positions, one per unit id")
    rng = validate_range(sight_range)
    i = vids.index(me)
    j = None if unit is None else uids.index(unit)
    check = evaluate_graphs(*graph_edges(world, q, r, rng))
    vel = None
    if velocities is not None and lookahead is not None and j is not None:
        vel = np.asarray(velocities, float).reshape(-1, 2)
        if vel.shape != r.shape:
            raise BadParameter("velocities", vel.shape, f"({len(r)}, 2), one per unit")
        vel = np.where(np.isfinite(vel), vel, 0.0)
        horizon = lookahead.latency + lookahead.dwell + 60.0 / lookahead.speed
        moving = [j] + list(check.hard_constrained[i])
        if float(np.hypot(*vel[moving].T).max()) * horizon < 0.5:
            vel = None  # nothing that matters walks far enough to change the answer: as without a lookahead

    def no(reason: str, region: BaseGeometry | None = None, used: int = 0) -> RepairBid:
        log.debug("vehicle %d for unit %s: no bid (%s)", me, unit, reason)
        return RepairBid(me, unit, False, math.inf, reason, region, iterations=used)

    def ahead(k: int, times) -> np.ndarray:
        return walk(world, r[k], vel[k], times)

    if vel is not None:
        look = lookahead
        window = np.linspace(look.latency, look.latency + look.dwell, max(2, int(math.ceil(look.dwell)) + 1))
        if check.relay_connected and _seen_by(world, q, ahead(j, window), rng).all():
            return no(REASONS[0])
    elif (j is not None and j not in check.disconnected_units) or (j is None and check.relay_connected):
        return no(REASONS[0])

    room = world.free_space.buffer(-clearance) if clearance > 0 else world.free_space
    start = p[i]
    if clearance > 0 and shapely.Point(start[:2]).distance(world.free_space.boundary) < clearance:
        return no(REASONS[3])

    def goal_for(region: BaseGeometry) -> list[Polygon]:
        """The parts of the shrunk region a path may end in (empty: no room)."""
        pieces = goal_pieces(region, region_margin(world))
        if not pieces:
            return []
        goal = shapely.union_all([piece.intersection(room) for piece in pieces])
        parts = [g for g in shapely.get_parts(goal) if isinstance(g, Polygon) and g.area > 0]
        if parts and tolerance > 0:
            # a region too thin for the whole radius keeps its exact shape: a stop there may fall
            # short, but it is still the only way this vehicle can help
            deep = [d for g in parts for d in shapely.get_parts(g.buffer(-tolerance))
                    if isinstance(d, Polygon) and d.area > 0]
            parts = deep or parts
        return parts

    polygons = VisibilityCache(world, rng)  # the vehicles' polygons serve every region below

    def region_at(arrival: float | None, dwell: float) -> BaseGeometry:
        """Feasible region for the units where they will be at `arrival` (None: now)."""
        targets = () if j is None else (j,)
        if arrival is None:
            return feasible_region(world, q, r, i, targets, sight_range=rng, check=check, polygons=polygons)
        at = np.array([ahead(k, [arrival])[0] for k in range(len(r))]).reshape(-1, 2)
        # the unit where it is now too: a unit that stops (at a waypoint, a pause) is still seen
        extra = [r[j][None]] + ([ahead(j, [arrival + dwell])] if dwell > 0 else [])
        if dwell > 0:
            extra += [ahead(h, [arrival + dwell]) for h in check.hard_constrained[i]]
        points = np.vstack([at, *extra]) if extra else at
        targets = (j,) + tuple(range(len(r), len(points)))
        return feasible_region(world, q, points, i, targets, sight_range=rng, check=check, polygons=polygons)

    # the levels tried in turn: the unit in sight from now to the dwell's end, then now only
    # (a unit already lost whose walk leads nowhere that can be seen)
    levels: list[tuple[bool, float]] = []
    if vel is not None:
        levels.append((True, lookahead.dwell))
    if vel is None or j in check.disconnected_units:
        levels.append((False, 0.0))
    used = 0
    planned = False  # a planner ran (with `shortest`, `used` stays 0)
    last_region: BaseGeometry | None = None
    best: RepairBid | None = None
    for predicted, dwell in levels:
        if stop is not None and stop(used):
            break  # the caller's time is up: no later level can plan either
        arrival = None
        if predicted:
            # the drive's time from a first guess (half the way straight to the unit: a vehicle
            # needs only to see it), then once more from the path planned for it
            toward = float(np.hypot(*(ahead(j, [lookahead.latency])[0] - start[:2])))
            arrival = lookahead.latency + 0.5 * toward / lookahead.speed
        for attempt in range(2 if predicted else 1):
            region = region_at(arrival, dwell)
            last_region = region
            parts = goal_for(region)
            log.debug("vehicle %d for unit %s: region %s, dwell %.1f, arrival %s: area %.1f, %d parts", me, unit,
                      "ahead" if predicted else "now", dwell, None if arrival is None else round(arrival, 2),
                      region.area, len(parts))
            if not parts:
                break
            # a first plan only sets the arrival time: half the budget
            budget = iterations // 2 if predicted and attempt == 0 else max(iterations // 2, iterations - used)
            if shortest is not None:
                bid = _shortest_into_parts(shortest, start, parts, region, me, unit)
            else:
                bid = _plan_into_parts(world, start, parts, region, me, unit, vehicle, turning_radius, clearance,
                                       max(budget, 1), stop, seed)
            used += bid.iterations
            planned = True
            if not bid.can_help:
                break
            best = bid
            if not predicted:
                break
            drive = lookahead.latency + bid.cost / lookahead.speed
            if abs(drive - arrival) <= max(1.0, 0.25 * lookahead.dwell) or attempt == 1 or \
                    (stop is not None and stop(used)):
                break
            arrival = drive
        if best is not None:
            if predicted:
                best = _with_hard_cost(world, q, r, i, check, best, vel, lookahead, rng)
            return best
    if last_region is not None and not last_region.is_empty and not goal_for(last_region):
        return no(REASONS[2], last_region, used)
    if used or planned or (stop is not None and stop(used) and last_region is not None and not last_region.is_empty):
        return no(REASONS[4], last_region, used)  # the planner ran, or the caller's time ran out first
    return no(REASONS[1], last_region, used)


def _standing_in(goal: BaseGeometry, parts: list[Polygon], start: np.ndarray, region: BaseGeometry, me: int,
                 unit: int | None) -> RepairBid | None:
    """The bid of a vehicle already in its goal region `goal` (the union of `parts`): cost 0,
    no drive; None when it is not."""
    here = shapely.Point(start[:2])
    if not goal.covers(here):
        return None
    piece = next(g for g in parts if g.covers(here))
    return RepairBid(me, unit, True, 0.0, "", region, piece, start[:2].copy(), start[None, :].copy())


def _plan_into_parts(world: World, start: np.ndarray, parts: list[Polygon], region: BaseGeometry, me: int,
                     unit: int | None, vehicle: str, turning_radius: float, clearance: float, iterations: int,
                     stop: Callable[[int], bool] | None, seed: int) -> RepairBid:
    """A bid: the car-like path from `start` into the union of `parts` (the shrunk region)."""
    goal = shapely.union_all(parts)
    there = _standing_in(goal, parts, start, region, me, unit)
    if there is not None:
        return there
    car = plan_car_path(world, start, goal, vehicle=vehicle, turning_radius=turning_radius,
                        clearance=clearance, iterations=iterations, stop=stop, seed=seed)
    if not car.found:
        return RepairBid(me, unit, False, math.inf, REASONS[4], region, iterations=car.iterations)
    end = shapely.Point(car.poses[-1, :2])
    ending = [g for g in parts if g.covers(end)]
    if not ending:
        # the planner's goal test and shapely disagree only at the region's edge: no bid
        log.warning("vehicle %d: planned path ends outside its goal region; not bidding", me)
        return RepairBid(me, unit, False, math.inf, REASONS[4], region, iterations=car.iterations)
    return RepairBid(me, unit, True, car.length, "", region, ending[0], car.poses[-1, :2].copy(),
                     car.poses, car.iterations)


def _shortest_into_parts(shortest: ShortestPaths, start: np.ndarray, parts: list[Polygon], region: BaseGeometry,
                         me: int, unit: int | None) -> RepairBid:
    """A bid: the exact shortest path from `start` into the union of `parts` (`ShortestPaths.lower_bound`)."""
    goal = shapely.union_all(parts)
    there = _standing_in(goal, parts, start, region, me, unit)
    if there is not None:
        return replace(there, waypoints=np.zeros((0, 2)))  # nothing to drive
    low = shortest.lower_bound(start[:2], goal)
    if low is None:
        return RepairBid(me, unit, False, math.inf, REASONS[4], region)
    end = low.path[-1]
    # the path ends on the region's edge: the piece nearest its end is the one it enters
    piece = min(parts, key=lambda g: g.distance(shapely.Point(end)))
    poses = poses_along(low.path)
    poses[0, 2] = start[2]  # the vehicle's own heading where it stands
    return RepairBid(me, unit, True, float(low.cost), "", region, piece, end.copy(), poses,
                     waypoints=np.asarray(low.path[1:], float).copy())


def _with_hard_cost(world: World, q: np.ndarray, r: np.ndarray, i: int, check, bid: RepairBid,
                    vel: np.ndarray, look: Lookahead, rng: float | None) -> RepairBid:
    """`bid` with the time its hard-constrained units spend out of every vehicle's sight during
    the drive (the others stay put, the units walk on) added to its cost as distance."""
    hard = check.hard_constrained[i]
    if not hard or bid.path is None or len(bid.path) < 2:
        return bid
    xy = bid.path[:, :2]
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    # one sample a metre or so along the drive is enough to tell seconds of loss
    idx = np.unique(np.searchsorted(arc, np.linspace(0.0, arc[-1], max(2, int(arc[-1]) + 1))))
    idx = idx[idx < len(xy)]
    times = look.latency + arc[idx] / look.speed
    others = np.delete(q, i, axis=0)
    lost = np.zeros(len(idx), bool)
    for h in hard:
        pts = walk(world, r[h], vel[h], times)
        mine = visible_pairs(world, xy[idx], pts, sight_range=rng)
        lost |= ~mine & ~_seen_by(world, others, pts, rng)
    dt = np.diff(times, append=times[-1])
    lost_s = float(np.sum(dt[lost]))
    if lost_s <= 0:
        return bid
    return replace(bid, cost=bid.cost + look.speed * lost_s, hard_lost_s=lost_s)
