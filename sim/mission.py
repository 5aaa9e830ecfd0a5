"""`sightlink-sim mission`: the whole fleet as separate processes on loopback, measured.

A line-of-sight mission (dissertation §3.8.2) on a world, for a duration of simulated time,
sped up, from a seed:

1. the units' motion is drawn in free space (`sim.mobility`: random waypoint, nomadic groups,
   or a BonnMotion `.movements` file) and the rovers are placed so that the start state is
   communication-valid: a placement (Algorithm 6, `planning.placement.place`) for the units'
   start positions, spare rovers beside a placed one (`initial_placement`);
2. the processes start, each with its own configuration file and log: the XBee emulator
   (`sightlink-sim radio`, when the transport includes xbee; module positions from the state
   and beacon frames that pass through it), one vehicle simulator per rover (`sightlink-sim
   vehicle`, or real ArduPilot Rover SITL with `--ardupilot BIN`, `sim.sitl`), one rover daemon
   per vehicle (`sightlink-rover`, roster, sensing, validity and recovery tables), per unit a
   gpsd fed by gpsfake with the NMEA (`sim.nmea`) of its motion, timed for the speed-up, and a
   unit daemon (`sightlink-unit`) reading it, and — once every unit reports, so that units
   still starting never look like strays — the ground-station service (`sightlink-gs serve`).
   With camera sensing each rover's `[sensing] camera` is an MJPEG stream of its rendered view
   (`sim.camera_feed`). Zenoh peers listen on 127.0.0.1 and meet through this process's
   session (gossip); the mission's clock starts when the units start to walk;
3. this process watches: every state, beacon, validity report, auction message, repair
   decision, order progress and ground-station decision (over Zenoh, or from the radio's tap
   for an XBee-only fleet), gpsd's own reports of each unit (which NMEA instant gpsd is
   playing: the units' clocks), and every process's CPU time and memory (/proc);
4. after the duration it stops everything and reports (`sim.mission_report`): the share of
   trace instants at which the true state is valid, the share at which the fleet's published
   validity equals it, the disconnections, the times to their detection and repair, the
   repairs tried / succeeded / handed to the ground station, messages and bytes per
   transport, CPU and memory per daemon, and whether every daemon stayed up.

Truth: a vehicle is where its simulator says (the rover's published state, which comes from
the simulator's telemetry, interpolated); a unit is where its motion puts it at the NMEA
instant its gpsd was playing then. Simulated time is `speedup` × wall time since the fleet was
up; every daemon reads the same simulated time (`[clock]` in its configuration,
`comms.clock.ScaledClock`), so their periods and windows are simulated seconds whatever the
speed-up, except on a radio, capped at what its channel carries in wall time
(`daemon_rates`). The simulators run with the GCS failsafe on (`FAILSAFE`). Exit status 0 when every daemon stayed up, 1 otherwise, 2 for bad input.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import logging
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planning.errors import SightlinkError
from planning.world import World
from sim.mission_report import (
    Truth, agreement, auction_counts, detection_delays, episodes, quantiles, repair_counts, repair_times, truth_timeline, verdict,
)
from sim.mobility import TRACE_STEP_S, Movement
from sim.processes import Processes, free_port

log = logging.getLogger(__name__)

FLEET = "mission"
#: unit ids are FIRST_UNIT, FIRST_UNIT + 1, ... (vehicles are 1..n, n <= 32); with camera sensing
#: a unit's id is its ArUco marker's, and DICT_4X4_50 has ids 0..49
FIRST_UNIT = 33
MAX_MARKER_ID = 49
STATION_ID = 0xFF00
TRANSPORTS = ("zenoh", "xbee", "both")
SENSINGS = ("geometry", "camera")
#: the built-in mission: it finishes in under two minutes on a 2-core machine
DEFAULT = dict(world="urban", duration=120.0, speedup=4.0, seed=1, vehicles=4, units=4, mobility="nomadic",
               transport="zenoh", sensing="geometry", loss=0.0, range=60.0)


def nmea_rate_hz(speedup: float) -> float:
    """NMEA epochs per simulated second of the units' gpsfake feeds: up to 8 a wall second."""
    return float(min(4.0, max(1.0, 8.0 / speedup)))

#: wall seconds a unit stands at its start before walking (gpsd and the unit daemons come up meanwhile);
#: the mission's clock starts when they walk
LEAD_WALL_S = 15.0
#: the simulators' GCS failsafe is on, as on a fielded rover: a daemon whose heartbeats stop
#: (one a simulated second, `rover.daemon.open_autopilot`) has its vehicle held by the autopilot
FAILSAFE = {"FS_GCS_ENABLE": 1}
#: wall seconds to wait for the fleet to come up
START_TIMEOUT_S = 90.0


@dataclass(frozen=True)
class MissionSpec:
    world: str = DEFAULT["world"]
    duration_s: float = DEFAULT["duration"]
    speedup: float = DEFAULT["speedup"]
    seed: int = DEFAULT["seed"]
    vehicles: int = DEFAULT["vehicles"]
    units: int = DEFAULT["units"]
    mobility: str = DEFAULT["mobility"]
    transport: str = DEFAULT["transport"]
    sensing: str = DEFAULT["sensing"]
    loss: float = DEFAULT["loss"]
    range_m: float | None = DEFAULT["range"]
    repair: bool = True
    ardupilot: str | None = None
    ardupilot_defaults: str | None = None

    def __post_init__(self) -> None:
        def need(ok: bool, message: str) -> None:
            if not ok:
                raise SightlinkError(message)
        need(math.isfinite(self.duration_s) and 0 < self.duration_s <= 86_400, "--duration must be in (0, 86400] s")
        need(math.isfinite(self.speedup) and 0 < self.speedup <= 50, "--speedup must be in (0, 50]")
        need(1 <= self.vehicles <= 32, "--vehicles must be in 1..32")
        need(0 <= self.units <= 64, "--units must be in 0..64")
        need(self.transport in TRANSPORTS, f"--transport must be one of {', '.join(TRANSPORTS)}")
        need(self.sensing in SENSINGS, f"--sensing must be one of {', '.join(SENSINGS)}")
        need(math.isfinite(self.loss) and 0 <= self.loss < 1, "--loss must be in [0, 1)")
        need(self.loss == 0 or self.transport != "zenoh", "--loss applies to the radio: use --transport xbee or both")
        need(self.range_m is None or (math.isfinite(self.range_m) and self.range_m > 0), "--range must be > 0")
        need(self.sensing != "camera" or FIRST_UNIT + self.units - 1 <= MAX_MARKER_ID,
             f"--sensing camera: marker ids go up to {MAX_MARKER_ID}, so at most {MAX_MARKER_ID - FIRST_UNIT + 1} units")
        need(self.mobility in ("random_waypoint", "nomadic") or self.mobility.endswith(".movements"),
             "--mobility must be random_waypoint, nomadic or a BonnMotion FILE.movements")

    @property
    def radio(self) -> bool:
        return self.transport in ("xbee", "both")

    @property
    def zenoh(self) -> bool:
        return self.transport in ("zenoh", "both")


