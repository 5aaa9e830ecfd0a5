"""Simulated plans: no two bodies ever overlap (checked by shapely at every Δt), velocity tuning,
A* coordination and the event models' work accounting."""

import math
import tomllib
from importlib.resources import files

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st
from shapely import affinity

from planning.safety.bodies import Shape
from planning.safety.coordination import Request, Site, Track, coordinate, velocity_tuning
from planning.safety.plans import make_plans
from planning.safety.scenario import parse_scenario
from planning.safety.simulate import Caches, simulate_plan


def scenario(name):
    with open(str(files("planning.safety") / "data" / f"{name}.toml"), "rb") as fh:
        return parse_scenario(tomllib.load(fh))


def footprint(shape: Shape, pose) -> shapely.Geometry:
    """Built here from shapely primitives, independently of planning.safety.bodies."""
    x, y, yaw = pose
    if shape.width == 0:
        return shapely.Point(x, y).buffer(shape.length, quad_segs=32)
    box = shapely.box(-shape.length / 2, -shape.width / 2, shape.length / 2, shape.width / 2)
    return affinity.translate(affinity.rotate(box, yaw, origin=(0, 0), use_radians=True), x, y)


def assert_no_overlap(result, scen):
    assert result.feasible, result.reason
    for q in result.queue_results:
        tracks = q.tracks
        names = sorted(tracks)
        for step in range(q.steps):
            here = [(n, tracks[n]) for n in names if not np.isnan(tracks[n][3][step, 0])]
            geoms = [(n, role, footprint(shape, poses[step]), shape) for n, (role, _, shape, poses) in here]
            for i in range(len(geoms)):
                for j in range(i + 1, len(geoms)):
                    assert not geoms[i][2].intersects(geoms[j][2]), (step, geoms[i][0], geoms[j][0])
            for n, role, g, shape in geoms:
                if role == "equipment" and shape.width == 0:
                    continue  # a crane's hook works in the air, above buildings
                for ob in q.obstacles:
                    assert g.intersection(ob).area < 1e-6, (step, n)


def test_no_overlap_depot_with_doubled_equipment():
    sc = scenario("depot")
    plan = next(make_plans(sc.graph))
    r = simulate_plan(sc, plan, "resources", Caches(), keep_tracks=True)
    assert_no_overlap(r, sc)
    assert r.units == 6


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["original", "resources"])
def test_no_overlap_two_buildings(kind):
    sc = scenario("two_buildings")
    caches = Caches()
    for plan in list(make_plans(sc.graph))[:3]:  # two parallel partitions and a three-queue one
        assert_no_overlap(simulate_plan(sc, plan, kind, caches, keep_tracks=True), sc)


def test_work_is_done_in_whole_cycles():
    sc = scenario("two_buildings")
    plan = next(make_plans(sc.graph))
    r = simulate_plan(sc, plan, "resources", Caches())
    for q in r.queue_results:
        for a in q.activities:
            act = sc.activity(a)
            cap = act.equipment[0].capacity
            dumps = sum(1 for _, body, ev in q.events if body.startswith(a + ".") and ev == "D")
            assert dumps == math.ceil(act.amount / cap)
    # with twice the equipment the plan is done sooner
    r1 = simulate_plan(sc, plan, "original", Caches())
    assert r.duration < r1.duration


# ------------------------------------------------------------------ velocity tuning
TRUCK = Shape(6.0, 2.5)
WORKER = Shape(0.3)


def crossing_site(delay: int, truck_x: float, speed: float):
    """A truck crossing the worker's line x in [0, 30], y = 0 at x = truck_x, north to south."""
    site = Site(margin=0.2)
    site.add(Track("truck", TRUCK, "equipment", "A"))
    n = int(40 / speed)
    ys = np.linspace(20, -20, n + 1)
    path = np.c_[np.full(n + 1, truck_x), ys, np.full(n + 1, -math.pi / 2)]
    site.commit("truck", 0, [path[0]] * delay + list(path))
    site.leave("truck", delay + n + 1)
    site.add(Track("w", WORKER, "worker", "A"))
    wpath = np.c_[np.linspace(0, 30, 31), np.zeros(31), np.zeros(31)]
    return site, wpath


def collides(site, body, pose, step):
    """The body at ``pose`` overlaps another body at ``step``."""
    me = footprint(site.tracks[body].shape, pose)
    return any(me.intersects(footprint(t.shape, t.pose(step)))
               for t in site.tracks.values() if t.body != body and t.present(step))


def clearances(site, body, path, t0, steps) -> np.ndarray:
    """(steps, N+1) distance from the disc ``body`` at each sample of ``path`` to the nearest
    other body at step t0 + g (inf where none is present), by shapely."""
    r = site.tracks[body].shape.length
    pts = shapely.points(np.asarray(path)[:, :2])
    d = np.full((steps, len(path)), np.inf)
    for t in site.tracks.values():
        for g in range(steps):
            if t.body != body and t.present(t0 + g):
                d[g] = np.minimum(d[g], shapely.distance(pts, footprint(t.shape, t.pose(t0 + g))) - r)
    return d


