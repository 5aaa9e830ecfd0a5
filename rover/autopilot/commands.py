"""Commands: COMMAND_LONG with its acknowledgement, modes, arming, GUIDED targets.

Each command returns once the autopilot has acknowledged it (and, for a mode or arming
change, once a HEARTBEAT shows it) or raises a typed `AutopilotError`. Commands are
serialised (one at a time). Every call takes an optional `ticket`
(`rover.autopilot.link.Ticket`): once it is cancelled nothing more of that call is sent
and a retry loop (arming) stops at once.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Sequence

from pymavlink.dialects.v20 import ardupilotmega as mav

from comms.messages import Mode
from planning.errors import SightlinkError
from planning.world import Origin
from rover.autopilot.errors import AutopilotTimeout, Cancelled, CommandRejected, enum_name
from rover.autopilot.link import MavLink, Ticket
from rover.autopilot.telemetry import TelemetryService, mode_name

log = logging.getLogger(__name__)

#: SET_POSITION_TARGET_*: use x/y position only. Bits set = ignored: z (bit 2), velocity
#: (3-5), acceleration (6-8), yaw (10), yaw rate (11); bit 9 (force) clear. This is
#: ArduPilot Rover's documented "use position" mask, 0b1101_1111_1100.
TYPE_MASK_POSITION_ONLY = (
    mav.POSITION_TARGET_TYPEMASK_Z_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_VX_IGNORE | mav.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_AX_IGNORE | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
assert TYPE_MASK_POSITION_ONLY == 0x0DFC

#: param2 of MAV_CMD_COMPONENT_ARM_DISARM that skips the pre-arm checks
FORCE_ARM_MAGIC = 21196


def finite(values: Sequence[float], what: str) -> None:
    if not all(math.isfinite(float(v)) for v in values):
        raise SightlinkError(f"{what} {tuple(values)} has a non-finite number")


class Commands:
    """COMMAND_LONG and what is built on it."""

    def __init__(self, link: MavLink, telemetry: TelemetryService, lock: threading.RLock, *,
                 origin: Origin | None, command_timeout: float, command_retries: int,
                 target_component: int = 1) -> None:
        self._link = link
        self._telemetry = telemetry
        self._lock = lock
        self.origin = origin
        self.command_timeout = float(command_timeout)
        self.command_retries = int(command_retries)
        self.target_component = target_component

    def target_system(self) -> int:
        sid = self._telemetry.state.system_id
        return 1 if sid is None else sid

    def command_long(self, command: int, *params: float, timeout: float | None = None,
                     retries: int | None = None, ticket: Ticket | None = None) -> None:
        """Send COMMAND_LONG and wait for its COMMAND_ACK.

        Re-sent (confirmation 1, 2, ...) when no ack arrives within `timeout`;
        MAV_RESULT_IN_PROGRESS extends the wait. Raises `CommandRejected` for any other
        result than ACCEPTED and `AutopilotTimeout` when every attempt went unanswered.
        """
        if len(params) > 7:
            raise ValueError("COMMAND_LONG takes at most 7 parameters")
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        timeout = self.command_timeout if timeout is None else timeout
        retries = self.command_retries if retries is None else retries
        name = enum_name("MAV_CMD", command)
        with self._lock, self._link.subscribe({"COMMAND_ACK"}) as acks:
            started = time.monotonic()
            for confirmation in range(retries + 1):
                self._link.send("command_long_send", self.target_system(), self.target_component,
                                command, min(confirmation, 255), *p, ticket=ticket)
                deadline = time.monotonic() + timeout
                while (remaining := deadline - time.monotonic()) > 0:
                    try:
                        ack = acks.get(timeout=remaining)
                    except queue.Empty:
                        break
                    if ack.command != command:
                        continue
                    if ack.result == mav.MAV_RESULT_IN_PROGRESS:
                        deadline = time.monotonic() + timeout
                        continue
                    if ack.result == mav.MAV_RESULT_ACCEPTED:
                        return
                    raise CommandRejected(command, ack.result, self._telemetry.recent_text(started))
                log.info("no COMMAND_ACK for %s (attempt %d)", name, confirmation + 1)
        raise AutopilotTimeout(f"COMMAND_ACK for {name}", timeout * (retries + 1))

    def set_mode(self, mode: int, *, timeout: float | None = None, ticket: Ticket | None = None) -> None:
        """Change the custom mode (DO_SET_MODE), then wait until a HEARTBEAT shows it."""
        mode = int(mode)
        self.command_long(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode, ticket=ticket)
        self._telemetry.wait(lambda s: s.mode == mode,
                             self._telemetry.link_timeout if timeout is None else timeout,
                             f"a HEARTBEAT in mode {mode_name(mode)}", ticket)

    def arm(self, *, force: bool = False, retry_for: float = 0.0, ticket: Ticket | None = None) -> None:
        """Arm the motors and wait until a HEARTBEAT shows it.

        ArduPilot refuses while its pre-arm checks fail (e.g. "Need Position Estimate"
        for tens of seconds after boot); `retry_for` seconds keeps asking once a second
        (and stops at once when `ticket` is cancelled).
        """
        deadline = time.monotonic() + retry_for
        while True:
            try:
                self.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, FORCE_ARM_MAGIC if force else 0,
                                  ticket=ticket)
                break
            except CommandRejected as exc:
                if time.monotonic() + 1.0 > deadline:
                    raise
                log.info("arming refused (%s); retrying", exc)
                if ticket is None:
                    time.sleep(1.0)
                elif ticket.wait(1.0):
                    raise Cancelled("arming stopped: its task was cancelled") from None
        self._telemetry.wait(lambda s: bool(s.armed), self._telemetry.link_timeout,
                             "a HEARTBEAT showing the vehicle armed", ticket)

    def disarm(self, *, force: bool = False) -> None:
        """Disarm and wait until a HEARTBEAT shows it."""
        self.command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_ARM_MAGIC if force else 0)
        self._telemetry.wait(lambda s: s.armed is False, self._telemetry.link_timeout,
                             "a HEARTBEAT showing the vehicle disarmed")

    def goto(self, lat: float, lon: float, alt: float = 0.0, *, ticket: Ticket | None = None) -> None:
        """Drive to (lat, lon) in GUIDED (switching to GUIDED first if needed).

        ArduPilot does not acknowledge SET_POSITION_TARGET_GLOBAL_INT; watch the state (it
        sends MISSION_ITEM_REACHED once within WP_RADIUS of the target).
        """
        finite((lat, lon, alt), "target")
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise SightlinkError(f"target ({lat}, {lon}) is not a latitude/longitude")
        if self._telemetry.state.mode != Mode.GUIDED:
            self.set_mode(Mode.GUIDED, ticket=ticket)
        self._link.send("set_position_target_global_int_send", self._link.time_boot_ms(),
                        self.target_system(), self.target_component,
                        mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, TYPE_MASK_POSITION_ONLY,
                        round(lat * 1e7), round(lon * 1e7), float(alt),
                        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, ticket=ticket)
