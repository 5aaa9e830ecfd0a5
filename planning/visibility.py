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
    first_block: O(N·(V + E)) time, O(chunk·V) memory. visibility_polygon: O(V·E) per observer, observers in blocks.
    visible: O(min(N, M)·V·E + N·M) time, O(block·(V + bins) + M) memory beyond the result.
"""

from __future__ import annotations

import logging
import os
import threading
import weakref
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon

from planning.errors import SightlinkError
from planning.world import World, as_points, polygons_of

__all__ = [
    "first_block",
    "visibility_polygon",
    "visible",
    "visible_pairs",
    # for the modules that build on the kernels (relaymap's link graph): the per-world edge
    # arrays, the compiled kernel's grid when it answers, the free-and-snap of points
    "Kernel",
    "kernel",
    "compiled_grid",
    "free_and_snapped",
    "numpy_seconds",
]

log = logging.getLogger(__name__)

_ANG_EPS = 1e-12
#: float64 elements per temporary array in one chunk of rays
_CHUNK_ELEMENTS = 1 << 21
#: vertex tests per chunk of a block's fan rays (small enough to stay in cache)
_FAN_CHUNK = 1 << 15


@dataclass(frozen=True)
class Kernel:
    """Per-world arrays for the ray primitive (one per world, :func:`kernel`)."""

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


_KERNELS: "weakref.WeakKeyDictionary[World, Kernel]" = weakref.WeakKeyDictionary()


def kernel(world: World) -> Kernel:
    """The world's edge arrays for the ray primitive, built once per world."""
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
        k = Kernel(a, e, eu, length, world.edge_next.copy(), prev.copy(), _cross(a, e), w_out, w_in, kind, world.tol)
        _KERNELS[world] = k
    return k


#: the numpy kernel's time per call type, fitted on `cluttered` (270 edges) and `urban` (57)
#: on 2 cores: `visible_pairs` ≈ 7.4e-8 s per segment·edge (20 s per million segments on
#: `cluttered`); `visible` ≈ 2.4e-7 s·min(N, M)·E^1.5 for the fans plus 5e-8 s·N·M for the
#: answers (1.1 s for 1,000 × 1,000 on `cluttered`, 0.15 s on `urban`)
NUMPY_PAIR_S = 7.4e-8
NUMPY_FAN_S = 2.4e-7
NUMPY_ANSWER_S = 5e-8
#: numpy time below which a call never loads numba: a command that needs a few tests starts
#: as fast as before, and no compile is begun for it
JIT_MIN_SECONDS = 0.05
#: seconds to import numba and load a first kernel from its on-disk cache (0.5 s idle on 2
#: cores, 1–2 s busy): a call cheaper than that in numpy loads the compiled kernel behind it
IMPORT_S = 0.5


def numpy_seconds(call: str, n: int, m: int, edges: int) -> float:
    """Estimated seconds of the numpy kernel for `visible_pairs` of n segments (``"pairs"``)
    or `visible` of n × m points (``"matrix"``) in a world of `edges` edges."""
    if call == "pairs":
        return NUMPY_PAIR_S * n * edges
    return NUMPY_FAN_S * min(n, m) * edges ** 1.5 + NUMPY_ANSWER_S * n * m


_GRIDS: "weakref.WeakKeyDictionary[World, object]" = weakref.WeakKeyDictionary()
#: planning.losgrid once imported completely (by a call, or by the thread that loads it
#: behind a numpy answer), and that thread
_LOSGRID = None
_LOADER: threading.Thread | None = None
_LOADER_LOCK = threading.Lock()


def _import_losgrid():
    global _LOSGRID
    from planning import losgrid

    _LOSGRID = losgrid
    return losgrid


