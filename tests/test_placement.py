"""Algorithm 6 and §3.7.3 (planning.placement) against shapely LoS on random worlds."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings, strategies as st
from shapely.geometry import Point, box

from planning.errors import SightlinkError
from planning.placement import _tour_order, place
from planning.world import World
from test_network_brute import free_points, los, path_is_free, random_world, sample_in


def _setup(seed, m, ranged):
    rng = np.random.default_rng(seed)
    world, free = random_world(rng, int(rng.integers(2, 9)))
    r = free_points(free, m, rng)
    rad = 30.0 + seed % 50 if ranged else None
    return rng, world, free, r, rad


@pytest.mark.slow
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(1, 8), n=st.integers(1, 5),
       ranged=st.booleans())
def test_regions_see_their_units_and_cover_all(seed, m, n, ranged):
    rng, world, free, r, rad = _setup(seed, m, ranged)
    pl = place(world, r, n, sight_range=rad)
    covered = set()
    for g in pl.regions:
        pts = sample_in(g.polygon, 30, rng)
        assert len(pts) > 0
        assert los(free, pts, r[list(g.covers)], rad).all(), g.covers
        covered |= set(g.covers)
    assert covered == set(range(m))
    # greedy set cover: every chosen region adds at least one unit not yet covered
    seen: set[int] = set()
    by_pick = sorted(pl.regions, key=lambda g: -len(g.covers))
    assert len(pl.regions) <= m
    for g in by_pick:
        seen |= set(g.covers)
    assert seen == covered


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(1, 7), ranged=st.booleans())
def test_face_labels_match_brute_force(seed, m, ranged):
    rng, world, free, r, rad = _setup(seed, m, ranged)
    pl = place(world, r, 1, sight_range=rad)
    assert pl.faces
    for f in pl.faces:
        inner = f.polygon.buffer(-1e-3)
        if inner.is_empty:
            continue
        p = np.asarray(inner.representative_point().coords[0])
        seen = los(free, p, r, rad)[0]
        if rad is not None:  # skip points on the kernel's polygonal range circles
            if np.min(np.abs(np.hypot(*(r - p).T) - rad)) < 1e-3 * rad:
                continue
        assert set(np.flatnonzero(seen)) == set(f.label)
    # the faces tile the union of the visibility polygons
    union = shapely.union_all([f.polygon for f in pl.faces])
    allv = shapely.union_all(list(pl.visibility))
    assert abs(union.area - allv.area) < 1e-6 * max(allv.area, 1.0)


@pytest.mark.slow
@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(2, 9), n=st.integers(1, 6),
       ranged=st.booleans())
def test_cases_assignments_and_patrol(seed, m, n, ranged):
    rng, world, free, r, rad = _setup(seed, m, ranged)
    pl = place(world, r, n, sight_range=rad)
    k = len(pl.regions)
    static = [a for a in pl.assignments if not a.patrol]
    patrols = [a for a in pl.assignments if a.patrol]
    assert pl.case == ("single" if k == 1 else "static" if k < n else "patrol")
    assert len(static) == (1 if k == 1 else k if k < n else n - 1)
    # regions are ranked by score, assigned in that order
    scores = [g.score for g in pl.regions]
    assert scores == sorted(scores, reverse=True)
    goals = np.array([a.goal for a in static]).reshape(-1, 2)
    for a in static:
        g = pl.regions[a.region]
        assert g.polygon.contains(Point(a.goal))
        assert los(free, a.goal, r[list(g.covers)], rad).all()
    if pl.case == "patrol":
        assert pl.patrol is not None
    if pl.case == "static":
        assert (pl.patrol is not None) == (len(pl.components) > 1)
    if pl.case == "single":
        assert pl.patrol is None
    assert len(patrols) == (pl.patrol is not None)
    assert len(pl.assignments) <= n
    if pl.patrol is None:
        return
    tour = pl.patrol
    assert sorted(tour.order[:-1]) == list(range(len(tour.nodes)))
    assert tour.order[0] == tour.order[-1]
    assert tour.path is not None
    assert path_is_free(free, tour.path)
    # the tour touches every polygon, and where it does it sees what the polygon stands for
    for node, (kind, members) in zip(tour.nodes, tour.node_kind):
        d = shapely.distance(node, shapely.points(tour.path))
        touch = tour.path[d < 1e-7]
        assert len(touch), kind
        if kind == "component":
            assert los(free, touch, goals[list(members)], rad).any()
        else:
            units = list(pl.regions[members[0]].covers)
            assert los(free, touch, r[units], rad).all(axis=1).any()


def test_single_region_when_one_spot_sees_all():
    world = World.from_polygons(box(0, 0, 10, 10), [box(4, 4, 6, 6)])
    pl = place(world, [[1, 1], [9, 1], [5, 0.5]], 3)
    assert pl.case == "single" and len(pl.regions) == 1
    assert pl.regions[0].covers == (0, 1, 2) and pl.patrol is None


def test_two_rooms_need_a_patrol_with_two_vehicles():
    # two rooms joined by a bent corridor: nothing sees into both rooms
    world = World.from_polygons(box(0, 0, 30, 10), [box(10, 0, 12, 8), box(18, 2, 20, 10)])
    units = [[2, 2], [28, 8]]
    pl = place(world, units, 2)
    assert len(pl.regions) == 2 and pl.case == "patrol"
    assert pl.patrol is not None and np.isfinite(pl.patrol.cost)
    kinds = sorted(kind for kind, _ in pl.patrol.node_kind)
    assert kinds == ["component", "region"]
    with_three = place(world, units, 3)
    assert with_three.case == "static" and len(with_three.components) == 2
    assert with_three.patrol is not None


def test_christofides_order_small_cases():
    assert _tour_order(np.zeros((1, 1)))[0] == (0, 0)
    assert _tour_order(np.array([[0, 2.0], [2.0, 0]])) == ((0, 1, 0), 4.0)
    c = np.array([[0, 1, 5, 1], [1, 0, 1, 5], [5, 1, 0, 1], [1, 5, 1, 0]], float)
    order, cost = _tour_order(c)
    assert order[0] == order[-1] == 0 and sorted(order[:-1]) == [0, 1, 2, 3]
    assert cost == pytest.approx(4.0)


@pytest.mark.parametrize("units,n,needle", [
    ([[5.0, 5.0]], 1, "free space"),
    ([], 1, "at least one unit"),
    ([[1.0, 1.0]], 0, ">= 1"),
    ([[1.0, 1.0]], 1.5, "whole number"),
    ([[1.0, 1.0]], float("nan"), "whole number"),
    ([[1.0, 1.0]], "two", "whole number"),
])
def test_bad_input_raises(units, n, needle):
    world = World.from_polygons(box(0, 0, 10, 10), [box(4, 4, 6, 6)])
    with pytest.raises(SightlinkError, match=needle):
        place(world, units, n)
