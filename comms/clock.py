"""The fleet's clock: one time base for every protocol timer, deadline and frame stamp.

Problem: the fleet's protocols measure time — validity rounds and their budgets, auction
windows, hold-offs, how long a heard position is trusted, how long a rover waits after start,
the freshness of signed frames. On real vehicles that is wall time. In a simulation that runs
`speedup` times faster than the wall (ArduPilot SITL's `--speedup`, `sightlink-sim vehicle
--speedup`, gpsfake's pacing in `sightlink-sim mission`), the vehicles move, the units walk
and the mission is judged in *simulated* seconds; a protocol that counts wall seconds then
lasts `speedup` times longer in the simulation's terms, so an outcome depends on the
speed-up. Every member of the fleet (rovers, units, the ground station, the mission's
observer) therefore reads one `FleetClock`, and every constant of a protocol is in its
seconds.

- `WallClock` (the default, real hardware): `now()` is `time.monotonic()`, frame stamps are
  UTC milliseconds (`time.time_ns()`), one fleet second is one wall second.
- `ScaledClock(speedup, origin_unix)` (simulation, `[clock] speedup = K` and `origin_unix = T`
  in every member's configuration): fleet time is `T + K · (wall − T)` in UNIX seconds —
  the simulated UTC of a simulation that started at wall time `T` and runs K times faster,
  which is what ArduPilot SITL's GPS time gives (the start's wall clock plus simulated time)
  and what the mission's truth, its gpsd playback and its vehicle simulators count. All
  members of one simulation share `T` (the mission writes it into every configuration), so
  their stamps agree as real vehicles' GPS clocks do, and a frame's age is the difference
  of two stamps in simulated milliseconds. At K = 1 it is the wall clock.

The clock is read, never slept on directly: `sleep` and `wait` turn a fleet duration into
the wall time to wait (`wall(s) = s / rate`). Pure state machines (`comms.protocol`,
`comms.auction`, `rover.orders`) take the time as an argument and never see a clock.

Complexity: O(1) per reading.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable

from planning.errors import SightlinkError

__all__ = ["FleetClock", "WallClock", "ScaledClock", "clock_from_table", "MAX_SPEEDUP"]

#: the fastest simulation a clock runs (a sanity bound on configuration)
MAX_SPEEDUP = 100.0


class FleetClock:
    """The time base of one member of the fleet (see the module docstring)."""

    #: fleet seconds per wall second
    rate: float = 1.0

    def now(self) -> float:
        """Fleet seconds on a monotonic scale (differences are durations; the origin means nothing)."""
        raise NotImplementedError

    def stamp_ms(self) -> int:
        """Fleet UTC in milliseconds: the stamp of signed frames and order expiries, shared by the fleet."""
        raise NotImplementedError

    def age_s(self, stamp_ms: int) -> float:
        """Fleet seconds since `stamp_ms` (another member's stamp; negative if it is ahead)."""
        return (self.stamp_ms() - stamp_ms) / 1000

    def wall(self, fleet_s: float) -> float:
        """The wall seconds that `fleet_s` fleet seconds last."""
        return fleet_s / self.rate

    async def sleep(self, fleet_s: float) -> None:
        await asyncio.sleep(max(0.0, self.wall(fleet_s)))

    async def wait(self, event: asyncio.Event, fleet_s: float) -> bool:
        """Wait for `event` at most `fleet_s` fleet seconds; True if it was set."""
        return await wait_event(event, self.wall(fleet_s))


async def wait_event(event: asyncio.Event, seconds: float) -> bool:
    """Wait for `event` at most `seconds` (wall); True if it was set.

    Not `asyncio.wait_for(event.wait(), ...)`: on Python 3.11 that swallows a cancellation that
    arrives as the event is set, and a loop waiting that way in a task outlives `task.cancel()`
    (a daemon that never stops). `asyncio.wait` lets the cancellation through."""
    if event.is_set() or seconds <= 0:
        # yield to the loop all the same: a loop that waits 0 s must not starve the others
        await asyncio.sleep(0)
        return event.is_set()
    waiter = asyncio.ensure_future(event.wait())
    try:
        done, _ = await asyncio.wait((waiter,), timeout=seconds)
    finally:
        waiter.cancel()
    return bool(done)


class WallClock(FleetClock):
    """Wall time: what a fleet of real vehicles reads."""

    rate = 1.0

    def now(self) -> float:
        return time.monotonic()

    def stamp_ms(self) -> int:
        return time.time_ns() // 1_000_000

    def __repr__(self) -> str:
        return "WallClock()"


class ScaledClock(FleetClock):
    """Simulated time: `origin_unix + speedup · (wall − origin_unix)` UNIX seconds.

    The wall clock is read once at construction and followed by the monotonic clock from
    there, so a step of the system clock does not step the fleet's.
    """

    def __init__(self, speedup: float, origin_unix: float, *, monotonic: Callable[[], float] = time.monotonic,
                 unix: Callable[[], float] = time.time) -> None:
        if not (math.isfinite(speedup) and 0 < speedup <= MAX_SPEEDUP):
            raise ValueError(f"speedup must be in (0, {MAX_SPEEDUP:g}], got {speedup!r}")
        if not math.isfinite(origin_unix):
            raise ValueError(f"origin_unix must be a finite number, got {origin_unix!r}")
        self.rate = float(speedup)
        self.origin = float(origin_unix)
        self._monotonic = monotonic
        self._mono0 = monotonic()
        self._unix0 = unix()

    def now(self) -> float:
        wall = self._unix0 + (self._monotonic() - self._mono0)
        return self.origin + self.rate * (wall - self.origin)

    def stamp_ms(self) -> int:
        return int(self.now() * 1000)

    def __repr__(self) -> str:
        return f"ScaledClock(speedup={self.rate:g}, origin_unix={self.origin!r})"


def clock_from_table(table: dict | None, fail: Callable[[str, str], Exception] | None = None) -> FleetClock:
    """The clock a configuration's `[clock]` table names: none, or `speedup = 1`: the wall
    clock; otherwise `speedup = K` (in (0, 100]) and `origin_unix = T` (the UNIX time at
    which the simulation's time was the wall's). `fail(field, message)` makes the error."""
    def error(name: str, message: str) -> Exception:
        return fail(name, message) if fail is not None else SightlinkError(f"{name}: {message}")

    if table is not None and not isinstance(table, dict):
        raise error("clock", "must be a table (speedup, origin_unix)")
    if not table:
        return WallClock()
    unknown = set(table) - {"speedup", "origin_unix"}
    if unknown:
        raise error(f"clock.{sorted(unknown)[0]}", "unknown key (known: speedup, origin_unix)")
    speedup = table.get("speedup", 1.0)
    if isinstance(speedup, bool) or not isinstance(speedup, (int, float)) or \
            not (math.isfinite(speedup) and 0 < speedup <= MAX_SPEEDUP):
        raise error("clock.speedup", f"must be a number in (0, {MAX_SPEEDUP:g}], got {speedup!r}")
    if "origin_unix" not in table:
        if speedup == 1:
            return WallClock()
        raise error("clock.origin_unix", "a sped-up clock needs the simulation's origin (UNIX seconds)")
    origin = table["origin_unix"]
    if isinstance(origin, bool) or not isinstance(origin, (int, float)) or not math.isfinite(origin):
        raise error("clock.origin_unix", f"must be a finite number, got {origin!r}")
    return ScaledClock(float(speedup), float(origin))
