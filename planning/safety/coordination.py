"""Collision-free timing of bodies on fixed paths (dissertation §4.7.3 and §4.8, Algorithm 10).

Time is discrete, steps of Δt. Each path is sampled once per step at its body's speed, so a
body on a path either advances one sample (MOVE) or stays (STOP) per step; a body may also
be *absent* (not yet on the site, or gone), which collides with nothing.

The committed trajectories of one queue live in a :class:`Site`. Invariant: committed
trajectories never overlap, a body being taken to stay at its last committed pose until it
commits more. A new plan is made against the committed ones (bodies whose future is being
planned excepted), so committing it keeps the invariant; whoever plans first has the way,
and the others yield.

- :func:`coordinate` (§4.8): the bodies that start their next event at the same step are
  scheduled together by A* in their coordination space Γ = Π [0, N_i] (time as the cost,
  h = the most steps any body still needs, which is admissible); each A* move advances any
  subset of the bodies by one sample, and the other committed bodies are time-varying
  obstacles. Above ``max_nodes`` expansions the group falls back to one body at a time
  (prioritised coordination, in body order). O(2^m) successors per node for m bodies.
- :func:`velocity_tuning` (§4.7.3, Algorithm 10): a worker walks its path at its speed and
  STOPs while the next sample is taken by equipment in the path-time plane; when standing
  is not safe either (equipment coming at the worker) the worker's timing is searched in
  the path-time plane with stepping back allowed. O(N · G) for N samples and G steps.

Bodies keep ``margin`` apart: exactly when one of the two is a disc (a worker, a hook), by
their disc covers (:func:`planning.safety.bodies.cover`) when both are rectangles, so
footprints never overlap at any step.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np

from planning.safety import bodies as B
from planning.safety.bodies import Shape, cover

__all__ = ["Site", "Track", "coordinate", "velocity_tuning"]

ABSENT = -1


@dataclass
class Track:
    """One body's committed poses: ``poses[i]`` at step ``birth + i``; absent from ``death`` on."""

    body: str
    shape: Shape
    role: str  # "equipment" or "worker"
    activity: str
    birth: int | None = None
    poses: list = field(default_factory=list)
    death: int | None = None

    def present(self, step: int) -> bool:
        return self.birth is not None and self.birth <= step and (self.death is None or step < self.death)

    def pose(self, step: int) -> np.ndarray:
        return self.poses[min(step - self.birth, len(self.poses) - 1)]

    @property
    def end(self) -> int | None:
        """The last committed step."""
        return None if self.birth is None else self.birth + len(self.poses) - 1

    def array(self, steps: int) -> np.ndarray:
        """(steps, 3) poses over 0..steps-1, NaN where absent."""
        out = np.full((steps, 3), np.nan)
        if self.birth is None:
            return out
        stop = steps if self.death is None else min(steps, self.death)
        if stop > self.birth:
            idx = np.minimum(np.arange(self.birth, stop) - self.birth, len(self.poses) - 1)
            out[self.birth:stop] = np.asarray(self.poses)[idx]
        return out


class Site:
    """The committed trajectories of the bodies of one queue."""

    def __init__(self, margin: float = 0.1):
        self.margin = float(margin)
        self.tracks: dict[str, Track] = {}

    def add(self, track: Track) -> Track:
        self.tracks[track.body] = track
        return track

    def commit(self, body: str, t0: int, poses: list) -> None:
        """Poses (or None = absent) for steps t0, t0+1, ... replace the body's plan from t0."""
        tr = self.tracks[body]
        first = next((i for i, p in enumerate(poses) if p is not None), None)
        if first is None:
            return
        if tr.birth is None:
            tr.birth = t0 + first
            tr.poses = []
        else:
            del tr.poses[max(0, t0 + first - tr.birth):]
            if t0 + first - tr.birth > len(tr.poses):  # fill a gap with the pose held
                tr.poses.extend([tr.poses[-1]] * (t0 + first - tr.birth - len(tr.poses)))
        tr.poses.extend(np.asarray(p, float) for p in poses[first:])

    def leave(self, body: str, step: int) -> None:
        """The body leaves the site at ``step`` (absent from then on)."""
        tr = self.tracks[body]
        if tr.birth is None:
            tr.birth, tr.poses = step, []
        tr.death = step if tr.poses else tr.birth


