"""Simulation of a plan: Algorithm 7 over its queues, Algorithm 8 on SimPy for each queue.

Event scheduling models (§4.3.3, eq. 4.3-4.5)
    Each activity v has ES^v = (E^v, Z^v, EL^v, f_η, f_z, z_I) (:class:`EventModel`). Its
    state z_v holds the work left (m3) and, per equipment unit, its pose, its current event
    and what it carries. A dump truck cycles E^EX = {L, H, D, R} (load - haul - dump -
    return), a crane E^CP = {L, RO, D} (load - rotate - dump, rotating back empty);
    f_z(L) takes min(capacity, work left) from the activity, f_η(L) = H when something
    was loaded, f_η(D) = R while work is left, and a unit with nothing left to do returns
    the Null event and leaves the site. The event lists EL^v are SimPy's event queue.

The event scheduler (Algorithm 8)
    Each equipment unit and each worker is a SimPy process; SimPy's clock counts steps of
    Δt. A unit's next event is a path (MotionPlanner: :mod:`planning.safety.paths`; a load or
    dump is a path that stands still for its duration); units whose events start at the
    same step are coordinated together by A* in their coordination space (§4.8) against
    everything already committed, and the unit's process sleeps until its event ends.
    Workers (MotionPlannerWorker) walk the shortest path of the Voronoi roadmap
    (Algorithm 9) from their start to their goal, timed by velocity tuning (Algorithm 10);
    when it cannot be walked safely from now on (equipment parked on it), the next shortest
    of the first three is tried, and failing all the worker waits at the start and retries.
    A unit that cannot be scheduled holds its place and tries again a few steps later;
    equipment enters the site at its first place when that place is clear. The queue fails
    when it is not done within t_th (``max_time``).

Obstacles during a queue are those present after the activities finished before it
(Definition 4.4.2) plus the bases of the queue's cranes.

Complexity: per queue, O(events · A*) where an A* over m bodies with N samples each costs
O(N^m · 2^m) at worst and O(N · 2^m) when nobody is in the way; scores O(|T| · cells · bodies).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace

import numpy as np
import shapely
import simpy

from planning.errors import SightlinkError
from planning.safety import bodies as B
from planning.safety.coordination import Request, Site, Track, Walk, coordinate, velocity_tuning
from planning.safety.paths import hook_arc, polyline_poses, resample, roadmap, shortest_worker_path, truck_path, worker_paths
from planning.safety.plans import Plan
from planning.safety.scenario import Activity, Equipment, Scenario, crane_base, site_world, variant
from planning.safety.scores import RiskGrid, cell_risk, risk_grid

__all__ = ["ActivityState", "Caches", "EventModel", "PlanResult", "QueueResult", "SimulationError", "UnitState",
           "check_scenario", "simulate_plan", "simulate_queue"]


class SimulationError(SightlinkError):
    """A plan that cannot be carried out (no path, a place built over, t_th passed)."""


# ------------------------------------------------------------------ eq. 4.3-4.5
@dataclass(frozen=True)
class UnitState:
    pose: tuple[float, float, float]
    event: str | None
    load: float = 0.0
    cycles: int = 0


@dataclass(frozen=True)
class ActivityState:
    """z_v: the work left and every unit's state (the time is SimPy's clock)."""

    remaining: float
    units: tuple[UnitState, ...]


@dataclass(frozen=True)
class EventModel:
    """ES^v of one activity (eq. 4.3): the events, z_I, f_z (eq. 4.4) and f_η (eq. 4.5)."""

    activity: Activity
    units: tuple[tuple[str, Equipment], ...]  # (body name, equipment) per unit

    def events(self, k: int) -> tuple[str, ...]:
        return ("L", "H", "D", "R") if self.units[k][1].type == "truck" else ("L", "RO", "D")

    def initial(self) -> ActivityState:
        return ActivityState(self.activity.amount, tuple(UnitState(e.load, "L" if self.activity.amount > 0 else None)
                                                         for _, e in self.units))

    def f_z(self, event: str, z: ActivityState, k: int) -> ActivityState:
        """The state after unit k's ``event`` is over."""
        u, e = z.units[k], self.units[k][1]
        rem = z.remaining
        if event == "L":
            take = min(e.capacity, rem)
            u, rem = replace(u, load=take), rem - take
        elif event in ("H",) or (event == "RO" and u.load > 0):
            u = replace(u, pose=e.dump)
        elif event == "D":
            u = replace(u, load=0.0, cycles=u.cycles + 1)
        elif event in ("R", "RO"):
            u = replace(u, pose=e.load)
        units = z.units[:k] + (u,) + z.units[k + 1:]
        return ActivityState(rem, units)

    def f_eta(self, event: str, z: ActivityState, k: int) -> str | None:
        u, typ = z.units[k], self.units[k][1].type
        if event == "L":
            return None if u.load <= 0 else ("H" if typ == "truck" else "RO")
        if event in ("H", "RO") and u.load > 0:
            return "D"
        if event == "D":
            return ("R" if typ == "truck" else "RO") if z.remaining > 0 else None
        return "L" if z.remaining > 0 else None  # back at the load place


