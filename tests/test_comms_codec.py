"""comms.codec: round trips, documented sizes, order parts, and a decoder that never raises."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from comms import codec
from comms.codec import (
    HEADER_SIZE, MAX_FRAME, MAX_SEEN, SIG_SIZE, WAYPOINTS_PER_PART, CodecError, Frame, PartsMismatch,
    Pending, Reassembler, RejectReason, Rejection, split_order,
)
from comms.messages import (
    Link, Mode, OrderAck, OrderPart, OrderProgress, OrderRefusal, ProgressStatus, RefusalReason,
    RelocationOrder, UnitBeacon, VehicleState,
)

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
u48 = st.integers(0, 2**48 - 1)
coords = st.floats(-codec.MAX_COORD_M, codec.MAX_COORD_M, width=32)
points = st.tuples(f32, f32)


@st.composite
def states(draw):
    n = draw(st.integers(0, MAX_SEEN))
    k = draw(st.integers(0, n))
    ids = draw(st.lists(u16, min_size=n, max_size=n))
    known = draw(st.booleans())
    age = st.none() | st.integers(0, 254).map(lambda v: v / 10.0)
    return VehicleState(
        vehicle_id=draw(u16), x=draw(coords) if known else None, y=draw(coords) if known else None,
        yaw_deg=draw(st.none() | st.integers(0, 35999).map(lambda v: v / 100.0)), mode=draw(st.sampled_from(Mode)),
        armed=draw(st.none() | st.booleans()), position_age_s=draw(age), heartbeat_age_s=draw(age),
        battery_pct=draw(st.none() | st.integers(0, 100)),
        voltage=draw(st.none() | st.integers(0, 65534).map(lambda v: v / 100.0)),
        links=Link(draw(st.integers(0, 31))), order_id=draw(u32),
        autopilot_link_losses=draw(st.integers(0, 255)), rejected=draw(u16),
        seen_vehicles=tuple(ids[:k]), seen_units=tuple(ids[k:]),
    )


messages = st.one_of(
    states(),
    st.builds(UnitBeacon, u16, coords, coords, st.integers(0, 255)),
    st.builds(lambda o, v, e, wps, parts: OrderPart(o, v, e, parts - 1, parts, tuple(wps)),
              u32, u16, u48, st.lists(points, min_size=1, max_size=WAYPOINTS_PER_PART), st.integers(1, 255)),
    st.builds(lambda o, v, n, r, c: OrderAck(o, v, min(r, n), n, c), u32, u16, st.integers(0, 255),
              st.integers(0, 255), st.booleans()),
    st.builds(lambda o, v, s, a, b, rem: OrderProgress(o, v, s, min(a, b), max(a, b), abs(rem)),
              u32, u16, st.sampled_from(ProgressStatus), u16, u16, f32),
    st.builds(OrderRefusal, u32, u16, st.sampled_from(RefusalReason), u16),
)


def frame_of(message, sender=7, seq=1, ts=1_700_000_000_000) -> bytes:
    return codec.encode(message, sender, seq, ts)


@settings(max_examples=300, deadline=None)
@given(messages, u16, u32, u48)
def test_round_trip(message, sender, seq, ts):
    data = codec.encode(message, sender, seq, ts)
    assert len(data) + SIG_SIZE <= MAX_FRAME
    assert codec.decode(data) == Frame(sender, seq, ts, message)


def test_header_layout_matches_the_documented_offsets():
    data = frame_of(UnitBeacon(513, 1.5, -2.0, 4), sender=0x1234, seq=0xA1B2C3D4, ts=0x0102030405)
    assert data[0] == codec.FORMAT_VERSION and data[1] == 2
    assert struct.unpack_from("<H", data, 2)[0] == 0x1234
    assert struct.unpack_from("<I", data, 4)[0] == 0xA1B2C3D4
    assert int.from_bytes(data[8:14], "little") == 0x0102030405
    assert struct.unpack_from("<Hff", data, 14) == (513, 1.5, -2.0)


LARGEST = {
    VehicleState: VehicleState(1, 1.0, 2.0, 3.0, seen_vehicles=(1, 2, 3), seen_units=(4, 5, 6)),
    UnitBeacon: UnitBeacon(1, 1.0, 2.0),
    OrderPart: OrderPart(1, 2, 3, 0, 1, ((1.0, 2.0),) * WAYPOINTS_PER_PART),
    OrderAck: OrderAck(1, 2, 1, 1, True),
    OrderProgress: OrderProgress(1, 2, ProgressStatus.EN_ROUTE, 0, 1, 5.0),
    OrderRefusal: OrderRefusal(1, 2, RefusalReason.EXPIRED),
}
# the body sizes stated in comms.codec's docstring
DOCUMENTED = {VehicleState: 39, UnitBeacon: 11, OrderPart: 38, OrderAck: 9, OrderProgress: 15, OrderRefusal: 9}


@pytest.mark.parametrize("kind", list(LARGEST), ids=lambda k: k.__name__)
def test_largest_encoding_is_as_documented_and_fits_a_frame(kind):
    body = len(frame_of(LARGEST[kind])) - HEADER_SIZE
    assert body == DOCUMENTED[kind]
    assert HEADER_SIZE + body + SIG_SIZE <= MAX_FRAME == 118
    assert f"= {DOCUMENTED[kind]} bytes" in codec.__doc__ or f" {DOCUMENTED[kind]} bytes\n" in codec.__doc__


def test_float32_coordinates_are_rounded_not_garbled():
    frame = codec.decode(frame_of(UnitBeacon(1, 1234.5678901, -0.1, 1)))
    assert frame.message.x == float(np.float32(1234.5678901))
    assert frame.message.y == float(np.float32(-0.1))


@pytest.mark.parametrize("bad", [
    VehicleState(70000, 0, 0, 0),
    VehicleState(1, float("nan"), 0, 0),
    VehicleState(1, 0, 0, 0, battery_pct=101),
    VehicleState(1, 0, 0, 0, seen_units=tuple(range(MAX_SEEN + 1))),
    UnitBeacon(1, 1e39, 0.0),
    OrderPart(1, 1, 1, 0, 1, ()),
    OrderPart(1, 1, 1, 1, 1, ((0.0, 0.0),)),
    OrderPart(1, 1, 1, 0, 1, ((0.0, 0.0),) * (WAYPOINTS_PER_PART + 1)),
    OrderRefusal(2**32, 1, RefusalReason.EXPIRED),
])
def test_encoder_refuses_out_of_range_values(bad):
    with pytest.raises(CodecError):
        frame_of(bad)


def test_unknown_position_and_ages_travel_as_unknown():
    # (#6) a state before any fix, or with the link down, says so instead of (0, 0)
    blind = VehicleState(4, None, None, None, Mode.UNKNOWN, None)
    got = codec.decode(frame_of(blind)).message
    assert (got.x, got.y, got.yaw_deg, got.armed, got.position_age_s, got.heartbeat_age_s) == (None,) * 6
    aged = codec.decode(frame_of(VehicleState(4, 1.0, 2.0, 90.0, Mode.HOLD, False, 3.04, 99.0))).message
    assert (aged.position_age_s, aged.heartbeat_age_s, aged.yaw_deg) == (3.0, 25.4, 90.0)


def test_specific_rejections():
    good = frame_of(OrderAck(1, 2, 1, 1, True))
    assert codec.decode(good[:5]).reason == RejectReason.TRUNCATED
    assert codec.decode(bytes([1]) + good[1:]).reason == RejectReason.WRONG_VERSION  # the old format
    assert codec.decode(good[:1] + bytes([99]) + good[2:]).reason == RejectReason.UNKNOWN_TYPE
    assert codec.decode(good[:-1]).reason == RejectReason.TRUNCATED
    assert codec.decode(good + b"\0").reason == RejectReason.BAD_BYTES
    assert codec.decode(good + b"\0" * 40).reason == RejectReason.OVERSIZE
    nan_part = bytearray(frame_of(OrderPart(1, 2, 3, 0, 1, ((1.0, 2.0),))))
    nan_part[HEADER_SIZE + 14:HEADER_SIZE + 18] = struct.pack("<f", float("nan"))
    assert codec.decode(bytes(nan_part)).reason == RejectReason.BAD_BYTES


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=80))
def test_decoder_never_raises_on_random_bytes(data):
    result = codec.decode(data)
    assert isinstance(result, (Frame, Rejection))


@settings(max_examples=300, deadline=None)
@given(messages, st.data())
def test_decoder_never_raises_on_mutated_frames(message, data):
    frame = bytearray(frame_of(message))
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["flip", "cut", "grow"]))
        if op == "flip" and frame:
            i = data.draw(st.integers(0, len(frame) - 1))
            frame[i] ^= data.draw(st.integers(1, 255))
        elif op == "cut":
            del frame[data.draw(st.integers(0, len(frame))):]
        else:
            frame += data.draw(st.binary(min_size=1, max_size=8))
    result = codec.decode(bytes(frame))
    assert isinstance(result, (Frame, Rejection))
    if isinstance(result, Frame):  # whatever decodes must encode back to the same bytes
        assert codec.encode(result.message, result.sender, result.seq, result.timestamp_ms) == bytes(frame)


# ------------------------------------------------------------------ parts


@settings(max_examples=100, deadline=None)
@given(st.lists(points, min_size=1, max_size=40), st.randoms(use_true_random=False))
def test_split_and_reassemble_in_any_order_with_duplicates(waypoints, rnd):
    order = RelocationOrder(42, 3, tuple(waypoints), 10**12)
    parts = split_order(order)
    assert len(parts) == -(-len(waypoints) // WAYPOINTS_PER_PART)
    wire = [codec.decode(frame_of(p)).message for p in parts]
    wire = wire + rnd.sample(wire, k=min(2, len(wire)))  # repeats are harmless
    rnd.shuffle(wire)
    r = Reassembler()
    results = [r.add(1, p, 0) for p in wire]
    done = [x for x in results if isinstance(x, RelocationOrder)]
    assert done and done[0] == order  # float32 values survive unchanged
    assert all(isinstance(x, Pending) for x in results[:results.index(done[0])])


def test_reassembler_detects_mismatch_and_forgets_stale_orders():
    order = RelocationOrder(9, 3, tuple((float(i), 0.0) for i in range(7)), 5000)
    a, b, c = split_order(order)
    r = Reassembler(timeout_ms=1000)
    assert r.add(1, a, 0) == Pending(9, 1, 3)
    forged = OrderPart(b.order_id, b.vehicle_id, b.expiry_ms + 1, b.part, b.parts, b.waypoints)
    assert isinstance(r.add(1, forged, 10), PartsMismatch)
    # the mismatch dropped the order: parts start over
    assert r.add(1, b, 20) == Pending(9, 1, 3)
    # parts from another sender are a different order
    assert r.add(2, a, 30) == Pending(9, 1, 3)
    # after the timeout the first parts are forgotten
    assert r.add(1, c, 5000) == Pending(9, 1, 3)


def test_reassembler_memory_is_bounded():
    r = Reassembler(max_pending=4)
    for i in range(50):
        r.add(1, OrderPart(i, 1, 0, 0, 2, ((0.0, 0.0),)), 0)
    assert len(r._pending) == 4


def test_split_rejects_empty_and_huge_orders():
    with pytest.raises(CodecError):
        split_order(RelocationOrder(1, 1, (), 0))
    with pytest.raises(CodecError):
        split_order(RelocationOrder(1, 1, ((0.0, 0.0),) * (255 * WAYPOINTS_PER_PART + 1), 0))
    assert len(split_order(RelocationOrder(1, 1, ((0.0, 0.0),) * (255 * WAYPOINTS_PER_PART), 0))) == 255



def test_a_state_that_sets_what_its_flags_call_unknown_is_rejected():
    """Found by the mutation test: an armed bit without its known bit, or position bytes under
    an unknown position, would decode to a state that encodes to other bytes."""
    frame = bytearray(codec.encode(VehicleState(vehicle_id=0, x=None, y=None, yaw_deg=None, mode=Mode.MANUAL,
                                                armed=None), 1, 0, 0))
    flags_at = codec.HEADER_SIZE + 13
    armed_bit = bytearray(frame)
    armed_bit[flags_at] |= 1
    assert isinstance(codec.decode(bytes(armed_bit)), Rejection)
    stray_x = bytearray(frame)
    stray_x[codec.HEADER_SIZE + 5] = 0x80  # x = -0.0 under an unknown position
    assert isinstance(codec.decode(bytes(stray_x)), Rejection)
    assert isinstance(codec.decode(bytes(frame)), Frame)