def _overlap(a: Shape, pa: np.ndarray, b: Shape, pb: np.ndarray, margin: float) -> np.ndarray:
    """(Na, Nb) True where body a at pose pa[i] comes within ``margin`` of body b at pb[j].

    Exact when either body is a disc (point-to-footprint distance), by the disc covers of
    both rectangles otherwise (conservative).
    """
    if b.is_disc:
        return B.distances(a, pa, pb[:, :2]).T < b.length + margin
    if a.is_disc:
        return B.distances(b, pb, pa[:, :2]) < a.length + margin
    ca, ra = cover(a, pa)
    cb, rb = cover(b, pb)
    d = np.linalg.norm(ca[:, None, :, None, :] - cb[None, :, None, :, :], axis=-1)
    return (d < ra + rb + margin).any(axis=(2, 3))


class _Free:
    """Which samples of one body's path are clear of the committed bodies, per step (cached)."""

    def __init__(self, site: Site, t0: int, shape: Shape, path: np.ndarray, exclude: frozenset[str]):
        self.site, self.t0, self.exclude = site, t0, exclude
        self.shape, self.path = shape, np.asarray(path, float)
        self.others = [t for t in site.tracks.values() if t.body not in exclude]
        self.cache: dict[int, np.ndarray] = {}

    def __call__(self, g: int) -> np.ndarray:
        v = self.cache.get(g)
        if v is None:
            step = self.t0 + g
            v = np.ones(len(self.path), bool)
            for t in self.others:
                if t.present(step):
                    v &= ~_overlap(self.shape, self.path, t.shape, t.pose(step)[None], self.site.margin)[:, 0]
            self.cache[g] = v
        return v


def _static_after(site: Site, t0: int, exclude: frozenset[str]) -> int:
    """Steps after t0 from which the committed bodies stand still (so later steps are alike)."""
    ends = [t.death if t.death is not None else t.end for t in site.tracks.values()
            if t.body not in exclude and t.birth is not None]
    return max([0] + [e - t0 for e in ends if e is not None]) + 1


def _pair_conflicts(site: Site, a_shape: Shape, a: np.ndarray, b_shape: Shape, b: np.ndarray) -> np.ndarray:
    return _overlap(a_shape, np.asarray(a, float), b_shape, np.asarray(b, float), site.margin)


@dataclass(frozen=True)
class Request:
    """A body that wants to follow ``path`` (N+1, 3) from step t0; ``entering`` if not yet on site."""

    body: str
    path: np.ndarray
    entering: bool = False


def _astar(site: Site, t0: int, reqs: list[Request], max_nodes: int, max_steps: int,
           allow_back: bool = False) -> list[list[int]] | None:
    shapes = [site.tracks[r.body].shape for r in reqs]
    exclude = frozenset(r.body for r in reqs)
    free = [_Free(site, t0, s, r.path, exclude) for s, r in zip(shapes, reqs)]
    n = [len(r.path) - 1 for r in reqs]
    m = len(reqs)
    conf = {(i, j): _pair_conflicts(site, shapes[i], reqs[i].path, shapes[j], reqs[j].path)
            for i in range(m) for j in range(i + 1, m)}
    start = tuple(ABSENT if r.entering else 0 for r in reqs)
    goal = tuple(n)
    if any(c[n[i], n[j]] for (i, j), c in conf.items()):
        return None  # two bodies would end where they overlap: no joint schedule
    static = _static_after(site, t0, exclude)

    def h(k):
        return max(ni - ki for ni, ki in zip(n, k))

    def ok(k, g):
        g = min(g, static)
        for i, ki in enumerate(k):
            if ki >= 0 and not free[i](g)[ki]:
                return False
        for (i, j), c in conf.items():
            if k[i] >= 0 and k[j] >= 0 and c[k[i], k[j]]:
                return False
        return True

    steps = [1, 0, -1] if allow_back else [1, 0]
    combos = np.array(np.meshgrid(*[steps] * m, indexing="ij")).reshape(m, -1).T.tolist()
    heap = [(h(start), 0, start, 0)]
    parent: dict = {(start, 0): None}
    expanded = 0
    while heap:
        _, g, k, _ = heapq.heappop(heap)
        if k == goal:
            seq = [k]
            node = (k, min(g, static))
            while parent[node] is not None:
                pk, pg, _ = parent[node]
                node = (pk, pg)
                seq.append(pk)
            seq.reverse()
            return [[s[i] for s in seq] for i in range(m)]
        expanded += 1
        if expanded > max_nodes or g >= max_steps:
            if expanded > max_nodes:
                return None
            continue
        for d in combos:
            if g >= static and not any(d):
                continue  # nothing moves any more: waiting changes nothing
            nk = tuple(min(ki + di, ni) for ki, di, ni in zip(k, d, n))
            if nk == k and any(d):
                continue  # the same as waiting
            if allow_back and (any(ki < ABSENT for ki in nk) or any(k[i] == n[i] != nk[i] for i in range(m))):
                continue
            key = (nk, min(g + 1, static))
            if key in parent or not ok(nk, g + 1):
                continue
            parent[key] = (k, min(g, static), g)
            heapq.heappush(heap, (g + 1 + h(nk), g + 1, nk, -sum(nk)))
    return None


