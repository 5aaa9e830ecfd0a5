"""Unit mobility (sim.mobility): confinement to free space checked with shapely, BonnMotion files
round trip, and the models' statistics against their parameters."""

from __future__ import annotations

import io
import math
from itertools import combinations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Point

from planning.errors import SightlinkError
from planning.loaders import load_world
from sim.mobility import (
    Movement, format_movements, nomadic, parse_movements, positions_at, random_waypoint, read_movements,
    trace_rows, write_movements, write_trace,
)
from tests.helpers import random_world


def assert_confined(world, movements, duration):
    """Every walk is a segment in closed free space, and every trace sample lies in it."""
    free = world.free_space.buffer(1e-7)
    for m in movements:
        w = m.waypoints
        assert (np.diff(w[:, 0]) >= 0).all()
        for a, b in zip(w[:-1, 1:], w[1:, 1:]):
            if (a != b).any():
                assert free.covers(LineString([a, b])), (m.node, a, b)
            else:
                assert free.covers(Point(a))
    rows = trace_rows(movements, duration)
    pts = np.array([(x, y) for _, _, _, x, y in rows])
    assert world.contains(pts).all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_waypoint_stays_in_free_space(seed):
    world = random_world(seed, n_obstacles=8)
    movements = random_waypoint(world, 5, 300.0, seed=seed)
    assert_confined(world, movements, 300.0)
    assert all(m.waypoints[-1, 0] >= 300.0 for m in movements)


def test_nomadic_groups_stay_in_free_space_and_together():
    world = load_world("urban")
    movements = nomadic(world, [3, 4], 400.0, max_dist=8.0, seed=4)
    assert [m.node for m in movements] == list(range(7))
    assert_confined(world, movements, 400.0)
    times = np.arange(0.0, 400.0, 0.5)
    groups = [movements[:3], movements[3:]]
    for group in groups:
        pos = np.stack([m.position(times) for m in group])  # (members, T, 2)
        for i, j in combinations(range(len(group)), 2):
            # each member stays within max_dist of the moving reference point
            assert np.hypot(*(pos[i] - pos[j]).T).max() <= 2 * 8.0 + 1e-6
    # the groups do travel: their centres move far over the run
    centre = np.stack([m.position(times) for m in groups[0]]).mean(axis=0)
    assert np.hypot(*(centre.max(axis=0) - centre.min(axis=0))) > 20.0


def test_random_waypoint_speeds_and_pauses_follow_the_parameters():
    world = random_world(7, n_obstacles=5)
    movements = random_waypoint(world, 8, 3000.0, min_speed=0.5, max_speed=2.0, max_pause=6.0, seed=11)
    legs = np.vstack([m.legs() for m in movements])
    walks, pauses = legs[legs[:, 4] > 0], legs[legs[:, 4] == 0]
    assert len(walks) > 300 and len(pauses) > 300
    speeds = walks[:, 3]
    assert speeds.min() >= 0.5 - 1e-9 and speeds.max() <= 2.0 + 1e-9
    # speeds are uniform in [0.5, 2]: mean 1.25, sd 0.433 -> the mean of n lies within 4 sd / sqrt(n)
    assert abs(speeds.mean() - 1.25) < 4 * 0.433 / math.sqrt(len(speeds))
    durations = pauses[:, 1] - pauses[:, 0]
    assert durations.min() >= 0 and durations.max() <= 6.0 + 1e-9
    assert abs(durations.mean() - 3.0) < 4 * (6.0 / math.sqrt(12)) / math.sqrt(len(durations))


def test_nomadic_speeds_follow_the_parameters():
    world = random_world(3, n_obstacles=4)
    movements = nomadic(world, [4, 4], 2000.0, min_speed=0.5, max_speed=1.5, max_dist=6.0, seed=2)
    legs = np.vstack([m.legs() for m in movements])
    walks = legs[legs[:, 4] > 0]
    assert len(walks) > 200
    # roaming and translating legs keep to the range; legs that detour through the reference
    # point may go up to twice as fast
    assert walks[:, 3].min() >= 0.5 - 1e-9
    assert walks[:, 3].max() <= 2 * 1.5 + 1e-9
    assert np.mean(walks[:, 3] <= 1.5 + 1e-9) > 0.8


def test_the_seed_decides_everything():
    world = random_world(5)
    assert random_waypoint(world, 3, 100.0, seed=1) == random_waypoint(world, 3, 100.0, seed=1)
    assert random_waypoint(world, 3, 100.0, seed=1) != random_waypoint(world, 3, 100.0, seed=2)
    assert nomadic(world, [2, 2], 100.0, seed=1) == nomadic(world, [2, 2], 100.0, seed=1)


def test_movements_files_round_trip(tmp_path):
    world = random_world(2)
    movements = random_waypoint(world, 4, 200.0, seed=3) + nomadic(world, [2], 200.0, seed=3, ids=[4, 5])
    path = tmp_path / "units.movements"
    write_movements(path, movements)
    back = read_movements(path)
    assert back == tuple(Movement(k, m.waypoints) for k, m in enumerate(movements))
    assert path.read_text().count("\n") == 6


@given(st.lists(st.lists(st.tuples(st.floats(0, 1e6), st.floats(-1e7, 1e7), st.floats(-1e7, 1e7)),
                         min_size=1, max_size=8), min_size=1, max_size=5))
@settings(max_examples=100, deadline=None)
def test_any_waypoints_round_trip_exactly(tracks):
    movements = tuple(Movement(k, np.array(sorted(t, key=lambda r: r[0]), float)) for k, t in enumerate(tracks))
    assert parse_movements(format_movements(movements)) == movements


def test_a_broken_movements_file_names_its_line(tmp_path):
    cases = {"0 1 2 3 4\n": "5 numbers", "0 1 2\n0 1 x\n": "line 2: not a list", "5 1 2 4 1 2\n": "backwards",
             "0 nan 1\n": "not finite"}
    for text, message in cases.items():
        path = tmp_path / "bad.movements"
        path.write_text(text)
        with pytest.raises(SightlinkError, match=message):
            read_movements(path)
    path.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(SightlinkError, match="not a text file"):
        read_movements(path)
    with pytest.raises(SightlinkError, match="missing.movements: no such file"):
        read_movements(tmp_path / "missing.movements")


def test_a_trace_samples_every_half_second():
    m = Movement(7, np.array([[0.0, 0.0, 0.0], [2.0, 2.0, 0.0], [3.0, 2.0, 0.0], [4.0, 2.0, 1.0]]))
    rows = trace_rows([m], 4.0)
    assert [r[0] for r in rows] == [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0]
    assert rows[1] == (0.5, "unit", 7, 0.5, 0.0) and rows[5][3:] == (2.0, 0.0) and rows[7][3:] == (2.0, 0.5)
    out = io.StringIO()
    write_trace(out, trace_rows([m], 1.0, kind="vehicle"))
    assert out.getvalue().splitlines() == ["t,kind,id,x,y", "0.000,vehicle,7,0.000,0.000",
                                           "0.500,vehicle,7,0.500,0.000", "1.000,vehicle,7,1.000,0.000"]
    assert np.allclose(positions_at([m, m], 10.0), [[2.0, 1.0], [2.0, 1.0]])
