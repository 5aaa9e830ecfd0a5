"""Single-vehicle recovery of a communication-valid state (Algorithm 5).

Problem (Problem 2 of the dissertation, §3.4.2): some units have strayed out of sight of
every vehicle (the disconnected set D, eq. 3.7). Pick one vehicle and a goal region X_G
such that, with that vehicle anywhere in X_G, the disconnected unit is seen again and
nothing that worked before breaks; among the vehicles that can do it, pick the one with the
cheapest motion. Several disconnected units are handled in turn, the state updated after
every move.

Reference: Algorithm 5 and eq. 3.8–3.9 of the dissertation (§3.6). The dissertation drops
every vehicle whose removal disconnects G_A, and builds X_G from one other vehicle k at a
time (V(r_j) ∩ V(q_k) ∩ V(H_i)); both are conservative. Here the region is exact. For
vehicle i and target units T, moving i to p gives a valid state (up to the units of D
outside T, still unseen) iff

    p ∈ ⋂_{u ∈ T ∪ H_i} V(r_u)  ∩  ⋂_{K component of G_A − i} ⋃_{k ∈ K} V(q_k)

where H_i (eq. 3.8) are the units only i sees and V is the visibility polygon (capped by the
range disk when a range is given). The second factor says p must see at least one vehicle
of every component of G_A without i: for a vehicle that is not a cut vertex that is "see
some other vehicle", for a cut vertex it is "see every side", so cut vertices are
candidates too. Units seen by another vehicle stay seen because the others do not move.
Recovery is therefore complete (it reports no single-vehicle move only when the exact
region is empty for every vehicle, up to sets of zero area) and sound (the returned goal
region lies inside the exact region; it is shrunk by a margin of 1e-6 of the world's extent
so that round-off at its edges cannot turn a goal point invalid). With a range, the kernel
draws each range disc as an inscribed 256-gon, so regions lie inside the exact ones by at
most 7.5e-5·R along the circles: still sound, complete up to that sliver.

Units are taken in index order; a unit that an earlier move already brought into sight is
skipped. If G_A itself is split (outside the dissertation's setting), every move must also
rejoin it; when no unit's move can, one move that only rejoins G_A is tried and the failed
units are tried again after it.

As in eq. 3.9 the goal region of a vehicle is the largest piece of its region (or, with
``piece="cheapest"``, the piece cheapest to reach). Motion cost comes from a planner
callable; the default `VisibilityGraphPlanner` gives the exact shortest collision-free path
of a point robot from a point to a polygonal region; a car-like RRT* planner with the same
call signature plugs in.

Complexity: per step O(n) regions, each an intersection of O(n + |H_i|) visibility
polygons (shapely overlay), plus one planner call per vehicle. The planner precomputes the
visibility graph of the W world vertices, O(W²) LoS tests and O(W² log W) all-pairs
Dijkstra; a query costs O(W·K) LoS tests for a region of K edges, usually far fewer thanks
to a lower-bound cut-off.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import shapely
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from planning.errors import SightlinkError
from planning.network import (
    NetworkCheck,
    components_of,
    evaluate_graphs,
    graph_edges,
    prepare_state,
    validate_range,
)
from planning.visibility import visibility_polygon, visible, visible_pairs
from planning.world import World

log = logging.getLogger(__name__)

__all__ = [
    "PlannedPath",
    "MotionPlanner",
    "VisibilityGraphPlanner",
    "CarLikePlanner",
    "Candidate",
    "Move",
    "Recovery",
    "VisibilityCache",
    "feasible_region",
    "goal_pieces",
    "polygon_parts",
    "recover",
    "region_margin",
]


# --------------------------------------------------------------------------- planning


@dataclass(frozen=True, eq=False)
class PlannedPath:
    """A collision-free path: `path[0]` the start, `path[-1]` the goal point; `cost` its cost."""

    path: np.ndarray
    cost: float


class MotionPlanner(Protocol):
    """What recovery and placement ask of a motion planner."""

    def __call__(self, start: np.ndarray, goal: BaseGeometry) -> PlannedPath | None:
        """Cheapest path from the point `start` into the region `goal`; None if unreachable."""


def polygon_parts(geom: BaseGeometry | None) -> list[Polygon]:
    """The non-empty polygons of any geometry (collections' lines and points dropped)."""
    if geom is None or geom.is_empty:
        return []
    out: list[Polygon] = []
    for g in shapely.get_parts(geom):
        if isinstance(g, Polygon):
            if g.area > 0:
                out.append(g)
        elif hasattr(g, "geoms"):  # a collection nested in a collection
            out.extend(polygon_parts(g))
    return out


def _region_edges(region: BaseGeometry) -> np.ndarray:
    """(K, 2, 2) every ring edge of a polygonal region."""
    rings = []
    for poly in polygon_parts(region):
        rings.append(poly.exterior)
        rings.extend(poly.interiors)
    segs = [np.stack([c[:-1], c[1:]], axis=1) for c in (np.asarray(r.coords)[:, :2] for r in rings)
            if len(c) >= 2]
    return np.concatenate(segs) if segs else np.zeros((0, 2, 2))


def _closest_on_edges(points: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(N, K, 2): the point of edge k closest to point n (clamped projection)."""
    a = edges[None, :, 0, :]
    ab = edges[None, :, 1, :] - a
    ap = points[:, None, :] - a
    den = np.einsum("nkd,nkd->nk", ab, ab)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(den > 0, np.einsum("nkd,nkd->nk", ap, ab) / den, 0.0)
    t = np.clip(t, 0.0, 1.0)
    return a + t[..., None] * ab


class VisibilityGraphPlanner:
    """Exact shortest collision-free path of a point robot, from a point to a region.

    The shortest path in the closed free space bends only at world vertices. Its last leg
    runs straight from its last vertex w (or the start) to the point of the region nearest
    w among those w sees; that point is the clamped projection of w onto one of the region's
    edges (or w itself inside the region). So the cost is
    min_w [dist(start, w) + min over visible projections of |w − g|], which this planner
    evaluates nodes in order of a lower bound and stops once the bound exceeds the best.
    Exact up to degenerate ties (a leg passing exactly through a vertex is covered by
    that vertex's own node).

    Parameters
    ----------
    world : World
    """

    def __init__(self, world: World) -> None:
        self.world = world
        nodes = np.unique(np.asarray(world.vertices, dtype=float).reshape(-1, 2), axis=0)
        self.nodes = nodes
        w = len(nodes)
        vis = np.asarray(visible(world, nodes, nodes), bool) if w else np.zeros((0, 0), bool)
        vis = vis & vis.T
        np.fill_diagonal(vis, False)
        length = np.linalg.norm(nodes[:, None, :] - nodes[None, :, :], axis=2)
        graph = csr_matrix(np.where(vis, length, 0.0))
        if w:
            self._dist, self._pred = shortest_path(graph, method="D", directed=False,
                                                   return_predecessors=True)
        else:
            self._dist = np.zeros((0, 0))
            self._pred = np.zeros((0, 0), int)
        log.debug("visibility graph: %d nodes, %d edges", w, int(vis.sum()) // 2)

    # -- distances from a start point to every node
    def _from_start(self, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if len(self.nodes) == 0:
            return np.zeros(0), np.zeros(0, int)
        sees = np.flatnonzero(np.asarray(visible(self.world, start[None, :], self.nodes), bool)[0])
        if len(sees) == 0:
            return np.full(len(self.nodes), np.inf), np.full(len(self.nodes), -1)
        first = np.linalg.norm(self.nodes[sees] - start, axis=1)
        total = first[:, None] + self._dist[sees, :]
        k = np.argmin(total, axis=0)
        return total[k, np.arange(len(self.nodes))], sees[k]

    def _chain(self, first: int, last: int) -> list[int]:
        """Node indices of the graph's shortest path first → last."""
        out = [last]
        while out[-1] != first:
            out.append(int(self._pred[first, out[-1]]))
        return out[::-1]

    def _last_leg(self, nodes: np.ndarray, region: BaseGeometry, edges: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """For each point: distance to the nearest point of `region` it sees, and that point."""
        n = len(nodes)
        best = np.full(n, np.inf)
        point = np.full((n, 2), np.nan)
        inside = shapely.covers(region, shapely.points(nodes))
        best[inside] = 0.0
        point[inside] = nodes[inside]
        rest = np.flatnonzero(~inside)
        if len(rest) and len(edges):
            cand = _closest_on_edges(nodes[rest], edges)              # (r, K, 2)
            # one visibility fan per node answers all its K candidates at once, several
            # times faster than K separate segment tests
            ok = np.stack([np.asarray(visible(self.world, nodes[i][None, :], cand[k]), bool)[0]
                           for k, i in enumerate(rest)])
            d = np.where(ok, np.linalg.norm(cand - nodes[rest][:, None, :], axis=2), np.inf)
            k = np.argmin(d, axis=1)
            best[rest] = d[np.arange(len(rest)), k]
            point[rest] = cand[np.arange(len(rest)), k]
        return best, point

    def __call__(self, start: np.ndarray, goal: BaseGeometry) -> PlannedPath | None:
        start = np.asarray(start, dtype=float).reshape(2)
        if goal is None or goal.is_empty:
            return None
        if goal.covers(shapely.Point(start)):
            return PlannedPath(start[None, :].copy(), 0.0)
        d_node, hop = self._from_start(start)
        # node -1 stands for the start itself
        pts = np.vstack([start[None, :], self.nodes])
        d0 = np.concatenate([[0.0], d_node])
        lower = d0 + shapely.distance(goal, shapely.points(pts))
        order = [int(i) for i in np.argsort(lower) if np.isfinite(lower[i])]
        edges = _region_edges(goal)
        best, best_node, best_point = np.inf, -1, None
        chunk = 24
        for c in range(0, len(order), chunk):
            idx = [i for i in order[c:c + chunk] if lower[i] < best]
            if not idx:
                break
            idx = np.asarray(idx)
            leg, where = self._last_leg(pts[idx], goal, edges)
            total = d0[idx] + leg
            k = int(np.argmin(total))
            if total[k] < best:
                best, best_node, best_point = float(total[k]), int(idx[k]), where[k]
        if not np.isfinite(best):
            return None
        if best_node == 0:
            path = [start, best_point]
        else:
            w = best_node - 1
            chain = self._chain(int(hop[w]), w)
            path = [start, *self.nodes[chain], best_point]
        path = np.asarray(path, dtype=float)
        keep = np.concatenate([[True], np.any(np.abs(np.diff(path, axis=0)) > 0, axis=1)])
        return PlannedPath(path[keep], best)

    def node_distances(self, region: BaseGeometry) -> np.ndarray:
        """Length of the straight visible leg from every world vertex to `region` (inf: none)."""
        return self._last_leg(self.nodes, region, _region_edges(region))[0]

    def region_costs(self, regions: list[BaseGeometry]) -> np.ndarray:
        """(k, k) lengths of the shortest collision-free paths between the regions.

        A shortest path from region a to region b is either one straight visible leg, or
        a straight leg from a to a first world vertex, graph edges, and a straight leg from
        a last world vertex to b; both are evaluated exactly (as in `__call__`).
        """
        k = len(regions)
        near: dict[int, np.ndarray] = {}

        def dist(i: int) -> np.ndarray:  # computed once per region, and only if needed
            if i not in near:
                near[i] = self.node_distances(regions[i]) if len(self.nodes) else np.zeros(0)
            return near[i]

        cost = np.zeros((k, k))
        for a in range(k):
            for b in range(a + 1, k):
                if not regions[a].intersects(regions[b]):
                    cost[a, b] = cost[b, a] = self._pair_cost(regions[a], regions[b],
                                                              dist(a), dist(b))
        return cost

    def region_cost(self, a: BaseGeometry, b: BaseGeometry) -> float:
        """Length of the shortest collision-free path from some point of `a` to some of `b`."""
        return float(self.region_costs([a, b])[0, 1])

    def _pair_cost(self, a: BaseGeometry, b: BaseGeometry, da: np.ndarray, db: np.ndarray
                   ) -> float:
        if a.intersects(b):
            return 0.0
        best = np.inf
        ia, ib = np.flatnonzero(np.isfinite(da)), np.flatnonzero(np.isfinite(db))
        if len(ia) and len(ib):
            best = float((da[ia, None] + self._dist[np.ix_(ia, ib)] + db[None, ib]).min())
        if best <= a.distance(b):
            return best  # no straight leg can be shorter than the gap
        # a straight leg with no bend: one end is a vertex of one region, the other the
        # clamped projection onto an edge of the other; test the candidates shortest first
        # and stop at the first visible one
        src, dst = [], []
        for p, q in ((a, b), (b, a)):
            verts = _region_edges(p)[:, 0, :]
            edges = _region_edges(q)
            if len(verts) and len(edges):
                cand = _closest_on_edges(verts, edges)
                src.append(np.broadcast_to(verts[:, None, :], cand.shape).reshape(-1, 2))
                dst.append(cand.reshape(-1, 2))
        if not src:
            return best
        src, dst = np.concatenate(src), np.concatenate(dst)
        d = np.linalg.norm(dst - src, axis=1)
        keep = np.flatnonzero(d < best)
        keep = keep[np.argsort(d[keep], kind="stable")]
        for c in range(0, len(keep), 256):
            batch = keep[c:c + 256]
            ok = np.asarray(visible_pairs(self.world, src[batch], dst[batch]), bool)
            if ok.any():
                return min(best, float(d[batch][ok].min()))
        return best


class CarLikePlanner:
    """The car-like RRT* of `planning.motion` (Dubins or Reeds-Shepp) as a `MotionPlanner`.

    Slower than the visibility graph and not exact (a sampling planner within an iteration
    budget), but its paths respect the vehicle's turning radius, as the dissertation's
    recovery experiments do (§3.8.2). `start` may carry a heading as a third value.
    """

    def __init__(self, world: World, *, vehicle: str = "dubins", turning_radius: float = 3.0,
                 radius: float = 0.0, iterations: int = 1500, seed: int = 0,
                 heading: float = 0.0) -> None:
        self.world = world
        self.options = dict(vehicle=vehicle, turning_radius=turning_radius, radius=radius,
                            method="rrtstar", iterations=iterations, seed=seed)
        self.heading = heading

    def __call__(self, start: np.ndarray, goal: BaseGeometry) -> PlannedPath | None:
        from planning.motion import GoalRegion, plan_path  # only when this planner is used

        s = np.asarray(start, dtype=float).ravel()
        pose = s[:3] if len(s) >= 3 else np.array([s[0], s[1], self.heading])
        polys = polygon_parts(goal)
        if not polys:
            return None
        if shapely.union_all(polys).covers(shapely.Point(pose[:2])):
            return PlannedPath(pose[None, :2].copy(), 0.0)
        region = max(polys, key=lambda p: p.area)
        sol = plan_path(self.world, pose, GoalRegion.region(region), **self.options).solution
        if not sol.found:
            return None
        return PlannedPath(np.asarray(sol.poses, dtype=float)[:, :2], float(sol.length))


# --------------------------------------------------------------------------- regions


class VisibilityCache:
    """Visibility polygons of units and vehicles, recomputed only for what moved."""

    def __init__(self, world: World, range: float | None) -> None:
        self.world = world
        self.range = range
        self._poly: dict[tuple[str, bytes], Polygon] = {}

    def __call__(self, point: np.ndarray) -> Polygon:
        p = np.asarray(point, dtype=float).reshape(2)
        key = ("p", p.tobytes())
        if key not in self._poly:
            self._poly[key] = visibility_polygon(self.world, p, range=self.range)
        return self._poly[key]


def region_margin(world: World) -> float:
    """How far goal regions are shrunk inside the exact region: 1e-6 of the world's extent."""
    minx, miny, maxx, maxy = world.bounds
    return 1e-6 * max(maxx - minx, maxy - miny, 1.0)


def feasible_region(world: World, vehicles: np.ndarray, units: np.ndarray, vehicle: int,
                    targets, *, range: float | None = None, check: NetworkCheck | None = None,
                    polygons: VisibilityCache | None = None) -> BaseGeometry:
    """Exact set of points where `vehicle` may go so that the state becomes valid.

    "Valid" apart from the disconnected units outside `targets`: with the vehicle moved to
    any point of the region, every unit in `targets` is seen, every unit seen now stays seen,
    and G_A is connected (see the module docstring for the formula).

    Returns the polygonal region (possibly empty); parts of zero area are dropped.
    """
    q = np.asarray(vehicles, dtype=float).reshape(-1, 2)
    r = np.asarray(units, dtype=float).reshape(-1, 2)
    rng = validate_range(range)
    if check is None:
        check = evaluate_graphs(*graph_edges(world, q, r, rng))
    vis = polygons or VisibilityCache(world, rng)
    need_units = sorted(set(int(t) for t in targets) | set(check.hard_constrained[vehicle]))
    others = [k for k in np.arange(len(q)).tolist() if k != vehicle]
    sub = check.relay[np.ix_(others, others)]
    factors: list[BaseGeometry] = [vis(r[u]) for u in need_units]
    for comp in components_of(sub):
        factors.append(shapely.union_all([vis(q[others[k]]) for k in comp]))
    if not factors:
        return world.free_space
    factors.sort(key=lambda g: g.area)
    region = factors[0]
    for f in factors[1:]:
        if region.is_empty:
            break
        region = region.intersection(f)
    parts = polygon_parts(region)
    return shapely.union_all(parts) if parts else Polygon()


def goal_pieces(region: BaseGeometry, margin: float) -> list[Polygon]:
    """Pieces of `region` shrunk by `margin` (so every point is safely inside), largest first."""
    if region.is_empty:
        return []
    shrunk = region.buffer(-margin, join_style="mitre")
    pieces = [p for p in polygon_parts(shrunk) if p.area > margin * margin]
    pieces.sort(key=lambda p: -p.area)
    return pieces


# --------------------------------------------------------------------------- recovery


@dataclass(frozen=True, eq=False)
class Candidate:
    """One vehicle considered for a move: its exact region, goal region and cost."""

    vehicle: int
    region: BaseGeometry
    goal_region: Polygon | None
    motion_cost: float            # inf when the region is empty or unreachable
    path: np.ndarray | None


@dataclass(frozen=True, eq=False)
class Move:
    """One relocation: `vehicle` follows `path` into `goal_region` to serve `unit`.

    `unit` is None for a move that only reconnects the relay network.
    """

    unit: int | None
    vehicle: int
    goal_region: Polygon
    goal: np.ndarray
    path: np.ndarray
    motion_cost: float
    candidates: tuple[Candidate, ...]


@dataclass(frozen=True, eq=False)
class Recovery:
    """Result of `recover`.

    Attributes
    ----------
    recoverable : bool
        The state after all moves is communication-valid.
    moves : tuple[Move, ...]
        The moves in the order they are made (each computed on the state after the previous).
    remaining : tuple[int, ...]
        Disconnected units that no single-vehicle move could reconnect.
    vehicles : numpy.ndarray
        Vehicle positions after the moves.
    initial, final : NetworkCheck
        Algorithm 3 on the state before and after.
    """

    recoverable: bool
    moves: tuple[Move, ...]
    remaining: tuple[int, ...]
    vehicles: np.ndarray
    initial: NetworkCheck
    final: NetworkCheck


def _plan_into(planner: MotionPlanner, start: np.ndarray, piece: Polygon, margin: float
               ) -> PlannedPath | None:
    """The planner's path into `piece`, or None; a path that stops outside the piece (a
    plugged-in planner's tolerance) is accepted only within half the margin, which keeps
    its end inside the exact region."""
    plan = planner(start, piece)
    if plan is None or len(plan.path) == 0:
        return None
    if piece.distance(shapely.Point(plan.path[-1])) > 0.5 * margin:
        log.warning("planner stopped outside the goal region; treating it as unreachable")
        return None
    return plan


def _best_move(world: World, q: np.ndarray, r: np.ndarray, unit: int | None,
               check: NetworkCheck, rng: float | None, planner: MotionPlanner,
               polygons: VisibilityCache, piece: str, margin: float) -> Move | None:
    """The cheapest single move serving `unit` (None: relay only), or None if there is none."""
    targets = () if unit is None else (unit,)
    cands = []
    for i in range(len(q)):
        region = feasible_region(world, q, r, i, targets, range=rng, check=check,
                                 polygons=polygons)
        pieces = goal_pieces(region, margin)
        chosen, plan = None, None
        for p in pieces:
            pl = _plan_into(planner, q[i], p, margin)
            if pl is not None and (plan is None or pl.cost < plan.cost):
                chosen, plan = p, pl
                if piece == "largest":
                    # eq. 3.9 keeps the largest piece; an unreachable one gives way to the next
                    break
        cands.append(Candidate(i, region, chosen, plan.cost if plan else np.inf,
                               plan.path if plan else None))
        log.debug("unit %s: vehicle %d region area %.3g, %d pieces, cost %s", unit, i,
                  region.area, len(pieces), plan.cost if plan else None)
    reachable = [c for c in cands if np.isfinite(c.motion_cost)]
    if not reachable:
        return None
    best = min(reachable, key=lambda c: (c.motion_cost, c.vehicle))
    return Move(unit, best.vehicle, best.goal_region, best.path[-1].copy(), best.path,
                best.motion_cost, tuple(cands))


def recover(world: World, vehicles, units, *, range: float | None = None,
            planner: MotionPlanner | None = None, piece: str = "largest") -> Recovery:
    """Algorithm 5 for every disconnected unit in turn, the state updated after each move.

    Parameters
    ----------
    world : World
    vehicles, units : array-like (n, 2), (m, 2)
    range : float, optional
        Line-of-sight range cap.
    planner : MotionPlanner, optional
        Motion cost and path from a vehicle's position into a goal region; defaults to
        `VisibilityGraphPlanner(world)`.
    piece : {"largest", "cheapest"}
        Which piece of a vehicle's region is its goal region: the largest (eq. 3.9) or the
        one cheapest to reach.

    Returns
    -------
    Recovery

    Raises
    ------
    SightlinkError
        Bad positions (outside free space, not finite), no vehicle, bad range or `piece`.
    """
    if piece not in ("largest", "cheapest"):
        raise SightlinkError(f"piece must be 'largest' or 'cheapest', got {piece!r}")
    q, r = prepare_state(world, vehicles, units)
    q = q.copy()
    rng = validate_range(range)
    planner = planner or VisibilityGraphPlanner(world)
    polygons = VisibilityCache(world, rng)
    margin = region_margin(world)

    def state() -> NetworkCheck:
        return evaluate_graphs(*graph_edges(world, q, r, rng))

    initial = check = state()
    moves: list[Move] = []
    remaining: list[int] = []

    def attempt(unit: int | None) -> bool:
        nonlocal check
        move = _best_move(world, q, r, unit, check, rng, planner, polygons, piece, margin)
        if move is None:
            return False
        q[move.vehicle] = move.goal
        moves.append(move)
        check = state()
        log.info("vehicle %d moves to (%.3f, %.3f) for unit %s, cost %.3f", move.vehicle,
                 move.goal[0], move.goal[1], unit, move.motion_cost)
        return True

    for j in initial.disconnected_units:
        if j in check.disconnected_units and not attempt(j):
            remaining.append(j)
    if not check.relay_connected and attempt(None):
        # with the relay network whole again, units that failed before may now succeed
        retry, remaining = remaining, []
        for j in retry:
            if j in check.disconnected_units and not attempt(j):
                remaining.append(j)
    remaining = [j for j in remaining if j in check.disconnected_units]
    return Recovery(check.valid, tuple(moves), tuple(remaining), q.copy(), initial, check)
