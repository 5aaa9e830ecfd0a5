"""Parity: the rover simulator and real ArduPilot Rover SITL answer the same raw MAVLink probes.

Every test runs on each `backend` (tests/sitl/conftest.py) with the same probe and the same
assertions; the ArduPilot case is skipped unless ARDUPILOT_SITL_BIN is set. The probes talk
raw pymavlink, not rover.autopilot, so they check the vehicle and nothing of ours. Distances
use a haversine written here; rates are measured in the vehicle's own clock (time_boot_ms),
since SITL's rates follow simulated time.
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time

import pytest
from pymavlink import mavutil

from backends import wait_ready_to_arm

mav = mavutil.mavlink
pytestmark = pytest.mark.slow

INITIALISING, MANUAL, HOLD, RTL, GUIDED = 16, 0, 4, 11, 15
R = 6371008.8


def haversine(a, b) -> float:
    (lat1, lon1), (lat2, lon2) = a, b
    p1, p2 = math.radians(lat1), math.radians(lat2)
    h = (math.sin((p2 - p1) / 2) ** 2
         + math.cos(p1) * math.cos(p2) * math.sin(math.radians(lon2 - lon1) / 2) ** 2)
    return 2 * R * math.asin(math.sqrt(h))


def offset(home, east, north):
    lat, lon = home
    return (lat + math.degrees(north / R), lon + math.degrees(east / (R * math.cos(math.radians(lat)))))


def local(home, lat, lon):
    return (math.radians(lon - home[1]) * R * math.cos(math.radians(home[0])),
            math.radians(lat - home[0]) * R)


class Probe:
    """A raw MAVLink client; as the GCS (system 255) it sends heartbeats while `beating`."""

    def __init__(self, address: str, *, system: int = 255, beating: bool = True):
        self.conn = mavutil.mavlink_connection(address, source_system=system,
                                               source_component=mav.MAV_COMP_ID_MISSIONPLANNER)
        self.beating = beating
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.texts: list[str] = []  # every STATUSTEXT seen, whatever was waited for
        self._thread = threading.Thread(target=self._beat, daemon=True)
        self._thread.start()
        self.hb = self.recv("HEARTBEAT", 60, lambda m: m.type == mav.MAV_TYPE_GROUND_ROVER)
        self.target = self.hb.get_srcSystem()

    def _beat(self) -> None:
        while not self._stop.wait(0.2):  # often enough for any speed-up used here
            if self.beating:
                self.send(self.conn.mav.heartbeat_encode(mav.MAV_TYPE_GCS,
                                                         mav.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def send(self, msg) -> None:
        with self._lock:
            self.conn.mav.send(msg)

    def recv(self, types, timeout: float, cond=lambda m: True):
        """The first message of `types` that meets `cond` within `timeout` s, else None."""
        deadline = time.monotonic() + timeout
        types = [types] if isinstance(types, str) else list(types)
        while (left := deadline - time.monotonic()) > 0:
            msg = self.conn.recv_match(type=types + ["STATUSTEXT"], blocking=True,
                                       timeout=min(left, 0.5))
            if msg is not None and msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            if msg is not None and msg.get_type() in types and cond(msg):
                return msg
        return None

    def drain(self) -> None:
        """Drop what is already queued, so the next message read is current."""
        while (msg := self.conn.recv_match(blocking=False)) is not None:
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)

    def command(self, command: int, *params: float, timeout: float = 10.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.conn.mav.command_long_encode(self.target, 1, command, 0, *p))
        return self.recv("COMMAND_ACK", timeout, lambda m: m.command == command)

    def set_mode(self, mode: int):
        return self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def mode(self, timeout: float = 10.0) -> int:
        return self.recv("HEARTBEAT", timeout, lambda m: m.type == mav.MAV_TYPE_GROUND_ROVER).custom_mode

    def wait_mode(self, mode: int, timeout: float):
        return self.recv("HEARTBEAT", timeout, lambda m: m.type == mav.MAV_TYPE_GROUND_ROVER
                         and m.custom_mode == mode)

    def param_set(self, name: str, value: float):
        self.send(self.conn.mav.param_set_encode(self.target, 1, name.encode(), value,
                                                 mav.MAV_PARAM_TYPE_REAL32))
        return self.recv("PARAM_VALUE", 10, lambda m: m.param_id == name)

    def param_read(self, name: str, timeout: float = 10.0):
        self.send(self.conn.mav.param_request_read_encode(self.target, 1, name.encode(), -1))
        return self.recv("PARAM_VALUE", timeout, lambda m: m.param_id == name)

    def rates(self, msg_type: str, seconds: float) -> float:
        """Messages per second of vehicle time over `seconds` of it."""
        first = self.recv(msg_type, 10)
        stamps = [first.time_boot_ms]
        while stamps[-1] - stamps[0] < seconds * 1000:
            stamps.append(self.recv(msg_type, 10).time_boot_ms)
        return (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1000.0)

    def goto(self, lat: float, lon: float) -> None:
        mask = 0b0000111111111000  # position only
        self.send(self.conn.mav.set_position_target_global_int_encode(
            0, self.target, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask,
            round(lat * 1e7), round(lon * 1e7), 0, 0, 0, 0, 0, 0, 0, 0, 0))

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.conn.close()


@pytest.fixture
def probes():
    opened: list[Probe] = []

    def open_probe(address: str, **kwargs) -> Probe:
        probe = Probe(address, **kwargs)
        opened.append(probe)
        return probe

    yield open_probe
    for probe in opened:
        probe.close()


def observer(probes, vehicle) -> Probe:
    """The independent second client; not a GCS for the failsafe (system 250, no heartbeats)."""
    return probes(vehicle.observer_address, system=250, beating=False)


def fast_position(probe: Probe, hz: int = 10) -> None:
    probe.send(probe.conn.mav.request_data_stream_encode(probe.target, 1,
                                                         mav.MAV_DATA_STREAM_POSITION, hz, 1))
    probe.send(probe.conn.mav.request_data_stream_encode(probe.target, 1,
                                                         mav.MAV_DATA_STREAM_EXTRA2, hz, 1))


def ready_guided_armed(probes, vehicle) -> tuple[Probe, Probe]:
    gcs = probes(vehicle.address)
    wait_ready_to_arm(vehicle.observer_address, timeout=180)
    assert gcs.set_mode(GUIDED).result == mav.MAV_RESULT_ACCEPTED
    ack = gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
    eye = observer(probes, vehicle)
    fast_position(eye)
    return gcs, eye


def position(eye: Probe):
    """The next (lat, lon) and ground speed the observer hears."""
    m = eye.recv("GLOBAL_POSITION_INT", 10)
    return (m.lat / 1e7, m.lon / 1e7), math.hypot(m.vx, m.vy) / 100.0


def wait_stopped(eye: Probe, timeout: float):
    eye.drain()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        p, speed = position(eye)
        if speed < 0.05:
            return p
    raise AssertionError("the vehicle did not stop")


# --------------------------------------------------------------------------- boot
def test_initialising_then_manual_and_arming_waits_for_the_estimate(backend, vehicles, probes):
    options = {"boot_time": 4.0, "arm_delay": 30.0} if backend == "sim" else {}
    vehicle = vehicles(**options)
    gcs = probes(vehicle.address)
    modes = [gcs.hb.custom_mode]
    while modes[-1] != MANUAL and len(modes) < 200:
        modes.append(gcs.mode())
    assert modes[0] == INITIALISING
    assert set(modes) == {INITIALISING, MANUAL}
    # Arming in GUIDED is tried until accepted, and every refusal names its reason in an
    # "Arm: ..." text. Real ArduPilot (4.8-dev SITL, rover.parm, speed-up 5) refuses first
    # for the sensors still settling (accels, gyros, battery) and was seen to accept arming
    # in GUIDED with EKF flags 0xA7: constant-position mode, no absolute horizontal position.
    # So the estimate is asserted on the simulator only, whose --arm-delay holds it back well
    # past boot and refuses with "Need Position Estimate" meanwhile. (The daemon does not
    # rely on either: it refuses orders while it has no position.)
    assert gcs.set_mode(GUIDED).result == mav.MAV_RESULT_ACCEPTED
    deadline = time.monotonic() + 180
    refusals = 0
    while True:
        assert time.monotonic() < deadline, gcs.texts
        ack = gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack is not None, gcs.texts
        if ack.result == mav.MAV_RESULT_ACCEPTED:
            break
        refusals += 1
        gcs.recv("STATUSTEXT", 1, lambda m: m.text.startswith("Arm"))
    if refusals:
        assert any(t.startswith("Arm") for t in gcs.texts), gcs.texts
    if backend == "sim":
        assert refusals and any("Need Position Estimate" in t for t in gcs.texts), gcs.texts
        report = gcs.recv("EKF_STATUS_REPORT", 5)
        assert report is not None and report.flags & mav.EKF_POS_HORIZ_ABS
        assert not report.flags & mav.EKF_CONST_POS_MODE


# --------------------------------------------------------------------------- streams
def test_default_streams_are_1_hz_until_a_rate_is_requested(vehicles, probes):
    vehicle = vehicles()
    gcs = probes(vehicle.address)
    assert 0.6 < gcs.rates("GLOBAL_POSITION_INT", 6) < 1.5
    fast_position(gcs, 5)
    gcs.recv("GLOBAL_POSITION_INT", 5)
    assert 3.5 < gcs.rates("GLOBAL_POSITION_INT", 4) < 6.5
    ack = gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 250_000)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    assert 3.0 < gcs.rates("ATTITUDE", 4) < 5.5
    # rates are per link: the observer still gets the default
    eye = observer(probes, vehicle)
    assert 0.6 < eye.rates("GLOBAL_POSITION_INT", 5) < 1.5


# --------------------------------------------------------------------------- parameters
def test_parameter_protocol(vehicles, probes):
    vehicle = vehicles()
    gcs = probes(vehicle.address)
    value = gcs.param_read("WP_RADIUS")
    assert value is not None and value.param_value == pytest.approx(3.0)  # rover.parm
    assert value.param_count > 10
    for name in ("FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "FS_ACTION", "MAV_GCS_SYSID", "FENCE_ENABLE",
                 "FENCE_ACTION", "FENCE_TYPE", "FENCE_MARGIN", "CRUISE_SPEED", "WP_SPEED"):
        assert gcs.param_read(name) is not None, name
    assert gcs.param_read("FS_ACTION").param_value == 2           # Hold
    assert gcs.param_read("MAV_GCS_SYSID").param_value == 255
    assert gcs.param_set("WP_RADIUS", 1.5).param_value == pytest.approx(1.5)
    assert gcs.param_read("WP_RADIUS").param_value == pytest.approx(1.5)
    # an unknown name gets no PARAM_VALUE (this ArduPilot has no SYSID_MYGCS any more)
    for name in ("SYSID_MYGCS", "NO_SUCH_PARAM"):
        gcs.send(gcs.conn.mav.param_request_read_encode(gcs.target, 1, name.encode(), -1))
        assert gcs.recv("PARAM_VALUE", 3, lambda m, n=name: m.param_id == n) is None


# --------------------------------------------------------------------------- GUIDED
def test_guided_counts_a_short_turning_order_reached_within_wp_radius(vehicles, probes):
    vehicle = vehicles()
    gcs, eye = ready_guided_armed(probes, vehicle)
    radius = gcs.param_read("WP_RADIUS").param_value
    eye.drain()
    start, _ = position(eye)
    target = offset(start, east=5.0, north=-1.0)  # beside and behind: it must turn
    gcs.goto(*target)
    reached = gcs.recv("MISSION_ITEM_REACHED", 60)
    assert reached is not None and reached.seq == 0
    stop = wait_stopped(eye, 30)
    assert 1.0 < haversine(stop, target) < radius + 0.5  # stopped short, as the real one
    assert eye.mode() == GUIDED
    time.sleep(1.0)
    assert haversine(position(eye)[0], stop) < 0.3  # and stays there


# --------------------------------------------------------------------------- fence
def fence_square(gcs: Probe, home, half: float) -> list:
    corners = [offset(home, e, n) for e, n in ((-half, -half), (half, -half), (half, half),
                                               (-half, half))]
    gcs.send(gcs.conn.mav.mission_count_encode(gcs.target, 1, len(corners), mav.MAV_MISSION_TYPE_FENCE))
    for _ in corners:
        req = gcs.recv(["MISSION_REQUEST_INT", "MISSION_REQUEST"], 10,
                       lambda m: m.mission_type == mav.MAV_MISSION_TYPE_FENCE)
        assert req is not None
        lat, lon = corners[req.seq]
        gcs.send(gcs.conn.mav.mission_item_int_encode(
            gcs.target, 1, req.seq, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
            0, 1, len(corners), 0, 0, 0, round(lat * 1e7), round(lon * 1e7), 0,
            mav.MAV_MISSION_TYPE_FENCE))
    ack = gcs.recv("MISSION_ACK", 10, lambda m: m.mission_type == mav.MAV_MISSION_TYPE_FENCE)
    assert ack is not None and ack.type == mav.MAV_MISSION_ACCEPTED
    return corners


def test_fence_upload_download_and_a_guided_target_outside_is_not_reached(vehicles, probes):
    vehicle = vehicles()
    gcs = probes(vehicle.address)
    corners = fence_square(gcs, vehicle.home, 15.0)
    gcs.send(gcs.conn.mav.mission_request_list_encode(gcs.target, 1, mav.MAV_MISSION_TYPE_FENCE))
    count = gcs.recv("MISSION_COUNT", 10, lambda m: m.mission_type == mav.MAV_MISSION_TYPE_FENCE)
    assert count.count == len(corners)
    for seq, (lat, lon) in enumerate(corners):
        gcs.send(gcs.conn.mav.mission_request_int_encode(gcs.target, 1, seq, mav.MAV_MISSION_TYPE_FENCE))
        item = gcs.recv("MISSION_ITEM_INT", 10, lambda m, s=seq: m.seq == s
                        and m.mission_type == mav.MAV_MISSION_TYPE_FENCE)
        assert item.command == mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
        assert item.param1 == len(corners)
        assert (item.x, item.y) == (round(lat * 1e7), round(lon * 1e7))
    assert gcs.param_set("FENCE_ENABLE", 1).param_value == 1
    gcs.close()
    gcs, eye = ready_guided_armed(probes, vehicle)
    gcs.goto(*offset(vehicle.home, east=0.0, north=40.0))  # 25 m beyond the fence
    north = []
    deadline = time.monotonic() + 25
    while time.monotonic() < deadline:
        p, speed = position(eye)
        north.append(local(vehicle.home, *p)[1])
        if len(north) > 30 and speed < 0.05:
            break
    assert max(north) < 15.0  # it never left the fence
    assert max(north) > 5.0   # but it did drive toward the target
    assert gcs.recv("MISSION_ITEM_REACHED", 2) is None
    assert eye.mode() in (GUIDED, HOLD, RTL)


# --------------------------------------------------------------------------- failsafe
def test_gcs_failsafe_holds_when_heartbeats_stop(vehicles, probes):
    vehicle = vehicles(params={"FS_GCS_ENABLE": 1, "FS_GCS_TIMEOUT": 3})
    gcs, eye = ready_guided_armed(probes, vehicle)
    assert gcs.param_read("FS_GCS_ENABLE").param_value == 1
    gcs.goto(*offset(vehicle.home, east=0.0, north=80.0))
    assert eye.recv("GLOBAL_POSITION_INT", 30, lambda m: math.hypot(m.vx, m.vy) > 50) is not None
    time.sleep(1.0)
    assert eye.mode() == GUIDED  # heartbeats keep it going
    gcs.beating = False
    # "<check> Failsafe": ArduPilot Rover names the check that happened to run once
    # FS_TIMEOUT had passed since the first failsafe bit was set (Rover/failsafe.cpp), and the
    # RC check runs far more often than the 10 Hz GCS check: real SITL says "Radio Failsafe"
    # here, the simulator "GCS Failsafe". Before the heartbeats stopped there was none.
    assert not any(t.endswith(" Failsafe") for t in eye.texts), eye.texts
    eye.recv("STATUSTEXT", 30, lambda m: m.text.endswith(" Failsafe"))
    assert any(t.endswith(" Failsafe") for t in eye.texts), eye.texts
    assert eye.wait_mode(HOLD, 10) is not None
    wait_stopped(eye, 30)


# --------------------------------------------------------------------------- signing
def test_signing_ignores_unsigned_commands_once_a_key_is_set(vehicles, probes):
    vehicle = vehicles()
    gcs = probes(vehicle.address)
    gcs.wait_mode(MANUAL, 60)
    key = os.urandom(32)
    stamp = int((time.time() - 1420070400) * 100_000)
    gcs.send(gcs.conn.mav.setup_signing_encode(gcs.target, 1, key, stamp))
    eye = observer(probes, vehicle)  # another link, unsigned
    assert eye.set_mode(HOLD) is None  # ignored: no ack
    assert eye.mode() == MANUAL
    gcs.conn.setup_signing(key, sign_outgoing=True)
    ack = gcs.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD)
    assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
    assert gcs.wait_mode(HOLD, 10) is not None
    signed = gcs.recv("HEARTBEAT", 5, lambda m: m.type == mav.MAV_TYPE_GROUND_ROVER)
    assert signed._signed  # and it signs what it sends
    # a wrong key is as good as none (on the observer's port, which the unsigned client
    # leaves first: a SITL serial port takes one TCP client at a time)
    eye.close()
    other = probes(vehicle.observer_address, system=254, beating=False)
    other.conn.setup_signing(os.urandom(32), sign_outgoing=True)
    other.set_mode(MANUAL)
    assert gcs.mode() == HOLD


# --------------------------------------------------------------------------- links
def test_a_client_that_comes_late_hears_the_present(vehicles, probes):
    # a client's first heartbeat is the vehicle as it is now, not one queued since boot
    # (a rover daemon judges from it whether it found the vehicle driving)
    vehicle = vehicles()
    eye = observer(probes, vehicle)
    assert eye.wait_mode(MANUAL, 60) is not None
    assert eye.set_mode(HOLD).result == mav.MAV_RESULT_ACCEPTED
    assert eye.wait_mode(HOLD, 10) is not None
    late = probes(vehicle.address)
    assert late.hb.custom_mode == HOLD
    assert not any("calibration" in t or "Ready" in t for t in late.texts), late.texts


def test_a_port_serves_one_client_at_a_time(vehicles, probes):
    # as ardurover's serial ports: a second client is connected, but hears nothing until
    # the first leaves
    vehicle = vehicles()
    first = probes(vehicle.address)
    host, port = vehicle.address.split(":")[1:]
    with socket.create_connection((host, int(port)), timeout=10) as second:
        second.settimeout(2.0)
        with pytest.raises(TimeoutError):
            second.recv(1)
        assert first.recv("HEARTBEAT", 5) is not None
        first.close()
        second.settimeout(10.0)
        assert second.recv(1)


# --------------------------------------------------------------------------- restart
def test_kill_and_restart_keeps_the_address_and_the_stored_parameters(vehicles, probes):
    vehicle = vehicles()
    gcs = probes(vehicle.address)
    assert gcs.param_set("WP_RADIUS", 2.5).param_value == pytest.approx(2.5)
    gcs.close()
    vehicle.kill()
    assert not vehicle.alive()
    down = mavutil.mavlink_connection(vehicle.address, autoreconnect=False)
    try:
        assert down.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0) is None
    finally:
        down.close()
    vehicle.restart()
    gcs = probes(vehicle.address)
    assert gcs.param_read("WP_RADIUS").param_value == pytest.approx(2.5)  # as after a reboot


# --------------------------------------------------------------------------- fence geometry
# The simulator's own fence tests, in process, against shapely as the reference.
from hypothesis import assume, given, settings, strategies as st  # noqa: E402

_coord = st.floats(-50, 50, allow_nan=False)
_point = st.tuples(_coord, _coord)


@settings(max_examples=200, deadline=None)
@given(poly=st.lists(_point, min_size=3, max_size=8), p=_point,
       angle=st.floats(0, 2 * math.pi))
def test_fence_geometry_matches_shapely(poly, p, angle):
    from shapely.geometry import LineString, Point, Polygon

    from sim.ardupilot import Fence, inside

    shape = Polygon(poly)
    assume(shape.is_valid and shape.area > 1.0)
    assume(shape.exterior.distance(Point(p)) > 1e-6)
    assert inside(p, poly) == shape.contains(Point(p))
    fence = Fence(inclusions=[poly])
    assert fence.breached(p) == (not shape.contains(Point(p)))
    direction = (math.sin(angle), math.cos(angle))
    far = (p[0] + 500 * direction[0], p[1] + 500 * direction[1])
    # general position: the ray passes no vertex (a graze is either answer)
    assume(all(LineString([p, far]).distance(Point(v)) > 1e-3 for v in poly))
    hit = LineString([p, far]).intersection(shape.exterior)
    expected = math.inf if hit.is_empty else Point(p).distance(hit)
    assert fence.distance_ahead(p, direction) == pytest.approx(expected, abs=1e-6)
