"""Bodies of the validity protocol's messages (Algorithm 4, `comms.validity`): query (type
7), reply (8) and report (9), each a fixed head and a bitmap over the roster that fills the
rest of the body.

    ValidityQuery  <H I H H B + visited bitmap            11 + ≤ 29 bytes
    ValidityReply  <H I H B H I + members bitmap          15 + ≤ 25 bytes
    ValidityReport <H I H B H I I + missing bitmap        19 + ≤ 21 bytes

Counters saturate at their field's top. O(body) per message.
"""

from __future__ import annotations

import struct

from comms.messages import ReplyKind, ValidityQuery, ValidityReply, ValidityReport
from comms.wire.fields import MAX_BODY, CodecError, Rejection, bad, check_uint, need
from comms.wire.registry import BodyCodec

_QUERY = struct.Struct("<HIHHB")
_REPLY = struct.Struct("<HIHBHI")
_REPORT = struct.Struct("<HIHBHII")


def _bitmap(bits: bytes, room: int, what: str) -> bytes:
    bits = bytes(bits)
    if len(bits) > room:
        raise CodecError(f"{what} of {len(bits)} bytes does not fit a frame (at most {room})")
    return bits


def _encode_query(m: ValidityQuery) -> bytes:
    head = _QUERY.pack(check_uint(m.initiator, 16, "initiator"), check_uint(m.round_id, 32, "round"),
                       check_uint(m.roster_digest, 16, "roster digest"),
                       check_uint(m.budget_ms, 16, "budget"), check_uint(m.hops_left, 8, "hops left"))
    return head + _bitmap(m.visited, MAX_BODY - _QUERY.size, "visited bitmap")


def _encode_reply(m: ValidityReply) -> bytes:
    head = _REPLY.pack(check_uint(m.initiator, 16, "initiator"), check_uint(m.round_id, 32, "round"),
                       check_uint(m.roster_digest, 16, "roster digest"), int(ReplyKind(m.kind)),
                       min(check_uint(m.messages, 64, "messages"), 0xFFFF),
                       min(check_uint(m.bytes_sent, 64, "bytes"), 0xFFFFFFFF))
    return head + _bitmap(m.members, MAX_BODY - _REPLY.size, "members bitmap")


def _encode_report(m: ValidityReport) -> bytes:
    head = _REPORT.pack(check_uint(m.initiator, 16, "initiator"), check_uint(m.round_id, 32, "round"),
                        check_uint(m.roster_digest, 16, "roster digest"), int(bool(m.valid)),
                        min(check_uint(m.messages, 64, "messages"), 0xFFFF),
                        min(check_uint(m.bytes_sent, 64, "bytes"), 0xFFFFFFFF),
                        min(check_uint(m.duration_ms, 64, "duration"), 0xFFFFFFFF))
    return head + _bitmap(m.missing, MAX_BODY - _REPORT.size, "missing bitmap")


def _decode_query(body: bytes) -> ValidityQuery | Rejection:
    if (r := need(body, _QUERY.size, "validity query", exact=False)) is not None:
        return r
    query = ValidityQuery(*_QUERY.unpack_from(body), visited=body[_QUERY.size:])
    if query.budget_ms == 0:
        return bad("validity query: no time to answer")
    return query


def _decode_reply(body: bytes) -> ValidityReply | Rejection:
    if (r := need(body, _REPLY.size, "validity reply", exact=False)) is not None:
        return r
    initiator, round_id, digest, kind, messages, sent = _REPLY.unpack_from(body)
    if kind not in ReplyKind._value2member_map_:
        return bad(f"validity reply: kind {kind}")
    return ValidityReply(initiator, round_id, digest, ReplyKind(kind), body[_REPLY.size:], messages, sent)


def _decode_report(body: bytes) -> ValidityReport | Rejection:
    if (r := need(body, _REPORT.size, "validity report", exact=False)) is not None:
        return r
    initiator, round_id, digest, valid, messages, sent, duration = _REPORT.unpack_from(body)
    if valid > 1:
        return bad("validity report: valid flag out of range")
    return ValidityReport(initiator, round_id, digest, bool(valid), body[_REPORT.size:], messages, sent, duration)


CODECS = (BodyCodec(7, ValidityQuery, _encode_query, _decode_query),
          BodyCodec(8, ValidityReply, _encode_reply, _decode_reply),
          BodyCodec(9, ValidityReport, _encode_report, _decode_report))
