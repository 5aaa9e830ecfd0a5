"""Relay chains and trees (dissertation ch. 2) beside the dissertation's Table 2.1.

Figures (LoS model on the `urban` world unless noted; M = 5 relays):

- building the communication map on ≈ 1,089 grid nodes (target ≤ 0.5 s) and each further
  chain (target ≤ 1 ms), against a straightforward implementation of Algorithm 1: the
  layered graph as per-layer adjacency lists and the breadth-first search with the h table,
  in plain Python, on the same link costs;
- building the map on ≈ 10,000 nodes (target ≤ 15 s; full run only);
- the exact relay tree for 4 units and M = 4 on ≈ 1,089 nodes (target ≤ 5 s), against
  Algorithm 2, whose time is measured on a sample of relay sets and scaled to all C(n, 4) of them.

Table 2.1 of the dissertation for 1,089 nodes: 85.01 s to build 𝒢 + 14.07 s for M_c^s, then
0.012 s per chain; Burdakov et al.: 23.03 + 14.51 s, then 14.87 s per re-run.
"""

from __future__ import annotations

import io
import json
import math
import os
import resource
import subprocess
import sys
import time
from collections import deque

import numpy as np

from common import load, median_of, row, table_row
from planning.linkmodel import LinkModel, cost_matrix, link_costs, link_costs_from
from planning.relaymap import CommunicationMap, make_grid
from planning.relaytree import _arborescence, _digraph, relay_tree, tree_costs
from planning.loaders import load_world

# grid steps giving ≈ 1,089 and ≈ 10,000 nodes on the urban world (1,103 and 10,012); chosen
# so that no cell centre lies within the world's tolerance of an obstacle edge
STEP_1089 = 5.21
STEP_10K = 1.735


def reference_algorithm1(c0: np.ndarray, C: np.ndarray, M: int):
    """Algorithm 1 as printed: layered graph (adjacency lists per layer), BFS with the h table.

    Returns h (best cost per node over all layers) and the per-layer parent dictionaries.
    """
    n = len(c0)
    # calculateGraph: the neighbours of every node, as the layered graph's edges (eq. 2.7)
    neighbours = [[(int(v), float(C[u, v])) for v in np.flatnonzero(np.isfinite(C[u]))] for u in range(n)]
    root = [(int(v), float(c0[v])) for v in np.flatnonzero(np.isfinite(c0))]
    h = [math.inf] * n
    parent = [dict() for _ in range(M + 1)]
    cost = [dict() for _ in range(M + 1)]
    queue = deque()
    for v, c in root:  # layer l_1
        if c < h[v]:
            h[v] = c
            cost[0][v] = c
            parent[0][v] = -1
            queue.append((0, v))
    while queue:
        layer, u = queue.popleft()
        if layer == M:
            continue
        uc = cost[layer][u]
        nxt_cost, nxt_parent = cost[layer + 1], parent[layer + 1]
        for v, c in neighbours[u]:
            if uc + c < h[v]:
                h[v] = uc + c
                nxt_cost[v] = uc + c
                nxt_parent[v] = u
                queue.append((layer + 1, v))
    return np.array(h), parent, cost


def reference_chain(world, model, operator, P, parent, node: int, k: int):
    """The dissertation's chain extraction for a unit on a grid node: highest layer ≤ k,
    backtrack; then the link costs of the chain (as the map's chain reports them)."""
    for layer in range(k, -1, -1):
        if node in parent[layer]:
            out, v = [], node
            while layer > 0:
                v = parent[layer][v]
                out.append(v)
                layer -= 1
            stops = np.vstack([operator, P[out[::-1]], P[node]])
            return out[::-1], link_costs(world, model, stops[:-1], stops[1:])
    return [], None


