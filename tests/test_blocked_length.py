"""blocked_length / blocked_length_by_obstacle against shapely and hand-computed lengths.

The kernel decides most segments from signed crossings alone and sends the degenerate ones
(a vertex on or near the segment, a run along an edge, an end on the outline) to an exact
cut-and-classify path; these tests mix both kinds in one call so that a row decided by the
wrong path, or written back to the wrong place, shows up.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Polygon

from helpers import free_points, random_world, ref_blocked_length, seeds
from planning.obstruction import blocked_length, blocked_length_by_obstacle
from planning.world import World


def _ref_by_obstacle(world: World, a, b) -> np.ndarray:
    """Per-obstacle version of helpers.ref_blocked_length (inside minus along the outline)."""
    out = np.zeros((len(a), len(world.obstacles)))
    for k, (p, q) in enumerate(zip(a, b)):
        line = LineString([p, q])
        for i, ob in enumerate(world.obstacles):
            out[k, i] = line.intersection(ob).length - line.intersection(ob.boundary).length
    return out


def _outline_points(world: World, fractions) -> np.ndarray:
    """Points at the given fractions along every edge (exact in binary on grid worlds)."""
    e = world.edges
    return np.concatenate([e[:, 0] + f * (e[:, 1] - e[:, 0]) for f in fractions])


@settings(max_examples=30, deadline=None)
@given(seed=seeds, grid=st.booleans(), pick=st.integers(0, 2**32 - 1))
def test_matches_shapely_with_degenerate_endpoints(seed, grid, pick):
    world = random_world(seed, grid=grid)
    rng = np.random.default_rng(pick)
    # free points plus vertices (and, on grid worlds, exact points on edges): segments
    # through vertices, along edges and ending on outlines are common
    pts = [free_points(world, 25, rng, grid=grid), world.vertices]
    if grid:
        pts.append(_outline_points(world, [0.25, 0.5]))
    pts = np.concatenate(pts)
    a = pts[rng.integers(0, len(pts), 120)]
    b = pts[rng.integers(0, len(pts), 120)]
    got = blocked_length_by_obstacle(world, a, b)
    want = _ref_by_obstacle(world, a, b)
    np.testing.assert_allclose(got, want, atol=1e-7)
    np.testing.assert_allclose(blocked_length(world, a, b), got.sum(axis=1), atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(seed=seeds, pick=st.integers(0, 2**32 - 1))
def test_ends_inside_obstacles(seed, pick):
    # arbitrary points, many of them inside obstacles: whether the start is inside is not given
    world = random_world(seed, n_obstacles=8)
    rng = np.random.default_rng(pick)
    pts = rng.uniform(0, 100, size=(60, 2))
    a, b = pts[rng.integers(0, 60, 150)], pts[rng.integers(0, 60, 150)]
    got = blocked_length(world, a, b)
    want = np.array([ref_blocked_length(world, p, q) for p, q in zip(a, b)])
    np.testing.assert_allclose(got, want, atol=1e-7)


def _world(*obstacles: Polygon) -> World:
    return World.from_polygons(Polygon([(0, 0), (100, 0), (100, 100), (0, 100)]), list(obstacles))


U_SHAPE = Polygon([(20, 20), (80, 20), (80, 80), (60, 80), (60, 40), (40, 40), (40, 80), (20, 80)])


@pytest.mark.parametrize(
    "a, b, want",
    [
        ((10, 60), (90, 60), 40.0),  # in, out across the notch, in again: four crossings
        ((10, 30), (90, 30), 60.0),  # through the solid base
        ((50, 60), (50, 90), 0.0),  # inside the notch, out through its open side
        ((50, 10), (50, 90), 20.0),  # base only, then the notch
        ((10, 20), (90, 20), 0.0),  # along the bottom edge
        ((40, 10), (40, 90), 20.0),  # along the notch's left wall above the base
        ((20, 20), (80, 80), 40 * np.sqrt(2)),  # corner to corner, through the notch
        ((10, 90), (30, 70), 10 * np.sqrt(2)),  # ends inside
        ((30, 30), (70, 30), 40.0),  # wholly inside
        ((0, 40), (100, 40), 40.0),  # through both arms, along the notch's floor between them
        ((10, 30), (50, 10), 5 * np.sqrt(5)),  # clips the lower left corner
        ((10, 30), (30, 0), 0.0),  # misses
    ],
)
def test_u_shape_by_hand(a, b, want):
    world = _world(U_SHAPE)
    got = blocked_length(world, np.array([a], float), np.array([b], float))[0]
    assert got == pytest.approx(want, abs=1e-9)
    # and the reverse direction
    assert blocked_length(world, np.array([b], float), np.array([a], float))[0] == pytest.approx(want, abs=1e-9)


def test_obstacle_with_hole_by_hand():
    ring = Polygon([(20, 20), (80, 20), (80, 80), (20, 80)], [[(40, 40), (60, 40), (60, 60), (40, 60)]])
    world = _world(ring)
    a = np.array([[10, 50], [50, 50], [50, 10], [10, 40], [30, 10]], float)
    b = np.array([[90, 50], [90, 50], [50, 50], [90, 40], [30, 90]], float)
    # through both walls; from inside the hole; up to the hole's centre; along the hole's edge; wall only
    np.testing.assert_allclose(blocked_length(world, a, b), [40.0, 20.0, 20.0, 40.0, 60.0], atol=1e-9)


def test_many_edges_many_segments_and_columns():
    # a 256-gon makes small chunks; two obstacles check the columns
    t = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    disc = Polygon(np.column_stack([30 + 15 * np.cos(t), 30 + 15 * np.sin(t)]))
    box = Polygon([(60, 60), (90, 60), (90, 90), (60, 90)])
    world = _world(disc, box)
    rng = np.random.default_rng(3)
    pts = np.concatenate([free_points(world, 120, rng), world.vertices[::7]])
    i, j = np.triu_indices(len(pts), 1)
    keep = rng.permutation(len(i))[:6000]
    a, b = pts[i[keep]], pts[j[keep]]
    got = blocked_length_by_obstacle(world, a, b)
    assert got.shape == (len(a), 2)
    want = _ref_by_obstacle(world, a, b)
    np.testing.assert_allclose(got, want, atol=1e-7)


def test_degenerate_inputs():
    world = _world(U_SHAPE)
    p = np.array([[30.0, 30.0], [10.0, 10.0]])
    np.testing.assert_array_equal(blocked_length(world, p, p), [0.0, 0.0])  # zero length
    assert blocked_length_by_obstacle(world, np.zeros((0, 2)), np.zeros((0, 2))).shape == (0, 1)
    empty = World.from_polygons(Polygon([(0, 0), (10, 0), (10, 10), (0, 10)]), [])
    assert blocked_length_by_obstacle(empty, p, p[::-1]).shape == (2, 0)
