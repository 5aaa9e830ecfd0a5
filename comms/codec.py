"""Compact, versioned binary encoding of `comms.messages`, one radio frame per message.

Problem: every message must cross an XBee link and must still carry what a rover, a unit
or the ground station needs, in few bytes (every byte costs air time).

Frame layout (little-endian; `comms.auth` appends the signature and checks it):

    offset size field
    0      1    version (FORMAT_VERSION)
    1      1    message type (see TYPE_CODES)
    2      2    sender id
    4      4    sequence number
    8      6    timestamp, ms since the Unix epoch (48 bits)
    14     n    body (per message type, below)
    14+n   64   Ed25519 signature of bytes 0..14+n by the sender (comms.auth)

`MAX_BODY` = 40 bytes (so that a frame's body fitted the smallest single XBee packet of the
earlier 12-byte tag), and `MAX_FRAME` = 14 + 40 + 64 = 118 bytes. No XBee 3 configuration
carries that in one packet (NP: DigiMesh 73 unencrypted, 66 with EE=1; 802.15.4 up to 100),
so `comms.xbee_transport` splits a larger radio payload into numbered fragments and puts
them back together (bounded buffers, a timeout); Zenoh carries a frame whole.

Bodies and their largest encodings (body bytes; a whole frame adds the 14-byte header and
the 64-byte signature):

    VehicleState  (1) <H f f H B B B H I B H B B B + u16 ids  27 + 2·6 = 39 bytes
        vehicle, x, y, yaw (ENU, 0.01°, 65535 unknown), mode, flags (bit 0 armed, bits 1-5
        Link, bit 6 position known, bit 7 armed known), battery % (255 unknown), voltage
        (0.01 V, 65535 unknown), order id, autopilot link losses, rejected frames, counts
        (high nibble vehicles, low nibble units), position age and heartbeat age (0.1 s,
        255 unknown, saturating at 254), then the ids; at most MAX_SEEN = 6 seen ids in all.
        An unknown position travels as (0, 0) with bit 6 clear and decodes as None.
    UnitBeacon    (2) <H f f B [H B]                        11 bytes
        unit, x, y, fix quality; then, only when either is known, accuracy (cm, 65535
        unknown, larger errors saturate at 65534) and fix mode: 14 bytes. A decoder
        takes both lengths, so frames without the extension stay valid.
    OrderPart     (3) <I H 6s B B + WAYPOINTS_PER_PART·(f f) 14 + 8·3 = 38 bytes
        order, vehicle, expiry ms (48 bits), part, parts, waypoints (x, y float32)
    OrderAck      (4) <I H B B B                            9 bytes
    OrderProgress (5) <I H B H H f                          15 bytes
    OrderRefusal  (6) <I H B H                              9 bytes
    ValidityQuery (7) <H I H H B + visited bitmap           11 + ≤ 29 bytes
        initiator, round, roster digest, budget ms, hops left, bitmap over roster vehicles
    ValidityReply (8) <H I H B H I + members bitmap         15 + ≤ 25 bytes
        initiator, round, roster digest, kind, subtree messages, subtree bytes, bitmap
    ValidityReport (9) <H I H B H I I + missing bitmap      19 + ≤ 21 bytes
        initiator, round, roster digest, valid, messages, bytes, duration ms, bitmap
    AuctionCall   (10) <H I H H H                           12 bytes
        auctioneer, event, unit, roster digest, bid window ms
    AuctionBid    (11) <H I H B f                           13 bytes
        auctioneer, event, unit, can help, cost (float32 metres)
    AuctionAward  (12) <H I H B H f H                       17 bytes
        auctioneer, event, unit, kind, winner, cost, answer window ms
    AuctionAnswer (13) <H I H B                             9 bytes
        auctioneer, event, unit, accept

Coordinates travel as float32 (≈ 1 mm resolution at 10 km from the origin); `decode` returns
the float32 value. A relocation order with more than WAYPOINTS_PER_PART waypoints is split
into up to 255 numbered parts (`split_order`), each its own signed frame, and put back
together by a `Reassembler`. Values are checked on decoding: coordinates finite and within
MAX_COORD_M of the origin, costs in 0..MAX_COST_M, bidding, answer and query windows > 0, an
award's winner present exactly when it is AWARDED. `decode` never raises: it returns a
`Rejection`.

Complexity: O(frame length) per encode/decode.
"""