def reference_chain_anywhere(world, model, operator, P, cost, parent, r, k: int):
    """A unit off the grid: link costs from every node (vectorised), the best last relay by a
    plain loop over the per-layer costs, then backtracking."""
    c = link_costs_from(world, model, r, P)
    best, last, layer_of = float(link_costs(world, model, np.asarray(operator)[None], r[None])[0]), -1, -1
    for layer in range(k):
        for u, cu in cost[layer].items():
            if cu + c[u] < best:
                best, last, layer_of = cu + c[u], u, layer
    out, v, layer = [], last, layer_of
    while v >= 0:
        out.append(v)
        v = parent[layer][v]
        layer -= 1
    return out[::-1], best


def _chain_percentiles(cmap, units, ks) -> dict:
    """Mean and p95 wall time and p95 CPU time (ms) of single chains, with the numpy kernel and,
    where it exists, with the compiled kernel loaded in the process."""
    def measure():
        wall, cpu = [], []
        for _ in range(3):
            for u, k in zip(units, ks):
                t0, c0 = time.perf_counter(), time.process_time()
                cmap.chain(u, int(k))
                wall.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
        w, c = np.array(wall) * 1e3, np.array(cpu) * 1e3
        return float(w.mean()), float(np.percentile(w, 95)), float(np.percentile(c, 95))
    out = {"numpy": measure()}
    try:
        from planning import linkgraph, losgrid
    except ImportError:
        return out
    if losgrid.available():
        linkgraph.warm()
        out["compiled"] = measure()
    return out


def city(blocks: int = 5):
    """`blocks` × `blocks` copies of the urban world side by side: a city for large grids."""
    import shapely
    from shapely import affinity

    from planning.world import World

    base = load_world("urban")
    x0, y0, x1, y1 = base.bounds
    w, h = x1 - x0, y1 - y0
    obstacles = [affinity.translate(o, i * w, j * h) for i in range(blocks) for j in range(blocks)
                 for o in base.obstacles]
    return World.from_polygons(shapely.box(x0, y0, x0 + blocks * w, y0 + blocks * h), obstacles,
                               name=f"city-{blocks}x{blocks}")


def _build_child(spec: str) -> None:
    """Build one map in this (fresh) process and print its figures as JSON."""
    args = json.loads(spec)
    try:
        from planning import linkgraph, losgrid

        if losgrid.available():
            linkgraph.warm()
    except ImportError:
        pass
    world = city(args["blocks"]) if args["blocks"] else load_world("urban")
    grid = make_grid(world, args["step"], force=True)
    model = LinkModel("los", range=args["range"])
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    cmap = CommunicationMap.build(world, (10.0, 10.0), model, grid, args["relays"])
    t = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    buf = io.BytesIO()
    cmap.save(buf)
    data = buf.getvalue()
    t_load = median_of(lambda: CommunicationMap.load(io.BytesIO(data), world), 3)
    print(json.dumps({"n": grid.n, "seconds": t, "peak_gib": rss / 2**20, "before_gib": rss0 / 2**20,
                      "load_s": t_load, "file_mb": len(data) / 1e6}))


def _build_in_child(blocks: int, step: float, rng, relays: int, timeout: float) -> dict | None:
    spec = json.dumps({"blocks": blocks, "step": step, "range": rng, "relays": relays})
    here = os.path.dirname(os.path.abspath(__file__))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.environ.get("PYTHONPATH", ""), here]))
    try:
        out = subprocess.run([sys.executable, "-c", f"import bench_relay; bench_relay._build_child({spec!r})"],
                             env=env, capture_output=True, text=True, timeout=timeout, cwd=here)
    except subprocess.TimeoutExpired:
        return None
    if out.returncode != 0:
        print("   ", out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"exit {out.returncode}")
        return None
    return json.loads(out.stdout.strip().splitlines()[-1])


