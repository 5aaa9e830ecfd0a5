"""Compiled line-of-sight kernel: segment tests that touch only the edges near the segment.

Problem
    The same decisions as the ray primitive of :mod:`planning.visibility` (first block along
    a segment, snapping to the outline within tol, the closed free-space test), for many
    segments, without testing every segment against every edge.

Method
    A uniform grid over the world's bounding box holds, per cell, the edges whose bounding
    box — widened by a margin of 1,000 tol — overlaps the cell (compressed rows, edges in
    increasing order). A segment walks the cells it crosses (Amanatides and Woo's traversal)
    and tests each edge once, with exactly the arithmetic of the numpy kernel, in the same
    order of operations, so every comparison sees the same floating-point numbers. An edge
    that can change a decision passes within a few hundred tol of the segment (the crossing
    parameter's rounding is bounded by the 2·tol its ends stand off the ray line), so it is
    in a visited cell; all others are farther than the margin. The decision "blocked" is
    monotone in the events, so a segment stops at its first blocking event.

    Snapping looks only at the edges of the point's cell. Free space is decided by the parity
    of crossings of a horizontal ray along the point's row of cells; a point within the
    margin of an edge is left undecided, and the caller asks the world's exact test for it,
    so the answer is the world's own.

Compilation
    numba with ``cache=True``: compiled code is cached on disk (beside this module, or in
    ``NUMBA_CACHE_DIR``), so a second process on the same install loads it in a fraction of a
    second instead of compiling (one to a few seconds per kernel). :mod:`planning.visibility`
    asks :func:`prepare` before a batch, with its estimate of the numpy kernel's time for it:
    kernels in the cache are loaded on the spot; otherwise one background thread compiles
    them (the call's own kernels first) while the numpy kernel answers, and a call whose numpy
    time would exceed what is left of the compile waits for it instead. That thread is the one
    thread in `planning`: it only compiles (pure code, no I/O but numba's cache files), and it
    is a daemon thread, so a short command exits without waiting for it (what it finished is
    cached; the next process goes on from there). ``SIGHTLINK_JIT=0`` forces the numpy kernel,
    ``=1`` this one (compiling on the calling thread); ``python -m planning.linkgraph`` fills
    the cache of every kernel at install time.

Complexity
    Per segment O(cells crossed + edges in them); per point O(cells in its row).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

try:  # the compiled kernel is optional: without numba the numpy kernel answers
    import numba
    from numba import njit
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None

log = logging.getLogger(__name__)

__all__ = ["EdgeGrid", "available", "edge_grid", "free_and_snap", "pairs_visible", "matrix_visible",
           # readiness of the compiled code, and what other compiled kernels build on
           # (planning.linkgraph): the grid's arguments in kernel order and the segment test
           "CALLS", "prepare", "ready", "cached", "compile_kernels", "warm", "grid_args", "blocked"]

#: decisions are made by edges within this many tol of a segment; see the module docstring
_MARGIN_TOLS = 1000.0
#: independent segments per task of the parallel loop
_PAIR_CHUNK = 4096
#: segments below which a batch stays on the calling thread: waking the other threads costs
#: more than it saves, and on a busy machine it can cost milliseconds
_PARALLEL_MIN = 50_000
_ANG_EPS = 1e-12


def available() -> bool:
    return numba is not None


_KERNELS = ("_free_and_snap", "_free_and_snap_par", "_pairs", "_matrix", "_pairs_serial", "_matrix_serial")
#: the kernel of each call type on the calling thread (points are snapped by `_free_and_snap`
#: once it is ready, by numpy before); the parallel ones come after
CALLS = {"pairs": ("_pairs_serial",), "matrix": ("_matrix_serial",), "snap": ("_free_and_snap",)}
_PARALLEL_OF = {"_free_and_snap": "_free_and_snap_par", "_pairs_serial": "_pairs", "_matrix_serial": "_matrix"}

#: seconds to compile one kernel, and to load the kernels of a call from the on-disk cache
#: (measured with numba 0.68 on 2 busy cores: 2–2.5 s per serial kernel, 4–7 s per parallel
#: one; loading 0.1–0.3 s)
COMPILE_S = 2.5
LOAD_S = 0.3  # after numba is imported


def ready(names=_KERNELS, space=None) -> bool:
    """Whether the kernels are compiled (or loaded) in this process already."""
    if numba is None:
        return False
    space = globals() if space is None else space
    return all(space[f].signatures for f in names)


def cached(names=_KERNELS, space=None) -> bool:
    """Whether numba's on-disk cache holds the kernels (so no compile is needed)."""
    if numba is None:
        return False
    space = globals() if space is None else space
    try:
        for f in names:
            if not space[f]._cache._cache_file._load_index():  # empty when stale or absent
                return False
    except AttributeError:  # a numba without this cache layout: assume cold
        return False
    return True


