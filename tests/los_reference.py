"""Line of sight in a polygonal world: vectorised segment tests and exact visibility polygons.

Problem
    Two points of free space E see each other iff the closed segment between them lies in the
    boundary polygon and crosses no obstacle interior (dissertation eq. 3.1). Grazing a vertex
    or running along an edge is visible. An optional range caps the segment's length.

Method
    Every query reduces to one primitive, *first block*: the distance along a ray to the point
    where it first enters blocked space (an obstacle interior or the outside of the boundary).
    The ray enters blocked space only (a) by properly crossing an edge, (b) through a vertex,
    when its direction lies strictly inside the vertex's blocked wedge, or (c) at its start,
    when it starts on an edge or vertex pointing into the blocked side. Rings are oriented so
    the blocked side is on the left of every edge, so (a)–(c) are sign tests on cross products,
    evaluated for all rays × all edges at once with numpy.

    A segment PQ is visible iff P and Q are free and first_block(P, Q − P) ≥ |PQ|.

    The visibility polygon V(p) is exact: the critical directions are those of the vertices
    seen from p; between two consecutive critical directions the first edge hit is fixed
    (edges do not cross), so casting one ray per critical direction and one per gap gives,
    for every direction, the distance to the visible boundary: a distance at the critical
    directions themselves, and a supporting edge line over each open gap. The polygon's
    vertices are the one-sided limits at each critical direction — the rotational sweep of
    Asano / VisiLibity without its event queue. Zero-width spikes (a ray that slips exactly
    between two obstacles touching at a point) have no area and are left out.

    ``visible(P, Q)`` for N×M pairs builds this angular structure once per point of the
    smaller set and answers the other set by locating each direction among the critical ones,
    so the cost is O(min(N, M)·V·E + N·M) instead of O(N·M·E) for testing every segment
    against every edge. For few edges the cost is numpy's per-call overhead, so the points are
    taken in blocks: one block's fans are built together from flat per-(origin, vertex)
    arrays, and its N_b×M directions are located at once through a table over angular bins
    (the bin is monotone in the angle, so only directions sharing a bin with a critical angle
    are compared with it; the decision equals a binary search). A segment within tol of a
    critical ray gets the exact ray test; the few that can be are found first by a bound on
    their angle to it. ``visible_pairs`` (independent segments) tests every segment against
    every edge, O(N·E), in chunks.

Tolerance
    ``world.tol`` (1e-9 of the world's extent). A point within tol of an edge is on it (and is
    moved onto it before any test); a vertex within tol of a segment touches it; a segment is
    blocked only where it gets more than tol deep into blocked space. Every test — the
    paired one, the matrix one and the polygon — decides by these same rules, so
    ``visible(P, Q)`` equals ``visible(Q, P).T`` and agrees with ``visible_pairs`` exactly.
    Directions are compared with an angular tolerance of 1e-12 rad.

Complexity
    first_block: O(N·(V + E)) time, O(chunk·V) memory. visibility_polygon: O(V·E).
    visible: O(min(N, M)·V·E + N·M) time, O(block·(V + bins) + M) memory beyond the result.
    blocked_length: O(N·E).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon

from planning.errors import SightlinkError
from planning.world import World, as_points, polygons_of

__all__ = [
    "blocked_length",
    "blocked_length_by_obstacle",
    "first_block",
    "visibility_polygon",
    "visible",
    "visible_pairs",
]

_ANG_EPS = 1e-12
#: float64 elements per temporary array in one chunk of rays
_CHUNK_ELEMENTS = 1 << 21
#: vertex tests per chunk of a block's fan rays (small enough to stay in cache)
_FAN_CHUNK = 1 << 15


@dataclass(frozen=True)
class _Kernel:
    """Per-world arrays for the ray primitive."""

    a: np.ndarray  # (E, 2) edge starts = vertices
    e: np.ndarray  # (E, 2) edge vectors
    eu: np.ndarray  # (E, 2) unit edge vectors
    length: np.ndarray  # (E,)
    nxt: np.ndarray  # (E,) index of the edge (and vertex) that follows
    prev: np.ndarray  # (E,) index of the edge that precedes
    cross_ae: np.ndarray  # (E,) cross(a, e)
    w_out: np.ndarray  # (V, 2) unit direction of the outgoing edge at each vertex
    w_in: np.ndarray  # (V, 2) unit direction back along the incoming edge
    w_kind: np.ndarray  # (V,) +1 convex blocked wedge, -1 reflex, 0 straight
    tol: float


_KERNELS: "weakref.WeakKeyDictionary[World, _Kernel]" = weakref.WeakKeyDictionary()


def _kernel(world: World) -> _Kernel:
    k = _KERNELS.get(world)
    if k is None:
        edges = world.edges
        a = edges[:, 0].copy()
        e = edges[:, 1] - edges[:, 0]
        length = np.hypot(e[:, 0], e[:, 1])
        eu = e / length[:, None]
        prev = world.edge_prev
        w_out = eu
        w_in = -eu[prev]
        c = _cross(w_out, w_in)
        kind = np.where(c > _ANG_EPS, 1, np.where(c < -_ANG_EPS, -1, 0)).astype(np.int8)
        k = _Kernel(a, e, eu, length, world.edge_next.copy(), prev.copy(), _cross(a, e), w_out, w_in, kind, world.tol)
        _KERNELS[world] = k
    return k


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _wedge_depth(k: _Kernel, vtx: np.ndarray, d: np.ndarray) -> np.ndarray:
    """How far direction d[i] points into the blocked wedge at vertex vtx[i]: the sine of its
    angle to the nearer side of the wedge, > 0 inside, ≤ 0 outside."""
    w1, w0, kind = k.w_out[vtx], k.w_in[vtx], k.w_kind[vtx]
    c1 = _cross(w1, d)  # > 0: d is counter-clockwise of the outgoing edge
    c0 = _cross(d, w0)  # > 0: d is clockwise of the incoming edge (reversed)
    return np.where(kind > 0, np.minimum(c1, c0), np.where(kind < 0, np.maximum(c1, c0), c1))


def _in_wedge(k: _Kernel, vtx: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Whether direction d[i] lies strictly inside the blocked wedge at vertex vtx[i]."""
    return _wedge_depth(k, vtx, d) > _ANG_EPS


