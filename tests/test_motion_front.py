"""The multi-objective planner's Pareto front of paths, on a layout whose trade-off is known.

A wall fills the middle of a long corridor world. Below it runs a short lane from which the
unit (above the wall, 25 m sight range) is never seen; above it, a detour from which it is.
Any path by the upper lane passes above the wall's corners, so its length is at least the
polyline start -> (20, 35) -> (80, 35) -> goal disc; the lane below is nearly straight.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString

from groundstation.cli import main
from planning.errors import BadParameter, TooLarge
from planning.motion.multiobjective import plan_path
from planning.motion.objectives import pareto_front
from planning.motion.rrtstar import GoalRegion
from planning.motion.statespace import make_space
from planning.world import World

START = np.array([5.0, 4.0, 0.0])
GOAL = GoalRegion.point(95.0, 4.0, 3.0)
UNIT = np.array([[50.0, 42.0]])
SIGHT = 25.0
TURNING = 2.0


def corridor() -> World:
    return World.from_polygons(shapely.box(0, 0, 100, 45), [shapely.box(20, 8, 80, 35)], name="corridor")


def detour_lower_bound() -> float:
    up = math.hypot(15, 31)  # start to the wall's upper-left corner
    down = math.hypot(95 - 80, 35 - 4) - GOAL.tolerance  # upper-right corner to the goal disc
    return up + 60 + down


@pytest.fixture(scope="module")
def planned():
    world = corridor()
    res = plan_path(world, START, GOAL, vehicle="dubins", turning_radius=TURNING, method="multi", units=UNIT,
                    sight_range=SIGHT, iterations=1500, seed=3, front=True)
    return world, res


@pytest.mark.slow
def test_front_holds_the_blind_short_path_and_the_detour(planned):
    _, res = planned
    reports = [r for _, r in res.front]
    blind = [r for r in reports if r.visibility_cost > 1 - 1e-9]
    seen = [r for r in reports if r.visibility_cost < 0.9]
    assert blind and seen
    assert min(r.length for r in blind) < 1.15 * 90
    # the detour: longer than any path through the upper lane must be, and trading length for sight
    assert min(r.length for r in seen) >= detour_lower_bound() - 1e-6
    assert min(r.length for r in seen) > max(r.length for r in blind)


@pytest.mark.slow
def test_no_member_dominates_another_and_the_default_is_utopia_closest(planned):
    _, res = planned
    sols = [s for s, _ in res.front]
    costs = np.array([s.cost for s in sols])
    assert len(sols) >= 2 and pareto_front(costs).all()
    reported = np.array([[r.length, *r.per_unit] for _, r in res.front])
    for i, j in np.ndindex(len(sols), len(sols)):
        if i != j:  # also exactly re-evaluated, as reported
            assert not ((reported[i] <= reported[j] + 1e-3).all() and (reported[i] < reported[j] - 1e-3).any())
    obj = res.planner.objective
    d = obj.utopia_distance(costs)
    assert res.solution is sols[obj.closest_to_utopia(costs)]
    assert d[[i for i, s in enumerate(sols) if s is res.solution][0]] <= d.min() + 1e-9
    assert res.report == res.front[[i for i, s in enumerate(sols) if s is res.solution][0]][1]


@pytest.mark.slow
def test_every_member_is_drivable_and_collision_free(planned):
    world, res = planned
    space = make_space("dubins", TURNING)
    for sol, rep in res.front:
        assert sol.found and GOAL.contains(sol.poses[-1:])[0]
        np.testing.assert_allclose(sol.poses[0], START, atol=1e-9)
        assert world.free_space.covers(LineString(sol.poses[:, :2]))
        assert sol.curvature <= 1 / TURNING + 1e-12
        # consecutive waypoints are joined by exact Dubins motions that are the sampled poses
        st = space.steer(sol.states[:-1], sol.states[1:])
        np.testing.assert_allclose(st.end(), sol.states[1:], atol=1e-6)
        assert abs(st.length.sum() - rep.length) < 1e-6 * rep.length + 1e-9


def test_planning_errors_name_planning_parameters():
    world = corridor()
    with pytest.raises(TooLarge) as exc:
        plan_path(world, START, GOAL, iterations=10**9)
    assert exc.value.parameter == "max_iterations" and exc.value.estimate == 10**9
    with pytest.raises(BadParameter) as exc:
        plan_path(world, START, GOAL, method="weighted", iterations=10, front=True)
    assert exc.value.name == "front"
    with pytest.raises(BadParameter) as exc:
        plan_path(world, START, GOAL, method="pareto", iterations=10)
    assert exc.value.name == "method"


@pytest.mark.slow
def test_cli_front_json_and_plot(tmp_path, capsys):
    png = tmp_path / "front.png"
    code = main(["plan-path", "field", "--start", "10,10,0", "--goal", "90,10,4", "--observe", "50,85",
                 "--vehicle", "point", "--method", "multi", "--front", "--iterations", "400", "--seed", "1",
                 "--json", "--plot", str(png)])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["path_fields"] == ["x_m", "y_m", "yaw_deg"]
    assert out["front"] and out["front_default"] is not None
    for m in out["front"]:
        assert set(m) >= {"length", "visibility_cost", "exposure", "path"}
        assert abs(np.hypot(*np.diff(np.array(m["path"])[:, :2], axis=0).T).sum() - m["length"]) < 0.01 * m["length"]
    chosen = out["front"][out["front_default"]]
    assert chosen["length"] == out["length"] and chosen["path"] == out["path"]
    pts = np.array([[m["length"], m["visibility_cost"]] for m in out["front"]])
    assert pareto_front(pts).all()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_words_planning_errors_in_its_flags(capsys):
    base = ["plan-path", "field", "--start", "10,10,0", "--goal", "90,10,4"]
    assert main(base + ["--iterations", "300000000"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--iterations 300000000" in err and "--max-iterations" in err
    assert main(base + ["--iterations", "10", "--method", "weighted", "--front"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--front" in err and "multi" in err


def _free_point(world, rng):
    x0, y0, x1, y1 = world.bounds
    while True:
        p = rng.uniform([x0 + 2, y0 + 2], [x1 - 2, y1 - 2])
        if world.contains(p[None])[0] and world.free_space.exterior.distance(shapely.Point(p)) > 2 \
                and all(o.distance(shapely.Point(p)) > 2 for o in world.obstacles):
            return p


from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@pytest.mark.slow
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n_units=st.integers(1, 2), adversary=st.booleans(),
       vehicle=st.sampled_from(["point", "dubins"]))
def test_the_front_is_non_dominated_in_its_reported_numbers_on_random_worlds(seed, n_units, adversary, vehicle):
    """Whatever the world, the returned front has no member that another dominates in the
    numbers the reports state (length, each unit's visibility cost, exposure), compared
    exactly, and the default path is one of its members."""
    from helpers import random_world
    from planning.motion.multiobjective import Adversary

    world = random_world(seed, n_obstacles=5)
    rng = np.random.default_rng(seed)
    start, goal = _free_point(world, rng), _free_point(world, rng)
    units = np.array([_free_point(world, rng) for _ in range(n_units)])
    advs = [Adversary(*_free_point(world, rng), 3.0, 20.0)] if adversary else []
    res = plan_path(world, np.r_[start, 0.0], GoalRegion.point(*goal, 3.0), vehicle=vehicle, turning_radius=2.0,
                    method="multi", units=units, sight_range=30.0, adversaries=advs, iterations=250,
                    seed=seed, front=True)
    if not res.solution.found:
        assert res.front == ()
        return
    vec = [np.array([r.length, *r.per_unit, *(() if r.exposure is None else (r.exposure,))]) for _, r in res.front]
    assert all(len(v) == 1 + n_units + adversary for v in vec)
    for i, j in np.ndindex(len(vec), len(vec)):
        if i != j:
            assert not ((vec[j] <= vec[i]).all() and (vec[j] < vec[i]).any()), (vec[j], vec[i])
    assert any(s is res.solution and r == res.report for s, r in res.front)


def test_reported_front_drops_a_member_dominated_in_its_reported_numbers():
    """The case seen: a tree-front member (50.73 m, 0.3416) that another (49.07 m, 0.3376)
    dominates once both are re-evaluated as reported; equal reports keep the first."""
    from planning.motion.multiobjective import PathReport, reported_front

    a = ("a", PathReport(True, 49.07, 0.3376, None, (0.3376,)))
    b = ("b", PathReport(True, 50.73, 0.3416, None, (0.3416,)))
    c = ("c", PathReport(True, 60.0, 0.1, None, (0.1,)))
    c2 = ("c2", PathReport(True, 60.0, 0.1, None, (0.1,)))
    assert [s for s, _ in reported_front([a, b, c, c2])] == ["a", "c"]
    # two units: better on one, worse on the other is a trade-off, not a domination
    d = ("d", PathReport(True, 50.0, 0.5, 2.0, (0.2, 0.8)))
    e = ("e", PathReport(True, 50.0, 0.5, 2.0, (0.8, 0.2)))
    f = ("f", PathReport(True, 50.0, 0.5, 2.5, (0.8, 0.2)))
    assert [s for s, _ in reported_front([d, e, f])] == ["d", "e"]