def unit_square():
    """The per-world arrays (as `planning.visibility` makes them) of a unit square: enough to
    compile on."""
    from types import SimpleNamespace

    sq = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    k = SimpleNamespace(a=sq, e=np.roll(sq, -1, axis=0) - sq, nxt=np.array([1, 2, 3, 0]), tol=1e-9)
    k.length = np.hypot(k.e[:, 0], k.e[:, 1])
    k.eu = k.e / k.length[:, None]
    k.w_out, k.w_in, k.w_kind = k.eu, -k.eu[[3, 0, 1, 2]], np.ones(4, np.int8)
    return k


def _samples() -> dict:
    """Arguments of the types every real call passes, per kernel (to compile by signature)."""
    g = grid_args(edge_grid(unit_square()))
    p = np.array([[0.25, 0.5], [0.75, 0.5]])
    snap = (p, *g, np.empty(2, np.int8), np.empty_like(p))
    pairs = (p, p[::-1].copy(), np.ones(2, np.bool_), np.inf, *g, np.zeros(2, np.bool_))
    matrix = (p, p, np.inf, *g, np.zeros((2, 2), np.bool_))
    return {"_free_and_snap": snap, "_free_and_snap_par": snap, "_pairs_serial": pairs, "_pairs": pairs,
            "_matrix_serial": matrix, "_matrix": matrix}


def compile_kernels(names, samples: dict, space=None) -> None:
    """Compile (or load from the on-disk cache) the named kernels for the argument types of
    `samples`, without running them."""
    space = globals() if space is None else space
    for f in names:
        fn = space[f]
        if not fn.signatures:
            fn.compile(tuple(numba.typeof(x) for x in samples[f]))


