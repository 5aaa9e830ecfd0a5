"""Line-of-sight network validity: coverage, relay graph, union graph (Algorithm 3).

Problem (Problem 1 of the dissertation, §3.4.1): vehicles A_1..A_n at q_i and units
B_1..B_m at r_j lie in the free space E of a world; two of them talk only when they see
each other (optionally within a range R). The state is *communication-valid* iff every
unit is seen by at least one vehicle (eq. 3.2) and the vehicles form one connected relay
network (eq. 3.3).

Reference: Algorithm 3 of the dissertation (§3.5.1). It builds the vehicle relay graph
G_A (eq. 3.5), the unit graph G_B (eq. 3.6) and their union G = G_A ∪ G_B, and decides by
the second-smallest eigenvalue λ₂ of both Laplacians. Here the decision comes from exact
graph connectivity (connected components), because comparing a floating-point λ₂ with
zero is fragile for large sparse graphs; λ₂ is still computed and reported as the
dissertation does. The result also carries the sets recovery needs: the disconnected
units D (eq. 3.7) and the hard-constrained units H_i of every vehicle (eq. 3.8).

Complexity: O((n + m)·n) line-of-sight tests (one vectorised call, one visibility fan per
vehicle), O(n + m + |E|) for the components, and O((n + m)³) for λ₂ of a connected graph
(a disconnected one has λ₂ = 0 without any eigenvalue computation), on one BLAS thread.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.linalg import eigh
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from planning.errors import SightlinkError
from planning.visibility import visible
from planning.world import World, as_points, require_free

log = logging.getLogger(__name__)

__all__ = [
    "NetworkCheck",
    "check_network",
    "coverage",
    "relay_adjacency",
    "union_adjacency",
    "graph_edges",
    "laplacian_lambda2",
    "components_of",
    "validate_range",
    "evaluate_graphs",
    "prepare_state",
    "as_points_or_empty",
]


@dataclass(frozen=True, eq=False)
class NetworkCheck:
    """Algorithm 3's answer for one state.

    Attributes
    ----------
    valid : bool
        Communication-valid (Definition 3.4.1): `relay_connected` and every unit seen.
    relay_connected : bool
        G_A is connected (exact component count, not λ₂).
    union_connected : bool
        G = G_A ∪ G_B is connected.
    lambda2_relay, lambda2_union : float | None
        Second-smallest Laplacian eigenvalue of G_A and of G, as the dissertation reports
        them (§3.8.1); None when the graph has a single node (λ₂ is undefined).
    components : tuple[tuple[int, ...], ...]
        Vehicle indices of each connected component of G_A, largest first.
    disconnected_units : tuple[int, ...]
        D of eq. 3.7: units no vehicle sees.
    hard_constrained : tuple[tuple[int, ...], ...]
        H_i of eq. 3.8 for every vehicle i: units seen by vehicle i and by no other.
    relay : numpy.ndarray
        (n, n) bool adjacency of G_A (symmetric, zero diagonal).
    coverage : numpy.ndarray
        (n, m) bool: coverage[i, j] is True iff vehicle i sees unit j (edges of G_B).
    """

    valid: bool
    relay_connected: bool
    union_connected: bool
    lambda2_relay: float | None
    lambda2_union: float | None
    components: tuple[tuple[int, ...], ...]
    disconnected_units: tuple[int, ...]
    hard_constrained: tuple[tuple[int, ...], ...]
    relay: np.ndarray
    coverage: np.ndarray


def validate_range(sight_range: float | None) -> float | None:
    """The optional line-of-sight range: None, or a finite number > 0."""
    if sight_range is None:
        return None
    r = float(sight_range)
    if not np.isfinite(r) or r <= 0:
        raise SightlinkError(f"range must be a finite number > 0, got {sight_range!r}")
    return r


def relay_adjacency(world: World, vehicles: np.ndarray, sight_range: float | None = None) -> np.ndarray:
    """Adjacency of the vehicle relay graph G_A (eq. 3.5): vehicles that see each other."""
    q = np.asarray(vehicles, dtype=float).reshape(-1, 2)
    adj = visible(world, q, q, sight_range=sight_range) if len(q) else np.zeros((0, 0), bool)
    # LoS is symmetric by definition; enforce it so that round-off can never make G_A directed.
    adj = np.asarray(adj, bool) & np.asarray(adj, bool).T
    np.fill_diagonal(adj, False)
    return adj


def coverage(world: World, vehicles: np.ndarray, units: np.ndarray,
             sight_range: float | None = None) -> np.ndarray:
    """Edges of the unit graph G_B (eq. 3.6): (n, m) bool, vehicle i sees unit j."""
    q = np.asarray(vehicles, dtype=float).reshape(-1, 2)
    r = np.asarray(units, dtype=float).reshape(-1, 2)
    if len(q) == 0 or len(r) == 0:
        return np.zeros((len(q), len(r)), bool)
    return np.asarray(visible(world, q, r, sight_range=sight_range), bool)


def graph_edges(world: World, vehicles: np.ndarray, units: np.ndarray,
                sight_range: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(G_A adjacency, G_B coverage) from one LoS call: one visibility fan per vehicle."""
    q = np.asarray(vehicles, dtype=float).reshape(-1, 2)
    r = np.asarray(units, dtype=float).reshape(-1, 2)
    n = len(q)
    if n == 0:
        return np.zeros((0, 0), bool), np.zeros((0, len(r)), bool)
    both = np.asarray(visible(world, q, np.vstack([q, r]), sight_range=sight_range), bool)
    relay = both[:, :n] & both[:, :n].T
    np.fill_diagonal(relay, False)
    return relay, both[:, n:].copy()


