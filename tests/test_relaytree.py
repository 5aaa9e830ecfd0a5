"""Relay trees: the exact DP equals Algorithm 2 (every relay set + Edmonds) on small cases.

Algorithm 2 is itself checked against a third, independent brute force on the tiniest cases:
every assignment of a parent to every node of every relay set, networkx not involved.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from helpers import free_points, random_world, ref_visible
from planning.errors import SightlinkError
from planning.linkmodel import LinkModel
from planning.relaymap import make_grid
from planning.relaytree import TreeCosts, relay_tree, relay_tree_enumerate, relay_tree_exact, tree_costs


def random_costs(seed: int, n: int, p: int, density: float) -> TreeCosts:
    """Random symmetric link costs with missing links (inf), integer-free to avoid ties."""
    rng = np.random.default_rng(seed)

    def draw(shape):
        c = rng.uniform(1.0, 10.0, shape)
        return np.where(rng.random(shape) < density, c, np.inf)

    gg = draw((n, n))
    gg = np.triu(gg, 1)
    gg = gg + gg.T
    gg[gg == 0] = np.inf
    np.fill_diagonal(gg, np.inf)
    return TreeCosts(op_grid=draw(n), op_unit=draw(p) * 3, grid_unit=draw((n, p)), grid_grid=gg)


def tree_cost(costs: TreeCosts, edges, p: int) -> float:
    """Cost of a tree given as edges in the tree node numbering, and a validity check."""
    total = 0.0
    parents = {}
    for a, b in edges:
        assert b != 0, "nothing enters the operator"
        assert not (1 <= a <= p), "units are leaves"
        assert b not in parents, "one parent per node"
        parents[b] = a
        if a == 0:
            total += costs.op_unit[b - 1] if b <= p else costs.op_grid[b - p - 1]
        else:
            total += costs.grid_unit[a - p - 1, b - 1] if b <= p else costs.grid_grid[a - p - 1, b - p - 1]
    for u in range(1, p + 1):  # every unit hangs from the operator
        seen, v = set(), u
        while v != 0:
            assert v in parents and v not in seen
            seen.add(v)
            v = parents[v]
    return total


def brute_force(costs: TreeCosts, M: int) -> float:
    """Every relay set, every parent choice per node: the least valid tree cost."""
    n, p = len(costs.op_grid), len(costs.op_unit)
    best = math.inf
    for k in range(min(M, n) + 1):
        for rel in itertools.combinations(range(n), k):
            nodes = list(range(1, p + 1)) + [p + 1 + g for g in rel]
            parents = [0] + [p + 1 + g for g in rel]
            for choice in itertools.product(parents, repeat=len(nodes)):
                edges = [(a, b) for a, b in zip(choice, nodes) if a != b]
                if len(edges) < len(nodes):
                    continue
                try:
                    c = tree_cost(costs, edges, p)
                except AssertionError:
                    continue
                best = min(best, c)
    return best


@pytest.mark.parametrize("seed", range(6))
def test_enumerate_matches_brute_force(seed):
    costs = random_costs(seed, n=4, p=2, density=0.6)
    edges = relay_tree_enumerate(costs, 2)
    want = brute_force(costs, 2)
    if edges is None:
        assert math.isinf(want)
    else:
        assert np.isclose(tree_cost(costs, edges, 2), want, rtol=1e-12)


@pytest.mark.parametrize("seed", range(40))
def test_exact_equals_algorithm_2_random_costs(seed):
    rng = np.random.default_rng(1000 + seed)
    n, p, M = int(rng.integers(3, 10)), int(rng.integers(1, 4)), int(rng.integers(0, 4))
    costs = random_costs(seed, n, p, density=float(rng.uniform(0.3, 0.9)))
    ref = relay_tree_enumerate(costs, M)
    got = relay_tree_exact(costs, M)
    assert (ref is None) == (got is None), (n, p, M)
    if ref is not None:
        c_ref, c_got = tree_cost(costs, ref, p), tree_cost(costs, got, p)
        assert np.isclose(c_got, c_ref, rtol=1e-9), (n, p, M, c_got, c_ref)
        assert len({x for e in got for x in e if x > p}) <= M


@pytest.mark.parametrize("kind", ["los", "radio", "logdistance"])
@pytest.mark.parametrize("seed", [21, 22])
def test_exact_equals_algorithm_2_in_worlds(kind, seed):
    world = random_world(seed, n_obstacles=4)
    model = {"los": LinkModel("los", range=55.0), "radio": LinkModel("radio", gamma=30.0, range=60.0),
             "logdistance": LinkModel("logdistance", sensitivity_dbm=-63.0, antenna_gain_db=0.0)}[kind]
    grid = make_grid(world, 25.0)
    rng = np.random.default_rng(seed)
    s = free_points(world, 1, rng)[0]
    units = free_points(world, 3, rng)
    for M in (1, 2, 3):
        a = relay_tree(world, s, units, model, grid.points, M, method="enumerate")
        b = relay_tree(world, s, units, model, grid.points, M, method="exact")
        assert a.feasible == b.feasible
        if a.feasible:
            assert np.isclose(a.cost, b.cost, rtol=1e-9)
            assert b.relays_used <= M
            # the reported links are real, joined up, and their costs are what they say
            assert np.isclose(b.link_costs.sum(), b.cost)
            if kind == "los":
                assert all(ref_visible(world, x, y) for x, y in b.links)
                np.testing.assert_allclose(b.link_costs, [np.sum((y - x) ** 2) for x, y in b.links])


def test_tree_with_one_unit_is_the_chain():
    from planning.relaymap import CommunicationMap

    world = random_world(31, n_obstacles=5)
    model = LinkModel("los", range=50.0)
    grid = make_grid(world, 10.0)
    rng = np.random.default_rng(31)
    s = free_points(world, 1, rng)[0]
    cmap = CommunicationMap.build(world, s, model, grid, 4)
    for r in free_points(world, 4, rng):
        for M in (0, 2, 4):
            t = relay_tree(world, s, [r], model, grid.points, M)
            c = cmap.chain(r, M)
            assert t.feasible == c.feasible
            if c.feasible:
                assert np.isclose(t.cost, c.cost, rtol=1e-9)


def test_tree_bad_inputs():
    world = random_world(32, n_obstacles=3)
    grid = make_grid(world, 20.0)
    inside = np.asarray(world.obstacles[0].representative_point().coords[0])
    m = LinkModel()
    with pytest.raises(SightlinkError, match="free space"):
        relay_tree(world, inside, [[50, 50]], m, grid.points, 1)
    with pytest.raises(SightlinkError, match="unit"):
        tree_costs(world, grid.points[0], [inside], m, grid.points)
    with pytest.raises(SightlinkError):
        relay_tree(world, grid.points[0], [grid.points[1]], m, grid.points, -1)
    with pytest.raises(SightlinkError):
        relay_tree(world, grid.points[0], np.zeros((0, 2)), m, grid.points, 1)
