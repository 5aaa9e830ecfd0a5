"""comms.codec's registry: every message type has one code, and its frame goes through the one registry."""

from __future__ import annotations

import re
import typing

import pytest

from comms import codec
from comms.messages import (
    AuctionAnswer, AuctionAward, AuctionBid, AuctionCall, AwardKind, Message, Mode, OrderAck, OrderPart,
    OrderProgress, OrderRefusal, ProgressStatus, RefusalReason, ReplyKind, UnitBeacon, ValidityQuery, ValidityReply,
    ValidityReport, VehicleState,
)
from comms.wire import auction, orders, states, validity
from comms.wire.registry import BodyCodec, Registry

#: one message of every type, with values that exercise its optional parts
EXAMPLES = [
    VehicleState(3, 10.5, -4.25, 90.0, Mode.GUIDED, True, 1.0, 0.5, 80, 12.6, order_id=7, seen_vehicles=(1, 2),
                 seen_units=(101,)),
    UnitBeacon(101, 1.5, 2.5, 4, 0.35, 3),
    OrderPart(9, 3, 1_700_000_060_000, 1, 2, ((1.0, 2.0), (3.0, 4.0))),
    OrderAck(9, 3, 2, 2, True),
    OrderProgress(9, 3, ProgressStatus.EN_ROUTE, 1, 4, 12.5),
    OrderRefusal(9, 3, RefusalReason.EXPIRED, 2),
    ValidityQuery(1, 5, 0xBEEF, 1500, 3, b"\x05"),
    ValidityReply(1, 5, 0xBEEF, ReplyKind.REPORT, b"\x07", 4, 120),
    ValidityReport(1, 5, 0xBEEF, False, b"\x02", 9, 300, 250),
    AuctionCall(2, 11, 101, 0xBEEF, 1500),
    AuctionBid(2, 11, 101, True, 17.5),
    AuctionAward(2, 11, 101, AwardKind.AWARDED, 3, 17.5, 800),
    AuctionAnswer(2, 11, 101, True),
]


def test_every_message_type_has_one_code_and_an_example_here():
    kinds = set(typing.get_args(Message))
    assert {type(m) for m in EXAMPLES} == kinds
    assert {row.cls for row in codec.REGISTRY} == kinds
    codes = [row.code for row in codec.REGISTRY]
    assert len(codes) == len(set(codes)) == len(kinds) and all(0 < c < 256 for c in codes)
    assert codec.TYPE_CODES == {row.cls: row.code for row in codec.REGISTRY}


def test_the_codes_are_the_ones_the_frame_layout_documents():
    documented = {name: int(code) for name, code in re.findall(r"^    (\w+)\s+\((\d+)\)", codec.__doc__, re.M)}
    assert documented == {cls.__name__: code for cls, code in codec.TYPE_CODES.items()}


@pytest.mark.parametrize("message", EXAMPLES, ids=lambda m: type(m).__name__)
def test_every_type_round_trips_through_its_registry_row(message):
    row = codec.REGISTRY.of_class(type(message))
    data = codec.encode(message, 0x1234, 77, 1_700_000_000_000)
    assert data[1] == row.code and codec.type_of(row.code) is type(message)
    assert data[codec.HEADER_SIZE:] == row.encode(message)  # the frame's body is the family's own
    assert row.decode(data[codec.HEADER_SIZE:]) == message
    assert codec.decode(data) == codec.Frame(0x1234, 77, 1_700_000_000_000, message)


def test_a_family_cannot_take_a_code_or_a_class_twice():
    with pytest.raises(ValueError, match="type code 1 given to both"):
        Registry(states.CODECS, (BodyCodec(1, OrderAck, lambda m: b"", lambda b: None),))
    with pytest.raises(ValueError, match="VehicleState has two type codes"):
        Registry(states.CODECS, (BodyCodec(99, VehicleState, lambda m: b"", lambda b: None),))
    with pytest.raises(ValueError, match="does not fit"):
        Registry((BodyCodec(256, OrderAck, lambda m: b"", lambda b: None),))
    # the families as the codec joins them do not collide
    assert len(Registry(states.CODECS, orders.CODECS, validity.CODECS, auction.CODECS)) == len(codec.REGISTRY)


def test_an_unregistered_code_or_class_is_refused():
    assert codec.type_of(200) is None
    data = bytearray(codec.encode(EXAMPLES[3], 1, 1, 1))
    data[1] = 200
    assert codec.decode(bytes(data)).reason == codec.RejectReason.UNKNOWN_TYPE
    with pytest.raises(codec.CodecError, match="cannot encode"):
        codec.encode(object(), 1, 1, 1)
