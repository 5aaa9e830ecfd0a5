"""Bodies of a relocation order's parts (type 3), its acknowledgement (4), progress (5) and
refusal (6); and the splitting of an order into parts and their reassembly.

    OrderPart     <I H 6s B B + WAYPOINTS_PER_PART·(f f)   14 + 8·3 = 38 bytes
    OrderAck      <I H B B B                              9 bytes
    OrderProgress <I H B H H f                            15 bytes
    OrderRefusal  <I H B H                                9 bytes

An order longer than WAYPOINTS_PER_PART waypoints travels as up to MAX_PARTS numbered parts,
each its own signed frame (`split_order`), put back together by a `Reassembler` (bounded: at
most `max_pending` incomplete orders, each forgotten after `timeout_ms`). O(body) per message.
"""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass

from comms.messages import OrderAck, OrderPart, OrderProgress, OrderRefusal, ProgressStatus, RefusalReason, RelocationOrder
from comms.wire.fields import CodecError, Rejection, all_finite, bad, check_uint, f32, need
from comms.wire.registry import BodyCodec

log = logging.getLogger("comms.codec")

WAYPOINTS_PER_PART = 3
MAX_PARTS = 255

_PART = struct.Struct("<IH6sBB")
_POINT = struct.Struct("<ff")
_ACK = struct.Struct("<IHBBB")
_PROGRESS = struct.Struct("<IHBHHf")
_REFUSAL = struct.Struct("<IHBH")


def _encode_part(m: OrderPart) -> bytes:
    check_uint(m.order_id, 32, "order id")
    check_uint(m.vehicle_id, 16, "vehicle id")
    check_uint(m.expiry_ms, 48, "expiry")
    if not 1 <= m.parts <= MAX_PARTS or not 0 <= m.part < m.parts:
        raise CodecError(f"part {m.part} of {m.parts} is not a valid part number")
    if not 1 <= len(m.waypoints) <= WAYPOINTS_PER_PART:
        raise CodecError(f"an order part holds 1..{WAYPOINTS_PER_PART} waypoints, got {len(m.waypoints)}")
    points = b"".join(_POINT.pack(f32(x, "waypoint x"), f32(y, "waypoint y")) for x, y in m.waypoints)
    return _PART.pack(m.order_id, m.vehicle_id, m.expiry_ms.to_bytes(6, "little"), m.part, m.parts) + points


def _encode_ack(m: OrderAck) -> bytes:
    check_uint(m.order_id, 32, "order id")
    check_uint(m.vehicle_id, 16, "vehicle id")
    check_uint(m.parts_received, 8, "parts received")
    check_uint(m.parts, 8, "parts")
    return _ACK.pack(m.order_id, m.vehicle_id, m.parts_received, m.parts, int(bool(m.complete)))


def _encode_progress(m: OrderProgress) -> bytes:
    check_uint(m.order_id, 32, "order id")
    check_uint(m.vehicle_id, 16, "vehicle id")
    check_uint(m.reached, 16, "reached")
    check_uint(m.total, 16, "total")
    return _PROGRESS.pack(m.order_id, m.vehicle_id, int(ProgressStatus(m.status)), m.reached, m.total,
                          f32(max(m.remaining_m, 0.0), "remaining"))


def _encode_refusal(m: OrderRefusal) -> bytes:
    check_uint(m.order_id, 32, "order id")
    check_uint(m.vehicle_id, 16, "vehicle id")
    check_uint(m.index, 16, "index")
    return _REFUSAL.pack(m.order_id, m.vehicle_id, int(RefusalReason(m.reason)), m.index)


def _decode_part(body: bytes) -> OrderPart | Rejection:
    if (r := need(body, _PART.size + _POINT.size, "order part", exact=False)) is not None:
        return r
    order, vid, expiry, part, parts = _PART.unpack_from(body)
    rest = len(body) - _PART.size
    n = rest // _POINT.size
    if rest % _POINT.size or n > WAYPOINTS_PER_PART:
        return bad(f"order part: {rest} bytes of waypoints")
    if not 1 <= parts or part >= parts:
        return bad(f"order part: part {part} of {parts}")
    points = tuple(_POINT.unpack_from(body, _PART.size + k * _POINT.size) for k in range(n))
    if not all(all_finite(*p) for p in points):
        return bad("order part: waypoint not finite")
    return OrderPart(order, vid, int.from_bytes(expiry, "little"), part, parts, points)


def _decode_ack(body: bytes) -> OrderAck | Rejection:
    if (r := need(body, _ACK.size, "order ack")) is not None:
        return r
    order, vid, received, parts, complete = _ACK.unpack(body)
    if complete > 1 or received > parts:
        return bad("order ack: field out of range")
    return OrderAck(order, vid, received, parts, bool(complete))


def _decode_progress(body: bytes) -> OrderProgress | Rejection:
    if (r := need(body, _PROGRESS.size, "order progress")) is not None:
        return r
    order, vid, status, reached, total, remaining = _PROGRESS.unpack(body)
    if status not in ProgressStatus._value2member_map_ or not math.isfinite(remaining) \
            or remaining < 0 or reached > total:
        return bad("order progress: field out of range")
    return OrderProgress(order, vid, ProgressStatus(status), reached, total, remaining)


def _decode_refusal(body: bytes) -> OrderRefusal | Rejection:
    if (r := need(body, _REFUSAL.size, "order refusal")) is not None:
        return r
    order, vid, reason, index = _REFUSAL.unpack(body)
    if reason not in RefusalReason._value2member_map_:
        return bad(f"order refusal: reason {reason}")
    return OrderRefusal(order, vid, RefusalReason(reason), index)


CODECS = (BodyCodec(3, OrderPart, _encode_part, _decode_part), BodyCodec(4, OrderAck, _encode_ack, _decode_ack),
          BodyCodec(5, OrderProgress, _encode_progress, _decode_progress),
          BodyCodec(6, OrderRefusal, _encode_refusal, _decode_refusal))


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