# --------------------------------------------------------------------------- planning the mission
def unit_motion(world: World, spec: MissionSpec) -> tuple[Movement, ...]:
    """The units' motion for the mission (ids FIRST_UNIT...)."""
    from sim import mobility

    ids = list(range(FIRST_UNIT, FIRST_UNIT + spec.units))
    if spec.units == 0:
        return ()
    if spec.mobility == "random_waypoint":
        return mobility.random_waypoint(world, spec.units, spec.duration_s, seed=spec.seed, ids=ids)
    if spec.mobility == "nomadic":
        groups = [3] * (spec.units // 3) + ([spec.units % 3] if spec.units % 3 else [])
        return mobility.nomadic(world, groups, spec.duration_s, seed=spec.seed, ids=ids)
    read = mobility.read_movements(spec.mobility)
    if len(read) < spec.units:
        raise SightlinkError(f"{spec.mobility} holds {len(read)} units, --units asks for {spec.units}")
    out = tuple(Movement(FIRST_UNIT + k, m.waypoints) for k, m in enumerate(read[: spec.units]))
    bad = [m.node for m in out if not world.contains(m.waypoints[:, 1:]).all()]
    if bad:
        raise SightlinkError(f"{spec.mobility}: units {bad} leave the free space of '{world.name}'")
    return out


def initial_placement(world: World, units: np.ndarray, n: int, range_m: float | None,
                      rng: np.random.Generator) -> np.ndarray | None:
    """n vehicle positions at which the state with `units` is communication-valid, or None.

    Algorithm 6 (`planning.placement.place`) covers the units; its static placement may use
    fewer vehicles than there are: each spare one stands where it sees a placed vehicle, within
    10 m of it. Without units the vehicles stand in a small cluster that sees itself.
    """
    from planning.network import check_network
    from planning.placement import place
    from planning.visibility import visible_pairs

    if len(units):
        p = place(world, units, n, range=range_m)
        if p.case not in ("single", "static"):
            return None
        points = [np.asarray(a.goal, float) for a in p.assignments if not a.patrol][:n]
    else:
        lo, hi = np.array(world.bounds[:2]), np.array(world.bounds[2:])
        cand = rng.uniform(lo, hi, (256, 2))
        cand = cand[world.contains(cand)]
        if not len(cand):
            return None
        points = [cand[0]]
    while len(points) < n:
        base = points[int(rng.integers(len(points)))]
        r = 10.0 * np.sqrt(rng.random(64))
        a = rng.uniform(0, 2 * np.pi, 64)
        cand = base + np.c_[r * np.cos(a), r * np.sin(a)]
        cand = cand[world.contains(cand) & (np.hypot(*(cand - base).T) > 2.0)]
        if not len(cand):
            continue
        ok = visible_pairs(world, np.repeat(base[None], len(cand), 0), cand, range=range_m)
        if ok.any():
            points.append(cand[int(np.flatnonzero(ok)[0])])
    q = np.array(points, float)
    return q if check_network(world, q, units.reshape(-1, 2), range=range_m).valid else None


@dataclass(frozen=True, eq=False)
class Plan:
    world: World
    world_ref: str
    movements: tuple[Movement, ...]
    starts: np.ndarray  # (n, 2) vehicle start positions


def plan_mission(spec: MissionSpec, movements: Sequence[Movement] | None = None,
                 starts: np.ndarray | None = None) -> Plan:
    """The world, the units' motion and the rovers' start positions (given ones are checked)."""
    from planning.loaders import load_world
    from planning.network import check_network

    world = load_world(spec.world)
    if world.origin is None:
        raise SightlinkError(f"world '{world.name}' has no origin; the simulated autopilots and gpsd need one")
    ref = os.path.abspath(spec.world) if os.path.exists(spec.world) else spec.world
    rng = np.random.default_rng(spec.seed)
    if movements is not None:
        movements = tuple(movements)
    for attempt in range(20):
        moves = movements if movements is not None else unit_motion(
            world, spec if attempt == 0 else _reseeded(spec, attempt))
        u = np.array([m.position(0.0) for m in moves], float).reshape(-1, 2)
        if starts is not None:
            q = np.asarray(starts, float).reshape(-1, 2)
            if len(q) != spec.vehicles:
                raise SightlinkError(f"{spec.vehicles} vehicles need {spec.vehicles} start positions, got {len(q)}")
            if not check_network(world, q, u, range=spec.range_m).valid:
                raise SightlinkError("the given start positions do not make a valid state")
            return Plan(world, ref, moves, q)
        q = initial_placement(world, u, spec.vehicles, spec.range_m, rng)
        if q is not None:
            return Plan(world, ref, moves, q)
        if movements is not None:
            break
    raise SightlinkError(f"no valid start for {spec.vehicles} vehicles and these units on '{world.name}' "
                         f"with range {spec.range_m} (try more --vehicles, a longer --range or another --seed)")


def _reseeded(spec: MissionSpec, attempt: int) -> MissionSpec:
    from dataclasses import replace

    return replace(spec, seed=spec.seed * 1000 + attempt)


def daemon_rates(speedup: float, radio: bool = False) -> dict[str, float]:
    """Rates and periods of the daemons, in simulated seconds (the fleet's clock, `comms.clock`).

    Every daemon reads the simulation's time, so the protocol's constants are the same at any
    speed-up and the mission's outcome does not depend on it. They are chosen so that a
    daemon keeps up at 4x on a busy 2-core machine (a validity round's budget of 1.5 s is
    0.375 wall s there, the bidding window 1.5 wall s); at 10x the planner gets fewer than its
    iterations and bids come late.

    On a radio (`radio`) every member shares one channel, which the emulator carries in wall
    time: states and beacons are capped at 2 a wall second, a round a wall second, positions
    trusted for 3 wall seconds, so a sped-up radio mission reacts more slowly in simulated time
    rather than saturating the channel (its outcome does depend on the speed-up).
    """
    rates = {
        "state_rate_hz": 2.0,
        "beacon_rate_hz": 2.0,
        # what a rover sees is worked out often (geometry is cheap) and a change starts a round
        # soon: together they keep a rover's published validity within 2 s of the truth
        "sensing_period_s": 0.25,
        "validity_period_s": 1.0,
        "validity_min_gap_s": 0.25,
        # a position heard is trusted this long: two states or beacons may be missed
        "max_age_s": 1.0,
        "budget_ms": 1500,
        "retry_ms": 300,
        # the bidding window is a bound: the auctioneer decides once every rover has bid, and a
        # bid's planning is bounded by work (`iterations`) as well as by time, so the bids are
        # the same at any speed-up where the window leaves the planner its iterations (RRT* here:
        # 1-4 wall ms an iteration on a busy 2-core machine; 6 s is 1.5 wall s at 4x)
        "bid_ms": 6000,
        "answer_ms": 1500,
        "plan_time_s": 5.0,
        "iterations": 400,
        # a unit is left alone after a repair drive for the few rounds that see the winner's new position
        "hold_off_s": 3.0,
    }
    # no periodic task more often than the machine carries: 10 states a wall second, sensing
    # every 50 wall ms (above 5x the simulated rates fall; a position is then trusted for two
    # states, so at 10x a "valid" may lag the truth by more than 2 s)
    wall_hz = 10.0 / speedup
    rates.update(state_rate_hz=min(rates["state_rate_hz"], wall_hz),
                 beacon_rate_hz=min(rates["beacon_rate_hz"], wall_hz),
                 sensing_period_s=max(rates["sensing_period_s"], 0.05 * speedup),
                 validity_min_gap_s=max(rates["validity_min_gap_s"], 0.05 * speedup))
    rates["max_age_s"] = max(rates["max_age_s"], 2.0 / rates["state_rate_hz"])
    if radio:
        rates.update(state_rate_hz=min(rates["state_rate_hz"], 2.0 / speedup),
                     beacon_rate_hz=min(rates["beacon_rate_hz"], 2.0 / speedup),
                     validity_period_s=max(rates["validity_period_s"], 1.0 * speedup),
                     validity_min_gap_s=max(rates["validity_min_gap_s"], 0.5 * speedup),
                     # two beacons apart, no more: a unit that walked out of a line-of-sight
                     # radio's reach is not believed in sight for longer
                     max_age_s=max(rates["max_age_s"], 2.0 / min(rates["beacon_rate_hz"], 2.0 / speedup)),
                     hold_off_s=max(rates["hold_off_s"], 3.0 * speedup),
                     # a round and an auction as long as they last on the channel (wall time)
                     budget_ms=min(0xFFFF, max(rates["budget_ms"], round(1500 * speedup))),
                     retry_ms=min(0xFFFF, max(rates["retry_ms"], round(250 * speedup))),
                     bid_ms=min(0xFFFF, max(rates["bid_ms"], round(1500 * speedup))),
                     answer_ms=min(0xFFFF, max(rates["answer_ms"], round(1200 * speedup))))
        rates["plan_time_s"] = min(max(rates["plan_time_s"], 1.0 * speedup), 0.8 * rates["bid_ms"] / 1000)
    # a "valid" goes out only while what it rests on is fresh: a position at most max_age_s old,
    # seen at most a sensing period ago, gathered by a round of at most this: 2 s in all
    rates["valid_within_s"] = max(0.2, 2.0 - rates["max_age_s"] - rates["sensing_period_s"] - 0.1)
    return rates


# --------------------------------------------------------------------------- what is watched
@dataclass
class Records:
    """Everything the mission saw, stamped with simulated seconds (negative: before the start)."""

    states: list[tuple[float, object]] = field(default_factory=list)       # (t, VehicleState)
    beacons: list[tuple[float, object]] = field(default_factory=list)      # (t, UnitBeacon)
    reports: list[tuple[float, int, object]] = field(default_factory=list)  # (t, rover, ValidityReport)
    auction: list[tuple[float, int, object]] = field(default_factory=list)  # (t, rover, AuctionCall/Award)
    repairs: list[tuple[float, int, dict]] = field(default_factory=list)   # (t, rover, decision)
    progress: list[tuple[float, int, object]] = field(default_factory=list)  # (t, rover, OrderProgress)
    decisions: list[tuple[float, dict]] = field(default_factory=list)      # (t, ground-station decision)
    clocks: dict[int, list[tuple[float, float]]] = field(default_factory=dict)  # unit -> (monotonic, NMEA s)
    messages: dict[str, list[int]] = field(default_factory=dict)           # transport -> [count, bytes]
    rejected: int = 0

    def shift(self, seconds: float) -> None:
        """Add `seconds` to every stamp (the clock's origin moved)."""
        for name in ("states", "beacons", "reports", "auction", "repairs", "progress", "decisions"):
            rows = getattr(self, name)
            rows[:] = [(t + seconds, *rest) for t, *rest in rows]


class Monitor:
    """Decodes and records what the fleet publishes (see `Records`)."""

    def __init__(self, master: bytes, roster_vehicles: Sequence[int], clock: Callable[[], float],
                 stamp: Callable[[], int] | None = None) -> None:
        from comms.auth import Verifier, fleet_key, order_key
        from comms.transport import FleetKeys

        self.keys = FleetKeys(FLEET)
        self.fleet_key = fleet_key(master)
        self.gs_key = self.fleet_key  # the service signs with the fleet key (groundstation.serve.member_key)
        stamps = {"clock": stamp} if stamp is not None else {}  # the fleet's clock: frames carry its stamps
        self.verifier = Verifier(self.fleet_key, **stamps)
        orders = {v: order_key(master, v) for v in roster_vehicles}
        self.order_verifier = Verifier(lambda sender: orders.get(sender), **stamps)
        self.clock = clock
        self.records = Records()

    def count(self, transport: str, size: int) -> None:
        c = self.records.messages.setdefault(transport, [0, 0])
        c[0] += 1
        c[1] += size

    def on_sample(self, key: str, data: bytes) -> None:
        """One publication on the fleet's keys (never raises)."""
        try:
            self._on_sample(key, bytes(data))
        except Exception:  # noqa: BLE001 - a bad frame must not end the mission's watch
            log.debug("sample on %s not understood", key, exc_info=True)
            self.records.rejected += 1

    def _on_sample(self, key: str, data: bytes) -> None:
        from comms.codec import Rejection
        from comms.messages import AuctionAward, AuctionCall, OrderProgress, UnitBeacon, ValidityReport, VehicleState
        from comms.station import StationError, open_json

        t = self.clock()
        parts = key.split("/")
        leaf = parts[-1] if parts else ""
        rec = self.records
        if leaf in ("repair", "decisions"):
            try:
                value = open_json(self.fleet_key if leaf == "repair" else self.gs_key, data)
            except StationError:
                rec.rejected += 1
                return
            if leaf == "repair" and isinstance(value, dict):
                rec.repairs.append((t, _int(parts[-2]), value))
            elif isinstance(value, dict):
                rec.decisions.append((t, value))
            return
        frame = (self.order_verifier if leaf == "progress" else self.verifier).decode(data)
        if isinstance(frame, Rejection):
            rec.rejected += 1
            return
        m = frame.message
        if isinstance(m, VehicleState):
            rec.states.append((t, m))
        elif isinstance(m, UnitBeacon):
            rec.beacons.append((t, m))
        elif isinstance(m, ValidityReport):
            rec.reports.append((t, frame.sender, m))
        elif isinstance(m, (AuctionCall, AuctionAward)):
            rec.auction.append((t, frame.sender, m))
        elif isinstance(m, OrderProgress):
            rec.progress.append((t, frame.sender, m))


def _clock_lines(table: dict) -> list[str]:
    """The [clock] table of a daemon's TOML configuration."""
    return ["[clock]", *(f"{k} = {v!r}" for k, v in table.items())]


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        return -1


# --------------------------------------------------------------------------- the report
@dataclass(frozen=True)
class MissionReport:
    world: str
    seed: int
    duration_s: float
    vehicles: int
    units: int
    transport: str
    sensing: str
    repair: bool
    range: float | None
    valid_fraction: float
    protocol_agreement: float | None
    disconnections: int
    detection_delay_s: dict
    repair_time_s: dict
    repairs: dict
    messages: dict
    daemons: list
    success: bool
    # not in --json: for the tests, the plot, the recording
    wall_s: float = 0.0
    problems: tuple[str, ...] = ()
    truth: Truth | None = field(default=None, repr=False)
    fleet: np.ndarray | None = field(default=None, repr=False)
    trace: np.ndarray | None = field(default=None, repr=False)  # (T, n + m, 2)
    records: Records | None = field(default=None, repr=False)
    vehicle_ids: tuple[int, ...] = ()
    unit_ids: tuple[int, ...] = ()

    JSON_KEYS = ("world", "seed", "duration_s", "vehicles", "units", "transport", "sensing", "repair", "range",
                 "valid_fraction", "protocol_agreement", "disconnections", "detection_delay_s", "repair_time_s",
                 "repairs", "messages", "daemons", "success")

    def to_json(self) -> dict:
        return {k: getattr(self, k) for k in self.JSON_KEYS}

    def reports(self) -> list[tuple[float, int, bool]]:
        """(t, rover, valid) of every validity report received."""
        return [(t, who, bool(r.valid)) for t, who, r in (self.records.reports if self.records else [])]


def _fmt(q: dict) -> str:
    if q["median"] is None:
        return "none"
    return f"median {q['median']:.1f} s, p95 {q['p95']:.1f} s"


def table(r: MissionReport) -> str:
    lines = [f"mission on '{r.world}' (seed {r.seed}): {r.vehicles} rovers, {r.units} units, {r.duration_s:g} s "
             f"simulated, transport {r.transport}, sensing {r.sensing}, repair {'on' if r.repair else 'off'}, "
             f"range {'unlimited' if r.range is None else f'{r.range:g} m'}",
             f"  network valid (truth)      {100 * r.valid_fraction:.1f} % of the time",
             "  fleet agrees with truth    " + ("no report received" if r.protocol_agreement is None
                                               else f"{100 * r.protocol_agreement:.1f} % of the time"),
             f"  disconnections             {r.disconnections}",
             f"  detection delay            {_fmt(r.detection_delay_s)}",
             f"  repair time                {_fmt(r.repair_time_s)}",
             f"  repairs                    {r.repairs['tried']} tried, {r.repairs['succeeded']} succeeded, "
             f"{r.repairs['to_ground_station']} to the ground station"]
    for name, m in r.messages.items():
        lines.append(f"  messages over {name:<12} {m['count']} ({m['bytes'] / 1024:.1f} KiB)")
    lines.append("  daemons (CPU s, peak MiB): " + ", ".join(
        f"{d['name']} {d['cpu_s']:.1f}/{d['max_rss_mb']:.0f}" for d in r.daemons))
    for p in r.problems:
        lines.append(f"  problem: {p}")
    lines.append(f"  wall time {r.wall_s:.1f} s")
    lines.append("MISSION OK" if r.success else "MISSION FAILED")
    return "\n".join(lines)


# --------------------------------------------------------------------------- running it
Hook = Callable[["MissionRun"], Awaitable[None] | None]


class MissionRun:
    """The processes of one mission and what it watches; `hooks` get it every quarter second."""

    def __init__(self, spec: MissionSpec, plan: Plan, tmp: Path, say: Callable[[str], None]) -> None:
        self.spec, self.plan, self.tmp, self.say = spec, plan, tmp, say
        self.master = os.urandom(32)
        key_file = tmp / "fleet.key"
        key_file.write_text(self.master.hex())
        key_file.chmod(0o600)
        from comms.auth import fleet_key

        unit_key = tmp / "unit.key"
        unit_key.write_text(fleet_key(self.master).hex())
        unit_key.chmod(0o600)
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        self.processes = Processes(tmp, env=env)
        self.vehicle_ids = tuple(range(1, spec.vehicles + 1))
        self.unit_ids = tuple(m.node for m in plan.movements)
        self.hub = free_port()
        self.t0: float | None = None
        self._t_ref = time.monotonic()
        self._interrupted = asyncio.Event()
        # the fleet's clock (`comms.clock`), in every daemon's configuration: simulated UTC
        from comms.clock import clock_from_table
        self.clock_table = {"speedup": float(spec.speedup), "origin_unix": time.time()}
        self.fleet_clock = clock_from_table(self.clock_table)
        self.monitor = Monitor(self.master, self.vehicle_ids, self.sim_time, stamp=self.fleet_clock.stamp_ms)
        self.rates = daemon_rates(spec.speedup, radio=spec.transport != "zenoh")
        self.modules: list[dict] = []
        self.lead_s = LEAD_WALL_S * spec.speedup  # simulated seconds a unit stands before walking
        self.returncodes: dict[str, int | None] = {}

    def sim_time(self) -> float:
        """Simulated seconds since the mission's start (before it: since the run began, shifted
        when the start is known, so that what came before the start is stamped negative)."""
        return (time.monotonic() - (self.t0 if self.t0 is not None else self._t_ref)) * self.spec.speedup

    def _start_clock(self, t0: float) -> None:
        shift = (self._t_ref - t0) * self.spec.speedup
        self.t0 = t0
        self.monitor.records.shift(shift)

    # -------------------------------------------------------------- processes
    def _start_radio(self) -> None:
        spec, n, m = self.spec, len(self.vehicle_ids), len(self.unit_ids)
        argv = ["sim.cli", "radio", "--modules", str(n + m + 1), "--dir", str(self.tmp / "radio"),
                "--world", self.plan.world_ref, "--tap", str(self.tmp / "radio.tap"), "--seed", str(spec.seed),
                "--loss", repr(spec.loss)]
        if spec.range_m is not None:
            argv += ["--range", repr(spec.range_m)]
        for k, v in enumerate(self.vehicle_ids):
            argv += ["--bind", f"{k}=vehicle:{v}"]
        for k, u in enumerate(self.unit_ids):
            argv += ["--bind", f"{n + k}=unit:{u}"]
        # the ground station's radio stands where the first rover starts
        x, y = self.plan.starts[0]
        argv += ["--at", f"{n + m}={x:.3f},{y:.3f}"]
        proc = self.processes.spawn("radio", argv)
        line = proc.stdout.readline()
        try:
            self.modules = json.loads(line)["modules"]
        except (ValueError, KeyError, TypeError):
            raise SightlinkError(f"the radio emulator did not start: {self.processes.log_tail('radio')}") from None

    def _xbee(self, module: int) -> dict:
        return {"port": self.modules[module]["port"], "tx_timeout_s": 1.0, "retries": 2}

    def _start_vehicle(self, k: int, vid: int) -> str:
        world, spec = self.plan.world, self.spec
        lat, lon = world.to_geo(self.plan.starts[k][None, :])[0]
        if spec.ardupilot:
            return self._start_ardupilot(k, vid, lat, lon)
        proc = self.processes.spawn(f"sim{vid}", [
            "sim.cli", "vehicle", "--home", f"{lat:.9f},{lon:.9f},{world.origin.alt}", "--listen",
            "tcp:127.0.0.1:0", "--speedup", f"{spec.speedup:g}", "--sysid", str(vid), "--wp-radius", "0.5",
            *(a for name, v in FAILSAFE.items() for a in ("--param", f"{name}={v:g}"))])
        line = proc.stdout.readline().strip()
        if not line.startswith("listening"):
            raise SightlinkError(f"vehicle simulator {vid} did not start: {self.processes.log_tail(f'sim{vid}')}")
        return line.split()[-1]

    def _start_ardupilot(self, k: int, vid: int, lat: float, lon: float) -> str:
        from sim.sitl import start_ardupilot

        return start_ardupilot(self.processes, f"sim{vid}", self.spec.ardupilot, self.spec.ardupilot_defaults,
                               (lat, lon), speedup=self.spec.speedup, instance=k, sysid=vid, directory=self.tmp)

    def _zenoh_table(self) -> dict:
        return {"listen": [f"tcp/127.0.0.1:{free_port()}"], "connect": [f"tcp/127.0.0.1:{self.hub}"]}

    def _start_rover(self, k: int, vid: int, address: str) -> None:
        cfg = self.tmp / f"rover{vid}.toml"
        cfg.write_text(self.rover_config(k, vid, address))
        self.processes.spawn(f"rover{vid}", ["rover.daemon", "-v", "--config", str(cfg)], stdout=subprocess.DEVNULL)

    def rover_config(self, k: int, vid: int, address: str) -> str:
        """rover.toml of vehicle `vid` (the k-th) whose autopilot is at `address`."""
        from rover.config import config_text

        spec, rates = self.spec, self.rates
        sensing = {"period_s": rates["sensing_period_s"], "max_age_s": rates["max_age_s"]}
        if spec.range_m is not None:
            sensing["range_m"] = float(spec.range_m)
        if spec.sensing == "camera":
            sensing.update(camera=self.cameras[vid], camera_file=self.camera_file, camera_fps=2.0)
        tables = {
            "roster": {"vehicles": list(self.vehicle_ids), "units": list(self.unit_ids)},
            "sensing": sensing,
            "validity": {"period_s": rates["validity_period_s"], "min_gap_s": rates["validity_min_gap_s"],
                         "budget_ms": int(rates["budget_ms"]), "retry_ms": int(rates["retry_ms"]),
                         "valid_within_s": rates["valid_within_s"]},
            "recovery": {"enabled": bool(spec.repair), "hold_off_s": rates["hold_off_s"],
                         "bid_ms": int(rates["bid_ms"]), "answer_ms": int(rates["answer_ms"]),
                         "plan_time_s": rates["plan_time_s"], "iterations": int(rates["iterations"])},
            "clock": self.clock_table,
        }
        if spec.radio:
            tables["xbee"] = self._xbee(k)
        zn = self._zenoh_table()
        return config_text(
            vid, FLEET, self.plan.world_ref, address, key_file=str(self.tmp / "fleet.key"), listen=zn["listen"],
            connect=zn["connect"], state_rate_hz=rates["state_rate_hz"], tables=tables, zenoh=spec.zenoh,
            state_directory=str(self.tmp / f"rover{vid}.state"), arrival_tolerance_m=1.0,
            **({"start_timeout_s": 120.0} if spec.ardupilot else {}))

    def _start_station(self) -> None:
        cfg = self.tmp / "gs.toml"
        cfg.write_text(self.station_config())
        self.processes.spawn("gs", ["groundstation.cli", "serve", "--config", str(cfg)], stdout=subprocess.DEVNULL)

    def station_config(self) -> str:
        """gs.toml of the ground-station service."""
        spec = self.spec
        lines = [f'fleet = "{FLEET}"', f"station_id = {STATION_ID}", f"world = {json.dumps(self.plan.world_ref)}",
                 "", "[security]", f"key_file = {json.dumps(str(self.tmp / 'fleet.key'))}",
                 "", "[roster]", f"vehicles = {list(self.vehicle_ids)}", f"units = {list(self.unit_ids)}",
                 "", "[zenoh]", 'mode = "peer"', f'listen = ["tcp/127.0.0.1:{free_port()}"]',
                 f'connect = ["tcp/127.0.0.1:{self.hub}"]']
        if spec.radio:
            lines += ["", "[xbee]", *(f"{k} = {json.dumps(v)}" for k, v in
                                      self._xbee(len(self.vehicle_ids) + len(self.unit_ids)).items())]
        if spec.range_m is not None:
            lines += ["", "[limits]", f"range_m = {float(spec.range_m)!r}"]
        lines += ["", *_clock_lines(self.clock_table)]
        return "\n".join(lines) + "\n"

    def _nmea(self, movement: Movement) -> tuple[Path, int]:
        """The unit's NMEA file and its number of epochs."""
        from sim import nmea

        # the unit stands for lead_s, walks its motion, then stands at its end beyond the mission
        end = self.lead_s + self.spec.duration_s + 120.0 * self.spec.speedup
        s = np.arange(0.0, end, 1.0 / nmea_rate_hz(self.spec.speedup))
        xy = movement.position(np.maximum(s - self.lead_s, 0.0))
        samples = [nmea.Sample(float(t), float(x), float(y)) for t, (x, y) in zip(s, xy)]
        path = nmea.write_track(self.tmp / f"unit{movement.node}.nmea", self.plan.world.origin, samples,
                                start=NMEA_START)
        return path, len(samples)

    def _start_gpsfakes(self, feeds: dict[int, tuple[Path, int]]) -> dict[int, int]:
        """One gpsfake (and its gpsd) per unit: {unit: (NMEA file, epochs)} -> {unit: gpsd port}."""
        ports: dict[int, int] = {}
        todo = dict(feeds)
        for attempt in range(5):
            started = {}
            for unit, (track, epochs) in todo.items():
                with track.open() as f:
                    sentences = sum(1 for _ in f) / max(1, epochs)
                # gpsfake waits `cycle` after each sentence: one epoch per 1/(rate·speed-up) wall s
                cycle = 1.0 / (sentences * nmea_rate_hz(self.spec.speedup) * self.spec.speedup)
                port = free_port()
                started[unit] = port, self.processes.spawn(
                    f"gpsfake{unit}", ["gpsfake", "-q", "-P", str(port), "-1", "-c", f"{cycle:.5f}", str(track)],
                    python=False, stdout=subprocess.DEVNULL)
            time.sleep(2.5)  # a port another gpsd took makes gpsfake exit within about 2 s
            for unit, (port, proc) in started.items():
                if proc.poll() is None:
                    ports[unit] = port
                    del todo[unit]
                else:
                    self.processes.forget(f"gpsfake{unit}")
            if not todo:
                return ports
        unit = next(iter(todo))
        raise SightlinkError(f"gpsfake for unit {unit} did not start: {self.processes.log_tail(f'gpsfake{unit}')}")

    def _start_unit(self, k: int, unit: int, gpsd_port: int) -> None:
        cfg = self.tmp / f"unit{unit}.toml"
        cfg.write_text(self.unit_config(k, unit, gpsd_port))
        self.processes.spawn(f"unit{unit}", ["unit.daemon", "--config", str(cfg)], stdout=subprocess.DEVNULL)

    def unit_config(self, k: int, unit: int, gpsd_port: int) -> str:
        """unit.toml of unit `unit` (the k-th) reading the gpsd on `gpsd_port`."""
        spec = self.spec
        lines = [f"unit_id = {unit}", f'fleet = "{FLEET}"', f"world = {json.dumps(self.plan.world_ref)}",
                 f"beacon_rate_hz = {self.rates['beacon_rate_hz']!r}", "",
                 "[security]", f"key_file = {json.dumps(str(self.tmp / 'unit.key'))}", "",
                 "[gpsd]", f"port = {gpsd_port}", f"fix_timeout_s = {max(1.0, 3.0 / spec.speedup)!r}",
                 "", *_clock_lines(self.clock_table)]
        if spec.zenoh:
            zn = self._zenoh_table()
            lines += ["", "[zenoh]", f"listen = {json.dumps(zn['listen'])}", f"connect = {json.dumps(zn['connect'])}"]
        if spec.radio:
            lines += ["", "[xbee]", *(f"{key} = {json.dumps(v)}" for key, v in
                                      self._xbee(len(self.vehicle_ids) + k).items())]
        return "\n".join(lines) + "\n"

    # -------------------------------------------------------------- watching
    async def _gpsd_clock(self, unit: int, port: int, stop: asyncio.Event) -> None:
        """Which NMEA instant unit's gpsd is playing, read from its own TPV reports."""
        clock = self.monitor.records.clocks.setdefault(unit, [])
        while not stop.is_set():
            try:
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
            except OSError:
                await asyncio.sleep(0.2)
                continue
            try:
                writer.write(b'?WATCH={"enable":true,"json":true}\n')
                while not stop.is_set():
                    line = await reader.readline()
                    if not line:
                        break
                    try:
                        report = json.loads(line)
                    except ValueError:
                        continue
                    if report.get("class") == "TPV" and report.get("mode", 0) >= 2 and "time" in report:
                        when = dt.datetime.fromisoformat(report["time"].replace("Z", "+00:00"))
                        clock.append((time.monotonic(), (when - NMEA_START).total_seconds()))
            except (OSError, asyncio.IncompleteReadError, ValueError):
                pass
            finally:
                writer.close()
            await asyncio.sleep(0.2)

    async def _tail_tap(self, stop: asyncio.Event, decode: bool) -> None:
        """Radio frames from the emulator's tap: counted, and decoded for an XBee-only fleet."""
        from comms.transport import FleetKeys
        from comms.xbee_transport import Role, decode_air, key_of

        keys = FleetKeys(FLEET)
        path = self.tmp / "radio.tap"
        offset, rest = 0, b""
        while True:
            try:
                with path.open("rb") as f:
                    f.seek(offset)
                    chunk = f.read()
            except OSError:
                chunk = b""
            offset += len(chunk)
            *lines, rest = (rest + chunk).split(b"\n")
            for line in lines:
                try:
                    _, _, payload = line.split()
                    data = bytes.fromhex(payload.decode())
                except ValueError:
                    continue
                self.monitor.count("xbee", len(data))
                air = decode_air(data) if decode else None
                if air is not None and air.role == Role.PUBLISH:
                    try:
                        key = key_of(keys, air.kind, air.id)
                    except (KeyError, ValueError):
                        self.monitor.records.rejected += 1
                        continue
                    self.monitor.on_sample(key, air.payload)
            if stop.is_set():
                return
            await asyncio.sleep(0.1)

    async def run(self, hooks: Sequence[Hook] = ()) -> None:
        from comms.transport import FleetKeys
        from comms.zenoh_transport import ZenohSettings, ZenohTransport

        spec, say = self.spec, self.say
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):  # end cleanly: every process stopped, then exit 130
            loop.add_signal_handler(sig, self._interrupted.set)
        tasks: list[asyncio.Task] = []
        transport = ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{self.hub}",)))
        await transport.open()
        keys = FleetKeys(FLEET)

        def on_zenoh(key: str, data: bytes) -> None:
            if spec.zenoh:
                self.monitor.count("zenoh", len(data))
                self.monitor.on_sample(key, data)
            elif "/gs/" in key:  # an XBee-only fleet: only the service's decisions come this way
                self.monitor.on_sample(key, data)

        transport.subscribe(f"{keys.prefix}/**", on_zenoh)
        try:
            if spec.radio:
                self._start_radio()
                tasks.append(asyncio.create_task(self._tail_tap(stop, decode=spec.transport == "xbee")))
            if spec.sensing == "camera":
                self.cameras = await self._start_cameras(stop, tasks)
            addresses = [self._start_vehicle(k, v) for k, v in enumerate(self.vehicle_ids)]
            for k, (v, a) in enumerate(zip(self.vehicle_ids, addresses)):
                self._start_rover(k, v, a)
            say(f"started {len(addresses)} vehicle simulators and {len(addresses)} rover daemons; "
                f"waiting for their states")
            await self._wait(lambda: self._reporting(self.monitor.records.states, "vehicle_id", self.vehicle_ids),
                             "vehicle states", START_TIMEOUT_S * (4 if spec.ardupilot else 1))
            ports = self._start_gpsfakes({m.node: self._nmea(m) for m in self.plan.movements})
            for k, m in enumerate(self.plan.movements):
                tasks.append(asyncio.create_task(self._gpsd_clock(m.node, ports[m.node], stop)))
                self._start_unit(k, m.node, ports[m.node])
            if self.unit_ids:
                say(f"started {len(self.unit_ids)} gpsd feeds and unit daemons; waiting for their beacons")
                await self._wait(lambda: self._reporting([b for b in self.monitor.records.beacons if b[1].fix],
                                                         "unit_id", self.unit_ids), "unit beacons", START_TIMEOUT_S)
            # the service last: units missing while their daemons start must not look like strays
            self._start_station()
            t0 = self._walking_starts()
            await asyncio.sleep(max(0.0, t0 - time.monotonic()))
            self._start_clock(t0)
            say(f"fleet up: {spec.duration_s:g} s simulated at {spec.speedup:g}x "
                f"(about {spec.duration_s / spec.speedup:.0f} s)")
            await self._watch(hooks)
        finally:
            stop.set()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
            self.processes.stop(("unit", "gpsfake", "rover", "gs", "sim", "radio"))
            self.returncodes = {name: p.returncode for name, p in self.processes.procs}
            await asyncio.gather(*tasks, return_exceptions=True)
            await transport.close()

    def _walking_starts(self) -> float:
        """When the units start to walk (monotonic): their gpsd clocks reach lead_s; now at the earliest."""
        now = time.monotonic()
        when = [w + (self.lead_s - s) / self.spec.speedup for w, s in
                (c[-1] for c in self.monitor.records.clocks.values() if c)]
        return max(now, float(np.median(when))) if when else now

    async def _start_cameras(self, stop: asyncio.Event, tasks: list) -> dict[int, str]:
        from sim.camera_feed import CameraFeeds

        feeds = CameraFeeds(self.plan.world, self.monitor.records, self.truth_units_now)
        tasks.append(asyncio.create_task(feeds.serve(stop)))
        self.camera_file = feeds.write_camera_file(str(self.tmp / "camera.yaml"))
        self.feeds = feeds
        return await feeds.urls(self.vehicle_ids)

    def truth_units_now(self) -> dict[int, tuple[float, float]]:
        """Where each unit is now (its motion at the NMEA instant its gpsd last played)."""
        out = {}
        for m in self.plan.movements:
            clock = self.monitor.records.clocks.get(m.node)
            s = clock[-1][1] if clock else 0.0
            out[m.node] = tuple(m.position(max(s - self.lead_s, 0.0)))
        return out

    def _check_interrupt(self) -> None:
        if self._interrupted.is_set():
            raise KeyboardInterrupt

    @staticmethod
    def _reporting(rows, attr: str, ids) -> bool:
        have = {getattr(m, attr) for _, m in rows if getattr(m, "x", None) is not None}
        return set(ids) <= have

    async def _wait(self, ready: Callable[[], bool], what: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not ready():
            self._check_interrupt()
            died = self.processes.died()
            if died:
                raise SightlinkError(f"{died[0]} exited early: {self.processes.log_tail(died[0])}")
            if time.monotonic() > deadline:
                raise SightlinkError(f"no {what} from every member within {timeout:.0f} s")
            self.processes.sample()
            await asyncio.sleep(0.2)

    async def _watch(self, hooks: Sequence[Hook]) -> None:
        spec, say = self.spec, self.say
        last_say = -math.inf
        while self.sim_time() < spec.duration_s:
            self._check_interrupt()
            self.processes.sample()
            for hook in hooks:
                result = hook(self)
                if asyncio.iscoroutine(result):
                    await result
            now = self.sim_time()
            if time.monotonic() - last_say >= 5.0:
                last_say = time.monotonic()
                rec = self.monitor.records
                latest = rec.reports[-1][2].valid if rec.reports else None
                say(f"  t={now:6.1f} s: {len(rec.states)} states, {len(rec.beacons)} beacons, "
                    f"{len(rec.reports)} validity reports (latest: "
                    f"{'none' if latest is None else 'valid' if latest else 'INVALID'}), "
                    f"{len(rec.repairs)} repair decisions" +
                    (f"; down: {', '.join(self.processes.died())}" if self.processes.died() else ""))
            await asyncio.sleep(0.25)

    # -------------------------------------------------------------- the trace and the report
    def unit_instant(self, unit: int, t: np.ndarray) -> np.ndarray:
        """The NMEA instant unit's gpsd played at simulated times t (a line fitted to its reports)."""
        rows = self.monitor.records.clocks.get(unit, [])
        clock = np.array([((w - self.t0) * self.spec.speedup, s) for w, s in rows], float).reshape(-1, 2)
        if len(clock) >= 2 and np.ptp(clock[:, 0]) > 0:
            slope, offset = np.polyfit(clock[:, 0], clock[:, 1], 1)
        elif len(clock):
            slope, offset = 1.0, clock[-1, 1] - clock[-1, 0]
        else:
            slope, offset = 1.0, self.lead_s
        return slope * t + offset

    def trace(self, times: np.ndarray) -> np.ndarray:
        """(T, n + m, 2) true positions: vehicles from their states, units from their motion."""
        n, m = len(self.vehicle_ids), len(self.unit_ids)
        out = np.full((len(times), n + m, 2), np.nan)
        by_vehicle: dict[int, list] = {}
        for t, s in self.monitor.records.states:
            if s.x is not None and s.y is not None:
                by_vehicle.setdefault(s.vehicle_id, []).append((t, s.x, s.y))
        for k, v in enumerate(self.vehicle_ids):
            rows = np.array(sorted(by_vehicle.get(v, [])), float).reshape(-1, 3)
            if len(rows):
                out[:, k, 0] = np.interp(times, rows[:, 0], rows[:, 1])
                out[:, k, 1] = np.interp(times, rows[:, 0], rows[:, 2])
        for k, mv in enumerate(self.plan.movements):
            s = self.unit_instant(mv.node, times)
            out[:, n + k] = mv.position(np.maximum(s - self.lead_s, 0.0))
        return out

    def _repairs(self) -> dict[str, int]:
        """Repairs from the rovers' decisions, or (a radio-only fleet) from the auctions and arrivals."""
        from comms.messages import AuctionAward, ProgressStatus

        rec = self.monitor.records
        if rec.repairs or self.spec.zenoh:
            return repair_counts(d for t, _, d in rec.repairs if t >= 0)
        awards = [(t, m.auctioneer, m.event, m.kind.name.lower(), m.winner) for t, _, m in rec.auction
                  if isinstance(m, AuctionAward) and t >= 0]
        arrivals = [(t, m.vehicle_id) for t, _, m in rec.progress if m.status == ProgressStatus.ARRIVED]
        return auction_counts(awards, arrivals)

    def report(self, wall_s: float) -> MissionReport:
        spec, rec = self.spec, self.monitor.records
        n = len(self.vehicle_ids)
        times = np.arange(0.0, spec.duration_s + 1e-9, TRACE_STEP_S)
        trace = self.trace(times)
        truth = truth_timeline(self.plan.world, times, trace[:, :n], trace[:, n:], self.unit_ids, spec.range_m)
        reps = [(t, who, bool(r.valid)) for t, who, r in rec.reports if t >= 0]
        fleet = verdict(times, [(t, w, bool(r.valid)) for t, w, r in rec.reports])  # with those before 0
        events = episodes(times, truth.valid)
        problems = []
        killed = self.processes.killed
        for name, code in self.returncodes.items():
            if name in killed or name.startswith("gpsfake"):
                continue
            if code not in (0, None):
                problems.append(f"{name} exited with status {code}: {self.processes.log_tail(name)}")
        daemons = [u.to_json() for u in self.processes.usage(("radio", "sim", "rover", "unit", "gs"))]
        return MissionReport(
            world=self.plan.world.name, seed=spec.seed, duration_s=spec.duration_s, vehicles=n,
            units=len(self.unit_ids), transport=spec.transport, sensing=spec.sensing, repair=spec.repair,
            range=spec.range_m, valid_fraction=float(np.mean(truth.valid)),
            protocol_agreement=agreement(truth.valid, fleet), disconnections=len(events),
            detection_delay_s=quantiles(detection_delays(events, reps)),
            repair_time_s=quantiles(repair_times(events)),
            repairs=self._repairs(),
            messages={k: {"count": c, "bytes": b} for k, (c, b) in sorted(rec.messages.items())},
            daemons=daemons, success=not problems, wall_s=wall_s, problems=tuple(problems), truth=truth,
            fleet=fleet, trace=trace, records=rec, vehicle_ids=self.vehicle_ids, unit_ids=self.unit_ids)


#: the NMEA feeds' first instant (any fixed date: only differences matter)
NMEA_START = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)