from __future__ import annotations

import enum
import logging
import math
import operator
import struct
from dataclasses import dataclass

from comms.messages import (
    Link, Message, Mode, OrderAck, OrderPart, OrderProgress, OrderRefusal,
    ProgressStatus, RefusalReason, RelocationOrder, ReplyKind, UnitBeacon, ValidityQuery, ValidityReply,
    ValidityReport, VehicleState,
)
from comms.messages import NO_WINNER, AuctionAnswer, AuctionAward, AuctionBid, AuctionCall, AwardKind

log = logging.getLogger(__name__)

#: 2: ENU yaw instead of a compass heading, position/armed known flags and ages in
#: VehicleState, STALLED / TIMED_OUT / BLOCKED progress; 3: Ed25519 signatures
FORMAT_VERSION = 3
SIG_SIZE = 64
HEADER = struct.Struct("<BBHI6s")
HEADER_SIZE = HEADER.size  # 14
MAX_BODY = 40
MAX_FRAME = HEADER_SIZE + MAX_BODY + SIG_SIZE  # 118
#: largest coordinate magnitude a frame may carry, metres (a receiver that knows the world
#: checks its extent too: `comms.auth.Extent`)
MAX_COORD_M = 1e6
#: longest path cost a bid or award may carry, metres
MAX_COST_M = 1e5
MAX_SEEN = 6
WAYPOINTS_PER_PART = 3
MAX_PARTS = 255

_STATE = struct.Struct("<HffHBBBHIBHBBB")
_BEACON = struct.Struct("<HffB")
_BEACON_EXTRA = struct.Struct("<HB")
_PART = struct.Struct("<IH6sBB")
_POINT = struct.Struct("<ff")
_ACK = struct.Struct("<IHBBB")
_PROGRESS = struct.Struct("<IHBHHf")
_REFUSAL = struct.Struct("<IHBH")
_QUERY = struct.Struct("<HIHHB")
_REPLY = struct.Struct("<HIHBHI")
_REPORT = struct.Struct("<HIHBHII")

TYPE_CODES: dict[type, int] = {
    VehicleState: 1, UnitBeacon: 2, OrderPart: 3, OrderAck: 4, OrderProgress: 5, OrderRefusal: 6,
    ValidityQuery: 7, ValidityReply: 8, ValidityReport: 9,
}
_TYPES = {code: cls for cls, code in TYPE_CODES.items()}


class CodecError(ValueError):
    """A message that cannot be encoded (a value out of its field's range)."""


class RejectReason(enum.Enum):
    TRUNCATED = "truncated"
    OVERSIZE = "oversize"
    WRONG_VERSION = "wrong version"
    UNKNOWN_TYPE = "unknown type"
    BAD_BYTES = "bad bytes"
    BAD_SIGNATURE = "bad signature"
    NOT_PERMITTED = "not permitted"  # the signer may not say this (role, or speaking for another)
    OUT_OF_RANGE = "out of range"  # a value outside the world the receiver knows
    UNEXPECTED = "unexpected message"  # authentic, but not what this stream carries
    FUTURE = "future"  # stamped further ahead than the clocks may disagree
    REPLAY = "replay"
    STALE = "stale"


@dataclass(frozen=True)
class Rejection:
    """Why a frame was dropped; callers count these by `reason`."""

    reason: RejectReason
    detail: str = ""


@dataclass(frozen=True)
class Frame:
    sender: int
    seq: int
    timestamp_ms: int
    message: Message


# ---------------------------------------------------------------- encoding


