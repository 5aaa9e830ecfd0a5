"""rover.detect and sim.camera: intrinsics files, bearings, detections on rendered frames, the CLI."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import shapely
from hypothesis import given, settings, strategies as st

from planning.errors import SightlinkError
from planning.loaders import load_world
from planning.world import World
from rover.detect import (
    COLOURS, CameraModel, Detection, Detector, DetectorConfig, CameraSightings, main, world_yaw_deg,
)
from sim.camera import Conditions, Pose, Renderer, UnitLook, UnitShape

REPO = Path(__file__).resolve().parents[1]
SHAPE = UnitShape()
FIELD = load_world("field")
CLEAN = Conditions(noise_sigma=0.0)


def open_world() -> World:
    return World.from_polygons(shapely.box(0, 0, 100, 100), [], name="open")


def unit_at(unit: int, bearing_deg: float, range_m: float, colour: str | None = "red", yaw: float = 0.3,
            pose: Pose = Pose(20.0, 50.0, 0.0)) -> UnitLook:
    b = pose.yaw + math.radians(bearing_deg)
    return UnitLook(unit, pose.x + range_m * math.cos(b), pose.y + range_m * math.sin(b), colour, yaw)


# ------------------------------------------------------------------ camera model

def test_default_camera_is_documented():
    cam = CameraModel.default()
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (640, 480, 530.0, 530.0, 319.5, 239.5)
    assert cam.hfov_deg == pytest.approx(62.25, abs=0.02)
    assert "fx = fy = 530" in sys.modules["rover.detect"].__doc__


def test_calibration_yaml_round_trip(tmp_path):
    cam = CameraModel(1280, 720, 910.5, 912.25, 641.0, 358.5, (0.1, -0.2, 0.001, 0.002, 0.05))
    cam.to_yaml(tmp_path / "cam.yaml")
    assert CameraModel.from_yaml(tmp_path / "cam.yaml") == cam


def test_reads_opencv_calibration_sample_format(tmp_path):
    # the layout written by OpenCV's calibration sample
    (tmp_path / "c.yaml").write_text("""%YAML:1.0
---
calibration_time: "Mon 01 Jan 2026"
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 500., 0., 320., 0., 501., 240., 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -0.1, 0.01, 0., 0., 0. ]
avg_reprojection_error: 0.3
""")
    cam = CameraModel.from_yaml(tmp_path / "c.yaml")
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.distortion[:2]) == (500.0, 501.0, 320.0, 240.0, (-0.1, 0.01))


@pytest.mark.parametrize("text, message", [
    ("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n", "camera_matrix"),
    ("%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
     "   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]\n", "image_width"),
    ("not: [yaml", "calibration"),
    ("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n   rows: 3\n"
     "   cols: 3\n   dt: d\n   data: [ -5., 0., 320., 0., 5., 240., 0., 0., 1. ]\n", "fx, fy > 0"),
])
def test_bad_calibration_files_are_one_error(tmp_path, text, message):
    (tmp_path / "bad.yaml").write_text(text)
    with pytest.raises(SightlinkError, match=message):
        CameraModel.from_yaml(tmp_path / "bad.yaml")


@settings(max_examples=50)
@given(st.floats(-0.5, 0.5), st.floats(-0.3, 0.3), st.floats(1, 40), st.floats(-0.3, 0.1), st.floats(-0.05, 0.05))
def test_bearing_of_a_projected_point_is_its_true_angle(x, y, z, k1, k2):
    """cv2.projectPoints (with distortion) is the reference; positive to the left."""
    cam = CameraModel(640, 480, 520.0, 518.0, 322.0, 241.0, (k1, k2, 0.0, 0.0, 0.0))
    point = np.array([[x * z, y * z, z]])
    uv, _ = cv2.projectPoints(point, np.zeros(3), np.zeros(3), cam.matrix, cam.dist)
    got = cam.bearings(uv[:, 0, 0], uv[:, 0, 1])[0]
    assert got == pytest.approx(math.degrees(math.atan2(-x * z, z)), abs=1e-3)


def test_scaled_camera_keeps_the_field_of_view():
    cam = CameraModel.default().scaled(1280, 960)
    assert cam.hfov_deg == pytest.approx(CameraModel.default().hfov_deg)
    assert (cam.cx, cam.cy) == (639.5, 479.5)


# ------------------------------------------------------------------ renderer against independent measures

def test_renderer_draws_a_post_where_its_truth_says():
    """The red post's pixels, found by a plain threshold, sit at the true bearing."""
    pose = Pose(20.0, 50.0, 0.4)
    for bearing, rng in [(12.0, 8.0), (-20.0, 5.0), (0.0, 15.0)]:
        unit = unit_at(3, bearing, rng, pose=pose)
        out = Renderer(FIELD, [unit]).render(pose, CLEAN)
        assert out.truth[0].bearing_deg == pytest.approx(bearing, abs=1e-9)
        b, g, r = cv2.split(out.image.astype(int))
        cols = np.flatnonzero(((r - np.maximum(b, g)) > 80).any(axis=0))
        u = (cols[0] + cols[-1] + 1) / 2 - 0.5
        assert math.degrees(math.atan2(CameraModel.default().cx - u, 530.0)) == pytest.approx(bearing, abs=0.25)


