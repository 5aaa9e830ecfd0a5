"""Today's decisions, bit for bit: both line-of-sight kernels against the reference kernel.

`tests/los_reference.py` is the numpy kernel as it stood before the compiled kernel came (kept
unchanged as the judge). On every test world — the three shipped worlds, random worlds with
free-form and grid-snapped obstacles, and the hand-made worlds of the visibility tests — the
numpy path (``SIGHTLINK_JIT=0``) and the compiled path (``SIGHTLINK_JIT=1``) must give exactly
the reference's answers for `visible` and `visible_pairs`, on random points, on vertices, edge
midpoints, points a hair off the outline, and points outside free space.
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

import los_reference as ref
from helpers import free_points, random_world
from planning import losgrid
from planning.visibility import visible, visible_pairs
from planning.loaders import load_world
from planning.world import World

needs_numba = pytest.mark.skipif(not losgrid.available(), reason="numba is not installed")


def _hand_worlds():
    box = shapely.box(0, 0, 100, 100)
    ell = Polygon([(20, 20), (60, 20), (60, 30), (30, 30), (30, 60), (20, 60)])
    rect = shapely.box(60, 40, 80, 60)
    ring = shapely.box(30, 30, 70, 70).difference(shapely.box(40, 40, 60, 60))
    return [
        World.from_polygons(box, [ell, rect], name="ell"),
        World.from_polygons(box, [shapely.box(20, 20, 48, 80), shapely.box(52, 20, 80, 80)], name="corridor"),
        World.from_polygons(box, [shapely.box(20, 20, 50, 50), shapely.box(50, 50, 80, 80)], name="touching"),
        World.from_polygons(box, [ring], name="courtyard"),
    ]


WORLDS = ([("shipped", n) for n in ("urban", "cluttered", "field")]
          + [("random", (s, g)) for s in range(8) for g in (False, True)]
          + [("hand", i) for i in range(4)])


def _world(kind, key):
    if kind == "shipped":
        return load_world(key)
    if kind == "random":
        return random_world(key[0], n_obstacles=7, grid=key[1])
    return _hand_worlds()[key]


def _points(world, seed, n, beyond_tol=True):
    """Random free points, outline points, points within (and, with `beyond_tol`, just beyond)
    tol of the outline, and points outside free space.

    Points 3 tol off an edge are not snapped onto it; there the reference's two paths (the
    fans of `visible` and the ray test of `visible_pairs`) can already differ from each other
    on segments that run along the edge, so each path is compared with its own reference only
    where both exist: `visible_pairs` on them, `visible` without them.
    """
    rng = np.random.default_rng(seed)
    grid = world.name.startswith("random") and seed % 2 == 1
    free = free_points(world, n, rng, grid=grid)
    e = world.edges
    mid = (e[:, 0] + e[:, 1]) / 2
    d = e[:, 1] - e[:, 0]
    normal = np.column_stack([-d[:, 1], d[:, 0]]) / np.hypot(d[:, 0], d[:, 1])[:, None]
    tol = world.tol
    off = [mid + 0.5 * tol * normal, mid - 0.5 * tol * normal]
    if beyond_tol:
        off += [mid + 3 * tol * normal, mid - 3 * tol * normal]
    off = np.concatenate(off)
    x0, y0, x1, y1 = world.bounds
    outside = rng.uniform([x0, y0], [x1, y1], size=(n // 4, 2))
    special = np.concatenate([world.vertices, mid, off])
    special = special[rng.choice(len(special), min(len(special), 2 * n), replace=False)]
    pts = np.concatenate([free, special, outside])
    return pts[rng.permutation(len(pts))]


@pytest.mark.parametrize("jit", ["0", pytest.param("1", marks=needs_numba)])
@pytest.mark.parametrize("kind,key", WORLDS)
def test_kernels_equal_the_reference_bit_for_bit(kind, key, jit, monkeypatch):
    world = _world(kind, key)
    seed = hash((kind, str(key))) % 1000
    p = _points(world, seed, 40, beyond_tol=False)
    q = _points(world, seed + 1, 30, beyond_tol=False)
    want = ref.visible(world, p, q)
    want_r = ref.visible(world, p, q, sight_range=35.0)
    a, b = _points(world, seed + 2, 100), _points(world, seed + 3, 100)
    n = min(len(a), len(b))
    a, b = a[:n], b[:n]
    # every pair of the matrix as an independent segment, too
    rng = np.random.default_rng(seed)
    ia, ib = rng.integers(0, len(p), 2000), rng.integers(0, len(q), 2000)
    want_pairs = ref.visible_pairs(world, a, b)
    want_pairs_r = ref.visible_pairs(world, a, b, sight_range=35.0)
    want_all = ref.visible_pairs(world, p[ia], q[ib])
    monkeypatch.setenv("SIGHTLINK_JIT", jit)
    np.testing.assert_array_equal(visible(world, p, q), want)
    np.testing.assert_array_equal(visible(world, q, p), want.T)
    np.testing.assert_array_equal(visible(world, p, q, sight_range=35.0), want_r)
    np.testing.assert_array_equal(visible_pairs(world, a, b), want_pairs)
    np.testing.assert_array_equal(visible_pairs(world, a, b, sight_range=35.0), want_pairs_r)
    np.testing.assert_array_equal(visible_pairs(world, p[ia], q[ib]), want_all)


@needs_numba
@pytest.mark.parametrize("name", ["urban", "cluttered"])
def test_compiled_free_space_test_is_the_worlds(name):
    world = load_world(name)
    pts = _points(world, 3, 2000)
    g = losgrid.edge_grid(ref._kernel(world))
    state, snapped = losgrid.free_and_snap(g, pts)
    decided = state >= 0
    np.testing.assert_array_equal(state[decided] == 1, world.contains(pts[decided]))
    assert decided.mean() > 0.5  # only points near the outline are left to the world
    np.testing.assert_array_equal(snapped, ref._snap(ref._kernel(world), pts))


@needs_numba
def test_large_batches_take_the_compiled_kernel_and_agree(monkeypatch):
    world = load_world("cluttered")
    p, q = _points(world, 5, 400), _points(world, 6, 300)
    monkeypatch.setenv("SIGHTLINK_JIT", "1")
    a = visible(world, p, q)
    monkeypatch.setenv("SIGHTLINK_JIT", "0")
    np.testing.assert_array_equal(a, visible(world, p, q))


@needs_numba
@pytest.mark.parametrize("call", ["pairs", "matrix"])
@pytest.mark.slow
def test_a_numpy_answer_that_switches_to_the_compiled_kernel_midway_is_the_same(call, monkeypatch):
    """A background compile that finishes while numpy answers takes over the rest of the call
    (between the numpy blocks); the answer is the reference's, whichever block it switches at."""
    from planning import visibility

    world = load_world("cluttered")
    p, q = _points(world, 7, 300, beyond_tol=call == "pairs"), _points(world, 8, 300, beyond_tol=call == "pairs")
    rng = np.random.default_rng(3)
    ia, ib = rng.integers(0, len(p), 60_000), rng.integers(0, len(q), 60_000)
    want = ref.visible_pairs(world, p[ia], q[ib]) if call == "pairs" else ref.visible(world, p, q)
    grid = losgrid.edge_grid(visibility.kernel(world))
    monkeypatch.setenv("SIGHTLINK_JIT", "")
    for switch_at in (1, 2, 3):
        calls = []

        def switch(w, k, c, at=switch_at):
            calls.append(c)
            return grid if len(calls) > at else None

        monkeypatch.setattr(visibility, "_switch", switch)
        monkeypatch.setattr(visibility, "compiled_grid", lambda *a: None)  # numpy from the start
        got = visible_pairs(world, p[ia], q[ib]) if call == "pairs" else visible(world, p, q)
        assert len(calls) == switch_at + 1  # it did switch, after that many numpy blocks
        np.testing.assert_array_equal(got, want)