def encode(message: Message, sender: int, seq: int, timestamp_ms: int) -> bytes:
    """The frame of `message` without its tag. Raises CodecError for out-of-range values."""
    code = TYPE_CODES.get(type(message))
    if code is None:
        raise CodecError(f"cannot encode {type(message).__name__}")
    _check_uint(sender, 16, "sender")
    _check_uint(seq, 32, "sequence")
    _check_uint(timestamp_ms, 48, "timestamp")
    body = _ENCODERS[code](message)
    assert len(body) <= MAX_BODY, (type(message).__name__, len(body))
    return HEADER.pack(FORMAT_VERSION, code, sender, seq, timestamp_ms.to_bytes(6, "little")) + body


def _encode_state(m: VehicleState) -> bytes:
    seen = tuple(m.seen_vehicles) + tuple(m.seen_units)
    if len(seen) > MAX_SEEN:
        raise CodecError(f"at most {MAX_SEEN} seen vehicles and units fit a frame, got {len(seen)}")
    for i in seen:
        _check_uint(i, 16, "seen id")
    _check_uint(m.vehicle_id, 16, "vehicle id")
    _check_uint(int(m.links), 5, "links")
    battery = 255 if m.battery_pct is None else _check_uint(int(m.battery_pct), 8, "battery", hi=100)
    voltage = 0xFFFF if m.voltage is None else round(_finite(m.voltage, "voltage") * 100)
    _check_uint(voltage, 16, "voltage")
    yaw = 0xFFFF if m.yaw_deg is None else round(_finite(m.yaw_deg, "yaw") % 360.0 * 100) % 36000
    _check_uint(m.order_id, 32, "order id")
    known = m.x is not None and m.y is not None
    x, y = (_coord(m.x, "x"), _coord(m.y, "y")) if known else (0.0, 0.0)
    flags = int(bool(m.armed)) | (int(m.links) << 1) | (int(known) << 6) | (int(m.armed is not None) << 7)
    return _STATE.pack(
        m.vehicle_id, x, y, yaw, int(Mode(m.mode)), flags, battery,
        voltage, m.order_id, min(int(m.autopilot_link_losses), 255), min(int(m.rejected), 0xFFFF),
        (len(m.seen_vehicles) << 4) | len(m.seen_units), _age(m.position_age_s), _age(m.heartbeat_age_s),
    ) + struct.pack(f"<{len(seen)}H", *seen)


def _age(seconds: float | None) -> int:
    if seconds is None:
        return 255
    return min(254, max(0, round(_finite(seconds, "age") * 10)))


def _encode_beacon(m: UnitBeacon) -> bytes:
    _check_uint(m.unit_id, 16, "unit id")
    _check_uint(m.fix, 8, "fix")
    body = _BEACON.pack(m.unit_id, _coord(m.x, "x"), _coord(m.y, "y"), m.fix)
    if m.accuracy_m is None and m.fix_mode == 0:
        return body
    _check_uint(m.fix_mode, 8, "fix mode", hi=3)
    accuracy = 0xFFFF if m.accuracy_m is None else min(round(_finite(m.accuracy_m, "accuracy") * 100), 0xFFFE)
    if accuracy < 0:
        raise CodecError(f"accuracy must be >= 0, got {m.accuracy_m!r}")
    return body + _BEACON_EXTRA.pack(accuracy, m.fix_mode)


def _encode_part(m: OrderPart) -> bytes:
    _check_uint(m.order_id, 32, "order id")
    _check_uint(m.vehicle_id, 16, "vehicle id")
    _check_uint(m.expiry_ms, 48, "expiry")
    if not 1 <= m.parts <= MAX_PARTS or not 0 <= m.part < m.parts:
        raise CodecError(f"part {m.part} of {m.parts} is not a valid part number")
    if not 1 <= len(m.waypoints) <= WAYPOINTS_PER_PART:
        raise CodecError(f"an order part holds 1..{WAYPOINTS_PER_PART} waypoints, got {len(m.waypoints)}")
    points = b"".join(_POINT.pack(_f32(x, "waypoint x"), _f32(y, "waypoint y")) for x, y in m.waypoints)
    return _PART.pack(m.order_id, m.vehicle_id, m.expiry_ms.to_bytes(6, "little"), m.part, m.parts) + points


