"""Shortest collision-free paths of a point robot: from a point to a region, between regions.

Problem: the exact shortest path in the closed free space E of a World from a start point to
a polygonal goal region, and the shortest paths between regions. Such a path bends only at
world vertices (the classical visibility-graph property), so the planner builds the
visibility graph of the W world vertices once, O(W²) LoS tests and O(W² log W) all-pairs
Dijkstra; a query costs O(W·K) LoS tests for a region of K edges, usually far fewer thanks to
a lower-bound cut-off. It is the default motion cost of recovery (Algorithm 5, §3.6) and of
the patrols of placement (Algorithm 6, §3.7) of the dissertation.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import shapely
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path
from shapely.geometry.base import BaseGeometry

from planning.visibility import visible, visible_pairs
from planning.world import World, polygons_of

log = logging.getLogger(__name__)

__all__ = ["MotionPlanner", "PlannedPath", "VisibilityGraphPlanner", "region_edges"]


@dataclass(frozen=True, eq=False)
class PlannedPath:
    """A collision-free path: `path[0]` the start, `path[-1]` the goal point; `cost` its cost."""

    path: np.ndarray
    cost: float


class MotionPlanner(Protocol):
    """What recovery and placement ask of a motion planner."""

    def __call__(self, start: np.ndarray, goal: BaseGeometry) -> PlannedPath | None:
        """Cheapest path from the point `start` into the region `goal`; None if unreachable."""


def region_edges(region: BaseGeometry) -> np.ndarray:
    """(K, 2, 2) every ring edge of a polygonal region."""
    rings = []
    for poly in polygons_of(region):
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
        edges = region_edges(goal)
        best, best_node, best_point = np.inf, -1, None
        # batches that grow (1, 4, 16, 24, ...): the start alone often sees the goal, and its
        # straight leg then bounds every other node out after one visibility fan
        c, chunk = 0, 1
        while c < len(order):
            idx = [i for i in order[c:c + chunk] if lower[i] < best]
            c, chunk = c + chunk, min(4 * chunk, 24)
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
        return self._last_leg(self.nodes, region, region_edges(region))[0]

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
            verts = region_edges(p)[:, 0, :]
            edges = region_edges(q)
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
