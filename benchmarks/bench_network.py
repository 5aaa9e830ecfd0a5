"""Line-of-sight networks (chapter 3): check, single-vehicle recovery, placement.

- Algorithm 3 for 50 vehicles and 200 units on the urban world (target ≤ 100 ms), against a
  straightforward check: one shapely `covers` per segment on the prepared free space, then
  networkx connectivity and numpy λ₂.
- Recovery with 10 vehicles on the urban world (target ≤ 1 s), against a dense-grid search
  of single moves (4 m grid, shapely LoS per segment, networkx connectivity per candidate)
  that answers only "which grid points work" — no exact region, no path.
- The same on the cluttered world (270 obstacle vertices) with a 40 m range and three
  strayed units, against the same grid search.
- Placement for 12 units on the urban world (target ≤ 5 s), against a grid set cover: label
  every point of a 2 m grid with the units it sees (shapely per segment) and cover greedily.
"""

from __future__ import annotations

import networkx as nx
import numpy as np
import shapely
from shapely.geometry import LineString

from common import load, median_of, row, samples, table_row
from planning.network import check_network
from planning.placement import place
from planning.recovery import VisibilityGraphPlanner, recover
from planning.visibility import visible
from planning.loaders import load_world


def _free_points(world, n, rng):
    x0, y0, x1, y1 = world.bounds
    out = np.zeros((0, 2))
    while len(out) < n:
        pts = rng.uniform([x0, y0], [x1, y1], size=(4 * n, 2))
        out = np.vstack([out, pts[world.contains(pts)]])
    return out[:n]


def _shapely_los(free, p, q, rad=None) -> np.ndarray:
    near = np.ones((len(p), len(q)), bool) if rad is None else \
        np.hypot(*(p[:, None, :] - q[None, :, :]).transpose(2, 0, 1)) <= rad
    return np.array([[bool(near[i, j]) and (np.array_equal(a, b) or free.covers(LineString([a, b])))
                      for j, b in enumerate(q)] for i, a in enumerate(p)], bool)


def _reference_check(free, q, r) -> bool:
    vv = _shapely_los(free, q, q)
    vu = _shapely_los(free, q, r)
    ga = nx.Graph()
    ga.add_nodes_from(range(len(q)))
    ga.add_edges_from((i, j) for i, j in zip(*np.nonzero(np.triu(vv, 1))))
    g = ga.copy()
    g.add_nodes_from(("u", j) for j in range(len(r)))
    g.add_edges_from((i, ("u", j)) for i, j in zip(*np.nonzero(vu)))
    for graph in (ga, g):  # λ₂ as the dissertation reports it
        lap = nx.laplacian_matrix(graph).toarray().astype(float)
        np.linalg.eigvalsh(lap)
    return nx.is_connected(ga) and nx.is_connected(g)


def _strayed(world, n, m, rng, rad=None):
    """A relay-connected fleet serving m units, then one unit strays out of sight."""
    for _ in range(500):
        q = _free_points(world, n, rng)
        if nx.is_connected(nx.from_numpy_array(visible(world, q, q, sight_range=rad).astype(int))):
            break
    r = []
    while len(r) < m:
        u = _free_points(world, 1, rng)
        if visible(world, q, u, sight_range=rad).any():
            r.append(u[0])
    r = np.array(r)
    while True:
        u = _free_points(world, 1, rng)
        if not visible(world, q, u, sight_range=rad).any():
            r[0] = u[0]
            return q, r


def _reference_recovery(free, world, q, r, unit, step, rad=None):
    x0, y0, x1, y1 = world.bounds
    g = np.stack(np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step)), -1).reshape(-1, 2)
    g = g[world.contains(g)]
    vu = _shapely_los(free, q, r, rad)
    vv = _shapely_los(free, q, q, rad)
    found = 0
    for i in range(len(q)):
        others = [k for k in range(len(q)) if k != i]
        seen = vu[others].any(axis=0)
        seen[unit] = False
        need = [j for j in range(len(r)) if vu[:, j].any() or j == unit]
        gu = _shapely_los(free, g, r[need], rad)
        gv = _shapely_los(free, g, q[others], rad)
        base = nx.Graph()
        base.add_nodes_from(others)
        base.add_edges_from((others[a], others[b]) for a, b in zip(*np.nonzero(np.triu(vv[np.ix_(others, others)], 1))))
        for p in range(len(g)):
            if not np.all(seen[need] | gu[p]):
                continue
            h = base.copy()
            h.add_edges_from(("p", others[b]) for b in np.flatnonzero(gv[p]))
            found += nx.is_connected(h)
    return found


