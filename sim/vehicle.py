"""`sightlink-sim vehicle`: a MAVLink 2 rover that stands in for ArduPilot Rover SITL.

The vehicle is a kinematic bicycle (wheelbase L, steering limit, maximum speed,
acceleration and turn rate) driven by a simple controller toward the current target: steer
in proportion to the bearing error, slow down for large errors and near the target, and
drive straight when the target lies inside the minimum turning circle (so it never orbits).
Each simulation step is O(fence vertices); the daemon's tests all run on it.

It copies ArduPilot Rover (4.8-dev, with SITL's rover.parm) where the product depends on it;
the values and rules are ArduPilot's own (sim/ardupilot.py says where each comes from):
- Boot: mode INITIALISING (16) for `--boot-time` simulated seconds, messages received
  meanwhile handled after it, then INITIAL_MODE (MANUAL). Arming in a mode that needs a
  position (GUIDED, AUTO, RTL; not MANUAL or HOLD) is refused with "Arm: Need Position
  Estimate" until `--arm-delay` simulated seconds (the EKF's wait for GPS), unless forced;
  EKF_STATUS_REPORT shows when the estimate is there.
- HEARTBEAT at 1 Hz (and at once after a mode or arming change). Streams per link at
  1 Hz until REQUEST_DATA_STREAM or MAV_CMD_SET_MESSAGE_INTERVAL asks otherwise:
  SYS_STATUS, MISSION_CURRENT, GPS_RAW_INT, FENCE_STATUS, GLOBAL_POSITION_INT, ATTITUDE,
  VFR_HUD, EKF_STATUS_REPORT, SYSTEM_TIME. All rates, like every time here, are simulated
  time, as in SITL, whose clock is the simulation's: SYSTEM_TIME's `time_boot_ms` counts
  simulated milliseconds since start and its `time_unix_usec` is the wall clock at start plus
  simulated time (SITL's GPS time), so both run `--speedup` times faster than the wall.
- Parameters (PARAM_REQUEST_READ by name or index, PARAM_REQUEST_LIST, PARAM_SET →
  PARAM_VALUE to every link): WP_RADIUS, WP_SPEED, CRUISE_SPEED, FS_*, MAV_GCS_SYSID,
  FENCE_*, AVOID_* …; an unknown name gets PARAM_ERROR (DOES_NOT_EXIST), never a value.
- GUIDED: SET_POSITION_TARGET_GLOBAL_INT (position type mask, GUIDED only, else ignored).
  The target counts as reached within WP_RADIUS or past the finish line through it; then
  MISSION_ITEM_REACHED(0), the vehicle stops there and stays in GUIDED, so a short order
  that needs a turn stops short, as the real one does.
- Fence: polygon inclusion/exclusion and circles uploaded over the mission protocol with
  mission type FENCE (and downloadable), active with FENCE_ENABLE (plus the FENCE_RADIUS
  circle when FENCE_TYPE has it). Simple avoidance (AVOID_ENABLE bit 0) slows the vehicle
  to stop FENCE_MARGIN short of the fence ahead, so a GUIDED target outside is never
  reached; a breach while armed takes FENCE_ACTION (RTL, else HOLD; no SmartRTL here).
- GCS failsafe: with FS_GCS_ENABLE, once heartbeats from MAV_GCS_SYSID (seen at least
  once) stop for FS_GCS_TIMEOUT, and FS_TIMEOUT more, "GCS Failsafe" and FS_ACTION
  (HOLD by default); not from HOLD or RTL; "GCS Failsafe Cleared" when they come back.
- MAVLink 2 signing: SETUP_SIGNING (refused while armed) sets the key for every link;
  from then on unsigned or badly signed messages are dropped (except RADIO_STATUS), and
  everything sent is signed. ArduPilot also takes unsigned messages on SERIAL0, its USB
  port; this simulator has no such port.
- COMMAND_LONG → COMMAND_ACK: DO_SET_MODE (unknown mode, or AUTO without a mission →
  FAILED), COMPONENT_ARM_DISARM, NAV_RETURN_TO_LAUNCH, MISSION_START,
  DO_SET_MISSION_CURRENT, SET_MESSAGE_INTERVAL; anything else → UNSUPPORTED. SET_MODE too.
- The mission protocol, server side: MISSION_COUNT → MISSION_REQUEST_INT … → MISSION_ACK
  (re-requests after a silence; a duplicate item is answered with the next request),
  MISSION_REQUEST_LIST download, MISSION_CLEAR_ALL, MISSION_SET_CURRENT. Item 0 is home.
  AUTO drives the NAV_WAYPOINT items from seq 1 (each reached within WP_RADIUS), sending
  MISSION_ITEM_REACHED and MISSION_CURRENT; at the end it stops. HOLD stops; RTL drives
  home and stops there.
- `--drop-rate P --seed S` drops each mission-protocol message (both directions) with
  probability P from a seeded generator: the lossy serial link uploads must survive.

It listens on 127.0.0.1 only: TCP (several clients at once; each reply goes to the client
that asked, telemetry to all), optionally UDP (clients are learned from what they send), or
TCP sockets inherited already listening (`--listen-fd`, so a test harness keeps the port
across a restart). With `--one-client` each TCP port serves one client at a time, as
ArduPilot SITL's serial ports do: a second client is connected (the kernel completes its
handshake) but neither heard nor answered until the first has left. SIGTERM or SIGINT stops it cleanly with status 0.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import ipaddress
import json
import logging
import os
import math
import random
import selectors
import signal
import socket
import sys
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from groundstation.args import floats, positive
from planning.errors import SightlinkError
from planning.world import Origin
from comms.messages import Mode
from rover.autopilot import FORCE_ARM_MAGIC, MissionItem
from sim import ardupilot as ap

log = logging.getLogger(__name__)
mav = mavlink

#: the modes this simulator flies; ArduPilot refuses the others as unsupported
MODES = {m.value: m.name for m in (Mode.MANUAL, Mode.HOLD, Mode.AUTO, Mode.RTL, Mode.GUIDED)}
MANUAL, HOLD, AUTO, RTL, GUIDED = Mode.MANUAL, Mode.HOLD, Mode.AUTO, Mode.RTL, Mode.GUIDED
#: modes ArduPilot Rover arms in without a position estimate (Rover/mode.h, requires_position()
#: false; AP_Arming_Rover::gps_checks skips the estimate for them)
ARMS_WITHOUT_POSITION = frozenset({MANUAL, HOLD})
INITIALISING = 16  # ArduPilot Rover's mode number while it boots; never settable
#: unsigned messages ArduPilot still takes once signing is on (GCS_Signing.cpp accept_list)
UNSIGNED_OK = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO})
MISSION_MESSAGES = frozenset({"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM",
                              "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"})


@dataclasses.dataclass(frozen=True)
class VehicleParams:
    """Limits of the simulated rover (SI units, angles in degrees)."""

    max_speed: float = 3.0           # m/s
    max_turn_rate: float = 90.0      # deg/s
    max_accel: float = 2.0           # m/s²
    wheelbase: float = 0.5           # m
    max_steer: float = 35.0          # deg
    wp_radius: float = 3.0           # m: initial WP_RADIUS (rover.parm's value for SITL)
    stop_radius: float = 0.3         # m: an RTL target counts as reached within this


@dataclasses.dataclass
class Bicycle:
    """Kinematic bicycle state: local metres (x east, y north), heading clockwise from north."""

    x: float = 0.0
    y: float = 0.0
    heading: float = 0.0  # radians
    speed: float = 0.0    # m/s, forward
    yaw_rate: float = 0.0

    def step(self, p: VehicleParams, dt: float, target: tuple[float, float] | None,
             stop_radius: float, speed_limit: float = math.inf) -> bool:
        """Advance by `dt` s toward `target` (None = stop); True when within `stop_radius`.

        `speed_limit` caps the speed (fence avoidance); at a cap near zero the vehicle does
        not turn either, as ArduPilot's simple avoidance stops it (Rover/mode.cpp).
        """
        steer = 0.0
        want = 0.0
        arrived = False
        if target is not None:
            dx, dy = target[0] - self.x, target[1] - self.y
            dist = math.hypot(dx, dy)
            arrived = dist <= stop_radius
            if not arrived:
                err = _wrap(math.atan2(dx, dy) - self.heading)
                max_steer = math.radians(p.max_steer)
                r_min = max(p.wheelbase / math.tan(max_steer),
                            abs(self.speed) / math.radians(p.max_turn_rate))
                side = 1.0 if err > 0 else -1.0  # +: turn right (clockwise)
                cx = self.x + side * r_min * math.cos(self.heading)
                cy = self.y - side * r_min * math.sin(self.heading)
                inside_circle = math.hypot(target[0] - cx, target[1] - cy) < 0.95 * r_min
                steer = 0.0 if inside_circle else max(-max_steer, min(max_steer, 2.0 * err))
                # brake so as to stop at the target; creep while the bearing is far off
                want = min(p.max_speed, math.sqrt(2.0 * p.max_accel * 0.5 * dist))
                want *= max(0.2, math.cos(err)) if not inside_circle else 0.5
                want = min(want, speed_limit)
                if speed_limit < 0.05:
                    steer = 0.0
        dv = max(-p.max_accel * dt, min(p.max_accel * dt, want - self.speed))
        self.speed += dv
        rate = self.speed / p.wheelbase * math.tan(steer)
        limit = math.radians(p.max_turn_rate)
        self.yaw_rate = max(-limit, min(limit, rate))
        self.heading = (self.heading + self.yaw_rate * dt) % (2.0 * math.pi)
        self.x += self.speed * math.sin(self.heading) * dt
        self.y += self.speed * math.cos(self.heading) * dt
        return arrived


def _whole(value: float) -> int:
    """A float command parameter as an int; -1 (invalid everywhere here) when not whole."""
    return int(value) if math.isfinite(value) and value == int(value) else -1


def _valid_latlon(lat: float, lon: float) -> bool:
    return math.isfinite(lat) and math.isfinite(lon) and abs(lat) < 90.0 and abs(lon) <= 180.0


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class _Client:
    """One peer: a TCP connection or a UDP address; each has its own parser."""

    def __init__(self, name: str, sock: socket.socket, addr=None):
        self.name = name
        self.sock = sock
        self.addr = addr  # UDP peer address; None for TCP
        self.listener: socket.socket | None = None  # the TCP port it holds (--one-client)
        self.parser = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
        self.parser.robust_parsing = True
        self.last_seen = time.monotonic()
        self.parser_src = (255, 0)  # (system, component) of the ground station, once heard
        self.rates = dict(ap.DEFAULT_RATES)  # Hz per streamed message, as ArduPilot per channel
        self.next_at: dict[str, float] = {}

    def send(self, buf: bytes) -> bool:
        try:
            if self.addr is None:
                self.sock.send(buf)  # non-blocking: a stalled client loses telemetry
            else:
                self.sock.sendto(buf, self.addr)
            return True
        except (BlockingIOError, InterruptedError):
            return True
        except OSError:
            return False


class RoverSim:
    """The simulated autopilot: vehicle model, modes, mission, and the MAVLink endpoints."""

    def __init__(self, home: tuple[float, float, float], *, heading: float = 0.0,
                 speedup: float = 1.0, params: VehicleParams = VehicleParams(),
                 sysid: int = 1, drop_rate: float = 0.0, seed: int = 0,
                 arm_delay: float = 0.0, battery: float = 100.0, boot_time: float = 0.0,
                 param_values: dict[str, float] | None = None, state_path: str | None = None,
                 one_client: bool = False):
        self.home = home
        self.one_client = one_client
        self.origin = Origin(*home)  # the local frame is centred on home
        self.params = params
        self.speedup = speedup
        self.sysid = sysid
        self.drop_rate = drop_rate
        self.rng = random.Random(seed)
        self.arm_delay = arm_delay
        self.body = Bicycle(heading=math.radians(heading % 360.0))
        self.boot_time = boot_time
        self.mode = INITIALISING
        self.armed = False
        self.param = {name: ap.param_value(name, v) for name, (v, _) in ap.PARAMETERS.items()}
        self.param["MAV_SYSID"] = float(sysid)
        self.param["WP_RADIUS"] = params.wp_radius
        for name, value in (param_values or {}).items():
            if name not in self.param:
                raise SightlinkError(f"unknown parameter {name!r}")
            self.param[name] = ap.param_value(name, value)
        self.fence_items: list = []   # MISSION_ITEM_INT as uploaded with mission type FENCE
        self.fence = ap.Fence()
        self.fence_breached = False
        self.guided_origin = (0.0, 0.0)
        self.guided_reached = False
        self.gcs_seen: float | None = None  # sim time of the last heartbeat from MAV_GCS_SYSID
        self.failsafe_since: float | None = None
        self.failsafe_triggered = False
        self.signing_key: bytes | None = None
        self._signing_timestamp = 0
        self._fence_rx: dict | None = None
        self._pending: list = []  # messages that came while INITIALISING
        self.battery = battery / 100.0
        self.sim_time = 0.0
        # UTC as ArduPilot SITL keeps it: the wall clock when the simulation started, plus
        # simulated time (SYSTEM_TIME.time_unix_usec runs `speedup` times faster than the wall)
        self.utc_start = time.time()
        self.target: tuple[float, float] | None = None  # GUIDED target, local metres
        self.mission: list[MissionItem] = []
        self.current = 0
        self.mission_done = False
        self._rx: dict | None = None          # upload in progress
        self._last_upload: tuple | None = None  # (client, count) of the last finished upload
        self.dropped = 0   # mission messages lost on purpose (--drop-rate)
        self.rejected = 0  # messages that could not be handled
        self.enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.state_path = state_path
        if state_path is not None and os.path.exists(state_path):
            self._load_state(state_path)
        self._boot()
        self.sel = selectors.DefaultSelector()
        self.clients: list[_Client] = []
        self.listeners: list[tuple[str, socket.socket]] = []
        self._running = True
        self._heartbeat_now = False

    # ---------------------------------------------------------------- endpoints
    def listen(self, spec: str) -> str:
        """Open `tcp:127.0.0.1:PORT` or `udp:127.0.0.1:PORT` (port 0 = any); returns the bound address."""
        kind, _, rest = spec.partition(":")
        host, _, port_text = rest.rpartition(":")
        if kind not in ("tcp", "udp") or not port_text.isdigit() or int(port_text) > 65535:
            raise SightlinkError(f"--listen must be tcp:127.0.0.1:PORT or udp:127.0.0.1:PORT, got {spec!r}")
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = False
        if not loopback:
            raise SightlinkError(f"the simulator listens on a loopback address only, got {host!r}")
        if kind == "tcp":
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind((host, int(port_text)))
            except OSError as exc:
                raise SightlinkError(f"cannot listen on {spec}: {exc.strerror}") from None
            sock.listen(8)
        else:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind((host, int(port_text)))
            except OSError as exc:
                raise SightlinkError(f"cannot listen on {spec}: {exc.strerror}") from None
        return self._serve(kind, sock)

    def listen_fd(self, fd: int) -> str:
        """Serve an inherited TCP listening socket (a test harness holds its port across restarts)."""
        try:
            sock = socket.socket(fileno=fd)
        except OSError as exc:
            raise SightlinkError(f"--listen-fd {fd}: {exc.strerror}") from None
        if sock.type != socket.SOCK_STREAM or not ipaddress.ip_address(sock.getsockname()[0]).is_loopback:
            raise SightlinkError(f"--listen-fd {fd} must be a TCP socket listening on loopback")
        return self._serve("tcp", sock)

    def _serve(self, kind: str, sock: socket.socket) -> str:
        sock.setblocking(False)
        self.sel.register(sock, selectors.EVENT_READ, (kind, None))
        self.listeners.append((kind, sock))
        h, p = sock.getsockname()[:2]
        return f"{kind}:{h}:{p}"

    def stop(self, *_args) -> None:
        self._running = False

    def close(self) -> None:
        for client in list(self.clients):
            if client.addr is None:
                self._drop_client(client)
        for _, sock in self.listeners:
            with contextlib.suppress(KeyError, ValueError):
                self.sel.unregister(sock)  # (not watched while its one client is served)
            sock.close()
        self.listeners.clear()
        self.sel.close()

    # ---------------------------------------------------------------- main loop
    def run(self, tick: float = 0.02) -> None:
        """Serve and simulate until `stop()`."""
        last = time.monotonic()
        next_hb = 0.0
        while self._running:
            for key, events in self.sel.select(timeout=tick):
                self._on_readable(key.fileobj, key.data)
            now = time.monotonic()
            # a stall (debugger, overloaded machine) must not teleport the vehicle
            self._simulate(min(now - last, 0.25) * self.speedup)
            last = now
            # rates are in simulated time, as ArduPilot SITL's (its clock is the simulation's)
            if self._heartbeat_now or self.sim_time >= next_hb:
                self._heartbeat_now = False
                next_hb = self.sim_time + 1.0
                self._send_hb()
            self._send_streams(self.sim_time)
            self._expire_udp(now)
            self._upload_watchdog(now)

    def _on_readable(self, sock: socket.socket, data) -> None:
        kind, client = data
        if kind == "tcp" and client is None:
            try:
                conn, addr = sock.accept()
            except OSError:
                return
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client = _Client(f"tcp {addr[0]}:{addr[1]}", conn)
            if self.one_client:
                # ardurover accepts no one else on a serial port while it has a client
                # (UARTDriver::_check_connection); the next waits in the listen backlog
                self.sel.unregister(sock)
                client.listener = sock
            self._apply_signing(client.parser)
            self.clients.append(client)
            self.sel.register(conn, selectors.EVENT_READ, ("tcpc", client))
            log.info("client %s connected", client.name)
            self._send_hb()
            return
        if kind == "tcpc":
            try:
                buf = sock.recv(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                buf = b""
            if not buf:
                self._drop_client(client)
                return
            self._feed(client, buf)
            return
        # UDP datagram: find or make the client for its source address
        try:
            buf, addr = sock.recvfrom(65535)
        except OSError:
            return
        client = next((c for c in self.clients if c.addr == addr and c.sock is sock), None)
        if client is None:
            client = _Client(f"udp {addr[0]}:{addr[1]}", sock, addr)
            self._apply_signing(client.parser)
            self.clients.append(client)
            log.info("client %s seen", client.name)
        client.last_seen = time.monotonic()
        self._feed(client, buf)

    def _drop_client(self, client: _Client) -> None:
        log.info("client %s gone", client.name)
        if client in self.clients:
            self.clients.remove(client)
        if client.addr is None:
            try:
                self.sel.unregister(client.sock)
            except (KeyError, ValueError):
                pass
            client.sock.close()
            if client.listener is not None and any(s is client.listener for _, s in self.listeners):
                self.sel.register(client.listener, selectors.EVENT_READ, ("tcp", None))
                client.listener = None
        if self._rx is not None and self._rx["client"] is client:
            self._rx = None

    def _expire_udp(self, now: float) -> None:
        for client in [c for c in self.clients if c.addr is not None and now - c.last_seen > 10.0]:
            self.clients.remove(client)

    def _feed(self, client: _Client, buf: bytes) -> None:
        try:
            msgs = client.parser.parse_buffer(buf) or []
        except mavlink.MAVError as exc:
            log.debug("bad data from %s: %s", client.name, exc)
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                continue
            if getattr(msg, "target_system", 0) not in (0, self.sysid):
                continue
            if msg.get_type() in MISSION_MESSAGES and self._lose():
                continue
            if self.mode == INITIALISING:
                # ArduPilot's main loop is not running yet: messages wait until it is
                self._pending.append((client, msg))
                continue
            self._dispatch(client, msg)

    def _dispatch(self, client: _Client, msg) -> None:
        try:
            self._handle(client, msg)
        except Exception as exc:  # one bad message must not stop the vehicle
            self.rejected += 1
            log.error("dropped a %s from %s: %r", msg.get_type(), client.name, exc)
            log.debug("details", exc_info=True)

    def _lose(self) -> bool:
        if self.drop_rate > 0 and self.rng.random() < self.drop_rate:
            self.dropped += 1
            return True
        return False

    # ---------------------------------------------------------------- sending
    def _pack(self, msg) -> bytes:
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        return buf

    def _broadcast(self, msg) -> None:
        buf = self._pack(msg)
        for client in list(self.clients):
            if not client.send(buf) and client.addr is None:
                self._drop_client(client)

    def _reply(self, client: _Client, msg) -> None:
        if msg.get_type() in MISSION_MESSAGES and self._lose():
            return
        if client in self.clients and not client.send(self._pack(msg)) and client.addr is None:
            self._drop_client(client)

    def _boot_ms(self) -> int:
        return int(self.sim_time * 1000) & 0xFFFFFFFF

    def _send_hb(self) -> None:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode in (AUTO, GUIDED, RTL):
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        state = (mav.MAV_STATE_BOOT if self.mode == INITIALISING else
                 mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY)
        self._broadcast(self.enc.heartbeat_encode(
            mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, state))

    def _send_streams(self, now: float) -> None:
        """Each client gets each message at its own rate (ArduPilot's rates are per channel)."""
        built: dict[str, object] = {}
        for client in list(self.clients):
            for name, rate in client.rates.items():
                if rate <= 0 or now < client.next_at.get(name, 0.0):
                    continue
                client.next_at[name] = max(now, client.next_at.get(name, now)) + 1.0 / rate
                if client.next_at[name] < now:  # fell behind: do not burst to catch up
                    client.next_at[name] = now + 1.0 / rate
                if name not in built:
                    built[name] = getattr(self, "_msg_" + name.lower())()
                self._reply(client, built[name])
                if client not in self.clients:
                    break

    def _msg_global_position_int(self):
        lat, lon = self.origin.to_geo((self.body.x, self.body.y))[0]
        hdg = math.degrees(self.body.heading) % 360.0
        ve = self.body.speed * math.sin(self.body.heading)
        vn = self.body.speed * math.cos(self.body.heading)
        return self.enc.global_position_int_encode(
            self._boot_ms(), round(lat * 1e7), round(lon * 1e7), round(self.home[2] * 1000), 0,
            round(vn * 100), round(ve * 100), 0, round(hdg * 100) % 36000)

    def _msg_attitude(self):
        return self.enc.attitude_encode(self._boot_ms(), 0.0, 0.0, _wrap(self.body.heading), 0.0,
                                        0.0, self.body.yaw_rate)

    def _msg_vfr_hud(self):
        hdg = math.degrees(self.body.heading) % 360.0
        return self.enc.vfr_hud_encode(0.0, abs(self.body.speed), round(hdg) % 360,
                                       round(100 * abs(self.body.speed) / self.params.max_speed),
                                       self.home[2], 0.0)

    def _msg_sys_status(self):
        sensors = mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        volts = 10.5 + 2.1 * self.battery
        amps = 0.5 + 2.0 * abs(self.body.speed)
        return self.enc.sys_status_encode(
            sensors, sensors, sensors, 100, round(volts * 1000), round(amps * 100),
            round(self.battery * 100), 0, 0, 0, 0, 0, 0)

    def _msg_system_time(self):
        return self.enc.system_time_encode(int((self.utc_start + self.sim_time) * 1e6), self._boot_ms())

    def _msg_gps_raw_int(self):
        lat, lon = self.origin.to_geo((self.body.x, self.body.y))[0]
        fix = mav.GPS_FIX_TYPE_3D_FIX if self._estimate() else mav.GPS_FIX_TYPE_NO_FIX
        return self.enc.gps_raw_int_encode(
            int(self.sim_time * 1e6), fix, round(lat * 1e7), round(lon * 1e7),
            round(self.home[2] * 1000), 100, 100, round(abs(self.body.speed) * 100),
            round(math.degrees(self.body.heading) % 360.0 * 100) % 36000, 10)

    def _msg_fence_status(self):
        return self.enc.fence_status_encode(int(self.fence_breached), 0,
                                            mav.FENCE_BREACH_BOUNDARY if self.fence_breached else 0,
                                            0)

    def _msg_ekf_status_report(self):
        return self.enc.ekf_status_report_encode(self._ekf_flags(), 0, 0, 0, 0, 0)

    def _estimate(self) -> bool:
        """A position estimate, as Rover's ekf_position_ok() wants (after `--arm-delay`)."""
        return self.mode != INITIALISING and self.sim_time >= self.arm_delay

    def _ekf_flags(self) -> int:
        """EKF_STATUS_REPORT flags: a full estimate once the position estimate is there."""
        if not self._estimate():
            return mav.EKF_ATTITUDE | mav.EKF_CONST_POS_MODE
        return (mav.EKF_ATTITUDE | mav.EKF_VELOCITY_HORIZ | mav.EKF_VELOCITY_VERT
                | mav.EKF_POS_HORIZ_REL | mav.EKF_POS_HORIZ_ABS | mav.EKF_POS_VERT_ABS
                | mav.EKF_PRED_POS_HORIZ_REL | mav.EKF_PRED_POS_HORIZ_ABS)

    def _msg_mission_current(self):
        state = mav.MISSION_STATE_NO_MISSION if len(self.mission) <= 1 else (
            mav.MISSION_STATE_COMPLETE if self.mission_done else
            mav.MISSION_STATE_ACTIVE if self.mode == AUTO else mav.MISSION_STATE_PAUSED)
        return self.enc.mission_current_encode(self.current, max(len(self.mission) - 1, 0), state)

    def _send_cur(self) -> None:
        self._broadcast(self._msg_mission_current())

    def _send_pos(self) -> None:
        for name in ("GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD"):
            self._broadcast(getattr(self, "_msg_" + name.lower())())

    def _send_sys(self) -> None:
        for name in ("SYS_STATUS", "EKF_STATUS_REPORT"):
            self._broadcast(getattr(self, "_msg_" + name.lower())())

    def _text(self, client: _Client | None, severity: int, text: str) -> None:
        msg = self.enc.statustext_encode(severity, text.encode()[:50])
        if client is None:
            self._broadcast(msg)
        else:
            self._reply(client, msg)

    # ---------------------------------------------------------------- behaviour
    def _boot(self) -> None:
        """INITIALISING for `boot_time` simulated seconds, then INITIAL_MODE (MANUAL)."""
        if self.mode == INITIALISING and self.sim_time >= self.boot_time:
            mode = int(self.param["INITIAL_MODE"])
            self.mode = mode if mode in MODES else MANUAL
            self._heartbeat_now = True
            log.info("initialised; mode %s", MODES[self.mode])
            pending, self._pending = self._pending, []
            for client, msg in pending:
                if client in self.clients:
                    self._dispatch(client, msg)

    def _set_mode(self, mode: int) -> int:
        if mode not in MODES or self.mode == INITIALISING:
            return mav.MAV_RESULT_FAILED
        if mode == AUTO and len(self.mission) <= 1:
            return mav.MAV_RESULT_FAILED  # ArduPilot: "no mission"
        if mode == AUTO and (self.mode != AUTO or self.mission_done):
            if self.mission_done or not 1 <= self.current < len(self.mission):
                self.current = 1
            self.mission_done = False
        if mode == GUIDED and self.mode != GUIDED:
            self.target = None  # hold where it is until told where to go

        if mode != self.mode:
            log.info("mode %s -> %s", MODES[self.mode], MODES[mode])
        self.mode = mode
        self._heartbeat_now = True
        return mav.MAV_RESULT_ACCEPTED

    def _handle(self, client: _Client, msg) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if self._is_gcs(msg.get_srcSystem()):
                self.gcs_seen = self.sim_time
        elif kind in ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET"):
            getattr(self, "_on_" + kind.lower())(client, msg)
        elif kind == "REQUEST_DATA_STREAM":
            rate = msg.req_message_rate if msg.start_stop else 0
            for stream, names in ap.STREAMS.items():
                if msg.req_stream_id in (mav.MAV_DATA_STREAM_ALL, stream):
                    for name in names:
                        client.rates[name] = float(rate)
                        client.next_at.pop(name, None)
        elif kind == "SETUP_SIGNING":
            self._setup_signing(client, msg)
        elif kind == "COMMAND_LONG":
            result = self._command(client, msg)
            self._reply(client, self.enc.command_ack_encode(msg.command, result, 0, 0,
                                                            msg.get_srcSystem(),
                                                            msg.get_srcComponent()))
        elif kind == "SET_MODE":
            if msg.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                self._set_mode(msg.custom_mode)
        elif kind == "SET_POSITION_TARGET_GLOBAL_INT":
            uses_position = not msg.type_mask & (mav.POSITION_TARGET_TYPEMASK_X_IGNORE
                                                 | mav.POSITION_TARGET_TYPEMASK_Y_IGNORE)
            frames = (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT,
                      mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
            lat, lon = msg.lat_int / 1e7, msg.lon_int / 1e7
            if (self.mode == GUIDED and uses_position and msg.coordinate_frame in frames
                    and _valid_latlon(lat, lon)):
                x, y = self.origin.from_geo((lat, lon))[0]
                self.target = (float(x), float(y))
                # AR_WPNav: the leg starts where the vehicle is; reached is judged afresh
                self.guided_origin = (self.body.x, self.body.y)
                self.guided_reached = False
                log.info("guided target %.1f, %.1f", x, y)
        elif kind in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST",
                      "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_CLEAR_ALL",
                      "MISSION_SET_CURRENT"):
            mission_type = getattr(msg, "mission_type", 0)
            if mission_type == mav.MAV_MISSION_TYPE_MISSION:
                getattr(self, "_on_" + kind.lower())(client, msg)
            elif mission_type == mav.MAV_MISSION_TYPE_FENCE:
                self._on_fence(client, msg)

    def _command(self, client: _Client, msg) -> int:
        cmd = msg.command
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            flags = _whole(msg.param1)
            if flags < 0 or not flags & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mav.MAV_RESULT_UNSUPPORTED
            return self._set_mode(_whole(msg.param2))
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            force = _whole(msg.param2) == FORCE_ARM_MAGIC
            if msg.param1 == 1.0:
                if not force and self.mode not in ARMS_WITHOUT_POSITION and not self._estimate():
                    self._text(client, mav.MAV_SEVERITY_CRITICAL, "Arm: Need Position Estimate")
                    return mav.MAV_RESULT_FAILED
                self.armed = True
            elif msg.param1 == 0.0:
                self.armed = False
            else:
                return mav.MAV_RESULT_DENIED
            self._heartbeat_now = True
            log.info("%s", "armed" if self.armed else "disarmed")
            return mav.MAV_RESULT_ACCEPTED
        if cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self._set_mode(RTL)
        if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = ap.MESSAGE_IDS.get(_whole(msg.param1))
            if name is None:
                return mav.MAV_RESULT_FAILED
            interval = msg.param2  # µs; 0 = the default rate, -1 = off
            client.rates[name] = (ap.DEFAULT_RATES[name] if interval == 0 else
                                  0.0 if interval < 0 else 1e6 / interval)
            client.next_at.pop(name, None)
            return mav.MAV_RESULT_ACCEPTED
        if cmd == mav.MAV_CMD_MISSION_START:
            first = _whole(msg.param1)
            if 1 <= first < len(self.mission):
                self.current = first
                self.mission_done = False
            return self._set_mode(AUTO)
        if cmd == mav.MAV_CMD_DO_SET_MISSION_CURRENT:
            seq = _whole(msg.param1)
            if not 0 <= seq < len(self.mission):
                return mav.MAV_RESULT_DENIED
            self.current, self.mission_done = max(seq, 1), False
            return mav.MAV_RESULT_ACCEPTED
        return mav.MAV_RESULT_UNSUPPORTED

    # storage: what ArduPilot keeps across a reboot (parameters, signing key, fence, mission)
    def _save_state(self) -> None:
        if self.state_path is None:
            return
        state = {"params": self.param, "fence": self.fence_items,
                 "signing_key": self.signing_key.hex() if self.signing_key else None,
                 "signing_timestamp": self._signing_timestamp,
                 "mission": [dataclasses.astuple(it) for it in self.mission]}
        tmp = self.state_path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(state, f)
        os.replace(tmp, self.state_path)

    def _load_state(self, path: str) -> None:
        try:
            with open(path) as f:
                state = json.load(f)
            params = {k: float(v) for k, v in state["params"].items() if k in self.param}
            fence = [tuple(item) for item in state["fence"]]
            mission = [MissionItem(*item) for item in state["mission"]]
            key = bytes.fromhex(state["signing_key"]) if state["signing_key"] else None
            stamp = int(state["signing_timestamp"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SightlinkError(f"--state {path}: not a state file this simulator wrote ({exc})") from None
        self.param.update(params)
        self.mission, self.current = mission, 1 if len(mission) > 1 else 0
        self.signing_key, self._signing_timestamp = key, stamp
        self._apply_signing(self.enc)
        path, self.state_path = self.state_path, None  # loading is not a change to save
        if not self._set_fence(fence):
            raise SightlinkError(f"--state {path}: the fence in it is broken")
        self.state_path = path

    def _is_gcs(self, sysid: int) -> bool:
        """GCS::sysid_is_gcs: MAV_GCS_SYSID, or the range up to MAV_GCS_SYSID_HI."""
        low, high = int(self.param["MAV_GCS_SYSID"]), int(self.param["MAV_GCS_SYSID_HI"])
        return sysid == low if high <= low else low <= sysid <= high

    # parameter protocol (GCS_Param.cpp) -----------------------------------
    def _param_value(self, name: str, index: int):
        return self.enc.param_value_encode(name.encode(), self.param[name],
                                           ap.PARAMETERS[name][1], len(self.param), index)

    def _param_error(self, client: _Client, msg, name: str, index: int, error: int) -> None:
        self._reply(client, self.enc.param_error_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), name.encode()[:16], index, error))

    def _on_param_request_read(self, client: _Client, msg) -> None:
        names = list(self.param)
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                self._param_error(client, msg, "", msg.param_index, mav.MAV_PARAM_ERROR_DOES_NOT_EXIST)
                return
            name = names[msg.param_index]
        else:
            name = msg.param_id
            if name not in self.param:  # this version answers PARAM_ERROR, not silence
                self._param_error(client, msg, name, -1, mav.MAV_PARAM_ERROR_DOES_NOT_EXIST)
                return
        self._reply(client, self._param_value(name, names.index(name)))

    def _on_param_request_list(self, client: _Client, msg) -> None:
        for index, name in enumerate(self.param):
            self._reply(client, self._param_value(name, index))

    def _on_param_set(self, client: _Client, msg) -> None:
        name = msg.param_id
        if name not in self.param:
            self._param_error(client, msg, name, -1, mav.MAV_PARAM_ERROR_DOES_NOT_EXIST)
            return
        if not math.isfinite(msg.param_value):
            self._param_error(client, msg, name, -1, mav.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
            return
        self.param[name] = ap.param_value(name, msg.param_value)
        self._save_state()
        log.info("parameter %s = %g", name, self.param[name])
        self._broadcast(self._param_value(name, 65535))  # to every link, index -1 as uint16

    # MAVLink 2 signing (GCS_Signing.cpp) -----------------------------------
    def _setup_signing(self, client: _Client, msg) -> None:
        if self.armed:
            self._text(None, mav.MAV_SEVERITY_WARNING, "ERROR: Won't setup signing when armed")
            return
        key = bytes(msg.secret_key)
        self.signing_key = None if not any(key) and msg.initial_timestamp == 0 else key
        self._signing_timestamp = msg.initial_timestamp
        for parser in [self.enc] + [c.parser for c in self.clients]:
            self._apply_signing(parser)
        log.info("signing %s", "on" if self.signing_key else "off")
        self._save_state()

    def _apply_signing(self, parser) -> None:
        sig = parser.signing
        if self.signing_key is None:
            sig.secret_key, sig.sign_outgoing, sig.allow_unsigned_callback = None, False, None
            return
        sig.secret_key = self.signing_key
        sig.sign_outgoing = True
        sig.link_id = 0
        sig.timestamp = max(sig.timestamp, self._signing_timestamp)
        sig.allow_unsigned_callback = lambda _mav, msg_id: msg_id in UNSIGNED_OK

    # fence over the mission protocol (mission type FENCE) --------------------
    def _fence_reply(self, client: _Client, msg, kind: str, *args) -> None:
        self._reply(client, getattr(self.enc, kind + "_encode")(
            msg.get_srcSystem(), msg.get_srcComponent(), *args, mav.MAV_MISSION_TYPE_FENCE))

    def _on_fence(self, client: _Client, msg) -> None:
        kind = msg.get_type()
        if kind == "MISSION_COUNT":
            if msg.count == 0:
                self._set_fence([])
                self._fence_reply(client, msg, "mission_ack", mav.MAV_MISSION_ACCEPTED)
                return
            self._fence_rx = {"client": client, "count": msg.count, "items": []}
            self._fence_reply(client, msg, "mission_request_int", 0)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            rx = getattr(self, "_fence_rx", None)
            if rx is None or rx["client"] is not client:
                return
            if msg.seq == len(rx["items"]):
                allowed = ap.FENCE_VERTEX_COMMANDS + ap.FENCE_CIRCLE_COMMANDS + (
                    mav.MAV_CMD_NAV_FENCE_RETURN_POINT,)
                scale = 1e7 if kind == "MISSION_ITEM_INT" else 1.0
                if msg.command not in allowed or not _valid_latlon(msg.x / scale, msg.y / scale):
                    self._fence_rx = None
                    self._fence_reply(client, msg, "mission_ack", mav.MAV_MISSION_INVALID)
                    return
                rx["items"].append((msg.command, msg.param1, msg.x / scale, msg.y / scale))
            if len(rx["items"]) < rx["count"]:
                self._fence_reply(client, msg, "mission_request_int", len(rx["items"]))
                return
            self._fence_rx = None
            ok = self._set_fence(rx["items"])
            self._fence_reply(client, msg, "mission_ack",
                              mav.MAV_MISSION_ACCEPTED if ok else mav.MAV_MISSION_INVALID)
        elif kind == "MISSION_REQUEST_LIST":
            self._fence_reply(client, msg, "mission_count", len(self.fence_items))
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if not 0 <= msg.seq < len(self.fence_items):
                self._fence_reply(client, msg, "mission_ack", mav.MAV_MISSION_INVALID_SEQUENCE)
                return
            command, p1, lat, lon = self.fence_items[msg.seq]
            self._fence_reply(client, msg, "mission_item_int", msg.seq, mav.MAV_FRAME_GLOBAL,
                              command, 0, 1, p1, 0, 0, 0, round(lat * 1e7), round(lon * 1e7), 0.0)
        elif kind == "MISSION_CLEAR_ALL":
            self._set_fence([])
            self._fence_reply(client, msg, "mission_ack", mav.MAV_MISSION_ACCEPTED)

    def _set_fence(self, items: list) -> bool:
        """Store a fence if its polygons are whole (each vertex says its polygon's size)."""
        fence = ap.Fence()
        i = 0
        while i < len(items):
            command, p1, lat, lon = items[i]
            local = tuple(float(v) for v in self.origin.from_geo((lat, lon))[0])
            if command in ap.FENCE_VERTEX_COMMANDS:
                n = int(p1)
                group = items[i:i + n]
                if n < 3 or len(group) < n or any(g[0] != command or int(g[1]) != n for g in group):
                    return False
                poly = [tuple(float(v) for v in self.origin.from_geo((g[2], g[3]))[0]) for g in group]
                (fence.inclusions if command == ap.FENCE_VERTEX_COMMANDS[0] else fence.exclusions).append(poly)
                i += n
                continue
            if command in ap.FENCE_CIRCLE_COMMANDS:
                if not p1 > 0:
                    return False
                (fence.circles_in if command == ap.FENCE_CIRCLE_COMMANDS[0] else fence.circles_out).append((local, float(p1)))
            i += 1
        self.fence_items, self.fence = list(items), fence
        self._save_state()
        log.info("fence of %d items", len(items))
        return True

    def _fence_enabled(self) -> bool:
        return self.param["FENCE_ENABLE"] == 1

    def _outside_fence(self, p: tuple[float, float]) -> bool:
        kinds = int(self.param["FENCE_TYPE"])
        if kinds & ap.FENCE_TYPE_POLYGON and self.fence.breached(p):
            return True
        return bool(kinds & ap.FENCE_TYPE_CIRCLE) and math.hypot(*p) > self.param["FENCE_RADIUS"]

    def _fence_speed_limit(self) -> float:
        """Simple avoidance (AVOID_ENABLE bit 0): stop FENCE_MARGIN short of the fence ahead."""
        if not (self._fence_enabled() and int(self.param["AVOID_ENABLE"]) & 1):
            return math.inf
        p = (self.body.x, self.body.y)
        ahead = (math.sin(self.body.heading), math.cos(self.body.heading))
        distance = math.inf
        kinds = int(self.param["FENCE_TYPE"])
        if kinds & ap.FENCE_TYPE_POLYGON:
            distance = self.fence.distance_ahead(p, ahead)
        if kinds & ap.FENCE_TYPE_CIRCLE:
            distance = min(distance, ap.ray_to_circle(p, ahead, (0.0, 0.0), self.param["FENCE_RADIUS"]))
        room = distance - self.param["FENCE_MARGIN"]
        return math.sqrt(2.0 * 0.5 * self.params.max_accel * max(0.0, room))

    def _failsafe_action(self, action: int, why: str) -> None:
        if action == ap.FS_NONE:
            return
        if action == ap.FS_TERMINATE:
            self.armed = False
            self._heartbeat_now = True
        elif action in (ap.FS_RTL, ap.FS_SMARTRTL):
            self._set_mode(RTL)  # no SmartRTL here: its fall-back, RTL
        else:
            self._set_mode(HOLD)
        log.warning("%s: mode %s", why, MODES.get(self.mode, self.mode))

    def _check_failsafes(self) -> None:
        # fence breach (Rover/fence.cpp): only armed, only on a new breach
        p = (self.body.x, self.body.y)
        breached = self._fence_enabled() and self._outside_fence(p)
        if breached and not self.fence_breached and self.armed:
            self._failsafe_action(int(self.param["FENCE_ACTION"]), "fence breached")
        self.fence_breached = breached
        # GCS failsafe (Rover.cpp gcs_failsafe_check, failsafe.cpp failsafe_trigger)
        enabled = self.param["FS_GCS_ENABLE"] != 0
        lost = (enabled and self.gcs_seen is not None
                and self.sim_time - self.gcs_seen >= self.param["FS_GCS_TIMEOUT"])
        if not lost:
            if self.failsafe_triggered:
                self._text(None, mav.MAV_SEVERITY_INFO, "GCS Failsafe Cleared")
            self.failsafe_since, self.failsafe_triggered = None, False
            return
        if self.failsafe_since is None:
            self.failsafe_since = self.sim_time
        in_hold_ok = int(self.param["FS_OPTIONS"]) & ap.FS_OPTION_ACTIVE_IN_HOLD
        if (not self.failsafe_triggered and self.sim_time - self.failsafe_since > self.param["FS_TIMEOUT"]
                and self.mode != RTL and (self.mode != HOLD or in_hold_ok)):
            self.failsafe_triggered = True
            self._text(None, mav.MAV_SEVERITY_WARNING, "GCS Failsafe")
            if self.mode == AUTO and self.param["FS_GCS_ENABLE"] == 2:
                self._text(None, mav.MAV_SEVERITY_WARNING, "Failsafe - Continuing Auto Mode")
            else:
                self._failsafe_action(int(self.param["FS_ACTION"]), "GCS failsafe")

    # mission protocol (server side) --------------------------------------
    def _request(self, client: _Client, seq: int) -> None:
        self._reply(client, self.enc.mission_request_int_encode(
            client.parser_src[0], client.parser_src[1], seq, mav.MAV_MISSION_TYPE_MISSION))

    def _ack(self, client: _Client, result: int) -> None:
        self._reply(client, self.enc.mission_ack_encode(
            client.parser_src[0], client.parser_src[1], result, mav.MAV_MISSION_TYPE_MISSION))

    def _on_mission_count(self, client: _Client, msg) -> None:
        client.parser_src = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.count == 0:
            self.mission, self.current, self.mission_done = [], 0, False
            self._ack(client, mav.MAV_MISSION_ACCEPTED)
            return
        if msg.count > 700:
            self._ack(client, mav.MAV_MISSION_NO_SPACE)
            return
        self._rx = {"client": client, "count": msg.count, "items": [], "asked": time.monotonic(),
                    "retries": 0}
        self._request(client, 0)

    def _on_mission_item_int(self, client: _Client, msg, scale: float = 1e7) -> None:
        client.parser_src = (msg.get_srcSystem(), msg.get_srcComponent())
        rx = self._rx
        if rx is None or rx["client"] is not client:
            if self._last_upload == (client, msg.seq + 1):
                self._ack(client, mav.MAV_MISSION_ACCEPTED)  # our final ack was lost
            return
        expected = len(rx["items"])
        if msg.seq == expected:
            if msg.frame not in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                 mav.MAV_FRAME_GLOBAL_INT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                 mav.MAV_FRAME_MISSION):
                self._rx = None
                self._ack(client, mav.MAV_MISSION_UNSUPPORTED_FRAME)
                return
            if msg.seq > 0 and not (_valid_latlon(msg.x / scale, msg.y / scale)
                                    and math.isfinite(msg.z)):
                self._rx = None
                self._ack(client, mav.MAV_MISSION_INVALID_PARAM5_X)
                return
            rx["items"].append(MissionItem(msg.seq, msg.command, msg.frame, msg.x / scale,
                                     msg.y / scale, msg.z))
            rx["retries"] = 0
        if len(rx["items"]) == rx["count"]:
            items = rx["items"]
            items[0] = MissionItem(0, mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_FRAME_GLOBAL, *self.home)
            self.mission, self.current, self.mission_done = items, 1, False
            self._save_state()
            self._rx = None
            self._last_upload = (client, rx["count"])
            log.info("mission of %d items received", len(items))
            self._ack(client, mav.MAV_MISSION_ACCEPTED)
            return
        rx["asked"] = time.monotonic()
        self._request(client, len(rx["items"]))

    def _on_mission_item(self, client: _Client, msg) -> None:
        self._on_mission_item_int(client, msg, scale=1.0)

    def _upload_watchdog(self, now: float) -> None:
        rx = self._rx
        if rx is None or now - rx["asked"] < 0.3:
            return
        rx["retries"] += 1
        rx["asked"] = now
        if rx["retries"] > 20:
            log.warning("mission upload from %s abandoned", rx["client"].name)
            self._rx = None
            self._ack(rx["client"], mav.MAV_MISSION_OPERATION_CANCELLED)
            return
        self._request(rx["client"], len(rx["items"]))

    def _on_mission_request_list(self, client: _Client, msg) -> None:
        self._reply(client, self.enc.mission_count_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), len(self.mission),
            mav.MAV_MISSION_TYPE_MISSION))

    def _on_mission_request_int(self, client: _Client, msg) -> None:
        if not 0 <= msg.seq < len(self.mission):
            self._reply(client, self.enc.mission_ack_encode(
                msg.get_srcSystem(), msg.get_srcComponent(), mav.MAV_MISSION_INVALID_SEQUENCE,
                mav.MAV_MISSION_TYPE_MISSION))
            return
        it = self.mission[msg.seq]
        self._reply(client, self.enc.mission_item_int_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), it.seq,
            mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT if it.seq else mav.MAV_FRAME_GLOBAL,
            it.command, int(it.seq == self.current), 1, 0, 0, 0, 0,
            round(it.lat * 1e7), round(it.lon * 1e7), it.alt, mav.MAV_MISSION_TYPE_MISSION))

    _on_mission_request = _on_mission_request_int

    def _on_mission_clear_all(self, client: _Client, msg) -> None:
        self.mission, self.current, self.mission_done = [], 0, False
        if self.mode == AUTO:
            self._set_mode(HOLD)
        self._reply(client, self.enc.mission_ack_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), mav.MAV_MISSION_ACCEPTED,
            mav.MAV_MISSION_TYPE_MISSION))

    def _on_mission_set_current(self, client: _Client, msg) -> None:
        if 0 <= msg.seq < len(self.mission):
            self.current, self.mission_done = max(msg.seq, 1), False
            self._send_cur()

    # simulation ----------------------------------------------------------
    def _simulate(self, dt_total: float) -> None:
        steps = max(1, math.ceil(dt_total / 0.02))
        dt = dt_total / steps
        for _ in range(steps):
            self._step(dt)

    def _step(self, dt: float) -> None:
        self.sim_time += dt
        self._boot()
        radius = self.param["WP_RADIUS"]
        target = None
        if self.mode == GUIDED and not self.guided_reached:
            target = self.target
        elif self.mode == RTL:
            target, radius = (0.0, 0.0), self.params.stop_radius
        elif self.mode == AUTO and not self.mission_done and 1 <= self.current < len(self.mission):
            item = self.mission[self.current]
            if item.command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                self._set_mode(RTL)
                return
            if item.command != mav.MAV_CMD_NAV_WAYPOINT:
                self._advance()  # DO_ items and the like: nothing to drive
                return
            x, y = self.origin.from_geo((item.lat, item.lon))[0]
            target = (float(x), float(y))
        if not self.armed:
            target = None
        speed = self.param["WP_SPEED"] if self.param["WP_SPEED"] > 0 else self.param["CRUISE_SPEED"]
        limit = min(speed, self._fence_speed_limit()) if target is not None else math.inf
        arrived = self.body.step(self.params, dt, target, radius, limit)
        used = 1e-5 + 1e-4 * abs(self.body.speed)  # fraction per second
        self.battery = max(0.0, self.battery - used * dt)
        if self.mode == GUIDED and target is not None and (arrived or self._past_finish_line(target)):
            # ModeGuided::update: reached within WP_RADIUS (or past the finish line): tell
            # once, then stop there and stay in GUIDED
            self.guided_reached = True
            self._broadcast(self.enc.mission_item_reached_encode(0))
            log.info("guided target reached %.1f m from it",
                     math.hypot(target[0] - self.body.x, target[1] - self.body.y))
        if arrived and self.mode == AUTO:
            self._broadcast(self.enc.mission_item_reached_encode(self.current))
            log.info("mission item %d reached", self.current)
            self._advance()
        self._check_failsafes()

    def _past_finish_line(self, target: tuple[float, float]) -> bool:
        """Location::past_interval_finish_line: beyond the line through the target across the leg."""
        ox, oy = self.guided_origin
        lx, ly = target[0] - ox, target[1] - oy
        if lx == ly == 0.0:
            return True
        return (self.body.x - target[0]) * lx + (self.body.y - target[1]) * ly >= 0.0

    def _advance(self) -> None:
        if self.current + 1 < len(self.mission):
            self.current += 1
        else:
            self.mission_done = True
            self._text(None, mav.MAV_SEVERITY_INFO, "Mission Complete")
        self._send_cur()