@pytest.mark.slow
def test_renderer_occlusion_agrees_with_line_of_sight():
    """Walls hide a post iff planning's line of sight says so (up to the post's half width)."""
    world = load_world("urban")
    rng = np.random.default_rng(7)
    checked = 0
    while checked < 40:
        c = rng.uniform([5, 5], [235, 175])
        p = c + rng.uniform(4, 30) * np.array([1.0, 0.0])
        if not (world.contains(np.array([c, p])).all()):
            continue
        pose = Pose(float(c[0]), float(c[1]), 0.0)
        out = Renderer(world, [UnitLook(1, float(p[0]), float(p[1]), "red")]).render(pose, CLEAN)
        t = out.truth[0]
        if t.line_of_sight:
            assert t.visible_fraction >= 0.3
        else:
            assert t.visible_fraction <= 0.7
        checked += 1


def test_unit_behind_the_camera_or_a_wall_is_not_visible():
    world = World.from_polygons(shapely.box(0, 0, 100, 100), [shapely.box(30, 40, 32, 60)], name="wall")
    pose = Pose(20.0, 50.0, 0.0)
    out = Renderer(world, [unit_at(1, 0.0, 20.0, pose=pose), unit_at(2, 180.0, 5.0, pose=pose),
                           unit_at(3, 20.0, 8.0, pose=pose)]).render(pose, CLEAN)
    hidden, behind, seen = out.truth
    assert not hidden.line_of_sight and hidden.visible_fraction == 0 and hidden.in_view
    assert behind.line_of_sight and not behind.in_view and behind.visible_fraction == 0
    assert seen.line_of_sight and seen.in_view and seen.visible_fraction > 0.99


# ------------------------------------------------------------------ detection

def detector(units=(), **kw) -> Detector:
    colours = {u.unit: u.colour for u in units if u.colour}
    return Detector(config=DetectorConfig(marker_offset_m=SHAPE.marker_offset, colours=colours, **kw))


@pytest.mark.parametrize("bearing", [15.0, -15.0])
def test_bearing_is_positive_to_the_left(bearing):
    pose = Pose(20.0, 50.0, 1.0)
    unit = unit_at(7, bearing, 5.0, colour=None, pose=pose)
    (d,) = detector().detect(Renderer(FIELD, [unit]).render(pose, CLEAN).image)
    assert (d.unit, d.method) == (7, "aruco")
    assert d.bearing_deg == pytest.approx(bearing, abs=0.5) and d.range_m == pytest.approx(5.0, rel=0.03)


def test_aruco_range_and_bearing_over_poses_of_the_box():
    pose = Pose(20.0, 50.0, 0.0)
    rng = np.random.default_rng(3)
    for _ in range(12):
        unit = unit_at(int(rng.integers(0, 50)), float(rng.uniform(-20, 20)), float(rng.uniform(3, 9)),
                       colour="blue", yaw=float(rng.uniform(0, math.pi / 2)), pose=pose)
        frame = Renderer(FIELD, [unit]).render(pose, Conditions(noise_sigma=2.0))
        found = [d for d in detector([unit]).detect(frame.image) if d.method == "aruco"]
        assert len(found) == 1 and found[0].unit == unit.unit
        truth = frame.truth[0]
        assert abs(found[0].bearing_deg - truth.bearing_deg) < 1.0
        assert abs(found[0].range_m - truth.range_m) < 0.05 * truth.range_m


