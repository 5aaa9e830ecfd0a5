"""BonnMotion scenarios as BonnMotion writes them (sim.mobility.read_movements).

The files in tests/data/bonnmotion were written by BonnMotion itself (see the README there).
References here are independent of the reader: gzip + split for the numbers, shapely for
whether a walk stays in free space and where it enters an obstacle.
"""

from __future__ import annotations

import gzip
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Point

import sim.mobility as mobility
from planning.errors import SightlinkError
from planning.inputs import read_gzip_text
from planning.loaders import load_world
from sim.mobility import Movement, check_movements, read_movements, write_movements
from tests.helpers import random_world

DATA = Path(__file__).parent / "data" / "bonnmotion"


def raw_rows(path: Path, width: int) -> list[np.ndarray]:
    """The numbers of each unit's line, read without the code under test."""
    lines = [ln for ln in gzip.open(path, "rt").read().splitlines() if ln.strip() and not ln.startswith("#")]
    return [np.array(ln.split(), float).reshape(-1, width) for ln in lines]


def test_a_2d_file_as_bonnmotion_writes_it_is_read_and_accepted():
    path = DATA / "field-rw2d.movements.gz"
    got = read_movements(path, world=load_world("field"))
    want = raw_rows(path, 3)
    assert [m.node for m in got] == list(range(len(want)))
    for m, w in zip(got, want):
        assert np.array_equal(m.waypoints, w)


def test_a_3d_file_is_detected_not_misread_as_2d_triples():
    path = DATA / "field-rw3d.movements.gz"
    assert gzip.open(path, "rt").readline().strip() == "#3D"
    want = raw_rows(path, 4)
    # the trap: line 2 holds 24 numbers, which also split into 8 (t, x, y) triples
    assert len(want[1]) * 4 == 24
    got = read_movements(path, world=load_world("field"))
    assert len(got) == len(want)
    for m, w in zip(got, want):
        assert np.array_equal(m.waypoints, w[:, :3])  # t, x, y; z dropped


def copy_scenario(tmp_path: Path, name: str, params: str | None, drop_marker: bool = False) -> Path:
    text = gzip.open(DATA / f"{name}.movements.gz", "rt").read()
    if drop_marker:
        text = "".join(ln + "\n" for ln in text.splitlines() if ln.strip() != "#3D")
    out = tmp_path / f"{name}.movements.gz"
    with gzip.open(out, "wt") as f:
        f.write(text)
    if params is not None:
        (tmp_path / f"{name}.params").write_text(params)
    return out


def test_dimension_comes_from_the_params_when_the_marker_line_is_missing(tmp_path):
    want = raw_rows(DATA / "field-rw3d.movements.gz", 4)
    params = (DATA / "field-rw3d.params").read_text()
    path = copy_scenario(tmp_path, "field-rw3d", params, drop_marker=True)
    got = read_movements(path)
    assert [m.waypoints.shape for m in got] == [(len(w), 3) for w in want]
    # an older .params without J= gives the depth z: 3-D as well
    older = "\n".join(ln for ln in params.splitlines() if not ln.startswith("J="))
    (tmp_path / "field-rw3d.params").write_text(older)
    assert [m.waypoints.shape for m in read_movements(path)] == [(len(w), 3) for w in want]


def test_3d_data_without_any_mark_is_refused_not_guessed(tmp_path):
    path = copy_scenario(tmp_path, "field-rw3d", None, drop_marker=True)
    with pytest.raises(SightlinkError, match=r"line 1: 40 numbers, expected \(t, x, y\) waypoints \(a 3-D file"):
        read_movements(path)


def test_marker_and_params_that_disagree_are_refused(tmp_path):
    params = (DATA / "field-rw3d.params").read_text().replace("J=3D", "J=2D")
    path = copy_scenario(tmp_path, "field-rw3d", params)
    with pytest.raises(SightlinkError, match="#3D but its .params says J=2D"):
        read_movements(path)


def parse_refusal(message: str) -> tuple[int, float, str]:
    m = re.search(r"unit (\d+) \(line \d+\) .*?obstacle '([^']+)' at t = ([0-9.e+-]+) s", message)
    assert m, message
    return int(m.group(1)), float(m.group(3)), m.group(2)


def test_bonnmotion_units_walking_through_buildings_are_refused_with_unit_time_and_obstacle():
    world = load_world("urban")
    path = DATA / "urban-rw2d.movements.gz"
    with pytest.raises(SightlinkError) as err:
        read_movements(path, world=world)
    unit, t, name = parse_refusal(str(err.value))
    rows = raw_rows(path, 3)
    ob = next(o for o, p in zip(world.obstacles, world.obstacle_properties) if p.get("name") == name)
    at = Movement(unit, rows[unit]).position(t)
    assert ob.buffer(1e-3).contains(Point(at)), (unit, t, name, at)


