"""Independent references for the network, recovery and placement tests (no tests here).

Line of sight is decided by shapely alone (is the closed segment covered by the closed free
space?), connectivity by a plain breadth-first search; neither uses sightlink's kernel.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import shapely
from shapely.geometry import Point, Polygon, box

from planning.world import World

SIDE = 100.0


def random_world(rng: np.random.Generator, k: int | None = None) -> tuple[World, object]:
    """A 100 m square with k random convex obstacles (overlapping ones merge).

    Returns the World and our own free space (boundary minus obstacles) for the references.
    """
    k = int(rng.integers(1, 7)) if k is None else k
    obstacles = []
    for _ in range(k):
        c = rng.uniform(15, 85, 2)
        rad = rng.uniform(4, 14)
        pts = c + rng.uniform(-rad, rad, (int(rng.integers(3, 7)), 2))
        hull = shapely.convex_hull(shapely.multipoints(pts))
        if isinstance(hull, Polygon) and hull.area > 4.0:
            obstacles.append(hull)
    outer = box(0, 0, SIDE, SIDE)
    world = World.from_polygons(outer, obstacles, name="random")
    free = outer.difference(shapely.union_all(obstacles)) if obstacles else outer
    return world, free


def free_points(free, n: int, rng: np.random.Generator, clearance: float = 1e-3) -> np.ndarray:
    """n random points of free space at least `clearance` from blocked space."""
    inner = free.buffer(-clearance)
    out = []
    while len(out) < n:
        p = rng.uniform(0, SIDE, (4 * n, 2))
        ok = shapely.contains_xy(inner, p[:, 0], p[:, 1])
        out.extend(p[ok])
    return np.asarray(out[:n]).reshape(-1, 2)


def los(free, p, q, rad: float | None = None) -> np.ndarray:
    """(N, M) closed-segment line of sight, by shapely covers."""
    p = np.asarray(p, float).reshape(-1, 2)
    q = np.asarray(q, float).reshape(-1, 2)
    if len(p) == 0 or len(q) == 0:
        return np.zeros((len(p), len(q)), bool)
    a = np.repeat(p, len(q), axis=0)
    b = np.tile(q, (len(p), 1))
    same = np.all(a == b, axis=1)
    geoms = np.where(same, shapely.points(a), shapely.linestrings(np.stack([a, b], axis=1)))
    ok = shapely.covers(free, geoms)
    if rad is not None:
        ok &= np.hypot(*(a - b).T) <= rad
    return ok.reshape(len(p), len(q))


def bfs_components(adj: np.ndarray) -> list[set[int]]:
    n = len(adj)
    seen = [False] * n
    comps = []
    for s in range(n):
        if seen[s]:
            continue
        comp, todo = set(), deque([s])
        seen[s] = True
        while todo:
            u = todo.popleft()
            comp.add(u)
            for v in range(n):
                if adj[u][v] and not seen[v]:
                    seen[v] = True
                    todo.append(v)
        comps.append(comp)
    return comps


def brute_valid(free, q, r, rad=None, ignore=()) -> bool:
    """Valid (every unit but `ignore` seen, vehicles connected) by brute force."""
    q = np.asarray(q, float).reshape(-1, 2)
    r = np.asarray(r, float).reshape(-1, 2)
    vv = los(free, q, q, rad)
    vu = los(free, q, r, rad)
    need = [j for j in range(len(r)) if j not in set(ignore)]
    if need and not vu[:, need].any(axis=0).all():
        return False
    return len(bfs_components(vv)) == 1


def sample_in(poly, n: int, rng: np.random.Generator) -> np.ndarray:
    """Up to n uniform random points inside a polygon (rejection in its bounds)."""
    if poly.is_empty:
        return np.zeros((0, 2))
    x0, y0, x1, y1 = poly.bounds
    out = []
    for _ in range(50):
        p = np.column_stack([rng.uniform(x0, x1, 8 * n), rng.uniform(y0, y1, 8 * n)])
        out.extend(p[shapely.contains_xy(poly, p[:, 0], p[:, 1])])
        if len(out) >= n:
            break
    return np.asarray(out[:n]).reshape(-1, 2)


def path_is_free(free, path: np.ndarray, tol: float = 1e-7) -> bool:
    """Every leg in free space. Shortest paths run along obstacle edges, where a floating
    point segment strays 1e-15 m into the obstacle: so free space is widened by `tol`."""
    path = np.asarray(path, float).reshape(-1, 2)
    wide = free.buffer(tol)
    if len(path) == 1:
        return bool(wide.covers(Point(path[0])))
    return bool(shapely.covers(wide, shapely.linestrings(np.stack([path[:-1], path[1:]], 1))).all())


def path_length(path: np.ndarray) -> float:
    path = np.asarray(path, float).reshape(-1, 2)
    return float(np.sum(np.hypot(*np.diff(path, axis=0).T)))


def strayed_state(rng: np.random.Generator, n: int, m: int, rad: float | None = None,
                  strays: int = 1, k: int | None = None):
    """A world and a state that was valid until `strays` units wandered out of sight.

    Vehicles are drawn until they form one relay network, units until a vehicle sees them,
    then `strays` units are redrawn until no vehicle sees them (best effort: a few hundred
    draws each). Returns (world, free, q, r).
    """
    world, free = random_world(rng, k if k is not None else int(rng.integers(3, 10)))
    q = free_points(free, n, rng)
    for _ in range(200):
        vv = los(free, q, q, rad)
        if len(bfs_components(vv)) == 1:
            break
        q = free_points(free, n, rng)
    r = np.zeros((m, 2))
    for j in range(m):
        for _ in range(200):
            r[j] = free_points(free, 1, rng)[0]
            if los(free, q, r[j], rad).any():
                break
    for j in rng.permutation(m)[:strays]:
        for _ in range(200):
            r[j] = free_points(free, 1, rng)[0]
            if not los(free, q, r[j], rad).any():
                break
    return world, free, q, r


def chained_fleet(free, bounds, n: int, m: int, rad: float | None, strays: int,
                  rng: np.random.Generator):
    """Vehicles drawn one by one, each in sight of an earlier one (a connected relay
    network), units each in sight of some vehicle, then `strays` units redrawn out of sight."""
    x0, y0, x1, y1 = bounds

    def draw():
        while True:
            p = rng.uniform((x0, y0), (x1, y1))
            if free.buffer(-1e-3).contains(Point(p)):
                return p

    q = [draw()]
    while len(q) < n:
        p = draw()
        if los(free, p, np.asarray(q), rad).any():
            q.append(p)
    q = np.asarray(q)
    r = []
    while len(r) < m:
        p = draw()
        if los(free, q, p, rad).any():
            r.append(p)
    r = np.asarray(r)
    for j in range(strays):
        for _ in range(500):
            p = draw()
            if not los(free, q, p, rad).any():
                r[j] = p
                break
    return q, r
