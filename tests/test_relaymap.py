"""Link models and the communication map (Algorithm 1) against brute-force references.

The references evaluate every link with shapely one segment at a time (helpers.ref_visible,
per-obstacle intersection lengths) and run a plain hop-limited Bellman–Ford over dicts: no
code of planning.linkmodel / planning.relaymap / planning.visibility is used to get them.
"""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
from shapely.geometry import LineString

from helpers import free_points, random_world, ref_visible
from planning.errors import BadParameter, SightlinkError, TooLarge
from planning.linkmodel import LinkModel, cost_matrix, link_costs
from planning.relaymap import CommunicationMap, make_grid
from planning.world import World

MODELS = {
    "los": LinkModel("los", alpha=1.0, range=45.0),
    "radio": LinkModel("radio", alpha=0.5, gamma=25.0, range=38.0),
    # budget 81.3 dB: ≈ 45 m in the open, much less through obstacles
    "logdistance": LinkModel("logdistance", pl0_db=40.0, exponent=2.5, tx_power_dbm=20.0, antenna_gain_db=0.0,
                             sensitivity_dbm=-61.3, attenuation_db_per_m=1.5),
}


def world_for(seed: int, kind: str) -> World:
    w = random_world(seed, n_obstacles=4)
    if kind != "logdistance":
        return w
    rng = np.random.default_rng(seed + 7)
    props = [({"attenuation_db_per_m": float(rng.uniform(0.2, 3.0))} if rng.random() < 0.7 else {})
             for _ in w.obstacles]
    return World.from_polygons(w.boundary, w.obstacles, properties=props, name=w.name)


