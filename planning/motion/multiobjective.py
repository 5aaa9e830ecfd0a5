"""Multi-objective RRT* missions: observing units, avoiding adversaries, cooperating vehicles.

Problem (dissertation §5.3, Problems 1-3)
    1. Drive a vehicle from a start pose to a goal region minimising a cost vector: path
       length and, for each assigned unit, the visibility cost (the fraction of the path's
       length from which the unit is not in LoS within ``sight_range``), optionally the
       exposure to adversaries.
    2. The same while staying out of the firing range ``r_vis`` of adversaries that can move
       up to ``d_e`` from where they are (Algorithm 14, RRTStarAdversary).
    3. Two vehicles that each serve their units and are rewarded when they see each other
       (Algorithm 15, RRTStarCooperative).

Methods
    ``multi`` is the dissertation's method (Algorithms 11-13, eq. 5.2-5.11): the tree code of
    :class:`planning.motion.rrtstar.RRTStar` with an objective whose method is ``pareto``.
    ``weighted`` and ``tchebycheff`` are the scalarised baselines with the same components
    and the same tree code; ``rrtstar`` is plain RRT* on path length. Each reports the same
    path numbers (:class:`PathReport`).

Algorithm 14 here grows one point-robot RRT* per adversary, sampled inside its reach
``d_e``; a vehicle node is not inserted when an adversary node within ``r_vis`` sees it,
and vehicle nodes that a new adversary node sees within ``r_vis`` are removed with their
subtrees. Algorithm 15 alternates the two vehicles' expansions and, when both produced a
node, adds the reward (mutual LoS within ``sight_range``) or the penalty to both labels and
propagates it down the child lists.

Complexity
    O(n) times the RRT* iteration for n components (§5.10); Algorithm 14 adds one ball
    query and one batched LoS test per tree per iteration.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from planning.errors import BadParameter, TooLarge
from planning.motion.objectives import (Exposure, Length, Objective, ParetoObjective, PathLength,
                                        TchebycheffObjective, Visibility, WeightedObjective, pareto_front)
from planning.motion.rrtstar import GoalRegion, RRTStar, Solution
from planning.motion.statespace import PointSpace, StateSpace, make_space
from planning.motion.validity import ValidityChecker
from planning.world import World

log = logging.getLogger(__name__)

__all__ = [
    "Adversary",
    "PathPlan",
    "MAX_ITERATIONS",
    "PathReport",
    "METHODS",
    "make_objective",
    "report_path",
    "reported_front",
    "plan_path",
    "planned_paths",
    "plan_adversarial",
    "plan_cooperative",
]

METHODS = ("multi", "rrtstar", "weighted", "tchebycheff")


@dataclass(frozen=True)
class Adversary:
    """An enemy at (x, y) that can move up to ``reach`` (d_e) and fire up to ``range`` (r_vis)."""

    x: float
    y: float
    reach: float
    range: float


@dataclass(frozen=True)
class PathReport:
    """The numbers reported for a path, whatever method planned it.

    ``visibility_cost``: mean over the observed units of the fraction of the path's length
    from which the unit is not in LoS within the sight range (None without units).
    ``exposure``: metres of path from which an adversary's position is in LoS within its
    firing range (None without adversaries).
    """

    found: bool
    length: float
    visibility_cost: float | None
    exposure: float | None
    per_unit: tuple[float, ...] = ()


def make_objective(world: World, method: str, units: np.ndarray | None = None,
                   sight_range: float | None = None, adversaries: Sequence[Adversary] = (),
                   length_scale: float = 100.0, weights: Sequence[float] | None = None,
                   resolution: float = 0.5) -> Objective:
    """The objective of ``method``: length, one visibility component per unit, exposure.

    ``length_scale`` (metres, e.g. the start-goal distance) makes length comparable to the
    fractions in the scalarised methods; exposure is scaled by the same length.
    """
    if method not in METHODS:
        raise BadParameter("method", method, f"one of {', '.join(METHODS)}")
    if method == "rrtstar":
        return PathLength()
    comps = [Length(scale=length_scale)]
    for u in np.asarray(units if units is not None else np.zeros((0, 2)), float).reshape(-1, 2):
        comps.append(Visibility(world, u, sight_range))
    if adversaries:
        comps.append(Exposure(world, np.array([[a.x, a.y] for a in adversaries]),
                              np.array([a.range for a in adversaries]), scale=length_scale))
    rule = {"multi": ParetoObjective, "weighted": WeightedObjective, "tchebycheff": TchebycheffObjective}[method]
    return rule(comps, weights=weights, resolution=resolution)


def report_path(world: World, space: StateSpace, solution: Solution, units: np.ndarray | None = None,
                sight_range: float | None = None, adversaries: Sequence[Adversary] = ()) -> PathReport:
    """Length, visibility cost and exposure of a solution, measured the same for every method."""
    units = np.asarray(units if units is not None else np.zeros((0, 2)), float).reshape(-1, 2)
    if not solution.found:
        return PathReport(False, math.nan, None, None)
    comps = [Length()] + [Visibility(world, u, sight_range) for u in units]
    if adversaries:
        comps.append(Exposure(world, np.array([[a.x, a.y] for a in adversaries]),
                              np.array([a.range for a in adversaries])))
    obj = WeightedObjective(comps, resolution=0.25)
    s = solution.states
    st = space.steer(s[:-1], s[1:]) if len(s) > 1 else space.steer(s[0], s[0])
    c = obj.path_cost(st)
    per_unit = tuple(float(v) for v in c[1 : 1 + len(units)])
    vis = float(np.mean(per_unit)) if len(units) else None
    exp = float(c[-1]) if adversaries else None
    return PathReport(True, float(c[0]), vis, exp, per_unit)


def _risk_checker(world: World, enemies: list[tuple[Adversary, RRTStar]]) -> Callable[[np.ndarray], bool]:
    """Algorithm 14 lines 6-9: is a new vehicle state seen by some adversary node within r_vis?"""
    from planning.visibility import visible_pairs

    def reject(x: np.ndarray) -> bool:
        for adv, tree in enemies:
            near = tree._index.ball(tree.states, tree.n, x[:2], adv.range)
            near = near[tree.alive[near]]
            if near.size and visible_pairs(world, np.repeat(x[None, :2], near.size, 0), tree.states[near, :2]).any():
                return True
        return False

    return reject


def plan_adversarial(vehicle: RRTStar, adversaries: Sequence[Adversary], rng: np.random.Generator,
                     iterations: int | None = None, stop: Callable[[int], bool] | None = None) -> list[RRTStar]:
    """Algorithm 14 (RRTStarAdversary): grow the vehicle's tree against adversary trees.

    ``vehicle`` is a planner whose ``reject`` hook this sets. Returns the adversaries' trees.
    """
    from planning.visibility import visible_pairs

    if iterations is None and stop is None:
        raise ValueError("give an iteration budget or a stop condition")
    world = vehicle.validity.world
    point = PointSpace()
    enemies: list[tuple[Adversary, RRTStar]] = []
    for adv in adversaries:
        centre = np.array([adv.x, adv.y])

        def sampler(g, n, c=centre, d=adv.reach):
            r = d * np.sqrt(g.random(n))
            a = g.uniform(0, 2 * math.pi, n)
            return np.c_[c[0] + r * np.cos(a), c[1] + r * np.sin(a), np.zeros(n)]

        tree = RRTStar(point, ValidityChecker(world, point, 0.0), PathLength(), np.r_[centre, 0.0],
                       GoalRegion.point(adv.x, adv.y, max(adv.reach, 1e-3)), rng,
                       step=max(adv.reach / 5, 0.5), goal_bias=0.0, sampler=sampler)
        enemies.append((adv, tree))
    vehicle.reject = _risk_checker(world, enemies)
    removed = 0
    i = 0
    while (iterations is None or i < iterations) and (stop is None or not stop(i)):
        i += 1
        vehicle.step_once()
        for adv, tree in enemies:
            x_e = tree.step_once()
            if x_e is None:
                continue
            if math.hypot(tree.states[x_e, 0] - adv.x, tree.states[x_e, 1] - adv.y) > adv.reach:
                tree.remove_subtree(x_e)  # lines 15-16
                continue
            # lines 18-23: vehicle nodes this adversary node sees within range
            p = tree.states[x_e, :2]
            near = vehicle._index.ball(vehicle.states, vehicle.n, p, adv.range)
            near = near[vehicle.alive[near]]
            if near.size:
                seen = visible_pairs(world, np.repeat(p[None], near.size, 0), vehicle.states[near, :2])
                for v in near[seen]:
                    removed += vehicle.remove_subtree(int(v))
    log.info("RRTStarAdversary: %d iterations, %d vehicle nodes removed", i, removed)
    return [t for _, t in enemies]


def plan_cooperative(first: RRTStar, second: RRTStar, iterations: int, sight_range: float | None = None,
                     reward: np.ndarray | None = None, penalty: np.ndarray | None = None) -> int:
    """Algorithm 15 (RRTStarCooperative): expand both trees; reward mutual LoS, penalise its lack.

    ``reward`` (omega_k) and ``penalty`` (rho_k) are per-component vectors (default 10 % of
    each component's scale). Both planners must use objectives with the same components.
    Returns how many node pairs saw each other.
    """
    from planning.visibility import visible_pairs

    obj = first.objective
    reward = 0.1 * obj.scales if reward is None else np.asarray(reward, float)
    penalty = 0.1 * obj.scales if penalty is None else np.asarray(penalty, float)
    seen = 0
    world = first.validity.world
    for _ in range(iterations):
        a = first.step_once()
        b = second.step_once()
        if a is None or b is None:
            continue
        pa, pb = first.states[a, :2], second.states[b, :2]
        ok = visible_pairs(world, pa[None], pb[None], sight_range=sight_range)[0]
        delta = -reward if ok else penalty
        seen += int(ok)
        first.adjust_cost(a, delta)
        second.adjust_cost(b, delta)
    return seen


@dataclass(frozen=True)
class PathPlan:
    """What :func:`plan_path` returns.

    ``solution`` and ``report`` are the path (for ``multi``: the member of ``front`` closest
    to the front's utopia point, see :meth:`Objective.select`); ``front`` holds every
    path that no other dominates in its reported numbers (length, each unit's visibility
    cost, exposure: :func:`reported_front`) with its report when it was asked for
    (shortest first), otherwise it is empty; ``planner`` is the grown tree (for pictures and statistics).
    """

    solution: Solution
    report: PathReport
    planner: RRTStar
    front: tuple[tuple[Solution, PathReport], ...] = ()


#: the largest iteration budget :func:`plan_path` accepts unless ``max_iterations`` is raised
MAX_ITERATIONS = 200_000


def plan_path(world: World, start: np.ndarray, goal: GoalRegion, *, vehicle: str = "dubins",
              turning_radius: float = 3.0, radius: float = 0.0, method: str = "multi",
              units: np.ndarray | None = None, sight_range: float | None = None,
              adversaries: Sequence[Adversary] = (), iterations: int | None = None,
              stop: Callable[[int], bool] | None = None, seed: int = 0, step: float | None = None,
              shortcut: bool = True, resolution: float = 0.5, front: bool = False,
              max_iterations: int = MAX_ITERATIONS, max_front: int = 12,
              weights: Sequence[float] | None = None) -> PathPlan:
    """Plan one vehicle's path for a mission; the one call behind ``sightlink-gs plan-path``.

    With adversaries and the ``multi`` method this is Algorithm 14; otherwise Algorithm 11
    with the chosen method's objective. The caller validates start and goal. ``front``
    (``multi`` only) also returns the tree's Pareto front of paths (at most ``max_front``).
    ``weights``: the objective's weights (see :func:`make_objective`; the priorities alpha
    for ``multi``).
    A ``stop`` condition is the caller's clock and is checked every iteration; without it,
    ``iterations`` above ``max_iterations`` is refused before any work.

    Raises
    ------
    BadParameter
        ``method``, ``iterations``, ``seed``, ``max_front`` out of their domain.
    TooLarge
        ``iterations`` over ``max_iterations``.
    """
    if method not in METHODS:
        raise BadParameter("method", method, f"one of {', '.join(METHODS)}")
    if iterations is None and stop is None:
        raise BadParameter("iterations", None, "given when there is no stop condition")
    if iterations is not None:
        if not isinstance(iterations, (int, np.integer)) or iterations < 1:
            raise BadParameter("iterations", iterations, "a whole number >= 1")
        if iterations > max_iterations:
            raise TooLarge("iterations", iterations, max_iterations, parameter="max_iterations",
                           hint="or give a time budget")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise BadParameter("seed", seed, "a whole number >= 0")
    if front and method != "multi":
        raise BadParameter("front", front, "asked for with the multi method only")
    if max_front < 1:
        raise BadParameter("max_front", max_front, ">= 1")
    space = make_space(vehicle, turning_radius)
    validity = ValidityChecker(world, space, radius)
    start = np.asarray(start, float)
    scale = max(float(np.hypot(*(goal.representative() - start[:2]))), 1.0)
    objective = make_objective(world, method, units, sight_range, adversaries, length_scale=scale, weights=weights)
    rng = np.random.default_rng(seed)
    planner = RRTStar(space, validity, objective, start, goal, rng, step=step)
    if adversaries and method == "multi":
        planner.enemy_trees = plan_adversarial(planner, adversaries, rng, iterations=iterations, stop=stop)
    else:
        planner.solve(iterations=iterations, stop=stop)

    def report(sol: Solution) -> PathReport:
        return report_path(world, space, sol, units, sight_range, adversaries)

    best, paths = planned_paths(planner, shortcut=shortcut, resolution=resolution, max_front=max_front)
    if not paths:
        return PathPlan(best, report(best), planner, ())
    members = reported_front([(p, report(p)) for p in paths])
    chosen = objective.closest_to_utopia(np.array([p.cost for p, _ in members]))
    return PathPlan(members[chosen][0], members[chosen][1], planner, members if front else ())


def reported(r: PathReport) -> np.ndarray:
    """The objective vector a report states: length, each unit's visibility cost, exposure."""
    return np.array([r.length, *r.per_unit, *(() if r.exposure is None else (r.exposure,))])


def reported_front(members: Sequence[tuple[Solution, PathReport]]) -> tuple[tuple[Solution, PathReport], ...]:
    """The members that no other dominates in the numbers their reports state, exactly.

    The tree's front is non-dominated in the planner's cost vectors, sampled at the planning
    resolution; the reports sample finer, so a member can come out dominated there. Of
    members whose reported numbers are equal the first (shortest) is kept. Order is kept.
    """
    vec = np.array([reported(r) for _, r in members])
    keep = [i for i in np.flatnonzero(pareto_front(vec, eps=0.0))]
    out: list[int] = []
    for i in keep:
        if not any(np.array_equal(vec[i], vec[j]) for j in out):
            out.append(i)
    return tuple(members[i] for i in out)


def planned_paths(planner: RRTStar, shortcut: bool = True, resolution: float = 0.5,
                  max_front: int = 12) -> tuple[Solution, tuple[Solution, ...]]:
    """The planner's path and, for a vector objective, its Pareto front of paths.

    With a vector objective the path is the front's member closest to the front's utopia
    point (:meth:`Objective.closest_to_utopia`), chosen after shortcutting and exact
    re-evaluation; otherwise the best goal node's path, and no front.
    """
    objective = planner.objective
    if objective.slots == 1:
        return planner.solution(shortcut_path=shortcut, resolution=resolution), ()
    paths = planner.front(shortcut_path=shortcut, resolution=resolution, max_paths=max_front)
    if not paths:
        return planner.solution(shortcut_path=False, resolution=resolution), ()
    return paths[objective.closest_to_utopia(np.array([p.cost for p in paths]))], paths