def _load_behind(call: str) -> None:
    """Import numba and the compiled kernel on a daemon thread, and begin its compile (or its
    load from the on-disk cache), while this call answers in numpy. The one thread of this
    module; it runs no line-of-sight test itself."""
    global _LOADER
    with _LOADER_LOCK:
        if _LOADER is not None:
            return

        def load() -> None:
            try:
                lg = _import_losgrid()
                if lg.available():
                    lg.compile_behind(call)
            except Exception:  # noqa: BLE001 - numpy keeps answering
                log.warning("loading the compiled line-of-sight kernel failed", exc_info=True)

        _LOADER = threading.Thread(target=load, name="sightlink-los-load", daemon=True)
        _LOADER.start()


def compiled_grid(world: World, k: Kernel, call: str, seconds: float):
    """The compiled kernel's cell index for a call of type `call` whose numpy answer would take
    about `seconds`, or None for the numpy kernel.

    Below JIT_MIN_SECONDS numba is not even loaded; below IMPORT_S it is loaded behind the
    call; above, :func:`planning.losgrid.prepare` decides (load from the cache, compile in
    the background, or wait for that compile). ``SIGHTLINK_JIT=0`` always takes numpy,
    ``=1`` the compiled kernel when numba imports.
    """
    choice = os.environ.get("SIGHTLINK_JIT", "")
    if choice == "0" or seconds <= 0:
        return None
    lg = _LOSGRID
    if choice == "1":
        lg = lg or _import_losgrid()
        if not lg.available():
            return None
    elif lg is None or not lg.ready(lg.CALLS[call]):
        if seconds < JIT_MIN_SECONDS:
            return None
        if lg is None and seconds < IMPORT_S:
            _load_behind(call)
            return None
        lg = lg or _import_losgrid()
        if not lg.prepare(call, seconds):
            return None
    g = _GRIDS.get(world)
    if g is None:
        g = lg.edge_grid(k)
        _GRIDS[world] = g
    return g


