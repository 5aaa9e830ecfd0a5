"""The geofence: polygon inclusion/exclusion and circles uploaded over the mission protocol
with mission type FENCE (and downloadable), active with FENCE_ENABLE (plus the FENCE_RADIUS
circle when FENCE_TYPE has it). Simple avoidance (AVOID_ENABLE bit 0) slows the vehicle to
stop FENCE_MARGIN short of the fence ahead. O(fence vertices) per check.
"""

from __future__ import annotations

import math

from sim import ardupilot as ap
from sim.vehicle.common import _valid_latlon, log, mav
from sim.vehicle.endpoints import _Client


class Geofence:
    """Fence upload and download, the breach test, avoidance's speed limit. (A room of `sim.vehicle.RoverSim`.)"""

    def _fence_reply(self, client: _Client, msg, kind: str, *args) -> None:
        self._reply(client, getattr(self.enc, kind + "_encode")(
            msg.get_srcSystem(), msg.get_srcComponent(), *args, mav.MAV_MISSION_TYPE_FENCE))

    def _on_fence(self, client: _Client, msg) -> None:
        kind = msg.get_type()
        if kind == "MISSION_COUNT":
            if msg.count == 0:
                self._set_fence([])
                self._fence_reply(client, msg, "mission_ack", mav.MAV_MISSION_ACCEPTED)
                return
            self._fence_rx = {"client": client, "count": msg.count, "items": []}
            self._fence_reply(client, msg, "mission_request_int", 0)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            rx = getattr(self, "_fence_rx", None)
            if rx is None or rx["client"] is not client:
                return
            if msg.seq == len(rx["items"]):
                allowed = ap.FENCE_VERTEX_COMMANDS + ap.FENCE_CIRCLE_COMMANDS + (
                    mav.MAV_CMD_NAV_FENCE_RETURN_POINT,)
                scale = 1e7 if kind == "MISSION_ITEM_INT" else 1.0
                if msg.command not in allowed or not _valid_latlon(msg.x / scale, msg.y / scale):
                    self._fence_rx = None
                    self._fence_reply(client, msg, "mission_ack", mav.MAV_MISSION_INVALID)
                    return
                rx["items"].append((msg.command, msg.param1, msg.x / scale, msg.y / scale))
            if len(rx["items"]) < rx["count"]:
                self._fence_reply(client, msg, "mission_request_int", len(rx["items"]))
                return
            self._fence_rx = None
            ok = self._set_fence(rx["items"])
            self._fence_reply(client, msg, "mission_ack",
                              mav.MAV_MISSION_ACCEPTED if ok else mav.MAV_MISSION_INVALID)
        elif kind == "MISSION_REQUEST_LIST":
            self._fence_reply(client, msg, "mission_count", len(self.fence_items))
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if not 0 <= msg.seq < len(self.fence_items):
                self._fence_reply(client, msg, "mission_ack", mav.MAV_MISSION_INVALID_SEQUENCE)
                return
            command, p1, lat, lon = self.fence_items[msg.seq]
            self._fence_reply(client, msg, "mission_item_int", msg.seq, mav.MAV_FRAME_GLOBAL,
                              command, 0, 1, p1, 0, 0, 0, round(lat * 1e7), round(lon * 1e7), 0.0)
        elif kind == "MISSION_CLEAR_ALL":
            self._set_fence([])
            self._fence_reply(client, msg, "mission_ack", mav.MAV_MISSION_ACCEPTED)

    def _set_fence(self, items: list) -> bool:
        """Store a fence if its polygons are whole (each vertex says its polygon's size)."""
        fence = ap.Fence()
        i = 0
        while i < len(items):
            command, p1, lat, lon = items[i]
            local = tuple(float(v) for v in self.origin.from_geo((lat, lon))[0])
            if command in ap.FENCE_VERTEX_COMMANDS:
                n = int(p1)
                group = items[i:i + n]
                if n < 3 or len(group) < n or any(g[0] != command or int(g[1]) != n for g in group):
                    return False
                poly = [tuple(float(v) for v in self.origin.from_geo((g[2], g[3]))[0]) for g in group]
                (fence.inclusions if command == ap.FENCE_VERTEX_COMMANDS[0] else fence.exclusions).append(poly)
                i += n
                continue
            if command in ap.FENCE_CIRCLE_COMMANDS:
                if not p1 > 0:
                    return False
                (fence.circles_in if command == ap.FENCE_CIRCLE_COMMANDS[0] else fence.circles_out).append((local, float(p1)))
            i += 1
        self.fence_items, self.fence = list(items), fence
        self._save_state()
        log.info("fence of %d items", len(items))
        return True

    def _fence_enabled(self) -> bool:
        return self.param["FENCE_ENABLE"] == 1

    def _outside_fence(self, p: tuple[float, float]) -> bool:
        kinds = int(self.param["FENCE_TYPE"])
        if kinds & ap.FENCE_TYPE_POLYGON and self.fence.breached(p):
            return True
        return bool(kinds & ap.FENCE_TYPE_CIRCLE) and math.hypot(*p) > self.param["FENCE_RADIUS"]

    def _fence_speed_limit(self) -> float:
        """Simple avoidance (AVOID_ENABLE bit 0): stop FENCE_MARGIN short of the fence ahead."""
        if not (self._fence_enabled() and int(self.param["AVOID_ENABLE"]) & 1):
            return math.inf
        p = (self.body.x, self.body.y)
        ahead = (math.sin(self.body.heading), math.cos(self.body.heading))
        distance = math.inf
        kinds = int(self.param["FENCE_TYPE"])
        if kinds & ap.FENCE_TYPE_POLYGON:
            distance = self.fence.distance_ahead(p, ahead)
        if kinds & ap.FENCE_TYPE_CIRCLE:
            distance = min(distance, ap.ray_to_circle(p, ahead, (0.0, 0.0), self.param["FENCE_RADIUS"]))
        room = distance - self.param["FENCE_MARGIN"]
        return math.sqrt(2.0 * 0.5 * self.params.max_accel * max(0.0, room))
