"""Cost objectives for RRT*: scalar and vector, additive and non-additive (§5.4-5.7).

Problem
    Each tree node carries a cost label L(x) = (l_1(x), ..., l_n(x)) (eq. 5.1 of the
    dissertation). A motion from x to y has an arc cost vector c(x, y). Additive components
    (length, time, exposure) accumulate, l(y) = l(x) + c(x, y) (eq. 5.8); non-additive ones
    (visibility of a unit, clearance) are computed in place for the motion and averaged with
    the parent's label: eq. 5.9's l(y) = (l(x) + c(x, y)) / 2 on request, by default the
    mean weighted by length (so a node's label is its branch's cost; see :class:`Objective`).

Definitions (the numbers every method reports)
    - length: metres driven (reversing counts as driving).
    - time: seconds at ``speed``, reversing ``reverse_factor`` times slower.
    - exposure: metres of the motion from which an adversary is in LoS within its firing range.
    - visibility cost of a unit: the fraction of the motion's length from which the unit is
      *not* in LoS within ``sight_range`` (0 = always seen, 1 = never seen).
    - clearance cost: ``scale / (scale + d)`` for the smallest distance d of the motion to
      the world's edges (1 when touching, towards 0 far from everything).

Interface (as OMPL's ``OptimizationObjective``: the planner never adds or compares costs)
    ``motion_cost`` (arc costs of a batch of motions), ``motion_cost_heuristic`` (cheap
    lower bounds of them), ``combine_costs`` (eq. 5.8/5.9), ``identity_cost``/``root_cost``,
    ``infinite_cost``, ``is_cost_better_than``, ``parent_order`` (ChooseParent: candidate
    parents best first), ``rewire_mask`` (which neighbours take the new node as parent),
    ``select`` (which goal node is the solution), ``front`` (the goal nodes no other
    dominates) and ``path_cost`` (a whole path's cost vector, from which the reported numbers
    come).

Methods (one class each: :class:`ParetoObjective`, :class:`WeightedObjective`,
:class:`TchebycheffObjective`)
    ``pareto``: the multi-objective method. Every node carries W labels (``slots``, 8 by
    default), one per weight vector that trades length against the other components
    (weights 0.05 ... 0.95 on length, the rest shared by alpha); each slot chooses its
    parent and rewires by its weighted sum, so each slot's label is the cost of one branch
    of a tree over the shared nodes, and every choice is on the Pareto front of the near
    nodes (eq. 5.2-5.4). The goal labels of all slots form the Pareto front of paths; its
    member closest to the utopia point (components scaled to [0, 1] over the front) is the
    default path, as eq. 5.5-5.7 pick a compromise. Why not the printed rules: eq. 5.7
    sums the ratios l_i / l*_i and c_i / c*_i separately, and the arc ratios (arcs of
    0.5-6 m into the same node) outweigh the ratios of the costs-to-come (a few per cent
    apart), so the parent is nearly always the nearest node; eq. 5.10-5.11 rewire only
    when every component improves, which almost never happens; and one label per node
    keeps one trade-off where an operator needs the front.
    ``weighted``: a weighted sum of the components divided by fixed scales.
    ``tchebycheff``: the largest weighted, scaled distance to the utopia point, the lower
    bound of each label at its state (length: the obstacle-free steering length from the
    root; the others: zero).
    With a single component all three are plain RRT* (Karaman & Frazzoli).

Complexity
    O(K n) for K candidates and n components, plus the LoS tests of the sampled motions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from planning.errors import BadParameter
from planning.motion.statespace import Steering
from planning.world import World

__all__ = [
    "SightTest",
    "Component",
    "Length",
    "Time",
    "Exposure",
    "Visibility",
    "Clearance",
    "Objective",
    "ParetoObjective",
    "WeightedObjective",
    "TchebycheffObjective",
    "PathLength",
    "pareto_front",
]

_EPS = 1e-9


@dataclass(frozen=True)
class Samples:
    """Poses sampled along a batch of motions, shared by every component."""

    poses: np.ndarray  # (P, 3)
    which: np.ndarray  # (P,) motion index of each pose
    weight: np.ndarray  # (P,) fraction of its motion's length each pose stands for (sums to 1 per motion)


def _samples(steering: Steering, resolution: float) -> Samples:
    poses, which = steering.interpolate(resolution)
    n = np.bincount(which, minlength=len(steering))
    first = np.cumsum(n) - n
    idx = np.arange(which.shape[0]) - first[which]
    # trapezoid weights: the end poses of a motion stand for half a piece each
    w = np.where((idx == 0) | (idx == n[which] - 1), 0.5, 1.0) / np.maximum(n[which] - 1, 1)
    w = np.where(n[which] == 1, 1.0, w)
    return Samples(poses, which, w)


def _per_motion(samples: Samples, values: np.ndarray, k: int) -> np.ndarray:
    return np.bincount(samples.which, weights=samples.weight * values, minlength=k)


class SightTest:
    """Who sees a source point within a range: the exact visibility polygon, built once.

    Testing many points against the source's visibility polygon (shapely, prepared) is one
    vectorised call, where a LoS query per batch would rebuild the source's angular fan
    every time. Points on the polygon's boundary count as seen (grazing LoS is visible).
    """

    def __init__(self, world: World, source, sight_range: float | None):
        from planning.visibility import visibility_polygon

        self.source = np.asarray(source, float).reshape(2)
        self.sight_range = sight_range
        self.polygon = visibility_polygon(world, self.source)
        shapely.prepare(self.polygon)

    def seen(self, xy: np.ndarray) -> np.ndarray:
        """(P,) True where the source is in LoS of a point (within range)."""
        ok = np.ones(len(xy), bool)
        if self.sight_range is not None:
            ok = np.hypot(xy[:, 0] - self.source[0], xy[:, 1] - self.source[1]) <= self.sight_range
        if ok.any():
            idx = np.flatnonzero(ok)
            ok[idx] = shapely.intersects_xy(self.polygon, xy[idx, 0], xy[idx, 1])
        return ok


class Component:
    """One objective l_i. ``local`` gives its arc cost c_i for each motion of a batch."""

    name = "component"
    additive = True
    needs_samples = False
    scale = 1.0  # a typical magnitude, for the scalarised methods and normalisation floors

    def local(self, steering: Steering, samples: Samples | None) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def bound(self, steering: Steering) -> np.ndarray:
        """A lower bound of ``local`` without sampling (every component here is >= 0)."""
        return np.zeros(len(steering))


class Length(Component):
    """Metres driven (additive)."""

    name = "length"

    def __init__(self, scale: float = 1.0):
        self.scale = float(scale)

    def local(self, steering, samples):
        return steering.length

    def bound(self, steering):
        return steering.length


class Time(Component):
    """Seconds at ``speed`` m/s; reversing is ``reverse_factor`` times slower (additive)."""

    name = "time"

    def __init__(self, speed: float = 1.0, reverse_factor: float = 2.0, scale: float = 1.0):
        self.speed, self.reverse_factor, self.scale = float(speed), float(reverse_factor), float(scale)

    def local(self, steering, samples):
        seg = steering.lengths
        return (np.where(seg < 0, -seg * self.reverse_factor, seg)).sum(axis=1) / self.speed

    def bound(self, steering):
        return self.local(steering, None)


class Exposure(Component):
    """Metres from which some adversary is in LoS within its firing range (additive)."""

    name = "exposure"
    needs_samples = True

    def __init__(self, world: World, adversaries: np.ndarray, ranges: np.ndarray, scale: float = 1.0):
        self.world = world
        self.adversaries = np.asarray(adversaries, float).reshape(-1, 2)
        self.ranges = np.broadcast_to(np.asarray(ranges, float), (len(self.adversaries),)).copy()
        self.scale = float(scale)
        self._tests = None

    def seen(self, xy: np.ndarray) -> np.ndarray:
        """(P,) True where a point is in LoS of some adversary within its range."""
        if self._tests is None:
            self._tests = [SightTest(self.world, a, r) for a, r in zip(self.adversaries, self.ranges)]
        out = np.zeros(len(xy), bool)
        for t in self._tests:
            out |= t.seen(xy)
        return out

    def local(self, steering, samples):
        frac = _per_motion(samples, self.seen(samples.poses[:, :2]).astype(float), len(steering))
        return frac * steering.length


class Visibility(Component):
    """Fraction of a motion's length from which ``unit`` is not in LoS within range (non-additive)."""

    name = "visibility"
    additive = False
    needs_samples = True

    def __init__(self, world: World, unit: np.ndarray, sight_range: float | None = None, scale: float = 1.0):
        self.world = world
        self.unit = np.asarray(unit, float).reshape(1, 2)
        self.sight_range = sight_range
        self.scale = float(scale)
        self._test = None

    def unseen(self, xy: np.ndarray) -> np.ndarray:
        """(P,) True where the unit is not in LoS (within range) of a point."""
        if self._test is None:
            self._test = SightTest(self.world, self.unit, self.sight_range)
        return ~self._test.seen(xy)

    def local(self, steering, samples):
        return _per_motion(samples, self.unseen(samples.poses[:, :2]).astype(float), len(steering))