def _encode_ack(m: OrderAck) -> bytes:
    _check_uint(m.order_id, 32, "order id")
    _check_uint(m.vehicle_id, 16, "vehicle id")
    _check_uint(m.parts_received, 8, "parts received")
    _check_uint(m.parts, 8, "parts")
    return _ACK.pack(m.order_id, m.vehicle_id, m.parts_received, m.parts, int(bool(m.complete)))


def _encode_progress(m: OrderProgress) -> bytes:
    _check_uint(m.order_id, 32, "order id")
    _check_uint(m.vehicle_id, 16, "vehicle id")
    _check_uint(m.reached, 16, "reached")
    _check_uint(m.total, 16, "total")
    return _PROGRESS.pack(m.order_id, m.vehicle_id, int(ProgressStatus(m.status)), m.reached, m.total,
                          _f32(max(m.remaining_m, 0.0), "remaining"))


def _encode_refusal(m: OrderRefusal) -> bytes:
    _check_uint(m.order_id, 32, "order id")
    _check_uint(m.vehicle_id, 16, "vehicle id")
    _check_uint(m.index, 16, "index")
    return _REFUSAL.pack(m.order_id, m.vehicle_id, int(RefusalReason(m.reason)), m.index)


def _bitmap(bits: bytes, room: int, what: str) -> bytes:
    bits = bytes(bits)
    if len(bits) > room:
        raise CodecError(f"{what} of {len(bits)} bytes does not fit a frame (at most {room})")
    return bits


def _encode_query(m: ValidityQuery) -> bytes:
    head = _QUERY.pack(_check_uint(m.initiator, 16, "initiator"), _check_uint(m.round_id, 32, "round"),
                       _check_uint(m.roster_digest, 16, "roster digest"),
                       _check_uint(m.budget_ms, 16, "budget"), _check_uint(m.hops_left, 8, "hops left"))
    return head + _bitmap(m.visited, MAX_BODY - _QUERY.size, "visited bitmap")


def _encode_reply(m: ValidityReply) -> bytes:
    head = _REPLY.pack(_check_uint(m.initiator, 16, "initiator"), _check_uint(m.round_id, 32, "round"),
                       _check_uint(m.roster_digest, 16, "roster digest"), int(ReplyKind(m.kind)),
                       min(_check_uint(m.messages, 64, "messages"), 0xFFFF),
                       min(_check_uint(m.bytes_sent, 64, "bytes"), 0xFFFFFFFF))
    return head + _bitmap(m.members, MAX_BODY - _REPLY.size, "members bitmap")


def _encode_report(m: ValidityReport) -> bytes:
    head = _REPORT.pack(_check_uint(m.initiator, 16, "initiator"), _check_uint(m.round_id, 32, "round"),
                        _check_uint(m.roster_digest, 16, "roster digest"), int(bool(m.valid)),
                        min(_check_uint(m.messages, 64, "messages"), 0xFFFF),
                        min(_check_uint(m.bytes_sent, 64, "bytes"), 0xFFFFFFFF),
                        min(_check_uint(m.duration_ms, 64, "duration"), 0xFFFFFFFF))
    return head + _bitmap(m.missing, MAX_BODY - _REPORT.size, "missing bitmap")


_ENCODERS = {1: _encode_state, 2: _encode_beacon, 3: _encode_part, 4: _encode_ack,
             5: _encode_progress, 6: _encode_refusal, 7: _encode_query, 8: _encode_reply,
             9: _encode_report}


def _check_uint(value: int, bits: int, what: str, hi: int | None = None) -> int:
    top = (1 << bits) - 1 if hi is None else hi
    try:
        number = operator.index(value)
    except TypeError:
        raise CodecError(f"{what} must be an integer, got {value!r}") from None
    if not 0 <= number <= top:
        raise CodecError(f"{what} must be in 0..{top}, got {value!r}")
    return number


def _finite(value: float, what: str) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise CodecError(f"{what} must be finite, got {value!r}")
    return value


_F32_MAX = 3.4028234663852886e38


def _f32(value: float, what: str) -> float:
    value = _finite(value, what)
    if abs(value) > _F32_MAX:
        raise CodecError(f"{what} does not fit a float32: {value!r}")
    return value


