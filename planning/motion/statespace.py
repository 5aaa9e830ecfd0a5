"""State spaces and their steering: point robot, Dubins car, Reeds-Shepp car.

Problem
    Given two poses ``a = (x, y, heading)`` and ``b``, find the shortest path from ``a`` to
    ``b`` for a vehicle with turning radius ``r`` that only drives forward (Dubins), that may
    also reverse (Reeds-Shepp), or for a point robot that drives straight lines (headings
    are then the direction of travel and ignored by the steering).

References
    The vehicle model of §5.3 of the dissertation (a car with curvature at most 1/r).
    Dubins (1957): the shortest forward path is one of the six words LSL, RSR, LSR, RSL,
    RLR, LRL. Reeds & Shepp (1990): the shortest path with reversing is one of 48 words;
    they are generated here from the formulas 8.1-8.11 of their paper (the CSC, CCC, CCCC,
    CCSC and CCSCC families) under time-flip, reflection and backwards symmetries, with the
    typo corrections that OMPL's ``ReedsSheppStateSpace`` also applies.

Representation
    A batch of K motions is a :class:`Steering`: the start poses, up to five segments per
    motion, each a kind (+1 left arc, 0 straight, -1 right arc) and a signed length in
    metres (negative = reversing). Everything is vectorised over K: one call steers a new
    state to all its near neighbours.

Complexity
    O(K) per :meth:`StateSpace.steer` (a constant number of closed forms per word);
    O(K + P) for interpolation into P poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi
_ZERO = 10 * np.finfo(float).eps

LEFT, STRAIGHT, RIGHT = 1, 0, -1


@dataclass(frozen=True)
class Steering:
    """K steering solutions. Lengths in metres; ``kinds`` and ``lengths`` are (K, S)."""

    start: np.ndarray  # (K, 3) start poses (for the point robot the heading is the travel direction)
    kinds: np.ndarray  # (K, S) int8: +1 left, 0 straight, -1 right
    lengths: np.ndarray  # (K, S) signed arc lengths, metres; unused segments have length 0
    radius: float  # turning radius in metres (inf for the point robot)

    @property
    def length(self) -> np.ndarray:
        """Total path length of each motion (K,)."""
        return np.abs(self.lengths).sum(axis=1)

    def __len__(self) -> int:
        return self.start.shape[0]

    def take(self, idx) -> "Steering":
        """The sub-batch of the motions at ``idx`` (an index array or a boolean mask)."""
        return Steering(self.start[idx], self.kinds[idx], self.lengths[idx], self.radius)

    def poses_at(self, s: np.ndarray, which: np.ndarray | None = None) -> np.ndarray:
        """Poses at arc lengths ``s`` (P,) along motions ``which`` (P,) (default: s[k] on motion k).

        ``s`` is clipped to [0, length]. Returns (P, 3) poses with headings in [-pi, pi).
        """
        s = np.asarray(s, dtype=float)
        if which is None:
            which = np.arange(s.shape[0])
        seg_abs = np.abs(self.lengths)[which]  # (P, S)
        cum = np.cumsum(seg_abs, axis=1)
        s = np.clip(s, 0.0, cum[:, -1])
        # start pose of every segment of every motion, computed once over the batch
        seg_start = self._segment_starts()[which]  # (P, S, 3)
        n_seg = seg_abs.shape[1]
        j = np.minimum((s[:, None] > cum).sum(axis=1), n_seg - 1)
        rows = np.arange(s.shape[0])
        offset = s - (cum[rows, j] - seg_abs[rows, j])
        sign = np.sign(self.lengths[which][rows, j])
        sign[sign == 0] = 1.0
        return _advance(seg_start[rows, j], self.kinds[which][rows, j], sign * offset, self.radius)

    def _segment_starts(self) -> np.ndarray:
        K, S = self.kinds.shape
        out = np.empty((K, S, 3))
        pose = self.start.astype(float).copy()
        for j in range(S):
            out[:, j] = pose
            pose = _advance(pose, self.kinds[:, j], self.lengths[:, j], self.radius)
        return out

    def end(self) -> np.ndarray:
        """End pose of each motion (K, 3), by integrating the segments."""
        pose = self.start.astype(float).copy()
        for j in range(self.kinds.shape[1]):
            pose = _advance(pose, self.kinds[:, j], self.lengths[:, j], self.radius)
        return pose

    def interpolate(self, resolution: float) -> tuple[np.ndarray, np.ndarray]:
        """Sample every motion at spacing <= ``resolution`` including both end poses.

        Returns ``(poses (P, 3), motion (P,))``: the samples of motion k are consecutive,
        in travel order, and start with its start pose. The last result is memoised, as the
        validity checker and the objective sample the same batch.
        """
        memo = self.__dict__.get("_memo")
        if memo is not None and memo[0] == resolution:
            return memo[1], memo[2]
        total = self.length
        n = np.maximum(np.ceil(total / resolution).astype(int), 1) + 1
        which = np.repeat(np.arange(len(self)), n)
        first = np.cumsum(n) - n
        frac = (np.arange(which.shape[0]) - first[which]) / (n[which] - 1)
        poses = self.poses_at(frac * total[which], which)
        object.__setattr__(self, "_memo", (resolution, poses, which))
        return poses, which

    def max_curvature(self) -> float:
        """The largest |curvature| used by any segment of non-zero length (0 for lines)."""
        used = (self.kinds != STRAIGHT) & (np.abs(self.lengths) > 0)
        return 1.0 / self.radius if used.any() else 0.0


def _advance(pose: np.ndarray, kind: np.ndarray, s: np.ndarray, radius: float) -> np.ndarray:
    """Drive each pose a signed arc length s (P,) along a segment of the given kind (P,)."""
    x, y, th = pose[:, 0], pose[:, 1], pose[:, 2]
    kind = np.asarray(kind)
    out = np.empty_like(pose, dtype=float)
    straight = kind == STRAIGHT
    out[:, 0] = x + s * np.cos(th)
    out[:, 1] = y + s * np.sin(th)
    out[:, 2] = th
    if np.isfinite(radius) and not straight.all():
        turn = ~straight
        sg = kind[turn].astype(float)
        th0 = th[turn]
        th1 = th0 + sg * s[turn] / radius
        out[turn, 0] = x[turn] + sg * radius * (np.sin(th1) - np.sin(th0))
        out[turn, 1] = y[turn] - sg * radius * (np.cos(th1) - np.cos(th0))
        out[turn, 2] = th1
    out[:, 2] = _wrap(out[:, 2])
    return out


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angle to [-pi, pi)."""
    return (a + math.pi) % TWO_PI - math.pi


