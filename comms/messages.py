"""Messages that flow between rovers, units and the ground station.

Plain frozen dataclasses, independent of how they travel: `comms.codec` packs them into
compact versioned frames, `comms.auth` signs those frames, and a `comms.transport.Transport`
carries them. Coordinates are the world's local metric frame (x east, y north, metres);
angles are ENU yaw in degrees (`yaw_deg`: counter-clockwise from east, in [0, 360);
docs/conventions.md); times are milliseconds since the Unix epoch, ages seconds.

Vehicle, unit and ground-station identities share one 16-bit id space (`sender` in a frame).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

#: the largest id a vehicle, unit or ground station may have (16 bits on the wire)
MAX_ID = 0xFFFF


class Mode(enum.IntEnum):
    """Autopilot mode: ArduPilot Rover's custom mode numbers (HEARTBEAT.custom_mode).

    The one mode enum of the product: the autopilot link, the daemon, the wire format and the
    simulator all use it (docs/conventions.md). UNKNOWN is a mode the link does not know, or
    no link at all.
    """

    MANUAL = 0
    ACRO = 1
    STEERING = 3
    HOLD = 4
    LOITER = 5
    FOLLOW = 6
    SIMPLE = 7
    DOCK = 8
    CIRCLE = 9
    AUTO = 10
    RTL = 11
    SMART_RTL = 12
    GUIDED = 15
    INITIALISING = 16
    UNKNOWN = 255

    @classmethod
    def from_number(cls, number: int | None) -> "Mode":
        """The mode with ArduPilot number `number`; UNKNOWN for None or a number not listed."""
        try:
            return cls(number)
        except ValueError:
            return cls.UNKNOWN

    @classmethod
    def from_name(cls, name: str | None) -> "Mode":
        """The mode called `name` (case-insensitive); UNKNOWN for anything else."""
        try:
            return cls[str(name).upper()]
        except KeyError:
            return cls.UNKNOWN


class Link(enum.IntFlag):
    """Health of a rover's links, as bits of `VehicleState.links`; a set bit means up."""

    NONE = 0
    AUTOPILOT = 1  # MAVLink heartbeats arriving
    ZENOH = 2  # at least one Zenoh peer or router connected
    XBEE = 4  # radio module open and answering
    GPS = 8  # position fix
    CAMERA = 16  # frames arriving


@dataclass(frozen=True)
class VehicleState:
    """What a rover tells everyone about itself, a few times a second.

    Honest about what it does not know: `x`, `y` (and `yaw_deg`) are None before the first
    fix and while the autopilot link is down, `mode` is UNKNOWN and `armed` None without a
    link. `position_age_s` is how old the position is and `heartbeat_age_s` how old mode and
    armed are (None: unknown; the wire saturates at 25.4 s). `battery_pct` is None when the
    autopilot does not know it; `voltage` likewise (volts).
    `seen_vehicles` / `seen_units` are the ids the rover currently has line of sight to.
    `autopilot_link_losses` counts autopilot links lost (and then sought again) since the daemon started
    (saturating at 255); `rejected` counts frames the rover dropped (forged, replayed,
    stale, malformed; saturating at 65535). `order_id` is the order being executed, 0 if none.
    """

    vehicle_id: int
    x: float | None
    y: float | None
    yaw_deg: float | None = None
    mode: Mode = Mode.UNKNOWN
    armed: bool | None = None
    position_age_s: float | None = None
    heartbeat_age_s: float | None = None
    battery_pct: int | None = None
    voltage: float | None = None
    links: Link = Link.NONE
    order_id: int = 0
    autopilot_link_losses: int = 0
    rejected: int = 0
    seen_vehicles: tuple[int, ...] = ()
    seen_units: tuple[int, ...] = ()