def test_a_walk_between_two_free_waypoints_through_a_building_is_refused(tmp_path):
    world = load_world("urban")
    ob = world.obstacles[0]
    name = world.obstacle_properties[0]["name"]
    c = np.array(ob.centroid.coords[0])
    # two free points on either side of the building, found by walking out from its centre
    a, b = c.copy(), c.copy()
    while not world.contains(a[None])[0] or ob.buffer(1.0).contains(Point(a)):
        a[0] -= 0.5
    while not world.contains(b[None])[0] or ob.buffer(1.0).contains(Point(b)):
        b[0] += 0.5
    assert world.contains(np.array([a, b])).all()
    path = tmp_path / "walk.movements.gz"
    write_movements(path, [Movement(0, np.array([[0.0, *a], [100.0, *b], [130.0, *b]]))])
    with pytest.raises(SightlinkError) as err:
        read_movements(path, world=world)
    unit, t, got = parse_refusal(str(err.value))
    line = LineString([a, b])
    enter = min(line.project(Point(p)) for p in line.intersection(ob).coords) / line.length
    assert (unit, got) == (0, name)
    assert t == pytest.approx(100.0 * enter, abs=1e-3)
    assert "walks into" in str(err.value)
    # without a world the same file reads fine: the check is the world's, not the format's
    assert len(read_movements(path)) == 1


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 50), pts=st.lists(st.tuples(st.floats(1, 99), st.floats(1, 99)), min_size=2, max_size=8))
def test_check_matches_shapely_on_random_walks(seed, pts):
    world = random_world(seed, n_obstacles=6)
    w = np.array([[10.0 * k, x, y] for k, (x, y) in enumerate(pts)])
    free = world.free_space
    legs_ok = all(free.covers(LineString([p, q]) if (p != q).any() else Point(p))
                  for p, q in zip(w[:-1, 1:], w[1:, 1:]))
    points_ok = all(free.covers(Point(p)) for p in w[:, 1:])
    try:
        check_movements(world, [Movement(3, w)], "walk")
        refused = False
    except SightlinkError as exc:
        refused = True
        assert "unit 3" in str(exc) and " at t = " in str(exc)
    assert refused == (not (legs_ok and points_ok))


def test_round_trip_through_gzip(tmp_path):
    world = random_world(2, n_obstacles=4)
    ms = mobility.random_waypoint(world, 3, 120.0, seed=5)
    path = tmp_path / "rw.movements.gz"
    write_movements(path, ms)
    assert gzip.open(path, "rt").read() == mobility.format_movements(ms)
    assert read_movements(path, world=world) == ms


def test_gzip_limits_apply_to_the_unpacked_stream(tmp_path, monkeypatch):
    path = tmp_path / "big.movements.gz"
    with gzip.open(path, "wt") as f:  # 2 MB of text that packs into a few kB
        f.write(("0.0 1.0 1.0 " * 1000 + "\n") * 170)
    assert os.path.getsize(path) < 64 << 10
    monkeypatch.setattr(mobility, "MAX_MOVEMENTS_BYTES", 1 << 20)
    with pytest.raises(SightlinkError, match="unpacks to more than 1048576 bytes"):
        read_movements(path)


def test_bad_gzip_files_get_one_clear_message(tmp_path):
    good = gzip.compress(b"0 1 1 5 2 2\n")
    cases = {"truncated.movements.gz": good[:-6], "plain.movements.gz": b"0 1 1\n",
             "corrupt.movements.gz": good[:12] + b"\xff" * 8 + good[20:]}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(SightlinkError, match=re.escape(str(tmp_path / name))):
            read_movements(tmp_path / name)
    fifo = tmp_path / "fifo.movements.gz"
    os.mkfifo(fifo)
    with pytest.raises(SightlinkError, match="FIFO"):
        read_movements(fifo)
    with pytest.raises(SightlinkError, match="NAME.movements.gz"):
        read_movements(tmp_path / "walk.txt")


def test_concatenated_gzip_members_read_as_one_stream(tmp_path):
    path = tmp_path / "cat.movements.gz"
    path.write_bytes(gzip.compress(b"0 1 1 5 2 2\n") + gzip.compress(b"0 3 3 5 4 4\n"))
    assert read_gzip_text(path, what="movements", max_bytes=1 << 20, max_inflated=1 << 20) == \
        "0 1 1 5 2 2\n0 3 3 5 4 4\n"
    assert len(read_movements(path)) == 2


def test_mission_refuses_a_scenario_that_walks_through_a_building(tmp_path):
    from sim.mission import FIRST_UNIT, MissionSpec, unit_motion

    world = load_world("urban")
    path = tmp_path / "urban-rw2d.movements.gz"
    shutil.copy(DATA / "urban-rw2d.movements.gz", path)
    spec = MissionSpec(units=3, mobility=str(path))
    with pytest.raises(SightlinkError, match="obstacle 'urban-"):
        unit_motion(world, spec)
    ok = MissionSpec(world="field", units=2, mobility=str(DATA / "field-rw3d.movements.gz"))
    got = unit_motion(load_world("field"), ok)
    assert [m.node for m in got] == [FIRST_UNIT, FIRST_UNIT + 1]
    assert np.array_equal(got[1].waypoints, raw_rows(DATA / "field-rw3d.movements.gz", 4)[1][:, :3])