def run_mission(spec: MissionSpec, *, movements: Sequence[Movement] | None = None, starts: np.ndarray | None = None,
                hooks: Sequence[Hook] = (), say: Callable[[str], None] = lambda m: None, keep: str | None = None
                ) -> MissionReport:
    """Run the mission of `spec` (scripted unit `movements` and vehicle `starts` if given)."""
    t_start = time.monotonic()
    if shutil.which("gpsfake") is None and (spec.units or movements):
        raise SightlinkError("gpsfake is not installed (Debian: apt-get install gpsd gpsd-clients)")
    plan = plan_mission(spec, movements, starts)
    say(f"planned: {spec.vehicles} rovers placed for a valid start, {len(plan.movements)} units "
        f"({spec.mobility if movements is None else 'scripted'}) on '{plan.world.name}'")
    with tempfile.TemporaryDirectory(prefix="sightlink-mission-") as tmp:
        run = MissionRun(spec, plan, Path(tmp), say)
        try:
            asyncio.run(run.run(hooks))
        finally:
            if keep:
                shutil.copytree(tmp, keep, dirs_exist_ok=True)
        report = run.report(time.monotonic() - t_start)
    return report


# --------------------------------------------------------------------------- outputs
def write_trace(path: str, report: MissionReport) -> None:
    """CSV t,kind,id,x,y of the true positions at every trace instant."""
    from sim.mobility import write_trace as write_rows

    ids = [("vehicle", v) for v in report.vehicle_ids] + [("unit", u) for u in report.unit_ids]
    rows = [(float(t), kind, ident, float(report.trace[k, j, 0]), float(report.trace[k, j, 1]))
            for k, t in enumerate(report.truth.times) for j, (kind, ident) in enumerate(ids)
            if np.isfinite(report.trace[k, j]).all()]
    write_rows(path, rows)