class Clearance(Component):
    """``scale / (scale + d)`` for the motion's smallest distance d to the world (non-additive)."""

    name = "clearance"
    additive = False
    needs_samples = True

    def __init__(self, validity, scale: float = 5.0):
        self.validity = validity
        self.scale = float(scale)

    def local(self, steering, samples):
        c = self.validity.clearance(samples.poses[:, :2])
        dmin = np.full(len(steering), np.inf)
        np.minimum.at(dmin, samples.which, c)
        return self.scale / (self.scale + dmin)


def pareto_front(costs: np.ndarray, eps: float = _EPS) -> np.ndarray:
    """(K,) True for the rows of ``costs`` (K, n) that no other row dominates (eq. 5.2-5.4).

    Row j dominates row i when it is <= in every component and < in at least one (by more
    than ``eps``; 0 compares the numbers exactly); equal rows do not remove each other.
    """
    costs = np.asarray(costs, float)
    le = (costs[:, None, :] <= costs[None, :, :] + eps).all(axis=2)  # le[j, i]: j <= i everywhere
    lt = (costs[:, None, :] < costs[None, :, :] - eps).any(axis=2)
    dominated = (le & lt).any(axis=0)
    return ~dominated


class Objective:
    """A vector of components; each subclass is one rule to compare them (OMPL has one class
    per objective): :class:`ParetoObjective`, :class:`WeightedObjective`,
    :class:`TchebycheffObjective`. The planner talks only to this interface.

    Parameters
    ----------
    components : sequence of Component
    weights : array, optional
        Priority weights alpha_i (pareto) or scalarisation weights (the others); default
        equal weights summing to 1.
    resolution : float
        Sampling step along motions for the non-additive and exposure components.
    nonadditive : str
        How a non-additive label combines with its parent's: ``"length"`` (default) is the
        length-weighted mean over the path from the root, so a node's visibility label *is*
        the visibility cost of its branch; ``"eq59"`` is eq. 5.9's plain average of the
        parent's label and the arc value. Eq. 5.9 halves the weight of everything before the
        last motion at every step, so a goal node's label cannot tell a path that watched
        the unit early from one that never did; the length-weighted rule keeps eq. 5.9's
        parent/arc structure and fixes that. Needs a :class:`Length` component (otherwise
        eq. 5.9 is used).
    floors : array, optional
        Smallest normaliser of each component in eq. 5.7, so a zero utopia value (the root's
        zero length, a unit always in sight) cannot divide by zero; default each
        component's ``scale`` times 0.05.

    Every decision takes an optional ``reference``: the utopia point of the labels compared,
    (K, m) or (m,), a lower bound of any label at that state (the planner passes
    :meth:`motion_cost_heuristic` of the obstacle-free motion from the root). Only the
    Tchebycheff method uses it; the other rules are invariant to it.
    """

    #: the rule's name, as reports and the CLI say it
    method = ""
    #: whether decisions depend on the utopia point of the labels compared
    uses_reference = False

    def __init__(self, components, weights=None, resolution: float = 0.5, floors=None,
                 nonadditive: str = "length"):
        self.components = tuple(components)
        if not self.components:
            raise ValueError("an objective needs at least one component")
        self.m = len(self.components)
        self.names = tuple(c.name for c in self.components)
        self.additive = np.array([c.additive for c in self.components])
        self.scales = np.array([c.scale for c in self.components], float)
        w = np.full(self.m, 1.0 / self.m) if weights is None else np.asarray(weights, float)
        if w.shape != (self.m,) or (w < 0).any() or not np.isfinite(w).all() or w.sum() <= 0:
            raise ValueError(f"weights must be {self.m} non-negative numbers")
        self.weights = w / w.sum()
        self.resolution = float(resolution)
        self.floors = self.scales * 0.05 if floors is None else np.asarray(floors, float)
        self._needs_samples = any(c.needs_samples for c in self.components)
        if nonadditive not in ("length", "eq59"):
            raise ValueError(f"nonadditive must be 'length' or 'eq59', got {nonadditive!r}")
        lengths = [i for i, c in enumerate(self.components) if isinstance(c, Length)]
        self._len = lengths[0] if lengths and nonadditive == "length" else None
        self.length_index = lengths[0] if lengths else None
        #: (W, m) scalarisation weights, one row per label a tree node carries
        self.slot_weights = self.weights[None, :]

    @property
    def slots(self) -> int:
        """Labels per tree node (one tree per slot over the shared nodes)."""
        return len(self.slot_weights)

    # ----------------------------------------------------------- OMPL-style basics
    def identity_cost(self) -> np.ndarray:
        return np.zeros(self.m)

    def infinite_cost(self) -> np.ndarray:
        return np.full(self.m, np.inf)

    def motion_cost(self, steering: Steering) -> np.ndarray:
        """Arc costs c(x, y) of a batch of motions, (K, m)."""
        samples = _samples(steering, self.resolution) if self._needs_samples else None
        return np.stack([c.local(steering, samples) for c in self.components], axis=1)

    def motion_cost_heuristic(self, steering: Steering) -> np.ndarray:
        """Cheap lower bounds of :meth:`motion_cost`, (K, m): no sampling, no LoS tests."""
        return np.stack([c.bound(steering) for c in self.components], axis=1)

    def combine_costs(self, parent: np.ndarray, arc: np.ndarray) -> np.ndarray:
        """Label of a child from its parent's label and the arc cost (eq. 5.8, 5.9)."""
        if self._len is None or self.additive.all():
            return np.where(self.additive, parent + arc, 0.5 * (parent + arc))
        wp = parent[..., self._len : self._len + 1]
        wa = arc[..., self._len : self._len + 1]
        tot = wp + wa
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(tot > 0, (parent * wp + arc * wa) / np.where(tot > 0, tot, 1.0), arc)
        return np.where(self.additive, parent + arc, mean)

    def root_cost(self, steering_at_root: Steering) -> np.ndarray:
        """Label of the root: zero additive costs, in-place non-additive values at the start."""
        arc = self.motion_cost(steering_at_root)[0]
        return np.where(self.additive, 0.0, arc)

    def _slot_costs(self, costs: np.ndarray) -> np.ndarray:
        """Labels (..., W, m) or (..., m) as (..., W, m) scaled by the components' scales."""
        costs = np.asarray(costs, float)
        if costs.shape[-2:] != (self.slots, self.m):
            costs = costs[..., None, :]
        return costs / self.scales

    def scalarise(self, costs: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
        """Each slot's scalar order of labels ``costs`` (..., W, m) or (..., m): (..., W)."""
        raise NotImplementedError

    def is_cost_better_than(self, a: np.ndarray, b: np.ndarray, reference: np.ndarray | None = None) -> bool:
        """Path cost a (m,) better than b: a smaller scalarisation."""
        return bool(self.scalarise(a, reference)[0] < self.scalarise(b, reference)[0] - _EPS)

    # ------------------------------------------------------------- tree decisions
    def parent_order(self, labels: np.ndarray, arcs: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
        """Candidate parents of a new node in each slot's order of preference, (K, W).

        ``labels`` (K, W, m) are the candidates' labels, ``arcs`` (K, m) the arc costs to
        the new node, ``reference`` (1, m) the new node's utopia point. Each slot ranks the
        label the new node would get through each candidate by its scalarisation; the
        planner takes the first candidate whose motion is valid. Every slot's weights are
        positive, so its choice is on the Pareto front of the valid candidates (eq. 5.2-5.4).
        """
        new = self.combine_costs(labels, arcs[:, None, :])
        return np.argsort(self.scalarise(new, reference), axis=0, kind="stable")

    def rewire_mask(self, new_label: np.ndarray, arcs: np.ndarray, labels: np.ndarray,
                    reference: np.ndarray | None = None) -> np.ndarray:
        """(K, W) True where a neighbour should take the new node as its parent in a slot.

        ``new_label`` (W, m) is the new node's, ``arcs`` (K, m) from the new node to the
        neighbours, ``labels`` (K, W) the neighbours' current labels, ``reference`` (K, m)
        their utopia points: the slot's scalarised label improves. Lower bounds as ``arcs``
        give a superset (the planner's screen).
        """
        cand = self.combine_costs(new_label[None, :, :], arcs[:, None, :])
        return self.scalarise(cand, reference) < self.scalarise(labels, reference) - _EPS

    def front(self, labels: np.ndarray) -> np.ndarray:
        """(F, 2) (row, slot) of the goal labels (G, W, m) the solution is chosen among: for a
        scalar rule, the best one."""
        return np.array([self.select(labels)])

    def select(self, labels: np.ndarray, reference: np.ndarray | None = None) -> tuple[int, int]:
        """(row, slot) of the label (G, W, m) that is the solution: the smallest scalarisation."""
        labels = np.asarray(labels, float)
        if labels.ndim == 2:
            labels = labels[:, None, :]
        score = self.scalarise(labels, reference)
        j, w = np.unravel_index(int(np.argmin(score)), score.shape)
        return int(j), int(w)

    def utopia_distance(self, costs: np.ndarray) -> np.ndarray:
        """(F,) alpha-weighted distance of costs (F, m) to their utopia point, each component scaled to [0, 1]."""
        lo, hi = costs.min(axis=0), costs.max(axis=0)
        span = np.where(hi - lo > _EPS, hi - lo, 1.0)
        return np.sqrt((self.weights * ((costs - lo) / span) ** 2).sum(axis=1))

    def closest_to_utopia(self, costs: np.ndarray) -> int:
        """Index of the front member (costs (F, m)) the front calls its compromise.

        The smallest :meth:`utopia_distance`; a tie (two extremes of a two-path front are
        always tied) goes to the smaller eq. 5.7 ratio sum_i alpha_i c_i / c*_i.
        """
        d = self.utopia_distance(costs)
        ratio = (self.weights * costs / np.maximum(costs.min(axis=0), self.floors)).sum(axis=1)
        return int(np.lexsort((ratio, np.round(d, 9)))[0])

    # ------------------------------------------------------------------- paths
    def path_cost(self, steering: Steering) -> np.ndarray:
        """Cost vector of the path made of the motions of ``steering`` in order, (m,).

        Additive components are summed; non-additive ones are the length-weighted mean of
        their arc values, so a path's visibility cost is the fraction of its length from
        which the unit is not seen.
        """
        arcs = self.motion_cost(steering)
        length = steering.length
        total = length.sum()
        mean = (arcs * length[:, None]).sum(axis=0) / total if total > 0 else arcs.mean(axis=0)
        return np.where(self.additive, arcs.sum(axis=0), mean)


class WeightedObjective(Objective):
    """A weighted sum of the components divided by their scales, sum_i w_i c_i / s_i."""

    method = "weighted"

    def scalarise(self, costs, reference=None):
        return (self.slot_weights * self._slot_costs(costs)).sum(axis=-1)


class TchebycheffObjective(Objective):
    """The augmented Tchebycheff scalarisation: the largest weighted, scaled distance to the
    utopia point ``reference`` (..., m) plus 0.05 times their sum.

    The sum breaks the ties of the largest term, without which a tree whose labels are all
    led by one component ignores the others. A zero utopia is wrong for length, which is
    never below the distance to the state: every label's largest term would be its length,
    and the method would be plain RRT*.
    """

    method = "tchebycheff"
    uses_reference = True

    def scalarise(self, costs, reference=None):
        z = self._slot_costs(costs)
        if reference is not None:
            z = z - (np.asarray(reference, float) / self.scales)[..., None, :]
        t = self.slot_weights * np.abs(z)
        return t.max(axis=-1) + 0.05 * t.sum(axis=-1)


class ParetoObjective(WeightedObjective):
    """The multi-objective method (eq. 5.2-5.11, see the module notes): W slots of weighted
    sums that trade length against the rest; costs compare by dominance, and the solution is
    the member of the goal labels' Pareto front closest to its utopia point.

    With one component it is plain RRT* (one slot, the weighted rule).
    """

    method = "pareto"

    def __init__(self, components, weights=None, resolution: float = 0.5, floors=None,
                 nonadditive: str = "length", slots: int = 8):
        super().__init__(components, weights, resolution, floors, nonadditive)
        if slots < 1:
            raise BadParameter("slots", slots, ">= 1")
        # a vector rule only when there is a vector
        self._vector = self.m > 1
        if self._vector:
            self.slot_weights = self._slot_weights(slots)

    def _slot_weights(self, slots: int) -> np.ndarray:
        """(W, m) scalarisation weights of the slots: length against the rest, spread evenly.

        Slot w weighs length by lambda_w (evenly from 0.05 to 0.95) and shares 1 - lambda_w
        among the other components in proportion to alpha. Without a length component, one
        slot with alpha.
        """
        li = self.length_index
        if li is None or slots == 1:
            return self.weights[None, :]
        rest = self.weights.copy()
        rest[li] = 0.0
        rest = rest / rest.sum() if rest.sum() > 0 else np.where(np.arange(self.m) == li, 0.0, 1.0 / (self.m - 1))
        lam = np.linspace(0.05, 0.95, slots)
        out = (1 - lam)[:, None] * rest[None, :]
        out[:, li] = lam
        return out

    def is_cost_better_than(self, a, b, reference=None):
        """Path cost a (m,) better than b: it dominates b."""
        if not self._vector:
            return super().is_cost_better_than(a, b, reference)
        return bool((a <= b + _EPS).all() and (a < b - _EPS).any())

    def front(self, labels):
        """(F, 2) (row, slot) of the labels (G, W, m) that no other dominates."""
        if not self._vector:
            return super().front(labels)
        G, W, m = labels.shape
        f = np.flatnonzero(pareto_front(labels.reshape(G * W, m)))
        return np.c_[f // W, f % W]

    def select(self, labels, reference=None):
        """The member of the front closest to its utopia point (:meth:`closest_to_utopia`)."""
        if not self._vector:
            return super().select(labels, reference)
        labels = np.asarray(labels, float)
        if labels.ndim == 2:
            labels = labels[:, None, :]
        pairs = self.front(labels)
        lab = labels[pairs[:, 0], pairs[:, 1]]
        return tuple(int(v) for v in pairs[self.closest_to_utopia(lab)])


class PathLength(WeightedObjective):
    """Plain RRT*: path length only (the single-objective baseline)."""

    def __init__(self):
        super().__init__([Length()])
