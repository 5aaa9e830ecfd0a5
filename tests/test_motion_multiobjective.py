"""Multi-objective RRT* (Alg. 11-15): the Pareto rules by hand, and missions on real worlds."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from planning.motion.multiobjective import Adversary, make_objective, plan_cooperative, plan_path
from planning.motion.objectives import (Length, ParetoObjective, TchebycheffObjective, Visibility, WeightedObjective,
                                        pareto_front)
from planning.motion.rrtstar import GoalRegion, RRTStar
from planning.motion.statespace import make_space
from planning.motion.validity import ValidityChecker
from planning.visibility import visible
from planning.loaders import load_world


def test_pareto_front_matches_brute_force():
    rng = np.random.default_rng(0)
    for _ in range(30):
        c = rng.integers(0, 4, (12, 3)).astype(float)  # many ties
        want = []
        for i in range(len(c)):
            dominated = any((c[j] <= c[i]).all() and (c[j] < c[i]).any() for j in range(len(c)) if j != i)
            want.append(not dominated)
        np.testing.assert_array_equal(pareto_front(c), want)


def _objective(method="pareto"):
    world = load_world("field")
    rule = {"pareto": ParetoObjective, "weighted": WeightedObjective, "tchebycheff": TchebycheffObjective}[method]
    return rule([Length(), Visibility(world, (50, 85), 50)], floors=[1e-6, 1e-6])


def test_choose_parent_and_rewire_agree_with_brute_force():
    """Every slot picks the candidate whose new label it scalarises lowest; that one is non-dominated."""
    obj = _objective()
    assert obj.slots == 8 and np.allclose(obj.slot_weights.sum(axis=1), 1) and (obj.slot_weights > 0).all()
    rng = np.random.default_rng(3)
    for _ in range(20):
        K = 9
        labels = np.c_[rng.uniform(5, 50, (K, obj.slots)).ravel(), rng.random(K * obj.slots)].reshape(K, obj.slots, 2)
        arcs = np.c_[rng.uniform(0.5, 6, K), rng.random(K)]
        order = obj.parent_order(labels, arcs)
        for w in range(obj.slots):
            new = obj.combine_costs(labels[:, w], arcs)
            score = [obj.slot_weights[w] @ (c / obj.scales) for c in new]
            assert order[0, w] == int(np.argmin(score))
            assert pareto_front(new)[order[0, w]]
        new_label = labels[0]
        mask = obj.rewire_mask(new_label, arcs, labels)
        for k, w in itertools.product(range(K), range(obj.slots)):
            via = obj.combine_costs(new_label[w], arcs[k])
            want = obj.slot_weights[w] @ (via / obj.scales) < obj.slot_weights[w] @ (labels[k, w] / obj.scales) - 1e-9
            assert mask[k, w] == want


def test_select_is_the_utopia_closest_member_of_the_front():
    obj = _objective()
    labels = np.array([[[100.0, 0.1]], [[80.0, 0.5]], [[90.0, 0.2]], [[95.0, 0.3]]])  # the last is dominated
    np.testing.assert_array_equal(obj.front(labels), [[0, 0], [1, 0], [2, 0]])
    # scaled to [0, 1] over the front: (1, 0), (0, 1), (0.5, 0.25)
    assert obj.select(labels) == (2, 0)


def test_scalarisations_by_hand():
    w = _objective("weighted")
    t = _objective("tchebycheff")
    c = np.array([[100.0, 0.2], [50.0, 0.9]])
    np.testing.assert_allclose(w.scalarise(c)[:, 0], [0.5 * 100 + 0.5 * 0.2, 0.5 * 50 + 0.5 * 0.9])
    # augmented Tchebycheff: the largest term plus 0.05 times their sum
    np.testing.assert_allclose(t.scalarise(c)[:, 0], [50 + 0.05 * 50.1, 25 + 0.05 * 25.45])
    # the utopia point moves the length term: 100 m where 90 m is the least possible
    np.testing.assert_allclose(t.scalarise(c[:1], np.array([[90.0, 0.0]]))[:, 0], [5 + 0.05 * 5.1])


def test_labels_are_branch_costs():
    """With the length-weighted rule a node's visibility label is its branch's visibility cost."""
    world = load_world("field")
    space = make_space("dubins", 3.0)
    obj = make_objective(world, "multi", np.array([[50.0, 85.0]]), 50.0, length_scale=80)
    p = RRTStar(space, ValidityChecker(world, space, 0.0), obj, np.array([10.0, 10.0, 0.0]),
                GoalRegion.point(90, 10, 4), np.random.default_rng(1))
    p.solve(iterations=150)
    for v, w in zip(np.random.default_rng(0).choice(np.arange(1, p.n), 10, replace=False), range(0, 80, 3)):
        s = p.branch(int(v), w % p.slots)
        c = obj.path_cost(space.steer(s[:-1], s[1:]))
        np.testing.assert_allclose(p.cost[v, w % p.slots], c, rtol=1e-9, atol=1e-9)


SINGLE_UNIT = dict(start=np.array([10.0, 10.0, 0.0]), goal=GoalRegion.point(90, 10, 4),
                   units=np.array([[50.0, 85.0]]), sight_range=50.0)


@pytest.mark.slow
def test_multi_objective_sees_the_unit_more_than_plain_rrtstar():
    world = load_world("field")
    vis = {"multi": [], "rrtstar": []}
    for method, seed in itertools.product(vis, range(3)):
        res = plan_path(world, SINGLE_UNIT["start"], SINGLE_UNIT["goal"], vehicle="dubins",
                        turning_radius=3.0, method=method, units=SINGLE_UNIT["units"],
                        sight_range=50.0, iterations=400, seed=seed)
        sol, rep = res.solution, res.report
        assert rep.found
        assert world.contains(sol.poses[:, :2]).all()
        vis[method].append(rep.visibility_cost)
    assert np.mean(vis["multi"]) < np.mean(vis["rrtstar"]) - 0.2


@pytest.mark.parametrize("method", ["weighted", "tchebycheff"])
def test_scalarised_baselines_run_in_the_same_tree_code(method):
    world = load_world("field")
    res = plan_path(world, SINGLE_UNIT["start"], SINGLE_UNIT["goal"], vehicle="point",
                    method=method, units=SINGLE_UNIT["units"], sight_range=50.0, iterations=300, seed=0)
    sol, rep, planner = res.solution, res.report, res.planner
    assert type(planner) is RRTStar and planner.objective.method == method
    assert rep.found and 0.0 <= rep.visibility_cost <= 1.0
    assert SINGLE_UNIT["goal"].contains(sol.poses[-1:])[0]


@pytest.mark.slow
def test_adversary_trees_keep_the_vehicle_out_of_sight():
    world = load_world("field")
    adv = [Adversary(50.0, 15.0, 6.0, 14.0)]
    start, goal = np.array([10.0, 10.0, 0.0]), GoalRegion.point(90, 10, 4)
    res = plan_path(world, start, goal, vehicle="dubins", method="multi", adversaries=adv, iterations=700, seed=1)
    rep, planner = res.report, res.planner
    plain = plan_path(world, start, goal, vehicle="dubins", method="rrtstar", adversaries=adv,
                      iterations=700, seed=1).report
    assert rep.found and plain.found
    assert rep.exposure < plain.exposure
    # no live vehicle node is within range of, and seen by, the adversary's start
    alive = planner.states[: planner.n][planner.alive[: planner.n]]
    close = np.hypot(alive[:, 0] - 50, alive[:, 1] - 15) <= 14.0
    seen = visible(world, alive[close, :2], np.array([[50.0, 15.0]]))[:, 0]
    assert close.sum() == 0 or not seen.any()


def test_cooperative_rewards_propagate_down_the_tree():
    world = load_world("field")
    space = make_space("point")
    val = ValidityChecker(world, space, 0.0)

    def one(start, goal, unit, seed):
        obj = make_objective(world, "multi", np.array([unit]), 50.0, length_scale=80)
        return RRTStar(space, val, obj, np.array(start), goal, np.random.default_rng(seed))

    a = one((10.0, 10.0, 0.0), GoalRegion.point(90, 90, 4), (20.0, 80.0), 1)
    b = one((90.0, 10.0, 0.0), GoalRegion.point(10, 90, 4), (80.0, 80.0), 2)
    seen = plan_cooperative(a, b, iterations=200, sight_range=60.0)
    assert 0 < seen < 200
    for p in (a, b):
        assert np.abs(p.adjust[: p.n]).sum() > 0
        for v, w in itertools.product(range(1, p.n), range(p.slots)):
            want = p.objective.combine_costs(p.cost[p.parent[v, w], w], p.arc[v, w]) + p.adjust[v]
            np.testing.assert_allclose(p.cost[v, w], want, atol=1e-9)


def test_sight_test_agrees_with_the_los_kernel():
    from planning.motion.objectives import SightTest

    world = load_world("urban")
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 240, (3000, 2)) * [1, 0.75]
    pts = pts[world.contains(pts)]
    unit = np.array([120.0, 110.0])
    test = SightTest(world, unit, 60.0)
    ours = test.seen(pts)
    ref = visible(world, pts, unit[None])[:, 0] & (np.hypot(*(pts - unit).T) <= 60.0)
    assert ours.any() and (ours == ref).mean() > 0.999


def test_time_and_clearance_components_by_hand():
    from planning.motion.objectives import Clearance, Time

    world = load_world("field")
    rs = make_space("reedsshepp", 2.0)
    back = rs.steer(np.array([10.0, 10.0, 0.0]), np.array([4.0, 10.0, 0.0]))  # 6 m straight back
    assert Time(speed=2.0, reverse_factor=2.0).local(back, None)[0] == pytest.approx(6.0)
    val = ValidityChecker(world, rs, 0.0)
    obj = WeightedObjective([Length(), Clearance(val, scale=5.0)])
    c = obj.motion_cost(back)[0]
    # the closest point of the motion to the boundary is at 4 m from x = 0
    assert c[0] == pytest.approx(6.0) and c[1] == pytest.approx(5.0 / (5.0 + 4.0), abs=1e-6)


def test_each_rule_is_its_own_class_and_the_planner_only_asks_it():
    """OMPL's shape: a scalarisation is a class, not a branch on a method string; pareto with
    one component is plain RRT* (one slot, weighted order)."""
    from planning.motion.objectives import Objective

    world = load_world("field")
    comps = [Length(), Visibility(world, (50, 85), 50)]
    for cls, name, slots in ((ParetoObjective, "pareto", 8), (WeightedObjective, "weighted", 1),
                             (TchebycheffObjective, "tchebycheff", 1)):
        obj = cls(comps)
        assert isinstance(obj, Objective) and obj.method == name and obj.slots == slots
    a, b = np.array([10.0, 0.5]), np.array([11.0, 0.4])  # a trade-off: neither dominates
    assert not ParetoObjective(comps).is_cost_better_than(a, b)
    assert WeightedObjective(comps, weights=[0.9, 0.1]).is_cost_better_than(a, b)
    single = ParetoObjective([Length()])
    assert single.slots == 1 and single.is_cost_better_than(np.array([1.0]), np.array([2.0]))
    assert "method" not in Objective.__init__.__code__.co_varnames