def draw(path: str, world: World, report: MissionReport) -> str:
    """Trajectories, and the validity timeline: truth against the fleet's published verdict."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from groundstation import plot

    fig, ax = plot.figure(world, f"{world.name}: mission (seed {report.seed})")
    n = len(report.vehicle_ids)
    for j, v in enumerate(report.vehicle_ids):
        xy = report.trace[:, j]
        ax.plot(xy[:, 0], xy[:, 1], lw=2, zorder=5, label=f"rover {v}")
    for j, u in enumerate(report.unit_ids):
        xy = report.trace[:, n + j]
        ax.plot(xy[:, 0], xy[:, 1], lw=0.8, ls=":", c="#555555", zorder=4)
    plot.points(ax, report.trace[0, :n], "relay", label="rovers at start")
    if report.unit_ids:
        plot.points(ax, report.trace[0, n:], "unit", label="units at start")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=4, fontsize=8)
    fig.set_size_inches(fig.get_size_inches()[0], fig.get_size_inches()[1] * 1.25)
    fig.subplots_adjust(bottom=0.3)
    timeline = fig.add_axes([0.12, 0.05, 0.78, 0.08])
    t = report.truth.times
    timeline.step(t, report.truth.valid.astype(float), where="post", c="#2ca02c", label="truth")
    timeline.step(t, report.fleet + 0.03, where="post", c="#1f77b4", ls="--", label="fleet")
    timeline.set_yticks([0, 1], ["invalid", "valid"], fontsize=7)
    timeline.set_xlabel("simulated time, s", fontsize=7)
    timeline.legend(fontsize=6, loc="lower right")
    out = plot.save(fig, path)
    plt.close(fig)
    return out


def register(sub) -> None:
    from groundstation.args import positive

    p = sub.add_parser("mission", help="the whole fleet as processes: validity and repairs, measured",
                       description="Run rover daemons (on simulators), unit daemons (on gpsd), the radio "
                                   "emulator, Zenoh and the ground-station service on a world for a simulated "
                                   "duration, and report validity, detection, repairs, messages and load.")
    p.add_argument("--world", default=DEFAULT["world"], help="built-in world or file, with an origin (default urban)")
    p.add_argument("--duration", type=positive, default=DEFAULT["duration"], metavar="S",
                   help=f"simulated seconds (default {DEFAULT['duration']:g})")
    p.add_argument("--speedup", type=positive, default=DEFAULT["speedup"],
                   help=f"simulated seconds per second (default {DEFAULT['speedup']:g}, at most 50)")
    p.add_argument("--seed", type=int, default=DEFAULT["seed"], help="seed of the units' motion and the radio")
    p.add_argument("--vehicles", type=int, default=DEFAULT["vehicles"], help="rovers (default 4)")
    p.add_argument("--units", type=int, default=DEFAULT["units"], help="units (default 4)")
    p.add_argument("--mobility", default=DEFAULT["mobility"],
                   help="random_waypoint, nomadic (default) or a BonnMotion FILE.movements")
    p.add_argument("--transport", choices=TRANSPORTS, default=DEFAULT["transport"], help="default zenoh")
    p.add_argument("--sensing", choices=SENSINGS, default=DEFAULT["sensing"],
                   help="geometry (line of sight from positions, default) or camera (rendered frames)")
    p.add_argument("--loss", type=float, default=DEFAULT["loss"], help="radio loss rate (xbee, both)")
    p.add_argument("--range", type=float, default=DEFAULT["range"], metavar="M",
                   help="line-of-sight range in metres (default 60; 0 = unlimited)")
    p.add_argument("--no-repair", action="store_true", help="switch the rovers' recovery off")
    p.add_argument("--ardupilot", metavar="BIN", help="real ArduPilot Rover SITL binary instead of the simulator")
    p.add_argument("--ardupilot-defaults", metavar="PARM",
                   help="its defaults file (default: Tools/autotest/default_params/rover.parm beside BIN)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="picture: trajectories and the validity timeline")
    p.add_argument("--record", metavar="FILE.mcap", help="recording for Foxglove (JSON schemas)")
    p.add_argument("--trace", metavar="FILE.csv", help="true positions, t,kind,id,x,y every 0.5 s simulated")
    p.add_argument("--keep", metavar="DIR", help="copy configurations and logs of every process to DIR")
    p.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    for name, path in (("--plot", args.plot), ("--record", args.record), ("--trace", args.trace)):
        if path is not None and not os.path.isdir(os.path.dirname(os.path.abspath(path))):
            raise SightlinkError(f"{name}: the directory of {path} does not exist")
    defaults = args.ardupilot_defaults
    if args.ardupilot:
        if not os.access(args.ardupilot, os.X_OK):
            raise SightlinkError(f"--ardupilot: {args.ardupilot} is not an executable file")
        if defaults is None:
            from sim.sitl import default_parameters

            defaults = default_parameters(args.ardupilot)
    spec = MissionSpec(world=args.world, duration_s=args.duration, speedup=args.speedup, seed=args.seed,
                       vehicles=args.vehicles, units=args.units, mobility=args.mobility, transport=args.transport,
                       sensing=args.sensing, loss=args.loss, range_m=None if args.range == 0 else args.range,
                       repair=not args.no_repair, ardupilot=args.ardupilot, ardupilot_defaults=defaults)
    if args.range < 0 or not math.isfinite(args.range):
        raise SightlinkError("--range must be >= 0 (0 = unlimited)")

    def say(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    report = run_mission(spec, say=say, keep=args.keep)
    if args.trace:
        write_trace(args.trace, report)
    if args.plot:
        from planning.loaders import load_world

        draw(args.plot, load_world(spec.world), report)
    if args.record:
        from sim.mission_record import write_mcap

        write_mcap(args.record, report)
    if args.json:
        print(json.dumps(report.to_json()))
    else:
        print(table(report))
    return 0 if report.success else 1
