"""Geometry kernel: visibility polygons and line-of-sight throughput.

- Exact visibility polygon on the cluttered world (target ≤ 5 ms each), against a
  ray-casting brute force that intersects 720 rays with the obstacle outlines one by one in
  shapely (an approximation, and still slower).
- LoS for 1,000 × 1,000 point pairs (target ≤ 1 s per million segments), against a loop that
  asks shapely whether free space covers each segment, with the free-space polygon plain and
  prepared (GEOS's indexed form).
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from common import best_of, row
from planning.visibility import visibility_polygon, visible
from planning.world import load_world


def _free_points(world, n, seed):
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = world.bounds
    pts = rng.uniform([x0, y0], [x1, y1], size=(4 * n, 2))
    return pts[world.contains(pts)][:n]


def _raycast_polygon(world, p, n_rays=720):
    outline = shapely.union_all([world.boundary.exterior, *[o.exterior for o in world.obstacles]])
    x0, y0, x1, y1 = world.bounds
    far = 2 * max(x1 - x0, y1 - y0)
    pts = []
    for a in np.linspace(0, 2 * np.pi, n_rays, endpoint=False):
        ray = LineString([p, p + far * np.array([np.cos(a), np.sin(a)])])
        hit = ray.intersection(outline)
        d = shapely.distance(shapely.Point(p), hit) if not hit.is_empty else far
        pts.append(p + d * np.array([np.cos(a), np.sin(a)]))
    return Polygon(pts)


def main(quick: bool = False) -> None:
    world = load_world("cluttered")
    obs = _free_points(world, 20 if quick else 200, 1)
    t_exact = best_of(lambda: [visibility_polygon(world, p) for p in obs], 1 if quick else 3) / len(obs)
    sample = obs[: 3 if quick else 10]
    t_ray = best_of(lambda: [_raycast_polygon(world, p) for p in sample], 1) / len(sample)
    row("visibility polygon, cluttered world", t_exact * 1e3, "ms", t_ray * 1e3, "<= 5 ms")

    for name in ("urban", "cluttered"):
        w = load_world(name)
        n = 300 if quick else 1000
        p, q = _free_points(w, n, 2), _free_points(w, n, 3)
        t = best_of(lambda: visible(w, p, q), 1 if quick else 3)
        per_million = t / (n * n) * 1e6
        k = 300 if quick else 2000
        segs = [LineString([a, b]) for a, b in zip(p[:k], np.roll(q, 7, axis=0)[:k])]
        free = shapely.from_wkb(shapely.to_wkb(w.free_space))  # a fresh, unprepared copy
        t_plain = best_of(lambda: [free.covers(s) for s in segs], 1) / k * 1e6
        shapely.prepare(free)
        t_prep = best_of(lambda: [free.covers(s) for s in segs], 1) / k * 1e6
        row(f"LoS {n} x {n}, {name}, s per million vs shapely loop", per_million, "s", t_plain, "<= 1 s")
        row(f"LoS {n} x {n}, {name}, s per million vs prepared loop", per_million, "s", t_prep)