# ---------------------------------------------------------------------- references
def ref_cost(world: World, model: LinkModel, a, b) -> float:
    """f_C of one link, straight from the definitions (eq. 2.1–2.3 and linkmodel's docstring)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = float(np.hypot(*(b - a)))
    if model.range is not None and not d < model.range:
        return math.inf
    if model.kind == "los":
        return model.alpha * d * d if ref_visible(world, a, b) else math.inf
    inside = []
    line = LineString([a, b]) if d > 0 else None
    for ob in world.obstacles:
        inside.append(0.0 if line is None else line.intersection(ob).length - line.intersection(ob.boundary).length)
    if model.kind == "radio":
        return model.alpha * d * d + model.gamma * sum(inside)
    att = [float(p.get("attenuation_db_per_m", model.attenuation_db_per_m)) for p in world.obstacle_properties]
    loss = model.pl0_db + 10 * model.exponent * math.log10(max(d, model.d0) / model.d0)
    loss += sum(x * y for x, y in zip(inside, att))
    budget = model.tx_power_dbm + model.antenna_gain_db - model.sensitivity_dbm
    return 10 ** ((loss - budget) / 10) if loss <= budget else math.inf


_REF_GRAPHS: dict = {}


def ref_graph(world, model, s, P):
    """Reference link costs operator → grid and grid ↔ grid, memoised per case."""
    key = (id(world), model, tuple(s), len(P))
    if key not in _REF_GRAPHS:
        n = len(P)
        c_s = [ref_cost(world, model, s, P[i]) for i in range(n)]
        c = [[math.inf] * n for _ in range(n)]
        for i in range(n):
            for j in range(i + 1, n):
                c[i][j] = c[j][i] = ref_cost(world, model, P[i], P[j])
        _REF_GRAPHS[key] = (world, c_s, c)  # the world is kept so that its id stays unique
    return _REF_GRAPHS[key][1:]


def ref_chain_cost(world, model, s, P, r, k) -> float:
    """Hop-limited Bellman–Ford: least cost s → (≤ k grid relays) → r, plain Python."""
    n = len(P)
    c_s, c = ref_graph(world, model, s, P)
    c_r = [ref_cost(world, model, P[i], r) for i in range(n)]
    best = ref_cost(world, model, s, r)
    d = list(c_s)  # chains ending at grid node v with at most 0 relays before it
    for hop in range(k):
        best = min(best, min(d[u] + c_r[u] for u in range(n)))
        d = [min([d[v]] + [d[u] + c[u][v] for u in range(n)]) for v in range(n)]
    return best


def ref_hops(world, model, s, P) -> list[float]:
    """Fewest links from the operator to each grid node (breadth first over finite links)."""
    n = len(P)
    c_s, c = ref_graph(world, model, s, P)
    hops = [math.inf] * n
    frontier = [i for i in range(n) if math.isfinite(c_s[i])]
    for i in frontier:
        hops[i] = 1
    h = 1
    while frontier:
        h += 1
        nxt = []
        for u in frontier:
            for v in range(n):
                if hops[v] == math.inf and math.isfinite(c[u][v]):
                    hops[v] = h
                    nxt.append(v)
        frontier = nxt
    return hops


# ---------------------------------------------------------------------- link models
@pytest.mark.parametrize("kind", list(MODELS))
@pytest.mark.parametrize("seed", [1, 2])
def test_link_costs_match_reference(kind, seed):
    world = world_for(seed, kind)
    model = MODELS[kind]
    rng = np.random.default_rng(seed)
    A = free_points(world, 60, rng)
    B = free_points(world, 60, rng)
    got = link_costs(world, model, A, B)
    want = np.array([ref_cost(world, model, a, b) for a, b in zip(A, B)])
    assert np.array_equal(np.isfinite(got), np.isfinite(want))
    fin = np.isfinite(want)
    assert fin.any() and (~fin).any()  # the case exercises both
    np.testing.assert_allclose(got[fin], want[fin], rtol=1e-9, atol=1e-9)
    # the matrix form agrees with the pair form, both symmetric and rectangular
    M = cost_matrix(world, model, A[:20])
    R = cost_matrix(world, model, A[:20], B[:15])
    for i in range(20):
        for j in range(15):
            assert np.isclose(R[i, j], ref_cost(world, model, A[i], B[j]), rtol=1e-9) or (
                math.isinf(R[i, j]) and math.isinf(ref_cost(world, model, A[i], B[j])))
        for j in range(20):
            want_ij = math.inf if i == j else ref_cost(world, model, A[i], A[j])
            assert (math.isinf(M[i, j]) and math.isinf(want_ij)) or np.isclose(M[i, j], want_ij, rtol=1e-9)


def test_logdistance_uses_obstacle_property():
    w = random_world(3, n_obstacles=3)
    lo = World.from_polygons(w.boundary, w.obstacles, properties=[{"attenuation_db_per_m": 0.1}] * len(w.obstacles))
    hi = World.from_polygons(w.boundary, w.obstacles, properties=[{"attenuation_db_per_m": 5.0}] * len(w.obstacles))
    ob = w.obstacles[0]
    c = np.asarray(ob.centroid.coords[0])
    span = np.array([ob.bounds[2] - ob.bounds[0] + 4, 0]) / 2
    a, b = c - span, c + span
    if not (w.contains(np.array([a, b])).all()):
        pytest.skip("segment end inside another obstacle")
    m = LinkModel("logdistance", sensitivity_dbm=-200)
    assert link_costs(hi, m, a, b)[0] > link_costs(lo, m, a, b)[0]
    np.testing.assert_allclose(link_costs(hi, m, a, b), ref_cost(hi, m, a, b), rtol=1e-9)


# ---------------------------------------------------------------------- chains
def _setup(seed, kind, step=14.0, M=3):
    world = world_for(seed, kind)
    model = MODELS[kind]
    grid = make_grid(world, step)
    rng = np.random.default_rng(100 + seed)
    s = free_points(world, 1, rng)[0]
    cmap = CommunicationMap.build(world, s, model, grid, M)
    return world, model, grid, s, cmap, rng


@pytest.mark.parametrize("kind", list(MODELS))
@pytest.mark.parametrize("seed", [4, 5, 6])
def test_chain_costs_match_bellman_ford(kind, seed):
    world, model, grid, s, cmap, rng = _setup(seed, kind)
    units = np.vstack([free_points(world, 3, rng), grid.points[rng.integers(0, grid.n, 2)]])
    seen_feasible = seen_infeasible = False
    for r in units:
        for k in range(cmap.max_relays + 1):
            chain = cmap.chain(r, k)
            want = ref_chain_cost(world, model, s, grid.points, r, k)
            assert chain.feasible == math.isfinite(want), (r, k)
            seen_feasible |= chain.feasible
            seen_infeasible |= not chain.feasible
            if not chain.feasible:
                assert chain.relays_used == 0 and math.isinf(chain.cost)
                continue
            assert np.isclose(chain.cost, want, rtol=1e-9), (r, k, chain.cost, want)
            # the chain itself: ≤ k distinct grid relays, links that join up, costs that add up
            assert chain.relays_used <= k
            assert len(set(chain.relay_nodes.tolist())) == chain.relays_used
            np.testing.assert_array_equal(chain.relays, grid.points[chain.relay_nodes])
            stops = np.vstack([s, chain.relays, r])
            np.testing.assert_allclose(chain.links[:, 0], stops[:-1])
            np.testing.assert_allclose(chain.links[:, 1], stops[1:])
            ref_links = [ref_cost(world, model, a, b) for a, b in chain.links]
            np.testing.assert_allclose(chain.link_costs, ref_links, rtol=1e-9)
            assert np.isclose(sum(ref_links), want, rtol=1e-9)
    assert seen_feasible


@pytest.mark.parametrize("kind", list(MODELS))
def test_shadow_matches_breadth_first_hops(kind):
    world, model, grid, s, cmap, _ = _setup(8, kind, step=12.0)
    hops = ref_hops(world, model, s, grid.points)
    for k in range(cmap.max_relays + 1):
        want = {i for i, h in enumerate(hops) if h > k + 1}
        assert set(cmap.shadow(k).tolist()) == want, k
    assert len(cmap.shadow(0)) > 0  # the ranges make the case non-trivial


def test_more_relays_never_cost_more():
    world, model, grid, s, cmap, rng = _setup(9, "los", M=4)
    for r in free_points(world, 5, rng):
        costs = [cmap.chain(r, k).cost for k in range(5)]
        assert all(b <= a * (1 + 1e-12) for a, b in zip(costs, costs[1:]))


# ---------------------------------------------------------------------- reuse
@pytest.mark.parametrize("kind", list(MODELS))
def test_saved_map_gives_the_same_chains_as_rebuilding(kind):
    world, model, grid, s, cmap, rng = _setup(10, kind)
    buf = io.BytesIO()
    cmap.save(buf)
    buf.seek(0)
    loaded = CommunicationMap.load(buf)  # the world comes from the file
    buf.seek(0)
    checked = CommunicationMap.load(buf, world=world)
    rebuilt = CommunicationMap.build(world, s, model, make_grid(world, grid.step), cmap.max_relays)
    assert loaded.model == model and loaded.max_relays == cmap.max_relays
    for r in free_points(world, 6, rng):
        for k in range(cmap.max_relays + 1):
            a, b, c = loaded.chain(r, k), checked.chain(r, k), rebuilt.chain(r, k)
            assert a.feasible == b.feasible == c.feasible
            if a.feasible:
                assert a.cost == b.cost == c.cost
                np.testing.assert_array_equal(a.relays, c.relays)


def test_saved_map_refuses_other_world_and_damage():
    world, model, grid, s, cmap, _ = _setup(11, "los")
    buf = io.BytesIO()
    cmap.save(buf)
    data = buf.getvalue()
    with pytest.raises(SightlinkError, match="built for world"):
        CommunicationMap.load(io.BytesIO(data), world=random_world(12))
    for bad in (data[: len(data) // 2], b"not a map at all", b""):
        with pytest.raises(SightlinkError):
            CommunicationMap.load(io.BytesIO(bad))
    for key, forge in (("dist", lambda a: a[:, :-1]), ("parent", lambda a: a + 1), ("dist", lambda a: -a)):
        arrays = cmap.to_arrays()
        arrays[key] = forge(arrays[key])
        with pytest.raises(SightlinkError, match="damaged"):
            CommunicationMap.from_arrays(arrays)


def test_bad_inputs():
    world, model, grid, s, cmap, _ = _setup(13, "los")
    with pytest.raises(SightlinkError, match="at most 3"):
        cmap.chain(s, 4)
    inside = np.asarray(world.obstacles[0].representative_point().coords[0])
    with pytest.raises(SightlinkError, match="free space"):
        cmap.chain(inside, 1)
    with pytest.raises(SightlinkError, match="free space"):
        CommunicationMap.build(world, inside, model, grid, 2)
    for step in (0, -1, float("nan"), float("inf")):
        with pytest.raises(SightlinkError, match="step"):
            make_grid(world, step)
    with pytest.raises(TooLarge) as err:
        make_grid(world, 0.2)  # 250,000 cells, most of them free
    assert err.value.parameter == "max_nodes" and err.value.limit == 200_000 and err.value.estimate > 200_000
    with pytest.raises(BadParameter) as bad:
        cmap.chain(s, 4)
    assert bad.value.name == "relays" and bad.value.value == 4
    with pytest.raises(SightlinkError):
        LinkModel("sonar")


def test_grid_tiles_the_bounding_box_from_its_min_corner():
    world = random_world(14, n_obstacles=3)
    g = make_grid(world, 7.0)
    x0, y0, x1, y1 = world.bounds
    nx, ny = math.ceil((x1 - x0) / 7.0), math.ceil((y1 - y0) / 7.0)
    centres = np.array([(x0 + (i + 0.5) * 7.0, y0 + (j + 0.5) * 7.0) for j in range(ny) for i in range(nx)])
    free = np.array([bool(world.free_space.covers(__import__("shapely").Point(c))) for c in centres])
    got = {tuple(p) for p in np.round(g.points, 9)}
    assert got == {tuple(p) for p in np.round(centres[free], 9)}


def test_streaming_build_equals_dense_build(monkeypatch):
    import planning.relaymap as rm

    world, model, grid, s, cmap, rng = _setup(15, "radio")
    monkeypatch.setattr(rm, "DENSE_BYTES", 0)
    streamed = CommunicationMap.build(world, s, model, grid, cmap.max_relays)
    np.testing.assert_array_equal(np.isfinite(streamed.dist), np.isfinite(cmap.dist))
    np.testing.assert_allclose(streamed.dist[np.isfinite(cmap.dist)], cmap.dist[np.isfinite(cmap.dist)], rtol=1e-12)
    for r in free_points(world, 4, rng):
        assert np.isclose(streamed.chain(r, 2).cost, cmap.chain(r, 2).cost, rtol=1e-12) or not cmap.chain(r, 2).feasible


@pytest.mark.parametrize("kind", list(MODELS))
@pytest.mark.parametrize("seed", [2, 3])
def test_chains_in_degenerate_worlds(kind, seed):
    """Whole-metre vertices and grid centres in line with them: grazing lines everywhere."""
    world = random_world(seed, n_obstacles=5, grid=True)
    model = MODELS[kind]
    grid = make_grid(world, 10.0)
    rng = np.random.default_rng(seed)
    s = free_points(world, 1, rng, grid=True)[0]
    cmap = CommunicationMap.build(world, s, model, grid, 2)
    for r in free_points(world, 3, rng, grid=True):
        for k in range(3):
            got, want = cmap.chain(r, k).cost, ref_chain_cost(world, model, s, grid.points, r, k)
            assert (math.isinf(got) and math.isinf(want)) or np.isclose(got, want, rtol=1e-9), (r, k)


@pytest.mark.parametrize("seed", [3, 8])
@pytest.mark.parametrize("kind,rng", [("los", None), ("los", 30.0), ("radio", 25.0)])
def test_link_graph_build_equals_the_matrix_build(seed, kind, rng, monkeypatch):
    """The compiled link graph (bits, or sparse rows with a range) relaxes to exactly the
    layers of the dense matrix: same costs, same parents, same ties."""
    from planning import linkgraph

    if not linkgraph.losgrid.available():
        pytest.skip("numba is not installed")
    world = random_world(seed, n_obstacles=6, grid=seed % 2 == 0)
    model = LinkModel(kind, alpha=0.7, gamma=12.0, range=rng)
    grid = make_grid(world, 3.0)
    s = grid.points[len(grid.points) // 3]
    monkeypatch.setenv("SIGHTLINK_JIT", "0")
    want = CommunicationMap.build(world, s, model, grid, 4, costs=cost_matrix(world, model, grid.points))
    monkeypatch.setenv("SIGHTLINK_JIT", "1")
    got = CommunicationMap.build(world, s, model, grid, 4)
    np.testing.assert_array_equal(got.dist, want.dist)
    np.testing.assert_array_equal(got.parent, want.parent)


def test_build_refuses_memory_over_the_limit_before_allocating():
    world = random_world(2, n_obstacles=3)
    grid = make_grid(world, 2.0)
    with pytest.raises(TooLarge) as err:
        CommunicationMap.build(world, grid.points[0], LinkModel("los"), grid, 5, max_bytes=1e5)
    assert err.value.quantity == "memory" and err.value.parameter == "max_bytes"
    assert err.value.estimate > err.value.limit


def test_relay_chain_is_the_grid_the_map_and_the_chain_and_matches_brute_force():
    """planning.relaymap.relay_chain composes grid_for, the build and the chain; its chain
    costs what plain Bellman–Ford over the same grid gives, and the caller's clock times it."""
    from planning.relaymap import grid_for, relay_chain

    world = random_world(4, n_obstacles=3)
    model = LinkModel("los", alpha=1.0, range=45.0)
    s, r = free_points(world, 2, np.random.default_rng(4))
    ticks = iter(range(100))
    res = relay_chain(world, s, r, 2, model, 12.0, clock=lambda: float(next(ticks)))
    grid = grid_for(world, 12.0, 2)
    np.testing.assert_array_equal(res.map.grid.points, grid.points)
    want = ref_chain_cost(world, model, s, grid.points, r, 2)
    got = res.chain.cost
    assert (math.isinf(got) and math.isinf(want)) or np.isclose(got, want, rtol=1e-9)
    assert set(res.timing) == {"grid", "build", "chain"} and all(v >= 1 for v in res.timing.values())
    assert relay_chain(world, s, r, 2, model, 12.0).timing == {}  # no clock, no timing


