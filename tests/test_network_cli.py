"""`sightlink-gs check / recover / place` as a user runs them (in-process through `main(argv)`)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from shapely.geometry import Point, shape

from helpers import assert_user_error, run_main, write_json
from planning.loaders import load_world
from test_network_brute import bfs_components, brute_valid, los, path_is_free

# urban world: vehicles 0 and 1 see each other along the bottom street; 2 stands apart
VEHICLES = ["5,5", "65,5", "110,65"]
UNITS = ["5,60", "140,120", "230,175"]


def _flags(kind: str, values: list[str]) -> list[str]:
    return [f"--{kind}={v}" for v in values]


def _free():
    return load_world("urban").free_space


def test_check_json_against_brute_force(tmp_path):
    png = tmp_path / "check.png"
    proc = run_main("check", "urban", *_flags("vehicle", VEHICLES), *_flags("unit", UNITS),
                   "--json", "--plot", str(png))
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert set(out) >= {"valid", "relay_connected", "lambda2_relay", "lambda2_union",
                        "disconnected_units", "hard_constrained", "components"}
    q = np.array([list(map(float, v.split(","))) for v in VEHICLES])
    r = np.array([list(map(float, u.split(","))) for u in UNITS])
    free = _free()
    vu = los(free, q, r)
    assert out["valid"] == brute_valid(free, q, r)
    assert out["disconnected_units"] == [j for j in range(len(r)) if not vu[:, j].any()]
    assert out["hard_constrained"] == {
        str(i): [j for j in range(len(r)) if vu[i, j] and vu[:, j].sum() == 1] for i in range(len(q))}
    vv = los(free, q, q)
    np.fill_diagonal(vv, False)
    assert sorted(map(sorted, out["components"])) == sorted(map(sorted, bfs_components(vv)))
    assert out["relay_connected"] is (len(bfs_components(vv)) == 1)
    assert out["lambda2_relay"] == 0.0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_check_reads_state_file_with_ids_and_appends_flags(tmp_path):
    state = write_json(tmp_path / "state.json", {
        "vehicles": [{"id": "rover-a", "x": 5, "y": 5, "heading": 0.3}],
        "units": [{"id": "u1", "x": 5, "y": 60}],
    })
    proc = run_main("check", "urban", "--state", state, "--vehicle=65,5", "--unit=100,5", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["vehicle_ids"] == ["rover-a", "1"] and out["unit_ids"] == ["u1", "1"]
    assert out["valid"] is True and out["components"] == [[0, 1]]
    assert out["lambda2_relay"] == pytest.approx(2.0)


def test_check_text_output():
    proc = run_main("check", "urban", "--vehicle=5,5", "--unit=5,60")
    assert proc.returncode == 0, proc.stderr
    assert "valid: yes" in proc.stdout


@pytest.mark.parametrize("args,needles", [
    (["check", "urban", "--vehicle=35,30"], ["vehicle", "obstacle"]),
    (["check", "urban", "--vehicle=5,5", "--unit=35,30"], ["unit", "obstacle"]),
    (["recover", "urban", "--vehicle=5,5", "--unit=35,30"], ["unit", "obstacle"]),
    (["place", "urban", "--unit=35,30", "--vehicles", "2"], ["unit", "obstacle"]),
    (["place", "urban", "--unit=5,5", "--vehicles", "0"], ["vehicles"]),
    (["place", "urban", "--unit=5,5"], ["--vehicles"]),
    (["check", "urban", "--unit=5,5"], ["no vehicles"]),
    (["check", "urban", "--vehicle=nan,5"], ["finite"]),
    (["check", "urban", "--vehicle=5,5", "--range", "-3"], ["range"]),
    (["check", "nowhere.geojson", "--vehicle=5,5"], ["nowhere"]),
])
def test_bad_input_is_one_line_and_exit_2(args, needles):
    assert_user_error(run_main(*args), *needles)


@pytest.mark.parametrize("content,needle", [
    ("{not json", "json"),
    ('{"vehicles": [{"x": 1}]}', "'y'"),
    ('{"vehicles": [{"x": "a", "y": 2}]}', "a number"),
    ('{"vehicles": {"x": 1, "y": 2}}', "list"),
    ('[1, 2]', "object"),
    ('{"vehicles": [{"id": "a", "x": 5, "y": 5}, {"id": "a", "x": 65, "y": 5}]}', "duplicate"),
])
def test_bad_state_file(tmp_path, content, needle):
    path = tmp_path / "bad.json"
    path.write_text(content)
    assert_user_error(run_main("check", "urban", "--state", str(path)), needle)
    assert_user_error(run_main("check", "urban", "--state", str(tmp_path / "missing.json")),
                      "no such file")


def test_recover_json_moves_are_sound(tmp_path):
    png = tmp_path / "rec.png"
    proc = run_main("recover", "urban", *_flags("vehicle", VEHICLES), *_flags("unit", UNITS),
                   "--json", "--plot", str(png))
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert set(out) >= {"recoverable", "unit", "vehicle", "goal_region", "path", "motion_cost",
                        "remaining", "moves"}
    free = _free()
    q = np.array([list(map(float, v.split(","))) for v in VEHICLES])
    r = np.array([list(map(float, u.split(","))) for u in UNITS])
    assert out["moves"], "this state has a single-vehicle move for unit 1"
    assert out["unit"] == out["moves"][0]["unit"] and out["vehicle"] == out["moves"][0]["vehicle"]
    for mv in out["moves"]:
        region = shape(mv["goal_region"])
        path = np.array(mv["path"])
        assert np.allclose(path[0], q[mv["vehicle"]])
        assert region.distance(Point(path[-1])) < 1e-9
        assert path_is_free(free, path)
        q[mv["vehicle"]] = path[-1]
    assert np.allclose(q, out["vehicles_after"])
    assert out["recoverable"] == brute_valid(free, q, r)
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_recover_already_valid():
    proc = run_main("recover", "urban", "--vehicle=5,5", "--unit=5,60", "--json")
    out = json.loads(proc.stdout)
    assert out["recoverable"] is True and out["moves"] == [] and out["unit"] is None


def test_place_json(tmp_path):
    png = tmp_path / "place.png"
    units = ["5,60", "140,120", "230,175", "100,5", "60,118", "200,60"]
    proc = run_main("place", "urban", *_flags("unit", units), "--vehicles", "2", "--json",
                   "--plot", str(png))
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert set(out) >= {"regions", "covers", "assignments", "patrol"}
    r = np.array([list(map(float, u.split(","))) for u in units])
    free = _free()
    assert sorted({j for c in out["covers"] for j in c}) == list(range(len(units)))
    for geom, covers in zip(out["regions"], out["covers"]):
        p = np.asarray(shape(geom).representative_point().coords[0])
        assert los(free, p, r[covers]).all()
    assert len(out["assignments"]) <= 2
    if out["patrol"] is not None:
        assert path_is_free(free, np.array(out["patrol"]))
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_place_takes_units_and_vehicle_count_from_state(tmp_path):
    state = write_json(tmp_path / "s.json", {
        "vehicles": [{"x": 5, "y": 5}, {"x": 65, "y": 5}],
        "units": [{"id": "a", "x": 5, "y": 60}, {"id": "b", "x": 230, "y": 175}]})
    proc = run_main("place", "urban", "--state", state, "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["unit_ids"] == ["a", "b"]
    assert 1 <= len(out["assignments"]) <= 2
