"""Construction plans from an activity graph (dissertation §4.3.1, §4.5, Algorithm 7).

Problem
    An activity graph G = (V, E) is a CPM graph without times: an edge (u, v) means u must
    be finished before v starts. A *plan* is an order of all activities that keeps every
    edge (a topological order, [KS74]); Algorithm 7 cuts a plan into *queues* Q_t of
    activities that run in parallel: it walks the plan and closes the current queue as soon
    as the next activity has a parent inside it.

Algorithms
    :func:`topological_orders` yields every topological order lazily in lexicographic order
    of the activities' positions in the scenario (the Varol-Rotem backtracking of [VR81]
    with the set of available activities kept sorted), O(n) amortised work per order
    beyond the first; :func:`count_orders` counts them exactly without listing them by a
    dynamic programme over the subsets of finished activities, O(2^n · n) (refused above
    ``max_activities``). :func:`activity_queues` is Algorithm 7 without the scheduling
    call, O(|π| + |E|).

The dummy start and finish activities S and F of §4.5 are implicit: an activity without
parents is a child of S, one without children a parent of F.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import lru_cache

from planning.errors import SightlinkError, TooLarge

__all__ = ["ActivityGraph", "Plan", "activity_queues", "count_orders", "find_cycle", "make_plans",
           "topological_orders"]


@dataclass(frozen=True)
class ActivityGraph:
    """Activities (names, in the scenario's order) and their parents."""

    names: tuple[str, ...]
    parents: tuple[tuple[str, ...], ...]  # parents[i] = the names activity i waits for

    def __post_init__(self) -> None:
        known = set(self.names)
        if len(known) != len(self.names):
            dup = next(n for n in self.names if self.names.count(n) > 1)
            raise SightlinkError(f"activity {dup!r} is defined twice")
        for name, ps in zip(self.names, self.parents):
            for p in ps:
                if p not in known:
                    raise SightlinkError(f"activity {name!r}: parent {p!r} is not an activity")
                if p == name:
                    raise SightlinkError(f"activity {name!r} is its own parent")
        cycle = find_cycle(self)
        if cycle:
            raise SightlinkError("the activity graph has a cycle: " + " -> ".join(cycle))

    @property
    def n(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def parent_masks(self) -> tuple[int, ...]:
        """Bit mask of each activity's parents (bit i = activity i)."""
        pos = {n: i for i, n in enumerate(self.names)}
        return tuple(sum(1 << pos[p] for p in ps) for ps in self.parents)


def find_cycle(graph: ActivityGraph) -> list[str]:
    """A cycle of the graph as a list of names (first repeated last), or [] when it is acyclic."""
    pos = {n: i for i, n in enumerate(graph.names)}
    children: list[list[int]] = [[] for _ in graph.names]
    for i, ps in enumerate(graph.parents):
        for p in ps:
            if p in pos:
                children[pos[p]].append(i)
    state = [0] * graph.n  # 0 new, 1 on the stack, 2 done
    for root in range(graph.n):
        if state[root]:
            continue
        stack = [(root, iter(children[root]))]
        path = [root]
        state[root] = 1
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                state[node] = 2
                stack.pop()
                path.pop()
            elif state[nxt] == 1:
                k = path.index(nxt)
                return [graph.names[j] for j in path[k:]] + [graph.names[nxt]]
            elif state[nxt] == 0:
                state[nxt] = 1
                stack.append((nxt, iter(children[nxt])))
                path.append(nxt)
    return []


def topological_orders(graph: ActivityGraph) -> Iterator[tuple[str, ...]]:
    """Every topological order of the graph, lazily, in lexicographic order of positions."""
    masks = graph.parent_masks()
    n = graph.n
    order: list[int] = []

    def rec(done: int) -> Iterator[tuple[str, ...]]:
        if len(order) == n:
            yield tuple(graph.names[i] for i in order)
            return
        for i in range(n):
            if not (done >> i) & 1 and masks[i] & done == masks[i]:
                order.append(i)
                yield from rec(done | (1 << i))
                order.pop()

    yield from rec(0)


def count_orders(graph: ActivityGraph, max_activities: int = 24) -> int:
    """The number of topological orders (linear extensions), O(2^n · n) over reachable subsets."""
    if graph.n > max_activities:
        raise TooLarge("activities for counting orders", graph.n, max_activities, "",
                       parameter="max_activities", hint="list a limited number of plans instead")
    masks = graph.parent_masks()
    n = graph.n
    full = (1 << n) - 1

    @lru_cache(maxsize=None)
    def ways(done: int) -> int:
        if done == full:
            return 1
        return sum(ways(done | (1 << i)) for i in range(n)
                   if not (done >> i) & 1 and masks[i] & done == masks[i])

    total = ways(0)
    ways.cache_clear()
    return total


def activity_queues(order: Sequence[str], graph: ActivityGraph) -> tuple[tuple[str, ...], ...]:
    """Algorithm 7: partition a plan into queues Q_t of activities run in parallel.

    An activity joins the open queue when all its parents are visited (scheduled in an
    earlier queue); otherwise the open queue is scheduled first and the activity opens the
    next one.
    """
    parents = dict(zip(graph.names, graph.parents))
    visited: set[str] = set()
    queues: list[tuple[str, ...]] = []
    q: list[str] = []
    for u in order:
        if u not in parents:
            raise SightlinkError(f"plan names an unknown activity {u!r}")
        if not all(p in visited for p in parents[u]):
            queues.append(tuple(q))
            visited.update(q)
            q = []
            if not all(p in visited for p in parents[u]):
                raise SightlinkError(f"plan order breaks precedence at {u!r}")
        q.append(u)
    if q:
        queues.append(tuple(q))
    return tuple(queues)


@dataclass(frozen=True)
class Plan:
    """One plan: its number (1-based, in generation order), order and queues."""

    number: int
    order: tuple[str, ...]
    queues: tuple[tuple[str, ...], ...]

    @property
    def name(self) -> str:
        return f"P{self.number}"

    @property
    def partition(self) -> tuple[frozenset[str], ...]:
        """The queues as sets: plans with equal partitions simulate alike."""
        return tuple(frozenset(q) for q in self.queues)


def make_plans(graph: ActivityGraph, limit: int | None = None) -> Iterator[Plan]:
    """The first ``limit`` plans (all when None), lazily, each with its Algorithm 7 queues."""
    for k, order in enumerate(topological_orders(graph), 1):
        if limit is not None and k > limit:
            return
        yield Plan(k, order, activity_queues(order, graph))