def test_one_memory_estimate_refuses_a_tiny_step_before_tiling_and_agrees_with_the_build():
    """grid_for and the build's plan share map_bytes: refused from the estimated node count
    (a 1e-300 step would overflow an int; it must not tile anything), and on a real grid
    the estimate is the plan's own."""
    from planning.relaymap import _build_plan, grid_for, map_bytes

    world = random_world(2, n_obstacles=3)
    for step in (1e-300, 1e-3):
        with pytest.raises(TooLarge) as err:
            grid_for(world, step, 3, max_bytes=2**30)
        assert err.value.parameter == "max_bytes" and err.value.estimate > 2**30
    grid = grid_for(world, 5.0, 3)
    plan = _build_plan(world, LinkModel("los"), grid.n, 3, False)
    assert plan.bytes(grid.points, LinkModel("los")) == map_bytes(grid.n, 3, plan.kind)
    with pytest.raises(TooLarge):
        grid_for(world, 5.0, 3, max_bytes=map_bytes(grid.n, 3) - 1)
    with pytest.raises(BadParameter):
        grid_for(world, float("nan"), 3)


def test_read_is_save_inverse_and_refuses_another_world_and_damage(tmp_path):
    world = random_world(5, n_obstacles=3)
    grid = make_grid(world, 10.0)
    cmap = CommunicationMap.build(world, grid.points[0], LinkModel("los", range=40.0), grid, 2)
    path = tmp_path / "m.npz"
    with open(path, "wb") as fp:
        cmap.save(fp)
    back = CommunicationMap.read(path, world, 1 << 24)
    np.testing.assert_array_equal(back.dist, cmap.dist)
    np.testing.assert_array_equal(back.parent, cmap.parent)
    with pytest.raises(SightlinkError, match="built for world"):
        CommunicationMap.read(path, random_world(6, n_obstacles=3), 1 << 24)
    with pytest.raises(SightlinkError):
        CommunicationMap.read(path, world, 100)  # larger than allowed
    arrays = dict(cmap.to_arrays())
    arrays["meta"] = np.array('{"grid": {"step": -1, "corner": [0, 0], "shape": [1, 1]}, "operator": [0, 0], '
                              '"max_relays": 1}')
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(SightlinkError, match="damaged"):
        CommunicationMap.read(bad, world, 1 << 24)


def test_the_simulated_mission_plans_relays_without_the_ground_station_cli():
    import subprocess
    import sys

    code = "import sys, sim.demo; print('groundstation.cmd_relay' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
