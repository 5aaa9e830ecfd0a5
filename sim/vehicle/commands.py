"""Boot, modes and commands: INITIALISING for the boot time, then INITIAL_MODE; SET_MODE and
DO_SET_MODE; arming (refused without a position estimate in modes that need one, unless
forced); COMMAND_LONG → COMMAND_ACK; GUIDED position targets; and the dispatch of every
message to the room that handles it.
"""

from __future__ import annotations

from rover.autopilot import FORCE_ARM_MAGIC
from sim import ardupilot as ap
from sim.vehicle.common import (ARMS_WITHOUT_POSITION, AUTO, GUIDED, INITIALISING, MANUAL, MODES, RTL, _valid_latlon,
                                _whole, log, mav)
from sim.vehicle.endpoints import _Client


class Commands:
    """Boot, modes, arming, COMMAND_LONG, GUIDED targets, message dispatch. (A room of `sim.vehicle.RoverSim`.)"""

    def _boot(self) -> None:
        """INITIALISING for `boot_time` simulated seconds, then INITIAL_MODE (MANUAL)."""
        if self.mode == INITIALISING and self.sim_time >= self.boot_time:
            mode = int(self.param["INITIAL_MODE"])
            self.mode = mode if mode in MODES else MANUAL
            self._heartbeat_now = True
            log.info("initialised; mode %s", MODES[self.mode])
            pending, self._pending = self._pending, []
            for client, msg in pending:
                if client in self.clients:
                    self._dispatch(client, msg)

    def _set_mode(self, mode: int) -> int:
        if mode not in MODES or self.mode == INITIALISING:
            return mav.MAV_RESULT_FAILED
        if mode == AUTO and len(self.mission) <= 1:
            return mav.MAV_RESULT_FAILED  # ArduPilot: "no mission"
        if mode == AUTO and (self.mode != AUTO or self.mission_done):
            if self.mission_done or not 1 <= self.current < len(self.mission):
                self.current = 1
            self.mission_done = False
        if mode == GUIDED and self.mode != GUIDED:
            self.target = None  # hold where it is until told where to go

        if mode != self.mode:
            log.info("mode %s -> %s", MODES[self.mode], MODES[mode])
        self.mode = mode
        self._heartbeat_now = True
        return mav.MAV_RESULT_ACCEPTED

    def _handle(self, client: _Client, msg) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if self._is_gcs(msg.get_srcSystem()):
                self.gcs_seen = self.sim_time
        elif kind in ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET"):
            getattr(self, "_on_" + kind.lower())(client, msg)
        elif kind == "REQUEST_DATA_STREAM":
            rate = msg.req_message_rate if msg.start_stop else 0
            for stream, names in ap.STREAMS.items():
                if msg.req_stream_id in (mav.MAV_DATA_STREAM_ALL, stream):
                    for name in names:
                        client.rates[name] = float(rate)
                        client.next_at.pop(name, None)
        elif kind == "SETUP_SIGNING":
            self._setup_signing(client, msg)
        elif kind == "COMMAND_LONG":
            result = self._command(client, msg)
            self._reply(client, self.enc.command_ack_encode(msg.command, result, 0, 0,
                                                            msg.get_srcSystem(),
                                                            msg.get_srcComponent()))
        elif kind == "SET_MODE":
            if msg.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                self._set_mode(msg.custom_mode)
        elif kind == "SET_POSITION_TARGET_GLOBAL_INT":
            uses_position = not msg.type_mask & (mav.POSITION_TARGET_TYPEMASK_X_IGNORE
                                                 | mav.POSITION_TARGET_TYPEMASK_Y_IGNORE)
            frames = (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT,
                      mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
            lat, lon = msg.lat_int / 1e7, msg.lon_int / 1e7
            if (self.mode == GUIDED and uses_position and msg.coordinate_frame in frames
                    and _valid_latlon(lat, lon)):
                x, y = self.origin.from_geo((lat, lon))[0]
                self.target = (float(x), float(y))
                # AR_WPNav: the leg starts where the vehicle is; reached is judged afresh
                self.guided_origin = (self.body.x, self.body.y)
                self.guided_reached = False
                log.info("guided target %.1f, %.1f", x, y)
        elif kind in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST",
                      "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_CLEAR_ALL",
                      "MISSION_SET_CURRENT"):
            mission_type = getattr(msg, "mission_type", 0)
            if mission_type == mav.MAV_MISSION_TYPE_MISSION:
                getattr(self, "_on_" + kind.lower())(client, msg)
            elif mission_type == mav.MAV_MISSION_TYPE_FENCE:
                self._on_fence(client, msg)

    def _command(self, client: _Client, msg) -> int:
        cmd = msg.command
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            flags = _whole(msg.param1)
            if flags < 0 or not flags & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mav.MAV_RESULT_UNSUPPORTED
            return self._set_mode(_whole(msg.param2))
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            force = _whole(msg.param2) == FORCE_ARM_MAGIC
            if msg.param1 == 1.0:
                if not force and self.mode not in ARMS_WITHOUT_POSITION and not self._estimate():
                    self._text(client, mav.MAV_SEVERITY_CRITICAL, "Arm: Need Position Estimate")
                    return mav.MAV_RESULT_FAILED
                self.armed = True
            elif msg.param1 == 0.0:
                self.armed = False
            else:
                return mav.MAV_RESULT_DENIED
            self._heartbeat_now = True
            log.info("%s", "armed" if self.armed else "disarmed")
            return mav.MAV_RESULT_ACCEPTED
        if cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self._set_mode(RTL)
        if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = ap.MESSAGE_IDS.get(_whole(msg.param1))
            if name is None:
                return mav.MAV_RESULT_FAILED
            interval = msg.param2  # µs; 0 = the default rate, -1 = off
            client.rates[name] = (ap.DEFAULT_RATES[name] if interval == 0 else
                                  0.0 if interval < 0 else 1e6 / interval)
            client.next_at.pop(name, None)
            return mav.MAV_RESULT_ACCEPTED
        if cmd == mav.MAV_CMD_MISSION_START:
            first = _whole(msg.param1)
            if 1 <= first < len(self.mission):
                self.current = first
                self.mission_done = False
            return self._set_mode(AUTO)
        if cmd == mav.MAV_CMD_DO_SET_MISSION_CURRENT:
            seq = _whole(msg.param1)
            if not 0 <= seq < len(self.mission):
                return mav.MAV_RESULT_DENIED
            self.current, self.mission_done = max(seq, 1), False
            return mav.MAV_RESULT_ACCEPTED
        return mav.MAV_RESULT_UNSUPPORTED

    def _is_gcs(self, sysid: int) -> bool:
        """GCS::sysid_is_gcs: MAV_GCS_SYSID, or the range up to MAV_GCS_SYSID_HI."""
        low, high = int(self.param["MAV_GCS_SYSID"]), int(self.param["MAV_GCS_SYSID_HI"])
        return sysid == low if high <= low else low <= sysid <= high
