"""The fleet in Foxglove's own message schemas, for recordings and a live WebSocket view.

Problem: Foxglove's 3D and Map panels draw only its well-known schemas. This module turns the
fleet's picture — the world, vehicles, units, line-of-sight links, goal regions and planned
paths, daemon logs — into those messages, built with Foxglove's Python SDK (`foxglove-sdk`,
its `foxglove.messages` classes and their protobuf encoding and schemas):

    /foxglove/scene      foxglove.SceneUpdate: entity "world" (boundary and obstacles as
                         outlines, obstacles filled), "vehicle/N" (a box and a heading
                         arrow, frame-locked to frame vehicle/N), "unit/N" (a sphere),
                         "links" (the line-of-sight links), "goal/N" (a vehicle's goal
                         region) and "path/N" (its planned path)
    /foxglove/tf         foxglove.FrameTransform: world → vehicle/N and world → unit/N
    /foxglove/location   foxglove.LocationFix: every member's latitude and longitude, from
                         the world's origin (frame_id says whose); only for worlds with one
    /foxglove/log        foxglove.Log: the daemons' log lines

Frames: "world" is the world's metric frame (x east, y north, metres; ENU yaw), the fixed
frame to choose in the 3D panel.

Time: every message's payload timestamp equals the log time it is written with; the caller
gives both as one number of nanoseconds (a recording: the mission's simulated time; the live
view: the wall clock). O(members + links + world vertices) per update.

Sinks: :class:`McapSink` writes into an open `mcap.writer.Writer` (beside other channels);
:class:`LiveSink` logs to a `foxglove.Context` that a WebSocket server (`start_live`) serves.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["FleetView", "McapSink", "LiveSink", "start_live", "TOPICS", "Member"]

TOPICS = {"scene": "/foxglove/scene", "tf": "/foxglove/tf", "location": "/foxglove/location",
          "log": "/foxglove/log"}

_VEHICLE = (0.15, 0.45, 0.9, 1.0)
_UNIT = (0.95, 0.55, 0.1, 1.0)
_OBSTACLE = (0.45, 0.45, 0.5, 0.6)
_BOUNDARY = (0.2, 0.2, 0.2, 1.0)
_LINK = (0.1, 0.75, 0.3, 0.9)
_GOAL = (0.9, 0.2, 0.6, 0.35)
_PATH = (0.9, 0.2, 0.6, 1.0)


@dataclass(frozen=True)
class Member:
    """A vehicle or unit at (x, y) with ENU yaw in radians (None: unknown)."""

    kind: str
    id: int
    x: float
    y: float
    yaw: float | None = None

    @property
    def frame(self) -> str:
        return f"{self.kind}/{self.id}"


def require_sdk() -> None:
    """SightlinkError (one line for a CLI) when Foxglove's SDK is not installed."""
    try:
        import foxglove  # noqa: F401
    except ImportError:
        from planning.errors import SightlinkError

        raise SightlinkError("Foxglove output needs Foxglove's SDK: pip install foxglove-sdk") from None


def _stamp(t_ns: int):
    from foxglove.messages import Timestamp

    return Timestamp(sec=int(t_ns // 1_000_000_000), nsec=int(t_ns % 1_000_000_000))


def _color(rgba):
    from foxglove.messages import Color

    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0):
    from foxglove.messages import Pose, Quaternion, Vector3

    return Pose(position=Vector3(x=x, y=y, z=z),
                orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))


def _points(xy: Iterable, z: float = 0.0):
    from foxglove.messages import Point3

    return [Point3(x=float(p[0]), y=float(p[1]), z=z) for p in xy]


def _outline(ring, rgba, thickness: float = 0.3, z: float = 0.0):
    from foxglove.messages import LinePrimitive, LinePrimitiveLineType

    xy = np.asarray(ring.coords, float)[:-1, :2]
    return LinePrimitive(type=LinePrimitiveLineType.LineLoop, pose=_pose(), thickness=thickness,
                         scale_invariant=False, points=_points(xy, z), color=_color(rgba))


def _fill(poly, rgba, z: float = 0.0):
    """The polygon as triangles (a constrained Delaunay triangulation, holes respected)."""
    import shapely
    from foxglove.messages import TriangleListPrimitive

    tris = shapely.constrained_delaunay_triangles(poly)
    pts = [c for t in getattr(tris, "geoms", []) for c in np.asarray(t.exterior.coords)[:3, :2]]
    return TriangleListPrimitive(pose=_pose(), points=_points(pts, z), color=_color(rgba))