class _Background:
    """The one compile thread of the process and what it has done (see the module docstring)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.done = threading.Condition(self.lock)
        self.thread: threading.Thread | None = None
        self.failed: BaseException | None = None
        self.todo: tuple[str, ...] = ()
        self.current_since = 0.0  # when the kernel being compiled now was begun

    def running(self) -> bool:
        return self.thread is not None and self.thread.is_alive()

    def start(self, first) -> None:
        with self.lock:
            if self.thread is not None:
                return
            order = list(first) + ["_free_and_snap", "_pairs_serial", "_matrix_serial"]
            order += [_PARALLEL_OF[f] for f in order if f in _PARALLEL_OF]
            self.todo = tuple(dict.fromkeys(order))
            self.current_since = time.monotonic()
            self.thread = threading.Thread(target=self._run, name="sightlink-los-compile", daemon=True)
            self.thread.start()

    def _run(self) -> None:
        try:
            samples = _samples()
            for f in self.todo:
                self.current_since = time.monotonic()
                compile_kernels((f,), samples)
                with self.lock:
                    self.done.notify_all()
        except BaseException as exc:  # noqa: BLE001 - the numpy kernel answers from now on
            log.warning("compiling the line-of-sight kernel failed (%s); numpy answers", exc)
            self.failed = exc
        finally:
            with self.lock:
                self.done.notify_all()

    def remaining(self, names) -> float:
        """Seconds of compiling left before `names` are ready, at COMPILE_S per kernel."""
        todo = [f for f in self.todo if not globals()[f].signatures]
        needed = [f for f in names if f in todo]
        if not needed:
            return 0.0
        count = max(todo.index(f) for f in needed) + 1
        return max(0.0, count * COMPILE_S - (time.monotonic() - self.current_since))

    def wait(self, names) -> bool:
        with self.lock:
            while not ready(names) and self.failed is None and self.running():
                self.done.wait(0.5)
        return ready(names)


_BACKGROUND = _Background()


def prepare(call: str, numpy_seconds: float) -> bool:
    """Whether the compiled kernel answers this call (type `call` of CALLS), whose numpy kernel
    would take about `numpy_seconds`.

    Ready kernels answer at once. Kernels in the on-disk cache are loaded when that costs less
    than the numpy answer. Otherwise the background thread compiles them; the call waits for
    it when what is left of the compile is shorter than the numpy answer, and takes numpy
    otherwise.
    """
    names = CALLS[call]
    if numba is None or _BACKGROUND.failed is not None:
        return False
    if ready(names):
        return True
    if cached(names) and numpy_seconds >= LOAD_S and not _BACKGROUND.running():
        compile_kernels(names, _samples())
        _BACKGROUND.start(names)  # and the rest, from the cache or compiled, behind the call
        return True
    _BACKGROUND.start(names)
    if _BACKGROUND.remaining(names) < numpy_seconds:
        return _BACKGROUND.wait(names)
    return False


def warm() -> None:
    """Compile the kernels into the on-disk cache (run once after installing)."""
    compile_kernels(_KERNELS, _samples())


def compile_behind(call: str) -> None:
    """Begin compiling (or loading) the kernels in the background, those of `call` first."""
    if numba is not None:
        _BACKGROUND.start(CALLS[call])


def compiling() -> bool:
    """Whether the background thread is compiling (a numpy answer may switch to the compiled
    kernel between its blocks once `ready`)."""
    return _BACKGROUND.running()


def _parallel(name: str, n: int) -> bool:
    """Whether a batch of n takes the parallel kernel: large, and that kernel ready (or nothing
    compiling behind the call, so it may compile here)."""
    return n >= _PARALLEL_MIN and (bool(globals()[name].signatures) or not _BACKGROUND.running())


@dataclass(frozen=True)
class EdgeGrid:
    """Per-world arrays of the compiled kernel: one row of numbers per edge, and the cells.

    Row e of `edges`: start (x, y), end (x, y), edge vector, unit edge vector, length, the
    outgoing and the reversed incoming unit edge at its start vertex, the wedge kind there.
    """

    edges: np.ndarray  # (E, 16) float64
    x0: float
    y0: float
    h: float
    nx: int
    ny: int
    cell_start: np.ndarray
    cell_edges: np.ndarray
    tol: float
    margin: float


def edge_grid(k) -> EdgeGrid:
    """The cell index over the edges of a `planning.visibility.Kernel`."""
    a, e = k.a, k.e
    E = len(a)
    end = a[k.nxt]
    lo = np.minimum(a, end)
    hi = np.maximum(a, end)
    x0, y0 = lo.min(axis=0)
    x1, y1 = hi.max(axis=0)
    extent = max(x1 - x0, y1 - y0, 1.0)
    margin = _MARGIN_TOLS * k.tol
    pad = 2 * margin
    x0, y0, x1, y1 = x0 - 2 * pad, y0 - 2 * pad, x1 + 2 * pad, y1 + 2 * pad
    # about four cells per edge: most cells a segment crosses are empty or hold one edge;
    # the long boundary edges fill one row or column each
    cells = min(max(4 * E, 16), 1 << 20)
    h = max((x1 - x0) * (y1 - y0) / cells, (extent * 1e-6) ** 2) ** 0.5
    nx = max(1, int(math.ceil((x1 - x0) / h)))
    ny = max(1, int(math.ceil((y1 - y0) / h)))
    cx0 = np.clip(np.floor((lo[:, 0] - pad - x0) / h).astype(np.int64), 0, nx - 1)
    cx1 = np.clip(np.floor((hi[:, 0] + pad - x0) / h).astype(np.int64), 0, nx - 1)
    cy0 = np.clip(np.floor((lo[:, 1] - pad - y0) / h).astype(np.int64), 0, ny - 1)
    cy1 = np.clip(np.floor((hi[:, 1] + pad - y0) / h).astype(np.int64), 0, ny - 1)
    wx, wy = cx1 - cx0 + 1, cy1 - cy0 + 1
    count = wx * wy
    owner = np.repeat(np.arange(E), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    cx = cx0[owner] + local % wx[owner]
    cy = cy0[owner] + local // wx[owner]
    cell = cy * nx + cx
    order = np.lexsort((owner, cell))
    cell, owner = cell[order], owner[order]
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    np.cumsum(np.bincount(cell, minlength=nx * ny), out=start[1:])
    rows = np.zeros((E, 16))
    rows[:, 0:2], rows[:, 2:4], rows[:, 4:6], rows[:, 6:8] = a, end, e, k.eu
    rows[:, 8] = k.length
    rows[:, 9:11], rows[:, 11:13], rows[:, 13] = k.w_out, k.w_in, k.w_kind
    return EdgeGrid(rows, float(x0), float(y0), float(h), nx, ny, start,
                    np.ascontiguousarray(owner.astype(np.int64)), float(k.tol), float(margin))


#: numba's default threading layer runs one parallel kernel at a time: callers from several
#: threads (a daemon's workers) take turns
PARALLEL = threading.Lock()


def grid_args(g: EdgeGrid) -> tuple:
    """The grid's arrays and numbers in the order every kernel takes them."""
    return (g.edges, g.x0, g.y0, g.h, g.nx, g.ny, g.cell_start, g.cell_edges, g.tol, g.margin)