def _mod2pi(a: np.ndarray) -> np.ndarray:
    """Angle to [0, 2 pi)."""
    return np.mod(a, TWO_PI)


def _as_batch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.atleast_2d(np.asarray(a, dtype=float))
    b = np.atleast_2d(np.asarray(b, dtype=float))
    a, b = np.broadcast_arrays(a, b)
    return a, b


class StateSpace:
    """SE(2) poses with a steering function. Subclasses implement :meth:`steer`.

    ``dimension`` is the dimension of the configuration space (for the RRT* constant);
    ``symmetric`` tells whether steer(a, b) and steer(b, a) have the same length;
    ``reverses`` whether motions may drive backwards.
    """

    kind = "abstract"
    dimension = 3
    symmetric = False
    #: steering length == Euclidean distance of the positions (a Euclidean index is exact)
    euclidean = False
    reverses = False
    radius = math.inf

    def steer(self, a: np.ndarray, b: np.ndarray) -> Steering:  # pragma: no cover - abstract
        raise NotImplementedError

    def distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Length of the shortest path from each a to each b (broadcast), (K,)."""
        return self.steer(a, b).length

    def truncate(self, steering: Steering, max_length: float) -> np.ndarray:
        """The pose at ``min(length, max_length)`` along each motion (K, 3)."""
        if (steering.length <= max_length).all():
            return steering.end()  # the cheap common case: whole motions
        return steering.poses_at(np.minimum(steering.length, max_length))


class PointSpace(StateSpace):
    """A holonomic point robot: straight segments; the heading is the travel direction."""

    kind = "point"
    dimension = 2
    symmetric = True
    euclidean = True

    def steer(self, a: np.ndarray, b: np.ndarray) -> Steering:
        a, b = _as_batch(a, b)
        d = b[:, :2] - a[:, :2]
        start = a.copy()
        start[:, 2] = np.arctan2(d[:, 1], d[:, 0])
        lengths = np.hypot(d[:, 0], d[:, 1])[:, None]
        return Steering(start, np.zeros((a.shape[0], 1), np.int8), lengths, math.inf)


class DubinsSpace(StateSpace):
    """A car that only drives forward with turning radius ``radius`` (six Dubins words)."""

    kind = "dubins"

    def __init__(self, radius: float):
        if not (radius > 0 and math.isfinite(radius)):
            raise ValueError(f"turning radius must be positive and finite, got {radius}")
        self.radius = float(radius)

    #: the six words as kinds of their three segments
    WORDS = ("LSL", "RSR", "LSR", "RSL", "RLR", "LRL")

    def word_lengths(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Normalised (t, p, q) of every word, (K, 6, 3); NaN where a word does not exist."""
        a, b = _as_batch(a, b)
        r = self.radius
        dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
        d = np.hypot(dx, dy) / r
        th = np.arctan2(dy, dx)
        al = _mod2pi(a[:, 2] - th)
        be = _mod2pi(b[:, 2] - th)
        sa, sb, ca, cb = np.sin(al), np.sin(be), np.cos(al), np.cos(be)
        # 1 - cos(al - be) without cancellation: near-equal poses put p^2 near 0, where
        # 2 - 2 cos(.) would leave an absolute error of ~1e-16 and an absolute tolerance a
        # nonexistent word (a lateral offset of 2e-10 m passed as a zero-length LSR)
        half = 4 * np.sin(0.5 * (al - be)) ** 2  # = 2 - 2 cos(al - be)
        cab = 1 - 0.5 * half
        out = np.empty((a.shape[0], 6, 3))
        eps = np.finfo(float).eps
        with np.errstate(invalid="ignore"):
            d2 = d * d
            # LSL, RSR: p^2 is the squared distance of the two turning circles, so both always
            # exist; a negative p^2 is round-off
            for w, sgn in ((0, 1.0), (1, -1.0)):
                p2 = d2 + half + 2 * sgn * d * (sa - sb)
                tmp = np.arctan2(sgn * (cb - ca), d + sgn * (sa - sb))
                out[:, w, 0] = _mod2pi(sgn * (-al + tmp))
                out[:, w, 1] = np.sqrt(np.maximum(p2, 0))
                out[:, w, 2] = _mod2pi(sgn * (be - tmp))
            # LSR, RSL: p^2 = squared circle distance - 4, negative when the circles overlap; the
            # tolerance is the round-off of its terms, so only a tangency lost to round-off passes
            for w, sgn in ((2, 1.0), (3, -1.0)):
                cross = 2 * sgn * d * (sa + sb)
                p2 = d2 - half + cross
                p = np.sqrt(np.maximum(p2, 0))
                if sgn > 0:
                    tmp = np.arctan2(-ca - cb, d + sa + sb) - np.arctan2(-2.0, p)
                    out[:, w, 0], out[:, w, 1], out[:, w, 2] = _mod2pi(-al + tmp), p, _mod2pi(-be + tmp)
                else:
                    tmp = np.arctan2(ca + cb, d - sa - sb) - np.arctan2(2.0, p)
                    out[:, w, 0], out[:, w, 1], out[:, w, 2] = _mod2pi(al - tmp), p, _mod2pi(be - tmp)
                out[p2 < -8 * eps * (d2 + half + np.abs(cross)), w] = np.nan
            # CCC: |cos p| <= 1, with the same round-off allowance at |cos p| = 1
            # RLR
            c = (6 - d2 + 2 * cab + 2 * d * (sa - sb)) / 8
            p = _mod2pi(TWO_PI - np.arccos(np.clip(c, -1, 1)))
            t = _mod2pi(al - np.arctan2(ca - cb, d - sa + sb) + p / 2)
            out[:, 4, 0], out[:, 4, 1], out[:, 4, 2] = t, p, _mod2pi(al - be - t + p)
            out[np.abs(c) > 1 + 8 * eps * (1 + d2), 4] = np.nan
            # LRL
            c = (6 - d2 + 2 * cab + 2 * d * (sb - sa)) / 8
            p = _mod2pi(TWO_PI - np.arccos(np.clip(c, -1, 1)))
            t = _mod2pi(-al - np.arctan2(ca - cb, d + sa - sb) + p / 2)
            out[:, 5, 0], out[:, 5, 1], out[:, 5, 2] = t, p, _mod2pi(be - al - t + p)
            out[np.abs(c) > 1 + 8 * eps * (1 + d2), 5] = np.nan
        return out

    _KINDS = np.array([[{"L": 1, "S": 0, "R": -1}[c] for c in w] for w in WORDS], np.int8)

    def steer(self, a: np.ndarray, b: np.ndarray) -> Steering:
        a, b = _as_batch(a, b)
        w = self.word_lengths(a, b)
        total = w.sum(axis=2)
        total[np.isnan(total)] = np.inf
        best = np.argmin(total, axis=1)
        rows = np.arange(a.shape[0])
        return Steering(a.copy(), self._KINDS[best], w[rows, best] * self.radius, self.radius)


