"""A rover's repair bid (planning.repair) against independent checks.

Paths are checked with shapely alone (ends in the exact region, keeps the clearance), the
state after the move with Algorithm 3 (`check_network`), and "cannot help" by brute force:
no sampled position of that vehicle repairs the state.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point

from planning.errors import BadParameter, SightlinkError
from planning.network import check_network
from planning.repair import REASONS, plan_car_path, repair_bid
from planning.world import World
from tests.helpers import free_points, random_world

TURNING = 2.0
RESOLUTION = 0.25  # plan_car_path's pose spacing


def cut_world():
    """Vehicle 2 is the relay network's cut vertex (vehicle 3 sees only it); unit 10 is seen
    by nobody and only from behind the left end of the upper obstacle."""
    world = World.from_polygons(shapely.box(0, 0, 100, 100),
                                [shapely.box(45, 20, 55, 100), shapely.box(8, 80, 42, 85)], name="cut")
    vehicles = np.array([[20, 60], [50, 10], [80, 60], [5, 40]], float)
    units = np.array([[10, 95], [30, 50], [80, 30]], float)
    return world, vehicles, units


def assert_good_bid(world, vehicles, units, index, j, bid, clearance, sight_range=None):
    """Independent checks of a bid that can help."""
    path = bid.path
    assert path is not None and path.shape[1] == 3 and np.isfinite(path).all()
    assert np.allclose(path[0, :2], vehicles[index]) and np.allclose(path[-1, :2], bid.goal)
    end = Point(bid.goal)
    assert bid.region.covers(end) and bid.goal_region.covers(end)
    # clearance: every pose lies on the true path; chords between poses stray by the sagitta
    walls = world.free_space.boundary
    sagitta = RESOLUTION ** 2 / (8 * TURNING)
    assert shapely.distance(walls, shapely.points(path[:, :2])).min() >= clearance - 1e-6
    if len(path) > 1:
        line = LineString(path[:, :2])
        assert world.free_space.covers(line)
        assert line.distance(walls) >= clearance - sagitta - 1e-6
        assert bid.cost >= line.length - 1e-6  # arcs are longer than their chords
    moved = vehicles.copy()
    moved[index] = bid.goal
    before, after = check_network(world, vehicles, units, sight_range), check_network(world, moved, units, sight_range)
    assert after.relay_connected
    assert j not in after.disconnected_units
    assert set(after.disconnected_units) <= set(before.disconnected_units) - {j}


def repairs_from(world, vehicles, units, index, j, points, sight_range=None):
    """Brute force: which sample points, with vehicle `index` moved there, repair unit j."""
    before = check_network(world, vehicles, units, sight_range)
    out = []
    for p in points:
        moved = vehicles.copy()
        moved[index] = p
        after = check_network(world, moved, units, sight_range)
        out.append(after.relay_connected and j not in after.disconnected_units
                   and set(after.disconnected_units) <= set(before.disconnected_units))
    return np.array(out)


def grid_points(world, step):
    x0, y0, x1, y1 = world.bounds
    xs, ys = np.meshgrid(np.arange(x0 + step / 2, x1, step), np.arange(y0 + step / 2, y1, step))
    pts = np.c_[xs.ravel(), ys.ravel()]
    return pts[world.contains(pts)]


@pytest.mark.slow
def test_the_cut_vertex_does_not_bid_and_the_others_bid_valid_paths():
    world, vehicles, units = cut_world()
    check = check_network(world, vehicles, units)
    assert check.relay_connected and check.disconnected_units == (0,)
    assert check.relay[2].sum() == 1 and check.relay[2, 1]  # vehicle 3 hangs on vehicle 2 alone
    poses = np.c_[vehicles, [0.0, math.pi / 2, math.pi, -math.pi / 2]]
    bids = {me: repair_bid(world, [1, 2, 3, 4], poses, [10, 11, 12], units, me, 10, turning_radius=TURNING,
                           clearance=0.5, iterations=400, seed=3) for me in (1, 2, 3, 4)}
    assert not bids[2].can_help and bids[2].reason == "no goal region" and bids[2].cost == math.inf
    assert not repairs_from(world, vehicles, units, 1, 0, grid_points(world, 2.0)).any()
    for me in (1, 3, 4):
        assert bids[me].can_help, (me, bids[me].reason)
        assert_good_bid(world, vehicles, units, me - 1, 0, bids[me], 0.5)
    # vehicle 3 must drive round the wall: the farthest from the goal region
    assert bids[3].cost > max(bids[1].cost, bids[4].cost)


@pytest.mark.slow
def test_random_states_bids_are_valid_and_no_bid_means_no_repairing_point():
    checked_bids = checked_none = 0
    for seed in range(300):
        rng = np.random.default_rng(seed)
        world = random_world(seed % 60, n_obstacles=5)
        vehicles, units = free_points(world, 3, rng), free_points(world, 4, rng)
        check = check_network(world, vehicles, units, sight_range=45.0)
        if not check.relay_connected or not check.disconnected_units:
            continue
        j = check.disconnected_units[0]
        poses = np.c_[vehicles, rng.uniform(-math.pi, math.pi, 3)]
        for me in range(3):
            if checked_bids >= 4 and checked_none < 2:
                iterations = 1  # only the region matters now
            else:
                iterations = 250
            bid = repair_bid(world, [7, 8, 9], poses, [20, 21, 22, 23], units, 7 + me, 20 + j, sight_range=45.0,
                             turning_radius=TURNING, clearance=0.3, iterations=iterations, seed=seed)
            if bid.can_help:
                assert_good_bid(world, vehicles, units, me, j, bid, 0.3, sight_range=45.0)
                checked_bids += 1
            elif bid.reason == "no goal region":
                points = grid_points(world, 4.0)
                assert not repairs_from(world, vehicles, units, me, j, points, sight_range=45.0).any(), (seed, me)
                checked_none += 1
        if checked_bids >= 4 and checked_none >= 2:
            break
    assert checked_bids >= 4 and checked_none >= 2


def test_nothing_to_repair_once_the_winner_stands_in_its_goal():
    world, vehicles, units = cut_world()
    first = repair_bid(world, [1, 2, 3, 4], np.c_[vehicles, np.zeros(4)], [10, 11, 12], units, 4, 10,
                       turning_radius=TURNING, iterations=300, seed=1)
    assert first.can_help
    vehicles[3] = first.goal  # the unit is now seen: nothing to repair
    done = repair_bid(world, [1, 2, 3, 4], np.c_[vehicles, np.zeros(4)], [10, 11, 12], units, 4, 10,
                      turning_radius=TURNING, iterations=300)
    assert not done.can_help and done.reason == REASONS[0]
    # the adapter alone: a path under the wall into a box on the other side
    path = plan_car_path(world, np.array([5.0, 40.0, 0.0]), shapely.box(60, 2, 70, 8), turning_radius=TURNING,
                         iterations=300)
    assert path.found and shapely.box(60, 2, 70, 8).covers(Point(path.poses[-1, :2]))
    assert path.length >= Point(5, 40).distance(shapely.box(60, 2, 70, 8))


def test_the_callers_stop_condition_bounds_planning():
    world, vehicles, units = cut_world()
    calls = []

    def stop(i: int) -> bool:
        calls.append(i)
        return i >= 25

    bid = repair_bid(world, [1, 2, 3, 4], np.c_[vehicles, np.zeros(4)], [10, 11, 12], units, 3, 10,
                     turning_radius=TURNING, iterations=10_000, stop=stop)
    assert calls and bid.iterations <= 25
    assert not bid.can_help or bid.iterations <= 25


def test_bad_input_is_refused_with_the_parameter_named():
    world, vehicles, units = cut_world()
    poses = np.c_[vehicles, np.zeros(4)]
    args = (world, [1, 2, 3, 4], poses, [10, 11, 12], units)
    with pytest.raises(BadParameter, match="me"):
        repair_bid(*args, 5, 10, turning_radius=TURNING)
    with pytest.raises(BadParameter, match="unit"):
        repair_bid(*args, 1, 99, turning_radius=TURNING)
    with pytest.raises(BadParameter, match="turning_radius"):
        repair_bid(*args, 1, 10, turning_radius=0.0)
    with pytest.raises(BadParameter, match="clearance"):
        repair_bid(*args, 1, 10, turning_radius=TURNING, clearance=float("nan"))
    nan = poses.copy()
    nan[0, 2] = float("nan")
    with pytest.raises(BadParameter, match="poses"):
        repair_bid(world, [1, 2, 3, 4], nan, [10, 11, 12], units, 1, 10, turning_radius=TURNING)
    inside = poses.copy()
    inside[0, :2] = (50, 50)  # in the wall
    with pytest.raises(SightlinkError, match="not in free space"):
        repair_bid(world, [1, 2, 3, 4], inside, [10, 11, 12], units, 1, 10, turning_radius=TURNING)


@pytest.mark.slow
def test_with_an_arrival_radius_the_path_ends_that_deep_inside_the_region():
    """Wherever within `tolerance` of the path's end the vehicle stops, the unit is back in
    sight (checked on a ring of stops with the network check, not with the region)."""
    world, vehicles, units = cut_world()
    poses = np.c_[vehicles, np.zeros(4)]
    for me, tolerance in ((1, 1.5), (4, 1.0), (4, 3.0)):
        bid = repair_bid(world, [1, 2, 3, 4], poses, [10, 11, 12], units, me, 10, turning_radius=TURNING,
                         clearance=0.5, tolerance=tolerance, iterations=400, seed=5)
        assert bid.can_help, bid.reason
        assert_good_bid(world, vehicles, units, me - 1, 0, bid, 0.5)
        angles = np.linspace(0, 2 * math.pi, 24, endpoint=False)
        stops = bid.goal + 0.98 * tolerance * np.c_[np.cos(angles), np.sin(angles)]
        stops = stops[world.contains(stops)]
        assert len(stops) and repairs_from(world, vehicles, units, me - 1, 0, stops).all(), (me, tolerance)
        assert bid.region.boundary.distance(Point(bid.goal)) >= tolerance - 1e-6
    # without it the path ends where it first enters the region, at its edge
    edge = repair_bid(world, [1, 2, 3, 4], poses, [10, 11, 12], units, 4, 10, turning_radius=TURNING,
                      clearance=0.5, iterations=400, seed=5)
    assert edge.region.boundary.distance(Point(edge.goal)) < 1.0
    with pytest.raises(BadParameter):
        repair_bid(world, [1, 2, 3, 4], poses, [10, 11, 12], units, 4, 10, turning_radius=TURNING, tolerance=-1.0)