def union_adjacency(relay: np.ndarray, cover: np.ndarray) -> np.ndarray:
    """Adjacency of G = G_A ∪ G_B over nodes (A_1..A_n, B_1..B_m), vehicles first (§3.5.1)."""
    n, m = cover.shape
    adj = np.zeros((n + m, n + m), bool)
    adj[:n, :n] = relay
    adj[:n, n:] = cover
    adj[n:, :n] = cover.T
    return adj


def laplacian_lambda2(adj: np.ndarray, connected: bool | None = None) -> float | None:
    """λ₂ of L = DEG − ADJ (the algebraic connectivity); None for fewer than two nodes.

    λ₂ is 0 exactly when the graph is disconnected; pass `connected` when it is known (from
    the components) to skip the eigenvalue computation in that case.
    """
    a = np.asarray(adj, dtype=float)
    if len(a) < 2:
        return None
    if connected is False:
        return 0.0
    lap = np.diag(a.sum(axis=1)) - a
    # only the second-smallest eigenvalue: LAPACK's selected-eigenvalue driver, ~4x faster;
    # on one BLAS thread, since threads only fight over a matrix this small (and a busy
    # machine makes them 50-200x slower)
    with _one_blas_thread():
        lam = float(eigh(lap, eigvals_only=True, subset_by_index=[1, 1], driver="evx")[0])
    # a disconnected graph's λ₂ is 0 up to round-off: report exactly 0
    if abs(lam) < 1e-9 * max(1.0, float(a.sum(axis=1).max())):
        return 0.0
    return float(f"{lam:.12g}")  # 2 rather than 1.9999999999999998: round-off is not news


_BLAS = []


def _one_blas_thread():
    """A context that runs the BLAS/LAPACK libraries on one thread (threadpoolctl), or does
    nothing where threadpoolctl is missing."""
    if not _BLAS:
        try:
            from threadpoolctl import ThreadpoolController

            _BLAS.append(ThreadpoolController())
        except ImportError:  # pragma: no cover
            _BLAS.append(None)
    if _BLAS[0] is None:  # pragma: no cover
        import contextlib

        return contextlib.nullcontext()
    return _BLAS[0].limit(limits=1, user_api="blas")


def components_of(adj: np.ndarray) -> tuple[tuple[int, ...], ...]:
    """Connected components (node indices, ascending), largest first, ties by first node."""
    n = len(adj)
    if n == 0:
        return ()
    k, labels = connected_components(csr_matrix(np.asarray(adj, bool)), directed=False)
    comps = [tuple(int(i) for i in np.flatnonzero(labels == c)) for c in range(k)]
    comps.sort(key=lambda c: (-len(c), c[0]))
    return tuple(comps)


def evaluate_graphs(relay: np.ndarray, cover: np.ndarray) -> NetworkCheck:
    """Algorithm 3 on given edges of G_A and G_B (shared by `check_network` and recovery)."""
    n, m = cover.shape
    comps = components_of(relay)
    relay_connected = len(comps) == 1
    seen_by = cover.sum(axis=0) if n else np.zeros(m, int)
    disconnected = tuple(int(j) for j in np.flatnonzero(seen_by == 0))
    # a unit is hard-constrained for i iff i is its only viewer (degree one in G_B, eq. 3.8)
    only = cover & (seen_by == 1)[None, :]
    hard = tuple(tuple(int(j) for j in np.flatnonzero(only[i])) for i in range(n))
    union_connected = relay_connected and not disconnected
    if not relay_connected and n:
        union_connected = len(components_of(union_adjacency(relay, cover))) == 1
    return NetworkCheck(
        valid=relay_connected and not disconnected,
        relay_connected=relay_connected,
        union_connected=union_connected,
        lambda2_relay=laplacian_lambda2(relay, relay_connected),
        lambda2_union=laplacian_lambda2(union_adjacency(relay, cover), union_connected),
        components=comps,
        disconnected_units=disconnected,
        hard_constrained=hard,
        relay=relay,
        coverage=cover,
    )


def check_network(world: World, vehicles, units, sight_range: float | None = None) -> NetworkCheck:
    """Algorithm 3: is the state communication-valid?

    Parameters
    ----------
    world : World
    vehicles : array-like (n, 2)
        Vehicle positions q_i; n >= 1.
    units : array-like (m, 2)
        Unit positions r_j; m may be 0.
    sight_range : float, optional
        Line-of-sight range cap (metres); None for unlimited.

    Returns
    -------
    NetworkCheck

    Raises
    ------
    SightlinkError
        No vehicle, a non-finite coordinate, a vehicle or unit outside free space, or a bad
        range.
    """
    q, r = prepare_state(world, vehicles, units)
    result = evaluate_graphs(*graph_edges(world, q, r, validate_range(sight_range)))
    log.info("network check: %d vehicles, %d units, valid=%s, %d relay components, %d disconnected",
             len(q), len(r), result.valid, len(result.components), len(result.disconnected_units))
    return result


def prepare_state(world: World, vehicles, units) -> tuple[np.ndarray, np.ndarray]:
    """Validated (n, 2) vehicle and (m, 2) unit arrays in free space; n >= 1."""
    q, r = as_points_or_empty(vehicles, "vehicle"), as_points_or_empty(units, "unit")
    if len(q) == 0:
        raise SightlinkError("at least one vehicle is needed")
    require_free(world, q, "vehicle")
    if len(r):
        require_free(world, r, "unit")
    return q, r


def as_points_or_empty(value, what: str) -> np.ndarray:
    """`as_points`, but an empty list is (0, 2) rather than an error."""
    try:
        empty = len(value) == 0
    except TypeError:
        empty = False
    return np.zeros((0, 2)) if empty else as_points(value, what)