# --- Reeds-Shepp -----------------------------------------------------------------------

def _rs_mod2pi(a):
    """Angle to (-pi, pi] as in the Reeds-Shepp formulas."""
    v = np.fmod(a, TWO_PI)
    v = np.where(v < -math.pi, v + TWO_PI, v)
    return np.where(v > math.pi, v - TWO_PI, v)


def _polar(x, y):
    return np.hypot(x, y), np.arctan2(y, x)


def _tau_omega(u, v, xi, eta, phi):
    delta = _rs_mod2pi(u - v)
    A = np.sin(u) - np.sin(delta)
    B = np.cos(u) - np.cos(delta) - 1.0
    t1 = np.arctan2(eta * A - xi * B, xi * A + eta * B)
    t2 = 2.0 * (np.cos(delta) - np.cos(v) - np.cos(u)) + 3.0
    tau = np.where(t2 < 0, _rs_mod2pi(t1 + math.pi), _rs_mod2pi(t1))
    return tau, _rs_mod2pi(tau - u + v - phi)


# Each primitive maps normalised (x, y, phi) arrays to (ok, segment lengths list).
def _LpSpLp(x, y, phi):  # formula 8.1
    u, t = _polar(x - np.sin(phi), y - 1 + np.cos(phi))
    v = _rs_mod2pi(phi - t)
    return (t >= -_ZERO) & (v >= -_ZERO), [t, u, v]


