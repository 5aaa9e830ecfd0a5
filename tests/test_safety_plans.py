"""Plans of an activity graph: topological orders against brute force, Algorithm 7's queues."""

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning.errors import SightlinkError
from planning.safety.plans import ActivityGraph, activity_queues, count_orders, make_plans, topological_orders


@st.composite
def dags(draw, max_n=7):
    n = draw(st.integers(1, max_n))
    names = tuple(f"A{i}" for i in range(n))
    rank = draw(st.permutations(list(range(n))))  # a hidden topological rank: always acyclic
    parents = tuple(tuple(names[j] for j in range(n) if rank[j] < rank[i] and draw(st.booleans()))
                    for i in range(n))
    return ActivityGraph(names, parents)  # listed in index order, not in rank order


def brute(graph):
    parents = dict(zip(graph.names, graph.parents))
    out = []
    for p in itertools.permutations(graph.names):
        pos = {v: k for k, v in enumerate(p)}
        if all(pos[u] < pos[v] for v in p for u in parents[v]):
            out.append(p)
    return out


@settings(max_examples=60, deadline=None)
@given(dags())
def test_orders_match_brute_force(graph):
    orders = list(topological_orders(graph))
    ref = brute(graph)
    assert sorted(orders) == sorted(ref)
    assert len(set(orders)) == len(orders)
    assert count_orders(graph) == len(ref)


@settings(max_examples=60, deadline=None)
@given(dags())
def test_queues_respect_precedence(graph):
    parents = dict(zip(graph.names, graph.parents))
    for plan in make_plans(graph, limit=50):
        qs = plan.queues
        assert tuple(a for q in qs for a in q) == plan.order  # a partition of the plan, in order
        earlier = set()
        for k, q in enumerate(qs):
            for a in q:
                assert set(parents[a]) <= earlier  # parents finished in an earlier queue
            if k + 1 < len(qs):
                # Algorithm 7 closes a queue only when the next activity has a parent in it
                assert set(parents[qs[k + 1][0]]) & set(q)
            earlier |= set(q)


def test_limit_is_lazy_and_counted():
    # four independent chains of three: 12! / (3!)^4 = 369600 orders
    names, parents = [], []
    for c in range(4):
        for k in range(3):
            names.append(f"c{c}s{k}")
            parents.append((f"c{c}s{k - 1}",) if k else ())
    g = ActivityGraph(tuple(names), tuple(parents))
    assert count_orders(g) == 369600
    assert len(list(make_plans(g, limit=25))) == 25


def test_fig_4_4_graph():
    g = ActivityGraph(("EX1", "EX2", "CP1", "CP2"), ((), (), ("EX1",), ("EX2",)))
    orders = list(topological_orders(g))
    assert len(orders) == 6
    # §4.11.1: π1 = EX1, CP1, EX2, CP2 gives the queues EX1 | CP1+EX2 | CP2
    assert activity_queues(("EX1", "CP1", "EX2", "CP2"), g) == (("EX1",), ("CP1", "EX2"), ("CP2",))
    assert activity_queues(("EX1", "EX2", "CP1", "CP2"), g) == (("EX1", "EX2"), ("CP1", "CP2"))


def test_cycle_and_unknown_parent_are_named():
    with pytest.raises(SightlinkError, match="cycle: a -> b -> c -> a|cycle: b -> c -> a -> b|cycle: c -> a -> b -> c"):
        ActivityGraph(("a", "b", "c"), (("c",), ("a",), ("b",)))
    with pytest.raises(SightlinkError, match="parent 'x'"):
        ActivityGraph(("a",), (("x",),))