# --------------------------------------------------------------------------- CLI
def register(subparsers) -> None:
    p = subparsers.add_parser("vehicle", help="run a MAVLink 2 rover simulator",
                              description=__doc__.splitlines()[0])
    p.add_argument("--home", type=floats(2, 3, "LAT,LON[,ALT]"), required=True,
                   help="home position LAT,LON[,ALT] in degrees and metres")
    p.add_argument("--listen", action="append", default=[], metavar="tcp:127.0.0.1:PORT",
                   help="endpoint to serve (repeatable; udp:127.0.0.1:PORT too; port 0 = any)")
    p.add_argument("--listen-fd", action="append", type=int, default=[], metavar="FD",
                   help="serve an inherited TCP socket already listening on loopback (repeatable)")
    p.add_argument("--one-client", action="store_true",
                   help="serve one client at a time on each TCP port, as ArduPilot SITL's serial "
                        "ports (the next one waits, connected but unserved)")
    p.add_argument("--speedup", type=positive, default=1.0, help="simulated seconds per second")
    p.add_argument("--heading", type=float, default=0.0, help="initial heading, degrees from north")
    p.add_argument("--max-speed", type=positive, default=VehicleParams.max_speed, help="m/s")
    p.add_argument("--max-turn-rate", type=positive, default=VehicleParams.max_turn_rate,
                   help="deg/s")
    p.add_argument("--wp-radius", type=positive, default=VehicleParams.wp_radius,
                   help="initial WP_RADIUS: GUIDED and AUTO count a target reached within it, m")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (1-250)")
    p.add_argument("--drop-rate", type=float, default=0.0,
                   help="probability of dropping each mission-protocol message")
    p.add_argument("--seed", type=int, default=0, help="seed for --drop-rate")
    p.add_argument("--arm-delay", type=float, default=0.0,
                   help="simulated seconds before arming is allowed (like a GPS warm-up)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set an autopilot parameter at start (repeatable)")
    p.add_argument("--battery", type=float, default=100.0, help="initial battery charge, %%")
    p.add_argument("--state", metavar="FILE",
                   help="keep parameters, signing key, fence and mission in FILE across restarts, "
                        "as the autopilot's storage does")
    p.add_argument("--boot-time", type=float, default=1.0,
                   help="simulated seconds in INITIALISING (mode 16) before MANUAL")
    p.set_defaults(handler=run_vehicle)


