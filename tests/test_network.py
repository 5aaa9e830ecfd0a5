"""Algorithm 3 (planning.network) against all-pairs shapely LoS and breadth-first search."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from shapely.geometry import box

from planning.errors import SightlinkError
from planning.network import check_network, laplacian_lambda2
from planning.loaders import load_world
from planning.world import World
from test_network_brute import bfs_components, free_points, los, random_world


def _lambda2_reference(adj: np.ndarray) -> float:
    g = nx.from_numpy_array(adj.astype(int))
    return float(np.sort(np.linalg.eigvalsh(nx.laplacian_matrix(g).toarray().astype(float)))[1])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 7), m=st.integers(0, 9),
       ranged=st.booleans())
def test_check_matches_brute_force(seed, n, m, ranged):
    rng = np.random.default_rng(seed)
    world, free = random_world(rng)
    q = free_points(free, n, rng)
    r = free_points(free, m, rng)
    rad = float(rng.uniform(20, 80)) if ranged else None
    res = check_network(world, q, r, sight_range=rad)

    vv = los(free, q, q, rad)
    np.fill_diagonal(vv, False)
    vu = los(free, q, r, rad)
    comps = bfs_components(vv)
    seen_by = vu.sum(axis=0)
    assert np.array_equal(res.relay, vv)
    assert np.array_equal(res.coverage, vu)
    assert res.relay_connected == (len(comps) == 1)
    assert {frozenset(c) for c in res.components} == {frozenset(c) for c in comps}
    assert set(res.disconnected_units) == {j for j in range(m) if seen_by[j] == 0}
    for i in range(n):
        assert set(res.hard_constrained[i]) == {j for j in range(m) if vu[i, j] and seen_by[j] == 1}
    assert res.valid == (len(comps) == 1 and bool((seen_by > 0).all()))
    union = np.zeros((n + m, n + m), bool)
    union[:n, :n] = vv
    union[:n, n:] = vu
    union[n:, :n] = vu.T
    assert res.union_connected == (len(bfs_components(union)) == 1)
    if n >= 2:
        assert res.lambda2_relay == pytest.approx(_lambda2_reference(vv), abs=1e-9)
        # λ₂ > 0 exactly when connected (the dissertation's test agrees with ours here)
        assert (res.lambda2_relay > 1e-9) == res.relay_connected
    else:
        assert res.lambda2_relay is None
    if n + m >= 2:
        assert res.lambda2_union == pytest.approx(_lambda2_reference(union), abs=1e-9)


def test_two_vehicles_in_sight_have_lambda2_two():
    # the dissertation's Fig. 3.6(a) bottom right: two vehicles in sight, λ₂(G_A) = 2
    world = World.from_polygons(box(0, 0, 10, 10), [box(4, 4, 6, 6)])
    res = check_network(world, [[1, 1], [9, 1]], [[5, 0.5]])
    assert res.valid and res.relay_connected
    assert res.lambda2_relay == pytest.approx(2.0)
    # path graph A0 - B - A1 plus edge A0 - A1: a triangle, λ₂ = 3
    assert res.lambda2_union == pytest.approx(3.0)


def test_union_connected_but_relay_broken_is_invalid():
    # Fig. 3.2(b): the units join the two vehicles, yet they do not see each other
    world = World.from_polygons(box(0, 0, 10, 10), [box(4, 4, 6, 10)])
    res = check_network(world, [[1, 8], [9, 8]], [[5, 1]])
    assert res.union_connected and not res.relay_connected and not res.valid
    assert res.lambda2_relay == 0.0
    assert res.lambda2_union > 0
    assert res.components == ((0,), (1,))


def test_grazing_and_range_edges():
    world = World.from_polygons(box(0, 0, 10, 10), [box(4, 4, 6, 6)])
    # the segment runs along the obstacle's edge: visible by the closed-set rule
    res = check_network(world, [[2, 4], [8, 4]], [[5, 4]], sight_range=6.0)
    assert res.valid
    res = check_network(world, [[2, 4], [8, 4]], [[5, 4]], sight_range=5.9)
    assert not res.relay_connected and res.disconnected_units == ()


def test_laplacian_lambda2_single_node_is_undefined():
    assert laplacian_lambda2(np.zeros((1, 1), bool)) is None


@pytest.mark.parametrize("vehicles,units,needle", [
    ([[35.0, 30.0]], [], "vehicle"),             # inside an urban obstacle
    ([[5.0, 5.0]], [[35.0, 30.0]], "unit"),
    ([[5.0, 5.0]], [[500.0, 5.0]], "outside"),
    ([[np.nan, 5.0]], [], "non-finite"),
    (np.zeros((0, 2)), [], "at least one vehicle"),
])
def test_bad_positions_raise(vehicles, units, needle):
    world = load_world("urban")
    with pytest.raises(SightlinkError, match=needle):
        check_network(world, vehicles, units)


def test_bad_range_raises():
    world = load_world("urban")
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(SightlinkError, match="range"):
            check_network(world, [[5, 5]], [], sight_range=bad)
