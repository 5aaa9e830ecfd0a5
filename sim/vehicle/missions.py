"""The mission protocol, server side: MISSION_COUNT → MISSION_REQUEST_INT … → MISSION_ACK
(re-requests after a silence; a duplicate item is answered with the next request),
MISSION_REQUEST_LIST download, MISSION_CLEAR_ALL, MISSION_SET_CURRENT. Item 0 is home.
"""

from __future__ import annotations

import math
import time

from rover.autopilot import MissionItem
from sim.vehicle.common import AUTO, HOLD, _valid_latlon, log, mav
from sim.vehicle.endpoints import _Client


class MissionProtocol:
    """Mission upload, download, clear and set-current. (A room of `sim.vehicle.RoverSim`.)"""

    def _request(self, client: _Client, seq: int) -> None:
        self._reply(client, self.enc.mission_request_int_encode(
            client.parser_src[0], client.parser_src[1], seq, mav.MAV_MISSION_TYPE_MISSION))

    def _ack(self, client: _Client, result: int) -> None:
        self._reply(client, self.enc.mission_ack_encode(
            client.parser_src[0], client.parser_src[1], result, mav.MAV_MISSION_TYPE_MISSION))

    def _on_mission_count(self, client: _Client, msg) -> None:
        client.parser_src = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.count == 0:
            self.mission, self.current, self.mission_done = [], 0, False
            self._ack(client, mav.MAV_MISSION_ACCEPTED)
            return
        if msg.count > 700:
            self._ack(client, mav.MAV_MISSION_NO_SPACE)
            return
        self._rx = {"client": client, "count": msg.count, "items": [], "asked": time.monotonic(),
                    "retries": 0}
        self._request(client, 0)

    def _on_mission_item_int(self, client: _Client, msg, scale: float = 1e7) -> None:
        client.parser_src = (msg.get_srcSystem(), msg.get_srcComponent())
        rx = self._rx
        if rx is None or rx["client"] is not client:
            if self._last_upload == (client, msg.seq + 1):
                self._ack(client, mav.MAV_MISSION_ACCEPTED)  # our final ack was lost
            return
        expected = len(rx["items"])
        if msg.seq == expected:
            if msg.frame not in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                 mav.MAV_FRAME_GLOBAL_INT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                 mav.MAV_FRAME_MISSION):
                self._rx = None
                self._ack(client, mav.MAV_MISSION_UNSUPPORTED_FRAME)
                return
            if msg.seq > 0 and not (_valid_latlon(msg.x / scale, msg.y / scale)
                                    and math.isfinite(msg.z)):
                self._rx = None
                self._ack(client, mav.MAV_MISSION_INVALID_PARAM5_X)
                return
            rx["items"].append(MissionItem(msg.seq, msg.command, msg.frame, msg.x / scale,
                                     msg.y / scale, msg.z))
            rx["retries"] = 0
        if len(rx["items"]) == rx["count"]:
            items = rx["items"]
            items[0] = MissionItem(0, mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_FRAME_GLOBAL, *self.home)
            self.mission, self.current, self.mission_done = items, 1, False
            self._save_state()
            self._rx = None
            self._last_upload = (client, rx["count"])
            log.info("mission of %d items received", len(items))
            self._ack(client, mav.MAV_MISSION_ACCEPTED)
            return
        rx["asked"] = time.monotonic()
        self._request(client, len(rx["items"]))

    def _on_mission_item(self, client: _Client, msg) -> None:
        self._on_mission_item_int(client, msg, scale=1.0)

    def _upload_watchdog(self, now: float) -> None:
        rx = self._rx
        if rx is None or now - rx["asked"] < 0.3:
            return
        rx["retries"] += 1
        rx["asked"] = now
        if rx["retries"] > 20:
            log.warning("mission upload from %s abandoned", rx["client"].name)
            self._rx = None
            self._ack(rx["client"], mav.MAV_MISSION_OPERATION_CANCELLED)
            return
        self._request(rx["client"], len(rx["items"]))

    def _on_mission_request_list(self, client: _Client, msg) -> None:
        self._reply(client, self.enc.mission_count_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), len(self.mission),
            mav.MAV_MISSION_TYPE_MISSION))

    def _on_mission_request_int(self, client: _Client, msg) -> None:
        if not 0 <= msg.seq < len(self.mission):
            self._reply(client, self.enc.mission_ack_encode(
                msg.get_srcSystem(), msg.get_srcComponent(), mav.MAV_MISSION_INVALID_SEQUENCE,
                mav.MAV_MISSION_TYPE_MISSION))
            return
        it = self.mission[msg.seq]
        self._reply(client, self.enc.mission_item_int_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), it.seq,
            mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT if it.seq else mav.MAV_FRAME_GLOBAL,
            it.command, int(it.seq == self.current), 1, 0, 0, 0, 0,
            round(it.lat * 1e7), round(it.lon * 1e7), it.alt, mav.MAV_MISSION_TYPE_MISSION))

    _on_mission_request = _on_mission_request_int

    def _on_mission_clear_all(self, client: _Client, msg) -> None:
        self.mission, self.current, self.mission_done = [], 0, False
        if self.mode == AUTO:
            self._set_mode(HOLD)
        self._reply(client, self.enc.mission_ack_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), mav.MAV_MISSION_ACCEPTED,
            mav.MAV_MISSION_TYPE_MISSION))

    def _on_mission_set_current(self, client: _Client, msg) -> None:
        if 0 <= msg.seq < len(self.mission):
            self.current, self.mission_done = max(msg.seq, 1), False
            self._send_cur()