# ------------------------------------------------------------------ results
@dataclass(frozen=True)
class QueueResult:
    activities: tuple[str, ...]
    start_step: int  # within the plan
    steps: int  # t_Q in steps of Δt
    activity_steps: dict[str, int]  # t_v per activity
    r_grid: np.ndarray  # (steps,) eq. 4.9
    pair: np.ndarray  # (steps,) the equipment pair term of eq. 4.10
    heatmap: np.ndarray  # (ny, nx) eq. 4.11 over the queue
    walks: dict[str, Walk]
    events: tuple[tuple[int, str, str], ...]  # (step, body, event) as events begin
    obstacles: tuple  # shapely polygons present (with crane bases)
    tracks: dict[str, tuple[str, str, B.Shape, np.ndarray]] | None = None  # body -> role, activity, shape, (steps, 3)


@dataclass(frozen=True)
class PlanResult:
    plan: str
    variant: str
    order: tuple[str, ...]
    queues: tuple[tuple[str, ...], ...]
    feasible: bool
    reason: str = ""
    duration: float = math.nan  # T, seconds
    cost: float = math.nan  # L, eq. 4.12
    risk: float = math.nan  # r_π, eq. 4.10 (speed variant: with the speed-risk relation)
    risk_simulated: float = math.nan  # r_π of the simulation alone
    mean_risk: float = math.nan  # μ_π
    std_risk: float = math.nan  # σ_π
    units: int = 0  # equipment units in the plan
    queue_results: tuple[QueueResult, ...] = ()
    grid: RiskGrid | None = None

    @property
    def name(self) -> str:
        return self.plan if self.variant == "original" else f"{self.plan}-{self.variant}"

    @property
    def r_series(self) -> np.ndarray:
        """r_grid(t) over the whole plan."""
        return np.concatenate([q.r_grid for q in self.queue_results]) if self.queue_results else np.zeros(0)


@dataclass
class Caches:
    """Memoised pure results shared by the plans evaluated in one call (keyed by all inputs)."""

    worlds: dict = field(default_factory=dict)
    roadmaps: dict = field(default_factory=dict)
    paths: dict = field(default_factory=dict)
    queues: dict = field(default_factory=dict)
    grids: dict = field(default_factory=dict)


# ------------------------------------------------------------------ one queue
def _shifted(e: Equipment, c: int, boundary=None) -> Equipment:
    """Unit c of an equipment entry works beside unit 0: trucks c × (length + 2 m) to the left
    of their places' yaw (a truck length and 2 m apart, so parallel routes stay clear), cranes c × (base size + 2 m) east, so units never share a spot."""
    if c == 0:
        return e
    if e.type == "truck":
        off = c * (e.length + 2.0)

        def mv(p, side):
            return (p[0] - side * off * math.sin(p[2]), p[1] + side * off * math.cos(p[2]), p[2])

        inner = boundary.buffer(-_shape(e).radius) if boundary is not None else None
        for side in (1, -1):  # to the left, or to the right when the left runs off the site
            moved = replace(e, load=mv(e.load, side), dump=mv(e.dump, side))
            if inner is None or all(inner.covers(shapely.Point(q[:2])) for q in (moved.load, moved.dump)):
                break
        return moved
    off = c * (e.base_size + 2.0)

    def mv2(p):
        return None if p is None else (p[0] + off, p[1]) + tuple(p[2:])
    return replace(e, load=mv2(e.load), dump=mv2(e.dump), base=mv2(e.base))