def _scale_rows(quick: bool) -> None:
    """Map builds at 10,012 / 40,000 / 100,000 nodes, each in a fresh process (peak memory is
    its maximum resident set, the interpreter and libraries included)."""
    cases = [("relay-map build, 10,012 nodes, urban", 0, STEP_10K, None, "≤ 3 s"),
             ("relay-map build, 40,000 nodes, urban", 0, 0.87, None, "≤ 60 s, ≤ 1 GiB"),
             ("relay-map build, 100,000 nodes with a 60 m range (5 × 5 urban city)", 5, 2.75, 60.0,
              "≤ 120 s, ≤ 2 GiB")]
    if quick:
        cases = [("relay-map build, 2,500 nodes, urban", 0, 3.45, None, "")]
    scalable = True
    try:
        import planning.linkgraph  # noqa: F401
    except ImportError:
        scalable = False
    for label, blocks, step, rng, target in cases:
        if not scalable and not label.startswith("relay-map build, 10,012") and not quick:
            # the dense matrix is refused here and the streaming build takes tens of minutes
            table_row(label, target, "not run: dense matrix refused, streaming build too long")
            continue
        r = _build_in_child(blocks, step, rng, 5, 3600)
        if r is None:
            table_row(label, target, "failed or timed out")
            continue
        text = (f"{r['seconds']:.1f} s, peak {r['peak_gib']:.2f} GiB (process), "
                f"map file {r['file_mb']:.1f} MB loads in {r['load_s']:.2f} s")
        row(f"{label} ({r['n']:,} nodes)", r["seconds"], "s", None, target)
        print(f"    {text}")
        table_row(f"{label} ({r['n']:,} nodes)", target, text)


def _units(world, n, seed):
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = world.bounds
    pts = rng.uniform([x0, y0], [x1, y1], size=(4 * n, 2))
    return pts[world.contains(pts)][:n]