def _coord(value: float, what: str) -> float:
    value = _f32(value, what)
    if abs(value) > MAX_COORD_M:
        raise CodecError(f"{what} = {value!r} is beyond {MAX_COORD_M:g} m from the origin")
    return value


# ---------------------------------------------------------------- decoding


def peek_header(data: bytes) -> tuple[int, int, int, int, int] | Rejection:
    """(version, type, sender, seq, timestamp_ms) of a frame, or why it has none."""
    if len(data) < HEADER_SIZE:
        return Rejection(RejectReason.TRUNCATED, f"{len(data)} bytes, a header needs {HEADER_SIZE}")
    version, code, sender, seq, ts = HEADER.unpack_from(data)
    return version, code, sender, seq, int.from_bytes(ts, "little")


def decode(data: bytes) -> Frame | Rejection:
    """The message in an (untagged) frame. Never raises."""
    try:
        return _decode(bytes(data))
    except Exception as exc:  # noqa: BLE001 - the contract is "never raises"; log what slipped through
        log.debug("frame decode failed", exc_info=True)
        return Rejection(RejectReason.BAD_BYTES, f"{type(exc).__name__}: {exc}")


def _decode(data: bytes) -> Frame | Rejection:
    head = peek_header(data)
    if isinstance(head, Rejection):
        return head
    version, code, sender, seq, ts = head
    if version != FORMAT_VERSION:
        return Rejection(RejectReason.WRONG_VERSION, f"version {version}, expected {FORMAT_VERSION}")
    if code not in _TYPES:
        return Rejection(RejectReason.UNKNOWN_TYPE, f"type {code}")
    body = data[HEADER_SIZE:]
    if len(body) > MAX_BODY:
        return Rejection(RejectReason.OVERSIZE, f"body of {len(body)} bytes, at most {MAX_BODY}")
    message = _DECODERS[code](body)
    if isinstance(message, Rejection):
        return message
    return Frame(sender, seq, ts, message)


def _bad(detail: str) -> Rejection:
    return Rejection(RejectReason.BAD_BYTES, detail)


def _need(body: bytes, size: int, what: str, exact: bool = True) -> Rejection | None:
    if len(body) < size:
        return Rejection(RejectReason.TRUNCATED, f"{what}: {len(body)} bytes, needs {size}")
    if exact and len(body) != size:
        return _bad(f"{what}: {len(body)} bytes, expected {size}")
    return None


def _all_finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _coords(*values: float) -> bool:
    """Finite, and within MAX_COORD_M of the origin (a world of a few kilometres is typical)."""
    return all(math.isfinite(v) and abs(v) <= MAX_COORD_M for v in values)


def _cost(value: float) -> bool:
    return math.isfinite(value) and 0 <= value <= MAX_COST_M


def type_of(code: int) -> type | None:
    """The message class of type code `code`, or None."""
    return _TYPES.get(code)


def _decode_state(body: bytes) -> VehicleState | Rejection:
    if (r := _need(body, _STATE.size, "vehicle state", exact=False)) is not None:
        return r
    (vid, x, y, yaw, mode, flags, battery, voltage, order, reconnects, rejected,
     counts, position_age, heartbeat_age) = _STATE.unpack_from(body)
    n_vehicles, n_units = counts >> 4, counts & 0xF
    if (r := _need(body, _STATE.size + 2 * (n_vehicles + n_units), "vehicle state")) is not None:
        return r
    if n_vehicles + n_units > MAX_SEEN or not _coords(x, y) or 36000 <= yaw < 0xFFFF \
            or mode not in Mode._value2member_map_ or battery > 100 and battery != 255:
        return _bad("vehicle state: field out of range")
    known = bool(flags & 0x40)
    # one encoding per state: an unknown position is all zero bytes, armed needs its known bit
    if not known and body[2:10] != bytes(8) or flags & 1 and not flags & 0x80:
        return _bad("vehicle state: a field set that its flags call unknown")
    ids = struct.unpack_from(f"<{n_vehicles + n_units}H", body, _STATE.size)
    return VehicleState(
        vehicle_id=vid, x=x if known else None, y=y if known else None,
        yaw_deg=None if yaw == 0xFFFF else yaw / 100.0, mode=Mode(mode),
        armed=bool(flags & 1) if flags & 0x80 else None,
        position_age_s=None if position_age == 255 else position_age / 10.0,
        heartbeat_age_s=None if heartbeat_age == 255 else heartbeat_age / 10.0,
        battery_pct=None if battery == 255 else battery,
        voltage=None if voltage == 0xFFFF else voltage / 100.0, links=Link((flags >> 1) & 0x1F),
        order_id=order, autopilot_link_losses=reconnects, rejected=rejected,
        seen_vehicles=ids[:n_vehicles], seen_units=ids[n_vehicles:],
    )


