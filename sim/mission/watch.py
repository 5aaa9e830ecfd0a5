"""What a mission watches: every publication of the fleet, decoded, verified and stamped.

`Monitor.on_sample` takes one publication (Zenoh sample or radio frame) and files it in
`Records` with the mission's simulated time; it never raises (a bad frame is counted in
`rejected`). O(1) per publication.

A signed frame is filed at the instant its member *published* it — the frame's stamp, on the
fleet clock that every member and the mission share — not when the watcher heard it: the
mission judges what the fleet said and when, and the watcher is one more busy process (on a
loaded machine, Zenoh samples measured reaching it 3.3 s late, every rover's at once, while
the rovers heard each other in time). The ground station's JSON decisions carry no frame
stamp and are filed when heard.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from sim.mission.spec import FLEET

log = logging.getLogger(__name__)


@dataclass
class Records:
    """Everything the mission saw, stamped with simulated seconds (negative: before the start): a
    signed frame when it was published, so a list is in the order heard, not always of its stamps."""

    states: list[tuple[float, object]] = field(default_factory=list)       # (t, VehicleState)
    beacons: list[tuple[float, object]] = field(default_factory=list)      # (t, UnitBeacon)
    reports: list[tuple[float, int, object]] = field(default_factory=list)  # (t, rover, ValidityReport)
    auction: list[tuple[float, int, object]] = field(default_factory=list)  # (t, rover, AuctionCall/Award)
    repairs: list[tuple[float, int, dict]] = field(default_factory=list)   # (t, rover, decision)
    progress: list[tuple[float, int, object]] = field(default_factory=list)  # (t, rover, OrderProgress)
    decisions: list[tuple[float, dict]] = field(default_factory=list)      # (t, ground-station decision)
    clocks: dict[int, list[tuple[float, float]]] = field(default_factory=dict)  # unit -> (monotonic, NMEA s)
    messages: dict[str, list[int]] = field(default_factory=dict)           # transport -> [count, bytes]
    rejected: int = 0

    def shift(self, seconds: float) -> None:
        """Add `seconds` to every stamp (the clock's origin moved)."""
        for name in ("states", "beacons", "reports", "auction", "repairs", "progress", "decisions"):
            rows = getattr(self, name)
            rows[:] = [(t + seconds, *rest) for t, *rest in rows]


class Monitor:
    """Decodes and records what the fleet publishes (see `Records`)."""

    def __init__(self, roster, roster_vehicles: Sequence[int], clock: Callable[[], float],
                 stamp: Callable[[], int] | None = None) -> None:
        from comms.auth import Verifier
        from comms.transport import FleetKeys

        self.keys = FleetKeys(FLEET)
        self.roster = roster  # every member signs as itself (comms.auth)
        stamps = {"clock": stamp} if stamp is not None else {}  # the fleet's clock: frames carry its stamps
        self.verifier = Verifier(roster, **stamps)
        self.order_verifier = Verifier(roster, **stamps)
        self.clock = clock
        self.stamp = stamp
        self.records = Records()

    def published(self, heard: float, stamp_ms: int) -> float:
        """The mission time at which a frame stamped `stamp_ms` was published, heard at `heard`
        (no earlier than the verifier's window allows; never after it was heard)."""
        if self.stamp is None:
            return heard
        return heard - max(0.0, (self.stamp() - stamp_ms) / 1000)

    def count(self, transport: str, size: int) -> None:
        c = self.records.messages.setdefault(transport, [0, 0])
        c[0] += 1
        c[1] += size

    def on_sample(self, key: str, data: bytes) -> None:
        """One publication on the fleet's keys (never raises)."""
        try:
            self._on_sample(key, bytes(data))
        except Exception:  # noqa: BLE001 - a bad frame must not end the mission's watch
            log.debug("sample on %s not understood", key, exc_info=True)
            self.records.rejected += 1

    def _on_sample(self, key: str, data: bytes) -> None:
        from comms.codec import Rejection
        from comms.messages import AuctionAward, AuctionCall, OrderProgress, UnitBeacon, ValidityReport, VehicleState
        from comms.auth import Role
        from comms.station import StationError, open_json

        t = self.clock()
        parts = key.split("/")
        leaf = parts[-1] if parts else ""
        rec = self.records
        if leaf in ("repair", "decisions"):
            try:
                value, _ = open_json(self.roster, data, role=Role.ROVER if leaf == "repair" else Role.GROUND_STATION)
            except StationError:
                rec.rejected += 1
                return
            if leaf == "repair" and isinstance(value, dict):
                rec.repairs.append((t, _int(parts[-2]), value))
            elif isinstance(value, dict):
                rec.decisions.append((t, value))
            return
        frame = (self.order_verifier if leaf == "progress" else self.verifier).decode(data)
        if isinstance(frame, Rejection):
            rec.rejected += 1
            return
        m = frame.message
        t = self.published(t, frame.timestamp_ms)
        if isinstance(m, VehicleState):
            rec.states.append((t, m))
        elif isinstance(m, UnitBeacon):
            rec.beacons.append((t, m))
        elif isinstance(m, ValidityReport):
            rec.reports.append((t, frame.sender, m))
        elif isinstance(m, (AuctionCall, AuctionAward)):
            rec.auction.append((t, frame.sender, m))
        elif isinstance(m, OrderProgress):
            rec.progress.append((t, frame.sender, m))


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        return -1
