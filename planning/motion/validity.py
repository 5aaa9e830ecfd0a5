"""Validity of states and whole motions for a vehicle of radius ``radius`` in a World.

Problem
    A pose is valid when the vehicle's disc (centre at the pose, radius ``radius``) lies in
    free space E: the centre is in E and its distance to every ring edge of the world
    (boundary and obstacles) is at least ``radius``. A motion is valid when every pose along
    it is. This is the ``ObstacleFree`` primitive of Algorithm 11 of the dissertation (§5.4).

Method
    A motion is cut into pieces: a point robot's straight motion is one exact segment; a
    car's arcs become chords at spacing ``resolution`` whose deviation from the arc (the
    sagitta, ``resolution**2 / (8 turning_radius)``) is added to the required clearance,
    so a valid chain of chords implies a valid arc. Every piece of every motion of a batch is
    tested at once against the edges near the batch (a bounding-box pre-filter, then exact
    segment-to-segment distances). With ``radius == 0`` the straight pieces go through the
    LoS kernel (:func:`planning.visibility.visible_pairs`), whose closed-free-space semantics
    (grazing a vertex or running along an edge is allowed) are the project's definition.

Complexity
    O(P * E_near) for P pieces against the E_near edges whose boxes overlap the batch's box.
"""

from __future__ import annotations

import math

import numpy as np

from planning.motion.statespace import StateSpace, Steering
from planning.world import World

__all__ = ["ValidityChecker", "segment_distances", "point_segment_distances"]


