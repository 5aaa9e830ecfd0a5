"""Whole-motion validity against an exact shapely reference (one motion at a time)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString

from planning.motion.statespace import DubinsSpace, PointSpace, ReedsSheppSpace
from planning.motion.validity import ValidityChecker, segment_distances
from planning.loaders import load_world


def reference_clearance(world, poses: np.ndarray) -> float:
    """Clearance of a densely sampled path from the world's edges; -1 if it leaves free space."""
    line = LineString(poses[:, :2]) if len(poses) > 1 else shapely.Point(poses[0, :2])
    if not world.free_space.covers(line):
        return -1.0
    edges = shapely.union_all([ob.boundary for ob in world.obstacles] + [world.boundary.exterior])
    return float(line.distance(edges))


def test_segment_distance_matches_shapely():
    rng = np.random.default_rng(0)
    p0, p1, q0, q1 = (rng.uniform(0, 10, (300, 2)) for _ in range(4))
    ours = segment_distances(p0, p1, q0, q1)
    ref = [LineString([a, b]).distance(LineString([c, d])) for a, b, c, d in zip(p0, p1, q0, q1)]
    np.testing.assert_allclose(ours, ref, atol=1e-9)


@pytest.mark.parametrize("space", [PointSpace(), DubinsSpace(4.0), ReedsSheppSpace(4.0)], ids=lambda s: s.kind)
@pytest.mark.parametrize("radius", [0.0, 1.5])
def test_motions_agree_with_reference(space, radius):
    world = load_world("urban")
    checker = ValidityChecker(world, space, radius)
    rng = np.random.default_rng(5)
    x0, y0, x1, y1 = world.bounds
    a = np.c_[rng.uniform(x0, x1, 600), rng.uniform(y0, y1, 600), rng.uniform(-math.pi, math.pi, 600)]
    a = a[checker.states_valid(a)][:120]
    b = a[:, :2] + rng.normal(0, 12, (len(a), 2))
    b = np.c_[b, rng.uniform(-math.pi, math.pi, len(a))]
    steering = space.steer(a, b)
    ours = checker.motions_valid(steering)
    sag = checker._sagitta
    n_agree = 0
    for k in range(len(a)):
        dense, _ = steering.take([k]).interpolate(0.02)
        c = reference_clearance(world, dense)
        ok_ref = c >= radius if radius > 0 else c >= 0
        if ours[k]:
            # never accepts a motion that comes too close (the dense reference has a small
            # chord error of its own, 0.02^2 / 8r)
            assert c >= radius - 1e-3, (k, c)
        elif c > radius + 2 * sag + 1e-3:
            pytest.fail(f"motion {k} rejected with clearance {c:.4f} > {radius} + chord error")
        n_agree += ours[k] == ok_ref
    assert n_agree >= 0.95 * len(a)
    assert ours.any() and not ours.all()


def test_states_and_clearance():
    world = load_world("urban")
    checker = ValidityChecker(world, PointSpace(), 2.0)
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 180, (200, 2))
    edges = shapely.union_all([ob.boundary for ob in world.obstacles] + [world.boundary.exterior])
    ref = np.array([edges.distance(shapely.Point(p)) for p in pts])
    np.testing.assert_allclose(checker.clearance(pts), ref, atol=1e-9)
    want = world.contains(pts) & (ref >= 2.0)
    np.testing.assert_array_equal(checker.states_valid(pts), want)
