"""What every fleet daemon shares with its service manager.

The rover and unit daemons sit side by side above `comms` (DESIGN.md's layers: neither
imports the other), so what both need lives here (their configuration's checks are in
`comms.daemonconfig`):

- `Notifier`: sd_notify(3) without libsystemd (READY, WATCHDOG, STATUS, STOPPING datagrams
  to $NOTIFY_SOCKET), for units of Type=notify with a watchdog.

O(1) per notification.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import time
from collections.abc import Callable

log = logging.getLogger(__name__)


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

