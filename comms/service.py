"""What every fleet daemon shares with its service manager and its configuration file.

The rover and unit daemons sit side by side above `comms` (DESIGN.md's layers: neither
imports the other), so what both need lives here:

- `Notifier`: sd_notify(3) without libsystemd (READY, WATCHDOG, STATUS, STOPPING datagrams
  to $NOTIFY_SOCKET), for units of Type=notify with a watchdog;
- `check_table`, `strings`, `positive`: the checks of a parsed TOML table, worded alike in
  every daemon ("<file>: <section>.<key>: ..."), through the caller's `fail(key, message)`
  that builds the exception;
- `toml_value`, `toml_text`: a configuration file written back as TOML (each daemon's
  `config_text`, for the simulator and the tests that start daemons).

O(1) per notification; O(keys) per table.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import socket
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

#: builds the exception for a bad key: fail(key, message)
Fail = Callable[[str, str], Exception]


class Notifier:
    """sd_notify(3) without libsystemd: datagrams of `KEY=VALUE` lines to $NOTIFY_SOCKET.

    A path starting with '@' is in the abstract namespace. Without NOTIFY_SOCKET (not run by
    systemd) every call does nothing. The watchdog interval is half of $WATCHDOG_USEC, when
    $WATCHDOG_PID is unset or names this process.
    """

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self._address = ("\0" + path[1:]) if path.startswith("@") else path
        self._sock: socket.socket | None = None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        self.watchdog_interval: float | None = None
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_interval = int(usec) / 2e6

    def notify(self, *lines: str) -> bool:
        if not self._address:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            # never block the loop: a receiver that does not read must not stall the daemon
            self._sock.sendto("\n".join(lines).encode(), self._address)
            return True
        except BlockingIOError:
            log.warning("sd_notify: %r is not reading; dropped %s", self._address, lines)
            return False
        except OSError as exc:
            log.warning("sd_notify to %r failed: %s", self._address, exc)
            return False

    async def watchdog(self, alive: Callable[[], float], slack_s: float) -> None:
        """Send WATCHDOG=1 every `watchdog_interval` while `alive()` (the monotonic time the
        daemon's main loop last went round) is within two intervals plus `slack_s`: a stuck
        daemon stops pinging and systemd restarts it. Returns at once without a watchdog."""
        interval = self.watchdog_interval
        if interval is None:
            return
        while True:
            if time.monotonic() - alive() < 2 * interval + slack_s:
                self.notify("WATCHDOG=1")
            await asyncio.sleep(interval)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def check_table(table: dict, schema: dict[str, type | tuple[type, ...]], prefix: str, fail: Fail) -> None:
    """Every key of `table` is in `schema` and of its type (a bool is no int or float)."""
    for key, value in table.items():
        if key not in schema:
            raise fail(prefix + key, f"unknown key (known: {', '.join(schema)})")
        expected = schema[key] if isinstance(schema[key], tuple) else (schema[key],)
        ok = isinstance(value, expected) and not (isinstance(value, bool) and bool not in expected)
        if not ok:
            names = " or ".join(t.__name__ for t in expected)
            raise fail(prefix + key, f"expected {names.replace('str', 'a string').replace('list', 'a list')}, "
                                     f"got {value!r}")


def strings(value: list, key: str, fail: Fail) -> list[str]:
    if not all(isinstance(v, str) for v in value):
        raise fail(key, "expected a list of strings")
    return value


def positive(value: Any, key: str, fail: Fail, zero: bool = False):
    """`value` if it is finite and > 0 (>= 0 with `zero`)."""
    if not math.isfinite(value) or value < 0 or (value == 0 and not zero):
        raise fail(key, f"must be {'>= 0' if zero else '> 0'}, got {value!r}")
    return value


def toml_value(v: Any) -> str:
    """One TOML value: booleans, strings (a JSON string is a valid TOML basic string), lists, numbers."""
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return repr(v)


def toml_text(top: dict[str, Any], tables: dict[str, dict[str, Any] | None]) -> str:
    """A TOML document: the `top` keys, then one [table] per non-empty entry (None values left out)."""
    lines = [f"{k} = {toml_value(v)}" for k, v in top.items() if v is not None]
    for name, table in tables.items():
        if table is not None:
            lines += ["", f"[{name}]", *(f"{k} = {toml_value(v)}" for k, v in table.items() if v is not None)]
    return "\n".join(lines) + "\n"
