"""QGroundControl plans a rover can fly (groundstation.qgc and the commands' --qgc-plan).

Every plan the CLI writes is read back by MAVSDK's own QGroundControl importer
(`mission_raw.import_qgroundcontrol_mission`, connected to the simulated vehicle), and its
items and fence are checked against the world with shapely, independently of the writer.
One plan is then uploaded and flown in AUTO by the simulated vehicle, the fence enabled.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Point

from groundstation.qgc import legs_clear, thin_path
from planning.loaders import load_world
from tests.helpers import ROOT, random_world, run_main, stop_processes

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.mission_raw import MissionRaw  # noqa: E402

NAV_WAYPOINT, DO_JUMP, FENCE_INCLUSION, FENCE_EXCLUSION = 16, 177, 5001, 5002
WP = 3.0


def _port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture(scope="module")
def vehicle():
    """The simulated vehicle (home at urban's origin) and a MAVSDK ground station connected to it."""
    port = _port()
    proc = subprocess.Popen([sys.executable, "-m", "sim.cli", "vehicle", "--home", "45.42,-75.7,65",
                             "--listen", f"tcp:127.0.0.1:{port}", "--speedup", "10", "--arm-delay", "0"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    end = time.monotonic() + 20
    system = None
    while system is None and time.monotonic() < end:
        sdk.add_any_connection(f"tcpout://127.0.0.1:{port}")
        system = sdk.first_autopilot(3.0)
    assert system is not None, stop_processes([proc])
    yield sdk, system
    sdk.destroy()
    stop_processes([proc])


def imported(vehicle, path: str):
    return MissionRaw(vehicle[1]).import_qgroundcontrol_mission(str(path))


def local(world, item) -> np.ndarray:
    return world.from_geo(np.array([[item.x * 1e-7, item.y * 1e-7]]))[0]


def check_plan(world, vehicle, path: str, *, home, patrol=False):
    """Import with MAVSDK; return the waypoints (local metres). Asserts the plan's shape."""
    data = imported(vehicle, path)
    items = data.mission_items
    # MAVSDK puts the planned home first (sequence 0); our own items follow
    np.testing.assert_allclose(local(world, items[0]), home, atol=0.02)
    nav = [it for it in items[1:] if it.command == NAV_WAYPOINT]
    jumps = [it for it in items[1:] if it.command == DO_JUMP]
    assert len(nav) + len(jumps) == len(items) - 1 and nav
    wps = np.array([local(world, it) for it in nav])
    assert np.hypot(*(wps[0] - home)) > 0.5, "the first waypoint repeats home"
    legs = np.vstack([np.asarray(home)[None], wps])
    # MAVLink carries degrees × 1e7 as integers: positions come back within about 1 cm
    free = world.free_space.buffer(0.02)
    for a, b in zip(legs[:-1], legs[1:]):
        assert free.covers(LineString([a, b])), (path, a, b)
    lengths = np.hypot(*np.diff(legs, axis=0).T)
    if patrol:
        assert len(jumps) == 1 and items[-1].command == DO_JUMP
        target, repeat = int(jumps[0].param1), jumps[0].param2
        assert repeat == -1 and 1 <= target < len(items) - 1
        # the tour ends where the jump's target leg starts: the loop is closed
        np.testing.assert_allclose(wps[-1], local(world, items[target - 1]), atol=0.05)
    else:
        assert not jumps
    # the fence: the boundary included, every obstacle excluded, vertex for vertex
    fence = data.geofence_items
    polys, k = [], 0
    while k < len(fence):
        n = int(fence[k].param1)
        polys.append((fence[k].command, np.array([local(world, it) for it in fence[k:k + n]])))
        assert all(it.command == fence[k].command for it in fence[k:k + n])
        k += n
    assert [c for c, _ in polys] == [FENCE_INCLUSION] + [FENCE_EXCLUSION] * len(world.obstacles)
    rings = [world.boundary, *world.obstacles]
    for (_, got), poly in zip(polys, rings):
        want = np.asarray(poly.exterior.coords)[:-1]
        np.testing.assert_allclose(got, want, atol=0.02)
    return wps, lengths


def test_relay_chain_writes_one_flyable_plan_per_relay(tmp_path, vehicle):
    world = load_world("urban")
    out_dir = tmp_path / "chain"
    proc = run_main("relay-chain", "urban", "--operator", "10,10", "--unit", "230,170", "--relays", "3",
                    "--grid", "15", "--json", "--qgc-plan", str(out_dir))
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    relays = np.array(out["relays"]).reshape(-1, 2)
    plans = out["qgc_plans"]
    assert [p["vehicle"] for p in plans] == [f"relay-{k + 1}" for k in range(len(relays))]
    assert sorted(Path(p["file"]).name for p in plans) == sorted(f.name for f in out_dir.iterdir())
    for p, r in zip(plans, relays):
        wps, lengths = check_plan(world, vehicle, p["file"], home=(10, 10))
        np.testing.assert_allclose(wps[-1], r, atol=0.05)  # each vehicle ends at its own relay position
        assert (lengths < WP).sum() == p["short_legs"] == 0
        assert len(wps) == p["waypoints"]


def test_relay_tree_plans_and_a_single_file_needs_a_single_vehicle(tmp_path, vehicle):
    world = load_world("urban")
    proc = run_main("relay-tree", "urban", "--operator", "10,10", "--unit", "230,170", "--unit", "200,20",
                    "--relays", "2", "--grid", "30", "--json", "--qgc-plan", str(tmp_path / "tree"),
                    "--wp-radius", "4")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for p, r in zip(out["qgc_plans"], np.array(out["relays"]).reshape(-1, 2)):
        wps, lengths = check_plan(world, vehicle, p["file"], home=(10, 10))
        np.testing.assert_allclose(wps[-1], r, atol=0.05)
        assert (lengths < 4.0).sum() == p["short_legs"]
    if len(out["qgc_plans"]) > 1:
        proc = run_main("relay-tree", "urban", "--operator", "10,10", "--unit", "230,170", "--unit", "200,20",
                        "--relays", "2", "--grid", "30", "--qgc-plan", str(tmp_path / "one.plan"))
        assert proc.returncode == 2 and "give a directory" in proc.stderr


@pytest.mark.slow
def test_plan_path_legs_are_thinned_to_wp_radius_and_home_is_not_repeated(tmp_path, vehicle):
    world = load_world("urban")
    plan = tmp_path / "path.plan"
    proc = run_main("plan-path", "urban", "--start", "10,10,0", "--goal", "230,170,4", "--method", "rrtstar",
                    "--iterations", "1500", "--seed", "3", "--radius", "0.5", "--json", "--qgc-plan", str(plan))
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["found"]
    path = np.array(out["path"])[:, :2]
    before = np.hypot(*np.diff(path, axis=0).T)
    assert (before < WP).mean() > 0.5  # the sampled path itself: most legs would be skipped
    wps, lengths = check_plan(world, vehicle, str(plan), home=(10, 10))
    assert out["qgc_plans"][0]["short_legs"] == (lengths < WP).sum() == 0
    np.testing.assert_allclose(wps[-1], path[-1], atol=0.05)
    # the thinned legs keep the 0.5 m the path was planned with, and follow it within WP / 2
    line = LineString(path)
    obstacles = shapely.union_all([*world.obstacles, world.boundary.exterior])
    for a, b in zip(np.vstack([[10, 10], wps])[:-1], wps):
        leg = LineString([a, b])
        assert obstacles.distance(leg) >= 0.5 - 1e-6
        samples = leg.interpolate(np.linspace(0, 1, 20), normalized=True)
        assert max(line.distance(p) for p in samples) <= WP / 2 + 1e-6


def test_place_writes_a_patrol_that_repeats_and_static_plans(tmp_path, vehicle):
    world = load_world("urban")
    units = ["123,171", "35,171", "75,76", "132,5", "181,97", "79,142"]
    flags = [f"--unit={u}" for u in units]
    proc = run_main("place", "urban", *flags, "--vehicles", "2", "--home", "10,10", "--json",
                    "--qgc-plan", str(tmp_path / "place"))
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["case"] == "patrol"
    plans = out["qgc_plans"]
    assert [p["patrol"] for p in plans].count(True) == 1
    for p in plans:
        wps, lengths = check_plan(world, vehicle, p["file"], home=(10, 10), patrol=p["patrol"])
        assert (lengths < WP).sum() == p["short_legs"]
    # vehicles from a state file: their ids name the plans, their positions are the homes
    state = tmp_path / "state.json"
    state.write_text(json.dumps({"vehicles": [{"id": "rover-a", "x": 10, "y": 10}, {"id": "rover-b", "x": 230, "y": 10}],
                                 "units": [{"x": float(u.split(",")[0]), "y": float(u.split(",")[1])} for u in units]}))
    proc = run_main("place", "urban", "--state", str(state), "--json", "--qgc-plan", str(tmp_path / "fleet"))
    assert proc.returncode == 0, proc.stderr
    names = {p["vehicle"]: p for p in json.loads(proc.stdout)["qgc_plans"]}
    assert set(names) <= {"rover-a", "rover-b"} and names
    homes = {"rover-a": (10, 10), "rover-b": (230, 10)}
    for name, p in names.items():
        assert Path(p["file"]).name == f"{name}.plan"
        check_plan(world, vehicle, p["file"], home=homes[name], patrol=p["patrol"])


def test_place_plans_need_a_start_and_an_origin(tmp_path):
    proc = run_main("place", "urban", "--unit=123,171", "--vehicles", "2", "--qgc-plan", str(tmp_path / "x"))
    assert proc.returncode == 2 and "--home" in proc.stderr
    world = random_world(40, n_obstacles=2)
    path = tmp_path / "w.geojson"
    path.write_text(json.dumps(world.to_geojson()))
    proc = run_main("plan-path", str(path), "--start", "1,1,0", "--goal", "99,99", "--vehicle", "point",
                    "--iterations", "400", "--qgc-plan", str(tmp_path / "p.plan"))
    assert proc.returncode == 2 and "origin" in proc.stderr


def _collision_free_path(world, rng):
    """A shortest path between two random free points (visibility graph, 0.5 m clearance),
    densified with sub-metre steps as a sampled planner would hand it over."""
    from groundstation.qgc import free_path

    for _ in range(50):
        a, b = rng.uniform(2, 98, (2, 2))
        if not world.contains(np.array([a, b])).all():
            continue
        path = free_path(world, a, b, clearance=0.5)
        if path is None or len(path) < 3:
            continue
        line = LineString(path)
        dense = np.array([line.interpolate(d).coords[0] for d in np.arange(0, line.length, 0.4)] + [path[-1]])
        if legs_clear(world, dense[:-1], dense[1:]).all():  # a path that grazes a corner may not survive rounding
            return dense
    return None


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 40), wp=st.sampled_from([1.0, 2.0, 3.0, 5.0]))
def test_thinned_paths_stay_free_and_near_the_checked_path(seed, wp):
    world = random_world(seed, n_obstacles=6)
    path = _collision_free_path(world, np.random.default_rng(seed))
    if path is None:
        return
    t = thin_path(world, path, wp)
    pts = t.points
    np.testing.assert_allclose(pts[0], path[0])
    np.testing.assert_allclose(pts[-1], path[-1], atol=1e-9)
    line = LineString(path)
    free = world.free_space.buffer(1e-7)
    lengths = np.hypot(*np.diff(pts, axis=0).T)
    for a, b in zip(pts[:-1], pts[1:]):
        leg = LineString([a, b])
        assert free.covers(leg)
        far = max(line.distance(Point(p)) for p in leg.interpolate(np.linspace(0, 1, 25), normalized=True))
        assert far <= wp / 2 + 1e-6
    assert (lengths < wp).sum() == t.short_legs
    # only a leg that no allowed chord could lengthen is short: the sampled path had many
    assert t.short_legs <= max(1, len(pts) // 2)
    assert len(pts) < len(path)


@pytest.mark.slow
def test_a_relay_plan_is_flown_in_auto_inside_its_fence(tmp_path):
    """Import a relay's plan with MAVSDK, upload mission and fence to the simulated vehicle standing
    at the plan's home, fly it in AUTO with the fence and simple avoidance on (FENCE_MARGIN
    2 m): every waypoint is reached (within WP_RADIUS 3 m), the vehicle ends at its relay
    position, and it never enters an obstacle (watched by a second, independent MAVLink client)."""
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.param import Param
    from pymavlink import mavutil

    world = load_world("urban")
    proc = run_main("relay-chain", "urban", "--operator", "10,10", "--unit", "230,170", "--relays", "3",
                    "--grid", "15", "--json", "--qgc-plan", str(tmp_path / "chain"))
    assert proc.returncode == 0, proc.stderr
    entry = max(json.loads(proc.stdout)["qgc_plans"], key=lambda p: p["waypoints"])
    lat, lon = world.to_geo(np.array([[10.0, 10.0]]))[0]
    control, watch = _port(), _port()
    sim = subprocess.Popen([sys.executable, "-m", "sim.cli", "vehicle", "--home", f"{lat},{lon},65",
                            "--listen", f"tcp:127.0.0.1:{control}", "--listen", f"tcp:127.0.0.1:{watch}",
                            "--speedup", "10", "--arm-delay", "0", "--wp-radius", "3", "--heading", "90"],
                           cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    sdk = None
    try:
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        system, end = None, time.monotonic() + 20
        while system is None and time.monotonic() < end:
            sdk.add_any_connection(f"tcpout://127.0.0.1:{control}")
            system = sdk.first_autopilot(3.0)
        assert system is not None
        observer = mavutil.mavlink_connection(f"tcp:127.0.0.1:{watch}")
        assert observer.wait_heartbeat(timeout=10)
        mission = MissionRaw(system)
        data = mission.import_qgroundcontrol_mission(entry["file"])
        mission.upload_geofence(data.geofence_items)
        mission.upload_mission(data.mission_items)
        Param(system).set_param_int("FENCE_ENABLE", 1)
        Action(system).arm()
        mission.start_mission()
        reached, inside, positions = set(), [], []
        last = len(data.mission_items) - 1
        end = time.monotonic() + 120
        while last not in reached and time.monotonic() < end:
            msg = observer.recv_match(type=["MISSION_ITEM_REACHED", "GLOBAL_POSITION_INT", "FENCE_STATUS"],
                                      blocking=True, timeout=1)
            if msg is None:
                continue
            if msg.get_type() == "MISSION_ITEM_REACHED":
                reached.add(msg.seq)
            elif msg.get_type() == "GLOBAL_POSITION_INT":
                xy = world.from_geo(np.array([[msg.lat * 1e-7, msg.lon * 1e-7]]))[0]
                positions.append(xy)
                inside.append(bool(world.obstacle_index(xy[None])[0] >= 0))
            elif msg.get_type() == "FENCE_STATUS":
                assert not msg.breach_status, "the vehicle breached its fence"
        assert reached >= set(range(1, last + 1)), (reached, last)
        settle = time.monotonic() + 2.0  # positions come at a few Hz: read where it stopped
        while time.monotonic() < settle:
            msg = observer.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.5)
            if msg is not None:
                positions.append(world.from_geo(np.array([[msg.lat * 1e-7, msg.lon * 1e-7]]))[0])
        assert positions and not any(inside)
        goal = local(world, data.mission_items[-1])
        assert np.hypot(*(positions[-1] - goal)) <= 3.0 + 0.5
    finally:
        if sdk is not None:
            sdk.destroy()
        stop_processes([sim])