def _decode_beacon(body: bytes) -> UnitBeacon | Rejection:
    if len(body) != _BEACON.size + _BEACON_EXTRA.size and (r := _need(body, _BEACON.size, "unit beacon")):
        return r
    uid, x, y, fix = _BEACON.unpack_from(body)
    if not _coords(x, y):
        return _bad(f"unit beacon: position ({x:g}, {y:g}) not finite or beyond {MAX_COORD_M:g} m")
    if len(body) == _BEACON.size:
        return UnitBeacon(uid, x, y, fix)
    accuracy, fix_mode = _BEACON_EXTRA.unpack_from(body, _BEACON.size)
    if fix_mode > 3:
        return _bad(f"unit beacon: fix mode {fix_mode}")
    return UnitBeacon(uid, x, y, fix, None if accuracy == 0xFFFF else accuracy / 100.0, fix_mode)


def _decode_part(body: bytes) -> OrderPart | Rejection:
    if (r := _need(body, _PART.size + _POINT.size, "order part", exact=False)) is not None:
        return r
    order, vid, expiry, part, parts = _PART.unpack_from(body)
    rest = len(body) - _PART.size
    n = rest // _POINT.size
    if rest % _POINT.size or n > WAYPOINTS_PER_PART:
        return _bad(f"order part: {rest} bytes of waypoints")
    if not 1 <= parts or part >= parts:
        return _bad(f"order part: part {part} of {parts}")
    points = tuple(_POINT.unpack_from(body, _PART.size + k * _POINT.size) for k in range(n))
    if not all(_all_finite(*p) for p in points):
        return _bad("order part: waypoint not finite")
    return OrderPart(order, vid, int.from_bytes(expiry, "little"), part, parts, points)


def _decode_ack(body: bytes) -> OrderAck | Rejection:
    if (r := _need(body, _ACK.size, "order ack")) is not None:
        return r
    order, vid, received, parts, complete = _ACK.unpack(body)
    if complete > 1 or received > parts:
        return _bad("order ack: field out of range")
    return OrderAck(order, vid, received, parts, bool(complete))


def _decode_progress(body: bytes) -> OrderProgress | Rejection:
    if (r := _need(body, _PROGRESS.size, "order progress")) is not None:
        return r
    order, vid, status, reached, total, remaining = _PROGRESS.unpack(body)
    if status not in ProgressStatus._value2member_map_ or not math.isfinite(remaining) \
            or remaining < 0 or reached > total:
        return _bad("order progress: field out of range")
    return OrderProgress(order, vid, ProgressStatus(status), reached, total, remaining)


def _decode_refusal(body: bytes) -> OrderRefusal | Rejection:
    if (r := _need(body, _REFUSAL.size, "order refusal")) is not None:
        return r
    order, vid, reason, index = _REFUSAL.unpack(body)
    if reason not in RefusalReason._value2member_map_:
        return _bad(f"order refusal: reason {reason}")
    return OrderRefusal(order, vid, RefusalReason(reason), index)


def _decode_query(body: bytes) -> ValidityQuery | Rejection:
    if (r := _need(body, _QUERY.size, "validity query", exact=False)) is not None:
        return r
    query = ValidityQuery(*_QUERY.unpack_from(body), visited=body[_QUERY.size:])
    if query.budget_ms == 0:
        return _bad("validity query: no time to answer")
    return query


