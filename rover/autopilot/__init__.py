"""The autopilot link: ArduPilot Rover over MAVLink 2, one service per job behind one facade.

Like MAVSDK's plugin-per-service, an `Autopilot` is a small facade over five services that
share one MAVLink session:

- `link` (`rover.autopilot.link.MavLink`): the serial/TCP/UDP pipe, the reader thread and
  reconnection, the ground-station HEARTBEAT (the autopilot's GCS failsafe watches it),
  optional MAVLink 2 signing, cancellable sends (`Ticket`);
- `telemetry` (`rover.autopilot.telemetry.TelemetryService`): the frozen `Telemetry`
  snapshot with the age of each part, unknown when the link goes; ``ap.telemetry()`` is an
  async stream of snapshots;
- `commands` (`rover.autopilot.commands.Commands`): COMMAND_LONG with its ack, modes,
  arming, GUIDED targets;
- `missions` (`rover.autopilot.missions.Missions`): missions and polygon geofences over the
  mission protocol;
- `params` (`rover.autopilot.params.Params`): the parameter protocol.

A facade method that only passes a call on is a `Forward` of the service's own method
(`rover.autopilot.forward`: its signature, docstring and static types, declared once); the
facade writes out only what it adds: the local frame (`goto_xy`, `upload_mission_xy`,
`upload_fence_world`), the mode shortcuts, and the mission type of `download_*`/`clear_mission`.

Addresses: ``/dev/...`` (serial, with `baud`), ``tcp:HOST:PORT`` (ArduPilot SITL,
`sightlink-sim vehicle`), ``udpin:HOST:PORT`` / ``udp:HOST:PORT`` (listen; replies go to the
last sender), ``udpout:HOST:PORT``.

Usage
-----
::

    from rover.autopilot import Autopilot
    from comms.messages import Mode

    with Autopilot("tcp:127.0.0.1:5760", origin=world.origin) as ap:
        ap.wait_connected(timeout=10)       # first HEARTBEAT from the autopilot
        ap.wait_position(timeout=60)        # first GLOBAL_POSITION_INT with a fix
        radius = ap.params.get("WP_RADIUS") # the autopilot's own arrival radius
        ap.set_mode(Mode.GUIDED)            # DO_SET_MODE, ack, then HEARTBEAT shows it
        ap.arm(retry_for=60)                # ardurover refuses until its EKF uses GPS
        ap.goto_xy(30.0, 5.0)               # SET_POSITION_TARGET_GLOBAL_INT (GUIDED)
        ap.wait(lambda s: s.reached_count > 0, timeout=60)   # MISSION_ITEM_REACHED
        n = ap.upload_mission_xy([(20, 0), (20, 20)])   # mission seq 1..n; seq 0 is home
        ap.start_mission()                  # AUTO
        ap.upload_fence_world(world)        # boundary inclusion, obstacles exclusion
        ap.hold()

Every method is thread-safe; commands and transfers are serialised. From asyncio, call the
blocking ones in a thread (``await asyncio.to_thread(ap.hold)``) and read telemetry as a
stream (``async for s in ap.telemetry():``) or ``await ap.wait_async(pred, timeout)``.

Errors: `AutopilotError` and its subclasses `AutopilotTimeout` (no answer in time),
`CommandRejected(command, result, text)`, `MissionUploadFailed(reason, seq)`, `LinkDown` (no
link to send on), `Cancelled` (a cancelled ticket's command, not sent). Bad arguments
(non-finite coordinates, no origin for a local-frame call, a malformed address) raise
`planning.errors.SightlinkError`.

Link loss: no HEARTBEAT for `link_timeout` seconds sets ``state.connected`` False, counts
``state.link_losses`` and makes everything the autopilot reported unknown; a TCP or serial
link is then reopened every `reconnect_delay` seconds (``state.reconnects`` counts
openings). A UDP socket stays open: heartbeats simply resume.

MAVLink 2 is used regardless of the ``MAVLINK20`` environment variable: this package takes
the v2.0 ``ardupilotmega`` dialect directly (never ``pymavlink.mavutil``, whose TCP class
prints to stdout and spins on a closed socket).
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Sequence

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from comms.messages import Mode
from planning.errors import SightlinkError
from planning.world import Origin
from rover.autopilot.commands import FORCE_ARM_MAGIC, TYPE_MASK_POSITION_ONLY, Commands, finite
from rover.autopilot.errors import (
    AutopilotError, AutopilotTimeout, Cancelled, CommandRejected, LinkDown, MissionUploadFailed,
)
from rover.autopilot.forward import Forward
from rover.autopilot.link import MavLink, Ticket, parse_address
from rover.autopilot.missions import MissionItem, Missions, fence_items
from rover.autopilot.params import Params
from rover.autopilot.telemetry import Telemetry, TelemetryService, compass_to_yaw_deg, mode_name


class Autopilot:
    """ArduPilot Rover over MAVLink 2; see the package docstring.

    Parameters
    ----------
    address : str
        ``/dev/...`` (serial, with `baud`), ``tcp:H:P``, ``udpin:H:P``/``udp:H:P``, ``udpout:H:P``.
    origin : planning.world.Origin, optional
        The world's origin (anything with lat, lon[, alt] is converted to one); anchors the
        local frame of `Telemetry.x/y`, `goto_xy`, `upload_mission_xy`, `upload_fence_world`.
    link_timeout : float
        Seconds without a HEARTBEAT after which the link counts as lost.
    command_timeout, command_retries : float, int
        Wait per COMMAND_LONG attempt, and how many times it is re-sent without an ack.
    source_system : int
        Our MAVLink system id: the autopilot's GCS failsafe follows heartbeats from
        MAV_GCS_SYSID (SYSID_MYGCS before ArduPilot 4.7), 255 by default.
    signing_key : bytes, optional
        32-byte MAVLink 2 signing key: sign what we send, drop unsigned frames.
    stream_rate_hz : float
        Telemetry rate asked for on every new link (REQUEST_DATA_STREAM); 0 asks nothing.
    """

    def __init__(self, address: str, *, baud: int = 57600, origin=None,
                 link_timeout: float = 3.0, command_timeout: float = 1.0,
                 command_retries: int = 3, reconnect_delay: float = 0.5,
                 heartbeat_interval: float = 1.0,
                 source_system: int = 255, source_component: int = mav.MAV_COMP_ID_MISSIONPLANNER,
                 target_system: int | None = None, target_component: int = 1,
                 signing_key: bytes | None = None, stream_rate_hz: float = 10.0):
        if origin is not None and not isinstance(origin, Origin):
            origin = Origin(float(origin.lat), float(origin.lon), float(getattr(origin, "alt", 0.0)))
        self.address = address
        self.origin: Origin | None = origin
        lock = threading.RLock()  # one command or transfer at a time
        self.link = MavLink(address, baud=baud, reconnect_delay=reconnect_delay,
                            heartbeat_interval=heartbeat_interval, source_system=source_system,
                            source_component=source_component, signing_key=signing_key)
        self.telemetry = TelemetryService(self.link, origin=origin, link_timeout=link_timeout,
                                          target_system=target_system, stream_rate_hz=stream_rate_hz)
        self.commands = Commands(self.link, self.telemetry, lock, origin=origin,
                                 command_timeout=command_timeout, command_retries=command_retries,
                                 target_component=target_component)
        self.missions = Missions(self.link, self.telemetry, self.commands, lock)
        self.params = Params(self.link, self.commands, lock, timeout=command_timeout,
                             retries=command_retries)

    # ---------------------------------------------------------------- lifecycle
    def open(self) -> "Autopilot":
        """Start the reader thread; it opens the link (and reopens it after a loss)."""
        self.link.open()
        return self

    def close(self) -> None:
        """Stop the reader thread and close the link. Safe to call twice."""
        self.link.close()

    def __enter__(self) -> "Autopilot":
        return self.open()

    def __exit__(self, *exc_info) -> None:
        self.close()

    # ---------------------------------------------------------------- telemetry
    @property
    def state(self) -> Telemetry:
        """The latest snapshot (never blocks)."""
        return self.telemetry.state

    @property
    def link_timeout(self) -> float:
        return self.telemetry.link_timeout

    @property
    def bad_messages(self) -> int:
        return self.link.bad_messages

    add_listener = Forward("telemetry", TelemetryService.add_listener)
    wait = Forward("telemetry", TelemetryService.wait)
    wait_async = Forward("telemetry", TelemetryService.wait_async)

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
        finite((x, y), "local point")
        lat, lon = self._need_origin().to_geo((x, y))[0]
        return float(lat), float(lon)

    def _need_origin(self) -> Origin:
        if self.origin is None:
            raise SightlinkError("the world has no origin: local coordinates cannot be mapped "
                                 "to latitude/longitude")
        return self.origin

    # ---------------------------------------------------------------- commands
    ticket = Forward("link", MavLink.ticket)
    command_long = Forward("commands", Commands.command_long)
    set_mode = Forward("commands", Commands.set_mode)
    arm = Forward("commands", Commands.arm)
    disarm = Forward("commands", Commands.disarm)
    goto = Forward("commands", Commands.goto)

    def hold(self) -> None:
        self.set_mode(Mode.HOLD)

    def rtl(self) -> None:
        self.set_mode(Mode.RTL)

    def guided(self, *, ticket: Ticket | None = None) -> None:
        self.set_mode(Mode.GUIDED, ticket=ticket)

    def goto_xy(self, x: float, y: float, *, ticket: Ticket | None = None) -> None:
        """`goto` a point of the local frame."""
        self.goto(*self.to_latlon(x, y), ticket=ticket)

    # ---------------------------------------------------------------- missions and fences
    upload_mission = Forward("missions", Missions.upload_mission)
    start_mission = Forward("missions", Missions.start)

    def upload_mission_xy(self, points: Iterable[Sequence[float]], **kwargs) -> int:
        """`upload_mission` for points of the local frame."""
        return self.upload_mission([self.to_latlon(float(p[0]), float(p[1])) for p in points], **kwargs)

    def download_mission(self, **kwargs) -> list[MissionItem]:
        return self.missions.download(mav.MAV_MISSION_TYPE_MISSION, **kwargs)

    def download_fence(self, **kwargs) -> list[MissionItem]:
        return self.missions.download(mav.MAV_MISSION_TYPE_FENCE, **kwargs)

    def clear_mission(self, *, timeout: float | None = None) -> None:
        self.missions.clear(mav.MAV_MISSION_TYPE_MISSION, timeout=timeout)

    def upload_fence_world(self, world, **kwargs) -> int:
        """The world as a geofence: its boundary the inclusion polygon, each obstacle an
        exclusion polygon (vertices through the origin)."""
        def ring(poly) -> np.ndarray:
            xy = np.asarray(poly.exterior.coords, dtype=float)[:-1]
            return self._need_origin().to_geo(xy)
        return self.missions.upload_fence(ring(world.boundary), [ring(o) for o in world.obstacles], **kwargs)


__all__ = [
    "Autopilot", "Telemetry", "MissionItem", "Mode", "FORCE_ARM_MAGIC", "TYPE_MASK_POSITION_ONLY",
    "AutopilotError", "AutopilotTimeout", "CommandRejected", "MissionUploadFailed", "LinkDown",
    "Cancelled", "Ticket", "parse_address", "mode_name", "compass_to_yaw_deg", "fence_items",
]
