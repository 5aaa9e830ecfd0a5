"""The mission protocol, client side: missions (AUTO) and polygon geofences.

Both travel the same way (MISSION_COUNT → MISSION_REQUEST_INT … → MISSION_ACK) and differ
by `mission_type`. A mission's item 0 is ArduPilot's home slot (the autopilot overwrites
it), so waypoint k becomes seq k+1. A fence (mission type FENCE) is a list of polygons,
each sent as its vertices with MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION or _EXCLUSION and
the vertex count in param1: the world's boundary is the inclusion polygon and every
obstacle an exclusion polygon, so the autopilot itself refuses to leave free space once
FENCE_ENABLE = 1 (FENCE_TYPE bit 2, FENCE_ACTION 2 = Hold on Rover).

Lost items are re-sent when the autopilot's next request does not come within
`item_timeout` (at most `item_retries` times in a row); the whole transfer must finish
within `timeout`. Complexity: O(items) messages.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable, Sequence

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from comms.messages import Mode
from planning.errors import SightlinkError
from rover.autopilot.commands import Commands, finite
from rover.autopilot.errors import AutopilotTimeout, MissionUploadFailed, enum_name
from rover.autopilot.link import MavLink, Ticket
from rover.autopilot.telemetry import TelemetryService

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class MissionItem:
    """One mission item as stored on the autopilot (degrees, metres).

    `param1` carries a fence polygon's vertex count; `mission_type` is MAV_MISSION_TYPE_*.
    """

    seq: int
    command: int
    frame: int
    lat: float
    lon: float
    alt: float
    param1: float = 0.0
    mission_type: int = 0


def fence_items(boundary: np.ndarray, obstacles: Sequence[np.ndarray]) -> list[MissionItem]:
    """Fence items for an inclusion polygon `boundary` and exclusion `obstacles`, each an
    (n, 2) array of (lat, lon) vertices without the closing repeat."""
    items: list[MissionItem] = []
    for ring, command in [(boundary, mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION)] + \
            [(o, mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION) for o in obstacles]:
        ring = np.asarray(ring, dtype=float).reshape(-1, 2)
        if len(ring) < 3:
            raise SightlinkError(f"a fence polygon needs at least 3 vertices, got {len(ring)}")
        for lat, lon in ring:
            items.append(MissionItem(len(items), command, mav.MAV_FRAME_GLOBAL, float(lat), float(lon), 0.0,
                                     float(len(ring)), mav.MAV_MISSION_TYPE_FENCE))
    return items


class Missions:
    """Upload, download and clear missions and fences; start a mission."""

    def __init__(self, link: MavLink, telemetry: TelemetryService, commands: Commands,
                 lock: threading.RLock) -> None:
        self._link = link
        self._telemetry = telemetry
        self._commands = commands
        self._lock = lock

    def upload_mission(self, waypoints: Iterable[Sequence[float]], *, alt: float = 0.0,
                       item_timeout: float = 0.5, item_retries: int = 8, timeout: float = 30.0,
                       ticket: Ticket | None = None) -> int:
        """Replace the mission with NAV_WAYPOINTs at `waypoints` ((lat, lon[, alt]) degrees).

        Returns the number of waypoints (= the last seq). Raises `MissionUploadFailed`.
        """
        points = [tuple(float(v) for v in p) for p in waypoints]
        if not points:
            raise SightlinkError("a mission needs at least one waypoint")
        for p in points:
            if len(p) not in (2, 3):
                raise SightlinkError(f"waypoint {p} is not (lat, lon) or (lat, lon, alt)")
            finite(p, "waypoint")
        snap = self._telemetry.state
        home = (snap.lat, snap.lon) if snap.has_position else points[0][:2]
        rows = [(home[0], home[1], 0.0)] + [(p[0], p[1], p[2] if len(p) == 3 else alt) for p in points]
        items = [MissionItem(k, mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, *row)
                 for k, row in enumerate(rows)]
        self.upload(items, mav.MAV_MISSION_TYPE_MISSION, item_timeout=item_timeout,
                    item_retries=item_retries, timeout=timeout, ticket=ticket)
        log.info("mission of %d waypoints uploaded", len(points))
        return len(points)

    def upload_fence(self, boundary: np.ndarray, obstacles: Sequence[np.ndarray], **kwargs) -> int:
        """Replace the fence with one inclusion and several exclusion polygons ((lat, lon)
        vertices); returns the number of fence items."""
        items = fence_items(boundary, obstacles)
        self.upload(items, mav.MAV_MISSION_TYPE_FENCE, **kwargs)
        log.info("fence of %d polygons (%d vertices) uploaded", 1 + len(obstacles), len(items))
        return len(items)

    def upload(self, items: Sequence[MissionItem], mission_type: int, *, item_timeout: float = 0.5,
               item_retries: int = 8, timeout: float = 30.0, ticket: Ticket | None = None) -> None:
        """The mission protocol for any item list of one `mission_type`."""
        tgt = self._commands.target_system()
        comp = self._commands.target_component

        def send_item(seq: int) -> None:
            it = items[seq]
            current = 0
            self._link.send("mission_item_int_send", tgt, comp, seq, it.frame, it.command, current, 1,
                            it.param1, 0.0, 0.0, 0.0, round(it.lat * 1e7), round(it.lon * 1e7),
                            float(it.alt), mission_type, ticket=ticket)

        def send_count() -> None:
            self._link.send("mission_count_send", tgt, comp, len(items), mission_type, ticket=ticket)

        types = {"MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"}
        with self._lock, self._link.subscribe(types) as inbox:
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
                        raise MissionUploadFailed(f"no answer after {item_retries} retries", last) from None
                    log.info("mission upload: re-sending %s", "count" if last is None else f"item {last}")
                    send_count() if last is None else send_item(last)
                    continue
                if getattr(msg, "mission_type", 0) != mission_type:
                    continue
                if msg.get_type() == "MISSION_ACK":
                    if msg.type == mav.MAV_MISSION_ACCEPTED:
                        if last == len(items) - 1:
                            return
                        continue  # a stale ack from an earlier transfer
                    if msg.type == mav.MAV_MISSION_INVALID_SEQUENCE:
                        continue  # a duplicate item we re-sent; the vehicle asks again
                    raise MissionUploadFailed(enum_name("MAV_MISSION_RESULT", msg.type), last)
                seq = msg.seq
                if not 0 <= seq < len(items):
                    raise MissionUploadFailed(f"autopilot asked for item {seq} of {len(items)}")
                silent = 0
                last = seq
                send_item(seq)

    def download(self, mission_type: int = mav.MAV_MISSION_TYPE_MISSION, *, item_timeout: float = 0.5,
                 item_retries: int = 8, timeout: float = 30.0) -> list[MissionItem]:
        """Read a mission (item 0 included) or fence back (MISSION_REQUEST_LIST / _INT)."""
        tgt = self._commands.target_system()
        comp = self._commands.target_component
        types = {"MISSION_COUNT", "MISSION_ITEM_INT"}
        with self._lock, self._link.subscribe(types) as inbox:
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
                        if getattr(msg, "mission_type", 0) == mission_type and accept(msg):
                            return msg
                    if time.monotonic() >= deadline:
                        break
                raise AutopilotTimeout(what, timeout)

            count = ask(lambda: self._link.send("mission_request_list_send", tgt, comp, mission_type),
                        lambda m: m.get_type() == "MISSION_COUNT", "MISSION_COUNT").count
            items = []
            for seq in range(count):
                m = ask(lambda: self._link.send("mission_request_int_send", tgt, comp, seq, mission_type),
                        lambda m: m.get_type() == "MISSION_ITEM_INT" and m.seq == seq,
                        f"MISSION_ITEM_INT {seq}")
                items.append(MissionItem(m.seq, m.command, m.frame, m.x / 1e7, m.y / 1e7, m.z,
                                         float(m.param1), mission_type))
            self._link.send("mission_ack_send", tgt, comp, mav.MAV_MISSION_ACCEPTED, mission_type)
            return items

    def clear(self, mission_type: int = mav.MAV_MISSION_TYPE_MISSION, *, timeout: float | None = None) -> None:
        """MISSION_CLEAR_ALL, waiting for its MISSION_ACK."""
        timeout = self._commands.command_timeout if timeout is None else timeout
        tgt = self._commands.target_system()
        with self._lock, self._link.subscribe({"MISSION_ACK"}) as inbox:
            for _ in range(self._commands.command_retries + 1):
                self._link.send("mission_clear_all_send", tgt, self._commands.target_component, mission_type)
                try:
                    ack = inbox.get(timeout=timeout)
                except queue.Empty:
                    continue
                if ack.type != mav.MAV_MISSION_ACCEPTED:
                    raise MissionUploadFailed(enum_name("MAV_MISSION_RESULT", ack.type))
                return
        raise AutopilotTimeout("MISSION_ACK for MISSION_CLEAR_ALL", timeout * (self._commands.command_retries + 1))

    def start(self, *, ticket: Ticket | None = None) -> None:
        """Run the uploaded mission: switch to AUTO (seq 1 first)."""
        self._commands.set_mode(Mode.AUTO, ticket=ticket)
