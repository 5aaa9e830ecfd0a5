"""What the vehicle says without being asked: HEARTBEAT at 1 Hz (and at once after a mode
or arming change), and the telemetry streams at each client's own rate (ArduPilot's rates
are per channel; 1 Hz until REQUEST_DATA_STREAM or SET_MESSAGE_INTERVAL asks otherwise),
all in simulated time; STATUSTEXT. O(clients × streams) per tick.
"""

from __future__ import annotations

import math

from sim.vehicle.common import AUTO, GUIDED, INITIALISING, RTL, _wrap, mav
from sim.vehicle.endpoints import _Client


class Streams:
    """HEARTBEAT, telemetry streams per client, STATUSTEXT. (A room of `sim.vehicle.RoverSim`.)"""

    def _boot_ms(self) -> int:
        return int(self.sim_time * 1000) & 0xFFFFFFFF

    def _send_hb(self) -> None:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode in (AUTO, GUIDED, RTL):
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        state = (mav.MAV_STATE_BOOT if self.mode == INITIALISING else
                 mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY)
        self._broadcast(self.enc.heartbeat_encode(
            mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, state))

    def _send_streams(self, now: float) -> None:
        """Each client gets each message at its own rate (ArduPilot's rates are per channel)."""
        built: dict[str, object] = {}
        for client in list(self.clients):
            for name, rate in client.rates.items():
                if rate <= 0 or now < client.next_at.get(name, 0.0):
                    continue
                client.next_at[name] = max(now, client.next_at.get(name, now)) + 1.0 / rate
                if client.next_at[name] < now:  # fell behind: do not burst to catch up
                    client.next_at[name] = now + 1.0 / rate
                if name not in built:
                    built[name] = getattr(self, "_msg_" + name.lower())()
                self._reply(client, built[name])
                if client not in self.clients:
                    break

    def _msg_global_position_int(self):
        lat, lon = self.origin.to_geo((self.body.x, self.body.y))[0]
        hdg = math.degrees(self.body.heading) % 360.0
        ve = self.body.speed * math.sin(self.body.heading)
        vn = self.body.speed * math.cos(self.body.heading)
        return self.enc.global_position_int_encode(
            self._boot_ms(), round(lat * 1e7), round(lon * 1e7), round(self.home[2] * 1000), 0,
            round(vn * 100), round(ve * 100), 0, round(hdg * 100) % 36000)

    def _msg_attitude(self):
        return self.enc.attitude_encode(self._boot_ms(), 0.0, 0.0, _wrap(self.body.heading), 0.0,
                                        0.0, self.body.yaw_rate)

    def _msg_vfr_hud(self):
        hdg = math.degrees(self.body.heading) % 360.0
        return self.enc.vfr_hud_encode(0.0, abs(self.body.speed), round(hdg) % 360,
                                       round(100 * abs(self.body.speed) / self.params.max_speed),
                                       self.home[2], 0.0)

    def _msg_sys_status(self):
        sensors = mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        volts = 10.5 + 2.1 * self.battery
        amps = 0.5 + 2.0 * abs(self.body.speed)
        return self.enc.sys_status_encode(
            sensors, sensors, sensors, 100, round(volts * 1000), round(amps * 100),
            round(self.battery * 100), 0, 0, 0, 0, 0, 0)

    def _msg_system_time(self):
        return self.enc.system_time_encode(int((self.utc_start + self.sim_time) * 1e6), self._boot_ms())

    def _msg_gps_raw_int(self):
        lat, lon = self.origin.to_geo((self.body.x, self.body.y))[0]
        fix = mav.GPS_FIX_TYPE_3D_FIX if self._estimate() else mav.GPS_FIX_TYPE_NO_FIX
        return self.enc.gps_raw_int_encode(
            int(self.sim_time * 1e6), fix, round(lat * 1e7), round(lon * 1e7),
            round(self.home[2] * 1000), 100, 100, round(abs(self.body.speed) * 100),
            round(math.degrees(self.body.heading) % 360.0 * 100) % 36000, 10)

    def _msg_fence_status(self):
        return self.enc.fence_status_encode(int(self.fence_breached), 0,
                                            mav.FENCE_BREACH_BOUNDARY if self.fence_breached else 0,
                                            0)

    def _msg_ekf_status_report(self):
        return self.enc.ekf_status_report_encode(self._ekf_flags(), 0, 0, 0, 0, 0)

    def _estimate(self) -> bool:
        """A position estimate, as Rover's ekf_position_ok() wants (after `--arm-delay`)."""
        return self.mode != INITIALISING and self.sim_time >= self.arm_delay

    def _ekf_flags(self) -> int:
        """EKF_STATUS_REPORT flags: a full estimate once the position estimate is there."""
        if not self._estimate():
            return mav.EKF_ATTITUDE | mav.EKF_CONST_POS_MODE
        return (mav.EKF_ATTITUDE | mav.EKF_VELOCITY_HORIZ | mav.EKF_VELOCITY_VERT
                | mav.EKF_POS_HORIZ_REL | mav.EKF_POS_HORIZ_ABS | mav.EKF_POS_VERT_ABS
                | mav.EKF_PRED_POS_HORIZ_REL | mav.EKF_PRED_POS_HORIZ_ABS)

    def _msg_mission_current(self):
        state = mav.MISSION_STATE_NO_MISSION if len(self.mission) <= 1 else (
            mav.MISSION_STATE_COMPLETE if self.mission_done else
            mav.MISSION_STATE_ACTIVE if self.mode == AUTO else mav.MISSION_STATE_PAUSED)
        return self.enc.mission_current_encode(self.current, max(len(self.mission) - 1, 0), state)

    def _send_cur(self) -> None:
        self._broadcast(self._msg_mission_current())

    def _send_pos(self) -> None:
        for name in ("GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD"):
            self._broadcast(getattr(self, "_msg_" + name.lower())())

    def _send_sys(self) -> None:
        for name in ("SYS_STATUS", "EKF_STATUS_REPORT"):
            self._broadcast(getattr(self, "_msg_" + name.lower())())

    def _text(self, client: _Client | None, severity: int, text: str) -> None:
        msg = self.enc.statustext_encode(severity, text.encode()[:50])
        if client is None:
            self._broadcast(msg)
        else:
            self._reply(client, msg)