@pytest.mark.parametrize("width, height", [(320, 240), (640, 480)])
def test_markers_are_found_within_the_derived_range_and_lost_beyond_it(width, height):
    """The range a rover trusts its camera with by default (fx × size / 16 px): inside it an
    unpainted unit at a random bearing and yaw is detected by its marker, at twice it hardly ever."""
    cam = CameraModel.default().scaled(width, height)
    detector = Detector(cam, DetectorConfig(marker_size_m=SHAPE.marker_size))
    reach = cam.marker_range_m(SHAPE.marker_size)
    assert reach == pytest.approx(cam.fx * SHAPE.marker_size / 16)
    rng = np.random.default_rng(width)

    def found(lo: float, hi: float, n: int = 30) -> float:
        hits = 0
        for _ in range(n):
            u = unit_at(40, float(rng.uniform(-0.45, 0.45) * cam.hfov_deg), float(rng.uniform(lo, hi)), None,
                        float(rng.uniform(0, 2 * math.pi)))
            frame = Renderer(open_world(), [u], cam, SHAPE, supersample=1).render(Pose(20.0, 50.0, 0.0),
                                                                                Conditions(noise_sigma=1.5))
            hits += any(d.unit == 40 and d.method == "aruco" for d in detector.detect(frame.image))
        return hits / n

    assert found(0.4 * reach, reach) >= 0.85
    assert found(2.0 * reach, 2.5 * reach) <= 0.25


def test_far_units_fall_back_to_colour_and_unconfigured_colours_are_ignored():
    pose = Pose(10.0, 50.0, 0.0)
    units = [unit_at(1, 5.0, 25.0, "yellow", pose=pose), unit_at(2, -8.0, 28.0, "green", pose=pose),
             unit_at(3, 0.0, 20.0, "magenta", pose=pose)]
    frame = Renderer(FIELD, units).render(pose, Conditions(noise_sigma=3.0))
    found = {d.unit: d for d in detector(units[:2]).detect(frame.image)}
    assert set(found) == {1, 2}
    for d, t in zip((found[1], found[2]), frame.truth):
        assert d.method == "colour" and d.range_m is None and abs(d.bearing_deg - t.bearing_deg) < 0.5


def test_a_unit_seen_by_marker_is_not_reported_again_by_colour():
    pose = Pose(10.0, 50.0, 0.0)
    unit = unit_at(9, 3.0, 4.0, "cyan", pose=pose)
    found = detector([unit]).detect(Renderer(FIELD, [unit]).render(pose, CLEAN).image)
    assert [(d.unit, d.method) for d in found] == [(9, "aruco")]


def test_an_empty_scene_gives_no_detections():
    pose = Pose(50.0, 50.0, 2.0)
    frame = Renderer(load_world("urban"), []).render(pose, Conditions(noise_sigma=6.0, gain=1.3))
    assert detector([UnitLook(k + 1, 0, 0, c) for k, c in enumerate(COLOURS)]).detect(frame.image) == []


@pytest.mark.parametrize("config, message", [
    ({"marker_size_m": 0}, "marker size"),
    ({"marker_size_m": float("nan")}, "marker size"),
    ({"dictionary": "DICT_9X9_1"}, "unknown ArUco dictionary"),
    ({"colours": {1: "purple"}}, "unknown colour"),
    ({"colours": {1: "red", 2: "red"}}, "share a colour"),
])
def test_bad_detector_settings(config, message):
    with pytest.raises(SightlinkError, match=message):
        DetectorConfig(**config)


def test_sightings_hold_a_unit_for_a_while():
    s = CameraSightings(hold_s=1.0)
    s.update([Detection(4, "aruco", 10.0, 3.0, ()), Detection(2, "colour", -5.0, None, ())], now=10.0)
    assert s.seen_units(10.5) == (2, 4)
    s.update([Detection(4, "aruco", 12.0, 3.1, ())], now=10.8)
    assert s.seen_units(11.5) == (4,) and s.current(11.5)[4].bearing_deg == 12.0
    assert s.seen_units(12.0) == ()
    assert world_yaw_deg(350.0, 15.0) == pytest.approx(5.0) and world_yaw_deg(10.0, -20.0) == pytest.approx(350.0)