def _bodies(sc: Scenario, act: Activity) -> tuple[tuple[str, Equipment], ...]:
    out = []
    for k, e in enumerate(act.equipment):
        for c in range(e.count):
            out.append((f"{act.name}.{e.type}{k + 1}.{c + 1}", _shifted(e, c, sc.boundary)))
    return tuple(out)


def _shape(e: Equipment) -> B.Shape:
    return B.Shape(e.length, e.width) if e.type == "truck" else B.Shape(e.hook_radius)


def _queue_world(sc: Scenario, finished: frozenset[str], queue, caches: Caches):
    obstacles = sc.obstacles_after(finished)
    bases = tuple((f"crane base of {name}", crane_base(e)) for a in sorted(queue)
                  for name, e in _bodies(sc, sc.activity(a)) if e.type == "crane")
    key = (tuple((o.name, o.polygon.wkb) for o in obstacles), tuple(p.wkb for _, p in bases))
    if key not in caches.worlds:
        caches.worlds[key] = site_world(sc, obstacles, bases)
    return caches.worlds[key], key


def _truck_dense(world, wkey, e: Equipment, a, b, caches: Caches, what: str) -> np.ndarray:
    key = (wkey, a, b, e.turning_radius, _shape(e).radius)
    if key not in caches.paths:
        try:
            caches.paths[key] = truck_path(world, a, b, e.turning_radius, _shape(e).radius)
        except SightlinkError as exc:
            raise SimulationError(f"{what}: {exc}") from None
    return caches.paths[key]