class McapSink:
    """Writes the view's messages into an open `mcap.writer.Writer` (schemas registered once)."""

    def __init__(self, writer) -> None:
        self.writer = writer
        self.channels: dict[str, int] = {}
        self.sequence = 0

    def log(self, topic: str, msg, t_ns: int) -> None:
        if topic not in self.channels:
            schema = type(msg).get_schema()
            sid = self.writer.register_schema(name=schema.name, encoding=schema.encoding, data=bytes(schema.data))
            self.channels[topic] = self.writer.register_channel(topic=topic, message_encoding=schema.encoding,
                                                                schema_id=sid)
        self.writer.add_message(channel_id=self.channels[topic], log_time=t_ns, publish_time=t_ns,
                                sequence=self.sequence, data=bytes(msg.encode()))
        self.sequence += 1


class LiveSink:
    """Logs the view's messages to typed channels of a `foxglove.Context` (served live).

    The channels exist from the start, so a viewer can subscribe before the first message;
    the last `backlog` log lines are kept to replay to a viewer that subscribes later.
    """

    def __init__(self, context, backlog: int = 200) -> None:
        import collections

        import foxglove.channels as fc

        self.context = context
        kinds = {"scene": "SceneUpdate", "tf": "FrameTransform", "location": "LocationFix", "log": "Log"}
        self.channels: dict[str, object] = {TOPICS[k]: getattr(fc, f"{v}Channel")(TOPICS[k], context=context)
                                            for k, v in kinds.items()}
        self.logs: collections.deque = collections.deque(maxlen=backlog)

    def log(self, topic: str, msg, t_ns: int) -> None:
        import foxglove.channels as fc

        ch = self.channels.get(topic)
        if ch is None:
            ch = getattr(fc, f"{type(msg).__name__}Channel")(topic, context=self.context)
            self.channels[topic] = ch
        if topic == TOPICS["log"]:
            self.logs.append((msg, t_ns))
        ch.log(msg, log_time=t_ns)

    def replay_logs(self) -> None:
        """Send the kept log lines again (a viewer has just subscribed to them)."""
        ch = self.channels[TOPICS["log"]]
        for msg, t_ns in list(self.logs):
            ch.log(msg, log_time=t_ns)