def _reference_placement(free, world, r, step):
    x0, y0, x1, y1 = world.bounds
    g = np.stack(np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step)), -1).reshape(-1, 2)
    g = g[world.contains(g)]
    lab = _shapely_los(free, g, r)
    todo = np.ones(len(r), bool)
    chosen = []
    while todo.any():
        k = int(np.argmax(lab[:, todo].sum(axis=1)))
        chosen.append(k)
        todo &= ~lab[k]
    return chosen


def main(quick: bool = False) -> None:
    world = load_world("urban")
    free = shapely.from_wkb(shapely.to_wkb(world.free_space))
    shapely.prepare(free)
    rng = np.random.default_rng(7)

    n, m = (50, 200)
    q, r = _free_points(world, n, rng), _free_points(world, m, rng)
    print(f"  ratios: reference time / our time, medians; {load()}")
    check_network(world, q, r)
    ts = np.array(samples(lambda: check_network(world, q, r), 5 if quick else 30)) * 1e3
    t = float(np.median(ts)) / 1e3
    qs, rs = (q[:10], r[:40]) if quick else (q, r)
    scale = (n * (n + m)) / (len(qs) * (len(qs) + len(rs)))
    t_ref = median_of(lambda: _reference_check(free, qs, rs), 1) * scale
    row(f"check, {n} vehicles + {m} units, urban", t * 1e3, "ms", t_ref * 1e3, "<= 20 ms")
    table_row(f"`check`, {n} vehicles + {m} units", "≤ 20 ms whatever the load",
              f"median {np.median(ts):.1f} ms, p95 {np.percentile(ts, 95):.1f} ms (default BLAS threads)",
              t_ref / t, "shapely per segment + networkx")

    q, r = _strayed(world, 10, 20, rng)
    t = median_of(lambda: recover(world, q, r), 1 if quick else 3)
    t_planner = median_of(lambda: VisibilityGraphPlanner(world), 1 if quick else 3)
    res = recover(world, q, r)
    step = 8.0 if quick else 4.0
    t_ref = median_of(lambda: _reference_recovery(free, world, q, r, 0, step), 1)
    row(f"recovery, 10 vehicles, 20 units ({len(res.moves)} move)", t, "s",
        t_ref, "<= 1 s")
    print(f"    (of which the visibility-graph planner set-up: {t_planner * 1e3:.1f} ms; "
          f"reference = {step:g} m grid of single moves)")

    # a harder world: 270 obstacle vertices, a 40 m range, three strayed units
    clut = load_world("cluttered")
    cfree = shapely.from_wkb(shapely.to_wkb(clut.free_space))
    shapely.prepare(cfree)
    q, r = _strayed(clut, 10, 20, rng, rad=40.0)
    r[1], r[2] = _free_points(clut, 1, rng)[0], _free_points(clut, 1, rng)[0]
    t = median_of(lambda: recover(clut, q, r, sight_range=40.0), 1 if quick else 3)
    res = recover(clut, q, r, sight_range=40.0)
    step = 8.0 if quick else 4.0
    t_ref = median_of(lambda: _reference_recovery(cfree, clut, q, r, 0, step, 40.0), 1)
    row(f"recovery, cluttered, range 40 ({len(res.moves)} moves, {len(res.remaining)} left)",
        t, "s", t_ref, "<= 1 s")

    units = _free_points(world, 12, rng)
    t = median_of(lambda: place(world, units, 3), 1 if quick else 3)
    pl = place(world, units, 3)
    step = 8.0 if quick else 2.0
    t_ref = median_of(lambda: _reference_placement(free, world, units, step), 1)
    n_ref = len(_reference_placement(free, world, units, step))
    row(f"placement, 12 units, 3 vehicles ({len(pl.faces)} faces, {len(pl.regions)} regions)",
        t, "s", t_ref, "<= 5 s")
    print(f"    (reference = greedy cover of a {step:g} m grid: {n_ref} points)")


if __name__ == "__main__":
    import sys
    main("--quick" in sys.argv)
