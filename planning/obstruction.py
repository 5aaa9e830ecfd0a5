"""Length of segments inside obstacles: the obstruction term of the radio models (§2.3.1).

Problem
    For segments a_k–b_k, the length |a_k b_k ∩ O_i| inside the interior of each obstacle
    O_i — the |ρ₁ρ₂ ∩ O| of eq. 2.2 that the `radio` model weighs by γ and the `logdistance`
    model by each obstacle's attenuation (:mod:`planning.linkmodel`).

Method
    Segments whose bounding box meets an obstacle's are tested against its edges at once.
    A segment that only crosses edges properly is measured from the crossings' parameters and
    the parity of crossings beyond its start (no sorting, no point-in-polygon test); one that
    touches a vertex, runs along an edge or ends on the outline is cut at every meeting point
    and each piece classified at its midpoint.

Tolerance
    ``world.tol``: pieces that run along an edge (within tol) are outside.

Complexity
    O(N·E) time, O(chunk·E) memory.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import shapely

from planning.world import World, as_points

__all__ = ["blocked_length", "blocked_length_by_obstacle"]

#: float64 elements per temporary array in one chunk of segments
_CHUNK_ELEMENTS = 1 << 21


@dataclass(frozen=True)
class _Edges:
    a: np.ndarray  # (E, 2) edge starts
    e: np.ndarray  # (E, 2) edge vectors
    nxt: np.ndarray  # (E,) the edge that follows


_EDGES: "weakref.WeakKeyDictionary[World, _Edges]" = weakref.WeakKeyDictionary()


def _edges(world: World) -> _Edges:
    k = _EDGES.get(world)
    if k is None:
        edges = world.edges
        k = _Edges(edges[:, 0].copy(), edges[:, 1] - edges[:, 0], world.edge_next.copy())
        _EDGES[world] = k
    return k


def blocked_length_by_obstacle(world: World, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, n_obstacles) length of each segment a[k]–b[k] inside each obstacle's interior.

    The segment is cut at every point where it meets an obstacle's outline (crossings,
    touching vertices, and the ends of runs along edges); each piece lies wholly inside or
    outside the obstacle, decided at its midpoint. Pieces that run along an edge are outside.

    Most segments only cross edges properly: no vertex of the obstacle within a few tol of
    the segment, and neither end within a few tol of an edge. Then each crossing enters or
    leaves the interior according to the side of the edge it comes from (the blocked side is
    on the left of every edge), whether the start is inside follows from the parity of
    crossings of the ray beyond it, and the inside length is Σ s(leaving) − Σ s(entering)
    (+1 if the end is inside) — no sorting and no point-in-polygon test. Only the other
    segments take the cut-and-classify path. O(N·E).
    """
    a = as_points(a, "segment start")
    b = as_points(b, "segment end")
    out = np.zeros((len(a), len(world.obstacles)))
    if not len(world.obstacles) or not len(a):
        return out
    k = _edges(world)
    tol = world.tol
    owner = world.obstacle_edge_owner
    d = b - a
    dd = (d * d).sum(axis=1)
    length = np.sqrt(dd)
    # contiguous bounding-box coordinates, widened by tol, for a cheap per-obstacle prefilter
    x0, y0 = np.minimum(a, b).T - tol
    x1, y1 = np.maximum(a, b).T + tol
    x0, y0, x1, y1 = (np.ascontiguousarray(z) for z in (x0, y0, x1, y1))
    live = length > tol
    for i, ob in enumerate(world.obstacles):
        ei = np.flatnonzero(owner == i)
        ea, ee = k.a[ei], k.e[ei]
        # local index of the vertex that ends each edge (rings of one obstacle are contiguous)
        nxt = np.searchsorted(ei, k.nxt[ei])
        ex, ey = ee[None, :, 0], ee[None, :, 1]
        elen = np.hypot(ee[:, 0], ee[:, 1])[None, :]
        bx0, by0, bx1, by1 = ob.bounds
        # segments whose bounding box misses the obstacle's cannot enter it
        near = np.flatnonzero((x0 <= bx1) & (x1 >= bx0) & (y0 <= by1) & (y1 >= by0) & live)
        step = max(1, _CHUNK_ELEMENTS // max(16, 2 * len(ei)))
        for s0 in range(0, len(near), step):
            idx = near[s0 : s0 + step]
            ax, ay = a[idx, 0:1], a[idx, 1:2]
            dx, dy = d[idx, 0:1], d[idx, 1:2]
            rx, ry = ea[None, :, 0] - ax, ea[None, :, 1] - ay  # vertex relative to segment start
            c = dx * ry - dy * rx  # |d| × signed distance of each vertex from the segment's line
            m = 4 * tol * length[idx, None]
            # the obstacle lies more than a few tol to one side of the line: nothing to add
            hit = np.flatnonzero((c.min(axis=1) <= m[:, 0]) & (c.max(axis=1) >= -m[:, 0]))
            if not len(hit):
                continue
            idx, rx, ry, c, m = idx[hit], rx[hit], ry[hit], c[hit], m[hit]
            dx, dy = dx[hit], dy[hit]
            # a vertex within a few tol of the line (touching, grazing, a run along an edge)
            # takes the exact path; otherwise an edge can come near the segment only by
            # crossing its line, and its ends lie on strictly different sides of it (sides are
            # taken per vertex, so the two edges at a vertex agree)
            bad = (np.abs(c) <= m).any(axis=1)
            side = c > 0
            straddle = side != side[:, nxt]
            denom = dx * ey - dy * ex
            num = rx * ey - ry * ex  # |e| × signed distance of the segment start from the edge's line
            # a segment end within a few tol of a crossing edge's line takes the exact path
            me = 4 * tol * elen
            bad |= (straddle & ((np.abs(num) <= me) | (np.abs(num - denom) <= me))).any(axis=1)
            with np.errstate(divide="ignore", invalid="ignore"):
                s = num / denom  # along the segment, as in the exact path
            s = np.where(straddle, s, np.nan)
            bad |= (straddle & ~np.isfinite(s)).any(axis=1)
            ahead = s > 0
            # the parity of crossings of the ray beyond the start says whether it is inside
            inside_a = (ahead.sum(axis=1) & 1).astype(bool)
            on_seg = ahead & (s < 1)
            inside_b = inside_a ^ (on_seg.sum(axis=1) & 1).astype(bool)
            # entering where the segment comes from the edge's right (free) side
            signed = np.where(on_seg, np.where(denom < 0, -s, s), 0.0).sum(axis=1)
            frac = signed + inside_b
            res = frac * length[idx]
            if bad.any():
                j = np.flatnonzero(bad)
                jj = idx[j]
                res[j] = _inside_length(tol, ob, a[jj], d[jj], dd[jj], ea, ee)
            out[idx, i] = res
    return out


def _inside_length(tol: float, ob, a, d, dd, ea, ee) -> np.ndarray:
    n = len(a)
    ax, ay = a[:, 0:1], a[:, 1:2]
    dx, dy = d[:, 0:1], d[:, 1:2]
    rx, ry = ea[None, :, 0] - ax, ea[None, :, 1] - ay  # edge start relative to segment start
    ex, ey = ee[None, :, 0], ee[None, :, 1]
    denom = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (rx * ey - ry * ex) / denom  # along the segment
        u = (rx * dy - ry * dx) / denom  # along the edge
    lin = np.sqrt(dd)[:, None]
    elen = np.hypot(ex, ey)
    cross_ok = (np.abs(denom) > 1e-12 * lin * elen) & (s * lin > -tol) & ((1 - s) * lin > -tol) & (u * elen > -tol) & ((1 - u) * elen > -tol)
    params = [np.where(cross_ok, s, np.nan)]
    # runs along an edge: both ends of the overlap cut the segment
    coll = (np.abs(denom) <= 1e-12 * lin * elen) & (np.abs(rx * dy - ry * dx) <= tol * lin)
    sa = (rx * dx + ry * dy) / dd[:, None]
    sb = ((rx + ex) * dx + (ry + ey) * dy) / dd[:, None]
    params.append(np.where(coll, sa, np.nan))
    params.append(np.where(coll, sb, np.nan))
    cuts = np.concatenate([np.zeros((n, 1)), np.ones((n, 1)), *params], axis=1)
    cuts = np.sort(np.clip(cuts, 0.0, 1.0), axis=1)  # NaN sorts last
    lo, hi = cuts[:, :-1], cuts[:, 1:]
    valid = np.isfinite(hi) & (hi - lo > 0)
    rows, cols = np.nonzero(valid)
    m = (lo[rows, cols] + hi[rows, cols]) / 2
    mx = a[rows, 0] + m * d[rows, 0]
    my = a[rows, 1] + m * d[rows, 1]
    inside = shapely.contains_xy(ob, mx, my)
    if inside.any():
        # a midpoint within tol of the outline lies on it (a run along an edge), not inside
        j = np.flatnonzero(inside)
        inside[j] = shapely.distance(ob.boundary, shapely.points(mx[j], my[j])) > tol
    piece = (hi[rows, cols] - lo[rows, cols]) * np.sqrt(dd[rows])
    return np.bincount(rows, weights=piece * inside, minlength=n)


def blocked_length(world: World, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) length of each segment a[k]–b[k] inside obstacle interiors (the radio model's
    |ρ₁ρ₂ ∩ O| of eq. 2.2)."""
    return blocked_length_by_obstacle(world, a, b).sum(axis=1)
