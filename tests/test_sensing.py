"""rover.sensing: line of sight from announced positions, against shapely one pair at a time."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings

from rover.sensing import Sighting, seen_from_geometry
from tests.helpers import free_points, random_world, ref_visible, seeds


@given(seeds)
@settings(max_examples=40, deadline=None)
def test_seen_sets_match_the_reference(seed):
    rng = np.random.default_rng(seed)
    world = random_world(seed % 40)
    pts = free_points(world, 9, rng)
    me, others, units = pts[0], pts[1:5], pts[5:]
    heard = rng.uniform(0, 10, size=8)
    now, max_age, rng_m = 10.0, 4.0, [None, 50.0][seed % 2]
    vehicles = {10 + k: Sighting(*others[k], heard[k]) for k in range(4)}
    unit_map = {100 + k: Sighting(*units[k], heard[4 + k]) for k in range(4)}
    seen = seen_from_geometry(world, tuple(me), vehicles, unit_map, now, max_age_s=max_age, range_m=rng_m)
    expect_v = tuple(i for i, s in vehicles.items() if now - s.heard_s <= max_age and ref_visible(world, me, (s.x, s.y), rng_m))
    expect_u = tuple(i for i, s in unit_map.items() if now - s.heard_s <= max_age and ref_visible(world, me, (s.x, s.y), rng_m))
    assert seen.vehicles == expect_v and seen.units == expect_u


def test_no_position_sees_only_what_the_camera_sees():
    world = random_world(1)
    units = {7: Sighting(50.0, 50.0, 0.0)}
    assert seen_from_geometry(world, None, {}, units, 0.0, camera_units=[9]).units == (9,)
    assert seen_from_geometry(world, (float("nan"), 1.0), {}, units, 0.0).units == ()


def test_the_camera_adds_a_unit_whose_beacon_is_late():
    world = random_world(2)
    rng = np.random.default_rng(0)
    a, b = free_points(world, 2, rng)
    late = {5: Sighting(*b, heard_s=0.0)}
    assert seen_from_geometry(world, tuple(a), {}, late, now_s=100.0).units == ()
    assert seen_from_geometry(world, tuple(a), {}, late, now_s=100.0, camera_units=[5]).units == (5,)
