"""Geometry kernel: line-of-sight throughput, the compiled kernel's start-up, visibility polygons.

Every ratio is reference time / our time (above 1: we are faster), both measured in this
process on the same segments; times are medians over repeats.

- `visible` for 1,000 × 1,000 point pairs and `visible_pairs` for independent segments, on
  the cluttered and urban worlds (target ≤ 0.15 s and ≤ 0.5 s per million segments), against
  the strongest simple alternative: one vectorised shapely call, ``covers(free_space, lines)``
  on the prepared free-space polygon (GEOS's indexed form), on a sample of the same segments.
- The compiled kernel cold (no on-disk cache: compiling) and warm (a new process loading the
  cache), each in a fresh process.
- Exact visibility polygons on the cluttered world (target ≤ 5 ms each), against ray casting
  with 720 rays intersected with the outlines in shapely (an approximation, and slower).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from common import load, median_of, row, table_row
from planning.visibility import visibility_polygon, visible, visible_pairs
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


def shapely_covers_per_million(world, a, b, repeat=3) -> float:
    """Seconds per million segments of vectorised shapely `covers` on the prepared free space."""
    free = shapely.from_wkb(shapely.to_wkb(world.free_space))
    shapely.prepare(free)
    lines = shapely.linestrings(np.stack([a, b], axis=1))
    return median_of(lambda: shapely.covers(free, lines), repeat) / len(a) * 1e6


def _jit_start(cache_dir: str) -> float:
    """Seconds for a fresh process to import the kernel and run it once (compile or load)."""
    code = ("import time; t = time.perf_counter(); from planning import losgrid; losgrid.warm(); "
            "print(time.perf_counter() - t)")
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900)
    return float(out.stdout.strip().splitlines()[-1])


def main(quick: bool = False) -> None:
    print(f"  ratios: reference time / our time, medians; {load()}")
    try:
        from planning import losgrid
    except ImportError:
        losgrid = None
    if losgrid is not None and losgrid.available() and os.environ.get("SIGHTLINK_BENCH_COLD") != "0":
        with tempfile.TemporaryDirectory() as d:
            cold = _jit_start(d)
            warm = _jit_start(d)
        row("compiled kernel start, cold (compile, once)", cold, "s")
        row("compiled kernel start, warm (load from cache)", warm, "s")
        table_row("compiled LoS kernel, first use in a process", "no compile of seconds in a CLI",
                  f"cold {cold:.1f} s (once per install), warm {warm:.2f} s; numpy below "
                  f"the work where it pays")
    if losgrid is not None and losgrid.available():
        losgrid.warm()

    for name in ("cluttered", "urban"):
        w = load_world(name)
        n = 300 if quick else 1000
        p, q = _free_points(w, n, 2), _free_points(w, n, 3)
        visible(w, p[:50], q[:50])
        t = median_of(lambda: visible(w, p, q), 1 if quick else 3) / (n * n) * 1e6
        k = 20_000 if quick else 100_000
        rng = np.random.default_rng(4)
        i, j = rng.integers(0, n, k), rng.integers(0, n, k)
        t_ref = shapely_covers_per_million(w, p[i], q[j], 1 if quick else 3)
        row(f"visible {n} x {n}, {name}, s per million", t, "s", t_ref, "<= 0.15 s")
        if name == "cluttered":
            table_row(f"`visible`, {n:,} × {n:,} on `cluttered`", "≤ 0.15 s per million",
                      f"{t:.3g} s per million", t_ref / t, "vectorised shapely covers")

        m = 50_000 if quick else 200_000
        a, b = _free_points(w, m, 5), _free_points(w, m, 6)
        m = min(len(a), len(b))
        a, b = a[:m], b[:m]
        t = median_of(lambda: visible_pairs(w, a, b), 1 if quick else 3) / m * 1e6
        t_ref = shapely_covers_per_million(w, a[:k], b[:k], 1 if quick else 3)
        row(f"visible_pairs, {m:,} independent segments, {name}, s per million", t, "s", t_ref, "<= 0.5 s")
        if name == "cluttered":
            table_row("`visible_pairs`, independent segments, `cluttered`",
                      "≤ 0.5 s per million, faster than shapely", f"{t:.3g} s per million", t_ref / t,
                      "vectorised shapely covers")

    world = load_world("cluttered")
    obs = _free_points(world, 20 if quick else 200, 1)
    visibility_polygon(world, obs[0])
    t_exact = median_of(lambda: [visibility_polygon(world, p) for p in obs], 1 if quick else 3) / len(obs)
    try:
        t_array = median_of(lambda: visibility_polygon(world, obs), 1 if quick else 3) / len(obs)
    except Exception:  # one observer at a time only
        t_array = None
    sample = obs[: 3 if quick else 10]
    t_ray = median_of(lambda: [_raycast_polygon(world, p) for p in sample], 1) / len(sample)
    row("visibility polygon, cluttered world, one at a time", t_exact * 1e3, "ms", t_ray * 1e3, "<= 5 ms")
    if t_array is not None:
        row("visibility polygon, cluttered world, array form", t_array * 1e3, "ms", t_ray * 1e3, "<= 5 ms")


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
