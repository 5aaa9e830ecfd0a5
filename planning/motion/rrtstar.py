"""RRT* over a state space, a validity checker and an objective (Algorithm 11 with 12-13).

Problem
    Find a motion from a start pose to a goal region (a point with a tolerance, or a
    polygon such as a recovery goal region) that keeps the vehicle in free space and
    minimises an objective (a scalar, or a cost vector for the multi-objective method).

Reference
    Karaman & Frazzoli (2011), RRT*: sample, steer from the nearest node (truncated to
    ``step``), choose the best parent among the k nearest (k = e (1 + 1/d) log n), insert,
    rewire the neighbours through the new node, and propagate cost changes down the child
    lists. The dissertation's Algorithm 11 (§5.4) is this loop with ChooseParent (Alg. 12)
    and ReWire (Alg. 13) delegated to the objective (:mod:`planning.motion.objectives`), so
    the same tree code runs plain RRT*, the multi-objective method and the scalarised
    baselines. The planner never adds or compares costs itself (OMPL's
    ``OptimizationObjective`` interface: ``motion_cost``, ``combine_costs``,
    ``motion_cost_heuristic``, ...), nor asks what kind of space it steers in.

Label slots
    Each node carries ``objective.slots`` labels (one for a scalar objective), each with its
    own parent: slot w of every node is one tree over the shared nodes, and the nodes,
    steering, arc costs and collision checks are computed once for all slots. A node that
    is removed (Algorithm 14) takes with it every node whose branch in some slot passes
    through it.

Nearest and near queries
    Steering lengths (Dubins in particular) are not symmetric and are never shorter than
    the Euclidean distance, so a Euclidean index (scipy cKDTree, rebuilt when the tree has
    grown by half, with a linear buffer of the newest nodes) gives candidates and a lower
    bound; the exact steering lengths, in the direction the motion is driven, decide.

Complexity
    O(k) steering, cost and validity work per iteration plus O(k W) label work for W slots
    and O(log n) index queries (amortised); O(subtree) for cost propagation after a rewire.

The planner is pure: it takes a seeded ``numpy.random.Generator`` and a budget of
iterations or a caller-supplied stop condition (the caller owns the clock).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import shapely
from scipy.spatial import cKDTree

from planning.motion.objectives import Objective, pareto_front
from planning.motion.statespace import StateSpace, Steering
from planning.motion.validity import ValidityChecker

log = logging.getLogger(__name__)

__all__ = ["GoalRegion", "RRTStar", "Solution", "shortcut"]


# ----------------------------------------------------------------------- goal regions
@dataclass(frozen=True)
class GoalRegion:
    """A point with a tolerance (metres), or a shapely polygon; any heading is accepted."""

    center: tuple[float, float] | None = None
    tolerance: float = 0.0
    polygon: shapely.Polygon | None = None

    @classmethod
    def point(cls, x: float, y: float, tolerance: float = 1.0) -> "GoalRegion":
        if not (tolerance > 0 and math.isfinite(tolerance)):
            raise ValueError(f"goal tolerance must be positive, got {tolerance}")
        return cls(center=(float(x), float(y)), tolerance=float(tolerance))

    @classmethod
    def region(cls, polygon: shapely.Polygon) -> "GoalRegion":
        if polygon.is_empty or polygon.area <= 0:
            raise ValueError("goal polygon is empty")
        return cls(polygon=polygon)

    def contains(self, states: np.ndarray) -> np.ndarray:
        xy = np.asarray(states, float).reshape(len(states), -1)[:, :2]
        if self.polygon is not None:
            return shapely.intersects_xy(self.polygon, xy[:, 0], xy[:, 1])
        return np.hypot(xy[:, 0] - self.center[0], xy[:, 1] - self.center[1]) <= self.tolerance

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n states uniformly in the region (rejection inside the polygon's box), random headings."""
        if self.polygon is not None:
            x0, y0, x1, y1 = self.polygon.bounds
            out = np.empty((0, 2))
            while len(out) < n:
                p = rng.uniform((x0, y0), (x1, y1), (4 * n + 8, 2))
                out = np.vstack([out, p[shapely.intersects_xy(self.polygon, p[:, 0], p[:, 1])]])
            xy = out[:n]
        else:
            r = self.tolerance * np.sqrt(rng.random(n))
            a = rng.uniform(0, 2 * math.pi, n)
            xy = np.c_[self.center[0] + r * np.cos(a), self.center[1] + r * np.sin(a)]
        return np.c_[xy, rng.uniform(-math.pi, math.pi, n)]

    def representative(self) -> np.ndarray:
        """A point of the region (for heuristics and the visibility-graph reference)."""
        if self.polygon is not None:
            p = self.polygon.representative_point()
            return np.array([p.x, p.y])
        return np.array(self.center)