def simulate_queue(sc: Scenario, queue: tuple[str, ...], finished: frozenset[str], caches: Caches,
                   keep_tracks: bool = False) -> QueueResult:
    """Algorithm 8 for one queue Q_t, from the site's state after ``finished``."""
    p = sc.safety
    dt = p.dt
    world, wkey = _queue_world(sc, finished, queue, caches)
    free = world.free_space
    site = Site(p.margin)
    env = simpy.Environment()
    max_steps = math.ceil(p.max_time / dt)
    max_hold = math.ceil(min(p.max_time, 600.0) / dt)
    events: list[tuple[int, str, str]] = []
    act_end: dict[str, int] = {a: 0 for a in queue}
    walks: dict[str, Walk] = {}
    errors: list[str] = []
    pending: list[tuple[Request, simpy.Event]] = []

    def flush():
        yield env.timeout(0)
        batch = list(pending)
        pending.clear()
        done = coordinate(site, int(env.now), [r for r, _ in batch], max_steps=max_steps)
        for r, ev in batch:
            ev.succeed(done[r.body])

    def schedule(req: Request):
        if not pending:
            env.process(flush())
        ev = env.event()
        pending.append((req, ev))
        return ev

    models = {a: EventModel(sc.activity(a), _bodies(sc, sc.activity(a))) for a in queue}
    state = {a: m.initial() for a, m in models.items()}

    def motion(a: str, k: int, ev: str) -> np.ndarray:
        """MotionPlanner (Algorithm 8 line 10): unit k's path for ``ev``."""
        name, e = models[a].units[k]
        u = state[a].units[k]
        step = e.speed * dt
        what = f"activity {a!r} {e.type}"
        for place, label in ((e.load, "load"), (e.dump, "dump")):
            if e.type == "truck" and not shapely.covers(free, shapely.Point(place[:2])):
                raise SimulationError(f"{what}: {label} place ({place[0]:g}, {place[1]:g}) is built over in this plan")
        if ev in ("L", "D"):
            n = math.ceil((e.load_time if ev == "L" else e.dump_time) / dt - 1e-9)
            return np.repeat(np.asarray(u.pose, float)[None], n + 1, axis=0)
        if e.type == "truck":
            a_, b_ = (e.load, e.dump) if ev == "H" else (e.dump, e.load)
            return resample(_truck_dense(world, wkey, e, a_, b_, caches, what), step)
        to_dump = u.load > 0
        a_, b_ = (e.load, e.dump) if to_dump else (e.dump, e.load)
        return hook_arc(e.base, a_, b_, step)

    def unit(a: str, k: int):
        name, e = models[a].units[k]
        m = models[a]
        ev = state[a].units[k].event
        entering = True
        hold = 1
        try:
            while ev is not None:
                path = motion(a, k, ev)
                events.append((int(env.now), name, ev))
                held = 0
                while True:
                    end = yield schedule(Request(name, path, entering))
                    if end is not None:
                        break
                    yield env.timeout(hold)  # hold the place, then try again
                    held += hold
                    hold = min(2 * hold, 8)
                    if held > max_hold:
                        raise SimulationError(f"{name} waits more than {max_hold * dt:g} s to {ev} (deadlock)")
                hold, entering = 1, False
                yield env.timeout(end - env.now)
                state[a] = m.f_z(ev, state[a], k)
                ev = m.f_eta(ev, state[a], k)
        except SightlinkError as exc:
            errors.append(str(exc))
            return
        site.leave(name, int(env.now) + 1)
        act_end[a] = max(act_end[a], int(env.now) + 1)

    def worker(w):
        yield env.timeout(math.ceil(w.depart / dt - 1e-9))
        try:
            rm = _roadmap(world, wkey, w.radius + p.margin, caches)
            paths = [polyline_poses(pts, w.speed * dt)
                     for pts in itertools.islice(worker_paths(rm, w.start, w.goal, f"worker {w.name!r}"), 3)]
        except SightlinkError as exc:
            errors.append(str(exc))
            return
        held = 0
        while True:
            # the shortest path that can be walked safely now; else wait at the start and retry
            for path in paths:
                walk = velocity_tuning(site, int(env.now), w.name, path, max_steps=max_steps)
                if walk.arrival is not None:
                    break
            if walk.arrival is not None:
                break
            yield env.timeout(5)
            held += 5
            if held > max_hold:
                errors.append(f"worker {w.name!r} finds no safe way to its goal for {max_hold * dt:g} s")
                return
        walks[w.name] = walk
        events.append((int(env.now), w.name, "WALK"))
        yield env.timeout(walk.arrival + 1 - env.now)

    procs = []
    for a in sorted(queue):
        for k, (name, e) in enumerate(models[a].units):
            site.add(Track(name, _shape(e), "equipment", a))
            procs.append(env.process(unit(a, k)))
    for w in sc.workers:
        if w.activity in queue:
            site.add(Track(w.name, B.Shape(w.radius), "worker", w.activity))
            procs.append(env.process(worker(w)))
    env.run(until=env.any_of([env.all_of(procs), env.timeout(max_steps)]))
    if errors:
        raise SimulationError(errors[0])
    if not all(pr.triggered for pr in procs):
        raise SimulationError(f"queue {'+'.join(queue)} is not done within max_time {p.max_time:g} s")
    steps = max(1, int(env.now))
    grid = _grid(sc, world, wkey, caches)
    eq = [t for t in site.tracks.values() if t.role == "equipment"]
    r_grid, pair, heat = _risk(grid, eq, steps, p.alpha, p.beta)
    tracks = None
    if keep_tracks:
        tracks = {t.body: (t.role, t.activity, t.shape, t.array(steps)) for t in site.tracks.values()}
    obstacles = tuple(world.obstacles)
    return QueueResult(tuple(queue), 0, steps, act_end, r_grid, pair, heat, walks, tuple(events), obstacles, tracks)


def _roadmap(world, wkey, clearance: float, caches: Caches):
    key = (wkey, round(clearance, 6))
    if key not in caches.roadmaps:
        caches.roadmaps[key] = roadmap(world, clearance)
    return caches.roadmaps[key]


def _grid(sc: Scenario, world, wkey, caches: Caches) -> RiskGrid:
    key = (wkey, sc.safety.grid)
    if key not in caches.grids:
        x0, y0, x1, y1 = sc.boundary.bounds
        caches.grids[key] = risk_grid((x0, y0, x1, y1), sc.safety.grid, lambda pts: ~world.contains(pts))
    return caches.grids[key]


