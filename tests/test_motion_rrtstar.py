"""RRT*: valid paths in the goal region, consistent trees, and convergence to the optimum."""

from __future__ import annotations


import networkx as nx
import numpy as np
import pytest
import shapely
from shapely.geometry import LineString

from planning.motion.objectives import PathLength
from planning.motion.rrtstar import GoalRegion, RRTStar
from planning.motion.statespace import make_space
from planning.motion.validity import ValidityChecker
from planning.visibility import visible
from planning.loaders import load_world


def visibility_graph_length(world, a, b) -> float:
    """Shortest free path a -> b for a point: Dijkstra on the visibility graph of the vertices."""
    V = np.vstack([a, b, world.vertices])
    vis = visible(world, V, V)
    d = np.hypot(*(V[:, None, :] - V[None, :, :]).transpose(2, 0, 1))
    g = nx.Graph()
    i, j = np.nonzero(np.triu(vis, 1))
    g.add_weighted_edges_from(zip(i.tolist(), j.tolist(), d[i, j].tolist()))
    return nx.shortest_path_length(g, 0, 1, weight="weight")


def planner(world, kind, radius, goal, seed, start=(8.0, 8.0, 0.0), turning=3.0, **kw):
    space = make_space(kind, turning)
    val = ValidityChecker(world, space, radius)
    return RRTStar(space, val, PathLength(), np.array(start), goal, np.random.default_rng(seed), **kw)


def check_path(world, sol, goal, radius, turning, kind, space=None):
    """Every sampled pose is in free space with the clearance, the path ends in the goal."""
    poses = sol.poses
    assert sol.found and len(poses) >= 2
    assert world.contains(poses[:, :2]).all()
    edges = shapely.union_all([ob.boundary for ob in world.obstacles] + [world.boundary.exterior])
    clear = np.array([edges.distance(shapely.Point(p)) for p in poses[:, :2]])
    assert clear.min() >= radius - 1e-9
    assert world.free_space.covers(LineString(poses[:, :2]))
    assert goal.contains(poses[-1:])[0]
    step = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    assert step.max() <= 0.5 + 1e-9
    if kind != "point":
        assert sol.curvature <= 1 / turning + 1e-12
        # each motion between waypoints: samples equally spaced in arc length turn the
        # heading by at most spacing / r (cusps of reversing paths included)
        space = make_space(kind, turning)
        for a, b in zip(sol.states[:-1], sol.states[1:]):
            st = space.steer(a, b)
            dense, _ = st.interpolate(0.05)
            spacing = st.length[0] / max(len(dense) - 1, 1)
            dth = np.abs(np.angle(np.exp(1j * np.diff(dense[:, 2]))))
            assert (dth <= spacing / turning * (1 + 1e-6) + 1e-9).all()
        # the sampled poses are those motions: the waypoints appear among them in order
        for w in sol.states:
            assert np.hypot(*(poses[:, :2] - w[:2]).T).min() < 1e-6


@pytest.mark.parametrize("kind", ["point", "dubins", "reedsshepp"])
@pytest.mark.slow
def test_paths_are_valid_and_end_in_the_goal(kind):
    world = load_world("urban")
    goal = GoalRegion.point(230, 170, 4.0)
    p = planner(world, kind, 1.0, goal, seed=2)
    p.solve(iterations=1500 if kind == "point" else 900)
    sol = p.solution()
    check_path(world, sol, goal, 1.0, 3.0, kind)
    # the shortcut path is no longer than the tree's branch
    assert sol.length <= p.best_cost()[0] + 1e-9


@pytest.mark.slow
def test_polygon_goal_region():
    world = load_world("urban")
    region = shapely.Polygon([(200, 120), (235, 120), (235, 130), (200, 130)])
    goal = GoalRegion.region(region)
    p = planner(world, "dubins", 0.5, goal, seed=4)
    p.solve(iterations=900)
    sol = p.solution()
    check_path(world, sol, goal, 0.5, 3.0, "dubins")
    assert region.covers(shapely.Point(sol.poses[-1, :2]))


def test_tree_labels_are_consistent_after_rewiring():
    world = load_world("field")
    p = planner(world, "dubins", 0.0, GoalRegion.point(90, 90, 3), seed=7)
    p.solve(iterations=700)
    n = p.n
    assert p.rewires > 0
    # recompute every label from the root through the stored parents and exact steering
    for v in range(1, n):
        par = p.parent[v, 0]
        arc = p.space.steer(p.states[par], p.states[v]).length[0]
        assert p.arc[v, 0, 0] == pytest.approx(arc, abs=1e-9)
        assert p.cost[v, 0, 0] == pytest.approx(p.cost[par, 0, 0] + arc, abs=1e-6)
        assert v in p.children[0][par]
    assert sum(len(c) for c in p.children[0][:n]) == n - 1


def test_same_seed_same_path():
    world = load_world("field")
    goal = GoalRegion.point(90, 90, 3)
    a = planner(world, "dubins", 0.0, goal, seed=3)
    b = planner(world, "dubins", 0.0, goal, seed=3)
    a.solve(iterations=300)
    b.solve(iterations=300)
    np.testing.assert_array_equal(a.states[: a.n], b.states[: b.n])


def test_no_path_within_a_tiny_budget():
    world = load_world("urban")
    p = planner(world, "dubins", 0.0, GoalRegion.point(230, 170, 2), seed=0)
    p.solve(iterations=3)
    assert not p.solution().found


@pytest.mark.slow
def test_point_robot_cost_approaches_the_visibility_graph_optimum():
    world = load_world("urban")
    start, goal_xy, tol = np.array([10.0, 10.0]), np.array([230.0, 170.0]), 2.0
    optimum = visibility_graph_length(world, start, goal_xy) - tol  # reaching the disc suffices
    goal = GoalRegion.point(*goal_xy, tol)
    early, late, final = [], [], []
    for seed in range(3):
        p = planner(world, "point", 0.0, goal, seed=seed, start=(*start, 0.0))
        p.solve(iterations=400)
        c400 = p.best_cost()[0]
        p.solve(iterations=2600)
        c3000 = p.best_cost()[0]
        assert c3000 <= c400 + 1e-9  # anytime: the best cost never gets worse
        early.append(c400)
        late.append(c3000)
        final.append(p.solution().length)
    assert min(early + late + final) >= optimum - 1e-6  # nothing beats the true optimum
    gap_early = np.mean(early) / optimum - 1
    gap_late = np.mean(late) / optimum - 1
    assert gap_late < gap_early
    assert gap_late < 0.05
    assert np.mean(final) / optimum - 1 < 0.02


def test_tree_keeps_growing_after_every_indexed_neighbour_is_removed():
    """Algorithm 14 may remove every node near a sample; the root still serves as nearest."""
    world = load_world("field")
    p = planner(world, "dubins", 0.0, GoalRegion.point(90, 90, 3), seed=2)
    p.solve(iterations=200)
    for child in list(p.children[0][0]):
        p.remove_subtree(child)
    assert p.alive[: p.n].sum() == 1
    i, st = p.nearest(np.array([50.0, 20.0, 0.0]))
    assert i == 0 and st.length[0] > 0
    p.solve(iterations=50)
    assert p.alive[: p.n].sum() > 1
