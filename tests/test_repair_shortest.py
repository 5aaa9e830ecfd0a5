"""Bids from exact shortest paths (planning.repair.ShortestPaths, `repair_bid(..., shortest=)`).

References: a networkx visibility graph over the vertices of a configuration space built here
with shapely alone and densely sampled goal-outline points (an upper bound of the exact
point-to-region length), shapely distances for the clearance, and the car-like RRT* bid of
the same state (its length is never below the shortest path's).
"""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest
import shapely
from hypothesis import assume, given, settings, strategies as st
from shapely.geometry import LineString, Point, box

from planning.errors import BadParameter
from planning.network import check_network
from planning.repair import ShortestPaths, poses_along, repair_bid
from test_anticipate import assert_seen_through_the_dwell
from test_network_brute import free_points, los, path_is_free, path_length, random_world, strayed_state


def _cspace(free, clearance: float):
    """The free space of a disc of radius `clearance`, corners bevelled by one chord a right
    angle (what `ShortestPaths.cost` plans in), from shapely's own buffer."""
    shrunk = free.buffer(-clearance, quad_segs=1)
    return max(getattr(shrunk, "geoms", [shrunk]), key=lambda g: g.area)


def _reference_length(space, start, goal) -> float:
    """Visibility graph over start, the space's vertices and goal-outline samples (0.25 m)."""
    if goal.covers(Point(start)):
        return 0.0
    rings = [space.exterior, *space.interiors]
    verts = np.unique(np.vstack([np.asarray(r.coords)[:-1] for r in rings]), axis=0)
    ring = goal.exterior
    samples = np.array([ring.interpolate(t).coords[0] for t in np.arange(0, ring.length, 0.25)])
    nodes = np.vstack([np.asarray(start, float)[None], verts, samples])
    vis = los(space, nodes, nodes)
    d = np.hypot(*(nodes[:, None, :] - nodes[None, :, :]).transpose(2, 0, 1))
    g = nx.Graph()
    g.add_weighted_edges_from((a, b, d[a, b]) for a, b in zip(*np.nonzero(np.triu(vis, 1))))
    lengths = nx.single_source_dijkstra_path_length(g, 0)
    return min(lengths.get(k, math.inf) for k in range(1 + len(verts), len(nodes)))


@pytest.mark.slow
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), clearance=st.sampled_from([0.0, 0.5, 1.5]))
def test_the_bid_path_is_the_shortest_for_the_clearance_against_a_sampled_visibility_graph(seed, clearance):
    rng = np.random.default_rng(seed)
    world, free = random_world(rng, int(rng.integers(1, 4)))
    space = _cspace(free, clearance) if clearance else free
    s = free_points(space, 1, rng, clearance=0.05)[0]
    c = free_points(space, 1, rng, clearance=0.05)[0]
    goal = box(*(c - rng.uniform(2, 8)), *(c + rng.uniform(2, 8))).intersection(space)
    goal = max(getattr(goal, "geoms", [goal]), key=lambda g: g.area)
    assume(goal.area > 1.0)
    low = ShortestPaths.build(world, clearance).lower_bound(s, goal)
    ref = _reference_length(space, s, goal)
    if low is None:
        assert ref == math.inf
        return
    assert path_is_free(space, low.path, tol=1e-6)
    assert goal.distance(Point(low.path[-1])) < 1e-7
    assert low.cost == pytest.approx(path_length(low.path), abs=1e-9)
    assert low.cost <= ref + 1e-6  # a free path that reaches the goal, and no sampled path is shorter


@pytest.mark.slow
@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), tolerance=st.sampled_from([0.5, 1.0, 2.0]))
def test_stopping_anywhere_within_the_arrival_radius_of_a_corner_keeps_the_clearance(seed, tolerance):
    """The legs to drive: from any point within `tolerance` of a corner, straight on to the next
    corner, a disc of the clearance's radius stays free (the rover checks each next leg from
    where the vehicle stopped)."""
    rng = np.random.default_rng(seed)
    world, free = random_world(rng, int(rng.integers(1, 4)))
    clearance = 0.5
    # starts and goals where the drive's own (mitred) configuration space has room
    deep = free.buffer(-(clearance + tolerance + 0.05), join_style="mitre")
    deep = max(getattr(deep, "geoms", [deep]), key=lambda g: g.area)
    assume(deep.area > 100)
    s = free_points(deep, 1, rng, clearance=0.05)[0]
    c = free_points(deep, 1, rng, clearance=0.05)[0]
    goal = Point(c).buffer(1.5).intersection(deep)
    assume(goal.area > 0.5)
    shortest = ShortestPaths.build(world, clearance, tolerance)
    low, drive = shortest.lower_bound(s, goal), shortest.legs(s, goal)
    assume(drive is not None)
    assert drive.cost >= low.cost - 1e-9
    walls = free.boundary
    legs = drive.path
    assert np.allclose(legs[0], s) and goal.distance(Point(legs[-1])) < 1e-7
    for k in range(1, len(legs) - 1):
        corner, after = legs[k], legs[k + 1]
        angles = rng.uniform(0, 2 * math.pi, 24)
        radii = tolerance * np.sqrt(rng.uniform(0, 1, 24))
        for stop in corner + np.c_[np.cos(angles), np.sin(angles)] * radii[:, None]:
            leg = LineString([stop, after])
            assert free.covers(leg) and leg.distance(walls) >= clearance - 1e-6, (k, stop)