class FleetView:
    """Builds Foxglove messages of the fleet and hands them to a sink (see the module docstring)."""

    def __init__(self, world, sink, *, obstacle_height: float = 3.0, world_every_s: float | None = None) -> None:
        self.world = world
        self.sink = sink
        self.height = float(obstacle_height)
        # a live view has no latched messages: a viewer that joins late gets the world again
        self.world_every_ns = None if world_every_s is None else int(world_every_s * 1e9)
        self._world_at: int | None = None

    # ------------------------------------------------------------------ scene
    def world_scene(self, t_ns: int) -> None:
        """The world once: boundary outline, obstacles outlined at ground and roof and filled."""
        from foxglove.messages import SceneEntity, SceneUpdate

        w = self.world
        lines = [_outline(w.boundary.exterior, _BOUNDARY, 0.4)]
        triangles = []
        for ob in w.obstacles:
            lines.append(_outline(ob.exterior, _OBSTACLE, 0.2))
            lines.append(_outline(ob.exterior, _OBSTACLE, 0.2, z=self.height))
            triangles.append(_fill(ob, _OBSTACLE, z=self.height))
        self._world_at = t_ns
        entity = SceneEntity(timestamp=_stamp(t_ns), frame_id="world", id="world", frame_locked=False,
                             lines=lines, triangles=triangles,
                             metadata=[_kv("name", w.name), _kv("obstacles", str(len(w.obstacles)))])
        self.sink.log(TOPICS["scene"], SceneUpdate(entities=[entity]), t_ns)

    def members(self, t_ns: int, members: Sequence[Member], links: Iterable[tuple[Member, Member]] = ()) -> None:
        """Where the vehicles and units are, and which pairs see each other."""
        from foxglove.messages import (ArrowPrimitive, CubePrimitive, FrameTransform, LinePrimitive,
                                       LinePrimitiveLineType, Quaternion, SceneEntity, SceneUpdate,
                                       SpherePrimitive, TextPrimitive, Vector3)

        if self.world_every_ns is not None and (self._world_at is None or t_ns - self._world_at >= self.world_every_ns):
            self.world_scene(t_ns)
        stamp = _stamp(t_ns)
        entities = []
        for m in members:
            yaw = m.yaw if m.yaw is not None and math.isfinite(m.yaw) else 0.0
            self.sink.log(TOPICS["tf"], FrameTransform(
                timestamp=stamp, parent_frame_id="world", child_frame_id=m.frame,
                translation=Vector3(x=float(m.x), y=float(m.y), z=0.0),
                rotation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))), t_ns)
            label = TextPrimitive(pose=_pose(z=1.8), billboard=True, font_size=14.0, scale_invariant=True,
                                  color=_color(_VEHICLE if m.kind == "vehicle" else _UNIT), text=m.frame)
            if m.kind == "vehicle":
                body = dict(cubes=[CubePrimitive(pose=_pose(z=0.4), size=Vector3(x=1.0, y=0.7, z=0.8),
                                                 color=_color(_VEHICLE))],
                            arrows=[ArrowPrimitive(pose=_pose(z=0.9), shaft_length=1.2, shaft_diameter=0.15,
                                                   head_length=0.5, head_diameter=0.4, color=_color(_VEHICLE))]
                            if m.yaw is not None else [])
            else:
                body = dict(spheres=[SpherePrimitive(pose=_pose(z=0.5), size=Vector3(x=0.8, y=0.8, z=0.8),
                                                     color=_color(_UNIT))])
            entities.append(SceneEntity(timestamp=stamp, frame_id=m.frame, id=m.frame, frame_locked=True,
                                        texts=[label], **body))
        pairs = [(a, b) for a, b in links]
        entities.append(SceneEntity(timestamp=stamp, frame_id="world", id="links", frame_locked=False, lines=[
            LinePrimitive(type=LinePrimitiveLineType.LineList, pose=_pose(), thickness=0.15, scale_invariant=False,
                          points=_points([p for a, b in pairs for p in ((a.x, a.y), (b.x, b.y))], 0.6),
                          color=_color(_LINK))] if pairs else []))
        self.sink.log(TOPICS["scene"], SceneUpdate(entities=entities), t_ns)
        self.locations(t_ns, members)

    def locations(self, t_ns: int, members: Sequence[Member]) -> None:
        """Each member's fix from the world's origin (nothing for a world without one)."""
        from foxglove.messages import LocationFix, LocationFixPositionCovarianceType

        origin = self.world.origin
        if origin is None or not members:
            return
        geo = self.world.to_geo(np.array([[m.x, m.y] for m in members], float))
        stamp = _stamp(t_ns)
        for m, (lat, lon) in zip(members, geo):
            heading = (math.pi / 2 - m.yaw) % (2 * math.pi) if m.yaw is not None and math.isfinite(m.yaw) else None
            fix = dict(heading=heading) if heading is not None else {}
            self.sink.log(TOPICS["location"], LocationFix(
                timestamp=stamp, frame_id=m.frame, latitude=float(lat), longitude=float(lon),
                altitude=float(origin.alt), color=_color(_VEHICLE if m.kind == "vehicle" else _UNIT),
                # the schema wants the 3 × 3 matrix even when it is unknown
                position_covariance=[0.0] * 9,
                position_covariance_type=LocationFixPositionCovarianceType.Unknown, **fix), t_ns)

    def goal(self, t_ns: int, vehicle: int, region=None, path: Sequence[Sequence[float]] | None = None) -> None:
        """A vehicle's goal region (a shapely polygon) and planned path, replacing earlier ones."""
        from foxglove.messages import LinePrimitive, LinePrimitiveLineType, SceneEntity, SceneUpdate

        stamp = _stamp(t_ns)
        entities = []
        if region is not None and not region.is_empty:
            from planning.world import polygons_of

            polys = polygons_of(region)
            entities.append(SceneEntity(timestamp=stamp, frame_id="world", id=f"goal/{vehicle}", frame_locked=False,
                                        triangles=[_fill(p, _GOAL, z=0.05) for p in polys],
                                        lines=[_outline(p.exterior, _PATH, 0.15, z=0.05) for p in polys]))
        if path is not None and len(path) >= 2:
            entities.append(SceneEntity(timestamp=stamp, frame_id="world", id=f"path/{vehicle}", frame_locked=False,
                                        lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose(),
                                                             thickness=0.25, scale_invariant=False,
                                                             points=_points(path, 0.3), color=_color(_PATH))]))
        if entities:
            self.sink.log(TOPICS["scene"], SceneUpdate(entities=entities), t_ns)

    # ------------------------------------------------------------------ logs
    def log(self, t_ns: int, level: str, name: str, message: str) -> None:
        """One daemon log line; `level` is a `logging` level name (DEBUG ... CRITICAL)."""
        from foxglove.messages import Log, LogLevel

        levels = {"DEBUG": LogLevel.Debug, "INFO": LogLevel.Info, "WARNING": LogLevel.Warning,
                  "ERROR": LogLevel.Error, "CRITICAL": LogLevel.Fatal}
        self.sink.log(TOPICS["log"], Log(timestamp=_stamp(t_ns), level=levels.get(level.upper(), LogLevel.Unknown),
                                         message=message, name=name, file="", line=0), t_ns)


def _kv(key: str, value: str):
    from foxglove.messages import KeyValuePair

    return KeyValuePair(key=key, value=value)


