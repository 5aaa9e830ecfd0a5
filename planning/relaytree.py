"""Relay trees for several units (dissertation §2.5, Problem 2 and Algorithm 2).

Problem (MULTI-RELAY MULTI-UNIT): given the operator s, units r_1..r_p and at most M relays
standing on distinct grid nodes, find a tree rooted at s that spans every unit as a leaf, whose
internal nodes other than s are relays, with least cost f_C^T(T) = Σ_{(u,v)∈T} f_C(u, v)
(eq. 2.5). Edges into a unit come from the operator or a relay; nothing enters the operator
(eq. 2.9).

Two solvers, equal on every instance:

:func:`relay_tree_enumerate`
    Algorithm 2 as the dissertation states it: for every set ν of relay nodes build the
    directed graph G_ν of eq. (2.9) and take its minimum arborescence (Edmonds' algorithm,
    networkx), keeping the cheapest (eq. 2.10). The dissertation enumerates sets of exactly M
    nodes; here every size 0..M is enumerated, because a tree may use *at most* M relays and
    an arborescence must span every node it is given. O(Σ_k C(n, k)·(M+p)²), for small cases.

:func:`relay_tree_exact`
    A Steiner-arborescence dynamic programme in the style of Dreyfus and Wagner (1971) with
    the number of relays as an extra dimension. For a unit subset S, a budget j and a root v
    (a grid node, counted as a relay, or the operator), F[S, j, v] is the least cost of an
    arborescence rooted at v whose leaves are exactly the units S, with at most j relays:

        F[{u}, j, v] ⊇ f_C(v, u)                                       (v links the unit)
        F[S, j, v]   ⊇ min_{A ⊂ S} F[A, a, v] + F[S∖A, b, v],  a + b − [v relay] ≤ j   (v branches)
        F[S, j, v]   ⊇ min_w f_C(v, w) + F[S, j − [v relay], w]          (v has one relay child w)

    computed for |S| and j increasing (the one-child step is a min-plus product with the
    n×n cost matrix). The answer is F[U, M, s]. A DP solution may count a relay twice in two
    branches; its edge set then still holds an arborescence of no greater cost and fewer
    relays, which Edmonds' algorithm on those nodes recovers, so the optimum is exact.
    O(3^p·M²·n + 2^p·M·n²) time, O(2^p·M·n) memory.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass, field

from typing import TYPE_CHECKING, Callable

import numpy as np
from numpy.typing import ArrayLike

from planning.errors import BadParameter, SightlinkError, TooLarge
from planning.linkmodel import LinkModel, cost_matrix, link_costs, link_costs_from

if TYPE_CHECKING:
    from planning.world import World

log = logging.getLogger(__name__)

_TIE = 1e-12

# choice codes of the DP
_NONE, _LEAF, _SPLIT, _VIA, _INHERIT = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class Tree:
    """A relay tree (eq. 2.5). Node numbering in `edges`: 0 the operator, 1..p the units,
    p+1+g grid node g. `relays` (r, 2) / `relay_nodes` the relays used; `links` (E, 2, 2)
    and `link_costs` (E,) the edges as (from, to) positions. Infeasible: cost = inf, no edges.
    """

    operator: tuple[float, float]
    units: np.ndarray = field(repr=False)
    max_relays: int = 0
    feasible: bool = False
    cost: float = math.inf
    method: str = "exact"
    relays: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    relay_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    edges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64), repr=False)
    links: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)), repr=False)
    link_costs: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    @property
    def relays_used(self) -> int:
        return len(self.relays)


@dataclass(frozen=True)
class TreeCosts:
    """The link costs a tree solver needs: operator→grid (n,), operator→unit (p,),
    grid→unit (n, p), grid↔grid (n, n, diagonal inf)."""

    op_grid: np.ndarray
    op_unit: np.ndarray
    grid_unit: np.ndarray
    grid_grid: np.ndarray


def tree_costs(world: World, operator: ArrayLike, units: ArrayLike, model: LinkModel, points: np.ndarray,
               grid_grid: np.ndarray | None = None, progress: Callable[[str, float], None] | None = None) -> TreeCosts:
    """Every link cost of the tree problem on grid `points` (checks positions are free).

    `progress`, if given, is called as progress(stage, fraction) while the grid costs are built.
    """
    from planning.world import require_free

    s = require_free(world, operator, "operator")[0]
    U = require_free(world, units, "unit")
    P = np.asarray(points, dtype=float)
    n, p = len(P), len(U)
    op_grid = link_costs_from(world, model, s, P)
    op_unit = link_costs(world, model, np.broadcast_to(s, U.shape), U)
    grid_unit = np.column_stack([link_costs_from(world, model, u, P) for u in U]).reshape(n, p)
    if grid_grid is None:
        from planning.relaymap import DENSE_BYTES

        if n * n * 8 > DENSE_BYTES:
            raise TooLarge("memory of the link costs", n * n * 8, DENSE_BYTES, "bytes",
                           hint=f"a relay tree on {n:,} grid nodes; a larger grid step gives fewer")
        grid_grid = cost_matrix(world, model, P,
                                progress=(lambda f: progress("link costs", f)) if progress else None)
    return TreeCosts(op_grid, op_unit, grid_unit, grid_grid)


def _table_bytes(n: float, units: int, max_relays: int) -> float:
    """The exact solver's tables: 2^units subsets × (M+1) × (n+1) entries of about 25 bytes."""
    return float(2 ** units) * (max_relays + 1) * (n + 1) * 25


