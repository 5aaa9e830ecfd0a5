"""A construction scenario: site, obstacles over time, activities, equipment, workers, costs.

:func:`parse_scenario` turns the plain mapping of a scenario file (TOML; README's
"Construction safety" section documents every key) into frozen dataclasses and checks it:
a cycle in the activity graph, a place inside an obstacle or outside the site, an unknown
parent or a non-positive speed each give one :class:`~planning.errors.SightlinkError` that
names the item. Reading the file is the caller's business (planning reads no files).

Obstacles change over time (§4.3.2, Definition 4.4.2): an obstacle may be built by an
activity (``created_by``: present once that activity is finished) and removed by another
(``removed_by``), so the obstacles during a queue depend on the activities finished before
it, which is why different plans have different risks (Proposition 4.4.3).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import shapely
from shapely.geometry import Polygon

from planning.errors import SightlinkError
from planning.safety.plans import ActivityGraph
from planning.world import World

__all__ = ["Activity", "Costs", "Equipment", "Obstacle", "SafetyParams", "Scenario", "VariantParams",
           "Worker", "parse_scenario"]

EQUIPMENT_TYPES = ("truck", "crane")


@dataclass(frozen=True)
class Obstacle:
    name: str
    polygon: Polygon
    created_by: str | None = None
    removed_by: str | None = None
    moved: Polygon | None = None  # where the "space" variant puts it


@dataclass(frozen=True)
class Equipment:
    """``count`` identical units of one type working for an activity."""

    type: str  # truck | crane
    count: int
    speed: float  # m/s (truck: driving; crane: the hook along its arc)
    capacity: float  # work per cycle (m3)
    load_time: float  # s
    dump_time: float  # s
    rental_per_day: float
    load: tuple[float, float, float]  # x, y, yaw (rad); the crane's hook ignores the yaw
    dump: tuple[float, float, float]
    length: float = 8.0  # truck footprint (m)
    width: float = 2.5
    turning_radius: float = 6.0
    base: tuple[float, float] | None = None  # crane
    base_size: float = 4.0
    hook_radius: float = 1.5
    moved_load: tuple[float, float, float] | None = None
    moved_dump: tuple[float, float, float] | None = None
    moved_base: tuple[float, float] | None = None


@dataclass(frozen=True)
class Activity:
    name: str
    parents: tuple[str, ...]
    amount: float  # work to do (m3 of soil, concrete, ...)
    equipment: tuple[Equipment, ...]
    kind: str = ""


@dataclass(frozen=True)
class Worker:
    name: str
    activity: str
    start: tuple[float, float]
    goal: tuple[float, float]
    speed: float = 1.2
    radius: float = 0.3
    depart: float = 0.0  # s after the activity's queue starts


@dataclass(frozen=True)
class Costs:
    fixed_per_day: float = 100.0  # l_F
    hours_per_day: float = 8.0  # working hours that make one day of simulated time
    extra_fixed_per_unit_day: float = 0.0  # l_F grows by this per equipment unit added by a variant


@dataclass(frozen=True)
class SafetyParams:
    alpha: float = 1.0
    beta: float = 1.0
    grid: float = 2.0  # cell side, m
    dt: float = 1.0  # Δt, s
    max_time: float = 36_000.0  # t_th per queue, s
    margin: float = 0.2  # extra clearance between bodies in the coordinator, m
    d: float = 2.0  # the norm of eq. 4.16


@dataclass(frozen=True)
class VariantParams:
    resource_factor: int = 2  # "resources": every activity's equipment count times this
    speed_factor: float = 1.5  # "speed": every equipment speed times this
    xi: float = 0.01  # ξ of the speed-risk relation
    speed_steps: int = 4  # points of the speed-risk curve (Fig. 4.12(d))


@dataclass(frozen=True)
class Scenario:
    name: str
    boundary: Polygon
    obstacles: tuple[Obstacle, ...]
    activities: tuple[Activity, ...]
    workers: tuple[Worker, ...]
    costs: Costs
    safety: SafetyParams
    variants: VariantParams
    description: str = ""

    @property
    def graph(self) -> ActivityGraph:
        return ActivityGraph(tuple(a.name for a in self.activities), tuple(a.parents for a in self.activities))

    def activity(self, name: str) -> Activity:
        return next(a for a in self.activities if a.name == name)

    def obstacles_after(self, finished: frozenset[str]) -> tuple[Obstacle, ...]:
        """Static obstacles present once the activities ``finished`` are done (Def. 4.4.2)."""
        return tuple(o for o in self.obstacles
                     if (o.created_by is None or o.created_by in finished)
                     and not (o.removed_by is not None and o.removed_by in finished))

    def has_moves(self) -> bool:
        return any(o.moved is not None for o in self.obstacles) or any(
            e.moved_load or e.moved_dump or e.moved_base for a in self.activities for e in a.equipment)


# ------------------------------------------------------------------ parsing
def _num(v: Any, what: str, lo: float | None = None, strict: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise SightlinkError(f"{what} must be a finite number, got {v!r}")
    v = float(v)
    if lo is not None and (v <= lo if strict else v < lo):
        raise SightlinkError(f"{what} must be {'>' if strict else '>='} {lo:g}, got {v:g}")
    return v


def _point(v: Any, what: str) -> tuple[float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise SightlinkError(f"{what} must be [x, y], got {v!r}")
    return (_num(v[0], what), _num(v[1], what))


def _polygon(v: Any, what: str) -> Polygon:
    if not isinstance(v, (list, tuple)) or len(v) < 3:
        raise SightlinkError(f"{what} must be a list of at least three [x, y] points")
    poly = Polygon([_point(p, what) for p in v])
    if not poly.is_valid or poly.area <= 0:
        raise SightlinkError(f"{what} is not a valid polygon ({shapely.is_valid_reason(poly)})")
    return poly


def _table(v: Any, what: str) -> Mapping:
    if v is None:
        return {}
    if not isinstance(v, Mapping):
        raise SightlinkError(f"{what} must be a table")
    return v


def _only(t: Mapping, keys: set[str], what: str) -> None:
    extra = sorted(set(t) - keys)
    if extra:
        raise SightlinkError(f"{what}: unknown key {extra[0]!r}")


def _pose(t: Mapping, key: str, what: str) -> tuple[float, float, float] | None:
    if key not in t:
        return None
    x, y = _point(t[key], f"{what} {key}")
    return (x, y, math.radians(_num(t.get(f"{key}_yaw_deg", 0.0), f"{what} {key}_yaw_deg")))


_EQ_KEYS = {"type", "count", "speed", "capacity", "load_time", "dump_time", "rental_per_day", "load", "dump",
            "load_yaw_deg", "dump_yaw_deg", "length", "width", "turning_radius", "base", "base_size", "hook_radius",
            "moved_load", "moved_dump", "moved_load_yaw_deg", "moved_dump_yaw_deg", "moved_base"}


def _equipment(t: Mapping, what: str) -> Equipment:
    _only(t, _EQ_KEYS, what)
    typ = t.get("type")
    if typ not in EQUIPMENT_TYPES:
        raise SightlinkError(f"{what}: type must be one of {', '.join(EQUIPMENT_TYPES)}, got {typ!r}")
    count = t.get("count", 1)
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise SightlinkError(f"{what}: count must be a whole number >= 1, got {count!r}")
    for k in ("load", "dump"):
        if k not in t:
            raise SightlinkError(f"{what}: {k} place missing")
    kw: dict[str, Any] = dict(
        type=typ, count=count, speed=_num(t.get("speed", 3.0), f"{what} speed", 0, True),
        capacity=_num(t.get("capacity", 10.0), f"{what} capacity", 0, True),
        load_time=_num(t.get("load_time", 30.0), f"{what} load_time", 0),
        dump_time=_num(t.get("dump_time", 20.0), f"{what} dump_time", 0),
        rental_per_day=_num(t.get("rental_per_day", 50.0 if typ == "truck" else 100.0), f"{what} rental_per_day", 0),
        load=_pose(t, "load", what), dump=_pose(t, "dump", what),
        moved_load=_pose(t, "moved_load", what), moved_dump=_pose(t, "moved_dump", what),
    )
    for k in ("length", "width", "turning_radius", "base_size", "hook_radius"):
        if k in t:
            kw[k] = _num(t[k], f"{what} {k}", 0, True)
    if typ == "crane":
        if "base" not in t:
            raise SightlinkError(f"{what}: a crane needs its base [x, y]")
        kw["base"] = _point(t["base"], f"{what} base")
        if "moved_base" in t:
            kw["moved_base"] = _point(t["moved_base"], f"{what} moved_base")
    return Equipment(**kw)


def parse_scenario(data: Mapping, name: str = "scenario") -> Scenario:
    """A checked :class:`Scenario` from a scenario file's mapping."""
    data = _table(data, "scenario")
    _only(data, {"name", "description", "site", "obstacles", "activities", "workers", "costs", "safety", "variants"},
          "scenario")
    site = _table(data.get("site"), "[site]")
    _only(site, {"boundary"}, "[site]")
    if "boundary" not in site:
        raise SightlinkError("[site]: boundary missing")
    boundary = _polygon(site["boundary"], "[site] boundary")

    obstacles = []
    for i, t in enumerate(data.get("obstacles", []) or []):
        t = _table(t, f"obstacle {i + 1}")
        label = f"obstacle {t.get('name', i + 1)!r}"
        _only(t, {"name", "polygon", "created_by", "removed_by", "moved_polygon"}, label)
        poly = _polygon(t.get("polygon"), f"{label} polygon")
        moved = _polygon(t["moved_polygon"], f"{label} moved_polygon") if "moved_polygon" in t else None
        for p, w in ((poly, "polygon"), (moved, "moved_polygon")):
            if p is not None and not boundary.covers(p):
                raise SightlinkError(f"{label}: {w} lies (partly) outside the site boundary")
        obstacles.append(Obstacle(str(t.get("name", f"obstacle{i + 1}")), poly, t.get("created_by") or None,
                                  t.get("removed_by") or None, moved))
    onames = [o.name for o in obstacles]
    if len(set(onames)) != len(onames):
        raise SightlinkError(f"obstacle {next(n for n in onames if onames.count(n) > 1)!r} is defined twice")

    activities = []
    for i, t in enumerate(data.get("activities", []) or []):
        t = _table(t, f"activity {i + 1}")
        if "name" not in t:
            raise SightlinkError(f"activity {i + 1}: name missing")
        label = f"activity {t['name']!r}"
        _only(t, {"name", "parents", "amount", "equipment", "kind"}, label)
        parents = t.get("parents", [])
        if not isinstance(parents, list) or not all(isinstance(p, str) for p in parents):
            raise SightlinkError(f"{label}: parents must be a list of activity names")
        eqs = t.get("equipment") or []
        if not eqs:
            raise SightlinkError(f"{label}: no equipment")
        equipment = tuple(_equipment(_table(e, f"{label} equipment {k + 1}"), f"{label} equipment {k + 1}")
                          for k, e in enumerate(eqs))
        activities.append(Activity(str(t["name"]), tuple(parents), _num(t.get("amount", 0.0), f"{label} amount", 0),
                                   equipment, str(t.get("kind", ""))))
    if not activities:
        raise SightlinkError("scenario has no activities")
    names = {a.name for a in activities}
    for o in obstacles:
        for k in ("created_by", "removed_by"):
            v = getattr(o, k)
            if v is not None and v not in names:
                raise SightlinkError(f"obstacle {o.name!r}: {k} names no activity ({v!r})")

    workers = []
    for i, t in enumerate(data.get("workers", []) or []):
        t = _table(t, f"worker {i + 1}")
        label = f"worker {t.get('name', i + 1)!r}"
        _only(t, {"name", "activity", "start", "goal", "speed", "radius", "depart"}, label)
        if t.get("activity") not in names:
            raise SightlinkError(f"{label}: activity must name an activity, got {t.get('activity')!r}")
        workers.append(Worker(str(t.get("name", f"worker{i + 1}")), t["activity"], _point(t.get("start"), f"{label} start"),
                              _point(t.get("goal"), f"{label} goal"), _num(t.get("speed", 1.2), f"{label} speed", 0, True),
                              _num(t.get("radius", 0.3), f"{label} radius", 0, True),
                              _num(t.get("depart", 0.0), f"{label} depart", 0)))

    def section(key, cls, ints=()):
        t = _table(data.get(key), f"[{key}]")
        fields = cls.__dataclass_fields__
        _only(t, set(fields), f"[{key}]")
        kw = {}
        for k, v in t.items():
            if k in ints:
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise SightlinkError(f"[{key}] {k} must be a whole number >= 1, got {v!r}")
                kw[k] = v
            else:
                kw[k] = _num(v, f"[{key}] {k}", 0)
        return cls(**kw)

    costs = section("costs", Costs)
    safety = section("safety", SafetyParams)
    for k in ("grid", "dt", "max_time", "beta"):
        if getattr(safety, k) <= 0:
            raise SightlinkError(f"[safety] {k} must be > 0")
    if costs.hours_per_day <= 0:
        raise SightlinkError("[costs] hours_per_day must be > 0")
    variants = section("variants", VariantParams, ints=("resource_factor", "speed_steps"))
    sc = Scenario(str(data.get("name", name)), boundary, tuple(obstacles), tuple(activities), tuple(workers),
                  costs, safety, variants, str(data.get("description", "")))
    sc.graph  # raises on cycles and unknown parents
    check_places(sc)
    return sc