def test_poses_along_keeps_every_corner_and_the_legs_headings():
    pts = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 2.2]])
    poses = poses_along(pts, step=0.5)
    assert np.allclose(poses[0, :2], pts[0]) and np.allclose(poses[-1, :2], pts[-1])
    assert any(np.allclose(p[:2], pts[1]) for p in poses)
    steps = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    assert steps.max() <= 0.5 + 1e-9 and steps.min() > 0
    assert np.allclose(poses[poses[:, 1] == 0.0][:-1, 2], 0.0)  # on the first leg: east
    assert np.allclose(poses[-1, 2], math.pi / 2)
    assert poses_along(pts[:1]).shape == (1, 3)


@pytest.mark.slow
def test_the_shortest_bid_never_exceeds_a_car_bid_and_is_deterministic():
    """The same states bid by RRT* (car paths keep the clearance too): where it finds a path,
    the shortest path's length is no longer; the shortest bid is the same whatever the seed."""
    compared = 0
    for seed in range(200):
        rng = np.random.default_rng(seed)
        world, free, q, r = strayed_state(rng, 3, 3, rad=45.0, k=int(rng.integers(1, 4)))
        check = check_network(world, q, r, sight_range=45.0)
        if not check.relay_connected or not check.disconnected_units:
            continue
        j = int(check.disconnected_units[0])
        poses = np.c_[q, rng.uniform(-math.pi, math.pi, len(q))]
        ids, uids = list(range(1, len(q) + 1)), list(range(20, 20 + len(r)))
        shortest = ShortestPaths.build(world, 0.3, 1.0)
        for me in ids:
            kw = dict(turning_radius=2.0, clearance=0.3, tolerance=1.0, sight_range=45.0)
            a = repair_bid(world, ids, poses, uids, r, me, uids[j], shortest=shortest, seed=1, **kw)
            b = repair_bid(world, ids, poses, uids, r, me, uids[j], shortest=shortest, seed=2, **kw)
            assert (a.can_help, a.cost, a.reason) == (b.can_help, b.cost, b.reason)
            if not a.can_help:
                continue
            assert a.iterations == 0 and a.waypoints is not None
            assert a.goal_region.distance(Point(a.goal)) < 1e-6 and a.region.covers(a.goal_region.buffer(-1e-6))
            moved = q.copy()
            moved[me - 1] = a.goal
            after = check_network(world, moved, r, sight_range=45.0)
            assert after.relay_connected and j not in after.disconnected_units
            car = repair_bid(world, ids, poses, uids, r, me, uids[j], iterations=300, seed=seed, **kw)
            if car.can_help:
                assert a.cost <= car.cost + 1e-6, (seed, me, a.cost, car.cost)
                compared += 1
        if compared >= 4:
            break
    assert compared >= 4


def test_planners_built_for_another_clearance_are_refused():
    world, vehicles, units = _line_world()
    with pytest.raises(BadParameter, match="shortest"):
        repair_bid(world, [1, 2], np.c_[vehicles, np.zeros(2)], [7], units, 2, 7, turning_radius=2.0,
                   clearance=0.3, shortest=ShortestPaths.build(world, 0.5))
    with pytest.raises(BadParameter, match="tolerance"):
        ShortestPaths.build(world, 0.5, -1.0)


def _line_world():
    from planning.world import World
    world = World.from_polygons(shapely.box(0, 0, 60, 60), [shapely.box(20, 0, 30, 30)], name="wall")
    return world, np.array([[5.0, 5.0], [10.0, 45.0]]), np.array([[45.0, 5.0]])


def test_a_bid_over_a_wall_repairs_and_keeps_clear_of_it():
    """The unit behind the wall: the bid's goal sees it and the other vehicle, its cost is no
    more than the drive's length, and the drive keeps the clearance and arrival radius."""
    world, vehicles, units = _line_world()
    shortest = ShortestPaths.build(world, 0.5, 1.0)
    bid = repair_bid(world, [1, 2], np.c_[vehicles, np.zeros(2)], [7], units, 2, 7, turning_radius=2.0,
                     clearance=0.5, tolerance=1.0, shortest=shortest)
    assert bid.can_help and bid.waypoints is not None and len(bid.waypoints) >= 1
    assert np.allclose(bid.path[0, :2], vehicles[1]) and np.allclose(bid.path[-1, :2], bid.waypoints[-1])
    assert bid.cost == pytest.approx(path_length(np.vstack([vehicles[1], bid.waypoints])))
    drive = shortest.legs(vehicles[1], bid.goal_region).path
    assert bid.cost <= path_length(drive) + 1e-9 and bid.goal_region.distance(Point(drive[-1])) < 1e-7
    wall = shapely.box(20, 0, 30, 30)
    assert LineString(drive).distance(wall) >= 1.5 - 1e-6
    moved = vehicles.copy()
    moved[1] = bid.goal
    after = check_network(world, moved, units)
    assert 0 in check_network(world, vehicles, units).disconnected_units
    assert after.relay_connected and 0 not in after.disconnected_units


def test_a_lookahead_bid_from_the_shortest_path_sees_the_walking_unit_on_arrival_and_after():
    """As test_anticipate's street, with the shortest-path bid: the arrival is its length over
    the speed, and the goal sees the unit then and for the dwell after (check_network)."""
    from planning.repair import Lookahead
    from test_anticipate import street_world
    world = street_world()
    vehicles = np.array([[10, 50], [40, 50]], float)
    poses = np.c_[vehicles, np.zeros(2)]
    unit = np.array([[75, 75]], float)
    v = np.array([[0.0, 1.0]])
    look = Lookahead(speed=3.0, latency=3.0, dwell=6.0)
    shortest = ShortestPaths.build(world, 0.3, 1.0)
    bid = repair_bid(world, [1, 2], poses, [7], unit, 2, 7, turning_radius=2.0, clearance=0.3, tolerance=1.0,
                     velocities=v, lookahead=look, shortest=shortest)
    assert bid.can_help, bid.reason
    assert_seen_through_the_dwell(world, vehicles, 1, bid, unit[0], v[0], look)