def _decode_reply(body: bytes) -> ValidityReply | Rejection:
    if (r := _need(body, _REPLY.size, "validity reply", exact=False)) is not None:
        return r
    initiator, round_id, digest, kind, messages, sent = _REPLY.unpack_from(body)
    if kind not in ReplyKind._value2member_map_:
        return _bad(f"validity reply: kind {kind}")
    return ValidityReply(initiator, round_id, digest, ReplyKind(kind), body[_REPLY.size:], messages, sent)


def _decode_report(body: bytes) -> ValidityReport | Rejection:
    if (r := _need(body, _REPORT.size, "validity report", exact=False)) is not None:
        return r
    initiator, round_id, digest, valid, messages, sent, duration = _REPORT.unpack_from(body)
    if valid > 1:
        return _bad("validity report: valid flag out of range")
    return ValidityReport(initiator, round_id, digest, bool(valid), body[_REPORT.size:], messages, sent, duration)


_DECODERS = {1: _decode_state, 2: _decode_beacon, 3: _decode_part, 4: _decode_ack,
             5: _decode_progress, 6: _decode_refusal, 7: _decode_query, 8: _decode_reply,
             9: _decode_report}


# ---------------------------------------------------------------- order parts


def split_order(order: RelocationOrder) -> tuple[OrderPart, ...]:
    """The numbered parts that carry `order`, WAYPOINTS_PER_PART waypoints each."""
    points = tuple((float(x), float(y)) for x, y in order.waypoints)
    if not points:
        raise CodecError("an order needs at least one waypoint")
    chunks = [points[i:i + WAYPOINTS_PER_PART] for i in range(0, len(points), WAYPOINTS_PER_PART)]
    if len(chunks) > MAX_PARTS:
        raise CodecError(f"at most {MAX_PARTS * WAYPOINTS_PER_PART} waypoints fit an order, got {len(points)}")
    return tuple(OrderPart(order.order_id, order.vehicle_id, order.expiry_ms, k, len(chunks), chunk)
                 for k, chunk in enumerate(chunks))


@dataclass(frozen=True)
class Pending:
    """An order still missing parts: `received` of `parts` so far."""

    order_id: int
    received: int
    parts: int


@dataclass(frozen=True)
class PartsMismatch:
    """A part that disagrees with earlier parts of the same order (vehicle, expiry or count)."""

    order_id: int
    detail: str


class Reassembler:
    """Collects `OrderPart`s into `RelocationOrder`s.

    At most `max_pending` incomplete orders are kept (the oldest is dropped first) and an
    incomplete order is forgotten `timeout_ms` after its first part. A repeated part is
    harmless. Memory is O(max_pending · MAX_PARTS).
    """

    def __init__(self, max_pending: int = 8, timeout_ms: int = 10_000) -> None:
        self.max_pending = max_pending
        self.timeout_ms = timeout_ms
        self._pending: dict[tuple[int, int], tuple[int, OrderPart, dict[int, OrderPart]]] = {}

    def add(self, sender: int, part: OrderPart, now_ms: int) -> RelocationOrder | Pending | PartsMismatch:
        self._expire(now_ms)
        key = (sender, part.order_id)
        if key not in self._pending:
            while len(self._pending) >= self.max_pending:
                self._pending.pop(next(iter(self._pending)))
            self._pending[key] = (now_ms, part, {})
        _, first, parts = self._pending[key]
        if (part.vehicle_id, part.expiry_ms, part.parts) != (first.vehicle_id, first.expiry_ms, first.parts):
            del self._pending[key]
            return PartsMismatch(part.order_id, f"part {part.part} disagrees with part {first.part}")
        parts[part.part] = part
        if len(parts) < part.parts:
            return Pending(part.order_id, len(parts), part.parts)
        del self._pending[key]
        waypoints = tuple(p for k in range(part.parts) for p in parts[k].waypoints)
        return RelocationOrder(part.order_id, part.vehicle_id, waypoints, part.expiry_ms)

    def _expire(self, now_ms: int) -> None:
        for key in [k for k, (t0, _, _) in self._pending.items() if now_ms - t0 > self.timeout_ms]:
            log.info("order %d from %d: parts never all arrived", key[1], key[0])
            del self._pending[key]


