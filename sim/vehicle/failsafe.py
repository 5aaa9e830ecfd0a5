"""Failsafes, as Rover/fence.cpp and failsafe.cpp: a fence breach while armed takes
FENCE_ACTION; with FS_GCS_ENABLE, once heartbeats from MAV_GCS_SYSID (seen at least once)
stop for FS_GCS_TIMEOUT, and FS_TIMEOUT more, "GCS Failsafe" and FS_ACTION; not from HOLD
(unless FS_OPTIONS says so) or RTL; "GCS Failsafe Cleared" when they come back.
"""

from __future__ import annotations

from sim import ardupilot as ap
from sim.vehicle.common import AUTO, HOLD, MODES, RTL, log, mav


class Failsafe:
    """Fence breach and GCS failsafe actions. (A room of `sim.vehicle.RoverSim`.)"""

    def _failsafe_action(self, action: int, why: str) -> None:
        if action == ap.FS_NONE:
            return
        if action == ap.FS_TERMINATE:
            self.armed = False
            self._heartbeat_now = True
        elif action in (ap.FS_RTL, ap.FS_SMARTRTL):
            self._set_mode(RTL)  # no SmartRTL here: its fall-back, RTL
        else:
            self._set_mode(HOLD)
        log.warning("%s: mode %s", why, MODES.get(self.mode, self.mode))

    def _check_failsafes(self) -> None:
        # fence breach (Rover/fence.cpp): only armed, only on a new breach
        p = (self.body.x, self.body.y)
        breached = self._fence_enabled() and self._outside_fence(p)
        if breached and not self.fence_breached and self.armed:
            self._failsafe_action(int(self.param["FENCE_ACTION"]), "fence breached")
        self.fence_breached = breached
        # GCS failsafe (Rover.cpp gcs_failsafe_check, failsafe.cpp failsafe_trigger)
        enabled = self.param["FS_GCS_ENABLE"] != 0
        lost = (enabled and self.gcs_seen is not None
                and self.sim_time - self.gcs_seen >= self.param["FS_GCS_TIMEOUT"])
        if not lost:
            if self.failsafe_triggered:
                self._text(None, mav.MAV_SEVERITY_INFO, "GCS Failsafe Cleared")
            self.failsafe_since, self.failsafe_triggered = None, False
            return
        if self.failsafe_since is None:
            self.failsafe_since = self.sim_time
        in_hold_ok = int(self.param["FS_OPTIONS"]) & ap.FS_OPTION_ACTIVE_IN_HOLD
        if (not self.failsafe_triggered and self.sim_time - self.failsafe_since > self.param["FS_TIMEOUT"]
                and self.mode != RTL and (self.mode != HOLD or in_hold_ok)):
            self.failsafe_triggered = True
            self._text(None, mav.MAV_SEVERITY_WARNING, "GCS Failsafe")
            if self.mode == AUTO and self.param["FS_GCS_ENABLE"] == 2:
                self._text(None, mav.MAV_SEVERITY_WARNING, "Failsafe - Continuing Auto Mode")
            else:
                self._failsafe_action(int(self.param["FS_ACTION"]), "GCS failsafe")
