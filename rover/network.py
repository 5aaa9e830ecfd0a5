"""The rover's part in the live line-of-sight network: what it hears, what it sees, and the
distributed validity check (dissertation §3.5.2, Algorithm 4).

Problem: a rover must know, continuously, which vehicles and units of the roster it has in
line of sight, tell its neighbours, and take part in the rounds that decide whether the
fleet's network is communication-valid.

`LiveNetwork` wires the pure pieces to the daemon's transport:

- it keeps the fleet's picture: the latest authenticated `VehicleState` of every vehicle
  and `UnitBeacon` of every unit of the roster, with the time each was heard (frames signed
  with the fleet key; forged, replayed or stale ones are counted as drops and ignored; a
  beacon without a fix is no position);
- every `sensing.period_s` it works out what this rover sees: units by its camera when one
  is configured (`rover.detect`: ArUco markers by solvePnP, HSV colour as the fallback; a
  thread reads and analyses frames at `sensing.camera_fps`), otherwise from geometry
  (`rover.sensing.seen_from_geometry`: line of sight in the world within `sensing.range_m`
  from the announced positions); vehicles from geometry;
- it feeds the seen sets to a `comms.validity.ValidityService` (which initiates rounds
  periodically and when the sets change) and exposes them for the rover's published state.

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
from dataclasses import dataclass

from comms.auth import Signer, Verifier
from comms.codec import Rejection
from comms.messages import UnitBeacon, VehicleState
from comms.protocol import ProtocolParams, Roster, ValidityNode
from comms.transport import Closeable, FleetKeys, Transport
from comms.validity import ValidityService
from planning.world import World
from rover.config import RoverConfig
from rover.drops import Drops
from rover.sensing import SeenSets, Sighting, seen_from_geometry

log = logging.getLogger(__name__)

__all__ = ["FleetPicture", "LiveNetwork"]


@dataclass
class FleetPicture:
    """The latest position of every roster member as heard (monotonic times), the vehicles'
    yaws, and when each unit was first heard."""

    vehicles: dict[int, Sighting]
    units: dict[int, Sighting]
    yaw_deg: dict[int, float]
    #: when each unit's position was first heard
    first_heard: dict[int, float]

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
        self.units[beacon.unit_id] = Sighting(beacon.x, beacon.y, now)
        self.first_heard.setdefault(beacon.unit_id, now)


class _Camera:
    """Frames → units seen, in a thread of its own (detection must not hold up the loop)."""

    def __init__(self, config: RoverConfig, roster: Roster) -> None:
        from rover.detect import CameraModel, CameraSightings, Detector, DetectorConfig, FrameSource

        s = config.sensing
        camera = CameraModel.from_yaml(s.camera_file) if s.camera_file else CameraModel.default()
        self.detector = Detector(camera, DetectorConfig(marker_size_m=s.marker_size_m))
        self.source = FrameSource(s.camera, camera.width, camera.height)
        self.sightings = CameraSightings(hold_s=max(1.0, 2.5 / s.camera_fps))
        self.period = 1.0 / s.camera_fps
        self.range_m = s.camera_range_m
        self.units = set(roster.units)
        self.analysed = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="detector", daemon=True)

    def start(self) -> None:
        self.source.__enter__()
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.source.__exit__(None, None, None)

    @property
    def delivering(self) -> bool:
        latest = self.source.latest()
        return latest is not None and time.monotonic() - latest[1] < 3 * self.period + 1.0

    def seen_units(self, now: float) -> tuple[int, ...]:
        with self._lock:
            return self.sightings.seen_units(now)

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
            self.analysed += 1
            with self._lock:
                self.sightings.update(ok, time.monotonic())


class LiveNetwork:
    """One rover's sensing and validity protocol over the daemon's transport (see the module docstring).

    `position()` gives the rover's own (x, y) or None; `seen` is the newest `SeenSets`.
    """

    def __init__(self, config: RoverConfig, world: World, transport: Transport,
                 position: Callable[[], tuple[float, float] | None], drops: Drops) -> None:
        if config.roster is None:
            raise ValueError("the live network needs a roster")
        self.config, self.world, self.transport = config, world, transport
        self.me = config.vehicle_id
        self.roster = config.roster
        self.keys = FleetKeys(config.fleet)
        self.position = position
        self.drops = drops
        self.picture = FleetPicture.empty()
        self.seen = SeenSets((), ())
        window = int(config.window_s * 1000)
        self._states = Verifier(config.fleet_key, window_ms=window)
        self._beacons = Verifier(config.fleet_key, window_ms=window)
        v = config.validity
        node = ValidityNode(self.me, self.roster, ProtocolParams(budget_ms=v.budget_ms, retry_ms=v.retry_ms))
        self.service = ValidityService(node, transport, self.keys, Signer(config.fleet_key, self.me),
                                       Verifier(config.fleet_key, window_ms=window),
                                       period_s=v.period_s, min_gap_s=v.min_gap_s)
        self.camera = _Camera(config, self.roster) if config.sensing.camera else None
        self._subs: list[Closeable] = []

    # ------------------------------------------------------------------ wiring
    def start(self) -> list[asyncio.Task]:
        """Subscribe and start the protocol (in the loop that owns the transport)."""
        self._subs = [self.transport.subscribe(self.keys.state(), self._on_state),
                      self.transport.subscribe(self.keys.beacon(), self._on_beacon)]
        if self.camera is not None:
            self.camera.start()
        return [asyncio.create_task(self.service.run(), name="validity")]

    def close(self) -> None:
        for sub in self._subs:
            sub.close()
        self._subs = []
        if self.camera is not None:
            self.camera.close()

    # ------------------------------------------------------------------ what is heard
    def _on_state(self, key: str, payload: bytes) -> None:
        msg = self._authentic(self._states, payload, VehicleState, "state")
        if msg is not None and msg.vehicle_id != self.me and msg.vehicle_id in self.roster.vehicles:
            self.picture.heard_state(msg, time.monotonic())

    def _on_beacon(self, key: str, payload: bytes) -> None:
        msg = self._authentic(self._beacons, payload, UnitBeacon, "beacon")
        if msg is not None and msg.unit_id in self.roster.units and math.isfinite(msg.x) and math.isfinite(msg.y):
            self.picture.heard_beacon(msg, time.monotonic())

    def _authentic(self, verifier: Verifier, payload: bytes, kind: type, stream: str):
        """The message of `kind` in `payload` if it authenticates and speaks for its sender, else
        None (the drop counted by reason)."""
        frame = verifier.decode(payload)
        if isinstance(frame, Rejection):
            self.drops.count(f"{stream}: {frame.reason.value}", frame.detail)
            return None
        msg = frame.message
        speaker = getattr(msg, "vehicle_id" if kind is VehicleState else "unit_id", None)
        if not isinstance(msg, kind) or speaker != frame.sender:  # a member speaks only for itself
            self.drops.count(f"{stream}: not the sender's own", type(msg).__name__)
            return None
        return msg

    # ------------------------------------------------------------------ what is seen
    def sense(self, now: float) -> SeenSets:
        """Work out what this rover sees now and tell the protocol (a periodic task)."""
        s = self.config.sensing
        camera = self.camera.seen_units(now) if self.camera is not None else ()
        units = {} if self.camera is not None else self.picture.units
        self.seen = seen_from_geometry(self.world, self.position(), self.picture.vehicles, units, now,
                                       max_age_s=s.max_age_s, range_m=s.range_m, camera_units=camera)
        self.service.observe(self.seen.vehicles, self.seen.units)
        return self.seen

    @property
    def camera_up(self) -> bool:
        return self.camera is not None and self.camera.delivering