def tree_bytes(n: float, units: int, max_relays: int, method: str = "exact") -> float:
    """Estimated peak bytes of a relay tree on n grid nodes: the grid, its dense link costs
    (when relays may be used) and, for the exact method, its tables."""
    need = 32 * n + (8 * n * n if max_relays > 0 else 0)
    return need + (_table_bytes(n, units, max_relays) if method == "exact" else 0)


def relay_tree(world: World, operator: ArrayLike, units: ArrayLike, model: LinkModel, points: np.ndarray,
               max_relays: int, method: str = "exact", costs: TreeCosts | None = None,
               progress: Callable[[str, float], None] | None = None) -> Tree:
    """The least-cost relay tree (Problem 2) on grid `points` with at most `max_relays` relays.

    `method` is ``exact`` (:func:`relay_tree_exact`) or ``enumerate`` (Algorithm 2).

    Raises
    ------
    SightlinkError
        operator or a unit outside free space, no unit, max_relays < 0, unknown method.
    """
    if isinstance(max_relays, bool) or not isinstance(max_relays, (int, np.integer)) or max_relays < 0:
        raise BadParameter("max_relays", max_relays, "a whole number >= 0")
    if method not in ("exact", "enumerate"):
        raise BadParameter("method", method, "exact or enumerate")
    from planning.world import as_points

    U = as_points(units, "unit")
    if len(U) == 0:
        raise SightlinkError("a relay tree needs at least one unit")
    if costs is None:
        costs = tree_costs(world, operator, U, model, points, progress=progress)
    n = len(np.asarray(points).reshape(-1, 2))
    need = _table_bytes(n, len(U), max_relays)
    if method == "exact" and need > (2 << 30):
        raise TooLarge("memory", need, 2 << 30, "bytes",
                       hint=f"the exact tree for {len(U)} units, {max_relays} relays and {n:,} grid nodes; "
                            f"fewer units or relays, or a larger grid step, need less")
    solve = relay_tree_exact if method == "exact" else relay_tree_enumerate
    edges = solve(costs, int(max_relays))
    return _make_tree(world, model, operator, U, np.asarray(points, float), int(max_relays), method, edges, costs)


# ---------------------------------------------------------------------- Algorithm 2
def _digraph(costs: TreeCosts, relay_set) :
    """G_ν of eq. (2.9) as a networkx DiGraph in the tree node numbering."""
    import networkx as nx

    p = len(costs.op_unit)
    G = nx.DiGraph()
    G.add_node(0)
    G.add_nodes_from(range(1, p + 1))
    rel = list(relay_set)
    G.add_nodes_from(p + 1 + g for g in rel)
    for i in range(p):
        if math.isfinite(costs.op_unit[i]):
            G.add_edge(0, 1 + i, weight=float(costs.op_unit[i]))
    for g in rel:
        if math.isfinite(costs.op_grid[g]):
            G.add_edge(0, p + 1 + g, weight=float(costs.op_grid[g]))
        for i in range(p):
            c = costs.grid_unit[g, i]
            if math.isfinite(c):
                G.add_edge(p + 1 + g, 1 + i, weight=float(c))
        for h in rel:
            c = costs.grid_grid[g, h]
            if h != g and math.isfinite(c):
                G.add_edge(p + 1 + g, p + 1 + h, weight=float(c))
    return G


