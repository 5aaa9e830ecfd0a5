"""Geometry kernel: line-of-sight throughput, the compiled kernel's start-up, visibility polygons.

Every ratio is reference time / our time (above 1: we are faster), both measured in this
process on the same segments; times are medians over repeats.

- `visible` for 1,000 × 1,000 point pairs and `visible_pairs` for independent segments, on
  the cluttered and urban worlds (target ≤ 0.15 s and ≤ 0.5 s per million segments), against
  the strongest simple alternative: one vectorised shapely call, ``covers(free_space, lines)``
  on the prepared free-space polygon (GEOS's indexed form), on a sample of the same segments.
- A fresh install (``--fresh``, and first by default): a new process with numba's cache in an
  empty directory and no warm step calls `visible` (1,000 × 1,000) and `visible_pairs`
  (200,000 segments) on `cluttered` six times each — the first call answers in numpy while
  the kernel compiles behind it, the second call on should be the compiled kernel's
  (targets: `visible` ≥ 25×, `visible_pairs` ≥ 8× vectorised shapely in the same process);
  then a second process on the same cache, which must load the kernels, not compile them.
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
from planning.loaders import load_world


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


def _fresh_child(quick: bool) -> None:
    """In a fresh process: the six calls of each kind, the shapely reference, as JSON."""
    import json
    import time

    from planning import visibility

    w = load_world("cluttered")
    n, m = (300, 50_000) if quick else (1000, 200_000)
    p, q = _free_points(w, n, 2), _free_points(w, n, 3)
    a, b = _free_points(w, m, 5), _free_points(w, m, 6)
    m = min(len(a), len(b))
    a, b = a[:m], b[:m]
    out = {}
    for kind, call, segments in (("visible", lambda: visible(w, p, q), n * n),
                                 ("visible_pairs", lambda: visible_pairs(w, a, b), m)):
        times = []
        for _ in range(6):
            t0 = time.perf_counter()
            call()
            times.append((time.perf_counter() - t0) / segments * 1e6)
        out[kind] = times
    k = min(m, 20_000 if quick else 100_000)
    out["shapely"] = shapely_covers_per_million(w, a[:k], b[:k], 3)
    lg = visibility._LOSGRID
    out["hits"] = out["misses"] = 0
    if lg is not None:
        for f in ("_pairs_serial", "_matrix_serial", "_free_and_snap"):
            st = getattr(lg, f).stats
            out["hits"] += sum(st.cache_hits.values())
            out["misses"] += sum(st.cache_misses.values())
    print(json.dumps(out))


def _fresh_run(cache_dir: str, quick: bool) -> dict:
    import json

    code = f"import sys; sys.path.insert(0, {os.path.dirname(__file__)!r}); import bench_geometry; " \
           f"bench_geometry._fresh_child({quick})"
    env = {k: v for k, v in os.environ.items() if k != "SIGHTLINK_JIT"}
    env["NUMBA_CACHE_DIR"] = cache_dir
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=1800)
    if out.returncode:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def fresh_install(quick: bool = False) -> None:
    """The figures of a fresh install: no warm step, numba's cache empty (see the docstring)."""
    import statistics

    with tempfile.TemporaryDirectory() as d:
        first = _fresh_run(d, quick)
        second = _fresh_run(d, quick)
    for label, r in (("fresh cache", first), ("second process", second)):
        ref = r["shapely"]
        for kind, target in (("visible", 25), ("visible_pairs", 8)):
            t = r[kind]
            rest = statistics.median(t[1:])
            row(f"{kind}, {label}, call 1, s per million", t[0], "s", ref)
            row(f"{kind}, {label}, calls 2-6 (median), s per million", rest, "s", ref, f">= {target}x shapely")
            table_row(f"`{kind}` on `cluttered`, {label}, calls 2–6", f"≥ {target}× vectorised shapely",
                      f"{rest:.3g} s per million (call 1: {t[0]:.3g})", ref / rest, "vectorised shapely covers")
        print(f"  {label}: kernels loaded from the cache {r['hits']}, compiled {r['misses']}", flush=True)


def main(quick: bool = False) -> None:
    print(f"  ratios: reference time / our time, medians; {load()}")
    try:
        from planning import losgrid
    except ImportError:
        losgrid = None
    if losgrid is not None and losgrid.available() and os.environ.get("SIGHTLINK_BENCH_COLD") != "0":
        fresh_install(quick)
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
    if "--fresh" in sys.argv:
        print(f"  ratios: reference time / our time, medians; {load()}")
        fresh_install(quick="--quick" in sys.argv)
    else:
        main(quick="--quick" in sys.argv)