# ----------------------------------------------------------------------- spatial index
class _NodeIndex:
    """Euclidean index over node positions: a cKDTree plus a buffer of newer nodes."""

    def __init__(self):
        self._tree: cKDTree | None = None
        self._built = 0

    def maybe_rebuild(self, xy: np.ndarray, n: int) -> None:
        if n - self._built > max(64, self._built // 2):
            self._tree = cKDTree(xy[:n, :2])
            self._built = n

    def knn(self, xy: np.ndarray, n: int, p: np.ndarray, k: int) -> np.ndarray:
        """Indices of the (up to) k nodes nearest to p, nearest first."""
        idx = []
        dist = []
        if self._tree is not None and self._built:
            kk = min(k, self._built)
            d, i = self._tree.query(p, k=kk)
            idx.append(np.atleast_1d(i))
            dist.append(np.atleast_1d(d))
        if n > self._built:
            b = np.arange(self._built, n)
            d = np.hypot(xy[b, 0] - p[0], xy[b, 1] - p[1])
            idx.append(b)
            dist.append(d)
        i = np.concatenate(idx)
        d = np.concatenate(dist)
        if len(i) > k:
            sel = np.argpartition(d, k - 1)[:k]
            i, d = i[sel], d[sel]
        return i[np.argsort(d, kind="stable")]

    def ball(self, xy: np.ndarray, n: int, p: np.ndarray, r: float) -> np.ndarray:
        """Indices of the nodes within distance r of p."""
        out = []
        if self._tree is not None and self._built:
            out.append(np.asarray(self._tree.query_ball_point(p, r), dtype=np.int64))
        if n > self._built:
            b = np.arange(self._built, n)
            out.append(b[np.hypot(xy[b, 0] - p[0], xy[b, 1] - p[1]) <= r])
        return np.concatenate(out) if out else np.zeros(0, np.int64)


# ----------------------------------------------------------------------- results
@dataclass(frozen=True)
class Solution:
    """A planned path. ``poses`` are sampled at <= ``resolution``; ``cost`` is per component."""

    found: bool
    states: np.ndarray  # (n, 3) the path's waypoints (tree nodes, after shortcutting)
    poses: np.ndarray  # (P, 3) sampled poses
    length: float
    cost: np.ndarray  # (m,) path cost vector from Objective.path_cost
    names: tuple[str, ...]
    iterations: int
    nodes: int
    curvature: float = 0.0  # largest |curvature| used
    extra: dict = field(default_factory=dict)


# ----------------------------------------------------------------------- planner
class RRTStar:
    """RRT* (Algorithm 11 with Algorithms 12-13 in the objective).

    Parameters
    ----------
    space, validity, objective
        The state space (steering), validity checker and objective; the planner talks only
        to these.
    start : array (3,)
        Start pose; must be valid.
    goal : GoalRegion
    rng : numpy.random.Generator
    step : float, optional
        Largest steering length of one extension (default: 1/20 of the world's diagonal).
    goal_bias : float
        Probability of sampling in the goal region.
    sampler : callable, optional
        ``sampler(rng, n) -> (n, 3)`` states; default uniform in the world's bounds.
    reject : callable, optional
        ``reject(state) -> bool``: new nodes for which it is True are not inserted (used by
        the adversarial planner, Algorithm 14 lines 6-9).
    """

    def __init__(self, space: StateSpace, validity: ValidityChecker, objective: Objective,
                 start: np.ndarray, goal: GoalRegion, rng: np.random.Generator, *,
                 step: float | None = None, goal_bias: float = 0.05,
                 sampler: Callable[[np.random.Generator, int], np.ndarray] | None = None,
                 reject: Callable[[np.ndarray], bool] | None = None, capacity: int = 1024):
        self.space, self.validity, self.objective = space, validity, objective
        self.goal, self.rng = goal, rng
        x0, y0, x1, y1 = validity.world.bounds
        self.step = float(step) if step else math.hypot(x1 - x0, y1 - y0) / 20
        self.goal_bias = float(goal_bias)
        self._lo = np.array([x0, y0, -math.pi])
        self._hi = np.array([x1, y1, math.pi])
        self.sampler = sampler
        self.reject = reject
        d = space.dimension
        self.k_rrt = math.e * (1 + 1 / d)
        m, W = objective.m, objective.slots
        start = np.asarray(start, float).reshape(3)
        # W labels per node, each with its own parent (W = 1 but for the multi-objective
        # method): slot w of every node forms one tree over the shared nodes
        self.states = np.zeros((capacity, 3))
        self.parent = np.full((capacity, W), -1, np.int64)
        self.cost = np.zeros((capacity, W, m))
        self.arc = np.zeros((capacity, W, m))
        self.adjust = np.zeros((capacity, m))
        self.alive = np.zeros(capacity, bool)
        self.in_goal = np.zeros(capacity, bool)
        self.children: list[list[list[int]]] = [[[]] for _ in range(W)]
        self.states[0] = start
        self.cost[0] = objective.root_cost(space.steer(start, start))
        self.alive[0] = True
        self.in_goal[0] = bool(goal.contains(start[None])[0])
        self.n = 1
        self.iterations = 0
        self.rewires = 0
        self._index = _NodeIndex()
        #: adversaries' trees when grown by Algorithm 14 (for pictures)
        self.enemy_trees: list[RRTStar] = []

    @property
    def slots(self) -> int:
        return self.parent.shape[1]

    # -------------------------------------------------------------- tree storage
    def _grow(self) -> None:
        cap = 2 * self.states.shape[0]
        for name, fill in (("states", 0.0), ("cost", 0.0), ("arc", 0.0), ("adjust", 0.0), ("parent", -1),
                           ("alive", False), ("in_goal", False)):
            old = getattr(self, name)
            new = np.full((cap,) + old.shape[1:], fill, old.dtype)
            new[: self.n] = old[: self.n]
            setattr(self, name, new)

    def _insert(self, state, parents: np.ndarray, arcs: np.ndarray) -> int:
        """A new node with parent ``parents[w]`` and arc cost ``arcs[w]`` in slot w."""
        if self.n == self.states.shape[0]:
            self._grow()
        i = self.n
        slots = np.arange(self.slots)
        self.states[i] = state
        self.parent[i] = parents
        self.arc[i] = arcs
        self.cost[i] = self.objective.combine_costs(self.cost[parents, slots], arcs)
        self.alive[i] = True
        self.in_goal[i] = bool(self.goal.contains(state[None])[0])
        for w, kids in enumerate(self.children):
            kids.append([])
            kids[parents[w]].append(i)
        self.n += 1
        self._index.maybe_rebuild(self.states, self.n)
        return i

    def _propagate(self, node: int, w: int) -> None:
        """Recompute the labels of slot w's subtree below ``node`` after its label changed."""
        kids = self.children[w]
        frontier = np.asarray(kids[node], np.int64)
        comb = self.objective.combine_costs
        while frontier.size:
            self.cost[frontier, w] = (comb(self.cost[self.parent[frontier, w], w], self.arc[frontier, w])
                                      + self.adjust[frontier])
            frontier = np.fromiter((c for f in frontier for c in kids[f]), np.int64)

    def adjust_cost(self, node: int, delta: np.ndarray) -> None:
        """Add ``delta`` to a node's labels and propagate it (Algorithm 15, lines 9-16)."""
        self.adjust[node] += delta
        self.cost[node] += delta
        for w in range(self.slots):
            self._propagate(node, w)

    def remove_subtree(self, node: int) -> int:
        """Delete ``node`` and every node whose branch passes through it (Algorithm 14, Remove)."""
        if node == 0 or not self.alive[node]:
            return 0
        stack, count = [node], 0
        while stack:
            v = stack.pop()
            if not self.alive[v]:
                continue
            self.alive[v] = False
            count += 1
            for w, kids in enumerate(self.children):
                p = self.parent[v, w]
                if p >= 0 and self.alive[p]:
                    kids[p].remove(v)
                stack.extend(kids[v])
                kids[v] = []
        return count

    # ------------------------------------------------------------------ queries
    def _k(self) -> int:
        return int(math.ceil(self.k_rrt * math.log(self.n + 1)))

    def _candidates(self, p: np.ndarray, k: int) -> np.ndarray:
        idx = self._index.knn(self.states, self.n, p[:2], k)
        idx = idx[self.alive[idx]]
        if idx.size == 0:
            # every indexed neighbour was removed (Algorithm 14): the nearest live nodes
            # by a scan; the root always lives
            live = np.flatnonzero(self.alive[: self.n])
            d = np.hypot(self.states[live, 0] - p[0], self.states[live, 1] - p[1])
            idx = live[np.argsort(d, kind="stable")[:k]]
        return idx

    def nearest(self, x: np.ndarray) -> tuple[int, Steering]:
        """The node whose steering length *to* x is smallest, and that steering.

        The Euclidean distance is a lower bound of every steering length: the exact lengths
        of the 32 Euclidean-nearest nodes are computed, and, while some node further out
        could still be closer in steering length, up to 256 nearest in all (beyond that the
        answer is the best of those 256, a bounded-cost approximation).
        """
        if self.space.euclidean:
            cand = self._candidates(x, 1)
            st = self.space.steer(self.states[cand], x)
            return int(cand[0]), st
        cand = self._candidates(x, 32)
        st = self.space.steer(self.states[cand], x)
        j = int(np.argmin(st.length))
        best = float(st.length[j])
        far = np.hypot(*(self.states[cand[-1], :2] - x[:2]))
        if len(cand) == 32 and far < best:
            more = self._candidates(x, 256)
            more = more[np.hypot(*(self.states[more, :2] - x[:2]).T) < best]
            more = more[~np.isin(more, cand)]
            if more.size:
                st2 = self.space.steer(self.states[more], x)
                j2 = int(np.argmin(st2.length))
                if st2.length[j2] < best:
                    return int(more[j2]), st2.take([j2])
        return int(cand[j]), st.take([j])

    def near(self, x: np.ndarray) -> np.ndarray:
        """Euclidean candidates for the k nearest (twice k for the non-symmetric spaces)."""
        k = self._k()
        return self._candidates(x, k if self.space.euclidean else 2 * k)

    # -------------------------------------------------------------------- sample
    def sample(self) -> np.ndarray:
        if self.rng.random() < self.goal_bias:
            return self.goal.sample(self.rng, 1)[0]
        if self.sampler is not None:
            return self.sampler(self.rng, 1)[0]
        return self.rng.uniform(self._lo, self._hi)

    # ---------------------------------------------------------------- iteration
    def step_once(self) -> int | None:
        """One iteration of Algorithm 11 (lines 3-10). Returns the new node or None."""
        self.iterations += 1
        space, obj, val = self.space, self.objective, self.validity
        x_rand = self.sample()
        i_near, st = self.nearest(x_rand)
        if st.length[0] <= 1e-9:
            return None
        # the end of the (truncated) motion: its heading is the one the vehicle arrives with
        x_new = space.truncate(st, self.step)[0]
        if not val.states_valid(x_new[None])[0]:
            return None
        if self.reject is not None and self.reject(x_new):
            return None
        # ChooseParent (Alg. 12): near nodes, arcs into x_new
        cand = self.near(x_new)
        if i_near not in cand:
            cand = np.r_[i_near, cand]
        st_in = space.steer(self.states[cand], x_new)
        k = self._k()
        if len(cand) > k:
            keep = np.argsort(st_in.length, kind="stable")[:k]
            if not (cand[keep] == i_near).any():
                keep = np.r_[keep[:-1], np.flatnonzero(cand == i_near)[0]]
            cand, st_in = cand[keep], st_in.take(keep)
        arcs = obj.motion_cost(st_in)
        order = obj.parent_order(self.cost[cand], arcs, self._reference(x_new[None]))  # (K, W)
        # lazy collision checks in small chunks, each slot's best candidates first; a
        # motion is checked once for all slots
        valid = np.zeros(len(cand), np.int8)  # 0 unknown, 1 valid, -1 not
        parents = np.empty(self.slots, np.int64)
        for w in range(self.slots):
            pick = -1
            for s in range(0, len(cand), 4):
                chunk = order[s : s + 4, w]
                unknown = chunk[valid[chunk] == 0]
                if unknown.size:
                    valid[unknown] = np.where(val.motions_valid(st_in.take(unknown)), 1, -1)
                good = chunk[valid[chunk] == 1]
                if good.size:
                    pick = int(good[0])
                    break
            if pick < 0:
                return None  # no valid motion from any near node
            parents[w] = pick
        new = self._insert(x_new, cand[parents], arcs[parents])
        self._rewire(new, cand)
        return new

    def _reference(self, states: np.ndarray) -> np.ndarray | None:
        """Utopia points of labels at ``states`` (K, m): lower bounds from the obstacle-free motion from the root.

        None when the objective's decisions do not depend on it."""
        if not self.objective.uses_reference:
            return None
        lower = self.objective.motion_cost_heuristic(self.space.steer(self.states[0], states))
        return self.objective.combine_costs(self.cost[0, 0], lower)

    def _rewire(self, new: int, cand: np.ndarray) -> None:
        """ReWire (Alg. 13): neighbours whose label in a slot improves through ``new`` take it as parent there."""
        space, obj = self.space, self.objective
        others = cand[cand != 0]
        if others.size == 0:
            return
        x_new = self.states[new]
        st_out = space.steer(x_new, self.states[others])
        labels = self.cost[others]
        ref = self._reference(self.states[others])
        # lower bounds of the arcs rule most neighbours out before the costly arc costs
        maybe = np.flatnonzero(obj.rewire_mask(self.cost[new], obj.motion_cost_heuristic(st_out), labels, ref).any(axis=1))
        if maybe.size == 0:
            return
        others, st_out, labels = others[maybe], st_out.take(maybe), labels[maybe]
        ref = None if ref is None else ref[maybe]
        arcs = obj.motion_cost(st_out)
        mask = obj.rewire_mask(self.cost[new], arcs, labels, ref)  # (K, W)
        sel = np.flatnonzero(mask.any(axis=1))
        if sel.size == 0:
            return
        ok = self.validity.motions_valid(st_out.take(sel))
        for j in sel[ok]:
            v = int(others[j])
            for w in np.flatnonzero(mask[j]):
                if self._is_ancestor(v, new, w):
                    continue
                kids = self.children[w]
                kids[self.parent[v, w]].remove(v)
                self.parent[v, w] = new
                kids[new].append(v)
                self.arc[v, w] = arcs[j]
                self.cost[v, w] = obj.combine_costs(self.cost[new, w], arcs[j]) + self.adjust[v]
                self._propagate(v, w)
                self.rewires += 1

    def _is_ancestor(self, v: int, node: int, w: int) -> bool:
        while node >= 0:
            if node == v:
                return True
            node = self.parent[node, w]
        return False

    # -------------------------------------------------------------------- solve
    def solve(self, iterations: int | None = None, stop: Callable[[int], bool] | None = None) -> None:
        """Run until ``iterations`` more iterations are done or ``stop(iterations)`` is True."""
        if iterations is None and stop is None:
            raise ValueError("give an iteration budget or a stop condition")
        target = self.iterations + iterations if iterations is not None else None
        while True:
            if target is not None and self.iterations >= target:
                break
            if stop is not None and stop(self.iterations):
                break
            self.step_once()
        log.info("RRT*: %d iterations, %d nodes, %d rewires", self.iterations, self.n, self.rewires)

    def goal_nodes(self) -> np.ndarray:
        return np.flatnonzero(self.in_goal[: self.n] & self.alive[: self.n])

    def best_goal(self) -> tuple[int, int] | None:
        """The goal node and slot whose label is the solution (``Objective.select``)."""
        g = self.goal_nodes()
        if g.size == 0:
            return None
        j, w = self.objective.select(self.cost[g], self._reference(self.states[g]))
        return int(g[j]), int(w)

    def best_cost(self) -> np.ndarray:
        b = self.best_goal()
        return self.objective.infinite_cost() if b is None else self.cost[b].copy()

    def branch(self, node: int, slot: int = 0) -> np.ndarray:
        """States from the root to ``node`` in slot ``slot``'s tree (n, 3)."""
        chain = []
        while node >= 0:
            chain.append(node)
            node = self.parent[node, slot]
        return self.states[chain[::-1]].copy()

    def solution(self, shortcut_path: bool = True, resolution: float = 0.5) -> Solution:
        """The best path found so far (optionally shortcut), sampled at ``resolution``."""
        b = self.best_goal()
        if b is None:
            return self._no_solution()
        return self._solution_to(*b, shortcut_path, resolution)

    def front(self, shortcut_path: bool = True, resolution: float = 0.5, max_paths: int = 12,
              attempts: int = 40) -> tuple[Solution, ...]:
        """The non-dominated goal-reaching paths of the tree, shortest first.

        The (goal node, slot) labels that no other goal label dominates (at most
        ``max_paths`` of them, spread evenly along the front by their first component), each
        branch shortcut (``attempts`` random shortcuts each) and its cost vector recomputed over the whole path; the paths that
        another one then dominates, or that tie with a shorter one, are dropped. Empty if no
        path was found. O(F) shortcuts for F paths.
        """
        g = self.goal_nodes()
        if g.size == 0:
            return ()
        pairs = self.objective.front(self.cost[g])  # (F, 2): index into g, slot
        if len(pairs) > max_paths:
            pairs = pairs[np.argsort(self.cost[g[pairs[:, 0]], pairs[:, 1], 0], kind="stable")]
            pairs = pairs[np.unique(np.linspace(0, len(pairs) - 1, max_paths).round().astype(int))]
        sols = [self._solution_to(int(g[j]), int(w), shortcut_path, resolution, attempts) for j, w in pairs]
        costs = np.array([s.cost for s in sols])
        keep = np.flatnonzero(pareto_front(costs))
        keep = keep[np.lexsort(costs[keep].T[::-1])]
        out: list[Solution] = []
        for i in keep:
            if not any(np.allclose(sols[i].cost, o.cost, rtol=1e-9, atol=1e-9) for o in out):
                out.append(sols[i])
        return tuple(out)

    def _no_solution(self) -> Solution:
        return Solution(False, np.zeros((0, 3)), np.zeros((0, 3)), math.nan,
                        np.full(self.objective.m, np.nan), self.objective.names, self.iterations, self.n)

    def _solution_to(self, node: int, slot: int, shortcut_path: bool, resolution: float,
                     attempts: int = 150) -> Solution:
        states = self.branch(node, slot)
        ref = self._reference(states[-1:])
        if shortcut_path and len(states) > 2:
            # its own generator, so asking for a solution does not change later iterations
            states = shortcut(self.space, self.validity, self.objective, states,
                              np.random.default_rng(self.iterations), attempts=attempts,
                              reference=None if ref is None else ref[0])
        return make_solution(self.space, self.objective, states, resolution, self.iterations, self.n)


def make_solution(space: StateSpace, objective: Objective, states: np.ndarray, resolution: float,
                  iterations: int, nodes: int) -> Solution:
    """A :class:`Solution` for the path through ``states``."""
    if len(states) == 1:
        st = space.steer(states[0], states[0])
    else:
        st = space.steer(states[:-1], states[1:])
    poses, which = st.interpolate(resolution)
    # consecutive motions share their end/start pose: keep it once
    keep = np.r_[True, which[1:] == which[:-1]] if len(states) > 1 else np.ones(len(poses), bool)
    poses = poses[keep]
    return Solution(True, states, poses, float(st.length.sum()), objective.path_cost(st),
                    objective.names, iterations, nodes, st.max_curvature())


def shortcut(space: StateSpace, validity: ValidityChecker, objective: Objective, states: np.ndarray,
             rng: np.random.Generator, attempts: int = 150, reference: np.ndarray | None = None) -> np.ndarray:
    """Shorten a path by re-steering between its waypoints, keeping the motion constraints.

    Greedy pass: from each waypoint, the farthest later waypoint reachable by one valid
    steering motion replaces the waypoints between, if the path's cost vector is no worse
    (``objective.is_cost_better_than`` at the utopia point ``reference``, or equal). Then ``attempts`` random shortcuts between poses
    sampled along the path (headings taken from the path, so the new motions are feasible
    for the vehicle). O(n^2) steering for n waypoints, batched per waypoint.
    """
    def cost_of(s):
        return objective.path_cost(space.steer(s[:-1], s[1:]))

    best = cost_of(states)
    out = [states[0]]
    i = 0
    pts = states
    while i < len(pts) - 1:
        later = np.arange(i + 2, len(pts))
        jump = i + 1
        if later.size:
            st = space.steer(pts[i], pts[later])
            ok = validity.motions_valid(st)
            for j in later[ok][::-1]:
                trial = np.vstack([np.array(out), pts[j:]])
                c = cost_of(trial)
                if objective.is_cost_better_than(c, best, reference) or np.allclose(c, best):
                    best, jump = c, int(j)
                    break
        out.append(pts[jump])
        i = jump
    pts = np.array(out)
    # random shortcuts between interior poses
    for _ in range(attempts):
        if len(pts) < 2:
            break
        st = space.steer(pts[:-1], pts[1:])
        seg = st.length
        total = seg.sum()
        if total <= 0:
            break
        s = np.sort(rng.uniform(0, total, 2))
        cum = np.r_[0.0, np.cumsum(seg)]
        ia, ib = np.searchsorted(cum, s, side="right") - 1
        ia, ib = min(ia, len(seg) - 1), min(ib, len(seg) - 1)
        if ia == ib:
            continue
        pa = st.poses_at(np.array([s[0] - cum[ia]]), np.array([ia]))[0]
        pb = st.poses_at(np.array([s[1] - cum[ib]]), np.array([ib]))[0]
        # the pieces kept around the new link are re-steered too: check all three
        link = space.steer(np.array([pts[ia], pa, pb]), np.array([pa, pb, pts[ib + 1]]))
        if not validity.motions_valid(link).all():
            continue
        trial = np.vstack([pts[: ia + 1], pa, pb, pts[ib + 1 :]])
        c = cost_of(trial)
        if objective.is_cost_better_than(c, best, reference):
            best, pts = c, trial
    return pts