@dataclass(frozen=True)
class UnitBeacon:
    """A mobile unit's position report. `fix` is the GNSS fix quality (0 none, 1 GPS, 2 DGPS, 4 RTK...).

    With `fix` 0 the unit has no position: `x`, `y` are 0 and mean nothing. `accuracy_m` is
    the receiver's horizontal error estimate (metres, 95 %; None when unknown); `fix_mode` is
    the fix's dimension as gpsd and NMEA GSA give it (0 unknown, 1 none, 2 2-D, 3 3-D).
    """

    unit_id: int
    x: float
    y: float
    fix: int = 1
    accuracy_m: float | None = None
    fix_mode: int = 0


@dataclass(frozen=True)
class RelocationOrder:
    """Drive `vehicle_id` through `waypoints` in order; void after `expiry_ms`.

    On the wire an order travels as one or more `OrderPart`s (see `comms.codec.split_order`).
    """

    order_id: int
    vehicle_id: int
    waypoints: tuple[tuple[float, float], ...]
    expiry_ms: int


@dataclass(frozen=True)
class OrderPart:
    """Part `part` (0-based) of `parts` of a relocation order: a slice of its waypoints."""

    order_id: int
    vehicle_id: int
    expiry_ms: int
    part: int
    parts: int
    waypoints: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class OrderAck:
    """Receipt of an order. `complete` is True once every part has arrived and the path
    passed the rover's checks (it is sent before arming; what the autopilot then does is
    reported by OrderProgress); before that it acknowledges `parts_received` of `parts`."""

    order_id: int
    vehicle_id: int
    parts_received: int
    parts: int
    complete: bool


class ProgressStatus(enum.IntEnum):
    """Where an accepted order stands; every status but EN_ROUTE is final, and after every
    final status but ARRIVED the rover has put the vehicle in HOLD."""

    EN_ROUTE = 0
    ARRIVED = 1
    ABORTED = 2  # replaced by a newer order, the daemon stopped, or the autopilot left the mode
    FAILED = 3  # the autopilot refused (mode, arming, upload) or the link to it was lost
    STALLED = 4  # no progress along the path for the configured time
    TIMED_OUT = 5  # past the order's deadline (from its length and the vehicle's speed)
    BLOCKED = 6  # the next leg, checked from where the vehicle really is, is not clear


@dataclass(frozen=True)
class OrderProgress:
    """How far an accepted order has got: `reached` of `total` waypoints, `remaining_m` along the path."""

    order_id: int
    vehicle_id: int
    status: ProgressStatus
    reached: int
    total: int
    remaining_m: float


class RefusalReason(enum.IntEnum):
    """Why a rover refused an authenticated order. `OrderRefusal.index` names the waypoint
    (or leg, leg k ending at waypoint k; leg 0 starts at the vehicle) where it applies."""

    EXPIRED = 1
    WRONG_VEHICLE = 2
    OUTSIDE_BOUNDARY = 3
    WAYPOINT_IN_OBSTACLE = 4
    LEG_BLOCKED = 5
    BAD_PARTS = 6  # parts of one order disagree, or never all arrived
    TOO_MANY_WAYPOINTS = 7
    AUTOPILOT_DOWN = 8
    AUTOPILOT_REJECTED = 9
    NO_POSITION = 10
    BAD_WAYPOINT = 11  # not a finite number


@dataclass(frozen=True)
class OrderRefusal:
    order_id: int
    vehicle_id: int
    reason: RefusalReason
    index: int = 0


# ------------------------------------------------------------------ validity protocol (Alg. 4)
# Sets of vehicles and units travel as bitmaps over the fleet roster (`comms.protocol.Roster`):
# bit k of `members` is roster member k (vehicles first, then units), so a reply about 200
# members still fits one radio frame. Every rover holds the same roster; `roster_digest`
# lets a receiver drop a frame built on another one.


class ReplyKind(enum.IntEnum):
    """What a `ValidityReply` says."""

    REPORT = 0  # the merged coverage of the replier's part of the query tree
    ENGAGED = 1  # the replier already takes part in this round through another vehicle


