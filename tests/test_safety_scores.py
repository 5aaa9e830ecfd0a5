"""Risk and choice (eq. 4.7-4.16): Table 4.1's answer and hand-computed scores on a tiny site."""

import math

import numpy as np
import pytest
import shapely

from planning.safety.bodies import Shape
from planning.safety.coordination import Track
from planning.safety.scores import Figures, cell_risk, choose_plan, risk_grid, speed_risk
from planning.safety.simulate import _risk

TABLE_4_1 = [  # plan, L, r, T, the table's domination
    ("pi11", 2250, 1525, 11, "pi13"), ("pi12", 2100, 1745, 6, None), ("pi13", 2100, 1429, 10, None),
    ("pi14", 2150, 1605, 8, "pi23"), ("pi21", 2300, 1721, 9, "pi14"), ("pi22", 2350, 2076, 5, None),
    ("pi23", 2100, 1553, 8, None), ("pi24", 2150, 1830, 7, "pi12"), ("pi31", 2500, 1300, 14, None),
    ("pi32", 2450, 1592, 7, None), ("pi33", 2200, 1348, 12, None), ("pi34", 2300, 1466, 10, "pi13"),
]
TABLE_DISTANCE = {"pi11": 1.21, "pi12": 0.39, "pi13": 1.00, "pi14": 0.64, "pi21": 0.86, "pi22": 0.60,
                  "pi23": 0.63, "pi24": 0.57, "pi31": 1.81, "pi32": 0.48, "pi33": 1.40, "pi34": 1.01}


def test_table_4_1_selection():
    c = choose_plan([Figures(p, L, r, T) for p, L, r, T, _ in TABLE_4_1])
    assert c.selected == "pi13"
    assert c.non_dominated == ("pi12", "pi13", "pi22", "pi23", "pi31", "pi32", "pi33")
    assert c.candidates == ("pi13", "pi31", "pi33")
    assert c.phi_normalised == pytest.approx(1.19, abs=0.005)
    assert c.minimum == {"cost": 2100, "risk": 1300, "duration": 5}
    for p, (name, *_, dom) in zip(c.plans, TABLE_4_1):
        # the table names one dominating plan; it is the first of ours (our list has them all)
        assert (p.dominated_by[0] if p.dominated_by else None) == dom
        # the table's distances are computed from its two-decimal normalised values
        assert p.distance == pytest.approx(TABLE_DISTANCE[name], abs=0.015)


def test_choice_uses_mean_and_std_when_given():
    f = [Figures("a", 1, 1, 1, 0.5, 0.1), Figures("b", 1, 1, 1, 0.4, 0.2)]
    c = choose_plan(f)
    assert c.objectives == ("cost", "risk", "mean_risk", "std_risk", "duration")
    assert c.non_dominated == ("a", "b")


def test_speed_risk_relation():
    # r^n = r^{n-1} + xi ((s + ds) / s)^4
    assert speed_risk(2.0, [2.0, 3.0], 0.1) == pytest.approx([2.0, 2.0 + 0.1 * 1.5**4])
    r = speed_risk(1.0, [1.0, 1.5, 2.0], 0.01)
    assert r[2] == pytest.approx(1.0 + 0.01 * 1.5**4 + 0.01 * (2 / 1.5) ** 4)


def test_cell_risk_by_hand():
    d = np.array([[0.0, 3.0], [1.0, 3.0], [8.0, np.inf]])
    r = cell_risk(d, alpha=1.0, beta=2.0, inside=np.array([False, False, True]))
    assert r[0] == 1.0  # inside a body (eq. 4.8)
    assert r[1] == pytest.approx(1 / 3 + 1 / 5)  # eq. 4.7
    assert r[2] == 1.0  # a blocked cell
    assert cell_risk(np.array([[0.5, 0.5]]), 1.0, 0.5)[0] == 1.0  # capped at 1


def test_tiny_site_scores_by_hand():
    # a 6 m x 2 m site in 2 m cells: centres (1,1), (3,1), (5,1); the middle one is an obstacle
    blocked_box = shapely.box(2, 0, 4, 2)
    grid = risk_grid((0, 0, 6, 2), 2.0, lambda p: shapely.intersects_xy(blocked_box, p[:, 0], p[:, 1]))
    assert grid.blocked.tolist() == [False, True, False]
    # two hook discs of radius 0.5 at (0.5, 1) and (5.5, 1) for 2 steps; the second leaves after 1
    t1 = Track("h1", Shape(0.5), "equipment", "A", birth=0, poses=[np.array([0.5, 1.0, 0.0])] * 2)
    t2 = Track("h2", Shape(0.5), "equipment", "A", birth=0, poses=[np.array([5.5, 1.0, 0.0])], death=1)
    alpha, beta = 1.0, 4.0
    r_grid, pair, heat = _risk(grid, [t1, t2], 2, alpha, beta)
    # step 0: cell (1,1) is inside h1 -> 1; cell (3,1) blocked -> 1; cell (5,1) inside h2 -> 1
    # step 1: cell (1,1) inside h1 -> 1; (3,1) -> 1; (5,1): d to h1 = 4.5 - 0.5 = 4 -> 1/(4+4)
    assert r_grid[0] == pytest.approx(1.0)
    assert r_grid[1] == pytest.approx((1 + 1 + 1 / 8) / 3)
    # pair term at step 0: the hooks are 5 - 1 = 4 m apart (polygons hold the circles: a bit less)
    assert pair[0] == pytest.approx(1 / 4.0, rel=0.01)
    assert pair[1] == 0.0
    assert heat.ravel().tolist() == pytest.approx([1.0, 1.0, (1 + 1 / 8) / 2])
    r_pi = float((r_grid + pair).mean())  # eq. 4.10
    assert r_pi == pytest.approx((1 + 0.25 + (2 + 1 / 8) / 3) / 2, rel=0.01)
    assert math.isfinite(r_pi)