def _LpSpRp(x, y, phi):  # formula 8.2
    u1, t1 = _polar(x + np.sin(phi), y - 1 - np.cos(phi))
    u1 = u1 * u1
    ok = u1 >= 4
    u = np.sqrt(np.where(ok, u1 - 4, 0.0))
    t = _rs_mod2pi(t1 + np.arctan2(2.0, u))
    v = _rs_mod2pi(t - phi)
    return ok & (t >= -_ZERO) & (v >= -_ZERO), [t, u, v]


def _LpRmL(x, y, phi):  # formulas 8.3/8.4 (corrected)
    u1, theta = _polar(x - np.sin(phi), y - 1 + np.cos(phi))
    ok = u1 <= 4
    u = -2 * np.arcsin(np.clip(0.25 * u1, -1, 1))
    t = _rs_mod2pi(theta + 0.5 * u + math.pi)
    v = _rs_mod2pi(phi - t + u)
    return ok & (t >= -_ZERO) & (u <= _ZERO), [t, u, v]


def _LpRupLumRm(x, y, phi):  # formula 8.7
    xi, eta = x + np.sin(phi), y - 1 - np.cos(phi)
    rho = 0.25 * (2 + np.sqrt(xi * xi + eta * eta))
    ok = rho <= 1
    u = np.arccos(np.clip(rho, -1, 1))
    t, v = _tau_omega(u, -u, xi, eta, phi)
    return ok & (t >= -_ZERO) & (v <= _ZERO), [t, u, -u, v]


def _LpRumLumRp(x, y, phi):  # formula 8.8
    xi, eta = x + np.sin(phi), y - 1 - np.cos(phi)
    rho = (20 - xi * xi - eta * eta) / 16
    ok = (rho >= 0) & (rho <= 1)
    u = -np.arccos(np.clip(rho, -1, 1))
    ok &= u >= -0.5 * math.pi
    t, v = _tau_omega(u, u, xi, eta, phi)
    return ok & (t >= -_ZERO) & (v >= -_ZERO), [t, u, u, v]


def _LpRmSmLm(x, y, phi):  # formula 8.9
    rho, theta = _polar(x - np.sin(phi), y - 1 + np.cos(phi))
    ok = rho >= 2
    r = np.sqrt(np.where(ok, rho * rho - 4, 0.0))
    u = 2 - r
    t = _rs_mod2pi(theta + np.arctan2(r, -2.0))
    v = _rs_mod2pi(phi - 0.5 * math.pi - t)
    return ok & (t >= -_ZERO) & (u <= _ZERO) & (v <= _ZERO), [t, np.full_like(t, -0.5 * math.pi), u, v]


def _LpRmSmRm(x, y, phi):  # formula 8.10
    xi, eta = x + np.sin(phi), y - 1 - np.cos(phi)
    rho, theta = _polar(-eta, xi)
    ok = rho >= 2
    t = theta
    u = 2 - rho
    v = _rs_mod2pi(t + 0.5 * math.pi - phi)
    return ok & (t >= -_ZERO) & (u <= _ZERO) & (v <= _ZERO), [t, np.full_like(t, -0.5 * math.pi), u, v]


