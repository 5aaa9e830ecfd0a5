"""The link graph of a grid, built once and relaxed layer by layer without an n×n matrix.

Problem
    Algorithm 1 (:mod:`planning.relaymap`) relaxes M hop-limited layers over the link costs
    of n grid nodes. A dense n×n cost matrix is 8·n² bytes (12.8 GB at 40,000 nodes); most of
    it is either infinite (no line of sight, out of range) or a function of the two positions.

Method
    For the line-of-sight model the cost of a link is α·d² wherever a link exists, so only the
    *existence* of each link is stored and α·d² is recomputed from the positions while
    relaxing (the same expression as :func:`planning.linkmodel.cost_matrix`, so the same
    numbers):

    - without a range, as one bit per ordered pair (n²/8 bytes: 200 MB at 40,000 nodes), the
      line of sight of every unordered pair tested once (from the lower-numbered node, as
      the matrix build does);
    - with a range, as compressed sparse rows of the pairs within range that see each other,
      found through a cell index of the nodes (cells of the range's size, so a node's
      candidates lie in the 3×3 cells around it); other models store each sparse link's cost.

    A layer is relaxed over the rows: for each node v, the least prev[u] + f_C(u, v) over the
    frontier rows u that link to it, ties to the lowest u, improving only by the relative
    margin of :mod:`planning.relaymap` — exactly the decisions of the dense relaxation. With
    bits, a row is intersected with the frontier 64 nodes at a time.

Complexity
    Building: the n(n−1)/2 line-of-sight tests (or those of the pairs within range), O(n²/64)
    words of memory without a range, O(pairs) with one. A layer: O(n²/64 + links of the
    frontier) with bits, O(links) with rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planning import losgrid

__all__ = ["LinkGraph", "count_pairs_in_range", "los_bits", "los_rows", "relax"]


@dataclass(frozen=True)
class LinkGraph:
    """Which grid nodes link, and at what cost.

    `bits` (n, words) uint64 rows of link bits, or `indptr`/`indices` compressed sparse rows
    (neighbours ascending); `costs` the cost of each sparse link, or None when it is α·d².
    """

    n: int
    alpha: float
    bits: np.ndarray | None = None
    indptr: np.ndarray | None = None
    indices: np.ndarray | None = None
    costs: np.ndarray | None = None

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.bits, self.indptr, self.indices, self.costs) if a is not None)


_KERNELS = ("_los_bits_rows", "_mirror_bits", "_count_per_node", "_fill_candidates", "_los_candidates",
            "_degrees", "_symmetric_rows", "_relax_rows", "_relax_bits")


def cached() -> bool:
    """Whether the compiled kernels of this module and of the LoS kernel are on disk."""
    return losgrid.cached() and losgrid.cached(_KERNELS, globals())


def ready() -> bool:
    return losgrid.ready() and losgrid.ready(_KERNELS, globals())


def warm() -> None:
    """Compile (or load) the line-of-sight kernels and every kernel here, on a tiny case."""
    losgrid.warm()
    g = losgrid.edge_grid(losgrid.unit_square())
    p = np.array([[0.25, 0.5], [0.75, 0.5]])
    for graph in (los_bits(g, p, 1.0), los_rows(g, p, 1.0, 10.0),
                  los_rows(None, p, 1.0, 10.0, link_costs=lambda a, b: np.hypot(*(a - b).T))):
        out, parent = np.full(len(p), np.inf), np.full(len(p), -1, dtype=np.int32)
        relax(graph, p, np.zeros(len(p)), np.arange(len(p)), out, parent, 1e-12)
    count_pairs_in_range(p, 10.0)


def los_bits(g: losgrid.EdgeGrid, points: np.ndarray, alpha: float, progress=None) -> LinkGraph:
    """Line of sight between every pair of snapped free `points`, as link bits."""
    n = len(points)
    words = (n + 63) // 64
    bits = np.zeros((n, words), dtype=np.uint64)
    pts = np.ascontiguousarray(points, dtype=float)
    # origins in blocks of about equal work (row i tests n − i − 1 pairs), for progress
    done, total = 0, n * (n - 1) / 2
    step = max(1, int(4e6 // max(n, 1)))
    for i0 in range(0, n, step):
        i1 = min(n, i0 + step)
        with losgrid.PARALLEL:
            _los_bits_rows(pts, i0, i1, *losgrid.grid_args(g), bits)
        done += (i1 - i0) * (n - i0) - (i1 - i0) * (i1 - i0 + 1) / 2
        if progress is not None:
            progress(min(1.0, done / total) if total else 1.0)
    _mirror_bits(bits)
    return LinkGraph(n=n, alpha=float(alpha), bits=bits)


def _node_cells(points: np.ndarray, size: float) -> tuple:
    lo = points.min(axis=0)
    c = np.floor((points - lo) / size).astype(np.int64)
    nx, ny = int(c[:, 0].max()) + 1, int(c[:, 1].max()) + 1
    cell = c[:, 1] * nx + c[:, 0]
    order = np.argsort(cell, kind="stable")
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    np.cumsum(np.bincount(cell, minlength=nx * ny), out=start[1:])
    return c[:, 0].copy(), c[:, 1].copy(), nx, ny, start, order.astype(np.int64)


def count_pairs_in_range(points: np.ndarray, sight_range: float) -> int:
    """Unordered pairs of `points` closer than `sight_range` (no line of sight needed)."""
    pts = np.ascontiguousarray(points, dtype=float)
    cx, cy, nx, ny, start, order = _node_cells(pts, sight_range)
    count = np.zeros(len(pts), dtype=np.int64)
    _count_per_node(pts, sight_range * sight_range, cx, cy, nx, ny, start, order, count)
    return int(count.sum())


def los_rows(g: losgrid.EdgeGrid | None, points: np.ndarray, alpha: float, sight_range: float,
             snapped: np.ndarray | None = None, link_costs=None, progress=None) -> LinkGraph:
    """The links between `points` closer than `sight_range` (d² < sight_range², as the cost matrix
    decides), as sparse rows.

    With `g`, a link is a line of sight between the `snapped` points (its cost α·d²); with
    `link_costs` (a function of two (N, 2) arrays returning costs, inf for no link) each pair
    in range is priced instead and only finite costs are kept (candidates are taken a hair
    beyond the range, the function decides).
    """
    pts = np.ascontiguousarray(points, dtype=float)
    n = len(pts)
    r2 = sight_range * sight_range if g is not None else sight_range * sight_range * (1 + 1e-9)
    cx, cy, nx, ny, start, order = _node_cells(pts, sight_range * (1 + 1e-9))
    count = np.zeros(n, dtype=np.int64)
    _count_per_node(pts, r2, cx, cy, nx, ny, start, order, count)
    up_ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(count, out=up_ptr[1:])
    up = np.empty(up_ptr[-1], dtype=np.int32)
    _fill_candidates(pts, r2, cx, cy, nx, ny, start, order, up_ptr, up)
    keep = np.ones(len(up), dtype=np.bool_)
    costs_up = None
    if g is not None:
        sp = np.ascontiguousarray(pts if snapped is None else snapped, dtype=float)
        step = max(1, n // 50)
        for i0 in range(0, n, step):
            with losgrid.PARALLEL:
                _los_candidates(sp, i0, min(n, i0 + step), up_ptr, up, *losgrid.grid_args(g), keep)
            if progress is not None:
                progress(min(n, i0 + step) / n)
    else:
        costs_up = np.empty(len(up))
        owner = np.repeat(np.arange(n), count)
        step = 1 << 18
        for s in range(0, len(up), step):
            i, j = owner[s : s + step], up[s : s + step]
            costs_up[s : s + step] = link_costs(pts[i], pts[j])
            if progress is not None:
                progress(min(1.0, (s + step) / max(len(up), 1)))
        keep = np.isfinite(costs_up)
    deg = np.zeros(n, dtype=np.int64)
    _degrees(up_ptr, up, keep, deg)
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(deg, out=indptr[1:])
    indices = np.empty(indptr[-1], dtype=np.int32)
    costs = None if costs_up is None else np.empty(indptr[-1])
    _symmetric_rows(up_ptr, up, keep, indptr, indices,
                    np.zeros(0) if costs_up is None else costs_up,
                    np.zeros(0) if costs is None else costs)
    return LinkGraph(n=n, alpha=float(alpha), indptr=indptr, indices=indices, costs=costs)


def relax(graph: LinkGraph, points: np.ndarray, prev: np.ndarray, frontier: np.ndarray,
          out: np.ndarray, parent: np.ndarray, tie: float) -> None:
    """One min-plus layer in place: out[v] = min(out[v], min_{u in frontier} prev[u] + f_C(u, v))."""
    if not len(frontier):
        return
    pts = np.ascontiguousarray(points, dtype=float)
    if graph.bits is not None:
        fw = np.zeros(graph.bits.shape[1], dtype=np.uint64)
        f = np.asarray(frontier, dtype=np.uint64)
        np.bitwise_or.at(fw, (f >> np.uint64(6)).astype(np.int64), np.left_shift(np.uint64(1), f & np.uint64(63)))
        _relax_bits(graph.bits, fw, pts, graph.alpha, prev, out, parent, 1.0 - tie)
    else:
        in_frontier = np.zeros(graph.n, dtype=np.bool_)
        in_frontier[frontier] = True
        stored = graph.costs is not None
        _relax_rows(graph.indptr, graph.indices, graph.costs if stored else np.zeros(0), stored,
                    in_frontier, pts, graph.alpha, prev, out, parent, 1.0 - tie)


if losgrid.numba is not None:
    from numba import njit

    _jit = njit(cache=True, nogil=True, error_model="numpy")

    from numba import prange

    _par = njit(cache=True, nogil=True, error_model="numpy", parallel=True)
    _inline = njit(cache=True, nogil=True, error_model="numpy", inline="always")

    @_par
    def _los_bits_rows(pts, i0, i1, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin, bits):
        """Rows i0..i1 of the upper triangle (j > i), each row written by one thread."""
        n = len(pts)
        one = np.uint64(1)
        for i in prange(i0, i1):
            stamp = np.full(len(D), -1, dtype=np.int64)
            ox, oy = pts[i, 0], pts[i, 1]
            for j in range(i + 1, n):
                wx = pts[j, 0] - ox
                wy = pts[j, 1] - oy
                ln = math.hypot(wx, wy)
                if ln <= tol:
                    vis = True
                else:
                    vis = not losgrid.blocked(stamp, j, ox, oy, wx / ln, wy / ln, ln, D, x0, y0, h,
                                               nx, ny, cell_start, cell_edges, tol, margin)
                if vis:
                    bits[i, j >> 6] |= one << np.uint64(j & 63)

    @_jit
    def _mirror_bits(bits):
        """The lower triangle from the upper one: bit (j, i) = bit (i, j)."""
        n, words = bits.shape
        one = np.uint64(1)
        zero = np.uint64(0)
        for i in range(n):
            wi = i >> 6
            bi = one << np.uint64(i & 63)
            for w in range(wi, words):
                x = bits[i, w]
                if x == zero:
                    continue
                for b in range(64):
                    if (x >> np.uint64(b)) & one:
                        j = w * 64 + b
                        if j > i:
                            bits[j, wi] |= bi

    @_inline
    def _upper_in_range(i, pts, r2, cx, cy, nx, ny, start, order, up, k):
        """The nodes j > i closer to node i than sqrt(r2), from the 3×3 cells around it, in
        cell order; written to up[k:] unless `up` is empty. Returns k plus their number."""
        write = len(up) > 0
        for gy in range(max(cy[i] - 1, 0), min(cy[i] + 2, ny)):
            for gx in range(max(cx[i] - 1, 0), min(cx[i] + 2, nx)):
                c = gy * nx + gx
                for s in range(start[c], start[c + 1]):
                    j = order[s]
                    if j <= i:
                        continue
                    dx = pts[i, 0] - pts[j, 0]
                    dy = pts[i, 1] - pts[j, 1]
                    if dx * dx + dy * dy < r2:
                        if write:
                            up[k] = j
                        k += 1
        return k

    @_jit
    def _count_per_node(pts, r2, cx, cy, nx, ny, start, order, count):
        none = np.empty(0, dtype=np.int32)
        for i in range(len(pts)):
            count[i] = _upper_in_range(i, pts, r2, cx, cy, nx, ny, start, order, none, 0)

    @_jit
    def _fill_candidates(pts, r2, cx, cy, nx, ny, start, order, up_ptr, up):
        for i in range(len(pts)):
            k = _upper_in_range(i, pts, r2, cx, cy, nx, ny, start, order, up, up_ptr[i])
            up[up_ptr[i]:k].sort()

    @_par
    def _los_candidates(pts, i0, i1, up_ptr, up, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol,
                        margin, keep):
        for i in prange(i0, i1):
            stamp = np.full(len(D), -1, dtype=np.int64)
            ox, oy = pts[i, 0], pts[i, 1]
            for s in range(up_ptr[i], up_ptr[i + 1]):
                j = up[s]
                wx = pts[j, 0] - ox
                wy = pts[j, 1] - oy
                ln = math.hypot(wx, wy)
                if ln <= tol:
                    keep[s] = True
                else:
                    keep[s] = not losgrid.blocked(stamp, j, ox, oy, wx / ln, wy / ln, ln, D, x0, y0, h,
                                                   nx, ny, cell_start, cell_edges, tol, margin)

    @_jit
    def _degrees(up_ptr, up, keep, deg):
        for i in range(len(up_ptr) - 1):
            for s in range(up_ptr[i], up_ptr[i + 1]):
                if keep[s]:
                    deg[i] += 1
                    deg[up[s]] += 1

    @_jit
    def _symmetric_rows(up_ptr, up, keep, indptr, indices, costs_up, costs):
        n = len(up_ptr) - 1
        fill = indptr[:-1].copy()
        stored = len(costs) > 0
        # lower neighbours first (u ascending), then the node's own upper row (ascending)
        for u in range(n):
            for s in range(up_ptr[u], up_ptr[u + 1]):
                if keep[s]:
                    v = up[s]
                    indices[fill[v]] = u
                    if stored:
                        costs[fill[v]] = costs_up[s]
                    fill[v] += 1
        for u in range(n):
            for s in range(up_ptr[u], up_ptr[u + 1]):
                if keep[s]:
                    indices[fill[u]] = up[s]
                    if stored:
                        costs[fill[u]] = costs_up[s]
                    fill[u] += 1

    @_inline
    def _d2_cost(pts, alpha, u, v):
        """α·d² of link u–v, from the lower-numbered node as the cost matrix computes it."""
        lo, hi = (u, v) if u < v else (v, u)
        dx = pts[lo, 0] - pts[hi, 0]
        dy = pts[lo, 1] - pts[hi, 1]
        return alpha * (dx * dx + dy * dy)

    @_inline
    def _settle(v, best, arg, out, parent, keep_factor):
        """Node v's layer value: the best offer `best` (from `arg`) if it improves by the margin."""
        if arg >= 0 and best < out[v] * keep_factor:
            out[v] = best
            parent[v] = arg

    # one layer, over sparse rows or link bits: for each v, the least offer prev[u] + cost of the
    # frontier nodes u linked to it, ties to the lowest u (both visit u ascending)

    @_jit
    def _relax_rows(indptr, indices, costs, stored, in_frontier, pts, alpha, prev, out, parent, keep_factor):
        for v in range(len(indptr) - 1):
            best = np.inf
            arg = -1
            for s in range(indptr[v], indptr[v + 1]):
                u = indices[s]
                if not in_frontier[u]:
                    continue
                b = (costs[s] if stored else _d2_cost(pts, alpha, u, v)) + prev[u]
                if b < best:
                    best = b
                    arg = u
            _settle(v, best, arg, out, parent, keep_factor)

    @_jit
    def _relax_bits(bits, fw, pts, alpha, prev, out, parent, keep_factor):
        n, words = bits.shape
        zero = np.uint64(0)
        one = np.uint64(1)
        for v in range(n):
            best = np.inf
            arg = -1
            for w in range(words):
                x = bits[v, w] & fw[w]
                if x == zero:
                    continue
                base = w * 64
                for b in range(64):
                    if (x >> np.uint64(b)) & one:
                        u = base + b
                        s = _d2_cost(pts, alpha, u, v) + prev[u]
                        if s < best:
                            best = s
                            arg = u
            _settle(v, best, arg, out, parent, keep_factor)


if __name__ == "__main__":  # python -m planning.linkgraph: fill the cache of every compiled kernel
    import time

    t0 = time.perf_counter()
    warm()
    print(f"compiled kernels ready ({time.perf_counter() - t0:.1f} s)")
