"""planning.dispatch: the assignment against brute force, and orders the rover would accept."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from helpers import free_points, random_world
from planning.dispatch import assign, dispatch, path_is_clear
from planning.errors import SightlinkError
from planning.visibility import visible


def brute(cost: np.ndarray) -> tuple[int, float]:
    """(fewest infinite pairs, least finite total) over every injective choice of rows."""
    n, k = cost.shape
    best = (k + 1, np.inf)
    for rows in itertools.permutations(range(n), k):
        pairs = cost[list(rows), list(range(k))]
        inf = int(np.isinf(pairs).sum())
        total = float(pairs[np.isfinite(pairs)].sum())
        best = min(best, (inf, total))
    return best


@settings(max_examples=150, deadline=None)
@given(st.integers(1, 5), st.integers(0, 5), st.integers(0, 2**31), st.floats(0, 0.4))
def test_assignment_is_least_total_cost_like_brute_force(n, k, seed, p_inf):
    assume(k <= n)
    rng = np.random.default_rng(seed)
    cost = rng.uniform(0, 100, size=(n, k)).round(1)
    cost[rng.random((n, k)) < p_inf] = np.inf
    match, total = assign(cost)
    assert sorted(r for r in match.tolist() if r >= 0) == sorted(set(r for r in match.tolist() if r >= 0))
    inf_pairs = int((match < 0).sum())
    want_inf, want_total = brute(cost)
    assert inf_pairs == want_inf
    assert total == pytest.approx(want_total, abs=1e-6)
    assert all(np.isfinite(cost[r, j]) for j, r in enumerate(match.tolist()) if r >= 0)


def test_assign_rejects_bad_matrices():
    with pytest.raises(SightlinkError):
        assign(np.zeros((1, 2)))
    with pytest.raises(SightlinkError):
        assign(np.array([[np.nan]]))


@pytest.mark.parametrize("seed", range(6))
def test_orders_reach_the_placement_and_pass_the_rovers_check(seed):
    world = random_world(seed)
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(1, 5)), int(rng.integers(1, 7))
    q, r = free_points(world, n, rng), free_points(world, m, rng)
    vehicles = {10 + i: tuple(p) for i, p in enumerate(q)}
    units = {100 + j: tuple(p) for j, p in enumerate(r)}
    d = dispatch(world, vehicles, units, clearance=0.5)
    assert not d.unsafe
    moving = [o.vehicle for o in d.orders]
    assert len(moving) == len(set(moving))
    assert set(moving) | set(d.idle) | set(d.unreachable) == set(vehicles)
    for o in d.orders:
        assert path_is_clear(world, vehicles[o.vehicle], o.waypoints)
        if not o.patrol:
            assert np.allclose(o.waypoints[-1], o.goal)
    # every region's units are seen from the point of the vehicle standing in it
    standing = {j: a for j, a in enumerate(d.placement.assignments) if not a.patrol}
    for j, a in standing.items():
        region = d.placement.regions[a.region]
        seen = np.asarray(visible(world, np.asarray(a.goal)[None], r[list(region.covers)]), bool)[0]
        assert seen.all()
    # the total counts the moving vehicles' paths and the few metres of those left in place
    assert len(d.placement.assignments) <= n
    moved = sum(o.cost for o in d.orders)
    assert moved <= d.total_cost + 1e-6 <= moved + 0.5 * len(d.idle) + 1e-6


def test_assignment_prefers_the_nearer_vehicle():
    world = random_world(0, n_obstacles=0)
    units = {100: (10.0, 10.0)}
    vehicles = {1: (90.0, 90.0), 2: (12.0, 12.0)}
    d = dispatch(world, vehicles, units)
    assert d.case == "single"
    assert [o.vehicle for o in d.orders] in ([2], [])
    assert 1 in d.idle


def test_dispatch_rejects_empty_inputs():
    world = random_world(1)
    with pytest.raises(SightlinkError):
        dispatch(world, {}, {1: (50.0, 50.0)})
    with pytest.raises(SightlinkError):
        dispatch(world, {1: (50.0, 50.0)}, {})
