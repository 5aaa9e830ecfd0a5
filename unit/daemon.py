"""`sightlink-unit`: a mobile unit's beacon daemon. GPS fix from gpsd, signed beacons out.

    sightlink-unit --config /etc/sightlink/unit.toml

A unit carries a GNSS receiver (read by gpsd) and a radio. This daemon polls gpsd through
gpsd-py3 for the fix mode, position and horizontal error estimate, converts the position
to the world's local frame (`planning.world.Origin.from_geo`, the tangent plane at the
world's origin), and publishes a signed `comms.messages.UnitBeacon` on the fleet's beacon key
(`comms.transport.FleetKeys.beacon`) at `beacon_rate_hz`, through every configured
`comms.transport.Transport`: Zenoh, the XBee radio, or both at once
(`comms.multi_transport.fleet_transport`).

Two parts: `BeaconState` is pure (readings in, the beacon to send out, given the time), and
`UnitDaemon` is the I/O shell around it. No fix is reported as no fix (`fix` 0, no
position), never as the last position: a reading with gpsd mode < 2, a fix older than
`gpsd.fix_timeout_s`, a fix worse than `gpsd.max_accuracy_m`, and gpsd being away all
give a no-fix beacon, so rovers know the unit is alive but not where it is.

gpsd-py3 keeps one connection per process and blocks, so a reader thread owns it; it
hands every reading to the asyncio loop (`call_soon_threadsafe`) and reconnects with
back-off when gpsd goes away. gpsd-py3's traps: `get_current()` raises UserWarning until a
device is active and IndexError before the first report (both mean "no reading yet"), and
it reports a missing position as (0, 0) (dropped as no position).
systemd: READY=1 once the transports are open, WATCHDOG=1 at half of WATCHDOG_USEC while
the beacon loop runs (`comms.service.Notifier`, shared with the rover daemon).
SIGTERM/SIGINT: close, exit 0. Bad configuration: one line on stderr, exit 2. Per beacon: O(1).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gpsd

from comms.auth import reload_roster
from comms.daemonconfig import daemon_parser, log_to_stderr, run_cli
from comms.messages import UnitBeacon
from comms.transport import FleetKeys, Transport, TransportError, open_until
from comms.multi_transport import fleet_transport
from comms.service import Notifier
from planning.errors import SightlinkError
from planning.loaders import load_world
from planning.world import Origin
from unit.config import DEFAULT_PATH, UnitConfig, load_config

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- pure state
@dataclass(frozen=True)
class GpsReading:
    """What gpsd said at `received` (monotonic seconds).

    `mode` is gpsd's fix mode (0 unknown, 1 no fix, 2 2-D, 3 3-D); `lat`/`lon` are degrees
    (meaningful for mode >= 2), None when the report has a mode but no position yet; `accuracy_m` is the larger of gpsd's 95 % longitude and
    latitude error estimates (epx, epy), None when gpsd has none.
    """

    mode: int
    lat: float | None
    lon: float | None
    accuracy_m: float | None
    received: float


class BeaconState:
    """The beacon a unit should send now, from the readings seen so far. No I/O, no clock.

    `observe` takes readings, `gps_lost` marks gpsd away; `beacon(now)` answers. Counters:
    `readings`, `rejected` (a position that is not finite or out of range).
    """

    def __init__(self, unit_id: int, origin: Origin, fix_timeout_s: float = 3.0,
                 max_accuracy_m: float = 0.0) -> None:
        self.unit_id = unit_id
        self.origin = origin
        self.fix_timeout_s = fix_timeout_s
        self.max_accuracy_m = max_accuracy_m
        self.last: GpsReading | None = None
        self.gps_up = False
        self.readings = 0
        self.rejected = 0

    def observe(self, reading: GpsReading) -> None:
        self.gps_up = True
        if reading.mode >= 2 and reading.lat is None:
            # a fix mode whose position has not come yet (every start, and between a cycle's
            # sentences): nothing new, and nothing impossible either
            return
        if reading.mode >= 2 and not (math.isfinite(reading.lat) and math.isfinite(reading.lon)
                                      and -90 <= reading.lat <= 90 and -180 <= reading.lon <= 180):
            self.rejected += 1
            log.warning("gpsd gave an impossible position %r, %r; ignored", reading.lat, reading.lon)
            return
        self.readings += 1
        self.last = reading

    def gps_lost(self) -> None:
        self.gps_up = False
        self.last = None

    def status(self, now: float) -> str:
        """One line for logs and systemd's STATUS=."""
        b = self.beacon(now)
        if not self.gps_up:
            return "gpsd unreachable"
        if b.fix == 0:
            return "no fix"
        acc = f" ±{b.accuracy_m:.1f} m" if b.accuracy_m is not None else ""
        return f"{b.fix_mode}-D fix at ({b.x:.1f}, {b.y:.1f}){acc}"

    def beacon(self, now: float) -> UnitBeacon:
        r = self.last
        if r is None:
            return UnitBeacon(self.unit_id, 0.0, 0.0, fix=0, fix_mode=0)
        mode = int(r.mode) if 0 <= r.mode <= 3 else 0
        fresh = now - r.received <= self.fix_timeout_s
        accurate = (self.max_accuracy_m <= 0 or r.accuracy_m is None or r.accuracy_m <= self.max_accuracy_m)
        if mode < 2 or not fresh or not accurate:
            return UnitBeacon(self.unit_id, 0.0, 0.0, fix=0, fix_mode=mode if fresh else 0)
        x, y = self.origin.from_geo([[r.lat, r.lon]])[0]
        return UnitBeacon(self.unit_id, float(x), float(y), fix=1, accuracy_m=r.accuracy_m, fix_mode=mode)