@needs_numba
@pytest.mark.slow
def test_a_fresh_install_compiles_behind_the_numpy_answer_and_a_second_process_loads_it(tmp_path):
    """No warm step, numba's cache empty: a large `visible_pairs` answers (in numpy, or the
    compiled kernel once a compile behind it is done) with the numpy kernel's answer, the
    kernel becomes ready in the background, and the next process loads it from the cache."""
    import json
    import os
    import subprocess
    import sys

    code = """
import json, numpy as np
from planning import visibility, losgrid
from planning.visibility import visible_pairs
from planning.loaders import load_world
w = load_world("cluttered")
rng = np.random.default_rng(1)
x0, y0, x1, y1 = w.bounds
pts = rng.uniform([x0, y0], [x1, y1], size=(60_000, 2))
a, b = pts[:30_000], pts[30_000:]
cached = losgrid.cached(losgrid.CALLS["pairs"])
got = visible_pairs(w, a, b)
lg = visibility._LOSGRID
ok = lg is not None and lg._BACKGROUND.wait(lg.CALLS["pairs"])
again = visible_pairs(w, a, b)
st = lg._pairs_serial.stats
print(json.dumps({"cached_before": cached, "ready": ok, "answer": got.tolist(), "again": again.tolist(),
                  "hits": sum(st.cache_hits.values()), "misses": sum(st.cache_misses.values())}))
"""
    env = {k: v for k, v in os.environ.items() if k != "SIGHTLINK_JIT"}
    env["NUMBA_CACHE_DIR"] = str(tmp_path)
    runs = []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-2000:]
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    world = load_world("cluttered")
    rng = np.random.default_rng(1)
    x0, y0, x1, y1 = world.bounds
    pts = rng.uniform([x0, y0], [x1, y1], size=(60_000, 2))
    want = ref.visible_pairs(world, pts[:30_000], pts[30_000:]).tolist()
    first, second = runs
    assert not first["cached_before"] and first["ready"] and first["misses"] == 1
    assert first["answer"] == want and first["again"] == want
    assert second["cached_before"] and second["ready"]
    assert (second["hits"], second["misses"]) == (1, 0)  # loaded, not compiled
    assert second["answer"] == want and second["again"] == want
