"""The autopilot link: ArduPilot Rover over MAVLink 2.

One `Autopilot` object per vehicle. It opens the link (a context manager), keeps a reader
thread that sends the ground-station HEARTBEAT at 1 Hz and folds what the autopilot sends
into a frozen `Telemetry` snapshot, and offers commands that return once the autopilot has
acknowledged them or raise a typed exception that says what failed.

Addresses
---------
- ``/dev/serial0`` (any path under ``/dev/``) with ``baud=`` — a serial port;
- ``tcp:HOST:PORT`` — connect to a TCP server (ArduPilot SITL, the `sightlink-sim vehicle`);
- ``udpin:HOST:PORT`` or ``udp:HOST:PORT`` — listen; replies go to the last sender;
- ``udpout:HOST:PORT`` — send to a listening autopilot (it learns our address from the
  heartbeat).

Usage
-----
::

    from rover.autopilot import Autopilot, Mode

    with Autopilot("tcp:127.0.0.1:5760", origin=world.origin) as ap:
        ap.wait_connected(timeout=10)       # first HEARTBEAT from the autopilot
        ap.wait_position(timeout=60)        # first GLOBAL_POSITION_INT with a fix
        ap.set_mode(Mode.GUIDED)            # DO_SET_MODE, ack, then HEARTBEAT shows it
        ap.arm(retry_for=60)                # ardurover refuses until its EKF uses GPS
        ap.goto_xy(30.0, 5.0)               # SET_POSITION_TARGET_GLOBAL_INT (GUIDED)
        ap.wait(lambda s: s.distance_to_xy(30.0, 5.0) < 2.0, timeout=60)
        n = ap.upload_mission_xy([(20, 0), (20, 20)])   # mission seq 1..n; seq 0 is home
        ap.start_mission()                  # AUTO
        ap.wait(lambda s: s.mission_reached == n, timeout=120)
        ap.hold()

From asyncio (the rover daemon): telemetry is a stream, ``async for s in ap.telemetry():``
(the newest snapshot at each change; a slow consumer skips intermediate snapshots), or
``await ap.wait_async(predicate, timeout)``. Commands block for at most their timeout
while waiting for the acknowledgement, so call them as
``await asyncio.to_thread(ap.set_mode, Mode.HOLD)``. Every method is thread-safe; commands
are serialised (one COMMAND_LONG or mission transfer at a time). `add_listener(callback)`
calls back in the reader thread on every snapshot change (keep the callback quick).

API summary
-----------
``Autopilot(address, *, baud=57600, origin=None, link_timeout=3.0, command_timeout=1.0,
command_retries=3, reconnect_delay=0.5, heartbeat_interval=1.0, source_system=255,
source_component=190, target_system=None, target_component=1)``; `origin` is the world's
`planning.world.Origin` (needed only for the ``*_xy`` calls and `Telemetry.x/y`).

`Telemetry` (frozen): ``connected, system_id, mode, mode_name, armed, lat, lon, alt, x, y,
heading, groundspeed, battery_voltage, battery_remaining, mission_current,
mission_reached, status_text, last_heartbeat, link_losses, reconnects``,
``has_position``, ``distance_to_xy(x, y)``; None where not reported yet.

- ``open()`` / ``close()`` / ``with``: start / stop the reader thread and the link.
- ``state -> Telemetry``: the latest snapshot (never blocks).
- ``telemetry() -> AsyncIterator[Telemetry]``, ``wait_async(pred, timeout)``,
  ``add_listener(cb) -> remove``.
- ``wait(pred, timeout, what=...) -> Telemetry``; ``wait_connected(timeout)``;
  ``wait_position(timeout)``.
- ``command_long(command, *params, timeout=None, retries=None)``: the generic command.
- ``set_mode(mode)``, ``hold()``, ``rtl()``, ``guided()``, ``arm(force=False,
  retry_for=0.0)``, ``disarm(force=False)``.
- ``goto(lat, lon, alt=0.0)`` / ``goto_xy(x, y)``: GUIDED target (switches to GUIDED first).
- ``upload_mission(latlons)`` / ``upload_mission_xy(points) -> int`` (number of waypoints),
  ``download_mission() -> list[MissionItem]``, ``clear_mission()``, ``start_mission()``.
- ``to_xy(lat, lon)`` / ``to_latlon(x, y)``: via the world's origin.

Errors: `AutopilotError` and its subclasses `AutopilotTimeout` (no answer in time),
`CommandRejected(command, result, text)` (COMMAND_ACK not ACCEPTED; `text` is the
autopilot's last STATUSTEXT, e.g. "Arm: Need Position Estimate"), `MissionUploadFailed`
(`reason`, `seq`), `LinkDown` (no link to send on). Bad arguments (non-finite coordinates,
no origin for a local-frame call, a malformed address) raise `planning.errors.SightlinkError`.

Link loss: no HEARTBEAT from the autopilot for `link_timeout` seconds sets
``state.connected`` False and counts ``state.link_losses``; a TCP or serial link is then
closed and reopened every `reconnect_delay` seconds until heartbeats return
(``state.reconnects`` counts reopenings; EOF or an I/O error counts as a loss at once).
A UDP socket stays open: heartbeats simply resume. Commands during a loss raise `LinkDown`
or `AutopilotTimeout`.

MAVLink 2 is used regardless of the ``MAVLINK20`` environment variable because this
module takes the v2.0 ``ardupilotmega`` dialect directly (it never imports
``pymavlink.mavutil``, whose TCP class prints to stdout and spins on a closed socket).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import queue
import select
import socket
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterable, Sequence

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from comms.messages import Mode
from planning.errors import SightlinkError
from planning.world import Origin

log = logging.getLogger(__name__)

mav = mavlink  # the dialect module: enums and message classes


def mode_name(mode: int | None) -> str:
    """'GUIDED' for 15, 'MODE7' for an unknown number, 'UNKNOWN' for None."""
    if mode is None:
        return "UNKNOWN"
    known = Mode.from_number(mode)
    return known.name if known is not Mode.UNKNOWN else f"MODE{mode}"


#: SET_POSITION_TARGET_*: use x/y position only. Bits set = ignored: z (bit 2), velocity
#: (3-5), acceleration (6-8), yaw (10), yaw rate (11); bit 9 (force) clear. This is
#: ArduPilot Rover's documented "use position" mask, 0b1101_1111_1100.
TYPE_MASK_POSITION_ONLY = (
    mav.POSITION_TARGET_TYPEMASK_Z_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_VX_IGNORE | mav.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_AX_IGNORE | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
assert TYPE_MASK_POSITION_ONLY == 0x0DFC

#: param2 of MAV_CMD_COMPONENT_ARM_DISARM that skips the pre-arm checks
FORCE_ARM_MAGIC = 21196


# --------------------------------------------------------------------------- errors
class AutopilotError(Exception):
    """Something the autopilot did not do."""


class AutopilotTimeout(AutopilotError):
    """No answer (ack, heartbeat, state) within the timeout."""

    def __init__(self, what: str, timeout: float):
        super().__init__(f"timed out after {timeout:g} s waiting for {what}")
        self.what = what
        self.timeout = timeout


class CommandRejected(AutopilotError):
    """COMMAND_ACK with a result other than MAV_RESULT_ACCEPTED."""

    def __init__(self, command: int, result: int, text: str = ""):
        self.command = command
        self.result = result
        self.text = text
        msg = f"{self.command_name} rejected: {self.result_name}"
        super().__init__(msg + (f" ({text})" if text else ""))

    @property
    def command_name(self) -> str:
        return _enum_name("MAV_CMD", self.command)

    @property
    def result_name(self) -> str:
        return _enum_name("MAV_RESULT", self.result)


class MissionUploadFailed(AutopilotError):
    """The mission transfer was refused or did not complete."""

    def __init__(self, reason: str, seq: int | None = None):
        super().__init__(f"mission upload failed: {reason}" + ("" if seq is None else f" (item {seq})"))
        self.reason = reason
        self.seq = seq


class LinkDown(AutopilotError):
    """There is no open link to send on (it is being reopened)."""


def _enum_name(enum_name: str, value: int) -> str:
    entry = mav.enums.get(enum_name, {}).get(value)
    return entry.name if entry is not None else f"{enum_name}({value})"


# --------------------------------------------------------------------------- state
@dataclasses.dataclass(frozen=True)
class MissionItem:
    """One mission item as stored on the autopilot (degrees, metres)."""

    seq: int
    command: int
    frame: int
    lat: float
    lon: float
    alt: float


@dataclasses.dataclass(frozen=True)
class Telemetry:
    """The latest known state of the vehicle. None = not reported yet.

    `heading` is degrees clockwise from north; `alt` is metres above home;
    `x`, `y` are the local frame (metres east/north of the world's origin) when the
    `Autopilot` was given an origin. Times are `time.monotonic()` seconds.
    """

    connected: bool = False
    system_id: int | None = None
    mode: int | None = None
    armed: bool = False
    lat: float | None = None
    lon: float | None = None
    alt: float | None = None
    x: float | None = None
    y: float | None = None
    heading: float | None = None
    groundspeed: float | None = None
    battery_voltage: float | None = None
    battery_remaining: int | None = None
    mission_current: int = -1
    mission_reached: int = -1
    status_text: str = ""
    last_heartbeat: float = 0.0
    link_losses: int = 0
    reconnects: int = 0

    @property
    def mode_name(self) -> str:
        return mode_name(self.mode)

    @property
    def has_position(self) -> bool:
        return self.lat is not None

    def distance_to_xy(self, x: float, y: float) -> float:
        """Metres from the vehicle to local point (x, y); inf when unknown."""
        if self.x is None or self.y is None:
            return math.inf
        return math.hypot(self.x - x, self.y - y)


# --------------------------------------------------------------------------- links
class _Link:
    """A byte pipe: read whatever is there within a timeout, write a buffer."""

    def fileno(self) -> int:  # pragma: no cover - overridden
        raise NotImplementedError

    def read(self, timeout: float) -> bytes:
        """Bytes available within `timeout` (b"" if none). Raises EOFError / OSError."""
        ready, _, _ = select.select([self], [], [], timeout)
        return self._recv() if ready else b""

    def _recv(self) -> bytes:  # pragma: no cover - overridden
        raise NotImplementedError

    def write(self, buf: bytes) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


class _TcpLink(_Link):
    def __init__(self, host: str, port: int):
        self.sock = socket.create_connection((host, port), timeout=2.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.settimeout(2.0)  # bounded writes: a stuck peer must not hang a command

    def fileno(self) -> int:
        return self.sock.fileno()

    def _recv(self) -> bytes:
        data = self.sock.recv(4096)
        if not data:
            raise EOFError("TCP peer closed the connection")
        return data

    def write(self, buf: bytes) -> None:
        self.sock.sendall(buf)

    def close(self) -> None:
        self.sock.close()


class _UdpLink(_Link):
    def __init__(self, host: str, port: int, listen: bool):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.peer: tuple[str, int] | None = None
        if listen:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, port))
        else:
            self.peer = (host, port)
        self.listen = listen

    def fileno(self) -> int:
        return self.sock.fileno()

    def _recv(self) -> bytes:
        try:
            data, addr = self.sock.recvfrom(65535)
        except ConnectionRefusedError:  # ICMP port unreachable from a peer not yet up
            return b""
        if self.listen:
            self.peer = addr
        return data

    def write(self, buf: bytes) -> None:
        if self.peer is None:
            return  # listening and nobody has spoken yet
        try:
            self.sock.sendto(buf, self.peer)
        except ConnectionRefusedError:
            pass

    def close(self) -> None:
        self.sock.close()


class _SerialLink(_Link):
    def __init__(self, device: str, baud: int):
        import serial  # pyserial; imported here so TCP/UDP users need no serial port

        self.port = serial.Serial(device, baud, timeout=0, write_timeout=2.0)

    def fileno(self) -> int:
        return self.port.fileno()

    def _recv(self) -> bytes:
        data = self.port.read(self.port.in_waiting or 1)
        return bytes(data)

    def write(self, buf: bytes) -> None:
        self.port.write(buf)

    def close(self) -> None:
        self.port.close()


def parse_address(address: str, baud: int = 57600) -> tuple[str, Callable[[], _Link]]:
    """Check an address and return (kind, factory) where kind is tcp, udpin, udpout, serial."""
    if address.startswith("/dev/"):
        if baud <= 0:
            raise SightlinkError(f"serial baud rate must be positive, got {baud}")
        return "serial", lambda: _SerialLink(address, baud)
    kind, _, rest = address.partition(":")
    host, _, port_text = rest.rpartition(":")
    kinds = {"tcp": "tcp", "udp": "udpin", "udpin": "udpin", "udpout": "udpout"}
    if kind not in kinds or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise SightlinkError(f"autopilot address must be /dev/..., tcp:HOST:PORT, udpin:HOST:PORT "
                             f"or udpout:HOST:PORT, got {address!r}")
    port = int(port_text)
    kind = kinds[kind]
    if kind == "tcp":
        return kind, lambda: _TcpLink(host, port)
    return kind, lambda: _UdpLink(host, port, listen=(kind == "udpin"))


# --------------------------------------------------------------------------- the link
class Autopilot:
    """ArduPilot Rover over MAVLink 2; see the module docstring for the whole API.

    Parameters
    ----------
    address : str
        ``/dev/...`` (serial, with `baud`), ``tcp:H:P``, ``udpin:H:P``/``udp:H:P``, ``udpout:H:P``.
    origin : planning.world.Origin, optional
        The world's origin (anything with lat, lon[, alt] is converted to one). Anchors
        the local frame for `Telemetry.x/y`, `goto_xy`, `upload_mission_xy`.
    link_timeout : float
        Seconds without a HEARTBEAT after which the link counts as lost.
    command_timeout, command_retries : float, int
        Wait per COMMAND_LONG attempt, and how many times it is re-sent without an ack.
    reconnect_delay : float
        Seconds between attempts to reopen a lost TCP/serial link.
    target_system : int, optional
        The autopilot's system id; by default the first autopilot heard.
    """

    def __init__(self, address: str, *, baud: int = 57600, origin=None,
                 link_timeout: float = 3.0, command_timeout: float = 1.0,
                 command_retries: int = 3, reconnect_delay: float = 0.5,
                 heartbeat_interval: float = 1.0,
                 source_system: int = 255, source_component: int = mav.MAV_COMP_ID_MISSIONPLANNER,
                 target_system: int | None = None, target_component: int = 1):
        self.address = address
        self._kind, self._factory = parse_address(address, baud)
        if origin is not None and not isinstance(origin, Origin):
            origin = Origin(float(origin.lat), float(origin.lon), float(getattr(origin, "alt", 0.0)))
        self.origin: Origin | None = origin
        self.link_timeout = float(link_timeout)
        self.command_timeout = float(command_timeout)
        self.command_retries = int(command_retries)
        self.reconnect_delay = float(reconnect_delay)
        self.heartbeat_interval = float(heartbeat_interval)
        self.source_system = source_system
        self.source_component = source_component
        self.target_component = target_component
        self._fixed_target = target_system

        self._state = Telemetry(system_id=target_system)
        self._cond = threading.Condition()            # guards _state; notified on change
        self._send_lock = threading.Lock()            # one writer at a time on the link
        self._command_lock = threading.RLock()        # one command / transfer at a time
        self._subs_lock = threading.Lock()
        self._subscriptions: list[tuple[frozenset[str], queue.Queue]] = []
        self._listeners: list[Callable[[Telemetry], None]] = []
        self._link: _Link | None = None
        self._mav: mavlink.MAVLink | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._boot = time.monotonic()
        self._text_time = 0.0
        self.bad_messages = 0  #: undecodable MAVLink frames seen (counted, dropped)

    # ---------------------------------------------------------------- lifecycle
    def open(self) -> Autopilot:
        """Start the reader thread; it opens the link (and reopens it after a loss)."""
        if self._thread is not None:
            return self
        self._stop.clear()
        try:
            self._connect()
        except OSError as exc:  # not fatal: the reader keeps trying
            log.warning("autopilot %s: cannot open yet (%s); retrying", self.address, exc)
        self._thread = threading.Thread(target=self._run, name=f"autopilot {self.address}",
                                        daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the reader thread and close the link. Safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._disconnect()

    def __enter__(self) -> Autopilot:
        return self.open()

    def __exit__(self, *exc_info) -> None:
        self.close()

    # ---------------------------------------------------------------- state access
    @property
    def state(self) -> Telemetry:
        """The latest snapshot."""
        with self._cond:
            return self._state

    def add_listener(self, callback: Callable[[Telemetry], None]) -> Callable[[], None]:
        """Call `callback(snapshot)` in the reader thread on every change; returns a remover."""
        with self._subs_lock:
            self._listeners.append(callback)

        def remove() -> None:
            with self._subs_lock:
                if callback in self._listeners:
                    self._listeners.remove(callback)

        return remove

    async def telemetry(self) -> AsyncIterator[Telemetry]:
        """Async stream of snapshots: the current one, then the newest at each change."""
        loop = asyncio.get_running_loop()
        latest: asyncio.Queue[Telemetry] = asyncio.Queue(maxsize=1)

        def put(snapshot: Telemetry) -> None:
            if latest.full():
                latest.get_nowait()  # a slow consumer only needs the newest
            latest.put_nowait(snapshot)

        def push(snapshot: Telemetry) -> None:
            with contextlib.suppress(RuntimeError):  # loop already closed
                loop.call_soon_threadsafe(put, snapshot)

        remove = self.add_listener(push)
        try:
            yield self.state
            while True:
                yield await latest.get()
        finally:
            remove()

    async def wait_async(self, predicate: Callable[[Telemetry], bool], timeout: float,
                         what: str = "the vehicle state") -> Telemetry:
        """Asyncio form of `wait`."""
        async def scan() -> Telemetry:
            async for snapshot in self.telemetry():
                if predicate(snapshot):
                    return snapshot
            raise AssertionError("unreachable")  # pragma: no cover

        try:
            return await asyncio.wait_for(scan(), timeout)
        except asyncio.TimeoutError:
            raise AutopilotTimeout(what, timeout) from None

    def wait(self, predicate: Callable[[Telemetry], bool], timeout: float,
             what: str = "the vehicle state") -> Telemetry:
        """Block until `predicate(state)` holds; return that state or raise AutopilotTimeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate(self._state):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AutopilotTimeout(what, timeout)
                self._cond.wait(remaining)
            return self._state

    def wait_connected(self, timeout: float = 10.0) -> Telemetry:
        """Wait for a HEARTBEAT from the autopilot."""
        return self.wait(lambda s: s.connected, timeout, "a HEARTBEAT from the autopilot")

    def wait_position(self, timeout: float = 30.0) -> Telemetry:
        """Wait for a GLOBAL_POSITION_INT with a position (ArduPilot sends 0,0 before a fix)."""
        return self.wait(lambda s: s.has_position, timeout, "a position from the autopilot")

    # ---------------------------------------------------------------- frames
    def to_xy(self, lat: float, lon: float) -> tuple[float, float]:
        """WGS84 degrees → local metres via the origin."""
        x, y = self._need_origin().from_geo((lat, lon))[0]
        return float(x), float(y)

    def to_latlon(self, x: float, y: float) -> tuple[float, float]:
        """Local metres → WGS84 degrees via the origin."""
        _finite((x, y), "local point")
        lat, lon = self._need_origin().to_geo((x, y))[0]
        return float(lat), float(lon)

    def _need_origin(self) -> Origin:
        if self.origin is None:
            raise SightlinkError("the world has no origin: local coordinates cannot be mapped "
                                 "to latitude/longitude")
        return self.origin

    # ---------------------------------------------------------------- commands
    def command_long(self, command: int, *params: float, timeout: float | None = None,
                     retries: int | None = None) -> None:
        """Send COMMAND_LONG and wait for its COMMAND_ACK.

        Re-sent (confirmation 1, 2, ...) when no ack arrives within `timeout`;
        MAV_RESULT_IN_PROGRESS extends the wait. Raises `CommandRejected` for any other
        result than ACCEPTED and `AutopilotTimeout` when every attempt went unanswered.
        """
        if len(params) > 7:
            raise ValueError("COMMAND_LONG takes at most 7 parameters")
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        timeout = self.command_timeout if timeout is None else timeout
        retries = self.command_retries if retries is None else retries
        name = _enum_name("MAV_CMD", command)
        with self._command_lock, self._subscribe({"COMMAND_ACK"}) as acks:
            started = time.monotonic()
            for confirmation in range(retries + 1):
                self._send("command_long_send", self._target_system(), self.target_component,
                           command, min(confirmation, 255), *p)
                deadline = time.monotonic() + timeout
                while (remaining := deadline - time.monotonic()) > 0:
                    try:
                        ack = acks.get(timeout=remaining)
                    except queue.Empty:
                        break
                    if ack.command != command:
                        continue
                    if ack.result == mav.MAV_RESULT_IN_PROGRESS:
                        deadline = time.monotonic() + timeout
                        continue
                    if ack.result == mav.MAV_RESULT_ACCEPTED:
                        return
                    raise CommandRejected(command, ack.result, self._recent_text(started))
                log.info("no COMMAND_ACK for %s (attempt %d)", name, confirmation + 1)
        raise AutopilotTimeout(f"COMMAND_ACK for {name}", timeout * (retries + 1))

    def set_mode(self, mode: int, *, timeout: float | None = None) -> None:
        """Change the custom mode (DO_SET_MODE), then wait until a HEARTBEAT shows it."""
        mode = int(mode)
        self.command_long(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
        self.wait(lambda s: s.mode == mode, self.link_timeout if timeout is None else timeout,
                  f"a HEARTBEAT in mode {mode_name(mode)}")

    def hold(self) -> None:
        self.set_mode(Mode.HOLD)

    def rtl(self) -> None:
        self.set_mode(Mode.RTL)

    def guided(self) -> None:
        self.set_mode(Mode.GUIDED)

    def arm(self, *, force: bool = False, retry_for: float = 0.0) -> None:
        """Arm the motors and wait until a HEARTBEAT shows it.

        ArduPilot refuses while its pre-arm checks fail (e.g. "Need Position Estimate"
        for tens of seconds after boot); `retry_for` seconds keeps asking once a second.
        """
        deadline = time.monotonic() + retry_for
        while True:
            try:
                self.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1,
                                  FORCE_ARM_MAGIC if force else 0)
                break
            except CommandRejected as exc:
                if time.monotonic() + 1.0 > deadline:
                    raise
                log.info("arming refused (%s); retrying", exc)
                time.sleep(1.0)
        self.wait(lambda s: s.armed, self.link_timeout, "a HEARTBEAT showing the vehicle armed")

    def disarm(self, *, force: bool = False) -> None:
        """Disarm and wait until a HEARTBEAT shows it."""
        self.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_ARM_MAGIC if force else 0)
        self.wait(lambda s: not s.armed, self.link_timeout, "a HEARTBEAT showing the vehicle disarmed")

    def goto(self, lat: float, lon: float, alt: float = 0.0) -> None:
        """Drive to (lat, lon) in GUIDED (switching to GUIDED first if needed).

        ArduPilot does not acknowledge SET_POSITION_TARGET_GLOBAL_INT; watch the state.
        """
        _finite((lat, lon, alt), "target")
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise SightlinkError(f"target ({lat}, {lon}) is not a latitude/longitude")
        if self.state.mode != Mode.GUIDED:
            self.set_mode(Mode.GUIDED)
        self._send("set_position_target_global_int_send", self._time_boot_ms(),
                   self._target_system(), self.target_component,
                   mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, TYPE_MASK_POSITION_ONLY,
                   round(lat * 1e7), round(lon * 1e7), float(alt),
                   0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def goto_xy(self, x: float, y: float) -> None:
        """`goto` a point of the local frame."""
        self.goto(*self.to_latlon(x, y))

    # ---------------------------------------------------------------- missions
    def upload_mission(self, waypoints: Iterable[Sequence[float]], *, alt: float = 0.0,
                       item_timeout: float = 0.5, item_retries: int = 8,
                       timeout: float = 30.0) -> int:
        """Replace the mission with NAV_WAYPOINTs at `waypoints` ((lat, lon) degrees).

        Item 0 is ArduPilot's home slot (the autopilot overwrites it), so waypoint k of the
        list becomes mission seq k+1. Returns the number of waypoints (= the last seq).
        MISSION_COUNT and each item are re-sent when the autopilot's next request does
        not come within `item_timeout` (at most `item_retries` times in a row); the whole
        transfer must finish within `timeout`. Raises `MissionUploadFailed`.
        """
        points = [tuple(float(v) for v in p) for p in waypoints]
        if not points:
            raise SightlinkError("a mission needs at least one waypoint")
        for p in points:
            if len(p) not in (2, 3):
                raise SightlinkError(f"waypoint {p} is not (lat, lon) or (lat, lon, alt)")
            _finite(p, "waypoint")
        snap = self.state
        home = (snap.lat, snap.lon) if snap.has_position else points[0][:2]
        items = [(home[0], home[1], 0.0)] + [(p[0], p[1], p[2] if len(p) == 3 else alt)
                                             for p in points]
        tgt = self._target_system()

        def send_item(seq: int) -> None:
            lat, lon, a = items[seq]
            self._send("mission_item_int_send", tgt, self.target_component, seq,
                       mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_NAV_WAYPOINT,
                       0, 1, 0.0, 0.0, 0.0, 0.0, round(lat * 1e7), round(lon * 1e7), float(a),
                       mav.MAV_MISSION_TYPE_MISSION)

        def send_count() -> None:
            self._send("mission_count_send", tgt, self.target_component, len(items),
                       mav.MAV_MISSION_TYPE_MISSION)

        types = {"MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"}
        with self._command_lock, self._subscribe(types) as inbox:
            deadline = time.monotonic() + timeout
            last: int | None = None  # None: MISSION_COUNT was the last thing sent
            silent = 0
            send_count()
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise MissionUploadFailed(f"not finished within {timeout:g} s", last)
                try:
                    msg = inbox.get(timeout=min(item_timeout, remaining))
                except queue.Empty:
                    silent += 1
                    if silent > item_retries:
                        raise MissionUploadFailed(f"no answer after {item_retries} retries",
                                                  last) from None
                    log.info("mission upload: re-sending %s", "count" if last is None else f"item {last}")
                    send_count() if last is None else send_item(last)
                    continue
                if getattr(msg, "mission_type", 0) != mav.MAV_MISSION_TYPE_MISSION:
                    continue
                if msg.get_type() == "MISSION_ACK":
                    if msg.type == mav.MAV_MISSION_ACCEPTED:
                        if last == len(items) - 1:
                            log.info("mission of %d waypoints uploaded", len(points))
                            return len(points)
                        continue  # a stale ack from an earlier transfer
                    if msg.type == mav.MAV_MISSION_INVALID_SEQUENCE:
                        continue  # a duplicate item we re-sent; the vehicle asks again
                    raise MissionUploadFailed(_enum_name("MAV_MISSION_RESULT", msg.type), last)
                seq = msg.seq
                if not 0 <= seq < len(items):
                    raise MissionUploadFailed(f"autopilot asked for item {seq} of {len(items)}")
                silent = 0
                last = seq
                send_item(seq)

    def upload_mission_xy(self, points: Iterable[Sequence[float]], **kwargs) -> int:
        """`upload_mission` for points of the local frame."""
        return self.upload_mission([self.to_latlon(float(p[0]), float(p[1])) for p in points],
                                   **kwargs)

    def download_mission(self, *, item_timeout: float = 0.5, item_retries: int = 8,
                         timeout: float = 30.0) -> list[MissionItem]:
        """Read the mission back (MISSION_REQUEST_LIST / MISSION_REQUEST_INT), item 0 included."""
        tgt = self._target_system()
        types = {"MISSION_COUNT", "MISSION_ITEM_INT"}
        with self._command_lock, self._subscribe(types) as inbox:
            deadline = time.monotonic() + timeout

            def ask(send: Callable[[], None], accept: Callable[[object], bool], what: str):
                for _ in range(item_retries + 1):
                    send()
                    until = min(time.monotonic() + item_timeout, deadline)
                    while (remaining := until - time.monotonic()) > 0:
                        try:
                            msg = inbox.get(timeout=remaining)
                        except queue.Empty:
                            break
                        if accept(msg):
                            return msg
                    if time.monotonic() >= deadline:
                        break
                raise AutopilotTimeout(what, timeout)

            count = ask(lambda: self._send("mission_request_list_send", tgt, self.target_component,
                                           mav.MAV_MISSION_TYPE_MISSION),
                        lambda m: m.get_type() == "MISSION_COUNT", "MISSION_COUNT").count
            items = []
            for seq in range(count):
                m = ask(lambda: self._send("mission_request_int_send", tgt, self.target_component,
                                           seq, mav.MAV_MISSION_TYPE_MISSION),
                        lambda m: m.get_type() == "MISSION_ITEM_INT" and m.seq == seq,
                        f"MISSION_ITEM_INT {seq}")
                items.append(MissionItem(m.seq, m.command, m.frame, m.x / 1e7, m.y / 1e7, m.z))
            self._send("mission_ack_send", tgt, self.target_component, mav.MAV_MISSION_ACCEPTED,
                       mav.MAV_MISSION_TYPE_MISSION)
            return items

    def clear_mission(self, *, timeout: float | None = None) -> None:
        """MISSION_CLEAR_ALL, waiting for its MISSION_ACK."""
        timeout = self.command_timeout if timeout is None else timeout
        tgt = self._target_system()
        with self._command_lock, self._subscribe({"MISSION_ACK"}) as inbox:
            for _ in range(self.command_retries + 1):
                self._send("mission_clear_all_send", tgt, self.target_component,
                           mav.MAV_MISSION_TYPE_MISSION)
                try:
                    ack = inbox.get(timeout=timeout)
                except queue.Empty:
                    continue
                if ack.type != mav.MAV_MISSION_ACCEPTED:
                    raise MissionUploadFailed(_enum_name("MAV_MISSION_RESULT", ack.type))
                return
        raise AutopilotTimeout("MISSION_ACK for MISSION_CLEAR_ALL", timeout * (self.command_retries + 1))

    def start_mission(self) -> None:
        """Run the uploaded mission: switch to AUTO (seq 1 first)."""
        self.set_mode(Mode.AUTO)

    # ---------------------------------------------------------------- internals
    def _target_system(self) -> int:
        sid = self.state.system_id
        return 1 if sid is None else sid

    def _time_boot_ms(self) -> int:
        return int((time.monotonic() - self._boot) * 1000) & 0xFFFFFFFF

    def _recent_text(self, since: float) -> str:
        # a STATUSTEXT that arrived after the command was sent explains its refusal
        with self._cond:
            return self._state.status_text if self._text_time >= since else ""

    def _send(self, method: str, *args) -> None:
        with self._send_lock:
            if self._mav is None:
                raise LinkDown(f"no link to the autopilot at {self.address}")
            try:
                getattr(self._mav, method)(*args)
            except OSError as exc:
                raise LinkDown(f"sending to {self.address} failed: {exc}") from exc

    @contextlib.contextmanager
    def _subscribe(self, types: set[str]):
        inbox: queue.Queue = queue.Queue()
        entry = (frozenset(types), inbox)
        with self._subs_lock:
            self._subscriptions.append(entry)
        try:
            yield inbox
        finally:
            with self._subs_lock:
                self._subscriptions.remove(entry)

    def _connect(self) -> None:
        link = self._factory()
        m = mavlink.MAVLink(link, srcSystem=self.source_system, srcComponent=self.source_component)
        m.robust_parsing = True
        with self._send_lock:
            self._link, self._mav = link, m
        log.info("autopilot link %s open", self.address)

    def _disconnect(self) -> None:
        with self._send_lock:
            link, self._link, self._mav = self._link, None, None
        if link is not None:
            with contextlib.suppress(OSError):
                link.close()

    def _update(self, **changes) -> None:
        with self._cond:
            new = dataclasses.replace(self._state, **changes)
            if new == self._state:
                return
            self._state = new
            self._cond.notify_all()
        with self._subs_lock:
            listeners = list(self._listeners)
        for callback in listeners:
            try:
                callback(new)
            except Exception:  # a listener's bug must not kill the link
                log.exception("autopilot listener failed")

    def _run(self) -> None:
        next_heartbeat = 0.0
        next_attempt = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            link = self._link
            if link is None:
                if now < next_attempt:
                    self._stop.wait(min(0.1, next_attempt - now))
                    self._check_link(now)
                    continue
                try:
                    self._connect()
                    self._update(reconnects=self._state.reconnects + 1)
                    next_heartbeat = 0.0
                except OSError as exc:
                    log.debug("autopilot %s: reopen failed: %s", self.address, exc)
                    next_attempt = now + self.reconnect_delay
                continue
            if now >= next_heartbeat:
                next_heartbeat = now + self.heartbeat_interval
                with contextlib.suppress(LinkDown):
                    self._send("heartbeat_send", mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID,
                               0, 0, mav.MAV_STATE_ACTIVE)
            try:
                data = link.read(min(0.1, max(0.0, next_heartbeat - now)))
            except (OSError, EOFError, ValueError) as exc:
                log.warning("autopilot %s: link error: %s", self.address, exc)
                self._disconnect()
                self._lost(str(exc))
                next_attempt = now + self.reconnect_delay
                continue
            if data:
                self._feed(data)
            self._check_link(time.monotonic())

    def _feed(self, data: bytes) -> None:
        m = self._mav
        if m is None:
            return
        try:
            msgs = m.parse_buffer(data) or []
        except mavlink.MAVError as exc:
            self.bad_messages += 1
            log.debug("bad MAVLink data: %s", exc)
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.bad_messages += 1
                continue
            self._handle(msg)

    def _check_link(self, now: float) -> None:
        s = self._state
        if s.connected and now - s.last_heartbeat > self.link_timeout:
            self._lost(f"no heartbeat for {now - s.last_heartbeat:.1f} s")
            if self._kind in ("tcp", "serial") and self._link is not None:
                # a half-open TCP connection never reports EOF: reopen it
                self._disconnect()

    def _lost(self, reason: str) -> None:
        if self._state.connected:
            log.warning("autopilot %s: link lost (%s)", self.address, reason)
            self._update(connected=False, link_losses=self._state.link_losses + 1)

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        src = msg.get_srcSystem()
        s = self._state
        if kind == "HEARTBEAT":
            if msg.type == mav.MAV_TYPE_GCS or msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
                return  # another ground station, a gimbal, ...
            if s.system_id is None:
                log.info("autopilot system id %d", src)
            elif src != s.system_id:
                return
            if not s.connected:
                log.info("autopilot %s: link up", self.address)
            self._update(connected=True, system_id=src, mode=msg.custom_mode,
                         armed=bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED),
                         last_heartbeat=time.monotonic())
            return
        if s.system_id is None or src != s.system_id:
            return
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.source_system):
            return  # addressed to another ground station
        if kind == "GLOBAL_POSITION_INT":
            if msg.lat == 0 and msg.lon == 0:
                return  # ArduPilot's "no position yet"
            lat, lon = msg.lat / 1e7, msg.lon / 1e7
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                self.bad_messages += 1
                return
            changes = dict(lat=lat, lon=lon, alt=msg.relative_alt / 1000.0,
                           groundspeed=math.hypot(msg.vx, msg.vy) / 100.0)
            if msg.hdg != 65535:
                changes["heading"] = msg.hdg / 100.0
            if self.origin is not None:
                x, y = self.origin.from_geo((lat, lon))[0]
                changes.update(x=float(x), y=float(y))
            self._update(**changes)
        elif kind == "VFR_HUD":
            speed = float(msg.groundspeed)
            self._update(heading=float(msg.heading % 360),
                         groundspeed=speed if math.isfinite(speed) else None)
        elif kind == "SYS_STATUS":
            self._update(battery_voltage=None if msg.voltage_battery == 65535 else msg.voltage_battery / 1000.0,
                         battery_remaining=None if msg.battery_remaining < 0 else int(msg.battery_remaining))
        elif kind == "MISSION_CURRENT":
            self._update(mission_current=int(msg.seq))
        elif kind == "MISSION_ITEM_REACHED":
            log.info("mission item %d reached", msg.seq)
            self._update(mission_reached=int(msg.seq))
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            text = text.rstrip("\x00")
            log.info("autopilot says: %s", text)
            with self._cond:
                self._text_time = time.monotonic()
            self._update(status_text=text)
        with self._subs_lock:
            inboxes = [q for types, q in self._subscriptions if kind in types]
        for inbox in inboxes:
            inbox.put(msg)


def _finite(values: Sequence[float], what: str) -> None:
    if not all(math.isfinite(float(v)) for v in values):
        raise SightlinkError(f"{what} {tuple(values)} has a non-finite number")
