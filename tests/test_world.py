"""World loading, validation, merging, map_server import and geographic conversion."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import shapely
from shapely.geometry import mapping

from helpers import assert_user_error, run_main, write_json
from planning.errors import SightlinkError
from planning.loaders import builtin_worlds, load_world
from planning.world import Origin, World, require_free
from planning.loaders import world_from_map_server


def fc(boundary, obstacles=(), origin=None, extra=()):
    feats = [{"type": "Feature", "properties": {"role": "boundary"}, "geometry": boundary}]
    for i, ob in enumerate(obstacles):
        feats.append({"type": "Feature", "properties": {"role": "obstacle", "name": f"ob{i}"}, "geometry": ob})
    feats.extend(extra)
    out = {"type": "FeatureCollection", "features": feats}
    if origin:
        out["properties"] = {"origin": origin}
    return out


SQUARE = mapping(shapely.box(0, 0, 100, 100))


def test_builtin_worlds_are_as_documented():
    assert builtin_worlds() == ["cluttered", "field", "urban"]
    field = load_world("field")
    assert len(field.obstacles) == 1
    assert field.obstacles[0].centroid.distance(field.boundary.centroid) < 10
    urban = load_world("urban")
    assert len(urban.obstacles) >= 10
    cluttered = load_world("cluttered")
    n_vertices = sum(len(o.exterior.coords) - 1 for o in cluttered.obstacles)
    assert n_vertices >= 200
    for w in (field, urban, cluttered):
        assert w.origin is not None
        assert w.free_space.area == pytest.approx(w.boundary.area - sum(o.area for o in w.obstacles))


def test_round_trip_through_geojson(tmp_path):
    w = load_world("urban")
    path = write_json(tmp_path / "u.geojson", w.to_geojson())
    w2 = load_world(path)
    assert w2.free_space.symmetric_difference(w.free_space).area < 1e-6
    assert w2.origin == w.origin
    assert w2.obstacle_properties == w.obstacle_properties


def test_overlapping_obstacles_are_merged_keeping_the_largest_attenuation():
    a = shapely.box(10, 10, 30, 30)
    b = shapely.box(20, 20, 40, 40)
    c = shapely.box(60, 60, 70, 70)
    w = World.from_polygons(shapely.box(0, 0, 100, 100), [a, b, c],
                            [{"attenuation_db_per_m": 1.0}, {"attenuation_db_per_m": 3.0}, {"attenuation_db_per_m": 2.0}])
    assert len(w.obstacles) == 2
    merged = [i for i, o in enumerate(w.obstacles) if o.area > 200][0]
    assert w.obstacles[merged].area == pytest.approx(400 + 400 - 100)
    assert w.obstacle_properties[merged]["attenuation_db_per_m"] == 3.0


def test_boundary_holes_become_obstacles():
    boundary = shapely.box(0, 0, 100, 100).difference(shapely.box(40, 40, 60, 60))
    w = World.from_polygons(boundary)
    assert len(w.obstacles) == 1 and w.obstacles[0].area == pytest.approx(400)
    assert not w.contains(np.array([[50.0, 50.0]]))[0]


def test_contains_is_closed_free_space():
    w = World.from_polygons(shapely.box(0, 0, 10, 10), [shapely.box(4, 4, 6, 6)])
    pts = np.array([[5, 5], [4, 5], [4, 4], [0, 0], [10, 3], [-0.1, 3], [1, 1], [np.nan, 1]], dtype=float)
    np.testing.assert_array_equal(w.contains(pts), [False, True, True, True, True, False, True, False])
    np.testing.assert_array_equal(w.obstacle_index(pts[:3]), [0, -1, -1])


def test_geographic_conversion_round_trip_and_scale():
    o = Origin(45.42, -75.70, 70.0)
    xy = np.array([[0.0, 0.0], [1000.0, 0.0], [0.0, 1000.0], [-700.0, 350.0]])
    ll = o.to_geo(xy)
    np.testing.assert_allclose(o.from_geo(ll), xy, atol=1e-6)

    def haversine(a, b, r=6371008.8):  # an independent, spherical reference
        p1, p2 = math.radians(a[0]), math.radians(b[0])
        dp, dl = p2 - p1, math.radians(b[1] - a[1])
        h = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
        return 2 * r * math.asin(math.sqrt(h))

    for p, q in [(0, 1), (0, 2), (0, 3), (1, 3)]:
        d = haversine(ll[p], ll[q])
        assert d == pytest.approx(np.hypot(*(xy[p] - xy[q])), rel=3e-3)
    assert ll[1][1] > ll[0][1] and ll[2][0] > ll[0][0]  # x is east, y is north


def test_world_without_origin_refuses_geo():
    w = World.from_polygons(shapely.box(0, 0, 10, 10))
    with pytest.raises(SightlinkError, match="origin"):
        w.to_geo(np.zeros((1, 2)))


def test_require_free_names_the_point():
    w = load_world("field")
    with pytest.raises(SightlinkError, match=r"unit 1 at \(52, 50\).*inside an obstacle"):
        require_free(w, [[5, 5], [52, 50]], "unit")
    with pytest.raises(SightlinkError, match="outside the boundary"):
        require_free(w, [[-1, 5]], "vehicle")
    with pytest.raises(SightlinkError, match="non-finite"):
        require_free(w, [[np.inf, 5]], "vehicle")


BOWTIE = {"type": "Polygon", "coordinates": [[[10, 10], [20, 20], [20, 10], [10, 20], [10, 10]]]}
UNCLOSED = {"type": "Polygon", "coordinates": [[[10, 10], [20, 10], [20, 20], [10, 20]]]}
OUTSIDE = mapping(shapely.box(90, 90, 110, 110))


@pytest.mark.parametrize(
    "collection, needle",
    [
        (fc(SQUARE, [BOWTIE]), "self-intersecting ring"),
        (fc(SQUARE, [UNCLOSED]), "not closed"),
        (fc(SQUARE, [OUTSIDE]), "outside the boundary"),
        ({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {"role": "obstacle"}, "geometry": SQUARE}]}, "no feature with role 'boundary'"),
        (fc(SQUARE, extra=[{"type": "Feature", "properties": {"role": "boundary"}, "geometry": SQUARE}]), "second boundary"),
        (fc(BOWTIE), "self-intersecting"),
        (fc(SQUARE, [{"type": "Point", "coordinates": [1, 2]}]), "Point"),
        (fc(SQUARE, [{"type": "Polygon", "coordinates": [[[1, 1], [2, "a"], [2, 2], [1, 1]]]}]), "bad position"),
        ({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {}, "geometry": SQUARE}]}, "no 'role'"),
        ({"type": "Feature"}, "not a GeoJSON FeatureCollection"),
        (fc(SQUARE, origin={"lat": 95, "lon": 0}), "out of range"),
    ],
)
def test_validation_errors_name_the_problem(tmp_path, collection, needle):
    path = write_json(tmp_path / "bad.geojson", collection)
    with pytest.raises(SightlinkError) as info:
        load_world(path)
    msg = str(info.value)
    assert needle.lower() in msg.lower(), msg
    assert "\n" not in msg
    # and the CLI turns it into one line and exit status 2
    assert_user_error(run_main("visibility", path, "--at", "5,5"), needle)


def test_obstacle_error_names_the_feature(tmp_path):
    path = write_json(tmp_path / "bad.geojson", fc(SQUARE, [mapping(shapely.box(1, 1, 2, 2)), BOWTIE]))
    with pytest.raises(SightlinkError, match=r"feature 2 \(ob1\)"):
        load_world(path)


def test_truncated_nan_and_binary_files(tmp_path):
    good = json.dumps(fc(SQUARE))
    (tmp_path / "trunc.geojson").write_text(good[: len(good) // 2])
    (tmp_path / "nan.geojson").write_text(good.replace("100.0", "NaN", 1))
    (tmp_path / "bin.geojson").write_bytes(bytes(range(256)) * 4)
    for name, needle in [("trunc", "truncated"), ("nan", "non-finite"), ("bin", "binary")]:
        with pytest.raises(SightlinkError, match=needle):
            load_world(tmp_path / f"{name}.geojson")
        assert_user_error(run_main("visibility", str(tmp_path / f"{name}.geojson"), "--at", "5,5"), needle)


def _map(tmp_path, img, **meta):
    cv2.imwrite(str(tmp_path / "map.pgm"), img)
    doc = {"image": "map.pgm", "resolution": 0.5, "origin": [-10.0, -5.0, 0.0], "negate": 0,
           "occupied_thresh": 0.65, "free_thresh": 0.196, **meta}
    import yaml

    (tmp_path / "map.yaml").write_text(yaml.safe_dump(doc))
    return tmp_path / "map.yaml"


def test_map_server_occupancy_grid(tmp_path):
    img = np.full((40, 60), 254, dtype=np.uint8)  # free
    img[5:15, 10:20] = 0  # a 10 x 10 cell occupied block near the top-left
    img[30:35, 40:50] = 0  # a 5 x 10 block near the bottom
    img[20, 30] = 205  # one unknown cell (trinary: treated as blocked)
    img[25, 5] = 120  # occupancy 0.53: between the thresholds, unknown
    w = world_from_map_server(_map(tmp_path, img))
    assert w.boundary.bounds == pytest.approx((-10.0, -5.0, 20.0, 15.0))
    areas = sorted(o.area for o in w.obstacles)
    assert areas == pytest.approx([0.25, 0.25, 12.5, 25.0])
    # the first block: columns 10..19, rows 5..14 (row 0 is the top)
    big = max(w.obstacles, key=lambda o: o.area)
    assert big.bounds == pytest.approx((-10 + 10 * 0.5, -5 + (40 - 15) * 0.5, -10 + 20 * 0.5, -5 + (40 - 5) * 0.5))


def test_map_server_negate_thresholds_and_holes(tmp_path):
    img = np.zeros((30, 30), dtype=np.uint8)  # with negate, 0 is free
    img[5:25, 5:25] = 255  # occupied square ...
    img[10:20, 10:20] = 0  # ... with a free courtyard
    w = world_from_map_server(_map(tmp_path, img, negate=1, origin=[0.0, 0.0, 0.0], resolution=1.0))
    assert len(w.obstacles) == 1
    ob = w.obstacles[0]
    assert ob.area == pytest.approx(400 - 100)
    assert len(ob.interiors) == 1
    assert w.contains(np.array([[15.0, 15.0]]))[0]


def test_map_server_errors(tmp_path):
    (tmp_path / "m.yaml").write_text("image: missing.pgm\nresolution: 0.1\norigin: [0, 0, 0]\n")
    with pytest.raises(SightlinkError, match="map image .*no such file"):
        load_world(tmp_path / "m.yaml")
    (tmp_path / "n.yaml").write_text("image: x.pgm\norigin: [0, 0, 0]\n")
    with pytest.raises(SightlinkError, match="resolution"):
        load_world(tmp_path / "n.yaml")
    (tmp_path / "o.yaml").write_text("image: [unclosed\n")
    with pytest.raises(SightlinkError, match="not valid YAML"):
        load_world(tmp_path / "o.yaml")


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(SightlinkError, match="no such file"):
        load_world(tmp_path / "nope.geojson")
    with pytest.raises(SightlinkError, match="directory"):
        load_world(tmp_path)


def test_loader_limits_are_structured(tmp_path):
    from planning.errors import TooLarge
    from planning.loaders import load_world as load

    square = [[0, 0], [10, 0], [10, 10], [0, 10], [0, 0]]
    path = write_json(tmp_path / "w.geojson", fc({"type": "Polygon", "coordinates": [square]}))
    with pytest.raises(TooLarge) as err:
        load(path, max_vertices=3)
    assert (err.value.parameter, err.value.estimate, err.value.limit) == ("max_vertices", 4, 3)
    assert load(path, max_vertices=4).boundary.area == 100


def test_coordinates_beyond_a_local_frame_are_refused(tmp_path):
    big = [[0, 0], [1e10, 0], [1e10, 1e10], [0, 1e10], [0, 0]]
    path = write_json(tmp_path / "w.geojson", fc({"type": "Polygon", "coordinates": [big]}))
    with pytest.raises(SightlinkError, match="bad position"):
        load_world(path)


def test_map_image_size_is_read_from_its_header(tmp_path):
    from planning.errors import TooLarge
    from planning.loaders import load_world as load

    img = np.full((30, 40), 254, np.uint8)
    w = world_from_map_server(_map(tmp_path, img))
    assert w.boundary.area == pytest.approx(40 * 30 * 0.25)
    with pytest.raises(TooLarge) as err:
        load(tmp_path / "map.yaml", max_cells=1000)
    assert (err.value.parameter, err.value.estimate) == ("max_cells", 1200)