@dataclass(frozen=True)
class ValidityQuery:
    """Round `round_id` of `initiator`: share what you and the vehicles you see cover.

    `budget_ms` is the time the receiver has to answer, `hops_left` how much deeper the query
    may go, and `visited` the roster vehicles (bitmap over the vehicles only) that are already
    asked in this round, which the receiver need not ask again.
    """

    initiator: int
    round_id: int
    roster_digest: int
    budget_ms: int
    hops_left: int
    visited: bytes


@dataclass(frozen=True)
class ValidityReply:
    """An answer to a `ValidityQuery`: for REPORT, `members` is the bitmap of every roster
    member the replier's subtree covers, and `messages` / `bytes_sent` what that subtree sent."""

    initiator: int
    round_id: int
    roster_digest: int
    kind: ReplyKind
    members: bytes = b""
    messages: int = 0
    bytes_sent: int = 0


@dataclass(frozen=True)
class ValidityReport:
    """The initiator's decision, published: valid iff `missing` (bitmap over the roster) is empty."""

    initiator: int
    round_id: int
    roster_digest: int
    valid: bool
    missing: bytes
    messages: int
    bytes_sent: int
    duration_ms: int



# ------------------------------------------------------------------ repair auction (comms.auction)
#: `AuctionCall.unit` of an event that only rejoins the relay network (no unit to serve)
NO_UNIT = 0xFFFF
#: `AuctionAward.winner` when there is none
NO_WINNER = 0xFFFF


class AwardKind(enum.IntEnum):
    """What an `AuctionAward` says."""

    AWARDED = 0  # `winner` drives the path it bid; nobody else moves for this event
    GROUND_STATION = 1  # no rover can help: the ground station is asked for a placement
    CANCELLED = 2  # an auctioneer of lower id runs an auction for the same unit


@dataclass(frozen=True)
class AuctionCall:
    """Auctioneer `auctioneer` opens event `event` for repairing `unit`: bid within `bid_ms`."""

    auctioneer: int
    event: int
    unit: int
    roster_digest: int
    bid_ms: int


@dataclass(frozen=True)
class AuctionBid:
    """A rover's bid for an event: `cost` (metres of path) when `can_help`, else no offer."""

    auctioneer: int
    event: int
    unit: int
    can_help: bool
    cost: float = 0.0


@dataclass(frozen=True)
class AuctionAward:
    """The auctioneer's decision for an event; `winner` is NO_WINNER unless AWARDED. The winner
    answers within `answer_ms` with an `AuctionAnswer`."""

    auctioneer: int
    event: int
    unit: int
    kind: AwardKind
    winner: int = NO_WINNER
    cost: float = 0.0
    answer_ms: int = 0


@dataclass(frozen=True)
class AuctionAnswer:
    """The winner's confirmation (`accept`) or refusal of an award (it holds another one)."""

    auctioneer: int
    event: int
    unit: int
    accept: bool


AuctionMessage = AuctionCall | AuctionBid | AuctionAward | AuctionAnswer

#: every message a frame carries (`comms.codec` registers a type code for each)
Message = (VehicleState | UnitBeacon | OrderPart | OrderAck | OrderProgress | OrderRefusal
           | ValidityQuery | ValidityReply | ValidityReport | AuctionMessage)

__all__ = [
    "MAX_ID", "Mode", "Link", "VehicleState", "UnitBeacon", "RelocationOrder", "OrderPart",
    "OrderAck", "ProgressStatus", "OrderProgress", "RefusalReason", "OrderRefusal", "Message",
    "ReplyKind", "ValidityQuery", "ValidityReply", "ValidityReport",
    "NO_UNIT", "NO_WINNER", "AwardKind", "AuctionCall", "AuctionBid", "AuctionAward", "AuctionAnswer",
    "AuctionMessage",
]
