"""`sightlink-gs visibility` as a user runs it."""

from __future__ import annotations

import json

import numpy as np
import shapely
from shapely.geometry import mapping, shape

from helpers import assert_user_error, ref_visible, run_main, write_json
from planning.loaders import load_world


def test_json_is_a_geojson_feature_of_the_visible_region(tmp_path):
    out = tmp_path / "v.png"
    proc = run_main("visibility", "urban", "--at", "60,60", "--json", "--plot", str(out))
    assert proc.returncode == 0, proc.stderr
    feature = json.loads(proc.stdout)
    assert feature["type"] == "Feature"
    poly = shape(feature["geometry"])
    assert poly.is_valid
    assert feature["properties"]["area"] > 0
    assert abs(feature["properties"]["area"] - poly.area) < 1e-6
    # points clearly inside are seen, points clearly outside are not (independent reference)
    world = load_world("urban")
    rng = np.random.default_rng(0)
    pts = rng.uniform([0, 0], [240, 180], size=(300, 2))
    pts = pts[world.contains(pts)]
    d = shapely.distance(poly.boundary, shapely.points(pts))
    for p, dist in zip(pts, d):
        if dist > 1e-3:
            assert poly.contains(shapely.Point(p)) == ref_visible(world, (60, 60), p)
    assert out.stat().st_size > 10_000  # a real picture


def test_negative_coordinates_and_range(tmp_path):
    box = shapely.box(-50, -50, 50, 50)
    world = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"role": "boundary"}, "geometry": mapping(box)},
        {"type": "Feature", "properties": {"role": "obstacle"}, "geometry": mapping(shapely.box(-10, -10, 10, 10))}]}
    path = write_json(tmp_path / "w.geojson", world)
    proc = run_main("visibility", path, "--at=-30.5,-20", "--range", "15", "--json")
    assert proc.returncode == 0, proc.stderr
    props = json.loads(proc.stdout)["properties"]
    assert props["observer"] == [-30.5, -20.0]
    assert props["area"] <= np.pi * 15**2


def test_plain_output_names_the_picture(tmp_path):
    proc = run_main("visibility", "field", "--at", "20,20", "--plot", str(tmp_path / "p.png"))
    assert proc.returncode == 0
    assert "p.png" in proc.stdout and "area" in proc.stdout


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    assert_user_error(run_main("visibility", "field", "--at", "52,50"), "inside an obstacle")
    assert_user_error(run_main("visibility", "field", "--at", "150,50"), "outside the boundary")
    assert_user_error(run_main("visibility", "field", "--at", "nan,50"), "finite")
    assert_user_error(run_main("visibility", "field", "--at", "1,2,3"), "X,Y")
    assert_user_error(run_main("visibility", str(tmp_path / "missing.geojson"), "--at", "1,1"), "no such file")
    assert_user_error(run_main("visibility", "field", "--at", "5,5", "--range", "-1"), "> 0")
    assert_user_error(run_main("visibility", "field", "--at", "5,5", "--plot", str(tmp_path / "no" / "dir.png")), "cannot write")
