"""The ground-station service itself: what it hears of the fleet, and when and how it steps in.

`GroundStation` subscribes to the roster's states, beacons, validity reports and auction news
(every frame through its stream's verifier), keeps the latest of each, and decides
(`due`): on an auction's hand-over to the ground station, after units stay missing
`hold_off_s` with no repair awarded, or (policy "central") whenever the newest report says
invalid. A decision is a placement of Algorithm 6 matched to the vehicles
(`planning.dispatch`, O(placement)), signed orders through `comms.fleet.FleetClient`, and a
published record. `main` runs it as the daemon (systemd notify, watchdog, signals).
"""

from __future__ import annotations

import asyncio
import logging
import math
import signal
import time
from typing import Any

from groundstation.serve.config import ServeConfig
from planning.errors import SightlinkError

log = logging.getLogger("groundstation.serve")


class GroundStation:
    """The service's state and decisions over an open transport (see the module docstring)."""

    def __init__(self, config: ServeConfig, world, transport, clock=None) -> None:
        from comms.auth import Extent
        from comms.clock import WallClock
        from comms.drops import Drops
        from comms.fleet import FleetClient
        from comms.protocol import Roster
        from comms.transport import FleetKeys

        self.config, self.world, self.transport = config, world, transport
        self.keys = FleetKeys(config.fleet)
        self.roster = Roster(config.vehicles, config.units)
        #: the fleet's clock (`comms.clock`): every limit is in its seconds; `clock` overrides its reading
        self.fleet_clock = config.clock or WallClock()
        self.clock = clock or self.fleet_clock.now
        self.drops = Drops()
        self.client = FleetClient(transport, self.keys, config.key, config.station_id,
                                  window_ms=int(config.window_s * 1000), drops=self.drops, clock=self.fleet_clock)
        self.signer = self.client.signer()
        # one verifier per stream (a frame that reaches two subscriptions is no replay), one counter
        self._verifiers = {name: config.key.verifier(window_ms=int(config.window_s * 1000),
                                                     skew_ms=int(config.skew_s * 1000), extent=Extent.of(world),
                                                     drops=self.drops, stream=name, clock=self.fleet_clock.stamp_ms)
                           for name in ("state", "beacon", "report", "auction")}
        self.states: dict[int, tuple[Any, float]] = {}
        self.beacons: dict[int, tuple[Any, float]] = {}
        self.reports: dict[int, tuple[Any, float]] = {}
        self.awards: dict[tuple[int, int], tuple[Any, float]] = {}
        self.missing_since: dict[int, float] = {}
        self.repairing_until: dict[int, float] = {}
        self.decisions: list[dict] = []
        self.decision_count = 0
        #: (auctioneer, event) -> unit of every call heard: an award for another is not acted on
        self.calls: dict[tuple[int, int], int] = {}
        self.started = self.clock()
        self._last_placement = -math.inf
        self._busy_until = -math.inf
        self._asked: set[tuple[int, int]] = set()
        self._wake = asyncio.Event()
        self._pending: list[dict] = []
        self._subs: list = []
        self.view = None  # a groundstation.fleetview.LiveFleet, when the live view is on

    # ---------------------------------------------------------------- wiring
    def start(self) -> None:
        k, t = self.keys, self.transport
        self._subs = [t.subscribe(k.state(), self._on_state), t.subscribe(k.beacon(), self._on_beacon),
                      t.subscribe(k.validity_report(), self._on_report), t.subscribe(k.auction_news(), self._on_auction),
                      self.transport.serve(k.gs_status(self.config.station_id), self._on_status)]

    def close(self) -> None:
        if self._subs:  # the last picture, for whoever reads the log (an XBee-only service answers no status)
            import json
            p = self.status()
            log.info("final picture: %s", json.dumps({"vehicles": [v["vehicle_id"] for v in p["vehicles"]],
                                                      **{k: p[k] for k in ("units", "decisions", "drops")}}))
        for sub in self._subs:
            sub.close()
        self._subs = []

    def reload_roster(self) -> bool:
        """SIGHUP: adopt a newer roster signed by the authority (`comms.auth.RosterFile.reload`)."""
        from comms.auth import reload_roster
        return reload_roster(self.config.key, self.drops)

    # every handler gets a frame its verifier checked: signature, the sender's role and right
    # to say it (a vehicle's own state, a unit's own beacon, an initiator's own report, an
    # auctioneer's own call or award), values in range and inside the world, freshness
    def _on_state(self, key: str, payload: bytes) -> None:
        from comms.messages import VehicleState
        self._verifiers["state"].deliver(key, payload, self._state, VehicleState)

    def _on_beacon(self, key: str, payload: bytes) -> None:
        from comms.messages import UnitBeacon
        self._verifiers["beacon"].deliver(key, payload, self._beacon, UnitBeacon)

    def _on_report(self, key: str, payload: bytes) -> None:
        from comms.messages import ValidityReport
        self._verifiers["report"].deliver(key, payload, self._report, ValidityReport)

    def _on_auction(self, key: str, payload: bytes) -> None:
        from comms.messages import AuctionAward, AuctionCall
        self._verifiers["auction"].deliver(key, payload, self._auction, (AuctionCall, AuctionAward))

    def _state(self, frame, key: str) -> None:
        if frame.sender not in self.roster.vehicles:
            self.drops.count("state: not a roster vehicle")
            return
        self.states[frame.sender] = (frame.message, self.clock())
        if self.view is not None:
            self.view.state(frame.message)

    def _beacon(self, frame, key: str) -> None:
        if frame.sender not in self.roster.units:
            self.drops.count("beacon: not a roster unit")
            return
        self.beacons[frame.sender] = (frame.message, self.clock())
        if self.view is not None:
            self.view.beacon(frame.message)

    def _report(self, frame, key: str) -> None:
        from comms.auction import disconnection
        report = frame.message
        if report.roster_digest != self.roster.digest:
            self.drops.count("report: another roster")
            return
        now = self.clock()
        self.reports[frame.sender] = (report, now)
        units, _ = disconnection(report, self.roster)
        # the newest report is the fleet's current view: units it does not miss are repaired
        for unit in list(self.missing_since):
            if unit not in units:
                del self.missing_since[unit]
        for unit in units:  # reports while a repair is under way do not count
            if now >= self.repairing_until.get(unit, -math.inf):
                self.missing_since.setdefault(unit, now)
        self._wake.set()

    def _auction(self, frame, key: str) -> None:
        from comms.messages import AuctionCall, AwardKind
        message = frame.message
        event = (message.auctioneer, message.event)
        if frame.sender not in self.roster.vehicles or message.auctioneer != frame.sender:
            self.drops.count("auction: not its auctioneer")  # a forwarded copy is for rovers only
            return
        if isinstance(message, AuctionCall):
            self.calls[event] = message.unit
            while len(self.calls) > 1024:
                self.calls.pop(next(iter(self.calls)))
            return
        award = message
        if self.calls.get(event) != award.unit:
            self.drops.count("auction: award for an event never called")  # nobody moves for it
            return
        now = self.clock()
        self.awards[event] = (award, now)
        if award.kind == AwardKind.AWARDED:
            drive = award.cost / self.config.limits.drive_speed_mps
            until = now + drive + self.config.limits.hold_off_s
            self.repairing_until[award.unit] = max(self.repairing_until.get(award.unit, -math.inf), until)
            self.missing_since.pop(award.unit, None)
        elif award.kind == AwardKind.GROUND_STATION and event not in self._asked:
            self._asked.add(event)
            self._pending.append({"kind": "auction", "auctioneer": award.auctioneer, "event": award.event,
                                  "unit": award.unit})
            self._wake.set()

    async def _on_status(self, key: str, payload: bytes):
        from groundstation.serve.status import answer
        return answer(self, payload)

    # ---------------------------------------------------------------- the picture
    def status(self) -> dict:
        """The picture a status request is answered with (`groundstation.serve.status.picture`)."""
        from groundstation.serve.status import picture
        return picture(self)

    # ---------------------------------------------------------------- decisions
    def due(self) -> tuple[dict | None, float | None]:
        """The event to act on now, if any, and else when to look again (None: on news)."""
        now = self.clock()
        lim = self.config.limits
        if lim.policy == "off":
            self._pending.clear()
            return None, None
        if lim.policy == "central":
            return self._due_central(now)
        if self._pending:
            if now - self._last_placement >= lim.min_interval_s:
                return self._pending.pop(0), None
            return None, self._last_placement + lim.min_interval_s
        stale = [u for u, t in self.missing_since.items() if self.repairing_until.get(u, -math.inf) <= now]
        if not stale:
            later = [max(t + lim.hold_off_s, self.repairing_until.get(u, -math.inf))
                     for u, t in self.missing_since.items()]
            return None, min(later) if later else None
        when = max(min(self.missing_since[u] for u in stale) + lim.hold_off_s, self._last_placement + lim.min_interval_s)
        if when > now:
            return None, when
        return {"kind": "hold_off", "units": sorted(stale),
                "missing_s": {str(u): round(now - self.missing_since[u], 3) for u in sorted(stale)}}, None

    def _due_central(self, now: float) -> tuple[dict | None, float | None]:
        """Central policy: the fleet is re-placed whenever the newest report says invalid, once
        the last placement's drives had time to end and min_interval_s has passed."""
        from comms.auction import disconnection

        if not self.reports:
            return None, None
        initiator, (report, _) = max(self.reports.items(), key=lambda kv: kv[1][1])
        if report.valid:
            return None, None
        when = max(self._last_placement + self.config.limits.min_interval_s, self._busy_until)
        if when > now:
            return None, when
        units, _ = disconnection(report, self.roster)
        return {"kind": "invalid", "initiator": initiator, "round_id": report.round_id, "units": sorted(units)}, None

    async def decide(self, event: dict) -> dict:
        """Placement and orders for `event`; the published decision."""
        from planning.dispatch import dispatch
        from planning.world import require_free

        self._last_placement = self.clock()
        self.decision_count += 1
        now = self.clock()
        lim = self.config.limits
        decision: dict[str, Any] = {"decision": self.decision_count, "station_id": self.config.station_id,
                                    "time_ms": self.fleet_clock.stamp_ms(), "event": event}
        vehicles, units, left_out = {}, {}, {}
        for v in self.roster.vehicles:
            entry = self.states.get(v)
            if entry is None:
                left_out[str(v)] = "no state heard"
            elif now - entry[1] > lim.state_max_age_s:
                left_out[str(v)] = f"state {now - entry[1]:.1f} s old"
            elif entry[0].x is None or entry[0].y is None:
                left_out[str(v)] = "no position"
            else:
                vehicles[v] = (float(entry[0].x), float(entry[0].y))
        for u in self.roster.units:
            entry = self.beacons.get(u)
            if entry is None:
                left_out[str(u)] = "no beacon heard"
            elif now - entry[1] > lim.state_max_age_s:
                left_out[str(u)] = f"beacon {now - entry[1]:.1f} s old"
            else:
                units[u] = (float(entry[0].x), float(entry[0].y))
        for table in (vehicles, units):
            for ident, xy in list(table.items()):
                try:
                    require_free(self.world, [xy])
                except SightlinkError:
                    left_out[str(ident)] = "position not in free space"
                    del table[ident]
        decision["inputs"] = {"vehicles": {str(k): list(v) for k, v in vehicles.items()},
                              "units": {str(k): list(v) for k, v in units.items()}, "left_out": left_out}
        if not vehicles or not units:
            decision.update(placement=None, orders=[], outcome="no_vehicles" if not vehicles else "no_units")
            return await self._publish(decision)
        try:
            plan = await asyncio.to_thread(dispatch, self.world, vehicles, units, sight_range=lim.range_m,
                                           clearance=lim.clearance_m, arrived_m=lim.arrived_m,
                                           max_waypoints=lim.max_waypoints)
        except SightlinkError as exc:
            decision.update(placement=None, orders=[], outcome="no_placement", reason=str(exc))
            return await self._publish(decision)
        decision["placement"] = {
            "case": plan.case, "regions": plan.regions, "covers": [list(c) for c in plan.covers],
            "components": [list(c) for c in plan.components], "idle": list(plan.idle),
            "unreachable": list(plan.unreachable), "unsafe": list(plan.unsafe),
            "total_cost_m": round(plan.total_cost, 3)}
        # the fleet now drives to the placement: leave the units alone until it can be there
        drive = max((o.cost for o in plan.orders), default=0.0) / lim.drive_speed_mps
        until = self.clock() + drive + lim.hold_off_s
        self._busy_until = until
        for unit in set(self.missing_since) | set(event.get("units", [])) | {event.get("unit")} - {None}:
            self.repairing_until[unit] = max(self.repairing_until.get(unit, -math.inf), until)
            self.missing_since.pop(unit, None)  # a report after the drive starts the hold-off again
        outcomes = await asyncio.gather(*(self._order(o) for o in plan.orders))
        decision["orders"] = outcomes
        accepted = [o for o in outcomes if o["status"] == "accepted"]
        decision["outcome"] = ("ordered" if len(accepted) == len(outcomes) and outcomes else
                               "partly_ordered" if accepted else "in_place" if not outcomes else "not_ordered")
        return await self._publish(decision)

    async def _order(self, order) -> dict:
        out = {"vehicle": order.vehicle, "goal": list(order.goal), "patrol": order.patrol,
               "cost_m": round(order.cost, 3), "waypoints": [list(w) for w in order.waypoints]}
        lim = self.config.limits
        try:
            result = await self.client.send_order(order.vehicle, order.waypoints, expiry_s=lim.order_expiry_s,
                                                  reply_timeout=lim.reply_timeout_s, wait=False)
        except Exception as exc:  # noqa: BLE001 - a transport failing mid-order is an outcome, not a crash
            log.warning("order to vehicle %d failed: %s", order.vehicle, exc)
            return {**out, "order_id": None, "status": "error", "reason": str(exc)}
        return {**out, "order_id": result.order_id, "status": result.status, "reason": result.reason}

    async def _publish(self, decision: dict) -> dict:
        from comms.station import seal_json
        from comms.transport import TransportError
        self.decisions = (self.decisions + [decision])[-self.config.limits.keep_decisions:]
        if self.view is not None:
            self.view.orders(decision.get("orders", []))
        log.info("decision %d on %s: %s, %d order(s)", decision["decision"], decision["event"]["kind"],
                 decision["outcome"], len(decision.get("orders", [])))
        try:
            await self.transport.publish(self.keys.gs_decisions(self.config.station_id), seal_json(self.signer, decision))
        except TransportError as exc:
            self.drops.count("decision not published")
            log.warning("decision %d not published: %s", decision["decision"], exc)
        return decision

    async def run(self, stop: asyncio.Event) -> None:
        """Act on events until `stop` is set."""
        self.start()
        try:
            while not stop.is_set():
                self.drops.summary(time.monotonic())  # at most one line per interval (comms.drops)
                event, when = self.due()
                if event is not None:
                    try:
                        await self.decide(event)
                    except Exception:  # noqa: BLE001 - one failed decision must not end the service
                        log.exception("decision on %s failed", event)
                        self.drops.count("decision failed")
                    continue
                self._wake.clear()
                timeout = 1.0 if when is None else max(0.0, min(1.0, when - self.clock()))
                waits = [asyncio.ensure_future(self._wake.wait()), asyncio.ensure_future(stop.wait())]
                await asyncio.wait(waits, timeout=self.fleet_clock.wall(timeout), return_when=asyncio.FIRST_COMPLETED)
                for w in waits:
                    w.cancel()
        finally:
            self.close()