def free_and_snapped(world: World, k: Kernel, g, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """world.contains(pts) and the snapped points: from the compiled kernel when `g` is given
    and its kernel is ready (the world's own test decides the few points near the outline),
    else from numpy. Both give the same numbers."""
    if g is not None:
        from planning import losgrid

        if losgrid.ready(losgrid.CALLS["snap"]) or not losgrid.compiling():
            state, snapped = losgrid.free_and_snap(g, pts)
            free = state == 1
            ask = np.flatnonzero(state < 0)
            if len(ask):
                free[ask] = world.contains(pts[ask])
            return free, snapped
    return world.contains(pts), _snap(k, pts)


def _switch(world: World, k: Kernel, call: str):
    """Between the blocks of a numpy answer: the compiled kernel's grid once a background
    compile has made it ready, else None."""
    lg = _LOSGRID
    if lg is None or os.environ.get("SIGHTLINK_JIT") == "0" or not lg.ready(lg.CALLS[call]):
        return None
    return compiled_grid(world, k, call, np.inf)


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _wedge_depth(k: Kernel, vtx: np.ndarray, d: np.ndarray) -> np.ndarray:
    """How far direction d[i] points into the blocked wedge at vertex vtx[i]: the sine of its
    angle to the nearer side of the wedge, > 0 inside, ≤ 0 outside."""
    w1, w0, kind = k.w_out[vtx], k.w_in[vtx], k.w_kind[vtx]
    c1 = _cross(w1, d)  # > 0: d is counter-clockwise of the outgoing edge
    c0 = _cross(d, w0)  # > 0: d is clockwise of the incoming edge (reversed)
    return np.where(kind > 0, np.minimum(c1, c0), np.where(kind < 0, np.maximum(c1, c0), c1))


def _in_wedge(k: Kernel, vtx: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Whether direction d[i] lies strictly inside the blocked wedge at vertex vtx[i]."""
    return _wedge_depth(k, vtx, d) > _ANG_EPS


def _start_depth_distance(depth: np.ndarray, tol: float) -> np.ndarray:
    """Where a ray that leaves the outline into blocked space at angle sin⁻¹(depth) is more
    than tol deep: a ray that stays within tol of the outline still runs along it."""
    with np.errstate(divide="ignore"):
        return np.where(depth > 0, tol / np.maximum(depth, 0.0), np.inf)


def _snap(k: Kernel, pts: np.ndarray) -> np.ndarray:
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


def _views(k: Kernel, p: np.ndarray) -> _Views:
    rx = p[:, None, 0] - k.a[None, :, 0]
    ry = p[:, None, 1] - k.a[None, :, 1]
    facing = k.eu[None, :, 0] * ry - k.eu[None, :, 1] * rx  # signed distance from each edge's line, > 0 blocked side
    front = facing < -k.tol
    online = np.abs(facing) <= k.tol
    cols = front | front[:, k.prev] | online | online[:, k.prev]
    proj = k.eu[None, :, 0] * rx + k.eu[None, :, 1] * ry
    on_edge = online & (proj > k.tol) & (proj < k.length[None, :] - k.tol)
    return _Views(p, cols, front, on_edge)


def _crossing_block(k: Kernel, side: np.ndarray, ri: np.ndarray, ej: np.ndarray, fe: np.ndarray,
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


def _vertex_block(k: Kernel, dd: np.ndarray, oo: np.ndarray, ri: np.ndarray, vi: np.ndarray, m: int) -> np.ndarray:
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


def _ray_events(k: Kernel, origin: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


def _fan_rays(k: Kernel, views: _Views, ro: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
    k = kernel(world)
    return _ray_events(k, _snap(k, o), d / norm[:, None])[0]


def visible_pairs(world: World, a: np.ndarray, b: np.ndarray, sight_range: float | None = None) -> np.ndarray:
    """(N,) line of sight for the segments a[k]–b[k].

    O(N·E) with the numpy kernel; with the compiled one (large batches) O(cells crossed and
    the edges in them) per segment. Both decide alike.
    """
    a = as_points(a, "segment start")
    b = as_points(b, "segment end")
    if a.shape != b.shape:
        raise SightlinkError(f"segment starts and ends differ in number: {len(a)} vs {len(b)}")
    k = kernel(world)
    g = compiled_grid(world, k, "pairs", numpy_seconds("pairs", len(a), 1, len(k.a)))
    fa, a = free_and_snapped(world, k, g, a)
    fb, b = free_and_snapped(world, k, g, b)
    ok = fa & fb
    if g is not None:
        from planning import losgrid

        return losgrid.pairs_visible(g, a, b, ok, np.inf if sight_range is None else sight_range)
    w = b - a
    length = np.hypot(w[:, 0], w[:, 1])
    if sight_range is not None:
        ok &= length <= sight_range
    test = ok & (length > k.tol)
    idx = np.flatnonzero(test)
    # in chunks: a compile finished in the background takes over the rest
    step = max(1, _CHUNK_ELEMENTS // max(len(k.a), 1))
    for s in range(0, len(idx), step):
        g = _switch(world, k, "pairs")
        if g is not None:
            from planning import losgrid

            rest = idx[s:]
            ok[rest] = losgrid.pairs_visible(g, a[rest], b[rest], np.ones(len(rest), bool),
                                             np.inf if sight_range is None else sight_range)
            break
        i = idx[s : s + step]
        t, _ = _ray_events(k, a[i], w[i] / length[i, None])
        ok[i] = length[i] <= t + k.tol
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


def _fans(k: Kernel, p: np.ndarray) -> _Fans:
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


def _gap_distance(k: Kernel, fans: _Fans, gap: np.ndarray, d: np.ndarray) -> np.ndarray:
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


def _lookup(k: Kernel, fans: _Fans) -> _Lookup:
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


def _fans_visible(k: Kernel, fans: _Fans, look: _Lookup, rows: np.ndarray, q: np.ndarray,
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
    sight_range : optional maximum length of a line of sight, metres.

    Returns
    -------
    Boolean array, True where the segment p[i]–q[j] is visible (both ends free, no obstacle
    interior crossed, boundary never left, length ≤ range).
    """
    p = as_points(p, "point")
    q = as_points(q, "point")
    if len(q) < len(p):
        return visible(world, q, p, sight_range).T
    k = kernel(world)
    g = compiled_grid(world, k, "matrix", numpy_seconds("matrix", len(p), len(q), len(k.a)))
    fp, p = free_and_snapped(world, k, g, p)
    fq, q = free_and_snapped(world, k, g, q)
    out = np.zeros((len(p), len(q)), dtype=bool)
    pi, qi = np.flatnonzero(fp), np.flatnonzero(fq)
    if not (len(pi) and len(qi)):
        return out
    every = len(pi) == len(p) and len(qi) == len(q)
    rng = np.inf if sight_range is None else sight_range
    if g is not None:
        from planning import losgrid

        vis = losgrid.matrix_visible(g, p[pi], q[qi], rng)
        if every:
            return vis
        out[np.ix_(pi, qi)] = vis
        return out
    qs = q[qi]
    every_q = len(qi) == len(q)
    rows_per_step = max(1, _ANSWER_ELEMENTS // len(qi))
    cols_per_step = min(len(qi), _ANSWER_ELEMENTS)
    for s in range(0, len(pi), _BLOCK):
        g = _switch(world, k, "matrix")
        if g is not None:  # a compile finished in the background: it answers the rest
            from planning import losgrid

            out[np.ix_(pi[s:], qi)] = losgrid.matrix_visible(g, p[pi[s:]], qs, rng)
            break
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


def visibility_polygon(world: World, p: np.ndarray, sight_range: float | None = None):
    """The exact visibility polygon V(p) (eq. 3.1) of each observer, as shapely Polygons.

    Parameters
    ----------
    p : one observer (2,), or observers (N, 2).
    sight_range : optional; V(p) is then clipped to the disc of that radius (256 segments).

    Returns
    -------
    A Polygon for one observer given as (2,); an (N,) object array of Polygons for (N, 2)
    (the fans of a block of observers are built together).

    Raises
    ------
    SightlinkError if an observer is not in free space.
    """
    single = np.ndim(p) == 1
    pts = as_points(p, "observer")
    free = world.contains(pts)
    if not free.all():
        x, y = pts[int(np.flatnonzero(~free)[0])]
        raise SightlinkError(f"observer at ({x:g}, {y:g}) is not in free space of world '{world.name}'")
    k = kernel(world)
    out = np.empty(len(pts), dtype=object)
    for s0 in range(0, len(pts), _BLOCK):
        block = pts[s0 : s0 + _BLOCK]
        fans = _fans(k, _snap(k, block))
        gaps = np.arange(len(fans.angles))
        first = fans.start[:-1][fans.owner]
        prev = first + (gaps - first - 1) % np.diff(fans.start)[fans.owner]
        r_plus = _gap_distance(k, fans, gaps, fans.dirs)
        r_minus = _gap_distance(k, fans, prev, fans.dirs)
        for b in range(len(block)):
            sl = slice(fans.start[b], fans.start[b + 1])
            out[s0 + b] = _polygon_of_fan(k, fans.views.p[b], fans.dirs[sl], r_minus[sl], r_plus[sl],
                                          block[b], sight_range)
    return out[0] if single else out


def _polygon_of_fan(k: Kernel, origin: np.ndarray, dirs: np.ndarray, r_minus: np.ndarray,
                    r_plus: np.ndarray, observer: np.ndarray, sight_range: float | None) -> Polygon:
    """V(p) from the one-sided limits at the critical directions of one observer's fan."""
    r = np.column_stack([r_minus, r_plus]).reshape(-1)
    # a ray that leaves p into blocked space is stopped within a few tol: that is p itself
    r[r <= 10 * k.tol] = 0.0
    d = np.repeat(dirs, 2, axis=0)
    pts = origin + r[:, None] * d
    # drop repeats (a vertex reached from both sides, runs of the observer itself)
    keep = np.hypot(*(pts - np.roll(pts, 1, axis=0)).T) > k.tol
    pts = pts[keep] if keep.any() else pts[:1]
    poly = Polygon(pts)
    if not poly.is_valid:
        poly = _largest_polygonal(shapely.make_valid(poly))
    if sight_range is not None:
        poly = _largest_polygonal(poly.intersection(shapely.Point(observer).buffer(sight_range, quad_segs=64)))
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