# ------------------------------------------------------------------ CLI

def run(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "rover.detect", *args], capture_output=True, text=True,
                          timeout=60, env=env)


@pytest.fixture(scope="module")
def picture(tmp_path_factory) -> tuple[Path, list]:
    pose = Pose(10.0, 50.0, 0.0)
    units = [unit_at(5, 10.0, 5.0, "red", pose=pose), unit_at(6, -12.0, 24.0, "yellow", pose=pose)]
    frame = Renderer(FIELD, units).render(pose, Conditions(noise_sigma=2.0))
    path = tmp_path_factory.mktemp("img") / "view.png"
    cv2.imwrite(str(path), frame.image)
    return path, frame.truth


def test_cli_json(picture, tmp_path):
    path, truth = picture
    CameraModel.default().to_yaml(tmp_path / "cam.yaml")
    out = run(str(path), "--camera", str(tmp_path / "cam.yaml"), "--marker-size", "0.4",
              "--marker-offset", "0.25", "--colours", "5=red,6=yellow", "--json")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert list(doc) == ["detections"]
    by_unit = {d["unit"]: d for d in doc["detections"]}
    assert set(by_unit) == {5, 6}
    for d in doc["detections"]:
        assert list(d) == ["unit", "method", "bearing_deg", "range_m", "corners"] and len(d["corners"]) == 4
    assert by_unit[5]["method"] == "aruco" and by_unit[5]["range_m"] == pytest.approx(5.0, rel=0.03)
    assert by_unit[6]["method"] == "colour" and by_unit[6]["range_m"] is None
    assert by_unit[5]["bearing_deg"] == pytest.approx(truth[0].bearing_deg, abs=0.5)
    assert by_unit[6]["bearing_deg"] == pytest.approx(truth[1].bearing_deg, abs=0.5)


def test_cli_defaults_and_text_output(picture):
    path, _ = picture
    out = run(str(path))
    assert out.returncode == 0 and "unit     5  aruco" in out.stdout and "unit     6" not in out.stdout


def test_main_is_callable_in_process(picture, capsys):
    path, _ = picture
    assert main([str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["detections"][0]["unit"] == 5


@pytest.mark.parametrize("args, needle", [
    (["missing.png"], "cannot read image"),
    (["{bad}"], "not a picture"),
    (["{pic}", "--camera", "missing.yaml"], "cannot read camera file"),
    (["{pic}", "--marker-size", "-1"], "--marker-size"),
    (["{pic}", "--colours", "red"], "--colours"),
    (["{pic}", "--colours", "1=purple"], "unknown colour"),
    (["{pic}", "--dictionary", "DICT_NOPE"], "unknown ArUco dictionary"),
])
def test_cli_errors_are_one_line_and_exit_2(picture, tmp_path, args, needle):
    path, _ = picture
    (tmp_path / "bad.png").write_bytes(b"not a png")
    args = [a.replace("{pic}", str(path)).replace("{bad}", str(tmp_path / "bad.png")) for a in args]
    out = subprocess.run([sys.executable, "-m", "rover.detect", *args], capture_output=True, text=True, timeout=60,
                         cwd=tmp_path, env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "Traceback" not in out.stderr, out.stderr
    assert needle in out.stderr


def test_a_colour_cast_on_a_posts_shaded_side_is_not_another_unit():
    """Under a magenta cast a cyan post's shaded side reads as blue; it must not stand in for
    the blue unit, which is farther away and smaller."""
    pose = Pose(10.0, 50.0, 0.0)
    units = [unit_at(38, -15.5, 16.0, "cyan", yaw=0.7, pose=pose), unit_at(26, 17.9, 25.2, "blue", pose=pose)]
    cond = Conditions(gain=0.48, cast=(1.124, 0.893, 1.078), sun_yaw=3.93, motion_px=5, noise_sigma=5.1, seed=1)
    frame = Renderer(FIELD, units).render(pose, cond)
    found = {d.unit: d for d in detector(units).detect(frame.image)}
    assert set(found) == {26, 38}
    for t in frame.truth:
        assert abs(found[t.unit].bearing_deg - t.bearing_deg) < 1.0
