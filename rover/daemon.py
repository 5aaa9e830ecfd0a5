"""`sightlink-rover`: the vehicle daemon. Autopilot + Zenoh, signed orders, safety checks.

    sightlink-rover --config /etc/sightlink/rover.toml

One asyncio loop (`RoverDaemon.run`) does everything: it publishes the vehicle's state
(`comms.messages.VehicleState`) at `state_rate_hz`; answers order parts on its order key
(`comms.transport.FleetKeys.order`) and accepts only frames that authenticate under the
fleet key, are fresh and not replayed (`comms.auth.Verifier`); checks every reassembled path
against the world before anything reaches the autopilot (`check_path`: each waypoint in
free space, inside the boundary, each leg — the first from the vehicle — in line of sight,
i.e. clear of obstacles) and refuses with a reason otherwise; drives the autopilot
(`rover.autopilot.Autopilot`; GUIDED go-to per waypoint, or a mission upload and AUTO) and
publishes OrderProgress until arrival.

Links come and go: the autopilot link reopens by itself (`Autopilot` retries) and a lost
link fails the running order; the Zenoh session reconnects its endpoints by itself. Both
are reported in every state message (`Link` flags, link-loss count). The daemon tells
systemd READY=1 once both are set up and pings WATCHDOG=1 at half of `WATCHDOG_USEC`
while its loop is alive (`Notifier`: the NOTIFY_SOCKET datagram protocol, no library).
SIGTERM/SIGINT: abort the order, HOLD the vehicle, close both links, exit 0.
Bad configuration: one line on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import asyncio
import faulthandler
import logging
import math
import os
import signal
import socket
import sys
import time
from collections.abc import Sequence

import numpy as np

from comms.auth import Signer, Verifier, now_ms
from comms.codec import WAYPOINTS_PER_PART, PartsMismatch, Pending, Reassembler, Rejection
from comms.messages import (
    Link, Mode, OrderAck, OrderPart, OrderProgress, OrderRefusal, ProgressStatus, RefusalReason,
    RelocationOrder, VehicleState,
)
from comms.transport import FleetKeys, Reply, Transport, TransportError
from comms.zenoh_transport import ZenohTransport
from planning.errors import SightlinkError
from planning.visibility import visible_pairs
from planning.world import World, load_world
from rover.autopilot import Autopilot, AutopilotError, Telemetry
from rover.config import DEFAULT_PATH, RoverConfig, load_config

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- safety check
def check_path(world: World, start: Sequence[float], waypoints: Sequence[Sequence[float]]
               ) -> tuple[RefusalReason, int] | None:
    """Why the path start → waypoints[0] → … may not be driven, or None when it may.

    Waypoint k must be finite and in closed free space (OUTSIDE_BOUNDARY or
    WAYPOINT_IN_OBSTACLE, index k); leg k, from waypoint k-1 (the vehicle for k = 0) to
    waypoint k, must be a line of sight (LEG_BLOCKED, index k). Waypoints are checked before
    legs, so the reason names the most specific fault. O(n · E) for n waypoints, E world edges.
    """
    pts = np.asarray(waypoints, dtype=float).reshape(-1, 2)
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        return RefusalReason.BAD_WAYPOINT, int(np.argmin(finite))
    inside = world.contains(pts)
    if not inside.all():
        k = int(np.argmin(inside))
        in_obstacle = world.obstacle_index(pts[k:k + 1])[0] >= 0
        return (RefusalReason.WAYPOINT_IN_OBSTACLE if in_obstacle else RefusalReason.OUTSIDE_BOUNDARY), k
    starts = np.vstack([np.asarray(start, dtype=float).reshape(1, 2), pts[:-1]])
    clear = visible_pairs(world, starts, pts)
    if not clear.all():
        return RefusalReason.LEG_BLOCKED, int(np.argmin(clear))
    return None


def path_length(start: Sequence[float], waypoints: Sequence[Sequence[float]]) -> float:
    pts = np.vstack([np.asarray(start, float).reshape(1, 2), np.asarray(waypoints, float).reshape(-1, 2)])
    return float(np.hypot(*np.diff(pts, axis=0).T).sum())


# --------------------------------------------------------------------------- systemd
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

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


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
        self.signer = Signer(config.key, self.me)
        self.verifier = Verifier(config.key, window_ms=int(config.window_s * 1000))
        self.reassembler = Reassembler()
        self.dropped = 0  # frames dropped after authenticating (not an order part, ...)
        self.published = 0
        self._order: RelocationOrder | None = None
        self._order_task: asyncio.Task | None = None
        self._order_lock = asyncio.Lock()
        self._transport_up = False
        self._alive = time.monotonic()

    # -------------------------------------------------------------- lifecycle
    async def run(self, stop: asyncio.Event) -> None:
        await self._open_transport(stop)
        if stop.is_set():
            return
        self.transport.serve(self.keys.order(self.me), self._on_order)
        tasks = [asyncio.create_task(self._state_loop(stop), name="state"),
                 asyncio.create_task(self._watchdog_loop(stop), name="watchdog")]
        self.notifier.notify("READY=1", f"STATUS=vehicle {self.me} in fleet {self.config.fleet}")
        log.info("vehicle %d ready (fleet %s, world %s)", self.me, self.config.fleet, self.world.name)
        try:
            await stop.wait()
        finally:
            self.notifier.notify("STOPPING=1")
            await self._shutdown()
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    async def _open_transport(self, stop: asyncio.Event) -> None:
        delay = 0.5
        while not stop.is_set():
            try:
                await self.transport.open()
                self._transport_up = True
                return
            except TransportError as exc:
                log.warning("%s; retrying in %.1f s", exc, delay)
                try:
                    await asyncio.wait_for(stop.wait(), delay)
                except asyncio.TimeoutError:
                    pass
                delay = min(delay * 2, 10.0)

    async def _shutdown(self) -> None:
        log.info("stopping: holding the vehicle")
        await self._cancel_order(ProgressStatus.ABORTED)
        if self.autopilot.state.connected:
            try:
                await asyncio.wait_for(asyncio.to_thread(self.autopilot.hold), 5.0)
                log.info("vehicle in HOLD")
            except (AutopilotError, asyncio.TimeoutError) as exc:
                log.error("could not HOLD the vehicle: %s", exc)
        try:
            await self.transport.close()
        except Exception:  # noqa: BLE001 - closing must not stop the autopilot from closing
            log.exception("closing zenoh failed")
        await asyncio.to_thread(self.autopilot.close)

    async def _watchdog_loop(self, stop: asyncio.Event) -> None:
        interval = self.notifier.watchdog_interval
        if interval is None:
            return
        while not stop.is_set():
            # ping only while the state loop keeps running: a stuck daemon gets restarted
            if time.monotonic() - self._alive < 2 * interval + 2.0 / self.config.state_rate_hz:
                self.notifier.notify("WATCHDOG=1")
            await asyncio.sleep(interval)

    # -------------------------------------------------------------- state
    def state(self) -> VehicleState:
        s = self.autopilot.state
        links = Link.NONE
        if s.connected:
            links |= Link.AUTOPILOT
        if s.has_position:
            links |= Link.GPS
        if self._transport_up and self.transport.connected():
            links |= Link.ZENOH
        battery = s.battery_remaining if s.battery_remaining is not None and 0 <= s.battery_remaining <= 100 else None
        voltage = s.battery_voltage if s.battery_voltage is not None and 0 <= s.battery_voltage < 655 else None
        return VehicleState(
            vehicle_id=self.me, x=s.x if s.x is not None else 0.0, y=s.y if s.y is not None else 0.0,
            heading=s.heading if s.heading is not None and math.isfinite(s.heading) else 0.0,
            mode=Mode.from_number(s.mode), armed=s.armed, battery_pct=battery, voltage=voltage,
            links=links, order_id=self._order.order_id if self._order is not None else 0,
            autopilot_link_losses=s.link_losses, rejected=self.verifier.rejected + self.dropped,
        )

    async def _state_loop(self, stop: asyncio.Event) -> None:
        period = 1.0 / self.config.state_rate_hz
        was_up = None
        while not stop.is_set():
            self._alive = time.monotonic()
            try:
                state = self.state()
                up = Link.ZENOH in state.links
                if up != was_up:
                    # no peers at start is normal; losing them afterwards is worth a warning
                    log.log(logging.WARNING if was_up else logging.INFO, "zenoh %s",
                            "connected" if up else "has no peers")
                    was_up = up
                await self._publish(self.keys.state(self.me), state)
            except Exception:  # noqa: BLE001 - a bad reading must not end the state stream
                log.exception("vehicle state not published")
            await asyncio.sleep(period)

    async def _publish(self, key: str, message) -> None:
        try:
            await self.transport.publish(key, self.signer.seal(message))
            self.published += 1
        except TransportError as exc:
            log.warning("%s", exc)

    # -------------------------------------------------------------- orders
    async def _on_order(self, key: str, payload: bytes) -> Reply | None:
        frame = self.verifier.decode(payload)
        if isinstance(frame, Rejection):
            log.warning("order frame dropped: %s (%s)", frame.reason.value, frame.detail)
            return Reply(frame.reason.value.encode(), ok=False)
        part = frame.message
        if not isinstance(part, OrderPart):
            self.dropped += 1
            log.warning("dropped a %s on the order key", type(part).__name__)
            return Reply(b"not an order part", ok=False)
        if part.vehicle_id != self.me:
            return self._refuse(part.order_id, RefusalReason.WRONG_VEHICLE)
        got = self.reassembler.add(frame.sender, part, now_ms())
        if isinstance(got, Pending):
            return self._sealed(OrderAck(part.order_id, self.me, got.received, got.parts, False))
        if isinstance(got, PartsMismatch):
            return self._refuse(part.order_id, RefusalReason.BAD_PARTS)
        async with self._order_lock:  # one order at a time reaches the autopilot
            return await self._accept(got)

    def _sealed(self, message) -> Reply:
        return Reply(self.signer.seal(message))

    def _refuse(self, order_id: int, reason: RefusalReason, index: int = 0) -> Reply:
        log.warning("order %d refused: %s (index %d)", order_id, reason.name, index)
        return self._sealed(OrderRefusal(order_id, self.me, reason, min(index, 0xFFFF)))

    async def _accept(self, order: RelocationOrder) -> Reply:
        cfg = self.config.orders
        if order.expiry_ms < now_ms():
            return self._refuse(order.order_id, RefusalReason.EXPIRED)
        if len(order.waypoints) > cfg.max_waypoints:
            return self._refuse(order.order_id, RefusalReason.TOO_MANY_WAYPOINTS, cfg.max_waypoints)
        s = self.autopilot.state
        if not s.connected:
            return self._refuse(order.order_id, RefusalReason.AUTOPILOT_DOWN)
        if s.x is None or s.y is None:
            return self._refuse(order.order_id, RefusalReason.NO_POSITION)
        verdict = check_path(self.world, (s.x, s.y), order.waypoints)
        if verdict is not None:
            return self._refuse(order.order_id, *verdict)
        await self._cancel_order(ProgressStatus.ABORTED)
        try:
            await asyncio.wait_for(asyncio.to_thread(self._start, order), cfg.start_timeout_s)
        except (AutopilotError, asyncio.TimeoutError) as exc:
            log.error("order %d: autopilot did not take it: %s", order.order_id, exc or "timeout")
            return self._refuse(order.order_id, RefusalReason.AUTOPILOT_REJECTED)
        log.info("order %d accepted: %d waypoints, %.1f m", order.order_id, len(order.waypoints),
                 path_length((s.x, s.y), order.waypoints))
        self._order = order
        self._order_task = asyncio.create_task(self._drive(order), name=f"order {order.order_id}")
        parts = -(-len(order.waypoints) // WAYPOINTS_PER_PART)
        return self._sealed(OrderAck(order.order_id, self.me, parts, parts, True))

    def _start(self, order: RelocationOrder) -> None:
        """Blocking: hand the order to the autopilot (run in a thread)."""
        ap, cfg = self.autopilot, self.config
        if cfg.orders.method == "mission":
            ap.upload_mission_xy(order.waypoints)
        else:
            ap.set_mode(Mode.GUIDED)
        if cfg.autopilot.arm and not ap.state.armed:
            ap.arm(retry_for=cfg.autopilot.arm_retry_s)
        if cfg.orders.method == "mission":
            ap.start_mission()
        else:
            ap.goto_xy(*order.waypoints[0])

    async def _cancel_order(self, status: ProgressStatus) -> None:
        task, order = self._order_task, self._order
        self._order_task = self._order = None
        if task is not None and not task.done():
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            if order is not None:
                await self._progress(order, status, 0, math.inf)

    async def _progress(self, order: RelocationOrder, status: ProgressStatus, reached: int, remaining: float) -> None:
        remaining = remaining if math.isfinite(remaining) else 0.0
        await self._publish(self.keys.progress(self.me),
                            OrderProgress(order.order_id, self.me, status, reached, len(order.waypoints), remaining))

    async def _drive(self, order: RelocationOrder) -> None:
        """Follow the order to its end, publishing progress; runs as a task."""
        cfg = self.config.orders
        tol = cfg.arrival_tolerance_m
        points = order.waypoints
        mission = cfg.method == "mission"
        period = 1.0 / cfg.progress_rate_hz
        reached = 0
        next_report = 0.0
        status = ProgressStatus.FAILED
        try:
            while reached < len(points):
                s = self.autopilot.state
                if not s.connected:
                    log.error("order %d failed: autopilot link lost", order.order_id)
                    break
                last = reached == len(points) - 1
                done = reached
                if s.distance_to_xy(*points[reached]) <= tol and (last or not mission):
                    done = reached + 1
                elif mission:
                    # the autopilot moves on by itself; MISSION_CURRENT = k+1 while heading to waypoint k
                    done = max(reached, min(s.mission_current - 1, len(points) - 1))
                if done == reached and s.mode != (Mode.AUTO if mission else Mode.GUIDED):
                    log.warning("order %d aborted: autopilot left %s for %s", order.order_id,
                                "AUTO" if mission else "GUIDED", s.mode_name)
                    status = ProgressStatus.ABORTED
                    break
                if done > reached:
                    reached = done
                    log.info("order %d: waypoint %d of %d reached", order.order_id, reached, len(points))
                    if reached < len(points) and not mission:
                        await asyncio.to_thread(self.autopilot.goto_xy, *points[reached])
                    next_report = 0.0
                now = time.monotonic()
                if now >= next_report and reached < len(points):
                    remaining = self._remaining(s, points, reached)
                    log.debug("order %d: %d/%d reached, %.1f m to go, mode %s", order.order_id, reached,
                              len(points), remaining, s.mode_name)
                    await self._progress(order, ProgressStatus.EN_ROUTE, reached, remaining)
                    next_report = now + period
                await asyncio.sleep(0.05)
            else:
                status = ProgressStatus.ARRIVED
                if cfg.hold_on_arrival:
                    await asyncio.to_thread(self.autopilot.hold)
        except AutopilotError as exc:
            log.error("order %d failed: %s", order.order_id, exc)
        s = self.autopilot.state
        if status == ProgressStatus.ARRIVED:
            log.info("order %d arrived at (%.2f, %.2f)", order.order_id, s.x, s.y)
        await self._progress(order, status, reached, self._remaining(s, points, reached))
        if self._order is order:
            self._order = None
            self._order_task = None

    @staticmethod
    def _remaining(s: Telemetry, points, reached: int) -> float:
        if reached >= len(points):
            return 0.0
        if s.x is None or s.y is None:
            return math.inf
        return path_length((s.x, s.y), points[reached:])


# --------------------------------------------------------------------------- entry points
async def main(config: RoverConfig, stop: asyncio.Event | None = None) -> int:
    """Run the daemon for `config` until SIGTERM/SIGINT (or `stop`). Returns the exit status."""
    world = load_world(config.world)
    if world.origin is None:
        raise SightlinkError(f"world {world.name!r} has no origin (lat, lon); the autopilot needs one")
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    ap_cfg = config.autopilot
    autopilot = Autopilot(ap_cfg.address, baud=ap_cfg.baud, origin=world.origin,
                          link_timeout=ap_cfg.link_timeout_s, command_timeout=ap_cfg.command_timeout_s)
    notifier = Notifier()
    autopilot.open()
    daemon = RoverDaemon(config, world, autopilot, ZenohTransport(config.zenoh), notifier)
    try:
        await daemon.run(stop)
    finally:
        notifier.close()
        autopilot.close()
    log.info("vehicle %d stopped", config.vehicle_id)
    return 0


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sightlink-rover", description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=DEFAULT_PATH, help=f"rover TOML configuration (default {DEFAULT_PATH})")
    parser.add_argument("-v", "--verbose", action="store_true", help="log details")
    parser.add_argument("--check", action="store_true", help="validate the configuration and the world, then exit")
    args = parser.parse_args(argv)
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1` dumps every thread's stack
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        config = load_config(args.config)
        if args.check:
            world = load_world(config.world)
            print(f"{args.config}: vehicle {config.vehicle_id}, fleet {config.fleet}, world {world.name}: ok")
            return 0
        return asyncio.run(main(config))
    except SightlinkError as exc:
        print(f"sightlink-rover: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli())