def _arborescence(G) -> tuple[float, list[tuple[int, int]]] | None:
    """Minimum arborescence rooted at node 0 (Edmonds), or None if 0 does not reach all."""
    import networkx as nx

    if len(nx.descendants(G, 0)) != G.number_of_nodes() - 1:
        return None
    if G.number_of_nodes() == 1:
        return 0.0, []
    T = nx.minimum_spanning_arborescence(G, attr="weight")
    edges = list(T.edges())
    return sum(G[u][v]["weight"] for u, v in edges), edges


def relay_tree_enumerate(costs: TreeCosts, max_relays: int) -> list[tuple[int, int]] | None:
    """Algorithm 2: every relay set of size 0..M, minimum arborescence of each, the cheapest.

    Returns the edges (tree node numbering) or None when no tree exists.
    """
    n = len(costs.op_grid)
    best, best_edges = math.inf, None
    for k in range(0, min(max_relays, n) + 1):
        for subset in itertools.combinations(range(n), k):
            found = _arborescence(_digraph(costs, subset))
            if found is not None and found[0] < best * (1 - _TIE):
                best, best_edges = found
    return best_edges


# ---------------------------------------------------------------------- exact DP
def relay_tree_exact(costs: TreeCosts, max_relays: int) -> list[tuple[int, int]] | None:
    """The Dreyfus–Wagner style DP over unit subsets and relay budgets (module docstring).

    Returns the edges (tree node numbering) or None when no tree exists.
    """
    p = len(costs.op_unit)
    n = len(costs.op_grid)
    M = max_relays
    C = costs.grid_grid
    full = (1 << p) - 1
    # F[S] (M+1, n+1): column n is the operator; choice codes and two arguments per entry
    F = np.full((full + 1, M + 1, n + 1), np.inf)
    kind = np.zeros((full + 1, M + 1, n + 1), np.int8)
    arg1 = np.zeros((full + 1, M + 1, n + 1), np.int64)
    arg2 = np.zeros((full + 1, M + 1, n + 1), np.int64)
    cols = np.arange(n + 1)
    for S in sorted(range(1, full + 1), key=lambda m: bin(m).count("1")):
        subsets = []
        if S & (S - 1):
            A = (S - 1) & S
            while A:
                if A < (S ^ A):  # each unordered split once
                    subsets.append(A)
                A = (A - 1) & S
        for j in range(M + 1):
            val = np.full(n + 1, np.inf)
            k_ = np.zeros(n + 1, np.int8)
            a1 = np.zeros(n + 1, np.int64)
            a2 = np.zeros(n + 1, np.int64)

            def offer(cand, code, x1, x2, where=slice(None)):
                cur = val[where]
                better = cand < cur * (1 - _TIE)
                if better.any():
                    idx = cols[where][better]
                    val[idx] = cand[better]
                    k_[idx] = code
                    a1[idx] = x1[better] if isinstance(x1, np.ndarray) else x1
                    a2[idx] = x2[better] if isinstance(x2, np.ndarray) else x2

            if j > 0:  # inherit: at most j-1 relays is at most j
                offer(F[S, j - 1], _INHERIT, 0, 0)
            if not S & (S - 1):  # one unit: a direct link
                u = S.bit_length() - 1
                cand = np.empty(n + 1)
                cand[:n] = costs.grid_unit[:, u] if j >= 1 else np.inf
                cand[n] = costs.op_unit[u]
                offer(cand, _LEAF, u, 0)
            for A in subsets:
                B = S ^ A
                for ja in range(1, j + 1):  # grid roots count themselves in both parts
                    jb = j + 1 - ja
                    if jb < 1 or jb > M:
                        continue
                    offer(F[A, ja, :n] + F[B, jb, :n], _SPLIT, A, ja, slice(0, n))
                for ja in range(0, j + 1):  # the operator is not a relay
                    jb = j - ja
                    offer(F[A, ja, n:] + F[B, jb, n:], _SPLIT, A, ja, slice(n, n + 1))
            if j >= 1 and n:
                w, best = _minplus_rows(C, F[S, j - 1, :n])
                offer(best, _VIA, w, 0, slice(0, n))
            F[S, j], kind[S, j], arg1[S, j], arg2[S, j] = val, k_, a1, a2
            # the operator's one-relay-child step uses this layer's grid values
            if n:
                tot = costs.op_grid + F[S, j, :n]
                w = int(np.argmin(tot))
                if tot[w] < F[S, j, n] * (1 - _TIE):
                    F[S, j, n], kind[S, j, n], arg1[S, j, n] = tot[w], _VIA, w
    if not math.isfinite(F[full, M, n]):
        return None

    edges: list[tuple[int, int]] = []

    def label(v: int) -> int:
        return 0 if v == n else p + 1 + v

    stack = [(full, M, n)]
    while stack:
        S, j, v = stack.pop()
        code = kind[S, j, v]
        if code == _INHERIT:
            stack.append((S, j - 1, v))
        elif code == _LEAF:
            edges.append((label(v), 1 + int(arg1[S, j, v])))
        elif code == _SPLIT:
            A, ja = int(arg1[S, j, v]), int(arg2[S, j, v])
            jb = j - ja + (1 if v < n else 0)
            stack.append((A, ja, v))
            stack.append((S ^ A, jb, v))
        elif code == _VIA:
            w = int(arg1[S, j, v])
            edges.append((label(v), label(w)))
            stack.append((S, j - 1 if v < n else j, w))
        else:  # pragma: no cover - a finite value always has a choice
            raise AssertionError("relay tree DP lost its choice")
    edges = sorted(set(edges))
    children = [c for _, c in edges]
    if len(children) != len(set(children)):
        # a relay used in two branches: the edge set still holds a cheaper valid tree
        log.debug("relay tree: repairing a DP solution that reuses a relay")
        relays = sorted({x - p - 1 for e in edges for x in e if x > p})
        found = _arborescence(_digraph(costs, relays))
        assert found is not None
        edges = sorted(found[1])
    return edges