def members_of(states: Mapping[int, object], beacons: Mapping[int, object]) -> list[Member]:
    """Members from the newest VehicleState per vehicle and UnitBeacon per unit; a vehicle
    without a position and a unit without a fix are left out (they are nowhere known)."""
    out = []
    for vid, s in sorted(states.items()):
        if s.x is not None and s.y is not None and math.isfinite(s.x) and math.isfinite(s.y):
            yaw = math.radians(s.yaw_deg) if s.yaw_deg is not None else None
            out.append(Member("vehicle", int(vid), float(s.x), float(s.y), yaw))
    for uid, b in sorted(beacons.items()):
        if getattr(b, "fix", 1) and math.isfinite(b.x) and math.isfinite(b.y):
            out.append(Member("unit", int(uid), float(b.x), float(b.y)))
    return out


def links_of(world, members: Sequence[Member], range_m: float | None = None) -> list[tuple[Member, Member]]:
    """The line-of-sight links among `members` (vehicle–vehicle and vehicle–unit), one LoS batch."""
    from planning.visibility import visible_pairs

    pairs = [(a, b) for i, a in enumerate(members) for b in members[i + 1:]
             if a.kind == "vehicle" or b.kind == "vehicle"]
    if not pairs:
        return []
    p = np.array([[a.x, a.y] for a, _ in pairs], float)
    q = np.array([[b.x, b.y] for _, b in pairs], float)
    ok = visible_pairs(world, p, q, sight_range=range_m)
    return [pr for pr, k in zip(pairs, ok) if k]


def start_live(world, port: int, host: str = "127.0.0.1", name: str = "sightlink"):
    """A Foxglove WebSocket server on host:port (loopback by default) and a view feeding it.

    Returns ``(server, view)``; call ``server.stop()`` when done. Raises SightlinkError when
    the port cannot be served.
    """
    require_sdk()
    import foxglove

    from planning.errors import SightlinkError

    context = foxglove.Context()
    sink = LiveSink(context)
    view = FleetView(world, sink, world_every_s=10.0)

    class OnSubscribe(foxglove.ServerListener):
        # nothing is latched on the wire: a new viewer gets the world and the recent log lines
        def on_subscribe(self, client, channel) -> None:
            try:
                if channel.topic == TOPICS["scene"]:
                    view.world_scene(now_ns())
                elif channel.topic == TOPICS["log"]:
                    sink.replay_logs()
            except Exception:  # noqa: BLE001 - a viewer must not break the service
                pass

    try:
        server = foxglove.start_server(name=name, host=host, port=port, context=context,
                                       server_listener=OnSubscribe())
    except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types
        raise SightlinkError(f"--foxglove {port}: cannot serve on {host}:{port} ({exc})") from None
    view.world_scene(now_ns())
    return server, view


def now_ns() -> int:
    """The wall clock in nanoseconds: the live view's time base."""
    return time.time_ns()


class LiveFleet:
    """The live view of a running fleet: the newest state of each vehicle and beacon of each
    unit, drawn at most every `period_s` (wall clock), orders' paths, and log records.

    `state` / `beacon` / `orders` are called by the service for what it has accepted (already
    authenticated); `handler()` is a `logging.Handler` that sends log records to /foxglove/log.
    """

    def __init__(self, view: FleetView, range_m: float | None = None, period_s: float = 0.5) -> None:
        self.view = view
        self.range_m = range_m
        self.period_ns = int(period_s * 1e9)
        self.states: dict[int, object] = {}
        self.beacons: dict[int, object] = {}
        self._drawn = 0

    def state(self, message) -> None:
        self.states[int(message.vehicle_id)] = message
        self._maybe_draw()

    def beacon(self, message) -> None:
        self.beacons[int(message.unit_id)] = message
        self._maybe_draw()

    def _maybe_draw(self) -> None:
        t = now_ns()
        if t - self._drawn < self.period_ns:
            return
        self._drawn = t
        members = members_of(self.states, self.beacons)
        self.view.members(t, members, links_of(self.view.world, members, self.range_m))

    def orders(self, orders: Sequence[Mapping]) -> None:
        """The paths and goals of a decision's orders (`{"vehicle", "goal", "waypoints"}`)."""
        import shapely

        t = now_ns()
        for o in orders:
            v = int(o["vehicle"])
            start = self.states.get(v)
            path = [list(w) for w in o.get("waypoints", [])]
            if start is not None and start.x is not None and start.y is not None:
                path = [[float(start.x), float(start.y)], *path]
            self.view.goal(t, v, shapely.Point(o["goal"]).buffer(1.0, quad_segs=4), path if len(path) > 1 else None)

    def handler(self):
        import logging

        view = self.view

        class ToFoxglove(logging.Handler):
            def emit(self, record: logging.LogRecord) -> None:
                if record.name.startswith("foxglove"):  # the SDK's own lines: no loop through it
                    return
                try:
                    view.log(int(record.created * 1e9), record.levelname, record.name, record.getMessage())
                except Exception:  # noqa: BLE001 - a log line must never take the service down
                    self.handleError(record)

        return ToFoxglove()
