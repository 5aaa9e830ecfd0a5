"""Dropped frames, counted per reason and logged as a rate-limited summary: the one drop
counter of every receiver (`comms.auth.Verifier` counts into it; a daemon shares one).

A flood of forged or replayed frames must not flood the log: each drop is counted (and
logged at debug level), and at most one warning line per `interval_s` sums up what was
dropped since the last one ("dropped 20975 frames in 10.0 s: bad signature 20970, replay 5").
"""

from __future__ import annotations

import collections
import logging

log = logging.getLogger(__name__)


class Drops:
    def __init__(self, interval_s: float = 10.0, logger: logging.Logger = log) -> None:
        self.interval_s = interval_s
        self.log = logger
        self.totals: collections.Counter[str] = collections.Counter()
        self._window: collections.Counter[str] = collections.Counter()
        self._since: float | None = None  # when the last summary was logged
        self._last_line = -float("inf")

    @property
    def total(self) -> int:
        return sum(self.totals.values())

    def __getitem__(self, reason: str) -> int:
        return self.totals[reason]

    def items(self):
        return self.totals.items()

    def values(self):
        return self.totals.values()

    def __repr__(self) -> str:
        return f"Drops({dict(self.totals)})"

    def count(self, reason: str, detail: str = "") -> None:
        self.totals[reason] += 1
        self._window[reason] += 1
        self.log.debug("dropped a frame: %s %s", reason, detail)

    def summary(self, now: float) -> str | None:
        """Log (and return) the summary line if one is due: at once after a quiet interval,
        then at most once per `interval_s`."""
        if self._since is None:
            self._since = now
        if not self._window or now - self._last_line < self.interval_s:
            return None
        n = sum(self._window.values())
        parts = ", ".join(f"{reason} {k}" for reason, k in self._window.most_common())
        line = f"dropped {n} frame{'s' if n != 1 else ''} in {now - self._since:.1f} s: {parts}"
        self.log.warning("%s", line)
        self._window.clear()
        self._since = self._last_line = now
        return line
