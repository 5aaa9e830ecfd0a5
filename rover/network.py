"""The rover's part in the live line-of-sight network: what it hears, what it sees, and the
distributed validity check (dissertation §3.5.2, Algorithm 4).

Problem: a rover must know, continuously, which vehicles and units of the roster it has in
line of sight, tell its neighbours, and take part in the rounds that decide whether the
fleet's network is communication-valid.

`LiveNetwork` wires the pure pieces to the daemon's transport:

- it keeps the fleet's picture: the latest authenticated `VehicleState` of every vehicle
  and `UnitBeacon` of every unit of the roster, with the fleet time each was heard (`comms.clock`; each frame
  signed by its own member, a vehicle's state by that vehicle and a unit's beacon by that
  unit, with positions inside the world; forged, replayed, stale or out-of-range ones are
  counted as drops and ignored; a beacon without a fix is no position);
- every `sensing.period_s` it works out what this rover sees: units by its camera rig where
  the rig looks (`rover.detect`: ArUco markers by solvePnP, HSV colour as the fallback; a
  thread per camera reads and analyses frames at `sensing.camera_fps`), from geometry
  everywhere else (`rover.sensing.seen_from_geometry`: line of sight in the world within
  `sensing.range_m` from the announced positions); vehicles from geometry;
- where a camera measures a unit's range and bearing, a beacon farther than
  `recovery.beacon_tolerance_m` from it is flagged (counted in the drops, logged) and the
  unit marked disputed in the picture for a while: recovery does not act on it (a unit
  that lies about its position cannot send rovers after it where a camera sees it);
- it feeds the seen sets to a `comms.validity.ValidityService` (which initiates rounds
  periodically and when the sets change) and exposes them for the rover's published state;
- on a radio it passes on the units' beacons (`relay`), so the rovers that do not see a unit
  still know where it was (the same key carries the auction frames that local recovery
  passes on).

The same picture gives local recovery (`rover.recovery`) the fleet's positions.
Complexity: O(1) per frame heard; one vectorised line-of-sight call, O((n + m) · E), per
sensing period.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field


from comms.auth import Extent, Signer
from comms.codec import TYPE_CODES, Frame, Rejection, peek_header
from comms.messages import UnitBeacon, VehicleState
from comms.protocol import ProtocolParams, Roster, ValidityNode
from comms.multi_transport import Deduplicator, identity, part
from comms.transport import Closeable, FleetKeys, Transport, TransportError
from comms.xbee_transport import XBeeTransport
from comms.validity import ValidityService
from planning.anticipate import walk
from planning.world import World
from rover.config import RoverConfig
from rover.drops import Drops
from rover.sensing import Rig, SeenSets, Sighting, seen_from_geometry, sighted_at

log = logging.getLogger(__name__)

__all__ = ["FleetPicture", "LiveNetwork"]

#: beacons this far apart (seconds) give a unit's velocity
VELOCITY_BASE_S = 1.0


@dataclass
class FleetPicture:
    """The latest position of every roster member as heard (fleet times), the vehicles'
    yaws, and when each unit was first heard."""

    vehicles: dict[int, Sighting]
    units: dict[int, Sighting]
    yaw_deg: dict[int, float]
    #: when each unit's position was first heard
    first_heard: dict[int, float]
    #: each unit's velocity (m/s) from its last two beacons at least `VELOCITY_BASE_S` apart
    velocity: dict[int, tuple[float, float]] = field(default_factory=dict)
    #: units whose beacon disagrees with where a camera sees them, until when (monotonic)
    disputed_until: dict[int, float] = field(default_factory=dict)
    _base: dict[int, Sighting] = field(default_factory=dict)

    @classmethod
    def empty(cls) -> "FleetPicture":
        return cls({}, {}, {}, {})

    def heard_state(self, state: VehicleState, now: float) -> None:
        if state.x is None or state.y is None:
            self.vehicles.pop(state.vehicle_id, None)  # the vehicle says it does not know where it is
            return
        age = state.position_age_s or 0.0
        self.vehicles[state.vehicle_id] = Sighting(state.x, state.y, now - age)
        if state.yaw_deg is not None:
            self.yaw_deg[state.vehicle_id] = state.yaw_deg

    def heard_beacon(self, beacon: UnitBeacon, now: float) -> None:
        if beacon.fix == 0:
            return  # no fix: the last known position ages out by itself
        u = beacon.unit_id
        self.units[u] = Sighting(beacon.x, beacon.y, now)
        self.first_heard.setdefault(u, now)
        base = self._base.get(u)
        if base is None or now - base.heard_s > 4 * VELOCITY_BASE_S:
            self._base[u] = self.units[u]  # too long without a beacon: start again
        elif now - base.heard_s >= VELOCITY_BASE_S:
            dt = now - base.heard_s
            self.velocity[u] = ((beacon.x - base.x) / dt, (beacon.y - base.y) / dt)
            self._base[u] = self.units[u]

    def unit_estimate(self, unit: int, now: float, max_age_s: float, world: World,
                      horizon_s: float = 30.0) -> tuple[float, float]:
        """Where `unit` probably is: its last position while it is heard; once it has not been
        heard for `max_age_s`, dead-reckoned along its last velocity for the time since (at
        most `horizon_s`), stopped where the walk would leave free space. A unit that strays
        out of a line-of-sight radio's reach is last heard just where it was still in sight;
        the estimate keeps the repair from aiming at that spot."""
        s = self.units[unit]
        age = now - s.heard_s
        v = self.velocity.get(unit)
        if age <= max_age_s or v is None:
            return (s.x, s.y)
        return tuple(map(float, walk(world, (s.x, s.y), v, [min(age, horizon_s)])[0]))


class _Camera:
    """One camera of the rig: frames → units seen, in a thread of its own (detection must not
    hold up the loop)."""

    def __init__(self, config: RoverConfig, roster: Roster, mount) -> None:
        from rover.detect import CameraModel, CameraSightings, Detector, DetectorConfig, FrameSource

        s = config.sensing
        camera = CameraModel.from_yaml(mount.file) if mount.file else CameraModel.default()
        self.mount = mount
        self.hfov_deg = camera.hfov_deg
        self.detector = Detector(camera, DetectorConfig(marker_size_m=s.marker_size_m))
        self.source = FrameSource(mount.source, camera.width, camera.height)
        self.clock = config.clock
        # frames come `camera_fps` times a wall second; a sighting is held for 2.5 frames (fleet seconds)
        self.sightings = CameraSightings(hold_s=max(1.0, 2.5 * self.clock.rate / s.camera_fps))
        self.period = 1.0 / s.camera_fps
        self.range_m = s.camera_range_m if s.camera_range_m is not None else camera.marker_range_m(s.marker_size_m)
        self.units = set(roster.units)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="detector", daemon=True)

    def start(self) -> None:
        self.source.__enter__()
        self._thread.start()

    def stop(self) -> None:
        """Ask the detector and the frame reader to stop (`close` waits for them)."""
        self._stop.set()
        self.source.stop()

    def close(self, until: float | None = None) -> None:
        """Stop and wait for the threads, at most until the monotonic time `until` (default 5 s)."""
        self.stop()
        until = time.monotonic() + 5.0 if until is None else until
        self._thread.join(timeout=max(0.0, until - time.monotonic()))
        self.source.join(until - time.monotonic())

    @property
    def delivering(self) -> bool:
        latest = self.source.latest()
        return latest is not None and time.monotonic() - latest[1] < 3 * self.period + 1.0

    def seen_units(self, now: float) -> tuple[int, ...]:
        with self._lock:
            return self.sightings.seen_units(now)

    def current(self, now: float) -> dict:
        with self._lock:
            return self.sightings.current(now)

    def _run(self) -> None:
        last = -1.0
        while not self._stop.wait(self.period):
            latest = self.source.latest()
            if latest is None or latest[1] == last:
                continue
            frame, last = latest
            try:
                found = self.detector.detect(frame)
            except Exception:  # noqa: BLE001 - a bad frame must not end detection
                log.exception("detection failed on a frame")
                continue
            ok = [d for d in found if d.unit in self.units and (d.range_m is None or d.range_m <= self.range_m)]
            with self._lock:
                self.sightings.update(ok, self.clock.now())


class LiveNetwork:
    """One rover's sensing and validity protocol over the daemon's transport (see the module docstring).

    `position()` gives the rover's own (x, y) or None; `seen` is the newest `SeenSets`.
    """

    def __init__(self, config: RoverConfig, world: World, transport: Transport,
                 position: Callable[[], tuple[float, float] | None], drops: Drops,
                 signer: Signer | None = None,
                 pose: Callable[[], tuple[float, float, float] | None] | None = None) -> None:
        if config.roster is None:
            raise ValueError("the live network needs a roster")
        self.config, self.world, self.transport = config, world, transport
        self.me = config.vehicle_id
        self.roster = config.roster
        self.keys = FleetKeys(config.fleet)
        self.position = position
        #: (x, y, yaw radians) for where the cameras look; None: geometry answers everywhere
        self.pose = pose
        self.drops = drops
        self.picture = FleetPicture.empty()
        #: hears every other vehicle's authentic state after the picture (local recovery)
        self.on_state: Callable[[VehicleState, float], None] | None = None
        self.seen = SeenSets((), ())
        self.clock = clock = config.clock
        # one verifier per stream (a frame heard on two keys is no replay), one drop counter
        check = dict(window_ms=int(config.window_s * 1000), skew_ms=int(config.skew_s * 1000),
                     extent=Extent.of(world), drops=drops, clock=clock.stamp_ms)
        self._states = config.credentials.verifier(stream="state", **check)
        self._beacons = config.credentials.verifier(stream="beacon", **check)
        v = config.validity
        node = ValidityNode(self.me, self.roster, ProtocolParams(budget_ms=v.budget_ms, retry_ms=v.retry_ms))
        self.service = ValidityService(node, transport, self.keys, signer or config.credentials.signer(clock.stamp_ms),
                                       config.credentials.verifier(stream="validity", **check),
                                       period_s=v.period_s, min_gap_s=v.min_gap_s, clock=clock,
                                       valid_within_s=v.valid_within_s)
        self.cameras = [_Camera(config, self.roster, mount) for mount in config.sensing.cameras]
        self.rig = Rig(tuple(c.mount.yaw_deg for c in self.cameras), tuple(c.hfov_deg for c in self.cameras),
                       tuple(c.range_m for c in self.cameras)) if self.cameras else None
        #: beacons a camera contradicted (`recovery.beacon_tolerance_m`), counted per unit
        self.disputes: dict[int, int] = {}
        #: unit sightings by the sensor that gave them, over the daemon's life (which sensor saw what)
        self.sightings = {"camera": 0, "geometry": 0}
        self._subs: list[Closeable] = []
        # beacons heard first hand, passed on over the radio (see `relay`)
        self._radio = part(transport, XBeeTransport)
        self._heard: dict[int, tuple[float, bytes]] = {}
        self._relayed: dict[int, tuple[float, bytes]] = {}
        self._copies = Deduplicator(capacity=1024, ttl_s=max(10.0, 2 * config.sensing.max_age_s))
        self.relay_period_s = max(1.0, config.sensing.max_age_s / 2)

    # ------------------------------------------------------------------ wiring
    def start(self) -> list[asyncio.Task]:
        """Subscribe and start the protocol (in the loop that owns the transport)."""
        self._subs = [self._states.subscribe(self.transport, self.keys.state(), self._on_state, VehicleState),
                      self.transport.subscribe(self.keys.beacon(), self._on_beacon),
                      self.transport.subscribe(self.keys.relay(), self._on_relayed)]
        for camera in self.cameras:
            camera.start()
        return [asyncio.create_task(self.service.run(), name="validity")]

    def close(self) -> None:
        for sub in self._subs:
            sub.close()
        self._subs = []
        for camera in self.cameras:  # all asked at once, and waited for 3 s in all
            camera.stop()
        until = time.monotonic() + 3.0
        for camera in self.cameras:
            camera.close(until)
        if self.cameras:
            log.info("unit sightings: %d by the cameras, %d by geometry on beacons; beacons disputed: %s",
                     self.sightings["camera"], self.sightings["geometry"], self.disputes or "none")

    # ------------------------------------------------------------------ what is heard
    def _on_state(self, frame: Frame, key: str) -> None:
        msg = frame.message  # checked: a rover's own state
        if msg.vehicle_id != self.me and msg.vehicle_id in self.roster.vehicles:
            now = self.clock.now()
            self.picture.heard_state(msg, now)
            if self.on_state is not None:
                self.on_state(msg, now)

    def _on_relayed(self, key: str, payload: bytes) -> None:
        """A frame another rover passes on: the beacons are this picture's (the auction frames
        local recovery's, `rover.recovery`)."""
        head = peek_header(payload)
        if not isinstance(head, Rejection) and head[1] == TYPE_CODES[UnitBeacon]:
            self._on_beacon(key, payload)

    def _on_beacon(self, key: str, payload: bytes) -> None:
        if not self._copies.first(identity("beacon", payload)):
            return  # a copy of a beacon already heard (first hand or passed on)
        # the payload is kept to pass on (`relay`) once it checks out
        self._beacons.deliver(key, payload, lambda frame, _: self._heard_beacon(frame, payload), UnitBeacon)

    def _heard_beacon(self, frame: Frame, payload: bytes) -> None:
        msg, stamp_ms = frame.message, frame.timestamp_ms  # checked: a unit's own beacon, in the world
        if msg.unit_id in self.roster.units:
            now = self.clock.now()
            # a passed-on beacon is as old as its own timestamp says, not as its arrival
            heard = now - min(max(0.0, self.clock.age_s(stamp_ms)), self.config.window_s)
            self.picture.heard_beacon(msg, heard)
            newest = self._heard.get(msg.unit_id)
            if msg.fix and (newest is None or heard > newest[0]):
                self._heard[msg.unit_id] = (heard, payload)

    async def relay(self, now: float) -> None:
        """Pass on, over the radio, the newest beacon of every unit (a periodic task).

        A line-of-sight radio carries a unit's beacon only to the rovers that see it, yet every
        rover needs its position (the auctioneer's picture, the bids). Each rover passes on the
        newest beacon it has of each unit, heard first hand or passed on to it, at most once
        per `relay_period_s` and never the same frame twice, while it is younger than
        `sensing.max_age_s` by its own timestamp: the beacons spread over the whole relay
        network, and no frame circulates for ever. The frame stays the unit's own, signed by
        it; receivers drop the copies they already have. Over Zenoh every beacon reaches
        everyone already: nothing is relayed."""
        if self._radio is None:
            return
        for unit, (heard, payload) in list(self._heard.items()):
            last = self._relayed.get(unit)
            if now - heard > self.config.sensing.max_age_s or last is not None and (
                    last[1] == payload or now - last[0] < self.relay_period_s):
                continue
            self._relayed[unit] = (now, payload)
            try:
                await self._radio.publish(self.keys.relay(self.me), payload)
            except TransportError as exc:
                log.debug("beacon of unit %d not relayed: %s", unit, exc)

    # ------------------------------------------------------------------ what is seen
    def sense(self, now: float) -> SeenSets:
        """Work out what this rover sees now and tell the protocol (a periodic task)."""
        s = self.config.sensing
        camera = sorted({u for c in self.cameras for u in c.seen_units(now)})
        pose = self.pose() if self.pose is not None and self.cameras else None
        self.seen = seen_from_geometry(self.world, self.position(), self.picture.vehicles, self.picture.units, now,
                                       max_age_s=s.max_age_s, range_m=s.range_m, camera_units=camera,
                                       rig=self.rig, yaw=None if pose is None else pose[2])
        if pose is not None:
            self._check_beacons(pose, now)
        self.sightings["camera"] += len(self.seen.by_camera)
        self.sightings["geometry"] += len(self.seen.units) - len(self.seen.by_camera)
        self.service.observe(self.seen.vehicles, self.seen.units)
        return self.seen

    def _check_beacons(self, pose: tuple[float, float, float], now: float) -> None:
        """Flag a unit whose fresh beacon lies farther than the tolerance from where a camera
        measured it (range and bearing): its recovery waits while the dispute lasts."""
        tol = self.config.recovery.beacon_tolerance_m
        hold = 3 * self.config.sensing.max_age_s
        for camera in self.cameras:
            for unit, sighting in camera.current(now).items():
                beacon = self.picture.units.get(unit)
                if sighting.range_m is None or beacon is None or now - beacon.heard_s > self.config.sensing.max_age_s:
                    continue
                seen_at = sighted_at(pose, camera.mount.yaw_deg, sighting.bearing_deg, sighting.range_m)
                off = math.dist(seen_at, (beacon.x, beacon.y))
                if off <= tol:
                    continue
                if self.picture.disputed_until.get(unit, -math.inf) <= now:
                    self.disputes[unit] = self.disputes.get(unit, 0) + 1
                    self.drops.count("beacon disputed by a camera", f"unit {unit}: {off:.1f} m from its detection")
                    log.warning("unit %d: beacon (%.1f, %.1f) is %.1f m from where camera %s sees it (%.1f, %.1f); "
                                "not acted on", unit, beacon.x, beacon.y, off, camera.mount.source, *seen_at)
                self.picture.disputed_until[unit] = now + hold

    @property
    def camera_up(self) -> bool:
        return bool(self.cameras) and all(c.delivering for c in self.cameras)
