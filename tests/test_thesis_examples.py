"""The worked examples of the dissertation: Fig. 2.2–2.3 (relay chains and trees, §2.4–2.5)
and Fig. 3.7 (single-vehicle recovery, Algorithm 5, §3.6).

The figures number the cells of a small grid from the operator's cell 0; their geometry is
not given in the text, so the fixture is the smallest world with that numbering: a 5 × 2 grid
of 1 m cells (0–4 the bottom row, 5–9 the top row), no obstacles, the line-of-sight model
f_C = d² with a 2.3 m range, so that links join cells at most two apart. The answers below
are worked by hand on that grid and checked against an independent brute force. Fig. 3.7's
positions are not given either; its fixture rebuilds the structure the text states (four
vehicles in a path whose inner two are cut vertices, six units, E strayed beyond vehicle 4)
in an open field with a 20 m range, and checks the text's conclusions.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import shapely

from planning.linkmodel import LinkModel
from planning.relaymap import CommunicationMap, make_grid
from planning.relaytree import relay_tree, tree_costs
from planning.world import World

MODEL = LinkModel("los", alpha=1.0, range=2.3)


@pytest.fixture(scope="module")
def grid_world():
    world = World.from_polygons(shapely.box(0, 0, 5, 2), name="fig-2.2")
    grid = make_grid(world, 1.0)
    return world, grid


def cell(k: int) -> tuple[float, float]:
    return (k % 5 + 0.5, k // 5 + 0.5)


def test_grid_numbering_is_the_figures(grid_world):
    _, grid = grid_world
    assert grid.n == 10
    assert np.allclose(grid.points, [cell(k) for k in range(10)])


def test_fig_2_2_node_2_reaches_cost_2_through_node_1(grid_world):
    """Fig. 2.2(d): node 2 attains its optimal cost 2 one layer down, through node 1."""
    world, grid = grid_world
    cmap = CommunicationMap.build(world, cell(0), MODEL, grid, 2)
    assert cmap.dist[0, 2] == pytest.approx(4.0)  # straight from the operator: d = 2
    assert cmap.dist[1, 2] == pytest.approx(2.0)  # operator -> 1 -> 2: 1 + 1
    assert cmap.parent[1, 2] == 1
    assert cmap.dist[2, 2] == pytest.approx(2.0)  # a further relay cannot do better
    chain = cmap.chain(cell(4), 2)  # the far unit: operator -> 2 -> 4 (4 + 4) or -> 1 -> 3 -> 4 (1 + 4 + 1)
    assert chain.feasible and chain.cost == pytest.approx(6.0) and chain.relays_used == 2


def _brute_tree(op_to, unit_from, relay_links, relays, p) -> float:
    """Cheapest tree by trying every parent for every node (units are leaves, eq. 2.9)."""
    nodes = [("u", i) for i in range(p)] + [("r", g) for g in relays]
    best = math.inf
    choices = []
    for kind, x in nodes:
        opts = [("op", None)] + [("r", g) for g in relays if not (kind == "r" and g == x)]
        choices.append(opts)
    for parents in itertools.product(*choices):
        cost, ok = 0.0, True
        par = {}
        for (kind, x), (pk, px) in zip(nodes, parents):
            if pk == "op":
                c = op_to[(kind, x)]
            else:
                c = relay_links[(px, (kind, x))]
            if not math.isfinite(c):
                ok = False
                break
            cost += c
            par[(kind, x)] = (pk, px)
        if not ok:
            continue
        for start in nodes:  # every node must reach the operator without a cycle
            seen, at = set(), start
            while at[0] != "op":
                if at in seen:
                    ok = False
                    break
                seen.add(at)
                at = par[at]
            if not ok:
                break
        if ok:
            best = min(best, cost)
    return best


def test_fig_2_3_candidate_trees_and_the_optimum(grid_world):
    """Fig. 2.3: operator at cell 0, units at cells 4 and 9, m = 2 relays.

    By hand: with the relays on {1, 2} the tree is 0→1→2, 2→4, 2→9 of cost 1 + 1 + 4 + 5 = 11;
    on {2, 3} it is 0→2→3, 3→4, 3→9 of cost 4 + 1 + 1 + 2 = 8. The optimum over every pair of
    relay cells is 8 too (an independent brute force over all parent choices agrees).
    """
    world, grid = grid_world
    candidates = [k for k in range(10) if k not in (0, 4, 9)]
    points = grid.points[candidates]
    units = np.array([cell(4), cell(9)])
    costs = tree_costs(world, cell(0), units, MODEL, points)

    def idx(k):
        return candidates.index(k)

    def tree_cost_of(relay_cells):
        rel = [idx(k) for k in relay_cells]
        op_to = {("u", i): costs.op_unit[i] for i in range(2)} | {("r", g): costs.op_grid[g] for g in rel}
        links = {}
        for g in rel:
            for i in range(2):
                links[(g, ("u", i))] = costs.grid_unit[g, i]
            for h in rel:
                if h != g:
                    links[(g, ("r", h))] = costs.grid_grid[g, h]
        return _brute_tree(op_to, None, links, rel, 2)

    assert tree_cost_of([1, 2]) == pytest.approx(11.0)
    assert tree_cost_of([2, 3]) == pytest.approx(8.0)
    brute = min(tree_cost_of(list(pair)) for r in range(3) for pair in itertools.combinations(candidates, r))
    for method in ("enumerate", "exact"):
        tree = relay_tree(world, cell(0), units, MODEL, points, 2, method, costs)
        assert tree.feasible and tree.cost == pytest.approx(brute) and tree.cost == pytest.approx(8.0)
        assert tree.relays_used == 2


# --------------------------------------------------------------------- Fig. 3.7 (Algorithm 5)
#: four vehicles in a path 2 – 1 – 3 – 4 (1 and 3 cut vertices), six units A–F, range 20 m;
#: unit E has strayed just out of the range of vehicle 4
FIG37_VEHICLES = [(25, 50), (10, 50), (40, 50), (55, 50)]          # vehicles 1, 2, 3, 4
FIG37_UNITS = [(10, 60), (25, 40), (40, 62), (55, 62), (75.5, 50), (47, 40)]  # A, B, C, D, E, F
E = 4


def test_fig_3_7_candidates_and_goal_regions():
    """Fig. 3.7: E is disconnected; moving vehicle 1 or 3 would split the others, so the
    candidates are 2 and 4; vehicle 2's goal region is where E and 4 are both seen ("E, 4"),
    vehicle 4's where E and 3 are ("E, 3")."""
    from shapely.geometry import Point

    from planning.network import check_network
    from planning.recovery import recover

    world = World.from_polygons(shapely.box(0, 0, 100, 100), name="fig-3.7")
    before = check_network(world, FIG37_VEHICLES, FIG37_UNITS, sight_range=20.0)
    assert before.disconnected_units == (E,) or list(before.disconnected_units) == [E]
    res = recover(world, FIG37_VEHICLES, FIG37_UNITS, sight_range=20.0)
    assert res.recoverable and len(res.moves) == 1
    move = res.moves[0]
    assert move.unit == E
    regions = {c.vehicle: c.region for c in move.candidates}
    assert regions.get(0) is None or regions[0].area == 0  # vehicle 1: a cut vertex, no region
    assert regions.get(2) is None or regions[2].area == 0  # vehicle 3: likewise
    assert {v for v, g in regions.items() if g is not None and g.area > 0} == {1, 3}
    seen_by = lambda p: Point(p).buffer(20.0, quad_segs=64)  # noqa: E731 - a disc of the range
    e, v3, v4 = seen_by(FIG37_UNITS[E]), seen_by(FIG37_VEHICLES[2]), seen_by(FIG37_VEHICLES[3])
    # vehicle 2 ("E, 4"): inside what E sees and what 3 or 4 sees, and it holds the E–4 lens
    assert regions[1].difference(e.intersection(v3.union(v4))).area < 1e-6 * regions[1].area
    assert regions[1].covers(Point(65, 50))
    # vehicle 4 ("E, 3"): the lens of E and 3
    assert regions[3].difference(e.intersection(v3)).area < 1e-6 * regions[3].area
    assert regions[3].covers(Point(57.5, 50))
    # the cheaper of the two moves is made: vehicle 4 only steps into the lens beside it
    assert move.vehicle == 3 and move.motion_cost < 5.0
