"""Algorithm 5 (planning.recovery): exact regions, soundness, completeness, shortest paths.

References: shapely LoS and BFS (test_network_brute), a dense grid of single moves, and a
networkx visibility graph over densely sampled goal-region boundary points.
"""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
import shapely
from hypothesis import assume, given, settings, strategies as st
from shapely.geometry import Point, box

from planning.errors import SightlinkError
from planning.network import check_network, laplacian_lambda2
from planning.recovery import VisibilityGraphPlanner, feasible_region, recover
from planning.world import World
from test_network_brute import (
    bfs_components,
    brute_valid,
    chained_fleet,
    free_points,
    los,
    path_is_free,
    path_length,
    random_world,
    sample_in,
    strayed_state,
)

GRID = np.stack(np.meshgrid(np.linspace(0.5, 99.5, 56), np.linspace(0.5, 99.5, 56)), -1).reshape(-1, 2)


def _grid_feasible(free, q, r, i, ignore, rad):
    """(G,) bool: moving vehicle i to each grid point gives a valid state (brute force)."""
    pts = GRID[shapely.contains_xy(free, GRID[:, 0], GRID[:, 1])]
    others = [k for k in range(len(q)) if k != i]
    vo = los(free, q[others], q[others], rad)
    np.fill_diagonal(vo, False)
    seen = los(free, q[others], r, rad).any(axis=0) if others else np.zeros(len(r), bool)
    pu = los(free, pts, r, rad)
    pv = los(free, pts, q[others], rad)
    need = np.array([j not in ignore for j in range(len(r))], bool)
    ok = np.zeros(len(pts), bool)
    for g in range(len(pts)):
        if not np.all((seen | pu[g])[need]):
            continue
        adj = np.zeros((len(q), len(q)), bool)
        adj[:-1, :-1] = vo
        adj[-1, :-1] = adj[:-1, -1] = pv[g]
        ok[g] = len(bfs_components(adj)) == 1
    return pts, ok


def _state(seed, n, m, rad=None):
    """A state where one or two units strayed from an otherwise valid network."""
    rng = np.random.default_rng(seed)
    world, free, q, r = strayed_state(rng, n, m, rad, strays=int(rng.integers(1, 3)))
    return rng, world, free, q, r


@pytest.mark.slow
@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 5), m=st.integers(1, 6),
       ranged=st.booleans())
def test_feasible_region_is_exact_on_a_grid(seed, n, m, ranged):
    rad = 25.0 + seed % 40 if ranged else None
    rng, world, free, q, r = _state(seed, n, m, rad)
    chk = check_network(world, q, r, sight_range=rad)
    d = chk.disconnected_units
    targets = [d[int(rng.integers(0, len(d)))]] if d else []  # recovery only targets units of D
    ignore = set(d) - set(targets)
    for i in range(n):
        region = feasible_region(world, q, r, i, targets, sight_range=rad, check=chk)
        pts, ok = _grid_feasible(free, q, r, i, ignore, rad)
        # points within 1 mm of the region's outline are round-off territory
        far = shapely.distance(region.boundary, shapely.points(pts)) > 1e-3 if not region.is_empty \
            else np.ones(len(pts), bool)
        inside = shapely.contains_xy(region, pts[:, 0], pts[:, 1]) if not region.is_empty \
            else np.zeros(len(pts), bool)
        if rad is not None:
            # the kernel draws range discs as inscribed 256-gons: 7.5e-5·R inside the circle
            ends = np.vstack([q, r])
            gap = np.abs(np.hypot(*(pts[:, None, :] - ends[None, :, :]).transpose(2, 0, 1)) - rad)
            far &= gap.min(axis=1) > 1e-4 * rad
        assert np.array_equal(inside[far], ok[far]), f"vehicle {i}"


def _replay_check(world, free, q0, r, res, rad, rng):
    """Every move is sound: sampled goal-region points (and the goal) give a valid state."""
    q = q0.copy()
    for mv in res.moves:
        before = check_network(world, q, r, sight_range=rad)
        ignore = set(before.disconnected_units) - ({mv.unit} if mv.unit is not None else set())
        assert np.allclose(mv.path[0], q[mv.vehicle])
        assert np.allclose(mv.path[-1], mv.goal)
        assert mv.goal_region.distance(Point(mv.goal)) < 1e-9
        assert path_is_free(free, mv.path)
        assert mv.motion_cost == pytest.approx(path_length(mv.path), abs=1e-6)
        for p in np.vstack([sample_in(mv.goal_region, 25, rng), mv.goal[None, :]]):
            trial = q.copy()
            trial[mv.vehicle] = p
            assert brute_valid(free, trial, r, rad, ignore), (mv.vehicle, p)
        q[mv.vehicle] = mv.goal
    assert np.allclose(q, res.vehicles)
    assert res.recoverable == brute_valid(free, q, r, rad)
    final = check_network(world, q, r, sight_range=rad)
    assert set(res.remaining) == set(final.disconnected_units)