def _warm(world) -> None:
    """One tiny placement on `world` (two free points): its modules imported, its kernels compiled."""
    import numpy as np

    from planning.dispatch import dispatch

    rng = np.random.default_rng(0)
    points = rng.uniform(np.array(world.bounds[:2]), np.array(world.bounds[2:]), (256, 2))
    points = points[world.contains(points)]
    if len(points) >= 2:
        try:
            dispatch(world, {1: tuple(points[0])}, {2: tuple(points[1])})
        except SightlinkError:  # a placement that cannot be made still compiled what it used
            pass


async def main(config: ServeConfig, world, foxglove: int | None = None, foxglove_host: str = "127.0.0.1") -> int:
    from comms.multi_transport import fleet_transport
    from comms.transport import TransportError
    from comms.service import Notifier

    # the placement takes seconds to import and compile: done in the first decision, the import
    # would block the loop while states queue (every state then looks stale) and the first
    # placement would come late; one tiny placement now, before the service is ready
    _warm(world)

    notifier = Notifier()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    transport = fleet_transport(config.fleet, zenoh=config.zenoh, xbee=config.xbee)
    try:
        await transport.open()
    except TransportError as exc:
        raise SightlinkError(f"cannot open the transport: {exc}") from None
    station = GroundStation(config, world, transport)
    loop.add_signal_handler(signal.SIGHUP, station.reload_roster)
    live = None
    if foxglove is not None:
        from groundstation.fleetview import LiveFleet, start_live

        try:
            live, view = start_live(world, foxglove, foxglove_host, name=f"sightlink fleet {config.fleet}")
        except SightlinkError:
            await transport.close()
            raise
        station.view = LiveFleet(view, config.limits.range_m)
        logging.getLogger().addHandler(station.view.handler())
        log.info("live Foxglove view on ws://%s:%d", foxglove_host, foxglove)
    watchdog = None
    if notifier.watchdog_interval:
        async def ping() -> None:
            while True:
                notifier.notify("WATCHDOG=1")
                await asyncio.sleep(notifier.watchdog_interval)
        watchdog = asyncio.ensure_future(ping())
    task = asyncio.ensure_future(station.run(stop))
    notifier.notify("READY=1", f"STATUS=serving fleet {config.fleet} as station {config.station_id}")
    log.info("serving fleet %s as station %d on %s", config.fleet, config.station_id,
             config.zenoh.listen + config.zenoh.connect if config.zenoh else "xbee")
    try:
        await stop.wait()
        notifier.notify("STOPPING=1")
        await asyncio.wait_for(task, 10.0)
    finally:
        if watchdog is not None:
            watchdog.cancel()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        await transport.close()
        notifier.close()
        if live is not None:
            live.stop()
    return 0