def site_world(sc: Scenario, obstacles, extra: tuple[tuple[str, Polygon], ...] = ()) -> World:
    """The World of the site with the given obstacles (and extra named ones, e.g. crane bases)."""
    polys = [o.polygon for o in obstacles] + [p for _, p in extra]
    labels = [f"obstacle {o.name!r}" for o in obstacles] + [n for n, _ in extra]
    return World.from_polygons(sc.boundary, polys, labels=labels, name=sc.name)


def crane_base(e: Equipment) -> Polygon:
    h = e.base_size / 2
    return shapely.box(e.base[0] - h, e.base[1] - h, e.base[0] + h, e.base[1] + h)


def check_places(sc: Scenario) -> None:
    """Every place in the site and out of the obstacles present when the scenario starts."""
    initial = [o for o in sc.obstacles if o.created_by is None]
    for a in sc.activities:
        for k, e in enumerate(a.equipment):
            what = f"activity {a.name!r} equipment {k + 1} ({e.type})"
            places = [("load", e.load), ("dump", e.dump)] + ([("base", e.base)] if e.base else [])
            for key, p in places:
                pt = shapely.Point(p[0], p[1])
                if not sc.boundary.covers(pt):
                    raise SightlinkError(f"{what}: {key} place ({p[0]:g}, {p[1]:g}) is outside the site")
                if e.type == "crane" and key != "base":
                    continue  # a hook loads and dumps in the air, above buildings
                for o in initial:
                    if o.polygon.intersects(pt):
                        raise SightlinkError(f"{what}: {key} place ({p[0]:g}, {p[1]:g}) lies inside obstacle {o.name!r}")
    for w in sc.workers:
        for key, p in (("start", w.start), ("goal", w.goal)):
            pt = shapely.Point(p)
            if not sc.boundary.covers(pt):
                raise SightlinkError(f"worker {w.name!r}: {key} ({p[0]:g}, {p[1]:g}) is outside the site")
            for o in initial:
                if o.polygon.intersects(pt):
                    raise SightlinkError(f"worker {w.name!r}: {key} ({p[0]:g}, {p[1]:g}) lies inside obstacle {o.name!r}")


def variant(sc: Scenario, kind: str) -> Scenario:
    """The scenario of a sensitivity variant (§4.11.5): original, resources, space or speed."""
    v = sc.variants
    if kind == "original":
        return sc
    if kind == "resources":
        acts = tuple(replace(a, equipment=tuple(replace(e, count=e.count * v.resource_factor) for e in a.equipment))
                     for a in sc.activities)
        return replace(sc, activities=acts)
    if kind == "speed":
        acts = tuple(replace(a, equipment=tuple(replace(e, speed=e.speed * v.speed_factor) for e in a.equipment))
                     for a in sc.activities)
        return replace(sc, activities=acts)
    if kind == "space":
        obs = tuple(replace(o, polygon=o.moved, moved=None) if o.moved is not None else o for o in sc.obstacles)
        acts = tuple(replace(a, equipment=tuple(replace(e, load=e.moved_load or e.load, dump=e.moved_dump or e.dump,
                                                         base=e.moved_base or e.base) for e in a.equipment))
                     for a in sc.activities)
        return replace(sc, obstacles=obs, activities=acts)
    raise SightlinkError(f"unknown variant {kind!r} (original, resources, space, speed)")
