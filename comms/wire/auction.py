"""Bodies of the repair auction's messages (`comms.auction`): call (type 10), bid (11),
award (12) and answer (13), each headed by the auctioneer, the event and the unit.

    AuctionCall   <H I H H H                              12 bytes
    AuctionBid    <H I H B f                              13 bytes
    AuctionAward  <H I H B H f H                          17 bytes
    AuctionAnswer <H I H B                                9 bytes

Costs are float32 metres in 0..MAX_COST_M; bidding and answer windows are > 0; an award names
a winner exactly when it is AWARDED. O(1) per message.
"""

from __future__ import annotations

import struct

from comms.messages import NO_WINNER, AuctionAnswer, AuctionAward, AuctionBid, AuctionCall, AwardKind
from comms.wire.fields import MAX_COST_M, CodecError, Rejection, bad, check_uint, cost_ok, f32, need
from comms.wire.registry import BodyCodec

_CALL = struct.Struct("<HIHHH")
_BID = struct.Struct("<HIHBf")
_AWARD = struct.Struct("<HIHBHfH")
_ANSWER = struct.Struct("<HIHB")


def _event_head(m) -> tuple[int, int, int]:
    return (check_uint(m.auctioneer, 16, "auctioneer"), check_uint(m.event, 32, "event"),
            check_uint(m.unit, 16, "unit"))


def _encode_call(m: AuctionCall) -> bytes:
    if m.bid_ms < 1:
        raise CodecError(f"bid window must be >= 1 ms, got {m.bid_ms!r}")
    return _CALL.pack(*_event_head(m), check_uint(m.roster_digest, 16, "roster digest"),
                      check_uint(m.bid_ms, 16, "bid window"))


def _check_cost(value: float) -> float:
    cost = f32(value, "cost")
    if not cost_ok(cost):
        raise CodecError(f"cost must be in 0..{MAX_COST_M:g} m, got {value!r}")
    return cost


def _encode_bid(m: AuctionBid) -> bytes:
    cost = _check_cost(m.cost) if m.can_help else 0.0
    return _BID.pack(*_event_head(m), int(bool(m.can_help)), cost)


def _encode_award(m: AuctionAward) -> bytes:
    cost = _check_cost(m.cost)
    return _AWARD.pack(*_event_head(m), int(AwardKind(m.kind)), check_uint(m.winner, 16, "winner"), cost,
                       check_uint(m.answer_ms, 16, "answer window"))


def _encode_answer(m: AuctionAnswer) -> bytes:
    return _ANSWER.pack(*_event_head(m), int(bool(m.accept)))


def _decode_call(body: bytes) -> AuctionCall | Rejection:
    if (r := need(body, _CALL.size, "auction call")) is not None:
        return r
    call = AuctionCall(*_CALL.unpack(body))
    if call.bid_ms == 0:
        return bad("auction call: no bidding window")
    return call


def _decode_bid(body: bytes) -> AuctionBid | Rejection:
    if (r := need(body, _BID.size, "auction bid")) is not None:
        return r
    auctioneer, event, unit, can_help, cost = _BID.unpack(body)
    if can_help > 1 or not cost_ok(cost):
        return bad(f"auction bid: flag {can_help} or cost {cost:g} out of range")
    return AuctionBid(auctioneer, event, unit, bool(can_help), cost)


def _decode_award(body: bytes) -> AuctionAward | Rejection:
    if (r := need(body, _AWARD.size, "auction award")) is not None:
        return r
    auctioneer, event, unit, kind, winner, cost, answer_ms = _AWARD.unpack(body)
    if kind not in AwardKind._value2member_map_ or not cost_ok(cost):
        return bad(f"auction award: kind {kind} or cost {cost:g} out of range")
    if (kind == AwardKind.AWARDED) != (winner != NO_WINNER) or \
            kind == AwardKind.AWARDED and winner != auctioneer and answer_ms == 0:
        return bad("auction award: winner or answer window out of range")
    return AuctionAward(auctioneer, event, unit, AwardKind(kind), winner, cost, answer_ms)


def _decode_answer(body: bytes) -> AuctionAnswer | Rejection:
    if (r := need(body, _ANSWER.size, "auction answer")) is not None:
        return r
    auctioneer, event, unit, accept = _ANSWER.unpack(body)
    if accept > 1:
        return bad("auction answer: accept flag out of range")
    return AuctionAnswer(auctioneer, event, unit, bool(accept))


CODECS = (BodyCodec(10, AuctionCall, _encode_call, _decode_call), BodyCodec(11, AuctionBid, _encode_bid, _decode_bid),
          BodyCodec(12, AuctionAward, _encode_award, _decode_award),
          BodyCodec(13, AuctionAnswer, _encode_answer, _decode_answer))