def earliest_arrival(clear: np.ndarray) -> int | None:
    """Brute force over the path-time plane: the first g at which the last sample can be
    reached, a step being MOVE, STOP, BACK or stepping out (-1, clear of everything)."""
    n = clear.shape[1] - 1
    now = {-1, 0} if clear[0, 0] else {-1}
    for g in range(1, clear.shape[0]):
        if n in now:
            return g - 1
        now = {j for k in now for j in (min(k + 1, n), k, k - 1) if j == -1 or (j >= 0 and clear[g, j])}
    return None


def algorithm10_walk(clear: np.ndarray) -> list[int] | None:
    """The rule of Algorithm 10: MOVE when the next sample is clear at the next step, else STOP;
    None when the worker is caught (neither sample clear)."""
    n = clear.shape[1] - 1
    a = 0 if clear[0, 0] else -1
    idx = [a]
    for g in range(1, clear.shape[0]):
        if a == n:
            return idx
        if a == -1:
            a = 0 if clear[g, 0] else -1
        elif clear[g, a + 1]:
            a += 1
        elif not clear[g, a]:
            return None
        idx.append(a)
    return None


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 40), st.floats(3, 27), st.sampled_from([1.0, 2.0, 4.0]))
@example(delay=16, truck_x=19.5, speed=4.0)  # caught at step 21: the STOP at step 20 is forced by step 21
def test_velocity_tuning_never_walks_into_equipment_nor_waits_needlessly(delay, truck_x, speed):
    site, wpath = crossing_site(delay, truck_x, speed)
    steps = delay + int(40 / speed) + 2 * len(wpath) + 2  # the truck has gone well before the end
    d = clearances(site, "w", wpath, 0, steps)
    assume(np.abs(d - site.margin).min() > 1e-9)  # no sample sits on the margin (a float tie)
    clear = d >= site.margin
    walk = velocity_tuning(site, 0, "w", wpath)
    assert walk.arrival is not None
    w = site.tracks["w"]
    idx = []
    for step in range(w.birth, w.death):
        pose = w.pose(step)
        assert not collides(site, "w", pose, step), step
        idx.append(int(round(pose[0])))
    # no needless waiting: the worker arrives as early as any timing of its path can
    assert walk.arrival == earliest_arrival(clear)
    # while Algorithm 10's rule is never caught it is the walk, so every STOP is forced by the
    # very next step; once caught, a STOP or BACK may be forced by a later step instead
    rule = algorithm10_walk(clear)
    if rule is not None:
        assert [-1] * w.birth + idx == rule, ("not Algorithm 10's walk", rule)
    # and the clear way is walked at full speed
    if all(a == "MOVE" for _, a in walk.policy):
        assert walk.arrival - w.birth == len(wpath) - 1


def test_caught_walk_keeps_the_start_at_t0():
    """The path-time search starts the worker on path[0] at t0, as the walk did: a slab over
    samples 0..9 at step 10 needs the worker at sample 10 by then, so at full speed from t0."""
    site, wpath = crossing_site(16, 19.5, 4.0)  # the truck catches the walk at step 21
    site.add(Track("slab", Shape(2.0, 10.0), "equipment", "A"))
    site.commit("slab", 10, [np.array([4.0, 0.0, math.pi / 2])])
    site.leave("slab", 11)
    clear = clearances(site, "w", wpath, 0, 16 + 10 + 2 * len(wpath) + 2) >= site.margin
    assert algorithm10_walk(clear) is None
    walk = velocity_tuning(site, 0, "w", wpath)
    assert walk.arrival == earliest_arrival(clear) == 34
    assert site.tracks["w"].birth == 0


def test_clear_way_no_wait():
    site = Site()
    site.add(Track("w", WORKER, "worker", "A"))
    wpath = np.c_[np.linspace(0, 30, 31), np.zeros(31), np.zeros(31)]
    walk = velocity_tuning(site, 7, "w", wpath)
    assert walk.stops == 0 and walk.arrival == 7 + 30
    assert walk.policy == ((7, "MOVE"),)


# ------------------------------------------------------------------ coordination space
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.floats(-6, 6), st.integers(10, 30))
def test_astar_coordinates_crossing_trucks(offset, n):
    site = Site(margin=0.2)
    a = np.c_[np.linspace(-20, 20, n + 1), np.zeros(n + 1), np.zeros(n + 1)]
    b = np.c_[np.full(n + 1, offset), np.linspace(-20, 20, n + 1), np.full(n + 1, math.pi / 2)]
    for name in ("a", "b"):
        site.add(Track(name, TRUCK, "equipment", "A"))
    done = coordinate(site, 0, [Request("a", a, True), Request("b", b, True)])
    assert done["a"] is not None and done["b"] is not None
    # both cannot go straight through the crossing at once: one of them yields
    assert max(done.values()) >= n
    end = max(done.values())
    for step in range(end + 1):
        ta, tb = site.tracks["a"], site.tracks["b"]
        if ta.present(step) and tb.present(step):
            assert not footprint(TRUCK, ta.pose(step)).intersects(footprint(TRUCK, tb.pose(step))), step