# ---------------------------------------------------------------- repair auction (types 10-13)


_CALL = struct.Struct("<HIHHH")
_BID = struct.Struct("<HIHBf")
_AWARD = struct.Struct("<HIHBHfH")
_ANSWER = struct.Struct("<HIHB")


def _event_head(m) -> tuple[int, int, int]:
    return (_check_uint(m.auctioneer, 16, "auctioneer"), _check_uint(m.event, 32, "event"),
            _check_uint(m.unit, 16, "unit"))


def _encode_call(m: AuctionCall) -> bytes:
    if m.bid_ms < 1:
        raise CodecError(f"bid window must be >= 1 ms, got {m.bid_ms!r}")
    return _CALL.pack(*_event_head(m), _check_uint(m.roster_digest, 16, "roster digest"),
                      _check_uint(m.bid_ms, 16, "bid window"))


def _check_cost(value: float) -> float:
    cost = _f32(value, "cost")
    if not _cost(cost):
        raise CodecError(f"cost must be in 0..{MAX_COST_M:g} m, got {value!r}")
    return cost


def _encode_bid(m: AuctionBid) -> bytes:
    cost = _check_cost(m.cost) if m.can_help else 0.0
    return _BID.pack(*_event_head(m), int(bool(m.can_help)), cost)


def _encode_award(m: AuctionAward) -> bytes:
    cost = _check_cost(m.cost)
    return _AWARD.pack(*_event_head(m), int(AwardKind(m.kind)), _check_uint(m.winner, 16, "winner"), cost,
                       _check_uint(m.answer_ms, 16, "answer window"))


def _encode_answer(m: AuctionAnswer) -> bytes:
    return _ANSWER.pack(*_event_head(m), int(bool(m.accept)))


def _decode_call(body: bytes) -> AuctionCall | Rejection:
    if (r := _need(body, _CALL.size, "auction call")) is not None:
        return r
    call = AuctionCall(*_CALL.unpack(body))
    if call.bid_ms == 0:
        return _bad("auction call: no bidding window")
    return call


def _decode_bid(body: bytes) -> AuctionBid | Rejection:
    if (r := _need(body, _BID.size, "auction bid")) is not None:
        return r
    auctioneer, event, unit, can_help, cost = _BID.unpack(body)
    if can_help > 1 or not _cost(cost):
        return _bad(f"auction bid: flag {can_help} or cost {cost:g} out of range")
    return AuctionBid(auctioneer, event, unit, bool(can_help), cost)


def _decode_award(body: bytes) -> AuctionAward | Rejection:
    if (r := _need(body, _AWARD.size, "auction award")) is not None:
        return r
    auctioneer, event, unit, kind, winner, cost, answer_ms = _AWARD.unpack(body)
    if kind not in AwardKind._value2member_map_ or not _cost(cost):
        return _bad(f"auction award: kind {kind} or cost {cost:g} out of range")
    if (kind == AwardKind.AWARDED) != (winner != NO_WINNER) or \
            kind == AwardKind.AWARDED and winner != auctioneer and answer_ms == 0:
        return _bad("auction award: winner or answer window out of range")
    return AuctionAward(auctioneer, event, unit, AwardKind(kind), winner, cost, answer_ms)


def _decode_answer(body: bytes) -> AuctionAnswer | Rejection:
    if (r := _need(body, _ANSWER.size, "auction answer")) is not None:
        return r
    auctioneer, event, unit, accept = _ANSWER.unpack(body)
    if accept > 1:
        return _bad("auction answer: accept flag out of range")
    return AuctionAnswer(auctioneer, event, unit, bool(accept))


TYPE_CODES.update({AuctionCall: 10, AuctionBid: 11, AuctionAward: 12, AuctionAnswer: 13})
_TYPES.update({code: cls for cls, code in TYPE_CODES.items()})
_ENCODERS.update({10: _encode_call, 11: _encode_bid, 12: _encode_award, 13: _encode_answer})
_DECODERS.update({10: _decode_call, 11: _decode_bid, 12: _decode_award, 13: _decode_answer})
