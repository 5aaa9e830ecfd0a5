"""Simulated plans: no two bodies ever overlap (checked by shapely at every Δt), velocity tuning,
A* coordination and the event models' work accounting."""

import math
import tomllib
from importlib.resources import files

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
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


def collides(site, body, pose, step, gap=0.0):
    """The body at ``pose`` overlaps (or comes within ``gap`` of) another body at ``step``."""
    me = footprint(site.tracks[body].shape, pose)
    for t in site.tracks.values():
        if t.body != body and t.present(step):
            other = footprint(t.shape, t.pose(step))
            if me.intersects(other) or (gap > 0 and me.distance(other) < gap):
                return True
    return False


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 40), st.floats(3, 27), st.sampled_from([1.0, 2.0, 4.0]))
def test_velocity_tuning_never_walks_into_equipment_nor_waits_needlessly(delay, truck_x, speed):
    site, wpath = crossing_site(delay, truck_x, speed)
    walk = velocity_tuning(site, 0, "w", wpath)
    assert walk.arrival is not None
    w = site.tracks["w"]
    idx = []
    for step in range(w.birth, w.death):
        pose = w.pose(step)
        assert not collides(site, "w", pose, step), step
        idx.append(int(round(pose[0])))
    # every STOP is forced: moving on at that step would have come within the margin of the truck
    for k in range(1, len(idx)):
        if idx[k] == idx[k - 1]:
            step = w.birth + k
            assert collides(site, "w", wpath[idx[k - 1] + 1], step, gap=site.margin + 1e-6), ("needless stop", step)
    # and the clear way is walked at full speed
    if all(a == "MOVE" for _, a in walk.policy):
        assert walk.arrival - w.birth == len(wpath) - 1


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