def _minplus_rows(C: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each row v: argmin_w C[v, w] + f[w] and its value, in row blocks."""
    n = len(f)
    arg = np.zeros(n, np.int64)
    val = np.full(n, np.inf)
    finite = np.flatnonzero(np.isfinite(f))
    if len(finite) == 0:
        return arg, val
    Cf = C[:, finite]
    ff = f[finite]
    block = max(1, (1 << 22) // max(len(finite), 1))
    for r0 in range(0, n, block):
        tot = Cf[r0:r0 + block] + ff[None, :]
        a = np.argmin(tot, axis=1)
        arg[r0:r0 + block] = finite[a]
        val[r0:r0 + block] = tot[np.arange(len(a)), a]
    return arg, val


# ---------------------------------------------------------------------- result
def _make_tree(world: World, model, operator, U, P, M, method, edges, costs: TreeCosts) -> Tree:
    s = np.asarray(operator, float).reshape(2)
    op = (float(s[0]), float(s[1]))
    if edges is None:
        return Tree(op, U, M, False, math.inf, method)
    p = len(U)

    def pos(x: int) -> np.ndarray:
        return s if x == 0 else U[x - 1] if x <= p else P[x - p - 1]

    def cost(a: int, b: int) -> float:
        if a == 0:
            return float(costs.op_unit[b - 1] if b <= p else costs.op_grid[b - p - 1])
        return float(costs.grid_unit[a - p - 1, b - 1] if b <= p else costs.grid_grid[a - p - 1, b - p - 1])

    # parents before children: breadth first from the operator
    order, out = [], {}
    for a, b in edges:
        out.setdefault(a, []).append(b)
    queue = [0]
    while queue:
        a = queue.pop(0)
        for b in sorted(out.get(a, [])):
            order.append((a, b))
            queue.append(b)
    E = np.array(order, dtype=np.int64).reshape(-1, 2)
    relay_nodes = np.array(sorted({int(x) - p - 1 for x in E.ravel() if x > p}), dtype=np.int64)
    links = np.array([[pos(a), pos(b)] for a, b in order]).reshape(-1, 2, 2)
    lc = np.array([cost(a, b) for a, b in order])
    return Tree(op, U, M, True, float(lc.sum()), method, P[relay_nodes].reshape(-1, 2), relay_nodes,
                E, links, lc)