def _risk(grid: RiskGrid, tracks: list[Track], steps: int, alpha: float, beta: float):
    """r_grid(t) (eq. 4.9), the pair term of eq. 4.10 and the queue's heatmap (eq. 4.11)."""
    C = len(grid.centres)
    poses = [t.array(steps) for t in tracks]
    r_grid = np.zeros(steps)
    heat = np.zeros(C)
    chunk = max(1, 2_000_000 // max(1, C * max(1, len(tracks))))
    for s0 in range(0, steps, chunk):
        s1 = min(steps, s0 + chunk)
        n = s1 - s0
        d = np.full((n, C, len(tracks)), np.inf)
        for j, (t, ps) in enumerate(zip(tracks, poses)):
            here = ~np.isnan(ps[s0:s1, 0])
            if here.any():
                d[np.flatnonzero(here), :, j] = B.distances(t.shape, ps[s0:s1][here], grid.centres).T
        for i in range(n):
            r = cell_risk(d[i], alpha, beta, grid.blocked)
            r_grid[s0 + i] = r.mean()
            heat += r
    pair = np.zeros(steps)
    geoms = []
    for t, ps in zip(tracks, poses):
        g = np.full(steps, None, object)
        here = ~np.isnan(ps[:, 0])
        if here.any():
            g[here] = B.polygons(t.shape, ps[here])
        geoms.append((g, here))
    for i in range(len(tracks)):
        for j in range(i + 1, len(tracks)):
            both = geoms[i][1] & geoms[j][1]
            if both.any():
                dd = shapely.distance(geoms[i][0][both], geoms[j][0][both]).astype(float)
                pair[both] += 1.0 / np.maximum(dd, beta)
    return r_grid, pair, (heat / steps).reshape(grid.shape)


# ------------------------------------------------------------------ a whole plan
def _day(steps: float, sc: Scenario) -> float:
    return steps * sc.safety.dt / (3600.0 * sc.costs.hours_per_day)


def simulate_plan(sc: Scenario, plan: Plan, kind: str = "original", caches: Caches | None = None,
                  keep_tracks: bool = False, base_units: int | None = None) -> PlanResult:
    """Algorithm 7 with Algorithm 8 per queue; the plan's T, L (eq. 4.12) and risks (eq. 4.10)."""
    caches = caches if caches is not None else Caches()
    vs = variant(sc, kind)
    units = sum(e.count for a in vs.activities for e in a.equipment)
    base = units if base_units is None else base_units
    finished: frozenset[str] = frozenset()
    results = []
    t = 0
    try:
        for q in plan.queues:
            key = (kind, finished, tuple(sorted(q)), keep_tracks)
            if key not in caches.queues:
                caches.queues[key] = simulate_queue(vs, tuple(sorted(q)), finished, caches, keep_tracks)
            qr = replace(caches.queues[key], start_step=t)
            results.append(qr)
            t += qr.steps
            finished = finished | frozenset(q)
    except SimulationError as exc:
        return PlanResult(plan.name, kind, plan.order, plan.queues, False, str(exc), units=units)
    l_f = vs.costs.fixed_per_day + vs.costs.extra_fixed_per_unit_day * max(0, units - base)
    cost = 0.0
    for qr in results:
        for a in qr.activities:
            act = vs.activity(a)
            cost += sum(e.rental_per_day * e.count for e in act.equipment) * _day(qr.activity_steps[a], vs)
        cost += l_f * _day(qr.steps, vs)
    series = np.concatenate([qr.r_grid for qr in results])
    pair = np.concatenate([qr.pair for qr in results])
    risk = float((series + pair).mean())
    world, wkey = _queue_world(vs, frozenset(), (), caches)
    return PlanResult(plan.name, kind, plan.order, plan.queues, True, "", t * vs.safety.dt, cost, risk, risk,
                      float(series.mean()), float(series.std()), units, tuple(results), _grid(vs, world, wkey, caches))


def check_scenario(sc: Scenario, caches: Caches | None = None) -> None:
    """Reachability in the site as it starts: every worker's goal, every truck's dump place.

    Raises SightlinkError naming the worker or the activity.
    """
    caches = caches if caches is not None else Caches()
    for a in sc.activities:
        world, wkey = _queue_world(sc, frozenset(), (a.name,), caches)
        for k, e in enumerate(a.equipment):
            if e.type == "truck":
                what = f"activity {a.name!r} equipment {k + 1} (truck)"
                ok = world.contains(np.array([e.load[:2], e.dump[:2]]))
                if not ok.all():
                    place = "load" if not ok[0] else "dump"
                    raise SightlinkError(f"{what}: {place} place lies in an obstacle or a crane base")
                _truck_dense(world, wkey, e, e.load, e.dump, caches, what)
        for w in sc.workers:
            if w.activity == a.name:
                rm = _roadmap(world, wkey, w.radius + sc.safety.margin, caches)
                shortest_worker_path(rm, w.start, w.goal, f"worker {w.name!r}")