def main(quick: bool = False) -> None:
    world = load_world("urban")
    model = LinkModel("los")
    operator = (10.0, 10.0)
    M = 5
    grid = make_grid(world, STEP_1089)
    print(f"  urban world, {grid.n} grid nodes, LoS model, M = {M}; ratios: reference time / our time, "
          f"medians; {load()}")

    t_build = median_of(lambda: CommunicationMap.build(world, operator, model, grid, M), 1 if quick else 3)
    t0 = time.perf_counter()
    C = cost_matrix(world, model, grid.points)
    t_costs = time.perf_counter() - t0
    cmap = CommunicationMap.build(world, operator, model, grid, M, costs=C)
    t_relax = median_of(lambda: CommunicationMap.build(world, operator, model, grid, M, costs=C), 3)
    c0 = cmap.dist[0]
    t0 = time.perf_counter()
    h, ref_parent, ref_cost = reference_algorithm1(c0, C, M)
    t_ref = time.perf_counter() - t0
    agree = np.allclose(np.where(np.isfinite(h), h, -1), np.where(np.isfinite(cmap.dist[M]), cmap.dist[M], -1))
    row("link costs (n² LoS pairs, shared by both)", t_costs, "s")
    row("Algorithm 1 search: min-plus layers", t_relax, "s", t_ref, None)
    row("map build total (link costs + layers)", t_build, "s", t_costs + t_ref, "<= 0.5 s")
    print(f"  reference and map agree on every node's cost: {'yes' if agree else 'NO'}")

    # chains: units on grid nodes (the dissertation's case) and anywhere in free space
    rng = np.random.default_rng(5)
    nodes = rng.integers(0, grid.n, 200)
    ks = rng.integers(0, M + 1, 200)
    t_grid = median_of(lambda: [cmap.chain(grid.points[v], int(k)) for v, k in zip(nodes, ks)], 3) / len(nodes)
    P = grid.points
    t_refc = median_of(lambda: [reference_chain(world, model, operator, P, ref_parent, int(v), int(k))
                              for v, k in zip(nodes, ks)], 3) / len(nodes)
    units = _units(world, 200, 6)
    t_any = median_of(lambda: [cmap.chain(u, int(k)) for u, k in zip(units, ks)], 3) / len(units)
    t_refa = median_of(lambda: [reference_chain_anywhere(world, model, operator, P, ref_cost, ref_parent, u, int(k))
                              for u, k in zip(units[:50], ks[:50])], 1) / 50
    same = all(np.isclose(cmap.chain(u, int(k)).cost, reference_chain_anywhere(
        world, model, operator, P, ref_cost, ref_parent, u, int(k))[1]) or not cmap.chain(u, int(k)).feasible
        for u, k in zip(units[:20], ks[:20]))
    row("chain, unit on a grid node", t_grid * 1e3, "ms", t_refc * 1e3, "<= 1 ms")
    row("chain, unit anywhere in free space", t_any * 1e3, "ms", t_refa * 1e3, "<= 1 ms")
    figures = _chain_percentiles(cmap, units, ks)
    text = (f"numpy kernel: mean {figures['numpy'][0]:.2f} ms, p95 {figures['numpy'][1]:.2f} ms "
            f"(CPU p95 {figures['numpy'][2]:.2f} ms)")
    if "compiled" in figures:
        c = figures["compiled"]
        text += f"; compiled kernel loaded: mean {c[0]:.2f} ms, p95 {c[1]:.2f} ms (CPU p95 {c[2]:.2f} ms)"
    print(f"  chain anywhere, per chain: {text}")
    table_row("relay chain for a unit off the grid, loaded map", "p95 ≤ 1 ms", text)
    print(f"  reference and map agree on the chains' costs: {'yes' if same else 'NO'}")

    for kind in ("radio", "logdistance"):
        t = median_of(lambda: CommunicationMap.build(world, operator, LinkModel(kind), grid, M), 1)
        row(f"map build, {kind} model", t, "s")

    # exact tree: 4 units, M = 4
    tunits = np.array([[230.0, 170.0], [200.0, 20.0], [20.0, 170.0], [130.0, 120.0]])
    t0 = time.perf_counter()
    costs = tree_costs(world, operator, tunits, model, grid.points, grid_grid=C)
    tree = relay_tree(world, operator, tunits, model, grid.points, 4, "exact", costs)
    t_tree = time.perf_counter() - t0 + t_costs
    sample = 50 if quick else 300
    picks = [rng.choice(grid.n, 4, replace=False) for _ in range(sample)]
    t0 = time.perf_counter()
    for s in picks:
        _arborescence(_digraph(costs, s))
    per_set = (time.perf_counter() - t0) / sample
    sets = math.comb(grid.n, 4)
    row(f"exact tree, 4 units, M = 4 (cost {tree.cost:.4g}, {tree.relays_used} relays)", t_tree, "s",
        per_set * sets, "<= 5 s")
    print(f"  (Algorithm 2 estimate: {sets:.3g} relay sets × {per_set * 1e3:.2f} ms each)")

    if os.environ.get("SIGHTLINK_BENCH_SCALE") != "0":  # =0 leaves out the minutes-long builds
        _scale_rows(quick)
    if not quick and os.environ.get("SIGHTLINK_BENCH_MATRIX"):
        big = make_grid(world, STEP_10K)
        t0 = time.perf_counter()
        Cb = cost_matrix(world, model, big.points)
        t_bc = time.perf_counter() - t0
        CommunicationMap.build(world, operator, model, big, M, costs=Cb)
        t_big = time.perf_counter() - t0
        del Cb
        row(f"link costs, {big.n} nodes ({big.n * (big.n - 1) // 2:,} LoS pairs)", t_bc, "s")
        # plain-Python Algorithm 1 grows with the n² edges per layer: scaled from the 1,089 run
        row(f"map build, {big.n} nodes (reference scaled by n²)", t_big, "s",
            (t_costs + t_ref) * (big.n / grid.n) ** 2, "<= 15 s")
    print("  dissertation, 1,089 nodes: build 85.01 + 14.07 s, chain 0.012 s; "
          "Burdakov et al. 23.03 + 14.51 s, re-run 14.87 s")


if __name__ == "__main__":
    import sys

    main(quick="--quick" in sys.argv)
