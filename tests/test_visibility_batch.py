"""The blocked matrix path of `visible` against the per-segment path `visible_pairs`.

`visible(P, Q)` builds the fans of a block of origins together and answers all their targets
at once; `visible_pairs` tests every segment against every edge on its own. They decide by the
same rules, so they must agree exactly — also at block boundaries (N not a multiple of the
block, N smaller than a block, one origin), which small block sizes make common here.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import planning.visibility as vis_mod
from helpers import free_points, random_world, seeds
from planning.relaymap import make_grid
from planning.visibility import visible, visible_pairs
from planning.loaders import load_world


# every test here runs with each line-of-sight kernel (conftest.kernel)
pytestmark = pytest.mark.usefixtures("kernel")


def _pairs_matrix(world, p, q, sight_range=None):
    """(N, M) from the per-segment path, one segment per pair."""
    a = np.repeat(p, len(q), axis=0)
    b = np.tile(q, (len(p), 1))
    return visible_pairs(world, a, b, sight_range=sight_range).reshape(len(p), len(q))


def _outline_points(world):
    """Vertices and edge midpoints: origins on the outline, where most special cases live."""
    return np.concatenate([world.vertices, (world.edges[:, 0] + world.edges[:, 1]) / 2])


@pytest.fixture
def small_blocks(monkeypatch):
    def use(block, answer):
        monkeypatch.setattr(vis_mod, "_BLOCK", block)
        monkeypatch.setattr(vis_mod, "_ANSWER_ELEMENTS", answer)
    return use


@pytest.mark.slow
@settings(max_examples=12, deadline=None)
@given(seed=seeds, grid=st.booleans(), block=st.integers(1, 9), answer=st.integers(1, 200))
def test_blocks_agree_with_segment_path(seed, grid, block, answer):
    world = random_world(seed, n_obstacles=6, grid=grid)
    rng = np.random.default_rng(seed)
    pts = np.concatenate([_outline_points(world)[::3], free_points(world, 12, rng, grid=grid)])
    q = free_points(world, 17, rng, grid=grid)
    saved = vis_mod._BLOCK, vis_mod._ANSWER_ELEMENTS
    vis_mod._BLOCK, vis_mod._ANSWER_ELEMENTS = block, answer
    try:
        got = visible(world, pts, np.concatenate([q, pts]))
        sym = visible(world, pts, pts)
    finally:
        vis_mod._BLOCK, vis_mod._ANSWER_ELEMENTS = saved
    np.testing.assert_array_equal(got, _pairs_matrix(world, pts, np.concatenate([q, pts])))
    np.testing.assert_array_equal(sym, sym.T)


@pytest.mark.parametrize("n", [1, 2, 5, 7, 8, 13])
def test_block_boundaries(small_blocks, n):
    """Blocks of 4 origins: one origin, fewer than a block, exact and ragged multiples."""
    small_blocks(4, 50)
    world = random_world(3, n_obstacles=7, grid=True)
    rng = np.random.default_rng(n)
    p = np.concatenate([_outline_points(world), free_points(world, 20, rng, grid=True)])
    p = p[rng.choice(len(p), n, replace=False)]
    q = np.concatenate([_outline_points(world), free_points(world, 40, rng)])
    got = visible(world, p, q)
    assert got.shape == (n, len(q))
    np.testing.assert_array_equal(got, _pairs_matrix(world, p, q))
    np.testing.assert_array_equal(visible(world, q, p), got.T)


def test_points_outside_free_space_and_range_in_blocks(small_blocks):
    small_blocks(3, 64)
    world = load_world("cluttered")
    rng = np.random.default_rng(7)
    x0, y0, x1, y1 = world.bounds
    # about a third of these are inside obstacles or outside: their rows and columns are False
    p = rng.uniform([x0 - 5, y0 - 5], [x1 + 5, y1 + 5], size=(11, 2))
    q = rng.uniform([x0 - 5, y0 - 5], [x1 + 5, y1 + 5], size=(40, 2))
    assert not world.contains(p).all() and not world.contains(q).all()
    for r in (None, 35.0):
        np.testing.assert_array_equal(visible(world, p, q, sight_range=r), _pairs_matrix(world, p, q, sight_range=r))


@pytest.mark.parametrize("name,step", [("urban", 5.2173913), ("field", 6.0)])
def test_default_blocks_on_grid_nodes(name, step):
    """Grid nodes (shared rows and columns: collinear, grazing) with the default block size;
    the count is not a multiple of it."""
    world = load_world(name)
    nodes = make_grid(world, step).points
    rng = np.random.default_rng(0)
    p = nodes[rng.choice(len(nodes), 2 * vis_mod._BLOCK + 5, replace=False)]
    q = nodes[rng.choice(len(nodes), 150, replace=False)]
    np.testing.assert_array_equal(visible(world, p, q), _pairs_matrix(world, p, q))


@pytest.mark.parametrize("grid", [True, False])
def test_block_rays_agree_with_general_ray_test(monkeypatch, grid):
    """The block's ray test (each origin's own vertices and edges, chunks of several origins
    or of part of one) gives the first-block distances of the general test of every edge."""
    monkeypatch.setattr(vis_mod, "_FAN_CHUNK", 7)
    monkeypatch.setattr(vis_mod, "_CHUNK_ELEMENTS", 600)
    for seed in range(4):
        world = random_world(seed, n_obstacles=7, grid=grid)
        k = vis_mod.kernel(world)
        rng = np.random.default_rng(seed)
        p = np.concatenate([free_points(world, 8, rng, grid=grid), _outline_points(world)[::4]])
        p = vis_mod._snap(k, p)
        views = vis_mod._views(k, p)
        # random directions, and directions through every vertex (grazing, collinear)
        ro = np.sort(rng.integers(0, len(p), 400))
        ang = rng.uniform(-np.pi, np.pi, len(ro))
        d = np.column_stack([np.cos(ang), np.sin(ang)])
        t, e = vis_mod._fan_rays(k, views, ro, d)
        t_ref, e_ref = vis_mod._ray_events(k, p[ro], d)
        np.testing.assert_array_equal(t, t_ref)
        np.testing.assert_array_equal(e, e_ref)
        ro = np.repeat(np.arange(len(p)), len(world.vertices))
        w = np.tile(world.vertices, (len(p), 1)) - p[ro]
        length = np.hypot(w[:, 0], w[:, 1])
        far = length > 1e-6
        ro, d = ro[far], w[far] / length[far, None]
        np.testing.assert_array_equal(vis_mod._fan_rays(k, views, ro, d)[0], vis_mod._ray_events(k, p[ro], d)[0])
