"""`sightlink-rover`: the vehicle daemon — the order state machine behind a thin I/O shell.

    sightlink-rover --config /etc/sightlink/rover.toml
    sightlink-rover --config /etc/sightlink/rover.toml --check     # configuration + autopilot parameters
    sightlink-rover doctor --config /etc/sightlink/rover.toml      # a field engineer's checks (rover.doctor)
    sightlink-rover detect IMAGE ...                               # camera unit detection (rover.detect)

One asyncio loop (`RoverDaemon.run`). Every decision about orders is made by the pure
`rover.orders.OrderMachine`; this module only feeds it events and carries out its effects:

- order parts arrive as requests on the vehicle's order key (`comms.transport.FleetKeys`);
  only frames signed by a ground station of the roster, fresh and never seen before are let
  through (`comms.auth.Verifier`, its memory kept in the state directory so a restart or a
  clock step does not reopen it; without a state directory, nothing signed before the
  daemon started); they are reassembled and handed to the machine, whose
  reply (ack or refusal) is signed and returned at once — before arming;
- telemetry is consumed as it arrives (`async for s in autopilot.telemetry()`);
- effects that touch the autopilot run one after the other in a worker; a start runs under
  a `Ticket` that the machine's CancelStart cancels for good; Hold always goes out;
- accepted and ended orders are journaled (`rover.journal`), with the replay memory saved,
  before the order reaches the autopilot; a daemon that finds an unfinished order or a
  moving vehicle at start holds it;
- the vehicle state (`comms.messages.VehicleState`, signed by this rover) is published
  at `state_rate_hz`, honest about ages and about what it does not know;
- drops are counted per reason, in one counter for every part of the daemon, and logged as a
  rate-limited summary (`comms.drops`).

With a `[roster]` the rover takes part in the live network (`rover.network`): it hears the
fleet's states and the units' beacons, works out what it sees (camera or geometry) every
`sensing.period_s`, publishes it in its state, and runs the distributed validity protocol;
with `recovery.enabled` also local recovery (`rover.recovery`): bids, the auction, and
self-issued repair orders that go through the same order machine and checks as the ground
station's. The transport is Zenoh, an XBee radio, or both at once
(`comms.multi_transport.fleet_transport`).

More protocols plug in through `add_handler(key, handler)` (more request keys) and
`add_periodic(name, period, fn)` (more periodic tasks).

The daemon is the autopilot's ground station: its heartbeats (system id
`autopilot.source_system`, ArduPilot's MAV_GCS_SYSID) keep the autopilot's GCS failsafe
quiet; if the daemon dies they stop, and with FS_GCS_ENABLE set the autopilot holds the
vehicle itself. At start it uploads the world as the autopilot's geofence
(`autopilot.fence`). systemd: READY=1 once set up, WATCHDOG=1 at half of `WATCHDOG_USEC`
while the loop is alive. SIGTERM/SIGINT: end the order, HOLD, close the links, exit 0.
Bad configuration: one line on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import asyncio
import faulthandler
import json
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from comms.auth import Extent, ReplayStore, keep_roster_floor, reload_roster
from comms.codec import MAX_SEEN, PartsMismatch, Pending, Reassembler, Rejection
from comms.messages import (
    Link, Mode, OrderAck, OrderPart, OrderProgress, OrderRefusal, RefusalReason, RelocationOrder, VehicleState,
)
from comms.multi_transport import fleet_transport, part
from comms.daemonconfig import log_to_stderr, run_cli
from comms.service import Notifier
from comms.transport import FleetKeys, Handler, Reply, Transport, TransportError, open_until
from comms.xbee_transport import XBeeTransport
from comms.zenoh_transport import ZenohTransport
from planning.errors import SightlinkError
from planning.world import World
from rover.autopilot import Autopilot, AutopilotError, Ticket
from rover.autopilot.telemetry import Telemetry
from rover.check import open_autopilot, world_of
from rover.config import RoverConfig, load_config
from rover.drops import Drops
from rover.journal import OrderJournal
from rover.orders import (
    CancelStart, Effect, Goto, Hold, Journal, Limits, OrderMachine, Publish, Start, check_path, path_length,
)

log = logging.getLogger(__name__)

__all__ = ["RoverDaemon", "Notifier", "main", "cli", "check_path", "path_length"]

#: groundspeed above which a vehicle found at start counts as moving
MOVING_M_S = 0.2


@dataclass
class _Periodic:
    name: str
    period: float
    fn: Callable[[float], Awaitable[None] | None]
    #: True: `period` and the time passed to `fn` are the fleet's (`comms.clock`); False: the
    #: wall's (the order machine and the autopilot link count wall time)
    fleet: bool = True


# --------------------------------------------------------------------------- the daemon
class RoverDaemon:
    """One vehicle's runtime; `run(stop)` until `stop` is set. See the module docstring."""

    def __init__(self, config: RoverConfig, world: World, autopilot: Autopilot,
                 transport: Transport, notifier: Notifier | None = None) -> None:
        self.config = config
        self.world = world
        self.autopilot = autopilot
        self.transport = transport
        self.notifier = notifier or Notifier({})
        self.keys = FleetKeys(config.fleet)
        self.me = config.vehicle_id
        self.clock = config.clock
        # one signer for every part of the daemon: its sequence numbers never repeat
        self.signer = config.credentials.signer(self.clock.stamp_ms)
        state_dir = config.state_directory
        if state_dir is not None:
            os.makedirs(state_dir, mode=0o700, exist_ok=True)
            keep_roster_floor(config.credentials, os.path.join(state_dir, "roster_version"))
        store = ReplayStore(os.path.join(state_dir, "replay.json")) if state_dir else None
        self.drops = Drops()
        # saved (with the journal) before an accepted order reaches the autopilot, not before
        # its ack: the disk's fsyncs stay off the order-to-ack path. Without a store, what was
        # signed before this process started is refused (a replay after a restart)
        self.verifier = config.credentials.verifier(
            window_ms=int(config.window_s * 1000), store=store, autosave=False,
            skew_ms=int(config.skew_s * 1000), not_before_ms=None if store is not None else self.clock.stamp_ms(),
            extent=Extent.of(world), drops=self.drops, clock=self.clock.stamp_ms)
        self.journal = OrderJournal(state_dir)
        self.reassembler = Reassembler()
        self.machine = OrderMachine(self.me, world, config.orders, arm=config.autopilot.arm)
        self.published = 0
        self._roster_floor = os.path.join(state_dir, "roster_version") if state_dir else None
        self._handlers: list[tuple[str, Handler]] = [(self.keys.order(self.me), self._on_order)]
        self._periodic: list[_Periodic] = [
            _Periodic("state", 1.0 / config.state_rate_hz, self._publish_state),
            _Periodic("orders", 0.1, self._tick, fleet=False),
            _Periodic("drops", 1.0, lambda now: self.drops.summary(now) and None, fleet=False),
        ]
        self._work: asyncio.Queue[Effect] | None = None
        self._ticket: tuple[int, Ticket] | None = None
        self._transport_up = False
        self._alive = time.monotonic()
        self._services: list[Callable[[], list[asyncio.Task]]] = []
        self.live = self.recovery = None
        if config.roster is not None:
            self._add_live_network()

    def _add_live_network(self) -> None:
        """Sensing and the validity protocol, and local recovery on top ([roster] configured)."""
        from rover.network import LiveNetwork

        self.live = LiveNetwork(self.config, self.world, self.transport, self._position, self.drops, self.signer,
                                pose=lambda: self._pose(self.config.sensing.max_age_s))
        self.add_periodic("sensing", self.config.sensing.period_s, self.live.sense)
        self.add_periodic("relay", self.live.relay_period_s / 2, self.live.relay)
        self._services.append(self.live.start)
        if self.config.recovery.enabled:
            from rover.recovery import LocalRecovery

            self.recovery = LocalRecovery(self.config, self.world, self.transport, self.live.picture, self._pose,
                                          self._drive, lambda: self.machine.order_id != 0, self.drops,
                                          self.signer)
            self.live.service.on_decision = self.recovery.on_decision
            self.live.service.on_report = self.recovery.on_decision
            self.live.on_state = self.recovery.heard_state
            self._services.append(self.recovery.start)

    # -------------------------------------------------------------- extension points
    def add_handler(self, key: str, handler: Handler) -> None:
        """Answer requests on `key` too (before `run`)."""
        self._handlers.append((key, handler))

    def add_periodic(self, name: str, period: float, fn: Callable[[float], Awaitable[None] | None]) -> None:
        """Call `fn(now)` every `period` seconds of the fleet's clock while the daemon runs (before `run`)."""
        self._periodic.append(_Periodic(name, period, fn))

    # -------------------------------------------------------------- lifecycle
    async def run(self, stop: asyncio.Event) -> None:
        if self.config.state_directory is None:
            log.warning("no state directory: replay memory and the order journal do not survive a restart")
        if self.config.master_key_on_board:
            log.warning("this rover holds the fleet master key: fine on a bench, but a captured rover "
                        "could then speak for every member (use identity_file, roster_file and "
                        "authority_file from sightlink-gs fleet keys)")
        self._work = asyncio.Queue()
        workers = [asyncio.create_task(self._worker(), name="autopilot worker"),
                   asyncio.create_task(self._telemetry_loop(stop), name="telemetry"),
                   asyncio.create_task(self._startup(stop), name="startup")]
        await self._open_transport(stop)
        if stop.is_set():
            await self._stop_tasks(workers)
            return
        for key, handler in self._handlers:
            self.transport.serve(key, handler)
        tasks = [asyncio.create_task(self._every(p, stop), name=p.name) for p in self._periodic]
        for start in self._services:
            tasks += start()
        # pings only while the state task keeps running: a stuck daemon gets restarted
        tasks.append(asyncio.create_task(self.notifier.watchdog(lambda: self._alive, 2.0 / self.config.state_rate_hz),
                                         name="watchdog"))
        self.notifier.notify("READY=1", f"STATUS=vehicle {self.me} in fleet {self.config.fleet}")
        log.info("vehicle %d ready (fleet %s, world %s)", self.me, self.config.fleet, self.world.name)
        try:
            await stop.wait()
        finally:
            self.notifier.notify("STOPPING=1")
            # the fleet's work first: nothing it decides now could be carried out, and on a busy
            # computer it would slow the stop the vehicle is waiting for
            await self._stop_tasks(tasks)
            await self._shutdown()
            await self._stop_tasks(workers)

    @staticmethod
    async def _stop_tasks(tasks: list[asyncio.Task], patience_s: float = 3.0) -> None:
        """Cancel `tasks` and wait for them, cancelling again those that carry on (a cancellation
        can be lost in a race inside a library), for at most `patience_s`."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + patience_s
        pending = {t for t in tasks if not t.done()}
        while pending and loop.time() < deadline:
            for task in pending:
                task.cancel()
            _, pending = await asyncio.wait(pending, timeout=min(0.5, max(0.0, deadline - loop.time())))
        if pending:
            log.error("tasks still running after %.0f s of stopping: %s", patience_s,
                      ", ".join(sorted(t.get_name() for t in pending)))
        for task in tasks:  # retrieved, so that asyncio does not log them as never retrieved
            if task.done() and not task.cancelled():
                task.exception()

    async def _open_transport(self, stop: asyncio.Event) -> None:
        self._transport_up = await open_until(self.transport, stop, log)

    async def _shutdown(self) -> None:
        log.info("stopping: holding the vehicle")
        took = {}
        t = time.monotonic()
        effects = self.machine.shutdown()
        if self.autopilot.state.connected and not any(isinstance(e, Hold) for e in effects):
            effects.append(Hold("the daemon is stopping"))  # whatever the vehicle was doing
        await self._apply(effects)
        await self._drain(6.0)
        took["hold"], t = time.monotonic() - t, time.monotonic()
        for service in (self.recovery, self.live):
            if service is not None:
                service.close()
        try:
            await self.transport.close()
        except Exception:  # noqa: BLE001 - closing must not stop the autopilot from closing
            log.exception("closing the transport failed")
        took["transport"], t = time.monotonic() - t, time.monotonic()
        await asyncio.to_thread(self.autopilot.close)
        took["autopilot"] = time.monotonic() - t
        log.info("stop took %s", ", ".join(f"{k} {v:.2f} s" for k, v in took.items()))

    async def _drain(self, timeout: float) -> None:
        if self._work is not None:
            try:
                await asyncio.wait_for(self._work.join(), timeout)
            except asyncio.TimeoutError:
                log.error("autopilot commands still pending after %.0f s", timeout)

    async def _every(self, p: _Periodic, stop: asyncio.Event) -> None:
        read = self.clock.now if p.fleet else time.monotonic
        wall = self.clock.wall if p.fleet else float
        while not stop.is_set():
            now = read()
            try:
                result = p.fn(now)
                if asyncio.iscoroutine(result):
                    await result
            except Exception:  # noqa: BLE001 - a periodic task's bug must not end the daemon
                log.exception("periodic task %s failed", p.name)
            await asyncio.sleep(max(0.0, wall(p.period - (read() - now))))

    # -------------------------------------------------------------- the autopilot side
    async def _telemetry_loop(self, stop: asyncio.Event) -> None:
        async for snapshot in self.autopilot.telemetry():
            await self._apply(self.machine.telemetry(snapshot, time.monotonic()))

    async def _startup(self, stop: asyncio.Event) -> None:
        """Once the autopilot is heard: hold a vehicle left driving, read its limits, upload the fence."""
        ap = self.autopilot
        unfinished = self.journal.unfinished()
        async for s in ap.telemetry():
            if s.connected:
                break
        try:  # armed and mode come with a HEARTBEAT, which other messages may precede
            s = await ap.wait_async(lambda s: s.armed is not None and s.mode is not None or not s.connected,
                                    self.config.autopilot.link_timeout_s)
            # the first position (and speed) comes shortly after
            s = await ap.wait_async(lambda s: s.has_position or not s.connected, 2.0)
        except AutopilotError:
            s = ap.state
        moving = bool(s.armed) and (s.mode in (Mode.GUIDED, Mode.AUTO) or (s.groundspeed or 0.0) > MOVING_M_S)
        unknown = s.armed is None or s.mode is None  # holding a vehicle that stands still is harmless
        if unfinished is not None or moving or unknown:
            why = (f"order {unfinished['order_id']} was under way when the daemon stopped" if unfinished
                   else "the vehicle's arming and mode are not known yet" if unknown
                   else f"the vehicle is armed in {s.mode_name} without an order")
            log.warning("at start: %s; holding the vehicle", why)
            await self._apply([Hold(why)])
            if unfinished is not None:
                self.journal.record("ended", unfinished["order_id"], status="aborted",
                                    why="the daemon restarted")
        try:
            values = await asyncio.to_thread(ap.params.get_many, ["WP_RADIUS", "WP_SPEED"])
        except AutopilotError as exc:
            log.warning("autopilot parameters not read (%s); using the configured fallbacks", exc)
            values = {}
        cfg = self.config.orders
        radius = values.get("WP_RADIUS")
        speed = values.get("WP_SPEED")
        limits = Limits(radius if radius is not None and radius > 0 else cfg.arrival_tolerance_m,
                        speed if speed is not None and speed > 0 else cfg.speed_m_s)
        self.machine.set_limits(limits)
        if self.recovery is not None:
            self.recovery.arrival_m = limits.wp_radius_m
            if not self.recovery.speed_samples and self.config.recovery.drive_speed_m_s is None:
                self.recovery.drive_speed = limits.speed_m_s  # until drives are measured
        log.info("arrival radius %.2f m (%s), speed %.2f m/s (%s)", limits.wp_radius_m,
                 "WP_RADIUS" if radius else "orders.arrival_tolerance_m", limits.speed_m_s,
                 "WP_SPEED" if speed else "orders.speed_m_s")
        if self.config.autopilot.fence:
            try:
                n = await asyncio.to_thread(ap.upload_fence_world, self.world, item_timeout=0.5,
                                            item_retries=4, timeout=15.0)
                log.info("world %s uploaded as the autopilot's fence (%d vertices)", self.world.name, n)
            except AutopilotError as exc:
                log.warning("fence not uploaded: %s", exc)

    async def _apply(self, effects: list[Effect]) -> None:
        for e in effects:
            if isinstance(e, CancelStart):
                if self._ticket is not None and self._ticket[0] == e.order_id:
                    await asyncio.to_thread(self._ticket[1].cancel)  # waits for a send under way
                    self._ticket = None
            elif isinstance(e, Publish):
                await self._publish(self.keys.progress(self.me), self.signer.seal(e.message))
                if self.recovery is not None and isinstance(e.message, OrderProgress):
                    self.recovery.progress(e.message)
            else:
                if isinstance(e, Start):
                    self._ticket = (e.order_id, self.autopilot.ticket())
                self._work.put_nowait(e)

    async def _worker(self) -> None:
        """Carry out autopilot effects one after the other."""
        ap = self.autopilot
        while True:
            e = await self._work.get()
            try:
                if isinstance(e, Journal):
                    # the replay memory and the journal are on disk before the autopilot hears of it
                    snapshot = self.verifier.snapshot()
                    try:
                        await asyncio.to_thread(self._persist, e, snapshot)
                    except (SightlinkError, OSError) as exc:
                        log.error("%s", exc)
                elif isinstance(e, Hold):
                    try:
                        await asyncio.wait_for(asyncio.to_thread(ap.hold), 5.0)
                        log.info("vehicle in HOLD (%s)", e.reason)
                    except (AutopilotError, asyncio.TimeoutError) as exc:
                        log.error("could not HOLD the vehicle (%s): %s", e.reason, exc or "timeout")
                elif isinstance(e, Goto):
                    ticket = self._ticket[1] if self._ticket and self._ticket[0] == e.order_id else None
                    try:
                        await asyncio.to_thread(ap.goto_xy, *e.target, ticket=ticket)
                    except AutopilotError as exc:
                        log.error("order %d: next target not sent: %s", e.order_id, exc)
                elif isinstance(e, Start):
                    ticket = self._ticket[1] if self._ticket and self._ticket[0] == e.order_id else None
                    if ticket is None or ticket.cancelled:
                        continue
                    error = None
                    try:
                        await asyncio.to_thread(self._start, e, ticket)
                    except AutopilotError as exc:
                        error = str(exc) or type(exc).__name__
                    await self._apply(self.machine.started(e.order_id, error, time.monotonic()))
            except Exception:  # noqa: BLE001 - the worker must survive any one effect
                log.exception("autopilot effect %s failed", type(e).__name__)
            finally:
                self._work.task_done()

    def _persist(self, e: Journal, snapshot) -> None:
        if e.event == "accepted":
            self.verifier.save(snapshot)
        self.journal.record(e.event, e.order_id, **e.fields)

    def _start(self, e: Start, ticket: Ticket) -> None:
        """Blocking, in a thread: hand the order to the autopilot under `ticket`."""
        ap, cfg = self.autopilot, self.config
        if e.method == "mission":
            ap.upload_mission_xy(e.waypoints, ticket=ticket)
        else:
            ap.set_mode(Mode.GUIDED, ticket=ticket)
        if e.arm and not ap.state.armed:
            ap.arm(retry_for=cfg.autopilot.arm_retry_s, ticket=ticket)
        if e.method == "mission":
            ap.start_mission(ticket=ticket)
        else:
            ap.goto_xy(*e.target, ticket=ticket)

    async def _tick(self, now: float) -> None:
        await self._apply(self.machine.tick(now))

    # -------------------------------------------------------------- state
    def state(self, now: float | None = None) -> VehicleState:
        """This vehicle's state at monotonic wall time `now` (the telemetry's times are the wall's);
        its ages are fleet seconds (the wall ages times the clock's rate)."""
        now = time.monotonic() if now is None else now
        rate = self.clock.rate
        s: Telemetry = self.autopilot.state
        links = Link.NONE
        if s.connected:
            links |= Link.AUTOPILOT
        if s.connected and s.has_position:
            links |= Link.GPS
        if self._transport_up:
            for kind, bit in ((ZenohTransport, Link.ZENOH), (XBeeTransport, Link.XBEE)):
                t = part(self.transport, kind)
                if t is not None and t.connected():
                    links |= bit
        if self.live is not None and self.live.camera_up:
            links |= Link.CAMERA
        battery = s.battery_remaining if s.battery_remaining is not None and 0 <= s.battery_remaining <= 100 else None
        voltage = s.battery_voltage if s.battery_voltage is not None and 0 <= s.battery_voltage < 655 else None
        known = s.connected and s.x is not None and s.y is not None
        yaw = s.yaw_deg if s.yaw_deg is not None and math.isfinite(s.yaw_deg) else None
        return VehicleState(
            vehicle_id=self.me, x=s.x if known else None, y=s.y if known else None,
            yaw_deg=yaw if known else None, mode=Mode.from_number(s.mode) if s.connected else Mode.UNKNOWN,
            armed=s.armed if s.connected else None, position_age_s=_times(s.position_age(now), rate) if known else None,
            heartbeat_age_s=_times(s.heartbeat_age(now), rate), battery_pct=battery, voltage=voltage,
            links=links, order_id=self.machine.order_id, autopilot_link_losses=s.link_losses,
            rejected=min(self._rejected(), 0xFFFF), **self._seen_fields(),
        )

    def _rejected(self) -> int:
        """Frames dropped: orders, states, beacons, the validity protocol's and auction frames
        (one counter, `drops`)."""
        return self.drops.total

    def _seen_fields(self) -> dict:
        """What the rover sees, as far as a state frame carries it (MAX_SEEN ids, vehicles first)."""
        if self.live is None:
            return {}
        seen = self.live.seen
        vehicles = seen.vehicles[:MAX_SEEN]
        return {"seen_vehicles": vehicles, "seen_units": seen.units[:MAX_SEEN - len(vehicles)]}

    def _position(self) -> tuple[float, float] | None:
        """The rover's own position for sensing: as old as a peer's may be (`sensing.max_age_s`)."""
        p = self._pose(self.config.sensing.max_age_s)
        return None if p is None else (p[0], p[1])

    def _pose(self, max_age_s: float | None = None) -> tuple[float, float, float] | None:
        """(x, y, yaw in radians, ENU) when the position is at most `max_age_s` old (default:
        as fresh as an order's check needs, `orders.position_max_age_s`), else None."""
        s = self.autopilot.state
        age = _times(s.position_age(time.monotonic()), self.clock.rate)  # fleet seconds
        limit = self.config.orders.position_max_age_s if max_age_s is None else max_age_s
        if not s.connected or s.x is None or s.y is None or age is None or age > limit:
            return None
        yaw = s.yaw_deg if s.yaw_deg is not None and math.isfinite(s.yaw_deg) else 0.0
        return (s.x, s.y, math.radians(yaw))

    async def _drive(self, order: RelocationOrder) -> OrderAck | OrderRefusal:
        """A self-issued order (local recovery): through the same machine and checks as any other."""
        reply, effects = self.machine.order(order, self.me, time.monotonic(), self.clock.stamp_ms())
        await self._apply(effects)
        return reply

    async def _publish_state(self, now: float) -> None:
        self._alive = time.monotonic()  # the watchdog counts wall time
        await self._publish(self.keys.state(self.me), self.signer.seal(self.state()))

    async def _publish(self, key: str, frame: bytes) -> None:
        try:
            await self.transport.publish(key, frame)
            self.published += 1
        except TransportError as exc:
            log.warning("%s", exc)

    # -------------------------------------------------------------- orders
    async def _on_order(self, key: str, payload: bytes) -> Reply | None:
        frame = self.verifier.check(payload, OrderPart)
        if isinstance(frame, Rejection):  # counted by the verifier; the reason goes back to the sender
            return Reply(frame.reason.value.encode(), ok=False)
        part = frame.message
        if part.vehicle_id != self.me:
            return self._sealed(OrderRefusal(part.order_id, self.me, RefusalReason.WRONG_VEHICLE))
        got = self.reassembler.add(frame.sender, part, self.clock.stamp_ms())
        if isinstance(got, Pending):
            return self._sealed(OrderAck(part.order_id, self.me, got.received, got.parts, False))
        if isinstance(got, PartsMismatch):
            self.drops.count("parts mismatch", got.detail)
            return self._sealed(OrderRefusal(part.order_id, self.me, RefusalReason.BAD_PARTS))
        reply, effects = self.machine.order(got, frame.sender, time.monotonic(), self.clock.stamp_ms())
        await self._apply(effects)
        return self._sealed(reply)

    def reload_roster(self) -> bool:
        """SIGHUP: adopt a newer roster signed by the authority (`comms.auth.RosterFile.reload`)."""
        return reload_roster(self.config.credentials, self.drops, self._roster_floor)

    def _sealed(self, message) -> Reply:
        return Reply(self.signer.seal(message))


def _times(age: float | None, rate: float) -> float | None:
    return None if age is None else age * rate


# --------------------------------------------------------------------------- entry points
async def main(config: RoverConfig, stop: asyncio.Event | None = None) -> int:
    """Run the daemon for `config` until SIGTERM/SIGINT (or `stop`). Returns the exit status."""
    world = world_of(config)
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    autopilot = open_autopilot(config, world)
    notifier = Notifier()
    autopilot.open()
    transport = fleet_transport(config.fleet, zenoh=config.zenoh, xbee=config.xbee)
    daemon = RoverDaemon(config, world, autopilot, transport, notifier)
    loop.add_signal_handler(signal.SIGHUP, daemon.reload_roster)
    try:
        await daemon.run(stop)
    finally:
        notifier.close()
        autopilot.close()
    log.info("vehicle %d stopped; frames dropped in all: %s", config.vehicle_id, json.dumps(dict(daemon.drops.totals)))
    return 0


def cli(argv: list[str] | None = None) -> int:
    """`sightlink-rover` (parsed by `rover.cli`, which imports this module only to run)."""
    from rover.cli import main as cli_main

    return cli_main(argv)


def run(args: argparse.Namespace) -> int:
    """Run or check the daemon for the parsed command line (`rover.cli.build_parser`)."""
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1` dumps every thread's stack
    log_to_stderr(args.verbose)
    logging.getLogger("digi").setLevel(logging.INFO)  # its DEBUG is a hex dump of every frame

    def check_or_run() -> int:
        if not (math.isfinite(args.check_timeout) and 0 < args.check_timeout <= 600):
            raise SightlinkError(f"--check-timeout must be in (0, 600], got {args.check_timeout}")
        config = load_config(args.config)
        if args.check:
            world = world_of(config)
            print(f"{args.config}: vehicle {config.vehicle_id}, fleet {config.fleet}, world {world.name}: ok")
            if args.offline:
                return 0
            from rover.check import check_autopilot
            return check_autopilot(config, world, timeout=args.check_timeout)
        return asyncio.run(main(config))

    return run_cli("sightlink-rover", check_or_run)


if __name__ == "__main__":
    sys.exit(cli())
