"""Paths of equipment and workers on a site (dissertation §4.7, Algorithm 9).

- Trucks (§4.7.1): a Reeds-Shepp path (the truck may reverse, as a dump truck backs up to
  its load place) from :mod:`planning.motion`: the exact shortest steering when it is free,
  otherwise RRT* with a fixed seed; the truck is kept clear of obstacles by its
  circumscribed disc. :func:`motion_path` is the one call into ``planning.motion``.
- A crane's hook: the arc about the crane's base from one place to the other, the radius
  changing linearly when the places lie at different distances (the trolley moves while
  the jib slews); the hook is in the air, so static obstacles do not stop it.
- Workers (§4.7.2, Algorithm 9): a roadmap approximating the generalised Voronoi diagram,
  the Voronoi diagram of points on the obstacles' and the boundary's edges (the midpoints of
  the edges cut into pieces no longer than ``spacing``) with the Voronoi edges that come
  closer to an obstacle than the worker's radius removed; the start and goal join the
  roadmap at the nearest point of the nearest edge they can walk to straight (and to each
  other when nothing stands between them: nobody walks round a diagram in the open). Paths are all
  simple paths, lazily in order of length (networkx's Yen-style generator); the shortest is
  walked. O(|P| log |P|) for the diagram and O(|L| · edges) for the pruning (vectorised).

Every path is resampled at equal arc lengths, one sample per Δt at the body's speed.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import networkx as nx
import numpy as np
import shapely
from scipy.spatial import Voronoi

from planning.errors import SightlinkError
from planning.world import World

__all__ = ["Roadmap", "hook_arc", "motion_path", "resample", "roadmap", "truck_path", "worker_paths"]


# ------------------------------------------------------------------ planning.motion adapter
def motion_path(world: World, start: np.ndarray, goal: np.ndarray, turning_radius: float, radius: float,
                seed: int = 0, iterations: int = 150) -> np.ndarray | None:
    """Dense poses (P, 3) of a Reeds-Shepp path from ``start`` to ``goal`` (x, y, yaw), or None.

    The only place that calls :mod:`planning.motion`: the exact steering first, RRT* when
    the straight steering hits an obstacle. The goal is reached to within 0.5 m, any yaw
    for RRT*; the returned path ends at the goal pose exactly when the steering is used.
    """
    from planning.motion import GoalRegion, ValidityChecker, make_space, plan_path

    space = make_space("reedsshepp", turning_radius)
    validity = ValidityChecker(world, space, radius)
    if not validity.states_valid(np.array([start, goal], float)).all():
        return None
    st = space.steer(np.asarray(start, float), np.asarray(goal, float))
    if bool(validity.motions_valid(st)[0]):
        poses, _ = st.interpolate(0.25)
        return poses
    result = plan_path(world, np.asarray(start, float), GoalRegion.point(goal[0], goal[1], 0.5),
                       vehicle="reedsshepp", turning_radius=turning_radius, radius=radius,
                       method="rrtstar", iterations=iterations, seed=seed, resolution=0.25)
    sol = result[0] if isinstance(result, tuple) else getattr(result, "solution", result)
    return np.asarray(sol.poses, float) if sol.found else None


def truck_path(world: World, start, goal, turning_radius: float, radius: float, seed: int = 0) -> np.ndarray:
    """A truck's path, or SightlinkError naming the two places when there is none."""
    poses = motion_path(world, start, goal, turning_radius, radius, seed)
    if poses is None:
        raise SightlinkError(f"no truck path from ({start[0]:g}, {start[1]:g}) to ({goal[0]:g}, {goal[1]:g})")
    return poses


def resample(poses: np.ndarray, step: float) -> np.ndarray:
    """Poses at equal arc lengths ``step`` (the last one at the end) along a dense path (P, 3)."""
    poses = np.asarray(poses, float)
    if len(poses) < 2:
        return poses[:1].copy()
    seg = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    s = np.r_[0.0, np.cumsum(seg)]
    total = s[-1]
    if total <= 1e-9:
        return poses[:1].copy()
    n = max(1, math.ceil(total / step - 1e-9))
    q = np.minimum(np.arange(n + 1) * step, total)
    yaw = np.unwrap(poses[:, 2])
    return np.c_[np.interp(q, s, poses[:, 0]), np.interp(q, s, poses[:, 1]), np.interp(q, s, yaw)]


def hook_arc(base, a, b, step: float) -> np.ndarray:
    """The hook's poses from place ``a`` to place ``b`` about ``base``, one per ``step`` metres."""
    bx, by = float(base[0]), float(base[1])
    a0, a1 = math.atan2(a[1] - by, a[0] - bx), math.atan2(b[1] - by, b[0] - bx)
    r0, r1 = math.hypot(a[0] - bx, a[1] - by), math.hypot(b[0] - bx, b[1] - by)
    da = (a1 - a0 + math.pi) % (2 * math.pi) - math.pi  # the shorter way round
    t = np.linspace(0.0, 1.0, 400)
    ang, rad = a0 + da * t, r0 + (r1 - r0) * t
    dense = np.c_[bx + rad * np.cos(ang), by + rad * np.sin(ang), ang + math.copysign(math.pi / 2, da or 1.0)]
    return resample(dense, step)


