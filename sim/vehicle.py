"""`sightlink-sim vehicle`: a MAVLink 2 rover that stands in for ArduPilot Rover SITL.

The vehicle is a kinematic bicycle (wheelbase L, steering limit, maximum speed,
acceleration and turn rate) driven by a simple controller toward the current target: steer
in proportion to the bearing error, slow down for large errors and near the target, and
drive straight when the target lies inside the minimum turning circle (so it never orbits).

It speaks the ArduPilot Rover subset the product uses:
- HEARTBEAT (GROUND_ROVER, ARDUPILOTMEGA, custom modes MANUAL 0, HOLD 4, AUTO 10, RTL 11,
  GUIDED 15, armed flag in base_mode) at 1 Hz and at once after a mode or arming change;
  GLOBAL_POSITION_INT, ATTITUDE, VFR_HUD at 10 Hz; SYS_STATUS (a slowly draining battery)
  at 2 Hz; MISSION_CURRENT at 1 Hz (rates in wall-clock time, whatever the speed-up).
- COMMAND_LONG → COMMAND_ACK: DO_SET_MODE (unknown mode, or AUTO without a mission →
  FAILED), COMPONENT_ARM_DISARM (refused with "Arm: Need Position Estimate" until
  `--arm-delay` simulated seconds have passed, unless forced), NAV_RETURN_TO_LAUNCH,
  MISSION_START, DO_SET_MISSION_CURRENT; anything else → UNSUPPORTED. SET_MODE too.
- SET_POSITION_TARGET_GLOBAL_INT, obeyed in GUIDED only and only when the type_mask uses
  the position (as ArduPilot, it is silently ignored otherwise).
- The mission protocol, server side: MISSION_COUNT → MISSION_REQUEST_INT … → MISSION_ACK
  (re-requests after a silence; a duplicate item is answered with the next request),
  MISSION_REQUEST_LIST download, MISSION_CLEAR_ALL, MISSION_SET_CURRENT. Item 0 is home.
  AUTO drives the NAV_WAYPOINT items from seq 1, sending MISSION_ITEM_REACHED and
  MISSION_CURRENT; at the end it stops. HOLD stops; RTL drives home and stops there.
- `--drop-rate P --seed S` drops each mission-protocol message (both directions) with
  probability P from a seeded generator: the lossy serial link uploads must survive.

It listens on 127.0.0.1 only: TCP (several clients at once; each reply goes to the client
that asked, telemetry to all) and optionally UDP (clients are learned from what they send).
SIGTERM or SIGINT stops it cleanly with status 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import ipaddress
import logging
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

log = logging.getLogger(__name__)
mav = mavlink

#: the modes this simulator flies; ArduPilot refuses the others as unsupported
MODES = {m.value: m.name for m in (Mode.MANUAL, Mode.HOLD, Mode.AUTO, Mode.RTL, Mode.GUIDED)}
MANUAL, HOLD, AUTO, RTL, GUIDED = Mode.MANUAL, Mode.HOLD, Mode.AUTO, Mode.RTL, Mode.GUIDED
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
    wp_radius: float = 2.0           # m: an AUTO waypoint counts as reached within this
    stop_radius: float = 0.3         # m: a GUIDED/RTL target counts as reached within this


@dataclasses.dataclass
class Bicycle:
    """Kinematic bicycle state: local metres (x east, y north), heading clockwise from north."""

    x: float = 0.0
    y: float = 0.0
    heading: float = 0.0  # radians
    speed: float = 0.0    # m/s, forward
    yaw_rate: float = 0.0

    def step(self, p: VehicleParams, dt: float, target: tuple[float, float] | None,
             stop_radius: float) -> bool:
        """Advance by `dt` s toward `target` (None = stop); True when within `stop_radius`."""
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
        self.parser = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
        self.parser.robust_parsing = True
        self.last_seen = time.monotonic()
        self.parser_src = (255, 0)  # (system, component) of the ground station, once heard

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
                 arm_delay: float = 0.0, battery: float = 100.0):
        self.home = home
        self.origin = Origin(*home)  # the local frame is centred on home
        self.params = params
        self.speedup = speedup
        self.sysid = sysid
        self.drop_rate = drop_rate
        self.rng = random.Random(seed)
        self.arm_delay = arm_delay
        self.body = Bicycle(heading=math.radians(heading % 360.0))
        self.mode = HOLD
        self.armed = False
        self.battery = battery / 100.0
        self.sim_time = 0.0
        self.target: tuple[float, float] | None = None  # GUIDED target, local metres
        self.mission: list[MissionItem] = []
        self.current = 0
        self.mission_done = False
        self._rx: dict | None = None          # upload in progress
        self._last_upload: tuple | None = None  # (client, count) of the last finished upload
        self.dropped = 0   # mission messages lost on purpose (--drop-rate)
        self.rejected = 0  # messages that could not be handled
        self.enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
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
        if kind not in ("tcp", "udp") or not port_text.isdigit():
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
            self.sel.unregister(sock)
            sock.close()
        self.listeners.clear()
        self.sel.close()

    # ---------------------------------------------------------------- main loop
    def run(self, tick: float = 0.02) -> None:
        """Serve and simulate until `stop()`."""
        last = time.monotonic()
        next_at = {"hb": 0.0, "pos": 0.0, "sys": 0.0, "cur": 0.0}
        periods = {"hb": 1.0, "pos": 0.1, "sys": 0.5, "cur": 1.0}
        while self._running:
            for key, events in self.sel.select(timeout=tick):
                self._on_readable(key.fileobj, key.data)
            now = time.monotonic()
            # a stall (debugger, overloaded machine) must not teleport the vehicle
            self._simulate(min(now - last, 0.25) * self.speedup)
            last = now
            if self._heartbeat_now:
                self._heartbeat_now = False
                next_at["hb"] = 0.0
            for name, period in periods.items():
                if now >= next_at[name]:
                    next_at[name] = now + period
                    getattr(self, f"_send_{name}")()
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
        self._broadcast(self.enc.heartbeat_encode(
            mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode,
            mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY))

    def _send_pos(self) -> None:
        lat, lon = self.origin.to_geo((self.body.x, self.body.y))[0]
        hdg = math.degrees(self.body.heading) % 360.0
        ve = self.body.speed * math.sin(self.body.heading)
        vn = self.body.speed * math.cos(self.body.heading)
        self._broadcast(self.enc.global_position_int_encode(
            self._boot_ms(), round(lat * 1e7), round(lon * 1e7), round(self.home[2] * 1000), 0,
            round(vn * 100), round(ve * 100), 0, round(hdg * 100) % 36000))
        yaw = _wrap(self.body.heading)
        self._broadcast(self.enc.attitude_encode(self._boot_ms(), 0.0, 0.0, yaw, 0.0, 0.0,
                                                 self.body.yaw_rate))
        self._broadcast(self.enc.vfr_hud_encode(0.0, abs(self.body.speed), round(hdg) % 360,
                                                round(100 * abs(self.body.speed) / self.params.max_speed),
                                                self.home[2], 0.0))

    def _send_sys(self) -> None:
        sensors = mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        volts = 10.5 + 2.1 * self.battery
        amps = 0.5 + 2.0 * abs(self.body.speed)
        self._broadcast(self.enc.sys_status_encode(
            sensors, sensors, sensors, 100, round(volts * 1000), round(amps * 100),
            round(self.battery * 100), 0, 0, 0, 0, 0, 0))
        self._broadcast(self.enc.ekf_status_report_encode(self._ekf_flags(), 0, 0, 0, 0, 0))

    def _ekf_flags(self) -> int:
        """EKF_STATUS_REPORT flags: a full estimate once the position estimate is there."""
        if self.sim_time < self.arm_delay:
            return mav.EKF_ATTITUDE | mav.EKF_CONST_POS_MODE
        return (mav.EKF_ATTITUDE | mav.EKF_VELOCITY_HORIZ | mav.EKF_VELOCITY_VERT
                | mav.EKF_POS_HORIZ_REL | mav.EKF_POS_HORIZ_ABS | mav.EKF_POS_VERT_ABS
                | mav.EKF_PRED_POS_HORIZ_REL | mav.EKF_PRED_POS_HORIZ_ABS)

    def _send_cur(self) -> None:
        state = mav.MISSION_STATE_NO_MISSION if len(self.mission) <= 1 else (
            mav.MISSION_STATE_COMPLETE if self.mission_done else
            mav.MISSION_STATE_ACTIVE if self.mode == AUTO else mav.MISSION_STATE_PAUSED)
        self._broadcast(self.enc.mission_current_encode(self.current, max(len(self.mission) - 1, 0),
                                                        state))

    def _text(self, client: _Client | None, severity: int, text: str) -> None:
        msg = self.enc.statustext_encode(severity, text.encode()[:50])
        if client is None:
            self._broadcast(msg)
        else:
            self._reply(client, msg)

    # ---------------------------------------------------------------- behaviour
    def _set_mode(self, mode: int) -> int:
        if mode not in MODES:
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
        if kind == "COMMAND_LONG":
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
                log.info("guided target %.1f, %.1f", x, y)
        elif kind in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST",
                      "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_CLEAR_ALL",
                      "MISSION_SET_CURRENT"):
            if getattr(msg, "mission_type", 0) == mav.MAV_MISSION_TYPE_MISSION:
                getattr(self, "_on_" + kind.lower())(client, msg)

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
                if not force and self.sim_time < self.arm_delay:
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
        target, radius = None, self.params.stop_radius
        if self.mode == GUIDED:
            target = self.target
        elif self.mode == RTL:
            target = (0.0, 0.0)
        elif self.mode == AUTO and not self.mission_done and 1 <= self.current < len(self.mission):
            item = self.mission[self.current]
            if item.command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                self._set_mode(RTL)
                return
            if item.command != mav.MAV_CMD_NAV_WAYPOINT:
                self._advance()  # DO_ items and the like: nothing to drive
                return
            x, y = self.origin.from_geo((item.lat, item.lon))[0]
            target, radius = (float(x), float(y)), self.params.wp_radius
        if not self.armed:
            target = None
        arrived = self.body.step(self.params, dt, target, radius)
        used = 1e-5 + 1e-4 * abs(self.body.speed)  # fraction per second
        self.battery = max(0.0, self.battery - used * dt)
        if arrived and self.mode == AUTO:
            self._broadcast(self.enc.mission_item_reached_encode(self.current))
            log.info("mission item %d reached", self.current)
            self._advance()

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
    p.add_argument("--speedup", type=positive, default=1.0, help="simulated seconds per second")
    p.add_argument("--heading", type=float, default=0.0, help="initial heading, degrees from north")
    p.add_argument("--max-speed", type=positive, default=VehicleParams.max_speed, help="m/s")
    p.add_argument("--max-turn-rate", type=positive, default=VehicleParams.max_turn_rate,
                   help="deg/s")
    p.add_argument("--wp-radius", type=positive, default=VehicleParams.wp_radius,
                   help="AUTO waypoint acceptance radius, m")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (1-250)")
    p.add_argument("--drop-rate", type=float, default=0.0,
                   help="probability of dropping each mission-protocol message")
    p.add_argument("--seed", type=int, default=0, help="seed for --drop-rate")
    p.add_argument("--arm-delay", type=float, default=0.0,
                   help="simulated seconds before arming is allowed (like a GPS warm-up)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set an autopilot parameter at start (repeatable)")
    p.add_argument("--battery", type=float, default=100.0, help="initial battery charge, %%")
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
    sim = RoverSim(home, heading=args.heading, speedup=args.speedup, params=params,
                   sysid=args.sysid, drop_rate=args.drop_rate, seed=args.seed,
                   arm_delay=args.arm_delay, battery=args.battery)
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
