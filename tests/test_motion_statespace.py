"""Steering: exact Dubins and Reeds-Shepp lengths against closed forms, brute force and OMPL."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from planning.motion.statespace import DubinsSpace, PointSpace, ReedsSheppSpace

R = 2.0
pose = st.tuples(st.floats(-15, 15), st.floats(-15, 15), st.floats(-math.pi, math.pi))


# ------------------------------------------------------------------ an independent integrator
def drive(start, word, lengths, r):
    """End pose after driving segments (kind letter, signed length) with plain trigonometry."""
    x, y, th = start
    for kind, s in zip(word, lengths):
        if kind == "S":
            x, y = x + s * math.cos(th), y + s * math.sin(th)
        else:
            k = 1.0 if kind == "L" else -1.0
            cx, cy = x - k * r * math.sin(th), y + k * r * math.cos(th)  # turning centre
            th2 = th + k * s / r
            x, y = cx + k * r * math.sin(th2), cy - k * r * math.cos(th2)
            th = th2
    return x, y, th


def _residual(end, goal):
    return [end[0] - goal[0], end[1] - goal[1], math.sin(end[2] - goal[2]), 1 - math.cos(end[2] - goal[2])]


def brute_force(start, goal, r, families):
    """Shortest total |length| over word families found by multi-start root finding.

    ``families`` yields (word, fixed) where fixed maps segment positions to fixed signed
    lengths (the pi/2 arcs of Reeds-Shepp words, or a tie between two lengths), leaving
    three free lengths; every root the solver finds from a grid of starts is a path.
    """
    best = math.inf
    starts = np.array(list(itertools.product((-3.0, 0.7, 3.0), repeat=3)))
    for word, build, bounds in families:
        for x0 in np.unique(np.clip(starts * r, bounds[0], bounds[1] - 1e-6), axis=0):

            def f(z):
                return _residual(drive(start, word, build(z), r), goal)

            sol = least_squares(f, x0, bounds=bounds, xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=100)
            if np.abs(f(sol.x)).max() < 1e-7:
                best = min(best, sum(abs(s) for s in build(sol.x)))
    return best


def dubins_families(r):
    lo, hi = np.zeros(3), np.full(3, 2 * math.pi * r)
    hi_s = np.array([2 * math.pi * r, 100.0, 2 * math.pi * r])
    for w in ("LSL", "RSR", "LSR", "RSL"):
        yield w, (lambda z: list(z)), (lo, hi_s)
    for w in ("LRL", "RLR"):
        yield w, (lambda z: list(z)), (lo, hi)


def reeds_shepp_families(r):
    big = 100.0
    free = (np.full(3, -big), np.full(3, big))
    q = 0.5 * math.pi * r
    for a, b in itertools.product("LR", repeat=2):
        yield a + "S" + b, (lambda z: list(z)), free                                   # C S C
    for w in ("LRL", "RLR"):
        yield w, (lambda z: list(z)), free                                            # C C C
    for w in ("LRLR", "RLRL"):
        for sg in (1, -1):
            yield w, (lambda z, sg=sg: [z[0], z[1], sg * z[1], z[2]]), free            # C C_u C_u C
    for w in ("LRSL", "LRSR", "RLSL", "RLSR"):
        for sg in (1, -1):
            yield w, (lambda z, sg=sg: [z[0], sg * q, z[1], z[2]]), free               # C C_pi/2 S C
            yield w[::-1], (lambda z, sg=sg: [z[2], z[1], sg * q, z[0]]), free         # C S C_pi/2 C
    for w in ("LRSLR", "RLSRL"):
        for sg in (1, -1):
            yield w, (lambda z, sg=sg: [z[0], sg * q, z[1], sg * q, z[2]]), free       # C C_pi/2 S C_pi/2 C


# ------------------------------------------------------------------------- closed forms
def test_dubins_closed_forms():
    sp = DubinsSpace(R)
    a = np.zeros(3)
    cases = [
        ((7.0, 0.0, 0.0), 7.0),                                  # straight ahead
        ((R, R, math.pi / 2), math.pi * R / 2),                  # quarter turn left
        ((R, -R, -math.pi / 2), math.pi * R / 2),                # quarter turn right
        ((0.0, 2 * R, math.pi), math.pi * R),                    # U-turn left
        ((0.0, 0.0, 0.0), 0.0),                                  # already there
        ((0.0, 10.0, math.pi), math.pi * R + 10.0 - 2 * R),      # LSL: quarter, 10 - 2r straight, quarter
    ]
    for goal, want in cases:
        assert sp.distance(a, np.array(goal))[0] == pytest.approx(want, abs=1e-9)


def test_reeds_shepp_closed_forms():
    sp = ReedsSheppSpace(R)
    a = np.zeros(3)
    assert sp.distance(a, np.array([-6.0, 0, 0]))[0] == pytest.approx(6.0)            # straight back
    assert sp.distance(a, np.array([-R, R, -math.pi / 2]))[0] == pytest.approx(math.pi * R / 2)  # reverse left
    assert sp.distance(a, np.array([R, R, math.pi / 2]))[0] == pytest.approx(math.pi * R / 2)
    # parallel parking sideways by a small offset needs reversing but is short
    side = sp.distance(a, np.array([0.0, 0.5, 0.0]))[0]
    assert side < DubinsSpace(R).distance(a, np.array([0.0, 0.5, 0.0]))[0] / 3


def test_point_space_is_euclidean():
    sp = PointSpace()
    rng = np.random.default_rng(3)
    a, b = rng.uniform(-5, 5, (50, 3)), rng.uniform(-5, 5, (50, 3))
    np.testing.assert_allclose(sp.distance(a, b), np.hypot(*(b[:, :2] - a[:, :2]).T))
    np.testing.assert_allclose(sp.steer(a, b).end()[:, :2], b[:, :2], atol=1e-12)


# ---------------------------------------------------------------- properties (hypothesis)
@settings(max_examples=60, deadline=None)
@given(pose, pose)
# a lateral offset of 2e-10 m: Dubins once passed the overlapping circles' LSR as a zero-length path
@example((0.0, 0.0, 0.0), (0.0, 2.0549925368442554e-10, 0.0))
@example((0.0, 0.0, 0.0), (0.0, -2e-10, 0.0))
def test_steering_ends_at_the_goal_within_curvature(a, b):
    a, b = np.array(a), np.array(b)
    for sp in (DubinsSpace(R), ReedsSheppSpace(R)):
        steering = sp.steer(a, b)
        end = steering.end()[0]
        assert np.hypot(*(end[:2] - b[:2])) < 1e-8
        assert abs(math.remainder(end[2] - b[2], 2 * math.pi)) < 1e-8
        # the independent integrator agrees on every segment
        word = ["L" if k == 1 else "R" if k == -1 else "S" for k in steering.kinds[0]]
        e2 = drive(a, word, steering.lengths[0], R)
        assert np.hypot(e2[0] - b[0], e2[1] - b[1]) < 1e-8
        # curvature: samples are equally spaced in arc length; between two of them the
        # heading turns at most (spacing / r); chords never exceed the spacing
        poses, _ = steering.interpolate(0.05)
        spacing = steering.length[0] / max(len(poses) - 1, 1)
        ds = np.hypot(*np.diff(poses[:, :2], axis=0).T)
        dth = np.abs(np.angle(np.exp(1j * np.diff(poses[:, 2]))))
        assert (dth <= spacing / R * (1 + 1e-6) + 1e-9).all()
        assert (ds <= spacing * (1 + 1e-6) + 1e-9).all()
        assert steering.max_curvature() <= 1 / R + 1e-12
    # reversing can only help, and Reeds-Shepp is symmetric
    rs, du = ReedsSheppSpace(R), DubinsSpace(R)
    assert rs.distance(a, b)[0] <= du.distance(a, b)[0] + 1e-9
    assert rs.distance(a, b)[0] == pytest.approx(rs.distance(b, a)[0], abs=1e-9)
    assert rs.distance(a, b)[0] >= np.hypot(*(b[:2] - a[:2])) - 1e-9


def test_dubins_is_not_symmetric():
    sp = DubinsSpace(R)
    a, b = np.array([0.0, 0, 0]), np.array([1.0, 0, 0])
    assert sp.distance(a, b)[0] == pytest.approx(1.0)
    assert sp.distance(b, a)[0] > 2 * math.pi * R * 0.9


# --------------------------------------------------------------------------- brute force
BRUTE = [((0, 0, 0), (6.0, 3.0, 1.0)), ((0, 0, 0), (1.0, 1.0, 3.0)), ((0, 0, 0), (-3.0, 2.0, -2.0)),
         ((0, 0, 0), (0.5, -4.0, 0.3)), ((0, 0, 0), (-1.0, -0.5, 2.5)), ((0, 0, 0), (9.0, -7.0, -2.9))]


@pytest.mark.parametrize("a,b", BRUTE)
@pytest.mark.slow
def test_dubins_matches_brute_force_over_words(a, b):
    want = brute_force(a, b, R, list(dubins_families(R)))
    got = DubinsSpace(R).distance(np.array(a), np.array(b))[0]
    assert got == pytest.approx(want, abs=1e-6)


@pytest.mark.parametrize("a,b", BRUTE[:3])
@pytest.mark.slow
def test_reeds_shepp_matches_brute_force_over_word_families(a, b):
    want = brute_force(a, b, R, list(reeds_shepp_families(R)))
    got = ReedsSheppSpace(R).distance(np.array(a), np.array(b))[0]
    assert got == pytest.approx(want, abs=1e-6)


# ------------------------------------------------------------------------------- OMPL
def test_against_ompl():
    ob = pytest.importorskip("ompl.base")
    rng = np.random.default_rng(11)
    a = np.c_[rng.uniform(-10, 10, (300, 2)), rng.uniform(-math.pi, math.pi, 300)]
    b = np.c_[rng.uniform(-10, 10, (300, 2)), rng.uniform(-math.pi, math.pi, 300)]
    for ours, theirs in ((DubinsSpace(R), ob.DubinsStateSpace(R, False)), (ReedsSheppSpace(R), ob.ReedsSheppStateSpace(R))):
        s1, s2 = theirs.allocState(), theirs.allocState()
        ref = []
        for p, q in zip(a, b):
            s1.setX(p[0]); s1.setY(p[1]); s1.setYaw(p[2])  # noqa: E702
            s2.setX(q[0]); s2.setY(q[1]); s2.setYaw(q[2])  # noqa: E702
            ref.append(theirs.distance(s1, s2))
        np.testing.assert_allclose(ours.distance(a, b), ref, atol=1e-9)