def free_and_snap(g: EdgeGrid, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) int8 free state (1 free, 0 not, -1 undecided: ask the world) and (N, 2) snapped."""
    pts = np.ascontiguousarray(pts, dtype=float)
    state = np.empty(len(pts), dtype=np.int8)
    out = np.empty_like(pts)
    if not _parallel("_free_and_snap_par", len(pts)):
        _free_and_snap(pts, *grid_args(g), state, out)
    else:
        with PARALLEL:
            _free_and_snap_par(pts, *grid_args(g), state, out)
    return state, out


def pairs_visible(g: EdgeGrid, a: np.ndarray, b: np.ndarray, ok: np.ndarray, sight_range: float) -> np.ndarray:
    """(N,) visibility of snapped segments a[k]–b[k] whose ends are free (`ok`)."""
    out = np.zeros(len(a), dtype=np.bool_)
    a = np.ascontiguousarray(a, dtype=float)
    b = np.ascontiguousarray(b, dtype=float)
    ok = np.ascontiguousarray(ok, dtype=np.bool_)
    if not _parallel("_pairs", len(a)):
        _pairs_serial(a, b, ok, float(sight_range), *grid_args(g), out)
        return out
    with PARALLEL:
        _pairs(a, b, ok, float(sight_range), *grid_args(g), out)
    return out


def matrix_visible(g: EdgeGrid, p: np.ndarray, q: np.ndarray, sight_range: float) -> np.ndarray:
    """(N, M) visibility between snapped free points p[i] and q[j] (rays from p)."""
    out = np.zeros((len(p), len(q)), dtype=np.bool_)
    p = np.ascontiguousarray(p, dtype=float)
    q = np.ascontiguousarray(q, dtype=float)
    if not _parallel("_matrix", len(p) * len(q)):
        _matrix_serial(p, q, float(sight_range), *grid_args(g), out)
        return out
    with PARALLEL:
        _matrix(p, q, float(sight_range), *grid_args(g), out)
    return out


if numba is not None:
    from numba import prange

    _jit = njit(cache=True, nogil=True, error_model="numpy")
    #: the batch kernels share their rows among the cores (numba's threads, one per core)
    _par = njit(cache=True, nogil=True, error_model="numpy", parallel=True)
    _inline = njit(cache=True, nogil=True, error_model="numpy", inline="always")

    @_inline
    def _cell_of(x, y, x0, y0, h, nx, ny):
        cx = int(math.floor((x - x0) / h))
        cy = int(math.floor((y - y0) / h))
        cx = min(max(cx, 0), nx - 1)
        cy = min(max(cy, 0), ny - 1)
        return cx, cy

    @_inline
    def _wedge_depth(r, dx, dy):
        c1 = r[9] * dy - r[10] * dx
        c0 = dx * r[12] - dy * r[11]
        kv = r[13]
        if kv > 0:
            return min(c1, c0)
        if kv < 0:
            return max(c1, c0)
        return c1

    @_inline
    def _edge_event(r, ox, oy, dx, dy, first_cell, tol):
        """The earliest event of edge row r and its start vertex on the ray (inf: none)."""
        t_best = np.inf
        ax, ay = r[0], r[1]
        sa = dx * (ay - oy)
        sa -= dy * (ax - ox)
        sb = dx * (r[3] - oy)
        sb -= dy * (r[2] - ox)
        pa, na = sa > tol, sa < -tol
        pb, nb = sb > tol, sb < -tol
        # (a) a proper crossing
        if (pa and nb) or (na and pb):
            num = (ax - ox) * r[5] - (ay - oy) * r[4]
            t = num / (sb - sa)
            if t > tol and t < t_best:
                t_best = t
        # (b) through the start vertex, (c) starting at it
        if not (pa or na):
            at = dx * (ax - ox) + dy * (ay - oy)
            if at >= -tol:
                if at <= tol:
                    depth = _wedge_depth(r, dx, dy)
                    tv = tol / max(depth, 0.0) if depth > 0 else np.inf
                elif _wedge_depth(r, dx, dy) > _ANG_EPS or _wedge_depth(r, -dx, -dy) > _ANG_EPS:
                    tv = at
                else:
                    tv = np.inf
                if tv < t_best:
                    t_best = tv
        # (c) starting on the edge's interior, pointing into the blocked side
        if first_cell:
            perp = r[6] * (oy - ay) - r[7] * (ox - ax)
            proj = r[6] * (ox - ax) + r[7] * (oy - ay)
            if abs(perp) <= tol and proj > tol and proj < r[8] - tol:
                depth = r[6] * dy - r[7] * dx
                if depth > 0:
                    ts = tol / max(depth, 0.0)
                    if ts < t_best:
                        t_best = ts
        return t_best

    @_inline
    def blocked(stamp, sid, ox, oy, dx, dy, ln, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin):
        """Whether the segment from (ox, oy) along unit (dx, dy) for ln is blocked:
        not ln <= first_block + tol, as the numpy kernel decides."""
        cx, cy = _cell_of(ox, oy, x0, y0, h, nx, ny)
        stepx = 1 if dx > 0 else -1
        stepy = 1 if dy > 0 else -1
        if dx != 0.0:
            tmx = (x0 + (cx + (1 if dx > 0 else 0)) * h - ox) / dx
            tdx = h / abs(dx)
        else:
            tmx = np.inf
            tdx = np.inf
        if dy != 0.0:
            tmy = (y0 + (cy + (1 if dy > 0 else 0)) * h - oy) / dy
            tdy = h / abs(dy)
        else:
            tmy = np.inf
            tdy = np.inf
        reach = ln + margin
        first = True
        while True:
            c = cy * nx + cx
            for i in range(cell_start[c], cell_start[c + 1]):
                e = cell_edges[i]
                if stamp[e] == sid:
                    continue
                stamp[e] = sid
                t = _edge_event(D[e], ox, oy, dx, dy, first, tol)
                if not (ln <= t + tol):
                    return True
            # edges near the start are all in the first cell (the start rule's candidates)
            first = False
            if tmx < tmy:
                if tmx > reach:
                    break
                cx += stepx
                tmx += tdx
                if cx < 0 or cx >= nx:
                    break
            else:
                if tmy > reach:
                    break
                cy += stepy
                tmy += tdy
                if cy < 0 or cy >= ny:
                    break
        return False

    @_inline
    def _free_and_snap_range(i0, i1, pts, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin,
                             state, out):
        stamp = np.full(len(D), -1, dtype=np.int64)
        for i in range(i0, i1):
            x, y = pts[i, 0], pts[i, 1]
            out[i, 0] = x
            out[i, 1] = y
            if not (math.isfinite(x) and math.isfinite(y)):
                state[i] = 0
                continue
            cx, cy = _cell_of(x, y, x0, y0, h, nx, ny)
            c = cy * nx + cx
            near = False
            best = np.inf
            best_e = -1
            best_proj = 0.0
            for j in range(cell_start[c], cell_start[c + 1]):
                e = cell_edges[j]
                r = D[e]
                rx = x - r[0]
                ry = y - r[1]
                perp = abs(r[6] * ry - r[7] * rx)
                proj = r[6] * rx + r[7] * ry
                if perp <= tol and proj >= -tol and proj <= r[8] + tol and perp < best:
                    best, best_e, best_proj = perp, e, proj
                # within the margin of an edge the parity below is not trusted
                tt = min(max(proj, 0.0), r[8])
                qx = rx - tt * r[6]
                qy = ry - tt * r[7]
                if qx * qx + qy * qy <= margin * margin:
                    near = True
            if best_e >= 0:
                r = D[best_e]
                t = min(max(best_proj, 0.0), r[8])
                sx = r[0] + t * r[6]
                sy = r[1] + t * r[7]
                if t <= tol:
                    sx, sy = r[0], r[1]
                if t >= r[8] - tol:
                    sx, sy = r[2], r[3]
                out[i, 0] = sx
                out[i, 1] = sy
            if near:
                state[i] = -1
                continue
            # parity of crossings of the shorter horizontal ray along the row
            right = cx >= nx // 2
            lo, hi = (cx, nx) if right else (0, cx + 1)
            odd = False
            for ccx in range(lo, hi):
                c = cy * nx + ccx
                for j in range(cell_start[c], cell_start[c + 1]):
                    e = cell_edges[j]
                    if stamp[e] == i:
                        continue
                    stamp[e] = i
                    r = D[e]
                    ya, yb = r[1], r[3]
                    if (ya > y) != (yb > y):
                        xi = r[0] + (y - ya) * r[4] / r[5]
                        if (xi > x) == right:
                            odd = not odd
            state[i] = 1 if odd else 0

    @_jit
    def _free_and_snap(pts, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin, state, out):
        _free_and_snap_range(0, len(pts), pts, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin,
                             state, out)

    @_par
    def _free_and_snap_par(pts, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin, state, out):
        n = len(pts)
        for c in prange((n + _PAIR_CHUNK - 1) // _PAIR_CHUNK):
            _free_and_snap_range(c * _PAIR_CHUNK, min(n, (c + 1) * _PAIR_CHUNK), pts, D, x0, y0, h, nx, ny,
                                 cell_start, cell_edges, tol, margin, state, out)

    @_jit
    def _pairs_chunks(c0, c1, a, b, ok, rng, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin, out):
        """Segments a[i]–b[i] of chunks c0..c1 of _PAIR_CHUNK (a stamp per chunk: chunks may
        run on any thread)."""
        n = len(a)
        for c in range(c0, c1):
            stamp = np.full(len(D), -1, dtype=np.int64)
            for i in range(c * _PAIR_CHUNK, min(n, (c + 1) * _PAIR_CHUNK)):
                if not ok[i]:
                    continue
                ox, oy = a[i, 0], a[i, 1]
                wx = b[i, 0] - ox
                wy = b[i, 1] - oy
                ln = math.hypot(wx, wy)
                if not (ln <= rng):
                    continue
                if not (ln > tol):
                    out[i] = True
                    continue
                out[i] = not blocked(stamp, i, ox, oy, wx / ln, wy / ln, ln, D, x0, y0, h, nx, ny,
                                      cell_start, cell_edges, tol, margin)

    @_jit
    def _matrix_rows(i0, i1, p, q, rng, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin, out):
        """Rows i0..i1: rays from p[i] to every q[j]."""
        M = len(q)
        for i in range(i0, i1):
            stamp = np.full(len(D), -1, dtype=np.int64)
            ox, oy = p[i, 0], p[i, 1]
            for j in range(M):
                wx = q[j, 0] - ox
                wy = q[j, 1] - oy
                ln = math.hypot(wx, wy)
                if not (ln <= rng):
                    continue
                if ln <= tol:
                    out[i, j] = True
                    continue
                out[i, j] = not blocked(stamp, j, ox, oy, wx / ln, wy / ln, ln, D, x0, y0, h,
                                         nx, ny, cell_start, cell_edges, tol, margin)

    # the batch kernels: one piece of work, on the calling thread (_serial) or shared among the
    # cores by chunks of segments or rows

    @_par
    def _pairs(a, b, ok, rng, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin, out):
        for c in prange((len(a) + _PAIR_CHUNK - 1) // _PAIR_CHUNK):
            _pairs_chunks(c, c + 1, a, b, ok, rng, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin, out)

    @_jit
    def _pairs_serial(a, b, ok, rng, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin, out):
        _pairs_chunks(0, (len(a) + _PAIR_CHUNK - 1) // _PAIR_CHUNK, a, b, ok, rng, D, x0, y0, h, nx, ny,
                      cell_start, cell_edges, tol, margin, out)

    @_par
    def _matrix(p, q, rng, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin, out):
        for i in prange(len(p)):
            _matrix_rows(i, i + 1, p, q, rng, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin, out)

    @_jit
    def _matrix_serial(p, q, rng, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin, out):
        _matrix_rows(0, len(p), p, q, rng, D, x0, y0, h, nx, ny, cell_start, cell_edges, tol, margin, out)


if __name__ == "__main__":  # python -m planning.losgrid: fill the cache of this module's kernels
    import time

    t0 = time.perf_counter()
    warm()
    print(f"line-of-sight kernel ready ({time.perf_counter() - t0:.1f} s)")
