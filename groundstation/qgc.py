"""QGroundControl plans (`.plan`, JSON) that a rover can fly: one per vehicle, the world as a fence.

Problem: a ground-station result — a relay chain or tree, a placement and its patrol, a
planned path — must become missions that ArduPilot Rover flies in AUTO. Three things make a
plain list of positions unflyable: every position belongs to a different vehicle; a rover
counts a waypoint reached once within ``WP_RADIUS`` of it, so legs shorter than that are
skipped and a densely sampled path is driven as a few straight cuts across its corners; and
a first waypoint at home makes the vehicle "reach" it at once. So each vehicle gets its own
plan: a collision-free path from where it stands (home) to its position, home not repeated,
thinned so that legs are at least ``WP_RADIUS`` long, with the world as its fence.

Thinning (:func:`thin_path`): the checked path is sampled every ``min(0.25, WP_RADIUS / 8)``
m; from the last kept point the farthest sample is kept such that the chord to it and to
every sample before it (i) is a line of sight in the world (``planning.visibility.visible_pairs``),
(ii) keeps the clearance asked for from every obstacle and the boundary (or the path's own,
where that is less), and (iii) stays within ``WP_RADIUS / 2`` of the checked path. So a
thinned path is as collision-free as the checked one and keeps its shape to within what the
rover's own corner cutting at ``WP_RADIUS`` changes anyway. Legs shorter than ``WP_RADIUS``
remain only where no allowed chord is longer; they are counted and reported. Cost: O(n) LoS batches of O(n) chords each for n samples, O(n² · E) distance tests
against the E world edges in the worst case, a few milliseconds for paths of a few hundred
metres.

Fence: one inclusion polygon (the world's boundary) and one exclusion polygon per obstacle,
as QGroundControl stores them (geoFence version 2) and as the rover daemon uploads the world
(MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION / _EXCLUSION over the mission protocol).

Format: QGroundControl's plan file, version 1: mission items are SimpleItems, each a
MAV_CMD_NAV_WAYPOINT (16) in MAV_FRAME_GLOBAL_RELATIVE_ALT (3) with params [hold, acceptance
radius (0: the vehicle's WP_RADIUS), pass radius, yaw, lat, lon, alt]; a patrol ends with
MAV_CMD_DO_JUMP (177) back to its tour's first leg, repeated for ever (-1); the planned home
position is where the vehicle stands. Vehicle type ground rover, ArduPilot firmware.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import shapely

from planning.errors import SightlinkError
from planning.visibility import visible_pairs
from planning.world import World, inflate

__all__ = ["VehiclePlan", "Thinned", "thin_path", "fence_document", "plan_document", "mission_document",
           "write_plan", "write_plans", "vehicle_plan", "relay_plans", "free_path", "DEFAULT_WP_RADIUS"]

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_DO_JUMP = 177
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_FRAME_MISSION = 2
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_TYPE_GROUND_ROVER = 10

#: ArduPilot Rover's WP_RADIUS as `rover.parm` sets it for SITL, and a common field value (m)
DEFAULT_WP_RADIUS = 3.0
#: clearance kept by the paths planned for relays and placements, where there is room: more
#: than ArduPilot's FENCE_MARGIN (2 m), whose simple avoidance stops a rover that far short of
#: an exclusion polygon ahead (with 0.5 m a simulated rover was stuck at its first corner)
DEFAULT_CLEARANCE = 2.5


@dataclass(frozen=True)
class Thinned:
    """A thinned path (its first point the original's) and how many legs stay under the minimum."""

    points: np.ndarray
    short_legs: int
    clearance: float


@dataclass(frozen=True)
class VehiclePlan:
    """One vehicle's mission in the world's metres: `waypoints` exclude `home`; with `loop_from`
    set, the waypoints from that index on are a patrol tour flown for ever (its last point is
    ``waypoints[loop_from - 1]``, where the tour starts and ends)."""

    name: str
    home: tuple[float, float]
    waypoints: tuple[tuple[float, float], ...]
    loop_from: int | None = None
    short_legs: int = 0


# ------------------------------------------------------------------ thinning


def _dedupe(path: np.ndarray) -> np.ndarray:
    keep = np.r_[True, np.any(np.abs(np.diff(path, axis=0)) > 1e-9, axis=1)]
    return path[keep]


def _densify(path: np.ndarray, step: float) -> np.ndarray:
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        k = max(1, int(math.ceil(float(np.hypot(*(b - a))) / step)))
        out.append(a + (b - a) * (np.arange(1, k + 1) / k)[:, None])
    return np.vstack(out)


def _edges(world: World) -> tuple[np.ndarray, np.ndarray]:
    e = np.asarray(world.edges, float)
    return e[:, 0], e[:, 1]


def _clearances(world: World, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M,) distance from each segment a→b to the nearest ring edge of the world."""
    from planning.motion.validity import segment_distances  # planning.motion's import is heavy

    e0, e1 = _edges(world)
    m, k = len(a), len(e0)
    if m == 0 or k == 0:
        return np.full(m, np.inf)
    d = segment_distances(np.repeat(a, k, 0), np.repeat(b, k, 0), np.tile(e0, (m, 1)), np.tile(e1, (m, 1)))
    return d.reshape(m, k).min(axis=1)


def legs_clear(world: World, a: np.ndarray, b: np.ndarray, clearance: float = 0.0) -> np.ndarray:
    """(M,) True where the segment a→b is a line of sight keeping `clearance` from every edge."""
    a, b = np.asarray(a, float).reshape(-1, 2), np.asarray(b, float).reshape(-1, 2)
    ok = visible_pairs(world, a, b)
    if clearance > 0 and ok.any():
        idx = np.flatnonzero(ok)
        ok[idx] = _clearances(world, a[idx], b[idx]) >= clearance - 1e-9
    return ok


def thin_path(world: World, path: np.ndarray, min_leg: float, clearance: float = 0.0) -> Thinned:
    """The checked `path` (first point = start) with legs of at least `min_leg` where possible.

    A chord replaces a stretch of the path only if it is a line of sight in the world
    (`visible_pairs`), keeps ``min(clearance, the path's own clearance)`` from every edge, and
    stays within ``min_leg / 2`` of the checked path, so the path keeps its shape to within
    what the rover's own corner cutting at WP_RADIUS changes anyway. Raises SightlinkError when
    the path itself is not collision-free (it was not checked).
    """
    if not (math.isfinite(min_leg) and min_leg > 0):
        raise SightlinkError(f"WP_RADIUS must be a finite number > 0, got {min_leg}")
    pts = _dedupe(np.asarray(path, float).reshape(-1, 2))
    if len(pts) < 2:
        return Thinned(pts, 0, float(clearance))
    if not legs_clear(world, pts[:-1], pts[1:]).all():
        raise SightlinkError("the path to export crosses an obstacle or leaves the world")
    keep_c = float(min(clearance, _clearances(world, pts[:-1], pts[1:]).min())) if clearance > 0 else 0.0
    tube = shapely.LineString(pts).buffer(min_leg / 2)
    shapely.prepare(tube)
    dense = _densify(pts, min(0.25, min_leg / 8))
    n = len(dense)
    kept = [0]
    i = 0
    while i < n - 1:
        cand = np.arange(i + 1, n)
        a = np.repeat(dense[i][None], len(cand), 0)
        ok = shapely.covers(tube, shapely.linestrings(np.stack([a, dense[cand]], axis=1)))
        first = int(np.argmin(ok)) if not ok.all() else len(cand)
        cand = cand[:first] if first > 0 else cand[:1]  # only chords inside the tube, prefix-wise
        ok = legs_clear(world, a[: len(cand)], dense[cand], keep_c)
        bad = np.flatnonzero(~ok)
        # the farthest sample with every chord before it clear; the next sample always is
        # (it lies on the checked path), up to rounding
        j = int(cand[-1]) if not len(bad) else int(cand[max(bad[0] - 1, 0)])
        kept.append(j)
        i = j
    out = dense[kept]
    # a short last leg: drop the point before the goal when the chord past it is allowed
    while len(out) > 2 and np.hypot(*(out[-1] - out[-2])) < min_leg and \
            tube.covers(shapely.LineString([out[-3], out[-1]])) and legs_clear(world, out[-3], out[-1], keep_c)[0]:
        out = np.delete(out, -2, axis=0)
    short = int((np.hypot(*np.diff(out, axis=0).T) < min_leg).sum())
    return Thinned(out, short, keep_c)


# ------------------------------------------------------------------ paths for relays and placements


def free_path(world: World, start, goal, clearance: float = DEFAULT_CLEARANCE,
              planners: dict | None = None) -> np.ndarray | None:
    """A shortest collision-free path start → goal (both included), keeping `clearance` where the
    world leaves room (the visibility-graph planner on the inflated world, as
    `planning.dispatch` plans orders), else any clearance; None if the goal is unreachable.
    `planners` caches the two planners between calls for one world."""
    from planning.recovery import VisibilityGraphPlanner, region_margin

    cache = {} if planners is None else planners
    if "plain" not in cache:
        roomy = inflate(world, clearance)
        cache["roomy"] = VisibilityGraphPlanner(roomy) if roomy is not world else None
        cache["plain"] = VisibilityGraphPlanner(world)
    s, g = np.asarray(start, float).reshape(2), np.asarray(goal, float).reshape(2)
    if np.hypot(*(g - s)) <= 1e-9:
        return np.array([s, g])
    target = shapely.Point(g).buffer(max(region_margin(world), 1e-3), quad_segs=2)
    for key in ("roomy", "plain"):
        planner = cache[key]
        found = planner(s, target) if planner is not None else None
        if found is None:
            continue
        path = _dedupe(np.vstack([found.path, g[None]]))
        if legs_clear(world, path[:-1], path[1:]).all():
            return path
    return None


def vehicle_plan(world: World, name: str, path: np.ndarray, wp_radius: float = DEFAULT_WP_RADIUS,
                 clearance: float = 0.0, tour: np.ndarray | None = None) -> VehiclePlan:
    """The plan of a vehicle that drives the checked `path` (``path[0]`` its home), then, if
    given, the closed patrol `tour` (starting and ending at ``path[-1]``) for ever."""
    approach = thin_path(world, path, wp_radius, clearance)
    wps = [tuple(map(float, p)) for p in approach.points[1:]]
    short, loop = approach.short_legs, None
    if tour is not None and len(_dedupe(np.asarray(tour, float))) > 2:
        t = thin_path(world, tour, wp_radius, clearance)
        loop = len(wps)  # the tour's first leg starts at the approach's last point
        if loop == 0:  # the vehicle stands at the tour's start: it flies the tour from home
            wps.append(tuple(map(float, t.points[0])))
            loop = 1
        wps.extend(tuple(map(float, p)) for p in t.points[1:])
        short += t.short_legs
    home = np.asarray(path, float).reshape(-1, 2)[0]
    return VehiclePlan(name, (float(home[0]), float(home[1])), tuple(wps), loop, short)


def relay_plans(world: World, home, relays: np.ndarray, wp_radius: float = DEFAULT_WP_RADIUS,
                clearance: float = DEFAULT_CLEARANCE, prefix: str = "relay") -> list[VehiclePlan]:
    """One plan per relay position, each vehicle starting at `home` (the operator's side):
    ``relay-1`` drives to the first position, and so on."""
    planners: dict = {}
    out = []
    for k, r in enumerate(np.asarray(relays, float).reshape(-1, 2)):
        path = free_path(world, home, r, clearance, planners)
        if path is None:
            raise SightlinkError(f"no collision-free path from ({home[0]:g}, {home[1]:g}) to relay position "
                                 f"{k + 1} at ({r[0]:g}, {r[1]:g})")
        out.append(vehicle_plan(world, f"{prefix}-{k + 1}", path, wp_radius, clearance))
    return out


# ------------------------------------------------------------------ documents


def _triple(p: Sequence[float], alt: float, what: str) -> tuple[float, float, float]:
    if len(p) not in (2, 3):
        raise ValueError(f"{what}: expected (lat, lon) or (lat, lon, alt), got {p!r}")
    lat, lon = float(p[0]), float(p[1])
    a = float(p[2]) if len(p) == 3 else alt
    if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(a)) or not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise ValueError(f"{what}: not a valid position {p!r}")
    return lat, lon, a


def _ring(world: World, poly) -> list[list[float]]:
    xy = np.asarray(poly.exterior.coords, float)[:-1, :2]
    return [[float(lat), float(lon)] for lat, lon in world.to_geo(xy)]


def fence_document(world: World) -> dict:
    """The world as QGroundControl's geoFence: the boundary included, each obstacle excluded."""
    polys = [{"inclusion": True, "polygon": _ring(world, world.boundary), "version": 1}]
    polys += [{"inclusion": False, "polygon": _ring(world, ob), "version": 1} for ob in world.obstacles]
    return {"version": 2, "circles": [], "polygons": polys}


def _waypoint(i: int, lat: float, lon: float, alt: float) -> dict:
    return {"type": "SimpleItem", "autoContinue": True, "command": MAV_CMD_NAV_WAYPOINT, "doJumpId": i + 1,
            "frame": MAV_FRAME_GLOBAL_RELATIVE_ALT, "params": [0, 0, 0, None, lat, lon, alt],
            "AMSLAltAboveTerrain": None, "Altitude": alt, "AltitudeMode": 1}


def mission_document(latlons: Iterable[Sequence[float]], home: Sequence[float], alt: float = 0.0,
                     speed: float = 1.0, fence: dict | None = None, loop_from: int | None = None) -> dict:
    """A plan document: one waypoint per (lat, lon[, alt]), in order; with `loop_from`, a DO_JUMP
    after the last one back to waypoint `loop_from` (0-based), repeated for ever.

    Altitudes are relative to home (0 for a ground rover); ``speed`` (m/s) is the cruise speed.
    """
    items = [_waypoint(i, *_triple(p, alt, f"waypoint {i}")) for i, p in enumerate(latlons)]
    if loop_from is not None:
        if not 0 <= loop_from < len(items):
            raise ValueError(f"loop_from {loop_from} is not a waypoint of {len(items)}")
        # QGroundControl's param1 is the target's doJumpId; with home at sequence 0 it is also
        # the target's sequence number, which ArduPilot's DO_JUMP takes
        items.append({"type": "SimpleItem", "autoContinue": True, "command": MAV_CMD_DO_JUMP,
                      "doJumpId": len(items) + 1, "frame": MAV_FRAME_MISSION,
                      "params": [loop_from + 1, -1, 0, 0, 0, 0, 0]})
    hlat, hlon, halt = _triple(home, alt, "home")
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "sightlink",
        "mission": {
            "version": 2,
            "firmwareType": MAV_AUTOPILOT_ARDUPILOTMEGA,
            "vehicleType": MAV_TYPE_GROUND_ROVER,
            "cruiseSpeed": speed,
            "hoverSpeed": speed,
            "items": items,
            "plannedHomePosition": [hlat, hlon, halt],
        },
        "geoFence": fence if fence is not None else {"version": 2, "circles": [], "polygons": []},
        "rallyPoints": {"version": 2, "points": []},
    }


#: the earlier name of `mission_document`
plan_document = mission_document


def write_plan(path, latlons: Iterable[Sequence[float]], home: Sequence[float], alt: float = 0.0,
               speed: float = 1.0, fence: dict | None = None, loop_from: int | None = None) -> None:
    """Write a QGroundControl `.plan` file; raises OSError when the file cannot be written."""
    doc = mission_document(latlons, home, alt=alt, speed=speed, fence=fence, loop_from=loop_from)
    Path(path).write_text(json.dumps(doc, indent=2) + "\n")


def _file_name(name: str) -> str:
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", name).strip(".") or "vehicle"
    return f"{safe}.plan"


def write_plans(target: str, world: World, plans: Sequence[VehiclePlan], speed: float = 1.0) -> list[str]:
    """Write each vehicle's plan, the world as its fence: into the directory `target` (created)
    as ``NAME.plan``, or to the file `target` when it ends in ``.plan`` and there is one plan.

    Raises SightlinkError (no origin, several plans for one file, a file that cannot be written).
    """
    if world.origin is None:
        raise SightlinkError(f"--qgc-plan needs the world's geographic origin; world '{world.name}' has none")
    if not plans:
        raise SightlinkError("no vehicle has anything to fly: no plan written")
    single = str(target).endswith(".plan")
    if single and len(plans) > 1:
        raise SightlinkError(f"--qgc-plan {target}: {len(plans)} vehicles each need a plan; give a directory")
    fence = fence_document(world)
    alt = float(world.origin.alt)
    written = []
    try:
        if not single:
            Path(target).mkdir(parents=True, exist_ok=True)
        names = [_file_name(p.name) for p in plans]
        if len(set(names)) != len(names):
            raise SightlinkError(f"--qgc-plan: two vehicles share a file name among {', '.join(names)}")
        for plan, fname in zip(plans, names):
            path = Path(target) if single else Path(target) / fname
            latlons = world.to_geo(np.asarray(plan.waypoints, float).reshape(-1, 2))
            home = world.to_geo(np.asarray(plan.home, float).reshape(1, 2))[0]
            write_plan(path, [(float(a), float(b)) for a, b in latlons], (float(home[0]), float(home[1]), alt),
                       speed=speed, fence=fence, loop_from=plan.loop_from)
            written.append(str(path))
    except OSError as exc:
        raise SightlinkError(f"cannot write {exc.filename or target}: {exc.strerror}") from None
    except ValueError as exc:
        raise SightlinkError(f"cannot write {target}: {exc}") from None
    return written


def plans_json(plans: Sequence[VehiclePlan], files: Sequence[str]) -> list[dict]:
    """The `qgc_plans` entries of a command's JSON output."""
    return [{"vehicle": p.name, "file": f, "waypoints": len(p.waypoints), "short_legs": p.short_legs,
             "patrol": p.loop_from is not None} for p, f in zip(plans, files)]


def plans_text(plans: Sequence[VehiclePlan], files: Sequence[str], wp_radius: float) -> str:
    """One line per plan for a command's text output."""
    lines = []
    for p, f in zip(plans, files):
        extra = ", patrol repeated" if p.loop_from is not None else ""
        warn = f"; {p.short_legs} legs shorter than WP_RADIUS {wp_radius:g} m" if p.short_legs else ""
        n = len(p.waypoints)
        lines.append(f"QGroundControl plan for {p.name}: {f} ({n} waypoint{'s' if n != 1 else ''}{extra}{warn})")
    return "\n".join(lines)