def _LpRmSLmRp(x, y, phi):  # formula 8.11 (corrected)
    xi, eta = x + np.sin(phi), y - 1 - np.cos(phi)
    rho, _ = _polar(xi, eta)
    ok = rho >= 2
    u = 4 - np.sqrt(np.where(ok, rho * rho - 4, 0.0))
    ok &= u <= _ZERO
    t = _rs_mod2pi(np.arctan2((4 - u) * xi - 2 * eta, -2 * xi + (u - 4) * eta))
    v = _rs_mod2pi(t - phi)
    half = np.full_like(t, -0.5 * math.pi)
    return ok & (t >= -_ZERO) & (v >= -_ZERO), [t, half, u, half, v]


#: (primitive, base word, also backwards?) — the five families of Reeds & Shepp
_RS_PRIMITIVES = (
    (_LpSpLp, "LSL", False), (_LpSpRp, "LSR", False),                  # CSC
    (_LpRmL, "LRL", True),                                             # CCC
    (_LpRupLumRm, "LRLR", False), (_LpRumLumRp, "LRLR", False),        # CCCC
    (_LpRmSmLm, "LRSL", True), (_LpRmSmRm, "LRSR", True),              # CCSC, CSCC
    (_LpRmSLmRp, "LRSLR", False),                                      # CCSCC
)
_CODE = {"L": LEFT, "S": STRAIGHT, "R": RIGHT}


def _rs_candidates(x, y, phi):
    """Yield (ok, kinds tuple, lengths list) for every Reeds-Shepp candidate word.

    Each primitive is evaluated once on all its symmetric variants stacked together.
    """
    K = x.shape[0]
    xb = x * np.cos(phi) + y * np.sin(phi)
    yb = x * np.sin(phi) - y * np.cos(phi)
    for prim, word, backwards in _RS_PRIMITIVES:
        combos = [(back, flip, refl) for back in ((False, True) if backwards else (False,))
                  for flip, refl in ((False, False), (True, False), (False, True), (True, True))]
        X, Y, P = [], [], []
        for back, flip, refl in combos:
            bx, by = (xb, yb) if back else (x, y)
            X.append(-bx if flip else bx)
            Y.append(-by if refl else by)
            P.append(-phi if flip != refl else phi)
        ok, segs = prim(np.concatenate(X), np.concatenate(Y), np.concatenate(P))
        for i, (back, flip, refl) in enumerate(combos):
            sl = slice(i * K, (i + 1) * K)
            kinds = [_CODE[c] * (-1 if refl else 1) for c in word]
            part = [(-sg[sl] if flip else sg[sl]) for sg in segs]
            if back:
                kinds, part = kinds[::-1], part[::-1]
            yield ok[sl], kinds, part


class ReedsSheppSpace(StateSpace):
    """A car that drives forward and backward with turning radius ``radius``."""

    kind = "reedsshepp"
    symmetric = True
    reverses = True

    def __init__(self, radius: float):
        if not (radius > 0 and math.isfinite(radius)):
            raise ValueError(f"turning radius must be positive and finite, got {radius}")
        self.radius = float(radius)

    def steer(self, a: np.ndarray, b: np.ndarray) -> Steering:
        a, b = _as_batch(a, b)
        r = self.radius
        dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
        c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
        x = (c * dx + s * dy) / r
        y = (-s * dx + c * dy) / r
        phi = b[:, 2] - a[:, 2]
        K = a.shape[0]
        with np.errstate(invalid="ignore"):
            cands = list(_rs_candidates(x, y, phi))
        totals = np.stack([np.where(ok, sum(np.abs(sg) for sg in segs), np.inf) for ok, _, segs in cands])
        win = np.argmin(totals, axis=0)  # first shortest candidate per pair
        kinds = np.zeros((K, 5), np.int8)
        lengths = np.zeros((K, 5))
        for c in np.unique(win):
            rows = np.flatnonzero(win == c)
            _, ks, segs = cands[c]
            n = len(ks)
            kinds[rows, :n] = ks
            lengths[rows, :n] = np.stack([sg[rows] for sg in segs], 1)
        return Steering(a.copy(), kinds, lengths * r, r)


def make_space(kind: str, turning_radius: float = 1.0) -> StateSpace:
    """The state space named ``kind``: ``point``, ``dubins`` or ``reedsshepp``."""
    if kind == "point":
        return PointSpace()
    if kind == "dubins":
        return DubinsSpace(turning_radius)
    if kind == "reedsshepp":
        return ReedsSheppSpace(turning_radius)
    raise ValueError(f"unknown vehicle kind {kind!r} (point, dubins or reedsshepp)")
