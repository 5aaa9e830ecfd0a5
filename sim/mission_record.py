"""A mission as an MCAP recording that Foxglove opens: JSON messages with JSON schemas.

Topics (message encoding "json", each with a JSON Schema):

    /vehicle/state        every VehicleState received: position, yaw, mode, order, seen sets
    /unit/beacon          every UnitBeacon received
    /truth/positions      the trace: every vehicle's and unit's true position per instant
    /truth/validity       the true validity per instant, with the units no vehicle saw
    /fleet/validity       every ValidityReport: initiator, valid, missing ids, messages, bytes
    /fleet/auction        AuctionCall / AuctionAward messages
    /fleet/repair         the rovers' repair decisions (event, unit, kind, winner, path, outcome)
    /fleet/progress       order progress of each rover
    /gs/decision          the ground-station service's decisions

Log times are the mission's simulated time from 2026-01-01T00:00:00Z (nanoseconds).
O(messages) to write.
"""

from __future__ import annotations

import enum
import json
from dataclasses import asdict, is_dataclass

from comms.protocol import Roster

EPOCH_NS = 1_767_225_600 * 10**9  # 2026-01-01T00:00:00Z

_NUMBER = {"type": ["number", "null"]}
_IDS = {"type": "array", "items": {"type": "integer"}}
SCHEMAS: dict[str, dict] = {
    "/vehicle/state": {"type": "object", "properties": {
        "vehicle_id": {"type": "integer"}, "x": _NUMBER, "y": _NUMBER, "yaw_deg": _NUMBER, "mode": {"type": "string"},
        "armed": {"type": ["boolean", "null"]}, "order_id": {"type": "integer"}, "seen_vehicles": _IDS,
        "seen_units": _IDS}},
    "/unit/beacon": {"type": "object", "properties": {
        "unit_id": {"type": "integer"}, "x": _NUMBER, "y": _NUMBER, "fix": {"type": "integer"},
        "accuracy_m": _NUMBER}},
    "/truth/positions": {"type": "object", "properties": {
        "t": {"type": "number"}, "members": {"type": "array", "items": {"type": "object", "properties": {
            "kind": {"type": "string"}, "id": {"type": "integer"}, "x": _NUMBER, "y": _NUMBER}}}}},
    "/truth/validity": {"type": "object", "properties": {
        "t": {"type": "number"}, "valid": {"type": "boolean"}, "relay_connected": {"type": "boolean"},
        "uncovered_units": _IDS}},
    "/fleet/validity": {"type": "object", "properties": {
        "initiator": {"type": "integer"}, "round_id": {"type": "integer"}, "valid": {"type": "boolean"},
        "missing": _IDS, "messages": {"type": "integer"}, "bytes_sent": {"type": "integer"},
        "duration_ms": {"type": "integer"}}},
    "/fleet/auction": {"type": "object", "properties": {"type": {"type": "string"}, "sender": {"type": "integer"}}},
    "/fleet/repair": {"type": "object", "properties": {
        "vehicle": {"type": "integer"}, "event": {}, "unit": {}, "kind": {"type": "string"}, "winner": {},
        "cost": _NUMBER, "path": {"type": "array"}, "outcome": {"type": ["string", "null"]}}},
    "/fleet/progress": {"type": "object", "properties": {"sender": {"type": "integer"}}},
    "/gs/decision": {"type": "object"},
}


def _plain(value):
    if isinstance(value, enum.Enum):
        return value.name
    if isinstance(value, bytes):
        return value.hex()
    if is_dataclass(value):
        return {k: _plain(v) for k, v in asdict(value).items()}
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, float) and value != value:
        return None
    return value


def write_mcap(path: str, report) -> str:
    """Write the recording of a `sim.mission.MissionReport` to `path`; returns the path."""
    from mcap.writer import Writer

    rec = report.records
    roster = Roster(tuple(report.vehicle_ids), tuple(report.unit_ids))
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="", library="sightlink")
        channels = {}
        for topic, schema in SCHEMAS.items():
            sid = writer.register_schema(name=topic.strip("/").replace("/", "."), encoding="jsonschema",
                                         data=json.dumps({"title": topic, **schema}).encode())
            channels[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        messages: list[tuple[float, str, dict]] = []
        for t, s in rec.states:
            messages.append((t, "/vehicle/state", _plain(s)))
        for t, b in rec.beacons:
            messages.append((t, "/unit/beacon", _plain(b)))
        for t, who, r in rec.reports:
            body = _plain(r)
            ids = roster.ids(r.missing)
            body["missing"] = sorted(ids) if ids is not None else []
            messages.append((t, "/fleet/validity", body))
        for t, who, m in rec.auction:
            messages.append((t, "/fleet/auction", {"type": type(m).__name__, "sender": who, **_plain(m)}))
        for t, who, d in rec.repairs:
            messages.append((t, "/fleet/repair", {"vehicle": who, **_plain(d)}))
        for t, who, m in rec.progress:
            messages.append((t, "/fleet/progress", {"sender": who, **_plain(m)}))
        for t, d in rec.decisions:
            messages.append((t, "/gs/decision", _plain(d)))
        n = len(report.vehicle_ids)
        members = [("vehicle", v) for v in report.vehicle_ids] + [("unit", u) for u in report.unit_ids]
        truth = report.truth
        for k, t in enumerate(truth.times):
            xy = report.trace[k]
            messages.append((float(t), "/truth/positions", {"t": float(t), "members": [
                {"kind": kind, "id": ident, "x": _plain(float(xy[j, 0])), "y": _plain(float(xy[j, 1]))}
                for j, (kind, ident) in enumerate(members)]}))
            messages.append((float(t), "/truth/validity", {
                "t": float(t), "valid": bool(truth.valid[k]), "relay_connected": bool(truth.relay_connected[k]),
                "uncovered_units": list(truth.uncovered[k])}))
        messages.sort(key=lambda m: m[0])
        for seq, (t, topic, body) in enumerate(messages):
            stamp = EPOCH_NS + int(max(t, 0.0) * 1e9) if t == t else EPOCH_NS
            writer.add_message(channel_id=channels[topic], log_time=stamp, publish_time=stamp, sequence=seq,
                               data=json.dumps(body, default=str).encode())
        writer.finish()
    return path
