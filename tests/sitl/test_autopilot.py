"""rover.autopilot against the MAVLink rover simulator in a real subprocess, over loopback.

Positions are checked with a haversine distance written here (independent of
planning.world.Origin); wire formats against a hand-made autopilot on a raw socket and
the values documented for ArduPilot Rover. The last class drives real ArduPilot SITL when
ARDUPILOT_SITL_BIN (and ARDUPILOT_SITL_DEFAULTS) are set.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import select
import shutil
import socket
import subprocess
import sys
import textwrap
import threading
import time

import pytest
from hypothesis import given, settings, strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav

from planning.world import Origin
from rover.autopilot import (Autopilot, AutopilotTimeout, CommandRejected, Mode,
                             MissionUploadFailed, TYPE_MASK_POSITION_ONLY)

HOME = (47.3977, 8.5456, 488.0)
ORIGIN = Origin(*HOME)


def haversine(lat1, lon1, lat2, lon2) -> float:
    """Great-circle metres on a 6371008.8 m sphere (an independent reference)."""
    r = 6371008.8
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * r * math.asin(math.sqrt(a))


def offset(lat, lon, east, north):
    """(lat, lon) `east`, `north` metres away, on the same sphere."""
    r = 6371008.8
    return (lat + math.degrees(north / r),
            lon + math.degrees(east / (r * math.cos(math.radians(lat)))))


def local(lat, lon):
    """Inverse of `offset` from HOME: (east, north) metres."""
    r = 6371008.8
    return (math.radians(lon - HOME[1]) * r * math.cos(math.radians(HOME[0])),
            math.radians(lat - HOME[0]) * r)


def segment_distance(c, p, q) -> float:
    (cx, cy), (px, py), (qx, qy) = c, p, q
    dx, dy = qx - px, qy - py
    t = 0.0 if dx == dy == 0 else max(0.0, min(1.0, ((cx - px) * dx + (cy - py) * dy) / (dx * dx + dy * dy)))
    return math.hypot(px + t * dx - cx, py + t * dy - cy)


class Sim:
    """A `sightlink-sim vehicle` subprocess; `addresses` are what it printed."""

    def __init__(self, *args: str, listen=("tcp:127.0.0.1:0",)):
        cmd = [sys.executable, "-m", "sim.cli", "-v", "vehicle",
               "--home", ",".join(map(str, HOME)), "--speedup", "8", *args]
        for spec in listen:
            cmd += ["--listen", spec]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.addresses = []
        for _ in listen:
            line = self.proc.stdout.readline()
            assert line.startswith("listening "), (line, self.proc.stderr.read())
            self.addresses.append(line.split()[1])
        self.address = self.addresses[0]

    def stop(self) -> tuple[int, str]:
        """SIGTERM; returns (exit status, stderr)."""
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            _, err = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        return self.proc.returncode, err


@pytest.fixture
def sims():
    started: list[Sim] = []

    def start(*args, **kwargs) -> Sim:
        sim = Sim(*args, **kwargs)
        started.append(sim)
        return sim

    yield start
    for sim in started:
        sim.stop()


def connect(address: str, **kwargs) -> Autopilot:
    kwargs.setdefault("origin", ORIGIN)
    kwargs.setdefault("link_timeout", 1.5)
    return Autopilot(address, **kwargs)


# --------------------------------------------------------------------------- simulator
@pytest.mark.parametrize("flags, yaw", [((), 90.0), (("--heading", "90"), 0.0), (("--yaw", "-45"), 315.0)])
def test_the_initial_yaw_is_enu_and_heading_is_the_deprecated_compass_alias(sims, flags, yaw):
    sim = sims(*flags)
    with connect(sim.address) as ap:
        s = ap.wait(lambda s: s.yaw_deg is not None, 5)
        assert min(abs(s.yaw_deg - yaw), 360 - abs(s.yaw_deg - yaw)) < 0.5, s.yaw_deg
    status, err = sim.stop()
    assert status == 0 and ("deprecated" in err) == ("--heading" in flags), err


def test_heartbeat_telemetry_and_clean_sigterm(sims):
    sim = sims("--yaw", "30", "--battery", "80")
    with connect(sim.address) as ap:
        s = ap.wait_connected(5)
        assert s.system_id == 1 and s.mode in (Mode.INITIALISING, Mode.MANUAL) and not s.armed
        s = ap.wait(lambda s: s.mode == Mode.MANUAL, 5, "the end of the boot")  # ArduPilot's INITIAL_MODE
        s = ap.wait(lambda s: s.has_position and s.battery_remaining is not None
                    and s.yaw_deg is not None, 5)
        assert haversine(s.lat, s.lon, HOME[0], HOME[1]) < 0.05
        assert abs(s.x) < 0.05 and abs(s.y) < 0.05
        # --yaw is ENU, as the daemon reads it back (compass 60 on the wire, converted at the MAVLink edge)
        assert s.yaw_deg == pytest.approx(30.0, abs=0.5)
        assert 79 <= s.battery_remaining <= 80
        assert 10.5 < s.battery_voltage < 12.6
        first = s.last_heartbeat
        ap.wait(lambda s: s.last_heartbeat > first, 3)  # heartbeats keep coming
    status, err = sim.stop()
    assert status == 0, err
    assert "Traceback" not in err


def test_mode_changes_and_arming(sims):
    # 40 simulated seconds = 5 s at speed-up 8: the connection and four mode changes come well
    # before the estimate on a busy machine too (with 0.5 s, at load 4, they did not)
    sim = sims("--arm-delay", "40")
    with connect(sim.address) as ap:
        ap.wait_connected(5)
        # end in GUIDED: a mode that needs a position, so arming waits for the estimate
        for mode in (Mode.MANUAL, Mode.RTL, Mode.HOLD, Mode.GUIDED):
            ap.set_mode(mode)
            assert ap.state.mode == mode
        with pytest.raises(CommandRejected) as info:
            ap.arm()
        assert info.value.command == mav.MAV_CMD_COMPONENT_ARM_DISARM
        assert info.value.result == mav.MAV_RESULT_FAILED
        assert "Position Estimate" in info.value.text
        assert not ap.state.armed
        ap.arm(retry_for=30)
        assert ap.state.armed
        ap.disarm()
        assert not ap.state.armed


def test_rejected_commands_raise_typed_errors(sims):
    sim = sims()
    with connect(sim.address) as ap:
        ap.wait(lambda s: s.mode == Mode.MANUAL, 5, "the end of the boot")
        with pytest.raises(CommandRejected) as info:
            ap.set_mode(Mode.AUTO)  # no mission on board
        assert (info.value.command, info.value.result) == (mav.MAV_CMD_DO_SET_MODE,
                                                           mav.MAV_RESULT_FAILED)
        with pytest.raises(CommandRejected) as info:
            ap.set_mode(99)
        assert info.value.result == mav.MAV_RESULT_FAILED
        with pytest.raises(CommandRejected) as info:
            ap.command_long(mav.MAV_CMD_DO_SET_SERVO, 1, 1500)
        assert info.value.result == mav.MAV_RESULT_UNSUPPORTED
        assert info.value.command_name == "MAV_CMD_DO_SET_SERVO"
        assert ap.state.mode == Mode.MANUAL  # nothing changed


def test_guided_goto_reaches_target(sims):
    sim = sims("--wp-radius", "0.5")  # GUIDED stops within WP_RADIUS and says so
    target = offset(HOME[0], HOME[1], east=-35.0, north=20.0)
    with connect(sim.address) as ap:
        ap.wait_position(5)
        ap.set_mode(Mode.GUIDED)
        ap.arm()
        ap.goto(*target)
        s = ap.wait(lambda s: s.reached_count > 0 and s.groundspeed < 0.05, 30, "arrival")
        assert haversine(s.lat, s.lon, *target) < 1.0
        assert s.mode == Mode.GUIDED
        # the local frame (Origin.from_geo) agrees with the spherical reference
        assert math.hypot(s.x + 35.0, s.y - 20.0) < 1.05
        time.sleep(0.3)
        assert haversine(ap.state.lat, ap.state.lon, *target) < 1.0  # it stays there


def test_goto_outside_guided_switches_mode_and_hold_stops(sims):
    sim = sims()
    with connect(sim.address) as ap:
        ap.wait_position(5)
        ap.arm()
        ap.goto_xy(0.0, 200.0)  # in HOLD: goto switches to GUIDED first
        assert ap.state.mode == Mode.GUIDED
        ap.wait(lambda s: s.y is not None and s.y > 5.0, 20)
        ap.hold()
        s = ap.wait(lambda s: s.groundspeed == 0.0, 10)
        time.sleep(0.3)
        assert ap.state.distance_to_xy(s.x, s.y) < 0.01
        ap.rtl()
        ap.wait(lambda s: s.distance_to_xy(0.0, 0.0) < 1.0 and s.groundspeed == 0.0, 30, "home")


@pytest.mark.slow
def test_mission_upload_over_lossy_link_and_auto(sims):
    sim = sims("--drop-rate", "0.25", "--seed", "7", "--speedup", "12")
    square = [(25.0, 0.0), (25.0, 25.0), (0.0, 25.0), (-10.0, 10.0), (0.0, 0.0)]
    with connect(sim.address) as ap:
        ap.wait_position(5)
        n = ap.upload_mission_xy(square, item_timeout=0.25, timeout=30)
        assert n == len(square)
        items = ap.download_mission(item_timeout=0.25)
        assert [it.seq for it in items] == list(range(n + 1))
        for it, (x, y) in zip(items[1:], square):
            lat, lon = offset(HOME[0], HOME[1], x, y)
            # sphere vs ellipsoid radii differ by < 0.4 %; the 1e-7° encoding by ~1 cm
            assert haversine(it.lat, it.lon, lat, lon) < 0.004 * math.hypot(x, y) + 0.02
            assert it.command == mav.MAV_CMD_NAV_WAYPOINT
        track = []
        remove = ap.add_listener(lambda s: track.append((s.lat, s.lon, s.mission_reached)))
        ap.arm()
        ap.start_mission()
        s = ap.wait(lambda s: s.mission_reached == n, 60, "the last waypoint")
        remove()
        assert s.mode == Mode.AUTO
        reached = [r for _, _, r in track]
        assert sorted(set(reached) - {-1}) == list(range(1, n + 1))
        assert reached == sorted(reached)  # in order
        # the vehicle came within the waypoint radius (2 m) of each waypoint; samples are
        # 10 Hz of wall time (0.1 s · 12 · 3 m/s = 3.6 m apart), so measure to the segments
        # between them, with a margin for the chord of a turn
        path = [local(a, b) for a, b, _ in track if a is not None]
        for x, y in square:
            assert min(segment_distance((x, y), p, q) for p, q in zip(path, path[1:])) < 2.75
    status, err = sim.stop()
    dropped = int(re.search(r"(\d+) mission messages dropped", err).group(1))
    assert status == 0 and dropped > 0  # the retries were really needed


def test_mission_upload_without_retries_fails_on_lossy_link(sims):
    sim = sims("--drop-rate", "0.5", "--seed", "1")
    with connect(sim.address) as ap:
        ap.wait_connected(5)
        with pytest.raises(MissionUploadFailed):
            ap.upload_mission_xy([(i, i) for i in range(12)], item_timeout=0.2, item_retries=0)


def test_udp_link(sims):
    sim = sims("--wp-radius", "0.5", listen=("udp:127.0.0.1:0",))
    port = sim.address.rsplit(":", 1)[1]
    # the simulator only talks to UDP peers it has heard: our 1 Hz heartbeat opens the link
    with connect(f"udpout:127.0.0.1:{port}") as ap:
        ap.wait_position(5)
        ap.set_mode(Mode.GUIDED)
        ap.arm()
        ap.goto_xy(6.0, 8.0)
        ap.wait(lambda s: s.distance_to_xy(6.0, 8.0) < 1.0, 20)


def test_two_clients_and_async_stream(sims):
    sim = sims()

    async def watch(ap: Autopilot) -> list:
        seen = []
        async for s in ap.telemetry():
            seen.append(s)
            if s.mode == Mode.RTL:
                break
        return seen

    with connect(sim.address) as a, connect(sim.address, source_system=254) as b:
        a.wait_connected(5)
        b.wait_connected(5)

        async def scenario():
            task = asyncio.create_task(watch(b))
            await asyncio.to_thread(a.set_mode, Mode.RTL)  # one client commands...
            seen = await asyncio.wait_for(task, 5)          # ...the other sees it
            s = await b.wait_async(lambda s: s.mode == Mode.RTL, 1)
            return seen, s

        seen, s = asyncio.run(scenario())
        assert seen[-1].mode == Mode.RTL and s.mode == Mode.RTL
        assert all(x.connected for x in seen)


def test_link_loss_and_reconnection(sims):
    sim = sims()
    with connect(sim.address, link_timeout=1.0, reconnect_delay=0.2) as ap:
        ap.wait_connected(5)
        sim.proc.kill()
        sim.proc.wait()
        s = ap.wait(lambda s: not s.connected, 5, "the link loss")
        assert s.link_losses == 1
        with pytest.raises(AutopilotTimeout):
            ap.wait_connected(0.5)
        again = sims(listen=(sim.address,))  # same port
        s = ap.wait_connected(10)
        assert s.reconnects >= 1 and s.link_losses == 1
        ap.set_mode(Mode.GUIDED)  # and commands work again
        assert ap.state.mode == Mode.GUIDED
        assert again.stop()[0] == 0


def test_simulator_survives_garbage(sims):
    sim = sims()
    host, port = sim.address.split(":")[1:]
    with socket.create_connection((host, int(port))) as raw:
        raw.sendall(bytes(range(256)) * 4 + b"\xfd\x09\x00")  # junk, then a truncated frame
    with connect(sim.address) as ap:
        ap.wait_connected(5)
        ap.set_mode(Mode.GUIDED)
    status, err = sim.stop()
    assert status == 0 and "Traceback" not in err


def test_bad_arguments(sims):
    from planning.errors import SightlinkError

    for bad in ("serial0", "tcp:127.0.0.1", "tcp:host:99999", "udp::5"):
        with pytest.raises(SightlinkError):
            Autopilot(bad)
    with pytest.raises(SightlinkError):
        Autopilot("tcp:127.0.0.1:9").goto_xy(1.0, 2.0)  # no origin
    with pytest.raises(SightlinkError):
        connect("tcp:127.0.0.1:9").goto(float("nan"), 8.0)
    bad = subprocess.run([sys.executable, "-m", "sim.cli", "vehicle", "--home", "47,8",
                          "--listen", "tcp:0.0.0.0:0"], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "loopback" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "sim.cli", "vehicle", "--home", "nan,8",
                          "--listen", "tcp:127.0.0.1:0"], capture_output=True, text=True)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr


# --------------------------------------------------------------------------- in process
@settings(max_examples=30, deadline=None)
@given(tx=st.floats(-80, 80), ty=st.floats(-80, 80), heading=st.floats(0, 359.9))
def test_bicycle_reaches_any_target_within_its_limits(tx, ty, heading):
    from sim.vehicle import Bicycle, VehicleParams

    p = VehicleParams()
    body = Bicycle(heading=math.radians(heading))
    max_rate = math.radians(p.max_turn_rate)
    steer_rate = math.tan(math.radians(p.max_steer)) / p.wheelbase  # |ω| ≤ v·tan δ / L
    for _ in range(15000):  # 300 simulated seconds
        if body.step(p, 0.02, (tx, ty), p.stop_radius) and abs(body.speed) < 1e-9:
            break
        assert -1e-9 <= body.speed <= p.max_speed + 1e-9
        assert abs(body.yaw_rate) <= min(max_rate, abs(body.speed) * steer_rate) + 1e-9
    assert math.hypot(body.x - tx, body.y - ty) <= p.stop_radius


class _Capture:
    """Stands in for a client connection inside the simulator; keeps what it is sent."""

    def __init__(self):
        from sim.vehicle import _Client

        self.client = _Client("test", sock=None)
        self.sent: list[bytes] = []
        self.client.send = lambda buf: self.sent.append(buf) or True


_f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
_i32 = st.integers(-2**31, 2**31 - 1)
_u16 = st.integers(0, 2**16 - 1)
_messages = st.one_of(
    st.builds(mav.MAVLink_command_long_message, st.just(1), st.just(1),
              st.sampled_from([176, 400, 20, 300, 224, 183, 511]) | _u16, st.integers(0, 255),
              _f32, _f32, _f32, _f32, _f32, _f32, _f32),
    st.builds(mav.MAVLink_set_position_target_global_int_message, st.just(0), st.just(1),
              st.just(1), st.integers(0, 21), _u16, _i32, _i32, _f32, _f32, _f32, _f32, _f32,
              _f32, _f32, _f32, _f32),
    st.builds(mav.MAVLink_mission_count_message, st.just(1), st.just(1), _u16, st.just(0)),
    st.builds(mav.MAVLink_mission_item_int_message, st.just(1), st.just(1), st.integers(0, 5),
              st.integers(0, 21), st.sampled_from([16, 20, 178]), st.integers(0, 1),
              st.integers(0, 1), _f32, _f32, _f32, _f32, _i32, _i32, _f32, st.just(0)),
    st.builds(mav.MAVLink_mission_item_message, st.just(1), st.just(1), st.integers(0, 5),
              st.integers(0, 21), st.sampled_from([16, 20]), st.integers(0, 1),
              st.integers(0, 1), _f32, _f32, _f32, _f32, _f32, _f32, _f32, st.just(0)),
    st.builds(mav.MAVLink_mission_request_int_message, st.just(1), st.just(1), _u16, st.just(0)),
    st.builds(mav.MAVLink_set_mode_message, st.just(1), st.integers(0, 255), _i32.map(abs)),
)


@settings(max_examples=100, deadline=None)
@given(msgs=st.lists(_messages, min_size=1, max_size=12), junk=st.binary(max_size=40))
def test_simulator_handles_arbitrary_messages(msgs, junk):
    from sim.vehicle import RoverSim

    sim = RoverSim(HOME, speedup=1.0)
    sim.armed = True
    peer = _Capture()
    sim.clients.append(peer.client)
    enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    for msg in msgs:
        sim._feed(peer.client, junk + msg.pack(enc))
        sim._simulate(0.3)
        sim._send_pos()
        sim._send_sys()
        sim._send_cur()
    assert sim.rejected == 0
    assert all(math.isfinite(v) for v in (sim.body.x, sim.body.y, sim.body.heading, sim.body.speed))
    assert sim.mode in (0, 4, 10, 11, 15)
    parser = mav.MAVLink(None)
    replies = [m for buf in peer.sent for m in parser.parse_buffer(buf) or []]
    acks = [m for m in replies if m.get_type() == "COMMAND_ACK"]
    commands = sum(m.get_type() == "COMMAND_LONG" for m in msgs)
    if 0xFD in junk or 0xFE in junk:
        assert len(acks) <= commands  # a stray start byte can swallow the frame after it
    else:
        assert len(acks) == commands  # every command answered


_from_vehicle = st.one_of(
    st.builds(mav.MAVLink_heartbeat_message, st.integers(0, 40), st.integers(0, 20),
              st.integers(0, 255), st.integers(0, 2**32 - 1), st.integers(0, 8), st.just(3)),
    st.builds(mav.MAVLink_global_position_int_message, st.integers(0, 2**32 - 1), _i32, _i32,
              _i32, _i32, st.integers(-2**15, 2**15 - 1), st.integers(-2**15, 2**15 - 1),
              st.integers(-2**15, 2**15 - 1), _u16),
    st.builds(mav.MAVLink_vfr_hud_message, _f32, _f32, st.integers(-2**15, 2**15 - 1), _u16,
              _f32, _f32),
    st.builds(mav.MAVLink_sys_status_message, *[st.integers(0, 2**32 - 1)] * 3, _u16, _u16,
              st.integers(-2**15, 2**15 - 1), st.integers(-128, 127), *[_u16] * 6),
    st.builds(mav.MAVLink_statustext_message, st.integers(0, 7), st.binary(max_size=50)),
    st.builds(mav.MAVLink_mission_current_message, _u16),
    st.builds(mav.MAVLink_mission_item_reached_message, _u16),
)


@settings(max_examples=100, deadline=None)
@given(msgs=st.lists(_from_vehicle, min_size=1, max_size=10), junk=st.binary(max_size=40))
def test_autopilot_folds_arbitrary_vehicle_messages(msgs, junk):
    ap = Autopilot("tcp:127.0.0.1:9", origin=ORIGIN)  # never opened: fed by hand
    ap.link._mav = mav.MAVLink(None)
    ap.link._mav.robust_parsing = True
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    first = mav.MAVLink_heartbeat_message(10, 3, 0, 4, 3, 3)
    ap.link.feed(first.pack(enc))
    for msg in msgs:
        ap.link.feed(junk + msg.pack(enc))
    s = ap.state
    assert s.system_id == 1
    for name in ("lat", "lon", "alt", "x", "y", "yaw_deg", "groundspeed", "battery_voltage"):
        value = getattr(s, name)
        assert value is None or math.isfinite(value), name
    if s.lat is not None:
        assert -90 <= s.lat <= 90 and -180 <= s.lon <= 180


# --------------------------------------------------------------------------- wire format
class FakeAutopilot:
    """A hand-made MAVLink peer on a raw TCP socket: records what it receives, acks nothing
    unless told to."""

    def __init__(self, on_message=None):
        self.on_message = on_message or (lambda fake, msg: None)
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.received: list = []
        self.conn = None
        self.enc = mav.MAVLink(None, srcSystem=7, srcComponent=1)
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self):
        self.conn, _ = self.server.accept()
        parser = mav.MAVLink(None)
        self.send(self.enc.heartbeat_encode(mav.MAV_TYPE_GROUND_ROVER,
                                            mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 4, 3))
        while True:
            try:
                data = self.conn.recv(4096)
            except OSError:
                return
            if not data:
                return
            for msg in parser.parse_buffer(data) or []:
                self.received.append(msg)
                self.on_message(self, msg)

    def send(self, msg):
        self.conn.sendall(msg.pack(self.enc))
        self.enc.seq = (self.enc.seq + 1) % 256

    def close(self):
        if self.conn:
            self.conn.close()
        self.server.close()


def test_wire_format_against_a_raw_peer():
    fake = FakeAutopilot()
    try:
        with Autopilot(f"tcp:127.0.0.1:{fake.port}", command_timeout=0.2, command_retries=2) as ap:
            s = ap.wait_connected(5)
            assert s.system_id == 7
            with pytest.raises(AutopilotTimeout):
                ap.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)  # never acked
            # the heartbeat says HOLD, so goto first asks for GUIDED; pretend it worked
            fake.send(fake.enc.heartbeat_encode(mav.MAV_TYPE_GROUND_ROVER,
                                                mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 15, 3))
            ap.wait(lambda s: s.mode == Mode.GUIDED, 2)
            ap.goto(47.1234567, -122.7654321)
            # garbage and a frame with a broken checksum are counted and dropped
            fake.conn.sendall(bytes(range(256)) * 3)
            frame = bytearray(fake.enc.heartbeat_encode(mav.MAV_TYPE_GROUND_ROVER,
                                                        mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                        1, 0, 3).pack(fake.enc))
            frame[-1] ^= 0xFF
            fake.conn.sendall(bytes(frame))
            time.sleep(2.2)  # long enough for two 1 Hz ground-station heartbeats
            assert ap.bad_messages > 0
            assert ap.state.connected and ap.state.mode == Mode.GUIDED  # the bad frame said MANUAL
        msgs = list(fake.received)
    finally:
        fake.close()
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert len(hb) >= 2 and all(m.type == mav.MAV_TYPE_GCS for m in hb)
    assert all(m.get_msgbuf()[0] == 0xFD for m in msgs)  # MAVLink 2 frames
    cmds = [m for m in msgs if m.get_type() == "COMMAND_LONG"]
    assert [m.confirmation for m in cmds] == [0, 1, 2]  # re-sent, confirmation counted up
    assert all(m.target_system == 7 and m.command == 400 and m.param1 == 1 for m in cmds)
    (target,) = [m for m in msgs if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"]
    # ArduPilot Rover guided mode "use position": 0b110111111100 (x, y used; rest ignored)
    assert target.type_mask == 0b110111111100 == 3580 == TYPE_MASK_POSITION_ONLY
    assert target.coordinate_frame == 6  # MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    assert (target.lat_int, target.lon_int) == (471234567, -1227654321)
    assert target.target_system == 7


def test_serial_link_on_a_pseudo_terminal():
    import tty

    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    path = os.ttyname(slave)
    enc = mav.MAVLink(None, srcSystem=3, srcComponent=1)
    parser = mav.MAVLink(None)
    got = []
    try:
        with Autopilot(path, baud=57600, command_timeout=2.0) as ap:
            deadline = time.monotonic() + 5
            while not any(m.get_type() == "HEARTBEAT" for m in got) and time.monotonic() < deadline:
                os.write(master, enc.heartbeat_encode(mav.MAV_TYPE_GROUND_ROVER,
                                                      mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 129, 15, 4
                                                      ).pack(enc))
                enc.seq = (enc.seq + 1) % 256
                ready, _, _ = select.select([master], [], [], 0.3)
                if ready:
                    got += parser.parse_buffer(os.read(master, 4096)) or []
            s = ap.wait_connected(2)
            assert (s.system_id, s.mode, s.armed) == (3, Mode.GUIDED, True)
    finally:
        os.close(master)
        os.close(slave)
    (hb,) = [m for m in got if m.get_type() == "HEARTBEAT"][:1]
    assert hb.type == mav.MAV_TYPE_GCS and hb.get_srcSystem() == 255


def test_mission_upload_answers_legacy_requests_and_survives_a_sequence_complaint():
    waypoints = [(47.0 + i * 1e-4, 8.0 - i * 1e-4) for i in range(1, 5)]
    state = {"complained": False}

    def autopilot_side(fake, msg):
        # legacy MISSION_REQUEST, and once an INVALID_SEQUENCE ack then the same request
        if msg.get_type() == "MISSION_COUNT":
            state["count"] = msg.count
            fake.send(fake.enc.mission_request_encode(255, 190, 0, 0))
        elif msg.get_type() == "MISSION_ITEM_INT":
            if msg.seq == 2 and not state["complained"]:
                state["complained"] = True
                fake.send(fake.enc.mission_ack_encode(255, 190, mav.MAV_MISSION_INVALID_SEQUENCE, 0))
                fake.send(fake.enc.mission_request_encode(255, 190, 2, 0))
            elif msg.seq + 1 < state["count"]:
                fake.send(fake.enc.mission_request_encode(255, 190, msg.seq + 1, 0))
            else:
                fake.send(fake.enc.mission_ack_encode(255, 190, mav.MAV_MISSION_ACCEPTED, 0))

    fake = FakeAutopilot(autopilot_side)
    try:
        with Autopilot(f"tcp:127.0.0.1:{fake.port}") as ap:
            ap.wait_connected(5)
            assert ap.upload_mission(waypoints, item_timeout=2.0) == len(waypoints)
        items = [m for m in fake.received if m.get_type() == "MISSION_ITEM_INT"]
    finally:
        fake.close()
    assert state["count"] == len(waypoints) + 1  # home slot + waypoints
    last = {m.seq: m for m in items}
    assert sorted(last) == list(range(len(waypoints) + 1))
    for seq, (lat, lon) in enumerate(waypoints, start=1):
        m = last[seq]
        assert (m.x, m.y) == (round(lat * 1e7), round(lon * 1e7))
        assert (m.command, m.frame, m.target_system) == (mav.MAV_CMD_NAV_WAYPOINT, 6, 7)


# --------------------------------------------------------------------------- ArduPilot SITL
SITL_BIN = os.environ.get("ARDUPILOT_SITL_BIN")
SITL_DEFAULTS = os.environ.get("ARDUPILOT_SITL_DEFAULTS")


def _sitl_skip_reason() -> str | None:
    if not SITL_BIN:
        return "ARDUPILOT_SITL_BIN is not set (path to an ardurover SITL binary)"
    if not os.access(SITL_BIN, os.X_OK):
        return f"ARDUPILOT_SITL_BIN={SITL_BIN} is not an executable"
    if SITL_DEFAULTS and not os.path.exists(SITL_DEFAULTS):
        return f"ARDUPILOT_SITL_DEFAULTS={SITL_DEFAULTS} does not exist"
    if shutil.which("ip") is None:
        return "`ip` (iproute2) is needed to bring up loopback in ardurover's namespace"
    if shutil.which("unshare") is None or subprocess.run(
            ["unshare", "-rn", "true"], capture_output=True).returncode != 0:
        return "ardurover listens on all interfaces; `unshare -rn` (a loopback-only namespace) is unavailable"
    return None


# Runs inside a network namespace that has only loopback, because ardurover binds every
# interface: starts ardurover there, drives one go-to and prints the outcome as JSON.
_SITL_DRIVER = textwrap.dedent("""
    import json, math, subprocess, sys, time
    from rover.autopilot import Autopilot, Mode
    sitl_bin, defaults, home, target = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4]
    cmd = [sitl_bin, "--model", "rover", "--speedup", "5", "-I0", "--home", home, "-w"]
    if defaults:
        cmd += ["--defaults", defaults]
    sitl = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        lat, lon = map(float, target.split(","))
        with Autopilot("tcp:127.0.0.1:5760", link_timeout=10) as ap:
            ap.wait_connected(60)
            ap.wait_position(120)
            ap.set_mode(Mode.GUIDED)
            ap.arm(retry_for=180)      # "Arm: Need Position Estimate" until the EKF uses GPS
            ap.goto(lat, lon)
            def near(s):
                dy = math.radians(s.lat - lat) * 6371008.8
                dx = math.radians(s.lon - lon) * 6371008.8 * math.cos(math.radians(lat))
                return math.hypot(dx, dy) < 4.0
            s = ap.wait(near, 120, "arrival")
            print(json.dumps({"lat": s.lat, "lon": s.lon, "mode": s.mode}))
    finally:
        sitl.terminate()
        sitl.wait(10)