def polyline_poses(points: np.ndarray, step: float) -> np.ndarray:
    """Poses along a polyline (n, 2), heading along each leg, one per ``step`` metres."""
    pts = np.asarray(points, float)
    d = np.diff(pts, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0]) if len(d) else np.zeros(0)
    yaw = np.r_[yaw, yaw[-1:]] if len(yaw) else np.zeros(1)
    return resample(np.c_[pts, yaw], step)


# ------------------------------------------------------------------ Algorithm 9
@dataclass(frozen=True)
class Roadmap:
    """The generalised Voronoi roadmap of a world for bodies of ``clearance``."""

    graph: nx.Graph  # nodes are (x, y) tuples; edge attribute "weight" = length
    free: shapely.Geometry  # free space shrunk by the clearance: where a worker's centre may be
    segments: np.ndarray  # (E, 2, 2) the roadmap's edges, for pictures


def _edge_points(world: World, spacing: float) -> np.ndarray:
    e = np.asarray(world.edges, float)  # (E, 2, 2)
    out = []
    for (x0, y0), (x1, y1) in e:
        k = max(1, math.ceil(math.hypot(x1 - x0, y1 - y0) / spacing))
        t = (np.arange(k) + 0.5) / k
        out.append(np.c_[x0 + (x1 - x0) * t, y0 + (y1 - y0) * t])
    return np.unique(np.round(np.concatenate(out), 6), axis=0)


def roadmap(world: World, clearance: float, spacing: float = 2.0) -> Roadmap:
    """Algorithm 9 lines 1-11: the Voronoi roadmap of the world's edges."""
    pts = _edge_points(world, spacing)
    vor = Voronoi(pts)
    ridges = np.array([r for r in vor.ridge_vertices if -1 not in r], int).reshape(-1, 2)
    free = world.free_space.buffer(-clearance) if clearance > 0 else world.free_space
    segs = vor.vertices[ridges]  # (R, 2, 2)
    keep = shapely.covers(free, shapely.linestrings(segs)) if len(segs) else np.zeros(0, bool)
    segs = segs[keep]
    g = nx.Graph()
    for (ax, ay), (bx, by) in segs:
        a, b = (round(ax, 6), round(ay, 6)), (round(bx, 6), round(by, 6))
        if a != b:
            g.add_edge(a, b, weight=math.hypot(bx - ax, by - ay))
    return Roadmap(g, free, segs)


def _attach(rm: Roadmap, g: nx.Graph, q: tuple[float, float], label: str) -> tuple[float, float]:
    """Algorithm 9 lines 12-13: join q to the nearest point of the nearest reachable edge."""
    q = (float(q[0]), float(q[1]))
    if not shapely.covers(rm.free, shapely.Point(q)):
        raise SightlinkError(f"{label} ({q[0]:g}, {q[1]:g}) is too close to an obstacle or outside the site")
    if not len(rm.segments):
        raise SightlinkError(f"{label}: the site has no roadmap (no room between the obstacles)")
    edges = list(g.edges())
    a = np.array([e[0] for e in edges], float)
    b = np.array([e[1] for e in edges], float)
    ab = b - a
    t = np.clip(((np.asarray(q) - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
    foot = a + t[:, None] * ab
    d = np.hypot(*(foot - np.asarray(q)).T)
    for i in np.argsort(d, kind="stable")[:64]:
        p = (round(float(foot[i, 0]), 6), round(float(foot[i, 1]), 6))
        if p != q and not shapely.covers(rm.free, shapely.LineString([q, p])):
            continue
        u, v = edges[i]
        if p not in (u, v):  # split the edge at the foot of the normal
            g.remove_edge(u, v)
            g.add_edge(u, p, weight=math.dist(u, p))
            g.add_edge(p, v, weight=math.dist(p, v))
        if p != q:
            g.add_edge(q, p, weight=math.dist(q, p))
        return q
    raise SightlinkError(f"{label} ({q[0]:g}, {q[1]:g}) cannot reach the roadmap in a straight line")


def worker_paths(rm: Roadmap, start, goal, label: str = "worker") -> Iterator[np.ndarray]:
    """Algorithm 9 lines 12-15: all simple paths start → goal, lazily, shortest first, as (n, 2)."""
    g = rm.graph.copy()
    s = _attach(rm, g, start, f"{label} start")
    t = _attach(rm, g, goal, f"{label} goal")
    if s == t:
        yield np.array([s, t], float)
        return
    if shapely.covers(rm.free, shapely.LineString([s, t])):
        g.add_edge(s, t, weight=math.dist(s, t))  # in the open a worker walks straight
    if not nx.has_path(g, s, t):
        raise SightlinkError(f"{label}: goal ({t[0]:g}, {t[1]:g}) cannot be reached from ({s[0]:g}, {s[1]:g})")
    for path in nx.shortest_simple_paths(g, s, t, weight="weight"):
        yield np.array(path, float)


def shortest_worker_path(rm: Roadmap, start, goal, label: str = "worker") -> np.ndarray:
    """The shortest of :func:`worker_paths`."""
    return next(worker_paths(rm, start, goal, label))