@pytest.mark.slow
@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 6), m=st.integers(1, 8),
       ranged=st.booleans(), piece=st.sampled_from(["largest", "cheapest"]))
def test_recovery_is_sound(seed, n, m, ranged, piece):
    rad = 25.0 + seed % 40 if ranged else None
    rng, world, free, q, r = _state(seed, n, m, rad)
    res = recover(world, q, r, sight_range=rad, piece=piece)
    _replay_check(world, free, q, r, res, rad, rng)


@pytest.mark.slow
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 5), m=st.integers(1, 7),
       ranged=st.booleans())
def test_recovery_is_complete_against_grid_search(seed, n, m, ranged):
    rad = 25.0 + seed % 40 if ranged else None
    rng, world, free, q, r = _state(seed, n, m, rad)
    chk = check_network(world, q, r, sight_range=rad)
    assume(chk.disconnected_units)  # only states with something to recover
    j = chk.disconnected_units[0]
    ignore = set(chk.disconnected_units) - {j}
    exists = any(_grid_feasible(free, q, r, i, ignore, rad)[1].any() for i in range(n))
    res = recover(world, q, r, sight_range=rad)
    served_first = bool(res.moves) and res.moves[0].unit == j
    if exists:
        assert served_first, "a single move exists on the grid but recovery found none"
    if not served_first:
        # no move at all for j: the exact regions are empty for every vehicle
        assert all(feasible_region(world, q, r, i, [j], sight_range=rad, check=chk).area < 1e-6
                   for i in range(n))


def test_cut_vertex_can_repair():
    """Vehicle 1 is the only link between vehicles 0 and 2 (a cut vertex of G_A), so the
    dissertation's candidate filter drops it; yet it is the only vehicle that can repair the
    network, from a spot that sees both sides and the unit."""
    world = World.from_polygons(box(0, 0, 100, 100), [
        box(48, 0, 52, 60),        # wall between vehicles 0 and 2
        box(0, 20, 42, 24),        # shelves: units 0 and 1 are seen only from below them
        box(58, 20, 100, 24),
        box(62, 88, 66, 94),       # hides unit 2 from vehicle 1
        box(60, 40, 100, 44),      # hides unit 2 from the gap beside vehicle 2's shelf
    ])
    free = box(0, 0, 100, 100).difference(shapely.union_all(list(world.obstacles)))
    q = np.array([[44.0, 10.0], [50.0, 90.0], [56.0, 10.0]])
    r = np.array([[5.0, 5.0], [95.0, 5.0], [95.0, 95.0]])
    chk = check_network(world, q, r)
    assert chk.relay[0, 1] and chk.relay[1, 2] and not chk.relay[0, 2]
    assert chk.disconnected_units == (2,)
    assert chk.hard_constrained == ((0,), (), (1,))
    # the dissertation's line 6: λ₂ of G_A without vehicle 1 is 0, so vehicle 1 is dropped
    assert laplacian_lambda2(chk.relay[np.ix_([0, 2], [0, 2])]) == 0.0
    # the exact regions: nobody but vehicle 1 can do it (checked on a grid by brute force)
    for i in (0, 2):
        assert feasible_region(world, q, r, i, [2], check=chk).is_empty
        assert not _grid_feasible(free, q, r, i, set(), None)[1].any()
    res = recover(world, q, r)
    assert res.recoverable
    assert [m.vehicle for m in res.moves] == [1]
    _replay_check(world, free, q, r, res, None, np.random.default_rng(0))


@pytest.mark.slow
@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_planner_is_shortest_against_sampled_visibility_graph(seed):
    rng = np.random.default_rng(seed)
    world, free = random_world(rng)
    s = free_points(free, 1, rng)[0]
    c = free_points(free, 1, rng)[0]
    goal = box(*(c - rng.uniform(2, 10)), *(c + rng.uniform(2, 10))).intersection(free)
    goal = max(getattr(goal, "geoms", [goal]), key=lambda g: g.area)
    plan = VisibilityGraphPlanner(world)(s, goal)
    assert plan is not None
    assert path_is_free(free, plan.path)
    assert goal.distance(Point(plan.path[-1])) < 1e-7
    assert plan.cost == pytest.approx(path_length(plan.path), abs=1e-9)
    # reference: visibility graph over start, world vertices and dense goal-outline samples
    ring = goal.exterior
    samples = np.array([ring.interpolate(t).coords[0] for t in np.arange(0, ring.length, 0.25)])
    verts = np.unique(np.asarray(world.vertices), axis=0)
    nodes = np.vstack([s[None, :], verts, samples])
    vis = los(free, nodes, nodes)
    d = np.hypot(*(nodes[:, None, :] - nodes[None, :, :]).transpose(2, 0, 1))
    g = nx.Graph()
    g.add_weighted_edges_from((a, b, d[a, b]) for a, b in zip(*np.nonzero(np.triu(vis, 1))))
    lengths = nx.single_source_dijkstra_path_length(g, 0)
    if goal.covers(Point(s)):
        ref = 0.0
    else:
        ref = min(lengths.get(k, np.inf) for k in range(1 + len(verts), len(nodes)))
    assert plan.cost <= ref + 1e-6