def reading_from(response, received: float) -> GpsReading:
    """A GpsReading from a gpsd-py3 GpsResponse; an error estimate of 0 means none.

    gpsd-py3 fills a missing latitude or longitude with 0.0 (gpsd reports mode 2 before
    a cycle has brought the position, e.g. after RMC's status alone, which is what every
    start looks like), so (0, 0) exactly is taken as "no position yet" (None), which
    `BeaconState` passes over: not an impossible position to warn about.
    """
    accuracy = None
    lat, lon = float(response.lat), float(response.lon)
    if response.mode >= 2:
        error = max(float(response.error.get("x", 0) or 0), float(response.error.get("y", 0) or 0))
        accuracy = error if error > 0 and math.isfinite(error) else None
        if lat == 0.0 and lon == 0.0:
            return GpsReading(int(response.mode), None, None, accuracy, received)
    return GpsReading(int(response.mode), lat, lon, accuracy, received)


# --------------------------------------------------------------------------- gpsd reader
class GpsdReader:
    """A thread that polls gpsd with gpsd-py3 and hands readings to a callback in the loop.

    `on_reading(GpsReading)` for each poll, `on_lost()` when the connection drops; both run in
    `loop`. Reconnects with back-off from 0.5 s to 5 s. gpsd-py3 holds one connection per
    process, so one reader per process.
    """

    def __init__(self, host: str, port: int, period: float, loop: asyncio.AbstractEventLoop,
                 on_reading: Callable[[GpsReading], None], on_lost: Callable[[], None],
                 io_timeout: float = 3.0) -> None:
        self.host, self.port, self.period = host, port, period
        self._loop = loop
        self._on_reading, self._on_lost = on_reading, on_lost
        self._io_timeout = io_timeout
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gpsd", daemon=True)
        self.connects = 0

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        sock = gpsd.gpsd_socket
        if sock is not None:  # wake a poll blocked in readline
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        self._thread.join(timeout=self._io_timeout + 1)
        _disconnect()

    def _hand(self, fn, *args) -> None:
        try:
            self._loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # loop closed while stopping
            self._stop.set()

    def _run(self) -> None:
        delay = 0.5
        while not self._stop.is_set():
            try:
                gpsd.connect(self.host, self.port)
                if gpsd.gpsd_socket is not None:
                    gpsd.gpsd_socket.settimeout(self._io_timeout)
                self.connects += 1
                log.info("gpsd connected at %s:%d", self.host, self.port)
                delay = 0.5
                self._poll()
            except Exception as exc:  # noqa: BLE001 - gpsd-py3 raises bare Exception, JSON and socket errors
                if self._stop.is_set():
                    break
                log.warning("gpsd at %s:%d: %s; retrying in %.1f s", self.host, self.port,
                            f"{type(exc).__name__}: {exc}", delay)
            self._hand(self._on_lost)
            _disconnect()
            self._stop.wait(delay)
            delay = min(delay * 2, 5.0)

    def _poll(self) -> None:
        while not self._stop.is_set():
            try:
                response = gpsd.get_current()
            except UserWarning:  # no active device yet: gpsd is up, the receiver is not
                self._hand(self._on_reading, GpsReading(0, math.nan, math.nan, None, time.monotonic()))
            except IndexError:  # active but no report yet
                pass
            else:
                self._hand(self._on_reading, reading_from(response, time.monotonic()))
            self._stop.wait(self.period)


def _disconnect() -> None:
    sock, gpsd.gpsd_socket, gpsd.gpsd_stream = gpsd.gpsd_socket, None, None
    if sock is not None:
        try:
            sock.close()
        except OSError:
            pass