def _start_depth_distance(depth: np.ndarray, tol: float) -> np.ndarray:
    """Where a ray that leaves the outline into blocked space at angle sin⁻¹(depth) is more
    than tol deep: a ray that stays within tol of the outline still runs along it."""
    with np.errstate(divide="ignore"):
        return np.where(depth > 0, tol / np.maximum(depth, 0.0), np.inf)


def _snap(k: _Kernel, pts: np.ndarray) -> np.ndarray:
    """Points within tol of an edge moved onto it (onto the vertex when near one).

    Within tol a point is on the outline; moving it there exactly keeps the directions from it
    along its edge exact too, so a point a hair inside an edge still sees along that edge.
    """
    out = pts.copy()
    step = max(1, _CHUNK_ELEMENTS // max(len(k.a), 1))
    for s in range(0, len(pts), step):
        p = pts[s : s + step]
        rx, ry = p[:, 0:1] - k.a[None, :, 0], p[:, 1:2] - k.a[None, :, 1]
        perp = np.abs(k.eu[None, :, 0] * ry - k.eu[None, :, 1] * rx)
        proj = k.eu[None, :, 0] * rx + k.eu[None, :, 1] * ry
        near = (perp <= k.tol) & (proj >= -k.tol) & (proj <= k.length[None, :] + k.tol)
        rows = np.flatnonzero(near.any(axis=1))
        if not len(rows):
            continue
        score = np.where(near[rows], perp[rows], np.inf)
        e = np.argmin(score, axis=1)
        t = np.clip(proj[rows, e], 0.0, k.length[e])
        snapped = k.a[e] + t[:, None] * k.eu[e]
        # near an end of the edge: the vertex itself
        at_start = t <= k.tol
        at_end = t >= k.length[e] - k.tol
        snapped[at_start] = k.a[e[at_start]]
        snapped[at_end] = k.a[k.nxt[e[at_end]]]
        out[s + rows] = snapped
    return out


@dataclass(frozen=True)
class _Views:
    """What each origin of a block can possibly hit first, found once for its fans of rays.

    A ray enters blocked space only through an edge whose free (right) side faces the origin
    (`front`), and through a vertex with such an edge (`cols`): a vertex whose two edges both
    turn their blocked side towards the origin lies in its own wedge's shadow, so the ray is
    already blocked when it gets there.
    """

    p: np.ndarray  # (B, 2) origins
    cols: np.ndarray  # (B, V) vertices to test
    front: np.ndarray  # (B, E) edges to test
    on_edge: np.ndarray  # (B, E) edges whose interior holds the origin


def _views(k: _Kernel, p: np.ndarray) -> _Views:
    rx = p[:, None, 0] - k.a[None, :, 0]
    ry = p[:, None, 1] - k.a[None, :, 1]
    facing = k.eu[None, :, 0] * ry - k.eu[None, :, 1] * rx  # signed distance from each edge's line, > 0 blocked side
    front = facing < -k.tol
    online = np.abs(facing) <= k.tol
    cols = front | front[:, k.prev] | online | online[:, k.prev]
    proj = k.eu[None, :, 0] * rx + k.eu[None, :, 1] * ry
    on_edge = online & (proj > k.tol) & (proj < k.length[None, :] - k.tol)
    return _Views(p, cols, front, on_edge)


def _crossing_block(k: _Kernel, side: np.ndarray, ri: np.ndarray, ej: np.ndarray, fe: np.ndarray,
                    fa: np.ndarray, fb: np.ndarray, oo: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """(a) The nearest proper crossing ahead of each of m rays, and its edge (-1: none).

    (ri, ej) are the (ray, tested edge) pairs whose edge ends lie strictly on opposite sides
    of the ray line; edge ej is world edge fe[ej], its ends are columns fa[ej], fb[ej] of
    `side`. Distance cross(a − o, e) / cross(d, e), with cross(d, e) the difference of sides.
    """
    ei = fe[ej]
    num = _cross(k.a[ei] - oo[ri], k.e[ei])
    t = num / (side[ri, fb[ej]] - side[ri, fa[ej]])
    ahead = t > k.tol
    ri, ei, t = ri[ahead], ei[ahead], t[ahead]
    t_min = np.full(m, np.inf)
    np.minimum.at(t_min, ri, t)
    e_idx = np.full(m, -1, dtype=np.int64)
    first = t == t_min[ri]
    e_idx[ri[first]] = ei[first]
    return t_min, e_idx


def _vertex_block(k: _Kernel, dd: np.ndarray, oo: np.ndarray, ri: np.ndarray, vi: np.ndarray, m: int) -> np.ndarray:
    """(b) and (c): where each of m rays first enters a blocked wedge at a vertex on its line.

    (ri, vi) are the (ray, vertex) pairs with the vertex within tol of the ray line. A vertex
    ahead blocks where the ray (or its way in) lies strictly inside its wedge; the vertex the
    ray starts at blocks once the ray is more than tol deep.
    """
    at = (dd[ri] * (k.a[vi] - oo[ri])).sum(axis=1)
    ahead = at >= -k.tol
    ri, vi, at = ri[ahead], vi[ahead], at[ahead]
    t_vertex = np.full(m, np.inf)
    if len(ri):
        dv = dd[ri]
        start = at <= k.tol
        tv = np.where(_in_wedge(k, vi, dv) | (_in_wedge(k, vi, -dv) & ~start), at, np.inf)
        tv[start] = _start_depth_distance(_wedge_depth(k, vi[start], dv[start]), k.tol)
        np.minimum.at(t_vertex, ri, tv)
    return t_vertex


def _first_event(t_min: np.ndarray, e_idx: np.ndarray, t_vertex: np.ndarray, t_start: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The first of the three kinds of event; the edge only where a proper crossing came first."""
    t_other = np.minimum(t_vertex, t_start)
    return np.minimum(t_min, t_other), np.where(t_min < t_other, e_idx, -1)


def _sides(dd: np.ndarray, oo: np.ndarray, vx: np.ndarray, vy: np.ndarray, fa: np.ndarray, fb: np.ndarray,
           tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Side of every vertex w.r.t. every ray line, cross(d, v − o) — the dense part — and which
    of them lie within tol of the line; plus the edges (ends in columns fa, fb) whose ends lie
    strictly on opposite sides, the candidates for a proper crossing."""
    side = dd[:, 0:1] * (vy - oo[:, 1:2])
    side -= dd[:, 1:2] * (vx - oo[:, 0:1])
    pos, neg = side > tol, side < -tol
    proper = pos[:, fa] & neg[:, fb]
    proper |= neg[:, fa] & pos[:, fb]
    return side, ~(pos | neg), proper


def _ray_events(k: _Kernel, origin: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First-block distance for rays origin[i] + t·d[i] (d unit), and the edge crossed there.

    The edge is -1 when the ray is blocked at its start or through a vertex rather than by a
    proper crossing.
    """
    n = len(d)
    t_best = np.full(n, np.inf)
    e_best = np.full(n, -1, dtype=np.int64)
    nv = len(k.a)
    step = max(1, _CHUNK_ELEMENTS // max(nv, 1))
    tol = k.tol
    verts = k.a
    fe, fa, fb = np.arange(nv), np.arange(nv), k.nxt
    vx, vy = verts[None, :, 0], verts[None, :, 1]
    for s in range(0, n, step):
        dd = d[s : s + step]
        m = len(dd)
        oo = origin[s : s + step]
        side, on_line, proper = _sides(dd, oo, vx, vy, fa, fb, tol)

        # (a) proper crossings, few per ray: distance cross(a - o, e) / cross(d, e)
        ri, ej = np.nonzero(proper)
        t_min, e_idx = _crossing_block(k, side, ri, ej, fe, fa, fb, oo, m)

        # (b) through vertices on the ray line, (c) starting at a vertex
        ri, vi = np.nonzero(on_line)
        t_vertex = _vertex_block(k, dd, oo, ri, vi, m)

        # (c) starting on an edge's interior, pointing into the blocked side
        t_start = np.full(m, np.inf)
        ax, ay = k.a[None, :, 0], k.a[None, :, 1]
        perp = k.eu[None, :, 0] * (oo[:, 1:2] - ay) - k.eu[None, :, 1] * (oo[:, 0:1] - ax)
        proj = k.eu[None, :, 0] * (oo[:, 0:1] - ax) + k.eu[None, :, 1] * (oo[:, 1:2] - ay)
        on_edge = (np.abs(perp) <= tol) & (proj > tol) & (proj < k.length[None, :] - tol)
        ri, ej = np.nonzero(on_edge)
        if len(ri):
            np.minimum.at(t_start, ri, _start_depth_distance(_cross(k.eu[ej], dd[ri]), tol))

        t_all, e_all = _first_event(t_min, e_idx, t_vertex, t_start)
        t_best[s : s + step] = t_all
        e_best[s : s + step] = e_all
    return t_best, e_best


def _fan_rays(k: _Kernel, views: _Views, ro: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`_ray_events` for rays views.p[ro[i]] + t·d[i] (d unit, ro sorted) testing, for each
    ray, only what its origin can hit first.

    A chunk of rays is tested against the union of its origins' vertices and front edges at
    once; each origin's own masks pick its part, so every ray sees exactly the numbers a test
    of that origin alone would.
    """
    n = len(d)
    t_best = np.full(n, np.inf)
    e_best = np.full(n, -1, dtype=np.int64)
    if not n:
        return t_best, e_best
    tol = k.tol
    where = np.full(len(k.a), -1, dtype=np.int64)
    # chunks of whole origins (ro is sorted), about _FAN_CHUNK vertex tests each
    ends = np.flatnonzero(np.diff(ro)) + 1
    per_ray = views.cols.sum(axis=1)[ro]
    budget = np.cumsum(per_ray) // _FAN_CHUNK
    cuts = ends[np.flatnonzero(np.diff(budget[np.append(ends - 1, n - 1)]))] if len(ends) else ends
    bounds = np.concatenate([[0], cuts, [n]])
    # and no chunk longer than the general path's
    cap = max(1, _CHUNK_ELEMENTS // max(len(k.a), 1))
    long = [np.arange(a, b, cap) for a, b in zip(bounds[:-1], bounds[1:]) if b - a > cap]
    bounds = np.unique(np.concatenate([bounds, *long]))
    for s, s_end in zip(bounds[:-1], bounds[1:]):
        dd = d[s:s_end]
        o = ro[s:s_end]
        m = len(dd)
        oo = views.p[o]
        # what the chunk's origins may hit; with several, each one's masks pick its part
        single = o[0] == o[-1]
        used = slice(o[0], o[-1] + 1)
        cu = np.flatnonzero(views.cols[used].any(axis=0))
        fe = np.flatnonzero(views.front[used].any(axis=0))
        oe = np.flatnonzero(views.on_edge[used].any(axis=0))
        where[cu] = np.arange(len(cu))
        fa, fb = where[fe], where[k.nxt[fe]]
        vx, vy = k.a[None, cu, 0], k.a[None, cu, 1]
        side, on_line, proper = _sides(dd, oo, vx, vy, fa, fb, tol)

        # (a) proper crossings of the origin's front edges
        if not single:
            proper &= views.front[used][o - o[0]][:, fe]
        ri, ej = np.nonzero(proper)
        t_min, e_idx = _crossing_block(k, side, ri, ej, fe, fa, fb, oo, m)

        # (b) through the origin's vertices on the ray line, (c) starting at a vertex
        if not single:
            on_line &= views.cols[used][o - o[0]][:, cu]
        ri, cj = np.nonzero(on_line)
        t_vertex = _vertex_block(k, dd, oo, ri, cu[cj], m)

        # (c) starting on an edge's interior, pointing into the blocked side
        t_start = np.full(m, np.inf)
        if len(oe):
            ri, j = np.nonzero(views.on_edge[used][o - o[0]][:, oe])
            if len(ri):
                ej = oe[j]
                depth = k.eu[ej, 0] * dd[ri, 1] - k.eu[ej, 1] * dd[ri, 0]
                np.minimum.at(t_start, ri, _start_depth_distance(depth, tol))

        t_all, e_all = _first_event(t_min, e_idx, t_vertex, t_start)
        t_best[s:s_end] = t_all
        e_best[s:s_end] = e_all
    return t_best, e_best


def first_block(world: World, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Distance along each ray to where it first enters blocked space.

    Parameters
    ----------
    origins, directions : (N, 2) arrays; directions need not be unit length (not zero).

    Returns
    -------
    (N,) distances in metres. Blocked means more than tol deep, so a ray that starts on the
    outline and leaves it into blocked space at angle φ is stopped at tol / sin φ (about tol
    when it points straight in).
    """
    o = as_points(origins, "ray origin")
    d = as_points(directions, "ray direction")
    norm = np.hypot(d[:, 0], d[:, 1])
    if (norm == 0).any():
        raise SightlinkError("ray direction of zero length")
    k = _kernel(world)
    return _ray_events(k, _snap(k, o), d / norm[:, None])[0]


def visible_pairs(world: World, a: np.ndarray, b: np.ndarray, sight_range: float | None = None) -> np.ndarray:
    """(N,) line of sight for the segments a[k]–b[k]; O(N·E)."""
    a = as_points(a, "segment start")
    b = as_points(b, "segment end")
    if a.shape != b.shape:
        raise SightlinkError(f"segment starts and ends differ in number: {len(a)} vs {len(b)}")
    k = _kernel(world)
    ok = world.contains(a) & world.contains(b)
    a, b = _snap(k, a), _snap(k, b)
    w = b - a
    length = np.hypot(w[:, 0], w[:, 1])
    if sight_range is not None:
        ok &= length <= sight_range
    test = ok & (length > k.tol)
    if test.any():
        idx = np.flatnonzero(test)
        t, _ = _ray_events(k, a[idx], w[idx] / length[idx, None])
        ok[idx] = length[idx] <= t + k.tol
    return ok


#: origins whose fans are built together
_BLOCK = 64
#: pairs answered together (small enough for the temporaries to stay in cache)
_ANSWER_ELEMENTS = 1 << 16
#: angular bins of the gap lookup table
_BINS = 2048
_BIN_SCALE = _BINS / (2 * np.pi)


@dataclass(frozen=True)
class _Fans:
    """The angular structure of V(p) for each origin p of a block: critical directions and the
    boundary over each gap. Origin o owns entries start[o]:start[o + 1] of the flat arrays."""

    views: _Views
    start: np.ndarray  # (B + 1,)
    owner: np.ndarray  # (K,) origin of each entry
    angles: np.ndarray  # (K,) sorted per origin, in (-pi, pi]
    dirs: np.ndarray  # (K, 2) unit
    v_dist: np.ndarray  # (K,) distance to the vertex that makes each direction critical
    nxt: np.ndarray  # (K,) the next critical angle of the origin (+2π after its last)
    gap_edge: np.ndarray  # (K,) edge bounding the gap (angles[k], nxt[k]), or -1
    gap_t: np.ndarray  # (K,) the gap's distance where gap_edge is -1


def _fans(k: _Kernel, p: np.ndarray) -> _Fans:
    """The fans of the free, snapped origins p (B, 2), built together."""
    tol = k.tol
    B = len(p)
    views = _views(k, p)
    o, v = np.nonzero(views.cols)
    w = k.a[v] - p[o]
    dist = np.hypot(w[:, 0], w[:, 1])
    far = dist > tol
    o, w, dist = o[far], w[far], dist[far]
    ang = np.arctan2(w[:, 1], w[:, 0])
    order = np.lexsort((ang, o))
    o, ang, dist = o[order], ang[order], dist[order]
    # rays through every vertex it may see; only the vertices they reach can change the first
    # edge hit, so only those directions are critical
    dirs = np.column_stack([np.cos(ang), np.sin(ang)])
    t, _ = _fan_rays(k, views, o, dirs)
    seen = dist <= t + tol
    o, ang, dirs, dist = o[seen], ang[seen], dirs[seen], dist[seen]
    n_seen = np.bincount(o, minlength=B)
    if (n_seen == 0).any():
        raise RuntimeError("a free point sees no vertex of the world")
    s_end = np.cumsum(n_seen)
    s_start = s_end - n_seen
    # vertices in one direction make one critical direction; the nearest one matters most
    keep = np.ones(len(ang), dtype=bool)
    keep[1:] = (o[1:] != o[:-1]) | (np.diff(ang) > _ANG_EPS)
    heads = np.flatnonzero(keep)
    dist = np.minimum.reduceat(dist, heads)
    n_dir = np.bincount(o[heads], minlength=B)
    d_end = np.cumsum(n_dir)
    d_start = d_end - n_dir
    # the first and last directions of an origin may be one across ±π
    wrap = np.flatnonzero((n_seen > 1) & (n_dir > 1))
    wrap = wrap[ang[s_end[wrap] - 1] - ang[s_start[wrap]] > 2 * np.pi - _ANG_EPS]
    keep_dir = np.ones(len(heads), dtype=bool)
    if len(wrap):
        dist[d_start[wrap]] = np.minimum(dist[d_start[wrap]], dist[d_end[wrap] - 1])
        keep_dir[d_end[wrap] - 1] = False
    heads = heads[keep_dir]
    ang, dirs, o, dist = ang[heads], dirs[heads], o[heads], dist[keep_dir]
    K = np.bincount(o, minlength=B)
    start = np.zeros(B + 1, dtype=np.int64)
    np.cumsum(K, out=start[1:])
    nxt = np.empty_like(ang)
    nxt[:-1] = ang[1:]
    nxt[start[1:] - 1] = ang[start[:-1]] + 2 * np.pi
    mid = (ang + nxt) / 2
    mdirs = np.column_stack([np.cos(mid), np.sin(mid)])
    tg, eg = _fan_rays(k, views, o, mdirs)
    return _Fans(views, start, o, ang, dirs, dist, nxt, eg, tg)


def _gap_distance(k: _Kernel, fans: _Fans, gap: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance from the gap's origin to the visible boundary in direction d[i], inside gap[i]."""
    edge = fans.gap_edge[gap]
    has = edge >= 0
    out = fans.gap_t[gap].copy()
    if has.any():
        ei = edge[has]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = _cross(k.a[ei] - fans.views.p[fans.owner[gap[has]]], k.e[ei]) / _cross(d[has], k.e[ei])
        out[has] = np.where(np.isfinite(t) & (t >= 0), t, fans.gap_t[gap][has])
    return out


@dataclass(frozen=True)
class _Lookup:
    """Per-gap numbers for answering many targets of a block's origins.

    Entry 0 of origin o is its last gap seen from below −π, entries 1..K its gaps in order, so
    the entry of a direction θ is start[o] + o + (number of critical angles ≤ θ). That number
    is read from a table over angular bins: the bin of an angle is monotone in the angle, so
    every critical angle in a lower bin is < θ and every one in a higher bin is > θ; only the
    few θ that share a bin with a critical angle are compared with it.
    """

    base: np.ndarray  # (B, BINS + 1) entry of θ, counting the critical angles in lower bins
    count: np.ndarray  # (B, BINS + 1) critical angles in each bin
    first: np.ndarray  # (B, BINS + 1) index of the first of them
    gap: np.ndarray  # (n,) the gap (index into _Fans) of each entry
    nxt_crit: np.ndarray  # (n,) the critical direction that closes it
    lo: np.ndarray  # (n,) angles bounding the entry
    hi: np.ndarray
    v_near: np.ndarray  # (n,) nearer of the two vertices, 0 for gaps over ~π wide
    num: np.ndarray  # (n,) cross(a − p, e) of the gap's edge (0 without edge)
    ex: np.ndarray  # (n,) the gap's edge vector (0 without edge)
    ey: np.ndarray
    gap_t: np.ndarray  # (n,)


def _bin(theta: np.ndarray) -> np.ndarray:
    x = theta + np.pi
    x *= _BIN_SCALE
    return x.astype(np.intp)


def _lookup(k: _Kernel, fans: _Fans) -> _Lookup:
    B = len(fans.start) - 1
    K = np.diff(fans.start)
    e_start = fans.start[:-1] + np.arange(B)
    n = len(fans.angles) + B
    eo = np.repeat(np.arange(B), K + 1)
    j = np.arange(n) - e_start[eo]
    Ko, so = K[eo], fans.start[:-1][eo]
    gap = so + (j - 1) % Ko
    closing = so + j % Ko
    lo = np.where(j == 0, fans.angles[gap] - 2 * np.pi, fans.angles[gap])
    hi = np.where(j == 0, fans.angles[closing], fans.nxt[gap])
    v_near = np.minimum(fans.v_dist[gap], fans.v_dist[closing])
    v_near[hi - lo > 3.0] = 0.0  # near π wide: the sine bound below does not hold; test all
    edge = fans.gap_edge[gap]
    has = edge >= 0
    ei = edge[has]
    num = np.zeros(n)
    num[has] = _cross(k.a[ei] - fans.views.p[eo[has]], k.e[ei])
    ex, ey = np.zeros(n), np.zeros(n)
    ex[has], ey[has] = k.e[ei, 0], k.e[ei, 1]
    cb = _bin(fans.angles)
    count = np.bincount(fans.owner * (_BINS + 1) + cb, minlength=B * (_BINS + 1)).reshape(B, _BINS + 1)
    below = np.cumsum(count, axis=1) - count
    base = below + e_start[:, None]
    first = below + fans.start[:-1, None]
    return _Lookup(base, count, first, gap, closing, lo, hi, v_near, num, ex, ey, fans.gap_t[gap])


def _fans_visible(k: _Kernel, fans: _Fans, look: _Lookup, rows: np.ndarray, q: np.ndarray,
                  sight_range: float | None) -> np.ndarray:
    """(len(rows), M) whether origins `rows` of the block see each free, snapped q."""
    tol = k.tol
    p = fans.views.p[rows]
    wx = q[None, :, 0] - p[:, None, 0]
    wy = q[None, :, 1] - p[:, None, 1]
    length = np.hypot(wx, wy)
    theta = np.arctan2(wy, wx)
    cell = _bin(theta)
    cell += (rows * (_BINS + 1))[:, None]
    entry = look.base.take(cell)
    # the few directions that share a bin with critical angles: count those ≤ θ
    tie = np.flatnonzero(look.count.take(cell))
    if len(tie):
        c = cell.flat[tie]
        cnt, at, th = look.count.flat[c], look.first.flat[c], theta.flat[tie]
        add = np.zeros(len(tie), dtype=entry.dtype)
        for i in np.arange(cnt.max()):
            inside = i < cnt
            add += inside & (fans.angles[np.where(inside, at + i, 0)] <= th)
        entry.flat[tie] += add
    with np.errstate(divide="ignore", invalid="ignore"):
        dx, dy = wx / length, wy / length
        den = dx * look.ey.take(entry)
        den -= dy * look.ex.take(entry)
        t = look.num.take(entry) / den
    # the gap's edge decides where it is hit ahead; otherwise the gap's own distance does
    on_edge = (t >= 0) & (t < np.inf)
    vis = np.where(on_edge, length <= t + tol, length <= look.gap_t.take(entry) + tol)
    # a segment within tol of a neighbouring critical ray where it matters — at the ray's
    # vertex, if the segment reaches it, or at its own end — touches that vertex or runs
    # along the ray; the gap's edge does not decide it. Such a segment is within
    # 2·tol / min(|pq|, |pv|) rad of the ray (sin x ≥ 2x/π): only those are examined.
    off = np.minimum(theta - look.lo.take(entry), look.hi.take(entry) - theta)
    off -= 1e-12
    off *= np.minimum(length, look.v_near.take(entry))
    cand = np.flatnonzero((off <= 2 * tol) & (length > tol))
    if len(cand):
        e = entry.flat[cand]
        w = np.column_stack([wx.flat[cand], wy.flat[cand]])
        ln = length.flat[cand]
        near = np.zeros(len(cand), dtype=bool)
        for c in (look.gap[e], look.nxt_crit[e]):
            at_end = np.abs(_cross(fans.dirs[c], w))  # offset of q from the ray
            with np.errstate(invalid="ignore", divide="ignore"):
                at_vertex = at_end * fans.v_dist[c] / ln
            near |= ((at_end <= tol) | ((at_vertex <= tol) & (fans.v_dist[c] <= ln + tol))) \
                & ((fans.dirs[c] * w).sum(axis=1) >= 0)
        # those few segments get the ray test along their own direction
        if near.any():
            sel = cand[near]
            r = sel // q.shape[0]
            d = np.column_stack([dx.flat[sel], dy.flat[sel]])
            reach = _fan_rays(k, fans.views, rows[r], d)[0]
            vis.flat[sel] = length.flat[sel] <= reach + tol
    vis |= length <= tol
    if sight_range is not None:
        vis &= length <= sight_range
    return vis


def visible(world: World, p: np.ndarray, q: np.ndarray, sight_range: float | None = None) -> np.ndarray:
    """(N, M) line of sight between every p[i] and every q[j].

    Parameters
    ----------
    world : the World.
    p, q : (N, 2) and (M, 2) points (a single point may be given as (2,)).
    range : optional maximum length of a line of sight, metres.

    Returns
    -------
    Boolean array, True where the segment p[i]–q[j] is visible (both ends free, no obstacle
    interior crossed, boundary never left, length ≤ range).
    """
    p = as_points(p, "point")
    q = as_points(q, "point")
    if len(q) < len(p):
        return visible(world, q, p, sight_range).T
    k = _kernel(world)
    out = np.zeros((len(p), len(q)), dtype=bool)
    fp, fq = world.contains(p), world.contains(q)
    if not fq.any():
        return out
    p, q = _snap(k, p), _snap(k, q)
    qi = np.flatnonzero(fq)
    qs = q[qi]
    every_q = len(qi) == len(q)
    pi = np.flatnonzero(fp)
    rows_per_step = max(1, _ANSWER_ELEMENTS // len(qi))
    cols_per_step = min(len(qi), _ANSWER_ELEMENTS)
    for s in range(0, len(pi), _BLOCK):
        block = pi[s : s + _BLOCK]
        fans = _fans(k, p[block])
        look = _lookup(k, fans)
        for r in range(0, len(block), rows_per_step):
            rows = np.arange(r, min(r + rows_per_step, len(block)))
            for c in range(0, len(qi), cols_per_step):
                vis = _fans_visible(k, fans, look, rows, qs[c : c + cols_per_step], sight_range)
                if every_q:
                    out[block[rows], c : c + cols_per_step] = vis
                else:
                    out[np.ix_(block[rows], qi[c : c + cols_per_step])] = vis
    return out


def visibility_polygon(world: World, p: np.ndarray, sight_range: float | None = None) -> Polygon:
    """The exact visibility polygon V(p) (eq. 3.1) as a shapely Polygon.

    With `range`, V(p) is clipped to the disc of that radius (drawn with 256 segments).

    Raises
    ------
    SightlinkError if p is not in free space.
    """
    p = as_points(p, "observer")
    if len(p) != 1:
        raise SightlinkError("visibility_polygon takes one observer")
    if not world.contains(p)[0]:
        x, y = p[0]
        raise SightlinkError(f"observer at ({x:g}, {y:g}) is not in free space of world '{world.name}'")
    k = _kernel(world)
    fan = _fans(k, _snap(k, p))
    K = len(fan.angles)
    gaps = np.arange(K)
    r_plus = _gap_distance(k, fan, gaps, fan.dirs)
    r_minus = _gap_distance(k, fan, (gaps - 1) % K, fan.dirs)
    r = np.column_stack([r_minus, r_plus]).reshape(-1)
    # a ray that leaves p into blocked space is stopped within a few tol: that is p itself
    r[r <= 10 * k.tol] = 0.0
    d = np.repeat(fan.dirs, 2, axis=0)
    pts = fan.views.p[0] + r[:, None] * d
    # drop repeats (a vertex reached from both sides, runs of the observer itself)
    keep = np.hypot(*(pts - np.roll(pts, 1, axis=0)).T) > k.tol
    pts = pts[keep] if keep.any() else pts[:1]
    poly = Polygon(pts)
    if not poly.is_valid:
        poly = _largest_polygonal(shapely.make_valid(poly))
    if sight_range is not None:
        poly = _largest_polygonal(poly.intersection(shapely.Point(p[0]).buffer(sight_range, quad_segs=64)))
    return poly


def _largest_polygonal(geom) -> Polygon:
    if isinstance(geom, Polygon):
        return geom
    polys = polygons_of(geom)
    if not polys:
        return Polygon()
    merged = shapely.union_all(polys)
    if isinstance(merged, Polygon):
        return merged
    return max(merged.geoms, key=lambda g: g.area)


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
    k = _kernel(world)
    tol = k.tol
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
                res[j] = _inside_length(k, ob, a[jj], d[jj], dd[jj], ea, ee)
            out[idx, i] = res
    return out


def _inside_length(k, ob, a, d, dd, ea, ee) -> np.ndarray:
    tol = k.tol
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