def test_region_cost_bounds():
    world = World.from_polygons(box(0, 0, 100, 100), [box(40, 10, 60, 80)])
    planner = VisibilityGraphPlanner(world)
    a, b = box(5, 40, 15, 50), box(85, 40, 95, 50)
    # round the wall's corners: (15, 40) → (40, 10) → (60, 10) → (85, 40), or the same on top
    expected = np.hypot(25, 30) + 20 + np.hypot(25, 30)
    assert planner.region_cost(a, b) == pytest.approx(expected, rel=1e-9)
    assert planner.region_cost(a, box(10, 45, 30, 60)) == 0.0
    assert planner.region_cost(a, box(20, 40, 30, 50)) == pytest.approx(5.0)
    # the lower bound: never shorter than the straight-line gap
    assert planner.region_cost(a, b) >= a.distance(b)


def test_already_valid_needs_no_move_and_bad_piece_raises():
    world = World.from_polygons(box(0, 0, 10, 10), [])
    res = recover(world, [[1, 1]], [[9, 9]])
    assert res.recoverable and res.moves == () and res.remaining == ()
    with pytest.raises(SightlinkError, match="piece"):
        recover(world, [[1, 1]], [[9, 9]], piece="smallest")
    with pytest.raises(SightlinkError, match="free space"):
        recover(World.from_polygons(box(0, 0, 10, 10), [box(4, 4, 6, 6)]), [[5, 5]], [[1, 1]])


def test_split_relay_network_is_rejoined_by_one_move():
    # no unit is lost, but the wall splits the vehicles: one of them must move into sight
    world = World.from_polygons(box(0, 0, 100, 100), [box(45, 0, 55, 60)])
    free = box(0, 0, 100, 100).difference(box(45, 0, 55, 60))
    q = np.array([[20.0, 20.0], [80.0, 20.0]])
    r = np.array([[10.0, 10.0], [90.0, 10.0]])
    res = recover(world, q, r)
    assert not res.initial.relay_connected and res.initial.disconnected_units == ()
    assert res.recoverable and len(res.moves) == 1 and res.moves[0].unit is None
    _replay_check(world, free, q, r, res, None, np.random.default_rng(1))


@pytest.mark.slow
def test_car_like_rrtstar_plugs_in_as_the_planner():
    from planning.recovery import CarLikePlanner

    world = World.from_polygons(box(0, 0, 100, 100), [box(45, 0, 55, 60)])
    free = box(0, 0, 100, 100).difference(box(45, 0, 55, 60))
    q = np.array([[20.0, 20.0], [80.0, 20.0]])
    r = np.array([[10.0, 10.0], [90.0, 10.0]])
    res = recover(world, q, r, planner=CarLikePlanner(world, iterations=400, seed=1))
    assert res.recoverable and len(res.moves) == 1
    mv = res.moves[0]
    assert mv.goal_region.distance(Point(mv.goal)) < 1e-6
    # the RRT* path ends inside the goal region, so the moved state is valid
    trial = q.copy()
    trial[mv.vehicle] = mv.goal
    assert brute_valid(free, trial, r)
    # and its cost is no shorter than the exact shortest path for a point robot
    exact = recover(world, q, r).moves[0].motion_cost
    assert mv.motion_cost >= exact - 1e-6


@pytest.mark.parametrize("name,rad,seed", [("cluttered", 40.0, 11), ("urban", None, 12),
                                           ("urban", 60.0, 13)])
def test_recovery_on_builtin_worlds_is_sound(name, rad, seed):
    from planning.loaders import load_world

    world = load_world(name)
    free = world.free_space
    rng = np.random.default_rng(seed)
    q, r = chained_fleet(free, world.bounds, 6, 12, rad, 3, rng)
    res = recover(world, q, r, sight_range=rad)
    assert res.initial.disconnected_units
    _replay_check(world, free, q, r, res, rad, rng)