# --------------------------------------------------------------------------- the daemon
class UnitDaemon:
    """One unit's runtime; `run(stop)` until `stop` is set. See the module docstring."""

    def __init__(self, config: UnitConfig, origin: Origin, transports: Sequence[Transport],
                 notifier: Notifier | None = None) -> None:
        self.config = config
        self.transports = list(transports)
        self.notifier = notifier or Notifier({})
        self.keys = FleetKeys(config.fleet)
        self.clock = config.clock
        self.signer = config.key.signer(self.clock.stamp_ms)
        self.state = BeaconState(config.unit_id, origin, config.gpsd.fix_timeout_s, config.gpsd.max_accuracy_m)
        self.published = 0
        self.publish_errors = 0
        self._alive = time.monotonic()
        self._status = ""

    async def run(self, stop: asyncio.Event) -> None:
        opened = [t for t in self.transports if await open_until(t, stop, log)]
        if stop.is_set():
            return
        self.transports = opened
        period = 1.0 / self.config.beacon_rate_hz
        reader = GpsdReader(self.config.gpsd.host, self.config.gpsd.port, min(period / 2, 0.5),
                            asyncio.get_running_loop(), self.state.observe, self.state.gps_lost)
        reader.start()
        # pings only while the beacon loop runs
        watchdog = asyncio.create_task(self.notifier.watchdog(lambda: self._alive, 2.0 / self.config.beacon_rate_hz),
                                       name="watchdog")
        self.notifier.notify("READY=1", f"STATUS=unit {self.config.unit_id} in fleet {self.config.fleet}")
        log.info("unit %d ready (fleet %s), %g beacons/s", self.config.unit_id, self.config.fleet,
                 self.config.beacon_rate_hz)
        try:
            while not stop.is_set():
                self._alive = time.monotonic()
                await self.send_beacon()
                await self.clock.wait(stop, period)  # `beacon_rate_hz` beacons a second of the fleet's clock
        finally:
            self.notifier.notify("STOPPING=1")
            watchdog.cancel()
            await asyncio.gather(watchdog, return_exceptions=True)
            await asyncio.to_thread(reader.stop)
            for transport in self.transports:
                try:
                    await transport.close()
                except Exception:  # noqa: BLE001 - close the others regardless
                    log.exception("closing a transport failed")

    async def send_beacon(self) -> UnitBeacon:
        beacon = self.state.beacon(time.monotonic())
        status = self.state.status(time.monotonic())
        if status != self._status:
            log.info("unit %d: %s", self.config.unit_id, status)
            self.notifier.notify(f"STATUS=unit {self.config.unit_id}: {status}")
            self._status = status
        frame = self.signer.seal(beacon)
        key = self.keys.beacon(self.config.unit_id)
        for transport in self.transports:
            try:
                await transport.publish(key, frame)
                self.published += 1
            except TransportError as exc:
                self.publish_errors += 1
                log.warning("%s", exc)
        return beacon


# --------------------------------------------------------------------------- entry points
def _origin(config: UnitConfig) -> Origin:
    world = load_world(config.world)
    if world.origin is None:
        raise SightlinkError(f"world {world.name!r} has no origin (lat, lon); a GPS position needs one")
    return world.origin


async def main(config: UnitConfig, stop: asyncio.Event | None = None) -> int:
    """Run the daemon for `config` until SIGTERM/SIGINT (or `stop`). Returns the exit status."""
    origin = _origin(config)
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    notifier = Notifier()
    transport = fleet_transport(config.fleet, zenoh=config.zenoh, xbee=config.xbee)
    daemon = UnitDaemon(config, origin, [transport], notifier)
    # the unit checks no frames today; a newer roster is still adopted (and its revocation logged)
    loop.add_signal_handler(signal.SIGHUP, lambda: reload_roster(config.key))
    try:
        await daemon.run(stop)
    finally:
        notifier.close()
    log.info("unit %d stopped after %d beacons", config.unit_id, daemon.published)
    return 0


def cli(argv: list[str] | None = None) -> int:
    args = daemon_parser("sightlink-unit", __doc__.splitlines()[0], DEFAULT_PATH, "unit").parse_args(argv)
    log_to_stderr(args.verbose)

    def run() -> int:
        config = load_config(args.config)
        if args.check:
            origin = _origin(config)
            print(json.dumps({"config": str(args.config), "unit": config.unit_id, "fleet": config.fleet,
                              "origin": [origin.lat, origin.lon, origin.alt]}))
            return 0
        return asyncio.run(main(config))

    return run_cli("sightlink-unit", run)


if __name__ == "__main__":
    sys.exit(cli())