def _poses(req: Request, idx: list[int]) -> list:
    return [None if i == ABSENT else req.path[i] for i in idx]


def coordinate(site: Site, t0: int, reqs: list[Request], max_nodes: int = 20_000,
               max_steps: int = 2_000) -> dict[str, int | None]:
    """Schedule the requests from step t0 and commit them; the step each body finishes (or None).

    A body that cannot be scheduled (None) keeps its pose (or stays away); the caller
    retries later.
    """
    reqs = sorted(reqs, key=lambda r: r.body)
    plan = _astar(site, t0, reqs, max_nodes // 4, max_steps) if len(reqs) > 1 else None
    done: dict[str, int | None] = {}
    if plan is not None:
        for r, idx in zip(reqs, plan):
            end = idx.index(len(r.path) - 1)
            site.commit(r.body, t0, _poses(r, idx[: end + 1]))
            done[r.body] = t0 + end
        return done
    for r in reqs:  # one at a time, each against the ones already committed
        plan1 = _astar(site, t0, [r], max_nodes, max_steps)
        if plan1 is None:
            done[r.body] = None
            continue
        idx = plan1[0]
        site.commit(r.body, t0, _poses(r, idx))
        done[r.body] = t0 + len(idx) - 1
    return done


@dataclass(frozen=True)
class Walk:
    """A worker's timing on its path: arrival step, the steps spent stopped, the policy changes."""

    arrival: int | None
    stops: int
    policy: tuple[tuple[int, str], ...]  # (step, "MOVE" | "STOP" | "BACK" | "WAIT_OUTSIDE")


def velocity_tuning(site: Site, t0: int, body: str, path: np.ndarray, max_steps: int = 5_000) -> Walk:
    """Algorithm 10 for one worker entering at ``path[0]`` at step t0 (or as soon as it is clear)."""
    shape = site.tracks[body].shape
    free = _Free(site, t0, shape, path, frozenset([body]))
    n = len(path) - 1
    static = _static_after(site, t0, frozenset([body]))
    a = 0 if free(0)[0] else ABSENT  # step in at once when the start is clear
    idx = [a]
    g = 0
    while a != n and g < max_steps:
        f = free(min(g + 1, static))
        if a == ABSENT:
            a = 0 if f[0] else ABSENT
            if a == ABSENT and g >= static:
                return Walk(None, 0, ())  # the start stays taken
        elif f[a + 1]:
            a += 1  # MOVE: the way is clear
        elif f[a]:
            if g >= static:  # whatever blocks the way stands still from now on
                return Walk(None, 0, ())
            # STOP: equipment takes the next sample, the worker waits where it stands
        else:
            idx = None  # standing is not safe either: search the path-time plane
            break
        idx.append(a)
        g += 1
    if idx is None:
        # the search starts where the walk started: on path[0] at t0 when that was clear
        entering = not free(0)[0]
        plan = _astar(site, t0, [Request(body, path, entering=entering)], 200_000, max_steps, allow_back=True)
        if plan is None:
            return Walk(None, 0, ())
        idx = plan[0]
    if idx[-1] != n:
        return Walk(None, 0, ())
    site.commit(body, t0, [None if i == ABSENT else path[i] for i in idx])
    site.leave(body, t0 + len(idx))
    policy, last, stops = [], None, 0
    for s in range(1, len(idx)):
        d = idx[s] - idx[s - 1]
        act = ("WAIT_OUTSIDE" if idx[s] == ABSENT else "MOVE" if d > 0 else "STOP" if d == 0 else "BACK")
        stops += act == "STOP"
        if act != last:
            policy.append((t0 + s - 1, act))
            last = act
    return Walk(t0 + len(idx) - 1, stops, tuple(policy))
