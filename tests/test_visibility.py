"""Line of sight and visibility polygons against shapely's exact predicates."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon

from helpers import free_points, random_world, ref_blocked_length, ref_visible, seeds
from planning.errors import SightlinkError
from planning.obstruction import blocked_length, blocked_length_by_obstacle
from planning.visibility import (
    first_block,
    visibility_polygon,
    visible,
    visible_pairs,
)
from planning.loaders import load_world
from planning.world import World


# every test here runs with each line-of-sight kernel (conftest.kernel)
pytestmark = pytest.mark.usefixtures("kernel")


@settings(max_examples=25, deadline=None)
@given(seed=seeds, grid=st.booleans())
def test_visible_matches_segment_reference(seed, grid):
    world = random_world(seed, n_obstacles=7, grid=grid)
    rng = np.random.default_rng(seed)
    p = free_points(world, 12, rng, grid=grid)
    q = free_points(world, 15, rng, grid=grid)
    got = visible(world, p, q)
    want = np.array([[ref_visible(world, a, b) for b in q] for a in p])
    assert got.shape == (12, 15)
    np.testing.assert_array_equal(got, want)


@settings(max_examples=25, deadline=None)
@given(seed=seeds, grid=st.booleans())
def test_visible_pairs_matches_reference_and_matrix_form(seed, grid):
    world = random_world(seed, n_obstacles=7, grid=grid)
    rng = np.random.default_rng(seed + 1)
    a = free_points(world, 40, rng, grid=grid)
    b = free_points(world, 40, rng, grid=grid)
    got = visible_pairs(world, a, b)
    want = np.array([ref_visible(world, x, y) for x, y in zip(a, b)])
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got, np.diag(visible(world, a, b)))


@pytest.mark.slow
def test_vertices_and_edge_points_as_endpoints():
    """Segments between obstacle vertices and points on edges: grazing is visible."""
    for seed in range(6):
        world = random_world(seed, n_obstacles=6, grid=True)
        v = world.vertices
        mids = (world.edges[:, 0] + world.edges[:, 1]) / 2
        pts = np.concatenate([v, mids])
        got = visible(world, pts, pts)
        want = np.array([[ref_visible(world, a, b) for b in pts] for a in pts])
        np.testing.assert_array_equal(got, want)
        assert (np.diag(got)).all()
        np.testing.assert_array_equal(got, got.T)


def test_points_outside_free_space_see_nothing():
    world = load_world("field")
    inside_obstacle = np.array([[52.0, 50.0]])
    outside = np.array([[-5.0, 50.0]])
    free = np.array([[5.0, 5.0], [95.0, 5.0], [95.0, 20.0]])
    assert not visible(world, inside_obstacle, free).any()
    assert not visible(world, outside, free).any()
    assert visible(world, free, free).all()


def test_range_caps_line_of_sight():
    world = load_world("field")
    p = np.array([[5.0, 5.0]])
    q = np.array([[5.0, 25.0], [5.0, 45.0]])
    np.testing.assert_array_equal(visible(world, p, q, sight_range=30.0)[0], [True, False])
    np.testing.assert_array_equal(visible_pairs(world, np.repeat(p, 2, 0), q, sight_range=30.0), [True, False])


def _check_polygon(world: World, p, rng, n=400, sight_range=None):
    poly = visibility_polygon(world, p, sight_range=sight_range)
    assert poly.is_valid and poly.area > 0
    q = free_points(world, n, rng)
    inside = shapely.contains_xy(poly, q[:, 0], q[:, 1])
    away = shapely.distance(poly.boundary, shapely.points(q)) > 1e-6
    vis = visible(world, p, q, sight_range=sight_range)[0]
    np.testing.assert_array_equal(inside[away], vis[away])
    return poly


@settings(max_examples=25, deadline=None)
@given(seed=seeds, grid=st.booleans())
def test_polygon_contains_exactly_the_visible_points(seed, grid):
    world = random_world(seed, n_obstacles=7, grid=grid)
    rng = np.random.default_rng(seed + 2)
    p = free_points(world, 1, rng, grid=grid)[0]
    _check_polygon(world, p, rng)


def test_polygon_against_ray_casting_area():
    """The exact area agrees with a fine ray-cast estimate (a different method)."""
    world = load_world("cluttered")
    p = np.array([75.0, 75.0])
    if not world.contains(p[None])[0]:
        p = np.array([76.3, 74.1])
    poly = visibility_polygon(world, p)
    ang = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    r = first_block(world, np.tile(p, (len(ang), 1)), np.column_stack([np.cos(ang), np.sin(ang)]))
    area = 0.5 * np.sum(r**2) * (2 * np.pi / len(ang))
    assert area == pytest.approx(poly.area, rel=2e-3)


def test_observer_at_reflex_vertex_on_edge_and_collinear():
    # an L-shaped obstacle (reflex vertex at (30, 30)) and a rectangle with a collinear vertex
    ell = Polygon([(20, 20), (50, 20), (50, 30), (30, 30), (30, 60), (20, 60)])
    rect = Polygon([(60, 60), (70, 60), (80, 60), (80, 80), (60, 80)])
    world = World.from_polygons(shapely.box(0, 0, 100, 100), [ell, rect])
    rng = np.random.default_rng(7)
    for p in [(30.0, 30.0), (20.0, 40.0), (65.0, 60.0), (70.0, 60.0), (0.0, 60.0), (0.0, 0.0), (10.0, 60.0), (50.0, 60.0)]:
        poly = _check_polygon(world, np.array(p), rng)
        assert poly.covers(shapely.Point(p))
    # looking along an edge line from outside the obstacle: grazing the whole edge is visible
    assert visible(world, np.array([[0.0, 60.0]]), np.array([[100.0, 60.0]]))[0, 0]
    assert visible(world, np.array([[10.0, 30.0]]), np.array([[100.0, 30.0]]))[0, 0] == ref_visible(world, (10, 30), (100, 30))


def test_narrow_corridor():
    a = shapely.box(10, 0, 90, 49.9)
    b = shapely.box(10, 50.1, 90, 100)
    world = World.from_polygons(shapely.box(0, 0, 100, 100), [a, b])
    rng = np.random.default_rng(3)
    poly = _check_polygon(world, np.array([5.0, 50.0]), rng, n=800)
    assert poly.covers(shapely.Point(95, 50))
    assert visible(world, np.array([[0.0, 50.0]]), np.array([[100.0, 50.0]]))[0, 0]
    assert not visible(world, np.array([[0.0, 40.0]]), np.array([[100.0, 60.0]]))[0, 0]


def test_obstacles_touching_at_a_vertex_leave_a_zero_width_gap():
    a = shapely.box(40, 40, 50, 50)
    b = shapely.box(50, 50, 60, 60)
    world = World.from_polygons(shapely.box(0, 0, 100, 100), [a, b])
    # the diagonal through the shared corner is a line of sight of zero width
    assert visible(world, np.array([[30.0, 70.0]]), np.array([[70.0, 30.0]]))[0, 0]
    assert not visible(world, np.array([[30.0, 30.0]]), np.array([[70.0, 70.0]]))[0, 0]
    poly = visibility_polygon(world, np.array([30.0, 70.0]))
    assert poly.is_valid


def test_obstacle_with_courtyard():
    ring = shapely.box(30, 30, 70, 70).difference(shapely.box(40, 40, 60, 60))
    world = World.from_polygons(shapely.box(0, 0, 100, 100), [ring])
    rng = np.random.default_rng(5)
    _check_polygon(world, np.array([50.0, 50.0]), rng)
    _check_polygon(world, np.array([10.0, 50.0]), rng)
    assert not visible(world, np.array([[50.0, 50.0]]), np.array([[10.0, 50.0]]))[0, 0]


def test_polygon_with_range_is_clipped():
    world = load_world("field")
    rng = np.random.default_rng(11)
    poly = _check_polygon(world, np.array([10.0, 10.0]), rng, sight_range=25.0)
    assert poly.area <= np.pi * 25**2 + 1e-6


def test_polygon_rejects_observer_outside_free_space():
    world = load_world("field")
    with pytest.raises(SightlinkError, match="not in free space"):
        visibility_polygon(world, np.array([52.0, 50.0]))
    with pytest.raises(SightlinkError, match="non-finite"):
        visibility_polygon(world, np.array([np.nan, 50.0]))


@settings(max_examples=20, deadline=None)
@given(seed=seeds, grid=st.booleans())
def test_blocked_length_matches_shapely(seed, grid):
    world = random_world(seed, n_obstacles=6, grid=grid)
    rng = np.random.default_rng(seed + 3)
    a = free_points(world, 30, rng, grid=grid)
    b = free_points(world, 30, rng, grid=grid)
    got = blocked_length(world, a, b)
    want = np.array([ref_blocked_length(world, x, y) for x, y in zip(a, b)])
    np.testing.assert_allclose(got, want, atol=1e-6)
    per = blocked_length_by_obstacle(world, a, b)
    assert per.shape == (30, len(world.obstacles))
    # zero blocked length ⇔ line of sight (the boundary is a square, so only obstacles block)
    np.testing.assert_array_equal(got <= 1e-9, visible_pairs(world, a, b))


def test_first_block_from_an_edge_into_the_obstacle_is_immediate():
    world = World.from_polygons(shapely.box(0, 0, 10, 10), [shapely.box(4, 4, 6, 6)])
    o = np.array([[5.0, 4.0], [5.0, 4.0], [4.0, 4.0], [4.0, 4.0], [5.0, 4.0 - 1e-9]])
    d = np.array([[0.0, 1.0], [0.0, -1.0], [1.0, 1.0], [-1.0, 0.0], [0.0, 1.0]])
    t = first_block(world, o, d)
    np.testing.assert_allclose(t[[1, 3]], [4.0, 4.0])
    assert (t[[0, 2, 4]] <= 10 * world.tol).all()


@pytest.mark.slow
def test_matrix_pairs_and_reverse_agree_on_near_degenerate_grids():
    """Grid points a hair off the outline, segments a hair off vertices: one decision."""
    from planning.relaymap import make_grid

    for name, step in [("urban", 5.2173913), ("urban", 6.0), ("field", 2.0)]:
        world = load_world(name)
        pts = make_grid(world, step).points
        rng = np.random.default_rng(1)
        pts = pts[rng.choice(len(pts), size=min(500, len(pts)), replace=False)]
        m = visible(world, pts, pts)
        np.testing.assert_array_equal(m, m.T)
        i, j = np.triu_indices(len(pts), 1)
        np.testing.assert_array_equal(visible_pairs(world, pts[i], pts[j]), m[i, j])
        np.testing.assert_array_equal(visible_pairs(world, pts[j], pts[i]), m[i, j])


def test_polygon_array_form_equals_one_observer_at_a_time():
    world = load_world("cluttered")
    rng = np.random.default_rng(4)
    pts = np.concatenate([free_points(world, 70, rng), world.vertices[:5]])  # more than one block
    many = visibility_polygon(world, pts, sight_range=30.0)
    assert many.shape == (len(pts),)
    for p, poly in zip(pts, many):
        assert poly.equals_exact(visibility_polygon(world, p, sight_range=30.0), 0.0)
    with pytest.raises(SightlinkError, match="not in free space"):
        visibility_polygon(world, np.vstack([pts[:2], [[-5.0, -5.0]]]))