def point_segment_distances(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p (M, 2) to segments a-b (M, 2) each, elementwise (M,)."""
    ab = b - a
    denom = np.einsum("ij,ij->i", ab, ab)
    t = np.einsum("ij,ij->i", p - a, ab) / np.where(denom > 0, denom, 1.0)
    t = np.clip(t, 0.0, 1.0)
    c = a + t[:, None] * ab
    return np.hypot(p[:, 0] - c[:, 0], p[:, 1] - c[:, 1])


def _cross(o, a, b):
    return (a[:, 0] - o[:, 0]) * (b[:, 1] - o[:, 1]) - (a[:, 1] - o[:, 1]) * (b[:, 0] - o[:, 0])


def segment_distances(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Distance between segments p0-p1 and q0-q1 elementwise (M,); 0 where they cross."""
    d1, d2 = _cross(q0, q1, p0), _cross(q0, q1, p1)
    d3, d4 = _cross(p0, p1, q0), _cross(p0, p1, q1)
    crossing = (d1 * d2 < 0) & (d3 * d4 < 0)
    d = np.minimum(
        np.minimum(point_segment_distances(p0, q0, q1), point_segment_distances(p1, q0, q1)),
        np.minimum(point_segment_distances(q0, p0, p1), point_segment_distances(q1, p0, p1)),
    )
    return np.where(crossing, 0.0, d)


class ValidityChecker:
    """Tests states and batches of motions of ``space`` against ``world`` for a vehicle radius.

    Parameters
    ----------
    world : World
    space : StateSpace
        Used for its turning radius (the chord error of sampled arcs).
    radius : float
        Vehicle radius in metres (clearance required from every obstacle and the boundary).
    resolution : float, optional
        Spacing of the chords of curved motions (default: min(0.25, turning radius / 4)).
    """

    def __init__(self, world: World, space: StateSpace, radius: float = 0.0, resolution: float | None = None):
        if not (radius >= 0 and math.isfinite(radius)):
            raise ValueError(f"vehicle radius must be finite and >= 0, got {radius}")
        self.world = world
        self.space = space
        self.radius = float(radius)
        if resolution is None:
            resolution = 0.25 if not math.isfinite(space.radius) else min(0.25, space.radius / 4)
        self.resolution = float(resolution)
        self._sagitta = 0.0 if not math.isfinite(space.radius) else self.resolution**2 / (8 * space.radius)
        e = np.asarray(world.edges, dtype=float)
        self._e0, self._e1 = e[:, 0].copy(), e[:, 1].copy()
        self._elo = np.minimum(self._e0, self._e1)
        self._ehi = np.maximum(self._e0, self._e1)
        self.checked = 0  # motions tested, for statistics

    # ------------------------------------------------------------------ states
    def clearance(self, xy: np.ndarray) -> np.ndarray:
        """Distance from each point (N, 2) to the nearest ring edge of the world (N,)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        n, m = xy.shape[0], self._e0.shape[0]
        out = np.empty(n)
        step = max(1, 200_000 // max(m, 1))  # bound the (n, m) temporary
        for s in range(0, n, step):
            p = xy[s : s + step]
            k = p.shape[0]
            d = point_segment_distances(np.repeat(p, m, 0), np.tile(self._e0, (k, 1)), np.tile(self._e1, (k, 1)))
            out[s : s + step] = d.reshape(k, m).min(axis=1)
        return out

    def states_valid(self, states: np.ndarray) -> np.ndarray:
        """(N,) True where the vehicle's disc at each state (x, y[, heading]) is in free space."""
        xy = np.asarray(states, dtype=float).reshape(len(states), -1)[:, :2]
        ok = self.world.contains(xy)
        if self.radius > 0 and ok.any():
            idx = np.flatnonzero(ok)
            ok[idx] = self.clearance(xy[idx]) >= self.radius
        return ok

    # ----------------------------------------------------------------- motions
    def pieces(self, steering: Steering) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Straight pieces (A (P, 2), B (P, 2), motion (P,)) that cover the motions."""
        if not math.isfinite(steering.radius) or not (steering.kinds != 0).any():
            # straight motions: each segment is exact (point robot, or straight words)
            a = steering.start[:, :2]
            b = steering.end()[:, :2]
            return a, b, np.arange(len(steering))
        poses, which = steering.interpolate(self.resolution)
        same = which[1:] == which[:-1]
        return poses[:-1][same, :2], poses[1:][same, :2], which[:-1][same]

    def motions_valid(self, steering: Steering) -> np.ndarray:
        """(K,) True where the whole motion keeps the vehicle in free space.

        The start states are assumed valid (they are tree nodes); end states are checked.
        """
        K = len(steering)
        self.checked += K
        if K == 0:
            return np.zeros(0, bool)
        a, b, which = self.pieces(steering)
        bad = np.zeros(K, bool)
        need = self.radius + self._sagitta
        if need == 0.0:
            from planning.visibility import visible_pairs

            # a piece whose box meets no edge's box crosses no edge: it stays in the free
            # face its (valid) start is in, so only the others go to the LoS kernel
            lo, hi = np.minimum(a, b), np.maximum(a, b)
            touch = (
                (self._ehi[None, :, 0] >= lo[:, None, 0]) & (self._elo[None, :, 0] <= hi[:, None, 0])
                & (self._ehi[None, :, 1] >= lo[:, None, 1]) & (self._elo[None, :, 1] <= hi[:, None, 1])
            ).any(axis=1)
            if touch.any():
                t = np.flatnonzero(touch)
                bad[which[t[~visible_pairs(self.world, a[t], b[t])]]] = True
            return ~bad
        # the end state must be inside (clearance alone cannot tell inside from outside)
        ends = b[np.r_[which[1:] != which[:-1], True]]
        bad[~self.world.contains(ends)] = True
        lo = np.minimum(a, b) - need
        hi = np.maximum(a, b) + need
        # edges near the whole batch, then piece-edge pairs whose boxes overlap
        near = np.flatnonzero(
            (self._ehi[:, 0] >= lo[:, 0].min()) & (self._elo[:, 0] <= hi[:, 0].max())
            & (self._ehi[:, 1] >= lo[:, 1].min()) & (self._elo[:, 1] <= hi[:, 1].max())
        )
        if near.size:
            elo, ehi = self._elo[near], self._ehi[near]
            overlap = (
                (ehi[None, :, 0] >= lo[:, None, 0]) & (elo[None, :, 0] <= hi[:, None, 0])
                & (ehi[None, :, 1] >= lo[:, None, 1]) & (elo[None, :, 1] <= hi[:, None, 1])
            )
            pi, ei = np.nonzero(overlap)
            if pi.size:
                e = near[ei]
                d = segment_distances(a[pi], b[pi], self._e0[e], self._e1[e])
                bad[which[pi[d < need]]] = True
        return ~bad

    def motion_clearance(self, steering: Steering) -> np.ndarray:
        """Smallest distance from each motion to the world's edges (K,), sampled."""
        poses, which = steering.interpolate(max(self.resolution, 0.5))
        c = self.clearance(poses[:, :2])
        out = np.full(len(steering), np.inf)
        np.minimum.at(out, which, c)
        return out
