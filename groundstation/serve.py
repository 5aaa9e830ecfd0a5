"""`sightlink-gs serve`: the ground-station service — the fleet's picture, and placements on demand.

    sightlink-gs serve --config /etc/sightlink/gs.toml

One asyncio loop, run by systemd (`systemd/sightlink-gs.service`, Type=notify, watchdog):

- keeps the latest authenticated state of every vehicle (`FleetKeys.state`), beacon of every
  unit (`FleetKeys.beacon`), validity report (`FleetKeys.validity_report`) and auction award
  (`FleetKeys.auction_news`) of the roster, and answers status requests on its own key
  `FleetKeys.gs_status(station_id)` with that picture (`comms.station`; `sightlink-gs fleet
  status --via-service` prints it);
- steps in when the fleet cannot repair itself: on an `AuctionAward` of kind GROUND_STATION
  (the auction found no rover that can help, `comms.auction`), or when units stay missing
  from the validity reports for `hold_off_s` with no rover awarded their repair. It then
  computes a placement with Algorithm 6 for the units in service and matches the vehicles to
  its points (`planning.dispatch`), and sends each moving vehicle a signed order through
  `comms.fleet.FleetClient`, the path `sightlink-gs fleet goto` takes;
- publishes every decision (event, inputs, placement, orders, outcome) as authenticated
  JSON on `FleetKeys.gs_decisions(station_id)`.

Transports come and go (Zenoh reconnects its endpoints, the XBee port is reopened): a
failed publish or order is recorded in the decision, never fatal. SIGTERM/SIGINT end the
loop, close the transports and exit 0. Bad configuration: one line on stderr, exit 2
(`--check` validates and exits). Every key of the configuration is described in
`systemd/gs.example.toml`.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from planning.errors import SightlinkError

log = logging.getLogger(__name__)

DEFAULT_PATH = "/etc/sightlink/gs.toml"


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="ground-station service: fleet status, placements when the fleet asks",
                              description=__doc__.splitlines()[0])
    p.add_argument("--config", default=DEFAULT_PATH, help=f"service TOML file (default {DEFAULT_PATH})")
    p.add_argument("--check", action="store_true", help="validate the configuration and the world, then exit")
    p.add_argument("--foxglove", type=int, metavar="PORT",
                   help="serve a live Foxglove view of the fleet on ws://HOST:PORT (see README: Foxglove)")
    p.add_argument("--foxglove-host", default="127.0.0.1", metavar="HOST",
                   help="address of the live view (default 127.0.0.1, loopback only)")
    p.set_defaults(handler=_serve)


# --------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class Limits:
    hold_off_s: float = 10.0         # units missing this long with no repair awarded: step in
    min_interval_s: float = 30.0     # at least this long between two placements
    state_max_age_s: float = 10.0    # older vehicle states (and beacons) are not used
    clearance_m: float = 0.5         # kept from obstacles by every path sent
    arrived_m: float = 0.5           # a vehicle this close to its point gets no order
    range_m: float | None = None     # line-of-sight range cap of the placement
    order_expiry_s: float = 60.0     # an order is void after this
    reply_timeout_s: float = 5.0     # wait for a vehicle to take an order
    max_waypoints: int = 64          # longest order sent (the rover's orders.max_waypoints)
    drive_speed_mps: float = 1.0     # to turn an awarded repair's cost into its drive time
    keep_decisions: int = 16         # decisions kept for status
    # when to place the fleet: "fallback" (the auction hands a unit over, or units stay missing
    # hold_off_s with no repair awarded), "central" (whenever the newest validity report says
    # invalid: the whole fleet re-placed from what the service hears), "off" (watch only)
    policy: str = "fallback"


@dataclass(frozen=True)
class ServeConfig:
    fleet: str
    station_id: int
    world: str
    key: Any = field(repr=False)      # comms.auth.Credentials: the station's own identity and the roster
    vehicles: tuple[int, ...]
    units: tuple[int, ...]
    zenoh: Any = None                # comms.zenoh_transport.ZenohSettings
    xbee: Any = None                 # comms.xbee_transport.XBeeConfig
    limits: Limits = Limits()
    window_s: float = 30.0
    source: str = "<memory>"
    skew_s: float = 2.0
    clock: Any = None                # comms.clock.FleetClock ([clock]); None: the wall's


POLICIES = ("fallback", "central", "off")

_SCHEMA: dict[str, dict[str, tuple[type, ...]]] = {
    "": {"fleet": (str,), "station_id": (int,), "world": (str,)},
    "security": {"identity_file": (str,), "roster_file": (str,), "authority_file": (str,), "key_file": (str,),
                 "window_s": (int, float), "skew_s": (int, float)},
    "zenoh": {"mode": (str,), "listen": (list,), "connect": (list,)},
    "roster": {"vehicles": (list,), "units": (list,)},
    "clock": {"speedup": (int, float), "origin_unix": (int, float)},
    "limits": {name: ((str,) if name == "policy" else (int,) if name in ("max_waypoints", "keep_decisions")
                      else (int, float)) for name in Limits.__dataclass_fields__},
}
#: [limits]: (zero allowed, upper bound) of each value; times in seconds, lengths in metres
_LIMITS: dict[str, tuple[bool, float]] = {
    "hold_off_s": (True, 3600.0), "min_interval_s": (True, 86400.0), "state_max_age_s": (False, 3600.0),
    "clearance_m": (True, 50.0), "arrived_m": (True, 100.0), "range_m": (False, 1e5),
    "order_expiry_s": (False, 86400.0), "reply_timeout_s": (False, 600.0),
    "max_waypoints": (False, 765), "drive_speed_mps": (False, 100.0), "keep_decisions": (False, 10_000),
}


def load_config(path: str | os.PathLike) -> ServeConfig:
    from planning.inputs import read_toml
    p = Path(path)
    data = read_toml(p, what="ground-station configuration", max_bytes=1 << 20, max_depth=8)
    return parse_config(data, str(p), p.parent)


def parse_config(data: dict, source: str = "<memory>", base: Path | None = None) -> ServeConfig:
    """Validate a parsed gs.toml; the first problem is one SightlinkError naming the key."""
    from comms.daemonconfig import (check_schema, config_path, fleet_name, interval, number, world_name, xbee_config,
                                     zenoh_settings)

    def fail(key: str, message: str) -> SightlinkError:
        return SightlinkError(f"{source}: {key}: {message}")

    check_schema(data, _SCHEMA, fail, own=("xbee",))
    for name in ("fleet", "world"):
        if name not in data:
            raise fail(name, "missing (required)")
    fleet_name(data["fleet"], fail)
    station = data.get("station_id", 0xFF00)
    if not 0xFF00 <= station <= 0xFFFE:
        raise fail("station_id", f"must be in {0xFF00}..{0xFFFE} (the ground stations' ids), got {station}")
    world = world_name(data["world"], base)

    sec = data.get("security", {})

    def path_of(value: str, key: str) -> Path:
        return config_path(value, key, base, fail)

    from comms.auth import Role, credentials_from_table
    key = credentials_from_table(sec, station, Role.GROUND_STATION, path_of, fail, str(data["fleet"]))
    window_s = float(sec.get("window_s", 30.0))
    if not 1 <= window_s <= 600:
        raise fail("security.window_s", f"must be in 1..600 s, got {window_s:g}")
    skew_s = float(sec.get("skew_s", 2.0))
    if not 0 < skew_s <= window_s:
        raise fail("security.skew_s", f"must be in 0..window_s ({window_s:g}) s and > 0, got {skew_s:g}")

    roster = data.get("roster", {})
    ids = {}
    for kind in ("vehicles", "units"):
        items = roster.get(kind, [])
        if not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < 0xFF00 for i in items):
            raise fail(f"roster.{kind}", "expected a list of ids in 0..65279")
        if len(set(items)) != len(items):
            raise fail(f"roster.{kind}", "ids must be unique")
        ids[kind] = tuple(sorted(items))
    if not ids["vehicles"]:
        raise fail("roster.vehicles", "at least one vehicle is needed")
    try:
        from comms.protocol import Roster
        Roster(ids["vehicles"], ids["units"])
    except ValueError as exc:
        raise fail("roster", str(exc)) from None

    zenoh = zenoh_settings(data["zenoh"], fail) if "zenoh" in data else None
    xbee = xbee_config(data["xbee"], source) if "xbee" in data else None
    if zenoh is None and xbee is None:
        raise fail("zenoh", "no transport: give a [zenoh] table, an [xbee] table, or both")

    lim = dict(data.get("limits", {}))
    if lim.get("policy", "fallback") not in POLICIES:
        raise fail("limits.policy", f"must be one of {', '.join(POLICIES)}, got {lim['policy']!r}")
    if lim.get("max_waypoints", 1) > 765:
        raise fail("limits.max_waypoints", "at most 765 waypoints fit one order (255 parts of 3)")
    for name, value in lim.items():
        if name == "policy":
            continue
        zero, hi = _LIMITS[name]
        check = interval if name.endswith("_s") else number
        check(value, f"limits.{name}", fail, zero=zero, hi=hi)
    limits = Limits(**{k: (float(v) if isinstance(Limits.__dataclass_fields__[k].default, float)
                           or k == "range_m" else v) for k, v in lim.items()})
    from comms.clock import clock_from_table
    return ServeConfig(str(data["fleet"]), station, world, key, ids["vehicles"], ids["units"], zenoh, xbee,
                       limits, window_s, source, skew_s, clock_from_table(data.get("clock"), fail))



def config_text(fleet: str, world: str, *, key_file: str | None = None, vehicles: list[int], units: list[int],
                station_id: int = 0xFF00, zenoh: dict | None = None, xbee: dict | None = None,
                limits: dict | None = None, security: dict | None = None, clock: dict | None = None) -> str:
    """A gs.toml for scripts that start the service (the mission, tests); `zenoh`, `xbee`,
    `limits`, `security` (the identity files, `comms.auth.security_table`; else the bench
    `key_file`) and `clock` (`comms.clock`) are whole tables."""
    from comms.daemonconfig import toml_text

    return toml_text({"fleet": fleet, "station_id": station_id, "world": world},
                     {"security": security or {"key_file": key_file}, "roster": {"vehicles": list(vehicles), "units": list(units)},
                      "zenoh": zenoh, "xbee": xbee, "limits": limits, "clock": clock})

# --------------------------------------------------------------------------- the service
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
        from comms.station import NONCE_SIZE, seal_json
        from comms.transport import Reply
        if len(payload) != NONCE_SIZE:
            self.drops.count("status: bad request")
            return Reply(b"status request must be a 16-byte nonce", ok=False)
        return Reply(seal_json(self.signer, self.status(), payload))

    # ---------------------------------------------------------------- the picture
    def status(self) -> dict:
        from comms.auction import disconnection
        from comms.fleet import state_json
        now = self.clock()
        vehicles = [{**state_json(s), "age_s": round(now - t, 3)} for _, (s, t) in sorted(self.states.items())]
        units = [{"unit_id": b.unit_id, "x": b.x, "y": b.y, "fix": b.fix, "age_s": round(now - t, 3)}
                 for _, (b, t) in sorted(self.beacons.items())]
        validity = None
        if self.reports:
            initiator, (report, t) = max(self.reports.items(), key=lambda kv: kv[1][1])
            missing = self.roster.ids(report.missing) or frozenset()
            validity = {"initiator": initiator, "round_id": report.round_id, "valid": report.valid,
                        "missing_vehicles": sorted(v for v in missing if v in self.roster.vehicles),
                        "missing_units": list(disconnection(report, self.roster)[0]),
                        "age_s": round(now - t, 3)}
        return {"fleet": self.config.fleet, "station_id": self.config.station_id,
                "uptime_s": round(now - self.started, 3),
                "roster": {"vehicles": list(self.roster.vehicles), "units": list(self.roster.units)},
                "vehicles": vehicles, "units": units, "validity": validity,
                "missing_since_s": {str(u): round(now - t, 3) for u, t in sorted(self.missing_since.items())},
                "decisions": self.decision_count, "recent_decisions": self.decisions[-3:],
                "drops": dict(self.drops.totals), "connected": self.transport.connected()}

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
            plan = await asyncio.to_thread(dispatch, self.world, vehicles, units, range=lim.range_m,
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


# --------------------------------------------------------------------------- fleet status --via-service
def print_status(conn, station: int, as_json: bool, timeout: float = 3.0) -> int:
    """`sightlink-gs fleet status --via-service`: the service's picture, printed."""
    import json

    from comms.station import ask_status
    from comms.transport import FleetKeys
    from comms.zenoh_transport import ZenohTransport

    async def ask() -> dict:
        async with ZenohTransport(conn.zenoh) as transport:
            deadline = time.monotonic() + timeout
            while not transport.connected() and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            return await ask_status(transport, FleetKeys(conn.fleet), station, conn.key, timeout)

    picture = asyncio.run(ask())
    if as_json:
        print(json.dumps(picture))
        return 0
    print(f"fleet {picture['fleet']} (service {picture['station_id']}, up {picture['uptime_s']:.0f} s): "
          f"{len(picture['vehicles'])} vehicle(s), {len(picture['units'])} unit(s), "
          f"{picture['decisions']} decision(s)")
    print(f"{'id':>5} {'mode':<8} {'x':>9} {'y':>9} {'order':>10} {'age':>6}")
    for v in picture["vehicles"]:
        xy = [f"{c:>9.2f}" if c is not None else f"{'-':>9}" for c in (v["x"], v["y"])]
        print(f"{v['vehicle_id']:>5} {v['mode']:<8} {xy[0]} {xy[1]} {v['order_id'] or '-':>10} {v['age_s']:>6.1f}")
    for u in picture["units"]:
        print(f"{'unit':>5} {u['unit_id']:<8} {u['x']:>9.2f} {u['y']:>9.2f} {'':>10} {u['age_s']:>6.1f}")
    validity = picture["validity"]
    if validity is not None:
        state = "valid" if validity["valid"] else f"INVALID, units missing {validity['missing_units']}"
        print(f"validity (vehicle {validity['initiator']}, {validity['age_s']:.1f} s ago): {state}")
    return 0


# --------------------------------------------------------------------------- entry
def _serve(args: argparse.Namespace) -> int:
    from planning.loaders import load_world
    config = load_config(args.config)
    world = load_world(config.world)
    if args.check:
        print(f"{config.source}: fleet {config.fleet}, station {config.station_id}, world {world.name}, "
              f"{len(config.vehicles)} vehicle(s), {len(config.units)} unit(s)")
        return 0
    if args.foxglove is not None and not 0 < args.foxglove < 65536:
        raise SightlinkError(f"--foxglove must be a TCP port in 1..65535, got {args.foxglove}")
    return asyncio.run(main(config, world, foxglove=args.foxglove, foxglove_host=args.foxglove_host))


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
