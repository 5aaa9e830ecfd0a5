"""A mission as an MCAP recording that Foxglove opens: its 3D and Map panels, and the raw channels.

Foxglove's well-known schemas (protobuf, written with Foxglove's SDK through
`groundstation.fleetview`; its 3D, Map and Log panels read them):

    /foxglove/scene       foxglove.SceneUpdate: the world (boundary, obstacles), vehicles,
                          units, line-of-sight links, and each repair's planned path with
                          its goal (a 1 m disc at the path's end: the decisions carry the
                          path, not the exact goal region)
    /foxglove/tf          foxglove.FrameTransform: world → vehicle/N, world → unit/N
    /foxglove/location    foxglove.LocationFix: latitude and longitude from the world's origin
    /foxglove/log         foxglove.Log: every daemon's log lines (stamped when the mission
                          read them, within a quarter second), then the mission's findings

These draw the true positions (the trace, every 0.5 s simulated) with each vehicle's last
reported yaw; links are the true lines of sight (within the mission's range).

Raw channels (message encoding "json", each with a JSON Schema):

    /vehicle/state        every VehicleState received: position, yaw, mode, order, seen sets
    /unit/beacon          every UnitBeacon received; x and y are null without a fix
    /truth/positions      the trace: every vehicle's and unit's true position per instant
    /truth/validity       the true validity per instant, with the units no vehicle saw
    /fleet/validity       every ValidityReport: initiator, valid, missing ids, messages, bytes
    /fleet/auction        AuctionCall / AuctionAward messages
    /fleet/repair         the rovers' repair decisions (event, unit, kind, winner, path, outcome)
    /fleet/progress       order progress of each rover
    /gs/decision          the ground-station service's decisions

Time bases: every message's log time and publish time are the mission's simulated time,
counted from 2026-01-01T00:00:00Z (`EPOCH_NS`), in nanoseconds: the instant the mission's
monitor received it, or the trace instant. The Foxglove messages' own timestamps are the same
number. In the raw channels' JSON, "t" is that simulated time in seconds; the wall-clock
times the senders put in their payloads are kept under their own names: "wall_time_s" (a
rover's repair decision, Unix seconds) and "time_ms" (a service decision, Unix ms).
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
        "t": {"type": "number"}, "unit_id": {"type": "integer"}, "x": _NUMBER, "y": _NUMBER,
        "fix": {"type": "integer"}, "accuracy_m": _NUMBER}},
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
        "cost": _NUMBER, "path": {"type": "array"}, "outcome": {"type": ["string", "null"]},
        "t": {"type": "number"}, "wall_time_s": _NUMBER}},
    "/fleet/progress": {"type": "object", "properties": {"sender": {"type": "integer"}}},
    "/gs/decision": {"type": "object", "properties": {"t": {"type": "number"}, "time_ms": {"type": "integer"}}},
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


def write_mcap(path: str, report, logs=()) -> str:
    """Write the recording of a `sim.mission.MissionReport` to `path`; returns the path.

    `logs`: the daemons' log lines as (simulated s, level, name, message), for /foxglove/log
    (`sim.mission_live.DaemonLogs.records`).
    """
    from mcap.writer import Writer

    from groundstation.fleetview import require_sdk

    require_sdk()  # before the file is created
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
            body = _plain(b)
            if not b.fix:  # a beacon without a fix has no position: 0.0 would be a place
                body["x"] = body["y"] = None
            messages.append((t, "/unit/beacon", {"t": t, **body}))
        for t, who, r in rec.reports:
            body = _plain(r)
            ids = roster.ids(r.missing)
            body["missing"] = sorted(ids) if ids is not None else []
            messages.append((t, "/fleet/validity", body))
        for t, who, m in rec.auction:
            messages.append((t, "/fleet/auction", {"type": type(m).__name__, "sender": who, **_plain(m)}))
        for t, who, d in rec.repairs:
            body = _plain(d)
            if "t" in body:  # the rover's wall clock
                body["wall_time_s"] = body.pop("t")
            messages.append((t, "/fleet/repair", {"vehicle": who, **body, "t": t}))
        for t, who, m in rec.progress:
            messages.append((t, "/fleet/progress", {"sender": who, **_plain(m)}))
        for t, d in rec.decisions:
            messages.append((t, "/gs/decision", {**_plain(d), "t": t}))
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
            stamp = stamp_ns(t)
            writer.add_message(channel_id=channels[topic], log_time=stamp, publish_time=stamp, sequence=seq,
                               data=json.dumps(body, default=str).encode())
        _write_foxglove(writer, report, logs)
        writer.finish()
    return path


def stamp_ns(t: float) -> int:
    """The recording's time of simulated second `t`: nanoseconds from EPOCH_NS (t < 0 → EPOCH_NS)."""
    return EPOCH_NS + int(round(max(t, 0.0) * 1e9)) if t == t else EPOCH_NS


def _write_foxglove(writer, report, logs=()) -> None:
    """The Foxglove channels (see the module docstring), in time order within each channel."""
    import bisect

    import shapely

    from groundstation.fleetview import FleetView, McapSink, Member, links_of
    from planning.loaders import load_world

    world = load_world(report.world)
    view = FleetView(world, McapSink(writer))
    view.world_scene(EPOCH_NS)
    rec = report.records
    yaws: dict[int, tuple[list[float], list[float | None]]] = {}
    for t, s in rec.states:
        times, values = yaws.setdefault(s.vehicle_id, ([], []))
        times.append(t)
        values.append(None if s.yaw_deg is None else float(s.yaw_deg))

    def yaw(vid: int, t: float):
        times, values = yaws.get(vid, ([], []))
        k = bisect.bisect_right(times, t) - 1
        return None if k < 0 or values[k] is None else values[k] * 3.141592653589793 / 180

    kinds = [("vehicle", v) for v in report.vehicle_ids] + [("unit", u) for u in report.unit_ids]
    events: list[tuple[float, int, object]] = []
    for k, t in enumerate(report.truth.times):
        events.append((float(t), 0, k))
    for t, who, d in rec.repairs:
        if isinstance(d.get("path"), list) and len(d["path"]) >= 1:
            events.append((t, 1, (who, d["path"])))
    events.sort(key=lambda e: (e[0], e[1]))
    for t, kind, what in events:
        if kind == 0:
            xy = report.trace[what]
            members = [Member(k, ident, float(xy[j, 0]), float(xy[j, 1]), yaw(ident, t) if k == "vehicle" else None)
                       for j, (k, ident) in enumerate(kinds) if xy[j, 0] == xy[j, 0]]
            view.members(stamp_ns(t), members, links_of(world, members, report.range))
        else:
            who, path = what
            end = path[-1]
            view.goal(stamp_ns(t), who, shapely.Point(end).buffer(1.0, quad_segs=4), path if len(path) > 1 else None)
    for t, level, name, message in sorted(logs, key=lambda r: r[0]):
        view.log(stamp_ns(t), level, name, message)
    end = stamp_ns(float(report.truth.times[-1])) if len(report.truth.times) else EPOCH_NS
    for problem in report.problems:
        view.log(end, "WARNING", "mission", str(problem))
    view.log(end, "INFO", "mission", f"network valid {report.valid_fraction:.1%} of the time; "
                                     f"{'succeeded' if report.success else 'did not succeed'}")