def run_vehicle(args: argparse.Namespace) -> int:
    if not args.listen and not args.listen_fd:
        raise SightlinkError("give at least one --listen or --listen-fd")
    home = tuple(args.home) + ((0.0,) if len(args.home) == 2 else ())
    Origin(*home)  # validates the home position
    if not 0.0 <= args.drop_rate < 1.0:
        raise SightlinkError(f"--drop-rate must be in [0, 1), got {args.drop_rate}")
    if not 1 <= args.sysid <= 250:
        raise SightlinkError(f"--sysid must be 1..250, got {args.sysid}")
    if not 0.0 <= args.battery <= 100.0:
        raise SightlinkError(f"--battery must be 0..100, got {args.battery}")
    if not math.isfinite(args.heading) or not math.isfinite(args.arm_delay):
        raise SightlinkError("--heading and --arm-delay must be finite numbers")
    params = VehicleParams(max_speed=args.max_speed, max_turn_rate=args.max_turn_rate,
                           wp_radius=args.wp_radius)
    if not math.isfinite(args.boot_time) or args.boot_time < 0:
        raise SightlinkError(f"--boot-time must be a finite number >= 0, got {args.boot_time}")
    values = {}
    for text in args.param:
        name, sep, value = text.partition("=")
        try:
            values[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not math.isfinite(values.get(name.strip(), math.nan)):
            raise SightlinkError(f"--param must be NAME=NUMBER, got {text!r}")
    sim = RoverSim(home, heading=args.heading, speedup=args.speedup, params=params,
                   sysid=args.sysid, drop_rate=args.drop_rate, seed=args.seed,
                   arm_delay=args.arm_delay, battery=args.battery, boot_time=args.boot_time,
                   param_values=values, state_path=args.state, one_client=args.one_client)
    try:
        for spec in args.listen:
            print(f"listening {sim.listen(spec)}", flush=True)
        for fd in args.listen_fd:
            print(f"listening {sim.listen_fd(fd)}", flush=True)
        signal.signal(signal.SIGTERM, sim.stop)
        signal.signal(signal.SIGINT, sim.stop)
        sim.run()
    finally:
        sim.close()
    log.info("stopped; %d mission messages dropped", sim.dropped)
    return 0


if __name__ == "__main__":  # pragma: no cover
    from sim.cli import main

    sys.exit(main(["vehicle", *sys.argv[1:]]))
