"""The parameter protocol: PARAM_REQUEST_READ / PARAM_SET, answered by PARAM_VALUE.

ArduPilot answers a read of a parameter it has with PARAM_VALUE and says nothing about one
it does not have, so a name that stays unanswered after the retries is reported as missing
(None), not as an error. A set is confirmed by the PARAM_VALUE echo with the new value.
Names are at most 16 characters.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Iterable

from pymavlink.dialects.v20 import ardupilotmega as mav

from planning.errors import SightlinkError
from rover.autopilot.commands import Commands
from rover.autopilot.errors import AutopilotError, AutopilotTimeout
from rover.autopilot.link import MavLink

log = logging.getLogger(__name__)


def _name(raw) -> str:
    text = raw.decode(errors="replace") if isinstance(raw, (bytes, bytearray)) else str(raw)
    return text.rstrip("\x00")


def _check_name(name: str) -> str:
    if not (0 < len(name) <= 16) or not name.isascii():
        raise SightlinkError(f"a parameter name is 1..16 ASCII characters, got {name!r}")
    return name


class Params:
    """Read and write the autopilot's parameters."""

    def __init__(self, link: MavLink, commands: Commands, lock: threading.RLock, *,
                 timeout: float = 1.0, retries: int = 3) -> None:
        self._link = link
        self._commands = commands
        self._lock = lock
        self.timeout = float(timeout)
        self.retries = int(retries)

    def get_many(self, names: Iterable[str], *, timeout: float | None = None,
                 retries: int | None = None) -> dict[str, float | None]:
        """Values of `names`; None for a parameter the autopilot does not have."""
        wanted = [_check_name(n) for n in names]
        timeout = self.timeout if timeout is None else timeout
        retries = self.retries if retries is None else retries
        got: dict[str, float | None] = {}
        tgt, comp = self._commands.target_system(), self._commands.target_component
        with self._lock, self._link.subscribe({"PARAM_VALUE"}) as inbox:
            for _ in range(retries + 1):
                missing = [n for n in wanted if n not in got]
                if not missing:
                    break
                for n in missing:
                    self._link.send("param_request_read_send", tgt, comp, n.encode(), -1)
                deadline = time.monotonic() + timeout
                while (remaining := deadline - time.monotonic()) > 0 and any(n not in got for n in wanted):
                    try:
                        msg = inbox.get(timeout=remaining)
                    except queue.Empty:
                        break
                    name = _name(msg.param_id)
                    if name in wanted and math.isfinite(msg.param_value):
                        got[name] = float(msg.param_value)
        return {n: got.get(n) for n in wanted}

    def get(self, name: str, **kwargs) -> float | None:
        return self.get_many([name], **kwargs)[name]

    def set(self, name: str, value: float, *, timeout: float | None = None) -> None:
        """PARAM_SET, confirmed by the PARAM_VALUE echo. Raises AutopilotTimeout / AutopilotError."""
        _check_name(name)
        value = float(value)
        if not math.isfinite(value):
            raise SightlinkError(f"parameter {name}: value must be finite, got {value}")
        timeout = self.timeout if timeout is None else timeout
        tgt, comp = self._commands.target_system(), self._commands.target_component
        with self._lock, self._link.subscribe({"PARAM_VALUE"}) as inbox:
            for _ in range(self.retries + 1):
                self._link.send("param_set_send", tgt, comp, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32)
                deadline = time.monotonic() + timeout
                while (remaining := deadline - time.monotonic()) > 0:
                    try:
                        msg = inbox.get(timeout=remaining)
                    except queue.Empty:
                        break
                    if _name(msg.param_id) != name:
                        continue
                    if math.isclose(msg.param_value, value, rel_tol=1e-6, abs_tol=1e-6):
                        log.info("parameter %s = %g", name, value)
                        return
                    raise AutopilotError(f"parameter {name}: the autopilot kept {msg.param_value:g}, "
                                         f"not {value:g}")
        raise AutopilotTimeout(f"PARAM_VALUE for {name}", timeout * (self.retries + 1))
