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

Each message family writes and reads its own bodies (`comms.wire`: `states`, `orders`,
`validity`, `auction`) and declares its type codes in a table; this module builds the one
`REGISTRY` from those tables and `encode`/`decode` dispatch through it, so the header, the
version and the never-raise contract live here once.

Complexity: O(frame length) per encode/decode.
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass

from comms.messages import Message
from comms.wire import auction, orders, states, validity
from comms.wire.fields import MAX_BODY, MAX_COORD_M, MAX_COST_M, CodecError, RejectReason, Rejection, check_uint
from comms.wire.orders import MAX_PARTS, WAYPOINTS_PER_PART, PartsMismatch, Pending, Reassembler, split_order
from comms.wire.registry import BodyCodec, Registry
from comms.wire.states import MAX_SEEN

__all__ = ["FORMAT_VERSION", "HEADER", "HEADER_SIZE", "MAX_BODY", "MAX_COORD_M", "MAX_COST_M", "MAX_FRAME",
           "MAX_PARTS", "MAX_SEEN", "REGISTRY", "SIG_SIZE", "TYPE_CODES", "WAYPOINTS_PER_PART", "BodyCodec",
           "CodecError", "Frame", "PartsMismatch", "Pending", "Reassembler", "RejectReason", "Rejection",
           "decode", "encode", "peek_header", "split_order", "type_of"]

log = logging.getLogger(__name__)

#: 2: ENU yaw instead of a compass heading, position/armed known flags and ages in
#: VehicleState, STALLED / TIMED_OUT / BLOCKED progress; 3: Ed25519 signatures
FORMAT_VERSION = 3
SIG_SIZE = 64
HEADER = struct.Struct("<BBHI6s")
HEADER_SIZE = HEADER.size  # 14
MAX_FRAME = HEADER_SIZE + MAX_BODY + SIG_SIZE  # 118

#: every message type's code, class, encoder and decoder, from the families' tables
REGISTRY = Registry(states.CODECS, orders.CODECS, validity.CODECS, auction.CODECS)
#: message class -> type code (the header's second byte)
TYPE_CODES: dict[type, int] = REGISTRY.codes()


@dataclass(frozen=True)
class Frame:
    sender: int
    seq: int
    timestamp_ms: int
    message: Message


def type_of(code: int) -> type | None:
    """The message class of type code `code`, or None."""
    row = REGISTRY.of_code(code)
    return None if row is None else row.cls


def encode(message: Message, sender: int, seq: int, timestamp_ms: int) -> bytes:
    """The frame of `message` without its tag. Raises CodecError for out-of-range values."""
    row = REGISTRY.of_class(type(message))
    if row is None:
        raise CodecError(f"cannot encode {type(message).__name__}")
    check_uint(sender, 16, "sender")
    check_uint(seq, 32, "sequence")
    check_uint(timestamp_ms, 48, "timestamp")
    body = row.encode(message)
    assert len(body) <= MAX_BODY, (type(message).__name__, len(body))
    return HEADER.pack(FORMAT_VERSION, row.code, sender, seq, timestamp_ms.to_bytes(6, "little")) + body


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
    row = REGISTRY.of_code(code)
    if row is None:
        return Rejection(RejectReason.UNKNOWN_TYPE, f"type {code}")
    body = data[HEADER_SIZE:]
    if len(body) > MAX_BODY:
        return Rejection(RejectReason.OVERSIZE, f"body of {len(body)} bytes, at most {MAX_BODY}")
    message = row.decode(body)
    if isinstance(message, Rejection):
        return message
    return Frame(sender, seq, ts, message)
