"""Repairs that look ahead (planning.anticipate, planning.repair's lookahead) and pairs of moves
(planning.pair_repair), against independent checks: straight-line arithmetic for the walks,
Algorithm 3 (`check_network`) at the predicted instants for the goal regions, brute force over
a grid for "no single move exists".
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString

from planning.anticipate import exit_time, walk
from planning.errors import BadParameter
from planning.network import check_network
from planning.pair_repair import pair_repair
from planning.recovery import recover
from planning.repair import REASONS, Lookahead, repair_bid
from planning.world import World
from tests.helpers import free_points, random_world

# ----------------------------------------------------------------------------- walks



def assert_seen_through_the_dwell(world, vehicles, mover: int, bid, unit, velocity, look) -> None:
    """With vehicle `mover` at the bid's goal, the walking unit is in sight on arrival (the
    auction's latency plus the drive at `look.speed`) and until the dwell's end."""
    arrival = look.latency + bid.cost / look.speed
    moved = vehicles.copy()
    moved[mover] = bid.goal
    for dt in (0.0, look.dwell / 2, look.dwell):
        at = unit + velocity * (arrival + dt)
        assert check_network(world, moved, at[None]).valid, (dt, at, bid.goal)

def test_walk_is_the_straight_line_in_the_open_and_stops_at_a_wall():
    world = World.from_polygons(shapely.box(0, 0, 100, 100), [shapely.box(40, 0, 50, 60)])
    t = np.array([0.0, 1.0, 5.0, 10.0])
    np.testing.assert_allclose(walk(world, (10, 80), (2.0, -1.0), t), [[10, 80], [12, 79], [20, 75], [30, 70]])
    # towards the obstacle's face at x = 40: stops short of it, never inside
    ahead = walk(world, (30, 30), (1.0, 0.0), [0.0, 5.0, 9.0, 20.0, 60.0])
    assert world.contains(ahead).all()
    np.testing.assert_allclose(ahead[:3, 0], [30, 35, 39])
    assert 39.5 <= ahead[3, 0] <= 40.0 and ahead[4, 0] == ahead[3, 0]
    assert np.all(ahead[:, 1] == 30)
    # no velocity, no finite velocity, a position outside free space: no motion
    assert np.all(walk(world, (30, 30), (0, 0), [3.0]) == [30, 30])
    assert np.all(walk(world, (30, 30), (math.nan, 1), [3.0]) == [30, 30])
    with pytest.raises(BadParameter):
        walk(world, (30, 30), (1, 0), [-1.0])


@pytest.mark.parametrize("seed", range(4))
def test_exit_time_is_the_first_unseen_instant_of_the_walk(seed):
    """Against check_network on the straight walk computed here, sampled finely."""
    world = random_world(seed, 5)
    rng = np.random.default_rng(seed)
    q = free_points(world, 3, rng)
    for _ in range(6):
        p = free_points(world, 1, rng)[0]
        v = rng.uniform(-2, 2, 2)
        horizon = 20.0
        t = exit_time(world, q, p, v, horizon=horizon, step=0.5, sight_range=40.0)
        samples = np.arange(0.0, horizon + 1e-9, 0.5)
        line = LineString([p, p + v * horizon])
        if not world.free_space.covers(line):
            continue  # the walk would hit an obstacle: the straight line is not the reference
        unseen = [k for k, s in enumerate(samples)
                  if check_network(world, q, (p + v * s)[None], sight_range=40.0).disconnected_units]
        assert t == (samples[unseen[0]] if unseen else math.inf)


# ----------------------------------------------------------------------------- bids that look ahead


def street_world():
    """A street (y 40..60) with a side street going north at x 70..80; vehicles in the street."""
    world = World.from_polygons(shapely.box(0, 0, 120, 120),
                                [shapely.box(0, 60, 70, 120), shapely.box(80, 60, 120, 120),
                                 shapely.box(0, 0, 120, 40)], name="street")
    return world


def seen_at(world, vehicles, unit_xy, sight_range=None) -> bool:
    return not check_network(world, vehicles, np.asarray(unit_xy, float)[None], sight_range=sight_range).disconnected_units


@pytest.mark.slow
def test_a_lookahead_bid_ends_where_the_walking_unit_is_seen_on_arrival_and_after():
    """Unit walks north up the side street (out of every vehicle's sight); the bid's goal
    sees it at the predicted arrival and for the dwell after, by check_network at those instants."""
    world = street_world()
    vehicles = np.array([[10, 50], [40, 50]], float)
    poses = np.c_[vehicles, np.zeros(2)]
    unit = np.array([[75, 75]], float)  # in the side street, seen by nobody
    v = np.array([[0.0, 1.0]])
    look = Lookahead(speed=3.0, latency=3.0, dwell=6.0)
    assert not seen_at(world, vehicles, unit[0])
    bid = repair_bid(world, [1, 2], poses, [7], unit, 2, 7, turning_radius=2.0, velocities=v, lookahead=look,
                     iterations=3000, seed=1)
    assert bid.can_help, bid.reason
    assert_seen_through_the_dwell(world, vehicles, 1, bid, unit[0], v[0], look)
    # the bid for where the unit is now (no lookahead) is seen now, but not on arrival
    now = repair_bid(world, [1, 2], poses, [7], unit, 2, 7, turning_radius=2.0, iterations=3000, seed=1)
    moved = vehicles.copy()
    moved[1] = now.goal
    late = unit[0] + v[0] * (look.latency + now.cost / look.speed + look.dwell)
    assert check_network(world, moved, unit).valid and not check_network(world, moved, late[None]).valid


@pytest.mark.slow
def test_a_unit_that_walks_back_by_itself_needs_no_repair():
    world = street_world()
    vehicles = np.array([[10, 50], [40, 50]], float)
    poses = np.c_[vehicles, np.zeros(2)]
    unit = np.array([[75, 64]], float)  # just up the side street, walking back south into the street
    assert not seen_at(world, vehicles, unit[0])
    look = Lookahead(speed=3.0, latency=2.0, dwell=4.0)
    bid = repair_bid(world, [1, 2], poses, [7], unit, 2, 7, turning_radius=2.0, velocities=[[0.0, -2.0]],
                     lookahead=look)
    assert not bid.can_help and bid.reason == REASONS[0]
    # the same unit walking on north is a repair
    on = repair_bid(world, [1, 2], poses, [7], unit, 2, 7, turning_radius=2.0, velocities=[[0.0, 1.0]],
                    lookahead=look, iterations=3000)
    assert on.can_help


@pytest.mark.slow
def test_a_unit_still_in_sight_but_about_to_leave_gets_a_move_before_it_is_lost():
    """Proactive: seen now (from the street's end), predicted out of sight within the window."""
    world = street_world()
    vehicles = np.array([[10, 50], [40, 50]], float)
    poses = np.c_[vehicles, np.zeros(2)]
    unit = np.array([[72, 52]], float)
    v = np.array([[0.0, 1.5]])  # north into the side street: out of sight beyond y ≈ 60.7
    assert seen_at(world, vehicles, unit[0])
    t_exit = exit_time(world, vehicles, unit[0], v[0], horizon=30.0)
    assert 0 < t_exit < 10
    look = Lookahead(speed=3.0, latency=2.0, dwell=8.0)
    bid = repair_bid(world, [1, 2], poses, [7], unit, 2, 7, turning_radius=2.0, velocities=v, lookahead=look,
                     iterations=3000, seed=2)
    assert bid.can_help, bid.reason
    moved = vehicles.copy()
    moved[1] = bid.goal
    arrival = look.latency + bid.cost / look.speed
    for dt in (0.0, look.dwell):
        at = walk(world, unit[0], v[0], [arrival + dt])[0]
        assert check_network(world, moved, at[None]).valid
    # without a lookahead there is nothing to repair: it is in sight now
    assert repair_bid(world, [1, 2], poses, [7], unit, 2, 7, turning_radius=2.0).reason == REASONS[0]


@pytest.mark.slow
def test_a_bid_keeps_the_units_only_it_sees_in_sight_on_arrival():
    """Vehicle 2 alone sees unit 8 (walking east along the street, range 60 m); its goal must
    see unit 8 where it will be on arrival and after, not only where it is now."""
    world = street_world()
    vehicles = np.array([[15, 50], [60, 50]], float)
    poses = np.c_[vehicles, np.zeros(2)]
    units = np.array([[75, 80], [100, 45]], float)  # 7 lost up the side street, 8 seen by 2 only
    v = np.array([[0.0, 0.5], [1.5, 0.0]])
    look = Lookahead(speed=3.0, latency=2.0, dwell=4.0)
    before = check_network(world, vehicles, units, sight_range=60.0)
    assert before.disconnected_units == (0,) and before.hard_constrained[1] == (1,)
    bid = repair_bid(world, [1, 2], poses, [7, 8], units, 2, 7, turning_radius=2.0, velocities=v,
                     lookahead=look, iterations=3000, seed=3, sight_range=60.0)
    assert bid.can_help, bid.reason
    moved = vehicles.copy()
    moved[1] = bid.goal
    arrival = look.latency + bid.cost / look.speed
    for dt in (0.0, look.dwell):
        at = np.array([walk(world, units[k], v[k], [arrival + dt])[0] for k in range(2)])
        assert check_network(world, moved, at, sight_range=60.0).valid, (dt, at, bid.goal)


# ----------------------------------------------------------------------------- two vehicles at once


def corridor():
    return World.from_polygons(shapely.box(0, 0, 100, 20), [], name="corridor")


def single_moves(world, vehicles, units, j, rng_cap, step=2.0):
    """Brute force: every grid point, for every vehicle, that repairs unit j with the state valid."""
    xs, ys = np.meshgrid(np.arange(1, 100, step), np.arange(1, 20, step))
    pts = np.c_[xs.ravel(), ys.ravel()]
    found = []
    for i in range(len(vehicles)):
        for p in pts:
            moved = vehicles.copy()
            moved[i] = p
            if check_network(world, moved, units, sight_range=rng_cap).valid:
                found.append((i, p))
    return found


@pytest.mark.slow
def test_two_vehicles_move_when_no_single_move_exists():
    """Range 30 m in an open corridor: the lost unit at x = 80 is more than 60 m from the fleet,
    so one vehicle cannot see it and the others; two can (one near it, one half way)."""
    world = corridor()
    vehicles = np.array([[5, 10], [15, 10], [10, 15]], float)
    units = np.array([[2, 10], [80, 10]], float)
    assert check_network(world, vehicles, units, sight_range=30.0).disconnected_units == (1,)
    assert not single_moves(world, vehicles, units, 1, 30.0)
    assert recover(world, vehicles, units, sight_range=30.0).remaining == (1,)
    pair = pair_repair(world, vehicles, units, 1, sight_range=30.0)
    assert pair.found
    final = vehicles.copy()
    final[pair.lead.vehicle] = pair.lead.goal
    final[pair.follower.vehicle] = pair.follower.goal
    assert check_network(world, final, units, sight_range=30.0).valid  # independent of the module's own check
    assert pair.lead.vehicle != pair.follower.vehicle
    for move in (pair.lead, pair.follower):
        assert np.allclose(move.path[0], vehicles[move.vehicle]) and np.allclose(move.path[-1], move.goal)
        assert move.motion_cost >= np.hypot(*(move.goal - vehicles[move.vehicle])) - 1e-6
    # the slower drive is at least what geometry forces: the lead must get within 30 m of x = 80
    assert pair.cost >= 45 - 15 - 1e-6


def test_no_pair_is_claimed_for_a_unit_no_pair_can_reach():
    world = corridor()
    vehicles = np.array([[5, 10], [15, 10]], float)
    units = np.array([[2, 10], [95, 10]], float)  # needs three vehicles: 2 → ≥ 65 → ≤ 32 … ≥ 35 is too far
    pair = pair_repair(world, vehicles, units, 1, sight_range=30.0)
    assert not pair.found and math.isinf(pair.cost)


@pytest.mark.parametrize("seed", range(3))
def test_every_pair_found_on_random_worlds_makes_the_state_valid(seed):
    world = random_world(seed + 20, 6)
    rng = np.random.default_rng(seed)
    done = 0
    for _ in range(30):
        q = free_points(world, 3, rng)
        r = free_points(world, 3, rng)
        c = check_network(world, q, r, sight_range=45.0)
        if not c.relay_connected or len(c.disconnected_units) != 1:
            continue
        j = c.disconnected_units[0]
        pair = pair_repair(world, q, r, j, sight_range=45.0, candidates=4)
        if pair.found:
            final = q.copy()
            final[pair.lead.vehicle] = pair.lead.goal
            final[pair.follower.vehicle] = pair.follower.goal
            assert check_network(world, final, r, sight_range=45.0).valid
            done += 1
        if done >= 2:
            break
