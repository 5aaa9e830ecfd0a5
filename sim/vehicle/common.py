"""What every room of the rover simulator shares: its modes, message sets and small helpers."""

from __future__ import annotations

import logging
import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from comms.messages import Mode

#: one logger for the whole simulator, as when it was one module
log = logging.getLogger("sim.vehicle")
mav = mavlink

#: the modes this simulator flies; ArduPilot refuses the others as unsupported
MODES = {m.value: m.name for m in (Mode.MANUAL, Mode.HOLD, Mode.AUTO, Mode.RTL, Mode.GUIDED)}
MANUAL, HOLD, AUTO, RTL, GUIDED = Mode.MANUAL, Mode.HOLD, Mode.AUTO, Mode.RTL, Mode.GUIDED
#: modes ArduPilot Rover arms in without a position estimate (Rover/mode.h, requires_position()
#: false; AP_Arming_Rover::gps_checks skips the estimate for them)
ARMS_WITHOUT_POSITION = frozenset({MANUAL, HOLD})
INITIALISING = 16  # ArduPilot Rover's mode number while it boots; never settable
#: unsigned messages ArduPilot still takes once signing is on (GCS_Signing.cpp accept_list)
UNSIGNED_OK = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO})
MISSION_MESSAGES = frozenset({"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM",
                              "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"})


def _whole(value: float) -> int:
    """A float command parameter as an int; -1 (invalid everywhere here) when not whole."""
    return int(value) if math.isfinite(value) and value == int(value) else -1


def _valid_latlon(lat: float, lon: float) -> bool:
    return math.isfinite(lat) and math.isfinite(lon) and abs(lat) < 90.0 and abs(lon) <= 180.0


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi
