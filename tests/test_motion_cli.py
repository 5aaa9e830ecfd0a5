"""`sightlink-gs plan-path` as a user runs it: JSON contract, pictures, QGC plans, bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely
from helpers import assert_user_error, run_cli

from planning.loaders import load_world

BASE = ("plan-path", "field", "--start", "10,10,0", "--goal", "90,10,4")


@pytest.mark.slow
def test_json_contract_and_qgc_plan(tmp_path):
    plan, png = tmp_path / "p.plan", tmp_path / "p.png"
    proc = run_cli(*BASE, "--observe", "50,85", "--avoid", "50,20,3,10", "--iterations", "300", "--seed", "2",
                   "--radius", "0.5", "--json", "--plot", str(png), "--qgc-plan", str(plan))
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for key in ("path", "length", "visibility_cost", "exposure", "iterations", "time_s", "found"):
        assert key in out
    assert out["found"] and out["iterations"] == 300
    path = np.array(out["path"])
    assert path.shape[1] == 3
    np.testing.assert_allclose(path[0], [10, 10, 0], atol=1e-9)
    assert math.hypot(path[-1, 0] - 90, path[-1, 1] - 10) <= 4 + 1e-9
    steps = np.hypot(*np.diff(path[:, :2], axis=0).T)
    assert steps.max() <= 0.5 + 1e-9
    assert abs(steps.sum() - out["length"]) < 0.01 * out["length"]
    world = load_world("field")
    assert world.free_space.covers(shapely.LineString(path[:, :2]))
    assert 0 <= out["visibility_cost"] <= 1 and out["exposure"] >= 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads(plan.read_text())
    assert doc["fileType"] == "Plan" and doc["version"] == 1
    items = doc["mission"]["items"]
    assert all(it["type"] == "SimpleItem" and it["command"] == 16 and it["frame"] == 3 for it in items)
    back = world.from_geo(np.array([[it["params"][4], it["params"][5]] for it in items]))
    # the waypoints lie on the planned path, the last at its end; home (the start) is not repeated
    line = shapely.LineString(path[:, :2])
    assert max(line.distance(shapely.Point(p)) for p in back) < 0.06
    np.testing.assert_allclose(back[-1], path[-1, :2], atol=1e-3)
    assert np.hypot(*(back[0] - [10, 10])) > 1.0
    assert out["qgc_plans"][0]["waypoints"] == len(items)
    home = doc["mission"]["plannedHomePosition"]
    np.testing.assert_allclose(world.from_geo(np.array([home[:2]]))[0], [10, 10], atol=1e-3)
    assert "rallyPoints" in doc and len(doc["geoFence"]["polygons"]) == 1 + len(world.obstacles)


def test_time_budget_and_text_output():
    proc = run_cli(*BASE, "--vehicle", "point", "--method", "rrtstar", "--time", "0.5")
    assert proc.returncode == 0, proc.stderr
    assert "path found" in proc.stdout


def test_no_path_is_not_an_error():
    proc = run_cli(*BASE, "--iterations", "2", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["found"] is False and out["path"] == [] and out["length"] is None


@pytest.mark.slow
def test_bad_input_exits_2():
    inside = ("--start", "50,50,0")  # inside the field's obstacle
    assert_user_error(run_cli("plan-path", "field", *inside, "--goal", "90,10", "--iterations", "5"), "start", "obstacle")
    assert_user_error(run_cli(*BASE[:4], "--goal", "50,50", "--iterations", "5"), "goal")
    assert_user_error(run_cli(*BASE, "--iterations", "5", "--radius", "12"), "start", "radius")
    assert_user_error(run_cli(*BASE[:3], "nan,1,0", *BASE[4:], "--iterations", "5"), "finite")
    assert_user_error(run_cli(*BASE, "--iterations", "5", "--observe", "50,50"), "unit")
    assert_user_error(run_cli(*BASE, "--iterations", "0"))
    assert_user_error(run_cli(*BASE))  # no budget
    assert_user_error(run_cli(*BASE, "--iterations", "5", "--avoid", "20,20,-1,5"), "adversary")


def test_qgc_writer_rejects_bad_positions(tmp_path):

    from groundstation.qgc import plan_document, write_plan

    doc = plan_document([(45.0, -75.0), (45.001, -75.001, 2.0)], (45.0, -75.0, 60.0))
    items = doc["mission"]["items"]
    assert [it["doJumpId"] for it in items] == [1, 2]
    assert items[1]["params"] == [0, 0, 0, None, 45.001, -75.001, 2.0]
    assert doc["mission"]["plannedHomePosition"] == [45.0, -75.0, 60.0]
    for bad in ([(95.0, 0.0)], [(float("nan"), 0.0)], [(1.0,)]):
        with pytest.raises(ValueError):
            plan_document(bad, (45.0, -75.0))
    with pytest.raises(OSError):
        write_plan(tmp_path / "missing" / "x.plan", [(45.0, -75.0)], (45.0, -75.0))
