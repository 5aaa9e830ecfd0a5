"""What the autopilot tells us, folded into one frozen `Telemetry` snapshot per change.

The service decides which messages are the autopilot's (the first non-GCS HEARTBEAT fixes
its system id; messages addressed to another ground station are ignored), keeps the
snapshot, and offers it as a value (`state`), a blocking wait, an asyncio stream
(``async for s in ap.telemetry():`` — the newest snapshot at each change, a slow consumer
skips intermediate ones) and listener callbacks.

Honesty: each part of the snapshot carries the monotonic time it was last heard
(`last_heartbeat` for mode and armed, `position_time` for the position), and everything the
autopilot reports becomes unknown (None) when the link goes: no HEARTBEAT for
`link_timeout` seconds, an EOF or an I/O error. There is no position before the first
GLOBAL_POSITION_INT with a fix (ArduPilot sends lat = lon = 0 until then). On every new
link the service asks for all streams at `stream_rate_hz` (REQUEST_DATA_STREAM): ArduPilot
sends 1 Hz until a ground station asks for more.

Angles: MAVLink's compass heading (0 = north, clockwise) is converted here, at the edge, to
the product's ENU yaw (`yaw_deg`, counter-clockwise from east; docs/conventions.md).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import threading
import time
from collections.abc import AsyncIterator, Callable

from pymavlink.dialects.v20 import ardupilotmega as mav

from comms.messages import Mode
from planning.world import Origin
from rover.autopilot.errors import AutopilotTimeout, Cancelled
from rover.autopilot.link import MavLink

log = logging.getLogger(__name__)


def mode_name(mode: int | None) -> str:
    """'GUIDED' for 15, 'MODE7' for an unknown number, 'UNKNOWN' for None."""
    if mode is None:
        return "UNKNOWN"
    known = Mode.from_number(mode)
    return known.name if known is not Mode.UNKNOWN else f"MODE{mode}"


def compass_to_yaw_deg(heading: float) -> float:
    """Compass degrees (0 = north, clockwise) → ENU yaw degrees in [0, 360)."""
    return (90.0 - heading) % 360.0


@dataclasses.dataclass(frozen=True)
class Telemetry:
    """The latest known state of the vehicle. None = unknown (not reported yet, or the link
    is down).

    `yaw_deg` is ENU (counter-clockwise from east); `alt` metres above home; `x`, `y` the
    local frame when the autopilot link was given an origin. Times are `time.monotonic()`
    seconds: `last_heartbeat` dates `mode` and `armed`, `position_time` the position.
    `reached_count` counts MISSION_ITEM_REACHED messages (GUIDED sends seq 0 at each target).
    """

    connected: bool = False
    system_id: int | None = None
    mode: int | None = None
    armed: bool | None = None
    lat: float | None = None
    lon: float | None = None
    alt: float | None = None
    x: float | None = None
    y: float | None = None
    yaw_deg: float | None = None
    groundspeed: float | None = None
    battery_voltage: float | None = None
    battery_remaining: int | None = None
    mission_current: int = -1
    mission_reached: int = -1
    reached_count: int = 0
    status_text: str = ""
    last_heartbeat: float = 0.0
    position_time: float = 0.0
    link_losses: int = 0
    reconnects: int = 0

    @property
    def mode_name(self) -> str:
        return mode_name(self.mode)

    @property
    def has_position(self) -> bool:
        return self.lat is not None

    def heartbeat_age(self, now: float | None = None) -> float | None:
        """Seconds since mode and armed were last heard; None when unknown."""
        if not self.connected or self.last_heartbeat == 0.0:
            return None
        return max(0.0, (time.monotonic() if now is None else now) - self.last_heartbeat)

    def position_age(self, now: float | None = None) -> float | None:
        """Seconds since the position was last heard; None when there is none."""
        if not self.has_position:
            return None
        return max(0.0, (time.monotonic() if now is None else now) - self.position_time)

    def distance_to_xy(self, x: float, y: float) -> float:
        """Metres from the vehicle to local point (x, y); inf when unknown."""
        if self.x is None or self.y is None:
            return math.inf
        return math.hypot(self.x - x, self.y - y)


#: what the autopilot reports, all unknown again once the link goes
_UNKNOWN = dict(mode=None, armed=None, lat=None, lon=None, alt=None, x=None, y=None, yaw_deg=None,
                groundspeed=None, battery_voltage=None, battery_remaining=None, position_time=0.0)


class TelemetryService:
    """The snapshot and its streams; call the object for the async stream."""

    def __init__(self, link: MavLink, *, origin: Origin | None, link_timeout: float,
                 target_system: int | None = None, stream_rate_hz: float = 10.0) -> None:
        self._link = link
        self.origin = origin
        self.stream_rate_hz = stream_rate_hz
        self.link_timeout = float(link_timeout)
        self._state = Telemetry(system_id=target_system)
        self._cond = threading.Condition()
        self._listeners: list[Callable[[Telemetry], None]] = []
        self._listeners_lock = threading.Lock()
        self._text_time = 0.0
        link.accept = self.accept
        link.on_message(self.handle)
        link.on_idle(self.check)
        link.on_lost(self._lost)
        link.on_open(lambda: self._update(reconnects=self._state.reconnects + 1))

    # ---------------------------------------------------------------- access
    @property
    def state(self) -> Telemetry:
        with self._cond:
            return self._state

    def add_listener(self, callback: Callable[[Telemetry], None]) -> Callable[[], None]:
        """Call `callback(snapshot)` in the reader thread on every change; returns a remover."""
        with self._listeners_lock:
            self._listeners.append(callback)

        def remove() -> None:
            with self._listeners_lock:
                if callback in self._listeners:
                    self._listeners.remove(callback)

        return remove

    async def __call__(self) -> AsyncIterator[Telemetry]:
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
        async def scan() -> Telemetry:
            async for snapshot in self():
                if predicate(snapshot):
                    return snapshot
            raise AssertionError("unreachable")  # pragma: no cover

        try:
            return await asyncio.wait_for(scan(), timeout)
        except asyncio.TimeoutError:
            raise AutopilotTimeout(what, timeout) from None

    def wait(self, predicate: Callable[[Telemetry], bool], timeout: float,
             what: str = "the vehicle state", ticket=None) -> Telemetry:
        """Block until `predicate(state)` holds; return that state or raise AutopilotTimeout
        (or `Cancelled` at once when `ticket` is cancelled meanwhile)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate(self._state):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise AutopilotTimeout(what, timeout)
                if ticket is not None and ticket.cancelled:
                    raise Cancelled(f"stopped waiting for {what}: its task was cancelled")
                self._cond.wait(remaining if ticket is None else min(remaining, 0.05))
            return self._state

    def recent_text(self, since: float) -> str:
        """The last STATUSTEXT if it arrived after `since` (it explains a refusal)."""
        with self._cond:
            return self._state.status_text if self._text_time >= since else ""

    # ---------------------------------------------------------------- folding
    def _update(self, **changes) -> None:
        with self._cond:
            new = dataclasses.replace(self._state, **changes)
            if new == self._state:
                return
            self._state = new
            self._cond.notify_all()
        with self._listeners_lock:
            listeners = list(self._listeners)
        for callback in listeners:
            try:
                callback(new)
            except Exception:  # noqa: BLE001 - a listener's bug must not kill the link
                log.exception("autopilot listener failed")

    def check(self, now: float) -> None:
        s = self._state
        if s.connected and now - s.last_heartbeat > self.link_timeout:
            self._lost(f"no heartbeat for {now - s.last_heartbeat:.1f} s")
            if self._link.kind in ("tcp", "serial") and self._link.is_open:
                self._link.drop()  # a half-open TCP connection never reports EOF: reopen it

    def _lost(self, reason: str) -> None:
        if self._state.connected:
            log.warning("autopilot %s: link lost (%s)", self._link.address, reason)
            self._update(connected=False, link_losses=self._state.link_losses + 1, **_UNKNOWN)

    def _request_streams(self, system: int, component: int) -> None:
        # ArduPilot streams at 1 Hz until a ground station asks for more (SRn_ parameters);
        # ask on every (re)connection, since a rebooted autopilot has forgotten
        if self.stream_rate_hz <= 0:
            return
        try:
            self._link.send("request_data_stream_send", system, component, mav.MAV_DATA_STREAM_ALL,
                            max(1, round(self.stream_rate_hz)), 1)
        except Exception as exc:  # noqa: BLE001 - a stream request is a courtesy, never fatal
            log.debug("stream request not sent: %s", exc)

    def accept(self, msg) -> bool:
        """Is `msg` from our autopilot (and not addressed to another ground station)?"""
        src = msg.get_srcSystem()
        sid = self._state.system_id
        if msg.get_type() == "HEARTBEAT":
            if msg.type == mav.MAV_TYPE_GCS or msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
                return False  # another ground station, a gimbal, ...
            return sid is None or src == sid
        if sid is None or src != sid:
            return False
        return getattr(msg, "target_system", 0) in (0, self._link.source_system)

    def handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            src = msg.get_srcSystem()
            if self._state.system_id is None:
                log.info("autopilot system id %d", src)
            if not self._state.connected:
                log.info("autopilot %s: link up", self._link.address)
                self._request_streams(src, msg.get_srcComponent())
            self._update(connected=True, system_id=src, mode=msg.custom_mode,
                         armed=bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED),
                         last_heartbeat=time.monotonic())
        elif kind == "GLOBAL_POSITION_INT":
            if msg.lat == 0 and msg.lon == 0:
                return  # ArduPilot's "no position yet"
            lat, lon = msg.lat / 1e7, msg.lon / 1e7
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                self._link.bad_messages += 1
                return
            changes = dict(lat=lat, lon=lon, alt=msg.relative_alt / 1000.0,
                           groundspeed=math.hypot(msg.vx, msg.vy) / 100.0, position_time=time.monotonic())
            if msg.hdg != 65535:
                changes["yaw_deg"] = compass_to_yaw_deg(msg.hdg / 100.0)
            if self.origin is not None:
                x, y = self.origin.from_geo((lat, lon))[0]
                changes.update(x=float(x), y=float(y))
            self._update(**changes)
        elif kind == "VFR_HUD":
            speed = float(msg.groundspeed)
            self._update(yaw_deg=compass_to_yaw_deg(float(msg.heading % 360)),
                         groundspeed=speed if math.isfinite(speed) else None)
        elif kind == "SYS_STATUS":
            self._update(battery_voltage=None if msg.voltage_battery == 65535 else msg.voltage_battery / 1000.0,
                         battery_remaining=None if msg.battery_remaining < 0 else int(msg.battery_remaining))
        elif kind == "MISSION_CURRENT":
            self._update(mission_current=int(msg.seq))
        elif kind == "MISSION_ITEM_REACHED":
            log.info("mission item %d reached", msg.seq)
            self._update(mission_reached=int(msg.seq), reached_count=self._state.reached_count + 1)
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            text = text.rstrip("\x00")
            log.info("autopilot says: %s", text)
            with self._cond:
                self._text_time = time.monotonic()
            self._update(status_text=text)