""")


class TestArduPilotSITL:
    @pytest.mark.skipif(_sitl_skip_reason() is not None, reason=str(_sitl_skip_reason()))
    @pytest.mark.timeout(400)
    def test_guided_goto(self, tmp_path):
        target = offset(HOME[0], HOME[1], east=30.0, north=0.0)
        home = ",".join(map(str, HOME)) + ",0"
        script = ["sh", "-c", 'ip link set lo up && exec "$0" "$@"', sys.executable, "-c",
                  _SITL_DRIVER, SITL_BIN, SITL_DEFAULTS or "", home, f"{target[0]},{target[1]}"]
        out = subprocess.run(["unshare", "-rn", *script], capture_output=True, text=True,
                             timeout=380, cwd=tmp_path)  # ardurover writes eeprom.bin, logs
        assert out.returncode == 0, out.stderr[-2000:]
        result = json.loads(out.stdout.strip().splitlines()[-1])
        assert haversine(result["lat"], result["lon"], *target) < 4.0
        assert result["mode"] == Mode.GUIDED


# --------------------------------------------------------------------------- cancellable sends


def test_a_cancelled_ticket_sends_nothing_more(sims):
    # (#2) a start cut off by its timeout must not arm or send a target afterwards: arming is
    # refused for a while, the ticket is cancelled during the retries, and no further
    # COMMAND_LONG leaves the link (counted by the simulator's observer... and by our sends)
    from rover.autopilot import Cancelled
    sim = sims("--arm-delay", "1000")
    with connect(sim.address) as ap:
        ap.wait_position(5)
        ap.set_mode(Mode.GUIDED)  # a mode that needs a position: arming waits for the estimate
        sent: list[str] = []
        real_send = ap.link.send

        def counting_send(method, *args, ticket=None):
            real_send(method, *args, ticket=ticket)
            if ticket is not None:
                sent.append(method)

        ap.link.send = counting_send
        ticket = ap.ticket()
        done = threading.Event()
        errors: list[BaseException] = []

        def start() -> None:
            try:
                ap.arm(retry_for=60, ticket=ticket)
            except BaseException as exc:  # noqa: BLE001 - recorded for the assertion
                errors.append(exc)
            done.set()

        threading.Thread(target=start, daemon=True).start()
        ap.wait(lambda s: "Need Position" in s.status_text, 5)
        ticket.cancel()
        n = len(sent)
        assert done.wait(3), "the arming retries did not stop"
        assert isinstance(errors[0], Cancelled)
        assert len(sent) == n
        with pytest.raises(Cancelled):
            ap.goto_xy(5.0, 5.0, ticket=ticket)
        assert len(sent) == n and not ap.state.armed


# --------------------------------------------------------------------------- parameters, fences, signing


class ServingAutopilot(FakeAutopilot):
    """A raw peer that answers parameter reads and takes fence uploads (ArduPilot's way)."""

    def __init__(self, params: dict[str, float], signing_key: bytes | None = None):
        self.params = dict(params)
        self.fence: dict[int, object] = {}
        self.fence_count = 0
        self.key = signing_key
        super().__init__(on_message=ServingAutopilot._answer)
        if signing_key is not None:
            self.enc.signing.secret_key = signing_key
            self.enc.signing.sign_outgoing = True
            self.enc.signing.timestamp = int((time.time() - 1420070400) * 1e5)

    def _serve(self):
        if self.key is None:
            return super()._serve()
        # the same as FakeAutopilot, with a parser that accepts signed frames only
        self.conn, _ = self.server.accept()
        parser = mav.MAVLink(None)
        parser.signing.secret_key = self.key
        parser.robust_parsing = True
        self.send(self.enc.heartbeat_encode(mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 4, 3))
        while True:
            try:
                data = self.conn.recv(4096)
            except OSError:
                return
            if not data:
                return
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() != "BAD_DATA":
                    self.received.append(msg)
                    self.on_message(self, msg)

    def _answer(self, msg):
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_READ":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            if name in self.params:  # ArduPilot says nothing about a parameter it lacks
                self.send(self.enc.param_value_encode(name.encode(), self.params[name], mav.MAV_PARAM_TYPE_REAL32,
                                                      len(self.params), 0))
        elif kind == "PARAM_SET":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            self.params[name] = msg.param_value
            self.send(self.enc.param_value_encode(name.encode(), msg.param_value, mav.MAV_PARAM_TYPE_REAL32,
                                                  len(self.params), 0))
        elif kind == "MISSION_COUNT" and msg.mission_type == mav.MAV_MISSION_TYPE_FENCE:
            self.fence_count, self.fence = msg.count, {}
            self.send(self.enc.mission_request_int_encode(255, 190, 0, mav.MAV_MISSION_TYPE_FENCE))
        elif kind == "MISSION_ITEM_INT" and msg.mission_type == mav.MAV_MISSION_TYPE_FENCE:
            self.fence[msg.seq] = msg
            if len(self.fence) < self.fence_count:
                self.send(self.enc.mission_request_int_encode(255, 190, msg.seq + 1, mav.MAV_MISSION_TYPE_FENCE))
            else:
                self.send(self.enc.mission_ack_encode(255, 190, mav.MAV_MISSION_ACCEPTED, mav.MAV_MISSION_TYPE_FENCE))


def test_parameter_protocol_reads_sets_and_reports_missing_ones():
    fake = ServingAutopilot({"WP_RADIUS": 2.5, "WP_SPEED": 2.0, "FS_GCS_ENABLE": 0.0})
    try:
        with Autopilot(f"tcp:127.0.0.1:{fake.port}", command_timeout=0.2, command_retries=1) as ap:
            ap.wait_connected(5)
            got = ap.params.get_many(["WP_RADIUS", "FS_GCS_ENABLE", "NO_SUCH_PARAM"])
            assert got == {"WP_RADIUS": 2.5, "FS_GCS_ENABLE": 0.0, "NO_SUCH_PARAM": None}
            ap.params.set("FS_GCS_ENABLE", 1)
            assert fake.params["FS_GCS_ENABLE"] == 1.0 and ap.params.get("FS_GCS_ENABLE") == 1.0
    finally:
        fake.close()


def test_world_uploads_as_a_polygon_fence():
    from planning.loaders import load_world
    world = load_world("field")
    fake = ServingAutopilot({})
    try:
        with Autopilot(f"tcp:127.0.0.1:{fake.port}", origin=world.origin, command_timeout=0.2) as ap:
            ap.wait_connected(5)
            n = ap.upload_fence_world(world, item_timeout=0.3)
    finally:
        fake.close()
    items = [fake.fence[k] for k in sorted(fake.fence)]
    assert n == len(items) == fake.fence_count
    inclusion = [i for i in items if i.command == mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION]
    exclusion = [i for i in items if i.command == mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION]
    ring = list(world.boundary.exterior.coords)[:-1]
    assert len(inclusion) == len(ring) and all(i.param1 == len(ring) for i in inclusion)
    assert len(exclusion) == sum(len(o.exterior.coords) - 1 for o in world.obstacles)
    back = [tuple(world.from_geo([(i.x / 1e7, i.y / 1e7)])[0]) for i in inclusion]
    assert all(math.dist(a, b) < 0.05 for a, b in zip(back, ring))


@pytest.mark.slow
def test_mavlink2_signing_both_ways():
    key = os.urandom(32)
    fake = ServingAutopilot({"WP_RADIUS": 2.0}, signing_key=key)
    try:
        # the fake sends one heartbeat only: a long link timeout keeps a slow run from
        # taking the link for lost (and the mode for unknown) before the checks below
        with Autopilot(f"tcp:127.0.0.1:{fake.port}", command_timeout=0.2, signing_key=key, link_timeout=60) as ap:
            ap.wait_connected(5)
            assert ap.params.get("WP_RADIUS") == 2.0  # our signed request was accepted
            # an unsigned frame claiming to be the autopilot is dropped
            plain = mav.MAVLink(None, srcSystem=7, srcComponent=1)
            fake.conn.sendall(plain.heartbeat_encode(mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                     1, 15, 3).pack(plain))
            ap.wait(lambda s: ap.link.signature_rejects > 0, 3)
            assert ap.state.mode == Mode.HOLD
    finally:
        fake.close()
    assert fake.received and all(m.get_signed() for m in fake.received)
    # without the key the peer hears nothing it accepts, and we accept nothing it sends
    fake = ServingAutopilot({}, signing_key=key)
    try:
        with Autopilot(f"tcp:127.0.0.1:{fake.port}", command_timeout=0.2, signing_key=os.urandom(32)) as ap:
            with pytest.raises(AutopilotTimeout):
                ap.wait_connected(1.5)
            assert ap.link.signature_rejects > 0
    finally:
        fake.close()
    assert fake.received == []


def test_the_facade_forwards_to_its_services_own_methods():
    """Each forwarded facade method is the bound method of its service: one signature, one docstring."""
    import inspect

    from rover.autopilot import LinkDown
    from rover.autopilot.forward import Forward

    ap = Autopilot("tcp:127.0.0.1:9", origin=ORIGIN)  # never opened
    forwards = {name: f for name, f in vars(Autopilot).items() if isinstance(f, Forward)}
    assert {"set_mode", "arm", "goto", "wait", "wait_async", "upload_mission", "start_mission", "ticket"} <= set(forwards)
    for name, forward in forwards.items():
        bound = getattr(ap, name)
        assert bound.__self__ is getattr(ap, forward.service), name
        assert bound.__func__ is forward.method and getattr(Autopilot, name).__doc__ == forward.method.__doc__
        assert inspect.signature(getattr(Autopilot, name)) == inspect.signature(forward.method)
    assert ap.ticket().cancelled is False and ap.state is ap.telemetry.state
    assert type(Autopilot.ticket(ap)) is type(ap.link.ticket())  # called on the class, as a plain method
    with pytest.raises(LinkDown):  # the link was never opened: the service's own error comes through
        ap.goto_xy(1.0, 2.0)
